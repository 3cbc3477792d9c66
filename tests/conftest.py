"""Shared test settings: one thread (two cores, shared machine), headless MuJoCo."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import torch

torch.set_num_threads(1)


@pytest.fixture
def generator() -> torch.Generator:
    """A seeded generator, so each test is reproducible on its own."""
    return torch.Generator().manual_seed(0)
