"""Derivatives along trajectories: the dynamics' Jacobians, the reward inputs' and the reward's.

Levine and Koltun 2012, eq. 5: the Laplace likelihood needs the gradient ``g`` and Hessian
``H = J^T H_x J + H_u`` of the summed reward with respect to the action sequence, ``J = dx/du``
block lower triangular and the dynamics' second derivative treated as zero (section 5). Here
are the per-step pieces: ``A_t``, ``B_t`` (:func:`linearize`), the reward inputs ``z = phi(x)``
with their Jacobian and Hessian (:func:`input_derivatives`), the per-step reward's derivatives
in ``x_t`` and ``u_t`` by the chain rule (:func:`chain_rule`, :func:`stage_derivatives`), and
``g`` by one backward sweep (:func:`action_gradient`). ``J`` is never formed.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from rewardgp.irl.ioc.data import ControlTask, StageReward, Trajectories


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


def grad_and_hessian(fn: Callable[[Tensor], Tensor], points: Tensor, create_graph: bool) -> tuple[Tensor, Tensor]:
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
    gz, hz = grad_and_hessian(reward.state, inputs.z, create_graph)
    gu, huu = grad_and_hessian(reward.control, controls, create_graph)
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
