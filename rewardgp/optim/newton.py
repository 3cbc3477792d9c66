"""Damped Newton for a batch of small, smooth, convex problems with exact derivatives.

:func:`~rewardgp.optim.minimize` drives L-BFGS through autograd, which suits objectives
with many parameters and no closed-form Hessian (GPIRL, IOC, the GP's evidence). A dual
with a handful of variables and a closed-form Hessian, the REPS dual for one, is solved
in a few Newton steps, where each L-BFGS iteration would cost several autograd passes for
the same arithmetic (``benchmarks/reps_speed.py`` measures the difference). The problems
of a batch are independent: each takes its own step and its own step length, and the
batch stops when every problem has converged. A constraint is the caller's
reparametrisation (REPS steps its temperature in its logarithm).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from rewardgp.optim.minimize import OptimizeResult

#: ``x -> (value, gradient, Hessian)`` of ``b`` problems: ``b``, ``b x d``, ``b x d x d``.
Derivatives = Callable[[Tensor], tuple[Tensor, Tensor, Tensor]]

_ARMIJO = 1e-4  # sufficient decrease: f(x + t s) <= f(x) + c t g^T s
_BACKTRACKS = 40  # halvings of the step before giving up on a descent direction
_ROUNDING_CHECK = 4  # iterations before a problem may stop on a decrement at rounding (float32)
_DAMPING = 1e-10  # Levenberg damping, relative to the largest curvature, of a singular Hessian


def newton(
    derivatives: Derivatives,
    x0: Tensor,
    *,
    max_iter: int = 100,
    tolerance_grad: float = 1e-9,
    max_step: float | None = None,
    regularisation: float = 0.0,
    final_step: bool = False,
) -> OptimizeResult:
    """Minimise ``b`` independent convex functions of ``d`` variables by damped Newton.

    Each iteration solves ``H s = -g`` (a singular ``H``, as in a direction in which the
    function is flat, is damped to ``H + mu I`` with ``mu`` a tiny multiple of its largest
    diagonal entry), then halves the step of each problem until its Armijo condition
    holds. A problem has converged when its largest gradient entry is below
    ``tolerance_grad``, or when its Newton decrement ``-g^T s`` is at the rounding level
    of its value (which is where float32 stops).

    Args:
        derivatives: The value (``b``), gradient (``b x d``) and a positive semi-definite
            Hessian (``b x d x d``; a Gauss-Newton-like approximation that is exact at the
            minimum keeps the convergence quadratic) at ``x`` (``b x d``). The Hessian is
            the solver's to overwrite (its damping goes onto its diagonal in place).
        x0: ``b x d`` starting points.
        max_iter: Newton iterations.
        tolerance_grad: Stop when the largest gradient entry is below this.
        max_step: The largest change of any coordinate in a step that the line search
            rejected (the step is scaled down to it before it is halved), for problems whose
            curvature can vanish (a huge step); ``None`` for no limit.
        regularisation: ``c`` of the regularised Newton step ``(H + c |g|_inf I) s = -g``
            (Li, Fukushima, Qi and Yamashita 2004; Ueda and Yamashita 2010): the damping
            vanishes with the gradient, so the convergence stays quadratic, and far from the
            minimum, where ``H`` may be nearly singular, it bounds the step by about ``1 / c``.
        final_step: On convergence, also take the Newton step already solved at the last
            point, without evaluating where it lands: from a gradient ``g`` the next one is
            about ``C |g|^2`` (quadratic convergence), so a loose ``tolerance_grad`` gives a
            tight solution for one evaluation less. ``value`` stays the last evaluated one.

    Returns:
        An :class:`OptimizeResult` whose ``params["x"]`` is the ``b x d`` solution and whose
        ``value`` (and ``values``, one per evaluation) is the sum over the batch.
    """
    if x0.dim() != 2 or not x0.is_floating_point():
        raise ValueError(f"x0 must be a floating-point b x d tensor; got {x0.dtype} of shape {tuple(x0.shape)}")
    if max_iter < 0:
        raise ValueError(f"max_iter must be >= 0; got {max_iter}")
    if max_step is not None and not max_step > 0:
        raise ValueError(f"max_step must be > 0 or None; got {max_step}")
    if not regularisation >= 0:
        raise ValueError(f"regularisation must be >= 0; got {regularisation}")
    rounding = 16 * torch.finfo(x0.dtype).eps
    with torch.no_grad():
        x = x0.detach()
        f, g, h = derivatives(x)
        values = [f]
        iterations, reason, converged = 0, f"iteration budget reached ({max_iter})", False
        if not math.isfinite(float(f.sum()) + float(g.sum())):  # a nan or inf anywhere
            return _result(x, f, values, 0, False, "non-finite objective at the start")
        slack = rounding * f.abs().clamp_min(1.0)  # value changes below this are rounding
        flat = rounding * slack
        while True:
            g_rows = g.abs().amax(-1)
            gmax = float(g_rows.max())
            newton_step = _solve(h, g, regularisation * g_rows if regularisation else None)  # the step is minus this
            decrement = torch.linalg.vecdot(g, newton_step)  # g^T H^{-1} g
            if gmax <= tolerance_grad:
                reason, converged = f"gradient below tolerance ({gmax:.2e} <= {tolerance_grad:.0e})", True
            elif iterations >= _ROUNDING_CHECK and not bool(((g_rows > tolerance_grad) & (decrement > flat)).any()):
                reason, converged = "each problem's gradient below tolerance or its Newton decrement at rounding", True
            if converged:
                if final_step:
                    x = x - newton_step
                    reason += ", then one unevaluated Newton step"
                break
            if iterations >= max_iter:
                break
            iterations += 1
            x_try = x - newton_step
            f_try, g_try, h_try = derivatives(x_try)
            values.append(f_try)
            accept = f_try <= torch.add(f + slack, decrement, alpha=-_ARMIJO)  # NaN is never accepted
            if not bool(accept.all()):
                keep = accept
                if max_step is not None:  # a step that went too far is first cut to max_step
                    longest = newton_step.abs().amax(-1, keepdim=True)
                    newton_step = newton_step / (longest / max_step).clamp_min(1.0)
                    decrement = (g * newton_step).sum(-1)
                    keep = accept | (longest.squeeze(-1) > max_step)
                t = torch.where(keep, 1.0, 0.5).to(f)
                for _ in range(_BACKTRACKS):
                    x_try = x - t.unsqueeze(-1) * newton_step
                    f_try, g_try, h_try = derivatives(x_try)
                    values.append(f_try)
                    accept = f_try <= f + slack - _ARMIJO * t * decrement
                    if bool(accept.all()):
                        break
                    t = torch.where(accept, t, 0.5 * t)
                else:
                    reason = "line search found no decrease"
                    break
            x, f, g, h = x_try, f_try, g_try, h_try
    return _result(x, f, values, iterations, converged, reason)


def _solve(h: Tensor, g: Tensor, damping: Tensor | None) -> Tensor:
    """``(H + damping I)^{-1} g`` (``damping``: ``b`` or ``None``), damped further where singular."""
    if h.shape[-1] == 1:  # one variable: a division (zero curvature: a huge step, see max_step)
        curvature = h[..., 0] if damping is None else h[..., 0] + damping.unsqueeze(-1)
        return g / curvature.clamp_min(torch.finfo(h.dtype).tiny ** 0.5)
    if damping is not None:
        h.diagonal(dim1=-2, dim2=-1).add_(damping.unsqueeze(-1))
    solution, info = torch.linalg.solve_ex(h, g)
    if bool(info.any()):
        eye = torch.eye(h.shape[-1], dtype=h.dtype, device=h.device)
        mu = _DAMPING * torch.diagonal(h, dim1=-2, dim2=-1).amax(-1).clamp_min(torch.finfo(h.dtype).tiny)
        for _ in range(12):
            chol, info = torch.linalg.cholesky_ex(h + mu[..., None, None] * eye)
            if not bool(info.any()):
                break
            mu = torch.where(info > 0, 100 * mu, mu)
        solution = torch.cholesky_solve(g.unsqueeze(-1), chol).squeeze(-1)
    return solution


def _result(
    x: Tensor, f: Tensor, values: list[Tensor], iterations: int, converged: bool, reason: str
) -> OptimizeResult:
    return OptimizeResult(
        value=float(f.sum()),
        params={"x": x},
        iterations=iterations,
        evaluations=len(values),
        converged=converged,
        reason=reason,
        values=tuple(torch.stack(values).sum(-1).tolist()),
    )
