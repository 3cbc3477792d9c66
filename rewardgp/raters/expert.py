"""The programmed noisy expert: the hidden true reward plus Gaussian noise.

Daniel et al. (RSS 2014, Sec. V) simulate the human with the task's true reward corrupted
by noise; here, optionally, the noisy reward is also mapped affinely onto a human-like scale
(for example ``0 .. 10``), clipped to it and rounded, as a person giving marks would. The
same expert compares two rollouts by their noisy rewards (a probit preference, Thurstone's
case V, the likelihood of Chu & Ghahramani, ICML 2005, Sec. 2), with an "about equal" band.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

from rewardgp.raters.base import Rater
from rewardgp.raters.feedback import ABOUT_EQUAL, FIRST_BETTER, SECOND_BETTER
from rewardgp.tasks.base import EpisodicTask, Rollouts

# The default noise, as a fraction of the initial policy's spread of true rewards (issue 3:
# "about 5-10 % of the initial policy's reward spread").
DEFAULT_NOISE_FRACTION = 0.075


def initial_reward_spread(task: EpisodicTask, *, rollouts: int = 5000, seed: int = 0) -> tuple[float, float]:
    """Mean and standard deviation of the true reward under the task's initial policy.

    Draws ``rollouts`` contexts and parameters ``omega ~ N(W0 phi(s), Sigma0)`` from a
    generator seeded with ``seed`` (its own stream: nothing else's randomness is touched).

    Returns:
        ``(mean, std)`` of the true rewards.
    """
    if rollouts < 2:
        raise ValueError(f"rollouts must be >= 2 to measure a spread; got {rollouts}")
    generator = torch.Generator().manual_seed(seed)
    W0, Sigma0 = task.initial_policy()
    contexts = task.sample_contexts(rollouts, generator=generator)
    features = task.context_features(contexts).to(W0)
    L = torch.linalg.cholesky(Sigma0)
    noise = torch.randn(rollouts, W0.shape[0], generator=generator, dtype=W0.dtype).to(W0.device)
    with torch.no_grad():
        rewards = task.true_reward(task.execute(contexts, features @ W0.T + noise @ L.T))
    return float(rewards.mean()), float(rewards.std())


class ProgrammedExpert(Rater):
    """Rates a rollout by its true reward plus ``N(0, noise_std^2)``, optionally on a scale.

    The rating of a rollout with true reward ``R`` is ``y = R + eps``, ``eps ~ N(0, noise_std^2)``
    drawn from ``generator``. With ``scale = (a, b)`` and ``reward_range = (r_lo, r_hi)``, ``y``
    is mapped affinely so that ``r_lo -> a`` and ``r_hi -> b``, then clipped to ``[a, b]``;
    with ``rounding`` it is rounded to the nearest integer, halves to even (``a`` and
    ``b`` must then be integers). The noise is in reward units, before the mapping.

    Args:
        task: The task whose hidden :meth:`~rewardgp.tasks.base.EpisodicTask.true_reward` is rated.
        noise_std: The noise's standard deviation (reward units); by default
            :data:`DEFAULT_NOISE_FRACTION` of the initial policy's reward spread
            (:func:`initial_reward_spread`, measured once at construction).
        scale: ``(a, b)``, ``a < b``: the human-like scale, or ``None`` for raw noisy rewards.
        reward_range: ``(r_lo, r_hi)``: the rewards mapped onto the scale's ends; required with
            ``scale`` unless the task has a ``reward_range`` attribute.
        rounding: Round the ratings to integers (only with ``scale``).
        generator: The noise's source, of ratings and comparisons alike;
            ``torch.Generator().manual_seed(0)`` by default. The same seed gives the same
            answers (for the same sequence of questions).
        tie_band: The "about equal" band of :meth:`compare`, in scale units (reward units
            without ``scale``), ``>= 0``. By default 0: the expert always prefers one rollout
            unless both noisy rewards are exactly equal, so that its comparisons follow the
            plain probit of BoTorch's ``PairwiseGP`` and a mixed-feedback model's learned band
            stays 0; a person, who does say "about equal", is better imitated by a band of
            about the noise's size.

    Comparisons (:meth:`compare`) see the same noise: each of the two rollouts' rewards gets
    its own ``N(0, noise_std^2)`` draw, so their difference has noise ``sqrt(2) noise_std`` and
    ``P(first better) = Phi((d - tie_band) / (sqrt(2) sigma))``, ``d`` the difference of the
    scaled true rewards and ``sigma`` the noise in scale units. They compare the *unclipped,
    unrounded* scaled rewards: a person tells two failed grasps apart (one came closer) even
    where both get 0 on a bounded scale, which is what a comparison adds to a clipped rating.

    Attributes:
        noise_std: The noise level in use.
        tie_band: The "about equal" band (scale units).
    """

    def __init__(
        self,
        task: EpisodicTask,
        *,
        noise_std: float | None = None,
        scale: tuple[float, float] | None = None,
        reward_range: tuple[float, float] | None = None,
        rounding: bool = False,
        generator: torch.Generator | None = None,
        tie_band: float = 0.0,
    ):
        if not isinstance(task, EpisodicTask):
            raise ValueError(f"task must be an EpisodicTask; got {type(task).__name__}")
        if noise_std is not None and not (math.isfinite(noise_std) and noise_std >= 0):
            raise ValueError(f"noise_std must be finite and >= 0, or None; got {noise_std}")
        if scale is not None:
            scale = self._pair("scale", scale)
            if reward_range is None:
                reward_range = getattr(task, "reward_range", None)
                if reward_range is None:
                    raise ValueError("reward_range must be given with scale: the task has no reward_range")
            reward_range = self._pair("reward_range", reward_range)
            if rounding and not all(float(v).is_integer() for v in scale):
                raise ValueError(f"rounding needs a scale of integers; got {scale}")
        elif reward_range is not None:
            raise ValueError("reward_range only makes sense with scale; got scale=None")
        elif rounding:
            raise ValueError("rounding needs a scale (e.g. scale=(0, 10)); got scale=None")
        if (
            isinstance(tie_band, bool)
            or not isinstance(tie_band, int | float)
            or not (math.isfinite(tie_band) and tie_band >= 0)
        ):
            raise ValueError(f"tie_band must be a finite number >= 0 (scale units); got {tie_band!r}")
        self.tie_band = float(tie_band)
        self.task = task
        self.scale = scale
        self.reward_range = reward_range
        self.rounding = bool(rounding)
        self.generator = generator if generator is not None else torch.Generator().manual_seed(0)
        if noise_std is None:
            noise_std = DEFAULT_NOISE_FRACTION * initial_reward_spread(task)[1]
        self.noise_std = float(noise_std)

    @staticmethod
    def _pair(name: str, value: Any) -> tuple[float, float]:
        try:
            lo, hi = (float(v) for v in value)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{name} must be two numbers (low, high); got {value!r}") from err
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"{name} must be finite with low < high; got {value!r}")
        return lo, hi

    def __repr__(self) -> str:
        return (
            f"ProgrammedExpert(noise_std={self.noise_std:.4g}, scale={self.scale}, "
            f"reward_range={self.reward_range}, rounding={self.rounding}, tie_band={self.tie_band:g})"
        )

    def to_scale(self, rewards: Tensor) -> Tensor:
        """Map ``n`` (noisy) rewards onto the scale, clipped and rounded as configured (no noise added)."""
        if self.scale is None:
            return rewards
        (a, b), (r_lo, r_hi) = self.scale, self.reward_range
        y = (a + (b - a) * (rewards - r_lo) / (r_hi - r_lo)).clamp(a, b)
        return torch.round(y) if self.rounding else y

    @property
    def units_per_reward(self) -> float:
        """Scale units per reward unit: ``(b - a) / (r_hi - r_lo)``, or 1 without a scale."""
        if self.scale is None:
            return 1.0
        (a, b), (r_lo, r_hi) = self.scale, self.reward_range
        return (b - a) / (r_hi - r_lo)

    def _true_rewards(self, rollouts: Rollouts, name: str = "rollouts") -> Tensor:
        if not isinstance(rollouts, Rollouts):
            raise ValueError(f"{name} must be a Rollouts batch; got {type(rollouts).__name__}")
        with torch.no_grad():
            rewards = self.task.true_reward(rollouts).detach()
        if not bool(torch.isfinite(rewards).all()):
            bad = int((~torch.isfinite(rewards)).nonzero()[0])
            raise ValueError(
                f"the true reward must be finite to be rated; got {rewards[bad].item()} at index {bad} of {name}"
            )
        return rewards

    def rate(self, rollouts: Rollouts) -> Tensor:
        """``n`` ratings of the rollouts (never ``nan``: the programmed expert never skips)."""
        rewards = self._true_rewards(rollouts)
        noise = torch.randn(rewards.shape, generator=self.generator, dtype=torch.float64)
        noisy = rewards + (self.noise_std * noise).to(dtype=rewards.dtype, device=rewards.device)
        return self.to_scale(noisy)

    def compare(self, first: Rollouts, second: Rollouts) -> Tensor:
        """``n`` answers "is ``first[i]`` better than ``second[i]``?" by the noisy, unclipped scaled rewards.

        With ``y = (R + eps) * units_per_reward`` for each rollout (``eps ~ N(0, noise_std^2)``,
        one draw per rollout from the generator, all of ``first`` then all of ``second``) and
        ``D = y_first - y_second``: :data:`~rewardgp.raters.feedback.FIRST_BETTER` (1) where
        ``D > tie_band``, :data:`~rewardgp.raters.feedback.SECOND_BETTER` (-1) where
        ``D < -tie_band``, else :data:`~rewardgp.raters.feedback.ABOUT_EQUAL` (0). The scale's
        offset cancels in ``D``, and nothing is clipped or rounded (see the class docstring).

        Args:
            first: ``n`` rollouts.
            second: ``n`` rollouts.

        Returns:
            ``n`` codes, float64 (never ``nan``: the programmed expert never skips).
        """
        if isinstance(first, Rollouts) and isinstance(second, Rollouts) and len(first) != len(second):
            raise ValueError(f"first and second must hold as many rollouts; got {len(first)} and {len(second)}")
        a, b = self._true_rewards(first, "first"), self._true_rewards(second, "second")
        noise = torch.randn((2, *a.shape), generator=self.generator, dtype=torch.float64)
        noise = (self.noise_std * noise).to(device=a.device)
        d = ((a.double() + noise[0]) - (b.double().to(a.device) + noise[1])) * self.units_per_reward
        answers = torch.full_like(d, ABOUT_EQUAL)
        answers[d > self.tie_band] = FIRST_BETTER
        answers[d < -self.tie_band] = SECOND_BETTER
        return answers

    def state_dict(self) -> dict[str, Any]:
        """The noise generator's state, so that a resumed run continues the same ratings."""
        return {"generator": self.generator.get_state(), "noise_std": self.noise_std}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`."""
        self.generator.set_state(state["generator"])
        self.noise_std = float(state["noise_std"])
