"""Suite `core` (issue 2): time vs error of the sampling ladder on reference scenes, and the
traversal limit (render time / bare Embree + analytic traversal time of the same rays)."""

from __future__ import annotations

from bench import common as C
from bench.scenes import make_meshes


def scenes(quick: bool) -> list[C.SceneDoc]:
    make_meshes.ensure()
    classic = C.SceneDoc.load(C.SCENES / "classic.json")
    mesh = C.SceneDoc.load(C.BENCH_SCENES / "diffuse_mesh.json")
    if quick:
        return [classic.scaled(96), mesh.scaled(128)]
    return [classic.scaled(200), mesh.scaled(256)]


def scene_report(sd: C.SceneDoc, quick: bool, workers: int, title: str) -> tuple[str, dict]:
    spps = [1, 2, 4, 8] if quick else [1, 2, 4, 8, 16, 32, 64]
    thresholds = [0.8, 0.2] if quick else [0.8, 0.4, 0.2, 0.1]
    depths = [1, 2] if quick else [1, 2, 3]
    ref_spp = 64 if quick else 256
    ref, meta = C.reference(sd, ref_spp, workers)
    runs = C.ladder(sd, spps, thresholds, depths)
    C.score(runs, ref)
    lim = C.limit_row(sd, 4)
    fam = C.families(runs)
    plot = C.plot_curves(C.OUT / f"core_{sd.name}.png", f"core: {sd.name} {ref.shape[1]}x{ref.shape[0]} "
                         f"(vs uniform {ref_spp} spp)", fam)
    md = [f"### {title}: `{sd.name}` {ref.shape[1]}x{ref.shape[0]}",
          f"Reference: uniform {ref_spp} spp ({meta['seconds']} s with {workers} workers when rendered; "
          f"{'from cache' if meta['cached'] else 'rendered now'}, key `{meta['key']}`). One process, warm.",
          "", C.run_table(runs), "",
          "**Limit row** (uniform 4 spp, the same ray batches replayed through bare traversal):", "",
          C.table(["render (s)", "rays traced", "traversal only (s)", "of which Embree (s)", "analytic (s)",
                   "render / traversal", "Mrays/s render", "Mrays/s traversal"],
                  [[lim["render"], lim["rays"], lim["traversal"], lim["embree"], lim["analytic"], lim["ratio"],
                    lim["rays_per_s_render"] / 1e6, lim["rays_per_s_traversal"] / 1e6]]), "",
          "Adaptive vs uniform (equal time / equal FLIP):", "", C.equal_tables(runs), "",
          C.reach_table(fam), "", f"![{sd.name}](out/{plot.name})"]
    return "\n".join(md), {"plot": plot, "limit": lim, "runs": runs}


def run(args) -> str:
    C.warm()
    parts = []
    figs = []
    for sd in scenes(args.quick):
        md, info = scene_report(sd, args.quick, args.workers, "core")
        parts.append(md)
        if not args.quick:
            f = C.publish_figure(info["plot"], f"core_{sd.name}.png")
            figs.append(f)
    if figs:
        parts.append("Committed copies: " + ", ".join(f"[{f.name}](figures/{f.name})" for f in figs))
    return "\n\n".join(parts)
