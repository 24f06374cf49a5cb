// Home page, the job's options beside its scene: name, priority, tile size, time limit (home-sampling.js),
// AOVs and Denoise (denoising is guided by the AOVs, so Denoise checks and holds the AOVs box; unticking
// Denoise gives the AOVs box back as the person left it). A scene may ask to be denoised itself
// (`image.denoise`): the box follows the scene whenever that setting changes, and a box unticked on such a
// scene submits `"denoise": false`, the raw render.

import { el } from "./format.js";
import { timeLimitField } from "./home-sampling.js";

/**
 * The options row. Returns { el, timeLimit, request(scene), copyOf(job), sceneChanged(scene) }: request() is the
 * POST /v1/jobs body for `scene` with the options set; copyOf() fills the fields from a job (an edited copy of
 * it); sceneChanged() is told of each scene the editor parses (the Denoise box follows its `image.denoise`).
 */
export function optionsView() {
  const name = el("input", { id: "job-name", type: "text", placeholder: "optional", maxlength: "128", autocomplete: "off" });
  const priority = el("input", { id: "job-priority", type: "number", value: "0", min: "-1000", max: "1000", step: "1" });
  const tile = el("input", { id: "job-tile-size", type: "number", min: "8", max: "1024", step: "1", placeholder: "default" });
  const timeLimit = timeLimitField();
  const aovs = el("input", { id: "job-aovs", type: "checkbox" });
  const denoise = el("input", { id: "job-denoise", type: "checkbox" });
  let aovsChosen = false; // the AOVs box as the person set it, whatever Denoise did to it since
  aovs.addEventListener("change", () => { aovsChosen = aovs.checked; });
  const holdAovs = () => { aovs.disabled = denoise.checked; };
  const setDenoise = (on) => { denoise.checked = on; aovs.checked = on || aovsChosen; holdAovs(); };
  denoise.addEventListener("change", () => setDenoise(denoise.checked));
  // the last parsed scene's image.denoise: null before the first (whose asking ticks the box), undefined after a
  // job's options were copied (the next scene's setting is taken as it stands: the job's own choice stays)
  let sceneAsks = null;

  const field = (label, input, cls = "field") => el("label", { class: cls }, el("span", { text: label }), input);
  const row = el("div", { class: "options" },
    field("Name", name, "field grow"), field("Priority", priority), field("Tile size", tile),
    field("Time limit (s)", timeLimit.input),
    el("label", { class: "check", title: "Also render first-hit albedo, normal, depth and object id: the EXR + AOVs download" },
      aovs, el("span", { text: "AOVs" })),
    el("label", { class: "check", title: "Denoise the finished image with Open Image Denoise, guided by albedo and normals; the raw render stays available" },
      denoise, el("span", { text: "Denoise" })));

  function request(scene) {
    const body = { scene, priority: Number(priority.value || 0) };
    if (name.value.trim()) body.name = name.value.trim();
    if (tile.value.trim()) body.tile_size = Number(tile.value);
    const limit = timeLimit.value();
    if (limit !== null) body.time_limit = limit;
    if (denoise.checked) body.denoise = true;
    else {
      if (scene?.image?.denoise === true) body.denoise = false; // the scene asks, the person said no
      if (aovs.checked) body.aovs = true;
    }
    return body;
  }

  function sceneChanged(scene) {
    const asks = scene?.image?.denoise === true;
    if (asks !== sceneAsks) {
      // a new setting in the scene moves the box; edits that leave it as it was leave the person's choice
      if (sceneAsks !== undefined && (sceneAsks !== null || asks)) setDenoise(asks);
      sceneAsks = asks;
    }
  }

  function copyOf(job) {
    name.value = job.name ? `${job.name.slice(0, 123)} copy` : ""; // job names allow no brackets
    priority.value = String(job.priority);
    tile.value = String(job.tile_size);
    aovs.checked = aovsChosen = Boolean(job.aovs);
    denoise.checked = Boolean(job.denoise);
    holdAovs();
    sceneAsks = undefined; // the job's own choice stands until the copy's scene changes its setting
    timeLimit.input.value = job.meta?.time_limit ? String(job.meta.time_limit) : "";
  }

  return { el: row, timeLimit, request, copyOf, sceneChanged };
}
