"""Every random stream a run derives from its seed, in one place.

A run has one seed; each consumer of randomness gets its own stream, derived here, so that
drawing more numbers in one place (a rater's noise, an evaluation) never shifts another, and
runs of different configurations with the same seed compare on common random numbers.
"""

from __future__ import annotations

import torch

#: Offsets of the derived streams (distinct primes, far apart).
RATER_OFFSET = 1_000_003
EVAL_CONTEXTS_OFFSET = 10_007
EVAL_NOISE_OFFSET = 20_011


def stream(seed: int, offset: int = 0) -> torch.Generator:
    """A CPU generator seeded with ``offset + seed``."""
    return torch.Generator().manual_seed(offset + int(seed))


def rater_stream(seed: int) -> torch.Generator:
    """The programmed expert's noise of the run with ``seed``."""
    return stream(seed, RATER_OFFSET)


def eval_contexts_stream(seed: int) -> torch.Generator:
    """The contexts every evaluation of the run with ``seed`` draws once."""
    return stream(seed, EVAL_CONTEXTS_OFFSET)


def eval_noise_stream(seed: int) -> torch.Generator:
    """The policy's sampling noise at each evaluation (restarted at every call: common random numbers)."""
    return stream(seed, EVAL_NOISE_OFFSET)
