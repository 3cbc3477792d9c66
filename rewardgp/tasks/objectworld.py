"""Objectworld, the benchmark of GPIRL (Levine, Popovic, Koltun 2011, Sec. 6).

An ``N x N`` grid with objects; each object has an outer and an inner colour. Five actions
(stay, up, right, down, left; moves off the grid stay in place) succeed with probability
``determinism`` and otherwise go to one of the other four moves' cells uniformly. Features
are distances to the nearest object of each colour: continuous (the distances) or discrete
(for each colour and ``d = 1..N-1``, whether such an object lies closer than ``d``). The
true reward is ``5 x``: +1 within distance 3 of outer colour 1 and within 2 of outer
colour 2, -2 within 3 of outer colour 1 only, 0 elsewhere ("within d" is strictly closer
than ``d``), which no linear function of the features expresses.

As the reference toolkit builds it (``Objectworld/objectworldbuild.m``,
``objectworldfeatures.m`` at commit 647f98d): state ``s = y N + x``; objects placed cell by
cell in rounds of two outer colours with probability ``placement_prob``; an absent colour
is at distance ``sqrt(2) N``. A task knows nothing of learners: it builds the MDP, its
features and its true reward.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from rewardgp.irl.mdp import TabularMDP

# Cell offsets (dx, dy) of the actions: stay, y + 1, x + 1, y - 1, x - 1 (the toolkit's order).
MOVES = ((0, 0), (0, 1), (1, 0), (0, -1), (-1, 0))
REWARD_SCALE = 5.0


@dataclass(frozen=True)
class ObjectWorld:
    """An objectworld: its MDP, features and true reward.

    Attributes:
        size: ``N``, cells per side; ``S = N^2`` states.
        objects: ``n x 4`` integer tensor of ``(x, y, outer colour, inner colour)``, colours from 0.
        outer_colours: Number of outer colours ``c1``.
        inner_colours: Number of inner colours ``c2``.
        determinism: Probability that an action goes where it says.
        placement_prob: Probability of an object in each cell when generated.
        mdp: The ``TabularMDP`` (5 actions, 5 successors, uniform initial distribution).
        distances: ``S x (c1 + c2)`` Euclidean distance to the nearest object of each outer
            then each inner colour (the continuous features).
        features: ``S x (N - 1)(c1 + c2)`` discrete features: column ``(d - 1)(c1 + c2) + i`` is
            ``distances[:, i] < d``.
        reward: ``S`` the true reward.
    """

    size: int
    objects: Tensor
    outer_colours: int
    inner_colours: int
    determinism: float
    placement_prob: float
    mdp: TabularMDP
    distances: Tensor
    features: Tensor
    reward: Tensor

    def describe(self) -> dict[str, Any]:
        """A JSON-ready description from which :func:`objectworld_from_description` rebuilds it."""
        return {
            "env": "objectworld",
            "size": self.size,
            "outer_colours": self.outer_colours,
            "inner_colours": self.inner_colours,
            "determinism": self.determinism,
            "discount": self.mdp.discount,
            "placement_prob": self.placement_prob,
            "objects": [
                {"x": int(x), "y": int(y), "outer": int(o), "inner": int(i)} for x, y, o, i in self.objects.tolist()
            ],
            "state_index": "s = y * size + x",
            "actions": ["stay", "y+1", "x+1", "y-1", "x-1"],
            "reward": "5 * (+1 if d(outer 0) < 3 and d(outer 1) < 2; -2 if d(outer 0) < 3 only; else 0)",
        }

    def grid(self, values: Tensor) -> Tensor:
        """``... x S`` per-state values as ``... x N x N`` images indexed ``[y, x]``."""
        return values.reshape(*values.shape[:-1], self.size, self.size)


def objectworld(
    size: int = 32,
    *,
    placement_prob: float = 0.05,
    outer_colours: int = 2,
    inner_colours: int = 2,
    determinism: float = 0.7,
    discount: float = 0.9,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> ObjectWorld:
    """Generate a random objectworld (``objectworldbuild.m``).

    Args:
        size: ``N``.
        placement_prob: Probability of placing an object in a cell.
        outer_colours: ``c1`` (at least 2: the true reward reads outer colours 0 and 1).
        inner_colours: ``c2`` (at least 1; distractors).
        determinism: Probability that the chosen move happens (0.7 in the paper).
        discount: ``gamma``.
        generator: The source of randomness for the objects.
        dtype: Floating dtype of the MDP, features and reward.
        device: Where they live.
    """
    if size < 2:
        raise ValueError(f"size must be >= 2; got {size}")
    if outer_colours < 2 or inner_colours < 1:
        raise ValueError(f"need outer_colours >= 2 and inner_colours >= 1; got {outer_colours}, {inner_colours}")
    if not 0.0 <= placement_prob <= 1.0:
        raise ValueError(f"placement_prob must lie in [0, 1]; got {placement_prob}")
    cells = size * size
    outer = torch.full((cells,), -1, dtype=torch.long)
    inner = torch.full((cells,), -1, dtype=torch.long)
    # Rounds of two outer colours, so that adding colours adds distractors and keeps the
    # first two colours' objects where they were; an odd last colour is placed alone at
    # half the probability.
    for first in range(0, outer_colours, 2):
        alone = first + 1 == outer_colours
        prob, choices = (0.5 * placement_prob, 1) if alone else (placement_prob, 2)
        for s in range(cells):
            if float(torch.rand((), generator=generator)) < prob and outer[s] < 0:
                outer[s] = first + int(torch.randint(0, choices, (), generator=generator))
                inner[s] = int(torch.randint(0, inner_colours, (), generator=generator))
    placed = (outer >= 0).nonzero().squeeze(-1)
    objects = torch.stack([placed % size, placed // size, outer[placed], inner[placed]], dim=1)
    return _build(
        size,
        objects,
        outer_colours=outer_colours,
        inner_colours=inner_colours,
        determinism=determinism,
        discount=discount,
        placement_prob=placement_prob,
        dtype=dtype,
        device=device,
    )


def objectworld_from_description(
    description: dict[str, Any], *, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None
) -> ObjectWorld:
    """Rebuild an objectworld from :meth:`ObjectWorld.describe`'s output."""
    if description.get("env") != "objectworld":
        raise ValueError(f"description must be of an objectworld; got env={description.get('env')!r}")
    rows = [[o["x"], o["y"], o["outer"], o["inner"]] for o in description["objects"]]
    objects = torch.tensor(rows, dtype=torch.long).reshape(-1, 4)
    return _build(
        int(description["size"]),
        objects,
        outer_colours=int(description["outer_colours"]),
        inner_colours=int(description["inner_colours"]),
        determinism=float(description["determinism"]),
        discount=float(description["discount"]),
        placement_prob=float(description["placement_prob"]),
        dtype=dtype,
        device=device,
    )


def _build(
    size: int,
    objects: Tensor,
    *,
    outer_colours: int,
    inner_colours: int,
    determinism: float,
    discount: float,
    placement_prob: float,
    dtype: torch.dtype,
    device: torch.device | str | None,
) -> ObjectWorld:
    if not 0.0 <= determinism <= 1.0:
        raise ValueError(f"determinism must lie in [0, 1]; got {determinism}")
    cells = size * size
    s = torch.arange(cells)
    x, y = s % size, s // size
    successors = torch.stack(
        [(y + dy).clamp(0, size - 1) * size + (x + dx).clamp(0, size - 1) for dx, dy in MOVES], dim=-1
    )
    successors = successors[:, None, :].expand(cells, len(MOVES), len(MOVES)).contiguous()
    slip = (1.0 - determinism) / (len(MOVES) - 1)
    probabilities = torch.full((len(MOVES), len(MOVES)), slip, dtype=dtype)
    probabilities.fill_diagonal_(determinism)
    probabilities = probabilities[None].expand(cells, -1, -1).contiguous()
    mdp = TabularMDP(successors.to(device), probabilities.to(device), discount)

    coords = torch.stack([x, y], dim=1).to(torch.float64)
    far = math.sqrt(2 * size * size)
    columns = []
    for colour_column, count in ((2, outer_colours), (3, inner_colours)):
        for colour in range(count):
            where = objects[objects[:, colour_column] == colour][:, :2].to(torch.float64)
            if where.shape[0] == 0:
                columns.append(torch.full((cells,), far, dtype=torch.float64))
            else:
                columns.append(torch.cdist(coords, where).amin(-1).clamp_max(far))
    distances = torch.stack(columns, dim=1)
    thresholds = torch.arange(1, size, dtype=torch.float64)
    features = (distances[:, None, :] < thresholds[None, :, None]).reshape(cells, -1)
    near_first = distances[:, 0] < 3
    near_second = distances[:, 1] < 2
    reward = torch.where(near_first, torch.where(near_second, 1.0, -2.0), 0.0) * REWARD_SCALE
    return ObjectWorld(
        size=size,
        objects=objects,
        outer_colours=outer_colours,
        inner_colours=inner_colours,
        determinism=determinism,
        placement_prob=placement_prob,
        mdp=mdp,
        distances=distances.to(dtype=dtype, device=device),
        features=features.to(dtype=dtype, device=device),
        reward=reward.to(dtype=dtype, device=device),
    )
