"""A run killed with SIGKILL at random moments, resumed each time, ends as an uninterrupted one.

The run (the toy task, a stateful noisy rater, the oracle) goes in child processes; the test
kills each with SIGKILL, once deterministically just after a rating was committed and
before the next checkpoint (the moment a checkpoint alone would lose it), then at random
moments, and resumes it with ``resume=True`` until it finishes. Then: the store holds the same
questions and answers as an uninterrupted run's; every answer committed before a kill is
still there; no question whose answer had been committed was asked again; and
``summary.json`` (and ``history.json``) equal the uninterrupted run's.
"""

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from _toy import NoisyRater, ToyTask, run_toy

from rewardgp.active import ActiveConfig
from rewardgp.experiments.active import CHECKPOINT, STORE
from rewardgp.raters.store import RatingStore

TESTS = Path(__file__).resolve().parent
SEED, ITERATIONS = 3, 5
CONFIG = {"rollouts_per_iteration": 10, "eval_rollouts": 20, "threshold": 0.5, "max_queries_per_iteration": 3}

CHILD = r"""
import json, os, signal, sys
sys.path.insert(0, sys.argv[1])
import torch
torch.set_num_threads(1)
from _toy import NoisyRater, ToyTask, run_toy
from rewardgp.active import ActiveConfig

run_dir, log, kill_unsaved, config, seed, iterations = sys.argv[2], sys.argv[3], sys.argv[4] == "1", json.loads(sys.argv[5]), int(sys.argv[6]), int(sys.argv[7])
checkpoint = os.path.join(run_dir, "checkpoint.pt")


def checkpoint_version():
    try:
        st = os.stat(checkpoint)
        return (st.st_mtime_ns, st.st_size, st.st_ino)
    except FileNotFoundError:
        return None


class LoggingRater(NoisyRater):
    # Writes down every question it is asked (fsync) before answering it.
    called, last = False, None

    def rate(self, rollouts):
        now = checkpoint_version()
        if kill_unsaved and self.called and now == self.last:
            # The previous answer is committed, the checkpoint has not moved since: die here.
            os.kill(os.getpid(), signal.SIGKILL)
        self.called, self.last = True, now
        with open(log, "a") as f:
            f.write(json.dumps(rollouts.outcomes.tolist()) + "\n")
            f.flush()
            os.fsync(f.fileno())
        return super().rate(rollouts)


task = ToyTask()
os.makedirs(run_dir, exist_ok=True)  # every start resumes, the first one too
print("ready", flush=True)
run_toy(task, LoggingRater(task), ActiveConfig(**config), seed=seed, iterations=iterations,
               run_dir=run_dir, resume=True, progress=False, plot_every=0)
print("done", flush=True)
"""


def answered(store_path):
    """``{rollout_id: value}`` of the answers committed so far (a fresh connection, as after a crash)."""
    with RatingStore(store_path) as store:
        return {r.rollout_id: r.value for r in store.ratings()}


def checkpointed_ratings(run_dir):
    path = run_dir / CHECKPOINT
    return len(torch.load(path, weights_only=False)["learner"]["ratings"]) if path.exists() else 0


def test_sigkill_at_random_moments_loses_nothing_and_asks_nothing_twice(tmp_path):
    # The uninterrupted run (in this process: the same code, one thread, the same numbers).
    task = ToyTask()
    start = time.perf_counter()
    run_toy(
        task,
        NoisyRater(task),
        ActiveConfig(**CONFIG),
        seed=SEED,
        iterations=ITERATIONS,
        run_dir=tmp_path / "straight",
        progress=False,
        plot_every=0,
    )
    duration = time.perf_counter() - start
    with RatingStore(tmp_path / "straight" / STORE) as store:
        reference = [(r.rollout_id, r.iteration, r.kind, r.value) for r in store.ratings()]
    assert len(reference) > 2 + ITERATIONS  # a run that asks questions in most iterations

    run_dir = tmp_path / "killed"
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    rng = random.Random(0)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    logs, snapshots, ahead = [], [], []

    def child(kill_unsaved):
        log = tmp_path / f"asked_{len(logs)}.jsonl"
        logs.append(log)
        args = [sys.executable, str(script), str(TESTS), str(run_dir), str(log), "1" if kill_unsaved else "0"]
        args += [json.dumps(CONFIG), str(SEED), str(ITERATIONS)]
        return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)

    def after_kill(proc):
        proc.wait(timeout=60)
        assert proc.returncode == -signal.SIGKILL, proc.stderr.read()
        committed = answered(run_dir / STORE)
        snapshots.append(committed)
        ahead.append(len(committed) > checkpointed_ratings(run_dir))

    # 1. Deterministic: die right after a committed rating, before the next checkpoint.
    proc = child(kill_unsaved=True)
    after_kill(proc)
    assert ahead[-1], "the forced kill must come between a committed rating and the next checkpoint"
    # 2. Random moments while the run computes (after its imports).
    finished = False
    for _ in range(3):
        proc = child(kill_unsaved=False)
        assert proc.stdout.readline().strip() == "ready", proc.stderr.read()
        time.sleep(rng.uniform(0.0, 0.5 * duration))  # each resumed child has less left to do
        if proc.poll() is not None:  # it finished first
            assert proc.returncode == 0, proc.stderr.read()
            finished = True
            break
        proc.send_signal(signal.SIGKILL)
        if proc.wait(timeout=60) == 0:  # it finished just before the signal
            finished = True
            break
        after_kill(proc)
    # 3. Resume to the end.
    if not finished:
        proc = child(kill_unsaved=False)
        out, err = proc.communicate(timeout=300)
        assert proc.returncode == 0 and "done" in out, err

    with RatingStore(run_dir / STORE) as store:
        final = [(r.rollout_id, r.iteration, r.kind, r.value) for r in store.ratings()]
        assert not store.queries(status="open")
        by_outcome = {tuple(r.outcome): r.rollout_id for r in store.ratings()}
    # The same questions, in the same order, with the same answers as the uninterrupted run.
    assert final == reference
    # No committed answer was lost by any kill.
    values = {rid: value for rid, _, _, value in final}
    for committed in snapshots:
        assert all(values[rid] == value for rid, value in committed.items())
    # No question was asked again once its answer was committed.
    for p, log in enumerate(logs[1:], 1):
        lines = log.read_text().splitlines() if log.exists() else []  # killed before it asked anything
        asked = [by_outcome[tuple(o)] for line in lines for o in json.loads(line)]
        assert not set(asked) & set(snapshots[p - 1]), f"process {p} re-asked an answered question"
    # The summary (and the whole history) equal the uninterrupted run's.
    straight = json.loads((tmp_path / "straight" / "summary.json").read_text())
    assert json.loads((run_dir / "summary.json").read_text()) == straight
    assert (run_dir / "history.json").read_text() == (tmp_path / "straight" / "history.json").read_text()
    print(
        f"reference run {duration:.1f} s; kills: {len(snapshots)}, of them between a committed rating and its "
        f"checkpoint: {sum(ahead)}; children: {len(logs)}"
    )


def test_a_fresh_run_refuses_a_directory_that_holds_ratings(tmp_path):
    """Ratings but no checkpoint yet (killed in the first iteration): only ``resume=true`` continues."""
    task = ToyTask()
    with RatingStore(tmp_path / STORE) as store:
        store.record_rollouts(task.execute(torch.zeros(1, 1, dtype=torch.float64), torch.zeros(1, 3, dtype=torch.float64)),
                              rollout_ids=[0], iteration=0)  # fmt: skip
    with pytest.raises(ValueError, match="already holds a run; pass resume=true"):
        run_toy(task, NoisyRater(task), ActiveConfig(**CONFIG), seed=0, iterations=1, run_dir=tmp_path,
                       resume=False, progress=False, oracle=False, plot_every=0)  # fmt: skip
