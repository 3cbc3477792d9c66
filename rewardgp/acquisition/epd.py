"""Expected policy divergence (Daniel et al., Autonomous Robots 2015).

Ask about the outcome whose rating is expected to change the next policy update most:

    EPD(o) = E_{R ~ N(mu(o), sigma^2(o))} KL( p(R) || p ),

with p the sample weights the policy update would use now (rewards = the GP's posterior
mean at the batch's outcomes) and p(R) the weights after the GP has also seen the rating
R of o. The expectation uses the two sigma points R = mu(o) +/- sigma(o) (Daniel et al.
2015, Sec. 4; sigma, not sigma^2: some re-implementations use the variance).
"""

from __future__ import annotations

import torch
from botorch.acquisition import AcquisitionFunction
from botorch.models.model import Model
from torch import Tensor

from rewardgp.acquisition.functions import Acquisition, WeightsFn


def weights_kl(new: Tensor, old: Tensor) -> Tensor:
    """``KL(new || old)`` between weight vectors over the same samples (last dimension)."""
    tiny = torch.finfo(new.dtype).tiny
    return (new * (torch.log(new.clamp_min(tiny)) - torch.log(old.clamp_min(tiny)))).sum(-1)


class ExpectedPolicyDivergence(AcquisitionFunction):
    """EPD as a BoTorch acquisition function of ``b x 1 x d`` candidate outcomes."""

    def __init__(self, model: Model, *, outcomes: Tensor, weights_fn: WeightsFn) -> None:
        """EPD for one policy update; the current weights are computed here, once.

        Args:
            model: The reward GP (it must support ``condition_on_observations``).
            outcomes: ``n x d`` outcomes of the rollouts the policy update weighs.
            weights_fn: The policy update's weighting of ``b x n`` rewards, e.g.
                ``lambda r: reps_weights_batch(r, features, epsilon=eps)``.
        """
        super().__init__(model)
        if outcomes.dim() != 2:
            raise ValueError(f"outcomes must be n x d; got shape {tuple(outcomes.shape)}")
        self.outcomes = outcomes
        self.weights_fn = weights_fn
        with torch.no_grad():
            rewards = model.posterior(outcomes).mean.squeeze(-1)
        self.current_weights = weights_fn(rewards.unsqueeze(0))[0]

    def forward(self, X: Tensor) -> Tensor:
        """``b`` EPD values of ``b x 1 x d`` candidate outcomes ``X``."""
        if X.dim() != 3 or X.shape[-2] != 1:
            raise ValueError(f"X must be b x 1 x d; got shape {tuple(X.shape)}")
        with torch.no_grad():
            posterior = self.model.posterior(X)
            mean = posterior.mean  # b x 1 x 1
            std = posterior.variance.clamp_min(0.0).sqrt()
            points = torch.cat([mean - std, mean + std])  # 2b x 1 x 1
            fantasy = self.model.condition_on_observations(torch.cat([X, X]), points)
            rewards = fantasy.posterior(self.outcomes).mean.squeeze(-1)  # 2b x n
        kl = weights_kl(self.weights_fn(rewards), self.current_weights)
        b = X.shape[0]
        return 0.5 * (kl[:b] + kl[b:])


class EPDAcquisition(Acquisition):
    """EPD in a run: at each step, :class:`ExpectedPolicyDivergence` of the batch the policy update weighs."""

    def __call__(
        self,
        model: Model,
        best_f: Tensor,
        *,
        candidates: Tensor | None = None,
        batch: Tensor | None = None,
        weights_fn: WeightsFn | None = None,
    ) -> AcquisitionFunction:
        if batch is None or weights_fn is None:
            raise ValueError("expected policy divergence needs the batch the policy update weighs and its weights_fn")
        return ExpectedPolicyDivergence(model, outcomes=batch, weights_fn=weights_fn)
