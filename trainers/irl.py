"""Inverse RL from demonstrations on tabular worlds: MaxEnt IRL or GPIRL, the NIPS 2011 protocol.

    python -m trainers.irl                                          # GPIRL, objectworld 32 x 32, 16 demos
    python -m trainers.irl method=maxent env=highway demos=8 seed=3
    python -m trainers.irl -m method=maxent,gpirl demos=4,16,64 seed=0,1 hydra/launcher=joblib

One run: build a random world from the seed, sample demonstrations from the soft-optimal
policy of its true reward (random starts; 8 steps on objectworld, 32 on highway), fit the
learner, and score the learned reward by the expected value difference (EVD) in the
training world and in ``transfers`` new random worlds of the same size, where the reward
is read off their features with no demonstrations (Levine et al. 2011, Sec. 6).

``run_dir`` receives TensorBoard events (``tensorboard --logdir RUN_DIR``: the objective
per evaluation of the final optimisation, GPIRL's objective per restart, the EVDs),
``summary.json``, ``world.json`` (every world's full description: grid or road, objects or
cars with their colours or types, transition noise, discount; rebuild one with
``objectworld_from_description`` / ``highway_from_description``), ``reward.npy``
(``(1 + transfers) x S``: the learned reward per state in the training world, then in each
transfer world) and ``true_reward.npy`` (the same layout, the true rewards).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rewardgp.irl.demonstrations import Demonstration, sample_demonstrations
from rewardgp.irl.gpirl import GPIRLConfig, gpirl
from rewardgp.irl.maxent import maxent_irl
from rewardgp.irl.metrics import expected_value_difference
from rewardgp.irl.soft_vi import soft_value_iteration
from rewardgp.logging import RunLogger, write_json
from trainers._app import hydra_main

METHODS = ("maxent", "gpirl")
ENVS = ("objectworld", "highway")


@dataclass
class IRLTrainerConfig:
    """The trainer's configuration; every field is a ``key=value`` override."""

    method: str = "gpirl"
    env: str = "objectworld"
    size: int = 32  # objectworld: N (N x N cells); highway: road length in cells
    demos: int = 16
    demo_length: int | None = None  # None: 8 on objectworld, 32 on highway (the paper's)
    transfers: int = 4
    seed: int = 0
    run_dir: str = "runs/irl/${env}_${method}_n${size}_d${demos}_s${seed}"
    determinism: float = 0.7
    discount: float = 0.9
    inducing: int = 64  # GPIRL: demonstrated states plus random ones up to this
    restarts: int = 5  # GPIRL: random starts of u
    threads: int = 1


@dataclass(frozen=True)
class IRLRun:
    """What one run produced (also what :func:`run` writes).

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


def run_irl(cfg: IRLTrainerConfig, *, logger: RunLogger | None = None) -> IRLRun:
    """One run of the protocol (no files written; :func:`run` writes them)."""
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


def run(cfg: IRLTrainerConfig) -> dict[str, Any]:
    """Run and write ``run_dir`` (see the module docstring); returns the summary."""
    torch.set_num_threads(cfg.threads)
    run_dir = Path(cfg.run_dir)
    with RunLogger(run_dir) as logger:
        out = run_irl(cfg, logger=logger)
        logger.hparams(
            {k: v for k, v in asdict(cfg).items() if k != "run_dir"},
            {"evd_train": out.summary["evd_train"], "evd_transfer": out.summary["evd_transfer"] or float("nan")},
        )
    write_json(
        run_dir / "world.json",
        {"train": out.worlds[0].describe(), "transfer": [w.describe() for w in out.worlds[1:]]},
    )
    np.save(run_dir / "reward.npy", out.learned.detach().cpu().numpy())
    np.save(run_dir / "true_reward.npy", torch.stack([w.reward for w in out.worlds]).cpu().numpy())
    write_json(run_dir / "summary.json", out.summary)
    print(
        f"{cfg.method} on {cfg.env} ({out.summary['states']} states, {cfg.demos} demos, seed {cfg.seed}): "
        f"EVD train {out.summary['evd_train']:.3f}, transfer {out.summary['evd_transfer']}, "
        f"fit {out.summary['fit_seconds']:.1f} s -> {run_dir}"
    )
    return out.summary


if __name__ == "__main__":
    hydra_main("irl", IRLTrainerConfig, run)
