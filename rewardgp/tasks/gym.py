"""Any gymnasium environment as a contextual episodic task (issue 15).

:class:`GymTask` turns a `gymnasium <https://gymnasium.farama.org>`_ environment with a
continuous (``Box``) action space into an :class:`~rewardgp.tasks.base.EpisodicTask`: the
upper-level policy chooses the parameters ``omega`` of a low-level policy, an episode of at
most ``horizon`` steps is run with them, and a function of the episode gives its outcome
features. Physics and rendering are the environment's own.

Low-level policies (``policy=``):

* ``"primitive"``: a movement primitive over the action space, open loop:
  ``a_j(t) = centre_j + half_range_j * sum_k w_jk psi_k(t)``, ``K`` normalised Gaussian basis
  functions of the step index with centres evenly spaced over the episode and widths equal to
  the spacing (the basis of :class:`~rewardgp.tasks.pendulum.PendulumTask`); the parameters are
  the ``A x K`` weights ``w`` (in units of the action space's half range), row by row.
* ``"linear"``: linear feedback on the observation, ``a = centre + half_range * (b + M o_t)``;
  the parameters are the ``A x (1 + O)`` matrix ``[b, M]``, row by row.

Either way the action is clipped to the action space's bounds before it is applied (the
recorded action is the applied one).

Contexts: a context is what differs between episodes. Column 0 is the seed of
``env.reset(seed=...)``, an integer in ``[0, 2**24)`` (exact in float32 too), which fixes the
initial state; the other columns are values read from the initial observation by the
``context`` function, already on a unit scale: ``phi(s) = (1, context values)``. Without one
(the default for an environment not listed below) ``phi(s) = (1,)`` and the policy is the same
in every episode, the reset's randomness being noise it must be robust to.

Raw outcomes (:meth:`GymTask.raw_outcomes`, ``n x L x (O + 1)``): the observation sequence
over the horizon (the last observation held after an episode's end) and whether the episode
was still running (1, else 0), at ``L`` times evenly spaced from the reset to the horizon.

The hidden true reward (the programmed expert's, and the oracle's) is the environment's
return: the sum of the rewards of the episode's steps.

Defaults for known environments (:data:`ENV_DEFAULTS`, keyed by the environment's name without
its version; ``effort`` is always the mean over steps of ``||(a - centre) / half_range||^2 / A``,
in ``[0, 1]``):

* ``Reacher`` (v5, 50 steps): primitive; context the target's position ``/ 0.2``; outcomes
  the fingertip-target distance at the end and averaged over the steps (m), and the effort.
  Its return (v5's default weights) is ``-T * (mean_distance + 2 * effort)``, linear in the outcomes.
* ``Pusher`` (v5, 100 steps): primitive; context the object's initial position (scaled to
  ``[-1, 1]``); outcomes the object-goal distance at the end and averaged, the averaged
  fingertip-object distance, and the effort.
* ``InvertedPendulum`` (v5): linear feedback (an open-loop primitive cannot balance it); no
  context (its reset noise is +-0.01); outcomes the fraction of the horizon with the pole
  within 0.2 rad of upright (its return divided by the horizon), the mean cart offset (m) and
  the effort.
* Any other: primitive, no context; outcomes the final observation, the effort and the
  fraction of the horizon the episode lasted.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from rewardgp._checks import as_int, as_real, as_tensor, check_finite, check_same_length
from rewardgp._registry import Registry
from rewardgp.tasks.base import EpisodicTask, Rollouts
from rewardgp.tasks.raw import RAW_SAMPLES, resample

#: Reset seeds are drawn from ``[0, SEED_LIMIT)``: every such integer is exact in float32.
SEED_LIMIT = 2**24
POLICIES = ("primitive", "linear")


@dataclass(frozen=True)
class Episode:
    """One executed episode of ``T <= horizon`` steps, what an outcome-feature function sees.

    Attributes:
        observations: ``(T + 1) x O`` observations, the reset's first (float64).
        actions: ``T x A`` applied actions, clipped to the action space (float64).
        rewards: ``T`` rewards of the steps (float64).
        horizon: The task's horizon (``T < horizon``: the episode terminated or was truncated).
        action_low: ``A`` lower bounds of the action space.
        action_high: ``A`` upper bounds of the action space.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    horizon: int
    action_low: np.ndarray
    action_high: np.ndarray

    @property
    def steps(self) -> int:
        """``T``, the number of steps taken."""
        return self.actions.shape[0]

    @property
    def effort(self) -> float:
        """The mean over steps of ``||(a - centre) / half_range||^2 / A``, in ``[0, 1]``."""
        centre, half = (self.action_high + self.action_low) / 2, (self.action_high - self.action_low) / 2
        scaled = (self.actions - centre) / half
        return float(np.mean(np.sum(scaled**2, axis=1)) / scaled.shape[1]) if self.steps else 0.0


@dataclass(frozen=True)
class EnvDefaults:
    """What :class:`GymTask` uses for an environment when its arguments leave it open.

    Attributes:
        outcome_features: ``episode -> d`` outcome features.
        outcome_names: The ``d`` names.
        policy: ``"primitive"`` or ``"linear"``.
        context: ``initial observation -> c`` context values on a unit scale, or ``None``.
        context_names: The ``c`` names.
        initial_std: The initial upper-level policy's standard deviation of each parameter.
    """

    outcome_features: Callable[[Episode], Any]
    outcome_names: tuple[str, ...]
    policy: str = "primitive"
    context: Callable[[np.ndarray], Any] | None = None
    context_names: tuple[str, ...] = ()
    initial_std: float = 0.5


#: Defaults by environment name without version (``gymnasium.spec(env_id).name``, e.g. ``Reacher``);
#: register your own with ``ENV_DEFAULTS.register("MyEnv")(EnvDefaults(...))``.
ENV_DEFAULTS: Registry[EnvDefaults] = Registry("gymnasium environment default")


def _distances(points: np.ndarray) -> np.ndarray:
    return np.linalg.norm(points, axis=-1)


def _reacher_outcomes(episode: Episode) -> list[float]:
    # observation[8:10] is fingertip - target in the plane (v5 drops the z difference, always 0)
    d = _distances(episode.observations[1:, 8:10])
    return [float(d[-1]), float(d.mean()), episode.effort]


def _pusher_outcomes(episode: Episode) -> list[float]:
    # observation[14:17] fingertip, [17:20] object, [20:23] goal (world frame)
    o = episode.observations[1:]
    to_goal, to_tip = _distances(o[:, 17:20] - o[:, 20:23]), _distances(o[:, 17:20] - o[:, 14:17])
    return [float(to_goal[-1]), float(to_goal.mean()), float(to_tip.mean()), episode.effort]


def _inverted_pendulum_outcomes(episode: Episode) -> list[float]:
    # observation = (cart position, pole angle, their velocities); a step's reward is 1 while
    # the pole stays within 0.2 rad (the environment's termination test)
    o = episode.observations[1:]
    up = np.isfinite(o).all(axis=1) & (np.abs(o[:, 1]) <= 0.2)
    return [float(up.sum()) / episode.horizon, float(np.abs(o[:, 0]).mean()), episode.effort]


def generic_outcomes(episode: Episode) -> list[float]:
    """The default outcomes of an environment without defaults: the final observation, the
    effort and the fraction of the horizon the episode lasted (``O + 2`` values)."""
    return [*episode.observations[-1].tolist(), episode.effort, episode.steps / episode.horizon]


ENV_DEFAULTS.register("Reacher", help="fingertip-target distance (final, mean), effort; context: the target")(
    EnvDefaults(
        outcome_features=_reacher_outcomes,
        outcome_names=("final_distance", "mean_distance", "effort"),
        context=lambda o: o[4:6] / 0.2,
        context_names=("target_x", "target_y"),
    )
)
ENV_DEFAULTS.register("Pusher", help="object-goal distance (final, mean), fingertip-object distance, effort")(
    EnvDefaults(
        outcome_features=_pusher_outcomes,
        outcome_names=("final_object_goal", "mean_object_goal", "mean_tip_object", "effort"),
        context=lambda o: (o[17:19] - np.array([0.45, -0.2])) / np.array([0.2, 0.15]),
        context_names=("object_x", "object_y"),
    )
)
ENV_DEFAULTS.register("InvertedPendulum", help="fraction upright, cart offset, effort; linear feedback")(
    EnvDefaults(
        outcome_features=_inverted_pendulum_outcomes,
        outcome_names=("upright_fraction", "cart_offset", "effort"),
        policy="linear",
        initial_std=1.0,
    )
)


def check_env_id(env_id: str) -> None:
    """Raise a one-line ``ValueError`` unless gymnasium knows ``env_id`` (and is installed)."""
    try:
        import gymnasium
    except ImportError:
        raise ValueError("gymnasium environments need gymnasium: pip install 'rewardgp[gym]'") from None
    if not isinstance(env_id, str) or not env_id:
        raise ValueError(f"env_id must be a gymnasium environment id such as 'Reacher-v5'; got {env_id!r}")
    try:
        gymnasium.spec(env_id)
    except gymnasium.error.Error as err:
        raise ValueError(f"env_id={env_id!r}: {err}") from None


class GymTask(EpisodicTask):
    """A gymnasium environment as a contextual episodic task (module docstring).

    Args:
        env: A gymnasium id (``"Reacher-v5"``, made by ``gymnasium.make``) or a callable
            ``make_env(**kwargs) -> gymnasium.Env`` (called with ``env_options``, and with
            ``render_mode="rgb_array"`` too for :meth:`render`).
        policy: ``"primitive"`` or ``"linear"`` (``None``: the environment's default, else primitive).
        num_basis: ``K``, basis functions per action dimension of the primitive.
        horizon: Steps per episode at most (``None``: the environment's ``max_episode_steps``);
            a gymnasium id is made with ``max_episode_steps=horizon``.
        outcome_features: ``episode -> d`` numbers (:class:`Episode`); ``None``: the
            environment's defaults (:data:`ENV_DEFAULTS`) or :func:`generic_outcomes`.
        outcome_names: The ``d`` names (``None``: the defaults' names, or ``o0 ...`` for your
            own function, whose ``d`` is then found by running one episode).
        context: ``initial observation -> c`` context values on a unit scale (observations
            are flattened to ``O`` numbers), or ``None`` for the environment's default (none
            for an environment without defaults).
        context_names: The ``c`` names of the context values.
        initial_std: The initial upper-level policy's standard deviation of each parameter
            (``None``: the environment's default, else 0.5).
        num_envs: Episodes run side by side in a ``gymnasium.vector.SyncVectorEnv`` (one
            process; batching spreads the per-step Python work, and 10 divides the loop's
            default 30 rollouts and 100 evaluation rollouts); any number gives the same rollouts.
        env_options: Keyword arguments of ``gymnasium.make`` (or of ``make_env``).
        dtype: dtype of everything the task returns.
        device: device of everything the task returns (the simulation runs on the CPU).

    Raises:
        ValueError: An action space that is not a bounded ``Box``, an observation space that
            is not a ``Box``, an unknown policy, or an outcome function that does not give a
            finite vector.
    """

    def __init__(
        self,
        env: str | Callable[..., Any],
        *,
        policy: str | None = None,
        num_basis: int = 5,
        horizon: int | None = None,
        outcome_features: Callable[[Episode], Any] | None = None,
        outcome_names: Sequence[str] | None = None,
        context: Callable[[np.ndarray], Any] | None = None,
        context_names: Sequence[str] | None = None,
        initial_std: float | None = None,
        num_envs: int = 10,
        env_options: Mapping[str, Any] | None = None,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ):
        import gymnasium

        if not (isinstance(env, str) or callable(env)):
            raise ValueError(f"env must be a gymnasium id or a callable making the environment; got {env!r}")
        if isinstance(env, str):
            check_env_id(env)
        self.env = env
        self.env_options = dict(env_options or {})
        self.num_basis = as_int("num_basis", num_basis, minimum=1)
        self.num_envs = as_int("num_envs", num_envs, minimum=1)
        self.dtype = dtype
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.horizon: int | None = None  # the probe is made with the environment's own time limit

        probe = self._make()
        try:
            spec = probe.spec
            self.env_name = spec.name if spec is not None else type(probe.unwrapped).__name__
            self._is_mujoco = _is_mujoco(probe)
            action_space, observation_space = probe.action_space, probe.observation_space
            default_horizon = spec.max_episode_steps if spec is not None else None
        finally:
            probe.close()
        if not isinstance(action_space, gymnasium.spaces.Box) or not (
            np.isfinite(action_space.low).all() and np.isfinite(action_space.high).all()
        ):
            raise ValueError(f"GymTask needs a bounded continuous (Box) action space; got {action_space}")
        if not isinstance(observation_space, gymnasium.spaces.Box):
            raise ValueError(f"GymTask needs a Box observation space; got {observation_space}")
        self.action_space = action_space
        self.action_dim = int(np.prod(action_space.shape))
        self.observation_dim = int(np.prod(observation_space.shape))
        self._low = action_space.low.reshape(-1).astype(np.float64)
        self._high = action_space.high.reshape(-1).astype(np.float64)
        self._centre, self._half = (self._high + self._low) / 2, (self._high - self._low) / 2

        if horizon is None and default_horizon is None:
            raise ValueError(f"horizon must be given: {self.env_name} has no max_episode_steps")
        self.horizon = as_int("horizon", default_horizon if horizon is None else horizon, minimum=1)

        defaults = ENV_DEFAULTS.get(self.env_name) if self.env_name in ENV_DEFAULTS else None
        policy = policy if policy is not None else (defaults.policy if defaults is not None else "primitive")
        if policy not in POLICIES:
            raise ValueError(f"policy must be one of {POLICIES}; got {policy!r}")
        self.policy = policy
        if policy == "primitive" and self.horizon < self.num_basis:
            raise ValueError(f"horizon ({self.horizon}) must be at least num_basis ({self.num_basis})")
        per_action = self.num_basis if policy == "primitive" else 1 + self.observation_dim
        self.parameter_dim = self.action_dim * per_action
        std = initial_std if initial_std is not None else (defaults.initial_std if defaults is not None else 0.5)
        self.initial_std = as_real("initial_std", std, minimum=0.0, exclusive_minimum=True)
        self._basis = _normalised_basis(self.horizon, self.num_basis)

        if outcome_features is not None:
            self._outcome_fn = outcome_features
            names = None if outcome_names is None else tuple(outcome_names)
        elif defaults is not None:
            self._outcome_fn, names = defaults.outcome_features, defaults.outcome_names
        else:
            self._outcome_fn = generic_outcomes
            names = (*(f"final_obs{i}" for i in range(self.observation_dim)), "effort", "duration")
        if context is not None:
            self._context_fn = context
            self._context_names = tuple(context_names) if context_names is not None else None
        elif defaults is not None:
            self._context_fn, self._context_names = defaults.context, defaults.context_names
        else:
            self._context_fn, self._context_names = None, ()

        self._envs = gymnasium.vector.SyncVectorEnv([self._make for _ in range(self.num_envs)])
        self._context_dim = self._probe_context_dim()
        self.context_dim = 1 + self._context_dim
        self._outcome_names: tuple[str, ...] | None = None if names is None else tuple(names)
        if self._outcome_names is None:
            self._outcome_names = tuple(f"o{i}" for i in range(self._probe_outcome_dim()))
        self.outcome_dim = len(self._outcome_names)

    def __repr__(self) -> str:
        source = self.env if isinstance(self.env, str) else getattr(self.env, "__name__", repr(self.env))
        return (
            f"GymTask({source!r}, policy={self.policy!r}, horizon={self.horizon}, "
            f"parameters={self.parameter_dim}, contexts={self.context_dim}, outcomes={self.outcome_names})"
        )

    @property
    def outcome_names(self) -> tuple[str, ...]:
        return self._outcome_names

    @property
    def context_names(self) -> tuple[str, ...]:
        """``c`` names: ``seed`` and the context values'."""
        names = self._context_names or tuple(f"context{i}" for i in range(self._context_dim))
        return ("seed", *names)

    def close(self) -> None:
        """Close the environments."""
        self._envs.close()

    # ------------------------------------------------------------------ environments

    def _make(self, **kwargs: Any) -> Any:
        """A new environment (``kwargs`` on top of ``env_options``)."""
        import gymnasium

        options = {**self.env_options, **kwargs}
        if isinstance(self.env, str):
            if self.horizon is not None:
                options.setdefault("max_episode_steps", self.horizon)
            return gymnasium.make(self.env, **options)
        made = self.env(**options)
        if not isinstance(made, gymnasium.Env):
            raise ValueError(f"env() must return a gymnasium.Env; got {type(made).__name__}")
        return made

    def _reset(self, seeds: Sequence[int]) -> np.ndarray:
        """Reset the first ``len(seeds) <= num_envs`` environments: ``num_envs x O`` observations."""
        padded = [int(s) for s in seeds] + [int(seeds[-1])] * (self.num_envs - len(seeds))
        observations, _ = self._envs.reset(seed=padded)
        return np.asarray(observations, dtype=np.float64).reshape(self.num_envs, -1)

    def _probe_context_dim(self) -> int:
        if self._context_fn is None:
            return 0
        values = self._context_values(self._reset([0])[0])
        if self._context_names is not None and len(self._context_names) != values.size:
            raise ValueError(f"context gives {values.size} values but context_names has {len(self._context_names)}")
        return values.size

    def _context_values(self, observation: np.ndarray) -> np.ndarray:
        values = np.asarray(self._context_fn(observation), dtype=np.float64).reshape(-1)
        if not np.isfinite(values).all():
            raise ValueError(f"context(observation) must give finite numbers; got {values}")
        return values

    def _probe_outcome_dim(self) -> int:
        """``d`` of a user's outcome function: one episode with zero parameters."""
        contexts = torch.zeros(1, self.context_dim, dtype=torch.float64)
        if self._context_dim:
            contexts[0, 1:] = torch.as_tensor(self._context_values(self._reset([0])[0]))
        paths = self._run(np.zeros(1, dtype=np.int64), np.zeros((1, self.parameter_dim)))
        return self._outcomes(paths).shape[1]

    # ------------------------------------------------------------------ contexts and policy

    def sample_contexts(self, n: int, *, generator: torch.Generator) -> Tensor:
        """``n x c`` contexts: reset seeds drawn from ``generator``, then the context values
        of the initial observation each seed gives."""
        n = as_int("n", n, minimum=0)
        seeds = torch.randint(0, SEED_LIMIT, (n,), generator=generator)
        contexts = torch.zeros(n, self.context_dim, dtype=torch.float64)
        contexts[:, 0] = seeds.double()
        if self._context_dim:
            for start in range(0, n, self.num_envs):
                chunk = seeds[start : start + self.num_envs].tolist()
                observations = self._reset(chunk)
                for i in range(len(chunk)):
                    contexts[start + i, 1:] = torch.as_tensor(self._context_values(observations[i]))
        return contexts.to(dtype=self.dtype, device=self.device)

    def context_features(self, contexts: Tensor) -> Tensor:
        """``n x c`` features ``(1, context values)``: the seed column replaced by the constant."""
        contexts = self._check_contexts(contexts)
        return torch.cat([torch.ones_like(contexts[:, :1]), contexts[:, 1:]], dim=-1)

    def _check_contexts(self, contexts: Tensor) -> Tensor:
        contexts = as_tensor("contexts", contexts, ndim=2)
        if contexts.shape[1] != self.context_dim:
            raise ValueError(
                f"contexts must have shape n x {self.context_dim} ({', '.join(self.context_names)}); "
                f"got {tuple(contexts.shape)}"
            )
        check_finite("contexts", contexts)
        seeds = contexts[:, 0]
        bad = (seeds != seeds.round()) | (seeds < 0) | (seeds >= SEED_LIMIT)
        if bad.any():
            i = int(bad.nonzero()[0, 0])
            raise ValueError(
                f"contexts[:, 0] must be reset seeds, integers in [0, 2**24); got {float(seeds[i])} at {i}"
            )
        return contexts

    def initial_policy(self) -> tuple[Tensor, Tensor]:
        """``(W0, Sigma0)``: zero mean weights (``p x c``: the centre action, or no feedback),
        ``initial_std^2 * I``."""
        W0 = torch.zeros(self.parameter_dim, self.context_dim, dtype=self.dtype, device=self.device)
        Sigma0 = self.initial_std**2 * torch.eye(self.parameter_dim, dtype=self.dtype, device=self.device)
        return W0, Sigma0

    # ------------------------------------------------------------------ execution

    def execute(self, contexts: Tensor, parameters: Tensor) -> Rollouts:
        """Run one episode per context with ``n x p`` policy parameters (deterministic, batched).

        Not differentiable (the environment is not); the outputs are detached.

        Returns:
            :class:`Rollouts` with ``n x d`` outcomes and ``paths`` ``n x (horizon + 1) x (O + A + 2)``:
            at each time ``t`` the observation, the action applied from it, the step's reward
            (both 0 from the episode's end on) and 1 while the observation is part of the
            episode, else 0 (the last observation is repeated after the end); see :meth:`episode`.

        Raises:
            ValueError: Contexts whose values are not those their seed's reset gives.
        """
        contexts = self._check_contexts(contexts)
        parameters = as_tensor("parameters", parameters, ndim=2)
        if parameters.shape[1] != self.parameter_dim:
            raise ValueError(f"parameters must have shape n x {self.parameter_dim}; got {tuple(parameters.shape)}")
        check_same_length("contexts", contexts, "parameters", parameters)
        check_finite("parameters", parameters)
        seeds = contexts[:, 0].detach().cpu().double().numpy().astype(np.int64)
        paths = self._run(seeds, parameters.detach().cpu().double().numpy())
        if self._context_dim:
            read = np.stack([self._context_values(o) for o in paths[:, 0, : self.observation_dim]])
            given = contexts[:, 1:].detach().cpu().double().numpy()
            tolerance = 1e-6 if contexts.dtype == torch.float64 else 1e-4
            wrong = ~np.isclose(read, given, rtol=tolerance, atol=tolerance).all(axis=1)
            if wrong.any():
                i = int(np.flatnonzero(wrong)[0])
                raise ValueError(
                    f"contexts[{i}] has context values {given[i].tolist()} but reset(seed={seeds[i]}) gives "
                    f"{read[i].tolist()}; draw contexts with sample_contexts"
                )
        as_t = dict(dtype=parameters.dtype, device=parameters.device)
        return Rollouts(
            contexts=contexts.detach(),
            parameters=parameters.detach(),
            outcomes=torch.as_tensor(self._outcomes(paths)).to(**as_t),
            paths=torch.as_tensor(paths).to(**as_t),
        )

    def actions_of_primitive(self, weights: np.ndarray) -> np.ndarray:
        """``n x horizon x A`` actions of ``n x p`` primitive weights, clipped (float64).

        Summed basis by basis in a fixed order rather than by a matrix product, whose rounding
        depends on the batch size: a rollout's actions are then the same in any batch.
        """
        w = weights.reshape(weights.shape[0], self.action_dim, self.num_basis)
        raw = np.zeros((w.shape[0], self.horizon, self.action_dim))
        for k in range(self.num_basis):
            raw = raw + w[:, None, :, k] * self._basis[None, :, k, None]
        return np.clip(self._centre + self._half * raw, self._low, self._high)

    def _linear_actions(self, gains: np.ndarray, observations: np.ndarray) -> np.ndarray:
        """``m x A`` clipped actions of ``m x A x (1 + O)`` gains at ``m x O`` observations
        (summed term by term in a fixed order, as :meth:`actions_of_primitive`)."""
        raw = gains[:, :, 0].copy()
        for j in range(self.observation_dim):
            raw = raw + gains[:, :, 1 + j] * observations[:, None, j]
        return np.clip(self._centre + self._half * raw, self._low, self._high)

    def _run(self, seeds: np.ndarray, parameters: np.ndarray) -> np.ndarray:
        """Episodes of ``n`` seeds and ``n x p`` parameters: ``n x (horizon + 1) x (O + A + 2)`` paths."""
        n, O, A, H, B = seeds.shape[0], self.observation_dim, self.action_dim, self.horizon, self.num_envs
        paths = np.zeros((n, H + 1, O + A + 2))
        if self.policy == "primitive":
            planned = self.actions_of_primitive(parameters)
        else:
            gains = parameters.reshape(n, A, 1 + O)
        dtype = self.action_space.dtype
        for start in range(0, n, B):
            rows = np.arange(start, min(n, start + B))
            m = rows.size
            observations = self._reset(seeds[rows].tolist())[:m]
            alive = np.ones(m, dtype=bool)
            paths[rows, 0, :O] = observations
            paths[rows, 0, -1] = 1.0
            for t in range(H):
                if self.policy == "primitive":
                    actions = planned[rows, t]
                else:
                    actions = self._linear_actions(gains[rows], observations)
                # applied as the action space's dtype, and recorded so (replays are exact)
                applied = actions.astype(dtype)
                padded = np.concatenate([applied, np.repeat(applied[-1:], B - m, axis=0)])
                stepped, rewards, terminated, truncated, _ = self._envs.step(
                    padded.reshape(B, *self.action_space.shape)
                )
                observations = np.asarray(stepped, dtype=np.float64).reshape(B, -1)[:m]
                live = rows[alive]
                paths[live, t, O : O + A] = applied[alive]
                paths[live, t, O + A] = np.asarray(rewards, dtype=np.float64)[:m][alive]
                paths[live, t + 1, :O] = observations[alive]
                paths[live, t + 1, -1] = 1.0
                alive &= ~(np.asarray(terminated)[:m] | np.asarray(truncated)[:m])
                if not alive.any():
                    break
        # after an episode's end its last observation is repeated
        lengths = paths[:, :, -1].sum(axis=1).astype(np.int64)
        for i in np.flatnonzero(lengths < H + 1):
            paths[i, lengths[i] :, :O] = paths[i, lengths[i] - 1, :O]
        return paths

    def _outcomes(self, paths: np.ndarray) -> np.ndarray:
        rows = []
        for i in range(paths.shape[0]):
            values = np.asarray(self._outcome_fn(self._episode_of_path(paths[i])), dtype=np.float64).reshape(-1)
            if rows and values.size != rows[0].size:
                raise ValueError(f"outcome_features gave {values.size} values for episode {i}, {rows[0].size} before")
            if not np.isfinite(values).all():
                raise ValueError(f"outcome_features must give finite numbers; got {values.tolist()} for episode {i}")
            rows.append(values)
        names = self._outcome_names
        if rows and names is not None and rows[0].size != len(names):
            raise ValueError(f"outcome_features gave {rows[0].size} values but there are {len(names)} outcome names")
        return np.stack(rows) if rows else np.zeros((0, len(names or ())))

    def _episode_of_path(self, path: np.ndarray) -> Episode:
        O, A = self.observation_dim, self.action_dim
        T = int(path[:, -1].sum()) - 1
        return Episode(
            observations=path[: T + 1, :O].copy(),
            actions=path[:T, O : O + A].copy(),
            rewards=path[:T, O + A].copy(),
            horizon=self.horizon,
            action_low=self._low,
            action_high=self._high,
        )

    def episode(self, rollouts: Rollouts, index: int = 0) -> Episode:
        """The :class:`Episode` of rollout ``index`` (from its ``paths``)."""
        if rollouts.paths is None:
            raise ValueError("rollouts must carry paths; got paths=None")
        return self._episode_of_path(rollouts[index].paths[0].detach().cpu().double().numpy())

    @property
    def raw_outcome_names(self) -> tuple[str, ...]:
        """``O + 1`` names: ``obs0 ..`` (the flattened observation) and ``alive``."""
        return (*(f"obs{i}" for i in range(self.observation_dim)), "alive")

    def raw_outcomes(self, rollouts: Rollouts, *, samples: int = RAW_SAMPLES) -> Tensor:
        """The observation sequence and the alive flag, ``n x L x (O + 1)``, linearly resampled
        from ``rollouts.paths`` (``horizon + 1`` samples) to ``L = samples`` times from the
        reset to the horizon, the same for every episode whatever its length."""
        O, A = self.observation_dim, self.action_dim
        if rollouts.paths is None or rollouts.paths.shape[1:] != (self.horizon + 1, O + A + 2):
            raise ValueError(
                f"rollouts must carry paths of shape n x {self.horizon + 1} x {O + A + 2}; got none or others"
            )
        return resample(torch.cat([rollouts.paths[..., :O], rollouts.paths[..., -1:]], dim=-1), samples)

    def true_reward(self, rollouts: Rollouts) -> Tensor:
        """``n`` returns: the sum of the environment's rewards over each episode."""
        if rollouts.paths is None:
            raise ValueError("rollouts must carry paths (their rewards) for the true reward; got paths=None")
        return rollouts.paths[:, :, self.observation_dim + self.action_dim].sum(dim=1)

    # ------------------------------------------------------------------ pictures

    def plot(self, rollouts: Rollouts, *, ax: Any = None, max_paths: int = 30, title: str | None = None) -> Any:
        """The cumulative reward over each episode's steps, coloured by its return.

        Returns:
            The matplotlib ``Figure``.
        """
        import matplotlib.pyplot as plt

        if rollouts.paths is None:
            raise ValueError("rollouts must carry paths to be plotted; got paths=None")
        if ax is None:
            fig, ax = plt.subplots(figsize=(6, 4))
        else:
            fig = ax.figure
        shown = rollouts[: max(0, max_paths)]
        rewards = shown.paths[:, :-1, self.observation_dim + self.action_dim].detach().cpu().double()
        cumulative = torch.cumsum(rewards, dim=1).numpy()
        returns = cumulative[:, -1] if len(shown) else np.zeros(0)
        low, high = (returns.min(), returns.max()) if len(shown) else (0.0, 1.0)
        for i in range(len(shown)):
            steps = int(shown.paths[i, :, -1].sum()) - 1
            shade = 0.5 if high == low else (returns[i] - low) / (high - low)
            ax.plot(np.arange(1, steps + 1), cumulative[i, :steps], color=plt.cm.viridis(shade), lw=1, alpha=0.8)
        ax.set_xlabel("step")
        ax.set_ylabel("cumulative reward")
        ax.set_title(title if title is not None else f"{self.env_name}: colour = return (low to high)")
        return fig

    def render(
        self, rollouts: Rollouts, index: int = 0, *, width: int = 240, height: int = 240, every: int = 1
    ) -> np.ndarray:
        """Frames of one episode, replayed in an environment made with ``render_mode="rgb_array"``
        (``MUJOCO_GL=egl`` by default): reset with the rollout's seed, then its recorded actions.

        Args:
            rollouts: Rollouts of this task (with ``paths``).
            index: Which rollout.
            width: Frame width (pixels; passed to gymnasium's MuJoCo environments, others
                render at their own size).
            height: Frame height (pixels, likewise).
            every: A frame every ``every``-th step (the initial state's first).

        Returns:
            ``frames x height x width x 3`` uint8 RGB frames.
        """
        os.environ.setdefault("MUJOCO_GL", "egl")
        if not isinstance(every, int) or every < 1:
            raise ValueError(f"every must be an integer >= 1; got {every!r}")
        episode = self.episode(rollouts, index)
        seed = int(rollouts.contexts[index, 0])
        size = {"width": int(width), "height": int(height)} if self._is_mujoco else {}
        env = self._make(render_mode="rgb_array", **size)
        try:
            observation, _ = env.reset(seed=seed)
            replayed = [np.asarray(observation, dtype=np.float64).reshape(-1)]
            frames = [env.render()]
            for t, action in enumerate(episode.actions):
                observation, *_ = env.step(action.astype(self.action_space.dtype).reshape(self.action_space.shape))
                replayed.append(np.asarray(observation, dtype=np.float64).reshape(-1))
                if (t + 1) % every == 0:
                    frames.append(env.render())
        finally:
            env.close()
        if not np.allclose(np.stack(replayed), episode.observations, rtol=1e-6, atol=1e-6):
            warnings.warn(
                f"{self.env_name} did not replay rollout {index} as recorded: the frames may show another episode",
                RuntimeWarning,
                stacklevel=2,
            )
        return np.stack([np.asarray(f, dtype=np.uint8) for f in frames])


def _normalised_basis(steps: int, basis: int) -> np.ndarray:
    """``steps x K`` normalised Gaussians of the step index, centres evenly over it, width the spacing."""
    t = np.arange(steps, dtype=np.float64)[:, None]
    if basis == 1:
        return np.ones((steps, 1))
    centres = np.linspace(0.0, steps - 1, basis)[None, :]
    width = (steps - 1) / (basis - 1)
    psi = np.exp(-0.5 * ((t - centres) / width) ** 2)
    return psi / psi.sum(axis=1, keepdims=True)


def _is_mujoco(env: Any) -> bool:
    try:
        from gymnasium.envs.mujoco import MujocoEnv
    except ImportError:  # gymnasium without its MuJoCo extra
        return False
    return isinstance(env.unwrapped, MujocoEnv)


__all__ = [
    "ENV_DEFAULTS",
    "POLICIES",
    "SEED_LIMIT",
    "EnvDefaults",
    "Episode",
    "GymTask",
    "check_env_id",
    "generic_outcomes",
]
