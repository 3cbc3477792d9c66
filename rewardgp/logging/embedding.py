"""TensorBoard views of a deep kernel: its learned embedding of outcomes and its training curve.

:func:`log_embedding` writes the features ``g(o)`` the reward model's extractor gives the
library's outcomes to TensorBoard's projector (``SummaryWriter.add_embedding``), each point
labelled by its rating (``unrated`` for most), the model's predicted reward and the iteration
that executed it, with quintile bins of both for the projector's colouring.
:func:`log_training_curve` writes the last fit's curve as scalars. Models without an
extractor (``embed``) or a curve are skipped, so the trainer calls both for any model.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

#: Columns of the projector's metadata, one row per outcome.
METADATA_HEADER = ["rating", "rating quintile", "predicted reward", "predicted quintile", "iteration", "rated"]


def _quintiles(values: Tensor) -> list[str]:
    """Each finite value's quintile among the finite ones (``q1`` lowest), ``-`` for nan."""
    finite = values[torch.isfinite(values)]
    if finite.numel() == 0:
        return ["-"] * values.numel()
    edges = torch.quantile(finite, torch.tensor([0.2, 0.4, 0.6, 0.8], dtype=finite.dtype, device=finite.device))
    return [f"q{int((v > edges).sum()) + 1}" if torch.isfinite(v) else "-" for v in values]


def embedding_metadata(ratings: Tensor, predicted: Tensor, iterations: Tensor) -> list[list[str]]:
    """The projector's metadata rows (:data:`METADATA_HEADER`) of ``m`` outcomes.

    Args:
        ratings: ``m`` ratings, ``nan`` where unrated.
        predicted: ``m`` predicted rewards (posterior means).
        iterations: ``m`` iterations that executed them.
    """
    if not ratings.shape == predicted.shape == iterations.shape or ratings.dim() != 1:
        raise ValueError(
            f"ratings, predicted and iterations must be vectors of one length; got "
            f"{tuple(ratings.shape)}, {tuple(predicted.shape)}, {tuple(iterations.shape)}"
        )
    rq, pq = _quintiles(ratings), _quintiles(predicted)
    return [
        [
            f"{float(r):.4g}" if torch.isfinite(r) else "unrated",
            rq[i],
            f"{float(p):.4g}",
            pq[i],
            str(int(it)),
            "yes" if torch.isfinite(r) else "no",
        ]
        for i, (r, p, it) in enumerate(zip(ratings, predicted, iterations, strict=True))
    ]


def log_embedding(
    writer: Any,
    model: Any,
    outcomes: Tensor,
    *,
    ratings: Tensor,
    iterations: Tensor,
    step: int,
    tag: str = "outcomes",
    max_points: int = 2000,
) -> bool:
    """Write the model's embedding of ``outcomes`` to TensorBoard's projector; whether it did.

    Every rated outcome is kept and, of the rest, the most recent, up to ``max_points`` in all.

    Args:
        writer: A ``torch.utils.tensorboard.SummaryWriter``.
        model: A reward model; one without ``embed(outcomes) -> m x p`` is skipped.
        outcomes: ``N x d`` outcomes (the library's).
        ratings: ``N`` ratings, ``nan`` where unrated.
        iterations: ``N`` iterations that executed them.
        step: The global step (the learner's iteration).
        tag: The projector's name of the embedding.
        max_points: The most points written.
    """
    if not callable(getattr(model, "embed", None)) or outcomes.shape[0] == 0:
        return False
    if max_points < 1:
        raise ValueError(f"max_points must be >= 1; got {max_points}")
    rated = torch.isfinite(ratings)
    keep = rated.clone()
    spare = max_points - int(keep.sum())
    if spare > 0:
        unrated = (~rated).nonzero().squeeze(-1)
        keep[unrated[-spare:]] = True
    index = keep.nonzero().squeeze(-1)[-max_points:]
    features = model.embed(outcomes[index])
    predicted = model.predict(outcomes[index])[0]
    metadata = embedding_metadata(ratings[index].cpu(), predicted.cpu(), iterations[index].cpu())
    writer.add_embedding(
        features.detach().cpu(), metadata=metadata, metadata_header=METADATA_HEADER, global_step=step, tag=tag
    )
    return True


def log_training_curve(writer: Any, model: Any, *, step: int) -> bool:
    """The last fit's training curve as scalars at ``step``; whether the model had one.

    ``extractor/mll_start`` and ``extractor/mll_end`` (per datum), ``extractor/loo_start`` and
    ``extractor/loo_kept`` (the leave-one-out log predictive density of the start and of the
    checkpoint kept), ``extractor/kept_step``, and for a model pretrained on unrated outcomes
    ``autoencoder/reconstruction_start`` and ``_end`` of its last training and
    ``autoencoder/outcomes`` (how many it was trained on).
    """
    curve = getattr(model, "training_curve", None)
    if not curve:
        return False
    kept = max(curve, key=lambda c: c["loo"])
    values = {
        "extractor/mll_start": curve[0]["mll"],
        "extractor/mll_end": curve[-1]["mll"],
        "extractor/loo_start": curve[0]["loo"],
        "extractor/loo_kept": kept["loo"],
        "extractor/kept_step": kept["step"],
    }
    pretraining = getattr(model, "pretraining_curve", None)
    if pretraining:
        values["autoencoder/reconstruction_start"] = pretraining[0]
        values["autoencoder/reconstruction_end"] = pretraining[-1]
    if hasattr(model, "pretrained_at"):
        values["autoencoder/outcomes"] = float(model.pretrained_at)
    for name, value in values.items():
        if value == value and abs(value) != float("inf"):
            writer.add_scalar(name, float(value), step)
    return True


def log_reward_model(logger: Any, learner: Any, step: int, *, embedding: bool) -> None:
    """What :func:`rewardgp.experiments.active.run_learner` logs of the learner's reward model at
    ``step``: its training curve, and with ``embedding`` its embedding of the library."""
    model = learner.model
    if model is None:
        return
    log_training_curve(logger.writer, model, step=step)
    if embedding:
        library = learner.library
        log_embedding(
            logger.writer,
            model,
            library.outcomes,
            ratings=library.ratings,
            iterations=library.iterations,
            step=step,
        )


__all__ = ["METADATA_HEADER", "embedding_metadata", "log_embedding", "log_reward_model", "log_training_curve"]
