"""Raw outcomes: a rollout's recording, resampled to a fixed length, instead of hand-made features.

Every episodic task can report its rollouts as a raw recording besides its outcome features
(:meth:`~rewardgp.tasks.base.EpisodicTask.raw_outcomes`, ``n x L x k``: ``L`` samples evenly
spaced over the movement's time, ``k`` named channels). :class:`RawOutcomes` wraps a task so
that its rollouts' outcomes are that recording, flattened to ``n x (L * k)``, and everything
else is the task's own: the learner, the acquisition functions and the lambda rule see only
other outcomes. ``outcomes=raw`` in :class:`~rewardgp.experiments.active.ActiveExperiment`
uses it.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from rewardgp.tasks.base import EpisodicTask, Rollouts

#: ``L``, samples of a raw recording: 32 intervals, so that the movement's halves and quarters
#: (the via-point task's via time among them) fall on samples.
RAW_SAMPLES = 33


def resample(values: Tensor, samples: int = RAW_SAMPLES) -> Tensor:
    """Linear resampling of evenly spaced recordings to ``samples`` evenly spaced samples.

    The ``T`` recorded samples span the same time as the ``L`` new ones, first to last: sample
    ``i`` is at fractional index ``u_i = i (T - 1) / (L - 1)`` of the recording, interpolated
    linearly between its neighbours (exact for a recording linear in time; differentiable).

    Args:
        values: ``n x T x k`` recordings, ``T >= 2``.
        samples: ``L >= 2``.

    Returns:
        ``n x L x k``.
    """
    if values.dim() != 3 or values.shape[1] < 2:
        raise ValueError(f"values must be an n x T x k recording with T >= 2; got {tuple(values.shape)}")
    if not isinstance(samples, int) or isinstance(samples, bool) or samples < 2:
        raise ValueError(f"samples must be an integer >= 2; got {samples!r}")
    T = values.shape[1]
    # integer products first, one rounding in the division: grid points land exactly
    position = torch.arange(samples, dtype=torch.float64, device=values.device) * (T - 1) / (samples - 1)
    low = position.floor().long().clamp(max=T - 2)
    fraction = (position - low.double()).to(values.dtype)[None, :, None]
    return values[:, low] * (1 - fraction) + values[:, low + 1] * fraction


class RawOutcomes(EpisodicTask):
    """A task whose outcomes are its rollouts' raw recordings, ``n x (L * k)``.

    :meth:`execute` runs the wrapped task and replaces the outcomes by
    ``task.raw_outcomes(rollouts, samples=L).flatten(1)`` (sample by sample, the ``k``
    channels of each sample together). The task's own outcome features travel in ``paths``,
    as ``d`` more channels held constant over time (``n x T x (k_paths + d)``), so that
    :meth:`inner` gives back the task's rollouts exactly and :meth:`true_reward`,
    :meth:`plot` and :meth:`render` are the task's own on them.

    Args:
        task: The task (with :meth:`~rewardgp.tasks.base.EpisodicTask.raw_outcomes`).
        samples: ``L``, samples per channel.
    """

    def __init__(self, task: EpisodicTask, *, samples: int = RAW_SAMPLES):
        if not isinstance(task, EpisodicTask):
            raise ValueError(f"task must be an EpisodicTask; got {type(task).__name__}")
        if isinstance(task, RawOutcomes):
            raise ValueError("task already has raw outcomes; wrap the task itself")
        if not isinstance(samples, int) or isinstance(samples, bool) or samples < 2:
            raise ValueError(f"samples must be an integer >= 2; got {samples!r}")
        self.task = task
        self.samples = samples
        self.channel_names = tuple(task.raw_outcome_names)
        self.context_dim = task.context_dim
        self.parameter_dim = task.parameter_dim
        self.outcome_dim = samples * len(self.channel_names)

    def __repr__(self) -> str:
        return f"RawOutcomes({self.task!r}, samples={self.samples})"

    @property
    def outcome_names(self) -> tuple[str, ...]:
        """``L * k`` names ``channel@i`` (sample ``i`` of ``L``), in the order of the outcomes."""
        return tuple(f"{name}@{i}" for i in range(self.samples) for name in self.channel_names)

    @property
    def reward_range(self) -> Any:
        return self.task.reward_range

    def sample_contexts(self, n: int, *, generator: torch.Generator) -> Tensor:
        return self.task.sample_contexts(n, generator=generator)

    def context_features(self, contexts: Tensor) -> Tensor:
        return self.task.context_features(contexts)

    def initial_policy(self) -> tuple[Tensor, Tensor]:
        return self.task.initial_policy()

    def execute(self, contexts: Tensor, parameters: Tensor) -> Rollouts:
        """The task's rollouts with raw outcomes ``n x (L * k)`` (class docstring)."""
        rollouts = self.task.execute(contexts, parameters)
        if rollouts.paths is None:
            raise ValueError(f"{type(self.task).__name__}.execute gave no paths; raw outcomes need them")
        raw = self.task.raw_outcomes(rollouts, samples=self.samples)
        kept = rollouts.outcomes.to(rollouts.paths)[:, None, :].expand(-1, rollouts.paths.shape[1], -1)
        return Rollouts(
            contexts=rollouts.contexts,
            parameters=rollouts.parameters,
            outcomes=raw.flatten(1),
            paths=torch.cat([rollouts.paths, kept], dim=-1),
        )

    def inner(self, rollouts: Rollouts) -> Rollouts:
        """The wrapped task's own rollouts (its outcome features and paths) of rollouts of this one."""
        if rollouts.paths is None or rollouts.paths.shape[-1] <= self.task.outcome_dim:
            raise ValueError("rollouts must be this wrapper's (their paths carry the task's outcome features)")
        d = self.task.outcome_dim
        return Rollouts(
            contexts=rollouts.contexts,
            parameters=rollouts.parameters,
            outcomes=rollouts.paths[:, 0, -d:].to(rollouts.outcomes),
            paths=rollouts.paths[..., :-d],
        )

    def true_reward(self, rollouts: Rollouts) -> Tensor:
        """The task's true reward of the rollouts (of :meth:`inner`)."""
        return self.task.true_reward(self.inner(rollouts))

    def plot(self, rollouts: Rollouts, *, ax: Any = None, **kwargs: Any) -> Any:
        return self.task.plot(self.inner(rollouts), ax=ax, **kwargs)

    def render(self, rollouts: Rollouts, index: int = 0, **kwargs: Any) -> Any:
        return self.task.render(self.inner(rollouts), index, **kwargs)

    def marker_legend(self) -> list[tuple[str, str]]:
        legend = getattr(self.task, "marker_legend", None)
        return list(legend()) if callable(legend) else []


__all__ = ["RAW_SAMPLES", "RawOutcomes", "resample"]
