"""Continuous inverse optimal control with locally optimal examples (Levine and Koltun 2012).

A demonstration is a start state ``x_0`` and an action sequence ``u = (u_1, ..., u_T)``; the
deterministic dynamics ``x_t = f(x_{t-1}, u_t)`` of a task give the states. The reward is a sum
of per-step terms ``r(x_t, u_t) = psi(z_t) + chi(u_t)``, where ``z_t = phi(x_t)`` are the task's
*reward inputs* (the position on the plane, the end effector of the arm, ...). Read top to bottom
as the paper does:

1. The Laplace approximation of the MaxEnt likelihood of one demonstration (eq. 4),
   ``log P(u | r) ~ 1/2 g^T H^-1 g + 1/2 log|-H| - (T d_u / 2) log 2 pi``, with ``g`` and ``H``
   the gradient and Hessian of the summed reward with respect to the whole action sequence,
   ``H = J^T H_x J + H_u`` (eq. 5), ``J = dx/du`` block lower triangular and the second
   derivative of the dynamics treated as zero (section 5).
2. ``h = H^-1 g`` and ``log|-H|`` in time linear in ``T`` (section 5; the paper's appendix solves
   the same system with a different recursion that needs invertible ``B_t``): ``-H`` is the
   Hessian of a linear-quadratic control problem, so its block LDL^T factorisation eliminating
   ``u_T, u_{T-1}, ..., u_1`` in turn is the Riccati recursion of that problem. The pivots
   ``Q_uu,t`` give ``log|-H| = sum_t log|Q_uu,t|``, the gradient terms
   ``g^T (-H)^-1 g = sum_t q_u,t^T Q_uu,t^-1 q_u,t``, and ``-H`` is positive definite exactly
   when every pivot is. Gradients with respect to the reward parameters are taken by autograd
   through the recursion, which costs what the recursion costs.
3. When ``-H`` is not positive definite at the start, the dummy feature of the paper (section 6):
   ``-theta_r I`` is added to ``H``, ``theta_r`` found by bisection large enough, then driven to
   zero by an augmented Lagrangian schedule (as in the reference code's ``Auglag``).
4. The scale: exactly stationary examples (``g = 0``) make the likelihood grow without bound as
   the reward is scaled up (``1/2 log|-H|`` grows like ``T d_u / 2 log s``). The reward is
   identified only up to a positive factor, so one weight is held fixed: the first control
   feature's weight is 1, and every other weight is measured in units of that control cost.
5. Two rewards: linear in given features, and a GP (the reward of GPIRL, Levine et al. 2011, on
   the reward inputs, with inducing points and learned ARD hyperparameters) plus linear control
   features.

Everything is in torch, batched over demonstrations; float64 is recommended.
"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import gpytorch
import torch
from gpytorch.kernels import RBFKernel, ScaleKernel
from torch import Tensor
from torch.func import functional_call

from rewardgp._checks import as_tensor, check_finite, check_like
from rewardgp.irl.mdp import TabularMDP
from rewardgp.irl.soft_vi import soft_value_iteration_finite
from rewardgp.models import squared_exponential
from rewardgp.optim import Constraint, Positive, minimize

# ---------------------------------------------------------------------------------------------
# The data and what a task must provide
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Trajectories:
    """A batch of open-loop trajectories (demonstrations, or paths to evaluate).

    Attributes:
        starts: ``N x d_x`` start states ``x_0``.
        controls: ``N x T x d_u`` action sequences ``u_1, ..., u_T``.
    """

    starts: Tensor
    controls: Tensor

    def __post_init__(self) -> None:
        starts = as_tensor("starts", self.starts, ndim=2)
        controls = as_tensor("controls", self.controls, ndim=3)
        if starts.shape[0] != controls.shape[0]:
            raise ValueError(
                f"starts and controls must hold the same number of trajectories; "
                f"got {starts.shape[0]} and {controls.shape[0]}"
            )
        check_like("controls", controls, starts, "starts")
        check_finite("starts", starts)
        check_finite("controls", controls)
        object.__setattr__(self, "starts", starts)
        object.__setattr__(self, "controls", controls)

    def __len__(self) -> int:
        return self.starts.shape[0]

    @property
    def horizon(self) -> int:
        return self.controls.shape[1]

    def subset(self, index: slice | Tensor | list[int]) -> Trajectories:
        """The trajectories at ``index`` (first dimension)."""
        return Trajectories(self.starts[index], self.controls[index])


class ControlTask(Protocol):
    """What continuous IOC needs from a task (structural: tasks do not import this module).

    Attributes:
        state_dim: ``d_x``.
        control_dim: ``d_u``.
        input_dim: ``d_z``, the dimension of the reward inputs.
    """

    state_dim: int
    control_dim: int
    input_dim: int

    def rollout(self, starts: Tensor, controls: Tensor) -> Tensor:
        """States ``x_1..x_T``, ``N x T x d_x``, from ``N x d_x`` starts and ``N x T x d_u`` controls."""
        ...

    def linearize(self, starts: Tensor, controls: Tensor) -> tuple[Tensor, Tensor]:
        """``A_t = df/dx`` (``N x T x d_x x d_x``) and ``B_t = df/du`` (``N x T x d_x x d_u``) at
        ``(x_{t-1}, u_t)`` along the rolled-out trajectories."""
        ...

    def reward_inputs(self, states: Tensor, *, second_order: bool = False) -> Tensor:
        """The reward inputs ``z = phi(x)``, ``... x d_z``, differentiable by autograd (twice
        when ``second_order``)."""
        ...


@dataclass(frozen=True)
class StageReward:
    """A per-step reward ``r(x_t, u_t) = state(phi(x_t)) + control(u_t)`` with fixed parameters.

    Attributes:
        state: Maps reward inputs ``... x d_z`` to rewards ``...``.
        control: Maps controls ``... x d_u`` to rewards ``...``.
    """

    state: Callable[[Tensor], Tensor]
    control: Callable[[Tensor], Tensor]

    def per_step(self, task: ControlTask, trajectories: Trajectories) -> Tensor:
        """Rewards ``N x T`` along ``trajectories``."""
        states = task.rollout(trajectories.starts, trajectories.controls)
        return self.state(task.reward_inputs(states)) + self.control(trajectories.controls)

    def returns(self, task: ControlTask, trajectories: Trajectories) -> Tensor:
        """The summed reward of each trajectory, ``N``."""
        return self.per_step(task, trajectories).sum(-1)


# ---------------------------------------------------------------------------------------------
# Derivatives along trajectories
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Linearization:
    """The dynamics' Jacobians along a batch of trajectories.

    Attributes:
        A: ``N x T x d_x x d_x``, ``dx_t / dx_{t-1}``.
        B: ``N x T x d_x x d_u``, ``dx_t / du_t``.
    """

    A: Tensor
    B: Tensor


@dataclass(frozen=True)
class InputDerivatives:
    """The reward inputs ``z_t = phi(x_t)`` and their derivatives along trajectories.

    Attributes:
        z: ``N x T x d_z``.
        jacobian: ``N x T x d_z x d_x``, ``dz_t / dx_t``.
        hessian: ``N x T x d_z x d_x x d_x``, ``d^2 z_t / dx_t^2``; ``None`` when ``phi`` is affine.
    """

    z: Tensor
    jacobian: Tensor
    hessian: Tensor | None


@dataclass(frozen=True)
class StageDerivatives:
    """First and second derivatives of the per-step reward (no cross terms: ``r = psi + chi``).

    Attributes:
        gx: ``N x T x d_x``, ``dr_t / dx_t``.
        gu: ``N x T x d_u``, ``dr_t / du_t``.
        hxx: ``N x T x d_x x d_x``, ``d^2 r_t / dx_t^2`` (``H_x``'s diagonal blocks).
        huu: ``N x T x d_u x d_u``, ``d^2 r_t / du_t^2`` (``H_u``'s diagonal blocks).
    """

    gx: Tensor
    gu: Tensor
    hxx: Tensor
    huu: Tensor


def linearize(task: ControlTask, trajectories: Trajectories) -> Linearization:
    """The task's dynamics Jacobians along ``trajectories``."""
    A, B = task.linearize(trajectories.starts, trajectories.controls)
    return Linearization(A.detach(), B.detach())


def input_derivatives(task: ControlTask, states: Tensor) -> InputDerivatives:
    """``z = phi(x)`` with its Jacobian and Hessian at ``N x T x d_x`` states, by autograd.

    Each output of ``phi`` at step ``t`` depends on ``x_t`` only, so one backward pass per input
    (and per input and state dimension for the Hessian) gives every step's blocks at once.
    """
    with torch.enable_grad():
        x = states.detach().requires_grad_(True)
        z = task.reward_inputs(x, second_order=True)
        d_z, d_x = z.shape[-1], x.shape[-1]
        rows = []
        for k in range(d_z):
            (row,) = torch.autograd.grad(z[..., k].sum(), x, create_graph=True, retain_graph=True)
            rows.append(row)
        jacobian = torch.stack(rows, dim=-2)  # N x T x d_z x d_x
        hessian = None
        if jacobian.requires_grad:
            blocks = torch.zeros(*z.shape, d_x, d_x, dtype=x.dtype, device=x.device)
            for k in range(d_z):
                for i in range(d_x):
                    (row,) = torch.autograd.grad(jacobian[..., k, i].sum(), x, retain_graph=True, allow_unused=True)
                    if row is not None:
                        blocks[..., k, i, :] = row
            hessian = blocks
    return InputDerivatives(z.detach(), jacobian.detach(), hessian)


def _grad_and_hessian(fn: Callable[[Tensor], Tensor], points: Tensor, create_graph: bool) -> tuple[Tensor, Tensor]:
    """Per-row gradient ``... x d`` and Hessian ``... x d x d`` of a row-wise function by autograd."""
    with torch.enable_grad():
        p = points.detach().requires_grad_(True)
        value = fn(p)
        (grad,) = torch.autograd.grad(value.sum(), p, create_graph=True)
        rows = []
        for i in range(p.shape[-1]):
            if grad.requires_grad:
                (row,) = torch.autograd.grad(
                    grad[..., i].sum(), p, create_graph=create_graph, retain_graph=True, allow_unused=True
                )
            else:
                row = None
            rows.append(torch.zeros_like(p) if row is None else row)
        hessian = torch.stack(rows, dim=-2)
    if not create_graph:
        grad, hessian = grad.detach(), hessian.detach()
    return grad, hessian


def feature_derivatives(features: Callable[[Tensor], Tensor], points: Tensor) -> tuple[Tensor, Tensor]:
    """Per-point gradients ``... x F x d`` and Hessians ``... x F x d x d`` of each of ``F``
    row-wise features at ``... x d`` points, by autograd (once, for rewards linear in them)."""
    with torch.enable_grad():
        p = points.detach().requires_grad_(True)
        values = features(p)
        grads, hessians = [], []
        for f in range(values.shape[-1]):
            (g,) = torch.autograd.grad(values[..., f].sum(), p, create_graph=True, retain_graph=True)
            rows = []
            for i in range(p.shape[-1]):
                row = None
                if g.requires_grad:
                    (row,) = torch.autograd.grad(g[..., i].sum(), p, retain_graph=True, allow_unused=True)
                rows.append(torch.zeros_like(p) if row is None else row)
            grads.append(g.detach())
            hessians.append(torch.stack(rows, dim=-2))
    return torch.stack(grads, dim=-2), torch.stack(hessians, dim=-3)


def chain_rule(gz: Tensor, hz: Tensor, gu: Tensor, huu: Tensor, inputs: InputDerivatives) -> StageDerivatives:
    """Stage derivatives from derivatives in the reward inputs, by the chain rule through ``z = phi(x)``:
    ``dr/dx = J_z^T dpsi/dz`` and ``d^2 r/dx^2 = J_z^T (d^2 psi/dz^2) J_z + sum_k dpsi/dz_k d^2 z_k/dx^2``.

    Args:
        gz: ``N x T x d_z``, ``dpsi/dz``.
        hz: ``N x T x d_z x d_z``, ``d^2 psi/dz^2``.
        gu: ``N x T x d_u``, ``dchi/du``.
        huu: ``N x T x d_u x d_u``, ``d^2 chi/du^2``.
        inputs: The reward inputs' derivatives in the state.
    """
    jac = inputs.jacobian
    gx = torch.einsum("ntk,ntki->nti", gz, jac)
    hxx = torch.einsum("ntki,ntkl,ntlj->ntij", jac, hz, jac)
    if inputs.hessian is not None:
        hxx = hxx + torch.einsum("ntk,ntkij->ntij", gz, inputs.hessian)
    return StageDerivatives(gx=gx, gu=gu, hxx=hxx, huu=huu)


def stage_derivatives(
    reward: StageReward, inputs: InputDerivatives, controls: Tensor, *, create_graph: bool = True
) -> StageDerivatives:
    """The per-step reward's derivatives along trajectories, by autograd and :func:`chain_rule`.

    With ``create_graph`` the result stays differentiable in whatever the reward's callables
    close over (its parameters).

    Args:
        reward: The stage reward.
        inputs: The reward inputs and their derivatives (:func:`input_derivatives`).
        controls: ``N x T x d_u``.
        create_graph: Keep the graph to the reward's parameters.
    """
    gz, hz = _grad_and_hessian(reward.state, inputs.z, create_graph)
    gu, huu = _grad_and_hessian(reward.control, controls, create_graph)
    return chain_rule(gz, hz, gu, huu, inputs)


def action_gradient(stage: StageDerivatives, lin: Linearization) -> Tensor:
    """``g = J^T g_x + g_u``, ``N x T x d_u``, by one backward sweep (``J`` is never formed)."""
    N, T, d_x = stage.gx.shape
    costate = torch.zeros(N, d_x, dtype=stage.gx.dtype, device=stage.gx.device)
    # Per-step views by unbind, not indexing, so that backward stays O(T) (as in laplace_terms).
    gx, gu, A, B = (x.unbind(1) for x in (stage.gx, stage.gu, lin.A, lin.B))
    out = []
    for t in reversed(range(T)):
        costate = gx[t] + costate  # d(sum_{s>=t} r_s)/dx_t
        out.append(gu[t] + torch.einsum("nij,ni->nj", B[t], costate))
        costate = torch.einsum("nij,ni->nj", A[t], costate)
    return torch.stack(out[::-1], dim=1)


# ---------------------------------------------------------------------------------------------
# The Laplace likelihood by the structured (linear-time) solve
# ---------------------------------------------------------------------------------------------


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


# ---------------------------------------------------------------------------------------------
# Rewards
# ---------------------------------------------------------------------------------------------


class IOCReward(ABC):
    """A parametric per-step reward ``psi_theta(z_t) + chi_theta(u_t)`` for continuous IOC.

    The control part is linear in given control features ``c(u)`` (``... x F_c``, e.g.
    ``-||u||^2``): ``chi(u) = c_0(u) + sum_{j>0} w_j c_j(u)``. The first weight is held at 1,
    which fixes the reward's scale (module docstring, item 4): every other weight is in units of
    that control cost.

    Args:
        control_features: Maps ``... x d_u`` controls to ``... x F_c`` features.
        control_dim: ``d_u``.
        dtype: The dtype of the parameters.
    """

    def __init__(
        self, control_features: Callable[[Tensor], Tensor], *, control_dim: int, dtype: torch.dtype = torch.float64
    ) -> None:
        self.control_features = control_features
        self.control_dim = control_dim
        self.dtype = dtype
        self.num_control_features = int(control_features(torch.zeros(1, control_dim, dtype=dtype)).shape[-1])
        if self.num_control_features < 1:
            raise ValueError("control_features must give at least one feature (its weight fixes the scale)")

    @abstractmethod
    def initial_params(self, *, generator: torch.Generator | None = None) -> dict[str, Tensor]:
        """Starting values of the learned parameters, by name."""

    def constraints(self) -> dict[str, Constraint]:
        """Constraints on parameters, by name (none by default)."""
        return {}

    @abstractmethod
    def state_reward(self, params: dict[str, Tensor], z: Tensor) -> Tensor:
        """``psi(z)``: ``... x d_z`` -> ``...``."""

    def control_reward(self, params: dict[str, Tensor], u: Tensor) -> Tensor:
        """``chi(u)``: ``... x d_u`` -> ``...``."""
        return self.control_features(u) @ self.control_weight_vector(params).to(u)

    def control_weight_vector(self, params: dict[str, Tensor]) -> Tensor:
        """All ``F_c`` control weights, the fixed first one included."""
        one = torch.ones(1, dtype=self.dtype)
        if self.num_control_features == 1:
            return one
        rest = params["control_weights"]
        return torch.cat([one.to(rest), rest])

    def prepare(self, z: Tensor) -> object | None:
        """Whatever :meth:`state_derivatives` can reuse at fixed reward inputs ``z`` (none here)."""
        return None

    def factor(self, params: dict[str, Tensor]) -> object | None:
        """Whatever :meth:`state_derivatives` and :meth:`log_prior` share in one evaluation (none here)."""
        return None

    def state_derivatives(
        self, params: dict[str, Tensor], z: Tensor, prepared: object | None = None, factor: object | None = None
    ) -> tuple[Tensor, Tensor]:
        """``dpsi/dz`` (``... x d_z``) and ``d^2 psi/dz^2`` (``... x d_z x d_z``), differentiable in
        ``params``; by double backward unless a subclass knows better. ``prepared`` comes from
        :meth:`prepare` at these ``z``, ``factor`` from :meth:`factor` at these ``params``."""
        return _grad_and_hessian(lambda p: self.state_reward(params, p), z, create_graph=True)

    def log_prior(self, params: dict[str, Tensor], factor: object | None = None) -> Tensor:
        """Log prior density of the parameters (0: none)."""
        return torch.zeros((), dtype=self.dtype)

    def bind(self, params: dict[str, Tensor]) -> StageReward:
        """The reward at ``params`` as a :class:`StageReward`, differentiable in ``params``."""
        return StageReward(lambda z: self.state_reward(params, z), lambda u: self.control_reward(params, u))

    def fixed(self, params: dict[str, Tensor]) -> StageReward:
        """The reward at ``params`` detached from them (for planning under a learned reward)."""
        return self.bind({name: value.detach() for name, value in params.items()})

    def _control_init(self) -> dict[str, Tensor]:
        # The other control weights start equal to the fixed one; none when there are none.
        if self.num_control_features == 1:
            return {}
        return {"control_weights": torch.ones(self.num_control_features - 1, dtype=self.dtype)}


class LinearReward(IOCReward):
    """``r(x_t, u_t) = w^T f(z_t) + chi(u_t)``, linear in given state features (section 4).

    Args:
        state_features: Maps ``... x d_z`` reward inputs to ``... x F`` features.
        control_features: See :class:`IOCReward`.
        input_dim: ``d_z``.
        control_dim: ``d_u``.
        init_scale: Standard deviation of random initial weights; 0 (the default) starts from
            zero, where every ``-H`` is positive definite (the reference code uses 0.01 and the
            dummy feature).
        weight_prior_std: When given, a Gaussian prior ``N(0, std^2)`` on each state weight
            (in units of the control cost); none by default.
    """

    def __init__(
        self,
        state_features: Callable[[Tensor], Tensor],
        control_features: Callable[[Tensor], Tensor],
        *,
        input_dim: int,
        control_dim: int,
        init_scale: float = 0.0,
        weight_prior_std: float | None = None,
        dtype: torch.dtype = torch.float64,
    ) -> None:
        super().__init__(control_features, control_dim=control_dim, dtype=dtype)
        if weight_prior_std is not None and not weight_prior_std > 0:
            raise ValueError(f"weight_prior_std must be positive or None; got {weight_prior_std}")
        self.weight_prior_std = weight_prior_std
        self.state_features = state_features
        self.input_dim = input_dim
        self.init_scale = init_scale
        self.num_features = int(state_features(torch.zeros(1, input_dim, dtype=dtype)).shape[-1])

    @classmethod
    def for_task(cls, task: ControlTask, **kwargs: object) -> LinearReward:
        """On the task's ``state_features`` and ``control_features``."""
        return cls(
            task.state_features,  # type: ignore[attr-defined]
            task.control_features,  # type: ignore[attr-defined]
            input_dim=task.input_dim,
            control_dim=task.control_dim,
            **kwargs,  # type: ignore[arg-type]
        )

    def initial_params(self, *, generator: torch.Generator | None = None) -> dict[str, Tensor]:
        w = torch.randn(self.num_features, generator=generator, dtype=self.dtype) * self.init_scale
        return {"state_weights": w, **self._control_init()}

    def state_reward(self, params: dict[str, Tensor], z: Tensor) -> Tensor:
        return self.state_features(z) @ params["state_weights"]

    def log_prior(self, params: dict[str, Tensor], factor: object | None = None) -> Tensor:
        if self.weight_prior_std is None:
            return super().log_prior(params, factor)
        w = params["state_weights"]
        return -0.5 * (w * w).sum() / self.weight_prior_std**2

    def prepare(self, z: Tensor) -> tuple[Tensor, Tensor]:
        """The features' own gradients and Hessians at ``z``: the reward's are their weighted sums."""
        return feature_derivatives(self.state_features, z)

    def state_derivatives(
        self, params: dict[str, Tensor], z: Tensor, prepared: object | None = None, factor: object | None = None
    ) -> tuple[Tensor, Tensor]:
        grads, hessians = prepared if prepared is not None else self.prepare(z)  # type: ignore[misc]
        w = params["state_weights"]
        return torch.einsum("...fk,f->...k", grads, w), torch.einsum("...fkl,f->...kl", hessians, w)


def farthest_points(points: Tensor, m: int, *, generator: torch.Generator | None = None) -> Tensor:
    """``m`` of the ``n x d`` ``points`` chosen by farthest-point sampling (from a random first one):
    each next point is the one farthest from those already chosen."""
    points = as_tensor("points", points, ndim=2)
    if m < 1:
        raise ValueError(f"m must be >= 1; got {m}")
    if m >= points.shape[0]:
        return points.clone()
    first = int(torch.randint(points.shape[0], (1,), generator=generator))
    chosen = [first]
    distance = (points - points[first]).norm(dim=-1)
    for _ in range(m - 1):
        nxt = int(distance.argmax())
        chosen.append(nxt)
        distance = torch.minimum(distance, (points - points[nxt]).norm(dim=-1))
    return points[chosen]


class GPReward(IOCReward):
    """``r(x_t, u_t) = k(z_t, Z) K^-1 y + chi(u_t)``: the GP reward of GPIRL on the reward inputs.

    Levine and Koltun 2012, section 6 ("nonlinear variant"), with the GP of Levine et al. 2011:
    inducing inputs ``Z`` (``M x d_z``) with learned values ``y`` (learned whitened, ``y = L v`` with
    ``K = L L^T``, which leaves the optimum where it is and conditions L-BFGS far better), an ARD squared-exponential
    kernel ``beta exp(-1/2 (z - z')^T Lambda (z - z'))`` whose off-diagonal entries in ``K`` are
    damped by ``exp(-1/2 noise tr(Lambda))`` (the small fixed noise term of GPIRL), and the log
    prior ``-1/2 y^T K^-1 y / value_std^2 - 1/2 log|K| - 1/2 ||K^-1||_F^2 - sum_i log(ard_weight lambda_i + 1)``
    (the GP term, the penalty against high partial correlation between inducing points, and the
    sparsity prior on the inverse squared lengthscales ``lambda_i``).

    The GP term is tightened by ``value_std`` because nothing else bounds the reward where the
    examples leave it free. With the scale profiled out (:class:`Profile`) the stationarity term
    ``s* q / 2`` pins the reward's gradient along the examples, but ``1/2 log|-H|`` rewards
    curvature at every example state: wherever an example rests (a locally optimal path
    stopped on the plane's flat ground) a concave bump raises it by ``O(T)`` nats, and with
    ``value_std = 1`` the GP term charges such a bump well under one. The fit then grows
    spurious peaks and shrinks the lengthscales (on the plane, 16 locally optimal examples,
    seeds 0-3: relative test loss 0.44, 4.37, 0.94, 0.40, not converged after 500 iterations,
    and worse after 3000). The gradient constraints are weighted by ``s*`` (thousands for
    noiseless examples) and hold against the tighter prior: ``value_std = 0.03`` gave 0.22,
    0.64, 0.12, 0.29, converged. (Putting the GP term on the unnormalised ``s* y`` instead is
    the same with ``value_std = 1 / s*``, which collapses the reward.)

    The kernel is GPyTorch's (:func:`rewardgp.models.squared_exponential`); its raw (unconstrained)
    parameters are learned through ``functional_call``.
    The likelihood needs the reward's first and second derivatives in ``z``; they are taken
    from the squared exponential's closed form on the module's kernel values
    (:meth:`state_derivatives`), which is exact and cheap where triple backward through
    GPyTorch's batched distance would be neither.

    Args:
        inducing: ``M x d_z`` inducing inputs.
        control_features: See :class:`IOCReward`.
        control_dim: ``d_u``.
        kernel: A GPyTorch ``ScaleKernel`` over an RBF kernel with ARD; by default
            ``squared_exponential(d_z, ard=True, lengthscale=...)``.
        lengthscale: The initial lengthscale (in reward-input units).
        outputscale: The initial ``beta``.
        noise: The damping ``noise`` (``2 sigma^2`` in GPIRL's notation).
        ard_weight: The weight inside the sparsity prior.
        init_scale: The initial whitened values are uniform on ``[0, init_scale]`` (0: a flat
            reward, where every ``-H`` is positive definite).
        value_std: The prior standard deviation of the values ``y``, relative to ``sqrt(beta)``
            and in units of the control cost (see above).
        learn_outputscale: Learn ``beta`` too. Off by default: the reward's amplitude against the
            control cost is already free through ``y``, and the penalty on ``K^-1`` rewards a
            larger ``beta`` without end; learned, it kept growing with the iterations and the
            learned reward overfitted the examples (on the plane, 16 examples: relative test
            loss 0.47 after 1500 iterations against 0.07 with ``beta`` fixed).
    """

    def __init__(
        self,
        inducing: Tensor,
        control_features: Callable[[Tensor], Tensor],
        *,
        control_dim: int,
        kernel: ScaleKernel | None = None,
        lengthscale: float = 1.0,
        lengthscale_lower: float = 1e-3,
        outputscale: float = 1.0,
        noise: float = 1e-2,
        ard_weight: float = 0.1,
        init_scale: float = 0.0,
        value_std: float = 0.03,
        learn_outputscale: bool = False,
    ) -> None:
        inducing = as_tensor("inducing", inducing, ndim=2)
        check_finite("inducing", inducing)
        if not value_std > 0:
            raise ValueError(f"value_std must be positive; got {value_std}")
        super().__init__(control_features, control_dim=control_dim, dtype=inducing.dtype)
        if kernel is None:
            kernel = squared_exponential(
                inducing.shape[-1], ard=True, lengthscale=lengthscale, lengthscale_lower=lengthscale_lower
            )
            kernel.outputscale = torch.as_tensor(outputscale)
        if not (isinstance(kernel, ScaleKernel) and isinstance(kernel.base_kernel, RBFKernel)):
            raise ValueError(f"kernel must be a ScaleKernel over an RBFKernel; got {type(kernel).__name__}")
        self.kernel = kernel.to(dtype=inducing.dtype, device=inducing.device)
        self.inducing = inducing
        self.noise = noise
        self.ard_weight = ard_weight
        self.init_scale = init_scale
        self.value_std = value_std
        self.learn_outputscale = learn_outputscale

    @classmethod
    def for_task(
        cls,
        task: ControlTask,
        demos: Trajectories,
        *,
        num_inducing: int = 64,
        generator: torch.Generator | None = None,
        **kwargs: object,
    ) -> GPReward:
        """Inducing inputs spread over the demonstrated and the possible reward inputs, control
        features from the task.

        As GPIRL takes the demonstrated states plus random ones, the candidates are every
        demonstrated reward input and ``4 M`` random ones (``task.sample_reward_inputs``);
        :func:`farthest_points` keeps ``M`` of them that cover both evenly. (All demonstrated
        inputs would put inducing points a control step apart, where the penalty on partial
        correlation forces the lengthscale below the reward's own; only demonstrated inputs
        would leave the rest of the space without any.)
        """
        with torch.no_grad():
            z = task.reward_inputs(task.rollout(demos.starts, demos.controls)).reshape(-1, task.input_dim)
            extra = task.sample_reward_inputs(4 * num_inducing, generator=generator)  # type: ignore[attr-defined]
        candidates = torch.cat([z, extra.to(z)])
        inducing = farthest_points(candidates, num_inducing, generator=generator)
        return cls(inducing, task.control_features, control_dim=task.control_dim, **kwargs)  # type: ignore[attr-defined,arg-type]

    def initial_params(self, *, generator: torch.Generator | None = None) -> dict[str, Tensor]:
        M = self.inducing.shape[0]
        v = torch.rand(M, generator=generator, dtype=self.dtype).to(self.inducing.device) * self.init_scale
        params = {
            "whitened": v,
            "raw_lengthscale": self.kernel.base_kernel.raw_lengthscale.detach().clone(),
            **{k: v.to(self.inducing.device) for k, v in self._control_init().items()},
        }
        if self.learn_outputscale:
            params["raw_outputscale"] = self.kernel.raw_outputscale.detach().clone()
        return params

    def _raw_outputscale(self, params: dict[str, Tensor]) -> Tensor:
        return params["raw_outputscale"] if "raw_outputscale" in params else self.kernel.raw_outputscale.detach()

    def _kernel_params(self, params: dict[str, Tensor]) -> dict[str, Tensor]:
        return {
            "base_kernel.raw_lengthscale": params["raw_lengthscale"],
            "raw_outputscale": self._raw_outputscale(params),
        }

    def hyperparameters(self, params: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """``(lengthscale d_z, outputscale)`` at ``params``, through the kernel's constraints."""
        base = self.kernel.base_kernel
        lengthscale = base.raw_lengthscale_constraint.transform(params["raw_lengthscale"]).reshape(-1)
        outputscale = self.kernel.raw_outputscale_constraint.transform(self._raw_outputscale(params))
        return lengthscale, outputscale

    def _kuu(self, params: dict[str, Tensor]) -> Tensor:
        with gpytorch.settings.lazily_evaluate_kernels(False):
            K = functional_call(self.kernel, self._kernel_params(params), (self.inducing, self.inducing)).to_dense()
        lengthscale, _ = self.hyperparameters(params)
        damp = torch.exp(-0.5 * self.noise * (lengthscale**-2).sum())
        eye = torch.eye(K.shape[-1], dtype=K.dtype, device=K.device)
        return K * (damp + (1.0 - damp) * eye)

    def _alpha(self, params: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """``alpha = K^-1 y = L^-T v`` and the Cholesky factor ``L`` of ``K``."""
        L = torch.linalg.cholesky(self._kuu(params))
        v = params["whitened"].unsqueeze(-1)
        alpha = torch.linalg.solve_triangular(L.transpose(-1, -2), v, upper=True).squeeze(-1)
        return alpha, L

    def values(self, params: dict[str, Tensor]) -> Tensor:
        """The reward's values ``y = L v`` at the inducing inputs, ``M``."""
        _, L = self._alpha(params)
        return (L @ params["whitened"].unsqueeze(-1)).squeeze(-1)

    def factor(self, params: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """``(alpha, L)``, shared by :meth:`state_derivatives` and :meth:`log_prior` in one evaluation."""
        return self._alpha(params)

    def cross_covariance(self, params: dict[str, Tensor], z: Tensor) -> Tensor:
        """``k(z, Z)``: ``... x d_z`` -> ``... x M``."""
        with gpytorch.settings.lazily_evaluate_kernels(False):
            k = functional_call(self.kernel, self._kernel_params(params), (z.reshape(-1, z.shape[-1]), self.inducing))
        return k.to_dense().reshape(*z.shape[:-1], self.inducing.shape[0])

    def state_reward(self, params: dict[str, Tensor], z: Tensor) -> Tensor:
        alpha, _ = self._alpha(params)
        return self.cross_covariance(params, z) @ alpha

    def prepare(self, z: Tensor) -> Tensor:
        """The differences ``z - Z_m``, ``... x M x d_z``, for the closed-form derivatives."""
        return z.unsqueeze(-2) - self.inducing

    def state_derivatives(
        self, params: dict[str, Tensor], z: Tensor, prepared: object | None = None, factor: object | None = None
    ) -> tuple[Tensor, Tensor]:
        """The GP mean's derivatives from the squared exponential's closed form.

        With ``a_m = alpha_m k(z, Z_m)`` and ``e_m = Lambda (z - Z_m)``:
        ``dpsi/dz = -sum_m a_m e_m`` and ``d^2 psi/dz^2 = sum_m a_m (e_m e_m^T - Lambda)``.
        The kernel values come from the GPyTorch module; the differences are exact, so the
        Hessian stays right where ``z`` coincides with an inducing input (where GPyTorch's own
        squared distance, clamped at zero, would lose it under double backward).
        """
        diff = prepared if prepared is not None else self.prepare(z)
        alpha, _ = factor if factor is not None else self._alpha(params)  # type: ignore[misc]
        lengthscale, _ = self.hyperparameters(params)
        lam = lengthscale**-2
        a = self.cross_covariance(params, z) * alpha  # ... x M
        e = diff * lam  # ... x M x d_z
        ae = a.unsqueeze(-1) * e
        gz = -ae.sum(-2)
        hz = ae.transpose(-1, -2) @ e - a.sum(-1)[..., None, None] * torch.diag(lam)
        return gz, hz

    def fixed(self, params: dict[str, Tensor]) -> StageReward:
        # Factor K once for every evaluation of the fixed reward.
        with torch.no_grad():
            alpha, _ = self._alpha(params)
        fixed = {k: v.detach() for k, v in params.items()}
        return StageReward(lambda z: self.cross_covariance(fixed, z) @ alpha, lambda u: self.control_reward(fixed, u))

    def log_prior(self, params: dict[str, Tensor], factor: object | None = None) -> Tensor:
        _, L = factor if factor is not None else self._alpha(params)  # type: ignore[misc]
        v = params["whitened"]
        K_inv = torch.cholesky_inverse(L)
        half_log_det = torch.log(torch.diagonal(L)).sum()
        lengthscale, _ = self.hyperparameters(params)
        ard = torch.log(self.ard_weight * lengthscale**-2 + 1.0).sum()
        # y^T K^-1 y = v^T v in the whitened coordinates.
        return -0.5 * (v * v).sum() / self.value_std**2 - half_log_det - 0.5 * (K_inv * K_inv).sum() - ard


# ---------------------------------------------------------------------------------------------
# The fit: the scale profiled out, the dummy feature and an augmented Lagrangian schedule
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Profile:
    """The likelihood with the reward's scale ``s`` profiled out (module docstring, item 4).

    The reward is ``s r`` with ``r`` normalised (its first control weight is 1). Every Laplace
    term is homogeneous in ``s``: with ``q = sum_i g_i^T H_i^-1 g_i`` and ``l = sum_i log|-H_i|``
    at ``s = 1`` and ``n = N T d_u``, ``log L(s) = s q / 2 + l / 2 + (n / 2) log s - (n / 2) log 2 pi``.
    Under the weak prior ``s ~ Exponential(mean s_0)`` the maximising scale is
    ``s* = n / (2 / s_0 - q)``, in closed form. Exactly stationary examples give ``q = 0`` and
    ``s* = n s_0 / 2``: the data say the demonstrator is (nearly) noiseless, the prior bounds how
    noiseless, and the normalised weights keep their meaning. Without the prior the likelihood
    grows like ``(n/2) log s`` for ever.

    Attributes:
        objective: ``log L(s*) + log p(s*)`` (a scalar tensor, differentiable).
        log_likelihood: ``log L(s*)``, the summed Laplace log-likelihood at the fitted scale.
        scale: ``s*``.
        terms: The per-demonstration terms at ``s = 1``.
    """

    objective: Tensor
    log_likelihood: Tensor
    scale: Tensor
    terms: LaplaceTerms


class Likelihood:
    """The Laplace likelihood of fixed demonstrations as a function of the reward's parameters
    (what does not depend on them, the dynamics' Jacobians and the reward inputs' derivatives,
    is computed once).

    Args:
        task: The dynamics and reward inputs.
        reward: The parametric reward.
        demos: The demonstrations.
        scale_prior_mean: ``s_0``, the prior mean of the reward's scale (:class:`Profile`).
    """

    def __init__(
        self, task: ControlTask, reward: IOCReward, demos: Trajectories, *, scale_prior_mean: float = 10.0
    ) -> None:
        if demos.controls.shape[-1] != task.control_dim or demos.starts.shape[-1] != task.state_dim:
            raise ValueError(
                f"demos must have d_x = {task.state_dim} and d_u = {task.control_dim}; "
                f"got {demos.starts.shape[-1]} and {demos.controls.shape[-1]}"
            )
        if not scale_prior_mean > 0:
            raise ValueError(f"scale_prior_mean must be positive; got {scale_prior_mean}")
        self.task = task
        self.reward = reward
        self.demos = demos
        self.scale_prior_mean = scale_prior_mean
        with torch.no_grad():
            states = task.rollout(demos.starts, demos.controls)
        self.lin = linearize(task, demos)
        self.inputs = input_derivatives(task, states)
        self.prepared = reward.prepare(self.inputs.z)
        self.control_grads, self.control_hessians = feature_derivatives(reward.control_features, demos.controls)

    def stage(self, params: dict[str, Tensor], factor: object | None = None) -> StageDerivatives:
        """The normalised reward's stage derivatives at the demonstrations, differentiable in ``params``."""
        gz, hz = self.reward.state_derivatives(params, self.inputs.z, self.prepared, factor)
        c = self.reward.control_weight_vector(params)
        gu = torch.einsum("ntfk,f->ntk", self.control_grads, c)
        huu = torch.einsum("ntfkl,f->ntkl", self.control_hessians, c)
        return chain_rule(gz, hz, gu, huu, self.inputs)

    def terms(
        self,
        params: dict[str, Tensor],
        theta_r: Tensor | float = 0.0,
        *,
        solve: bool = False,
        factor: object | None = None,
    ) -> LaplaceTerms:
        """Per-demonstration Laplace terms of the normalised reward (``s = 1``) at ``params``."""
        return laplace_terms(self.stage(params, factor), self.lin, dummy=theta_r, solve=solve)

    def profile(
        self, params: dict[str, Tensor], theta_r: Tensor | float = 0.0, *, factor: object | None = None
    ) -> Profile:
        """The likelihood at the best scale ``s*`` (:class:`Profile`); ``-inf`` where infeasible."""
        terms = self.terms(params, theta_r, factor=factor)
        N, T, d_u = self.demos.controls.shape
        n = float(N * T * d_u)
        q, l = terms.quadratic.sum(), terms.log_det.sum()
        s0 = self.scale_prior_mean
        scale = n / (2.0 / s0 - q)
        ll = 0.5 * scale * q + 0.5 * l + 0.5 * n * torch.log(scale) - 0.5 * n * math.log(2.0 * math.pi)
        if not bool(terms.feasible.all()):
            ll = ll * 0.0 - math.inf
        objective = ll - scale / s0 - math.log(s0)
        return Profile(objective=objective, log_likelihood=ll, scale=scale, terms=terms)

    def log_likelihood(self, params: dict[str, Tensor], scale: Tensor | float) -> Tensor:
        """The summed Laplace log-likelihood of the reward ``scale * r`` at ``params`` (no dummy)."""
        terms = self.terms(params)
        N, T, d_u = self.demos.controls.shape
        n = float(N * T * d_u)
        scale = torch.as_tensor(scale, dtype=terms.quadratic.dtype)
        ll = 0.5 * scale * terms.quadratic.sum() + 0.5 * terms.log_det.sum() + 0.5 * n * torch.log(scale)
        ll = ll - 0.5 * n * math.log(2.0 * math.pi)
        return ll if bool(terms.feasible.all()) else ll * 0.0 - math.inf


@dataclass(frozen=True)
class AugLagRound:
    """One augmented Lagrangian round of :func:`fit`.

    Attributes:
        log_likelihood: The summed Laplace log-likelihood at the round's end (at ``s*``, with
            the round's ``theta_r``).
        theta_r: The dummy feature's weight at the round's end.
        mu: The penalty weight used in the round.
        lam: The multiplier used in the round.
        iterations: L-BFGS iterations of the round.
        converged: Whether L-BFGS stopped on a tolerance.
    """

    log_likelihood: float
    theta_r: float
    mu: float
    lam: float
    iterations: int
    converged: bool


@dataclass(frozen=True)
class IOCResult:
    """What :func:`fit` learned.

    Attributes:
        params: The learned parameters of the normalised reward, by name (the first control
            weight, fixed at 1, is not among them).
        reward: The learned (normalised) reward, fixed at ``params``, for planning.
        scale: ``s*``, the fitted scale: the demonstrator's inverse temperature in units of the
            control cost (prior-limited for noiseless examples, :class:`Profile`).
        log_likelihood: The summed Laplace log-likelihood of the demonstrations under
            ``scale * reward`` without the dummy feature (``-inf`` if some ``-H`` is not negative
            definite there).
        log_prior: The reward's log prior at ``params``.
        theta_r: The dummy feature's final weight (at most ``tolerance`` when the schedule succeeded).
        rounds: Each augmented Lagrangian round.
        iterations: L-BFGS iterations over all rounds.
        evaluations: Objective evaluations over all rounds.
        seconds: Wall time of the fit, precomputation included.
        converged: Whether ``theta_r`` reached the tolerance and the last round's L-BFGS converged.
    """

    params: dict[str, Tensor]
    reward: StageReward
    scale: float
    log_likelihood: float
    log_prior: float
    theta_r: float
    rounds: tuple[AugLagRound, ...]
    iterations: int
    evaluations: int
    seconds: float
    converged: bool


# The value handed to L-BFGS where -H is not positive definite: large but finite, so that its
# strong-Wolfe line search backtracks (an infinite value turns its interpolation into nan).
_INFEASIBLE = 1e20


def find_feasible_dummy(likelihood: Likelihood, params: dict[str, Tensor], *, start: float = 2e-4) -> float:
    """A dummy weight ``theta_r`` that makes every demonstration's ``-H`` positive definite.

    As the reference code's ``auglagfindfeasible``: double from ``start`` until feasible, bisect
    between the last infeasible and the last feasible weight to a relative ``1e-4``, and return
    twice the smallest feasible weight found, to be conservative.
    """

    def feasible(weight: float) -> bool:
        with torch.no_grad():
            return bool(likelihood.terms(params, weight).feasible.all())

    last_bad, last_good, weight = 0.0, None, start
    for _ in range(400):
        if feasible(weight):
            last_good = weight
            if weight < 2 * start or (last_good - last_bad) / (last_good + last_bad) < 1e-4:
                break
            weight = 0.5 * (weight + last_bad)
        else:
            last_bad = weight
            weight = 2.0 * weight if last_good is None else 0.5 * (weight + last_good)
    if last_good is None:
        raise ValueError("no dummy weight up to 2^400 * start makes -H positive definite; the data are degenerate")
    return 2.0 * last_good


def fit(
    task: ControlTask,
    reward: IOCReward,
    demos: Trajectories,
    *,
    init: dict[str, Tensor] | None = None,
    scale_prior_mean: float = 10.0,
    max_iter: int = 500,
    max_rounds: int = 20,
    tolerance: float = 1e-5,
    tolerance_grad: float = 1e-4,
    tolerance_change: float = 1e-9,
    always_dummy: bool = False,
    generator: torch.Generator | None = None,
    progress: bool = False,
) -> IOCResult:
    """Maximise the Laplace likelihood of the demonstrations (plus the reward's log prior).

    The objective is :class:`Profile`'s (the scale profiled out under its weak prior) plus
    ``reward.log_prior``, minimised by the shared L-BFGS. Where ``-H`` is not positive definite
    the objective is undefined; L-BFGS is handed a large finite value there, so that its line
    search backs off, and ``log|-H|`` is a barrier against reaching that boundary from inside.

    When the start is infeasible (some ``-H`` not positive definite; or always, with
    ``always_dummy``), the dummy feature and its augmented Lagrangian schedule follow the
    reference code (``Auglag``): ``theta_r`` starts at :func:`find_feasible_dummy`; each round
    minimises ``-objective(theta, theta_r) + 1/2 mu theta_r^2 - lam theta_r`` (``theta_r`` kept
    positive by a transform); then ``lam <- lam - mu theta_r``, and ``mu`` grows tenfold when
    ``theta_r`` did not at least halve. It stops when ``theta_r <= tolerance`` after a converged
    round or for two rounds in a row, or after ``max_rounds`` rounds. A feasible start needs no
    dummy and runs one round without it.

    Args:
        task: The dynamics and reward inputs.
        reward: The parametric reward (its first control weight fixes the normalisation).
        demos: The demonstrations.
        init: Initial parameters (default: ``reward.initial_params``).
        scale_prior_mean: ``s_0`` of the scale's prior (:class:`Profile`): larger is weaker.
        max_iter: L-BFGS iterations per round (the reference uses 200 per round; one round from
            a feasible start gets the default 500).
        max_rounds: Augmented Lagrangian rounds at most (the reference uses 20).
        tolerance: When ``theta_r`` counts as zero.
        tolerance_grad: L-BFGS's gradient tolerance.
        tolerance_change: L-BFGS's tolerance on the change of the objective, relative to the
            objective's magnitude at the start of the round.
        always_dummy: Run the dummy-feature schedule even from a feasible start.
        generator: For the initial parameters.
        progress: Show a progress bar over rounds.

    Returns:
        An :class:`IOCResult`.
    """
    started = time.perf_counter()
    likelihood = Likelihood(task, reward, demos, scale_prior_mean=scale_prior_mean)
    params = {k: v.detach().clone() for k, v in (init or reward.initial_params(generator=generator)).items()}
    with torch.no_grad():
        feasible_start = bool(likelihood.terms(params).feasible.all())
    use_dummy = always_dummy or not feasible_start
    theta_r = find_feasible_dummy(likelihood, params) if use_dummy else 0.0
    constraints: dict[str, Constraint] = dict(reward.constraints())
    if use_dummy:
        constraints["theta_r"] = Positive()

    def base(p: dict[str, Tensor]) -> Tensor:
        rest = {k: v for k, v in p.items() if k != "theta_r"}
        factor = reward.factor(rest)
        dummy = p.get("theta_r", 0.0)
        return -(likelihood.profile(rest, dummy, factor=factor).objective + reward.log_prior(rest, factor))

    mu = lam = 0.0
    if use_dummy:
        # mu as the reference initialises it: 0.1 mean |gradient| / theta_r, clamped to [1e-2, 1e2].
        start = {k: v.clone().requires_grad_(True) for k, v in params.items()}
        start["theta_r"] = torch.tensor(theta_r, dtype=reward.dtype, requires_grad=True)
        grads = torch.autograd.grad(base(start), list(start.values()), allow_unused=True)
        mean_grad = torch.cat([g.reshape(-1).abs() for g in grads if g is not None]).mean().item()
        mu = min(max(0.1 * mean_grad / theta_r, 1e-2), 1e2)

    rounds: list[AugLagRound] = []
    iterations = evaluations = satisfied = 0
    previous = theta_r
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=max_rounds if use_dummy else 1, desc="continuous IOC", leave=False)
    while True:
        if rounds:
            lam = lam - mu * theta_r
            if theta_r > 0.5 * previous and theta_r > tolerance:
                mu = mu * 10.0
        previous = theta_r

        def objective(p: dict[str, Tensor], mu: float = mu, lam: float = lam) -> Tensor:
            value = base(p)
            if not torch.isfinite(value):
                return sum(v.sum() for v in p.values()) * 0.0 + _INFEASIBLE
            if "theta_r" not in p:
                return value
            w = p["theta_r"]
            return value + 0.5 * mu * w * w - lam * w

        init_r = dict(params)
        if use_dummy:
            init_r["theta_r"] = torch.tensor(max(theta_r, 1e-300), dtype=reward.dtype)
        with torch.no_grad():
            magnitude = abs(float(objective(init_r)))
        result = minimize(
            objective,
            init_r,
            constraints=constraints,
            max_iter=max_iter,
            tolerance_grad=tolerance_grad,
            tolerance_change=tolerance_change * max(1.0, magnitude),
        )
        params = {k: v for k, v in result.params.items() if k != "theta_r"}
        theta_r = float(result.params["theta_r"]) if use_dummy else 0.0
        iterations += result.iterations
        evaluations += result.evaluations
        with torch.no_grad():
            ll = float(likelihood.profile(params, theta_r).log_likelihood)
        rounds.append(AugLagRound(ll, theta_r, mu, lam, result.iterations, result.converged))
        if bar is not None:
            bar.update(1)
            bar.set_postfix(log_likelihood=f"{ll:.4g}", theta_r=f"{theta_r:.2e}")
        if not use_dummy:
            break
        # As the reference: stop once theta_r is at the tolerance and L-BFGS converged, or two
        # rounds after theta_r first got there.
        satisfied = satisfied + 1 if theta_r <= tolerance else 0
        if (satisfied and result.converged) or satisfied >= 2 or len(rounds) >= max_rounds:
            break
    if bar is not None:
        bar.close()
    with torch.no_grad():
        final = likelihood.profile(params, 0.0)
        final_prior = float(reward.log_prior(params))
    return IOCResult(
        params=params,
        reward=reward.fixed(params),
        scale=float(final.scale),
        log_likelihood=float(final.log_likelihood),
        log_prior=final_prior,
        theta_r=theta_r,
        rounds=tuple(rounds),
        iterations=iterations,
        evaluations=evaluations,
        seconds=time.perf_counter() - started,
        converged=theta_r <= tolerance and rounds[-1].converged,
    )


# ---------------------------------------------------------------------------------------------
# The tabular baseline: MaxEnt IRL on a discretised task
# ---------------------------------------------------------------------------------------------


class DiscreteTask(Protocol):
    """A task discretised into a finite-horizon tabular MDP (e.g. ``Plane.discretize``).

    Attributes:
        mdp: The MDP (discount 1).
        features: ``S x A x F`` features of each state-action pair.
    """

    mdp: TabularMDP
    features: Tensor

    def state_weights(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """Indices and interpolation weights (``... x K`` each) of continuous states."""
        ...

    def action_weights(self, controls: Tensor) -> tuple[Tensor, Tensor]:
        """Indices and interpolation weights (``... x K`` each) of continuous controls."""
        ...


@dataclass(frozen=True)
class DiscreteMaxEntResult:
    """MaxEnt IRL on a discretised task.

    Attributes:
        weights: ``F`` learned weights of the discrete task's features.
        log_likelihood: The demonstrations' (fractional) log-likelihood at ``weights``.
        seconds: Wall time of the fit.
        iterations: L-BFGS iterations.
    """

    weights: Tensor
    log_likelihood: float
    seconds: float
    iterations: int


def discretized_maxent(
    discrete: DiscreteTask, task: ControlTask, demos: Trajectories, *, l2: float = 1e-6, max_iter: int = 500
) -> DiscreteMaxEntResult:
    """Finite-horizon MaxEnt IRL (Ziebart et al. 2008) on a discretised task, the baseline of
    Levine and Koltun 2012 (section 7), as the reference code's ``MaxEnt/maxentrun.m``.

    Each demonstrated step ``(x_{t-1}, u_t)`` is spread over the discrete state-action pairs by
    the product of its state and action interpolation weights; the likelihood
    ``sum_t sum_{s,a} mu_t(s, a) log pi_t(a | s)`` of the time-indexed soft-optimal policy for
    ``r = F w`` (soft value iteration over the horizon, :mod:`rewardgp.irl.soft_vi`) is maximised
    by the shared L-BFGS.

    Args:
        discrete: The discretised task.
        task: The continuous task (for the demonstrations' states).
        demos: The demonstrations.
        l2: A small ``l2/2 ||w||^2`` keeping the weights finite where the data leave a direction free.
        max_iter: L-BFGS iterations.
    """
    started = time.perf_counter()
    mdp = discrete.mdp
    with torch.no_grad():
        states = task.rollout(demos.starts, demos.controls)
    previous = torch.cat([demos.starts.unsqueeze(1), states[:, :-1]], dim=1)  # N x T x d_x
    s_idx, s_w = discrete.state_weights(previous)
    a_idx, a_w = discrete.action_weights(demos.controls)
    T = demos.controls.shape[1]
    S, A = mdp.num_states, mdp.num_actions
    pair = s_idx.unsqueeze(-1) * A + a_idx.unsqueeze(-2)  # N x T x K x K
    weight = s_w.unsqueeze(-1) * a_w.unsqueeze(-2)
    counts = torch.zeros(T, S * A, dtype=mdp.dtype, device=mdp.device)
    time_index = torch.arange(T, device=mdp.device).view(1, T, 1, 1).expand_as(pair)
    counts.index_put_((time_index.reshape(-1), pair.reshape(-1)), weight.reshape(-1).to(mdp.dtype), accumulate=True)
    counts = counts.view(T, S, A)
    features = discrete.features

    def objective(params: dict[str, Tensor]) -> Tensor:
        w = params["w"]
        solution = soft_value_iteration_finite(mdp, features @ w, horizon=T)
        return -(counts * solution.log_policy).sum() + 0.5 * l2 * (w * w).sum()

    w0 = torch.zeros(features.shape[-1], dtype=mdp.dtype, device=mdp.device)
    result = minimize(objective, {"w": w0}, max_iter=max_iter, tolerance_grad=1e-7)
    w = result.params["w"]
    return DiscreteMaxEntResult(
        weights=w,
        log_likelihood=-(result.value - 0.5 * l2 * float((w * w).sum())),
        seconds=time.perf_counter() - started,
        iterations=result.iterations,
    )
