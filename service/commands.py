"""The service subcommands of `tessera`: serve, worker, submit.

``tessera serve [--host H] [--port P] [--workers N] [--data DIR]``
    The API (uvicorn) plus N supervised worker processes on the SQLite store in DIR.
``tessera worker [--data DIR] [--workers N] [--broker redis://HOST:6379/0]``
    Extra workers on the same store (same machine), or on any machine with a Redis broker.
``tessera submit SCENE.json... [--server URL] [--wait] [--out DIR] [--sweep key=v1,v2]``
    Submit scenes (a sweep makes a batch per scene), optionally wait and download.

Every flag has an environment variable (TESSERA_HOST, TESSERA_PORT, TESSERA_WORKERS,
TESSERA_DATA_DIR, TESSERA_BROKER, TESSERA_SERVER, TESSERA_API_TOKEN); see service/settings.py for all settings.
"""

from __future__ import annotations

import argparse
import json
import functools
import os
import sys
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("serve", help="run the render service: HTTP API + supervised worker processes")
    p.add_argument("--host", default=None, help="bind address (TESSERA_HOST, default 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="port (TESSERA_PORT, default 8000)")
    p.add_argument("--workers", type=int, default=None, help="worker processes (TESSERA_WORKERS, default: one per core)")
    p.add_argument("--data", default=None, help="data directory (TESSERA_DATA_DIR, default ./tessera-data)")
    p.add_argument("--broker", default=None, help="redis://HOST:6379/0: a Redis queue shared with workers on other "
                   "machines (TESSERA_BROKER; default: the embedded SQLite store in the data directory)")
    p.add_argument("--log-level", default=None, help="debug, info, warning, error (TESSERA_LOG_LEVEL, default warning)")
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("worker", help="run extra worker processes against a service's data directory")
    p.add_argument("--data", default=None, help="data directory (TESSERA_DATA_DIR)")
    p.add_argument("--broker", default=None, help="redis://HOST:6379/0: work for the service using this Redis "
                   "broker, from any machine (TESSERA_BROKER); the data directory is then only a local cache")
    p.add_argument("--workers", type=int, default=1, help="worker processes (default 1: this process)")
    p.add_argument("--log-level", default=None, help="debug, info, warning, error (TESSERA_LOG_LEVEL, default warning)")
    p.set_defaults(func=cmd_worker)

    p = sub.add_parser("submit", help="submit scenes to a running service, or refine a finished progressive job")
    p.add_argument("scenes", nargs="*", metavar="SCENE.json")
    p.add_argument("--continue", dest="continue_id", metavar="JOB", default=None,
                   help="refine the finished progressive job JOB from its stored state (with --target-error, "
                   "--max-spp and/or --time-limit) instead of submitting scenes")
    p.add_argument("--target-error", type=float, default=None, help="with --continue: the tighter sampling.target_error")
    p.add_argument("--max-spp", type=int, default=None, help="with --continue: the larger sampling.max_spp")
    p.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                   help="progressive sampling: start no more refinement after this long (the image is always full)")
    p.add_argument("--server", default=os.environ.get("TESSERA_SERVER", "http://127.0.0.1:8000"),
                   help="the service's URL (TESSERA_SERVER, default http://127.0.0.1:8000)")
    p.add_argument("--token", default=os.environ.get("TESSERA_API_TOKEN"),
                   help="the service's API token, if it has one (TESSERA_API_TOKEN)")
    p.add_argument("--wait", action="store_true", help="wait for the jobs, with a progress bar")
    p.add_argument("--out", default=None, help="download image.png/.exr and heatmap.png here (implies --wait)")
    p.add_argument("--sweep", action="append", default=[], metavar="KEY=V1,V2",
                   help="sweep a dotted path (camera.fov=30,40,50); repeat for a cross product")
    p.add_argument("--name", default=None)
    p.add_argument("--priority", type=int, default=0)
    p.add_argument("--tile-size", type=int, default=None)
    p.add_argument("--aovs", action="store_true", help="render first-hit AOVs (the downloaded .exr gets albedo.R/G/B, "
                   "N.X/Y/Z, Z, id)")
    p.add_argument("--denoise", action=argparse.BooleanOptionalAction, default=None,
                   help="denoise each finished image with Open Image Denoise (the downloaded .png/.exr are denoised; "
                   "the raw render is kept as NAME.raw.png). Default: each scene's image.denoise; --no-denoise "
                   "renders raw whatever the scene asks")
    p.set_defaults(func=cmd_submit)


class SettingsInvalid(Exception):
    """Settings that cannot work; the message names each setting, its environment variable and the rule."""


def _settings(args, **extra):
    """Return the validated Settings from flags + environment; raise SettingsInvalid naming every bad one."""
    kw = {k: v for k, v in extra.items() if v is not None}
    if getattr(args, "data", None):
        kw["data_dir"] = Path(args.data)
    if getattr(args, "broker", None):
        kw["broker"] = args.broker
    if getattr(args, "log_level", None):
        kw["log_level"] = args.log_level
    return _validated(kw)


def _validated(kw: dict):
    """Return Settings(**kw) (the rest from the environment); raise SettingsInvalid naming every bad setting."""
    from pydantic import ValidationError

    from .settings import Settings

    try:
        return Settings(**kw)
    except ValidationError as err:
        lines = []
        for e in err.errors(include_url=False):
            name = ".".join(str(p) for p in e["loc"])
            msg = e["msg"].removeprefix("Value error, ")
            lines.append(f"{name} (TESSERA_{name.upper()}): {msg}" if name else msg)
        raise SettingsInvalid("invalid settings: " + "; ".join(lines)) from None


def _usable(settings, command: str) -> None:
    """Refuse settings that validate but cannot work for `command`; create the data directory."""
    if settings.queue_backend == "memory":
        raise SettingsInvalid("queue_backend memory (TESSERA_QUEUE_BACKEND): an in-process queue for tests, which "
                              f"the worker processes of `tessera {command}` cannot see (jobs would stay queued "
                              "forever); use sqlite (the default) or a Redis broker (--broker redis://HOST:6379/0)")
    where = settings.data_dir
    try:
        settings.ensure_dirs()
    except OSError as exc:
        why = "it is a file, not a directory" if where.exists() and not where.is_dir() else exc.strerror or str(exc)
        raise SettingsInvalid(f"data_dir (TESSERA_DATA_DIR, --data): cannot use {where} as the data directory "
                              f"({why})") from None


def _environment_for_workers(settings) -> None:
    """Put the settings the flags gave into the environment the worker processes read their Settings from, then
    validate that environment once, as a worker will: a bad TESSERA_* value that a flag hid here would otherwise
    kill every worker as it starts, while the API looked healthy."""
    os.environ.update({"TESSERA_HOST": settings.host, "TESSERA_PORT": str(settings.port),
                       "TESSERA_WORKERS": str(settings.workers), "TESSERA_DATA_DIR": str(settings.data_dir.resolve()),
                       "TESSERA_LOG_LEVEL": settings.log_level, "TESSERA_QUEUE_BACKEND": settings.queue_backend})
    if settings.broker:
        os.environ["TESSERA_BROKER"] = settings.broker
    _validated({})


def _listen(host: str, port: int):
    """Return a socket bound to (host, port) for uvicorn, or raise SettingsInvalid saying why it cannot be had
    (bound before anything starts, so a busy port is one line, not a 'serving' line and then uvicorn's error)."""
    import errno
    import socket

    try:
        family, kind, proto, _, addr = socket.getaddrinfo(host or None, port, type=socket.SOCK_STREAM,
                                                          flags=socket.AI_PASSIVE)[0]
    except socket.gaierror as exc:
        raise SettingsInvalid(f"host (TESSERA_HOST, --host): cannot listen on {host!r} ({exc.strerror})") from None
    sock = socket.socket(family, kind, proto)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind(addr)
    except OSError as exc:
        sock.close()
        why = ("the port is in use (another server listens there; choose another with --port or TESSERA_PORT)"
               if exc.errno == errno.EADDRINUSE else exc.strerror or str(exc))
        raise SettingsInvalid(f"cannot listen on {host}:{port}: {why}") from None
    return sock


def _exits_cleanly(cmd):
    """Wrap a command so invalid settings print one line and exit 2 (no traceback)."""
    @functools.wraps(cmd)
    def run(args) -> int:
        try:
            return cmd(args)
        except SettingsInvalid as exc:
            print(f"tessera: error: {exc}", file=sys.stderr, flush=True)
            return 2

    return run


def _open_queue_or_exit(settings):
    """The queue, or None after printing why it cannot be opened (the caller exits with status 2)."""
    from .queue import QueueUnavailable, open_queue
    from .queue.sqlite import StoreDamaged

    try:
        return open_queue(settings)
    except (StoreDamaged, QueueUnavailable) as exc:
        print(f"tessera: error: {exc}", file=sys.stderr, flush=True)
        return None
    except Exception as exc:
        if type(exc).__name__ != "BrokerUnavailable":
            raise
        print(f"tessera: error: {exc}", file=sys.stderr, flush=True)
        return None


def _server_class():
    import contextlib
    import signal

    import uvicorn

    class Server(uvicorn.Server):
        """uvicorn re-raises the captured SIGTERM/SIGINT after shutdown, which would kill us before the
        worker pool is stopped; handle the signals here and exit normally instead."""

        @contextlib.contextmanager
        def capture_signals(self):
            previous = {s: signal.signal(s, self.handle_exit) for s in (signal.SIGINT, signal.SIGTERM)}
            try:
                yield
            finally:
                for s, h in previous.items():
                    signal.signal(s, h)

    return Server


@_exits_cleanly
def cmd_serve(args) -> int:
    import uvicorn

    from .app import create_app
    from .worker import Supervisor

    from .queue import QueueUnavailable

    settings = _settings(args, host=args.host, port=args.port, workers=args.workers)
    _usable(settings, "serve")
    _environment_for_workers(settings)
    settings.configure_logging()
    sock = _listen(settings.host, settings.port)
    queue = _open_queue_or_exit(settings)
    if queue is None:
        sock.close()
        return 2
    sup = Supervisor(settings, settings.workers, queue=queue)
    try:
        reclaimed = sup.reclaim_dead_local()
    except QueueUnavailable as exc:  # e.g. the disk is full: serve what is stored, refuse new work
        reclaimed = 0
        print(f"tessera: warning: starting degraded (read-only): {exc}", file=sys.stderr, flush=True)
    sup.start()
    app = create_app(settings, queue=queue, supervisor=sup)
    if app.state.store_damage:
        print(f"tessera: warning: starting degraded: {app.state.store_damage}", file=sys.stderr, flush=True)
    from .slowclients import protocol_with_head_timeout

    config = uvicorn.Config(app, host=settings.host, port=settings.port, log_level=settings.log_level.lower(),
                            timeout_graceful_shutdown=3, ws_max_size=1 << 20,
                            http=protocol_with_head_timeout(settings.header_timeout))
    server = _server_class()(config)
    print(f"tessera: serving http://{settings.host}:{settings.port} (docs at /docs) with {settings.workers} "
          f"worker(s), data in {settings.data_dir}" + (f", broker {settings.broker.split('@')[-1]}"
                                                        if settings.broker else "") + (f", {reclaimed} stale lease(s) re-queued" if reclaimed else ""),
          file=sys.stderr, flush=True)
    try:
        server.run(sockets=[sock])
    finally:
        sup.stop()
    print("tessera: stopped", file=sys.stderr, flush=True)
    return 0


@_exits_cleanly
def cmd_worker(args) -> int:
    import signal
    import threading

    from .worker import Supervisor, run_worker

    settings = _settings(args)
    _usable(settings, "worker")
    _environment_for_workers(settings)
    settings.configure_logging()
    queue = _open_queue_or_exit(settings)
    if queue is None:
        return 2
    if args.workers <= 1 and not settings.worker_max_rss:  # a worker with a memory budget needs a supervisor
        queue.close()
        return run_worker(settings)
    sup = Supervisor(settings, max(args.workers, 1), queue=queue)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    signal.signal(signal.SIGINT, lambda *a: stop.set())
    sup.start()
    stop.wait()
    sup.stop()
    return 0


def _parse_sweep(items: list[str]) -> dict[str, list]:
    out = {}
    for item in items:
        key, sep, values = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"--sweep {item!r}: expected KEY=V1,V2,...")
        vals = []
        for v in values.split(","):
            try:
                vals.append(json.loads(v))
            except ValueError:
                vals.append(v)
        out[key] = vals
    return out


def _bar(label: str, done: int, total: int, status: str, width: int = 30, progress: dict | None = None) -> None:
    frac = done / total if total else 1.0
    fill = int(frac * width)
    extra = ""
    if progress and progress.get("passes") is not None:  # a progressive job: its pass and what it has reached
        err = progress.get("error") or {}
        extra = f" pass {progress['passes']}" + (f", {err['at_target']:.0%} at target" if err else "")
    if progress and status == "running":  # the server's estimate (renderer/eta.py), the one every view shows
        from renderer.eta import words

        said = words(progress)
        extra += f"  {said}" if said else ""
    sys.stderr.write(f"\r{label[:28]:28s} [{'#' * fill}{'.' * (width - fill)}] {done}/{total} {status:9s}{extra}   ")
    sys.stderr.flush()


def cmd_submit(args) -> int:
    """Submit the scenes (and wait); return 0, 1 (server unreachable or a job failed) or 2 (bad input).

    Errors are one line each, worded like `tessera render`'s for the same scene."""
    from renderer.assets import AssetError
    from renderer.cli import CliError, load_scene_document

    from .client import TesseraClient, TesseraError, TesseraUnreachable

    try:
        sweep = _parse_sweep(args.sweep)
        client = TesseraClient(args.server, token=args.token)
    except (SystemExit, ValueError) as exc:
        print(f"tessera: {exc}", file=sys.stderr)
        return 2
    wait = args.wait or args.out is not None
    failures: list[str] = []
    status = 0
    submitted: list[tuple[str, str, str]] = []  # (kind, id, label)
    if (args.continue_id is None) == (not args.scenes):
        print("tessera: give scene files to submit, or --continue JOB to refine a finished job (not both)",
              file=sys.stderr)
        return 2
    if args.continue_id is None and (args.target_error is not None or args.max_spp is not None):
        print("tessera: --target-error and --max-spp go with --continue JOB (a new job takes them from its scene's "
              "sampling)", file=sys.stderr)
        return 2
    try:
        with client:
            if args.continue_id is not None:
                try:
                    j = client.continue_job(args.continue_id, args.target_error, args.max_spp, args.time_limit)
                except TesseraUnreachable:
                    raise
                except TesseraError as exc:
                    print(f"tessera: job {args.continue_id}: {exc}", file=sys.stderr)
                    return 2 if exc.bad_input else 1
                submitted.append(("job", j["id"], j["name"] or j["id"]))
                print(f"job {j['id']}: refining (revision {j['revision']})")
            for path in args.scenes:
                p = Path(path)
                try:
                    scene = load_scene_document(path)
                    scene = client.upload_scene_files(scene, p.parent)
                    if sweep:
                        b = client.batch(scene=scene, sweep=sweep, name=args.name or p.stem, priority=args.priority,
                                         tile_size=args.tile_size, aovs=args.aovs, denoise=args.denoise,
                                         time_limit=args.time_limit)
                        submitted.append(("batch", b["id"], p.stem))
                        print(f"{p}: batch {b['id']} ({len(b['jobs'])} jobs)")
                    else:
                        j = client.submit(scene, name=args.name or p.stem, priority=args.priority,
                                          tile_size=args.tile_size, aovs=args.aovs, denoise=args.denoise,
                                          time_limit=args.time_limit)
                        submitted.append(("job", j["id"], p.stem))
                        print(f"{p}: job {j['id']}")
                except CliError as exc:  # already names the file
                    failures.append(str(exc))
                    status = 2
                except AssetError as exc:
                    failures.append(f"{p}: {exc}")
                    status = 2
                except TesseraUnreachable:
                    raise
                except TesseraError as exc:
                    failures.append(f"{p}: {exc}")
                    status = max(status, 2 if exc.bad_input else 1)
            if wait:
                for kind, ident, label in submitted:
                    if kind == "job":
                        job = client.wait(ident, progress=lambda j, l=label: _bar(
                            l, j["progress"]["tiles_done"], j["progress"]["tiles_total"], j["status"],
                            progress=j["progress"]))
                        jobs = [job]
                    else:
                        b = client.wait_batch(ident, progress=lambda b, l=label: _bar(
                            l, b["progress"]["tiles_done"], b["progress"]["tiles_total"], b["status"],
                            progress=b["progress"]))
                        jobs = b["jobs"]
                    sys.stderr.write("\n")
                    for job in jobs:
                        if job["status"] != "done":
                            failures.append(f"{label} job {job['id']} ({job['name']}): {job['status']}"
                                            + (f": {job['error']}" if job.get("error") else ""))
                            status = max(status, 1)
                        elif args.out:
                            out = Path(args.out)
                            out.mkdir(parents=True, exist_ok=True)
                            stem = (job["name"] or job["id"]).replace(" ", "_").replace("/", "_")
                            for k in ("image.png", "image.exr", "heatmap.png"):
                                client.download(job["id"], k, out / f"{stem}.{k.replace('image.', '')}"
                                                if k.startswith("image") else out / f"{stem}.heatmap.png")
                            extra = ""
                            if job.get("aovs") or job.get("denoise"):  # the EXR with the AOV channels (and raw RGB)
                                client.download(job["id"], "image.exr", out / f"{stem}.exr", aovs=True)
                            if job.get("denoise"):  # named as `tessera render --denoise` names it
                                from renderer.outputs import RAW_MARK, raw_path

                                client.download(job["id"], "image.png", raw_path(out / f"{stem}.png"), raw=True)
                                extra = f", {RAW_MARK}.png"
                            print(f"{job['id']}: wrote {out}/{stem}.png, .exr, .heatmap.png{extra}")
    except TesseraUnreachable as exc:
        print(f"tessera: {exc}", file=sys.stderr)
        return 1
    except (TesseraError, OSError) as exc:  # while waiting or downloading
        print(f"tessera: {exc}", file=sys.stderr)
        return 1
    for f in failures:
        print(f"tessera: {f}", file=sys.stderr)
    return status


def main(argv: list[str] | None = None) -> int:
    """`python -m service.commands serve|worker|submit ...` (the same as `tessera ...`)."""
    parser = argparse.ArgumentParser(prog="tessera")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    register(sub)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
