"""The library of observed outcomes (Daniel et al. 2014, Table I).

Every rollout the robot executes adds its outcome features here, with its rollout id and
the iteration it came from. A rating, once given, is kept and never replaced.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

from rewardgp._checks import as_tensor, check_finite, check_nonempty


class OutcomeLibrary:
    """All outcomes observed so far, ``N x d``, each with rollout id, iteration and rating."""

    def __init__(self, dim: int, *, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None):
        """An empty library.

        Args:
            dim: The outcome dimension ``d``.
            dtype: The dtype outcomes and ratings are stored in (float64 by default).
            device: Where they live (CPU by default).
        """
        if dim < 1:
            raise ValueError(f"dim must be >= 1; got {dim}")
        self.dim = dim
        self.dtype = dtype
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self._outcomes = torch.empty(0, dim, dtype=dtype, device=self.device)
        self._ratings = torch.empty(0, dtype=dtype, device=self.device)
        self._rollout_ids = torch.empty(0, dtype=torch.long, device=self.device)
        self._iterations = torch.empty(0, dtype=torch.long, device=self.device)

    def __len__(self) -> int:
        return self._outcomes.shape[0]

    @property
    def outcomes(self) -> Tensor:
        """``N x d`` outcome features."""
        return self._outcomes

    @property
    def ratings(self) -> Tensor:
        """``N`` ratings, ``nan`` where not yet rated."""
        return self._ratings

    @property
    def rollout_ids(self) -> Tensor:
        """``N`` rollout ids (long)."""
        return self._rollout_ids

    @property
    def iterations(self) -> Tensor:
        """``N`` iteration at which each outcome was observed (long)."""
        return self._iterations

    @property
    def rated(self) -> Tensor:
        """``N`` boolean mask of the rated outcomes."""
        return ~torch.isnan(self._ratings)

    @property
    def num_rated(self) -> int:
        """How many outcomes carry a rating."""
        return int(self.rated.sum())

    def rated_data(self) -> tuple[Tensor, Tensor]:
        """``(outcomes, ratings)`` of the rated entries, ``n x d`` and ``n``."""
        mask = self.rated
        return self._outcomes[mask], self._ratings[mask]

    def add(self, outcomes: Tensor, *, iteration: int, rollout_ids: Tensor | None = None) -> Tensor:
        """Append ``m x d`` outcomes observed at ``iteration``; returns their ``m`` indices.

        Args:
            outcomes: ``m x d`` outcome features, finite.
            iteration: The iteration the rollouts belong to (``>= 0``).
            rollout_ids: ``m`` ids; by default consecutive after the last one.
        """
        outcomes = as_tensor("outcomes", outcomes, ndim=2)
        if outcomes.shape[1] != self.dim:
            raise ValueError(
                f"outcomes must have {self.dim} columns (the library's dimension); got shape {tuple(outcomes.shape)}"
            )
        if outcomes.dtype != self.dtype or outcomes.device != self.device:
            raise ValueError(
                f"outcomes must have dtype {self.dtype} on {self.device} like the library; "
                f"got {outcomes.dtype} on {outcomes.device}"
            )
        check_nonempty("outcomes", outcomes)
        check_finite("outcomes", outcomes)
        if iteration < 0:
            raise ValueError(f"iteration must be >= 0; got {iteration}")
        m = outcomes.shape[0]
        if rollout_ids is None:
            start = int(self._rollout_ids.max()) + 1 if len(self) else 0
            rollout_ids = torch.arange(start, start + m, device=self.device)
        else:
            rollout_ids = as_tensor("rollout_ids", rollout_ids, ndim=1).to(self.device)
            if rollout_ids.shape[0] != m:
                raise ValueError(f"rollout_ids must have length {m} like outcomes; got {rollout_ids.shape[0]}")
            rollout_ids = rollout_ids.long()
            if torch.isin(rollout_ids, self._rollout_ids).any() or rollout_ids.unique().numel() != m:
                raise ValueError("rollout_ids must be new and distinct; some are already in the library")
        start_index = len(self)
        self._outcomes = torch.cat([self._outcomes, outcomes])
        self._ratings = torch.cat([self._ratings, torch.full((m,), math.nan, dtype=self.dtype, device=self.device)])
        self._rollout_ids = torch.cat([self._rollout_ids, rollout_ids])
        self._iterations = torch.cat(
            [self._iterations, torch.full((m,), iteration, dtype=torch.long, device=self.device)]
        )
        return torch.arange(start_index, start_index + m, device=self.device)

    def rate(self, index: int, rating: float) -> None:
        """Record the rating of entry ``index``; an entry is rated once and never changed."""
        index = int(index)
        if not 0 <= index < len(self):
            raise ValueError(f"index must be in [0, {len(self)}); got {index}")
        if not math.isfinite(float(rating)):
            raise ValueError(f"rating must be finite; got {rating} for index {index}")
        if not math.isnan(float(self._ratings[index])):
            raise ValueError(
                f"outcome {index} (rollout {int(self._rollout_ids[index])}) is already rated "
                f"({float(self._ratings[index])}); a rating is never replaced"
            )
        self._ratings[index] = float(rating)

    def index_of(self, rollout_id: int) -> int:
        """The library index of a rollout id."""
        hits = (self._rollout_ids == int(rollout_id)).nonzero()
        if hits.numel() == 0:
            raise ValueError(f"rollout_id {rollout_id} is not in the library")
        return int(hits[0, 0])

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to rebuild the library (for checkpoints)."""
        return {
            "dim": self.dim,
            "outcomes": self._outcomes.clone(),
            "ratings": self._ratings.clone(),
            "rollout_ids": self._rollout_ids.clone(),
            "iterations": self._iterations.clone(),
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, Any], *, device: torch.device | str | None = None) -> OutcomeLibrary:
        """Rebuild a library saved by :meth:`state_dict`."""
        outcomes = state["outcomes"]
        library = cls(state["dim"], dtype=outcomes.dtype, device=device if device is not None else outcomes.device)
        library._outcomes = outcomes.to(library.device).clone()
        library._ratings = state["ratings"].to(library.device).clone()
        library._rollout_ids = state["rollout_ids"].to(library.device).clone()
        library._iterations = state["iterations"].to(library.device).clone()
        return library
