"""A person rating in the browser: a small local web server the learner waits on.

    python -m trainers.active_reward rater=web run_dir=runs/mine      # prints the address

The page shows the rollout to rate as an animation of the arm (rendered offscreen with MuJoCo
from the model the outcome features come from; via point red, goal green), a rating control
on the run's scale, *Submit* and *Skip this one*, and how many questions have been asked and
how many the learner expects to ask. It polls the server, so the next question appears when
the learner asks it, without reloading.

Safety. The server listens on 127.0.0.1 unless told otherwise; any other address needs
``allow_remote=True`` and then every request must carry the random access token printed at
start (``?token=...`` in the address; the page sends it on). On loopback, requests whose
``Host`` is not a loopback name are refused (DNS rebinding), answers must be JSON (so another
site's page cannot post one without a CORS preflight, which is never granted), and a foreign
``Origin`` is refused. An answer is checked before anything changes: it must name the open
question, be a number on the scale (or a skip), and is committed to the run's store before
the page is told "saved"; anything else gets a clear error and changes nothing. The page
builds its text with ``textContent`` only, so nothing a person types is rendered as HTML, and
a Content-Security-Policy forbids inline scripts.
"""

from __future__ import annotations

import hmac
import ipaddress
import math
import re
import secrets
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO
from urllib.parse import urlsplit

from rewardgp.raters.human import (
    HumanRater,
    Question,
    RaterClosed,
    RatingScale,
    Renderer,
    outcome_lines,
    render_animation,
)
from rewardgp.tasks.base import Rollouts

if TYPE_CHECKING:
    from rewardgp.raters.store import RatingStore

STATIC = Path(__file__).parent / "static"
_CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self'; connect-src 'self'; "
    "base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)
_LOOPBACK_NAMES = ("localhost", "127.0.0.1", "[::1]")
_COLOUR = re.compile(r"^#[0-9a-fA-F]{6}$")


def is_loopback(host: str) -> bool:
    """Whether ``host`` (a name or an address) is this machine only."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


@dataclass
class _Open:
    question: Question
    media: bytes | None
    features: list[tuple[str, str]]
    answer: float | None = None
    done: threading.Event = field(default_factory=threading.Event)


class WebRater(HumanRater):
    """Serves the rating page and waits for each answer.

    Args:
        scale: The rating scale (``(low, high)`` or a :class:`RatingScale`); 0 .. 10 by default.
        outcome_names: Names of the outcome features (shown under "details").
        render: ``render(rollouts, index, every=...) -> frames x H x W x 3`` (a task's
            ``render``), or ``None`` to show the features only.
        render_dir: Where the animations are kept (and recorded in the store), or ``None``.
        host: The address to listen on; 127.0.0.1 by default.
        port: The port (0: any free one; :attr:`url` tells which).
        allow_remote: Required to listen on a non-loopback ``host``.
        token: The access token; a random one is made when a token is needed and none is
            given. Giving one requires it even on loopback.
        require_token: Require a token on loopback too.
        title: The page's heading.
        legend: ``(colour, text)`` pairs explaining the animation's markers, e.g.
            ``[("#d92626", "via point"), ("#26a633", "goal")]``; colours as ``#rrggbb``.
        frames_every: Render every this many steps of the movement.
        poll_ms: How often the page asks for the next question (ms).
        output: Where the address is printed (standard output by default).
    """

    name = "web"

    def __init__(
        self,
        *,
        scale: RatingScale | tuple[float, float] | None = None,
        outcome_names: tuple[str, ...] | None = None,
        render: Renderer | None = None,
        render_dir: str | Path | None = None,
        host: str = "127.0.0.1",
        port: int = 8765,
        allow_remote: bool = False,
        token: str | None = None,
        require_token: bool = False,
        title: str = "Rate the robot's movement",
        legend: Sequence[tuple[str, str]] = (),
        frames_every: int = 2,
        poll_ms: int = 500,
        output: TextIO | None = None,
    ) -> None:
        super().__init__(scale=scale)
        if not isinstance(host, str) or not host:
            raise ValueError(f"host must be an address or a host name; got {host!r}")
        self.loopback = is_loopback(host)
        if not self.loopback and not allow_remote:
            raise ValueError(
                f"host {host!r} is not a loopback address: anyone who can reach it could rate. Pass "
                "allow_remote=True (trainer: allow_remote=true) to listen there; the page then needs the access "
                "token printed at start"
            )
        if not isinstance(port, int) or isinstance(port, bool) or not 0 <= port <= 65535:
            raise ValueError(f"port must be an integer in 0 .. 65535; got {port!r}")
        if token is not None and (not isinstance(token, str) or len(token) < 8):
            raise ValueError("token must be a string of at least 8 characters")
        if token is None and (require_token or not self.loopback):
            token = secrets.token_urlsafe(24)
        self.token = token
        self.host = host
        self.port = port
        self.outcome_names = outcome_names
        self.render = render
        self.render_dir = None if render_dir is None else Path(render_dir)
        self.title = str(title)
        self.legend = []
        for entry in legend:
            colour, text = entry
            if not isinstance(colour, str) or not _COLOUR.match(colour):
                raise ValueError(f"legend colours must be '#rrggbb'; got {colour!r}")
            self.legend.append((colour, str(text)))
        self.frames_every = frames_every
        self.poll_ms = int(poll_ms)
        self.output = output
        self._cond = threading.Condition()
        self._open: _Open | None = None
        self._last: Question | None = None
        self._media: dict[int, bytes] = {}
        self._closed_queries: set[int] = set()
        self._store: RatingStore | None = None
        self._finished = False
        self._server: Any = None
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ server
    @property
    def url(self) -> str:
        """The page's address (with the token where one is needed)."""
        if self._server is None:
            raise ValueError("the web rater is not started; call start() first")
        host = f"[{self.host}]" if ":" in self.host else self.host
        base = f"http://{host}:{self.port}/"
        return base if self.token is None else f"{base}?token={self.token}"

    def start(self) -> None:
        """Start the server in a background thread and print the address (and token)."""
        if self._server is not None:
            return
        from werkzeug.serving import WSGIRequestHandler, make_server

        class Quiet(WSGIRequestHandler):  # the page polls several times a second: no line per request
            def log_request(self, *args: Any, **kwargs: Any) -> None:
                pass

        try:
            self._server = make_server(self.host, self.port, self._app(), threaded=True, request_handler=Quiet)
        except OSError as err:
            raise ValueError(
                f"cannot listen on {self.host}:{self.port} ({err}); pass another port (0: any free one)"
            ) from err
        self.port = int(self._server.server_port)
        self._thread = threading.Thread(target=self._server.serve_forever, name="web-rater", daemon=True)
        self._thread.start()
        out = self.output if self.output is not None else sys.stdout
        print(f"Rate the rollouts in a browser: {self.url}", file=out, flush=True)
        if self.token is not None:
            print(f"access token: {self.token}", file=out, flush=True)

    def close(self, *, linger_s: float = 0.0) -> None:
        """Tell the page the run is over, wait ``linger_s`` for it to notice, stop the server."""
        with self._cond:
            self._finished = True
            self._cond.notify_all()
        if self._server is not None:
            if linger_s > 0:
                time.sleep(linger_s)
            self._server.shutdown()
            self._server.server_close()
            self._thread.join(timeout=5)
            self._server = None

    # ------------------------------------------------------------------ the learner's side
    def ask(self, rollout: Rollouts, question: Question, *, store: RatingStore | None = None) -> float:
        """Show the question on the page and wait for its answer (``nan``: skipped)."""
        if self._server is None:
            self.start()
        media = None
        if self.render is not None:
            media = render_animation(
                self.render,
                rollout,
                rollout_id=question.rollout_id,
                render_dir=self.render_dir,
                store=store,
                every=self.frames_every,
            )
        current = _Open(question, media, outcome_lines(rollout, self.outcome_names))
        with self._cond:
            self._store = store
            self._open = current
            self._last = question
            if media is not None:
                self._media = {question.query_id: media}
            self._cond.notify_all()
            while not current.done.is_set():
                if self._finished:
                    raise RaterClosed("the web rater was closed while a question was open")
                self._cond.wait(timeout=0.25)
        return current.answer

    # ------------------------------------------------------------------ answers
    def submit(self, payload: Any) -> tuple[int, dict[str, Any]]:
        """Check and apply one answer from the page: ``(HTTP status, JSON reply)``.

        ``payload`` is the decoded JSON body: ``{"query_id": int, "value": number or text}``
        or ``{"query_id": int, "skip": true}``. Refused answers change nothing.
        """
        if not isinstance(payload, dict):
            return 400, {"error": "the answer must be a JSON object with query_id and value (or skip)"}
        qid = payload.get("query_id")
        if isinstance(qid, bool) or not isinstance(qid, int):
            return 400, {"error": f"query_id must be an integer; got {_short(qid)}"}
        skip = payload.get("skip", False)
        if skip not in (True, False):
            return 400, {"error": "skip must be true or false"}
        with self._cond:
            current = self._open
            if current is None or current.question.query_id != qid:
                if qid in self._closed_queries:
                    reason = f"question {qid} is closed: it was answered already"
                elif current is None:
                    reason = f"question {qid} is not open: no question is open now"
                else:
                    reason = f"question {qid} is not open: the open question is {current.question.query_id}"
                return 409, {"error": reason + "; nothing changed"}
            if skip:
                value = math.nan
            else:
                if "value" not in payload:
                    return 400, {"error": "the answer has no value; nothing changed"}
                try:
                    value = self.scale.parse(payload["value"])
                except ValueError as err:
                    return 400, {"error": f"{err}; nothing changed"}
            if self._store is not None:
                from rewardgp.raters.store import QueryClosedError

                try:
                    self._store.answer(qid, value, rater=self.name)
                except QueryClosedError as err:
                    return 409, {"error": str(err)}
                except ValueError as err:
                    return 400, {"error": f"{err}; nothing changed"}
            current.answer = value
            current.done.set()
            self._closed_queries.add(qid)
            self._open = None
            self._cond.notify_all()
        message = (
            f"Skipped question {current.question.number}."
            if skip
            else f"Saved {value:g} for question {current.question.number}."
        )
        return 200, {"ok": True, "message": message, "query_id": qid, "value": None if skip else value}

    def state(self) -> dict[str, Any]:
        """What the page shows now (JSON)."""
        with self._cond:
            current, last, finished = self._open, self._last, self._finished
        if finished:
            status = "finished"
        elif current is not None:
            status = "open"
        else:
            status = "waiting"
        reference = current.question if current is not None else last
        asked = reference.number if reference is not None else 0
        question = None
        if current is not None:
            q = current.question
            question = {
                "query_id": q.query_id,
                "rollout_id": q.rollout_id,
                "iteration": q.iteration,
                "kind": q.kind,
                "number": q.number,
                "media": f"/media/{q.query_id}.gif" if current.media is not None else None,
                "features": current.features,
            }
        return {
            "status": status,
            "title": self.title,
            "legend": self.legend,
            "scale": {"low": self.scale.low, "high": self.scale.high, "step": self.scale.step},
            "question": question,
            "asked": asked,
            "expected": reference.expected if reference else None,
            "at_most": reference.at_most if reference else None,
            "poll_ms": self.poll_ms,
        }

    # ------------------------------------------------------------------ the Flask app
    def _app(self) -> Any:
        from flask import Flask, Response, jsonify, request, send_from_directory

        app = Flask("rewardgp.raters.web", static_folder=None)

        def refuse(status: int, message: str) -> Response:
            response = jsonify({"error": message})
            response.status_code = status
            return response

        @app.before_request
        def guard() -> Response | None:
            if self.loopback and request.host not in {f"{h}:{self.port}" for h in (*_LOOPBACK_NAMES, self.host)}:
                return refuse(400, "this rater only answers requests addressed to the loopback address")
            origin = request.headers.get("Origin")
            if origin is not None and origin != "null" and urlsplit(origin).netloc != request.host:
                return refuse(403, "requests from other sites are refused")
            if request.path.startswith("/static/"):
                return None
            if self.token is not None:
                given = request.headers.get("X-Rater-Token") or request.args.get("token") or ""
                if not hmac.compare_digest(given.encode(), self.token.encode()):
                    return refuse(401, "this rater needs the access token printed when it started (?token=...)")
            return None

        @app.after_request
        def headers(response: Response) -> Response:
            response.headers["Content-Security-Policy"] = _CSP
            response.headers["X-Content-Type-Options"] = "nosniff"
            response.headers["Referrer-Policy"] = "no-referrer"
            response.headers["Cache-Control"] = "no-store"
            return response

        @app.get("/")
        def index() -> Response:
            return send_from_directory(STATIC, "index.html", mimetype="text/html")

        @app.get("/static/<path:name>")
        def static_file(name: str) -> Response:
            return send_from_directory(STATIC, name)

        @app.get("/api/state")
        def api_state() -> Response:
            return jsonify(self.state())

        @app.post("/api/answer")
        def api_answer() -> Response:
            if not request.is_json:
                return refuse(415, "an answer must be sent as JSON (application/json)")
            payload = request.get_json(silent=True)
            if payload is None:
                return refuse(400, "the answer is not valid JSON")
            status, body = self.submit(payload)
            response = jsonify(body)
            response.status_code = status
            return response

        @app.get("/media/<int:query_id>.gif")
        def media(query_id: int) -> Response:
            with self._cond:
                data = self._media.get(query_id)
            if data is None:
                return refuse(404, f"no animation for question {query_id}")
            return Response(data, mimetype="image/gif")

        return app


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."
