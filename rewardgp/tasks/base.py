"""What every episodic task gives a learner: rollouts in, outcome features out.

A contextual episodic task (Daniel et al. 2014, Sec. III) draws a context ``s``, lets the
upper-level policy choose movement-primitive parameters ``omega``, executes the movement and
reports its outcome features ``o``; a reward model (or a rater) turns outcomes into rewards.
The hidden true reward is there for programmed raters and for evaluation only.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor


@dataclass(frozen=True)
class Rollouts:
    """A batch of ``n`` executed rollouts.

    Attributes:
        contexts: ``n x c`` contexts ``s`` (for the via-point task: the via point).
        parameters: ``n x p`` movement-primitive parameters ``omega``.
        outcomes: ``n x d`` outcome features ``o``.
        paths: ``n x T x k`` what a plot or a render needs (joint angles for an arm), or ``None``.
    """

    contexts: Tensor
    parameters: Tensor
    outcomes: Tensor
    paths: Tensor | None = None

    def __post_init__(self) -> None:
        n = self.contexts.shape[0] if isinstance(self.contexts, Tensor) and self.contexts.dim() > 0 else None
        for name in ("contexts", "parameters", "outcomes"):
            value = getattr(self, name)
            if not isinstance(value, Tensor) or value.dim() != 2:
                shape = tuple(value.shape) if isinstance(value, Tensor) else type(value).__name__
                raise ValueError(f"Rollouts.{name} must be a 2-d tensor (n x ...); got {shape}")
            if value.shape[0] != n:
                raise ValueError(
                    f"Rollouts fields must share their first dimension; contexts has {n}, {name} has {value.shape[0]}"
                )
        if self.paths is not None:
            if not isinstance(self.paths, Tensor) or self.paths.dim() != 3:
                shape = tuple(self.paths.shape) if isinstance(self.paths, Tensor) else type(self.paths).__name__
                raise ValueError(f"Rollouts.paths must be an n x T x k tensor or None; got {shape}")
            if self.paths.shape[0] != n:
                raise ValueError(f"Rollouts.paths must have {n} rows like contexts; got {self.paths.shape[0]}")

    def __len__(self) -> int:
        return self.contexts.shape[0]

    def __getitem__(self, index: int | slice | Sequence[int] | Tensor) -> Rollouts:
        """The rollouts at ``index`` (an int keeps the batch dimension: a batch of one)."""
        if isinstance(index, bool):
            raise ValueError("a Rollouts index must be an int, a slice, indices or a boolean mask; got a bool")
        if isinstance(index, int):
            n = len(self)
            if not -n <= index < n:
                raise IndexError(f"rollout index {index} out of range for {n} rollouts")
            index = slice(index % n, index % n + 1)
        elif not isinstance(index, slice):
            index = torch.as_tensor(index, device=self.contexts.device)
            if index.dtype == torch.bool:
                if index.shape != (len(self),):
                    raise ValueError(f"a boolean mask must have shape ({len(self)},); got {tuple(index.shape)}")
            elif index.dtype not in (torch.int64, torch.int32, torch.int16, torch.int8, torch.uint8):
                raise ValueError(f"a Rollouts index must hold integers or booleans; got {index.dtype}")
            index = index.reshape(-1) if index.dtype != torch.bool else index
        return Rollouts(
            contexts=self.contexts[index],
            parameters=self.parameters[index],
            outcomes=self.outcomes[index],
            paths=None if self.paths is None else self.paths[index],
        )

    @staticmethod
    def cat(batches: Sequence[Rollouts]) -> Rollouts:
        """Concatenate batches in order; paths are kept when every batch has them, else an error."""
        batches = list(batches)
        if not batches:
            raise ValueError("Rollouts.cat needs at least one batch; got none")
        with_paths = [b.paths is not None for b in batches]
        if any(with_paths) and not all(with_paths):
            raise ValueError("Rollouts.cat: either every batch has paths or none has")
        return Rollouts(
            contexts=torch.cat([b.contexts for b in batches]),
            parameters=torch.cat([b.parameters for b in batches]),
            outcomes=torch.cat([b.outcomes for b in batches]),
            paths=torch.cat([b.paths for b in batches]) if all(with_paths) else None,
        )

    def state_dict(self) -> dict[str, Tensor | None]:
        """The four fields as plain tensors (for checkpoints, which hold tensors only)."""
        return {
            "contexts": self.contexts,
            "parameters": self.parameters,
            "outcomes": self.outcomes,
            "paths": self.paths,
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, Tensor | None]) -> Rollouts:
        """Rebuild what :meth:`state_dict` gave (the fields are checked as on construction)."""
        return cls(
            contexts=state["contexts"], parameters=state["parameters"], outcomes=state["outcomes"], paths=state["paths"]
        )

    def detach(self) -> Rollouts:
        """The same rollouts, cut from any autograd graph."""
        return Rollouts(
            contexts=self.contexts.detach(),
            parameters=self.parameters.detach(),
            outcomes=self.outcomes.detach(),
            paths=None if self.paths is None else self.paths.detach(),
        )


class EpisodicTask(ABC):
    """A contextual episodic task: contexts, movement-primitive parameters, outcome features.

    Attributes:
        context_dim: ``c``, the context's dimension.
        parameter_dim: ``p``, the number of movement-primitive parameters.
        outcome_dim: ``d``, the number of outcome features.
        outcome_names: ``d`` short names of the outcome features (for logs and plots).
    """

    context_dim: int
    parameter_dim: int
    outcome_dim: int

    @property
    def outcome_names(self) -> tuple[str, ...]:
        return tuple(f"o{i}" for i in range(self.outcome_dim))

    @abstractmethod
    def sample_contexts(self, n: int, *, generator: torch.Generator) -> Tensor:
        """Draw ``n`` contexts, ``n x c``."""

    @abstractmethod
    def context_features(self, contexts: Tensor) -> Tensor:
        """``n x k`` features ``phi(s)`` of ``n x c`` contexts, a constant feature first."""

    @abstractmethod
    def initial_policy(self) -> tuple[Tensor, Tensor]:
        """``(W0, Sigma0)``: ``p x k`` mean weights and ``p x p`` covariance of the initial
        upper-level policy ``N(W0 phi(s), Sigma0)``."""

    @abstractmethod
    def execute(self, contexts: Tensor, parameters: Tensor) -> Rollouts:
        """Execute ``n x p`` parameters in ``n x c`` contexts (deterministic, batched,
        differentiable in ``parameters``)."""

    @abstractmethod
    def true_reward(self, rollouts: Rollouts) -> Tensor:
        """``n`` hidden true rewards, higher is better; never shown to the learner."""

    @abstractmethod
    def plot(self, rollouts: Rollouts, *, ax: Any = None) -> Any:
        """A matplotlib ``Figure`` of the rollouts (drawn into ``ax`` when given)."""

    @property
    def raw_outcome_names(self) -> tuple[str, ...]:
        """The ``k`` channel names of :meth:`raw_outcomes` (a task with raw outcomes defines them)."""
        raise NotImplementedError(f"{type(self).__name__} reports no raw outcomes")

    def raw_outcomes(self, rollouts: Rollouts, *, samples: int = 33) -> Tensor:
        """The rollouts as a raw recording, ``n x L x k``: ``L = samples`` samples evenly spaced
        over the movement's time (linear resampling, :func:`rewardgp.tasks.raw.resample`) of
        ``k`` channels (:attr:`raw_outcome_names`), computed from ``rollouts.paths``.

        Optional: a task that has them documents its channels;
        :class:`~rewardgp.tasks.raw.RawOutcomes` makes them a task's outcomes.
        """
        raise NotImplementedError(f"{type(self).__name__} reports no raw outcomes")
