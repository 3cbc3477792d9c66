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
there a short L-BFGS run reaches the basin and damped Newton steps (:func:`newton_polish`),
which reuse IOC's structured solve for ``H^-1 g``, make each example stationary, stopping per
trajectory when its Newton decrement is at the rounding level of its return.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from rewardgp._progress import progress as _progress
from rewardgp.irl._report import ObjectiveReport
from rewardgp.irl.ioc import (
    ControlTask,
    StageDerivatives,
    StageReward,
    Trajectories,
    TrueRewardTask,
    action_gradient,
    grad_and_hessian,
    laplace_terms,
    linearize,
)
from rewardgp.optim import Interval, minimize

#: L-BFGS iterations of :func:`optimize_controls` on its own.
LBFGS_ITERATIONS = 1000
#: L-BFGS iterations of :func:`optimize_controls` before Newton steps (a task's ``newton_steps``):
#: enough to reach the basin Newton converges in. On driving (64 paths, aggressive) the best of 4
#: starts per scene returned the same to 9 digits after 100 as after 1000, for a tenth of the time
#: (README, "Continuous inverse optimal control").
LBFGS_ITERATIONS_BEFORE_NEWTON = 100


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
    max_iter: int | None = None,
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
        max_iter: L-BFGS iterations; ``None``: :data:`LBFGS_ITERATIONS`, or
            :data:`LBFGS_ITERATIONS_BEFORE_NEWTON` where Newton steps follow.
        tolerance_grad: Stop when every gradient entry is below this.
        bounded: Keep controls inside the task's ``control_bound`` (if any) by a box transform.
        newton_steps: Damped Newton steps after L-BFGS (:func:`newton_polish`, at most; each
            trajectory stops when stationary); by default the task's ``newton_steps``
            attribute, or none. Not used with a control bound.
        progress: Show progress, one step per objective evaluation, then one per Newton step
            (``None``: unless ``REWARDGP_PROGRESS=0``).
        desc: What the progress line calls this.

    Returns:
        ``N x T x d_u`` optimised controls (detached).
    """
    bound = getattr(task, "control_bound", None) if bounded else None
    constraints = {"u": Interval(-bound, bound)} if bound is not None else None
    starts = starts.detach()
    steps = getattr(task, "newton_steps", 0) if newton_steps is None else newton_steps
    steps = steps if bound is None else 0
    if max_iter is None:
        max_iter = LBFGS_ITERATIONS_BEFORE_NEWTON if steps else LBFGS_ITERATIONS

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
    if steps:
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
        tolerance: A trajectory stops when every entry of its gradient is below this; the
            steps stop when all have.
        progress: Show progress, one step per Newton step (``None``: unless ``REWARDGP_PROGRESS=0``).
        desc: What the progress line calls this.
    """
    bar = _progress(steps, desc=desc, enabled=progress, unit="step")
    starts, u = trajectories.starts.detach(), trajectories.controls.detach().clone()
    N = u.shape[0]
    damping = torch.zeros(N, dtype=u.dtype, device=u.device)
    with torch.no_grad():
        current = reward.returns(task, Trajectories(starts, u))
    active = torch.arange(N, device=u.device)
    for _ in range(steps):
        if active.numel() == 0:
            break
        # Trajectories are independent: each step works on those not yet stationary only.
        x0, ua = starts[active], u[active]
        lin = linearize(task, Trajectories(x0, ua))
        with torch.no_grad():
            states = task.rollout(x0, ua)
        stage = stage_derivatives_in_state(task, reward, states, ua)
        gradient = action_gradient(stage, lin).abs().amax((1, 2))
        damp, best = damping[active], current[active]
        # Raise the damping where -H + damping I is not positive definite until it is.
        floor = 1e-6 * stage.huu.diagonal(dim1=-2, dim2=-1).abs().mean((1, 2)).clamp_min(1e-12)
        for _ in range(30):
            terms = laplace_terms(stage, lin, dummy=damp, solve=True)
            if bool(terms.feasible.all()):
                break
            damp = torch.where(terms.feasible, damp, torch.maximum(10.0 * damp, floor))
        # The Newton decrement -1/2 g^T H^-1 g (with the damping at most its floor, as good as
        # undamped) predicts the step's gain; at the rounding level of the return (16 ulps) no
        # step can raise it, and the trajectory is done, as it is below the gradient tolerance.
        rounding = 16 * torch.finfo(u.dtype).eps * best.abs().clamp_min(1.0)
        settled = terms.feasible & (damp <= floor) & (-0.5 * terms.quadratic <= rounding)
        done = (gradient <= tolerance) | settled
        h = torch.where(terms.feasible[:, None, None], terms.h, torch.zeros_like(terms.h))
        improved = done.clone()  # a finished trajectory takes no step
        new_u = ua.clone()
        for a in (1.0, 0.5, 0.25, 0.125):
            candidate = ua - a * h
            with torch.no_grad():
                value = reward.returns(task, Trajectories(x0, candidate))
            better = terms.feasible & ~improved & (value > best)
            new_u[better] = candidate[better]
            best = torch.where(better, value, best)
            improved |= better
        u[active], current[active] = new_u, best
        damping[active] = torch.where(improved, damp / 10.0, torch.maximum(10.0 * damp, floor))
        active = active[~done]
        bar.update(1)
    bar.close()
    return Trajectories(starts, u)


def stage_derivatives_in_state(
    task: ControlTask, reward: StageReward, states: Tensor, controls: Tensor
) -> StageDerivatives:
    """The stage reward's gradient and Hessian in the state and the control, by autograd on
    ``x -> reward.state(task.reward_inputs(x))`` directly.

    The same derivatives as :func:`rewardgp.irl.ioc.stage_derivatives` of
    :func:`rewardgp.irl.ioc.input_derivatives` (the chain rule's ``J^T H_z J + sum_k g_k H_k`` is
    the Hessian of the composition), without their graph to the reward's parameters: one
    backward pass per state dimension instead of one per pair of reward input and state
    dimension (16 instead of 102 for driving), which is what a Newton step of trajectory
    optimisation needs.

    Args:
        task: The task (its ``reward_inputs``).
        reward: The stage reward.
        states: ``N x T x d_x`` states ``x_1..x_T``.
        controls: ``N x T x d_u``.
    """
    with torch.enable_grad():
        x = states.detach().requires_grad_(True)
        (gx,) = torch.autograd.grad(reward.state(task.reward_inputs(x)).sum(), x, create_graph=True)
        rows = []
        for i in range(x.shape[-1]):
            row = None
            if gx.requires_grad:
                (row,) = torch.autograd.grad(gx[..., i].sum(), x, retain_graph=True, allow_unused=True)
            rows.append(torch.zeros_like(x) if row is None else row)
    gu, huu = grad_and_hessian(reward.control, controls, False)
    return StageDerivatives(gx=gx.detach(), gu=gu, hxx=torch.stack(rows, dim=-2), huu=huu)


def best_of_starts(
    task: ControlTask,
    reward: StageReward,
    starts: Tensor,
    inits: Tensor,
    *,
    max_iter: int | None = None,
    progress: bool | None = None,
    desc: str = "trajectory optimisation",
) -> Tensor:
    """For each start, optimise from each of ``R`` initial action sequences; keep the best.

    Args:
        task: The dynamics and reward inputs.
        reward: The reward to maximise.
        starts: ``N x d_x``.
        inits: ``R x N x T x d_u`` initial controls.
        max_iter: L-BFGS iterations (:func:`optimize_controls`).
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
