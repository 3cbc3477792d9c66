"""Parametric rewards for continuous IOC: linear in given features, and GPIRL's GP.

Levine and Koltun 2012, section 4 (linear) and section 6 ("nonlinear variant", the GP reward of
GPIRL, Levine et al. 2011, on the reward inputs, with inducing points and learned ARD
hyperparameters), each plus control features linear in learned weights. The scale: exactly
stationary examples (``g = 0``) make the likelihood grow without bound as the reward is scaled
up (``1/2 log|-H|`` grows like ``T d_u / 2 log s``). The reward is identified only up to a
positive factor, so one weight is held fixed: the first control feature's weight is 1, and every
other weight is measured in units of that control cost (the scale itself is profiled out,
:class:`rewardgp.irl.ioc.fit.Profile`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable

import torch
from gpytorch.kernels import ScaleKernel
from torch import Tensor

from rewardgp._checks import as_tensor, check_finite
from rewardgp.irl.ioc.data import FeaturedTask, StageReward, Trajectories
from rewardgp.irl.ioc.derivatives import feature_derivatives, grad_and_hessian
from rewardgp.models import squared_exponential
from rewardgp.models.kernels import GPIRLKernel
from rewardgp.optim import Constraint


class IOCReward(ABC):
    """A parametric per-step reward ``psi_theta(z_t) + chi_theta(u_t)`` for continuous IOC.

    The control part is linear in given control features ``c(u)`` (``... x F_c``, e.g.
    ``-||u||^2``): ``chi(u) = c_0(u) + sum_{j>0} w_j c_j(u)``. The first weight is held at 1,
    which fixes the reward's scale (the module docstring): every other weight is in units of
    that control cost.

    Args:
        control_features: Maps ``... x d_u`` controls to ``... x F_c`` features.
        control_dim: ``d_u``.
        dtype: The dtype of the parameters.
    """

    #: ``s_0``, the prior mean of the scale the fit uses unless told (:class:`~rewardgp.irl.ioc.fit.Profile`).
    #: For exactly optimal examples ``s* q / 2`` weighs stationarity against ``1/2 log|-H|``, and
    #: ``s*`` stops at ``n s_0 / 2`` where the reward can make every gradient vanish: ``s_0`` then
    #: sets how much gradient the fit trades for curvature (README, "Continuous inverse optimal control").
    scale_prior_mean: float = 10.0
    #: Whether a protocol that knows its examples' control noise should assume it in the likelihood
    #: by default (:func:`~rewardgp.irl.ioc.noisy_laplace_log_likelihood`; where it helped, README).
    noise_model_by_default: bool = True

    def __init__(
        self, control_features: Callable[[Tensor], Tensor], *, control_dim: int, dtype: torch.dtype = torch.float64
    ) -> None:
        self.control_features = control_features
        self.control_dim = control_dim
        self.dtype = dtype
        self.num_control_features = int(control_features(torch.zeros(1, control_dim, dtype=dtype)).shape[-1])
        if self.num_control_features < 1:
            raise ValueError("control_features must give at least one feature (its weight fixes the scale)")

    @abstractmethod
    def initial_params(self, *, generator: torch.Generator | None = None) -> dict[str, Tensor]:
        """Starting values of the learned parameters, by name."""

    def constraints(self) -> dict[str, Constraint]:
        """Constraints on parameters, by name (none by default)."""
        return {}

    @abstractmethod
    def state_reward(self, params: dict[str, Tensor], z: Tensor) -> Tensor:
        """``psi(z)``: ``... x d_z`` -> ``...``."""

    def control_reward(self, params: dict[str, Tensor], u: Tensor) -> Tensor:
        """``chi(u)``: ``... x d_u`` -> ``...``."""
        return self.control_features(u) @ self.control_weight_vector(params).to(u)

    def control_weight_vector(self, params: dict[str, Tensor]) -> Tensor:
        """All ``F_c`` control weights, the fixed first one included."""
        one = torch.ones(1, dtype=self.dtype)
        if self.num_control_features == 1:
            return one
        rest = params["control_weights"]
        return torch.cat([one.to(rest), rest])

    def prepare(self, z: Tensor) -> object | None:
        """Whatever :meth:`state_derivatives` can reuse at fixed reward inputs ``z`` (none here)."""
        return None

    def factor(self, params: dict[str, Tensor]) -> object | None:
        """Whatever :meth:`state_derivatives` and :meth:`log_prior` share in one evaluation (none here)."""
        return None

    def state_derivatives(
        self, params: dict[str, Tensor], z: Tensor, prepared: object | None = None, factor: object | None = None
    ) -> tuple[Tensor, Tensor]:
        """``dpsi/dz`` (``... x d_z``) and ``d^2 psi/dz^2`` (``... x d_z x d_z``), differentiable in
        ``params``; by double backward unless a subclass knows better. ``prepared`` comes from
        :meth:`prepare` at these ``z``, ``factor`` from :meth:`factor` at these ``params``."""
        return grad_and_hessian(lambda p: self.state_reward(params, p), z, create_graph=True)

    def log_prior(self, params: dict[str, Tensor], factor: object | None = None) -> Tensor:
        """Log prior density of the parameters (0: none)."""
        return torch.zeros((), dtype=self.dtype)

    def bind(self, params: dict[str, Tensor]) -> StageReward:
        """The reward at ``params`` as a :class:`StageReward`, differentiable in ``params``."""
        return StageReward(lambda z: self.state_reward(params, z), lambda u: self.control_reward(params, u))

    def fixed(self, params: dict[str, Tensor]) -> StageReward:
        """The reward at ``params`` detached from them (for planning under a learned reward)."""
        return self.bind({name: value.detach() for name, value in params.items()})

    def _control_init(self) -> dict[str, Tensor]:
        # The other control weights start equal to the fixed one; none when there are none.
        if self.num_control_features == 1:
            return {}
        return {"control_weights": torch.ones(self.num_control_features - 1, dtype=self.dtype)}


class LinearReward(IOCReward):
    """``r(x_t, u_t) = w^T f(z_t) + chi(u_t)``, linear in given state features (section 4).

    A reward linear in the right features can make exactly optimal examples exactly stationary,
    so stationarity should hold as a constraint and ``1/2 log|-H|`` only choose among the rewards
    that satisfy it: ``scale_prior_mean = 1000``. At 10, ``s* <= n s_0 / 2`` left the gradient
    cheap enough that the fit inflated the state weights against the fixed control weight for
    curvature and let weights the examples never feel drift (the evasive driver's ``danger``;
    the measurements: README, "Continuous inverse optimal control").

    Args:
        state_features: Maps ``... x d_z`` reward inputs to ``... x F`` features.
        control_features: See :class:`IOCReward`.
        input_dim: ``d_z``.
        control_dim: ``d_u``.
        init_scale: Standard deviation of random initial weights; 0 (the default) starts from
            zero, where every ``-H`` is positive definite (the reference code uses 0.01 and the
            dummy feature).
        weight_prior_std: When given, a Gaussian prior ``N(0, std^2)`` on each state weight
            (in units of the control cost); none by default (see :attr:`noisy_weight_prior_std`).
    """

    scale_prior_mean = 1000.0
    noise_model_by_default = True
    #: The ``weight_prior_std`` a protocol gives a linear reward fitted to noisy examples unless
    #: told otherwise (:mod:`rewardgp.experiments.ioc`). Exact examples pin every weight an example
    #: feels (their gradients must vanish, ``s*`` is large); noisy ones leave the gradients free up
    #: to the noise, and on the plane the weights of bumps no example comes near drifted to -0.5
    #: to -40 control costs (their far tails bend the paths' ``H``), where the true weights are at
    #: most 0.375 (README, "Noisy examples").
    noisy_weight_prior_std: float = 1.0

    def __init__(
        self,
        state_features: Callable[[Tensor], Tensor],
        control_features: Callable[[Tensor], Tensor],
        *,
        input_dim: int,
        control_dim: int,
        init_scale: float = 0.0,
        weight_prior_std: float | None = None,
        dtype: torch.dtype = torch.float64,
    ) -> None:
        super().__init__(control_features, control_dim=control_dim, dtype=dtype)
        if weight_prior_std is not None and not weight_prior_std > 0:
            raise ValueError(f"weight_prior_std must be positive or None; got {weight_prior_std}")
        self.weight_prior_std = weight_prior_std
        self.state_features = state_features
        self.input_dim = input_dim
        self.init_scale = init_scale
        self.num_features = int(state_features(torch.zeros(1, input_dim, dtype=dtype)).shape[-1])

    @classmethod
    def for_task(cls, task: FeaturedTask, **kwargs: object) -> LinearReward:
        """On the task's ``state_features`` and ``control_features``."""
        return cls(
            task.state_features,
            task.control_features,
            input_dim=task.input_dim,
            control_dim=task.control_dim,
            **kwargs,  # type: ignore[arg-type]
        )

    def initial_params(self, *, generator: torch.Generator | None = None) -> dict[str, Tensor]:
        w = torch.randn(self.num_features, generator=generator, dtype=self.dtype) * self.init_scale
        return {"state_weights": w, **self._control_init()}

    def state_reward(self, params: dict[str, Tensor], z: Tensor) -> Tensor:
        return self.state_features(z) @ params["state_weights"]

    def log_prior(self, params: dict[str, Tensor], factor: object | None = None) -> Tensor:
        if self.weight_prior_std is None:
            return super().log_prior(params, factor)
        w = params["state_weights"]
        return -0.5 * (w * w).sum() / self.weight_prior_std**2

    def prepare(self, z: Tensor) -> tuple[Tensor, Tensor]:
        """The features' own gradients and Hessians at ``z``: the reward's are their weighted sums."""
        return feature_derivatives(self.state_features, z)

    def state_derivatives(
        self, params: dict[str, Tensor], z: Tensor, prepared: object | None = None, factor: object | None = None
    ) -> tuple[Tensor, Tensor]:
        grads, hessians = prepared if prepared is not None else self.prepare(z)  # type: ignore[misc]
        w = params["state_weights"]
        return torch.einsum("...fk,f->...k", grads, w), torch.einsum("...fkl,f->...kl", hessians, w)


def farthest_points(points: Tensor, m: int, *, generator: torch.Generator | None = None) -> Tensor:
    """``m`` of the ``n x d`` ``points`` chosen by farthest-point sampling (from a random first one):
    each next point is the one farthest from those already chosen."""
    points = as_tensor("points", points, ndim=2)
    if m < 1:
        raise ValueError(f"m must be >= 1; got {m}")
    if m >= points.shape[0]:
        return points.clone()
    first = int(torch.randint(points.shape[0], (1,), generator=generator))
    chosen = [first]
    distance = (points - points[first]).norm(dim=-1)
    for _ in range(m - 1):
        nxt = int(distance.argmax())
        chosen.append(nxt)
        distance = torch.minimum(distance, (points - points[nxt]).norm(dim=-1))
    return points[chosen]


class GPReward(IOCReward):
    """``r(x_t, u_t) = k(z_t, Z) K^-1 y + chi(u_t)``: the GP reward of GPIRL on the reward inputs.

    Levine and Koltun 2012, section 6 ("nonlinear variant"), with the GP of Levine et al. 2011:
    inducing inputs ``Z`` (``M x d_z``) with learned values ``y`` (learned whitened, ``y = L v`` with
    ``K = L L^T``, which leaves the optimum where it is and conditions L-BFGS far better), an ARD squared-exponential
    kernel ``beta exp(-1/2 (z - z')^T Lambda (z - z'))`` whose off-diagonal entries in ``K`` are
    damped by ``exp(-1/2 noise tr(Lambda))`` (the small fixed noise term of GPIRL), and the log
    prior ``-1/2 y^T K^-1 y / value_std^2 - 1/2 log|K| - correlation_weight/2 ||K^-1||_F^2 -
    sum_i log(ard_weight lambda_i + 1)`` (the GP term, GPIRL's penalty against high partial
    correlation between inducing points, off by default, and the sparsity prior on the inverse
    squared lengthscales ``lambda_i``).

    The GP term is tightened by ``value_std`` because nothing else bounds the reward where the
    examples leave it free: ``1/2 log|-H|`` rewards curvature wherever an example rests (a
    locally optimal path stopped on the plane's flat ground), and at ``value_std = 1`` the fit
    grows spurious peaks there. ``value_std = 0.1`` leaves the plane's true reward (values up to
    0.375 in units of its control cost) within four standard deviations; the earlier 0.03 put
    it at twelve, and the fit shrank every bump. GPIRL's ``||K^-1||_F^2`` grows with the number
    and density of the inducing inputs: with 64 on the plane it held the lengthscales at
    0.6-0.85 against the reward's own 1.0 (moving them there cost hundreds of nats), so the
    reward could not reach from the examples to the pits they feel from two widths away; off,
    they come out at 1.1-1.6. The measurements are in the README ("Continuous inverse
    optimal control"). (Putting the GP term on the unnormalised ``s* y`` instead is the same
    with ``value_std = 1 / s*``, which collapses the reward.)

    The kernel and the last two prior terms are GPIRL's (:class:`rewardgp.models.kernels.GPIRLKernel`,
    over :func:`rewardgp.models.squared_exponential`); its raw (unconstrained) parameters are
    learned through ``functional_call``. The reward reads the GP mean with the undamped
    covariance ``k(z, Z)`` (GPIRL damps it too, which rescales the reward by a factor that
    depends on ``Lambda``).

    The likelihood needs the reward's first and second derivatives in ``z``; they are taken
    from the squared exponential's closed form on the module's kernel values
    (:meth:`state_derivatives`), which is exact and cheap where triple backward through
    GPyTorch's batched distance would be neither.

    Args:
        inducing: ``M x d_z`` inducing inputs.
        control_features: See :class:`IOCReward`.
        control_dim: ``d_u``.
        kernel: A GPyTorch ``ScaleKernel`` over an RBF kernel with ``d_z`` ARD lengthscales (the
            squared exponential of :class:`~rewardgp.models.kernels.GPIRLKernel`); by default
            ``squared_exponential(d_z, ard=True, lengthscale=...)``.
        lengthscale: The initial lengthscale (in reward-input units).
        outputscale: The initial ``beta``.
        noise: The damping ``noise`` (``2 sigma^2`` in GPIRL's notation).
        ard_weight: The weight inside the sparsity prior.
        init_scale: The initial whitened values are uniform on ``[0, init_scale]`` (0: a flat
            reward, where every ``-H`` is positive definite).
        value_std: The prior standard deviation of the values ``y``, relative to ``sqrt(beta)``
            and in units of the control cost (see above).
        learn_outputscale: Learn ``beta`` too. Off by default: the reward's amplitude against the
            control cost is already free through ``y``, and the penalty on ``K^-1`` rewards a
            larger ``beta`` without end; learned, it kept growing with the iterations and the
            learned reward overfitted the examples (on the plane, 16 examples: relative test
            loss 0.47 after 1500 iterations against 0.07 with ``beta`` fixed).
        correlation_weight: The weight of GPIRL's ``||K^-1||_F^2`` penalty (0: off, see above;
            1: GPIRL's).
    """

    def __init__(
        self,
        inducing: Tensor,
        control_features: Callable[[Tensor], Tensor],
        *,
        control_dim: int,
        kernel: ScaleKernel | None = None,
        lengthscale: float = 1.0,
        lengthscale_lower: float = 1e-3,
        outputscale: float = 1.0,
        noise: float = 1e-2,
        ard_weight: float = 0.1,
        init_scale: float = 0.0,
        value_std: float = 0.1,
        learn_outputscale: bool = False,
        correlation_weight: float = 0.0,
    ) -> None:
        inducing = as_tensor("inducing", inducing, ndim=2)
        check_finite("inducing", inducing)
        if not value_std > 0:
            raise ValueError(f"value_std must be positive; got {value_std}")
        super().__init__(control_features, control_dim=control_dim, dtype=inducing.dtype)
        if kernel is None:
            kernel = squared_exponential(
                inducing.shape[-1], ard=True, lengthscale=lengthscale, lengthscale_lower=lengthscale_lower
            )
            kernel.outputscale = torch.as_tensor(outputscale)
        self.kernel = GPIRLKernel(
            inducing.shape[-1], squared_exponential=kernel, noise=noise, ard_weight=ard_weight
        ).to(dtype=inducing.dtype, device=inducing.device)
        self.inducing = inducing
        self.init_scale = init_scale
        self.value_std = value_std
        self.learn_outputscale = learn_outputscale
        if not correlation_weight >= 0:
            raise ValueError(f"correlation_weight must be >= 0; got {correlation_weight}")
        self.correlation_weight = float(correlation_weight)

    @classmethod
    def for_task(
        cls,
        task: FeaturedTask,
        demos: Trajectories,
        *,
        num_inducing: int = 64,
        generator: torch.Generator | None = None,
        **kwargs: object,
    ) -> GPReward:
        """Inducing inputs spread over the demonstrated and the possible reward inputs, control
        features from the task.

        As GPIRL takes the demonstrated states plus random ones, the candidates are every
        demonstrated reward input and ``4 M`` random ones (``task.sample_reward_inputs``);
        :func:`farthest_points` keeps ``M`` of them that cover both evenly. (All demonstrated
        inputs would put inducing points a control step apart, where the penalty on partial
        correlation forces the lengthscale below the reward's own; only demonstrated inputs
        would leave the rest of the space without any.)
        """
        with torch.no_grad():
            z = task.reward_inputs(task.rollout(demos.starts, demos.controls)).reshape(-1, task.input_dim)
            extra = task.sample_reward_inputs(4 * num_inducing, generator=generator)
        candidates = torch.cat([z, extra.to(z)])
        inducing = farthest_points(candidates, num_inducing, generator=generator)
        return cls(inducing, task.control_features, control_dim=task.control_dim, **kwargs)  # type: ignore[arg-type]

    def initial_params(self, *, generator: torch.Generator | None = None) -> dict[str, Tensor]:
        M = self.inducing.shape[0]
        v = torch.rand(M, generator=generator, dtype=self.dtype).to(self.inducing.device) * self.init_scale
        params = {
            "whitened": v,
            "raw_lengthscale": self.kernel.squared_exponential.base_kernel.raw_lengthscale.detach().clone(),
            **{k: v.to(self.inducing.device) for k, v in self._control_init().items()},
        }
        if self.learn_outputscale:
            params["raw_outputscale"] = self.kernel.squared_exponential.raw_outputscale.detach().clone()
        return params

    def _raw(self, params: dict[str, Tensor]) -> dict[str, Tensor]:
        """The kernel's raw hyperparameters at ``params`` (the fixed outputscale unless learned)."""
        se = self.kernel.squared_exponential
        raw_outputscale = params["raw_outputscale"] if "raw_outputscale" in params else se.raw_outputscale.detach()
        return {"raw_lengthscale": params["raw_lengthscale"], "raw_outputscale": raw_outputscale}

    def hyperparameters(self, params: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """``(lengthscale d_z, outputscale)`` at ``params``, through the kernel's constraints."""
        return self.kernel.hyperparameters(self._raw(params))

    def _kuu(self, params: dict[str, Tensor]) -> Tensor:
        return self.kernel.inducing_covariance(self.inducing, self._raw(params))

    def _alpha(self, params: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """``alpha = K^-1 y = L^-T v`` and the Cholesky factor ``L`` of ``K``."""
        L = torch.linalg.cholesky(self._kuu(params))
        v = params["whitened"].unsqueeze(-1)
        alpha = torch.linalg.solve_triangular(L.transpose(-1, -2), v, upper=True).squeeze(-1)
        return alpha, L

    def values(self, params: dict[str, Tensor]) -> Tensor:
        """The reward's values ``y = L v`` at the inducing inputs, ``M``."""
        _, L = self._alpha(params)
        return (L @ params["whitened"].unsqueeze(-1)).squeeze(-1)

    def factor(self, params: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """``(alpha, L)``, shared by :meth:`state_derivatives` and :meth:`log_prior` in one evaluation."""
        return self._alpha(params)

    def cross_covariance(self, params: dict[str, Tensor], z: Tensor) -> Tensor:
        """``k(z, Z)``: ``... x d_z`` -> ``... x M``."""
        k = self.kernel.covariance(z.reshape(-1, z.shape[-1]), self.inducing, self._raw(params))
        return k.reshape(*z.shape[:-1], self.inducing.shape[0])

    def state_reward(self, params: dict[str, Tensor], z: Tensor) -> Tensor:
        alpha, _ = self._alpha(params)
        return self.cross_covariance(params, z) @ alpha

    def prepare(self, z: Tensor) -> Tensor:
        """The differences ``z - Z_m``, ``... x M x d_z``, for the closed-form derivatives."""
        return z.unsqueeze(-2) - self.inducing

    def state_derivatives(
        self, params: dict[str, Tensor], z: Tensor, prepared: object | None = None, factor: object | None = None
    ) -> tuple[Tensor, Tensor]:
        """The GP mean's derivatives from the squared exponential's closed form.

        With ``a_m = alpha_m k(z, Z_m)`` and ``e_m = Lambda (z - Z_m)``:
        ``dpsi/dz = -sum_m a_m e_m`` and ``d^2 psi/dz^2 = sum_m a_m (e_m e_m^T - Lambda)``.
        The kernel values come from the GPyTorch module; the differences are exact, so the
        Hessian stays right where ``z`` coincides with an inducing input (where GPyTorch's own
        squared distance, clamped at zero, would lose it under double backward).
        """
        diff = prepared if prepared is not None else self.prepare(z)
        alpha, _ = factor if factor is not None else self._alpha(params)  # type: ignore[misc]
        lam = self.kernel.inverse_widths(self._raw(params))
        a = self.cross_covariance(params, z) * alpha  # ... x M
        e = diff * lam  # ... x M x d_z
        ae = a.unsqueeze(-1) * e
        gz = -ae.sum(-2)
        hz = ae.transpose(-1, -2) @ e - a.sum(-1)[..., None, None] * torch.diag(lam)
        return gz, hz

    def fixed(self, params: dict[str, Tensor]) -> StageReward:
        # Factor K once for every evaluation of the fixed reward.
        with torch.no_grad():
            alpha, _ = self._alpha(params)
        fixed = {k: v.detach() for k, v in params.items()}
        return StageReward(lambda z: self.cross_covariance(fixed, z) @ alpha, lambda u: self.control_reward(fixed, u))

    def log_prior(self, params: dict[str, Tensor], factor: object | None = None) -> Tensor:
        _, L = factor if factor is not None else self._alpha(params)  # type: ignore[misc]
        v = params["whitened"]
        K_inv = torch.cholesky_inverse(L)
        half_log_det = torch.log(torch.diagonal(L)).sum()
        # y^T K^-1 y = v^T v in the whitened coordinates.
        gp = -0.5 * (v * v).sum() / self.value_std**2 - half_log_det
        raw = self._raw(params)
        if self.correlation_weight == 1.0:
            return gp + self.kernel.log_prior(K_inv, raw)
        sparsity = -torch.log1p(self.kernel.ard_weight * self.kernel.inverse_widths(raw)).sum()
        return gp - 0.5 * self.correlation_weight * (K_inv * K_inv).sum() + sparsity
