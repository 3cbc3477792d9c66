"""What the benchmarks share: the machine they ran on, threads, timing, result files, and the
harness of the active-reward-learning benchmarks (one cached learner run, a batch of them in
parallel, the acquisition table).

The learner runs are the library's (:class:`rewardgp.active.ActiveRewardLearner` driven by
:func:`rewardgp.experiments.active.run_learner`, task and rater built by the experiment layer's
registry, so the rater's noise comes from :func:`rewardgp._seeds.rater_stream` as in the
trainer); what is added here is only the cache and the rows the tables are drawn from. The
library is imported where the harness needs it: the timing benchmarks' subprocesses import this
module for :func:`median_time` and measure their memory from there.
"""

from __future__ import annotations

import glob
import hashlib
import json
import math
import os
import platform
import re
import statistics
import time
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

if TYPE_CHECKING:
    from rewardgp.active import ActiveConfig
    from rewardgp.experiments.active import ActiveExperiment
    from rewardgp.policy import LinearGaussianPolicy

RESULTS = Path(__file__).parent / "results"


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def _cache_sizes() -> dict[str, str]:
    """Cache sizes of CPU 0 (``{"L1d": "48K", "L1i": "64K", "L2": "2048K", "L3": ...}``) from
    ``/sys``; L1 and L2 are per core, L3 is shared. Empty where ``/sys`` does not say."""
    sizes: dict[str, str] = {}
    for index in sorted(glob.glob("/sys/devices/system/cpu/cpu0/cache/index*")):
        try:
            level, kind, size = (Path(index, f).read_text().strip() for f in ("level", "type", "size"))
        except OSError:
            continue
        suffix = {"Data": "d", "Instruction": "i"}.get(kind, "")
        sizes[f"L{level}{suffix}"] = size
    return sizes


def machine_info() -> dict[str, Any]:
    """Where the numbers were measured: timings on two shared cores depend on all of it.

    Returns:
        ``cpu`` (the model name), ``cores`` (logical CPUs), ``caches`` (``{"L1d": "48K", ...}``),
        ``load_average`` (1, 5 and 15 minutes; ``None`` where the platform has none) and
        ``torch_threads``.
    """
    try:
        load: tuple[float, float, float] | None = os.getloadavg()
    except OSError:
        load = None
    return {
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "caches": _cache_sizes(),
        "load_average": load,
        "torch_threads": torch.get_num_threads(),
    }


def machine_text(info: dict[str, Any] | None = None) -> str:
    """:func:`machine_info` as the one line every benchmark prints and writes with its tables."""
    info = machine_info() if info is None else info
    caches = ", ".join(f"{k} {v}" for k, v in info["caches"].items()) or "caches unknown"
    load = "unknown" if info["load_average"] is None else " ".join(f"{x:.2f}" for x in info["load_average"])
    return (
        f"machine: {info['cpu']}, {info['cores']} logical CPUs; {caches}; load average (1, 5, 15 min) {load}; "
        f"torch threads {info['torch_threads']}"
    )


def results_machine(path: Path, *, redrawn: bool) -> str:
    """The machine line a results text at ``path`` starts with: this machine's, or where the
    tables are only redrawn from saved results, the line the text already has (the machine the
    runs were measured on)."""
    if redrawn and path.exists():
        first = path.read_text().split("\n", 1)[0]
        if "machine:" in first:
            return first
        return f"(redrawn from saved results; their machine was not recorded; this one) {machine_text()}"
    return machine_text()


def set_threads(n: int = 1) -> None:
    """Pin torch's thread count: on two shared cores the default can run 25-50x slower."""
    os.environ.setdefault("OMP_NUM_THREADS", str(n))
    torch.set_num_threads(n)


def median_time(fn: Callable[[], object], *, repeats: int = 5, warmup: int = 1) -> tuple[float, list[float]]:
    """Median wall time of ``fn`` over ``repeats`` runs after ``warmup`` runs; returns (median, all)."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), times


def mean_se(values: list[float]) -> tuple[float, float]:
    """Mean and standard error (``nan`` for one value)."""
    m = statistics.fmean(values)
    se = statistics.stdev(values) / math.sqrt(len(values)) if len(values) > 1 else math.nan
    return m, se


HISTORY_KEYS = ("iteration", "queries", "true_return", "predicted_return", "noise_std")


def slim(payload: Any, keys: tuple[str, ...] = HISTORY_KEYS) -> Any:
    """``payload`` with every run's per-iteration ``history`` cut to ``keys``.

    The full histories (REPS eta and KL, entropies, hyperparameters) stay in each run's
    directory (``history.json``, TensorBoard); the committed results keep what the tables
    and figures are drawn from.
    """
    if isinstance(payload, dict):
        return {
            k: [{f: h[f] for f in keys if f in h} for h in v]
            if k == "history" and isinstance(v, list)
            else slim(v, keys)
            for k, v in payload.items()
        }
    if isinstance(payload, list):
        return [slim(v, keys) for v in payload]
    return payload


def save(stem: str, text: str, payload: Any, *, machine: str | None = None) -> None:
    """Write ``results/STEM.txt`` (the machine's line, then ``text``) and ``results/STEM.json``
    (``payload``, histories slimmed); print ``text``."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"{stem}.txt").write_text(f"{machine or machine_text()}\n{text}\n")
    (RESULTS / f"{stem}.json").write_text(json.dumps(slim(payload), indent=1, default=str))
    print(text)


def with_acquisition(base: ActiveConfig, name: str) -> ActiveConfig:
    """``base`` asking by ``name``: an acquisition function's name, or a mode of the loop
    (``random``, ``all``, ``oracle``), which is not an acquisition function."""
    from rewardgp.active import MODES

    if name in MODES:
        return replace(base, mode=name)
    return replace(base, mode="active", acquisition=name)


def label(config: ActiveConfig) -> str:
    """The acquisition function's name in mode ``active``, else the mode (as ``ActiveExperiment.label``)."""
    return config.acquisition if config.mode == "active" else config.mode


def run_tag(name: str, config: ActiveConfig, *, noise: float | None = None, reward_model: str | None = None) -> str:
    """A run directory's name that changes whenever what the run does does (runs are resumable caches)."""
    key = json.dumps({"config": asdict(config), "noise": noise, "reward_model": reward_model}, sort_keys=True)
    return f"{re.sub(r'[^A-Za-z0-9_.=+-]+', '_', name)}-{hashlib.sha1(key.encode()).hexdigest()[:8]}"


def experiment(
    task: str,
    config: ActiveConfig,
    *,
    seed: int = 0,
    iterations: int = 1,
    noise: float | None = None,
    reward_model: str | None = None,
    run_dir: Path | None = None,
) -> ActiveExperiment:
    """The library's description of one benchmark run: ``task`` is ``via_point``, ``pendulum``,
    ``grasp`` or ``grasp:OBJECT``; ``noise`` the programmed expert's (``None``: its default)."""
    from rewardgp.experiments.active import ActiveExperiment

    name, _, obj = task.partition(":")
    return ActiveExperiment(
        **asdict(config),
        task=name,
        **({"object": obj} if obj else {}),
        seed=seed,
        iterations=iterations,
        rater_noise=noise,
        reward_model=reward_model,
        run_dir=None if run_dir is None else str(run_dir),
        oracle=False,
        plot_every=0,
        progress=False,
    )


def make_task(task: str) -> Any:
    """The task ``task`` names (see :func:`experiment`), built by the experiment layer's registry."""
    from rewardgp.active import ActiveConfig
    from rewardgp.experiments.registry import make_task as _registry_task

    return _registry_task(experiment(task, ActiveConfig(mode="oracle")))


def mean_policy(policy: LinearGaussianPolicy) -> LinearGaussianPolicy:
    """The policy's mean ``W phi(s)`` without exploration (a deterministic policy)."""
    from rewardgp.policy import LinearGaussianPolicy

    return LinearGaussianPolicy(
        weights=policy.weights, covariance=1e-12 * torch.eye(policy.parameter_dim, dtype=policy.weights.dtype)
    )


def one_run(
    *,
    task: str,
    config: ActiveConfig,
    seed: int,
    iterations: int,
    root: Path,
    name: str | None = None,
    noise: float | None = None,
    reward_model: str | None = None,
) -> dict[str, Any]:
    """One learner run (its own process when parallel), cached in its run directory.

    The run directory ``root/TASK/TAG/seedSEED`` (:func:`run_tag`) keeps a checkpoint after every
    iteration: a second call with the same arguments resumes it and, finished, only reads it back;
    one with more ``iterations`` continues it. The final reward model is saved there too
    (``reward_model.pt``, for reward transfer). A run that fails with a ``RuntimeError`` or
    ``ValueError`` (a diverging variant) is a row with its error, not a crash; a run directory
    that cannot be resumed (another configuration, a damaged checkpoint) still raises.

    Args:
        task: ``via_point``, ``pendulum``, ``grasp`` or ``grasp:OBJECT``.
        config: The loop.
        seed: The run's seed (the rater's noise from :func:`rewardgp._seeds.rater_stream`).
        iterations: Policy updates.
        root: The benchmark's folder of run directories.
        name: The table row's label (``None``: :func:`label` of ``config``).
        noise: The programmed expert's noise (``None``: its default); no rater in mode ``oracle``.
        reward_model: A saved reward model to start from (reward transfer).

    Returns:
        The row: ``task``, ``name``, ``run`` (the tag), ``seed``, ``config``, ``noise``,
        ``reward_model``, ``initial`` (the initial policy's true return), ``history``, ``final``
        (the last true return), ``final_mean_policy`` (the final policy's mean, no exploration),
        ``queries``, ``model_path``, ``seconds`` (of this call), and ``error`` if it failed.
    """
    from rewardgp.active import ActiveRewardLearner
    from rewardgp.experiments.active import run_learner
    from rewardgp.experiments.registry import make_rater
    from rewardgp.experiments.registry import make_task as _registry_task
    from rewardgp.experiments.rundir import RunDirectoryError
    from rewardgp.logging import CheckpointError
    from rewardgp.models.io import load_reward_model, save_reward_model

    set_threads(1)
    name = label(config) if name is None else name
    tag = run_tag(name, config, noise=noise, reward_model=reward_model)
    run_dir = root / task.replace(":", "_") / tag / f"seed{seed}"
    spec = experiment(
        task, config, seed=seed, iterations=iterations, noise=noise, reward_model=reward_model, run_dir=run_dir
    )
    built = _registry_task(spec)
    rater = None if config.mode == "oracle" else make_rater(spec, built)
    model = None if reward_model is None else load_reward_model(reward_model)
    learner = ActiveRewardLearner(built, rater, config, seed=seed, reward_model=model)
    row: dict[str, Any] = {
        "task": task,
        "name": name,
        "run": tag,
        "seed": seed,
        "config": asdict(config),
        "noise": noise,
        "reward_model": reward_model,
    }
    start = time.perf_counter()
    try:
        history, initial = run_learner(
            learner, iterations=iterations, run_dir=run_dir, resume=True, tag=name, progress=False
        )
    except (RunDirectoryError, CheckpointError):
        raise
    except (RuntimeError, ValueError) as err:  # a diverging variant is a result, not a crash
        return {
            **row,
            "error": f"{type(err).__name__}: {err}"[:200],
            "initial": learner.evaluate(),
            "history": [],
            "final": math.nan,
            "final_mean_policy": math.nan,
            "queries": learner.num_queries,
            "model_path": None,
            "seconds": time.perf_counter() - start,
        }
    model_path = None
    if learner.model is not None:
        model_path = str(save_reward_model(learner.model, run_dir / "reward_model.pt"))
    return {
        **row,
        "initial": initial,
        "history": history,
        "final": history[-1]["true_return"],
        "final_mean_policy": learner.evaluate(mean_policy(learner.policy)),
        "queries": learner.num_queries,
        "model_path": model_path,
        "seconds": time.perf_counter() - start,
    }


def run_all(jobs: list[dict[str, Any]], workers: int, *, attempts: int = 3) -> list[dict[str, Any]]:
    """:func:`one_run` of each job (its keyword arguments), in ``workers`` processes (joblib).

    A killed worker costs only its unfinished iterations (runs resume from their checkpoints),
    so the batch is tried again, up to ``attempts`` times.
    """
    if workers <= 1:
        return [one_run(**job) for job in jobs]
    from joblib import Parallel, delayed
    from joblib.externals.loky.process_executor import TerminatedWorkerError

    for attempt in range(attempts):
        try:
            return Parallel(n_jobs=workers, verbose=5)(delayed(one_run)(**job) for job in jobs)
        except TerminatedWorkerError as err:
            if attempt == attempts - 1:
                raise
            print(f"a worker was terminated ({err.__class__.__name__}); resuming the batch")
    raise AssertionError("unreachable")


def oracle_runs(
    task: str, base: ActiveConfig, seeds: list[int], iterations: int, workers: int, *, root: Path
) -> dict[int, dict[str, Any]]:
    """The oracle's run of each seed (REPS on the true reward, the ceiling a gap is closed to), cached under ``root``."""
    config = with_acquisition(base, "oracle")
    jobs = [
        {
            "task": task,
            "config": config,
            "seed": s,
            "iterations": iterations,
            "root": root,
            "name": "oracle",
            "noise": None,
        }
        for s in seeds
    ]
    return {r["seed"]: r for r in run_all(jobs, workers)}


def summarise(rows: list[dict[str, Any]], oracle: dict[int, dict[str, Any]]) -> list[dict[str, Any]]:
    """Per row label: final return (mean, se), ratings asked, ratings until 95 %, gap closed
    (against the oracle run of the same seed)."""
    from rewardgp.experiments.active import ratings_to_close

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
            to95.append(ratings_to_close(r["history"], initial=r["initial"], target=target))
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
    """:func:`summarise`'s table as text under ``title``."""
    head = f"{'configuration':34} {'seeds':>5} {'final true return':>20} {'ratings':>8} {'gap closed':>11} {'min gap':>8} {'ratings to 95%':>15} {'reached':>8}"
    lines = [title, head, "-" * len(head)]
    for t in table:
        r95 = "-" if t["ratings_to_95_median"] is None else f"{t['ratings_to_95_median']:.0f}"
        lines.append(
            f"{t['name']:34} {t['seeds']:>5} {t['final_mean']:>11.4f} ± {t['final_se']:<6.4f} {t['queries_mean']:>8.1f} "
            f"{t['gap_closed_mean']:>11.3f} {t['gap_closed_min']:>8.3f} {r95:>15} {t['reached_95']:>8}"
        )
    return "\n".join(lines)
