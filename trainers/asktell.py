"""Ask/tell on the command line: a robot's own process drives active reward learning (JSON in and out).

    python -m trainers.asktell SESSION_DIR new CONFIG.json     # start a session (an AskTellConfig as JSON)
    python -m trainers.asktell SESSION_DIR status              # where it stands
    python -m trainers.asktell SESSION_DIR ask [REQUEST.json]  # the next batch: {"n": 10} or {"contexts": [[...]]}
    python -m trainers.asktell SESSION_DIR tell REQUEST.json   # {"batch_id", "outcomes", "recordings"?, "paths"?}
    python -m trainers.asktell SESSION_DIR questions           # the questions the loop waits on
    python -m trainers.asktell SESSION_DIR answer REQUEST.json # {"query_id", "value"} (a rating), {"query_id",
                                                               # "choice": "first"|"second"|"equal"} (a comparison)
                                                               # or {"query_id", "skip": true}
    python -m trainers.asktell SESSION_DIR web [REQUEST.json]  # a person answers on the web page: {"port": 8765}
    python -m trainers.asktell SESSION_DIR serve [CONFIG.json] # one process: a request per stdin line

Each open question says what it asks: ``"question": "rating"`` (of ``rollout_id``) or, in a
session whose ``loop.feedback`` is ``comparisons`` or ``mixed``, ``"comparison"`` (which of
``rollout_id``, shown first or left, and ``second_rollout_id`` is better; ``second_outcome``
and ``second_recording`` describe the second). A request is a JSON file, or ``-`` for
standard input. Every reply is one line of JSON on standard output: ``{"ok": true, "result":
...}``, or ``{"ok": false, "error": "..."}`` for a request refused with nothing changed (also on standard error; exit status 2). ``serve`` opens
the session once (with ``CONFIG.json``: starting it, or reopening it with that configuration)
and answers one request per line, ``{"command": "ask", "n": 10}``, one reply line each, the
first reply the session's status; it ends at the end of its input or at ``{"command": "close"}``.
A session stopped anywhere (a killed process) continues where it was when it is opened again;
after a failure, ask ``status`` what it waits for. The commands, requests and replies are
:data:`rewardgp.experiments.asktell.COMMANDS`; the session is
:class:`rewardgp.experiments.asktell.AskTellSession`, where the session directory is described.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any, TextIO

EXIT_REFUSED, EXIT_INTERRUPTED = 2, 130


def _plain(value: Any) -> Any:
    """Strict JSON: ``nan`` becomes ``null``."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def _reply(out: TextIO, result: Any = None, *, error: str | None = None) -> None:
    body = {"ok": True, "result": result} if error is None else {"ok": False, "error": error}
    out.write(json.dumps(_plain(body), allow_nan=False) + "\n")
    out.flush()


def _read(source: str | None) -> Any:
    if source is None:
        return {}
    text = sys.stdin.read() if source == "-" else Path(source).read_text()
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"{'standard input' if source == '-' else source} is not JSON: {err}") from None


def _session(path: str, config: dict[str, Any] | None) -> Any:
    from rewardgp.experiments.asktell import AskTellConfig, AskTellSession

    if config is None:
        return AskTellSession.open(path)
    return AskTellSession(path, AskTellConfig.from_json(config))


def serve(path: str, config: dict[str, Any] | None, *, lines: TextIO, out: TextIO) -> None:
    """Open the session and answer one JSON request per line of ``lines`` until its end (or ``close``)."""
    from rewardgp.experiments.asktell import handle

    with _session(path, config) as session:
        _reply(out, session.status().to_json())
        for line in lines:
            if not line.strip():
                continue
            try:
                request = json.loads(line)
                if not isinstance(request, dict) or not isinstance(request.get("command"), str):
                    raise ValueError('a request is a JSON object with a "command"')
                command = request.pop("command")
                if command == "close":
                    _reply(out, {"closed": True})
                    return
                _reply(out, handle(session, command, request))
            except ValueError as err:
                _reply(out, error=str(err))


def main(argv: list[str] | None = None) -> int:
    """The command line; returns the exit status."""
    parser = argparse.ArgumentParser(prog="python -m trainers.asktell", description=__doc__.split("\n\n")[0])
    parser.add_argument("session_dir", help="the session directory")
    parser.add_argument("command", choices=("new", "status", "ask", "tell", "questions", "answer", "web", "serve"))
    parser.add_argument("request", nargs="?", help="a JSON file, or - for standard input")
    parser.add_argument("--threads", type=int, default=1, help="torch's thread count (default 1)")
    args = parser.parse_args(argv)
    needs = {"new", "tell", "answer"}
    if args.command in needs and args.request is None:
        parser.error(f"{args.command} needs a request: a JSON file, or - for standard input")
    if args.command in ("status", "questions") and args.request is not None:
        parser.error(f"{args.command} takes no request")

    import torch

    torch.set_num_threads(args.threads)
    try:
        if args.command == "serve":
            config = None if args.request is None else _read(args.request)
            serve(args.session_dir, config, lines=sys.stdin, out=sys.stdout)
            return 0
        from rewardgp.experiments.asktell import handle

        request = _read(args.request)
        if args.command == "new":
            if Path(args.session_dir, "experiment.json").exists():
                raise ValueError(f"{args.session_dir} holds a session already; its commands go on with it")
            with _session(args.session_dir, request) as session:
                _reply(sys.stdout, session.status().to_json())
            return 0
        with _session(args.session_dir, None) as session:
            _reply(sys.stdout, handle(session, args.command, request))
        return 0
    except ValueError as err:
        _reply(sys.stdout, error=str(err))
        print(f"error: {err}", file=sys.stderr)
        return EXIT_REFUSED
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
