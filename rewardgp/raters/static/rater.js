// The rating page: polls the learner's state, shows the open question (a rating of one rollout, or a
// comparison of two side by side), sends answers.
// Every text is set with textContent: nothing from the server or the person becomes HTML.
"use strict";

(function () {
  const token = new URLSearchParams(window.location.search).get("token");
  const $ = (id) => document.getElementById(id);
  const form = $("form"), slider = $("slider"), input = $("value");
  const submit = $("submit"), skip = $("skip"), img = $("animation");
  const pair = $("pair"), compare = $("compare"), leftImg = $("left-animation"), rightImg = $("right-animation");
  const choices = { left: $("left-better"), equal: $("about-equal"), right: $("right-better") };
  const compareSkip = $("compare-skip");
  let shown = null;      // query_id on display
  let comparing = false; // the question on display is a comparison
  let sending = false;
  let keepError = false; // a refused answer's message stays up when the page moves on
  let pollMs = 500;

  function headers(extra) {
    const h = Object.assign({}, extra || {});
    if (token) h["X-Rater-Token"] = token;
    return h;
  }

  function withToken(url) {
    return token ? url + (url.includes("?") ? "&" : "?") + "token=" + encodeURIComponent(token) : url;
  }

  function setEnabled(on) {
    for (const el of [slider, input, submit, skip]) el.disabled = !on || comparing;
    for (const el of [choices.left, choices.equal, choices.right, compareSkip]) el.disabled = !on || !comparing;
  }

  function showImage(el, url) {
    if (url) {
      el.src = withToken(url);
      el.hidden = false;
    } else {
      el.hidden = true;
      el.removeAttribute("src");
    }
  }

  function showFeatures(q) {
    const body = $("features").tBodies[0];
    body.replaceChildren();
    if (q.comparison) {
      const head = body.insertRow();
      for (const text of ["", "left", "right"]) head.insertCell().textContent = text;
    }
    q.features.forEach(([name, value], i) => {
      const row = body.insertRow();
      row.insertCell().textContent = name;
      row.insertCell().textContent = value;
      if (q.comparison) row.insertCell().textContent = q.second_features[i][1];
    });
  }

  function progressText(s) {
    let text = "Questions asked: " + s.asked;
    if (s.expected !== null) text += " · the learner expects about " + s.expected + " in all";
    if (s.at_most !== null) text += " (at most " + s.at_most + ")";
    return text;
  }

  function showScale(scale) {
    slider.min = scale.low;
    slider.max = scale.high;
    slider.step = scale.step === null ? "any" : scale.step;
    $("low-label").textContent = scale.low + " worst";
    $("high-label").textContent = scale.high + " best";
    $("scale-text").textContent = "(" + scale.low + " .. " + scale.high +
      (scale.step === null ? "" : ", steps of " + scale.step) + ")";
  }

  function showLegend(legend) {
    const box = $("legend");
    box.replaceChildren();
    for (const [colour, text] of legend) {
      const dot = document.createElement("span");
      dot.className = "dot";
      dot.style.background = colour; // checked as #rrggbb by the server
      const label = document.createElement("span");
      label.textContent = text;
      box.append(dot, label);
    }
  }

  function showQuestion(s) {
    const q = s.question;
    shown = q.query_id;
    form.dataset.queryId = String(q.query_id);
    $("waiting").hidden = true;
    comparing = Boolean(q.comparison);
    form.hidden = comparing;
    compare.hidden = !comparing;
    compare.dataset.queryId = comparing ? String(q.query_id) : "";
    document.querySelector("main").classList.toggle("wide", comparing);
    $("details-summary").textContent = comparing ? "Details of these rollouts" : "Details of this rollout";
    if (comparing) {
      img.hidden = true;
      img.removeAttribute("src");
      pair.hidden = false;
      showImage(leftImg, q.media);
      showImage(rightImg, q.second_media);
      $("left-caption").textContent = "Left: rollout " + q.rollout_id;
      $("right-caption").textContent = "Right: rollout " + q.second_rollout_id;
      if (!q.media && !q.second_media) {
        $("waiting").hidden = false;
        $("waiting").textContent = "No animation for this task: compare them by their outcome features below.";
        $("details").open = true;
      }
    } else if (q.media) {
      img.src = withToken(q.media);
      img.hidden = false;
    } else { // a task without a renderer: its outcome features are all there is to see
      img.hidden = true;
      img.removeAttribute("src");
      $("waiting").hidden = false;
      $("waiting").textContent = "No animation for this task: rate it by its outcome features below.";
      $("details").open = true;
    }
    if (!comparing) pair.hidden = true;
    showLegend(s.legend || []);
    $("legend").hidden = !(q.media || q.second_media) || !(s.legend || []).length;
    const mid = (s.scale.low + s.scale.high) / 2;
    const start = s.scale.step === null ? mid : s.scale.low + Math.round((mid - s.scale.low) / s.scale.step) * s.scale.step;
    slider.value = start;
    input.value = String(start);
    const which = comparing
      ? "rollout " + q.rollout_id + " (left) vs rollout " + q.second_rollout_id + " (right)"
      : "rollout " + q.rollout_id;
    $("meta").textContent = "Question " + q.number + " · " + which + " · iteration " + q.iteration + " · " + q.kind;
    showFeatures(q);
    if (!keepError) $("error").textContent = "";
    keepError = false;
    setEnabled(true);
    if (comparing) choices.equal.focus(); else input.focus();
  }

  function showWaiting(s) {
    shown = null;
    form.dataset.queryId = "";
    setEnabled(false);
    img.hidden = true;
    pair.hidden = true;
    compare.dataset.queryId = "";
    $("legend").hidden = true;
    $("waiting").hidden = false;
    $("waiting").textContent = s.status === "finished"
      ? "The run is finished. Thank you!"
      : "Waiting for the learner's next question…";
  }

  // Fetch the learner's state once and show it; true when the run is over.
  async function refresh() {
    try {
      const r = await fetch("/api/state", { headers: headers(), cache: "no-store" });
      const s = await r.json();
      if (!r.ok) throw new Error(s.error || r.statusText);
      $("title").textContent = s.title;
      document.title = s.title;
      pollMs = s.poll_ms || pollMs;
      showScale(s.scale);
      $("progress").textContent = progressText(s);
      if (s.status === "open" && s.question) {
        if (shown !== s.question.query_id && !sending) showQuestion(s);
      } else if (!sending) {
        showWaiting(s);
      }
      return s.status === "finished";
    } catch (err) {
      $("progress").textContent = "Cannot reach the learner (" + err.message + "); retrying…";
      return false;
    }
  }

  async function poll() {
    if (!(await refresh())) window.setTimeout(poll, pollMs);
  }

  async function send(body) {
    if (shown === null || sending) return;
    sending = true;
    $("error").textContent = "";
    $("status").textContent = "Sending…";
    try {
      const r = await fetch("/api/answer", {
        method: "POST",
        headers: headers({ "Content-Type": "application/json" }),
        body: JSON.stringify(Object.assign({ query_id: shown }, body)),
      });
      const reply = await r.json();
      if (r.ok) {
        $("status").textContent = reply.message;
        showWaiting({ status: "waiting" });
      } else {
        $("status").textContent = "";
        $("error").textContent = reply.error || ("refused (" + r.status + ")");
        if (r.status === 409) { // the question on display is no longer open: show what is
          keepError = true;
          shown = null;
        }
      }
    } catch (err) {
      $("status").textContent = "";
      $("error").textContent = "Could not send the answer: " + err.message;
    } finally {
      sending = false;
    }
    if (keepError) refresh();
  }

  slider.addEventListener("input", () => { input.value = slider.value; });
  input.addEventListener("input", () => {
    const v = Number(input.value);
    if (input.value.trim() !== "" && Number.isFinite(v)) slider.value = v;
  });
  form.addEventListener("submit", (e) => { e.preventDefault(); send({ value: input.value }); });
  skip.addEventListener("click", () => send({ skip: true }));
  for (const [answer, button] of Object.entries(choices)) button.addEventListener("click", () => send({ answer }));
  compareSkip.addEventListener("click", () => send({ skip: true }));
  const KEYS = { "1": "left", ArrowLeft: "left", "2": "right", ArrowRight: "right", "=": "equal" };
  document.addEventListener("keydown", (e) => {
    if (!comparing || shown === null || sending || e.altKey || e.ctrlKey || e.metaKey) return;
    if (e.target instanceof HTMLInputElement) return;
    if (KEYS[e.key]) {
      e.preventDefault();
      send({ answer: KEYS[e.key] });
    } else if (e.key === "s" || e.key === "S") {
      e.preventDefault();
      send({ skip: true });
    }
  });
  poll();
})();
