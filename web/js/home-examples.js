// Home page, the examples picker: the server's example scenes (/v1/examples); picking one puts it in the editor.

import { el } from "./format.js";

/**
 * The picker. `onPick(example)` is called with the example chosen. Returns { el, fill(examples), clear() }:
 * fill() offers `examples` (a list of { name, scene }); clear() leaves nothing picked (an edited copy of a job).
 */
export function examplesPicker(onPick) {
  let examples = [];
  const picker = el("select", { id: "example", "aria-label": "Example scene" },
    el("option", { value: "", text: "Loading examples…" }));
  picker.addEventListener("change", () => {
    const ex = examples.find((e) => e.name === picker.value);
    if (ex) onPick(ex);
  });
  return {
    el: el("label", { class: "inline" }, el("span", { text: "Example" }), picker),
    fill(list) {
      examples = list;
      if (list.length) {
        picker.replaceChildren(...list.map((e) => el("option", { value: e.name, text: e.name })));
      } else {
        picker.replaceChildren(el("option", { value: "", text: "No examples" }));
        picker.disabled = true;
      }
    },
    clear() { picker.value = ""; },
  };
}
