"""The `tessera render` command: outputs, progress summary, one-line errors with exit status 2."""

import json
import subprocess
import sys

import numpy as np

from renderer import imageio

from .helpers import scene_doc


def run(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "service.cli", *args], capture_output=True, text=True, cwd=cwd, timeout=300)


def test_render_writes_png_ppm_exr_and_heatmap(tmp_path):
    scene = tmp_path / "s.json"
    scene.write_text(json.dumps(scene_doc()))
    r = run("render", str(scene), "-o", str(tmp_path / "a.ppm"), "--heatmap", str(tmp_path / "h.png"),
            "--exr", str(tmp_path / "a.exr"), "--workers", "1")
    assert r.returncode == 0, r.stderr
    assert "samples/pixel" in r.stdout and "camera" in r.stdout
    assert (tmp_path / "a.ppm").read_bytes().startswith(b"P6\n32 24\n255\n")
    ppm = imageio.read_image(tmp_path / "a.ppm")
    exr, names = imageio.read_exr_channels(tmp_path / "a.exr")
    # progressive sampling (the default) stores each pixel's sample count and error estimate
    assert names[:3] == ["R", "G", "B"] and sorted(names[3:]) == ["error", "samples"]
    samples, error = exr[..., names.index("samples")], exr[..., names.index("error")]
    assert (samples >= 1).all() and samples.max() > 1 and (error >= 0).all()
    # the PPM is the EXR's linear image in sRGB, top row first
    np.testing.assert_allclose(imageio.to_srgb8(exr[..., :3]), np.round(imageio.linear_to_srgb(ppm) * 255), atol=1)


def test_overrides_change_the_size(tmp_path):
    scene = tmp_path / "s.json"
    scene.write_text(json.dumps(scene_doc()))
    r = run("render", str(scene), "-o", str(tmp_path / "a.png"), "--width", "20", "--height", "10", "--spp", "2", "--workers", "1")
    assert r.returncode == 0, r.stderr
    assert imageio.read_image(tmp_path / "a.png").shape == (10, 20, 3)


def test_one_side_given_keeps_the_scene_aspect_ratio():
    from renderer.cli import apply_overrides

    doc = {"image": {"width": 160, "height": 120}}
    assert apply_overrides(doc, 512, None, None)["image"] == {"width": 512, "height": 384}
    assert apply_overrides(doc, None, 60, None)["image"] == {"width": 80, "height": 60}
    assert apply_overrides({}, 320, None, None)["image"] == {"width": 320, "height": 240}  # the 640x480 default
    assert apply_overrides(doc, 50, 50, None)["image"] == {"width": 50, "height": 50}
    assert doc == {"image": {"width": 160, "height": 120}}  # the caller's document is not changed


def test_bad_scene_is_one_line_naming_the_path(tmp_path):
    doc = scene_doc()
    doc["objects"][0]["radius"] = -2
    scene = tmp_path / "bad.json"
    scene.write_text(json.dumps(doc))
    r = run("render", str(scene), "-o", str(tmp_path / "x.png"))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "objects[0].radius" in lines[0] and "Traceback" not in r.stderr


def test_invalid_json_and_missing_obj(tmp_path):
    (tmp_path / "bad.json").write_text("{\"objects\": [")
    r = run("render", str(tmp_path / "bad.json"))
    assert r.returncode == 2 and "invalid JSON at line 1" in r.stderr
    doc = scene_doc(objects=[{"type": "mesh", "file": "missing.obj", "material": "white"}])
    (tmp_path / "m.json").write_text(json.dumps(doc))
    r = run("render", str(tmp_path / "m.json"))
    assert r.returncode == 2 and "objects[0].file" in r.stderr and "Traceback" not in r.stderr


def test_obj_file_next_to_the_scene(tmp_path):
    (tmp_path / "tri.obj").write_text("v -1 -1 0\nv 1 -1 0\nv 0 1 0\nf 1 2 3\n")
    doc = scene_doc(objects=[{"type": "mesh", "file": "tri.obj", "material": "white"}])
    (tmp_path / "m.json").write_text(json.dumps(doc))
    r = run("render", str(tmp_path / "m.json"), "-o", str(tmp_path / "m.png"), "--workers", "1")
    assert r.returncode == 0, r.stderr
    img = imageio.read_image(tmp_path / "m.png")
    assert img[12, 16].max() > 0.05 and img[1, 1].max() == 0


def test_bad_output_path_fails_before_rendering(tmp_path):
    scene = tmp_path / "s.json"
    scene.write_text(json.dumps(scene_doc(image={"width": 4000, "height": 4000})))  # would take minutes
    for out, needle in ((tmp_path / "x.jpg2", "unknown image format"), (tmp_path / "no" / "x.png", "does not exist")):
        r = run("render", str(scene), "-o", str(out))
        assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr



def test_several_scenes_render_in_one_call_and_a_bad_one_does_not_stop_the_rest(tmp_path):
    # a script's batch of variants: one process, each image the same as rendering its scene alone
    for name, background in (("red", [0.6, 0.1, 0.1]), ("blue", [0.1, 0.1, 0.6])):
        (tmp_path / f"{name}.json").write_text(json.dumps(scene_doc(background=background)))
    bad = scene_doc()
    bad["objects"][0]["radius"] = -2
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    scenes = [str(tmp_path / f"{n}.json") for n in ("red", "bad", "blue")]
    r = run("render", *scenes, "-o", str(tmp_path / "out-{stem}.png"), "--heatmap", str(tmp_path / "ss-{n}.png"),
            "--workers", "2")
    assert r.returncode == 2
    errors = r.stderr.strip().splitlines()
    assert len(errors) == 2 and "Traceback" not in r.stderr
    assert "bad.json" in errors[0] and "objects[0].radius" in errors[0]
    assert "1 of 3 scenes failed" in errors[1] and "bad.json" in errors[1]
    assert sorted(p.name for p in tmp_path.glob("*.png")) == ["out-blue.png", "out-red.png", "ss-1.png", "ss-3.png"]
    red, blue = (imageio.read_image(tmp_path / f"out-{n}.png") for n in ("red", "blue"))
    assert red[0, 0, 0] > red[0, 0, 2] and blue[0, 0, 2] > blue[0, 0, 0]  # each scene went to its own file
    alone = run("render", scenes[2], "-o", str(tmp_path / "alone.png"), "--workers", "1")
    assert alone.returncode == 0, alone.stderr
    assert (tmp_path / "alone.png").read_bytes() == (tmp_path / "out-blue.png").read_bytes()
    ok = run("render", scenes[0], scenes[2], "-o", str(tmp_path / "{n}.png"), "--workers", "1")
    assert ok.returncode == 0, ok.stderr
    assert "rendered 2 scenes" in ok.stdout and (tmp_path / "2.png").read_bytes() == (tmp_path / "alone.png").read_bytes()


def test_several_scenes_need_an_output_path_each_before_anything_renders(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    for folder in ("a", "b"):
        (tmp_path / folder / "s.json").write_text(json.dumps(scene_doc()))
    scenes = [str(tmp_path / "a" / "s.json"), str(tmp_path / "b" / "s.json")]
    cases = ((["-o", str(tmp_path / "x.png")], "-o", "{stem}"),  # one file for two scenes
             (["-o", str(tmp_path / "{n}.png"), "--exr", str(tmp_path / "x.exr")], "--exr", "{stem}"),
             (["-o", str(tmp_path / "{stem}.png")], "would both write", "{n}"),  # both named s
             (["-o", str(tmp_path / "{n}.png"), "--palette", str(tmp_path / "{n}.png")], "--palette", "-o already"),
             (["-o", str(tmp_path / "none" / "{n}.png")], "does not exist", "none"))
    for options, needle, hint in cases:
        r = run("render", *scenes, *options)
        assert r.returncode == 2, (options, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0] and hint in lines[0] and "Traceback" not in r.stderr, lines
        assert not list(tmp_path.rglob("*.png")) and not list(tmp_path.rglob("*.exr"))
    r = run("render", *scenes, "-o", str(tmp_path / "{n}-{stem}.png"), "--workers", "1", "-q")
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in tmp_path.glob("*.png")) == ["1-s.png", "2-s.png"]


def test_an_empty_scene_renders_its_background_without_loading_kernels(tmp_path):
    # `tessera render` of a scene with no objects never imports numba (or Embree): its start-up is imports only.
    # (The PNG's sRGB encoding is a kernel: without the compiled module it needs numba's JIT.)
    from .test_aot import require_compiled_module

    require_compiled_module()
    doc = scene_doc(image={"width": 64, "height": 40}, objects=[], background=[0.5, 0.25, 0.0])
    (tmp_path / "e.json").write_text(json.dumps(doc))
    code = (
        "import sys\n"
        "from service.cli import main\n"
        f"rc = main(['render', {str(tmp_path / 'e.json')!r}, '-o', {str(tmp_path / 'e.png')!r}, '--workers', '2'])\n"
        "print(rc, 'numba' in sys.modules, 'embreex' in sys.modules)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split()[-3:] == ["0", "False", "False"]
    assert "1.00 samples/pixel" in r.stdout  # progressive (the default): nothing to refine
    img = imageio.read_image(tmp_path / "e.png")
    assert img.shape == (40, 64, 3)
    np.testing.assert_allclose(img.reshape(-1, 3), np.broadcast_to([0.5, 0.25, 0.0], (64 * 40, 3)), atol=0.01)


def test_bad_worker_count_or_tile_size_is_one_line(tmp_path):
    scene = tmp_path / "s.json"
    scene.write_text(json.dumps(scene_doc()))
    for flag, value in (("--workers", "0"), ("--tile-size", "-4")):
        r = run("render", str(scene), "-o", str(tmp_path / "x.png"), flag, value)
        assert r.returncode == 2, r.stderr
        assert flag in r.stderr and "at least 1" in r.stderr and "Traceback" not in r.stderr
        assert not (tmp_path / "x.png").exists()


def test_exr_files_are_byte_reproducible(tmp_path):
    # no timestamp in the header: the same render gives the same bytes a second later
    import time

    from renderer import imageio

    img = np.zeros((4, 4, 3), np.float32)
    imageio.write_exr(tmp_path / "a.exr", img, np.ones((4, 4)))
    time.sleep(1.1)  # OpenImageIO's DateTime has one-second resolution
    imageio.write_exr(tmp_path / "b.exr", img, np.ones((4, 4)))
    assert (tmp_path / "a.exr").read_bytes() == (tmp_path / "b.exr").read_bytes()


def _one_line(r) -> str:
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, (r.returncode, r.stderr)
    return lines[0]


def test_output_options_say_what_they_write(tmp_path):
    scene = tmp_path / "s.json"
    scene.write_text(json.dumps(scene_doc(image={"width": 4000, "height": 4000})))  # refused before rendering
    line = _one_line(run("render", str(scene), "-o", str(tmp_path / "x.png"), "--exr", str(tmp_path / "h.png")))
    assert line.startswith("tessera: --exr") and ".exr" in line, line
    line = _one_line(run("render", str(scene), "-o", str(tmp_path / "x.png"), "--aovs"))
    assert "--aovs" in line and ".exr" in line, line  # AOVs live in EXR files only: nothing would carry them
    assert not list(tmp_path.glob("*.png"))
    helptext = run("render", "--help").stdout
    assert ".jpg" in helptext and ".tif" in helptext  # what -o writes, by extension


def test_scene_errors_name_the_scene_file_and_flag_errors_the_flag(tmp_path):
    scene = tmp_path / "s.json"
    scene.write_text(json.dumps(scene_doc(textures={"t": {"type": "image", "file": "nope.png"}})))
    line = _one_line(run("render", str(scene), "-o", str(tmp_path / "x.png")))
    assert line.startswith(f"tessera: {scene}: textures.t.file"), line  # like every other scene error
    scene.write_text(json.dumps(scene_doc()))
    for flag, value in (("--spp", "0"), ("--spp", "1000000"), ("--width", "0"), ("--height", "-3"),
                        ("--width", "100000")):
        line = _one_line(run("render", str(scene), "-o", str(tmp_path / "x.png"), flag, value))
        assert line.startswith(f"tessera: {flag}"), (flag, value, line)  # the flag's value, not the scene file
    doc = scene_doc(image={"width": "640", "height": 480})
    scene.write_text(json.dumps(doc))
    line = _one_line(run("render", str(scene), "-o", str(tmp_path / "x.png"), "--width", "16"))
    assert "image.width" in line and "'640'" in line, line  # the flag does not hide the scene's bad value


def test_a_missing_scene_is_reported_before_the_output_folder(tmp_path):
    line = _one_line(run("render", str(tmp_path / "variants" / "*.json"), "-o", str(tmp_path / "renders" / "{stem}.png")))
    assert "variants" in line and "renders" not in line, line


def test_unknown_keys_get_a_suggestion(tmp_path):
    doc = scene_doc()
    doc["objects"][0]["raduis"] = doc["objects"][0].pop("radius")
    doc["camrea"] = doc.pop("camera")
    scene = tmp_path / "s.json"
    scene.write_text(json.dumps(doc))
    r = run("render", str(scene), "-o", str(tmp_path / "x.png"))
    assert "objects[0].raduis: unknown key" in r.stderr and "did you mean 'radius'" in r.stderr, r.stderr
    assert "did you mean 'camera'" in r.stderr, r.stderr


def test_bench_and_submit_help_name_the_command_and_the_server_variable():
    r = run("bench", "--help")
    assert r.returncode == 0 and r.stdout.startswith("usage: tessera bench"), r.stdout[:200]
    r = run("submit", "--help")
    assert "TESSERA_SERVER" in r.stdout and "TESSERA_API_TOKEN" in r.stdout, r.stdout


def _progress_segments(stderr: str) -> list[str]:
    # the states of the one-line progress bar, as a terminal overwrote them ("\r" before each)
    return [s.strip() for s in stderr.replace("\n", "\r").split("\r") if "tiles" in s]


def test_the_progress_line_shows_the_estimators_words_once_it_has_an_estimate(tmp_path, monkeypatch, capsys):
    # the bar's ETA is renderer/eta.py's estimate in its words, and only once it has one
    from renderer import eta
    from renderer.cli import main

    made, shown = [], []
    real_tile_job, real_words = eta.tile_job, eta.words
    monkeypatch.setattr(eta, "tile_job", lambda *a, **k: made.append(real_tile_job(*a, **k)) or made[-1])
    monkeypatch.setattr(eta, "words", lambda progress: shown.append(real_words(progress)) or shown[-1])
    # a uniform 4 spp image of 192x144 is several wavefronts (renderer.render.WAVEFRONT_SAMPLES) of 16x16 tiles
    doc = scene_doc(image={"width": 192, "height": 144}, sampling={"mode": "uniform", "spp": 4, "seed": 1})
    (tmp_path / "s.json").write_text(json.dumps(doc))
    assert main(["render", str(tmp_path / "s.json"), "-o", str(tmp_path / "s.png"), "--progress", "--workers", "1",
                 "--tile-size", "16", "--quiet"]) == 0
    segments = _progress_segments(capsys.readouterr().err)
    assert segments[-1].startswith("[" + "#" * 28 + "] 108/108 tiles") and "done in" in segments[-1]
    assert made and made[0] is None  # one batch measured: no estimate yet
    assert "ETA" not in segments[0]  # ... and none shown
    estimates = [e for e in made if e is not None and e is not eta.DONE]
    assert estimates, "the render was long enough for an estimate"
    etas = {s[s.index("ETA"):] for s in segments if "ETA" in s}
    assert etas and etas <= set(shown)  # every ETA shown is the estimator's words


def test_the_progress_line_shows_the_range_when_it_is_wide(tmp_path, monkeypatch, capsys):
    from renderer import eta
    from renderer.cli import main

    doc = scene_doc(image={"width": 192, "height": 144}, sampling={"mode": "uniform", "spp": 4, "seed": 1})
    (tmp_path / "s.json").write_text(json.dumps(doc))
    for estimate, words in ((eta.Estimate(125.0, 80.5, 200.5), "ETA 1 min 20 s-3 min 20 s"),
                            (eta.Estimate(125.0, 120.5, 130.5), "ETA 2 min 5 s")):
        monkeypatch.setattr(eta, "tile_job", lambda *a, e=estimate, **k: e)
        assert main(["render", str(tmp_path / "s.json"), "-o", str(tmp_path / "s.png"), "--progress",
                     "--workers", "1", "--tile-size", "16", "--quiet"]) == 0
        segments = _progress_segments(capsys.readouterr().err)
        assert segments[0].endswith(words) and "done in" in segments[-1]
