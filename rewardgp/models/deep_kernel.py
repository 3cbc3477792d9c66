"""A reward GP with a neural feature extractor under the kernel (Wilson et al. 2016).

For raw, high-dimensional outcomes (a whole end-effector path, say) where hand-made
outcome features are missing: k(o, o') = k_SE(g(o), g(o')) with g a small network,
trained jointly with the kernel hyperparameters on the exact marginal likelihood.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import torch
from gpytorch.distributions import MultivariateNormal
from gpytorch.kernels import Kernel
from gpytorch.mlls import ExactMarginalLogLikelihood
from torch import Tensor, nn

from rewardgp.models.gp import RewardGP
from rewardgp.models.kernels import squared_exponential
from rewardgp.models.registry import MODELS, ModelSpec


def mlp_feature_extractor(
    in_dim: int,
    out_dim: int,
    *,
    hidden: Sequence[int] = (32,),
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float64,
) -> nn.Sequential:
    """A tanh MLP ``in_dim -> hidden -> out_dim`` with a linear output layer.

    Weights are drawn uniformly in ``+-1/sqrt(fan_in)`` from ``generator`` so that the same
    seed gives the same model. Measured on the 40-d test problem of
    ``tests/models/test_deep_kernel.py``: a tanh on the output, or Glorot's larger initial
    weights, generalise far worse.

    Args:
        in_dim: The outcome dimension ``d``.
        out_dim: The feature dimension ``p``.
        hidden: Hidden layer sizes.
        generator: Draws the initial weights (``None``: the global generator).
        dtype: The weights' dtype (the outcomes').
    """
    sizes = [in_dim, *hidden, out_dim]
    layers: list[nn.Module] = []
    for a, b in itertools.pairwise(sizes):
        linear = nn.utils.skip_init(nn.Linear, a, b, dtype=dtype)  # no draw from the global generator
        with torch.no_grad():
            bound = 1.0 / a**0.5
            linear.weight.copy_((torch.rand(b, a, generator=generator, dtype=dtype) * 2 - 1) * bound)
            linear.bias.zero_()
        layers.extend([linear, nn.Tanh()])
    return nn.Sequential(*layers[:-1])


class DeepKernelRewardGP(RewardGP):
    """:class:`RewardGP` with a neural feature extractor under the kernel.

    The input transform (``Normalize``) is applied before the network in training as in
    prediction: BoTorch keeps the raw training inputs in train mode, so a ``forward``
    that forgot the transform would train on raw and predict on normalised inputs.
    With its default network and kernel it is the model ``"deep_kernel"``
    (:func:`deep_kernel_reward_gp`) and has a :attr:`~RewardGP.spec`.
    """

    def __init__(
        self,
        outcomes: Tensor,
        ratings: Tensor,
        *,
        feature_extractor: nn.Module | None = None,
        feature_dim: int = 2,
        hidden: Sequence[int] = (32,),
        generator: torch.Generator | None = None,
        noise_lower: float = 1e-4,
        normalize_inputs: bool = True,
        covar_module: Kernel | None = None,
        ard: bool = True,
        priors: bool = True,
        steps: int = 600,
    ) -> None:
        """A deep-kernel reward GP on ``(outcomes, ratings)``, unfitted (call :meth:`fit`).

        Args:
            outcomes: ``n x d`` raw outcomes.
            ratings: ``n`` ratings.
            feature_extractor: Any module ``... x d -> ... x p``; default a tanh MLP
                (:func:`mlp_feature_extractor`). A model given its own network or kernel
                has no :attr:`~RewardGP.spec` (register a factory to save it by name).
            feature_dim: ``p`` of the default network.
            hidden: Hidden sizes of the default network.
            generator: Seeds the default network's weights.
            noise_lower: Lower bound of the (standardised) noise variance.
            normalize_inputs: Apply ``Normalize`` before the network.
            covar_module: The kernel on the ``p`` features; default a scaled squared exponential.
            ard: With the default kernel, one lengthscale per feature.
            priors: The log-normal prior on the noise (see :class:`RewardGP`).
            steps: AdamW steps of each :meth:`fit` (the fit's cost is proportional to it).
        """
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
            raise ValueError(f"steps must be an integer >= 0; got {steps!r}")
        default_parts = feature_extractor is None and covar_module is None
        outcomes = torch.as_tensor(outcomes)
        if feature_extractor is None:
            if outcomes.dim() != 2:
                raise ValueError(f"outcomes must have 2 dimensions; got shape {tuple(outcomes.shape)}")
            feature_extractor = mlp_feature_extractor(
                outcomes.shape[-1], feature_dim, hidden=hidden, generator=generator, dtype=outcomes.dtype
            )
            feature_extractor.to(outcomes.device)
        if covar_module is None:
            covar_module = squared_exponential(feature_dim, ard=ard)
        super().__init__(
            outcomes,
            ratings,
            covar_module=covar_module,
            ard=ard,
            priors=priors,
            noise_lower=noise_lower,
            normalize_inputs=normalize_inputs,
        )
        self.feature_extractor = feature_extractor
        #: AdamW steps of each :meth:`fit`.
        self.fit_steps = steps
        self._config.update(
            feature_extractor=feature_extractor, feature_dim=feature_dim, hidden=tuple(hidden), steps=steps
        )
        if default_parts and type(self) is DeepKernelRewardGP:
            self.spec = ModelSpec(
                "deep_kernel",
                {
                    "feature_dim": int(feature_dim),
                    "hidden": [int(h) for h in hidden],
                    "noise_lower": float(noise_lower),
                    "normalize_inputs": bool(normalize_inputs),
                    "ard": bool(ard),
                    "priors": bool(priors),
                    "steps": int(steps),
                },
            )
            self._factory = deep_kernel_reward_gp

    def new_like(self, outcomes: Tensor, ratings: Tensor) -> DeepKernelRewardGP:
        """A new, unfitted model of this configuration on other data, whose network and
        kernel on the features start from this model's (as they are): a fresh network would
        discard what this one learned, and the deep kernel's fit is local."""
        new = super().new_like(outcomes, ratings)
        new.feature_extractor.load_state_dict(self.feature_extractor.state_dict())
        new.covar_module.load_state_dict(self.covar_module.state_dict())
        return new

    def forward(self, x: Tensor) -> MultivariateNormal:
        if self.training:
            x = self.transform_inputs(x)
        z = self.feature_extractor(x)
        return MultivariateNormal(self.mean_module(z), self.covar_module(z))

    def fit(self, *, steps: int | None = None, lr: float = 0.01, weight_decay: float = 0.1) -> DeepKernelRewardGP:
        """Train network and hyperparameters jointly on the exact marginal likelihood.

        AdamW for a fixed number of full-batch steps, weight decay on the network only:
        deep kernels overfit small data through the network (Ober et al. 2021), and
        decay with a fixed budget generalised better here than early stopping.

        Args:
            steps: Full-batch AdamW steps; ``None``: the model's ``steps``.
            lr: The learning rate.
            weight_decay: Decoupled weight decay of the network's weights.
        """
        steps = self.fit_steps if steps is None else steps
        if steps < 0:
            raise ValueError(f"steps must be >= 0; got {steps}")
        mll = ExactMarginalLogLikelihood(self.likelihood, self)
        mll.train()
        network = list(self.feature_extractor.parameters())
        ids = {id(p) for p in network}
        rest = [p for p in self.parameters() if id(p) not in ids]
        optimizer = torch.optim.AdamW(
            [{"params": network, "weight_decay": weight_decay}, {"params": rest, "weight_decay": 0.0}], lr=lr
        )
        inputs, targets = self.train_inputs, self.train_targets
        for _ in range(steps):
            optimizer.zero_grad()
            loss = -mll(self(*inputs), targets)
            loss.backward()
            optimizer.step()
        self.eval()
        return self


@MODELS.register(
    "deep_kernel", help="a tanh MLP under a squared exponential (kwargs: feature_dim, hidden, seed, steps, ...)"
)
def deep_kernel_reward_gp(
    outcomes: Tensor,
    ratings: Tensor,
    *,
    feature_dim: int = 2,
    hidden: Sequence[int] = (32,),
    seed: int = 0,
    noise_lower: float = 1e-4,
    normalize_inputs: bool = True,
    ard: bool = True,
    priors: bool = True,
    steps: int = 600,
) -> DeepKernelRewardGP:
    """The model ``"deep_kernel"``: :class:`DeepKernelRewardGP` with its default network and kernel.

    Args:
        outcomes: ``n x d`` raw outcomes.
        ratings: ``n`` ratings.
        feature_dim: ``p``, the network's output dimension.
        hidden: Hidden sizes of the network.
        seed: Seeds the network's initial weights (a private generator; the global one is
            never drawn from).
        noise_lower: Lower bound of the (standardised) noise variance.
        normalize_inputs: Apply ``Normalize`` before the network.
        ard: One lengthscale per feature.
        priors: The log-normal prior on the noise (see :class:`RewardGP`).
        steps: AdamW steps of each fit.
    """
    return DeepKernelRewardGP(
        outcomes,
        ratings,
        feature_dim=feature_dim,
        hidden=hidden,
        generator=torch.Generator().manual_seed(seed),
        noise_lower=noise_lower,
        normalize_inputs=normalize_inputs,
        ard=ard,
        priors=priors,
        steps=steps,
    )
