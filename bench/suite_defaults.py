"""Suite `defaults`: which sampling settings reach FLIP 0.02 soonest on every seed scene.

A small set of candidate defaults, each a fixed setting (not a ladder): progressive at four
``target_error`` values (``max_spp`` 64, ``min_spp`` 1, the scene's own contrast threshold),
uniform 4 spp, and the scene's own adaptive quadrant settings (what the examples carried before);
the cheaper ones also denoised (renderer/denoise.py on the render's albedo and normal AOVs, the
denoise call timed in).  Each candidate is rendered in one warm process, 1 worker, in ``ROUNDS``
rounds; within a round the scenes and candidates alternate (the candidates' order rotates from
round to round), and each candidate keeps its fastest round, so a burst of load on the shared
machine does not fall on one candidate only.

The winner is the candidate that reaches FLIP <= ``TARGET`` on every scene with the lowest
geometric-mean time over the scenes (the default of a new scene); per scene, the cheapest candidate
reaching it (the example's own setting).  Then ``tessera render`` (fresh CLI processes, 2 workers)
renders the translucency example at its own size with a ladder of settings (its own, uniform at
``CLI_UNIFORM`` spp, progressive at ``CLI_TARGETS``, and its own and uniform at ``CLI_DENOISED`` spp with
``--denoise``, the image the denoiser's blend makes; the quadrant scheme takes minutes there on a
loaded machine and is left out), against a ``CLI_REF_SPP``-spp reference at that size, in this
checkout and, with ``--baseline REV``, in that revision's tree (a `git worktree`, as the speed suite
makes it) side by side: rounds alternate the trees and the settings, each setting keeps its best wall
time and that run's CPU seconds (the CLI process and its workers: RUSAGE_CHILDREN), and the time to
FLIP 0.02 is the soonest setting at or under it.  Each tree renders its own scenes/translucency.json,
so a change of the example's settings is part of its figure; the reference is this checkout's (every
estimator converges to the same image, tests/renderer).

References are uniform renders with the reference seed (bench/common.reference, cached in bench/cache/
under the scene, the renderer's source and the count): ``REF_SPP`` spp at ``WIDTH`` pixels wide.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path
from typing import Callable

import numpy as np

from bench import common as C

SEEDS = ["classic", "demo", "dist1", "translucency", "object", "volume"]
TARGET = 0.02
WIDTH, REF_SPP = 256, 64  # no 512-wide 128-spp references were cached: smaller images, 64-spp references
QUICK_WIDTH, QUICK_REF_SPP = 128, 32
ROUNDS = 2
CLI_SCENE, CLI_REF_SPP, CLI_WORKERS = "translucency", 256, 2
CLI_UNIFORM = (2, 3, 4, 6, 8, 12)
CLI_TARGETS = (0.02, 0.014, 0.01, 0.007)
CLI_DENOISED = (2, 3)  # uniform spp also rendered with --denoise, beside the example's own setting
CLI_ROUNDS = 2


def progressive(e: float) -> Callable[[C.SceneDoc], C.SceneDoc]:
    return lambda s: s.variant(sampling={"mode": "progressive", "target_error": e, "max_spp": 64, "min_spp": 1})


def own_adaptive(s: C.SceneDoc) -> C.SceneDoc:
    # the scene's classic quadrant settings (threshold, depth), as the examples carried them and `tessera demo` keeps
    from renderer.cli import demo_document

    return C.SceneDoc(demo_document(s.name, s.doc), s.base_dir, s.name)


# (label, transform, denoised)
CANDIDATES: list[tuple[str, Callable[[C.SceneDoc], C.SceneDoc], bool]] = [
    ("progressive e=0.005", progressive(0.005), False),
    ("progressive e=0.007", progressive(0.007), False),
    ("progressive e=0.01", progressive(0.01), False),
    ("progressive e=0.02", progressive(0.02), False),
    ("progressive e=0.03", progressive(0.03), False),
    ("uniform 4 spp", lambda s: s.uniform(4), False),
    ("adaptive (own settings)", own_adaptive, False),
    ("progressive e=0.02 + denoise", progressive(0.02), True),
    ("progressive e=0.03 + denoise", progressive(0.03), True),
    ("uniform 4 spp + denoise", lambda s: s.uniform(4), True),
]


def render_once(v: C.SceneDoc, denoised: bool) -> tuple[float, np.ndarray, float]:
    """Return (seconds, rgb (h, w, 3), mean spp) of one warm render (plus the denoise call when `denoised`)."""
    film, t = C.render_film(v, aovs=denoised)
    img = film.rgb
    if denoised:
        from renderer.denoise import denoise

        t0 = time.perf_counter()
        img = denoise(film.rgb, film.aovs["albedo"], film.aovs["N"])
        t += time.perf_counter() - t0
    return t, img, float(film.samples.mean())


def warm_scene(sd: C.SceneDoc) -> None:
    # loads every kernel the candidates use on this scene (a small render of each), outside the timings
    small = sd.scaled(32)
    for _, tf, den in CANDIDATES:
        render_once(tf(small), den)


def geomean(xs: list[float]) -> float:
    xs = [x for x in xs if np.isfinite(x) and x > 0]
    return float(np.exp(np.mean(np.log(xs)))) if xs else float("nan")


def plot(results: dict, scenes: list[str], path: Path) -> Path:
    """FLIP against time, one panel per scene, one marker per candidate, the target as a line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = 3
    rows = (len(scenes) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 3.0 * rows), dpi=80, squeeze=False)
    markers = "os^vDPX*"
    for ax, name in zip(axes.ravel(), scenes):
        for i, (label, _, den) in enumerate(CANDIDATES):
            r = results[name][label]
            ax.plot([r["seconds"]], [r["flip"]], markers[i % len(markers)], color=f"C{i}", ms=6,
                    mfc="none" if den else f"C{i}", label=label)
        ax.axhline(TARGET, color="0.5", lw=0.8, ls=":")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(name, fontsize=9)
        ax.grid(True, which="both", alpha=0.25)
        ax.tick_params(labelsize=7)
    for ax in axes.ravel()[len(scenes):]:
        ax.axis("off")
    for ax in axes[:, 0]:
        ax.set_ylabel("FLIP", fontsize=8)
    for ax in axes[-1, :]:
        ax.set_xlabel("time (s, 1 worker, warm)", fontsize=8)
    h, lab = axes[0, 0].get_legend_handles_labels()
    fig.legend(h, lab, fontsize=7, loc="lower center", ncol=4, frameon=False)
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def cli_settings(doc: dict, quick: bool) -> list[tuple[str, dict, bool]]:
    """The CLI ladder for one tree's example document: (label, sampling block, whether --denoise is given), its own
    setting first, duplicates of it left out; its own setting and uniform at ``CLI_DENOISED`` spp also denoised."""
    own = dict(doc.get("sampling", {}))
    rows = [("own settings", own, False), ("own settings + denoise", own, True)]
    uniform = CLI_UNIFORM[:3] if quick else CLI_UNIFORM
    targets = CLI_TARGETS[:2] if quick else CLI_TARGETS
    rows += [(f"uniform {n} spp", {**own, "mode": "uniform", "spp": n}, False) for n in uniform]
    rows += [(f"uniform {n} spp + denoise", {**own, "mode": "uniform", "spp": n}, True) for n in CLI_DENOISED]
    rows += [(f"progressive e={e}", {**own, "mode": "progressive", "target_error": e, "max_spp": 64, "min_spp": 1},
              False) for e in targets]
    seen, out = set(), []
    for label, smp, den in rows:
        k = json.dumps([smp, den], sort_keys=True)
        if k not in seen:
            seen.add(k)
            out.append((label, smp, den))
    return out


def cli_run(tree: Path, scene: Path, png: Path, cwd: Path, denoise: bool = False) -> tuple[float, float]:
    """Return (wall s, CPU s of the CLI process and its workers) of one fresh `tessera render` of `scene` in `tree`
    (with `denoise`, ``--denoise``: the PNG is the denoised image)."""
    import resource
    import subprocess
    import sys

    env = dict(os.environ, PYTHONPATH=str(tree), OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "renderer.cli", "render", str(scene), "-o", str(png), "--workers", str(CLI_WORKERS),
           "-q"] + (["--denoise"] if denoise else [])
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    r = subprocess.run(cmd, cwd=str(cwd), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if r.returncode != 0:
        raise RuntimeError(f"tessera render {scene.name} in {tree} failed: {r.stderr[-500:]}")
    return wall, (r1.ru_utime + r1.ru_stime) - (r0.ru_utime + r0.ru_stime)


def cli_check(quick: bool, baseline: str | None) -> str:
    """`tessera render` of the translucency example at its own size over the ladder of `cli_settings`, in this
    checkout and (given `baseline`, a git revision) in the baseline's tree, fresh processes, CLI_WORKERS workers;
    FLIP against this checkout's CLI_REF_SPP-spp reference at that size; the soonest setting at FLIP <= TARGET."""
    from bench import suite_povray as SP
    from bench import suite_speed as SS

    base = C.demo_scene(CLI_SCENE)
    if base is None:
        return f"`scenes/{CLI_SCENE}.json` is missing: the CLI check is skipped."
    trees = [("current " + SS.current_label(), C.ROOT)]
    if baseline:
        btree, bsha = SS.baseline_tree(baseline)
        SS.build_kernels(SS.Rev("base", btree, f"baseline {bsha}"))
        trees.insert(0, (f"baseline {bsha}", btree))
    docs = {}
    for label, tree in trees:
        sd = C.SceneDoc.load(tree / "scenes" / f"{CLI_SCENE}.json")
        docs[label] = sd.scaled(160).doc if quick else sd.doc
    if quick:
        base = base.scaled(160)
    w, h = base.doc["image"]["width"], base.doc["image"]["height"]
    spp = QUICK_REF_SPP if quick else CLI_REF_SPP
    ref, meta = C.reference(C.reference_doc(base), spp, workers=CLI_WORKERS)
    ref_s = C.to_srgb(ref)
    # the CLI's PNGs hold 8-bit codes: against the reference's own 8-bit codes (as the CLI would write it), so the
    # figure is the rendering's error, not the rounding's (the float reference is kept as a column)
    from renderer.imageio import to_srgb8

    ref_8 = to_srgb8(ref).astype(np.float64) / 255.0
    work = C.OUT / "defaults_cli"
    work.mkdir(parents=True, exist_ok=True)
    if (C.SCENES / "assets").is_dir():  # the scene's `file` references resolve against its own folder
        shutil.copytree(C.SCENES / "assets", work / "assets", dirs_exist_ok=True)
    jobs = []  # (tree label, tree, setting label, scene file)
    for i, (tl, tree) in enumerate(trees):
        for label, smp, den in cli_settings(docs[tl], quick):
            jf = work / f"{CLI_SCENE}_{i}_{label.replace(' ', '_').replace('=', '').replace('+', 'and')}.json"
            # the example's own image.denoise left out, so that `+ denoise` (the flag) alone says which runs are
            # denoised, and a baseline tree whose scene model has no such key reads the file
            image = {k: v for k, v in docs[tl].get("image", {}).items() if k != "denoise"}
            jf.write_text(json.dumps({**docs[tl], "image": image, "sampling": smp}))
            jobs.append((tl, tree, label, jf, den))
    best: dict[tuple[str, str], tuple[float, float]] = {}
    loads = []
    for rnd in range(1 if quick else CLI_ROUNDS):
        for tl, tree, label, jf, den in (jobs if rnd % 2 == 0 else jobs[::-1]):
            C.log(f"  cli {CLI_SCENE} round {rnd}: {tl}: {label}")
            loads.append(os.getloadavg()[0])
            wall, cpu = cli_run(tree, jf, jf.with_suffix(".png"), work, den)
            prev = best.get((tl, label))
            if prev is None or wall < prev[0]:
                best[(tl, label)] = (wall, cpu)
    loads.append(os.getloadavg()[0])
    rows, soonest = [], {}
    for tl, tree, label, jf, _ in jobs:
        wall, cpu = best[(tl, label)]
        png = SP.read_png(jf.with_suffix(".png"))[..., :3]
        flip = C.flip_ldr(ref_8, png)
        rows.append([tl, label, wall, cpu, flip, C.flip_ldr(ref_s, png)])
        if flip <= TARGET and (tl not in soonest or wall < soonest[tl][1]):
            soonest[tl] = (label, wall, cpu, flip)
    summary = [[tl, *(soonest[tl] if tl in soonest else ("–", float("nan"), float("nan"), float("nan")))]
               for tl, _ in trees]
    md = [
        f"`tessera render scenes/{CLI_SCENE}.json` (each tree's own file) with the setting as its sampling block "
        "(`+ denoise`: with `--denoise`, the PNG the denoised image), "
        f"{w}x{h} (its own size), `--workers {CLI_WORKERS}`, fresh processes, {1 if quick else CLI_ROUNDS} rounds "
        "alternating the trees and settings, each setting's best wall time (start-up included) and that run's CPU "
        "seconds (the CLI process and its workers); FLIP of the PNG against this checkout's uniform "
        f"{spp} spp at that size ({meta['seconds']} s with {CLI_WORKERS} workers when rendered"
        f"{', cached' if meta['cached'] else ''}) in 8-bit sRGB as the CLI writes it (the float reference's "
        f"FLIP beside it: its own 8-bit rounding is {C.flip_ldr(ref_s, ref_8):.4f} of that). 1-minute load "
        f"average during the runs: {min(loads):.1f}-{max(loads):.1f}.", "",
        f"Soonest at FLIP ≤ {TARGET}:", "",
        C.table(["tree", "setting", "wall (s)", "CPU (s)", "FLIP"], summary, "llrrr"), ""]
    if len(trees) == 2 and all(tl in soonest for tl, _ in trees):
        (b, _), (c, _) = trees
        md += [f"Time to FLIP {TARGET}, {b} / {c}: **{soonest[b][1] / soonest[c][1]:.2f}x** wall, "
               f"**{soonest[b][2] / soonest[c][2]:.2f}x** CPU.", ""]
    md += ["Every setting:", "", C.table(["tree", "setting", "best wall (s)", "its CPU (s)", "FLIP",
                                           "FLIP vs the float reference"], rows, "llrrrr")]
    return "\n".join(md)


def run(args) -> str:
    from renderer import denoise as DN

    quick = args.quick
    width, ref_spp = (QUICK_WIDTH, QUICK_REF_SPP) if quick else (WIDTH, REF_SPP)
    C.warm()
    notes = []
    cands = CANDIDATES
    if not DN.available():
        cands = [c for c in CANDIDATES if not c[2]]
        notes.append("Open Image Denoise (`pyoidn`) is not installed: the `+ denoise` candidates are skipped.")
    scenes, refs = {}, {}
    for name in SEEDS:
        base = C.demo_scene(name)
        if base is None:
            notes.append(f"`scenes/{name}.json` is missing: skipped.")
            continue
        sd = base.scaled(width)
        ref, meta = C.reference(C.reference_doc(sd), ref_spp, workers=args.workers)
        scenes[name], refs[name] = sd, (C.to_srgb(ref), meta)
        warm_scene(sd)
    results: dict[str, dict[str, dict]] = {n: {} for n in scenes}
    for rnd in range(1 if quick else ROUNDS):
        order = cands[rnd % len(cands):] + cands[:rnd % len(cands)]
        for name, sd in scenes.items():
            for label, tf, den in order:
                C.log(f"  defaults round {rnd}: {name} {label}")
                t, img, spp = render_once(tf(sd), den)
                prev = results[name].get(label)
                if prev is None:
                    results[name][label] = {"seconds": t, "spp": spp, "flip": C.flip_ldr(refs[name][0], C.to_srgb(img)),
                                            "rounds": [t]}
                else:  # the same seeds give the same image: only the time changes
                    prev["rounds"].append(t)
                    prev["seconds"] = min(prev["seconds"], t)
    names = list(scenes)
    summary = []
    for label, _, den in cands:
        rs = [results[n][label] for n in names]
        reached = sum(r["flip"] <= TARGET for r in rs)
        summary.append([label, reached, geomean([r["seconds"] for r in rs]), max(r["flip"] for r in rs),
                        geomean([r["flip"] for r in rs])])
    ok = [row for row in summary if row[1] == len(names)]
    winner = min(ok, key=lambda row: row[2])[0] if ok else min(summary, key=lambda row: (-row[1], row[2]))[0]
    cheapest = {}  # per scene: the fastest candidate at FLIP <= TARGET
    for n in names:
        reach = [(results[n][label]["seconds"], label) for label, _, _ in cands if results[n][label]["flip"] <= TARGET]
        cheapest[n] = min(reach)[1] if reach else None
    per_scene = [[n, cheapest[n] or "–", results[n][cheapest[n]]["seconds"] if cheapest[n] else float("nan"),
                  results[n][cheapest[n]]["flip"] if cheapest[n] else float("nan"), results[n][winner]["seconds"],
                  results[n][winner]["flip"], results[n]["adaptive (own settings)"]["seconds"]
                  if "adaptive (own settings)" in results[n] else float("nan")] for n in names]
    fig = plot(results, names, C.OUT / "defaults.png")
    figs = [C.publish_figure(fig, "defaults.png")] if not quick else []
    time_rows = [[label] + [results[n][label]["seconds"] for n in names] for label, _, _ in cands]
    flip_rows = [[label] + [results[n][label]["flip"] for n in names] for label, _, _ in cands]
    spp_rows = [[label] + [results[n][label]["spp"] for n in names] for label, _, den in cands if not den]
    try:
        cli_md = cli_check(quick, getattr(args, "baseline", None))
    except Exception as exc:  # the in-process results must not be lost with it
        import traceback

        traceback.print_exc()
        cli_md = f"The CLI check failed: {exc!r}."
    ref_line = ", ".join(f"{n} {refs[n][1]['size'][0]}x{refs[n][1]['size'][1]} ({refs[n][1]['seconds']} s"
                         f"{', cached' if refs[n][1]['cached'] else ''})" for n in names)
    md = [
        f"Candidate default sampling settings on the seed scenes at {width} px wide, each scene's FLIP against a "
        f"uniform {ref_spp}-spp reference with the reference seed ({ref_line}; 2 workers when rendered). One warm "
        f"process, 1 worker, {1 if quick else ROUNDS} rounds alternating scenes and candidates (the order rotated "
        "each round), the best round's time; `+ denoise` includes the AOVs and the Open Image Denoise call. "
        "Progressive: `max_spp` 64, `min_spp` 1, the scene's own threshold; adaptive: the example scene's own "
        "quadrant settings. The machine is shared with other agents: times are noisy, ratios within a run less so.",
        "", *notes, "",
        f"### Which candidate reaches FLIP ≤ {TARGET} on every scene soonest", "",
        C.table(["candidate", f"scenes at FLIP ≤ {TARGET}", "time, geometric mean (s)", "worst FLIP",
                 "FLIP, geometric mean"], summary, "lrrrr"), "",
        f"Winner (every scene at FLIP ≤ {TARGET}, lowest geometric-mean time): **{winner}**." if ok else
        f"No candidate reached FLIP ≤ {TARGET} on every scene; the one reaching most, fastest: **{winner}**.", "",
        f"### Per scene: the cheapest candidate at FLIP ≤ {TARGET}", "",
        C.table(["scene", "cheapest candidate", "its time (s)", "its FLIP", "winner's time (s)", "winner's FLIP",
                 "adaptive (own settings) time (s)"], per_scene, "llrrrrr"), "",
        "### Time (s)", "", C.table(["candidate"] + names, time_rows, "l" + "r" * len(names)), "",
        "### FLIP", "", C.table(["candidate"] + names, flip_rows, "l" + "r" * len(names)), "",
        "### Mean samples per pixel", "", C.table(["candidate"] + names, spp_rows, "l" + "r" * len(names)), "",
        f"![defaults](out/{fig.name})", "",
        f"### The {CLI_SCENE} example from the command line", "", cli_md,
    ]
    if figs:
        md += ["", "Committed copy: " + ", ".join(f"[{f.name}](figures/{f.name})" for f in figs)]
    return "\n".join(md)
