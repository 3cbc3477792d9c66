"""The web rater's edges: bodies too big, too deep or too long in digits, loose skips, a busy
port, idle connections and a wildcard host (issue 13, item 5).

Every refusal must be JSON with a message, and leave the store as it was; the learner still
waits for its question, and a good answer afterwards still arrives.
"""

import http.client
import io
import json
import math
import re
import socket
import threading
import time
from urllib.parse import urlsplit

import numpy as np
import pytest
import torch

from rewardgp.raters import web
from rewardgp.raters.feedback import Query
from rewardgp.raters.human import gif_bytes
from rewardgp.raters.store import RatingStore
from rewardgp.raters.web import MAX_BODY_BYTES, WebRater, is_loopback
from rewardgp.tasks.base import Rollouts


def one_rollout():
    g = torch.Generator().manual_seed(0)
    return Rollouts(
        contexts=torch.rand(1, 2, generator=g, dtype=torch.float64),
        parameters=torch.randn(1, 3, generator=g, dtype=torch.float64),
        outcomes=torch.randn(1, 3, generator=g, dtype=torch.float64),
    )


class Asking:
    """A web rater on loopback with one question open in its store, and the learner waiting on it."""

    def __init__(self, tmp_path, **options):
        self.store = RatingStore(tmp_path / "ratings.sqlite")
        batch = one_rollout()
        self.store.record_rollouts(batch, rollout_ids=[0], iteration=0)
        stored = self.store.open_query(0, iteration=0, kind="initial")
        self.qid = stored.query_id
        question = Query(query_id=self.qid, rollout_id=0, iteration=0, kind="initial", number=stored.number)
        self.rater = WebRater(port=0, output=io.StringIO(), **options)
        self.rater.start()
        self.result = {}

        def learner():
            try:
                self.result["value"] = self.rater.ask(batch[0], question, store=self.store)
            except BaseException as err:  # surfaced by the test
                self.result["error"] = err

        self.thread = threading.Thread(target=learner, daemon=True)
        self.thread.start()
        end = time.monotonic() + 20
        while self.rater.state()["status"] != "open":
            assert time.monotonic() < end, "the question never opened"
            time.sleep(0.01)
        self.before = self.store.snapshot()

    def post(self, raw, *, headers=None, chunked=False, method="POST", path="/api/answer"):
        """``(status, headers, JSON reply)`` of one request with the body ``raw`` (bytes or text)."""
        conn = http.client.HTTPConnection("127.0.0.1", self.rater.port, timeout=20)
        raw = raw.encode() if isinstance(raw, str) else raw
        sent = {"Content-Type": "application/json", **(headers or {})}
        if chunked:
            pieces = [raw[i : i + 1024] for i in range(0, len(raw), 1024)]
            conn.request(method, path, body=iter(pieces), headers=sent, encode_chunked=True)
        else:
            conn.request(method, path, body=raw, headers=sent)
        response = conn.getresponse()
        body = response.read()
        conn.close()
        assert "application/json" in response.getheader("Content-Type", ""), (response.status, body[:200])
        return response.status, response, json.loads(body)

    def assert_refused(self, raw, code, message, **options):
        status, _, reply = self.post(raw, **options)
        assert status == code and re.search(message, reply["error"]), (raw[:80], status, reply)
        assert self.store.snapshot() == self.before
        assert self.rater.state()["status"] == "open" and not self.result  # the learner still waits

    def assert_answered(self, value):
        """A good answer still goes through after the refusals, and reaches the store and the learner."""
        status, _, reply = self.post(json.dumps({"query_id": self.qid, "value": value}))
        assert status == 200, reply
        self.thread.join(timeout=10)
        assert self.result == {"value": value} and self.store.rating(self.qid).value == value

    def close(self):
        self.rater.close()
        self.thread.join(timeout=5)
        self.store.close()


@pytest.fixture
def asking(tmp_path):
    setup = Asking(tmp_path)
    yield setup
    setup.close()


def answer(qid, **fields):
    return json.dumps({"query_id": qid, **fields})


def literal(*pairs):
    """A JSON object written out from ``(key, literal text)`` pairs: what json.dumps cannot write."""
    return "{" + ", ".join(f'"{key}": {text}' for key, text in pairs) + "}"


# ---------------------------------------------------------------------------- bodies
def test_a_401_digit_integer_is_refused_with_json_400(asking):
    q = asking.qid
    for raw in (
        literal(("query_id", q), ("value", "9" * 401)),  # float() of it overflows
        literal(("query_id", q), ("value", "-" + "9" * 401)),
        literal(("query_id", "1" * 401), ("value", 5)),
        literal(("query_id", q), ("value", "1" * 21)),
    ):
        asking.assert_refused(raw, 400, r"an integer of \d+ digits; at most 20 are taken; nothing changed")
    # ... and a caller of submit() with such a Python int gets the same kind of answer, not an OverflowError.
    status, reply = asking.rater.submit({"query_id": q, "value": 10**401})
    assert status == 400 and "309 digits or more" in reply["error"] and asking.store.snapshot() == asking.before
    asking.assert_answered(7.0)


def test_deep_nesting_is_refused_with_json_not_a_recursion_error(asking):
    deep = "[" * 100_000 + "]" * 100_000
    asking.assert_refused(deep, 413, f"over {MAX_BODY_BYTES} bytes")
    # Deep enough to make json.loads recurse past Python's limit, small enough to pass the size limit.
    for raw in ("[" * 1500 + "]" * 1500, answer(asking.qid, value=[[[[[5]]]]]), '{"a":' * 600 + "1" + "}" * 600):
        assert len(raw) <= MAX_BODY_BYTES
        asking.assert_refused(raw, 400, "nests more than 4 levels deep")
    # Brackets inside a string are text, not nesting: refused for what they are.
    asking.assert_refused(answer(asking.qid, value="[[[[[[[["), 400, "must be a number on the scale")
    asking.assert_answered(3.0)


def test_an_oversized_body_is_refused_with_json_413_and_the_limit_is_exact(asking):
    q = asking.qid
    big = answer(q, value=5, note="x" * 1_000_000)  # a good answer, padded
    asking.assert_refused(big, 413, f"over {MAX_BODY_BYTES} bytes; an answer is one small JSON object")
    asking.assert_refused(big, 413, f"over {MAX_BODY_BYTES} bytes", chunked=True)  # no Content-Length
    over = answer(q, value=5).ljust(MAX_BODY_BYTES + 1)  # JSON allows the trailing spaces
    asking.assert_refused(over, 413, f"over {MAX_BODY_BYTES} bytes")
    asking.assert_refused(over, 413, f"over {MAX_BODY_BYTES} bytes", chunked=True)
    at_limit = answer(q, value=5).ljust(MAX_BODY_BYTES)
    status, _, reply = asking.post(at_limit, chunked=True)
    assert status == 200 and reply["value"] == 5.0
    asking.thread.join(timeout=10)
    assert asking.store.rating(q).value == 5.0


def test_skip_is_taken_only_as_a_json_boolean(asking):
    q = asking.qid
    for skip in (1, 0, 1.0, "true", None, [True]):
        asking.assert_refused(answer(q, skip=skip), 400, "skip must be true or false; got .*; nothing changed")
    asking.assert_refused(answer(q, skip=0, value=5), 400, "skip must be true or false; got 0")
    asking.assert_answered(4.0)


def test_a_skip_with_a_value_is_refused(asking):
    q = asking.qid
    asking.assert_refused(answer(q, skip=True, value=9), 400, "skips or gives a value, not both; nothing changed")
    asking.assert_refused(answer(q, skip=True, value=None), 400, "not both")
    status, _, reply = asking.post(answer(q, skip=False, value=9))
    assert status == 200 and reply["message"] == "Saved 9 for question 1."
    asking.thread.join(timeout=10)
    assert asking.result == {"value": 9.0} and asking.store.rating(q).value == 9.0


def test_a_plain_skip_still_skips(asking):
    status, _, reply = asking.post(answer(asking.qid, skip=True))
    assert status == 200 and reply["message"] == "Skipped question 1." and reply["value"] is None
    asking.thread.join(timeout=10)
    assert math.isnan(asking.result["value"]) and asking.store.query(asking.qid).status == "skipped"


def test_an_answer_is_strict_json(asking):
    q = asking.qid
    for raw, message in [
        (literal(("query_id", q), ("value", 11), ("value", 5)), "gives 'value' twice"),  # which one would count?
        (literal(("query_id", 999), ("query_id", q), ("value", 5)), "gives 'query_id' twice"),
        (literal(("query_id", q), ("value", "NaN")), "NaN is not a JSON number"),
        (literal(("query_id", q), ("value", "-Infinity")), "-Infinity is not a JSON number"),
        (answer(q, value=5, comment="great"), r"unknown fields \['comment'\]"),
        (answer(q, value=5).encode("utf-16"), "not UTF-8"),
        (b'{"query_id": 1, "value": "\xff"}', "not UTF-8"),
        (answer(q, value=5) + "]", "not valid JSON: Extra data"),
        ("", "not valid JSON: Expecting value"),
    ]:
        asking.assert_refused(raw, 400, message)
    asking.assert_answered(6.5)


def test_error_pages_are_json(asking):
    status, response, reply = asking.post(answer(asking.qid, value=5), method="PUT")
    assert (
        status == 405
        and reply["error"] == "PUT is not allowed on /api/answer"
        and "POST" in response.getheader("Allow")
    )
    status, _, reply = asking.post(b"", method="GET")
    assert status == 405 and "GET is not allowed" in reply["error"]
    status, _, reply = asking.post(answer(asking.qid, value=5), path="/api/nothing")
    assert status == 404 and reply["error"] == "there is nothing at /api/nothing; nothing changed"
    status, _, reply = asking.post(answer(asking.qid, value=5), path="/api/state")
    assert status == 405 and "POST is not allowed on /api/state" in reply["error"]
    # Below Flask, http.server's own refusals (a request it cannot parse) are JSON too.
    with socket.create_connection(("127.0.0.1", asking.rater.port), timeout=20) as conn:
        conn.sendall(b"GET / HTTP/1.1\r\n" + b"X-Filler: y\r\n" * 200 + b"\r\n")
        head, _, body = read_all(conn).partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 431") and b"application/json" in head
    assert json.loads(body) == {"error": "Too many headers"}
    assert asking.store.snapshot() == asking.before
    asking.assert_answered(2.0)


# ---------------------------------------------------------------------------- the server
def test_a_busy_port_raises_the_projects_error_before_anything_starts(capfd):
    first = WebRater(port=0, output=io.StringIO())
    first.start()
    try:
        printed = io.StringIO()
        second = WebRater(port=first.port, output=printed)
        with pytest.raises(ValueError, match=rf"^port {first.port} on 127\.0\.0\.1 is in use; pass port=0") as err:
            second.start()
        assert isinstance(err.value, web.ListenError)  # a ValueError, as the rater's other argument errors
        assert printed.getvalue() == "" and "Address already in use" not in capfd.readouterr().err
        with pytest.raises(ValueError, match="not started"):
            second.url  # noqa: B018
        elsewhere = WebRater(host="203.0.113.7", allow_remote=True, port=0, output=printed)  # TEST-NET-3
        with pytest.raises(web.ListenError, match=r"^cannot listen on 203\.0\.113\.7: it is not an address of this"):
            elsewhere.start()
        conn = http.client.HTTPConnection("127.0.0.1", first.port, timeout=20)  # the first is undisturbed
        conn.request("GET", "/api/state")
        assert conn.getresponse().status == 200
        conn.close()
    finally:
        first.close()


def read_all(conn):
    """Everything the server sends until it closes the connection (a generous bound, not a timing)."""
    conn.settimeout(30)
    out = b""
    while chunk := conn.recv(65536):
        out += chunk
    return out


def test_idle_connections_are_closed_and_do_not_block_an_answer(tmp_path):
    setup = Asking(tmp_path, idle_timeout_s=2.0)
    try:
        port = setup.rater.port
        silent = [socket.create_connection(("127.0.0.1", port)) for _ in range(100)]
        half_head = socket.create_connection(("127.0.0.1", port))
        half_head.sendall(f"POST /api/answer HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n".encode())
        half_body = socket.create_connection(("127.0.0.1", port))
        half_body.sendall(
            f"POST /api/answer HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Type: application/json\r\n"
            f'Content-Length: 100\r\n\r\n{{"query_id": {setup.qid}, "va'.encode()
        )
        setup.assert_answered(8.0)  # while they all hang on
        for conn in [*silent, half_head]:
            assert read_all(conn) == b""  # closed by the server, having said nothing
            conn.close()
        head, _, body = read_all(half_body).partition(b"\r\n\r\n")
        half_body.close()
        assert head.startswith(b"HTTP/1.1 408") and "did not arrive within 2 s" in json.loads(body)["error"]
    finally:
        setup.close()


def test_the_idle_timeout_is_checked():
    assert WebRater().idle_timeout_s == 30.0
    for bad in (0, -1.0, math.nan, math.inf, True, "30"):
        with pytest.raises(ValueError, match="idle_timeout_s must be a positive number of seconds"):
            WebRater(idle_timeout_s=bad)


def test_a_wildcard_host_prints_addresses_another_machine_can_open():
    printed = io.StringIO()
    rater = WebRater(host="0.0.0.0", allow_remote=True, port=0, output=printed)
    rater.start()
    try:
        urls = re.findall(r"http://\S+", printed.getvalue())
        assert urls
        for url in urls:
            parts = urlsplit(url)
            assert parts.hostname not in ("0.0.0.0", "::") and not is_loopback(parts.hostname), url
            assert parts.port == rater.port and parts.query == f"token={rater.token}"
        assert urls == rater.urls and rater.url == urls[0]
        parts = urlsplit(rater.url)  # and it is this machine: the page answers there
        conn = http.client.HTTPConnection(parts.hostname, parts.port, timeout=20)
        conn.request("GET", f"/api/state?{parts.query}")
        assert conn.getresponse().status == 200
        conn.close()
    finally:
        rater.close()


def test_a_machine_without_an_outside_address_is_named_by_its_host_name(monkeypatch):
    class NoRoute(socket.socket):
        def connect(self, address):
            raise OSError("network is unreachable")

    loopback_only = [(socket.AF_INET, socket.SOCK_STREAM, 6, "", ("127.0.1.1", 0))]
    monkeypatch.setattr(web.socket, "socket", NoRoute)
    monkeypatch.setattr(web.socket, "getaddrinfo", lambda *args, **kwargs: loopback_only)
    monkeypatch.setattr(web.socket, "gethostname", lambda: "rater")
    monkeypatch.setattr(web.socket, "getfqdn", lambda name="": "rater.lab.example")
    assert web.reachable_hosts("0.0.0.0") == ["rater.lab.example"]
    assert web.reachable_hosts("192.168.1.7") == ["192.168.1.7"]  # a named address is itself
    monkeypatch.setattr(
        web.socket, "getaddrinfo", lambda *a, **k: [(socket.AF_INET6, socket.SOCK_STREAM, 6, "", (a, 0, 0, 0)) for a in ("fe80::1%eth0", "fd00::7")]
    )  # fmt: skip
    assert web.reachable_hosts("::") == ["fd00::7"]  # a link-local address needs a zone no browser elsewhere has


def test_an_animation_larger_than_one_send_arrives_whole(tmp_path):
    """The GIF is sent in pieces (each with its own idle timeout), under its one Content-Length."""
    frames = np.random.default_rng(0).integers(0, 256, size=(12, 96, 128, 3), dtype=np.uint8)  # noise: no compression
    setup = Asking(tmp_path, render=lambda rollouts, index, every=2: frames)
    try:
        conn = http.client.HTTPConnection("127.0.0.1", setup.rater.port, timeout=20)
        conn.request("GET", f"/media/{setup.qid}.gif")
        response = conn.getresponse()
        body = response.read()
        conn.close()
        expected = gif_bytes(frames)
        assert len(expected) > 3 * 64 * 1024
        assert response.status == 200 and response.getheader("Content-Type") == "image/gif"
        assert int(response.getheader("Content-Length")) == len(body) and body == expected
        assert response.getheader("Transfer-Encoding") is None
    finally:
        setup.close()
