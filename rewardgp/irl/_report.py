"""What the IRL fits report at each objective evaluation: a progress step and a callback.

Every fit here minimises a negated objective by the shared L-BFGS (:func:`rewardgp.optim.minimize`),
which sees each evaluation, line-search trials included. Wrapping the objective it is handed is
the one place a fit can show progress (:func:`rewardgp._progress.progress`) and pass the value it
maximises to a caller's ``callback(evaluation, value)`` (e.g. to log it to TensorBoard).
"""

from __future__ import annotations

from collections.abc import Callable

from torch import Tensor
from tqdm import tqdm

Objective = Callable[[dict[str, Tensor]], Tensor]


class ObjectiveReport:
    """Counts the evaluations of one fit's objectives (over restarts and rounds, from 0).

    Args:
        bar: The fit's progress bar; one step per evaluation.
        callback: Called as ``callback(evaluation, -value)``, ``value`` the minimised objective.
    """

    def __init__(self, bar: tqdm, callback: Callable[[int, float], None] | None) -> None:
        self.bar = bar
        self.callback = callback
        self.evaluations = 0

    def wrap(self, objective: Objective) -> Objective:
        """``objective``, reporting each evaluation; its values are unchanged."""

        def reported(params: dict[str, Tensor]) -> Tensor:
            value = objective(params)
            self.bar.update(1)
            if self.callback is not None:
                self.callback(self.evaluations, -value.item())
            self.evaluations += 1
            return value

        return reported
