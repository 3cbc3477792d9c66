"""Ratings, bounded ratings, comparisons and both (issue 14): what each kind of feedback buys.

For each task (:data:`TASKS`: the via-point task, as the papers ran it, and the grasp of the
medium box rated on the scale ``0 .. 10``) and each seed (:data:`SEEDS`, 100-104, on which
nothing was tuned), one run of the library's protocol (:func:`rewardgp.experiments.active.run`,
as ``python -m trainers.active_reward ...``) per setting (:data:`SETTINGS`), every one at the
loop's default configuration (UCB, lambda 1.5, costs 1 per question):

- ``ratings, gaussian``: ratings read as exact values, the papers' RewardGP (as before issue 14;
  still the default where the rater has no scale, as on the via-point task);
- ``ratings, bounded``: ratings read as clipped to the scale (grasp only: the via-point expert
  rates on no scale); the default, ``likelihood=auto``, where the scale is known;
- ``comparisons``: only comparisons (the grasp's initial questions compare random rollouts);
- ``mixed``: per question the kind of higher mutual information per unit effort (its ratings read
  by ``likelihood=auto``: bounded on the grasp's scale, Gaussian on the via-point task);
- ``ratings, update``: ratings (``likelihood=auto``) under ``lambda_rule=update``: asked only while
  the policy update could also resolve the answer, ``sigma_w / max(sigma_n, eta) > lambda``
  (:mod:`rewardgp.acquisition.selection`). Developed on via-point seeds 105-109, not on these.

Reported per setting: the gap to the oracle closed (mean, worst seed, and how many seeds end
below their initial policy), questions asked (ratings + comparisons), effort, and the questions
asked when 90 % of the gap was first closed (median over the seeds that reach it). The oracle
(REPS on the true reward, same seed) is run once per task and seed and shared by the settings.
The expert's noise is its default (7.5 % of the initial policy's spread), measured once per task.

Usage: ``python -m benchmarks.feedback_kinds [--tasks via_point grasp] [--settings ...]
[--seeds 100 101 ...] [--iterations N]``, one thread, one run at a time per process (processes
for other tasks or settings may run beside it; they share the oracles). Runs are cached under
``runs/benchmarks/feedback_kinds`` (a finished run is read back, a stopped one resumed); results
go to ``benchmarks/results/feedback_kinds.txt`` and ``.json``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path
from typing import Any

from benchmarks._common import machine_text, mean_se, save, set_threads

RUNS = Path("runs/benchmarks/feedback_kinds")
SEEDS = (100, 101, 102, 103, 104)
#: Per task: policy updates and the experiment's keys (the via-point task's are the papers' 150
#: updates; the grasp's the README's command).
TASKS: dict[str, dict[str, Any]] = {
    "via_point": {"iterations": 150, "keys": {"task": "via_point"}},
    "grasp": {"iterations": 30, "keys": {"task": "grasp", "object": "box_medium", "rater_scale": [0.0, 10.0]}},
}
#: Per setting: the experiment's keys, and whether it needs the rater's scale.
SETTINGS: dict[str, dict[str, Any]] = {
    "ratings, gaussian": {"keys": {"feedback": "ratings", "likelihood": "gaussian"}, "scale": False},
    "ratings, bounded": {"keys": {"feedback": "ratings", "likelihood": "bounded"}, "scale": True},
    "comparisons": {"keys": {"feedback": "comparisons"}, "scale": False},
    "mixed": {"keys": {"feedback": "mixed", "likelihood": "auto"}, "scale": False},
    "ratings, update": {"keys": {"feedback": "ratings", "likelihood": "auto", "lambda_rule": "update"}, "scale": False},
}


def expert_noise(task: str) -> float:
    """The programmed expert's default noise on ``task`` (measured once, passed to every run)."""
    from rewardgp.experiments.active import ActiveExperiment
    from rewardgp.experiments.registry import make_task
    from rewardgp.raters.expert import DEFAULT_NOISE_FRACTION, initial_reward_spread

    config = ActiveExperiment(**TASKS[task]["keys"], run_dir=str(RUNS / "noise"))
    return DEFAULT_NOISE_FRACTION * initial_reward_spread(make_task(config))[1]


def _slug(name: str) -> str:
    return name.replace(", ", "_").replace(" ", "_")


def one_run(task: str, setting: str | None, seed: int, *, iterations: int, noise: float) -> dict[str, Any]:
    """One learner (``setting``) or the oracle (``setting=None``) for one seed, cached in its run directory."""
    from rewardgp.experiments.active import ActiveExperiment, run
    from rewardgp.experiments.rundir import RunDirectoryError

    run_dir = RUNS / task / ("oracle" if setting is None else _slug(setting)) / f"seed{seed}"
    if (run_dir / "result.json").exists():
        saved = json.loads((run_dir / "result.json").read_text())
        if saved["iterations"] == iterations:
            return saved
    keys = {**TASKS[task]["keys"], **({"mode": "oracle"} if setting is None else SETTINGS[setting]["keys"])}
    config = ActiveExperiment(
        **keys,
        seed=seed,
        iterations=iterations,
        rater_noise=noise,
        run_dir=str(run_dir),
        resume=(run_dir / "checkpoint.pt").exists(),
        oracle=False,
        plot_every=0,
        progress=False,
    )
    start, cpu = time.perf_counter(), time.process_time()
    try:
        result = run(config)
    except RunDirectoryError:
        if setting is not None:
            raise
        # Another process of this benchmark runs this oracle now: take its result when it is there.
        while not (run_dir / "result.json").exists():
            time.sleep(20)
        return json.loads((run_dir / "result.json").read_text())
    summary = result.summary
    row = {
        "task": task,
        "setting": setting or "oracle",
        "seed": seed,
        "iterations": summary.iterations,
        "initial": summary.initial_true_return,
        "final": summary.true_return,
        "queries": summary.queries,
        "rating_queries": summary.rating_queries,
        "comparison_queries": summary.comparison_queries,
        "effort": summary.effort,
        "likelihood": summary.likelihood,
        "seconds": time.perf_counter() - start,
        "cpu_seconds": time.process_time() - cpu,
        "history": [{k: h[k] for k in ("iteration", "queries", "effort", "true_return")} for h in result.history],
    }
    (run_dir / "result.json").write_text(json.dumps(row))
    return row


def closed(row: dict[str, Any], oracle: dict[str, Any], fraction: float | None = None) -> Any:
    """The gap closed at the end (``fraction=None``), or the questions asked when ``fraction`` of it
    was first closed (``None``: never)."""
    from rewardgp.experiments.active import ratings_to_close

    initial, target = row["initial"], oracle["final"]
    if fraction is None:
        return (row["final"] - initial) / (target - initial)
    return ratings_to_close(row["history"], initial=initial, target=target, fraction=fraction)


def iteration_to(row: dict[str, Any], oracle: dict[str, Any], fraction: float) -> int | None:
    """The policy update (counted from 1) after which ``fraction`` of the gap was first closed (``None``: never)."""
    initial, gap = row["initial"], oracle["final"] - row["initial"]
    return next((h["iteration"] + 1 for h in row["history"] if h["true_return"] - initial >= fraction * gap), None)


def summarise(rows: list[dict[str, Any]], oracles: dict[int, dict[str, Any]]) -> dict[str, Any]:
    """One setting's table row from its seeds' rows."""
    gaps = [closed(r, oracles[r["seed"]]) for r in rows]
    to_90 = [closed(r, oracles[r["seed"]], 0.9) for r in rows]
    reached = [q for q in to_90 if q is not None]
    updates = [u for u in (iteration_to(r, oracles[r["seed"]], 0.9) for r in rows) if u is not None]
    final, final_se = mean_se([r["final"] for r in rows])
    return {
        "task": rows[0]["task"],
        "setting": rows[0]["setting"],
        "likelihood": rows[0]["likelihood"],
        "seeds": [r["seed"] for r in rows],
        "gap_closed": gaps,
        "gap_closed_mean": statistics.fmean(gaps),
        "gap_closed_min": min(gaps),
        "worst_seed": rows[gaps.index(min(gaps))]["seed"],
        "below_initial": sum(g < 0 for g in gaps),
        "final_mean": final,
        "final_se": final_se,
        "queries_mean": statistics.fmean(r["queries"] for r in rows),
        "rating_queries_mean": statistics.fmean(r["rating_queries"] for r in rows),
        "comparison_queries_mean": statistics.fmean(r["comparison_queries"] for r in rows),
        "effort_mean": statistics.fmean(r["effort"] for r in rows),
        "queries_to_90": to_90,
        "queries_to_90_median": statistics.median(reached) if reached else None,
        "queries_to_90_mean": statistics.fmean(reached) if reached else None,
        "reached_90": f"{len(reached)}/{len(rows)}",
        "updates_to_90": updates,
        "updates_to_90_median": statistics.median(updates) if updates else None,
        "seconds_per_seed": statistics.fmean(r["seconds"] for r in rows),
        "cpu_seconds_per_seed": statistics.fmean(r["cpu_seconds"] for r in rows),
    }


def format_table(table: list[dict[str, Any]], oracles: dict[str, dict[int, dict[str, Any]]]) -> str:
    head = (
        f"{'task':10} {'setting':18} {'gap closed':>10} {'worst (seed)':>13} {'<init':>5} {'questions':>9} "
        f"{'(r + c)':>11} {'effort':>7} {'to 90%':>6} {'reached':>7} {'updates':>7} {'s/seed':>7} {'cpu s':>7}"
    )
    lines = [
        "Feedback kinds (issue 14): default loop (UCB, lambda 1.5, costs 1 per question), seeds "
        + ", ".join(str(s) for s in SEEDS)
        + " (untuned); gap closed = (final - initial) / (oracle - initial), the oracle REPS on the true reward, same seed;",
        "'<init': seeds ending below their initial policy; '(r + c)': ratings + comparisons asked;"
        " 'to 90%': questions when 90 % of the gap was first closed (median over the seeds reaching it);"
        " 'updates': policy updates until then (median; the oracle's in the last lines)",
        head,
        "-" * len(head),
    ]
    for t in table:
        q90 = "-" if t["queries_to_90_median"] is None else f"{t['queries_to_90_median']:.0f}"
        u90 = "-" if t["updates_to_90_median"] is None else f"{t['updates_to_90_median']:.0f}"
        rc = f"{t['rating_queries_mean']:.1f} + {t['comparison_queries_mean']:.1f}"
        lines.append(
            f"{t['task']:10} {t['setting']:18} {t['gap_closed_mean']:>10.3f} "
            f"{t['gap_closed_min']:>7.3f} ({t['worst_seed']}) {t['below_initial']:>5} {t['queries_mean']:>9.1f} "
            f"{rc:>11} {t['effort_mean']:>7.1f} {q90:>6} {t['reached_90']:>7} {u90:>7} {t['seconds_per_seed']:>7.0f} "
            f"{t['cpu_seconds_per_seed']:>7.0f}"
        )
    for task, by_seed in oracles.items():
        rows = list(by_seed.values())
        updates = [u for u in (iteration_to(r, r, 0.9) for r in rows) if u is not None]
        lines.append(
            f"{task}: initial {statistics.fmean(r['initial'] for r in rows):.3f}, oracle "
            f"{statistics.fmean(r['final'] for r in rows):.3f} (means over the seeds); the oracle closes 90 % of its"
            f" own gap after {statistics.median(updates) if updates else '-'} updates (median)"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    parser.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    parser.add_argument("--seeds", nargs="+", type=int, default=list(SEEDS))
    parser.add_argument("--iterations", type=int, default=None, help="override every task's policy updates")
    parser.add_argument("--stem", default="feedback_kinds", help="results/STEM.txt and .json")
    args = parser.parse_args(argv)
    set_threads(1)
    machine = machine_text()
    start = time.perf_counter()
    table, payload, oracles = [], {"runs": []}, {}
    for task in args.tasks:
        iterations = args.iterations or TASKS[task]["iterations"]
        noise = expert_noise(task)
        settings = [s for s in args.settings if not SETTINGS[s]["scale"] or "rater_scale" in TASKS[task]["keys"]]
        oracles[task] = {}
        rows: dict[str, list[dict[str, Any]]] = {s: [] for s in settings}
        for seed in args.seeds:  # seeds outermost: the settings of a seed run side by side
            oracles[task][seed] = one_run(task, None, seed, iterations=iterations, noise=noise)
            for setting in settings:
                row = one_run(task, setting, seed, iterations=iterations, noise=noise)
                rows[setting].append(row)
                print(
                    f"{task} {setting} seed {seed}: gap {closed(row, oracles[task][seed]):.3f}, "
                    f"{row['queries']} questions, {row['seconds']:.0f} s",
                    flush=True,
                )
        for setting in settings:
            table.append(summarise(rows[setting], oracles[task]))
            payload["runs"] += rows[setting]
        payload["runs"] += list(oracles[task].values())
    total = sum(r["seconds"] for r in payload["runs"])
    text = format_table(table, oracles) + (
        f"\nruns' wall time {total:.0f} s in all (s/seed and cpu s per run: wall and process time, one thread,"
        f" up to four benchmark processes beside other work on two shared cores); this invocation"
        f" {time.perf_counter() - start:.0f} s (finished runs are read back)"
    )
    payload["table"] = table
    save(args.stem, text, payload, machine=machine)


if __name__ == "__main__":
    main()
