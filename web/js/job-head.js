// Job page, the head: title, status badge, connection state, actions (cancel, delete, re-run,
// edit a copy), the progress bar, the statistics line (rays/s, elapsed, ETA, in flight) and the
// failure/cancellation message. A progressive job by passes adds its pass, the error it achieved and the
// Refine button (job-refine.js).

import { count, duration, el, jobTitle, TERMINAL } from "./format.js";
import { countdown, etaText } from "./eta.js";
import { errorText } from "./passes.js";
import { progressBar } from "./progress.js";

/**
 * The head's elements for `job`: returns { root, badge, cancel, del, rerun, refine, clone, retry, bar, pctText,
 * tilesText, raysText, elapsedText, etaEl, flightText, passText, achievedText, spentText, connText, messageEl,
 * streamText, streamEl }.
 */
function headParts(job, view) {
  const badge = el("span", { id: "state", class: "badge", role: "status" });
  const cancel = el("button", { type: "button", id: "cancel", class: "danger" }, "Cancel");
  const del = el("button", { type: "button", id: "delete", class: "ghost", hidden: true }, "Delete");
  const rerun = el("button", { type: "button", id: "rerun", class: "ghost", title: "Submit the same scene again as a new job" }, "Re-run");
  const refine = el("button", { type: "button", id: "refine", class: "ghost", hidden: true, "aria-expanded": "false",
    "aria-controls": "refine-form", title: "Refine this finished job further: a tighter target error, more samples or more time" }, "Refine…");
  const clone = el("a", { id: "clone", class: "button ghost", href: `/?from=${encodeURIComponent(job.id)}`,
    title: "Open this job's scene in the editor" }, "Edit a copy");
  const bar = progressBar({ id: "progress" });
  const pctText = el("span", { id: "percent", class: "stat strong" });
  const tilesText = el("span", { id: "tiles", class: "stat" });
  const raysText = el("span", { id: "rays", class: "stat" });
  const elapsedText = el("span", { id: "elapsed", class: "stat" });
  const etaEl = el("span", { id: "eta", class: "stat eta-range" });
  const flightText = el("span", { id: "in-flight", class: "stat muted" });
  const passText = el("span", { id: "pass", class: "stat", hidden: !view.passes,
    title: "Passes over the whole frame: pass 0 covers every tile, each later pass refines the pixels still above the target" });
  const achievedText = el("span", { id: "achieved", class: "stat", hidden: !view.passes,
    title: "The per-pixel error estimate over the frame (progress.error)" });
  const spentText = el("span", { id: "spent", class: "stat muted" });
  const connText = el("span", { id: "connection", class: "conn" });
  const messageEl = el("div", { id: "job-message", class: "job-message", role: "alert", hidden: true });
  // the server ended the stream with an error event: why, and a way to try again (the stream does not retry)
  const streamText = el("span", { id: "stream-error-text" });
  const retry = el("button", { type: "button", id: "stream-retry", class: "ghost" }, "Reconnect");
  const streamEl = el("div", { id: "stream-error", class: "job-message error", role: "alert", hidden: true }, streamText, " ", retry);

  const root = el("section", { class: "panel job-head" },
    el("div", { class: "title-row" },
      el("h1", { id: "job-title", text: jobTitle(job) }), badge,
      el("span", { class: "spacer" }), connText, cancel, del, refine, rerun, clone),
    el("div", { class: "progress-row" }, bar.el),
    el("div", { class: "stats" }, pctText, tilesText, passText, raysText, spentText, elapsedText, etaEl, flightText),
    el("div", { class: "stats", hidden: !view.passes }, achievedText),
    messageEl, streamEl);
  return { root, badge, cancel, del, rerun, refine, clone, retry, bar, pctText, tilesText, raysText, elapsedText, etaEl,
    flightText, passText, achievedText, spentText, connText, messageEl, streamText, streamEl };
}

/** The seconds the job has run (counted on from the server's last figure while it runs); null if not known. */
function currentElapsed(view) {
  if (view.elapsed === null || view.elapsed === undefined) return null;
  if (view.status === "running") return view.elapsed + (performance.now() - view.elapsedAt) / 1000;
  return view.elapsed;
}

/** Show the remaining-time estimate in `etaEl`: the server's last one, counted down since (web/js/eta.js). */
function updateEta(etaEl, view) {
  const st = view.status;
  const est = TERMINAL.has(st) ? null : countdown(view.eta);
  etaEl.dataset.mid = est ? est.mid.toFixed(3) : "";
  etaEl.dataset.lo = est ? est.lo.toFixed(3) : "";
  etaEl.dataset.hi = est ? est.hi.toFixed(3) : "";
  if (st === "done") etaEl.textContent = `finished in ${duration(view.elapsed)}`;
  else if (TERMINAL.has(st)) etaEl.textContent = "";
  else etaEl.textContent = etaText(est, duration);
  etaEl.title = est ? "the server's estimate from the measured cost of the finished work (the range: about 95% "
  + "confidence)" : "shown once a few batches of tiles are done";
}

/** Show the progress bar and the statistics (percent, tiles, rays/s, elapsed, ETA, in flight, passes, spent). */
function updateStats(p, view) {
  const st = view.status;
  const total = view.tilesTotal || 0, done = view.tilesDone || 0;
  const pct = total ? Math.floor((done / total) * 100) : 0;
  p.bar.set(done, total, st);
  p.pctText.textContent = `${pct}%`;
  p.tilesText.textContent = `${done} / ${total} tiles`;
  // the same counts as numbers, for scripts that wait on a state of the page (the browser tests)
  p.tilesText.dataset.done = String(done);
  p.tilesText.dataset.total = String(total);
  const el_ = currentElapsed(view);
  p.raysText.textContent = view.rays && el_ ? `${count(view.rays / el_)} rays/s` : "— rays/s";
  p.raysText.title = `${view.rays.toLocaleString()} rays so far`;
  p.elapsedText.textContent = st === "done" ? "" : el_ !== null ? `elapsed ${duration(el_)}` : st === "queued" ? "waiting for a worker" : "";
  updateEta(p.etaEl, view);
  const inflight = view.passes ? view.leased.size : [...view.leased].filter((i) => !view.received.has(i)).length;
  p.flightText.textContent = !TERMINAL.has(st) && inflight ? `${inflight} in flight` : "";
  p.flightText.dataset.count = String(TERMINAL.has(st) ? 0 : inflight);
  updatePasses(p, view);
  const px = view.W * view.H;
  p.spentText.textContent = view.samplesSpent
    ? `${count(view.samplesSpent)} samples (${(view.samplesSpent / px).toFixed(1)} a pixel) · ${count(view.rays)} rays` : "";
  p.spentText.dataset.samples = String(view.samplesSpent || 0);
  p.spentText.dataset.rays = String(view.rays || 0);
}

// what the page shows of a job by passes, as words and (for scripts and the browser tests) as numbers
function updatePasses(p, view) {
  if (!view.passes) return;
  const t = view.tracker;
  p.passText.textContent = t.pass < 0 ? "pass —" : t.covered < view.tilesTotal
    ? `pass ${t.pass} · ${t.covered} / ${view.tilesTotal} tiles shown` : `pass ${t.pass}`;
  Object.assign(p.passText.dataset, { pass: String(t.pass), covered: String(t.covered), total: String(view.tilesTotal),
    refinements: String(t.refinements), revision: String(view.streamRevision) });
  p.achievedText.textContent = errorText(view.errStats, view.target);
  p.achievedText.hidden = !view.errStats;
  const e = view.errStats;
  Object.assign(p.achievedText.dataset, { mean: e ? String(e.mean) : "", p95: e ? String(e.p95) : "",
    atTarget: e ? String(e.at_target) : "", target: String(view.target) });
}

/** Show the stream's connection state `s` ("connecting", "live", ...) in `connText`, and how it is carried. */
function showConnection(connText, s, info = {}) {
  connText.dataset.state = s;
  connText.dataset.transport = info.transport || connText.dataset.transport || "";
  const via = info.transport === "sse" ? " (SSE)" : "";
  connText.textContent = { connecting: "connecting…", live: `live${via}`, reconnecting: "reconnecting…", closed: "",
    failed: "stream ended" }[s] ?? s;
  connText.title = s === "reconnecting" ? `connection lost; retry ${info.attempt}` : info.transport === "sse"
    ? "WebSockets are blocked on the way to the server: following the job over Server-Sent Events" : "";
}

/**
 * The head panel for `view` (job.js). Returns { el, update(), message(kind, text), connection(state, info),
 * streamError(text), buttons: { cancel, del, rerun, clone, refine, retry } }.
 */
export function headView(job, view) {
  const p = headParts(job, view);
  const { badge, cancel, del, refine, messageEl, streamEl, streamText } = p;

  /** Show a message of `kind` ("error", "warn") under the head; no text hides it. */
  function message(kind, text) {
    messageEl.hidden = !text;
    messageEl.className = `job-message ${kind}`;
    messageEl.textContent = text || "";
  }

  /** Show everything the head says of `view` as it is now. */
  function update() {
    const st = view.status;
    badge.className = `badge status-${st}`;
    badge.textContent = st;
    badge.dataset.status = st;
    document.body.dataset.jobStatus = st;
    updateStats(p, view);
    cancel.hidden = TERMINAL.has(st);
    refine.hidden = !(view.passes && st === "done");
    del.hidden = !TERMINAL.has(st);
    if (st === "failed") message("error", `This job failed: ${view.error || "no reason recorded"}`);
    else if (st === "cancelled") {
      message("warn", `This job was cancelled after ${view.tilesDone || 0} of ${view.tilesTotal || 0} tiles.`);
    }
  }

  /** Show (or with no text, hide) why the live stream ended. */
  function streamError(text) {
    streamEl.hidden = !text;
    const still = TERMINAL.has(view.status) ? "" : " The job itself may still be rendering.";
    streamText.textContent = text ? `The live view stopped: ${text}.${still}` : "";
  }

  return { el: p.root, update, message, connection: (s, info) => showConnection(p.connText, s, info), streamError,
    buttons: { cancel, del, rerun: p.rerun, clone: p.clone, refine, retry: p.retry } };
}
