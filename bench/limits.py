"""What the service's limits cost, this checkout beside a baseline revision, each on real `tessera serve` processes:

* the API's peak resident memory while ten clients read ``image.png?partial=1`` of ten queued 4096x4096 jobs at
  once (VmHWM of the API process, which runs no worker), and its resident memory before;
* a worker's resident memory before, during and after a job with the largest texture the limits allow, with and
  without ``TESSERA_WORKER_MAX_RSS``;
* the time from a cancel to the worker's next lease: one worker renders a one-tile job (128x128, 256 spp, one
  wavefront per sample), a small job waits behind it, the big one is cancelled, and the figure is the small job's
  ``started_at`` minus the big one's ``finished_at`` (the store's clock, both), at the default heartbeat (2 s);
* a worker's resident memory and time per tile on a 64x64 job with the largest OBJ the limits let through as a
  10 MB upload: one face line of 4,999,987 corners over 9 vertices (4,999,985 fan triangles, just under
  max_triangles), beside the compiled data's size; and this checkout on a 30 MB fan of 1M distinct slivers.

Each tree's kernels are compiled ahead of time first (``python -m renderer.aot build`` in it, when its build key
has no module yet): a worker on numba's JIT holds LLVM and compiles for seconds, which the figures are not about.

    .venv/bin/python -m bench limits [--baseline REV]     # the suite: writes its section of bench/RESULTS.md
    .venv/bin/python -m bench.limits [--baseline REV] [--reps N]   # prints the tables only

The baseline is checked out as in the speed suite (``bench/out/baseline-SHA``).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx

from bench import common as C
from bench import procs

DEFAULT_BASELINE = "3499138"  # the revision before bounded partial reads and cancel rings


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _proc_kib(pid: int, field: str) -> int:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith(field + ":"):
            return int(line.split()[1])
    return 0


def _cpu(pid: int) -> float:
    # the worker's CPU seconds; a worker gone is an error here (the case measures that one process)
    fields = procs.stat_fields(pid)
    if fields is None:
        raise RuntimeError(f"worker {pid} is gone")
    return procs.cpu_of(fields)


class Server:
    def __init__(self, tree: Path, data: Path, workers: int, env: dict | None = None):
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        e = {k: v for k, v in os.environ.items() if not k.startswith("TESSERA_")}
        e.update({"PYTHONPATH": str(tree), "NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1",
                  "NUMBA_CACHE_DIR": str(tree / ".cache" / "numba"), **(env or {})})
        self.log = open(data.parent / f"{data.name}.log", "ab")
        self.proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--port", str(self.port),
                                      "--workers", str(workers), "--data", str(data)], cwd=str(tree), env=e,
                                     stdout=self.log, stderr=subprocess.STDOUT, start_new_session=True)
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            try:
                if httpx.get(self.url + "/healthz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        else:
            raise RuntimeError("server did not come up")
        self.workers = workers
        while workers and len(self.worker_pids()) < workers:
            time.sleep(0.05)

    def worker_pids(self) -> list[int]:
        return procs.children(self.proc.pid)

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, 9)
            self.proc.wait()
        self.log.close()


def _scene(tree: Path, w: int, h: int, sampling: dict) -> dict:
    scene = json.loads((tree / "scenes" / "classic.json").read_text())
    scene["image"] = {"width": w, "height": h}
    scene["sampling"] = sampling
    return scene


def partial_reads(tree: Path, tmp: Path, n: int = 10) -> dict:
    srv = Server(tree, tmp / "partial", workers=0)
    try:
        with httpx.Client(base_url=srv.url, timeout=600) as c:
            scene = _scene(tree, 4096, 4096, {"mode": "uniform", "spp": 1})
            ids = [c.post("/v1/jobs", json={"scene": scene, "tile_size": 256}).json()["id"] for _ in range(n + 1)]
            idle = _proc_kib(srv.proc.pid, "VmRSS")
            # one read of another job first: the image code's own start-up (numba's sRGB kernel, OpenImageIO) is
            # then paid, and what follows is what the reads take
            assert c.get(f"/v1/jobs/{ids.pop()}/image.png?partial=1").status_code == 200
        before = _proc_kib(srv.proc.pid, "VmRSS")
        start = threading.Barrier(n)
        codes: list[int] = []

        def read(jid: str) -> None:
            with httpx.Client(base_url=srv.url, timeout=600) as c:
                start.wait()
                codes.append(c.get(f"/v1/jobs/{jid}/image.png?partial=1").status_code)

        t0 = time.perf_counter()
        threads = [threading.Thread(target=read, args=(j,)) for j in ids]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        seconds = time.perf_counter() - t0
        return {"idle": idle, "rss_before": before, "peak": _proc_kib(srv.proc.pid, "VmHWM"), "seconds": seconds,
                "ok": codes.count(200)}
    finally:
        srv.stop()


def cancel_to_lease(tree: Path, tmp: Path, reps: int) -> list[float]:
    srv = Server(tree, tmp / "cancel", workers=1)
    out = []
    try:
        (worker,) = srv.worker_pids()
        big_scene = _scene(tree, 128, 128, {"mode": "uniform", "spp": 256, "seed": 2})
        small_scene = _scene(tree, 8, 8, {"mode": "uniform", "spp": 1})
        with httpx.Client(base_url=srv.url, timeout=120) as c:
            # a warm-up render of the scene at 1 spp: a tree whose kernels are not compiled ahead of time compiles
            # them here, not inside the first measured render (a compile does not stop for a cancel)
            warm = c.post("/v1/jobs", json={"scene": dict(big_scene, sampling={"mode": "uniform", "spp": 1}),
                                            "tile_size": 128}).json()["id"]
            while c.get(f"/v1/jobs/{warm}").json()["status"] not in ("done", "failed", "cancelled"):
                time.sleep(0.05)
            for _ in range(reps):
                big = c.post("/v1/jobs", json={"scene": big_scene, "tile_size": 128}).json()["id"]
                while not c.get(f"/v1/jobs/{big}/tiles", params={"state": "leased"}).json():
                    time.sleep(0.02)
                cpu = _cpu(worker)
                while _cpu(worker) - cpu < 1.0:  # inside the render
                    time.sleep(0.02)
                small = c.post("/v1/jobs", json={"scene": small_scene, "tile_size": 8}).json()["id"]
                c.post(f"/v1/jobs/{big}/cancel")
                while (job := c.get(f"/v1/jobs/{small}").json())["status"] not in ("done", "failed", "cancelled"):
                    time.sleep(0.02)
                out.append(job["started_at"] - c.get(f"/v1/jobs/{big}").json()["finished_at"])
    finally:
        srv.stop()
    return out


def _texture_png(path: Path) -> Path:
    # the largest texture the default limits let through (max_scene_texels): 4096x4096, a checker that compresses
    # to a few tens of KB
    import numpy as np

    from renderer.imageio import write_gray8

    y, x = np.mgrid[0:4096, 0:4096]
    img = (((x // 64 + y // 64) % 2) * 200 + 30).astype(np.uint8)
    write_gray8(path, np.repeat(img[..., None], 3, axis=2))
    return path


def _rss_kib(pid: int) -> int:
    try:
        return _proc_kib(pid, "VmRSS")
    except OSError:
        return 0


def _sample_peak(srv: "Server", peak: list[int], done: threading.Event) -> None:
    # until `done`, keep peak[0] at the largest RSS (KiB) any of the server's workers has had
    while not done.is_set():
        for pid in srv.worker_pids():
            peak[0] = max(peak[0], _rss_kib(pid))
        time.sleep(0.02)


def _settled_rss(srv: "Server", timeout: float = 30.0, still: float = 3.0) -> tuple[int, int]:
    # (pid, RSS) of the server's one worker once its RSS has not changed by more than 1 MiB for `still` seconds
    # (longer than the 2 s after which an idle worker drops its large compiled scenes: service/worker.py)
    deadline, last, since = time.monotonic() + timeout, None, time.monotonic()
    while True:
        pids = srv.worker_pids()
        now = (pids[0], _rss_kib(pids[0])) if len(pids) == 1 else None
        if now is None or last is None or now[0] != last[0] or abs(now[1] - last[1]) > 1024:
            last, since = now, time.monotonic()
        elif time.monotonic() - since >= still or time.monotonic() > deadline:
            return now
        time.sleep(0.1)


def _warm_up(c: httpx.Client, tree: Path, tmp: Path) -> None:
    # an 8x8 job of the classic scene textured with an 8x8 image: what any first render loads (the image library,
    # the texture kernels, the renderer's modules) is then resident in the idle figure before as after
    import numpy as np

    from renderer.imageio import write_gray8

    png = tmp / "warm8.png"
    write_gray8(png, np.full((8, 8, 3), 128, np.uint8))
    aid = c.post("/v1/assets", content=png.read_bytes()).json()["id"]
    scene = _scene(tree, 8, 8, {"mode": "uniform", "spp": 1})
    scene["textures"] = {"warm": {"type": "image", "asset": aid}}
    scene["materials"]["white"] = dict(scene["materials"]["white"], diffuse="warm")
    jid = c.post("/v1/jobs", json={"scene": scene, "tile_size": 8}).json()["id"]
    while c.get(f"/v1/jobs/{jid}").json()["status"] not in ("done", "failed", "cancelled"):
        time.sleep(0.05)


def texture_worker(tree: Path, tmp: Path, png: Path, budget: str | None) -> dict:
    """One worker renders a 64x64 job with the 4096x4096 texture: its idle RSS before (after an 8x8 warm-up job),
    the peak RSS of any worker of the server while the job runs (sampled every 20 ms), and the RSS of the worker
    idle after it."""
    env = {"TESSERA_WORKER_MAX_RSS": budget} if budget else {}
    srv = Server(tree, tmp / f"texture-{budget or 'off'}", workers=1, env=env)
    try:
        with httpx.Client(base_url=srv.url, timeout=300) as c:
            _warm_up(c, tree, tmp)
            worker, idle = _settled_rss(srv)
            aid = c.post("/v1/assets", content=png.read_bytes()).json()["id"]
            scene = _scene(tree, 64, 64, {"mode": "uniform", "spp": 1})
            scene["textures"] = {"checker": {"type": "image", "asset": aid}}
            scene["materials"]["white"] = dict(scene["materials"]["white"], diffuse="checker")
            peak, done = [0], threading.Event()
            t = threading.Thread(target=_sample_peak, args=(srv, peak, done))
            t.start()
            jid = c.post("/v1/jobs", json={"scene": scene, "tile_size": 64}).json()["id"]
            while (job := c.get(f"/v1/jobs/{jid}").json())["status"] not in ("done", "failed", "cancelled"):
                time.sleep(0.05)
            done.set()
            t.join()
            now, after = _settled_rss(srv)  # idle again: its heap trimmed, or a fresh worker started
        return {"idle": idle, "peak": peak[0], "after": after, "status": job["status"], "recycled": now != worker}
    finally:
        srv.stop()


def _fan_obj(path: Path) -> Path:
    # the issue's fan: 9 vertices on a unit circle, one face line cycling through them, 10 MB
    import math

    ring = "".join(f"v {math.cos(2 * math.pi * k / 9):.6f} {math.sin(2 * math.pi * k / 9):.6f} 0\n" for k in range(9))
    path.write_text(ring + "f " + " ".join(str(1 + k % 9) for k in range(4_999_987)) + "\n")
    return path


def _sliver_obj(path: Path, n: int = 1_000_000) -> Path:
    # a disc of n distinct sliver triangles around one centre vertex (about 30 MB)
    import numpy as np

    a = 2 * np.pi * np.arange(n) / n
    with open(path, "w") as f:
        f.write("v 0 0 0\n")
        f.write("".join(f"v {x:.6f} {y:.6f} 0\n" for x, y in zip(np.cos(a).tolist(), np.sin(a).tolist())))
        f.write("f 1 " + " ".join(str(k + 2) for k in range(n)) + " 2\n")
    return path


_COMPILED_BYTES = r"""
import json, sys
import numpy as np
from renderer.assets import AssetResolver
from renderer.compile import compile_scene
from renderer.scene import parse_scene
cs = compile_scene(parse_scene(json.load(open(sys.argv[1]))), AssetResolver(base_dir=sys.argv[2]))
seen, total = set(), 0
def walk(o, depth):
    global total
    if isinstance(o, np.ndarray):
        ident = (o.__array_interface__["data"][0], o.nbytes)
        if ident not in seen:
            seen.add(ident)
            total += o.nbytes
    elif depth < 5 and isinstance(o, (list, tuple)):
        for x in o:
            walk(x, depth + 1)
    elif depth < 5 and isinstance(o, dict):
        for x in o.values():
            walk(x, depth + 1)
    elif depth < 5 and hasattr(o, "__dict__") and type(o).__module__.startswith("renderer"):
        walk(vars(o), depth + 1)
walk(cs, 0)
print(total)
"""


def compiled_bytes(tree: Path, scene: dict, folder: Path) -> int:
    """Bytes of the numpy arrays of `scene` compiled by `tree` (its mesh file in `folder`; Embree's own BVH not
    counted), in a process of its own."""
    doc = folder / "compiled-scene.json"
    doc.write_text(json.dumps(scene))
    e = {k: v for k, v in os.environ.items() if not k.startswith("TESSERA_")}
    e.update({"PYTHONPATH": str(tree), "NUMBA_CACHE_DIR": str(tree / ".cache" / "numba")})
    out = subprocess.run([sys.executable, "-c", _COMPILED_BYTES, str(doc), str(folder)], cwd=str(tree), env=e,
                         capture_output=True, text=True, check=True)
    return int(out.stdout.split()[-1])


def _mesh_scene(tree: Path, mesh: dict) -> dict:
    scene = _scene(tree, 64, 64, {"mode": "uniform", "spp": 1})
    scene["objects"].append({"type": "mesh", "material": "white", "transform": {"translate": [0, 1, -1]}, **mesh})
    return scene


def mesh_worker(tree: Path, tmp: Path, obj: Path, cap: float) -> dict:
    """One worker renders a 64x64 job (four 32x32 tiles, uniform 1 spp) of the classic scene with the OBJ `obj` (an
    uploaded asset): its idle RSS before, the peak RSS of any worker of the server while the job runs, the seconds
    to its first tile and per tile, and the worker's RSS idle after it.  A job not done after `cap` seconds is
    cancelled (then the times say how far it got)."""
    srv = Server(tree, tmp / f"mesh-{obj.stem}", workers=1)
    try:
        with httpx.Client(base_url=srv.url, timeout=300) as c:
            _warm_up(c, tree, tmp)
            worker, idle = _settled_rss(srv)
            aid = c.post("/v1/assets", content=obj.read_bytes()).json()["id"]
            peak, done = [0], threading.Event()
            t = threading.Thread(target=_sample_peak, args=(srv, peak, done))
            t.start()
            t0 = time.monotonic()
            r = c.post("/v1/jobs", json={"scene": _mesh_scene(tree, {"asset": aid}), "tile_size": 32})
            assert r.status_code == 202, r.text
            jid = r.json()["id"]
            first = None
            while (job := c.get(f"/v1/jobs/{jid}").json())["status"] not in ("done", "failed", "cancelled"):
                if first is None and job["progress"]["tiles_done"]:
                    first = time.monotonic() - t0
                if time.monotonic() - t0 > cap:
                    c.post(f"/v1/jobs/{jid}/cancel")
                time.sleep(0.05)
            wall = time.monotonic() - t0
            if first is None and job["progress"]["tiles_done"]:  # all its tiles landed between two polls
                first = wall
            done.set()
            t.join()
            now, after = _settled_rss(srv, timeout=60)
        tiles = job["progress"]["tiles_done"]
        return {"idle": idle, "peak": peak[0], "after": after, "status": job["status"], "tiles": tiles,
                "tiles_total": job["progress"]["tiles_total"], "first": first, "wall": wall,
                "per_tile": wall / tiles if tiles else None, "recycled": now != worker}
    finally:
        srv.stop()


def ensure_kernels(tree: Path) -> str:
    """Compile `tree`'s kernels ahead of time unless its build key has a module; return 'AOT' or 'JIT'."""
    e = {k: v for k, v in os.environ.items() if not k.startswith("TESSERA_")}
    e.update({"PYTHONPATH": str(tree), "NUMBA_CACHE_DIR": str(tree / ".cache" / "numba")})
    probe = ("import glob, sys; from renderer import jit; from renderer.aot import AOT_DIR, MODULE_PREFIX; "
             "k = jit.build_key(); print('AOT' if glob.glob(str(AOT_DIR / f'{MODULE_PREFIX}{k}*')) else 'JIT')")
    try:
        if subprocess.run([sys.executable, "-c", probe], cwd=str(tree), env=e, capture_output=True, text=True,
                          check=True).stdout.strip() == "AOT":
            return "AOT"
        C.log(f"  limits: python -m renderer.aot build in {tree}")
        subprocess.run([sys.executable, "-m", "renderer.aot", "build"], cwd=str(tree), env=e, check=True,
                       capture_output=True, timeout=1800)
        return "AOT"
    except (subprocess.SubprocessError, OSError) as exc:
        C.log(f"  limits: {tree}: kernels stay on the JIT ({exc})")
        return "JIT"


def measure(baseline: str = DEFAULT_BASELINE, reps: int = 5) -> str:
    """Run both measurements on the baseline and on this checkout; return the markdown tables."""
    from bench.suite_speed import baseline_tree

    base, short = baseline_tree(baseline)
    aot = C.ROOT / "renderer" / "_aot"
    if aot.is_dir() and not (base / "renderer" / "_aot").exists():  # kernels keyed by the renderer's sources
        import shutil

        shutil.copytree(aot, base / "renderer" / "_aot")
    kernels = {tree: ensure_kernels(tree) for tree in (base, C.ROOT)}
    rows = {}
    for label, tree in [(f"baseline {short}", base), ("this checkout", C.ROOT)]:
        with tempfile.TemporaryDirectory(prefix="tessera-limits-") as tmp:
            C.log(f"  limits: {label}: ten partial reads")
            reads = partial_reads(tree, Path(tmp))
            C.log(f"  limits: {label}: {reps} cancels")
            waits = cancel_to_lease(tree, Path(tmp), reps)
        rows[label] = (reads, waits)
        C.log(f"  limits: {label}: {reads} {waits}")
    textures = {}
    with tempfile.TemporaryDirectory(prefix="tessera-limits-") as tmp:
        png = _texture_png(Path(tmp) / "checker4096.png")
        png_kib = png.stat().st_size // 1024
        for label, tree, budget in [(f"baseline {short}", base, None), ("this checkout", C.ROOT, None),
                                    ("this checkout", C.ROOT, "400M")]:
            C.log(f"  limits: {label}: a 4096x4096 texture, worker_max_rss {budget or 'off'}")
            textures[(label, budget)] = texture_worker(tree, Path(tmp), png, budget)
            C.log(f"  limits: {textures[(label, budget)]}")
    meshes = {}
    with tempfile.TemporaryDirectory(prefix="tessera-limits-") as tmp:
        fan, sliver = _fan_obj(Path(tmp) / "fan.obj"), _sliver_obj(Path(tmp) / "sliver.obj")
        for label, tree, obj, cap in [(f"baseline {short}", base, fan, 300.0), ("this checkout", C.ROOT, fan, 300.0),
                                      ("this checkout", C.ROOT, sliver, 300.0)]:
            C.log(f"  limits: {label}: {obj.name} ({obj.stat().st_size / 1e6:.0f} MB)")
            r = mesh_worker(tree, Path(tmp), obj, cap)
            r["compiled"] = compiled_bytes(tree, _mesh_scene(tree, {"file": obj.name}), Path(tmp))
            r["mb"] = obj.stat().st_size / 1e6
            meshes[(label, obj.stem)] = r
            C.log(f"  limits: {r}")
    md = [f"Kernels: baseline {kernels[base]}, this checkout {kernels[C.ROOT]}.", "",
          "Ten concurrent `GET image.png?partial=1` of ten queued 4096x4096 jobs (tile 256), `tessera serve "
          "--workers 0` (SQLite): the API process's resident memory with the jobs stored, after one read of an "
          "eleventh job (the image code loaded), and its peak (VmHWM) after the ten:", "",
          "| tree | RSS idle (MiB) | RSS after one read (MiB) | peak RSS (MiB) | peak - after one read (MiB) | "
          "wall (s) | 200s |", "|---|---|---|---|---|---|---|"]
    for label, (r, _) in rows.items():
        md.append(f"| {label} | {r['idle'] / 1024:.0f} | {r['rss_before'] / 1024:.0f} | {r['peak'] / 1024:.0f} | "
                  f"{(r['peak'] - r['rss_before']) / 1024:.0f} | {r['seconds']:.1f} | {r['ok']}/10 |")
    md += ["", f"Time from a cancel to the worker's next lease (one worker, default heartbeat 2 s; a 128x128 "
           f"256-spp one-tile job cancelled 1 s of CPU into its render, an 8x8 job queued behind; {reps} runs after a "
           "warm-up render; goal <= 1 s):", "", "| tree | median (s) | max (s) | all (s) |", "|---|---|---|---|"]
    for label, (_, w) in rows.items():
        md.append(f"| {label} | {statistics.median(w):.2f} | {max(w):.2f} | {', '.join(f'{x:.2f}' for x in w)} |")
    md += ["", f"A worker rendering a 64x64 job textured with a 4096x4096 image (a {png_kib} KB PNG, the largest "
           "max_scene_texels allows), one worker, uniform 1 spp: its resident memory idle before (after an 8x8 "
           "warm-up job with a small texture), the peak of any worker while the job ran, and the worker's idle after "
           "it (once its RSS holds still for 3 s: an idle worker has trimmed its heap, a recycled one has been "
           "replaced):", "",
           "| tree | worker_max_rss | idle before (MiB) | peak (MiB) | idle after (MiB) | recycled |", "|---|---|---|---|---|---|"]
    for (label, budget), r in textures.items():
        md.append(f"| {label} | {budget or 'off'} | {r['idle'] / 1024:.0f} | {r['peak'] / 1024:.0f} | "
                  f"{r['after'] / 1024:.0f} | {'yes' if r['recycled'] else 'no'} |")
    md += ["", "A worker rendering a 64x64 job (four 32x32 tiles, uniform 1 spp) of the classic scene with an uploaded "
           "OBJ, one worker, idle figures as above: `fan` is one face line of 4,999,987 corners over 9 vertices (4,999,985 triangles, just "
           "under max_triangles), `sliver` a disc of 1,000,000 distinct sliver triangles around one vertex. Compiled: "
           "the numpy arrays of the compiled scene (Embree's BVH not counted). A job not done after 300 s is "
           "cancelled; peak / compiled only where the compiled data is over 1 MiB:", "",
           "| tree | mesh | file (MB) | compiled (MiB) | idle before (MiB) | peak (MiB) | peak / compiled | first tile (s) "
           "| per tile (s) | tiles | idle after (MiB) |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for (label, name), r in meshes.items():
        first = f"{r['first']:.1f}" if r["first"] is not None else f"> {r['wall']:.0f}"
        per = f"{r['per_tile']:.2f}" if r["per_tile"] is not None else "-"
        ratio = f"{r['peak'] * 1024 / r['compiled']:.1f}" if r["compiled"] > 2**20 else "-"
        md.append(f"| {label} | {name} | {r['mb']:.0f} | {r['compiled'] / 2**20:.2f} | {r['idle'] / 1024:.0f} | "
                  f"{r['peak'] / 1024:.0f} | {ratio} | {first} | {per} | "
                  f"{r['tiles']}/{r['tiles_total']} {r['status']} | {r['after'] / 1024:.0f} |")
    return "\n".join(md)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.limits")
    ap.add_argument("--baseline", default=DEFAULT_BASELINE, help=f"revision to compare with (default {DEFAULT_BASELINE})")
    ap.add_argument("--reps", type=int, default=5, help="cancels per revision (default 5)")
    args = ap.parse_args(argv)
    print(measure(args.baseline, args.reps))
    return 0


if __name__ == "__main__":
    sys.exit(main())
