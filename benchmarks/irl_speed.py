"""Speed of one soft value iteration with visitation frequencies, the inner loop of MaxEnt IRL
(issue 4, issue 16), next to HumanCompatibleAI imitation's tabular MCE IRL in the same run.

Like for like: finite horizon 50, discount 1, 5 actions, seals' ``RandomTransitionEnv`` with
branch factor 5 (each pair reaches 1..5 random states). At 1,024 and 4,096 states the very MDP
seals builds is handed to both: imitation runs ``mce_partition_fh`` + ``mce_occupancy_measures``
on its dense ``S x A x S`` array, we run ``soft_value_iteration_finite`` +
``state_visitation_finite`` on the same transitions stored sparsely. Larger sizes use our own
generator of the same recipe (seals' dense array would need ``S^2 A`` floats: 5.4 GB in float32
at 16,384 states, 86 GB at 65,536). Also timed: the same pass with its reward gradient, the
discounted pass the IRL learners run (``gamma = 0.9``, soft value iteration to ``1e-8`` plus
visitation), and one soft Bellman sweep alone.

imitation is never a dependency of rewardgp: ``make install`` puts imitation 1.0.1, seals 0.2.1 and
their pure-Python dependencies in ``.venv/imitation-test`` (``REWARDGP_IMITATION_PATH`` overrides
it; see ``tests/irl/_imitation_peer.py``), which only imitation's worker process puts first on its
path. Both sides run in worker processes with one thread (``OMP_NUM_THREADS``,
``OPENBLAS_NUM_THREADS``, ``MKL_NUM_THREADS`` = 1) that the parent drives in turn: one imitation
run, then a few of ours, and again, so that both see the same load. Each run's wall time and process
CPU time are recorded; the tables give medians of both, and the ratio of each. Peak memory is a
process's peak resident set (``VmHWM``) during the runs, over what it held before them (the peak is
reset through ``/proc/self/clear_refs``); for imitation it includes its dense array.

Bandwidth: the one-thread read bandwidth is a ``sum`` over float64 arrays from 1 MiB (in L2) to
1 GiB, timed by process CPU time; "out of cache" is the best figure at 256 MiB and above. A sweep's
bytes are those it must move at least: the forward CSR matrix as stored (values, column and row
indices, padding included) plus ``Q`` written and read once; the share is those bytes over the
sweep's process CPU time, against the out-of-cache read bandwidth.

The table is printed and written to ``benchmarks/results/irl_speed.txt`` (raw figures in ``irl_speed.json``).

Usage: ``python -m benchmarks.irl_speed [--sizes 1024 4096 16384 65536] [--repeats 5] [--our-repeats 5]``
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from benchmarks._common import machine_text, set_threads

ROOT = Path(__file__).resolve().parents[1]
HORIZON = 50
ACTIONS = 5
BRANCH = 5
PEER_LIMIT = 4096  # largest size at which imitation's dense layout is run (S^2 A floats)
PEER_PATH = Path(os.environ.get("REWARDGP_IMITATION_PATH", ROOT / ".venv" / "imitation-test"))
ONE_THREAD = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}

# Shared by both workers: memory readings and the request loop.
WORKER = r"""
import json, sys, time
def status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key + ":"):
            return int(line.split()[1])
def reset_peak():
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
def timed(fn, k):
    walls, cpus = [], []
    for _ in range(k):
        w, c = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return {"wall": walls, "cpu": cpus}
def serve(run, extras=lambda: {}, base=None):
    base = status("VmRSS") if base is None else base
    reset_peak()
    for line in sys.stdin:
        words = line.split()
        if words[0] == "run":
            out = timed(run, int(words[1]))
        elif words[0] == "extras":
            out = extras()
        else:
            out = {"peak_mb": (status("VmHWM") - base) / 1024}
        print(json.dumps(out), flush=True)
        if words[0] == "stop":
            return
"""

# imitation's side, with .venv/imitation-test first on the path: build seals' MDP, save it, serve runs.
PEER = (
    WORKER
    + r"""
import numpy as np
from seals.diagnostics.random_trans import RandomTransitionEnv
from imitation.algorithms.mce_irl import mce_occupancy_measures, mce_partition_fh
import imitation
states, horizon, path = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
base = status("VmRSS")  # before seals' dense array
env = RandomTransitionEnv(n_states=states, n_actions=5, branch_factor=5, horizon=horizon, random_obs=False,
                          generator_seed=0)
T = env.transition_matrix
s, a, t = np.nonzero(T)
reward = np.random.default_rng(1).normal(size=states)
np.savez(path, s=s, a=a, t=t, p=T[s, a, t].astype(np.float64), initial=env.initial_state_dist, reward=reward)
def one():
    _, _, pi = mce_partition_fh(env, reward=reward, discount=1.0)
    return mce_occupancy_measures(env, pi=pi, discount=1.0)
D, Dcum = one()
print(json.dumps({"dense_bytes": int(T.nbytes), "visits": float(Dcum.sum()), "version": imitation.__version__}),
      flush=True)
serve(one, base=base)
"""
)

# Ours, under this interpreter: the same MDP (or our generator's), the passes, the sweep alone.
OURS = (
    WORKER
    + r"""
import ctypes
import numpy as np
import torch
torch.set_num_threads(1)
from benchmarks._common import median_time
from rewardgp.irl.mdp import TabularMDP, random_mdp, renormalize_rows
from rewardgp.irl.soft_vi import (soft_value_iteration, soft_value_iteration_finite, state_visitation,
                                  state_visitation_finite)
from rewardgp.irl.soft_vi.backup import _SoftBackup

states, horizon, path = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
if path != "-":
    z = np.load(path)
    pair = torch.from_numpy(z["s"] * 5 + z["a"])
    width = int(torch.bincount(pair, minlength=states * 5).max())
    first = torch.zeros(states * 5, dtype=torch.long)
    first[1:] = torch.cumsum(torch.bincount(pair, minlength=states * 5), 0)[:-1]
    slot = torch.arange(len(pair)) - first[pair]
    succ = torch.zeros(states * 5, width, dtype=torch.long)
    prob = torch.zeros(states * 5, width, dtype=torch.float64)
    succ[pair, slot] = torch.from_numpy(z["t"])
    prob[pair, slot] = torch.from_numpy(z["p"])
    # seals' float32 rows, cast to float64: off 1 by float32 rounding, renormalised explicitly.
    prob = renormalize_rows(prob.view(states, 5, width), precision=torch.float32)
    mdp = TabularMDP(succ.view(states, 5, width), prob, 1.0, torch.from_numpy(z["initial"]))
    reward = torch.from_numpy(z["reward"])
else:
    mdp = random_mdp(states, 5, branch_factor=5, discount=1.0, generator=torch.Generator().manual_seed(0))
    reward = torch.randn(states, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
discounted = TabularMDP(mdp.successors, mdp.probabilities, 0.9, mdp.initial)
weights = torch.linspace(0, 1, states, dtype=torch.float64)

def finite():
    with torch.no_grad():
        return state_visitation_finite(mdp, soft_value_iteration_finite(mdp, reward, horizon=horizon), horizon=horizon)

def finite_via_probabilities():
    with torch.no_grad():
        pi = soft_value_iteration_finite(mdp, reward, horizon=horizon).policy
        return state_visitation_finite(mdp, pi, horizon=horizon)

def with_gradient():
    r = reward.clone().requires_grad_()
    visits = state_visitation_finite(mdp, soft_value_iteration_finite(mdp, r, horizon=horizon), horizon=horizon)
    visits.sum(0).dot(weights).backward()

info = {}
def to_tolerance():
    with torch.no_grad():
        sol = soft_value_iteration(discounted, reward, tolerance=1e-8)
        info["iterations"] = sol.iterations
        return state_visitation(discounted, sol.policy, tolerance=1e-8)

def peak_mb(fn):
    # Freed memory that malloc keeps is resident already and would hide the pass's own peak.
    ctypes.CDLL("libc.so.6").malloc_trim(0)
    before = status("VmRSS")
    reset_peak()
    fn()
    return (status("VmHWM") - before) / 1024

def extras():
    out = {}
    for name, fn in (("via_pi", finite_via_probabilities), ("gradient", with_gradient), ("tolerance", to_tolerance)):
        fn()
        out[name] = timed(fn, 3)
    out["tol_iterations"] = info["iterations"]
    out["finite_peak_mb"], out["gradient_peak_mb"] = peak_mb(finite), peak_mb(with_gradient)
    with torch.no_grad():
        v = 0.9 * soft_value_iteration_finite(mdp, reward, horizon=horizon).values[0]
        by_action = reward.unsqueeze(0).expand(5, states)
        backup, q, values = _SoftBackup(discounted, by_action), torch.empty(5, states, dtype=torch.float64), torch.empty_like(v)
        per_pair = _SoftBackup(discounted, by_action.contiguous())  # a reward per state-action, through Q
        old = lambda: torch.logsumexp(torch.add(reward[:, None], discounted.expected(v), alpha=0.9), -1)
        for name, fn in (("sweep", lambda: backup(v, q, values)), ("sweep_per_pair", lambda: per_pair(v, q, values)),
                         ("sweep_expression", old), ("product", lambda: discounted.expected_by_action(v, out=q))):
            out[name] = timed(fn, 5)  # warm-up
            out[name] = timed(fn, 60)
    csr = mdp._forward
    nnz = csr.values().numel()
    out["csr_bytes"] = (csr.values().element_size() + csr.col_indices().element_size()) * nnz + \
        csr.crow_indices().element_size() * csr.crow_indices().numel()
    out["stored_entries"] = int((mdp.probabilities > 0).sum())
    out["nnz"] = nnz
    tensors = [mdp.successors, mdp.probabilities, mdp.initial, mdp._forward.values(), mdp._forward.col_indices(),
               mdp._forward.crow_indices(), mdp._backward.values(), mdp._backward.col_indices(),
               mdp._backward.crow_indices()]
    out["mdp_bytes"] = sum(t.numel() * t.element_size() for t in tensors)
    return out

finite()
with_gradient()
print(json.dumps({"visits": float(finite().sum())}), flush=True)
serve(finite, extras)
"""
)


# One GPIRL fit (issue 16's fit times), on request (--gpirl).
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
start, cpu = time.perf_counter(), time.process_time()
result = gpirl(world.mdp, world.features, demos, generator=g)
seconds, cpu = time.perf_counter() - start, time.process_time() - cpu
print(json.dumps({"seconds": seconds, "cpu_seconds": cpu, "inducing": int(result.inducing_states.numel()),
                  "evaluations": result.optimization.evaluations,
                  "evd": float(expected_value_difference(world.mdp, world.reward, result.reward))}))
"""


class Worker:
    """A worker process answering ``run K``, ``extras`` and ``stop`` with one JSON line each."""

    def __init__(self, code: str, args: list[str], *, env: dict[str, str]) -> None:
        self.process = subprocess.Popen(
            [sys.executable, "-c", code, *args],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            cwd=ROOT,
            env={**os.environ, **ONE_THREAD, **env},
        )
        self.ready = self._answer()

    def _answer(self) -> dict:
        line = self.process.stdout.readline()
        if not line:
            raise RuntimeError(f"a benchmark worker exited with status {self.process.wait()}")
        return json.loads(line)

    def ask(self, request: str) -> dict:
        self.process.stdin.write(request + "\n")
        self.process.stdin.flush()
        return self._answer()

    def stop(self) -> float:
        peak = self.ask("stop")["peak_mb"]
        self.process.wait()
        return peak


def read_bandwidth(mib: int, *, repeats: int = 5) -> float:
    """One thread's read bandwidth in GB/s: a ``sum`` over ``mib`` MiB of float64, by its median
    process CPU time (on a loaded machine the wall clock counts the time others run)."""
    x = torch.ones(mib * 2**20 // 8, dtype=torch.float64)
    x.sum()
    times = []
    for _ in range(max(repeats, int(256 / mib))):
        start = time.process_time()
        x.sum()
        times.append(time.process_time() - start)
    return x.numel() * 8 / statistics.median(times) / 1e9


def bandwidth_curve() -> dict[int, float]:
    return {mib: read_bandwidth(mib) for mib in (1, 4, 16, 64, 256, 1024)}


def pass_memory(states: int, *, actions: int = ACTIONS, successors: int = BRANCH, horizon: int = HORIZON) -> dict:
    """Bytes one finite-horizon pass (float64, one reward) needs, from the arrays it holds.

    The MDP: ``successors`` (int64) and ``probabilities``, ``S A K`` each; the forward CSR matrix with
    rows padded to ``K`` (float64 values, int32 columns, ``A S + 1`` int32 row offsets); its transpose,
    at most ``S A K`` entries. The pass: the log-policy ``T A S``, values and visitation ``T S`` each,
    scratch ``A S`` a few times. Its gradient adds the log-policy's gradient and the visitation's
    policy gradient (``T A S`` each) and the values' (``T S``).
    """
    pairs = states * actions
    entries = pairs * successors
    mdp = entries * (8 + 8) + entries * (8 + 4) + (pairs + 1) * 4 + entries * (8 + 4) + (states + 1) * 4
    steps = horizon * pairs * 8
    forward = steps + 2 * horizon * states * 8 + 4 * pairs * 8
    return {"mdp": mdp, "pass": forward, "gradient": forward + 2 * steps + horizon * states * 8}


def median(xs: list[float]) -> float:
    return statistics.median(xs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1024, 4096, 16384, 65536])
    parser.add_argument("--repeats", type=int, default=5, help="imitation's runs per size (interleaved with ours)")
    parser.add_argument("--our-repeats", type=int, default=5, help="our runs after each of imitation's")
    parser.add_argument("--gpirl", action=argparse.BooleanOptionalAction, default=False, help="also time one GPIRL fit")
    args = parser.parse_args()
    set_threads(1)
    has_peer = PEER_PATH.is_dir()
    curve_start = bandwidth_curve()
    lines: list[str] = []

    def say(line: str) -> None:
        print(line, flush=True)
        lines.append(line)

    say(machine_text())
    say(
        f"soft value iteration + visitation, finite horizon {HORIZON}, discount 1, {ACTIONS} actions, "
        f"branch factor <= {BRANCH}, float64, 1 thread; imitation's runs interleaved with ours "
        f"({args.repeats} of imitation's, each followed by {args.our_repeats} of ours); medians"
    )
    say(
        "read bandwidth, 1 thread, sum over float64 (MiB: GB/s): "
        + ", ".join(f"{k}: {v:.1f}" for k, v in curve_start.items())
    )
    if not has_peer:
        say(f"(no {PEER_PATH}: imitation not measured; `make install` puts it there)")
    header = (
        f"{'states':>7} {'ours ms':>8} {'cpu ms':>8} {'imitation s':>11} {'cpu s':>7} {'ratio':>7} {'cpu ratio':>9} "
        f"{'ours MB':>8} {'imit. MB':>8} {'via pi ms':>9} {'+grad ms':>9} {'tol. ms':>8} {'sweeps':>6}"
    )
    say(header)
    say("-" * len(header))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for states in args.sizes:
            path = str(Path(tmp) / f"mdp{states}.npz")
            peer = None
            if has_peer and states <= PEER_LIMIT:
                peer = Worker(PEER, [str(states), str(HORIZON), path], env={"PYTHONPATH": str(PEER_PATH)})
            ours = Worker(OURS, [str(states), str(HORIZON), path if peer else "-"], env={"PYTHONPATH": str(ROOT)})
            if peer:
                # imitation counts D_0..D_T (T + 1 rows), we count D_0..D_{T-1}.
                assert abs(peer.ready["visits"] - (HORIZON + 1)) < 1e-6, peer.ready
            assert abs(ours.ready["visits"] - HORIZON) < 1e-6, ours.ready
            load = [os.getloadavg()[0]]
            peer_runs: dict[str, list[float]] = {"wall": [], "cpu": []}
            our_runs: dict[str, list[float]] = {"wall": [], "cpu": []}
            # imitation takes 20-40 s a run at 4,096 states: at most 3 runs there.
            for _ in range((args.repeats if states <= 1024 else min(args.repeats, 3)) if peer else 1):
                if peer:
                    for key, value in peer.ask("run 1").items():
                        peer_runs[key] += value
                for key, value in ours.ask(f"run {args.our_repeats}").items():
                    our_runs[key] += value
                load.append(os.getloadavg()[0])
            extra = ours.ask("extras")
            ours.stop()
            ours_peak = extra["finite_peak_mb"]
            peer_peak = peer.stop() if peer else None
            wall, cpu = median(our_runs["wall"]), median(our_runs["cpu"])
            if peer:
                p_wall, p_cpu = median(peer_runs["wall"]), median(peer_runs["cpu"])
                peer_text = f"{p_wall:>11.3f} {p_cpu:>7.3f} {p_wall / wall:>6.0f}x {p_cpu / cpu:>8.0f}x"
                peer_mb = f"{peer_peak:>8.0f}"
            else:
                dense_gb = states * states * ACTIONS * 4 / 1e9
                peer_text, peer_mb = f"{f'({dense_gb:.0f} GB dense)':>29} {'-':>8}", f"{'-':>8}"
            say(
                f"{states:>7} {wall * 1e3:>8.2f} {cpu * 1e3:>8.2f} {peer_text} {ours_peak:>8.1f} {peer_mb} "
                f"{median(extra['via_pi']['wall']) * 1e3:>9.2f} {median(extra['gradient']['wall']) * 1e3:>9.2f} "
                f"{median(extra['tolerance']['wall']) * 1e3:>8.2f} {extra['tol_iterations']:>6}"
            )
            rows.append(
                {
                    "states": states,
                    "ours": our_runs,
                    "imitation": peer_runs if peer else None,
                    "imitation_version": peer.ready.get("version") if peer else None,
                    "ours_peak_mb": ours_peak,
                    "imitation_peak_mb": peer_peak,
                    "extras": extra,
                    "load_1min": load,
                }
            )
    say(
        "ours / imitation: one finite-horizon pass (partition + occupancy; the visitation read off the soft VI "
        "solution), wall and process CPU time; ratio = imitation's median over ours, for each. via pi: the same "
        "with the T x S x A probabilities built and passed; +grad: the pass and its reward gradient; tol.: "
        "gamma 0.9, soft VI to 1e-8 (MacQueen bounds) plus visitation to 1e-8, with its sweeps. MB: peak "
        "resident memory over what was held before (ours: one plain pass, the MDP already built; imitation: "
        "its runs and its dense array)."
    )
    curve_end = bandwidth_curve()
    out_of_cache = max(v for k, v in {**curve_start}.items() if k >= 256)
    out_of_cache_end = max(v for k, v in curve_end.items() if k >= 256)
    say("")
    say(
        f"one soft Bellman sweep (gamma 0.9, one state reward), medians of 60, against the out-of-cache read "
        f"bandwidth ({out_of_cache:.1f} GB/s at the start, {out_of_cache_end:.1f} at the end):"
    )
    header = (
        f"{'states':>7} {'MB moved':>8} {'sweep us':>9} {'cpu us':>7} {'GB/s':>6} {'of bw':>6} {'product cpu':>11} "
        f"{'S x A reward cpu':>18} {'old expression cpu':>17} {'useful MB':>9}"
    )
    say(header)
    say("-" * len(header))
    for row in rows:
        extra, states = row["extras"], row["states"]
        moved = extra["csr_bytes"] + 2 * states * ACTIONS * 8
        useful = extra["stored_entries"] * 12 + (states * ACTIONS + 1) * 4 + 2 * states * ACTIONS * 8
        sweep, sweep_cpu = median(extra["sweep"]["wall"]), median(extra["sweep"]["cpu"])
        rate = moved / sweep_cpu / 1e9
        say(
            f"{states:>7} {moved / 1e6:>8.2f} {sweep * 1e6:>9.0f} {sweep_cpu * 1e6:>7.0f} {rate:>6.2f} "
            f"{rate / out_of_cache:>6.0%} {median(extra['product']['cpu']) * 1e6:>11.0f} "
            f"{median(extra['sweep_per_pair']['cpu']) * 1e6:>18.0f} "
            f"{median(extra['sweep_expression']['cpu']) * 1e6:>17.0f} {useful / 1e6:>9.2f}"
        )
    say(
        "MB moved: the forward CSR matrix as stored (rows padded to one length) plus Q written and read; GB/s and "
        "share: MB moved over the sweep's process CPU time; useful MB: the same without the padding; the last "
        "three columns in us of process CPU time; product: the CSR product alone, into Q; S x A reward: the sweep for a "
        "reward per state-action (added to Q); old expression: logsumexp(r + gamma E V) as it was written before issue 16."
    )
    say("")
    say("memory, computed from the arrays (one finite pass, horizon 50, 5 actions, 5 successors, float64):")
    for row in rows:
        model = pass_memory(row["states"])
        extra = row["extras"]
        say(
            f"  {row['states']:>7} states: MDP {model['mdp'] / 1e6:.1f} MB computed, {extra['mdp_bytes'] / 1e6:.1f} MB "
            f"held; pass {model['pass'] / 1e6:.1f} MB computed, {extra['finite_peak_mb'] * 1.048576:.1f} MB measured "
            f"peak; with gradient {model['gradient'] / 1e6:.1f} MB computed, "
            f"{extra['gradient_peak_mb'] * 1.048576:.1f} MB measured"
        )
    for states in (2**20, 10 * 2**20):
        model = pass_memory(states)
        say(
            f"  {states:>7} states (computed only): MDP {model['mdp'] / 1e9:.2f} GB, pass {model['pass'] / 1e9:.2f} GB, "
            f"with gradient {(model['mdp'] + model['gradient']) / 1e9:.1f} GB in all"
        )
    if args.gpirl:
        done = subprocess.run(
            [sys.executable, "-c", GPIRL_FIT],
            check=True,
            capture_output=True,
            text=True,
            cwd=ROOT,
            env={**os.environ, **ONE_THREAD, "PYTHONPATH": str(ROOT)},
        )
        fit = json.loads(done.stdout.strip().splitlines()[-1])
        say(
            f"GPIRL fit, objectworld 32 x 32, 16 demonstrations of 8 steps, seed 0: {fit['seconds']:.1f} s wall, "
            f"{fit['cpu_seconds']:.1f} s CPU ({fit['inducing']} inducing states, {fit['evaluations']} objective "
            f"evaluations), EVD {fit['evd']:.3f}"
        )
        rows.append({"gpirl_fit": fit})
    say("load average (1, 5, 15 min) at the end: " + ", ".join(f"{x:.2f}" for x in os.getloadavg()))
    (ROOT / "benchmarks" / "results").mkdir(exist_ok=True)
    payload = {"machine": machine_text(), "bandwidth": {"start": curve_start, "end": curve_end}, "rows": rows}
    (ROOT / "benchmarks" / "results" / "irl_speed.json").write_text(json.dumps(payload, indent=1) + "\n")
    (ROOT / "benchmarks" / "results" / "irl_speed.txt").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
