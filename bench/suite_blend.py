"""Suite `blend`: what denoising does to the seed scenes' renders, with and without the per-pixel blend and with
and without prefiltered guides.

renderer/denoise.py blends the raw and the denoised image per pixel by the film's error estimate against the
denoiser's floor (``w = e^2 / (e^2 + f^2)``, f = renderer.denoise.denoiser_floor: FLOOR where the guides and the
denoised image are flat, raised by EDGE times the guides' local contrast and by IMAGE times the denoised image's),
so that a pixel already below the denoiser's own error floor stays raw, and can prefilter the albedo and normal guides (each denoised by an RT filter of its own) and denoise
the colour with ``cleanAux`` (renderer.denoise.prefilter).  For each seed scene at ``WIDTH`` pixels wide:
uniform renders at ``SPPS``, progressive renders at ``TARGETS`` (``max_spp`` 64) and adaptive renders (the quadrant
scheme) at the scene's classic settings (``tessera demo``'s: renderer.cli.demo_document) and at ``max_depth`` 0 (four
samples a pixel, no refinement), one render each with AOVs, compared with a uniform ``REF_SPP``-spp reference (bench/common.reference, cached in bench/cache/).
Each render is denoised twice, with the guides as rendered and prefiltered; the final image is what
renderer.denoise.denoise_film makes of it (blended by the film's estimate, renderer.denoise.film_error: the
half-buffer one of progressive films and of uniform films of 2 spp or more, the diagonal half-buffer of adaptive
films (renderer.progressive.quadrant_errors), the neighbourhood one at 1 spp),
and every film is also blended at other floors (FLOOR / 2, 2 FLOOR, FLOOR without the edge term, without the
image term, and the floor before the image term: ``PREVIOUS``, FLOOR 0.056 and EDGE 1 without it) to see where the
bound holds and whether clean guides move the floor.  All variants reuse one render, so the comparison is of
images, not of times.
"""

from __future__ import annotations

import numpy as np

from bench import common as C
from bench.suite_calibration import classic_adaptive

SEEDS = ["classic", "demo", "dist1", "translucency", "object", "volume"]
WIDTH, REF_SPP = 256, 64
SPPS = (1, 2, 4, 16)
TARGETS = (0.005, 0.02, 0.05)
QUICK_WIDTH, QUICK_REF_SPP, QUICK_SPPS, QUICK_TARGETS = 96, 16, (2,), (0.02,)
GUIDES = (("as rendered", False), ("prefiltered", True))
PREVIOUS = (0.056, 1.0, 0.0)  # (floor, edge, image) of the blend before the image term, blended beside it


def plot(rows: list[dict], path):
    """Write the final image's FLIP relative to raw per image, one series per guide variant; return the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(11, 4.2))
    x = np.arange(len(rows))
    width = 0.8 / len(GUIDES)
    for k, (label, _) in enumerate(GUIDES):
        ax.bar(x + (k - (len(GUIDES) - 1) / 2) * width, [r["out"][label]["flip"] / r["raw"]["flip"] for r in rows],
               width, label=f"guides {label}")
    ax.axhline(1.0, color="k", lw=0.8)
    ax.axhline(1.01, color="k", lw=0.6, ls=":")
    ax.axhline(0.8, color="k", lw=0.6, ls="--")
    short = [r["image"].replace("uniform ", "u").replace("progressive ", "p").replace("adaptive classic", "a")
             .replace("adaptive depth 0", "a0") for r in rows]
    ax.set_xticks(x, [f"{r['scene']} {s}" for r, s in zip(rows, short)], fontsize=6, rotation=90)
    ax.set_ylabel("final FLIP / raw FLIP", fontsize=8)
    ax.set_title("u<spp>: uniform, p<target_error>: progressive, a / a0: adaptive at its classic settings / max_depth 0; "
                 "final image (the blend at FLOOR, EDGE)", fontsize=8)
    ax.legend(fontsize=7, ncol=len(GUIDES), frameon=False)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def measure(film, ref: np.ndarray, floors: list[tuple[float, float, float]]) -> dict:
    """Return the metrics (FLIP, relMSE) of one film's raw image and, per guide variant, of its plain denoised
    image, the final image (denoise_film's) and, with an error estimate, its blends' FLIP at `floors` ((floor, edge,
    image) of renderer.denoise.denoiser_floor) and the metrics of its blend at ``PREVIOUS``."""
    from renderer import denoise as DN

    out = {"raw": C.metrics(ref, film.rgb), "den": {}, "out": {}, "blend": {}, "prev": {}}
    error = DN.film_error(film)
    for label, pre in GUIDES:
        den = DN.denoise(film.rgb, film.aovs["albedo"], film.aovs["N"], prefiltered=pre)
        out["den"][label] = C.metrics(ref, den)
        out["out"][label] = C.metrics(ref, DN.denoise_film(film, prefiltered=pre))
        if error is not None:
            def floor(f, e, i):
                return DN.denoiser_floor(film.aovs["albedo"], film.aovs["N"], den, f, e, i)

            out["blend"][label] = [C.metrics(ref, DN.blend(film.rgb, den, error, floor(*fl)))["flip"] for fl in floors]
            out["prev"][label] = C.metrics(ref, DN.blend(film.rgb, den, error, floor(*PREVIOUS)))
    return out


def scene_rows(name: str, width: int, ref_spp: int, spps, targets, floors, workers: int,
               adaptive: bool = True) -> list[dict]:
    """One row per image of seed scene `name` (none if it is missing): uniform at `spps`, progressive at `targets`
    and (with `adaptive`) the two adaptive films, each measured by `measure`."""
    base = C.demo_scene(name)
    if base is None:
        return []
    sd = base.scaled(width)
    ref, _ = C.reference(C.reference_doc(sd), ref_spp, workers=workers)
    images = [(f"uniform {n}", sd.uniform(n)) for n in spps] + [(f"progressive {e:g}", sd.progressive(e, 64))
                                                               for e in targets]
    if adaptive:
        classic = classic_adaptive(sd)
        images += [("adaptive classic", classic), ("adaptive depth 0", classic.variant(sampling={"max_depth": 0}))]
    rows = []
    for image, doc in images:
        C.log(f"  blend: {name} {image}")
        film, _ = C.render_film(doc, aovs=True)
        rows.append({"scene": name, "image": image, "spp": float(film.samples.mean()),
                     "progressive": image.startswith("progressive"), "adaptive": image.startswith("adaptive"),
                     **measure(film, ref, floors)})
    return rows


def main(argv: list[str] | None = None) -> int:
    """`python -m bench.suite_blend [SCENE ...] [--spp N ...]`: the final / raw FLIP of the chosen seed scenes'
    uniform renders (default 1 2 4 spp, the full run's width and references), printed and not written to
    bench/RESULTS.md: a minute or two a scene where the whole suite takes over ten."""
    import argparse

    from renderer import denoise as DN

    ap = argparse.ArgumentParser(prog="python -m bench.suite_blend", description=main.__doc__)
    ap.add_argument("scenes", nargs="*", default=["translucency"], help="seed scenes (default: translucency)")
    ap.add_argument("--spp", type=int, nargs="+", default=[1, 2, 4], help="uniform samples per pixel")
    ap.add_argument("--workers", type=int, default=2, help="processes for the references")
    args = ap.parse_args(argv)
    if not DN.available():
        print("Open Image Denoise (`pyoidn`) is not installed.")
        return 1
    C.warm()
    cur = (DN.FLOOR, DN.EDGE, DN.IMAGE)
    rows = []
    for name in args.scenes:
        rows += scene_rows(name, WIDTH, REF_SPP, args.spp, (), [cur], args.workers, adaptive=False)
    names = [g for g, _ in GUIDES]
    print(C.table(["scene", "image", "FLIP raw"] + [f"denoised ({g}) / raw" for g in names]
                  + [f"final ({g}) / raw" for g in names],
                  [[r["scene"], r["image"], r["raw"]["flip"]] + [r["den"][g]["flip"] / r["raw"]["flip"] for g in names]
                   + [r["out"][g]["flip"] / r["raw"]["flip"] for g in names] for r in rows], "llrrrrr"))
    return 0


def run(args) -> str:
    from renderer import denoise as DN

    if not DN.available():
        msg = "Open Image Denoise (`pyoidn`) is not installed: suite `blend` skipped."
        print(msg)
        return msg
    quick = args.quick
    width, ref_spp, spps, targets = ((QUICK_WIDTH, QUICK_REF_SPP, QUICK_SPPS, QUICK_TARGETS) if quick
                                     else (WIDTH, REF_SPP, SPPS, TARGETS))
    cur = (DN.FLOOR, DN.EDGE, DN.IMAGE)
    floors = [(DN.FLOOR / 2, DN.EDGE, DN.IMAGE), cur, (2 * DN.FLOOR, DN.EDGE, DN.IMAGE), (DN.FLOOR, 0.0, DN.IMAGE),
              (DN.FLOOR, DN.EDGE, 0.0), PREVIOUS]
    C.warm()
    rows = []
    for name in SEEDS:
        rows += scene_rows(name, width, ref_spp, spps, targets, floors, args.workers)
    names = [g for g, _ in GUIDES]
    a, b = names

    def ratio(r, kind, label, metric="flip"):
        return r[kind][label][metric] / r["raw"][metric]

    def prev(r, metric="flip"):  # the blend at PREVIOUS (as rendered guides), relative to raw; nan without an estimate
        return r["prev"][a][metric] / r["raw"][metric] if r["prev"] else float("nan")

    # the side-by-side table: raw, final with each guide variant and the blend at PREVIOUS, FLIP and relMSE
    heads = ["scene", "image", "mean spp", "FLIP raw"] + [f"FLIP final, guides {g}" for g in names] + \
        ["/ raw", "/ raw", "previous blend / raw", "relMSE raw"] + [f"relMSE final, guides {g}" for g in names] + \
        ["previous blend / raw"]
    body = [[r["scene"], r["image"], r["spp"], r["raw"]["flip"]] + [r["out"][g]["flip"] for g in names]
            + [ratio(r, "out", g) for g in names] + [prev(r), r["raw"]["relmse"]]
            + [r["out"][g]["relmse"] for g in names] + [prev(r, "relmse")] for r in rows]
    # the floor sweep on every film with an estimate, FLIP relative to raw, for each guide variant
    prog = [r for r in rows if r["progressive"]]
    swept = [r for r in rows if r["blend"]]
    sweep_heads = ["scene", "image", "FLIP raw"]
    for g in names:
        sweep_heads += [f"denoised ({g}) / raw"] + [
            f"floor {f:g} edge {e:g} image {i:g}" + (" (FLOOR, EDGE, IMAGE)" if (f, e, i) == cur else "")
            + (" (PREVIOUS)" if (f, e, i) == PREVIOUS else "") + f" ({g}) / raw" for f, e, i in floors]
    sweep = [[r["scene"], r["image"], r["raw"]["flip"]]
             + [x for g in names for x in [ratio(r, "den", g)] + [v / r["raw"]["flip"] for v in r["blend"][g]]]
             for r in swept]

    def worst(sel, g):
        return f"**{max(ratio(r, 'out', g) for r in sel):.3f}x**" if sel else "(none rendered)"

    ada = [r for r in rows if r["adaptive"]]
    uni = [r for r in rows if not r["progressive"] and not r["adaptive"] and r["spp"] >= 2]
    one = [r for r in rows if not r["progressive"] and not r["adaptive"] and r["spp"] < 2]
    trans = [r for r in rows if not r["progressive"] and not r["adaptive"] and r["scene"] == "translucency"
             and r["spp"] <= 4]
    pf_flip = np.array([r["out"][b]["flip"] / r["out"][a]["flip"] for r in rows])
    pf_rel = np.array([r["out"][b]["relmse"] / r["out"][a]["relmse"] for r in rows])
    prog_ok = {g: [f for i, f in enumerate(floors)
                   if swept and max(r["blend"][g][i] / r["raw"]["flip"] for r in swept) <= 1.01] for g in names}
    fig = plot(rows, C.OUT / "blend.png")
    figs = [C.publish_figure(fig, "blend.png")] if not quick else []
    md = [
        f"Renders at {width} px wide, uniform at {', '.join(map(str, spps))} spp and progressive (`max_spp` 64) at "
        f"`target_error` {', '.join(f'{e:g}' for e in targets)}; FLIP and relMSE against uniform {ref_spp}-spp "
        "references. `final` is renderer.denoise.denoise_film's image: blended per pixel by the film's error "
        f"estimate against the denoiser's floor (FLOOR = {DN.FLOOR:g} where the guides and the denoised image are "
        f"flat, EDGE = {DN.EDGE:g} times the guides' local contrast and IMAGE = {DN.IMAGE:g} times the denoised "
        "image's added: renderer.denoise.denoiser_floor), the estimate the half-buffer one (progressive, uniform 2-16 spp), the "
        "diagonal half-buffer of the quadrant scheme's leaf groups (adaptive: the scene's classic settings, as "
        "`tessera demo` renders it, and `max_depth` 0) or the neighbourhood one (uniform 1 spp); "
        "`guides as rendered` denoises the colour with the noisy albedo and normal, `prefiltered` denoises each "
        "guide first (its own RT filter) and the colour with `cleanAux` (renderer.denoise.prefilter). "
        f"renderer.denoise.PREFILTER = {DN.PREFILTER}. `previous blend`: the same films blended at the floor before "
        f"the image term (floor {PREVIOUS[0]:g}, edge {PREVIOUS[1]:g}, image {PREVIOUS[2]:g}), guides as rendered.",
        "",
        C.table(heads, body, "ll" + "r" * (len(heads) - 2)), "",
        f"Prefiltered / as rendered, final image: FLIP lower on {int((pf_flip < 1).sum())} of {len(rows)} images "
        f"(geometric mean {np.exp(np.log(pf_flip).mean()):.3f}x, range {pf_flip.min():.3f}-{pf_flip.max():.3f}x), "
        f"relMSE lower on {int((pf_rel < 1).sum())} of {len(rows)} (geometric mean "
        f"{np.exp(np.log(pf_rel).mean()):.3f}x).", "",
        "Final FLIP / raw FLIP at most (the issue's bound: 1.01): progressive "
        + ", ".join(f"{g} {worst(prog, g)}" for g in names)
        + "; uniform 2-16 spp " + ", ".join(f"{g} {worst(uni, g)}" for g in names)
        + "; uniform 1 spp " + ", ".join(f"{g} {worst(one, g)}" for g in names)
        + "; adaptive " + ", ".join(f"{g} {worst(ada, g)}" for g in names)
        + ". The denoiser alone, as rendered, at most " + f"{max(ratio(r, 'den', a) for r in rows):.3f}x. "
        + "The previous blend at most " + f"**{max(prev(r) for r in rows if r['prev']):.3f}x**.", "",
        "Adaptive, final FLIP / raw: " + "; ".join(
            f"{r['scene']} {r['image'].removeprefix('adaptive ')} {ratio(r, 'out', a):.3f}x" for r in ada) + ".", "",
        "Translucency at 1-4 spp uniform, final FLIP / raw (the issue's target: <= 0.8): "
        + "; ".join(f"{r['image']}: " + ", ".join(f"{g} {ratio(r, 'out', g):.3f}x" for g in names)
                    + f", previous blend {prev(r):.3f}x" for r in trans) + ".", "",
        "Every film with an estimate, the blend's floor swept (FLIP / raw):", "",
        C.table(sweep_heads, sweep, "ll" + "r" * (len(sweep_heads) - 2)), "",
        "(floor, edge, image) at which no film's blend is above 1.01x its raw FLIP: "
        + "; ".join(f"{g}: " + (", ".join(f"({f:g}, {e:g}, {i:g})" for f, e, i in prog_ok[g]) or "none")
                    for g in names)
        + ".", "",
        f"![blend](out/{fig.name})",
    ]
    if figs:
        md += ["", "Committed copy: " + ", ".join(f"[{f.name}](figures/{f.name})" for f in figs)]
    return "\n".join(md)


if __name__ == "__main__":
    raise SystemExit(main())
