"""`tessera render` and `tessera demo`: render scene files from the command line.

Errors in a scene are one line naming the JSON path, exit status 2.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

if __name__ == "__main__":  # before numpy: `python -m renderer.cli` is a process of its own
    from renderer.runtime import one_blas_thread

    one_blas_thread()

import numpy as np  # noqa: E402

from . import eta
from .assets import AssetError, AssetResolver
from .imageio import ImageError
from .outputs import RAW_MARK, write_outputs
from .stats import ray_count

if TYPE_CHECKING:
    from .tiles import Tile, TileResult

SCENES_DIR = Path(__file__).resolve().parent.parent / "scenes"


def default_workers() -> int:
    """Return the number of cores this process may run on (the default worker count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # no affinity on this platform
        return os.cpu_count() or 1
# The demo set of the classic tracer Tessera descends from (docs/origins.md): scene file, what it shows.
DEMO_SCENES = {
    "demo": "texture mapping and bump mapping (a purple bump-mapped square)",
    "dist1": "wood textures, glossy reflection, spherical texture mapping",
    "translucency": "glossy reflection and translucency",
    "object": "volume rendering, bump mapping, texture mapping and glossy reflection together",
    "volume": "volume ray tracing with fractal turbulence as the density",
}

# `tessera demo` draws the classic images and their supersampling images with the classic scheme (quadrant
# sampling, two levels, each scene's classic contrast threshold), whatever sampling the example scenes themselves
# ask for: they sample the way that reaches a given error soonest (bench/RESULTS.md, section defaults).
DEMO_THRESHOLDS = {
    "demo": [0.25, 0.2, 0.4],
    "dist1": [0.2, 0.16, 0.3],
    "translucency": [0.2, 0.16, 0.3],
    "object": [0.25, 0.2, 0.4],
    "volume": [0.25, 0.2, 0.4],
}
# the sampling keys of an example that the classic images keep (the rest belong to its own mode)
_DEMO_KEEP = ("seed", "lobe_sampling", "lobe_scale", "sequence", "contrast", "jitter")


def demo_document(name: str, doc: dict[str, Any]) -> dict[str, Any]:
    """Return example `name`'s document with the sampling `tessera demo` renders it with: the quadrant scheme,
    two levels, the classic threshold; the example's seed and lobe settings kept, and never denoised (the classic
    images are the render as traced, whatever the example's image.denoise)."""
    doc = json.loads(json.dumps(doc))
    if isinstance(doc.get("image"), dict):
        doc["image"].pop("denoise", None)
    sampling = doc.get("sampling") if isinstance(doc.get("sampling"), dict) else {}
    doc["sampling"] = {**{k: v for k, v in sampling.items() if k in _DEMO_KEEP}, "mode": "adaptive", "max_depth": 2,
                       **({"threshold": list(DEMO_THRESHOLDS[name])} if name in DEMO_THRESHOLDS else {})}
    return doc


class CliError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


class FlagError(CliError):
    """A command-line flag's value that the scene format refuses (named by the flag, not the scene file)."""


def load_scene_document(path: str) -> dict[str, Any]:
    """Return the JSON document of a scene file, or raise CliError naming the file and position."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise CliError(f"{path}: {exc.strerror}") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CliError(f"{path}: invalid JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from None
    if not isinstance(doc, dict):
        raise CliError(f"{path}: a scene is a JSON object")
    return doc


def document_size(image: dict[str, Any]) -> tuple[Any, Any]:
    """Return (width, height) of a scene document's `image` object, with the scene model's defaults."""
    from .scene import ImageSpec

    fields = ImageSpec.model_fields
    return image.get("width", fields["width"].default), image.get("height", fields["height"].default)


def apply_overrides(doc: dict[str, Any], width: int | None, height: int | None, spp: int | None) -> dict[str, Any]:
    """Return the document with --width/--height/--spp applied (spp switches to uniform sampling).

    Given only one of width and height, the other follows the scene's aspect ratio (so the framing stays).
    """
    doc = json.loads(json.dumps(doc))
    if width is not None or height is not None:
        image = doc.setdefault("image", {})
        if not isinstance(image, dict):
            raise CliError("image: must be an object")
        _keep_integer(image, "image", "width", "height")  # a bad value is the scene's, even where a flag replaces it
        w0, h0 = document_size(image)
        aspect = w0 / h0 if isinstance(w0, int) and isinstance(h0, int) and w0 > 0 and h0 > 0 else None
        if width is not None:
            image["width"] = width
            if height is None and aspect is not None:
                image["height"] = max(1, round(width / aspect))
        if height is not None:
            image["height"] = height
            if width is None and aspect is not None:
                image["width"] = max(1, round(height * aspect))
    if spp is not None:
        sampling = doc.setdefault("sampling", {})
        if not isinstance(sampling, dict):
            raise CliError("sampling: must be an object")
        _keep_integer(sampling, "sampling", "spp")
        sampling["mode"] = "uniform"
        sampling["spp"] = spp
    return doc


def _keep_integer(obj: dict[str, Any], where: str, *keys: str) -> None:
    # raise CliError for a key of the scene document that holds something other than an integer
    from .scene import _WRONG_TYPE, _what

    for key in keys:
        value = obj.get(key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, int)):
            raise CliError(f"{where}.{key}: {_WRONG_TYPE['int_type']}{_what(value)}")


# The scene paths the size and sampling flags write (apply_overrides), and the flag a problem there is blamed on.
FLAG_PATHS = {"image.width": "--width", "image.height": "--height", "sampling.spp": "--spp"}


def check_flags(args: argparse.Namespace) -> None:
    """Raise CliError for a size or sampling flag whose value no scene can take (before anything renders)."""
    for flag in ("width", "height", "spp"):
        value = getattr(args, flag, None)
        if value is not None and value < 1:
            raise CliError(f"--{flag}: must be at least 1 (got {value})")
    if getattr(args, "exr", None) and Path(args.exr).suffix.lower() != ".exr":
        raise CliError(f"--exr {args.exr}: the EXR output must end in .exr (-o picks its format by extension)")
    if getattr(args, "aovs", False) and not args.denoise:
        outputs = [args.output, args.exr]
        if not any(p and Path(p).suffix.lower() == ".exr" for p in outputs):
            raise CliError("--aovs: the AOV channels are written into EXR files only; add --exr FILE.exr (or -o "
                           "FILE.exr)")


def blame_flags(problems: list[str], given: dict[str, Any]) -> list[str]:
    """Return the problems of a scene parsed with flag overrides that are the flags' doing, worded
    '--flag VALUE: why' (the derived side of --width or --height is blamed on the flag given)."""
    out = []
    for problem in problems:
        path, _, why = problem.partition(": ")
        flag = FLAG_PATHS.get(path)
        if flag is None:
            continue
        if given.get(flag) is None:  # the other side, derived from one flag and the scene's aspect ratio
            flag = "--width" if flag == "--height" else "--height"
            if given.get(flag) is None:
                continue
        out.append(f"{flag} {given[flag]}: {why}" + ("" if flag == FLAG_PATHS[path] else f" (the {path} it makes)"))
    return out


class Progress:
    """A one-line progress bar on stderr: tiles done, rays/s and, once there is one, the estimate of the time left
    (silent when not a TTY unless forced).

    The estimate is renderer/eta.py's, the one the API and the browser show: `batch` is given what each batch of
    the render measured (``render(on_batch=...)``), and the words are ``renderer.eta.words``'.  Before the estimator
    has measured enough (two batches, a twentieth of the pixels) the line shows no ETA rather than a guess.

    A render's tile, progressive or not, is rendered to its final quality within its batch, so the tile-job
    estimator fits: seconds per pixel measured over the finished batches, times the pixels left.  Each batch holds
    every n-th tile (renderer.render.plan_batches), so its cost averages over the image; where the cost per pixel
    varies much from place to place (a progressive render refining a glass sphere far more than the sky) and the
    finished batches have not sampled the image evenly (the stride follows the rows), the tiles left are costed by
    their finished neighbours (each tile's share of its batch's seconds by its rays: ``layout`` of
    renderer.eta.tile_job, as the API does), and a spread between batches widens the range rather than moving the
    estimate.
    """

    #: the estimate is made again at most this often (seconds) once it has settled: its cost grows with the
    #: tiles measured, and a large image has thousands; in between it is counted down with the clock
    ESTIMATE_EVERY = 0.5
    #: ... or at once when the batches measured have grown by this factor since (early on, each batch counts)
    ESTIMATE_GROWTH = 1.25

    def __init__(self, tiles: Sequence[Tile], enabled: bool | None = None, label: str = ""):
        self.total = len(tiles)
        self.pixels = sum(t.width * t.height for t in tiles)
        self.t0 = time.perf_counter()
        self.rays = 0
        self.label = label
        self.enabled = sys.stderr.isatty() if enabled is None else enabled
        self.batches: list[eta.Batch] = []
        self.done_pixels = 0
        self.done_tiles = 0
        # the tiles left (centre x, y, pixels) by (x0, y0), and the finished ones (centre x, y, pixels, seconds)
        self.todo = {(t.x0, t.y0): ((t.x0 + t.x1) / 2, (t.y0 + t.y1) / 2, t.width * t.height) for t in tiles}
        self.finished: list[tuple[float, float, float, float]] = []
        # the last estimate: (when it was made on time.monotonic()'s clock, batches it was made from, it)
        self.estimate: tuple[float, int, eta.Estimate] | None = None
        self.width = 0  # of the line last written (a shorter one is padded over it)

    def batch(self, record: eta.Batch, results: Sequence[TileResult] = ()) -> None:
        """Take one finished batch's measurements: a renderer.eta.Batch and its tiles, as ``render(on_batch=...)``
        reports them."""
        self.batches.append(record)
        self.done_pixels += record.pixels
        self.done_tiles += record.tiles
        rays = [ray_count(r.stats) for r in results]
        for r, n in zip(results, rays):
            cx, cy, px = self.todo.pop((r.tile.x0, r.tile.y0), (0.0, 0.0, 0))
            share = n / sum(rays) if sum(rays) > 0 else px / max(record.pixels, 1)
            self.finished.append((cx, cy, px, record.seconds * share))
        now = time.monotonic()
        last = self.estimate
        if (last is not None and self.done_pixels < self.pixels and now - last[0] < self.ESTIMATE_EVERY
                and len(self.batches) < self.ESTIMATE_GROWTH * last[1]):
            return
        layout = (self.finished, list(self.todo.values())) if results else None
        est = eta.tile_job(self.batches, self.pixels, self.done_pixels, now, tiles_left=self.total - self.done_tiles,
                           layout=layout)
        self.estimate = (now, len(self.batches), est) if est is not None else None

    def words(self) -> str:
        """The estimate as renderer.eta.words puts it ("ETA 12 s", "ETA 8 s-20 s"); "" while there is none, and
        once every pixel is measured (the last batch's tiles are still being counted: "ETA 0.0 s" says nothing)."""
        if self.estimate is None or self.done_pixels >= self.pixels:
            return ""
        made, _, est = self.estimate
        return eta.words(est.shifted(time.monotonic() - made).public())

    def update(self, result, done: int, total: int) -> None:
        stats = result.stats
        self.rays += ray_count(stats)
        if not self.enabled:
            return
        el = time.perf_counter() - self.t0
        rate = self.rays / el if el > 0 else 0.0
        width = 28
        fill = int(width * done / total)
        bar = "#" * fill + "-" * (width - fill)
        # the last line says how long it took: with nothing left, an estimate would only say zero
        tail = f"done in {eta.duration(el)}" if done == total else self.words()
        line = f"{self.label}[{bar}] {done}/{total} tiles  {rate / 1e6:5.2f} Mrays/s  {tail}"
        sys.stderr.write(f"\r{line.ljust(self.width)} ")
        self.width = len(line)
        sys.stderr.flush()
        if done == total:
            sys.stderr.write("\n")


IMAGE_EXTS = (".png", ".ppm", ".pnm", ".tif", ".tiff", ".jpg", ".jpeg", ".exr")


def check_output_paths(*paths: str | None) -> None:
    """Raise CliError for an output path whose format is unknown or whose folder does not exist (before rendering)."""
    for path in paths:
        if not path:
            continue
        ext = Path(path).suffix.lower()
        if ext not in IMAGE_EXTS:
            raise CliError(f"{path}: unknown image format '{ext}' (use .png, .ppm, .exr, .jpg or .tif)")
        if not Path(path).resolve().parent.is_dir():
            raise CliError(f"{path}: the folder {Path(path).parent} does not exist")


def check_counts(workers: int, tile_size: int | None = None) -> None:
    """Raise CliError for a worker count or tile size below 1."""
    if workers < 1:
        raise CliError(f"--workers: must be at least 1 (got {workers})")
    if tile_size is not None and tile_size < 1:
        raise CliError(f"--tile-size: must be at least 1 (got {tile_size})")


# The output options of `tessera render`: (argparse dest, the flag a message names).
OUTPUT_OPTIONS = (("output", "-o"), ("heatmap", "--heatmap"), ("exr", "--exr"), ("palette", "--palette"))
SINGLE_OUTPUT = "out.png"  # -o of a one-scene render
BATCH_OUTPUT = "{stem}.png"  # -o of a render of several scenes


def expand_output(path: str | None, scene: str, n: int) -> str | None:
    """Return an output path with ``{stem}`` (the scene file's name without its extension) and ``{n}`` (its position,
    from 1) filled in."""
    if path is None:
        return None
    return path.replace("{stem}", Path(scene).stem).replace("{n}", str(n))


def plan_outputs(args: argparse.Namespace) -> list[dict[str, str | None]]:
    """Return each scene's output paths ({dest: path}); raise CliError before anything renders.

    With several scenes every output option must name a file per scene (``{stem}`` or ``{n}`` in it), and no
    two scenes, nor two options, may write one file.  Formats and folders are checked for every path.
    """
    scenes = args.scenes
    given = {dest: getattr(args, dest) for dest, _ in OUTPUT_OPTIONS}
    if given["output"] is None:
        given["output"] = SINGLE_OUTPUT if len(scenes) == 1 else BATCH_OUTPUT
    if len(scenes) > 1:
        for dest, flag in OUTPUT_OPTIONS:
            value = given[dest]
            if value is not None and "{stem}" not in value and "{n}" not in value:
                raise CliError(f"{flag} {value}: with {len(scenes)} scenes the path must contain {{stem}} (the scene "
                               f"file's name) or {{n}} (its position), e.g. renders/{{stem}}.png")
    plans, writers = [], {}
    for n, scene in enumerate(scenes, 1):
        plan = {dest: expand_output(path, scene, n) for dest, path in given.items()}
        check_output_paths(*plan.values())
        for (dest, flag), path in zip(OUTPUT_OPTIONS, plan.values()):
            if path is None:
                continue
            key = str(Path(path).resolve())
            if key in writers:
                other_scene, other_flag = writers[key]
                if other_scene == scene:
                    raise CliError(f"{flag}: {other_flag} already writes {path}")
                raise CliError(f"{flag}: {other_scene} and {scene} would both write {path} (use {{n}} to tell them apart)")
            writers[key] = (scene, flag)
        plans.append(plan)
    return plans


def cmd_render(args: argparse.Namespace) -> int:
    """Render every scene of `args.scenes` in turn, in this process (a failed scene does not stop the others)."""
    from .scene import SceneError

    try:
        check_counts(args.workers, args.tile_size)
        check_flags(args)
        missing = [p for p in args.scenes if not Path(p).is_file()]
        if missing:  # before the outputs: a mistyped scene path (an unmatched glob) is the first thing to fix
            raise CliError(f"no scene file {', '.join(missing[:5])}" + (f" and {len(missing) - 5} more"
                                                                         if len(missing) > 5 else ""))
        plans = plan_outputs(args)
        tev_address = check_tev(args.tev)
        if args.denoise:
            from .denoise import available

            if not available():
                raise CliError("--denoise: Open Image Denoise is not installed (pip install pyoidn)")
    except CliError as exc:
        print(f"tessera: {exc}", file=sys.stderr)
        return 2
    batch = len(args.scenes) > 1
    failed: list[str] = []
    t0 = time.perf_counter()
    viewer = None
    if tev_address is not None:
        from .tev import TevClient

        viewer = TevClient(*tev_address, warn=lambda line: print(f"tessera: warning: {line}", file=sys.stderr,
                                                                  flush=True))
    try:
        for scene_path, plan in zip(args.scenes, plans):
            try:
                render_scene_file(args, scene_path, plan, batch, viewer)
            except FlagError as exc:  # the flags' values, whatever the scene
                print(f"tessera: {exc}", file=sys.stderr)
                return 2
            except SceneError as exc:
                print(f"tessera: {scene_path}: {exc}", file=sys.stderr)
                failed.append(scene_path)
            except (CliError, AssetError, ImageError) as exc:
                msg = str(exc)
                if not msg.startswith(scene_path):  # every scene error names the scene file
                    msg = f"{scene_path}: {msg}"
                print(f"tessera: {msg}", file=sys.stderr)
                failed.append(scene_path)
    finally:
        if viewer is not None:  # the files are written: what is still queued for the viewer goes now
            viewer.close()
    if batch and failed:
        names = ", ".join(failed[:5]) + (f" and {len(failed) - 5} more" if len(failed) > 5 else "")
        print(f"tessera: {len(failed)} of {len(args.scenes)} scenes failed: {names}", file=sys.stderr)
    elif batch and not args.quiet:
        print(f"rendered {len(args.scenes)} scenes in {time.perf_counter() - t0:.2f}s")
    return 2 if failed else 0


def check_tev(value: str | None) -> tuple[str, int] | None:
    """Return the (host, port) of a ``--tev`` value (None: no viewer); raise CliError for a bad address."""
    if value is None:
        return None
    from .tev import TevClient

    try:
        return TevClient.parse_address(value)
    except ValueError as exc:
        hint = ("; a bare --tev goes after the scene files" if value.lower().endswith(".json") or Path(value).is_file()
                else "")
        raise CliError(f"--tev {value}: {exc}{hint}") from None


def has_error(sampling, aovs: bool) -> bool:
    """Return whether a render's tiles carry the per-pixel error estimate: progressive ones always, uniform ones of two
    samples a pixel or more and adaptive ones when AOVs are asked for (renderer.adaptive.sample_uniform says why
    only then)."""
    from .adaptive import half_samples

    if sampling.mode == "uniform":
        return aovs and half_samples(sampling)[0] > 0
    return sampling.mode == "progressive" or aovs


def tev_planes(result) -> dict[str, np.ndarray]:
    """Return a TileResult's channels as the viewer gets them: R, G, B, samples and the error estimate (when the
    tiles carry it), (h, w) each."""
    planes = {"R": result.rgb[..., 0], "G": result.rgb[..., 1], "B": result.rgb[..., 2], "samples": result.samples}
    if result.error is not None:
        planes["error"] = result.error
    return planes


def scene_denoise(flag: bool | None, scene) -> bool:
    """Return whether a render of `scene` is denoised: --denoise / --no-denoise (`flag`) when given, else the scene's
    ``image.denoise``; raise CliError naming that field when the scene asks and Open Image Denoise is missing."""
    if flag is not None:
        return flag
    if scene.image.denoise:
        from .denoise import available

        if not available():
            raise CliError("image.denoise: Open Image Denoise is not installed (pip install pyoidn); render with "
                           "--no-denoise")
    return scene.image.denoise


def render_scene_file(args: argparse.Namespace, scene_path: str, plan: dict[str, str | None], batch: bool,
                      viewer=None) -> None:
    """Render one scene file with the options in `args` to the paths in `plan`; print what was written.

    With a `viewer` (a renderer.tev.TevClient) the image, named by the scene file's stem, is streamed to it tile
    by tile.  Raises SceneError, CliError, AssetError or ImageError for a scene that cannot be rendered.
    """
    from .compile import get_compiled
    from .render import render, stats_summary
    from .scene import SceneError, parse_scene
    from .tiles import split_tiles

    doc = apply_overrides(load_scene_document(scene_path), args.width, args.height, args.spp)
    try:
        scene = parse_scene(doc)
    except SceneError as exc:
        flagged = blame_flags(exc.problems, {"--width": args.width, "--height": args.height, "--spp": args.spp})
        if flagged:
            raise FlagError("; ".join(flagged)) from None
        raise
    denoise = scene_denoise(args.denoise, scene)
    resolver = AssetResolver(base_dir=Path(scene_path).resolve().parent)
    compiled = get_compiled(scene, resolver)
    label = f"{Path(scene_path).stem:13s} " if batch else ""
    progress = Progress(split_tiles(compiled.width, compiled.height, args.tile_size),
                        enabled=None if not args.progress else True, label=label)
    name = Path(scene_path).stem
    if viewer is not None:
        channels = ["R", "G", "B", "samples"] + (["error"] if has_error(scene.sampling, args.aovs or denoise)
                                                  else [])
        viewer.create_image(name, compiled.width, compiled.height, channels)

    def on_tile(result, done: int, total: int) -> None:
        progress.update(result, done, total)
        if viewer is not None:  # only queues the tile: the viewer's thread sends it
            viewer.update_image(name, result.tile.x0, result.tile.y0, tev_planes(result))
    t0 = time.perf_counter()
    film = render(scene, resolver, tile_size=args.tile_size, workers=args.workers, progress=on_tile,
                  aovs=bool(args.aovs or denoise), on_batch=progress.batch)
    denoised = None
    if denoise:
        from .outputs import denoise

        denoised = denoise(film)
        if viewer is not None:  # the viewer shows what -o gets
            viewer.update_image(name, 0, 0, {c: denoised[..., i] for i, c in enumerate("RGB")})
    elapsed = time.perf_counter() - t0
    written = write_outputs(film, compiled.max_samples_per_pixel, plan["output"], plan["heatmap"], plan["exr"],
                            plan["palette"], args.heatmap_gain, args.heatmap_style, denoised)
    if not args.quiet:
        spp = film.samples.mean()
        print(f"{scene_path + ': ' if batch else ''}{compiled.width}x{compiled.height} in {elapsed:.2f}s, "
              f"{spp:.2f} samples/pixel (max {int(film.samples.max())}), rays: {stats_summary(film.stats)}")
        for path in written:
            print(f"wrote {path}")


def resize_document(doc: dict[str, Any], width: int) -> dict[str, Any]:
    """Return the scene document rendered at `width` pixels wide, keeping its aspect ratio."""
    doc = json.loads(json.dumps(doc))
    image = doc.setdefault("image", {})
    w, h = document_size(image)
    image["width"], image["height"] = width, max(1, round(h * width / w))
    return doc


def quick_document(doc: dict[str, Any], width: int = 160) -> dict[str, Any]:
    """Return a small, fast version of a scene document (for smoke tests)."""
    doc = resize_document(doc, width)
    sampling = doc.setdefault("sampling", {})
    sampling["max_depth"] = min(sampling.get("max_depth", 2), 1)
    return doc


def cmd_demo(args: argparse.Namespace) -> int:
    from .compile import get_compiled
    from .render import render, stats_summary
    from .scene import SceneError, parse_scene

    try:
        check_counts(args.workers)
    except CliError as exc:
        print(f"tessera: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    names = [n for n in DEMO_SCENES if (SCENES_DIR / f"{n}.json").exists()]
    if args.only:
        names = [n for n in names if n in args.only]
    if not names:
        print(f"tessera: no demo scenes found in {SCENES_DIR}", file=sys.stderr)
        return 2
    for name in names:
        path = SCENES_DIR / f"{name}.json"
        try:
            doc = demo_document(name, load_scene_document(str(path)))
            if args.quick:
                doc = quick_document(doc, args.width or 160)
            elif args.width:
                doc = resize_document(doc, args.width)
            scene = parse_scene(doc)
            resolver = AssetResolver(base_dir=SCENES_DIR)
            compiled = get_compiled(scene, resolver)
            from .tiles import split_tiles

            progress = Progress(split_tiles(compiled.width, compiled.height, 64), label=f"{name:13s}")
            t0 = time.perf_counter()
            film = render(scene, resolver, tile_size=64, workers=args.workers, progress=progress.update,
                          on_batch=progress.batch)
            elapsed = time.perf_counter() - t0
            files = write_outputs(film, compiled.max_samples_per_pixel, str(out / f"{name}.ppm"),
                                  str(out / f"{name}ss.ppm"), None, str(out / f"{name}ss-palette.png"),
                                  heatmap_style="gray")
            files += write_outputs(film, compiled.max_samples_per_pixel, str(out / f"{name}.png"),
                                   str(out / f"{name}ss.png"), None, heatmap_style="gray")
        except (SceneError, CliError, AssetError, ImageError) as exc:
            print(f"tessera: {path.name}: {exc}", file=sys.stderr)
            return 2
        print(f"{name:13s} {compiled.width}x{compiled.height} {elapsed:6.2f}s  {film.samples.mean():5.2f} spp  "
              f"{DEMO_SCENES[name]}  [{stats_summary(film.stats)}]")
    extra = " (objectss.* is the classic objectss image: rays per pixel of object)" if "object" in names else ""
    print(f"wrote {len(names)} scenes and their supersampling images *ss.*{extra} to {out}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add the `render` and `demo` subcommands to a `tessera` argument parser."""
    p = sub.add_parser("render", help="render scene files to images",
                       description="Render one or more scene files.  Several scenes are rendered one after another in "
                       "this process, so start-up and the worker pool are paid once; their output paths must contain "
                       "{stem} (the scene file's name without .json) or {n} (its position, from 1).  A scene that "
                       "fails is reported on one line and the others still render (exit status 2).")
    p.add_argument("scenes", nargs="+", metavar="SCENE", help="scene JSON file(s)")
    p.add_argument("-o", "--output", help=f"output image, its format by extension: .png, .ppm, .exr (linear float, "
                   f"with the EXR channels), also .jpg and .tif (8-bit sRGB); default {SINGLE_OUTPUT}, with several "
                   f"scenes {BATCH_OUTPUT}")
    p.add_argument("--heatmap", help="supersampling image PNG/PPM (the palette, like the service's heatmap.png; "
                   "--heatmap-style gray for grayscale) or exact .exr")
    p.add_argument("--heatmap-style", choices=("palette", "gray"), default="palette",
                   help="palette (default): log scale blue->yellow, capped pixels red; gray: rays * gain, clamped to 255")
    p.add_argument("--heatmap-gain", type=float, help="gray style: grey levels per sample (default: 255 / max samples)")
    p.add_argument("--palette", help="also write the palette heatmap PNG here")
    p.add_argument("--exr", help="also write linear EXR (a .exr path) with a 'samples' channel (and 'error' in "
                   "progressive mode, and in uniform mode at 2 spp or more and adaptive mode with --aovs or --denoise)")
    p.add_argument("--aovs", action="store_true",
                   help="add first-hit AOVs to the EXR output (--exr or -o .exr, which it needs): albedo.R/G/B, "
                   "N.X/Y/Z, Z, id (any sampling mode)")
    p.add_argument("--denoise", action=argparse.BooleanOptionalAction, default=None,
                   help="denoise the finished image with Open Image Denoise, guided by albedo and normals; "
                   f"the raw image is kept beside it (<name>{RAW_MARK}.png, or raw.R/G/B in an EXR). Default: the "
                   "scene's image.denoise; --no-denoise renders raw whatever the scene asks")
    p.add_argument("--width", type=int, help="render at this width (alone: the height follows the scene's aspect)")
    p.add_argument("--height", type=int, help="render at this height (alone: the width follows the scene's aspect)")
    p.add_argument("--spp", type=int, help="uniform sampling with this many samples per pixel")
    p.add_argument("--workers", type=int, default=default_workers(), help="processes (default: one per core)")
    p.add_argument("--tile-size", type=int, default=64)
    p.add_argument("--tev", nargs="?", const="", metavar="HOST:PORT",
                   help="stream the image to a running tev viewer tile by tile as it renders (linear RGB, 'samples', "
                   "'error' where the EXR has it; one image per scene, named by the file's stem): HOST:PORT, PORT, or "
                   "a bare --tev after the scene files for tev's 127.0.0.1:14158.  A viewer that cannot be reached is "
                   "a warning: the render goes on")
    p.add_argument("--progress", action="store_true", help="show the progress bar even when not on a terminal")
    p.add_argument("-q", "--quiet", action="store_true")
    p.set_defaults(func=cmd_render)

    demo_help = ("render the six classic demo images (docs/origins.md) to PPM and PNG: demo, dist1, translucency, "
                 "object, volume, and objectss (rays per pixel of object); every scene's supersampling image is *ss.*")
    d = sub.add_parser("demo", help=demo_help, description=demo_help)
    d.add_argument("--out", default="demo-out")
    d.add_argument("--quick", action="store_true", help="small images, shallow refinement (a smoke test)")
    d.add_argument("--workers", type=int, default=default_workers(), help="processes (default: one per core)")
    d.add_argument("--width", type=int, help="render at this width (aspect kept)")
    d.add_argument("--only", nargs="*", help="render only these scenes")
    d.set_defaults(func=cmd_demo)


def main(argv: list[str] | None = None) -> int:
    """Run `render`/`demo` without the service layer (python -m renderer.cli)."""
    parser = argparse.ArgumentParser(prog="tessera")
    sub = parser.add_subparsers(dest="command", required=True)
    register(sub)
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    from renderer.runtime import exit_now

    exit_now(main())  # the render is written: leave without the interpreter's teardown (renderer/runtime.py)
