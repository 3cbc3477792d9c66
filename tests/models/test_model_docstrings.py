"""Each public class and factory of rewardgp.models documents its own arguments (issue 12, item 7)."""

import dataclasses
import inspect
import re

import pytest

import rewardgp.models
from rewardgp.models import MODELS


def documented(doc: str, section: str) -> list[str]:
    """The names listed in a Google-style docstring section (``Args:``, ``Attributes:``)."""
    lines = doc.splitlines()
    try:
        start = next(i for i, line in enumerate(lines) if line.strip() == f"{section}:")
    except StopIteration:
        return []
    indent = len(lines[start]) - len(lines[start].lstrip())
    names, entry = [], None
    for line in lines[start + 1 :]:
        if line.strip() and len(line) - len(line.lstrip()) <= indent:
            break  # the next section
        match = re.match(r"^(\s*)(\*{0,2}\w+)( \([^)]*\))?:", line)
        if match and (entry is None or len(match.group(1)) == entry):
            entry = len(match.group(1))
            names.append(match.group(2).lstrip("*"))
    return names


def parameters(function) -> list[str]:
    return [p for p in inspect.signature(function).parameters if p != "self"]


CLASSES = [
    obj
    for name in rewardgp.models.__all__
    if inspect.isclass(obj := getattr(rewardgp.models, name)) and not getattr(obj, "_is_protocol", False)
]


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
def test_each_class_documents_its_own_constructor(cls):
    if dataclasses.is_dataclass(cls):
        assert documented(inspect.getdoc(cls), "Attributes") == [f.name for f in dataclasses.fields(cls)]
        return
    assert "__init__" in vars(cls), f"{cls.__name__} inherits its constructor"
    assert documented(inspect.getdoc(cls.__init__), "Args") == parameters(cls.__init__)


def test_help_shows_the_reward_gp_arguments_not_botorchs():
    doc = inspect.getdoc(rewardgp.models.RewardGP.__init__)
    assert "covar_module" in doc and "outcomes" in doc
    assert "train_X" not in doc and "mean_module" not in doc


@pytest.mark.parametrize("name", MODELS.names())
def test_each_registered_factory_documents_its_arguments(name):
    factory = MODELS.get(name)
    assert documented(inspect.getdoc(factory), "Args") == parameters(factory)


@pytest.mark.parametrize(
    "function",
    [rewardgp.models.build_model, rewardgp.models.mlp_feature_extractor, rewardgp.models.check_outcomes_and_ratings],
)
def test_each_public_function_documents_its_arguments(function):
    assert documented(inspect.getdoc(function), "Args") == parameters(function)
