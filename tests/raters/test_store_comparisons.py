"""Comparisons in the rating store: committed before use, replayed on resume, checksummed, exported and
imported; and stores written before comparisons (the schema-2 fixture) open, migrate and keep every rating."""

import math
import shutil
import sqlite3
from pathlib import Path

import pytest
import torch

from rewardgp.raters.asker import ask_comparisons, ask_ratings
from rewardgp.raters.base import Rater
from rewardgp.raters.exchange import export_ratings, import_ratings, read_answers, read_comparisons, read_ratings
from rewardgp.raters.feedback import Comparison
from rewardgp.raters.human import HumanRater
from rewardgp.raters.schema import SCHEMA_VERSION
from rewardgp.raters.store import QueryClosedError, RatingStore, StoreCorruptError, StoreMismatchError
from rewardgp.tasks.base import Rollouts

DATA = Path(__file__).parent / "data"


def rollouts(n=4, *, seed=0):
    """The rollouts of ``test_store.rollouts`` (and of the schema-2 fixture for ``n=4, seed=0``)."""
    g = torch.Generator().manual_seed(seed)
    return Rollouts(
        contexts=torch.rand(n, 2, generator=g, dtype=torch.float64),
        parameters=torch.randn(n, 3, generator=g, dtype=torch.float64),
        outcomes=torch.randn(n, 3, generator=g, dtype=torch.float64) / 3,
        paths=torch.randn(n, 7, 5, generator=g, dtype=torch.float64),
    )


class Comparer(Rater):
    """Prefers the larger first outcome feature, with a counter as its state; counts its calls."""

    def __init__(self):
        self.answered = 0
        self.calls = 0

    def rate(self, rollouts):
        return rollouts.outcomes[:, 0]

    def compare(self, first, second):
        self.calls += 1
        self.answered += len(first)
        return torch.sign(first.outcomes[:, 0] - second.outcomes[:, 0])

    def state_dict(self):
        return {"answered": self.answered}

    def load_state_dict(self, state):
        self.answered = state["answered"]


class Refuses(Rater):
    def rate(self, rollouts):
        raise AssertionError("asked to rate")

    def compare(self, first, second):
        raise AssertionError("asked again: the store should have answered")


@pytest.fixture
def store(tmp_path):
    with RatingStore(tmp_path / "ratings.sqlite") as s:
        s.record_rollouts(rollouts(), rollout_ids=[0, 1, 2, 3], iteration=0)
        yield s


def ask(store, rater, pairs, *, iteration=0, batch=None):
    batch = rollouts() if batch is None else batch
    a, b = [p[0] for p in pairs], [p[1] for p in pairs]
    return ask_comparisons(
        store, rater, batch[a], batch[b], first_ids=a, second_ids=b, iteration=iteration, kind="query"
    )


def test_answers_are_committed_and_a_resumed_run_gets_them_from_the_store(store, tmp_path):
    rater = Comparer()
    out = ask(store, rater, [(0, 1), (2, 3), (3, 0)])
    x = rollouts().outcomes[:, 0]
    assert [c.answer for c in out] == [float(torch.sign(x[i] - x[j])) for i, j in [(0, 1), (2, 3), (3, 0)]]
    assert out == store.comparisons() and all(isinstance(c, Comparison) for c in out)
    assert [(c.first_id, c.second_id) for c in out] == [(0, 1), (2, 3), (3, 0)]
    assert out[0].first_outcome == tuple(rollouts().outcomes[0].tolist()) and out[0].rater == "Comparer"
    assert [q.is_comparison for q in store.queries()] == [True] * 3
    store.close()
    with RatingStore(tmp_path / "ratings.sqlite") as again:  # a resumed run: the same questions
        resumed = Comparer()
        assert ask(again, resumed, [(0, 1), (2, 3), (3, 0)]) == out
        assert resumed.calls == 0 and resumed.answered == 3  # not asked; its state as after those answers
        assert ask(again, Refuses(), [(0, 1)]) == out[:1]
        # another iteration asks the same pair anew
        assert ask(again, resumed, [(0, 1)], iteration=1)[0].query_id == 4 and resumed.calls == 1
        first, _, answers = again.comparison_data()
        assert first.shape == (4, 3) and torch.equal(answers, torch.tensor([c.answer for c in again.comparisons()]))


def test_an_open_question_is_asked_again_and_the_answered_ones_are_not(store):
    store.open_comparison(1, 2, iteration=0, kind="query")  # asked, then the run stopped
    rater = Comparer()
    ask(store, rater, [(0, 1)])
    before = store.comparisons()
    out = ask(store, rater, [(0, 1), (1, 2)])
    assert rater.calls == 2 and rater.answered == 2  # only the open one was put to the rater
    assert out[0] == before[0] and [c.query_id for c in out] == [2, 1]
    assert [c.query_id for c in store.comparisons()] == [2, 1]  # in the order answered


def test_a_person_s_answer_is_committed_before_the_next_question(store):
    seen = []

    class Person(HumanRater):
        def ask(self, rollout, query, *, store=None):
            raise AssertionError("a rating was asked")

        def ask_comparison(self, first, second, query, *, store=None):
            seen.append((query.rollout_id, query.second_rollout_id, len(store.comparisons())))
            return [1.0, math.nan][len(seen) - 1]

    out = ask(store, Person(), [(0, 1), (2, 3)])
    assert seen == [(0, 1, 0), (2, 3, 1)]  # the first answer was in the store when the second was shown
    assert out[0].answer == 1.0 and out[1].skipped and store.query(out[1].query_id).status == "skipped"


def test_ratings_and_comparisons_share_the_question_numbers(store):
    ask_ratings(store, Comparer(), rollouts()[[0]], rollout_ids=[0], iteration=0, kind="initial")
    (c,) = ask(store, Comparer(), [(0, 1)])
    assert c.query_id == 2 and store.query(2).number == 2 and store.query(2).second_rollout_id == 1
    assert store.open_query(1, iteration=0, kind="query").query_id == 3  # rollout 1 may still be rated
    assert len(store.ratings()) == 1 and len(store.comparisons()) == 1


def test_bad_questions_and_answers_change_nothing(store):
    q = store.open_comparison(0, 1, iteration=0, kind="query")
    r = store.open_query(2, iteration=0, kind="query")
    before = store.snapshot()
    for bad in (0.5, 2, math.inf, True, "1", None):
        with pytest.raises(ValueError, match="1 \\(first better\\), -1"):
            store.answer_comparison(q.query_id, bad, rater="x")
    with pytest.raises(ValueError, match="asks to compare two rollouts"):
        store.answer(q.query_id, 3.0, rater="x")
    with pytest.raises(ValueError, match="asks to rate one rollout"):
        store.answer_comparison(r.query_id, 1.0, rater="x")
    with pytest.raises(QueryClosedError, match="no question 99"):
        store.answer_comparison(99, 1.0, rater="x")
    with pytest.raises(ValueError, match="two different rollouts"):
        store.open_comparison(1, 1, iteration=0, kind="query")
    with pytest.raises(StoreMismatchError, match="never recorded"):
        store.open_comparison(0, 9, iteration=0, kind="query")
    with pytest.raises(StoreMismatchError, match="diverged"):
        store.open_comparison(0, 1, iteration=0, kind="all")
    with pytest.raises(ValueError, match="itself"):
        ask(store, Comparer(), [(2, 2)])
    with pytest.raises(ValueError, match="twice"):
        ask(store, Comparer(), [(2, 3), (2, 3)])

    class OnlyRates(Rater):
        def rate(self, rollouts):
            return rollouts.outcomes[:, 0]

    with pytest.raises(ValueError, match="does not compare"):
        ask(store, OnlyRates(), [(2, 3)])
    assert store.snapshot() == before
    store.answer_comparison(q.query_id, -1.0, rater="x")
    with pytest.raises(QueryClosedError, match="closed"):
        store.answer_comparison(q.query_id, 1.0, rater="x")


def test_a_changed_comparison_is_found_on_opening(store, tmp_path):
    ask(store, Comparer(), [(0, 1), (2, 3)])
    store.close()
    raw = sqlite3.connect(tmp_path / "ratings.sqlite")
    raw.execute("UPDATE comparisons SET answer = -answer WHERE comparison_id = 2")
    raw.commit()
    raw.close()
    with pytest.raises(StoreCorruptError, match="comparisons comparison_id 2") as err:
        RatingStore(tmp_path / "ratings.sqlite")
    assert err.value.rows == {"comparisons": [2]}


def test_export_and_import_carry_comparisons(store, tmp_path):
    ask_ratings(store, Comparer(), rollouts()[[0, 1]], rollout_ids=[0, 1], iteration=0, kind="initial")
    store.set_meta("scale", [-1, 1])
    ask(store, Comparer(), [(0, 1), (3, 2)])
    (skipped,) = ask(store, SkipsOne(), [(1, 2)], iteration=1)
    assert skipped.skipped
    answers = sorted([*store.ratings(), *store.comparisons()], key=lambda a: a.query_id)
    for suffix in ("csv", "jsonl"):
        file = export_ratings(store, tmp_path / f"answers.{suffix}")
        assert read_answers(file) == answers
        assert read_ratings(file) == store.ratings() and read_comparisons(file) == store.comparisons()
        with RatingStore(tmp_path / f"again_{suffix}.sqlite") as again:
            assert import_ratings(again, file) == 5
            assert import_ratings(again, file) == 0  # the same answers are not added twice
            assert [c.answer for c in again.comparisons()] == [c.answer for c in store.comparisons()]
            keys = [
                (c.first_id, c.second_id, c.iteration, c.first_outcome, c.second_outcome) for c in again.comparisons()
            ]
            assert keys == [
                (c.first_id, c.second_id, c.iteration, c.first_outcome, c.second_outcome) for c in store.comparisons()
            ]
            assert [(r.rollout_id, r.value) for r in again.ratings()] == [
                (r.rollout_id, r.value) for r in store.ratings()
            ]
            torch.testing.assert_close(again.comparison_data()[0], store.comparison_data()[0], rtol=0, atol=0)


class SkipsOne(Rater):
    def rate(self, rollouts):
        return torch.full((len(rollouts),), math.nan)

    def compare(self, first, second):
        return torch.full((len(first),), math.nan)


def test_an_import_that_contradicts_the_store_changes_nothing(store, tmp_path):
    ask(store, Comparer(), [(0, 1)])
    file = export_ratings(store, tmp_path / "answers.jsonl")
    text = file.read_text()
    c = store.comparisons()[0]
    flipped = tmp_path / "flipped.jsonl"
    flipped.write_text(text.replace(f'"answer": {c.answer!r}', f'"answer": {-c.answer!r}'))
    before = store.snapshot()
    with pytest.raises(ValueError, match="line 1, field 'answer'.*nothing was changed"):
        import_ratings(store, flipped)
    bad = tmp_path / "bad.jsonl"
    bad.write_text(text.replace('"answer": ' + repr(c.answer), '"answer": 0.5'))
    with pytest.raises(ValueError, match="line 1, field 'answer': must be 1"):
        import_ratings(store, bad)
    assert store.snapshot() == before


# ---------------------------------------------------------------------- stores written before comparisons
def _fixture(tmp_path):
    path = tmp_path / "old" / "ratings.sqlite"
    path.parent.mkdir()
    shutil.copyfile(DATA / "schema_2.sqlite", path)
    return path


def _schema_version(path):
    raw = sqlite3.connect(path)
    try:
        return raw.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()[0]
    finally:
        raw.close()


def _rows(path):
    raw = sqlite3.connect(path)
    try:
        tables = [r[0] for r in raw.execute("SELECT name FROM sqlite_master WHERE type = 'table' ORDER BY name")]
        return {t: raw.execute(f"SELECT * FROM {t} ORDER BY rowid").fetchall() for t in tables}
    finally:
        raw.close()


def test_a_schema_2_store_opens_migrated_with_every_rating(tmp_path):
    path = _fixture(tmp_path)
    assert _schema_version(path) == "2"
    with RatingStore(path) as store:
        assert store.migrated_from == 2 and store.get_meta("schema_version") == SCHEMA_VERSION == 3
        assert _rows(store.migration_backup) == _rows(DATA / "schema_2.sqlite")  # backed up first, as it was
        ratings = store.ratings()
        assert [(r.query_id, r.rollout_id, r.kind, r.iteration, r.rater) for r in ratings] == [
            (1, 0, "initial", 0, "ProgrammedExpert"),
            (2, 1, "initial", 0, "ProgrammedExpert"),
            (3, 2, "query", 1, "web"),
        ]
        assert [r.value for r in ratings[:2]] == [7.0, 2.5] and math.isnan(ratings[2].value)
        assert (ratings[2].acquisition_value, ratings[2].ratio) == (0.25, 2.0)
        batch = rollouts()
        assert [r.outcome for r in ratings] == [tuple(batch.outcomes[i].tolist()) for i in range(3)]
        assert torch.equal(store.path_of(3), batch.paths[3]) and store.rendering(0)[1] == "image/gif"
        state = store.rater_state(1)
        assert state["noise_std"] == 0.5 and state["generator"].tolist() == [1, 2, 3]
        assert store.get_meta("scale") == [0, 10] and store.get_meta("seed") == 3
        (q4,) = store.queries(status="open")
        assert (q4.query_id, q4.rollout_id, q4.ratio, q4.is_comparison) == (4, 3, 1.5, False)
        assert store.expected_queries() == (2 * 5, 2 + 3 * 5)  # 2 questions per complete iteration, 5 planned
        # it goes on: the open question answered, a comparison asked, numbered after the old ones
        store.answer(4, 6.0, rater="web")
        assert store.open_query(3, iteration=1, kind="query").status == "answered"
        (c,) = ask(store, Comparer(), [(0, 3)], iteration=2)
        assert c.query_id == 5 and store.query(5).number == 5
        migrated = store.snapshot()
    with RatingStore(path) as again:  # its checksums verify; nothing is migrated twice
        assert again.migrated_from is None and again.snapshot() == migrated


def test_the_exports_of_a_schema_2_store_still_import(tmp_path):
    with RatingStore(_fixture(tmp_path)) as old:
        expected = old.ratings()
    for suffix in ("csv", "jsonl"):
        file = DATA / f"schema_2_export.{suffix}"
        assert read_ratings(file) == expected and read_comparisons(file) == []
        with RatingStore(tmp_path / f"new_{suffix}.sqlite") as store:
            assert import_ratings(store, file) == 3
            got = [(r.rollout_id, r.value, r.outcome, r.kind, r.rater) for r in store.ratings()]
            assert got == [(r.rollout_id, r.value, r.outcome, r.kind, r.rater) for r in expected]


def test_a_schema_2_store_changed_in_place_is_not_migrated(tmp_path):
    path = _fixture(tmp_path)
    raw = sqlite3.connect(path)
    raw.execute("UPDATE ratings SET value = 9.0 WHERE rating_id = 2")  # a rating changed behind the store's back
    raw.commit()
    raw.close()
    with pytest.raises(StoreCorruptError, match="schema 2.*not migrated.*ratings rating_id 2") as err:
        RatingStore(path)
    assert err.value.rows == {"ratings": [2]} and _schema_version(path) == "2"  # left as it was


def test_a_resumed_run_of_ratings_and_comparisons_gives_the_expert_s_uninterrupted_answers(tmp_path):
    """Ratings, comparisons, ratings from one programmed expert: stopped after the comparisons and
    resumed with a fresh expert, the store replays what was answered and the expert's stream goes
    on, so the last ratings are those of a run that never stopped."""
    from _toy import ToyTask

    from rewardgp.raters.expert import ProgrammedExpert

    batch = rollouts(6, seed=1)

    def expert():
        return ProgrammedExpert(ToyTask(), noise_std=0.3, tie_band=0.05, generator=torch.Generator().manual_seed(4))

    def run(store, rater, *, stop_after_comparisons=False):
        rated = ask_ratings(store, rater, batch[[0, 1]], rollout_ids=[0, 1], iteration=0, kind="initial")
        compared = ask_comparisons(
            store, rater, batch[[2, 3]], batch[[4, 5]], first_ids=[2, 3], second_ids=[4, 5], iteration=1, kind="query"
        )
        if stop_after_comparisons:
            return rated, compared, None
        return rated, compared, ask_ratings(store, rater, batch[[4, 5]], rollout_ids=[4, 5], iteration=1, kind="query")

    with RatingStore(tmp_path / "whole.sqlite") as store:
        store.record_rollouts(batch, rollout_ids=list(range(6)), iteration=0)
        whole = run(store, expert())
    with RatingStore(tmp_path / "stopped.sqlite") as store:
        store.record_rollouts(batch, rollout_ids=list(range(6)), iteration=0)
        run(store, expert(), stop_after_comparisons=True)
    with RatingStore(tmp_path / "stopped.sqlite") as store:
        resumed = run(store, expert())
    for a, b in zip(whole, resumed, strict=True):
        assert [(x.query_id, getattr(x, "value", None), getattr(x, "answer", None)) for x in a] == [
            (x.query_id, getattr(x, "value", None), getattr(x, "answer", None)) for x in b
        ]


def test_a_checkpoint_s_comparisons_are_checked_against_the_store(store):
    import dataclasses

    first = ask(store, Comparer(), [(0, 1), (2, 3)])
    later = ask(store, Comparer(), [(1, 3)], iteration=1)
    store.verify_comparisons(first, iteration=1)  # resuming at iteration 1: its answers are replayed
    store.verify_comparisons([*first, *later], iteration=2)
    with pytest.raises(StoreMismatchError, match="checkpoint lacks"):
        store.verify_comparisons(first[:1], iteration=1)
    flipped = dataclasses.replace(first[0], answer=-first[0].answer)
    with pytest.raises(StoreMismatchError, match="does not belong to this checkpoint"):
        store.verify_comparisons([flipped, first[1]], iteration=1)
    elsewhere = dataclasses.replace(first[0], iteration=5)
    with pytest.raises(StoreMismatchError, match="has nothing"):
        store.verify_comparisons([*first, elsewhere], iteration=1)


def test_a_malformed_comparison_in_a_file_is_refused_naming_line_and_field(store, tmp_path):
    import csv
    import json

    ask_ratings(store, Comparer(), rollouts()[[0]], rollout_ids=[0], iteration=0, kind="initial")
    ask(store, Comparer(), [(1, 2)])
    csv_file = export_ratings(store, tmp_path / "a.csv")
    rows = list(csv.reader(csv_file.open(newline="")))
    header = rows[0]
    assert (
        header[-5:-3] == ["question", "second_rollout_id"] and rows[1][-5] == "rating" and rows[2][-5] == "comparison"
    )

    def edited(row, column, text):
        out = [list(r) for r in rows]
        out[row][header.index(column)] = text
        path = tmp_path / f"edited_{len(list(tmp_path.glob('edited_*')))}.csv"
        with path.open("w", newline="") as f:
            csv.writer(f).writerows(out)
        return path

    for path, match in [
        (edited(2, "second_rollout_id", "x"), "line 3, field 'second_rollout_id': must be an integer"),
        (edited(2, "second_rollout_id", "1"), "line 3, field 'second_id': must differ from first_id"),
        (edited(2, "value", "0.5"), "line 3, field 'answer': must be 1"),
        (edited(2, "second_outcome_1", ""), "line 3, field 'second_outcome_1': must be a number"),
        (edited(1, "second_rollout_id", "3"), "line 2, field 'second_rollout_id': must be empty on a rating's row"),
        (edited(2, "question", "maybe"), "line 3, field 'question': must be one of"),
    ]:
        with pytest.raises(ValueError, match=match):
            read_answers(path)
    no_question = tmp_path / "no_question.csv"
    with no_question.open("w", newline="") as f:
        csv.writer(f).writerows(
            [[c for c in r[: header.index("question")]] + r[header.index("question") + 1 :] for r in rows]
        )
    with pytest.raises(ValueError, match="line 1, field 'second_outcome': a file with comparisons has the columns"):
        read_answers(no_question)

    lines = export_ratings(store, tmp_path / "a.jsonl").read_text().splitlines()
    record = json.loads(lines[1])
    assert record["question"] == "comparison" and (record["first_id"], record["second_id"]) == (1, 2)
    for change, match in [
        ({"second_outcome": None}, "line 2, field 'second_outcome': must be a list of numbers"),
        ({"answer": True}, "line 2, field 'answer': must be a number or null"),
        ({"second_id": 1.0}, "line 2, field 'second_id': must be an integer"),
        ({"question": "poll"}, "line 2, field 'question': must be one of"),
        ({"second_outcome": [0.0]}, "line 2, field 'second_outcome': must have as many features"),
    ]:
        bad = tmp_path / "bad.jsonl"
        bad.write_text(lines[0] + "\n" + json.dumps({**record, **change}) + "\n")
        with pytest.raises(ValueError, match=match):
            read_answers(bad)
    missing = {k: v for k, v in record.items() if k != "first_outcome"}
    bad.write_text(json.dumps(missing) + "\n")
    with pytest.raises(ValueError, match="line 1, field 'first_outcome': missing"):
        read_answers(bad)
