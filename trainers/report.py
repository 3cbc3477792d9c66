"""One table and one figure from many runs: a sweep's summaries side by side.

    python -m trainers.report runs/active_reward                      # every run under it
    python -m trainers.report runs/sweep_a runs/sweep_b --by acquisition threshold
    python -m trainers.report runs/irl --metrics evd_transfer --out results/irl

Finds every ``summary.json`` under the given paths (an active run's ``oracle/`` aside),
groups the runs into settings (the configuration values that differ between them, or the
``--by`` keys), prints a markdown table of each metric's mean ± standard error over each
setting's runs, and writes ``PREFIX.md``, ``PREFIX.csv`` and ``PREFIX.png`` (active runs:
true return against policy updates and against ratings asked, mean with a ± se band; IRL and
IOC runs: bars of the main metrics). PREFIX defaults to ``report`` in the first path. See
:mod:`rewardgp.experiments.report` for the same from Python.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from rewardgp.experiments.report import find_runs, plot_curves, summarize


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The command line (``--help`` lists it)."""
    parser = argparse.ArgumentParser(
        prog="python -m trainers.report",
        description="Gather the summaries of runs into one table (markdown and CSV) and one figure.",
    )
    parser.add_argument("paths", nargs="+", type=Path, metavar="PATH", help="run directories, searched recursively")
    parser.add_argument(
        "--by", nargs="+", metavar="KEY", help="the keys that make a setting (default: those whose values differ)"
    )
    parser.add_argument("--metrics", nargs="+", metavar="KEY", help="summary keys to report (default: the protocol's)")
    parser.add_argument(
        "--out", type=Path, metavar="PREFIX", help="write PREFIX.md, .csv and .png (default: PATH/report, first PATH)"
    )
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command; returns the exit status (2 for a user error, with a one-line message)."""
    args = parse_args(argv)
    try:
        records = find_runs(args.paths)
        if not records:
            raise ValueError(f"no summary.json found under {', '.join(str(p) for p in args.paths)}")
        report = summarize(records, by=args.by, metrics=args.metrics)
        figure = plot_curves(records, by=args.by)
    except ValueError as err:
        print(f"trainers.report: error: {err}", file=sys.stderr)
        return 2
    first = args.paths[0]
    prefix = args.out if args.out is not None else (first.parent if first.is_file() else first) / "report"
    prefix.parent.mkdir(parents=True, exist_ok=True)
    table = report.to_markdown()
    print(table, end="")
    Path(f"{prefix}.md").write_text(table)
    report.to_csv(f"{prefix}.csv")
    figure.savefig(f"{prefix}.png", dpi=120)
    print(f"{len(records)} runs, {len(report.rows)} settings -> {prefix}.md, {prefix}.csv, {prefix}.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
