"""Active reward learning with REPS (Daniel et al. 2014): the main training script.

    python -m trainers.active_reward                          # the default configuration, seed 0
    python -m trainers.active_reward acquisition=epd threshold=1.0 seed=3
    python -m trainers.active_reward -m acquisition=pi,ei,ucb seed=0,1,2 hydra/launcher=joblib
    python -m trainers.active_reward run_dir=runs/x resume=true  # continue a stopped run
    python -m trainers.active_reward rater=web iterations=20     # rate it yourself in a browser
    python -m trainers.active_reward task=mypkg.tasks:PointTask  # your own task (or rater=, model=, acquisition=)
    python -m trainers.active_reward feedback=mixed              # ask comparisons too, as each is worth its effort
    python -m trainers.active_reward task=grasp rater_scale=[0,10]  # ratings on a scale, read as bounded (likelihood=auto)
    python -m trainers.active_reward --help                      # every key, its meaning and allowed values

The configuration is the library's :class:`rewardgp.experiments.active.ActiveExperiment`
(every field a ``key=value`` override) and the run is :func:`rewardgp.experiments.active.run`;
see their docstrings for what a run directory holds.
"""

from __future__ import annotations

from typing import Any

from rewardgp.active import FEEDBACKS, LIKELIHOODS, MODES, ActiveConfig
from rewardgp.experiments.active import ActiveExperiment, ActiveSummary, feedback_suffix, run
from rewardgp.experiments.registry import RATERS, TASKS
from trainers._app import hydra_main

#: Hydra's run directory template (the library's default, with interpolations of the swept keys).
DEFAULTS = {
    "run_dir": "runs/active_reward/${rewardgp_task:${task},${env_id}}_${rewardgp_label:${mode},${acquisition}}"
    "_l${threshold}_s${seed}${rewardgp_outcomes:${outcomes}}${rewardgp_feedback:${feedback},${likelihood},${lambda_rule}}"
}
#: What REWARDGP_SMOKE=1 changes: a few short iterations (the README's commands run so in the tests).
SMOKE = {"iterations": 2, "rollouts_per_iteration": 8, "eval_rollouts": 8, "plot_every": 1, "port": 0}


def _register_feedback_resolver() -> None:
    """``${rewardgp_feedback:FEEDBACK,LIKELIHOOD,LAMBDA_RULE}``: the run directory's suffix for the feedback keys
    (:func:`rewardgp.experiments.active.feedback_suffix`, empty at their defaults)."""
    from omegaconf import OmegaConf

    if not OmegaConf.has_resolver("rewardgp_feedback"):
        OmegaConf.register_new_resolver(
            "rewardgp_feedback",
            lambda feedback, likelihood, rule: feedback_suffix(
                ActiveConfig(feedback=feedback, likelihood=likelihood, lambda_rule=rule)
            ),
        )


def main(config: ActiveExperiment) -> ActiveSummary:
    """Run ``config`` and print a short table."""
    summary = run(config).summary
    print(format_summary(summary, config.run_dir))
    return summary


def format_summary(summary: ActiveSummary, run_dir: str) -> str:
    """The short table printed at the end of a run."""

    def f(value: float | None) -> str:
        return "-" if value is None else f"{value:.4f}"

    lines = [
        "",
        f"{'':24}{'true return':>12}",
        f"{'initial policy':24}{f(summary.initial_true_return):>12}",
        f"{'final policy':24}{f(summary.true_return):>12}",
        f"{'oracle (true reward)':24}{f(summary.oracle_true_return):>12}",
        f"gap closed: {f(summary.gap_closed)}   ratings asked: {summary.rating_queries}"
        + (
            f"   comparisons asked: {summary.comparison_queries}   effort: {summary.effort:g}"
            if summary.comparison_queries
            else ""
        )
        + f"   questions until 90 % of the gap: {summary.queries_to_90}"
        f"   ratings until 95 % of the gap: {summary.ratings_to_95}",
        f"TensorBoard: .venv/bin/tensorboard --logdir {run_dir}",
    ]
    return "\n".join(lines)


def _choices() -> dict[str, Any]:
    from rewardgp.acquisition import ACQUISITIONS
    from rewardgp.models.registry import MODELS

    return {
        "mode": MODES,
        "task": (*TASKS.names(), "module:attribute"),
        "rater": (*RATERS.names(), "module:attribute"),
        "acquisition": (*ACQUISITIONS, "module:attribute"),
        "model": (*MODELS.names(), "module:attribute"),
        "candidates": ("current", "all"),
        "covariance": ("diagonal", "full"),
        "feedback": FEEDBACKS,
        "likelihood": LIKELIHOODS,
    }


if __name__ == "__main__":
    _register_feedback_resolver()
    hydra_main("active_reward", ActiveExperiment, main, defaults=DEFAULTS, smoke=SMOKE, choices=_choices)
