"""The comparisons of a rating store: questions about two rollouts and their answers.

:class:`~rewardgp.raters.store.RatingStore` keeps them with the guarantees of its ratings
(:mod:`rewardgp.raters.store`): each answer is one transaction, durable when the call
returns; each row carries its checksum; a resumed run that asks a pair again in the same
iteration gets the question asked before. A comparison question is a row of ``queries`` with
``second_rollout_id`` set (one sequence of question ids for both kinds), its answer a row of
``comparisons`` (:mod:`rewardgp.raters.schema`).
"""

from __future__ import annotations

import json
import math
import sqlite3
import time
from collections.abc import Sequence
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from rewardgp.raters.feedback import KINDS, Comparison, Query, comparison_code
from rewardgp.raters.schema import insert, nan_to_none, none_to_nan
from rewardgp.raters.store_errors import StoreMismatchError


class ComparisonTable:
    """The comparison half of :class:`~rewardgp.raters.store.RatingStore` (a base class of it).

    It uses the store's connection through the methods declared here, which the store
    implements.
    """

    path: Path

    def _transaction(self) -> AbstractContextManager[sqlite3.Connection]:
        raise NotImplementedError

    def _read(self, sql: str, args: Sequence[Any] = ()) -> list[sqlite3.Row]:
        raise NotImplementedError

    def _update(self, c: sqlite3.Connection, table: str, key: Any, changes: dict[str, Any]) -> None:
        raise NotImplementedError

    def _query_from_row(self, row: sqlite3.Row) -> Query:
        raise NotImplementedError

    def _commit_answers(
        self, checked: Sequence[tuple[int, float]], *, comparison: bool, rater: str, rater_state: Any
    ) -> None:
        raise NotImplementedError

    def open_comparison(
        self,
        first_id: int,
        second_id: int,
        *,
        iteration: int,
        kind: str,
        acquisition_value: float = math.nan,
        ratio: float = math.nan,
    ) -> Query:
        """The question "which of ``first_id`` and ``second_id`` is better?" of this iteration: opened now,
        or the one asked before (a resumed run).

        A pair is asked at most once per iteration, in its order (``(a, b)`` and ``(b, a)``
        are two questions: they are shown differently).

        Raises:
            ValueError: If ``kind`` is unknown or the two ids are the same.
            StoreMismatchError: If a rollout is unknown to the store, or the pair was asked
                about in this iteration for another reason.
        """
        first_id, second_id, iteration = int(first_id), int(second_id), int(iteration)
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}; got {kind!r}")
        if first_id == second_id:
            raise ValueError(f"a comparison needs two different rollouts; got {first_id} twice")
        find = "SELECT * FROM queries WHERE iteration = ? AND rollout_id = ? AND second_rollout_id = ?"
        with self._transaction() as c:
            for rid in (first_id, second_id):
                if c.execute("SELECT 1 FROM rollouts WHERE rollout_id = ?", (rid,)).fetchone() is None:
                    raise StoreMismatchError(f"rollout {rid} was never recorded in {self.path}; record it first")
            row = c.execute(find, (iteration, first_id, second_id)).fetchone()
            if row is None:
                question = {
                    "rollout_id": first_id,
                    "second_rollout_id": second_id,
                    "iteration": iteration,
                    "kind": kind,
                    "acquisition_value": nan_to_none(acquisition_value),
                    "ratio": nan_to_none(ratio),
                    "asked": time.time(),
                    "status": "open",
                }
                insert(c, "queries", question)
                row = c.execute(find, (iteration, first_id, second_id)).fetchone()
            elif row["kind"] != kind:
                raise StoreMismatchError(
                    f"rollouts {first_id} and {second_id} were compared in iteration {iteration} ({row['kind']!r}); "
                    f"the run now asks ({kind!r}): the run diverged from its store"
                )
        return self._query_from_row(row)

    def answer_comparison(self, query_id: int, answer: float, *, rater: str, rater_state: Any = None) -> Comparison:
        """Commit the answer to an open comparison question; durable on return.

        Args:
            query_id: The question.
            answer: :data:`~rewardgp.raters.feedback.FIRST_BETTER` (1),
                :data:`~rewardgp.raters.feedback.SECOND_BETTER` (-1),
                :data:`~rewardgp.raters.feedback.ABOUT_EQUAL` (0), or ``nan`` (skipped).
            rater: Who answered.
            rater_state: The rater's ``state_dict()`` after the answer, or ``None``.

        Raises:
            QueryClosedError: If the question is unknown, already answered or skipped.
            ValueError: If ``answer`` is not one of the codes, or the question asks for a rating;
                nothing is changed.
        """
        return self.answer_comparisons([(query_id, answer)], rater=rater, rater_state=rater_state)[0]

    def answer_comparisons(
        self, answers: Sequence[tuple[int, float]], *, rater: str, rater_state: Any = None
    ) -> list[Comparison]:
        """Commit several comparison answers in one transaction (all or none); see :meth:`answer_comparison`."""
        checked = [(int(query_id), comparison_code(value, query_id=query_id)) for query_id, value in answers]
        self._commit_answers(checked, comparison=True, rater=rater, rater_state=rater_state)
        return [self.comparison(q) for q, _ in checked]

    _COMPARISON_SQL = (
        "SELECT c.query_id, c.first_id, c.second_id, q.iteration, q.kind, c.answer, c.rater, c.time,"
        " a.outcome, b.outcome, q.acquisition_value, q.ratio"
        " FROM comparisons c JOIN queries q ON q.query_id = c.query_id"
        " JOIN rollouts a ON a.rollout_id = c.first_id JOIN rollouts b ON b.rollout_id = c.second_id"
    )

    @staticmethod
    def _comparison_from_row(row: sqlite3.Row) -> Comparison:
        return Comparison(
            query_id=row[0],
            first_id=row[1],
            second_id=row[2],
            iteration=row[3],
            kind=row[4],
            answer=none_to_nan(row[5]),
            rater=row[6],
            time=row[7],
            first_outcome=tuple(json.loads(row[8])),
            second_outcome=tuple(json.loads(row[9])),
            acquisition_value=none_to_nan(row[10]),
            ratio=none_to_nan(row[11]),
        )

    def comparison(self, query_id: int) -> Comparison | None:
        """The answer to comparison question ``query_id``, or ``None`` while it is open (or unknown)."""
        rows = self._read(self._COMPARISON_SQL + " WHERE c.query_id = ?", (int(query_id),))
        return self._comparison_from_row(rows[0]) if rows else None

    def comparisons(self) -> list[Comparison]:
        """Every answer to a comparison question, in the order answered (skipped ones with ``nan``)."""
        return [self._comparison_from_row(r) for r in self._read(self._COMPARISON_SQL + " ORDER BY c.comparison_id")]

    def comparison_data(self) -> tuple[Tensor, Tensor, Tensor]:
        """``(first outcomes m x d, second outcomes m x d, answers m)``, float64, of every answered
        (not skipped) comparison, in the order answered; answers are the codes 1, -1, 0."""
        answered = [c for c in self.comparisons() if not c.skipped]
        if not answered:
            empty = torch.empty(0, 0, dtype=torch.float64)
            return empty, empty.clone(), torch.empty(0, dtype=torch.float64)
        return (
            torch.tensor([c.first_outcome for c in answered], dtype=torch.float64),
            torch.tensor([c.second_outcome for c in answered], dtype=torch.float64),
            torch.tensor([c.answer for c in answered], dtype=torch.float64),
        )

    def _record_comparison(self, c: sqlite3.Connection, r: Comparison, origin: str, dimension: int) -> int:
        """Record one comparison of :meth:`record_answers` in its transaction; 1 if it was new, else 0."""
        for name, rid, outcome in (
            ("first_outcome", r.first_id, r.first_outcome),
            ("second_outcome", r.second_id, r.second_outcome),
        ):
            if len(outcome) != dimension:
                raise ValueError(
                    f"{origin}, field {name!r}: {len(outcome)} features, but the outcomes in {self.path} "
                    f"have {dimension}; nothing was changed"
                )
            old = c.execute("SELECT outcome FROM rollouts WHERE rollout_id = ?", (rid,)).fetchone()
            if old is None:
                row = {"rollout_id": rid, "iteration": r.iteration, "outcome": json.dumps(list(outcome))}
                insert(c, "rollouts", row)
            elif tuple(json.loads(old[0])) != tuple(float(v) for v in outcome):
                raise ValueError(
                    f"{origin}, field {name!r}: rollout {rid} has another outcome in the store "
                    f"{self.path}; nothing was changed"
                )
        q = c.execute(
            "SELECT q.query_id, q.status, c.answer FROM queries q LEFT JOIN comparisons c"
            " ON c.query_id = q.query_id WHERE q.iteration = ? AND q.rollout_id = ? AND q.second_rollout_id = ?",
            (r.iteration, r.first_id, r.second_id),
        ).fetchone()
        if q is not None:
            same = q["status"] != "open" and ((q["answer"] is None and r.skipped) or q["answer"] == r.answer)
            if not same:
                stored = "open" if q["status"] == "open" else none_to_nan(q["answer"])
                raise ValueError(
                    f"{origin}, field 'answer': rollouts {r.first_id} and {r.second_id} (iteration "
                    f"{r.iteration}) are compared {r.answer} here but {stored} in the store {self.path}; "
                    "nothing was changed"
                )
            return 0
        question = {
            "rollout_id": r.first_id,
            "second_rollout_id": r.second_id,
            "iteration": r.iteration,
            "kind": r.kind,
            "acquisition_value": nan_to_none(r.acquisition_value),
            "ratio": nan_to_none(r.ratio),
            "asked": r.time,
            "status": "skipped" if r.skipped else "answered",
        }
        query_id = insert(c, "queries", question)
        answer = {
            "query_id": query_id,
            "first_id": r.first_id,
            "second_id": r.second_id,
            "answer": r.answer,
            "rater": r.rater,
            "time": r.time,
        }
        insert(c, "comparisons", answer)
        return 1

    def verify_comparisons(self, comparisons: Sequence[Comparison], *, iteration: int) -> None:
        """Check a checkpoint's comparisons against the store before a run resumes from it.

        The comparisons' :meth:`~rewardgp.raters.store.RatingStore.verify_library`: each one
        the checkpoint holds must be in the store (same iteration, pair and answer), and every
        comparison the store answered before ``iteration`` must be in the checkpoint.

        Args:
            comparisons: The learner's comparisons (from its checkpoint).
            iteration: The iteration the run resumes at (re-executed: its answers are replayed).

        Raises:
            StoreMismatchError: If they disagree (the store belongs to another run, or was
                replaced or truncated).
        """

        def key(c: Comparison) -> tuple[int, int, int]:
            return c.iteration, c.first_id, c.second_id

        stored = {key(c): c for c in self.comparisons()}
        held = set()
        for c in comparisons:
            hit = stored.get(key(c))
            same = hit is not None and (hit.answer == c.answer or (hit.skipped and c.skipped))
            if not same:
                got = "nothing" if hit is None else f"{hit.answer}"
                raise StoreMismatchError(
                    f"the checkpoint compares rollouts {c.first_id} and {c.second_id} (iteration {c.iteration}) "
                    f"{c.answer}, the store {self.path} has {got}: the store does not belong to this checkpoint"
                )
            held.add(key(c))
        for k, c in stored.items():
            if c.iteration < iteration and k not in held:
                raise StoreMismatchError(
                    f"the store {self.path} holds a comparison of rollouts {c.first_id} and {c.second_id} "
                    f"(iteration {c.iteration}) that the checkpoint lacks: the checkpoint does not belong to this store"
                )
