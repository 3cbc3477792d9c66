"""What the terminal and the web rater share: the scale, the question, the animation.

A person rates one rollout at a time. The learner's asker (:func:`rewardgp.raters.asker.ask`)
hands a :class:`HumanRater` one rollout with its :class:`~rewardgp.raters.feedback.Query`
(which question of how many, why it is asked) and commits each answer before the next
question. Answers are checked against the run's :class:`RatingScale` where they enter, with a
message a person can act on.
"""

from __future__ import annotations

import io
import math
import re
from abc import abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from rewardgp.raters.base import Rater
from rewardgp.raters.feedback import Query
from rewardgp.tasks.base import Rollouts

if TYPE_CHECKING:
    from rewardgp.raters.store import RatingStore

_NUMBER = re.compile(r"^[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?$")
_MAX_ANSWER_LENGTH = 64


@dataclass(frozen=True)
class RatingScale:
    """The scale a person rates on: ``low .. high``, optionally in steps of ``step``.

    Attributes:
        low: The worst rating.
        high: The best rating.
        step: Ratings must be ``low + k * step`` (e.g. 1 for whole marks), or ``None`` for any
            number in the range.
    """

    low: float = 0.0
    high: float = 10.0
    step: float | None = None

    def __post_init__(self) -> None:
        for name in ("low", "high"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise ValueError(f"RatingScale.{name} must be a finite number; got {value!r}")
        if not self.low < self.high:
            raise ValueError(f"RatingScale needs low < high; got {self.low} .. {self.high}")
        if self.step is not None:
            if isinstance(self.step, bool) or not (isinstance(self.step, int | float) and self.step > 0):
                raise ValueError(f"RatingScale.step must be a positive number or None; got {self.step!r}")
            k = (self.high - self.low) / self.step
            if abs(k - round(k)) > 1e-9 * max(1.0, k):
                raise ValueError(f"RatingScale.step {self.step} must divide high - low = {self.high - self.low}")

    def describe(self) -> str:
        """``"0 .. 10"`` or ``"0 .. 10 in steps of 1"``."""
        text = f"{self.low:g} .. {self.high:g}"
        return text if self.step is None else f"{text} in steps of {self.step:g}"

    def parse(self, answer: Any) -> float:
        """The rating an answer means, or a ``ValueError`` saying what is wrong with it.

        Accepts a number or a decimal string (``"7"``, ``" 6.5 "``, ``"1e1"``); refuses text,
        booleans, ``nan``, infinities, numbers off the scale and, with ``step``, off its grid.
        """
        if isinstance(answer, bool):
            raise ValueError(f"a rating must be a number on the scale {self.describe()}; got {answer!r}")
        if isinstance(answer, str):
            text = answer.strip()
            if len(text) > _MAX_ANSWER_LENGTH:
                raise ValueError(f"a rating must be a number on the scale {self.describe()}; got a long text")
            if not _NUMBER.match(text):
                raise ValueError(f"a rating must be a number on the scale {self.describe()}; got {text!r}")
            value = float(text)
        elif isinstance(answer, int | float):
            try:
                value = float(answer)
            except OverflowError:  # an int beyond float's range; str() of it may itself refuse
                raise ValueError(
                    f"a rating must lie on the scale {self.describe()}; got an integer of 309 digits or more"
                ) from None
        else:
            raise ValueError(f"a rating must be a number on the scale {self.describe()}; got {type(answer).__name__}")
        if not math.isfinite(value):
            raise ValueError(f"a rating must be a finite number on the scale {self.describe()}; got {value}")
        if not self.low <= value <= self.high:
            raise ValueError(f"a rating must lie on the scale {self.describe()}; got {value:g}")
        if self.step is not None:
            k = (value - self.low) / self.step
            if abs(k - round(k)) > 1e-9 * max(1.0, abs(k)):
                raise ValueError(f"a rating must lie on the scale {self.describe()}; got {value:g}")
            value = self.low + round(k) * self.step
        return value

    @staticmethod
    def of(scale: RatingScale | tuple[float, float] | None, *, step: float | None = None) -> RatingScale:
        """A scale from a ``RatingScale``, a ``(low, high)`` pair or ``None`` (0 .. 10)."""
        if isinstance(scale, RatingScale):
            return scale
        if scale is None:
            return RatingScale(step=step)
        try:
            low, high = scale
        except (TypeError, ValueError) as err:
            raise ValueError(f"scale must be (low, high) or a RatingScale; got {scale!r}") from err
        return RatingScale(float(low), float(high), step)


class RaterClosed(RuntimeError):
    """The person went away (end of input, server closed): the run stops; its ratings are stored."""


class HumanRater(Rater):
    """A person rating one rollout at a time on a :class:`RatingScale`.

    Subclasses implement :meth:`ask`. Used alone, :meth:`rate` asks about each rollout in
    turn; inside a run, the asker (:func:`rewardgp.raters.asker.ask`) calls :meth:`ask` with the
    query the store opened and commits each answer.

    Args:
        scale: The rating scale (``(low, high)`` or a :class:`RatingScale`); 0 .. 10 by default.
    """

    name = "human"

    def __init__(self, *, scale: RatingScale | tuple[float, float] | None = None) -> None:
        self.scale = RatingScale.of(scale)
        self._local_questions = 0

    @abstractmethod
    def ask(self, rollout: Rollouts, query: Query, *, store: RatingStore | None = None) -> float:
        """The rating of one rollout (``nan``: skipped), on :attr:`scale`.

        Args:
            rollout: A batch of one rollout.
            query: Which question it is (with ``expected`` and ``at_most`` when known).
            store: The run's store, where the rater may commit the answer itself
                (:meth:`~rewardgp.raters.store.RatingStore.answer`) before acknowledging it.
        """

    def ask_comparison(
        self, first: Rollouts, second: Rollouts, query: Query, *, store: RatingStore | None = None
    ) -> float:
        """Which of two rollouts is better: 1 (first, left), -1 (second, right), 0 (about equal), ``nan`` (skipped).

        Not abstract, so that a person's rater of one's own that only rates keeps working;
        the terminal and the web rater override it.

        Args:
            first: A batch of one rollout, shown first (left).
            second: A batch of one rollout, shown second (right).
            query: Which question it is (``rollout_id`` and ``second_rollout_id`` set).
            store: The run's store, where the rater may commit the answer itself
                (:meth:`~rewardgp.raters.store.RatingStore.answer_comparison`).
        """
        raise NotImplementedError(
            f"{type(self).__name__} does not compare rollouts (it only rates them): implement "
            "ask_comparison(first, second, query) to ask for comparisons"
        )

    def compare(self, first: Rollouts, second: Rollouts) -> Tensor:
        """``n`` answers, asking about each pair in turn (``nan`` where skipped)."""
        answers = []
        for j in range(len(first)):
            self._local_questions += 1
            query = Query(
                query_id=self._local_questions,
                rollout_id=2 * j,
                second_rollout_id=2 * j + 1,
                iteration=0,
                kind="query",
                number=self._local_questions,
            )
            answers.append(self.ask_comparison(first[j : j + 1], second[j : j + 1], query))
        return torch.tensor(answers, dtype=torch.float64)

    def rate(self, rollouts: Rollouts) -> Tensor:
        """``n`` ratings, asking about each rollout in turn (``nan`` where skipped)."""
        values = []
        for j in range(len(rollouts)):
            self._local_questions += 1
            query = Query(
                query_id=self._local_questions,
                rollout_id=j,
                iteration=0,
                kind="query",
                number=self._local_questions,
            )
            values.append(self.ask(rollouts[j], query))
        return torch.tensor(values, dtype=torch.float64)

    def start(self) -> None:
        """Get ready for questions (the web rater starts its server here)."""

    def close(self, *, linger_s: float = 0.0) -> None:
        """Release what :meth:`start` took (after ``linger_s`` seconds for a page to notice)."""


def gif_bytes(frames: np.ndarray, *, frame_ms: int = 40, hold_ms: int = 800) -> bytes:
    """An animated GIF of ``frames x H x W x 3`` uint8 frames, looping, the last frame held.

    All frames share one palette, taken from the first, middle and last frame: a rendered
    scene has few colours, the colours do not flicker from frame to frame, and encoding is
    several times faster than a palette per frame.
    """
    from PIL import Image

    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.shape[0] < 1 or frames.dtype != np.uint8:
        raise ValueError(f"frames must be a frames x H x W x 3 uint8 array; got {frames.dtype} {frames.shape}")
    sample = np.concatenate([frames[0], frames[len(frames) // 2], frames[-1]], axis=0)
    palette = Image.fromarray(sample).quantize(colors=255, method=Image.Quantize.MEDIANCUT)
    images = [Image.fromarray(f).quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]
    durations = [frame_ms] * (len(images) - 1) + [hold_ms]
    buffer = io.BytesIO()
    images[0].save(
        buffer, format="GIF", save_all=True, append_images=images[1:], duration=durations, loop=0, disposal=1
    )
    return buffer.getvalue()


Renderer = Callable[..., np.ndarray]


def render_animation(
    render: Renderer,
    rollout: Rollouts,
    *,
    rollout_id: int,
    render_dir: Path | None,
    store: RatingStore | None,
    every: int = 2,
) -> bytes:
    """Render one rollout as a GIF (``render(rollouts, 0, every=every)`` gives the frames).

    The GIF is written to ``render_dir/rollout_ID.gif`` and recorded in the store when both
    are given; a rollout rendered before (a resumed run) is read back instead.
    """
    if store is not None:
        known = store.rendering(rollout_id)
        if known is not None and known[0].exists():
            return known[0].read_bytes()
    data = gif_bytes(render(rollout, 0, every=every))
    if render_dir is not None:
        render_dir = Path(render_dir)
        render_dir.mkdir(parents=True, exist_ok=True)
        file = render_dir / f"rollout_{int(rollout_id)}.gif"
        tmp = file.with_suffix(".gif.tmp")
        tmp.write_bytes(data)
        tmp.replace(file)
        if store is not None:
            store.add_rendering(rollout_id, file, media_type="image/gif")
    return data


def outcome_lines(rollout: Rollouts, names: tuple[str, ...] | None) -> list[tuple[str, str]]:
    """``(name, value)`` pairs of one rollout's outcome features, for display."""
    values = rollout.outcomes[0].detach().cpu().double().tolist()
    names = tuple(names) if names is not None and len(names) == len(values) else None
    return [(names[i] if names else f"o{i}", f"{v:.4g}") for i, v in enumerate(values)]
