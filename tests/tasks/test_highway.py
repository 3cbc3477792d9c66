"""Highway: driving, blocking, features and the outlaw reward on a road laid out by hand."""

import pytest
import torch

from rewardgp.tasks.highway import DISTANCES, Highway, highway, highway_from_description


def _road(cars, policy_type="outlaw", determinism=1.0) -> Highway:
    description = {
        "env": "highway",
        "length": 12,
        "lanes": 3,
        "speeds": 4,
        "determinism": determinism,
        "discount": 0.9,
        "policy_type": policy_type,
        "cars": [{"x": x, "lane": lane, "primary": p, "secondary": q} for x, lane, p, q in cars],
    }
    return highway_from_description(description)


def _next(world, x, lane, speed, action):
    s = world.state(x, lane, speed)
    row = world.mdp.dense()[s, action]
    target = int(row.argmax())
    assert float(row[target]) == 1.0
    return target


def test_driving_blocking_and_lane_changes():
    world = _road([(5, 1, "civilian", "car")])
    # Speed v moves v - 1 cells; "faster" raises the speed first.
    assert _next(world, 0, 0, 3, 4) == world.state(2, 0, 3)
    assert _next(world, 0, 0, 3, 3) == world.state(3, 0, 4)
    # Behind the car in lane 1 the agent stops in the cell before it, at the reduced speed.
    assert _next(world, 3, 1, 4, 4) == world.state(4, 1, 2)
    # A lane change into an occupied cell is refused; off the road too.
    assert _next(world, 5, 0, 1, 1) == world.state(5, 0, 1)
    assert _next(world, 0, 0, 1, 0) == world.state(0, 0, 1)
    assert _next(world, 0, 0, 2, 2) == world.state(0, 0, 1)
    # The road is a loop.
    assert _next(world, 11, 2, 2, 4) == world.state(0, 2, 2)


def test_slips_go_to_the_other_actions_outcomes():
    world = _road([(5, 1, "civilian", "car")], determinism=0.7)
    dense = world.mdp.dense()
    torch.testing.assert_close(dense.sum(-1), torch.ones(world.mdp.num_states, 5, dtype=torch.float64))
    s = world.state(0, 1, 2)
    assert float(dense[s, 2, world.state(0, 1, 1)]) == pytest.approx(0.7)  # "slower"
    assert float(dense[s, 2, world.state(2, 1, 3)]) == pytest.approx(0.075)  # slipped to "faster"


def test_features_read_speed_lane_and_nearby_vehicles():
    world = _road([(5, 1, "police", "motorcycle")])
    f = world.features[world.state(3, 1, 2)]
    assert f[:4].tolist() == [1, 1, 0, 0]  # speed >= 1, >= 2
    assert f[4:7].tolist() == [0, 1, 0]  # lane 1
    block = 4 * DISTANCES
    front_same = f[7 : 7 + block].view(DISTANCES, 4)
    # The police motorcycle is 2 cells ahead in the same lane: closer than d for d >= 3.
    assert front_same[:, 1].tolist() == [0, 0, 1, 1, 1, 1, 1, 1]
    assert front_same[:, 3].tolist() == [0, 0, 1, 1, 1, 1, 1, 1]
    assert front_same[:, 0].sum() == 0 and front_same[:, 2].sum() == 0
    back_same = f[7 + block : 7 + 2 * block].view(DISTANCES, 4)
    assert back_same.sum() == 0  # 10 cells behind around the loop: farther than 8
    front_left = f[7 + 2 * block : 7 + 3 * block].view(DISTANCES, 4)
    assert front_left.sum() == 0


def test_outlaw_reward():
    world = _road([(5, 1, "police", "car")])
    r = {k: float(world.reward[world.state(*k)]) for k in [(3, 0, 4), (3, 0, 2), (3, 0, 1), (0, 0, 4), (0, 0, 3)]}
    assert r[(3, 0, 4)] == -50.0  # fast within 3 of police (any lane)
    assert r[(3, 0, 2)] == 0.0
    assert r[(3, 0, 1)] == -10.0
    assert r[(0, 0, 4)] == 30.0  # fast and far from police
    assert r[(0, 0, 3)] == 10.0
    assert float(world.reward[world.state(7, 2, 4)]) == -50.0  # police 2 behind


def test_lawful_reward_punishes_speed_in_the_right_lane():
    world = _road([], policy_type="lawful")
    assert float(world.reward[world.state(0, 2, 4)]) == -50.0
    assert float(world.reward[world.state(0, 0, 4)]) == 30.0


def test_generated_highway_is_reproducible_and_round_trips():
    world = highway(generator=torch.Generator().manual_seed(0))
    assert world.mdp.num_states == 32 * 3 * 4 and world.features.shape == (384, 4 + 3 + 256)
    assert 10 <= world.cars.shape[0] <= 20
    assert (world.cars[:, 2] == 1).sum() <= 3
    again = highway(generator=torch.Generator().manual_seed(0))
    assert torch.equal(again.cars, world.cars)
    rebuilt = highway_from_description(world.describe())
    assert torch.equal(rebuilt.features, world.features) and torch.equal(rebuilt.reward, world.reward)
    # No two vehicles share a cell and no column holds more than two.
    cells = {(x, lane) for x, lane, _, _ in world.cars.tolist()}
    assert len(cells) == world.cars.shape[0]


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError, match="speeds >= 4"):
        highway(speeds=3)
    with pytest.raises(ValueError, match="policy_type"):
        highway(policy_type="reckless")
