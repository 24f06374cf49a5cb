"""Pieces of compiled scenes kept between compiles and shared between the processes of a host.

Compiling a scene decodes its images and builds their MIP pyramids, packs them into the texture
kernels' texel table, and bounds each volume's density on a majorant grid.  That work depends only
on the image files and the volume's own parameters, never on the camera, the sampling, the image
size or anything else that changes between the renders of a sweep, a re-run or a continued job.
`get` keeps the arrays such work produces under a key of everything they depend on:

* in this process, most recently used first, up to `PROCESS_BYTES` (a sweep of 100 variants of a
  textured scene decodes its textures once, not 100 times);
* on disk when a folder is configured (`configure`; the service's workers use ``<data>/compiled``):
  one ``.npy`` file per array, written once by whichever process builds it first (atomically: a
  temporary file renamed into place) and memory-mapped by every process that needs it afterwards,
  so the workers of a host share one copy of a texel table in the page cache instead of holding one
  each, and a restarted worker builds nothing.  `collect` keeps the folder under a size budget.

Keys include `CODE_VERSION`, a hash of the sources that produce the arrays: a change to how a
pyramid or a grid is built never reads an old file.  The arrays handed out are plain C-contiguous
writable ndarrays (copy-on-write views of the file), as the compiled kernels' argument guards
expect (renderer/jit.py); nothing writes to them.
"""

from __future__ import annotations

import fcntl
import hashlib
import mmap
import os
import threading
import uuid
from collections import OrderedDict
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

import numpy as np

__all__ = ["get", "key", "configure", "collect", "clear", "release_pages", "stats", "CODE_VERSION", "PROCESS_BYTES"]

#: bytes of arrays kept in this process (beyond them, the least recently used go; files stay on disk)
PROCESS_BYTES = 1 << 30

_HERE = Path(__file__).resolve().parent
# the modules whose code decides what the cached arrays hold
_SOURCES = ("textures/image.py", "textures/kernels.py", "textures/noise.py", "textures/procedural.py", "volumes.py",
            "imageio.py", "compilecache.py")


def _code_version() -> str:
    h = hashlib.sha256()
    for rel in _SOURCES:
        try:
            h.update((_HERE / rel).read_bytes())
        except OSError:
            h.update(rel.encode())
    return h.hexdigest()[:16]


CODE_VERSION = _code_version()

_lock = threading.Lock()
_building: dict[str, threading.Lock] = {}
_mem: OrderedDict[str, dict[str, np.ndarray]] = OrderedDict()
_maps: dict[str, list[mmap.mmap]] = {}  # the file mappings behind the pieces of _mem read from disk
_mapped: dict[int, list[mmap.mmap]] = {}  # id(arrays) -> their maps, from _load until _remember takes them
_mem_bytes = 0
_dir: Path | None = None
_stats = {"hits": 0, "loads": 0, "builds": 0}


def key(*parts: object) -> str:
    """Return the cache key of a piece from what it depends on (strings, bytes, numbers, arrays)."""
    h = hashlib.sha256(CODE_VERSION.encode())
    for p in parts:
        if isinstance(p, np.ndarray):
            a = np.ascontiguousarray(p)
            h.update(f"{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
        elif isinstance(p, bytes):
            h.update(p)
        else:
            h.update(repr(p).encode())
        h.update(b"\0")
    return h.hexdigest()


def configure(directory: str | os.PathLike | None) -> None:
    """Keep pieces on disk in `directory` from now on (None: in this process only)."""
    global _dir
    _dir = None if directory is None else Path(directory)
    if _dir is not None:
        _dir.mkdir(parents=True, exist_ok=True)


def clear() -> None:
    """Forget the pieces held in this process (files on disk stay)."""
    global _mem_bytes
    with _lock:
        _mem.clear()
        _maps.clear()
        _mem_bytes = 0


def release_pages() -> int:
    """Drop this process's resident pages of the pieces mapped from disk; return how many bytes were mapped.

    The pieces stay usable: a page read again is mapped again from the page cache (or the file), at the cost
    of a page fault.  A worker calls this between jobs, so that a texture it rendered with no longer counts
    in its resident memory (the kernel maps a recently written file in large folios, so a render that reads a
    few texels of a pyramid holds all of it)."""
    with _lock:
        maps = [m for ms in _maps.values() for m in ms]
    released = 0
    for m in maps:
        try:
            m.madvise(mmap.MADV_DONTNEED)
            released += len(m)
        except (AttributeError, OSError, ValueError):  # no madvise here, or the map was closed
            pass
    return released


def stats() -> dict[str, int]:
    """Return counts of pieces found in this process (hits), read from disk (loads) and built (builds)."""
    return dict(_stats)


def _remember(k: str, arrays: dict[str, np.ndarray]) -> None:
    global _mem_bytes
    with _lock:
        maps = _mapped.pop(id(arrays), [])
        if k in _mem:
            return
        _mem[k] = arrays
        _maps[k] = maps
        _mem_bytes += sum(a.nbytes for a in arrays.values())
        while _mem_bytes > PROCESS_BYTES and len(_mem) > 1:
            gone, old = _mem.popitem(last=False)
            _maps.pop(gone, None)
            _mem_bytes -= sum(a.nbytes for a in old.values())


def _files(k: str, names) -> dict[str, Path]:
    return {n: _dir / f"{k}.{n}.npy" for n in names}


def _load(k: str) -> dict[str, np.ndarray] | None:
    # the piece's arrays memory-mapped from disk, or None if it is not there (or unreadable); the maps go to _maps
    if _dir is None:
        return None
    index = _dir / f"{k}.names"
    try:
        names = index.read_text().split()
        out, maps = {}, []
        for n, f in _files(k, names).items():
            mapped = np.load(f, mmap_mode="c", allow_pickle=False)
            out[n] = np.asarray(mapped)  # a plain ndarray view of the map
            if isinstance(getattr(mapped, "_mmap", None), mmap.mmap):  # (an empty array maps nothing)
                maps.append(mapped._mmap)
            os.utime(f)  # recently used, for `collect`
    except (OSError, ValueError):
        return None
    _mapped[id(out)] = maps
    return out


def _store(k: str, arrays: dict[str, np.ndarray]) -> None:
    # write the piece's arrays (each to a temporary file, renamed into place), then its index, which makes it visible
    if _dir is None:
        return
    try:
        tmp = f".{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp"
        for n, f in _files(k, arrays).items():
            part = f.with_name(f.name + tmp)
            with open(part, "wb") as fh:
                np.save(fh, np.ascontiguousarray(arrays[n]), allow_pickle=False)
            os.replace(part, f)
        index = _dir / f"{k}.names"
        part = index.with_name(index.name + tmp)
        part.write_text(" ".join(arrays))
        os.replace(part, index)
    except OSError:  # a full or read-only disk: the piece stays in this process only
        for f in _dir.glob(f"{k}.*{tmp}"):
            f.unlink(missing_ok=True)


def get(k: str, build: Callable[[], dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Return the arrays of piece `k` (see `key`): from this process, from disk, or `build()` (then kept).

    Several threads asking for one piece build it once.  `build` returns a dict of name -> array."""
    with _lock:
        hit = _mem.get(k)
        if hit is not None:
            _mem.move_to_end(k)
            _stats["hits"] += 1
            return hit
        gate = _building.setdefault(k, threading.Lock())
    with gate, _host_lock(k):
        with _lock:
            hit = _mem.get(k)
        if hit is not None:
            _stats["hits"] += 1
            return hit
        arrays = _load(k)
        if arrays is not None:
            _stats["loads"] += 1
        else:
            arrays = {n: np.ascontiguousarray(a) for n, a in build().items()}
            _stats["builds"] += 1
            _store(k, arrays)
            loaded = _load(k)  # the mapped file where there is one: its pages are shared, the built copy dropped
            if loaded is not None:
                arrays = loaded
        _remember(k, arrays)
    with _lock:
        _building.pop(k, None)
    return arrays


@contextmanager
def _host_lock(k: str):
    # With a cache folder, hold an exclusive lock on the piece while it is looked for and built, so that two
    # processes that need it at once build it once: the second waits, then maps the first one's file.
    if _dir is None:
        yield
        return
    try:
        f = open(_dir / f"{k}.lock", "a+b")
    except OSError:
        yield
        return
    with f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def collect(directory: str | os.PathLike, max_bytes: int) -> int:
    """Remove the least recently used pieces from `directory` until it holds at most `max_bytes`; return how many
    bytes were freed.  A process that has a removed file mapped keeps its pages (the file is only unlinked)."""
    d = Path(directory)
    try:
        entries = [(p.stat(), p) for p in d.glob("*.npy")]
    except OSError:
        return 0
    total = sum(st.st_size for st, _ in entries)
    freed = 0
    by_key: dict[str, list] = {}
    for st, p in entries:
        by_key.setdefault(p.name.split(".", 1)[0], []).append((st, p))
    for k, files in sorted(by_key.items(), key=lambda kv: max(st.st_mtime for st, _ in kv[1])):
        if total - freed <= max_bytes:
            break
        (d / f"{k}.names").unlink(missing_ok=True)
        (d / f"{k}.lock").unlink(missing_ok=True)
        for st, p in files:
            p.unlink(missing_ok=True)
            freed += st.st_size
    return freed
