"""Speed of one soft value iteration with visitation frequencies, the inner loop of MaxEnt IRL
(issue 4), next to HumanCompatibleAI imitation's tabular MCE IRL in the same run.

Like for like: finite horizon 50, discount 1, 5 actions, seals' ``RandomTransitionEnv`` with
branch factor 5 (each pair reaches 1..5 random states). At 1,024 and 4,096 states the very MDP
seals builds is handed to both: imitation runs ``mce_partition_fh`` + ``mce_occupancy_measures``
on its dense ``S x A x S`` array, we run ``soft_value_iteration_finite`` +
``state_visitation_finite`` on the same transitions stored sparsely. Larger sizes use our own
generator of the same recipe (seals' dense array would need ``S^2 A`` floats: 5.4 GB in float32
at 16,384 states, 86 GB at 65,536, 172 GB in float64). Also timed: the discounted pass the
IRL learners run (``gamma = 0.9``, soft value iteration to tolerance ``1e-8`` plus visitation).

imitation is never a dependency of rewardgp: it lives in its own environment, made once by

    python3 -m venv .venv-bench
    .venv-bench/bin/pip install torch==2.13.0 imitation==1.0.1 seals==0.2.1

and is run from there in a subprocess (``--peer-python``) with one thread (``OMP_NUM_THREADS``,
``OPENBLAS_NUM_THREADS`` and ``MKL_NUM_THREADS`` set to 1, as the issue measured it; numpy's
BLAS would otherwise take both cores, which on this machine makes it slower, not faster). Ours
is cheap to repeat, so it takes the median of more runs (``--our-repeats``). Peak memory is each process's peak
resident set (``VmHWM``) minus its resident set after imports (Linux ``/proc/self/status``);
for imitation it includes building seals' dense array.

The table is printed and written to ``benchmarks/results/irl_speed.txt`` (raw figures in ``irl_speed.json``).

Usage: ``python -m benchmarks.irl_speed [--sizes 1024 4096 16384 65536] [--repeats 3] [--our-repeats 21]``
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import torch

from benchmarks._common import machine_text, median_time, set_threads

HORIZON = 50
ACTIONS = 5
BRANCH = 5
PEER_LIMIT = 4096  # largest size at which imitation's dense layout is run here (24 GB machine)

# Run under .venv-bench: build seals' MDP, save it sparsely, time imitation on it.
PEER = r"""
import json, statistics, sys, time
import numpy as np
from seals.diagnostics.random_trans import RandomTransitionEnv
from imitation.algorithms.mce_irl import mce_occupancy_measures, mce_partition_fh

states, horizon, repeats, path, run_peer = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4], sys.argv[5] == "1"
def status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key + ":"):
            return int(line.split()[1])
base = status("VmRSS")
env = RandomTransitionEnv(n_states=states, n_actions=5, branch_factor=5, horizon=horizon, random_obs=False,
                          generator_seed=0)
T = env.transition_matrix
s, a, t = np.nonzero(T)
reward = np.random.default_rng(1).normal(size=states)
np.savez(path, s=s, a=a, t=t, p=T[s, a, t].astype(np.float64), initial=env.initial_state_dist, reward=reward)
out = {"dense_bytes": int(T.nbytes)}
if run_peer:
    def one():
        _, _, pi = mce_partition_fh(env, reward=reward, discount=1.0)
        return mce_occupancy_measures(env, pi=pi, discount=1.0)
    D, Dcum = one()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        one()
        times.append(time.perf_counter() - start)
    out.update(seconds=statistics.median(times), times=times, visits=float(Dcum.sum()))
out["peak_mb"] = (status("VmHWM") - base) / 1024
print(json.dumps(out))
"""

# Run under this interpreter, one size per process, so that peak memory is that size's alone.
OURS = r"""
import json, sys, time
import numpy as np
import torch
torch.set_num_threads(1)
from benchmarks._common import median_time
from rewardgp.irl.mdp import TabularMDP, random_mdp, renormalize_rows
from rewardgp.irl.soft_vi import (soft_value_iteration, soft_value_iteration_finite, state_visitation,
                                  state_visitation_finite)

states, horizon, repeats, path = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
def status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key + ":"):
            return int(line.split()[1])
base = status("VmRSS")
if path != "-":
    z = np.load(path)
    width = int(np.bincount(z["s"] * 5 + z["a"], minlength=states * 5).max())
    succ = torch.zeros(states, 5, width, dtype=torch.long)
    prob = torch.zeros(states, 5, width, dtype=torch.float64)
    slot = torch.zeros(states, 5, dtype=torch.long)
    s_, a_ = torch.from_numpy(z["s"]), torch.from_numpy(z["a"])
    order = torch.arange(len(s_))
    first = torch.zeros(states * 5, dtype=torch.long)
    pair = s_ * 5 + a_
    counts = torch.bincount(pair, minlength=states * 5)
    first[1:] = torch.cumsum(counts, 0)[:-1]
    k = order - first[pair]
    succ[s_, a_, k] = torch.from_numpy(z["t"])
    prob[s_, a_, k] = torch.from_numpy(z["p"])
    # seals' float32 rows, cast to float64: off 1 by float32 rounding, renormalised explicitly.
    mdp = TabularMDP(succ, renormalize_rows(prob, precision=torch.float32), 1.0, torch.from_numpy(z["initial"]))
    reward = torch.from_numpy(z["reward"])
else:
    mdp = random_mdp(states, 5, branch_factor=5, discount=1.0, generator=torch.Generator().manual_seed(0))
    reward = torch.randn(states, generator=torch.Generator().manual_seed(1), dtype=torch.float64)

def finite():
    return state_visitation_finite(mdp, soft_value_iteration_finite(mdp, reward, horizon=horizon), horizon=horizon)

def finite_via_probabilities():
    pi = soft_value_iteration_finite(mdp, reward, horizon=horizon).policy
    return state_visitation_finite(mdp, pi, horizon=horizon)

discounted = TabularMDP(mdp.successors, mdp.probabilities, 0.9, mdp.initial)
info = {}
def to_tolerance():
    sol = soft_value_iteration(discounted, reward, tolerance=1e-8)
    info["iterations"] = sol.iterations
    return state_visitation(discounted, sol.policy, tolerance=1e-8)

with torch.no_grad():
    visits = float(finite().sum())
    seconds, times = median_time(finite, repeats=repeats)
    via_pi_seconds, _ = median_time(finite_via_probabilities, repeats=repeats)
    tol_seconds, _ = median_time(to_tolerance, repeats=repeats)
    # One soft Bellman sweep, alone.
    v = torch.zeros(states, dtype=torch.float64)
    r = reward[:, None]
    sweep = lambda: torch.logsumexp(torch.add(r, mdp.expected(v), alpha=0.9), -1)
    sweep_seconds, _ = median_time(sweep, repeats=50, warmup=5)
csr = mdp._forward
nnz = csr.values().numel()
csr_bytes = csr.values().element_size() * nnz + csr.col_indices().element_size() * nnz + \
    csr.crow_indices().element_size() * csr.crow_indices().numel()
print(json.dumps({"seconds": seconds, "times": times, "via_pi_seconds": via_pi_seconds, "visits": visits, "tol_seconds": tol_seconds,
                  "tol_iterations": info["iterations"], "sweep_seconds": sweep_seconds, "nnz": nnz,
                  "csr_bytes": csr_bytes,
                  "peak_mb": (status("VmHWM") - base) / 1024}))
"""

GPIRL_FIT = r"""
import json, time
import torch
torch.set_num_threads(1)
from rewardgp.irl.demonstrations import sample_demonstrations
from rewardgp.irl.gpirl import gpirl
from rewardgp.irl.metrics import expected_value_difference
from rewardgp.irl.soft_vi import soft_value_iteration
from rewardgp.tasks.objectworld import objectworld
g = torch.Generator().manual_seed(0)
world = objectworld(32, generator=g)
expert = soft_value_iteration(world.mdp, world.reward).policy
demos = sample_demonstrations(world.mdp, expert, num_trajectories=16, horizon=8, generator=g)
start = time.perf_counter()
result = gpirl(world.mdp, world.features, demos, generator=g)
seconds = time.perf_counter() - start
print(json.dumps({"seconds": seconds, "inducing": int(result.inducing_states.numel()),
                  "demonstrated": int(torch.unique(demos.states).numel()),
                  "evaluations": result.optimization.evaluations,
                  "evd": float(expected_value_difference(world.mdp, world.reward, result.reward))}))
"""


def bandwidth(repeats: int = 5) -> tuple[float, float]:
    """This machine's memory bandwidth on one thread: (read GB/s from a sum, copy GB/s counting
    read plus write), on 512 MiB arrays, medians."""
    x = torch.ones(2**26, dtype=torch.float64)
    y = torch.empty_like(x)
    y.copy_(x)
    read, _ = median_time(lambda: x.sum(), repeats=repeats)
    copy, _ = median_time(lambda: y.copy_(x), repeats=repeats)
    nbytes = x.numel() * x.element_size()
    return nbytes / read / 1e9, 2 * nbytes / copy / 1e9


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1024, 4096, 16384, 65536])
    parser.add_argument("--repeats", type=int, default=3, help="imitation's runs per size (about 25 s each at 4,096)")
    parser.add_argument("--our-repeats", type=int, default=21, help="our runs per size")
    parser.add_argument("--peer-python", default=".venv-bench/bin/python")
    parser.add_argument("--gpirl", action=argparse.BooleanOptionalAction, default=True, help="time one GPIRL fit")
    args = parser.parse_args()
    set_threads(1)
    root = Path(__file__).parents[1]
    peer = Path(args.peer_python)
    has_peer = peer.exists()
    read_bw, copy_bw = bandwidth()
    lines: list[str] = []

    def say(line: str) -> None:
        print(line, flush=True)
        lines.append(line)

    say(machine_text())
    say(
        f"soft value iteration + visitation, finite horizon {HORIZON}, discount 1, {ACTIONS} actions, "
        f"branch factor <= {BRANCH}, float64, 1 thread; medians of {args.our_repeats} (ours) and {args.repeats} "
        "(imitation)"
    )
    say(f"memory bandwidth (1 thread): read {read_bw:.1f} GB/s, copy {copy_bw:.1f} GB/s (read + write)")
    say("load average (1, 5, 15 min) at the start: " + ", ".join(f"{x:.2f}" for x in os.getloadavg()))
    if not has_peer:
        say(f"(no {peer}: imitation not measured; see this module's docstring to create it)")
    header = (
        f"{'states':>7} {'ours s':>9} {'via pi s':>9} {'imitation s':>12} {'ratio':>8} {'ours MB':>8} {'imit. MB':>9} "
        f"{'tol. pass s':>11} {'sweeps':>6} {'sweep ms':>9} {'GB/s':>6} {'of read bw':>10}"
    )
    say(header)
    say("-" * len(header))
    rows = []
    one_thread = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    with tempfile.TemporaryDirectory() as tmp:
        for states in args.sizes:
            path = str(Path(tmp) / f"mdp{states}.npz")
            peer_out: dict = {}
            if has_peer and states <= PEER_LIMIT:
                done = subprocess.run(
                    [str(peer), "-c", PEER, str(states), str(HORIZON), str(args.repeats), path, "1"],
                    check=True,
                    capture_output=True,
                    text=True,
                    cwd=root,
                    env=one_thread,
                )
                peer_out = json.loads(done.stdout.strip().splitlines()[-1])
            ours_done = subprocess.run(
                [
                    sys.executable,
                    "-c",
                    OURS,
                    str(states),
                    str(HORIZON),
                    str(args.our_repeats),
                    path if peer_out else "-",
                ],
                check=True,
                capture_output=True,
                text=True,
                cwd=root,
            )
            ours = json.loads(ours_done.stdout.strip().splitlines()[-1])
            if peer_out.get("visits") is not None:
                # imitation counts D_0..D_T (T + 1 rows), we count D_0..D_{T-1}.
                assert abs(peer_out["visits"] - (HORIZON + 1)) < 1e-6 and abs(ours["visits"] - HORIZON) < 1e-6
            # Bytes one Bellman sweep must move at least: the CSR matrix once, Q written and read.
            sweep_bytes = ours["csr_bytes"] + 2 * states * ACTIONS * 8
            achieved = sweep_bytes / ours["sweep_seconds"] / 1e9
            imit = peer_out.get("seconds")
            dense_gb = states * states * ACTIONS * 8 / 1e9
            imit_text = f"{imit:.3f}" if imit else f"(needs {dense_gb:.0f} GB)"
            ratio_text = f"{imit / ours['seconds']:.0f}x" if imit else "-"
            peer_mb = f"{peer_out['peak_mb']:.0f}" if imit else "-"
            say(
                f"{states:>7} {ours['seconds']:>9.4f} {ours['via_pi_seconds']:>9.4f} {imit_text:>12} {ratio_text:>8} "
                f"{ours['peak_mb']:>8.1f} "
                f"{peer_mb:>9} {ours['tol_seconds']:>11.3f} {ours['tol_iterations']:>6} "
                f"{ours['sweep_seconds'] * 1e3:>9.3f} {achieved:>6.2f} {achieved / read_bw:>9.0%}"
            )
            rows.append({"states": states, "ours": ours, "imitation": peer_out})
    say(
        "ours s / imitation s: one finite-horizon pass (partition + occupancy), the visitation read off the soft VI "
        "solution; via pi s: the same with the T x S x A probabilities built and passed (both ours). tol. pass: gamma 0.9, soft VI to "
        "1e-8 (MacQueen bounds) plus visitation to 1e-8. sweep: one soft Bellman backup; GB/s = (CSR bytes + "
        "Q written and read) / sweep time."
    )
    if args.gpirl:
        done = subprocess.run([sys.executable, "-c", GPIRL_FIT], check=True, capture_output=True, text=True, cwd=root)
        fit = json.loads(done.stdout.strip().splitlines()[-1])
        say(
            f"GPIRL fit, objectworld 32 x 32, 16 demonstrations of 8 steps, seed 0: {fit['seconds']:.1f} s "
            f"({fit['inducing']} inducing states: the {fit['demonstrated']} demonstrated ones plus random ones up "
            f"to 64, as the reference; {fit['evaluations']} objective evaluations), EVD {fit['evd']:.3f}"
        )
        rows.append({"gpirl_fit": fit})
    say("load average (1, 5, 15 min) at the end: " + ", ".join(f"{x:.2f}" for x in os.getloadavg()))
    Path(root / "benchmarks" / "results").mkdir(exist_ok=True)
    (root / "benchmarks" / "results" / "irl_speed.json").write_text(json.dumps(rows, indent=2) + "\n")
    (root / "benchmarks" / "results" / "irl_speed.txt").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
