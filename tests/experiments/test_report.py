"""Tests for rewardgp/experiments/report.py and the ``trainers.report`` command.

Run directories are synthesised (three acquisitions x three seeds, known returns and
histories); every mean, standard error and curve is recomputed here the plain way.
"""

from __future__ import annotations

import csv
import json
import math
import os
import statistics
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from matplotlib.collections import PolyCollection

from rewardgp.experiments.report import find_runs, group_runs, plot_curves, summarize

ROOT = Path(__file__).resolve().parents[2]
ACQUISITIONS = ("ei", "pi", "ucb")
SEEDS = (0, 1, 2)
ITERATIONS = 4
BASE = {"ei": -9.0, "pi": -10.0, "ucb": -8.0}
INITIAL = -12.0
ORACLE = [-10.0, -8.0, -7.0, -6.0]  # the oracle's return after each update, every seed
IRL_METRICS = ("evd_train", "evd_transfer", "fit_seconds")


def final_return(acquisition: str, seed: int) -> float:
    return BASE[acquisition] + 0.5 * seed**2


def learner_rows(acquisition: str, seed: int) -> list[dict]:
    """Returns rising to the final one; rating counts that differ per seed (2 + 3 per update, + seed)."""
    final = final_return(acquisition, seed)
    rows = []
    for i in range(ITERATIONS):
        fraction = (i + 1) / ITERATIONS
        rows.append(
            {
                "iteration": i,
                "queries": 2 + 3 * i + seed * i,
                "true_return": INITIAL + fraction * (final - INITIAL),
                "predicted_return": 0.0,
            }
        )
    return rows


def write_run(directory: Path, summary: dict, history: dict | None = None) -> None:
    directory.mkdir(parents=True)
    (directory / "summary.json").write_text(json.dumps(summary))
    if history is not None:
        (directory / "history.json").write_text(json.dumps(history))


def active_summary(acquisition: str, seed: int) -> dict:
    final = final_return(acquisition, seed)
    rows = learner_rows(acquisition, seed)
    return {
        "acquisition": acquisition,
        "threshold": 1.5,
        "seed": seed,
        "iterations": ITERATIONS,
        "queries": rows[-1]["queries"],
        "ratings": rows[-1]["queries"],
        "initial_true_return": INITIAL,
        "true_return": final,
        "oracle_true_return": ORACLE[-1],
        "gap_closed": (final - INITIAL) / (ORACLE[-1] - INITIAL),
        # Only seed 2 of ucb and ei closed 95 % of the gap.
        "ratings_to_95": 10 + seed if seed == 2 and acquisition != "pi" else None,
        "candidates": "current",
        "top_k": 1,
        "config": {"acquisition": acquisition, "threshold": 1.5, "epsilon": 0.5, "eval_rollouts": 10},
    }


@pytest.fixture
def sweep(tmp_path: Path) -> Path:
    """``tmp_path/sweep``: 3 acquisitions x 3 seeds, each with an oracle, as a Hydra sweep lays them out."""
    root = tmp_path / "sweep"
    for acquisition in ACQUISITIONS:
        for seed in SEEDS:
            run = root / f"via_point_{acquisition}_l1.5_s{seed}"
            oracle = [{"iteration": i, "queries": 0, "true_return": r} for i, r in enumerate(ORACLE)]
            write_run(
                run,
                active_summary(acquisition, seed),
                {"learner": learner_rows(acquisition, seed), "oracle": oracle},
            )
            # An oracle directory is part of its run: a summary there must not count as a run.
            write_run(run / "oracle", {"acquisition": "oracle", "true_return": 0.0, "initial_true_return": 0.0})
    return root


def se(values: list[float]) -> float:
    return statistics.stdev(values) / math.sqrt(len(values))


def test_find_runs_walks_the_tree_skips_oracles_and_reads_histories(sweep: Path) -> None:
    records = find_runs([sweep, sweep / "via_point_ei_l1.5_s0"])  # the second is already under the first
    assert len(records) == 9
    assert all(r.path.name != "oracle" for r in records)
    assert all(r.history is not None and len(r.history["learner"]) == ITERATIONS for r in records)
    assert [r.path for r in records] == sorted(r.path for r in records)
    only = find_runs([sweep / "via_point_pi_l1.5_s1" / "summary.json"])
    assert [r.summary["seed"] for r in only] == [1]


def test_find_runs_refuses_a_missing_path(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="not a directory"):
        find_runs([tmp_path / "nothing"])
    assert find_runs([tmp_path]) == []


def test_the_setting_is_what_varies_and_never_the_seed(sweep: Path) -> None:
    groups = group_runs(find_runs([sweep]))
    assert [dict(g.setting) for g in groups] == [{"acquisition": a} for a in ACQUISITIONS]
    for group in groups:
        assert sorted(r.summary["seed"] for r in group.runs) == list(SEEDS)
        assert {r.summary["acquisition"] for r in group.runs} == {group.setting["acquisition"]}
    by_two = group_runs(find_runs([sweep]), by=["threshold", "acquisition"])
    assert [tuple(g.setting.items()) for g in by_two] == [
        (("threshold", 1.5), ("acquisition", a)) for a in ACQUISITIONS
    ]
    with pytest.raises(ValueError, match="unknown setting key 'colour'; the runs have: acquisition, candidates"):
        group_runs(find_runs([sweep]), by=["colour"])


def test_a_key_from_the_config_or_the_trainer_makes_a_setting(tmp_path: Path) -> None:
    for seed in SEEDS:
        for epsilon in (0.5, 1.0):
            summary = active_summary("ucb", seed)
            summary["config"]["epsilon"] = epsilon
            write_run(tmp_path / f"e{epsilon}_s{seed}", summary)
    assert [dict(g.setting) for g in group_runs(find_runs([tmp_path]))] == [{"epsilon": 0.5}, {"epsilon": 1.0}]
    # The task is only in Hydra's copy of the trainer's configuration.
    for task in ("grasp", "via_point"):
        run = tmp_path / "tasks" / task
        write_run(run, active_summary("ucb", 0))
        (run / ".hydra").mkdir()
        (run / ".hydra" / "config.yaml").write_text(f"task: {task}\nseed: 0\nrun_dir: runs/{task}\n")
    groups = group_runs(find_runs([tmp_path / "tasks"]))
    assert [dict(g.setting) for g in groups] == [{"task": "grasp"}, {"task": "via_point"}]


def test_means_and_standard_errors_per_setting(sweep: Path) -> None:
    report = summarize(find_runs([sweep]))
    assert report.protocol == "active"
    assert report.settings == ("acquisition",)
    assert report.metrics == (
        "true_return",
        "gap_closed",
        "ratings_to_95",
        "queries",
        "initial_true_return",
        "oracle_true_return",
    )
    assert [row.setting for row in report.rows] == [(a,) for a in ACQUISITIONS]
    for row in report.rows:
        (acquisition,) = row.setting
        summaries = [active_summary(acquisition, s) for s in SEEDS]
        assert row.n == 3
        for metric in ("true_return", "gap_closed", "queries"):
            values = [s[metric] for s in summaries]
            assert row.stats[metric].mean == pytest.approx(statistics.mean(values))
            assert row.stats[metric].se == pytest.approx(se(values))
            assert row.stats[metric].count == 3
        # The same initial and oracle return in every run: no spread.
        assert row.stats["initial_true_return"].se == 0.0
        # None is left out: one value (seed 2) or none, and no standard error of one value.
        ratings = row.stats["ratings_to_95"]
        if acquisition == "pi":
            assert ratings.count == 0 and math.isnan(ratings.mean)
        else:
            assert (ratings.count, ratings.mean) == (1, 12.0) and math.isnan(ratings.se)


def test_a_single_run_has_no_standard_error(sweep: Path) -> None:
    report = summarize(find_runs([sweep / "via_point_ucb_l1.5_s1"]), metrics=["true_return"])
    (row,) = report.rows
    assert report.settings == () and row.n == 1
    assert row.stats["true_return"].mean == final_return("ucb", 1)
    assert math.isnan(row.stats["true_return"].se)
    assert report.to_markdown().splitlines()[2] == f"| 1 | {final_return('ucb', 1):.4g} |"
    with pytest.raises(ValueError, match="unknown metric 'reward'; the summaries' numbers are: .*gap_closed"):
        summarize(find_runs([sweep]), metrics=["reward"])


def test_markdown_table(sweep: Path) -> None:
    lines = summarize(find_runs([sweep]), metrics=["true_return", "ratings_to_95"]).to_markdown().splitlines()
    assert lines[0] == "| acquisition | n | true_return | ratings_to_95 |"
    assert lines[1] == "|---|---|---|---|"
    assert len(lines) == 2 + len(ACQUISITIONS)
    for line, acquisition in zip(lines[2:], ACQUISITIONS, strict=True):
        values = [final_return(acquisition, s) for s in SEEDS]
        ratings = "- (0/3)" if acquisition == "pi" else "12 (1/3)"
        assert line == f"| {acquisition} | 3 | {statistics.mean(values):.4g} ± {se(values):.4g} | {ratings} |"


def test_csv_holds_full_precision(sweep: Path, tmp_path: Path) -> None:
    path = summarize(find_runs([sweep]), metrics=["gap_closed", "ratings_to_95"]).to_csv(tmp_path / "out" / "t.csv")
    with path.open() as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == [
        "acquisition",
        "n",
        "gap_closed_mean",
        "gap_closed_se",
        "gap_closed_count",
        "ratings_to_95_mean",
        "ratings_to_95_se",
        "ratings_to_95_count",
    ]
    assert [r["acquisition"] for r in rows] == list(ACQUISITIONS)
    for row in rows:
        values = [active_summary(row["acquisition"], s)["gap_closed"] for s in SEEDS]
        assert row["n"] == "3"
        assert float(row["gap_closed_mean"]) == pytest.approx(statistics.mean(values), rel=1e-15)
        assert float(row["gap_closed_se"]) == pytest.approx(se(values), rel=1e-12)
        assert row["ratings_to_95_se"] == ""  # undefined: an empty cell
    assert (rows[1]["ratings_to_95_mean"], rows[1]["ratings_to_95_count"]) == ("", "0")


def step_return(rows: list[dict], x: float) -> float:
    """The return after the last update with at most ``x`` ratings (the initial one before any)."""
    value = INITIAL
    for row in rows:
        if row["queries"] <= x:
            value = row["true_return"]
    return value


def test_figure_has_a_line_and_a_band_per_setting_and_the_oracle_once(sweep: Path) -> None:
    fig = plot_curves(find_runs([sweep]))
    by_iteration, by_rating = fig.axes
    for ax in (by_iteration, by_rating):
        solid = [line for line in ax.get_lines() if line.get_linestyle() == "-"]
        assert [line.get_label() for line in solid] == [f"acquisition={a}" for a in ACQUISITIONS]
        bands = [c for c in ax.collections if isinstance(c, PolyCollection)]
        assert len(bands) == len(ACQUISITIONS)
        dashed = [line for line in ax.get_lines() if line.get_linestyle() == "--"]
        assert len(dashed) == 1  # the settings share their oracle

    for line, acquisition in zip(by_iteration.get_lines(), ACQUISITIONS, strict=False):
        curves = [[INITIAL] + [r["true_return"] for r in learner_rows(acquisition, s)] for s in SEEDS]
        np.testing.assert_array_equal(line.get_xdata(), np.arange(ITERATIONS + 1))
        np.testing.assert_allclose(line.get_ydata(), np.mean(curves, axis=0))
    oracle = next(line for line in by_iteration.get_lines() if line.get_linestyle() == "--")
    np.testing.assert_array_equal(oracle.get_xdata(), np.arange(1, ITERATIONS + 1))
    np.testing.assert_allclose(oracle.get_ydata(), ORACLE)

    # On the ratings axis: up to the smallest final count (seed 0's 11), at every count any seed reached.
    for line, band, acquisition in zip(by_rating.get_lines(), by_rating.collections, ACQUISITIONS, strict=False):
        histories = [learner_rows(acquisition, s) for s in SEEDS]
        grid = sorted({0} | {r["queries"] for rows in histories for r in rows if r["queries"] <= 11})
        np.testing.assert_array_equal(line.get_xdata(), grid)
        values = [[step_return(rows, x) for x in grid] for rows in histories]
        mean = [statistics.mean(column) for column in zip(*values, strict=True)]
        np.testing.assert_allclose(line.get_ydata(), mean)
        upper = max(m + se(list(column)) for m, column in zip(mean, zip(*values, strict=True), strict=True))
        assert band.get_paths()[0].vertices[:, 1].max() == pytest.approx(upper)


def irl_summary(method: str, seed: int) -> dict:
    return {
        "method": method,
        "env": "objectworld",
        "size": 16,
        "demos": 8,
        "seed": seed,
        "evd_train": (1.0 if method == "gpirl" else 3.0) + seed,
        "evd_transfer": 2.0 * seed,
        "evd_transfer_each": [2.0 * seed],
        "fit_seconds": 0.1 * seed,
        "states": 256,
        "config": {"method": method, "env": "objectworld", "seed": seed, "transfers": 1},
    }


def test_irl_runs_are_tabled_and_drawn_as_bars(tmp_path: Path) -> None:
    for method in ("gpirl", "maxent"):
        for seed in SEEDS:
            write_run(tmp_path / f"{method}_s{seed}", irl_summary(method, seed))
    records = find_runs([tmp_path])
    report = summarize(records)
    assert (report.protocol, report.settings, report.metrics) == ("irl", ("method",), IRL_METRICS)
    gpirl = report.rows[0]
    assert gpirl.setting == ("gpirl",)
    assert gpirl.stats["evd_train"].mean == pytest.approx(2.0)
    assert gpirl.stats["evd_train"].se == pytest.approx(se([1.0, 2.0, 3.0]))
    fig = plot_curves(records)
    assert [ax.get_title() for ax in fig.axes] == ["evd_train", "evd_transfer"]
    heights = [bar.get_height() for bar in fig.axes[0].patches]
    assert heights == pytest.approx([2.0, 4.0])


def test_ioc_runs_report_reward_losses_and_their_optimiser_iterations_are_no_setting(tmp_path: Path) -> None:
    for reward in ("gp", "linear"):
        for seed in SEEDS:
            summary = {"task": "plane", "reward": reward, "links": None, "demos": 16, "seed": seed}
            summary |= {"reward_loss_train": 0.1 * seed, "reward_loss_test": 0.2 * seed, "fit_seconds": 1.0}
            summary |= {"iterations": 40 + seed, "converged": seed > 0, "state_weights": [1.0, seed]}
            write_run(tmp_path / f"{reward}_s{seed}", summary)
    report = summarize(find_runs([tmp_path]))
    assert (report.protocol, report.settings) == ("ioc", ("reward",))
    assert report.metrics == ("reward_loss_train", "reward_loss_test", "fit_seconds")
    assert report.rows[1].stats["reward_loss_test"].mean == pytest.approx(0.2)
    assert report.rows[1].stats["reward_loss_test"].se == pytest.approx(se([0.0, 0.2, 0.4]))


def test_runs_of_two_protocols_are_refused(sweep: Path) -> None:
    write_run(sweep / "irl", irl_summary("maxent", 0))
    with pytest.raises(ValueError, match=r"runs of several protocols: active \(9\), irl \(1\)"):
        summarize(find_runs([sweep]))


def report_command(*args: str | Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "trainers.report", *map(str, args)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"},
        timeout=120,
    )


def test_command_prints_the_table_and_writes_three_files(sweep: Path) -> None:
    done = report_command(sweep, "--by", "acquisition")
    assert done.returncode == 0, done.stderr
    table = (sweep / "report.md").read_text()
    assert table == summarize(find_runs([sweep]), by=["acquisition"]).to_markdown()
    assert done.stdout.startswith(table)
    with (sweep / "report.csv").open() as f:
        assert [r["acquisition"] for r in csv.DictReader(f)] == list(ACQUISITIONS)
    assert (sweep / "report.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_command_errors_are_one_line_with_status_2(sweep: Path, tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    done = report_command(empty)
    assert (done.returncode, done.stdout) == (2, "")
    assert done.stderr == f"trainers.report: error: no summary.json found under {empty}\n"
    done = report_command(sweep, "--by", "colour", "--out", tmp_path / "r")
    assert done.returncode == 2
    assert done.stderr.startswith("trainers.report: error: unknown setting key 'colour'")
    assert done.stderr.count("\n") == 1
    assert not (tmp_path / "r.md").exists()


def test_runs_of_several_feedback_kinds_are_compared_by_feedback_with_their_effort(tmp_path: Path) -> None:
    """Summaries with ``feedback`` (a setting) and questions by kind (results, not settings): the
    report groups by feedback and shows the effort and the questions until 90 % of the gap."""
    root = tmp_path / "kinds"
    for feedback, costs in (("ratings", (1.0, 0.0)), ("comparisons", (0.0, 0.5)), ("mixed", (0.5, 0.25))):
        for seed in SEEDS:
            summary = active_summary("ucb", seed)
            ratings, comparisons = 4 + seed, 6 + 2 * seed
            summary.update(
                feedback=feedback,
                likelihood="bounded",
                rating_queries=ratings,
                comparison_queries=comparisons,
                effort=costs[0] * ratings + costs[1] * comparisons,
                queries_to_90=3 + seed,
                config={**summary["config"], "feedback": feedback},
            )
            write_run(root / f"{feedback}_s{seed}", summary)
    report = summarize(find_runs([root]))
    assert report.settings == ("feedback",)
    assert [row.setting for row in report.rows] == [("comparisons",), ("mixed",), ("ratings",)]
    assert {"effort", "queries_to_90"} <= set(report.metrics)
    for row in report.rows:
        costs = {"ratings": (1.0, 0.0), "comparisons": (0.0, 0.5), "mixed": (0.5, 0.25)}[row.setting[0]]
        want = [costs[0] * (4 + s) + costs[1] * (6 + 2 * s) for s in SEEDS]
        assert row.stats["effort"].mean == pytest.approx(sum(want) / len(want))
        assert row.stats["queries_to_90"].mean == pytest.approx(3 + sum(SEEDS) / len(SEEDS))
    assert report.to_markdown().splitlines()[0].startswith("| feedback | n | true_return |")
