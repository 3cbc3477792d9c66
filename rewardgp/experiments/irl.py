"""The tabular IRL protocol of Levine et al. 2011, Sec. 6: worlds, demonstrations, the fit, EVD.

A random world from the seed, demonstrations sampled from the soft-optimal policy of its true
reward, the learner (MaxEnt IRL or GPIRL), and the expected value difference of the learned
reward in the training world and in new random worlds read off their features.
:func:`run_protocol` does the work and writes nothing (``benchmarks/irl_evd.py`` and the
notebooks call it); :func:`run` also writes the run directory: TensorBoard events (the
objective per evaluation of the final optimisation, GPIRL's objective per restart, the EVDs,
the learned and true rewards as images), ``summary.json``, ``world.json`` (every world's full
description: rebuild one with ``objectworld_from_description`` / ``highway_from_description``),
``reward.npy`` (``(1 + transfers) x S``: the learned reward per state in the training world,
then in each transfer world) and ``true_reward.npy`` (the same layout, the true rewards).
``python -m trainers.irl`` takes every field of :class:`IRLExperiment` as a ``key=value`` override.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rewardgp._registry import Registry
from rewardgp.irl.demonstrations import Demonstration, sample_demonstrations
from rewardgp.irl.gpirl import GPIRLConfig, gpirl
from rewardgp.irl.maxent import DEFAULT_L2, maxent_irl
from rewardgp.irl.metrics import expected_value_difference
from rewardgp.irl.soft_vi import soft_value_iteration
from rewardgp.logging import RunLogger, write_json

#: Random worlds by name: ``entry(size, *, generator, determinism, discount) -> world`` (a world has
#: ``mdp``, ``features``, ``reward`` and ``describe()``).
IRL_ENVS: Registry[Any] = Registry("IRL world")
#: Learners by name: ``entry(cfg, world, demos, *, generator, logger) -> (result, objective per evaluation)``
#: (a result has ``reward``, ``reward_for(features)`` and ``optimization``).
IRL_METHODS: Registry[Any] = Registry("IRL method")


@dataclass(frozen=True)
class IRLExperiment:
    """One run of the NIPS 2011 protocol (what ``trainers.irl`` runs).

    Attributes:
        method: ``maxent`` or ``gpirl``.
        env: ``objectworld`` or ``highway``.
        size: objectworld: N (N x N cells); highway: road length in cells.
        demos: Demonstrations sampled from the soft-optimal policy of the true reward.
        demo_length: Steps per demonstration; ``None``: 8 on objectworld, 32 on highway.
        transfers: New random worlds the learned reward is read off for, with no demonstrations.
        seed: Seeds the world, the demonstrations and the learner.
        determinism: The probability that an action does what it says.
        discount: The MDP's discount.
        l2: MaxEnt: the weight of the Gaussian prior ``l2/2 ||w||^2`` on the reward weights
            (:data:`rewardgp.irl.maxent.DEFAULT_L2`; 0 for none, as the toolkit).
        inducing: GPIRL: demonstrated states plus random ones up to this many.
        restarts: GPIRL: random starts of the inducing rewards.
        threads: torch's thread count.
        progress: Progress bars (a line every 30 s when stderr is a log file).
        run_dir: Where :func:`run` writes.
    """

    method: str = "gpirl"
    env: str = "objectworld"
    size: int = 32
    demos: int = 16
    demo_length: int | None = None
    transfers: int = 4
    seed: int = 0
    determinism: float = 0.7
    discount: float = 0.9
    l2: float = DEFAULT_L2
    inducing: int = 64
    restarts: int = 5
    threads: int = 1
    progress: bool = True
    run_dir: str = "runs/irl/run"

    def __post_init__(self) -> None:
        IRL_METHODS.check(self.method)
        IRL_ENVS.check(self.env)
        if self.demos < 1 or self.transfers < 0:
            raise ValueError(f"demos must be >= 1 and transfers >= 0; got {self.demos}, {self.transfers}")
        if self.size < 2:
            raise ValueError(f"size must be >= 2; got {self.size}")
        if not self.l2 >= 0:
            raise ValueError(f"l2 must be >= 0; got {self.l2}")
        if self.demo_length is not None and self.demo_length < 1:
            raise ValueError(f"demo_length must be >= 1 or None; got {self.demo_length}")


@dataclass(frozen=True)
class IRLRun:
    """What one run produced (what ``trainers.irl`` writes to the run directory).

    Attributes:
        summary: The ``summary.json`` content.
        worlds: The training world first, then the transfer worlds.
        learned: ``(1 + transfers) x S`` learned rewards, training world first.
        demonstrations: The demonstrations the learner saw.
        result: The learner's result object (``MaxEntResult`` or ``GPIRLResult``).
    """

    summary: dict[str, Any]
    worlds: list[Any]
    learned: torch.Tensor
    demonstrations: Demonstration
    result: Any


@IRL_ENVS.register("objectworld", help="Levine et al. 2011's objectworld, N x N cells (rewardgp.tasks.objectworld)")
def _objectworld(size: int, *, generator: torch.Generator, determinism: float, discount: float) -> Any:
    from rewardgp.tasks.objectworld import objectworld

    return objectworld(size, determinism=determinism, discount=discount, generator=generator)


@IRL_ENVS.register("highway", help="Levine et al. 2011's highway, a road of N cells (rewardgp.tasks.highway)")
def _highway(size: int, *, generator: torch.Generator, determinism: float, discount: float) -> Any:
    from rewardgp.tasks.highway import highway

    # The toolkit's traffic density: 17 civilian and 3 police vehicles on 32 cells.
    cars = (round(17 * size / 32), max(1, round(3 * size / 32)))
    return highway(size, num_cars=cars, determinism=determinism, discount=discount, generator=generator)


def build_world(env: str, size: int, *, generator: torch.Generator, determinism: float, discount: float) -> Any:
    """A random world by name (:data:`IRL_ENVS`, or an import path)."""
    return IRL_ENVS.get(env)(size, generator=generator, determinism=determinism, discount=discount)


@IRL_METHODS.register("maxent", help="MaxEnt IRL, linear in the features (Ziebart et al. 2008)")
def _maxent(
    cfg: IRLExperiment, world: Any, demos: Demonstration, *, generator: torch.Generator, logger: RunLogger | None
) -> tuple[Any, list[float]]:
    def log_objective(evaluation: int, value: float) -> None:
        if logger is not None:
            logger.scalars({"maxent/objective_per_evaluation": value}, evaluation)

    result = maxent_irl(world.mdp, world.features, demos, l2=cfg.l2, progress=cfg.progress, callback=log_objective)
    return result, [-v for v in result.optimization.values]


@IRL_METHODS.register("gpirl", help="GPIRL, a GP reward on the features (Levine et al. 2011)")
def _gpirl(
    cfg: IRLExperiment, world: Any, demos: Demonstration, *, generator: torch.Generator, logger: RunLogger | None
) -> tuple[Any, list[float]]:
    def callback(stage: str, index: int, value: float) -> None:
        if logger is not None and stage == "start":
            logger.scalars({"gpirl/log_posterior_per_start": value}, index)
        if logger is not None and stage == "evaluation":
            logger.scalars({"gpirl/objective_per_evaluation": value}, index)

    config = GPIRLConfig(inducing_count=cfg.inducing, initial_rewards=cfg.restarts)
    result = gpirl(
        world.mdp, world.features, demos, config=config, generator=generator, callback=callback, progress=cfg.progress
    )
    if logger is not None:
        for index, value in enumerate(result.start_values):
            logger.scalars({"gpirl/log_posterior_per_restart": value}, index)
    return result, [-v for v in result.optimization.values]


def run_protocol(cfg: IRLExperiment, *, logger: RunLogger | None = None) -> IRLRun:
    """One run of the protocol; writes no files (:func:`run` writes the run directory)."""
    generator = torch.Generator().manual_seed(cfg.seed)
    world = build_world(cfg.env, cfg.size, generator=generator, determinism=cfg.determinism, discount=cfg.discount)
    length = cfg.demo_length or (8 if cfg.env == "objectworld" else 32)
    expert = soft_value_iteration(world.mdp, world.reward).policy
    demos = sample_demonstrations(world.mdp, expert, num_trajectories=cfg.demos, horizon=length, generator=generator)
    start, start_process = time.perf_counter(), time.process_time()
    result, objective = IRL_METHODS.get(cfg.method)(cfg, world, demos, generator=generator, logger=logger)
    fit_seconds = time.perf_counter() - start
    fit_process_seconds = time.process_time() - start_process

    worlds = [world] + [
        build_world(cfg.env, cfg.size, generator=generator, determinism=cfg.determinism, discount=cfg.discount)
        for _ in range(cfg.transfers)
    ]
    learned = torch.stack([result.reward] + [result.reward_for(w.features) for w in worlds[1:]])
    evds = [float(expected_value_difference(w.mdp, w.reward, r)) for w, r in zip(worlds, learned, strict=True)]
    if logger is not None:
        for step, value in enumerate(objective):
            logger.scalars({"objective": value}, step)
        logger.scalars({"evd/train": evds[0]}, 0)
        for index, value in enumerate(evds[1:]):
            logger.scalars({"evd/transfer": value}, index)
    summary = {
        "method": cfg.method,
        "env": cfg.env,
        "size": cfg.size,
        "demos": cfg.demos,
        "demo_length": length,
        "seed": cfg.seed,
        "evd_train": evds[0],
        "evd_transfer": float(np.mean(evds[1:])) if evds[1:] else None,
        "evd_transfer_each": evds[1:],
        "fit_seconds": fit_seconds,
        "fit_process_seconds": fit_process_seconds,
        "objective": objective[-1] if objective else None,
        "states": world.mdp.num_states,
        "features": int(world.features.shape[1]),
        "reward_rows": ["train"] + [f"transfer_{k}" for k in range(cfg.transfers)],
        "config": asdict(cfg),
    }
    return IRLRun(summary=summary, worlds=worlds, learned=learned, demonstrations=demos, result=result)


def reward_image(world: Any, reward: torch.Tensor) -> Any:
    """A matplotlib figure of a per-state reward laid out as the world (objectworld's grid,
    highway's lanes by road cells, speeds side by side)."""
    import matplotlib.figure

    values = reward.detach().cpu().double()
    # objectworld: [y, x]; highway: rows lane-major by speed, columns the road's cells.
    grid = world.grid(values) if hasattr(world, "grid") else values.reshape(world.length, -1).T
    fig = matplotlib.figure.Figure(figsize=(4, 4 * grid.shape[0] / max(grid.shape[1], 1) + 0.6))
    ax = fig.add_subplot()
    image = ax.imshow(grid.numpy(), origin="lower", cmap="viridis", aspect="auto")
    fig.colorbar(image, ax=ax)
    ax.set_xticks([])
    ax.set_yticks([])
    return fig


def run(cfg: IRLExperiment) -> IRLRun:
    """Run the protocol and write ``cfg.run_dir`` (see the module docstring)."""
    torch.set_num_threads(cfg.threads)
    run_dir = Path(cfg.run_dir)
    with RunLogger(run_dir) as logger:
        out = run_protocol(cfg, logger=logger)
        for name, world, learned in zip(out.summary["reward_rows"], out.worlds, out.learned, strict=True):
            logger.figure(f"reward/{name}/learned", reward_image(world, learned), 0)
            logger.figure(f"reward/{name}/true", reward_image(world, world.reward), 0)
        logger.hparams(
            {k: v for k, v in asdict(cfg).items() if k not in ("run_dir", "progress", "threads")},
            {"evd_train": out.summary["evd_train"], "evd_transfer": out.summary["evd_transfer"] or float("nan")},
        )
    write_json(
        run_dir / "world.json",
        {"train": out.worlds[0].describe(), "transfer": [w.describe() for w in out.worlds[1:]]},
    )
    np.save(run_dir / "reward.npy", out.learned.detach().cpu().numpy())
    np.save(run_dir / "true_reward.npy", torch.stack([w.reward for w in out.worlds]).cpu().numpy())
    write_json(run_dir / "summary.json", out.summary)
    return out
