"""Gymnasium environments as tasks (issue 15, item 2): active reward learning against the oracle.

For each environment (:data:`ENVS`: gymnasium's MuJoCo Reacher-v5, and InvertedPendulum-v5 with
a 200-step horizon) and each seed (0-4, untuned), one run of the library's protocol
(:func:`rewardgp.experiments.active.run`, as ``python -m trainers.active_reward task=gym
env_id=...``): the loop's default configuration (UCB, lambda 1.5, the programmed expert rating
the environment's return with its default noise) and the oracle of the same seed (REPS on the
environment's return, no ratings). Reported per environment: the initial, final and oracle
returns, the gap to the oracle closed (mean and worst seed), the ratings asked, the ratings
until 95 % of the gap, and the wall time of a seed (learner and oracle).

The expert's noise is its default, 7.5 % of the initial policy's spread of returns over 5000
rollouts (:func:`rewardgp.raters.expert.initial_reward_spread`), measured once per environment
here and passed to every run (each run would otherwise measure the same number again).

Usage: ``python -m benchmarks.gym_tasks [--seeds 5] [--envs Reacher-v5 InvertedPendulum-v5]``,
one thread, one run at a time. Runs are cached under ``runs/benchmarks/gym_tasks`` (a finished
run is read back, a stopped one resumed); results go to ``benchmarks/results/gym_tasks.txt`` and
``.json``.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path
from typing import Any

from benchmarks._common import RESULTS, machine_text, mean_se, save, set_threads

RUNS = Path("runs/benchmarks/gym_tasks")
#: Per environment: policy updates and the task's options (the environment's defaults otherwise,
#: :data:`rewardgp.tasks.gym.ENV_DEFAULTS`). InvertedPendulum's own horizon is 1000 steps (40 s);
#: 200 keep a balanced episode's cost a fifth of that.
ENVS: dict[str, dict[str, Any]] = {
    "Reacher-v5": {"iterations": 40, "task_options": {}},
    "InvertedPendulum-v5": {"iterations": 30, "task_options": {"horizon": 200}},
}


def expert_noise(env_id: str, task_options: dict[str, Any]) -> tuple[float, float, float]:
    """``(initial mean, initial std, default noise)`` of the programmed expert on ``env_id``."""
    from rewardgp.raters.expert import DEFAULT_NOISE_FRACTION, initial_reward_spread
    from rewardgp.tasks.gym import GymTask

    task = GymTask(env_id, **task_options)
    mean, std = initial_reward_spread(task)
    task.close()
    return mean, std, DEFAULT_NOISE_FRACTION * std


def one_seed(env_id: str, seed: int, *, iterations: int, task_options: dict[str, Any], noise: float) -> dict[str, Any]:
    """The learner and its oracle for one seed (cached in its run directory)."""
    from rewardgp.experiments.active import ActiveExperiment, run

    run_dir = RUNS / env_id / f"seed{seed}"
    config = ActiveExperiment(
        task="gym",
        env_id=env_id,
        task_options=dict(task_options),
        seed=seed,
        iterations=iterations,
        rater_noise=noise,
        run_dir=str(run_dir),
        resume=(run_dir / "checkpoint.pt").exists(),
        oracle=True,
        plot_every=0,
        progress=False,
    )
    start = time.perf_counter()
    result = run(config)
    summary = result.summary
    return {
        "env_id": env_id,
        "seed": seed,
        "iterations": summary.iterations,
        "initial": summary.initial_true_return,
        "final": summary.true_return,
        "oracle": summary.oracle_true_return,
        "gap_closed": summary.gap_closed,
        "queries": summary.queries,
        "ratings_to_95": summary.ratings_to_95,
        "seconds": time.perf_counter() - start,
        "history": result.history,
        "oracle_run": {"history": result.oracle_history},
    }


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """One environment's table row from its seeds' rows."""
    gaps = [r["gap_closed"] for r in rows]
    reached = [r["ratings_to_95"] for r in rows if r["ratings_to_95"] is not None]
    final, final_se = mean_se([r["final"] for r in rows])
    return {
        "env_id": rows[0]["env_id"],
        "iterations": rows[0]["iterations"],
        "seeds": len(rows),
        "initial_mean": statistics.fmean(r["initial"] for r in rows),
        "final_mean": final,
        "final_se": final_se,
        "oracle_mean": statistics.fmean(r["oracle"] for r in rows),
        "gap_closed_mean": statistics.fmean(gaps),
        "gap_closed_min": min(gaps),
        "worst_seed": rows[gaps.index(min(gaps))]["seed"],
        "queries_mean": statistics.fmean(r["queries"] for r in rows),
        "queries_max": max(r["queries"] for r in rows),
        "ratings_to_95_median": statistics.median(reached) if reached else None,
        "reached_95": f"{len(reached)}/{len(rows)}",
        "seconds_per_seed": statistics.fmean(r["seconds"] for r in rows),
    }


def format_table(table: list[dict[str, Any]], *, total_seconds: float) -> str:
    head = (
        f"{'environment':20} {'iters':>5} {'seeds':>5} {'initial':>9} {'final':>18} {'oracle':>9} "
        f"{'gap closed':>10} {'worst (seed)':>12} {'ratings':>7} {'max':>4} {'to 95%':>6} {'reached':>7} {'s/seed':>7}"
    )
    lines = [
        "Active reward learning on gymnasium environments (task=gym): UCB, lambda 1.5, default loop and expert noise;",
        "gap closed = (final - initial) / (oracle - initial), the oracle being REPS on the environment's return, same seed",
        head,
        "-" * len(head),
    ]
    for t in table:
        r95 = "-" if t["ratings_to_95_median"] is None else f"{t['ratings_to_95_median']:.0f}"
        worst = f"{t['gap_closed_min']:.3f} ({t['worst_seed']})"
        lines.append(
            f"{t['env_id']:20} {t['iterations']:>5} {t['seeds']:>5} {t['initial_mean']:>9.3f} "
            f"{t['final_mean']:>9.3f} ± {t['final_se']:<6.3f} {t['oracle_mean']:>9.3f} {t['gap_closed_mean']:>10.3f} "
            f"{worst:>12} {t['queries_mean']:>7.1f} {t['queries_max']:>4} {r95:>6} {t['reached_95']:>7} "
            f"{t['seconds_per_seed']:>7.1f}"
        )
    lines.append(
        f"total wall time {total_seconds:.0f} s (noise measurement, runs and oracles; one thread, one run at a time)"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=5, help="seeds 0 .. N-1")
    parser.add_argument("--envs", nargs="+", default=list(ENVS), choices=list(ENVS))
    args = parser.parse_args(argv)
    set_threads(1)
    machine = machine_text()
    print(machine)
    start = time.perf_counter()
    table, rows, noise = [], [], {}
    for env_id in args.envs:
        spec = ENVS[env_id]
        mean, std, noise[env_id] = expert_noise(env_id, spec["task_options"])
        print(f"{env_id}: initial return {mean:.3f} ± {std:.3f}, expert noise {noise[env_id]:.4f}", flush=True)
        env_rows = []
        for seed in range(args.seeds):
            row = one_seed(
                env_id, seed, iterations=spec["iterations"], task_options=spec["task_options"], noise=noise[env_id]
            )
            print(
                f"  seed {seed}: gap closed {row['gap_closed']:.3f}, {row['queries']} ratings, {row['seconds']:.1f} s",
                flush=True,
            )
            env_rows.append(row)
        rows += env_rows
        table.append(summarise(env_rows))
    text = format_table(table, total_seconds=time.perf_counter() - start)
    payload = {
        "machine": machine,
        "envs": {e: ENVS[e] for e in args.envs},
        "noise": noise,
        "table": table,
        "runs": rows,
    }
    save("gym_tasks", text, payload, machine=machine)
    print(f"written: {RESULTS / 'gym_tasks.txt'} and .json")


if __name__ == "__main__":
    main()
