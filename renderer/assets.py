"""Resolving the external data a scene names (images, OBJ meshes) to local files.

A scene refers to data in one of three ways:

``file``
    A path relative to the scene file's folder.  Only the CLI allows it
    (``AssetResolver(base_dir=...)``); the service builds resolvers without a
    base directory, so a scene can never make a server read one of its paths.
``asset``
    A content id ``sha256:<hex>`` of an upload (``POST /v1/assets``), looked
    up through the `store` callable the service provides.
``data``
    A ``data:`` URI (base64 or percent-encoded), decoded once into a
    content-addressed cache file.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any, Callable

MAX_ASSET_BYTES = 64 * 1024 * 1024


class AssetError(ValueError):
    """A scene's reference to external data cannot be resolved; the message names the JSON path."""


def decode_data_uri(uri: str) -> bytes:
    """Return the bytes a ``data:[<mime>][;base64],<payload>`` URI holds."""
    if not uri.startswith("data:") or "," not in uri:
        raise AssetError("not a data: URI")
    import base64  # here, not at import: most scenes have no data: URI
    import urllib.parse

    header, payload = uri[5:].split(",", 1)
    if header.endswith(";base64"):
        try:
            data = base64.b64decode(payload, validate=False)
        except (ValueError, TypeError) as exc:
            raise AssetError(f"bad base64 in data: URI ({exc})") from None
    else:
        data = urllib.parse.unquote_to_bytes(payload)
    if len(data) > MAX_ASSET_BYTES:
        raise AssetError(f"data: URI holds {len(data)} bytes, more than the limit of {MAX_ASSET_BYTES}")
    return data


class AssetResolver:
    """Turns a model's file/asset/data reference into a readable local path.

    Parameters
    ----------
    base_dir : folder that ``file`` references are relative to, or None to forbid them.
    store : callable mapping a content id to a local path (or None if unknown).
    cache_dir : where decoded ``data:`` URIs are written (a temporary folder by default).
    """

    def __init__(
        self,
        base_dir: str | os.PathLike | None = None,
        store: Callable[[str], Path | None] | None = None,
        cache_dir: str | os.PathLike | None = None,
    ):
        self.base_dir = Path(base_dir).resolve() if base_dir is not None else None
        self.store = store
        self._cache_dir = Path(cache_dir) if cache_dir is not None else None

    def cache_dir(self) -> Path:
        if self._cache_dir is None:
            import tempfile

            self._cache_dir = Path(tempfile.gettempdir()) / f"tessera-assets-{os.getuid()}"
        self._cache_dir.mkdir(parents=True, exist_ok=True)
        return self._cache_dir

    def resolve(self, model: Any, path: str, suffix: str = "") -> Path:
        """Return a local file holding the data `model` (with file/asset/data fields) refers to."""
        if getattr(model, "file", None) is not None:
            if self.base_dir is None:
                raise AssetError(f"{path}.file: file paths are only allowed from the CLI; upload the file as an asset")
            target = (self.base_dir / model.file).resolve()
            if self.base_dir not in target.parents and target != self.base_dir:
                raise AssetError(f"{path}.file: '{model.file}' leaves the scene's folder")
            if not target.is_file():
                raise AssetError(f"{path}.file: no file '{model.file}' next to the scene")
            return target
        if getattr(model, "asset", None) is not None:
            found = self.store(model.asset) if self.store is not None else None
            if found is None or not Path(found).is_file():
                raise AssetError(f"{path}.asset: unknown asset '{model.asset}' (upload it with POST /v1/assets)")
            return Path(found)
        if getattr(model, "data", None) is not None:
            try:
                data = decode_data_uri(model.data)
            except AssetError as exc:
                raise AssetError(f"{path}.data: {exc}") from None
            digest = hashlib.sha256(data).hexdigest()
            target = self.cache_dir() / f"{digest}{suffix}"
            if not target.exists():
                tmp = target.with_suffix(target.suffix + f".{os.getpid()}.tmp")
                tmp.write_bytes(data)
                os.replace(tmp, target)
            return target
        raise AssetError(f"{path}: no file, asset or data given")
