"""Helpers the benchmarks share: thread setting, median timing, slim result files."""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable
from typing import Any


def set_threads(n: int = 1) -> None:
    """Pin torch's thread count: on two shared cores the default can run 25-50x slower."""
    import torch

    os.environ.setdefault("OMP_NUM_THREADS", str(n))
    torch.set_num_threads(n)


def median_time(fn: Callable[[], object], *, repeats: int = 5, warmup: int = 1) -> tuple[float, list[float]]:
    """Median wall time of ``fn`` over ``repeats`` runs after ``warmup`` runs; returns (median, all)."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), times


HISTORY_KEYS = ("iteration", "queries", "true_return", "predicted_return", "noise_std")


def slim(payload: Any, keys: tuple[str, ...] = HISTORY_KEYS) -> Any:
    """``payload`` with every run's per-iteration ``history`` cut to ``keys``.

    The full histories (REPS eta and KL, entropies, hyperparameters) stay in each run's
    directory (``history.json``, TensorBoard); the committed results keep what the tables
    and figures are drawn from.
    """
    if isinstance(payload, dict):
        return {
            k: [{f: h[f] for f in keys if f in h} for h in v]
            if k == "history" and isinstance(v, list)
            else slim(v, keys)
            for k, v in payload.items()
        }
    if isinstance(payload, list):
        return [slim(v, keys) for v in payload]
    return payload
