"""A person rating at the terminal: the question is printed, a number is read.

    python -m trainers.active_reward rater=terminal run_dir=runs/mine

Each question shows which it is (and how many the learner expects to ask), the rollout's
outcome features and, for a task that renders (the via-point arm), the path of an animated
GIF of the movement to open in an image viewer. An answer that is not a number on the scale
is refused with the reason and asked again; ``s`` skips the rollout.

A comparison question shows both rollouts the same way, the first as "left" and the second
as "right", and takes ``1`` (left better), ``2`` (right better), ``=`` (about equal) or ``s``
(skip); anything else is refused and asked again.
"""

from __future__ import annotations

import builtins
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

from rewardgp.raters.feedback import ABOUT_EQUAL, FIRST_BETTER, SECOND_BETTER, Query
from rewardgp.raters.human import (
    HumanRater,
    RaterClosed,
    RatingScale,
    Renderer,
    outcome_lines,
    render_animation,
)
from rewardgp.tasks.base import Rollouts

if TYPE_CHECKING:
    from rewardgp.raters.store import RatingStore

SKIP_WORDS = ("s", "skip")
#: The keys of a comparison's answers (and the words that mean the same).
COMPARISON_KEYS = {
    "1": FIRST_BETTER,
    "left": FIRST_BETTER,
    "2": SECOND_BETTER,
    "right": SECOND_BETTER,
    "=": ABOUT_EQUAL,
    "equal": ABOUT_EQUAL,
}


class TerminalRater(HumanRater):
    """Asks at the terminal, re-asking until the answer is a number on the scale or a skip.

    Args:
        scale: The rating scale (``(low, high)`` or a :class:`RatingScale`); 0 .. 10 by default.
        outcome_names: Names of the outcome features, shown with their values.
        render: ``render(rollouts, index, every=...) -> frames x H x W x 3`` (a task's
            ``render``), or ``None`` to show the features only.
        render_dir: Where the animations go (needed with ``render``).
        read_line: Reads one answer given a prompt (``input`` by default); end of input
            (``EOFError``) stops the run with :class:`RaterClosed`.
        output: Where questions and messages are written (standard output by default).
        frames_every: Render every this many steps of the movement.
    """

    name = "terminal"

    def __init__(
        self,
        *,
        scale: RatingScale | tuple[float, float] | None = None,
        outcome_names: tuple[str, ...] | None = None,
        render: Renderer | None = None,
        render_dir: str | Path | None = None,
        read_line: Callable[[str], str] | None = None,
        output: TextIO | None = None,
        frames_every: int = 2,
    ) -> None:
        super().__init__(scale=scale)
        if render is not None and render_dir is None:
            raise ValueError("render_dir must be given with render: the animation is written there to be opened")
        self.outcome_names = outcome_names
        self.render = render
        self.render_dir = None if render_dir is None else Path(render_dir)
        self.read_line = read_line if read_line is not None else builtins.input
        self.output = output
        self.frames_every = frames_every

    def _print(self, text: str = "") -> None:
        out = self.output if self.output is not None else sys.stdout
        print(text, file=out, flush=True)

    def _show(self, rollout: Rollouts, rollout_id: int, store: RatingStore | None, *, indent: str = "  ") -> None:
        for name, value in outcome_lines(rollout, self.outcome_names):
            self._print(f"{indent}{name:>12} = {value}")
        if self.render is not None:
            render_animation(
                self.render,
                rollout,
                rollout_id=rollout_id,
                render_dir=self.render_dir,
                store=store,
                every=self.frames_every,
            )
            self._print(f"{indent}animation: {self.render_dir / f'rollout_{rollout_id}.gif'}")

    def _read(self, prompt: str) -> str:
        try:
            return self.read_line(prompt)
        except EOFError as err:
            raise RaterClosed(
                "no more input at the terminal: the run stops here; every answer so far is in the store "
                "(resume the run with resume=true)"
            ) from err

    def ask(self, rollout: Rollouts, query: Query, *, store: RatingStore | None = None) -> float:
        """Print the question, read answers until one is valid; ``nan`` when skipped."""
        self._print()
        self._print(f"{query.progress().capitalize()}: rollout {query.rollout_id}, iteration {query.iteration}")
        self._show(rollout, query.rollout_id, store)
        prompt = f"Rating {self.scale.describe()} (s to skip): "
        while True:
            text = self._read(prompt)
            if text.strip().lower() in SKIP_WORDS:
                self._print("  skipped")
                return math.nan
            try:
                value = self.scale.parse(text)
            except ValueError as err:
                self._print(f"  {err}; please answer again (or s to skip)")
                continue
            return value

    def ask_comparison(
        self, first: Rollouts, second: Rollouts, query: Query, *, store: RatingStore | None = None
    ) -> float:
        """Print both rollouts (left, right), read answers until one is a key of :data:`COMPARISON_KEYS` or a skip.

        Returns:
            1 (left better), -1 (right better), 0 (about equal) or ``nan`` (skipped).
        """
        self._print()
        self._print(
            f"{query.progress().capitalize()}: which is better? rollout {query.rollout_id} (left) or "
            f"rollout {query.second_rollout_id} (right), iteration {query.iteration}"
        )
        for side, rollout, rollout_id in (
            ("left", first, query.rollout_id),
            ("right", second, query.second_rollout_id),
        ):
            self._print(f"  {side}: rollout {rollout_id}")
            self._show(rollout, rollout_id, store, indent="    ")
        prompt = "1 left better, 2 right better, = about equal (s to skip): "
        while True:
            text = self._read(prompt).strip().lower()
            if text in SKIP_WORDS:
                self._print("  skipped")
                return math.nan
            if text in COMPARISON_KEYS:
                return COMPARISON_KEYS[text]
            shown = text if len(text) <= 20 else text[:17] + "..."
            self._print(
                f"  answer 1 (left better), 2 (right better) or = (about equal); got {shown!r}; please answer again"
            )
