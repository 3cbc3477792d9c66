"""Continuous IOC on the paper's tasks (Levine and Koltun 2012, section 7; issue 5).

Sections (``--section``; all by default):

- ``plane``: reward loss against the number of examples (4 to 64) for the linear and the GP
  reward, from locally and from globally optimal examples, next to MaxEnt IRL on the discretised
  plane (30 x 30 cells, 7 x 7 actions, finite horizon; :func:`rewardgp.irl.ioc.discretized_maxent`).
  The paper: both IOC variants reach near-zero loss even from locally optimal examples, where
  the discretised MaxEnt does not.
- ``noise``: 16 locally optimal plane examples with Gaussian control noise of standard deviation
  0.01 to 0.1 added, both variants.
- ``arm``: reward loss and fitting time against the number of arm links (2 to 8), 16 locally
  optimal examples of 32 steps, both variants; the size a discretisation would need (10 cells
  per state dimension, 5 actions per joint) next to it. The fit of the linear reward on the
  8-link arm is the issue's "under 2 minutes" target.
- ``driving``: each style learned from 16 globally optimal examples; the learned driver's speed,
  lane changes and distances against the true-style driver's, from 32 test scenes.

Reward losses are means over start states of (true return of the true-optimal path) minus (true
return of the path optimal under the learned reward), with the relative loss
``sum(loss) / |sum(optimal return)|`` next to them; "train" from the examples' starts, "test"
from 32 random starts. Results go to ``benchmarks/results/ioc.json`` (each run as it finishes),
the tables to ``ioc.txt`` and the figure to ``ioc.png``.

Usage: ``python -m benchmarks.ioc [--section plane noise arm driving] [--seeds 2] [--threads 1]``
(``--report-only`` redraws the figure and tables from the JSON).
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

import torch

from benchmarks._common import results_machine, set_threads
from rewardgp.experiments.ioc import IOCExperiment, run_protocol
from rewardgp.irl.ioc import StageReward
from rewardgp.irl.maxent import discretized_maxent
from rewardgp.irl.trajopt import demonstrations, reward_loss
from rewardgp.tasks.plane import Plane

RESULTS = Path(__file__).parent / "results"
JSON = RESULTS / "ioc.json"
COUNTS = (4, 8, 16, 32, 64)
NOISE = (0.0, 0.01, 0.02, 0.05, 0.1)
LINKS = (2, 3, 4, 5, 6, 7, 8)


def load() -> list[dict]:
    return json.loads(JSON.read_text()) if JSON.exists() else []


def save(rows: list[dict]) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    JSON.write_text(json.dumps(rows, indent=1, default=float) + "\n")


def record(rows: list[dict], row: dict) -> None:
    rows[:] = [r for r in rows if r["key"] != row["key"]] + [row]
    save(rows)


def ioc_row(section: str, cfg: IOCExperiment) -> dict:
    out = run_protocol(cfg)
    s = out.summary
    row = {
        "key": f"{section}/{cfg.task}/{cfg.reward}/{cfg.optimal}/d{cfg.demos}/n{cfg.noise}/l{cfg.links}/{cfg.style}/s{cfg.seed}",
        "section": section,
        "method": cfg.reward,
        **{k: s[k] for k in ("task", "optimal", "demos", "noise", "seed", "fit_seconds", "iterations", "converged")},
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


def maxent_row(optimal: str, demos_count: int, seed: int) -> dict:
    """MaxEnt on the discretised plane with the same examples and test starts as the IOC runs."""
    task = Plane()
    generator = torch.Generator().manual_seed(seed)
    demos = demonstrations(task, demos_count, optimal=optimal, restarts=8, generator=generator)
    result = discretized_maxent(task.discretize(cells=30, action_cells=7), task, demos)
    w = result.weights
    F = task.grid**2
    learned = StageReward(lambda z: task.state_features(z) @ w[:F], lambda u: task.control_features(u) @ w[F:])
    test_starts = task.sample_starts(32, generator=generator)
    train = reward_loss(task, learned, demos.starts, restarts=8, generator=generator)
    test = reward_loss(task, learned, test_starts, restarts=8, generator=generator)
    return {
        "key": f"plane/plane/maxent/{optimal}/d{demos_count}/s{seed}",
        "section": "plane",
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
        f"{row['section']:>7} {row['method']:>6} {row.get('optimal', ''):>6} d={row['demos']:<3} noise={row['noise']:<5} "
        f"links={row.get('links', '-')!s:<2} {row.get('style', '') if row['task'] == 'driving' else '':<10} "
        f"seed={row['seed']} loss train {row['loss_train']:8.3f} ({row['relative_train']:6.3f}) test "
        f"{row['loss_test']:8.3f} ({row['relative_test']:6.3f}) fit {row['fit_seconds']:7.1f} s"
    )


def run_section(section: str, seeds: int, rows: list[dict]) -> None:
    done = {r["key"] for r in rows}

    def go(**fields: Any) -> None:
        cfg = IOCExperiment(progress=False, **fields)
        key_probe = f"{section}/{cfg.task}/{cfg.reward}/{cfg.optimal}/d{cfg.demos}/n{cfg.noise}/l{cfg.links}/{cfg.style}/s{cfg.seed}"
        if key_probe in done:
            return
        row = ioc_row(section, cfg)
        record(rows, row)
        print(line(row), flush=True)

    if section == "plane":
        for seed in range(seeds):
            for optimal in ("local", "global"):
                for n in COUNTS:
                    for reward in ("linear", "gp"):
                        go(task="plane", reward=reward, demos=n, optimal=optimal, seed=seed)
                    key = f"plane/plane/maxent/{optimal}/d{n}/s{seed}"
                    if key not in done:
                        row = maxent_row(optimal, n, seed)
                        record(rows, row)
                        print(line(row), flush=True)
    elif section == "noise":
        for seed in range(seeds):
            for noise in NOISE:
                for reward in ("linear", "gp"):
                    go(task="plane", reward=reward, demos=16, noise=noise, seed=seed)
    elif section == "arm":
        for links in LINKS:
            for reward in ("linear", "gp"):
                go(task="arm", reward=reward, links=links, demos=16, seed=0)
    elif section == "driving":
        for style in ("aggressive", "evasive", "tailgating"):
            for reward in ("linear", "gp"):
                go(task="driving", reward=reward, style=style, demos=16, optimal="global", seed=0)


def summarise(rows: list[dict]) -> None:
    def mean(values):
        values = [v for v in values if v is not None and math.isfinite(v)]
        return sum(values) / len(values) if values else math.nan

    plane = [r for r in rows if r["section"] == "plane"]
    if plane:
        print("\nplane: mean relative reward loss over seeds (test / train), by number of examples")
        print(f"{'method':>7} {'optimal':>7} " + " ".join(f"{n:>15}" for n in COUNTS))
        for method in ("linear", "gp", "maxent"):
            for optimal in ("local", "global"):
                cells = []
                for n in COUNTS:
                    sel = [r for r in plane if r["method"] == method and r["optimal"] == optimal and r["demos"] == n]
                    cells.append(
                        f"{mean([r['relative_test'] for r in sel]):6.3f} / {mean([r['relative_train'] for r in sel]):6.3f}"
                        if sel
                        else f"{'-':>15}"
                    )
                print(f"{method:>7} {optimal:>7} " + " ".join(f"{c:>15}" for c in cells))
    noise = [r for r in rows if r["section"] == "noise"]
    if noise:
        print("\nnoise: mean relative reward loss (test / train), 16 local examples")
        print(f"{'method':>7} " + " ".join(f"{s:>15}" for s in NOISE))
        for method in ("linear", "gp"):
            cells = []
            for s in NOISE:
                sel = [r for r in noise if r["method"] == method and r["noise"] == s]
                cells.append(
                    f"{mean([r['relative_test'] for r in sel]):6.3f} / {mean([r['relative_train'] for r in sel]):6.3f}"
                    if sel
                    else "-"
                )
            print(f"{method:>7} " + " ".join(f"{c:>15}" for c in cells))
    arm = [r for r in rows if r["section"] == "arm"]
    if arm:
        print("\narm: 16 local examples, 32 steps; relative loss test / train, fit seconds; discretised size")
        for links in LINKS:
            cells = []
            for method in ("linear", "gp"):
                sel = [r for r in arm if r["method"] == method and r["links"] == links]
                cells.append(
                    f"{method} {sel[0]['relative_test']:6.3f} / {sel[0]['relative_train']:6.3f} {sel[0]['fit_seconds']:6.1f} s"
                    if sel
                    else f"{method} -"
                )
            states, actions = 10 ** (2 * links), 5**links
            print(f"links={links}  " + "   ".join(cells) + f"   discretised: {states:.0e} states x {actions} actions")
    driving = [r for r in rows if r["section"] == "driving"]
    if driving:
        print("\ndriving: 16 global examples per style; behaviour from 32 test scenes (true-style driver -> learned)")
        for r in driving:
            b = r["behaviour"]
            parts = [
                f"{k} {b['true'][k]:.2f} -> {b['learned'][k]:.2f}"
                for k in ("speed", "lane_changes", "nearest", "gap_ahead")
            ]
            print(f"{r['style']:>10} {r['method']:>6}: relative loss {r['relative_test']:.3f}; " + "; ".join(parts))


def figure(rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4), constrained_layout=True)
    plane = [r for r in rows if r["section"] == "plane"]
    styles = {"linear": "C0", "gp": "C1", "maxent": "C2"}
    for method, colour in styles.items():
        for optimal, ls in (("local", "-"), ("global", "--")):
            xs, ys = [], []
            for n in COUNTS:
                sel = [
                    r["relative_test"]
                    for r in plane
                    if r["method"] == method and r["optimal"] == optimal and r["demos"] == n
                ]
                if sel:
                    xs.append(n)
                    ys.append(sum(sel) / len(sel))
            if xs:
                axes[0].plot(xs, ys, ls, color=colour, marker="o", label=f"{method} ({optimal})")
    axes[0].set_xscale("log", base=2)
    axes[0].set_xlabel("examples")
    axes[0].set_ylabel("relative test reward loss")
    axes[0].set_title("plane")
    axes[0].axhline(0, color="grey", lw=0.5)
    axes[0].legend(fontsize=7)
    noise = [r for r in rows if r["section"] == "noise"]
    for method in ("linear", "gp"):
        xs = [s for s in NOISE if any(r["method"] == method and r["noise"] == s for r in noise)]
        ys = [
            sum(r["relative_test"] for r in noise if r["method"] == method and r["noise"] == s)
            / sum(1 for r in noise if r["method"] == method and r["noise"] == s)
            for s in xs
        ]
        if xs:
            axes[1].plot(xs, ys, marker="o", color=styles[method], label=method)
    axes[1].set_xlabel("control noise std")
    axes[1].set_title("plane, 16 noisy local examples")
    axes[1].set_ylabel("relative test reward loss")
    axes[1].legend(fontsize=7)
    arm = [r for r in rows if r["section"] == "arm"]
    for method in ("linear", "gp"):
        sel = sorted((r for r in arm if r["method"] == method), key=lambda r: r["links"])
        if sel:
            axes[2].plot(
                [r["links"] for r in sel],
                [r["fit_seconds"] for r in sel],
                marker="o",
                color=styles[method],
                label=method,
            )
    axes[2].set_yscale("log")
    axes[2].set_xlabel("arm links")
    axes[2].set_ylabel("fit seconds")
    axes[2].set_title("arm, 16 local examples")
    axes[2].legend(fontsize=7)
    fig.savefig(RESULTS / "ioc.png", dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--section", nargs="+", default=["plane", "noise", "arm", "driving"])
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--report-only", action="store_true")
    args = parser.parse_args()
    set_threads(args.threads)
    machine = results_machine(RESULTS / "ioc.txt", redrawn=args.report_only)
    print(machine, flush=True)
    rows = load()
    started = time.perf_counter()
    if not args.report_only:
        for section in args.section:
            run_section(section, args.seeds, rows)
    with contextlib.redirect_stdout(io.StringIO()) as tables:
        summarise(rows)
    print(tables.getvalue(), end="")
    (RESULTS / "ioc.txt").write_text(f"{machine}\n" + tables.getvalue().lstrip("\n"))
    figure(rows)
    if not args.report_only:
        print(f"\n(threads={args.threads}; {time.perf_counter() - started:.0f} s)")


if __name__ == "__main__":
    main()
