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
    shutil.rmtree(work, ignore_errors=True)
    md = [f"### Start-up by layer (fresh processes, empty {WIDTH}x{HEIGHT} scene, medians of {rounds} rounds)", "",
          "Steps timed inside bench/startup_probe.py, which imports each layer in turn and then runs `tessera render` "
          "(1 worker: a scene with nothing to trace starts none); the first row is the probe's wall time seen from "
          "outside minus its steps.", "",
          C.table(["step", "median (s)", "share"], rows), "",
          f"The probe's median wall time: **{total:.3f} s** (best {min(walls):.3f} s); `python -c pass`: best "
          f"{min(interp):.3f} s" + (f"; POV-Ray on the same empty scene: median {float(np.median(pov_walls)):.3f} s, "
                                    f"best {min(pov_walls):.3f} s" if have_pov else "") + ". "
          f"The interpreter, numpy and pydantic take **{lib:.3f} s ({lib / total:.0%})** before any Tessera code runs."]
    return "\n".join(md)
