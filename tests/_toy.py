"""A small contextual task for loop tests: outcomes are the distance to a context-dependent target.

omega in R^3, context s in [-1, 1], phi(s) = (1, s); the outcome is o = omega - A phi(s) and
the true reward -||o||^2, so the optimal policy mean is W = A and its return is minus the
trace of the policy covariance.
"""

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import torch

from rewardgp.tasks.base import EpisodicTask, Rollouts

A = torch.tensor([[1.0, 0.5], [-0.5, 1.0], [0.8, -0.3]], dtype=torch.float64)


class ToyTask(EpisodicTask):
    context_dim = 1
    parameter_dim = 3
    outcome_dim = 3

    def sample_contexts(self, n, *, generator):
        return 2 * torch.rand(n, 1, generator=generator, dtype=torch.float64) - 1

    def context_features(self, contexts):
        return torch.cat([torch.ones_like(contexts), contexts], 1)

    def initial_policy(self):
        return torch.zeros(3, 2, dtype=torch.float64), 0.5 * torch.eye(3, dtype=torch.float64)

    def execute(self, contexts, parameters):
        outcomes = parameters - self.context_features(contexts) @ A.T
        return Rollouts(contexts=contexts, parameters=parameters, outcomes=outcomes)

    def true_reward(self, rollouts):
        return -(rollouts.outcomes**2).sum(-1)

    def plot(self, rollouts, *, ax=None):
        fig = plt.figure() if ax is None else ax.figure
        (ax or fig.gca()).scatter(rollouts.outcomes[:, 0], rollouts.outcomes[:, 1])
        return fig


class NoisyRater:
    """rating = true reward + N(0, 0.05^2), from its own generator (state saved in checkpoints)."""

    def __init__(self, task, seed=0):
        self.task = task
        self.generator = torch.Generator().manual_seed(seed)
        self.asked = []

    def rate(self, rollouts):
        r = self.task.true_reward(rollouts)
        self.asked.append(rollouts.outcomes.clone())
        return r + 0.05 * torch.randn(r.shape, generator=self.generator, dtype=r.dtype)

    def state_dict(self):
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state):
        self.generator.set_state(state["generator"])


def run_toy(task, rater, loop, **experiment):
    """``rewardgp.experiments.active.run`` on ``task`` and ``rater`` with the loop configuration
    ``loop`` and the experiment's other fields (``seed``, ``iterations``, ``run_dir``, ...);
    returns the ``summary.json`` content."""
    from dataclasses import asdict

    from rewardgp.experiments.active import ActiveExperiment, run

    experiment.setdefault("progress", False)
    experiment["run_dir"] = str(experiment["run_dir"])
    reward_model = experiment.pop("reward_model", None)
    store = experiment.pop("store", None)
    on_iteration = experiment.pop("on_iteration", None)
    config = ActiveExperiment(**asdict(loop), task="_toy:ToyTask", **experiment)
    return run(
        config, task=task, rater=rater, reward_model=reward_model, store=store, on_iteration=on_iteration
    ).summary.to_json()


#: The tests' small run of the toy task: a few short iterations, no oracle, no plots, no progress.
SMALL_RUN = {
    "task": "_toy:ToyTask",
    "rollouts_per_iteration": 12,
    "eval_rollouts": 20,
    "threshold": 0.5,
    "max_queries_per_iteration": 2,
    "plot_every": 0,
    "progress": False,
    "oracle": False,
}


def small_run(**changes):
    """An ``ActiveExperiment`` of :data:`SMALL_RUN` with ``changes`` (``seed``, ``iterations``, ``model``, ...)."""
    from rewardgp.experiments.active import ActiveExperiment

    return ActiveExperiment(**{**SMALL_RUN, **changes})


class Stopped(Exception):
    """Raised from ``on_iteration`` by :func:`stop_and_resume` to stop a run mid-way."""


def stop_and_resume(config, run_dir, *, make_rater=None, at=None, **resumed):
    """Run ``config`` in ``run_dir`` on a :class:`ToyTask`, stop it after iteration ``at`` (the
    first, by default) as a crash would, then resume it on a new task object (with the
    configuration changes ``resumed``); returns the resumed run's result.

    Args:
        make_rater: ``task -> rater``; :class:`NoisyRater` by default (each run gets its own).
    """
    from dataclasses import replace

    import pytest

    from rewardgp.experiments.active import run

    make_rater = NoisyRater if make_rater is None else make_rater
    task = ToyTask()

    def stop(learner, stats):
        if at is None or learner.iteration == at:
            raise Stopped

    stopped = replace(config, run_dir=str(run_dir))
    with pytest.raises(Stopped):
        run(stopped, task=task, rater=make_rater(task), on_iteration=stop)
    return run(replace(stopped, resume=True, **resumed), task=ToyTask(), rater=make_rater(task))
