"""The fault table: each fault during a job on real `tessera serve` processes (the real renderer), and whether the job
still ends `done` with image.png and image.exr bit-identical (sha256) to the same job on an undisturbed service.

    .venv/bin/python -m bench faults              # the suite: writes its section of bench/RESULTS.md
    .venv/bin/python -m bench.faults [--quick] [--only NAME ...]   # prints the table only

Faults (each on a new service with its own data directory, default settings: 15 s leases, 2 s heartbeats):

* ``sigkill-worker``: SIGKILL of a worker while it renders (a tile done, the worker busy);
* ``sigkill-server``: SIGKILL of the whole process group (API and workers) mid-job, then a restart on the same data
  directory;
* ``sigterm-x3``: three graceful stops (SIGTERM to the server) while a tile renders, each followed by a restart;
* ``redis-one-tile`` / ``redis-multi-tile``: a private ``redis-server --appendonly yes`` (on a free port, never the
  machine's shared one) SIGKILLed three times for 20 s (longer than the lease) while the job runs; the job must not
  fail as a poison tile, and every tile's attempts stay 1;
* ``disk-full``: the data directory on a small tmpfs (else a loop-mounted ext4 image), filled while the job runs:
  ``POST /v1/jobs`` and ``POST /v1/assets`` must answer 507 saying the disk is full, the log must have no traceback
  and say "cannot lease" at most a few times, and once the filler is removed the job finishes;
* ``db-corruption``: 64 KiB of random bytes written into the middle of a stopped server's tessera.db: /healthz must
  report the damage and every job's event stream end with its final or an error event, never a cut or a hang.

The undisturbed references are rendered first, all at once, on one SQLite service with two workers.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

from bench import procs

ROOT = Path(__file__).resolve().parents[1]
OUTAGE_SECONDS = 20.0  # longer than the default 15 s lease
TERMINAL = ("done", "failed", "cancelled")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def scene(width: int, height: int, spp: int, seed: int) -> dict:
    doc = json.loads((ROOT / "scenes" / "classic.json").read_text())
    doc["image"] = {"width": width, "height": height}
    doc["sampling"] = {"mode": "uniform", "spp": spp, "seed": seed}
    return doc


class Server:
    """A real `tessera serve` (API and supervised workers) on a free port; restartable on the same data directory."""

    def __init__(self, data: Path, workers: int = 2, broker: str | None = None, env: dict | None = None):
        self.data = Path(data)
        self.workers = workers
        self.broker = broker
        self.env = {k: v for k, v in os.environ.items() if not k.startswith("TESSERA_")}
        self.env.update({"PYTHONPATH": str(ROOT), "NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1",
                         "NUMBA_CACHE_DIR": str(ROOT / ".cache" / "numba"), **(env or {})})
        self.log = self.data.parent / f"{self.data.name}.log"
        self.proc: subprocess.Popen | None = None
        self.url = ""

    def start(self, timeout: float = 180) -> "Server":
        self.data.mkdir(parents=True, exist_ok=True)
        port = _free_port()
        self.url = f"http://127.0.0.1:{port}"
        cmd = [sys.executable, "-m", "service.cli", "serve", "--port", str(port), "--workers", str(self.workers),
               "--data", str(self.data)] + (["--broker", self.broker] if self.broker else [])
        with open(self.log, "ab") as logf:
            self.proc = subprocess.Popen(cmd, cwd=str(ROOT), env=self.env, stdout=logf, stderr=subprocess.STDOUT,
                                         start_new_session=True)
        deadline = time.monotonic() + timeout
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(f"tessera serve exited {self.proc.returncode}: {self.log_text()[-1500:]}")
            try:
                if httpx.get(self.url + "/healthz", timeout=2).status_code in (200, 503):
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("tessera serve did not come up")
            time.sleep(0.1)
        while len(self.worker_pids()) < self.workers:
            if time.monotonic() > deadline:
                raise RuntimeError("the workers did not start")
            time.sleep(0.05)
        return self

    def log_text(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""

    def worker_pids(self) -> list[int]:
        return [] if self.proc is None else procs.children(self.proc.pid)

    def sigterm(self, timeout: float = 60) -> int | None:
        """A graceful stop: SIGTERM to the server; its exit status (None if it had to be killed)."""
        self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.sigkill()
            return None

    def sigkill(self) -> None:
        """SIGKILL the whole process group (API and workers), like a power cut."""
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.proc.wait(30)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.sigterm(30)
        if self.proc is not None:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)  # stragglers, if any
            except (ProcessLookupError, PermissionError):
                pass

    # ---------------------------------------------------------------- the API, patient with a store that is down

    def get(self, path: str, **kw) -> httpx.Response | None:
        try:
            return httpx.get(self.url + path, timeout=30, **kw)
        except httpx.HTTPError:
            return None

    def submit(self, job: dict) -> str:
        r = httpx.post(self.url + "/v1/jobs", json=job, timeout=60)
        r.raise_for_status()
        return r.json()["id"]

    def job(self, jid: str) -> dict | None:
        r = self.get(f"/v1/jobs/{jid}")
        return r.json() if r is not None and r.status_code == 200 else None

    def tiles(self, jid: str, state: str | None = None) -> list[dict] | None:
        r = self.get(f"/v1/jobs/{jid}/tiles", params={"state": state} if state else None)
        return r.json() if r is not None and r.status_code == 200 else None

    def wait(self, jid: str, timeout: float = 900) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            job = self.job(jid)
            if job is not None and job["status"] in TERMINAL:
                return job
            time.sleep(0.1)
        raise TimeoutError(f"job {jid} did not end in {timeout:.0f} s: {self.job(jid)}")

    def wait_until(self, pred, what: str, timeout: float = 300) -> None:
        deadline = time.monotonic() + timeout
        while not pred():
            if time.monotonic() > deadline:
                raise TimeoutError(f"waited {timeout:.0f} s for {what}")
            time.sleep(0.02)

    def wait_rendering(self, jid: str, cpu: float = 0.5, tiles_done: int = 0, timeout: float = 300) -> int:
        """Wait until `tiles_done` tiles are done and a tile of `jid` is leased to a worker that has since used
        `cpu` more seconds of CPU (it is inside the render, whatever the machine's load); return that worker's pid."""
        def ready():
            job = self.job(jid)
            return job is not None and (job["progress"]["tiles_done"] >= tiles_done or job["status"] in TERMINAL) \
                and bool(self.tiles(jid, "leased") or job["status"] in TERMINAL)

        self.wait_until(ready, f"a leased tile of {jid}", timeout)
        start = {p: procs.cpu_seconds(p) for p in self.worker_pids()}
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for p, c in start.items():
                if procs.cpu_seconds(p) - c >= cpu:
                    return p
            time.sleep(0.02)
        raise TimeoutError("no worker got busy")

    def digests(self, jid: str) -> dict[str, str]:
        out = {}
        for fmt in ("png", "exr"):
            r = httpx.get(f"{self.url}/v1/jobs/{jid}/image.{fmt}", timeout=120)
            r.raise_for_status()
            out[fmt] = hashlib.sha256(r.content).hexdigest()
        return out


class Redis:
    """A private `redis-server --appendonly yes` on a free port in its own directory (never the shared one)."""

    def __init__(self, directory: Path):
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.port = _free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.proc: subprocess.Popen | None = None

    def start(self) -> "Redis":
        self.proc = subprocess.Popen(
            ["redis-server", "--bind", "127.0.0.1", "--port", str(self.port), "--dir", str(self.dir),
             "--appendonly", "yes", "--save", "", "--daemonize", "no", "--logfile", str(self.dir / "redis.log")],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            try:
                with socket.create_connection(("127.0.0.1", self.port), 0.2) as s:
                    s.sendall(b"PING\r\n")
                    if s.recv(16).startswith(b"+PONG"):
                        return self
            except OSError:
                pass
            time.sleep(0.05)
        raise RuntimeError("redis-server did not come up")

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.kill()


# ------------------------------------------------------------------------------------------------------ the cases


class Case:
    def __init__(self, name: str, fault: str, job: dict | None):
        self.name, self.fault, self.job = name, fault, job
        self.outcome = ""
        self.identical = "n/a"
        self.seconds = float("nan")
        self.ok = False


def _attempts(srv: Server, jid: str) -> list[int]:
    return [t["attempts"] for t in srv.tiles(jid) or []]


def _finish(case: Case, srv: Server, jid: str, ref: dict[str, str], t0: float, extra: str = "") -> None:
    job = srv.wait(jid)
    case.seconds = time.monotonic() - t0
    attempts = _attempts(srv, jid)
    if job["status"] != "done":
        case.outcome = f"**{job['status']}**: {job.get('error')}"
        case.identical = "no"
        return
    got = srv.digests(jid)
    same = got == ref
    case.identical = "yes" if same else f"**no** ({', '.join(k for k in got if got[k] != ref.get(k))} differ)"
    spread = sorted(set(attempts))
    case.outcome = (f"done; {len(attempts)} tile{'s' if len(attempts) != 1 else ''}, attempts {'/'.join(map(str, spread))}" + (f"; {extra}" if extra
                                                                                              else ""))
    case.ok = same


def case_sigkill_worker(case: Case, tmp: Path, ref: dict) -> None:
    srv = Server(tmp / "sigkill-worker").start()
    try:
        t0 = time.monotonic()
        jid = srv.submit(case.job)
        victim = srv.wait_rendering(jid, cpu=0.5, tiles_done=1)
        os.kill(victim, signal.SIGKILL)
        srv.wait_until(lambda: victim not in srv.worker_pids() and len(srv.worker_pids()) == 2, "a new worker", 120)
        _finish(case, srv, jid, ref, t0, f"worker {victim} killed while rendering, replaced")
    finally:
        srv.stop()


def case_sigkill_server(case: Case, tmp: Path, ref: dict) -> None:
    srv = Server(tmp / "sigkill-server").start()
    try:
        t0 = time.monotonic()
        jid = srv.submit(case.job)
        srv.wait_rendering(jid, cpu=0.5, tiles_done=2)
        before = {t["index"]: t["attempts"] for t in srv.tiles(jid, "done") or []}
        srv.sigkill()
        srv.start()
        _finish(case, srv, jid, ref, t0)
        after = {t["index"]: t["attempts"] for t in srv.tiles(jid) or []}
        again = [i for i, a in before.items() if after.get(i) != a]
        case.outcome += f"; {len(before)} tiles done before the kill, {len(again)} of them rendered again"
        case.ok = case.ok and not again
    finally:
        srv.stop()


def case_sigterm_x3(case: Case, tmp: Path, ref: dict) -> None:
    srv = Server(tmp / "sigterm").start()
    try:
        t0 = time.monotonic()
        jid = srv.submit(case.job)
        codes = []
        for i in range(3):
            srv.wait_rendering(jid, cpu=0.3)
            if (srv.job(jid) or {}).get("status") in TERMINAL:
                break
            codes.append(srv.sigterm())
            srv.start()
        _finish(case, srv, jid, ref, t0, f"{len(codes)} stops mid-tile, exit codes {codes}")
        errors = [t for t in srv.tiles(jid) or [] if t["attempts"] != 1]
        case.ok = case.ok and len(codes) == 3 and codes == [0, 0, 0] and not errors
    finally:
        srv.stop()


def case_redis(case: Case, tmp: Path, ref: dict) -> None:
    redis = Redis(tmp / f"{case.name}-redis").start()
    srv = Server(tmp / case.name, broker=redis.url)
    try:
        srv.start()
        t0 = time.monotonic()
        jid = srv.submit(case.job)
        srv.wait_rendering(jid, cpu=0.5)
        outages = 0
        for _ in range(3):
            job = srv.job(jid)
            if job is None or job["status"] in TERMINAL:
                break
            redis.kill()
            time.sleep(OUTAGE_SECONDS)
            redis.start()
            outages += 1
            # up again until the service answers (the holder's next heartbeat goes through meanwhile)
            srv.wait_until(lambda: srv.job(jid) is not None, "the API to reach Redis again", 120)
            time.sleep(2.5)  # a heartbeat interval and a little: the holder's lease is renewed before the next kill
        _finish(case, srv, jid, ref, t0, f"{outages} of 3 outages of {OUTAGE_SECONDS:.0f} s while the job ran")
        case.ok = case.ok and outages == 3 and set(_attempts(srv, jid)) == {1}
    finally:
        srv.stop()
        redis.stop()


def _small_disk(mnt: Path, mib: int) -> tuple[str | None, list[list[str]]]:
    """Mount a small filesystem at `mnt`: a tmpfs, else a loop-mounted ext4 image; (how, the unmount commands) or
    (None, [why not])."""
    mnt.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={mib}m", "tmpfs", str(mnt)], capture_output=True,
                       text=True)
    if r.returncode == 0:
        return f"a {mib} MiB tmpfs", [["umount", "-l", str(mnt)]]
    why = [f"tmpfs: {r.stderr.strip()}"]
    img = mnt.parent / "disk.img"
    with open(img, "wb") as f:
        f.truncate(mib << 20)
    mk = subprocess.run(["mkfs.ext4", "-q", "-F", str(img)], capture_output=True, text=True)
    r = subprocess.run(["mount", "-o", "loop", str(img), str(mnt)], capture_output=True, text=True) \
        if mk.returncode == 0 else mk
    if r.returncode == 0:
        return f"a {mib} MiB loop-mounted ext4 image", [["umount", "-l", str(mnt)]]
    why.append(f"loop ext4: {r.stderr.strip()}")
    return None, why


def _fill(path: Path) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    try:
        for size in (1 << 20, 1 << 12, 1):
            try:
                while True:
                    os.write(fd, b"\0" * size)
            except OSError:
                pass
    finally:
        os.close(fd)


def case_disk_full(case: Case, tmp: Path, ref: dict) -> None:
    mnt = tmp / "disk"
    how, undo = _small_disk(mnt, 48)
    if how is None:
        case.outcome = "not run: no small filesystem could be mounted (" + "; ".join(undo) + ")"
        return
    srv = Server(mnt / "data")
    srv.log = tmp / "disk-full.log"  # the log off the full disk: it is what is read for tracebacks
    try:
        srv.start()
        t0 = time.monotonic()
        jid = srv.submit(case.job)
        srv.wait_rendering(jid, cpu=0.3, tiles_done=1)
        mark = len(srv.log_text())
        filler = mnt / "filler"
        _fill(filler)
        r = httpx.post(srv.url + "/v1/jobs", json=case.job, timeout=60)
        a = httpx.post(srv.url + "/v1/assets", content=b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n" * 20000, timeout=60)
        problems = []
        for what, resp in (("POST /v1/jobs", r), ("POST /v1/assets", a)):
            detail = resp.json().get("detail", "") if resp.headers.get("content-type", "").startswith(
                "application/json") else resp.text
            if resp.status_code != 507 or "full" not in str(detail):
                problems.append(f"{what}: {resp.status_code} {str(detail)[:120]}")
        said = str(r.json().get("detail")).replace(str(mnt), "<data>")[:90] if r.status_code == 507 else ""
        first = f"{r.status_code} and {a.status_code}" + (f' ("{said}...")' if said else "")
        full_since = time.monotonic()
        while time.monotonic() - full_since < 10:  # ten seconds of a full disk: the loops must not log each time
            time.sleep(0.5)
        health = srv.get("/healthz")
        degraded = health is not None and health.json().get("status") == "degraded"
        status_full = (srv.job(jid) or {}).get("status")
        log = srv.log_text()[mark:]
        tracebacks = log.count("Traceback")
        lease_lines = log.count("cannot lease")
        filler.unlink()
        _finish(case, srv, jid, ref, t0, f"{how}; POST /v1/jobs and /v1/assets: {first}; job {status_full} while full; /healthz "
                f"{'degraded' if degraded else 'NOT degraded'}; {tracebacks} tracebacks and {lease_lines} "
                f"'cannot lease' lines in 10 s full")
        if problems:
            case.outcome += "; **" + "; ".join(problems) + "**"
        case.ok = case.ok and not problems and degraded and tracebacks == 0 and lease_lines <= 3
    finally:
        srv.stop()
        for cmd in undo:
            subprocess.run(cmd, capture_output=True)


def _sse_ending(url: str, details: set) -> str:
    """How an event stream ended: its last event's kind, "cut" (the connection broke), "hang" (no end after 40 s of
    silence) or the status of an answer given before any stream (its detail added to `details`)."""
    last = None
    try:
        with httpx.stream("GET", url, timeout=httpx.Timeout(30, read=40)) as s:
            if s.status_code != 200:
                s.read()
                try:
                    details.add(str(s.json().get("detail"))[:160])
                except ValueError:
                    details.add(s.text[:100])
                return f"a {s.status_code} answer"
            for line in s.iter_lines():
                if line.startswith("event:"):
                    last = line.split(":", 1)[1].strip()
    except httpx.ReadTimeout:
        return "hang"
    except httpx.HTTPError:
        return "cut"
    return f"{last} event"


def case_db_corruption(case: Case, tmp: Path, ref: dict) -> None:
    data = tmp / "corrupt"
    srv = Server(data).start()
    try:
        t0 = time.monotonic()
        small = {"scene": scene(64, 64, 1, 5), "tile_size": 8}
        ids = []
        while True:  # enough jobs for a store of more than 4 x 64 KiB
            ids += [srv.submit(small) for _ in range(6)]
            for jid in ids:
                srv.wait(jid)
            size = sum(p.stat().st_size for p in data.glob("tessera.db*"))
            if size > 8 * 65536 or len(ids) >= 60:
                break
        srv.sigterm()
        db = data / "tessera.db"
        size = db.stat().st_size
        with open(db, "r+b") as f:  # 64 KiB of noise in the middle of the file (a bad sector, a torn copy)
            f.seek(size // 2)
            f.write(random.Random(4).randbytes(65536))
        mark = len(srv.log_text())
        srv.start()
        health = srv.get("/healthz")
        h = health.json() if health is not None else {}
        reported = h.get("status") == "degraded" and any("damaged" in p for p in h.get("problems", []))
        details: set = set()
        endings = [_sse_ending(f"{srv.url}/v1/jobs/{jid}/events", details) for jid in ids]
        case.seconds = time.monotonic() - t0
        counts = {k: endings.count(k) for k in sorted(set(endings))}
        logged = "damaged" in srv.log_text()[mark:]
        case.outcome = (f"{len(ids)} jobs, db {size // 1024} KiB; /healthz {h.get('status')}"
                        f"{' reporting the damage' if reported else ' **without the damage**'}"
                        f"{', logged at start-up' if logged else ''}; streams ended: "
                        + ", ".join(f"{k} {v}" for k, v in counts.items())
                        + (f" (said: {'; '.join(sorted(details)).replace(str(data), '<data>')[:240]})" if details else ""))
        case.ok = reported and not any(e in ("cut", "hang") or e.startswith("a 5") and e != "a 503 answer"
                                         for e in endings)
    finally:
        srv.stop()


CASES = {
    "sigkill-worker": ("SIGKILL of a worker mid-job", "multi", case_sigkill_worker),
    "sigkill-server": ("SIGKILL of the server (API and workers) mid-job, restart on the same data", "multi",
                       case_sigkill_server),
    "sigterm-x3": ("three SIGTERMs of the server mid-tile, each followed by a restart", "multi", case_sigterm_x3),
    "redis-one-tile": ("Redis SIGKILLed 3 x 20 s (AOF) during a one-tile job", "one-tile-long", case_redis),
    "redis-multi-tile": ("Redis SIGKILLed 3 x 20 s (AOF) during a 12-tile job", "multi-long", case_redis),
    "disk-full": ("disk full mid-job, then space freed", "multi", case_disk_full),
    "db-corruption": ("64 KiB of random bytes mid-file in a stopped server's tessera.db", None, case_db_corruption),
}


def jobs(quick: bool) -> dict[str, dict]:
    k = 2 if quick else 1
    return {
        # 128x96, 12 tiles of 32x32: a few seconds of two workers' time
        "multi": {"scene": scene(128, 96, 1024 // k, 11), "tile_size": 32},
        # one tile that renders longer than three outages and the time between them take
        # (1024 spp is the most a scene may ask: the longer jobs have more pixels)
        "one-tile-long": {"scene": scene(384, 288, 1024 // k, 12), "tile_size": 384},
        "multi-long": {"scene": scene(256, 192, 1024 // k, 13), "tile_size": 64},
    }


LONG = ("one-tile-long", "multi-long")
MIN_LONG_SECONDS = 100.0  # three 20 s outages and the time between them, with room: the Redis jobs must outlast them


def _grown(job: dict, factor: float) -> dict:
    """`job` with `factor` times the pixels (4:3, its tile count kept)."""
    doc = json.loads(json.dumps(job))
    im, tiles_x = doc["scene"]["image"], max(1, doc["scene"]["image"]["width"] // doc["tile_size"])
    unit = 8 * tiles_x  # the width stays a whole number of tiles of a multiple of 8 pixels
    w = max(unit, int(-(-im["width"] * factor ** 0.5 // unit)) * unit)
    doc["scene"]["image"] = {"width": w, "height": w * 3 // 4}
    doc["tile_size"] = w // tiles_x
    return doc


def references(tmp: Path, wanted: dict[str, dict]) -> dict[str, dict[str, str]]:
    """The digests of every job in `wanted` on an undisturbed service.  A Redis job whose render took less than
    MIN_LONG_SECONDS on its own (a fast or quiet machine) is grown in `wanted` and rendered again."""
    srv = Server(tmp / "reference").start()
    try:
        out: dict[str, dict[str, str]] = {}
        # the one-tile job beside the short one (it holds one worker either way), the 12-tile long job alone
        groups = [[k for k in wanted if k != "multi-long"], [k for k in wanted if k == "multi-long"]]
        for _ in range(4):
            grow = []
            for group in filter(None, groups):
                ids = {k: srv.submit(wanted[k]) for k in group}
                for k, jid in ids.items():
                    job = srv.wait(jid, timeout=3600)
                    if job["status"] != "done":
                        raise RuntimeError(f"undisturbed job {k} {job['status']}: {job.get('error')}")
                    if set(_attempts(srv, jid)) != {1}:
                        raise RuntimeError(f"undisturbed job {k}: attempts {_attempts(srv, jid)}")
                    out[k] = srv.digests(jid)
                    took = job["finished_at"] - job["started_at"]
                    if k in LONG and took < MIN_LONG_SECONDS:
                        wanted[k] = _grown(wanted[k], 1.3 * MIN_LONG_SECONDS / max(took, 1.0))
                        grow.append(k)
                        print(f"(reference {k} took {took:.0f} s: grown to {wanted[k]['scene']['image']})",
                              file=sys.stderr, flush=True)
            if not grow:
                return out
            groups = [[k] for k in grow]
        raise RuntimeError("the Redis jobs could not be made long enough")
    finally:
        srv.stop()


def _table(cases: list[Case]) -> str:
    out = ["| fault | outcome | image identical (PNG and EXR sha256) | seconds | pass |", "|---|---|---|---|---|"]
    for c in cases:
        secs = "–" if c.seconds != c.seconds else f"{c.seconds:.0f}"
        out.append(f"| {c.fault} | {c.outcome} | {c.identical} | {secs} | {'yes' if c.ok else '**no**'} |")
    return "\n".join(out)


def measure(quick: bool = False, only: list[str] | None = None) -> tuple[str, int]:
    names = only or list(CASES)
    tmp = Path(tempfile.mkdtemp(prefix="tessera-bench-faults-"))
    all_jobs = jobs(quick)
    try:
        t0 = time.monotonic()
        wanted = {CASES[n][1]: all_jobs[CASES[n][1]] for n in names if CASES[n][1]}
        refs = references(tmp, wanted)
        all_jobs.update(wanted)
        cases = [Case(n, CASES[n][0], all_jobs.get(CASES[n][1])) for n in names]
        print(f"(references: {time.monotonic() - t0:.0f} s)", file=sys.stderr, flush=True)
        for c in cases:
            print(f"(case {c.name} ...)", file=sys.stderr, flush=True)
            try:
                CASES[c.name][2](c, tmp, refs.get(CASES[c.name][1], {}))
            except Exception as exc:  # one case failing must not lose the others
                c.outcome = f"**harness error**: {type(exc).__name__}: {str(exc)[:300]}"
                c.ok = False
            print(f"  {c.name}: {c.outcome} | {c.identical} | {c.seconds:.0f} s", file=sys.stderr, flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    spp = {k: v["scene"]["sampling"]["spp"] for k, v in all_jobs.items()}
    size = {k: "{width}x{height}".format(**v["scene"]["image"]) for k, v in all_jobs.items()}
    tile = {k: v["tile_size"] for k, v in all_jobs.items()}
    text = (f"Each fault on a real `tessera serve --workers 2` (the renderer itself; default settings: 15 s leases, "
            f"2 s heartbeats, SQLite unless Redis is named), the job the classic scene at 128x96, uniform sampling: "
            f"12 tiles of 32x32 at {spp['multi']} spp; the Redis jobs, which must outlast three outages (grown when "
            f"their undisturbed render took less than {MIN_LONG_SECONDS:.0f} s), {size['multi-long']} in 12 tiles of "
            f"{tile['multi-long']}x{tile['multi-long']} and {size['one-tile-long']} in one tile, at "
            f"{spp['multi-long']} spp. \"Image identical\": image.png and image.exr have the sha256 of the same "
            f"job on an undisturbed SQLite service; seconds from the submit to `done` (for the corruption: the jobs, "
            f"the stop, the damage, the restart and every stream read). {os.cpu_count()} cores, load average "
            f"{os.getloadavg()[0]:.1f} at the end.\n\n" + _table(cases))
    return text, sum(not c.ok for c in cases)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.faults", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="half the samples per pixel (the outages stay 20 s)")
    ap.add_argument("--only", nargs="*", choices=list(CASES), help="run only these cases")
    args = ap.parse_args(argv)
    text, failed = measure(args.quick, args.only)
    print(text)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
