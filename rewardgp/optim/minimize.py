"""The one autograd minimiser that REPS, GPIRL and continuous IOC share.

Parameters are named tensors; positivity and box constraints are transforms
(:mod:`rewardgp.optim.transforms`), so L-BFGS with a strong-Wolfe line search works on
unconstrained values. Random restarts run at a loose tolerance and the best one is then
finished at the tight tolerance (Levine et al. 2011 do this for GPIRL).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import torch
from torch import Tensor

from rewardgp.optim.transforms import Constraint, Unconstrained

Objective = Callable[[dict[str, Tensor]], Tensor]


@dataclass(frozen=True)
class OptimizeResult:
    """What one call of :func:`minimize` found.

    Attributes:
        value: The objective at ``params`` (a float).
        params: The constrained parameters at the minimum, detached, by name.
        iterations: L-BFGS iterations of the run that produced ``params`` (the polishing
            run after restarts).
        evaluations: Objective evaluations summed over all runs, restarts included.
        converged: Whether the final run stopped on a tolerance rather than on a budget
            or a non-finite value.
        reason: Why the final run stopped, in words.
        restart_values: The objective reached by each start (the given initial value
            first), before polishing; empty when no restarts were asked for.
        values: The objective at every evaluation of the final run, in order.
    """

    value: float
    params: dict[str, Tensor]
    iterations: int
    evaluations: int
    converged: bool
    reason: str
    restart_values: tuple[float, ...] = ()
    values: tuple[float, ...] = field(default=(), repr=False)


@dataclass(frozen=True)
class _Run:
    value: float
    z: dict[str, Tensor]
    iterations: int
    evaluations: int
    reason: str
    converged: bool
    values: tuple[float, ...]


def minimize(
    objective: Objective,
    init: Mapping[str, Tensor],
    *,
    constraints: Mapping[str, Constraint] | None = None,
    max_iter: int = 500,
    tolerance_grad: float = 1e-9,
    tolerance_change: float = 1e-12,
    history_size: int = 20,
    restarts: int = 0,
    sample_init: Callable[[torch.Generator | None], Mapping[str, Tensor]] | None = None,
    restart_max_iter: int = 50,
    restart_tolerance_grad: float = 1e-4,
    generator: torch.Generator | None = None,
) -> OptimizeResult:
    """Minimise ``objective`` over named, optionally constrained, tensors by L-BFGS.

    Args:
        objective: Maps a dict of constrained parameters (the names of ``init``) to a
            scalar tensor, differentiable in them.
        init: The starting value of each parameter (any shape; dtype and device are
            kept). Constrained ones must lie strictly inside their set.
        constraints: A :class:`Constraint` per parameter name; the rest are free.
        max_iter: L-BFGS iterations of the final run.
        tolerance_grad: Stop when the largest gradient entry (unconstrained) is below this.
        tolerance_change: Stop when a step changes the value or the parameters less.
        history_size: L-BFGS memory.
        restarts: Further random starts besides ``init``; each runs at the loose
            ``restart_*`` settings, and the best start is finished at the tight ones.
        sample_init: Draws a start (constrained values by name) from a generator; by
            default ``init`` is perturbed by a standard normal in unconstrained space.
        restart_max_iter: L-BFGS iterations of each start before polishing.
        restart_tolerance_grad: Gradient tolerance of each start before polishing.
        generator: The source of randomness for the restarts.

    Returns:
        An :class:`OptimizeResult` for the best start.
    """
    constraints = dict(constraints or {})
    unknown = set(constraints) - set(init)
    if unknown:
        raise ValueError(f"constraints name parameters not in init: {sorted(unknown)}")
    if not init:
        raise ValueError("init must name at least one parameter; got none")
    if restarts < 0:
        raise ValueError(f"restarts must be >= 0; got {restarts}")
    transforms = {name: constraints.get(name, Unconstrained()) for name in init}
    z0 = _to_unconstrained(init, transforms)

    if restarts == 0:
        best = _lbfgs(objective, z0, transforms, max_iter, tolerance_grad, tolerance_change, history_size)
        return _result(best, transforms, best.evaluations, ())

    starts = [z0]
    for _ in range(restarts):
        if sample_init is not None:
            starts.append(_to_unconstrained(sample_init(generator), transforms))
        else:
            starts.append(
                {
                    name: z + torch.randn(z.shape, generator=generator, dtype=z.dtype, device="cpu").to(z.device)
                    for name, z in z0.items()
                }
            )
    runs = [
        _lbfgs(objective, z, transforms, restart_max_iter, restart_tolerance_grad, tolerance_change, history_size)
        for z in starts
    ]
    finite = [run for run in runs if torch.isfinite(torch.tensor(run.value))]
    seed = min(finite, key=lambda run: run.value) if finite else runs[0]
    best = _lbfgs(objective, seed.z, transforms, max_iter, tolerance_grad, tolerance_change, history_size)
    evaluations = sum(run.evaluations for run in runs) + best.evaluations
    return _result(best, transforms, evaluations, tuple(run.value for run in runs))


def _to_unconstrained(values: Mapping[str, Tensor], transforms: Mapping[str, Constraint]) -> dict[str, Tensor]:
    out = {}
    for name, transform in transforms.items():
        if name not in values:
            raise ValueError(f"a start must give every parameter; {name!r} is missing")
        x = torch.as_tensor(values[name]).detach()
        if not x.is_floating_point():
            raise ValueError(f"parameter {name!r} must be a floating-point tensor; got {x.dtype}")
        transform.check(name, x)
        out[name] = transform.inverse(x).clone()
    return out


def _constrained(z: Mapping[str, Tensor], transforms: Mapping[str, Constraint]) -> dict[str, Tensor]:
    return {name: transforms[name].forward(value) for name, value in z.items()}


def _lbfgs(
    objective: Objective,
    z0: Mapping[str, Tensor],
    transforms: Mapping[str, Constraint],
    max_iter: int,
    tolerance_grad: float,
    tolerance_change: float,
    history_size: int,
) -> _Run:
    z = {name: value.detach().clone().requires_grad_(True) for name, value in z0.items()}
    params = list(z.values())
    optimizer = torch.optim.LBFGS(
        params,
        lr=1.0,
        max_iter=max_iter,
        max_eval=max(2 * max_iter, 25),
        tolerance_grad=tolerance_grad,
        tolerance_change=tolerance_change,
        history_size=history_size,
        line_search_fn="strong_wolfe",
    )
    values: list[float] = []

    def closure() -> Tensor:
        optimizer.zero_grad(set_to_none=False)
        loss = objective(_constrained(z, transforms))
        if loss.dim() != 0:
            raise ValueError(f"objective must return a scalar; got shape {tuple(loss.shape)}")
        value = loss.item()
        values.append(value)
        if not torch.isfinite(loss):
            # L-BFGS's line search cannot recover from a non-finite value: a zero
            # gradient makes it stop here, and the reason is reported below.
            for p in params:
                p.grad = torch.zeros_like(p)
            return loss.detach()
        loss.backward()
        return loss

    with torch.enable_grad():  # callers may sit inside no_grad (an acquisition function, say)
        optimizer.step(closure)
        # One more evaluation at the final point gives its exact value and gradient.
        final = closure()
    state = optimizer.state[params[0]]
    iterations = int(state.get("n_iter", 0))
    value = final.item()
    grad_max = max(float(p.grad.abs().max()) if p.grad is not None else 0.0 for p in params)
    evaluations = len(values)
    if not torch.isfinite(final):
        reason, converged = "non-finite objective", False
    elif grad_max <= tolerance_grad:
        reason, converged = f"gradient below tolerance ({grad_max:.2e} <= {tolerance_grad:.0e})", True
    elif iterations >= max_iter:
        reason, converged = f"iteration budget reached ({max_iter})", False
    elif int(state.get("func_evals", 0)) >= optimizer.defaults["max_eval"]:
        reason, converged = "evaluation budget reached", False
    else:
        reason, converged = f"change below tolerance ({tolerance_change:.0e})", True
    return _Run(
        value=value,
        z={name: t.detach().clone() for name, t in z.items()},
        iterations=iterations,
        evaluations=evaluations,
        reason=reason,
        converged=converged,
        values=tuple(values),
    )


def _result(
    run: _Run, transforms: Mapping[str, Constraint], evaluations: int, restart_values: tuple[float, ...]
) -> OptimizeResult:
    with torch.no_grad():
        params = {name: t.detach() for name, t in _constrained(run.z, transforms).items()}
    return OptimizeResult(
        value=run.value,
        params=params,
        iterations=run.iterations,
        evaluations=evaluations,
        converged=run.converged,
        reason=run.reason,
        restart_values=restart_values,
        values=run.values,
    )
