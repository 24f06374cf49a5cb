// Home page, the validation panel under the editor: the scene checked as it is typed (JSON syntax, then the
// server's JSON Schema: schema.js, whose unknown-key problems carry a "did you mean" hint), each problem a
// link to its line, and the problems of a job the server refused (422), placed in the scene where they name it
// (or, when the server could not be reached, that the job was not sent).

import { el } from "./format.js";
import { JsonSyntaxError, lineCol, offsetOf, parseWithPositions, validate } from "./schema.js";
import { summary } from "./home-sampling.js";

const SHOWN = 50;
// typing is checked once it pauses this long (ms)
const TYPING_PAUSE = 150;

/** A problem as a list item: a button that puts the caret where it is (`offset`) in `editor`, if known. */
function problemItem(editor, path, message, offset) {
  const btn = el("button", { type: "button", class: "problem-link", title: "Show in the editor" });
  if (path) btn.append(el("code", { text: path }), ": ");
  btn.append(message);
  if (offset !== undefined && offset !== null) {
    btn.append(el("span", { class: "where", text: ` line ${lineCol(editor.text(), offset).line}` }));
    btn.addEventListener("click", () => editor.jumpTo(offset));
  } else btn.disabled = true;
  return el("li", { class: "problem" }, btn);
}

/** A server problem "scene.objects[0].material: unknown material": the path in the scene (at its place in
 * the `parsed` document, if any) and the message. */
function serverItem(editor, parsed, p) {
  let path = "", msg = p;
  const cut = p.indexOf(": ");
  if (cut > 0 && !/\s/.test(p.slice(0, cut))) { path = p.slice(0, cut); msg = p.slice(cut + 2); }
  const scenePath = path.startsWith("scene.") ? path.slice(6) : path === "scene" ? "" : null;
  const offset = scenePath !== null && parsed ? offsetOf(parsed.positions, scenePath) : null;
  return problemItem(editor, scenePath !== null ? scenePath || "(scene)" : path, msg, offset);
}

function schemaProblems(schema, value) {
  if (value === null || typeof value !== "object" || Array.isArray(value)) {
    return [{ path: "", message: "a scene is a JSON object { … }" }];
  }
  return schema ? validate(schema, value) : [];
}

/**
 * The panel for `editor` (home-editor.js). `state` (the page's) gets `parsed` ({ value, positions } or null),
 * `problems` and `syntax` (the JSON error or null); its `schema` is read. `onParsed(value)` is told each
 * well-formed document, valid or not. Returns { el, run(), soon(), showServer(err) }: run() checks the editor's
 * text, shows the outcome and says whether the scene can be sent; soon() runs it once typing pauses.
 */
export function validationView(editor, state, onParsed = () => {}) {
  const panel = el("div", { id: "validation", class: "validation", "aria-live": "polite" });

  function show(kind, summaryLine, items = null) {
    panel.className = `validation ${kind === "ok" ? "ok" : "error"}`;
    panel.dataset.state = kind;
    panel.replaceChildren(summaryLine, ...(items ? [el("ul", { class: "problems" }, items)] : []));
  }

  let timer = null;
  function soon() {
    clearTimeout(timer);
    timer = setTimeout(run, TYPING_PAUSE);
  }

  function run() {
    clearTimeout(timer);
    state.syntax = null;
    state.parsed = null;
    state.problems = [];
    try {
      state.parsed = parseWithPositions(editor.text());
    } catch (e) {
      if (!(e instanceof JsonSyntaxError)) throw e;
      state.syntax = e;
      show("syntax", el("p", { class: "summary" }, el("strong", { text: "Invalid JSON" })), [problemItem(editor, "", e.message, e.offset)]);
      return false;
    }
    const { value, positions } = state.parsed;
    onParsed(value);
    state.problems = schemaProblems(state.schema, value);
    const n = state.problems.length;
    if (n) {
      show("schema", el("p", { class: "summary" }, el("strong", { text: `${n} problem${n === 1 ? "" : "s"}` }),
        " with the scene (checked against the server's JSON Schema):"),
      state.problems.slice(0, SHOWN).map((p) => problemItem(editor, p.path || "(scene)", p.message, offsetOf(positions, p.path))));
      return false;
    }
    show("ok", el("p", { class: "summary" },
      el("strong", { text: state.schema ? "Valid scene" : "Well-formed JSON" }), " · ", summary(state.schema, value),
      state.schema ? "" : " (schema not loaded; the server will check it)"));
    return true;
  }

  function showServer(err) {
    if (err.unreachable) { // the request never got an answer: nothing was judged, the scene may be fine
      show("unsent", el("p", { class: "summary" }, el("strong", { text: "The job was not sent" }),
        `: ${err.message} The scene is kept; press Render again once the server answers.`));
      return;
    }
    const detail = typeof err.data?.detail === "string" && err.data.detail ? err.data.detail : err.message;
    show("server", el("p", { class: "summary" }, el("strong", { text: "The server rejected the job" }), ` (${err.status}): ${detail}`),
      (err.problems.length ? err.problems : [err.message]).map((p) => serverItem(editor, state.parsed, p)));
  }

  return { el: panel, run, soon, showServer };
}
