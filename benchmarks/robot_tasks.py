"""Robot tasks in MuJoCo (issue 7): simulation cost, acquisition functions, reward transfer.

Sections (run one or all):

- ``timing``: milliseconds per rollout of every grasp object and of the pendulum (batched over
  a pool of ``MjData``, medians of several runs), the coarse 10 ms step against 5 ms (grasp
  quality of the same rollouts), a stability check over wide random grasps, and each task's
  initial reward spread and the programmed expert's default noise.
- ``acquisitions``: the table of the via-point benchmark (``benchmarks/active_reward.py``) for
  grasping (the medium box) and the pendulum swing-up: PI, EI, UCB, EPD, random (and GP-Hedge
  and ``all``) over seeds, with the loop's default configuration: final true return (mean and
  standard error), ratings asked, gap to the oracle closed, ratings until 95 % of it.
- ``transfer``: the grasp reward learned on the medium box (the UCB runs of ``acquisitions``,
  one per seed) starts learning on other objects: with no new ratings, with the lambda rule
  asking as it sees fit, and against learning the object from scratch; and the same source
  ratings under a deep-kernel GP, transferred with no new ratings.

Usage: ``python -m benchmarks.robot_tasks --section all --seeds 5 --workers 2``. Runs are cached
under ``runs/benchmarks/robot_tasks`` (resumable, keyed by their configuration); results go to
``benchmarks/results/robot_tasks_SECTION.txt`` and ``.json``, the figure to ``robot_tasks.png``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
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
    median_time,
    run_all,
    save,
    set_threads,
    summarise,
    with_acquisition,
)
from rewardgp.active import ActiveConfig
from rewardgp.experiments.active import ratings_to_close

RUNS = Path("runs/benchmarks/robot_tasks")
SOURCE_OBJECT = "box_medium"
TARGET_OBJECTS = ("box_small", "box_large", "cylinder_medium", "sphere_medium")
ITERATIONS = {"grasp": 25, "pendulum": 60}
ACQUISITIONS = ("pi", "ei", "ucb", "epd", "random", "hedge", "all")


def job(
    task_name: str,
    name: str,
    config: ActiveConfig,
    seed: int,
    iterations: int,
    noise: float,
    reward_model: str | None = None,
) -> dict[str, Any]:
    """:func:`benchmarks._common.one_run`'s arguments for a run of this benchmark.

    The programmed expert rates with the true reward (0-10 here) plus noise, not clipped onto
    ``[0, 10]``: clipped, two failed grasps are both rated exactly 0, and a GP fitted to two
    equal ratings is flat and certain, so the lambda rule never asks again and the run is lost
    (2 of 5 seeds for every acquisition function in a first version of this benchmark).
    """
    return {
        "task": task_name,
        "name": name,
        "config": config,
        "seed": seed,
        "iterations": iterations,
        "root": RUNS,
        "noise": noise,
        "reward_model": reward_model,
    }


def expert_noise(task_name: str) -> tuple[float, float, float]:
    """``(initial mean, initial std, default noise)`` of the programmed expert (5000 rollouts)."""
    from rewardgp.raters.expert import DEFAULT_NOISE_FRACTION, initial_reward_spread

    mean, std = initial_reward_spread(make_task(task_name))
    return mean, std, DEFAULT_NOISE_FRACTION * std


def noise_levels() -> dict[str, float]:
    """The experts' default noise per task, measured once and cached in the results folder."""
    path = RESULTS / "robot_tasks_noise.json"
    if path.exists():
        return json.loads(path.read_text())
    levels = {
        name: expert_noise(name)[2] for name in ["pendulum", *(f"grasp:{o}" for o in (SOURCE_OBJECT, *TARGET_OBJECTS))]
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(levels, indent=1))
    return levels


# --------------------------------------------------------------------------- timing


def section_timing(args) -> None:
    import numpy as np

    from rewardgp.tasks.grasp import OBJECTS, GraspTask
    from rewardgp.tasks.pendulum import PendulumTask

    set_threads(1)
    g = torch.Generator().manual_seed(0)

    def sample(task, n, scale=1.0):
        W0, Sigma0 = task.initial_policy()
        contexts = task.sample_contexts(n, generator=g)
        noise = torch.randn(n, W0.shape[0], generator=g, dtype=W0.dtype)
        return contexts, task.context_features(contexts) @ W0.T + scale * noise @ torch.linalg.cholesky(Sigma0).T

    lines = ["Simulation cost: milliseconds per rollout, median of 5 runs (after one warm-up); one thread unless said"]
    lines.append(f"{'task':18} {'steps':>5} {'batch 1':>8} {'batch 30':>9} {'batch 100':>10} {'100, 2 thr':>11}")
    payload: dict[str, Any] = {"ms_per_rollout": {}}
    tasks = {f"grasp:{name}": GraspTask(name) for name in OBJECTS}
    tasks["pendulum"] = PendulumTask()
    for name, task in tasks.items():
        row = {}
        for n in (1, 30, 100):
            c, p = sample(task, n)
            t, _ = median_time(lambda c=c, p=p, task=task: task.execute(c, p), repeats=5)
            row[n] = 1000 * t / n
        two = GraspTask(name.split(":")[1], threads=2) if name.startswith("grasp") else PendulumTask(threads=2)
        c, p = sample(two, 100)
        t, _ = median_time(lambda c=c, p=p, two=two: two.execute(c, p), repeats=5)
        row["100x2"] = 1000 * t / 100
        payload["ms_per_rollout"][name] = row
        lines.append(
            f"{name:18} {task.steps:>5} {row[1]:>8.2f} {row[30]:>9.2f} {row[100]:>10.2f} {row['100x2']:>11.2f}"
        )
    lines.append("(2 threads on a machine whose 2 cores are shared with other work: no gain expected there)")

    # The coarse step against a finer one, on the same initial-policy rollouts.
    lines.append("")
    lines.append("Timestep: grasp quality at 10 ms against 5 ms, 300 initial-policy rollouts per object")
    lines.append(f"{'object':16} {'corr.':>6} {'mean |dQ|':>10} {'held agree':>11} {'ms 10 ms':>9} {'ms 5 ms':>8}")
    payload["timestep"] = {}
    for name in ("box_medium", "cylinder_medium", "sphere_medium"):
        coarse, fine = GraspTask(name), GraspTask(name, timestep=0.005, record_every=4)
        c, p = sample(coarse, 300)
        start = time.perf_counter()
        qc = coarse.grasp_quality(coarse.execute(c, p))
        mid = time.perf_counter()
        qf = fine.grasp_quality(fine.execute(c, p))
        end = time.perf_counter()
        corr = float(torch.corrcoef(torch.stack([qc["quality"], qf["quality"]]))[0, 1])
        dq = float((qc["quality"] - qf["quality"]).abs().mean())
        agree = float(((qc["held"] > 0.5) == (qf["held"] > 0.5)).double().mean())
        ms = (1000 * (mid - start) / 300, 1000 * (end - mid) / 300)
        payload["timestep"][name] = {"corr": corr, "mean_abs_diff": dq, "held_agree": agree, "ms": ms}
        lines.append(f"{name:16} {corr:>6.3f} {dq:>10.3f} {agree:>11.3f} {ms[0]:>9.2f} {ms[1]:>8.2f}")

    # Stability: wide random grasps (3x the initial exploration) must not blow up.
    lines.append("")
    lines.append("Stability: 1000 grasps at 3x the initial exploration per object: object height and speed extremes")
    lines.append("(below rest: a box tipped over, or an object pressed into the table by the pads from above, which")
    lines.append(" MuJoCo's soft contacts let a light object do by up to about 1 cm under the base's 20 N force limit)")
    payload["stability"] = {}
    for name in OBJECTS:
        task = GraspTask(name)
        c, p = sample(task, 1000, scale=3.0)
        qpos, _ = task.simulate(c, p)
        z = qpos[..., 2]
        speed = np.linalg.norm(np.diff(qpos[..., 0:3], axis=1), axis=-1).max() / task.timestep
        finite = bool(np.isfinite(qpos).all())
        payload["stability"][name] = {"z_min": float(z.min()), "z_max": float(z.max()), "speed": float(speed)}
        lines.append(
            f"{name:16} finite {finite}  object centre z in [{z.min():.3f}, {z.max():.3f}] m (at rest "
            f"{task.object.height:.3f})  top speed {speed:.2f} m/s"
        )

    # What a learner starts from, and the expert's noise.
    lines.append("")
    lines.append("Initial policies (5000 rollouts) and the programmed expert's default noise (7.5 % of the spread)")
    payload["initial"] = {}
    for name in ["pendulum", *(f"grasp:{o}" for o in OBJECTS)]:
        mean, std, noise = expert_noise(name)
        payload["initial"][name] = {"mean": mean, "std": std, "noise": noise}
        lines.append(f"{name:22} true return {mean:6.3f} +- {std:5.3f}   expert noise {noise:.4f}")
    task = PendulumTask()
    lines.append(
        f"pendulum: gravity torque m g l = {task.mass * 9.81 * task.length:.2f} N m, motor limit {task.max_torque} N m"
    )
    save("robot_tasks_timing", "\n".join(lines), payload)


# --------------------------------------------------------------------------- acquisitions


def acquisition_rows(args, task_name: str, noise: float) -> tuple[list[dict], dict[int, dict]]:
    base = ActiveConfig()
    seeds = list(range(args.seed_offset, args.seed_offset + args.seeds))
    iterations = ITERATIONS[task_name.split(":")[0]]
    oracle_cfg = with_acquisition(base, "oracle")
    jobs = [job(task_name, "oracle", oracle_cfg, s, iterations, noise) for s in seeds]
    names = ACQUISITIONS if args.all_acquisitions else ACQUISITIONS[:5]
    jobs += [job(task_name, a, with_acquisition(base, a), s, iterations, noise) for a in names for s in seeds]
    rows = run_all(jobs, args.workers)
    oracle = {r["seed"]: r for r in rows if r["name"] == "oracle"}
    return [r for r in rows if r["name"] != "oracle"], oracle


def section_acquisitions(args) -> None:
    noise = noise_levels()
    text, payload = [], {}
    for task_name in (f"grasp:{SOURCE_OBJECT}", "pendulum"):
        rows, oracle = acquisition_rows(args, task_name, noise[task_name])
        table = summarise(rows, oracle)
        o_final = mean_se([o["final"] for o in oracle.values()])
        init = statistics.fmean(r["initial"] for r in rows)
        iterations = ITERATIONS[task_name.split(":")[0]]
        seconds = statistics.fmean(r["seconds"] for r in rows)
        title = (
            f"{task_name}: {iterations} iterations x {ActiveConfig().rollouts_per_iteration} rollouts, "
            f"{args.seeds} seeds, expert noise {noise[task_name]:.4f} (true reward 0-10, not clipped); initial true return "
            f"{init:.3f}, oracle {o_final[0]:.3f} ± {o_final[1]:.3f}; {seconds:.0f} s per run"
        )
        text.append(format_table(table, title))
        payload[task_name] = {"table": table, "runs": rows, "oracle": list(oracle.values())}
    save("robot_tasks_acquisitions", "\n\n".join(text), payload)
    plot(payload, None)


# --------------------------------------------------------------------------- transfer


def deep_kernel_source(path: str, seed: int) -> str:
    """The source's ratings under a deep-kernel GP (fitted here, saved beside the source model)."""
    from rewardgp.models import DeepKernelRewardGP
    from rewardgp.models.io import load_reward_model, save_reward_model

    out = Path(path).with_name("deep_kernel_model.pt")
    if not out.exists():
        source = load_reward_model(path)
        model = DeepKernelRewardGP(source.outcomes, source.ratings, generator=torch.Generator().manual_seed(seed)).fit()
        save_reward_model(model, out)
    return str(out)


def section_transfer(args) -> None:
    noise = noise_levels()
    seeds = list(range(args.seed_offset, args.seed_offset + args.seeds))
    base = ActiveConfig()
    source_task = f"grasp:{SOURCE_OBJECT}"
    sources = run_all(
        [job(source_task, "ucb", base, s, ITERATIONS["grasp"], noise[source_task]) for s in seeds], args.workers
    )
    source_path = {r["seed"]: r["model_path"] for r in sources}
    deep_path = {s: deep_kernel_source(source_path[s], s) for s in seeds}
    iterations = args.transfer_iterations
    zero = replace(base, max_queries_per_iteration=0)
    jobs = []
    for obj in TARGET_OBJECTS:
        t, n = f"grasp:{obj}", noise[f"grasp:{obj}"]
        for s in seeds:
            jobs += [
                job(t, "oracle", with_acquisition(base, "oracle"), s, iterations, n),
                job(t, "scratch", base, s, iterations, n),
                job(t, "transfer0", zero, s, iterations, n, source_path[s]),
                job(t, "transfer", base, s, iterations, n, source_path[s]),
                job(t, "deep0", zero, s, iterations, n, deep_path[s]),
            ]
    rows = run_all(jobs, args.workers)
    labels = {
        "scratch": "from scratch (UCB, default loop)",
        "transfer0": "transferred, 0 new ratings",
        "transfer": "transferred + lambda rule (UCB)",
        "deep0": "deep kernel transferred, 0 new",
        "oracle": "oracle (true reward)",
    }
    src_final = mean_se([r["final"] for r in sources])
    src_q = statistics.fmean(r["queries"] for r in sources)
    lines = [
        f"Reward transfer: source {SOURCE_OBJECT} ({ITERATIONS['grasp']} iterations of UCB: final quality "
        f"{src_final[0]:.2f} ± {src_final[1]:.2f} with {src_q:.1f} ratings, one source model per seed); "
        f"{iterations} iterations on each target, seeds {seeds[0]}-{seeds[-1]}",
        f"{'target':16} {'learner':34} {'ratings':>8} {'final quality':>16} {'gap closed':>11} {'ratings to 95%':>15}",
    ]
    payload: dict[str, Any] = {"sources": sources, "targets": {}}
    for obj in TARGET_OBJECTS:
        mine = [r for r in rows if r["task"] == f"grasp:{obj}"]
        oracle = {r["seed"]: r for r in mine if r["name"] == "oracle"}
        initial = statistics.fmean(r["initial"] for r in mine)
        payload["targets"][obj] = {"initial": initial, "rows": {}}
        lines.append(f"{obj:16} {'initial policy':34} {'':>8} {initial:>9.2f}")
        for key, label in labels.items():
            runs = [r for r in mine if r["name"] == key]
            m, se = mean_se([r["final"] for r in runs])
            queries = statistics.fmean(r["queries"] for r in runs)
            gaps = [(r["final"] - r["initial"]) / (oracle[r["seed"]]["final"] - r["initial"]) for r in runs]
            to95 = [
                ratings_to_close(r["history"], initial=r["initial"], target=oracle[r["seed"]]["final"]) for r in runs
            ]
            reached = [v for v in to95 if v is not None]
            r95 = f"{statistics.median(reached):.0f} ({len(reached)}/{len(runs)})" if reached else f"- (0/{len(runs)})"
            q = "-" if key == "oracle" else f"{queries:.1f}"
            lines.append(f"{'':16} {label:34} {q:>8} {m:>9.2f} ± {se:<4.2f} {statistics.fmean(gaps):>11.3f} {r95:>15}")
            payload["targets"][obj]["rows"][key] = {
                "final_mean": m,
                "final_se": se,
                "queries_mean": queries,
                "gap_closed_mean": statistics.fmean(gaps),
                "finals": [r["final"] for r in runs],
                "queries": [r["queries"] for r in runs],
            }
    lines.append(
        "ratings of a transferred learner count only the new ones; the source's are in the source column above"
    )
    save("robot_tasks_transfer", "\n".join(lines), payload)
    acquisitions = RESULTS / "robot_tasks_acquisitions.json"
    plot(json.loads(acquisitions.read_text()) if acquisitions.exists() else None, payload)


# --------------------------------------------------------------------------- figure


def plot(acquisitions: dict | None, transfer: dict | None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = RESULTS / "robot_tasks.png"
    if acquisitions is None:
        saved = RESULTS / "robot_tasks_acquisitions.json"
        acquisitions = json.loads(saved.read_text()) if saved.exists() else None
    if transfer is None:
        saved = RESULTS / "robot_tasks_transfer.json"
        transfer = json.loads(saved.read_text()) if saved.exists() else None
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.2))
    for ax, task_name in zip(axes[:2], (f"grasp:{SOURCE_OBJECT}", "pendulum"), strict=True):
        if acquisitions is None or task_name not in acquisitions:
            ax.set_axis_off()
            continue
        data = acquisitions[task_name]
        names = sorted({r["name"] for r in data["runs"]})
        for name in names:
            runs = [r for r in data["runs"] if r["name"] == name and r["history"]]
            if not runs:
                continue
            curve = torch.tensor([[h["true_return"] for h in r["history"]] for r in runs]).mean(0)
            ax.plot(range(1, len(curve) + 1), curve, label=name)
        o = torch.tensor([[h["true_return"] for h in r["history"]] for r in data["oracle"] if r["history"]]).mean(0)
        ax.plot(range(1, len(o) + 1), o, "k--", label="oracle")
        ax.set(xlabel="iteration", ylabel="true return (0-10, mean over seeds)", title=task_name)
        ax.legend(fontsize=7)
    ax = axes[2]
    if transfer is not None:
        keys = ["scratch", "transfer0", "transfer", "deep0", "oracle"]
        objects = list(transfer["targets"])
        width = 0.8 / len(keys)
        for k, key in enumerate(keys):
            means = [transfer["targets"][o]["rows"][key]["final_mean"] for o in objects]
            ses = [transfer["targets"][o]["rows"][key]["final_se"] for o in objects]
            xs = [i + (k - 2) * width for i in range(len(objects))]
            ax.bar(xs, means, width, yerr=ses, label=key, capsize=2)
        inits = [transfer["targets"][o]["initial"] for o in objects]
        ax.scatter(range(len(objects)), inits, marker="_", s=400, color="k", label="initial", zorder=3)
        ax.set_xticks(range(len(objects)), objects, fontsize=8)
        ax.set(ylabel="final true grasp quality", title=f"transfer from {SOURCE_OBJECT}")
        ax.legend(fontsize=7)
    else:
        ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--section", default="all", choices=["all", "timing", "acquisitions", "transfer", "plot"])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--seed-offset", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--transfer-iterations", type=int, default=20)
    parser.add_argument("--all-acquisitions", action="store_true", help="also GP-Hedge and 'all' in the table")
    args = parser.parse_args()
    set_threads(1)
    print(machine_text())
    sections = ["timing", "acquisitions", "transfer"] if args.section == "all" else [args.section]
    for section in sections:
        if section == "timing":
            section_timing(args)
        elif section == "acquisitions":
            section_acquisitions(args)
        elif section == "transfer":
            section_transfer(args)
        elif section == "plot":
            plot(None, None)


if __name__ == "__main__":
    main()
