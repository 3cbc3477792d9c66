"""Raters: the programmed noisy expert, a terminal rater and a web rater; the asker; the rating store and its import/export.

- :mod:`~rewardgp.raters.feedback`: :class:`Query` (a question about one rollout, or two to compare),
  :class:`Rating` and :class:`Comparison` (the answers), the answer codes of a comparison.
- :mod:`~rewardgp.raters.store`: records every rollout, question and answer (SQLite);
  :mod:`~rewardgp.raters.store_comparisons` its comparisons, :mod:`~rewardgp.raters.schema` its
  tables, row checksums and migrations.
- :mod:`~rewardgp.raters.asker`: puts the learner's questions to a rater through the store.
- :mod:`~rewardgp.raters.exchange`: exports a store's ratings and comparisons to CSV or JSON lines and imports them.
"""

from rewardgp.raters.feedback import ABOUT_EQUAL, FIRST_BETTER, SECOND_BETTER, Comparison, Query, Rating

__all__ = ["ABOUT_EQUAL", "FIRST_BETTER", "SECOND_BETTER", "Comparison", "Query", "Rating"]
