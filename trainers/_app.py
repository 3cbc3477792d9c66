"""What every trainer shares: a Hydra app over a config dataclass.

A trainer declares its configuration as a dataclass and a ``run(cfg)`` function, and ends
with ``hydra_main("NAME", Config, run)``. Then

    python -m trainers.NAME key=value ...          # one run
    python -m trainers.NAME -m seed=0,1,2 ...      # a sweep (basic launcher)
    python -m trainers.NAME -m hydra/launcher=joblib seed=0,1,2 ...   # in local processes
    python -m trainers.NAME -m hydra/launcher=submitit_slurm ...      # on a Slurm cluster

Hydra's working directory is not changed and its own files go to ``RUN_DIR/.hydra``, so
everything of one run lives in its ``run_dir``.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any

import hydra
from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf


def to_dataclass(cfg: DictConfig, cls: type) -> Any:
    """The Hydra config as an instance of its dataclass (type-checked values)."""
    obj = OmegaConf.to_object(cfg)
    if not isinstance(obj, cls):
        obj = cls(**obj)  # type: ignore[arg-type]
    return obj


def hydra_main(name: str, config_cls: type, run: Callable[[Any], Any]) -> None:
    """Register ``config_cls`` as the config ``name`` and run ``run`` on it under Hydra."""
    ConfigStore.instance().store(name=name, node=config_cls)
    defaults = [
        "hydra.run.dir=${run_dir}",
        "hydra.sweep.dir=${run_dir}",
        "hydra.sweep.subdir=.",
        "hydra.job.chdir=False",
        "hydra/job_logging=disabled",
        "hydra/hydra_logging=disabled",
    ]
    given = {arg.split("=", 1)[0] for arg in sys.argv[1:] if "=" in arg}
    sys.argv[1:1] = [d for d in defaults if d.split("=", 1)[0] not in given]

    @hydra.main(version_base=None, config_name=name)
    def _main(cfg: DictConfig) -> Any:
        return run(to_dataclass(cfg, config_cls))

    _main()
