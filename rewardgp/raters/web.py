"""A person rating in the browser: a small local web server the learner waits on.

    python -m trainers.active_reward rater=web run_dir=runs/mine      # prints the address

The page shows the rollout to rate as an animation of the arm (rendered offscreen with MuJoCo
from the model the outcome features come from; via point red, goal green), a rating control
on the run's scale, *Submit* and *Skip this one*, and how many questions have been asked and
how many the learner expects to ask. It polls the server, so the next question appears when
the learner asks it, without reloading. A comparison question shows the two rollouts side by
side (the first on the left) with *Left better*, *About equal*, *Right better* and *Skip*
(keys ``1`` or the left arrow, ``=``, ``2`` or the right arrow, ``s``); its answer is
``{"query_id": 7, "answer": "left" | "right" | "equal"}`` (or ``"skip": true``).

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

Edges. Every error is a JSON ``{"error": ...}``, never an HTML page. A request body is at most
:data:`MAX_BODY_BYTES` (413 beyond), and an answer's JSON is parsed with bounds that
``json.loads`` lacks (:func:`parse_answer_body`): nesting, the digits of an integer, no ``NaN``,
no key twice. A connection that sends nothing for ``idle_timeout_s`` is closed, so idle or
half-open connections cannot pile up. Listening on a wildcard address (``0.0.0.0``, ``::``)
prints addresses another machine can open (:func:`reachable_hosts`), and a port in use is a
:class:`ListenError` before anything starts.
"""

from __future__ import annotations

import errno
import hmac
import ipaddress
import json
import math
import re
import secrets
import socket
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO
from urllib.parse import urlsplit

from rewardgp.raters.feedback import ABOUT_EQUAL, FIRST_BETTER, SECOND_BETTER, Query
from rewardgp.raters.human import (
    HumanRater,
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
#: The largest request body the server reads. An answer (``{"query_id": 12, "value": "7.5"}``)
#: is under 100 bytes; the rest of the limit is slack, not a use.
MAX_BODY_BYTES = 4096
_MAX_NESTING = 4  # an answer is one flat object; this leaves room to say "must be a number" of [5]
_MAX_DIGITS = 20  # a query id fits in 19 (SQLite's rowid); float() of a 309-digit integer overflows
_ANSWER_KEYS = ("query_id", "value", "answer", "skip")
#: A comparison's answers as the page sends them, and the codes they are stored as.
COMPARISON_ANSWERS = {"left": FIRST_BETTER, "right": SECOND_BETTER, "equal": ABOUT_EQUAL}
_SAID = {FIRST_BETTER: "left better", SECOND_BETTER: "right better", ABOUT_EQUAL: "about equal"}
_SEND_BYTES = 64 * 1024


class ListenError(ValueError):
    """The web rater cannot listen where it was told to (a port in use, an address not of this machine)."""


def is_loopback(host: str) -> bool:
    """Whether ``host`` (a name or an address) is this machine only."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def parse_answer_body(body: bytes) -> Any:
    """The JSON value an answer's body holds, or a ``ValueError`` saying what is wrong with it.

    Stricter than ``json.loads`` where it must be: the body must be UTF-8 (RFC 8259, 8.1);
    nesting deeper than a few levels is refused before parsing (``json.loads`` recurses, and
    raises ``RecursionError`` about 1,000 levels down); integers have at most 20 digits (a
    401-digit one overflows ``float``); ``NaN`` and ``Infinity`` are not JSON; a key given twice
    is ambiguous (which value would count?).

    Args:
        body: The request's body (at most :data:`MAX_BODY_BYTES`, which the server enforces).

    Returns:
        The decoded value (any JSON value; :meth:`WebRater.submit` checks its shape).
    """
    try:
        text = body.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ValueError(f"the answer is not valid JSON: it is not UTF-8 (byte {err.start})") from None
    depth = 0
    in_string = escaped = False
    for ch in text:  # the depth outside strings, before json.loads would recurse into it
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            if depth > _MAX_NESTING:
                raise ValueError(
                    f"the answer nests more than {_MAX_NESTING} levels deep; an answer is one JSON object "
                    "with query_id and value (or skip)"
                )
        elif ch in "]}":
            depth -= 1

    def integer(literal: str) -> int:
        digits = len(literal.lstrip("-"))
        if digits > _MAX_DIGITS:
            raise ValueError(f"the answer holds an integer of {digits} digits; at most {_MAX_DIGITS} are taken")
        return int(literal)

    def constant(name: str) -> float:
        raise ValueError(f"the answer is not valid JSON: {name} is not a JSON number")

    def unique(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for key, value in pairs:
            if key in out:
                raise ValueError(f"the answer gives {_short(key)} twice")
            out[key] = value
        return out

    try:
        return json.loads(text, parse_int=integer, parse_constant=constant, object_pairs_hook=unique)
    except json.JSONDecodeError as err:
        raise ValueError(f"the answer is not valid JSON: {err.msg} at character {err.pos}") from None


class _Input:
    """A connection's input that reads as ended once a read has timed out.

    After a timeout Python's socket file refuses every later read with an ``OSError``;
    Werkzeug reads the connection once more after each response (to drain what the client
    still sends), and would log that refusal as a server error.
    """

    def __init__(self, raw: Any) -> None:
        self._raw = raw
        self._timed_out = False

    def read(self, size: int = -1) -> bytes:
        return self._guarded(self._raw.read, size)

    def readline(self, size: int = -1) -> bytes:
        return self._guarded(self._raw.readline, size)

    def _guarded(self, read: Any, size: int) -> bytes:
        if self._timed_out:
            return b""
        try:
            return read(size)
        except TimeoutError:
            self._timed_out = True
            raise


def reachable_hosts(host: str) -> list[str]:
    """The names another machine can open for a server listening on ``host``.

    A wildcard address (``0.0.0.0``, ``::``) listens on every interface but is no address to
    open: it becomes this machine's non-loopback addresses of that family (the one its default
    route leaves by first), or its host name where none is found. Any other host is itself.

    Args:
        host: The address (or name) the server listens on.

    Returns:
        One or more host names or addresses, IPv6 ones without brackets.
    """
    try:
        wildcard = ipaddress.ip_address(host.strip("[]")).is_unspecified
    except ValueError:
        wildcard = False
    if not wildcard:
        return [host]
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    found: list[str] = []

    def keep(address: str) -> None:
        ip = ipaddress.ip_address(address.split("%")[0])
        # a link-local address needs a zone (%eth0) that no other machine's browser can use
        if not (ip.is_loopback or ip.is_unspecified or ip.is_link_local) and str(ip) not in found:
            found.append(str(ip))

    # "Connecting" a UDP socket sends nothing; it asks the kernel which address the default
    # route would leave by (a documentation address, never contacted).
    with socket.socket(family, socket.SOCK_DGRAM) as probe:
        try:
            probe.connect(("2001:db8::1", 9) if family == socket.AF_INET6 else ("192.0.2.1", 9))
            keep(probe.getsockname()[0])
        except OSError:
            pass
    name = socket.gethostname()
    try:
        for *_, sockaddr in socket.getaddrinfo(name, None, family, socket.SOCK_STREAM):
            keep(str(sockaddr[0]))
    except OSError:
        pass
    return found or [socket.getfqdn(name) or name]


@dataclass
class _Open:
    query: Query
    media: bytes | None
    features: list[tuple[str, str]]
    second_media: bytes | None = None  # a comparison's right-hand rollout
    second_features: list[tuple[str, str]] | None = None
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
        idle_timeout_s: Close a connection that makes no progress for this long (seconds): it
            sends nothing while its request is awaited, or takes nothing of its answer. The page
            sends each request at once, so this only ends idle and half-open connections.
        output: Where the address is printed (standard output by default).

    Raises:
        ValueError: If an argument is invalid (at construction).
        ListenError: From :meth:`start`, if the port is in use or the host is not this machine's.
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
        idle_timeout_s: float = 30.0,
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
        if (
            isinstance(idle_timeout_s, bool)
            or not isinstance(idle_timeout_s, int | float)
            or not (math.isfinite(idle_timeout_s) and idle_timeout_s > 0)
        ):
            raise ValueError(f"idle_timeout_s must be a positive number of seconds; got {idle_timeout_s!r}")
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
        self.idle_timeout_s = float(idle_timeout_s)
        self.output = output
        self._cond = threading.Condition()
        self._open: _Open | None = None
        self._last: Query | None = None
        self._media: dict[tuple[int, str], bytes] = {}
        self._closed_queries: set[int] = set()
        self._store: RatingStore | None = None
        self._finished = False
        self._server: Any = None
        self._thread: threading.Thread | None = None
        self._hosts: list[str] = []

    # ------------------------------------------------------------------ server
    @property
    def urls(self) -> list[str]:
        """The page's addresses (with the token where one is needed); on a wildcard host, one per address found."""
        if self._server is None:
            raise ValueError("the web rater is not started; call start() first")
        out = []
        for host in self._hosts:
            base = f"http://[{host}]:{self.port}/" if ":" in host else f"http://{host}:{self.port}/"
            out.append(base if self.token is None else f"{base}?token={self.token}")
        return out

    @property
    def url(self) -> str:
        """The page's address (with the token where one is needed); the first of :attr:`urls`."""
        return self.urls[0]

    def start(self) -> None:
        """Start the server in a background thread and print the address (and token).

        Raises:
            ListenError: If the port is in use, or the host is not an address of this machine.
        """
        if self._server is not None:
            return
        from werkzeug.serving import WSGIRequestHandler, make_server

        class Quiet(WSGIRequestHandler):  # the page polls several times a second: no line per request
            timeout = self.idle_timeout_s  # socketserver sets it on each connection's socket

            def run_wsgi(self) -> None:
                raw = self.rfile
                self.rfile = _Input(raw)
                try:
                    super().run_wsgi()
                finally:
                    self.rfile = raw

            def send_error(self, code: int, message: str | None = None, explain: str | None = None) -> None:
                # http.server's own refusals (a garbled request line, headers too long), in JSON too
                body = json.dumps({"error": message or self.responses.get(code, ("error",))[0]}).encode()
                self.send_response(code, message)
                self.send_header("Connection", "close")
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                if self.command != "HEAD":
                    self.wfile.write(body)

            def log_request(self, *args: Any, **kwargs: Any) -> None:
                pass

            def log_error(self, format: str, *args: Any) -> None:
                if not format.startswith("Request timed out"):  # an idle connection closed, as meant
                    super().log_error(format, *args)

        # Bind here, not in make_server: Werkzeug answers a bind failure with sys.exit(1).
        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        try:
            listener = socket.create_server((self.host.strip("[]"), self.port), family=family, backlog=128)
        except OSError as err:
            raise ListenError(self._listen_failure(err)) from err
        try:
            self._server = make_server(
                self.host,
                listener.getsockname()[1],
                self._app(),
                threaded=True,
                request_handler=Quiet,
                fd=listener.fileno(),
            )
        finally:
            listener.close()  # the server holds its own duplicate of the socket
        self.port = int(self._server.port)
        self._hosts = reachable_hosts(self.host)
        self._thread = threading.Thread(target=self._server.serve_forever, name="web-rater", daemon=True)
        self._thread.start()
        out = self.output if self.output is not None else sys.stdout
        first, *others = self.urls
        print(f"Rate the rollouts in a browser: {first}", file=out, flush=True)
        for other in others:
            print(f"  or: {other}", file=out, flush=True)
        if self.token is not None:
            print(f"access token: {self.token}", file=out, flush=True)

    def _listen_failure(self, err: OSError) -> str:
        where = f"port {self.port} on {self.host}"
        if err.errno == errno.EADDRINUSE:
            return f"{where} is in use; pass port=0 for any free port, or another port"
        if err.errno == errno.EACCES:
            return f"{where} needs privileges this process lacks; pass port=0 for any free port, or one above 1023"
        if err.errno == errno.EADDRNOTAVAIL or isinstance(err, socket.gaierror):
            return f"cannot listen on {self.host}: it is not an address of this machine ({err.strerror or err})"
        return f"cannot listen on {where} ({err.strerror or err}); pass another port (0: any free one)"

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
    def _animation(self, rollout: Rollouts, rollout_id: int, store: RatingStore | None) -> bytes | None:
        if self.render is None:
            return None
        return render_animation(
            self.render,
            rollout,
            rollout_id=rollout_id,
            render_dir=self.render_dir,
            store=store,
            every=self.frames_every,
        )

    def ask(self, rollout: Rollouts, query: Query, *, store: RatingStore | None = None) -> float:
        """Show the question on the page and wait for its answer (``nan``: skipped)."""
        if self._server is None:
            self.start()
        media = self._animation(rollout, query.rollout_id, store)
        return self._wait(_Open(query, media, outcome_lines(rollout, self.outcome_names)), store)

    def ask_comparison(
        self, first: Rollouts, second: Rollouts, query: Query, *, store: RatingStore | None = None
    ) -> float:
        """Show both rollouts side by side and wait for the answer: 1 (left better), -1, 0 or ``nan`` (skipped)."""
        if self._server is None:
            self.start()
        current = _Open(
            query,
            self._animation(first, query.rollout_id, store),
            outcome_lines(first, self.outcome_names),
            second_media=self._animation(second, query.second_rollout_id, store),
            second_features=outcome_lines(second, self.outcome_names),
        )
        return self._wait(current, store)

    def _wait(self, current: _Open, store: RatingStore | None) -> float:
        query = current.query
        with self._cond:
            self._store = store
            self._open = current
            self._last = query
            self._media = {}
            if current.media is not None:
                self._media[(query.query_id, "left")] = current.media
            if current.second_media is not None:
                self._media[(query.query_id, "right")] = current.second_media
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
        for a rating question, ``{"query_id": int, "answer": "left" | "right" | "equal"}`` for a
        comparison question, or ``{"query_id": int, "skip": true}`` (``skip`` a JSON boolean,
        never with a value or an answer). The answer is committed to the store before the
        reply; refused answers change nothing.
        """
        if not isinstance(payload, dict):
            return 400, {"error": "the answer must be a JSON object with query_id and value (or skip)"}
        qid = payload.get("query_id")
        if isinstance(qid, bool) or not isinstance(qid, int):
            return 400, {"error": f"query_id must be an integer; got {_short(qid)}"}
        unknown = sorted(set(payload) - set(_ANSWER_KEYS))
        if unknown:
            return 400, {
                "error": f"the answer has unknown fields {_short(unknown)}; it takes query_id and value (a comparison: "
                "answer), or skip; nothing changed"
            }
        skip = payload.get("skip", False)
        if not isinstance(skip, bool):  # not 1 or 0: a skip is meant or it is not
            return 400, {"error": f"skip must be true or false; got {_short(skip)}; nothing changed"}
        if "value" in payload and "answer" in payload:
            return 400, {
                "error": "an answer gives a value (a rating) or an answer (a comparison), not both; nothing changed"
            }
        if skip and ("value" in payload or "answer" in payload):
            return 400, {"error": "an answer skips or gives a value, not both; nothing changed"}
        with self._cond:
            current = self._open
            if current is None or current.query.query_id != qid:
                if qid in self._closed_queries:
                    reason = f"question {qid} is closed: it was answered already"
                elif current is None:
                    reason = f"question {qid} is not open: no question is open now"
                else:
                    reason = f"question {qid} is not open: the open question is {current.query.query_id}"
                return 409, {"error": reason + "; nothing changed"}
            comparison = current.query.is_comparison
            if skip:
                value = math.nan
            elif comparison:
                said = payload.get("answer")
                if "answer" not in payload:
                    return 400, {
                        "error": f"question {qid} compares two rollouts: the answer needs answer 'left', 'right' or "
                        "'equal' (or skip); nothing changed"
                    }
                if not isinstance(said, str) or said not in COMPARISON_ANSWERS:
                    return 400, {
                        "error": f"answer must be 'left', 'right' or 'equal'; got {_short(said)}; nothing changed"
                    }
                value = COMPARISON_ANSWERS[said]
            else:
                if "answer" in payload:
                    return 400, {
                        "error": f"question {qid} asks for a rating: the answer needs a value, not answer; "
                        "nothing changed"
                    }
                if "value" not in payload:
                    return 400, {"error": "the answer has no value; nothing changed"}
                try:
                    value = self.scale.parse(payload["value"])
                except ValueError as err:
                    return 400, {"error": f"{err}; nothing changed"}
            if self._store is not None:
                from rewardgp.raters.store import QueryClosedError

                commit = self._store.answer_comparison if comparison else self._store.answer
                try:
                    commit(qid, value, rater=self.name)
                except QueryClosedError as err:
                    return 409, {"error": str(err)}
                except ValueError as err:
                    return 400, {"error": f"{err}; nothing changed"}
            current.answer = value
            current.done.set()
            self._closed_queries.add(qid)
            self._open = None
            self._cond.notify_all()
        number = current.query.number
        if skip:
            message = f"Skipped question {number}."
        elif comparison:
            message = f"Saved '{_SAID[value]}' for question {number}."
        else:
            message = f"Saved {value:g} for question {number}."
        reply = {"ok": True, "message": message, "query_id": qid, "value": None if skip else value}
        if comparison:
            reply["answer"] = None if skip else payload["answer"]
        return 200, reply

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
        reference = current.query if current is not None else last
        asked = reference.number if reference is not None else 0
        question = None
        if current is not None:
            q = current.query
            question = {
                "query_id": q.query_id,
                "rollout_id": q.rollout_id,
                "iteration": q.iteration,
                "kind": q.kind,
                "number": q.number,
                "media": f"/media/{q.query_id}.gif" if current.media is not None else None,
                "features": current.features,
                "comparison": q.is_comparison,
            }
            if q.is_comparison:
                question["second_rollout_id"] = q.second_rollout_id
                question["second_media"] = (
                    f"/media/{q.query_id}-right.gif" if current.second_media is not None else None
                )
                question["second_features"] = current.second_features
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
        from werkzeug.exceptions import ClientDisconnected, HTTPException, RequestEntityTooLarge

        app = Flask("rewardgp.raters.web", static_folder=None)
        # One byte over: Werkzeug cuts a chunked body at the limit without a word, so a body that
        # reaches it is one that was too long (api_answer says so); a longer Content-Length is 413 at once.
        app.config["MAX_CONTENT_LENGTH"] = MAX_BODY_BYTES + 1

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

        @app.errorhandler(HTTPException)  # Flask's and Werkzeug's errors, JSON like ours
        def http_error(err: HTTPException) -> Response:
            code = err.code or 500
            if code == 413:
                message = f"the request's body is over {MAX_BODY_BYTES} bytes; an answer is one small JSON object"
            elif code == 404:
                message = f"there is nothing at {request.path}"
            elif code == 405:
                message = f"{request.method} is not allowed on {request.path}"
            elif code >= 500:
                message = "the rater failed on this request (its log says why)"
            else:
                message = f"{err.name}: {err.description}"
            response = refuse(code, message + ("; nothing changed" if code < 500 and request.method == "POST" else ""))
            if code == 405 and getattr(err, "valid_methods", None):
                response.headers["Allow"] = ", ".join(err.valid_methods)
            return response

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
            try:
                data = request.get_data(cache=False)
            except ClientDisconnected:  # Werkzeug's word for a read that timed out or a client gone
                return refuse(408, f"the answer did not arrive within {self.idle_timeout_s:g} s; nothing changed")
            if len(data) > MAX_BODY_BYTES:
                raise RequestEntityTooLarge()  # answered by http_error
            try:
                payload = parse_answer_body(data)
            except ValueError as err:
                return refuse(400, f"{err}; nothing changed")
            status, reply = self.submit(payload)
            response = jsonify(reply)
            response.status_code = status
            return response

        @app.get("/media/<int:query_id>.gif")
        def media(query_id: int) -> Response:
            return animation(query_id, "left")

        @app.get("/media/<int:query_id>-right.gif")
        def media_right(query_id: int) -> Response:
            return animation(query_id, "right")

        def animation(query_id: int, side: str) -> Response:
            with self._cond:
                data = self._media.get((query_id, side))
            if data is None:
                return refuse(404, f"no animation for question {query_id}" + (" (right)" if side == "right" else ""))
            # In pieces: the idle timeout bounds each send, so a slow link gets it per piece, not for the whole.
            pieces = (data[i : i + _SEND_BYTES] for i in range(0, len(data), _SEND_BYTES))
            response = Response(pieces, mimetype="image/gif")
            response.content_length = len(data)
            return response

        return app


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."
