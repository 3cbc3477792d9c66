"""The continuous-IOC protocol writes its run directory (tiny settings)."""

import json

import pytest

from rewardgp.experiments.ioc import IOCExperiment, run


def test_trainer_writes_summary_figure_and_events(tmp_path):
    cfg = IOCExperiment(demos=3, test_starts=3, restarts=2, max_iter=30, run_dir=str(tmp_path / "run"))
    summary = run(cfg).summary
    saved = json.loads((tmp_path / "run" / "summary.json").read_text())
    for key in (
        "task",
        "reward",
        "links",
        "demos",
        "optimal",
        "seed",
        "reward_loss_train",
        "reward_loss_test",
        "optimal_true_return_train",
        "optimal_true_return_test",
        "fit_seconds",
    ):
        assert key in saved
    assert saved["reward_loss_test"] == pytest.approx(summary["reward_loss_test"])
    assert (tmp_path / "run" / "reward.png").stat().st_size > 0
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tags = set()
    for events in (tmp_path / "run" / "tb").rglob("events.out.tfevents*"):
        accumulator = EventAccumulator(str(events))
        accumulator.Reload()
        tags |= set(accumulator.Tags()["scalars"])
        if "fit/objective_per_evaluation" in accumulator.Tags()["scalars"]:
            values = [e.value for e in accumulator.Scalars("fit/objective_per_evaluation")]
    assert {"fit/objective_per_evaluation", "reward_loss/test"} <= tags
    assert len(values) > 3 and values[-1] == pytest.approx(summary["objective"], rel=1e-5)


def test_config_rejects_unknown_choices():
    with pytest.raises(ValueError, match="task"):
        IOCExperiment(task="moon")
    with pytest.raises(ValueError, match="optimal"):
        IOCExperiment(optimal="sometimes")
