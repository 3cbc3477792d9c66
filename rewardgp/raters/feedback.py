"""Questions and answers: what the store records, a person sees and the learner keeps.

A :class:`Query` is put to a rater (Daniel et al. 2014, Table I, "query the expert"): a rating
question about one rollout, or a comparison question about two (``second_rollout_id`` set). A
:class:`Rating` answers a rating question with what it answered, a :class:`Comparison` a
comparison question with one of the codes :data:`FIRST_BETTER`, :data:`SECOND_BETTER`,
:data:`ABOUT_EQUAL` (``nan``: skipped), the codes a
:class:`~rewardgp.models.feedback_gp.Comparisons` likelihood reads. The store
(:mod:`rewardgp.raters.store`) returns both, a :class:`~rewardgp.raters.human.HumanRater` is
shown a ``Query``, and :class:`~rewardgp.active.ActiveRewardLearner` keeps a ``Rating`` per
question, in its checkpoint as :meth:`Rating.state_dict`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

KINDS = ("initial", "query", "all", "imported")
_INT64_MAX = 2**63 - 1

#: A comparison's answer: the first (left) rollout is better.
FIRST_BETTER = 1.0
#: A comparison's answer: the second (right) rollout is better.
SECOND_BETTER = -1.0
#: A comparison's answer: the two are about equal.
ABOUT_EQUAL = 0.0
#: The answers a comparison may have (``nan``, skipped, besides).
COMPARISON_ANSWERS = (FIRST_BETTER, SECOND_BETTER, ABOUT_EQUAL)


@dataclass(frozen=True)
class Query:
    """One question, as asked and stored: a rating of one rollout, or a comparison of two.

    Attributes:
        query_id: The store's id of the question (increasing in the order asked, one sequence for
            both kinds of question; an answer names it).
        rollout_id: The rollout asked about (of a comparison, the first, shown on the left).
        iteration: The learner's iteration (policy update) in which it is asked.
        kind: ``"initial"`` (before the reward model exists), ``"query"`` (the acquisition
            function nominated it), ``"all"`` (or ``"imported"``).
        number: Its position among all questions of the run, from 1.
        status: ``"open"``, ``"answered"`` or ``"skipped"``.
        asked: When it was first asked (Unix seconds; ``nan`` when no store recorded it).
        acquisition_value: u(o+) when nominated (``nan`` for initial and ``all`` questions).
        ratio: sigma(o+)/sigma_n when nominated (``nan`` likewise).
        expected: How many questions the learner expects to ask in all, when it is shown to a
            person (``None``: not known).
        at_most: The most it can ask under its configuration, when it is shown to a person
            (``None``: not known).
        second_rollout_id: ``None`` for a rating question; for a comparison question, the
            second rollout (shown on the right).
    """

    query_id: int
    rollout_id: int
    iteration: int
    kind: str
    number: int
    status: str = "open"
    asked: float = math.nan
    acquisition_value: float = math.nan
    ratio: float = math.nan
    expected: int | None = None
    at_most: int | None = None
    second_rollout_id: int | None = None

    @property
    def is_comparison(self) -> bool:
        """Whether it asks to compare two rollouts (``second_rollout_id`` set) rather than rate one."""
        return self.second_rollout_id is not None

    def progress(self) -> str:
        """``"question 3 of about 20 (at most 202)"``."""
        text = f"question {self.number}"
        if self.expected is not None:
            text += f" of about {self.expected}"
        if self.at_most is not None:
            text += f" (at most {self.at_most})"
        return text


@dataclass(frozen=True)
class Rating:
    """One answer with what it answered.

    Attributes:
        query_id: The question answered (``None`` when no store numbered it).
        rollout_id: The rated rollout.
        iteration: The iteration the question was asked in.
        kind: Why it was asked (see :class:`Query`).
        value: The rating, ``nan`` when the rater skipped it.
        rater: Who answered (``"web"``, ``"terminal"``, a programmed rater's class name...).
        time: When the answer was committed (Unix seconds; ``nan`` when no store recorded it,
            so that a run without a store is the same for the same seed).
        outcome: ``d`` outcome features of the rated rollout.
        acquisition_value: u(o+) when it was nominated (``nan`` for initial and ``all`` ratings).
        ratio: sigma(o+)/sigma_n when it was asked (``nan`` likewise).
    """

    query_id: int | None
    rollout_id: int
    iteration: int
    kind: str
    value: float
    rater: str
    time: float
    outcome: tuple[float, ...]
    acquisition_value: float = math.nan
    ratio: float = math.nan

    def validate(self) -> None:
        """Check every field's type and range (an answer from outside, before it is stored).

        Raises:
            ValueError: ``"field 'iteration': must be ..."``, naming the first bad field.
        """
        for name in ("query_id", "rollout_id", "iteration"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= _INT64_MAX:
                raise ValueError(f"field {name!r}: must be an integer from 0 to 2**63 - 1; got {value!r}")
        if self.kind not in KINDS:
            raise ValueError(f"field 'kind': must be one of {KINDS}; got {self.kind!r}")
        if not _is_number(self.value) or math.isinf(self.value):
            raise ValueError(f"field 'value': must be a finite number (or nan: skipped); got {self.value!r}")
        if not isinstance(self.rater, str) or not self.rater:
            raise ValueError(f"field 'rater': must be a non-empty name; got {self.rater!r}")
        if not _is_number(self.time) or not math.isfinite(self.time):
            raise ValueError(f"field 'time': must be a finite number of seconds; got {self.time!r}")
        _check_outcome("outcome", self.outcome)
        for name in ("acquisition_value", "ratio"):
            value = getattr(self, name)
            if not _is_number(value) or math.isinf(value):
                raise ValueError(f"field {name!r}: must be a finite number (or nan: not nominated); got {value!r}")

    def state_dict(self) -> dict[str, Any]:
        """The fields as plain values (the outcome a list of floats), for a checkpoint."""
        return {**asdict(self), "outcome": [float(v) for v in self.outcome]}

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> Rating:
        """The rating a :meth:`state_dict` holds."""
        return cls(**{**state, "outcome": tuple(float(v) for v in state["outcome"])})


def _is_number(x: object) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


@dataclass(frozen=True)
class Comparison:
    """One answer to a comparison question with what it compared.

    Attributes:
        query_id: The question answered (``None`` when no store numbered it).
        first_id: The first rollout (shown on the left).
        second_id: The second rollout (shown on the right); never ``first_id``.
        iteration: The iteration the question was asked in.
        kind: Why it was asked (see :class:`Query`).
        answer: :data:`FIRST_BETTER` (1), :data:`SECOND_BETTER` (-1), :data:`ABOUT_EQUAL` (0),
            or ``nan`` when the rater skipped it.
        rater: Who answered.
        time: When the answer was committed (Unix seconds; ``nan`` when no store recorded it).
        first_outcome: ``d`` outcome features of the first rollout.
        second_outcome: ``d`` outcome features of the second rollout.
        acquisition_value: The acquisition value of the pair when it was nominated, else ``nan``.
        ratio: The lambda rule's ratio (the learner's uncertainty about the asked quantity
            over the noise) when it was nominated, else ``nan``.
    """

    query_id: int | None
    first_id: int
    second_id: int
    iteration: int
    kind: str
    answer: float
    rater: str
    time: float
    first_outcome: tuple[float, ...]
    second_outcome: tuple[float, ...]
    acquisition_value: float = math.nan
    ratio: float = math.nan

    @property
    def skipped(self) -> bool:
        """Whether the rater skipped the question (``answer`` is ``nan``)."""
        return _is_number(self.answer) and math.isnan(self.answer)

    def validate(self) -> None:
        """Check every field's type and range (an answer from outside, before it is stored).

        Raises:
            ValueError: ``"field 'answer': must be ..."``, naming the first bad field.
        """
        for name in ("query_id", "first_id", "second_id", "iteration"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= _INT64_MAX:
                raise ValueError(f"field {name!r}: must be an integer from 0 to 2**63 - 1; got {value!r}")
        if self.first_id == self.second_id:
            raise ValueError(
                f"field 'second_id': must differ from first_id (a rollout is not compared with itself); "
                f"got {self.second_id!r}"
            )
        if self.kind not in KINDS:
            raise ValueError(f"field 'kind': must be one of {KINDS}; got {self.kind!r}")
        if not _is_number(self.answer) or not (math.isnan(self.answer) or self.answer in COMPARISON_ANSWERS):
            raise ValueError(
                "field 'answer': must be 1 (first better), -1 (second better), 0 (about equal) or nan (skipped); "
                f"got {self.answer!r}"
            )
        if not isinstance(self.rater, str) or not self.rater:
            raise ValueError(f"field 'rater': must be a non-empty name; got {self.rater!r}")
        if not _is_number(self.time) or not math.isfinite(self.time):
            raise ValueError(f"field 'time': must be a finite number of seconds; got {self.time!r}")
        for name in ("first_outcome", "second_outcome"):
            _check_outcome(name, getattr(self, name))
        if len(self.first_outcome) != len(self.second_outcome):
            raise ValueError(
                f"field 'second_outcome': must have as many features as first_outcome ({len(self.first_outcome)}); "
                f"got {len(self.second_outcome)}"
            )
        for name in ("acquisition_value", "ratio"):
            value = getattr(self, name)
            if not _is_number(value) or math.isinf(value):
                raise ValueError(f"field {name!r}: must be a finite number (or nan: not nominated); got {value!r}")

    def state_dict(self) -> dict[str, Any]:
        """The fields as plain values (the outcomes lists of floats), for a checkpoint."""
        return {
            **asdict(self),
            "first_outcome": [float(v) for v in self.first_outcome],
            "second_outcome": [float(v) for v in self.second_outcome],
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> Comparison:
        """The comparison a :meth:`state_dict` holds."""
        return cls(
            **{
                **state,
                "first_outcome": tuple(float(v) for v in state["first_outcome"]),
                "second_outcome": tuple(float(v) for v in state["second_outcome"]),
            }
        )


def comparison_code(value: Any, *, query_id: Any = None) -> float:
    """``value`` as a comparison's answer code (1, -1, 0, or ``nan``: skipped), or a ``ValueError`` saying why not."""
    where = "" if query_id is None else f" for query {query_id}"
    ok = isinstance(value, int | float) and not isinstance(value, bool)
    if not ok or not (math.isnan(value) or value in COMPARISON_ANSWERS):
        raise ValueError(
            "a comparison's answer must be 1 (first better), -1 (second better), 0 (about equal) or nan "
            f"(skipped); got {value!r}{where}"
        )
    return float(value)


def _check_outcome(name: str, outcome: object) -> None:
    if not isinstance(outcome, tuple) or not outcome or not all(_is_number(v) and math.isfinite(v) for v in outcome):
        raise ValueError(f"field {name!r}: must be one or more finite numbers; got {outcome!r}")
