"""The five-link via-point task's numbers (issue 3): what REPS and the loop are measured against.

Prints
- the initial policy's true return (mean and spread over sampled rollouts) and its mean policy's,
- the programmed expert's default noise (a fraction of that spread),
- the policy class's direct optimum (L-BFGS on the mean ``W phi(s)`` through the task, true
  reward), on training contexts and on fresh ones, with its reward terms,
- the time of one ``execute`` for 30 and 1000 rollouts (forward, and forward plus backward),
  with pytorch-kinematics (the task's path: two postures per rollout) next to a closed-form
  planar FK of the same two postures, and the full-path FK a plot needs.

and saves a figure (``--figure``): sampled paths of the initial policy and of the direct
optimum, and MuJoCo frames of one optimal rollout.

Usage: ``python -m benchmarks.via_point_task [--repeats 5] [--threads 1] [--figure PATH]``
"""

from __future__ import annotations

import argparse
import time

import torch

from benchmarks._common import machine_text, median_time, set_threads
from rewardgp.raters.expert import DEFAULT_NOISE_FRACTION, ProgrammedExpert, initial_reward_spread
from rewardgp.tasks.via_point import ViaPointTask, optimise_policy_mean


def sample_initial(task: ViaPointTask, n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    W0, Sigma0 = task.initial_policy()
    contexts = task.sample_contexts(n, generator=g)
    noise = torch.randn(n, task.parameter_dim, generator=g, dtype=torch.float64)
    return contexts, task.context_features(contexts) @ W0.T + noise @ torch.linalg.cholesky(Sigma0).T


def closed_form_outcomes(task: ViaPointTask, contexts: torch.Tensor, parameters: torch.Tensor) -> torch.Tensor:
    """The same outcomes with the planar FK written out (a peer for timing only)."""
    trajectory = task.joint_paths(parameters)
    q = trajectory.positions[:, [task.via_step, -1]]
    angles = torch.cumsum(q, -1)
    lengths = task.arm.link_lengths
    ee = torch.stack([(lengths * torch.cos(angles)).sum(-1), (lengths * torch.sin(angles)).sum(-1)], -1)
    effort = task.dmp.dt * (trajectory.accelerations[:, :-1] ** 2).sum(dim=(1, 2))
    return torch.cat([ee[:, 0] - contexts, ee[:, 1] - task.goal, effort[:, None]], -1)


def save_figure(task: ViaPointTask, weights: torch.Tensor, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    contexts, parameters = sample_initial(task, 20, seed=6)
    with torch.no_grad():
        initial = task.execute(contexts, parameters)
        best = task.execute(contexts, task.context_features(contexts) @ weights.T)
    fig = plt.figure(figsize=(12, 7.5))
    grid = fig.add_gridspec(2, 4, height_ratios=[2.2, 1])
    task.plot(initial, ax=fig.add_subplot(grid[0, :2]), title="initial policy (sampled)")
    task.plot(best, ax=fig.add_subplot(grid[0, 2:]), title="direct optimum of the mean W phi(s)")
    frames = task.render(best, 0, width=320, height=240, every=1)
    for i, t in enumerate((0, task.via_step // 2, task.via_step, frames.shape[0] - 1)):
        ax = fig.add_subplot(grid[1, i])
        ax.imshow(frames[t])
        ax.set_title(f"MuJoCo, t = {t * task.dmp.dt:.2f} s", fontsize=9)
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--figure", default="benchmarks/results/via_point_task.png")
    args = parser.parse_args()
    set_threads(args.threads)
    print(machine_text())
    task = ViaPointTask()
    print(
        f"ViaPointTask: p = {task.parameter_dim} parameters, d = {task.outcome_dim} outcomes, costs {task.cost_weights}"
    )
    print(f"threads: {torch.get_num_threads()}\n")

    # --- the initial policy
    contexts, parameters = sample_initial(task, 10_000, seed=1)
    with torch.no_grad():
        rollouts = task.execute(contexts, parameters)
        rewards = task.true_reward(rollouts)
        terms = task.reward_terms(rollouts.outcomes)
        W0, _ = task.initial_policy()
        mean_policy = task.true_reward(task.execute(contexts, task.context_features(contexts) @ W0.T))
    q = torch.quantile(rewards, torch.tensor([0.05, 0.5, 0.95], dtype=torch.float64))
    print("initial policy N(W0 phi(s), Sigma0), 10000 sampled rollouts:")
    print(
        f"  true return mean {rewards.mean():.3f}, std {rewards.std():.3f}, 5/50/95 % {q[0]:.2f} / {q[1]:.2f} / {q[2]:.2f}"
    )
    print(
        f"  mean cost terms via / goal / effort: {terms.mean(0)[0]:.3f} / {terms.mean(0)[1]:.3f} / {terms.mean(0)[2]:.3f}"
    )
    print(f"  its mean policy W0 phi(s) (no exploration): {mean_policy.mean():.3f}")
    spread_mean, spread_std = initial_reward_spread(task)
    expert = ProgrammedExpert(task)
    print(
        f"programmed expert default noise: {DEFAULT_NOISE_FRACTION:.3f} x spread {spread_std:.3f} "
        f"(5000 rollouts, seed 0; mean {spread_mean:.3f}) = {expert.noise_std:.4f}\n"
    )

    # --- the direct optimum of the policy class
    train = task.sample_contexts(200, generator=torch.Generator().manual_seed(2))
    fresh = task.sample_contexts(2000, generator=torch.Generator().manual_seed(3))
    start = time.perf_counter()
    optimum = optimise_policy_mean(task, train, max_iter=2000, restarts=4, generator=torch.Generator().manual_seed(4))
    seconds = time.perf_counter() - start
    with torch.no_grad():
        held = task.execute(fresh, task.context_features(fresh) @ optimum.weights.T)
        held_rewards = task.true_reward(held)
        held_terms = task.reward_terms(held.outcomes).mean(0)
    print("direct optimum of the mean W phi(s) (L-BFGS through the task, true reward, 4 restarts):")
    print(
        f"  200 training contexts: {optimum.mean_reward:.4f} (from {optimum.initial_mean_reward:.3f}); "
        f"{optimum.result.iterations} iterations, {optimum.result.evaluations} evaluations, {seconds:.1f} s, "
        f"{optimum.result.reason}"
    )
    print(f"  restarts reached: {', '.join(f'{-v:.4f}' for v in optimum.result.restart_values)}")
    print(
        f"  2000 fresh contexts: {held_rewards.mean():.4f} (std {held_rewards.std():.4f}); cost terms via / goal / "
        f"effort {held_terms[0]:.4f} / {held_terms[1]:.4f} / {held_terms[2]:.4f}"
    )
    print(
        f"  via miss median {held.outcomes[:, :2].norm(dim=-1).median():.3f} m, "
        f"goal miss median {held.outcomes[:, 2:4].norm(dim=-1).median():.3f} m\n"
    )

    if args.figure:
        save_figure(task, optimum.weights, args.figure)
        print(f"figure: {args.figure}\n")

    # --- speed
    print(f"execute timings (median of {args.repeats}):")
    print(
        f"  {'rollouts':>8}  {'pk forward':>12}  {'closed-form fwd':>15}  {'pk fwd+bwd':>12}  {'pk full-path FK':>15}"
    )
    for n in (30, 1000):
        c, p = sample_initial(task, n, seed=5)
        torch.testing.assert_close(task.execute(c, p).outcomes, closed_form_outcomes(task, c, p), atol=1e-6, rtol=0)

        def forward(c=c, p=p):
            with torch.no_grad():
                return task.execute(c, p)

        def closed(c=c, p=p):
            with torch.no_grad():
                return closed_form_outcomes(task, c, p)

        def backward(c=c, p=p):
            x = p.clone().requires_grad_(True)
            task.true_reward(task.execute(c, x)).sum().backward()

        paths = task.execute(c, p).paths

        def full_path(paths=paths):
            with torch.no_grad():
                return task.arm.joint_positions(paths)

        t_fwd, _ = median_time(forward, repeats=args.repeats)
        t_closed, _ = median_time(closed, repeats=args.repeats)
        t_bwd, _ = median_time(backward, repeats=args.repeats)
        t_full, _ = median_time(full_path, repeats=args.repeats)
        print(
            f"  {n:>8}  {t_fwd * 1e3:>9.2f} ms  {t_closed * 1e3:>12.2f} ms  {t_bwd * 1e3:>9.2f} ms  "
            f"{t_full * 1e3:>12.2f} ms"
        )


if __name__ == "__main__":
    main()
