// Formatting helpers shared by the pages.

export function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "class") e.className = v;
    else if (k === "text") e.textContent = v;
    else if (k === "dataset") Object.assign(e.dataset, v);
    else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else e.setAttribute(k, v === true ? "" : v);
  }
  for (const c of children.flat()) if (c !== null && c !== undefined && c !== false) e.append(c);
  return e;
}

export function duration(s) {
  if (s === null || s === undefined || !Number.isFinite(s)) return "—";
  if (s < 1) return `${Math.round(s * 1000)} ms`;
  if (s < 60) return `${s.toFixed(s < 10 ? 1 : 0)} s`;
  const m = Math.floor(s / 60), r = Math.round(s % 60);
  if (m < 60) return `${m} min ${r} s`;
  return `${Math.floor(m / 60)} h ${m % 60} min`;
}

export function count(n) {
  if (n === null || n === undefined || !Number.isFinite(n)) return "—";
  if (n < 1e3) return `${Math.round(n)}`;
  if (n < 1e6) return `${(n / 1e3).toFixed(n < 1e4 ? 1 : 0)} k`;
  if (n < 1e9) return `${(n / 1e6).toFixed(n < 1e7 ? 2 : 1)} M`;
  return `${(n / 1e9).toFixed(2)} G`;
}

export function ago(t) {
  const s = Date.now() / 1000 - t;
  if (s < 5) return "just now";
  if (s < 60) return `${Math.round(s)} s ago`;
  if (s < 3600) return `${Math.round(s / 60)} min ago`;
  if (s < 86400) return `${Math.round(s / 3600)} h ago`;
  return new Date(t * 1000).toLocaleDateString();
}

export const TERMINAL = new Set(["done", "failed", "cancelled"]);

export function jobTitle(job) {
  return job.name || `Job ${job.id.slice(0, 8)}`;
}

/**
 * JSON text for a person to edit: objects one key per line, but arrays of numbers (vectors,
 * colours) and small flat objects on one line when they fit in `width` columns.
 * Returns the text; JSON.parse(formatJson(v)) deep-equals v.
 */
export function formatJson(value, { indent = 2, width = 96 } = {}) {
  const step = " ".repeat(indent);
  const flat = (v) => v === null || typeof v !== "object"
    || (Array.isArray(v) ? v.every((x) => x === null || typeof x !== "object" || (Array.isArray(x) && x.every((y) => y === null || typeof y !== "object")))
      : Object.values(v).every((x) => x === null || typeof x !== "object" || (Array.isArray(x) && x.every((y) => y === null || typeof y !== "object"))));
  const inline = (v) => {
    if (v === null || typeof v !== "object") return JSON.stringify(v);
    if (Array.isArray(v)) return `[${v.map(inline).join(", ")}]`;
    return `{${Object.entries(v).map(([k, x]) => `${JSON.stringify(k)}: ${inline(x)}`).join(", ")}}`;
  };
  const fmt = (v, pad, lead) => {
    if (v === null || typeof v !== "object") return JSON.stringify(v);
    const entries = Array.isArray(v) ? v.map((x) => [null, x]) : Object.entries(v);
    if (!entries.length) return Array.isArray(v) ? "[]" : "{}";
    if (flat(v)) {
      const one = inline(v);
      if (pad.length + lead + one.length <= width) return one;
    }
    const inner = pad + step;
    const lines = entries.map(([k, x]) => {
      const key = k === null ? "" : `${JSON.stringify(k)}: `;
      return inner + key + fmt(x, inner, key.length);
    });
    const [open, close] = Array.isArray(v) ? ["[", "]"] : ["{", "}"];
    return `${open}\n${lines.join(",\n")}\n${pad}${close}`;
  };
  return fmt(value, "", 0);
}
