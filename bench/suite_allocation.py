"""How much can any sample allocation save?  An oracle bound per seed scene.

Adaptive and progressive sampling only move samples between pixels: they cannot make one sample
less noisy.  This suite measures, for every seed scene, each pixel's noise σ (the standard
deviation of one sample's displayed value, worst channel) from ``N_SIGMA`` independent samples
per pixel, and asks an oracle that
knows every σ exactly and pays nothing to learn it: what is the fewest samples, spread as
``n_i = max(1, c σ_i^a)`` over the pixels, whose expected error equals uniform 16 spp's?

The error of a pixel with n samples is ``σ / √n``.  Two image errors are bounded:

* ``q = 2``: mean squared error.  The optimum is ``n ∝ σ`` (Lagrange), and the saving is
  ``mean(σ)² / mean(σ²)`` where no pixel is held at its one-sample floor.
* ``q = 0.7``: ``mean((σ / √n)^0.7)``.  FLIP compresses its colour difference with the power 0.7
  (Andersson et al. 2020, "FLIP: A Difference Evaluator for Alternating Images"), so small errors
  weigh more than in the MSE and the optimum flattens to about ``n ∝ √σ``.  This is a stand-in for
  FLIP's pointwise part, not FLIP (which also filters spatially and weighs edges).

The bound is optimistic on every count: real samples cost more in the noisy pixels (glass, glossy
and soft-shadowed pixels trace deeper trees), an estimate from a few samples misplaces samples,
counts need not be whole or powers of two here, and uniform Sobol sampling converges faster than
``1 / n`` in MSE where the integrand is smooth, which it does not credit.  So where the oracle
cannot reach half of uniform 16's time (the `sampling` suite's target (a)), no allocation rule
can; only a better estimator per sample or denoising can.  ``a = 2`` is the equal-error rule (every pixel's σ / √n below one
target), the renderer's ``target_error`` rule: the table gives its oracle ratio too.
"""

from __future__ import annotations

import numpy as np

from bench import common as C

SCENES = ["classic", "demo", "dist1", "translucency", "object", "volume"]
N_SIGMA = 32  # samples per pixel the noise map is estimated from
UNIFORM_SPP = 16  # the allocation must match this uniform rate's expected error
TARGET_A = 1 / 2  # the sampling suite's target (a): uniform 16's FLIP in at most this share of its time
EXPONENTS = np.round(np.linspace(0.0, 2.0, 41), 2)  # the allocation exponents a the oracle chooses from


def noise_map(sd: C.SceneDoc, workers: int, spp: int = N_SIGMA) -> np.ndarray:
    """Return (h, w) float64 σ per pixel: one sample's standard deviation of the displayed colour, worst channel.

    From `spp` one-sample renders with independent samples (``sequence`` random, a sampling seed each): a
    pixel's own samples form one stratified sequence, whose spread is not one sample's."""
    seed = int(sd.doc.get("sampling", {}).get("seed", 0))
    ys = []
    for k in range(spp):
        v = sd.variant(sampling={"mode": "uniform", "spp": 1, "sequence": "random", "seed": seed + 7919 * (k + 1)})
        film, _ = C.render_film(v, workers=workers)
        ys.append(C.to_srgb(film.rgb))
    return np.stack(ys).std(axis=0, ddof=1).max(axis=-1)


def ratio_for(sigma: np.ndarray, a: float, q: float, spp: int = UNIFORM_SPP) -> float:
    """Return the mean samples per pixel ``n = max(1, c σ^a)`` needs for uniform `spp`'s error, divided by `spp`.

    The image error ``mean((σ / √n)^q)`` falls as c grows; c is found by bisection, each step in
    O(log P) from prefix sums over the pixels sorted by σ (those with ``c σ^a <= 1`` take one sample).
    """
    sig = np.sort(np.asarray(sigma, np.float64).ravel())
    P = len(sig)
    target = float(np.mean(sig ** q)) * spp ** (-q / 2)
    if a == 0.0:  # every pixel alike: uniform
        return 1.0
    s = sig ** a
    lead = np.concatenate([[0.0], np.cumsum(sig ** q)])  # the one-sample pixels' error
    with np.errstate(divide="ignore", invalid="ignore"):
        term = np.where(sig > 0, sig ** q * s ** (-q / 2), 0.0)
    tail = np.concatenate([[0.0], np.cumsum(term)])
    mass = np.concatenate([[0.0], np.cumsum(s)])

    def at(c: float) -> tuple[float, float]:
        # returns (image error, mean samples) of the allocation with constant c
        k = int(np.searchsorted(s, 1.0 / c, side="right"))
        err = (lead[k] + c ** (-q / 2) * (tail[P] - tail[k])) / P
        return err, (k + c * (mass[P] - mass[k])) / P

    lo, hi = 1e-12, 1e12
    for _ in range(200):
        mid = np.sqrt(lo * hi)
        if at(mid)[0] <= target:
            hi = mid
        else:
            lo = mid
    return at(hi)[1] / spp


def oracle(sigma: np.ndarray, q: float) -> tuple[float, float]:
    """Return (best time ratio to uniform's error, its exponent a) over EXPONENTS."""
    ratios = [ratio_for(sigma, a, q) for a in EXPONENTS]
    i = int(np.argmin(ratios))
    return ratios[i], float(EXPONENTS[i])


def plot(path, names: list[str], bars: dict[str, list[float]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.0), dpi=80)
    x = np.arange(len(names))
    w = 0.8 / len(bars)
    for k, (label, ys) in enumerate(bars.items()):
        ax.bar(x + (k - (len(bars) - 1) / 2) * w, ys, w, label=label)
    ax.axhline(TARGET_A, color="k", ls="--", lw=1, label="target (a): 1/2")
    ax.axhline(1.0, color="grey", lw=0.8)
    ax.set_xticks(x, names, fontsize=8)
    ax.set_ylabel(f"samples for uniform {UNIFORM_SPP}'s error\n÷ uniform's (oracle)", fontsize=8)
    ax.set_yscale("log")
    ax.legend(fontsize=6, ncol=2)
    ax.grid(True, axis="y", which="both", alpha=0.25)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def run(args) -> str:
    width = 160 if args.quick else 512
    rows, bars = [], {"MSE, oracle": [], "MSE, equal-error rule": [], "q=0.7, oracle": [], "q=0.7, equal-error rule": []}
    names = []
    for name in SCENES:
        sd = C.demo_scene(name)
        if sd is None:
            continue
        sd = sd.scaled(width)
        height = sd.doc["image"]["height"]
        C.log(f"  allocation: {name} noise map, {N_SIGMA} spp")
        sigma = noise_map(sd, args.workers).ravel()
        mse, mse_a = oracle(sigma, 2.0)
        soft, soft_a = oracle(sigma, 0.7)
        mse_eq, soft_eq = ratio_for(sigma, 2.0, 2.0), ratio_for(sigma, 2.0, 0.7)
        quiet = float(np.mean(sigma < 1 / 255))
        names.append(name)
        for k, v in zip(bars, (mse, mse_eq, soft, soft_eq)):
            bars[k].append(v)
        rows.append([name, quiet, float(np.median(sigma)), mse, mse_a, mse_eq, soft, soft_a, soft_eq])
    path = C.OUT / "allocation.png"
    C.OUT.mkdir(parents=True, exist_ok=True)
    plot(path, names, bars)
    if not args.quick:  # the committed figure is the full run's
        C.publish_figure(path, "allocation.png")
    reach = [r[0] for r in rows if r[3] <= TARGET_A]
    md = [f"### Oracle allocation bound ({width}x{height}, σ from {N_SIGMA} spp, uniform {UNIFORM_SPP} spp's error)", "",
          "Mean samples per pixel the best allocation `n ∝ σ^a` needs to match uniform "
          f"{UNIFORM_SPP} spp's expected error, divided by {UNIFORM_SPP}: an oracle that knows each pixel's noise "
          "σ and pays nothing to learn it (bench/suite_allocation.py explains the bound and why it is optimistic). "
          "`q = 2` is the mean squared error; `q = 0.7` weighs errors as FLIP's colour term compresses them. "
          "The equal-error rule (`a = 2`) is the renderer's `target_error` rule.", "",
          C.table(["scene", "pixels with σ < 1/255", "median σ", "MSE: oracle", "its a", "MSE: equal-error rule",
                   "q=0.7: oracle", "its a", "q=0.7: equal-error rule"], rows), "",
          f"The oracle reaches half of uniform {UNIFORM_SPP}'s samples in MSE on "
          f"{', '.join(reach) if reach else 'no scene'}; under the FLIP-like weighting on "
          f"{', '.join(r[0] for r in rows if r[6] <= TARGET_A) or 'no scene'}. Where it does not, no rule that only "
          "moves samples between pixels can meet the `sampling` suite's target (a) (half of uniform 16's time to "
          "its FLIP); and the equal-error rule spends more samples than uniform under the FLIP-like weighting "
          f"wherever its column exceeds 1 ({sum(r[8] > 1 for r in rows)} of {len(rows)} scenes).", "",
          "![allocation bound](out/allocation.png)"]
    return "\n".join(md)
