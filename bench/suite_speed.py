"""Suite `speed`: the current checkout against a baseline git revision, side by side in one run.

The baseline is checked out with `git worktree add --detach bench/out/baseline-SHA SHA` (gitignored,
reused when present).  Every measurement runs in a fresh subprocess per (revision, scene, setting)
with cwd and PYTHONPATH set to that revision's tree, so each imports its own `renderer`; the
measuring code is bench/speed_worker.py of this checkout.  Revisions alternate (baseline first
for even items, current first for odd ones) so slow drifts of a shared machine hit both.

1. per-stage cost (ns per traced ray) at 512 px, 1 spp: renderer/profiling.py stages where the
   tree records them, else cProfile exclusive times of the old stage functions; the share of wall
   time inside compiled code (numba kernels + Embree queries);
2. fixed cost: 1-spp render time vs rays at three widths, least-squares fixed + per-ray cost;
   start-up of `python -m renderer.cli render` on an empty 512x512 scene;
3. seconds per traced camera sample at 1 and 4 spp, warm in one process and as a fresh CLI process;
4. 1 vs 2 workers (classic 512x512, 4 spp);
5. the limit row (render / bare traversal of the same rays, bench/common.py `limit_row`).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench import common as C
from bench.scenes import make_meshes

DEFAULT_BASELINE = "a510b84"  # main before the speed work
# the example scenes: the demo set of docs/origins.md, plus classic
SEED_SCENES = ["demo", "dist1", "translucency", "object", "volume", "classic"]
STAGES = ["camera", "intersect", "volumes", "interact", "materials", "textures", "lighting", "shadow", "spawn",
          "film"]
WORKER = C.BENCH / "speed_worker.py"
TIMEOUT = 900  # seconds per subprocess
RAW = C.OUT / "speed-results.json"  # every measurement of the last run (report() rebuilds the tables from it)


# --------------------------------------------------------------------------- revisions


def git(*args: str, cwd: Path = C.ROOT) -> str:
    return subprocess.run(["git", *args], cwd=str(cwd), capture_output=True, text=True, check=True).stdout.strip()


def baseline_tree(rev: str) -> tuple[Path, str]:
    """Return (tree, short sha) of `rev` checked out under bench/out/baseline-SHA (created or reused)."""
    try:
        sha = git("rev-parse", "--verify", f"{rev}^{{commit}}")
    except FileNotFoundError:
        raise SystemExit("suite speed: needs git and a git checkout (it checks the baseline out as a worktree)") \
            from None
    except subprocess.CalledProcessError:
        raise SystemExit(f"--baseline: {rev!r} is not a commit of this repository") from None
    short = sha[:7]
    path = C.OUT / f"baseline-{short}"
    if path.exists() and (path / "renderer").is_dir():
        try:
            if git("rev-parse", "HEAD", cwd=path) != sha:
                git("checkout", "--quiet", "--detach", sha, cwd=path)
            return path, short
        except subprocess.CalledProcessError:
            pass
    C.log(f"  speed: git worktree add --detach {path.relative_to(C.ROOT)} {short}")
    try:
        git("worktree", "add", "--detach", str(path), sha)
    except subprocess.CalledProcessError:
        try:  # the folder was deleted by hand but is still registered as a worktree
            git("worktree", "add", "--force", "--detach", str(path), sha)
        except subprocess.CalledProcessError as exc:
            raise SystemExit(f"suite speed: git worktree add {path} failed: {exc.stderr.strip()}") from None
    return path, short


def current_label() -> str:
    """Short HEAD of this checkout, marked '+changes' when renderer/ has uncommitted edits."""
    try:
        head = git("rev-parse", "--short=7", "HEAD")
        dirty = git("status", "--porcelain", "--", "renderer")
    except (subprocess.CalledProcessError, FileNotFoundError):
        return "working tree"
    return head + (" +changes" if dirty else "")


class Rev:
    """One revision under test: its tree and label."""

    def __init__(self, key: str, tree: Path, label: str):
        self.key, self.tree, self.label = key, Path(tree), label

    def env(self) -> dict:
        env = dict(os.environ, PYTHONPATH=str(self.tree), OMP_NUM_THREADS="1")
        return env


def order(revs: list[Rev], i: int) -> list[Rev]:
    """The revisions in alternating order for item i."""
    return revs if i % 2 == 0 else revs[::-1]


# --------------------------------------------------------------------------- subprocesses


def run_worker(rev: Rev, tasks: list[dict]) -> list[dict]:
    """Run bench/speed_worker.py on `tasks` in a fresh process of `rev`; returns its task results."""
    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False, dir=C.OUT) as f:
        json.dump({"tasks": tasks}, f)
    try:
        r = subprocess.run([sys.executable, str(WORKER), f.name], cwd=str(rev.tree), env=rev.env(),
                           capture_output=True, text=True, timeout=TIMEOUT)
    except subprocess.TimeoutExpired:
        return [{"error": f"timed out after {TIMEOUT} s"} for _ in tasks]
    finally:
        os.unlink(f.name)
    lines = r.stdout.strip().splitlines()
    if r.returncode != 0 or not lines:
        err = (r.stderr.strip().splitlines() or ["no output"])[-1]
        C.log(f"  speed: {rev.label} worker failed: {err}")
        return [{"error": err} for _ in tasks]
    out = json.loads(lines[-1])
    if Path(out["renderer"]) != (rev.tree / "renderer").resolve():
        raise RuntimeError(f"{rev.label}: imported renderer from {out['renderer']}, not {rev.tree}")
    for res in out["tasks"]:
        if "error" in res:
            C.log(f"  speed: {rev.label} {res.get('label')}: {res['error']}")
    return out["tasks"]


def cli_wall(rev: Rev, scene: Path, extra: list[str], workdir: Path) -> float:
    """Wall seconds of one fresh `python -m renderer.cli render SCENE ...` of `rev` (nan on failure)."""
    cmd = [sys.executable, "-m", "renderer.cli", "render", str(scene), "-o", str(workdir / "out.png"), "-q", *extra]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, cwd=str(rev.tree), env=rev.env(), capture_output=True, text=True, timeout=TIMEOUT)
    dt = time.perf_counter() - t0
    if r.returncode != 0:
        C.log(f"  speed: {rev.label} CLI failed: {(r.stderr.strip().splitlines() or ['?'])[-1]}")
        return float("nan")
    return dt


# --------------------------------------------------------------------------- settings


class Plan:
    """Sizes, repeats and scenes of a full or --quick run."""

    def __init__(self, quick: bool):
        self.quick = quick
        self.width = 128 if quick else 512  # the per-ray figures
        self.fit_widths = [32, 64, 128] if quick else [64, 128, 512]
        self.scenes = ["classic", "dist1"] if quick else SEED_SCENES
        self.repeats = 1 if quick else 3
        self.min_time = 0.0 if quick else 2.0
        self.cli_repeats = 1
        self.cli_scenes = self.scenes[:1] if quick else self.scenes
        self.empty = 128 if quick else 512
        self.workers_side = 320 if quick else 512
        self.workers_spp = 1 if quick else 4
        self.limit_width = 128 if quick else 512
        self.limit_spp = 1 if quick else 4


def task(kind: str, sd: C.SceneDoc, label: str, **kw) -> dict:
    return {"kind": kind, "name": sd.name, "doc": sd.doc, "base_dir": str(sd.base_dir), "label": label, **kw}


def seed_doc(name: str) -> C.SceneDoc:
    # without the example's image.denoise: the speed of the render is measured, and a baseline's scene model may
    # not know the key
    sd = C.SceneDoc.load(C.SCENES / f"{name}.json")
    sd.doc.get("image", {}).pop("denoise", None)
    return sd


# --------------------------------------------------------------------------- the run


def measure_scenes(revs: list[Rev], plan: Plan) -> dict:
    """Per (scene, revision) one process: 1-spp width ladder, 4 spp at `plan.width`, one profiled 1-spp render."""
    res: dict = {}
    for i, name in enumerate(plan.scenes):
        sd = seed_doc(name)
        tasks = [task("time", sd.scaled(w).uniform(1), f"1spp@{w}", repeats=plan.repeats, min_time=plan.min_time)
                 for w in plan.fit_widths]
        tasks.append(task("time", sd.scaled(plan.width).uniform(4), f"4spp@{plan.width}", repeats=plan.repeats,
                          min_time=plan.min_time))
        tasks.append(task("profile", sd.scaled(plan.width).uniform(1), "profile", warm=False))  # 1spp@width ran
        for rev in order(revs, i):
            C.log(f"  speed: {name} in-process ({rev.label})")
            out = run_worker(rev, tasks)
            res[(name, rev.key)] = {r.get("label", "?"): r for r in out}
    return res


def cli_scene_file(name: str, work: Path) -> Path:
    """Return the scene file a fresh CLI renders for seed scene `name`: the example's, or (when it asks to be
    denoised) a copy in `work` without image.denoise (seed_doc), which has no file references to resolve."""
    path = C.SCENES / f"{name}.json"
    if "denoise" not in json.loads(path.read_text()).get("image", {}):
        return path
    doc = seed_doc(name).doc
    if '"file"' in json.dumps(doc):
        raise ValueError(f"{name}: a copy of a scene with file references would not resolve them")
    copy = work / f"{name}.json"
    copy.write_text(json.dumps(doc))
    return copy


def measure_cli(revs: list[Rev], plan: Plan) -> dict:
    """Fresh CLI wall time per (scene, spp, revision), and the empty-scene start-up per workers."""
    res: dict = {}
    work = Path(tempfile.mkdtemp(prefix="speed-", dir=C.OUT))
    i = 0
    for name in plan.cli_scenes:
        sd = seed_doc(name).scaled(plan.width)
        w, h = sd.doc["image"]["width"], sd.doc["image"]["height"]
        for spp in (1, 4):
            for _ in range(plan.cli_repeats):
                for rev in order(revs, i):
                    C.log(f"  speed: {name} {spp} spp fresh CLI ({rev.label})")
                    t = cli_wall(rev, cli_scene_file(name, work),
                                 ["--width", str(w), "--height", str(h), "--spp", str(spp), "--workers", "1"], work)
                    key = (name, spp, rev.key)
                    res[key] = min(res.get(key, float("inf")), t) if np.isfinite(t) else res.get(key, t)
                i += 1
    empty = work / "empty.json"
    empty.write_text(json.dumps({"image": {"width": plan.empty, "height": plan.empty}}))
    for wk in (1, 2):
        for _ in range(1 if plan.quick else 2):
            for rev in order(revs, i):
                C.log(f"  speed: empty {plan.empty}^2 start-up, {wk} worker(s) ({rev.label})")
                t = cli_wall(rev, empty, ["--workers", str(wk)], work)
                key = ("empty", wk, rev.key)
                res[key] = min(res.get(key, float("inf")), t)
            i += 1
    for f in work.iterdir():
        f.unlink()
    work.rmdir()
    return res


def measure_workers(revs: list[Rev], plan: Plan) -> dict:
    """Warm render time of classic (square, `plan.workers_spp` spp) with 1 and 2 workers, fresh process each."""
    sd = seed_doc("classic").variant(image={"width": plan.workers_side, "height": plan.workers_side})
    sd = sd.uniform(plan.workers_spp)
    empty = C.SceneDoc({"image": dict(sd.doc["image"])}, sd.base_dir, "empty")
    reps = 1 if plan.quick else 2
    res: dict = {}
    i = 0
    for wk in (1, 2):
        for rev in order(revs, i):
            C.log(f"  speed: classic {plan.workers_side}^2 with {wk} worker(s) ({rev.label})")
            tasks = [task("time", sd, f"workers{wk}", workers=wk, repeats=reps, min_time=1e9)]
            if wk > 1:  # the pool's fixed cost: spawn + per-worker imports and compile, on an empty scene
                tasks.append(task("time", empty, "empty", workers=wk, repeats=reps, min_time=1e9))
            out = run_worker(rev, tasks)
            res[(wk, rev.key)] = out[0]
            if wk > 1:
                res[("empty", rev.key)] = out[1]
        i += 1
    return res


def measure_limit(revs: list[Rev], plan: Plan) -> dict:
    """bench/common.py limit_row for classic and diffuse_mesh, one fresh process per (scene, revision)."""
    make_meshes.ensure()
    docs = [seed_doc("classic"), C.SceneDoc.load(C.BENCH_SCENES / "diffuse_mesh.json")]
    res: dict = {}
    for i, sd in enumerate(docs):
        sd = sd.scaled(plan.limit_width)
        for rev in order(revs, i):
            C.log(f"  speed: limit row {sd.name} ({rev.label})")
            res[(sd.name, rev.key)] = run_worker(rev, [task("limit", sd, "limit", spp=plan.limit_spp)])[0]
    return res


# --------------------------------------------------------------------------- analysis


def fit_line(x, y) -> tuple[float, float]:
    """Least squares y = a + b x on relative residuals (each point weighs 1/y, so the small renders
    fix the intercept); returns (a, b), nan with fewer than two distinct x."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    good = np.isfinite(x) & np.isfinite(y) & (y > 0)
    if good.sum() < 2 or np.ptp(x[good]) == 0:
        return float("nan"), float("nan")
    b, a = np.polyfit(x[good], y[good], 1, w=1.0 / y[good])
    return float(a), float(b)


def ratio(a: float, b: float) -> float:
    return a / b if (np.isfinite(a) and np.isfinite(b) and b > 0) else float("nan")


def gmean(xs) -> float:
    xs = [x for x in xs if np.isfinite(x) and x > 0]
    return float(np.exp(np.mean(np.log(xs)))) if xs else float("nan")


def ok(r: dict | None) -> bool:
    return bool(r) and "error" not in r


def stage_rows(prof: dict) -> dict[str, float]:
    """{stage: seconds} of a profile result, with 'other' = profiled wall - sum of stages."""
    st = {k: float(v[0]) for k, v in prof["stages"].items()}
    st["other"] = prof["wall"] - sum(st.values())
    return st


def stage_table(name: str, base: dict, cur: dict, tb: dict, tc: dict, revs: list[Rev]) -> str:
    """Markdown table of ns per traced ray by stage, baseline vs current, for one scene."""
    pb, pc = base.get("profile"), cur.get("profile")
    if not (ok(pb) and ok(pc)):
        errs = [f"{r.label}: {p.get('error') if p else 'missing'}" for r, p in zip(revs, (pb, pc)) if not ok(p)]
        return f"`{name}`: stage profile failed ({'; '.join(errs)})"
    sb, sc = stage_rows(pb), stage_rows(pc)
    names = [s for s in STAGES if s in sb or s in sc]
    names += sorted(s for s in set(sb) | set(sc) if s not in STAGES and s != "other") + ["other"]
    nb, nc = 1e9 / max(pb["rays"], 1), 1e9 / max(pc["rays"], 1)
    rows = []
    for s in names:
        b = sb.get(s, 0.0) * nb if s in sb else float("nan")
        c = sc.get(s, 0.0) * nc if s in sc else float("nan")
        items = pc["stages"].get(s, [0, 0, None])[2] if s in pc["stages"] else None
        per_item = sc[s] / items * 1e9 if items else float("nan")
        rows.append([s, b, c, ratio(b, c), per_item, items if items else "–"])
    rows.append(["**total (profiled)**", pb["wall"] * nb, pc["wall"] * nc, ratio(pb["wall"] * nb, pc["wall"] * nc),
                 "", ""])
    wb, wc = tb.get("best", float("nan")), tc.get("best", float("nan"))
    rb, rc = max(tb.get("rays", 1), 1), max(tc.get("rays", 1), 1)
    rows.append(["**wall, no profiler**", wb * 1e9 / rb, wc * 1e9 / rc, ratio(wb * 1e9 / rb, wc * 1e9 / rc), "", ""])

    def part(p, *keys):
        c, wall = p.get("compiled", {}), p.get("compiled_wall", float("nan"))
        return 100 * sum(c.get(k, float("nan")) for k in keys) / wall if wall > 0 else float("nan")

    rows.append(["compiled share of wall: numba + Embree (%)", part(pb, "numba", "embree"),
                 part(pc, "numba", "embree"), "", "", ""])
    rows.append(["… numba kernels (%)", part(pb, "numba"), part(pc, "numba"), "", "", ""])
    rows.append(["… Embree queries (%)", part(pb, "embree"), part(pc, "embree"), "", "", ""])
    notes = [f"{r.label}: compiled-code timers failed ({p['compiled_error']})"
             for r, p in zip(revs, (pb, pc)) if p.get("compiled_error")]
    for r, p, t in zip(revs, (pb, pc), (wb, wc)):  # how much the profiler itself slowed the render
        if np.isfinite(t) and t > 0:
            notes.append(f"{r.label}: the profiled render took {p['wall'] / t:.2f}x the unprofiled best")
    w, h = pc["size"]
    head = (f"`{name}` {w}x{h}, 1 spp uniform, {pc['rays']:,} rays traced "
            f"(baseline {pb['rays']:,}); stages from {revs[0].label}: {pb['source']}, {revs[1].label}: {pc['source']}")
    return head + "\n\n" + C.table(["stage", f"{revs[0].label} ns/ray", f"{revs[1].label} ns/ray", "baseline / current",
                                    "current ns/item", "current items"], rows) + \
        ("\n\n" + "; ".join(notes) if notes else "")


def plot(path: Path, plan: Plan, revs: list[Rev], scenes: dict, cli: dict) -> Path:
    """Two panels: baseline/current ratio of seconds per camera sample by scene (warm and fresh CLI,
    1 and 4 spp, the 3x target dashed); stacked ns per traced ray by stage, both revisions."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.0), dpi=80, gridspec_kw={"width_ratios": [1, 1.25]})
    names = plan.scenes
    x = np.arange(len(names))
    ax = axes[0]
    series = [("warm 1 spp", 1, False), ("warm 4 spp", 4, False), ("CLI 1 spp", 1, True), ("CLI 4 spp", 4, True)]
    for j, (lab, spp, fresh) in enumerate(series):
        ys = []
        for n in names:
            b = scenes.get((n, "base"), {}).get(f"{spp}spp@{plan.width}")
            c = scenes.get((n, "cur"), {}).get(f"{spp}spp@{plan.width}")
            if fresh:
                ys.append(ratio(cli.get((n, spp, "base"), np.nan), cli.get((n, spp, "cur"), np.nan)))
            else:
                ys.append(ratio(b["best"] / b["camera"], c["best"] / c["camera"]) if ok(b) and ok(c) else np.nan)
        ax.bar(x + (j - 1.5) * 0.2, ys, 0.2, label=lab)
    ax.axhline(3.0, color="k", ls="--", lw=0.8, label="target 3x")
    ax.axhline(1.0, color="0.5", lw=0.6)
    ax.set_xticks(x, names, fontsize=8)
    ax.set_ylabel("baseline / current s per camera sample", fontsize=8)
    ax.legend(fontsize=7)
    ax.grid(True, axis="y", alpha=0.25)
    ax = axes[1]
    all_stages = STAGES + sorted({s for (n, r), v in scenes.items() if ok(v.get("profile"))
                                  for s in v["profile"]["stages"] if s not in STAGES}) + ["other"]
    colors = plt.cm.tab20(np.linspace(0, 1, len(all_stages)))
    def per_ray(p, st):
        return max(stage_rows(p).get(st, 0.0), 0.0) * 1e9 / max(p["rays"], 1) if ok(p) else 0.0

    base_total = []
    for n in names:
        p = scenes.get((n, "base"), {}).get("profile")
        base_total.append(sum(per_ray(p, st) for st in all_stages) if ok(p) else np.nan)
    base_total = np.array(base_total)
    for j, rev in enumerate(revs):
        bottom = np.zeros(len(names))
        for si, st in enumerate(all_stages):
            vals = np.array([per_ray(scenes.get((n, rev.key), {}).get("profile"), st) for n in names]) / base_total
            ax.bar(x + (j - 0.5) * 0.4, vals, 0.38, bottom=bottom, color=colors[si],
                   label=st if j == 0 else None, edgecolor="k", lw=0.3)
            bottom += vals
    for xi, bt in zip(x, base_total):
        ax.text(xi - 0.2, 1.01, f"{bt:,.0f} ns", ha="center", va="bottom", fontsize=6)
    ax.set_xticks(x, names, fontsize=8)
    ax.set_ylabel("profiled time per traced ray / baseline's", fontsize=8)
    ax.set_title(f"left bar {revs[0].label}, right bar {revs[1].label}", fontsize=8)
    ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.suptitle(f"speed: {revs[0].label} vs {revs[1].label} ({plan.width} px wide)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def build_kernels(rev: Rev) -> None:
    """Compile `rev`'s kernel module ahead of time when its tree has one (renderer/aot.py) and lacks it.

    Without it a revision's fresh processes run on numba's JIT and load its cache first: the
    in-process timings are the same once warm, but the fresh-CLI ones are not the revision's.
    """
    if not (rev.tree / "renderer" / "aot.py").exists():
        return
    C.log(f"  speed: python -m renderer.aot build in {rev.label}")
    r = subprocess.run([sys.executable, "-m", "renderer.aot", "build"], cwd=str(rev.tree), env=rev.env(),
                       capture_output=True, text=True, timeout=TIMEOUT)
    if r.returncode != 0:
        raise SystemExit(f"suite speed: building {rev.label}'s kernels failed:\n{r.stderr[-2000:]}")


def run(args) -> str:
    quick = args.quick
    plan = Plan(quick)
    make_meshes.ensure()
    btree, bsha = baseline_tree(getattr(args, "baseline", None) or DEFAULT_BASELINE)
    revs = [Rev("base", btree, f"baseline {bsha}"), Rev("cur", C.ROOT, f"current {current_label()}")]
    t0 = time.perf_counter()
    for rev in revs:
        build_kernels(rev)
    # A discarded process per revision compiles each tree's numba cache (a fresh baseline worktree has
    # none) and pulls its files into the page cache.  Each worker still warms itself before timing.
    if not quick:
        warm_tasks = [task("time", seed_doc(n).scaled(32).uniform(1), "warm") for n in plan.scenes]
        for rev in revs:
            C.log(f"  speed: warming {rev.label} ({rev.tree})")
            run_worker(rev, warm_tasks)
    raw = {"revs": [[r.key, str(r.tree), r.label] for r in revs], "quick": quick,
           "scenes": [[*k, v] for k, v in measure_scenes(revs, plan).items()],
           "cli": [[*k, v] for k, v in measure_cli(revs, plan).items()],
           "workers": [[*k, v] for k, v in measure_workers(revs, plan).items()],
           "limit": [[*k, v] for k, v in measure_limit(revs, plan).items()],
           "seconds": time.perf_counter() - t0}
    RAW.write_text(json.dumps(raw, default=float))
    return report(raw)


def report(raw: dict) -> str:
    """Markdown tables and the plot from the measurements (`raw`, as saved in bench/out/speed-results.json)."""
    quick = raw["quick"]
    plan = Plan(quick)
    revs = [Rev(k, Path(t), lab) for k, t, lab in raw["revs"]]
    scenes = {tuple(e[:-1]): e[-1] for e in raw["scenes"]}
    cli = {tuple(e[:-1]): e[-1] for e in raw["cli"]}
    workers = {tuple(e[:-1]): e[-1] for e in raw["workers"]}
    limit = {tuple(e[:-1]): e[-1] for e in raw["limit"]}
    B, K = revs[0], revs[1]
    md = [f"Baseline **{B.label}** (`git worktree` at `bench/out/{B.tree.name}`) vs **{K.label}**. Every "
          f"measurement in a fresh subprocess per (revision, scene, setting), revisions alternating; "
          + (f"in-process timings are the best of up to {plan.repeats} renders (repeated while under "
             f"{plan.min_time:g} s)" if plan.repeats > 1 else "in-process timings are one render each") +
          f", warm (compile, Embree build and kernel loading excluded); fresh-CLI timings are wall time around "
          f"`python -m renderer.cli render … --workers 1` (best of {plan.cli_repeats}). "
          f"Ratios are baseline / current (> 1: current is faster)."]

    # ---- 3. seconds per camera sample (headline)
    rows, r_warm, r_cli = [], {1: [], 4: []}, {1: [], 4: []}
    for name in plan.scenes:
        for spp in (1, 4):
            lab = f"1spp@{plan.width}" if spp == 1 else f"4spp@{plan.width}"
            b, c = scenes.get((name, "base"), {}).get(lab), scenes.get((name, "cur"), {}).get(lab)
            wb = b["best"] / b["camera"] * 1e6 if ok(b) else float("nan")
            wc = c["best"] / c["camera"] * 1e6 if ok(c) else float("nan")
            cam = c["camera"] if ok(c) else (b["camera"] if ok(b) else float("nan"))
            fb = cli.get((name, spp, "base"), float("nan")) / cam * 1e6
            fc = cli.get((name, spp, "cur"), float("nan")) / cam * 1e6
            r_warm[spp].append(ratio(wb, wc))
            r_cli[spp].append(ratio(fb, fc))
            rows.append([f"`{name}`", spp, wb, wc, ratio(wb, wc), fb, fc, ratio(fb, fc)])
    for spp in (1, 4):
        rows.append(["**geometric mean**", spp, "", "", gmean(r_warm[spp]), "", "", gmean(r_cli[spp])])
    md += ["", f"### Seconds per traced camera sample ({plan.width} px wide, uniform; target ≥ 3x fewer)", "",
           C.table(["scene", "spp", f"{B.label} warm (µs/sample)", f"{K.label} warm (µs/sample)", "warm ratio",
                    f"{B.label} fresh CLI (µs/sample)", f"{K.label} fresh CLI (µs/sample)", "CLI ratio"], rows)]

    # ---- 1. stage table
    md += ["", f"### Per-stage cost (ns per traced ray, {plan.width} px wide, 1 spp uniform, one profiled render)", "",
           "Stage seconds divided by all rays the render traced (camera + shadow + secondary). "
           "`renderer/profiling.py` stages where the tree's integrator records them; otherwise cProfile "
           "cumulative time of the old stage functions (camera_rays; Accelerator.intersect; volume_stage; "
           "interact; evaluate_materials; apply_textures; direct_lighting; Accelerator.occluded + volume "
           "transmittance as shadow; spawn_secondary; accumulate called from radiance as film) with each "
           "one's nested stage calls subtracted, so rows add up; "
           "other = profiled wall − sum of stages.  The compiled share is the time inside numba kernels "
           "(every Python → kernel call timed: module globals and class attributes of `renderer`) and "
           "Embree queries over the wall time of a render with only those timers on (the profiled render "
           "itself when the stages come from renderer/profiling.py; a separate one after cProfile)."]
    for name in plan.scenes:
        b, c = scenes.get((name, "base"), {}), scenes.get((name, "cur"), {})
        tb = b.get(f"1spp@{plan.width}") if ok(b.get(f"1spp@{plan.width}")) else {}
        tc = c.get(f"1spp@{plan.width}") if ok(c.get(f"1spp@{plan.width}")) else {}
        md += ["", stage_table(name, b, c, tb, tc, revs)]

    # ---- 2. fixed cost
    rows = []
    for name in plan.scenes:
        for rev in revs:
            r = scenes.get((name, rev.key), {})
            pts = [r.get(f"1spp@{w}") for w in plan.fit_widths]
            xs = [p["rays"] if ok(p) else np.nan for p in pts]
            ys = [p["best"] if ok(p) else np.nan for p in pts]
            a, bb = fit_line(xs, ys)
            rows.append([f"`{name}`", rev.label] + ys + [xs[-1], 1000 * a, 1e9 * bb])
    md += ["", f"### Fixed cost: 1-spp render time vs rays (in process, warm; widths {', '.join(map(str, plan.fit_widths))})",
           "", C.table(["scene", "revision"] + [f"{w} px (s)" for w in plan.fit_widths]
                       + [f"rays at {plan.fit_widths[-1]} px", "fixed cost (ms)", "per ray (ns)"], rows),
           "", "Fit: time = fixed + per-ray × rays, least squares on relative residuals over the widths "
           "(the small renders fix the intercept).", "",
           f"Start-up: `python -m renderer.cli render` of an empty {plan.empty}x{plan.empty} scene, fresh process "
           f"(Python, imports, kernel loading (numba cache loads, or the compiled module), parse, compile, film, PNG; with 2 workers also the pool):", "",
           C.table(["revision", "--workers 1 (s)", "--workers 2 (s)"],
                   [[rev.label, cli.get(("empty", 1, rev.key)), cli.get(("empty", 2, rev.key))] for rev in revs])]

    # ---- 4. workers
    rows = []
    for rev in revs:
        t1, t2, te = workers.get((1, rev.key)), workers.get((2, rev.key)), workers.get(("empty", rev.key))
        a = t1["best"] if ok(t1) else float("nan")
        b = t2["best"] if ok(t2) else float("nan")
        e = te["best"] if ok(te) else float("nan")
        rows.append([rev.label, a, b, ratio(a, b), e, ratio(a, b - e) if b - e > 0 else float("nan")])
    md += ["", f"### Workers: classic {plan.workers_side}x{plan.workers_side}, {plan.workers_spp} spp (target ≥ 1.9x)", "",
           "`render(..., workers=N)` after an untimed render in the same process (compile excluded; the pool's "
           f"spawn and per-worker scene compile included, as a user pays them); {os.cpu_count()} cores.", "",
           C.table(["revision", "1 worker (s)", "2 workers (s)", "speed-up", "2-worker pool on an empty scene (s)",
                    "speed-up without the pool's fixed cost"], rows)]

    # ---- 5. limit
    rows = []
    for name in ("classic", "diffuse_mesh"):
        for rev in revs:
            r = limit.get((name, rev.key))
            if not ok(r):
                rows.append([f"`{name}`", rev.label, (r or {}).get("error", "missing"), "", "", "", "", ""])
                continue
            rows.append([f"`{name}`", rev.label, r["render"], r["rays"], r["traversal"], r["ratio"],
                         r["rays_per_s_render"] / 1e6, r["rays_per_s_traversal"] / 1e6])
    md += ["", f"### Limit row: render / pure traversal of the same rays ({plan.limit_width} px wide, "
           f"uniform {plan.limit_spp} spp)", "",
           "bench/common.py `limit_row` (as in suite `core`): the render's ray batches recorded at "
           "`Accelerator.intersect` / `occluded` and replayed through bare Embree + the analytic kernels.", "",
           C.table(["scene", "revision", "render (s)", "rays", "traversal (s)", "render / traversal",
                    "Mrays/s render", "Mrays/s traversal"], rows, "llrrrrrr")]

    path = plot(C.OUT / "speed.png", plan, revs, scenes, cli)
    md += ["", f"![speed](out/{path.name})"]
    if not quick:
        f = C.publish_figure(path, "speed.png")
        md += ["", f"Committed copy: [figures/{f.name}](figures/{f.name})"]
    md += ["", f"_Measurement time {raw['seconds']:.0f} s; raw results in bench/out/{RAW.name}._"]
    return "\n".join(md)
