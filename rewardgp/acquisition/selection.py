"""Which observed outcome to ask the rater about, and whether to ask at all.

Daniel et al. 2014, Table I: ``o+ = argmax_o u(o)`` over the library of observed
outcomes; the rater is asked about ``o+`` only if it is not rated yet and the model is
uncertain there, ``sigma(o+) / sigma_n > lambda``; otherwise no more questions this
iteration.

With a :class:`PolicyUpdate` (``lambda_rule="update"`` of the loop) the rule also asks whether
the answer could matter to the policy update it feeds: REPS weighs a sample ``o`` by
``w_o ~ exp((R(o) - V(s)) / eta)`` (Peters et al. 2010), so to first order an error ``delta`` of
the rewards moves ``log w_o`` by ``(delta_o - sum_j w_j delta_j) / eta``, and the uncertainty of
``o``'s log weight is ``sigma_w(o) / eta`` with ``sigma_w(o) = sd(f(o) - sum_j w_j f(x_j))``
(:func:`weight_uncertainty`). ``o`` is asked about only while both the rater can still resolve
it and the update could: ``min(sigma / sigma_n, sigma_w / max(sigma_n, eta)) > lambda``. A
common offset of the rewards, which REPS ignores, no longer counts; and where the update's
temperature exceeds the noise (early, while the batch's rewards spread widely) an uncertainty
that only moves a weight by less than ``exp(lambda)`` asks nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import torch
from botorch.acquisition import AcquisitionFunction
from botorch.models.model import Model
from torch import Tensor

from rewardgp.acquisition.functions import evaluate_on
from rewardgp.acquisition.library import OutcomeLibrary
from rewardgp.acquisition.pairs import bounded_rating_information


class RatingModel(Protocol):
    """What selection needs of a reward model (``RewardGP`` and its subclasses have it)."""

    @property
    def noise_std(self) -> Tensor:
        """The rater noise ``sigma_n``, a scalar in rating units."""
        ...

    def predict(self, outcomes: Tensor) -> tuple[Tensor, Tensor]:
        """The latent reward's posterior mean and standard deviation at ``m x d`` outcomes, each ``m``."""
        ...


@dataclass(frozen=True)
class Nominee:
    """The observed outcome the selection puts forward to ask about, before anything is asked.

    ``o+`` itself, or with ``top_k > 1`` the best of the ``k`` that passes the lambda rule. The
    question put to the rater about it is a :class:`rewardgp.raters.Query`.

    Attributes:
        index: The outcome's index in the library.
        rollout_id: The rollout that produced it.
        iteration: The iteration it was observed at.
        outcome: Its outcome features, ``d``.
        acquisition_value: ``u(o+)``.
        std: The posterior standard deviation of the latent reward there (rating units).
        noise_std: The model's rater noise ``sigma_n`` (rating units).
        scale_ratio: On a bounded scale, the ``sigma/sigma_n`` of a raw rating as informative as
            this one (:func:`select_query`'s ``scale``), else ``None``.
        update_ratio: With a :class:`PolicyUpdate`, ``sigma_w / max(sigma_n, eta)``
            (:func:`weight_uncertainty`), else ``None``.
    """

    index: int
    rollout_id: int
    iteration: int
    outcome: Tensor
    acquisition_value: float
    std: float
    noise_std: float
    scale_ratio: float | None = None
    update_ratio: float | None = None

    @property
    def ratio(self) -> float:
        """``sigma(o+) / sigma_n``, the quantity compared with lambda (on a bounded scale, its
        information-equivalent :attr:`scale_ratio`; with a policy update, the smaller of that and
        :attr:`update_ratio`)."""
        ratio = self.std / self.noise_std if self.scale_ratio is None else self.scale_ratio
        return ratio if self.update_ratio is None else min(ratio, self.update_ratio)


@dataclass(frozen=True)
class PolicyUpdate:
    """The policy update a question feeds, as the lambda rule of ``lambda_rule="update"`` sees it.

    Attributes:
        outcomes: ``n x d`` outcomes the REPS update weighs.
        weights: ``n`` normalised REPS weights of them under the reward model's mean.
        temperature: REPS's ``eta`` there (reward units, > 0).
    """

    outcomes: Tensor
    weights: Tensor
    temperature: float

    def __post_init__(self) -> None:
        if self.outcomes.dim() != 2 or self.weights.shape != self.outcomes.shape[:1]:
            raise ValueError(
                f"a policy update needs n x d outcomes and n weights; got {tuple(self.outcomes.shape)} "
                f"and {tuple(self.weights.shape)}"
            )
        if not (math.isfinite(self.temperature) and self.temperature > 0):
            raise ValueError(f"temperature must be a finite number > 0; got {self.temperature!r}")


def weight_uncertainty(model: Model, outcomes: Tensor, update: PolicyUpdate) -> Tensor:
    """``sigma_w(o) = sd(f(o) - sum_j w_j f(x_j))`` at ``m x d`` outcomes ``o``, each ``m``.

    The posterior standard deviation of an outcome's reward relative to the weighted mean reward
    of the samples the update weighs: times ``1 / eta``, the first-order uncertainty of its REPS
    log weight. From the joint posterior covariance ``S`` of ``[o, x]``:
    ``S_oo - 2 w . S_ox + w' S_xx w``. Unchanged by a common offset of f (``sum_j w_j = 1``).

    Args:
        model: The reward model (a BoTorch model of one output).
        outcomes: ``m x d`` outcomes.
        update: The update's outcomes ``n x d``, weights ``n`` and temperature.
    """
    m = outcomes.shape[0]
    x = torch.cat([outcomes, update.outcomes.to(outcomes)])
    with torch.no_grad():
        cov = model.posterior(x).mvn.covariance_matrix
    w = update.weights.to(cov)
    var = cov.diagonal()[:m] - 2 * cov[:m, m:] @ w + w @ cov[m:, m:] @ w
    return var.clamp_min(0.0).sqrt()


@dataclass(frozen=True)
class Selection:
    """The outcome of one selection step.

    Attributes:
        nominee: The outcome to ask about, or ``None`` when the rule says stop.
        argmax: Library index of the acquisition's argmax ``o+`` (``None`` if there were
            no candidates), asked about or not.
        reason: ``"query"``, ``"rated"`` (``o+`` already rated), ``"certain"``
            (``sigma/sigma_n <= lambda``) or ``"no candidates"``.
    """

    nominee: Nominee | None
    argmax: int | None
    reason: str


def select_query(
    model: RatingModel,
    library: OutcomeLibrary,
    acquisition: AcquisitionFunction,
    *,
    threshold: float,
    candidates: Tensor | None = None,
    top_k: int = 1,
    scale: tuple[float, float, float | None] | None = None,
    update: PolicyUpdate | None = None,
) -> Selection:
    """Nominate ``o+`` by the acquisition function and apply the lambda rule.

    With ``top_k = 1`` this is Table I of Daniel et al. 2014 as written. With
    ``top_k > 1`` the ``k`` outcomes of highest acquisition value are tried in order and
    the first unrated one with ``sigma/sigma_n > lambda`` is asked about: an old,
    well-predicted outcome at the argmax then no longer silences the rater.

    Args:
        model: The reward model.
        library: The observed outcomes.
        acquisition: Any BoTorch acquisition function of ``b x 1 x d`` inputs.
        threshold: lambda, ``>= 0``.
        candidates: Library indices (long) or an ``N`` boolean mask of the outcomes to
            choose among; all by default.
        top_k: How many of the best candidates the lambda test may look at.
        scale: ``(low, high, step)`` of a bounded rating scale, or ``None``. On a scale a rating
            says less where the reward is likely beyond an end (a clipped 0 only says "at most
            0"); the lambda test then compares with lambda the ``sigma/sigma_n`` of the raw rating
            that carries as much information, ``sqrt(exp(2 I) - 1)`` with ``I`` the bounded
            rating's mutual information with f
            (:func:`~rewardgp.acquisition.pairs.bounded_rating_information`). Off the scale's
            ends this is ``sigma/sigma_n``; for a reward surely below it, about 0.
        update: The policy update the answer feeds, or ``None`` (the paper's rule). With it the
            ratio is also at most ``sigma_w / max(sigma_n, eta)`` (see the module's docstring).
    """
    if threshold < 0:
        raise ValueError(f"threshold must be >= 0; got {threshold}")
    if top_k < 1:
        raise ValueError(f"top_k must be >= 1; got {top_k}")
    index = _candidate_indices(library, candidates)
    if index.numel() == 0:
        return Selection(nominee=None, argmax=None, reason="no candidates")
    values = evaluate_on(acquisition, library.outcomes[index])
    order = torch.argsort(values, descending=True, stable=True)[:top_k]
    ranked = index[order]
    mean, std = model.predict(library.outcomes[ranked])
    noise = float(model.noise_std)
    rated = library.rated[ranked]
    ratios = std / noise
    if scale is not None:
        info = bounded_rating_information(mean, std**2, noise_std=noise, low=scale[0], high=scale[1], step=scale[2])
        ratios = torch.expm1(2 * info).clamp_min(0.0).sqrt()
    scale_ratios, update_ratios = (ratios if scale is not None else None), None
    if update is not None:
        update_ratios = weight_uncertainty(model, library.outcomes[ranked], update) / max(noise, update.temperature)
        ratios = torch.minimum(ratios, update_ratios)
    for j in range(ranked.numel()):
        if bool(rated[j]) or float(ratios[j]) <= threshold:
            continue
        i = int(ranked[j])
        nominee = Nominee(
            index=i,
            rollout_id=int(library.rollout_ids[i]),
            iteration=int(library.iterations[i]),
            outcome=library.outcomes[i].clone(),
            acquisition_value=float(values[order[j]]),
            std=float(std[j]),
            noise_std=noise,
            scale_ratio=None if scale_ratios is None else float(scale_ratios[j]),
            update_ratio=None if update_ratios is None else float(update_ratios[j]),
        )
        return Selection(nominee=nominee, argmax=int(ranked[0]), reason="query")
    # The reason speaks of o+ itself, the argmax.
    return Selection(nominee=None, argmax=int(ranked[0]), reason="rated" if bool(rated[0]) else "certain")


def _candidate_indices(library: OutcomeLibrary, candidates: Tensor | None) -> Tensor:
    n = len(library)
    if candidates is None:
        return torch.arange(n, device=library.device)
    candidates = torch.as_tensor(candidates, device=library.device)
    if candidates.dtype == torch.bool:
        if candidates.shape != (n,):
            raise ValueError(f"a candidate mask must have shape ({n},) like the library; got {tuple(candidates.shape)}")
        return candidates.nonzero().squeeze(-1)
    if candidates.dim() != 1 or candidates.is_floating_point():
        raise ValueError(
            f"candidates must be a 1-d tensor of indices or a mask; got {candidates.dtype}, {tuple(candidates.shape)}"
        )
    if candidates.numel() and (candidates.min() < 0 or candidates.max() >= n):
        raise ValueError(
            f"candidate indices must be in [0, {n}); got [{int(candidates.min())}, {int(candidates.max())}]"
        )
    return candidates.long()
