// A small JSON parser that remembers where every value is, and a validator for the subset of
// JSON Schema (2020-12, as pydantic emits it) that the scene schema uses:
// type, properties, required, additionalProperties (false or a schema), enum, const,
// minimum/maximum/exclusiveMinimum/exclusiveMaximum, minLength/maxLength, pattern,
// minItems/maxItems, prefixItems/items, min/maxProperties, anyOf, oneOf (+ discriminator), $ref/$defs.
// Paths are written like the server writes them: objects[2].radius.

export class JsonSyntaxError extends Error {
  constructor(message, offset, line, column) {
    super(message);
    this.offset = offset;
    this.line = line;
    this.column = column;
  }
}

export function lineCol(text, offset) {
  let line = 1, col = 1;
  for (let i = 0; i < offset && i < text.length; i++) {
    if (text[i] === "\n") { line++; col = 1; } else col++;
  }
  return { line, column: col };
}

export function joinPath(path, key) {
  if (typeof key === "number") return `${path}[${key}]`;
  return path ? `${path}.${key}` : String(key);
}

/** Parse JSON text; returns {value, positions: Map(path -> offset of the value)}. Throws JsonSyntaxError. */
export function parseWithPositions(text) {
  let i = 0;
  const positions = new Map();
  const fail = (msg, at = i) => {
    const { line, column } = lineCol(text, at);
    throw new JsonSyntaxError(`${msg} (line ${line}, column ${column})`, at, line, column);
  };
  const ws = () => { while (i < text.length && " \t\n\r".includes(text[i])) i++; };
  const describe = () => (i >= text.length ? "end of text" : `'${text[i]}'`);
  const str = () => {
    const start = i;
    i++;
    while (i < text.length && text[i] !== '"') {
      if (text[i] === "\\") i++;
      else if (text.charCodeAt(i) < 0x20) fail("control character in a string (use \\n, \\t)");
      i++;
    }
    if (i >= text.length) fail("unterminated string", start);
    i++;
    try { return JSON.parse(text.slice(start, i)); } catch (e) { fail("invalid escape in a string", start); }
  };
  const value = (path) => {
    ws();
    positions.set(path, i);
    const c = text[i];
    if (c === "{") {
      i++;
      const obj = {};
      ws();
      if (text[i] === "}") { i++; return obj; }
      for (;;) {
        ws();
        if (text[i] !== '"') fail(`expected a "key" in double quotes, found ${describe()}`);
        const keyAt = i;
        const key = str();
        ws();
        if (text[i] !== ":") fail(`expected ':' after key "${key}", found ${describe()}`);
        i++;
        if (Object.prototype.hasOwnProperty.call(obj, key)) fail(`duplicate key "${key}"`, keyAt);
        obj[key] = value(joinPath(path, key));
        positions.set(joinPath(path, key) + "#key", keyAt);
        ws();
        if (text[i] === ",") { i++; ws(); if (text[i] === "}") fail("trailing comma before '}'"); continue; }
        if (text[i] === "}") { i++; return obj; }
        fail(`expected ',' or '}' after a value, found ${describe()}`);
      }
    }
    if (c === "[") {
      i++;
      const arr = [];
      ws();
      if (text[i] === "]") { i++; return arr; }
      for (;;) {
        arr.push(value(joinPath(path, arr.length)));
        ws();
        if (text[i] === ",") { i++; ws(); if (text[i] === "]") fail("trailing comma before ']'"); continue; }
        if (text[i] === "]") { i++; return arr; }
        fail(`expected ',' or ']' after a value, found ${describe()}`);
      }
    }
    if (c === '"') return str();
    const m = /^-?(0|[1-9]\d*)(\.\d+)?([eE][+-]?\d+)?/.exec(text.slice(i, i + 64));
    if (m && m[0]) {
      i += m[0].length;
      const n = Number(m[0]);
      if (!Number.isFinite(n)) fail("number out of range", i - m[0].length);
      return n;
    }
    for (const [word, v] of [["true", true], ["false", false], ["null", null]]) {
      if (text.startsWith(word, i)) { i += word.length; return v; }
    }
    if (i >= text.length) fail("unexpected end of text: a value is missing");
    fail(`unexpected ${describe()}: expected a value (object, array, string, number, true, false or null)`);
  };
  ws();
  if (i >= text.length) fail("the editor is empty: paste or pick a scene");
  const v = value("");
  ws();
  if (i < text.length) fail(`unexpected ${describe()} after the end of the scene`);
  return { value: v, positions };
}

// ------------------------------------------------------------------ validator

function typeOf(v) {
  if (v === null) return "null";
  if (Array.isArray(v)) return "array";
  if (typeof v === "number") return Number.isInteger(v) ? "integer" : "number";
  return typeof v; // string, boolean, object
}

function hasType(v, t) {
  const actual = typeOf(v);
  if (t === "number") return actual === "number" || actual === "integer";
  return actual === t;
}

const ARTICLE = { object: "an object", array: "an array", string: "a string", number: "a number",
  integer: "an integer", boolean: "true or false", null: "null" };

function deepEqual(a, b) {
  if (a === b) return true;
  if (typeof a !== typeof b || a === null || b === null || typeof a !== "object") return false;
  if (Array.isArray(a) !== Array.isArray(b)) return false;
  const ka = Object.keys(a), kb = Object.keys(b);
  return ka.length === kb.length && ka.every((k) => deepEqual(a[k], b[k]));
}

function fmt(v) {
  return JSON.stringify(v);
}

function resolveRef(root, ref) {
  if (!ref.startsWith("#")) throw new Error(`unsupported $ref ${ref}`);
  let node = root;
  for (const raw of ref.slice(1).split("/").filter(Boolean)) {
    const part = raw.replace(/~1/g, "/").replace(/~0/g, "~");
    node = node?.[part];
  }
  if (node === undefined) throw new Error(`unresolved $ref ${ref}`);
  return node;
}

const regexCache = new Map();
function regex(p) {
  if (!regexCache.has(p)) {
    let r = null;
    try { r = new RegExp(p, "u"); } catch (e) { try { r = new RegExp(p); } catch (e2) { r = null; } }
    regexCache.set(p, r);
  }
  return regexCache.get(p);
}

/** Validate `value` against `schema`; return [{path, message}] (empty when valid). */
export function validate(schema, value) {
  const errors = [];
  check(schema, value, "", schema, errors);
  return errors;
}

function check(node, v, path, root, errors) {
  if (node === true || node === undefined) return;
  if (node === false) { errors.push({ path, message: "not allowed here" }); return; }
  if (typeof v === "number") {
    // The scene model accepts one number for a grey colour / uniform scale / threshold triple
    // (pydantic before-validators that the exported schema does not describe): check the number
    // against the triple's item schema instead of reporting a false error. The server has the
    // last word on fields where a number is not accepted.
    const triple = tripleOf(node, root);
    if (triple) { check(triple, v, path, root, errors); return; }
  }
  if (node.$ref) check(resolveRef(root, node.$ref), v, path, root, errors);

  if (node.oneOf || node.anyOf) {
    const branches = node.oneOf || node.anyOf;
    const disc = node.discriminator;
    if (disc && typeOf(v) === "object") {
      const prop = disc.propertyName;
      const tags = Object.keys(disc.mapping || {});
      if (!(prop in v)) {
        errors.push({ path: joinPath(path, prop), message: `required: one of ${tags.join(", ")}` });
        return;
      }
      const target = disc.mapping?.[v[prop]];
      if (!target) {
        errors.push({ path: joinPath(path, prop), message: `unknown ${prop} ${fmt(v[prop])}; expected one of ${tags.join(", ")}` });
        return;
      }
      check(resolveRef(root, target), v, path, root, errors);
    } else {
      const results = branches.map((b) => { const e = []; check(b, v, path, root, e); return e; });
      const ok = results.filter((e) => e.length === 0).length;
      if (node.oneOf && ok > 1 && !disc) errors.push({ path, message: "matches more than one alternative" });
      if (ok === 0) {
        // Prefer the alternatives whose type fits the value: "a number ≤ 10" beats "or null".
        const fitting = branches.map((b, k) => [b, results[k]]).filter(([b]) => typeFits(b, v, root));
        if (fitting.length === 1) errors.push(...fitting[0][1]);
        else errors.push({ path, message: `must be ${[...new Set(branches.map((b) => describeSchema(b, root)))].join(" or ")}` });
      }
    }
  }

  if (node.const !== undefined && !deepEqual(v, node.const)) {
    errors.push({ path, message: `must be ${fmt(node.const)}` });
    return;
  }
  if (node.enum && !node.enum.some((e) => deepEqual(e, v))) {
    errors.push({ path, message: `must be one of ${node.enum.map(fmt).join(", ")}` });
    return;
  }
  if (node.type) {
    const types = Array.isArray(node.type) ? node.type : [node.type];
    if (!types.some((t) => hasType(v, t))) {
      errors.push({ path, message: `must be ${types.map((t) => ARTICLE[t] || t).join(" or ")}, not ${ARTICLE[typeOf(v)]}` });
      return;
    }
  }
  const t = typeOf(v);
  if (t === "number" || t === "integer") {
    if (node.minimum !== undefined && v < node.minimum) errors.push({ path, message: `must be ≥ ${node.minimum}` });
    if (node.maximum !== undefined && v > node.maximum) errors.push({ path, message: `must be ≤ ${node.maximum}` });
    if (node.exclusiveMinimum !== undefined && v <= node.exclusiveMinimum) errors.push({ path, message: `must be > ${node.exclusiveMinimum}` });
    if (node.exclusiveMaximum !== undefined && v >= node.exclusiveMaximum) errors.push({ path, message: `must be < ${node.exclusiveMaximum}` });
  } else if (t === "string") {
    const n = [...v].length;
    if (node.minLength !== undefined && n < node.minLength) errors.push({ path, message: `must have at least ${node.minLength} characters` });
    if (node.maxLength !== undefined && n > node.maxLength) errors.push({ path, message: `must have at most ${node.maxLength} characters` });
    if (node.pattern) {
      const r = regex(node.pattern);
      if (r && !r.test(v)) errors.push({ path, message: `${fmt(v)} does not match ${node.pattern}` });
    }
  } else if (t === "array") {
    const { minItems: lo, maxItems: hi } = node;
    if (lo !== undefined && lo === hi && v.length !== lo) errors.push({ path, message: `must have exactly ${lo} items, not ${v.length}` });
    else {
      if (lo !== undefined && v.length < lo) errors.push({ path, message: `must have at least ${lo} items, not ${v.length}` });
      if (hi !== undefined && v.length > hi) errors.push({ path, message: `must have at most ${hi} items, not ${v.length}` });
    }
    const prefix = node.prefixItems || [];
    v.forEach((item, k) => {
      if (k < prefix.length) check(prefix[k], item, joinPath(path, k), root, errors);
      else if (node.items !== undefined) check(node.items, item, joinPath(path, k), root, errors);
    });
  } else if (t === "object") {
    const props = node.properties || {};
    for (const r of node.required || []) {
      if (!(r in v)) errors.push({ path: joinPath(path, r), message: "required" });
    }
    const n = Object.keys(v).length;
    if (node.minProperties !== undefined && n < node.minProperties) errors.push({ path, message: `must have at least ${node.minProperties} entries` });
    if (node.maxProperties !== undefined && n > node.maxProperties) errors.push({ path, message: `must have at most ${node.maxProperties} entries` });
    for (const [k, item] of Object.entries(v)) {
      if (k in props) check(props[k], item, joinPath(path, k), root, errors);
      else if (node.additionalProperties === false) {
        const known = Object.keys(props);
        const hint = closest(k, known);
        errors.push({ path: joinPath(path, k), message: `unknown key${hint ? ` (did you mean "${hint}"?)` : ""}` });
      } else if (node.additionalProperties && typeof node.additionalProperties === "object") {
        check(node.additionalProperties, item, joinPath(path, k), root, errors);
      }
    }
  }
}

function isTriple(n) {
  return n && n.type === "array" && n.minItems === 3 && n.maxItems === 3 && Array.isArray(n.prefixItems) &&
    n.prefixItems.length === 3 && n.prefixItems.every((p) => p.type === "number");
}

/** The item schema if `node` is (or offers as an alternative) an array of exactly 3 numbers. */
function tripleOf(node, root) {
  if (node.$ref) node = resolveRef(root, node.$ref);
  if (isTriple(node)) return node.prefixItems[0];
  for (const b of node.anyOf || []) {
    const r = b.$ref ? resolveRef(root, b.$ref) : b;
    if (isTriple(r)) return r.prefixItems[0];
  }
  return null;
}

function typeFits(node, v, root) {
  if (node.$ref) return typeFits(resolveRef(root, node.$ref), v, root);
  if (node.const !== undefined) return typeOf(v) === typeOf(node.const);
  if (!node.type) return true;
  const types = Array.isArray(node.type) ? node.type : [node.type];
  return types.some((t) => hasType(v, t));
}

function describeSchema(node, root) {
  if (node.$ref) return describeSchema(resolveRef(root, node.$ref), root);
  if (node.const !== undefined) return fmt(node.const);
  if (node.enum) return `one of ${node.enum.map(fmt).join(", ")}`;
  if (node.type) return (Array.isArray(node.type) ? node.type : [node.type]).map((t) => ARTICLE[t] || t).join(" or ");
  return "a valid value";
}

function closest(word, candidates) {
  let best = null, bestD = Infinity;
  for (const c of candidates) {
    const d = editDistance(word.toLowerCase(), c.toLowerCase());
    if (d < bestD) { bestD = d; best = c; }
  }
  return bestD <= Math.max(1, Math.floor(word.length / 3)) ? best : null;
}

function editDistance(a, b) {
  const dp = Array.from({ length: b.length + 1 }, (_, j) => j);
  for (let i = 1; i <= a.length; i++) {
    let prev = dp[0];
    dp[0] = i;
    for (let j = 1; j <= b.length; j++) {
      const tmp = dp[j];
      dp[j] = Math.min(dp[j] + 1, dp[j - 1] + 1, prev + (a[i - 1] === b[j - 1] ? 0 : 1));
      prev = tmp;
    }
  }
  return dp[b.length];
}

/** Where in the text a problem's path points: the deepest known ancestor's offset. */
export function offsetOf(positions, path) {
  let p = path;
  while (p) {
    if (positions.has(p + "#key")) return positions.get(p + "#key");
    if (positions.has(p)) return positions.get(p);
    const cut = Math.max(p.lastIndexOf("."), p.lastIndexOf("["));
    p = cut > 0 ? p.slice(0, cut) : "";
  }
  return 0;
}
