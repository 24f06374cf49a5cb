"""Suite `povray` (issue 7): Tessera vs POV-Ray 3.7 on equivalent versions of the demo scenes.

Each renderer is run the same way: a fresh command-line process per setting (`python -m
service.cli render ... --workers 2` / `povray +WT2 ...`), wall time measured around it, PNG
output.  Each is scored against its own converged reference (Tessera: uniform N spp with another
sampling seed, so no rung shares samples with it, cached;
POV-Ray: +AM1 +A0.0 +R8 jittered, 16-bit PNG) with LDR-FLIP.  The ratio Tessera / POV-Ray is
read off the two log-log time-vs-FLIP curves at equal FLIP, from raw wall times and with each
renderer's fixed start-up (an empty scene) subtracted.  Glossy / translucent lobes are dropped
from both versions (POV-Ray has no Phong-lobe distribution); volumes use POV media with a fixed
sample count and Tessera its fixed step (scene properties, the same in reference and ladder).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bench import common as C
from bench import pov

DEMOS = ["demo", "dist1", "translucency", "object", "volume"]
POV_LADDER = [("no AA (-A)", ["-A"]),
              ("+AM1 +A0.3 +R2", ["+A0.3", "+AM1", "+R2"]),
              ("+AM1 +A0.1 +R3", ["+A0.1", "+AM1", "+R3"]),
              ("+AM2 +A0.1 +R3", ["+A0.1", "+AM2", "+R3"]),
              ("+AM2 +A0.03 +R4", ["+A0.03", "+AM2", "+R4"])]
POV_REF = ["+A0.0", "+AM1", "+R8", "+J"]


def read_png(path: Path) -> np.ndarray:
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    px = inp.read_image(0, 0, 0, 3, oiio.FLOAT)
    inp.close()
    return np.asarray(px, np.float64)


def wall(cmd: list[str], cwd: Path) -> float:
    t0 = time.perf_counter()
    r = subprocess.run(cmd, cwd=str(cwd), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    dt = time.perf_counter() - t0
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[:4])}... failed: {r.stderr[-500:]}")
    return dt


def best_wall(cmd, cwd, repeats: int = 2) -> float:
    return min(wall(cmd, cwd) for _ in range(repeats))


SECOND_RUN_UNDER = 3.0  # a rung's render is repeated (best of 2) when its first run took less than this (s)


def rung_wall(cmd, cwd) -> float:
    """Return the best wall time of a ladder rung: best of 2 below SECOND_RUN_UNDER, else the one run.

    Both renderers' rungs are timed by this one rule, so the short renders that decide the ratios at
    FLIP 0.02-0.03 get the same second chance against the machine's noise on either side.
    """
    t = wall(cmd, cwd)
    return min(t, wall(cmd, cwd)) if t < SECOND_RUN_UNDER else t


def tessera_cmd(scene: Path, out: Path, workers: int, spp: int | None = None) -> list[str]:
    # --no-denoise: the render as traced against POV-Ray's, whatever the example's image.denoise
    cmd = [sys.executable, "-m", "service.cli", "render", str(scene), "-o", str(out), "--workers", str(workers), "-q",
           "--no-denoise"]
    if spp is not None:
        cmd += ["--spp", str(spp)]
    return cmd


def pov_cmd(pov_file: Path, out: Path, w: int, h: int, opts: list[str], workers: int, bits: int = 8) -> list[str]:
    return ["povray", "-D", "-GA", "-V", f"+WT{workers}", f"+W{w}", f"+H{h}", f"+I{pov_file}", f"+O{out}",
            f"+FN{bits}"] + opts


def ratio_rows(name: str, tess: list[tuple[float, float]], povr: list[tuple[float, float]],
               t_start: float, p_start: float) -> list[list]:
    """Rows: FLIP target, Tessera time, POV time, ratio (raw, and minus start-up)."""
    tt, tf = [p[0] for p in tess], [p[1] for p in tess]
    pt, pf = [p[0] for p in povr], [p[1] for p in povr]
    lo = max(min(tf), min(pf))
    hi = min(max(tf), max(pf))
    targets = sorted({t for t in (0.1, 0.05, 0.03, 0.02, 0.01) if lo <= t <= hi}, reverse=True)
    if not targets and hi >= lo:
        targets = [float(np.sqrt(lo * hi))]
    rows = []
    for tg in targets:
        a, b = C.time_at_error(tt, tf, tg), C.time_at_error(pt, pf, tg)
        a2 = C.time_at_error([max(t - t_start, 1e-3) for t in tt], tf, tg)
        b2 = C.time_at_error([max(t - p_start, 1e-3) for t in pt], pf, tg)
        # a difference dominated by the start-up itself is noise, not a measurement
        trusted = np.isfinite(a) and np.isfinite(b) and a - t_start > 0.5 * t_start and b - p_start > 0.5 * p_start
        rows.append([name, tg, a, b, a / b, a2, b2, a2 / b2 if trusted else float("nan")])
    if not rows:
        rows.append([name, "curves do not overlap", f"Tessera FLIP {min(tf):.3g}..{max(tf):.3g}",
                     f"POV {min(pf):.3g}..{max(pf):.3g}", float("nan"), float("nan"), float("nan"), float("nan")])
    return rows


def run(args) -> str | None:
    if shutil.which("povray") is None:
        msg = "POV-Ray is not installed (`apt-get install povray`): suite `povray` skipped."
        print(msg)
        return msg
    quick = args.quick
    workers = args.workers
    width = 160 if quick else 512
    ref_spp = 32 if quick else 128
    work = C.OUT / "povray"
    work.mkdir(parents=True, exist_ok=True)
    if (C.SCENES / "assets").is_dir():
        shutil.copytree(C.SCENES / "assets", work / "assets", dirs_exist_ok=True)
    names = [n for n in DEMOS if (C.SCENES / f"{n}.json").exists()]
    missing = [n for n in DEMOS if n not in names]
    if quick:
        names = names[:2]
    C.warm()

    # fixed start-up costs
    # Tessera's start-up includes spawning its worker pool, which a 1-tile image skips: use an
    # empty scene of the benchmark's size (4x3 aspect, several tiles).
    empty_json = work / "empty.json"
    empty_json.write_text(json.dumps({"image": {"width": width, "height": width * 3 // 4}}))
    t_start = best_wall(tessera_cmd(empty_json, work / "empty_t.png", workers), work, 3)
    empty_pov = work / "empty.pov"
    empty_pov.write_text(pov.EMPTY_SCENE)
    p_start = best_wall(pov_cmd(empty_pov, work / "empty_p.png", 1, 1, ["-A"], workers), work, 3)

    tess_ladder = [("uniform 1 spp", 1, None), ("uniform 2 spp", 2, None), ("uniform 4 spp", 4, None),
                   ("uniform 16 spp", 16, None),
                   ("adaptive t=0.4 d=1", None, (0.4, 1)), ("adaptive t=0.4 d=2", None, (0.4, 2)),
                   ("adaptive t=0.1 d=3", None, (0.1, 3)),
                   ("progressive e=0.04", None, ("progressive", 0.04)),
                   ("progressive e=0.02", None, ("progressive", 0.02)),
                   ("progressive e=0.01", None, ("progressive", 0.01))]
    if quick:
        tess_ladder = [tess_ladder[0], tess_ladder[2], tess_ladder[4], tess_ladder[8]]
        pov_ladder = [POV_LADDER[0], POV_LADDER[1], POV_LADDER[3]]
    else:
        pov_ladder = POV_LADDER

    detail, ratios, plots = [], [], {}
    for name in names:
        try:
            C.SceneDoc.load(C.SCENES / f"{name}.json").parsed()
        except Exception as exc:  # a demo scene ahead of (or behind) the renderer's schema
            detail.append(f"`{name}` skipped: it does not validate with the current renderer ({exc}).")
            continue
        base = C.SceneDoc.load(C.SCENES / f"{name}.json").scaled(width)
        sd = C.SceneDoc(pov.strip_lobes(base.doc), base.base_dir, name + "_nolobes")
        w, h = sd.doc["image"]["width"], sd.doc["image"]["height"]
        # Tessera
        ref, meta = C.reference(C.reference_doc(sd), ref_spp, workers)  # another seed: no shared samples
        ref_s = C.to_srgb(ref)
        tess_pts, rows = [], []
        for label, spp, ad in tess_ladder:
            if spp:
                v = sd.uniform(spp)
            elif ad[0] == "progressive":
                v = sd.progressive(ad[1])
            else:
                v = sd.adaptive([round(ad[0] * b, 4) for b in C.ADAPTIVE_BASE], ad[1])
            jf = work / f"{name}_{label.replace(' ', '_').replace('=', '')}.json"
            jf.write_text(json.dumps(v.doc))
            png = jf.with_suffix(".png")
            C.log(f"  tessera {name}: {label}")
            t = rung_wall(tessera_cmd(jf, png, workers), work)
            f = C.flip_ldr(ref_s, read_png(png))
            tess_pts.append((t, f))
            rows.append(["Tessera", label, t, max(t - t_start, 0), f])
        # POV-Ray
        pf = pov.PovWriter(sd.doc, sd.base_dir).write(work / f"{name}.pov")
        pref = work / f"{name}_ref.png"
        C.log(f"  povray {name}: reference {' '.join(POV_REF)}")
        t_ref = wall(pov_cmd(pf, pref, w, h, POV_REF, workers, 16), work)
        pref_img = read_png(pref)
        pov_pts = []
        for label, opts in pov_ladder:
            png = work / f"{name}_pov_{len(pov_pts)}.png"
            C.log(f"  povray {name}: {label}")
            t = rung_wall(pov_cmd(pf, png, w, h, opts, workers), work)
            f = C.flip_ldr(pref_img, read_png(png))
            pov_pts.append((t, f))
            rows.append(["POV-Ray", label, t, max(t - p_start, 0), f])
        rr = ratio_rows(name, tess_pts, pov_pts, t_start, p_start)
        ratios += rr
        fam = {"Tessera (wall)": [(t, f, f) for t, f in tess_pts],
               "Tessera (wall − start-up)": [(max(t - t_start, 1e-3), f, f) for t, f in tess_pts],
               "POV-Ray (wall)": [(t, f, f) for t, f in pov_pts],
               "POV-Ray (wall − start-up)": [(max(t - p_start, 1e-3), f, f) for t, f in pov_pts]}
        plots[name] = fam
        C.plot_curves(C.OUT / f"povray_{name}.png", f"{name} {w}x{h}: each vs its own reference", fam, ("FLIP",))
        detail.append(f"#### `{name}` {w}x{h} (lobes dropped)\n\nTessera reference: uniform {ref_spp} spp, sampling "
                      f"seed + {C.REF_SEED_OFFSET} "
                      f"({meta['seconds']} s, {'cached' if meta['cached'] else 'rendered now'}); POV-Ray reference: "
                      f"`{' '.join(POV_REF)}` ({t_ref:.2f} s).\n\n"
                      + C.table(["renderer", "setting", "wall (s)", "wall − start-up (s)", "FLIP"], rows, "llrrr")
                      + f"\n\n![{name}](out/povray_{name}.png)")

    summary = None
    if plots and not quick:
        summary = summary_plot(plots)
    md = [f"Fixed start-up (empty scene, best of 3): **Tessera CLI {t_start:.2f} s** "
          f"(`tessera render --workers {workers}` of an empty {width}x{width * 3 // 4} scene: Python, imports, "
          f"compiling, a forked worker pool), "
          f"**POV-Ray {p_start:.2f} s** (1x1). Every rung of either ladder is timed the same way: best of 2 "
          f"when its first run took under {SECOND_RUN_UNDER:.0f} s, else the one run.",
          "", "Ratio **Tessera time / POV-Ray time at equal FLIP** (log-log interpolation on each "
          "renderer's Pareto front; the geometric mean's target is ≤ 0.4 of POV-Ray's wall time):", "",
          "The start-up-subtracted ratio is left blank where either renderer's time at that FLIP is less than "
          "1.5x its own start-up (the difference is then within the timing noise).", "",
          C.table(["scene", "FLIP", "Tessera wall (s)", "POV wall (s)", "ratio (wall)", "Tessera − start-up (s)",
                   "POV − start-up (s)", "ratio (− start-up)"], ratios)]
    finite = [r[7] for r in ratios if isinstance(r[7], float) and np.isfinite(r[7])]
    finite_raw = [r[4] for r in ratios if isinstance(r[4], float) and np.isfinite(r[4])]
    if finite:
        md += ["", f"Geometric mean ratio: **{np.exp(np.mean(np.log(finite_raw))):.2f}x** (wall, over "
                   f"{len(finite_raw)} points), **{np.exp(np.mean(np.log(finite))):.2f}x** (start-up subtracted, "
                   f"over the {len(finite)} points where it is given)."]
    if missing:
        md += ["", f"Demo scenes not present yet (skipped): {', '.join(missing)}."]
    if summary:
        md += ["", f"![povray summary](figures/{summary.name})"]
    md += ["", "The generated .pov files are in bench/out/povray/ (bench/pov.py translates the JSON scenes)."]
    md += ["", *detail]
    return "\n".join(md)


def summary_plot(plots: dict) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(plots)
    fig, axes = plt.subplots(1, n, figsize=(3.3 * n, 3.2), dpi=80, squeeze=False)
    for ax, (name, fam) in zip(axes[0], plots.items()):
        for label, style in (("Tessera (wall − start-up)", "o-"), ("POV-Ray (wall − start-up)", "s-"),
                             ("Tessera (wall)", "o:"), ("POV-Ray (wall)", "s:")):
            pts = sorted(fam[label])
            ax.plot([p[0] for p in pts], [p[1] for p in pts], style, ms=3, lw=1.2, label=label,
                    color="C0" if label.startswith("Tessera") else "C3", alpha=1 if "−" in label else 0.45)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("time (s)")
        ax.grid(True, which="both", alpha=0.25)
    axes[0][0].set_ylabel("FLIP vs own reference")
    axes[0][0].legend(fontsize=6)
    fig.tight_layout()
    path = C.OUT / "povray_summary.png"
    fig.savefig(path)
    plt.close(fig)
    return C.publish_figure(path, "povray_summary.png")
