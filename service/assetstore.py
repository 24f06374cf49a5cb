"""The asset-store seam: where uploaded assets (textures, OBJ meshes) live and how they reach the workers.

Assets are content-addressed (``sha256:<hex>``) files in ``<data>/assets``.  The API calls
:meth:`AssetStore.publish` with the asset ids a submitted scene references (``service.rendering.asset_ids``),
and a worker calls :meth:`AssetStore.fetch` before it renders a job's first tile.  With the embedded store,
API and workers share the directory and both calls do nothing; a shared broker (Redis) returns a store that
carries the bytes through the broker (``QueueBackend.asset_store``).
"""

from __future__ import annotations

import hashlib
import os
import uuid
from pathlib import Path
from typing import Iterable

from .errors import disk_error

HEX = set("0123456789abcdef")


def asset_hex(asset_id: str) -> str | None:
    """Return the hex digest of an id 'sha256:<64 hex>', or None if it is not one."""
    if not asset_id.startswith("sha256:"):
        return None
    hexd = asset_id[7:]
    return hexd if len(hexd) == 64 and set(hexd) <= HEX else None


class AssetStore:
    """Uploaded assets in one local directory (API and workers on one machine share it)."""

    def __init__(self, assets_dir: str | os.PathLike):
        self.dir = Path(assets_dir)

    def path(self, asset_id: str) -> Path | None:
        """Return the local file of `asset_id`, or None if it is unknown (or not an asset id)."""
        hexd = asset_hex(asset_id)
        if hexd is None:
            return None
        p = self.dir / hexd
        return p if p.is_file() else None

    def put(self, data: bytes) -> str:
        """Store `data` (atomically, once per content) and return its id 'sha256:<hex>'."""
        digest = hashlib.sha256(data).hexdigest()
        self._write(digest, data)
        return f"sha256:{digest}"

    def _write(self, hexd: str, data: bytes) -> None:
        target = self.dir / hexd
        if target.is_file():
            return
        tmp = self.dir / f".{hexd}.{uuid.uuid4().hex[:8]}.tmp"
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
            tmp.write_bytes(data)
            os.replace(tmp, target)
        except OSError as exc:
            tmp.unlink(missing_ok=True)
            err = disk_error(exc, self.dir)  # a full disk is a 507, as for jobs
            if err is exc:
                raise
            raise err from exc

    def publish(self, asset_ids: Iterable[str]) -> None:
        """Make these assets reachable by every worker of the queue (a job about to be queued uses them)."""

    def fetch(self, asset_ids: Iterable[str]) -> list[str]:
        """Make these assets local before rendering; return the ids that could not be found."""
        return [a for a in asset_ids if self.path(a) is None]
