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

from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rewardgp.irl_experiment import IRLProtocol, run_irl
from rewardgp.logging import RunLogger, write_json
from trainers._app import hydra_main


@dataclass
class IRLTrainerConfig:
    """The trainer's configuration; every field is a ``key=value`` override (see
    :class:`rewardgp.irl_experiment.IRLProtocol` for the protocol's fields)."""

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

    def protocol(self) -> IRLProtocol:
        """The library's protocol from these settings."""
        return IRLProtocol(**{f.name: getattr(self, f.name) for f in fields(IRLProtocol)})


def run(cfg: IRLTrainerConfig) -> dict[str, Any]:
    """Run and write ``run_dir`` (see the module docstring); returns the summary."""
    torch.set_num_threads(cfg.threads)
    run_dir = Path(cfg.run_dir)
    with RunLogger(run_dir) as logger:
        out = run_irl(cfg.protocol(), logger=logger)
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
