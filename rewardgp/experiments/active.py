"""The active-reward-learning protocol (Daniel et al. 2014): one run with its run directory.

A run is the learner of :mod:`rewardgp.active` for a number of iterations, plus an oracle
run with the same seed (REPS on the true reward, the ceiling), evaluated on fresh rollouts,
with TensorBoard events, a checkpoint after every iteration, the rating store and
``summary.json`` at the end. ``resume=True`` continues a stopped run from its last checkpoint
to the same result as an uninterrupted one.

:class:`ActiveExperiment` is the whole configuration (the loop's :class:`~rewardgp.active.ActiveConfig`
and what the run is built from: task, rater, reward model, seed, run directory); the trainer
``python -m trainers.active_reward`` takes each of its fields as a ``key=value`` override, and
:func:`run` is what the trainer, benchmarks and notebooks call.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from rewardgp._progress import progress as progress_bar
from rewardgp.acquisition import AcquisitionFactory
from rewardgp.active import MODES, ActiveConfig, ActiveRewardLearner, IterationStats, rater_scale
from rewardgp.experiments.registry import RATERS, TASKS, make_rater, make_task
from rewardgp.experiments.rundir import RunDirectory, RunDirectoryError, RunStopped, check_binding, read_binding
from rewardgp.logging import RunLogger, atomic_save, load_checkpoint, write_json
from rewardgp.logging.embedding import log_reward_model
from rewardgp.models import RewardGP
from rewardgp.models.feedback_gp import FeedbackGP
from rewardgp.raters.feedback import Comparison
from rewardgp.raters.store import RatingStore
from rewardgp.tasks.raw import RawOutcomes

CHECKPOINT = "checkpoint.pt"
STORE = "ratings.sqlite"
REWARD_MODEL = "reward_model.pt"

#: Keys that may differ when a run is resumed: how it is run and shown, not what is asked or
#: how answers are read (``iterations`` may grow, never shrink below what was done).
#: What the reward model sees of a rollout (:attr:`ActiveExperiment.outcomes`).
OUTCOMES = ("features", "raw")

#: The feedback keys at the values that reproduce a run from before they existed, left out of a run
#: directory's binding as then (``likelihood=gaussian``: a binding without the key reads ratings as
#: Gaussian; ``auto``, the default since, is bound).
_FEEDBACK_DEFAULTS = {
    "feedback": "ratings",
    "likelihood": "gaussian",
    "rating_cost": 1.0,
    "comparison_cost": 1.0,
    "lambda_rule": "noise",
}

UNBOUND_KEYS = frozenset(
    {"iterations", "resume", "progress", "threads", "run_dir", "plot_every", "host", "port", "allow_remote", "token"}
)


@dataclass(frozen=True)
class ActiveExperiment(ActiveConfig):
    """One active-reward-learning run: the loop's configuration (inherited, every field of
    :class:`~rewardgp.active.ActiveConfig`) and what the run is built from.

    Attributes:
        task: A registered task (``via_point``, ``grasp``, ``pendulum``, ``gym``; :data:`TASKS`) or the
            import path ``module:attribute`` of your own (called with ``**task_options``).
        object: ``task=grasp``: the object (:data:`rewardgp.tasks.grasp.OBJECTS`).
        env_id: ``task=gym``: the gymnasium environment (``Reacher-v5``; :mod:`rewardgp.tasks.gym`).
        env_options: ``task=gym``: keyword arguments of ``gymnasium.make``.
        task_options: Keyword arguments of the task's constructor.
        outcomes: What the reward model sees of a rollout: ``features``, the task's hand-made
            outcome features, or ``raw``, its raw recording resampled to a fixed length
            (:class:`~rewardgp.tasks.raw.RawOutcomes`; the task must have ``raw_outcomes``).
        rater: ``expert`` (the programmed noisy expert), ``web`` (you, in a browser),
            ``terminal`` (you, at the terminal), or the import path of your own (called with
            ``task, **rater_options``).
        rater_options: Keyword arguments of your own rater; for the programmed expert, ``tie_band``
            (the "about equal" band of its comparisons, in scale units).
        rater_noise: The expert's noise (``None``: 7.5 % of the initial policy's reward spread).
        rater_scale: ``[low, high]``: ratings on this scale (a person: 0..10 by default), which
            ``likelihood=auto`` reads as clipped to it (bounded ratings).
        rater_rounding: Whole marks only (needs ``rater_scale`` for the expert).
        host: The web rater's address (another than 127.0.0.1 needs ``allow_remote``).
        port: The web rater's port (0: any free port).
        allow_remote: Let the web rater listen beyond this machine (then a token is required).
        token: The web rater's access token (``None``: a random one where one is needed).
        model: The reward model: a registered name (:data:`rewardgp.models.MODELS`) or the
            import path of your own factory ``(outcomes, ratings, **model_options) -> RewardGP``.
        model_options: Keyword arguments of the model's factory.
        reward_model: A saved reward model (``reward_model.pt`` of a run) to start from: a
            RewardGP's (ratings read as Gaussian), or a FeedbackGP's (a run with comparisons or
            bounded ratings), whose feedback then stays in every refit of a FeedbackGP.
        seed: Seeds the learner, the rater's noise and the evaluation (each its own stream).
        iterations: Policy updates (may grow when a run is resumed).
        run_dir: Where everything goes (``None``: ``runs/active_reward/TASK_ACQUISITION_lTHRESHOLD_sSEED``).
        resume: Continue the stopped run in ``run_dir`` (which must exist).
        oracle: Also run the oracle (REPS on the true reward, same seed) under ``run_dir/oracle``.
        plot_every: A TensorBoard figure of sampled rollouts every this many iterations (0: never).
        progress: Progress bars (a line every 30 s when stderr is a log file).
        threads: torch's thread count (two shared cores: more threads can run many times slower).
    """

    task: str = "via_point"
    object: str = "box_medium"
    env_id: str | None = None
    env_options: dict[str, Any] = field(default_factory=dict)
    task_options: dict[str, Any] = field(default_factory=dict)
    outcomes: str = "features"
    rater: str = "expert"
    rater_options: dict[str, Any] = field(default_factory=dict)
    rater_noise: float | None = None
    rater_scale: list[float] | None = None
    rater_rounding: bool = False
    host: str = "127.0.0.1"
    port: int = 8765
    allow_remote: bool = False
    token: str | None = None
    model: str = "gp"
    model_options: dict[str, Any] = field(default_factory=dict)
    reward_model: str | None = None
    seed: int = 0
    iterations: int = 150
    run_dir: str | None = None
    resume: bool = False
    oracle: bool = True
    plot_every: int = 5
    progress: bool = True
    threads: int = 1

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.mode == "active":
            from rewardgp.acquisition import make_acquisition

            make_acquisition(self.acquisition, beta=self.ucb_beta, eta=self.hedge_eta)
        TASKS.check(self.task)
        if self.task == "gym":
            if self.env_id is None:
                raise ValueError("task=gym needs env_id, a gymnasium environment (e.g. env_id=Reacher-v5)")
            from rewardgp.tasks.gym import check_env_id

            check_env_id(self.env_id)
        elif self.env_id is not None or self.env_options:
            raise ValueError(f"env_id and env_options are for task=gym; got task={self.task!r}")
        if self.outcomes not in OUTCOMES:
            raise ValueError(f"outcomes must be one of {OUTCOMES}; got {self.outcomes!r}")
        RATERS.check(self.rater)
        from rewardgp.models.registry import MODELS

        MODELS.check(self.model)
        if self.rater_scale is not None:
            scale = list(self.rater_scale)
            if len(scale) != 2 or not all(isinstance(v, int | float) and math.isfinite(v) for v in scale):
                raise ValueError(f"rater_scale must be [low, high], two finite numbers; got {scale}")
            if not scale[0] < scale[1]:
                raise ValueError(f"rater_scale must be [low, high] with low < high; got {scale}")
        if self.rater_rounding and self.rater_scale is None and self.rater == "expert":
            raise ValueError("rater_rounding=true needs rater_scale (e.g. rater_scale=[0,10]); got rater_scale=None")
        if self.rater_noise is not None and not (math.isfinite(self.rater_noise) and self.rater_noise >= 0):
            raise ValueError(f"rater_noise must be a finite number >= 0 or None; got {self.rater_noise}")
        for name in ("iterations", "threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1; got {getattr(self, name)}")
        if self.plot_every < 0:
            raise ValueError(f"plot_every must be >= 0; got {self.plot_every}")
        if not 0 <= self.port <= 65535:
            raise ValueError(f"port must be in 0 .. 65535; got {self.port}")
        if self.reward_model is not None and not Path(self.reward_model).is_file():
            raise ValueError(f"reward_model must be a saved reward model file; {self.reward_model} does not exist")
        if self.likelihood == "bounded" and self.rater == "expert" and self.rater_scale is None:
            raise ValueError(
                "likelihood=bounded needs the rater's scale: pass rater_scale=[low,high] (e.g. [0,10]), "
                "or likelihood=gaussian"
            )
        own_gp = self.model != "gp" or bool(self.model_options)  # likelihood=auto then reads ratings as Gaussian
        if own_gp and self.uses_feedback_model(scale_known=self.scale_known, reward_gp=own_gp):
            raise ValueError(
                f"model={self.model!r} with model_options={self.model_options} is a RewardGP of ratings read as "
                f"Gaussian; feedback={self.feedback}, likelihood={self.likelihood} learns a FeedbackGP: "
                "use model=gp without model_options (ard=true for one lengthscale per outcome), "
                "or feedback=ratings likelihood=gaussian (or auto)"
            )
        if self.run_dir is None:
            object.__setattr__(self, "run_dir", default_run_dir(self))

    @property
    def scale_known(self) -> bool:
        """Whether the rater's scale is known: ``rater_scale`` given, or a person (web, terminal),
        who rates on a scale (0..10 by default). Your own rater's is known once it is built."""
        return self.rater_scale is not None or self.rater in ("web", "terminal")

    def loop(self) -> ActiveConfig:
        """The loop's configuration (the fields this class inherits)."""
        return ActiveConfig(**{f.name: getattr(self, f.name) for f in fields(ActiveConfig)})

    @property
    def label(self) -> str:
        """The acquisition function's name in mode ``active``, else the mode (``summary['acquisition']``)."""
        return self.acquisition if self.mode == "active" else self.mode

    def bound(self) -> dict[str, Any]:
        """What the run directory is bound to: every key that changes what is asked or how
        answers are read, with the starting reward model's content hash."""
        values = {k: v for k, v in asdict(self).items() if k not in UNBOUND_KEYS}
        if values["outcomes"] == "features":  # the default, as run directories before the key were bound
            del values["outcomes"]
        for key, default in _FEEDBACK_DEFAULTS.items():  # likewise the feedback keys
            if values[key] == default:
                del values[key]
        if self.reward_model is not None:
            digest = hashlib.sha256(Path(self.reward_model).read_bytes()).hexdigest()
            values["reward_model"] = {"sha256": digest, "path": self.reward_model}
        return values


def default_run_dir(config: ActiveExperiment) -> str:
    """``runs/active_reward/TASK_ACQUISITION_lTHRESHOLD_sSEED`` (the trainer's default too), with
    ``_raw`` for raw outcomes and :func:`feedback_suffix`."""
    task = config.env_id if config.task == "gym" and config.env_id else config.task.rsplit(":", 1)[-1]
    raw = "" if config.outcomes == "features" else "_raw"
    return f"runs/active_reward/{task}_{config.label}_l{config.threshold}_s{config.seed}{raw}{feedback_suffix(config)}"


def feedback_suffix(config: ActiveConfig) -> str:
    """``""`` for ratings with the likelihood ``auto`` (the default) or ``gaussian`` (which it is
    without a scale; so a run started before ``auto`` was the default keeps its directory), else
    ``_FEEDBACK`` and/or ``_bounded``, and ``_update`` for ``lambda_rule=update``."""
    parts = [config.feedback] if config.feedback != "ratings" else []
    parts += [config.likelihood] if config.likelihood not in ("auto", "gaussian") else []
    parts += [config.lambda_rule] if config.lambda_rule != "noise" else []
    return "".join(f"_{p}" for p in parts)


@dataclass(frozen=True)
class ActiveSummary:
    """What a run achieved (``summary.json``; returns are means over ``eval_rollouts`` fresh rollouts).

    Attributes:
        acquisition: The acquisition function's name, or the mode (``random``, ``all``, ``oracle``).
        threshold: lambda.
        seed: The seed.
        iterations: Policy updates done.
        queries: Questions asked (skipped ones included).
        ratings: Ratings given.
        initial_true_return: The initial policy's true return.
        true_return: The final policy's true return.
        oracle_true_return: The oracle's final true return (``None`` without an oracle).
        gap_closed: ``(final - initial) / (oracle - initial)``.
        ratings_to_95: Questions asked when 95 % of that gap was first closed (``None``: never).
        queries_to_90: Questions asked when 90 % of that gap was first closed (``None``: never).
        feedback: What was asked: ``ratings``, ``comparisons`` or ``mixed``.
        likelihood: How ratings were read, ``gaussian`` or ``bounded`` (``auto`` resolved).
        rating_queries: Rating questions asked (skipped ones included).
        comparison_queries: Comparison questions asked (skipped ones included).
        effort: A person's effort: ``rating_cost`` per rating and ``comparison_cost`` per comparison question.
        candidates: ``current`` or ``all``.
        top_k: How many nominees the lambda test looks at.
        config: The loop's configuration.
        mode: The loop's mode.
        task: The task's name.
        rater: The rater's name.
        model: The reward model's name.
        experiment: The configuration, less how it was run and shown (run_dir, progress, ...).
    """

    acquisition: str
    threshold: float
    seed: int
    iterations: int
    queries: int
    ratings: int
    initial_true_return: float
    true_return: float
    oracle_true_return: float | None
    gap_closed: float | None
    ratings_to_95: int | None
    queries_to_90: int | None
    feedback: str
    likelihood: str
    rating_queries: int
    comparison_queries: int
    effort: float
    candidates: str
    top_k: int
    config: dict[str, Any]
    mode: str
    task: str
    rater: str
    model: str
    experiment: dict[str, Any]

    def to_json(self) -> dict[str, Any]:
        """The ``summary.json`` content."""
        return asdict(self)


@dataclass(frozen=True)
class ActiveResult:
    """A finished run.

    Attributes:
        summary: What it achieved.
        history: One row per iteration (:class:`~rewardgp.active.IterationStats` with the
            true return after it, hyperparameters flattened).
        oracle_history: The oracle's rows, or ``None``.
        learner: The learner as it ended (its model, library, policy).
        run_dir: The run directory.
    """

    summary: ActiveSummary
    history: list[dict[str, Any]]
    oracle_history: list[dict[str, Any]] | None
    learner: ActiveRewardLearner
    run_dir: Path


def _history_row(stats: IterationStats) -> dict[str, Any]:
    row = asdict(stats)
    row.update(row.pop("hyperparameters"))
    return row


def ratings_to_close(
    history: list[dict[str, Any]], *, initial: float, target: float, fraction: float = 0.95
) -> int | None:
    """Ratings asked when the true return first closed ``fraction`` of the gap initial -> target.

    Rewards are negative costs, so gaps are compared, not ratios of returns.
    """
    gap = target - initial
    for row in history:
        if gap <= 0 or row["true_return"] - initial >= fraction * gap:
            return int(row["queries"])
    return None


def _log_marginal_likelihood(model: RewardGP | FeedbackGP) -> float:
    """The GP's exact marginal log likelihood per rating (a FeedbackGP's Laplace evidence per
    observation), at its current hyperparameters."""
    from gpytorch.mlls import ExactMarginalLogLikelihood

    if isinstance(model, FeedbackGP):
        return model.log_marginal_likelihood() / max(model.num_observations, 1)

    was_training = model.training
    model.train()
    try:
        with torch.no_grad():
            mll = ExactMarginalLogLikelihood(model.likelihood, model)
            x, y = model.train_inputs[0], model.train_targets
            return float(mll(model(x), y).sum())
    except Exception:  # a model without an exact Gaussian likelihood: nothing to log
        return math.nan
    finally:
        model.train(was_training)


def _log_questions(logger: RunLogger, learner: ActiveRewardLearner, first: int, true_return: float) -> None:
    """Per question: its kind (0 rating, 1 comparison), the effort spent so far, the nominee's
    uncertainty over the noise (what the lambda rule decided on), the answer and the outcome (a
    comparison's: the first's and the second's)."""
    names = getattr(learner.task, "outcome_names", None)
    cost = {"rating": learner.config.rating_cost, "comparison": learner.config.comparison_cost}
    questions = learner.questions()
    effort = sum(cost[kind] for kind in learner.question_kinds[:first])
    for number, (kind, answer) in enumerate(
        zip(learner.question_kinds[first:], questions[first:], strict=True), first + 1
    ):
        effort += cost[kind]
        scalars = {
            "question/kind": float(kind == "comparison"),
            "question/effort": effort,
            "question/sigma_over_noise": answer.ratio,
            "question/acquisition_value": answer.acquisition_value,
        }
        if isinstance(answer, Comparison):
            scalars["question/comparison"] = answer.answer
            outcomes = {"first": answer.first_outcome, "second": answer.second_outcome}
        else:
            scalars["question/rating"] = answer.value
            outcomes = {"": answer.outcome}
        for part, outcome in outcomes.items():
            labels = names or [f"o{i}" for i in range(len(outcome))]
            prefix = f"question/outcome/{part}/" if part else "question/outcome/"
            scalars.update({f"{prefix}{name}": float(v) for name, v in zip(labels, outcome, strict=False)})
        logger.scalars(scalars, number)
    if learner.num_queries > first:
        logger.scalars({"return/true_vs_ratings": true_return}, learner.num_queries)
        logger.scalars({"return/true_vs_effort": true_return}, round(learner.effort))


def run_learner(
    learner: ActiveRewardLearner,
    *,
    iterations: int,
    run_dir: Path,
    resume: bool,
    tag: str,
    plot_every: int = 0,
    progress: bool = True,
    on_iteration: Callable[[ActiveRewardLearner, IterationStats], None] | None = None,
) -> tuple[list[dict[str, Any]], float]:
    """Run (or resume) one learner for ``iterations``, checkpointing after each.

    Returns:
        ``(history, initial_true_return)``: one row per iteration with the true return of the
        policy after it, and the initial policy's true return.
    """
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / CHECKPOINT
    state = load_checkpoint(path) if resume else None
    stored = learner.store is not None and not learner.store.is_empty()
    if state is None and (path.exists() or stored) and not resume:
        raise RunDirectoryError(
            f"{run_dir} already holds a run; pass resume=true to continue it, or use another run_dir"
        )
    if state is not None:
        learner.load_state_dict(state["learner"])
        history, initial = state["history"], state["initial_true_return"]
        if learner.iteration > iterations:
            raise RunDirectoryError(
                f"iterations={iterations} is below the {learner.iteration} this run has done; "
                f"pass iterations>={learner.iteration}"
            )
    else:
        history, initial = [], learner.evaluate()
    logger = RunLogger(run_dir, purge_step=learner.iteration if state is not None else None)
    bar = progress_bar(iterations, initial=learner.iteration, desc=tag, enabled=progress)
    try:
        while learner.iteration < iterations:
            asked_before = learner.num_queries
            stats = learner.step()
            stats.true_return = learner.evaluate()
            history.append(_history_row(stats))
            step = stats.iteration
            scalars = {
                "return/true": stats.true_return,
                "return/predicted": stats.predicted_return,
                "queries/total": stats.queries,
                "queries/new_ratings": stats.new_ratings,
                "queries/new_comparisons": stats.new_comparisons,
                "queries/ratings": stats.rating_queries,
                "queries/comparisons": stats.comparison_queries,
                "queries/effort": stats.effort,
                "reps/eta": stats.eta,
                "reps/kl": stats.reps_kl,
                "policy/kl": stats.policy_kl,
                "policy/entropy": stats.entropy,
                **{f"gp/{k}": v for k, v in stats.hyperparameters.items()},
            }
            if learner.model is not None and learner.num_queries > asked_before:
                scalars["gp/log_marginal_likelihood"] = _log_marginal_likelihood(learner.model)
            logger.scalars(scalars, step)
            _log_questions(logger, learner, asked_before, stats.true_return)
            # a deep kernel's training curve, and its embedding of the library in the projector
            log_reward_model(
                logger,
                learner,
                step,
                embedding=bool(plot_every) and (step % plot_every == 0 or learner.iteration == iterations),
            )
            if plot_every and (step % plot_every == 0 or learner.iteration == iterations):
                batch = learner.rollouts[learner.library.rollout_ids[learner.batches[-1][1]]]
                logger.figure("rollouts", learner.task.plot(batch), step)
            atomic_save({"learner": learner.state_dict(), "history": history, "initial_true_return": initial}, path)
            if on_iteration is not None:
                on_iteration(learner, stats)
            bar.set_postfix(ret=f"{stats.true_return:.3f}", queries=stats.queries, refresh=False)
            bar.update(1)
    finally:
        bar.close()
        logger.close()
    return history, initial


def model_factory_of(config: ActiveExperiment) -> Callable[[Tensor, Tensor], RewardGP]:
    """``(outcomes, ratings) -> RewardGP`` for ``config.model`` with ``config.model_options``."""
    from rewardgp.models.registry import build_model

    options = dict(config.model_options)
    if config.model == "gp":
        options.setdefault("ard", config.ard)
    return lambda outcomes, ratings: build_model(config.model, outcomes, ratings, **options)


def run(
    config: ActiveExperiment,
    *,
    task: Any = None,
    rater: Any = None,
    acquisition_factory: AcquisitionFactory | None = None,
    model_factory: Callable[[Tensor, Tensor], RewardGP] | None = None,
    store: RatingStore | None = None,
    reward_model: RewardGP | None = None,
    on_iteration: Callable[[ActiveRewardLearner, IterationStats], None] | None = None,
) -> ActiveResult:
    """A full run: the learner, the oracle with the same seed, ``summary.json``.

    Everything goes to ``config.run_dir``: TensorBoard events, a checkpoint after every
    iteration, the rating store ``ratings.sqlite`` (every rollout, question and answer, before
    the learner uses it), the reward model as it stands (``reward_model.pt``), ``summary.json``,
    ``history.json`` and the oracle under ``oracle/``. The run directory is bound to the
    configuration (:meth:`ActiveExperiment.bound`) and locked while the run is live.

    Args:
        config: The run.
        task: A task object to use instead of building ``config.task`` (``config.task`` is then
            only its label).
        rater: Likewise, a rater object instead of ``config.rater``.
        acquisition_factory: Your own acquisition ``(model, best_f) -> AcquisitionFunction``,
            used instead of ``config.acquisition``, which is then only recorded (to name it in
            the summary, register it: ``ACQUISITIONS.register("mine")`` in :mod:`rewardgp.acquisition`).
        model_factory: Your own reward model ``(outcomes, ratings) -> RewardGP`` (unfitted);
            ``None``: ``config.model``. A resumed run rebuilds its model through it.
        store: The rating store (default: ``run_dir/ratings.sqlite``, opened and closed here).
        reward_model: A fitted reward model to start from instead of loading ``config.reward_model``.
        on_iteration: Called after each learner iteration, after its checkpoint.

    Raises:
        RunStopped: The run stopped early (the rater ran out of input, a person closed the
            page, Ctrl-C); everything so far is saved and ``resume=True`` continues it.
        ValueError: A resume that changes a bound key or shrinks ``iterations``, or a
            ``run_dir`` in use by another process.
    """
    from rewardgp.models.io import load_reward_model, save_reward_model, saveable

    run_dir = Path(config.run_dir)
    torch.set_num_threads(config.threads)
    start = time.perf_counter()
    with RunDirectory(run_dir, resume=config.resume) as directory:
        config = _as_bound_likelihood(config, read_binding(run_dir) if config.resume else None)
        settings = {k: getattr(config, k) for k in ("iterations", "oracle", "plot_every")}
        check_binding(directory, config.bound(), settings=settings)
        task = make_task(config) if task is None else task
        if config.outcomes == "raw" and not isinstance(task, RawOutcomes):
            task = RawOutcomes(task)
        own_rater = rater is None  # a rater given is started and closed by its owner
        rater = make_rater(config, task) if own_rater else rater
        if reward_model is None and config.reward_model is not None:
            reward_model = load_reward_model(config.reward_model)
        own_gp = config.model != "gp" or bool(config.model_options)
        reward_gp = own_gp or model_factory is not None or isinstance(reward_model, RewardGP)
        feedback_model = config.uses_feedback_model(scale_known=rater_scale(rater) is not None, reward_gp=reward_gp)
        if (feedback_model or isinstance(reward_model, FeedbackGP)) and own_gp:
            raise ValueError(
                f"model={config.model!r} is a RewardGP of ratings read as Gaussian; feedback={config.feedback}, "
                f"likelihood={config.likelihood} (or a FeedbackGP to start from) learns a FeedbackGP: pass "
                "feedback=ratings likelihood=gaussian, or model=gp"
            )
        if model_factory is None and reward_model is None and not feedback_model:
            model_factory = model_factory_of(config)
        loop = config.loop()

        def save_model(learner: ActiveRewardLearner, stats: IterationStats) -> None:
            if learner.model is not None and saveable(learner.model):
                save_reward_model(learner.model, run_dir / REWARD_MODEL)
            if on_iteration is not None:
                on_iteration(learner, stats)

        human = own_rater and hasattr(rater, "start") and hasattr(rater, "close")
        own_store = store is None
        store = RatingStore(run_dir / STORE) if own_store else store
        try:
            if human:
                rater.start()
            store.bind_run(config=asdict(loop), seed=config.seed, iterations=config.iterations)
            learner = ActiveRewardLearner(
                task,
                rater,
                loop,
                seed=config.seed,
                store=store,
                reward_model=reward_model,
                acquisition_factory=acquisition_factory,
                model_factory=model_factory,
            )
            history, initial = _stoppable(
                lambda: run_learner(
                    learner,
                    iterations=config.iterations,
                    run_dir=run_dir,
                    resume=config.resume,
                    tag=config.label,
                    plot_every=config.plot_every,
                    progress=config.progress,
                    on_iteration=save_model,
                ),
                run_dir,
            )
        finally:
            if own_store:
                store.close()
            if human:
                rater.close(linger_s=1.0)
        oracle_history = None
        if config.oracle and config.mode != "oracle":
            oracle_loop = ActiveConfig(**{**asdict(loop), "mode": "oracle"})
            oracle_learner = ActiveRewardLearner(task, None, oracle_loop, seed=config.seed)
            oracle_history, _ = _stoppable(
                lambda: run_learner(
                    oracle_learner,
                    iterations=config.iterations,
                    run_dir=run_dir / "oracle",
                    resume=config.resume,
                    tag="oracle",
                    plot_every=0,
                    progress=config.progress,
                ),
                run_dir,
            )
        summary = _summarize(config, learner, history, initial, oracle_history)
        write_json(run_dir / "summary.json", summary.to_json())
        write_json(run_dir / "history.json", {"learner": history, "oracle": oracle_history})
        write_json(run_dir / "timing.json", {"seconds_this_session": time.perf_counter() - start})
        with RunLogger(run_dir) as logger:
            metrics = {
                "final/true_return": summary.true_return,
                "final/queries": float(summary.queries),
                "final/gap_closed": summary.gap_closed if summary.gap_closed is not None else math.nan,
            }
            logger.hparams(hparams_of(config), metrics)
    return ActiveResult(
        summary=summary, history=history, oracle_history=oracle_history, learner=learner, run_dir=run_dir
    )


def _as_bound_likelihood(config: ActiveExperiment, binding: dict[str, Any] | None) -> ActiveExperiment:
    """``config`` resuming a run bound without ``likelihood`` (started with ``gaussian``, the default
    before ``auto``): with ``likelihood=auto`` it goes on reading ratings as Gaussian, as it started."""
    if binding is None or "likelihood" in binding or config.likelihood != "auto":
        return config
    return replace(config, likelihood="gaussian")


def _stoppable(work: Callable[[], Any], run_dir: Path) -> Any:
    """Run ``work``; a rater out of input or Ctrl-C becomes :class:`RunStopped` (all saved)."""
    from rewardgp.raters.human import RaterClosed

    try:
        return work()
    except RaterClosed as err:
        raise RunStopped(run_dir, f"the rater stopped: {err}") from err
    except KeyboardInterrupt as err:
        raise RunStopped(run_dir, "interrupted (Ctrl-C)", interrupted=True) from err


def hparams_of(config: ActiveExperiment) -> dict[str, Any]:
    """Every key of the configuration, for TensorBoard's HParams tab (lists and dicts as text)."""
    return {k: v for k, v in asdict(config).items() if k not in ("run_dir", "resume", "progress", "threads")}


def _summarize(
    config: ActiveExperiment,
    learner: ActiveRewardLearner,
    history: list[dict[str, Any]],
    initial: float,
    oracle_history: list[dict[str, Any]] | None,
) -> ActiveSummary:
    final = history[-1]["true_return"]
    oracle_final = oracle_history[-1]["true_return"] if oracle_history else None
    if config.mode == "oracle":
        oracle_final = final
    gap = ratings = to_90 = None
    if oracle_final is not None and oracle_final != initial:
        gap = (final - initial) / (oracle_final - initial)
        ratings = ratings_to_close(history, initial=initial, target=oracle_final)
        to_90 = ratings_to_close(history, initial=initial, target=oracle_final, fraction=0.9)
    return ActiveSummary(
        acquisition=config.label,
        threshold=config.threshold,
        seed=config.seed,
        iterations=len(history),
        queries=learner.num_queries,
        ratings=learner.library.num_rated,
        initial_true_return=initial,
        true_return=final,
        oracle_true_return=oracle_final,
        gap_closed=gap,
        ratings_to_95=ratings,
        queries_to_90=to_90,
        feedback=config.feedback,
        likelihood=learner.likelihood,
        rating_queries=len(learner.ratings),
        comparison_queries=len(learner.comparisons),
        effort=learner.effort,
        candidates=config.candidates,
        top_k=config.top_k,
        config=asdict(config.loop()),
        mode=config.mode,
        task=config.task,
        rater=config.rater,
        model=config.model,
        experiment={k: v for k, v in asdict(config).items() if k not in UNBOUND_KEYS - {"iterations"}},
    )


__all__ = [
    "MODES",
    "ActiveExperiment",
    "ActiveResult",
    "ActiveSummary",
    "default_run_dir",
    "hparams_of",
    "ratings_to_close",
    "run",
    "run_learner",
]
