"""Objectworld: transitions, features and the true reward against plain definitions."""

import math

import pytest
import torch

from rewardgp.tasks.objectworld import objectworld, objectworld_from_description


@pytest.fixture
def world():
    return objectworld(8, placement_prob=0.15, generator=torch.Generator().manual_seed(3))


def test_transitions_move_as_the_toolkit_says(world):
    n = world.size
    dense = world.mdp.dense()
    torch.testing.assert_close(dense.sum(-1), torch.ones(n * n, 5, dtype=torch.float64))
    # Interior cell (x=3, y=2): action "x+1" goes right with 0.7, 0.075 to each other move.
    s = 2 * n + 3
    expected = torch.zeros(n * n, dtype=torch.float64)
    for target, p in ((s, 0.075), (s + n, 0.075), (s + 1, 0.7), (s - n, 0.075), (s - 1, 0.075)):
        expected[target] += p
    torch.testing.assert_close(dense[s, 2], expected)
    # Corner (0, 0): moves off the grid stay put, so "x-1" stays with 0.7, plus the slips to
    # "stay" and to the blocked "y-1".
    torch.testing.assert_close(dense[0, 4, 0], torch.tensor(0.7 + 0.075 + 0.075, dtype=torch.float64))
    assert world.mdp.discount == 0.9


def test_features_and_reward_follow_their_definitions(world):
    n = world.size
    assert world.objects.shape[0] > 0
    objects = world.objects.tolist()
    far = math.sqrt(2 * n * n)
    for s in range(n * n):
        x, y = s % n, s // n
        dists = []
        for column, count in ((2, world.outer_colours), (3, world.inner_colours)):
            for colour in range(count):
                ds = [
                    math.hypot(ox - x, oy - y)
                    for ox, oy, *c in [(o[0], o[1], o[2], o[3]) for o in objects]
                    if (c[0] if column == 2 else c[1]) == colour
                ]
                dists.append(min(ds) if ds else far)
        assert world.distances[s].tolist() == pytest.approx(dists)
        k = len(dists)
        for d in range(1, n):
            for i in range(k):
                assert bool(world.features[s, (d - 1) * k + i]) == (dists[i] < d)
        expected = (1.0 if dists[1] < 2 else -2.0) if dists[0] < 3 else 0.0
        assert float(world.reward[s]) == 5 * expected


def test_reward_is_not_linear_in_the_features(world):
    # Least squares on the discrete features leaves a clear residual: MaxEnt's handicap.
    features = torch.cat([world.features, torch.ones(world.features.shape[0], 1, dtype=torch.float64)], 1)
    fit = torch.linalg.lstsq(features, world.reward[:, None]).solution
    residual = (features @ fit).squeeze(-1) - world.reward
    if world.reward.abs().sum() > 0:
        assert residual.abs().max() > 0.5


def test_same_seed_same_world_and_description_round_trips(world):
    again = objectworld(8, placement_prob=0.15, generator=torch.Generator().manual_seed(3))
    assert torch.equal(again.objects, world.objects)
    rebuilt = objectworld_from_description(world.describe())
    assert torch.equal(rebuilt.features, world.features)
    assert torch.equal(rebuilt.reward, world.reward)
    torch.testing.assert_close(rebuilt.mdp.dense(), world.mdp.dense())
    other = objectworld(8, placement_prob=0.15, generator=torch.Generator().manual_seed(4))
    assert not torch.equal(other.objects, world.objects)


def test_placement_rate_and_colours():
    world = objectworld(32, generator=torch.Generator().manual_seed(0))
    count = world.objects.shape[0]
    assert 20 < count < 85  # 1024 cells at 0.05: about 51
    assert set(world.objects[:, 2].tolist()) <= {0, 1} and set(world.objects[:, 3].tolist()) <= {0, 1}
    assert world.features.shape == (1024, 31 * 4)


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError, match="outer_colours >= 2"):
        objectworld(8, outer_colours=1)
    with pytest.raises(ValueError, match="determinism"):
        objectworld(8, determinism=1.5)
    with pytest.raises(ValueError, match="size"):
        objectworld(1)
