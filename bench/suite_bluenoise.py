"""Blue-noise film samples against independent ones: FLIP at equal samples, per seed scene.

``sampling.film_noise`` (renderer/bluenoise.py) shifts each pixel's Sobol film sequence so its first
sample follows a blue-noise mask.  The mean error does not change; its spectrum does, and FLIP, whose
contrast-sensitivity filter attenuates the highest spatial frequencies, scores the blue error lower.
This suite renders every seed scene with ``film_noise`` "white" and "blue" side by side, at uniform
1, 2 and 4 spp and in progressive mode (the one-sample first pass alone, ``target_error`` 1, and
``target_error`` 0.04), each with several sampling seeds, and reports the mean FLIP and RMSE of each
against the scene's converged reference.  Two scenes are also rendered with a thin lens, whose lens
samples take the mask too (uniform 1 and 2 spp).  The ratios are what ``film_noise: "auto"`` was chosen from.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from bench import common as C

SCENES = ["classic", "demo", "dist1", "translucency", "object", "volume"]
DOF_SCENES = ["classic", "demo"]  # also rendered with a thin lens (DOF_APERTURE): the lens samples take the mask too
DOF_APERTURE = 0.12
SEEDS = [11, 12, 13]


def settings(quick: bool) -> list[tuple[str, Callable[[C.SceneDoc], C.SceneDoc]]]:
    """Return [(label, SceneDoc -> SceneDoc)] of the sampling settings compared."""
    out = [(f"uniform {n} spp", lambda s, n=n: s.uniform(n)) for n in ((1, 2) if quick else (1, 2, 4))]
    out.append(("progressive first pass", lambda s: s.progressive(1.0)))
    if not quick:
        out.append(("progressive e=0.04", lambda s: s.progressive(0.04)))
    return out


def measure(sd: C.SceneDoc, make, ref: np.ndarray, seeds: list[int]) -> dict[str, tuple[float, float, float]]:
    """Return {film_noise: (mean FLIP, mean RMSE, mean spp)} over `seeds` for the setting `make` builds."""
    out = {}
    for noise in ("white", "blue"):
        flips, rmses, spps = [], [], []
        for seed in seeds:
            film, _ = C.render_film(make(sd.variant(name=sd.name, sampling={"film_noise": noise, "seed": seed})))
            m = C.metrics(ref, film.rgb)
            flips.append(m["flip"])
            rmses.append(m["rmse"])
            spps.append(float(film.samples.mean()))
        out[noise] = (float(np.mean(flips)), float(np.mean(rmses)), float(np.mean(spps)))
    return out


def run(args) -> str:
    width = 160 if args.quick else 512
    seeds = SEEDS[:2] if args.quick else SEEDS
    rows = []
    height = None
    for name, sd, ref in C.scenes_with_references(SCENES[:3] if args.quick else SCENES, args.quick, args.workers):
        height = sd.doc["image"]["height"]
        for label, make in settings(args.quick):
            C.log(f"  bluenoise: {name} {label}")
            r = measure(sd, make, ref, seeds)
            (fw, ew, nw), (fb, eb, nb) = r["white"], r["blue"]
            rows.append([name, label, nw, nb, fw, fb, fb / fw, ew, eb, eb / ew])
    dof_names = DOF_SCENES[:1] if args.quick else DOF_SCENES
    for name, sd, ref in C.scenes_with_references(dof_names, args.quick, args.workers, dof_aperture=DOF_APERTURE):
        for label, make in settings(args.quick)[:2]:
            C.log(f"  bluenoise: {name} with depth of field, {label}")
            r = measure(sd, make, ref, seeds)
            (fw, ew, nw), (fb, eb, nb) = r["white"], r["blue"]
            rows.append([f"{name} + depth of field", "dof " + label, nw, nb, fw, fb, fb / fw, ew, eb, eb / ew])
    by_setting: dict[str, list[float]] = {}
    for r in rows:
        by_setting.setdefault(r[1], []).append(r[6])
    summary = [[k, float(np.exp(np.mean(np.log(v)))), min(v), max(v)] for k, v in by_setting.items()]
    md = [f"### `film_noise` white vs blue ({width}x{height}, mean of {len(seeds)} seeds, references uniform "
          f"{32 if args.quick else 128} spp)", "",
          "bench/suite_bluenoise.py: every row renders the scene with each pixel's film (and lens) samples "
          "independent (`white`) and shifted to a blue-noise mask (`blue`, renderer/bluenoise.py), the same seeds for "
          f"both; the `+ depth of field` rows give the scene's camera an aperture of {DOF_APERTURE}.", "",
          C.table(["scene", "setting", "spp white", "spp blue", "FLIP white", "FLIP blue", "blue / white", "RMSE white",
                   "RMSE blue", "blue / white"], rows), "",
          "Geometric mean of FLIP blue / white per setting, with the range over the scenes:", "",
          C.table(["setting", "geometric mean", "lowest", "highest"], summary)]
    return "\n".join(md)
