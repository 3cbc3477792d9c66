"""EVD against the number of demonstrations, MaxEnt IRL vs GPIRL, in training and in transfer
(Levine et al. 2011, Fig. 3 and 5; the protocol of the toolkit's ``NIPS11_Tests/``).

Each point runs the IRL protocol (``rewardgp.experiments.irl.run_protocol``, which the trainer runs too): a random world per
seed, demonstrations from the soft-optimal policy of its true reward (8 steps on objectworld,
32 on highway), the learner, the EVD of the greedy policy for the learned reward in the
training world and, averaged, in 4 new random worlds read off their features. What the paper
found, and what this checks: GPIRL's EVD falls towards zero as demonstrations grow while
MaxEnt's stays high, in training and in transfer, because the true reward is not linear in
the features.

Usage: ``python -m benchmarks.irl_evd [--env objectworld] [--counts 4 8 16 32 64 128]
[--seeds 8] [--size 32] [--report-only]``. Results go to ``benchmarks/results/irl_evd_<env>.{json,txt,png}``;
points already in the JSON are kept (``--fresh`` to start over), so a stopped run resumes.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from benchmarks._common import machine_info, results_machine, set_threads
from rewardgp.experiments.irl import IRLExperiment, run_protocol

RESULTS = Path(__file__).parent / "results"


def run_points(env: str, size: int, counts: list[int], seeds: dict[int, int], path: Path) -> list[dict]:
    points = json.loads(path.read_text()) if path.exists() else []
    done = {(p["method"], p["demos"], p["seed"]) for p in points}
    for demos in counts:
        for seed in range(seeds[demos]):
            for method in ("maxent", "gpirl"):
                if (method, demos, seed) in done:
                    continue
                cfg = IRLExperiment(method=method, env=env, size=size, demos=demos, seed=seed, progress=False)
                summary = run_protocol(cfg).summary
                keys = ("method", "demos", "seed", "evd_train", "evd_transfer", "fit_seconds", "fit_process_seconds")
                point = {k: summary[k] for k in keys}
                points.append(point)
                path.write_text(json.dumps(points, indent=1) + "\n")
                print(
                    f"  {env} {method:>6} demos {demos:>3} seed {seed}: EVD train {point['evd_train']:7.3f}, "
                    f"transfer {point['evd_transfer']:7.3f}, fit {point['fit_seconds']:6.1f} s",
                    flush=True,
                )
    return points


def table(points: list[dict], counts: list[int]) -> list[str]:
    lines = [
        f"{'demos':>5} {'seeds':>5} {'MaxEnt train':>13} {'GPIRL train':>12} {'MaxEnt transfer':>16} "
        f"{'GPIRL transfer':>15} {'MaxEnt s':>9} {'GPIRL s':>8} {'MaxEnt cpu':>10} {'GPIRL cpu':>9}"
    ]
    lines.append("-" * len(lines[0]))
    for demos in counts:
        cell = {}
        for method in ("maxent", "gpirl"):
            rows = [p for p in points if p["method"] == method and p["demos"] == demos]
            cell[method] = rows
        if not cell["maxent"] or not cell["gpirl"]:
            continue

        def stat(method: str, key: str, cell: dict = cell) -> str:
            values = [p[key] for p in cell[method]]
            spread = statistics.stdev(values) / len(values) ** 0.5 if len(values) > 1 else 0.0
            return f"{statistics.mean(values):.2f}+-{spread:.2f}"

        def secs(method: str, key: str = "fit_seconds", cell: dict = cell) -> str:
            values = [p[key] for p in cell[method] if key in p]
            return f"{statistics.median(values):.1f}" if values else "-"

        lines.append(
            f"{demos:>5} {len(cell['gpirl']):>5} {stat('maxent', 'evd_train'):>13} {stat('gpirl', 'evd_train'):>12} "
            f"{stat('maxent', 'evd_transfer'):>16} {stat('gpirl', 'evd_transfer'):>15} {secs('maxent'):>9} "
            f"{secs('gpirl'):>8} {secs('maxent', 'fit_process_seconds'):>10} {secs('gpirl', 'fit_process_seconds'):>9}"
        )
    return lines


def figure(points: list[dict], counts: list[int], env: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, key, title in ((axes[0], "evd_train", "training world"), (axes[1], "evd_transfer", "transfer worlds")):
        for method, colour in (("maxent", "tab:blue"), ("gpirl", "tab:red")):
            xs, means, errs = [], [], []
            for demos in counts:
                values = [p[key] for p in points if p["method"] == method and p["demos"] == demos]
                if values:
                    xs.append(demos)
                    means.append(statistics.mean(values))
                    errs.append(statistics.stdev(values) / len(values) ** 0.5 if len(values) > 1 else 0.0)
            ax.errorbar(
                xs, means, yerr=errs, marker="o", color=colour, label="MaxEnt" if method == "maxent" else "GPIRL"
            )
        ax.set_xscale("log", base=2)
        ax.set_xlabel("demonstrations")
        ax.set_title(f"{env}: {title}")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("expected value difference")
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="objectworld", choices=["objectworld", "highway"])
    parser.add_argument("--size", type=int, default=32)
    parser.add_argument("--counts", type=int, nargs="+", default=None)
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument("--small-seeds", type=int, default=None, help="seeds for the two smallest counts")
    parser.add_argument("--fresh", action="store_true")
    parser.add_argument("--report-only", action="store_true", help="tabulate and plot the JSON, fit nothing")
    args = parser.parse_args()
    set_threads(1)
    counts = args.counts or ([4, 8, 16, 32, 64, 128] if args.env == "objectworld" else [2, 4, 8, 16, 32, 64])
    seeds = {c: args.seeds for c in counts}
    if args.small_seeds is not None:
        for c in sorted(counts)[:2]:
            seeds[c] = args.small_seeds
    RESULTS.mkdir(exist_ok=True)
    stem = RESULTS / f"irl_evd_{args.env}"
    json_path = stem.with_suffix(".json")
    if args.fresh and json_path.exists():
        json_path.unlink()
    machine = results_machine(stem.with_suffix(".txt"), redrawn=args.report_only)
    print(machine)
    print(f"EVD vs demonstrations on {args.env} (size {args.size}), seeds per count {seeds}")
    if args.report_only:
        points = json.loads(json_path.read_text())
    else:
        points = run_points(args.env, args.size, counts, seeds, json_path)
    lines = table(points, counts)
    text = "\n".join(
        [
            machine,
            f"EVD (mean +- standard error over seeds) on {args.env}, size {args.size}; fit seconds are medians "
            "(s: wall, cpu: process time, one thread)",
            *lines,
            f"load average at the end (1, 5, 15 min): {machine_info()['load_average']}",
        ]
    )
    print(text)
    stem.with_suffix(".txt").write_text(text + "\n")
    figure(points, counts, args.env, stem.with_suffix(".png"))


if __name__ == "__main__":
    main()
