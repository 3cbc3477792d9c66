"""What every rater does: one rating per rollout (Daniel et al. 2014, Table I, "query the expert")."""

from __future__ import annotations

from abc import ABC, abstractmethod

from torch import Tensor

from rewardgp.tasks.base import Rollouts


class Rater(ABC):
    """Rates executed rollouts: a programmed expert, a person at a terminal or in a browser."""

    @abstractmethod
    def rate(self, rollouts: Rollouts) -> Tensor:
        """``n`` ratings of ``n`` rollouts, higher is better; ``nan`` means "skipped"."""
