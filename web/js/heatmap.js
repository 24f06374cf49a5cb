// Heatmap colouring, identical to the server's (service/STREAMS.md, renderer/film.py).

export const CAPPED_RGB = [230, 30, 40];

/** Grayscale like heatmap.png?style=gray and `tessera render --heatmap-style gray`: min(255, samples * 255 / max_samples). */
export function grayOf(s, maxSamples) {
  const g = Math.round((s * 255) / Math.max(maxSamples, 1));
  return g < 0 ? 0 : g > 255 ? 255 : g;
}

/** The palette (the default everywhere: heatmap.png, `tessera render --heatmap`, the job page):
 * log2 scale blue -> yellow, capped red, no samples black. */
export function paletteOf(s, capped, maxSamples, out, o) {
  if (s === 0) { out[o] = 0; out[o + 1] = 0; out[o + 2] = 0; return; }
  if (capped) { out[o] = CAPPED_RGB[0]; out[o + 1] = CAPPED_RGB[1]; out[o + 2] = CAPPED_RGB[2]; return; }
  const top = Math.max(maxSamples, 1);
  let x = Math.log2(Math.max(s, 1)) / Math.max(Math.log2(top), 1e-9);
  x = x < 0 ? 0 : x > 1 ? 1 : x;
  out[o] = Math.round(40 + 215 * x);
  out[o + 1] = Math.round(40 + 190 * x);
  out[o + 2] = Math.round(120 * (1 - x) + 30);
}

/** Fill RGBA `out` (w*h*4) for `samples` (Int32Array w*h) and `capped` (Uint8Array w*h). */
export function colourize(samples, capped, maxSamples, mode, out) {
  for (let i = 0, o = 0; i < samples.length; i++, o += 4) {
    if (mode === "palette") paletteOf(samples[i], capped[i], maxSamples, out, o);
    else { const g = grayOf(samples[i], maxSamples); out[o] = g; out[o + 1] = g; out[o + 2] = g; }
    out[o + 3] = 255;
  }
  return out;
}
