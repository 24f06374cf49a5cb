// Home page, the scene editor: the JSON textarea, its caret position and the Format button.

import { el, formatJson } from "./format.js";
import { lineCol } from "./schema.js";

/**
 * The editor. Returns { el, textarea, formatBtn, text(), setText(text), setScene(value), jumpTo(offset),
 * updateCaret() }. The Format button re-indents the JSON it holds; what it cannot parse is left as typed
 * (the validation says why).
 */
export function editorView() {
  const textarea = el("textarea", {
    id: "scene-editor", class: "code", spellcheck: "false", autocapitalize: "off", autocomplete: "off",
    "aria-label": "Scene JSON", "aria-describedby": "validation", rows: "22", wrap: "off",
  });
  const caret = el("span", { class: "caret-pos", "aria-hidden": "true" });
  const formatBtn = el("button", { type: "button", id: "format", class: "ghost", title: "Re-indent the JSON" }, "Format");

  function updateCaret() {
    const { line, column } = lineCol(textarea.value, textarea.selectionStart);
    caret.textContent = `Ln ${line}, Col ${column}`;
  }

  /** Put the caret at `offset` and scroll its line into view, a few lines below the top. */
  function jumpTo(offset) {
    textarea.focus();
    textarea.setSelectionRange(offset, offset);
    const { line } = lineCol(textarea.value, offset);
    const lh = parseFloat(getComputedStyle(textarea).lineHeight) || 18;
    textarea.scrollTop = Math.max(0, (line - 4) * lh);
    updateCaret();
  }

  textarea.addEventListener("keyup", updateCaret);
  textarea.addEventListener("click", updateCaret);
  formatBtn.addEventListener("click", () => {
    try { textarea.value = formatJson(JSON.parse(textarea.value)); } catch { /* shown by validation */ }
  });

  return {
    el: el("div", { class: "editor-wrap" }, textarea, caret),
    textarea, formatBtn, updateCaret, jumpTo,
    text: () => textarea.value,
    setText(text) { textarea.value = text; },
    setScene(value) { textarea.value = formatJson(value); textarea.scrollTop = 0; },
  };
}
