"""Highway, the second benchmark of GPIRL (Levine, Popovic, Koltun 2011, Sec. 6).

A circular road of ``length`` cells and ``lanes`` lanes holds parked traffic: cars of two
primary types (civilian, police) and two secondary types (car, motorcycle). The agent's
state is its cell, lane and speed ``1..speeds``; at speed ``v`` it moves ``v - 1`` cells a
step, stopping (and slowing) behind a vehicle. Actions: left, right, slower, faster, none;
each succeeds with probability ``determinism`` and otherwise one of the other four happens.

Features (``highwayfeatures.m``): speed ``>= k`` for ``k = 1..speeds``, the lane (one-hot),
and for eight directions (front and back in the own lane, the lane to the left, the lane
to the right, and any lane) whether a vehicle of each type is closer than ``d = 1..8``.
The "outlaw" reward: drive fast (+6 at top speed, +2 at speed 3, 0 at 2, -2 at 1), but
near police (within 3 cells ahead or behind, any lane) speed 3 or more costs -10
(speed 2: 0, speed 1: -2); times 5. The "lawful" one penalises speed in the right lane.

As the reference toolkit builds it (``Highway/highwaybuild.m``, ``highwayfeatures.m``,
``highwaydefaultparams.m`` at commit 647f98d), with 0-based indices: state
``s = x lanes speeds + lane speeds + (speed - 1)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from rewardgp.irl.mdp import TabularMDP

ACTIONS = ("left", "right", "slower", "faster", "none")
DIRECTIONS = ("front", "back", "front left", "back left", "front right", "back right", "front any", "back any")
DISTANCES = 8
REWARD_SCALE = 5.0
PRIMARY = ("civilian", "police")
SECONDARY = ("car", "motorcycle")


@dataclass(frozen=True)
class Highway:
    """A highway world: its MDP, features and true reward.

    Attributes:
        length: Cells around the loop.
        lanes: Number of lanes (lane 0 is the left one).
        speeds: Number of speeds.
        cars: ``n x 4`` integer tensor of ``(x, lane, primary type, secondary type)``; primary
            type 1 is police.
        determinism: Probability that an action does what it says.
        policy_type: ``"outlaw"`` or ``"lawful"``, which true reward.
        mdp: The ``TabularMDP`` (5 actions, 5 successors).
        features: ``S x (speeds + lanes + 64 (c1 + c2))`` binary features.
        reward: ``S`` the true reward.
    """

    length: int
    lanes: int
    speeds: int
    cars: Tensor
    determinism: float
    policy_type: str
    mdp: TabularMDP
    features: Tensor
    reward: Tensor

    def state(self, x: int, lane: int, speed: int) -> int:
        """The index of cell ``x``, ``lane`` and ``speed`` (``1..speeds``)."""
        return (x * self.lanes + lane) * self.speeds + speed - 1

    def describe(self) -> dict[str, Any]:
        """A JSON-ready description from which :func:`highway_from_description` rebuilds it."""
        return {
            "env": "highway",
            "length": self.length,
            "lanes": self.lanes,
            "speeds": self.speeds,
            "determinism": self.determinism,
            "discount": self.mdp.discount,
            "policy_type": self.policy_type,
            "cars": [
                {"x": int(x), "lane": int(lane), "primary": PRIMARY[p], "secondary": SECONDARY[q]}
                for x, lane, p, q in self.cars.tolist()
            ],
            "state_index": "s = (x * lanes + lane) * speeds + speed - 1",
            "actions": list(ACTIONS),
        }


def highway(
    length: int = 32,
    *,
    lanes: int = 3,
    speeds: int = 4,
    num_cars: tuple[int, int] = (17, 3),
    determinism: float = 0.7,
    discount: float = 0.9,
    policy_type: str = "outlaw",
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> Highway:
    """Generate a random highway (``highwaybuild.m``).

    Args:
        length: Cells around the loop (32 by default; the paper's tests use 64 with 40 cars).
        lanes: Lanes.
        speeds: Speeds (at least 4: the rewards read speeds 2, 3 and 4).
        num_cars: Civilian and police vehicles to place (fewer if the placement rules leave
            no room after ``400 x`` as many attempts).
        determinism: Probability that the chosen action happens.
        discount: ``gamma``.
        policy_type: ``"outlaw"`` or ``"lawful"``.
        generator: The source of randomness for the traffic.
        dtype: Floating dtype of the MDP, features and reward.
        device: Where they live.
    """
    if length < 5 or lanes < 1 or speeds < 4:
        raise ValueError(f"need length >= 5, lanes >= 1, speeds >= 4; got {length}, {lanes}, {speeds}")
    if len(num_cars) != 2 or min(num_cars) < 0:
        raise ValueError(f"num_cars must be two non-negative counts (civilian, police); got {num_cars}")
    occupied = torch.zeros(length, lanes, dtype=torch.bool)
    cars: list[tuple[int, int, int, int]] = []
    total = sum(num_cars)
    attempts = 0
    while len(cars) < total and attempts < total * 400:
        attempts += 1
        primary = 0 if len(cars) < num_cars[0] else 1
        secondary = int(torch.randint(0, 2, (), generator=generator))
        x = int(torch.randint(0, length, (), generator=generator))
        lane = int(torch.randint(0, lanes, (), generator=generator))
        in_column = int(occupied[x].sum())
        back, front = int(occupied[(x - 1) % length].sum()), int(occupied[(x + 1) % length].sum())
        back2, front2 = int(occupied[(x - 2) % length].sum()), int(occupied[(x + 2) % length].sum())
        # The toolkit's rules keep a way through: at most one vehicle in a column, next to
        # one in a neighbouring column only when the road around is clear.
        fits = (in_column == 0 and back + front <= 1 and (front2 == 0 or front == 0) and (back2 == 0 or back == 0)) or (
            in_column == 1 and back == 0 and front == 0
        )
        if not occupied[x, lane] and fits:
            occupied[x, lane] = True
            cars.append((x, lane, primary, secondary))
    return _build(
        length,
        lanes,
        speeds,
        torch.tensor(cars, dtype=torch.long).reshape(-1, 4),
        determinism=determinism,
        discount=discount,
        policy_type=policy_type,
        dtype=dtype,
        device=device,
    )


def highway_from_description(
    description: dict[str, Any], *, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None
) -> Highway:
    """Rebuild a highway from :meth:`Highway.describe`'s output."""
    if description.get("env") != "highway":
        raise ValueError(f"description must be of a highway; got env={description.get('env')!r}")
    rows = [
        [c["x"], c["lane"], PRIMARY.index(c["primary"]), SECONDARY.index(c["secondary"])] for c in description["cars"]
    ]
    return _build(
        int(description["length"]),
        int(description["lanes"]),
        int(description["speeds"]),
        torch.tensor(rows, dtype=torch.long).reshape(-1, 4),
        determinism=float(description["determinism"]),
        discount=float(description["discount"]),
        policy_type=str(description["policy_type"]),
        dtype=dtype,
        device=device,
    )


def _build(
    length: int,
    lanes: int,
    speeds: int,
    cars: Tensor,
    *,
    determinism: float,
    discount: float,
    policy_type: str,
    dtype: torch.dtype,
    device: torch.device | str | None,
) -> Highway:
    if policy_type not in ("outlaw", "lawful"):
        raise ValueError(f"policy_type must be 'outlaw' or 'lawful'; got {policy_type!r}")
    if not 0.0 <= determinism <= 1.0:
        raise ValueError(f"determinism must lie in [0, 1]; got {determinism}")
    occupied = torch.zeros(length, lanes, dtype=torch.bool)
    for x, lane, _, _ in cars.tolist():
        occupied[x, lane] = True

    def state(x: int, lane: int, speed: int) -> int:
        return (x * lanes + lane) * speeds + speed - 1

    num_states = length * lanes * speeds
    successors = torch.empty(num_states, len(ACTIONS), dtype=torch.long)
    for x in range(length):
        for lane in range(lanes):
            for speed in range(1, speeds + 1):
                targets = []
                for action in ACTIONS:
                    new_lane = {"left": max(0, lane - 1), "right": min(lanes - 1, lane + 1)}.get(action, lane)
                    new_speed = {"slower": max(1, speed - 1), "faster": min(speeds, speed + 1)}.get(action, speed)
                    if occupied[x, new_lane]:
                        new_lane = lane
                    reached_speed, reached_x = new_speed, x
                    for step in range(1, new_speed):
                        ahead = (x + step) % length
                        if occupied[ahead, new_lane]:
                            reached_speed = step
                            break
                        reached_x = ahead
                    targets.append(state(reached_x, new_lane, reached_speed))
                successors[state(x, lane, speed)] = torch.tensor(targets)
    successors = successors[:, None, :].expand(-1, len(ACTIONS), -1).contiguous()
    slip = (1.0 - determinism) / (len(ACTIONS) - 1)
    probabilities = torch.full((len(ACTIONS), len(ACTIONS)), slip, dtype=dtype)
    probabilities.fill_diagonal_(determinism)
    probabilities = probabilities[None].expand(num_states, -1, -1).contiguous()
    mdp = TabularMDP(successors.to(device), probabilities.to(device), discount)

    types = len(PRIMARY) + len(SECONDARY)
    features = torch.zeros(num_states, speeds + lanes + types * DISTANCES * len(DIRECTIONS), dtype=torch.bool)
    police_front = torch.zeros(num_states, dtype=torch.bool)
    police_back = torch.zeros(num_states, dtype=torch.bool)
    speed_of = torch.empty(num_states, dtype=torch.long)
    lane_of = torch.empty(num_states, dtype=torch.long)
    thresholds = torch.arange(1, DISTANCES + 1)
    for x in range(length):
        for lane in range(lanes):
            blocks = []
            for watched, direction in (
                (lane, 1),
                (lane, -1),
                (max(0, lane - 1), 1),
                (max(0, lane - 1), -1),
                (min(lanes - 1, lane + 1), 1),
                (min(lanes - 1, lane + 1), -1),
                (None, 1),
                (None, -1),
            ):
                nearest = _nearest(cars, x, watched, direction, length)  # per type: c1 then c2
                blocks.append((nearest[None, :] < thresholds[:, None]).reshape(-1))
            near = torch.cat(blocks)
            for speed in range(1, speeds + 1):
                s = state(x, lane, speed)
                features[s, :speed] = True
                features[s, speeds + lane] = True
                features[s, speeds + lanes :] = near
                speed_of[s], lane_of[s] = speed, lane
            # Police (primary type 1) closer than 3 ahead / behind in any lane: the
            # reference tree's tests frnt_start + 9 and back_start + 9.
            front_any, back_any = blocks[6].view(DISTANCES, types), blocks[7].view(DISTANCES, types)
            for speed in range(1, speeds + 1):
                s = state(x, lane, speed)
                police_front[s] = front_any[2, 1]
                police_back[s] = back_any[2, 1]

    def by_speed(fast: float, medium: float, slow: float, stopped: float) -> Tensor:
        return torch.where(
            speed_of >= 4,
            fast,
            torch.where(speed_of >= 3, medium, torch.where(speed_of >= 2, slow, stopped)),
        )

    careful = by_speed(-10.0, -10.0, 0.0, -2.0)
    free = by_speed(6.0, 2.0, 0.0, -2.0)
    if policy_type == "outlaw":
        reward = torch.where(police_front | police_back, careful, free)
    else:
        reward = torch.where(lane_of == lanes - 1, careful, free)
    return Highway(
        length=length,
        lanes=lanes,
        speeds=speeds,
        cars=cars,
        determinism=determinism,
        policy_type=policy_type,
        mdp=mdp,
        features=features.to(dtype=dtype, device=device),
        reward=(REWARD_SCALE * reward).to(dtype=dtype, device=device),
    )


def _nearest(cars: Tensor, x: int, lane: int | None, direction: int, length: int) -> Tensor:
    """Distance ahead (``direction = 1``) or behind (``-1``) to the nearest vehicle of each
    primary then secondary type in ``lane`` (any lane when ``None``); ``length`` if none
    (``highwayclosestcar.m``: a vehicle in the same cell is at distance 0 both ways)."""
    nearest = torch.full((len(PRIMARY) + len(SECONDARY),), length, dtype=torch.long)
    for cx, clane, primary, secondary in cars.tolist():
        if lane is not None and clane != lane:
            continue
        d = cx - x
        if d != 0 and (d > 0) != (direction > 0):
            d = length * direction + d
        d = abs(d)
        nearest[primary] = min(int(nearest[primary]), d)
        nearest[len(PRIMARY) + secondary] = min(int(nearest[len(PRIMARY) + secondary]), d)
    return nearest
