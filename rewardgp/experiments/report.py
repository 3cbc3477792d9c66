"""Reports over many runs: one table and one figure for a sweep (or any run directories).

A run directory is anything holding a ``summary.json`` (written by ``trainers.active_reward``,
``trainers.irl`` or ``trainers.ioc``), with an active run's ``history.json`` beside it and the
trainer's full configuration in ``.hydra/config.yaml`` where Hydra wrote one. Runs are grouped
into settings (the configuration values that differ between them, or the keys asked for), and
each setting gets the mean and standard error over its runs (its seeds) of each metric::

    records = find_runs(["runs/active_reward"])
    report = summarize(records)
    print(report.to_markdown())
    report.to_csv("runs/active_reward/report.csv")
    plot_curves(records).savefig("runs/active_reward/report.png")

``python -m trainers.report PATH ...`` does the same from the command line.
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

SUMMARY = "summary.json"
HISTORY = "history.json"
TRAINER_CONFIG = Path(".hydra") / "config.yaml"

# Never part of a setting: the seed is what a setting averages over; the rest is bookkeeping
# that does not change a run's result (and keys ending in ``_seconds`` are timings).
BOOKKEEPING = frozenset(
    {"seed", "run_dir", "resume", "progress", "threads", "plot_every", "host", "port", "allow_remote", "token"}
)


@dataclass(frozen=True)
class Protocol:
    """What a report knows of one experiment protocol's ``summary.json``.

    Attributes:
        name: ``active``, ``irl`` or ``ioc``.
        markers: Keys whose presence identifies the protocol's summaries.
        metrics: The metrics a report shows by default, in order.
        outcomes: Keys that are results of a run, not settings (besides the metrics).
        bars: The metrics a figure shows as bars where runs have no history.
    """

    name: str
    markers: frozenset[str]
    metrics: tuple[str, ...]
    outcomes: frozenset[str]
    bars: tuple[str, ...]


ACTIVE = Protocol(
    name="active",
    markers=frozenset({"acquisition", "true_return", "initial_true_return"}),
    metrics=(
        "true_return",
        "gap_closed",
        "ratings_to_95",
        "queries_to_90",
        "queries",
        "effort",
        "initial_true_return",
        "oracle_true_return",
    ),
    # Results, not settings (``feedback`` and ``likelihood`` are settings: a sweep over them groups by them).
    outcomes=frozenset({"ratings", "rating_queries", "comparison_queries"}),
    bars=("true_return", "gap_closed"),
)
IRL = Protocol(
    name="irl",
    markers=frozenset({"method", "evd_train"}),
    metrics=("evd_train", "evd_transfer", "fit_seconds"),
    outcomes=frozenset({"evd_transfer_each", "objective", "states", "features", "reward_rows"}),
    bars=("evd_train", "evd_transfer"),
)
IOC = Protocol(
    name="ioc",
    markers=frozenset({"reward_loss_train", "reward_loss_test"}),
    metrics=(
        "reward_loss_train",
        "reward_loss_test",
        "relative_loss_train",
        "relative_loss_test",
        "log_likelihood",
        "fit_seconds",
    ),
    outcomes=frozenset(
        {
            "optimal_true_return_train",
            "optimal_true_return_test",
            "scale",
            "theta_r",
            "iterations",  # the optimiser's, not the protocol's
            "rounds",
            "converged",
            "state_weights",
            "control_weights",
            "lengthscale",
            "outputscale",
            "behaviour",
        }
    ),
    bars=("reward_loss_train", "reward_loss_test"),
)
PROTOCOLS = (ACTIVE, IRL, IOC)


@dataclass(frozen=True)
class RunRecord:
    """One run directory as read back.

    Attributes:
        path: The run directory.
        summary: ``summary.json``.
        history: ``history.json`` (``{"learner": [row, ...], "oracle": [row, ...] or None}``), or
            ``None`` where there is none (IRL and IOC runs).
        trainer_config: The trainer's full configuration (``.hydra/config.yaml``), or ``None``
            for a run not started through Hydra. It holds settings the summary does not record
            (an active run's task, for one).
    """

    path: Path
    summary: Mapping[str, Any]
    history: Mapping[str, Any] | None = None
    trainer_config: Mapping[str, Any] | None = None

    @property
    def protocol(self) -> Protocol:
        """The protocol whose summary this is (recognised by its keys)."""
        for protocol in PROTOCOLS:
            if protocol.markers <= self.summary.keys():
                return protocol
        raise ValueError(f"{self.path / SUMMARY} is not the summary of an active, irl or ioc run")

    def settings(self) -> dict[str, Any]:
        """Every key that may set this run apart from others: the summary's, its ``config``'s,
        then the trainer's (the first source holding a key gives its value)."""
        protocol = self.protocol
        out: dict[str, Any] = {}
        for source in (self.summary, self.summary.get("config") or {}, self.trainer_config or {}):
            for key, value in source.items():
                if key in out or key in BOOKKEEPING or key.endswith("_seconds") or isinstance(value, dict):
                    continue
                if key in protocol.outcomes or key in protocol.metrics:
                    continue
                out[key] = _hashable(value)
        return out


@dataclass(frozen=True)
class Group:
    """The runs of one setting.

    Attributes:
        setting: The setting's key -> value (``None`` where a run lacks the key), in the
            report's column order.
        runs: Its runs (one per seed, usually), in path order.
    """

    setting: Mapping[str, Any]
    runs: tuple[RunRecord, ...]

    @property
    def label(self) -> str:
        """``key=value, ...``, or ``all runs`` for the only setting there is."""
        return ", ".join(f"{k}={_text(v)}" for k, v in self.setting.items()) or "all runs"


@dataclass(frozen=True)
class MetricStats:
    """One metric over the runs of one setting.

    Attributes:
        mean: The mean over the runs that have a value (``nan`` where none has).
        se: The standard error of that mean: sample standard deviation / sqrt(count)
            (``nan`` for fewer than two values).
        count: How many runs have a value (``None`` and non-finite values are left out).
    """

    mean: float
    se: float
    count: int


@dataclass(frozen=True)
class ReportRow:
    """One setting's line of the table.

    Attributes:
        setting: The setting's values, one per :attr:`Report.settings` key.
        n: Runs (seeds) in the setting.
        stats: Metric name -> its statistics.
    """

    setting: tuple[Any, ...]
    n: int
    stats: Mapping[str, MetricStats]


@dataclass(frozen=True)
class Report:
    """The table of a sweep: per setting, the number of runs and each metric's mean and
    standard error.

    Attributes:
        protocol: ``active``, ``irl`` or ``ioc``.
        settings: The keys that make a setting (the table's first columns).
        metrics: The metrics, in column order.
        rows: One per setting, sorted by the settings' values.
    """

    protocol: str
    settings: tuple[str, ...]
    metrics: tuple[str, ...]
    rows: tuple[ReportRow, ...]

    def to_markdown(self) -> str:
        """A markdown table: ``mean ± se`` per metric, with ``(count/n)`` appended where some
        runs of a setting have no value (an active run that never closed 95 % of the gap has
        no ``ratings_to_95``)."""
        header = [*self.settings, "n", *self.metrics]
        lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
        for row in self.rows:
            cells = [_text(v) for v in row.setting] + [str(row.n)]
            for metric in self.metrics:
                s = row.stats[metric]
                cell = "-" if s.count == 0 else _number(s.mean)
                if s.count and math.isfinite(s.se):
                    cell += f" ± {_number(s.se)}"
                if s.count < row.n:
                    cell = f"{cell} ({s.count}/{row.n})"
                cells.append(cell)
            lines.append("| " + " | ".join(cells) + " |")
        return "\n".join(lines) + "\n"

    def to_csv(self, path: str | os.PathLike) -> Path:
        """Write the table as CSV: the setting's columns, ``n``, then ``METRIC_mean``,
        ``METRIC_se`` and ``METRIC_count`` per metric (an undefined value is an empty cell).

        Returns:
            The path written.
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        header = [*self.settings, "n"] + [f"{m}_{part}" for m in self.metrics for part in ("mean", "se", "count")]
        with path.open("w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(header)
            for row in self.rows:
                cells: list[Any] = [_csv_value(v) for v in row.setting] + [row.n]
                for metric in self.metrics:
                    s = row.stats[metric]
                    cells += [_csv_number(s.mean), _csv_number(s.se), s.count]
                writer.writerow(cells)
        return path


def find_runs(paths: Iterable[str | os.PathLike]) -> list[RunRecord]:
    """Every run directory under ``paths`` (each searched recursively), in path order.

    A run's own ``oracle/`` subdirectory (the oracle of an active run) is not searched; a
    run found through two of the paths is returned once.

    Args:
        paths: Directories, or ``summary.json`` files (that run alone).

    Returns:
        The runs found; empty where there are none.

    Raises:
        ValueError: A path is neither a directory nor a ``summary.json``; a summary or
            history is not valid JSON.
    """
    found: dict[Path, RunRecord] = {}
    for given in paths:
        root = Path(given)
        if root.is_file() and root.name == SUMMARY:
            found.setdefault(root.parent.resolve(), _read_run(root.parent))
            continue
        if not root.is_dir():
            raise ValueError(f"not a directory or a {SUMMARY}: {root}")
        for directory, subdirs, files in os.walk(root):
            here = Path(directory)
            if SUMMARY in files:
                subdirs[:] = [d for d in subdirs if d != "oracle"]
                key = here.resolve()
                if key not in found:
                    found[key] = _read_run(here)
            subdirs.sort()
    return sorted(found.values(), key=lambda r: str(r.path))


def group_runs(records: Sequence[RunRecord], *, by: Sequence[str] | None = None) -> list[Group]:
    """The runs grouped into settings.

    Args:
        records: Runs of one protocol.
        by: The keys that make a setting; by default every key whose value differs between
            the runs (from the summaries, their ``config`` and the trainers' configurations;
            never the seed, the run directory, timings or results).

    Returns:
        One group per setting, sorted by the setting's values.

    Raises:
        ValueError: No runs; runs of several protocols; a key of ``by`` no run has.
    """
    protocol_of(records)
    settings = [r.settings() for r in records]
    known = list(dict.fromkeys(k for s in settings for k in s))
    if by is None:
        # A key some runs lack (a benchmark's run has no trainer configuration) does not by
        # itself make a setting; it does where the runs that have it disagree.
        keys = [k for k in known if len({_order_key(s[k]) for s in settings if k in s}) > 1]
    else:
        unknown = [k for k in by if k not in known]
        if unknown:
            raise ValueError(
                f"unknown setting key {unknown[0]!r}; the runs have: {', '.join(sorted(known)) or 'no settings'}"
            )
        keys = list(dict.fromkeys(by))
    groups: dict[tuple[Any, ...], list[RunRecord]] = {}
    for record, setting in zip(records, settings, strict=True):
        groups.setdefault(tuple(setting.get(k) for k in keys), []).append(record)
    return [
        Group(setting=dict(zip(keys, values, strict=True)), runs=tuple(groups[values]))
        for values in sorted(groups, key=lambda values: tuple(_order_key(v) for v in values))
    ]


def summarize(
    records: Sequence[RunRecord], *, by: Sequence[str] | None = None, metrics: Sequence[str] | None = None
) -> Report:
    """The table of ``records``: per setting (see :func:`group_runs`), the number of runs and
    each metric's mean and standard error over them.

    Args:
        records: Runs of one protocol.
        by: The keys that make a setting (default: those that vary).
        metrics: Summary keys to report (default: the protocol's, e.g. an active run's
            ``true_return``, ``gap_closed``, ``ratings_to_95``, ``queries``, the initial and the
            oracle's return).

    Returns:
        The report.

    Raises:
        ValueError: As :func:`group_runs`; a metric no run has, or one that is not a number.
    """
    protocol = protocol_of(records)
    if metrics is None:
        metrics = [m for m in protocol.metrics if any(m in r.summary for r in records)]
    else:
        missing = [m for m in metrics if not any(m in r.summary for r in records)]
        if missing:
            numeric = sorted(k for r in records for k, v in r.summary.items() if _is_number(v))
            raise ValueError(
                f"unknown metric {missing[0]!r}; the summaries' numbers are: {', '.join(dict.fromkeys(numeric))}"
            )
    groups = group_runs(records, by=by)
    keys = tuple(groups[0].setting)
    rows = []
    for group in groups:
        stats = {m: _stats([_metric(r, m) for r in group.runs]) for m in metrics}
        rows.append(ReportRow(setting=tuple(group.setting.values()), n=len(group.runs), stats=stats))
    return Report(protocol=protocol.name, settings=keys, metrics=tuple(metrics), rows=tuple(rows))


def plot_curves(records: Sequence[RunRecord], *, by: Sequence[str] | None = None) -> Figure:
    """The figure of a sweep.

    For active runs with histories, two panels: the true return against policy updates
    (from the initial policy) and against ratings asked, per setting the mean over its runs with a band of ± one standard
    error, and the oracle's mean dashed where the runs had one (once where settings share
    it; on the ratings axis, which the oracle asks none of, its final return). On the ratings axis each
    run is a step function (its return after the last iteration whose rating count is <= x,
    the initial return before its first), evaluated on the union of its setting's rating
    counts up to the smallest final count of the setting, where every run still has a value.

    For runs without histories (IRL, IOC), one bar chart per main metric (the protocol's
    :attr:`Protocol.bars`): per setting the mean with a ± one standard error bar.

    Args:
        records: Runs of one protocol.
        by: The keys that make a setting (default: those that vary).

    Returns:
        A matplotlib figure (not registered with pyplot: save it with ``savefig``).
    """
    from matplotlib.figure import Figure

    protocol = protocol_of(records)
    groups = group_runs(records, by=by)
    if protocol is ACTIVE and any(r.history for r in records):
        fig = Figure(figsize=(11, 4.2), layout="constrained")
        by_iteration, by_rating = fig.subplots(1, 2, sharey=True)
        _plot_active(by_iteration, by_rating, groups)
        return fig
    report = summarize(records, by=by, metrics=[m for m in protocol.bars if any(m in r.summary for r in records)])
    fig = Figure(figsize=(max(4.0, 1.2 + 0.9 * len(groups)) * len(report.metrics), 4.2), layout="constrained")
    axes = fig.subplots(1, len(report.metrics), squeeze=False)[0]
    labels = [g.label for g in groups]
    for ax, metric in zip(axes, report.metrics, strict=True):
        means = [row.stats[metric].mean for row in report.rows]
        errors = [0.0 if math.isnan(row.stats[metric].se) else row.stats[metric].se for row in report.rows]
        ax.bar(range(len(groups)), means, yerr=errors, capsize=3, color=[f"C{i}" for i in range(len(groups))])
        ax.set_xticks(range(len(groups)), labels, rotation=30, ha="right", fontsize=8)
        ax.set_title(metric)
        ax.set_ylabel("mean ± se over seeds")
    return fig


def protocol_of(records: Sequence[RunRecord]) -> Protocol:
    """The one protocol of ``records``.

    Raises:
        ValueError: No runs, or runs of several protocols (report them separately).
    """
    if not records:
        raise ValueError("no runs to report")
    counts: dict[str, int] = {}
    for record in records:
        counts[record.protocol.name] = counts.get(record.protocol.name, 0) + 1
    if len(counts) > 1:
        mixed = ", ".join(f"{name} ({n})" for name, n in sorted(counts.items()))
        raise ValueError(f"runs of several protocols: {mixed}; report each on its own")
    return records[0].protocol


def _plot_active(by_iteration: Axes, by_rating: Axes, groups: Sequence[Group]) -> None:
    from matplotlib.ticker import MaxNLocator

    oracles: list[tuple[str, np.ndarray, np.ndarray]] = []
    for index, group in enumerate(groups):
        colour = f"C{index % 10}"
        learner = [_learner_curve(r) for r in group.runs if r.history]
        if not learner:
            continue
        x, mean, se = _mean_on_iterations(learner)
        _line_with_band(by_iteration, x, mean, se, colour=colour, label=group.label)
        grid, mean, se = _mean_on_ratings(learner)
        _line_with_band(by_rating, grid, mean, se, colour=colour, label=group.label, step=True)
        oracle = [_oracle_curve(r) for r in group.runs if r.history and r.history.get("oracle")]
        if oracle:
            ox, omean, _ = _mean_on_iterations(oracle)
            oracles.append((group.label, ox, omean))
    # Settings that differ only in how they ask share one oracle: draw it once.
    distinct: list[tuple[str, np.ndarray, np.ndarray]] = []
    for label, x, mean in oracles:
        if not any(np.array_equal(x, dx) and np.array_equal(mean, dm) for _, dx, dm in distinct):
            distinct.append((label, x, mean))
    for label, x, mean in distinct:
        colour = "0.3" if len(distinct) == 1 else next(f"C{i % 10}" for i, g in enumerate(groups) if g.label == label)
        name = "oracle" if len(distinct) == 1 else f"oracle ({label})"
        by_iteration.plot(x, mean, ls="--", color=colour, lw=1.2, label=name)
        by_rating.axhline(mean[-1], ls="--", color=colour, lw=1.0)
    by_iteration.set_title("true return by policy update")
    by_iteration.set_xlabel("policy updates (0: the initial policy)")
    by_iteration.set_ylabel("true return (mean ± se over seeds)")
    by_rating.set_title("true return by ratings asked" + (" (dashed: oracle's final)" if distinct else ""))
    by_rating.set_xlabel("ratings asked")
    for ax in (by_iteration, by_rating):
        ax.grid(alpha=0.3)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    by_iteration.legend(fontsize=8, loc="lower right")


def _line_with_band(
    ax: Axes, x: np.ndarray, mean: np.ndarray, se: np.ndarray, *, colour: str, label: str, step: bool = False
) -> None:
    ax.plot(x, mean, color=colour, label=label, drawstyle="steps-post" if step else "default")
    if np.isfinite(se).any():
        ax.fill_between(x, mean - se, mean + se, color=colour, alpha=0.2, lw=0, step="post" if step else None)


def _learner_curve(record: RunRecord) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(policy updates, rating counts, true returns), from 0 updates with the initial return.

    A history row's ``iteration`` counts from 0 and its return is measured after that
    update, so the row of iteration ``i`` is the policy after ``i + 1`` updates.
    """
    rows = record.history["learner"]  # type: ignore[index]
    initial = float(record.summary["initial_true_return"])
    return (
        np.array([0] + [int(r["iteration"]) + 1 for r in rows]),
        np.array([0] + [int(r["queries"]) for r in rows]),
        np.array([initial] + [float(r["true_return"]) for r in rows]),
    )


def _oracle_curve(record: RunRecord) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rows = record.history["oracle"]  # type: ignore[index]
    return (
        np.array([int(r["iteration"]) + 1 for r in rows]),
        np.zeros(len(rows), dtype=int),
        np.array([float(r["true_return"]) for r in rows]),
    )


def _mean_on_iterations(curves: Sequence[tuple[np.ndarray, ...]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and standard error over the curves at the iterations they all reached."""
    common = curves[0][0]
    for iterations, *_ in curves[1:]:
        common = np.intersect1d(common, iterations)
    values = np.stack([returns[np.searchsorted(iterations, common)] for iterations, _, returns in curves])
    return common, *_mean_se(values)


def _mean_on_ratings(curves: Sequence[tuple[np.ndarray, ...]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and standard error over the curves as step functions of the rating count."""
    last = min(int(queries[-1]) for _, queries, _ in curves)
    grid = np.unique(np.concatenate([queries[queries <= last] for _, queries, _ in curves]))
    # Row i holds the return after the last iteration with at most grid[j] ratings.
    values = np.stack([returns[np.searchsorted(queries, grid, side="right") - 1] for _, queries, returns in curves])
    return grid, *_mean_se(values)


def _mean_se(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Column means and standard errors of ``runs x points`` (se ``nan`` for one run)."""
    mean = values.mean(axis=0)
    if values.shape[0] < 2:
        return mean, np.full_like(mean, math.nan)
    return mean, values.std(axis=0, ddof=1) / math.sqrt(values.shape[0])


def _stats(values: Sequence[float | None]) -> MetricStats:
    present = np.array([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    if present.size == 0:
        return MetricStats(mean=math.nan, se=math.nan, count=0)
    se = float(present.std(ddof=1) / math.sqrt(present.size)) if present.size > 1 else math.nan
    return MetricStats(mean=float(present.mean()), se=se, count=int(present.size))


def _metric(record: RunRecord, metric: str) -> float | None:
    value = record.summary.get(metric)
    if value is None:
        return None
    if not _is_number(value):
        raise ValueError(f"metric {metric!r} is not a number in {record.path / SUMMARY}: {value!r}")
    return float(value)


def _read_run(directory: Path) -> RunRecord:
    summary = _read_json(directory / SUMMARY)
    history = _read_json(directory / HISTORY) if (directory / HISTORY).is_file() else None
    trainer_config = None
    if (directory / TRAINER_CONFIG).is_file():
        import yaml  # Hydra's own dependency, there wherever Hydra wrote the file

        trainer_config = yaml.safe_load((directory / TRAINER_CONFIG).read_text())
    return RunRecord(path=directory, summary=summary, history=history, trainer_config=trainer_config)


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is not valid JSON: {err}") from None


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, str)


def _hashable(value: Any) -> Any:
    return tuple(_hashable(v) for v in value) if isinstance(value, list | tuple) else value


def _order_key(value: Any) -> tuple[int, Any]:
    """Sorts numbers numerically, then text, then ``None`` (a run without the key)."""
    if value is None:
        return (2, "")
    if _is_number(value) and not isinstance(value, bool):
        return (0, float(value))
    return (1, str(value))


def _text(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, tuple):
        return "[" + ", ".join(_text(v) for v in value) + "]"
    if isinstance(value, float):
        return _number(value)
    return str(value)


def _number(value: float) -> str:
    return f"{value:.4g}"


def _csv_value(value: Any) -> str:
    """A setting's value in full (the markdown table rounds floats)."""
    if value is None:
        return ""
    if isinstance(value, tuple):
        return json.dumps(list(value))
    return str(value)


def _csv_number(value: float) -> str:
    return "" if math.isnan(value) else repr(float(value))
