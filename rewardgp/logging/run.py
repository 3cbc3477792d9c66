"""Run directories: TensorBoard events, JSON summaries and atomic, safe checkpoints.

A checkpoint holds only tensors, dicts, lists, tuples and plain scalars (:func:`check_plain`,
enforced by :func:`atomic_save`) and is read with ``torch.load(weights_only=True)``
(:func:`safe_load`), so loading a planted or shared file never runs code from it.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import pickle
import re
import tempfile
import zipfile
from collections import OrderedDict
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, BinaryIO

import torch
from torch.utils.tensorboard import SummaryWriter


def _jsonable(value: Any) -> Any:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu()
        return value.item() if value.numel() == 1 else value.tolist()
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "item") and callable(value.item):  # numpy scalars
        return value.item()
    return value


class CheckpointError(ValueError):
    """A file that is not a safe rewardgp checkpoint (or saved model): it was not loaded."""


#: What a checkpoint may hold: what ``torch.load(weights_only=True)`` rebuilds without
#: running code. Exact types: a subclass (a numpy float, a namedtuple, a user's dict) is
#: pickled under its own class, which the safe loader refuses.
_PLAIN_SCALARS = (str, int, float, bool, type(None))
_PLAIN_MAPPINGS = (dict, OrderedDict)
_PLAIN_SEQUENCES = (list, tuple, torch.Size)
_PLAIN_TENSORS = (torch.Tensor, torch.nn.Parameter)
_PLAIN = "tensors, dicts, lists, tuples, str, int, float, bool and None"


def check_plain(obj: object, *, what: str) -> None:
    """Raise unless ``obj`` holds only tensors, dicts, lists, tuples and plain scalars.

    Such an object loads with ``torch.load(weights_only=True)``, which never runs code;
    anything else (a dataclass, a module, a numpy scalar) would need the unsafe loader.

    Args:
        obj: The object to be saved.
        what: What it is, for the message (e.g. ``"checkpoint runs/a/checkpoint.pt"``).

    Raises:
        ValueError: An entry is of another type; the message names its path in ``obj``
            (``learner.rollouts``, ``history[3]``).
    """
    stack: list[tuple[str, object]] = [("", obj)]
    while stack:
        where, value = stack.pop()
        kind = type(value)
        if kind in _PLAIN_SCALARS or kind in _PLAIN_TENSORS:
            continue
        if kind in _PLAIN_MAPPINGS:
            for key, item in value.items():  # type: ignore[attr-defined]
                if type(key) not in _PLAIN_SCALARS:
                    raise ValueError(
                        f"{what}: {where or 'the object'} has a key of type {type(key).__qualname__}; "
                        f"keys must be str, int, float, bool or None"
                    )
                if isinstance(key, str) and key.isidentifier():
                    stack.append((f"{where}.{key}" if where else key, item))
                else:
                    stack.append((f"{where}[{key!r}]", item))
            continue
        if kind in _PLAIN_SEQUENCES:
            stack.extend((f"{where}[{i}]", item) for i, item in enumerate(value))  # type: ignore[call-overload]
            continue
        raise ValueError(
            f"{what}: {where or 'the object'} is a {kind.__module__}.{kind.__qualname__}; a checkpoint holds "
            f"only {_PLAIN} (so that loading it runs no code): store its fields instead"
        )


def _atomic_write(path: str | os.PathLike, write: Callable[[BinaryIO], None]) -> Path:
    """Write through a temporary file in the same directory and ``os.replace`` it onto ``path``.

    On any failure (a full disk, an interrupt) the temporary file is removed and the error
    re-raised; ``path`` keeps its old content.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write ``obj`` as indented JSON, atomically; tensors and numpy scalars are converted."""
    data = (json.dumps(_jsonable(obj), indent=2, sort_keys=True) + "\n").encode()
    return _atomic_write(path, lambda f: f.write(data))


def atomic_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save`` to ``path`` through a temporary file and ``os.replace``.

    Raises:
        ValueError: ``obj`` holds something other than tensors, dicts, lists, tuples and
            plain scalars (:func:`check_plain`); nothing is written.
    """
    check_plain(obj, what=f"cannot save {path}")
    return _atomic_write(path, lambda f: torch.save(obj, f))


def safe_load(
    path: str | os.PathLike, *, what: str = "a rewardgp checkpoint", map_location: str | torch.device | None = None
) -> Any:
    """``torch.load(path, weights_only=True)``, which never runs code from the file.

    Args:
        path: An existing file.
        what: What the file should be, for the messages.
        map_location: As :func:`torch.load`'s (``None``: where the tensors were saved).

    Raises:
        CheckpointError: The file is empty, truncated, corrupt or not a torch file, or its
            pickle names code (a class or function) to run; the message says which.
    """
    path = Path(path)
    with open(path, "rb") as f:
        head = f.read(8)
    if not head:
        raise CheckpointError(f"{path} is not {what}: the file is empty")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:
        message = str(err)
        named = re.search(r"GLOBAL (\S+)", message)
        if isinstance(err, pickle.UnpicklingError) and named:
            raise CheckpointError(
                f"{path} is not {what}: loading it would run code (it names {named.group(1)}), so it was not "
                f"loaded; {what} holds only {_PLAIN}"
            ) from None
        if head.startswith(b"PK\x03\x04"):
            if not zipfile.is_zipfile(path):
                found = "a truncated or corrupt torch file (its zip archive is incomplete)"
            else:
                with zipfile.ZipFile(path) as archive:
                    names = archive.namelist()
                if not any(n.endswith("/data.pkl") for n in names):
                    found = "a zip archive that is not a torch file"
                else:
                    found = f"a corrupt torch file ({message.splitlines()[0] if message else type(err).__name__})"
        else:
            found = f"not a torch file (it starts with {head!r})"
        raise CheckpointError(f"{path} is not {what}: {found}") from None


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any] | None:
    """The checkpoint at ``path`` (a dict, loaded without running code), or ``None`` when there is none yet.

    Raises:
        CheckpointError: ``path`` exists but is not a checkpoint written by :func:`atomic_save`
            (see :func:`safe_load`), or holds something other than a dict.
    """
    path = Path(path)
    if not path.exists():
        return None
    state = safe_load(path, what="a rewardgp checkpoint")
    if not isinstance(state, dict):
        raise CheckpointError(f"{path} is not a rewardgp checkpoint: it holds a {type(state).__name__}, not a dict")
    return state


class RunLogger:
    """TensorBoard logging for one run directory.

    Args:
        run_dir: The run directory; events go to ``run_dir/tb``.
        purge_step: When resuming from a checkpoint taken at this step, events written
            after it by the stopped run are discarded, so curves do not double back.
    """

    def __init__(self, run_dir: str | os.PathLike, *, purge_step: int | None = None) -> None:
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.writer = SummaryWriter(log_dir=str(self.run_dir / "tb"), purge_step=purge_step)

    def scalars(self, values: Mapping[str, float | torch.Tensor], step: int) -> None:
        """Log each ``tag: value`` at ``step`` (non-finite values are skipped)."""
        for tag, value in values.items():
            value = float(value)
            if math.isfinite(value):
                self.writer.add_scalar(tag, value, step)

    def figure(self, tag: str, figure: Any, step: int) -> None:
        """Log a matplotlib figure (and close it)."""
        self.writer.add_figure(tag, figure, step, close=True)

    def text(self, tag: str, text: str, step: int = 0) -> None:
        """Log markdown text."""
        self.writer.add_text(tag, text, step)

    def hparams(self, hparams: Mapping[str, Any], metrics: Mapping[str, float]) -> None:
        """Log the run's configuration and final metrics to TensorBoard's HParams tab."""
        flat = {k: (v if isinstance(v, int | float | str | bool) else str(v)) for k, v in hparams.items()}
        clean = {k: float(v) for k, v in metrics.items() if v is not None and math.isfinite(float(v))}
        self.writer.add_hparams(flat, clean, run_name="hparams")

    def flush(self) -> None:
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()

    def __enter__(self) -> RunLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
