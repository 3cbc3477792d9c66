"""Registries: a choice among implementations is a lookup by name, not an if-ladder.

A registry maps names to objects (classes or factories). A researcher's own part is
first-class in two ways: registered under a name (``TASKS.register("point")(PointTask)``),
or named by its import path on the command line (``task=mypkg.tasks:PointTask``), which
:meth:`Registry.get` imports. Import paths are only ever resolved from what a person typed
(a configuration), never from a file the library reads back (a checkpoint or a saved model
names registered parts only).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterator
from typing import Generic, TypeVar

T = TypeVar("T")


class Registry(Generic[T]):
    """Named objects of one kind (``kind`` is what error messages call them).

    Args:
        kind: What the registry holds, e.g. ``"task"``.
    """

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self._entries: dict[str, T] = {}
        self._help: dict[str, str] = {}

    def register(self, name: str, *, help: str = "") -> Callable[[T], T]:
        """A decorator registering its argument under ``name`` (a new name, without ``:``)."""
        if not name or ":" in name:
            raise ValueError(f"a {self.kind} name must be non-empty and contain no ':'; got {name!r}")

        def add(obj: T) -> T:
            if name in self._entries and self._entries[name] is not obj:
                raise ValueError(f"a {self.kind} named {name!r} is already registered ({self._entries[name]!r})")
            self._entries[name] = obj
            self._help[name] = help
            return obj

        return add

    def names(self) -> tuple[str, ...]:
        """The registered names, in registration order."""
        return tuple(self._entries)

    def describe(self) -> str:
        """``name: help`` lines, for ``--help``."""
        return "\n".join(f"{n}: {h}" if h else n for n, h in self._help.items())

    def __contains__(self, name: object) -> bool:
        return name in self._entries

    def __iter__(self) -> Iterator[str]:
        return iter(self._entries)

    def check(self, name: str) -> None:
        """Raise a one-line ``ValueError`` unless ``name`` is registered or an import path that resolves."""
        self.get(name)

    def get(self, name: str) -> T:
        """The object registered as ``name``, or the one at the import path ``module:attribute``.

        Raises:
            ValueError: Neither a registered name nor an importable path (the message lists the names).
        """
        if name in self._entries:
            return self._entries[name]
        if isinstance(name, str) and ":" in name:
            module_name, _, attribute = name.partition(":")
            try:
                module = importlib.import_module(module_name)
            except ImportError as err:
                raise ValueError(f"{self.kind} {name!r}: cannot import {module_name!r} ({err})") from None
            obj = module
            for part in attribute.split("."):
                if not hasattr(obj, part):
                    raise ValueError(f"{self.kind} {name!r}: {module_name!r} has no attribute {attribute!r}") from None
                obj = getattr(obj, part)
            return obj  # type: ignore[return-value]
        raise ValueError(
            f"{self.kind} must be one of {self.names()} or an import path 'module:attribute'; got {name!r}"
        )
