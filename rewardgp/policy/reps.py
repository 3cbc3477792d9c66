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

# Newton stops at a gradient of 1e-4 and takes one more, unevaluated, step: over 360 problems
# (random rewards and features, 30-100 samples, 0-4 context dimensions, epsilon 0.1-1) the
# gradient after it was at most 4.8e-8 and the weights within 6.9e-9 of a solve to 1e-12, with
# 3.75 evaluations a solve on average (at 1e-6: 3.4e-12, 1.2e-12 and 4.40 evaluations).
_TOLERANCE = 1e-4
_REGULARISATION = 0.3  # of the Newton step; fewest iterations over a grid of problems and epsilons
_MAX_STEP = 50.0  # of a Newton step in log eta or in a standardised alpha (a vanishing curvature)


@dataclass(frozen=True)
class REPSWeights:
    """The solution of one REPS dual.

    Attributes:
        weights: ``n`` normalised sample weights p_i (sum to one).
        eta: The temperature (in the units of the rewards given).
        alpha: ``k`` value-function weights, V(s) = alpha^T phi(s) (reward units).
        kl: ``KL(p || q)`` between the new and the old sample distributions.
        dual: The optimiser's result on the standardised problem (``eta``, and ``alpha``
            on the standardised non-constant features).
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
    if not bool(torch.isfinite(rewards).all()):
        check_finite("rewards", rewards)
    if not bool(torch.isfinite(features).all()):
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
    phi_hat = torch.exp(log_q) @ features
    return _derivatives(eta.unsqueeze(-1), alpha, rewards, features, log_q, epsilon, phi_hat=phi_hat)


def _derivatives(
    eta: Tensor,
    alpha: Tensor,
    rewards: Tensor,
    features: Tensor,
    log_q: Tensor | float,
    epsilon: float,
    *,
    phi_hat: Tensor | None = None,
    log_eta: bool = False,
    buffer: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`dual_derivatives` (``eta`` is ``b x 1``), written for few tensor operations: at
    30-100 samples each costs more in dispatch than in arithmetic.

    A float ``log_q`` is a uniform q, ``phi_hat=None`` a zero ``phi_hat`` (features centred by
    their q-mean), and empty features (``k = 0``) skip the operations on them. With
    ``log_eta`` the derivatives are in ``(y, alpha)``, ``eta = exp(y)``: ``dg/dy = eta dg/deta``
    and the Gauss-Newton-like Hessian ``J H J = Cov_p(A, phi) / eta`` (the dropped term
    ``dg/dy`` vanishes at the minimum, so the convergence stays quadratic).

    Both come from one ``b x n x (1 + k)`` matrix with rows ``v_i = (eta c - A_i, -phi(s_i))``
    (``c - A_i / eta`` first without ``log_eta``; ``c`` is ``eps + log sum_i q_i exp(A_i / eta)``):
    its p-mean is the gradient (less ``phi_hat`` in the alpha entries), and its p-covariance over
    eta, which the shift by ``eta c`` and the sign leave alone, is the Hessian. ``buffer`` is that
    matrix with ``-phi`` already in its last ``k`` columns; its first column is overwritten.
    """
    b, (n, k) = eta.shape[0], features.shape
    advantage = rewards if k == 0 else torch.addmm(rewards, alpha, features.mT, alpha=-1)  # b x n
    u = advantage / eta
    if isinstance(log_q, float):
        z, offset = u, epsilon + log_q
    else:
        z, offset = u + log_q, epsilon
    log_p = torch.log_softmax(z, -1)
    p = torch.exp(log_p)
    # log sum_i exp(z_i) = z_i - log p_i for every i; the first column's rounding is eps |z_1|.
    c = (z[:, :1] - log_p[:, :1]) + offset  # eps + log sum_i q_i exp(A_i / eta), b x 1
    eta_c = eta * c
    first = eta_c - advantage if log_eta else c - u  # b x n
    if k == 0:
        v = first.unsqueeze(-1)
    elif buffer is not None:
        v = buffer
        v[..., 0] = first
    else:
        v = torch.cat([first.unsqueeze(-1), features.neg().expand(b, n, k)], -1)
    mean = p.unsqueeze(1) @ v  # E_p[v], b x 1 x (1 + k)
    centred = v - mean
    hessian = centred.mT @ ((p / eta).unsqueeze(-1) * centred)
    value, gradient = eta_c.squeeze(-1), mean.squeeze(1)
    if phi_hat is None or k == 0:
        return value, gradient, hessian
    gradient[:, 1:] += phi_hat
    return value + alpha @ phi_hat, gradient, hessian


class _StandardDual:
    """The duals of a ``b x n`` batch of rewards, standardised for :func:`rewardgp.optim.newton`.

    Rewards are standardised per row (the weights are invariant to an affine map of the
    rewards, with eta and alpha mapped back), constant features are left out (their weight
    is a flat direction of the dual) and the others are centred by their q-mean and scaled
    to unit spread (V changes by a constant, which leaves the weights alone, ``phi_hat`` is
    zero and alpha is O(1)). The variables are ``(y, alpha)``, ``eta = exp(y)``: a
    multiplicative step in eta keeps it positive and does not overshoot a curvature that
    grows as eta falls. Where epsilon exceeds the largest KL the samples allow (a greedy
    update), eta falls until the gradient ``eta (eps - KL)`` is below the tolerance.
    """

    def __init__(self, rewards: Tensor, features: Tensor, log_q: Tensor | None, epsilon: float) -> None:
        self.epsilon = epsilon
        self.log_q = log_q
        scale, self.shift = torch.std_mean(rewards, -1, keepdim=True)
        self.scale = scale.clamp_min(1e-12)
        self.r = (rewards - self.shift) / self.scale
        n, k = features.shape
        self.uniform_log_q: Tensor | float = -math.log(n) if log_q is None else log_q
        self.constant = (features == features[:1]).all(0).tolist()
        self.kept = [j for j, is_constant in enumerate(self.constant) if not is_constant]
        if self.kept == list(range(k - len(self.kept), k)):
            self._kept_index: slice | list[int] = slice(k - len(self.kept), k)  # as for a constant first column
        else:
            self._kept_index = self.kept
        free = features[:, self._kept_index]
        # The first constant feature, where it is non-zero, carries alpha's constant (see alpha).
        first = self.constant.index(True) if True in self.constant else None
        value = None if first is None else float(features[0, first])
        self._first_constant = None if not value else (first, value)
        if not free.shape[1]:
            self.spread, self.centre = free.new_ones(0), free.new_zeros(0)
        elif log_q is None:
            self.spread, self.centre = torch.std_mean(free, 0)
        else:
            self.spread, self.centre = free.std(0), torch.exp(log_q) @ free
        self.free = (free - self.centre) / self.spread
        #: The derivatives' ``b x n x (1 + k)`` matrix, ``-free`` in its last ``k`` columns.
        self.buffer = rewards.new_empty(rewards.shape[0], n, 1 + self.free.shape[1])
        self.buffer[..., 1:] = -self.free

    def derivatives(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Value, gradient and (Gauss-Newton-like) Hessian in ``(y, alpha)``."""
        eta = torch.exp(x[:, :1])
        return _derivatives(
            eta, x[:, 1:], self.r, self.free, self.uniform_log_q, self.epsilon, log_eta=True, buffer=self.buffer
        )

    def start(self) -> Tensor:
        """``(y, alpha)`` of the small-epsilon limit, ``b x (1 + k)``.

        As eta grows, ``g ~ eta eps + E_q[R] + Var_q(A) / (2 eta)``: alpha is the q-weighted
        least-squares fit of the rewards on the features and ``eta = sd_q(A) / sqrt(2 eps)``,
        corrected by the third cumulant of the residuals. It saves about one Newton
        iteration of five on contextual problems (``benchmarks/reps_speed.py``).
        """
        r, free = self.r, self.free
        (n, k), q = free.shape, None if self.log_q is None else torch.exp(self.log_q)
        if k == 0:
            residual, alpha = r, None
        else:
            # The normal equations with a tiny ridge: duplicated features stay solvable (on any device).
            weighted = free if q is None else free * (n * q).unsqueeze(-1)
            gram = weighted.mT @ free
            gram.diagonal().add_(1e-8 * n)
            alpha = torch.linalg.solve_ex(gram, (r @ weighted).mT)[0].mT
            residual = torch.addmm(r, alpha, free.mT, alpha=-1)
        # The residuals' q-mean is zero (rewards and features are centred by it).
        square = residual * residual
        if q is None:
            variance, third = square.mean(-1, keepdim=True), (square * residual).mean(-1, keepdim=True)
        else:
            variance, third = square @ q.unsqueeze(-1), (square * residual) @ q.unsqueeze(-1)
        # KL(beta = 1/eta) ~ k2 beta^2 / 2 + k3 beta^3 / 3 (cumulants of A under q): one Newton
        # step for the cubic from the quadratic's root eta0, kept within a factor 2 of it.
        eta = (variance * (0.5 / self.epsilon)).sqrt().clamp_min(1e-3)
        skew = third / eta  # k3 beta
        factor = (1 - skew / (3 * (variance + skew).clamp_min(1e-12))).clamp(0.5, 2.0)
        y = torch.log(eta / factor)
        return y if alpha is None else torch.cat([y, alpha], -1)

    def eta(self, x: Tensor) -> Tensor:
        """``b`` temperatures (standardised reward units)."""
        return torch.exp(x[:, 0])

    def log_weights(self, x: Tensor) -> Tensor:
        """``b x n`` log weights ``log p`` at ``x``."""
        r, free = self.r, self.free
        logits = (r if free.shape[1] == 0 else torch.addmm(r, x[:, 1:], free.mT, alpha=-1)) / self.eta(x).unsqueeze(-1)
        return torch.log_softmax(logits if self.log_q is None else logits + self.log_q, -1)

    def alpha(self, x: Tensor, row: int) -> Tensor:
        """The value weights of row ``row`` on the given features, in reward units.

        ``V = scale (alpha'^T (phi_free - centre) / spread) + shift``: the free features get
        ``scale alpha' / spread``; the first constant feature (if it is non-zero) the rest.
        """
        scale, shift = self.scale[row], self.shift[row]
        free_alpha = scale * x[row, 1:] / self.spread
        alpha = x.new_zeros(len(self.constant))
        alpha[self._kept_index] = free_alpha
        if self._first_constant is not None:
            first, value = self._first_constant
            alpha[first] = (shift - free_alpha @ self.centre) / value
        return alpha


def _solve(
    rewards: Tensor, features: Tensor, log_q: Tensor | None, epsilon: float
) -> tuple[_StandardDual, Tensor, Tensor, Tensor, Tensor, OptimizeResult]:
    """Solve the independent duals of a ``b x n`` batch by Newton.

    Returns:
        The problem, ``x`` (``b x (1 + k)``), ``log p`` and ``p`` (``b x n``), ``KL(p || q)``
        (``b``) and the optimiser's result.
    """
    with torch.no_grad():
        problem = _StandardDual(rewards.detach(), features, log_q, epsilon)
        tolerance = max(_TOLERANCE, 100 * torch.finfo(rewards.dtype).eps)
        x = problem.start()
        for _ in range(3):
            result = newton(
                problem.derivatives,
                x,
                tolerance_grad=tolerance,
                max_step=_MAX_STEP,
                regularisation=_REGULARISATION,
                final_step=True,
            )
            x = result.params["x"]
            log_p = problem.log_weights(x)
            p = torch.exp(log_p)
            log_ratio = log_p + math.log(log_p.shape[-1]) if log_q is None else log_p - log_q
            kl = (p * log_ratio).sum(-1)
            # In log eta the gradient is eta (eps - KL): a small eta can hide a KL above the
            # bound. Where it does, go on with a tolerance that bounds eps - KL itself.
            over = kl > epsilon + tolerance
            if not bool(over.any()):
                break
            tolerance = tolerance * float(problem.eta(x)[over].min().clamp_max(1.0))
    return problem, x, log_p, p, kl, result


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
    steps (``benchmarks/reps_speed.py``). Rewards are standardised first (the weights are
    invariant to that, with eta and alpha scaled back), which keeps the dual well
    conditioned whatever the rating scale.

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
    problem, x, _, p, kl, result = _solve(rewards.unsqueeze(0), features, log_q, epsilon)
    with torch.no_grad():
        eta = problem.eta(x)
        alpha = problem.alpha(x, 0)
    dual_result = OptimizeResult(
        value=result.value,
        params={"eta": eta, "alpha": x[:, 1:]},
        iterations=result.iterations,
        evaluations=result.evaluations,
        converged=result.converged,
        reason=result.reason,
        values=result.values,
    )
    return REPSWeights(
        weights=p[0], eta=float(eta[0] * problem.scale[0, 0]), alpha=alpha, kl=float(kl[0]), dual=dual_result
    )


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
    return _solve(rewards, features, log_q, epsilon)[3]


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
