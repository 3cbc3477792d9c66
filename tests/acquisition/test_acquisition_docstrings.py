"""help() of every public class in rewardgp.acquisition shows its own constructor's arguments.

A BoTorch subclass whose ``__init__`` has no docstring of its own shows BoTorch's ("model: A
fitted model") under its signature. So each constructor documents its arguments in its own
docstring (Google style), and a dataclass documents its fields as ``Attributes``.
"""

import dataclasses
import importlib
import inspect
import pkgutil
import re
from typing import Protocol

import pytest

import rewardgp.acquisition


def public_classes():
    for info in pkgutil.iter_modules(rewardgp.acquisition.__path__):
        module = importlib.import_module(f"rewardgp.acquisition.{info.name}")
        for name, cls in inspect.getmembers(module, inspect.isclass):
            if cls.__module__ == module.__name__ and not name.startswith("_"):
                yield cls


CLASSES = sorted(set(public_classes()), key=lambda c: c.__qualname__)


def documented(doc: str | None, section: str) -> list[str] | None:
    """The names a Google-style section lists, in order; ``None`` without the section."""
    lines = inspect.cleandoc(doc or "").splitlines()
    heads = [i for i, line in enumerate(lines) if line.strip() == f"{section}:"]
    if not heads:
        return None
    indent = len(lines[heads[0]]) - len(lines[heads[0]].lstrip())
    names = []
    for line in lines[heads[0] + 1 :]:
        if line.strip() and len(line) - len(line.lstrip()) <= indent:
            break
        match = re.match(rf"^ {{{indent + 4}}}(\*{{0,2}}\w+)(?: \(.*\))?: ", line)
        if match:
            names.append(match.group(1))
    return names


def test_the_parser_reads_google_style():
    doc = """Summary.

    Args:
        model: The model.
        outcomes: ``n x d`` outcomes,
            over two lines: with a colon.
        weights_fn (callable): Weights.

    Returns:
        x: not an argument.
    """
    assert documented(doc, "Args") == ["model", "outcomes", "weights_fn"]
    assert documented(doc, "Raises") is None


def test_there_are_classes_to_check():
    names = {c.__name__ for c in CLASSES}
    assert {"ExpectedPolicyDivergence", "GPHedge", "OutcomeLibrary", "RandomScores", "Nominee"} <= names


@pytest.mark.parametrize("cls", CLASSES, ids=[c.__name__ for c in CLASSES])
def test_each_constructor_documents_exactly_its_arguments(cls):
    if Protocol in cls.__bases__:
        return  # a protocol has no constructor
    if dataclasses.is_dataclass(cls):
        fields = [f.name for f in dataclasses.fields(cls)]
        assert documented(cls.__doc__, "Attributes") == fields
        return
    parameters = list(inspect.signature(cls).parameters)
    assert documented(cls.__doc__, "Args") is None, "the arguments belong in __init__'s own docstring"
    if not parameters:
        return
    own = cls.__dict__.get("__init__")
    assert own is not None and own.__doc__, f"{cls.__name__}.__init__ has no docstring of its own"
    assert documented(own.__doc__, "Args") == parameters
