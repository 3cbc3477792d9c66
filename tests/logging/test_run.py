"""Checkpoints: plain values only, loaded without running code; atomic writes that leave nothing behind."""

import dataclasses
import errno
import math
import os
import re
import shlex
import zipfile
from collections import OrderedDict, namedtuple
from pathlib import Path

import numpy as np
import pytest
import torch

from rewardgp.logging import CheckpointError, atomic_save, load_checkpoint, write_json
from rewardgp.logging import run as run_module


class Planted:
    """Unpickling this runs a shell command that creates ``marker``."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {shlex.quote(str(self.marker))}",))


def plant(path: Path, marker: Path) -> Path:
    torch.save({"learner": {"iteration": 3, "x": Planted(marker)}, "history": []}, path)
    return path


def test_plain_values_round_trip(tmp_path):
    state = {
        "weights": torch.randn(3, 2, dtype=torch.float64),
        "parameter": torch.nn.Parameter(torch.ones(2)),
        "generator": torch.Generator().manual_seed(3).get_state(),
        "modules": OrderedDict(a=torch.zeros(1)),
        "shape": torch.Size([2, 3]),
        "rows": [{"ret": 1.5, "nan": math.nan, "ok": True, "none": None}, (1, "two")],
        7: "int keys",
    }
    loaded = load_checkpoint(atomic_save(state, tmp_path / "checkpoint.pt"))
    assert loaded.keys() == state.keys()
    for key in ("weights", "parameter", "generator"):
        assert torch.equal(loaded[key], state[key])
    assert torch.equal(loaded["modules"]["a"], state["modules"]["a"])
    assert loaded["shape"] == state["shape"] and loaded[7] == "int keys"
    assert loaded["rows"][1] == (1, "two") and math.isnan(loaded["rows"][0]["nan"])


@dataclasses.dataclass
class Rollouts:
    x: torch.Tensor


Pair = namedtuple("Pair", "a b")


@pytest.mark.parametrize(
    ("state", "where", "kind"),
    [
        ({"learner": {"rollouts": Rollouts(torch.zeros(2))}}, "learner.rollouts", "Rollouts"),
        ({"history": [{"ret": 1.0}, {"ret": np.float64(2.0)}]}, "history[1].ret", "float64"),
        ({"run_dir": Path("runs")}, "run_dir", "PosixPath"),
        ({"model": torch.nn.Linear(2, 1)}, "model", "Linear"),
        ({"skipped": {1, 2}}, "skipped", "set"),
        ({"pair": Pair(1, 2)}, "pair", "Pair"),
        ({"odd key": object()}, "['odd key']", "object"),
        (Rollouts(torch.zeros(1)), "the object", "Rollouts"),
    ],
)
def test_anything_but_plain_values_is_refused_before_writing(tmp_path, state, where, kind):
    with pytest.raises(ValueError, match=rf"{tmp_path}.*: {re.escape(where)} is a \S*{kind}"):
        atomic_save(state, tmp_path / "checkpoint.pt")
    assert list(tmp_path.iterdir()) == []


def test_a_planted_pickle_is_refused_and_never_runs(tmp_path):
    marker = tmp_path / "marker"
    # The plant is real: the unsafe loader runs it.
    torch.load(plant(tmp_path / "control.pt", marker), weights_only=False)
    assert marker.exists()
    marker.unlink()
    path = plant(tmp_path / "checkpoint.pt", marker)
    with pytest.raises(CheckpointError, match=r"checkpoint.pt is not a rewardgp checkpoint: loading it would run code"):
        load_checkpoint(path)
    assert not marker.exists()


def truncated(path: Path) -> None:
    torch.save({"w": torch.zeros(100)}, path)
    path.write_bytes(path.read_bytes()[:300])


def zip_bytes(path: Path) -> None:
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("notes.txt", "hello")


@pytest.mark.parametrize(
    ("write", "found"),
    [
        (lambda p: p.write_bytes(b""), "the file is empty"),
        (
            lambda p: p.write_bytes(b"hello, this is not a checkpoint"),
            r"not a torch file \(it starts with b'hello, t'\)",
        ),
        (truncated, r"a truncated or corrupt torch file"),
        (zip_bytes, "a zip archive that is not a torch file"),
        (lambda p: torch.save([1, 2], p), "it holds a list, not a dict"),
    ],
)
def test_files_that_are_not_checkpoints_get_a_clear_message(tmp_path, write, found):
    path = tmp_path / "checkpoint.pt"
    write(path)
    with pytest.raises(CheckpointError, match=rf"checkpoint.pt is not a rewardgp checkpoint: {found}"):
        load_checkpoint(path)


def test_a_missing_checkpoint_is_none(tmp_path):
    assert load_checkpoint(tmp_path / "checkpoint.pt") is None


def no_space(*args, **kwargs):
    raise OSError(errno.ENOSPC, "No space left on device")


def test_a_failed_save_leaves_the_old_checkpoint_and_no_temporary_file(tmp_path, monkeypatch):
    path = atomic_save({"iteration": 1}, tmp_path / "checkpoint.pt")
    old = path.read_bytes()

    def half_then_full(obj, f):
        f.write(b"PK\x03\x04 half a checkpoint")
        no_space()

    monkeypatch.setattr(run_module.torch, "save", half_then_full)
    with pytest.raises(OSError) as err:
        atomic_save({"iteration": 2}, path)
    assert err.value.errno == errno.ENOSPC
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt"]
    assert path.read_bytes() == old


def test_a_failed_json_write_leaves_the_old_file_and_no_temporary_file(tmp_path, monkeypatch):
    path = write_json(tmp_path / "summary.json", {"a": 1})
    old = path.read_bytes()
    monkeypatch.setattr(run_module.os, "fsync", no_space)
    with pytest.raises(OSError) as err:
        write_json(path, {"a": 2})
    assert err.value.errno == errno.ENOSPC
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]
    assert path.read_bytes() == old
