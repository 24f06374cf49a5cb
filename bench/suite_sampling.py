"""Suite `sampling` (issue 12): time to reach FLIP <= 0.05 / 0.03 / 0.02 on every seed scene, per
sampling strategy, with and without denoising, and against POV-Ray at equal FLIP.

Strategies (each a ladder of settings, rendered in increasing cost):

* uniform spp with Sobol film/lens/light samples (``sampling.sequence = "sobol"``, the default) and
  with independent random samples (``sequence = "random"``);
* the seed's adaptive quadrant subdivision (``mode = "adaptive"``, threshold x depth);
* progressive, first pass only (``mode = "progressive"``, ``target_error = 1``: nothing is refined
  after the contrast-driven 1-or-4-sample pass; the ladder varies its contrast threshold);
* progressive, error-driven (``target_error`` ladder, ``max_spp`` 64), and the same with every pixel
  starting at four samples (``min_spp = 4``);
* each of them denoised (renderer/denoise.py, guided by the render's albedo and normal AOVs),
  the denoise call timed in.  Adaptive sampling has no AOVs yet in some trees: that family is
  then skipped with a note.

Tessera-only strategies are timed in this process, warm (compile and Embree build excluded),
one worker, as suite `core` does.  References are uniform renders with a *different sampling
seed* from the ladders' (an image rendered with the reference's own seed shares its first
samples with it, which hides part of its error), cached in bench/cache/.  The POV-Ray part
reuses suite_povray's machinery: fresh CLI processes, 2 workers / threads, each renderer against
its own converged reference, glossy / translucent lobes dropped from both.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from bench import common as C

SEEDS = ["classic", "demo", "dist1", "translucency", "object", "volume"]
POV_SCENES = ["demo", "dist1", "translucency", "object", "volume"]  # suite_povray.DEMOS
TARGETS = (0.05, 0.03, 0.02)
FIRST_PASS_ERROR = 1.0  # progressive target_error at which nothing is refined after the first pass
# Scenes whose light transport is a distribution effect (area lights, glossy / translucent lobes,
# depth of field): target (b) is measured on these.  Decided from the scene documents in `effects`.
MIN_TIME, REPEATS = 0.5, 3  # renders faster than MIN_TIME are repeated, best of REPEATS


@dataclass
class Point:
    """One measured setting: family, label, wall seconds, mean spp, FLIP (and the image)."""

    family: str
    label: str
    seconds: float
    spp: float
    flip: float
    rgb: np.ndarray | None = field(default=None, repr=False)
    denoise_s: float = 0.0
    cpu: float = float("nan")  # this process's CPU seconds of the same render (time.process_time)


@dataclass
class Plan:
    """The ladders of one run, each in increasing cost: spp, (threshold, depth) or target_error values."""

    uniform: list[int]
    uniform_random: list[int]
    adaptive: list[tuple[float, int]]
    first_pass: list[float]
    progressive: list[float]
    denoise_uniform: list[int]
    denoise_random: list[int]
    denoise_adaptive: list[tuple[float, int]]
    denoise_first_pass: list[float]
    denoise_progressive: list[float]
    max_spp: int = 64
    progressive_min4: list[float] = field(default_factory=list)  # target_error ladder with sampling.min_spp 4


# target_error is the expected display error of a pixel (renderer/progressive.py, calibrated): uniform 16 spp's FLIP
# lies at targets of about 0.0003-0.001 on the seed scenes, so the ladders reach below that.
FULL = Plan(uniform=[1, 2, 4, 16], uniform_random=[1, 2, 4, 8], adaptive=[(0.4, 1), (0.2, 2)],
            first_pass=[0.4, 0.1], progressive=[0.04, 0.01, 0.003, 0.001, 0.0004, 0.00015],
            denoise_uniform=[1, 2, 4], denoise_random=[1, 4], denoise_adaptive=[(0.4, 1), (0.2, 2)],
            denoise_first_pass=[0.4], denoise_progressive=[0.04, 0.015],
            progressive_min4=[0.008, 0.002, 0.0007, 0.00025])
QUICK = Plan(uniform=[1, 4, 16], uniform_random=[1, 4], adaptive=[(0.4, 1), (0.1, 2)], first_pass=[0.4],
             progressive=[0.04, 0.01], denoise_uniform=[1, 4], denoise_random=[1], denoise_adaptive=[(0.4, 1)],
             denoise_first_pass=[0.4], denoise_progressive=[0.04], progressive_min4=[0.01])


# --------------------------------------------------------------------------- settings


def with_sequence(sd: C.SceneDoc, sequence: str) -> C.SceneDoc:
    # returns the scene with sampling.sequence set ("sobol" or "random")
    return sd.variant(sampling={"sequence": sequence})


def first_pass(sd: C.SceneDoc, threshold: float) -> C.SceneDoc:
    # returns the progressive scene that stops after its contrast-driven first pass
    thr = [round(threshold * b, 4) for b in C.ADAPTIVE_BASE]
    return sd.variant(sampling={"mode": "progressive", "target_error": FIRST_PASS_ERROR, "max_spp": 4,
                                "threshold": thr})


def min4(sd: C.SceneDoc) -> C.SceneDoc:
    # returns the progressive scene with every pixel starting at four samples (sampling.min_spp)
    return sd.variant(sampling={"min_spp": 4})


def adaptive(sd: C.SceneDoc, t: float, depth: int) -> C.SceneDoc:
    # returns the adaptive scene at threshold t (shaped like the default triple) and `depth` levels
    return sd.adaptive([round(t * b, 4) for b in C.ADAPTIVE_BASE], depth)


def families(plan: Plan) -> list[tuple[str, bool, list[tuple[str, Callable[[C.SceneDoc], C.SceneDoc]]]]]:
    """Return [(family, denoised, [(label, transform)])] in the order they are measured."""
    raw = [
        ("uniform (sobol)", False, [(f"{n} spp", lambda s, n=n: s.uniform(n)) for n in plan.uniform]),
        ("uniform (random)", False, [(f"{n} spp", lambda s, n=n: with_sequence(s, "random").uniform(n))
                                     for n in plan.uniform_random]),
        ("adaptive", False, [(f"t={t} d={d}", lambda s, t=t, d=d: adaptive(s, t, d)) for t, d in plan.adaptive]),
        ("progressive first pass", False, [(f"t={t}", lambda s, t=t: first_pass(s, t)) for t in plan.first_pass]),
        ("progressive", False, [(f"e={e}", lambda s, e=e: s.progressive(e, plan.max_spp)) for e in plan.progressive]),
        ("progressive (min 4 spp)", False, [(f"e={e}", lambda s, e=e: min4(s.progressive(e, plan.max_spp)))
                                            for e in plan.progressive_min4]),
    ]
    den = [
        ("uniform (sobol) + denoise", True, [(f"{n} spp", lambda s, n=n: s.uniform(n)) for n in plan.denoise_uniform]),
        ("uniform (random) + denoise", True, [(f"{n} spp", lambda s, n=n: with_sequence(s, "random").uniform(n))
                                              for n in plan.denoise_random]),
        ("adaptive + denoise", True, [(f"t={t} d={d}", lambda s, t=t, d=d: adaptive(s, t, d))
                                      for t, d in plan.denoise_adaptive]),
        ("progressive first pass + denoise", True, [(f"t={t}", lambda s, t=t: first_pass(s, t))
                                                    for t in plan.denoise_first_pass]),
        ("progressive + denoise", True, [(f"e={e}", lambda s, e=e: s.progressive(e, plan.max_spp))
                                         for e in plan.denoise_progressive]),
    ]
    return raw + den


def effects(doc: dict) -> list[str]:
    """Return the distribution effects a scene document uses (area lights, lobes, depth of field)."""
    out = []
    if any(light.get("type") == "area" for light in doc.get("lights", [])):
        out.append("area light")
    mats = doc.get("materials", {}).values()
    if any("glossy" in m for m in mats):
        out.append("glossy")
    if any("translucent" in m for m in mats):
        out.append("translucent")
    cam = doc.get("camera", {})
    if cam.get("aperture", 0) or cam.get("lens", {}):
        out.append("depth of field")
    return out


# --------------------------------------------------------------------------- measuring


def adaptive_has_aovs() -> bool:
    """Return whether adaptive sampling returns first-hit AOVs in this tree (renderer.render aovs=True)."""
    from renderer.render import render
    from renderer.scene import parse_scene

    doc = {"image": {"width": 8, "height": 8}, "sampling": {"mode": "adaptive", "max_depth": 1},
           "materials": {"m": {"diffuse": 0.5}}, "lights": [{"type": "point", "position": [0, 5, 5]}],
           "objects": [{"type": "sphere", "center": [0, 0, -3], "radius": 1, "material": "m"}]}
    try:
        film = render(parse_scene(doc), aovs=True)
    except ValueError:
        return False
    return bool(film.aovs) and "albedo" in film.aovs and "N" in film.aovs


def measure(v: C.SceneDoc, denoised: bool) -> tuple[float, Any, np.ndarray, float, float]:
    """Return (seconds, film, rgb (h, w, 3), denoise seconds, CPU seconds) of a warm render, best of a few when fast.

    With `denoised`, the render fills the albedo / normal AOVs and the returned image and time
    include renderer.denoise.denoise (the best total of the repeats).  The CPU seconds are this process's
    (time.process_time) over the same render (and denoise), the least of the repeats: on a shared machine
    they move less with the load than the wall time does.
    """
    best, film, rgb, best_dn, best_cpu = float("inf"), None, None, 0.0, float("inf")
    for i in range(REPEATS):
        c0 = time.process_time()
        f, t = C.render_film(v, aovs=denoised)
        img, dn = f.rgb, 0.0
        if denoised:
            from renderer.denoise import denoise

            t0 = time.perf_counter()
            img = denoise(f.rgb, f.aovs["albedo"], f.aovs["N"])
            dn = time.perf_counter() - t0
        best_cpu = min(best_cpu, time.process_time() - c0)
        if t + dn < best:
            best, film, rgb, best_dn = t + dn, f, img, dn
        if best >= MIN_TIME:
            break
    return best, film, rgb, best_dn, best_cpu


def run_ladder(sd: C.SceneDoc, ref_s: np.ndarray, family: str, denoised: bool,
               settings: list[tuple[str, Callable]], stop_flip: float | None,
               max_seconds: float = float("inf")) -> list[Point]:
    """Render a family's settings in order, scoring each against the sRGB reference `ref_s` (h, w, 3);
    stop after the first one whose FLIP is <= `stop_flip` (None: render them all) or that took longer
    than `max_seconds` (the rest would cost more still).  Returns the Points."""
    pts = []
    for label, tf in settings:
        C.log(f"  {sd.name}: {family} {label}")
        seconds, film, rgb, dn, cpu = measure(tf(sd), denoised)
        f = C.flip_ldr(ref_s, C.to_srgb(rgb))
        pts.append(Point(family, label, seconds, float(film.samples.mean()), f, rgb, dn, cpu))
        if (stop_flip is not None and f <= stop_flip) or seconds > max_seconds:
            break
    return pts


def warm_scene(sd: C.SceneDoc) -> None:
    # loads the kernels every mode of this scene uses (a small render of each), so no timing includes them
    small = sd.scaled(32)
    for v in (small.uniform(1), small.adaptive([0.4, 0.3, 0.6], 1), small.progressive(0.05, 4)):
        C.render_film(v)
    C.render_film(small.uniform(1), aovs=True)


def scene_points(sd: C.SceneDoc, ref_s: np.ndarray, plan: Plan, with_adaptive_aovs: bool,
                 denoise_ok: bool) -> tuple[list[Point], list[str]]:
    """Measure every family of `plan` on `sd` against the sRGB reference `ref_s` (h, w, 3).

    Returns (points, notes).  The uniform Sobol ladder is rendered in full (its 16-spp FLIP is
    the target of the adaptive / progressive ladders); the other ladders stop once they reach
    FLIP <= min(TARGETS) (and, for adaptive / progressive, the uniform ladder's best FLIP), or after
    a setting that took over 1.5x the uniform ladder's last one.
    """
    warm_scene(sd)
    pts: list[Point] = []
    notes: list[str] = []
    u_best, u_last_s = None, float("inf")
    for fam, den, settings in families(plan):
        if den and not denoise_ok:
            continue
        if fam.startswith("adaptive") and den and not with_adaptive_aovs:
            continue
        if fam == "uniform (sobol)":
            stop = None
        elif not den and (fam.startswith("adaptive") or fam.startswith("progressive")):
            stop = min(min(TARGETS), u_best if u_best is not None else 1.0)
        else:
            stop = min(TARGETS)
        # a setting slower than 1.5x the uniform ladder's last one ends its ladder (budget)
        got = run_ladder(sd, ref_s, fam, den, settings, stop, 1.5 * u_last_s)
        if fam == "uniform (sobol)":
            u_best, u_last_s = got[-1].flip, got[-1].seconds
        pts += got
    return pts, notes


# --------------------------------------------------------------------------- reading the curves


def reach(pts: list[Point], target: float, cpu: bool = False) -> tuple[float, bool]:
    """Return (time to FLIP <= target on the points' log-log Pareto front, is-upper-bound), in wall seconds or
    with `cpu` in CPU seconds.

    The bound flag is set when the cheapest point of the front is already at or below the
    target (the time is then that point's, an upper bound).  nan when never reached.
    """
    ts, es = [p.cpu if cpu else p.seconds for p in pts], [p.flip for p in pts]
    t = C.time_at_error(ts, es, target)
    _, fe = C.envelope(ts, es)
    return t, bool(np.isfinite(t) and len(fe) and fe[0] <= target)


def cell(t: float, bound: bool) -> str:
    # returns the table text of a reach time: "–" when not reached, "≤x" for an upper bound
    if not np.isfinite(t):
        return "–"
    return ("≤" if bound else "") + C.fmt(t)


def by_family(pts: list[Point]) -> dict[str, list[Point]]:
    out: dict[str, list[Point]] = {}
    for p in pts:
        out.setdefault(p.family, []).append(p)
    return out


def reach_rows(pts: list[Point]) -> list[list[Any]]:
    """Rows (family, time to each FLIP target, best FLIP) of one scene."""
    rows = []
    for fam, fp in by_family(pts).items():
        rows.append([fam] + [cell(*reach(fp, tg)) for tg in TARGETS] + [min(p.flip for p in fp)])
    return rows


def target_a(pts: list[Point]) -> dict[str, Any]:
    """Best adaptive / progressive (raw) family's CPU time to reach uniform-16's FLIP over uniform-16's CPU time
    (both from one process, minutes apart: the CPU seconds move less with the machine's load than the wall's)."""
    fam = by_family(pts)
    u = fam.get("uniform (sobol)", [])
    u16 = [p for p in u if p.label == "16 spp"]
    if not u16:
        return {}
    u16 = u16[0]
    best = (float("nan"), "", False)
    for name in ("adaptive", "progressive first pass", "progressive", "progressive (min 4 spp)"):
        if name not in fam:
            continue
        t, b = reach(fam[name], u16.flip, cpu=True)
        if np.isfinite(t) and not (t >= best[0]):
            best = (t, name, b)
    return {"u16_flip": u16.flip, "u16_s": u16.cpu, "best": best[1], "t": best[0], "bound": best[2],
            "ratio": best[0] / u16.cpu if np.isfinite(best[0]) else float("nan")}


def target_b(pts: list[Point], target: float = 0.02) -> dict[str, Any]:
    """Time to FLIP <= target over all raw families vs over all denoised families, and their ratio."""
    raw = [p for p in pts if not p.family.endswith("+ denoise")]
    den = [p for p in pts if p.family.endswith("+ denoise")]
    tr, br = reach(raw, target)
    td, bd = reach(den, target)
    return {"raw": tr, "raw_bound": br, "den": td, "den_bound": bd,
            "ratio": tr / td if np.isfinite(tr) and np.isfinite(td) else float("nan")}


# --------------------------------------------------------------------------- figures


def plot_scene(name: str, size: str, pts: list[Point]) -> Path:
    fam = {f: [(p.seconds, p.flip, p.flip) for p in fp] for f, fp in by_family(pts).items()}
    return C.plot_curves(C.OUT / f"sampling_{name}.png", f"sampling: {name} {size} (FLIP vs independent reference)",
                         fam, ("FLIP",), hlines=TARGETS)


def summary_plot(per_scene: dict[str, list[Point]], path: Path) -> Path:
    """Grid of time-vs-FLIP log-log panels, one per scene, every family (denoised dashed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker  # noqa: F401  (matplotlib.ticker.NullFormatter below)

    n = len(per_scene)
    cols = min(3, n)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 3.0 * rows), dpi=80, squeeze=False)
    colours: dict[str, str] = {}  # a denoised family is drawn in its raw family's colour, dashed
    for fam, _, _ in families(FULL):
        colours.setdefault(fam.replace(" + denoise", ""), f"C{len(colours)}")
    for ax, (scene, pts) in zip(axes.ravel(), per_scene.items()):
        for fam, fp in by_family(pts).items():
            fp = sorted(fp, key=lambda p: p.seconds)
            den = fam.endswith("+ denoise")
            ax.plot([p.seconds for p in fp], [p.flip for p in fp], "s--" if den else "o-", ms=3, lw=1.1,
                    color=colours.get(fam.replace(" + denoise", ""), "k"), alpha=0.8, label=fam)
        for h in TARGETS:
            ax.axhline(h, color="0.6", lw=0.7, ls=":")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_title(scene, fontsize=9)
        ax.grid(True, which="both", alpha=0.25)
        ax.tick_params(labelsize=7)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    for ax in axes[:, 0]:
        ax.set_ylabel("FLIP", fontsize=8)
    for ax in axes[-1, :]:
        ax.set_xlabel("wall time (s)", fontsize=8)
    handles, labels = [], []
    for ax in axes.ravel():
        for h, l in zip(*ax.get_legend_handles_labels()):
            if l not in labels:
                handles.append(h)
                labels.append(l)
    fig.legend(handles, labels, fontsize=6.5, loc="lower center", ncol=5, frameon=False)
    fig.tight_layout(rect=(0, 0.09, 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def denoise_pair(raw: Point, den: Point, ref_lin: np.ndarray, path: Path, crop: int = 160) -> Path:
    """Write raw | denoised | reference crops (sRGB, crop x crop around the image's busiest region) side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h, w = ref_lin.shape[:2]
    c = min(crop, h, w)
    # the crop with the most raw-vs-reference error (where denoising has something to do)
    err = np.abs(C.to_srgb(raw.rgb) - C.to_srgb(ref_lin)).mean(axis=2)
    best, y0, x0 = -1.0, 0, 0
    for y in range(0, h - c + 1, max(1, c // 4)):
        for x in range(0, w - c + 1, max(1, c // 4)):
            s = float(err[y:y + c, x:x + c].mean())
            if s > best:
                best, y0, x0 = s, y, x
    fig, axes = plt.subplots(1, 3, figsize=(7.5, 2.9), dpi=80)
    for ax, img, title in ((axes[0], raw.rgb, f"raw: {raw.label}, FLIP {raw.flip:.3f}, {raw.seconds:.2f} s"),
                           (axes[1], den.rgb, f"denoised: FLIP {den.flip:.3f}, {den.seconds:.2f} s"),
                           (axes[2], ref_lin, "reference")):
        ax.imshow(C.to_srgb(img[y0:y0 + c, x0:x0 + c]), interpolation="nearest")
        ax.set_title(title, fontsize=7)
        ax.axis("off")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------- POV-Ray


def pov_reference(pf: Path, w: int, h: int, workers: int) -> tuple[np.ndarray, float, bool]:
    """Return (linear-ish sRGB image (h, w, 3) from the 16-bit PNG, seconds, cached) of POV-Ray's
    converged reference of `pf`, cached in bench/cache/ under the .pov text, size and options."""
    from bench import suite_povray as SP

    ver = subprocess.run(["povray", "--version"], capture_output=True, text=True).stdout.splitlines()[:1]
    key = hashlib.sha256(f"{pf.read_text()}|{w}x{h}|{SP.POV_REF}|{ver}".encode()).hexdigest()[:24]
    f = C.CACHE / f"povref-{pf.stem}-{key}.npz"
    if f.exists():
        z = np.load(f)
        return z["img"], float(z["seconds"]), True
    png = pf.with_name(pf.stem + "_ref.png")
    t = SP.wall(SP.pov_cmd(pf, png, w, h, SP.POV_REF, workers, 16), pf.parent)
    img = SP.read_png(png)
    np.savez_compressed(f, img=img, seconds=t)
    return img, t, False


def wall_best(cmd: list[str], cwd: Path, again_below: float = 3.0) -> float:
    """Return the wall seconds of running `cmd`: the best of two runs when the first is under `again_below`."""
    from bench import suite_povray as SP

    t = SP.wall(cmd, cwd)
    return min(t, SP.wall(cmd, cwd)) if t < again_below else t


def povray_part(quick: bool, width: int, ref_spp: int, pov_ref_spp: int,
                workers: int) -> tuple[str, list[float], list[float]]:
    """Tessera (fresh CLI processes: uniform, progressive, denoised) vs POV-Ray at equal FLIP.

    Tessera's references: uniform `ref_spp` for a scene without lobes (the seed scene's own), else
    `pov_ref_spp` of its lobes-dropped version (the comparison reads FLIPs of about 0.02 and above).

    Returns (markdown, ratios over all Tessera strategies, ratios without denoising).
    """
    from bench import pov
    from bench import suite_povray as SP

    if shutil.which("povray") is None:
        return ("POV-Ray is not installed (`apt-get install povray`): the POV-Ray comparison is skipped.", [], [])
    work = C.OUT / "sampling_pov"
    work.mkdir(parents=True, exist_ok=True)
    if (C.SCENES / "assets").is_dir():
        shutil.copytree(C.SCENES / "assets", work / "assets", dirs_exist_ok=True)
    names = [n for n in POV_SCENES if (C.SCENES / f"{n}.json").exists()]
    if quick:
        names = names[:2]
    empty_json = work / "empty.json"
    empty_json.write_text(json.dumps({"image": {"width": width, "height": width * 3 // 4}}))
    t_start = SP.best_wall(SP.tessera_cmd(empty_json, work / "empty_t.png", workers), work, 3)
    empty_pov = work / "empty.pov"
    empty_pov.write_text(pov.EMPTY_SCENE)
    p_start = SP.best_wall(SP.pov_cmd(empty_pov, work / "empty_p.png", 1, 1, ["-A"], workers), work, 3)
    tess = [("uniform 1 spp", lambda s: s.uniform(1), False), ("uniform 4 spp", lambda s: s.uniform(4), False),
            ("progressive e=0.04", lambda s: s.progressive(0.04), False),
            ("progressive e=0.015", lambda s: s.progressive(0.015), False),
            ("uniform 1 spp + denoise", lambda s: s.uniform(1), True),
            ("progressive first pass + denoise", lambda s: first_pass(s, 0.4), True),
            ("progressive e=0.04 + denoise", lambda s: s.progressive(0.04), True)]
    pov_ladder = SP.POV_LADDER[:4]
    if quick:
        tess = [tess[0], tess[2], tess[4]]
        pov_ladder = SP.POV_LADDER[:2]
    all_ratios, raw_ratios, rows_all, detail = [], [], [], []
    for name in names:
        base = C.SceneDoc.load(C.SCENES / f"{name}.json").scaled(width)
        stripped = pov.strip_lobes(base.doc)
        if stripped == base.doc:  # no lobes: the seed scene's own (cached) reference serves
            sd, spp = base, ref_spp
        else:
            sd, spp = C.SceneDoc(stripped, base.base_dir, name + "_nolobes"), pov_ref_spp
        w, h = sd.doc["image"]["width"], sd.doc["image"]["height"]
        ref, meta = C.reference(C.reference_doc(sd), spp, workers)
        ref_s = C.to_srgb(ref)
        tpts, rows = [], []
        for label, tf, den in tess:
            jf = work / f"{name}_{label.replace(' ', '_').replace('=', '').replace('+', 'p')}.json"
            jf.write_text(json.dumps(tf(sd).doc))
            png = jf.with_suffix(".png")
            cmd = SP.tessera_cmd(jf, png, workers) + (["--denoise"] if den else [])
            C.log(f"  tessera {name}: {label}")
            t = wall_best(cmd, work)
            f = C.flip_ldr(ref_s, SP.read_png(png))
            tpts.append((t, f, den))
            rows.append(["Tessera", label, t, f])
        pf = pov.PovWriter(sd.doc, sd.base_dir).write(work / f"{name}.pov")
        C.log(f"  povray {name}: reference")
        pref, t_ref, cached = pov_reference(pf, w, h, workers)
        ppts = []
        for label, opts in pov_ladder:
            png = work / f"{name}_pov_{len(ppts)}.png"
            C.log(f"  povray {name}: {label}")
            t = wall_best(SP.pov_cmd(pf, png, w, h, opts, workers), work)
            f = C.flip_ldr(pref, SP.read_png(png))
            ppts.append((t, f))
            rows.append(["POV-Ray", label, t, f])
        ra = SP.ratio_rows(name, [(t, f) for t, f, _ in tpts], ppts, t_start, p_start)
        rr = SP.ratio_rows(name, [(t, f) for t, f, d in tpts if not d], ppts, t_start, p_start)
        for r in ra:
            if isinstance(r[4], float) and np.isfinite(r[4]):
                all_ratios.append(r[4])
        for r in rr:
            if isinstance(r[4], float) and np.isfinite(r[4]):
                raw_ratios.append(r[4])
        rows_all += [["all strategies"] + r for r in ra] + [["without denoise"] + r for r in rr]
        detail.append(f"`{name}` {w}x{h}: Tessera reference uniform {spp} spp ({meta['seconds']} s"
                      f"{', cached' if meta['cached'] else ''}), POV-Ray reference `{' '.join(SP.POV_REF)}` "
                      f"({t_ref:.2f} s{', cached' if cached else ''}).\n\n"
                      + C.table(["renderer", "setting", "wall (s)", "FLIP"], rows, "llrr"))
    md = [f"Fresh CLI processes, {workers} workers / threads, {width}-pixel-wide images, lobes dropped from both "
          "(bench/pov.py), each run once (best of two when under 3 s). Start-up (empty scene, best of 3): "
          f"Tessera {t_start:.2f} s, POV-Ray {p_start:.2f} s. "
          "Tessera's Pareto front over its strategies (with and without the denoised ones) against POV-Ray's over "
          "its anti-aliasing settings, each against its own reference:", "",
          C.table(["Tessera strategies", "scene", "FLIP", "Tessera wall (s)", "POV wall (s)", "ratio (wall)",
                   "Tessera − start-up (s)", "POV − start-up (s)", "ratio (− start-up)"], rows_all, "llrrrrrrr"),
          "", *("\n\n".join(detail).split("\n"))]
    return "\n".join(md), all_ratios, raw_ratios


# --------------------------------------------------------------------------- the suite


def geomean(xs: list[float]) -> float:
    xs = [x for x in xs if np.isfinite(x) and x > 0]
    return float(np.exp(np.mean(np.log(xs)))) if xs else float("nan")


def run(args) -> str:
    from renderer import denoise as DN

    quick = args.quick
    plan = QUICK if quick else FULL
    width = 128 if quick else 512
    ref_spp = 64 if quick else 128
    workers = args.workers
    C.warm()
    denoise_ok = DN.available()
    with_ad_aovs = adaptive_has_aovs()
    notes = []
    if not denoise_ok:
        notes.append("Open Image Denoise (`pyoidn`) is not installed: every `+ denoise` family is skipped.")
    if not with_ad_aovs:
        notes.append("Adaptive sampling returns no AOVs in this tree (renderer.render(aovs=True) refuses "
                     "sampling.mode adaptive): `adaptive + denoise` is skipped.")
    per_scene: dict[str, list[Point]] = {}
    refs: dict[str, np.ndarray] = {}
    parts, targets_a, targets_b = [], [], []
    t_tess = time.perf_counter()
    for name in SEEDS:
        base = C.demo_scene(name)
        if base is None:
            notes.append(f"`scenes/{name}.json` is missing: skipped.")
            continue
        sd = base.scaled(width)
        w, h = sd.doc["image"]["width"], sd.doc["image"]["height"]
        ref, meta = C.reference(C.reference_doc(sd), ref_spp, workers)
        refs[name] = ref
        pts, _ = scene_points(sd, C.to_srgb(ref), plan, with_ad_aovs, denoise_ok)
        per_scene[name] = pts
        plot = plot_scene(name, f"{w}x{h}", pts)
        rows = [[p.family, p.label, p.seconds, p.cpu, p.spp, p.flip, p.denoise_s if p.denoise_s else "–"] for p in pts]
        eff = effects(base.doc)
        parts.append("\n".join([
            f"#### `{name}` {w}x{h}" + (f" (distribution effects: {', '.join(eff)})" if eff else ""),
            f"Reference: uniform {ref_spp} spp, sampling seed + {C.REF_SEED_OFFSET} ({meta['seconds']} s with "
            f"{workers} workers when rendered{'; cached' if meta['cached'] else ''}, key `{meta['key']}`).", "",
            C.table(["family", "setting", "time (s)", "CPU (s)", "spp (mean)", "FLIP", "of which denoise (s)"], rows,
                    "llrrrrr"),
            "", C.table(["family"] + [f"time to FLIP ≤ {t} (s)" for t in TARGETS] + ["best FLIP"], reach_rows(pts)),
            "", f"![{name}](out/{plot.name})"]))
        a = target_a(pts)
        if a:
            targets_a.append([name, a["u16_s"], a["u16_flip"], a["best"] or "–", cell(a["t"], a["bound"]), a["ratio"]])
        if eff:
            b = target_b(pts)
            targets_b.append([name, ", ".join(eff), cell(b["raw"], b["raw_bound"]), cell(b["den"], b["den_bound"]),
                              b["ratio"]])
    t_tess = time.perf_counter() - t_tess

    # time to FLIP 0.02 overview: strategies x scenes
    fams = []
    for pts in per_scene.values():
        for p in pts:
            if p.family not in fams:
                fams.append(p.family)
    overview = []
    for fam in fams:
        row = [fam]
        for name, pts in per_scene.items():
            fp = [p for p in pts if p.family == fam]
            row.append(cell(*reach(fp, 0.02)) if fp else "n/a")
        overview.append(row)

    t_pov = time.perf_counter()
    # the CLI processes run in bench/out/: put this checkout first on their path (an installed package
    # may point at another tree), for this part only
    old_path = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join([str(C.ROOT)] + ([old_path] if old_path else []))
    try:
        pov_md, pov_all, pov_raw = povray_part(quick, width, ref_spp, ref_spp // 2, workers)
    except Exception as exc:  # the Tessera-only results above must not be lost with it
        import traceback

        traceback.print_exc()
        pov_md, pov_all, pov_raw = f"The POV-Ray comparison failed: {exc!r}.", [], []
    finally:
        if old_path is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = old_path
    t_pov = time.perf_counter() - t_pov

    figs = []
    summary = summary_plot(per_scene, C.OUT / "sampling_summary.png")
    pair = None
    pair_scene = next((n for n in ("translucency", "dist1", "object") if n in per_scene), None)
    if pair_scene:
        pts = per_scene[pair_scene]
        raw = next((p for p in pts if p.family == "uniform (sobol)"), None)
        den = next((p for p in pts if p.family == "uniform (sobol) + denoise" and raw and p.label == raw.label), None)
        if raw is not None and den is not None:
            pair = denoise_pair(raw, den, refs[pair_scene], C.OUT / "denoise_pair.png")
    if not quick:
        figs.append(C.publish_figure(summary, "sampling_summary.png"))
        if pair is not None:
            figs.append(C.publish_figure(pair, "denoise_pair.png"))

    ra = [r[5] for r in targets_a if np.isfinite(r[5])]
    rb = [r[4] for r in targets_b if np.isfinite(r[4])]
    md = [
        "Time to reach a mean LDR-FLIP against a converged reference, per seed scene and sampling strategy. "
        f"Tessera-only strategies: one warm process, 1 worker, best of up to {REPEATS} when under {MIN_TIME} s "
        "(compile and Embree build excluded); denoised families include the OIDN call (renderer/denoise.py, "
        "albedo + normal guides from the render's AOVs). Times to a FLIP are log-log interpolations on each "
        "family's Pareto front; `≤x` means the family's cheapest setting already reached it (x is an upper bound), "
        "`–` not reached. Ladders other than uniform Sobol stop at the first setting at or below FLIP "
        f"{min(TARGETS)} (adaptive / progressive: or uniform-16's FLIP, whichever is lower), or after a setting "
        "slower than 1.5x uniform-16. References use a "
        "different sampling seed from the ladders, so no measured image shares samples with its reference. "
        "The machine is shared with other agents: absolute times are noisy.", "",
        *notes, "",
        "### Targets", "",
        "(a) best adaptive / progressive strategy's time to reach uniform-16 spp's FLIP ÷ uniform-16's time "
        "(target ≤ 1/2), in CPU seconds of the process (`time.process_time`, the per-scene tables' `CPU (s)`: "
        "steadier than wall time on a shared machine):", "",
        C.table(["scene", "uniform 16 spp (CPU s)", "its FLIP", "best strategy", "its CPU time to that FLIP (s)",
                 "ratio"],
                targets_a, "lrrlrr"), "",
        f"Geometric mean **{geomean(ra):.2f}** over {len(ra)} scenes." if ra else "", "",
        "(b) time to FLIP ≤ 0.02, best raw strategy ÷ best denoised strategy, on the scenes with distribution "
        "effects (target ≥ 4x):", "",
        C.table(["scene", "effects", "raw (s)", "denoised (s)", "speed-up"], targets_b, "llrrr"), "",
        f"Geometric mean **{geomean(rb):.2f}x** over {len(rb)} scenes." if rb else "", "",
        "(c) Tessera / POV-Ray time at equal FLIP (fresh processes, wall time; target ≤ 0.5): geometric mean "
        f"**{geomean(pov_all):.2f}** over {len(pov_all)} points (Tessera with denoising allowed), "
        f"**{geomean(pov_raw):.2f}** over {len(pov_raw)} points without denoising." if pov_all or pov_raw
        else "(c) Tessera / POV-Ray: no comparison points (see below).", "",
        "### Time to FLIP ≤ 0.02 (s), all scenes", "",
        C.table(["family"] + list(per_scene), overview, "l" + "r" * len(per_scene)), "",
        f"![sampling summary](out/{summary.name})", "",
    ]
    if pair is not None:
        md += [f"Raw vs denoised (`{pair_scene}`, the crop with most raw error): ![denoise pair](out/{pair.name})", ""]
    md += ["### Per scene", "", *("\n\n".join(parts).split("\n")), "",
           "### Against POV-Ray", "", pov_md, "",
           f"_Tessera-only part {t_tess:.0f} s, POV-Ray part {t_pov:.0f} s._"]
    if figs:
        md += ["", "Committed copies: " + ", ".join(f"[{f.name}](figures/{f.name})" for f in figs)]
    return "\n".join(md)


# --------------------------------------------------------------------------- target (a) alone


TARGET_A_FAMILIES = ("progressive", "progressive (min 4 spp)")


def target_a_points(sd: C.SceneDoc, ref_s: np.ndarray, plan: Plan = FULL) -> list[Point]:
    """Measure what target (a) reads on `sd` and no more: uniform Sobol 16 spp, then the progressive
    families' ladders (the full run's settings), each stopping at the first setting at or below uniform-16's
    FLIP (the run's stopping rule, so the ratio is the one the full run reads)."""
    warm_scene(sd)
    u16 = run_ladder(sd, ref_s, "uniform (sobol)", False, [("16 spp", lambda s: s.uniform(16))], None)
    pts = list(u16)
    for fam, den, settings in families(plan):
        if fam in TARGET_A_FAMILIES:
            pts += run_ladder(sd, ref_s, fam, den, settings, min(min(TARGETS), u16[0].flip), 1.5 * u16[0].seconds)
    return pts


def main(argv: list[str] | None = None) -> int:
    """`python -m bench.suite_sampling [SCENE ...]`: target (a) alone (uniform 16 spp and the progressive
    families, 512 px wide, references as the full run's), printed and not written to bench/RESULTS.md:
    a few minutes where the whole suite takes over ten."""
    import argparse
    import sys

    ap = argparse.ArgumentParser(prog="python -m bench.suite_sampling", description=main.__doc__)
    ap.add_argument("scenes", nargs="*", default=SEEDS, help=f"seed scenes (default: {' '.join(SEEDS)})")
    ap.add_argument("--workers", type=int, default=2, help="processes for the references")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    C.warm()
    rows = []
    for name in args.scenes:
        base = C.demo_scene(name)
        if base is None:
            continue
        sd = base.scaled(512)
        ref, _ = C.reference(C.reference_doc(sd), 128, args.workers)
        pts = target_a_points(sd, C.to_srgb(ref))
        for p in pts:
            print(f"{name:13s} {p.family:24s} {p.label:8s} {p.seconds:8.3f} s  CPU {p.cpu:8.3f} s  spp {p.spp:6.2f}  "
                  f"FLIP {p.flip:.5f}",
                  file=sys.stderr, flush=True)
        a = target_a(pts)
        rows.append([name, a["u16_s"], a["u16_flip"], a["best"] or "–", cell(a["t"], a["bound"]), a["ratio"]])
    ratios = [r[5] for r in rows if np.isfinite(r[5])]
    print(C.table(["scene", "uniform 16 spp (CPU s)", "its FLIP", "best strategy", "its CPU time to that FLIP (s)",
                   "ratio"], rows, "lrrlrr"))
    print(f"\nGeometric mean {geomean(ratios):.2f} over {len(ratios)} scenes (target <= 1/2).")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
