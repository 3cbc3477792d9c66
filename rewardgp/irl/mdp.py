"""Tabular Markov decision processes with sparse transitions.

Every state-action pair reaches only a few successors (a grid move, a lane change), so a
``TabularMDP`` stores, per pair, ``K`` successor states and their probabilities: the
``sa_s`` / ``sa_p`` layout of Levine's IRL toolkit. A 256 x 256 grid with 5 actions and 5
successors is 1.6 million entries (26 MB in float64), where a dense ``S x A x S`` array
would need 172 GB.

For speed the pairs are also held as two compressed sparse row matrices: ``P`` of shape
``A*S x S`` (row ``a*S + s`` holds ``P(. | s, a)``) for expectations ``E[V(s') | s, a]``,
and its transpose for pushing a distribution over pairs forward to next states. Both
products are differentiable (each is the other's backward).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import torch
from torch import Tensor

from rewardgp._checks import as_tensor, check_finite


@dataclass(frozen=True, eq=False)
class TabularMDP:
    """A finite MDP: states ``0..S-1``, actions ``0..A-1``, sparse transitions, a discount.

    Rewards are not part of the MDP: every solver takes them as an argument, so one MDP
    serves any reward (a learned one, a true one, a batch of them).

    Attributes:
        successors: ``S x A x K`` integer tensor; ``successors[s, a, k]`` is the k-th state
            that action ``a`` can lead to from ``s``. Repeats are allowed (their
            probabilities add up); padding entries may point anywhere with probability 0.
        probabilities: ``S x A x K`` floating tensor; ``P(successors[s, a, k] | s, a)``.
            Its dtype and device are the MDP's: rewards and policies must match them.
        discount: ``gamma`` in ``[0, 1]``; 1 only for finite-horizon use.
        initial: ``S`` initial state distribution (uniform when not given).
    """

    successors: Tensor
    probabilities: Tensor
    discount: float
    initial: Tensor | None = None
    _forward: Tensor = field(init=False, repr=False)
    _backward: Tensor = field(init=False, repr=False)

    def __post_init__(self) -> None:
        successors = self.successors
        if not isinstance(successors, Tensor):
            raise ValueError(f"successors must be an integer tensor; got {type(successors).__name__}")
        if successors.is_floating_point() or successors.is_complex() or successors.dtype == torch.bool:
            raise ValueError(f"successors must be an integer tensor; got {successors.dtype}")
        if successors.dim() != 3:
            raise ValueError(f"successors must have 3 dimensions (S x A x K); got shape {tuple(successors.shape)}")
        probabilities = as_tensor("probabilities", self.probabilities, ndim=3)
        if not probabilities.is_floating_point():
            raise ValueError(f"probabilities must be floating point; got {probabilities.dtype}")
        if successors.shape != probabilities.shape:
            raise ValueError(
                f"successors and probabilities must have the same shape S x A x K; "
                f"got {tuple(successors.shape)} and {tuple(probabilities.shape)}"
            )
        if successors.device != probabilities.device:
            raise ValueError(
                f"successors and probabilities must be on one device; got {successors.device} and "
                f"{probabilities.device}"
            )
        num_states, num_actions, _ = successors.shape
        if num_states == 0 or num_actions == 0 or successors.shape[2] == 0:
            raise ValueError(f"an MDP needs states, actions and successors; got shape {tuple(successors.shape)}")
        check_finite("probabilities", probabilities)
        bad = (successors < 0) | (successors >= num_states)
        if bad.any():
            s, a, k = (int(i) for i in bad.nonzero()[0])
            raise ValueError(
                f"successors must be states in [0, {num_states}); got {int(successors[s, a, k])} "
                f"for (state {s}, action {a}, entry {k})"
            )
        if (probabilities < 0).any():
            s, a, k = (int(i) for i in (probabilities < 0).nonzero()[0])
            raise ValueError(
                f"probabilities must be non-negative; got {probabilities[s, a, k].item()} "
                f"for (state {s}, action {a}, entry {k})"
            )
        totals = probabilities.sum(-1)
        slack = 1e-5 if probabilities.dtype in (torch.float16, torch.bfloat16, torch.float32) else 1e-9
        off = (totals - 1).abs() > slack * probabilities.shape[2]
        if off.any():
            s, a = (int(i) for i in off.nonzero()[0])
            raise ValueError(
                f"probabilities must sum to 1 for each (state, action); (state {s}, action {a}) sums to "
                f"{totals[s, a].item()}"
            )
        discount = float(self.discount)
        if not 0.0 <= discount <= 1.0:
            raise ValueError(f"discount must lie in [0, 1]; got {self.discount}")
        if self.initial is None:
            initial = torch.full(
                (num_states,), 1.0 / num_states, dtype=probabilities.dtype, device=probabilities.device
            )
        else:
            initial = check_distribution("initial", self.initial, num_states=num_states, like=probabilities)
        object.__setattr__(self, "successors", successors.long())
        object.__setattr__(self, "probabilities", probabilities)
        object.__setattr__(self, "discount", discount)
        object.__setattr__(self, "initial", initial)
        forward, backward = _csr_pair(successors.long(), probabilities)
        object.__setattr__(self, "_forward", forward)
        object.__setattr__(self, "_backward", backward)

    @classmethod
    def from_dense(cls, transitions: Tensor, *, discount: float, initial: Tensor | None = None) -> TabularMDP:
        """Build from a dense ``S x A x S`` array ``P(s' | s, a)`` (small MDPs, tests).

        ``K`` is the largest number of successors of any pair; shorter rows are padded
        with probability 0.
        """
        transitions = as_tensor("transitions", transitions, ndim=3)
        if transitions.shape[0] != transitions.shape[2]:
            raise ValueError(f"transitions must have shape S x A x S; got {tuple(transitions.shape)}")
        width = max(int((transitions > 0).sum(-1).max()), 1)
        probabilities, successors = torch.topk(transitions, width, dim=-1)
        return cls(successors, probabilities, discount, initial)

    @property
    def num_states(self) -> int:
        """``S``."""
        return self.successors.shape[0]

    @property
    def num_actions(self) -> int:
        """``A``."""
        return self.successors.shape[1]

    @property
    def dtype(self) -> torch.dtype:
        """The floating dtype of the probabilities, which rewards and policies must share."""
        return self.probabilities.dtype

    @property
    def device(self) -> torch.device:
        """Where the MDP lives."""
        return self.probabilities.device

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> TabularMDP:
        """A copy on another device and/or with another floating dtype."""
        return TabularMDP(
            self.successors.to(device),
            self.probabilities.to(device=device, dtype=dtype),
            self.discount,
            self.initial.to(device=device, dtype=dtype),
        )

    def with_initial(self, initial: Tensor) -> TabularMDP:
        """The same MDP with another initial distribution ``S``."""
        return TabularMDP(self.successors, self.probabilities, self.discount, initial)

    def dense(self) -> Tensor:
        """The dense ``S x A x S`` transition array (for small MDPs and tests)."""
        out = torch.zeros(self.num_states, self.num_actions, self.num_states, dtype=self.dtype, device=self.device)
        return out.scatter_add_(2, self.successors, self.probabilities)

    def expected(self, values: Tensor) -> Tensor:
        """``E[values(s') | s, a]``: ``... x S`` in, ``... x S x A`` out (differentiable).

        The result is a strided view of action-major memory (see :meth:`expected_by_action`).
        """
        return self.expected_by_action(values).transpose(-1, -2)

    def expected_by_action(self, values: Tensor) -> Tensor:
        """``E[values(s') | s, a]`` in action-major layout: ``... x S`` in, ``... x A x S`` out.

        Reductions over actions (logsumexp, max, a policy's mean) are 2-3x faster over the
        contiguous rows of this layout than over the last dimension of ``S x A``.
        """
        num_states, num_actions = self.num_states, self.num_actions
        if values.dim() == 1:
            if values.requires_grad:
                out = _SparseProduct.apply(self._forward, self._backward, values[:, None]).squeeze(-1)
            else:
                out = self._forward @ values
            return out.view(num_actions, num_states)
        batch = values.shape[:-1]
        flat = values.reshape(-1, num_states).t().contiguous()
        out = _SparseProduct.apply(self._forward, self._backward, flat)  # (A S) x B
        return out.t().reshape(*batch, num_actions, num_states)

    def pushforward(self, weights: Tensor) -> Tensor:
        """``sum_{s,a} weights(s, a) P(s' | s, a)``: ``... x S x A`` in, ``... x S`` out.

        With ``weights = D(s) pi(a | s)`` this is the next-state distribution.
        """
        return self.pushforward_by_action(weights.transpose(-1, -2))

    def pushforward_by_action(self, weights: Tensor) -> Tensor:
        """:meth:`pushforward` for action-major weights ``... x A x S``."""
        num_states, num_actions = self.num_states, self.num_actions
        if weights.dim() == 2:
            if weights.requires_grad:
                flat = weights.reshape(num_actions * num_states, 1).contiguous()
                return _SparseProduct.apply(self._backward, self._forward, flat).squeeze(-1)
            return self._backward @ weights.reshape(-1)
        batch = weights.shape[:-2]
        flat = weights.reshape(-1, num_actions * num_states).t().contiguous()
        out = _SparseProduct.apply(self._backward, self._forward, flat)  # S x B
        return out.t().reshape(*batch, num_states)

    def sample_next(self, states: Tensor, actions: Tensor, *, generator: torch.Generator | None = None) -> Tensor:
        """Draw ``s' ~ P(. | s, a)`` for each pair of equal-shaped integer tensors."""
        probabilities = self.probabilities[states, actions]
        flat = probabilities.reshape(-1, probabilities.shape[-1])
        pick = torch.multinomial(flat.cpu().double(), 1, generator=generator).to(self.device)
        picked = self.successors[states, actions].reshape(-1, flat.shape[-1]).gather(1, pick)
        return picked.reshape(states.shape)


def check_distribution(name: str, value: object, *, num_states: int, like: Tensor) -> Tensor:
    """Validate a probability vector over ``num_states`` states with ``like``'s dtype and device."""
    value = as_tensor(name, value, ndim=1)
    if value.shape[0] != num_states:
        raise ValueError(f"{name} must have {num_states} entries (one per state); got {value.shape[0]}")
    value = value.to(dtype=like.dtype, device=like.device)
    check_finite(name, value)
    if (value < 0).any():
        index = int((value < 0).nonzero()[0])
        raise ValueError(f"{name} must be non-negative; got {value[index].item()} at state {index}")
    total = float(value.sum())
    if abs(total - 1.0) > 1e-6:
        raise ValueError(f"{name} must sum to 1; got {total}")
    return value


def random_mdp(
    num_states: int,
    num_actions: int,
    *,
    branch_factor: int = 5,
    discount: float = 0.9,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float64,
) -> TabularMDP:
    """A random sparse MDP: each pair reaches ``1..branch_factor`` distinct random states
    with Dirichlet(1, ..., 1) probabilities (the recipe of seals' ``RandomTransitionEnv``,
    after Sutton's random MDPs), with a uniform initial distribution.
    """
    if num_states < branch_factor or branch_factor < 1:
        raise ValueError(f"need 1 <= branch_factor <= num_states; got {branch_factor} and {num_states}")
    pairs = num_states * num_actions
    counts = torch.randint(1, branch_factor + 1, (pairs,), generator=generator)
    # Distinct successors: the first `branch_factor` of a random ranking of states, found
    # by rejection on collisions (rare when branch_factor << num_states).
    successors = torch.randint(0, num_states, (pairs, branch_factor), generator=generator)
    while True:
        ordered = successors.sort(-1).values
        duplicate = (ordered[:, 1:] == ordered[:, :-1]).any(-1)
        if not duplicate.any():
            break
        rows = duplicate.nonzero().squeeze(-1)
        successors[rows] = torch.randint(0, num_states, (len(rows), branch_factor), generator=generator)
    gamma = -torch.log(torch.rand(pairs, branch_factor, generator=generator, dtype=torch.float64))
    mask = torch.arange(branch_factor) < counts[:, None]
    gamma = gamma * mask
    probabilities = (gamma / gamma.sum(-1, keepdim=True)).to(dtype)
    return TabularMDP(
        successors.view(num_states, num_actions, branch_factor),
        probabilities.view(num_states, num_actions, branch_factor),
        discount,
    )


def _csr_pair(successors: Tensor, probabilities: Tensor) -> tuple[Tensor, Tensor]:
    """``P`` as an ``A*S x S`` CSR matrix and its transpose, duplicates summed, zeros dropped.

    Rows are action-major (row ``a S + s`` holds ``P(. | s, a)``): a reduction over actions
    (logsumexp, max, a policy's expectation) then runs over contiguous memory, which is
    2-3x faster than over the last dimension of an ``S x A`` array. The forward matrix's rows
    are then padded to one length (see :func:`_uniform_rows`).
    """
    num_states, num_actions, width = successors.shape
    pair = torch.arange(num_states * num_actions, device=successors.device).view(num_states, num_actions)
    rows = (pair % num_actions * num_states + pair // num_actions).reshape(-1).repeat_interleave(width)
    cols = successors.reshape(-1)
    vals = probabilities.reshape(-1)
    keep = vals > 0
    rows, cols, vals = rows[keep], cols[keep], vals[keep]
    shape = (num_states * num_actions, num_states)
    with warnings.catch_warnings():
        # torch flags sparse CSR as beta; the products used here are long-standing ones.
        warnings.simplefilter("ignore", UserWarning)
        forward = torch.sparse_coo_tensor(torch.stack([rows, cols]), vals, shape).coalesce()
        backward = torch.sparse_coo_tensor(forward.indices().flip(0), forward.values(), shape[::-1]).coalesce()
        return _to_csr(_uniform_rows(forward.to_sparse_csr())), _to_csr(backward.to_sparse_csr())


def _uniform_rows(csr: Tensor) -> Tensor:
    """``csr`` with every row padded by explicit zeros to the longest row's length.

    A CSR product whose row lengths vary at random (a random MDP's pairs reach 1..K states)
    mispredicts the end of nearly every row: at 4,096 states, 5 actions and 1..5 successors
    the product takes 2.5x longer than over rows padded to 5. The padding repeats each row's
    last column, so it reads no new memory, and adds at most the ``S x A x K`` entries the
    MDP already stores. The transpose (rows of ~K A entries each) gains nothing and is left.
    """
    crow, col, val = csr.crow_indices(), csr.col_indices(), csr.values()
    lengths = crow.diff()
    width = int(lengths.max()) if lengths.numel() else 0
    if width == 0 or bool((lengths == width).all()):
        return csr
    num_rows = lengths.numel()
    row = torch.repeat_interleave(torch.arange(num_rows, device=col.device), lengths)
    slot = torch.arange(col.numel(), device=col.device) - crow[:-1][row]
    last = col[(crow[1:] - 1).clamp_min(0)]  # an empty row (no entry at all) pads with column 0
    last = torch.where(lengths > 0, last, torch.zeros_like(last))
    padded_col = last.unsqueeze(-1).repeat(1, width)
    padded_val = val.new_zeros(num_rows, width)
    padded_col[row, slot] = col
    padded_val[row, slot] = val
    padded_crow = torch.arange(0, num_rows * width + 1, width, dtype=crow.dtype, device=crow.device)
    return torch.sparse_csr_tensor(
        padded_crow, padded_col.reshape(-1), padded_val.reshape(-1), csr.shape, check_invariants=False
    )


def _to_csr(csr: Tensor) -> Tensor:
    if csr.values().numel() < 2**31 - 1 and csr.shape[0] < 2**31 - 1:
        # 32-bit indices move a third fewer bytes per product than 64-bit ones.
        csr = torch.sparse_csr_tensor(
            csr.crow_indices().int(), csr.col_indices().int(), csr.values(), csr.shape, check_invariants=False
        )
    return csr


class _SparseProduct(torch.autograd.Function):
    """``matrix @ x`` for a constant CSR ``matrix`` whose transpose is given for backward."""

    @staticmethod
    def forward(ctx, matrix: Tensor, transpose: Tensor, x: Tensor) -> Tensor:  # type: ignore[override]
        ctx.transpose = transpose
        ctx.matrix = matrix
        return matrix @ x

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[None, None, Tensor]:  # type: ignore[override]
        return None, None, _SparseProduct.apply(ctx.transpose, ctx.matrix, grad)
