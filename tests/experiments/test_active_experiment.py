"""The active-reward protocol's run directory: resume with any model, bound configuration, one process."""

import json
from dataclasses import replace

import pytest
import torch
from _toy import NoisyRater, ToyTask, small_run

from rewardgp.experiments.active import ActiveExperiment, run
from rewardgp.experiments.rundir import RunDirectory, RunDirectoryError
from rewardgp.models import RewardGP

BASE = small_run(iterations=4, seed=7)


class Stop(Exception):
    pass


def _stop_at(n):
    def stop(learner, stats):
        if learner.iteration == n:
            raise Stop

    return stop


@pytest.mark.parametrize("model", [{"model": "matern", "model_options": {"nu": 1.5}}])  # deep kernel: test_cli
def test_a_killed_run_with_its_own_model_resumes_to_the_uninterrupted_result(tmp_path, model):
    task = ToyTask()
    straight = replace(BASE, **model, run_dir=str(tmp_path / "straight"))
    first = run(straight, task=task, rater=NoisyRater(task))
    stopped = replace(straight, run_dir=str(tmp_path / "stopped"))
    with pytest.raises(Stop):
        run(stopped, task=task, rater=NoisyRater(task), on_iteration=_stop_at(2))
    again = run(replace(stopped, resume=True), task=ToyTask(), rater=NoisyRater(task))
    assert again.summary == replace(first.summary, experiment=again.summary.experiment)
    assert again.history == first.history
    assert again.learner.model.spec.name == model["model"]
    # The model came back through the same factory: the same posterior at the end.
    x = torch.randn(5, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    assert torch.equal(again.learner.model.predict(x)[0], first.learner.model.predict(x)[0])


def test_a_model_factory_given_to_run_survives_a_resume(tmp_path):
    from gpytorch.kernels import MaternKernel, ScaleKernel

    def factory(outcomes, ratings):
        return RewardGP(outcomes, ratings, covar_module=ScaleKernel(MaternKernel(nu=0.5)))

    task = ToyTask()
    straight = run(replace(BASE, run_dir=str(tmp_path / "a")), task=task, rater=NoisyRater(task), model_factory=factory)
    with pytest.raises(Stop):
        run(replace(BASE, run_dir=str(tmp_path / "b")), task=task, rater=NoisyRater(task), model_factory=factory,
            on_iteration=_stop_at(3))  # fmt: skip
    resumed = run(replace(BASE, run_dir=str(tmp_path / "b"), resume=True), task=task, rater=NoisyRater(task),
                  model_factory=factory)  # fmt: skip
    assert resumed.history == straight.history
    assert isinstance(resumed.learner.model.covar_module.base_kernel, MaternKernel)


@pytest.mark.parametrize(
    ("change", "key"),
    [
        ({"rater_scale": [0.0, 100.0]}, "rater_scale"),
        ({"rater": "terminal"}, "rater"),
        ({"rater_noise": 0.5}, "rater_noise"),
        ({"rater_rounding": True, "rater_scale": [0.0, 10.0]}, "rater_rounding"),
        ({"task": "via_point"}, "task"),
        ({"object": "sphere_small"}, "object"),
        ({"threshold": 1.0}, "threshold"),
        ({"seed": 8}, "seed"),
        ({"model": "matern"}, "model"),
    ],
)
def test_a_resume_that_changes_a_bound_key_is_refused_naming_it(tmp_path, change, key):
    task = ToyTask()
    config = replace(BASE, iterations=1, run_dir=str(tmp_path))
    run(config, task=task, rater=NoisyRater(task))
    before = (tmp_path / "summary.json").read_text()
    with pytest.raises(RunDirectoryError, match=rf"was started with {key}=.*this run has {key}="):
        run(replace(config, resume=True, iterations=2, **change), task=task, rater=NoisyRater(task))
    assert (tmp_path / "summary.json").read_text() == before
    assert json.loads((tmp_path / "summary.json").read_text())["iterations"] == 1


def test_iterations_may_grow_but_not_shrink_below_what_was_done(tmp_path):
    task = ToyTask()
    config = replace(BASE, iterations=3, run_dir=str(tmp_path))
    run(config, task=task, rater=NoisyRater(task))
    with pytest.raises(RunDirectoryError, match="iterations=2 is below the 3 this run has done"):
        run(replace(config, resume=True, iterations=2), task=task, rater=NoisyRater(task))
    assert json.loads((tmp_path / "summary.json").read_text())["iterations"] == 3
    grown = run(replace(config, resume=True, iterations=4), task=task, rater=NoisyRater(task))
    assert grown.summary.iterations == 4


def test_resume_of_a_missing_run_directory_is_refused(tmp_path):
    with pytest.raises(RunDirectoryError, match="does not exist"):
        run(replace(BASE, resume=True, run_dir=str(tmp_path / "typo")), task=ToyTask(), rater=None)
    assert not (tmp_path / "typo").exists()


def test_a_second_process_on_a_live_run_directory_is_refused(tmp_path):
    with RunDirectory(tmp_path), pytest.raises(RunDirectoryError, match="is in use by process"):
        run(replace(BASE, run_dir=str(tmp_path)), task=ToyTask(), rater=NoisyRater(ToyTask()))
    assert not (tmp_path / "checkpoint.pt").exists()
    with RunDirectory(tmp_path):  # released: the next one gets it
        pass


class _Planted:
    """A pickle that would create a file when loaded."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_a_planted_checkpoint_is_refused_on_resume_and_never_runs(tmp_path):
    from rewardgp.logging.run import CheckpointError

    task = ToyTask()
    config = replace(BASE, iterations=1, run_dir=str(tmp_path / "run"))
    run(config, task=task, rater=NoisyRater(task))
    marker = tmp_path / "pwned"
    torch.save({"learner": _Planted(marker)}, tmp_path / "run" / "checkpoint.pt")
    with pytest.raises(CheckpointError, match="would run code"):
        run(replace(config, resume=True, iterations=2), task=task, rater=NoisyRater(task))
    assert not marker.exists()


def _events(run_dir):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    accumulators = []
    for events in sorted(run_dir.rglob("events.out.tfevents*")):
        accumulator = EventAccumulator(str(events))
        accumulator.Reload()
        accumulators.append(accumulator)
    return accumulators


def test_tensorboard_has_every_key_in_hparams_and_each_question(tmp_path):
    from dataclasses import fields

    from tensorboard.plugins.hparams import plugin_data_pb2

    task = ToyTask()
    config = replace(BASE, iterations=3, rater_noise=0.2, rater_scale=[0.0, 10.0], run_dir=str(tmp_path))
    result = run(config, task=task, rater=NoisyRater(task))
    hparams, scalars = set(), {}
    for accumulator in _events(tmp_path / "tb"):
        for tag in accumulator.Tags()["scalars"]:
            scalars[tag] = [(e.step, e.value) for e in accumulator.Scalars(tag)]
        try:
            content = accumulator.PluginTagToContent("hparams")
        except KeyError:  # an event file without hparams
            content = {}
        for blob in content.values():
            data = plugin_data_pb2.HParamsPluginData.FromString(blob)
            hparams |= set(data.session_start_info.hparams)
    swept = {f.name for f in fields(ActiveExperiment)} - {"run_dir", "resume", "progress", "threads"}
    assert swept <= hparams, swept - hparams
    # One point per question: what the lambda rule decided on, the rating and the outcome.
    ratios = scalars["question/sigma_over_noise"]
    queries = [r for r in result.learner.ratings if r.kind == "query"]
    assert sorted(v for _, v in ratios) == pytest.approx(sorted(r.ratio for r in queries))
    assert [s for s, _ in scalars["question/rating"]] == list(range(1, result.learner.num_queries + 1))
    assert {f"question/outcome/o{i}" for i in range(3)} <= set(scalars)
    assert scalars["return/true_vs_ratings"][-1] == (result.summary.queries, pytest.approx(result.summary.true_return))
    assert "gp/log_marginal_likelihood" in scalars


class ComparingRater(NoisyRater):
    """NoisyRater that also compares, by the true reward with probit noise (0.05 on each)."""

    def compare(self, first, second):
        d = self.task.true_reward(first) - self.task.true_reward(second)
        z = d + 0.05 * 2**0.5 * torch.randn(d.shape, generator=self.generator, dtype=d.dtype)
        return torch.sign(z)


class ClosingRater(ComparingRater):
    """Closes (as a person leaving the page) at its ``at``-th comparison, after the earlier ones were committed."""

    def __init__(self, task, at):
        super().__init__(task)
        self.calls, self.at = 0, at

    def compare(self, first, second):
        from rewardgp.raters.human import RaterClosed

        self.calls += 1
        if self.calls == self.at:
            raise RaterClosed("gone")
        return super().compare(first, second)


def test_a_stopped_mixed_run_resumes_from_its_store_to_the_uninterrupted_end(tmp_path):
    """feedback=mixed through the store: every comparison is committed there before use; a run whose
    rater left mid-iteration resumes, with the answers stored before replayed, to the same end."""
    from rewardgp.experiments.rundir import RunStopped
    from rewardgp.raters.store import RatingStore

    task = ToyTask()
    mixed = replace(BASE, iterations=3, feedback="mixed", comparison_cost=0.5)
    first = run(replace(mixed, run_dir=str(tmp_path / "straight")), task=task, rater=ComparingRater(task))
    learner = first.learner
    assert learner.comparisons and learner.ratings  # both kinds were asked
    with RatingStore(tmp_path / "straight" / "ratings.sqlite") as store:
        stored = store.comparisons()
    assert [(c.first_id, c.second_id, c.answer) for c in stored] == [
        (c.first_id, c.second_id, c.answer) for c in learner.comparisons
    ]
    summary = first.summary
    assert (summary.feedback, summary.likelihood) == ("mixed", "gaussian")
    assert summary.rating_queries + summary.comparison_queries == summary.queries
    assert summary.effort == summary.rating_queries + 0.5 * summary.comparison_queries
    assert [row["effort"] for row in first.history] == sorted(row["effort"] for row in first.history)
    stopped = replace(mixed, run_dir=str(tmp_path / "stopped"))
    with pytest.raises(RunStopped):
        run(stopped, task=task, rater=ClosingRater(task, at=1))  # after three ratings of iteration 0
    again = run(replace(stopped, resume=True), task=ToyTask(), rater=ComparingRater(task))
    assert again.summary == replace(summary, experiment=again.summary.experiment)
    assert again.history == first.history
    assert [c.answer for c in again.learner.comparisons] == [c.answer for c in learner.comparisons]


def test_tensorboard_shows_each_question_s_kind_and_the_effort(tmp_path):
    task = ToyTask()
    config = replace(BASE, iterations=2, feedback="comparisons", run_dir=str(tmp_path))
    result = run(config, task=task, rater=ComparingRater(task))
    scalars = {}
    for accumulator in _events(tmp_path / "tb"):
        for tag in accumulator.Tags()["scalars"]:
            scalars[tag] = [(e.step, e.value) for e in accumulator.Scalars(tag)]
    asked = result.learner.num_queries
    assert scalars["question/kind"] == [(n, 1.0) for n in range(1, asked + 1)]  # 1: a comparison
    assert [v for _, v in scalars["question/effort"]] == [float(n) for n in range(1, asked + 1)]
    assert [v for _, v in scalars["queries/comparisons"]] == [r["comparison_queries"] for r in result.history]
    assert {f"question/outcome/{part}/o{i}" for part in ("first", "second") for i in range(3)} <= set(scalars)
    assert "question/comparison" in scalars and "question/rating" not in scalars


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"likelihood": "bounded"}, "likelihood=bounded needs the rater's scale"),
        ({"feedback": "mixed", "model": "matern"}, "learns a FeedbackGP"),
        ({"rater_scale": [0.0, 10.0], "likelihood": "bounded", "acquisition": "epd"}, "acquisition=epd"),
        ({"feedback": "comparisons", "rating_cost": -1.0}, "rating_cost must be a finite number > 0"),
    ],
)
def test_bad_feedback_keys_are_refused_naming_them(tmp_path, change, message):
    with pytest.raises(ValueError, match=message):
        replace(BASE, run_dir=str(tmp_path), **change)


def test_feedback_keys_at_their_defaults_leave_the_binding_and_run_directory_as_before(tmp_path):
    from rewardgp.experiments.active import default_run_dir

    plain = replace(BASE, run_dir=None, likelihood="gaussian")  # a run from before the keys: bound as then
    assert not {"feedback", "likelihood", "rating_cost", "comparison_cost"} & set(plain.bound())
    assert replace(BASE, feedback="mixed").bound()["feedback"] == "mixed"
    assert replace(BASE, run_dir=None).bound()["likelihood"] == "auto"  # the default since, bound
    assert default_run_dir(plain).endswith("_s7") and default_run_dir(replace(BASE, run_dir=None)).endswith("_s7")
    assert default_run_dir(
        replace(BASE, feedback="comparisons", likelihood="bounded", rater_scale=[0.0, 1.0])
    ).endswith("_s7_comparisons_bounded")


@pytest.mark.parametrize(
    "args",
    [
        ["feedback=mixed"],
        ["feedback=comparisons", "task=grasp", "rater_scale=[0,10]"],
    ],
)
def test_the_trainer_asks_the_feedback_kinds_from_the_command_line(tmp_path, args):
    """``python -m trainers.active_reward feedback=...`` in smoke mode: the summary says what was asked."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "REWARDGP_SMOKE": "1"}
    run_dir = tmp_path / "run"
    extra = ["rater_noise=0.2", "oracle=false", "progress=false", f"run_dir={run_dir}"]
    done = subprocess.run(
        [sys.executable, "-m", "trainers.active_reward", *args, *extra],
        cwd=Path(__file__).parents[2],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["feedback"] == args[0].split("=")[1]
    assert (
        summary["comparison_queries"] > 0
        and summary["queries"] == summary["rating_queries"] + summary["comparison_queries"]
    )
    if "task=grasp" in args:
        assert summary["rating_queries"] == 0
    assert "comparisons asked:" in done.stdout
