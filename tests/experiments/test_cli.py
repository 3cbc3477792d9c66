"""The command line a researcher types: sweeps as the README writes them, one-line errors, stops that say how to resume."""

import json
import os
import re
import subprocess
import sys
import time
from dataclasses import fields
from pathlib import Path

import pytest

from rewardgp.experiments.active import ActiveExperiment

ROOT = Path(__file__).parents[2]
TINY = ["iterations=2", "rollouts_per_iteration=8", "eval_rollouts=8", "plot_every=0", "progress=false"]


def trainer(*args, cwd=ROOT, stdin=subprocess.DEVNULL, timeout=300):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    start = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-m", "trainers.active_reward", *args],
        cwd=cwd,
        stdin=stdin,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )
    return done, time.perf_counter() - start


@pytest.mark.parametrize(
    ("args", "pattern"),
    [
        (["threshold=abc"], r"threshold=abc: expected float"),
        (["foo=1"], r"unknown key 'foo'; the keys are: .*threshold"),
        (["+foo=1"], r"unknown key 'foo'"),
        (["+seed=1"], r"\+seed: seed is a key of the configuration already"),
        (["acquisition=thompson"], r"acquisition must be one of .*got 'thompson'"),
        (["acquisition=all"], r"a mode of the loop, not an acquisition function: pass mode='all'"),
        (["rater_scale=[5]"], r"rater_scale must be \[low, high\], two finite numbers; got \[5"),
        (["rater_scale=[10,0]"], r"low < high"),
        (["task=nowhere.at.all:Task"], r"task 'nowhere.at.all:Task': cannot import 'nowhere.at.all'"),
        (["rater=telepathy"], r"rater must be one of \('expert', 'terminal', 'web'\)"),
        (["model=gaussian"], r"reward model must be one of"),
        (["iterations=0"], r"iterations must be >= 1; got 0"),
        (["-m", "seed=0,1", "threshold=1,-2"], r"threshold must be >= 0; got -2"),
        (["resume=true", "run_dir=runs/does/not/exist/at/all"], r"resume=true: the run directory .* does not exist"),
    ],
)
def test_a_config_error_is_one_line_with_status_2(args, pattern):
    given = {a.split("=", 1)[0] for a in args}
    done, _ = trainer(*args, *(a for a in [*TINY, "oracle=false"] if a.split("=", 1)[0] not in given))
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2, done.stderr
    assert len(lines) == 1 and lines[0].startswith("error: "), done.stderr
    assert re.search(pattern, lines[0]), lines[0]
    assert "Traceback" not in done.stderr and done.stdout == ""


def test_help_lists_every_key_with_its_meaning():
    done, _ = trainer("--help")
    assert done.returncode == 0
    for f in fields(ActiveExperiment):
        assert re.search(rf"^  {f.name} \(", done.stdout, flags=re.M), f.name
    assert "allowed: pi, log_pi, ei, log_ei, ucb" in done.stdout
    assert "allowed: active, random, all, oracle" in done.stdout
    # Meanings come from the dataclasses' docstrings: a loop field and an experiment field.
    assert "lambda: ask only if sigma(o+)/sigma_n > lambda" in done.stdout
    assert "Continue the stopped run in ``run_dir`` (which must exist)" in done.stdout


def test_a_run_whose_rater_runs_out_of_input_exits_nonzero_and_says_how_to_resume(tmp_path):
    run_dir = tmp_path / "stopped"
    done, _ = trainer("rater=terminal", f"run_dir={run_dir}", "oracle=false", *TINY)
    assert done.returncode == 3, done.stderr
    assert "Stopped: the rater stopped" in done.stderr
    command = re.search(r"Resume with: (.*)$", done.stderr, flags=re.M).group(1)
    assert command.startswith("python -m trainers.active_reward rater=terminal")
    assert command.endswith(f"run_dir={run_dir} resume=true")
    assert not (run_dir / "summary.json").exists()


@pytest.mark.parametrize("launcher", ["joblib", "submitit_local"])
def test_the_readme_sweep_runs_through_a_launcher(tmp_path, launcher):
    """``-m acquisition=pi,ei ... hydra/launcher=X`` as the README writes it: one run directory per job."""
    runs = tmp_path / "runs"
    done, _ = trainer(
        "-m",
        "acquisition=pi,ei",
        "seed=0",
        f"hydra/launcher={launcher}",
        "oracle=false",
        *TINY,
        f"run_dir={runs}/" + "${acquisition}_s${seed}",
        f"hydra.sweep.dir={tmp_path}/sweep",
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    for acquisition in ("pi", "ei"):
        summary = json.loads((runs / f"{acquisition}_s0" / "summary.json").read_text())
        assert summary["acquisition"] == acquisition and summary["iterations"] == 2
    assert sorted(p.name for p in runs.iterdir()) == ["ei_s0", "pi_s0"]


def test_resume_takes_the_run_configuration_and_refuses_a_changed_key(tmp_path):
    run_dir = tmp_path / "run"
    started = ["acquisition=ei", "rater_noise=0.1", "rater_scale=[0,10]", "oracle=false", *TINY, f"run_dir={run_dir}"]
    first, _ = trainer(*started)
    assert first.returncode == 0, first.stderr
    grown, _ = trainer(f"run_dir={run_dir}", "resume=true", "iterations=3", "oracle=false", "progress=false")
    assert grown.returncode == 0, grown.stderr
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["acquisition"] == "ei" and summary["iterations"] == 3
    assert summary["experiment"]["rater_scale"] == [0.0, 10.0] and summary["experiment"]["rater_noise"] == 0.1
    changed, _ = trainer(f"run_dir={run_dir}", "resume=true", "iterations=3", "rater_scale=[0,100]")
    assert changed.returncode == 2
    assert changed.stderr.strip() == (
        f"error: {run_dir} was started with rater_scale=[0.0, 10.0]; this run has rater_scale=[0.0, 100.0]: "
        "resume with the same rater_scale, or start a new run_dir"
    )
    assert json.loads((run_dir / "summary.json").read_text()) == summary


@pytest.mark.parametrize(
    "model",
    [
        ["model=matern"],
        ["model=deep_kernel", "model_options.feature_dim=2", "model_options.hidden=[8]", "model_options.steps=60"],
    ],
)
def test_a_sigkilled_run_with_its_own_model_resumes_to_the_uninterrupted_result(tmp_path, model):
    """Killed (SIGKILL) after its second checkpoint, resumed from the command line: identical history."""
    import signal

    from rewardgp.logging import load_checkpoint

    tests = str(ROOT / "tests")
    common = ["task=_toy:ToyTask", *model, "iterations=4", "rollouts_per_iteration=10", "eval_rollouts=10"]
    common += ["oracle=false", "plot_every=0", "progress=false", "threshold=0.5"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": tests}
    straight = subprocess.run(
        [sys.executable, "-m", "trainers.active_reward", *common, f"run_dir={tmp_path / 'straight'}"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert straight.returncode == 0, straight.stderr
    killed = tmp_path / "killed"
    process = subprocess.Popen(
        [sys.executable, "-m", "trainers.active_reward", *common, f"run_dir={killed}"],
        cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and process.poll() is None:
        try:
            state = load_checkpoint(killed / "checkpoint.pt")
        except ValueError:  # mid-replace: read it again
            state = None
        if state is not None and state["learner"]["iteration"] >= 2:
            process.send_signal(signal.SIGKILL)
            break
        time.sleep(0.05)
    process.wait(timeout=60)
    assert process.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    assert not (killed / "summary.json").exists()
    resumed = subprocess.run(
        [sys.executable, "-m", "trainers.active_reward", f"run_dir={killed}", "resume=true", "progress=false"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert resumed.returncode == 0, resumed.stderr
    history = [json.loads((d / "history.json").read_text())["learner"] for d in (tmp_path / "straight", killed)]
    assert history[0] == history[1]
    summaries = [json.loads((d / "summary.json").read_text()) for d in (tmp_path / "straight", killed)]
    assert summaries[0]["model"] == summaries[1]["model"] == model[0].split("=")[1]
    assert summaries[0]["experiment"] == summaries[1]["experiment"]
    assert summaries[0] == summaries[1]


def test_a_task_and_a_rater_of_your_own_run_from_the_command_line(tmp_path):
    from rewardgp.raters.store import RatingStore

    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT / "tests")}
    run_dir = tmp_path / "mine"
    done = subprocess.run(
        [sys.executable, "-m", "trainers.active_reward", "task=_toy:ToyTask", "rater=_toy:NoisyRater",
         "rater_options.seed=3", "oracle=false", *TINY, f"run_dir={run_dir}"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["task"] == "_toy:ToyTask" and summary["rater"] == "_toy:NoisyRater"
    assert summary["experiment"]["rater_options"] == {"seed": 3}
    with RatingStore(run_dir / "ratings.sqlite") as store:
        assert {r.rater for r in store.ratings()} == {"NoisyRater"} and len(store.ratings()) == summary["queries"]


def test_each_non_default_loop_rule_gets_its_own_default_run_directory():
    """The trainer's ``run_dir`` template and the library's ``default_run_dir`` name the same
    directory, with a suffix per non-default feedback key (``lambda_rule=update`` included), so
    a run with another rule never lands in, and is refused by, the default run's directory."""
    from dataclasses import replace

    from omegaconf import OmegaConf

    from rewardgp.experiments.active import ActiveExperiment, default_run_dir
    from trainers import _app, active_reward

    _app._register_resolvers()
    active_reward._register_feedback_resolver()
    base = ActiveExperiment(seed=7)
    for changed in ({}, {"lambda_rule": "update"}, {"feedback": "mixed", "lambda_rule": "update"}):
        config = replace(base, **changed)
        node = OmegaConf.create({**OmegaConf.to_container(OmegaConf.structured(config)), **active_reward.DEFAULTS})
        assert node.run_dir == default_run_dir(config)
    assert default_run_dir(replace(base, lambda_rule="update")).endswith("_s7_update")
