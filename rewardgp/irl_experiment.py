"""The IRL experiment protocol of Levine et al. 2011, Sec. 6, as one callable.

A random world from the seed, demonstrations sampled from the soft-optimal policy of its true
reward, the learner (MaxEnt IRL or GPIRL), and the expected value difference of the learned
reward in the training world and in new random worlds read off their features. The trainer
(``python -m trainers.irl``), ``benchmarks/irl_evd.py`` and notebooks call :func:`run_irl`.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from rewardgp.irl.demonstrations import Demonstration, sample_demonstrations
from rewardgp.irl.gpirl import GPIRLConfig, gpirl
from rewardgp.irl.maxent import maxent_irl
from rewardgp.irl.metrics import expected_value_difference
from rewardgp.irl.soft_vi import soft_value_iteration
from rewardgp.logging import RunLogger

METHODS = ("maxent", "gpirl")
ENVS = ("objectworld", "highway")


@dataclass(frozen=True)
class IRLProtocol:
    """One experiment of the NIPS 2011 protocol (what ``trainers.irl`` runs).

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
        inducing: GPIRL: demonstrated states plus random ones up to this many.
        restarts: GPIRL: random starts of the inducing rewards.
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
    inducing: int = 64
    restarts: int = 5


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


def build_world(env: str, size: int, *, generator: torch.Generator, determinism: float, discount: float) -> Any:
    """A random world by name: an ``ObjectWorld`` or a ``Highway`` (both have ``mdp``,
    ``features``, ``reward`` and ``describe()``)."""
    if env == "objectworld":
        from rewardgp.tasks.objectworld import objectworld

        return objectworld(size, determinism=determinism, discount=discount, generator=generator)
    if env == "highway":
        from rewardgp.tasks.highway import highway

        # The toolkit's traffic density: 17 civilian and 3 police vehicles on 32 cells.
        cars = (round(17 * size / 32), max(1, round(3 * size / 32)))
        return highway(size, num_cars=cars, determinism=determinism, discount=discount, generator=generator)
    raise ValueError(f"env must be one of {ENVS}; got {env!r}")


def run_irl(cfg: IRLProtocol, *, logger: RunLogger | None = None) -> IRLRun:
    """One run of the protocol; writes no files (``trainers.irl`` writes the run directory)."""
    if cfg.method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}; got {cfg.method!r}")
    if cfg.demos < 1 or cfg.transfers < 0:
        raise ValueError(f"demos must be >= 1 and transfers >= 0; got {cfg.demos}, {cfg.transfers}")
    generator = torch.Generator().manual_seed(cfg.seed)
    world = build_world(cfg.env, cfg.size, generator=generator, determinism=cfg.determinism, discount=cfg.discount)
    length = cfg.demo_length or (8 if cfg.env == "objectworld" else 32)
    expert = soft_value_iteration(world.mdp, world.reward).policy
    demos = sample_demonstrations(world.mdp, expert, num_trajectories=cfg.demos, horizon=length, generator=generator)
    start = time.perf_counter()
    if cfg.method == "maxent":
        result = maxent_irl(world.mdp, world.features, demos)
        objective = [-v for v in result.optimization.values]
    else:

        def callback(stage: str, index: int, value: float) -> None:
            if logger is not None and stage == "start":
                logger.scalars({"gpirl/log_posterior_per_start": value}, index)

        config = GPIRLConfig(inducing_count=cfg.inducing, initial_rewards=cfg.restarts)
        result = gpirl(world.mdp, world.features, demos, config=config, generator=generator, callback=callback)
        objective = [-v for v in result.optimization.values]
        if logger is not None:
            for index, value in enumerate(result.start_values):
                logger.scalars({"gpirl/log_posterior_per_restart": value}, index)
    fit_seconds = time.perf_counter() - start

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
        "objective": objective[-1] if objective else None,
        "states": world.mdp.num_states,
        "features": int(world.features.shape[1]),
        "reward_rows": ["train"] + [f"transfer_{k}" for k in range(cfg.transfers)],
        "config": asdict(cfg),
    }
    return IRLRun(summary=summary, worlds=worlds, learned=learned, demonstrations=demos, result=result)
