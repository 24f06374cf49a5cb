// Job page, the Refine form of a finished progressive job: a tighter target error, a larger max_spp and/or
// a time limit, sent as POST /v1/jobs/{id}/continue. The server checks the values (it knows the job's
// settings and limits); its 4xx problems are shown beside the field they name. Once the job is refining,
// job.js follows its stream again.

import { api, ApiError } from "./api.js";
import { el } from "./format.js";
import { markUnreachable } from "./ui.js";

const FIELDS = [
  ["target_error", "Target error", { min: "0", max: "1", step: "any" }, "at most the job's: every pixel above it refines"],
  ["max_spp", "Max samples a pixel", { min: "1", step: "1" }, "at least the job's"],
  ["time_limit", "Time limit (s)", { min: "0", step: "any" }, "optional: no refinement pass starts after it"],
];

/**
 * The form for `job` (its Refine `button` opens it). `onContinued(job)` gets the job record the server
 * answered with (status running, revision + 1). Returns { el, open(), close() }.
 */
export function refineView(job, view, button, { onContinued }) {
  const inputs = {}, errors = {};
  const rows = FIELDS.map(([name, label, attrs, hint]) => {
    const input = el("input", { id: `refine-${name}`, name, type: "number", inputmode: "decimal", ...attrs,
      "aria-describedby": `refine-${name}-error refine-${name}-hint` });
    inputs[name] = input;
    errors[name] = el("span", { id: `refine-${name}-error`, class: "field-error", "aria-live": "polite" });
    return el("label", { class: "field" }, el("span", { text: label }), input,
      el("span", { id: `refine-${name}-hint`, class: "hint", text: hint }), errors[name]);
  });
  const now = el("p", { id: "refine-now", class: "hint" });
  const general = el("p", { id: "refine-error", class: "error-text", role: "alert", hidden: true });
  const send = el("button", { type: "submit", id: "refine-submit", class: "primary" }, "Refine");
  const cancel = el("button", { type: "button", id: "refine-cancel", class: "ghost" }, "Cancel");
  const form = el("form", { id: "refine-form", class: "refine-form", novalidate: true, hidden: true, "aria-label": "Refine this job" },
    now, el("div", { class: "options" }, rows), general, el("div", { class: "actions" }, send, cancel));

  function clearProblems() {
    general.hidden = true;
    general.textContent = "";
    for (const name of Object.keys(inputs)) { errors[name].textContent = ""; inputs[name].removeAttribute("aria-invalid"); }
  }

  /** The server's problems ("field: message"), each beside its field; the rest (409s, "body: ...") below. */
  function showProblems(err) {
    const rest = [];
    for (const p of err.problems.length ? err.problems : [err.message]) {
      const cut = p.indexOf(": ");
      const name = cut > 0 ? p.slice(0, cut) : "";
      if (inputs[name]) {
        errors[name].textContent = `${name}: ${p.slice(cut + 2)}`;
        inputs[name].setAttribute("aria-invalid", "true");
      } else rest.push(p);
    }
    if (rest.length) { general.hidden = false; general.textContent = `${err.status ? `${err.status}: ` : ""}${rest.join("; ")}`; }
    form.querySelector("[aria-invalid=true]")?.focus();
  }

  async function open() {
    form.hidden = false;
    button.setAttribute("aria-expanded", "true");
    clearProblems();
    const t = view.target;
    if (t && !inputs.target_error.value) inputs.target_error.value = String(Number((t / 2).toPrecision(2)));
    now.textContent = `Now: target error ${t ?? "—"}.`;
    inputs.target_error.focus();
    try {
      const s = (await api(`/v1/jobs/${encodeURIComponent(job.id)}/scene`)).sampling || {};
      now.textContent = `Now: target error ${s.target_error ?? t}, at most ${s.max_spp ?? 64} samples a pixel.`;
      inputs.max_spp.placeholder = String(s.max_spp ?? 64);
    } catch { /* the hint stays without max_spp */ }
  }

  function close() {
    form.hidden = true;
    button.setAttribute("aria-expanded", "false");
  }

  button.addEventListener("click", () => (form.hidden ? open() : close()));
  cancel.addEventListener("click", close);
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    clearProblems();
    const body = {}, bad = [];
    for (const [name] of FIELDS) {
      const input = inputs[name];
      if (input.validity.badInput) bad.push(`${name}: must be a number`);
      else if (input.value.trim() !== "") body[name] = Number(input.value);
    }
    if (bad.length) { showProblems(new ApiError("", { problems: bad })); return; }
    send.disabled = true;
    try {
      const j = await api(job.links.continue, { method: "POST", body });
      close();
      onContinued(j);
    } catch (e) {
      if (!(e instanceof ApiError)) throw e;
      markUnreachable(e);
      showProblems(e);
    } finally { send.disabled = false; }
  });

  return { el: form, open, close };
}
