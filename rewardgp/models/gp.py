"""The reward model of Daniel et al. 2014: a GP over outcome features, trained on ratings.

R(o) = f(o) + eps, f ~ GP(m, k), eps ~ N(0, sigma_n^2), with the rater's noise sigma_n
learned. It is a BoTorch ``SingleTaskGP``, so every BoTorch acquisition function takes it.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import gpytorch
import torch
from botorch.fit import fit_gpytorch_mll
from botorch.models import SingleTaskGP
from botorch.models.transforms.input import Normalize
from botorch.models.transforms.outcome import Standardize
from gpytorch.constraints import GreaterThan
from gpytorch.kernels import Kernel, MaternKernel, ScaleKernel
from gpytorch.likelihoods import GaussianLikelihood
from gpytorch.mlls import ExactMarginalLogLikelihood
from gpytorch.priors import LogNormalPrior
from torch import Tensor

from rewardgp._checks import as_tensor, check_finite, check_like, check_nonempty, check_same_length
from rewardgp.models.kernels import squared_exponential
from rewardgp.models.registry import MODELS, ModelFactory, ModelSpec, build

#: Up to this many ratings GPyTorch solves by Cholesky (its default, 800, switches to
#: conjugate gradients and Lanczos, which took minutes and 11 GB per prediction at 3,000
#: ratings here, where a Cholesky factor takes 72 MB).
MAX_CHOLESKY_SIZE = 20_000


def exact_solves() -> gpytorch.settings.max_cholesky_size:
    """A context in which GPyTorch uses exact Cholesky solves up to :data:`MAX_CHOLESKY_SIZE`."""
    return gpytorch.settings.max_cholesky_size(MAX_CHOLESKY_SIZE)


@dataclass(frozen=True)
class RefitRule:
    """When :meth:`RewardGP.refit` fits the hyperparameters again, and from which starts.

    A refit starts warm (the previous hyperparameters). It also starts fresh (the factory's
    initial values) while there are few ratings, where poor optima live, and then each time
    the number of ratings reaches the next power of two: O(log n) fresh fits in a run instead
    of one at every refit (in the demo's runs the fresh start never ended meaningfully above
    the warm one: ``benchmarks/results/demo_speed_gains.txt``).

    ``skip_below`` can also skip the warm fit, conditioning on the new ratings with the
    previous hyperparameters, where the start is already nearly stationary:
    ``n * max|g|^2 < skip_below``, with ``g`` the gradient of the per-rating log marginal
    likelihood (with priors) in the optimiser's raw hyperparameters (:meth:`RewardGP.fit_gradient`).
    It is off by default: in the same runs a threshold that skips a useful share of the fits
    also skipped fits that gained a lot (the same file).

    The decision reads only the ratings and the model refitted, so a resumed run makes it again.

    Attributes:
        fresh_up_to: Up to this many ratings every refit also starts fresh.
        fresh_at_powers_of_two: Past ``fresh_up_to``, start fresh too when the number of
            ratings reaches a power of two.
        skip_below: The skip threshold on ``n * max|g|^2`` (``0``: always fit).
    """

    fresh_up_to: int = 8
    fresh_at_powers_of_two: bool = True
    skip_below: float = 0.0

    def fresh_start_due(self, before: int, after: int) -> bool:
        """Whether a refit from ``before`` to ``after`` ratings also starts fresh."""
        if after <= self.fresh_up_to:
            return True
        return self.fresh_at_powers_of_two and after.bit_length() > max(before, 1).bit_length()


#: Every refit fits from both starts: the rule before issue 16, kept for comparisons.
EXHAUSTIVE_REFITS = RefitRule(fresh_up_to=2**62, skip_below=0.0)

#: The rule :meth:`RewardGP.refit` follows unless given another one.
REFIT_RULE = RefitRule()


@dataclass(frozen=True)
class Hyperparameters:
    """A reward GP's hyperparameters in the units of the raw outcomes and ratings.

    Attributes:
        signal_std: ``theta0``, the prior standard deviation of f (rating units).
        lengthscale: ``theta1`` per outcome dimension, ``d`` (outcome units; with the
            isotropic kernel on normalised inputs the ratio between dimensions is the
            ratio of their observed ranges).
        noise_std: ``sigma_n``, the rater's noise (rating units).
    """

    signal_std: float
    lengthscale: Tensor
    noise_std: float


def check_outcomes_and_ratings(outcomes: object, ratings: object) -> tuple[Tensor, Tensor]:
    """Validate a batch of outcomes ``n x d`` and ratings ``n`` (or ``n x 1``).

    Args:
        outcomes: ``n x d`` floating-point outcome features, finite.
        ratings: ``n`` or ``n x 1`` ratings, finite, of the outcomes' dtype and device.

    Returns:
        Both as tensors, ratings flattened to ``n``.

    Raises:
        ValueError: A wrong shape, dtype or device, no rows, or a value that is not finite.
    """
    outcomes = as_tensor("outcomes", outcomes, ndim=2)
    if not outcomes.is_floating_point():
        raise ValueError(f"outcomes must be floating point; got {outcomes.dtype}")
    ratings = as_tensor("ratings", ratings, ndim=(1, 2))
    if ratings.dim() == 2:
        if ratings.shape[1] != 1:
            raise ValueError(f"ratings must have shape (n,) or (n, 1); got {tuple(ratings.shape)}")
        ratings = ratings.squeeze(-1)
    check_nonempty("outcomes", outcomes)
    check_same_length("outcomes", outcomes, "ratings", ratings)
    check_like("ratings", ratings, outcomes, "outcomes")
    check_finite("outcomes", outcomes)
    check_finite("ratings", ratings)
    return outcomes, ratings


class RewardGP(SingleTaskGP):
    """An exact GP reward model over outcome features, fitted to noisy ratings.

    Inputs are normalised to the unit cube (BoTorch's ``Normalize``) and ratings
    standardised (``Standardize``); the default kernel is the paper's scaled squared
    exponential (Daniel et al. 2014, eq. 2) on the normalised inputs. Hyperparameters
    ``theta0, theta1, sigma_n`` are fitted by maximising the exact marginal likelihood
    with BoTorch's :func:`~botorch.fit.fit_gpytorch_mll` (:meth:`fit`).

    A model built by name (:func:`~rewardgp.models.build_model`, or this class with its
    default kernel, which is the model ``"gp"``) records how it was built in :attr:`spec`;
    refits build through the same factory, and a saved model is rebuilt from it.

    Example:
        >>> model = RewardGP(outcomes, ratings).fit()
        >>> mean, std = model.predict(library.outcomes)
    """

    #: How the model was built (a registered factory's name and plain arguments), or
    #: ``None`` for a model given its own modules.
    spec: ModelSpec | None

    def __init__(
        self,
        outcomes: Tensor,
        ratings: Tensor,
        *,
        covar_module: Kernel | None = None,
        ard: bool = False,
        priors: bool = True,
        noise_lower: float = 1e-6,
        normalize_inputs: bool = True,
    ) -> None:
        """A reward GP on ``(outcomes, ratings)``, unfitted (call :meth:`fit`).

        Args:
            outcomes: ``n x d`` outcome features (float64 recommended).
            ratings: ``n`` (or ``n x 1``) ratings, finite, of the outcomes' dtype and device.
            covar_module: Any GPyTorch kernel on ``d`` inputs; default
                :func:`~rewardgp.models.kernels.squared_exponential`. A model given its own
                kernel has no :attr:`spec` (register a factory to save it by name).
            ard: With the default kernel, one lengthscale per outcome dimension.
            priors: Weak priors, BoTorch's defaults (Hvarfner et al. 2024): ``LogNormal(-4, 1)``
                on the standardised noise variance and the dimension-scaled log-normal prior on
                the lengthscales. With a handful of noisy ratings the plain maximum-likelihood
                estimate often interpolates the noise (sigma_n -> 0), and then the lambda rule
                asks about everything; ``priors=False`` is the paper's plain ML-II.
            noise_lower: Lower bound of the (standardised) noise variance.
            normalize_inputs: Apply ``Normalize``; turn off for inputs already on a unit scale.

        Raises:
            ValueError: Outcomes or ratings of the wrong shape, dtype or device, or not finite.
        """
        outcomes, ratings = check_outcomes_and_ratings(outcomes, ratings)
        d = outcomes.shape[-1]
        self._config: dict[str, Any] = {
            "covar_module": covar_module,
            "ard": ard,
            "priors": priors,
            "noise_lower": noise_lower,
            "normalize_inputs": normalize_inputs,
        }
        if covar_module is None:
            covar_module = squared_exponential(d, ard=ard, lengthscale_prior=priors)
        likelihood = GaussianLikelihood(
            noise_constraint=GreaterThan(noise_lower),
            noise_prior=LogNormalPrior(loc=-4.0, scale=1.0) if priors else None,
        )
        likelihood.noise = max(0.1, 2 * noise_lower)  # standardised units
        super().__init__(
            outcomes,
            ratings.unsqueeze(-1),
            likelihood=likelihood,
            covar_module=covar_module,
            outcome_transform=Standardize(m=1),
            input_transform=Normalize(d=d) if normalize_inputs else None,
        )
        self._outcomes = outcomes
        self._ratings = ratings
        self.spec: ModelSpec | None = None
        self._factory: ModelFactory | None = None
        if self._config["covar_module"] is None and type(self) is RewardGP:  # the model "gp"
            self.spec = ModelSpec(
                "gp",
                {
                    "ard": bool(ard),
                    "priors": bool(priors),
                    "noise_lower": float(noise_lower),
                    "normalize_inputs": bool(normalize_inputs),
                },
            )
            self._factory = reward_gp

    @property
    def outcomes(self) -> Tensor:
        """The raw training outcomes, ``n x d``."""
        return self._outcomes

    @property
    def ratings(self) -> Tensor:
        """The raw training ratings, ``n``."""
        return self._ratings

    @property
    def outcome_dim(self) -> int:
        """The outcome dimension ``d``."""
        return self._outcomes.shape[-1]

    def fit(self, **kwargs: Any) -> RewardGP:
        """Fit the hyperparameters by maximising the exact marginal likelihood; returns ``self``.

        Keyword arguments go to :func:`botorch.fit.fit_gpytorch_mll`.
        """
        mll = ExactMarginalLogLikelihood(self.likelihood, self)
        # BoTorch retries a failed fit from random starts drawn from the global generator;
        # a fixed private stream keeps the fit a function of the data alone.
        with torch.random.fork_rng(), exact_solves():
            torch.manual_seed(0)
            fit_gpytorch_mll(mll, **kwargs)
        self.eval()
        return self

    def log_marginal_likelihood(self) -> float:
        """The (per-datum) exact log marginal likelihood plus log priors at the current hyperparameters."""
        mll = ExactMarginalLogLikelihood(self.likelihood, self)
        self.train()
        with torch.no_grad(), exact_solves():
            value = mll(self(*self.train_inputs), self.train_targets)
        self.eval()
        return float(value)

    def fit_gradient(self) -> float:
        """The largest gradient of the fit's objective at the current hyperparameters.

        The objective is :func:`~botorch.fit.fit_gpytorch_mll`'s: the per-rating exact log
        marginal likelihood plus log priors, in the raw (unconstrained) parameters the
        optimiser moves; the fit stops when this is below its tolerance (1e-5).
        """
        mll = ExactMarginalLogLikelihood(self.likelihood, self)
        mll.train()
        parameters = [p for p in mll.parameters() if p.requires_grad]
        with exact_solves():
            value = mll(self(*self.train_inputs), self.train_targets)
            grads = torch.autograd.grad(value, parameters, allow_unused=True)
        self.eval()
        return max((float(g.abs().max()) for g in grads if g is not None), default=0.0)

    def refit(self, outcomes: Tensor, ratings: Tensor, *, rule: RefitRule | None = None) -> RewardGP:
        """A model of this configuration fitted to ``(outcomes, ratings)``.

        The warm start is these hyperparameters; a fresh one (a model built by name starts
        from its factory's initial values) is added where ``rule`` says; the fit with the
        higher marginal likelihood wins. Warm starts alone can stay for good in a poor
        optimum found on the first few ratings (an interpolating, noise-free fit, say). A
        model given its own kernel, and a deep kernel, start warm only; a deep kernel always
        fits. Where ``rule`` says the warm start is already good enough, no fit is run: the
        model is these hyperparameters on the new data (the scaling follows the data).

        Args:
            outcomes: ``n x d`` all outcomes to fit to.
            ratings: ``n`` their ratings.
            rule: When to fit and from which starts; ``None``: :data:`REFIT_RULE`.
        """
        rule = REFIT_RULE if rule is None else rule
        warm = self.with_data(outcomes, ratings)
        deep = hasattr(self, "feature_extractor")
        n = warm.ratings.numel()
        fresh = self._factory is not None and not deep and rule.fresh_start_due(self._ratings.numel(), n)
        if not fresh and not deep and rule.skip_below > 0:
            try:
                stationary = n * warm.fit_gradient() ** 2 < rule.skip_below
            except Exception:  # a start that cannot be evaluated is fitted (and there handled)
                stationary = False
            if stationary:
                warm.eval()
                return warm
        if not fresh:
            try:
                return warm.fit()
            except Exception:  # a failed fit keeps the start
                warm.eval()
                return warm
        starts = [warm, self.new_like(outcomes, ratings)]  # the fresh one: the factory's kernel
        candidates = []
        for model in starts:
            try:
                candidates.append((model.fit().log_marginal_likelihood(), model))
            except Exception:  # a failed fit is not a candidate
                continue
        if not candidates:
            warm.eval()
            return warm
        return max(candidates, key=lambda c: c[0])[1]

    def check_outcomes(self, name: str, outcomes: object) -> Tensor:
        """Validate a batch of query outcomes ``m x d`` against this model."""
        outcomes = as_tensor(name, outcomes, ndim=2)
        if outcomes.shape[-1] != self.outcome_dim:
            raise ValueError(
                f"{name} must have {self.outcome_dim} columns (the outcome dimension); "
                f"got shape {tuple(outcomes.shape)}"
            )
        check_like(name, outcomes, self._outcomes, "the model's training outcomes")
        check_finite(name, outcomes)
        return outcomes

    def predict(self, outcomes: Tensor) -> tuple[Tensor, Tensor]:
        """Posterior mean and standard deviation of the latent reward f, in rating units.

        Args:
            outcomes: ``m x d`` outcome features.

        Returns:
            ``(mean, std)``, each of shape ``m``; ``std`` excludes the rater's noise.
        """
        outcomes = self.check_outcomes("outcomes", outcomes)
        self.eval()
        with torch.no_grad(), exact_solves():
            posterior = self.posterior(outcomes)
            return posterior.mean.squeeze(-1), posterior.variance.clamp_min(0.0).sqrt().squeeze(-1)

    @property
    def noise_std(self) -> Tensor:
        """sigma_n, the rater's noise standard deviation in rating units (a scalar tensor)."""
        noise = self.likelihood.noise.detach().squeeze()
        return noise.sqrt() * self.outcome_transform.stdvs.squeeze()

    def hyperparameters(self) -> Hyperparameters:
        """``theta0, theta1, sigma_n`` in raw units (the default, scaled kernel only)."""
        if not isinstance(self.covar_module, ScaleKernel) or self.covar_module.base_kernel.lengthscale is None:
            raise TypeError("hyperparameters() needs a ScaleKernel over a kernel with a lengthscale")
        stdv = self.outcome_transform.stdvs.squeeze()
        lengthscale = self.covar_module.base_kernel.lengthscale.detach().reshape(-1)
        if self._config["normalize_inputs"]:
            lengthscale = lengthscale * self.input_transform.coefficient.detach().reshape(-1)
        else:
            lengthscale = lengthscale.expand(self.outcome_dim)
        signal = self.covar_module.outputscale.detach().sqrt() * stdv
        return Hyperparameters(
            signal_std=float(signal), lengthscale=lengthscale.clone(), noise_std=float(self.noise_std)
        )

    def add_ratings(self, outcomes: Tensor, ratings: Tensor, *, refit: bool = False) -> RewardGP:
        """A model that has also seen ``(outcomes, ratings)``; ``self`` is left unchanged.

        Without ``refit`` it is BoTorch's cheap conditioning
        (:meth:`~botorch.models.model.Model.condition_on_observations`): the same
        hyperparameters and the same input and rating scaling, an updated posterior.
        With ``refit`` the hyperparameters are fitted again on all ratings (:meth:`refit`:
        warm and fresh starts; the scaling follows the new data).

        Args:
            outcomes: ``m x d`` new outcomes.
            ratings: ``m`` new ratings.
            refit: Refit the hyperparameters on all data.
        """
        outcomes = self.check_outcomes("outcomes", outcomes)
        outcomes, ratings = check_outcomes_and_ratings(outcomes, ratings)
        all_outcomes = torch.cat([self._outcomes, outcomes])
        all_ratings = torch.cat([self._ratings, ratings])
        if refit:
            return self.refit(all_outcomes, all_ratings)
        self.eval()
        with torch.no_grad():
            self.posterior(outcomes)  # fills the caches that conditioning extends
        with torch.no_grad():  # no autograd graph through the caches: it would chain every update
            new = self.condition_on_observations(outcomes, ratings.unsqueeze(-1))
        new._outcomes, new._ratings = all_outcomes, all_ratings
        return new

    def with_data(self, outcomes: Tensor, ratings: Tensor) -> RewardGP:
        """A new model of this configuration on other data, with these hyperparameters (no fit).

        The input and rating scaling follow the new data.
        """
        new = self.new_like(outcomes, ratings)
        hyper = {
            k: v for k, v in self.state_dict().items() if not k.startswith(("input_transform.", "outcome_transform."))
        }
        new.load_state_dict(hyper, strict=False)
        return new

    def new_like(self, outcomes: Tensor, ratings: Tensor) -> RewardGP:
        """A new, unfitted model of this configuration on other data.

        A model built by name is built again by its factory (so its kernel starts from the
        factory's initial values) and keeps its :attr:`spec`; a kernel the model was given
        is copied as it is.
        """
        if self._factory is not None:
            return build(self._factory, self.spec, outcomes, ratings)
        config = {k: copy.deepcopy(v) if isinstance(v, torch.nn.Module) else v for k, v in self._config.items()}
        return type(self)(outcomes, ratings, **config)


@MODELS.register(
    "gp", help="the paper's scaled squared exponential (kwargs: ard, priors, noise_lower, normalize_inputs)"
)
def reward_gp(
    outcomes: Tensor,
    ratings: Tensor,
    *,
    ard: bool = False,
    priors: bool = True,
    noise_lower: float = 1e-6,
    normalize_inputs: bool = True,
) -> RewardGP:
    """The model ``"gp"``: :class:`RewardGP` with the paper's scaled squared exponential.

    Args:
        outcomes: ``n x d`` outcome features.
        ratings: ``n`` ratings.
        ard: One lengthscale per outcome dimension.
        priors: BoTorch's weak priors on the noise and the lengthscales (see :class:`RewardGP`).
        noise_lower: Lower bound of the (standardised) noise variance.
        normalize_inputs: Normalise the outcomes to the unit cube.
    """
    return RewardGP(
        outcomes, ratings, ard=ard, priors=priors, noise_lower=noise_lower, normalize_inputs=normalize_inputs
    )


#: The smoothness parameters GPyTorch's Matérn kernel implements.
MATERN_NU = (0.5, 1.5, 2.5)


@MODELS.register("matern", help="a scaled Matern kernel (kwargs: nu in 0.5/1.5/2.5, ard, priors, noise_lower, ...)")
def matern_reward_gp(
    outcomes: Tensor,
    ratings: Tensor,
    *,
    nu: float = 2.5,
    ard: bool = False,
    priors: bool = True,
    noise_lower: float = 1e-6,
    normalize_inputs: bool = True,
) -> RewardGP:
    """The model ``"matern"``: :class:`RewardGP` with a scaled Matérn kernel (GPyTorch's).

    The squared exponential's constraints, lengthscale prior and initial values
    (:func:`~rewardgp.models.kernels.squared_exponential`) around a Matérn base kernel, so
    that the two models differ in the kernel's smoothness only.

    Args:
        outcomes: ``n x d`` outcome features.
        ratings: ``n`` ratings.
        nu: The smoothness, one of 0.5, 1.5, 2.5 (2.5: twice differentiable).
        ard: One lengthscale per outcome dimension.
        priors: BoTorch's weak priors on the noise and the lengthscales (see :class:`RewardGP`).
        noise_lower: Lower bound of the (standardised) noise variance.
        normalize_inputs: Normalise the outcomes to the unit cube.

    Raises:
        ValueError: ``nu`` is not one of :data:`MATERN_NU`.
    """
    if nu not in MATERN_NU:
        raise ValueError(f"nu must be one of {MATERN_NU}; got {nu!r}")
    outcomes = as_tensor("outcomes", outcomes, ndim=2)
    kernel = squared_exponential(outcomes.shape[-1], ard=ard, lengthscale_prior=priors)
    se = kernel.base_kernel
    base = MaternKernel(
        nu=float(nu),
        ard_num_dims=se.ard_num_dims,
        lengthscale_constraint=se.raw_lengthscale_constraint,
        lengthscale_prior=getattr(se, "lengthscale_prior", None),
    )
    base.lengthscale = se.lengthscale.detach().clone()
    kernel.base_kernel = base
    return RewardGP(
        outcomes,
        ratings,
        covar_module=kernel,
        priors=priors,
        noise_lower=noise_lower,
        normalize_inputs=normalize_inputs,
    )
