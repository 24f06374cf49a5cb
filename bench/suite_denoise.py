"""What denoising does to the error, per seed scene and sample count, and what a noise guard changes.

The ``sampling`` suite found that Open Image Denoise (renderer/denoise.py) raises the FLIP of most seed
scenes at equal samples instead of lowering it.  This suite measures that directly, at a few sample
counts, and tries one remedy: a guard that keeps the denoiser's change only where it is within the
pixel's own noise.

Each image is the mean of two half-buffers rendered with different sampling seeds (Cycles's
two-buffer estimate), with their first-hit albedo and normal AOVs.  Their difference gives the
variance of each pixel's mean without any model of the integrand: with ``c = (A + B) / 2``,
``E[((A - B) / 2)^2] = Var(c)``.  The guard blends ``c + w (denoised - c)`` with the Wiener-like
weight ``w = k v / (k v + d^2)``, ``v`` the variance and ``d^2`` the squared change the denoiser
made (both averaged over 3x3 pixels, the weight over the channels): a change the noise explains
is taken, one far beyond it (texture detail the denoiser smoothed away, structure it invented) is
not.  It needs no information the renderer does not already have at 2 spp or more.

Each half-buffer is uniform Sobol, so their mean is not the Sobol image at the full count (the
halves are not stratified against each other); the "one buffer" column gives that image's FLIP.
"""

from __future__ import annotations

import numpy as np

from bench import common as C

SCENES = ["classic", "demo", "dist1", "translucency", "object", "volume"]
SPPS = [2, 4, 16]
GUARD_K = 1.0  # the guard's weight on the noise variance (w = k v / (k v + d^2))
SEED_B = 7919  # the second half-buffer's sampling seed is the scene's plus this


def box3(x: np.ndarray) -> np.ndarray:
    """Return the 3x3 box mean of (h, w[, c]) `x` with edge pixels repeated."""
    p = np.pad(x, ((1, 1), (1, 1)) + ((0, 0),) * (x.ndim - 2), mode="edge")
    h, w = x.shape[:2]
    return sum(p[i:i + h, j:j + w] for i in range(3) for j in range(3)) / 9.0


def guarded(raw: np.ndarray, denoised: np.ndarray, variance: np.ndarray, k: float = GUARD_K) -> np.ndarray:
    """Return (h, w, 3) `raw` moved toward `denoised` by w = k v / (k v + d^2) per pixel (module docstring).

    Parameters
    ----------
    raw, denoised : (h, w, 3) float linear radiance
    variance : (h, w, 3) float variance of each pixel's mean in `raw` (>= 0)
    """
    v = box3(np.asarray(variance, np.float64))
    d2 = box3((np.asarray(denoised, np.float64) - raw) ** 2)
    w = np.divide(k * v, k * v + d2, out=np.ones_like(v), where=(k * v + d2) > 0).mean(axis=-1, keepdims=True)
    return raw + w * (denoised - raw)


def _halves(sd: C.SceneDoc, spp: int, workers: int):
    # the two half-buffers' films (uniform spp / 2 each, seeds s and s + SEED_B, with AOVs)
    seed = int(sd.doc.get("sampling", {}).get("seed", 0))
    a, _ = C.render_film(sd.uniform(spp // 2), workers=workers, aovs=True)
    b, _ = C.render_film(sd.variant(name=sd.name, sampling={"seed": seed + SEED_B}).uniform(spp // 2),
                         workers=workers, aovs=True)
    return a, b


def measure(sd: C.SceneDoc, spp: int, ref: np.ndarray, workers: int) -> list:
    """Return [FLIP one buffer, FLIP two-buffer mean, FLIP denoised, FLIP guarded, guard weight mean]."""
    from renderer.denoise import denoise

    one, _ = C.render_film(sd.uniform(spp), workers=workers)
    a, b = _halves(sd, spp, workers)
    raw = 0.5 * (a.rgb.astype(np.float64) + b.rgb)
    albedo = 0.5 * (a.aovs["albedo"] + b.aovs["albedo"])
    normal = 0.5 * (a.aovs["N"] + b.aovs["N"])
    dn = denoise(raw, albedo, normal).astype(np.float64)
    var = ((a.rgb.astype(np.float64) - b.rgb) / 2) ** 2
    out = guarded(raw, dn, var)
    moved = np.abs(dn - raw).sum()
    share = float(np.abs(out - raw).sum() / moved) if moved > 0 else 1.0
    return [C.metrics(ref, one.rgb)["flip"], C.metrics(ref, raw)["flip"], C.metrics(ref, dn)["flip"],
            C.metrics(ref, out)["flip"], share]


def run(args) -> str:
    from renderer.denoise import available

    if not available():
        return "Open Image Denoise (`pyoidn`) is not installed here: nothing measured."
    width = 160 if args.quick else 512
    spps = [2, 4] if args.quick else SPPS
    rows = []
    height = None
    for name, sd, ref in C.scenes_with_references(SCENES[:2] if args.quick else SCENES, args.quick, args.workers):
        height = sd.doc["image"]["height"]
        for spp in spps:
            C.log(f"  denoise: {name} {spp} spp")
            rows.append([name, spp] + measure(sd, spp, ref, args.workers))
    better = sum(r[4] < r[3] for r in rows)
    guard_ok = sum(r[5] <= min(r[3], r[4]) * 1.05 for r in rows)
    md = [f"### FLIP raw, denoised and guarded ({width}x{height}, references uniform {32 if args.quick else 128} spp)", "",
          "bench/suite_denoise.py: each image is the mean of two half-buffers with different seeds; `denoised` is "
          "renderer/denoise.py (Open Image Denoise, albedo and normal guides) on that mean; `guarded` keeps the "
          f"denoiser's change only where the two buffers' noise explains it (k = {GUARD_K}). `one buffer` is the "
          "ordinary uniform Sobol image at the same count. The last column is the share of the denoiser's change "
          "(sum of |change|) the guard keeps.", "",
          C.table(["scene", "spp", "FLIP one buffer", "FLIP two buffers", "FLIP denoised", "FLIP guarded",
                   "change kept"], rows), "",
          f"Denoising lowered the two-buffer image's FLIP in {better} of {len(rows)} cases; the guarded image was "
          f"within 5% of the better of raw and denoised (or below both) in {guard_ok} of {len(rows)}."]
    return "\n".join(md)
