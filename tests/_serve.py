"""What the ask/tell tests share: the toy task described to a session, its robot's side of a batch,
a session driven in process, and ``python -m trainers.asktell DIR serve CONFIG`` in a child process
(a JSON request per line, for the tests that kill the server between requests)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import torch
from _toy import ToyTask

from rewardgp.experiments.asktell import AskTellSession, handle

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
TASK = ToyTask()
#: The toy task as a session's configuration describes it (add ``seed``, ``iterations``, ``loop``).
TOY_SESSION = {
    "context_dim": 1,
    "parameter_dim": 3,
    "outcome_dim": 3,
    "initial_covariance": [0.5, 0.5, 0.5],  # the toy task's W0 = 0, Sigma0 = 0.5 I, phi(s) = (1, s)
    "context_low": [-1.0],
    "context_high": [1.0],
}


def execute(batch):
    """The robot's side of an asked batch (its JSON form): the toy task's outcomes, as lists."""
    contexts = torch.tensor(batch["contexts"], dtype=torch.float64)
    parameters = torch.tensor(batch["parameters"], dtype=torch.float64)
    return TASK.execute(contexts, parameters).outcomes.tolist()


def in_process(path, cfg):
    """A session at ``path`` and its JSON protocol ``call(command, request) -> result``, in this process."""
    session = AskTellSession(path, cfg)
    return session, lambda command, request: handle(session, command, request)


class Serve:
    """The ask/tell server in a child process; ``first`` is its opening reply."""

    def __init__(self, path, config_file):
        args = [sys.executable, "-m", "trainers.asktell", str(path), "serve", str(config_file)]
        self.proc = subprocess.Popen(
            args, cwd=ROOT, env=ENV, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        self.first = self.read()

    def send(self, command, request):
        self.proc.stdin.write(json.dumps({"command": command, **request}) + "\n")
        self.proc.stdin.flush()

    def read(self):
        line = self.proc.stdout.readline()
        assert line, self.proc.stderr.read()
        reply = json.loads(line)
        assert reply["ok"], reply["error"]
        return reply["result"]

    def call(self, command, request):
        self.send(command, request)
        return self.read()

    def kill(self):
        self.proc.kill()
        assert self.proc.wait() == -9
        for stream in (self.proc.stdout, self.proc.stderr, self.proc.stdin):
            stream.close()

    def close(self):
        self.proc.stdin.close()
        assert self.proc.wait() == 0, self.proc.stderr.read()
        self.proc.stdout.close()
