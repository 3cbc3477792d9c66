"""imitation's and seals' formats in, and the visitation convention against imitation's.

The convention is tested twice: against a plain numpy transcription, written here, of the
recursions imitation 1.0.1 documents (``mce_partition_fh``: ``V_T = 0``, ``Q_t = r + gamma P V_{t+1}``;
``mce_occupancy_measures``: ``D_0 = d_0``, ``D_{t+1} = sum_a (D_t pi_t[:, a]) P[:, a, :]`` for
``t = 0..T-1``, so ``T + 1`` rows, ``Dcum = sum_{t<=T} gamma^t D_t``), and, where ``make install``
has put imitation and seals in their own folder, against imitation itself on seals'
``RandomTransitionEnv`` (in a subprocess: ``_imitation_peer.py``).
"""

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from _imitation_peer import PeerMissing, run_peer

from rewardgp.irl.demonstrations import Demonstration
from rewardgp.irl.imitation_compat import TabularModel, imitation_visitation
from rewardgp.irl.maxent import discounted_occupancy
from rewardgp.irl.mdp import TabularMDP, random_mdp
from rewardgp.irl.soft_vi import soft_value_iteration_finite, state_visitation_finite


def _seals_like_matrix(states, actions, branch, seed):
    """A float32 S x A x S matrix made as seals makes it (Dirichlet rows in float64, stored in float32)."""
    rng = np.random.default_rng(seed)
    out = np.zeros((states, actions, states), dtype=np.float32)
    for s in range(states):
        for a in range(actions):
            successors = rng.choice(states, size=rng.integers(1, branch + 1), replace=False)
            out[s, a, successors] = rng.dirichlet(np.ones(len(successors)))
    return out


def imitation_recursions(transitions, initial, reward, horizon, discount):
    """imitation's documented recursions in numpy: V, Q, pi (T rows) and D (T + 1 rows), Dcum."""
    states, actions, _ = transitions.shape
    V = np.zeros((horizon, states))
    Q = np.zeros((horizon, states, actions))
    following = np.zeros(states)  # V_T = 0
    for t in reversed(range(horizon)):
        Q[t] = reward[:, None] + discount * transitions @ following
        top = Q[t].max(1)
        V[t] = top + np.log(np.exp(Q[t] - top[:, None]).sum(1))
        following = V[t]
    pi = np.exp(Q - V[:, :, None])
    D = np.zeros((horizon + 1, states))
    D[0] = initial
    for t in range(horizon):
        for a in range(actions):
            D[t + 1] += (D[t] * pi[t, :, a]) @ transitions[:, a, :]
    Dcum = sum(discount**t * D[t] for t in range(horizon + 1))
    return V, Q, pi, D, Dcum


# --- TabularMDP.from_model and TabularModel.from_env -------------------------------------------


def test_from_model_renormalises_float32_rows_and_takes_float64_bit_for_bit():
    matrix = _seals_like_matrix(9, 3, 4, seed=0)
    initial = np.random.default_rng(1).dirichlet(np.ones(9))
    rows = matrix.astype(np.float64).sum(-1)
    assert np.abs(rows - 1).max() > 1e-9  # float32 rounding that float64's check refuses
    with pytest.raises(ValueError, match="renormalize_rows"):
        TabularMDP.from_dense(torch.from_numpy(matrix).double(), discount=1.0)
    mdp = TabularMDP.from_model(matrix, initial)
    assert mdp.dtype == torch.float64 and mdp.discount == 1.0
    expected = matrix.astype(np.float64) / rows[..., None]
    np.testing.assert_allclose(mdp.dense().numpy(), expected, rtol=1e-15, atol=0)
    np.testing.assert_array_equal(mdp.initial.numpy(), initial)
    # A float64 array (numpy or torch) is used as it is, and a float32 MDP keeps float32's rows.
    exact = TabularMDP.from_model(expected, initial, discount=0.9)
    np.testing.assert_array_equal(exact.dense().numpy(), expected)
    np.testing.assert_array_equal(TabularMDP.from_model(torch.from_numpy(expected)).dense().numpy(), expected)
    single = TabularMDP.from_model(matrix, dtype=torch.float32)
    np.testing.assert_array_equal(single.dense().numpy(), matrix)
    torch.testing.assert_close(single.initial, torch.full((9,), 1 / 9))


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ((np.ones((2, 1, 2)).tolist(),), "floating numpy array or tensor; got list"),
        ((np.ones((2, 1, 2), dtype=np.int64),), "floating numpy array or tensor; got ndarray of int64"),
        ((np.full((2, 1, 3), 1 / 3),), "shape S x A x S"),
        ((np.full((2, 1, 2), 0.45, dtype=np.float32),), r"transition_matrix: only rows off 1 by rounding"),
        ((np.full((2, 1, 2), 0.5), np.ones(3) / 3), "initial_state_dist must have 2 entries"),
        ((np.full((2, 1, 2), 0.5), np.array([0.7, 0.7])), "initial must sum to 1"),
    ],
)
def test_from_model_refuses_bad_models_clearly(args, message):
    with pytest.raises(ValueError, match=message):
        TabularMDP.from_model(*args)


def test_from_env_reads_a_seals_model_in_one_call():
    matrix = _seals_like_matrix(6, 2, 3, seed=2)
    observations = np.random.default_rng(3).normal(size=(6, 4)).astype(np.float32)
    reward = np.random.default_rng(4).normal(size=(6, 2, 6))
    env = SimpleNamespace(
        transition_matrix=matrix,
        initial_state_dist=np.full(6, 1 / 6),
        observation_matrix=observations,
        horizon=np.int64(7),
        reward_matrix=reward,
    )
    model = TabularModel.from_env(env, discount=0.95)
    assert model.horizon == 7 and model.mdp.discount == 0.95
    assert model.features.dtype == torch.float64 and model.features.shape == (6, 4)
    np.testing.assert_array_equal(model.features.numpy(), observations.astype(np.float64))
    # An S x A x S reward is taken in expectation over s' (the same Q, hence the same policy).
    p = model.mdp.dense().numpy()
    np.testing.assert_allclose(model.reward.numpy(), (p * reward).sum(-1), rtol=1e-14)
    # seals' TabularModelMDP: no observation matrix, states are the observations.
    bare = TabularModel.from_env(SimpleNamespace(transition_matrix=matrix, initial_state_dist=np.full(6, 1 / 6)))
    torch.testing.assert_close(bare.features, torch.eye(6, dtype=torch.float64))
    assert bare.horizon is None and bare.reward is None
    with pytest.raises(ValueError, match=r"has no transition_matrix or initial_state_dist.*env.unwrapped"):
        TabularModel.from_env(SimpleNamespace(env=env))
    with pytest.raises(ValueError, match="observation_matrix must have shape 6 x d"):
        TabularModel.from_env(SimpleNamespace(**{**vars(env), "observation_matrix": observations[:5]}))


# --- Demonstration.from_arrays, from_trajectories, from_ragged_trajectories ---------------------


def test_from_arrays_takes_either_layout():
    states = np.array([[0, 1, 2, 3], [3, 2, 1, 0]])
    actions = np.array([[1, 1, 0], [0, 0, 1]])
    demo = Demonstration.from_arrays(states, actions)  # imitation's T + 1 observations
    torch.testing.assert_close(demo.states, torch.from_numpy(states[:, :3]))
    torch.testing.assert_close(demo.actions, torch.from_numpy(actions))
    same = Demonstration.from_arrays(torch.from_numpy(states[:, :3]), actions.tolist())
    torch.testing.assert_close(same.states, demo.states)
    one = Demonstration.from_arrays(states[0], actions[0])
    assert one.states.shape == (1, 3)
    with pytest.raises(ValueError, match="states must have T or T \\+ 1 columns for T = 3"):
        Demonstration.from_arrays(states[:, :2], actions)
    with pytest.raises(ValueError, match="hold integers"):
        Demonstration.from_arrays(states.astype(float), actions)


def _trajectory(obs, acts):
    """The two fields of imitation's Trajectory that a demonstration reads."""
    return SimpleNamespace(obs=np.asarray(obs), acts=np.asarray(acts), infos=None, terminal=True)


def test_from_trajectories_drops_the_final_observation_and_reads_one_hot_states():
    trajectories = [_trajectory([0, 2, 1], [1, 0]), _trajectory(np.eye(4, dtype=np.float32)[[3, 3, 0]], [0, 1])]
    demo = Demonstration.from_trajectories(trajectories)
    torch.testing.assert_close(demo.states, torch.tensor([[0, 2], [3, 3]]))
    torch.testing.assert_close(demo.actions, torch.tensor([[1, 0], [0, 1]]))
    torch.testing.assert_close(Demonstration.from_trajectories(iter(trajectories)).states, demo.states)


def test_ragged_trajectories_are_refused_as_one_and_grouped_by_length():
    trajectories = [
        _trajectory([0, 1], [0]),
        _trajectory([1, 2, 3, 0], [1, 1, 0]),
        _trajectory([2, 0], [1]),
        _trajectory([3, 3, 3, 3], [0, 0, 0]),
    ]
    with pytest.raises(ValueError, match=r"lengths 3, 1: use Demonstration.from_ragged_trajectories"):
        Demonstration.from_trajectories(trajectories)
    long, short = Demonstration.from_ragged_trajectories(trajectories)
    torch.testing.assert_close(long.states, torch.tensor([[1, 2, 3], [3, 3, 3]]))
    torch.testing.assert_close(short.states, torch.tensor([[0], [2]]))
    torch.testing.assert_close(short.actions, torch.tensor([[0], [1]]))


@pytest.mark.parametrize(
    ("trajectory", "message"),
    [
        (SimpleNamespace(observations=[0, 1], acts=[0]), "trajectory 0 must have obs and acts"),
        (_trajectory([0, 1, 2], [0, 1, 1]), "T \\+ 1 observations for T >= 1 actions; got 3 and 3"),
        (_trajectory([0], np.array([], dtype=np.int64)), "T \\+ 1 observations for T >= 1 actions; got 1 and 0"),
        (_trajectory(np.random.default_rng(0).normal(size=(3, 2)), [0, 1]), "ExposePOMDPStateWrapper"),
        (_trajectory([0.0, 1.0, 2.0], [0, 1]), "obs must hold integers"),
        (_trajectory([0, -1, 2], [0, 1]), "states must be non-negative"),
    ],
)
def test_bad_trajectories_are_refused_clearly(trajectory, message):
    with pytest.raises(ValueError, match=message):
        Demonstration.from_trajectories([trajectory])


def test_no_trajectories_are_refused():
    with pytest.raises(ValueError, match="trajectories must not be empty"):
        Demonstration.from_trajectories([])


# --- the visitation convention -------------------------------------------------------------------


@pytest.mark.parametrize("discount", [1.0, 0.9])
def test_convention_against_imitations_recursions_written_in_numpy(generator, discount):
    """Ours are T rows D_0..D_{T-1}; imitation's T + 1 rows D_0..D_T: its first T rows are ours,
    its row T is imitation_visitation's last, and its Dcum is our discounted occupancy plus gamma^T D_T."""
    horizon = 6
    mdp = random_mdp(15, 4, branch_factor=4, discount=discount, generator=generator)
    initial = torch.rand(15, generator=generator, dtype=torch.float64)
    mdp = mdp.with_initial(initial / initial.sum())
    reward = torch.randn(15, generator=generator, dtype=torch.float64)
    V, Q, pi, D, Dcum = imitation_recursions(
        mdp.dense().numpy(), mdp.initial.numpy(), reward.numpy(), horizon, discount
    )
    solution = soft_value_iteration_finite(mdp, reward, horizon=horizon)
    np.testing.assert_allclose(solution.values.numpy(), V, rtol=1e-13)
    np.testing.assert_allclose(solution.q_values.numpy(), Q, rtol=1e-13)
    np.testing.assert_allclose(solution.policy.numpy(), pi, rtol=1e-12)
    ours = state_visitation_finite(mdp, solution, horizon=horizon)
    assert ours.shape == (horizon, 15) and D.shape == (horizon + 1, 15)
    np.testing.assert_allclose(ours.numpy(), D[:horizon], rtol=1e-12, atol=1e-15)
    theirs = imitation_visitation(mdp, solution, horizon=horizon)
    np.testing.assert_allclose(theirs.numpy(), D, rtol=1e-12, atol=1e-15)
    torch.testing.assert_close(imitation_visitation(mdp, solution.policy, horizon=horizon), theirs)
    np.testing.assert_allclose(
        discounted_occupancy(ours, discount).numpy() + discount**horizon * D[horizon], Dcum, rtol=1e-12
    )
    np.testing.assert_allclose(discounted_occupancy(theirs, discount).numpy(), Dcum, rtol=1e-12)
    # Totals: T here, T + 1 there (undiscounted).
    assert abs(float(ours.sum()) - horizon) < 1e-12 and abs(D.sum() - (horizon + 1)) < 1e-12


def test_imitation_visitation_of_a_stationary_policy(generator):
    mdp = random_mdp(7, 3, branch_factor=3, discount=1.0, generator=generator)
    policy = torch.softmax(torch.randn(7, 3, generator=generator, dtype=torch.float64), -1)
    rows = imitation_visitation(mdp, policy, horizon=4)
    p = mdp.dense()
    final = torch.einsum("s,sa,sat->t", rows[3], policy, p)
    torch.testing.assert_close(rows[4], final)
    torch.testing.assert_close(rows[:4], state_visitation_finite(mdp, policy, horizon=4))


# --- against imitation itself, on seals' RandomTransitionEnv -------------------------------------

STATES, ACTIONS, BRANCH, HORIZON, DISCOUNTS = 64, 4, 5, 20, (1.0, 0.9)


@pytest.fixture(scope="module")
def seals_run():
    reward = np.random.default_rng(5).normal(size=STATES)
    try:
        out = run_peer(
            "partition",
            {
                "n_states": STATES,
                "n_actions": ACTIONS,
                "branch_factor": BRANCH,
                "horizon": HORIZON,
                "seed": 0,
                "reward": reward,
                "discounts": np.array(DISCOUNTS),
            },
        )
    except PeerMissing as err:
        pytest.skip(f"imitation is not importable, so the comparison with it is skipped: {err}")
    out["reward"] = reward
    return out


@pytest.mark.parametrize("index", range(len(DISCOUNTS)))
def test_values_policy_and_visitation_match_imitation_on_the_same_float64_array(seals_run, index):
    out, discount = seals_run, DISCOUNTS[index]
    assert out["transition_matrix"].dtype == np.float32  # seals' own
    mdp = TabularMDP.from_model(out["transition_float64"], out["initial_state_dist"], discount=discount)
    np.testing.assert_array_equal(mdp.dense().numpy(), out["transition_float64"])
    reward = torch.from_numpy(out["reward"])
    solution = soft_value_iteration_finite(mdp, reward, horizon=HORIZON)
    visitation = state_visitation_finite(mdp, solution, horizon=HORIZON)
    key = f"float64_{index}"
    # Measured: all within 1.5e-14 of imitation's (absolute; values are O(10)), at 64 and 1,024 states.
    np.testing.assert_allclose(solution.values.numpy(), out[f"{key}_V"], rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(solution.q_values.numpy(), out[f"{key}_Q"], rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(solution.policy.numpy(), out[f"{key}_pi"], rtol=0, atol=1e-13)
    np.testing.assert_allclose(visitation.numpy(), out[f"{key}_D"][:HORIZON], rtol=0, atol=1e-13)
    theirs = imitation_visitation(mdp, solution, horizon=HORIZON)
    np.testing.assert_allclose(theirs.numpy(), out[f"{key}_D"], rtol=0, atol=1e-13)
    np.testing.assert_allclose(discounted_occupancy(theirs, discount).numpy(), out[f"{key}_Dcum"], atol=1e-12)


def test_seals_float32_model_read_by_from_env_matches_imitation_on_it(seals_run):
    """imitation computes with seals' float32 rows as they are (summing to 1 +- 4e-8), from_env
    renormalises them: the two differ by that rounding, not more."""
    out = seals_run
    env = SimpleNamespace(
        transition_matrix=out["transition_matrix"],
        initial_state_dist=out["initial_state_dist"],
        observation_matrix=out["observation_matrix"],
        horizon=int(out["horizon"]),
        reward_matrix=out["reward_matrix"],
    )
    model = TabularModel.from_env(env)
    assert model.horizon == HORIZON and model.features.shape == (STATES, STATES)  # one-hot observations
    torch.testing.assert_close(model.features, torch.eye(STATES, dtype=torch.float64))
    solution = soft_value_iteration_finite(model.mdp, torch.from_numpy(out["reward"]), horizon=HORIZON)
    theirs = imitation_visitation(model.mdp, solution, horizon=HORIZON)
    np.testing.assert_allclose(solution.values.numpy(), out["float32_0_V"], rtol=1e-6)
    np.testing.assert_allclose(solution.policy.numpy(), out["float32_0_pi"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(theirs.numpy(), out["float32_0_D"], rtol=0, atol=1e-6)
    # imitation's rows do not sum to 1 (float32 rows); ours do, to rounding.
    assert abs(out["float32_0_D"].sum() - (HORIZON + 1)) > 1e-9
    assert abs(float(theirs.sum()) - (HORIZON + 1)) < 1e-12


def test_imitations_occupancy_from_a_reward_plans_undiscounted_whatever_its_discount(seals_run):
    """imitation 1.0.1's ``mce_occupancy_measures(env, reward=r, discount=gamma)``, the call its
    ``MCEIRL`` makes at every step, plans with ``mce_partition_fh(env, reward=r)`` at discount 1 and
    only discounts the counts: its MCEIRL at ``gamma < 1`` matches the occupancy of undiscounted
    planning. Ours plans and counts with the MDP's discount."""
    out, index = seals_run, DISCOUNTS.index(0.9)
    reward = torch.from_numpy(out["reward"])
    undiscounted = TabularMDP.from_model(out["transition_float64"], out["initial_state_dist"], discount=1.0)
    planned = soft_value_iteration_finite(undiscounted, reward, horizon=HORIZON)
    counted = discounted_occupancy(imitation_visitation(undiscounted, planned, horizon=HORIZON), 0.9)
    np.testing.assert_allclose(counted.numpy(), out[f"float64_{index}_Dcum_from_reward"], atol=1e-12)
    # With the discount in the planning too (mce_partition_fh(..., discount=0.9), then pi=...), as ours:
    assert np.abs(out[f"float64_{index}_Dcum"] - out[f"float64_{index}_Dcum_from_reward"]).max() > 1e-3
