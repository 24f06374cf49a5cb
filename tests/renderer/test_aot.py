"""Kernels compiled ahead of time (renderer/aot.py, renderer/jit.py): the same images as numba's JIT,
no JIT in a render of any seed scene, argument guards that refuse what the compiled code cannot take,
and a build key that follows the code the kernels are compiled from (not comments)."""

import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
from collections import namedtuple
from pathlib import Path

import numpy as np
import pytest

from renderer import jit

ROOT = Path(__file__).resolve().parents[2]

# Renders every probe of renderer.aot.probe_films; prints one JSON line of image hashes and kernel state.
PROBE_SCRIPT = """
import hashlib, json, sys
from renderer import jit
from renderer.aot import probe_films
digests = {}
for label, film in probe_films(32):
    h = hashlib.sha256(film.rgb.tobytes() + film.samples.tobytes())
    for name in sorted(film.aovs or {}):
        h.update(name.encode() + film.aovs[name].tobytes())
    digests[label] = h.hexdigest()
print(json.dumps({"mode": jit.mode(), "fallbacks": jit.fallbacks, "numba": "numba" in sys.modules,
                  "digests": digests}))
"""


def _probe_process(**env) -> subprocess.Popen:
    # output to files, not pipes: a run in the background (start_jit_probes) must not stall on a full pipe
    out, err = tempfile.TemporaryFile("w+"), tempfile.TemporaryFile("w+")
    proc = subprocess.Popen([sys.executable, "-c", PROBE_SCRIPT], cwd=ROOT, stdout=out, stderr=err, text=True,
                            env={**os.environ, **env})
    proc.outputs = (out, err)
    return proc


def _probe_result(proc: subprocess.Popen) -> dict:
    try:
        proc.wait(timeout=900)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise
    out, err = proc.outputs
    out.seek(0)
    err.seek(0)
    stdout, stderr = out.read(), err.read()
    out.close()
    err.close()
    assert proc.returncode == 0, stderr[-3000:]
    return json.loads(stdout.strip().splitlines()[-1])


def run_probes(**env) -> dict:
    return _probe_result(_probe_process(**env))


def jit_cache_key() -> str:
    """A key over everything the JIT side's images depend on: the renderer's sources and signatures (with the
    Python, numpy, numba and llvmlite versions: jit.build_key), this CPU and the probe script."""
    from importlib.metadata import version

    try:
        with open("/proc/cpuinfo") as f:
            cpu = [line for line in f.read(65536).splitlines() if line.startswith(("model name", "flags"))][:2]
    except OSError:
        cpu = [os.uname().machine]
    # every renderer source byte, not only what the compiled modules are made of: the JIT's images follow
    # the Python around the kernels too (render.py, tilerender.py, ...)
    sources = hashlib.sha256()
    for path in sorted((ROOT / "renderer").rglob("*.py")):
        if "_aot" not in path.parts:
            sources.update(str(path.relative_to(ROOT)).encode() + b"\0" + path.read_bytes())
    parts = [jit.build_key(), sources.hexdigest(), version("numba"), version("llvmlite"), *cpu, PROBE_SCRIPT]
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:16]


def _jit_cache_path() -> Path | None:
    where = os.environ.get("TESSERA_TEST_CACHE", str(Path.home() / ".cache" / "tessera-tests"))
    return Path(where) / f"jit-probes-{jit_cache_key()}.json" if where != "0" else None


def _cached_jit_probes(path: Path | None) -> dict | None:
    if path is not None and path.exists():
        try:
            return json.loads(path.read_text())
        except ValueError:
            pass  # a torn write: run it again
    return None


# The JIT run started early (tests/conftest.py: start_jit_probes), while other tests run
_EARLY: dict[str, subprocess.Popen] = {}


def start_jit_probes() -> None:
    """Start the JIT side's probe run now, in the background, unless its images are remembered: it is a minute
    or more of numba compiling on one core, which the rest of the suite (mostly waiting on servers) leaves
    idle.  `jit_probes` takes its result."""
    if jit.aot_module() is None:
        return  # the test is skipped (or fails) before it needs them
    if "jit" not in _EARLY and _cached_jit_probes(_jit_cache_path()) is None:
        _EARLY["jit"] = _probe_process(TESSERA_JIT="1")


def stop_jit_probes(proc: subprocess.Popen | None = None) -> None:
    """Stop a background probe run nobody took (the session ended before its test ran)."""
    proc = proc or _EARLY.pop("jit", None)
    if proc is not None and proc.poll() is None:
        proc.kill()
        proc.wait()


def jit_probes() -> dict:
    """`run_probes` under numba's JIT, remembered under `jit_cache_key` in TESSERA_TEST_CACHE (default
    ~/.cache/tessera-tests; "0": never).  The JIT run is a minute of numba compiling every kernel afresh
    in a new checkout (four on a loaded machine) and gives the same images until one of the key's inputs
    changes, while the compiled module, the side under test, is rendered every run."""
    path = _jit_cache_path()
    early = _EARLY.pop("jit", None)
    cached = _cached_jit_probes(path)
    if cached is not None:
        stop_jit_probes(early)  # remembered meanwhile (another run of the suite)
        return cached
    jitted = _probe_result(early) if early is not None else run_probes(TESSERA_JIT="1")
    assert jitted["mode"] == "jit" and jitted["numba"] is True
    if path is not None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".{os.getpid()}.tmp")
            tmp.write_text(json.dumps(jitted))
            os.replace(tmp, path)
            for old in sorted(path.parent.glob("jit-probes-*.json"), key=lambda p: p.stat().st_mtime)[:-20]:
                old.unlink(missing_ok=True)  # other trees' keys: the 20 newest are kept
        except OSError:
            pass  # a read-only home: no cache
    return jitted


def require_compiled_module():
    if jit.aot_module() is None:
        if os.environ.get("TESSERA_REQUIRE_AOT") == "1":
            pytest.fail(f"no compiled kernels: {jit._AOT_STATE.get('why')}")
        pytest.skip(f"no compiled kernels ({jit._AOT_STATE.get('why')})")


def test_compiled_kernels_render_every_probe_as_the_jit_does_without_numba():
    require_compiled_module()
    aot = run_probes()
    assert aot["mode"] == "aot"
    assert aot["fallbacks"] == {}, "a kernel was called with an unrecorded signature: python -m renderer.aot record"
    assert aot["numba"] is False
    jitted = jit_probes()
    assert jitted["mode"] == "jit" and jitted["numba"] is True
    assert len(aot["digests"]) >= 6 * 6  # every seed scene in every mode of RECORD_MODES
    assert aot["digests"] == jitted["digests"]


def test_a_call_no_signature_matches_runs_on_the_jit():
    require_compiled_module()
    from renderer.integrator import scatter_add

    before = jit.fallbacks.get(scatter_add.key, 0)
    out = np.zeros((4, 3))
    # int32 indices: the compiled code takes int64 and would read them as garbage
    scatter_add(out, np.array([0, 1, 1, 3], np.int32), np.ones((4, 3)))
    assert out[:, 0].tolist() == [1.0, 2.0, 0.0, 1.0]
    assert jit.fallbacks[scatter_add.key] == before + 1
    scatter_add(out, np.array([2], np.int64), np.ones((1, 3)))  # a matching call stays compiled
    assert jit.fallbacks[scatter_add.key] == before + 1
    assert out[2].tolist() == [1.0, 1.0, 1.0]


Pair = namedtuple("Pair", "a b")


@pytest.fixture(scope="module")
def guard():
    a2 = ["array", "<f8", 2, "C", False]
    return jit.make_guard([a2, ["array", "<i8", 1, "C", True], "int64", "float64", "bool",
                           ["namedtuple", f"{__name__}:Pair", [a2, "uint64"]],
                           ["tuple", [["array", "|b1", 1, "C", False], "int32"]]])


def good_args():
    return [np.zeros((2, 3)), np.arange(3), 5, 0.5, True, Pair(np.ones((1, 1)), np.uint64(3)),
            (np.zeros(2, bool), np.int32(1))]


def test_guard_accepts_exact_arguments(guard):
    assert guard(tuple(good_args()))
    args = good_args()
    args[1] = np.arange(3)
    args[1].flags.writeable = False  # a read-only array where the signature is read-only
    args[2], args[3], args[4] = np.int64(5), np.float64(0.5), np.bool_(False)
    assert guard(tuple(args))


@pytest.mark.parametrize("index, bad", [
    (0, np.zeros((2, 3), np.float32)),          # dtype
    (0, np.zeros(6)),                            # dimensions
    (0, np.zeros((3, 4))[:, ::2]),               # not C-contiguous
    (0, np.zeros((2, 3)).T.copy(order="F")),     # Fortran order
    (1, np.arange(3, dtype=np.int32)),
    (0, np.zeros((2, 3), ">f8")),                # the dtype's byte order (equal kind and size, another dtype)
    (0, np.frombuffer(bytearray(49), np.float64, 6, 1).reshape(2, 3)),  # not aligned
    (1, np.zeros(3, ">i8")),
    (2, 5.0), (2, True), (2, np.int32(5)),       # int64 scalar
    (3, 1), (3, np.float32(0.5)),                # float64 scalar
    (4, 1),                                      # bool
    (5, (np.ones((1, 1)), np.uint64(3))),        # a plain tuple where a named tuple is expected
    (5, Pair(np.ones((1, 1)), 3)),               # a field of the wrong type
    (6, (np.zeros(2, bool),)),                   # tuple length
    (6, [np.zeros(2, bool), np.int32(1)]),       # a list is not a tuple
])
def test_guard_refuses_what_the_compiled_code_cannot_take(guard, index, bad):
    args = good_args()
    args[index] = bad
    assert not guard(tuple(args))


def test_guard_refuses_a_read_only_array_where_the_kernel_writes(guard):
    args = good_args()
    args[0].flags.writeable = False
    assert not guard(tuple(args))
    assert not guard(tuple(good_args()[:-1]))  # argument count


def test_the_signatures_file_covers_the_kernels_and_round_trips_through_numba_types():
    from renderer import aot

    table = json.loads(jit.SIGNATURES_FILE.read_text())["kernels"]
    assert "renderer.spawn:spawn_kernel" in table and "renderer.lights:light_samples" in table
    for name, entries in table.items():
        module, fn = name.split(":")
        kernel = getattr(__import__(module, fromlist=[fn]), fn)
        assert isinstance(kernel, jit.Kernel)
        for entry in entries:
            assert [aot.encode(aot.decode(a)) for a in entry["args"]] == entry["args"]
            assert aot.encode(aot.decode(entry["ret"])) == entry["ret"]


def _copy_of_the_renderer(tmp_path) -> tuple[Path, Path]:
    pkg = tmp_path / "renderer"
    shutil.copytree(ROOT / "renderer", pkg, ignore=shutil.ignore_patterns("_aot", "__pycache__"))
    return pkg, pkg / "kernel_signatures.json"


def _edit(path: Path, change) -> bytes:
    original = path.read_bytes()
    path.write_bytes(change(original))
    return original


@pytest.mark.parametrize("cached", [False, True], ids=["parsed", "from-the-digests-file"])
def test_build_key_follows_the_compiled_code_not_comments_or_the_python_around_it(tmp_path, cached):
    # renderer/buildkey.py: a comment or docstring edit keeps the compiled modules (renders stay off the JIT);
    # code the kernels are compiled from, their signatures, a module they import or the build changes the key
    from renderer import buildkey

    pkg, sigs = _copy_of_the_renderer(tmp_path)
    digests = tmp_path / "digests.json" if cached else None

    def key():
        return buildkey.build_key(pkg, sigs, digests)

    base = key()
    assert key() == base and len(base) == 16 and int(base, 16) >= 0  # 16 hex digits name the module file
    keeps = {
        "sampling_kernels.py": lambda b: b"# a comment before everything\n" + b.replace(b"\n\n\n", b"\n\n\n# here\n\n", 1),
        "textures/noise.py": lambda b: b.replace(b'"""', b'"""Reworded.  ', 1),  # the module docstring
        "integrator.py": lambda b: b + b"\n\n# trailing remark\n",
        "wavefront.py": lambda b: b.replace(b"import numpy as np\n", b"import numpy as np  # why\n", 1),  # at a line end
        "cli.py": lambda b: b + b"\n\nEXTRA_OPTION = 1\n",  # code, but never compiled into a kernel
        "render.py": lambda b: b + b"\n\ndef helper():\n    return 2\n",
    }
    for rel, change in keeps.items():
        original = _edit(pkg / rel, change)
        assert (pkg / rel).read_bytes() != original
        assert key() == base, rel
        (pkg / rel).write_bytes(original)
    changes = {
        "sampling_kernels.py": lambda b: b + b"\n\nEXTRA = 1\n",  # a kernel module
        "textures/noise.py": lambda b: b.replace(b"return ", b"return 0 + ", 1),
        "wavefront.py": lambda b: b.replace(b"MISS, SPHERE, PLANE, BOX, TRIANGLE = -1, 0, 1, 2, 3",
                                            b"MISS, SPHERE, PLANE, BOX, TRIANGLE = -1, 0, 1, 3, 2"),  # constants a kernel reads
        "jit.py": lambda b: b.replace(b'"x86-64-v2"', b'"x86-64-v3"', 1),  # the build's target CPU
        "kernel_signatures.json": lambda b: b.replace(b'"float64"', b'"float32"', 1),
    }
    for rel, change in changes.items():
        original = _edit(pkg / rel, change)
        assert (pkg / rel).read_bytes() != original, rel
        assert key() != base, rel
        (pkg / rel).write_bytes(original)
    assert key() == base
    if cached:  # unchanged files are not parsed again: a process start reads their digests
        def refuse(*args):
            raise AssertionError("parsed an unchanged file")

        import unittest.mock

        with unittest.mock.patch.object(buildkey, "code_digest", refuse):
            assert key() == base


def test_the_remembered_digests_give_the_key_of_parsing_every_source():
    # jit.build_key (which names the module build() writes and aot_module() loads) reads _aot/source_digests.json;
    # whatever that file holds from earlier edits, the key is the one parsing this tree's sources gives
    from renderer import buildkey

    assert jit.build_key() == buildkey.build_key(jit.PACKAGE_DIR, jit.SIGNATURES_FILE)


def test_a_cpu_without_the_modules_features_renders_on_the_jit(monkeypatch):
    # the module is compiled for renderer.jit.TARGET_CPUS (x86-64-v2 on x86-64): on an older CPU
    # it would die of an illegal instruction, so it is not loaded there, and the reason is given
    monkeypatch.setattr(jit, "target_cpu", lambda: ("x86-64-v2", ("popcnt", "sse4_1", "sse4_2")))
    old = "processor\t: 0\nflags\t\t: fpu sse sse2 ssse3 popcnt\nbogomips\t: 4000\n"
    assert jit.missing_cpu_features(old) == ["sse4_1", "sse4_2"]
    assert jit.missing_cpu_features(old.replace("popcnt", "popcnt sse4_1 sse4_2")) == []
    assert jit.missing_cpu_features("no flags line here") == []
    out = subprocess.run(
        [sys.executable, "-c",
         "from renderer import jit\n"
         "jit.missing_cpu_features = lambda: ['sse4_2']\n"
         "print(jit.mode(), '|', jit._AOT_STATE['why'])"],
        cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    mode, why = out.stdout.strip().split(" | ")
    assert mode == "jit"
    if (ROOT / "renderer" / "_aot").exists() and jit.aot_path().exists():
        assert why == "this CPU lacks sse4_2, which the compiled kernels use"


def test_the_compiled_module_is_built_for_this_machines_cpu_level():
    import platform

    name, flags = jit.target_cpu()
    if platform.machine() == "x86_64":
        assert name == "x86-64-v2" and "sse4_1" in flags
        assert jit.missing_cpu_features() == []  # the CI machines have it; otherwise nothing compiled runs
    else:
        assert name == "" and flags == ()


def test_kernels_run_without_reference_counting_unless_they_allocate():
    # renderer/jit.py "Reference counting": a kernel that only writes into its caller's arrays compiles with no
    # NRT incref / decref calls (they cost more than its loop did); one that allocates opts in, and compiles.
    from renderer import accel_kernels as AK
    from renderer import spawn

    assert AK.embree_hits.options["_nrt"] is False and spawn.spawn_kernel.options["_nrt"] is True
    from renderer.accel import MeshTable
    from renderer.wavefront import Hit

    n = 4
    hit = Hit(np.full(n, 1e300), np.zeros(n, np.int8), np.zeros(n, np.int64), np.zeros(n), np.zeros(n),
              np.zeros(n, np.int8))
    mesh = MeshTable(np.array([[0.0, 0, 2], [1, 0, 2], [0, 1, 2]]), np.array([[0, 1, 2]]), np.zeros(1))
    args = (np.array([0, -1, 0, -1], np.int32), np.full(n, 0.2, np.float32), np.full(n, 0.3, np.float32),
            np.zeros((n, 3)), np.tile([0.0, 0.0, 1.0], (n, 1)), mesh, hit)
    import numba

    # a fresh compile (numba cannot show the code of a cached one), with the kernel's own options
    dispatcher = numba.njit(**{**AK.embree_hits.options, "cache": False})(AK.embree_hits.dispatcher.py_func)
    dispatcher(*args)
    assert list(hit.kind) == [3, 0, 3, 0] and np.allclose(hit.t[[0, 2]], 2.0)
    llvm = "".join(dispatcher.inspect_llvm().values())
    assert "NRT_incref" not in llvm and "NRT_decref" not in llvm
