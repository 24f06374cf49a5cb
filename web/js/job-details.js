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
  // a job with AOVs / a denoised job: the EXR with AOV channels, the raw render beside the denoised one
  if (links.image_exr_aovs) downloads.splice(2, 0, dl("dl-exr-aovs", "EXR + AOVs", "image_exr_aovs", "adds albedo.R/G/B, N.X/Y/Z, Z and id channels"));
  if (links.raw_png) downloads.splice(1, 0, dl("dl-raw-png", "Raw PNG", "raw_png", "the render before denoising"));
  if (links.raw_exr) downloads.splice(3, 0, dl("dl-raw-exr", "Raw EXR", "raw_exr", "the render before denoising, linear float"));
  // a link's query (?aovs=1, ?raw=1) goes into the file name: image.exr?aovs=1 -> <job>-image-aovs.exr
  const fileName = (href) => {
    const [path, query] = href.split("?");
    const [base, ext] = path.split("/").pop().split(".");
    const tag = query ? `-${query.split("=")[0]}` : "";
    return `${job.name || job.id}-${base}${tag}.${ext}`;
  };
  const partialHref = (href) => `${href}${href.includes("?") ? "&" : "?"}partial=1`;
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
      if (st === "done") { a.href = href; a.setAttribute("download", fileName(href)); a.removeAttribute("aria-disabled"); a.classList.remove("partial"); }
      else if (view.tilesDone > 0 && a.dataset.key !== "image_ppm") {
        a.href = partialHref(href); a.removeAttribute("download"); a.removeAttribute("aria-disabled"); a.classList.add("partial");
      } else { a.removeAttribute("href"); a.setAttribute("aria-disabled", "true"); }
    }
    note.textContent = st === "done" ? `Final images (EXR carries linear float RGB and the exact per-pixel ray counts${job.denoise ? "; Image is denoised, Raw is the render as traced" : ""}).`
      : view.tilesDone > 0 ? "The job is not done: these links give the tiles rendered so far (partial)."
        : "Downloads become available as tiles finish.";
  }

  function updateFacts() {
    const when = (t) => (t ? new Date(t * 1000).toLocaleString() : "—");
    const rows = [["Job id", job.id], ["Size", `${view.W} × ${view.H} px`], ["Tile size", `${job.tile_size} px`],
      ["Tiles", String(view.tilesTotal)], ["Priority", String(job.priority)], ["Created", when(job.created_at)],
      ["Heatmap scale", view.maxSamples ? `up to ${view.maxSamples} rays/px` : "—"],
      ["Outputs", job.denoise ? "denoised (+ raw), AOVs" : job.aovs ? "AOVs (albedo, N, Z, id)" : "image"]];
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
