"""Ask/tell: the loop of Table I (Daniel et al. 2014) driven one step at a time by code that runs the rollouts.

A robot's own process (a ROS node, a lab script) executes the movements; rewardgp only
proposes them and learns from what comes back:

1. :meth:`AskTellSession.ask` gives a :class:`Batch`: the contexts and the policy's
   parameters to execute.
2. :meth:`AskTellSession.tell` takes their outcome features (and, optionally, a recording of
   each rollout: a GIF or a video file, and joint trajectories).
3. The questions for the person come out (:meth:`AskTellSession.questions`) and their
   answers go in, one question at a time as the lambda rule decides: a rating of one rollout
   (:meth:`AskTellSession.answer`) or, with ``loop.feedback`` ``comparisons`` or ``mixed``,
   which of two rollouts is better (:meth:`AskTellSession.answer_comparison`), or a skip
   (:meth:`AskTellSession.skip`); or a rater answers them all
   (:meth:`AskTellSession.answer_with`: a programmed rater, the terminal, or the web page of
   :meth:`AskTellSession.web_rater`, which shows the recording the robot sent).
4. When the rule asks no more, the REPS update happens by itself and the next batch can be asked.

There is no true reward: nothing is evaluated (evaluate the policy on the robot, e.g. its
mean :meth:`AskTellSession.mean_parameters`). The learner is
:class:`~rewardgp.active.ActiveRewardLearner` itself (its :meth:`~rewardgp.active.ActiveRewardLearner.propose`
and :meth:`~rewardgp.active.ActiveRewardLearner.observe`) over :class:`RemoteTask`, a task
made of the user's dimensions that never executes anything: a session with the same seed
and the same outcomes and answers learns exactly what the loop learns on the task itself.

Questions come one at a time because each answer refits the reward model, which can change
the next nominee: :meth:`~AskTellSession.questions` gives the questions the loop waits on
now (the ``initial_ratings`` rollouts of the first iteration together, or with
``feedback=comparisons`` its initial pairs; in mode ``all`` every rollout of the iteration;
otherwise one), and once they are all answered the loop goes
on to the next question or to the update. Each time it goes on, the iteration's reward update
is run again from the iteration's start, its earlier answers read from the rating store:
exactly what a resumed run does, so a session in one process and a session reopened for
every call learn the same (an iteration of ``k`` questions refits the model ``k (k + 1) / 2``
times instead of ``k``).

The session directory holds everything, and a stopped session (the robot's battery, a lunch
break, a killed process) continues exactly when it is reopened:

- ``experiment.json``: the :class:`AskTellConfig` the session is bound to.
- ``ratings.sqlite``: the rating store: every told rollout, every question and answer,
  committed before the learner uses it.
- ``checkpoint.pt``: the learner after the last policy update and the batch asked since
  (written after every update and every ask): a session stopped between ask and tell
  gives the same batch again.
- ``recordings/``: the told recordings (copies), recorded in the store as the rollouts'
  renderings, where the web rater finds them.

``python -m trainers.asktell SESSION_DIR COMMAND`` puts the session on the command line
(JSON in and out); ``examples/robot_client.py`` drives it from a separate process.
"""

from __future__ import annotations

import copy
import math
import mimetypes
import os
import shutil
import sys
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from rewardgp._checks import as_tensor, check_finite
from rewardgp.active import ActiveConfig, ActiveRewardLearner, IterationStats
from rewardgp.experiments.rundir import SETTINGS, RunDirectory, RunDirectoryError, check_binding, read_binding
from rewardgp.logging import atomic_save, load_checkpoint
from rewardgp.policy import LinearGaussianPolicy
from rewardgp.raters.feedback import ABOUT_EQUAL, COMPARISON_ANSWERS, FIRST_BETTER, SECOND_BETTER, Query
from rewardgp.raters.store import QueryClosedError, RatingStore, StoreMismatchError
from rewardgp.tasks.base import EpisodicTask, Rollouts

if TYPE_CHECKING:
    from rewardgp.raters.web import WebRater

CHECKPOINT = "checkpoint.pt"
STORE = "ratings.sqlite"
RECORDINGS = "recordings"
#: The phases of a session: what it waits for next (:attr:`Status.phase`).
PHASES = ("ask", "tell", "answer", "done")


class SessionError(ValueError):
    """A call the session cannot take now: out of order (tell before ask, a batch that is not
    the one waiting) or against what it holds; nothing was changed."""


# ---------------------------------------------------------------------- context features
def affine_features(contexts: Tensor) -> Tensor:
    """``n x (1 + c)`` features ``(1, s)`` of ``n x c`` contexts."""
    ones = torch.ones(contexts.shape[0], 1, dtype=contexts.dtype, device=contexts.device)
    return torch.cat([ones, contexts], dim=-1)


def given_features(contexts: Tensor) -> Tensor:
    """The contexts as they are: already features, a constant feature first (computed by the caller)."""
    return contexts


#: The context features ``phi(s)`` the policy's mean ``W phi(s)`` is linear in, by name. A
#: nonlinear ``phi`` of your own: compute it on your side, pass the features as contexts and
#: use ``"given"``.
CONTEXT_FEATURES: dict[str, Callable[[Tensor], Tensor]] = {"affine": affine_features, "given": given_features}


# ---------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class AskTellConfig:
    """An ask/tell session: the robot's dimensions, its initial policy, the loop's configuration.

    Everything is JSON (the session directory's ``experiment.json``, the command line's
    ``new`` request). Tensors are float64.

    Attributes:
        context_dim: ``c``, the context's dimension (0: one fixed context).
        parameter_dim: ``p``, the number of parameters the robot executes (e.g. a DMP's weights).
        outcome_dim: ``d``, the number of outcome features the robot reports per rollout.
        initial_covariance: ``Sigma0``: the initial policy's exploration, ``p x p``, or the
            ``p`` variances of a diagonal one.
        initial_weights: ``W0``, ``p x k`` (``k`` features): the initial policy's mean
            ``W0 phi(s)``; ``None``: zeros.
        context_features: ``phi(s)``, a name in :data:`CONTEXT_FEATURES`: ``"affine"``
            (``(1, s)``, ``k = 1 + c``) or ``"given"`` (the contexts are the features, ``k = c``).
        context_low: With ``context_high``: contexts are drawn uniformly from this box when
            :meth:`AskTellSession.ask` is given none; ``None``: every ask gives its contexts.
        context_high: The box's upper corner, ``c`` numbers.
        outcome_names: ``d`` names of the outcome features (shown to the person), or ``None``.
        scale: ``[low, high]`` every answer must lie on, or ``None`` for any finite number. With
            ``loop.likelihood`` ``auto`` (the default) or ``bounded`` the learner reads ratings
            as clipped to it (a rating at ``low`` says "at most this"; see
            :class:`~rewardgp.active.ActiveConfig`).
        seed: Seeds the learner (the same seed, outcomes and answers give the same policy).
        iterations: Planned policy updates: :meth:`AskTellSession.ask` refuses a batch beyond
            them (a session may be reopened with more). Not bound: it may grow.
        loop: The loop's configuration (``mode`` ``oracle`` needs a true reward and is refused).
    """

    context_dim: int
    parameter_dim: int
    outcome_dim: int
    initial_covariance: list[float] | list[list[float]]
    initial_weights: list[list[float]] | None = None
    context_features: str = "affine"
    context_low: list[float] | None = None
    context_high: list[float] | None = None
    outcome_names: list[str] | None = None
    scale: list[float] | None = None
    seed: int = 0
    iterations: int = 30
    loop: ActiveConfig = field(default_factory=ActiveConfig)

    def __post_init__(self) -> None:
        for name, least in (("context_dim", 0), ("parameter_dim", 1), ("outcome_dim", 1), ("iterations", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                raise ValueError(f"{name} must be an integer >= {least}; got {value!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise ValueError(f"seed must be an integer; got {self.seed!r}")
        if not isinstance(self.loop, ActiveConfig):
            raise ValueError(f"loop must be an ActiveConfig; got {type(self.loop).__name__}")
        if self.loop.mode == "oracle":
            raise ValueError("loop.mode='oracle' updates on the true reward, which a robot does not report")
        if self.context_features not in CONTEXT_FEATURES:
            raise ValueError(
                f"context_features must be one of {tuple(CONTEXT_FEATURES)}; got {self.context_features!r}"
            )
        if self.feature_dim < 1:
            raise ValueError("context_features='given' needs context_dim >= 1 (the features, a constant first)")
        self.policy()  # checks W0 and Sigma0
        if (self.context_low is None) != (self.context_high is None):
            raise ValueError("context_low and context_high come together (a box), or neither")
        if self.context_low is not None:
            low, high = _vector("context_low", self.context_low), _vector("context_high", self.context_high)
            for name, v in (("context_low", low), ("context_high", high)):
                if v.numel() != self.context_dim:
                    raise ValueError(f"{name} must have context_dim = {self.context_dim} numbers; got {v.numel()}")
            if not bool((low < high).all()):
                raise ValueError(f"context_low must be below context_high in every dimension; got {low} and {high}")
        if self.outcome_names is not None and (
            len(self.outcome_names) != self.outcome_dim or not all(isinstance(n, str) for n in self.outcome_names)
        ):
            raise ValueError(f"outcome_names must be outcome_dim = {self.outcome_dim} names; got {self.outcome_names}")
        if self.scale is not None:
            scale = _vector("scale", self.scale)
            if scale.numel() != 2 or not scale[0] < scale[1]:
                raise ValueError(f"scale must be [low, high] with low < high; got {self.scale}")

    @property
    def feature_dim(self) -> int:
        """``k``, the number of context features."""
        return self.context_dim + (1 if self.context_features == "affine" else 0)

    def policy(self) -> LinearGaussianPolicy:
        """The initial policy ``N(W0 phi(s), Sigma0)`` (float64)."""
        p, k = self.parameter_dim, self.feature_dim
        if self.initial_weights is None:
            weights = torch.zeros(p, k, dtype=torch.float64)
        else:
            weights = as_tensor("initial_weights", self.initial_weights, ndim=2, dtype=torch.float64)
            if tuple(weights.shape) != (p, k):
                raise ValueError(
                    f"initial_weights must be parameter_dim x features = {p} x {k}; got {tuple(weights.shape)}"
                )
            check_finite("initial_weights", weights)
        covariance = as_tensor("initial_covariance", self.initial_covariance, ndim=(1, 2), dtype=torch.float64)
        if covariance.dim() == 1:
            if covariance.numel() != p:
                raise ValueError(f"initial_covariance must be {p} variances or {p} x {p}; got {covariance.numel()}")
            check_finite("initial_covariance", covariance)
            if not bool((covariance > 0).all()):
                raise ValueError(f"initial_covariance's variances must be > 0; got {covariance.tolist()}")
            covariance = torch.diag(covariance)
        elif tuple(covariance.shape) != (p, p):
            raise ValueError(f"initial_covariance must be {p} variances or {p} x {p}; got {tuple(covariance.shape)}")
        check_finite("initial_covariance", covariance)
        if not torch.equal(covariance, covariance.T) or torch.linalg.cholesky_ex(covariance).info != 0:
            raise ValueError("initial_covariance must be symmetric positive definite")
        return LinearGaussianPolicy(weights=weights, covariance=covariance)

    def bound(self) -> dict[str, Any]:
        """What the session directory is bound to: every field but ``iterations``."""
        return {k: v for k, v in self.to_json().items() if k != "iterations"}

    def to_json(self) -> dict[str, Any]:
        """The configuration as JSON values (``loop`` a dict of :class:`~rewardgp.active.ActiveConfig`'s fields)."""
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> AskTellConfig:
        """The configuration a :meth:`to_json` dict (or a person's JSON) describes.

        Raises:
            ValueError: An unknown key (named), a missing one, or a value the configuration refuses.
        """
        if not isinstance(data, dict):
            raise ValueError(f"an ask/tell configuration must be a JSON object; got {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown configuration key {unknown[0]!r}; the keys are: {', '.join(sorted(known))}")
        data = dict(data)
        loop = data.pop("loop", {})
        if isinstance(loop, ActiveConfig):
            loop = asdict(loop)
        if not isinstance(loop, dict):
            raise ValueError(f"loop must be an object of the loop's keys; got {type(loop).__name__}")
        loop_keys = {f.name for f in fields(ActiveConfig)}
        unknown = sorted(set(loop) - loop_keys)
        if unknown:
            raise ValueError(f"unknown loop key {unknown[0]!r}; the keys are: {', '.join(sorted(loop_keys))}")
        missing = sorted(f.name for f in fields(cls) if f.name not in data and f.name != "loop" and _required(f))
        if missing:
            raise ValueError(f"the configuration lacks {', '.join(missing)}")
        try:
            return cls(**data, loop=ActiveConfig(**loop))
        except TypeError as err:  # a value of the wrong type where a field compares or counts
            raise ValueError(f"the configuration has a value of the wrong type ({err})") from None


def _required(f: Any) -> bool:
    from dataclasses import MISSING

    return f.default is MISSING and f.default_factory is MISSING


def _float64(name: str, value: Any, *, ndim: int | tuple[int, ...]) -> Tensor:
    """``value`` as a float64 tensor: a tensor upcast (exactly), anything else read as float64 (lists
    read as float32 first would lose the robot's digits)."""
    if not isinstance(value, Tensor):
        try:
            value = torch.as_tensor(value, dtype=torch.float64)
        except (TypeError, ValueError, RuntimeError) as err:
            raise ValueError(f"{name} must be a tensor of numbers; got {type(value).__name__}") from err
    value = as_tensor(name, value, ndim=ndim)
    if value.is_complex() or value.dtype == torch.bool:
        raise ValueError(f"{name} must hold real numbers; got {value.dtype}")
    return value.to(torch.float64)


def _vector(name: str, value: Any) -> Tensor:
    v = as_tensor(name, value, ndim=1, dtype=torch.float64)
    check_finite(name, v)
    return v


# ---------------------------------------------------------------------- the task stand-in
class RemoteTask(EpisodicTask):
    """The task of a robot that runs its rollouts elsewhere: dimensions, features, initial policy.

    It draws contexts (from the configuration's box) and computes their features; it never
    executes a rollout and has no true reward (both raise), so the learner over it can only
    be driven by :meth:`~rewardgp.active.ActiveRewardLearner.propose` and
    :meth:`~rewardgp.active.ActiveRewardLearner.observe`.

    Args:
        config: The session's configuration.
    """

    def __init__(self, config: AskTellConfig) -> None:
        self.config = config
        self.context_dim = config.context_dim
        self.parameter_dim = config.parameter_dim
        self.outcome_dim = config.outcome_dim
        self._features = CONTEXT_FEATURES[config.context_features]
        self._box = None
        if config.context_low is not None:
            self._box = (_vector("context_low", config.context_low), _vector("context_high", config.context_high))

    @property
    def outcome_names(self) -> tuple[str, ...]:
        names = self.config.outcome_names
        return tuple(names) if names is not None else tuple(f"o{i}" for i in range(self.outcome_dim))

    @property
    def samples_contexts(self) -> bool:
        """Whether it draws contexts itself (a box, or no context at all)."""
        return self._box is not None or self.context_dim == 0

    def sample_contexts(self, n: int, *, generator: torch.Generator) -> Tensor:
        """``n x c`` contexts drawn uniformly from the box ``[context_low, context_high]``."""
        if self.context_dim == 0:
            return torch.zeros(n, 0, dtype=torch.float64)
        if self._box is None:
            raise SessionError(
                "this session draws no contexts (no context_low/context_high): pass the contexts to ask()"
            )
        low, high = self._box
        return low + (high - low) * torch.rand(n, self.context_dim, generator=generator, dtype=torch.float64)

    def context_features(self, contexts: Tensor) -> Tensor:
        """``n x k`` features ``phi(s)`` (:attr:`AskTellConfig.context_features`)."""
        return self._features(contexts)

    def initial_policy(self) -> tuple[Tensor, Tensor]:
        """``(W0, Sigma0)`` of the configuration."""
        policy = self.config.policy()
        return policy.weights, policy.covariance

    def execute(self, contexts: Tensor, parameters: Tensor) -> Rollouts:
        """Refused: the rollouts run on the robot (:meth:`AskTellSession.tell` brings their outcomes)."""
        raise RuntimeError("a RemoteTask's rollouts run elsewhere: ask() for them and tell() their outcomes")

    def true_reward(self, rollouts: Rollouts) -> Tensor:
        """Refused: a robot reports outcomes, never a true reward."""
        raise RuntimeError("a RemoteTask has no true reward: evaluate the policy on the robot")

    def plot(self, rollouts: Rollouts, *, ax: Any = None) -> Any:
        """Refused: the robot's recordings show its rollouts."""
        raise RuntimeError("a RemoteTask draws nothing: the robot's recordings show its rollouts")


class _Waiting(Exception):
    """The loop reached a question nobody has answered yet (raised through the asker, caught by the session)."""


class _Unanswered:
    """The learner's rater inside a session: every question it is asked is still open.

    Its ``scale`` is the session's (``None`` or ``(low, high)``): the scale the learner's
    likelihood reads ratings on (:func:`rewardgp.active.rater_scale`).
    """

    name = "client"

    def __init__(self, scale: Sequence[float] | None = None) -> None:
        self.scale = None if scale is None else (float(scale[0]), float(scale[1]))

    def rate(self, rollouts: Rollouts) -> Tensor:
        raise _Waiting

    def compare(self, first: Rollouts, second: Rollouts) -> Tensor:
        raise _Waiting


#: A comparison's answer by word (:meth:`AskTellSession.answer_comparison`, the protocol's
#: ``choice``): the first rollout (shown left) better, the second (right) better, or about equal.
CHOICES: dict[str, float] = {
    "first": FIRST_BETTER,
    "left": FIRST_BETTER,
    "second": SECOND_BETTER,
    "right": SECOND_BETTER,
    "equal": ABOUT_EQUAL,
}


def comparison_choice(choice: Any) -> float:
    """A comparison's answer code (1, -1, 0) from a word of :data:`CHOICES` or the code itself.

    Raises:
        ValueError: Anything else, naming what was given (``nan``: use ``skip``).
    """
    if isinstance(choice, str) and choice.lower() in CHOICES:
        return CHOICES[choice.lower()]
    if isinstance(choice, int | float) and not isinstance(choice, bool) and choice in COMPARISON_ANSWERS:
        return float(choice)
    raise ValueError(
        f"a comparison's answer must be one of {', '.join(map(repr, CHOICES))} or the code 1 (first better), "
        f"-1 (second better), 0 (about equal); got {choice!r} (skip(query_id) skips a question)"
    )


# ---------------------------------------------------------------------- what comes out
def _rows(t: Tensor) -> list[list[float]]:
    return [[float(v) for v in row] for row in t.tolist()]


@dataclass(frozen=True)
class Batch:
    """Rollouts to execute: a context and the policy's parameters for each.

    Attributes:
        batch_id: The batch's number, the iteration it belongs to (0, 1, ...); :meth:`AskTellSession.tell` names it.
        rollout_ids: ``n`` ids the session gives the rollouts (questions name them).
        contexts: ``n x c`` contexts to execute in (float64).
        parameters: ``n x p`` parameters to execute, drawn from the policy (float64).
    """

    batch_id: int
    rollout_ids: tuple[int, ...]
    contexts: Tensor
    parameters: Tensor

    def __len__(self) -> int:
        return len(self.rollout_ids)

    def to_json(self) -> dict[str, Any]:
        """Plain JSON (the numbers exactly: JSON's floats are float64's shortest repr)."""
        return {
            "batch_id": self.batch_id,
            "rollout_ids": list(self.rollout_ids),
            "contexts": _rows(self.contexts),
            "parameters": _rows(self.parameters),
        }


@dataclass(frozen=True)
class OpenQuestion:
    """A question the loop waits on, with what a person needs to answer it.

    A rating question asks how good one rollout is (:meth:`AskTellSession.answer`); a
    comparison question (``query.second_rollout_id`` set, :attr:`question` ``"comparison"``)
    asks which of two is better (:meth:`AskTellSession.answer_comparison`), the first shown
    left and the second right. The ``second_*`` fields describe a comparison's second rollout
    and are ``None`` on a rating question.

    Attributes:
        query: The store's question (``query_id`` is what an answer names; ``expected`` and
            ``at_most`` filled in).
        outcome: The (first) rollout's ``d`` outcome features, as told.
        outcome_names: Their ``d`` names.
        recording: The copy of the (first) rollout's recording in the session directory, or ``None``.
        media_type: The recording's media type (``image/gif``, ``video/mp4``, ...), or ``None``.
        second_outcome: A comparison's second rollout's ``d`` outcome features.
        second_recording: The copy of its recording, or ``None``.
        second_media_type: Its recording's media type, or ``None``.
    """

    query: Query
    outcome: tuple[float, ...]
    outcome_names: tuple[str, ...]
    recording: Path | None = None
    media_type: str | None = None
    second_outcome: tuple[float, ...] | None = None
    second_recording: Path | None = None
    second_media_type: str | None = None

    @property
    def is_comparison(self) -> bool:
        """Whether it asks to compare two rollouts rather than rate one."""
        return self.query.is_comparison

    @property
    def question(self) -> str:
        """``"rating"`` (of one rollout) or ``"comparison"`` (of two)."""
        return "comparison" if self.is_comparison else "rating"

    def to_json(self) -> dict[str, Any]:
        """Plain JSON: ``question`` (``"rating"`` or ``"comparison"``), the store's question's
        fields, the outcomes and the recordings' paths (the ``second_*`` keys ``null`` on a rating)."""
        query = asdict(self.query)
        for key in ("acquisition_value", "ratio", "asked"):
            query[key] = None if math.isnan(query[key]) else query[key]
        return {
            "question": self.question,
            **query,
            "outcome": list(self.outcome),
            "outcome_names": list(self.outcome_names),
            "recording": None if self.recording is None else str(self.recording),
            "media_type": self.media_type,
            "second_outcome": None if self.second_outcome is None else list(self.second_outcome),
            "second_recording": None if self.second_recording is None else str(self.second_recording),
            "second_media_type": self.second_media_type,
        }


@dataclass(frozen=True)
class Progress:
    """What a :meth:`~AskTellSession.tell` or an answer led to.

    Attributes:
        questions: The questions the loop waits on now; empty when the iteration's update is
            done (then :attr:`update` says what it did).
        update: What the policy update this call completed did (``true_return`` ``None``), or
            ``None`` while questions are open.
        phase: What the session waits for now (:data:`PHASES`): ``"answer"``, ``"ask"`` or,
            after the last planned update, ``"done"``.
    """

    questions: tuple[OpenQuestion, ...]
    update: IterationStats | None
    phase: str

    def to_json(self) -> dict[str, Any]:
        """Plain JSON."""
        return {
            "phase": self.phase,
            "questions": [q.to_json() for q in self.questions],
            "update": None if self.update is None else asdict(self.update),
        }


@dataclass(frozen=True)
class Status:
    """Where a session stands.

    Attributes:
        phase: What it waits for (:data:`PHASES`): ``"ask"`` (the next batch may be asked),
            ``"tell"`` (a batch was asked; its outcomes are awaited), ``"answer"`` (questions
            about the told batch are open) or ``"done"`` (the planned iterations are done;
            reopen with more to go on).
        iteration: Policy updates done so far.
        iterations: Policy updates planned.
        batch: The batch asked and not yet learned from (phases ``tell`` and ``answer``), or ``None``.
        questions: The open questions (phase ``answer``).
        queries: Questions asked so far, ratings and comparisons (skipped ones included).
        ratings: Ratings given so far (skipped ones not).
        last_update: What the last policy update did, or ``None`` before the first.
        comparisons: Comparisons answered so far (skipped ones not).
    """

    phase: str
    iteration: int
    iterations: int
    batch: Batch | None
    questions: tuple[OpenQuestion, ...]
    queries: int
    ratings: int
    last_update: dict[str, Any] | None
    comparisons: int = 0

    def to_json(self) -> dict[str, Any]:
        """Plain JSON."""
        return {
            "phase": self.phase,
            "iteration": self.iteration,
            "iterations": self.iterations,
            "batch": None if self.batch is None else self.batch.to_json(),
            "questions": [q.to_json() for q in self.questions],
            "queries": self.queries,
            "ratings": self.ratings,
            "comparisons": self.comparisons,
            "last_update": self.last_update,
        }


# ---------------------------------------------------------------------- the session
class AskTellSession:
    """An ask/tell session in its directory (a context manager holding the directory's lock).

    ``AskTellSession(path, config)`` starts a session or reopens the one in ``path``, which
    must have been started with the same configuration (``iterations`` may grow);
    :meth:`open` reopens it with the configuration it was started with.

    Args:
        path: The session directory (created if missing).
        config: The session's configuration.

    Raises:
        RunDirectoryError: Another process holds the directory, or it was started with
            another configuration (naming the key), or it holds a store without a checkpoint.
        StoreMismatchError: The store belongs to another session.
    """

    def __init__(self, path: str | os.PathLike, config: AskTellConfig) -> None:
        self.path = Path(path)
        self.config = config
        self._directory = RunDirectory(self.path).__enter__()
        self.store: RatingStore | None = None
        try:
            state = load_checkpoint(self.path / CHECKPOINT)
            done = 0 if state is None else int(state.get("learner", {}).get("iteration", 0))
            if done > config.iterations:  # before the binding records the smaller plan
                raise RunDirectoryError(f"iterations={config.iterations} is below the {done} this session has done")
            check_binding(self._directory, config.bound(), settings={"iterations": config.iterations})
            self.store = RatingStore(self.path / STORE)
            self._open_store()
            self.task = RemoteTask(config)
            self.learner = ActiveRewardLearner(
                self.task, _Unanswered(config.scale), config.loop, seed=config.seed, store=self.store
            )
            if state is None:
                if not self.store.is_empty():
                    raise RunDirectoryError(
                        f"{self.path} holds rollouts in its store but no {CHECKPOINT}: it is not an ask/tell "
                        "session's directory (or its checkpoint was removed)"
                    )
                state = {"learner": self.learner.state_dict(), "history": [], "pending": None}
            self._state = copy.deepcopy(state)
            self._restore()
            if self._told() and not self.store.queries(status="open"):
                self._advance()  # stopped after an answer, before the loop went on: go on now
        except BaseException:
            self.close()
            raise

    @classmethod
    def open(cls, path: str | os.PathLike, *, iterations: int | None = None) -> AskTellSession:
        """Reopen the session in ``path`` with the configuration it was started with.

        Args:
            path: The session directory.
            iterations: Planned policy updates, to plan more than before (``None``: as before).

        Raises:
            RunDirectoryError: ``path`` is not a session directory.
        """
        bound = read_binding(path)
        if bound is None:
            raise RunDirectoryError(f"{path} is not an ask/tell session (no experiment.json): start one with a config")
        settings = bound.pop(SETTINGS, {})
        return cls(path, AskTellConfig.from_json({**bound, "iterations": iterations or settings["iterations"]}))

    def _open_store(self) -> None:
        store, config = self.store, self.config
        store.bind_run(config=asdict(config.loop), seed=config.seed, iterations=config.iterations)
        if config.scale is not None:
            known, scale = store.get_meta("scale"), [float(v) for v in config.scale]
            if known is None:
                store.set_meta("scale", scale)
            elif known != scale:
                raise StoreMismatchError(f"{store.path} holds answers on the scale {known}; the session has {scale}")

    def __enter__(self) -> AskTellSession:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the store and release the directory (everything is on disk already)."""
        if self.store is not None:
            self.store.close()
            self.store = None
        self._directory.__exit__()

    # ------------------------------------------------------------------ state
    @property
    def iteration(self) -> int:
        """Policy updates done so far."""
        return int(self._state["learner"]["iteration"])

    @property
    def policy(self) -> LinearGaussianPolicy:
        """The current policy ``N(W phi(s), Sigma)`` (after the last update)."""
        return LinearGaussianPolicy(*copy.deepcopy(self._state["learner"]["policy"]))

    @property
    def history(self) -> list[dict[str, Any]]:
        """One row per policy update: :class:`~rewardgp.active.IterationStats` as a dict."""
        return copy.deepcopy(self._state["history"])

    def mean_parameters(self, contexts: Tensor | Sequence[Sequence[float]]) -> Tensor:
        """``n x p`` parameters of the policy's mean ``W phi(s)`` at ``n x c`` contexts (to evaluate on the robot)."""
        contexts = self._check_contexts(contexts)
        return self.policy.mean(self.task.context_features(contexts))

    def _restore(self) -> ActiveRewardLearner:
        """The learner as it stood after the last update (its rater: nobody answers)."""
        self.learner.rater = _Unanswered(self.config.scale)
        self.learner.load_state_dict(copy.deepcopy(self._state["learner"]))
        return self.learner

    def _pending(self) -> Batch | None:
        pending = self._state["pending"]
        if pending is None:
            return None
        return Batch(
            batch_id=int(pending["batch_id"]),
            rollout_ids=tuple(int(i) for i in pending["rollout_ids"]),
            contexts=pending["contexts"].clone(),
            parameters=pending["parameters"].clone(),
        )

    def _told(self) -> bool:
        """Whether the pending batch's outcomes are in the store (a batch is recorded all at once)."""
        batch = self._pending()
        if batch is None:
            return False
        try:
            self.store.outcomes([batch.rollout_ids[0]])
        except ValueError:
            return False
        return True

    def _save(self) -> None:
        atomic_save(self._state, self.path / CHECKPOINT)

    @property
    def phase(self) -> str:
        """What the session waits for (:attr:`Status.phase`)."""
        if self._pending() is None:
            return "done" if self.iteration >= self.config.iterations else "ask"
        return "answer" if self._told() else "tell"

    # ------------------------------------------------------------------ ask
    def ask(self, n: int | None = None, *, contexts: Tensor | Sequence[Sequence[float]] | None = None) -> Batch:
        """The next rollouts to execute, or the batch asked before and not yet told (the same one).

        The parameters are drawn from the policy with the learner's generator (the contexts
        too, when none are given), as :meth:`~rewardgp.active.ActiveRewardLearner.step` draws
        them; the batch is in the checkpoint before it is returned.

        Args:
            n: How many (``None``: ``loop.rollouts_per_iteration``, or as many as ``contexts``).
            contexts: ``n x c`` contexts to execute in; ``None``: drawn from the configuration's box.

        Returns:
            The batch: its id, rollout ids, contexts and parameters.

        Raises:
            SessionError: A told batch's questions are still open, the planned iterations are
                done, no contexts are given to a session without a box, or a batch is waiting
                for its outcomes and ``n`` or ``contexts`` differ from it.
            ValueError: ``contexts`` of the wrong shape or not finite, ``n < 2``.
        """
        given = None if contexts is None else self._check_contexts(contexts)
        if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 2):
            raise ValueError(f"n must be an integer >= 2 (REPS weighs a batch); got {n!r}")
        if given is not None and given.shape[0] < 2:
            raise ValueError(f"contexts must be 2 or more (REPS weighs a batch); got {given.shape[0]}")
        if given is not None and n is not None and given.shape[0] != n:
            raise ValueError(f"n = {n} but {given.shape[0]} contexts were given")
        phase, pending = self.phase, self._pending()
        if phase == "answer":
            raise SessionError(f"batch {pending.batch_id} was told and its questions are open: answer them first")
        if phase == "done":
            raise SessionError(
                f"the session has done its {self.config.iterations} planned iterations; reopen it with more to go on"
            )
        if pending is not None:
            if (n is not None and n != len(pending)) or (
                given is not None and not torch.equal(given, pending.contexts)
            ):
                raise SessionError(
                    f"batch {pending.batch_id} is waiting for its outcomes: tell them, or ask() without n and "
                    "contexts to get it again"
                )
            return pending
        if given is None and not self.task.samples_contexts:
            raise SessionError("this session draws no contexts (no context_low/context_high): pass contexts to ask()")
        count = n or self.config.loop.rollouts_per_iteration
        learner = self._restore()
        contexts, parameters = self._propose(learner, count, given)
        start = int(learner.library.rollout_ids.max()) + 1 if len(learner.library) else 0
        self._state["pending"] = {
            "batch_id": self.iteration,
            "rollout_ids": list(range(start, start + contexts.shape[0])),
            "contexts": contexts.clone(),
            "parameters": parameters.clone(),
            "given": given is not None,
        }
        self._save()
        return self._pending()

    def _propose(self, learner: ActiveRewardLearner, count: int, given: Tensor | None) -> tuple[Tensor, Tensor]:
        """The learner's :meth:`~rewardgp.active.ActiveRewardLearner.propose` on the given contexts, or on
        ``count`` drawn from its generator first (``step``'s draws when ``count`` is the loop's)."""
        contexts = given if given is not None else self.task.sample_contexts(count, generator=learner.generator)
        return learner.propose(contexts)

    def _check_contexts(self, contexts: Any) -> Tensor:
        contexts = _float64("contexts", contexts, ndim=2)
        if contexts.shape[1] != self.config.context_dim:
            raise ValueError(
                f"contexts must be n x context_dim = n x {self.config.context_dim}; got {tuple(contexts.shape)}"
            )
        check_finite("contexts", contexts)
        return contexts

    # ------------------------------------------------------------------ tell
    def tell(
        self,
        batch_id: int,
        outcomes: Tensor | Sequence[Sequence[float]],
        *,
        recordings: Sequence[str | os.PathLike | None] | None = None,
        paths: Tensor | Sequence[Any] | None = None,
    ) -> Progress:
        """The outcomes of the executed batch; the loop goes on to its questions (or its update).

        Everything is checked before anything is recorded. Telling the same batch again with
        the same outcomes (a reply lost in a crash) is accepted and changes nothing but the
        recordings, which are copied again.

        Args:
            batch_id: The batch's id (:attr:`Batch.batch_id`).
            outcomes: ``n x d`` outcome features, row ``i`` of rollout ``i`` of the batch.
            recordings: A file per rollout (``None`` where there is none): a GIF, which the
                web rater shows, or any other recording (a video), kept with the session and
                handed out with the question.
            paths: ``n x T x k`` joint trajectories (or whatever a plot needs), recorded in the store.

        Returns:
            The questions the loop now waits on, or the update that followed if it asked none.

        Raises:
            SessionError: No batch is waiting for outcomes, ``batch_id`` is not the waiting
                one, or the batch was told before with other outcomes.
            ValueError: Outcomes, recordings or paths of the wrong shape or length, not finite,
                or a recording that is not a file.
        """
        pending = self._pending()
        if pending is None:
            raise SessionError(
                f"no batch is waiting for outcomes (the session is at iteration {self.iteration}, "
                f"waiting to {self.phase}): ask() for one first"
            )
        if isinstance(batch_id, int) and not isinstance(batch_id, bool) and batch_id < pending.batch_id:
            raise SessionError(
                f"batch {batch_id} was told and learned from already; batch {pending.batch_id} is waiting "
                "(status() says what the session waits for)"
            )
        if isinstance(batch_id, bool) or not isinstance(batch_id, int) or batch_id != pending.batch_id:
            raise SessionError(f"batch {batch_id!r} is not the one waiting for outcomes; batch {pending.batch_id} is")
        n, d = len(pending), self.config.outcome_dim
        outcomes = _float64("outcomes", outcomes, ndim=2)
        if tuple(outcomes.shape) != (n, d):
            raise ValueError(f"outcomes must be n x d = {n} x {d} (the batch's rollouts); got {tuple(outcomes.shape)}")
        check_finite("outcomes", outcomes)
        if paths is not None:
            paths = _float64("paths", paths, ndim=3)
            if paths.shape[0] != n:
                raise ValueError(f"paths must be n x T x k with n = {n}; got {tuple(paths.shape)}")
            check_finite("paths", paths)
        files = self._check_recordings(recordings, n)
        batch = Rollouts(contexts=pending.contexts, parameters=pending.parameters, outcomes=outcomes, paths=paths)
        if self._told():
            told = self.store.outcomes(pending.rollout_ids)
            if not torch.equal(told, outcomes):
                raise SessionError(f"batch {pending.batch_id} was told before with other outcomes; nothing changed")
        else:
            self.store.record_rollouts(batch, rollout_ids=pending.rollout_ids, iteration=pending.batch_id)
        for rollout_id, file in zip(pending.rollout_ids, files, strict=True):
            if file is not None:
                self._keep_recording(rollout_id, file)
        return self._advance()

    def _check_recordings(self, recordings: Any, n: int) -> list[Path | None]:
        if recordings is None:
            return [None] * n
        if isinstance(recordings, str | bytes | os.PathLike) or len(recordings) != n:
            raise ValueError(f"recordings must be a list of {n} files (None where there is none)")
        files = []
        for i, file in enumerate(recordings):
            if file is not None:
                file = Path(file)
                if not file.is_file():
                    raise ValueError(f"recordings[{i}] must be a file; {file} is not one")
            files.append(file)
        return files

    def _keep_recording(self, rollout_id: int, file: Path) -> None:
        """Copy a recording into the session (atomically) and record it as the rollout's rendering."""
        folder = self.path / RECORDINGS
        folder.mkdir(exist_ok=True)
        target = folder / f"rollout_{rollout_id}{file.suffix.lower()}"
        if file.resolve() != target.resolve():
            partial = target.with_name(f".{target.name}.partial")
            shutil.copyfile(file, partial)
            os.replace(partial, target)
        media_type = mimetypes.guess_type(target.name)[0] or "application/octet-stream"
        self.store.add_rendering(rollout_id, target, media_type=media_type)

    # ------------------------------------------------------------------ the loop goes on
    def _advance(self, rater: Any = None) -> Progress:
        """Run the pending iteration's reward update from its start (earlier answers from the store)
        until a question nobody has answered, or to its policy update (then checkpoint)."""
        pending = self._state["pending"]
        learner = self._restore()
        if rater is not None:
            learner.rater = rater
        contexts, parameters = self._propose(
            learner, len(pending["rollout_ids"]), pending["contexts"] if pending["given"] else None
        )
        if not (torch.equal(contexts, pending["contexts"]) and torch.equal(parameters, pending["parameters"])):
            raise StoreMismatchError(
                f"the checkpoint in {self.path} no longer gives batch {pending['batch_id']} (another rewardgp "
                "or torch version?): the session cannot go on exactly"
            )
        ids = pending["rollout_ids"]
        outcomes = self.store.outcomes(ids)
        stored_paths = [self.store.path_of(i) for i in ids]
        paths = torch.stack(stored_paths) if all(p is not None for p in stored_paths) else None
        batch = Rollouts(contexts=contexts, parameters=parameters, outcomes=outcomes, paths=paths)
        try:
            stats = learner.observe(batch)
        except _Waiting:  # the learner stopped half way; every use restores it first
            return Progress(questions=self.questions(), update=None, phase="answer")
        finally:
            learner.rater = _Unanswered()
        self._state = copy.deepcopy(
            {"learner": learner.state_dict(), "history": [*self._state["history"], asdict(stats)], "pending": None}
        )
        self._save()
        return Progress(questions=(), update=stats, phase=self.phase)

    # ------------------------------------------------------------------ questions and answers
    def questions(self) -> tuple[OpenQuestion, ...]:
        """The questions the loop waits on now (empty unless the phase is ``"answer"``).

        Usually one; the first iteration's initial questions come together (``initial_ratings``
        ratings, or with ``feedback=comparisons`` the initial pairs), and in mode ``all`` every
        rollout of the iteration. They may be answered in any order; once all are, the loop
        goes on and the next one (or the update) follows. With ``loop.feedback`` ``comparisons``
        or ``mixed`` a question may compare two rollouts (:attr:`OpenQuestion.question`).
        """
        expected, at_most = self.store.expected_queries()
        out = []
        for q in self.store.queries(status="open"):
            first = self._rollout(q.rollout_id)
            second = (None, None, None) if q.second_rollout_id is None else self._rollout(q.second_rollout_id)
            out.append(
                OpenQuestion(
                    query=replace(q, expected=expected, at_most=at_most),
                    outcome=first[0],
                    outcome_names=self.task.outcome_names,
                    recording=first[1],
                    media_type=first[2],
                    second_outcome=second[0],
                    second_recording=second[1],
                    second_media_type=second[2],
                )
            )
        return tuple(out)

    def _rollout(self, rollout_id: int) -> tuple[tuple[float, ...], Path | None, str | None]:
        """A told rollout's outcome features, recording and the recording's media type."""
        known = self.store.rendering(rollout_id)
        outcome = tuple(self.store.outcomes([rollout_id])[0].tolist())
        return outcome, None if known is None else known[0], None if known is None else known[1]

    def answer(self, query_id: int, value: float, *, rater: str = "client") -> Progress:
        """Commit the rating of an open rating question; once the loop's open questions are all answered, it goes on.

        Args:
            query_id: The question (:attr:`OpenQuestion.query`'s ``query_id``).
            value: The rating, a finite number (on the session's ``scale`` when it has one).
            rater: Who answered, recorded with the answer.

        Returns:
            The questions the loop waits on now, or the update that followed the last answer.

        Raises:
            QueryClosedError: The question is not open (unknown, answered or skipped before).
            ValueError: ``value`` is not a finite number or lies off the scale, or the question
                compares two rollouts (:meth:`answer_comparison` answers it); nothing changed.
        """
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise ValueError(f"a rating must be a finite number; got {value!r} (skip(query_id) skips a question)")
        return self._commit(query_id, float(value), rater, comparison=False)

    def answer_comparison(self, query_id: int, choice: str | float, *, rater: str = "client") -> Progress:
        """Commit the answer to an open comparison question: which of its two rollouts is better.

        Args:
            query_id: The question (:attr:`OpenQuestion.query`'s ``query_id``).
            choice: ``"first"`` or ``"left"`` (the first rollout, shown left, is better),
                ``"second"`` or ``"right"``, ``"equal"`` (about equal): :data:`CHOICES`; or the
                answer's code, 1, -1 or 0 (:data:`~rewardgp.raters.feedback.FIRST_BETTER`, ...).
            rater: Who answered, recorded with the answer.

        Returns:
            The questions the loop waits on now, or the update that followed the last answer.

        Raises:
            QueryClosedError: The question is not open (unknown, answered or skipped before).
            ValueError: ``choice`` is none of those, or the question asks to rate one rollout
                (:meth:`answer` answers it); nothing changed.
        """
        return self._commit(query_id, comparison_choice(choice), rater, comparison=True)

    def skip(self, query_id: int, *, rater: str = "client") -> Progress:
        """Skip an open question, a rating or a comparison (it is not asked again); see :meth:`answer`."""
        return self._commit(query_id, math.nan, rater, comparison=None)

    def _commit(self, query_id: int, value: float, rater: str, *, comparison: bool | None) -> Progress:
        """Commit an answer to an open question of the kind ``comparison`` says (``None``: either, a skip)."""
        if isinstance(query_id, bool) or not isinstance(query_id, int):
            raise ValueError(f"query_id must be an integer; got {query_id!r}")
        if not isinstance(rater, str) or not rater:
            raise ValueError(f"rater must be a non-empty name; got {rater!r}")
        if self.phase != "answer":
            raise QueryClosedError(
                f"question {query_id} is not open: no question is (the session waits to {self.phase})"
            )
        query = self.store.query(query_id)
        is_comparison = query is not None and query.is_comparison
        if query is not None and query.status == "open" and comparison is not None and comparison != is_comparison:
            if is_comparison:
                raise ValueError(
                    f"question {query_id} compares rollouts {query.rollout_id} and {query.second_rollout_id}: "
                    "answer it with answer_comparison(query_id, 'first' | 'second' | 'equal') (the protocol's "
                    "'choice'); nothing changed"
                )
            raise ValueError(
                f"question {query_id} asks to rate rollout {query.rollout_id}, not to compare two: answer it with "
                "answer(query_id, value) (the protocol's 'value'); nothing changed"
            )
        if is_comparison:
            self.store.answer_comparison(query_id, value, rater=rater)
        else:  # unknown or closed questions are refused by the store, naming why
            self.store.answer(query_id, value, rater=rater)
        if self.store.queries(status="open"):
            return Progress(questions=self.questions(), update=None, phase="answer")
        return self._advance()

    def answer_with(self, rater: Any) -> Progress:
        """Let ``rater`` answer every question of the told batch, to its policy update.

        A programmed rater (``rate(rollouts) -> ratings``), the terminal, or the web page
        (:meth:`web_rater`, which shows the robot's recordings), asked through the store as in
        a run: every answer is committed before the learner uses it.

        Returns:
            The update's :class:`Progress` (no questions left).

        Raises:
            SessionError: No told batch is waiting for answers.
            RaterClosed: The person went away; the answers so far are kept.
        """
        if self.phase != "answer":
            raise SessionError(f"no question is open: the session waits to {self.phase}")
        try:
            return self._advance(rater)
        except BaseException:
            self._restore()
            raise

    def web_rater(self, **options: Any) -> WebRater:
        """A web rater for this session's questions, for :meth:`answer_with`: the page shows each
        rollout's recording (the GIF the robot told; "no recording" for a rollout without one),
        its outcome features by name and the session's scale (0 .. 10 without one); a
        comparison shows its two rollouts' recordings side by side, the first on the left. The page
        shows GIFs only: a video recording is kept and handed out by :meth:`questions`, but
        the page, which serves every recording as a GIF, cannot play it.

        Args:
            **options: :class:`~rewardgp.raters.web.WebRater`'s other arguments (``host``,
                ``port``, ``allow_remote``, ``token``, ``title``, ``output``, ...).
        """
        from rewardgp.raters.web import WebRater

        scale = None if self.config.scale is None else tuple(self.config.scale)
        return WebRater(scale=scale, outcome_names=self.task.outcome_names, render=self._recording_frames, **options)

    def _recording_frames(self, rollouts: Rollouts, index: int = 0, **_: Any) -> Any:
        """What the page shows of a rollout without a GIF recording: a "no recording" frame.

        The web rater reads a rollout's recording from the store itself and renders only where
        there is none.
        """
        import numpy as np
        from PIL import Image, ImageDraw

        image = Image.new("RGB", (240, 60), (235, 235, 235))
        ImageDraw.Draw(image).text((12, 22), "no recording of this rollout", fill=(90, 90, 90))
        return np.asarray(image)[None]

    # ------------------------------------------------------------------ status
    def status(self) -> Status:
        """Where the session stands."""
        ratings = [r for r in self.store.ratings() if not math.isnan(r.value)]
        history = self._state["history"]
        return Status(
            phase=self.phase,
            iteration=self.iteration,
            iterations=self.config.iterations,
            batch=self._pending(),
            questions=self.questions(),
            queries=self.store.num_queries,
            ratings=len(ratings),
            last_update=copy.deepcopy(history[-1]) if history else None,
            comparisons=sum(not c.skipped for c in self.store.comparisons()),
        )


# ---------------------------------------------------------------------- the JSON protocol
def _request_keys(command: str, request: dict[str, Any], required: tuple[str, ...], optional: tuple[str, ...]) -> None:
    missing = [k for k in required if k not in request]
    if missing:
        raise ValueError(f"{command}: the request lacks {', '.join(map(repr, missing))}")
    unknown = sorted(set(request) - set(required) - set(optional))
    if unknown:
        keys = ", ".join(repr(k) for k in (*required, *optional)) or "none"
        raise ValueError(f"{command}: unknown key {unknown[0]!r}; the keys are {keys}")


def _status(session: AskTellSession, request: dict[str, Any]) -> dict[str, Any]:
    _request_keys("status", request, (), ())
    return session.status().to_json()


def _ask(session: AskTellSession, request: dict[str, Any]) -> dict[str, Any]:
    _request_keys("ask", request, (), ("n", "contexts"))
    return session.ask(request.get("n"), contexts=request.get("contexts")).to_json()


def _tell(session: AskTellSession, request: dict[str, Any]) -> dict[str, Any]:
    _request_keys("tell", request, ("batch_id", "outcomes"), ("recordings", "paths"))
    progress = session.tell(
        request["batch_id"], request["outcomes"], recordings=request.get("recordings"), paths=request.get("paths")
    )
    return progress.to_json()


def _questions(session: AskTellSession, request: dict[str, Any]) -> dict[str, Any]:
    _request_keys("questions", request, (), ())
    return {"phase": session.phase, "questions": [q.to_json() for q in session.questions()]}


def _answer(session: AskTellSession, request: dict[str, Any]) -> dict[str, Any]:
    _request_keys("answer", request, ("query_id",), ("value", "choice", "skip", "rater"))
    skip = request.get("skip", False)
    if not isinstance(skip, bool):
        raise ValueError(f"answer: skip must be true or false; got {skip!r}")
    if skip + ("value" in request) + ("choice" in request) != 1:
        raise ValueError(
            "answer: give either a value (a rating), a choice (a comparison: 'first', 'second' or 'equal') "
            "or skip: true"
        )
    rater = request.get("rater", "client")
    if skip:
        return session.skip(request["query_id"], rater=rater).to_json()
    if "choice" in request:
        return session.answer_comparison(request["query_id"], request["choice"], rater=rater).to_json()
    return session.answer(request["query_id"], request["value"], rater=rater).to_json()


def _web(session: AskTellSession, request: dict[str, Any]) -> dict[str, Any]:
    _request_keys("web", request, (), ("host", "port", "allow_remote", "token", "title"))
    rater = session.web_rater(output=sys.stderr, **request)  # standard output carries the reply
    rater.start()
    try:
        return session.answer_with(rater).to_json()
    finally:
        rater.close(linger_s=1.0)


#: The protocol's commands: ``request (a JSON object) -> reply (a JSON object)`` on an open session.
#: ``status`` -> :class:`Status`; ``ask`` ``{n?, contexts?}`` -> :class:`Batch`; ``tell``
#: ``{batch_id, outcomes, recordings?, paths?}`` -> :class:`Progress`; ``questions`` ->
#: ``{phase, questions}``; ``answer`` ``{query_id, value | choice | skip: true, rater?}`` -> :class:`Progress`
#: (``value`` rates a rating question, ``choice`` answers a comparison: a word of :data:`CHOICES`);
#: ``web`` ``{host?, port?, allow_remote?, token?, title?}`` serves the rating page (its address on
#: standard error) until a person has answered the told batch's questions -> :class:`Progress`.
COMMANDS: dict[str, Callable[[AskTellSession, dict[str, Any]], dict[str, Any]]] = {
    "status": _status,
    "ask": _ask,
    "tell": _tell,
    "questions": _questions,
    "answer": _answer,
    "web": _web,
}


def handle(session: AskTellSession, command: str, request: dict[str, Any]) -> dict[str, Any]:
    """Carry out one command of the JSON protocol (:data:`COMMANDS`) on ``session``.

    Args:
        session: The open session.
        command: A name in :data:`COMMANDS`.
        request: The command's JSON object (numbers as JSON numbers, tensors as nested lists).

    Returns:
        The reply, JSON values only.

    Raises:
        ValueError: An unknown command or key, a missing key, or what the session refuses
            (:class:`SessionError`, :class:`~rewardgp.raters.store.QueryClosedError`, bad
            shapes or values); nothing was changed.
    """
    if command not in COMMANDS:
        raise ValueError(f"unknown command {command!r}; the commands are {', '.join(COMMANDS)}")
    if not isinstance(request, dict):
        raise ValueError(f"{command}: the request must be a JSON object; got {type(request).__name__}")
    return COMMANDS[command](session, request)


__all__ = [
    "CHOICES",
    "COMMANDS",
    "CONTEXT_FEATURES",
    "PHASES",
    "AskTellConfig",
    "AskTellSession",
    "Batch",
    "OpenQuestion",
    "Progress",
    "RemoteTask",
    "SessionError",
    "Status",
    "comparison_choice",
    "handle",
]
