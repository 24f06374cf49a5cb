// Home page, submitting: the Render button checks the scene once more, sends it with the options
// (POST /v1/jobs) and opens the job; a scene the browser or the server refuses stays, with why.

import { api, ApiError } from "./api.js";
import { el } from "./format.js";

/**
 * The actions row of `form`. `validation` (home-validation.js) checks the scene into `state`; `options`
 * (home-options.js) makes the request; `token` (home-token.js) is saved before it is sent. Returns
 * { el, note(text) }: note() sets the line beside the button.
 */
export function submitView(form, { state, validation, options, token }) {
  const button = el("button", { type: "submit", id: "submit", class: "primary" }, "Render");
  const noteEl = el("span", { id: "submit-note", class: "submit-note", "aria-live": "polite" });
  const note = (text) => { noteEl.textContent = text; };

  async function send() {
    token.save();
    button.disabled = true;
    note("Submitting…");
    try {
      const job = await api("/v1/jobs", { method: "POST", body: options.request(state.parsed.value) });
      note("Queued. Opening the job…");
      location.assign(job.links?.viewer || `/jobs/${job.id}`);
    } catch (e) {
      button.disabled = false;
      note("");
      if (!(e instanceof ApiError)) throw e;
      token.failed(e);
      validation.showServer(e);
    }
  }

  form.addEventListener("submit", (ev) => {
    ev.preventDefault();
    note("");
    if (!validation.run()) {
      note(state.syntax ? "Fix the JSON first." : "Fix the problems above first.");
      validation.el.querySelector(".problem-link:not([disabled])")?.focus();
      return;
    }
    send();
  });

  return { el: el("div", { class: "actions" }, button, noteEl), note };
}
