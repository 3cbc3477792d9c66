"""The continuous-IOC protocol (Levine and Koltun 2012): examples, the fit, the reward loss.

One run: examples are optimised under the task's true reward from random start states
(``optimal=local``: one optimisation from random initial controls; ``global``: the best of
``restarts``), optionally perturbed by control noise (``noise``); the reward is learned by
maximising the Laplace likelihood (:func:`rewardgp.irl.ioc.fit`); and it is scored by the
paper's reward loss from the training starts and from ``test_starts`` random ones: the true
return of paths optimal under the true reward minus that of paths optimised under the learned
reward (:func:`rewardgp.irl.trajopt.reward_loss`).

:func:`run` writes the run directory: TensorBoard events (the fit's objective over its
iterations, the log-likelihood and the dummy weight ``theta_r`` per augmented Lagrangian
round, the reward losses, a figure), ``summary.json`` and ``reward.png`` (the learned reward
next to the true one, with the example paths). :func:`run_protocol` does the same work and
writes nothing (benchmarks call it). ``python -m trainers.ioc`` takes every field of
:class:`IOCExperiment` as a ``key=value`` override.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

from rewardgp._registry import Registry
from rewardgp._seeds import ioc_model_stream, ioc_noise_stream, ioc_test_stream, ioc_train_eval_stream, stream
from rewardgp.irl.ioc import GPReward, IOCResult, IOCReward, LinearReward, StageReward, Trajectories, fit
from rewardgp.irl.trajopt import RewardLoss, demonstrations, reward_loss
from rewardgp.logging import RunLogger, write_json
from rewardgp.tasks.arm_ioc import ArmIOC
from rewardgp.tasks.driving import STYLES, Driving
from rewardgp.tasks.plane import Plane

#: Continuous control tasks by name: ``entry(config) -> task``; an import path is called with ``**task_options``.
IOC_TASKS: Registry[Any] = Registry("IOC task")
IOC_TASKS.register("plane", help="a point mass on a plane (rewardgp.tasks.plane)")(
    lambda cfg: Plane(**cfg.task_options)
)
IOC_TASKS.register("arm", help="a planar arm of `links` links (rewardgp.tasks.arm_ioc)")(
    lambda cfg: ArmIOC(links=cfg.links, **cfg.task_options)
)
IOC_TASKS.register("driving", help="highway driving in `style` (rewardgp.tasks.driving)")(
    lambda cfg: Driving(style=cfg.style, **cfg.task_options)
)
#: Parametric rewards by name: ``entry(cfg, task, demos, generator) -> IOCReward``.
IOC_REWARDS: Registry[Any] = Registry("IOC reward")
IOC_REWARDS.register("linear", help="linear in the task's features")(
    lambda cfg, task, demos, generator: LinearReward.for_task(task, **cfg.reward_options)
)
IOC_REWARDS.register("gp", help="a GP on the reward inputs (GPIRL's kernel) plus linear control costs")(
    lambda cfg, task, demos, generator: GPReward.for_task(
        task, demos, num_inducing=cfg.num_inducing, generator=generator, **cfg.reward_options
    )
)


#: Denoised refits a run with a noise model makes by default (README, "Noisy examples").
DENOISE_ROUNDS = 3


@dataclass(frozen=True)
class IOCExperiment:
    """One continuous-IOC run.

    Attributes:
        task: ``plane``, ``arm``, ``driving`` (:data:`IOC_TASKS`) or the import path of your own.
        task_options: Keyword arguments of the task's constructor.
        reward: ``linear`` (in the task's features) or ``gp`` (a GP on the reward inputs).
        reward_options: Keyword arguments of the reward's constructor (e.g. ``value_std``).
        links: ``task=arm``: the number of links (2 to 8).
        style: ``task=driving``: ``aggressive``, ``evasive`` or ``tailgating``.
        demos: Examples.
        optimal: ``local`` (one optimisation from random controls) or ``global`` (the best of ``restarts``).
        noise: The standard deviation of Gaussian noise added to the examples' controls.
        test_starts: Random start states the reward loss is measured from.
        restarts: Trajectory-optimisation starts (``None``: 8 on the plane, 4 otherwise).
        num_inducing: ``reward=gp``: inducing inputs.
        scale_prior_mean: The prior mean of the reward's scale (:class:`rewardgp.irl.ioc.Profile`);
            ``None``: the reward model's own (:attr:`rewardgp.irl.ioc.IOCReward.scale_prior_mean`).
        likelihood_noise: The control noise the likelihood assumes (given, not estimated:
            :func:`rewardgp.irl.ioc.noisy_laplace_log_likelihood`); 0: eq. 4, exact examples;
            ``None``: ``noise`` where the reward model uses the noise model by default (both
            rewards; :attr:`rewardgp.irl.ioc.IOCReward.noise_model_by_default`), 0 otherwise.
            With a noise model a linear reward gets the weight prior
            :attr:`rewardgp.irl.ioc.LinearReward.noisy_weight_prior_std` unless ``reward_options``
            names one.
        denoise_rounds: With a noise model (``likelihood_noise > 0``): refits at the examples
            denoised under the fitted reward (:func:`rewardgp.irl.ioc.fit`'s ``denoise_rounds``);
            ``None``: :data:`DENOISE_ROUNDS` with a noise model, 0 without.
        max_iter: The fit's L-BFGS iterations.
        seed: Seeds the examples, the control noise, the reward model (inducing inputs) and the
            evaluation, each from its own stream (:mod:`rewardgp._seeds`): the test starts and the
            true-optimal test returns depend on the task and the seed only.
        threads: torch's thread count.
        progress: Progress bars (a line every 30 s when stderr is a log file).
        run_dir: Where everything goes.
    """

    task: str = "plane"
    task_options: dict[str, Any] = field(default_factory=dict)
    reward: str = "linear"
    reward_options: dict[str, Any] = field(default_factory=dict)
    links: int = 2
    style: str = "aggressive"
    demos: int = 16
    optimal: str = "local"
    noise: float = 0.0
    test_starts: int = 32
    restarts: int | None = None
    num_inducing: int = 64
    scale_prior_mean: float | None = None
    likelihood_noise: float | None = None
    denoise_rounds: int | None = None
    max_iter: int = 500
    seed: int = 0
    threads: int = 1
    progress: bool = True
    run_dir: str = "runs/ioc/run"

    def __post_init__(self) -> None:
        IOC_TASKS.check(self.task)
        IOC_REWARDS.check(self.reward)
        if self.optimal not in ("local", "global"):
            raise ValueError(f"optimal must be 'local' or 'global'; got {self.optimal!r}")
        if self.style not in STYLES:
            raise ValueError(f"style must be one of {STYLES}; got {self.style!r}")
        if self.demos < 1 or self.test_starts < 1:
            raise ValueError(f"demos and test_starts must be >= 1; got {self.demos} and {self.test_starts}")
        if self.noise < 0:
            raise ValueError(f"noise must be >= 0; got {self.noise}")
        if self.likelihood_noise is not None and not self.likelihood_noise >= 0:
            raise ValueError(f"likelihood_noise must be >= 0; got {self.likelihood_noise}")
        if self.denoise_rounds is not None and self.denoise_rounds < 0:
            raise ValueError(f"denoise_rounds must be >= 0 or None; got {self.denoise_rounds}")
        if self.scale_prior_mean is not None and not self.scale_prior_mean > 0:
            raise ValueError(f"scale_prior_mean must be positive or None; got {self.scale_prior_mean}")

    @property
    def trajopt_restarts(self) -> int:
        if self.restarts is not None:
            return self.restarts
        return 8 if self.task == "plane" else 4


@dataclass(frozen=True)
class IOCRun:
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


def make_task(cfg: IOCExperiment) -> Any:
    """The task ``cfg.task`` names (registered, or an import path called with ``**task_options``)."""
    entry = IOC_TASKS.get(cfg.task)
    return entry(cfg) if cfg.task in IOC_TASKS else entry(**cfg.task_options)


def make_reward(cfg: IOCExperiment, task: Any, demos: Trajectories, generator: torch.Generator) -> IOCReward:
    """The parametric reward ``cfg.reward`` names (GP inducing inputs drawn with ``generator``)."""
    return IOC_REWARDS.get(cfg.reward)(cfg, task, demos, generator)


def run_protocol(cfg: IOCExperiment, *, logger: RunLogger | None = None) -> IOCRun:
    """Examples, fit and reward loss for ``cfg`` (module docstring); logs to ``logger``."""
    task = make_task(cfg)
    restarts = cfg.trajopt_restarts
    # Every consumer of randomness has its own stream (rewardgp._seeds): the test starts and every
    # evaluation depend on the task and the seed only, never on the reward model.
    test_generator = ioc_test_stream(cfg.seed)
    test_starts = task.sample_starts(cfg.test_starts, generator=test_generator)
    started = time.perf_counter()
    clean = demonstrations(
        task, cfg.demos, optimal=cfg.optimal, restarts=restarts, generator=stream(cfg.seed), progress=cfg.progress
    )
    demo_seconds = time.perf_counter() - started
    controls = clean.controls
    if cfg.noise > 0:
        noise = torch.randn(controls.shape, generator=ioc_noise_stream(cfg.seed), dtype=controls.dtype)
        controls = controls + cfg.noise * noise.to(controls)
    demos = Trajectories(clean.starts, controls)
    model = make_reward(cfg, task, demos, ioc_model_stream(cfg.seed))

    likelihood_noise = cfg.likelihood_noise
    if likelihood_noise is None:
        likelihood_noise = cfg.noise if model.noise_model_by_default else 0.0
    if (
        likelihood_noise > 0
        and isinstance(model, LinearReward)
        and model.weight_prior_std is None
        and "weight_prior_std" not in cfg.reward_options
    ):
        model.weight_prior_std = model.noisy_weight_prior_std
    denoise_rounds = cfg.denoise_rounds
    if denoise_rounds is None:
        denoise_rounds = DENOISE_ROUNDS if likelihood_noise > 0 else 0

    def log_objective(evaluation: int, value: float) -> None:
        if logger is not None:
            logger.scalars({"fit/objective_per_evaluation": value}, evaluation)

    result = fit(
        task,
        model,
        demos,
        scale_prior_mean=cfg.scale_prior_mean,
        noise=likelihood_noise,
        denoise_rounds=denoise_rounds,
        max_iter=cfg.max_iter,
        progress=cfg.progress,
        callback=log_objective,
    )
    started = time.perf_counter()
    train_generator = ioc_train_eval_stream(cfg.seed)
    train = reward_loss(
        task, result.reward, demos.starts, restarts=restarts, generator=train_generator, progress=cfg.progress
    )
    test = reward_loss(
        task, result.reward, test_starts, restarts=restarts, generator=test_generator, progress=cfg.progress
    )
    loss_seconds = time.perf_counter() - started

    summary: dict[str, Any] = {
        "task": cfg.task,
        "reward": cfg.reward,
        "links": cfg.links if cfg.task == "arm" else None,
        "style": cfg.style if cfg.task == "driving" else None,
        "demos": cfg.demos,
        "optimal": cfg.optimal,
        "noise": cfg.noise,
        "likelihood_noise": likelihood_noise,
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
        "objective": result.objective,
        "scale": result.scale,
        "theta_r": result.theta_r,
        "iterations": result.iterations,
        "rounds": len(result.rounds),
        "denoise_rounds": result.denoise_rounds,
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
    return IOCRun(summary=summary, task=task, model=model, result=result, demos=demos, train=train, test=test)


def reward_figure(task: Any, learned: StageReward, demos: Trajectories, *, resolution: int = 60) -> Any:
    """The true and the learned state reward side by side (each on its own colour scale: the
    learned one is known up to scale), with the examples' paths in reward-input space."""
    import matplotlib.pyplot as plt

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


def run(cfg: IOCExperiment) -> IOCRun:
    """Run the protocol and write ``cfg.run_dir`` (see the module docstring)."""
    torch.set_num_threads(cfg.threads)
    run_dir = Path(cfg.run_dir)
    with RunLogger(run_dir) as logger:
        out = run_protocol(cfg, logger=logger)
        figure = reward_figure(out.task, out.result.reward, out.demos)
        figure.savefig(run_dir / "reward.png", dpi=110)
        logger.figure("reward/true_vs_learned", figure, 0)
        finite = {k: v for k, v in out.summary.items() if isinstance(v, int | float) and not isinstance(v, bool)}
        logger.hparams(
            {k: v for k, v in asdict(cfg).items() if k not in ("run_dir", "progress", "threads")},
            {
                k: finite[k]
                for k in ("reward_loss_train", "reward_loss_test", "fit_seconds")
                if math.isfinite(finite[k])
            },
        )
    write_json(run_dir / "summary.json", out.summary)
    return out
