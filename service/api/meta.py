"""/v1/schema/scene and /v1/examples."""

from __future__ import annotations

import json

from fastapi import APIRouter, Depends, HTTPException

from renderer.scene import scene_schema

from ..deps import get_settings
from ..settings import Settings

router = APIRouter(prefix="/v1", tags=["meta"])


@router.get("/schema/scene")
async def schema():
    """The JSON Schema of a scene (what POST /v1/jobs takes as `scene`)."""
    return scene_schema()


def _examples(settings: Settings) -> dict[str, dict]:
    out = {}
    d = settings.examples_dir
    if d.is_dir():
        for p in sorted(d.glob("*.json")):
            try:
                out[p.stem] = json.loads(p.read_text())
            except (OSError, ValueError):
                continue
    return out


@router.get("/examples")
async def examples(settings: Settings = Depends(get_settings)):
    """The example scenes shipped in scenes/: [{name, scene}]."""
    return [{"name": k, "scene": v} for k, v in _examples(settings).items()]


@router.get("/examples/{name}")
async def example(name: str, settings: Settings = Depends(get_settings)):
    ex = _examples(settings)
    if name not in ex:
        raise HTTPException(404, f"no example {name!r} (have: {', '.join(ex) or 'none'})")
    return ex[name]
