"""Service settings: CLI flags override environment variables (prefix ``TESSERA_``) override defaults.

Every field below can be set as ``TESSERA_<FIELD NAME IN CAPITALS>``, e.g.
``TESSERA_DATA_DIR=/var/lib/tessera``, ``TESSERA_API_TOKEN=s3cret``,
``TESSERA_MAX_QUEUED_JOBS=500``.
"""

from __future__ import annotations

import os
from pathlib import Path

from pydantic import Field, model_validator

ROOT = Path(__file__).resolve().parents[1]
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="TESSERA_", extra="ignore")

    # --- process layout
    host: str = "127.0.0.1"
    port: int = 8000
    workers: int = Field(default_factory=lambda: os.cpu_count() or 1, ge=0, description="worker processes (serve)")
    data_dir: Path = Path("tessera-data")
    queue_backend: str = Field(default="sqlite", description="sqlite, redis (set by --broker), memory (in-process, tests)")
    broker: str | None = Field(default=None, description="redis://HOST:6379/0: share one Redis queue between an API "
                               "and workers on many machines (default: the embedded SQLite store in data_dir)")
    broker_wait: float = Field(default=5.0, ge=0, description="seconds to keep trying to reach the broker at start-up")
    redis_ttl: int = Field(default=86400, ge=0, description="seconds a finished job's tile records and results stay "
                           "in Redis (0: forever); final images are kept in the API's data_dir")
    api_token: str | None = Field(default=None, description="if set, mutating endpoints need 'Authorization: Bearer <token>'")
    examples_dir: Path = Field(default=ROOT / "scenes", description="served by GET /v1/examples")
    web_dir: Path = Field(default=ROOT / "web", description="static front end, mounted at / if it has index.html")
    renderer: str = Field(default="real", description="real, or 'fake' (a cheap deterministic test pattern, for tests)")

    # --- queue behaviour
    lease_seconds: float = Field(default=15.0, gt=0, description="a tile lease expires this long after the last heartbeat")
    heartbeat_seconds: float = Field(default=2.0, gt=0)
    max_attempts: int = Field(default=3, ge=1, description="a tile that fails or kills its worker this often fails the job")
    poll_seconds: float = Field(default=0.05, gt=0, description="idle worker poll interval (max; backs off to 10x)")
    default_tile_size: int = Field(default=32, ge=8, le=1024)

    # --- limits (part of the API: exceeding one is a 4xx that names it)
    max_queued_jobs: int = Field(default=1000, ge=1, description="queued+running jobs; beyond: 429")
    max_queued_pixels: int = Field(default=256 * 1024 * 1024, ge=1, description="pixels of queued+running jobs; beyond: 429")
    max_job_pixels: int = Field(default=4096 * 4096, ge=1)
    max_job_samples: int = Field(default=4096 * 4096 * 64, ge=1, description="pixels x max camera rays per pixel")
    max_body_bytes: int = Field(default=8 * 1024 * 1024, ge=1024, description="JSON request bodies (413 beyond)")
    max_asset_bytes: int = Field(default=32 * 1024 * 1024, ge=1, description="one uploaded asset (413 beyond)")
    max_batch_jobs: int = Field(default=256, ge=1)
    stream_batch: int = Field(default=32, ge=1, description="events a stream reads from the log at a time (per client)")

    # --- test hooks (documented, never set them in production)
    test_crash_on_scene_name: str | None = Field(
        default=None, description="TEST ONLY: a worker calls os._exit(99) when it renders a job with this name"
    )
    test_tile_delay: float = Field(default=0.0, ge=0, description="TEST ONLY: seconds a worker sleeps per tile")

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
    def db_path(self) -> Path:
        return self.data_dir / "tessera.db"

    @property
    def assets_dir(self) -> Path:
        return self.data_dir / "assets"

    @property
    def results_dir(self) -> Path:
        return self.data_dir / "jobs"

    def ensure_dirs(self) -> None:
        for d in (self.data_dir, self.assets_dir, self.results_dir):
            d.mkdir(parents=True, exist_ok=True)
