"""renderer/compilecache.py: compiled pieces kept between compiles, and shared between processes through a folder."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
from pathlib import Path

import numpy as np

from renderer import compilecache
from renderer.assets import AssetResolver
from renderer.compile import compile_scene
from renderer.render import render
from renderer.scene import parse_scene

ROOT = Path(__file__).resolve().parents[2]


def _build_counter():
    calls = []

    def build():
        calls.append(1)
        return {"a": np.arange(12, dtype=np.float32).reshape(4, 3), "b": np.array([7], np.int64)}

    return calls, build


def test_a_piece_is_built_once_and_handed_out_as_a_plain_writable_array(tmp_path):
    calls, build = _build_counter()
    k = compilecache.key("test", 1, np.array([1.0, 2.0]))
    assert k == compilecache.key("test", 1, np.array([1.0, 2.0])) != compilecache.key("test", 2, np.array([1.0, 2.0]))
    first = compilecache.get(k, build)
    assert compilecache.get(k, build) is first and len(calls) == 1
    compilecache.configure(tmp_path)
    k2 = compilecache.key("test", "on disk")
    got = compilecache.get(k2, build)
    for a in got.values():  # the compiled kernels' guards take exactly this (renderer/jit.py)
        assert type(a) is np.ndarray and a.flags.c_contiguous and a.flags.writeable
    assert np.array_equal(got["a"], build()["a"]) and sorted(p.suffix for p in tmp_path.glob(f"{k2}.*")) == [
        ".lock", ".names", ".npy", ".npy"]


def _load_in_child(directory: str, k: str, out) -> None:
    from renderer import compilecache as cc

    cc.configure(directory)

    def refuse():
        raise AssertionError("built again in another process")

    got = cc.get(k, refuse)
    out.put({n: a.tolist() for n, a in got.items()})


def test_another_process_maps_the_piece_instead_of_building_it(tmp_path):
    compilecache.configure(tmp_path)
    calls, build = _build_counter()
    k = compilecache.key("test", "shared")
    mine = compilecache.get(k, build)
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    p = ctx.Process(target=_load_in_child, args=(str(tmp_path), k, out))
    p.start()
    theirs = out.get(timeout=120)
    p.join(60)
    assert p.exitcode == 0 and theirs == {n: a.tolist() for n, a in mine.items()} and len(calls) == 1


def test_collect_keeps_the_most_recently_used_pieces_under_the_budget(tmp_path):
    compilecache.configure(tmp_path)
    keys = []
    for i in range(3):
        k = compilecache.key("test", "collect", i)
        compilecache.get(k, lambda i=i: {"a": np.full(1000, i, np.float64)})
        keys.append(k)
    size = sum(p.stat().st_size for p in tmp_path.glob(f"{keys[0]}.*.npy"))
    for age, k in zip((300, 200, 100), keys):  # keys[0] the least recently used
        for f in tmp_path.glob(f"{k}.*.npy"):
            os.utime(f, (f.stat().st_atime - age, f.stat().st_mtime - age))
    freed = compilecache.collect(tmp_path, 2 * size)
    assert freed == size
    assert not list(tmp_path.glob(f"{keys[0]}.*")) and all(list(tmp_path.glob(f"{k}.*.npy")) for k in keys[1:])


def _textured_volume_scene() -> dict:
    doc = json.loads((ROOT / "scenes" / "object.json").read_text())
    doc["image"] = {"width": 48, "height": 36}
    doc["sampling"] = {"mode": "uniform", "spp": 1, "seed": 3}
    return doc


def _decodes(monkeypatch) -> list:
    import renderer.textures.image as image_mod

    calls = []
    real = image_mod.read_image
    monkeypatch.setattr(image_mod, "read_image", lambda path: calls.append(path) or real(path))
    return calls


def test_a_recompiled_scene_decodes_nothing_and_renders_the_same_bits(monkeypatch):
    from renderer import compile as compile_mod

    res = AssetResolver(base_dir=ROOT / "scenes")
    calls = _decodes(monkeypatch)
    doc = _textured_volume_scene()
    first = render(parse_scene(doc), res)
    decoded, built = len(calls), compilecache.stats()["builds"]
    assert decoded > 0 and built > 0
    # another scene with the same textures and volume (another sampling seed, camera): compiled anew
    compile_scene(parse_scene(dict(doc, sampling=dict(doc["sampling"], seed=4))), res)
    compile_mod._CACHE.clear()  # the compiled scenes themselves: the next render compiles again
    again = render(parse_scene(doc), res)
    assert len(calls) == decoded and compilecache.stats()["builds"] == built  # pyramids, texels, grids kept
    assert np.array_equal(first.rgb, again.rgb) and np.array_equal(first.samples, again.samples)


def _render_in_child(directory: str, out) -> None:
    import renderer.textures.image as image_mod
    from renderer import compilecache as cc

    cc.configure(directory)
    calls = []
    real = image_mod.read_image
    image_mod.read_image = lambda path: calls.append(path) or real(path)
    film = render(parse_scene(_textured_volume_scene()), AssetResolver(base_dir=ROOT / "scenes"))
    out.put((len(calls), cc.stats()["builds"], film.rgb.tobytes()))


def test_a_fresh_process_with_the_folder_builds_nothing(tmp_path):
    from renderer import compile as compile_mod

    compile_mod._CACHE.clear()  # compiled here, so its pieces go to the folder
    compilecache.configure(tmp_path)
    film = render(parse_scene(_textured_volume_scene()), AssetResolver(base_dir=ROOT / "scenes"))
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    p = ctx.Process(target=_render_in_child, args=(str(tmp_path), out))
    p.start()
    decodes, builds, rgb = out.get(timeout=300)
    p.join(60)
    assert (decodes, builds) == (0, 0) and rgb == film.rgb.tobytes()


def _rss_file_kib() -> int:
    for line in open("/proc/self/status"):
        if line.startswith("RssFile:"):
            return int(line.split()[1])
    raise OSError("no RssFile")


def test_release_pages_drops_the_resident_pages_of_mapped_pieces_and_keeps_them_readable(tmp_path):
    if not os.path.exists("/proc/self/status"):
        import pytest

        pytest.skip("needs /proc")
    compilecache.clear()
    compilecache.configure(tmp_path)
    try:
        want = np.random.default_rng(7).random((1 << 21, 4)).astype(np.float32)  # 32 MiB
        got = compilecache.get(compilecache.key("test", "release"), lambda: {"texels": want})["texels"]
        assert not got.flags.owndata  # a view of the file's map
        assert np.array_equal(got, want)  # every page read: resident
        before = _rss_file_kib()
        assert compilecache.release_pages() >= want.nbytes
        assert before - _rss_file_kib() >= 0.9 * want.nbytes / 1024
        assert np.array_equal(got, want)  # read again from the page cache
    finally:
        compilecache.configure(None)
        compilecache.clear()


def test_a_scene_that_differs_in_its_sampling_alone_shares_the_compiled_one_and_renders_as_if_compiled_afresh(
        monkeypatch):
    # a job continued to a tighter target (or a larger max_spp) asks for the scene with that sampling: its worker
    # reuses what it compiled for the job, and the render is the one a fresh compile gives
    from renderer import compile as compile_mod

    res = AssetResolver(base_dir=ROOT / "scenes")
    doc = _textured_volume_scene()
    doc["sampling"] = {"mode": "progressive", "target_error": 0.05, "max_spp": 8, "seed": 3}
    tight = dict(doc, sampling=dict(doc["sampling"], target_error=0.01, max_spp=16))
    compile_mod._CACHE.clear()
    loose_cs = compile_mod.get_compiled(parse_scene(doc), res)
    compiles = []
    real = compile_mod.compile_scene
    monkeypatch.setattr(compile_mod, "compile_scene", lambda *a, **k: compiles.append(1) or real(*a, **k))
    shared = compile_mod.get_compiled(parse_scene(tight), res)
    assert not compiles and shared.accel is loose_cs.accel and shared.textures is loose_cs.textures
    assert shared.scene.sampling.target_error == 0.01 and shared.max_samples_per_pixel == 16
    assert loose_cs.scene.sampling.target_error == 0.05 and loose_cs.max_samples_per_pixel == 8
    # another camera is another compile
    moved = dict(tight, camera=dict(tight["camera"], fov=tight["camera"].get("fov", 40) + 5))
    compile_mod.get_compiled(parse_scene(moved), res)
    assert len(compiles) == 1
    got = render(parse_scene(tight), res)
    compile_mod._CACHE.clear()
    fresh = render(parse_scene(tight), res)
    assert np.array_equal(got.rgb, fresh.rgb) and np.array_equal(got.samples, fresh.samples)
