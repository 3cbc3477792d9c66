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


def test_test_starts_and_true_optimal_returns_do_not_depend_on_the_reward_model():
    # The linear and the GP reward consume different random numbers (the GP draws inducing
    # inputs); both must be scored from the same test starts with the same true-optimal paths.
    import torch

    from rewardgp.experiments.ioc import run_protocol

    def one(reward):
        cfg = IOCExperiment(
            reward=reward,
            task_options={"horizon": 6},
            demos=3,
            test_starts=4,
            restarts=2,
            max_iter=10,
            num_inducing=8,
            seed=7,
            progress=False,
        )
        return run_protocol(cfg)

    linear, gp = one("linear"), one("gp")
    assert torch.equal(linear.test.optimal_paths.starts, gp.test.optimal_paths.starts)
    assert torch.equal(linear.test.optimal_return, gp.test.optimal_return)
    assert torch.equal(linear.train.optimal_return, gp.train.optimal_return)
    assert torch.equal(linear.demos.controls, gp.demos.controls)
    assert linear.summary["optimal_true_return_test"] == gp.summary["optimal_true_return_test"]
    # ... and the test starts are not the examples' starts.
    assert not torch.equal(linear.test.optimal_paths.starts[:3], linear.demos.starts)
