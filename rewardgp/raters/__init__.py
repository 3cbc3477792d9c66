"""Raters: the programmed noisy expert, a terminal rater and a web rater; the asker; the rating store and its import/export.

- :mod:`~rewardgp.raters.feedback`: :class:`Query` (a question about one rollout) and :class:`Rating` (its answer).
- :mod:`~rewardgp.raters.store`: records every rollout, question and answer (SQLite).
- :mod:`~rewardgp.raters.asker`: puts the learner's questions to a rater through the store.
- :mod:`~rewardgp.raters.exchange`: exports a store's ratings to CSV or JSON lines and imports them.
"""

from rewardgp.raters.feedback import Query, Rating

__all__ = ["Query", "Rating"]
