// Home page, assets: an image or OBJ chosen or dropped on the editor is uploaded (POST /v1/assets) and
// referenced by its id in the scene: an image as a texture, an OBJ as a mesh object.

import { api, ApiError } from "./api.js";
import { el, formatJson } from "./format.js";

const IMAGE_KINDS = new Set(["png", "jpeg", "exr", "hdr", "tiff", "ppm"]);
const ACCEPT = "image/*,.png,.jpg,.jpeg,.exr,.hdr,.tif,.tiff,.ppm,.obj";

/** A texture name from a file name (the characters a name allows), not one of `taken`. */
function uniqueName(base, taken) {
  const stem = base.replace(/\.[^.]*$/, "").replace(/[^A-Za-z0-9_.-]+/g, "_").replace(/^[.-]+/, "").slice(0, 56) || "asset";
  let name = stem, k = 2;
  while (taken.has(name)) name = `${stem}_${k++}`;
  return name;
}

const isObject = (v) => Boolean(v) && typeof v === "object" && !Array.isArray(v);

/** Add a reference to `asset` to `scene` (changed in place); return { what, path } of what was added, or null. */
export function addToScene(scene, asset, filename) {
  if (IMAGE_KINDS.has(asset.kind)) {
    scene.textures = isObject(scene.textures) ? scene.textures : {};
    const name = uniqueName(filename, new Set(Object.keys(scene.textures)));
    scene.textures[name] = { type: "image", asset: asset.id };
    return { what: `texture “${name}”`, path: `textures.${name}` };
  }
  if (asset.kind === "obj") {
    scene.materials = isObject(scene.materials) ? scene.materials : {};
    let material = Object.keys(scene.materials)[0];
    if (!material) { material = "default"; scene.materials[material] = {}; }
    scene.objects = Array.isArray(scene.objects) ? scene.objects : [];
    scene.objects.push({ type: "mesh", asset: asset.id, material, name: filename.slice(0, 128) });
    const k = scene.objects.length - 1;
    return { what: `mesh object ${k}`, path: `objects[${k}]` };
  }
  return null;
}

/** The uploaded asset's line in the list. */
function uploadedItem(li, file, asset, added) {
  li.className = "asset";
  li.dataset.id = asset.id;
  li.dataset.kind = asset.kind;
  li.replaceChildren(el("code", { text: file.name }),
    el("span", { class: "muted", text: ` ${asset.kind}, ${(asset.size / 1024).toFixed(1)} KB · ` }),
    el("code", { class: "asset-id", text: asset.id, title: "the asset id; reference it as \"asset\": \"…\"" }),
    el("span", { text: added ? ` · added as ${added.what}` : " · fix the scene JSON, then reference this id" }));
}

/**
 * The assets box for `editor` (home-editor.js); `token` is the token box (home-token.js); `onAdded(path)` is
 * called once an asset is in the scene, with its path there. Returns { el }.
 */
export function assetsView(editor, token, onAdded) {
  const input = el("input", { type: "file", id: "asset-file", class: "visually-hidden", multiple: true, accept: ACCEPT });
  const button = el("button", { type: "button", id: "asset-add", class: "ghost" }, "Add image or OBJ…");
  const list = el("ul", { id: "asset-list", class: "asset-list", "aria-live": "polite" });

  function insert(asset, filename) {
    let scene;
    try { scene = JSON.parse(editor.text()); } catch { return null; }
    if (!isObject(scene)) return null;
    const added = addToScene(scene, asset, filename);
    if (added) editor.setText(formatJson(scene));
    return added;
  }

  async function upload(files) {
    for (const file of files) {
      const li = el("li", { class: "asset uploading" }, el("code", { text: file.name }), el("span", { class: "muted", text: " uploading…" }));
      list.prepend(li);
      token.save();
      try {
        const asset = await api("/v1/assets", { method: "POST", body: file });
        const added = insert(asset, file.name);
        uploadedItem(li, file, asset, added);
        if (added) onAdded(added.path);
      } catch (e) {
        if (!(e instanceof ApiError)) throw e;
        token.failed(e);
        li.className = "asset error";
        li.replaceChildren(el("code", { text: file.name }), el("span", { class: "error-text", text: ` not uploaded: ${e.message}` }));
      }
    }
  }

  button.addEventListener("click", () => input.click());
  input.addEventListener("change", () => { const files = [...input.files]; input.value = ""; upload(files); });
  dropOn(editor.textarea, upload);
  return {
    el: el("div", { class: "assets", id: "assets" },
      el("div", { class: "assets-head" }, button, input,
        el("span", { class: "hint", text: "or drop a file on the editor: it is uploaded and added to the scene by its id" })),
      list),
  };
}

/** Files dropped on `target` go to `upload`; while files are dragged over it, it is marked as a drop target. */
function dropOn(target, upload) {
  target.addEventListener("dragover", (ev) => {
    if (![...(ev.dataTransfer?.types || [])].includes("Files")) return;
    ev.preventDefault();
    target.classList.add("drop-target");
  });
  target.addEventListener("dragleave", () => target.classList.remove("drop-target"));
  target.addEventListener("drop", (ev) => {
    target.classList.remove("drop-target");
    const files = [...(ev.dataTransfer?.files || [])];
    if (!files.length) return;
    ev.preventDefault();
    upload(files);
  });
}
