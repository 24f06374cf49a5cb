// A job by passes (progressive sampling): which pass of each tile the page shows, and the words for what
// the passes achieved. Each tile arrives once per pass (service/STREAMS.md); the canvases draw a tile
// event only when it is a later pass than the one shown, so the frame refines in place, and a replayed or
// repeated event changes nothing.

export class PassTracker {
  constructor() {
    this.byTile = new Map(); // tile index -> the highest pass drawn
    this.pass = -1; // the highest pass drawn of any tile (0: the first, which covers the frame)
    this.refinements = 0; // tile events of a pass after the first
  }

  /** Record tile `index` at `pass` (0 when the server sends none); false if that pass or a later one is shown. */
  take(index, pass = 0) {
    const had = this.byTile.get(index);
    if (had !== undefined && had >= pass) return false;
    this.byTile.set(index, pass);
    if (pass > this.pass) this.pass = pass;
    if (pass > 0) this.refinements++;
    return true;
  }

  /** Tiles shown at all: the whole frame is covered once this is the job's tile count. */
  get covered() { return this.byTile.size; }
}

/** Words for progress.error ({mean, p95, at_target}) against `target`, or "" while unknown. */
export function errorText(err, target) {
  if (!err) return "";
  const pct = (err.at_target * 100).toFixed(err.at_target > 0.999 && err.at_target < 1 ? 1 : 0);
  return `error ${err.mean.toPrecision(2)} mean, ${err.p95.toPrecision(2)} p95 · ${pct}% of pixels at target ${target}`;
}
