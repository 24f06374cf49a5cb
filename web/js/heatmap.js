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

// The error view of a progressive job: each pixel's error estimate against the job's target_error on a log
// scale from target/8 to 8 x target. At or below the target: blues (darker = further below); above it: yellow
// to red (red = 8x the target or more), so what still refines stands out.
export const ERROR_SPAN = 3; // log2 of the ratio to the target at either end of the scale

/** The scale position (0..1) of error `e` against `target`: 0.5 is the target. */
export function errorPosition(e, target) {
  const r = e / Math.max(target, 1e-12);
  if (!(r > 0)) return 0;
  const x = (Math.log2(r) + ERROR_SPAN) / (2 * ERROR_SPAN);
  return x < 0 ? 0 : x > 1 ? 1 : x;
}

/** Write the RGB of scale position `x` (errorPosition) to out[o..o+2]. */
export function errorColourAt(x, out, o) {
  const lerp = (a, b, t) => Math.round(a + (b - a) * t);
  if (x <= 0.5) { const t = x / 0.5; out[o] = lerp(25, 70, t); out[o + 1] = lerp(45, 175, t); out[o + 2] = lerp(110, 210, t); }
  else { const t = (x - 0.5) / 0.5; out[o] = lerp(245, CAPPED_RGB[0], t); out[o + 1] = lerp(215, CAPPED_RGB[1], t); out[o + 2] = lerp(70, CAPPED_RGB[2], t); }
}

/** Fill RGBA `out` for the error estimates `err` (Float32Array w*h) of pixels with `samples`; no samples: black. */
export function colourizeError(err, samples, target, out) {
  for (let i = 0, o = 0; i < err.length; i++, o += 4) {
    if (samples[i] === 0) { out[o] = out[o + 1] = out[o + 2] = 0; }
    else errorColourAt(errorPosition(err[i], target), out, o);
    out[o + 3] = 255;
  }
  return out;
}
