"""Speed of one REPS dual solve plus its sample weights, next to MushroomRL 1.10.2's in the same run (issue 16).

Like for like: the same samples, the same epsilon, one thread, float64. MushroomRL's side is its own
code, ``REPS._update`` (scipy's L-BFGS-B on the one-variable dual with its analytic gradient, then
``exp((J - max J) / eta)``), with the distribution's ``mle`` replaced by a stub that keeps the
weights, so that only the dual solve and the weights are timed. Ours is
:func:`rewardgp.policy.reps_weights` (damped Newton on the closed-form Hessian, checks,
standardisation and the KL included). Also timed on the same problems:

- ``L-BFGS``: what ``reps_weights`` did before, the shared autograd minimiser
  (:func:`rewardgp.optim.minimize`) on the same standardised dual.
- ``scipy ctx``: on the contextual problems, which MushroomRL 1.10.2 cannot pose (its REPS has no
  context features; its column there solves the non-contextual dual of the same rewards, as the
  issue measured it), an independent numpy implementation of the contextual dual and its gradient
  solved by scipy's L-BFGS-B, MushroomRL's method carried over to contexts. It is the cross-check:
  both must reach the same dual value and weights.

Checks before timing: on the non-contextual problems our weights, eta and dual value equal
MushroomRL's (to its L-BFGS-B tolerance), on the contextual ones the scipy solve's; our KL is
epsilon. Batched duals (expected policy divergence's fantasies, ``reps_weights_batch``) are timed
per dual against single ones.

Timing is interleaved: each repeat runs every contender once (``--inner`` calls each, the order
rotated), and the table gives the medians over ``--repeats`` of wall and process (CPU) time per
call, with the load average. MushroomRL lives in its own folder (the Makefile's
``MUSHROOM``, ``.venv/mushroom-test``; ``--peer-path``), put on ``sys.path`` only here. The table
is printed and written to ``benchmarks/results/reps_speed.txt`` (raw figures in ``reps_speed.json``).

Usage: ``python -m benchmarks.reps_speed [--repeats 15] [--inner 20] [--epsilon 0.5]``
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import statistics
import sys
import time
import types
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.optimize import minimize as scipy_minimize

from benchmarks._common import save, set_threads
from rewardgp.optim import Positive, minimize
from rewardgp.policy import dual, reps_weights, reps_weights_batch

ROOT = Path(__file__).parents[1]
PEER_PATH = Path(os.environ.get("REWARDGP_MUSHROOM_PATH", ROOT / ".venv" / "mushroom-test"))
PARAMETERS = 5  # movement-primitive parameters of the sampled policy
#: (samples, context dimensions) of the problems; context 0 is the non-contextual problem.
PROBLEMS = [(30, 0), (100, 0), (30, 3), (100, 3), (30, 4), (100, 4)]
BATCHES = [1, 8, 64, 256]


def load_mushroom(path: Path) -> tuple[Any, str]:
    """MushroomRL's ``REPS`` class from ``path`` (``None`` and the reason when it cannot be imported)."""
    if not path.is_dir():
        return None, f"no {path}: `make install` puts mushroom-rl 1.10.2 there"
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")  # its environments import pygame
    sys.path.insert(0, str(path))
    try:
        module = importlib.import_module("mushroom_rl.algorithms.policy_search.black_box_optimization.reps")
        version = importlib.import_module("mushroom_rl").__version__
    except ImportError as err:
        return None, f"mushroom_rl does not import from {path}: {err}"
    return module.REPS, f"mushroom-rl {version} from {path}"


def problem(samples: int, context: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Rewards of ``samples`` draws of a linear-Gaussian policy, ``-|omega - W s|^2``, and the
    features ``[1, s]`` (``s`` uniform on ``[-1, 1]^context``)."""
    g = torch.Generator().manual_seed(seed)
    s = 2 * torch.rand(samples, context, generator=g, dtype=torch.float64) - 1
    features = torch.cat([torch.ones(samples, 1, dtype=torch.float64), s], 1)
    target = torch.randn(PARAMETERS, 1 + context, generator=g, dtype=torch.float64)
    omega = torch.randn(samples, PARAMETERS, generator=g, dtype=torch.float64)
    return -((omega - features @ target.T) ** 2).sum(-1), features


def mushroom_weights(reps_class: Any, rewards: np.ndarray, epsilon: float) -> Callable[[], np.ndarray]:
    """MushroomRL's dual solve plus weights: its ``REPS._update`` on a stand-in whose ``mle`` keeps them."""
    kept: dict[str, np.ndarray] = {}
    stand_in = types.SimpleNamespace(
        _eps=lambda: epsilon, distribution=types.SimpleNamespace(mle=lambda theta, d: kept.update(d=d))
    )

    def run() -> np.ndarray:
        reps_class._update(stand_in, rewards.copy(), None)  # it shifts Jep in place
        return kept["d"]

    return run


def lbfgs_weights(rewards: torch.Tensor, features: torch.Tensor, epsilon: float) -> tuple[torch.Tensor, float]:
    """The previous ``reps_weights`` path: the standardised dual by the shared autograd L-BFGS."""
    n = rewards.shape[0]
    log_q = torch.full((n,), -math.log(n), dtype=rewards.dtype)
    r = ((rewards - rewards.mean()) / rewards.std()).unsqueeze(0)
    init = {"eta": torch.ones(1, dtype=r.dtype), "alpha": torch.zeros(1, features.shape[1], dtype=r.dtype)}
    result = minimize(
        lambda p: dual(p["eta"], p["alpha"], r, features, log_q, epsilon).sum(),
        init,
        constraints={"eta": Positive(lower=1e-8)},
        max_iter=200,
        tolerance_grad=1e-9,
    )
    eta, alpha = result.params["eta"], result.params["alpha"]
    log_p = torch.log_softmax(log_q + (r - alpha @ features.T) / eta.unsqueeze(-1), -1)
    return torch.exp(log_p[0]), float(eta[0]) * float(rewards.std())


def scipy_contextual(rewards: np.ndarray, features: np.ndarray, epsilon: float) -> tuple[np.ndarray, float, float]:
    """An independent solve of the contextual dual (uniform q): numpy value and gradient, L-BFGS-B.

    ``g(eta, alpha) = eta eps + alpha . mean(phi) + eta log mean exp((R - phi alpha) / eta)``.

    Returns:
        The weights, eta and the dual value, in reward units.
    """
    phi_mean = features.mean(0)

    def value_and_gradient(x: np.ndarray) -> tuple[float, np.ndarray]:
        eta, alpha = x[0], x[1:]
        advantage = rewards - features @ alpha
        top = advantage.max()
        w = np.exp((advantage - top) / eta)
        total = w.mean()
        p = w / w.sum()
        lse = np.log(total) + top / eta
        value = eta * epsilon + alpha @ phi_mean + eta * lse
        grad_eta = epsilon + lse - p @ advantage / eta
        grad_alpha = phi_mean - p @ features
        return value, np.concatenate([[grad_eta], grad_alpha])

    x0 = np.concatenate([[1.0], np.zeros(features.shape[1])])
    bounds = [(1e-8, None)] + [(None, None)] * features.shape[1]
    result = scipy_minimize(value_and_gradient, x0, jac=True, method="L-BFGS-B", bounds=bounds)
    eta, alpha = result.x[0], result.x[1:]
    advantage = rewards - features @ alpha
    w = np.exp((advantage - advantage.max()) / eta)
    return w / w.sum(), float(eta), float(result.fun)


def interleaved(
    contenders: dict[str, Callable[[], object]], *, repeats: int, inner: int
) -> dict[str, dict[str, float]]:
    """Median wall and process seconds per call of each contender, run in turn within each repeat."""
    names = list(contenders)
    for fn in contenders.values():  # warm-up
        fn()
    wall: dict[str, list[float]] = {name: [] for name in names}
    cpu: dict[str, list[float]] = {name: [] for name in names}
    for rep in range(repeats):
        for name in names[rep % len(names) :] + names[: rep % len(names)]:
            fn = contenders[name]
            w0, c0 = time.perf_counter(), time.process_time()
            for _ in range(inner):
                fn()
            wall[name].append((time.perf_counter() - w0) / inner)
            cpu[name].append((time.process_time() - c0) / inner)
    return {name: {"wall": statistics.median(wall[name]), "cpu": statistics.median(cpu[name])} for name in names}


def check(ours: Any, rewards: torch.Tensor, features: torch.Tensor, epsilon: float, reference: dict[str, Any]) -> dict:
    """Our solution against the reference's: weights, eta, dual value (reward units), our KL."""
    n = rewards.shape[0]
    log_q = torch.full((n,), -math.log(n), dtype=rewards.dtype)
    value = float(dual(torch.tensor(ours.eta, dtype=rewards.dtype), ours.alpha, rewards, features, log_q, epsilon))
    out = {
        "weights_max_diff": float(np.abs(ours.weights.numpy() - reference["weights"]).max()),
        "eta_rel_diff": abs(ours.eta - reference["eta"]) / ours.eta,
        "dual_ours": value,
        "dual_reference": reference["dual"],
        "kl_ours": ours.kl,
    }
    # The reference stops at L-BFGS-B's default tolerances (projected gradient 1e-5, relative
    # decrease 2.2e-9): ours, converged to 1e-9, is as low or lower, and close.
    assert value <= reference["dual"] + 1e-9 * abs(reference["dual"]), out
    assert reference["dual"] - value <= 1e-6 * max(1.0, abs(value)), out
    assert out["weights_max_diff"] < 1e-4 and out["eta_rel_diff"] < 1e-3, out
    assert abs(ours.kl - epsilon) < 1e-6, out
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--inner", type=int, default=20, help="calls per contender per repeat")
    parser.add_argument("--epsilon", type=float, default=0.5)
    parser.add_argument("--peer-path", type=Path, default=PEER_PATH)
    args = parser.parse_args()
    set_threads(1)
    eps = args.epsilon
    reps_class, peer_note = load_mushroom(args.peer_path)
    load_start = os.getloadavg()
    lines = [
        f"REPS dual solve plus weights, epsilon {eps}, float64, 1 thread; interleaved, medians of {args.repeats} "
        f"repeats of {args.inner} calls; peer: {peer_note}",
        "load average (1, 5, 15 min) at the start: " + ", ".join(f"{x:.2f}" for x in load_start),
    ]
    head = (
        f"{'samples':>7} {'ctx':>3} {'mushroom ms':>16} {'rewardgp ms':>16} {'ratio':>11} {'L-BFGS ms':>16} "
        f"{'scipy ctx ms':>16} {'ratio':>11} {'Newton it':>9} {'w diff':>8}"
    )
    lines += [
        "times per call: wall / process (CPU); ratios: rewardgp / mushroom and rewardgp / scipy ctx, wall / CPU",
        head,
        "-" * len(head),
    ]
    rows = []
    for samples, context in PROBLEMS:
        rewards, features = problem(samples, context, seed=samples + 10 * context)
        r_np, phi_np = rewards.numpy(), features.numpy()
        ours = reps_weights(rewards, features, epsilon=eps)
        contenders: dict[str, Callable[[], object]] = {
            "rewardgp": lambda rewards=rewards, features=features: reps_weights(rewards, features, epsilon=eps),
            "lbfgs": lambda rewards=rewards, features=features: lbfgs_weights(rewards, features, eps),
        }
        if context == 0 and reps_class is not None:
            mush = mushroom_weights(reps_class, r_np, eps)
            d = mush()
            below = r_np < r_np.max()  # d = exp((J - max J) / eta): its eta, read back off the weights
            eta_m = float(np.median((r_np[below] - r_np.max()) / np.log(d[below])))
            value_m = float(reps_class._dual_function(np.array([eta_m]), eps, r_np.copy(), None))
            reference = {"weights": d / d.sum(), "eta": eta_m, "dual": value_m}
        else:
            w_s, eta_s, value_s = scipy_contextual(r_np, phi_np, eps)
            reference = {"weights": w_s, "eta": eta_s, "dual": value_s}
        agreement = check(ours, rewards, features, eps, reference)
        w_l, eta_l = lbfgs_weights(rewards, features, eps)
        assert float((w_l - ours.weights).abs().max()) < 1e-6 and abs(eta_l - ours.eta) < 1e-6 * ours.eta
        if reps_class is not None:
            contenders["mushroom"] = mushroom_weights(reps_class, r_np, eps)
        if context:
            contenders["scipy"] = lambda r_np=r_np, phi_np=phi_np: scipy_contextual(r_np, phi_np, eps)
        times = interleaved(contenders, repeats=args.repeats, inner=args.inner)

        def cell(name: str, times: dict = times) -> str:
            t = times.get(name)
            return "-" if t is None else f"{t['wall'] * 1e3:.3f} / {t['cpu'] * 1e3:.3f}"

        def ratio(peer: str, times: dict = times) -> str:
            if peer not in times:
                return "-"
            ours_t, peer_t = times["rewardgp"], times[peer]
            return f"{ours_t['wall'] / peer_t['wall']:.2f} / {ours_t['cpu'] / peer_t['cpu']:.2f}"

        lines.append(
            f"{samples:>7} {context:>3} {cell('mushroom'):>16} {cell('rewardgp'):>16} {ratio('mushroom'):>11} "
            f"{cell('lbfgs'):>16} {cell('scipy'):>16} {ratio('scipy'):>11} {ours.dual.iterations:>9} "
            f"{agreement['weights_max_diff']:>8.1e}"
        )
        rows.append(
            {
                "samples": samples,
                "context": context,
                "times": times,
                "newton_iterations": ours.dual.iterations,
                "newton_evaluations": ours.dual.evaluations,
                "agreement": agreement,
                "reference": "mushroom" if context == 0 else "scipy contextual",
            }
        )
    lines += [
        "ctx 0: MushroomRL's REPS on the same rewards, the checks against its weights, eta and dual value; ctx 3, 4: "
        "features [1, s], the checks against the scipy contextual solve, MushroomRL's column its non-contextual "
        "solve of the same rewards (it has no contextual REPS). w diff: largest difference of the weights from the "
        "reference's.",
        "",
        "batched duals (reps_weights_batch, b reward rows as expected policy divergence's fantasies), per dual",
    ]
    head = f"{'samples':>7} {'ctx':>3} {'b':>5} {'per dual ms':>16} {'single ms':>16} {'per dual / single':>18}"
    lines += [head, "-" * len(head)]
    batch_rows = []
    for samples, context in [(30, 0), (30, 3), (100, 4)]:
        rewards, features = problem(samples, context, seed=1 + samples + 10 * context)
        g = torch.Generator().manual_seed(samples)
        for b in BATCHES:
            fantasies = rewards + 0.3 * rewards.std() * torch.randn(b, samples, generator=g, dtype=torch.float64)
            together = reps_weights_batch(fantasies, features, epsilon=eps)
            alone = torch.stack([reps_weights(row, features, epsilon=eps).weights for row in fantasies[:8]])
            assert torch.allclose(together[:8], alone, atol=1e-8)
            times = interleaved(
                {
                    "batch": lambda f=fantasies, phi=features: reps_weights_batch(f, phi, epsilon=eps),
                    "single": lambda f=fantasies, phi=features: reps_weights(f[0], phi, epsilon=eps),
                },
                repeats=args.repeats,
                inner=max(1, args.inner // max(1, b // 8)),
            )
            per = {k: v / b for k, v in times["batch"].items()}
            single = times["single"]
            lines.append(
                f"{samples:>7} {context:>3} {b:>5} {per['wall'] * 1e3:>7.3f} / {per['cpu'] * 1e3:<6.3f} "
                f"{single['wall'] * 1e3:>7.3f} / {single['cpu'] * 1e3:<6.3f} "
                f"{per['wall'] / single['wall']:>8.2f} / {per['cpu'] / single['cpu']:.2f}"
            )
            batch_rows.append({"samples": samples, "context": context, "b": b, "per_dual": per, "single": single})
    lines.append("load average (1, 5, 15 min) at the end: " + ", ".join(f"{x:.2f}" for x in os.getloadavg()))
    save("reps_speed", "\n".join(lines), {"problems": rows, "batches": batch_rows, "peer": peer_note})


if __name__ == "__main__":
    main()
