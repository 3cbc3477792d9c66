"""The five-link via-point task (rewardgp issue 3).

A planar arm of five 1 m links (:class:`~rewardgp.tasks.arm.PlanarArm`) moves for 1 s
(100 Euler steps of 10 ms) from a fixed start posture. Each joint follows one discrete DMP
(:class:`~rewardgp.tasks.dmp.DMP`); the movement must take the end effector through a via
point at the middle of the movement (0.5 s) and to a fixed goal at the end. The via point is
the context ``s``, drawn uniformly from a box in reach.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from rewardgp._checks import as_tensor, check_finite, check_same_length
from rewardgp.optim import OptimizeResult, minimize
from rewardgp.tasks.arm import PlanarArm
from rewardgp.tasks.base import EpisodicTask, Rollouts
from rewardgp.tasks.dmp import DMP, DMPTrajectory
from rewardgp.tasks.raw import RAW_SAMPLES, resample

# The arm starts stretched to the right (end effector at about (4.36, 1.35)), must pass a via
# point above the base and end on the left at the goal. The initial policy's neutral posture
# puts the end effector at about (-2.62, 3.53), 1.0 m from the goal, and moving there with
# zero basis weights passes the via time at about (-1.4, 4.2), 1-2 m from the via points.
START_POSTURE = (-0.3, 0.3, 0.3, 0.3, 0.3)
NEUTRAL_POSTURE = (1.4, 0.5, 0.4, 0.3, 0.2)
GOAL = (-2.5, 2.5)
VIA_BOX = ((-0.5, 3.0), (1.5, 4.0))
COST_WEIGHTS = (1.0, 1.0, 0.005)
EXPLORATION = (0.1, 0.15)


class ViaPointTask(EpisodicTask):
    """Planar five-link via-point reaching with one DMP per joint.

    Parameters ``omega`` (``p = J * (1 + K)`` = 30 by default, ``J = 5`` joints, ``K = 5``
    basis functions): per joint ``j`` in turn, its DMP goal angle ``g_j`` (rad, absolute)
    and its ``K`` basis weights ``w_j1 .. w_jK`` (rad of equilibrium shift, see
    :mod:`rewardgp.tasks.dmp`); ``omega.reshape(n, J, 1 + K)`` splits them. The goal angles
    are parameters so that the final posture is the policy's to choose; the DMPs' forcing
    terms have faded by the end, so without them the arm could not change where it stops.

    Outcome features ``o`` (``d = 5``): the end effector's offset from the via point at the
    via time, ``x_ee(t_via) - s`` (2), its offset from the goal at the end,
    ``x_ee(T) - x_goal`` (2), and the effort, ``dt * sum_t sum_j qdd_j(t)^2`` over the
    ``T - 1`` Euler steps (rad^2 / s^3; the DMP's own accelerations).

    True reward: ``R(o) = -(c_via * |o_via|^2 + c_goal * |o_goal|^2 + c_effort * effort)``
    with ``(c_via, c_goal, c_effort) = (1 / m^2, 1 / m^2, 0.005 s^3 / rad^2)`` by default.
    They are chosen so that the three terms matter comparably: from the initial policy
    (sampled) to the policy class's direct optimum the mean terms fall from 6.65 / 1.50 / 2.02
    to 0.04 / 0.03 / 0.34 (via / goal / effort), and around the optimum, with a quarter of the
    initial exploration, their spreads over rollouts are alike (std 0.06 / 0.05 / 0.05). The
    optimum's effort term is mostly the unavoidable cost of moving from start to goal in 1 s
    (``benchmarks/via_point_task.py`` measures all of these).

    Raw outcomes (:meth:`raw_outcomes`, ``n x L x 2``): the end effector's path ``x_ee(t)``
    (m) at ``L`` times evenly spaced from the start to the end of the movement; with the
    default ``L = 33`` the via time (0.5 s) is sample 16.

    Context features: ``phi(s) = (1, (s - centre) / half_size)`` over the via-point box.

    Args:
        arm: The arm (five 1 m links by default).
        dmp: The movement primitive (by default 5 basis functions, 1 s, 100 steps, goal filter 8).
        start_posture: ``J`` joint angles the movement starts from, at rest (rad).
        neutral_posture: ``J`` goal angles of the initial policy (rad).
        goal: The goal of the end effector (m).
        via_box: ``((x_lo, y_lo), (x_hi, y_hi))`` the box via points are drawn from (m).
        via_time: When the end effector should pass the via point (s).
        cost_weights: ``(c_via, c_goal, c_effort)`` of the true reward.
        exploration: ``(std of the goal angles, std of the basis weights)`` of the initial
            policy's covariance (rad).
        dtype: dtype of everything the task creates.
        device: device of everything the task creates.
    """

    context_dim = 2
    outcome_dim = 5
    #: A plausible range of true rewards, for raters that map them onto a scale
    #: (:class:`~rewardgp.raters.expert.ProgrammedExpert`): 90 % of the initial policy's rollouts
    #: fall within about -17 .. -5 (mean about -10); the policy class's best mean is about -0.41.
    reward_range = (-20.0, 0.0)

    def __init__(
        self,
        *,
        arm: PlanarArm | None = None,
        dmp: DMP | None = None,
        start_posture: Sequence[float] = START_POSTURE,
        neutral_posture: Sequence[float] = NEUTRAL_POSTURE,
        goal: Sequence[float] = GOAL,
        via_box: tuple[Sequence[float], Sequence[float]] = VIA_BOX,
        via_time: float = 0.5,
        cost_weights: tuple[float, float, float] = COST_WEIGHTS,
        exploration: tuple[float, float] = EXPLORATION,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ):
        self.dtype = dtype
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.arm = arm if arm is not None else PlanarArm(5, link_lengths=1.0, dtype=dtype, device=self.device)
        self.dmp = dmp if dmp is not None else DMP(basis=5, duration=1.0, steps=100, alpha_g=8.0)
        J, K = self.arm.links, self.dmp.basis
        self.joints, self.basis = J, K
        self.parameter_dim = J * (1 + K)
        as_t = dict(dtype=dtype, device=self.device)
        self.start_posture = self._vector("start_posture", start_posture, J, as_t)
        self.neutral_posture = self._vector("neutral_posture", neutral_posture, J, as_t)
        self.goal = self._vector("goal", goal, 2, as_t)
        box = torch.as_tensor(via_box, **as_t)
        if box.shape != (2, 2) or not bool((box[1] > box[0]).all()):
            raise ValueError(f"via_box must be ((x_lo, y_lo), (x_hi, y_hi)) with lo < hi; got {via_box}")
        self.via_box = box
        corners = torch.cartesian_prod(box[:, 0], box[:, 1])
        if float(corners.norm(dim=-1).max()) >= self.arm.reach:
            raise ValueError(f"via_box must lie within the arm's reach {self.arm.reach}; got {via_box}")
        steps = round(via_time / self.dmp.dt)
        if not 0 < steps < self.dmp.samples or abs(steps * self.dmp.dt - via_time) > 1e-9:
            raise ValueError(
                f"via_time must be a multiple of dt={self.dmp.dt} in (0, {self.dmp.duration}]; got {via_time}"
            )
        self.via_step = steps
        self.via_time = float(via_time)
        if len(cost_weights) != 3 or any(c < 0 for c in cost_weights):
            raise ValueError(f"cost_weights must be three non-negative numbers; got {cost_weights}")
        self.cost_weights = tuple(float(c) for c in cost_weights)
        if len(exploration) != 2 or any(e <= 0 for e in exploration):
            raise ValueError(f"exploration must be two positive standard deviations; got {exploration}")
        self.exploration = tuple(float(e) for e in exploration)

    @staticmethod
    def _vector(name: str, value: Sequence[float], size: int, as_t: dict) -> Tensor:
        t = torch.as_tensor(value, **as_t)
        if t.shape != (size,) or not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name} must be {size} finite numbers; got {value}")
        return t

    @property
    def outcome_names(self) -> tuple[str, ...]:
        return ("via_dx", "via_dy", "goal_dx", "goal_dy", "effort")

    # ------------------------------------------------------------------ contexts

    def sample_contexts(self, n: int, *, generator: torch.Generator) -> Tensor:
        """``n x 2`` via points drawn uniformly from :attr:`via_box`."""
        if not isinstance(n, int) or n < 0:
            raise ValueError(f"n must be a non-negative integer; got {n!r}")
        u = torch.rand(n, 2, generator=generator, dtype=self.dtype).to(self.device)
        return self.via_box[0] + u * (self.via_box[1] - self.via_box[0])

    def context_features(self, contexts: Tensor) -> Tensor:
        """``n x 3`` features ``(1, (s - centre) / half_size)`` of ``n x 2`` via points."""
        contexts = self._check_contexts(contexts)
        centre = (self.via_box[0] + self.via_box[1]) / 2
        half = (self.via_box[1] - self.via_box[0]) / 2
        scaled = (contexts - centre.to(contexts)) / half.to(contexts)
        return torch.cat([torch.ones_like(scaled[:, :1]), scaled], dim=-1)

    def _check_contexts(self, contexts: Tensor) -> Tensor:
        contexts = as_tensor("contexts", contexts, ndim=2)
        if contexts.shape[1] != 2:
            raise ValueError(f"contexts must have shape n x 2 (via points); got {tuple(contexts.shape)}")
        check_finite("contexts", contexts)
        return contexts

    # ------------------------------------------------------------------ policy

    def initial_policy(self) -> tuple[Tensor, Tensor]:
        """``(W0, Sigma0)``: the arm moves smoothly from the start to the neutral posture.

        ``W0`` (``p x 3``) sets every joint's goal angle to :attr:`neutral_posture` and all
        basis weights to zero, whatever the via point; ``Sigma0`` is diagonal with the
        :attr:`exploration` variances.
        """
        W0 = torch.zeros(self.joints, 1 + self.basis, 3, dtype=self.dtype, device=self.device)
        W0[:, 0, 0] = self.neutral_posture
        std = torch.full((self.joints, 1 + self.basis), self.exploration[1], dtype=self.dtype, device=self.device)
        std[:, 0] = self.exploration[0]
        return W0.reshape(self.parameter_dim, 3), torch.diag(std.reshape(-1) ** 2)

    # ------------------------------------------------------------------ execution

    def joint_paths(self, parameters: Tensor) -> DMPTrajectory:
        """The DMP rollout of ``n x p`` parameters: a :class:`~rewardgp.tasks.dmp.DMPTrajectory` (``n x T x J``)."""
        parameters = as_tensor("parameters", parameters, ndim=2)
        if parameters.shape[1] != self.parameter_dim:
            raise ValueError(f"parameters must have shape n x {self.parameter_dim}; got {tuple(parameters.shape)}")
        blocks = parameters.reshape(-1, self.joints, 1 + self.basis)
        return self.dmp.rollout(self.start_posture.to(parameters), blocks[..., 0], blocks[..., 1:])

    def execute(self, contexts: Tensor, parameters: Tensor) -> Rollouts:
        """Execute ``n x p`` parameters for ``n x 2`` via points.

        The end effector's positions at the via time and at the end are computed by
        pytorch-kinematics from the arm's URDF (:meth:`PlanarArm.end_effector`). Only these two
        postures per rollout go through it, which keeps it cheap (1000 rollouts in about 10 ms
        forward, 20 ms with the backward pass, on one thread); there is no second,
        closed-form kinematics path in the library (the tests and
        ``benchmarks/via_point_task.py`` check pytorch-kinematics against one).

        Returns:
            :class:`Rollouts` with ``paths`` the ``n x T x J`` joint angles (``T = steps + 1``),
            differentiable in ``parameters``.
        """
        contexts = self._check_contexts(contexts)
        parameters = as_tensor("parameters", parameters, ndim=2)
        check_same_length("contexts", contexts, "parameters", parameters)
        check_finite("parameters", parameters)
        trajectory = self.joint_paths(parameters)
        q = trajectory.positions
        ee = self.arm.end_effector(q[:, [self.via_step, -1]])  # n x 2 x 2
        via_offset = ee[:, 0] - contexts.to(ee)
        goal_offset = ee[:, 1] - self.goal.to(ee)
        effort = self.dmp.dt * (trajectory.accelerations[:, :-1] ** 2).sum(dim=(1, 2))
        outcomes = torch.cat([via_offset, goal_offset, effort[:, None]], dim=-1)
        return Rollouts(contexts=contexts, parameters=parameters, outcomes=outcomes, paths=q)

    @property
    def raw_outcome_names(self) -> tuple[str, ...]:
        return ("ee_x", "ee_y")

    def raw_outcomes(self, rollouts: Rollouts, *, samples: int = RAW_SAMPLES) -> Tensor:
        """The end effector's path, ``n x L x 2`` (m): pytorch-kinematics at every recorded
        posture of ``rollouts.paths`` (``n x T x J``), linearly resampled to ``L = samples``
        times from the start to the end (differentiable)."""
        if rollouts.paths is None or rollouts.paths.shape[-1] != self.joints:
            raise ValueError(f"rollouts must carry paths of {self.joints} joint angles; got none or others")
        return resample(self.arm.end_effector(rollouts.paths), samples)

    def reward_of_outcomes(self, outcomes: Tensor) -> Tensor:
        """The true reward ``R(o)`` of ``n x 5`` outcomes, ``n`` (see the class docstring)."""
        outcomes = as_tensor("outcomes", outcomes, ndim=2)
        if outcomes.shape[1] != self.outcome_dim:
            raise ValueError(f"outcomes must have shape n x {self.outcome_dim}; got {tuple(outcomes.shape)}")
        c_via, c_goal, c_effort = self.cost_weights
        return -(
            c_via * outcomes[:, 0:2].pow(2).sum(-1)
            + c_goal * outcomes[:, 2:4].pow(2).sum(-1)
            + c_effort * outcomes[:, 4]
        )

    def reward_terms(self, outcomes: Tensor) -> Tensor:
        """``n x 3`` weighted cost terms (via, goal, effort) whose sum is ``-R(o)``."""
        c_via, c_goal, c_effort = self.cost_weights
        return torch.stack(
            [
                c_via * outcomes[:, 0:2].pow(2).sum(-1),
                c_goal * outcomes[:, 2:4].pow(2).sum(-1),
                c_effort * outcomes[:, 4],
            ],
            dim=-1,
        )

    def true_reward(self, rollouts: Rollouts) -> Tensor:
        """``n`` true rewards of the rollouts' outcomes."""
        return self.reward_of_outcomes(rollouts.outcomes)

    # ------------------------------------------------------------------ pictures

    def plot(
        self, rollouts: Rollouts, *, ax: Any = None, postures: int = 3, max_paths: int = 50, title: str | None = None
    ) -> Any:
        """Sampled end-effector paths, a few arm postures, the via points and the goal.

        Args:
            rollouts: Rollouts of this task (with ``paths``).
            ax: A matplotlib ``Axes`` to draw into; a new figure when ``None``.
            postures: For this many rollouts, draw the arm at the start, the via time and the end.
            max_paths: Draw at most this many rollouts (the first ones).
            title: The axes' title.

        Returns:
            The matplotlib ``Figure``.
        """
        import matplotlib.pyplot as plt
        from matplotlib.collections import LineCollection
        from matplotlib.patches import Circle, Rectangle

        if rollouts.paths is None:
            raise ValueError("rollouts must carry paths (joint angles) to be plotted; got paths=None")
        if ax is None:
            fig, ax = plt.subplots(figsize=(6, 5))
        else:
            fig = ax.figure
        shown = rollouts[: max(0, max_paths)]
        with torch.no_grad():
            points = self.arm.joint_positions(shown.paths.to(self.dtype)).cpu()  # n x T x (J + 1) x 2
        contexts = shown.contexts.detach().cpu()
        box = self.via_box.cpu()
        ax.add_patch(Circle((0, 0), self.arm.reach, fill=False, ls=":", lw=0.8, color="0.6"))
        ax.add_patch(
            Rectangle(tuple(box[0].tolist()), *(box[1] - box[0]).tolist(), fill=False, ls="--", lw=0.8, color="tab:red")
        )
        start = points[0, 0] if len(shown) else self.arm.joint_positions(self.start_posture).cpu()
        ax.plot(start[:, 0], start[:, 1], "-o", color="k", lw=2, ms=3, label="start posture")
        colours = plt.cm.viridis(torch.linspace(0, 1, max(len(shown), 1)).numpy())
        if len(shown):
            # One collection for all paths and one for their via-time points: an artist per rollout
            # made the plot a third of a run's logging time (benchmarks/demo_speed.py).
            ee = points[:, :, -1].numpy()  # n x T x 2
            ax.add_collection(LineCollection(ee, colors=colours, linewidths=1, alpha=0.6, label="end-effector paths"))
            ax.scatter(ee[:, self.via_step, 0], ee[:, self.via_step, 1], color=colours, s=9, zorder=2)
        for i in range(min(postures, len(shown))):
            for t, shade in ((self.via_step, "0.55"), (-1, "0.3")):
                arm = points[i, t]
                ax.plot(arm[:, 0], arm[:, 1], "-o", color=shade, lw=1.2, ms=2)
        if len(shown):
            ax.scatter(contexts[:, 0], contexts[:, 1], marker="x", color="tab:red", s=25, label="via points", zorder=3)
        goal = self.goal.cpu()
        ax.scatter([goal[0]], [goal[1]], marker="*", color="tab:green", s=160, label="goal", zorder=3)
        reach = self.arm.reach
        ax.set_xlim(-reach * 1.05, reach * 1.05)
        ax.set_ylim(-reach * 0.45, reach * 1.05)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.legend(loc="lower left", fontsize=7)
        if title is not None:
            ax.set_title(title)
        return fig

    def marker_legend(self) -> list[tuple[str, str]]:
        """What the coloured markers of :meth:`render` mean: ``(hex colour, meaning)`` pairs."""
        from rewardgp.tasks.arm import MARKER_COLOURS

        hex_colour = ["#" + "".join(f"{round(255 * c):02x}" for c in rgba[:3]) for rgba in MARKER_COLOURS[:2]]
        return [(hex_colour[0], "via point (pass it mid-way)"), (hex_colour[1], "goal (end there)")]

    def render(self, rollouts: Rollouts, index: int = 0, **kwargs: Any) -> Any:
        """MuJoCo frames of one rollout with its via point (red) and the goal (green).

        Args:
            rollouts: Rollouts of this task (with ``paths``).
            index: Which rollout.
            **kwargs: Passed to :meth:`PlanarArm.render` (``width``, ``height``, ``every``,
                ``centre``, ``extent``); the view is that of :meth:`plot` by default.

        Returns:
            ``frames x H x W x 3`` uint8 array.
        """
        if rollouts.paths is None:
            raise ValueError("rollouts must carry paths (joint angles) to be rendered; got paths=None")
        one = rollouts[index]
        markers = torch.stack([one.contexts[0].detach().cpu(), self.goal.cpu().to(one.contexts.dtype)])
        reach = self.arm.reach
        kwargs.setdefault("centre", (0.0, 0.3 * reach))
        kwargs.setdefault("extent", 1.5 * reach)
        return self.arm.render(one.paths[0], markers=markers, **kwargs)


@dataclass(frozen=True)
class PolicyMeanOptimum:
    """What :func:`optimise_policy_mean` found.

    Attributes:
        weights: ``p x k`` the best mean weights ``W`` found.
        mean_reward: Mean true reward of the deterministic policy ``omega = W phi(s)`` over the contexts.
        initial_mean_reward: The same for the starting ``W0``.
        result: The optimiser's :class:`~rewardgp.optim.OptimizeResult` (of the negative mean reward).
    """

    weights: Tensor
    mean_reward: float
    initial_mean_reward: float
    result: OptimizeResult


def optimise_policy_mean(
    task: EpisodicTask,
    contexts: Tensor,
    *,
    W0: Tensor | None = None,
    max_iter: int = 1000,
    restarts: int = 0,
    restart_std: float = 0.5,
    generator: torch.Generator | None = None,
) -> PolicyMeanOptimum:
    """The policy class's direct optimum: the best linear-in-context mean ``W phi(s)``.

    Maximises ``mean_i R(execute(s_i, W phi(s_i)))`` over ``W`` by L-BFGS through the
    differentiable task (:func:`rewardgp.optim.minimize`), with the true reward. This is the
    ceiling a policy search in the class ``N(W phi(s), Sigma)`` can approach as ``Sigma``
    shrinks (the deterministic mean; a sampled policy with ``Sigma > 0`` does worse). The
    optimisation is not convex; restarts perturb ``W0`` and the best start is polished.

    Args:
        task: The task (its ``execute`` must be differentiable in the parameters).
        contexts: ``n x c`` contexts to average over (evaluate the result on fresh ones).
        W0: ``p x k`` start; the task's initial policy mean by default.
        max_iter: L-BFGS iterations of the final run.
        restarts: Further random starts, ``W0`` plus ``N(0, restart_std^2)`` times the
            initial policy's standard deviations in the constant column.
        restart_std: Scale of the restarts' perturbation.
        generator: Randomness for the restarts.

    Returns:
        A :class:`PolicyMeanOptimum`.
    """
    init, covariance = task.initial_policy()
    W0 = init if W0 is None else as_tensor("W0", W0, ndim=2)
    if W0.shape != init.shape:
        raise ValueError(f"W0 must have shape {tuple(init.shape)} (p x k); got {tuple(W0.shape)}")
    features = task.context_features(contexts)
    std = covariance.diagonal().sqrt()

    def objective(params: dict[str, Tensor]) -> Tensor:
        return -task.true_reward(task.execute(contexts, features @ params["W"].T)).mean()

    def sample_init(g: torch.Generator | None) -> dict[str, Tensor]:
        W = W0.clone()
        noise = torch.randn(W.shape[0], generator=g, dtype=W.dtype).to(W.device)
        W[:, 0] = W[:, 0] + restart_std * std * noise
        return {"W": W}

    with torch.no_grad():
        initial = -float(objective({"W": W0}))
    result = minimize(
        objective,
        {"W": W0.detach().clone()},
        max_iter=max_iter,
        restarts=restarts,
        sample_init=sample_init,
        generator=generator,
    )
    return PolicyMeanOptimum(
        weights=result.params["W"], mean_reward=-result.value, initial_mean_reward=initial, result=result
    )
