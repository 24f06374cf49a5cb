"""Submit-time bounds on what a scene's assets will cost a worker, read from file headers (no pixels decoded).

A 65 KB PNG can declare 8192x8192 texels and a 10 MB OBJ can hold millions of triangles; decoding them is
what costs gigabytes.  Here the API reads only an image's header (OpenImageIO ``ImageInput.spec()``) and
counts an OBJ's face corners line by line, then refuses the job with a 422 naming the texture or mesh and
the limit (``Settings.max_scene_texels``, ``Settings.max_scene_triangles``).
"""

from __future__ import annotations

from pathlib import Path


def image_size(path: Path) -> tuple[int, int, int]:
    """Return (width, height, channels) from an image file's header, without reading its pixels."""
    from renderer.imageio import ImageError
    from renderer.imageio import image_size as header_size

    try:
        return header_size(path)
    except ImageError as exc:
        raise ValueError(f"not a readable image ({exc})") from None


def obj_triangles(path: Path, stop_after: int | None = None) -> int:
    """Return how many triangles the faces of an OBJ file make (a face of n corners makes n - 2).

    Reads 1 MiB at a time and counts the corners of 'f' lines without building them, so a one-line 10 MB
    fan costs no more memory than a chunk; stops early once the count passes `stop_after`."""
    counter = _FaceCounter()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            for i, piece in enumerate(chunk.split(b"\n")):
                if i:
                    counter.end_line()
                    if stop_after is not None and counter.total > stop_after:
                        return counter.total
                counter.feed(piece)
    counter.end_line()
    return counter.total


class _FaceCounter:
    """Counts triangles of OBJ faces fed as pieces of lines (a line may arrive in many pieces)."""

    def __init__(self):
        self.total = 0
        self._reset()

    def _reset(self) -> None:
        self.kind: str | None = None  # None until the line's first token is complete; "f" or "other"
        self.head = b""
        self.corners = 0
        self.mid = False  # the previous piece of this line ended inside a token

    def end_line(self) -> None:
        if self.kind is None and self.head.strip() == b"f":
            self.kind = "f"
        if self.kind == "f" and self.corners >= 3:
            self.total += self.corners - 2
        self._reset()

    def feed(self, piece: bytes) -> None:
        if self.kind is None:
            self.head += piece
            stripped = self.head.lstrip()
            if not stripped or (len(stripped.split(None, 1)) == 1 and not stripped[-1:].isspace()):
                if len(self.head) > 64:
                    self.kind = "other"
                return
            first = stripped.split(None, 1)[0]
            rest = stripped[len(first):]
            self.kind = "f" if first == b"f" else "other"
            self.head = b""
            if self.kind == "f":
                self._count(rest)
            return
        if self.kind == "f":
            self._count(piece)

    def _count(self, piece: bytes) -> None:
        if not piece:
            return
        tokens = piece.split()
        n = len(tokens)
        if n and self.mid and not piece[:1].isspace():
            n -= 1  # the first token continues the previous piece's last one
        self.corners += n
        self.mid = not piece[-1:].isspace()
