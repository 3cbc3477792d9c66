"""Progress of long work: redrawn in place on a terminal, one line at most every 30 s in a log.

Every phase that can take more than a few seconds (a fit, example generation, an evaluation)
reports through :func:`progress`, so that nothing long is silent: on a terminal a tqdm bar is
redrawn in place; where stderr is a file (``nohup``, Slurm) tqdm writes one line at most every
``LOG_INTERVAL_S`` seconds instead of hundreds of redraws.
"""

from __future__ import annotations

import os
import sys
from typing import Any

from tqdm.auto import tqdm

#: Seconds between lines when stderr is not a terminal.
LOG_INTERVAL_S = 30.0


def _interactive() -> bool:
    return bool(getattr(sys.stderr, "isatty", lambda: False)())


def progress_enabled(enabled: bool | None = None) -> bool:
    """Whether to show progress: ``enabled``, or by default unless ``REWARDGP_PROGRESS=0``."""
    if enabled is not None:
        return enabled
    return os.environ.get("REWARDGP_PROGRESS", "1") != "0"


def progress(total: int | None = None, *, desc: str, enabled: bool | None = None, **kwargs: Any) -> tqdm:
    """A tqdm bar for ``total`` steps of ``desc`` (use as a context manager, ``update(n)``).

    Args:
        total: Steps (``None``: unknown).
        desc: What the work is, shown first on the line.
        enabled: Show it (``None``: unless the environment sets ``REWARDGP_PROGRESS=0``).
        **kwargs: More tqdm options (``initial``, ``leave``, ``unit``).
    """
    interactive = _interactive()
    return tqdm(
        total=total,
        desc=desc,
        disable=not progress_enabled(enabled),
        dynamic_ncols=True,
        mininterval=0.1 if interactive else LOG_INTERVAL_S,
        maxinterval=LOG_INTERVAL_S,
        file=sys.stderr,
        **kwargs,
    )
