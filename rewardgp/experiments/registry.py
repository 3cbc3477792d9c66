"""The parts an active-reward-learning run is built from, by name: tasks and raters.

Built-ins are registered here; a researcher's own is either registered
(``TASKS.register("point")(make_point_task)``) or named by its import path
(``task=mypkg.tasks:PointTask``) and gets everything a built-in gets: the command line,
TensorBoard, checkpoints, resume, ``summary.json``, the rating store and sweeps.

A task entry is called with the run's configuration, ``entry(config) -> EpisodicTask``; a task
named by an import path (a class or a function) is called with ``**config.task_options``.
A rater entry is called as ``entry(config, task) -> rater``; one named by an import path as
``entry(task, **config.rater_options)``. Reward models and acquisition functions have their
registries beside them (:data:`rewardgp.models.MODELS`, :mod:`rewardgp.acquisition`).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from rewardgp._registry import Registry
from rewardgp._seeds import rater_stream

if TYPE_CHECKING:
    from rewardgp.experiments.active import ActiveExperiment
    from rewardgp.tasks.base import EpisodicTask

TASKS: Registry[Any] = Registry("task")
RATERS: Registry[Any] = Registry("rater")


@TASKS.register("via_point", help="five-link arm through a via point (rewardgp.tasks.via_point)")
def _via_point(config: ActiveExperiment) -> EpisodicTask:
    from rewardgp.tasks.via_point import ViaPointTask

    return ViaPointTask(**config.task_options)


@TASKS.register("grasp", help="MuJoCo parallel-jaw grasp of `object` (rewardgp.tasks.grasp)")
def _grasp(config: ActiveExperiment) -> EpisodicTask:
    from rewardgp.tasks.grasp import GraspTask

    return GraspTask(config.object, **config.task_options)


@TASKS.register("pendulum", help="MuJoCo pendulum swing-up (rewardgp.tasks.pendulum)")
def _pendulum(config: ActiveExperiment) -> EpisodicTask:
    from rewardgp.tasks.pendulum import PendulumTask

    return PendulumTask(**config.task_options)


@TASKS.register("gym", help="a gymnasium environment `env_id` with `env_options` (rewardgp.tasks.gym)")
def _gym(config: ActiveExperiment) -> EpisodicTask:
    from rewardgp.tasks.gym import GymTask

    return GymTask(config.env_id, env_options=config.env_options, **config.task_options)


def make_task(config: ActiveExperiment) -> EpisodicTask:
    """The task ``config.task`` names (registered, or an import path)."""
    entry = TASKS.get(config.task)
    if config.task in TASKS:
        return entry(config)
    return entry(**config.task_options)


#: The programmed expert's ``rater_options`` (its noise, scale and rounding have keys of their own):
#: ``tie_band``, the "about equal" band of its comparisons in scale units (``++rater_options.tie_band=0.5``).
EXPERT_OPTIONS = ("tie_band",)


@RATERS.register("expert", help="the programmed noisy expert (rewardgp.raters.expert)")
def _expert(config: ActiveExperiment, task: EpisodicTask) -> Any:
    from rewardgp.raters.expert import ProgrammedExpert

    unknown = sorted(set(config.rater_options) - set(EXPERT_OPTIONS))
    if unknown:
        raise ValueError(
            f"rater_options {unknown} are not options of the programmed expert; it takes {list(EXPERT_OPTIONS)}"
        )
    return ProgrammedExpert(
        task,
        noise_std=config.rater_noise,
        scale=None if config.rater_scale is None else (float(config.rater_scale[0]), float(config.rater_scale[1])),
        rounding=config.rater_rounding,
        generator=rater_stream(config.seed),
        **config.rater_options,
    )


def _person_shown(config: ActiveExperiment, task: EpisodicTask) -> dict[str, Any]:
    from rewardgp.raters.human import RatingScale

    low, high = config.rater_scale if config.rater_scale is not None else (0.0, 10.0)
    return {
        "scale": RatingScale(float(low), float(high), step=1.0 if config.rater_rounding else None),
        "outcome_names": getattr(task, "outcome_names", None),
        "render": getattr(task, "render", None),
        "render_dir": Path(config.run_dir) / "renders",
    }


@RATERS.register("terminal", help="you, at the terminal (rewardgp.raters.terminal)")
def _terminal(config: ActiveExperiment, task: EpisodicTask) -> Any:
    from rewardgp.raters.terminal import TerminalRater

    return TerminalRater(**_person_shown(config, task))


@RATERS.register("web", help="you, in a browser (rewardgp.raters.web)")
def _web(config: ActiveExperiment, task: EpisodicTask) -> Any:
    from rewardgp.raters.web import WebRater

    return WebRater(
        **_person_shown(config, task),
        legend=marker_legend(task),
        host=config.host,
        port=config.port,
        allow_remote=config.allow_remote,
        token=config.token,
    )


def make_rater(config: ActiveExperiment, task: EpisodicTask) -> Any:
    """The rater ``config.rater`` names (registered, or an import path)."""
    entry = RATERS.get(config.rater)
    if config.rater in RATERS:
        return entry(config, task)
    return entry(task, **config.rater_options)


def marker_legend(task: Any) -> list[tuple[str, str]]:
    """What the coloured markers of a task's rendering mean, for the web rater's page."""
    legend = getattr(task, "marker_legend", None)
    return list(legend()) if callable(legend) else []
