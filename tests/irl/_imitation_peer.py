"""HumanCompatibleAI imitation and seals, run in a subprocess for the tabular IRL comparison tests.

imitation 1.0.1 needs gymnasium 0.29 and stable-baselines3 2.2 where the project has gymnasium
1.4, so ``make install`` puts imitation, seals and their pure-Python dependencies in a folder of
their own (``.venv/imitation-test``, the Makefile's ``PEER``; ``REWARDGP_IMITATION_PATH``
overrides it), which only this subprocess puts first on its path. The tests import
:func:`run_peer` (which imports neither library); run as a script, this file does imitation's
side: it reads inputs from one ``.npz`` and writes results to another.

Tasks:
    partition: build seals' ``RandomTransitionEnv``; for each discount, run ``mce_partition_fh``
        and ``mce_occupancy_measures`` on its float32 matrix as seals made it, and on that matrix
        cast to float64 and divided by its row sums (written out, for the tests to use bit for bit);
        also ``mce_occupancy_measures`` given the reward alone, as ``MCEIRL`` calls it.
    mceirl: ``MCEIRL`` on a given model and target occupancy, with a linear reward network in
        float64; also imitation's occupancy of given trajectories (``MCEIRL.demo_state_om``, with
        its own discount).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
#: Where ``make install`` puts imitation and seals.
PEER_PATH = Path(os.environ.get("REWARDGP_IMITATION_PATH", ROOT / ".venv" / "imitation-test"))
#: The exit status of a peer that cannot import imitation or seals.
MISSING = 3


class PeerMissing(Exception):
    """imitation or seals cannot be imported from :data:`PEER_PATH`."""


def run_peer(task: str, inputs: dict[str, object], *, timeout: float = 300.0) -> dict[str, np.ndarray]:
    """Run ``task`` in a subprocess with :data:`PEER_PATH` first on its path; return its arrays.

    Raises:
        PeerMissing: When the folder is missing or imitation or seals do not import from it.
    """
    if not PEER_PATH.is_dir():
        raise PeerMissing(f"no {PEER_PATH}: `make install` puts imitation 1.0.1 and seals 0.2.1 there")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(PEER_PATH), os.environ.get("PYTHONPATH", "")])}
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    with tempfile.TemporaryDirectory() as tmp:
        source, target = Path(tmp) / "in.npz", Path(tmp) / "out.npz"
        np.savez(source, **{k: np.asarray(v) for k, v in inputs.items()})
        done = subprocess.run(
            [sys.executable, __file__, task, str(source), str(target)],
            capture_output=True,
            text=True,
            env=env,
            cwd=tmp,
            timeout=timeout,
        )
        if done.returncode == MISSING:
            raise PeerMissing(done.stderr.strip().splitlines()[-1])
        if done.returncode != 0:
            raise RuntimeError(f"the imitation peer failed ({task}):\n{done.stderr}")
        with np.load(target) as out:
            return {k: out[k] for k in out.files}


def _partition(inputs: dict[str, np.ndarray]) -> dict[str, object]:
    from imitation.algorithms.mce_irl import mce_occupancy_measures, mce_partition_fh
    from seals.diagnostics.random_trans import RandomTransitionEnv

    env = RandomTransitionEnv(
        n_states=int(inputs["n_states"]),
        n_actions=int(inputs["n_actions"]),
        branch_factor=int(inputs["branch_factor"]),
        horizon=int(inputs["horizon"]),
        random_obs=False,
        generator_seed=int(inputs["seed"]),
    )
    out: dict[str, object] = {
        "transition_matrix": env.transition_matrix,
        "initial_state_dist": env.initial_state_dist,
        "observation_matrix": env.observation_matrix,
        "reward_matrix": env.reward_matrix,
        "horizon": env.horizon,
    }
    as_seals = env.transition_matrix
    float64 = as_seals.astype(np.float64)
    float64 /= float64.sum(-1, keepdims=True)
    out["transition_float64"] = float64
    reward = inputs["reward"]
    for name, matrix in (("float32", as_seals), ("float64", float64)):
        env.transition_matrix = matrix
        for k, discount in enumerate(inputs["discounts"]):
            start = time.perf_counter()
            V, Q, pi = mce_partition_fh(env, reward=reward, discount=float(discount))
            D, Dcum = mce_occupancy_measures(env, pi=pi, discount=float(discount))
            out[f"{name}_{k}_seconds"] = time.perf_counter() - start
            out.update({f"{name}_{k}_V": V, f"{name}_{k}_Q": Q, f"{name}_{k}_pi": pi})
            out.update({f"{name}_{k}_D": D, f"{name}_{k}_Dcum": Dcum})
            # What MCEIRL calls at each step: the policy left to mce_occupancy_measures.
            out[f"{name}_{k}_Dcum_from_reward"] = mce_occupancy_measures(env, reward=reward, discount=float(discount))[
                1
            ]
    env.transition_matrix = as_seals
    return out


def _mceirl(inputs: dict[str, np.ndarray]) -> dict[str, object]:
    import torch
    from imitation.algorithms.mce_irl import MCEIRL
    from imitation.data.types import Trajectory
    from imitation.rewards.reward_nets import BasicRewardNet
    from imitation.util.logger import configure
    from seals.base_envs import TabularModelPOMDP

    torch.manual_seed(0)
    env = TabularModelPOMDP(
        transition_matrix=inputs["transition_matrix"],
        observation_matrix=inputs["observation_matrix"],
        reward_matrix=np.zeros(inputs["transition_matrix"].shape[0]),
        horizon=int(inputs["horizon"]),
        initial_state_dist=inputs["initial_state_dist"],
    )
    discount = float(inputs["discount"])
    # A linear reward r = F w + b in float64: the bias is a constant, which changes no policy.
    net = BasicRewardNet(
        env.observation_space, env.action_space, hid_sizes=[], use_action=False, use_next_state=False, use_done=False
    ).double()
    for parameter in net.parameters():
        torch.nn.init.zeros_(parameter)
    steps = [0]
    logger = configure(folder=Path.cwd() / "log", format_strs=[])  # the caller's temporary folder

    class Counted(MCEIRL):
        def _train_step(self, obs_mat):
            steps[0] += 1
            return super()._train_step(obs_mat)

    learner = Counted(
        inputs["occupancy"],
        env,
        net,
        rng=np.random.default_rng(0),
        optimizer_kwargs={"lr": float(inputs["lr"])},
        discount=discount,
        linf_eps=float(inputs["linf_eps"]),
        grad_l2_eps=float(inputs["grad_l2_eps"]),
        log_interval=None,
        custom_logger=logger,
    )
    start = time.perf_counter()
    visitation = learner.train(max_iter=int(inputs["max_iter"]))
    seconds = time.perf_counter() - start
    with torch.no_grad():
        features = torch.as_tensor(env.observation_matrix, dtype=torch.float64)
        reward = net(features, None, None, None).numpy()
    lengths = inputs["lengths"]
    obs = np.split(inputs["obs"], np.cumsum(lengths + 1)[:-1])
    acts = np.split(inputs["acts"], np.cumsum(lengths)[:-1])
    trajectories = [Trajectory(obs=o, acts=a, infos=None, terminal=True) for o, a in zip(obs, acts, strict=True)]
    from_trajectories = MCEIRL(
        trajectories,
        env,
        net,
        rng=np.random.default_rng(0),
        discount=float(inputs["trajectory_discount"]),
        log_interval=None,
        custom_logger=logger,
    ).demo_state_om
    return {
        "reward": reward,
        "visitation": visitation,
        "seconds": seconds,
        "iterations": steps[0],
        "weights": net.mlp.dense_final.weight.detach().numpy().reshape(-1),
        "trajectory_occupancy": from_trajectories,
    }


def _main() -> None:
    task, source, target = sys.argv[1:4]
    try:
        import imitation
        import imitation.algorithms.mce_irl
        import seals
        import seals.diagnostics.random_trans
    except ImportError as err:
        print(f"imitation and seals do not import from {PEER_PATH}: {err}", file=sys.stderr)
        sys.exit(MISSING)
    with np.load(source) as data:
        inputs = {k: data[k] for k in data.files}
    out = {"partition": _partition, "mceirl": _mceirl}[task](inputs)
    np.savez(target, **{k: np.asarray(v) for k, v in out.items()})
    print(json.dumps({"task": task, "versions": [imitation.__version__, seals.__version__]}))


if __name__ == "__main__":
    _main()
