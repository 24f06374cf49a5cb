"""Suite `volumes` (speed issue, item 4): empty-space skipping and coarser shadow-ray marching.

For scenes/volume.json and scenes/object.json (512x384, the scene's sampling and uniform 1 spp) it
renders three settings side by side in one process:

* full march: renderer.volumes.SKIP_EMPTY off, SHADOW_STEP and SECONDARY_STEP 1 (the model as marched before),
* skip: the majorant grid on, shadow step 1 (must give the bit-identical image),
* shipped: the grid on, the default SHADOW_STEP and SECONDARY_STEP,

and reports time, lattice steps, density evaluations (camera and shadow) and the grid's empty
fraction.  A third scene, `volume_wisps`, is scenes/volume.json with noise densities above high
offsets (wisps in mostly empty space), where the grid has something to skip.  Then, at the scene's sampling, the error a shadow step factor adds (RMSE against the
factor-1 image of the same seed) next to the sampling noise (RMSE between two seeds at factor 1,
divided by sqrt 2: the noise of one image), which is how SHADOW_STEP was chosen; the same for the
factor of rays below the first hit (SECONDARY_STEP).
"""

from __future__ import annotations

import time

import numpy as np

from bench import common as C

FACTORS = (1.0, 2.0, 4.0, 8.0, 16.0)
_WARM: set[str] = set()


def _cpu_render(sd: C.SceneDoc):
    """Return (film, CPU seconds of this process) of one in-process render (compile cached after the first)."""
    t0 = time.process_time()
    film, _ = C.render_film(sd)
    return film, time.process_time() - t0


def _render(sd: C.SceneDoc, skip: bool, shadow_step: float, repeats: int = 2, secondary_step: float = 1.0):
    """Return (film, best CPU seconds) with the volume switches set for this render."""
    import renderer.volumes as V

    old = V.SKIP_EMPTY, V.SHADOW_STEP, V.SECONDARY_STEP
    V.SKIP_EMPTY, V.SHADOW_STEP, V.SECONDARY_STEP = skip, shadow_step, secondary_step
    try:
        if sd.content_hash() not in _WARM:  # compile and warm outside the timing, once per scene
            _cpu_render(sd)
            _WARM.add(sd.content_hash())
        film, best = _cpu_render(sd)
        for _ in range(repeats - 1):
            _, t = _cpu_render(sd)
            best = min(best, t)
    finally:
        V.SKIP_EMPTY, V.SHADOW_STEP, V.SECONDARY_STEP = old
    return film, best


def _rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2)))


def _counts(st: dict) -> list:
    cam_steps = st.get("volume_steps", 0) - st.get("volume_shadow_steps", 0)
    cam_evals = st.get("volume_density_evals", 0) - st.get("volume_shadow_evals", 0)
    return [cam_steps, cam_evals, st.get("volume_shadow_steps", 0), st.get("volume_shadow_evals", 0),
            st.get("volume_density_evals", 0)]


def wisps(width: int) -> C.SceneDoc:
    """Return scenes/volume.json with noise densities over high offsets: wisps in mostly empty space."""
    sd = C.SceneDoc.load(C.SCENES / "volume.json", name="volume_wisps").scaled(width)
    objects = []
    for obj in sd.doc["objects"]:
        if obj["type"] == "volume":
            obj = {**obj, "density": {"type": "noise", "frequency": 2.0, "seed": obj["density"].get("seed", 0)},
                   "density_offset": 0.62, "density_scale": 0.3}
        objects.append(obj)
    return sd.variant(objects=objects)


def run(args) -> str:
    import renderer.volumes as V
    from renderer.compile import get_compiled

    C.warm()
    width = 256 if args.quick else 512
    factors = FACTORS[:3] if args.quick else FACTORS
    parts = [f"Shipped SHADOW_STEP = {V.SHADOW_STEP:g}, SECONDARY_STEP = {V.SECONDARY_STEP:g}, "
             f"majorant grid at most {V.GRID_CELLS}^3 cells. "
             "Steps = lattice samples along the marched chords; evals = density evaluations. "
             "Times are CPU seconds of the rendering process (one process, one numba thread; the machine is shared, "
             "so wall time is not comparable), best of 2 renders after a warm-up render."]
    for sd, ladder in ((C.SceneDoc.load(C.SCENES / "volume.json").scaled(width), True),
                       (C.SceneDoc.load(C.SCENES / "object.json").scaled(width), True),
                       (wisps(width), False)):
        cs = get_compiled(sd.parsed(), sd.resolver())
        empty = ", ".join(f"{v.empty_fraction:.3f}" for v in cs.volumes)
        rows = []
        identical = []
        for label, s in (("scene sampling", sd), ("uniform 1 spp", sd.uniform(1))):
            full, t_full = _render(s, False, 1.0)
            skip, t_skip = _render(s, True, 1.0)
            ship, t_ship = _render(s, True, V.SHADOW_STEP, secondary_step=V.SECONDARY_STEP)
            identical.append(bool(np.array_equal(full.rgb, skip.rgb)))
            base_evals = full.stats.get("volume_density_evals", 0)
            for name, f, t in (("full march", full, t_full), ("skip, shadow step 1", skip, t_skip),
                               (f"skip, shadow step {V.SHADOW_STEP:g}, secondary step {V.SECONDARY_STEP:g} (shipped)",
                                ship, t_ship)):
                rows.append([label, name, t, t_full / t, *_counts(f.stats),
                             f.stats.get("volume_density_evals", 0) / max(base_evals, 1),
                             _rmse(f.rgb, full.rgb)])
        C.log(f"  {sd.name}: skip image identical to the full march: {identical}")
        table = C.table(["sampling", "setting", "CPU time (s)", "speed-up", "camera steps", "camera evals",
                         "shadow steps", "shadow evals", "all evals", "evals / full", "RMSE vs full"], rows)
        head = [f"### `{sd.name}` {sd.doc['image']['width']}x{sd.doc['image']['height']}",
                f"Majorant-grid cells proven empty per volume: {empty}. Skip image bit-identical to the full "
                f"march: {' and '.join('yes' if x else 'NO' for x in identical)} (scene sampling, 1 spp).", "",
                table]
        if not ladder:
            parts.append("\n".join(head))
            continue
        # shadow step factor: error added vs sampling noise, at the scene's sampling
        other = sd.variant(sampling={"seed": int(sd.doc.get("sampling", {}).get("seed", 0)) + 101})
        ref, _ = _render(sd, True, 1.0, repeats=1)
        ref2, _ = _render(other, True, 1.0, repeats=1)
        noise = _rmse(ref.rgb, ref2.rgb) / np.sqrt(2.0)
        frows = []
        for k in factors:
            f, t = _render(sd, True, k, repeats=1)
            added = _rmse(f.rgb, ref.rgb)
            frows.append([k, t, f.stats.get("volume_shadow_evals", 0), added, noise, added / noise])
        ftable = C.table(["shadow step factor", "CPU time (s)", "shadow evals", "RMSE added (vs factor 1)",
                          "sampling noise RMSE", "added / noise"], frows)
        srows = []
        for k in factors:
            f, t = _render(sd, True, 1.0, repeats=1, secondary_step=k)
            added = _rmse(f.rgb, ref.rgb)
            srows.append([k, t, _counts(f.stats)[1], added, noise, added / noise])
        stable = C.table(["secondary step factor", "CPU time (s)", "camera + secondary evals",
                          "RMSE added (vs factor 1)", "sampling noise RMSE", "added / noise"], srows)
        parts.append("\n".join(head + ["", "Shadow step factor (scene sampling; noise = RMSE between seeds / sqrt 2):",
                                        "", ftable, "", "Secondary step factor (rays below the first hit; shadow "
                                        "step 1; same noise):", "", stable]))
    return "\n\n".join(parts)
