"""The asker: puts the learner's questions to a rater through the rating store.

The store records; the asker asks (Daniel et al. 2014, Table I, "query the expert"): ratings
of single rollouts (:func:`ask_ratings`) or comparisons of two (:func:`ask_comparisons`). Every
answer is committed to the :class:`~rewardgp.raters.store.RatingStore` before the learner
sees it, and a question the store has answered before (a resumed run re-executing its
interrupted iteration) is answered from the store instead of being asked again.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import TypeVar

import torch
from torch import Tensor

from rewardgp.raters.base import Rater
from rewardgp.raters.feedback import Comparison, Query, Rating
from rewardgp.raters.human import HumanRater
from rewardgp.raters.store import RatingStore, StoreMismatchError
from rewardgp.tasks.base import Rollouts

_Answer = TypeVar("_Answer", Rating, Comparison)


def can_compare(rater: object) -> bool:
    """Whether ``rater`` answers comparisons as well as ratings.

    A :class:`~rewardgp.raters.base.Rater` does when its class overrides
    :meth:`~rewardgp.raters.base.Rater.compare` (a
    :class:`~rewardgp.raters.human.HumanRater` when it overrides
    :meth:`~rewardgp.raters.human.HumanRater.ask_comparison`); any other object when it has
    a ``compare`` method (duck typing, as :func:`ask_ratings` takes any ``rate``).
    """
    if isinstance(rater, HumanRater):
        return type(rater).ask_comparison is not HumanRater.ask_comparison
    if isinstance(rater, Rater):
        return type(rater).compare is not Rater.compare
    return callable(getattr(rater, "compare", None))


def rater_name(rater: object) -> str:
    """The name a rater's answers are recorded under: its ``name`` or its class name."""
    return str(getattr(rater, "name", type(rater).__name__))


def ask(
    store: RatingStore,
    rater: Rater,
    rollouts: Rollouts,
    *,
    rollout_ids: Tensor | Sequence[int],
    iteration: int,
    kind: str,
    acquisition_value: float = math.nan,
    ratio: float = math.nan,
) -> Tensor:
    """The values of :func:`ask_ratings`: ``n`` ratings as committed (float64, ``nan`` = skipped)."""
    ratings = ask_ratings(
        store,
        rater,
        rollouts,
        rollout_ids=rollout_ids,
        iteration=iteration,
        kind=kind,
        acquisition_value=acquisition_value,
        ratio=ratio,
    )
    return torch.tensor([r.value for r in ratings], dtype=torch.float64)


def ask_ratings(
    store: RatingStore,
    rater: Rater,
    rollouts: Rollouts,
    *,
    rollout_ids: Tensor | Sequence[int],
    iteration: int,
    kind: str,
    acquisition_value: float = math.nan,
    ratio: float = math.nan,
) -> list[Rating]:
    """Ask ``rater`` about ``rollouts`` through the store; every answer is committed first.

    Questions answered before (a resumed run re-executing its interrupted iteration) are
    answered from the store and not asked again; a programmed rater's state is then set to
    what it was after that answer. A :class:`~rewardgp.raters.human.HumanRater` is asked
    one question at a time, each committed before the next (it may commit its answer
    itself, as the web rater does before it tells the page "saved"); any other rater
    rates the open ones in one batch, committed in one transaction with its state.

    Args:
        store: The run's store, where each question is put and each answer committed.
        rater: ``rate(rollouts) -> n ratings`` (``nan`` = skipped), or a ``HumanRater``.
        rollouts: ``n`` rollouts (already recorded with
            :meth:`~rewardgp.raters.store.RatingStore.record_rollouts`).
        rollout_ids: Their ``n`` ids.
        iteration: The learner's iteration.
        kind: ``"initial"``, ``"query"`` or ``"all"``.
        acquisition_value: u(o+) of a nominated query (one rollout), else ``nan``.
        ratio: sigma(o+)/sigma_n of a nominated query, else ``nan``.

    Returns:
        The ``n`` answers as committed (``value`` ``nan`` = skipped), read back from the store.
    """
    ids = [int(i) for i in torch.as_tensor(rollout_ids).reshape(-1).tolist()]
    if len(ids) != len(rollouts):
        raise ValueError(f"rollout_ids must have length {len(rollouts)} like rollouts; got {len(ids)}")

    def put(j: int) -> Query:
        return store.open_query(
            ids[j], iteration=iteration, kind=kind, acquisition_value=acquisition_value, ratio=ratio
        )

    if isinstance(rater, HumanRater):
        scale = [rater.scale.low, rater.scale.high]
        known = store.get_meta("scale")
        if known is None:
            store.set_meta("scale", scale)
        elif known != scale:
            raise StoreMismatchError(
                f"{store.path} holds ratings on the scale {known[0]:g} .. {known[1]:g}; "
                f"the rater asks on {scale[0]:g} .. {scale[1]:g}"
            )
    return _ask_batch(
        store,
        rater,
        len(ids),
        put=put,
        ask_person=lambda j, shown: rater.ask(rollouts[j], shown, store=store),
        answer_batch=lambda todo: rater.rate(rollouts[todo]),
        commit=store.answer_many,
        read=store.rating,
        counted=("ratings", "rollouts"),
    )


def ask_comparisons(
    store: RatingStore,
    rater: Rater,
    first: Rollouts,
    second: Rollouts,
    *,
    first_ids: Tensor | Sequence[int],
    second_ids: Tensor | Sequence[int],
    iteration: int,
    kind: str,
    acquisition_value: float = math.nan,
    ratio: float = math.nan,
) -> list[Comparison]:
    """Ask ``rater`` which of ``first[i]`` and ``second[i]`` is better, through the store; every answer committed first.

    The comparisons' :func:`ask_ratings`: a pair asked before in this iteration (a resumed
    run re-executing its interrupted iteration) is answered from the store and not asked
    again, and a programmed rater's state is then set to what it was after that answer; an
    open one is asked again. A :class:`~rewardgp.raters.human.HumanRater` is asked one pair
    at a time (:meth:`~rewardgp.raters.human.HumanRater.ask_comparison`), each answer
    committed before the next; any other rater answers the open pairs in one batch
    (``rater.compare(first, second)``), committed in one transaction with its state.

    Args:
        store: The run's store.
        rater: A rater that compares (:func:`can_compare`).
        first: ``n`` rollouts, shown first (left); recorded in the store.
        second: ``n`` rollouts, shown second (right); recorded in the store.
        first_ids: Their ``n`` ids.
        second_ids: Their ``n`` ids; ``second_ids[i] != first_ids[i]``, and no pair twice.
        iteration: The learner's iteration.
        kind: ``"initial"``, ``"query"`` or ``"all"``.
        acquisition_value: The acquisition value of a nominated pair, else ``nan``.
        ratio: The lambda rule's ratio for a nominated pair, else ``nan``.

    Returns:
        The ``n`` answers as committed (``answer`` 1, -1, 0, or ``nan`` = skipped), read back from the store.

    Raises:
        ValueError: If the ids do not match the rollouts, a pair repeats a rollout or is given
            twice, or the rater does not compare (before anything is asked).
    """
    a = [int(i) for i in torch.as_tensor(first_ids).reshape(-1).tolist()]
    b = [int(i) for i in torch.as_tensor(second_ids).reshape(-1).tolist()]
    for name, ids, batch in (("first_ids", a, first), ("second_ids", b, second)):
        if len(ids) != len(batch):
            raise ValueError(f"{name} must have length {len(batch)} like its rollouts; got {len(ids)}")
    if len(a) != len(b):
        raise ValueError(f"first and second must have the same length; got {len(a)} and {len(b)}")
    pairs = list(zip(a, b, strict=True))
    for j, (x, y) in enumerate(pairs):
        if x == y:
            raise ValueError(f"pair {j} compares rollout {x} with itself")
    if len(set(pairs)) != len(pairs):
        raise ValueError("a pair is given twice; each pair is asked once per iteration")
    if not can_compare(rater):
        raise ValueError(
            f"{rater_name(rater)} does not compare rollouts (it has no compare method of its own): "
            "ask it ratings instead"
        )

    def put(j: int) -> Query:
        return store.open_comparison(
            *pairs[j], iteration=iteration, kind=kind, acquisition_value=acquisition_value, ratio=ratio
        )

    return _ask_batch(
        store,
        rater,
        len(pairs),
        put=put,
        ask_person=lambda j, shown: rater.ask_comparison(first[j], second[j], shown, store=store),
        answer_batch=lambda todo: rater.compare(first[todo], second[todo]),
        commit=store.answer_comparisons,
        read=store.comparison,
        counted=("answers", "pairs"),
    )


def _ask_batch(
    store: RatingStore,
    rater: object,
    n: int,
    *,
    put: Callable[[int], Query],
    ask_person: Callable[[int, Query], float],
    answer_batch: Callable[[list[int]], Tensor],
    commit: Callable[..., object],
    read: Callable[[int], _Answer | None],
    counted: tuple[str, str],
) -> list[_Answer]:
    """The asking that ratings and comparisons share: question ``j`` of ``n`` is put to the store by
    ``put(j)`` (the one asked before, if any); a :class:`~rewardgp.raters.human.HumanRater` is asked
    the open ones one at a time (``ask_person(j, shown question)``), each committed before the next
    unless it committed it itself; any other rater answers the open ones in one batch
    (``answer_batch(indices)``), committed in one transaction with its state. With none open (all
    answered before) the rater's state is set to what it was after the last. ``commit`` is the store's
    ``answer_many`` or ``answer_comparisons``, ``read`` its ``rating`` or ``comparison``; ``counted``
    names the answers and the items for the error of a batch of the wrong length."""
    name = rater_name(rater)
    if isinstance(rater, HumanRater):
        questions = []
        for j in range(n):  # a question is put (opened) only when it is shown
            q = put(j)
            questions.append(q)
            if q.status != "open":
                continue
            expected, at_most = store.expected_queries()
            shown = dataclasses.replace(q, expected=expected, at_most=at_most)
            value = ask_person(j, shown)
            if store.query(q.query_id).status == "open":
                commit([(q.query_id, value)], rater=name)
    else:
        questions = [put(j) for j in range(n)]
        todo = [j for j, q in enumerate(questions) if q.status == "open"]
        if todo:
            values = torch.as_tensor(answer_batch(todo)).reshape(-1)
            if values.shape[0] != len(todo):
                answers, items = counted
                raise ValueError(f"the rater returned {values.shape[0]} {answers} for {len(todo)} {items}")
            state = rater.state_dict() if hasattr(rater, "state_dict") else None
            commit(
                [(questions[j].query_id, float(values[k])) for k, j in enumerate(todo)],
                rater=name,
                rater_state=state,
            )
        elif questions:  # all answered before: the rater goes on from its state after them
            state = store.rater_state(questions[-1].query_id)
            if state is not None and hasattr(rater, "load_state_dict"):
                rater.load_state_dict(state)
    return [read(q.query_id) for q in questions]
