"""Generate the demo texture assets in scenes/assets/ (deterministic; run from the repo root).

    .venv/bin/python scenes/make_assets.py

Files (8-bit sRGB PNG, every one well under 200 KB):

world_map.png     512x256  equirectangular 'planet' for spherical mapping: continents from
                           fractal noise sampled *on the sphere* (seamless at the u seam and
                           the poles), oceans, deserts, forests, ice caps.  Left edge = +x,
                           north (+y) at the top, matching renderer.textures.mapping.spherical.
bricks.png        256x256  running-bond bricks (4 courses x 2 bricks per tile, mortar lines),
                           per-brick colour variation; tiles seamlessly with wrap=repeat.
bump_tiles.png    256x256  grey height map: 4x4 rounded square tiles with a dimple in each
                           (like the classic demo's purple bump-mapped square).  Encoded so that the
                           *linearised* intensity that read_image returns is the height in [0, 1].
checker_fine.png  256x256  black/white checkerboard of 4-texel squares (64x64 cells) for the
                           MIP / trilinear demo; its mean is 0.5 in linear space.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from renderer.imageio import linear_to_srgb, srgb_to_linear, write_gray8, write_png  # noqa: E402
from renderer.textures import noise as nz  # noqa: E402

OUT = ROOT / "scenes" / "assets"


def srgb(*c):
    """A display (sRGB 0..255) colour as linear floats."""
    return srgb_to_linear(np.array(c, dtype=np.float32) / 255.0)


def smoothstep(a, b, x):
    t = np.clip((x - a) / (b - a), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def world_map(w=512, h=256) -> np.ndarray:
    j, i = np.mgrid[0:h, 0:w]
    u = (i + 0.5) / w
    v = 1.0 - (j + 0.5) / h  # row 0 = top = north pole side (v = 1)
    phi, theta = 2 * np.pi * u, np.pi * (1 - v)
    p = np.stack([np.sin(theta) * np.cos(phi), np.cos(theta), -np.sin(theta) * np.sin(phi)], -1).reshape(-1, 3)
    perm = nz.make_lattice(1997)
    # fractal sum of signed noise (fbm) for elevation, a second field for moisture
    elev = sum(nz.noise(p * 1.6 * 2 ** k + 11.0, perm) * 0.55 ** k for k in range(6)).reshape(h, w)
    moist = sum(nz.noise(p * 2.5 * 2 ** k - 7.0, perm) * 0.5 ** k for k in range(4)).reshape(h, w)
    lat = np.abs(np.cos(theta))  # 0 equator, 1 poles
    sea = elev < 0.02
    deep, shallow = srgb(12, 34, 92), srgb(32, 92, 160)
    ocean = deep + smoothstep(-0.5, 0.02, elev)[..., None] * (shallow - deep)
    desert, forest, grass, mountain = srgb(196, 170, 110), srgb(34, 92, 40), srgb(96, 140, 60), srgb(120, 104, 90)
    m = smoothstep(-0.2, 0.3, moist - 0.35 * np.exp(-((lat - 0.45) / 0.12) ** 2))  # a subtropical desert belt
    land = desert + m[..., None] * (forest - desert)
    land = land + smoothstep(0.05, 0.15, elev)[..., None] * 0.3 * (grass - land)
    land = land + smoothstep(0.35, 0.6, elev)[..., None] * (mountain - land)
    img = np.where(sea[..., None], ocean, land)
    ice = smoothstep(0.93, 0.97, lat + 0.04 * moist)
    img = img + ice[..., None] * (srgb(236, 240, 246) - img)
    return img.astype(np.float32)


def bricks(n=256) -> np.ndarray:
    rng = np.random.default_rng(7)
    courses, per = 4, 2
    bh, bw = n // courses, n // per
    j, i = np.mgrid[0:n, 0:n]
    row = j // bh
    shift = (row % 2) * (bw // 2)
    col = ((i + shift) // bw) % per
    x = (i + shift) % bw
    y = j % bh
    mortar_w = 5
    mortar = (x < mortar_w) | (y < mortar_w)
    tints = rng.uniform(0.75, 1.15, (courses, per))
    base = srgb(150, 62, 44)
    brick = base[None, None, :] * tints[row, col][..., None]
    perm = nz.make_lattice(3)
    pts = np.stack([i / 16.0, j / 16.0, np.zeros_like(i, dtype=float)], -1).reshape(-1, 3)
    grain = nz.turbulence(pts, perm, 4, 2.0, 0.5).reshape(n, n)  # not periodic: keep it faint
    brick = brick * (0.85 + 0.3 * grain[..., None])
    img = np.where(mortar[..., None], srgb(178, 172, 160), brick)
    return np.clip(img, 0, 1).astype(np.float32)


def bump_tiles(n=256, tiles=4) -> np.ndarray:
    s = n // tiles
    j, i = np.mgrid[0:n, 0:n]
    x = ((i % s) + 0.5) / s * 2 - 1  # -1..1 within a tile
    y = ((j % s) + 0.5) / s * 2 - 1
    edge = np.maximum(np.abs(x), np.abs(y))
    plateau = 1.0 - smoothstep(0.72, 0.92, edge)  # rounded tile edge falling into the grout
    r = np.sqrt(x * x + y * y)
    dimple = 0.45 * np.exp(-(r / 0.28) ** 2)
    return np.clip(0.1 + 0.85 * plateau - dimple * plateau, 0, 1).astype(np.float32)


def checker_fine(n=256, cells=64) -> np.ndarray:
    j, i = np.mgrid[0:n, 0:n]
    c = (((i * cells) // n + (j * cells) // n) % 2).astype(np.float32)
    return np.repeat(c[..., None], 3, axis=2)


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    write_png(OUT / "world_map.png", world_map())
    write_png(OUT / "bricks.png", bricks())
    height = bump_tiles()
    write_gray8(OUT / "bump_tiles.png", np.round(linear_to_srgb(height) * 255).astype(np.uint8))
    write_png(OUT / "checker_fine.png", checker_fine())
    for f in sorted(OUT.glob("*.png")):
        print(f"{f.relative_to(ROOT)}  {f.stat().st_size / 1024:.1f} KB")


if __name__ == "__main__":
    main()
