// Home page: the scene editor and the live job list, put together from their parts: the editor
// (home-editor.js), its validation (home-validation.js) and sampling summary with the time-limit field
// (home-sampling.js), the examples picker (home-examples.js), assets (home-assets.js), the job's options
// (home-options.js), the API token (home-token.js), submitting (home-submit.js) and the jobs (home-jobs.js).
// `/?from=<job id>` loads that job's scene and options to edit a copy.

import { api, ApiError } from "./api.js";
import { el, formatJson, jobTitle } from "./format.js";
import { offsetOf } from "./schema.js";
import { markUnreachable } from "./ui.js";
import { assetsView } from "./home-assets.js";
import { editorView } from "./home-editor.js";
import { examplesPicker } from "./home-examples.js";
import { jobList } from "./home-jobs.js";
import { optionsView } from "./home-options.js";
import { submitView } from "./home-submit.js";
import { tokenBox } from "./home-token.js";
import { validationView } from "./home-validation.js";

const EMPTY_SCENE = { image: { width: 160, height: 120 }, objects: [], lights: [] };

/** The editor's form and its parts, wired to each other. */
function editorForm(state) {
  const editor = editorView();
  const options = optionsView();
  const token = tokenBox();
  const validation = validationView(editor, state, (scene) => {
    options.timeLimit.update(state.schema, scene);
    options.sceneChanged(scene);
  });
  const picker = examplesPicker((ex) => { editor.setScene(ex.scene); validation.run(); });
  const assets = assetsView(editor, token, (path) => {
    validation.run();
    const at = state.parsed ? offsetOf(state.parsed.positions, path) : null;
    if (at !== null && at !== undefined) editor.jumpTo(at);
  });
  const form = el("form", { class: "panel editor-panel", id: "new-job", novalidate: true, "aria-labelledby": "new-job-title" },
    el("div", { class: "panel-head" },
      el("h2", { id: "new-job-title", text: "New render" }), el("div", { class: "toolbar" }, picker.el, editor.formatBtn)),
    editor.el, validation.el, assets.el, options.el, token.el);
  const submit = submitView(form, { state, validation, options, token });
  form.append(submit.el);

  // an edited scene is no longer the example picked: the picker shows none, so picking that example again
  // (to start over) is a change the picker reports
  editor.textarea.addEventListener("input", () => { picker.clear(); submit.note(""); validation.soon(); });
  editor.formatBtn.addEventListener("click", () => validation.run());
  return { form, editor, options, picker, validation, submit };
}

/** `/?from=<job id>`: that job's scene and options in the editor, to edit a copy. */
async function loadCopy(parts) {
  const from = new URLSearchParams(location.search).get("from");
  if (!from) return;
  const id = encodeURIComponent(from);
  try {
    const [job, scene] = await Promise.all([api(`/v1/jobs/${id}`), api(`/v1/jobs/${id}/scene`)]);
    parts.editor.setText(formatJson(scene));
    parts.options.copyOf(job);
    parts.picker.clear();
    parts.submit.note(`Editing a copy of ${jobTitle(job)}.`);
  } catch (e) {
    if (!(e instanceof ApiError)) throw e;
    parts.submit.note(`Could not load job ${from} to copy: ${e.message}`);
  }
}

export async function mountHome(root) {
  document.title = "Tessera · render service";
  const state = { schema: null, examples: [], parsed: null, problems: [], syntax: null };
  const parts = editorForm(state);
  const jobs = jobList();
  root.replaceChildren(el("div", { class: "home" }, parts.form, jobs.el));

  const [examples, schema] = await Promise.allSettled([api("/v1/examples"), api("/v1/schema/scene")]);
  if (schema.status === "fulfilled") state.schema = schema.value;
  state.examples = examples.status === "fulfilled" ? examples.value : [];
  parts.picker.fill(state.examples);
  parts.editor.setText(formatJson(state.examples.length ? state.examples[0].scene : EMPTY_SCENE));
  await loadCopy(parts);
  parts.validation.run();
  const failed = [examples, schema].find((r) => r.status === "rejected");
  if (failed) {
    markUnreachable(failed.reason);
    const what = schema.status === "rejected" ? "the scene schema" : "the examples";
    parts.validation.el.prepend(el("p", { class: "warn-text", text: `Could not load ${what}: ${failed.reason.message}` }));
  }
  parts.editor.updateCaret();
  jobs.refresh();
  window.tessera = { state, refresh: jobs.refresh };
}
