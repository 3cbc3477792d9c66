"""Continuous inverse optimal control from locally optimal examples (Levine and Koltun 2012).

    python -m trainers.ioc                                         # linear reward, plane, 16 local examples
    python -m trainers.ioc task=arm links=8 reward=gp
    python -m trainers.ioc task=driving style=tailgating optimal=global
    python -m trainers.ioc -m reward=linear,gp demos=4,16,64 seed=0,1 hydra/launcher=joblib
    python -m trainers.ioc --help                                  # every key, its meaning and allowed values

The configuration is the library's :class:`rewardgp.experiments.ioc.IOCExperiment` and the run
is :func:`rewardgp.experiments.ioc.run`; see their docstrings for what a run directory holds.
"""

from __future__ import annotations

from rewardgp.experiments.ioc import IOC_REWARDS, IOC_TASKS, IOCExperiment, IOCRun, run
from rewardgp.tasks.driving import STYLES
from trainers._app import hydra_main

DEFAULTS = {"run_dir": "runs/ioc/${task}_${reward}_${optimal}_d${demos}_s${seed}"}
SMOKE = {"demos": 2, "test_starts": 2, "max_iter": 5, "restarts": 1, "num_inducing": 8}


def main(cfg: IOCExperiment) -> IOCRun:
    """Run ``cfg`` and print one line of results."""
    out = run(cfg)
    s = out.summary
    print(
        f"{cfg.reward} IOC on {cfg.task} ({cfg.demos} {cfg.optimal} examples, seed {cfg.seed}): reward loss "
        f"train {s['reward_loss_train']:.3f} of {s['optimal_true_return_train']:.2f}, test "
        f"{s['reward_loss_test']:.3f} of {s['optimal_true_return_test']:.2f}; fit {s['fit_seconds']:.1f} s "
        f"-> {cfg.run_dir}"
    )
    return out


if __name__ == "__main__":
    choices = {"task": (*IOC_TASKS.names(), "module:attribute"), "reward": IOC_REWARDS.names(), "style": STYLES}
    choices["optimal"] = ("local", "global")
    hydra_main("ioc", IOCExperiment, main, defaults=DEFAULTS, smoke=SMOKE, choices=lambda: choices)
