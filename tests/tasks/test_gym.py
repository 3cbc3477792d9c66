"""The gymnasium adapter against plain gymnasium loops written here, on Reacher-v5, InvertedPendulum-v5 and Pendulum-v1."""

import json
import os
import subprocess
import sys
from pathlib import Path

import gymnasium
import matplotlib
import numpy as np
import pytest
import torch

from rewardgp.experiments.active import ActiveExperiment
from rewardgp.experiments.registry import make_task
from rewardgp.raters.store import RatingStore
from rewardgp.tasks.gym import SEED_LIMIT, GymTask, check_env_id

matplotlib.use("Agg")

ROOT = Path(__file__).parents[2]
PENDULUM_HORIZON = 60  # InvertedPendulum-v5 episodes here: short, and random gains end some of them early


@pytest.fixture(scope="module")
def reacher() -> GymTask:
    return GymTask("Reacher-v5", num_envs=1)


@pytest.fixture(scope="module")
def pendulum() -> GymTask:
    return GymTask("InvertedPendulum-v5", horizon=PENDULUM_HORIZON, num_envs=1)


def sample(task, n, generator, scale=1.0):
    contexts = task.sample_contexts(n, generator=generator)
    W0, Sigma0 = task.initial_policy()
    noise = torch.randn(n, task.parameter_dim, generator=generator, dtype=torch.float64)
    return contexts, task.context_features(contexts) @ W0.T + scale * noise @ torch.linalg.cholesky(Sigma0).T


def plain_episode(env_id, seed, policy, horizon, **options):
    """One episode by hand: ``policy(t, observation) -> action`` until the end or the horizon."""
    env = gymnasium.make(env_id, max_episode_steps=horizon, **options)
    observation, _ = env.reset(seed=seed)
    observations, actions, rewards, extra = [observation], [], [], []
    for t in range(horizon):
        action = np.asarray(policy(t, observation), dtype=np.float32)
        observation, reward, terminated, truncated, _ = env.step(action)
        observations.append(observation)
        actions.append(action)
        rewards.append(reward)
        if env_id.startswith("Reacher"):
            extra.append(env.unwrapped.get_body_com("fingertip") - env.unwrapped.get_body_com("target"))
        if terminated or truncated:
            break
    env.close()
    return np.array(observations), np.array(actions, dtype=np.float64), np.array(rewards), np.array(extra)


def primitive_by_hand(weights, horizon, basis, low, high):
    """Normalised Gaussians of the step index, centres evenly over it, width the spacing; a matrix product."""
    t = np.arange(horizon)[:, None]
    centres = np.linspace(0, horizon - 1, basis)
    psi = np.exp(-0.5 * ((t - centres) / (centres[1] - centres[0])) ** 2)
    psi /= psi.sum(1, keepdims=True)
    w = weights.reshape(len(low), basis)
    return np.clip((high + low) / 2 + (high - low) / 2 * (psi @ w.T), low, high)


def test_reacher_against_a_plain_gymnasium_loop(reacher, generator):
    contexts, params = sample(reacher, 4, generator)
    rollouts = reacher.execute(contexts, params)
    low, high = reacher.action_space.low.astype(float), reacher.action_space.high.astype(float)
    assert reacher.horizon == 50 and reacher.parameter_dim == 2 * reacher.num_basis
    assert rollouts.outcomes.shape == (4, 3) and rollouts.paths.shape == (4, 51, 10 + 2 + 2)
    for i in range(4):
        seed = int(contexts[i, 0])
        planned = primitive_by_hand(params[i].numpy(), 50, reacher.num_basis, low, high)
        obs, actions, rewards, tip_to_target = plain_episode("Reacher-v5", seed, lambda t, o, p=planned: p[t], 50)
        episode = reacher.episode(rollouts, i)
        np.testing.assert_allclose(episode.observations, obs, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(episode.actions, actions, rtol=1e-6, atol=1e-7)
        # the hidden true reward is the environment's return
        assert float(reacher.true_reward(rollouts[i])) == pytest.approx(rewards.sum(), rel=1e-9)
        # outcomes: fingertip-target distance (final, mean over the steps) and effort, from the bodies
        distance = np.linalg.norm(tip_to_target, axis=1)
        final, mean, effort = rollouts.outcomes[i].tolist()
        assert final == pytest.approx(distance[-1], rel=1e-9)
        assert mean == pytest.approx(distance.mean(), rel=1e-9)
        assert effort == pytest.approx((actions**2).sum() / (50 * 2), rel=1e-12)
        # Reacher-v5's reward is -(distance + ||a||^2) per step: the return is linear in the outcomes
        # (to float32 rounding: the environment squares the float32 action in float32)
        assert float(reacher.true_reward(rollouts[i])) == pytest.approx(-50 * (mean + 2 * effort), rel=1e-6)
        # the context: the reset's seed and the target it places, / 0.2
        env = gymnasium.make("Reacher-v5")
        env.reset(seed=seed)
        np.testing.assert_allclose(contexts[i, 1:].numpy(), env.unwrapped.goal / 0.2, rtol=1e-12)


def test_linear_feedback_and_early_ends_against_a_plain_loop(pendulum, generator):
    contexts, params = sample(pendulum, 6, generator, scale=2.0)
    rollouts = pendulum.execute(contexts, params)
    assert pendulum.policy == "linear" and pendulum.parameter_dim == 1 + 4 and pendulum.context_dim == 1
    lengths = rollouts.paths[:, :, -1].sum(1) - 1
    assert lengths.min() < PENDULUM_HORIZON  # some episodes end when the pole falls ...
    returns = pendulum.true_reward(rollouts)
    for i in range(6):
        gains = params[i].numpy()

        def feedback(t, o, g=gains):
            return np.clip(3.0 * (g[0] + g[1:] @ o), -3.0, 3.0).reshape(1)

        obs, _, rewards, _ = plain_episode("InvertedPendulum-v5", int(contexts[i, 0]), feedback, PENDULUM_HORIZON)
        episode = pendulum.episode(rollouts, i)
        assert episode.steps == len(rewards) == int(lengths[i])
        np.testing.assert_allclose(episode.observations, obs, rtol=1e-6, atol=1e-9)
        assert float(returns[i]) == rewards.sum()
        # ... and after the end the last observation is held, with no action and no reward
        after = rollouts.paths[i, episode.steps + 1 :].numpy()
        np.testing.assert_array_equal(after[:, :4], np.repeat(obs[-1:], len(after), axis=0))
        assert not after[:, 4:].any()
        # the fraction of the horizon upright is the return over the horizon
        assert float(rollouts.outcomes[i, 0]) == pytest.approx(rewards.sum() / PENDULUM_HORIZON, abs=1e-12)


@pytest.mark.parametrize("env_id", ["Reacher-v5", "InvertedPendulum-v5"])
def test_a_vectorised_env_gives_the_rollouts_of_a_single_one(env_id, reacher, pendulum, generator):
    single = reacher if env_id == "Reacher-v5" else pendulum
    vectorised = GymTask(env_id, horizon=single.horizon, num_envs=3)
    contexts, params = sample(single, 7, generator, scale=2.0)  # 7 rollouts: a last batch of one
    one, three = single.execute(contexts, params), vectorised.execute(contexts, params)
    assert torch.equal(one.paths, three.paths) and torch.equal(one.outcomes, three.outcomes)
    alone = single.execute(contexts[4:5], params[4:5])
    assert torch.equal(alone.paths[0], one.paths[4])
    # contexts drawn through the vectorised env are the single env's too
    g1, g3 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    assert torch.equal(single.sample_contexts(7, generator=g1), vectorised.sample_contexts(7, generator=g3))
    vectorised.close()


def test_the_same_seed_gives_the_same_result():
    first, second = GymTask("Reacher-v5", num_envs=2), GymTask("Reacher-v5", num_envs=2)
    a = sample(first, 5, torch.Generator().manual_seed(11))
    b = sample(second, 5, torch.Generator().manual_seed(11))
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    ra, rb = first.execute(*a), second.execute(*b)
    assert torch.equal(ra.paths, rb.paths) and torch.equal(ra.outcomes, rb.outcomes)
    seeds = a[0][:, 0]
    assert torch.equal(seeds, seeds.round()) and seeds.min() >= 0 and seeds.max() < SEED_LIMIT
    other = sample(first, 5, torch.Generator().manual_seed(12))
    assert not torch.equal(other[0], a[0])


def test_an_environment_without_defaults_and_your_own_outcomes(generator):
    # Pendulum-v1 (classic control, no defaults): final observation, effort, duration
    generic = GymTask("Pendulum-v1", horizon=20, num_envs=2)
    assert generic.outcome_dim == 3 + 2 and generic.context_dim == 1 and generic.policy == "primitive"
    rollouts = generic.execute(*sample(generic, 3, generator))
    assert torch.equal(rollouts.outcomes[:, :3], rollouts.paths[:, -1, :3])
    assert torch.all(rollouts.outcomes[:, 4] == 1.0)  # Pendulum never ends early
    # a callable making the env, your outcome function (d found by running it) and context
    own = GymTask(
        lambda **kw: gymnasium.make("InvertedPendulum-v5", max_episode_steps=25, **kw),
        policy="linear",
        outcome_features=lambda ep: [ep.steps, ep.rewards.sum(), ep.observations[-1, 1]],
        context=lambda o: o[1:2] / 0.01,
        num_envs=1,
    )
    assert own.horizon == 25 and own.outcome_names == ("o0", "o1", "o2") and own.context_dim == 2
    rollouts = own.execute(*sample(own, 4, generator, scale=2.0))
    assert rollouts.outcomes.shape == (4, 3)
    assert torch.equal(rollouts.outcomes[:, 1], own.true_reward(rollouts))
    assert torch.allclose(own.context_features(rollouts.contexts)[:, 1], rollouts.paths[:, 0, 1] / 0.01)
    # your outcomes on a known environment keep its context (Reacher: the target)
    assert GymTask("Reacher-v5", outcome_features=lambda ep: [ep.rewards.sum()], num_envs=1).context_dim == 3


def test_errors_at_the_boundary(reacher, generator):
    with pytest.raises(ValueError, match=r"bounded continuous \(Box\) action space; got Discrete\(2\)"):
        GymTask("CartPole-v1")
    with pytest.raises(ValueError, match="policy must be one of"):
        GymTask("Reacher-v5", policy="pid")
    with pytest.raises(ValueError, match=r"horizon \(3\) must be at least num_basis \(5\)"):
        GymTask("Reacher-v5", horizon=3)
    with pytest.raises(ValueError, match="outcome_features must give finite numbers"):
        GymTask("Reacher-v5", outcome_features=lambda ep: [float("nan")])
    with pytest.raises(ValueError, match="doesn't exist"):
        check_env_id("Reacher-v9")
    contexts, params = sample(reacher, 2, generator)
    wrong = contexts.clone()
    wrong[1, 1] += 0.5
    with pytest.raises(ValueError, match=r"contexts\[1\] has context values .* draw contexts with sample_contexts"):
        reacher.execute(wrong, params)
    wrong = contexts.clone()
    wrong[0, 0] = 2.5
    with pytest.raises(ValueError, match=r"reset seeds, integers in \[0, 2\*\*24\); got 2.5 at 0"):
        reacher.execute(wrong, params)
    with pytest.raises(ValueError, match="contexts must have shape n x 3"):
        reacher.context_features(contexts[:, :2])
    with pytest.raises(ValueError, match="parameters must have shape n x 10"):
        reacher.execute(contexts, params[:, :4])


def test_render_replays_the_episode_in_rgb_array_mode(reacher, generator):
    rollouts = reacher.execute(*sample(reacher, 2, generator, scale=3.0))
    frames = reacher.render(rollouts, 1, width=64, height=48, every=5)
    assert frames.shape == (1 + 50 // 5, 48, 64, 3) and frames.dtype == np.uint8
    assert frames[0].std() > 0 and np.abs(frames[-1].astype(int) - frames[0]).sum() > 0  # the arm moved
    fig = reacher.plot(rollouts)
    assert len(fig.axes[0].lines) == 2


def test_config_keys_and_the_registry():
    with pytest.raises(ValueError, match="task=gym needs env_id"):
        ActiveExperiment(task="gym")
    with pytest.raises(ValueError, match="env_id and env_options are for task=gym"):
        ActiveExperiment(env_id="Reacher-v5")
    config = ActiveExperiment(
        task="gym", env_id="InvertedPendulum-v5", env_options={"reset_noise_scale": 0.05}, task_options={"horizon": 9}
    )
    task = make_task(config)
    assert isinstance(task, GymTask) and task.horizon == 9 and task.env_options == {"reset_noise_scale": 0.05}
    assert config.bound()["env_id"] == "InvertedPendulum-v5"


def test_the_trainer_runs_reacher_from_the_command_line(tmp_path):
    """``task=gym env_id=Reacher-v5`` at smoke size; with the control cost off (an ``env_options``
    key) and a noiseless expert, each rating is the return ``-T * mean_distance``."""
    run_dir = tmp_path / "reacher"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "trainers.active_reward",
            "task=gym",
            "env_id=Reacher-v5",
            "+env_options.reward_control_weight=0.0",
            "iterations=2",
            "rollouts_per_iteration=10",
            "eval_rollouts=10",
            "plot_every=1",
            "progress=false",
            "rater_noise=0.0",
            f"run_dir={run_dir}",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )
    assert done.returncode == 0, done.stderr
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["task"] == "gym" and summary["experiment"]["env_id"] == "Reacher-v5"
    assert summary["iterations"] == 2 and summary["oracle_true_return"] is not None and summary["queries"] >= 2
    store = RatingStore(run_dir / "ratings.sqlite")
    try:
        outcomes, ratings = store.training_data()
    finally:
        store.close()
    assert len(ratings) >= 2
    torch.testing.assert_close(ratings, -50 * outcomes[:, 1], rtol=1e-9, atol=1e-9)
