"""Which kind of question to ask, a rating or a comparison, and which pair to compare.

A question's worth is the mutual information between its answer and the latent reward f,
per unit of a person's effort (issue 14, item 3):

- a raw rating ``y = f(o) + eps``: ``I = 1/2 log(1 + var f(o) / sigma_n^2)`` (the Gaussian channel);
- a rating on a bounded scale, clipped and possibly rounded: the answer is one of the scale's
  marks (or a fine grid of it), ``I = E_f KL(p(y | f) || p(y))`` by Gauss-Hermite quadrature over f;
- a comparison of ``a`` and ``b``: probit on ``d = f(a) - f(b)`` with noise ``s`` and an "about
  equal" band ``delta``: ``I = H(E_d p(y | d)) - E_d H(p(y | d))`` over the two (or three)
  answers, by the same quadrature. Without a band this is BALD, whose closed form
  (Houlsby et al. 2011, eq. 4) :func:`probit_bald` gives.

The pair to compare is the one of highest expected utility of the best option (EUBO, BoTorch's
:class:`~botorch.acquisition.preference.AnalyticExpectedUtilityOfBestOption`; Lin et al. 2022)
among the pairs of a small pool: the acquisition function's best candidates and the incumbent.
The lambda rule carries over to pairs: a pair is asked about only while ``sd(d) / s > lambda``
(a rating's rule is ``sigma(o) / sigma_n > lambda``, :func:`~rewardgp.acquisition.select_query`).
With the policy update's temperature ``eta`` (``lambda_rule="update"``) it is
``sd(d) / max(s, eta) > lambda``: ``d / eta`` is the log of the ratio of the two samples' REPS
weights, so a pair whose answer could move that ratio by less than ``exp(lambda)`` is not asked.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache

import numpy as np
import torch
from botorch.acquisition.preference import AnalyticExpectedUtilityOfBestOption
from botorch.models.model import Model
from torch import Tensor

from rewardgp.acquisition.library import OutcomeLibrary

#: Gauss-Hermite nodes of the quadrature over f (or d): 64 integrate the smooth answer
#: probabilities to about 1e-10 relative for sd up to 30 times the noise (tests/acquisition/test_pairs.py).
QUADRATURE_NODES = 64
#: Bins of an unrounded bounded scale's interior: the information of the binned answer is a
#: lower bound that is within 1 % of the continuous one at bins of a tenth of the noise.
SCALE_BINS = 200
_C_HOULSBY = math.sqrt(math.pi * math.log(2.0) / 2.0)


@cache
def _hermite(n: int) -> tuple[np.ndarray, np.ndarray]:
    nodes, weights = np.polynomial.hermite_e.hermegauss(n)
    return nodes, weights / math.sqrt(2 * math.pi)


def _quadrature(mean: Tensor, std: Tensor) -> tuple[Tensor, Tensor]:
    """Nodes ``m x Q`` of ``N(mean, std^2)`` and their weights ``Q`` (summing to 1)."""
    nodes, weights = _hermite(QUADRATURE_NODES)
    x = torch.as_tensor(nodes, dtype=mean.dtype, device=mean.device)
    w = torch.as_tensor(weights, dtype=mean.dtype, device=mean.device)
    return mean.unsqueeze(-1) + std.unsqueeze(-1) * x, w


def _mutual_information(p: Tensor, w: Tensor) -> Tensor:
    """``sum_q w_q KL(p[..., q, :] || sum_q w_q p[..., q, :])`` for answer probabilities ``m x Q x A``."""
    tiny = torch.finfo(p.dtype).tiny
    marginal = (w.unsqueeze(-1) * p).sum(-2, keepdim=True)
    kl = (p * (torch.log(p.clamp_min(tiny)) - torch.log(marginal.clamp_min(tiny)))).sum(-1)
    return (w * kl).sum(-1).clamp_min(0.0)


def rating_information(variance: Tensor, noise_std: float | Tensor) -> Tensor:
    """Mutual information (nats) of a raw rating and f: ``1/2 log(1 + var / sigma_n^2)``.

    Args:
        variance: ``m`` posterior variances of f at the rated outcomes.
        noise_std: ``sigma_n``, the rating noise.
    """
    return 0.5 * torch.log1p(variance.clamp_min(0.0) / torch.as_tensor(noise_std, dtype=variance.dtype) ** 2)


def bounded_rating_information(
    mean: Tensor, variance: Tensor, *, noise_std: float, low: float, high: float, step: float | None = None
) -> Tensor:
    """Mutual information (nats) of a rating on ``[low, high]`` and f, ``f ~ N(mean, variance)``.

    The answer is ``clip(f + eps, low, high)`` rounded to ``step`` (or, without ``step``,
    binned into :data:`SCALE_BINS` bins, a lower bound of the continuous answer's information):
    a rollout whose reward is surely below the scale says nothing more by a rating of ``low``.

    Args:
        mean: ``m`` posterior means of f (rating units).
        variance: ``m`` posterior variances.
        noise_std: ``sigma_n``.
        low: The scale's bottom.
        high: Its top.
        step: Rounding step, or ``None``.
    """
    if step is None:
        inner = torch.linspace(low, high, SCALE_BINS + 1, dtype=mean.dtype, device=mean.device)[1:-1]
    else:
        marks = torch.arange(low, high + 0.5 * step, step, dtype=mean.dtype, device=mean.device)
        inner = 0.5 * (marks[1:] + marks[:-1])
    f, w = _quadrature(mean, variance.clamp_min(0.0).sqrt())
    cdf = torch.special.ndtr((inner - f.unsqueeze(-1)) / noise_std)  # m x Q x (B - 1)
    ones = torch.ones_like(cdf[..., :1])
    p = torch.diff(torch.cat([0 * ones, cdf, ones], -1), dim=-1)
    return _mutual_information(p.clamp_min(0.0), w)


def comparison_information(
    mean: Tensor, variance: Tensor, *, noise_std: float | Tensor, tie_band: float | Tensor = 0.0
) -> Tensor:
    """Mutual information (nats) of a comparison's answer and f, for ``d = f(a) - f(b) ~ N(mean, variance)``.

    The answer is "a" with ``Phi((d - delta) / s)``, "b" with ``Phi((-d - delta) / s)`` and
    "about equal" otherwise (:class:`~rewardgp.models.feedback_gp.Comparisons`); by Gauss-Hermite
    quadrature over d. At ``delta = 0`` this is BALD (:func:`probit_bald` is its closed form).

    Args:
        mean: ``m`` posterior means of the differences.
        variance: ``m`` posterior variances of the differences.
        noise_std: ``s``, the comparison noise on the difference.
        tie_band: ``delta``, half the width of "about equal".
    """
    d, w = _quadrature(mean, variance.clamp_min(0.0).sqrt())
    s = torch.as_tensor(noise_std, dtype=d.dtype, device=d.device)
    delta = torch.as_tensor(tie_band, dtype=d.dtype, device=d.device)
    first = torch.special.ndtr((d - delta) / s)
    second = torch.special.ndtr((-d - delta) / s)
    p = torch.stack([first, second, (1 - first - second).clamp_min(0.0)], -1)
    return _mutual_information(p, w)


def probit_bald(mean: Tensor, variance: Tensor, *, noise_std: float | Tensor) -> Tensor:
    """Houlsby et al. 2011, eq. 4 (in nats): BALD of a probit answer on ``d ~ N(mean, variance)``.

    ``h(Phi(mu / sqrt(s^2 + v))) - C / sqrt(v / s^2 + C^2) exp(-mu^2 / (2 (v + C^2 s^2)))``, with
    ``C = sqrt(pi log 2 / 2)`` and ``h`` the binary entropy in bits, times ``log 2``; the second
    term approximates the expected entropy by a Gaussian fit of ``h(Phi(x))``.
    """
    s = torch.as_tensor(noise_std, dtype=mean.dtype, device=mean.device)
    p = torch.special.ndtr(mean / torch.sqrt(s**2 + variance))
    tiny = torch.finfo(mean.dtype).tiny
    entropy = -(p * torch.log2(p.clamp_min(tiny)) + (1 - p) * torch.log2((1 - p).clamp_min(tiny)))
    c2 = _C_HOULSBY**2
    expected = _C_HOULSBY / torch.sqrt(variance / s**2 + c2) * torch.exp(-(mean**2) / (2 * (variance + c2 * s**2)))
    return math.log(2.0) * (entropy - expected)


@dataclass(frozen=True)
class PairNominee:
    """The pair of observed outcomes the selection puts forward to compare.

    Attributes:
        first: Library index of the first outcome (shown on the left).
        second: Library index of the second.
        first_id: The first's rollout id.
        second_id: The second's rollout id.
        acquisition_value: The pair's EUBO.
        mean: The posterior mean of ``d = f(first) - f(second)``.
        std: The posterior standard deviation of ``d``.
        noise_std: ``s``, the comparison noise on ``d``.
        temperature: The policy update's ``eta`` when the lambda rule measures against it
            (:func:`select_pair`'s ``temperature``), else ``None``.
    """

    first: int
    second: int
    first_id: int
    second_id: int
    acquisition_value: float
    mean: float
    std: float
    noise_std: float
    temperature: float | None = None

    @property
    def ratio(self) -> float:
        """``sd(d) / s`` (with a temperature, ``sd(d) / max(s, eta)``), the quantity compared with lambda."""
        return self.std / (self.noise_std if self.temperature is None else max(self.noise_std, self.temperature))


@dataclass(frozen=True)
class PairSelection:
    """The outcome of one pair selection step.

    Attributes:
        nominee: The pair to compare, or ``None`` when the rule says stop.
        reason: ``"query"``, ``"certain"`` (every new pair has ``sd(d)/s <= lambda``),
            ``"compared"`` (every pair of the pool was compared before) or ``"no candidates"``.
    """

    nominee: PairNominee | None
    reason: str


def difference_posterior(model: Model, first: Tensor, second: Tensor) -> tuple[Tensor, Tensor]:
    """Posterior mean and variance of ``f(first) - f(second)`` at ``m x d`` outcome pairs; each ``m``."""
    with torch.no_grad():
        posterior = model.posterior(torch.stack([first, second], -2))  # m x 2 x d
        mean = posterior.mean.squeeze(-1)
        cov = posterior.mvn.covariance_matrix
    variance = cov[..., 0, 0] + cov[..., 1, 1] - 2 * cov[..., 0, 1]
    return mean[..., 0] - mean[..., 1], variance.clamp_min(0.0)


def select_pair(
    model: Model,
    library: OutcomeLibrary,
    pool: Tensor,
    *,
    noise_std: float,
    threshold: float,
    asked: set[tuple[int, int]] | frozenset[tuple[int, int]] = frozenset(),
    temperature: float | None = None,
) -> PairSelection:
    """The pair of ``pool`` to compare: the highest EUBO among the new pairs that pass the lambda rule.

    Args:
        model: The reward model (any BoTorch model of one output).
        library: The observed outcomes.
        pool: Library indices (long) of the outcomes to pair, in order of preference (the first
            of a pair is the earlier one in the pool).
        noise_std: ``s``, the comparison noise on the difference.
        threshold: lambda: a pair is asked about only if ``sd(d) / s > lambda``.
        asked: Pairs of library indices ``(i, j)``, ``i < j``, compared before (not asked again).
        temperature: The policy update's REPS temperature ``eta`` (reward units), or ``None``:
            a pair is then asked about only if ``sd(d) / max(s, eta) > lambda``.
    """
    if threshold < 0:
        raise ValueError(f"threshold must be >= 0; got {threshold}")
    if temperature is not None and not (math.isfinite(temperature) and temperature > 0):
        raise ValueError(f"temperature must be a finite number > 0 or None; got {temperature!r}")
    scale = noise_std if temperature is None else max(noise_std, temperature)
    order = list(dict.fromkeys(int(i) for i in torch.as_tensor(pool).reshape(-1).tolist()))
    pairs = [(a, b) for k, a in enumerate(order) for b in order[k + 1 :]]
    if not pairs:
        return PairSelection(nominee=None, reason="no candidates")
    fresh = [(a, b) for a, b in pairs if (min(a, b), max(a, b)) not in asked]
    if not fresh:
        return PairSelection(nominee=None, reason="compared")
    index = torch.tensor(fresh, dtype=torch.long, device=library.device)
    X = library.outcomes[index]  # m x 2 x d
    with torch.no_grad():
        eubo = AnalyticExpectedUtilityOfBestOption(pref_model=model)(X)
    mean, variance = difference_posterior(model, X[:, 0], X[:, 1])
    std = variance.sqrt()
    for j in torch.argsort(eubo, descending=True, stable=True).tolist():
        if float(std[j]) / scale <= threshold:
            continue
        a, b = fresh[j]
        return PairSelection(
            nominee=PairNominee(
                first=a,
                second=b,
                first_id=int(library.rollout_ids[a]),
                second_id=int(library.rollout_ids[b]),
                acquisition_value=float(eubo[j]),
                mean=float(mean[j]),
                std=float(std[j]),
                noise_std=float(noise_std),
                temperature=None if temperature is None else float(temperature),
            ),
            reason="query",
        )
    return PairSelection(nominee=None, reason="certain")
