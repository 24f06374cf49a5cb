// The heatmap's legend on the job page: the colour bar, its ticks and keys for rays per pixel (palette or
// grayscale, like heatmap.png) or, for a progressive job, the per-pixel error against the target.

import { el } from "./format.js";
import { CAPPED_RGB, ERROR_SPAN, errorColourAt, paletteOf } from "./heatmap.js";

/** The legend element and draw({ mode, quantity, maxSamples, target }) to bring it up to date. */
export function heatLegend() {
  const legendBar = el("canvas", { class: "legend-bar", width: "256", height: "1", "aria-hidden": "true" });
  const legendTicks = el("div", { class: "legend-ticks" });
  const legendKeys = el("div", { class: "legend-keys" });
  const legendTitle = el("div", { class: "legend-title" });
  const legend = el("div", { id: "legend", class: "legend" }, legendTitle, legendBar, legendTicks, legendKeys);
  const noSamples = () => el("span", { class: "key" }, el("i", { style: "background: #000; outline: 1px solid #3a404c" }), "no samples");

  function drawError(t) {
    const ctx = legendBar.getContext("2d");
    const img = ctx.createImageData(256, 1);
    for (let i = 0; i < 256; i++) { errorColourAt(i / 255, img.data, i * 4); img.data[i * 4 + 3] = 255; }
    ctx.putImageData(img, 0, 0);
    legendTitle.textContent = `Estimated error per pixel (log scale): blue at or below the target ${t}, yellow to red above it`;
    const ticks = [];
    for (let k = -ERROR_SPAN; k <= ERROR_SPAN; k += ERROR_SPAN) ticks.push([t * 2 ** k, (k + ERROR_SPAN) / (2 * ERROR_SPAN)]);
    legendTicks.replaceChildren(...ticks.map(([v, f]) => el("span", { style: `left: ${(f * 100).toFixed(2)}%`, text: v.toPrecision(2) })));
    legendKeys.replaceChildren(noSamples());
  }

  function draw({ mode, quantity, maxSamples: ms, target }) {
    if (quantity === "error") { drawError(target || 0); return; }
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
      legendTitle.textContent = "Camera rays per pixel (log scale, like heatmap.png)";
      const k = Math.log2(ms);
      const step = Math.max(1, Math.ceil(k / 4));
      ticks = [];
      for (let e = 0; e <= k; e += step) ticks.push([2 ** e, e / k]);
      if (ticks[ticks.length - 1][0] !== ms) ticks.push([ms, 1]);
      legendKeys.append(
        el("span", { class: "key" }, el("i", { style: `background: rgb(${CAPPED_RGB.join(",")})` }), "capped: hit the refinement depth limit"),
        noSamples());
    } else {
      legendTitle.textContent = `Camera rays per pixel (grey = rays × 255 / ${ms}, like heatmap.png?style=gray)`;
      ticks = [[0, 0], [Math.round(ms / 4), 0.25], [Math.round(ms / 2), 0.5], [Math.round((3 * ms) / 4), 0.75], [ms, 1]];
    }
    for (const [v, f] of ticks) legendTicks.append(el("span", { style: `left: ${(f * 100).toFixed(2)}%`, text: String(v) }));
  }

  return { el: legend, draw };
}
