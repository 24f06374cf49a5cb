"""Shared machinery of the benchmark suites: scenes, timed renders, metrics, the reference
cache, ray recording/replay, curve interpolation, tables, plots and bench/RESULTS.md sections."""

from __future__ import annotations

import copy
import datetime as _dt
import hashlib
import json
import os
import platform
import re
import sys
import time
from pathlib import Path
from typing import Any, Iterable

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "bench"
OUT = BENCH / "out"
CACHE = BENCH / "cache"
FIGURES = BENCH / "figures"
SCENES = ROOT / "scenes"
BENCH_SCENES = BENCH / "scenes"
RESULTS = BENCH / "RESULTS.md"


for _d in (OUT, CACHE):
    _d.mkdir(parents=True, exist_ok=True)


def log(*a: Any) -> None:
    print(*a, file=sys.stderr, flush=True)


# --------------------------------------------------------------------------- scenes


class SceneDoc:
    """A scene document plus the folder its `file` references resolve against.

    Bench scenes in bench/scenes/ may name `"$assets": "../../scenes"` (stripped before
    parsing): their `file` references then resolve against scenes/ where the shared
    assets live (the renderer refuses paths that leave the scene's folder).
    """

    def __init__(self, doc: dict, base_dir: Path, name: str):
        self.doc = doc
        self.base_dir = Path(base_dir)
        self.name = name

    @classmethod
    def load(cls, path: str | Path, name: str | None = None) -> "SceneDoc":
        path = Path(path)
        doc = json.loads(path.read_text())
        base = path.parent
        if "$assets" in doc:
            base = (path.parent / doc.pop("$assets")).resolve()
        return cls(doc, base, name or path.stem)

    def variant(self, name: str | None = None, **changes: Any) -> "SceneDoc":
        """Return a copy with top-level keys replaced; `sampling=` and `image=` are merged."""
        doc = copy.deepcopy(self.doc)
        for k, v in changes.items():
            if k in ("sampling", "image", "camera") and isinstance(v, dict):
                doc[k] = {**doc.get(k, {}), **v}
            else:
                doc[k] = v
        return SceneDoc(doc, self.base_dir, name or self.name)

    def scaled(self, width: int) -> "SceneDoc":
        """Return the scene at `width` pixels wide, keeping the aspect ratio."""
        im = self.doc.get("image", {"width": 640, "height": 480})
        h = max(1, round(im.get("height", 480) * width / im.get("width", 640)))
        return self.variant(image={"width": width, "height": h})

    def uniform(self, spp: int) -> "SceneDoc":
        return self.variant(sampling={"mode": "uniform", "spp": int(spp)})

    def adaptive(self, threshold: Iterable[float], depth: int) -> "SceneDoc":
        return self.variant(sampling={"mode": "adaptive", "threshold": [float(t) for t in threshold],
                                      "max_depth": int(depth)})

    def progressive(self, target_error: float, max_spp: int = 64) -> "SceneDoc":
        return self.variant(sampling={"mode": "progressive", "target_error": float(target_error),
                                      "max_spp": int(max_spp)})

    def parsed(self):
        from renderer.scene import parse_scene

        return parse_scene(self.doc)

    def resolver(self):
        from renderer.assets import AssetResolver

        return AssetResolver(base_dir=self.base_dir)

    def content_hash(self) -> str:
        """sha256 of the canonical scene JSON and the bytes of every file it references."""
        h = hashlib.sha256(self.parsed().content_hash().encode())
        for f in sorted(set(re.findall(r'"file":\s*"([^"]+)"', json.dumps(self.doc)))):
            p = self.base_dir / f
            if p.is_file():
                h.update(f.encode())
                h.update(hashlib.sha256(p.read_bytes()).digest())
        return h.hexdigest()


def demo_scene(name: str) -> SceneDoc | None:
    """Return scenes/<name>.json if it exists (the demo scenes of docs/origins.md live there)."""
    p = SCENES / f"{name}.json"
    return SceneDoc.load(p) if p.exists() else None


def renderer_hash() -> str:
    """Hash of the renderer's sources: a cached reference is stale when the renderer changes."""
    h = hashlib.sha256()
    for p in sorted((ROOT / "renderer").rglob("*.py")):
        h.update(p.relative_to(ROOT).as_posix().encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


# --------------------------------------------------------------------------- rendering


def warm() -> None:
    from renderer.render import warm as _warm

    _warm()
    try:  # texture / volume kernels too
        from renderer.textures import noise as nz

        perm = nz.make_lattice(0)
        nz.noise(np.zeros((2, 3)), perm)
        nz.turbulence(np.zeros((2, 3)), perm, 2, 2.0, 0.5)
    except Exception:  # pragma: no cover - optional
        pass


class Run:
    """One timed render: settings label, wall time, film, stats."""

    def __init__(self, label: str, family: str, seconds: float, film, setting: Any = None, **extra: Any):
        self.label = label
        self.family = family
        self.seconds = seconds
        self.film = film
        self.rgb = film.rgb if film is not None else None
        self.stats = dict(film.stats) if film is not None else {}
        self.setting = setting
        self.metrics: dict[str, float] = {}
        self.extra = extra

    @property
    def spp(self) -> float:
        return float(self.film.samples.mean()) if self.film is not None else float("nan")

    def rays(self) -> int:
        from renderer.stats import ray_count

        return ray_count(self.stats)


def render_film(sd: SceneDoc, workers: int = 1, tile_size: int = 64, aovs: bool = False):
    """Render in this process (workers=1) or a fresh pool; return (film, seconds) excluding compile.

    `aovs` also fills ``film.aovs`` (first-hit albedo, N, Z, id; see renderer.render.render)."""
    from renderer.compile import get_compiled
    from renderer.render import render

    scene = sd.parsed()
    res = sd.resolver()
    cs = get_compiled(scene, res)  # compile outside the timing (once per scene per process)
    if cs.accel.has_triangles and not getattr(cs.accel, "small_mesh", False) and workers <= 1:  # a parent that built Embree forks through the slower fork server
        cs.accel.embree()
    t0 = time.perf_counter()
    film = render(scene, res, tile_size=tile_size, workers=workers, aovs=aovs) if aovs else \
        render(scene, res, tile_size=tile_size, workers=workers)
    return film, time.perf_counter() - t0


def timed_run(sd: SceneDoc, label: str, family: str, setting: Any = None, workers: int = 1,
              min_time: float = 1.0, repeats: int = 3) -> Run:
    """Render; renders faster than `min_time` are repeated (up to `repeats`) and the best time kept."""
    film, best = render_film(sd, workers)
    n = 1
    while best < min_time and n < repeats:
        _, t = render_film(sd, workers)
        best = min(best, t)
        n += 1
    return Run(label, family, best, film, setting)


REF_SEED_OFFSET = 1_000_003  # a reference's sampling seed is the scene's plus this (reference_doc)


def reference_doc(sd: SceneDoc) -> SceneDoc:
    """Return the scene with a reference's sampling seed: an image rendered with the scene's own seed
    shares its first samples with a same-seed reference, which would understate its error."""
    seed = int(sd.doc.get("sampling", {}).get("seed", 0))
    return sd.variant(name=sd.name, sampling={"seed": seed + REF_SEED_OFFSET, "sequence": "sobol"})


def reference(sd: SceneDoc, spp: int, workers: int = 2, tag: str = "") -> tuple[np.ndarray, dict]:
    """Return (rgb, meta) of a converged uniform `spp` reference, cached content-hashed in bench/cache/."""
    ref = sd.uniform(spp)
    key = hashlib.sha256(f"{ref.content_hash()}|{renderer_hash()}|{tag}".encode()).hexdigest()[:24]
    f = CACHE / f"ref-{sd.name}-{key}.npz"
    if f.exists():
        z = np.load(f, allow_pickle=False)
        meta = json.loads(str(z["meta"]))
        meta["cached"] = True
        return z["rgb"], meta
    log(f"  reference {sd.name}: uniform {spp} spp, {workers} workers (cached as {f.name}) ...")
    film, t = render_film(ref, workers=workers)
    meta = {"spp": spp, "seconds": round(t, 2), "key": key, "scene": sd.name,
            "size": [film.width, film.height], "date": _dt.date.today().isoformat()}
    np.savez_compressed(f, rgb=film.rgb, meta=json.dumps(meta))
    meta["cached"] = False
    return film.rgb, meta


def scenes_with_references(names: Iterable[str], quick: bool, workers: int, dof_aperture: float = 0.0):
    """Yield (name, scene, reference rgb) for the seed scenes `names` that exist: each scene scaled to 160
    (quick) or 512 pixels wide (with `dof_aperture`, its camera given that lens radius), its reference uniform
    32 or 128 spp with the reference seed (`reference_doc`)."""
    for name in names:
        sd = demo_scene(name)
        if sd is None:
            continue
        sd = sd.scaled(160 if quick else 512)
        if dof_aperture:
            sd = sd.variant(name=f"{name}_dof", camera={**sd.doc["camera"], "aperture": dof_aperture})
        ref, _ = reference(reference_doc(sd), 32 if quick else 128, workers=workers)
        yield name, sd, ref


# --------------------------------------------------------------------------- metrics


def to_srgb(lin: np.ndarray) -> np.ndarray:
    x = np.clip(np.asarray(lin, np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def from_srgb(s: np.ndarray) -> np.ndarray:
    s = np.asarray(s, np.float64)
    return np.where(s <= 0.04045, s / 12.92, ((s + 0.055) / 1.055) ** 2.4)


def flip_ldr(ref_srgb: np.ndarray, test_srgb: np.ndarray) -> float:
    """Mean LDR-FLIP between two sRGB-encoded images in [0, 1] (flip_evaluator, 67 ppd)."""
    import flip_evaluator as flip

    r = np.ascontiguousarray(np.clip(ref_srgb, 0, 1), np.float32)
    t = np.ascontiguousarray(np.clip(test_srgb, 0, 1), np.float32)
    _, mean, _ = flip.evaluate(r, t, "LDR", applyMagma=False)
    return float(mean)


def metrics(ref_lin: np.ndarray, test_lin: np.ndarray) -> dict[str, float]:
    """RMSE and relMSE on linear radiance, PSNR and FLIP on the sRGB 8-bit-range display image."""
    r = np.asarray(ref_lin, np.float64)
    t = np.asarray(test_lin, np.float64)
    diff = t - r
    rmse = float(np.sqrt(np.mean(diff ** 2)))
    relmse = float(np.mean(diff ** 2 / (r ** 2 + 1e-2)))
    rs, ts = to_srgb(r), to_srgb(t)
    mse = float(np.mean((rs - ts) ** 2))
    psnr = float(10 * np.log10(1.0 / mse)) if mse > 0 else float("inf")
    return {"rmse": rmse, "relmse": relmse, "psnr": psnr, "flip": flip_ldr(rs, ts)}


def score(runs: list[Run], ref: np.ndarray) -> None:
    for r in runs:
        r.metrics = metrics(ref, r.rgb)


# --------------------------------------------------------------------------- curves


def envelope(times: Iterable[float], errs: Iterable[float]) -> tuple[np.ndarray, np.ndarray]:
    """Return the Pareto front (time ascending, error strictly decreasing) of (time, error) points."""
    pts = sorted(zip(times, errs))
    ts, es = [], []
    for t, e in pts:
        if not np.isfinite(e) or e <= 0:
            continue
        if not es or e < es[-1]:
            ts.append(t)
            es.append(e)
    return np.array(ts), np.array(es)


def time_at_error(times, errs, target: float) -> float:
    """Time to reach error <= target, interpolated on the log-log Pareto front (nan if never reached)."""
    ts, es = envelope(times, errs)
    if not len(ts) or es[-1] > target:
        return float("nan")
    if es[0] <= target:
        return float(ts[0])  # reached already at the cheapest setting (upper bound)
    i = int(np.argmax(es <= target))
    lt0, lt1, le0, le1 = np.log(ts[i - 1]), np.log(ts[i]), np.log(es[i - 1]), np.log(es[i])
    f = (np.log(target) - le0) / (le1 - le0)
    return float(np.exp(lt0 + f * (lt1 - lt0)))


def error_at_time(times, errs, t: float) -> float:
    """Error reached at time t, interpolated on the log-log Pareto front (nan outside its range)."""
    ts, es = envelope(times, errs)
    if not len(ts) or t < ts[0] or t > ts[-1]:
        return float("nan")
    if len(ts) == 1:
        return float(es[0])
    return float(np.exp(np.interp(np.log(t), np.log(ts), np.log(es))))


# --------------------------------------------------------------------------- tables and output


def fmt(x: Any, nd: int = 3) -> str:
    if isinstance(x, str):
        return x
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "–"
    if isinstance(x, (int, np.integer)):
        return f"{x:,}"
    ax = abs(x)
    if ax >= 1000:
        return f"{x:,.0f}"
    if ax >= 100:
        return f"{x:.0f}"
    if ax >= 10:
        return f"{x:.1f}"
    if ax >= 0.01 or ax == 0:
        return f"{x:.{nd}f}"
    return f"{x:.2e}"


def table(headers: list[str], rows: list[list[Any]], align: str | None = None) -> str:
    align = align or ("l" + "r" * (len(headers) - 1))
    sep = ["---" if a == "l" else "---:" for a in align]
    out = ["| " + " | ".join(headers) + " |", "| " + " | ".join(sep) + " |"]
    for r in rows:
        out.append("| " + " | ".join(fmt(c) for c in r) + " |")
    return "\n".join(out)


def rays_per_s(run: Run) -> str:
    """Compact 'kind M/s' summary of the ray rates of a run."""
    # renderer.stats imported here, not at the top: bench/speed_worker.py loads this file under revisions
    # that predate it
    from renderer.stats import RAY_KINDS

    parts = []
    for k in (*RAY_KINDS, "volume_steps"):  # volume steps are work, not rays, but have a rate too
        n = run.stats.get(k, 0)
        if n:
            short = {"camera": "cam", "shadow": "shd", "reflection": "refl", "refraction": "refr",
                     "glossy": "glos", "translucent": "trl", "volume_steps": "vol"}[k]
            parts.append(f"{short} {n / run.seconds / 1e6:.2f}")
    return ", ".join(parts)


def run_table(runs: list[Run]) -> str:
    rows = []
    for r in runs:
        m = r.metrics
        rows.append([r.label, r.seconds, r.spp, r.rays() / r.seconds / 1e6, rays_per_s(r),
                     m.get("rmse"), m.get("relmse"), m.get("psnr"), m.get("flip")])
    return table(["setting", "time (s)", "spp (mean)", "Mrays/s", "Mrays/s by kind", "RMSE", "relMSE",
                  "PSNR (dB)", "FLIP"], rows, "lrrrlrrrr")


def plot_curves(path: Path, title: str, families: dict[str, list[tuple[float, float, float]]],
                ylabels=("FLIP", "relMSE"), marks: dict[str, list[tuple[float, float]]] | None = None,
                hlines: Iterable[float] = (0.05, 0.02)) -> Path:
    """Log-log error-vs-time plot; families[name] = [(time, flip, relmse), ...]."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ncol = len(ylabels)
    fig, axes = plt.subplots(1, ncol, figsize=(5.2 * ncol, 3.9), dpi=80)
    axes = np.atleast_1d(axes)
    for ai, ax in enumerate(axes):
        for name, pts in families.items():
            pts = sorted(p for p in pts if np.isfinite(p[1 + ai]) and p[1 + ai] > 0)
            if not pts:
                continue
            ax.plot([p[0] for p in pts], [p[1 + ai] for p in pts], "o-", ms=4, lw=1.4, label=name)
        if ai == 0:
            for h in hlines:
                ax.axhline(h, color="0.6", lw=0.8, ls="--")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("wall time (s)")
        ax.set_ylabel(ylabels[ai])
        ax.grid(True, which="both", alpha=0.25)
    axes[0].legend(fontsize=7, loc="best")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


PUBLISH = True  # whether full runs copy their plots into bench/figures/ (`python -m bench --no-write` clears it)


def publish_figure(src: Path, name: str) -> Path:
    """Copy a plot into bench/figures/ (committed, kept small) and return its path; with PUBLISH off, return `src`
    and leave bench/figures/ alone (a --no-write run changes no committed file)."""
    if not PUBLISH:
        return src
    FIGURES.mkdir(parents=True, exist_ok=True)
    dst = FIGURES / name
    dst.write_bytes(src.read_bytes())
    if dst.stat().st_size > 150_000:
        log(f"  warning: {dst} is {dst.stat().st_size // 1000} KB")
    return dst


def machine() -> str:
    from renderer.jit import mode

    kernels = "kernels compiled ahead of time" if mode() == "aot" else "kernels on numba's JIT"
    return f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, {kernels}"


def write_section(suite: str, body: str, command: str) -> None:
    """Replace (or append) the <!-- suite:NAME --> section of bench/RESULTS.md."""
    head = (f"<!-- suite:{suite} -->\n## {suite}\n\n"
            f"`{command}` — {_dt.datetime.now().strftime('%Y-%m-%d %H:%M')}, {machine()}\n\n")
    # link the committed copy of a plot when there is one (bench/out/ is not committed)
    body = re.sub(r"\]\(out/([^)]+\.png)\)",
                  lambda m: f"](figures/{m.group(1)})" if (FIGURES / m.group(1)).exists() else m.group(0), body)
    block = head + body.strip() + f"\n\n<!-- /suite:{suite} -->"
    text = RESULTS.read_text() if RESULTS.exists() else (
        "# Tessera benchmark results\n\nWritten by `python -m bench` (see bench/README.md); each section is "
        "replaced by the suite that produced it.\n\n")
    pat = re.compile(rf"<!-- suite:{re.escape(suite)} -->.*?<!-- /suite:{re.escape(suite)} -->", re.S)
    if pat.search(text):
        text = pat.sub(lambda _: block, text)
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    RESULTS.write_text(text)


# --------------------------------------------------------------------------- ray recording and replay


class RayRecorder:
    """Records every batch the renderer sends to Accelerator.intersect / occluded (origins,
    directions, tmax), so it can be replayed through the bare traversal kernels."""

    def __init__(self):
        self.batches: list[tuple[str, np.ndarray, np.ndarray, np.ndarray | None]] = []

    def __enter__(self):
        from renderer import accel as A

        self._A = A
        self._orig = (A.Accelerator.intersect, A.Accelerator.occluded)
        rec = self.batches
        oi, oo = self._orig

        def intersect(acc, o, d, tmax=None):
            rec.append(("intersect", np.array(o), np.array(d), None if tmax is None else np.array(tmax)))
            return oi(acc, o, d, tmax)

        def occluded(acc, o, d, tmax):
            rec.append(("occluded", np.array(o), np.array(d), np.array(tmax)))
            return oo(acc, o, d, tmax)

        A.Accelerator.intersect, A.Accelerator.occluded = intersect, occluded
        return self

    def __exit__(self, *exc):
        self._A.Accelerator.intersect, self._A.Accelerator.occluded = self._orig
        return False

    @property
    def rays(self) -> int:
        return sum(len(b[1]) for b in self.batches)


def replay(acc, batches, repeats: int = 2) -> dict[str, float]:
    """Time the recorded batches through pure traversal: embreex `run` on float32 copies prepared
    beforehand (triangles; the brute-force kernels for a small mesh, as the renderer uses) and the numba
    analytic kernels with preallocated outputs.  Best of `repeats`."""
    from renderer import accel as A

    prepared = []
    for kind, o, d, tmax in batches:
        n = len(o)
        if n == 0:
            continue
        t = np.full(n, A.T_INF) if tmax is None else np.asarray(tmax, np.float64)
        item = {"kind": kind, "o": np.ascontiguousarray(o), "d": np.ascontiguousarray(d), "t": t, "n": n}
        if acc.has_triangles and not getattr(acc, "small_mesh", False):
            item["o32"] = np.ascontiguousarray(o - acc.centre, dtype=np.float32)
            item["d32"] = np.ascontiguousarray(d, dtype=np.float32)
            item["dist"] = np.minimum(t, 3e37).astype(np.float32)
        prepared.append(item)
    small = acc.has_triangles and getattr(acc, "small_mesh", False)  # brute-force triangles, as the renderer does
    scene = acc.embree() if acc.has_triangles and not small else None
    best = {"embree": float("inf"), "analytic": float("inf")}
    for _ in range(repeats):
        te = ta = 0.0
        for it in prepared:
            n = it["n"]
            if small:
                tt = it["t"].copy()
                if it["kind"] == "intersect":
                    kind = np.full(n, -1, np.int8)
                    prim = np.full(n, -1, np.int64)
                    uu, vv = np.zeros(n), np.zeros(n)
                    t0 = time.perf_counter()
                    A.intersect_triangles(it["o"], it["d"], acc.tri_corners, acc.tri_margin, tt, kind, prim, uu, vv)
                else:
                    out = np.zeros(n, bool)
                    t0 = time.perf_counter()
                    A.occluded_triangles(it["o"], it["d"], tt, acc.tri_corners, acc.tri_margin, out)
                te += time.perf_counter() - t0
            if scene is not None:
                dist = it["dist"].copy()  # embree overwrites dists
                t0 = time.perf_counter()
                if it["kind"] == "intersect":
                    scene.run(it["o32"], it["d32"], dists=dist, output=1)
                else:
                    scene.run(it["o32"], it["d32"], dists=dist, query="OCCLUDED")
                te += time.perf_counter() - t0
            if acc.has_analytic:
                tt = it["t"].copy()
                if it["kind"] == "intersect":
                    kind = np.full(n, -1, np.int8)
                    prim = np.full(n, -1, np.int64)
                    face = np.full(n, -1, np.int8)
                    records = hasattr(acc, "analytic")  # the kernels take records (a baseline tree may not)
                    if records:
                        prims, rec = acc.analytic, A.Hit(tt, kind, prim, np.zeros(n), np.zeros(n), face)
                    t0 = time.perf_counter()
                    if records:
                        A.intersect_analytic(it["o"], it["d"], prims, rec)
                    else:
                        A.intersect_analytic(it["o"], it["d"], tt, acc.sph_c, acc.sph_r, acc.pl_p, acc.pl_n,
                                             acc.box_min, acc.box_max, tt, kind, prim, face)
                else:
                    out = np.zeros(n, bool)
                    prims = getattr(acc, "analytic", None)
                    t0 = time.perf_counter()
                    if prims is not None:
                        A.occluded_analytic(it["o"], it["d"], tt, prims, out)
                    else:
                        A.occluded_analytic(it["o"], it["d"], tt, acc.sph_c, acc.sph_r, acc.pl_p, acc.pl_n,
                                            acc.box_min, acc.box_max, out)
                ta += time.perf_counter() - t0
        best["embree"] = min(best["embree"], te)
        best["analytic"] = min(best["analytic"], ta)
    best["total"] = best["embree"] + best["analytic"]
    return best


def limit_row(sd: SceneDoc, spp: int) -> dict[str, Any]:
    """Render `sd` at uniform `spp` in this process while recording its ray batches, then replay
    them through bare traversal.  Returns render time, traversal time and their ratio."""
    from renderer.compile import get_compiled

    u = sd.uniform(spp)
    scene = u.parsed()
    cs = get_compiled(scene, u.resolver())
    render_film(u)  # warm
    _, t_render = render_film(u)
    with RayRecorder() as rec:
        film, _ = render_film(u)
    tr = replay(cs.accel, rec.batches)
    return {"spp": spp, "render": t_render, "traversal": tr["total"], "embree": tr["embree"],
            "analytic": tr["analytic"], "rays": rec.rays, "batches": len(rec.batches),
            "ratio": t_render / tr["total"] if tr["total"] > 0 else float("nan"),
            "rays_per_s_traversal": rec.rays / tr["total"] if tr["total"] > 0 else float("nan"),
            "rays_per_s_render": rec.rays / t_render}


# --------------------------------------------------------------------------- the standard ladder


ADAPTIVE_BASE = (1.0, 0.75, 1.5)  # threshold triple shape; the default (0.4, 0.3, 0.6) is t = 0.4


def ladder(sd: SceneDoc, spps: Iterable[int], thresholds: Iterable[float] = (), depths: Iterable[int] = (),
           workers: int = 1) -> list[Run]:
    """Uniform spp ladder plus adaptive threshold x depth grid, each a timed Run."""
    runs = []
    for spp in spps:
        log(f"  {sd.name}: uniform {spp} spp")
        runs.append(timed_run(sd.uniform(spp), f"uniform {spp} spp", "uniform", spp, workers))
    for d in depths:
        for t in thresholds:
            thr = [round(t * b, 4) for b in ADAPTIVE_BASE]
            log(f"  {sd.name}: adaptive t={t} depth {d}")
            runs.append(timed_run(sd.adaptive(thr, d), f"adaptive t={t} d={d}", f"adaptive d={d}", (t, d), workers))
    return runs


def families(runs: list[Run]) -> dict[str, list[tuple[float, float, float]]]:
    fam: dict[str, list] = {}
    for r in runs:
        fam.setdefault(r.family, []).append((r.seconds, r.metrics["flip"], r.metrics["relmse"]))
    return fam


def reach_table(fam: dict[str, list], targets=(0.05, 0.02), extra: dict[str, list] | None = None) -> str:
    """Time each family needs to reach FLIP <= target (log-log interpolation on its Pareto front)."""
    allf = dict(fam)
    if extra:
        allf.update(extra)
    rows = []
    for name, pts in allf.items():
        ts = [p[0] for p in pts]
        es = [p[1] for p in pts]
        rows.append([name] + [time_at_error(ts, es, tg) for tg in targets] + [min(es)])
    return table(["family"] + [f"time to FLIP ≤ {t} (s)" for t in targets] + ["best FLIP"], rows)


def equal_tables(runs: list[Run], base_family: str = "uniform", other_prefix: str = "adaptive") -> str:
    """Equal-time and equal-error comparison of each `other_prefix` run against the `base_family` curve."""
    base = [r for r in runs if r.family == base_family]
    bt = [r.seconds for r in base]
    bf = [r.metrics["flip"] for r in base]
    rows = []
    for r in runs:
        if not r.family.startswith(other_prefix):
            continue
        f_u = error_at_time(bt, bf, r.seconds)
        t_u = time_at_error(bt, bf, r.metrics["flip"])
        rows.append([r.label, r.seconds, r.spp, r.metrics["flip"], f_u,
                     f_u / r.metrics["flip"] if np.isfinite(f_u) else float("nan"),
                     t_u, t_u / r.seconds if np.isfinite(t_u) else float("nan")])
    return table(["setting", "time (s)", "spp", "FLIP", f"{base_family} FLIP at equal time",
                  f"FLIP ratio {base_family}/this", f"{base_family} time at equal FLIP (s)",
                  f"speed-up vs {base_family}"], rows)


def run_main(mod, argv: list[str], name: str) -> str:
    """Return the markdown a suite shows for a bench module's ``main(argv)``: its command line, then what it printed
    (and its exit status when not 0)."""
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = mod.main(argv)
    out = buf.getvalue().strip()
    if rc:
        out += f"\n\n({name} exited with status {rc})"
    return f"`python -m bench.{name} {' '.join(argv)}`\n\n{out}"

