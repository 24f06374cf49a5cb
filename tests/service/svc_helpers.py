"""Helpers for the service tests (real server processes, tiny scenes)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
import os
import signal
import socket
import subprocess
import time

import httpx

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def tiny_scene(width: int = 48, height: int = 32, **over) -> dict:
    """The classic example at a tiny size (fast, but every code path of the renderer), sampled with the
    quadrant scheme: a job of tiles, each rendered once (a progressive scene is a job of passes)."""
    scene = json.loads((ROOT / "scenes" / "classic.json").read_text())
    scene["image"] = {"width": width, "height": height}
    scene["sampling"] = {"mode": "adaptive", "max_depth": 2, "seed": 7}
    scene.update(over)
    return scene


def soft_shadow_scene(width: int = 48, height: int = 32) -> dict:
    """A red sphere on a grey floor under an area light, 2 samples per pixel: visibly noisy (so denoising
    changes it) and smooth when converged; the AOV and denoise tests' scene."""
    return {
        "image": {"width": width, "height": height},
        "camera": {"position": [0, 1.5, 5], "look_at": [0, 0.5, 0], "fov": 45},
        "ambient": [0.05, 0.05, 0.05],
        "sampling": {"mode": "uniform", "spp": 2, "seed": 1},
        "materials": {"floor": {"diffuse": [0.7, 0.7, 0.7]}, "red": {"diffuse": [0.8, 0.1, 0.1]}},
        "lights": [{"type": "area", "shape": {"type": "sphere", "center": [1, 3, 1], "radius": 1.0},
                    "color": [1, 1, 1], "samples": 1}],
        "objects": [{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"},
                    {"type": "sphere", "center": [0, 0.6, 0], "radius": 0.6, "material": "red"}],
    }


class ServerProc:
    """A real `tessera serve` process group (API + supervised workers) on a random port."""

    def __init__(self, data_dir: Path, workers: int = 2, env: dict | None = None):
        self.data_dir = Path(data_dir)
        self.workers = workers
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.env = dict(os.environ)
        self.env.update({"TESSERA_LEASE_SECONDS": "4", "TESSERA_HEARTBEAT_SECONDS": "0.5",
                         "PYTHONPATH": str(ROOT), "NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"})
        self.env.update(env or {})
        self.proc: subprocess.Popen | None = None
        self.log = self.data_dir / "server.log"

    def start(self, timeout: float = 120) -> "ServerProc":
        self.data_dir.mkdir(parents=True, exist_ok=True)
        logf = open(self.log, "ab")
        self.proc = subprocess.Popen(
            [PY, "-m", "service.cli", "serve", "--host", "127.0.0.1", "--port", str(self.port),
             "--workers", str(self.workers), "--data", str(self.data_dir)],
            env=self.env, cwd=str(ROOT), stdout=logf, stderr=subprocess.STDOUT, start_new_session=True)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited: {self.log.read_text()[-3000:]}")
            try:
                r = httpx.get(self.url + "/healthz", timeout=1)
                if r.status_code == 200 or (r.status_code == 503 and r.json().get("status") == "degraded"):
                    break
            except httpx.HTTPError:
                pass
            time.sleep(0.02)  # (a refused connection costs nothing: ask often, to start the test when it listens)
        else:
            raise RuntimeError("server did not come up")
        if self.workers:
            self.wait_workers(self.workers)
        return self

    def worker_pids(self) -> list[int]:
        pids = []
        for d in os.listdir("/proc"):
            if d.isdigit():
                try:
                    stat = open(f"/proc/{d}/stat").read()
                except OSError:
                    continue
                ppid = int(stat.rsplit(")", 1)[1].split()[1])
                if ppid == self.proc.pid:
                    pids.append(int(d))
        return pids

    def wait_workers(self, n: int, timeout: float = 60) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if len(self.worker_pids()) >= n:
                return
            time.sleep(0.05)
        raise RuntimeError("workers did not start")

    def kill_all(self) -> None:
        """SIGKILL the whole process group (API and workers), like a power cut."""
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.proc.wait(10)

    def stop(self) -> int | None:
        if self.proc is None or self.proc.poll() is not None:
            return self.proc.returncode if self.proc else None
        self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(20)
        except subprocess.TimeoutExpired:
            self.kill_all()
            return None
        finally:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)  # stragglers, if any
            except (ProcessLookupError, PermissionError):
                pass

    def client(self, **kw) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=30, **kw)

    def wait_job(self, job_id: str, timeout: float = 90, until=("done", "failed", "cancelled")) -> dict:
        deadline = time.monotonic() + timeout
        with self.client() as c:
            while time.monotonic() < deadline:
                job = c.get(f"/v1/jobs/{job_id}").json()
                if job["status"] in until:
                    return job
                time.sleep(0.05)
        raise TimeoutError(f"job {job_id}: {job}\n{self.log.read_text()[-3000:]}")

    def wait_tiles(self, job_id: str, n: int, timeout: float = 60) -> dict:
        deadline = time.monotonic() + timeout
        with self.client() as c:
            while time.monotonic() < deadline:
                job = c.get(f"/v1/jobs/{job_id}").json()
                if job["progress"]["tiles_done"] >= n or job["status"] in ("done", "failed", "cancelled"):
                    return job
                time.sleep(0.02)
        raise TimeoutError(f"job {job_id} did not reach {n} tiles")


def cpu_seconds(pid: int) -> float:
    """CPU time (user + system) process `pid` has used so far."""
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def wait_busy(pid: int, seconds: float, timeout: float = 120) -> None:
    """Wait until process `pid` has used `seconds` more CPU time than now: it is working, however loaded
    this machine is (a wall-clock sleep could end before the work began, or after it ended)."""
    start = cpu_seconds(pid)
    deadline = time.monotonic() + timeout
    while cpu_seconds(pid) - start < seconds:
        if time.monotonic() > deadline:
            raise TimeoutError(f"process {pid} used {cpu_seconds(pid) - start:.2f} s of CPU in {timeout} s")
        time.sleep(0.02)


def sse_read(url: str, last_id: int | None = None, stop_after_tiles: int | None = None, timeout: float = 90):
    """(id, kind, data) of an SSE stream until `final` (or until `stop_after_tiles` tile events)."""
    out, tiles = [], 0
    headers = {"Last-Event-ID": str(last_id)} if last_id is not None else {}
    with httpx.stream("GET", url, headers=headers, timeout=timeout) as r:
        assert r.status_code == 200
        ident, kind, data = None, None, []
        for line in r.iter_lines():
            if line.startswith("id:"):
                ident = int(line[3:])
            elif line.startswith("event:"):
                kind = line[6:].strip()
            elif line.startswith("data:"):
                data.append(line[5:].strip())
            elif line == "" and data:
                out.append((ident, kind, json.loads("".join(data))))
                tiles += kind == "tile"
                if kind == "final" or (stop_after_tiles and tiles >= stop_after_tiles):
                    return out
                ident, kind, data = None, None, []
    return out
