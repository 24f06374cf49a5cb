"""Suite `blend`: what denoising does to the seed scenes' renders, with and without the per-pixel blend and with
and without prefiltered guides.

renderer/denoise.py blends the raw and the denoised image per pixel by the film's error estimate
(``w = e^2 / (e^2 + FLOOR^2)``), so that a pixel already below the denoiser's own error floor stays
raw, and can prefilter the albedo and normal guides (each denoised by an RT filter of its own) and denoise
the colour with ``cleanAux`` (renderer.denoise.prefilter).  For each seed scene at ``WIDTH`` pixels wide:
uniform renders at ``SPPS`` and progressive renders at ``TARGETS`` (``max_spp`` 64), one render each with
AOVs, compared with a uniform ``REF_SPP``-spp reference (bench/common.reference, cached in bench/cache/).
Each render is denoised twice, with the guides as rendered and prefiltered; the final image is what
renderer.denoise.denoise_film makes of it (blended at FLOOR where the film has an error estimate, the
denoiser's alone where it has none), and progressive films are also blended at ``FLOORS`` (FLOOR among
them) to see whether clean guides move the floor.  All variants reuse one render, so the comparison is of
images, not of times.
"""

from __future__ import annotations

import numpy as np

from bench import common as C

SEEDS = ["classic", "demo", "dist1", "translucency", "object", "volume"]
WIDTH, REF_SPP = 256, 64
SPPS = (1, 2, 4, 16)
TARGETS = (0.005, 0.02, 0.05)
QUICK_WIDTH, QUICK_REF_SPP, QUICK_SPPS, QUICK_TARGETS = 96, 16, (2,), (0.02,)
GUIDES = (("as rendered", False), ("prefiltered", True))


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
    short = [r["image"].replace("uniform ", "u").replace("progressive ", "p") for r in rows]
    ax.set_xticks(x, [f"{r['scene']} {s}" for r, s in zip(rows, short)], fontsize=6, rotation=90)
    ax.set_ylabel("final FLIP / raw FLIP", fontsize=8)
    ax.set_title("u<spp>: uniform (the denoiser alone); p<target_error>: progressive (the blend at FLOOR)", fontsize=8)
    ax.legend(fontsize=7, ncol=len(GUIDES), frameon=False)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def measure(film, ref: np.ndarray, floors: list[float]) -> dict:
    """Return the metrics (FLIP, relMSE) of one film's raw image and, per guide variant, of its plain denoised
    image, the final image (denoise_film's) and, with an error estimate, its blends at `floors`."""
    from renderer import denoise as DN

    out = {"raw": C.metrics(ref, film.rgb), "den": {}, "out": {}, "blend": {}}
    for label, pre in GUIDES:
        den = DN.denoise(film.rgb, film.aovs["albedo"], film.aovs["N"], prefiltered=pre)
        out["den"][label] = C.metrics(ref, den)
        out["out"][label] = C.metrics(ref, DN.denoise_film(film, prefiltered=pre))
        if film.error is not None:
            out["blend"][label] = [C.metrics(ref, DN.blend(film.rgb, den, film.error, f))["flip"] for f in floors]
    return out


def run(args) -> str:
    from renderer import denoise as DN

    if not DN.available():
        msg = "Open Image Denoise (`pyoidn`) is not installed: suite `blend` skipped."
        print(msg)
        return msg
    quick = args.quick
    width, ref_spp, spps, targets = ((QUICK_WIDTH, QUICK_REF_SPP, QUICK_SPPS, QUICK_TARGETS) if quick
                                     else (WIDTH, REF_SPP, SPPS, TARGETS))
    floors = sorted({DN.FLOOR / 4, DN.FLOOR / 2, DN.FLOOR, 2 * DN.FLOOR})
    C.warm()
    rows = []
    for name in SEEDS:
        base = C.demo_scene(name)
        if base is None:
            continue
        sd = base.scaled(width)
        ref, _ = C.reference(C.reference_doc(sd), ref_spp, workers=args.workers)
        images = [(f"uniform {n}", sd.uniform(n)) for n in spps] + [(f"progressive {e:g}", sd.progressive(e, 64))
                                                                   for e in targets]
        for image, doc in images:
            C.log(f"  blend: {name} {image}")
            film, _ = C.render_film(doc, aovs=True)
            rows.append({"scene": name, "image": image, "spp": float(film.samples.mean()),
                         "progressive": film.error is not None, **measure(film, ref, floors)})
    names = [g for g, _ in GUIDES]
    a, b = names

    def ratio(r, kind, label, metric="flip"):
        return r[kind][label][metric] / r["raw"][metric]

    # the side-by-side table: raw, final with each guide variant, FLIP and relMSE
    heads = ["scene", "image", "mean spp", "FLIP raw"] + [f"FLIP final, guides {g}" for g in names] + \
        ["/ raw", "/ raw", "relMSE raw"] + [f"relMSE final, guides {g}" for g in names]
    body = [[r["scene"], r["image"], r["spp"], r["raw"]["flip"]] + [r["out"][g]["flip"] for g in names]
            + [ratio(r, "out", g) for g in names] + [r["raw"]["relmse"]] + [r["out"][g]["relmse"] for g in names]
            for r in rows]
    # the floor sweep on progressive films, FLIP relative to raw, for each guide variant
    prog = [r for r in rows if r["progressive"]]
    sweep_heads = ["scene", "image", "FLIP raw"]
    for g in names:
        sweep_heads += [f"denoised ({g}) / raw"] + [f"blend {f:g}" + (" (FLOOR)" if f == DN.FLOOR else "")
                                                  + f" ({g}) / raw" for f in floors]
    sweep = [[r["scene"], r["image"], r["raw"]["flip"]]
             + [x for g in names for x in [ratio(r, "den", g)] + [v / r["raw"]["flip"] for v in r["blend"][g]]]
             for r in prog]

    def worst(sel, g):
        return max((ratio(r, "out", g) for r in sel), default=float("nan"))

    uni = [r for r in rows if not r["progressive"]]
    trans = [r for r in uni if r["scene"] == "translucency" and r["spp"] <= 4]
    pf_flip = np.array([r["out"][b]["flip"] / r["out"][a]["flip"] for r in rows])
    pf_rel = np.array([r["out"][b]["relmse"] / r["out"][a]["relmse"] for r in rows])
    prog_ok = {g: [f for i, f in enumerate(floors)
                   if prog and max(r["blend"][g][i] / r["raw"]["flip"] for r in prog) <= 1.01] for g in names}
    fig = plot(rows, C.OUT / "blend.png")
    figs = [C.publish_figure(fig, "blend.png")] if not quick else []
    md = [
        f"Renders at {width} px wide, uniform at {', '.join(map(str, spps))} spp and progressive (`max_spp` 64) at "
        f"`target_error` {', '.join(f'{e:g}' for e in targets)}; FLIP and relMSE against uniform {ref_spp}-spp "
        "references. `final` is renderer.denoise.denoise_film's image: blended per pixel at FLOOR = "
        f"{DN.FLOOR:g} on a progressive film, the denoiser's alone on a uniform one (no error estimate); "
        "`guides as rendered` denoises the colour with the noisy albedo and normal, `prefiltered` denoises each "
        "guide first (its own RT filter) and the colour with `cleanAux` (renderer.denoise.prefilter). "
        f"renderer.denoise.PREFILTER = {DN.PREFILTER}.", "",
        C.table(heads, body, "ll" + "r" * (len(heads) - 2)), "",
        f"Prefiltered / as rendered, final image: FLIP lower on {int((pf_flip < 1).sum())} of {len(rows)} images "
        f"(geometric mean {np.exp(np.log(pf_flip).mean()):.3f}x, range {pf_flip.min():.3f}-{pf_flip.max():.3f}x), "
        f"relMSE lower on {int((pf_rel < 1).sum())} of {len(rows)} (geometric mean "
        f"{np.exp(np.log(pf_rel).mean()):.3f}x).", "",
        "Final FLIP / raw FLIP at most: progressive (blend) " + ", ".join(f"{g} **{worst(prog, g):.3f}x**"
                                                                         for g in names)
        + "; uniform (no blend) " + ", ".join(f"{g} **{worst(uni, g):.3f}x**" for g in names) + ".", "",
        "Translucency at 1-4 spp uniform, final FLIP / raw (the issue's target: <= 0.8): "
        + "; ".join(f"{r['image']}: " + ", ".join(f"{g} {ratio(r, 'out', g):.3f}x" for g in names) for r in trans)
        + ".", "",
        "Progressive films, the blend's floor swept (FLIP / raw):", "",
        C.table(sweep_heads, sweep, "ll" + "r" * (len(sweep_heads) - 2)), "",
        "Floors at which no progressive film's blend is above 1.01x its raw FLIP: "
        + "; ".join(f"{g}: " + (", ".join(f"{f:g}" for f in prog_ok[g]) or "none") for g in names) + ".", "",
        f"![blend](out/{fig.name})",
    ]
    if figs:
        md += ["", "Committed copy: " + ", ".join(f"[{f.name}](figures/{f.name})" for f in figs)]
    return "\n".join(md)
