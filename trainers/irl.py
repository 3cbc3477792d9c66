"""Inverse RL from demonstrations on tabular worlds: MaxEnt IRL or GPIRL, the NIPS 2011 protocol.

    python -m trainers.irl                                          # GPIRL, objectworld 32 x 32, 16 demos
    python -m trainers.irl method=maxent env=highway demos=8 seed=3
    python -m trainers.irl -m method=maxent,gpirl demos=4,16,64 seed=0,1 hydra/launcher=joblib
    python -m trainers.irl --help                                   # every key, its meaning and allowed values

The configuration is the library's :class:`rewardgp.experiments.irl.IRLExperiment` and the run
is :func:`rewardgp.experiments.irl.run`; see their docstrings for what a run directory holds.
"""

from __future__ import annotations

from rewardgp.experiments.irl import IRL_ENVS, IRL_METHODS, IRLExperiment, IRLRun, run
from trainers._app import hydra_main

DEFAULTS = {"run_dir": "runs/irl/${env}_${method}_n${size}_d${demos}_s${seed}"}
SMOKE = {"size": 6, "demos": 2, "transfers": 1, "inducing": 8, "restarts": 1}


def main(cfg: IRLExperiment) -> IRLRun:
    """Run ``cfg`` and print one line of results."""
    out = run(cfg)
    s = out.summary
    print(
        f"{cfg.method} on {cfg.env} ({s['states']} states, {cfg.demos} demos, seed {cfg.seed}): "
        f"EVD train {s['evd_train']:.3f}, transfer {s['evd_transfer']}, fit {s['fit_seconds']:.1f} s -> {cfg.run_dir}"
    )
    return out


if __name__ == "__main__":
    hydra_main(
        "irl",
        IRLExperiment,
        main,
        defaults=DEFAULTS,
        smoke=SMOKE,
        choices=lambda: {"method": IRL_METHODS.names(), "env": IRL_ENVS.names()},
    )
