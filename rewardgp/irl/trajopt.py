"""Trajectory optimisation for continuous IOC: demonstrations and the reward-loss metric.

Levine and Koltun 2012 (section 7) make examples by optimising the action sequence under the
true reward, from random initial controls ("locally optimal") or from a good global
initialisation ("globally optimal"; the reference code seeds it with a discretised solve, here
the best of many random starts). The metric is the *reward loss*: the true reward of paths
optimal under the true reward minus the true reward of paths optimised under the learned reward,
from the same start states.

All trajectories of a call are optimised together by the shared L-BFGS minimiser on the sum of
their (independent) objectives, which costs one batched rollout per evaluation. Where the
dynamics chain many steps (a double integrator behind a steering angle, as when driving) L-BFGS
approaches the optimum slowly and leaves gradients the Laplace likelihood would read as noise;
a few damped Newton steps (:func:`newton_polish`), which reuse IOC's structured solve for
``H^-1 g``, then make the examples stationary.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from rewardgp._progress import progress as _progress
from rewardgp.irl._report import ObjectiveReport
from rewardgp.irl.ioc import (
    ControlTask,
    StageReward,
    Trajectories,
    TrueRewardTask,
    action_gradient,
    input_derivatives,
    laplace_terms,
    linearize,
    stage_derivatives,
)
from rewardgp.optim import Interval, minimize


def task_reward(task: TrueRewardTask) -> StageReward:
    """The task's true reward as a :class:`StageReward` (its ``true_state_reward`` and
    ``true_control_reward``)."""
    return StageReward(task.true_state_reward, task.true_control_reward)


def optimize_controls(
    task: ControlTask,
    reward: StageReward,
    starts: Tensor,
    init_controls: Tensor,
    *,
    max_iter: int = 1000,
    tolerance_grad: float = 1e-9,
    bounded: bool = True,
    newton_steps: int | None = None,
    progress: bool | None = None,
    desc: str = "trajectory optimisation",
) -> Tensor:
    """Locally maximise the summed reward over each action sequence, from ``init_controls``.

    Args:
        task: The dynamics and reward inputs.
        reward: The reward to maximise.
        starts: ``N x d_x`` start states.
        init_controls: ``N x T x d_u`` initial controls (strictly inside the task's
            ``control_bound``, when it has one).
        max_iter: L-BFGS iterations.
        tolerance_grad: Stop when every gradient entry is below this.
        bounded: Keep controls inside the task's ``control_bound`` (if any) by a box transform.
        newton_steps: Damped Newton steps after L-BFGS (:func:`newton_polish`); by default the
            task's ``newton_steps`` attribute, or none. Not used with a control bound.
        progress: Show progress, one step per objective evaluation, then one per Newton step
            (``None``: unless ``REWARDGP_PROGRESS=0``).
        desc: What the progress line calls this.

    Returns:
        ``N x T x d_u`` optimised controls (detached).
    """
    bound = getattr(task, "control_bound", None) if bounded else None
    constraints = {"u": Interval(-bound, bound)} if bound is not None else None
    starts = starts.detach()

    def objective(params: dict[str, Tensor]) -> Tensor:
        return -reward.returns(task, Trajectories(starts, params["u"])).sum()

    with _progress(desc=desc, enabled=progress, unit="eval") as bar:
        result = minimize(
            ObjectiveReport(bar, None).wrap(objective),
            {"u": init_controls.detach()},
            constraints=constraints,
            max_iter=max_iter,
            tolerance_grad=tolerance_grad,
            tolerance_change=1e-15,
            history_size=50,
        )
    controls = result.params["u"]
    steps = getattr(task, "newton_steps", 0) if newton_steps is None else newton_steps
    if steps and bound is None:
        polished = newton_polish(
            task, reward, Trajectories(starts, controls), steps=steps, progress=progress, desc=f"{desc}: Newton"
        )
        controls = polished.controls
    return controls


def newton_polish(
    task: ControlTask,
    reward: StageReward,
    trajectories: Trajectories,
    *,
    steps: int = 10,
    tolerance: float = 1e-9,
    progress: bool | None = None,
    desc: str = "Newton polish",
) -> Trajectories:
    """Damped Newton steps ``u <- u - a H^-1 g`` on each trajectory's return, for stationarity.

    ``H^-1 g`` comes from :func:`rewardgp.irl.ioc.laplace_terms` (``H`` as IOC forms it, the
    dynamics' second derivative left out, so near a maximum this is Gauss-Newton). Each
    trajectory tries ``a = 1, 1/2, 1/4, 1/8`` and keeps the first that raises its return. A
    Levenberg-Marquardt term ``-lambda I`` in ``H`` grows tenfold for a trajectory until ``-H`` is
    positive definite, and after a step that found no improvement; it shrinks tenfold after one
    that did. A trajectory never gets worse.

    Args:
        task: The dynamics and reward inputs.
        reward: The reward to maximise.
        trajectories: Where to start (e.g. what L-BFGS found).
        steps: Newton steps at most.
        tolerance: Stop when every gradient entry is below this.
        progress: Show progress, one step per Newton step (``None``: unless ``REWARDGP_PROGRESS=0``).
        desc: What the progress line calls this.
    """
    bar = _progress(steps, desc=desc, enabled=progress, unit="step")
    starts, u = trajectories.starts.detach(), trajectories.controls.detach().clone()
    N = u.shape[0]
    damping = torch.zeros(N, dtype=u.dtype, device=u.device)
    with torch.no_grad():
        current = reward.returns(task, Trajectories(starts, u))
    for _ in range(steps):
        here = Trajectories(starts, u)
        lin = linearize(task, here)
        with torch.no_grad():
            states = task.rollout(starts, u)
        stage = stage_derivatives(reward, input_derivatives(task, states), u, create_graph=False)
        if float(action_gradient(stage, lin).abs().max()) <= tolerance:
            break
        # Raise the damping where -H + damping I is not positive definite until it is.
        floor = 1e-6 * stage.huu.diagonal(dim1=-2, dim2=-1).abs().mean((1, 2)).clamp_min(1e-12)
        for _ in range(30):
            terms = laplace_terms(stage, lin, dummy=damping, solve=True)
            if bool(terms.feasible.all()):
                break
            damping = torch.where(terms.feasible, damping, torch.maximum(10.0 * damping, floor))
        h = torch.where(terms.feasible[:, None, None], terms.h, torch.zeros_like(terms.h))
        improved = torch.zeros(N, dtype=torch.bool, device=u.device)
        new_u = u.clone()
        for a in (1.0, 0.5, 0.25, 0.125):
            candidate = u - a * h
            with torch.no_grad():
                value = reward.returns(task, Trajectories(starts, candidate))
            better = terms.feasible & ~improved & (value > current)
            new_u[better] = candidate[better]
            current = torch.where(better, value, current)
            improved |= better
        u = new_u
        damping = torch.where(improved, damping / 10.0, torch.maximum(10.0 * damping, floor))
        bar.update(1)
    bar.close()
    return Trajectories(starts, u)


def best_of_starts(
    task: ControlTask,
    reward: StageReward,
    starts: Tensor,
    inits: Tensor,
    *,
    max_iter: int = 1000,
    progress: bool | None = None,
    desc: str = "trajectory optimisation",
) -> Tensor:
    """For each start, optimise from each of ``R`` initial action sequences; keep the best.

    Args:
        task: The dynamics and reward inputs.
        reward: The reward to maximise.
        starts: ``N x d_x``.
        inits: ``R x N x T x d_u`` initial controls.
        max_iter: L-BFGS iterations.
        progress: Show progress (:func:`optimize_controls`).
        desc: What the progress line calls this.

    Returns:
        ``N x T x d_u``: per start, the optimised sequence with the highest return under ``reward``.
    """
    R, N = inits.shape[:2]
    flat_starts = starts.unsqueeze(0).expand(R, *starts.shape).reshape(R * N, -1)
    flat = optimize_controls(
        task,
        reward,
        flat_starts,
        inits.reshape(R * N, *inits.shape[2:]),
        max_iter=max_iter,
        progress=progress,
        desc=desc,
    )
    with torch.no_grad():
        returns = reward.returns(task, Trajectories(flat_starts, flat)).reshape(R, N)
    best = returns.argmax(0)
    return flat.reshape(R, N, *flat.shape[1:])[best, torch.arange(N)]


def initial_controls(task: TrueRewardTask, restarts: int, n: int, *, generator: torch.Generator | None) -> Tensor:
    """``R x n x T x d_u`` starts for :func:`best_of_starts`: zero controls first, then random ones."""
    random = task.sample_controls(restarts * n, generator=generator)
    random = random.reshape(restarts, n, *random.shape[1:])
    zero = torch.zeros_like(random[:1])
    return torch.cat([zero, random[: restarts - 1]], dim=0) if restarts > 1 else zero


def demonstrations(
    task: TrueRewardTask,
    n: int,
    *,
    optimal: str = "local",
    restarts: int = 16,
    generator: torch.Generator | None = None,
    starts: Tensor | None = None,
    progress: bool | None = None,
) -> Trajectories:
    """Examples optimised under the task's true reward.

    Args:
        task: The task, with its true reward and samplers.
        n: How many.
        optimal: ``"local"``: one optimisation from random initial controls, so the example is
            only locally optimal; ``"global"``: the best of ``restarts`` optimisations (zero
            controls and random ones).
        restarts: Starts per example for ``"global"``.
        generator: The source of randomness (start states and initial controls).
        starts: Given start states ``n x d_x`` instead of random ones.
        progress: Show progress (:func:`optimize_controls`; ``None``: unless ``REWARDGP_PROGRESS=0``).
    """
    if optimal not in ("local", "global"):
        raise ValueError(f"optimal must be 'local' or 'global'; got {optimal!r}")
    if n < 1:
        raise ValueError(f"n must be >= 1; got {n}")
    if starts is None:
        starts = task.sample_starts(n, generator=generator)
    truth = task_reward(task)
    desc = f"IOC examples ({n}, {optimal}ly optimal)"
    if optimal == "local":
        init = task.sample_controls(n, generator=generator)
        controls = optimize_controls(task, truth, starts, init, progress=progress, desc=desc)
    else:
        inits = initial_controls(task, restarts, n, generator=generator)
        controls = best_of_starts(task, truth, starts, inits, progress=progress, desc=desc)
    return Trajectories(starts, controls)


@dataclass(frozen=True)
class RewardLoss:
    """The reward loss of Levine and Koltun 2012 (section 7) from a set of start states.

    Attributes:
        optimal_return: ``N``, true return of the paths optimal under the true reward.
        learned_return: ``N``, true return of the paths optimal under the learned reward.
        optimal_paths: The paths optimal under the true reward.
        learned_paths: The paths optimal under the learned reward.
    """

    optimal_return: Tensor
    learned_return: Tensor
    optimal_paths: Trajectories
    learned_paths: Trajectories

    @property
    def loss(self) -> float:
        """Mean over starts of ``optimal_return - learned_return``."""
        return float((self.optimal_return - self.learned_return).mean())

    @property
    def relative(self) -> float:
        """``sum(optimal - learned) / |sum(optimal)|``, the reference code's normalised loss."""
        total = self.optimal_return.sum()
        return float((self.optimal_return - self.learned_return).sum() / total.abs().clamp_min(1e-12))


def reward_loss(
    task: TrueRewardTask,
    learned: StageReward,
    starts: Tensor,
    *,
    restarts: int = 8,
    generator: torch.Generator | None = None,
    optimal_paths: Trajectories | None = None,
    progress: bool | None = None,
) -> RewardLoss:
    """The reward loss of ``learned`` from ``starts`` (``N x d_x``).

    Both rewards are optimised from the same ``restarts`` initial action sequences per start
    (zero controls and random ones), each keeping its own best; the paths are then scored under
    the true reward. ``optimal_paths`` reuses paths already optimised under the true reward.
    ``progress`` shows each optimisation's progress (``None``: unless ``REWARDGP_PROGRESS=0``).
    """
    inits = initial_controls(task, restarts, starts.shape[0], generator=generator)
    truth = task_reward(task)
    n = starts.shape[0]
    if optimal_paths is None:
        desc = f"reward loss ({n} starts): the true reward's paths"
        optimal_paths = Trajectories(starts, best_of_starts(task, truth, starts, inits, progress=progress, desc=desc))
    desc = f"reward loss ({n} starts): the learned reward's paths"
    learned_paths = Trajectories(starts, best_of_starts(task, learned, starts, inits, progress=progress, desc=desc))
    with torch.no_grad():
        optimal_return = truth.returns(task, optimal_paths)
        learned_return = truth.returns(task, learned_paths)
    return RewardLoss(optimal_return, learned_return, optimal_paths, learned_paths)
