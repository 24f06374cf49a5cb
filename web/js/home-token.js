// Home page, the API token box: a bearer token kept in this browser (api.js sends it with every change).

import { getToken, setToken } from "./api.js";
import { el } from "./format.js";
import { markUnreachable } from "./ui.js";

/**
 * The token box. Returns { el, save(), failed(err) }: save() keeps what is typed before a request is sent;
 * failed(err) is told an ApiError: a 401 opens the box, an unreachable server is marked so.
 */
export function tokenBox() {
  const input = el("input", { id: "api-token", type: "password", autocomplete: "off", placeholder: "only if the server has one",
    value: getToken() });
  const box = el("details", { class: "token-box", id: "token-box" }, el("summary", { text: "API token" }),
    el("label", { class: "field" }, el("span", { text: "Bearer token" }), input),
    el("p", { class: "hint", text: "Kept in this browser only. Needed when the server runs with TESSERA_API_TOKEN." }));
  const save = () => setToken(input.value.trim());
  input.addEventListener("change", save);
  return {
    el: box,
    save,
    failed(err) {
      if (err.status === 401) { box.open = true; input.focus(); }
      if (err.unreachable) markUnreachable(err);
    },
  };
}
