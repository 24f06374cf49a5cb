"""Suite `scaling` (issue 7): time and peak RSS vs pixels, triangles, lights and workers, each
render in a fresh subprocess (bench/scale_worker.py) for clean peak-RSS figures; fitted growth."""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile

import numpy as np

from bench import common as C
from bench.scenes import make_meshes


def measure(doc: dict, workers: int = 1, base_dir=None, tile_size: int = 64) -> dict:
    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
        json.dump({"scene": doc, "workers": workers, "base_dir": str(base_dir) if base_dir else None,
                   "tile_size": tile_size}, f)
    out = subprocess.run([sys.executable, "-m", "bench.scale_worker", f.name], cwd=str(C.ROOT),
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def fit(x, y) -> tuple[float, float]:
    """Least squares y = a + b x; returns (a, b)."""
    b, a = np.polyfit(np.asarray(x, float), np.asarray(y, float), 1)
    return float(a), float(b)


def plot(path, panels):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(3.4 * len(panels), 3.1), dpi=80, squeeze=False)
    for ax, (title, xl, xs, series, logx) in zip(axes[0], panels):
        for label, ys, style in series:
            ax.plot(xs, ys, style, ms=4, label=label)
        if logx:
            ax.set_xscale("log")
            ax.set_yscale("log")
        ax.set_title(title, fontsize=9)
        ax.set_xlabel(xl, fontsize=8)
        ax.grid(True, which="both", alpha=0.25)
        ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def run(args) -> str:
    quick = args.quick
    base = json.loads((C.BENCH_SCENES / "scaling.json").read_text())
    md = []
    # ---- pixels (2 workers: main process holds the film, workers hold one tile)
    sides = [128, 256, 512] if quick else [256, 512, 1024, 2048]
    measure(dict(base, image={"width": 128, "height": 128}), workers=2)  # discarded: warms the kernel cache
    px_rows, px = [], []
    for s in sides:
        C.log(f"  scaling: {s}^2 pixels")
        doc = dict(base, image={"width": s, "height": s})
        m = measure(doc, workers=2)
        px.append(m)
        px_rows.append([f"{s}x{s}", s * s, m["render"], m["render"] / (s * s) * 1e6, m["rss_main_kb"] / 1024,
                        m["rss_child_kb"] / 1024])
    a, b = fit([s * s for s in sides], [m["render"] for m in px])
    ra, rb = fit([s * s for s in sides], [m["rss_main_kb"] / 1024 for m in px])
    ca, cb = fit([s * s for s in sides], [m["rss_child_kb"] / 1024 for m in px])
    md += ["### Pixels (scaling.json, 1 spp, 2 workers, 64x64 tiles)", "",
           C.table(["image", "pixels", "render (s)", "µs / pixel", "main peak RSS (MiB)", "worker peak RSS (MiB)"], px_rows),
           "", f"Fit: time = {a:.2f} s + **{b * 1e6:.2f} µs/pixel**; main RSS = {ra:.0f} MiB + {rb * 1e6:.1f} MiB/Mpixel "
           f"(the film); **worker RSS = {ca:.0f} MiB + {cb * 1e6:.2f} MiB/Mpixel** — bounded by the tile, "
           f"not the image (it varies by {(max(m['rss_child_kb'] for m in px) - min(m['rss_child_kb'] for m in px)) / 1024:.1f} MiB "
           f"from {sides[0]}² to {sides[-1]}²)."]
    # ---- tile size vs worker RSS at the largest image
    tiles = [32, 64, 128] if quick else [32, 64, 128, 256]
    tile_rows = []
    s = sides[-2]
    for ts in tiles:
        C.log(f"  scaling: tile {ts} at {s}^2")
        m = measure(dict(base, image={"width": s, "height": s}), workers=2, tile_size=ts)
        tile_rows.append([ts, m["render"], m["rss_child_kb"] / 1024, m["rss_main_kb"] / 1024])
    md += ["", f"Worker memory vs tile size ({s}x{s}, 2 workers):", "",
           C.table(["tile", "render (s)", "worker peak RSS (MiB)", "main peak RSS (MiB)"], tile_rows)]
    # ---- triangles
    exps = [2, 3, 4, 5] if quick else [2, 3, 4, 5, 6]
    tri_rows, tris = [], []
    mdir = C.CACHE / "meshes"
    for e in exps:
        n = max(2, int(round(np.sqrt(10 ** e / 2))))
        path = mdir / f"grid{n}.obj"
        if not path.exists():
            make_meshes.write_obj(path, *make_meshes.grid(n, 1.5, 0.15))
        doc = dict(base, image={"width": 192, "height": 192}, objects=[
            {"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"},
            {"type": "mesh", "file": path.name, "material": "ball", "smooth": False,
             "transform": {"rotate": [60, 0, 0], "translate": [0, 1.0, 0]}}])
        C.log(f"  scaling: {2 * n * n} triangles")
        m = measure(doc, workers=1, base_dir=mdir)
        tris.append((2 * n * n, m))
        tri_rows.append([2 * n * n, m["setup"], m["render"], m["rays"] / m["render"] / 1e6, m["rss_main_kb"] / 1024])
    a, b = fit([np.log10(t) for t, _ in tris], [m["render"] for _, m in tris])
    sa, sb = fit([t for t, _ in tris], [m["setup"] for _, m in tris])
    md += ["", "### Triangles (a subdivided bumpy grid, 192x192, 1 spp, 1 process)", "",
           C.table(["triangles", "setup: parse OBJ + compile + Embree build (s)", "render (s)", "Mrays/s", "peak RSS (MiB)"],
                   tri_rows), "",
           f"Fit: render time = {a:.3f} s + **{b * 1000:.1f} ms per decade of triangles** (log growth, as a BVH should); "
           f"setup = {sa:.2f} s + {sb * 1e6:.1f} µs/triangle."]
    # ---- lights
    counts = [1, 2, 4, 8] if quick else [1, 2, 4, 8, 16]
    l_rows, ls = [], []
    for k in counts:
        lights = [{"type": "point", "position": [float(np.cos(2 * np.pi * i / k) * 5), 6.0, float(np.sin(2 * np.pi * i / k) * 5)],
                   "color": [0.9 / k] * 3} for i in range(k)]
        C.log(f"  scaling: {k} lights")
        m = measure(dict(base, image={"width": 256, "height": 256}, lights=lights), workers=1)
        ls.append(m)
        l_rows.append([k, m["render"], m["rays"], m["rays"] / m["render"] / 1e6])
    a, b = fit(counts, [m["render"] for m in ls])
    md += ["", "### Lights (point lights, 256x256, 1 spp, 1 process)", "",
           C.table(["lights", "render (s)", "rays", "Mrays/s"], l_rows), "",
           f"Fit: time = {a:.3f} s + **{b * 1000:.1f} ms per light** ({b / max(a, 1e-9) * 100:.0f}% of the one-light base per light)."]
    # ---- workers
    classic = C.SceneDoc.load(C.SCENES / "classic.json").scaled(160 if quick else 480).uniform(4)
    im = classic.doc["image"]
    spawn = measure({"image": im}, workers=2)["render"]  # the pool's fixed cost: an empty scene
    w_rows, wt = [], {}
    for wk in (1, 2):
        C.log(f"  scaling: {wk} workers")
        m = measure(classic.doc, workers=wk, base_dir=classic.base_dir)
        wt[wk] = m["render"]
        w_rows.append([wk, m["render"], wt[1] / m["render"], m["rss_main_kb"] / 1024, m["rss_child_kb"] / 1024])
    md += ["", f"### Workers (classic {classic.doc['image']['width']}x{classic.doc['image']['height']}, 4 spp)", "",
           C.table(["workers", "render (s)", "speed-up", "main peak RSS (MiB)", "worker peak RSS (MiB)"], w_rows), "",
           f"2 workers on {C.os.cpu_count()} cores (shared machine): **{wt[1] / wt[2]:.2f}x** including the pool's "
           f"fixed cost (spawn + per-worker imports and compile: {spawn:.2f} s, measured on an empty scene of the same "
           f"size); **{wt[1] / max(wt[2] - spawn, 1e-3):.2f}x** without it."]
    path = C.OUT / "scaling.png"
    plot(path, [("time vs pixels", "pixels", [s * s for s in sides], [("render (s)", [m["render"] for m in px], "o-")], True),
                ("peak RSS vs pixels", "pixels", [s * s for s in sides],
                 [("main (MiB)", [m["rss_main_kb"] / 1024 for m in px], "o-"),
                  ("worker (MiB)", [m["rss_child_kb"] / 1024 for m in px], "s-")], True),
                ("time vs triangles", "triangles", [t for t, _ in tris],
                 [("render (s)", [m["render"] for _, m in tris], "o-"), ("setup (s)", [m["setup"] for _, m in tris], "s--")], True),
                ("time vs lights", "lights", counts, [("render (s)", [m["render"] for m in ls], "o-")], False)])
    md += ["", f"![scaling](out/{path.name})"]
    if not quick:
        f = C.publish_figure(path, "scaling.png")
        md += ["", f"Committed copy: [figures/{f.name}](figures/{f.name})"]
    return "\n".join(md)
