"""Continuous IOC on the paper's tasks (Levine and Koltun 2012, section 7; issues 5 and 17).

Every point is run on the benchmark seeds :data:`SEEDS` (100, 101, ...), on which nothing was
tuned: the fixes of issue 17 were developed on seeds 0-7. Each run is the library's protocol
(:func:`rewardgp.experiments.ioc.run_protocol`) with its defaults; the test starts and every
evaluation depend only on the task and the seed (:mod:`rewardgp._seeds`), so the linear and the
GP reward of one seed are scored on the same test starts against the same true-optimal paths.

Sections (``--section``; all by default):

- ``plane``: 16 and 32 locally optimal examples (``--counts`` for others, ``--global`` adds
  globally optimal ones, ``--maxent`` the discretised MaxEnt baseline), linear and GP reward.
- ``noise``: 16 locally optimal plane examples with Gaussian control noise (``--noise``, 0.05
  by default) added; the protocol's default likelihood (both rewards assume that noise, given,
  not estimated, refit at the denoised examples, and the linear reward's weights get a prior:
  ``IOCExperiment.likelihood_noise`` and ``denoise_rounds``).
- ``arm``: 2 to 8 links, 16 locally optimal examples of 32 steps (``--arm-seeds`` seeds).
- ``driving``: each style from 16 globally optimal examples (``--driving-seeds`` seeds, 16 test
  scenes); the learned driver's speed, lane changes and distances next to the true style's.

Reward losses are relative: ``sum(loss) / |sum(optimal return)|`` from the random test starts
(32; driving 16), 0 is perfect. The tables give, per point, the mean over seeds, its standard
error and the worst seed. Results go to ``benchmarks/results/ioc.json`` (each run as it
finishes; a rerun skips what is there), the tables to ``ioc.txt``, the figure to ``ioc.png``.

Usage: ``python -m benchmarks.ioc [--section plane noise arm driving] [--seeds 8] [--methods linear gp]``
(several processes may share the JSON, e.g. one per section; ``--report-only`` redraws the
figure and tables from it).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import time
from pathlib import Path
from typing import Any

from benchmarks._common import mean_se, results_machine, set_threads
from rewardgp._seeds import ioc_test_stream, ioc_train_eval_stream, stream
from rewardgp.experiments.ioc import IOCExperiment, run_protocol
from rewardgp.irl.ioc import StageReward
from rewardgp.irl.maxent import discretized_maxent
from rewardgp.irl.trajopt import demonstrations, reward_loss
from rewardgp.tasks.plane import Plane

RESULTS = Path(__file__).parent / "results"
JSON = RESULTS / "ioc.json"
#: The benchmark seeds (nothing was tuned on them; development used 0-7).
SEEDS = tuple(range(100, 108))
COUNTS = (16, 32)
LINKS = (2, 3, 4, 5, 6, 7, 8)
STYLES = ("aggressive", "evasive", "tailgating")
#: Issue 17's targets: (section, case) -> {method: (statistic, bound)}.
TARGETS = {
    ("plane", "local d16"): {"linear": ("worst", 0.05), "gp": ("worst", 0.10)},
    ("plane", "local d32"): {"linear": ("worst", 0.05), "gp": ("worst", 0.05)},
    ("noise", "noise 0.05"): {"linear": ("mean", 0.10), "gp": ("mean", 0.30)},
    **{("driving", style): {"linear": ("worst", 0.10), "gp": ("worst", 0.10)} for style in STYLES},
    **{("arm", f"links {n}"): {"linear": ("worst", 0.07), "gp": ("worst", 0.15)} for n in LINKS},
}


def load() -> list[dict]:
    return json.loads(JSON.read_text()) if JSON.exists() else []


def save(rows: list[dict]) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    JSON.write_text(json.dumps(rows, indent=1, default=float) + "\n")


def record(rows: list[dict], row: dict) -> None:
    """Add ``row`` to the JSON as it is on disk now (several benchmark processes may share it)."""
    rows[:] = [r for r in load() if r["key"] != row["key"]] + [row]
    save(rows)


def case_of(section: str, cfg: IOCExperiment) -> str:
    if section == "plane":
        return f"{cfg.optimal} d{cfg.demos}"
    if section == "noise":
        return f"noise {cfg.noise}"
    if section == "arm":
        return f"links {cfg.links}"
    return cfg.style


def ioc_row(section: str, cfg: IOCExperiment) -> dict:
    out = run_protocol(cfg)
    s = out.summary
    row = {
        "key": key_of(section, cfg.reward, cfg),
        "section": section,
        "case": case_of(section, cfg),
        "method": cfg.reward,
        **{k: s[k] for k in ("task", "optimal", "demos", "noise", "seed", "fit_seconds", "iterations", "converged")},
        "likelihood_noise": s["likelihood_noise"],
        "links": cfg.links,
        "style": cfg.style,
        "loss_train": s["reward_loss_train"],
        "loss_test": s["reward_loss_test"],
        "relative_train": s["relative_loss_train"],
        "relative_test": s["relative_loss_test"],
        "optimal_return_test": s["optimal_true_return_test"],
    }
    if "behaviour" in s:
        row["behaviour"] = s["behaviour"]
    return row


def key_of(section: str, method: str, cfg: IOCExperiment) -> str:
    return f"{section}/{case_of(section, cfg)}/{method}/s{cfg.seed}"


def maxent_row(optimal: str, demos_count: int, seed: int) -> dict:
    """MaxEnt on the discretised plane with the IOC runs' examples and test starts."""
    task = Plane()
    demos = demonstrations(task, demos_count, optimal=optimal, restarts=8, generator=stream(seed))
    result = discretized_maxent(task.discretize(cells=30, action_cells=7), task, demos)
    w = result.weights
    F = task.grid**2
    learned = StageReward(lambda z: task.state_features(z) @ w[:F], lambda u: task.control_features(u) @ w[F:])
    test_generator = ioc_test_stream(seed)
    test_starts = task.sample_starts(32, generator=test_generator)
    train = reward_loss(task, learned, demos.starts, restarts=8, generator=ioc_train_eval_stream(seed))
    test = reward_loss(task, learned, test_starts, restarts=8, generator=test_generator)
    return {
        "key": f"plane/{optimal} d{demos_count}/maxent/s{seed}",
        "section": "plane",
        "case": f"{optimal} d{demos_count}",
        "method": "maxent",
        "task": "plane",
        "optimal": optimal,
        "demos": demos_count,
        "noise": 0.0,
        "seed": seed,
        "fit_seconds": result.seconds,
        "loss_train": train.loss,
        "loss_test": test.loss,
        "relative_train": train.relative,
        "relative_test": test.relative,
        "optimal_return_test": float(test.optimal_return.mean()),
    }


def line(row: dict) -> str:
    return (
        f"{row['section']:>7} {row['case']:>12} {row['method']:>6} seed={row['seed']} loss train "
        f"{row['loss_train']:8.3f} ({row['relative_train']:6.3f}) test {row['loss_test']:8.3f} "
        f"({row['relative_test']:6.3f}) fit {row['fit_seconds']:7.1f} s"
    )


def plan(args: argparse.Namespace) -> list[tuple[str, dict[str, Any]]]:
    """The runs, interleaved seed by seed so that a stopped benchmark has every point's first seeds."""
    seeds = [s for s in SEEDS[: args.seeds] if args.only_seeds is None or s in args.only_seeds]
    jobs: list[tuple[str, dict[str, Any]]] = []
    methods = [m for m in ("linear", "gp") if m in args.methods]
    for i, seed in enumerate(seeds):
        if "plane" in args.section:
            for optimal in ("local", "global") if args.global_ else ("local",):
                for n in args.counts:
                    for reward in methods:
                        jobs.append(("plane", {"reward": reward, "demos": n, "optimal": optimal, "seed": seed}))
                    if args.maxent:
                        jobs.append(("maxent", {"optimal": optimal, "demos": n, "seed": seed}))
        if "noise" in args.section:
            for noise in args.noise:
                for reward in methods:
                    fields = {"reward": reward, "demos": 16, "noise": noise}
                    jobs.append(("noise", {**fields, "seed": seed}))
        if "arm" in args.section and i < args.arm_seeds:
            for links in LINKS:
                for reward in methods:
                    jobs.append(("arm", {"task": "arm", "reward": reward, "links": links, "demos": 16, "seed": seed}))
        if "driving" in args.section and i < args.driving_seeds:
            for style in STYLES:
                for reward in methods:
                    fields = {"task": "driving", "reward": reward, "style": style, "optimal": "global"}
                    jobs.append(("driving", {**fields, "demos": 16, "test_starts": 16, "seed": seed}))
    return jobs


def run_jobs(jobs: list[tuple[str, dict[str, Any]]], rows: list[dict]) -> None:
    for section, fields in jobs:
        done = {r["key"] for r in load()}  # another process may have run it meanwhile
        if section == "maxent":
            key = f"plane/{fields['optimal']} d{fields['demos']}/maxent/s{fields['seed']}"
            if key not in done:
                row = maxent_row(fields["optimal"], fields["demos"], fields["seed"])
                record(rows, row)
                print(line(row), flush=True)
            continue
        cfg = IOCExperiment(progress=False, **fields)
        if key_of(section, cfg.reward, cfg) in done:
            continue
        row = ioc_row(section, cfg)
        record(rows, row)
        print(line(row), flush=True)


def statistics_of(rows: list[dict]) -> dict[tuple[str, str, str], dict[str, float]]:
    """Per (section, case, method): mean, standard error and worst (largest) relative test loss."""
    groups: dict[tuple[str, str, str], list[float]] = {}
    for r in rows:
        if math.isfinite(r["relative_test"]):
            groups.setdefault((r["section"], r["case"], r["method"]), []).append(r["relative_test"])
    out = {}
    for k, values in groups.items():
        m, se = mean_se(values)
        out[k] = {"mean": m, "se": se, "worst": max(values), "n": len(values)}
    return out


def cell(stats: dict[str, float] | None) -> str:
    if stats is None:
        return "-"
    se = "" if math.isnan(stats["se"]) else f" +- {stats['se']:.3f}"
    return f"{stats['mean']:.3f}{se} (worst {stats['worst']:.3f}, n={stats['n']})"


def summarise(rows: list[dict]) -> None:
    stats = statistics_of(rows)
    for section in ("plane", "noise", "arm", "driving"):
        cases = sorted({k[1] for k in stats if k[0] == section}, key=_case_order)
        if not cases:
            continue
        methods = [m for m in ("linear", "gp", "maxent") if any((section, c, m) in stats for c in cases)]
        print(f"\n{section}: relative test reward loss, mean +- standard error over seeds (worst seed, seeds)")
        for case in cases:
            parts = []
            for method in methods:
                s = stats.get((section, case, method))
                target = TARGETS.get((section, case), {}).get(method)
                verdict = ""
                if target is not None and s is not None:
                    statistic, bound = target
                    met = s[statistic] <= bound
                    verdict = f" [{statistic} <= {bound}: {'met' if met else 'MISSED'}]"
                parts.append(f"{method} {cell(s)}{verdict}")
            print(f"  {case:>12}: " + "; ".join(parts))
    arm = [r for r in rows if r["section"] == "arm"]
    if arm:
        print("\narm: fit seconds (mean over seeds)")
        for links in LINKS:
            cells = []
            for method in ("linear", "gp"):
                sel = [r["fit_seconds"] for r in arm if r["method"] == method and r["links"] == links]
                cells.append(f"{method} {sum(sel) / len(sel):6.1f} s" if sel else f"{method} -")
            print(f"  links={links}  " + "   ".join(cells))
    driving = [r for r in rows if r["section"] == "driving"]
    if driving:
        print("\ndriving: behaviour from the test scenes (true-style driver -> learned), per seed")
        for r in sorted(driving, key=lambda r: (STYLES.index(r["style"]), r["method"], r["seed"])):
            b = r["behaviour"]
            parts = [
                f"{k} {b['true'][k]:.2f} -> {b['learned'][k]:.2f}"
                for k in ("speed", "lane_changes", "nearest", "gap_ahead")
            ]
            print(
                f"  {r['style']:>10} {r['method']:>6} seed {r['seed']}: relative loss {r['relative_test']:.3f}; "
                + "; ".join(parts)
            )


def _case_order(case: str) -> tuple[Any, ...]:
    parts = case.split()
    numbers = [float(p.lstrip("d")) for p in parts if p.lstrip("d").replace(".", "", 1).isdigit()]
    if case in STYLES:
        return (STYLES.index(case),)
    return (parts[0], *numbers)


def figure(rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stats = statistics_of(rows)
    panels = [s for s in ("plane", "noise", "arm", "driving") if any(k[0] == s for k in stats)]
    if not panels:
        return
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.8), constrained_layout=True, squeeze=False)
    colours = {"linear": "C0", "gp": "C1", "maxent": "C2"}
    for ax, section in zip(axes[0], panels, strict=True):
        cases = sorted({k[1] for k in stats if k[0] == section}, key=_case_order)
        for j, method in enumerate(("linear", "gp", "maxent")):
            xs = [i for i, c in enumerate(cases) if (section, c, method) in stats]
            if not xs:
                continue
            means = [stats[(section, cases[i], method)]["mean"] for i in xs]
            worst = [stats[(section, cases[i], method)]["worst"] for i in xs]
            shift = [x + 0.12 * (j - 1) for x in xs]
            ax.plot(shift, means, "o", color=colours[method], label=f"{method} mean")
            ax.plot(shift, worst, "v", color=colours[method], alpha=0.5, label=f"{method} worst seed")
        ax.set_xticks(range(len(cases)))
        ax.set_xticklabels(cases, rotation=30, fontsize=7)
        ax.axhline(0, color="grey", lw=0.5)
        ax.set_title(section)
        ax.set_ylabel("relative test reward loss")
        ax.legend(fontsize=6)
    fig.savefig(RESULTS / "ioc.png", dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--section", nargs="+", default=["plane", "noise", "arm", "driving"])
    parser.add_argument("--seeds", type=int, default=len(SEEDS), help=f"the first N of {SEEDS}")
    parser.add_argument("--counts", type=int, nargs="+", default=list(COUNTS))
    parser.add_argument("--global", dest="global_", action="store_true", help="also globally optimal examples")
    parser.add_argument("--maxent", action="store_true", help="also MaxEnt on the discretised plane")
    parser.add_argument("--noise", type=float, nargs="+", default=[0.05])
    parser.add_argument("--arm-seeds", type=int, default=1)
    parser.add_argument("--driving-seeds", type=int, default=1)
    parser.add_argument("--methods", nargs="+", default=["linear", "gp"])
    parser.add_argument("--only-seeds", type=int, nargs="+", help="of those, only these (to split a run)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--report-only", action="store_true")
    args = parser.parse_args()
    set_threads(args.threads)
    machine = results_machine(RESULTS / "ioc.txt", redrawn=args.report_only)
    print(machine, flush=True)
    rows = load()
    started, cpu = time.perf_counter(), time.process_time()
    if not args.report_only:
        run_jobs(plan(args), rows)
    with contextlib.redirect_stdout(io.StringIO()) as tables:
        summarise(rows)
    print(tables.getvalue(), end="")
    (RESULTS / "ioc.txt").write_text(f"{machine}\n" + tables.getvalue().lstrip("\n"))
    figure(rows)
    if not args.report_only:
        print(
            f"\n(threads={args.threads}; {time.perf_counter() - started:.0f} s wall, "
            f"{time.process_time() - cpu:.0f} s CPU)"
        )


if __name__ == "__main__":
    main()
