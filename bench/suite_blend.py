"""Suite `blend`: what denoising does to progressive renders with and without the per-pixel blend.

renderer/denoise.py blends the raw and the denoised image per pixel by the film's error estimate
(``w = e^2 / (e^2 + FLOOR^2)``), so that a pixel already below the denoiser's own error floor stays
raw.  For each seed scene at ``WIDTH`` pixels wide and each of ``TARGETS`` (progressive, ``max_spp``
64), one render with AOVs; its FLIP against a uniform ``REF_SPP``-spp reference (bench/common.reference,
cached in bench/cache/) raw, denoised (Open Image Denoise with albedo and normal guides) and blended at
``FLOORS`` (renderer.denoise.FLOOR among them).  The denoise call and the blend reuse one render, so
the comparison is of images, not of times.  Uniform and adaptive renders carry no per-pixel estimate:
the blend does not apply to them (bench `denoise` measures plain denoising there).
"""

from __future__ import annotations

import numpy as np

from bench import common as C

SEEDS = ["classic", "demo", "dist1", "translucency", "object", "volume"]
WIDTH, REF_SPP = 256, 64
TARGETS = (0.005, 0.02, 0.05)
QUICK_WIDTH, QUICK_REF_SPP, QUICK_TARGETS = 96, 16, (0.02,)


def plot(rows: list[list], floors: list[float], path):
    """Write FLIP relative to raw per image (scene, target), one series per denoised variant; return the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 3.4))
    x = np.arange(len(rows))
    series = [("denoised", 4)] + [(f"blend {f:g}", 5 + i) for i, f in enumerate(floors)]
    width = 0.8 / len(series)
    for k, (label, col) in enumerate(series):
        ax.bar(x + (k - (len(series) - 1) / 2) * width, [r[col] / r[3] for r in rows], width, label=label)
    ax.axhline(1.0, color="k", lw=0.8)
    ax.axhline(1.01, color="k", lw=0.6, ls=":")
    ax.set_xticks(x, [f"{r[0]}\n{r[1]:g}" for r in rows], fontsize=6)
    ax.set_ylabel("FLIP / raw FLIP", fontsize=8)
    ax.legend(fontsize=7, ncol=len(series), frameon=False)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def run(args) -> str:
    from renderer import denoise as DN

    if not DN.available():
        msg = "Open Image Denoise (`pyoidn`) is not installed: suite `blend` skipped."
        print(msg)
        return msg
    quick = args.quick
    width, ref_spp, targets = (QUICK_WIDTH, QUICK_REF_SPP, QUICK_TARGETS) if quick else (WIDTH, REF_SPP, TARGETS)
    floors = sorted({DN.FLOOR / 4, DN.FLOOR / 2, DN.FLOOR, 2 * DN.FLOOR})
    C.warm()
    rows = []
    for name in SEEDS:
        base = C.demo_scene(name)
        if base is None:
            continue
        sd = base.scaled(width)
        ref, _ = C.reference(C.reference_doc(sd), ref_spp, workers=args.workers)
        ref_s = C.to_srgb(ref)
        for e in targets:
            C.log(f"  blend: {name} e={e}")
            film, _ = C.render_film(sd.progressive(e, 64), aovs=True)
            den = DN.denoise(film.rgb, film.aovs["albedo"], film.aovs["N"])
            row = [name, e, float(film.samples.mean()), C.flip_ldr(ref_s, C.to_srgb(film.rgb)),
                   C.flip_ldr(ref_s, C.to_srgb(den))]
            row += [C.flip_ldr(ref_s, C.to_srgb(DN.blend(film.rgb, den, film.error, f))) for f in floors]
            rows.append(row)
    at = 5 + floors.index(DN.FLOOR)
    worst = max(r[at] / r[3] for r in rows)
    trans = [r[at] / r[3] for r in rows if r[0] == "translucency"]
    table_rows = [r[:5] + [r[4] / r[3]] + [x for f, x in zip(floors, r[5:]) for x in (x, x / r[3])] for r in rows]
    heads = ["scene", "target_error", "mean spp", "FLIP raw", "FLIP denoised", "denoised / raw"]
    for f in floors:
        heads += [f"FLIP blend {f:g}" + (" (FLOOR)" if f == DN.FLOOR else ""), "/ raw"]
    fig = plot(rows, floors, C.OUT / "blend.png")
    figs = [C.publish_figure(fig, "blend.png")] if not quick else []
    md = [
        f"Progressive renders at {width} px wide (`max_spp` 64), FLIP against uniform {ref_spp}-spp references; "
        "`blend f` is renderer/denoise.py's per-pixel blend with that floor (renderer.denoise.FLOOR = "
        f"{DN.FLOOR:g}).", "",
        C.table(heads, table_rows, "lr" + "r" * (len(heads) - 2)), "",
        f"At FLOOR the blended image's FLIP is at most **{worst:.3f}x** the raw image's on every image "
        f"(plain denoising: up to {max(r[4] / r[3] for r in rows):.2f}x); translucency "
        + ", ".join(f"{x:.3f}x" for x in trans) + ".", "",
        f"![blend](out/{fig.name})",
    ]
    if figs:
        md += ["", "Committed copy: " + ", ".join(f"[{f.name}](figures/{f.name})" for f in figs)]
    return "\n".join(md)
