// Home page, what the editor says of a scene's sampling: its settings as the server will read them, the
// one-line summary of a valid scene, and the time-limit field (offered for a progressive scene only).

import { el } from "./format.js";

/**
 * The scene's sampling settings as the server will read them: its own, over the schema's defaults (a scene
 * without a sampling block samples as the server's default says). `schema` may be null (not loaded).
 */
export function samplingOf(schema, scene) {
  const defaults = schema?.properties?.sampling?.default || {};
  const own = scene?.sampling && typeof scene.sampling === "object" ? scene.sampling : {};
  return { ...defaults, ...own };
}

function plural(n, word) {
  return `${n} ${word}${n === 1 ? "" : "s"}`;
}

/** "640 × 480 px · 3 objects · 1 light · progressive to error 0.007, up to 64 spp" for a valid scene. */
export function summary(schema, scene) {
  const img = scene.image || { width: 640, height: 480 };
  const s = samplingOf(schema, scene);
  const sampling = s.mode === "uniform" ? `uniform ${s.spp ?? 4} spp`
    : s.mode === "progressive" ? `progressive to error ${s.target_error ?? "default"}, up to ${s.max_spp ?? 64} spp`
      : `adaptive, depth ${s.max_depth ?? 2}`;
  return [`${img.width ?? 640} × ${img.height ?? 480} px`, plural((scene.objects || []).length, "object"),
    plural((scene.lights || []).length, "light"), sampling].join(" · ");
}

/**
 * The job's time limit (seconds): a progressive scene renders by passes and no refinement pass starts after it.
 * Returns { input, update(schema, scene), value() }; value() is a number, or null when unset or not offered.
 */
export function timeLimitField() {
  const input = el("input", { id: "job-time-limit", type: "number", min: "0", step: "any", placeholder: "none", disabled: true,
    title: "Progressive scenes (sampling.mode \"progressive\"): no refinement pass starts after this many seconds; the image is always whole" });
  return {
    input,
    update(schema, scene) { input.disabled = samplingOf(schema, scene).mode !== "progressive"; },
    value: () => (!input.disabled && input.value.trim() ? Number(input.value) : null),
  };
}
