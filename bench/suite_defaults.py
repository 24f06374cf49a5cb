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
renders the translucency example at its own size with its cheapest setting, the winner's and uniform
4 spp (a yardstick for the load: the quadrant scheme takes minutes there on a loaded machine and is
left out), against a reference at that size.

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
CLI_SCENE, CLI_REF_SPP, CLI_WORKERS = "translucency", 64, 2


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


def cli_check(labels: list[str], quick: bool) -> str:
    """`tessera render` of the translucency example at its own size with the settings `labels` (raw candidates'
    labels), fresh processes, CLI_WORKERS workers, the settings alternating over two rounds; FLIP against a
    reference at that size."""
    from bench import suite_povray as SP

    base = C.demo_scene(CLI_SCENE)
    if base is None:
        return f"`scenes/{CLI_SCENE}.json` is missing: the CLI check is skipped."
    if quick:
        base = base.scaled(160)
    w, h = base.doc["image"]["width"], base.doc["image"]["height"]
    spp = QUICK_REF_SPP if quick else CLI_REF_SPP
    ref, meta = C.reference(C.reference_doc(base), spp, workers=CLI_WORKERS)
    ref_s = C.to_srgb(ref)
    work = C.OUT / "defaults_cli"
    work.mkdir(parents=True, exist_ok=True)
    if (C.SCENES / "assets").is_dir():  # the scene's `file` references resolve against its own folder
        shutil.copytree(C.SCENES / "assets", work / "assets", dirs_exist_ok=True)
    tfs = {label: tf for label, tf, den in CANDIDATES if not den}
    rows = []
    old_path = os.environ.get("PYTHONPATH")  # the CLI processes import this checkout
    os.environ["PYTHONPATH"] = os.pathsep.join([str(C.ROOT)] + ([old_path] if old_path else []))
    try:
        labels = list(dict.fromkeys(label.replace(" + denoise", "") for label in labels))
        walls: dict[str, list[float]] = {label: [] for label in labels}
        for rnd in range(2):
            for label in labels if rnd == 0 else labels[::-1]:
                jf = work / f"{CLI_SCENE}_{label.replace(' ', '_').replace('=', '')}.json"
                jf.write_text(json.dumps(tfs[label](base).doc))
                C.log(f"  cli {CLI_SCENE}: {label}")
                walls[label].append(SP.wall(SP.tessera_cmd(jf, jf.with_suffix(".png"), CLI_WORKERS), work))
        for label in labels:
            png = work / f"{CLI_SCENE}_{label.replace(' ', '_').replace('=', '')}.png"
            rows.append([label, min(walls[label]), max(walls[label]), C.flip_ldr(ref_s, SP.read_png(png)[..., :3])])
    finally:
        if old_path is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = old_path
    return "\n".join([
        f"`tessera render scenes/{CLI_SCENE}.json` with the setting as its sampling block, {w}x{h} (its own size), "
        f"`--workers {CLI_WORKERS}`, fresh processes, two rounds alternating the settings (wall, start-up included); FLIP against uniform "
        f"{spp} spp at that size ({meta['seconds']} s with {CLI_WORKERS} workers when rendered"
        f"{', cached' if meta['cached'] else ''}).", "",
        C.table(["setting", "best wall (s)", "other run (s)", "FLIP"], rows, "lrrr")])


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
        cli_md = cli_check([c for c in (cheapest.get(CLI_SCENE), winner, "uniform 4 spp")
                            if c and not c.startswith("adaptive")], quick)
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
