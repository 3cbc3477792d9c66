"""Deep kernels over raw recordings, trained on a few ratings and on the library's unrated rollouts.

A raw outcome (:mod:`rewardgp.tasks.raw`) is a recording resampled to ``L`` samples of ``k``
channels and flattened, ``d = L * k`` (sample by sample). The models here put a feature
extractor over that recording under a squared-exponential kernel on ``p`` features,
``k(o, o') = k_SE(g(o), g(o'))`` (Wilson et al. 2016, eq. 5), and train it on the exact
marginal likelihood:

- ``"deep_sequence"`` (:class:`SequenceDeepKernelRewardGP`): on the ratings alone.
- ``"deep_sequence_pretrained"`` (:class:`PretrainedSequenceRewardGP`): the extractor is first
  the encoder of an autoencoder trained on every outcome in the library (rated or not, which
  the active learner hands over through ``observe_unrated``), retrained as the library grows,
  and the marginal likelihood's training stays near it.

With ``distance=`` (:class:`RawDistance`) the kernel also sees the recording itself (times, or
plus, an SE on it at a scale the marginal likelihood does not choose), so that its variance grows
away from the ratings even where the extractor maps far-apart recordings together (feature
collapse, van Amersfoort et al. 2021).

Deep kernels overfit the marginal likelihood on small data (Ober et al. 2021: the network
correlates the few training points it sees and the evidence rewards it). Two guards, both
measured in ``benchmarks/raw_outcomes.py``: decoupled weight decay of the network towards an
anchor (zero, or the autoencoder's encoder: L2-SP, Li et al. 2018), and a model choice by
held-out likelihood: training keeps the checkpoint with the best leave-one-out log predictive
density, which a GP has in closed form (Rasmussen & Williams 2006, eq. 5.10-5.12), among
checkpoints every ``check_every`` steps, the start included (the warm model a refit begins
from, or the pretrained features).
"""

from __future__ import annotations

import inspect
import math
from typing import Any

import torch
from gpytorch.distributions import MultivariateNormal
from gpytorch.mlls import ExactMarginalLogLikelihood
from linear_operator.operators import DenseLinearOperator
from torch import Tensor, nn

from rewardgp.models.deep_kernel import DeepKernelRewardGP
from rewardgp.models.kernels import squared_exponential
from rewardgp.models.registry import MODELS, ModelSpec
from rewardgp.tasks.raw import RAW_SAMPLES

#: Extractor architectures over a recording (``architecture=``).
ARCHITECTURES = ("conv", "mlp", "linear")

#: How the kernel sees the raw recording besides the learned features (``distance=``): not at
#: all, a fixed-scale SE on it added to the deep kernel, or multiplying it (:class:`RawDistance`).
DISTANCES = ("none", "sum", "product", "gp_sum")


class ChannelStandardize(nn.Module):
    """``... x (L * k)`` flattened recordings to ``... x L x k``, each channel standardised.

    One mean and standard deviation per channel over all samples and outcomes: a trace keeps
    its shape over time (a column-wise scaling would stretch each sample differently), and a
    channel that is constant in the data (no contact yet) has scale 1, not 0.

    Args:
        samples: ``L``.
        channels: ``k``.
        persistent: Whether the statistics are in the state dict (a model's own statistics
            from its training outcomes are not: they are computed again from them).
    """

    def __init__(self, samples: int, channels: int, *, persistent: bool, dtype: torch.dtype, device: Any = None):
        super().__init__()
        self.samples, self.channels = samples, channels
        self.register_buffer("mean", torch.zeros(channels, dtype=dtype, device=device), persistent=persistent)
        self.register_buffer("std", torch.ones(channels, dtype=dtype, device=device), persistent=persistent)

    def set_from(self, outcomes: Tensor) -> None:
        """Set the statistics from ``outcomes`` (``n x (L * k)``)."""
        x = outcomes.detach().reshape(-1, self.samples, self.channels).to(self.mean)
        self.mean.copy_(x.mean(dim=(0, 1)))
        std = x.std(dim=(0, 1), correction=0) if x.shape[0] * x.shape[1] > 1 else torch.ones_like(self.mean)
        self.std.copy_(torch.where(std > 1e-12 * (1 + self.mean.abs()), std, torch.ones_like(std)))

    def forward(self, x: Tensor) -> Tensor:
        return (x.reshape(*x.shape[:-1], self.samples, self.channels) - self.mean) / self.std


class SequenceExtractor(nn.Module):
    """A feature extractor ``g``: flattened recordings ``... x (L * k)`` to features ``... x p``.

    ``conv``: two 1-D convolutions over time (``k -> c -> c`` channels, width 5, stride 2,
    tanh), flattened, then a linear layer to ``p``; ``mlp``: one tanh layer of ``hidden`` units
    over the whole standardised recording, then linear to ``p``; ``linear``: one linear layer from
    the standardised recording to ``p`` (a learned projection). Weights are drawn uniformly in
    ``+-1/sqrt(fan_in)`` from ``generator``, biases zero (the same seed, the same network).

    Args:
        samples: ``L``.
        channels: ``k``.
        feature_dim: ``p``.
        architecture: ``conv``, ``mlp`` or ``linear``.
        hidden: ``c`` (conv) or the hidden units (mlp); unused by ``linear``.
        persistent_stats: Whether the standardisation is in the state dict.
        generator: Draws the initial weights.
    """

    def __init__(
        self,
        samples: int,
        channels: int,
        feature_dim: int,
        *,
        architecture: str = "conv",
        hidden: int = 16,
        persistent_stats: bool = False,
        generator: torch.Generator | None = None,
        dtype: torch.dtype = torch.float64,
        device: Any = None,
    ) -> None:
        super().__init__()
        if architecture not in ARCHITECTURES:
            raise ValueError(f"architecture must be one of {ARCHITECTURES}; got {architecture!r}")
        self.architecture = architecture
        self.standardize = ChannelStandardize(samples, channels, persistent=persistent_stats, dtype=dtype)
        kw = {"dtype": dtype}
        if architecture == "conv":
            length = samples
            for _ in range(2):
                length = (length + 2 * 2 - 5) // 2 + 1
            self.body = nn.Sequential(
                nn.Conv1d(channels, hidden, 5, stride=2, padding=2, **kw),
                nn.Tanh(),
                nn.Conv1d(hidden, hidden, 5, stride=2, padding=2, **kw),
                nn.Tanh(),
                nn.Flatten(),
                nn.Linear(hidden * length, feature_dim, **kw),
            )
        elif architecture == "linear":
            self.body = nn.Sequential(nn.Flatten(), nn.Linear(samples * channels, feature_dim, **kw))
        else:
            self.body = nn.Sequential(
                nn.Flatten(),
                nn.Linear(samples * channels, hidden, **kw),
                nn.Tanh(),
                nn.Linear(hidden, feature_dim, **kw),
            )
        _init_uniform(self.body, generator)
        self.to(device)

    def forward(self, x: Tensor) -> Tensor:
        batch = x.shape[:-1]
        z = self.standardize(x.reshape(-1, x.shape[-1]))  # n x L x k
        if self.architecture == "conv":
            z = z.transpose(-1, -2)  # n x k x L
        return self.body(z).reshape(*batch, -1)


def _init_uniform(module: nn.Module, generator: torch.Generator | None) -> None:
    """Weights uniform in ``+-1/sqrt(fan_in)`` from ``generator``, biases zero (module order)."""
    with torch.no_grad():
        for layer in module.modules():
            if isinstance(layer, (nn.Linear, nn.Conv1d)):
                w = layer.weight
                bound = 1.0 / math.sqrt(w[0].numel())
                w.copy_((torch.rand(w.shape, generator=generator, dtype=w.dtype) * 2 - 1) * bound)
                layer.bias.zero_()


class SequenceAutoencoder(nn.Module):
    """An autoencoder of recordings: a :class:`SequenceExtractor` and a tanh MLP decoder back.

    The reconstruction loss is the mean squared error of the standardised recording
    (per channel statistics of the data it was last trained on, held in its encoder).

    Args:
        samples, channels, feature_dim, architecture, hidden: The encoder's
            (:class:`SequenceExtractor`); the decoder has ``max(hidden, 32)`` hidden units.
        generator: Draws the initial weights.
    """

    def __init__(
        self,
        samples: int,
        channels: int,
        feature_dim: int,
        *,
        architecture: str,
        hidden: int,
        generator: torch.Generator | None,
        dtype: torch.dtype,
        device: Any = None,
    ) -> None:
        super().__init__()
        self.encoder = SequenceExtractor(
            samples,
            channels,
            feature_dim,
            architecture=architecture,
            hidden=hidden,
            persistent_stats=True,
            generator=generator,
            dtype=dtype,
        )
        width = max(hidden, 32)
        self.decoder = nn.Sequential(
            nn.Linear(feature_dim, width, dtype=dtype), nn.Tanh(), nn.Linear(width, samples * channels, dtype=dtype)
        )
        _init_uniform(self.decoder, generator)
        self.to(device)

    def reconstruction_loss(self, outcomes: Tensor) -> Tensor:
        """Mean squared error of the standardised recordings ``outcomes`` (``n x (L * k)``), a scalar."""
        target = self.encoder.standardize(outcomes).flatten(-2)
        return (self.decoder(self.encoder(outcomes)) - target).pow(2).mean()

    def train_on(self, outcomes: Tensor, *, steps: int, lr: float = 3e-3, restandardize: bool = True) -> list[float]:
        """Full-batch Adam on the reconstruction loss of ``outcomes`` (deterministic); returns the curve.

        Args:
            outcomes: ``n x (L * k)`` recordings.
            steps: Adam steps (from the current weights: a refresh continues the last training).
            lr: The learning rate.
            restandardize: First set the channel statistics from ``outcomes``.
        """
        if restandardize:
            self.encoder.standardize.set_from(outcomes)
        optimizer = torch.optim.Adam(self.parameters(), lr=lr)
        curve = []
        for _ in range(steps):
            optimizer.zero_grad()
            loss = self.reconstruction_loss(outcomes)
            loss.backward()
            optimizer.step()
            curve.append(float(loss.detach()))
        return curve


class RawDistance(nn.Module):
    """A squared-exponential kernel on the raw recording beside the deep kernel (``distance=``).

    The deep kernel maps a recording to a few features, so two very different recordings can
    share them, and its variance need not grow away from the ratings (feature collapse, van
    Amersfoort et al. 2021). A kernel on the recording itself is distance-aware by
    construction, as long as its scale is not the marginal likelihood's to stretch until every
    outcome looks alike:

    - ``product``: ``k = k_deep(g(o), g(o')) * k_raw(o, o')`` with
      ``k_raw = exp(-|u - u'|^2 / (2 l^2))``, ``u`` the recording standardised per channel and
      flattened, ``l = scale * median |u_i - u_j|`` over the training pairs (fixed); the
      posterior variance far from every rated outcome (``k_raw -> 0``) returns to the prior's.
    - ``sum``: ``k = k_deep + s_raw * k_raw`` (same ``k_raw``), ``s_raw`` trained (additive
      kernels, Duvenaud et al. 2011).
    - ``gp_sum``: ``k = k_deep + k_gp`` with ``k_gp`` the plain reward GP's kernel on the raw
      recording (an isotropic SE on the min-max normalised inputs, Daniel et al. 2014 eq. 2),
      its outputscale and lengthscale fitted first by that GP's own marginal likelihood and
      then held fixed while the deep kernel trains: the model is the plain raw GP plus what
      the learned features explain beyond it, and its variance is at least the raw GP's
      wherever the deep kernel's is small.

    Args:
        kind: ``product``, ``sum`` or ``gp_sum``.
        scale: ``l`` in units of the median pairwise distance (``product``, ``sum``).
    """

    def __init__(self, kind: str, *, scale: float, dtype: torch.dtype, device: Any = None) -> None:
        super().__init__()
        if kind not in DISTANCES[1:]:
            raise ValueError(f"distance must be one of {DISTANCES}; got {kind!r}")
        if not scale > 0:
            raise ValueError(f"distance_scale must be > 0; got {scale!r}")
        self.kind, self.scale = kind, float(scale)
        like = {"dtype": dtype, "device": device}
        # the scale of k_raw: set from the training outcomes (product, sum) or by the raw GP's fit (gp_sum)
        self.register_buffer("lengthscale", torch.ones((), **like), persistent=kind == "gp_sum")
        self.register_buffer("fixed_outputscale", torch.ones((), **like), persistent=kind == "gp_sum")
        self.register_buffer("low", torch.zeros(1, **like), persistent=False)
        self.register_buffer("range", torch.ones(1, **like), persistent=False)
        if kind == "sum":  # softplus^-1 of 0.1: the raw term starts small beside the deep one
            self.raw_outputscale = nn.Parameter(torch.tensor(math.log(math.expm1(0.1)), **like))

    def set_from(self, standardized: Tensor) -> None:
        """The input scaling from the training outcomes' standardised recordings ``n x d``."""
        u = standardized.detach()
        low, high = u.min(dim=0).values, u.max(dim=0).values
        spread = high - low
        self.low, self.range = low, torch.where(spread > 1e-9, spread, torch.ones_like(spread))
        if self.kind == "gp_sum":
            return
        if u.shape[0] < 2:
            self.lengthscale.fill_(self.scale * math.sqrt(u.shape[-1]))
            return
        pairs = torch.pdist(u)
        median = float(pairs.median())
        self.lengthscale.fill_(self.scale * (median if median > 0 else math.sqrt(u.shape[-1])))

    def fit_scale(self, outcomes: Tensor, ratings: Tensor) -> Tensor:
        """``gp_sum``: the plain reward GP's (isotropic SE, its priors) hyperparameters on
        ``(outcomes, ratings)``, fitted by its marginal likelihood (BoTorch), held as ``k_gp``'s;
        returns that GP's standardised noise variance (a scalar)."""
        from rewardgp.models.gp import RewardGP  # not at the top: gp imports the registry

        gp = RewardGP(outcomes.detach(), ratings.detach()).fit()
        kernel = gp.covar_module
        self.lengthscale.fill_(float(kernel.base_kernel.lengthscale.detach().reshape(())))
        self.fixed_outputscale.fill_(float(kernel.outputscale.detach().reshape(())))
        return gp.likelihood.noise.detach().reshape(())

    def outputscale(self) -> Tensor:
        """``s_raw`` (a scalar): trained (``sum``), fitted by the raw GP (``gp_sum``) or 1."""
        if self.kind == "sum":
            return nn.functional.softplus(self.raw_outputscale)
        return self.fixed_outputscale

    def matrix(self, u1: Tensor, u2: Tensor) -> Tensor:
        """``k_raw`` of standardised recordings ``... x n x d`` and ``... x m x d``: ``... x n x m``."""
        if self.kind == "gp_sum":  # the raw GP's inputs: min-max normalised over the training outcomes
            u1, u2 = (u1 - self.low) / self.range, (u2 - self.low) / self.range
        u1, u2 = u1 / self.lengthscale, u2 / self.lengthscale
        sq = u1.pow(2).sum(-1, keepdim=True) - 2 * u1 @ u2.transpose(-1, -2) + u2.pow(2).sum(-1).unsqueeze(-2)
        return torch.exp(-0.5 * sq.clamp_min(0))

    def combine(self, deep: Tensor, u1: Tensor, u2: Tensor) -> Tensor:
        """The kernel matrix ``... x n x m`` from the deep kernel's ``deep`` (dense)."""
        raw = self.matrix(u1, u2)
        return deep * raw if self.kind == "product" else deep + self.outputscale() * raw


def _split_shape(d: int, samples: int) -> int:
    if not isinstance(samples, int) or samples < 1 or d % samples:
        raise ValueError(f"samples must divide the outcome dimension {d} (L samples of k channels); got {samples!r}")
    return d // samples


class SequenceDeepKernelRewardGP(DeepKernelRewardGP):
    """A deep-kernel reward GP over raw recordings, trained on its ratings alone: ``"deep_sequence"``.

    The extractor (:class:`SequenceExtractor`, standardised by its training outcomes' channel
    statistics) replaces BoTorch's ``Normalize``; the kernel is an ARD squared exponential on its
    ``p`` features. :meth:`fit` trains network and hyperparameters on the exact marginal
    likelihood with the two guards of the module docstring; :meth:`refit` starts warm and runs
    ``refit_steps``. Its posterior, ``noise_std`` and everything BoTorch's acquisition functions
    use are :class:`~rewardgp.models.RewardGP`'s.
    """

    _name = "deep_sequence"

    def __init__(
        self,
        outcomes: Tensor,
        ratings: Tensor,
        *,
        samples: int = RAW_SAMPLES,
        architecture: str = "conv",
        feature_dim: int = 4,
        hidden: int = 16,
        seed: int = 0,
        steps: int = 300,
        refit_steps: int = 60,
        lr: float = 0.01,
        weight_decay: float = 0.1,
        check_every: int = 20,
        noise_lower: float = 1e-4,
        priors: bool = True,
        distance: str = "none",
        distance_scale: float = 1.0,
        raw_noise: bool = False,
    ) -> None:
        """A deep-kernel reward GP on raw ``(outcomes, ratings)``, unfitted (call :meth:`fit`).

        Args:
            outcomes: ``n x (L * k)`` raw outcomes.
            ratings: ``n`` ratings.
            samples: ``L``.
            architecture: ``conv``, ``mlp`` or ``linear`` (:class:`SequenceExtractor`).
            feature_dim: ``p``.
            hidden: The extractor's width.
            seed: Seeds the initial weights (a private generator).
            steps: Adam steps of a first fit.
            refit_steps: Adam steps of a warm refit.
            lr: The learning rate.
            weight_decay: Decoupled decay of the network's weights towards its anchor, per unit of
                the learning rate (AdamW's convention).
            check_every: Steps between leave-one-out checkpoints; ``0`` keeps the last step.
            noise_lower: Lower bound of the standardised noise variance.
            priors: The log-normal prior on the noise (see :class:`~rewardgp.models.RewardGP`).
            distance: ``none``, or how a fixed-scale SE on the standardised recording joins the
                deep kernel, ``sum`` or ``product`` (:class:`RawDistance`).
            distance_scale: Its lengthscale over the training outcomes' median pairwise distance.
            raw_noise: With ``distance="gp_sum"``, hold the noise at the plain raw GP's fit too
                (the deep kernel's marginal likelihood shrinks it as the network correlates the
                ratings, Ober et al. 2021, and the lambda rule then asks about everything).
        """
        outcomes = torch.as_tensor(outcomes)
        if distance not in DISTANCES:
            raise ValueError(f"distance must be one of {DISTANCES}; got {distance!r}")
        if raw_noise and distance != "gp_sum":
            raise ValueError(f"raw_noise=True needs distance='gp_sum'; got distance={distance!r}")
        if outcomes.dim() != 2:
            raise ValueError(f"outcomes must have 2 dimensions; got shape {tuple(outcomes.shape)}")
        channels = _split_shape(outcomes.shape[-1], samples)
        for name, value in (("steps", steps), ("refit_steps", refit_steps), ("check_every", check_every)):
            if not isinstance(value, int) or value < 0:
                raise ValueError(f"{name} must be an integer >= 0; got {value!r}")
        if not lr > 0 or not weight_decay >= 0:
            raise ValueError(f"lr must be > 0 and weight_decay >= 0; got lr={lr!r}, weight_decay={weight_decay!r}")
        generator = torch.Generator().manual_seed(seed)
        extractor = SequenceExtractor(
            samples,
            channels,
            feature_dim,
            architecture=architecture,
            hidden=hidden,
            persistent_stats=self._persistent_stats(),
            generator=generator,
            dtype=outcomes.dtype,
            device=outcomes.device,
        )
        extractor.standardize.set_from(outcomes)
        super().__init__(
            outcomes,
            ratings,
            feature_extractor=extractor,
            feature_dim=feature_dim,
            covar_module=squared_exponential(feature_dim, ard=True),
            noise_lower=noise_lower,
            normalize_inputs=False,
            priors=priors,
        )
        self._generator = generator
        self.raw_noise = bool(raw_noise)
        #: The SE on the raw recording beside the deep kernel (``None`` with ``distance="none"``).
        self.raw_distance: RawDistance | None = None
        if distance != "none":
            self.raw_distance = RawDistance(
                distance, scale=distance_scale, dtype=outcomes.dtype, device=outcomes.device
            )
            self.raw_distance.set_from(self._standardized(outcomes))
        self.fit_steps, self.refit_steps, self.lr = steps, refit_steps, lr
        self.weight_decay, self.check_every = weight_decay, check_every
        #: The last fit's curve: ``{"step", "mll", "loo"}`` at each checkpoint (``mll`` per datum).
        self.training_curve: list[dict[str, float]] = []
        self.spec = ModelSpec(
            self._name,
            {
                "samples": samples,
                "architecture": architecture,
                "feature_dim": feature_dim,
                "hidden": hidden,
                "seed": seed,
                "steps": steps,
                "refit_steps": refit_steps,
                "lr": float(lr),
                "weight_decay": float(weight_decay),
                "check_every": check_every,
                "noise_lower": float(noise_lower),
                "priors": bool(priors),
                **({"distance": distance, "distance_scale": float(distance_scale)} if distance != "none" else {}),
                **({"raw_noise": True} if raw_noise else {}),
                **self._extra_spec(),
            },
        )
        self._factory = MODELS.get(self._name)

    @staticmethod
    def _persistent_stats() -> bool:
        return False

    def _extra_spec(self) -> dict[str, Any]:
        return {}

    def hyperparameters(self) -> Any:
        raise TypeError("a deep kernel's lengthscales live in its feature space; see noise_std")

    def _standardized(self, x: Tensor) -> Tensor:
        """The recordings ``... x (L * k)`` standardised per channel (the extractor's statistics)."""
        return self.feature_extractor.standardize(x).flatten(-2)

    def kernel_matrix(self, x: Tensor) -> tuple[Tensor, Any]:
        """The features ``... x n x p`` of recordings ``x`` (``... x n x d``) and their prior covariance."""
        z = self.feature_extractor(x)
        covar = self.covar_module(z)
        if self.raw_distance is not None:
            u = self._standardized(x)
            covar = DenseLinearOperator(self.raw_distance.combine(covar.to_dense(), u, u))
        return z, covar

    def forward(self, x: Tensor) -> MultivariateNormal:
        z, covar = self.kernel_matrix(x)
        return MultivariateNormal(self.mean_module(z), covar)

    def new_like(self, outcomes: Tensor, ratings: Tensor) -> SequenceDeepKernelRewardGP:
        new = super().new_like(outcomes, ratings)
        if self.raw_distance is not None:  # its trained scale (the lengthscale is the new data's)
            new.raw_distance.load_state_dict(self.raw_distance.state_dict())
        return new

    def embed(self, outcomes: Tensor) -> Tensor:
        """The learned features ``g(o)``, ``m x p``, of outcomes ``m x d`` (no gradient)."""
        outcomes = self.check_outcomes("outcomes", outcomes)
        with torch.no_grad():
            return self.feature_extractor(outcomes)

    def _anchor(self) -> list[Tensor]:
        """Where weight decay pulls the network: zero."""
        return [torch.zeros_like(p) for p in self.feature_extractor.parameters()]

    def _trained_parameters(self) -> tuple[list[nn.Parameter], list[nn.Parameter]]:
        network = list(self.feature_extractor.parameters())
        ids = {id(p) for p in network}
        fixed = ("autoencoder.", "likelihood.") if self.raw_noise else ("autoencoder.",)
        rest = [p for name, p in self.named_parameters() if id(p) not in ids and not name.startswith(fixed)]
        return network, rest

    def loo_log_predictive(self) -> Tensor:
        """The mean leave-one-out log predictive density of the standardised ratings (a scalar).

        ``log p(y_i | y_-i) = -log(s_i) / 2 - (y_i - mu_i)^2 / (2 s_i) - log(2 pi) / 2`` with
        ``mu_i = y_i - [K^-1 y]_i / [K^-1]_ii`` and ``s_i = 1 / [K^-1]_ii``, ``K`` the kernel
        matrix plus noise (Rasmussen & Williams 2006, eq. 5.10-5.12); differentiable.
        """
        (x,) = self.train_inputs
        z, covar = self.kernel_matrix(x)
        y = self.train_targets - self.mean_module(z)
        K = torch.as_tensor(covar.to_dense() if hasattr(covar, "to_dense") else covar)
        K = K + self.likelihood.noise.reshape(()) * torch.eye(y.shape[-1], dtype=y.dtype, device=y.device)
        inverse = torch.cholesky_inverse(torch.linalg.cholesky(K))
        precision = inverse.diagonal()
        residual = (inverse @ y) / precision
        return (0.5 * precision.log() - 0.5 * residual.pow(2) * precision - 0.5 * math.log(2 * math.pi)).mean()

    def fit(self, *, steps: int | None = None) -> SequenceDeepKernelRewardGP:
        """Train network and hyperparameters on the exact marginal likelihood; returns ``self``.

        Adam on ``-mll`` (per datum, with the noise prior), the network decayed towards
        :meth:`_anchor` after each step (decoupled, ``lr * weight_decay``), and the checkpoint
        with the best :meth:`loo_log_predictive` kept (every ``check_every`` steps and at the
        start). The curve is in :attr:`training_curve`.

        Args:
            steps: Adam steps (``None``: ``steps`` of the constructor).
        """
        steps = self.fit_steps if steps is None else steps
        if not isinstance(steps, int) or steps < 0:
            raise ValueError(f"steps must be an integer >= 0; got {steps!r}")
        if self.raw_distance is not None:  # in the extractor's standardisation, which pretraining may reset
            self.raw_distance.set_from(self._standardized(self.train_inputs[0]))
            if self.raw_distance.kind == "gp_sum":
                noise = self.raw_distance.fit_scale(self.outcomes, self.ratings)
                if self.raw_noise:
                    self.likelihood.noise = noise
        mll = ExactMarginalLogLikelihood(self.likelihood, self)
        mll.train()
        network, rest = self._trained_parameters()
        anchor = [a.detach().clone() for a in self._anchor()]
        optimizer = torch.optim.Adam([{"params": network}, {"params": rest}], lr=self.lr)
        inputs, targets = self.train_inputs, self.train_targets
        decay = self.lr * self.weight_decay
        self.training_curve = []
        best_loo, best_state = -math.inf, None
        for step in range(steps + 1):
            if step > 0:
                optimizer.zero_grad()
                loss = -mll(self(*inputs), targets)
                loss.backward()
                optimizer.step()
                if decay > 0:
                    with torch.no_grad():
                        for p, a in zip(network, anchor, strict=True):
                            p.sub_(decay * (p - a))
            if self.check_every and (step % self.check_every == 0 or step == steps):
                with torch.no_grad():
                    try:
                        loo = float(self.loo_log_predictive())
                        value = float(mll(self(*inputs), targets))
                    except (RuntimeError, ValueError):  # not positive definite: no candidate
                        loo, value = -math.inf, math.nan
                self.training_curve.append({"step": float(step), "mll": value, "loo": loo})
                if loo > best_loo:
                    best_loo, best_state = loo, {k: v.detach().clone() for k, v in self.state_dict().items()}
        if best_state is not None:
            self.load_state_dict(best_state)
        self.eval()
        return self

    def refit(self, outcomes: Tensor, ratings: Tensor) -> SequenceDeepKernelRewardGP:
        """A model of this configuration on ``(outcomes, ratings)``, trained from these weights
        for ``refit_steps`` (the leave-one-out choice includes the warm start itself)."""
        return self.with_data(outcomes, ratings).fit(steps=self.refit_steps)


class PretrainedSequenceRewardGP(SequenceDeepKernelRewardGP):
    """:class:`SequenceDeepKernelRewardGP` whose extractor is learned on unrated outcomes first:
    ``"deep_sequence_pretrained"``.

    Before a fit the model trains its autoencoder (:class:`SequenceAutoencoder`, encoder of the
    extractor's architecture) on the outcomes it was handed by :meth:`observe_unrated` (the
    active learner hands it its library, rated or not; without one, its training outcomes), if
    it has never been trained or their number grew by the factor ``refresh_growth`` since: then
    the extractor becomes its encoder and the fit runs its full ``steps``. The marginal
    likelihood's weight decay pulls the extractor towards the encoder (L2-SP). The autoencoder
    and the library size it was trained at are in the state dict, so a resumed run continues
    as an uninterrupted one.
    """

    _name = "deep_sequence_pretrained"

    def __init__(
        self,
        outcomes: Tensor,
        ratings: Tensor,
        *,
        pretrain_steps: int = 400,
        refresh_steps: int = 150,
        refresh_growth: float = 1.5,
        pretrain_lr: float = 3e-3,
        **kwargs: Any,
    ) -> None:
        """A deep-kernel reward GP whose extractor is pretrained on unrated outcomes, unfitted.

        Args:
            outcomes: ``n x (L * k)`` raw outcomes.
            ratings: ``n`` ratings.
            pretrain_steps: Adam steps of the first autoencoder training.
            refresh_steps: Adam steps of a refresh (continuing from the last weights).
            refresh_growth: Retrain when the outcomes handed over number this factor times those
                of the last training.
            pretrain_lr: The autoencoder's learning rate.
            **kwargs: :class:`SequenceDeepKernelRewardGP`'s.
        """
        for name, value in (("pretrain_steps", pretrain_steps), ("refresh_steps", refresh_steps)):
            if not isinstance(value, int) or value < 0:
                raise ValueError(f"{name} must be an integer >= 0; got {value!r}")
        if not refresh_growth > 1:
            raise ValueError(f"refresh_growth must be > 1; got {refresh_growth!r}")
        self._pretrain = {
            "pretrain_steps": pretrain_steps,
            "refresh_steps": refresh_steps,
            "refresh_growth": float(refresh_growth),
            "pretrain_lr": float(pretrain_lr),
        }
        super().__init__(outcomes, ratings, **kwargs)
        e = self.feature_extractor
        self.autoencoder = SequenceAutoencoder(
            e.standardize.samples,
            e.standardize.channels,
            self.spec.kwargs["feature_dim"],
            architecture=e.architecture,
            hidden=self.spec.kwargs["hidden"],
            generator=self._generator,
            dtype=self.outcomes.dtype,
            device=self.outcomes.device,
        )
        self.register_buffer("pretrained_at", torch.zeros((), dtype=torch.long, device=self.outcomes.device))
        self._unrated: Tensor | None = None
        #: The autoencoder's reconstruction loss per step of its last training (empty if none).
        self.pretraining_curve: list[float] = []

    @staticmethod
    def _persistent_stats() -> bool:
        return True

    def _extra_spec(self) -> dict[str, Any]:
        return dict(self._pretrain)

    def observe_unrated(self, outcomes: Tensor) -> None:
        """Hand over the outcomes to learn the representation from (``N x d``, rated or not)."""
        outcomes = self.check_outcomes("unrated outcomes", outcomes)
        self._unrated = outcomes.detach()

    def new_like(self, outcomes: Tensor, ratings: Tensor) -> PretrainedSequenceRewardGP:
        new = super().new_like(outcomes, ratings)
        new.autoencoder.load_state_dict(self.autoencoder.state_dict())
        new.pretrained_at.copy_(self.pretrained_at)
        new._unrated = self._unrated
        return new

    def _anchor(self) -> list[Tensor]:
        """Where weight decay pulls the network: the autoencoder's encoder (L2-SP)."""
        return [p.detach() for p in self.autoencoder.encoder.parameters()]

    def pretrain_if_due(self) -> bool:
        """Train the autoencoder if it is due (class docstring); returns whether it was."""
        data = self._unrated if self._unrated is not None else self.outcomes
        n, last = data.shape[0], int(self.pretrained_at)
        if last > 0 and n < self._pretrain["refresh_growth"] * last:
            return False
        steps = self._pretrain["pretrain_steps" if last == 0 else "refresh_steps"]
        self.pretraining_curve = self.autoencoder.train_on(data, steps=steps, lr=self._pretrain["pretrain_lr"])
        self.feature_extractor.load_state_dict(self.autoencoder.encoder.state_dict())
        self.pretrained_at.fill_(n)
        return True

    def fit(self, *, steps: int | None = None) -> PretrainedSequenceRewardGP:
        """:meth:`pretrain_if_due`, then :meth:`SequenceDeepKernelRewardGP.fit` (its full
        ``steps`` after a new autoencoder)."""
        if self.pretrain_if_due():
            steps = None
        return super().fit(steps=steps)


def _check_options(name: str, kwargs: dict[str, Any], *classes: type) -> None:
    """A ``ValueError`` naming a keyword argument none of ``classes`` takes (a typo on the command line)."""
    allowed = {
        p.name
        for c in classes
        for p in inspect.signature(c.__init__).parameters.values()
        if p.kind is inspect.Parameter.KEYWORD_ONLY
    }
    for key in kwargs:
        if key not in allowed:
            raise ValueError(f"reward model {name!r} takes no option {key!r}; its options are {sorted(allowed)}")


@MODELS.register(
    "deep_sequence",
    help="a 1-D conv (or MLP) over a raw recording under an ARD SE, ratings only "
    "(kwargs: samples, architecture, feature_dim, hidden, seed, steps, weight_decay, distance, ...)",
)
def deep_sequence_reward_gp(outcomes: Tensor, ratings: Tensor, **kwargs: Any) -> SequenceDeepKernelRewardGP:
    """The model ``"deep_sequence"``: :class:`SequenceDeepKernelRewardGP` (its keyword arguments).

    Args:
        outcomes: ``n x (L * k)`` raw outcomes.
        ratings: ``n`` ratings.
        **kwargs: The class's keyword arguments (plain values).
    """
    _check_options("deep_sequence", kwargs, SequenceDeepKernelRewardGP)
    return SequenceDeepKernelRewardGP(outcomes, ratings, **kwargs)


@MODELS.register(
    "deep_sequence_pretrained",
    help="deep_sequence whose extractor is an autoencoder's encoder trained on the library's unrated "
    "outcomes (kwargs: deep_sequence's and pretrain_steps, refresh_steps, refresh_growth)",
)
def pretrained_sequence_reward_gp(outcomes: Tensor, ratings: Tensor, **kwargs: Any) -> PretrainedSequenceRewardGP:
    """The model ``"deep_sequence_pretrained"``: :class:`PretrainedSequenceRewardGP` (its keyword arguments).

    Args:
        outcomes: ``n x (L * k)`` raw outcomes.
        ratings: ``n`` ratings.
        **kwargs: The class's keyword arguments (plain values).
    """
    _check_options("deep_sequence_pretrained", kwargs, SequenceDeepKernelRewardGP, PretrainedSequenceRewardGP)
    return PretrainedSequenceRewardGP(outcomes, ratings, **kwargs)


__all__ = [
    "ARCHITECTURES",
    "DISTANCES",
    "ChannelStandardize",
    "PretrainedSequenceRewardGP",
    "RawDistance",
    "SequenceAutoencoder",
    "SequenceDeepKernelRewardGP",
    "SequenceExtractor",
]
