"""Suite `calibration`: does progressive sampling's per-pixel error estimate say the error it makes?

``sampling.target_error`` promises the expected display error of a pixel (renderer/progressive.py).  For
every seed scene and three targets this suite renders the scene in progressive mode (its own threshold,
``max_spp`` 64) and compares each pixel's estimate (``film.error``) with its actual error, the worst
channel of ``|sRGB(pixel) - sRGB(reference)|`` against a uniform 256-spp reference (reference seed).
The figure of merit is the median over pixels of actual / estimated error (goal: within [0.67, 1.5] on
every scene and target), over the pixels whose estimate is at least ``FLOOR``: below a quarter of an
8-bit level the reference's own error and the 8-bit output dominate the actual error.  It is given for
all those pixels, for the one-sample pixels alone (the neighbourhood estimate) and for the refined ones
(the half-buffer estimate), beside the same for the baseline revision's estimator (a `git worktree` of
``--baseline``, rendered in its own process), with each render's mean samples and FLIP.
"""

from __future__ import annotations

import numpy as np

from bench import common as C

SCENES = ["classic", "demo", "dist1", "translucency", "object", "volume"]
TARGETS = (0.04, 0.02, 0.01)
FLOOR = 0.001  # estimates below this (a quarter of an 8-bit level) are not counted
MAX_SPP = 64
DEFAULT_BASELINE = "7dbde75"  # main before the half-buffer estimate (a sample variance with a neighbourhood prior)


def ratios(rgb: np.ndarray, err: np.ndarray, samples: np.ndarray, ref: np.ndarray) -> dict:
    """Return the median actual / estimated error over the counted pixels: all, one-sample, refined.

    rgb, ref : (h, w, 3) linear images; err : (h, w) estimates; samples : (h, w) samples per pixel.
    """
    actual = np.abs(C.to_srgb(rgb) - C.to_srgb(ref)).max(axis=-1)
    est = np.asarray(err, np.float64)
    counted = est >= FLOOR
    out = {"counted": float(counted.mean())}
    for key, sel in (("all", counted), ("one", counted & (samples == 1)), ("refined", counted & (samples > 1))):
        out[key] = float(np.median(actual[sel] / est[sel])) if sel.any() else float("nan")
    out["median_err"] = float(np.median(est[counted])) if counted.any() else float("nan")
    out["median_actual"] = float(np.median(actual[counted])) if counted.any() else float("nan")
    return out


def baseline_films(args, docs: list[tuple[str, C.SceneDoc]]) -> tuple[str, dict]:
    """Render `docs` [(key, scene)] with the baseline revision in one process; return (label, {key: npz})."""
    from bench import suite_speed as SS

    tree, sha = SS.baseline_tree(getattr(args, "baseline", None) or DEFAULT_BASELINE)
    rev = SS.Rev("base", tree, f"baseline {sha}")
    tasks = []
    for key, sd in docs:
        path = C.OUT / f"calibration-base-{key}.npz"
        tasks.append({"kind": "time", "label": key, "name": sd.name, "doc": sd.doc, "base_dir": str(sd.base_dir),
                      "repeats": 1, "save": str(path)})
    out = {}
    for (key, _), res in zip(docs, SS.run_worker(rev, tasks)):
        if "error" not in res:
            out[key] = dict(np.load(C.OUT / f"calibration-base-{key}.npz"))
    return sha, out


def run(args) -> str:
    width = 160 if args.quick else 512
    ref_spp = 64 if args.quick else 256
    C.warm()
    names = SCENES[:3] if args.quick else SCENES
    rows, docs, cur = [], [], {}
    for name in names:
        sd = C.demo_scene(name)
        if sd is None:
            continue
        sd = sd.scaled(width)
        ref, _ = C.reference(C.reference_doc(sd), ref_spp, workers=args.workers)
        for t in TARGETS:
            v = sd.progressive(t, MAX_SPP)
            C.log(f"  calibration: {name} target {t}")
            C.render_film(v.scaled(32))
            film, secs = C.render_film(v)
            cur[name, t] = (film, secs, ref)
            docs.append((f"{name}-{t}", v))
    base_label, base = baseline_films(args, docs)
    worst = [float("inf"), 0.0]
    for (name, t), (film, secs, ref) in cur.items():
        r = ratios(film.rgb, film.error, film.samples, ref)
        worst = [min(worst[0], r["all"]), max(worst[1], r["all"])]
        b = base.get(f"{name}-{t}")
        rb = ratios(b["rgb"], b["error"], b["samples"], ref) if b is not None else None
        flip = C.flip_ldr(C.to_srgb(ref), C.to_srgb(film.rgb))
        bflip = C.flip_ldr(C.to_srgb(ref), C.to_srgb(b["rgb"])) if b is not None else float("nan")
        rows.append([name, t, r["all"], r["one"], r["refined"], r["counted"], r["median_err"], r["median_actual"],
                     float(film.samples.mean()), flip, secs,
                     rb["all"] if rb else float("nan"), rb["median_err"] if rb else float("nan"),
                     rb["median_actual"] if rb else float("nan"),
                     float(b["samples"].mean()) if b is not None else float("nan"), bflip])
    ok = sum(0.67 <= r[2] <= 1.5 for r in rows)
    md = [f"### Actual / estimated per-pixel error ({width} px wide, references uniform {ref_spp} spp)", "",
          "bench/suite_calibration.py: progressive mode at each target (`max_spp` 64, the scene's own threshold); the "
          "median over pixels with an estimate of at least "
          f"{FLOOR} of (actual display error, worst channel) / (`film.error`); `one` and `refined` split it by the "
          "pixels that kept one sample and those that took more; `counted` is the share of pixels with an estimate "
          f"above the floor. The `baseline` columns are revision {base_label}'s estimator on the same scenes, rendered "
          "in its own process (its estimate was the standard error of the displayed samples, regularised by the "
          "neighbourhood's first-pass variance). Time is one warm render, 1 worker.", "",
          C.table(["scene", "target", "ratio", "one", "refined", "counted", "median estimate", "median actual",
                   "spp", "FLIP", "time (s)", "baseline ratio", "baseline median estimate", "baseline median actual",
                   "baseline spp", "baseline FLIP"], rows), "",
          f"Within [0.67, 1.5]: **{ok} of {len(rows)}** (scene, target) pairs; ratios {C.fmt(worst[0])} to "
          f"{C.fmt(worst[1])}."]
    return "\n".join(md)
