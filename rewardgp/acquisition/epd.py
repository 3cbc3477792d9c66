"""Expected policy divergence (Daniel et al., Autonomous Robots 2015).

Ask about the outcome whose rating is expected to change the next policy update most:

    EPD(o) = E_{R ~ N(mu(o), sigma^2(o))} KL( p(R) || p ),

with p the sample weights the policy update would use now (rewards = the GP's posterior
mean at the batch's outcomes) and p(R) the weights after the GP has also seen the rating
R of o. The expectation uses the two sigma points R = mu(o) +/- sigma(o) (Daniel et al.
2015, Sec. 4; sigma, not sigma^2: some re-implementations use the variance).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from botorch.acquisition import AcquisitionFunction
from botorch.models.model import Model
from torch import Tensor

#: Maps ``n`` rewards of the batch to its ``n`` normalised policy-update weights.
WeightsFn = Callable[[Tensor], Tensor]


def weights_kl(new: Tensor, old: Tensor) -> Tensor:
    """``KL(new || old)`` between weight vectors over the same samples (last dimension)."""
    tiny = torch.finfo(new.dtype).tiny
    return (new * (torch.log(new.clamp_min(tiny)) - torch.log(old.clamp_min(tiny)))).sum(-1)


class ExpectedPolicyDivergence(AcquisitionFunction):
    """EPD as a BoTorch acquisition function of ``b x 1 x d`` candidate outcomes.

    Args:
        model: The reward GP (it must support ``condition_on_observations``).
        outcomes: ``n x d`` outcomes of the rollouts the policy update weighs.
        weights_fn: The policy update's weighting, e.g. REPS's
            ``lambda r: reps_weights(r, features, epsilon=eps).weights``.
    """

    def __init__(self, model: Model, *, outcomes: Tensor, weights_fn: WeightsFn) -> None:
        super().__init__(model)
        if outcomes.dim() != 2:
            raise ValueError(f"outcomes must be n x d; got shape {tuple(outcomes.shape)}")
        self.outcomes = outcomes
        self.weights_fn = weights_fn
        with torch.no_grad():
            rewards = model.posterior(outcomes).mean.squeeze(-1)
        self.current_weights = weights_fn(rewards)

    def forward(self, X: Tensor) -> Tensor:
        if X.dim() != 3 or X.shape[-2] != 1:
            raise ValueError(f"X must be b x 1 x d; got shape {tuple(X.shape)}")
        with torch.no_grad():
            posterior = self.model.posterior(X)
            mean = posterior.mean  # b x 1 x 1
            std = posterior.variance.clamp_min(0.0).sqrt()
            points = torch.cat([mean - std, mean + std])  # 2b x 1 x 1
            fantasy = self.model.condition_on_observations(torch.cat([X, X]), points)
            rewards = fantasy.posterior(self.outcomes).mean.squeeze(-1)  # 2b x n
        kl = torch.stack([weights_kl(self.weights_fn(r), self.current_weights) for r in rewards])
        b = X.shape[0]
        return 0.5 * (kl[:b] + kl[b:])
