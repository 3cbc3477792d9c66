// The rating page: polls the learner's state, shows the open question, sends answers.
// Every text is set with textContent: nothing from the server or the person becomes HTML.
"use strict";

(function () {
  const token = new URLSearchParams(window.location.search).get("token");
  const $ = (id) => document.getElementById(id);
  const form = $("form"), slider = $("slider"), input = $("value");
  const submit = $("submit"), skip = $("skip"), img = $("animation");
  let shown = null;      // query_id on display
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
    for (const el of [slider, input, submit, skip]) el.disabled = !on;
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
    if (q.media) {
      img.src = withToken(q.media);
      img.hidden = false;
    } else { // a task without a renderer: its outcome features are all there is to see
      img.hidden = true;
      img.removeAttribute("src");
      $("waiting").hidden = false;
      $("waiting").textContent = "No animation for this task: rate it by its outcome features below.";
      $("details").open = true;
    }
    showLegend(s.legend || []);
    $("legend").hidden = !q.media || !(s.legend || []).length;
    const mid = (s.scale.low + s.scale.high) / 2;
    const start = s.scale.step === null ? mid : s.scale.low + Math.round((mid - s.scale.low) / s.scale.step) * s.scale.step;
    slider.value = start;
    input.value = String(start);
    $("meta").textContent = "Question " + q.number + " · rollout " + q.rollout_id + " · iteration " + q.iteration +
      " · " + q.kind;
    const body = $("features").tBodies[0];
    body.replaceChildren();
    for (const [name, value] of q.features) {
      const row = body.insertRow();
      row.insertCell().textContent = name;
      row.insertCell().textContent = value;
    }
    if (!keepError) $("error").textContent = "";
    keepError = false;
    setEnabled(true);
    input.focus();
  }

  function showWaiting(s) {
    shown = null;
    form.dataset.queryId = "";
    setEnabled(false);
    img.hidden = true;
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
  poll();
})();
