"""A robot's own process driving active reward learning through ``python -m trainers.asktell``.

This script stands for the code that runs on or next to a robot (a ROS node, a lab script):
it never imports rewardgp. It talks to an ask/tell session in a directory through the
session's command line, in JSON, and executes what it is asked on a simulated robot:

- ``ask``: the session gives a batch of contexts (targets to reach) and parameters (the
  policy's movement parameters, here the arm's final joint angles).
- The robot executes each rollout and measures its outcome features: the hand's offset from
  the target (x, y) and the effort (squared joint travel). With ``--record`` it also films
  each rollout (an animated GIF, which the web rater shows).
- ``tell``: the outcomes (and the joint trajectories, and the recordings) go back.
- ``answer``: for each question the session asks, a programmed rater answers by the true
  cost, which the learner never sees, with a little noise: how good one rollout was (a rating),
  or, with ``--feedback comparisons`` or ``mixed``, which of two rollouts was better (a
  comparison: ``"first"``, the left one, ``"second"`` or ``"equal"``).

The policy update happens in the session when the last question of an iteration is answered.
Stop the script (or the session's process) at any time: run it again with the same session
directory and it continues where it stopped, the same batch, the same questions.

    .venv/bin/python examples/robot_client.py runs/asktell/arm                 # one long-lived session process
    .venv/bin/python examples/robot_client.py runs/asktell/arm --transport commands   # a process per command
    .venv/bin/python examples/robot_client.py runs/asktell/arm --iterations 20 --record
    .venv/bin/python examples/robot_client.py runs/asktell/arm_mixed --feedback mixed   # ratings and comparisons

Transports: ``serve`` starts ``python -m trainers.asktell SESSION_DIR serve CONFIG`` once and
writes one JSON request per line to it (what a ROS bridge would do); ``commands`` runs
``python -m trainers.asktell SESSION_DIR COMMAND REQUEST`` for every step, the request in a
file (what a shell or lab script would do; each call starts Python and torch, a few seconds).
"""

from __future__ import annotations

import argparse
import json
import math
import random
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
LINKS = (1.0, 1.0)  # a planar two-link arm, 1 m links, shoulder at the origin
TARGET_BOX = ((0.6, 0.6), (1.4, 1.4))  # the contexts: targets drawn in this box
STEPS = 20  # samples of each recorded joint trajectory


# ---------------------------------------------------------------------- the simulated robot
def hand(q1: float, q2: float) -> tuple[float, float]:
    """Where the hand is at joint angles ``(q1, q2)`` (rad)."""
    return (
        LINKS[0] * math.cos(q1) + LINKS[1] * math.cos(q1 + q2),
        LINKS[0] * math.sin(q1) + LINKS[1] * math.sin(q1 + q2),
    )


def execute(target: list[float], parameters: list[float]) -> tuple[list[float], list[list[float]]]:
    """Move from the zero posture to the final joint angles ``parameters``; measure the outcome.

    Returns:
        ``(outcome, trajectory)``: the outcome features ``(dx, dy, effort)`` and the
        ``STEPS x 2`` joint angles along the way.
    """
    q1, q2 = parameters
    trajectory = [[q1 * t / (STEPS - 1), q2 * t / (STEPS - 1)] for t in range(STEPS)]
    x, y = hand(q1, q2)
    return [x - target[0], y - target[1], q1 * q1 + q2 * q2], trajectory


def true_cost(outcome: list[float]) -> float:
    """What the person cares about (the learner never sees it): reach the target, with little effort."""
    dx, dy, effort = outcome
    return dx * dx + dy * dy + 0.02 * effort


def record(path: Path, trajectory: list[list[float]], target: list[float]) -> Path:
    """Film one rollout: an animated GIF of the arm moving (needs Pillow)."""
    from PIL import Image, ImageDraw

    size, scale = 160, 60.0

    def pixel(x: float, y: float) -> tuple[float, float]:
        return size / 2 + scale * x * 0.6, size - 10 - scale * y * 0.6

    frames = []
    for q1, q2 in [*trajectory[::2], trajectory[-1]]:
        image = Image.new("RGB", (size, size), "white")
        draw = ImageDraw.Draw(image)
        elbow = (LINKS[0] * math.cos(q1), LINKS[0] * math.sin(q1))
        draw.line([pixel(0, 0), pixel(*elbow), pixel(*hand(q1, q2))], fill="black", width=3)
        tx, ty = pixel(*target)
        draw.ellipse([tx - 4, ty - 4, tx + 4, ty + 4], fill="red")
        frames.append(image)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=60, loop=0)
    return path


def rate(outcome: list[float], *, query_id: int, seed: int) -> float:
    """A programmed rater: minus the true cost, with noise; the same question gets the same answer."""
    noise = random.Random(f"{seed}:{query_id}").gauss(0.0, 0.02)
    return -true_cost(outcome) + noise


EQUAL_BAND = 0.01  # true costs closer than this (after the noise) are "about equal"


def compare(first: list[float], second: list[float], *, query_id: int, seed: int) -> str:
    """The same rater comparing two rollouts: ``"first"`` (left), ``"second"`` (right) or ``"equal"``."""
    noise = random.Random(f"{seed}:{query_id}").gauss(0.0, 0.02)
    gap = true_cost(second) - true_cost(first) + noise  # > 0: the first costs less
    return "equal" if abs(gap) < EQUAL_BAND else ("first" if gap > 0 else "second")


def answer(question: dict[str, Any], *, seed: int) -> dict[str, Any]:
    """The ``answer`` request for an open question: a ``value`` for a rating, a ``choice`` for a comparison."""
    query_id = question["query_id"]
    if question["question"] == "comparison":  # both rollouts' outcomes (and recordings) come with it
        return {
            "query_id": query_id,
            "choice": compare(question["outcome"], question["second_outcome"], query_id=query_id, seed=seed),
        }
    return {"query_id": query_id, "value": rate(question["outcome"], query_id=query_id, seed=seed)}


# ---------------------------------------------------------------------- talking to the session
class SessionRefused(RuntimeError):
    """The session refused a request (nothing was changed there); the message says why."""


class Serve:
    """One ``python -m trainers.asktell SESSION_DIR serve CONFIG`` process, a JSON request per line."""

    def __init__(self, session_dir: str, config_file: Path) -> None:
        command = [sys.executable, "-m", "trainers.asktell", session_dir, "serve", str(config_file)]
        self.process = subprocess.Popen(command, cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self.status = self._read()  # the first line: where the session stands

    def _read(self) -> Any:
        line = self.process.stdout.readline()
        if not line:
            raise SessionRefused(f"the session process ended (exit status {self.process.wait()})")
        reply = json.loads(line)
        if not reply["ok"]:
            raise SessionRefused(reply["error"])
        return reply["result"]

    def call(self, command: str, **request: Any) -> Any:
        self.process.stdin.write(json.dumps({"command": command, **request}) + "\n")
        self.process.stdin.flush()
        return self._read()

    def close(self) -> None:
        self.process.stdin.close()
        self.process.wait()


class Commands:
    """``python -m trainers.asktell SESSION_DIR COMMAND REQUEST.json``, a process per call."""

    def __init__(self, session_dir: str, config_file: Path) -> None:
        self.session_dir = session_dir
        try:
            self.status = self.call("status")
        except SessionRefused:  # no session there yet
            self.status = self._run("new", json.loads(config_file.read_text()))

    def _run(self, command: str, request: dict[str, Any] | None) -> Any:
        with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
            json.dump(request or {}, f)
        args = [sys.executable, "-m", "trainers.asktell", self.session_dir, command]
        args += [] if request is None else [f.name]
        done = subprocess.run(args, cwd=ROOT, capture_output=True, text=True)
        Path(f.name).unlink()
        reply = json.loads(done.stdout)
        if not reply["ok"]:
            raise SessionRefused(reply["error"])
        return reply["result"]

    def call(self, command: str, **request: Any) -> Any:
        return self._run(command, request if command not in ("status", "questions") else None)

    def close(self) -> None:
        pass


def session_config(*, iterations: int, rollouts: int, seed: int, feedback: str = "ratings") -> dict[str, Any]:
    """The session: 2-d targets, 2 joint angles, 3 outcome features; the arm starts bent, exploring.
    ``feedback``: what the person is asked, ``ratings``, ``comparisons`` or ``mixed`` (the loop picks)."""
    return {
        "context_dim": 2,
        "parameter_dim": 2,
        "outcome_dim": 3,
        "initial_weights": [[0.3, 0.0, 0.0], [1.2, 0.0, 0.0]],  # q = W0 (1, target): a fixed bent posture
        "initial_covariance": [0.15, 0.15],
        "context_low": list(TARGET_BOX[0]),
        "context_high": list(TARGET_BOX[1]),
        "outcome_names": ["dx", "dy", "effort"],
        "seed": seed,
        "iterations": iterations,
        "loop": {
            "rollouts_per_iteration": rollouts,
            "threshold": 1.0,
            "max_queries_per_iteration": 3,
            "feedback": feedback,
        },
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("session_dir", help="the session directory (continued if it exists)")
    parser.add_argument("--iterations", type=int, default=10, help="policy updates (default 10)")
    parser.add_argument("--rollouts", type=int, default=12, help="rollouts per batch (default 12)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--transport", choices=("serve", "commands"), default="serve")
    parser.add_argument("--record", action="store_true", help="film each rollout (GIF, needs Pillow)")
    parser.add_argument(
        "--feedback", choices=("ratings", "comparisons", "mixed"), default="ratings", help="what the person is asked"
    )
    args = parser.parse_args(argv)

    work = Path(tempfile.mkdtemp(prefix="robot_client_"))
    config_file = work / "config.json"
    config_file.write_text(
        json.dumps(
            session_config(iterations=args.iterations, rollouts=args.rollouts, seed=args.seed, feedback=args.feedback)
        )
    )
    session = (Serve if args.transport == "serve" else Commands)(args.session_dir, config_file)
    try:
        status = session.status
        phase, questions = status["phase"], status["questions"]
        print(f"session {args.session_dir}: iteration {status['iteration']} of {status['iterations']}, {phase}")
        while phase != "done":
            if phase == "answer":  # the loop waits on these questions: answer the first
                progress = session.call("answer", **answer(questions[0], seed=args.seed))
            else:  # "ask" or "tell": a batch asked before and not told comes again, the same
                batch = session.call("ask")
                outcomes, paths, recordings = [], [], []
                for i, (target, parameters) in enumerate(zip(batch["contexts"], batch["parameters"], strict=True)):
                    outcome, trajectory = execute(target, parameters)
                    outcomes.append(outcome)
                    paths.append(trajectory)
                    if args.record:
                        recordings.append(str(record(work / f"batch{batch['batch_id']}_{i}.gif", trajectory, target)))
                cost = sum(true_cost(o) for o in outcomes) / len(outcomes)
                print(f"batch {batch['batch_id']}: {len(outcomes)} rollouts executed, mean true cost {cost:.4f}")
                request = {"batch_id": batch["batch_id"], "outcomes": outcomes, "paths": paths}
                progress = session.call("tell", **request, **({"recordings": recordings} if args.record else {}))
            phase, questions = progress["phase"], progress["questions"]
            if progress["update"] is not None:
                u = progress["update"]
                print(f"  policy update {u['iteration']}: {u['queries']} questions so far, stopped: {u['stop_reason']}")
        final = session.call("status")
        print(
            f"done: {final['iteration']} updates, {final['queries']} questions, {final['ratings']} ratings, "
            f"{final['comparisons']} comparisons"
        )
    finally:
        session.close()


if __name__ == "__main__":
    main()
