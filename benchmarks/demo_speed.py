"""Where ``make demo``'s time goes, and what the refit rule of :class:`RewardGP` saves (issue 16).

Sections (run one or all):

- ``time``: the demo's run (``python -m trainers.active_reward seed=0``: the default
  configuration, 150 iterations x 30 rollouts, then the oracle) through the library's
  :func:`rewardgp.experiments.active.run`, once with every refit fitted from both starts
  (:data:`rewardgp.models.gp.EXHAUSTIVE_REFITS`, the rule before issue 16) and once with
  :data:`rewardgp.models.gp.REFIT_RULE`, interleaved, median of ``--repeats``. Process CPU
  time and wall time of the learner's part and the oracle's, and the learner's time by part
  (GP refits, REPS, query selection, checkpoints, rollout plots, the rating store, ...).
- ``gains``: what each refit gains, over the demo's configuration on ``--seeds`` seeds with
  both starts fitted every time: the gradient test ``n max|g|^2`` at the warm start, the warm
  fit's gain in log marginal likelihood (nats, all ratings), and how much better the fresh start
  ended. This is what :class:`~rewardgp.models.gp.RefitRule`'s threshold is read from.
- ``tables``: the active-reward rows (acquisitions and the lambda sweep of
  ``benchmarks/active_reward.py``, same seeds 5-9) under both rules, side by side by seed.

Results go to ``benchmarks/results/demo_speed.txt`` (and ``demo_speed_gains.txt``,
``demo_speed_tables.txt``, each with ``.json``).

Usage: ``python -m benchmarks.demo_speed --section all --repeats 3 --seeds 5 --workers 2``.
"""

from __future__ import annotations

import argparse
import itertools
import math
import os
import statistics
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from benchmarks._common import format_table, machine_text, oracle_runs, save, set_threads, summarise
from rewardgp.models import gp

RUNS = Path("runs/benchmarks/demo_speed")
#: The tables' task and where the oracles of benchmarks/active_reward.py are cached (shared with it).
TASK = "via_point"
ACTIVE_REWARD_RUNS = Path("runs/benchmarks/active_reward")
RULES = {"exhaustive": gp.EXHAUSTIVE_REFITS, "rule": gp.REFIT_RULE}


class Clock:
    """Process and wall seconds spent inside the wrapped callables, by part (outermost only)."""

    def __init__(self) -> None:
        self.cpu: dict[str, float] = {}
        self.wall: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self.enabled = True
        self._depth = 0

    def wrap(self, part: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            if self._depth or not self.enabled:  # a part inside another counts to the outer one
                return fn(*args, **kwargs)
            self._depth += 1
            cpu, wall = time.process_time(), time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self._depth -= 1
                self.cpu[part] = self.cpu.get(part, 0.0) + time.process_time() - cpu
                self.wall[part] = self.wall.get(part, 0.0) + time.perf_counter() - wall
                self.calls[part] = self.calls.get(part, 0) + 1

        return timed


#: The learner's parts: (label, module path, attribute path).
PARTS = [
    ("GP refits", "rewardgp.active", "ActiveRewardLearner._refit"),
    ("REPS update", "rewardgp.policy.reps", "EpisodicREPS.update"),
    ("query selection", "rewardgp.active", "select_query"),
    ("evaluation rollouts", "rewardgp.active", "ActiveRewardLearner.evaluate"),
    ("task rollouts", "rewardgp.active", "ActiveRewardLearner.propose"),
    ("checkpoint", "rewardgp.experiments.active", "atomic_save"),
    ("rollout plots", "rewardgp.tasks.via_point", "ViaPointTask.plot"),
    ("rollout plots", "rewardgp.logging.run", "RunLogger.figure"),
    ("rating store", "rewardgp.raters.store", "RatingStore.record_rollouts"),
    ("reward model file", "rewardgp.models.io", "save_reward_model"),
]


@contextmanager
def timed_parts(clock: Clock) -> Iterator[None]:
    """Wrap :data:`PARTS` (those that exist) with ``clock`` for the duration."""
    import importlib

    undo = []
    for part, module_name, path in PARTS:
        owner: Any = importlib.import_module(module_name)
        *outer, name = path.split(".")
        for attr in outer:
            owner = getattr(owner, attr, None)
        original = None if owner is None else vars(owner).get(name)
        if original is None:
            continue
        setattr(owner, name, clock.wrap(part, original))
        undo.append((owner, name, original))
    try:
        yield
    finally:
        for owner, name, original in reversed(undo):
            setattr(owner, name, original)


@contextmanager
def refit_rule(rule: gp.RefitRule) -> Iterator[None]:
    """Make ``rule`` the refit rule for the duration (:data:`rewardgp.models.gp.REFIT_RULE`)."""
    saved = gp.REFIT_RULE
    gp.REFIT_RULE = rule
    try:
        yield
    finally:
        gp.REFIT_RULE = saved


def demo_run(rule: gp.RefitRule, *, iterations: int) -> dict[str, Any]:
    """One demo run under ``rule``: times of the learner and the oracle, the learner by part."""
    import rewardgp.experiments.active as experiment

    clock = Clock()
    stages: list[tuple[float, float]] = []
    original = experiment.run_learner

    def run_learner(*args: Any, **kwargs: Any) -> Any:
        clock.enabled = not stages  # the parts of the learner's stage only, not the oracle's
        cpu, wall = time.process_time(), time.perf_counter()
        try:
            return original(*args, **kwargs)
        finally:
            stages.append((time.process_time() - cpu, time.perf_counter() - wall))

    with tempfile.TemporaryDirectory() as root, refit_rule(rule):
        config = experiment.ActiveExperiment(seed=0, iterations=iterations, run_dir=f"{root}/demo", progress=False)
        experiment.run_learner = run_learner
        try:
            with timed_parts(clock):
                result = experiment.run(config)
        finally:
            experiment.run_learner = original
    (learner_cpu, learner_wall), (oracle_cpu, oracle_wall) = stages
    return {
        "learner_cpu": learner_cpu,
        "learner_wall": learner_wall,
        "oracle_cpu": oracle_cpu,
        "oracle_wall": oracle_wall,
        "parts_cpu": clock.cpu,
        "parts_wall": clock.wall,
        "calls": clock.calls,
        "true_return": result.summary.true_return,
        "queries": result.summary.queries,
        "gap_closed": result.summary.gap_closed,
    }


def section_time(args: argparse.Namespace) -> None:
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name in RULES}
    loads = []
    for repeat in range(args.repeats):
        order = list(RULES) if repeat % 2 == 0 else list(reversed(RULES))
        for name in order:
            loads.append(os.getloadavg()[0])
            runs[name].append(demo_run(RULES[name], iterations=args.iterations))
            r = runs[name][-1]
            print(
                f"{name:11} learner {r['learner_cpu']:.1f} s cpu / {r['learner_wall']:.1f} s wall, oracle "
                f"{r['oracle_cpu']:.1f} / {r['oracle_wall']:.1f}, return {r['true_return']:.4f}, "
                f"{r['queries']} ratings",
                flush=True,
            )
    med = {
        name: {k: statistics.median(r[k] for r in rs) for k in rs[0] if not isinstance(rs[0][k], dict)}
        for name, rs in runs.items()
    }
    lines = [
        f"make demo's run (seed 0, {args.iterations} iterations x 30 rollouts, plots every 5), median of "
        f"{args.repeats}, rules interleaved; 1-min load at each run's start: {min(loads):.2f}-{max(loads):.2f}",
        f"{'refit rule':12} {'learner cpu s':>13} {'wall s':>7} {'oracle cpu s':>12} {'wall s':>7} "
        f"{'final return':>12} {'ratings':>7} {'gap closed':>10}",
    ]
    lines.append("-" * len(lines[-1]))
    for name, m in med.items():
        lines.append(
            f"{name:12} {m['learner_cpu']:>13.2f} {m['learner_wall']:>7.2f} {m['oracle_cpu']:>12.2f} "
            f"{m['oracle_wall']:>7.2f} {m['true_return']:>12.4f} {m['queries']:>7.0f} {m['gap_closed']:>10.4f}"
        )
    parts = list(dict.fromkeys(p for p, _, _ in PARTS))
    lines += [
        "",
        "the learner's time by part, median cpu s (wall s), calls",
        f"{'part':22} " + " ".join(f"{n:>22}" for n in RULES),
    ]
    for part in [*parts, "rest"]:
        cells = []
        for rs in runs.values():
            if part == "rest":
                cpu = statistics.median(r["learner_cpu"] - sum(r["parts_cpu"].values()) for r in rs)
                wall = statistics.median(r["learner_wall"] - sum(r["parts_wall"].values()) for r in rs)
                calls = ""
            else:
                cpu = statistics.median(r["parts_cpu"].get(part, 0.0) for r in rs)
                wall = statistics.median(r["parts_wall"].get(part, 0.0) for r in rs)
                calls = f" x{rs[0]['calls'].get(part, 0)}"
            cells.append(f"{cpu:7.2f} ({wall:6.2f}){calls:>6}")
        lines.append(f"{part:22} " + " ".join(f"{c:>22}" for c in cells))
    save("demo_speed", "\n".join(lines), {"rules": {k: repr(v) for k, v in RULES.items()}, "runs": runs})


def section_gains(args: argparse.Namespace) -> None:
    """Every refit of the demo's configuration on ``args.seeds`` seeds, both starts fitted."""
    from rewardgp.experiments.active import ActiveExperiment, run

    records: list[dict[str, Any]] = []
    original = gp.RewardGP.refit

    def probe(self: gp.RewardGP, outcomes: torch.Tensor, ratings: torch.Tensor, **_: Any) -> gp.RewardGP:
        warm = self.with_data(outcomes, ratings)
        n = warm.ratings.numel()
        test = n * warm.fit_gradient() ** 2
        start = warm.log_marginal_likelihood()
        fitted_warm = warm.fit()
        lw = fitted_warm.log_marginal_likelihood()
        fresh = self.new_like(outcomes, ratings).fit()
        lf = fresh.log_marginal_likelihood()
        records.append({"n": n, "test": test, "warm_gain": n * (lw - start), "fresh_over_warm": n * (lf - lw)})
        return fitted_warm if lw >= lf else fresh

    gp.RewardGP.refit = probe
    try:
        for threshold in args.thresholds:
            for seed in range(args.seed_offset, args.seed_offset + args.seeds):
                with tempfile.TemporaryDirectory() as root:
                    config = ActiveExperiment(
                        seed=seed,
                        threshold=threshold,
                        iterations=args.iterations,
                        run_dir=root,
                        progress=False,
                        oracle=False,
                        plot_every=0,
                    )
                    run(config)
                print(f"lambda {threshold}, seed {seed}: {len(records)} refits so far", flush=True)
    finally:
        gp.RewardGP.refit = original
    lines = [
        f"refits of the demo's configuration ({args.iterations} iterations), lambda in {args.thresholds}, seeds "
        f"{args.seed_offset}-{args.seed_offset + args.seeds - 1}, both starts fitted each time: {len(records)} refits",
        "warm gain: what the warm fit adds to the log marginal likelihood (nats, all ratings);",
        "fresh - warm: how much higher the fresh start ended (nats, all ratings)",
        "",
        f"{'n * max|g|^2 at the warm start':32} {'refits':>6} {'median warm gain':>16} {'max warm gain':>13}",
    ]
    bins = [0, 1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2, 1e-1, math.inf]
    for lo, hi in itertools.pairwise(bins):
        inside = [r["warm_gain"] for r in records if lo <= r["test"] < hi]
        if inside:
            lines.append(
                f"[{lo:.0e}, {hi:.0e}){'':14} {len(inside):>6} {statistics.median(inside):>16.2e} {max(inside):>13.2e}"
            )
    lines += ["", f"{'ratings n':10} {'refits':>6} {'fresh better by > 0.01 nats':>28} {'largest fresh - warm':>21}"]
    edges = [2, 5, 9, 17, 33, 65, 129, 257, 10**9]
    for lo, hi in itertools.pairwise(edges):
        inside = [r for r in records if lo <= r["n"] < hi]
        if inside:
            better = sum(r["fresh_over_warm"] > 0.01 for r in inside)
            worst = max(r["fresh_over_warm"] for r in inside)
            lines.append(f"{lo:>4}-{hi - 1:<5} {len(inside):>6} {better:>28} {worst:>21.2e}")
    save("demo_speed_gains", "\n".join(lines), {"records": records})


def rule_run(rule_name: str, job: dict[str, Any]) -> dict[str, Any]:
    """:func:`benchmarks._common.one_run` under the named rule (in a worker process too)."""
    from benchmarks._common import one_run

    gp.REFIT_RULE = RULES[rule_name]
    row = one_run(**job)
    return {**row, "name": f"{row['name']} [{rule_name}]"}


def section_tables(args: argparse.Namespace) -> None:
    from rewardgp.active import ActiveConfig

    base = ActiveConfig()
    seeds = list(range(args.seed_offset, args.seed_offset + args.seeds))
    variants = {name: {"acquisition": name} for name in ("pi", "ei", "ucb", "hedge", "epd")}
    variants |= {"random": {"mode": "random"}}
    variants |= {f"lambda={lam}": {"threshold": lam} for lam in args.lambdas}
    seeds_of = {label: seeds[: args.lambda_seeds] if label.startswith("lambda") else seeds for label in variants}
    jobs = []
    for label, change in variants.items():
        for seed in seeds_of[label]:
            for rule_name in RULES:
                job = {
                    "task": TASK,
                    "config": replace(base, **change),
                    "seed": seed,
                    "iterations": args.iterations,
                    "root": RUNS / rule_name,
                    "name": label,
                }
                jobs.append((rule_name, job))
    if args.workers <= 1:
        rows = [rule_run(*j) for j in jobs]
    else:
        from joblib import Parallel, delayed

        rows = Parallel(n_jobs=args.workers, verbose=5)(delayed(rule_run)(*j) for j in jobs)
    oracle = oracle_runs(TASK, base, seeds, args.iterations, args.workers, root=ACTIVE_REWARD_RUNS)
    table = summarise(rows, oracle)
    title = (
        f"active-reward rows under both refit rules: {args.iterations} iterations x 30 rollouts, seeds "
        f"{seeds[0]}-{seeds[-1]} (the lambda rows: the first {args.lambda_seeds}); the oracle of each seed"
    )
    lines = [format_table(table, title), "", "per seed: final true return/ratings, exhaustive | rule"]
    by = {(r["name"], r["seed"]): r for r in rows}
    for label in variants:
        cells = []
        for seed in seeds_of[label]:
            a, b = by[(f"{label} [exhaustive]", seed)], by[(f"{label} [rule]", seed)]
            cells.append(f"{a['final']:.3f}/{a['queries']} | {b['final']:.3f}/{b['queries']}")
        lines.append(f"{label:12} " + "   ".join(cells))
    save("demo_speed_tables", "\n".join(lines), {"table": table, "runs": rows})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--section", default="all", choices=["all", "time", "gains", "tables"])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--iterations", type=int, default=150)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--seed-offset", type=int, default=5)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--lambdas", type=float, nargs="+", default=[0.0, 0.5, 1.0, 2.0, 3.0], help="tables")
    parser.add_argument("--lambda-seeds", type=int, default=5, help="tables: seeds of the lambda rows")
    parser.add_argument("--thresholds", type=float, nargs="+", default=[1.5, 0.5], help="gains: the lambdas")
    args = parser.parse_args()
    set_threads(1)
    print(machine_text(), flush=True)
    for section in ["gains", "time", "tables"] if args.section == "all" else [args.section]:
        {"time": section_time, "gains": section_gains, "tables": section_tables}[section](args)


if __name__ == "__main__":
    main()
