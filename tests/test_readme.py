"""Every command and Python snippet in the README runs as written (in smoke mode: small iteration counts).

The README's fenced ``bash`` and ``python`` blocks run in the order they appear, in one scratch
directory (later commands use what earlier ones wrote: the box's reward model, a rated run's
store), with ``REWARDGP_SMOKE=1`` (the trainers cut iterations, rollouts and demonstrations to a
few; nothing else changes). Three kinds of command are not run as they stand, each for a reason:

- ``make test`` is this test suite itself; the harness checks that the Makefile target exists.
- ``tensorboard --logdir ...`` starts a server that never ends; the harness checks the
  executable and that the run directory it names holds event files.
- ``rater=web`` and ``rater=terminal`` wait for a person: the harness is the person, answering
  every question (5 on the scale) through the page's HTTP API or on standard input.
"""

import http.client
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def blocks() -> list[tuple[str, str]]:
    """``(language, text)`` of every fenced bash or python block, in order."""
    return re.findall(r"^```(bash|python)\n(.*?)^```", README.read_text(), flags=re.M | re.S)


def commands(text: str) -> list[str]:
    """The commands of a bash block: continuation lines joined, comments and blank lines dropped."""
    joined = re.sub(r"\\\n\s*", " ", text)
    out = []
    for line in joined.splitlines():
        line = re.sub(r"\s+#\s.*$", "", line).strip()
        if line and not line.startswith("#"):
            out.append(line)
    return out


BLOCKS = blocks()


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    return tmp_path_factory.mktemp("readme")


def _env() -> dict[str, str]:
    return {
        **os.environ,
        "REWARDGP_SMOKE": "1",
        "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
        "OMP_NUM_THREADS": "1",
        "MKL_NUM_THREADS": "1",
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
        "MPLBACKEND": "Agg",
    }


def _answer_web_questions(process: subprocess.Popen, lines: list[str]) -> None:
    """Be the person at the page: answer each open question with 5 until the run ends."""
    url = None
    while process.poll() is None and url is None:
        for line in list(lines):
            found = re.search(r"http://(127\.0\.0\.1|localhost):(\d+)/", line)
            if found:
                url = (found.group(1), int(found.group(2)))
        time.sleep(0.1)
    while url is not None and process.poll() is None:
        try:
            connection = http.client.HTTPConnection(*url, timeout=10)
            connection.request("GET", "/api/state")
            state = json.loads(connection.getresponse().read())
            if state.get("question"):
                body = json.dumps({"query_id": state["question"]["query_id"], "value": 5})
                connection.request("POST", "/api/answer", body, {"Content-Type": "application/json"})
                connection.getresponse().read()
            connection.close()
        except (OSError, http.client.HTTPException, json.JSONDecodeError):
            pass
        time.sleep(0.1)


def run_command(command: str, cwd: Path) -> None:
    argv = shlex.split(command)
    if argv[0] in ("python", "python3", ".venv/bin/python"):
        argv[0] = sys.executable
    if argv[:2] == ["make", "test"]:
        assert re.search(r"^test:", (ROOT / "Makefile").read_text(), flags=re.M)
        return
    if argv[0].endswith("tensorboard"):
        assert shutil.which("tensorboard", path=str(Path(sys.executable).parent)), "tensorboard is not installed"
        logdir = Path(cwd, argv[argv.index("--logdir") + 1])
        assert list(logdir.rglob("events.out.tfevents*")), f"no TensorBoard events under {logdir}"
        return
    if argv[0] == "make":
        argv = ["make", "-C", str(ROOT), *argv[1:], f"PY={sys.executable}"]
    person = next((a.split("=", 1)[1] for a in argv if a.startswith("rater=")), None)
    process = subprocess.Popen(
        argv,
        cwd=cwd,
        env=_env(),
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(process.stdout), daemon=True)
    reader.start()
    if person == "web":
        threading.Thread(target=_answer_web_questions, args=(process, lines), daemon=True).start()
    if person == "terminal":
        process.stdin.write("5\n" * 500)
    process.stdin.close()
    try:
        process.wait(timeout=600)
    finally:
        if process.poll() is None:
            process.kill()
    reader.join(timeout=10)
    output = "".join(lines)
    assert process.returncode == 0, f"`{command}` exited with {process.returncode}:\n{output[-4000:]}"


@pytest.mark.parametrize(("language", "text"), BLOCKS, ids=[f"{i}-{b[0]}" for i, b in enumerate(BLOCKS)])
def test_readme_block_runs_as_written(language, text, scratch):
    if language == "bash":
        for command in commands(text):
            run_command(command, scratch)
    else:
        done = subprocess.run(
            [sys.executable, "-c", text], cwd=scratch, env=_env(), capture_output=True, text=True, timeout=600
        )
        assert done.returncode == 0, f"the snippet failed:\n{text}\n{done.stdout[-2000:]}{done.stderr[-4000:]}"


def test_the_readme_has_commands_and_snippets():
    kinds = [language for language, _ in BLOCKS]
    assert kinds.count("bash") >= 5 and kinds.count("python") >= 3
    assert any("-m acquisition=pi,ei,ucb seed=0,1,2 hydra/launcher=joblib" in t for _, t in BLOCKS)
