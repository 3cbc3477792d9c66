"""GP-Hedge: a portfolio of acquisition functions (Hoffman, Brochu, de Freitas, UAI 2011).

Each arm (an acquisition function) nominates its argmax over the candidates; one arm's
nominee is followed, the arm drawn with probability ``p_k = exp(eta g_k) / sum_j
exp(eta g_j)``. Once the model has seen the new rating, every arm is paid the updated
posterior mean at its own nominee, ``g_k += mu_{t+1}(x_k)`` (Hoffman et al. 2011, Alg. 2).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from botorch.acquisition import AcquisitionFunction
from botorch.models.model import Model
from torch import Tensor

from rewardgp.acquisition.functions import (
    Acquisition,
    AcquisitionFactory,
    WeightsFn,
    acquisition_factory,
    evaluate_on,
)


class GPHedge(Acquisition):
    """The GP-Hedge portfolio over named acquisition functions.

    Gains are paid in units of the model's rating standard deviation (the posterior mean
    divided by the ``Standardize`` scale when the model has one), so ``eta`` does not
    depend on the scale the rater uses. As an :class:`Acquisition` of a run, a call is
    :meth:`choose` and :meth:`update` pays the arms after each refit.
    """

    def __init__(
        self,
        arms: Mapping[str, AcquisitionFactory] | None = None,
        *,
        eta: float = 1.0,
        generator: torch.Generator | None = None,
    ) -> None:
        """A portfolio with zero gains.

        Args:
            arms: Factories ``(model, best_f) -> AcquisitionFunction`` by name; default PI,
                EI and UCB (``beta = 2``) as in Hoffman et al. 2011.
            eta: The Hedge learning rate (``> 0``).
            generator: The source of randomness for drawing an arm.
        """
        if eta <= 0:
            raise ValueError(f"eta must be > 0; got {eta}")
        self.arms = (
            dict(arms) if arms is not None else {name: acquisition_factory(name) for name in ("pi", "ei", "ucb")}
        )
        if not self.arms:
            raise ValueError("GPHedge needs at least one arm")
        self.eta = eta
        self.generator = generator
        self.gains = torch.zeros(len(self.arms), dtype=torch.float64)
        self.nominees: Tensor | None = None
        self.last_arm: int | None = None

    @property
    def names(self) -> list[str]:
        """The arms' names, in the order of :attr:`gains`."""
        return list(self.arms)

    def probabilities(self) -> Tensor:
        """``p_k = softmax(eta * g)_k`` over the arms."""
        return torch.softmax(self.eta * self.gains, dim=0)

    def __call__(
        self,
        model: Model,
        best_f: Tensor,
        *,
        candidates: Tensor | None = None,
        batch: Tensor | None = None,
        weights_fn: WeightsFn | None = None,
    ) -> AcquisitionFunction:
        """:meth:`choose` among the ``m x d`` ``candidates`` (required)."""
        if candidates is None:
            raise ValueError("GP-Hedge needs the candidates its arms nominate among")
        return self.choose(model, candidates, best_f)

    def choose(self, model: Model, outcomes: Tensor, best_f: Tensor) -> AcquisitionFunction:
        """Let every arm nominate among ``m x d`` candidate outcomes and draw one arm.

        Returns the drawn arm's acquisition function; the nominees are kept for
        :meth:`update`.
        """
        if outcomes.shape[0] == 0:
            raise ValueError("GPHedge.choose needs at least one candidate outcome")
        functions = [factory(model, best_f) for factory in self.arms.values()]
        nominees = [outcomes[int(torch.argmax(evaluate_on(f, outcomes)))] for f in functions]
        self.nominees = torch.stack(nominees)
        k = int(torch.multinomial(self.probabilities(), 1, generator=self.generator))
        self.last_arm = k
        return functions[k]

    def update(self, model: Model) -> Tensor:
        """Pay each arm the updated model's mean at its nominee; returns the payments ``K``."""
        if self.nominees is None:
            raise RuntimeError("GPHedge.update needs a preceding choose()")
        with torch.no_grad():
            mean = model.posterior(self.nominees).mean.squeeze(-1)
        scale = getattr(getattr(model, "outcome_transform", None), "stdvs", None)
        rewards = mean / scale.squeeze() if scale is not None else mean
        rewards = rewards.detach().to(self.gains)
        self.gains = self.gains + rewards
        self.nominees = None
        return rewards

    def state_dict(self) -> dict[str, Any]:
        """Gains and pending nominees, for checkpoints (the generator is the caller's)."""
        return {"gains": self.gains.clone(), "nominees": None if self.nominees is None else self.nominees.clone()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore what :meth:`state_dict` saved."""
        gains = torch.as_tensor(state["gains"], dtype=torch.float64)
        if gains.shape != self.gains.shape:
            raise ValueError(f"gains must have shape {tuple(self.gains.shape)}; got {tuple(gains.shape)}")
        self.gains = gains.clone()
        self.nominees = state.get("nominees")
