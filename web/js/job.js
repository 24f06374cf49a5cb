// Job view: the render and heatmap canvases filled tile by tile from the stream (replay first,
// then live), progress, in-flight tiles, cancel/delete and downloads.

import { api, ApiError } from "./api.js";
import { count, duration, el, jobTitle, TERMINAL } from "./format.js";
import { CAPPED_RGB, colourize, grayOf, paletteOf } from "./heatmap.js";
import { JobStream } from "./stream.js";
import { health, markReachable, markUnreachable } from "./ui.js";

const MODE_KEY = "tessera.heatmap";
const LEASE_POLL = 400;

function notFound(root, jobId, message) {
  document.title = "Job not found · Tessera";
  root.replaceChildren(el("section", { class: "panel empty-page", id: "job-missing" },
    el("h1", { text: "Job not found" }),
    el("p", { class: "error-text", text: message || `There is no job ${jobId} on this server. It may have been deleted.` }),
    el("a", { class: "button", href: "/" }, "Back to jobs")));
}

export async function mountJob(root, jobId) {
  let job;
  for (;;) {
    try {
      job = await api(`/v1/jobs/${encodeURIComponent(jobId)}`);
      markReachable();
      break;
    } catch (e) {
      if (!(e instanceof ApiError)) throw e;
      if (e.status === 404) { notFound(root, jobId); return; }
      markUnreachable(e);
      root.replaceChildren(el("section", { class: "panel empty-page" },
        el("h1", { text: "Cannot load this job" }), el("p", { class: "error-text", text: e.message }),
        el("p", { class: "hint", text: "Retrying every few seconds…" })));
      await new Promise((r) => setTimeout(r, 2000));
    }
  }
  const W = job.width, H = job.height;
  const N = W * H;
  const links = job.links;
  document.title = `${jobTitle(job)} · Tessera`;

  // ---------------------------------------------------------------- DOM
  const badge = el("span", { id: "state", class: "badge", role: "status" });
  const cancelBtn = el("button", { type: "button", id: "cancel", class: "danger" }, "Cancel");
  const deleteBtn = el("button", { type: "button", id: "delete", class: "ghost", hidden: true }, "Delete");
  const fill = el("div", { class: "fill" });
  const bar = el("div", { id: "progress", class: "progress", role: "progressbar", "aria-valuemin": "0",
    "aria-valuemax": "100", "aria-valuenow": "0", "aria-label": "Tiles rendered" }, fill);
  const tilesText = el("span", { id: "tiles", class: "stat" });
  const pctText = el("span", { id: "percent", class: "stat strong" });
  const raysText = el("span", { id: "rays", class: "stat" });
  const etaText = el("span", { id: "eta", class: "stat" });
  const elapsedText = el("span", { id: "elapsed", class: "stat" });
  const flightText = el("span", { id: "in-flight", class: "stat muted" });
  const connText = el("span", { id: "connection", class: "conn" });
  const message = el("div", { id: "job-message", class: "job-message", role: "alert", hidden: true });

  const render = el("canvas", { id: "render", width: String(W), height: String(H), "aria-label": `Render, ${W} by ${H} pixels` });
  const heat = el("canvas", { id: "heatmap", width: String(W), height: String(H), "aria-label": "Supersampling heatmap: camera rays per pixel" });
  const renderOv = el("canvas", { class: "overlay", "aria-hidden": "true" });
  const heatOv = el("canvas", { class: "overlay", "aria-hidden": "true" });
  const wrapR = el("div", { class: "canvas-wrap" }, render, renderOv);
  const wrapH = el("div", { class: "canvas-wrap" }, heat, heatOv);
  for (const w of [wrapR, wrapH]) w.style.aspectRatio = `${W} / ${H}`;
  const pixelated = W < 480;
  if (pixelated) for (const c of [render, heat]) c.classList.add("pixelated");

  let mode = (() => { try { return localStorage.getItem(MODE_KEY) === "palette" ? "palette" : "gray"; } catch { return "gray"; } })();
  const grayBtn = el("button", { type: "button", id: "heatmap-gray", "aria-pressed": "false" }, "Grayscale");
  const palBtn = el("button", { type: "button", id: "heatmap-palette", "aria-pressed": "false" }, "Palette");
  const seg = el("div", { class: "segmented", role: "group", "aria-label": "Heatmap colours" }, grayBtn, palBtn);
  const legendBar = el("canvas", { class: "legend-bar", width: "256", height: "1", "aria-hidden": "true" });
  const legendTicks = el("div", { class: "legend-ticks" });
  const legendKeys = el("div", { class: "legend-keys" });
  const legendTitle = el("div", { class: "legend-title" });
  const legend = el("div", { id: "legend", class: "legend" }, legendTitle, legendBar, legendTicks, legendKeys);
  const heatStats = el("p", { id: "heat-stats", class: "hint" });
  const pixelInfo = el("p", { id: "pixel-info", class: "pixel-info", "aria-live": "off" }, " ");

  const dl = (id, label, key, note) => el("a", { id, class: "download", dataset: { key }, title: note }, label);
  const downloads = [
    dl("dl-png", "Image PNG", "image_png", "8-bit sRGB"),
    dl("dl-exr", "Image EXR", "image_exr", "linear float RGB + exact samples channel"),
    dl("dl-ppm", "Image PPM", "image_ppm", "8-bit sRGB"),
    dl("dl-heatmap-png", "Heatmap PNG", "heatmap_png", "false colour, capped pixels red"),
    dl("dl-heatmap-exr", "Heatmap EXR", "heatmap_exr", "exact rays per pixel"),
  ];
  const dlNote = el("p", { id: "downloads-note", class: "hint" });

  const facts = el("dl", { class: "facts", id: "facts" });

  root.replaceChildren(el("div", { class: "job-page" },
    el("nav", { class: "crumbs", "aria-label": "Breadcrumb" }, el("a", { href: "/" }, "← All jobs")),
    el("section", { class: "panel job-head" },
      el("div", { class: "title-row" },
        el("h1", { id: "job-title", text: jobTitle(job) }), badge,
        el("span", { class: "spacer" }), connText, cancelBtn, deleteBtn),
      el("div", { class: "progress-row" }, bar),
      el("div", { class: "stats" }, pctText, tilesText, raysText, elapsedText, etaText, flightText),
      message),
    el("div", { class: "views" },
      el("figure", { class: "panel view" },
        el("figcaption", {}, el("h2", { text: "Render" }), el("span", { class: "muted", text: `${W} × ${H}` })),
        wrapR,
        el("p", { class: "hint", id: "render-hint", text: "Tiles appear as workers finish them. Blue outline: being rendered now; dashed: waiting for a worker." })),
      el("figure", { class: "panel view" },
        el("figcaption", {}, el("h2", { text: "Supersampling heatmap" }), seg),
        wrapH, legend, heatStats, pixelInfo)),
    el("div", { class: "lower" },
      el("section", { class: "panel downloads", "aria-labelledby": "dl-title" },
        el("h2", { id: "dl-title", text: "Downloads" }), el("div", { class: "download-row" }, downloads), dlNote),
      el("section", { class: "panel", "aria-labelledby": "facts-title" },
        el("h2", { id: "facts-title", text: "Details" }), facts))));

  const rctx = render.getContext("2d");
  const hctx = heat.getContext("2d");

  // ---------------------------------------------------------------- state
  const view = {
    W, H, status: job.status, error: job.error, tilesDone: job.progress.tiles_done, tilesTotal: job.progress.tiles_total,
    rays: job.progress.rays, elapsed: job.progress.elapsed, eta: job.progress.eta, elapsedAt: performance.now(),
    maxSamples: null, samples: new Int32Array(N), capped: new Uint8Array(N), received: new Set(), duplicates: 0,
    tiles: [], leased: new Set(), sumSamples: 0, cappedCount: 0, pixelsSeen: 0, replaying: true,
  };

  // ---------------------------------------------------------------- drawing
  function drawHeatTile(x0, y0, w, h) {
    const img = hctx.createImageData(w, h);
    const s = new Int32Array(w * h), c = new Uint8Array(w * h);
    for (let y = 0; y < h; y++) {
      const row = (y0 + y) * W + x0;
      s.set(view.samples.subarray(row, row + w), y * w);
      c.set(view.capped.subarray(row, row + w), y * w);
    }
    colourize(s, c, view.maxSamples || 1, mode, img.data);
    hctx.putImageData(img, x0, y0);
  }

  function redrawHeat() {
    hctx.clearRect(0, 0, W, H);
    for (const t of view.tiles.length ? view.tiles : []) {
      if (view.received.has(t.index)) drawHeatTile(t.x0, t.y0, t.x1 - t.x0, t.y1 - t.y0);
    }
  }

  function sizeOverlay(canvas, wrap) {
    const r = wrap.getBoundingClientRect();
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(r.width * dpr)), h = Math.max(1, Math.round(r.height * dpr));
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
  }

  let ovQueued = false;
  function drawOverlays() {
    if (ovQueued) return;
    ovQueued = true;
    requestAnimationFrame(() => {
      ovQueued = false;
      for (const [c, wrap] of [[renderOv, wrapR], [heatOv, wrapH]]) {
        sizeOverlay(c, wrap);
        const ctx = c.getContext("2d");
        ctx.clearRect(0, 0, c.width, c.height);
        if (TERMINAL.has(view.status)) continue;
        const sx = c.width / W, sy = c.height / H;
        const dpr = window.devicePixelRatio || 1;
        if (view.tiles.length <= 4096) {
          ctx.setLineDash([3 * dpr, 3 * dpr]);
          ctx.lineWidth = dpr;
          ctx.strokeStyle = "rgba(170, 180, 200, 0.22)";
          for (const t of view.tiles) {
            if (view.received.has(t.index) || view.leased.has(t.index)) continue;
            ctx.strokeRect(t.x0 * sx + 0.5 * dpr, t.y0 * sy + 0.5 * dpr, (t.x1 - t.x0) * sx - dpr, (t.y1 - t.y0) * sy - dpr);
          }
        }
        ctx.setLineDash([]);
        ctx.lineWidth = 2 * dpr;
        for (const t of view.tiles) {
          if (!view.leased.has(t.index) || view.received.has(t.index)) continue;
          const x = t.x0 * sx + dpr, y = t.y0 * sy + dpr, w = (t.x1 - t.x0) * sx - 2 * dpr, h = (t.y1 - t.y0) * sy - 2 * dpr;
          ctx.fillStyle = "rgba(91, 157, 255, 0.16)";
          ctx.fillRect(x, y, w, h);
          ctx.strokeStyle = "rgba(120, 175, 255, 0.95)";
          ctx.strokeRect(x, y, w, h);
        }
      }
    });
  }
  new ResizeObserver(drawOverlays).observe(wrapR);

  function drawLegend() {
    const ms = view.maxSamples;
    const ctx = legendBar.getContext("2d");
    const img = ctx.createImageData(256, 1);
    for (let i = 0; i < 256; i++) {
      if (mode === "palette") {
        const s = ms ? Math.pow(2, (i / 255) * Math.log2(Math.max(ms, 2))) : 1;
        paletteOf(Math.max(1, s), 0, ms || 2, img.data, i * 4);
      } else { img.data[i * 4] = img.data[i * 4 + 1] = img.data[i * 4 + 2] = i; }
      img.data[i * 4 + 3] = 255;
    }
    ctx.putImageData(img, 0, 0);
    legendTicks.replaceChildren();
    legendKeys.replaceChildren();
    if (!ms) { legendTitle.textContent = "Camera rays per pixel (scale known after the first tile)"; return; }
    let ticks;
    if (mode === "palette") {
      legendTitle.textContent = "Camera rays per pixel (log scale)";
      const k = Math.log2(ms);
      const step = Math.max(1, Math.ceil(k / 4));
      ticks = [];
      for (let e = 0; e <= k; e += step) ticks.push([2 ** e, e / k]);
      if (ticks[ticks.length - 1][0] !== ms) ticks.push([ms, 1]);
      legendKeys.append(
        el("span", { class: "key" }, el("i", { style: `background: rgb(${CAPPED_RGB.join(",")})` }), "capped: hit the refinement depth limit"),
        el("span", { class: "key" }, el("i", { style: "background: #000; outline: 1px solid #3a404c" }), "no samples"));
    } else {
      legendTitle.textContent = `Camera rays per pixel (grey = rays × 255 / ${ms}, like tessera render --heatmap)`;
      ticks = [[0, 0], [Math.round(ms / 4), 0.25], [Math.round(ms / 2), 0.5], [Math.round((3 * ms) / 4), 0.75], [ms, 1]];
    }
    for (const [v, f] of ticks) legendTicks.append(el("span", { style: `left: ${(f * 100).toFixed(2)}%`, text: String(v) }));
  }

  function setMode(m) {
    mode = m;
    try { localStorage.setItem(MODE_KEY, m); } catch { /* ignore */ }
    grayBtn.setAttribute("aria-pressed", String(m === "gray"));
    palBtn.setAttribute("aria-pressed", String(m === "palette"));
    heat.dataset.mode = m;
    drawLegend();
    redrawHeat();
  }
  grayBtn.addEventListener("click", () => setMode("gray"));
  palBtn.addEventListener("click", () => setMode("palette"));

  function showPixel(ev, canvas) {
    const r = canvas.getBoundingClientRect();
    const x = Math.floor(((ev.clientX - r.left) / r.width) * W), y = Math.floor(((ev.clientY - r.top) / r.height) * H);
    if (x < 0 || y < 0 || x >= W || y >= H) return;
    const i = y * W + x;
    const s = view.samples[i];
    pixelInfo.textContent = s === 0 ? `pixel (${x}, ${y}): not rendered yet`
      : `pixel (${x}, ${y}): ${s} camera ray${s === 1 ? "" : "s"}${view.capped[i] ? ", capped at the depth limit" : ", converged"}`;
  }
  for (const c of [heatOv, renderOv]) c.addEventListener("mousemove", (ev) => showPixel(ev, c));

  // ---------------------------------------------------------------- status + progress text
  function updateHead() {
    const st = view.status;
    badge.className = `badge status-${st}`;
    badge.textContent = st;
    badge.dataset.status = st;
    document.body.dataset.jobStatus = st;
    const total = view.tilesTotal || 0, done = view.tilesDone || 0;
    const pct = total ? Math.floor((done / total) * 100) : 0;
    fill.style.width = `${total ? (done / total) * 100 : 0}%`;
    fill.className = `fill status-${st}`;
    bar.setAttribute("aria-valuenow", String(pct));
    bar.setAttribute("aria-valuetext", `${done} of ${total} tiles`);
    pctText.textContent = `${pct}%`;
    tilesText.textContent = `${done} / ${total} tiles`;
    const el_ = currentElapsed();
    raysText.textContent = view.rays && el_ ? `${count(view.rays / el_)} rays/s` : "— rays/s";
    raysText.title = `${view.rays.toLocaleString()} rays so far`;
    elapsedText.textContent = st === "done" ? "" : el_ !== null ? `elapsed ${duration(el_)}` : st === "queued" ? "waiting for a worker" : "";
    if (st === "done") etaText.textContent = `finished in ${duration(view.elapsed)}`;
    else if (TERMINAL.has(st)) etaText.textContent = "";
    else if (view.eta !== null && view.eta !== undefined) etaText.textContent = `ETA ${duration(Math.max(0, view.eta - (performance.now() - view.elapsedAt) / 1000))}`;
    else etaText.textContent = "ETA —";
    const inflight = [...view.leased].filter((i) => !view.received.has(i)).length;
    flightText.textContent = !TERMINAL.has(st) && inflight ? `${inflight} in flight` : "";
    cancelBtn.hidden = TERMINAL.has(st);
    deleteBtn.hidden = !TERMINAL.has(st);
    if (st === "failed") showMessage("error", `This job failed: ${view.error || "no reason recorded"}`);
    else if (st === "cancelled") showMessage("warn", `This job was cancelled after ${done} of ${total} tiles.`);
    updateDownloads();
  }

  function currentElapsed() {
    if (view.elapsed === null || view.elapsed === undefined) return null;
    if (view.status === "running") return view.elapsed + (performance.now() - view.elapsedAt) / 1000;
    return view.elapsed;
  }

  function showMessage(kind, text) {
    message.hidden = !text;
    message.className = `job-message ${kind}`;
    message.textContent = text || "";
  }

  function updateDownloads() {
    const st = view.status;
    for (const a of downloads) {
      const href = links[a.dataset.key];
      if (st === "done") { a.href = href; a.setAttribute("download", `${job.name || job.id}-${href.split("/").pop()}`); a.removeAttribute("aria-disabled"); a.classList.remove("partial"); }
      else if (view.tilesDone > 0 && a.dataset.key !== "image_ppm") {
        a.href = `${href}?partial=1`; a.removeAttribute("download"); a.removeAttribute("aria-disabled"); a.classList.add("partial");
      } else { a.removeAttribute("href"); a.setAttribute("aria-disabled", "true"); }
    }
    dlNote.textContent = st === "done" ? "Final images (EXR carries linear float RGB and the exact per-pixel ray counts)."
      : view.tilesDone > 0 ? "The job is not done: these links give the tiles rendered so far (partial)."
        : "Downloads become available as tiles finish.";
  }

  function updateFacts() {
    const when = (t) => (t ? new Date(t * 1000).toLocaleString() : "—");
    const rows = [["Job id", job.id], ["Size", `${W} × ${H} px`], ["Tile size", `${job.tile_size} px`],
      ["Tiles", String(view.tilesTotal)], ["Priority", String(job.priority)], ["Created", when(job.created_at)],
      ["Heatmap scale", view.maxSamples ? `up to ${view.maxSamples} rays/px` : "—"]];
    if (job.batch_id) rows.push(["Batch", job.batch_id]);
    facts.replaceChildren(...rows.flatMap(([k, v]) => [el("dt", { text: k }), el("dd", { text: v })]));
  }

  function updateHeatStats() {
    if (!view.pixelsSeen) { heatStats.textContent = ""; return; }
    const mean = view.sumSamples / view.pixelsSeen;
    heatStats.textContent = `${mean.toFixed(1)} rays/px on average · ${((view.cappedCount / view.pixelsSeen) * 100).toFixed(1)}% of pixels capped`;
  }

  // ---------------------------------------------------------------- events
  function onTile(head, sec) {
    if (view.received.has(head.index)) { view.duplicates++; return; }
    const { x0, y0, width: w, height: h } = head;
    rctx.putImageData(new ImageData(new Uint8ClampedArray(sec.rgba8), w, h), x0, y0);
    const s = new Int32Array(sec.samples_i32), c = new Uint8Array(sec.capped_u8);
    for (let y = 0; y < h; y++) {
      view.samples.set(s.subarray(y * w, (y + 1) * w), (y0 + y) * W + x0);
      view.capped.set(c.subarray(y * w, (y + 1) * w), (y0 + y) * W + x0);
    }
    for (let i = 0; i < s.length; i++) { view.sumSamples += s[i]; view.cappedCount += c[i]; }
    view.pixelsSeen += s.length;
    const first = view.maxSamples === null;
    if (head.max_samples) view.maxSamples = head.max_samples;
    if (first) { drawLegend(); updateFacts(); }
    drawHeatTile(x0, y0, w, h);
    view.received.add(head.index);
    view.leased.delete(head.index);
    if (!view.tiles[head.index]) view.tiles[head.index] = { index: head.index, x0, y0, x1: head.x1, y1: head.y1 };
    view.tilesDone = Math.max(view.tilesDone, head.tiles_done ?? view.received.size);
    view.tilesTotal = head.tiles_total ?? view.tilesTotal;
    if (head.job_rays !== undefined) view.rays = head.job_rays;
    if (head.elapsed !== undefined && head.elapsed !== null && !view.replaying) { view.elapsed = head.elapsed; view.elapsedAt = performance.now(); }
    if (view.status === "queued") view.status = "running";
  }

  function onEvent(head, sec) {
    switch (head.kind) {
      case "state":
        if (!TERMINAL.has(view.status)) view.status = head.status;
        if (head.tiles_total) view.tilesTotal = head.tiles_total;
        break;
      case "tile":
        onTile(head, sec);
        updateHeatStats();
        break;
      case "progress":
        view.replaying = false;
        if (!TERMINAL.has(view.status) || TERMINAL.has(head.status)) view.status = head.status;
        view.tilesDone = head.tiles_done; view.tilesTotal = head.tiles_total; view.rays = head.rays;
        view.elapsed = head.elapsed; view.eta = head.eta; view.elapsedAt = performance.now();
        break;
      case "final":
        view.replaying = false;
        view.status = head.status; view.error = head.error;
        view.tilesDone = head.tiles_done; view.tilesTotal = head.tiles_total; view.rays = head.rays;
        refreshTimes();
        stopLeasePoll();
        break;
      default:
        return;
    }
    updateHead();
    drawOverlays();
  }

  async function refreshTimes() {
    try {
      const j = await api(`/v1/jobs/${encodeURIComponent(job.id)}`);
      view.elapsed = j.progress.elapsed; view.eta = j.progress.eta; view.error = j.error ?? view.error;
      view.elapsedAt = performance.now();
      updateHead();
    } catch { /* keep what we have */ }
  }

  // ---------------------------------------------------------------- in-flight tiles
  let leaseTimer = null;
  async function pollLeases() {
    clearTimeout(leaseTimer);
    if (TERMINAL.has(view.status)) return;
    try {
      const leased = await api(`/v1/jobs/${encodeURIComponent(job.id)}/tiles?state=leased`);
      view.leased = new Set(leased.map((t) => t.index).filter((i) => !view.received.has(i)));
      drawOverlays();
      updateHead();
    } catch (e) { /* the stream's reconnect logic reports outages */ }
    if (!TERMINAL.has(view.status)) leaseTimer = setTimeout(pollLeases, LEASE_POLL);
  }
  function stopLeasePoll() { clearTimeout(leaseTimer); view.leased.clear(); }

  // ---------------------------------------------------------------- start
  try {
    view.tiles = (await api(`/v1/jobs/${encodeURIComponent(job.id)}/tiles`)).map((t) => ({ index: t.index, x0: t.x0, y0: t.y0, x1: t.x1, y1: t.y1 }));
  } catch { view.tiles = []; }
  setMode(mode);
  updateFacts();
  updateHead();
  drawOverlays();

  const stream = new JobStream(job.id, {
    onEvent,
    onGone: (reason) => notFound(root, job.id, `The job is gone (${reason}).`),
    onConnection: (s, info) => {
      connText.dataset.state = s;
      connText.textContent = { connecting: "connecting…", live: view.replaying ? "live" : "live", reconnecting: "reconnecting…", closed: "" }[s] ?? s;
      connText.title = s === "reconnecting" ? `connection lost; retry ${info.attempt}` : "";
      if (s === "reconnecting" && info.attempt >= 2) health();
      if (s === "live") markReachable();
    },
  }).start();
  if (!TERMINAL.has(view.status)) pollLeases();

  const tick = setInterval(() => { if (view.status === "running") updateHead(); }, 250);
  cancelBtn.addEventListener("click", async () => {
    cancelBtn.disabled = true;
    try {
      const j = await api(links.cancel, { method: "POST" });
      if (TERMINAL.has(j.status)) { view.status = j.status; updateHead(); drawOverlays(); }
    } catch (e) {
      markUnreachable(e);
      showMessage("error", `Could not cancel: ${e.message}`);
    } finally { cancelBtn.disabled = false; }
  });
  deleteBtn.addEventListener("click", async () => {
    if (!confirm(`Delete ${jobTitle(job)} and its images? This cannot be undone.`)) return;
    try { await api(links.self, { method: "DELETE" }); location.assign("/"); }
    catch (e) { showMessage("error", `Could not delete: ${e.message}`); }
  });
  window.addEventListener("pagehide", () => { stream.stop(); clearInterval(tick); clearTimeout(leaseTimer); });
  window.tessera = { stream, view, job, setMode };
}
