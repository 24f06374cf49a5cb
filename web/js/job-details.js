// Job page, the lower panels: downloads (final or partial images) and the job's details.

import { el } from "./format.js";

/** The downloads and details panels. Returns { downloadsPanel, detailsPanel, update() }. */
export function detailsView(job, view) {
  const links = job.links;
  const dl = (id, label, key, note) => el("a", { id, class: "download", dataset: { key }, title: note }, label);
  const downloads = [
    dl("dl-png", "Image PNG", "image_png", "8-bit sRGB"),
    dl("dl-exr", "Image EXR", "image_exr", "linear float RGB + exact samples channel"),
    dl("dl-ppm", "Image PPM", "image_ppm", "8-bit sRGB"),
    dl("dl-heatmap-png", "Heatmap PNG", "heatmap_png", "false colour, capped pixels red"),
    dl("dl-heatmap-exr", "Heatmap EXR", "heatmap_exr", "exact rays per pixel"),
  ];
  const note = el("p", { id: "downloads-note", class: "hint" });
  const facts = el("dl", { class: "facts", id: "facts" });
  const downloadsPanel = el("section", { class: "panel downloads", "aria-labelledby": "dl-title" },
    el("h2", { id: "dl-title", text: "Downloads" }), el("div", { class: "download-row" }, downloads), note);
  const detailsPanel = el("section", { class: "panel", "aria-labelledby": "facts-title" },
    el("h2", { id: "facts-title", text: "Details" }), facts);

  function updateDownloads() {
    const st = view.status;
    for (const a of downloads) {
      const href = links[a.dataset.key];
      if (st === "done") { a.href = href; a.setAttribute("download", `${job.name || job.id}-${href.split("/").pop()}`); a.removeAttribute("aria-disabled"); a.classList.remove("partial"); }
      else if (view.tilesDone > 0 && a.dataset.key !== "image_ppm") {
        a.href = `${href}?partial=1`; a.removeAttribute("download"); a.removeAttribute("aria-disabled"); a.classList.add("partial");
      } else { a.removeAttribute("href"); a.setAttribute("aria-disabled", "true"); }
    }
    note.textContent = st === "done" ? "Final images (EXR carries linear float RGB and the exact per-pixel ray counts)."
      : view.tilesDone > 0 ? "The job is not done: these links give the tiles rendered so far (partial)."
        : "Downloads become available as tiles finish.";
  }

  function updateFacts() {
    const when = (t) => (t ? new Date(t * 1000).toLocaleString() : "—");
    const rows = [["Job id", job.id], ["Size", `${view.W} × ${view.H} px`], ["Tile size", `${job.tile_size} px`],
      ["Tiles", String(view.tilesTotal)], ["Priority", String(job.priority)], ["Created", when(job.created_at)],
      ["Heatmap scale", view.maxSamples ? `up to ${view.maxSamples} rays/px` : "—"]];
    if (job.batch_id) rows.push(["Batch", job.batch_id]);
    facts.replaceChildren(...rows.flatMap(([k, v]) => [el("dt", { text: k }), el("dd", { text: v })]));
  }

  let factsKey = null;
  function update() {
    updateDownloads();
    const key = `${view.tilesTotal}/${view.maxSamples}`;
    if (key !== factsKey) { factsKey = key; updateFacts(); }
  }

  return { downloadsPanel, detailsPanel, update };
}
