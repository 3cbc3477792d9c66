"""Run directories: one live process each, bound to the configuration that started them.

A run directory holds everything of one run. :class:`RunDirectory` creates it (or, to resume,
requires it), and holds an exclusive lock on ``RUN_DIR/.lock`` while the run is live, so that
a second process on the same directory is refused instead of interleaving its checkpoints
and ratings with the first's. :func:`check_binding` records the configuration keys that
decide what is asked and how answers are read (``RUN_DIR/experiment.json``) and refuses a
resume that changes any of them, naming the key and both values.
"""

from __future__ import annotations

import fcntl
import json
import os
from pathlib import Path
from typing import Any

from rewardgp.logging import write_json

LOCK = ".lock"
BINDING = "experiment.json"
#: The key of ``experiment.json`` under which the unbound settings of the latest run are kept.
SETTINGS = "_settings"


class RunDirectoryError(ValueError):
    """A run directory cannot be used as asked (missing, in use, or bound to another configuration)."""


class RunStopped(RuntimeError):
    """The run stopped before its last iteration; everything so far is saved.

    Attributes:
        run_dir: The run directory (``resume=true`` continues it).
        reason: Why it stopped.
        interrupted: Whether it was Ctrl-C.
    """

    def __init__(self, run_dir: Path, reason: str, *, interrupted: bool = False) -> None:
        super().__init__(f"{reason}; everything so far is saved in {run_dir}")
        self.run_dir = Path(run_dir)
        self.reason = reason
        self.interrupted = interrupted


class RunDirectory:
    """The run directory of one live run (a context manager holding its lock).

    Args:
        path: The directory.
        resume: Continue a run: the directory must exist.

    Raises:
        RunDirectoryError: ``resume`` and no such directory, or another process holds it.
    """

    def __init__(self, path: str | os.PathLike, *, resume: bool = False) -> None:
        self.path = Path(path)
        self.resume = resume
        self._fd: int | None = None

    def __enter__(self) -> RunDirectory:
        if self.resume and not self.path.is_dir():
            raise RunDirectoryError(f"resume=true: the run directory {self.path} does not exist (a typo in run_dir?)")
        self.path.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 64).decode(errors="replace").strip() or "another process"
            os.close(fd)
            raise RunDirectoryError(
                f"the run directory {self.path} is in use by process {holder}; wait for it or use another run_dir"
            ) from None
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        self._fd = fd
        return self

    def __exit__(self, *exc: object) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


def _plain(value: Any) -> Any:
    return json.loads(json.dumps(value, sort_keys=True))


def _content(value: Any) -> Any:
    """What is compared: a file's content hash where a value names a file (``{"sha256", "path"}``)."""
    return value["sha256"] if isinstance(value, dict) and "sha256" in value else value


def read_binding(path: str | os.PathLike) -> dict[str, Any] | None:
    """The configuration the run directory ``path`` is bound to, or ``None`` if it is not bound yet.

    A bound file (the starting reward model) is ``{"sha256": ..., "path": ...}``.
    """
    file = Path(path) / BINDING
    if not file.exists():
        return None
    try:
        return json.loads(file.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise RunDirectoryError(f"{file} is not a run's binding ({err}); it cannot be resumed safely") from None


def check_binding(directory: RunDirectory, bound: dict[str, Any], *, settings: dict[str, Any] | None = None) -> None:
    """Bind ``directory`` to ``bound`` (the first time), or check that it is bound to it.

    Args:
        directory: The live run directory.
        bound: The keys that may not change when the run is resumed.
        settings: Keys that may change (``iterations``, ``oracle``, ...), recorded under
            ``"_settings"`` as the latest run used them: a resume that does not give them
            takes them from there.

    Raises:
        RunDirectoryError: A bound key differs, naming the key and both values.
    """
    bound = _plain(bound)
    old = read_binding(directory.path)
    if old is not None:
        old = {k: v for k, v in old.items() if k != SETTINGS}
        _compare(directory, old, bound)
    write_json(directory.path / BINDING, {**bound, SETTINGS: _plain(settings or {})})


def _compare(directory: RunDirectory, old: dict[str, Any], bound: dict[str, Any]) -> None:
    for key in sorted(set(old) | set(bound)):
        before, now = old.get(key, "<absent>"), bound.get(key, "<absent>")
        if _content(before) != _content(now):
            raise RunDirectoryError(
                f"{directory.path} was started with {key}={json.dumps(before)}; this run has {key}={json.dumps(now)}: "
                f"resume with the same {key}, or start a new run_dir"
            )
