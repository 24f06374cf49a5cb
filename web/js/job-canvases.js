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

/**
 * The render and heatmap figures for `view` (the job page's state, see job.js) of `job`.
 * Returns { renderFigure, heatFigure, drawTile(head, sections), drawOverlays(), setMode(mode), mode(),
 * showDenoised() (a done denoised job: fetch image.png and show it), setRender("denoised" | "raw") }.
 */
export function canvasViews(view, job = {}) {
  const { W, H } = view;
  const render = el("canvas", { id: "render", width: String(W), height: String(H), "aria-label": `Render, ${W} by ${H} pixels` });
  const heat = el("canvas", { id: "heatmap", width: String(W), height: String(H), "aria-label": "Supersampling heatmap: camera rays per pixel" });
  const renderOv = el("canvas", { class: "overlay", "aria-hidden": "true" });
  const heatOv = el("canvas", { class: "overlay", "aria-hidden": "true" });
  const wrapR = el("div", { class: "canvas-wrap" }, render, renderOv);
  const wrapH = el("div", { class: "canvas-wrap" }, heat, heatOv);
  for (const w of [wrapR, wrapH]) w.style.aspectRatio = `${W} / ${H}`;
  if (W < 480) for (const c of [render, heat]) c.classList.add("pixelated");

  let mode = storedMode();
  const palBtn = el("button", { type: "button", id: "heatmap-palette", "aria-pressed": "false" }, "Palette");
  const grayBtn = el("button", { type: "button", id: "heatmap-gray", "aria-pressed": "false" }, "Grayscale");
  const seg = el("div", { class: "segmented", role: "group", "aria-label": "Heatmap colours" }, palBtn, grayBtn);
  // a progressive job: rays per pixel or the per-pixel error estimate (shown once a tile carried one)
  let quantity = "rays";
  const raysBtn = el("button", { type: "button", id: "heatmap-rays", "aria-pressed": "true" }, "Rays");
  const errBtn = el("button", { type: "button", id: "heatmap-error", "aria-pressed": "false",
    title: "Each pixel's estimated error against the job's target_error" }, "Error");
  const qSeg = el("div", { class: "segmented", id: "heatmap-quantity", role: "group", "aria-label": "Heatmap: rays or error", hidden: true },
    raysBtn, errBtn);
  const legend = heatLegend();
  const heatStats = el("p", { id: "heat-stats", class: "hint" });
  const pixelInfo = el("p", { id: "pixel-info", class: "pixel-info", "aria-live": "off" }, " ");

  // a denoised job: the raw tiles stream in as always; once done, the denoised image replaces them (toggle back)
  const denBtn = el("button", { type: "button", id: "render-denoised", "aria-pressed": "false", disabled: true,
    title: "The finished image denoised by Open Image Denoise (image.png)" }, "Denoised");
  const rawBtn = el("button", { type: "button", id: "render-raw", "aria-pressed": "true",
    title: "The render as traced (image.png?raw=1)" }, "Raw");
  const renderSeg = el("div", { class: "segmented", id: "render-toggle", role: "group", "aria-label": "Render: denoised or raw" },
    denBtn, rawBtn);
  renderSeg.hidden = !job.denoise;
  const renderHint = el("p", { class: "hint", id: "render-hint", text: view.passes
    ? "Pass 0 covers the whole frame with a few samples a pixel; each later pass refines, in place, the pixels still above the target error. Blue outline: being rendered now; dashed: waiting for its first pass."
    : "Tiles appear as workers finish them, spread over the image. Blue outline: being rendered now; dashed: waiting for a worker." });
  const renderFigure = el("figure", { class: "panel view" },
    el("figcaption", {}, el("h2", { text: "Render" }), renderSeg, el("span", { class: "muted", text: `${W} × ${H}` })),
    wrapR, renderHint);
  render.dataset.shown = "raw";
  const heatFigure = el("figure", { class: "panel view" },
    el("figcaption", {}, el("h2", { text: "Supersampling heatmap" }), qSeg, seg),
    wrapH, legend.el, heatStats, pixelInfo);

  const rctx = render.getContext("2d");
  const hctx = heat.getContext("2d");

  function drawHeatTile(x0, y0, w, h) {
    const img = hctx.createImageData(w, h);
    const s = new Int32Array(w * h), c = new Uint8Array(w * h);
    for (let y = 0; y < h; y++) {
      const row = (y0 + y) * W + x0;
      s.set(view.samples.subarray(row, row + w), y * w);
      c.set(view.capped.subarray(row, row + w), y * w);
    }
    if (quantity === "error" && view.errorPx) {
      const e = new Float32Array(w * h);
      for (let y = 0; y < h; y++) e.set(view.errorPx.subarray((y0 + y) * W + x0, (y0 + y) * W + x0 + w), y * w);
      colourizeError(e, s, view.target || 1, img.data);
    } else colourize(s, c, view.maxSamples || 1, mode, img.data);
    hctx.putImageData(img, x0, y0);
  }

  function redrawHeat() {
    hctx.clearRect(0, 0, W, H);
    for (const t of view.tiles) if (t && view.received.has(t.index)) drawHeatTile(t.x0, t.y0, t.x1 - t.x0, t.y1 - t.y0);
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
    });
  }
  new ResizeObserver(drawOverlays).observe(wrapR);

  const drawLegend = () => legend.draw({ mode, quantity, maxSamples: view.maxSamples, target: view.target });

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

  /** Show rays per pixel ("rays") or, for a progressive job, the error estimate ("error") on the heatmap. */
  function setQuantity(q) {
    quantity = q === "error" && view.errorPx ? "error" : "rays";
    raysBtn.setAttribute("aria-pressed", String(quantity === "rays"));
    errBtn.setAttribute("aria-pressed", String(quantity === "error"));
    heat.dataset.quantity = quantity;
    seg.hidden = quantity === "error"; // palette/grayscale colour the rays only
    heat.setAttribute("aria-label", quantity === "error" ? "Per-pixel error estimate against the target"
      : "Supersampling heatmap: camera rays per pixel");
    drawLegend();
    redrawHeat();
  }
  raysBtn.addEventListener("click", () => setQuantity("rays"));
  errBtn.addEventListener("click", () => setQuantity("error"));

  function showPixel(ev, canvas) {
    const r = canvas.getBoundingClientRect();
    const x = Math.floor(((ev.clientX - r.left) / r.width) * W), y = Math.floor(((ev.clientY - r.top) / r.height) * H);
    if (x < 0 || y < 0 || x >= W || y >= H) return;
    const i = y * W + x;
    const s = view.samples[i];
    const err = view.errorPx ? `, error ${view.errorPx[i].toPrecision(3)} (target ${view.target})` : "";
    pixelInfo.textContent = s === 0 ? `pixel (${x}, ${y}): not rendered yet`
      : `pixel (${x}, ${y}): ${s} camera ray${s === 1 ? "" : "s"}${view.capped[i] ? ", capped at the depth limit" : view.errorPx ? "" : ", converged"}${err}`;
  }
  for (const c of [heatOv, renderOv]) c.addEventListener("mousemove", (ev) => showPixel(ev, c));

  function updateHeatStats() {
    if (!view.pixelsSeen) { heatStats.textContent = ""; return; }
    const mean = view.sumSamples / view.pixelsSeen;
    heatStats.textContent = `${mean.toFixed(1)} rays/px on average · ${((view.cappedCount / view.pixelsSeen) * 100).toFixed(1)}% of pixels capped`;
  }

  /**
   * Draw one tile event's pixels (rgba8, samples_i32, capped_u8 and, if present, error_f32 sections) into both
   * canvases, replacing what an earlier pass of the tile drew.
   */
  function drawTile(head, sec) {
    const { x0, y0, width: w, height: h } = head;
    const again = view.received.has(head.index);
    rctx.putImageData(new ImageData(new Uint8ClampedArray(sec.rgba8), w, h), x0, y0);
    const s = new Int32Array(sec.samples_i32), c = new Uint8Array(sec.capped_u8);
    // the error view measures each pixel against the job's target_error, so only a job by passes (progressive) has
    // one: a uniform or adaptive job's tiles may carry an estimate too (rendered with AOVs, for the denoiser's blend),
    // but it has no target to draw it against
    const e = sec.error_f32 && view.passes ? new Float32Array(sec.error_f32) : null;
    if (e && !view.errorPx) { view.errorPx = new Float32Array(W * H); qSeg.hidden = false; }
    for (let y = 0; y < h; y++) {
      const row = (y0 + y) * W + x0;
      if (again) for (let i = row; i < row + w; i++) { view.sumSamples -= view.samples[i]; view.cappedCount -= view.capped[i]; }
      view.samples.set(s.subarray(y * w, (y + 1) * w), row);
      view.capped.set(c.subarray(y * w, (y + 1) * w), row);
      if (e) view.errorPx.set(e.subarray(y * w, (y + 1) * w), row);
    }
    for (let i = 0; i < s.length; i++) { view.sumSamples += s[i]; view.cappedCount += c[i]; }
    if (!again) view.pixelsSeen += s.length;
    const first = view.maxSamples === null;
    if (head.max_samples) view.maxSamples = head.max_samples;
    if (first) drawLegend();
    drawHeatTile(x0, y0, w, h);
    updateHeatStats();
  }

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

  setMode(mode);
  return { renderFigure, heatFigure, drawTile, drawOverlays, setMode, mode: () => mode, showDenoised, setRender, setQuantity,
    redrawHeat: () => { drawLegend(); redrawHeat(); } };
}
