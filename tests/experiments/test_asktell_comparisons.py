"""Ask/tell with comparisons (``loop.feedback`` ``comparisons`` or ``mixed``): the session asks which
of two rollouts is better, takes the answer through its API and its JSON protocol, and keeps the
guarantees of its ratings (committed before use, refused at the boundary, resumed exactly).

The robot is the toy task of ``tests/_toy.py`` and the person a function of the outcomes alone
(minus the squared distance; a comparison by that reward with an "about equal" band), so that a
loop run on the task, a session driven from outside and a session killed and resumed must all
end with the very same policy, history and store.
"""

import http.client
import io
import json
import math
import os
import sqlite3
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from _serve import TOY_SESSION, Serve, execute, in_process
from _toy import ToyTask

from rewardgp.active import ActiveConfig, ActiveRewardLearner
from rewardgp.experiments.asktell import CHECKPOINT, STORE, AskTellConfig, AskTellSession, comparison_choice, handle
from rewardgp.raters.feedback import ABOUT_EQUAL, FIRST_BETTER, SECOND_BETTER
from rewardgp.raters.human import gif_bytes
from rewardgp.raters.store import QueryClosedError, RatingStore

TASK = ToyTask()
BAND = 0.05  # |r(a) - r(b)| below this is "about equal"
LOOP = {"rollouts_per_iteration": 8, "threshold": 0.5, "max_queries_per_iteration": 3}
CONFIG = {
    **TOY_SESSION,
    "seed": 3,
    "iterations": 2,
}


def config(feedback, **changes):
    return AskTellConfig.from_json({**CONFIG, "loop": {**LOOP, "feedback": feedback}, **changes})


def reward(outcome):
    return -sum(v * v for v in outcome)


def choice(first, second):
    """The person's answer to a comparison, as a word of the protocol."""
    gap = reward(first) - reward(second)
    return "equal" if abs(gap) < BAND else ("left" if gap > 0 else "right")


CODES = {"left": FIRST_BETTER, "right": SECOND_BETTER, "equal": ABOUT_EQUAL}


class OutcomeRater:
    """The same person for the loop: rates and compares by the outcomes alone (no state)."""

    def rate(self, rollouts):
        return torch.tensor([reward(o) for o in rollouts.outcomes.tolist()], dtype=torch.float64)

    def compare(self, first, second):
        pairs = zip(first.outcomes.tolist(), second.outcomes.tolist(), strict=True)
        return torch.tensor([CODES[choice(a, b)] for a, b in pairs], dtype=torch.float64)


def reply_to(question):
    """The protocol's answer request to an open question (JSON, as a robot's client sends it)."""
    if question["question"] == "comparison":
        return {"query_id": question["query_id"], "choice": choice(question["outcome"], question["second_outcome"])}
    return {"query_id": question["query_id"], "value": reward(question["outcome"])}


def drive(call, reply=None, *, on=None):
    """Run a session to its end through ``call(command, request) -> result``; ``on(question)`` is
    told before each answer. Returns the kinds of the questions answered, in order."""
    reply = reply or call("status", {})
    phase, questions, kinds = reply["phase"], reply["questions"], []
    while phase != "done":
        if phase == "answer":
            q = questions[0]
            if on:
                on(q)
            kinds.append(q["question"])
            reply = call("answer", reply_to(q))
        else:
            batch = call("ask", {})
            reply = call("tell", {"batch_id": batch["batch_id"], "outcomes": execute(batch)})
        phase, questions = reply["phase"], reply["questions"]
    return kinds


def store_contents(path):
    """Every row of the store's tables of rollouts, questions and answers, but the times and checksums."""
    con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    con.row_factory = sqlite3.Row
    try:
        return {
            table: [
                tuple(row[k] for k in row.keys() if k not in ("asked", "time", "checksum", "created"))  # noqa: SIM118 (a Row iterates its values)
                for row in con.execute(f"SELECT * FROM {table} ORDER BY rowid")
            ]
            for table in ("rollouts", "queries", "ratings", "comparisons")
        }
    finally:
        con.close()


# ---------------------------------------------------------------------- the same loop
def test_a_session_asking_comparisons_learns_exactly_what_the_loop_learns(tmp_path, feedback="mixed"):
    """ActiveRewardLearner.step on the toy task with a person who compares, and a session driven
    through the JSON protocol with the same person's answers: the same questions of each kind,
    answers, policies and store."""
    loop = ActiveConfig(**LOOP, feedback=feedback)
    store = RatingStore(tmp_path / "loop.sqlite")
    learner = ActiveRewardLearner(TASK, OutcomeRater(), loop, seed=3, store=store)
    steps = [learner.step() for _ in range(CONFIG["iterations"])]
    store.close()

    session, call = in_process(tmp_path / "session", config(feedback))
    with session:
        kinds = drive(call)
        assert torch.equal(session.policy.weights, learner.policy.weights)
        assert torch.equal(session.policy.covariance, learner.policy.covariance)
        assert session.history == [dict(vars(s)) for s in steps]
        status = session.status()
        assert status.comparisons == sum(not c.skipped for c in learner.comparisons) > 0
        assert status.queries == learner.num_queries == len(kinds)
    assert kinds == learner.question_kinds and {"rating", "comparison"} <= set(kinds)
    ours, theirs = store_contents(tmp_path / "session" / STORE), store_contents(tmp_path / "loop.sqlite")
    for table in ("rollouts", "queries"):
        assert ours[table] == theirs[table]
    for table in ("ratings", "comparisons"):  # the same answers; the session's came from outside
        assert [row[:-2] + row[-1:] for row in ours[table]] == [row[:-2] + row[-1:] for row in theirs[table]]
        assert {row[-2] for row in ours[table]} <= {"client"}  # rater, rater_state last


# ---------------------------------------------------------------------- refused at the boundary
def snapshot(path):
    with RatingStore(path / STORE) as store:
        rows = store.snapshot()
    return rows, (path / CHECKPOINT).read_bytes()


def test_bad_answers_are_refused_before_anything_changes(tmp_path):
    path = tmp_path / "s"
    session, call = in_process(path, config("mixed", iterations=1))
    with session:
        batch = call("ask", {})
        progress = call("tell", {"batch_id": batch["batch_id"], "outcomes": execute(batch)})
        rating = progress["questions"][0]
        assert rating["question"] == "rating" and rating["second_rollout_id"] is None
        assert rating["second_outcome"] is None and rating["second_recording"] is None
        before = snapshot(path)
        for request, error, message in [
            (
                {"choice": "left"},
                ValueError,
                f"question {rating['query_id']} asks to rate rollout .*answer\\(query_id, value\\)",
            ),
            ({"choice": 1}, ValueError, "asks to rate rollout"),
            ({"value": 1.0, "choice": "left"}, ValueError, "either a value .*, a choice .* or skip"),
            ({}, ValueError, "either a value"),
        ]:
            with pytest.raises(error, match=message):
                call("answer", {"query_id": rating["query_id"], **request})
            assert snapshot(path) == before, request
        while progress["questions"][0]["question"] == "rating":
            progress = call("answer", reply_to(progress["questions"][0]))
        q = progress["questions"][0]
        assert q["question"] == "comparison" and q["kind"] == "query" and q["second_rollout_id"] != q["rollout_id"]
        with RatingStore(path / STORE) as store:  # the session's store, read by a second connection
            told = store.outcomes([q["rollout_id"], q["second_rollout_id"]]).tolist()
        assert [q["outcome"], q["second_outcome"]] == told
        before = snapshot(path)
        qid = q["query_id"]
        bad = [
            (lambda: session.answer(qid, 1.0), ValueError, f"question {qid} compares rollouts .*answer_comparison"),
            (lambda: session.answer_comparison(qid, "better"), ValueError, "got 'better'"),
            (lambda: session.answer_comparison(qid, 2), ValueError, "must be one of 'first', 'left'.* got 2"),
            (lambda: session.answer_comparison(qid, 0.5), ValueError, "got 0.5"),
            (lambda: session.answer_comparison(qid, True), ValueError, "got True"),
            (lambda: session.answer_comparison(qid, math.nan), ValueError, r"got nan \(skip"),
            (lambda: session.answer_comparison(qid, None), ValueError, "got None"),
            (lambda: session.answer_comparison(qid, "left", rater=""), ValueError, "rater must be a non-empty"),
            (lambda: session.answer_comparison(999, "left"), QueryClosedError, "there is no question 999"),
            (lambda: call("answer", {"query_id": qid, "value": 1}), ValueError, "compares rollouts"),
            (lambda: call("answer", {"query_id": qid, "choice": "up"}), ValueError, "got 'up'"),
            (lambda: call("answer", {"query_id": qid, "choice": "left", "skip": True}), ValueError, "either"),
            (lambda: call("answer", {"query_id": qid, "better": "left"}), ValueError, "unknown key 'better'"),
        ]
        for attempt, error, message in bad:
            with pytest.raises(error, match=message):
                attempt()
            assert snapshot(path) == before, message
        progress = session.skip(qid)  # a comparison skipped: committed as skipped, not asked again
        with RatingStore(path / STORE) as store:
            assert store.comparison(qid).skipped and store.comparison(qid).rater == "client"
        with pytest.raises(QueryClosedError, match=f"question {qid} is (closed|not open)"):
            session.answer_comparison(qid, "left")
        progress = progress.to_json()
        while progress["questions"]:
            progress = call("answer", reply_to(progress["questions"][0]))
        assert progress["update"] is not None and session.phase == "done"
    assert [comparison_choice(w) for w in ("First", "LEFT", "second", "Right", "equal", 1, -1.0, 0)] == [
        FIRST_BETTER,
        FIRST_BETTER,
        SECOND_BETTER,
        SECOND_BETTER,
        ABOUT_EQUAL,
        FIRST_BETTER,
        SECOND_BETTER,
        ABOUT_EQUAL,
    ]


# ---------------------------------------------------------------------- killed and resumed
class Killed(Exception):
    pass


def test_a_session_killed_between_asking_and_answering_a_comparison_resumes_exactly(tmp_path):
    """feedback=comparisons: the serve process is killed (SIGKILL) once a nominated comparison is
    out and unanswered, and once right after a comparison's answer is committed, before the loop
    went on from it; reopened, the session asks the same question, and ends as one never killed."""
    cfg = {**CONFIG, "iterations": 1, "loop": {**LOOP, "feedback": "comparisons"}}
    straight, call = in_process(tmp_path / "straight", AskTellConfig.from_json(cfg))
    with straight:
        kinds = drive(call)
        reference = (straight.policy, straight.history)
    assert set(kinds) == {"comparison"} and len(kinds) >= 4  # initial pairs, then nominated ones

    path, store = tmp_path / "killed", tmp_path / "killed" / STORE
    config_file = tmp_path / "config.json"
    config_file.write_text(json.dumps(cfg))
    seen = []

    def on(question):
        seen.append(question)
        if len(seen) == 3:  # the first nominated pair: asked (the reply carried it), not answered
            raise Killed
        if len(seen) == 5:  # its successor's answer committed, the loop not (or not all) gone on from it
            before = os.stat(store).st_mtime_ns
            server.send("answer", reply_to(question))
            while os.stat(store).st_mtime_ns == before or Path(f"{store}-journal").exists():
                assert server.proc.poll() is None, server.proc.stderr.read()
                time.sleep(0.001)
            raise Killed

    server = Serve(path, config_file)
    with pytest.raises(Killed):
        drive(server.call, server.first, on=on)
    server.kill()
    asked = seen[-1]
    assert asked["question"] == "comparison" and asked["kind"] == "query"
    with AskTellSession.open(path) as session:  # reopened: the same question, still open
        assert session.phase == "answer"
        (again,) = session.status().to_json()["questions"]
        assert {k: again[k] for k in ("query_id", "rollout_id", "second_rollout_id", "outcome", "second_outcome")} == {
            k: asked[k] for k in ("query_id", "rollout_id", "second_rollout_id", "outcome", "second_outcome")
        }
    server = Serve(path, config_file)
    with pytest.raises(Killed):
        drive(server.call, server.first, on=on)
    server.kill()
    with RatingStore(store) as s:
        assert s.comparison(seen[-1]["query_id"]) is not None  # committed before the kill

    with AskTellSession.open(path) as session:
        drive(lambda command, request: handle(session, command, request))
        assert session.phase == "done"
        assert torch.equal(session.policy.weights, reference[0].weights)
        assert torch.equal(session.policy.covariance, reference[0].covariance)
        assert session.history == reference[1]
    assert store_contents(store) == store_contents(tmp_path / "straight" / STORE)


# ---------------------------------------------------------------------- the web page
def test_the_web_page_shows_both_recordings_of_a_comparison_and_commits_its_answer(tmp_path):
    def http_call(port, method, route, body=None):
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
        conn.request(
            method, route, body=None if body is None else json.dumps(body), headers={"Content-Type": "application/json"}
        )
        response = conn.getresponse()
        data = response.read()
        conn.close()
        return response.status, json.loads(data) if "json" in response.getheader("Content-Type", "") else data

    cfg = config("comparisons", iterations=1, loop={**LOOP, "feedback": "comparisons", "max_queries_per_iteration": 1})
    with AskTellSession(tmp_path / "session", cfg) as session:
        batch = session.ask()
        sent, files = {}, []
        for i, rid in enumerate(batch.rollout_ids):  # a GIF of its own for every other rollout
            if i % 2:
                frames = np.full((2, 8, 8, 3), 30 * i, dtype=np.uint8)
                files.append(tmp_path / f"robot_{i}.gif")
                files[-1].write_bytes(gif_bytes(frames))
                sent[rid] = files[-1].read_bytes()
            else:
                files.append(None)
        progress = session.tell(batch.batch_id, execute(batch.to_json()), recordings=files)
        for q in progress.questions:  # the recordings come with the question, both sides
            assert q.is_comparison and q.second_outcome is not None
            for rid, recording in ((q.query.rollout_id, q.recording), (q.query.second_rollout_id, q.second_recording)):
                assert (recording is None) == (rid not in sent)
                assert recording is None or recording.read_bytes() == sent[rid]

        rater = session.web_rater(port=0, poll_ms=50, output=io.StringIO())
        rater.start()
        result, shown, last = {}, {}, None

        def learner():
            try:
                result["progress"] = session.answer_with(rater)
            except BaseException as err:
                result["error"] = err

        thread = threading.Thread(target=learner, daemon=True)
        thread.start()
        try:
            while thread.is_alive():
                status, state = http_call(rater.port, "GET", "/api/state")
                q = state["question"]
                if status != 200 or q is None or q["query_id"] == last:
                    thread.join(0.02)
                    continue
                assert q["comparison"]
                for rid, route in ((q["rollout_id"], q["media"]), (q["second_rollout_id"], q["second_media"])):
                    status, media = http_call(rater.port, "GET", route)
                    assert status == 200
                    shown[rid] = media
                last = q["query_id"]
                rejected = http_call(rater.port, "POST", "/api/answer", {"query_id": last, "value": 5})
                assert rejected[0] == 400 and "compares two rollouts" in rejected[1]["error"]
                assert http_call(rater.port, "POST", "/api/answer", {"query_id": last, "answer": "left"})[0] == 200
        finally:
            rater.close()
            thread.join(10)
        assert "error" not in result, result.get("error")
        assert result["progress"].update is not None and session.phase == "done"
        answered = session.store.comparisons()
        assert len(answered) >= 3 and {(c.rater, c.answer) for c in answered} == {("web", FIRST_BETTER)}
        recorded = {rid for rid in shown if rid in sent}
        assert recorded and recorded != set(shown)  # rollouts with and without a recording were compared
        for rid, media in shown.items():  # the robot's own GIF, or the one "no recording" picture
            assert media == sent[rid] if rid in sent else media[:6] == b"GIF89a" and media not in sent.values()
