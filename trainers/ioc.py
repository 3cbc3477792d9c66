"""Continuous inverse optimal control from locally optimal examples (Levine and Koltun 2012).

    python -m trainers.ioc                                         # linear reward, plane, 16 local examples
    python -m trainers.ioc task=arm links=8 reward=gp
    python -m trainers.ioc task=driving style=tailgating optimal=global
    python -m trainers.ioc -m reward=linear,gp demos=4,16,64 seed=0,1 hydra/launcher=joblib

One run: examples are optimised under the task's true reward from random start states
(``optimal=local``: one optimisation from random initial controls; ``global``: the best of
``restarts``), optionally perturbed by control noise (``noise``); the reward is learned by
maximising the Laplace likelihood (:func:`rewardgp.irl.ioc.fit`); and it is scored by the
paper's reward loss from the training starts and from ``test_starts`` random ones: the true
return of paths optimal under the true reward minus that of paths optimised under the learned
reward (:func:`rewardgp.irl.trajopt.reward_loss`).

``run_dir`` receives TensorBoard events (``tensorboard --logdir RUN_DIR``: the log-likelihood
and the dummy weight ``theta_r`` per augmented Lagrangian round, the reward losses, a figure),
``summary.json`` and ``reward.png`` (the learned reward next to the true one, with the example
paths).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch

from rewardgp.irl.ioc import GPReward, IOCResult, IOCReward, LinearReward, StageReward, Trajectories, fit
from rewardgp.irl.trajopt import RewardLoss, demonstrations, reward_loss
from rewardgp.logging import RunLogger, write_json
from rewardgp.tasks.arm_ioc import ArmIOC
from rewardgp.tasks.driving import STYLES, Driving
from rewardgp.tasks.plane import Plane
from trainers._app import hydra_main

TASKS = ("plane", "arm", "driving")
REWARDS = ("linear", "gp")


@dataclass
class IOCConfig:
    """The trainer's configuration; every field is a ``key=value`` override."""

    task: str = "plane"  # plane, arm, driving
    reward: str = "linear"  # linear, gp
    links: int = 2  # arm: number of links (2 to 8)
    style: str = "aggressive"  # driving: aggressive, evasive, tailgating
    demos: int = 16
    optimal: str = "local"  # local, global
    noise: float = 0.0  # standard deviation of Gaussian noise added to the examples' controls
    test_starts: int = 32
    restarts: int | None = None  # trajectory-optimisation starts (None: 8 on the plane, 4 otherwise)
    num_inducing: int = 64  # gp: inducing inputs
    scale_prior_mean: float = 10.0  # the weak prior on the reward's scale (rewardgp.irl.ioc.Profile)
    max_iter: int = 500
    seed: int = 0
    threads: int = 1
    run_dir: str = "runs/ioc/${task}_${reward}_${optimal}_d${demos}_s${seed}"

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ValueError(f"task must be one of {TASKS}; got {self.task!r}")
        if self.reward not in REWARDS:
            raise ValueError(f"reward must be one of {REWARDS}; got {self.reward!r}")
        if self.optimal not in ("local", "global"):
            raise ValueError(f"optimal must be 'local' or 'global'; got {self.optimal!r}")
        if self.style not in STYLES:
            raise ValueError(f"style must be one of {STYLES}; got {self.style!r}")
        if self.demos < 1 or self.test_starts < 1:
            raise ValueError(f"demos and test_starts must be >= 1; got {self.demos} and {self.test_starts}")
        if self.noise < 0:
            raise ValueError(f"noise must be >= 0; got {self.noise}")

    @property
    def trajopt_restarts(self) -> int:
        if self.restarts is not None:
            return self.restarts
        return 8 if self.task == "plane" else 4


@dataclass(frozen=True)
class Outcome:
    """What one run produced.

    Attributes:
        summary: The ``summary.json`` contents.
        task: The task.
        model: The parametric reward that was fitted.
        result: The fit.
        demos: The examples the learner saw (noise included).
        train: The reward loss from the examples' starts.
        test: The reward loss from the random test starts.
    """

    summary: dict[str, Any]
    task: Any
    model: IOCReward
    result: IOCResult
    demos: Trajectories
    train: RewardLoss
    test: RewardLoss


def make_task(cfg: IOCConfig) -> Any:
    """The task named by ``cfg``."""
    if cfg.task == "plane":
        return Plane()
    if cfg.task == "arm":
        return ArmIOC(links=cfg.links)
    return Driving(style=cfg.style)


def make_reward(cfg: IOCConfig, task: Any, demos: Trajectories, generator: torch.Generator) -> IOCReward:
    """The parametric reward named by ``cfg`` (GP inducing inputs drawn with ``generator``)."""
    if cfg.reward == "linear":
        return LinearReward.for_task(task)
    return GPReward.for_task(task, demos, num_inducing=cfg.num_inducing, generator=generator)


def run_experiment(cfg: IOCConfig, *, logger: RunLogger | None = None) -> Outcome:
    """Examples, fit and reward loss for ``cfg`` (module docstring); logs to ``logger``."""
    generator = torch.Generator().manual_seed(cfg.seed)
    task = make_task(cfg)
    restarts = cfg.trajopt_restarts
    started = time.perf_counter()
    clean = demonstrations(task, cfg.demos, optimal=cfg.optimal, restarts=restarts, generator=generator)
    demo_seconds = time.perf_counter() - started
    controls = clean.controls
    if cfg.noise > 0:
        controls = controls + cfg.noise * torch.randn(controls.shape, generator=generator, dtype=controls.dtype)
    demos = Trajectories(clean.starts, controls)
    model = make_reward(cfg, task, demos, generator)
    result = fit(task, model, demos, scale_prior_mean=cfg.scale_prior_mean, max_iter=cfg.max_iter, progress=False)
    test_starts = task.sample_starts(cfg.test_starts, generator=generator)
    started = time.perf_counter()
    train = reward_loss(task, result.reward, demos.starts, restarts=restarts, generator=generator)
    test = reward_loss(task, result.reward, test_starts, restarts=restarts, generator=generator)
    loss_seconds = time.perf_counter() - started

    summary: dict[str, Any] = {
        "task": cfg.task,
        "reward": cfg.reward,
        "links": cfg.links if cfg.task == "arm" else None,
        "style": cfg.style if cfg.task == "driving" else None,
        "demos": cfg.demos,
        "optimal": cfg.optimal,
        "noise": cfg.noise,
        "seed": cfg.seed,
        "reward_loss_train": train.loss,
        "reward_loss_test": test.loss,
        "optimal_true_return_train": float(train.optimal_return.mean()),
        "optimal_true_return_test": float(test.optimal_return.mean()),
        "relative_loss_train": train.relative,
        "relative_loss_test": test.relative,
        "fit_seconds": result.seconds,
        "demo_seconds": demo_seconds,
        "loss_seconds": loss_seconds,
        "log_likelihood": result.log_likelihood,
        "scale": result.scale,
        "theta_r": result.theta_r,
        "iterations": result.iterations,
        "rounds": len(result.rounds),
        "converged": result.converged,
    }
    if isinstance(model, LinearReward):
        summary["state_weights"] = result.params["state_weights"]
    if "control_weights" in result.params:
        summary["control_weights"] = result.params["control_weights"]
    if isinstance(model, GPReward):
        lengthscale, outputscale = model.hyperparameters(result.params)
        summary["lengthscale"] = lengthscale
        summary["outputscale"] = outputscale
    if isinstance(task, Driving):
        summary["behaviour"] = {
            "true": task.behaviour(test_starts, test.optimal_paths.controls),
            "learned": task.behaviour(test_starts, test.learned_paths.controls),
            "examples": task.behaviour(demos.starts, demos.controls),
        }
    if logger is not None:
        for i, r in enumerate(result.rounds):
            logger.scalars({"fit/log_likelihood": r.log_likelihood, "fit/theta_r": r.theta_r}, i)
        logger.scalars(
            {
                "reward_loss/train": train.loss,
                "reward_loss/test": test.loss,
                "reward_loss/relative_train": train.relative,
                "reward_loss/relative_test": test.relative,
            },
            0,
        )
    return Outcome(summary=summary, task=task, model=model, result=result, demos=demos, train=train, test=test)


def reward_figure(task: Any, learned: StageReward, demos: Trajectories, *, resolution: int = 60) -> plt.Figure:
    """The true and the learned state reward side by side (each on its own colour scale: the
    learned one is known up to scale), with the examples' paths in reward-input space."""
    fig, axes = plt.subplots(1, 2, figsize=(9, 4), constrained_layout=True)
    truth = StageReward(task.true_state_reward, task.true_control_reward)
    if isinstance(task, Driving):
        # Reward over lateral position and speed, heading straight, no car nearby.
        y = torch.linspace(0.0, task.road_width, resolution, dtype=task.dtype)
        v = torch.linspace(1.0, 4.0, resolution, dtype=task.dtype)
        Y, V = torch.meshgrid(y, v, indexing="ij")
        z = torch.stack([Y, V, torch.zeros_like(Y), torch.zeros_like(Y), torch.zeros_like(Y), torch.zeros_like(Y)], -1)
        extent, labels = (1.0, 4.0, 0.0, task.road_width), ("speed", "lateral position y")
        with torch.no_grad():
            images = [truth.state(z), learned.state(z)]
        paths = task.reward_inputs(task.rollout(demos.starts, demos.controls))[..., [1, 0]]
    else:
        ticks = torch.linspace(0.0, task.size, resolution, dtype=task.dtype)
        X, Y = torch.meshgrid(ticks, ticks, indexing="xy")
        z = torch.stack([X, Y], -1)
        extent, labels = (0.0, task.size, 0.0, task.size), ("x", "y")
        with torch.no_grad():
            images = [truth.state(z), learned.state(z)]
            paths = task.reward_inputs(task.rollout(demos.starts, demos.controls))
    for ax, image, title in zip(axes, images, ("true reward", "learned reward"), strict=True):
        ax.imshow(image.numpy(), origin="lower", extent=extent, aspect="auto", cmap="viridis")
        for path in paths.detach().numpy():
            ax.plot(path[:, 0], path[:, 1], color="white", lw=0.8, alpha=0.8)
            ax.plot(path[0, 0], path[0, 1], "o", color="white", ms=2)
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
        ax.set_title(title)
        ax.set_xlabel(labels[0])
        ax.set_ylabel(labels[1])
    return fig


def run(cfg: IOCConfig) -> dict[str, Any]:
    """Run and write ``run_dir`` (see the module docstring); returns the summary."""
    torch.set_num_threads(cfg.threads)
    run_dir = Path(cfg.run_dir)
    with RunLogger(run_dir) as logger:
        out = run_experiment(cfg, logger=logger)
        figure = reward_figure(out.task, out.result.reward, out.demos)
        figure.savefig(run_dir / "reward.png", dpi=110)
        logger.figure("reward/true_vs_learned", figure, 0)
        finite = {k: v for k, v in out.summary.items() if isinstance(v, int | float) and not isinstance(v, bool)}
        logger.hparams(
            {k: v for k, v in asdict(cfg).items() if k != "run_dir"},
            {
                k: finite[k]
                for k in ("reward_loss_train", "reward_loss_test", "fit_seconds")
                if math.isfinite(finite[k])
            },
        )
    write_json(run_dir / "summary.json", out.summary)
    s = out.summary
    print(
        f"{cfg.reward} IOC on {cfg.task} ({cfg.demos} {cfg.optimal} examples, seed {cfg.seed}): reward loss "
        f"train {s['reward_loss_train']:.3f} of {s['optimal_true_return_train']:.2f}, test "
        f"{s['reward_loss_test']:.3f} of {s['optimal_true_return_test']:.2f}; fit {s['fit_seconds']:.1f} s -> {run_dir}"
    )
    return out.summary


if __name__ == "__main__":
    hydra_main("ioc", IOCConfig, run)
