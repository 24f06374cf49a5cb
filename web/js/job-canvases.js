// Job page, the two pictures: the render and the supersampling heatmap canvases, filled tile by
// tile, the in-flight/waiting tile outlines over both, the heatmap colour mode and its legend, and
// for a denoised job the denoised/raw toggle of the render once the job is done. A progressive job
// by passes sends each tile once per pass: its pixels, ray counts and error estimate replace the
// tile's (the frame refines in place), and the heatmap can show the error estimate instead of rays.

import { apiBlob } from "./api.js";
import { el, TERMINAL } from "./format.js";
import { heatLegend } from "./heat-legend.js";
import { colourize, colourizeError } from "./heatmap.js";

const MODE_KEY = "tessera.heatmap";
// One default everywhere (README "Heatmaps"): the palette, like heatmap.png and `tessera render --heatmap`.
export const DEFAULT_MODE = "palette";

function storedMode() {
  try { return localStorage.getItem(MODE_KEY) === "gray" ? "gray" : DEFAULT_MODE; } catch { return DEFAULT_MODE; }
}

/** Decode an image Blob to ImageData, its bytes unchanged (no colour management). */
async function decodeImage(blob, W, H) {
  const bitmap = await createImageBitmap(blob, { colorSpaceConversion: "none", premultiplyAlpha: "none" });
  const c = document.createElement("canvas");
  c.width = W; c.height = H;
  const ctx = c.getContext("2d");
  ctx.drawImage(bitmap, 0, 0);
  bitmap.close?.();
  return ctx.getImageData(0, 0, W, H);
}

/** A canvas in its wrap, with the overlay canvas (tile outlines) over it: returns { wrap, overlay }. */
function canvasWrap(canvas, W, H) {
  const overlay = el("canvas", { class: "overlay", "aria-hidden": "true" });
  const wrap = el("div", { class: "canvas-wrap" }, canvas, overlay);
  wrap.style.aspectRatio = `${W} / ${H}`;
  if (W < 480) canvas.classList.add("pixelated");
  return { wrap, overlay };
}

/** The render figure's elements: returns { canvas, overlay, wrap, denBtn, rawBtn, hint, figure }. */
function renderParts(view, job) {
  const { W, H } = view;
  const canvas = el("canvas", { id: "render", width: String(W), height: String(H), "aria-label": `Render, ${W} by ${H} pixels` });
  const { wrap, overlay } = canvasWrap(canvas, W, H);
  // a denoised job: the raw tiles stream in as always; once done, the denoised image replaces them (toggle back)
  const denBtn = el("button", { type: "button", id: "render-denoised", "aria-pressed": "false", disabled: true,
    title: "The finished image denoised by Open Image Denoise (image.png)" }, "Denoised");
  const rawBtn = el("button", { type: "button", id: "render-raw", "aria-pressed": "true",
    title: "The render as traced (image.png?raw=1)" }, "Raw");
  const renderSeg = el("div", { class: "segmented", id: "render-toggle", role: "group", "aria-label": "Render: denoised or raw" },
    denBtn, rawBtn);
  renderSeg.hidden = !job.denoise;
  const hint = el("p", { class: "hint", id: "render-hint", text: view.passes
    ? "Pass 0 covers the whole frame with a few samples a pixel; each later pass refines, in place, the pixels still above the target error. Blue outline: being rendered now; dashed: waiting for its first pass."
    : "Tiles appear as workers finish them, spread over the image. Blue outline: being rendered now; dashed: waiting for a worker." });
  const figure = el("figure", { class: "panel view" },
    el("figcaption", {}, el("h2", { text: "Render" }), renderSeg, el("span", { class: "muted", text: `${W} × ${H}` })),
    wrap, hint);
  canvas.dataset.shown = "raw";
  return { canvas, overlay, wrap, denBtn, rawBtn, hint, figure };
}

/**
 * The heatmap figure's elements: returns { canvas, overlay, wrap, palBtn, grayBtn, seg, raysBtn, errBtn, qSeg,
 * legend, stats, pixelInfo, figure }.
 */
function heatParts(view) {
  const { W, H } = view;
  const canvas = el("canvas", { id: "heatmap", width: String(W), height: String(H), "aria-label": "Supersampling heatmap: camera rays per pixel" });
  const { wrap, overlay } = canvasWrap(canvas, W, H);
  const palBtn = el("button", { type: "button", id: "heatmap-palette", "aria-pressed": "false" }, "Palette");
  const grayBtn = el("button", { type: "button", id: "heatmap-gray", "aria-pressed": "false" }, "Grayscale");
  const seg = el("div", { class: "segmented", role: "group", "aria-label": "Heatmap colours" }, palBtn, grayBtn);
  // a progressive job: rays per pixel or the per-pixel error estimate (shown once a tile carried one)
  const raysBtn = el("button", { type: "button", id: "heatmap-rays", "aria-pressed": "true" }, "Rays");
  const errBtn = el("button", { type: "button", id: "heatmap-error", "aria-pressed": "false",
    title: "Each pixel's estimated error against the job's target_error" }, "Error");
  const qSeg = el("div", { class: "segmented", id: "heatmap-quantity", role: "group", "aria-label": "Heatmap: rays or error", hidden: true },
    raysBtn, errBtn);
  const legend = heatLegend();
  const stats = el("p", { id: "heat-stats", class: "hint" });
  const pixelInfo = el("p", { id: "pixel-info", class: "pixel-info", "aria-live": "off" }, " ");
  const figure = el("figure", { class: "panel view" },
    el("figcaption", {}, el("h2", { text: "Supersampling heatmap" }), qSeg, seg),
    wrap, legend.el, stats, pixelInfo);
  return { canvas, overlay, wrap, palBtn, grayBtn, seg, raysBtn, errBtn, qSeg, legend, stats, pixelInfo, figure };
}

/**
 * Paints the heatmap canvas from `view` in the colours `state` ({ mode, quantity }) asks for at the time:
 * returns { drawTile(x0, y0, w, h), redraw() } (redraw: every tile received so far).
 */
function heatPainter(view, canvas, state) {
  const { W, H } = view;
  const hctx = canvas.getContext("2d");

  function drawTile(x0, y0, w, h) {
    const img = hctx.createImageData(w, h);
    const s = new Int32Array(w * h), c = new Uint8Array(w * h);
    for (let y = 0; y < h; y++) {
      const row = (y0 + y) * W + x0;
      s.set(view.samples.subarray(row, row + w), y * w);
      c.set(view.capped.subarray(row, row + w), y * w);
    }
    if (state.quantity === "error" && view.errorPx) {
      const e = new Float32Array(w * h);
      for (let y = 0; y < h; y++) e.set(view.errorPx.subarray((y0 + y) * W + x0, (y0 + y) * W + x0 + w), y * w);
      colourizeError(e, s, view.target || 1, img.data);
    } else colourize(s, c, view.maxSamples || 1, state.mode, img.data);
    hctx.putImageData(img, x0, y0);
  }

  function redraw() {
    hctx.clearRect(0, 0, W, H);
    for (const t of view.tiles) if (t && view.received.has(t.index)) drawTile(t.x0, t.y0, t.x1 - t.x0, t.y1 - t.y0);
  }

  return { drawTile, redraw };
}

/** Size an overlay canvas to its wrap's box in device pixels (left alone when it already is). */
function sizeOverlay(canvas, wrap) {
  const r = wrap.getBoundingClientRect();
  const dpr = window.devicePixelRatio || 1;
  const w = Math.max(1, Math.round(r.width * dpr)), h = Math.max(1, Math.round(r.height * dpr));
  if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
}

/** Clear overlay canvas `c` and, while the job runs, outline its waiting tiles (dashed) and those in flight (blue). */
function drawTileOutlines(c, view) {
  const { W, H } = view;
  const ctx = c.getContext("2d");
  ctx.clearRect(0, 0, c.width, c.height);
  if (TERMINAL.has(view.status)) return;
  const sx = c.width / W, sy = c.height / H;
  const dpr = window.devicePixelRatio || 1;
  if (view.tiles.length <= 4096) {
    ctx.setLineDash([3 * dpr, 3 * dpr]);
    ctx.lineWidth = dpr;
    ctx.strokeStyle = "rgba(170, 180, 200, 0.22)";
    for (const t of view.tiles) {
      if (!t || view.received.has(t.index) || view.leased.has(t.index)) continue;
      ctx.strokeRect(t.x0 * sx + 0.5 * dpr, t.y0 * sy + 0.5 * dpr, (t.x1 - t.x0) * sx - dpr, (t.y1 - t.y0) * sy - dpr);
    }
  }
  ctx.setLineDash([]);
  ctx.lineWidth = 2 * dpr;
  for (const t of view.tiles) {
    if (!t || !view.leased.has(t.index)) continue;
    const refining = view.received.has(t.index); // a later pass of a drawn tile: outlined, not veiled
    if (refining && !view.passes) continue;
    const x = t.x0 * sx + dpr, y = t.y0 * sy + dpr, w = (t.x1 - t.x0) * sx - 2 * dpr, h = (t.y1 - t.y0) * sy - 2 * dpr;
    ctx.fillStyle = "rgba(91, 157, 255, 0.16)";
    if (!refining) ctx.fillRect(x, y, w, h);
    ctx.strokeStyle = "rgba(120, 175, 255, 0.95)";
    ctx.strokeRect(x, y, w, h);
  }
}

/** Returns drawOverlays(): redraws the overlays of `pairs` ([canvas, wrap]) on the next frame, once per frame. */
function overlayPainter(view, pairs) {
  let queued = false;
  return function drawOverlays() {
    if (queued) return;
    queued = true;
    requestAnimationFrame(() => {
      queued = false;
      for (const [c, wrap] of pairs) {
        sizeOverlay(c, wrap);
        drawTileOutlines(c, view);
      }
    });
  };
}

/**
 * Wires the heatmap's Palette/Grayscale and Rays/Error buttons to `state` and repaints: returns { setMode(m),
 * setQuantity(q), drawLegend() }.
 */
function heatControls(view, parts, state, painter) {
  const drawLegend = () => parts.legend.draw({ mode: state.mode, quantity: state.quantity, maxSamples: view.maxSamples,
    target: view.target });

  function setMode(m) {
    state.mode = m;
    try { localStorage.setItem(MODE_KEY, m); } catch { /* ignore */ }
    parts.grayBtn.setAttribute("aria-pressed", String(m === "gray"));
    parts.palBtn.setAttribute("aria-pressed", String(m === "palette"));
    parts.canvas.dataset.mode = m;
    drawLegend();
    painter.redraw();
  }
  parts.grayBtn.addEventListener("click", () => setMode("gray"));
  parts.palBtn.addEventListener("click", () => setMode("palette"));

  /** Show rays per pixel ("rays") or, for a progressive job, the error estimate ("error") on the heatmap. */
  function setQuantity(q) {
    state.quantity = q === "error" && view.errorPx ? "error" : "rays";
    const { quantity } = state;
    parts.raysBtn.setAttribute("aria-pressed", String(quantity === "rays"));
    parts.errBtn.setAttribute("aria-pressed", String(quantity === "error"));
    parts.canvas.dataset.quantity = quantity;
    parts.seg.hidden = quantity === "error"; // palette/grayscale colour the rays only
    parts.canvas.setAttribute("aria-label", quantity === "error" ? "Per-pixel error estimate against the target"
      : "Supersampling heatmap: camera rays per pixel");
    drawLegend();
    painter.redraw();
  }
  parts.raysBtn.addEventListener("click", () => setQuantity("rays"));
  parts.errBtn.addEventListener("click", () => setQuantity("error"));

  return { setMode, setQuantity, drawLegend };
}

/** Show in `info` the pixel under the mouse on any of `canvases`: its camera rays, cap and error estimate. */
function trackPixel(view, canvases, info) {
  const { W, H } = view;
  function showPixel(ev, canvas) {
    const r = canvas.getBoundingClientRect();
    const x = Math.floor(((ev.clientX - r.left) / r.width) * W), y = Math.floor(((ev.clientY - r.top) / r.height) * H);
    if (x < 0 || y < 0 || x >= W || y >= H) return;
    const i = y * W + x;
    const s = view.samples[i];
    const err = view.errorPx ? `, error ${view.errorPx[i].toPrecision(3)} (target ${view.target})` : "";
    info.textContent = s === 0 ? `pixel (${x}, ${y}): not rendered yet`
      : `pixel (${x}, ${y}): ${s} camera ray${s === 1 ? "" : "s"}${view.capped[i] ? ", capped at the depth limit" : view.errorPx ? "" : ", converged"}${err}`;
  }
  for (const c of canvases) c.addEventListener("mousemove", (ev) => showPixel(ev, c));
}

/** The heatmap's statistics line: mean rays a pixel and the share capped ("" before any pixel is in). */
function heatStatsText(view) {
  if (!view.pixelsSeen) return "";
  const mean = view.sumSamples / view.pixelsSeen;
  return `${mean.toFixed(1)} rays/px on average · ${((view.cappedCount / view.pixelsSeen) * 100).toFixed(1)}% of pixels capped`;
}

/**
 * Store a tile event's ray counts, capped flags and, for a job by passes, error estimate (samples_i32, capped_u8,
 * error_f32 sections) in `view`, replacing an earlier pass's and keeping the totals; returns true if this tile
 * brought the job's first error estimate (view.errorPx allocated).
 */
function storeTile(view, head, sec) {
  const { W, H } = view;
  const { x0, y0, width: w, height: h } = head;
  const again = view.received.has(head.index);
  const s = new Int32Array(sec.samples_i32), c = new Uint8Array(sec.capped_u8);
  // the error view measures each pixel against the job's target_error, so only a job by passes (progressive) has
  // one: a uniform or adaptive job's tiles may carry an estimate too (rendered with AOVs, for the denoiser's blend),
  // but it has no target to draw it against
  const e = sec.error_f32 && view.passes ? new Float32Array(sec.error_f32) : null;
  const firstError = Boolean(e && !view.errorPx);
  if (firstError) view.errorPx = new Float32Array(W * H);
  for (let y = 0; y < h; y++) {
    const row = (y0 + y) * W + x0;
    if (again) for (let i = row; i < row + w; i++) { view.sumSamples -= view.samples[i]; view.cappedCount -= view.capped[i]; }
    view.samples.set(s.subarray(y * w, (y + 1) * w), row);
    view.capped.set(c.subarray(y * w, (y + 1) * w), row);
    if (e) view.errorPx.set(e.subarray(y * w, (y + 1) * w), row);
  }
  for (let i = 0; i < s.length; i++) { view.sumSamples += s[i]; view.cappedCount += c[i]; }
  if (!again) view.pixelsSeen += s.length;
  return firstError;
}

/**
 * The render's Denoised/Raw toggle (a denoised job): returns { setRender("denoised" | "raw"), showDenoised() }
 * (showDenoised: a done job's image.png fetched, decoded and shown).
 */
function denoisedToggle(view, job, parts, rctx) {
  const { W, H } = view;
  const { canvas: render, denBtn, rawBtn, hint: renderHint } = parts;
  let rawImage = null, denoisedImage = null, denoising = null;
  /** Show the denoised image or the raw render on the render canvas (the denoised one once it is loaded). */
  function setRender(which) {
    if (which === "denoised" && !denoisedImage) return;
    if (which === "denoised") {
      if (render.dataset.shown === "raw") rawImage = rctx.getImageData(0, 0, W, H);
      rctx.putImageData(denoisedImage, 0, 0);
    } else if (rawImage && render.dataset.shown !== "raw") rctx.putImageData(rawImage, 0, 0);
    render.dataset.shown = which;
    denBtn.setAttribute("aria-pressed", String(which === "denoised"));
    rawBtn.setAttribute("aria-pressed", String(which === "raw"));
    render.setAttribute("aria-label", `Render${which === "denoised" ? ", denoised" : ""}, ${W} by ${H} pixels`);
  }
  denBtn.addEventListener("click", () => setRender("denoised"));
  rawBtn.addEventListener("click", () => setRender("raw"));

  /** A done denoised job: load its denoised image (the server denoises on the first request) and show it. */
  function showDenoised() {
    if (!job.denoise || denoising) return denoising;
    renderHint.textContent = "Denoising the finished image…";
    denoising = (async () => {
      try {
        denoisedImage = await decodeImage(await apiBlob(job.links.image_png), W, H);
        denBtn.disabled = false;
        setRender("denoised");
        renderHint.textContent = "Denoised with Open Image Denoise, guided by the first-hit albedo and normals. Raw: the render as traced.";
      } catch (e) {
        denoising = null;
        renderHint.textContent = `Could not load the denoised image: ${e.message}`;
      }
    })();
    return denoising;
  }

  return { setRender, showDenoised };
}

/**
 * The render and heatmap figures for `view` (the job page's state, see job.js) of `job`.
 * Returns { renderFigure, heatFigure, drawTile(head, sections), drawOverlays(), setMode(mode), mode(),
 * showDenoised() (a done denoised job: fetch image.png and show it), setRender("denoised" | "raw"),
 * setQuantity("rays" | "error"), redrawHeat() }.
 */
export function canvasViews(view, job = {}) {
  const render = renderParts(view, job);
  const heat = heatParts(view);
  const state = { mode: storedMode(), quantity: "rays" };
  const rctx = render.canvas.getContext("2d");
  const painter = heatPainter(view, heat.canvas, state);
  const drawOverlays = overlayPainter(view, [[render.overlay, render.wrap], [heat.overlay, heat.wrap]]);
  new ResizeObserver(drawOverlays).observe(render.wrap);
  const controls = heatControls(view, heat, state, painter);
  trackPixel(view, [heat.overlay, render.overlay], heat.pixelInfo);
  const toggle = denoisedToggle(view, job, render, rctx);

  /** Draw one tile event's pixels into both canvases, replacing what an earlier pass of the tile drew. */
  function drawTile(head, sec) {
    const { x0, y0, width: w, height: h } = head;
    rctx.putImageData(new ImageData(new Uint8ClampedArray(sec.rgba8), w, h), x0, y0);
    if (storeTile(view, head, sec)) heat.qSeg.hidden = false;
    const first = view.maxSamples === null;
    if (head.max_samples) view.maxSamples = head.max_samples;
    if (first) controls.drawLegend();
    painter.drawTile(x0, y0, w, h);
    heat.stats.textContent = heatStatsText(view);
  }

  controls.setMode(state.mode);
  return { renderFigure: render.figure, heatFigure: heat.figure, drawTile, drawOverlays, setMode: controls.setMode,
    mode: () => state.mode, showDenoised: toggle.showDenoised, setRender: toggle.setRender, setQuantity: controls.setQuantity,
    redrawHeat: () => { controls.drawLegend(); painter.redraw(); } };
}
