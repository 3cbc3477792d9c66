"""Active reward learning (Daniel et al. 2014, Table I): the loop.

Per iteration: sample contexts and parameters from the policy, execute them, add their
outcomes to the library; then the reward update (nominate o+ by the acquisition function
and ask the rater while the lambda rule says so, refitting the GP after each rating); then
the REPS policy update on the GP's posterior mean. The robot never sees the true reward:
only the oracle mode (``mode="oracle"``) updates on it, as a ceiling.

Which outcomes are candidates. The paper's "library of observed outcomes" leaves open
whether o+ is sought among all outcomes so far or only among the rollouts the next policy
update will weigh. Both are here (``candidates="all"`` is the rule as written,
``"current"`` restricts it to this iteration's rollouts), and ``top_k`` applies the lambda
test to the best k of the acquisition instead of the argmax alone;
``benchmarks/active_reward.py`` measures them and the default is the best (see the README).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import torch
from botorch.acquisition import AcquisitionFunction
from torch import Tensor

from rewardgp._seeds import eval_contexts_stream, eval_noise_stream
from rewardgp.acquisition import (
    Acquisition,
    AcquisitionFactory,
    FactoryAcquisition,
    Nominee,
    OutcomeLibrary,
    RandomScores,
    evaluate_on,
    incumbent,
    make_acquisition,
    select_query,
)
from rewardgp.acquisition.pairs import (
    PairNominee,
    bounded_rating_information,
    comparison_information,
    rating_information,
    select_pair,
)
from rewardgp.acquisition.selection import PolicyUpdate
from rewardgp.models import RewardGP
from rewardgp.models.feedback_gp import BoundedRatings, Comparisons, FeedbackGP, Ratings
from rewardgp.policy import EpisodicREPS, LinearGaussianPolicy, mixture_log_importance, reps_weights, reps_weights_batch
from rewardgp.raters import asker
from rewardgp.raters.feedback import ABOUT_EQUAL, COMPARISON_ANSWERS, SECOND_BETTER, Comparison, Rating
from rewardgp.raters.store import RatingStore
from rewardgp.tasks.base import EpisodicTask, Rollouts

#: The loop's modes: ``active`` asks about the acquisition function's nominee under the lambda rule,
#: ``random`` about a random candidate under the same rule, ``all`` rates every rollout and
#: ``oracle`` updates on the true reward. Modes are not acquisition functions.
MODES = ("active", "random", "all", "oracle")
CANDIDATE_CHOICES = ("all", "current")
#: What the learner asks: ratings only (the papers'), comparisons only, or either, chosen per
#: question by expected information per unit of effort (:mod:`rewardgp.acquisition.pairs`).
FEEDBACKS = ("ratings", "comparisons", "mixed")
#: How ratings are read: ``gaussian`` (exact values, the papers'), ``bounded`` (clipped and
#: rounded on the rater's scale, :class:`~rewardgp.models.feedback_gp.BoundedRatings`), ``auto``
#: (the default: bounded where the rater's scale is known and the run can learn a FeedbackGP,
#: :func:`resolve_likelihood`).
LIKELIHOODS = ("auto", "gaussian", "bounded")
#: What the lambda rule measures an uncertainty against: ``noise`` (the papers': the rater's noise)
#: or ``update`` (also the policy update's temperature, :class:`~rewardgp.acquisition.selection.PolicyUpdate`).
LAMBDA_RULES = ("noise", "update")
#: The acquisition's best candidates that the pair selection pairs with each other and the incumbent.
PAIR_POOL = 5
#: Keys a checkpoint written before feedback kinds lacks, with the values that reproduce it.
_PRE_FEEDBACK = {"feedback": "ratings", "rating_cost": 1.0, "comparison_cost": 1.0}


@dataclass(frozen=True)
class ActiveConfig:
    """How the loop learns. Defaults are the configuration the benchmark shows best.

    Attributes:
        mode: ``active`` (ask about the acquisition function's nominee while the lambda rule
            says so), ``random`` (a random nominee, same lambda rule), ``all`` (rate every
            rollout) or ``oracle`` (REPS on the true reward, no ratings).
        acquisition: With ``mode="active"``: an acquisition function's name (``pi``,
            ``log_pi``, ``ei``, ``log_ei``, ``ucb``, ``hedge``, ``epd``), an import path
            ``module:attribute`` of your own factory ``(model, best_f) -> AcquisitionFunction``,
            or the label of the ``acquisition_factory`` given to the learner.
        threshold: lambda: ask only if sigma(o+)/sigma_n > lambda.
        candidates: ``"current"`` (this iteration's rollouts) or ``"all"`` (the library).
        top_k: The lambda test looks at the k best nominees, not just the argmax.
        rollouts_per_iteration: N, rollouts sampled per policy update.
        max_queries_per_iteration: A cap on questions per iteration.
        initial_ratings: Random rollouts of the first iteration rated before a GP exists.
        ucb_beta: UCB's beta.
        hedge_eta: GP-Hedge's learning rate.
        epsilon: REPS's KL bound.
        reuse: Iterations of samples each policy update weighs (1: only the fresh ones).
        covariance: ``"full"`` or ``"diagonal"`` covariance re-estimation.
        shrinkage: Covariance learning rate complement (0: plain weighted ML).
        entropy_bound: Largest entropy loss per update (nats), or ``None``.
        ard: One GP lengthscale per outcome dimension.
        refit_limit: Above this many ratings the GP keeps its hyperparameters and is only
            conditioned on the new ratings, a rank update (the ``all`` baseline rates
            thousands of rollouts).
        eval_rollouts: Fresh rollouts per evaluation of the true return.
        feedback: What the rater is asked: ``ratings`` (one rollout's rating), ``comparisons``
            (which of two rollouts is better) or ``mixed`` (per question, the kind of higher
            expected information per unit of effort). The initial questions of ``comparisons``
            compare random rollouts of the first iteration.
        likelihood: How ratings are read: ``auto`` (the default: bounded where the rater's scale
            is known, ``rater_scale`` or a person, and Gaussian elsewhere, so without a scale the
            papers' loop is unchanged; ``benchmarks/feedback_kinds.py`` measured it, see the
            README; Gaussian too where the run needs a RewardGP: ``acquisition=epd``, a model or
            ``model_factory`` of your own, a RewardGP to start from, mode ``all``), ``gaussian`` (as exact
            values, the papers' model :class:`~rewardgp.models.RewardGP`) or ``bounded`` (clipped
            at and rounded to the rater's scale). A resumed run reads ratings as its checkpoint
            did (one written with ``gaussian``, the default before ``auto``, stays Gaussian).
            Anything but ratings read as Gaussian learns a :class:`~rewardgp.models.feedback_gp.FeedbackGP`.
        rating_cost: A person's effort for one rating (any unit, > 0).
        comparison_cost: A person's effort for one comparison (same unit).
        lambda_rule: ``noise`` (the papers' rule: ask while sigma(o+)/sigma_n > lambda; the
            default) or ``update``: ask only while also the policy update could resolve the
            answer, ``sigma_w(o+) / max(sigma_n, eta) > lambda``, with ``sigma_w`` the posterior
            sd of f(o+) minus the REPS-weighted mean reward of the samples the update weighs and
            eta REPS's temperature (comparisons: ``sd(d) / max(s, eta) > lambda``);
            :mod:`rewardgp.acquisition.selection`, measured in ``benchmarks/feedback_kinds.py``.
    """

    mode: str = "active"
    acquisition: str = "ucb"
    threshold: float = 1.5
    candidates: str = "current"
    top_k: int = 1
    rollouts_per_iteration: int = 30
    max_queries_per_iteration: int = 5
    initial_ratings: int = 2
    ucb_beta: float = 2.0
    hedge_eta: float = 1.0
    epsilon: float = 0.5
    reuse: int = 5
    covariance: str = "diagonal"
    shrinkage: float = 0.0
    entropy_bound: float | None = 0.3
    ard: bool = False
    refit_limit: int = 500
    eval_rollouts: int = 100
    feedback: str = "ratings"
    likelihood: str = "auto"
    rating_cost: float = 1.0
    comparison_cost: float = 1.0
    lambda_rule: str = "noise"

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}; got {self.mode!r}")
        if self.acquisition in MODES:
            raise ValueError(
                f"acquisition={self.acquisition!r} is a mode of the loop, not an acquisition function: "
                f"pass mode={self.acquisition!r}"
            )
        if self.candidates not in CANDIDATE_CHOICES:
            raise ValueError(f"candidates must be one of {CANDIDATE_CHOICES}; got {self.candidates!r}")
        if self.threshold < 0:
            raise ValueError(f"threshold must be >= 0; got {self.threshold}")
        for name in ("top_k", "rollouts_per_iteration", "reuse", "eval_rollouts"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1; got {getattr(self, name)}")
        if self.rollouts_per_iteration < 2:
            raise ValueError(f"rollouts_per_iteration must be >= 2; got {self.rollouts_per_iteration}")
        if self.initial_ratings < 2 and self.mode != "oracle":
            raise ValueError(f"initial_ratings must be >= 2 (a GP needs two ratings); got {self.initial_ratings}")
        if self.max_queries_per_iteration < 0:
            raise ValueError(f"max_queries_per_iteration must be >= 0; got {self.max_queries_per_iteration}")
        if self.feedback not in FEEDBACKS:
            raise ValueError(f"feedback must be one of {FEEDBACKS}; got {self.feedback!r}")
        if self.likelihood not in LIKELIHOODS:
            raise ValueError(f"likelihood must be one of {LIKELIHOODS}; got {self.likelihood!r}")
        if self.lambda_rule not in LAMBDA_RULES:
            raise ValueError(f"lambda_rule must be one of {LAMBDA_RULES}; got {self.lambda_rule!r}")
        for name in ("rating_cost", "comparison_cost"):
            value = getattr(self, name)
            if (
                isinstance(value, bool)
                or not isinstance(value, int | float)
                or not (math.isfinite(value) and value > 0)
            ):
                raise ValueError(f"{name} must be a finite number > 0; got {value!r}")
        if self.feedback != "ratings" and self.mode in ("random", "all"):
            raise ValueError(
                f"feedback={self.feedback!r} needs mode=active (mode={self.mode!r} rates rollouts); "
                "pass feedback=ratings or mode=active"
            )
        if self.uses_feedback_model() and self.acquisition == "epd" and self.mode == "active":
            raise ValueError(
                f"acquisition=epd conditions a RewardGP on fantasy ratings; feedback={self.feedback!r}, "
                f"likelihood={self.likelihood!r} learns a FeedbackGP: pick another acquisition (ucb, ei, pi, hedge)"
            )

    def uses_feedback_model(self, *, scale_known: bool = False, reward_gp: bool = False) -> bool:
        """Whether the reward model is a :class:`~rewardgp.models.feedback_gp.FeedbackGP` (anything
        but ratings read as Gaussian), given whether the rater's scale is known and whether the
        run's reward model is a RewardGP of the caller's (``reward_gp``: a model or model factory
        of your own, a RewardGP to start from)."""
        return self.feedback != "ratings" or self.resolved_likelihood(scale_known=scale_known, reward_gp=reward_gp) == (
            "bounded"
        )

    def resolved_likelihood(self, *, scale_known: bool, reward_gp: bool = False) -> str:
        """:func:`resolve_likelihood` of this configuration. ``acquisition=epd`` (in mode active) needs
        Gaussian ratings, and so does mode ``all`` under ``auto``: the baseline rates every rollout,
        thousands, which a RewardGP takes by rank updates and a FeedbackGP by a new Laplace solve."""
        gaussian_only = reward_gp or self.mode == "all" or (self.acquisition == "epd" and self.mode == "active")
        return resolve_likelihood(self.likelihood, scale_known=scale_known, gaussian_only=gaussian_only)


def resolve_likelihood(likelihood: str, *, scale_known: bool, gaussian_only: bool = False) -> str:
    """``gaussian`` or ``bounded``: ``auto`` is bounded where the rater's scale is known, unless
    the run needs ratings read as Gaussian (``gaussian_only``: a RewardGP of the caller's, or
    ``acquisition=epd``, which conditions a RewardGP on fantasy ratings); then Gaussian, as
    everywhere without a scale. ``gaussian`` and ``bounded`` are what they say."""
    if likelihood == "auto":
        return "bounded" if scale_known and not gaussian_only else "gaussian"
    return likelihood


def rater_scale(rater: object) -> tuple[float, float, float | None] | None:
    """``(low, high, step)`` of the scale a rater rates on, or ``None`` where it is not known.

    A person's :class:`~rewardgp.raters.human.RatingScale` (``scale``), a programmed expert's
    ``scale`` pair with its ``rounding`` (whole marks: step 1), or ``None``.
    """
    scale = getattr(rater, "scale", None)
    if scale is None:
        return None
    if all(hasattr(scale, name) for name in ("low", "high", "step")):
        return float(scale.low), float(scale.high), None if scale.step is None else float(scale.step)
    low, high = (float(v) for v in scale)
    return low, high, 1.0 if getattr(rater, "rounding", False) else None


#: Why an iteration's reward update stopped asking (:attr:`IterationStats.stop_reason`).
STOP_REASONS = {
    "query budget": "max_queries_per_iteration questions were asked (or it is 0)",
    "certain": "o+, the acquisition's argmax, is known well enough: sigma(o+)/sigma_n <= lambda "
    "(comparisons: every new pair of the pool has sd(f(a) - f(b))/s <= lambda)",
    "compared": "comparisons: every pair of the acquisition's best candidates and the incumbent was compared",
    "rated": "o+ is rated already (with top_k > 1: none of the k best is unrated and uncertain)",
    "no candidates": "every candidate outcome was skipped by the rater",
    "too few ratings for a GP": "the initial ratings were skipped, so no reward model exists yet",
    "all rated": "mode all: every rollout of the iteration was rated",
    "oracle": "mode oracle: no questions, REPS weighs the true reward",
}


@dataclass
class IterationStats:
    """What one iteration did (:meth:`ActiveRewardLearner.step` or :meth:`~ActiveRewardLearner.observe`).

    Attributes:
        iteration: The iteration's number, from 0 (the policy update it ends with is the
            ``iteration + 1``-th).
        queries: Questions asked in the whole run so far, this iteration's included (skipped
            ones count), ratings and comparisons.
        new_ratings: Ratings given in this iteration (skipped questions do not count).
        predicted_return: Mean reward of this iteration's rollouts as the policy update saw
            it: the reward model's posterior mean (the true reward in mode ``oracle``).
        true_return: The mean true reward of the updated policy; ``None`` as the learner
            returns it (the protocol's :func:`~rewardgp.experiments.active.run_learner`
            fills it in by :meth:`ActiveRewardLearner.evaluate`; a real robot has no true reward).
        eta: REPS's temperature, the multiplier of its KL bound, in the units of the rewards
            (Peters et al. 2010; :mod:`rewardgp.policy.reps`).
        reps_kl: ``KL(p || q)`` of the REPS sample weights from the samples' distribution,
            ``epsilon`` at an interior optimum of the dual.
        policy_kl: ``E_s KL(new || old)`` of the updated policy from the previous one over
            the weighed contexts.
        entropy: The updated policy's entropy (nats).
        entropy_scaled: Whether the entropy bound scaled the covariance up (the entropy
            fell by more than ``entropy_bound``).
        stop_reason: Why the reward update stopped asking, a key of :data:`STOP_REASONS`.
        hyperparameters: The reward model's hyperparameters after the update
            (``signal_std``, ``noise_std``, ``lengthscale_mean``; only ``noise_std`` for a
            kernel without one lengthscale per outcome; a FeedbackGP's comparison noise
            ``comparison_std`` and tie band too); empty without a model.
        new_comparisons: Comparisons answered in this iteration (skipped ones do not count).
        rating_queries: Rating questions asked in the whole run so far.
        comparison_queries: Comparison questions asked in the whole run so far.
        effort: A person's effort spent so far: ``rating_cost`` per rating question plus
            ``comparison_cost`` per comparison question.
    """

    iteration: int
    queries: int
    new_ratings: int
    predicted_return: float
    true_return: float | None
    eta: float
    reps_kl: float
    policy_kl: float
    entropy: float
    entropy_scaled: bool
    stop_reason: str
    hyperparameters: dict[str, float] = field(default_factory=dict)
    new_comparisons: int = 0
    rating_queries: int = 0
    comparison_queries: int = 0
    effort: float = 0.0


class ActiveRewardLearner:
    """The loop of Table I over a task, a rater and an upper-level policy.

    Args:
        task: The episodic task (never asked for its true reward except by the oracle,
            the evaluation and a programmed rater).
        rater: Something with ``rate(rollouts) -> n ratings`` (``nan`` = skipped).
        config: The loop's configuration.
        seed: Seeds the learning generator; the evaluation uses its own fixed stream.
        store: The run's :class:`~rewardgp.raters.store.RatingStore`, or ``None``. With a store,
            every executed rollout is recorded there, every question is asked through it and
            every answer committed to it before the learner uses it; a resumed learner
            re-executing an interrupted iteration gets the answers given before from the store
            instead of asking again.
        reward_model: A fitted reward model to start from (reward transfer, e.g. one learned on
            another object and loaded by :func:`rewardgp.models.io.load_reward_model`), or
            ``None``. Its training ratings stay in every refit, before this run's own; no
            initial ratings are asked, and with ``max_queries_per_iteration=0`` the policy
            learns from it alone. A resumed learner must be given the same model.
        acquisition_factory: Your own acquisition, ``(model, best_f) -> AcquisitionFunction``
            (any BoTorch acquisition function over ``b x 1 x d`` outcomes), e.g.
            ``lambda m, f: qUpperConfidenceBound(m, beta=4.0)``; ``config.acquisition`` is then
            only its label. ``None``: ``config.acquisition`` names it.
        model_factory: ``(outcomes, ratings) -> RewardGP``, an unfitted reward model, e.g. with
            your own GPyTorch kernel (``RewardGP(o, r, covar_module=...)``), a
            :class:`~rewardgp.models.DeepKernelRewardGP` or a registered model by name
            (:func:`rewardgp.models.build_model`); refits keep its configuration
            (:meth:`RewardGP.refit`) and a resumed learner rebuilds its model through it.
            ``None``: the paper's squared exponential.
    """

    def __init__(
        self,
        task: EpisodicTask,
        rater: Any,
        config: ActiveConfig,
        *,
        seed: int = 0,
        store: RatingStore | None = None,
        reward_model: RewardGP | None = None,
        acquisition_factory: AcquisitionFactory | None = None,
        model_factory: Callable[[Tensor, Tensor], RewardGP] | None = None,
    ) -> None:
        if reward_model is not None:
            _check_reward_model(reward_model, task)
        scale = rater_scale(rater) if config.mode != "oracle" else None
        own_gp = model_factory is not None or isinstance(reward_model, RewardGP)
        #: How ratings are read, ``gaussian`` or ``bounded`` (``config.likelihood`` resolved).
        self.likelihood = config.resolved_likelihood(scale_known=scale is not None, reward_gp=own_gp)
        if self.likelihood == "bounded" and scale is None:
            raise ValueError(
                "likelihood=bounded needs the rater's scale (rater_scale=[low,high], or a rater with a scale "
                f"attribute); {asker.rater_name(rater)} has none: pass likelihood=gaussian"
            )
        #: The bounded likelihood's ``(low, high, step)``, else ``None``.
        self.scale = scale if self.likelihood == "bounded" else None
        #: Whether the reward model is a FeedbackGP (anything but ratings read as Gaussian).
        self.feedback_model = config.mode != "oracle" and (
            config.feedback != "ratings" or self.scale is not None or isinstance(reward_model, FeedbackGP)
        )
        if self.feedback_model:
            _check_feedback_setup(config, rater, reward_model=reward_model, model_factory=model_factory)
        self.acquisition_factory = acquisition_factory
        self.model_factory = model_factory
        self.task = task
        self.rater = rater
        self.store = store
        self.config = config
        self.seed = seed
        self.generator = torch.Generator().manual_seed(seed)
        W0, Sigma0 = task.initial_policy()
        self.policy = LinearGaussianPolicy(weights=W0, covariance=Sigma0)
        self.reps = EpisodicREPS(
            epsilon=config.epsilon,
            covariance=config.covariance,
            shrinkage=config.shrinkage,
            entropy_bound=config.entropy_bound,
        )
        self.library = OutcomeLibrary(task.outcome_dim, dtype=W0.dtype, device=W0.device)
        self.rollouts: Rollouts | None = None
        self.model: RewardGP | None = reward_model
        self.reward_model = reward_model
        self.acquisition: Acquisition | None = None
        if acquisition_factory is not None:
            self.acquisition = FactoryAcquisition(acquisition_factory)
        elif config.mode == "active":
            self.acquisition = make_acquisition(
                config.acquisition, beta=config.ucb_beta, eta=config.hedge_eta, generator=self.generator
            )
        self.ratings: list[Rating] = []
        self.comparisons: list[Comparison] = []
        #: ``"rating"`` or ``"comparison"`` per question, in the order asked.
        self.question_kinds: list[str] = []
        self.skipped: set[int] = set()
        self._model_points = torch.zeros(0, dtype=torch.long)  # a FeedbackGP's points (library indices)
        if self.feedback_model and isinstance(reward_model, FeedbackGP):
            _check_transfer(reward_model, self.scale)
        self.batches: list[tuple[LinearGaussianPolicy, Tensor]] = []  # (policy that drew, library indices)
        self.iteration = 0
        self._eval_contexts_drawn: Tensor | None = None

    @property
    def _eval_contexts(self) -> Tensor:
        """The evaluation's contexts, drawn from their own stream when first needed (a task
        whose rollouts run elsewhere need not sample contexts)."""
        if self._eval_contexts_drawn is None:
            self._eval_contexts_drawn = self.task.sample_contexts(
                self.config.eval_rollouts, generator=eval_contexts_stream(self.seed)
            )
        return self._eval_contexts_drawn

    # ------------------------------------------------------------------ queries
    @property
    def num_queries(self) -> int:
        """Questions asked so far, ratings and comparisons (skipped ones included)."""
        return len(self.ratings) + len(self.comparisons)

    @property
    def effort(self) -> float:
        """A person's effort spent so far (``rating_cost`` per rating, ``comparison_cost`` per comparison)."""
        return self.config.rating_cost * len(self.ratings) + self.config.comparison_cost * len(self.comparisons)

    def questions(self) -> list[Rating | Comparison]:
        """Every answer, ratings and comparisons, in the order the questions were asked."""
        kinds = {"rating": iter(self.ratings), "comparison": iter(self.comparisons)}
        return [next(kinds[kind]) for kind in self.question_kinds]

    def _compared(self) -> set[tuple[int, int]]:
        """Library index pairs ``(i, j)``, ``i < j``, compared so far (skipped ones included)."""
        index = self._index_of_rollouts()
        pairs = set()
        for c in self.comparisons:
            i, j = index[c.first_id], index[c.second_id]
            pairs.add((min(i, j), max(i, j)))
        return pairs

    def _index_of_rollouts(self) -> dict[int, int]:
        return {int(r): i for i, r in enumerate(self.library.rollout_ids.tolist())}

    def _ask(self, indices: Tensor, *, kind: str, nominee: Nominee | None = None) -> int:
        """Ask the rater about library entries; every answer is recorded before use.

        With a store the learner keeps the answers as the store committed them; without one it
        records them itself (:meth:`_unstored_rating`).
        """
        rollout_ids = self.library.rollout_ids[indices]
        rollouts = self.rollouts[rollout_ids]
        acquisition_value = nominee.acquisition_value if nominee is not None else math.nan
        ratio = nominee.ratio if nominee is not None else math.nan
        if self.store is None:
            values = torch.as_tensor(self.rater.rate(rollouts), dtype=self.library.dtype).reshape(-1)
            if values.shape[0] != indices.numel():
                raise ValueError(f"the rater returned {values.shape[0]} ratings for {indices.numel()} rollouts")
            ratings = [
                self._unstored_rating(
                    index,
                    iteration=self.iteration,
                    kind=kind,
                    value=float(values[j]),
                    acquisition_value=acquisition_value,
                    ratio=ratio,
                )
                for j, index in enumerate(indices.tolist())
            ]
        else:
            ratings = asker.ask_ratings(
                self.store,
                self.rater,
                rollouts,
                rollout_ids=rollout_ids,
                iteration=self.iteration,
                kind=kind,
                acquisition_value=acquisition_value,
                ratio=ratio,
            )
            values = torch.tensor([r.value for r in ratings], dtype=torch.float64).to(self.library.dtype)
        given = 0
        for j, index in enumerate(indices.tolist()):
            self.ratings.append(ratings[j])
            self.question_kinds.append("rating")
            value = float(values[j])
            if math.isnan(value):
                self.skipped.add(index)
            else:
                self.library.rate(index, value)
                given += 1
        return given

    def _ask_pairs(self, first: Tensor, second: Tensor, *, kind: str, nominee: PairNominee | None = None) -> int:
        """Ask the rater to compare library entries ``first[k]`` and ``second[k]``; every answer is
        recorded before use (with a store, committed there first). Returns the answers given."""
        first_ids = self.library.rollout_ids[first]
        second_ids = self.library.rollout_ids[second]
        left, right = self.rollouts[first_ids], self.rollouts[second_ids]
        acquisition_value = nominee.acquisition_value if nominee is not None else math.nan
        ratio = nominee.ratio if nominee is not None else math.nan
        if self.store is None:
            answers = torch.as_tensor(self.rater.compare(left, right), dtype=torch.float64).reshape(-1)
            if answers.shape[0] != first.numel():
                raise ValueError(f"the rater returned {answers.shape[0]} answers for {first.numel()} comparisons")
            bad = ~(torch.isnan(answers) | torch.isin(answers, torch.tensor(COMPARISON_ANSWERS, dtype=torch.float64)))
            if bool(bad.any()):
                k = int(bad.nonzero()[0, 0])
                raise ValueError(
                    f"a comparison's answer must be 1 (first better), -1 (second better), 0 (about equal) "
                    f"or nan (skipped); the rater returned {float(answers[k])} at index {k}"
                )
            comparisons = [
                self._unstored_comparison(
                    int(a),
                    int(b),
                    iteration=self.iteration,
                    kind=kind,
                    answer=float(answers[k]),
                    acquisition_value=acquisition_value,
                    ratio=ratio,
                )
                for k, (a, b) in enumerate(zip(first.tolist(), second.tolist(), strict=True))
            ]
        else:
            comparisons = asker.ask_comparisons(
                self.store,
                self.rater,
                left,
                right,
                first_ids=first_ids,
                second_ids=second_ids,
                iteration=self.iteration,
                kind=kind,
                acquisition_value=acquisition_value,
                ratio=ratio,
            )
        for comparison in comparisons:
            self.comparisons.append(comparison)
            self.question_kinds.append("comparison")
        return sum(not c.skipped for c in comparisons)

    def _unstored_comparison(
        self,
        first: int,
        second: int,
        *,
        iteration: int,
        kind: str,
        answer: float,
        acquisition_value: float,
        ratio: float,
    ) -> Comparison:
        """The comparison of library entries ``first`` and ``second`` where no store records it
        (no question id, no time: the same seed gives the same checkpoints)."""
        return Comparison(
            query_id=None,
            first_id=int(self.library.rollout_ids[first]),
            second_id=int(self.library.rollout_ids[second]),
            iteration=iteration,
            kind=kind,
            answer=answer,
            rater=asker.rater_name(self.rater),
            time=math.nan,
            first_outcome=tuple(self.library.outcomes[first].tolist()),
            second_outcome=tuple(self.library.outcomes[second].tolist()),
            acquisition_value=acquisition_value,
            ratio=ratio,
        )

    def _unstored_rating(
        self, index: int, *, iteration: int, kind: str, value: float, acquisition_value: float, ratio: float
    ) -> Rating:
        """The rating of library entry ``index`` where no store records it: no question id and no
        time, so that the same seed gives the same ratings (and checkpoints)."""
        return Rating(
            query_id=None,
            rollout_id=int(self.library.rollout_ids[index]),
            iteration=iteration,
            kind=kind,
            value=value,
            rater=asker.rater_name(self.rater),
            time=math.nan,
            outcome=tuple(self.library.outcomes[index].tolist()),
            acquisition_value=acquisition_value,
            ratio=ratio,
        )

    def _training_data(self) -> tuple[Tensor, Tensor]:
        """The rated outcomes and ratings a refit uses: a transferred model's first, then this run's."""
        outcomes, ratings = self.library.rated_data()
        if self.reward_model is None:
            return outcomes, ratings
        prior_outcomes = self.reward_model.outcomes.to(outcomes)
        return torch.cat([prior_outcomes, outcomes]), torch.cat([self.reward_model.ratings.to(ratings), ratings])

    def _feedback_data(self) -> tuple[Tensor, dict[str, Any]] | None:
        """A FeedbackGP's data: the library indices of its points (every rated or compared outcome,
        in library order) and its feedback (``ratings`` or ``bounded``, ``comparisons``); ``None``
        while fewer than two outcomes were answered about. A transferred FeedbackGP's points come
        first (:meth:`_feedback_outcomes`) and its feedback stays in every refit, before this run's;
        with it, ``None`` until this run has an answer."""
        library = self.library
        used = library.rated.clone()
        pairs, ties = [], []
        index = self._index_of_rollouts()
        for c in self.comparisons:
            if c.skipped:
                continue
            i, j = index[c.first_id], index[c.second_id]
            pairs.append((j, i) if c.answer == SECOND_BETTER else (i, j))
            ties.append(c.answer == ABOUT_EQUAL)
            used[i] = used[j] = True
        points = used.nonzero().squeeze(-1)
        transferred = self.reward_model if isinstance(self.reward_model, FeedbackGP) else None
        offset = 0 if transferred is None else transferred.points.shape[0]
        if points.numel() + offset < 2 or points.numel() == 0:
            return None
        position = torch.full((len(library),), -1, dtype=torch.long, device=library.device)
        position[points] = offset + torch.arange(points.numel(), device=library.device)
        rated = library.rated[points]
        feedback: dict[str, Any] = {}
        if bool(rated.any()):
            at, values = offset + rated.nonzero().squeeze(-1), library.ratings[points][rated]
            if self.scale is None:
                feedback["ratings"] = Ratings(at, values)
            else:
                low, high, step = self.scale
                feedback["bounded"] = BoundedRatings(at, values, low=low, high=high, step=step)
        if pairs:
            feedback["comparisons"] = Comparisons(
                position[torch.tensor(pairs, dtype=torch.long, device=library.device)],
                ties=torch.tensor(ties, dtype=torch.bool, device=library.device),
            )
        if transferred is not None:
            feedback = _merged_feedback(transferred.feedback, feedback, device=library.device)
        return points, feedback

    def _feedback_outcomes(self, points: Tensor) -> Tensor:
        """The FeedbackGP's points: a transferred FeedbackGP's, then ``library.outcomes[points]``."""
        outcomes = self.library.outcomes[points]
        if isinstance(self.reward_model, FeedbackGP):
            return torch.cat([self.reward_model.points.to(outcomes), outcomes])
        return outcomes

    def _new_feedback_model(self, points: Tensor, feedback: dict[str, Any]) -> FeedbackGP:
        """An unfitted FeedbackGP on :meth:`_feedback_outcomes`: the construction a resume repeats
        (a transferred FeedbackGP's configuration, else the paper's kernel)."""
        outcomes = self._feedback_outcomes(points)
        if isinstance(self.reward_model, FeedbackGP):
            return self.reward_model.new_like(outcomes, **feedback)
        return FeedbackGP(outcomes, ard=self.config.ard, **feedback)

    def _refit_feedback_model(self) -> None:
        data = self._feedback_data()
        if data is None:
            return
        points, feedback = data
        outcomes = self._feedback_outcomes(points)
        if self.model is None:
            self.model = self._new_feedback_model(points, feedback).fit()
        elif self.model.num_observations >= self.config.refit_limit:  # keep the hyperparameters
            self.model = self.model.with_feedback(outcomes, **feedback)
        else:
            self.model = self.model.refit(outcomes, **feedback)
        self._model_points = points

    def _refit(self) -> None:
        if self.feedback_model:
            self._refit_feedback_model()
            return
        outcomes, ratings = self._training_data()
        if outcomes.shape[0] < 2:
            return
        if self.model is None:
            self.model = self._new_model(outcomes, ratings).fit()
            return
        # The model is a function of (ratings, previous hyperparameters), so a resumed run
        # rebuilds exactly the same one.
        if outcomes.shape[0] > self.config.refit_limit:
            seen = self.model.outcomes.shape[0]
            if torch.equal(outcomes[:seen], self.model.outcomes) and torch.equal(ratings[:seen], self.model.ratings):
                # Condition on the new ratings only: a rank update of the cached solves.
                self.model = (
                    self.model.add_ratings(outcomes[seen:], ratings[seen:]) if seen < len(ratings) else self.model
                )
            else:
                self.model = self.model.with_data(outcomes, ratings)
                self.model.eval()
        else:
            self.model = self._with_library(self.model).refit(outcomes, ratings)

    def _with_library(self, model: RewardGP) -> RewardGP:
        """``model``, handed the library's outcomes (rated or not) first if it learns from unrated
        rollouts too (it has ``observe_unrated(outcomes n x d)``, e.g.
        :class:`~rewardgp.models.sequence.PretrainedDeepKernelRewardGP`); any other model as it is."""
        if hasattr(model, "observe_unrated"):
            model.observe_unrated(self.library.outcomes)
        return model

    def _new_model(self, outcomes: Tensor, ratings: Tensor) -> RewardGP:
        """An unfitted reward model on ``(outcomes, ratings)``: the same construction a resume repeats."""
        if self.reward_model is not None:
            return self._with_library(self.reward_model.new_like(outcomes, ratings))
        if self.model_factory is not None:
            return self._with_library(self.model_factory(outcomes, ratings))
        return RewardGP(outcomes, ratings, ard=self.config.ard)

    def _acquisition(self, candidates: Tensor, weights_fn: Any) -> AcquisitionFunction:
        model = self.model
        if self.config.mode == "random":
            return RandomScores(model, generator=self.generator)
        trained = self.model.points if self.feedback_model else self._training_data()[0]
        return self.acquisition(
            model,
            incumbent(model, trained),
            candidates=self.library.outcomes[candidates],
            batch=self.library.outcomes[self._batch_indices()],
            weights_fn=weights_fn,
        )

    def _candidates(self) -> Tensor:
        mask = torch.ones(len(self.library), dtype=torch.bool)
        if self.config.candidates == "current":
            mask &= self.library.iterations == self.iteration
        if self.skipped:
            mask[list(self.skipped)] = False
        return mask

    def _reward_update(self, weights_fn: Any) -> tuple[int, int, str]:
        cfg = self.config
        asked = new = 0
        current = (self.library.iterations == self.iteration).nonzero().squeeze(-1)
        if cfg.mode == "all":
            todo = current[~self.library.rated[current]]
            new += self._ask(todo, kind="all")
            self._refit()
            return todo.numel(), new, "all rated"
        if self.model is None:
            if cfg.feedback == "comparisons":  # random disjoint pairs of this iteration's rollouts
                pick = current[torch.randperm(current.numel(), generator=self.generator)[: 2 * cfg.initial_ratings]]
                first, second = pick[0 : 2 * (pick.numel() // 2) : 2], pick[1::2]
                new += self._ask_pairs(first, second, kind="initial")
                asked += first.numel()
            else:
                pick = current[torch.randperm(current.numel(), generator=self.generator)[: cfg.initial_ratings]]
                new += self._ask(pick, kind="initial")
                asked += pick.numel()
            self._refit()
            if self.model is None:
                return asked, new, "too few ratings for a GP"
        reason = "query budget"
        for _ in range(cfg.max_queries_per_iteration):
            candidates = self._candidates()
            acquisition = self._acquisition(candidates, weights_fn)
            if cfg.feedback != "ratings":
                choice, reason_now = self._choose(acquisition, candidates, update=self._policy_update())
                if choice is None:
                    reason = reason_now
                    break
                if isinstance(choice, PairNominee):
                    new += self._ask_pairs(
                        torch.tensor([choice.first]), torch.tensor([choice.second]), kind="query", nominee=choice
                    )
                else:
                    new += self._ask(torch.tensor([choice.index]), kind="query", nominee=choice)
                asked += 1
                self._refit()
                if self.acquisition is not None:
                    self.acquisition.update(self.model)
                continue
            selection = select_query(
                self.model,
                self.library,
                acquisition,
                threshold=cfg.threshold,
                candidates=candidates,
                top_k=cfg.top_k,
                scale=self.scale,
                update=self._policy_update(),
            )
            if selection.nominee is None:
                reason = selection.reason
                break
            new += self._ask(torch.tensor([selection.nominee.index]), kind="query", nominee=selection.nominee)
            asked += 1
            self._refit()
            if self.acquisition is not None:
                self.acquisition.update(self.model)
        return asked, new, reason

    def _policy_update(self) -> PolicyUpdate | None:
        """With ``lambda_rule="update"``: the samples the next policy update weighs, their REPS
        weights and temperature under the model's mean as it stands; else ``None``."""
        if self.config.lambda_rule != "update":
            return None
        weigh = self._batch_indices()
        rewards = self.model.predict(self.library.outcomes[weigh])[0]
        features = self._features_and_parameters(weigh)[0]
        solved = reps_weights(
            rewards, features, epsilon=self.config.epsilon, log_importance=self._log_importance(weigh)
        )
        return PolicyUpdate(self.library.outcomes[weigh], solved.weights, max(solved.eta, 1e-12))

    def _choose(
        self, acquisition: AcquisitionFunction, candidates: Tensor, *, update: PolicyUpdate | None = None
    ) -> tuple[Nominee | PairNominee | None, str]:
        """The next question of ``feedback=comparisons|mixed``, or ``None`` and why none.

        The rating nominee is :func:`~rewardgp.acquisition.select_query`'s; the pair is
        :func:`~rewardgp.acquisition.pairs.select_pair`'s among the acquisition's
        :data:`PAIR_POOL` best candidates and the incumbent (the model's best-predicted answered
        outcome). With both, the one of higher mutual information with f per unit of effort.
        """
        cfg, model, library = self.config, self.model, self.library
        rating = None
        reasons = []
        if cfg.feedback == "mixed":
            selection = select_query(
                model,
                library,
                acquisition,
                threshold=cfg.threshold,
                candidates=candidates,
                top_k=cfg.top_k,
                scale=self.scale,
                update=update,
            )
            rating = selection.nominee
            reasons.append(selection.reason)
        index = candidates.nonzero().squeeze(-1)
        if index.numel() == 0:
            return rating, "no candidates" if rating is None else "query"
        values = evaluate_on(acquisition, library.outcomes[index])
        top = index[torch.argsort(values, descending=True, stable=True)[:PAIR_POOL]]
        points = self._model_points  # this run's answered outcomes (a transferred model's are not in the library)
        if points.numel():
            best = points[int(torch.argmax(model.predict(library.outcomes[points])[0]))]
            top = torch.cat([top, best.reshape(1)])
        selection = select_pair(
            model,
            library,
            top,
            noise_std=float(model.comparison_noise),
            threshold=cfg.threshold,
            asked=self._compared(),
            temperature=None if update is None else update.temperature,
        )
        pair = selection.nominee
        reasons.append(selection.reason)
        if pair is None and rating is None:
            return None, "certain" if "certain" in reasons else reasons[0]
        if pair is None or rating is None:
            return (pair if rating is None else rating), "query"
        return (pair if self._information(pair) > self._information(rating) else rating), "query"

    def _information(self, nominee: Nominee | PairNominee) -> float:
        """Mutual information (nats) of the question's answer and f, per unit of effort."""
        like = {"dtype": self.library.dtype, "device": self.library.device}
        if isinstance(nominee, PairNominee):
            info = comparison_information(
                torch.tensor([nominee.mean], **like),
                torch.tensor([nominee.std**2], **like),
                noise_std=float(self.model.comparison_noise),
                tie_band=float(self.model.tie_band),
            )
            return float(info) / self.config.comparison_cost
        variance = torch.tensor([nominee.std**2], **like)
        if self.scale is None:
            info = rating_information(variance, nominee.noise_std)
        else:
            low, high, step = self.scale
            mean = self.model.predict(nominee.outcome.reshape(1, -1))[0]
            info = bounded_rating_information(
                mean, variance, noise_std=nominee.noise_std, low=low, high=high, step=step
            )
        return float(info) / self.config.rating_cost

    # ------------------------------------------------------------------ policy
    def _batch_indices(self) -> Tensor:
        return torch.cat([indices for _, indices in self.batches[-self.config.reuse :]])

    def _features_and_parameters(self, indices: Tensor) -> tuple[Tensor, Tensor]:
        rollouts = self.rollouts[self.library.rollout_ids[indices]]
        return self.task.context_features(rollouts.contexts), rollouts.parameters

    def _log_importance(self, indices: Tensor) -> Tensor | None:
        recent = self.batches[-self.config.reuse :]
        if len(recent) == 1:
            return None
        features, parameters = self._features_and_parameters(indices)
        return mixture_log_importance(
            self.policy, [b for b, _ in recent], [i.numel() for _, i in recent], features, parameters
        )

    def rewards_for(self, indices: Tensor) -> Tensor:
        """The rewards the policy update uses: the GP mean (the true reward for the oracle)."""
        if self.config.mode == "oracle":
            return self.task.true_reward(self.rollouts[self.library.rollout_ids[indices]])
        return self.model.predict(self.library.outcomes[indices])[0]

    # ------------------------------------------------------------------ the loop
    def step(self) -> IterationStats:
        """One iteration of Table I: :meth:`propose`, execute on the task, :meth:`observe`.

        Returns:
            What the iteration did (``true_return`` is ``None``: see :class:`IterationStats`).
        """
        contexts, parameters = self.propose()
        return self.observe(self.task.execute(contexts, parameters))

    def propose(self, contexts: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """The rollouts the next iteration executes: the first half of :meth:`step`.

        Draws from the learning generator; the learner is otherwise unchanged, so that a
        caller who executes the rollouts elsewhere (:mod:`rewardgp.experiments.asktell`)
        passes them to :meth:`observe`.

        Args:
            contexts: ``n x c`` contexts to execute in, or ``None`` to draw
                ``rollouts_per_iteration`` from the task.

        Returns:
            ``(contexts n x c, parameters n x p)``, the parameters drawn from the policy.
        """
        if contexts is None:
            contexts = self.task.sample_contexts(self.config.rollouts_per_iteration, generator=self.generator)
        features = self.task.context_features(contexts)
        return contexts, self.policy.sample(features, generator=self.generator)

    def observe(self, batch: Rollouts) -> IterationStats:
        """The rest of an iteration on the executed ``batch``: the second half of :meth:`step`.

        The batch joins the library (and the store), the reward update asks the rater while
        the lambda rule says so, and REPS updates the policy on the reward model's mean.

        Args:
            batch: The rollouts of the parameters :meth:`propose` gave, executed.

        Returns:
            What the iteration did (``true_return`` is ``None``: see :class:`IterationStats`).
        """
        cfg = self.config
        start = int(self.library.rollout_ids.max()) + 1 if len(self.library) else 0
        ids = torch.arange(start, start + len(batch))
        indices = self.library.add(batch.outcomes.to(self.library.dtype), iteration=self.iteration, rollout_ids=ids)
        if self.store is not None:
            self.store.record_rollouts(batch, rollout_ids=ids, iteration=self.iteration)
        self.rollouts = batch if self.rollouts is None else Rollouts.cat([self.rollouts, batch])
        self.batches.append((self.policy, indices))
        self.batches = self.batches[-cfg.reuse :]

        weigh = self._batch_indices()
        weigh_features, weigh_parameters = self._features_and_parameters(weigh)
        log_importance = self._log_importance(weigh)

        def weights_fn(rewards: Tensor) -> Tensor:
            return reps_weights_batch(rewards, weigh_features, epsilon=cfg.epsilon, log_importance=log_importance)

        rated_before = self.library.num_rated
        compared_before = sum(not c.skipped for c in self.comparisons)
        if cfg.mode == "oracle":
            reason = "oracle"
        else:
            _, _, reason = self._reward_update(weights_fn)
        rewards = self.rewards_for(weigh)
        update = self.reps.update(self.policy, weigh_features, weigh_parameters, rewards, log_importance=log_importance)
        self.policy = update.policy
        hyper: dict[str, float] = {}
        if self.model is not None:
            hyper = _hyperparameter_log(self.model)
        stats = IterationStats(
            iteration=self.iteration,
            queries=self.num_queries,
            new_ratings=self.library.num_rated - rated_before,
            predicted_return=float(rewards[-len(batch) :].mean()),
            true_return=None,
            eta=update.weights.eta,
            reps_kl=update.weights.kl,
            policy_kl=update.policy_kl,
            entropy=update.entropy,
            entropy_scaled=update.entropy_scaled,
            stop_reason=reason,
            hyperparameters=hyper,
            new_comparisons=sum(not c.skipped for c in self.comparisons) - compared_before,
            rating_queries=len(self.ratings),
            comparison_queries=len(self.comparisons),
            effort=self.effort,
        )
        self.iteration += 1
        return stats

    def evaluate(self, policy: LinearGaussianPolicy | None = None) -> float:
        """Mean true reward of ``policy`` (default: the current one) over fresh rollouts.

        The contexts and the sampling noise come from a fixed evaluation stream, the same at
        every call, so that returns of different policies are compared on common random
        numbers and the learning stream is never touched.
        """
        policy = policy or self.policy
        g = eval_noise_stream(self.seed)
        features = self.task.context_features(self._eval_contexts)
        with torch.no_grad():
            rollouts = self.task.execute(self._eval_contexts, policy.sample(features, generator=g))
            return float(self.task.true_reward(rollouts).mean())

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Everything a resumed run needs to continue exactly as an uninterrupted one."""
        return {
            "config": asdict(self.config),
            "seed": self.seed,
            "iteration": self.iteration,
            "generator": self.generator.get_state(),
            "policy": (self.policy.weights, self.policy.covariance),
            "library": self.library.state_dict(),
            "rollouts": None if self.rollouts is None else self.rollouts.state_dict(),
            "model": None if self.model is None else self._model_state(),
            "acquisition": None if self.acquisition is None else self.acquisition.state_dict(),
            "ratings": [r.state_dict() for r in self.ratings],
            "comparisons": [c.state_dict() for c in self.comparisons],
            "question_kinds": list(self.question_kinds),
            "likelihood": self.likelihood,
            "skipped": sorted(self.skipped),
            "batches": [((b.weights, b.covariance), i) for b, i in self.batches],
            "rater": self.rater.state_dict() if hasattr(self.rater, "state_dict") else None,
            "reward_model_ratings": _transferred_count(self.reward_model),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict`; the config must match."""
        saved, mine = dict(state["config"]), asdict(self.config)
        if "feedback" not in saved:  # written before feedback kinds: Gaussian ratings
            if mine["feedback"] != "ratings" or mine["likelihood"] == "bounded":
                raise ValueError(
                    "the checkpoint was written before feedback kinds and likelihoods, with ratings read as "
                    "Gaussian; resume it with feedback=ratings likelihood=gaussian (or auto)"
                )
            saved.update({**_PRE_FEEDBACK, "likelihood": "gaussian"})
        saved.setdefault("lambda_rule", "noise")  # written before the key: the papers' rule
        read = state.get("likelihood", "gaussian")
        if mine["likelihood"] == "auto" and saved["likelihood"] in ("gaussian", "auto") and read == "gaussian":
            # A run that read ratings as Gaussian (likelihood=gaussian, the default before auto, or
            # auto without a scale) goes on doing so: auto is resolved when a run starts.
            saved["likelihood"] = "auto"
            self._read_ratings_as_gaussian()
        if saved != mine:
            raise ValueError("the checkpoint was written with another configuration; start a new run_dir")
        if read != self.likelihood:
            raise ValueError(
                f"the checkpoint read ratings as {state.get('likelihood', 'gaussian')}; this learner reads them as "
                f"{self.likelihood} (the rater's scale differs): resume with the same rater"
            )
        mine = _transferred_count(self.reward_model)
        if state.get("reward_model_ratings") != mine:
            raise ValueError(
                f"the checkpoint started from a reward model with {state.get('reward_model_ratings')} ratings; "
                f"this learner was given one with {mine}: resume with the same reward_model"
            )
        self.seed = state["seed"]
        self.iteration = state["iteration"]
        self.generator.set_state(state["generator"])
        self.policy = LinearGaussianPolicy(*state["policy"])
        self.library = OutcomeLibrary.from_state_dict(state["library"])
        self.rollouts = None if state["rollouts"] is None else Rollouts.from_state_dict(state["rollouts"])
        self.comparisons = [Comparison.from_state_dict(c) for c in state.get("comparisons", [])]
        if self.store is not None:  # before a model is built on them: a store of another run is named as such
            self.store.verify_library(self.library, iteration=self.iteration)
            self.store.verify_comparisons(self.comparisons, iteration=self.iteration)
        self.model = None
        self._model_points = torch.zeros(0, dtype=torch.long)
        if state["model"] is not None and self.feedback_model:
            data = self._feedback_data()
            if data is None:  # no answer yet: the transferred model as it was given
                self.model = self.reward_model
            else:
                self.model = self._new_feedback_model(*data)
                self.model.load_checkpoint(state["model"])
                self._model_points = data[0]
        elif state["model"] is not None:
            self.model = self._new_model(*self._training_data())
            self.model.load_state_dict(state["model"])
            self.model.eval()
        if self.acquisition is not None and state["acquisition"] is not None:
            self.acquisition.load_state_dict(state["acquisition"])
        self.skipped = set(state["skipped"])
        self.batches = [(LinearGaussianPolicy(*p), i) for p, i in state["batches"]]
        if state.get("rater") is not None and hasattr(self.rater, "load_state_dict"):
            self.rater.load_state_dict(state["rater"])
        self.ratings = self._ratings_from_checkpoint(state["ratings"])
        self.question_kinds = list(state.get("question_kinds", ["rating"] * len(self.ratings)))

    def _read_ratings_as_gaussian(self) -> None:
        """Read ratings as exact values from now on (a resumed run whose checkpoint did)."""
        self.likelihood, self.scale = "gaussian", None
        self.feedback_model = self.config.mode != "oracle" and (
            self.config.feedback != "ratings" or isinstance(self.reward_model, FeedbackGP)
        )

    def _model_state(self) -> dict[str, Any]:
        """The reward model as a checkpoint keeps it (a FeedbackGP's with its posterior as computed)."""
        return self.model.checkpoint() if isinstance(self.model, FeedbackGP) else self.model.state_dict()

    def _ratings_from_checkpoint(self, entries: list[dict[str, Any]]) -> list[Rating]:
        """The ratings a checkpoint holds (:meth:`Rating.state_dict`).

        A checkpoint written before a rating carried its question, rater and outcome has only
        ``iteration, rollout_id, value, acquisition_value, ratio, kind``: each is completed from
        the store's record of that answer, or without a store from the library's outcome and the
        rater's name.
        """
        if all("outcome" in entry for entry in entries):
            return [Rating.from_state_dict(entry) for entry in entries]
        stored = {} if self.store is None else {r.rollout_id: r for r in self.store.ratings()}
        return [
            stored.get(int(entry["rollout_id"]))
            or self._unstored_rating(
                self.library.index_of(entry["rollout_id"]),
                iteration=int(entry["iteration"]),
                kind=entry["kind"],
                value=float(entry["value"]),
                acquisition_value=float(entry["acquisition_value"]),
                ratio=float(entry["ratio"]),
            )
            for entry in entries
        ]


def _check_reward_model(model: Any, task: EpisodicTask) -> None:
    if not isinstance(model, RewardGP | FeedbackGP):
        raise ValueError(f"reward_model must be a fitted RewardGP or FeedbackGP; got {type(model).__name__}")
    if model.outcome_dim != task.outcome_dim:
        raise ValueError(
            f"reward_model must model the task's {task.outcome_dim} outcome features; got {model.outcome_dim}"
        )


def _transferred_count(model: RewardGP | FeedbackGP | None) -> int | None:
    """The observations a transferred reward model holds (a checkpoint records it), or ``None``."""
    if model is None:
        return None
    return model.num_observations if isinstance(model, FeedbackGP) else int(model.ratings.numel())


def _check_transfer(model: FeedbackGP, scale: tuple[float, float, float | None] | None) -> None:
    """A transferred FeedbackGP's bounded ratings and this run's must be on one scale (one likelihood)."""
    bounded = model.feedback["bounded"]
    if bounded is None or scale is None:
        return
    theirs = (float(bounded.low), float(bounded.high), None if bounded.step is None else float(bounded.step))
    if theirs != tuple(scale):
        raise ValueError(
            f"the reward_model's bounded ratings are on the scale (low, high, step) = {theirs}, this run's on {scale}: "
            "rate on the same scale, or pass likelihood=gaussian"
        )


def _merged_feedback(old: dict[str, Any], new: dict[str, Any], *, device: torch.device) -> dict[str, Any]:
    """A transferred FeedbackGP's feedback (indices into its points) followed by this run's (whose
    indices already count the transferred points), kind by kind."""
    merged: dict[str, Any] = {}
    for kind in ("ratings", "bounded", "comparisons"):
        a, b = old.get(kind), new.get(kind)
        if a is None or b is None:
            given = a if b is None else b
            if given is not None:
                merged[kind] = given
            continue
        if kind == "comparisons":
            ties_a = torch.zeros(len(a.pairs), dtype=torch.bool) if a.ties is None else torch.as_tensor(a.ties)
            merged[kind] = Comparisons(
                torch.cat([torch.as_tensor(a.pairs).to(device), b.pairs]),
                ties=torch.cat([ties_a.to(device), b.ties]),
            )
            continue
        indices = torch.cat([torch.as_tensor(a.indices).to(device), b.indices])
        values = torch.cat([torch.as_tensor(a.values).to(b.values), b.values])
        merged[kind] = Ratings(indices, values) if kind == "ratings" else replace(b, indices=indices, values=values)
    return merged


def _hyperparameter_log(model: RewardGP) -> dict[str, float]:
    """The GP hyperparameters to log; only the noise for kernels without one lengthscale per outcome
    (a deep kernel's lengthscales live in its feature space)."""
    extra = {}
    if isinstance(model, FeedbackGP):
        extra = {"comparison_std": float(model.comparison_noise), "tie_band": float(model.tie_band)}
    try:
        h = model.hyperparameters()
    except (TypeError, RuntimeError):
        return {"noise_std": float(model.noise_std), **extra}
    return {
        "signal_std": h.signal_std,
        "noise_std": h.noise_std,
        "lengthscale_mean": float(h.lengthscale.mean()),
        **extra,
    }


def _check_feedback_setup(
    config: ActiveConfig, rater: Any, *, reward_model: RewardGP | None, model_factory: Callable[..., Any] | None
) -> None:
    """What a FeedbackGP learner refuses, before anything runs."""
    what = f"feedback={config.feedback}, likelihood={config.likelihood}"
    if config.feedback != "ratings" and not asker.can_compare(rater):
        raise ValueError(
            f"feedback={config.feedback!r} asks for comparisons, and {asker.rater_name(rater)} cannot compare "
            "two rollouts: pass feedback=ratings, or give it compare(first, second)"
        )
    if isinstance(reward_model, RewardGP):
        raise ValueError(
            f"this reward_model to start from is a RewardGP of ratings read as Gaussian; {what} learns a FeedbackGP: "
            "start from a FeedbackGP's file (a run with comparisons or a rater's scale saves one), or pass "
            "feedback=ratings likelihood=gaussian"
        )
    if model_factory is not None:
        raise ValueError(
            f"model_factory builds a RewardGP from ratings; {what} learns a FeedbackGP (its kernel: the "
            "paper's squared exponential, ard=true for one lengthscale per outcome)"
        )
    if config.acquisition == "epd" and config.mode == "active":
        raise ValueError(
            f"acquisition=epd conditions a RewardGP on fantasy ratings; {what} learns a FeedbackGP: "
            "pick another acquisition (ucb, ei, pi, hedge)"
        )
