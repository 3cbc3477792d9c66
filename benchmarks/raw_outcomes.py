"""Rewards learned from raw outcomes, where nobody wrote the features (issue 18).

Sections (run one or all):

- ``offline``: the choice of the extractor and of the guard against overfitting the marginal
  likelihood, on rollouts of oracle runs of seeds 100-102 (never the loop's seeds): ``m``
  random rollouts rated by the true reward plus the expert's noise, the model fitted on them,
  its error (RMSE over the reward's spread) and log predictive density on 400 held-out
  rollouts of the same library. Plain GP on raw outcomes, a conv or an MLP extractor without a
  guard, with weight decay, with decay and the leave-one-out checkpoint choice, and pretrained
  on the library (an autoencoder) before the fit.
- ``loop``: via-point (40 iterations; raw outcomes: the path, also relative to the via point, see
  :func:`with_context`) and grasp (medium box), seeds 10-14, the default loop (UCB, lambda 1.5):
  the plain GP on hand features (today's default), the plain GP on raw outcomes, the deep
  kernel on raw outcomes trained on ratings only, and with representation learning on the
  unrated library. Gap to the oracle closed (mean and worst seed), ratings asked, fit time
  per refit (wall and process CPU).
- ``extrapolation``: calibration away from the ratings on the via point (the deep kernels'
  failure there): fitted on 30 ratings of an oracle run's first 5 iterations, scored on the
  rest of them and on iterations 10-14, for the plain GPs, the deep kernels and the
  distance-aware ones (``distance=``, :class:`~rewardgp.models.sequence.RawDistance`).
- ``transfer``: the grasp reward learned on the box from raw outcomes (the deep kernel on
  ratings only, chosen before any transfer ran) starts learning on the other objects with no
  new ratings, next to the same with hand features, for the seeds whose box runs are finished.

Usage: ``python -m benchmarks.raw_outcomes --section all --workers 2``; a part of the loop:
``--section loop --loop-tasks via_point --keys deep_gp_sum`` (the other tables are kept), or
on development seeds without touching the results: ``--dev --seeds 20``. Runs are cached under
``runs/benchmarks/raw_outcomes`` (resumable); results go to
``benchmarks/results/raw_outcomes.txt`` and ``.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from benchmarks._common import RESULTS, experiment, machine_text, mean_se, run_tag, set_threads
from rewardgp.active import ActiveConfig

RUNS = Path("runs/benchmarks/raw_outcomes")
TASKS = ("via_point", "grasp:box_medium")
ITERATIONS = {"via_point": 40, "grasp:box_medium": 25}  # via point: 40 of the usual 150, to fit the machine
SEEDS = (10, 11, 12, 13, 14)
OFFLINE_SEEDS = (100, 101)
TARGET_OBJECTS = ("box_small", "box_large", "cylinder_medium", "sphere_medium")
TRANSFER_ITERATIONS = 20

#: The loop's rows: (label, outcomes, model, model options).
MODELS = {
    "gp_features": ("GP on hand features (default)", "features", "gp", {}),
    "gp_raw": ("GP on raw outcomes", "raw", "gp", {}),
    "gp_raw_ard": ("GP on raw outcomes, ARD", "raw", "gp", {"ard": True}),
    "deep_raw": ("deep kernel on raw, ratings only", "raw", "deep_sequence", {}),
    "deep_pretrained": ("deep kernel on raw + unrated library", "raw", "deep_sequence_pretrained", {}),
    "deep_gp_sum": ("deep kernel + raw GP kernel, ratings only", "raw", "deep_sequence", {"distance": "gp_sum"}),
    "deep_gp_sum_noise": (
        "deep kernel + raw GP kernel and noise, ratings only",
        "raw",
        "deep_sequence",
        {"distance": "gp_sum", "raw_noise": True},
    ),
    "deep_product": ("deep kernel x raw SE, ratings only", "raw", "deep_sequence", {"distance": "product"}),
    "deep_product2": (
        "deep kernel x raw SE (2x scale), ratings only",
        "raw",
        "deep_sequence",
        {"distance": "product", "distance_scale": 2.0},
    ),
    "deep_pretrained_gp_sum": (
        "deep kernel + raw GP kernel, unrated library",
        "raw",
        "deep_sequence_pretrained",
        {"distance": "gp_sum"},
    ),
}


def noise_of(task: str) -> float | None:
    """The programmed expert's noise as the other benchmarks use it (the grasp's cached level)."""
    if task.startswith("grasp"):
        return json.loads((RESULTS / "robot_tasks_noise.json").read_text())[task]
    return None


def build_task(task: str, outcomes: str) -> Any:
    """The task with ``features`` or ``raw`` outcomes; the via point's raw outcomes also carry
    the via point (:func:`with_context`)."""
    from rewardgp.experiments.registry import make_task
    from rewardgp.tasks.raw import RawOutcomes

    built = make_task(experiment(task, ActiveConfig(mode="oracle")))
    if outcomes != "raw":
        return built
    return with_context(built) if task == "via_point" else RawOutcomes(built)


def with_context(task: Any) -> Any:
    """``RawOutcomes(task)`` whose recording also holds the path in the frame of the context.

    The via-point arm's raw recording is its end-effector path alone, but its reward is the
    path's distance from the via point, which is the rollout's context, drawn anew for each
    rollout: no model of the path alone can learn it (the deep kernel closed 0.29 of the gap on
    seed 10 without it), and a person rating the movement sees the via point. So the recording
    is ``(x, y, x - s_x, y - s_y)``: the path, and the path relative to the via point ``s``, as
    the grasp's recording is in the hand's frame. (The via point itself as two constant
    channels made every raw model worse than the initial policy on seed 10: half the input was
    the context, which the policy cannot change, and the models predicted the reward from it.)
    """
    from rewardgp.tasks.base import Rollouts
    from rewardgp.tasks.raw import RawOutcomes

    class RawWithContext(RawOutcomes):
        def __init__(self, inner: Any) -> None:
            super().__init__(inner)
            self._path_channels = len(self.channel_names)
            self.channel_names = (*self.channel_names, *(f"{n}_rel" for n in self.channel_names))
            self.outcome_dim = self.samples * len(self.channel_names)

        def execute(self, contexts: torch.Tensor, parameters: torch.Tensor) -> Rollouts:
            rollouts = super().execute(contexts, parameters)
            path = rollouts.outcomes.reshape(len(contexts), self.samples, self._path_channels)
            relative = path - contexts.to(path)[:, None, :]
            return Rollouts(
                contexts=rollouts.contexts,
                parameters=rollouts.parameters,
                outcomes=torch.cat([path, relative], dim=-1).flatten(1),
                paths=rollouts.paths,
            )

    return RawWithContext(task)


# --------------------------------------------------------------------------- one run


def one_run(
    *,
    task: str,
    key: str,
    seed: int,
    iterations: int,
    config: ActiveConfig,
    reward_model: str | None = None,
    outcomes: str | None = None,
) -> dict[str, Any]:
    """One learner run with a model of :data:`MODELS` (``key``; ``oracle``: the true reward), cached.

    Returns the row: ``task``, ``key``, ``seed``, ``initial``, ``final``, ``queries``,
    ``history``, ``refit_wall``/``refit_cpu`` (seconds of each refit of this session),
    ``model_path``, ``seconds``.
    """
    from rewardgp.active import ActiveRewardLearner
    from rewardgp.experiments.active import run_learner
    from rewardgp.experiments.registry import make_rater
    from rewardgp.models import build_model
    from rewardgp.models.io import load_reward_model, save_reward_model

    set_threads(1)
    if key == "oracle":
        config = replace(config, mode="oracle")
        outcomes = outcomes or "features"
        model, options = "gp", {}
    else:
        _, own_outcomes, model, options = MODELS[key]
        outcomes = outcomes or own_outcomes
    noise = noise_of(task)
    tag = run_tag(f"{key}_{outcomes}", config, noise=noise, reward_model=reward_model)
    run_dir = RUNS / task.replace(":", "_") / tag / f"seed{seed}"
    built = build_task(task, outcomes)
    spec = experiment(task, config, seed=seed, iterations=iterations, noise=noise, run_dir=run_dir)
    rater = None if config.mode == "oracle" else make_rater(spec, built)
    source = None if reward_model is None else load_reward_model(reward_model)
    factory = None if model == "gp" and not options else (lambda o, r: build_model(model, o, r, **options))
    learner = ActiveRewardLearner(built, rater, config, seed=seed, reward_model=source, model_factory=factory)
    walls, cpus = [], []
    refit = learner._refit

    def timed_refit() -> None:
        wall, cpu = time.perf_counter(), time.process_time()
        refit()
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)

    learner._refit = timed_refit
    start = time.perf_counter()
    history, initial = run_learner(
        learner, iterations=iterations, run_dir=run_dir, resume=True, tag=key, progress=False
    )
    model_path = None
    if learner.model is not None and getattr(learner.model, "spec", None) is not None:
        model_path = str(save_reward_model(learner.model, run_dir / "reward_model.pt"))
    timing = run_dir / "refit_times.json"
    if walls:  # this session refitted: keep its times (a cached run only reads them back)
        timing.write_text(json.dumps({"wall": walls, "cpu": cpus}))
    times = json.loads(timing.read_text()) if timing.exists() else {"wall": [], "cpu": []}
    return {
        "task": task,
        "key": key,
        "outcomes": outcomes,
        "seed": seed,
        "reward_model": reward_model,
        "initial": initial,
        "final": history[-1]["true_return"],
        "queries": learner.num_queries,
        "history": [{k: h[k] for k in ("iteration", "queries", "true_return")} for h in history],
        "refit_wall": times["wall"],
        "refit_cpu": times["cpu"],
        "model_path": model_path,
        "seconds": time.perf_counter() - start,
    }


def _run_all(jobs: list[dict[str, Any]], workers: int) -> list[dict[str, Any]]:
    """:func:`one_run` of each job, in ``workers`` processes (joblib); runs resume from their checkpoints."""
    if workers <= 1:
        return [one_run(**job) for job in jobs]
    from joblib import Parallel, delayed

    return Parallel(n_jobs=workers, verbose=5)(delayed(one_run)(**job) for job in jobs)


# --------------------------------------------------------------------------- loop


def loop_rows(args) -> list[dict[str, Any]]:
    base = ActiveConfig()
    jobs = []
    keys = [k for k in MODELS if not args.keys or k in args.keys]
    for seed in args.seeds:  # interleaved: every model of a seed side by side
        for task in args.loop_tasks:
            for key in ("oracle", *keys):
                jobs.append({"task": task, "key": key, "seed": seed, "iterations": ITERATIONS[task], "config": base})
    return _run_all(jobs, args.workers)


def gaps(rows: list[dict], oracle: dict[int, dict]) -> list[float]:
    return [(r["final"] - r["initial"]) / (oracle[r["seed"]]["final"] - r["initial"]) for r in rows]


def loop_table(rows: list[dict[str, Any]]) -> tuple[str, dict[str, Any]]:
    lines, payload = [], {}
    for task in TASKS:
        mine = [r for r in rows if r["task"] == task]
        if not mine:
            continue
        oracle = {r["seed"]: r for r in mine if r["key"] == "oracle"}
        o_mean, o_se = mean_se([r["final"] for r in oracle.values()])
        init = statistics.fmean(r["initial"] for r in mine)
        lines.append(
            f"{task}: {ITERATIONS[task]} iterations x {ActiveConfig().rollouts_per_iteration} rollouts, UCB, lambda "
            f"{ActiveConfig().threshold}, seeds {', '.join(str(s) for s in sorted(oracle))}; initial true return "
            f"{init:.3f}, oracle {o_mean:.3f} ± {o_se:.3f}"
        )
        head = (
            f"{'model':38} {'final true return':>19} {'gap closed':>10} {'worst':>7} {'ratings':>8} "
            f"{'fit s/refit wall':>16} {'cpu':>6} {'vs hand GP: gap':>16} {'ratings':>8}"
        )
        lines += [head, "-" * len(head)]
        payload[task] = {"oracle": list(oracle.values()), "rows": {}}
        reference = None
        for key, (label, *_rest) in MODELS.items():
            runs = [r for r in mine if r["key"] == key]
            if not runs:
                continue
            g = gaps(runs, oracle)
            m, se = mean_se([r["final"] for r in runs])
            q = statistics.fmean(r["queries"] for r in runs)
            walls = [t for r in runs for t in r["refit_wall"]]
            cpus = [t for r in runs for t in r["refit_cpu"]]
            wall = statistics.median(walls) if walls else math.nan
            cpu = statistics.median(cpus) if cpus else math.nan
            entry = {
                "gap_closed_mean": statistics.fmean(g),
                "gap_closed_min": min(g),
                "queries_mean": q,
                "final_mean": m,
                "final_se": se,
                "refit_wall_median": wall,
                "refit_cpu_median": cpu,
                "gaps": g,
                "runs": runs,
            }
            if reference is None:
                reference = entry
            ratio_gap = entry["gap_closed_mean"] / reference["gap_closed_mean"]
            ratio_q = q / reference["queries_mean"]
            entry.update(gap_vs_hand=ratio_gap, ratings_vs_hand=ratio_q)
            payload[task]["rows"][key] = entry
            lines.append(
                f"{label:38} {m:>10.3f} ± {se:<6.3f} {entry['gap_closed_mean']:>10.3f} {min(g):>7.3f} {q:>8.1f} "
                f"{wall:>16.3f} {cpu:>6.3f} {ratio_gap:>16.2f} {ratio_q:>7.2f}x"
            )
        lines.append("")
    lines.append(
        "gap closed: (final - initial) / (oracle final - initial) per seed; worst: the lowest seed's; fit s/refit: "
        "median seconds of one reward update's refit (wall, process CPU); vs hand GP: the row's mean gap and mean "
        "ratings over the hand-feature GP's. Target: a deep kernel on raw outcomes >= 0.90 of the gap with <= 1.5x "
        "the ratings on both tasks."
    )
    return "\n".join(lines), payload


# --------------------------------------------------------------------------- transfer


#: The raw-outcome model whose box reward is transferred (chosen before any transfer ran).
TRANSFER_SOURCE = "deep_raw"


def source_model(key: str, seed: int) -> str | None:
    """The saved box reward of the finished loop run ``key``, ``seed``, or ``None``."""
    from rewardgp.logging import load_checkpoint

    _, outcomes, _, _ = MODELS[key]
    task = "grasp:box_medium"
    tag = run_tag(f"{key}_{outcomes}", ActiveConfig(), noise=noise_of(task), reward_model=None)
    run_dir = RUNS / task.replace(":", "_") / tag / f"seed{seed}"
    path = run_dir / "reward_model.pt"
    if not path.exists() or not (run_dir / "checkpoint.pt").exists():
        return None
    done = load_checkpoint(run_dir / "checkpoint.pt")["learner"]["iteration"] >= ITERATIONS[task]
    return str(path) if done else None


def transfer_rows(args, source_key: str = TRANSFER_SOURCE) -> list[dict[str, Any]]:
    """Oracle, hand-feature and raw-outcome transfer runs on every target, for the seeds whose
    two box rewards are saved (the others are skipped)."""
    base = ActiveConfig()
    zero = replace(base, max_queries_per_iteration=0)
    jobs = []
    for seed in args.seeds:
        sources = {key: source_model(key, seed) for key in ("gp_features", source_key)}
        if None in sources.values():
            print(f"seed {seed}: no finished box runs to transfer from; skipped")
            continue
        for obj in TARGET_OBJECTS:
            t = f"grasp:{obj}"
            jobs.append({"task": t, "key": "oracle", "seed": seed, "iterations": TRANSFER_ITERATIONS, "config": base})
            for key, path in sources.items():
                jobs.append(
                    {
                        "task": t,
                        "key": key,
                        "seed": seed,
                        "iterations": TRANSFER_ITERATIONS,
                        "config": zero,
                        "reward_model": path,
                    }
                )
    return _run_all(jobs, args.workers)


def transfer_table(rows: list[dict[str, Any]], source_key: str, loop_payload: dict) -> tuple[str, dict]:
    src = loop_payload.get("grasp:box_medium", {}).get("rows", {})
    lines = [
        f"Reward transfer from grasp:box_medium ({ITERATIONS['grasp:box_medium']} iterations of UCB), 0 new ratings, "
        f"{TRANSFER_ITERATIONS} iterations on each target, seeds {', '.join(sorted({str(r['seed']) for r in rows}))}; source gap closed: "
        + ", ".join(f"{MODELS[k][0]} {src[k]['gap_closed_mean']:.3f}" for k in ("gp_features", source_key) if k in src),
        f"{'target':16} {'learner':38} {'final quality':>16} {'gap closed':>11} {'worst':>7}",
    ]
    payload: dict[str, Any] = {}
    for obj in TARGET_OBJECTS:
        mine = [r for r in rows if r["task"] == f"grasp:{obj}"]
        oracle = {r["seed"]: r for r in mine if r["key"] == "oracle"}
        initial = statistics.fmean(r["initial"] for r in mine)
        lines.append(f"{obj:16} {'initial policy':38} {initial:>9.2f}")
        payload[obj] = {"initial": initial}
        for key in ("gp_features", source_key, "oracle"):
            runs = [r for r in mine if r["key"] == key]
            if not runs:
                continue
            m, se = mean_se([r["final"] for r in runs])
            g = gaps(runs, oracle)
            label = "oracle (true reward)" if key == "oracle" else f"{MODELS[key][0]}, transferred"
            lines.append(f"{'':16} {label:38} {m:>9.2f} ± {se:<4.2f} {statistics.fmean(g):>11.3f} {min(g):>7.3f}")
            payload[obj][key] = {"final_mean": m, "final_se": se, "gaps": g}
    return "\n".join(lines), payload


# --------------------------------------------------------------------------- offline


def offline_library(task: str, seed: int, iterations: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(raw outcomes N x d, hand features N x d', true rewards N)`` of an oracle run's library."""
    from rewardgp.active import ActiveRewardLearner

    built = build_task(task, "raw")
    learner = ActiveRewardLearner(built, None, ActiveConfig(mode="oracle"), seed=seed)
    for _ in range(iterations):
        learner.step()
    rollouts = learner.rollouts
    return rollouts.outcomes, built.inner(rollouts).outcomes, built.true_reward(rollouts)


OFFLINE_VARIANTS = {
    "GP, hand features": ("gp", {}),
    "GP, raw": ("gp", {}),
    "conv, no guard": ("deep_sequence", {"weight_decay": 0.0, "check_every": 0}),
    "conv, decay": ("deep_sequence", {"check_every": 0}),
    "conv, decay + LOO choice": ("deep_sequence", {}),
    "mlp, no guard": ("deep_sequence", {"architecture": "mlp", "weight_decay": 0.0, "check_every": 0}),
    "mlp, decay + LOO choice": ("deep_sequence", {"architecture": "mlp"}),
    "conv pretrained, decay + LOO": ("deep_sequence_pretrained", {}),
    "mlp pretrained, decay + LOO": ("deep_sequence_pretrained", {"architecture": "mlp"}),
}


OFFLINE_SIZES = (10, 30)


def section_offline(args) -> tuple[str, dict]:
    """The offline table (module docstring) for ``args.tasks``; each fit is also printed as a log line."""
    from rewardgp.models import build_model

    sizes = OFFLINE_SIZES
    results: dict[str, dict[str, dict[int, list]]] = {}
    for task in args.tasks:
        noise = noise_of(task)
        results[task] = {v: {m: [] for m in sizes} for v in OFFLINE_VARIANTS}
        for seed in OFFLINE_SEEDS:
            raw, hand, reward = offline_library(task, seed, 25 if task.startswith("grasp") else 40)
            sigma = float(noise) if noise is not None else 0.05 * float(reward.std())
            g = torch.Generator().manual_seed(seed)
            order = torch.randperm(raw.shape[0], generator=g)
            test = order[:400]
            rest = order[400:]
            y_noise = sigma * torch.randn(reward.shape, generator=g, dtype=reward.dtype)
            for m in sizes:
                train = rest[:m]
                for variant, (name, options) in OFFLINE_VARIANTS.items():
                    x = hand if variant == "GP, hand features" else raw
                    wall, cpu = time.perf_counter(), time.process_time()
                    model = build_model(name, x[train], reward[train] + y_noise[train], **options)
                    if hasattr(model, "observe_unrated"):
                        model.observe_unrated(x)
                    model.fit()
                    fit_cpu = time.process_time() - cpu
                    mean, std = model.predict(x[test])
                    var = std**2 + model.noise_std**2
                    target = reward[test]
                    rmse = float(((mean - target) ** 2).mean().sqrt() / reward.std())
                    nll = float((0.5 * torch.log(2 * math.pi * var) + 0.5 * (mean - target) ** 2 / var).mean())
                    results[task][variant][m].append(
                        {"seed": seed, "rmse": rmse, "nll": nll, "cpu": fit_cpu, "wall": time.perf_counter() - wall}
                    )
                    print(task, seed, m, variant, f"rmse {rmse:.3f} nll {nll:.3f} cpu {fit_cpu:.2f}", flush=True)
    return offline_text(results), results


def offline_from_logs(paths: list[str]) -> dict[str, dict[str, dict[int, list]]]:
    """The offline results from the log lines of :func:`section_offline` runs (several processes,
    or one stopped before its end: the fits it finished)."""
    results: dict[str, dict[str, dict[int, list]]] = {}
    for path in paths:
        for line in Path(path).read_text().splitlines():
            head, sep, tail = line.partition(" rmse ")
            if not sep or head.count(" ") < 3:
                continue
            task, seed, m, variant = head.split(" ", 3)
            rmse, _, nll, _, cpu = tail.split(" ")
            entry = results.setdefault(task, {v: {k: [] for k in OFFLINE_SIZES} for v in OFFLINE_VARIANTS})
            entry[variant][int(m)].append(
                {"seed": int(seed), "rmse": float(rmse), "nll": float(nll), "cpu": float(cpu)}
            )
    return results


def offline_text(results: dict[str, dict[str, dict[int, list]]]) -> str:
    """The offline table of ``results``: medians over the seeds each cell has."""
    lines = [
        "offline: m rated rollouts (true reward + the expert's noise) of an oracle run's library (grasp 25, via point "
        "40 iterations x 30); RMSE / reward std and mean negative log predictive density on 400 held-out rollouts "
        "of the same library (median over seeds); fit CPU s"
    ]
    for task, variants in results.items():
        seeds = sorted({x["seed"] for cells in variants.values() for r in cells.values() for x in r})
        head = f"{task + ' (seeds ' + ', '.join(map(str, seeds)) + ')':30}"
        head += "".join(f"{f'm={m} rmse':>11} {'nlpd':>8}" for m in OFFLINE_SIZES) + f" {'fit cpu s (m=30)':>17}"
        lines += ["", head, "-" * len(head)]
        for variant in OFFLINE_VARIANTS:
            cells = ""
            for m in OFFLINE_SIZES:
                r = variants[variant][m]
                if not r:
                    cells += f"{'-':>11} {'-':>8}"
                    continue
                rmse = statistics.median(x["rmse"] for x in r)
                cells += f"{rmse:>11.3f} {statistics.median(x['nll'] for x in r):>8.2f}"
            last = variants[variant][OFFLINE_SIZES[-1]]
            cpu = f"{statistics.median(x['cpu'] for x in last):>17.2f}" if last else f"{'-':>17}"
            lines.append(f"{variant:30}{cells} {cpu}")
    return "\n".join(lines)


# --------------------------------------------------------------------------- extrapolation


#: The extrapolation section's models: (name, options, outcomes).
FAR_VARIANTS = {
    "GP, hand features": ("gp", {}, "features"),
    "GP, raw": ("gp", {}, "raw"),
    "deep kernel": ("deep_sequence", {}, "raw"),
    "deep kernel, pretrained": ("deep_sequence_pretrained", {}, "raw"),
    "deep + fixed-scale SE (sum)": ("deep_sequence", {"distance": "sum"}, "raw"),
    "deep x fixed-scale SE (product)": ("deep_sequence", {"distance": "product"}, "raw"),
    "deep x fixed-scale SE (product, 2x)": ("deep_sequence", {"distance": "product", "distance_scale": 2.0}, "raw"),
    "deep + raw GP kernel (gp_sum)": ("deep_sequence", {"distance": "gp_sum"}, "raw"),
    "gp_sum, pretrained": ("deep_sequence_pretrained", {"distance": "gp_sum"}, "raw"),
}
FAR_SEEDS = (200, 201)


def section_extrapolation(args) -> tuple[str, dict]:
    """Calibration away from the ratings, via point: an oracle run of 15 iterations x 30 (seeds
    :data:`FAR_SEEDS`); 30 ratings (true reward + 5 % of its spread as noise) of iterations 0-4;
    scored on the other rollouts of iterations 0-4 (near) and on iterations 10-14 (far, where
    the policy has moved): RMSE / reward std, NLPD, the RMS of the standardised error ``z``
    (1 when calibrated, above 1 overconfident), the median ``sigma / sigma_n`` and the share of
    rollouts the lambda rule (1.5) would ask about."""
    from rewardgp.models import build_model

    per = 30
    results: dict[str, dict[str, list]] = {v: {"near": [], "far": []} for v in FAR_VARIANTS}
    for seed in FAR_SEEDS:
        task = build_task("via_point", "raw")
        from rewardgp.active import ActiveRewardLearner

        learner = ActiveRewardLearner(task, None, ActiveConfig(mode="oracle"), seed=seed)
        for _ in range(15):
            learner.step()
        rollouts = learner.rollouts
        raw, hand, reward = rollouts.outcomes, task.inner(rollouts).outcomes, task.true_reward(rollouts)
        g = torch.Generator().manual_seed(0)
        early = torch.randperm(5 * per, generator=g)
        train, parts = early[:30], {"near": early[30:], "far": torch.arange(10 * per, 15 * per)}
        ratings = reward + 0.05 * reward.std() * torch.randn(reward.shape, generator=g, dtype=reward.dtype)
        for variant, (name, options, outcomes) in FAR_VARIANTS.items():
            x = hand if outcomes == "features" else raw
            model = build_model(name, x[train], ratings[train], **options)
            if hasattr(model, "observe_unrated"):
                model.observe_unrated(x[: 5 * per])
            model.fit()
            for part, index in parts.items():
                mean, std = model.predict(x[index])
                var = std**2 + model.noise_std**2
                error = mean - reward[index]
                ratio = std / model.noise_std
                results[variant][part].append(
                    {
                        "seed": seed,
                        "rmse": float(error.pow(2).mean().sqrt() / reward.std()),
                        "nlpd": float((0.5 * torch.log(2 * math.pi * var) + 0.5 * error**2 / var).mean()),
                        "z": float((error**2 / var).mean().sqrt()),
                        "ratio": float(ratio.median()),
                        "ask": float((ratio > ActiveConfig().threshold).double().mean()),
                    }
                )
            print(seed, variant, results[variant]["far"][-1], flush=True)
    head = f"{'model':36}" + "".join(
        f" {part + ' ' + k:>{w}}"
        for part in ("near", "far")
        for k, w in (("rmse", 10), ("nlpd", 9), ("z", 6), ("s/n", 8), ("ask", 8))
    )
    lines = [
        "extrapolation (via point, seeds " + ", ".join(map(str, FAR_SEEDS)) + "): 30 ratings of iterations 0-4 of an "
        "oracle run; near: the other rollouts of iterations 0-4, far: iterations 10-14; means over seeds. z: RMS of "
        "(mean - reward) / predictive std (1 calibrated, > 1 overconfident); s/n: median sigma / sigma_n; ask: share "
        "with sigma / sigma_n > 1.5 (the lambda rule)",
        head,
        "-" * len(head),
    ]
    for variant, parts_ in results.items():
        cells = ""
        for part in ("near", "far"):
            r = parts_[part]
            cells += "".join(
                f" {statistics.fmean(x[k] for x in r):>{w}.{d}f}"
                for k, w, d in (("rmse", 10, 3), ("nlpd", 9, 2), ("z", 6, 2), ("ratio", 8, 2), ("ask", 8, 2))
            )
        lines.append(f"{variant:36}{cells}")
    return "\n".join(lines), results


# --------------------------------------------------------------------------- main


def merge_loop(text: str, payload: dict[str, Any]) -> tuple[str, dict[str, Any]]:
    """The loop section with the saved tables of the tasks this run left out (``--loop-tasks``)
    kept as they were, each marked as from the earlier run."""
    path = RESULTS / "raw_outcomes.json"
    saved = json.loads(path.read_text()).get("loop") if path.exists() else None
    if not saved:
        return text, payload

    def by_task(table: str) -> dict[str, str]:
        return {t: b for b in table.split("\n\n") for t in TASKS if b.startswith(f"{t}: ")}

    blocks, new_blocks = by_task(saved["text"]), by_task(text)
    footer = text.split("\n\n")[-1]
    out, merged = [], dict(payload)
    for task in TASKS:
        if task in new_blocks:
            out.append(new_blocks[task])
        elif task in blocks:
            out.append(blocks[task] + f"\n(not rerun: from the earlier run, {saved['machine']})")
            merged[task] = saved["payload"][task]
    return "\n\n".join([*out, footer]), merged


def write(sections: dict[str, tuple[str, Any]]) -> None:
    """Merge ``sections`` into ``results/raw_outcomes.txt`` and ``.json`` (other sections kept)."""
    path = RESULTS / "raw_outcomes.json"
    saved = json.loads(path.read_text()) if path.exists() else {}
    for name, (text, payload) in sections.items():
        saved[name] = {"text": text, "payload": payload, "machine": machine_text()}
    path.write_text(json.dumps(saved, indent=1, default=str))
    order = [s for s in ("offline", "extrapolation", "loop", "transfer") if s in saved]
    text = "\n\n".join(f"[{s}] {saved[s]['machine']}\n{saved[s]['text']}" for s in order)
    (RESULTS / "raw_outcomes.txt").write_text(text + "\n")
    print(text)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--section", default="all", choices=["all", "offline", "loop", "transfer", "time", "extrapolation"]
    )
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS))
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), help="the offline section's tasks")
    parser.add_argument("--loop-tasks", nargs="+", default=list(TASKS), help="the loop section's tasks")
    parser.add_argument("--keys", nargs="+", default=[], help="the loop's rows to run (default all of MODELS)")
    parser.add_argument("--dev", action="store_true", help="loop: print the table only (development seeds)")
    parser.add_argument("--offline-logs", nargs="+", default=[], help="only redraw the offline table from these logs")
    args = parser.parse_args()
    set_threads(1)
    if args.section == "time":  # one run of each model, to size the rest
        for task in TASKS:
            for key in ("oracle", *MODELS):
                start, cpu = time.perf_counter(), time.process_time()
                row = one_run(
                    task=task, key=key, seed=args.seeds[0], iterations=ITERATIONS[task], config=ActiveConfig()
                )
                print(
                    task,
                    key,
                    f"wall {time.perf_counter() - start:.1f} s, cpu {time.process_time() - cpu:.1f} s,",
                    f"final {row['final']:.3f}, queries {row['queries']}",
                    flush=True,
                )
        return
    sections = ["offline", "loop", "transfer"] if args.section == "all" else [args.section]
    if args.offline_logs:  # the offline table from the log lines of offline runs
        results = offline_from_logs(args.offline_logs)
        write({"offline": (offline_text(results), results)})
        return
    if "offline" in sections:
        write({"offline": section_offline(args)})
    if args.section == "extrapolation":
        write({"extrapolation": section_extrapolation(args)})
        return
    payload = None
    if "loop" in sections and args.dev:  # development seeds: the table printed, the results untouched
        print(loop_table(loop_rows(args))[0])
        return
    if "loop" in sections:
        text, payload = loop_table(loop_rows(args))
        slim = {t: {k: {**v, "runs": None} for k, v in p["rows"].items()} for t, p in payload.items()}
        write({"loop": merge_loop(text, slim)})
    if "transfer" in sections:
        if payload is None:  # the box rows for the title, from the loop section's saved results
            saved = (
                json.loads((RESULTS / "raw_outcomes.json").read_text())
                if (RESULTS / "raw_outcomes.json").exists()
                else {}
            )
            payload = {t: {"rows": rows} for t, rows in saved.get("loop", {}).get("payload", {}).items()}
        rows = transfer_rows(args)
        write({"transfer": transfer_table(rows, TRANSFER_SOURCE, payload)})


if __name__ == "__main__":
    main()


__all__ = ["MODELS", "loop_table", "one_run", "section_offline"]
