"""`tessera render --tev`: images streamed to a tev viewer, checked against a fake tev that parses the packets.

The fake server reads tev's IPC layout (renderer/tev.py's docstring; tev's src/Ipc.cpp) on its own: a uint32
length that counts itself, a type byte, NUL-terminated strings, one-byte booleans, int32 sizes, and float32
planes, one per channel.  Anything that does not parse is recorded and fails the test.
"""

import json
import socket
import struct
import subprocess
import sys
import threading

import numpy as np
import pytest

from renderer import imageio
from renderer.cli import main
from renderer.denoise import available
from renderer.tev import TevClient

from .helpers import scene_doc

WAIT = 120  # seconds: generous, for a loaded machine


class FakeTev:
    """A stand-in for tev: accepts connections on a free port and assembles the images the packets describe.

    `hang_up_after_create`: reset the connection (RST) once a create packet has been read.
    `stall`: an Event; reading waits for it to be set (a viewer that cannot keep up).
    """

    def __init__(self, hang_up_after_create=False, stall=None):
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.hang_up_after_create = hang_up_after_create
        self.stall = stall
        self.cond = threading.Condition()
        self.images = {}  # name -> {"size": (w, h), "channels": [...], "planes": {name: (h, w) float32}}
        self.packets = []  # (type, image name, rectangle or None), in the order received
        self.errors = []
        self.closed = 0  # connections that ended
        threading.Thread(target=self._serve, daemon=True).start()

    def wait(self, predicate, what):
        with self.cond:
            assert self.cond.wait_for(lambda: predicate(self), WAIT), f"the fake tev never saw {what}"

    def _serve(self):
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            threading.Thread(target=self._read, args=(conn,), daemon=True).start()

    def _read(self, conn):
        try:
            if self.stall is not None:
                self.stall.wait(WAIT)
            while True:
                head = self._exact(conn, 4, eof_ok=True)
                if head is None:
                    break
                (size,) = struct.unpack("<I", head)
                if size < 5:
                    raise ValueError(f"packet length {size}: shorter than its own header")
                kind = self._parse(self._exact(conn, size - 4))
                if kind == 4 and self.hang_up_after_create:
                    conn.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
                    break
        except Exception as exc:  # recorded: the test asserts there were none
            with self.cond:
                self.errors.append(repr(exc))
        finally:
            conn.close()
            with self.cond:
                self.closed += 1
                self.cond.notify_all()

    @staticmethod
    def _exact(conn, n, eof_ok=False):
        data = bytearray()
        while len(data) < n:
            chunk = conn.recv(min(n - len(data), 1 << 20))
            if not chunk:
                if eof_ok and not data:
                    return None
                raise ValueError(f"the connection ended inside a packet ({len(data)} of {n} bytes)")
            data += chunk
        return bytes(data)

    def _parse(self, body):
        pos = 0

        def take(fmt):
            nonlocal pos
            values = struct.unpack_from("<" + fmt, body, pos)
            pos += struct.calcsize("<" + fmt)
            return values

        def string():
            nonlocal pos
            end = body.index(b"\0", pos)
            text, pos = body[pos:end].decode("utf-8"), end + 1
            return text

        (kind,) = take("B")
        (grab,) = take("B")
        if grab not in (0, 1):
            raise ValueError(f"grabFocus byte {grab}")
        name = string()
        with self.cond:
            if kind == 4:  # create image
                width, height, n = take("iii")
                channels = [string() for _ in range(n)]
                if pos != len(body):
                    raise ValueError(f"create: {len(body) - pos} bytes after the channel names")
                self.images[name] = {"size": (width, height), "channels": channels,
                                     "planes": {c: np.full((height, width), np.nan, np.float32) for c in channels}}
                self.packets.append((kind, name, None))
            elif kind == 5:  # update image, a float32 plane per channel
                (n,) = take("i")
                channels = [string() for _ in range(n)]
                x, y, w, h = take("iiii")
                if len(body) - pos != n * w * h * 4:
                    raise ValueError(f"update: {len(body) - pos} bytes of pixels for {n} channels of {w}x{h}")
                image = self.images[name]
                width, height = image["size"]
                inside = 0 <= x and 0 <= y and x + w <= width and y + h <= height
                if not inside or not set(channels) <= set(image["planes"]):
                    raise ValueError(f"update {channels} at {x},{y} {w}x{h}: outside {name}")
                data = np.frombuffer(body, "<f4", offset=pos).reshape(n, h, w)
                for c, plane in zip(channels, data):
                    image["planes"][c][y:y + h, x:x + w] = plane
                self.packets.append((kind, name, (x, y, w, h)))
            else:
                raise ValueError(f"packet type {kind}")
            self.cond.notify_all()
        return kind


def tessera(*args):
    return subprocess.run([sys.executable, "-m", "service.cli", *args], capture_output=True, text=True, timeout=300)


def same_bits(a, b):
    return a.shape == b.shape and np.array_equal(np.asarray(a, np.float32).view(np.uint32),
                                                 np.asarray(b, np.float32).view(np.uint32))


def test_tiles_stream_to_tev_and_add_up_to_the_written_images(tmp_path):
    # Two scenes in one call, 2 workers: an adaptive one and a progressive one (which has an error channel).
    (tmp_path / "ball.json").write_text(json.dumps(scene_doc(image={"width": 72, "height": 40},
                                                             sampling={"mode": "adaptive"})))
    (tmp_path / "soft.json").write_text(json.dumps(scene_doc(image={"width": 40, "height": 30},
                                                             sampling={"mode": "progressive", "seed": 3})))
    tev = FakeTev()
    r = tessera("render", str(tmp_path / "ball.json"), str(tmp_path / "soft.json"), "-o", str(tmp_path / "{stem}.exr"),
                "--heatmap", str(tmp_path / "{stem}-ss.exr"), "--tile-size", "16", "--workers", "2",
                "--tev", f"127.0.0.1:{tev.port}")
    assert r.returncode == 0, r.stderr
    assert r.stderr == ""
    tev.wait(lambda t: t.closed == 1, "the connection end")
    assert tev.errors == []
    assert set(tev.images) == {"ball", "soft"}  # one image per scene, named by the file's stem
    for name, extra in (("ball", []), ("soft", ["error"])):
        assert_shows(tev, name, tmp_path / f"{name}.exr", ["R", "G", "B", "samples"] + extra)
        kinds = [p for p in tev.packets if p[1] == name]
        assert kinds[0][0] == 4 and all(k == 5 for k, _, _ in kinds[1:])  # created first, then updated
        w, h = tev.images[name]["size"]
        assert len(kinds) - 1 == -(-w // 16) * -(-h // 16)  # a packet per tile
        heat, heat_names = imageio.read_exr_channels(tmp_path / f"{name}-ss.exr")
        assert same_bits(tev.images[name]["planes"]["samples"], heat[..., heat_names.index("samples")])
        assert tev.images[name]["planes"]["samples"].min() >= 1


def assert_shows(tev, name, exr_path, channels):
    # The image `name` the fake tev assembled has `channels`, each the same bits as the EXR's channel.
    image = tev.images[name]
    exr, names = imageio.read_exr_channels(exr_path)
    assert image["channels"] == channels
    assert image["size"] == (exr.shape[1], exr.shape[0])
    for c in channels:
        assert same_bits(image["planes"][c], exr[..., names.index(c)]), c


@pytest.mark.skipif(not available(), reason="pyoidn is not installed")
def test_with_denoise_the_viewer_ends_on_the_denoised_image(tmp_path):
    # (a denoised adaptive render carries its error estimate, the one the blend weighs its pixels by)
    (tmp_path / "ball.json").write_text(json.dumps(scene_doc(sampling={"mode": "adaptive"})))
    tev = FakeTev()
    r = tessera("render", str(tmp_path / "ball.json"), "-o", str(tmp_path / "ball.exr"), "--denoise", "--workers", "1",
                "--tev", str(tev.port))
    assert r.returncode == 0, r.stderr
    tev.wait(lambda t: t.closed == 1, "the connection end")
    assert tev.errors == []
    assert_shows(tev, "ball", tmp_path / "ball.exr", ["R", "G", "B", "samples", "error"])  # the EXR's RGB: denoised
    exr, names = imageio.read_exr_channels(tmp_path / "ball.exr")
    assert not same_bits(exr[..., names.index("raw.R")], exr[..., names.index("R")])


def test_a_refused_connection_is_one_warning_and_the_render_is_written(tmp_path):
    (tmp_path / "s.json").write_text(json.dumps(scene_doc()))
    with socket.create_server(("127.0.0.1", 0)) as s:  # a port nothing listens on once it is closed
        port = s.getsockname()[1]
    r = tessera("render", str(tmp_path / "s.json"), "-o", str(tmp_path / "s.png"), "--workers", "1",
                "--tev", f"127.0.0.1:{port}")
    assert r.returncode == 0, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and f"127.0.0.1:{port}" in lines[0] and "warning" in lines[0], r.stderr
    assert imageio.read_image(tmp_path / "s.png").shape == (24, 32, 3)


def test_a_viewer_that_goes_away_mid_render_is_one_warning():
    tev = FakeTev(hang_up_after_create=True)
    warnings = []
    warned = threading.Event()
    client = TevClient("127.0.0.1", tev.port, warn=lambda line: (warnings.append(line), warned.set()))
    client.create_image("img", 8, 8, ["R"])
    tev.wait(lambda t: t.closed == 1, "the hang-up")
    tile = {"R": np.ones((8, 8), np.float32)}
    for _ in range(WAIT * 10):  # the first send after a reset may still succeed; the next ones fail
        client.update_image("img", 0, 0, tile)
        if warned.wait(0.1):
            break
    client.update_image("img", 0, 0, tile)  # after the warning: dropped, no second one
    client.close()
    assert len(warnings) == 1 and f"127.0.0.1:{tev.port}" in warnings[0], warnings
    assert client.failed and tev.errors == []


def test_a_slow_viewer_gets_coalesced_updates_and_never_holds_up_the_caller():
    stall = threading.Event()
    tev = FakeTev(stall=stall)
    warnings = []
    client = TevClient("127.0.0.1", tev.port, warn=warnings.append)
    size = 2048  # 16 MiB a plane: far more than the socket buffers take while the viewer does not read
    client.create_image("img", size, size, ["R"])

    def send_all():
        for i in range(20):
            client.update_image("img", 0, 0, {"R": np.full((size, size), i, np.float32)})

    sender = threading.Thread(target=send_all)
    sender.start()
    sender.join(WAIT)
    assert not sender.is_alive()  # queued while the viewer reads nothing
    stall.set()
    client.close()
    tev.wait(lambda t: t.closed == 1, "the connection end")
    assert tev.errors == [] and warnings == []
    bands = -(-size * size // TevClient.MAX_PACKET_PIXELS)
    updates = sum(1 for k, _, _ in tev.packets if k == 5)
    assert updates % bands == 0 and updates < 20 * bands  # whole updates, fewer than were asked for
    assert (tev.images["img"]["planes"]["R"] == 19).all()  # the last one wins


@pytest.mark.parametrize("value, words", [
    ("abc", "not an address"),
    ("localhost:99999", "from 1 to 65535"),
    ("localhost:", "no port"),
    (":14158", "no host"),
    ("::1:14158", "brackets"),
])
def test_a_bad_tev_address_is_one_line_and_exit_2(tmp_path, capsys, value, words):
    (tmp_path / "s.json").write_text(json.dumps(scene_doc()))
    out = tmp_path / "s.png"
    assert main(["render", str(tmp_path / "s.json"), "-o", str(out), "--tev", value]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"tessera: --tev {value}: ") and words in err[0], err
    assert not out.exists()


def test_a_scene_file_taken_for_the_address_says_where_a_bare_tev_goes(tmp_path, capsys):
    for name in ("a", "b"):
        (tmp_path / f"{name}.json").write_text(json.dumps(scene_doc()))
    assert main(["render", "--tev", str(tmp_path / "a.json"), str(tmp_path / "b.json")]) == 2
    assert "a bare --tev goes after the scene files" in capsys.readouterr().err


def test_address_forms():
    assert TevClient.parse_address(None) == ("127.0.0.1", 14158)  # a bare --tev
    assert TevClient.parse_address("") == ("127.0.0.1", 14158)
    assert TevClient.parse_address("9000") == ("127.0.0.1", 9000)
    assert TevClient.parse_address("render-box:9000") == ("render-box", 9000)
    assert TevClient.parse_address("[::1]:9000") == ("::1", 9000)
