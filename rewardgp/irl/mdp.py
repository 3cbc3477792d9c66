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

import numpy as np
import torch
from torch import Tensor

from rewardgp._checks import (
    SUM_ULPS,
    as_index_tensor,
    as_int,
    as_real,
    as_tensor,
    check_finite,
    coarser,
    sum_tolerance,
)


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
            Its dtype and device are the MDP's: rewards and policies must match them. Each
            row must sum to 1 within what rounding to this dtype leaves
            (:func:`~rewardgp._checks.sum_tolerance` of its ``K`` terms); rows rounded to a
            coarser dtype (a float32 matrix cast to float64) go through :func:`renormalize_rows`.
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
        successors = as_index_tensor("successors", self.successors)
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
        _check_non_negative("probabilities", probabilities, "entry")
        _check_rows_sum_to_one(probabilities)
        discount = as_real("discount", self.discount, minimum=0.0, maximum=1.0)
        if self.initial is None:
            initial = torch.full(
                (num_states,), 1.0 / num_states, dtype=probabilities.dtype, device=probabilities.device
            )
        else:
            initial = check_distribution("initial", self.initial, num_states=num_states, like=probabilities)
        object.__setattr__(self, "successors", successors)
        object.__setattr__(self, "probabilities", probabilities)
        object.__setattr__(self, "discount", discount)
        object.__setattr__(self, "initial", initial)
        forward, backward = _csr_pair(successors, probabilities)
        object.__setattr__(self, "_forward", forward)
        object.__setattr__(self, "_backward", backward)

    @classmethod
    def from_dense(
        cls,
        transitions: Tensor,
        *,
        discount: float,
        initial: Tensor | None = None,
        renormalize: bool = False,
    ) -> TabularMDP:
        """Build from a dense ``S x A x S`` array ``P(s' | s, a)`` (small MDPs, tests, seals' matrices).

        ``K`` is the largest number of successors of any pair; shorter rows are padded
        with probability 0.

        Args:
            transitions: ``S x A x S`` non-negative probabilities, each ``(s, a)`` row summing to 1.
            discount: ``gamma`` in ``[0, 1]``.
            initial: ``S`` initial distribution; uniform when not given.
            renormalize: Divide each row by its sum first, for rows that were rounded to
                float32 and cast up (seals' matrices: rows of a float32 matrix read as float64
                sum to ``1 +- 4e-8``, which float64's tolerance refuses). Rows off by more than
                float32 rounding, and negative entries, are still refused (see
                :func:`renormalize_rows`).
        """
        transitions = as_tensor("transitions", transitions, ndim=3)
        if transitions.shape[0] != transitions.shape[2]:
            raise ValueError(f"transitions must have shape S x A x S; got {tuple(transitions.shape)}")
        if not transitions.is_floating_point():
            raise ValueError(f"transitions must be floating point; got {transitions.dtype}")
        check_finite("transitions", transitions)
        _check_non_negative("transitions", transitions, "next state")
        if renormalize:
            transitions = renormalize_rows(transitions)
        width = max(int((transitions > 0).sum(-1).max()), 1)
        probabilities, successors = torch.topk(transitions, width, dim=-1)
        return cls(successors, probabilities, discount, initial)

    @classmethod
    def from_model(
        cls,
        transition_matrix: Tensor | np.ndarray,
        initial_state_dist: Tensor | np.ndarray | None = None,
        *,
        discount: float = 1.0,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ) -> TabularMDP:
        """Build from a dense model in seals' layout (``TabularModelPOMDP.transition_matrix``).

        The arrays may be numpy or torch, in any floating dtype. Those given in a coarser dtype
        than ``dtype`` (seals builds its matrices in float32; rows then sum to ``1 +- 4e-8`` in
        float64) are divided by their sums (:func:`renormalize_rows`, with the given dtype's
        rounding as the allowed error); those given in ``dtype`` or finer are taken as they are
        and checked exactly, so a float64 array is used bit for bit.

        Args:
            transition_matrix: ``S x A x S`` probabilities ``P(s' | s, a)``, indexed
                ``[s, a, s']`` as in seals and imitation.
            initial_state_dist: ``S`` initial distribution; uniform when not given.
            discount: ``gamma`` in ``[0, 1]``; 1 (the default, as imitation's) for a finite horizon.
            dtype: The MDP's floating dtype.
            device: Where the MDP lives (the arrays' device by default, the CPU for numpy).

        Returns:
            The MDP, stored sparsely (:meth:`from_dense`).
        """
        transitions = _as_model_array("transition_matrix", transition_matrix, ndim=3)
        transitions = _in_dtype("transition_matrix", transitions, dtype=dtype, device=device)
        initial = None
        if initial_state_dist is not None:
            initial = _as_model_array("initial_state_dist", initial_state_dist, ndim=1)
            if initial.shape[0] != transitions.shape[0]:
                raise ValueError(
                    f"initial_state_dist must have {transitions.shape[0]} entries (one per state of "
                    f"transition_matrix); got {initial.shape[0]}"
                )
            initial = _in_dtype("initial_state_dist", initial, dtype=dtype, device=transitions.device)
        return cls.from_dense(transitions, discount=discount, initial=initial)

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
        """A copy on another device and/or with another floating dtype.

        Cast to a finer dtype (float32 to float64), rows keep the old dtype's rounding, which
        the new one's tolerance refuses: they are renormalised (:func:`renormalize_rows`).
        """
        probabilities = self.probabilities.to(device=device, dtype=dtype)
        initial = self.initial.to(device=device, dtype=dtype)
        if probabilities.is_floating_point() and torch.finfo(probabilities.dtype).eps < torch.finfo(self.dtype).eps:
            probabilities = renormalize_rows(probabilities, precision=self.dtype)
            initial = renormalize_rows(initial, precision=self.dtype)
        return TabularMDP(self.successors.to(device), probabilities, self.discount, initial)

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

    def expected_by_action(self, values: Tensor, *, out: Tensor | None = None) -> Tensor:
        """``E[values(s') | s, a]`` in action-major layout: ``... x S`` in, ``... x A x S`` out.

        Reductions over actions (logsumexp, max, a policy's mean) are 2-3x faster over the
        contiguous rows of this layout than over the last dimension of ``S x A``.

        Args:
            values: ``... x S``.
            out: A contiguous ``A x S`` tensor to write into, for one ``S`` vector that needs no
                gradient (the solvers' sweeps: one product, no allocation, no copy).
        """
        num_states, num_actions = self.num_states, self.num_actions
        if out is not None:
            _check_out(out, values, (num_actions, num_states), num_states)
            torch.mv(self._forward, values, out=out.view(-1))
            return out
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

    def pushforward_by_action(self, weights: Tensor, *, out: Tensor | None = None) -> Tensor:
        """:meth:`pushforward` for action-major weights ``... x A x S``.

        Args:
            weights: ``... x A x S``.
            out: A contiguous ``S`` tensor to write into, for one ``A x S`` array of weights (contiguous)
                that needs no gradient (as in :meth:`expected_by_action`).
        """
        num_states, num_actions = self.num_states, self.num_actions
        if out is not None:
            _check_out(out, weights, (num_states,), (num_actions, num_states))
            torch.mv(self._backward, weights.view(-1), out=out)
            return out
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
        """Draw ``s' ~ P(. | s, a)`` for each pair of equal-shaped integer tensors (or arrays, lists)."""
        states = _check_indices("states", states, self.num_states).to(self.device)
        actions = _check_indices("actions", actions, self.num_actions).to(self.device)
        if states.shape != actions.shape:
            raise ValueError(
                f"states and actions must have the same shape; got {tuple(states.shape)} and {tuple(actions.shape)}"
            )
        probabilities = self.probabilities[states, actions]
        flat = probabilities.reshape(-1, probabilities.shape[-1])
        pick = torch.multinomial(flat.cpu().double(), 1, generator=generator).to(self.device)
        picked = self.successors[states, actions].reshape(-1, flat.shape[-1]).gather(1, pick)
        return picked.reshape(states.shape)


def check_distribution(name: str, value: object, *, num_states: int, like: Tensor) -> Tensor:
    """Validate a probability vector over ``num_states`` states; return it in ``like``'s dtype and device.

    The sum may be off 1 by what rounding to the coarser of the given dtype and ``like``'s
    leaves (:func:`~rewardgp._checks.sum_tolerance` of ``num_states`` terms); a list is read
    in ``like``'s dtype.
    """
    if not isinstance(value, Tensor | np.ndarray):
        value = as_tensor(name, value, ndim=1, dtype=like.dtype)
    value = as_tensor(name, value, ndim=1)
    if value.shape[0] != num_states:
        raise ValueError(f"{name} must have {num_states} entries (one per state); got {value.shape[0]}")
    precision = coarser(value.dtype, like.dtype)
    value = value.to(dtype=like.dtype, device=like.device)
    check_finite(name, value)
    if (value < 0).any():
        index = int((value < 0).nonzero()[0])
        raise ValueError(f"{name} must be non-negative; got {value[index].item()} at state {index}")
    total = float(value.sum())
    slack = sum_tolerance(precision, num_states)
    if not abs(total - 1.0) <= slack:
        raise ValueError(f"{name} must sum to 1 (within {slack:.1e} for {precision}); got {total}")
    return value


def renormalize_rows(probabilities: Tensor, *, precision: torch.dtype = torch.float32) -> Tensor:
    """Probabilities divided by their row sums (last dimension), for rows off 1 by rounding only.

    The explicit step for data rounded to a coarser dtype than it is used in: rows of a
    float32 matrix cast to float64 sum to ``1 +- 4e-8``, within float32's rounding but far
    outside float64's. A row may be off by at most ``sum_tolerance(precision, n)`` for its
    ``n`` positive entries (4.3e-6 for 5 entries in float32; see
    :func:`~rewardgp._checks.sum_tolerance`); a row further off (a sum of 0.9) is wrong data,
    not rounding, and is refused, as are negative and non-finite entries.

    Args:
        probabilities: ``... x K`` non-negative rows.
        precision: The dtype the rows were rounded to; the coarser of it and the tensor's own
            dtype sets the allowed error.

    Returns:
        ``... x K`` rows that sum to 1 in the tensor's dtype.
    """
    probabilities = as_tensor("probabilities", probabilities)
    if not probabilities.is_floating_point() or probabilities.dim() == 0:
        raise ValueError(
            f"probabilities must be a floating tensor of rows; got {probabilities.dtype}, "
            f"shape {tuple(probabilities.shape)}"
        )
    check_finite("probabilities", probabilities)
    if (probabilities < 0).any():
        index = tuple(int(i) for i in (probabilities < 0).nonzero()[0])
        raise ValueError(f"probabilities must be non-negative; got {probabilities[index].item()} at index {index}")
    totals = probabilities.sum(-1, keepdim=True)
    eps = torch.finfo(coarser(precision, probabilities.dtype)).eps
    slack = SUM_ULPS * eps * (probabilities > 0).sum(-1, keepdim=True).clamp_min(1).to(totals.dtype).sqrt()
    off = (totals - 1).abs() > slack
    if off.any():
        index = tuple(int(i) for i in off.nonzero()[0][:-1])
        raise ValueError(
            f"only rows off 1 by rounding can be renormalised (by {float(slack[index]):.1e} for "
            f"{coarser(precision, probabilities.dtype)}); the row at {index} sums to {totals[index].item()}"
        )
    return probabilities / totals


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
    num_states = as_int("num_states", num_states, minimum=1)
    num_actions = as_int("num_actions", num_actions, minimum=1)
    branch_factor = as_int("branch_factor", branch_factor, minimum=1)
    if num_states < branch_factor:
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


def _as_model_array(name: str, value: object, *, ndim: int) -> Tensor:
    """A floating numpy array or tensor of ``ndim`` dimensions, as a tensor (no copy for numpy)."""
    if isinstance(value, np.ndarray) and value.dtype.kind == "f":
        value = torch.from_numpy(np.ascontiguousarray(value))
    if not isinstance(value, Tensor) or not value.is_floating_point():
        kind = f"{type(value).__name__} of {value.dtype}" if hasattr(value, "dtype") else type(value).__name__
        raise ValueError(f"{name} must be a floating numpy array or tensor; got {kind}")
    return as_tensor(name, value, ndim=ndim)


def _in_dtype(name: str, value: Tensor, *, dtype: torch.dtype, device: torch.device | str | None) -> Tensor:
    """``value`` in ``dtype`` on ``device``; rows rounded to a coarser dtype are renormalised first."""
    if not dtype.is_floating_point:
        raise ValueError(f"dtype must be a floating dtype; got {dtype}")
    source = value.dtype
    value = value.to(dtype=dtype, device=device if device is not None else value.device)
    if torch.finfo(source).eps > torch.finfo(dtype).eps:
        try:
            value = renormalize_rows(value, precision=source)
        except ValueError as err:
            raise ValueError(f"{name}: {err}") from None
    return value


def _check_out(out: Tensor, x: Tensor, shape: tuple[int, ...], x_shape: int | tuple[int, int]) -> None:
    """An ``out=`` product is for the solvers' no-grad sweeps: one contiguous input, one contiguous output."""
    x_shape = (x_shape,) if isinstance(x_shape, int) else x_shape
    if (
        tuple(out.shape) != shape
        or tuple(x.shape) != x_shape
        or not out.is_contiguous()
        or not x.is_contiguous()
        or (torch.is_grad_enabled() and (x.requires_grad or out.requires_grad))
    ):
        raise ValueError(
            f"out= takes one contiguous input of shape {x_shape} and a contiguous output of shape {shape}, "
            f"without gradients; got {tuple(x.shape)} and {tuple(out.shape)}"
        )


def _check_indices(name: str, value: object, size: int) -> Tensor:
    """``value`` as an ``int64`` tensor of indices in ``[0, size)``."""
    indices = as_index_tensor(name, value)
    if indices.numel():
        low, high = int(indices.min()), int(indices.max())
        if low < 0 or high >= size:
            raise ValueError(f"{name} must lie in [0, {size}); got {low if low < 0 else high}")
    return indices


def _check_non_negative(name: str, probabilities: Tensor, last: str) -> None:
    """Raise naming the first negative entry of ``S x A x n`` probabilities (``last`` names ``n``)."""
    negative = probabilities < 0
    if negative.any():
        s, a, k = (int(i) for i in negative.nonzero()[0])
        raise ValueError(
            f"{name} must be non-negative; got {probabilities[s, a, k].item()} for (state {s}, action {a}, {last} {k})"
        )


def _check_rows_sum_to_one(probabilities: Tensor) -> None:
    """Raise naming the first ``(s, a)`` whose probabilities do not sum to 1 within rounding."""
    totals = probabilities.sum(-1)
    slack = sum_tolerance(probabilities.dtype, probabilities.shape[-1])
    off = (totals - 1).abs() > slack
    if off.any():
        s, a = (int(i) for i in off.nonzero()[0])
        total = totals[s, a].item()
        hint = ""
        if (
            abs(total - 1) <= sum_tolerance(torch.float32, probabilities.shape[-1])
            and probabilities.dtype != torch.float32
        ):
            hint = (
                "; rows rounded to float32 (a float32 matrix cast up) can be rescaled explicitly with "
                "renormalize_rows(probabilities) or TabularMDP.from_dense(..., renormalize=True)"
            )
        raise ValueError(
            f"probabilities must sum to 1 for each (state, action) (within {slack:.1e} for {probabilities.dtype}); "
            f"(state {s}, action {a}) sums to {total}{hint}"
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
