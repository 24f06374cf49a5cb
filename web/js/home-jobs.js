// Home page, the live job list: /v1/jobs polled every second, one row per job (thumbnail, title, tiles,
// progress bar, status, elapsed time), kept in the server's order and updated in place.

import { api, ApiError } from "./api.js";
import { ago, duration, el, jobTitle, TERMINAL } from "./format.js";
import { progressBar } from "./progress.js";
import { markReachable, markUnreachable } from "./ui.js";

const LIST_INTERVAL = 1000;
// a running job's thumbnail (the partial image) is fetched again at most this often
const THUMB_INTERVAL = 2000;

function thumbSrc(job) {
  // a continued job's final image changes at the same address: its revision in the URL makes it a new image to
  // the browser's image cache (which may not revalidate within a page)
  if (job.status === "done") return job.revision ? `${job.links.image_png}?rev=${job.revision}` : job.links.image_png;
  if (job.progress.tiles_done > 0) return `${job.links.image_png}?partial=1&n=${job.progress.tiles_done}`;
  return null;
}

function makeRow(job) {
  const img = el("img", { alt: "", width: "64", height: "48", decoding: "async" });
  img.addEventListener("error", () => { img.hidden = true; });
  img.addEventListener("load", () => { img.hidden = false; });
  const r = {
    li: el("li", { class: "job", dataset: { id: job.id } }),
    img, thumbAt: 0, thumbSrc: null,
    name: el("span", { class: "job-name" }),
    sub: el("span", { class: "job-sub" }),
    bar: progressBar({ mini: true }),
    badge: el("span", { class: "badge" }),
    pct: el("span", { class: "job-pct" }),
    elapsed: el("span", { class: "job-elapsed" }),
  };
  r.li.append(el("a", { class: "job-link", href: `/jobs/${encodeURIComponent(job.id)}` },
    el("span", { class: "thumb" }, img),
    el("span", { class: "job-main" }, r.name, r.sub, r.bar.el),
    el("span", { class: "job-side" }, r.badge, r.pct, r.elapsed)));
  return r;
}

function updateThumb(r, job) {
  const src = thumbSrc(job);
  const now = performance.now();
  if (src && src !== r.thumbSrc && (job.status === "done" || now - r.thumbAt > THUMB_INTERVAL || !r.thumbSrc)) {
    r.thumbSrc = src;
    r.thumbAt = now;
    r.img.src = src;
  }
  if (!src) r.img.hidden = true;
}

function updateRow(r, job) {
  const p = job.progress;
  const pct = Math.round((p.fraction || 0) * 100);
  r.li.dataset.status = job.status;
  r.name.textContent = jobTitle(job);
  r.name.title = job.id;
  r.sub.textContent = `${job.width} × ${job.height} · ${p.tiles_done}/${p.tiles_total} tiles · ${ago(job.created_at)}` +
    (job.status === "failed" && job.error ? ` · ${job.error}` : "");
  r.bar.set(p.tiles_done, p.tiles_total, job.status, `${jobTitle(job)}: ${pct}%`);
  r.badge.className = `badge status-${job.status}`;
  r.badge.textContent = job.status;
  r.pct.textContent = `${pct}%`;
  r.elapsed.textContent = p.elapsed !== null ? duration(p.elapsed) : job.status === "queued" ? "waiting" : "—";
  updateThumb(r, job);
}

function listText(data) {
  if (data.total === 0) return "No jobs yet. Pick an example and press Render.";
  const active = data.items.filter((j) => !TERMINAL.has(j.status)).length;
  const shown = data.total > data.items.length ? `showing the newest ${data.items.length} of ${data.total}`
    : `${data.total} job${data.total === 1 ? "" : "s"}`;
  return `${active ? `${active} active · ` : ""}${shown}`;
}

/** The jobs panel. Returns { el, refresh() }: refresh() loads the list now and then every second. */
export function jobList() {
  const rows = new Map();
  const list = el("ul", { id: "job-list", class: "job-list", "aria-label": "Jobs" });
  const note = el("p", { id: "job-list-note", class: "list-note", "aria-live": "polite" });
  const count = el("span", { class: "count", id: "jobs-count" });
  const panel = el("section", { class: "panel jobs-panel", "aria-labelledby": "jobs-title" },
    el("div", { class: "panel-head" }, el("h2", { id: "jobs-title" }, "Jobs ", count)), note, list);

  function show(data) {
    const seen = new Set();
    data.items.forEach((job, k) => {
      seen.add(job.id);
      let r = rows.get(job.id);
      if (!r) { r = makeRow(job); rows.set(job.id, r); }
      updateRow(r, job);
      if (list.children[k] !== r.li) list.insertBefore(r.li, list.children[k] || null);
    });
    for (const [id, r] of rows) if (!seen.has(id)) { r.li.remove(); rows.delete(id); }
    count.textContent = data.total ? String(data.total) : "";
    note.textContent = listText(data);
    note.className = "list-note";
  }

  let timer = null;
  async function refresh() {
    clearTimeout(timer);
    try {
      const data = await api("/v1/jobs?limit=50");
      markReachable();
      show(data);
    } catch (e) {
      // an answer this page cannot show (not an ApiError) is reported too, and the list keeps polling:
      // the next answer may be fine, and a list that silently stops updating looks like a stuck server
      if (e instanceof ApiError) markUnreachable(e);
      else console.error(e);
      note.textContent = `Could not load the jobs: ${e.message}`;
      note.className = "list-note error-text";
    } finally {
      timer = setTimeout(refresh, LIST_INTERVAL);
    }
  }

  return { el: panel, refresh };
}
