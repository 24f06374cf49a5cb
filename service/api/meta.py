"""/v1/schema/scene, /v1/examples and the self-hosted API docs (/docs).

The example scenes in scenes/*.json reference their images with ``file`` paths (so that
``tessera render scenes/demo.json`` works from a checkout).  Over the API a scene may not name
files, so the examples are served with every ``file`` replaced by the content id of that file,
which is put into the asset store first: an example from GET /v1/examples renders as it is.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.openapi.docs import get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.responses import FileResponse

from renderer.scene import scene_schema

from ..assetstore import AssetStore
from ..deps import get_settings
from ..settings import Settings

log = logging.getLogger("tessera.api")

# No prefix: the same router serves /v1/... and the docs page (app.py turns FastAPI's CDN-based /docs off).
router = APIRouter(tags=["meta"])

# swagger-ui-dist, vendored under web/vendor/swagger-ui (see its README.md): /docs needs no CDN.
SWAGGER_DIR = Path("vendor") / "swagger-ui"
SWAGGER_FILES = {"swagger-ui-bundle.js": "text/javascript", "swagger-ui.css": "text/css",
                 "favicon-32x32.png": "image/png", "LICENSE": "text/plain"}

# (path, mtime_ns, size) of an example and of each file it references -> the served scene
_cache: dict[str, tuple[tuple, dict]] = {}


@router.get("/v1/schema/scene")
async def schema():
    """The JSON Schema of a scene (what POST /v1/jobs takes as `scene`)."""
    return scene_schema()


def _file_holders(scene: dict) -> list[dict]:
    # The parts of a scene document that may carry a `file` reference: image textures and meshes.
    holders = [t for t in (scene.get("textures") or {}).values() if isinstance(t, dict)]
    holders += [o for o in scene.get("objects") or [] if isinstance(o, dict)]
    return [h for h in holders if isinstance(h.get("file"), str)]


def _stamp(p: Path) -> tuple:
    st = p.stat()
    return (str(p), st.st_mtime_ns, st.st_size)


def served_example(path: Path, settings: Settings) -> dict:
    """Return the example scene at `path` with each `file` reference stored as an asset and named by its id.

    Raises OSError / ValueError for an unreadable example or a file outside the examples folder.
    """
    base = path.parent.resolve()
    scene = json.loads(path.read_text())
    holders = _file_holders(scene)
    files = []
    for h in holders:
        target = (base / h["file"]).resolve()
        if base not in target.parents:
            raise ValueError(f"{h['file']!r} leaves the examples folder")
        files.append(target)
    key = (_stamp(path), *(_stamp(f) for f in files), str(settings.assets_dir))
    hit = _cache.get(str(path))
    if hit is not None and hit[0] == key:
        return json.loads(json.dumps(hit[1]))
    for h, target in zip(holders, files):
        del h["file"]
        h["asset"] = AssetStore(settings.assets_dir).put(target.read_bytes())
    _cache[str(path)] = (key, scene)
    return json.loads(json.dumps(scene))


def _examples(settings: Settings) -> dict[str, dict]:
    # name -> scene, for every example that can be read (a broken one is logged and left out)
    out = {}
    d = settings.examples_dir
    if d.is_dir():
        for p in sorted(d.glob("*.json")):
            try:
                out[p.stem] = served_example(p, settings)
            except (OSError, ValueError) as exc:
                log.warning("example %s left out: %s", p.name, exc)
    return out


@router.get("/v1/examples")
async def examples(settings: Settings = Depends(get_settings)):
    """The example scenes shipped in scenes/: [{name, scene}], their images referenced as uploaded assets."""
    ex = await run_in_threadpool(_examples, settings)
    return [{"name": k, "scene": v} for k, v in ex.items()]


@router.get("/v1/examples/{name}")
async def example(name: str, settings: Settings = Depends(get_settings)):
    ex = await run_in_threadpool(_examples, settings)
    if name not in ex:
        raise HTTPException(404, f"no example {name!r} (have: {', '.join(ex) or 'none'})")
    return ex[name]


# ------------------------------------------------------------------ /docs without a CDN


@router.get("/docs", include_in_schema=False)
async def docs(request: Request):
    """Swagger UI for the OpenAPI document, its JavaScript and CSS served by this service."""
    return get_swagger_ui_html(openapi_url=request.app.openapi_url, title=f"{request.app.title} · API",
                               swagger_js_url="/docs/static/swagger-ui-bundle.js",
                               swagger_css_url="/docs/static/swagger-ui.css",
                               swagger_favicon_url="/docs/static/favicon-32x32.png",
                               oauth2_redirect_url="/docs/oauth2-redirect",
                               swagger_ui_parameters={"validatorUrl": None})


@router.get("/docs/oauth2-redirect", include_in_schema=False)
async def docs_redirect():
    return get_swagger_ui_oauth2_redirect_html()


@router.get("/docs/static/{name}", include_in_schema=False)
async def docs_static(name: str, settings: Settings = Depends(get_settings)):
    """One of the vendored swagger-ui-dist files (a fixed list: nothing else is served from here)."""
    path = settings.web_dir / SWAGGER_DIR / name
    if name not in SWAGGER_FILES or not path.is_file():
        raise HTTPException(404, f"no docs file {name!r}")
    return FileResponse(path, media_type=SWAGGER_FILES[name],
                        headers={"Cache-Control": "max-age=86400"})
