"""Active reward learning on the five-link via-point task: what the method shows (issue 3).

Sections (run one or all):

- ``remedies``: REPS on the true reward (the oracle) with each remedy against covariance
  collapse, next to the policy class's direct optimum (L-BFGS on the policy mean through
  the differentiable task).
- ``candidates``: where o+ is sought (the whole library as the paper writes it, or this
  iteration's rollouts) and the lambda test on the argmax or on the top-k.
- ``acquisitions``: PI, EI, UCB, GP-Hedge, EPD, random and all, over seeds: final true
  return (mean and standard error), ratings asked, ratings until 95 % of the gap to the
  oracle is closed.
- ``lambda``: the threshold sweep. ``noise``: the rater-noise sweep.

Usage: ``python -m benchmarks.active_reward --section all --seeds 5 --workers 2``.
Results go to ``benchmarks/results/active_reward_SECTION.json`` and ``.txt``, figures to ``.png``.
"""

from __future__ import annotations

import argparse
import statistics
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from benchmarks._common import (
    RESULTS,
    format_table,
    machine_text,
    make_task,
    mean_se,
    oracle_runs,
    run_all,
    save,
    set_threads,
    summarise,
    with_acquisition,
)
from rewardgp.active import ActiveConfig, ActiveRewardLearner
from rewardgp.policy import LinearGaussianPolicy

RUNS = Path("runs/benchmarks/active_reward")
TASK = "via_point"


def job(config: ActiveConfig, seed: int, iterations: int, name: str, noise: float | None = None) -> dict[str, Any]:
    """:func:`benchmarks._common.one_run`'s arguments for a via-point run of this benchmark."""
    return {
        "task": TASK,
        "config": config,
        "seed": seed,
        "iterations": iterations,
        "root": RUNS,
        "name": name,
        "noise": noise,
    }


def plot_curves(rows: list[dict[str, Any]], oracle: dict[int, dict[str, Any]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    names = list(dict.fromkeys(r["name"] for r in rows))
    for name in names:
        runs = [r for r in rows if r["name"] == name and r["history"]]
        if not runs:
            continue
        t = torch.tensor([[h["true_return"] for h in r["history"]] for r in runs])
        q = torch.tensor([[h["queries"] for h in r["history"]] for r in runs], dtype=torch.float64)
        axes[0].plot(t.mean(0), label=name)
        axes[1].plot(q.mean(0), t.mean(0), label=name)
    if oracle:
        o = torch.tensor([[h["true_return"] for h in r["history"]] for r in oracle.values()])
        axes[0].plot(o.mean(0), "k--", label="oracle")
    axes[0].set(xlabel="iteration", ylabel="true return (mean over seeds)", title=title)
    axes[1].set(xlabel="ratings asked", ylabel="true return", xscale="symlog")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def section_remedies(args, base: ActiveConfig) -> None:
    from rewardgp.tasks.via_point import optimise_policy_mean

    set_threads(1)
    task = make_task(TASK)
    plain = {"covariance": "full", "entropy_bound": None, "reuse": 1, "shrinkage": 0.0}
    variants = {
        "plain full covariance": plain,
        "shrinkage 0.5": {**plain, "shrinkage": 0.5},
        "shrinkage 0.8": {**plain, "shrinkage": 0.8},
        "diagonal covariance": {**plain, "covariance": "diagonal"},
        "entropy bound 1.0 (full)": {**plain, "entropy_bound": 1.0},
        "reuse 3": {**plain, "reuse": 3},
        "reuse 5 + shrinkage 0.5": {**plain, "reuse": 5, "shrinkage": 0.5},
        "diagonal + entropy bound 1.0": {**plain, "covariance": "diagonal", "entropy_bound": 1.0},
        "diagonal + bound 1.0 + reuse 5": {**plain, "covariance": "diagonal", "entropy_bound": 1.0, "reuse": 5},
        "diagonal + bound 0.5 + reuse 5": {**plain, "covariance": "diagonal", "entropy_bound": 0.5, "reuse": 5},
        "diagonal + bound 0.3 + reuse 5": {**plain, "covariance": "diagonal", "entropy_bound": 0.3, "reuse": 5},
    }
    seeds = list(range(args.seeds))
    jobs = []
    for label, change in variants.items():
        cfg = replace(with_acquisition(base, "oracle"), **change)
        jobs += [job(cfg, s, args.iterations, label) for s in seeds]
    rows = run_all(jobs, args.workers)
    # The direct optimum of the policy mean, evaluated like the learners (same fresh contexts,
    # deterministic mean policy).
    W0, _ = task.initial_policy()
    contexts = task.sample_contexts(200, generator=torch.Generator().manual_seed(77))
    opt = optimise_policy_mean(task, contexts, W0=W0, restarts=2, generator=torch.Generator().manual_seed(0))
    optimum = LinearGaussianPolicy(weights=opt.weights, covariance=1e-12 * torch.eye(W0.shape[0], dtype=W0.dtype))
    oracle = with_acquisition(base, "oracle")
    best = statistics.fmean(ActiveRewardLearner(task, None, oracle, seed=s).evaluate(optimum) for s in seeds)
    initial = statistics.fmean(r["initial"] for r in rows)
    lines = [
        f"REPS on the true reward, {args.iterations} iterations x {base.rollouts_per_iteration} rollouts, {len(seeds)} seeds",
        f"policy class's direct optimum (L-BFGS on the policy mean, 200 training contexts, evaluated on the learners' "
        f"fresh contexts): {best:.4f}; initial policy: {initial:.4f}",
        "gap = (optimum - final) / (optimum - initial): the share of the initial gap left; target <= 0.05",
        f"{'remedy':34} {'final true return':>20} {'gap left':>9} {'mean policy':>12} {'gap left':>9}",
    ]
    payload = {"optimum": best, "initial": initial, "variants": {}}
    for label in variants:
        runs = [r for r in rows if r["name"] == label]
        failed = sum("error" in r for r in runs)
        m, se = mean_se([r["final"] for r in runs])
        mm, _ = mean_se([r["final_mean_policy"] for r in runs])
        left, left_mean = (best - m) / (best - initial), (best - mm) / (best - initial)
        note = (
            f"  ({failed} of {len(runs)} diverged: {runs[[('error' in r) for r in runs].index(True)]['error'][:60]})"
            if failed
            else ""
        )
        lines.append(f"{label:34} {m:>11.4f} ± {se:<6.4f} {left:>9.3f} {mm:>12.4f} {left_mean:>9.3f}{note}")
        payload["variants"][label] = {
            "final_mean": m,
            "final_se": se,
            "gap_left": left,
            "mean_policy": mm,
            "runs": runs,
        }
    save("active_reward_remedies", "\n".join(lines), payload)


def section_table(
    args, base: ActiveConfig, section: str, variants: dict[str, dict[str, Any]], noise: dict[str, float] | None = None
) -> None:
    seeds = list(range(args.seed_offset, args.seed_offset + args.seeds))
    oracle = oracle_runs(TASK, base, seeds, args.iterations, args.workers, root=RUNS)
    jobs = []
    for label, change in variants.items():
        cfg = replace(base, **change)
        n = None if noise is None else noise[label]
        jobs += [job(cfg, s, args.iterations, label, n) for s in seeds]
    rows = run_all(jobs, args.workers)
    table = summarise(rows, oracle)
    o_final = mean_se([o["final"] for o in oracle.values()])
    init = statistics.fmean(r["initial"] for r in rows)
    title = (
        f"{section}: {args.iterations} iterations x {base.rollouts_per_iteration} rollouts, seeds {seeds[0]}-{seeds[-1]}; "
        f"initial true return {init:.4f}, oracle {o_final[0]:.4f} ± {o_final[1]:.4f}"
    )
    save(
        f"active_reward_{section}",
        format_table(table, title),
        {"table": table, "runs": rows, "oracle": list(oracle.values())},
    )
    plot_curves(rows, oracle, RESULTS / f"active_reward_{section}.png", section)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--section", default="all", choices=["all", "remedies", "candidates", "acquisitions", "lambda", "noise"]
    )
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--seed-offset", type=int, default=0)
    parser.add_argument("--iterations", type=int, default=150)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    set_threads(1)
    print(machine_text())
    base = ActiveConfig()
    sections = (
        ["remedies", "candidates", "acquisitions", "lambda", "noise"] if args.section == "all" else [args.section]
    )
    for section in sections:
        if section == "remedies":
            section_remedies(args, base)
        elif section == "candidates":
            variants = {}
            for lam in (0.5, 1.5):
                variants[f"all lib, argmax, l={lam}"] = {"candidates": "all", "top_k": 1, "threshold": lam}
                variants[f"all lib, top-5, l={lam}"] = {"candidates": "all", "top_k": 5, "threshold": lam}
                variants[f"current, argmax, l={lam}"] = {"candidates": "current", "top_k": 1, "threshold": lam}
                variants[f"current, top-5, l={lam}"] = {"candidates": "current", "top_k": 5, "threshold": lam}
            section_table(args, base, "candidates", {k.replace(" ", "_"): v for k, v in variants.items()})
        elif section == "acquisitions":
            variants = {name: {"acquisition": name} for name in ("pi", "ei", "ucb", "hedge", "epd")}
            # Modes of the loop, not acquisition functions; their rows keep these labels.
            variants |= {mode: {"mode": mode} for mode in ("random", "all")}
            section_table(args, base, "acquisitions", variants)
        elif section == "lambda":
            variants = {f"lambda={lam}": {"threshold": lam} for lam in (0.0, 0.5, 1.0, 1.5, 2.0, 3.0)}
            section_table(args, base, "lambda", variants)
        elif section == "noise":
            from rewardgp.raters.expert import ProgrammedExpert

            default = ProgrammedExpert(make_task(TASK)).noise_std
            levels = [0.0, 0.5 * default, default, 2 * default, 4 * default]
            variants = {f"noise={lv:.4g}": {} for lv in levels}
            section_table(args, base, "noise", variants, noise={f"noise={lv:.4g}": lv for lv in levels})


if __name__ == "__main__":
    main()
