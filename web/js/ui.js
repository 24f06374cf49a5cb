// The page-wide banner and server status (shared by every page).

import { api } from "./api.js";

const banner = () => document.getElementById("banner");
const statusEl = () => document.getElementById("server-status");

export function showBanner(message, kind = "") {
  const b = banner();
  b.dataset.kind = message ? kind : "";
  b.textContent = message || "";
  b.hidden = !message;
}

let healthTimer = null;
let lastHealthOk = true;

export async function health() {
  const s = statusEl();
  clearTimeout(healthTimer);
  try {
    const h = await api("/healthz");
    const w = h.workers;
    s.className = `server-status ${w > 0 ? "ok" : "warn"}`;
    s.textContent = w > 0 ? `${w} worker${w === 1 ? "" : "s"} online` : "no workers online";
    s.title = `queue backend: ${h.backend}`;
    if (banner().dataset.kind === "unreachable") showBanner(null);
    lastHealthOk = true;
  } catch (e) {
    markUnreachable(e);
  }
  healthTimer = setTimeout(health, lastHealthOk ? 5000 : 2000);
}

export function markUnreachable(err) {
  if (!err?.unreachable) return;
  lastHealthOk = false;
  const s = statusEl();
  s.className = "server-status down";
  s.textContent = "server unreachable";
  showBanner(err.message + " Retrying…", "unreachable");
}

export function markReachable() {
  if (!lastHealthOk || banner().dataset.kind === "unreachable") health();
}
