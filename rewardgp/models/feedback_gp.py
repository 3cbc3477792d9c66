"""One latent reward seen through several kinds of feedback (issue 14, items 1 and 2).

A GP f over outcome features is observed through raw ratings (Gaussian), ratings on a
bounded scale that were clipped and optionally rounded (interval-censored Gaussian: a clipped
``low`` means "at most this", not "exactly this"), and pairwise comparisons (probit on
``f(a) - f(b)``, with an optional "about equal" answer). The posterior is the Laplace
approximation (Rasmussen and Williams 2006, Sec. 3.4; Chu and Ghahramani 2005 for the
comparisons) and the hyperparameters maximise its approximate marginal likelihood.

Every observation is one of two kinds of factor in the latent values ``f`` at the ``n``
distinct outcome points: a Gaussian density of ``z = f_i`` or the probability that
``z + eps`` lies in an interval, ``log(Phi(beta) - Phi(alpha))`` with ``eps ~ N(0, s^2)`` and
``z = f_i`` (a bounded rating) or ``z = f_a - f_b`` (a comparison; the answer "a" is the
interval ``(delta, inf)``, "about equal" is ``(-delta, delta)``). All are log-concave in ``f``,
so ``W = -Hessian`` is positive semi-definite and Newton's method finds the mode.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any

import gpytorch
import torch
from botorch.models.model import Model
from botorch.models.transforms.input import InputTransform, Normalize
from botorch.posteriors.gpytorch import GPyTorchPosterior
from gpytorch.distributions import MultivariateNormal
from gpytorch.kernels import Kernel
from gpytorch.priors import LogNormalPrior
from linear_operator.operators import DenseLinearOperator
from torch import Tensor
from torch.func import functional_call

from rewardgp._checks import as_tensor, check_finite, check_like
from rewardgp.models.gp import REFIT_RULE, Hyperparameters, RefitRule
from rewardgp.models.kernels import squared_exponential
from rewardgp.optim import Constraint, Interval, Positive, minimize

_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)

#: The mode search stops when no latent value moves by more than this (times ``1 + max |f|``);
#: Newton's method converges quadratically, so one more step would reach rounding error.
MODE_TOLERANCE = 1e-11
#: Newton steps before the mode search gives up (it then raises).
MODE_MAX_ITER = 100


@dataclass(frozen=True)
class Ratings:
    """Raw ratings: ``value = f(point) + eps``, ``eps ~ N(0, sigma_n^2)``.

    Attributes:
        indices: ``r`` indices into the model's ``points`` (a point may be rated often).
        values: ``r`` ratings, finite.
    """

    indices: Tensor
    values: Tensor


@dataclass(frozen=True)
class BoundedRatings:
    """Ratings on the scale ``[low, high]``, clipped there and, with ``step``, rounded to it.

    Without ``step``, a value strictly inside is exact (Gaussian) and a value at ``low`` (or
    ``high``) says only ``f + eps <= low`` (``>= high``). With ``step``, every value ``v`` is
    the interval ``(v - step/2, v + step/2)``, open-ended at ``low`` and ``high``.

    Attributes:
        indices: ``r`` indices into the model's ``points``.
        values: ``r`` ratings inside ``[low, high]``.
        low: The bottom of the scale.
        high: The top of the scale.
        step: The rounding step, or ``None`` for unrounded ratings.
    """

    indices: Tensor
    values: Tensor
    low: float
    high: float
    step: float | None = None


@dataclass(frozen=True)
class Comparisons:
    """Pairwise comparisons, winner first: ``P(a over b) = Phi((f_a - f_b - delta) / s)``.

    ``s`` is the comparison noise's standard deviation on the difference (``sqrt(2)`` by
    default: unit noise on each item, BoTorch's ``PairwiseProbitLikelihood``). A tie ("about
    equal") has ``P = Phi((delta - d) / s) - Phi((-delta - d) / s)`` with the learned band
    ``delta``, which is 0 when no answer is a tie.

    Attributes:
        pairs: ``m x 2`` indices into the model's ``points``, the preferred one first.
        ties: ``m`` booleans, true where the answer was "about equal", or ``None`` (no ties).
    """

    pairs: Tensor
    ties: Tensor | None = None


def _standardise(z: Tensor, lower: Tensor, upper: Tensor, scale: Tensor) -> tuple[Tensor, Tensor]:
    """``(lower - z) / scale`` and ``(upper - z) / scale``; an infinite end stays a constant
    (no ``inf * 0`` in the backward pass)."""

    def one(end: Tensor) -> Tensor:
        end = end.expand(z.shape)
        open_ = torch.isinf(end)
        finite = (torch.where(open_, torch.zeros_like(end), end) - z) / scale
        return torch.where(open_, end.detach(), finite)

    return one(lower), one(upper)


def log_interval_probability(z: Tensor, lower: Tensor, upper: Tensor, scale: Tensor) -> Tensor:
    """``log P(lower < z + eps < upper)``, ``eps ~ N(0, scale^2)``, elementwise and stable.

    ``log(Phi(beta) - Phi(alpha))`` with ``alpha = (lower - z) / scale``, ``beta = (upper - z)
    / scale``, taken in the left tail (by symmetry) and through :func:`torch.special.log_ndtr`,
    so neither far tail underflows. ``lower`` may be ``-inf`` and ``upper`` ``+inf``.
    """
    alpha, beta = _standardise(z, lower, upper, scale)
    flip = (alpha + beta) > 0
    a = torch.where(flip, -beta, alpha)
    b = torch.where(flip, -alpha, beta)
    a_open, b_open = torch.isinf(a), torch.isinf(b)  # a = -inf; b = +inf only when a = -inf too
    b_safe = torch.where(b_open, torch.zeros_like(b), b)
    log_b = torch.where(b_open, torch.zeros_like(b), torch.special.log_ndtr(b_safe))
    # log Phi(a) - log Phi(b) < 0; a one-sided row gets a dummy -1 (its value is not used, and
    # log_ndtr rounds to 0 on both ends when b is far right, which would make log(0) there).
    a_safe = torch.where(a_open, torch.zeros_like(a), a)
    x = torch.where(a_open, torch.full_like(a, -1.0), torch.special.log_ndtr(a_safe) - log_b)
    near = x > -math.log(2.0)  # log(1 - e^x): expm1 near 0, log1p in the tail; each branch
    safe = torch.full_like(x, -1.0)  # is fed only its own values, so the other's gradient is 0
    log1mexp = torch.where(
        near, torch.log(-torch.expm1(torch.where(near, x, safe))), torch.log1p(-torch.exp(torch.where(near, safe, x)))
    )
    return torch.where(a_open, log_b, log_b + log1mexp)


def _interval_terms(z: Tensor, lower: Tensor, upper: Tensor, scale: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The interval factor's log probability and its first and second derivatives in ``z``."""
    log_z = log_interval_probability(z, lower, upper, scale)
    alpha, beta = _standardise(z, lower, upper, scale)

    def ratio(t: Tensor) -> tuple[Tensor, Tensor]:  # phi(t) / Z and t phi(t) / Z, 0 at t = +-inf
        finite = torch.isfinite(t)
        t_safe = torch.where(finite, t, torch.zeros_like(t))
        r = torch.where(finite, torch.exp(-0.5 * t_safe**2 - _LOG_SQRT_2PI - log_z), torch.zeros_like(t))
        return r, t_safe * r

    r_a, ar_a = ratio(alpha)
    r_b, br_b = ratio(beta)
    d1 = (r_a - r_b) / scale
    # Rounding can leave a tiny positive curvature far in a tail; the factor is log-concave.
    d2 = ((ar_a - br_b) / scale**2 - d1**2).clamp_max(0.0)
    return log_z, d1, d2


class FeedbackGP(Model):
    """A GP reward over outcome features, learned from ratings, bounded ratings and comparisons.

    The latent values ``f`` at the ``n`` distinct ``points`` get the Laplace posterior; at
    new outcomes ``X`` the posterior is ``N(m + k(X, F) a, k(X, X) - k(X, F) (I + W K)^-1 W
    k(F, X))`` with ``a = K^-1 (f_hat - m)`` (Rasmussen and Williams 2006, eqs. 3.21, 3.24).
    Every matrix solved is ``I + W K``, so neither ``K`` nor ``W`` is inverted (``W`` is
    singular at points that nobody rated). With Gaussian ratings alone the approximation is
    exact: the model equals an exact GP regression; with comparisons alone it is BoTorch's
    ``PairwiseGP`` (probit, unit noise per item).

    The latent reward is in rating units: the prior mean ``m`` (learned when there are
    ratings) starts at the ratings' mean, and the outputscale at their variance, or with
    bounded ratings at ``u^2``, ``u = (high - low) / sqrt(12)`` the spread of a rating even on
    the scale (clipped values pile up at an end and hide the reward's spread); ``u`` is then
    the unit of the noise's start, prior and floor too. It is a BoTorch
    ``Model``: analytic and Monte Carlo acquisition functions take it.

    Example:
        >>> model = FeedbackGP(points, ratings=Ratings(idx, y), comparisons=Comparisons(pairs)).fit()
        >>> posterior = model.posterior(candidates)
    """

    def __init__(
        self,
        points: Tensor,
        *,
        ratings: Ratings | None = None,
        bounded: BoundedRatings | None = None,
        comparisons: Comparisons | None = None,
        covar_module: Kernel | None = None,
        input_transform: InputTransform | None = None,
        normalize_inputs: bool = True,
        rating_noise: float | None = None,
        comparison_noise: float | None = None,
        learn_comparison_noise: bool | None = None,
        priors: bool = True,
        noise_lower: float = 1e-3,
        ard: bool = False,
    ) -> None:
        """A feedback GP on ``points``, unfitted (call :meth:`fit`).

        Args:
            points: ``n x d`` distinct outcome features (float64 recommended).
            ratings: Raw ratings of some points.
            bounded: Clipped (and possibly rounded) ratings of some points.
            comparisons: Pairwise comparisons between points.
            covar_module: A GPyTorch kernel on the (transformed) inputs; default
                :func:`~rewardgp.models.kernels.squared_exponential` with its lengthscale prior.
            input_transform: A BoTorch input transform applied to ``points`` and to every query
                (its ``transform`` method, as it stands: bounds are not learned here).
            normalize_inputs: Without ``input_transform``, scale inputs by the points' bounds
                to the unit cube.
            rating_noise: The initial ``sigma_n`` (rating units); default a third of the
                ratings' standard deviation (with bounded ratings, of ``u``).
            comparison_noise: ``s``, the comparison noise on the difference (initial value);
                default ``sqrt(2)`` times the initial ``sigma_n`` with ratings (a comparison read as
                the difference of two ratings), ``sqrt(2)`` without (unit noise per item).
            learn_comparison_noise: Fit ``s``; by default only when there are ratings too
                (with comparisons alone it is not identifiable from the outputscale).
            priors: Weak priors, as :class:`~rewardgp.models.RewardGP`'s: the default kernel's
                lengthscale prior and ``LogNormal(-4, 1)`` on ``sigma_n^2`` in units of the
                ratings' variance (``u^2`` with bounded ratings, which also get
                ``LogNormal(0, 1)`` on the default kernel's outputscale in units of ``u^2`` and
                ``N((low + high) / 2, ((high - low) / 2)^2)`` on the prior mean). Without them a
                handful of raw ratings is often interpolated (``sigma_n -> 0``).
            noise_lower: Lower bound of ``sigma_n`` in units of the ratings' standard
                deviation (of ``u`` with bounded ratings) (and of ``s``, absolute): the mode search needs ``W`` bounded.
            ard: With the default kernel, one lengthscale per outcome dimension.

        Raises:
            ValueError: No feedback at all, or feedback that does not fit ``points``.
        """
        super().__init__()
        self._config = {
            "covar_module": None if covar_module is None else copy.deepcopy(covar_module),
            "input_transform": input_transform,
            "normalize_inputs": normalize_inputs,
            "rating_noise": rating_noise,
            "comparison_noise": comparison_noise,
            "learn_comparison_noise": learn_comparison_noise,
            "priors": priors,
            "noise_lower": noise_lower,
            "ard": ard,
        }
        points = as_tensor("points", points, ndim=2)
        if not points.is_floating_point():
            raise ValueError(f"points must be floating point; got {points.dtype}")
        check_finite("points", points)
        n, d = points.shape
        if ratings is None and bounded is None and comparisons is None:
            raise ValueError("FeedbackGP needs some feedback: ratings, bounded ratings or comparisons")
        like = {"dtype": points.dtype, "device": points.device}
        gauss_idx, gauss_y = [], []
        int_idx, int_lo, int_hi = [], [], []
        rated = []  # every rating value, raw or bounded: the scale of the latent reward
        if ratings is not None:
            idx, y = _check_rated("ratings", ratings.indices, ratings.values, points)
            gauss_idx.append(idx)
            gauss_y.append(y)
            rated.append(y)
        if bounded is not None:
            idx, y = _check_rated("bounded", bounded.indices, bounded.values, points)
            rated.append(y)
            low, high, step = float(bounded.low), float(bounded.high), bounded.step
            if not low < high:
                raise ValueError(f"bounded needs low < high; got ({low}, {high})")
            if bool(((y < low) | (y > high)).any()):
                raise ValueError(f"bounded values must lie in [{low}, {high}]; got {y.min().item()}..{y.max().item()}")
            half = 0.0 if step is None else 0.5 * float(step)
            if step is not None and not step > 0:
                raise ValueError(f"bounded step must be positive or None; got {step}")
            at_low, at_high = y <= low, y >= high
            exact = ~(at_low | at_high) if step is None else torch.zeros_like(at_low)
            gauss_idx.append(idx[exact])
            gauss_y.append(y[exact])
            inf = torch.full_like(y, math.inf)
            lo = torch.where(at_low, -inf, y - half)
            hi = torch.where(at_high, inf, y + half)
            int_idx.append(idx[~exact])
            int_lo.append(lo[~exact])
            int_hi.append(hi[~exact])
        empty_i = torch.zeros(0, dtype=torch.long, device=points.device)
        empty_v = torch.zeros(0, **like)
        self._gauss_idx = torch.cat(gauss_idx) if gauss_idx else empty_i
        self._gauss_y = torch.cat(gauss_y) if gauss_y else empty_v
        self._int_idx = torch.cat(int_idx) if int_idx else empty_i
        self._int_lo = torch.cat(int_lo) if int_lo else empty_v
        self._int_hi = torch.cat(int_hi) if int_hi else empty_v
        self._pairs = torch.zeros(0, 2, dtype=torch.long, device=points.device)
        self._ties = torch.zeros(0, dtype=torch.bool, device=points.device)
        if comparisons is not None:
            self._pairs, self._ties = _check_comparisons(comparisons, n)
        values = torch.cat([empty_v, *rated])
        has_ratings = values.numel() > 0  # the rating scale: prior mean, spread, sigma_n
        centre = float(values.mean()) if has_ratings else 0.0
        spread = float(values.std()) if values.numel() > 1 and float(values.std()) > 0 else 1.0
        self._scale: tuple[float, float] | None = None
        if bounded is not None:
            # On a known scale the latent reward's units come from the scale, not from the values:
            # clipped ratings pile up at an end (often all equal at first), so their spread says
            # nothing about the reward's. The unit is the standard deviation of a rating spread
            # evenly over [low, high]; the prior mean starts at the ratings' mean and gets a weak
            # N((low + high) / 2, ((high - low) / 2)^2) prior (below every clipped rating it would
            # otherwise run away to -inf).
            spread = (high - low) / math.sqrt(12.0)
            self._scale = (low, high)

        self._points = points
        if input_transform is None and normalize_inputs:
            bounds = torch.stack([points.min(0).values, points.max(0).values])
            bounds[1] = torch.where(bounds[1] > bounds[0], bounds[1], bounds[0] + 1.0)
            input_transform = Normalize(d=d, bounds=bounds)
        self.input_transform = input_transform
        if covar_module is None:
            covar_module = squared_exponential(d, ard=ard, lengthscale_prior=priors).to(**like)
            covar_module.outputscale = torch.tensor(spread**2, **like)
            if priors and not has_ratings:
                # Comparisons alone hardly identify the reward's scale against the fixed noise (one
                # comparison's evidence is 1/2 at every outputscale). The prior is RewardGP's on the
                # noise-to-signal variance ratio, LogNormal(-4, 1), inverted: LogNormal(4, 1) on the
                # outputscale in units of the per-item noise variance; the start is its mode.
                covar_module.register_prior(
                    "outputscale_prior",
                    LogNormalPrior(loc=4.0, scale=1.0),
                    lambda m: m.outputscale,
                    lambda m, v: m._set_outputscale(v),
                )
                covar_module.outputscale = torch.tensor(math.exp(3.0), **like)
            elif priors and bounded is not None:
                # Ratings clipped at one end do not identify the reward's variation either: with
                # all of them at ``low`` the evidence grows as the outputscale shrinks to 0 (a
                # certain, flat reward). On a known scale the reward varies on the scale's order:
                # LogNormal(0, 1) on the outputscale in units of spread^2 (the spread of a rating
                # even on the scale), what standardised ratings give RewardGP.
                covar_module.register_prior(
                    "outputscale_prior",
                    LogNormalPrior(loc=2 * math.log(spread), scale=1.0),
                    lambda m: m.outputscale,
                    lambda m, v: m._set_outputscale(v),
                )
        self.covar_module = covar_module.to(**like)
        noise = spread / 3 if rating_noise is None else float(rating_noise)
        if comparison_noise is None:
            comparison_noise = math.sqrt(2.0) * (noise if has_ratings else 1.0)
        self.log_rating_noise = torch.nn.Parameter(torch.tensor(math.log(noise), **like))
        self.log_comparison_noise = torch.nn.Parameter(torch.tensor(math.log(comparison_noise), **like))
        has_ties = bool(self._ties.any())
        self.log_tie_band = torch.nn.Parameter(
            torch.tensor(math.log(0.5 * comparison_noise if has_ties else 1.0), **like)
        )
        self.prior_mean = torch.nn.Parameter(torch.tensor(centre if has_ratings else 0.0, **like))
        if learn_comparison_noise is None:
            learn_comparison_noise = has_ratings
        self._learned = {name for name, _ in self.covar_module.named_parameters(prefix="covar_module")}
        self._learned |= {"log_rating_noise", "prior_mean"} if has_ratings else set()
        self._learned |= {"log_comparison_noise"} if learn_comparison_noise and self._pairs.numel() else set()
        self._learned |= {"log_tie_band"} if has_ties else set()
        self._has_ties = has_ties
        self._priors = bool(priors) and has_ratings
        self._spread = spread
        self._floors = {
            "log_rating_noise": math.log(noise_lower * spread),
            "log_comparison_noise": math.log(noise_lower),
            "log_tie_band": math.log(1e-6),
        }
        self._mode: Tensor | None = None  # a = K^-1 (f_hat - m) at the latest mode, a warm start
        self._feedback = {"ratings": ratings, "bounded": bounded, "comparisons": comparisons}
        self.update()

    @property
    def points(self) -> Tensor:
        """The distinct training outcomes, ``n x d``."""
        return self._points

    @property
    def feedback(self) -> dict[str, Ratings | BoundedRatings | Comparisons | None]:
        """The feedback the model was built on, as given: ``ratings``, ``bounded``, ``comparisons``."""
        return dict(self._feedback)

    @property
    def options(self) -> dict[str, Any]:
        """The keyword arguments it was built with, past ``points`` and the feedback (a kernel or
        input transform given is the model's copy: :meth:`new_like` copies it again)."""
        return dict(self._config)

    @property
    def own_modules(self) -> bool:
        """Whether it was given its own ``covar_module`` or ``input_transform`` (code, which a
        saved file does not hold: :func:`rewardgp.models.io.load_reward_model` needs a factory)."""
        return self._config["covar_module"] is not None or self._config["input_transform"] is not None

    @property
    def datapoints(self) -> Tensor:
        """The points under ``PairwiseGP``'s name, which BoTorch's preference acquisitions read (EUBO)."""
        return self._points

    @property
    def num_outputs(self) -> int:
        """One output, the latent reward."""
        return 1

    @property
    def batch_shape(self) -> torch.Size:
        """No batch of models."""
        return torch.Size()

    @property
    def rating_noise(self) -> Tensor:
        """``sigma_n``, the rating noise standard deviation (a scalar tensor)."""
        return self.log_rating_noise.detach().exp()

    @property
    def comparison_noise(self) -> Tensor:
        """``s``, the comparison noise standard deviation on the difference."""
        return self.log_comparison_noise.detach().exp()

    @property
    def tie_band(self) -> Tensor:
        """``delta``, half the width of "about equal" (0 when no answer was a tie)."""
        return self.log_tie_band.detach().exp() if self._has_ties else torch.zeros_like(self.log_tie_band.detach())

    @property
    def latent_mode(self) -> Tensor:
        """``f_hat``, the posterior mode of the latent reward at the points, ``n``."""
        return (self.prior_mean.detach() + self._u).clone()

    @property
    def noise_std(self) -> Tensor:
        """``sigma_n`` (as :attr:`rating_noise`): what the lambda rule of a rating compares with."""
        return self.rating_noise

    @property
    def outcome_dim(self) -> int:
        """The outcome dimension ``d``."""
        return self._points.shape[-1]

    @property
    def num_observations(self) -> int:
        """Ratings (raw and bounded) and comparisons the model was given."""
        return int(self._gauss_idx.numel() + self._int_idx.numel() + self._pairs.shape[0])

    def predict(self, outcomes: Tensor) -> tuple[Tensor, Tensor]:
        """Posterior mean and standard deviation of the latent reward at ``m x d`` outcomes, each ``m``.

        ``std`` excludes the rating noise (as :meth:`rewardgp.models.RewardGP.predict`).
        """
        outcomes = as_tensor("outcomes", outcomes, ndim=2)
        if outcomes.shape[-1] != self.outcome_dim:
            raise ValueError(
                f"outcomes must have {self.outcome_dim} columns (the outcome dimension); got {tuple(outcomes.shape)}"
            )
        check_like("outcomes", outcomes, self._points, "the model's points")
        with torch.no_grad():
            x = self._inputs(outcomes)
            f = self._inputs(self._points)
            with gpytorch.settings.lazily_evaluate_kernels(False):
                k_xf = self.covar_module(x, f).to_dense()
                k_diag = self.covar_module(x, x, diag=True)
            mean = self.prior_mean.detach() + k_xf @ self._a
            variance = k_diag - ((k_xf @ self._P) * k_xf).sum(-1)
        return mean, variance.clamp_min(0.0).sqrt()

    def hyperparameters(self) -> Hyperparameters:
        """Signal and rating noise standard deviations and the lengthscales in raw outcome units
        (the default, scaled kernel only)."""
        kernel = self.covar_module
        base = getattr(kernel, "base_kernel", None)
        if base is None or base.lengthscale is None:
            raise TypeError("hyperparameters() needs a ScaleKernel over a kernel with a lengthscale")
        lengthscale = base.lengthscale.detach().reshape(-1).expand(self.outcome_dim)
        if isinstance(self.input_transform, Normalize):
            lengthscale = lengthscale * self.input_transform.coefficient.detach().reshape(-1)
        return Hyperparameters(
            signal_std=float(kernel.outputscale.detach().sqrt()),
            lengthscale=lengthscale.clone(),
            noise_std=float(self.rating_noise),
        )

    def new_like(
        self,
        points: Tensor,
        *,
        ratings: Ratings | None = None,
        bounded: BoundedRatings | None = None,
        comparisons: Comparisons | None = None,
    ) -> FeedbackGP:
        """A new, unfitted model of this configuration on other feedback (a kernel given is copied)."""
        config = {k: copy.deepcopy(v) if isinstance(v, torch.nn.Module) else v for k, v in self._config.items()}
        return type(self)(points, ratings=ratings, bounded=bounded, comparisons=comparisons, **config)

    def with_feedback(
        self,
        points: Tensor,
        *,
        ratings: Ratings | None = None,
        bounded: BoundedRatings | None = None,
        comparisons: Comparisons | None = None,
    ) -> FeedbackGP:
        """A model of this configuration on other feedback, with the hyperparameters this one fitted (no fit)."""
        new = self.new_like(points, ratings=ratings, bounded=bounded, comparisons=comparisons)
        params = dict(self.named_parameters())
        with torch.no_grad():
            for name, value in new.named_parameters():
                if name in self._learned:
                    value.copy_(params[name].detach())
            if "log_comparison_noise" in new._learned - self._learned and "log_rating_noise" in self._learned:
                # The first comparisons beside fitted ratings: start s as the difference of two ratings'.
                new.log_comparison_noise.copy_(self.log_rating_noise.detach() + 0.5 * math.log(2.0))
        new.update()
        return new

    def refit(
        self,
        points: Tensor,
        *,
        ratings: Ratings | None = None,
        bounded: BoundedRatings | None = None,
        comparisons: Comparisons | None = None,
        rule: RefitRule = REFIT_RULE,
    ) -> FeedbackGP:
        """A model of this configuration fitted to other feedback: warm (these hyperparameters) and,
        where ``rule`` says (:class:`~rewardgp.models.gp.RefitRule`: while observations are few and at
        each power of two), fresh too; the higher evidence wins. A function of the feedback and
        these hyperparameters alone, so a resumed run refits alike."""
        feedback = {"ratings": ratings, "bounded": bounded, "comparisons": comparisons}
        starts = [lambda: self.with_feedback(points, **feedback)]
        after = sum(0 if v is None else _count(v) for v in feedback.values())
        if rule.fresh_start_due(self.num_observations, after):
            starts.append(lambda: self.new_like(points, **feedback))
        candidates = []
        for start in starts:
            try:
                model = start().fit()
                candidates.append((model.log_marginal_likelihood(), model))
            except (RuntimeError, ValueError, torch.linalg.LinAlgError):  # a failed fit is not a candidate
                continue
        if not candidates:
            return self.with_feedback(points, **feedback)
        return max(candidates, key=lambda c: c[0])[1]

    def checkpoint(self) -> dict[str, Any]:
        """The hyperparameters and the posterior as computed (mode, solves): :meth:`load_checkpoint`
        on a model of the same feedback restores it bit for bit, without a new mode search."""
        return {
            "parameters": {name: p.detach().clone() for name, p in self.named_parameters()},
            "mode": None if self._mode is None else self._mode.clone(),
            "u": self._u.clone(),
            "a": self._a.clone(),
            "P": self._P.clone(),
        }

    def load_checkpoint(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`checkpoint` of a model of the same points and feedback."""
        params = dict(self.named_parameters())
        if set(state["parameters"]) != set(params) or state["u"].shape != self._u.shape:
            raise ValueError("the checkpoint is of a FeedbackGP with other parameters or points")
        with torch.no_grad():
            for name, value in state["parameters"].items():
                params[name].copy_(value)
        self._mode = None if state["mode"] is None else state["mode"].clone()
        self._u, self._a, self._P = state["u"].clone(), state["a"].clone(), state["P"].clone()

    def _inputs(self, X: Tensor) -> Tensor:
        return X if self.input_transform is None else self.input_transform.transform(X)

    def _log_likelihood(self, f: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``log p(y | f)``, its gradient ``n`` and ``W = -Hessian``, ``n x n``."""
        n = f.shape[-1]
        sigma = self.log_rating_noise.exp()
        ll = f.new_zeros(())
        grad = f.new_zeros(n)
        w_idx, w_val = [], []
        if self._gauss_idx.numel():
            r = self._gauss_y - f[self._gauss_idx]
            ll = ll + (-0.5 * (r / sigma) ** 2 - torch.log(sigma) - _LOG_SQRT_2PI).sum()
            grad = grad.index_add(0, self._gauss_idx, r / sigma**2)
            w_idx.append(self._gauss_idx * (n + 1))
            w_val.append((1 / sigma**2).expand(r.shape))
        if self._int_idx.numel():
            lp, d1, d2 = _interval_terms(f[self._int_idx], self._int_lo, self._int_hi, sigma)
            ll = ll + lp.sum()
            grad = grad.index_add(0, self._int_idx, d1)
            w_idx.append(self._int_idx * (n + 1))
            w_val.append(-d2)
        if self._pairs.numel():
            s = self.log_comparison_noise.exp()
            delta = self.log_tie_band.exp() if self._has_ties else torch.zeros_like(s)
            win, lose = self._pairs[:, 0], self._pairs[:, 1]
            z = f[win] - f[lose]
            inf = torch.full_like(z, math.inf)
            lower = torch.where(self._ties, -delta.expand(z.shape), delta.expand(z.shape))
            upper = torch.where(self._ties, delta.expand(z.shape), inf)
            lp, d1, d2 = _interval_terms(z, lower, upper, s)
            ll = ll + lp.sum()
            grad = grad.index_add(0, win, d1).index_add(0, lose, -d1)
            w_idx += [win * (n + 1), lose * (n + 1), win * n + lose, lose * n + win]
            w_val += [-d2, -d2, d2, d2]
        W = f.new_zeros(n * n).index_add(0, torch.cat(w_idx), torch.cat(w_val)).view(n, n)
        return ll, grad, W

    def _find_mode(self, K: Tensor) -> Tensor:
        """``u_hat = f_hat - m`` by Newton's method with step halving (R&W Alg. 3.1), no graph.

        It starts from the last mode's ``a = K^-1 u`` (a warm start across the fit's steps).
        """
        with torch.no_grad():
            m = self.prior_mean
            n = K.shape[-1]
            eye = torch.eye(n, dtype=K.dtype, device=K.device)
            a = torch.zeros(n, dtype=K.dtype, device=K.device) if self._mode is None else self._mode
            u = K @ a
            psi = -0.5 * a @ u + self._log_likelihood(m + u)[0]
            for _ in range(MODE_MAX_ITER):
                _, g, W = self._log_likelihood(m + u)
                a_new = torch.linalg.solve(eye + W @ K, W @ u + g)
                step = 1.0
                while True:
                    a_try = a + step * (a_new - a)
                    u_try = K @ a_try
                    psi_try = -0.5 * a_try @ u_try + self._log_likelihood(m + u_try)[0]
                    if psi_try >= psi - 1e-12 * abs(float(psi)) or step < 1e-6:
                        break
                    step /= 2
                moved = float((u_try - u).abs().max())
                gain = float(psi_try - psi)
                a, u, psi = a_try, u_try, psi_try
                if moved <= MODE_TOLERANCE * (1 + float(u.abs().max())) or abs(gain) <= 1e-15 * (1 + abs(float(psi))):
                    self._mode = a
                    return u
            raise RuntimeError(f"FeedbackGP: the Laplace mode search did not converge in {MODE_MAX_ITER} steps")

    def forward(self) -> Tensor:
        """The Laplace log marginal likelihood plus the kernel's log priors (what :meth:`fit` maximises).

        ``log q(y) = -1/2 a^T (f_hat - m) + log p(y | f_hat) - 1/2 log |I + W K|`` (R&W eq. 3.32).
        The mode is found without a graph; one Newton step from it, with the graph, carries
        the implicit derivative of ``f_hat`` in the hyperparameters.
        """
        x = self._inputs(self._points)
        with gpytorch.settings.lazily_evaluate_kernels(False):
            K = self.covar_module(x, x).to_dense()
        u0 = self._find_mode(K.detach())
        m = self.prior_mean
        _, g, W = self._log_likelihood(m + u0)
        eye = torch.eye(K.shape[-1], dtype=K.dtype, device=K.device)
        a = torch.linalg.solve(eye + W @ K, W @ u0 + g)
        u = K @ a
        ll, _, W = self._log_likelihood(m + u)
        logdet = torch.linalg.slogdet(eye + W @ K)[1]
        evidence = -0.5 * a @ u + ll - 0.5 * logdet
        for _, module, prior, closure, _ in self.covar_module.named_priors():
            evidence = evidence + prior.log_prob(closure(module)).sum()
        if self._priors:  # LogNormal(-4, 1) on sigma_n^2 / spread^2 (RewardGP's, in its units)
            log_v = 2 * (self.log_rating_noise - math.log(self._spread))
            evidence = evidence - log_v - 0.5 * (log_v + 4.0) ** 2 - _LOG_SQRT_2PI
            if self._scale is not None:  # N(mid, (half range)^2) on the prior mean, a rating on the scale
                low, high = self._scale
                half = 0.5 * (high - low)
                z = (self.prior_mean - 0.5 * (low + high)) / half
                evidence = evidence - 0.5 * z**2 - math.log(half) - _LOG_SQRT_2PI
        return evidence

    def update(self) -> None:
        """Recompute the mode and the posterior's caches at the current hyperparameters."""
        with torch.no_grad():
            x = self._inputs(self._points)
            with gpytorch.settings.lazily_evaluate_kernels(False):
                K = self.covar_module(x, x).to_dense()
            u = self._find_mode(K)
            _, g, W = self._log_likelihood(self.prior_mean + u)
            eye = torch.eye(K.shape[-1], dtype=K.dtype, device=K.device)
            lu = torch.linalg.lu_factor(eye + W @ K)
            a = torch.linalg.lu_solve(*lu, (W @ u + g).unsqueeze(-1)).squeeze(-1)
            P = torch.linalg.lu_solve(*lu, W)  # (I + W K)^-1 W = (K + W^-1)^-1, symmetric
            self._u = K @ a
            self._a = a
            self._P = 0.5 * (P + P.T)

    def log_marginal_likelihood(self) -> float:
        """The Laplace log marginal likelihood plus log priors at the current hyperparameters."""
        with torch.no_grad():
            return float(self())

    def fit(self, *, max_iter: int = 200) -> FeedbackGP:
        """Maximise :meth:`forward` over the hyperparameters (by :func:`rewardgp.optim.minimize`); returns ``self``.

        Fitted: the kernel's parameters, and where the data identify them the prior mean,
        ``sigma_n``, ``s`` and ``delta``.
        """
        params = dict(self.named_parameters())
        init = {name: params[name].detach().clone() for name in sorted(self._learned)}
        for name, floor in self._floors.items():  # a start strictly inside the bounds
            if name in init:
                init[name] = init[name].clamp_min(floor + 1e-3)

        def objective(values: dict[str, Tensor]) -> Tensor:
            return -functional_call(self, values, ())

        result = minimize(
            objective,
            init,
            constraints=self._bounds(),
            max_iter=max_iter,
            tolerance_grad=1e-7,
            tolerance_change=1e-10,
        )
        with torch.no_grad():
            for name, value in result.params.items():
                params[name].copy_(value)
        self.update()
        return self

    def _bounds(self) -> dict[str, Constraint]:
        """The noise floors, and bounds of the raw kernel parameters whose GPyTorch constraint is not a transform.

        (BoTorch's own kernels, ``PairwiseGP``'s default one among them, may leave a bound to
        the optimiser: ``GreaterThan(1e-4, transform=None)``.)
        """
        bounds: dict[str, Constraint] = {
            name: Positive(floor) for name, floor in self._floors.items() if name in self._learned
        }
        for name, _, constraint in self.covar_module.named_parameters_and_constraints():
            name = f"covar_module.{name}"
            if constraint is None or constraint.enforced or name not in self._learned:
                continue
            lower, upper = float(constraint.lower_bound.min()), float(constraint.upper_bound.max())
            if math.isfinite(upper):
                bounds[name] = Interval(lower, upper)
            elif math.isfinite(lower):
                bounds[name] = Positive(lower)
        return bounds

    def posterior(
        self,
        X: Tensor,
        output_indices: list[int] | None = None,
        observation_noise: bool | Tensor = False,
        posterior_transform: object | None = None,
        **kwargs: object,
    ) -> GPyTorchPosterior:
        """The Laplace posterior of the latent reward at ``X``.

        Args:
            X: ``batch x q x d`` (or ``q x d``) outcome features.
            output_indices: Must be ``None`` or ``[0]`` (one output).
            observation_noise: Add the rating noise ``sigma_n^2`` to the variance.
            posterior_transform: A BoTorch ``PosteriorTransform``, applied last.
            **kwargs: Ignored (BoTorch passes extras to every model).

        Returns:
            A ``GPyTorchPosterior`` over a ``batch x q`` multivariate normal.
        """
        if output_indices not in (None, [0]):
            raise ValueError(f"FeedbackGP has one output; got output_indices={output_indices}")
        x = self._inputs(X)
        f = self._inputs(self._points).expand(*x.shape[:-2], *self._points.shape)
        with gpytorch.settings.lazily_evaluate_kernels(False):
            k_xf = self.covar_module(x, f).to_dense()
            k_xx = self.covar_module(x, x).to_dense()
        mean = self.prior_mean.detach() + k_xf @ self._a
        cov = k_xx - k_xf @ self._P @ k_xf.transpose(-1, -2)
        if observation_noise is not False:
            noise = self.rating_noise**2 if observation_noise is True else observation_noise.squeeze(-1)
            cov = cov + torch.diag_embed(noise * torch.ones_like(mean))
        # A lazy operator: a dense tensor would be Cholesky-factored now (and at many points
        # the posterior covariance is PSD only up to rounding; samplers add jitter when they factor).
        cov = DenseLinearOperator(0.5 * (cov + cov.transpose(-1, -2)))
        posterior = GPyTorchPosterior(MultivariateNormal(mean, cov))
        if posterior_transform is not None:
            return posterior_transform(posterior)
        return posterior


def _count(feedback: Ratings | BoundedRatings | Comparisons) -> int:
    return int(feedback.pairs.shape[0] if isinstance(feedback, Comparisons) else feedback.values.shape[0])


def _check_rated(name: str, indices: object, values: object, points: Tensor) -> tuple[Tensor, Tensor]:
    indices = torch.as_tensor(indices, device=points.device)
    if indices.dim() != 1 or indices.is_floating_point() or indices.dtype == torch.bool:
        raise ValueError(f"{name}.indices must be a 1-d tensor of integers; got {tuple(indices.shape)} {indices.dtype}")
    values = as_tensor(f"{name}.values", values, ndim=1)
    if indices.shape != values.shape:
        raise ValueError(
            f"{name}.indices and values must have the same length; got {indices.shape[0]} and {values.shape[0]}"
        )
    check_like(f"{name}.values", values, points, "points")
    check_finite(f"{name}.values", values)
    _check_range(f"{name}.indices", indices, points.shape[0])
    return indices.long(), values


def _check_range(name: str, indices: Tensor, n: int) -> None:
    bad = (indices < 0) | (indices >= n)
    if bool(bad.any()):
        i = int(bad.nonzero()[0, 0])
        raise ValueError(f"{name} must index the {n} points; got {int(indices.reshape(-1)[i])} at row {i}")


def _check_comparisons(comparisons: Comparisons, n: int) -> tuple[Tensor, Tensor]:
    pairs = torch.as_tensor(comparisons.pairs)
    if pairs.dim() != 2 or pairs.shape[1] != 2 or pairs.is_floating_point():
        raise ValueError(f"comparisons.pairs must be m x 2 integers; got {tuple(pairs.shape)} {pairs.dtype}")
    _check_range("comparisons.pairs", pairs.reshape(-1), n)
    same = pairs[:, 0] == pairs[:, 1]
    if bool(same.any()):
        raise ValueError(f"comparisons.pairs must compare two points; row {int(same.nonzero()[0, 0])} has one twice")
    ties = comparisons.ties
    if ties is None:
        ties = torch.zeros(pairs.shape[0], dtype=torch.bool, device=pairs.device)
    ties = torch.as_tensor(ties)
    if ties.dtype != torch.bool or ties.shape != pairs.shape[:1]:
        raise ValueError(f"comparisons.ties must be {pairs.shape[0]} booleans; got {tuple(ties.shape)} {ties.dtype}")
    return pairs.long(), ties
