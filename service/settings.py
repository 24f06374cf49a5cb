"""Service settings: CLI flags override environment variables (prefix ``TESSERA_``) override defaults.

Every field below can be set as ``TESSERA_<FIELD NAME IN CAPITALS>``, e.g.
``TESSERA_DATA_DIR=/var/lib/tessera``, ``TESSERA_API_TOKEN=s3cret``,
``TESSERA_MAX_QUEUED_JOBS=500``.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

ROOT = Path(__file__).resolve().parents[1]
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")
LOOPBACK_NAMES = "localhost,127.0.0.1,::1"
QUEUE_BACKENDS = ("sqlite", "redis", "memory")


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="TESSERA_", extra="ignore")

    # --- process layout
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=1, le=65535)
    workers: int = Field(default_factory=lambda: os.cpu_count() or 1, ge=0, description="worker processes (serve)")
    data_dir: Path = Path("tessera-data")
    queue_backend: str = Field(default="sqlite", description="sqlite, redis (set by --broker), memory (in-process, tests)")
    broker: str | None = Field(default=None, description="redis://HOST:6379/0: share one Redis queue between an API "
                               "and workers on many machines (default: the embedded SQLite store in data_dir)")
    broker_wait: float = Field(default=5.0, ge=0, description="seconds to keep trying to reach the broker at start-up")
    redis_ttl: int = Field(default=86400, ge=0, description="seconds a finished job's tile records and results stay "
                           "in Redis (0: forever); final images are kept in the API's data_dir")
    log_level: str = Field(default="WARNING", description="debug, info, warning, error or critical (any case)")
    api_token: str | None = Field(default=None, description="if set, mutating endpoints need 'Authorization: Bearer "
                                  "<token>', and so do reads unless public_reads is on")
    public_reads: bool | None = Field(default=None, description="let anyone read jobs, images and streams without the "
                                      "token (default: on without a token, off with one); /healthz, the web page, "
                                      "/docs, the scene schema and the examples are always public")
    allowed_hosts: str = Field(default=LOOPBACK_NAMES, description="comma-separated host names this server answers "
                               "to (the Host header; '*' for any); the --host address is added unless it is a "
                               "wildcard. Serving on a LAN: TESSERA_ALLOWED_HOSTS=localhost,render-box.lan")
    examples_dir: Path = Field(default=ROOT / "scenes", description="served by GET /v1/examples")
    web_dir: Path = Field(default=ROOT / "web", description="static front end, mounted at / if it has index.html")
    renderer: str = Field(default="real", description="real, or 'fake' (a cheap deterministic test pattern, for tests)")

    # --- queue behaviour
    lease_seconds: float = Field(default=15.0, gt=0, description="a tile lease expires this long after the last heartbeat")
    heartbeat_seconds: float = Field(default=2.0, gt=0)
    max_attempts: int = Field(default=3, ge=1, description="a tile that fails or kills its worker this often fails the job")
    poll_seconds: float = Field(default=0.05, gt=0, description="idle worker poll interval, backing off to 10x while "
                                "nothing comes; the API's doorbell wakes an idle worker at once when it stores work "
                                "(service/doorbell.py), so the poll only finds expired leases and missed rings")
    batch_samples: int = Field(default=16384, ge=1, le=1 << 20, description="first-pass camera samples (pixels x "
                               "spp; x4 for adaptive) a worker gathers into one batch: it leases tiles of one job "
                               "until their work reaches this, and traces them as one wavefront (the renderer's "
                               "own wavefront size, renderer/render.py WAVEFRONT_SAMPLES); a worker's first batch "
                               "of a larger job is 1/16 of it, so its first tile shows soon, and a batch is at most "
                               "half of its job's tiles, so two workers share even a small job (service/worker.py)")
    batch_tiles: int = Field(default=64, ge=1, le=256, description="most tiles in one batch (1: every tile is its "
                             "own render call); images are the same for any value, and a killed worker re-queues "
                             "its whole batch")
    default_tile_size: int = Field(default=32, ge=8, le=1024, description="tile side of a job that names none")
    default_pass_tile_size: int = Field(default=64, ge=8, le=1024, description="tile side of a progressive job (one "
                                        "rendered by passes) that names none: each of its tiles stores its state "
                                        "after every pass, so larger tiles amortise that store and the two-pixel "
                                        "apron of the first pass; the whole frame still shows after pass 0")

    # --- limits (part of the API: exceeding one is a 4xx that names it)
    max_queued_jobs: int = Field(default=1000, ge=1, description="queued+running jobs; beyond: 429")
    max_queued_pixels: int = Field(default=256 * 1024 * 1024, ge=1, description="pixels of queued+running jobs; beyond: 429")
    max_job_pixels: int = Field(default=4096 * 4096, ge=1)
    max_job_samples: int = Field(default=4096 * 4096 * 64, ge=1, description="pixels x max camera rays per pixel")
    max_job_tiles: int = Field(default=65536, ge=1, description="tiles of one job (4096x4096 at tile_size 16); each "
                               "tile is a row in the store and an event")
    max_scene_texels: int = Field(default=4096 * 4096, ge=1, description="texels of a scene's image textures, "
                                  "read from their headers at submit time (decoding costs ~40 bytes a texel)")
    max_scene_triangles: int = Field(default=5_000_000, ge=1, description="triangles of a scene's meshes, inline "
                                     "and uploaded OBJ, counted at submit time")
    max_body_bytes: int = Field(default=8 * 1024 * 1024, ge=1024, description="JSON request bodies (413 beyond)")
    max_asset_bytes: int = Field(default=32 * 1024 * 1024, ge=1, description="one uploaded asset (413 beyond)")
    max_batch_jobs: int = Field(default=256, ge=1)
    header_timeout: float = Field(default=10.0, gt=0, le=3600, description="seconds a client has to send a "
                                  "request's line and headers (from connecting, or from the previous response); "
                                  "beyond: 408 and the connection is closed")
    body_timeout: float = Field(default=120.0, gt=0, le=86400, description="seconds a client has to send a "
                                "request's body once its headers are in (an upload of max_asset_bytes needs about "
                                "2.2 Mbit/s at the default); beyond: 408")
    stream_batch: int = Field(default=32, ge=1, description="events a stream reads from the log at a time (per client)")

    compiled_cache_bytes: int = Field(default=2 << 30, ge=0, description="bytes of compiled scene pieces (texture "
                                      "pyramids and tables, volume bounds) the workers keep in <data>/compiled, "
                                      "shared between them and across jobs (renderer/compilecache.py); the API "
                                      "removes the least recently used beyond this")
    worker_max_rss: int = Field(default=0, ge=0, description="bytes of resident memory (e.g. 2G, 1500M) past which "
                                "a worker is recycled: after the batch it renders it exits, and its supervisor starts a "
                                "fresh one at once, so what a costly job took (a large mesh or texture) goes back to "
                                "the system; 0: never. `tessera worker` runs its worker under a supervisor when set")
    stage_log: Path | None = Field(default=None, description="append one JSON line per stage of every job's path "
                                   "(admission, lease, compile, trace, store, final images) to this file, from the "
                                   "API and every worker: what bench/bench_service.py reads (service/stagelog.py)")

    # --- test hooks (documented, never set them in production)
    test_crash_on_scene_name: str | None = Field(
        default=None, description="TEST ONLY: a worker calls os._exit(99) when it renders a job with this name"
    )
    test_tile_delay: float = Field(default=0.0, ge=0, description="TEST ONLY: seconds a worker sleeps "
                                   "per tile before it renders (a batch of n tiles: n times as long)")

    @field_validator("queue_backend")
    @classmethod
    def _queue_backend(cls, v):
        if v not in QUEUE_BACKENDS:
            raise ValueError(f"queue_backend {v!r}: must be one of {', '.join(QUEUE_BACKENDS)}")
        return v

    @field_validator("worker_max_rss", mode="before")
    @classmethod
    def _byte_size(cls, v):
        # bytes, or a number with a K, M or G suffix (powers of 1024)
        if isinstance(v, str):
            text = v.strip().upper().removesuffix("B").removesuffix("I")
            scale = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30}.get(text[-1:], 1)
            num = text[:-1] if scale > 1 else text
            try:
                return int(float(num) * scale) if num.isascii() else v
            except (ValueError, OverflowError):
                raise ValueError(f"worker_max_rss {v!r}: expected bytes, e.g. 2147483648, 2G or 1500M") from None
        return v

    @field_validator("log_level", mode="before")
    @classmethod
    def _log_level(cls, v):
        name = str(v).strip().upper()
        if name not in LOG_LEVELS:
            raise ValueError(f"log_level {v!r}: must be one of {', '.join(n.lower() for n in LOG_LEVELS)}")
        return name

    @model_validator(mode="after")
    def _lease_outlives_heartbeats(self):
        # a worker must get at least two heartbeats into every lease, or a tile is taken from it while it renders
        if self.heartbeat_seconds * 2 > self.lease_seconds:
            raise ValueError(f"heartbeat_seconds={self.heartbeat_seconds} must be at most half of lease_seconds="
                             f"{self.lease_seconds} (a lease would expire between two heartbeats, and every tile "
                             "that takes longer than the lease would be rendered again and again)")
        return self

    @model_validator(mode="after")
    def _broker_selects_backend(self):
        if self.broker and self.broker.split(":", 1)[0] in ("redis", "rediss", "unix"):
            self.queue_backend = "redis"
        elif self.broker:
            raise ValueError(f"broker {self.broker!r}: expected a redis://HOST:PORT/DB URL")
        elif self.queue_backend == "redis":
            raise ValueError("queue_backend redis needs a broker URL (--broker / TESSERA_BROKER)")
        return self

    @property
    def reads_public(self) -> bool:
        """Whether reads (jobs, images, streams) need no token."""
        return not self.api_token if self.public_reads is None else self.public_reads

    @property
    def allowed_host_names(self) -> set[str]:
        """Host names the Host header may carry (lower case, no port); '*' allows any."""
        names = {h.strip().lower().strip("[]") for h in self.allowed_hosts.split(",") if h.strip()}
        if self.host not in ("0.0.0.0", "::", ""):
            names.add(self.host.lower().strip("[]"))
        return names

    @property
    def store_busy_seconds(self) -> float:
        """How long a store call waits for a lock: a third of the lease, so a heartbeat retries before it expires."""
        return min(30.0, self.lease_seconds / 3)

    def configure_logging(self) -> None:
        """Set up the root logger at `log_level` (the one place the service reads the log level)."""
        logging.basicConfig(level=self.log_level,
                            format="%(asctime)s %(name)s[%(process)d] %(levelname)s %(message)s")

    @property
    def db_path(self) -> Path:
        return self.data_dir / "tessera.db"

    @property
    def assets_dir(self) -> Path:
        return self.data_dir / "assets"

    @property
    def compiled_dir(self) -> Path:
        return self.data_dir / "compiled"

    @property
    def results_dir(self) -> Path:
        return self.data_dir / "jobs"

    def ensure_dirs(self) -> None:
        for d in (self.data_dir, self.assets_dir, self.results_dir):
            d.mkdir(parents=True, exist_ok=True)
