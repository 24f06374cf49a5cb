"""What the service needs from the renderer: submit-time checks (`prepare_job` turns a job body into what the
queue stores), and the per-tile render function.

A *render function* has the signature ``render_fn(scene, tile, should_abort, resolver, **options) ->
(TileResult, max_samples_per_pixel)``, where the options (:func:`render_options`, from the job's
``meta``) are passed only when the job asks for them: ``aovs=True`` also returns the tile's
first-hit AOVs.  The worker takes it as a parameter;
:func:`get_render_fn` returns the real one (``renderer.compile`` + ``renderer.render``)
or, for tests of the service plumbing only, ``fake`` (a cheap deterministic pattern).
"""

from __future__ import annotations

import functools
import hashlib
from pathlib import Path
from typing import Any, Callable

import numpy as np

from renderer.assets import AssetError, AssetResolver
from renderer.errors import RenderAborted
from renderer.scene import ImageTexture, Mesh, Scene, SceneError, canonical_json, parse_scene
from renderer.stats import max_samples_per_pixel
from renderer.tiles import Tile, TileResult, split_tiles

from . import datacache, stagelog
from .assetstore import AssetStore
from .queue.base import NewJob
from .schemas import JobCreate
from .settings import Settings
from .tileorder import stratified

RenderFn = Callable[[Scene, Tile, Callable[[], bool] | None, AssetResolver], tuple[TileResult, int]]


# The one abort exception: the renderer raises it when `should_abort` says so, the worker raises it itself
# (test delay, a lease lost after rendering); the worker re-queues the tile without counting an attempt
# or logging a failure (a graceful stop or a cancel used to be recorded as "tile ... failed: ").
Aborted = RenderAborted


def asset_ids(scene: Scene) -> list[str]:
    """Return the uploaded-asset ids a scene references (image textures and OBJ meshes), in scene order.

    The API publishes, and a worker fetches, exactly these (service/assetstore.py), found by walking the
    scene model rather than by searching its JSON; the walk would sit as well beside the model."""
    refs = [t.asset for t in scene.textures.values() if isinstance(t, ImageTexture) and t.asset]
    refs += [o.asset for o in scene.objects if isinstance(o, Mesh) and o.asset]
    return list(dict.fromkeys(refs))


def make_resolver(settings, store: AssetStore | None = None, cache_dir: Path | None = None) -> AssetResolver:
    """An AssetResolver for service scenes: no base directory (``file`` is refused), uploads by id, ``data:``
    URIs decoded into `cache_dir` (default: the workers' cache, service/datacache.py)."""
    store = store or AssetStore(settings.assets_dir)
    return AssetResolver(base_dir=None, store=store.path, cache_dir=cache_dir or datacache.cache_dir(settings.data_dir))


def resolve_assets(scene: Scene, resolver: AssetResolver, prefix: str = "scene") -> tuple[list[str], list[tuple]]:
    """Resolve every external reference of `scene`.

    Returns (problems as 'path: message' strings, [(kind 'image' | 'obj', JSON path, local file)])."""
    problems, found = [], []
    for name, tex in scene.textures.items():
        if isinstance(tex, ImageTexture):
            try:
                found.append(("image", f"{prefix}.textures.{name}", resolver.resolve(tex, f"{prefix}.textures.{name}")))
            except AssetError as exc:
                problems.append(str(exc))
    for i, obj in enumerate(scene.objects):
        if isinstance(obj, Mesh) and obj.vertices is None:
            try:
                found.append(("obj", f"{prefix}.objects[{i}]", resolver.resolve(obj, f"{prefix}.objects[{i}]", ".obj")))
            except AssetError as exc:
                problems.append(str(exc))
    return problems, found


def check_asset_costs(scene: Scene, assets: list[tuple], settings, prefix: str = "scene") -> list[str]:
    """Bound what decoding the scene's assets will cost, from file headers only (service/assetlimits.py).

    Every texture name counts: a cautious bound, since the renderer decodes, pyramids and packs each distinct
    image once per job (renderer/textures/image.py ImageDecodes, renderer/textures/kernels.py)."""
    from .assetlimits import image_size, obj_triangles

    problems = []
    texels, sizes = 0, []
    triangles = sum(len(o.triangles or ()) for o in scene.objects if isinstance(o, Mesh) and o.vertices is not None)
    for kind, path, file in assets:
        if kind == "image":
            try:
                w, h, _ = image_size(file)
            except ValueError as exc:
                problems.append(f"{path}: {exc}")
                continue
            texels += w * h
            sizes.append(f"{path.rsplit('.', 1)[-1]} {w}x{h}")
        else:
            left = settings.max_scene_triangles - triangles
            triangles += obj_triangles(file, stop_after=left)
            if triangles > settings.max_scene_triangles:
                problems.append(f"{path}: the scene's meshes have more than {settings.max_scene_triangles} triangles "
                                f"(the limit max_scene_triangles={settings.max_scene_triangles})")
                break
    if texels > settings.max_scene_texels:
        problems.append(f"{prefix}.textures: {texels} texels ({', '.join(sizes)}) exceed the limit max_scene_texels="
                        f"{settings.max_scene_texels}")
    return problems


def check_limits(scene: Scene, settings, prefix: str = "scene") -> list[str]:
    """Service limits beyond the scene model's own (which parse_scene enforces)."""
    problems = []
    px = scene.image.width * scene.image.height
    if px > settings.max_job_pixels:
        problems.append(f"{prefix}.image: {scene.image.width}x{scene.image.height} = {px} pixels exceeds the limit "
                        f"max_job_pixels={settings.max_job_pixels}")
    spp = max_samples_per_pixel(scene.sampling)
    samples = px * spp
    if samples > settings.max_job_samples:
        problems.append(f"{prefix}.sampling: up to {samples} camera rays ({px} pixels x {spp} "
                        f"per pixel) exceeds the limit max_job_samples={settings.max_job_samples}")
    return problems


def validate_scene(data: Any, settings, resolver: AssetResolver, prefix: str = "scene") -> tuple[Scene, list[tuple]]:
    """parse_scene + service limits + asset resolution; return (the scene, its resolved assets as
    :func:`resolve_assets` lists them) or raise SceneError with 'scene.path: message' problems.

    The scene's own limits come first: a scene refused by them never has its ``data:`` URIs decoded."""
    try:
        scene = parse_scene(data)
    except SceneError as exc:
        raise SceneError([f"{prefix}.{p}" if ": " in p else f"{prefix}: {p}" for p in exc.problems]) from None
    problems = check_limits(scene, settings, prefix)
    if problems:
        raise SceneError(problems)
    problems, assets = resolve_assets(scene, resolver, prefix)
    if not problems:
        problems = check_asset_costs(scene, assets, settings, prefix)
    if problems:
        raise SceneError(problems)
    return scene, assets


# --------------------------------------------------------------------------- admitting a job
# What POST /v1/jobs and POST /v1/batches both do to a job body before the queue stores it.


class TileGrid:
    """The tiles of an image as create_job takes them (dicts), made when iterated instead of held in memory.

    A 4096x4096 job at 32-pixel tiles has 16,384 tiles; a 256-job sweep would hold four million dicts."""

    def __init__(self, width: int, height: int, tile_size: int):
        self.width, self.height, self.tile_size = width, height, tile_size

    def __len__(self) -> int:
        return -(-self.width // self.tile_size) * -(-self.height // self.tile_size)

    def __iter__(self):  # in render order (service/tileorder.py)
        return (t.to_dict() for t in stratified(split_tiles(self.width, self.height, self.tile_size)))


def prepare_job(body: JobCreate, settings: Settings, prefix: str = "scene", assets: AssetStore | None = None) -> NewJob:
    """Validate one job body and publish its assets to the workers (`assets`); return the NewJob create_job stores,
    or raise SceneError with prefixed paths."""
    with datacache.checking_dir(settings.data_dir) as checking:  # removed once checked: workers decode their own
        scene, found = validate_scene(body.scene, settings, make_resolver(settings, assets, checking), prefix)
    denoise = scene.image.denoise if body.denoise is None else body.denoise  # the job's option overrides the scene's
    asked = f"{prefix[:-len('scene')]}denoise" if body.denoise is not None else f"{prefix}.image.denoise"
    problems = check_options(denoise, asked)
    if problems:
        raise SceneError(problems)
    if assets is not None:
        assets.publish(asset_ids(scene))
    passes = scene.sampling.mode == "progressive"  # rendered by passes over the whole frame (service/queue/base.py)
    tile_size = body.tile_size or (settings.default_pass_tile_size if passes else settings.default_tile_size)
    tiles = TileGrid(scene.image.width, scene.image.height, tile_size)
    if len(tiles) > settings.max_job_tiles:
        side = tile_size
        while len(TileGrid(scene.image.width, scene.image.height, side)) > settings.max_job_tiles:
            side *= 2
        where = prefix[:-len(".scene")] + ".tile_size" if prefix.endswith("].scene") else "tile_size"
        raise SceneError([f"{where}: {tile_size} makes {len(tiles)} tiles of a {scene.image.width}x"
                          f"{scene.image.height} image, more than the limit max_job_tiles={settings.max_job_tiles} "
                          f"(use tile_size {side} or more)"])
    meta = {}
    if body.aovs or denoise:  # job options live in meta (service.rendering.job_options reads them)
        meta = {"aovs": True, **({"denoise": True} if denoise else {})}
    if passes:
        meta.update(passes=True, target_error=scene.sampling.target_error)
    if body.time_limit is not None:
        if scene.sampling.mode != "progressive":
            where = prefix[:-len(".scene")] + ".time_limit" if prefix.endswith("].scene") else "time_limit"
            raise SceneError([f"{where}: only progressive sampling can stop at a time limit; {prefix}.sampling.mode "
                              f"is {scene.sampling.mode}"])
        meta["time_limit"] = body.time_limit
    files = datacache.data_files(found, checking)
    if files:  # what the workers' decoded data: URIs are named, kept while the job lives (service/datacache.py)
        meta["data_files"] = files
    return NewJob(scene_json=canonical_json(scene), name=body.name, priority=body.priority, width=scene.image.width,
                  height=scene.image.height, tile_size=tile_size, tiles=tiles, meta=meta or None,
                  max_samples=max_samples_per_pixel(scene.sampling))


def total_limits(settings: Settings) -> dict[str, int]:
    return {"max_queued_jobs": settings.max_queued_jobs, "max_queued_pixels": settings.max_queued_pixels}


# --------------------------------------------------------------------------- render functions


def job_options(meta: dict | None) -> dict[str, bool]:
    """Return a job's output options from its ``meta``: {"aovs": bool, "denoise": bool} (denoise implies aovs)."""
    meta = meta or {}
    denoise = bool(meta.get("denoise"))
    return {"aovs": bool(meta.get("aovs")) or denoise, "denoise": denoise}


def render_options(meta: dict | None) -> dict[str, bool]:
    """Return the keyword options a job's tiles are rendered with: {"aovs": True} for AOV or denoise jobs, else {}."""
    return {"aovs": True} if job_options(meta)["aovs"] else {}


@functools.lru_cache(maxsize=1)
def denoise_available() -> bool:
    """Return whether this process can denoise (Open Image Denoise, the `pyoidn` package, imports)."""
    from renderer.denoise import available

    return available()


def check_options(denoise: bool, field: str = "denoise") -> list[str]:
    """Return the problems of a job's output options ('path: message' strings): `denoise` needs Open Image Denoise
    in this process.  (`aovs` needs nothing: every sampling mode records AOVs, renderer.render.render_tiles.)

    `field` is the JSON path of what asked for denoising: the job's ``denoise`` option (``denoise``, or
    ``jobs[i].denoise`` in a batch) or the scene's own (``scene.image.denoise``)."""
    problems = []
    if denoise and not denoise_available():
        problems.append(f"{field}: Open Image Denoise is not installed on this server (pip install pyoidn); "
                        "submit with denoise false")
    return problems


def real_render(scene: Scene, tile: Tile, should_abort, resolver: AssetResolver,
                aovs: bool = False) -> tuple[TileResult, int]:
    from renderer.compile import get_compiled
    from renderer.render import render_tiles

    job = stagelog.current_job()
    with stagelog.stage(job, "compile"):
        compiled = get_compiled(scene, resolver)
    with stagelog.stage(job, "trace", 1):
        result = render_tiles(compiled, [tile], should_abort, aovs=aovs)[0]
    if should_abort is not None and should_abort():
        raise Aborted()
    return result, int(compiled.max_samples_per_pixel)


def real_render_batch(scene: Scene, tiles: list[Tile], should_abort, resolver: AssetResolver,
                      aovs: bool = False) -> list[tuple[TileResult, int]]:
    """Render several tiles of one scene as one wavefront (renderer.render.render_tiles); same bits as one by one."""
    from renderer.compile import get_compiled
    from renderer.render import render_tiles

    job = stagelog.current_job()
    with stagelog.stage(job, "compile"):
        compiled = get_compiled(scene, resolver)
    with stagelog.stage(job, "trace", len(tiles)):
        results = render_tiles(compiled, tiles, should_abort, aovs=aovs)
    if should_abort is not None and should_abort():
        raise Aborted()
    return [(r, int(compiled.max_samples_per_pixel)) for r in results]


def real_render_passes(scene: Scene, tiles: list[Tile], states: list, should_abort, resolver: AssetResolver,
                       aovs: bool = False, more_rounds=None, hand_off=None, give=None) -> list:
    """Render one more pass of each tile of a progressive job (renderer.render.render_pass) as one wavefront;
    `states` are the tiles' renderer.progressive.PixelState from their previous pass (None for the first), which the
    caller gives up (render_pass's `own`: the worker decodes them for this pass alone); `more_rounds` (None: always)
    says whether the pass may fold in another round (no once the job's time is up); `hand_off` and `give` let the
    caller take tiles away from the pass in flight for an idle peer (render_pass: their places are None)."""
    from renderer.compile import get_compiled
    from renderer.render import render_pass

    job = stagelog.current_job()
    with stagelog.stage(job, "compile"):
        compiled = get_compiled(scene, resolver)
    with stagelog.stage(job, "trace", len(tiles)):
        out = render_pass(compiled, tiles, states, should_abort, aovs=aovs, more_rounds=more_rounds, own=True,
                          hand_off=hand_off, give=give)
    if should_abort is not None and should_abort():
        raise Aborted()
    return out


def fake_render_passes(scene: Scene, tiles: list[Tile], states: list, should_abort, resolver: AssetResolver,
                       aovs: bool = False, more_rounds=None, hand_off=None, give=None) -> list:
    """TEST ONLY: passes of the fake pattern (fake_render), each tile converging after three: its state counts them
    (a pass of it has no rounds, so no tile is ever given away)."""
    from renderer.progressive import PixelState
    from renderer.render import PassResult

    out = []
    for tile, st in zip(tiles, states):
        result, _ = fake_render(scene, tile, should_abort, resolver, aovs=aovs)
        k = 0 if st is None else int(st.n[0])
        n = np.full(tile.width * tile.height, k + 1, np.int64)
        state = PixelState(pix=np.arange(len(n)), total=np.zeros((len(n), 3)), half=np.zeros((len(n), 3)), n=n,
                           n_half=n // 2, one=np.zeros(len(n)), err=np.zeros(len(n)), near=np.zeros(len(n)))
        result.error = np.full((tile.height, tile.width), 1.0 / (k + 1), np.float32)
        out.append(PassResult(result, state, k + 1 < 3, int(result.samples.sum())))
    return out


def passes_of(render_fn: RenderFn):
    """Return the pass form of a render function (progressive jobs): the real one's, or the fake pattern's."""
    return real_render_passes if render_fn is real_render else fake_render_passes


def batch_of(render_fn: RenderFn):
    """Return the batch form of a render function: the renderer's own for the real one, else one tile at a time."""
    if render_fn is real_render:
        return real_render_batch
    return lambda scene, tiles, should_abort, resolver, **options: [render_fn(scene, t, should_abort, resolver, **options)
                                                                     for t in tiles]


def fake_render(scene: Scene, tile: Tile, should_abort, resolver: AssetResolver,
                aovs: bool = False) -> tuple[TileResult, int]:
    """TEST ONLY: a deterministic pattern that depends on the scene hash and the pixel position (and, with
    `aovs`, made-up AOVs of the right shapes and ranges)."""
    seed = int(hashlib.sha256(scene.content_hash().encode()).hexdigest()[:8], 16)
    ys, xs = np.mgrid[tile.y0:tile.y1, tile.x0:tile.x1]
    base = ((xs * 7 + ys * 13 + seed) % 97).astype(np.float32) / 96.0
    rgb = np.stack([base, base[::-1] if base.ndim == 2 else base, 1.0 - base], axis=-1).astype(np.float32)
    samples = (4 + ((xs + ys + seed) % 5) * 4).astype(np.int32)
    capped = samples >= 20
    h, w = tile.height, tile.width
    stats = {"camera": int(samples.sum()), "shadow": int(h * w)}
    aov = None
    if aovs:
        n = np.zeros((h, w, 3), np.float32)
        n[..., 1] = 1.0
        aov = {"albedo": np.clip(rgb, 0, 1), "N": n, "Z": (1.0 + base).astype(np.float32),
               "id": np.zeros((h, w), np.int32)}
    return TileResult(tile, rgb, samples, capped, stats, aovs=aov), 20


def get_render_fn(name: str) -> RenderFn:
    if name == "real":
        return real_render
    if name == "fake":
        return fake_render
    raise ValueError(f"unknown renderer {name!r} (real, fake)")
