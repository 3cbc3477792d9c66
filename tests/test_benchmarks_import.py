"""The benchmarks import the library only and share one harness (benchmarks/_common.py)."""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

from rewardgp.active import ActiveConfig

BENCHMARKS = Path(__file__).parents[1] / "benchmarks"
MODULES = sorted(p.stem for p in BENCHMARKS.glob("*.py") if p.stem != "__init__")


def imported_names(path: Path) -> set[str]:
    """Every module a file imports, at the top or inside a function."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module is not None and node.level == 0:
            names.add(node.module)
    return names


@pytest.mark.parametrize("name", MODULES)
def test_benchmark_imports_without_error(name: str) -> None:
    importlib.import_module(f"benchmarks.{name}")


@pytest.mark.parametrize("name", MODULES)
def test_benchmark_imports_only_the_library(name: str) -> None:
    names = imported_names(BENCHMARKS / f"{name}.py")
    assert not {n for n in names if n == "trainers" or n.startswith("trainers.")}
    assert not {n for n in names if n in ("rewardgp.experiment", "rewardgp.irl_experiment")}
    # One harness: benchmarks import _common, not each other.
    assert not {n for n in names if n.startswith("benchmarks.") and n != "benchmarks._common"}


def test_seed_offsets_live_in_the_library() -> None:
    for path in BENCHMARKS.glob("*.py"):
        assert "1_000_003" not in path.read_text(), path.name


def test_machine_info_names_the_cpu_caches_and_load() -> None:
    from benchmarks._common import machine_info, machine_text

    info = machine_info()
    assert {"cpu", "caches", "load_average", "torch_threads"} <= set(info)
    assert isinstance(info["cpu"], str) and info["cpu"]
    assert isinstance(info["caches"], dict)
    assert info["load_average"] is None or len(info["load_average"]) == 3
    text = machine_text(info)
    assert text.startswith("machine: ") and info["cpu"] in text


def test_labels_of_modes_and_acquisitions() -> None:
    from benchmarks._common import label, with_acquisition

    base = ActiveConfig()
    for name in ("ucb", "ei", "random", "all", "oracle"):
        assert label(with_acquisition(base, name)) == name
    assert with_acquisition(base, "random").mode == "random"
    assert with_acquisition(with_acquisition(base, "oracle"), "ei").mode == "active"


def test_one_run_caches_its_run(tmp_path: Path) -> None:
    from benchmarks._common import one_run

    config = ActiveConfig(rollouts_per_iteration=8, eval_rollouts=8)
    kwargs = {"task": "via_point", "config": config, "seed": 0, "iterations": 2, "root": tmp_path, "noise": 0.05}
    first = one_run(**kwargs)
    assert "error" not in first
    assert len(first["history"]) == 2
    assert first["name"] == "ucb" and first["queries"] >= config.initial_ratings
    checkpoint = tmp_path / "via_point" / first["run"] / "seed0" / "checkpoint.pt"
    written = checkpoint.stat().st_mtime_ns

    second = one_run(**kwargs)
    assert checkpoint.stat().st_mtime_ns == written  # read back, no iteration run again
    assert second["history"] == first["history"]
    for key in ("initial", "final", "final_mean_policy", "queries", "run"):
        assert second[key] == first[key]
