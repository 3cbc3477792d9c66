import json
import math
import sqlite3

import pytest
import torch
from _toy import NoisyRater, ToyTask

from rewardgp.acquisition import OutcomeLibrary
from rewardgp.active import ActiveConfig, ActiveRewardLearner
from rewardgp.models import RewardGP
from rewardgp.raters.asker import ask
from rewardgp.raters.exchange import export_ratings, import_ratings, read_ratings
from rewardgp.raters.human import HumanRater
from rewardgp.raters.store import QueryClosedError, RatingStore, StoreMismatchError
from rewardgp.tasks.base import Rollouts


def rollouts(n=4, *, seed=0, paths=True):
    g = torch.Generator().manual_seed(seed)
    return Rollouts(
        contexts=torch.rand(n, 2, generator=g, dtype=torch.float64),
        parameters=torch.randn(n, 3, generator=g, dtype=torch.float64),
        outcomes=torch.randn(n, 3, generator=g, dtype=torch.float64) / 3,
        paths=torch.randn(n, 7, 5, generator=g, dtype=torch.float64) if paths else None,
    )


@pytest.fixture
def store(tmp_path):
    with RatingStore(tmp_path / "ratings.sqlite") as s:
        yield s


def test_rollback_journal_and_tables_with_checksums(store, tmp_path):
    conn = sqlite3.connect(tmp_path / "ratings.sqlite")
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "delete"  # every commit lands in the file itself
    tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    assert {"meta", "rollouts", "renderings", "queries", "ratings"} <= tables
    for table in ("meta", "rollouts", "renderings", "queries", "ratings"):
        assert "checksum" in {r[1] for r in conn.execute(f"PRAGMA table_info({table})")}
    conn.close()


def test_rollouts_round_trip_exactly_and_a_second_recording_must_agree(store):
    batch = rollouts()
    store.record_rollouts(batch, rollout_ids=[10, 11, 12, 13], iteration=2)
    assert torch.equal(store.outcomes([12, 10]), batch.outcomes[[2, 0]])  # bit for bit (JSON floats round-trip)
    assert torch.equal(store.path_of(11), batch.paths[1])
    before = store.snapshot()
    store.record_rollouts(batch, rollout_ids=[10, 11, 12, 13], iteration=2)  # a resumed run re-executes them
    assert store.snapshot() == before
    moved = Rollouts(batch.contexts, batch.parameters, batch.outcomes + 1e-3, batch.paths)
    with pytest.raises(StoreMismatchError, match="rollout 10 is recorded"):
        store.record_rollouts(moved, rollout_ids=[10, 11, 12, 13], iteration=2)
    with pytest.raises(StoreMismatchError, match="iteration 2"):
        store.record_rollouts(batch[:1], rollout_ids=[10], iteration=3)
    assert store.snapshot() == before


def test_a_rollout_is_asked_about_once(store):
    store.record_rollouts(rollouts(2), rollout_ids=[0, 1], iteration=0)
    q = store.open_query(1, iteration=0, kind="query", acquisition_value=0.3, ratio=2.5)
    again = store.open_query(1, iteration=0, kind="query", acquisition_value=0.3, ratio=2.5)
    assert again.query_id == q.query_id and q.status == "open" and q.number == 1 and q.ratio == 2.5
    assert store.num_queries == 1
    with pytest.raises(StoreMismatchError, match="diverged"):
        store.open_query(1, iteration=1, kind="query")
    with pytest.raises(StoreMismatchError, match="never recorded"):
        store.open_query(7, iteration=0, kind="query")
    with pytest.raises(ValueError, match="kind must be one of"):
        store.open_query(0, iteration=0, kind="guess")


def test_answers_are_refused_without_change(store):
    store.record_rollouts(rollouts(3), rollout_ids=[0, 1, 2], iteration=0)
    store.set_meta("scale", [0, 10])
    a, b, c = (store.open_query(i, iteration=0, kind="initial") for i in range(3))
    before = store.snapshot()
    for bad, match in [
        ("abc", "must be a number"),
        (math.inf, "must be finite"),
        (True, "must be a number"),
        (11.0, r"scale 0 \.\. 10"),
        (-0.5, r"scale 0 \.\. 10"),
    ]:
        with pytest.raises(ValueError, match=match):
            store.answer(a.query_id, bad, rater="t")
        assert store.snapshot() == before
    with pytest.raises(QueryClosedError, match="no question 99"):
        store.answer(99, 5.0, rater="t")
    # One bad answer in a batch: none of it is written.
    with pytest.raises(ValueError):
        store.answer_many([(a.query_id, 4.0), (b.query_id, 12.0)], rater="t")
    assert store.snapshot() == before

    saved = store.answer(a.query_id, 7.0, rater="web")
    assert saved.value == 7.0 and saved.rater == "web" and saved.kind == "initial"
    assert store.query(a.query_id).status == "answered"
    after = store.snapshot()
    with pytest.raises(QueryClosedError, match="closed"):  # a replayed answer
        store.answer(a.query_id, 7.0, rater="web")
    assert store.snapshot() == after
    store.answer(b.query_id, math.nan, rater="web")  # skipped
    assert store.query(b.query_id).status == "skipped" and math.isnan(store.rating(b.query_id).value)
    assert [q.query_id for q in store.queries(status="open")] == [c.query_id]


def test_an_answer_is_durable_for_another_connection(tmp_path):
    path = tmp_path / "r.sqlite"
    writer = RatingStore(path)
    writer.record_rollouts(rollouts(1), rollout_ids=[0], iteration=0)
    q = writer.open_query(0, iteration=0, kind="initial")
    writer.answer(q.query_id, 3.5, rater="t")
    reader = RatingStore(path)  # e.g. the resumed process, while the first still holds the file
    assert reader.rating(q.query_id).value == 3.5
    reader.close()
    writer.close()


class Counting:
    """A stateful programmed rater that counts how often it is called."""

    def __init__(self):
        self.generator = torch.Generator().manual_seed(5)
        self.calls = 0

    def rate(self, r):
        self.calls += 1
        return torch.randn(len(r), generator=self.generator, dtype=torch.float64)

    def state_dict(self):
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state):
        self.generator.set_state(state["generator"])


def test_ask_replays_stored_answers_and_the_raters_state(store):
    batch = rollouts(3)
    store.record_rollouts(batch, rollout_ids=[0, 1, 2], iteration=0)
    first = Counting()
    values = ask(store, first, batch[[0, 2]], rollout_ids=[0, 2], iteration=0, kind="initial")
    assert first.calls == 1 and [r.value for r in store.ratings()] == values.tolist()
    # A resumed process: a fresh rater whose state is from before these answers.
    fresh = Counting()
    replayed = ask(store, fresh, batch[[0, 2]], rollout_ids=[0, 2], iteration=0, kind="initial")
    assert fresh.calls == 0 and torch.equal(replayed, values)
    assert torch.equal(fresh.generator.get_state(), first.generator.get_state())
    nxt = ask(store, fresh, batch[[1]], rollout_ids=[1], iteration=0, kind="query")
    assert float(nxt) == float(first.rate(batch[[1]]))  # the noise stream goes on unchanged


class Scripted(HumanRater):
    name = "scripted"

    def __init__(self, answers, store):
        super().__init__(scale=(0, 10))
        self.answers, self.store, self.seen = list(answers), store, []

    def ask(self, rollout, query, *, store=None):
        # Every earlier answer is committed before the next question is put.
        assert all(q.status != "open" for q in self.store.queries() if q.query_id < query.query_id)
        self.seen.append(query)
        return self.answers.pop(0)


def test_a_person_is_asked_one_question_at_a_time(store):
    batch = rollouts(3)
    store.bind_run(
        config={"acquisition": "ucb", "initial_ratings": 2, "max_queries_per_iteration": 3}, seed=0, iterations=4
    )
    store.record_rollouts(batch, rollout_ids=[0, 1, 2], iteration=0)
    person = Scripted([6.0, math.nan, 2.0], store)
    values = ask(store, person, batch, rollout_ids=[0, 1, 2], iteration=0, kind="initial")
    assert values[0] == 6.0 and math.isnan(values[1]) and values[2] == 2.0
    assert [q.number for q in person.seen] == [1, 2, 3]
    assert person.seen[0].at_most == 2 + 3 * 4 and person.seen[0].expected is None  # no iteration done yet
    assert store.get_meta("scale") == [0, 10]
    assert [r.rater for r in store.ratings()] == ["scripted"] * 3


def test_expected_queries_extrapolates_completed_iterations(store):
    store.bind_run(
        config={"acquisition": "ucb", "initial_ratings": 2, "max_queries_per_iteration": 5}, seed=0, iterations=10
    )
    for it in range(3):
        store.record_rollouts(rollouts(4, seed=it), rollout_ids=range(4 * it, 4 * it + 4), iteration=it)
    for rid in (0, 1, 2, 4, 8):  # 3 in iteration 0, 1 in iteration 1, 1 so far in iteration 2
        store.open_query(rid, iteration=rid // 4, kind="query")
    # 4 questions in the 2 completed iterations: 2 per iteration, 20 over 10 iterations.
    assert store.expected_queries() == (20, 2 + 5 * 10)


def small_run(tmp_path, iterations=2):
    task = ToyTask()
    cfg = ActiveConfig(rollouts_per_iteration=10, eval_rollouts=10, threshold=0.5)
    store = RatingStore(tmp_path / "run.sqlite")
    store.bind_run(config={"acquisition": cfg.acquisition, "initial_ratings": 2, "max_queries_per_iteration": 5},
                   seed=0, iterations=iterations)  # fmt: skip
    learner = ActiveRewardLearner(task, NoisyRater(task), cfg, seed=0, store=store)
    for _ in range(iterations):
        learner.step()
    return learner, store


def test_with_a_store_the_learner_keeps_the_answers_as_stored(tmp_path):
    learner, store = small_run(tmp_path)
    assert learner.ratings == store.ratings() and all(r.query_id is not None for r in learner.ratings)
    # A checkpoint written before ratings carried their question: each is completed from the store.
    state = learner.state_dict()
    keys = ("iteration", "rollout_id", "value", "acquisition_value", "ratio", "kind")
    old = {**state, "ratings": [{key: r[key] for key in keys} for r in state["ratings"]]}
    task = ToyTask()
    resumed = ActiveRewardLearner(task, NoisyRater(task), learner.config, seed=0, store=store)
    resumed.load_state_dict(old)
    assert resumed.ratings == store.ratings()
    store.close()


@pytest.mark.parametrize("suffix", [".csv", ".jsonl"])
def test_export_import_trains_the_same_reward_model(tmp_path, suffix):
    learner, store = small_run(tmp_path)
    outcomes, ratings = learner.library.rated_data()
    assert torch.equal(store.training_data()[0], outcomes) and torch.equal(store.training_data()[1], ratings)
    file = export_ratings(store, tmp_path / f"ratings{suffix}")
    again = RatingStore(tmp_path / "again.sqlite")
    assert import_ratings(again, file) == store.num_queries
    assert again.ratings() == store.ratings()  # values, times, outcomes exactly
    assert import_ratings(again, file) == 0  # importing twice adds nothing
    o2, r2 = again.training_data()
    test = torch.randn(7, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64) / 3
    mean_a = RewardGP(outcomes, ratings).fit().predict(test)[0]
    mean_b = RewardGP(o2, r2).fit().predict(test)[0]
    assert torch.equal(mean_a, mean_b)
    again.close()
    store.close()


@pytest.mark.parametrize("suffix", [".csv", ".jsonl"])
def test_a_file_without_the_nomination_fields_imports(tmp_path, suffix):
    _, store = small_run(tmp_path, iterations=1)
    file = export_ratings(store, tmp_path / f"ratings{suffix}")
    if suffix == ".csv":  # an export of an earlier version: no acquisition_value, ratio columns
        rows = [line.split(",") for line in file.read_text().splitlines()]
        keep = [j for j, name in enumerate(rows[0]) if name not in ("acquisition_value", "ratio")]
        file.write_text("".join(",".join(row[j] for j in keep) + "\n" for row in rows))
    else:
        records = [json.loads(line) for line in file.read_text().splitlines()]
        file.write_text(
            "".join(
                json.dumps({k: v for k, v in r.items() if k not in ("acquisition_value", "ratio")}) + "\n"
                for r in records
            )
        )
    assert any(math.isfinite(r.ratio) for r in store.ratings())
    with RatingStore(tmp_path / "again.sqlite") as again:
        assert import_ratings(again, file) == store.num_queries
        assert [(r.rollout_id, r.value, r.time, r.outcome) for r in again.ratings()] == [
            (r.rollout_id, r.value, r.time, r.outcome) for r in store.ratings()
        ]
        assert all(math.isnan(r.acquisition_value) and math.isnan(r.ratio) for r in again.ratings())
    store.close()


def test_import_refuses_contradictions_and_malformed_files(tmp_path):
    _, store = small_run(tmp_path, iterations=1)
    file = export_ratings(store, tmp_path / "r.jsonl")
    lines = file.read_text().splitlines()
    changed = json.loads(lines[0])
    changed["value"] += 1.0
    (tmp_path / "bad.jsonl").write_text("\n".join([json.dumps(changed), *lines[1:]]) + "\n")
    before = store.snapshot()
    with pytest.raises(ValueError, match=f"rollout {changed['rollout_id']} is rated"):
        import_ratings(store, tmp_path / "bad.jsonl")
    assert store.snapshot() == before
    (tmp_path / "text.jsonl").write_text(lines[0] + "\n" + lines[1].replace('"value": ', '"value": "x" and ') + "\n")
    with pytest.raises(ValueError, match="line 2"):
        read_ratings(tmp_path / "text.jsonl")
    (tmp_path / "nokind.csv").write_text("query_id,rollout_id,iteration,value,rater,time,outcome_0\n1,2,0,3,t,0,0.5\n")
    with pytest.raises(ValueError, match="line 1, field 'kind': the header has no such column"):
        read_ratings(tmp_path / "nokind.csv")
    with pytest.raises(ValueError, match="format must be one of"):
        export_ratings(store, tmp_path / "r.txt", format="xml")
    store.close()


def test_a_checkpoint_that_disagrees_with_its_store_is_refused(tmp_path):
    learner, store = small_run(tmp_path, iterations=1)
    store.verify_library(learner.library, iteration=1)  # agrees
    lib = OutcomeLibrary.from_state_dict(learner.library.state_dict())
    rated = int(lib.rated.nonzero()[0])
    lib._ratings[rated] += 1.0
    with pytest.raises(StoreMismatchError, match="does not belong to this checkpoint"):
        store.verify_library(lib, iteration=1)
    lib = OutcomeLibrary.from_state_dict(learner.library.state_dict())
    lib._ratings[rated] = math.nan  # the checkpoint lost a rating the store has
    with pytest.raises(StoreMismatchError, match="that the checkpoint lacks"):
        store.verify_library(lib, iteration=1)
    store.close()


def test_bind_run_refuses_another_run(store):
    store.bind_run(config={"a": 1}, seed=0, iterations=3)
    store.bind_run(config={"a": 1}, seed=0, iterations=5)  # more iterations of the same run
    assert store.get_meta("iterations") == 5
    with pytest.raises(StoreMismatchError, match="another configuration or seed"):
        store.bind_run(config={"a": 2}, seed=0, iterations=5)
    with pytest.raises(StoreMismatchError, match="another configuration or seed"):
        store.bind_run(config={"a": 1}, seed=1, iterations=5)
