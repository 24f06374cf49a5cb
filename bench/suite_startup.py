"""Where a fresh `tessera render` spends its start-up: the interpreter, each import layer, the work.

Each round runs, in turns, three fresh processes: the interpreter alone (``python -c pass``);
bench/startup_probe.py, which imports numpy, pydantic, the scene models, the rest of the renderer and
OpenImageIO one after another and then runs `tessera render` of an empty 512x384 scene to PNG,
timing each step from inside; and POV-Ray rendering the same empty scene.  A layer's cost is the
median of its step over the rounds; the probe's whole wall time, seen from outside, is compared with
the interpreter's and POV-Ray's best.  Every process inherits the bench's ``OMP_NUM_THREADS=1``
(bench/__main__.py); the probe also makes the entry points' call (renderer/runtime.py).

What the breakdown shows (bench/RESULTS.md, section ``startup``): numpy and pydantic cost most of
the start-up before any Tessera code runs, which puts the 0.3 s start-up target of issue 11 below
what this stack can reach on a machine like the bench's.

A script that renders many scene variants need not pay it per scene: `tessera render a.json b.json ...`
renders them one after another in one process (renderer/cli.py).  The second table times BATCH variants
of scenes/classic.json (160x120, 1 spp, each its own seed and field of view) both ways, in turns: one
fresh `tessera render` per scene, and one `tessera render` of all of them (2 workers each time).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench import common as C
from bench import pov
from bench.suite_povray import pov_cmd, wall

ROUNDS = 15
BATCH = 12  # variants in the batch comparison
BATCH_ROUNDS = 3
WIDTH, HEIGHT = 512, 384
LAYERS = [("numpy", "numpy"), ("pydantic", "pydantic (pydantic.main)"), ("scene", "the scene models (renderer/scene.py)"),
          ("renderer", "the rest of the renderer (compile, render, cli)"), ("oiio", "OpenImageIO"),
          ("work", "parse, compile, render, write the PNG (`tessera render`'s main)")]


def probe(scene: Path, out: Path) -> tuple[float, dict[str, float]]:
    """Return (wall time seen from outside, the probe's own step times) of one fresh probe process."""
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, str(C.BENCH / "startup_probe.py"), str(scene), str(out)], cwd=str(C.ROOT),
                       capture_output=True, text=True, check=True)
    return time.perf_counter() - t0, json.loads(r.stdout.strip().splitlines()[-1])


def variants(work: Path, count: int) -> list[Path]:
    """Write `count` small variants of scenes/classic.json into `work`; return their paths."""
    doc = json.loads((C.ROOT / "scenes" / "classic.json").read_text())
    paths = []
    for i in range(count):
        v = json.loads(json.dumps(doc))
        v["image"] = {"width": 160, "height": 120}
        v["sampling"] = {"mode": "uniform", "spp": 1, "seed": 100 + i}
        v["camera"]["fov"] = 36 + i
        path = work / f"variant{i:02d}.json"
        path.write_text(json.dumps(v))
        paths.append(path)
    return paths


def batch_rows(work: Path, rounds: int, count: int) -> list[list]:
    """Return table rows: seconds per scene for `count` variants rendered one process each and in one call."""
    scenes = variants(work, count)
    tessera = [sys.executable, "-m", "service.cli", "render"]
    one_each, together = [], []
    for r in range(rounds):
        C.log(f"  startup: batch round {r + 1} of {rounds}")
        t0 = time.perf_counter()
        for path in scenes:
            wall(tessera + [str(path), "-o", str(work / f"{path.stem}-alone.png"), "--workers", "2", "-q"], C.ROOT)
        one_each.append((time.perf_counter() - t0) / count)
        t = wall(tessera + [str(p) for p in scenes] + ["-o", str(work / "{stem}-batch.png"), "--workers", "2", "-q"],
                 C.ROOT)
        together.append(t / count)
        for path in scenes:  # the same images either way
            if (work / f"{path.stem}-alone.png").read_bytes() != (work / f"{path.stem}-batch.png").read_bytes():
                raise RuntimeError(f"{path.name}: the batch image differs from the one rendered alone")
    a, b = float(np.median(one_each)), float(np.median(together))
    return [[f"{count} scenes, a fresh `tessera render` each", a, a * count, 1.0],
            [f"{count} scenes, one `tessera render` of all", b, b * count, a / b]]


def run(args) -> str:
    rounds = 4 if args.quick else ROUNDS
    work = Path(tempfile.mkdtemp(prefix="tessera-startup-"))
    scene = work / "empty.json"
    scene.write_text(json.dumps({"image": {"width": WIDTH, "height": HEIGHT}}))
    pov_file = work / "empty.pov"
    pov_file.write_text(pov.EMPTY_SCENE)
    have_pov = shutil.which("povray") is not None
    walls, steps, interp, pov_walls = [], {k: [] for k, _ in LAYERS}, [], []
    for r in range(rounds):
        C.log(f"  startup: round {r + 1} of {rounds}")
        interp.append(wall([sys.executable, "-c", "pass"], C.ROOT))
        w, st = probe(scene, work / "empty.png")
        walls.append(w)
        for k, _ in LAYERS:
            steps[k].append(st[k])
        if have_pov:
            pov_walls.append(wall(pov_cmd(pov_file, work / "empty_p.png", WIDTH, HEIGHT, ["-A"], 1), C.ROOT))
    med = {k: float(np.median(v)) for k, v in steps.items()}
    total = float(np.median(walls))
    rest = total - sum(med.values())  # the interpreter's start, before the probe's first line, and its exit
    rows = [["the interpreter's start and the exit (the rest of the probe's wall time)", rest, rest / total]]
    rows += [[label, med[k], med[k] / total] for k, label in LAYERS]
    lib = rest + med["numpy"] + med["pydantic"]
    count = 4 if args.quick else BATCH
    batch = batch_rows(work, 1 if args.quick else BATCH_ROUNDS, count)
    shutil.rmtree(work, ignore_errors=True)
    md = [f"### Start-up by layer (fresh processes, empty {WIDTH}x{HEIGHT} scene, medians of {rounds} rounds)", "",
          "Steps timed inside bench/startup_probe.py, which imports each layer in turn and then runs `tessera render` "
          "(1 worker: a scene with nothing to trace starts none); the first row is the probe's wall time seen from "
          "outside minus its steps.", "",
          C.table(["step", "median (s)", "share"], rows), "",
          f"The probe's median wall time: **{total:.3f} s** (best {min(walls):.3f} s); `python -c pass`: best "
          f"{min(interp):.3f} s" + (f"; POV-Ray on the same empty scene: median {float(np.median(pov_walls)):.3f} s, "
                                    f"best {min(pov_walls):.3f} s" if have_pov else "") + ". "
          f"The interpreter, numpy and pydantic take **{lib:.3f} s ({lib / total:.0%})** before any Tessera code runs.",
          "", f"### Many scenes in one call ({count} variants of classic at 160x120, 1 spp, 2 workers; medians of "
          f"{1 if args.quick else BATCH_ROUNDS} rounds)", "",
          "Wall time around the commands; the images are byte-identical either way (checked every round).", "",
          C.table(["how", "s per scene", "s in all", "speed-up"], batch)]
    return "\n".join(md)
