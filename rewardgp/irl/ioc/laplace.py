"""The Laplace likelihood of one demonstration by the structured, linear-time solve.

Levine and Koltun 2012, eq. 4: ``log P(u | r) ~ 1/2 g^T H^-1 g + 1/2 log|-H| - (T d_u / 2) log 2 pi``.
``h = H^-1 g`` and ``log|-H|`` come in time linear in ``T`` (section 5; the paper's appendix
solves the same system with a different recursion that needs invertible ``B_t``): ``-H`` is the
Hessian of a linear-quadratic control problem, so its block LDL^T factorisation eliminating
``u_T, u_{T-1}, ..., u_1`` in turn is the Riccati recursion of that problem. The pivots
``Q_uu,t`` give ``log|-H| = sum_t log|Q_uu,t|``, the gradient terms
``g^T (-H)^-1 g = sum_t q_u,t^T Q_uu,t^-1 q_u,t``, and ``-H`` is positive definite exactly when
every pivot is. Gradients with respect to the reward parameters are taken by autograd through
the recursion, which costs what the recursion costs. :func:`dense_action_hessian` forms the
dense ``g`` and ``H`` for checks and for the cubic-time baseline.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from rewardgp.irl.ioc.derivatives import Linearization, StageDerivatives


@dataclass(frozen=True)
class LaplaceTerms:
    """The Laplace approximation of the MaxEnt likelihood (Levine and Koltun 2012, eq. 4).

    Attributes:
        log_likelihood: ``N``, ``1/2 g^T H^-1 g + 1/2 log|-H| - (T d_u / 2) log 2 pi``;
            ``-inf`` where ``-H`` is not positive definite.
        quadratic: ``N``, ``g^T H^-1 g`` (at most 0).
        log_det: ``N``, ``log|-H|``.
        feasible: ``N`` booleans, whether ``-H`` is positive definite.
        h: ``N x T x d_u``, ``H^-1 g``, when asked for.
    """

    log_likelihood: Tensor
    quadratic: Tensor
    log_det: Tensor
    feasible: Tensor
    h: Tensor | None = None


def laplace_terms(
    stage: StageDerivatives, lin: Linearization, *, dummy: Tensor | float = 0.0, solve: bool = False
) -> LaplaceTerms:
    """``1/2 g^T H^-1 g + 1/2 log|-H|`` with ``H = J^T H_x J + H_u - dummy I``, in ``O(T)``.

    The block LDL^T factorisation of ``P = -H`` in reverse time order, written as the Riccati
    recursion of the linear-quadratic problem ``min_du 1/2 du^T P du - g^T du`` whose dynamics
    are the linearised ones, ``dx_t = A_t dx_{t-1} + B_t du_t``. In the augmented state
    ``x~ = (dx, 1)`` the stage cost is ``1/2 x~_t^T Q~_t x~_t + 1/2 du_t^T R_t du_t + du_t^T N_t x~_{t-1}``
    with ``Q~ = [[-H_x, -g_x], [-g_x^T, 0]]``, ``R = -H_u + dummy I`` and ``N = [0, -g_u]``;
    with ``S~_T = 0`` and for ``t = T, ..., 1``::

        M = Q~_t + S~_t
        Q_uu = R_t + B~^T M B~        Q_ux = B~^T M A~ + N_t        K_t = Q_uu^-1 Q_ux
        S~_{t-1} = A~^T M A~ - Q_ux^T K_t

    ``S~_t`` is the cost-to-go's quadratic form in ``x~_t``. The pivots ``Q_uu,t`` are the Schur
    complements of the elimination of ``du_T, ..., du_1``: ``log|P| = sum_t log|Q_uu,t|``, ``P``
    is positive definite exactly when every pivot is, and the constant ``S~_0[-1, -1]`` is
    ``-g^T P^-1 g``. The minimiser ``du = P^-1 g = -h`` follows by the forward sweep
    ``du_t = -K_t x~_{t-1}``.

    Args:
        stage: The per-step reward derivatives at the demonstrations.
        lin: The dynamics Jacobians there.
        dummy: ``theta_r``, the weight of the dummy feature ``-1/2 ||u||^2`` (a scalar, may
            require grad; or ``N`` weights, one per trajectory).
        solve: Also return ``h = H^-1 g``.

    Where some ``-H`` is not positive definite its row's values are garbage, replaced by ``-inf``
    in ``log_likelihood``; do not backpropagate through such rows.
    """
    gx, gu, hxx, huu = stage.gx, stage.gu, stage.hxx, stage.huu
    N, T, d_x = gx.shape
    d_u = gu.shape[-1]
    dtype, device = gx.dtype, gx.device
    a = d_x + 1
    # Everything that does not depend on the recursion, for all steps at once.
    Q = torch.zeros(N, T, a, a, dtype=dtype, device=device)
    Q[..., :d_x, :d_x] = -hxx
    Q[..., :d_x, d_x] = -gx
    Q[..., d_x, :d_x] = -gx
    dummy = torch.as_tensor(dummy, dtype=dtype, device=device)
    if dummy.dim() == 1:  # one weight per trajectory
        dummy = dummy[:, None, None, None]
    R = -huu + dummy * torch.eye(d_u, dtype=dtype, device=device)
    A = torch.zeros(N, T, a, a, dtype=dtype, device=device)
    A[..., :d_x, :d_x] = lin.A
    A[..., d_x, d_x] = 1.0
    B = torch.zeros(N, T, a, d_u, dtype=dtype, device=device)
    B[..., :d_x, :] = lin.B
    Bt, At = B.transpose(-1, -2), A.transpose(-1, -2)
    Nu = torch.zeros(N, T, d_u, a, dtype=dtype, device=device)
    Nu[..., d_x] = -gu

    # One view per step by unbind: the backward of indexing ``Q[:, t]`` would allocate and add a
    # zero gradient of the whole ``N x T x ...`` tensor at every step, ``O(T^2)`` in all.
    Q, R, A, B, At, Bt, Nu = (x.unbind(1) for x in (Q, R, A, B, At, Bt, Nu))

    S = torch.zeros(N, a, a, dtype=dtype, device=device)
    diagonals, infos, gains = [], [], []
    for t in reversed(range(T)):
        M = Q[t] + S
        BtM = Bt[t] @ M
        Quu = BtM @ B[t] + R[t]
        Qux = BtM @ A[t] + Nu[t]
        L, info = torch.linalg.cholesky_ex(Quu)
        K = torch.cholesky_solve(Qux, L)
        S = At[t] @ M @ A[t] - Qux.transpose(-1, -2) @ K
        S = 0.5 * (S + S.transpose(-1, -2))
        diagonals.append(torch.diagonal(L, dim1=-2, dim2=-1))
        infos.append(info)
        if solve:
            gains.append(K)
    ok = (torch.stack(infos, dim=-1) == 0).all(-1)
    log_det = 2.0 * torch.log(torch.stack(diagonals, dim=1)).sum((-1, -2))
    quadratic = S[:, d_x, d_x]  # g^T H^-1 g = -g^T P^-1 g
    const = 0.5 * T * d_u * math.log(2.0 * math.pi)
    ll = 0.5 * quadratic + 0.5 * log_det - const
    ll = torch.where(ok, ll, torch.full_like(ll, -math.inf))
    h = None
    if solve:
        x = torch.zeros(N, a, 1, dtype=dtype, device=device)
        x[:, d_x] = 1.0
        steps = []
        for t, K in zip(range(T), reversed(gains), strict=True):
            du = -(K @ x)
            x = A[t] @ x + B[t] @ du
            steps.append(du.squeeze(-1))
        h = -torch.stack(steps, dim=1)
    return LaplaceTerms(log_likelihood=ll, quadratic=quadratic, log_det=log_det, feasible=ok, h=h)


def noisy_laplace_log_likelihood(
    stage: StageDerivatives,
    lin: Linearization,
    *,
    noise: float,
    scale: Tensor | float,
    dummy: Tensor | float = 0.0,
    offset: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """The Laplace likelihood of examples that are Gaussian perturbations of MaxEnt samples.

    The demonstrator draws ``u*`` from the MaxEnt distribution ``P(u*) ~ exp(s r(u*))`` and the
    learner sees ``u = u* + eps``, ``eps ~ N(0, sigma^2 I)`` (a human's tremor, a sensor). The
    Laplace expansion of Levine and Koltun 2012 (eq. 4) around the seen ``u`` makes ``P(u*)`` the
    Gaussian ``N(u - H^-1 g, (-s H)^-1)`` (``g``, ``H`` of the normalised reward ``r`` at ``u``; the
    mean is the Newton step's end, its density at ``u`` is eq. 4), and the noise integrates in
    closed form: ``P(u) = N(u; u - H^-1 g, (-s H)^-1 + sigma^2 I)``. With ``P = -H`` and
    ``d = 1 / (s sigma^2)``, by Woodbury's identity and ``|(s P)^-1 + sigma^2 I| = sigma^(2n) |P + d I| / |P|``::

        log P(u) = s/2 (q(0) - q(d)) + 1/2 (l(0) - l(d)) - n log sigma - (n / 2) log 2 pi,
        q(d) = -g^T (P + d I)^-1 g,   l(d) = log|P + d I|,   n = T d_u,

    that is eq. 4 at ``H`` less eq. 4 at ``H - d I`` (the Riccati solve twice, the second with
    ``-d I`` where the dummy feature goes). As ``sigma -> 0`` it is eq. 4 for the reward ``s r``.
    Unlike eq. 4 it is bounded above by the noise's own density ``-n log sigma - (n/2) log 2 pi``:
    curvature of the reward beyond ``s P >> sigma^-2`` no longer raises it (eq. 4's ``1/2 log|-H|``
    grows without end as the reward bends more where an example rests), and the gradient term
    becomes ``-||H^-1 g||^2 / (2 sigma^2)``: an example may sit a Newton step of about ``sigma``
    from the reward's local optimum.

    **Another expansion point.** The expansion need not be at the seen ``u``: at any ``u_bar``
    (``offset = u - u_bar``; ``g``, ``H`` of ``r`` at ``u_bar``) the Laplace expansion of the
    numerator ``int N(u; u*, sigma^2 I) exp(s r(u*)) du*`` and of ``Z = int exp(s r(u*)) du*`` gives::

        log P(u) = -(s d / 2) ||offset||^2 + s/2 (q(0) - q~(d)) + 1/2 (l(0) - l(d)) - n log sigma - (n/2) log 2 pi,
        q~(d) = -(g + d offset)^T (P + d I)^-1 (g + d offset),

    the same when ``r`` is quadratic, and exact for the numerator where its integrand peaks, at
    the mode of ``s r(u*) - ||u - u*||^2 / (2 sigma^2)`` (``g + d offset = 0``; ``u_bar`` is then
    the denoised example, :func:`rewardgp.irl.ioc.fit.denoise`). Expanded at the seen ``u``, the
    quadratic model must reach from ``u`` to the optimum a noise away, which fails where the
    reward bends over that distance (next to a pit on the plane: README, "Noisy examples").

    Args:
        stage: The per-step derivatives of the normalised reward ``r`` at the examples.
        lin: The dynamics Jacobians there.
        noise: ``sigma > 0``, the standard deviation of the perturbation of each control.
        scale: ``s > 0``, the reward's scale (the demonstrator's inverse temperature; a scalar,
            may require grad).
        dummy: A dummy weight added to ``-H`` in both solves (:func:`laplace_terms`).
        offset: ``N x T x d_u``, ``u - u_bar``, the seen controls less the expansion point at
            which ``stage`` and ``lin`` were taken (``None``: 0, the expansion at the seen ``u``).

    Returns:
        ``(log_likelihood, feasible)``, ``N`` each; ``-inf`` where ``-H + dummy I`` is not positive definite.
    """
    if not noise > 0:
        raise ValueError(f"noise must be positive; got {noise}")
    dtype = stage.gx.dtype
    scale = torch.as_tensor(scale, dtype=dtype, device=stage.gx.device)
    dummy = torch.as_tensor(dummy, dtype=dtype, device=stage.gx.device)
    T, d_u = stage.gu.shape[1], stage.gu.shape[2]
    n = T * d_u
    d = 1.0 / (scale * noise**2)
    exact = laplace_terms(stage, lin, dummy=dummy)
    if offset is None:
        spread = laplace_terms(stage, lin, dummy=dummy + d)
        ll = 0.5 * scale * (exact.quadratic - spread.quadratic) + 0.5 * (exact.log_det - spread.log_det)
    else:
        if offset.shape != stage.gu.shape:
            raise ValueError(f"offset must have the controls' shape {tuple(stage.gu.shape)}; got {tuple(offset.shape)}")
        shifted = StageDerivatives(gx=stage.gx, gu=stage.gu + d * offset, hxx=stage.hxx, huu=stage.huu)
        spread = laplace_terms(shifted, lin, dummy=dummy + d)
        ll = 0.5 * scale * (exact.quadratic - spread.quadratic) + 0.5 * (exact.log_det - spread.log_det)
        ll = ll - 0.5 * scale * d * (offset * offset).sum((-1, -2))
    ll = ll - n * math.log(noise) - 0.5 * n * math.log(2.0 * math.pi)
    ok = exact.feasible & spread.feasible
    return torch.where(ok, ll, torch.full_like(ll, -math.inf)), ok


def dense_action_hessian(stage: StageDerivatives, lin: Linearization) -> tuple[Tensor, Tensor]:
    """The dense ``g`` (``N x T d_u``) and ``H = J^T H_x J + H_u`` (``N x T d_u x T d_u``), actions
    ordered time-major. For checks and for the cubic-time baseline; the fit never forms them."""
    N, T, d_x = stage.gx.shape
    d_u = stage.gu.shape[-1]
    dtype, device = stage.gx.dtype, stage.gx.device
    J = torch.zeros(N, T, d_x, T, d_u, dtype=dtype, device=device)  # dx_t / du_s
    for t in range(T):
        if t > 0:
            J[:, t, :, :t] = torch.einsum("nij,njsk->nisk", lin.A[:, t], J[:, t - 1, :, :t])
        J[:, t, :, t] = lin.B[:, t]
    J = J.reshape(N, T * d_x, T * d_u)
    Hx = torch.block_diag(*[torch.zeros(d_x, d_x)] * T).to(dtype=dtype, device=device).expand(N, -1, -1).clone()
    Hu = torch.zeros(N, T * d_u, T * d_u, dtype=dtype, device=device)
    for t in range(T):
        Hx[:, t * d_x : (t + 1) * d_x, t * d_x : (t + 1) * d_x] = stage.hxx[:, t]
        Hu[:, t * d_u : (t + 1) * d_u, t * d_u : (t + 1) * d_u] = stage.huu[:, t]
    g = (J.transpose(-1, -2) @ stage.gx.reshape(N, T * d_x, 1)).squeeze(-1) + stage.gu.reshape(N, T * d_u)
    H = J.transpose(-1, -2) @ Hx @ J + Hu
    return g, H
