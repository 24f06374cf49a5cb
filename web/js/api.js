// Thin fetch wrapper: every failure becomes an ApiError whose message is fit to show a person.

const TOKEN_KEY = "tessera.token";

export class ApiError extends Error {
  constructor(message, { status = 0, problems = [], data = null } = {}) {
    super(message);
    this.status = status;
    this.problems = problems;
    this.data = data;
  }
  get unreachable() { return this.status === 0; }
}

export function getToken() { try { return localStorage.getItem(TOKEN_KEY) || ""; } catch { return ""; } }
export function setToken(t) { try { t ? localStorage.setItem(TOKEN_KEY, t) : localStorage.removeItem(TOKEN_KEY); } catch { /* private mode */ } }

/** Call the API; `body` is JSON-encoded unless it is a string or a Blob/File (sent as raw bytes). */
export async function api(path, { method = "GET", body, signal } = {}) {
  const headers = { Accept: "application/json" };
  const raw = typeof Blob !== "undefined" && body instanceof Blob;
  if (body !== undefined) headers["Content-Type"] = raw ? "application/octet-stream" : "application/json";
  const token = getToken();
  if (token && method !== "GET") headers.Authorization = `Bearer ${token}`;
  let res;
  try {
    res = await fetch(path, { method, headers, signal, cache: "no-store",
      body: body === undefined ? undefined : raw || typeof body === "string" ? body : JSON.stringify(body) });
  } catch (e) {
    if (e.name === "AbortError") throw e;
    throw new ApiError(`Cannot reach the Tessera server at ${location.host} — is \`tessera serve\` running?`);
  }
  if (res.status === 204) return null;
  let data = null;
  const text = await res.text().catch(() => "");
  try { data = text ? JSON.parse(text) : null; } catch { data = null; }
  if (!res.ok) {
    let message = `${res.status} ${res.statusText}`;
    const detail = data?.detail;
    if (typeof detail === "string") message = detail;
    else if (Array.isArray(detail)) message = detail.map((d) => d.msg || JSON.stringify(d)).join("; ");
    else if (text && !data) message = `${message}: ${text.slice(0, 200)}`;
    if (res.status === 401) message = "This server requires an API token for this action. Enter it under “API token” and try again.";
    if (res.status >= 500 && !detail) message = `The server failed (${res.status}); see its log.`;
    throw new ApiError(message, { status: res.status, problems: data?.problems || [], data });
  }
  return data;
}

/** GET `path` as a Blob (an image), with the API token if one is kept; failures become ApiError like api(). */
export async function apiBlob(path, { signal } = {}) {
  const token = getToken();
  let res;
  try {
    res = await fetch(path, { signal, cache: "no-store", headers: token ? { Authorization: `Bearer ${token}` } : {} });
  } catch (e) {
    if (e.name === "AbortError") throw e;
    throw new ApiError(`Cannot reach the Tessera server at ${location.host} — is \`tessera serve\` running?`);
  }
  if (!res.ok) {
    const data = await res.json().catch(() => null);
    throw new ApiError(typeof data?.detail === "string" ? data.detail : `${res.status} ${res.statusText}`,
      { status: res.status, problems: data?.problems || [], data });
  }
  return res.blob();
}
