"""Texture kernel throughput: image lookups per filter, noise numba vs numpy, turbulence.

    .venv/bin/python -m bench.bench_textures [--n 1000000] [--repeats 5]

Prints a markdown table.  Every kernel is warmed first (numba compile / cache load
excluded), then timed `repeats` times side by side in one run; the best time is
reported.  Single thread.
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np

from renderer.textures import TextureContext
from renderer.textures import noise as nz
from renderer.textures.image import ImageTextureData


def best_time(fn, repeats: int) -> float:
    fn()  # warm
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=1_000_000, help="lookups / evaluations per timed call")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    n, reps = args.n, args.repeats
    rng = np.random.default_rng(0)

    img = rng.random((1024, 1024, 3)).astype(np.float32)
    uv = rng.uniform(-2, 2, (n, 2))
    fp = 10.0 ** rng.uniform(-4, -1, n)  # 1/10 texel .. 100 texels: all MIP levels in play
    rows = []
    for filt in ("nearest", "bilinear", "trilinear"):
        tex = ImageTextureData(img, filter=filt, wrap="repeat")
        tex.lookup(uv[:10], fp[:10])  # build the pyramid outside the timing
        t = best_time(lambda: tex.lookup(uv, fp), reps)
        rows.append((f"image colour lookup, {filt} (1024^2 RGB, random uv, all MIP levels)", n, t))
    # coherent access, as from a camera: a 1000x1000 screen grid over the texture, one texel per hit
    side = int(round(np.sqrt(n)))
    gy, gx = np.mgrid[0:side, 0:side]
    uv_scan = np.stack([(gx.ravel() + 0.5) / side, (gy.ravel() + 0.5) / side], axis=1)
    fp_scan = np.full(len(uv_scan), 1.0 / 1024)
    for filt in ("bilinear", "trilinear"):
        tex = ImageTextureData(img, filter=filt, wrap="repeat")
        tex.lookup(uv[:10], fp[:10])
        t = best_time(lambda: tex.lookup(uv_scan, fp_scan), reps)
        rows.append((f"image colour lookup, {filt}, coherent scan-line order", len(uv_scan), t))
    tex = ImageTextureData(img, filter="trilinear")
    ctx = TextureContext.from_uv(uv, fp)
    tex.value(TextureContext.from_uv(uv[:10]))
    rows.append(("image luminance value(), trilinear", n, best_time(lambda: tex.value(ctx), reps)))
    rows.append(("image height_derivatives(), trilinear (4 lookups each)", n,
                 best_time(lambda: tex.height_derivatives(ctx), reps)))

    perm = nz.make_lattice(0)
    pts = rng.uniform(-100, 100, (n, 3))
    t_numba = best_time(lambda: nz.noise(pts, perm), reps)
    t_numpy = best_time(lambda: nz.noise_numpy(pts, perm), max(1, reps // 2))
    rows.append(("noise3, numba", n, t_numba))
    rows.append(("noise3, numpy twin", n, t_numpy))
    t_turb = best_time(lambda: nz.turbulence(pts, perm, 6, 2.0, 0.5), reps)
    rows.append(("turbulence, 6 octaves, numba", n, t_turb))
    m = max(1, n // 10)
    t_turb_np = best_time(lambda: nz.turbulence_numpy(pts[:m], perm, 6, 2.0, 0.5), 1) * (n / m)
    rows.append(("turbulence, 6 octaves, numpy twin (timed on n/10, scaled)", n, t_turb_np))
    rows.append(("wood (5 octaves), numba", n, best_time(lambda: nz.wood(pts, perm, 6.0, 0.8, 2.0, 5), reps)))

    print(f"# Texture kernels ({platform.processor() or platform.machine()}, one thread, best of {reps})\n")
    print("| kernel | n | time (ms) | evaluations/s |")
    print("|---|---:|---:|---:|")
    for name, count, t in rows:
        print(f"| {name} | {count:,} | {t * 1e3:.1f} | {count / t / 1e6:.1f} M |")
    print(f"\nnoise numba / numpy speed-up: **{t_numpy / t_numba:.1f}x**; "
          f"turbulence(6) numba / numpy: **{t_turb_np / t_turb:.1f}x**")


if __name__ == "__main__":
    main()
