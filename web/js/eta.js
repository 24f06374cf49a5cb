// Remaining-time estimate of a job from the cost of its finished tiles (the worker seconds each took,
// per pixel), as a range that narrows as tiles finish, or nothing while too little is known.
//
// The service renders tiles in a stratified order (service/tileorder.py), so the finished tiles
// are a spread-out sample of the image and their mean cost per pixel is a fair estimate for the
// pixels still to render. Remaining time = elapsed * (estimated remaining cost / cost done); the cost
// is in any unit that is proportional to work (worker seconds; rays for an older server). The
// range is the ratio estimator's +-2 standard errors (with the finite-population correction: it
// shrinks to nothing as the last tiles finish); the time the tiles in flight have already run is a
// lower bound.

// Before this many tiles (and this fraction of the pixels) the estimate is not shown.
export const MIN_TILES = 4;
export const MIN_FRACTION = 0.05;

export class EtaEstimator {
  /** `totalPixels`: width * height of the job. */
  constructor(totalPixels) {
    this.totalPixels = totalPixels;
    this.tiles = []; // [pixels, rays]
    this.pixels = 0;
    this.rays = 0;
  }

  /** Record a finished tile: its pixel count and what it cost (worker seconds). */
  add(pixels, rays) {
    if (!(pixels > 0) || !(rays >= 0)) return;
    this.tiles.push([pixels, rays]);
    this.pixels += pixels;
    this.rays += rays;
  }

  /**
   * The remaining time in seconds after `elapsed` seconds of rendering: {mid, lo, hi}, or null
   * while fewer than MIN_TILES tiles or MIN_FRACTION of the pixels are done.
   */
  estimate(elapsed) {
    const n = this.tiles.length;
    const left = this.totalPixels - this.pixels;
    if (left <= 0) return { mid: 0, lo: 0, hi: 0 };
    if (n < MIN_TILES || this.pixels < MIN_FRACTION * this.totalPixels || !(elapsed > 0) || !(this.rays > 0)) return null;
    const perPixel = this.rays / this.pixels;
    // variance of the ratio estimator sum(rays) / sum(pixels) over n sampled tiles
    let ss = 0;
    for (const [p, r] of this.tiles) ss += (r - perPixel * p) ** 2;
    const meanPixels = this.pixels / n;
    const fpc = Math.max(0, 1 - this.pixels / this.totalPixels);
    const se = Math.sqrt((ss / Math.max(n - 1, 1)) / n * fpc) / meanPixels;
    const secondsPerRay = elapsed / this.rays;
    const at = (rpp) => Math.max(0, rpp) * left * secondsPerRay;
    const mid = at(perPixel);
    const lo = at(perPixel - 2 * se), hi = at(perPixel + 2 * se);
    return { mid, lo: Math.min(lo, mid), hi: Math.max(hi, mid) };
  }
}

/** Words for an estimate (seconds), e.g. "ETA 12 s", "ETA 8–20 s" or "ETA —" when unknown. */
export function etaText(est, duration) {
  if (!est) return "ETA — (estimating)";
  const { mid, lo, hi } = est;
  if (hi - lo <= Math.max(0.25 * mid, 1)) return `ETA ${duration(mid)}`;
  return `ETA ${duration(lo)}–${duration(hi)}`;
}
