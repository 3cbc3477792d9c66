"""Episodic contextual relative entropy policy search (Peters et al. 2010; Kupcsik et al. 2013).

Daniel et al. 2014, Table I, policy update: with rewards R_i of the sampled (s_i, omega_i),
minimise the dual

    g(eta, alpha) = eta eps + alpha^T phi_hat + eta log( sum_i q_i exp((R_i - alpha^T phi(s_i)) / eta) )

over eta > 0 and alpha (q_i the normalised importance weights of the samples, 1/N for
fresh ones; phi_hat the q-weighted mean feature), weight the samples by
p_i ∝ q_i exp((R_i - V(s_i)) / eta), V(s) = alpha^T phi(s), and refit the policy by
weighted maximum likelihood. At an interior optimum dg/deta = eps - KL(p || q), so the
new sample distribution is exactly eps away from the old one.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from rewardgp._checks import as_tensor, check_finite
from rewardgp.optim import OptimizeResult, newton
from rewardgp.policy.gaussian import LinearGaussianPolicy

_ETA_FLOOR = 1e-8  # the temperature's lower bound on standardised rewards (a greedy update)
_MAX_STEP = 50.0  # of a Newton step in log eta or in a standardised alpha (a vanishing curvature)


@dataclass(frozen=True)
class REPSWeights:
    """The solution of one REPS dual.

    Attributes:
        weights: ``n`` normalised sample weights p_i (sum to one).
        eta: The temperature (in the units of the rewards given).
        alpha: ``k`` value-function weights, V(s) = alpha^T phi(s) (reward units).
        kl: ``KL(p || q)`` between the new and the old sample distributions.
        dual: The optimiser's result on the standardised problem.
    """

    weights: Tensor
    eta: float
    alpha: Tensor
    kl: float
    dual: OptimizeResult


@dataclass(frozen=True)
class REPSUpdate:
    """One policy update.

    Attributes:
        policy: The new policy.
        weights: The REPS weights it was fitted with.
        policy_kl: ``E_s KL(new || old)`` over the batch's contexts (Gaussian closed form).
        entropy: The new policy's entropy.
        entropy_scaled: Whether the entropy bound rescaled the covariance.
    """

    policy: LinearGaussianPolicy
    weights: REPSWeights
    policy_kl: float
    entropy: float
    entropy_scaled: bool


def dual(eta: Tensor, alpha: Tensor, rewards: Tensor, features: Tensor, log_q: Tensor, epsilon: float) -> Tensor:
    """The REPS dual g(eta, alpha), log-sum-exp stabilised; batched over leading dimensions.

    Args:
        eta: ``...`` temperatures, > 0.
        alpha: ``... x k`` value weights.
        rewards: ``... x n`` rewards.
        features: ``n x k`` context features.
        log_q: ``n`` log of the normalised sample weights q (``log(1/n)`` for fresh samples).
        epsilon: The KL bound.

    Returns:
        ``...`` dual values.
    """
    phi_hat = torch.exp(log_q) @ features
    advantage = rewards - alpha @ features.T
    return eta * epsilon + alpha @ phi_hat + eta * torch.logsumexp(log_q + advantage / eta.unsqueeze(-1), dim=-1)


def _check_batch(
    rewards: Tensor, features: Tensor, epsilon: float, log_importance: Tensor | None
) -> tuple[Tensor, Tensor, Tensor | None]:
    """Validated rewards, features and ``log q`` (``None`` for fresh samples: q uniform)."""
    features = as_tensor("features", features, ndim=2).to(rewards)
    n = rewards.shape[-1]
    if features.shape[0] != n:
        raise ValueError(f"features must have {n} rows like rewards; got {features.shape[0]}")
    if n < 2:
        raise ValueError(f"REPS needs at least 2 samples; got {n}")
    if epsilon <= 0:
        raise ValueError(f"epsilon must be > 0; got {epsilon}")
    check_finite("rewards", rewards)
    check_finite("features", features)
    if log_importance is None:
        return rewards, features, None
    log_importance = as_tensor("log_importance", log_importance, ndim=1).to(rewards)
    if log_importance.shape[0] != n:
        raise ValueError(f"log_importance must have length {n}; got {log_importance.shape[0]}")
    check_finite("log_importance", log_importance)
    return rewards, features, log_importance - torch.logsumexp(log_importance, 0)


def dual_derivatives(
    eta: Tensor, alpha: Tensor, rewards: Tensor, features: Tensor, log_q: Tensor, epsilon: float
) -> tuple[Tensor, Tensor, Tensor]:
    """The value of :func:`dual`, its gradient and its Hessian in closed form, batched.

    With advantages ``A_i = R_i - alpha^T phi(s_i)`` and weights ``p_i ∝ q_i exp(A_i / eta)``,

        dg/deta = eps + log sum_i q_i exp(A_i / eta) - E_p[A / eta]   (= eps - KL(p || q))
        dg/dalpha = phi_hat - E_p[phi]
        H = Cov_p(v) / eta,  v_i = (A_i / eta, phi(s_i)),

    so the Hessian is positive semi-definite: the dual is convex (a constant feature is a
    flat direction, since shifting V by a constant leaves g unchanged).

    Args:
        eta: ``b`` temperatures, > 0.
        alpha: ``b x k`` value weights.
        rewards: ``b x n`` rewards.
        features: ``n x k`` context features.
        log_q: ``n`` log of the normalised sample weights q.
        epsilon: The KL bound.

    Returns:
        ``b`` values, ``b x (1 + k)`` gradients and ``b x (1 + k) x (1 + k)`` Hessians in
        ``(eta, alpha)``.
    """
    eta = eta.unsqueeze(-1)
    phi_hat = torch.exp(log_q) @ features
    return _derivatives(eta, alpha, rewards, features, log_q, phi_hat, epsilon, torch.ones_like(eta))


def _derivatives(
    eta: Tensor,
    alpha: Tensor,
    rewards: Tensor,
    features: Tensor,
    log_q: Tensor | float,
    phi_hat: Tensor,
    epsilon: float,
    jacobian: Tensor,
) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`dual_derivatives` in ``(c, alpha)`` where ``eta = eta(c)`` and ``jacobian =
    deta/dc`` (both ``b x 1``), with the Gauss-Newton-like Hessian ``J H J`` (the dropped
    term ``g_eta d^2eta/dc^2`` vanishes at the minimum). A float ``log_q`` is a uniform q;
    empty ``features`` (``k = 0``) skip the operations on them. Written for few operations:
    at 30-100 samples each costs more in dispatch than in arithmetic."""
    b, (n, k) = eta.shape[0], features.shape
    u = (rewards if k == 0 else torch.addmm(rewards, alpha, features.T, alpha=-1)) / eta  # A / eta, b x n
    if isinstance(log_q, float):
        z, offset = u, epsilon + log_q
    else:
        z, offset = u + log_q, epsilon
    z_max = z.amax(-1, keepdim=True)
    w = torch.exp(z - z_max)
    total = w.sum(-1, keepdim=True)
    p = w / total
    c = torch.log(total) + z_max + offset  # eps + log sum_i q_i exp(A_i / eta), b x 1
    uj = (u * jacobian).unsqueeze(-1)
    v = uj if k == 0 else torch.cat([uj, features.expand(b, n, k)], -1)  # b x n x (1 + k)
    mean = p.unsqueeze(1) @ v  # E_p[v], b x 1 x (1 + k)
    centred = v - mean
    hessian = centred.mT @ ((p / eta).unsqueeze(-1) * centred)
    gc = jacobian * c
    gradient = (gc if k == 0 else torch.cat([gc, phi_hat.expand(b, k)], -1)) - mean.squeeze(1)
    value = (eta * c).squeeze(-1)
    return (value if k == 0 else value + alpha @ phi_hat), gradient, hessian


def _small_epsilon_start(r: Tensor, free: Tensor, log_q: Tensor | None, epsilon: float) -> Tensor:
    """``(log eta, alpha)`` of the dual's small-epsilon limit, ``b x (1 + k)``.

    As eta grows, ``g ~ eta eps + E_q[R] + Var_q(A) / (2 eta)``: alpha is the q-weighted least
    squares fit of the rewards on the (centred) features and ``eta = sd_q(A) / sqrt(2 eps)``.
    """
    b, k = r.shape[0], free.shape[1]
    q = None if log_q is None else torch.exp(log_q)
    if k:
        weighted = free.T if q is None else free.T * q
        gram = weighted @ free + 1e-10 * torch.eye(k, dtype=r.dtype, device=r.device)
        alpha = torch.linalg.solve(gram, weighted @ r.T).T  # b x k
        residual = torch.addmm(r, alpha, free.T, alpha=-1)
    else:
        alpha, residual = r.new_zeros(b, 0), r
    variance = (
        residual.var(-1, correction=0) if q is None else (q * (residual - residual @ q.unsqueeze(-1)) ** 2).sum(-1)
    )
    eta = (variance / (2 * epsilon)).sqrt().clamp_min(1e-3)
    return torch.cat([torch.log(eta).unsqueeze(-1), alpha], -1)


def _solve(
    rewards: Tensor, features: Tensor, log_q: Tensor | None, epsilon: float
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, OptimizeResult]:
    """Solve the independent duals of a ``b x n`` batch of rewards by Newton, standardised.

    The temperature is stepped in ``y = log(eta - floor)`` (a multiplicative step, which
    keeps it above the floor and does not overshoot a curvature that grows as it falls),
    and constant features are left out: their weight is a flat direction of the dual (0
    here; the caller restores the shift).

    Returns:
        ``log p`` and ``p`` (``b x n``), ``eta`` (``b``), ``alpha`` (``b x k``), the shift and
        scale of the rewards (``b x 1``) and the optimiser's result.
    """
    with torch.no_grad():
        rewards = rewards.detach()
        shift = rewards.mean(-1, keepdim=True)
        scale = rewards.std(-1, keepdim=True).clamp_min(1e-12)
        r = (rewards - shift) / scale
        (b, n), k = r.shape, features.shape[1]
        constant = (features == features[:1]).all(0)
        some_constant = bool(constant.any())
        free = features[:, ~constant] if some_constant else features
        # The free features centred and scaled as the rewards are: V changes by a constant
        # (which leaves the weights alone) and alpha is O(1), within the step limit.
        if free.shape[1]:
            centre, spread = free.mean(0), free.std(0)
            free = (free - centre) / spread
        q_log: Tensor | float = -math.log(n) if log_q is None else log_q
        phi_hat = free.mean(0) if log_q is None else torch.exp(log_q) @ free

        def derivatives(x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
            e = torch.exp(x[:, :1])
            return _derivatives(e + _ETA_FLOOR, x[:, 1:], r, free, q_log, phi_hat, epsilon, e)

        x0 = _small_epsilon_start(r, free, log_q, epsilon)
        tolerance = max(1e-9, 100 * torch.finfo(r.dtype).eps)
        result = newton(derivatives, x0, tolerance_grad=tolerance, max_step=_MAX_STEP)
        x = result.params["x"]
        eta = torch.exp(x[:, 0]) + _ETA_FLOOR
        logits = (r if free.shape[1] == 0 else torch.addmm(r, x[:, 1:], free.T, alpha=-1)) / eta.unsqueeze(-1)
        if log_q is not None:
            logits = logits + log_q
        log_p = torch.log_softmax(logits, -1)
        # alpha on the given features: V = alpha'^T (phi - centre) / spread; the constant
        # part -alpha'^T centre / spread is a flat direction, left out (0).
        alpha = torch.zeros(b, k, dtype=r.dtype, device=r.device)
        if free.shape[1]:
            alpha[:, ~constant] = x[:, 1:] / spread
    result = OptimizeResult(
        value=result.value,
        params={"eta": eta, "alpha": alpha},
        iterations=result.iterations,
        evaluations=result.evaluations,
        converged=result.converged,
        reason=result.reason,
        values=result.values,
    )
    return log_p, torch.exp(log_p), eta, alpha, shift, scale, result


def reps_weights(
    rewards: Tensor,
    features: Tensor,
    *,
    epsilon: float,
    log_importance: Tensor | None = None,
) -> REPSWeights:
    """Solve the contextual REPS dual and return the sample weights.

    The dual is convex in ``1 + k`` variables with a closed-form Hessian
    (:func:`dual_derivatives`), so it is solved by :func:`rewardgp.optim.newton` in a few
    steps. Rewards are standardised first (the weights are invariant to that, with eta and
    alpha scaled back), which keeps the dual well conditioned whatever the rating scale.

    Args:
        rewards: ``n`` rewards R_i.
        features: ``n x k`` context features, constant first (the weights do not need
            it, but ``alpha`` is reported in reward units only with it).
        epsilon: The KL bound, > 0.
        log_importance: ``n`` unnormalised log importance weights of reused samples
            (``log pi_old(omega|s) - log behaviour(omega|s)``); ``None`` for fresh samples.
    """
    rewards = as_tensor("rewards", rewards, ndim=1)
    rewards, features, log_q = _check_batch(rewards, features, epsilon, log_importance)
    log_p, p, eta, alpha, shift, scale, result = _solve(rewards.unsqueeze(0), features, log_q, epsilon)
    log_p, p, shift, scale = log_p[0], p[0], shift[0, 0], scale[0, 0]
    log_ratio = log_p + math.log(len(p)) if log_q is None else log_p - log_q
    kl = float(p @ log_ratio)
    # Back to reward units: R = shift + scale r, so eta and the non-constant alphas scale.
    alpha_r = alpha[0] * scale
    if bool((features[:, 0] == 1).all()):
        alpha_r[0] = alpha_r[0] + shift  # the constant feature absorbs the shift
    return REPSWeights(weights=p, eta=float(eta[0] * scale), alpha=alpha_r, kl=kl, dual=result)


def reps_weights_batch(
    rewards: Tensor,
    features: Tensor,
    *,
    epsilon: float,
    log_importance: Tensor | None = None,
) -> Tensor:
    """The sample weights of ``b`` independent REPS duals at once (for EPD's fantasies).

    Args:
        rewards: ``b x n`` rewards, one row per reward hypothesis.
        features: ``n x k`` context features.
        epsilon: The KL bound.
        log_importance: ``n`` log importance weights, as in :func:`reps_weights`.

    Returns:
        ``b x n`` normalised weights.
    """
    rewards = as_tensor("rewards", rewards, ndim=2)
    rewards, features, log_q = _check_batch(rewards, features, epsilon, log_importance)
    return _solve(rewards, features, log_q, epsilon)[1]


class EpisodicREPS:
    """Episodic contextual REPS over a :class:`LinearGaussianPolicy`.

    The remedies against covariance collapse with few samples in many dimensions (30
    rollouts, 25-50 parameters), each measured in ``benchmarks/active_reward.py``:

    - ``shrinkage``: ``Sigma = (1 - beta) Sigma_ML + beta Sigma_old`` (a covariance learning rate).
    - ``covariance="diagonal"``: only per-parameter variances are re-estimated.
    - ``entropy_bound``: the entropy may fall by at most this much per update (nats); a
      covariance that falls further is scaled up to meet it, as MORE's entropy constraint.
    - sample reuse: the caller passes the last iterations' samples with
      :func:`mixture_log_importance` weights.

    Args:
        epsilon: The KL bound of each update.
        ridge: Ridge on W in the weighted ML.
        covariance: ``"full"`` or ``"diagonal"``.
        shrinkage: beta above, in [0, 1].
        entropy_bound: Largest entropy loss per update, or ``None``.
        min_eigenvalue: Floor on Sigma's eigenvalues.
    """

    def __init__(
        self,
        *,
        epsilon: float = 0.5,
        ridge: float = 1e-6,
        covariance: str = "full",
        shrinkage: float = 0.0,
        entropy_bound: float | None = None,
        min_eigenvalue: float = 1e-10,
    ) -> None:
        if epsilon <= 0:
            raise ValueError(f"epsilon must be > 0; got {epsilon}")
        if entropy_bound is not None and entropy_bound < 0:
            raise ValueError(f"entropy_bound must be >= 0 or None; got {entropy_bound}")
        self.epsilon = epsilon
        self.ridge = ridge
        self.covariance = covariance
        self.shrinkage = shrinkage
        self.entropy_bound = entropy_bound
        self.min_eigenvalue = min_eigenvalue

    def update(
        self,
        policy: LinearGaussianPolicy,
        features: Tensor,
        parameters: Tensor,
        rewards: Tensor,
        *,
        log_importance: Tensor | None = None,
    ) -> REPSUpdate:
        """One REPS iteration: the dual, the weights, the weighted ML fit, the entropy bound.

        Args:
            policy: The current policy (the one the KL bound is measured against).
            features: ``n x k`` context features of the samples.
            parameters: ``n x p`` their parameters.
            rewards: ``n`` rewards (for active reward learning, the reward model's
                posterior mean, never the true reward).
            log_importance: ``n`` unnormalised log importance weights of the samples under
                ``policy`` relative to the distribution that drew them.
        """
        solved = reps_weights(rewards, features, epsilon=self.epsilon, log_importance=log_importance)
        new = policy.fit(
            features,
            parameters,
            solved.weights,
            ridge=self.ridge,
            covariance=self.covariance,
            shrinkage=self.shrinkage,
            min_eigenvalue=self.min_eigenvalue,
        )
        scaled = False
        if self.entropy_bound is not None:
            target = policy.entropy() - self.entropy_bound
            entropy = new.entropy()
            if entropy < target:
                factor = torch.exp(2 * (target - entropy) / new.parameter_dim)
                new = LinearGaussianPolicy(weights=new.weights, covariance=new.covariance * factor)
                scaled = True
        return REPSUpdate(
            policy=new,
            weights=solved,
            policy_kl=float(new.kl(policy, features)),
            entropy=float(new.entropy()),
            entropy_scaled=scaled,
        )


def mixture_log_importance(
    target: LinearGaussianPolicy,
    behaviours: Sequence[LinearGaussianPolicy],
    counts: Sequence[int],
    features: Tensor,
    parameters: Tensor,
) -> Tensor:
    """``log target(omega|s) - log sum_j (n_j/n) behaviour_j(omega|s)`` for reused samples.

    The samples of the last iterations are treated as drawn from the mixture of the
    policies that drew them, weighted by how many each drew (deterministic mixture
    importance sampling).

    Args:
        target: The current policy.
        behaviours: The policies that drew the samples.
        counts: How many samples each drew.
        features: ``n x k`` features of all the samples.
        parameters: ``n x p`` their parameters.
    """
    if len(behaviours) != len(counts) or not behaviours:
        raise ValueError("behaviours and counts must be non-empty and of the same length")
    n = sum(counts)
    if features.shape[0] != n:
        raise ValueError(f"features must have {n} rows (sum of counts); got {features.shape[0]}")
    log_mix = torch.stack(
        [b.log_prob(features, parameters) + math.log(c / n) for b, c in zip(behaviours, counts, strict=True)]
    )
    return target.log_prob(features, parameters) - torch.logsumexp(log_mix, 0)
