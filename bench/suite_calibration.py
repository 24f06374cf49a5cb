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

The same is measured for adaptive films (the quadrant scheme, renderer/adaptive.py) at each seed scene's classic
settings (what ``tessera demo`` renders: renderer.cli.demo_document) and with no refinement (``max_depth`` 0, four
samples a pixel): their estimate (renderer.progressive.quadrant_errors, kept when AOVs are asked for) is the diagonal
half-buffer of each leaf group, at ``QUAD_SCALE``.  Its cost is the CPU seconds (``time.process_time``) of the
sampler over the whole image with and without the half-buffer's sums, alternated, best of ``TIME_REPEATS``:
without them it is the code main ran (renderer/tilerender.py's adaptive branch), so the difference is what the
estimate adds to a render.
"""

from __future__ import annotations

import time

import numpy as np

from bench import common as C

SCENES = ["classic", "demo", "dist1", "translucency", "object", "volume"]
TARGETS = (0.04, 0.02, 0.01)
FLOOR = 0.001  # estimates below this (a quarter of an 8-bit level) are not counted
MAX_SPP = 64
DEFAULT_BASELINE = "7dbde75"  # main before the half-buffer estimate (a sample variance with a neighbourhood prior)
TIME_REPEATS = 3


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


def classic_adaptive(sd: C.SceneDoc) -> C.SceneDoc:
    """Return the scene with the sampling ``tessera demo`` renders it with (the quadrant scheme, two levels, the
    scene's classic threshold)."""
    from renderer.cli import demo_document

    return C.SceneDoc(demo_document(sd.name, sd.doc), sd.base_dir, sd.name)


def estimate_cost(sd: C.SceneDoc) -> tuple[float, float]:
    """Return (CPU seconds of the adaptive sampler over every pixel of `sd` with first-hit AOVs and without the
    estimate's sums, the same with them and the estimate made of them): best of TIME_REPEATS, alternated."""
    from renderer.adaptive import sample_adaptive
    from renderer.progressive import quadrant_errors
    from renderer.compile import get_compiled

    from renderer.render import plan_batches
    from renderer.tiles import split_tiles

    cs = get_compiled(sd.parsed(), sd.resolver())
    batches = []  # the pixels of each of the batches a render traces as one wavefront
    for batch in plan_batches(cs, split_tiles(cs.width, cs.height)):
        grids = [np.mgrid[t.y0:t.y1, t.x0:t.x1] for t in batch]
        batches.append((np.concatenate([g[1].reshape(-1) for g in grids]).astype(np.int64),
                        np.concatenate([g[0].reshape(-1) for g in grids]).astype(np.int64)))
    best = [float("inf"), float("inf")]
    for _ in range(TIME_REPEATS):
        for k in (0, 1):
            t0 = time.process_time()
            for xs, ys in batches:
                half = np.zeros((len(xs), 3)) if k else None
                rgb, *_ = sample_adaptive(cs, xs, ys, aov={}, half=half)
                if k:
                    quadrant_errors(rgb, half)
            best[k] = min(best[k], time.process_time() - t0)
    return best[0], best[1]


def adaptive_rows(names: list[str], width: int, ref_spp: int, workers: int) -> list[list]:
    """Return the adaptive table's rows: per scene, its classic settings and ``max_depth`` 0, each film's ratios
    (:func:`ratios`), mean samples and FLIP, and at the classic settings the estimate's CPU cost."""
    rows = []
    for name in names:
        sd = C.demo_scene(name)
        if sd is None:
            continue
        sd = sd.scaled(width)
        ref, _ = C.reference(C.reference_doc(sd), ref_spp, workers=workers)
        classic = classic_adaptive(sd)
        s = classic.doc["sampling"]
        for label, v in (("classic", classic), ("max_depth 0", classic.variant(sampling={"max_depth": 0}))):
            C.log(f"  calibration: {name} adaptive {label}")
            C.render_film(v.scaled(32), aovs=True)
            film, secs = C.render_film(v, aovs=True)
            r = ratios(film.rgb, film.error, film.samples, ref)
            cost = estimate_cost(v) if label == "classic" else (float("nan"), float("nan"))
            thr = s.get("threshold", "default")
            rows.append([name, f"{label} ({thr}, depth {v.doc['sampling']['max_depth']})", r["all"], r["counted"],
                         r["median_err"], r["median_actual"], float(film.samples.mean()),
                         C.flip_ldr(C.to_srgb(ref), C.to_srgb(film.rgb)), cost[0], cost[1],
                         100.0 * (cost[1] / cost[0] - 1.0)])
    return rows


def adaptive_section(rows: list[list]) -> list[str]:
    from renderer.progressive import QUAD_SCALE

    classic = [r for r in rows if r[1].startswith("classic")]
    ok = sum(0.67 <= r[2] <= 1.5 for r in classic)
    lo, hi = min(r[2] for r in classic), max(r[2] for r in classic)
    over = [r[10] for r in classic if np.isfinite(r[10])]
    return [
        "### Adaptive films: actual / estimated per-pixel error", "",
        "The quadrant scheme (renderer/adaptive.py) at each scene's classic settings (`tessera demo`'s: threshold, "
        "`max_depth` 2) and at `max_depth` 0 (four samples a pixel), rendered with AOVs, which is when the film keeps "
        "its estimate (renderer.progressive.quadrant_errors: each leaf group's mean against its diagonal pair's, "
        f"`QUAD_SCALE` = {QUAD_SCALE:g}); the same ratio, floor and references as above. CPU: the sampler over the "
        "whole image (`time.process_time`, best of "
        f"{TIME_REPEATS}, alternated) without the estimate's sums (main's code) and with them and the estimate.", "",
        C.table(["scene", "settings (threshold, depth)", "ratio", "counted", "median estimate", "median actual",
                 "spp", "FLIP", "CPU without (s)", "CPU with (s)", "overhead (%)"], rows), "",
        f"Classic settings within [0.67, 1.5]: **{ok} of {len(classic)}** scenes; ratios {C.fmt(lo)} to {C.fmt(hi)}; "
        f"the estimate's CPU overhead {C.fmt(min(over), 2)}% to {C.fmt(max(over), 2)}%." if over else ""]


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
    arows = adaptive_rows(names, width, ref_spp, args.workers)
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
          f"{C.fmt(worst[1])}.", ""] + adaptive_section(arows)
    return "\n".join(md)
