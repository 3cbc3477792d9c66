"""Ask/tell: the loop driven from outside learns what the loop learns, resumes exactly, refuses bad input.

The robot is the toy task of ``tests/_toy.py`` (its rollouts executed by the test, never by the
session) and the rater a function of the question and the outcome (its noise seeded by the
question's id), so that a session killed anywhere and resumed must end with the very same
policy, history and store as one that ran straight through.
"""

import io
import json
import math
import os
import random
import re
import subprocess
import sys
import threading
import time
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest
import torch
from _serve import ENV, ROOT, TOY_SESSION, Serve, execute, in_process
from _toy import NoisyRater, ToyTask

from rewardgp.active import STOP_REASONS, ActiveConfig, ActiveRewardLearner, IterationStats
from rewardgp.experiments.asktell import (
    CHECKPOINT,
    STORE,
    AskTellConfig,
    AskTellSession,
    SessionError,
    handle,
)
from rewardgp.experiments.rundir import RunDirectoryError
from rewardgp.raters.human import gif_bytes
from rewardgp.raters.store import QueryClosedError, RatingStore
from rewardgp.tasks.base import Rollouts

LOOP = {"rollouts_per_iteration": 8, "threshold": 0.5, "max_queries_per_iteration": 3}
CONFIG = {
    **TOY_SESSION,
    "seed": 3,
    "iterations": 3,
    "loop": LOOP,
}
TASK = ToyTask()


def config(**changes):
    return AskTellConfig.from_json({**CONFIG, **changes})


def rate(question, seed=3):
    """Minus the squared distance, with noise that depends on the question only (no state to lose)."""
    noise = random.Random(f"{seed}:{question['query_id']}").gauss(0.0, 0.05)
    return -sum(v * v for v in question["outcome"]) + noise


def drive(call, reply=None, *, on=None):
    """Run a session to its end through ``call(command, request) -> result``, as a robot's client would.

    ``on(event, detail)`` is told before each request (``"ask"``, ``"tell"``, ``"answer"``);
    returns the answers' rollout ids with whether each completed an update.
    """
    reply = reply or call("status", {})
    phase, questions, log = reply["phase"], reply["questions"], []
    while phase != "done":
        if phase == "answer":
            q = questions[0]
            if on:
                on("answer", q)
            reply = call("answer", {"query_id": q["query_id"], "value": rate(q)})
            log.append((q["rollout_id"], reply["update"] is not None))
        else:
            if on:
                on("ask", None)
            batch = call("ask", {})
            if on:
                on("tell", batch)
            reply = call("tell", {"batch_id": batch["batch_id"], "outcomes": execute(batch)})
        phase, questions = reply["phase"], reply["questions"]
    return log


def store_contents(path):
    """Every row of the store but the times (and the checksums that cover them)."""
    with RatingStore(path) as store:
        snap = store.snapshot()
    return {
        "meta": snap["meta"],
        "rollouts": snap["rollouts"],
        "renderings": [row[:3] for row in snap["renderings"]],
        "queries": [row[:6] + row[7:8] for row in snap["queries"]],  # without asked, checksum
        "ratings": [row[:5] + row[6:7] for row in snap["ratings"]],  # without time, checksum
    }


# ---------------------------------------------------------------------- the same loop
def test_a_session_learns_exactly_what_the_loop_learns_on_the_task(tmp_path):
    """ActiveRewardLearner.step on the toy task and an ask/tell session fed the toy task's
    outcomes and the same rater's answers: the same draws, questions, answers and policies."""
    loop = ActiveConfig(**LOOP)
    store = RatingStore(tmp_path / "loop.sqlite")
    learner = ActiveRewardLearner(TASK, NoisyRater(TASK), loop, seed=3, store=store)
    steps = [learner.step() for _ in range(3)]
    store.close()

    rater = NoisyRater(TASK)  # the same noise stream, asked in the same groups as the asker asks
    with AskTellSession(tmp_path / "session", config()) as session:
        updates = []
        while session.phase != "done":
            batch = session.ask()
            progress = session.tell(batch.batch_id, TASK.execute(batch.contexts, batch.parameters).outcomes)
            while progress.questions:
                asked = progress.questions
                outcomes = torch.tensor([q.outcome for q in asked], dtype=torch.float64)
                zeros = torch.zeros(len(asked), 1, dtype=torch.float64)
                values = rater.rate(Rollouts(contexts=zeros, parameters=zeros.expand(-1, 3), outcomes=outcomes))
                for q, v in zip(asked, values.tolist(), strict=True):
                    progress = session.answer(q.query.query_id, v)
            updates.append(progress.update)
        assert torch.equal(session.policy.weights, learner.policy.weights)
        assert torch.equal(session.policy.covariance, learner.policy.covariance)
        assert updates == steps
        assert session.history == [dict(vars(s)) for s in steps]
    assert all(s.stop_reason in STOP_REASONS for s in steps)
    assert sum(s.new_ratings for s in steps) > 2 + 3  # questions beyond the initial ones

    ours, theirs = store_contents(tmp_path / "session" / STORE), store_contents(tmp_path / "loop.sqlite")
    assert ours["rollouts"] == theirs["rollouts"]
    assert ours["queries"] == theirs["queries"]
    # The same answers; the loop's rater is a NoisyRater with state, the session's answers came from outside.
    assert [r[:4] for r in ours["ratings"]] == [r[:4] for r in theirs["ratings"]]
    assert {r[4] for r in ours["ratings"]} == {"client"}


def test_iteration_stats_document_every_field():
    doc = IterationStats.__doc__
    documented = re.findall(r"^ {8}(\w+):", doc.split("Attributes:")[1], flags=re.M)
    assert documented == [f.name for f in fields(IterationStats)]
    assert ":data:`STOP_REASONS`" in doc


# ---------------------------------------------------------------------- killed and resumed
class Killed(Exception):
    pass


def committed_since(store, before):
    """Whether the store file changed since ``before`` and no transaction is half written."""
    now = os.stat(store).st_mtime_ns
    return now != before and not Path(f"{store}-journal").exists()


def test_a_session_killed_anywhere_from_its_own_process_ends_as_one_that_was_not(tmp_path):
    killed_config = {**CONFIG, "iterations": 2}  # the kills come in iteration 0; iteration 1 runs after them
    straight, call = in_process(tmp_path / "straight", AskTellConfig.from_json(killed_config))
    with straight:
        log = drive(call)
        reference = (straight.policy, straight.history)
    last = next(rid for rid, updated in log if updated)  # the answer that ends iteration 0's reward update
    path, store = tmp_path / "killed", tmp_path / "killed" / STORE
    config_file = tmp_path / "config.json"
    config_file.write_text(json.dumps(killed_config))
    plan = {"ask", "tell", last}  # where to kill, each once
    seen = {}

    def on(event, detail):
        where = detail["rollout_id"] if event == "answer" else event
        if where not in plan:
            return
        plan.remove(where)
        if event == "ask":  # the batch is out, its outcomes not yet in: killed between ask and tell
            seen["batch"] = server.call("ask", {})
            raise Killed
        before = os.stat(store).st_mtime_ns if store.exists() else None
        if event == "tell":
            server.send("tell", {"batch_id": detail["batch_id"], "outcomes": execute(detail)})
        else:
            server.send("answer", {"query_id": detail["query_id"], "value": rate(detail)})
        while not (store.exists() and committed_since(store, before)):
            assert server.proc.poll() is None, server.proc.stderr.read()
            time.sleep(0.001)
        raise Killed  # committed, and the loop has not gone on (or not finished going on) from it

    kills = ahead = 0
    while True:
        server = Serve(path, config_file)
        try:
            if "batch" in seen and kills == 1:  # the first start after the kill between ask and tell
                assert server.first["phase"] == "tell"
                assert server.call("ask", {}) == seen["batch"]  # the same batch again, parameters and all
            drive(server.call, server.first, on=on)
        except Killed:
            server.kill()
            kills += 1
            state = torch.load(path / CHECKPOINT, weights_only=True)
            with RatingStore(store) as s:
                answered = {r.rollout_id for r in s.ratings()}
            ahead += state["pending"] is not None and last in answered and state["learner"]["iteration"] == 0
            continue
        server.close()
        break
    assert kills == 3 and not plan
    assert ahead == 1, "the last kill must come between an update's last answer and its checkpoint"

    with AskTellSession.open(path) as session:
        assert session.phase == "done"
        assert torch.equal(session.policy.weights, reference[0].weights)
        assert torch.equal(session.policy.covariance, reference[0].covariance)
        assert session.history == reference[1]
    assert store_contents(store) == store_contents(tmp_path / "straight" / STORE)


def test_a_session_reopened_between_ask_and_tell_gives_the_same_batch(tmp_path):
    with AskTellSession(tmp_path, config()) as session:
        first = session.ask()
        assert session.ask().to_json() == first.to_json()  # asked again: the same batch, nothing drawn
    with AskTellSession.open(tmp_path) as session:
        assert session.phase == "tell"
        again = session.ask()
        assert again.batch_id == first.batch_id and again.rollout_ids == first.rollout_ids
        assert torch.equal(again.parameters, first.parameters) and torch.equal(again.contexts, first.contexts)
        with pytest.raises(SessionError, match="batch 0 is waiting for its outcomes"):
            session.ask(4)


def test_given_contexts_are_executed_and_resume_as_given(tmp_path):
    contexts = [[0.25], [-0.5], [0.75]]
    with AskTellSession(tmp_path, config(context_low=None, context_high=None)) as session:
        with pytest.raises(SessionError, match="draws no contexts.*pass contexts"):
            session.ask()
        batch = session.ask(contexts=contexts)
        assert batch.contexts.tolist() == contexts and len(batch) == 3
    with AskTellSession.open(tmp_path) as session:
        with pytest.raises(SessionError, match="waiting for its outcomes"):
            session.ask(contexts=[[0.0], [0.0], [0.0]])
        progress = session.tell(0, TASK.execute(batch.contexts, batch.parameters).outcomes)
        while progress.questions:
            q = progress.questions[0]
            progress = session.answer(q.query.query_id, rate({"query_id": q.query.query_id, "outcome": q.outcome}))
        assert progress.update.iteration == 0 and session.phase == "ask"
        mean = session.mean_parameters([[0.0], [1.0]])
        assert torch.allclose(
            mean, torch.tensor([[1.0, 0.0], [1.0, 1.0]], dtype=torch.float64) @ session.policy.weights.T
        )


# ---------------------------------------------------------------------- recordings on the web page
def gif(path, shade):
    frames = np.full((3, 8, 8, 3), shade, dtype=np.uint8)
    frames[1, :4] = 255 - shade
    path.write_bytes(gif_bytes(frames))
    return path


def http(rater, method, route, body=None):
    import http.client

    conn = http.client.HTTPConnection("127.0.0.1", rater.port, timeout=10)
    conn.request(
        method, route, body=None if body is None else json.dumps(body), headers={"Content-Type": "application/json"}
    )
    response = conn.getresponse()
    data = response.read()
    conn.close()
    return response.status, json.loads(data) if "json" in response.getheader("Content-Type", "") else data


def test_a_told_recording_is_what_the_web_page_shows(tmp_path):
    cfg = config(loop={**LOOP, "max_queries_per_iteration": 1, "threshold": 0.0})  # one beyond the initial two
    with AskTellSession(tmp_path / "session", cfg) as session:
        batch = session.ask()
        files = [gif(tmp_path / f"robot_{i}.gif", 20 * i) if i % 2 else None for i in range(len(batch))]
        sent = {rid: f.read_bytes() for rid, f in zip(batch.rollout_ids, files, strict=True) if f is not None}
        trajectories = torch.randn(len(batch), 5, 2, dtype=torch.float64)
        progress = session.tell(batch.batch_id, execute(batch.to_json()), recordings=files, paths=trajectories)
        for f in files:  # the robot's files may go: the session keeps copies
            if f is not None:
                f.unlink()
        for q in progress.questions:
            rid = q.query.rollout_id
            assert torch.equal(session.store.path_of(rid), trajectories[batch.rollout_ids.index(rid)])
            if rid in sent:
                assert q.media_type == "image/gif" and q.recording.parent == tmp_path / "session" / "recordings"
                assert q.recording.read_bytes() == sent[rid]
            else:
                assert q.recording is None and q.media_type is None

        rater = session.web_rater(port=0, poll_ms=50, output=io.StringIO())
        rater.start()
        result = {}

        def learner():
            try:
                result["progress"] = session.answer_with(rater)
            except BaseException as err:
                result["error"] = err

        thread = threading.Thread(target=learner, daemon=True)
        thread.start()
        shown, last = {}, None
        try:
            while thread.is_alive():
                status, state = http(rater, "GET", "/api/state")
                q = state["question"]
                if status != 200 or q is None or q["query_id"] == last:
                    thread.join(0.02)
                    continue
                status, media = http(rater, "GET", q["media"])
                assert status == 200
                shown[q["rollout_id"]] = media
                last = q["query_id"]
                assert http(rater, "POST", "/api/answer", {"query_id": last, "value": 5})[0] == 200
        finally:
            rater.close()
            thread.join(10)
        assert "error" not in result, result.get("error")
        assert result["progress"].update is not None and session.phase == "ask"
        assert len(shown) == 3 and [r.rater for r in session.store.ratings()] == ["web"] * 3
        recorded = {rid for rid in shown if rid in sent}
        assert recorded and recorded != set(shown)  # rollouts with and without a recording were asked about
        for rid, media in shown.items():  # the robot's own GIF, or the one "no recording" picture
            assert media == sent[rid] if rid in sent else media[:6] == b"GIF89a" and media not in sent.values()
        assert len({shown[rid] for rid in set(shown) - recorded}) == 1


def test_any_recording_is_kept_and_handed_out_with_its_type(tmp_path):
    with AskTellSession(tmp_path / "session", config()) as session:
        batch = session.ask()
        video = tmp_path / "rollout.MP4"
        video.write_bytes(b"\x00\x00\x00\x18ftypmp42")
        recordings = [None] * len(batch)
        recordings[0] = recordings[1] = video
        session.tell(batch.batch_id, execute(batch.to_json()), recordings=recordings)
        kept = session.store.rendering(batch.rollout_ids[0])
        assert kept == (tmp_path / "session" / "recordings" / f"rollout_{batch.rollout_ids[0]}.mp4", "video/mp4")
        assert kept[0].read_bytes() == video.read_bytes()
        assert session.store.rendering(batch.rollout_ids[2]) is None


# ---------------------------------------------------------------------- refused at the boundary
def snapshot(path):
    with RatingStore(path / STORE) as store:
        rows = store.snapshot()
    files = sorted(str(p.relative_to(path)) for p in path.rglob("*") if p.is_file() and p.name != ".lock")
    return rows, (path / CHECKPOINT).read_bytes(), files


def test_bad_calls_are_refused_before_anything_changes(tmp_path):
    good_file = gif(tmp_path / "ok.gif", 10)
    with AskTellSession(tmp_path / "s", config()) as session:
        with pytest.raises(SessionError, match="no batch is waiting for outcomes.*ask\\(\\) for one first"):
            session.tell(0, [[0.0] * 3] * 8)
        with pytest.raises(QueryClosedError, match="no question is"):
            session.answer(1, 0.5)
        batch = session.ask()
        n, good = len(batch), execute(batch.to_json())
        nan, inf = [row[:] for row in good], [row[:] for row in good]
        nan[2][1], inf[5][0] = math.nan, math.inf
        bad_tells = [
            ({"batch_id": 1}, SessionError, "batch 1 is not the one waiting for outcomes; batch 0 is"),
            ({"batch_id": "0"}, SessionError, "batch '0' is not the one waiting"),
            ({"outcomes": [row[:2] for row in good]}, ValueError, r"outcomes must be n x d = 8 x 3 .*got \(8, 2\)"),
            ({"outcomes": good[:-1]}, ValueError, r"outcomes must be n x d = 8 x 3 .*got \(7, 3\)"),
            ({"outcomes": good[0]}, ValueError, "outcomes must have 2 dimensions"),
            ({"outcomes": nan}, ValueError, r"outcomes must be finite; got nan at index \(2, 1\)"),
            ({"outcomes": inf}, ValueError, r"outcomes must be finite; got inf at index \(5, 0\)"),
            ({"outcomes": [["a"] * 3] * n}, ValueError, "outcomes must be a tensor of numbers"),
            ({"recordings": [good_file]}, ValueError, "recordings must be a list of 8 files"),
            ({"recordings": str(good_file)}, ValueError, "recordings must be a list of 8 files"),
            ({"recordings": [good_file] * 7 + [tmp_path / "gone.gif"]}, ValueError, r"recordings\[7\] must be a file"),
            ({"paths": torch.zeros(n - 1, 4, 2)}, ValueError, "paths must be n x T x k with n = 8"),
            ({"paths": torch.full((n, 4, 2), math.nan)}, ValueError, "paths must be finite"),
        ]
        before = snapshot(tmp_path / "s")
        for change, error, message in bad_tells:
            request = {"batch_id": 0, "outcomes": good, **change}
            with pytest.raises(error, match=message):
                session.tell(request.pop("batch_id"), request.pop("outcomes"), **request)
            assert snapshot(tmp_path / "s") == before, change
        with pytest.raises(ValueError, match="contexts must be n x context_dim = n x 1"):
            session.ask(contexts=[[0.0, 1.0]] * 3)
        with pytest.raises(ValueError, match="n must be an integer >= 2"):
            session.ask(1)
        assert snapshot(tmp_path / "s") == before

        progress = session.tell(0, good, recordings=[good_file] * n)
        q = progress.questions[0].query
        with pytest.raises(SessionError, match="batch 0 was told before with other outcomes"):
            session.tell(0, [[v + 1 for v in row] for row in good])
        assert session.tell(0, good).questions == progress.questions  # the same again (a lost reply): accepted
        before = snapshot(tmp_path / "s")
        bad_answers = [
            ((q.query_id, math.nan), ValueError, r"a rating must be a finite number; got nan \(skip"),
            ((q.query_id, math.inf), ValueError, "a rating must be a finite number; got inf"),
            ((q.query_id, True), ValueError, "a rating must be a finite number; got True"),
            ((q.query_id, "7"), ValueError, "a rating must be a finite number; got '7'"),
            ((999, 0.5), QueryClosedError, "there is no question 999"),
            (("1", 0.5), ValueError, "query_id must be an integer"),
        ]
        for args, error, message in bad_answers:
            with pytest.raises(error, match=message):
                session.answer(*args)
            assert snapshot(tmp_path / "s") == before, args
        with pytest.raises(SessionError, match="batch 0 was told and its questions are open"):
            session.ask()
        session.skip(q.query_id)
        with pytest.raises(QueryClosedError, match=f"question {q.query_id} is closed"):
            session.answer(q.query_id, 0.5)


def test_the_protocol_refuses_unknown_commands_and_keys(tmp_path):
    with AskTellSession(tmp_path, config()) as session:
        before = snapshot(tmp_path) if (tmp_path / CHECKPOINT).exists() else None
        cases = [
            ("fly", {}, "unknown command 'fly'; the commands are status, ask, tell, questions, answer"),
            ("ask", {"count": 3}, "ask: unknown key 'count'; the keys are 'n', 'contexts'"),
            ("tell", {"batch_id": 0}, "tell: the request lacks 'outcomes'"),
            ("answer", {"query_id": 1, "value": 1.0, "skip": True}, "either a value (a rating), a choice"),
            ("answer", {"query_id": 1, "skip": "yes"}, "skip must be true or false"),
            ("status", [], "the request must be a JSON object"),
        ]
        for command, request, message in cases:
            with pytest.raises(ValueError, match=re.escape(message)):
                handle(session, command, request)
        assert before is None and not (tmp_path / CHECKPOINT).exists()


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"colour": "red"}, "unknown configuration key 'colour'"),
        ({"loop": {"acquisition_fn": "ei"}}, "unknown loop key 'acquisition_fn'"),
        ({"loop": {"mode": "oracle"}}, "updates on the true reward, which a robot does not report"),
        ({"parameter_dim": 0}, "parameter_dim must be an integer >= 1; got 0"),
        (
            {"initial_weights": [[0.0, 0.0]] * 2},
            r"initial_weights must be parameter_dim x features = 3 x 2; got \(2, 2\)",
        ),
        ({"initial_covariance": [1.0, 1.0]}, "initial_covariance must be 3 variances or 3 x 3; got 2"),
        ({"initial_covariance": [1.0, -1.0, 1.0]}, "variances must be > 0"),
        ({"initial_covariance": [[1, 2, 0], [2, 1, 0], [0, 0, 1]]}, "symmetric positive definite"),
        ({"context_high": None}, "context_low and context_high come together"),
        ({"context_high": [-2.0]}, "context_low must be below context_high"),
        ({"context_features": "poly"}, r"context_features must be one of \('affine', 'given'\)"),
        ({"scale": [10, 0]}, r"scale must be \[low, high\] with low < high"),
        ({"loop": {"threshold": "high"}}, "a value of the wrong type"),
    ],
)
def test_a_bad_configuration_is_refused_naming_the_key(changes, message):
    data = {**CONFIG, **changes}
    data = {k: v for k, v in data.items() if v is not None or k not in ("context_high",)}
    with pytest.raises(ValueError, match=message):
        AskTellConfig.from_json(data)


def test_a_session_directory_is_bound_to_its_configuration_and_one_process(tmp_path):
    with AskTellSession(tmp_path, config()) as session:
        session.ask()
        with pytest.raises(RunDirectoryError, match="in use by process"):
            AskTellSession(tmp_path, config())
    with pytest.raises(RunDirectoryError, match=r"was started with seed=3; this run has seed=4"):
        AskTellSession(tmp_path, config(seed=4))
    with AskTellSession(tmp_path, config(iterations=5)) as session:  # more iterations: fine
        assert session.status().iterations == 5 and session.phase == "tell"
    with pytest.raises(RunDirectoryError, match="not an ask/tell session"):
        AskTellSession.open(tmp_path / "nothing")


# ---------------------------------------------------------------------- the command line and the example
def cli(argv, capsys, monkeypatch, stdin=""):
    from trainers.asktell import main

    monkeypatch.setattr(sys, "stdin", io.StringIO(stdin))
    status = main(argv)
    out, err = capsys.readouterr()
    return status, json.loads(out), err


def test_the_command_line_speaks_json_and_refuses_with_status_2(tmp_path, capsys, monkeypatch):
    d = str(tmp_path / "s")
    status, reply, _ = cli([d, "new", "-"], capsys, monkeypatch, json.dumps(CONFIG))
    assert status == 0 and reply["result"]["phase"] == "ask"
    status, reply, _ = cli([d, "new", "-"], capsys, monkeypatch, json.dumps(CONFIG))
    assert status == 2 and "holds a session already" in reply["error"]
    status, reply, _ = cli([d, "ask"], capsys, monkeypatch)
    batch = reply["result"]
    assert status == 0 and len(batch["parameters"]) == 8
    request = tmp_path / "tell.json"
    request.write_text(json.dumps({"batch_id": 7, "outcomes": execute(batch)}))
    status, reply, err = cli([d, "tell", str(request)], capsys, monkeypatch)
    assert status == 2 and not reply["ok"] and err == f"error: {reply['error']}\n"
    assert "batch 7 is not the one waiting for outcomes; batch 0 is" in reply["error"]
    request.write_text(json.dumps({"batch_id": 0, "outcomes": execute(batch)}))
    status, reply, _ = cli([d, "tell", str(request)], capsys, monkeypatch)
    assert status == 0 and reply["result"]["phase"] == "answer" and len(reply["result"]["questions"]) == 2
    q = reply["result"]["questions"][0]
    assert (
        q["acquisition_value"] is None and q["outcome"] == execute(batch)[batch["rollout_ids"].index(q["rollout_id"])]
    )
    status, reply, _ = cli(
        [d, "answer", "-"], capsys, monkeypatch, json.dumps({"query_id": q["query_id"], "skip": True})
    )
    assert status == 0 and len(reply["result"]["questions"]) == 1
    status, reply, _ = cli([d, "status"], capsys, monkeypatch)
    assert reply["result"]["queries"] == 2 and reply["result"]["ratings"] == 0
    with pytest.raises(SystemExit):
        cli([d, "tell"], capsys, monkeypatch)
    assert "tell needs a request" in capsys.readouterr().err


def test_the_example_robot_drives_a_session_from_its_own_process(tmp_path):
    session = tmp_path / "arm"
    example = [sys.executable, str(ROOT / "examples" / "robot_client.py"), str(session), "--rollouts", "6", "--record"]
    example += ["--feedback", "mixed"]  # the client answers ratings and comparisons
    done = subprocess.run([*example, "--iterations", "1"], cwd=tmp_path, env=ENV, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "iteration 0 of 1, ask" in done.stdout and "done: 1 updates" in done.stdout
    with AskTellSession.open(session) as s:
        assert s.phase == "done" and s.config.outcome_names == ["dx", "dy", "effort"]
        assert s.config.loop.feedback == "mixed"
        assert s.store.rendering(0)[1] == "image/gif" and s.store.path_of(0).shape == (20, 2)
        status = s.status()
        assert status.ratings >= 2 and status.comparisons >= 1, "the example's seed asks both kinds"
        assert status.ratings + status.comparisons == status.queries  # every question answered, none skipped
