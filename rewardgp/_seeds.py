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
#: Continuous IOC (:mod:`rewardgp.experiments.ioc`): the examples use the seed itself (offset 0).
IOC_NOISE_OFFSET = 30_011
IOC_MODEL_OFFSET = 40_009
IOC_TRAIN_EVAL_OFFSET = 50_021
IOC_TEST_OFFSET = 60_013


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


def ioc_noise_stream(seed: int) -> torch.Generator:
    """The control noise added to a continuous-IOC run's examples."""
    return stream(seed, IOC_NOISE_OFFSET)


def ioc_model_stream(seed: int) -> torch.Generator:
    """Whatever the reward model draws (the GP's inducing inputs), and nothing else."""
    return stream(seed, IOC_MODEL_OFFSET)


def ioc_train_eval_stream(seed: int) -> torch.Generator:
    """The trajectory-optimisation starts of the reward loss from the examples' start states."""
    return stream(seed, IOC_TRAIN_EVAL_OFFSET)


def ioc_test_stream(seed: int) -> torch.Generator:
    """The test start states, then the trajectory-optimisation starts of the reward loss from them:
    the task and the seed alone fix them, so every reward model is scored on the same test."""
    return stream(seed, IOC_TEST_OFFSET)
