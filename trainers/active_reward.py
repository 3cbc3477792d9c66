"""Active reward learning with REPS (Daniel et al. 2014): the main training script.

    python -m trainers.active_reward                          # the default configuration, seed 0
    python -m trainers.active_reward acquisition=epd threshold=1.0 seed=3
    python -m trainers.active_reward -m acquisition=pi,ei,ucb seed=0,1,2 hydra/launcher=joblib
    python -m trainers.active_reward run_dir=runs/x resume=true  # continue a stopped run
    python -m trainers.active_reward rater=web iterations=20     # rate it yourself in a browser
    python -m trainers.active_reward rater=terminal iterations=20  # ... or at the terminal
    python -m trainers.active_reward task=grasp object=box_medium rater_scale=[0,10] iterations=30 run_dir=runs/box
    python -m trainers.active_reward task=grasp object=cylinder_medium reward_model=runs/box/reward_model.pt \
        max_queries_per_iteration=0 run_dir=runs/cylinder   # reward transfer, no new ratings
    python -m trainers.active_reward task=pendulum rater_scale=[0,10] iterations=80

Everything of a run goes to ``run_dir``: TensorBoard events (``tensorboard --logdir RUN_DIR``),
``summary.json``, ``history.json``, a checkpoint after every iteration, the learner's reward
model as it stands (``reward_model.pt``, :func:`rewardgp.models.io.save_reward_model`; the
``reward_model`` option of another run starts from it), and the oracle run (REPS on the true
reward, same seed) under ``RUN_DIR/oracle``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from rewardgp.active import ActiveConfig
from rewardgp.experiment import run_experiment
from rewardgp.raters.human import HumanRater, RaterClosed
from trainers._app import hydra_main


@dataclass
class ActiveRewardTrainerConfig:
    """The trainer's configuration; every field is a ``key=value`` override."""

    task: str = "via_point"  # via_point, grasp or pendulum
    object: str = "box_medium"  # task=grasp: the object (rewardgp.tasks.grasp.OBJECTS)
    reward_model: str | None = None  # a saved reward model (reward_model.pt of a run) to start from
    acquisition: str = "ucb"
    threshold: float = 1.5
    seed: int = 0
    iterations: int = 150
    run_dir: str = "runs/active_reward/${task}_${acquisition}_l${threshold}_s${seed}"
    resume: bool = False
    oracle: bool = True
    # The rater.
    rater: str = "expert"
    rater_noise: float | None = None  # None: the task's default (5-10 % of the initial reward spread)
    rater_scale: list[float] | None = None  # e.g. [0, 10]: ratings mapped onto this scale
    rater_rounding: bool = False  # round onto the scale's integers (needs rater_scale)
    # A person rating (rater=web or rater=terminal) rates on rater_scale, 0 .. 10 by default, in
    # whole marks with rater_rounding=true. The web rater's server:
    host: str = "127.0.0.1"  # any other address needs allow_remote=true and then the printed token
    port: int = 8765  # 0: any free port
    allow_remote: bool = False
    token: str | None = None  # None: a random token where one is needed
    # Query selection.
    candidates: str = "current"
    top_k: int = 1
    max_queries_per_iteration: int = 5
    initial_ratings: int = 2
    ucb_beta: float = 2.0
    hedge_eta: float = 1.0
    ard: bool = False
    # REPS.
    rollouts_per_iteration: int = 30
    epsilon: float = 0.5
    reuse: int = 5
    covariance: str = "diagonal"
    shrinkage: float = 0.0
    entropy_bound: float | None = 0.3
    # Evaluation and output.
    eval_rollouts: int = 100
    plot_every: int = 5
    progress: bool = True
    threads: int = 1


def make_task(name: str, *, object: str = "box_medium") -> Any:
    """The task by name; ``object`` is the grasp task's object."""
    if name == "via_point":
        from rewardgp.tasks.via_point import ViaPointTask

        return ViaPointTask()
    if name == "grasp":
        from rewardgp.tasks.grasp import GraspTask

        return GraspTask(object)
    if name == "pendulum":
        from rewardgp.tasks.pendulum import PendulumTask

        return PendulumTask()
    raise ValueError(f"task must be one of ('via_point', 'grasp', 'pendulum'); got {name!r}")


def make_rater(cfg: ActiveRewardTrainerConfig, task: Any) -> Any:
    """The rater by name."""
    if cfg.rater == "expert":
        from rewardgp.raters.expert import ProgrammedExpert

        return ProgrammedExpert(
            task,
            noise_std=cfg.rater_noise,
            scale=None if cfg.rater_scale is None else (float(cfg.rater_scale[0]), float(cfg.rater_scale[1])),
            rounding=cfg.rater_rounding,
            generator=torch.Generator().manual_seed(1_000_003 + cfg.seed),
        )
    if cfg.rater in ("web", "terminal"):
        from rewardgp.raters.human import RatingScale

        scale = RatingScale(
            *(float(v) for v in (cfg.rater_scale if cfg.rater_scale is not None else (0.0, 10.0))),
            step=1.0 if cfg.rater_rounding else None,
        )
        shown = {
            "scale": scale,
            "outcome_names": getattr(task, "outcome_names", None),
            "render": getattr(task, "render", None),
            "render_dir": Path(cfg.run_dir) / "renders",
        }
        if cfg.rater == "terminal":
            from rewardgp.raters.terminal import TerminalRater

            return TerminalRater(**shown)
        from rewardgp.raters.web import WebRater

        return WebRater(
            **shown,
            legend=marker_legend(task),
            host=cfg.host,
            port=cfg.port,
            allow_remote=cfg.allow_remote,
            token=cfg.token,
        )
    raise ValueError(f"rater must be one of ('expert', 'web', 'terminal'); got {cfg.rater!r}")


def marker_legend(task: Any) -> list[tuple[str, str]]:
    """What the coloured markers of a task's rendering mean, for the web rater's page."""
    from rewardgp.tasks.arm import MARKER_COLOURS
    from rewardgp.tasks.via_point import ViaPointTask

    if not isinstance(task, ViaPointTask):
        return []
    hex_colour = ["#" + "".join(f"{round(255 * c):02x}" for c in rgba[:3]) for rgba in MARKER_COLOURS[:2]]
    return [(hex_colour[0], "via point (pass it mid-way)"), (hex_colour[1], "goal (end there)")]


def active_config(cfg: ActiveRewardTrainerConfig) -> ActiveConfig:
    """The library's loop configuration from the trainer's."""
    return ActiveConfig(
        acquisition=cfg.acquisition,
        threshold=cfg.threshold,
        candidates=cfg.candidates,
        top_k=cfg.top_k,
        rollouts_per_iteration=cfg.rollouts_per_iteration,
        max_queries_per_iteration=cfg.max_queries_per_iteration,
        initial_ratings=cfg.initial_ratings,
        ucb_beta=cfg.ucb_beta,
        hedge_eta=cfg.hedge_eta,
        epsilon=cfg.epsilon,
        reuse=cfg.reuse,
        covariance=cfg.covariance,
        shrinkage=cfg.shrinkage,
        entropy_bound=cfg.entropy_bound,
        ard=cfg.ard,
        eval_rollouts=cfg.eval_rollouts,
    )


def run(cfg: ActiveRewardTrainerConfig) -> dict[str, Any] | None:
    """Build the task, rater and loop from ``cfg``, run them, print a short table."""
    torch.set_num_threads(cfg.threads)
    task = make_task(cfg.task, object=cfg.object)
    reward_model = None
    if cfg.reward_model is not None:
        from rewardgp.models.io import load_reward_model

        reward_model = load_reward_model(cfg.reward_model)
    rater = make_rater(cfg, task)
    human = isinstance(rater, HumanRater)
    if human:
        rater.start()
    try:
        summary = run_experiment(
            task,
            rater,
            active_config(cfg),
            seed=cfg.seed,
            iterations=cfg.iterations,
            run_dir=cfg.run_dir,
            resume=cfg.resume,
            oracle=cfg.oracle,
            plot_every=cfg.plot_every,
            progress=cfg.progress and cfg.rater != "terminal",  # a bar would garble the prompts
            hparams={"task": cfg.task, "rater": cfg.rater},
            on_iteration=save_reward_model_of(Path(cfg.run_dir)),
            reward_model=reward_model,
        )
    except RaterClosed as err:
        print(f"\nStopped: {err}")
        return None
    finally:
        if human:
            rater.close(linger_s=1.0)
    print(format_summary(summary, cfg.run_dir))
    return summary


def save_reward_model_of(run_dir: Path) -> Any:
    """A callback writing the learner's reward model to ``run_dir/reward_model.pt`` after each iteration."""

    def save(learner: Any, stats: Any) -> None:
        if learner.model is not None:
            from rewardgp.models.io import save_reward_model

            save_reward_model(learner.model, run_dir / "reward_model.pt")

    return save


def format_summary(summary: dict[str, Any], run_dir: str) -> str:
    """The short table printed at the end of a run."""

    def f(value: float | None) -> str:
        return "-" if value is None else f"{value:.4f}"

    lines = [
        "",
        f"{'':24}{'true return':>12}",
        f"{'initial policy':24}{f(summary['initial_true_return']):>12}",
        f"{'final policy':24}{f(summary['true_return']):>12}",
        f"{'oracle (true reward)':24}{f(summary['oracle_true_return']):>12}",
        f"gap closed: {f(summary['gap_closed'])}   ratings asked: {summary['queries']}"
        f"   ratings until 95 % of the gap: {summary['ratings_to_95']}",
        f"TensorBoard: .venv/bin/tensorboard --logdir {run_dir}",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    hydra_main("active_reward", ActiveRewardTrainerConfig, run)
