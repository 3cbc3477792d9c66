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
import json
import math
import statistics
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import torch

from benchmarks._common import set_threads, slim
from rewardgp.active import ActiveConfig, ActiveRewardLearner
from rewardgp.experiment import ratings_to_close, run_learner
from rewardgp.policy import LinearGaussianPolicy

RESULTS = Path(__file__).parent / "results"
RUNS = Path("runs/benchmarks/active_reward")


def make_task():
    from rewardgp.tasks.via_point import ViaPointTask

    return ViaPointTask()


def make_rater(task, seed: int, noise: float | None):
    from rewardgp.raters.expert import ProgrammedExpert

    return ProgrammedExpert(task, noise_std=noise, generator=torch.Generator().manual_seed(1_000_003 + seed))


def one_run(
    name: str, config: ActiveConfig, seed: int, iterations: int, noise: float | None = None, label: str | None = None
) -> dict[str, Any]:
    """One learner run (its own process when parallel); returns its history.

    ``name`` names the run directory (a resumable cache), ``label`` the table row.
    """
    set_threads(1)
    task = make_task()
    rater = None if config.acquisition == "oracle" else make_rater(task, seed, noise)
    learner = ActiveRewardLearner(task, rater, config, seed=seed)
    run_dir = RUNS / name / f"seed{seed}"
    start = time.perf_counter()
    try:
        result = run_learner(learner, iterations=iterations, run_dir=run_dir, resume=True, tag=name, progress=False)
    except (RuntimeError, ValueError) as err:  # a diverging variant is a result, not a crash
        return {
            "name": label or name,
            "run": name,
            "seed": seed,
            "config": asdict(config),
            "noise": noise,
            "error": f"{type(err).__name__}: {err}"[:200],
            "initial": learner.evaluate(),
            "history": [],
            "final": math.nan,
            "final_mean_policy": math.nan,
            "queries": learner.num_queries,
            "seconds": time.perf_counter() - start,
        }
    p = learner.policy
    mean_only = LinearGaussianPolicy(
        weights=p.weights, covariance=1e-12 * torch.eye(p.parameter_dim, dtype=p.weights.dtype)
    )
    return {
        "name": label or name,
        "run": name,
        "seed": seed,
        "final_mean_policy": learner.evaluate(mean_only),
        "config": asdict(config),
        "noise": noise,
        "initial": result["initial_true_return"],
        "history": result["history"],
        "final": result["history"][-1]["true_return"],
        "queries": learner.num_queries,
        "seconds": time.perf_counter() - start,
    }


def run_all(jobs: list[tuple], workers: int) -> list[dict[str, Any]]:
    if workers <= 1:
        return [one_run(*job) for job in jobs]
    from joblib import Parallel, delayed

    return Parallel(n_jobs=workers, verbose=5)(delayed(one_run)(*job) for job in jobs)


def mean_se(values: list[float]) -> tuple[float, float]:
    m = statistics.fmean(values)
    se = statistics.stdev(values) / math.sqrt(len(values)) if len(values) > 1 else math.nan
    return m, se


def summarise(rows: list[dict[str, Any]], oracle: dict[int, dict[str, Any]]) -> list[dict[str, Any]]:
    """Per configuration: final return (mean, se), ratings asked, ratings until 95 %, gap closed."""
    by_name: dict[str, list[dict[str, Any]]] = {}
    for row in rows:
        by_name.setdefault(row["name"], []).append(row)
    table = []
    for name, runs in by_name.items():
        finals = [r["final"] for r in runs]
        queries = [r["queries"] for r in runs]
        gaps, to95 = [], []
        for r in runs:
            o = oracle.get(r["seed"])
            if o is None:
                continue
            target = o["final"]
            gaps.append((r["final"] - r["initial"]) / (target - r["initial"]))
            n95 = ratings_to_close(r["history"], initial=r["initial"], target=target)
            to95.append(n95)
        m, se = mean_se(finals)
        reached = [v for v in to95 if v is not None]
        table.append(
            {
                "name": name,
                "seeds": len(runs),
                "final_mean": m,
                "final_se": se,
                "queries_mean": statistics.fmean(queries),
                "gap_closed_mean": statistics.fmean(gaps) if gaps else math.nan,
                "gap_closed_min": min(gaps) if gaps else math.nan,
                "ratings_to_95_median": statistics.median(reached) if reached else None,
                "reached_95": f"{len(reached)}/{len(to95)}",
            }
        )
    return table


def format_table(table: list[dict[str, Any]], title: str) -> str:
    head = f"{'configuration':34} {'seeds':>5} {'final true return':>20} {'ratings':>8} {'gap closed':>11} {'min gap':>8} {'ratings to 95%':>15} {'reached':>8}"
    lines = [title, head, "-" * len(head)]
    for t in table:
        r95 = "-" if t["ratings_to_95_median"] is None else f"{t['ratings_to_95_median']:.0f}"
        lines.append(
            f"{t['name']:34} {t['seeds']:>5} {t['final_mean']:>11.4f} ± {t['final_se']:<6.4f} {t['queries_mean']:>8.1f} "
            f"{t['gap_closed_mean']:>11.3f} {t['gap_closed_min']:>8.3f} {r95:>15} {t['reached_95']:>8}"
        )
    return "\n".join(lines)


def save(section: str, text: str, payload: Any) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"active_reward_{section}.txt").write_text(text + "\n")
    (RESULTS / f"active_reward_{section}.json").write_text(json.dumps(slim(payload), indent=1, default=str))
    print(text)


def oracle_runs(base: ActiveConfig, seeds: list[int], iterations: int, workers: int) -> dict[int, dict[str, Any]]:
    cfg = replace(base, acquisition="oracle")
    rows = run_all([(_tag("oracle", cfg), cfg, s, iterations) for s in seeds], workers)
    return {r["seed"]: r for r in rows}


def _tag(name: str, cfg: ActiveConfig) -> str:
    """A run name that changes whenever the configuration does (runs are resumable caches)."""
    import hashlib

    digest = hashlib.sha1(json.dumps(asdict(cfg), sort_keys=True).encode()).hexdigest()[:8]
    return f"{name}-{digest}"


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
    task = make_task()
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
        cfg = replace(base, acquisition="oracle", **change)
        jobs += [(label, cfg, s, args.iterations) for s in seeds]
    rows = run_all(jobs, args.workers)
    # The direct optimum of the policy mean, evaluated like the learners (same fresh contexts,
    # deterministic mean policy).
    W0, _ = task.initial_policy()
    contexts = task.sample_contexts(200, generator=torch.Generator().manual_seed(77))
    opt = optimise_policy_mean(task, contexts, W0=W0, restarts=2, generator=torch.Generator().manual_seed(0))
    optimum = LinearGaussianPolicy(weights=opt.weights, covariance=1e-12 * torch.eye(W0.shape[0], dtype=W0.dtype))
    best = statistics.fmean(
        ActiveRewardLearner(task, None, replace(base, acquisition="oracle"), seed=s).evaluate(optimum) for s in seeds
    )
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
    save("remedies", "\n".join(lines), payload)


def section_table(
    args, base: ActiveConfig, section: str, variants: dict[str, dict[str, Any]], noise: dict[str, float] | None = None
) -> None:
    seeds = list(range(args.seed_offset, args.seed_offset + args.seeds))
    oracle = oracle_runs(base, seeds, args.iterations, args.workers)
    jobs = []
    for label, change in variants.items():
        cfg = replace(base, **change)
        n = None if noise is None else noise[label]
        run = _tag(label, cfg) + ("" if n is None else f"-n{n}")
        jobs += [(run, cfg, s, args.iterations, n, label) for s in seeds]
    rows = run_all(jobs, args.workers)
    table = summarise(rows, oracle)
    o_final = mean_se([o["final"] for o in oracle.values()])
    init = statistics.fmean(r["initial"] for r in rows)
    title = (
        f"{section}: {args.iterations} iterations x {base.rollouts_per_iteration} rollouts, seeds {seeds[0]}-{seeds[-1]}; "
        f"initial true return {init:.4f}, oracle {o_final[0]:.4f} ± {o_final[1]:.4f}"
    )
    save(section, format_table(table, title), {"table": table, "runs": rows, "oracle": list(oracle.values())})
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
            variants = {name: {"acquisition": name} for name in ("pi", "ei", "ucb", "hedge", "epd", "random", "all")}
            section_table(args, base, "acquisitions", variants)
        elif section == "lambda":
            variants = {f"lambda={lam}": {"threshold": lam} for lam in (0.0, 0.5, 1.0, 1.5, 2.0, 3.0)}
            section_table(args, base, "lambda", variants)
        elif section == "noise":
            from rewardgp.raters.expert import ProgrammedExpert

            default = ProgrammedExpert(make_task()).noise_std
            levels = [0.0, 0.5 * default, default, 2 * default, 4 * default]
            variants = {f"noise={lv:.4g}": {} for lv in levels}
            section_table(args, base, "noise", variants, noise={f"noise={lv:.4g}": lv for lv in levels})


if __name__ == "__main__":
    main()
