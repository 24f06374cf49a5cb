"""Suite `distribution` (issue 4): glossy / translucent lobe sampling (importance vs cone_jitter,
the classic jitter-and-weight scheme of docs/origins.md) at equal time, volume step size vs error
vs time, and adaptive vs uniform at equal time on the `object` demo scene."""

from __future__ import annotations

import numpy as np

from bench import common as C


def lobe_study(sd: C.SceneDoc, spps, ref_spp: int, workers: int) -> tuple[str, C.Path | None]:
    imp = sd.variant(sampling={"lobe_sampling": "importance"})
    cone = sd.variant(name=sd.name + "_cone_jitter", sampling={"lobe_sampling": "cone_jitter"})
    ref, meta = C.reference(imp, ref_spp, workers)
    ref_cone, meta_s = C.reference(cone, max(16, ref_spp // 2), workers)
    bias = C.metrics(ref, ref_cone)
    runs = []
    for mode, v in (("importance", imp), ("cone_jitter", cone)):
        for spp in spps:
            C.log(f"  {sd.name}: lobe {mode} {spp} spp")
            r = C.timed_run(v.uniform(spp), f"{mode} {spp} spp", mode, spp)
            runs.append(r)
    C.score(runs, ref)
    fam = C.families(runs)
    # the cone_jitter mode against its own converged image too (convergence speed, bias excluded)
    own = []
    for r in runs:
        if r.family == "cone_jitter":
            m = C.metrics(ref_cone, r.rgb)
            own.append((r.seconds, m["flip"], m["relmse"]))
    plot = C.plot_curves(C.OUT / f"distribution_lobes_{sd.name}.png",
                         f"lobe sampling: {sd.name} {ref.shape[1]}x{ref.shape[0]} (vs importance {ref_spp} spp)",
                         {**fam, "cone_jitter vs cone_jitter reference": own})
    md = [f"### Lobe sampling: `{sd.name}` {ref.shape[1]}x{ref.shape[0]}",
          f"Reference: importance mode, uniform {ref_spp} spp ({meta['seconds']} s). The cone_jitter mode's own converged "
          f"image ({max(16, ref_spp // 2)} spp) differs from it by FLIP {bias['flip']:.4f}, relMSE {bias['relmse']:.2e} "
          "(the bias of normalising each node's weights).", "", C.run_table(runs), "",
          "cone_jitter mode vs importance at equal time / equal FLIP (both against the importance reference):", "",
          C.equal_tables(runs, "importance", "cone_jitter"), "",
          C.reach_table(fam, extra={"cone_jitter vs cone_jitter reference": own}), "", f"![lobes](out/{plot.name})"]
    # relMSE ratio at equal time, the usual variance figure
    it = [r.seconds for r in runs if r.family == "importance"]
    ir = [r.metrics["relmse"] for r in runs if r.family == "importance"]
    ratios = []
    for r in runs:
        if r.family == "cone_jitter":
            e = C.error_at_time(it, ir, r.seconds)
            if np.isfinite(e):
                ratios.append(r.metrics["relmse"] / e)
    if ratios:
        md += ["", f"relMSE cone_jitter / importance at equal time: median **{np.median(ratios):.2f}x** "
                   f"(over {len(ratios)} cone_jitter points inside the importance curve's time range)."]
    return "\n".join(md), plot


def with_step(sd: C.SceneDoc, step: float) -> C.SceneDoc:
    objs = [dict(o, step=step) if o.get("type") == "volume" else o for o in sd.doc["objects"]]
    return sd.variant(name=f"{sd.name}_step{step}", objects=objs)


def volume_study(sd: C.SceneDoc, steps, spp: int, ref_step: float, ref_spp: int, workers: int) -> tuple[str, C.Path]:
    ref, meta = C.reference(with_step(sd, ref_step), ref_spp, workers)
    same, _ = C.render_film(with_step(sd, ref_step).uniform(spp))  # same samples, tiny step
    rows, fam = [], {f"{spp} spp vs converged": [], f"{spp} spp vs same samples at step {ref_step}": []}
    for st in steps:
        C.log(f"  {sd.name}: volume step {st}")
        r = C.timed_run(with_step(sd, st).uniform(spp), f"step {st}", "volume", st)
        m = C.metrics(ref, r.rgb)
        m2 = C.metrics(same.rgb, r.rgb)
        rows.append([f"step {st}", r.seconds, r.stats.get("volume_steps", 0), r.stats.get("volume_steps", 0) / r.seconds / 1e6,
                     m["relmse"], m["flip"], m2["relmse"], m2["flip"]])
        fam[f"{spp} spp vs converged"].append((r.seconds, m["flip"], m["relmse"]))
        fam[f"{spp} spp vs same samples at step {ref_step}"].append((r.seconds, m2["flip"], m2["relmse"]))
    plot = C.plot_curves(C.OUT / f"distribution_volume_{sd.name}.png",
                         f"volume step: {sd.name} (steps {steps[0]}..{steps[-1]}, {spp} spp)", fam)
    md = [f"### Volume step size: `{sd.name}` {ref.shape[1]}x{ref.shape[0]}, uniform {spp} spp",
          f"Converged reference: step {ref_step}, {ref_spp} spp ({meta['seconds']} s). 'Same samples' isolates the "
          f"step's discretisation error: the same {spp} spp render at step {ref_step} (identical random numbers).", "",
          C.table(["setting", "time (s)", "volume steps", "M steps/s", "relMSE vs converged", "FLIP vs converged",
                   "relMSE vs same samples", "FLIP vs same samples"], rows), "", f"![volume](out/{plot.name})"]
    return "\n".join(md), plot


def run(args) -> str:
    C.warm()
    quick = args.quick
    w = 96 if quick else 160
    spps = [1, 4] if quick else [1, 2, 4, 8, 16]
    ref_spp = 16 if quick else 128
    parts, figs = [], []
    for name in ["dist1", "translucency"][: 1 if quick else 2]:
        sd = C.demo_scene(name)
        if sd is None:
            parts.append(f"Scene `{name}` not present yet: lobe study skipped.")
            continue
        md, plot = lobe_study(sd.scaled(w), spps, ref_spp, args.workers)
        parts.append(md)
        figs.append(plot)
    vol = C.demo_scene("volume")
    try:
        vol is not None and vol.parsed()
    except Exception as exc:
        parts.append(f"Scene `volume` does not validate with the current renderer ({exc}); using bench/scenes/volume_bench.json.")
        vol = None
    vol = vol.scaled(w) if vol is not None else C.SceneDoc.load(C.BENCH_SCENES / "volume_bench.json").scaled(w)
    steps = [0.04, 0.01] if quick else [0.04, 0.02, 0.01, 0.005]
    md, plot = volume_study(vol, steps, 2 if quick else 4, 0.0025, 8 if quick else 32, args.workers)
    parts.append(md)
    figs.append(plot)
    obj = C.demo_scene("object")
    if obj is None:
        parts.append("Scene `object` not present yet: adaptive-vs-uniform study on it skipped "
                     "(see the core suite for adaptive vs uniform on classic and the diffuse mesh).")
    else:
        sd = obj.scaled(w)
        ref, meta = C.reference(sd, ref_spp, args.workers)
        runs = C.ladder(sd, spps, [0.4, 0.1] if not quick else [0.4], [1, 2] if not quick else [1])
        C.score(runs, ref)
        fam = C.families(runs)
        plot = C.plot_curves(C.OUT / "distribution_object.png", f"object {ref.shape[1]}x{ref.shape[0]}: adaptive vs uniform", fam)
        parts.append("\n".join([f"### Adaptive vs uniform: `object` {ref.shape[1]}x{ref.shape[0]}",
                                f"Reference: uniform {ref_spp} spp ({meta['seconds']} s).", "", C.run_table(runs), "",
                                C.equal_tables(runs), "", C.reach_table(fam), "", f"![object](out/{plot.name})"]))
        figs.append(plot)
    if not quick:
        pub = [C.publish_figure(f, f.name) for f in figs]
        parts.append("Committed copies: " + ", ".join(f"[{f.name}](figures/{f.name})" for f in pub))
    return "\n\n".join(parts)
