"""/v1/assets: content-addressed uploads (images, OBJ meshes) that scenes reference by id."""

from __future__ import annotations

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse

from ..deps import get_settings, limit_response, problems_response, require_read_token, require_token
from ..schemas import AssetPublic, check_name
from ..settings import Settings

router = APIRouter(prefix="/v1/assets", tags=["assets"])


def sniff(data: bytes) -> str | None:
    """The asset kind by content: png, jpeg, exr, hdr, tiff, ppm, obj; None if not supported."""
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        return "png"
    if data.startswith(b"\xff\xd8\xff"):
        return "jpeg"
    if data.startswith(b"\x76\x2f\x31\x01"):
        return "exr"
    if data.startswith((b"#?RADIANCE", b"#?RGBE")):
        return "hdr"
    if data.startswith((b"II*\x00", b"MM\x00*")):
        return "tiff"
    if data[:2] in (b"P3", b"P6", b"P5", b"P2"):
        return "ppm"
    try:
        text = data[:65536].decode("utf-8")
    except UnicodeDecodeError:
        return None
    keys = {line.split(None, 1)[0] for line in text.splitlines() if line.strip()}
    if keys & {"v", "f"} and keys <= {"v", "vt", "vn", "f", "o", "g", "s", "#", "usemtl", "mtllib", "l", "vp"} | {
            k for k in keys if k.startswith("#")}:
        return "obj"
    return None


@router.post("", status_code=201, response_model=AssetPublic, dependencies=[Depends(require_token)],
             openapi_extra={"requestBody": {"required": True, "content": {
                 "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
                 "multipart/form-data": {"schema": {"type": "object", "required": ["file"], "properties": {
                     "file": {"type": "string", "format": "binary"}}}}}}},
             responses={201: {"description": "stored", "links": {"GetAsset": {
                 "operationId": "info_v1_assets__asset_id__get", "parameters": {"asset_id": "$response.body#/id"}}}},
                        413: {"description": "larger than max_asset_bytes"}, 415: {"description": "unsupported type"}})
async def upload(request: Request, settings: Settings = Depends(get_settings)):
    """Upload raw bytes (any content type) or multipart/form-data with a `file` field."""
    ctype = request.headers.get("content-type", "")
    if ctype.startswith("multipart/form-data"):
        form = await request.form(max_files=1, max_fields=4, max_part_size=settings.max_asset_bytes + 1)
        f = form.get("file")
        if f is None or isinstance(f, str):
            return problems_response(["file: multipart upload needs a `file` field"])
        if f.filename:
            try:
                check_name(f.filename)
            except ValueError as exc:
                return problems_response([f"file.filename: {exc}"])
        data = await f.read()
    else:
        data = await request.body()
    if len(data) > settings.max_asset_bytes:
        return limit_response(413, "max_asset_bytes", f"asset is {len(data)} bytes, more than the limit "
                              f"max_asset_bytes={settings.max_asset_bytes}")
    if not data:
        return problems_response(["body: empty asset"])
    kind = sniff(data)
    if kind is None:
        return JSONResponse({"detail": "unsupported asset type: upload an image (PNG, JPEG, EXR, HDR, TIFF, PPM) "
                                       "or an OBJ mesh"}, status_code=415)
    asset_id = await run_in_threadpool(request.app.state.assets.put, data)
    return JSONResponse({"id": asset_id, "size": len(data), "kind": kind}, status_code=201)


@router.get("/{asset_id}", response_model=AssetPublic, dependencies=[Depends(require_read_token)])
async def info(asset_id: str, request: Request):
    p = request.app.state.assets.path(asset_id)
    if p is None:
        raise HTTPException(404, f"no asset {asset_id!r}")
    def head() -> bytes:
        with open(p, "rb") as f:  # the first 64 KiB say the kind; an asset may be 32 MB
            return f.read(65536)

    return {"id": asset_id, "size": p.stat().st_size, "kind": sniff(await run_in_threadpool(head)) or "unknown"}
