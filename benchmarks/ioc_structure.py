"""The structured Laplace likelihood against dense autograd on the 8-link arm (issue 5).

For one locally optimal example of ``T`` steps (``T = 16 ... 256``) on the 8-link arm with the
linear reward (25 bump features, at the true weights), the time of the log-likelihood *and* its gradient in the reward weights:

- ``structured``: :class:`rewardgp.irl.ioc.Likelihood` (the Riccati recursion, autograd through
  it); its one-time precomputation (the end effector's Jacobian and Hessian by
  pytorch-kinematics, per example) is timed separately as ``precompute`` (median of
  ``--repeats`` constructions: a single one was too noisy on shared cores);
- ``dense algebra``: the same stage derivatives assembled into the full ``T d_u x T d_u``
  Hessian ``J^T H_x J + H_u`` (:func:`rewardgp.irl.ioc.dense_action_hessian`), Cholesky, autograd
  (the reference code's path for nonlinear dynamics);
- ``dense autograd``: the Hessian of the summed reward over the whole action sequence by
  ``torch.autograd.functional.hessian`` through pytorch-kinematics (plain autograd: its chains do
  not work under ``torch.func``), ``create_graph`` for the weight gradient, dense solve and log
  determinant. Timed once per ``T`` (it takes minutes at the largest ``T``) and skipped above
  ``--dense-max-T``.

Every value and gradient is checked against the structured one in the same run. Prints times
(medians), ratios, and the slopes of log time against log T (1 is linear, the issue's target);
the table is also written to ``benchmarks/results/ioc_structure.txt``.

Usage: ``python -m benchmarks.ioc_structure [--threads 1] [--repeats 5] [--dense-max-T 256]``
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import torch

from benchmarks._common import machine_text, median_time, set_threads
from rewardgp.irl.ioc import Likelihood, LinearReward, Trajectories, dense_action_hessian
from rewardgp.irl.trajopt import demonstrations
from rewardgp.tasks.arm_ioc import ArmIOC


def example(T: int, links: int = 8) -> tuple[ArmIOC, Trajectories, torch.Tensor]:
    """A locally optimal example of ``T`` steps and the true weights in units of the control cost
    (there ``-H`` is positive definite, as at any strict local maximum)."""
    task = ArmIOC(links=links, horizon=T)
    demos = demonstrations(task, 1, optimal="local", generator=torch.Generator().manual_seed(0))
    w = torch.zeros(25, dtype=torch.float64)
    w[12] = task.plane.peak / task.step_cost
    w[[6, 8, 16, 18]] = task.plane.pit / task.step_cost
    return task, demos, w


def structured(likelihood: Likelihood, w: torch.Tensor) -> tuple[float, torch.Tensor]:
    w = w.clone().requires_grad_(True)
    value = likelihood.terms({"state_weights": w}).log_likelihood.sum()
    (grad,) = torch.autograd.grad(value, w)
    return float(value.detach()), grad


def dense_algebra(likelihood: Likelihood, w: torch.Tensor) -> tuple[float, torch.Tensor]:
    w = w.clone().requires_grad_(True)
    g, H = dense_action_hessian(likelihood.stage({"state_weights": w}), likelihood.lin)
    L = torch.linalg.cholesky(-H[0])
    x = torch.cholesky_solve(g[0].unsqueeze(-1), L).squeeze(-1)
    n = g.shape[-1]
    value = -0.5 * (g[0] @ x) + torch.log(torch.diagonal(L)).sum() - 0.5 * n * math.log(2 * math.pi)
    (grad,) = torch.autograd.grad(value, w)
    return float(value.detach()), grad


def dense_autograd(task: ArmIOC, demos: Trajectories, w: torch.Tensor) -> tuple[float, torch.Tensor]:
    w = w.clone().requires_grad_(True)
    T, d_u = demos.controls.shape[1:]
    start = demos.starts

    def total(u: torch.Tensor) -> torch.Tensor:
        states = task.rollout(start, u.reshape(1, T, d_u))
        z = task.reward_inputs(states, second_order=True)
        return (task.state_features(z) @ w).sum() + task.control_features(u.reshape(1, T, d_u)).sum()

    u = demos.controls.reshape(-1).clone().requires_grad_(True)
    (g,) = torch.autograd.grad(total(u), u, create_graph=True)
    H = torch.autograd.functional.hessian(total, u, create_graph=True)
    L = torch.linalg.cholesky(-H)
    x = torch.cholesky_solve(g.unsqueeze(-1), L).squeeze(-1)
    value = -0.5 * (g @ x) + torch.log(torch.diagonal(L)).sum() - 0.5 * g.numel() * math.log(2 * math.pi)
    (grad,) = torch.autograd.grad(value, w)
    return float(value.detach()), grad


def horizon_ok(horizon: int, limit: int) -> bool:
    """Whether dense autograd runs at this horizon."""
    return horizon <= limit


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--horizons", type=int, nargs="+", default=[16, 32, 64, 128, 256])
    parser.add_argument("--dense-max-T", type=int, default=256)
    args = parser.parse_args()
    set_threads(args.threads)
    lines = [
        machine_text(),
        f"8-link arm, one example, linear reward (25 features), float64, threads={args.threads}",
        f"value + weight gradient; precompute, structured and dense algebra: median of {args.repeats} runs",
    ]
    header = (
        f"{'T':>5} {'precompute s':>13} {'structured s':>13} {'dense alg. s':>13} {'ratio':>7} "
        f"{'dense autograd s':>17} {'ratio':>8} {'ratio w/ pre.':>14} {'max rel. diff':>14}"
    )
    lines += [header, "-" * len(header)]
    print("\n".join(lines), flush=True)
    rows = []
    for T in args.horizons:
        task, demos, w = example(T)
        reward = LinearReward.for_task(task)
        likelihood = Likelihood(task, reward, demos)
        precompute, _ = median_time(
            lambda task=task, reward=reward, demos=demos: Likelihood(task, reward, demos), repeats=args.repeats
        )
        value, grad = structured(likelihood, w)
        t_struct, _ = median_time(lambda likelihood=likelihood, w=w: structured(likelihood, w), repeats=args.repeats)
        v_alg, g_alg = dense_algebra(likelihood, w)
        t_alg, _ = median_time(
            lambda likelihood=likelihood, w=w: dense_algebra(likelihood, w), repeats=max(1, args.repeats // 2)
        )
        diff = max(abs(v_alg - value) / max(1.0, abs(value)), float((g_alg - grad).abs().max() / grad.abs().max()))
        t_auto = math.nan
        if horizon_ok(T, args.dense_max_T):
            started = time.perf_counter()
            v_auto, g_auto = dense_autograd(task, demos, w)
            t_auto = time.perf_counter() - started
            diff = max(diff, abs(v_auto - value) / max(1.0, abs(value)))
            diff = max(diff, float((g_auto - grad).abs().max() / grad.abs().max()))
        rows.append((T, precompute, t_struct))
        lines.append(
            f"{T:>5} {precompute:>13.4f} {t_struct:>13.4f} {t_alg:>13.4f} {t_alg / t_struct:>7.1f} "
            f"{t_auto:>17.3f} {t_auto / t_struct:>8.1f} {t_auto / (t_struct + precompute):>14.1f} {diff:>14.2e}"
        )
        print(lines[-1], flush=True)
    if len(rows) >= 2:
        x = torch.log(torch.tensor([r[0] for r in rows], dtype=torch.float64))
        for name, column in (("precompute", 1), ("structured", 2)):
            y = torch.log(torch.tensor([r[column] for r in rows], dtype=torch.float64))
            slope = float(((x - x.mean()) * (y - y.mean())).sum() / ((x - x.mean()) ** 2).sum())
            lines.append(f"{name} time ~ T^{slope:.2f} (least squares on log-log; 1 is linear)")
            print(lines[-1], flush=True)
    (Path(__file__).parent / "results" / "ioc_structure.txt").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
