"""The fit of continuous IOC: the scale profiled out, the dummy feature and its schedule.

Levine and Koltun 2012: the Laplace likelihood (eq. 4, :mod:`rewardgp.irl.ioc.laplace`) of the
demonstrations under the reward ``s r`` is maximised over the normalised reward ``r`` with the
scale ``s`` profiled out in closed form (:class:`Profile`). When ``-H`` is not positive definite
at the start, the dummy feature of the paper (section 6): ``-theta_r I`` is added to ``H``,
``theta_r`` found by bisection large enough (:func:`find_feasible_dummy`), then driven to zero by
an augmented Lagrangian schedule (as the reference code's ``Auglag``) around the shared L-BFGS.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import torch
from torch import Tensor

from rewardgp._progress import progress as _progress
from rewardgp.irl._report import ObjectiveReport
from rewardgp.irl.ioc.data import ControlTask, StageReward, Trajectories
from rewardgp.irl.ioc.derivatives import (
    StageDerivatives,
    chain_rule,
    feature_derivatives,
    input_derivatives,
    linearize,
)
from rewardgp.irl.ioc.laplace import LaplaceTerms, laplace_terms, noisy_laplace_log_likelihood
from rewardgp.irl.ioc.rewards import IOCReward
from rewardgp.optim import Constraint, Positive, minimize


@dataclass(frozen=True)
class Profile:
    """The likelihood with the reward's scale ``s`` profiled out (Levine and Koltun 2012, eq. 4).

    The reward is ``s r`` with ``r`` normalised (its first control weight is 1). Every Laplace
    term is homogeneous in ``s``: with ``q = sum_i g_i^T H_i^-1 g_i`` and ``l = sum_i log|-H_i|``
    at ``s = 1`` and ``n = N T d_u``, ``log L(s) = s q / 2 + l / 2 + (n / 2) log s - (n / 2) log 2 pi``.
    Under the weak prior ``s ~ Exponential(mean s_0)`` the maximising scale is
    ``s* = n / (2 / s_0 - q)``, in closed form. Exactly stationary examples give ``q = 0`` and
    ``s* = n s_0 / 2``: the data say the demonstrator is (nearly) noiseless, the prior bounds how
    noiseless, and the normalised weights keep their meaning. Without the prior the likelihood
    grows like ``(n/2) log s`` for ever.

    Attributes:
        objective: ``log L(s*) + log p(s*)`` (a scalar tensor, differentiable).
        log_likelihood: ``log L(s*)``, the summed Laplace log-likelihood at the fitted scale.
        scale: ``s*`` (with control noise: the scale it was evaluated at, :meth:`Likelihood.noisy`).
        terms: The per-demonstration terms at ``s = 1`` (``None`` with control noise).
    """

    objective: Tensor
    log_likelihood: Tensor
    scale: Tensor
    terms: LaplaceTerms | None


class Likelihood:
    """The Laplace likelihood of fixed demonstrations as a function of the reward's parameters
    (what does not depend on them, the dynamics' Jacobians and the reward inputs' derivatives,
    is computed once).

    Args:
        task: The dynamics and reward inputs.
        reward: The parametric reward.
        demos: The demonstrations.
        scale_prior_mean: ``s_0``, the prior mean of the reward's scale (:class:`Profile`);
            ``None``: the reward's own (:attr:`rewardgp.irl.ioc.IOCReward.scale_prior_mean`).
        noise: ``sigma``, the standard deviation of a Gaussian perturbation of each control of
            the examples (:func:`rewardgp.irl.ioc.noisy_laplace_log_likelihood`); 0: the examples
            are exact MaxEnt samples (eq. 4) and the scale is profiled out (:meth:`profile`);
            positive: the scale is a parameter (:meth:`noisy`).
        expansion: ``N x T x d_u`` controls to expand the reward at instead of the examples'
            own (with ``noise > 0`` only; the denoised examples, :func:`denoise`): every
            derivative is taken along the paths they drive from the examples' starts, and the
            seen controls enter as ``offset = u - expansion``
            (:func:`rewardgp.irl.ioc.noisy_laplace_log_likelihood`).
    """

    def __init__(
        self,
        task: ControlTask,
        reward: IOCReward,
        demos: Trajectories,
        *,
        scale_prior_mean: float | None = None,
        noise: float = 0.0,
        expansion: Tensor | None = None,
    ) -> None:
        if demos.controls.shape[-1] != task.control_dim or demos.starts.shape[-1] != task.state_dim:
            raise ValueError(
                f"demos must have d_x = {task.state_dim} and d_u = {task.control_dim}; "
                f"got {demos.starts.shape[-1]} and {demos.controls.shape[-1]}"
            )
        if scale_prior_mean is None:
            scale_prior_mean = reward.scale_prior_mean
        if not scale_prior_mean > 0:
            raise ValueError(f"scale_prior_mean must be positive; got {scale_prior_mean}")
        if not (math.isfinite(noise) and noise >= 0):
            raise ValueError(f"noise must be finite and >= 0; got {noise}")
        self.noise = float(noise)
        self.task = task
        self.reward = reward
        self.demos = demos
        self.scale_prior_mean = scale_prior_mean
        self.offset: Tensor | None = None
        at = demos
        if expansion is not None:
            if self.noise == 0:
                raise ValueError("an expansion point other than the examples needs noise > 0")
            if expansion.shape != demos.controls.shape:
                raise ValueError(
                    f"expansion must have the controls' shape {tuple(demos.controls.shape)}; got {tuple(expansion.shape)}"
                )
            at = Trajectories(demos.starts, expansion.detach().to(demos.controls))
            self.offset = demos.controls - at.controls
        self.expansion = at.controls
        with torch.no_grad():
            states = task.rollout(at.starts, at.controls)
        self.lin = linearize(task, at)
        self.inputs = input_derivatives(task, states)
        self.prepared = reward.prepare(self.inputs.z)
        self.control_grads, self.control_hessians = feature_derivatives(reward.control_features, at.controls)

    def stage(self, params: dict[str, Tensor], factor: object | None = None) -> StageDerivatives:
        """The normalised reward's stage derivatives at the demonstrations, differentiable in ``params``."""
        gz, hz = self.reward.state_derivatives(params, self.inputs.z, self.prepared, factor)
        c = self.reward.control_weight_vector(params)
        gu = torch.einsum("ntfk,f->ntk", self.control_grads, c)
        huu = torch.einsum("ntfkl,f->ntkl", self.control_hessians, c)
        return chain_rule(gz, hz, gu, huu, self.inputs)

    def terms(
        self,
        params: dict[str, Tensor],
        theta_r: Tensor | float = 0.0,
        *,
        solve: bool = False,
        factor: object | None = None,
    ) -> LaplaceTerms:
        """Per-demonstration Laplace terms of the normalised reward (``s = 1``) at ``params``."""
        return laplace_terms(self.stage(params, factor), self.lin, dummy=theta_r, solve=solve)

    def profile(
        self, params: dict[str, Tensor], theta_r: Tensor | float = 0.0, *, factor: object | None = None
    ) -> Profile:
        """The likelihood at the best scale ``s*`` (:class:`Profile`); ``-inf`` where infeasible."""
        terms = self.terms(params, theta_r, factor=factor)
        N, T, d_u = self.demos.controls.shape
        n = float(N * T * d_u)
        q, l = terms.quadratic.sum(), terms.log_det.sum()
        s0 = self.scale_prior_mean
        scale = n / (2.0 / s0 - q)
        ll = 0.5 * scale * q + 0.5 * l + 0.5 * n * torch.log(scale) - 0.5 * n * math.log(2.0 * math.pi)
        if not bool(terms.feasible.all()):
            ll = ll * 0.0 - math.inf
        objective = ll - scale / s0 - math.log(s0)
        return Profile(objective=objective, log_likelihood=ll, scale=scale, terms=terms)

    def noisy(
        self,
        params: dict[str, Tensor],
        log_scale: Tensor,
        theta_r: Tensor | float = 0.0,
        *,
        factor: object | None = None,
    ) -> Profile:
        """The likelihood of examples perturbed by control noise ``self.noise`` at the scale
        ``exp(log_scale)``, with the same weak prior on the scale as :meth:`profile`.

        The scale cannot be profiled in closed form here: the noise sets a unit of the controls
        that the reward's scale is measured against, so ``fit`` learns ``log_scale``.
        """
        scale = torch.exp(log_scale)
        ll, ok = noisy_laplace_log_likelihood(
            self.stage(params, factor), self.lin, noise=self.noise, scale=scale, dummy=theta_r, offset=self.offset
        )
        ll = ll.sum() if bool(ok.all()) else ll.sum() * 0.0 - math.inf
        s0 = self.scale_prior_mean
        objective = ll - scale / s0 - math.log(s0)
        return Profile(objective=objective, log_likelihood=ll, scale=scale, terms=None)

    def objective(
        self,
        params: dict[str, Tensor],
        theta_r: Tensor | float = 0.0,
        *,
        log_scale: Tensor | None = None,
        factor: object | None = None,
    ) -> Profile:
        """:meth:`profile` without noise, :meth:`noisy` (which needs ``log_scale``) with it."""
        if self.noise > 0:
            if log_scale is None:
                raise ValueError("with noise > 0 the likelihood needs log_scale")
            return self.noisy(params, log_scale, theta_r, factor=factor)
        return self.profile(params, theta_r, factor=factor)

    def log_likelihood(self, params: dict[str, Tensor], scale: Tensor | float) -> Tensor:
        """The summed Laplace log-likelihood of the reward ``scale * r`` at ``params`` (no dummy)."""
        terms = self.terms(params)
        N, T, d_u = self.demos.controls.shape
        n = float(N * T * d_u)
        scale = torch.as_tensor(scale, dtype=terms.quadratic.dtype)
        ll = 0.5 * scale * terms.quadratic.sum() + 0.5 * terms.log_det.sum() + 0.5 * n * torch.log(scale)
        ll = ll - 0.5 * n * math.log(2.0 * math.pi)
        return ll if bool(terms.feasible.all()) else ll * 0.0 - math.inf


@dataclass(frozen=True)
class AugLagRound:
    """One augmented Lagrangian round of :func:`fit`.

    Attributes:
        log_likelihood: The summed Laplace log-likelihood at the round's end (at ``s*``, with
            the round's ``theta_r``).
        theta_r: The dummy feature's weight at the round's end.
        mu: The penalty weight used in the round.
        lam: The multiplier used in the round.
        iterations: L-BFGS iterations of the round.
        converged: Whether L-BFGS stopped on a tolerance.
    """

    log_likelihood: float
    theta_r: float
    mu: float
    lam: float
    iterations: int
    converged: bool


@dataclass(frozen=True)
class IOCResult:
    """What :func:`fit` learned.

    Attributes:
        params: The learned parameters of the normalised reward, by name (the first control
            weight, fixed at 1, is not among them).
        reward: The learned (normalised) reward, fixed at ``params``, for planning.
        scale: ``s*``, the fitted scale: the demonstrator's inverse temperature in units of the
            control cost (prior-limited for noiseless examples, :class:`Profile`).
        log_likelihood: The summed Laplace log-likelihood of the demonstrations under
            ``scale * reward`` without the dummy feature (``-inf`` if some ``-H`` is not negative
            definite there).
        log_prior: The reward's log prior at ``params``.
        objective: What the last round maximised, at its end: :class:`Profile`'s objective plus
            ``log_prior``, less the dummy's augmented Lagrangian terms when it ran (the last
            value ``fit``'s ``callback`` saw).
        theta_r: The dummy feature's final weight (at most ``tolerance`` when the schedule succeeded).
        rounds: Each augmented Lagrangian round.
        iterations: L-BFGS iterations over all rounds.
        evaluations: Objective evaluations over all rounds.
        seconds: Wall time of the fit, precomputation included.
        converged: Whether ``theta_r`` reached the tolerance and the last round's L-BFGS converged.
        expansion: With noisy examples and ``denoise_rounds > 0``: ``N x T x d_u``, the denoised
            controls the last fit expanded the reward at (:func:`denoise`); else ``None``.
        denoise_rounds: How many denoised refits ran.
    """

    params: dict[str, Tensor]
    reward: StageReward
    scale: float
    log_likelihood: float
    log_prior: float
    objective: float
    theta_r: float
    rounds: tuple[AugLagRound, ...]
    iterations: int
    evaluations: int
    seconds: float
    converged: bool
    expansion: Tensor | None = None
    denoise_rounds: int = 0


# The value handed to L-BFGS where -H is not positive definite: large but finite, so that its
# strong-Wolfe line search backtracks (an infinite value turns its interpolation into nan).
_INFEASIBLE = 1e20


def find_feasible_dummy(likelihood: Likelihood, params: dict[str, Tensor], *, start: float = 2e-4) -> float:
    """A dummy weight ``theta_r`` that makes every demonstration's ``-H`` positive definite.

    As the reference code's ``auglagfindfeasible``: double from ``start`` until feasible, bisect
    between the last infeasible and the last feasible weight to a relative ``1e-4``, and return
    twice the smallest feasible weight found, to be conservative.
    """

    def feasible(weight: float) -> bool:
        with torch.no_grad():
            return bool(likelihood.terms(params, weight).feasible.all())

    last_bad, last_good, weight = 0.0, None, start
    for _ in range(400):
        if feasible(weight):
            last_good = weight
            if weight < 2 * start or (last_good - last_bad) / (last_good + last_bad) < 1e-4:
                break
            weight = 0.5 * (weight + last_bad)
        else:
            last_bad = weight
            weight = 2.0 * weight if last_good is None else 0.5 * (weight + last_good)
    if last_good is None:
        raise ValueError("no dummy weight up to 2^400 * start makes -H positive definite; the data are degenerate")
    return 2.0 * last_good


def fit(
    task: ControlTask,
    reward: IOCReward,
    demos: Trajectories,
    *,
    init: dict[str, Tensor] | None = None,
    scale_prior_mean: float | None = None,
    noise: float = 0.0,
    max_iter: int = 500,
    max_rounds: int = 20,
    tolerance: float = 1e-5,
    tolerance_grad: float = 1e-4,
    tolerance_change: float = 1e-9,
    always_dummy: bool = False,
    denoise_rounds: int = 0,
    generator: torch.Generator | None = None,
    progress: bool | None = None,
    callback: Callable[[int, float], None] | None = None,
) -> IOCResult:
    """Maximise the Laplace likelihood of the demonstrations (plus the reward's log prior).

    The objective is :class:`Profile`'s (the scale profiled out under its weak prior) plus
    ``reward.log_prior``, minimised by the shared L-BFGS. Where ``-H`` is not positive definite
    the objective is undefined; L-BFGS is handed a large finite value there, so that its line
    search backs off, and ``log|-H|`` is a barrier against reaching that boundary from inside.

    When the start is infeasible (some ``-H`` not positive definite; or always, with
    ``always_dummy``), the dummy feature and its augmented Lagrangian schedule follow the
    reference code (``Auglag``): ``theta_r`` starts at :func:`find_feasible_dummy`; each round
    minimises ``-objective(theta, theta_r) + 1/2 mu theta_r^2 - lam theta_r`` (``theta_r`` kept
    positive by a transform); then ``lam <- lam - mu theta_r``, and ``mu`` grows tenfold when
    ``theta_r`` did not at least halve. It stops when ``theta_r <= tolerance`` after a converged
    round or for two rounds in a row, or after ``max_rounds`` rounds. A feasible start needs no
    dummy and runs one round without it.

    Args:
        task: The dynamics and reward inputs.
        reward: The parametric reward (its first control weight fixes the normalisation).
        demos: The demonstrations.
        init: Initial parameters (default: ``reward.initial_params``).
        scale_prior_mean: ``s_0`` of the scale's prior (:class:`Profile`): larger is weaker;
            ``None``: the reward's own (:attr:`rewardgp.irl.ioc.IOCReward.scale_prior_mean`).
        noise: The examples' control noise ``sigma`` (:class:`Likelihood`): with ``sigma > 0``
            the likelihood is :func:`~rewardgp.irl.ioc.noisy_laplace_log_likelihood` and the
            log-scale is learned with the reward (from the noiseless profile's ``s*``).
        max_iter: L-BFGS iterations per round (the reference uses 200 per round; one round from
            a feasible start gets the default 500).
        max_rounds: Augmented Lagrangian rounds at most (the reference uses 20).
        tolerance: When ``theta_r`` counts as zero.
        tolerance_grad: L-BFGS's gradient tolerance.
        tolerance_change: L-BFGS's tolerance on the change of the objective, relative to the
            objective's magnitude at the start of the round.
        always_dummy: Run the dummy-feature schedule even from a feasible start.
        denoise_rounds: With ``noise > 0``: after the fit, this many times, denoise the
            examples under the fitted reward (:func:`denoise`) and refit from where the last fit
            ended with the reward expanded at the denoised controls (``expansion`` of
            :class:`Likelihood`): an iterated Laplace approximation of the noise integral.
        generator: For the initial parameters.
        progress: Show progress, one step per objective evaluation (``None``: unless
            ``REWARDGP_PROGRESS=0``; :func:`rewardgp._progress.progress`).
        callback: Called as ``callback(evaluation, value)`` at every objective evaluation, line
            search trials included, counted over all rounds from 0; ``value`` is what the round
            maximises (``-1e20`` where some ``-H`` is not positive definite). The last one is
            the result's ``objective``.

    Returns:
        An :class:`IOCResult`.
    """
    if denoise_rounds < 0:
        raise ValueError(f"denoise_rounds must be >= 0; got {denoise_rounds}")
    started = time.perf_counter()
    options = {
        "max_iter": max_iter,
        "max_rounds": max_rounds,
        "tolerance": tolerance,
        "tolerance_grad": tolerance_grad,
        "tolerance_change": tolerance_change,
        "always_dummy": always_dummy,
        "progress": progress,
        "callback": callback,
    }
    likelihood = Likelihood(task, reward, demos, scale_prior_mean=scale_prior_mean, noise=noise)
    params = {k: v.detach().clone() for k, v in (init or reward.initial_params(generator=generator)).items()}
    result = _fit(likelihood, params, **options)  # type: ignore[arg-type]
    expansion = None
    rounds = result.rounds
    iterations, evaluations = result.iterations, result.evaluations
    done = 0
    for _ in range(denoise_rounds if noise > 0 else 0):
        expansion = denoise(likelihood, result.params, scale=result.scale)
        likelihood = Likelihood(
            task, reward, demos, scale_prior_mean=scale_prior_mean, noise=noise, expansion=expansion
        )
        warm = {**result.params, "log_scale": torch.log(torch.as_tensor(result.scale, dtype=reward.dtype))}
        if callback is not None:  # evaluations counted over every refit, from 0
            options["callback"] = lambda i, value, before=evaluations: callback(before + i, value)
        result = _fit(likelihood, warm, **options)  # type: ignore[arg-type]
        rounds += result.rounds
        iterations += result.iterations
        evaluations += result.evaluations
        done += 1
    return replace(
        result,
        rounds=rounds,
        iterations=iterations,
        evaluations=evaluations,
        seconds=time.perf_counter() - started,
        expansion=expansion,
        denoise_rounds=done,
    )


def denoise(
    likelihood: Likelihood, params: dict[str, Tensor], *, scale: float, max_steps: int = 30, tolerance: float = 1e-9
) -> Tensor:
    """The examples' controls denoised under the reward at ``params``: per example, the mode
    ``u_bar`` of ``s r(u*) - ||u - u*||^2 / (2 sigma^2)`` over ``u*`` (``u`` the seen controls,
    ``sigma`` the likelihood's noise), by damped Newton steps from ``likelihood``'s expansion
    point. Each step is the Riccati solve of :func:`laplace_terms` with ``H - d I`` and
    ``g + d (u - u_bar)``, ``d = 1 / (s sigma^2)``, halved until the objective rises; an example
    whose ``-H + d I`` is not positive definite stays where it is.

    Returns:
        ``N x T x d_u`` denoised controls (detached).
    """
    if likelihood.noise <= 0:
        raise ValueError("denoising needs a likelihood with noise > 0")
    task, reward, demos = likelihood.task, likelihood.reward, likelihood.demos
    seen = demos.controls.detach()
    d = 1.0 / (float(scale) * likelihood.noise**2)
    fixed = reward.fixed({k: v.detach() for k, v in params.items()})

    def value(u: Tensor) -> Tensor:
        return fixed.returns(task, Trajectories(demos.starts, u)) - 0.5 * d * ((seen - u) ** 2).sum((-1, -2))

    with torch.no_grad():
        u = likelihood.expansion.detach().clone()
        current = value(u)
        for _ in range(max_steps):
            at = Likelihood(task, reward, demos, noise=likelihood.noise, expansion=u)
            stage = at.stage({k: v.detach() for k, v in params.items()})
            stage = StageDerivatives(gx=stage.gx, gu=stage.gu + d * (seen - u), hxx=stage.hxx, huu=stage.huu)
            terms = laplace_terms(stage, at.lin, dummy=d, solve=True)
            step = torch.where(terms.feasible[:, None, None], terms.h, torch.zeros_like(terms.h))
            moved = torch.zeros(u.shape[0], dtype=torch.bool, device=u.device)
            size = 1.0
            while size > 1e-4 and not bool(moved.all()):
                trial = u - size * step
                better = (value(trial) > current) & ~moved
                u = torch.where(better[:, None, None], trial, u)
                moved = moved | better | (step.abs().amax((-1, -2)) == 0)
                size *= 0.5
            new = value(u)
            change = float((new - current).abs().max())
            current = new
            if change <= tolerance * max(1.0, float(current.abs().max())):
                break
    return u


def _fit(
    likelihood: Likelihood,
    params: dict[str, Tensor],
    *,
    max_iter: int,
    max_rounds: int,
    tolerance: float,
    tolerance_grad: float,
    tolerance_change: float,
    always_dummy: bool,
    progress: bool | None,
    callback: Callable[[int, float], None] | None,
) -> IOCResult:
    """:func:`fit`'s augmented Lagrangian rounds on one :class:`Likelihood` from ``params``
    (which may hold ``log_scale`` when the examples are noisy)."""
    started = time.perf_counter()
    reward, noise = likelihood.reward, likelihood.noise
    with torch.no_grad():
        feasible_start = bool(likelihood.terms(params).feasible.all())
    use_dummy = always_dummy or not feasible_start
    theta_r = find_feasible_dummy(likelihood, params) if use_dummy else 0.0
    if noise > 0 and "log_scale" not in params:
        with torch.no_grad():
            params["log_scale"] = torch.log(likelihood.profile(params, theta_r).scale).to(reward.dtype)
    constraints: dict[str, Constraint] = dict(reward.constraints())
    if use_dummy:
        constraints["theta_r"] = Positive()

    def base(p: dict[str, Tensor]) -> Tensor:
        rest = {k: v for k, v in p.items() if k not in ("theta_r", "log_scale")}
        factor = reward.factor(rest)
        dummy = p.get("theta_r", 0.0)
        profile = likelihood.objective(rest, dummy, log_scale=p.get("log_scale"), factor=factor)
        return -(profile.objective + reward.log_prior(rest, factor))

    mu = lam = 0.0
    if use_dummy:
        # mu as the reference initialises it: 0.1 mean |gradient| / theta_r, clamped to [1e-2, 1e2].
        start = {k: v.clone().requires_grad_(True) for k, v in params.items()}
        start["theta_r"] = torch.tensor(theta_r, dtype=reward.dtype, requires_grad=True)
        grads = torch.autograd.grad(base(start), list(start.values()), allow_unused=True)
        mean_grad = torch.cat([g.reshape(-1).abs() for g in grads if g is not None]).mean().item()
        mu = min(max(0.1 * mean_grad / theta_r, 1e-2), 1e2)

    rounds: list[AugLagRound] = []
    iterations = evaluations = satisfied = 0
    previous = theta_r
    bar = _progress(desc="continuous IOC", enabled=progress, unit="eval")
    report = ObjectiveReport(bar, callback)
    while True:
        if rounds:
            lam = lam - mu * theta_r
            if theta_r > 0.5 * previous and theta_r > tolerance:
                mu = mu * 10.0
        previous = theta_r

        def objective(p: dict[str, Tensor], mu: float = mu, lam: float = lam) -> Tensor:
            value = base(p)
            if not torch.isfinite(value):
                return sum(v.sum() for v in p.values()) * 0.0 + _INFEASIBLE
            if "theta_r" not in p:
                return value
            w = p["theta_r"]
            return value + 0.5 * mu * w * w - lam * w

        init_r = dict(params)
        if use_dummy:
            init_r["theta_r"] = torch.tensor(max(theta_r, 1e-300), dtype=reward.dtype)
        with torch.no_grad():
            magnitude = abs(float(objective(init_r)))
        result = minimize(
            report.wrap(objective),
            init_r,
            constraints=constraints,
            max_iter=max_iter,
            tolerance_grad=tolerance_grad,
            tolerance_change=tolerance_change * max(1.0, magnitude),
        )
        params = {k: v for k, v in result.params.items() if k != "theta_r"}
        theta_r = float(result.params["theta_r"]) if use_dummy else 0.0
        iterations += result.iterations
        evaluations += result.evaluations
        with torch.no_grad():
            ll = float(_final(likelihood, params, theta_r).log_likelihood)
        rounds.append(AugLagRound(ll, theta_r, mu, lam, result.iterations, result.converged))
        bar.set_postfix(round=len(rounds), log_likelihood=f"{ll:.4g}", theta_r=f"{theta_r:.2e}")
        if not use_dummy:
            break
        # As the reference: stop once theta_r is at the tolerance and L-BFGS converged, or two
        # rounds after theta_r first got there.
        satisfied = satisfied + 1 if theta_r <= tolerance else 0
        if (satisfied and result.converged) or satisfied >= 2 or len(rounds) >= max_rounds:
            break
    bar.close()
    with torch.no_grad():
        final = _final(likelihood, params, 0.0)
    params = {k: v for k, v in params.items() if k != "log_scale"}
    with torch.no_grad():
        final_prior = float(reward.log_prior(params))
    return IOCResult(
        params=params,
        reward=reward.fixed(params),
        scale=float(final.scale),
        log_likelihood=float(final.log_likelihood),
        log_prior=final_prior,
        objective=-result.value,
        theta_r=theta_r,
        rounds=tuple(rounds),
        iterations=iterations,
        evaluations=evaluations,
        seconds=time.perf_counter() - started,
        converged=theta_r <= tolerance and rounds[-1].converged,
    )


def _final(likelihood: Likelihood, params: dict[str, Tensor], theta_r: float) -> Profile:
    """The likelihood at ``params`` (which hold ``log_scale`` when the examples are noisy)."""
    rest = {k: v for k, v in params.items() if k != "log_scale"}
    return likelihood.objective(rest, theta_r, log_scale=params.get("log_scale"))
