"""TensorBoard's projector of a deep kernel's embedding and its training curve, from a run."""

import csv
from dataclasses import replace

import torch
from _toy import NoisyRater, ToyTask, small_run
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from rewardgp.experiments.active import run
from rewardgp.logging.embedding import METADATA_HEADER, embedding_metadata

RUN = small_run(
    rollouts_per_iteration=10,
    eval_rollouts=10,
    iterations=2,
    plot_every=1,
    seed=1,
    model="deep_sequence",
    model_options={"samples": 3, "hidden": 4, "steps": 20, "refit_steps": 5},
)


def test_metadata_bins_ratings_and_predictions_into_quintiles():
    ratings = torch.tensor([float("nan"), 1.0, 2.0, 3.0, 4.0, 5.0], dtype=torch.float64)
    predicted = torch.arange(6, dtype=torch.float64)
    rows = embedding_metadata(ratings, predicted, torch.zeros(6, dtype=torch.long))
    assert [r[0] for r in rows] == ["unrated", "1", "2", "3", "4", "5"]
    assert [r[1] for r in rows] == ["-", "q1", "q2", "q3", "q4", "q5"]
    assert rows[0][3] == "q1" and rows[-1][3] == "q5"
    assert [r[5] for r in rows] == ["no"] + ["yes"] * 5


def test_a_deep_kernel_run_writes_its_embedding_and_training_curve(tmp_path):
    task = ToyTask()
    result = run(replace(RUN, run_dir=str(tmp_path)), task=task, rater=NoisyRater(task))
    tb = tmp_path / "tb"
    assert "embedding" in (tb / "projector_config.pbtxt").read_text()
    last = max((p for p in tb.iterdir() if p.is_dir() and p.name.isdigit()), key=lambda p: int(p.name))
    (folder,) = [p for p in last.iterdir() if p.is_dir()]
    with open(folder / "metadata.tsv") as f:
        rows = list(csv.reader(f, delimiter="\t"))
    assert rows[0] == METADATA_HEADER
    library = result.learner.library
    assert len(rows) - 1 == len(library)  # all 20 outcomes, fewer than max_points
    rated = [r for r in rows[1:] if r[5] == "yes"]
    assert len(rated) == library.num_rated
    expected = sorted(f"{float(v):.4g}" for v in library.ratings[library.rated])
    assert sorted(r[0] for r in rated) == expected
    with open(folder / "tensors.tsv") as f:
        assert all(len(line.split("\t")) == 4 for line in f)  # p = 4 features per outcome
    scalars = EventAccumulator(str(tb)).Reload().Tags()["scalars"]
    assert {"extractor/loo_kept", "extractor/mll_end", "extractor/kept_step"} <= set(scalars)
