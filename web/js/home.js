// Home page: the scene editor (examples, inline schema validation, submit) and the live job list.

import { api, ApiError, getToken, setToken } from "./api.js";
import { ago, duration, el, formatJson, jobTitle, TERMINAL } from "./format.js";
import { progressBar } from "./progress.js";
import { JsonSyntaxError, lineCol, offsetOf, parseWithPositions, validate } from "./schema.js";
import { markReachable, markUnreachable } from "./ui.js";

const LIST_INTERVAL = 1000;

export async function mountHome(root) {
  document.title = "Tessera · render service";
  const state = { schema: null, examples: [], parsed: null, problems: [], syntax: null };

  // ---------------------------------------------------------------- editor
  const picker = el("select", { id: "example", "aria-label": "Example scene" },
    el("option", { value: "", text: "Loading examples…" }));
  const formatBtn = el("button", { type: "button", id: "format", class: "ghost", title: "Re-indent the JSON" }, "Format");
  const editor = el("textarea", {
    id: "scene-editor", class: "code", spellcheck: "false", autocapitalize: "off", autocomplete: "off",
    "aria-label": "Scene JSON", "aria-describedby": "validation", rows: "22", wrap: "off",
  });
  const caret = el("span", { class: "caret-pos", "aria-hidden": "true" });
  const validation = el("div", { id: "validation", class: "validation", "aria-live": "polite" });
  const nameIn = el("input", { id: "job-name", type: "text", placeholder: "optional", maxlength: "128", autocomplete: "off" });
  const prioIn = el("input", { id: "job-priority", type: "number", value: "0", min: "-1000", max: "1000", step: "1" });
  const tileIn = el("input", { id: "job-tile-size", type: "number", min: "8", max: "1024", step: "1", placeholder: "default" });
  // a progressive scene renders by passes and can stop at a time limit (the job's time_limit, seconds)
  const timeIn = el("input", { id: "job-time-limit", type: "number", min: "0", step: "any", placeholder: "none", disabled: true,
    title: "Progressive scenes (sampling.mode \"progressive\"): no refinement pass starts after this many seconds; the image is always whole" });
  const aovsIn = el("input", { id: "job-aovs", type: "checkbox" });
  const denoiseIn = el("input", { id: "job-denoise", type: "checkbox" });
  denoiseIn.addEventListener("change", () => { if (denoiseIn.checked) aovsIn.checked = true; aovsIn.disabled = denoiseIn.checked; });
  const tokenIn = el("input", { id: "api-token", type: "password", autocomplete: "off", placeholder: "only if the server has one",
    value: getToken() });
  tokenIn.addEventListener("change", () => setToken(tokenIn.value.trim()));
  const tokenBox = el("details", { class: "token-box", id: "token-box" }, el("summary", { text: "API token" }),
    el("label", { class: "field" }, el("span", { text: "Bearer token" }), tokenIn),
    el("p", { class: "hint", text: "Kept in this browser only. Needed when the server runs with TESSERA_API_TOKEN." }));
  // assets: choose or drop an image / OBJ -> POST /v1/assets -> referenced by id in the scene
  const assetInput = el("input", { type: "file", id: "asset-file", class: "visually-hidden", multiple: true,
    accept: "image/*,.png,.jpg,.jpeg,.exr,.hdr,.tif,.tiff,.ppm,.obj" });
  const assetBtn = el("button", { type: "button", id: "asset-add", class: "ghost" }, "Add image or OBJ…");
  const assetList = el("ul", { id: "asset-list", class: "asset-list", "aria-live": "polite" });
  const assetBox = el("div", { class: "assets", id: "assets" },
    el("div", { class: "assets-head" }, assetBtn, assetInput,
      el("span", { class: "hint", text: "or drop a file on the editor: it is uploaded and added to the scene by its id" })),
    assetList);
  const submit = el("button", { type: "submit", id: "submit", class: "primary" }, "Render");
  const submitNote = el("span", { id: "submit-note", class: "submit-note", "aria-live": "polite" });

  const form = el("form", { class: "panel editor-panel", id: "new-job", novalidate: true, "aria-labelledby": "new-job-title" },
    el("div", { class: "panel-head" },
      el("h2", { id: "new-job-title", text: "New render" }),
      el("div", { class: "toolbar" }, el("label", { class: "inline" }, el("span", { text: "Example" }), picker), formatBtn)),
    el("div", { class: "editor-wrap" }, editor, caret),
    validation,
    assetBox,
    el("div", { class: "options" },
      el("label", { class: "field grow" }, el("span", { text: "Name" }), nameIn),
      el("label", { class: "field" }, el("span", { text: "Priority" }), prioIn),
      el("label", { class: "field" }, el("span", { text: "Tile size" }), tileIn),
      el("label", { class: "field" }, el("span", { text: "Time limit (s)" }), timeIn),
      el("label", { class: "check", title: "Also render first-hit albedo, normal, depth and object id: the EXR + AOVs download" },
        aovsIn, el("span", { text: "AOVs" })),
      el("label", { class: "check", title: "Denoise the finished image with Open Image Denoise, guided by albedo and normals; the raw render stays available" },
        denoiseIn, el("span", { text: "Denoise" }))),
    tokenBox,
    el("div", { class: "actions" }, submit, submitNote));

  // ---------------------------------------------------------------- job list
  const list = el("ul", { id: "job-list", class: "job-list", "aria-label": "Jobs" });
  const listNote = el("p", { id: "job-list-note", class: "list-note", "aria-live": "polite" });
  const jobsCount = el("span", { class: "count", id: "jobs-count" });
  const jobsPanel = el("section", { class: "panel jobs-panel", "aria-labelledby": "jobs-title" },
    el("div", { class: "panel-head" }, el("h2", { id: "jobs-title" }, "Jobs ", jobsCount)),
    listNote, list);

  root.replaceChildren(el("div", { class: "home" }, form, jobsPanel));

  // ---------------------------------------------------------------- validation
  function problemItem(path, message, offset) {
    const li = el("li", { class: "problem" });
    const btn = el("button", { type: "button", class: "problem-link", title: "Show in the editor" });
    if (path) btn.append(el("code", { text: path }), ": ");
    btn.append(message);
    if (offset !== undefined && offset !== null) {
      const { line } = lineCol(editor.value, offset);
      btn.append(el("span", { class: "where", text: ` line ${line}` }));
      btn.addEventListener("click", () => jumpTo(offset));
    } else btn.disabled = true;
    li.append(btn);
    return li;
  }

  function jumpTo(offset) {
    editor.focus();
    editor.setSelectionRange(offset, offset);
    const { line } = lineCol(editor.value, offset);
    const lh = parseFloat(getComputedStyle(editor).lineHeight) || 18;
    editor.scrollTop = Math.max(0, (line - 4) * lh);
    updateCaret();
  }

  // the scene's sampling settings as the server will read them: its own, else the schema's defaults (a scene
  // without a sampling block samples as the server's default says)
  function samplingOf(scene) {
    const defaults = state.schema?.properties?.sampling?.default || {};
    return { ...defaults, ...(scene?.sampling || {}) };
  }

  function summary(scene) {
    const img = scene.image || { width: 640, height: 480 };
    const parts = [`${img.width ?? 640} × ${img.height ?? 480} px`];
    parts.push(`${(scene.objects || []).length} object${(scene.objects || []).length === 1 ? "" : "s"}`);
    parts.push(`${(scene.lights || []).length} light${(scene.lights || []).length === 1 ? "" : "s"}`);
    const s = samplingOf(scene);
    parts.push(s.mode === "uniform" ? `uniform ${s.spp ?? 4} spp` : s.mode === "progressive"
      ? `progressive to error ${s.target_error ?? "default"}, up to ${s.max_spp ?? 64} spp` : `adaptive, depth ${s.max_depth ?? 2}`);
    return parts.join(" · ");
  }

  function runValidation() {
    state.syntax = null;
    state.parsed = null;
    state.problems = [];
    validation.replaceChildren();
    let parsed;
    try {
      parsed = parseWithPositions(editor.value);
    } catch (e) {
      if (!(e instanceof JsonSyntaxError)) throw e;
      state.syntax = e;
      validation.className = "validation error";
      validation.dataset.state = "syntax";
      validation.append(el("p", { class: "summary" }, el("strong", { text: "Invalid JSON" })),
        el("ul", { class: "problems" }, problemItem("", e.message, e.offset)));
      return false;
    }
    state.parsed = parsed;
    timeIn.disabled = samplingOf(parsed.value).mode !== "progressive";
    if (parsed.value === null || typeof parsed.value !== "object" || Array.isArray(parsed.value)) {
      state.problems = [{ path: "", message: "a scene is a JSON object { … }" }];
    } else if (state.schema) {
      state.problems = validate(state.schema, parsed.value);
    }
    if (state.problems.length) {
      const n = state.problems.length;
      validation.className = "validation error";
      validation.dataset.state = "schema";
      validation.append(el("p", { class: "summary" }, el("strong", { text: `${n} problem${n === 1 ? "" : "s"}` }),
        " with the scene (checked against the server's JSON Schema):"),
        el("ul", { class: "problems" }, state.problems.slice(0, 50).map((p) =>
          problemItem(p.path || "(scene)", p.message, offsetOf(parsed.positions, p.path)))));
      return false;
    }
    validation.className = "validation ok";
    validation.dataset.state = "ok";
    validation.append(el("p", { class: "summary" },
      el("strong", { text: state.schema ? "Valid scene" : "Well-formed JSON" }), " · ", summary(parsed.value),
      state.schema ? "" : " (schema not loaded; the server will check it)"));
    return true;
  }

  function showServerProblems(err) {
    validation.className = "validation error";
    validation.dataset.state = "server";
    const items = (err.problems.length ? err.problems : [err.message]).map((p) => {
      let path = "", msg = p;
      const cut = p.indexOf(": ");
      if (cut > 0 && !/\s/.test(p.slice(0, cut))) { path = p.slice(0, cut); msg = p.slice(cut + 2); }
      const scenePath = path.startsWith("scene.") ? path.slice(6) : path === "scene" ? "" : null;
      const offset = scenePath !== null && state.parsed ? offsetOf(state.parsed.positions, scenePath) : null;
      return problemItem(scenePath !== null ? scenePath || "(scene)" : path, msg, offset);
    });
    validation.replaceChildren(el("p", { class: "summary" }, el("strong", { text: "The server rejected the job" }),
      ` (${err.status}): ${err.data?.detail && typeof err.data.detail === "string" ? err.data.detail : err.message}`),
      el("ul", { class: "problems" }, items));
  }

  let vTimer = null;
  editor.addEventListener("input", () => { submitNote.textContent = ""; clearTimeout(vTimer); vTimer = setTimeout(runValidation, 150); });
  const updateCaret = () => {
    const { line, column } = lineCol(editor.value, editor.selectionStart);
    caret.textContent = `Ln ${line}, Col ${column}`;
  };
  editor.addEventListener("keyup", updateCaret);
  editor.addEventListener("click", updateCaret);
  formatBtn.addEventListener("click", () => {
    try { editor.value = formatJson(JSON.parse(editor.value)); } catch { /* shown by validation */ }
    runValidation();
  });
  picker.addEventListener("change", () => {
    const ex = state.examples.find((e) => e.name === picker.value);
    if (ex) { editor.value = formatJson(ex.scene); editor.scrollTop = 0; runValidation(); }
  });

  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    clearTimeout(vTimer);
    submitNote.textContent = "";
    if (!runValidation()) {
      submitNote.textContent = state.syntax ? "Fix the JSON first." : "Fix the problems above first.";
      validation.querySelector(".problem-link:not([disabled])")?.focus();
      return;
    }
    const body = { scene: state.parsed.value, priority: Number(prioIn.value || 0) };
    if (nameIn.value.trim()) body.name = nameIn.value.trim();
    if (tileIn.value.trim()) body.tile_size = Number(tileIn.value);
    if (!timeIn.disabled && timeIn.value.trim()) body.time_limit = Number(timeIn.value);
    if (denoiseIn.checked) body.denoise = true;
    else if (aovsIn.checked) body.aovs = true;
    setToken(tokenIn.value.trim());
    submit.disabled = true;
    submitNote.textContent = "Submitting…";
    try {
      const job = await api("/v1/jobs", { method: "POST", body });
      submitNote.textContent = "Queued. Opening the job…";
      location.assign(job.links?.viewer || `/jobs/${job.id}`);
    } catch (e) {
      submit.disabled = false;
      submitNote.textContent = "";
      if (!(e instanceof ApiError)) throw e;
      if (e.status === 401) { tokenBox.open = true; tokenIn.focus(); }
      if (e.unreachable) markUnreachable(e);
      showServerProblems(e);
    }
  });

  // ---------------------------------------------------------------- assets
  const IMAGE_KINDS = new Set(["png", "jpeg", "exr", "hdr", "tiff", "ppm"]);

  function uniqueName(base, taken) {
    let stem = base.replace(/\.[^.]*$/, "").replace(/[^A-Za-z0-9_.-]+/g, "_").replace(/^[.-]+/, "").slice(0, 56) || "asset";
    let name = stem, k = 2;
    while (taken.has(name)) name = `${stem}_${k++}`;
    return name;
  }

  /** Add a reference to the uploaded asset to the scene in the editor; return what was added, or null. */
  function insertAsset(asset, filename) {
    let scene;
    try { scene = JSON.parse(editor.value); } catch { return null; }
    if (!scene || typeof scene !== "object" || Array.isArray(scene)) return null;
    if (IMAGE_KINDS.has(asset.kind)) {
      scene.textures = scene.textures && typeof scene.textures === "object" ? scene.textures : {};
      const name = uniqueName(filename, new Set(Object.keys(scene.textures)));
      scene.textures[name] = { type: "image", asset: asset.id };
      editor.value = formatJson(scene);
      return { what: `texture “${name}”`, path: `textures.${name}` };
    }
    if (asset.kind === "obj") {
      scene.materials = scene.materials && typeof scene.materials === "object" ? scene.materials : {};
      let material = Object.keys(scene.materials)[0];
      if (!material) { material = "default"; scene.materials[material] = {}; }
      scene.objects = Array.isArray(scene.objects) ? scene.objects : [];
      scene.objects.push({ type: "mesh", asset: asset.id, material, name: filename.slice(0, 128) });
      editor.value = formatJson(scene);
      return { what: `mesh object ${scene.objects.length - 1}`, path: `objects[${scene.objects.length - 1}]` };
    }
    return null;
  }

  async function uploadFiles(files) {
    for (const file of files) {
      const li = el("li", { class: "asset uploading" }, el("code", { text: file.name }), el("span", { class: "muted", text: " uploading…" }));
      assetList.prepend(li);
      setToken(tokenIn.value.trim());
      try {
        const asset = await api("/v1/assets", { method: "POST", body: file });
        const added = insertAsset(asset, file.name);
        li.className = "asset";
        li.dataset.id = asset.id;
        li.dataset.kind = asset.kind;
        li.replaceChildren(el("code", { text: file.name }),
          el("span", { class: "muted", text: ` ${asset.kind}, ${(asset.size / 1024).toFixed(1)} KB · ` }),
          el("code", { class: "asset-id", text: asset.id, title: "the asset id; reference it as \"asset\": \"…\"" }),
          el("span", { text: added ? ` · added as ${added.what}` : " · fix the scene JSON, then reference this id" }));
        if (added) {
          runValidation();
          const at = state.parsed ? offsetOf(state.parsed.positions, added.path) : null;
          if (at !== null && at !== undefined) jumpTo(at);
        }
      } catch (e) {
        if (!(e instanceof ApiError)) throw e;
        if (e.status === 401) { tokenBox.open = true; tokenIn.focus(); }
        if (e.unreachable) markUnreachable(e);
        li.className = "asset error";
        li.replaceChildren(el("code", { text: file.name }), el("span", { class: "error-text", text: ` not uploaded: ${e.message}` }));
      }
    }
  }

  assetBtn.addEventListener("click", () => assetInput.click());
  assetInput.addEventListener("change", () => { const files = [...assetInput.files]; assetInput.value = ""; uploadFiles(files); });
  editor.addEventListener("dragover", (ev) => {
    if (![...(ev.dataTransfer?.types || [])].includes("Files")) return;
    ev.preventDefault();
    editor.classList.add("drop-target");
  });
  editor.addEventListener("dragleave", () => editor.classList.remove("drop-target"));
  editor.addEventListener("drop", (ev) => {
    editor.classList.remove("drop-target");
    const files = [...(ev.dataTransfer?.files || [])];
    if (!files.length) return;
    ev.preventDefault();
    uploadFiles(files);
  });

  // ---------------------------------------------------------------- clone a job (/?from=<job id>)
  async function loadClone() {
    const from = new URLSearchParams(location.search).get("from");
    if (!from) return;
    try {
      const [job, scene] = await Promise.all([api(`/v1/jobs/${encodeURIComponent(from)}`),
        api(`/v1/jobs/${encodeURIComponent(from)}/scene`)]);
      editor.value = formatJson(scene);
      nameIn.value = job.name ? `${job.name.slice(0, 123)} copy` : ""; // job names allow no brackets
      prioIn.value = String(job.priority);
      tileIn.value = String(job.tile_size);
      aovsIn.checked = Boolean(job.aovs); denoiseIn.checked = Boolean(job.denoise); aovsIn.disabled = denoiseIn.checked;
      timeIn.value = job.meta?.time_limit ? String(job.meta.time_limit) : "";
      picker.value = "";
      submitNote.textContent = `Editing a copy of ${jobTitle(job)}.`;
    } catch (e) {
      if (!(e instanceof ApiError)) throw e;
      submitNote.textContent = `Could not load job ${from} to copy: ${e.message}`;
    }
  }

  // ---------------------------------------------------------------- load examples + schema
  const [examples, schema] = await Promise.allSettled([api("/v1/examples"), api("/v1/schema/scene")]);
  if (schema.status === "fulfilled") state.schema = schema.value;
  if (examples.status === "fulfilled" && examples.value.length) {
    state.examples = examples.value;
    picker.replaceChildren(...state.examples.map((e) => el("option", { value: e.name, text: e.name })));
    editor.value = formatJson(state.examples[0].scene);
  } else {
    picker.replaceChildren(el("option", { value: "", text: "No examples" }));
    picker.disabled = true;
    editor.value = formatJson({ image: { width: 160, height: 120 }, objects: [], lights: [] });
  }
  await loadClone();
  runValidation();
  const failed = [examples, schema].find((r) => r.status === "rejected");
  if (failed) {
    markUnreachable(failed.reason);
    validation.prepend(el("p", { class: "warn-text", text: `Could not load ${schema.status === "rejected" ? "the scene schema" : "the examples"}: ${failed.reason.message}` }));
  }
  updateCaret();

  // ---------------------------------------------------------------- live job list
  const rows = new Map();

  function thumbSrc(job) {
    if (job.status === "done") return job.links.image_png;
    if (job.progress.tiles_done > 0) return `${job.links.image_png}?partial=1&n=${job.progress.tiles_done}`;
    return null;
  }

  function makeRow(job) {
    const img = el("img", { alt: "", width: "64", height: "48", decoding: "async" });
    img.addEventListener("error", () => { img.hidden = true; });
    img.addEventListener("load", () => { img.hidden = false; });
    const r = {
      li: el("li", { class: "job", dataset: { id: job.id } }),
      img, thumbAt: 0, thumbSrc: null,
      name: el("span", { class: "job-name" }),
      sub: el("span", { class: "job-sub" }),
      bar: progressBar({ mini: true }),
      badge: el("span", { class: "badge" }),
      pct: el("span", { class: "job-pct" }),
      elapsed: el("span", { class: "job-elapsed" }),
    };
    r.li.append(el("a", { class: "job-link", href: `/jobs/${encodeURIComponent(job.id)}` },
      el("span", { class: "thumb" }, img),
      el("span", { class: "job-main" }, r.name, r.sub, r.bar.el),
      el("span", { class: "job-side" }, r.badge, r.pct, r.elapsed)));
    return r;
  }

  function updateRow(r, job) {
    const p = job.progress;
    const pct = Math.round((p.fraction || 0) * 100);
    r.li.dataset.status = job.status;
    r.name.textContent = jobTitle(job);
    r.name.title = job.id;
    r.sub.textContent = `${job.width} × ${job.height} · ${p.tiles_done}/${p.tiles_total} tiles · ${ago(job.created_at)}` +
      (job.status === "failed" && job.error ? ` · ${job.error}` : "");
    r.bar.set(p.tiles_done, p.tiles_total, job.status, `${jobTitle(job)}: ${pct}%`);
    r.badge.className = `badge status-${job.status}`;
    r.badge.textContent = job.status;
    r.pct.textContent = `${pct}%`;
    r.elapsed.textContent = p.elapsed !== null ? duration(p.elapsed) : job.status === "queued" ? "waiting" : "—";
    const src = thumbSrc(job);
    const now = performance.now();
    if (src && src !== r.thumbSrc && (job.status === "done" || now - r.thumbAt > 2000 || !r.thumbSrc)) {
      r.thumbSrc = src;
      r.thumbAt = now;
      r.img.src = src;
    }
    if (!src) r.img.hidden = true;
  }

  let listTimer = null;
  async function refresh() {
    clearTimeout(listTimer);
    try {
      const data = await api("/v1/jobs?limit=50");
      markReachable();
      const seen = new Set();
      data.items.forEach((job, k) => {
        seen.add(job.id);
        let r = rows.get(job.id);
        if (!r) { r = makeRow(job); rows.set(job.id, r); }
        updateRow(r, job);
        if (list.children[k] !== r.li) list.insertBefore(r.li, list.children[k] || null);
      });
      for (const [id, r] of rows) if (!seen.has(id)) { r.li.remove(); rows.delete(id); }
      jobsCount.textContent = data.total ? String(data.total) : "";
      const active = data.items.filter((j) => !TERMINAL.has(j.status)).length;
      listNote.textContent = data.total === 0 ? "No jobs yet. Pick an example and press Render."
        : `${active ? `${active} active · ` : ""}${data.total > data.items.length ? `showing the newest ${data.items.length} of ${data.total}` : `${data.total} job${data.total === 1 ? "" : "s"}`}`;
      listNote.className = "list-note";
    } catch (e) {
      if (!(e instanceof ApiError)) throw e;
      markUnreachable(e);
      listNote.textContent = `Could not load the jobs: ${e.message}`;
      listNote.className = "list-note error-text";
    }
    listTimer = setTimeout(refresh, LIST_INTERVAL);
  }
  refresh();
  window.tessera = { state, refresh };
}


