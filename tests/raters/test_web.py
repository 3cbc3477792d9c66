"""The web rater: its HTTP boundary (bad answers, token, host) and a real run rated in Chromium."""

import http.client
import io
import json
import math
import os
import re
import shutil
import threading
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch

from rewardgp.active import ActiveConfig
from rewardgp.experiments.active import ActiveExperiment
from rewardgp.experiments.active import run as run_active
from rewardgp.raters.asker import ask
from rewardgp.raters.store import RatingStore
from rewardgp.raters.web import STATIC, WebRater, is_loopback
from rewardgp.tasks.base import Rollouts

ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = ROOT / "test-artifacts" / "web_rater"
CHROMIUM, CHROMEDRIVER = Path("/usr/bin/chromium"), Path("/usr/bin/chromedriver")


# ---------------------------------------------------------------------------- helpers
def request(rater, method, path, body=None, *, headers=None, raw=None):
    conn = http.client.HTTPConnection("127.0.0.1", rater.port, timeout=10)
    headers = dict(headers or {})
    data = raw
    if body is not None:
        data = json.dumps(body)
        headers.setdefault("Content-Type", "application/json")
    conn.request(method, path, body=data, headers=headers)
    response = conn.getresponse()
    payload = response.read()
    conn.close()
    kind = response.getheader("Content-Type", "")
    return response.status, (json.loads(payload) if "json" in kind else payload), response


def toy_rollouts(n=2):
    g = torch.Generator().manual_seed(0)
    return Rollouts(
        contexts=torch.rand(n, 2, generator=g, dtype=torch.float64),
        parameters=torch.randn(n, 3, generator=g, dtype=torch.float64),
        outcomes=torch.randn(n, 3, generator=g, dtype=torch.float64),
    )


def wait_for(predicate, timeout=20.0, what="a condition"):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture
def asking(tmp_path):
    """A web rater on loopback with a store, and a learner thread waiting on two questions."""
    store = RatingStore(tmp_path / "ratings.sqlite")
    batch = toy_rollouts()
    store.record_rollouts(batch, rollout_ids=[0, 1], iteration=0)
    rater = WebRater(port=0, poll_ms=100, output=io.StringIO())
    rater.start()
    result = {}

    def learner():
        try:
            result["values"] = ask(store, rater, batch, rollout_ids=[0, 1], iteration=0, kind="initial")
        except BaseException as err:  # surfaced by the test
            result["error"] = err

    thread = threading.Thread(target=learner, daemon=True)
    thread.start()
    yield rater, store, thread, result
    rater.close()
    thread.join(timeout=5)
    store.close()


def open_question(rater, *, after: int | None = None):
    """The open question (with ``after``: the first one whose id is not ``after``)."""

    def get():
        status, state, _ = request(rater, "GET", "/api/state")
        question = state["question"] if status == 200 and state["status"] == "open" else None
        return None if question is None or question["query_id"] == after else question

    return wait_for(get, what="an open question")


# ---------------------------------------------------------------------------- the HTTP boundary
def test_bad_answers_are_refused_with_a_clear_error_and_change_nothing(asking):
    rater, store, thread, result = asking
    q = open_question(rater)
    qid = q["query_id"]
    before = store.snapshot()
    bad = [
        ({"query_id": qid, "value": "11"}, 400, r"scale 0 \.\. 10; got 11"),
        ({"query_id": qid, "value": -0.5}, 400, r"scale 0 \.\. 10"),
        ({"query_id": qid, "value": "abc"}, 400, "must be a number"),
        ({"query_id": qid, "value": "nan"}, 400, "must be a number"),
        ({"query_id": qid, "value": ""}, 400, "must be a number"),
        ({"query_id": qid, "value": True}, 400, "must be a number"),
        ({"query_id": qid, "value": None}, 400, "must be a number"),
        ({"query_id": qid, "value": [5]}, 400, "must be a number"),
        ({"query_id": qid}, 400, "has no value"),
        ({"query_id": qid, "skip": "yes"}, 400, "skip must be true or false"),
        ({"query_id": str(qid), "value": 5}, 400, "query_id must be an integer"),
        ({"query_id": 999, "value": 5}, 409, "question 999 is not open"),
        ({"query_id": qid + 1, "value": 5}, 409, f"question {qid + 1} is not open"),  # the next, not yet asked
        ([qid, 5], 400, "JSON object"),
    ]
    for body, code, message in bad:
        status, reply, _ = request(rater, "POST", "/api/answer", body)
        assert status == code and re.search(message, reply["error"]), (body, status, reply)
        assert store.snapshot() == before and open_question(rater)["query_id"] == qid
    for raw, headers, code, message in [
        (f"query_id={qid}&value=5", {"Content-Type": "application/x-www-form-urlencoded"}, 415, "as JSON"),
        ("{not json", {"Content-Type": "application/json"}, 400, "not valid JSON"),
        (json.dumps({"query_id": qid, "value": 5}), {"Content-Type": "application/json", "Origin": "http://evil.example"}, 403, "other sites"),
        (json.dumps({"query_id": qid, "value": 5}), {"Content-Type": "application/json", "Host": "evil.example"}, 400, "loopback"),
    ]:  # fmt: skip
        status, reply, _ = request(rater, "POST", "/api/answer", raw=raw, headers=headers)
        assert status == code and message in reply["error"], (raw, headers, status, reply)
        assert store.snapshot() == before
    assert not result and thread.is_alive()  # the learner still waits

    status, reply, _ = request(rater, "POST", "/api/answer", {"query_id": qid, "value": " 7.5"})
    assert status == 200 and reply["message"] == "Saved 7.5 for question 1."
    assert store.rating(qid).value == 7.5 and store.rating(qid).rater == "web"
    # The learner goes on and asks its next question; once it waits for that answer the store
    # is still, and a replayed answer to the first must change nothing.
    second = open_question(rater, after=qid)
    after = store.snapshot()
    status, reply, _ = request(rater, "POST", "/api/answer", {"query_id": qid, "value": 7.5})  # replayed
    assert status == 409 and "closed: it was answered already" in reply["error"]
    assert store.snapshot() == after

    assert second["query_id"] != qid and second["number"] == 2
    status, reply, _ = request(rater, "POST", "/api/answer", {"query_id": second["query_id"], "skip": True})
    assert status == 200 and reply["message"] == "Skipped question 2."
    thread.join(timeout=10)
    assert "error" not in result
    values = result["values"].tolist()
    assert values[0] == 7.5 and math.isnan(values[1])
    assert [q.status for q in store.queries()] == ["answered", "skipped"]


def test_the_token_is_required_where_it_is_set(tmp_path):
    rater = WebRater(port=0, require_token=True, output=io.StringIO())
    rater.start()
    try:
        assert rater.url.endswith(f"?token={rater.token}") and len(rater.token) >= 24
        for headers in ({}, {"X-Rater-Token": "wrong-token-123"}):
            status, reply, _ = request(rater, "GET", "/api/state", headers=headers)
            assert status == 401 and "access token" in reply["error"]
        status, reply, _ = request(rater, "GET", "/api/state", headers={"X-Rater-Token": rater.token})
        assert status == 200 and reply["status"] == "waiting"
        status, page, response = request(rater, "GET", f"/?token={rater.token}")
        assert status == 200 and b"rater.js" in page
        assert "script-src 'self'" in response.getheader("Content-Security-Policy")
        assert request(rater, "GET", "/")[0] == 401
        assert request(rater, "GET", "/static/rater.js")[0] == 200  # no secret in the page's code
        status, reply, _ = request(rater, "POST", "/api/answer", {"query_id": 1, "value": 5})
        assert status == 401
    finally:
        rater.close()


def test_only_loopback_without_an_explicit_option():
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost") and is_loopback("127.0.0.2")
    assert not any(is_loopback(h) for h in ("0.0.0.0", "192.168.1.2", "example.org", "::"))
    with pytest.raises(ValueError, match="not a loopback address.*allow_remote=True"):
        WebRater(host="0.0.0.0")
    remote = WebRater(host="0.0.0.0", allow_remote=True)  # not started: nothing listens
    assert remote.token is not None and len(remote.token) >= 24
    assert WebRater(host="0.0.0.0", allow_remote=True).token != remote.token
    assert WebRater().token is None
    with pytest.raises(ValueError, match="not started"):
        remote.url  # noqa: B018
    with pytest.raises(ValueError, match="port must be"):
        WebRater(port=70000)
    with pytest.raises(ValueError, match="legend colours"):
        WebRater(legend=[("red;background:url(x)", "via point")])


def test_the_page_never_turns_text_into_html():
    """The page's code sets text only through textContent, and loads no inline script."""
    js = (STATIC / "rater.js").read_text()
    html = (STATIC / "index.html").read_text()
    for sink in ("innerHTML", "outerHTML", "insertAdjacentHTML", "document.write", "eval(", "new Function"):
        assert sink not in js
    assert "textContent" in js
    assert not re.search(r"<script(?![^>]*\bsrc=)", html) and not re.search(r"\son[a-z]+=", html)


# ---------------------------------------------------------------------------- the browser test
@pytest.fixture
def chromium(tmp_path):
    """Debian's headless Chromium through Selenium and /usr/bin/chromedriver (never a downloaded browser)."""
    missing = [str(p) for p in (CHROMIUM, CHROMEDRIVER) if not p.exists()]
    if missing:
        pytest.skip(
            f"browser test skipped, not passed: {', '.join(missing)} not found "
            "(apt-get install -y chromium chromium-driver; .ci/run does so)"
        )
    webdriver = pytest.importorskip("selenium.webdriver", reason="browser test skipped: selenium is not installed")
    from selenium.webdriver.chrome.service import Service

    os.environ.setdefault("SE_AVOID_STATS", "true")
    os.environ.setdefault("SE_OFFLINE", "true")
    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for flag in (
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--window-size=820,1000",
        f"--user-data-dir={tmp_path / 'chromium-profile'}",
    ):
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service(executable_path=str(CHROMEDRIVER)), options=options)
    driver.set_page_load_timeout(30)
    try:
        yield driver
    finally:
        driver.quit()


MARKER_PIXELS = """
const img = document.getElementById('animation');
if (!img.complete || img.naturalWidth === 0) return null;
const c = document.createElement('canvas');
c.width = img.naturalWidth; c.height = img.naturalHeight;
const ctx = c.getContext('2d'); ctx.drawImage(img, 0, 0);
const d = ctx.getImageData(0, 0, c.width, c.height).data;
let red = 0, green = 0, blue = 0;
for (let i = 0; i < d.length; i += 4) {
  const [r, g, b] = [d[i], d[i + 1], d[i + 2]];
  if (r > 150 && g < 90 && b < 90) red++;
  if (g > 100 && r < 90 && b < 90) green++;
  if (b > 100 && r < 120 && g < 150 && b > r + 40) blue++;
}
return [c.width, c.height, red, green, blue];
"""


def test_a_person_rates_a_short_real_run_in_chromium(tmp_path, chromium):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    from rewardgp.experiments.registry import marker_legend
    from rewardgp.tasks.via_point import ViaPointTask

    driver = chromium
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    task = ViaPointTask()
    config = ActiveConfig(
        rollouts_per_iteration=6,
        initial_ratings=2,
        max_queries_per_iteration=1,
        threshold=0.0,
        top_k=6,
        eval_rollouts=6,
    )
    rater = WebRater(
        render=task.render,
        outcome_names=task.outcome_names,
        legend=marker_legend(task),
        render_dir=tmp_path / "renders",
        port=0,
        poll_ms=150,
        output=io.StringIO(),
    )
    rater.start()
    seen = {}

    def keep(learner, stats):
        seen["learner"] = learner

    run = {}

    def learner_thread():
        try:
            experiment = ActiveExperiment(**asdict(config), seed=0, iterations=2, run_dir=str(tmp_path), oracle=False,
                                          progress=False, plot_every=0)  # fmt: skip
            run["summary"] = run_active(experiment, task=task, rater=rater, on_iteration=keep).summary.to_json()
        except BaseException as err:
            run["error"] = err

    thread = threading.Thread(target=learner_thread, daemon=True)
    thread.start()
    driver.get(rater.url)
    wait = WebDriverWait(driver, 60, poll_frequency=0.05)
    form = driver.find_element(By.ID, "form")
    value = driver.find_element(By.ID, "value")
    error = driver.find_element(By.ID, "error")
    status = driver.find_element(By.ID, "status")

    def next_question(previous):
        wait.until(lambda d: form.get_attribute("data-query-id") not in ("", previous))
        pixels = wait.until(lambda d: d.execute_script(MARKER_PIXELS))
        return form.get_attribute("data-query-id"), pixels

    def answer(text):
        value.clear()
        value.send_keys(text)
        driver.find_element(By.ID, "submit").click()

    answers = ["9", "1", "skip", "6"]
    submitted, round_trips, query_ids = [], [], []
    previous = None
    store = None
    for k, given in enumerate(answers, 1):
        qid, (width, height, red, green, blue) = next_question(previous)
        query_ids.append(int(qid))
        # The rendered rollout: a 320 x 240 MuJoCo frame with the via point (red), the goal (green), the arm (blue).
        assert (width, height) == (320, 240) and red > 30 and green > 30 and blue > 200, (red, green, blue)
        progress = driver.find_element(By.ID, "progress").text
        assert progress.startswith(f"Questions asked: {k}") and "at most" in progress
        legend = driver.find_element(By.ID, "legend").text
        assert "via point (pass it mid-way)" in legend and "goal (end there)" in legend
        driver.save_screenshot(str(ARTIFACTS / f"question_{k}.png"))
        if k == 1:
            store = RatingStore(tmp_path / "ratings.sqlite")  # a second connection, as a reader
            before = store.snapshot()
            for bad, message in [
                ("abc", "must be a number"),
                ("42", "must lie on the scale 0 .. 10; got 42"),
                ('<img src=x onerror="window.__pwned=1">', "must be a number"),
            ]:
                answer(bad)
                wait.until(lambda d, m=message: m in error.text)
                assert store.snapshot() == before and form.get_attribute("data-query-id") == qid
            assert "<img src=x" in error.text  # shown as text, not made into an element
            assert driver.execute_script("return window.__pwned === undefined")
            assert not driver.find_elements(By.CSS_SELECTOR, "img[src='x']")
            driver.save_screenshot(str(ARTIFACTS / "refused_answer.png"))
        start = time.perf_counter()
        if given == "skip":
            driver.find_element(By.ID, "skip").click()
            wait.until(lambda d, n=k: f"Skipped question {n}." in status.text)
            submitted.append(math.nan)
        else:
            answer(given)
            wait.until(lambda d, n=k, g=given: f"Saved {g} for question {n}." in status.text)
            submitted.append(float(given))
        round_trips.append(time.perf_counter() - start)
        previous = qid
        if k == 1:  # a replayed answer, sent as the page would: refused, nothing changes
            open_question(rater, after=int(qid))  # the learner has asked its next one and waits
            after = store.snapshot()
            reply = driver.execute_async_script(
                "const done = arguments[arguments.length - 1];"
                "fetch('/api/answer', {method: 'POST', headers: {'Content-Type': 'application/json'},"
                " body: JSON.stringify({query_id: Number(arguments[0]), value: 9})})"
                ".then(r => r.json().then(j => done([r.status, j.error])));",
                qid,
            )
            assert reply[0] == 409 and "closed" in reply[1]
            assert store.snapshot() == after

    thread.join(timeout=120)
    assert "error" not in run, run.get("error")
    closer = threading.Thread(target=rater.close, kwargs={"linger_s": 3.0})
    closer.start()
    wait.until(lambda d: "The run is finished" in driver.find_element(By.ID, "waiting").text)
    driver.save_screenshot(str(ARTIFACTS / "finished.png"))
    closer.join()

    # The ratings arrived in the store, in order, from the web, each with its animation on disk.
    stored = store.ratings()
    assert [r.query_id for r in stored] == query_ids
    assert np.array_equal([r.value for r in stored], submitted, equal_nan=True)
    assert {r.rater for r in stored} == {"web"}
    assert all(store.rendering(r.rollout_id)[0].exists() for r in stored)
    assert run["summary"]["queries"] == 4 and run["summary"]["ratings"] == 3
    # ... and they are what the GP was trained on: it ranks the rollout rated 9 above the one rated 1.
    learner = seen["learner"]
    outcomes, ratings = learner.library.rated_data()
    assert torch.equal(outcomes, store.training_data()[0]) and torch.equal(ratings, store.training_data()[1])
    assert sorted(ratings.tolist()) == [1.0, 6.0, 9.0]
    mean = learner.model.predict(outcomes)[0]
    assert mean[ratings == 9.0] > mean[ratings == 6.0] > mean[ratings == 1.0]
    store.close()
    (ARTIFACTS / "round_trips.json").write_text(json.dumps({"seconds": round_trips}))
    if os.environ.get("REWARDGP_KEEP_RUN"):
        shutil.copytree(tmp_path, ARTIFACTS / "run", dirs_exist_ok=True)


def test_the_trainer_makes_the_human_raters(tmp_path):
    from _toy import ToyTask

    from rewardgp.experiments.active import ActiveExperiment as ActiveRewardTrainerConfig
    from rewardgp.experiments.registry import make_rater
    from rewardgp.raters.human import RatingScale
    from rewardgp.raters.terminal import TerminalRater

    task = ToyTask()
    web = make_rater(ActiveRewardTrainerConfig(rater="web", port=0, run_dir=str(tmp_path)), task)
    assert isinstance(web, WebRater) and web.host == "127.0.0.1" and web.token is None
    assert web.scale == RatingScale(0.0, 10.0) and web.render_dir == tmp_path / "renders"
    marks = make_rater(ActiveRewardTrainerConfig(rater="terminal", rater_scale=[1, 5], rater_rounding=True), task)
    assert isinstance(marks, TerminalRater) and marks.scale == RatingScale(1.0, 5.0, 1.0)
    with pytest.raises(ValueError, match="allow_remote"):
        make_rater(ActiveRewardTrainerConfig(rater="web", host="0.0.0.0"), task)
    remote = make_rater(ActiveRewardTrainerConfig(rater="web", host="0.0.0.0", allow_remote=True), task)
    assert remote.token is not None
    with pytest.raises(ValueError, match="rater must be one of"):
        ActiveRewardTrainerConfig(rater="telepathy")


def test_a_stale_page_is_told_its_question_is_closed(asking, chromium):
    """Answered elsewhere (another tab) meanwhile: the page's answer is refused on the page, nothing changes."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    rater, store, _, _ = asking
    rater.poll_ms = 60_000  # the page looks once, then goes stale
    q = open_question(rater)
    driver = chromium
    driver.get(rater.url)
    wait = WebDriverWait(driver, 20, poll_frequency=0.05)
    form = driver.find_element(By.ID, "form")
    wait.until(lambda d: form.get_attribute("data-query-id") == str(q["query_id"]))
    assert driver.find_element(By.ID, "animation").get_attribute("hidden")  # this task renders nothing
    assert "o0" in driver.find_element(By.ID, "features").get_attribute("textContent")
    assert request(rater, "POST", "/api/answer", {"query_id": q["query_id"], "value": 4})[0] == 200  # the other tab
    open_question(rater, after=q["query_id"])  # the learner has asked its next one and waits
    before = store.snapshot()
    value = driver.find_element(By.ID, "value")
    value.clear()
    value.send_keys("9")
    driver.find_element(By.ID, "submit").click()
    error = driver.find_element(By.ID, "error")
    wait.until(lambda d: "closed: it was answered already; nothing changed" in error.text)
    assert store.snapshot() == before and store.rating(q["query_id"]).value == 4.0
    # ... and it moves on to the question that is open now, keeping the message up.
    wait.until(lambda d: form.get_attribute("data-query-id") not in ("", str(q["query_id"])))
    assert "closed" in error.text
    driver.save_screenshot(str(ARTIFACTS / "stale_page.png"))


# ---------------------------------------------------------------------------- comparisons
def coloured_render(rollouts, index, *, every):
    """Frames of one colour per rollout: by its first outcome, 1 red, -1 blue, 2 green."""
    colours = {1.0: (220, 30, 30), -1.0: (30, 30, 220), 2.0: (30, 200, 30)}
    colour = colours[float(rollouts.outcomes[index, 0])]
    return np.broadcast_to(np.array(colour, dtype=np.uint8), (2, 24, 32, 3)).copy()


@pytest.fixture
def comparing(tmp_path):
    """A web rater rendering rollouts, and a learner thread waiting on three comparisons, then a rating."""
    from rewardgp.raters.asker import ask_comparisons

    store = RatingStore(tmp_path / "ratings.sqlite")
    batch = Rollouts(
        contexts=torch.zeros(3, 1, dtype=torch.float64),
        parameters=torch.zeros(3, 2, dtype=torch.float64),
        outcomes=torch.tensor([[1.0, 0.5], [-1.0, 0.25], [2.0, -0.5]], dtype=torch.float64),
    )
    store.record_rollouts(batch, rollout_ids=[0, 1, 2], iteration=0)
    rater = WebRater(port=0, poll_ms=100, render=coloured_render, render_dir=tmp_path / "renders", output=io.StringIO())
    rater.start()
    result = {}
    a, b = [0, 1, 2], [1, 2, 0]

    def learner():
        try:
            result["answers"] = ask_comparisons(
                store, rater, batch[a], batch[b], first_ids=a, second_ids=b, iteration=0, kind="query"
            )
            result["rating"] = ask(store, rater, batch[[0]], rollout_ids=[0], iteration=1, kind="query").item()
        except BaseException as err:
            result["error"] = err

    thread = threading.Thread(target=learner, daemon=True)
    thread.start()
    yield rater, store, thread, result
    rater.close()
    thread.join(timeout=5)
    store.close()


def test_a_comparison_is_answered_left_right_or_equal_and_committed_first(comparing):
    rater, store, thread, result = comparing
    q = open_question(rater)
    qid = q["query_id"]
    assert q["comparison"] and (q["rollout_id"], q["second_rollout_id"]) == (0, 1)
    assert q["features"][0] == ["o0", "1"] and q["second_features"][0] == ["o0", "-1"]
    # both animations are served, each the rendering of its own rollout
    for url, rid in ((q["media"], 0), (q["second_media"], 1)):
        status, gif, response = request(rater, "GET", url)
        assert status == 200 and response.getheader("Content-Type") == "image/gif"
        assert gif == (store.rendering(rid)[0]).read_bytes()
    assert request(rater, "GET", q["media"])[1] != request(rater, "GET", q["second_media"])[1]
    before = store.snapshot()
    for body, code, message in [
        ({"query_id": qid, "value": 5}, 400, "compares two rollouts: the answer needs answer 'left'"),
        ({"query_id": qid, "answer": "up"}, 400, "answer must be 'left', 'right' or 'equal'; got 'up'"),
        ({"query_id": qid, "answer": 1}, 400, "answer must be 'left'"),
        ({"query_id": qid, "answer": "left", "value": 5}, 400, "not both"),
        ({"query_id": qid, "answer": "left", "skip": True}, 400, "not both"),
        ({"query_id": qid, "answer": "left", "why": "x"}, 400, "unknown fields"),
        ({"query_id": qid + 1, "answer": "left"}, 409, "is not open"),
    ]:
        status, reply, _ = request(rater, "POST", "/api/answer", body)
        assert status == code and message in reply["error"], (body, status, reply)
        assert store.snapshot() == before
    for raw, headers, code, message in [
        (json.dumps({"query_id": qid, "answer": "left"}), {"Content-Type": "application/json", "Origin": "http://evil.example"}, 403, "other sites"),
        (json.dumps({"query_id": qid, "answer": "left"}), {"Content-Type": "application/json", "Host": "evil.example"}, 400, "loopback"),
        (f"query_id={qid}&answer=left", {"Content-Type": "application/x-www-form-urlencoded"}, 415, "as JSON"),
    ]:  # fmt: skip
        status, reply, _ = request(rater, "POST", "/api/answer", raw=raw, headers=headers)
        assert status == code and message in reply["error"]
        assert store.snapshot() == before
    assert not result and thread.is_alive()

    status, reply, _ = request(rater, "POST", "/api/answer", {"query_id": qid, "answer": "right"})
    assert status == 200 and reply["message"] == "Saved 'right better' for question 1." and reply["value"] == -1.0
    assert store.comparison(qid).answer == -1.0 and store.comparison(qid).rater == "web"  # committed before the reply
    second = open_question(rater, after=qid)
    status, reply, _ = request(rater, "POST", "/api/answer", {"query_id": qid, "answer": "left"})  # replayed
    assert status == 409 and "closed" in reply["error"] and store.comparison(qid).answer == -1.0
    assert request(rater, "POST", "/api/answer", {"query_id": second["query_id"], "answer": "equal"})[0] == 200
    third = open_question(rater, after=second["query_id"])
    assert request(rater, "POST", "/api/answer", {"query_id": third["query_id"], "skip": True})[1]["message"] == (
        "Skipped question 3."
    )
    rating = open_question(rater, after=third["query_id"])  # then a rating: no second rollout
    assert not rating["comparison"] and "second_media" not in rating and rating["media"] == "/media/4.gif"
    status, reply, _ = request(rater, "POST", "/api/answer", {"query_id": 4, "answer": "left"})
    assert status == 400 and "asks for a rating" in reply["error"]
    assert request(rater, "GET", "/media/4-right.gif")[0] == 404
    assert request(rater, "POST", "/api/answer", {"query_id": 4, "value": 3})[0] == 200
    thread.join(timeout=10)
    assert "error" not in result
    answers = [c.answer for c in result["answers"]]
    assert answers[:2] == [-1.0, 0.0] and math.isnan(answers[2]) and result["answers"] == store.comparisons()


def test_a_person_compares_side_by_side_in_chromium(comparing, chromium):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys
    from selenium.webdriver.support.ui import WebDriverWait

    rater, store, thread, result = comparing
    driver = chromium
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    driver.get(rater.url)
    wait = WebDriverWait(driver, 30, poll_frequency=0.05)
    compare = driver.find_element(By.ID, "compare")
    status = driver.find_element(By.ID, "status")
    colour = (
        "const img = document.getElementById(arguments[0]);"
        "if (!img.complete || img.naturalWidth === 0) return null;"
        "const c = document.createElement('canvas'); c.width = img.naturalWidth; c.height = img.naturalHeight;"
        "const ctx = c.getContext('2d'); ctx.drawImage(img, 0, 0);"
        "const d = ctx.getImageData(4, 4, 1, 1).data; const r = img.getBoundingClientRect();"
        "return [d[0], d[1], d[2], r.left, r.top];"
    )
    previous = ""
    actions = [("click", "left-better", "Saved 'left better' for question 1."),
               ("key", Keys.ARROW_RIGHT, "Saved 'right better' for question 2."),
               ("key", "=", "Saved 'about equal' for question 3.")]  # fmt: skip
    expected = [(220, 30, 30), (30, 30, 220), (30, 200, 30)]  # rollouts 0, 1, 2: red, blue, green
    for k, (how, what, said) in enumerate(actions):
        wait.until(lambda d, p=previous: compare.get_attribute("data-query-id") not in ("", p))
        previous = compare.get_attribute("data-query-id")
        left = wait.until(lambda d: d.execute_script(colour, "left-animation"))
        right = wait.until(lambda d: d.execute_script(colour, "right-animation"))
        # each shows its own rollout (pairs (0, 1), (1, 2), (2, 0)), side by side, the first on the left
        assert tuple(left[:3]) == expected[k] and tuple(right[:3]) == expected[(k + 1) % 3], (left, right)
        assert left[3] < right[3] and abs(left[4] - right[4]) < 2
        assert driver.find_element(By.ID, "form").get_attribute("hidden")  # no rating control for a comparison
        assert driver.find_element(By.ID, "progress").text.startswith(f"Questions asked: {k + 1}")
        if k == 0:
            driver.save_screenshot(str(ARTIFACTS / "comparison.png"))
        if how == "click":
            driver.find_element(By.ID, what).click()
        else:
            driver.find_element(By.TAG_NAME, "body").send_keys(what)
        wait.until(lambda d, s=said: s in status.text)
    # then a rating: the page shows the rating control again, one animation, no pair
    form = driver.find_element(By.ID, "form")
    wait.until(lambda d: form.get_attribute("data-query-id") == "4" and not form.get_attribute("hidden"))
    assert driver.find_element(By.ID, "pair").get_attribute("hidden") and compare.get_attribute("hidden")
    assert wait.until(lambda d: d.execute_script(colour, "animation"))[:3] == [220, 30, 30]
    driver.find_element(By.TAG_NAME, "body").send_keys("2")  # a comparison's key does nothing to a rating
    time.sleep(0.3)
    assert driver.find_element(By.ID, "error").text == "" and store.query(4).status == "open"
    value = driver.find_element(By.ID, "value")
    value.clear()
    value.send_keys("8")
    driver.find_element(By.ID, "submit").click()
    wait.until(lambda d: "Saved 8 for question 4." in status.text)
    thread.join(timeout=20)
    assert "error" not in result and [c.answer for c in store.comparisons()] == [1.0, -1.0, 0.0]
    assert result["rating"] == 8.0 and [r.value for r in store.ratings()] == [8.0]
