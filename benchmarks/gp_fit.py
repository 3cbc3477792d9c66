"""Time to fit RewardGP next to a plain BoTorch SingleTaskGP on the same data (issue 2).

Two peers, both fitted with ``fit_gpytorch_mll`` on the same d = 4 data:
- ``SingleTaskGP`` as BoTorch builds it by default (its own kernel and priors),
- ``SingleTaskGP`` given RewardGP's kernel, likelihood, priors and transforms, which isolates
  what the RewardGP class itself adds (its fixed-seed fit and exact Cholesky solves).

The peers run interleaved (one of each in turn, after a warm-up round); the table gives the
median wall time of each and, for RewardGP, its median process CPU time (the machine is shared).
It is printed and written to ``benchmarks/results/gp_fit.txt``.

Usage: ``python -m benchmarks.gp_fit [--repeats 5] [--threads 1]``
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import torch
from botorch.fit import fit_gpytorch_mll
from botorch.models import SingleTaskGP
from botorch.models.transforms.input import Normalize
from botorch.models.transforms.outcome import Standardize
from gpytorch.constraints import GreaterThan
from gpytorch.likelihoods import GaussianLikelihood
from gpytorch.mlls import ExactMarginalLogLikelihood
from gpytorch.priors import LogNormalPrior

from benchmarks._common import machine_text, set_threads
from rewardgp.models import RewardGP, squared_exponential


def data(n: int, d: int = 4, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, d, generator=g, dtype=torch.float64)
    y = torch.sin(3 * x).sum(-1) - (x**2).sum(-1) + 0.1 * torch.randn(n, generator=g, dtype=torch.float64)
    return x, y


def fit_reward_gp(x, y):
    return RewardGP(x, y).fit()


def fit_botorch_default(x, y):
    model = SingleTaskGP(
        x, y.unsqueeze(-1), input_transform=Normalize(d=x.shape[-1]), outcome_transform=Standardize(m=1)
    )
    fit_gpytorch_mll(ExactMarginalLogLikelihood(model.likelihood, model))
    return model


def fit_botorch_same_kernel(x, y):
    likelihood = GaussianLikelihood(noise_constraint=GreaterThan(1e-6), noise_prior=LogNormalPrior(loc=-4.0, scale=1.0))
    likelihood.noise = 0.1
    model = SingleTaskGP(
        x,
        y.unsqueeze(-1),
        likelihood=likelihood,
        covar_module=squared_exponential(x.shape[-1], lengthscale_prior=True),
        input_transform=Normalize(d=x.shape[-1]),
        outcome_transform=Standardize(m=1),
    )
    fit_gpytorch_mll(ExactMarginalLogLikelihood(model.likelihood, model))
    return model


def interleaved(fns: list[Callable[[], object]], *, repeats: int) -> list[tuple[float, float]]:
    """``(median wall s, median process s)`` of each of ``fns``, run in turn ``repeats`` times after one warm-up round."""
    for fn in fns:
        fn()
    wall: list[list[float]] = [[] for _ in fns]
    cpu: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            w, c = time.perf_counter(), time.process_time()
            fn()
            wall[i].append(time.perf_counter() - w)
            cpu[i].append(time.process_time() - c)
    return [(statistics.median(w), statistics.median(c)) for w, c in zip(wall, cpu, strict=True)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--sizes", type=int, nargs="+", default=[15, 100, 1000])
    args = parser.parse_args()
    set_threads(args.threads)
    lines = [
        machine_text(),
        f"fit time, median of {args.repeats} interleaved (threads={args.threads}), d = 4, float64: process CPU s "
        "(wall s); ratio = RewardGP / peer in CPU time (wall ratio in brackets)",
    ]
    lines.append(f"{'n':>6} {'RewardGP':>17} {'STGP same-kernel':>17} {'ratio':>12} {'STGP default':>17} {'ratio':>12}")
    lines.append("-" * len(lines[-1]))
    print("\n".join(lines), flush=True)
    for n in args.sizes:
        x, y = data(n)
        repeats = args.repeats if n <= 100 else max(3, args.repeats // 2)
        (ours, ours_cpu), (same, same_cpu), (default, default_cpu) = interleaved(
            [
                lambda x=x, y=y, fit=fit: fit(x, y)
                for fit in (fit_reward_gp, fit_botorch_same_kernel, fit_botorch_default)
            ],
            repeats=repeats,
        )
        cells = [f"{c:.4f} ({w:.3f})" for c, w in ((ours_cpu, ours), (same_cpu, same), (default_cpu, default))]
        ratios = [f"{ours_cpu / c:.2f} [{ours / w:.2f}]" for c, w in ((same_cpu, same), (default_cpu, default))]
        lines.append(f"{n:>6} {cells[0]:>17} {cells[1]:>17} {ratios[0]:>12} {cells[2]:>17} {ratios[1]:>12}")
        print(lines[-1], flush=True)
    (Path(__file__).parent / "results" / "gp_fit.txt").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
