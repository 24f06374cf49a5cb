// Job page: loads the job, keeps its state (`view`) and feeds it from the stream (replay first,
// then live), the in-flight tile poll and the action buttons. What is shown lives in the views:
// job-head.js (status, progress, ETA, actions), job-canvases.js (render + heatmap) and
// job-details.js (downloads, details). A progressive job renders by passes: its tiles come again with
// each pass and replace what is drawn (passes.js); once done it can be refined (job-refine.js), and the
// page then follows the rest of its event log.

import { api, ApiError } from "./api.js";
import { el, jobTitle, TERMINAL } from "./format.js";
import { serverEta } from "./eta.js";
import { canvasViews } from "./job-canvases.js";
import { detailsView } from "./job-details.js";
import { headView } from "./job-head.js";
import { refineView } from "./job-refine.js";
import { PassTracker } from "./passes.js";
import { JobStream } from "./stream.js";
import { health, markReachable, markUnreachable } from "./ui.js";

const LEASE_POLL = 400;

function notFound(root, jobId, message) {
  document.title = "Job not found · Tessera";
  root.replaceChildren(el("section", { class: "panel empty-page", id: "job-missing" },
    el("h1", { text: "Job not found" }),
    el("p", { class: "error-text", text: message || `There is no job ${jobId} on this server. It may have been deleted.` }),
    el("a", { class: "button", href: "/" }, "Back to jobs")));
}

/** The job record, retried while the server is unreachable; null (after showing so) if there is no such job. */
async function loadJob(root, jobId) {
  for (;;) {
    try {
      const job = await api(`/v1/jobs/${encodeURIComponent(jobId)}`);
      markReachable();
      return job;
    } catch (e) {
      if (!(e instanceof ApiError)) throw e;
      if (e.status === 404) { notFound(root, jobId); return null; }
      markUnreachable(e);
      root.replaceChildren(el("section", { class: "panel empty-page" },
        el("h1", { text: "Cannot load this job" }), el("p", { class: "error-text", text: e.message }),
        el("p", { class: "hint", text: "Retrying every few seconds…" })));
      await new Promise((r) => setTimeout(r, 2000));
    }
  }
}

/** The page's state for `job`: what the views draw from. */
function initialView(job) {
  const W = job.width, H = job.height, N = W * H, p = job.progress;
  return {
    W, H, status: job.status, error: job.error, tilesDone: p.tiles_done, tilesTotal: p.tiles_total,
    rays: p.rays, elapsed: p.elapsed, elapsedAt: performance.now(), eta: serverEta(p),
    maxSamples: null, samples: new Int32Array(N), capped: new Uint8Array(N), received: new Set(), duplicates: 0,
    tiles: [], leased: new Set(), sumSamples: 0, cappedCount: 0, pixelsSeen: 0, replaying: true,
    samplesSpent: p.samples,
    // a job by passes: the pass shown of each tile, the per-pixel error estimate (the canvases allocate it when a
    // tile carries one), its target and what it achieved (progress.error), the revision the page knows of (the
    // job record's) and the one the stream has reached (state events of a continue carry it)
    passes: Boolean(job.meta?.passes), tracker: new PassTracker(), errorPx: null, target: job.meta?.target_error ?? null,
    errStats: p.error ?? null, revision: job.revision || 0, streamRevision: 0,
  };
}

/** Cancel, delete and re-run (the head's buttons); "edit a copy" is a plain link to /?from=<id>. */
function wireActions(job, view, head, refresh) {
  const { cancel, del, rerun } = head.buttons;
  cancel.addEventListener("click", async () => {
    cancel.disabled = true;
    try {
      const j = await api(job.links.cancel, { method: "POST" });
      if (TERMINAL.has(j.status)) { view.status = j.status; refresh(); }
    } catch (e) {
      markUnreachable(e);
      head.message("error", `Could not cancel: ${e.message}`);
    } finally { cancel.disabled = false; }
  });
  del.addEventListener("click", async () => {
    if (!confirm(`Delete ${jobTitle(job)} and its images? This cannot be undone.`)) return;
    try { await api(job.links.self, { method: "DELETE" }); location.assign("/"); }
    catch (e) { head.message("error", `Could not delete: ${e.message}`); }
  });
  rerun.addEventListener("click", async () => {
    rerun.disabled = true;
    try {
      const scene = await api(`/v1/jobs/${encodeURIComponent(job.id)}/scene`);
      const body = { scene, priority: job.priority, tile_size: job.tile_size };
      if (job.name) body.name = job.name;
      if (job.aovs) body.aovs = true;
      if (job.denoise) body.denoise = true;
      if (job.meta?.time_limit) body.time_limit = job.meta.time_limit;
      const j = await api("/v1/jobs", { method: "POST", body });
      location.assign(j.links?.viewer || `/jobs/${j.id}`);
    } catch (e) {
      markUnreachable(e);
      head.message("error", `Could not re-run: ${e.message}`);
      rerun.disabled = false;
    }
  });
}

/** The page's views for `job` put in `root`: returns { head, pictures, details, refresh() (redraw what changes) }. */
function mountViews(root, job, view) {
  const head = headView(job, view);
  const pictures = canvasViews(view, job);
  const details = detailsView(job, view);
  root.replaceChildren(el("div", { class: "job-page" },
    el("nav", { class: "crumbs", "aria-label": "Breadcrumb" }, el("a", { href: "/" }, "← All jobs")),
    head.el,
    el("div", { class: "views" }, pictures.renderFigure, pictures.heatFigure),
    el("div", { class: "lower" }, details.downloadsPanel, details.detailsPanel)));
  const refresh = () => { head.update(); details.update(); pictures.drawOverlays(); };
  return { head, pictures, details, refresh };
}

/** The tile grid of `job` ({ index, x0, y0, x1, y1 } each); empty if it cannot be loaded. */
async function tileGrid(job) {
  try {
    return (await api(`/v1/jobs/${encodeURIComponent(job.id)}/tiles`)).map((t) => ({ index: t.index, x0: t.x0, y0: t.y0, x1: t.x1, y1: t.y1 }));
  } catch { return []; }
}

/**
 * The tiles in flight, polled into view.leased while the job runs (the stream carries finished tiles only):
 * returns { poll() (now, then every LEASE_POLL ms), stop() (and forget the tiles in flight), cancel() }.
 */
function leasePoller(job, view, refresh) {
  let timer = null;
  async function poll() {
    clearTimeout(timer);
    if (TERMINAL.has(view.status)) return;
    try {
      const leased = await api(`/v1/jobs/${encodeURIComponent(job.id)}/tiles?state=leased`);
      view.leased = new Set(leased.map((t) => t.index).filter((i) => view.passes || !view.received.has(i)));
      refresh();
    } catch (e) { /* the stream's reconnect logic reports outages */ }
    if (!TERMINAL.has(view.status)) timer = setTimeout(poll, LEASE_POLL);
  }
  return { poll, stop: () => { clearTimeout(timer); view.leased.clear(); }, cancel: () => clearTimeout(timer) };
}

/** Take a tile event into `view` and draw it; a pass of the tile already shown only counts as a duplicate. */
function applyTile(view, pictures, h, sec) {
  if (!view.tracker.take(h.index, h.pass ?? 0)) { view.duplicates++; return; }
  pictures.drawTile(h, sec);
  view.received.add(h.index);
  view.leased.delete(h.index);
  if (!view.tiles[h.index]) view.tiles[h.index] = { index: h.index, x0: h.x0, y0: h.y0, x1: h.x1, y1: h.y1 };
  // a job by passes counts the tiles that finished refining (a continue starts that count again)
  view.tilesDone = view.passes ? h.tiles_done ?? view.tilesDone : Math.max(view.tilesDone, h.tiles_done ?? view.received.size);
  view.tilesTotal = h.tiles_total ?? view.tilesTotal;
  if (h.job_rays !== undefined) view.rays = h.job_rays;
  if (h.job_samples !== undefined) view.samplesSpent = h.job_samples;
  if (h.elapsed !== undefined && h.elapsed !== null && !view.replaying) {
    view.elapsed = h.elapsed; view.elapsedAt = performance.now();
  }
  if (view.status === "queued") view.status = "running";
}

/** Take a state event into the page's view; the first of a continue's revision starts the job over. */
function applyState(page, h) {
  const { view } = page;
  if (h.revision !== undefined && h.revision > view.streamRevision) { // a continue: the job refines again
    view.streamRevision = h.revision;
    view.revision = Math.max(view.revision, h.revision);
    view.status = h.status; view.tilesDone = 0; view.error = null;
    page.head.message(null);
    page.leases.poll();
  } else if (!TERMINAL.has(view.status)) view.status = h.status;
  if (h.tiles_total) view.tilesTotal = h.tiles_total;
}

/** Take a progress event into `view`: counts, rays, samples, elapsed time and the server's estimate. */
function applyProgress(view, h) {
  view.replaying = false;
  // a terminal status comes with the final event, after the last tile: a progress snapshot taken while
  // the replay is still catching up must not say "done" with tiles still to come
  if (!TERMINAL.has(view.status) && !TERMINAL.has(h.status)) view.status = h.status;
  view.tilesDone = h.tiles_done; view.tilesTotal = h.tiles_total; view.rays = h.rays;
  if (h.samples !== undefined) view.samplesSpent = h.samples;
  view.elapsed = h.elapsed; view.elapsedAt = performance.now();
  view.eta = serverEta(h); // the server's estimate (renderer/eta.py), counted down until the next
  if (h.error !== undefined) view.errStats = h.error;
}

/** Take a final event: the job's end, or (continued since) the end of a revision, the stream followed on. */
function applyFinal(page, h) {
  const { view } = page;
  if (view.revision > view.streamRevision) { // the log goes on: the job was continued after this final
    view.tilesDone = h.tiles_done;
    page.stream.resume();
    return;
  }
  view.replaying = false;
  view.status = h.status; view.error = h.error;
  view.tilesDone = h.tiles_done; view.tilesTotal = h.tiles_total; view.rays = h.rays;
  if (h.samples !== undefined) view.samplesSpent = h.samples;
  refreshTimes(page);
  page.leases.stop();
  if (h.status === "done") page.pictures.showDenoised();
}

/** Returns the stream's onEvent for `page`: each known event taken into the view, then the views refreshed. */
function eventHandler(page) {
  return function onEvent(h, sec) {
    switch (h.kind) {
      case "state":
        applyState(page, h);
        break;
      case "tile":
        applyTile(page.view, page.pictures, h, sec);
        break;
      case "progress":
        applyProgress(page.view, h);
        break;
      case "final":
        applyFinal(page, h);
        break;
      case "error": // the server cannot go on with the stream (its store is damaged or failed)
        page.head.streamError(h.detail || "the server ended the stream");
        break;
      default:
        return;
    }
    page.refresh();
  };
}

/** Reload the finished job's record for its final times, error and samples; a continue seen meanwhile is followed. */
async function refreshTimes(page) {
  const { job, view } = page;
  try {
    const j = await api(`/v1/jobs/${encodeURIComponent(job.id)}`);
    view.elapsed = j.progress.elapsed; view.error = j.error ?? view.error;
    view.elapsedAt = performance.now();
    if (j.progress.error !== undefined) view.errStats = j.progress.error;
    view.samplesSpent = j.progress.samples ?? view.samplesSpent;
    view.target = j.meta?.target_error ?? view.target;
    // continued meanwhile (another client's Refine): follow it
    if ((j.revision || 0) > view.streamRevision) { view.revision = j.revision; page.stream.resume(); }
    page.refresh();
  } catch { /* keep what we have */ }
}

/** The Refine form (a done job by passes) and the head's Reconnect button, wired to follow the job's log on. */
function wireRefine(page) {
  const { job, view, head } = page;
  // Refine a done job by passes: POST .../continue; the stream then follows the new revision's events
  const refine = refineView(job, view, head.buttons.refine, {
    onContinued: (j) => {
      view.revision = j.revision;
      view.target = j.meta?.target_error ?? view.target;
      view.status = j.status; view.tilesDone = j.progress.tiles_done; view.eta = serverEta(j.progress);
      page.pictures.redrawHeat();
      page.stream.resume();
      page.leases.poll();
      page.refresh();
    },
  });
  head.el.append(refine.el);
  head.buttons.retry.addEventListener("click", () => { head.streamError(null); page.stream.resume(); });
}

/** Returns the job's event stream for `page`, started (replay from seq 0, then live). */
function openStream(root, page) {
  const { job, head } = page;
  const stream = new JobStream(job.id, {
    onEvent: eventHandler(page),
    onGone: (reason) => notFound(root, job.id, `The job is gone (${reason}).`),
    onSseClosed: async () => {
      try { await api(`/v1/jobs/${encodeURIComponent(job.id)}`); } catch (e) {
        if (e instanceof ApiError && e.status === 404) { stream.stop(); notFound(root, job.id, "The job is gone (deleted)."); }
      }
    },
    onConnection: (s, info) => {
      head.connection(s, info);
      if (s === "reconnecting" && info.attempt >= 2) health();
      if (s === "live") markReachable();
    },
  });
  return stream.start();
}

/** Show job `jobId` in `root` and keep it live until the page goes. */
export async function mountJob(root, jobId) {
  const job = await loadJob(root, jobId);
  if (!job) return;
  document.title = `${jobTitle(job)} · Tessera`;
  const view = initialView(job);
  // what the event handlers share; the stream is set once it is opened (no event comes before)
  const page = { job, view, ...mountViews(root, job, view), stream: null };
  page.leases = leasePoller(job, view, page.refresh);
  wireRefine(page);

  view.tiles = await tileGrid(job);
  page.pictures.setMode(page.pictures.mode());
  page.refresh();

  const stream = page.stream = openStream(root, page);
  if (!TERMINAL.has(view.status)) page.leases.poll();
  const tick = setInterval(() => { if (view.status === "running") page.head.update(); }, 250);

  wireActions(job, view, page.head, page.refresh);
  window.addEventListener("pagehide", () => { stream.stop(); clearInterval(tick); page.leases.cancel(); });
  window.tessera = { stream, view, job, setMode: page.pictures.setMode, setRender: page.pictures.setRender };
}
