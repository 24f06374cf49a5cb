"""Suite `textures` (issue 3): time vs error on an image-texture-heavy scene (the `demo` scene:
image textures on meshes, a spherical map, an image bump map) and a procedural-heavy scene
(bench/scenes/procedural.json: wood, marble, turbulence, noise), plus the texture kernel
throughput of bench/bench_textures.py (lookups/s, noise evaluations/s, numba vs numpy)."""

from __future__ import annotations

import contextlib
import io

from bench import bench_textures
from bench import common as C


def run(args) -> str:
    C.warm()
    quick = args.quick
    width = 128 if quick else 256
    spps = [1, 4] if quick else [1, 2, 4, 8, 16]
    thresholds = [0.4] if quick else [0.4, 0.1]
    depths = [1] if quick else [1, 2]
    ref_spp = 32 if quick else 128
    scenes = []
    demo = C.demo_scene("demo")
    if demo is not None:
        scenes.append(demo.scaled(width))
    scenes.append(C.SceneDoc.load(C.BENCH_SCENES / "procedural.json").scaled(width))
    parts, figs = [], []
    for sd in scenes:
        ref, meta = C.reference(sd, ref_spp, args.workers)
        runs = C.ladder(sd, spps, thresholds, depths)
        C.score(runs, ref)
        fam = C.families(runs)
        plot = C.plot_curves(C.OUT / f"textures_{sd.name}.png",
                             f"textures: {sd.name} {ref.shape[1]}x{ref.shape[0]} (vs uniform {ref_spp} spp)", fam)
        stage = {k: v for k, v in runs[0].stats.items() if k.startswith("stage_") or "texture" in k or "lookup" in k}
        parts.append("\n".join([
            f"### `{sd.name}` {ref.shape[1]}x{ref.shape[0]}",
            f"Reference: uniform {ref_spp} spp ({meta['seconds']} s, {'cached' if meta['cached'] else 'rendered now'}). "
            f"Texture stage counters at 1 spp: {stage or 'none reported'}.", "",
            C.run_table(runs), "", C.equal_tables(runs), "", C.reach_table(fam), "", f"![{sd.name}](out/{plot.name})"]))
        if not quick:
            figs.append(C.publish_figure(plot, f"textures_{sd.name}.png"))
    buf = io.StringIO()
    n = 200_000 if quick else 1_000_000
    with contextlib.redirect_stdout(buf):
        bench_textures.main(["--n", str(n), "--repeats", "2" if quick else "3"])
    kernel = buf.getvalue().replace("# Texture kernels", "### Texture kernels")
    parts.append(f"`python -m bench.bench_textures --n {n}` (kernel throughput, one thread):\n\n" + kernel)
    if figs:
        parts.append("Committed copies: " + ", ".join(f"[{f.name}](figures/{f.name})" for f in figs))
    return "\n\n".join(parts)
