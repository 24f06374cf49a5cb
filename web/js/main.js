// Entry point: picks the page from the URL (/ or /jobs/{id}) and keeps the server status fresh.

import { el } from "./format.js";
import { health } from "./ui.js";

const app = document.getElementById("app");

function errorPage(title, message) {
  app.replaceChildren(el("section", { class: "panel empty-page" },
    el("h1", { text: title }),
    el("p", { class: "error-text", text: message }),
    el("a", { class: "button", href: "/" }, "Back to jobs")));
}

async function route() {
  const path = location.pathname.replace(/\/+$/, "") || "/";
  const m = /^\/jobs\/([^/]+)$/.exec(path);
  try {
    if (path === "/" || path === "/index.html") {
      const { mountHome } = await import("./home.js");
      await mountHome(app);
    } else if (m) {
      const { mountJob } = await import("./job.js");
      await mountJob(app, decodeURIComponent(m[1]));
    } else {
      document.title = "Not found · Tessera";
      errorPage("Page not found", `There is nothing at ${location.pathname}.`);
    }
  } catch (e) {
    console.error(e);
    errorPage("Something went wrong", e.message || String(e));
  }
}

health();
route();
