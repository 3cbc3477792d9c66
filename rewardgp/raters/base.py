"""What every rater does: one rating per rollout (Daniel et al. 2014, Table I, "query the expert").

A rater may also compare two rollouts (:meth:`Rater.compare`); one that does not (the base
implementation refuses) is still a rater, and a learner asks it ratings only
(:func:`rewardgp.raters.asker.can_compare`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod

from torch import Tensor

from rewardgp.tasks.base import Rollouts


class Rater(ABC):
    """Rates executed rollouts: a programmed expert, a person at a terminal or in a browser."""

    @abstractmethod
    def rate(self, rollouts: Rollouts) -> Tensor:
        """``n`` ratings of ``n`` rollouts, higher is better; ``nan`` means "skipped"."""

    def compare(self, first: Rollouts, second: Rollouts) -> Tensor:
        """``n`` answers to "which of ``first[i]`` and ``second[i]`` is better?".

        Each is :data:`~rewardgp.raters.feedback.FIRST_BETTER` (1),
        :data:`~rewardgp.raters.feedback.SECOND_BETTER` (-1),
        :data:`~rewardgp.raters.feedback.ABOUT_EQUAL` (0) or ``nan`` (skipped).

        Args:
            first: ``n`` rollouts (shown first, on the left).
            second: ``n`` rollouts (shown second, on the right).

        Returns:
            ``n`` answer codes.

        Raises:
            NotImplementedError: Here: a rater compares only if its class overrides this.
        """
        raise NotImplementedError(
            f"{type(self).__name__} does not compare rollouts (it only rates them): ask it ratings "
            "(feedback=ratings), or implement compare(first, second) -> n codes 1 / -1 / 0 (nan = skipped)"
        )
