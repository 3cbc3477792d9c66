"""The IOC task protocols declare what the fit and trajectory optimisation call, and the plane,
the arm and the driving task satisfy each, member by member and signature by signature."""

import inspect

import pytest
import torch

from rewardgp.irl.ioc import ControlTask, FeaturedTask, TrueRewardTask
from rewardgp.tasks.arm_ioc import ArmIOC
from rewardgp.tasks.driving import Driving
from rewardgp.tasks.plane import Plane

TASKS = {"plane": Plane(horizon=4), "arm": ArmIOC(links=2, horizon=4), "driving": Driving(cars=1, horizon=4)}
PROTOCOLS = [ControlTask, FeaturedTask, TrueRewardTask]


def members(protocol):
    """The attributes and methods ``protocol`` declares, its protocol bases' included."""
    attributes, methods = set(), {}
    for cls in reversed(protocol.__mro__):
        if not getattr(cls, "_is_protocol", False) or cls is object:
            continue
        attributes |= set(vars(cls).get("__annotations__", {}))
        methods |= {n: f for n, f in vars(cls).items() if inspect.isfunction(f) and not n.startswith("_")}
    return attributes, methods


def test_the_protocols_declare_what_the_fit_and_trajectory_optimisation_call():
    assert members(ControlTask)[0] == {"state_dim", "control_dim", "input_dim"}
    assert set(members(ControlTask)[1]) == {"rollout", "linearize", "reward_inputs"}
    assert set(members(FeaturedTask)[1]) - set(members(ControlTask)[1]) == {
        "state_features",
        "control_features",
        "sample_reward_inputs",
    }
    assert set(members(TrueRewardTask)[1]) - set(members(ControlTask)[1]) == {
        "true_state_reward",
        "true_control_reward",
        "sample_starts",
        "sample_controls",
    }


@pytest.mark.parametrize("protocol", PROTOCOLS, ids=lambda p: p.__name__)
@pytest.mark.parametrize("name", list(TASKS))
def test_each_task_satisfies_each_protocol(name, protocol):
    task = TASKS[name]
    assert isinstance(task, protocol)
    attributes, methods = members(protocol)
    for attribute in attributes:
        assert isinstance(getattr(task, attribute), int), attribute
    for method, declared in methods.items():
        assert callable(getattr(task, method)), method
        wanted = [(p.name, p.kind) for p in inspect.signature(declared).parameters.values()][1:]
        given = [(p.name, p.kind) for p in inspect.signature(getattr(task, method)).parameters.values()]
        assert given == wanted, f"{type(task).__name__}.{method}{inspect.signature(getattr(task, method))}"


def test_a_task_without_a_true_reward_is_not_a_true_reward_task():
    class DynamicsOnly:
        state_dim = control_dim = input_dim = 2

        def rollout(self, starts, controls):
            return starts.unsqueeze(-2) + torch.cumsum(controls, dim=-2)

        def linearize(self, starts, controls):
            eye = torch.eye(2, dtype=controls.dtype).expand(*controls.shape[:-1], 2, 2)
            return eye, eye

        def reward_inputs(self, states, *, second_order=False):
            return states

    task = DynamicsOnly()
    assert isinstance(task, ControlTask)
    assert not isinstance(task, TrueRewardTask) and not isinstance(task, FeaturedTask)
