"""The driving task: dynamics against a plain loop, Jacobians, features, behaviour statistics."""

import math

import pytest
import torch

from rewardgp.tasks.driving import FEATURE_NAMES, STYLE_WEIGHTS, STYLES, Driving


def test_rollout_matches_the_equations_and_jacobians_match_autograd(generator):
    task = Driving(cars=2, horizon=5)
    starts = task.sample_starts(2, generator=generator)
    controls = task.sample_controls(2, generator=generator)
    states = task.rollout(starts, controls)
    x, y, th, v = (float(starts[0, i]) for i in range(4))
    cx = starts[0, 4:6].clone()
    for t in range(5):
        x, y = x + v * math.cos(th) * 0.25, y + v * math.sin(th) * 0.25
        th, v = th + float(controls[0, t, 0]) * 0.25, v + float(controls[0, t, 1]) * 0.25
        cx = cx + starts[0, 8:10] * 0.25
        assert torch.allclose(states[0, t, :4], torch.tensor([x, y, th, v], dtype=torch.float64))
        assert torch.allclose(states[0, t, 4:6], cx)
    A, B = task.linearize(starts, controls)
    jac = torch.autograd.functional.jacobian(task.step, (states[1, 2], controls[1, 3]))
    assert torch.allclose(A[1, 3], jac[0]) and torch.allclose(B[1, 3], jac[1])


def test_features_and_styles():
    task = Driving(cars=1)
    assert len(FEATURE_NAMES) == 8 and set(STYLE_WEIGHTS) == set(STYLES)
    on_road = torch.tensor([[1.5, 2.0, 0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    off_road = torch.tensor([[-1.0, 2.0, 0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    f_on, f_off = task.state_features(on_road)[0], task.state_features(off_road)[0]
    assert float(f_on[0]) == pytest.approx(1.0 + 2 * math.exp(-0.5 * 16), rel=1e-9)  # on a lane centre
    assert float(f_on[1]) < 1e-4 and float(f_off[1]) == pytest.approx(1.25**2, rel=1e-3)
    # A car two ahead in the own lane: the following term peaks.
    state = torch.tensor([0.0, 0.5, 0.0, 2.0, 2.0, 0.5, 2.0], dtype=torch.float64)
    z = task.reward_inputs(state)
    assert float(z[5]) == pytest.approx(1.0)
    assert float(z[3]) == pytest.approx(math.exp(-0.5 * (2 / 1.2) ** 2))
    for style in STYLES:
        w = Driving(style=style).true_weights()
        assert w.shape == (8,) and float(w[4]) < 0  # concave in speed


def test_behaviour_counts_lane_changes_and_gaps():
    task = Driving(cars=1, horizon=4)
    start = torch.tensor([[0.0, 0.5, 0.0, 1.0, 3.0, 0.5, 1.0]], dtype=torch.float64)
    still = torch.zeros(1, 4, 2, dtype=torch.float64)
    b = task.behaviour(start, still)
    assert b["lane_changes"] == 0 and b["speed"] == pytest.approx(1.0)
    assert b["gap_ahead"] == pytest.approx(3.0) and b["nearest"] == pytest.approx(3.0)
    steer = torch.tensor([[[2.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]], dtype=torch.float64)
    moved = task.behaviour(start.clone().index_fill_(1, torch.tensor([3]), 4.0), steer)
    assert moved["lane_changes"] >= 1


def test_bad_settings_raise():
    with pytest.raises(ValueError, match="style"):
        Driving(style="sunday")
    with pytest.raises(ValueError, match="cars"):
        Driving(cars=0)
