"""What every trainer shares: a Hydra app over one of the library's configuration dataclasses.

A trainer ends with ``hydra_main("NAME", Config, run)``, where ``Config`` is the library's
frozen configuration of a protocol (every field a ``key=value`` override) and ``run`` takes
an instance of it. Then

    python -m trainers.NAME key=value ...                          # one run
    python -m trainers.NAME -m seed=0,1,2 ...                      # a sweep (basic launcher)
    python -m trainers.NAME -m seed=0,1,2 hydra/launcher=joblib    # in local processes
    python -m trainers.NAME -m seed=0,1,2 hydra/launcher=submitit_local   # submitit (Slurm: submitit_slurm)
    python -m trainers.NAME --help                                 # every key, its meaning and allowed values

Before Hydra starts (and so before any heavy work) the overrides are checked against the
configuration: an unknown key (also with ``+``), a value of the wrong type or one the
configuration refuses is one line on stderr naming the key, the value and what is allowed,
with exit status 2. A run that stops early (a rater out of input, Ctrl-C) exits with status 3
(130 for Ctrl-C) and prints the command that resumes it.

Hydra's working directory is not changed. Everything of one run lives in its ``run_dir``
(Hydra's own files of a single run in ``RUN_DIR/.hydra``); a sweep's Hydra files (``multirun.yaml``,
each job's ``.hydra``, submitit's logs) go to ``runs/sweeps/TRAINER/DATE_TIME``. ``REWARDGP_SMOKE=1`` applies the trainer's
smoke overrides (small iteration counts; the README's commands run so in the test suite).
"""

from __future__ import annotations

import dataclasses
import inspect
import itertools
import os
import re
import shlex
import sys
import typing
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

#: Hydra settings every trainer uses, unless given on the command line.
HYDRA_DEFAULTS = (
    "hydra.run.dir=${run_dir}",
    "hydra.sweep.dir=runs/sweeps/TRAINER/${now:%Y-%m-%d_%H-%M-%S}",
    "hydra.sweep.subdir=${hydra.job.num}",
    "hydra.job.chdir=False",
    "hydra/job_logging=disabled",
    "hydra/hydra_logging=disabled",
)
#: Exit statuses: a configuration error, a run stopped early, Ctrl-C.
EXIT_CONFIG, EXIT_STOPPED, EXIT_INTERRUPTED = 2, 3, 130
#: Most combinations of swept values checked before a sweep starts.
MAX_CHECKED_COMBINATIONS = 512


def _register_resolvers() -> None:
    """Interpolations the trainers' defaults use: ``${rewardgp_label:MODE,ACQUISITION}`` is the
    acquisition's name in mode ``active``, else the mode (as :attr:`ActiveExperiment.label`);
    ``${rewardgp_task:TASK,ENV_ID}`` is the task's name, a gymnasium task's environment id."""
    from omegaconf import OmegaConf

    if not OmegaConf.has_resolver("rewardgp_label"):
        OmegaConf.register_new_resolver(
            "rewardgp_label", lambda mode, acquisition: acquisition if mode == "active" else mode
        )
    if not OmegaConf.has_resolver("rewardgp_outcomes"):  # a run on raw outcomes says so
        OmegaConf.register_new_resolver("rewardgp_outcomes", lambda outcomes: "" if outcomes == "features" else "_raw")
    if not OmegaConf.has_resolver("rewardgp_task"):  # a gymnasium task is named by its environment
        OmegaConf.register_new_resolver(
            "rewardgp_task", lambda task, env_id=None: env_id if task == "gym" and env_id else task
        )


class ConfigError(ValueError):
    """A command-line override the configuration refuses."""


def attribute_docs(cls: type) -> dict[str, str]:
    """``{field: meaning}`` from the ``Attributes:`` sections of ``cls``'s and its bases' docstrings."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        text = inspect.cleandoc(klass.__doc__ or "")
        match = re.search(r"^Attributes:\n(.*?)(?:^\S|\Z)", text + "\n", flags=re.M | re.S)
        if match is None:
            continue
        name = None
        for line in match.group(1).splitlines():
            entry = re.match(r"^    (\w+)(?: \(.*?\))?: (.*)$", line)
            if entry:
                name = entry.group(1)
                docs[name] = entry.group(2).strip()
            elif name and line.startswith("        "):
                docs[name] += " " + line.strip()
    return docs


def _type_name(tp: Any) -> str:
    if isinstance(tp, str):
        return tp
    origin = typing.get_origin(tp)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        return " or ".join(_type_name(a) for a in typing.get_args(tp))
    if origin is not None:
        args = ", ".join(_type_name(a) for a in typing.get_args(tp))
        return f"{origin.__name__}[{args}]"
    return "null" if tp is type(None) else getattr(tp, "__name__", str(tp))


def _field_types(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints.get(f.name, f.type) for f in dataclasses.fields(cls)}


def usage(
    name: str, cls: type, *, choices: Mapping[str, Any] | None = None, defaults: Mapping[str, Any] | None = None
) -> str:
    """The ``--help`` text: every key with its type, default, meaning and allowed values."""
    docs = attribute_docs(cls)
    types = _field_types(cls)
    lines = [
        f"usage: python -m trainers.{name} [-m] [key=value ...] [hydra/launcher=joblib|submitit_local|submitit_slurm]",
        "",
        "Every key is a key=value override; -m sweeps comma-separated values (seed=0,1,2).",
        "",
        "keys:",
    ]
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        default = (defaults or {}).get(f.name, default)
        lines.append(f"  {f.name} ({_type_name(types[f.name])}, default {default!r})")
        if f.name in docs:
            lines.append(f"      {docs[f.name]}")
        allowed = (choices or {}).get(f.name)
        if allowed:
            lines.append(f"      allowed: {', '.join(allowed)}")
    return "\n".join(lines)


def _parse(argv: list[str]) -> tuple[list[str], list[Any]]:
    """``(flags, overrides)`` of a command line (Hydra's own parser for the overrides)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import OverrideParseException

    flags = [a for a in argv if (a.startswith("-") and not a.startswith("--")) or a in ("--multirun",)]
    rest = [a for a in argv if a not in flags]
    try:
        return flags, OverridesParser.create().parse_overrides(rest)
    except OverrideParseException as err:
        raise ConfigError(str(err).splitlines()[0]) from None


def check_overrides(
    cls: type, argv: list[str], *, defaults: Mapping[str, Any] | None = None, allowed_flags: tuple[str, ...] = ()
) -> None:
    """Refuse, with one line naming the key, the value and what is allowed, an override the
    configuration ``cls`` does not take: an unknown key, ``+key`` for a key that is not inside
    a dictionary field, a value of the wrong type, or one that ``cls`` refuses (each swept
    value is checked, in combination with the others, up to :data:`MAX_CHECKED_COMBINATIONS`).
    """
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    _register_resolvers()
    flags, overrides = _parse(argv)
    for flag in flags:
        if flag not in ("-m", "--multirun", *allowed_flags):
            raise ConfigError(f"unknown option {flag!r}; options: -m (sweep), --help")
    types = _field_types(cls)
    names = list(types)
    values: list[list[tuple[str, str]]] = []
    for override in overrides:
        key = override.key_or_group
        if key == "hydra" or key.startswith(("hydra.", "hydra/")):
            continue
        top = key.split(".", 1)[0]
        if top not in types:
            raise ConfigError(f"unknown key {key!r}; the keys are: {', '.join(names)} (see --help)")
        inside_dict = "." in key and typing.get_origin(types[top]) in (dict, Mapping)
        if (override.is_add() or override.is_force_add()) and not inside_dict:
            raise ConfigError(f"+{key}: {key} is a key of the configuration already; write {key}=VALUE without '+'")
        if override.is_delete():
            raise ConfigError(f"~{key}: keys cannot be deleted; set {key}=VALUE instead")
        if "." in key and not inside_dict:
            raise ConfigError(f"unknown key {key!r}: {top} is a {_type_name(types[top])}, not a dictionary")
        given = list(override.sweep_iterator()) if override.is_sweep_override() else [override.value()]
        values.append([(key, v) for v in given])
    combos = itertools.product(*values) if values else iter([()])
    for count, combo in enumerate(combos):
        if count >= MAX_CHECKED_COMBINATIONS:
            break
        node = OmegaConf.structured(cls)
        OmegaConf.set_readonly(node, False)
        for key, value in (defaults or {}).items():
            node[key] = value
        for key, value in combo:
            try:
                OmegaConf.update(node, key, value, force_add=True)
            except OmegaConfBaseException as err:
                expected = _type_name(types[key.split(".", 1)[0]])
                raise ConfigError(f"{key}={_show(value)}: expected {expected} ({_first_line(err)})") from None
        try:
            config = OmegaConf.to_object(node)
        except OmegaConfBaseException as err:
            raise ConfigError(_first_line(err)) from None
        except (ValueError, TypeError) as err:
            given = ", ".join(f"{k}={_show(v)}" for k, v in combo)
            raise ConfigError(f"{err}" + (f" (with {given})" if given and len(combo) > 1 else "")) from None
        # Hydra creates run_dir before the run starts: a resume of a directory that is not there is refused here.
        if getattr(config, "resume", False) and not Path(config.run_dir).is_dir():
            raise ConfigError(f"resume=true: the run directory {config.run_dir} does not exist (a typo in run_dir?)")


def _show(value: Any) -> str:
    """A value as it was typed (lists without spaces, booleans lower case)."""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, list | tuple):
        return "[" + ",".join(_show(v) for v in value) + "]"
    return str(value)


def _first_line(err: BaseException) -> str:
    return str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__


def _resume_command(name: str, argv: list[str], run_dir: str) -> str:
    keep = [a for a in argv if not a.startswith(("resume=", "run_dir=", "-m", "--multirun"))]
    return shlex.join(["python", "-m", f"trainers.{name}", *keep, f"run_dir={run_dir}", "resume=true"])


def _dictionary_keys_added(argv: list[str], cls: type) -> list[str]:
    """Overrides of a dictionary field as Hydra needs them when they add keys: ``model_options.nu=1.5``
    and ``model_options={nu:1.5}`` become ``++model_options...`` (add or replace)."""
    types = _field_types(cls)
    out = []
    for arg in argv:
        key = arg.split("=", 1)[0]
        top = key.lstrip("+").split(".", 1)[0]
        inside = "=" in arg and typing.get_origin(types.get(top)) in (dict, Mapping)
        out.append("++" + arg.lstrip("+") if inside else arg)
    return out


def _hydra_value(value: Any) -> str:
    """A plain value in Hydra's override grammar (JSON, but dictionary keys unquoted)."""
    import json

    if isinstance(value, dict):
        return "{" + ",".join(f"{k}:{_hydra_value(v)}" for k, v in value.items()) + "}"
    if isinstance(value, list | tuple):
        return "[" + ",".join(_hydra_value(v) for v in value) + "]"
    return json.dumps(value)


def _bound_overrides(argv: list[str], cls: type) -> list[str]:
    """``resume=true run_dir=DIR``: the keys DIR's run is bound to that the command line does not give.

    A resumed run continues as it was started; a bound key given with another value is refused
    by the run (naming the key and both values), one not given is taken from the run, and so
    are the settings its latest session ran with (``iterations``, ``oracle``, ``plot_every``).
    """
    from rewardgp.experiments.rundir import SETTINGS, read_binding

    given = {a.split("=", 1)[0].lstrip("+"): a.split("=", 1)[1] for a in argv if "=" in a}
    if given.get("resume", "").lower() != "true" or "run_dir" not in given or not Path(given["run_dir"]).is_dir():
        return []
    try:
        binding = read_binding(given["run_dir"]) or {}
    except ValueError:
        return []  # the run refuses it with the reason
    names = {f.name for f in dataclasses.fields(cls)}
    extra = []
    settings = binding.pop(SETTINGS, {})
    for key, value in {**settings, **binding}.items():
        if key in given or key not in names:
            continue
        if isinstance(value, dict) and "sha256" in value:
            value = value["path"]
        extra.append(f"{key}={_hydra_value(value)}")
    return extra


def fail(message: str, status: int = EXIT_CONFIG) -> typing.NoReturn:
    """Print ``error: message`` on stderr and exit with ``status``."""
    print(f"error: {message}", file=sys.stderr)
    sys.exit(status)


def hydra_main(
    name: str,
    config_cls: type,
    run: Callable[[Any], Any],
    *,
    defaults: Mapping[str, Any] | None = None,
    smoke: Mapping[str, Any] | None = None,
    choices: Callable[[], Mapping[str, Any]] | None = None,
) -> None:
    """Run ``run`` on the configuration the command line gives, under Hydra.

    Args:
        name: The trainer's module name under ``trainers``.
        config_cls: The library's (frozen) configuration dataclass.
        run: Called with the configuration instance.
        defaults: Trainer defaults replacing the dataclass's (e.g. a ``run_dir`` template
            with Hydra interpolations).
        smoke: Overrides applied when ``REWARDGP_SMOKE=1`` (small iteration counts).
        choices: Allowed values per key, for ``--help`` (called only then).
    """
    import hydra
    from hydra.core.config_store import ConfigStore
    from omegaconf import DictConfig, OmegaConf

    from rewardgp.experiments.rundir import RunDirectoryError, RunStopped
    from rewardgp.raters.store import StoreMismatchError

    argv = sys.argv[1:]
    if "--help" in argv or "-h" in argv:
        allowed = {k: tuple(v) for k, v in (choices() if choices else {}).items()}
        print(usage(name, config_cls, choices=allowed, defaults=defaults))
        sys.exit(0)
    if os.environ.get("REWARDGP_SMOKE") == "1" and smoke:
        argv = [a for a in argv if a.split("=", 1)[0] not in smoke] + [f"{k}={v}" for k, v in smoke.items()]
    argv = argv + _bound_overrides(argv, config_cls)
    try:
        check_overrides(config_cls, argv, defaults=defaults)
    except ConfigError as err:
        fail(str(err))
    argv = _dictionary_keys_added(argv, config_cls)
    node = OmegaConf.structured(config_cls)
    OmegaConf.set_readonly(node, False)
    for key, value in (defaults or {}).items():
        node[key] = value
    ConfigStore.instance().store(name=name, node=node)
    given = {a.split("=", 1)[0] for a in argv if "=" in a}
    hydra_defaults = [d.replace("TRAINER", name) for d in HYDRA_DEFAULTS]
    sys.argv[1:] = argv + [d for d in hydra_defaults if d.split("=", 1)[0] not in given]

    @hydra.main(version_base=None, config_name=name)
    def _main(cfg: DictConfig) -> Any:
        try:
            config = OmegaConf.to_object(cfg)
        except (ValueError, TypeError) as err:
            fail(str(err))
        try:
            return run(config)
        except RunStopped as stop:
            print(f"\nStopped: {stop}", file=sys.stderr)
            print(f"Resume with: {_resume_command(name, argv, str(stop.run_dir))}", file=sys.stderr)
            sys.exit(EXIT_INTERRUPTED if stop.interrupted else EXIT_STOPPED)
        except (RunDirectoryError, StoreMismatchError) as err:  # refused before the run changed anything
            fail(str(err))

    _main()
