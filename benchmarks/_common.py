"""Helpers the benchmarks share: thread setting and median timing."""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable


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
