// The one progress bar of the front end: the job page's large bar and the job list's mini bars
// are the same element with a size modifier (style.css `.progress`, `.progress.mini`).

import { el } from "./format.js";

/**
 * A progress bar of finished tiles. `id`: the element id (optional); `mini`: the thin list variant.
 * Returns { el, set(done, total, status, label) }; the fill's width is done / total and its colour
 * follows the job status (running, done, failed, cancelled).
 */
export function progressBar({ id, mini = false, label = "Tiles rendered" } = {}) {
  const fill = el("span", { class: "fill" });
  const bar = el("span", { id, class: mini ? "progress mini" : "progress", role: "progressbar", "aria-valuemin": "0",
    "aria-valuemax": "100", "aria-valuenow": "0", "aria-label": label }, fill);
  function set(done, total, status, ariaLabel) {
    done = done || 0;
    total = total || 0;
    const frac = total ? Math.min(1, done / total) : 0;
    fill.style.width = `${frac * 100}%`;
    fill.className = `fill status-${status}`;
    bar.dataset.status = status;
    bar.setAttribute("aria-valuenow", String(Math.floor(frac * 100)));
    bar.setAttribute("aria-valuetext", `${done} of ${total} tiles`);
    if (ariaLabel) bar.setAttribute("aria-label", ariaLabel);
  }
  return { el: bar, set };
}
