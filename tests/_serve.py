"""``python -m trainers.asktell DIR serve CONFIG`` driven from a test, a JSON request per line (the
ask/tell tests that kill the server between requests)."""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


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
