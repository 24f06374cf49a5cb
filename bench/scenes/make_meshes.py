"""Deterministic subdivided meshes for the bench scenes (written as OBJ into bench/scenes/meshes/).

    python -m bench.scenes.make_meshes        # (called automatically by the suites)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
MESHES = HERE / "meshes"


def icosphere(subdiv: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere: 20 * 4**subdiv triangles."""
    t = (1 + 5 ** 0.5) / 2
    v = [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t], [0, 1, -t],
         [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]]
    f = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
         [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11],
         [6, 2, 10], [8, 6, 7], [9, 8, 1]]
    verts = [np.array(p, float) / np.linalg.norm(p) for p in v]
    faces = f
    for _ in range(subdiv):
        cache: dict = {}

        def mid(a, b):
            k = (min(a, b), max(a, b))
            if k not in cache:
                m = verts[a] + verts[b]
                verts.append(m / np.linalg.norm(m))
                cache[k] = len(verts) - 1
            return cache[k]

        nf = []
        for a, b, c in faces:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            nf += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        faces = nf
    return np.array(verts), np.array(faces, np.int64)


def grid(n: int, size: float = 1.0, height: float = 0.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An n x n quad grid on y=0 (2 n^2 triangles) over [-size, size]^2, optionally with smooth bumps; uvs in [0,1]."""
    g = np.linspace(-size, size, n + 1)
    x, z = np.meshgrid(g, g)
    y = np.zeros_like(x)
    if height:
        y = height * (np.sin(3.1 * x / size + seed) * np.cos(2.3 * z / size) + 0.5 * np.sin(7.7 * (x + z) / size))
    v = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    uv = np.stack([(x.ravel() + size) / (2 * size), (z.ravel() + size) / (2 * size)], axis=1)
    i = np.arange(n)[None, :] + (n + 1) * np.arange(n)[:, None]
    i = i.ravel()
    f = np.concatenate([np.stack([i, i + n + 1, i + 1], 1), np.stack([i + 1, i + n + 1, i + n + 2], 1)])
    return v, f, uv


def write_obj(path: Path, v: np.ndarray, f: np.ndarray, uv: np.ndarray | None = None) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w") as fh:
        np.savetxt(fh, v, fmt="v %.6f %.6f %.6f")
        if uv is not None:
            np.savetxt(fh, uv, fmt="vt %.6f %.6f")
            np.savetxt(fh, np.repeat(f + 1, 2, axis=1), fmt="f %d/%d %d/%d %d/%d")
        else:
            np.savetxt(fh, f + 1, fmt="f %d %d %d")
    tmp.replace(path)
    return path


def ensure() -> None:
    """Write the meshes the bench scenes reference, if missing."""
    if not (MESHES / "icosphere4.obj").exists():
        write_obj(MESHES / "icosphere4.obj", *icosphere(4))  # 5,120 triangles
    if not (MESHES / "ground64.obj").exists():
        write_obj(MESHES / "ground64.obj", *grid(64, 4.0, 0.06))  # 8,192 triangles


if __name__ == "__main__":
    ensure()
    print("meshes in", MESHES)
