"""MaxEnt IRL's EVD against the weight ``l2`` of its Gaussian prior, on the worlds, demonstrations
and transfer worlds of ``benchmarks/irl_evd.py`` (the same seeds), ``l2 = 0`` read from that
benchmark's results at the commit before the prior (``--baseline``).

What set :data:`rewardgp.irl.maxent.DEFAULT_L2`: without a prior the likelihood of a few
demonstrations leaves directions free that L-BFGS follows to its iteration budget; the table
shows which prior weights lower the EVD at every number of demonstrations on both worlds.

Usage: ``python -m benchmarks.irl_maxent_l2 [--env objectworld highway] [--l2 0.1 0.3 1 3]
[--seeds 8] [--report-only]``. Points go to ``benchmarks/results/irl_maxent_l2.json`` (a stopped
run resumes) and the table to ``irl_maxent_l2.txt``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import time
from pathlib import Path

import torch

from benchmarks._common import machine_info, results_machine, set_threads
from rewardgp.experiments.irl import build_world
from rewardgp.irl.demonstrations import sample_demonstrations
from rewardgp.irl.maxent import maxent_irl
from rewardgp.irl.metrics import expected_value_difference
from rewardgp.irl.soft_vi import soft_value_iteration

RESULTS = Path(__file__).parent / "results"
COUNTS = {"objectworld": [4, 8, 16, 32, 64, 128], "highway": [2, 4, 8, 16, 32]}
#: The last commit whose irl_evd results were fitted without a prior (``l2 = 0``).
BASELINE = "a313dd6"


def point(env: str, demos: int, seed: int, l2s: list[float]) -> list[dict]:
    """The protocol of ``rewardgp.experiments.irl.run_protocol`` with MaxEnt at each ``l2``."""
    g = torch.Generator().manual_seed(seed)

    def world():
        return build_world(env, 32, generator=g, determinism=0.7, discount=0.9)

    train = world()
    expert = soft_value_iteration(train.mdp, train.reward).policy
    length = 8 if env == "objectworld" else 32
    demonstrations = sample_demonstrations(train.mdp, expert, num_trajectories=demos, horizon=length, generator=g)
    transfers = [world() for _ in range(4)]
    rows = []
    for l2 in l2s:
        start, start_process = time.perf_counter(), time.process_time()
        result = maxent_irl(train.mdp, train.features, demonstrations, l2=l2, progress=False)
        seconds, process = time.perf_counter() - start, time.process_time() - start_process
        evd_train = float(expected_value_difference(train.mdp, train.reward, result.reward))
        evd_transfer = statistics.mean(
            float(expected_value_difference(w.mdp, w.reward, result.reward_for(w.features))) for w in transfers
        )
        rows.append(
            {"env": env, "demos": demos, "seed": seed, "l2": l2, "evd_train": evd_train,
             "evd_transfer": evd_transfer, "seconds": seconds, "process_seconds": process,
             "iterations": result.optimization.iterations}
        )  # fmt: skip
    return rows


def baseline(env: str) -> list[dict]:
    text = subprocess.run(
        ["git", "show", f"{BASELINE}:benchmarks/results/irl_evd_{env}.json"],
        capture_output=True, text=True, check=True, cwd=Path(__file__).parent,
    ).stdout  # fmt: skip
    return [p for p in json.loads(text) if p["method"] == "maxent"]


def table(points: list[dict], env: str, l2s: list[float]) -> list[str]:
    base = baseline(env)
    head = " | ".join(["l2 = 0 (before)"] + [f"l2 = {l2:g}" for l2 in l2s])
    lines = [f"{env}: mean EVD train / transfer over seeds", f"demos | seeds | {head} | median cpu s at each l2"]
    for demos in COUNTS[env]:
        cells, cpu = [], []
        zero = [p for p in base if p["demos"] == demos]
        seeds = 0
        for rows in [zero] + [
            [p for p in points if p["env"] == env and p["demos"] == demos and p["l2"] == l2] for l2 in l2s
        ]:
            if not rows:
                cells.append("-")
                continue
            cells.append(f"{statistics.mean(p['evd_train'] for p in rows):.2f} / "
                         f"{statistics.mean(p['evd_transfer'] for p in rows):.2f}")  # fmt: skip
            if rows is not zero:
                seeds = len(rows)
                cpu.append(f"{statistics.median(p['process_seconds'] for p in rows):.2f}")
        lines.append(f"{demos} | {seeds} | " + " | ".join(cells) + " | " + " ".join(cpu))
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", nargs="+", default=["objectworld", "highway"], choices=list(COUNTS))
    parser.add_argument("--l2", type=float, nargs="+", default=[0.1, 0.3, 1.0, 3.0])
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument("--report-only", action="store_true")
    parser.add_argument("--note", default="", help="a line on how the points were measured, written under the machine")
    args = parser.parse_args()
    set_threads(1)
    path = RESULTS / "irl_maxent_l2.json"
    points = json.loads(path.read_text()) if path.exists() else []
    machine = results_machine(path.with_suffix(".txt"), redrawn=args.report_only)
    print(machine)
    if not args.report_only:
        for env in args.env:
            for demos in COUNTS[env]:
                for seed in range(args.seeds):
                    todo = [l2 for l2 in args.l2 if not any(
                        p["env"] == env and p["demos"] == demos and p["seed"] == seed and p["l2"] == l2 for p in points
                    )]  # fmt: skip
                    if todo:
                        points += point(env, demos, seed, todo)
                        path.write_text(json.dumps(points, indent=1) + "\n")
                        print(f"  {env} demos {demos} seed {seed} done", flush=True)
    lines = [machine, *([args.note] if args.note else [])]
    for env in args.env:
        lines += [*table(points, env, args.l2), ""]
    lines.append(f"load average at the end (1, 5, 15 min): {machine_info()['load_average']}")
    text = "\n".join(lines)
    print(text)
    path.with_suffix(".txt").write_text(text + "\n")


if __name__ == "__main__":
    main()
