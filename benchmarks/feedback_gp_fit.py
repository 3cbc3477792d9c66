"""Time to fit FeedbackGP on comparisons alone next to BoTorch's PairwiseGP (issue 14, item 2).

Both models get the same data (``m`` probit comparisons among ``n = m / 2`` points in d = 3)
and the same kernel, PairwiseGP's default (an ARD scaled RBF with its Gamma and smoothed-box
priors), started from the same hyperparameters; PairwiseGP is fitted by ``fit_gpytorch_mll`` on
its ``PairwiseLaplaceMarginalLogLikelihood`` (scipy L-BFGS-B, Newton mode by ``fsolve``),
FeedbackGP by its own :meth:`~rewardgp.models.FeedbackGP.fit`. The table also gives each fitted
model's Laplace log evidence (plus the kernel's log priors), both scored by FeedbackGP's
formula, so that a faster fit that stops short would show.

The table is printed and written to ``benchmarks/results/feedback_gp_fit.txt``.

Usage: ``python -m benchmarks.feedback_gp_fit [--repeats 5] [--threads 1] [--sizes 50 200 1000]``
"""

from __future__ import annotations

import argparse
import copy
import math
from pathlib import Path

import numpy as np
import torch
from botorch.fit import fit_gpytorch_mll
from botorch.models import PairwiseGP
from botorch.models.pairwise_gp import PairwiseLaplaceMarginalLogLikelihood

from benchmarks._common import machine_text, median_time, set_threads
from rewardgp.models import FeedbackGP
from rewardgp.models.feedback_gp import Comparisons


def data(m: int, d: int = 3, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """``n = m / 2`` points in the unit cube and ``m`` probit comparisons of ``sum sin(3 x)``."""
    g = torch.Generator().manual_seed(seed)
    n = max(m // 2, 2)
    x = torch.rand(n, d, generator=g, dtype=torch.float64)
    f = torch.sin(3 * x).sum(-1)
    pairs = torch.randint(0, n, (2 * m, 2), generator=g)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]][:m]
    won = f[pairs[:, 0]] - f[pairs[:, 1]] + math.sqrt(2) * torch.randn(m, generator=g, dtype=torch.float64) > 0
    return x, torch.where(won.unsqueeze(-1), pairs, pairs.flip(-1))


def fit_pairwise(x: torch.Tensor, pairs: torch.Tensor) -> PairwiseGP:
    np.random.seed(0)  # noqa: NPY002  PairwiseGP perturbs its first mode guess with numpy's global stream
    model = PairwiseGP(x, pairs)
    fit_gpytorch_mll(PairwiseLaplaceMarginalLogLikelihood(model.likelihood, model))
    return model


def fit_feedback(x: torch.Tensor, pairs: torch.Tensor, kernel: torch.nn.Module) -> FeedbackGP:
    """FeedbackGP fitted from a copy of ``kernel`` (PairwiseGP's default, built outside the timing)."""
    kernel = copy.deepcopy(kernel)
    return FeedbackGP(x, comparisons=Comparisons(pairs), covar_module=kernel, normalize_inputs=False).fit()


def evidence(x: torch.Tensor, pairs: torch.Tensor, kernel: torch.nn.Module) -> float:
    """FeedbackGP's Laplace log evidence plus log priors at ``kernel``'s hyperparameters."""
    model = FeedbackGP(x, comparisons=Comparisons(pairs), covar_module=copy.deepcopy(kernel), normalize_inputs=False)
    return model.log_marginal_likelihood()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--sizes", type=int, nargs="+", default=[50, 200, 1000])
    args = parser.parse_args()
    set_threads(args.threads)
    lines = [
        machine_text(),
        f"fit time on comparisons alone, median of {args.repeats} (threads={args.threads}), d = 3, n = m/2 points, "
        "float64; ratio = FeedbackGP / PairwiseGP; evidence = Laplace log evidence + log priors at the fit",
    ]
    lines.append(
        f"{'m':>6} {'n':>5} {'FeedbackGP s':>13} {'PairwiseGP s':>13} {'ratio':>6} "
        f"{'evidence FGP':>13} {'evidence PGP':>13} {'max |mean diff|':>16}"
    )
    lines.append("-" * len(lines[-1]))
    print("\n".join(lines), flush=True)
    for m in args.sizes:
        x, pairs = data(m)
        kernel = copy.deepcopy(PairwiseGP(x, pairs).covar_module)  # the same kernel, priors and start
        ours, _ = median_time(
            lambda x=x, pairs=pairs, kernel=kernel: fit_feedback(x, pairs, kernel), repeats=args.repeats
        )
        peer, _ = median_time(lambda x=x, pairs=pairs: fit_pairwise(x, pairs), repeats=args.repeats)
        a, b = fit_feedback(x, pairs, kernel), fit_pairwise(x, pairs)
        with torch.no_grad():
            diff = float((a.posterior(x).mean - b.posterior(x).mean).abs().max())
        row = (
            f"{m:>6} {x.shape[0]:>5} {ours:>13.3f} {peer:>13.3f} {ours / peer:>6.2f} "
            f"{evidence(x, pairs, a.covar_module):>13.3f} {evidence(x, pairs, b.covar_module):>13.3f} {diff:>16.2e}"
        )
        lines.append(row)
        print(row, flush=True)
    out = Path(__file__).parent / "results" / "feedback_gp_fit.txt"
    out.write_text("\n".join(lines) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
