// The job's remaining time as the server estimates it: progress.eta and progress.eta_range, which every GET of
// the job and every progress update of its stream carry (renderer/eta.py, the one estimator the API, the CLI
// and this page share). Nothing is estimated here. The only client-side step: between two updates (the
// server sends one after each stored batch of tiles) the shown estimate counts down with the clock, never
// below zero, and the next update replaces it.

/** The server's estimate in a progress object as {mid, lo, hi, at} (seconds; `at`: performance.now() when
 *  received), or null when it has none (queued, too little measured yet). */
export function serverEta(progress, at = performance.now()) {
  if (!progress || progress.eta === null || progress.eta === undefined) return null;
  const [lo, hi] = Array.isArray(progress.eta_range) ? progress.eta_range : [progress.eta, progress.eta];
  return { mid: progress.eta, lo, hi, at };
}

/** The estimate `e` (from serverEta) counted down to `now`: {mid, lo, hi}, or null. */
export function countdown(e, now = performance.now()) {
  if (!e) return null;
  const since = Math.max(0, (now - e.at) / 1000);
  const f = (v) => Math.max(0, v - since);
  return { mid: f(e.mid), lo: f(e.lo), hi: f(e.hi) };
}

/** Words for an estimate (seconds), e.g. "ETA 12 s", "ETA 8 s–20 s" or "ETA — (estimating)" when unknown; the
 *  range is shown when it is wider than a quarter of the estimate (and a second), as `tessera submit` does. */
export function etaText(est, duration) {
  if (!est) return "ETA — (estimating)";
  const { mid, lo, hi } = est;
  if (hi - lo <= Math.max(0.25 * mid, 1)) return `ETA ${duration(mid)}`;
  return `ETA ${duration(lo)}–${duration(hi)}`;
}
