"""The tabular IRL protocol writes a run directory from which the EVDs can be checked independently."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from rewardgp.experiments.irl import IRLExperiment, run
from rewardgp.irl.metrics import expected_value_difference
from rewardgp.tasks.highway import highway_from_description
from rewardgp.tasks.objectworld import objectworld_from_description

ROOT = Path(__file__).parents[2]


def _check_run_dir(run_dir: Path, transfers: int) -> dict:
    summary = json.loads((run_dir / "summary.json").read_text())
    for key in ("method", "env", "demos", "seed", "evd_train", "evd_transfer", "fit_seconds"):
        assert key in summary
    worlds = json.loads((run_dir / "world.json").read_text())
    rewards = np.load(run_dir / "reward.npy")
    assert rewards.shape[0] == 1 + transfers
    build = objectworld_from_description if summary["env"] == "objectworld" else highway_from_description
    evds = []
    for description, learned in zip([worlds["train"], *worlds["transfer"]], rewards, strict=True):
        world = build(description)
        evds.append(float(expected_value_difference(world.mdp, world.reward, torch.from_numpy(learned))))
    assert abs(evds[0] - summary["evd_train"]) < 1e-6
    assert abs(np.mean(evds[1:]) - summary["evd_transfer"]) < 1e-6
    events = list((run_dir / "tb").rglob("events.out.tfevents*"))
    assert events
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tags = set()
    for event_file in events:
        accumulator = EventAccumulator(str(event_file))
        accumulator.Reload()
        tags |= set(accumulator.Tags()["images"])
    assert {"reward/train/learned", "reward/train/true"} <= tags
    return summary


def test_run_writes_a_checkable_run_dir(tmp_path):
    cfg = IRLExperiment(method="maxent", size=6, demos=4, transfers=2, run_dir=str(tmp_path / "run"))
    summary = run(cfg).summary
    assert _check_run_dir(tmp_path / "run", 2) == summary
    assert run(cfg).summary["evd_train"] == summary["evd_train"]  # same seed, same result


def test_hydra_command_line_runs_gpirl_on_highway(tmp_path):
    run_dir = tmp_path / "hw"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "trainers.irl",
            "method=gpirl",
            "env=highway",
            "size=8",
            "demos=1",
            "demo_length=8",
            "transfers=1",
            "restarts=1",
            "inducing=8",
            f"run_dir={run_dir}",
        ],
        cwd=ROOT,
        check=True,
        capture_output=True,
        timeout=300,
    )
    summary = _check_run_dir(run_dir, 1)
    assert summary["method"] == "gpirl" and summary["env"] == "highway" and summary["states"] == 8 * 3 * 4


def test_maxent_prior_weight_reaches_the_fit_and_a_negative_one_is_refused():
    from rewardgp.experiments.irl import run_protocol

    def weights(l2: float) -> torch.Tensor:
        cfg = IRLExperiment(method="maxent", size=6, demos=4, transfers=0, progress=False, l2=l2)
        return run_protocol(cfg).result.weights

    # A stronger prior shrinks the weights (the penalised optimum's norm falls with l2).
    assert float(weights(5.0).norm()) < float(weights(0.3).norm()) < float(weights(0.0).norm())
    with pytest.raises(ValueError, match="l2 must be >= 0; got -1.0"):
        IRLExperiment(l2=-1.0)
