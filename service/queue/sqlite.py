"""The embedded, durable queue: one SQLite file in WAL mode, shared by the API and worker processes.

Every state change is one ``BEGIN IMMEDIATE`` transaction (writers serialise on
the database lock, the busy timeout makes them wait instead of failing).  What a
user did (a job stored, cancelled or deleted) commits with ``synchronous=FULL`` and
survives a power cut; the tile path (leases, heartbeats, results) commits with
``synchronous=NORMAL``, which survives any process crash, and after a power cut at
worst loses its last commits: tiles that render again to the same bits (``_tx``).
Tile results live in their own table so the tile-picking index stays small.
"""

from __future__ import annotations

import json
import os
import sqlite3
import threading
import time
import uuid
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

from .base import (
    JOB_FIELDS,
    SILENCE_SHARE,
    Completion,
    Event,
    JobRecord,
    Lease,
    NewJob,
    QueueBackend,
    QueueFull,
    QueueUnavailable,
    TileDone,
    TileEvent,
    TileInfo,
    as_done,
    final_event,
    in_batch,
    job_record,
    now,
    queued_event,
    running_event,
)


class StoreDamaged(RuntimeError):
    """The database file exists but is not a usable job store (empty or corrupt); the message says what to do."""

SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    id TEXT NOT NULL UNIQUE,
    name TEXT,
    status TEXT NOT NULL,
    priority INTEGER NOT NULL,
    created_at REAL NOT NULL,
    started_at REAL,
    finished_at REAL,
    width INTEGER NOT NULL,
    height INTEGER NOT NULL,
    tile_size INTEGER NOT NULL,
    tiles_total INTEGER NOT NULL,
    tiles_done INTEGER NOT NULL DEFAULT 0,
    rays INTEGER NOT NULL DEFAULT 0,
    samples INTEGER NOT NULL DEFAULT 0,
    error TEXT,
    batch_id TEXT,
    scene_json TEXT NOT NULL,
    meta TEXT NOT NULL DEFAULT '{}',
    next_event INTEGER NOT NULL DEFAULT 0,
    revision INTEGER NOT NULL DEFAULT 0,
    passes INTEGER NOT NULL DEFAULT 0,
    stop_pass INTEGER,
    limit_from REAL,
    max_samples INTEGER NOT NULL DEFAULT 0
);
CREATE INDEX IF NOT EXISTS jobs_status ON jobs(status, seq);
CREATE INDEX IF NOT EXISTS jobs_batch ON jobs(batch_id);
CREATE TABLE IF NOT EXISTS tiles (
    job_id TEXT NOT NULL,
    idx INTEGER NOT NULL,
    x0 INTEGER NOT NULL, y0 INTEGER NOT NULL, x1 INTEGER NOT NULL, y1 INTEGER NOT NULL,
    state TEXT NOT NULL,
    priority INTEGER NOT NULL,
    job_seq INTEGER NOT NULL,
    lease_id TEXT,
    lease_owner TEXT,
    lease_expires REAL,
    attempts INTEGER NOT NULL DEFAULT 0,
    error TEXT,
    rays INTEGER NOT NULL DEFAULT 0,
    samples INTEGER NOT NULL DEFAULT 0,
    pass INTEGER NOT NULL DEFAULT 0,
    PRIMARY KEY (job_id, idx)
);
-- A job's scene, apart from its row: every tile completion updates the job row, and SQLite rewrites the
-- whole row, so a large inline-mesh scene made every completion slow (bench/RESULTS.md, section broker, the
-- 16 MB scene rows).  jobs.scene_json holds '' for
-- the jobs stored here, and the scene itself for jobs a store made before this table existed.
CREATE TABLE IF NOT EXISTS scenes (
    job_id TEXT PRIMARY KEY,
    scene_json TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS results (
    job_id TEXT NOT NULL,
    idx INTEGER NOT NULL,
    data BLOB NOT NULL,
    PRIMARY KEY (job_id, idx)
);
-- the state a tile's last pass left for its next (progressive jobs: sums, counts, estimates)
CREATE TABLE IF NOT EXISTS states (
    job_id TEXT NOT NULL,
    idx INTEGER NOT NULL,
    data BLOB NOT NULL,
    PRIMARY KEY (job_id, idx)
);
CREATE TABLE IF NOT EXISTS events (
    gid INTEGER PRIMARY KEY AUTOINCREMENT,
    job_id TEXT NOT NULL,
    seq INTEGER NOT NULL,
    kind TEXT NOT NULL,
    data TEXT NOT NULL,
    created_at REAL NOT NULL
);
CREATE UNIQUE INDEX IF NOT EXISTS events_job ON events(job_id, seq);
-- (the indexes on the tiles' later columns are made after MIGRATIONS have added them to an older store)
CREATE INDEX IF NOT EXISTS events_time ON events(created_at) WHERE kind = 'tile';
CREATE TABLE IF NOT EXISTS batches (
    id TEXT PRIMARY KEY,
    created_at REAL NOT NULL,
    job_ids TEXT NOT NULL,
    meta TEXT NOT NULL DEFAULT '{}'
);
"""

# when a worker's lease, lease_more or heartbeat call last reached the store (base.py, "Outages")
HEARD_TABLE = "CREATE TABLE IF NOT EXISTS heard (id INTEGER PRIMARY KEY CHECK (id = 0), t REAL NOT NULL)"
SCHEMA += HEARD_TABLE + ";\n"

# Columns added since the first stores: an older store gets them (with their defaults) when it is opened.
MIGRATIONS = (("jobs", "revision", "INTEGER NOT NULL DEFAULT 0"), ("jobs", "passes", "INTEGER NOT NULL DEFAULT 0"),
              ("jobs", "stop_pass", "INTEGER"), ("jobs", "limit_from", "REAL"),
              ("tiles", "pass", "INTEGER NOT NULL DEFAULT 0"), ("jobs", "max_samples", "INTEGER NOT NULL DEFAULT 0"),
              ("tiles", "settled", "REAL"))
# tiles_leased: the leased tiles alone, which every lease (expired leases to poison), heartbeat (the silence test),
# worker release and the supervisor's look at who holds leases (each second) read.  Without it each read the whole
# tiles table, every tile of every job the store has kept: a store of many finished jobs made each lease a scan of
# all of them (bench/HISTORY.md, "A long-lived store's leases").
INDEXES = """
DROP INDEX IF EXISTS tiles_pick;
CREATE INDEX IF NOT EXISTS tiles_next ON tiles(priority DESC, job_seq, pass, idx) WHERE state IN ('queued', 'leased');
CREATE UNIQUE INDEX IF NOT EXISTS tiles_lease ON tiles(lease_id) WHERE lease_id IS NOT NULL;
CREATE INDEX IF NOT EXISTS tiles_leased ON tiles(lease_owner, lease_expires) WHERE state = 'leased';
"""

# Below this much free space on the data directory's disk the store counts as full: new jobs are refused
# before a write fails half-way (a finished tile needs a few hundred KiB at most).
MIN_FREE_BYTES = 1024 * 1024
# The size of the log after which a committing connection checkpoints it itself; normally the API's housekeeping
# checkpoints it long before.
WAL_BYTES = 64 * 1024 * 1024
# The page size of a new store (an existing one keeps its own).  Every tile pass stores its result and state,
# a few hundred KiB of blobs that SQLite writes as chains of overflow pages, one write and one page header per page:
# 16 KiB pages store them in a quarter of the pages, for a much shorter store of each batch, while a transaction
# that changes a few small rows (a lease, a heartbeat) writes a few larger pages and costs only a little more
# (bench/RESULTS.md, section service, "Where the job's time goes").
PAGE_SIZE = 16384
# Ballast kept next to the store (tessera.db.reserve), deleted to make room when a full disk keeps the store
# from opening at start-up.
RESERVE_BYTES = 1024 * 1024

# How long a thread waits for the other writers of its process (_tx) before it answers "busy": far longer than
# SQLite's busy timeout, since the wait is a queue of short transactions that is served in turn.
WRITER_WAIT_S = 30.0
_writer_locks: dict[tuple[int, str], threading.RLock] = {}
_writer_locks_guard = threading.Lock()


def _writer_lock(real_path: str) -> threading.RLock:
    # one lock per store file and process (keyed by pid: a forked child must not inherit a lock held by a
    # thread that does not exist in it); re-entrant, so that a transaction begun inside another fails in SQLite
    # ("cannot start a transaction within a transaction") as it did before the lock, instead of waiting on itself
    key = (os.getpid(), real_path)
    with _writer_locks_guard:
        lock = _writer_locks.get(key)
        if lock is None:
            lock = _writer_locks[key] = threading.RLock()
        return lock


_JOB_COLS = ", ".join(JOB_FIELDS)  # a job row's columns that make its JobRecord (service/queue/base.py)


# A job's scene JSON: from the scenes table, or from the row of a job stored before that table existed
_SCENE_OF_JOB = ("SELECT COALESCE(s.scene_json, j.scene_json) FROM jobs j LEFT JOIN scenes s ON s.job_id = j.id "
                 "WHERE j.id = ?")


def _job(row: sqlite3.Row | tuple | None) -> JobRecord | None:
    return None if row is None else job_record(tuple(row))


def _fill_max_samples(db: sqlite3.Connection) -> None:
    # the jobs of a store made before jobs kept max_samples get it from their scene's sampling, as create_job's
    # callers compute it; a scene this version cannot read keeps 0 (its images take the scale its tiles carry)
    from renderer.scene import Sampling
    from renderer.stats import max_samples_per_pixel

    rows = db.execute("SELECT j.id, json_extract(COALESCE(s.scene_json, j.scene_json), '$.sampling') FROM jobs j "
                      "LEFT JOIN scenes s ON s.job_id = j.id").fetchall()
    for job_id, sampling in rows:
        try:
            n = max_samples_per_pixel(Sampling.model_validate(json.loads(sampling or "{}")))
        except (ValueError, TypeError):
            continue
        db.execute("UPDATE jobs SET max_samples = ? WHERE id = ?", (n, job_id))


class SQLiteQueue(QueueBackend):
    """The queue in one SQLite database file (safe across threads and processes)."""

    backend_errors = (sqlite3.DatabaseError,)

    def __init__(self, path: str | os.PathLike, max_attempts: int = 3, busy_timeout_ms: int = 5000):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.max_attempts = max_attempts
        self.busy_timeout_ms = busy_timeout_ms
        self._real_path = str(self.path.resolve())  # what names the store's writer lock (_writer_lock)
        self._local = threading.local()
        self._full_until = 0.0
        self._check_file()
        self.reserve = self.path.with_name(self.path.name + ".reserve")
        try:
            self._open()
        except sqlite3.DatabaseError as exc:
            if self.writable() is None or not self.reserve.exists():
                self._damaged(exc)
            # The disk is full and SQLite needs a little space to open the store (its -wal and -shm files):
            # give back the space reserved for this moment, then serve read-only until space is freed.
            self.close()
            self.reserve.unlink()
            try:
                self._open()
            except sqlite3.DatabaseError as again:
                self._damaged(again)
        self._keep_reserve()

    def _open(self) -> None:
        db = self._db()
        exists = db.execute("SELECT COUNT(*) FROM sqlite_master WHERE name = 'jobs'").fetchone()[0] > 0
        try:
            db.executescript(SCHEMA)
            for table, column, decl in MIGRATIONS:
                if column not in {r[1] for r in db.execute(f"PRAGMA table_info({table})")}:
                    db.execute(f"ALTER TABLE {table} ADD COLUMN {column} {decl}")
                    if (table, column) == ("jobs", "max_samples"):
                        _fill_max_samples(db)
            db.executescript(INDEXES)
        except sqlite3.OperationalError:
            if not exists:
                raise
            # an existing store on a full disk: start read-only (the schema is already there)

    def _damaged(self, exc: sqlite3.DatabaseError):
        self.close()
        full = self.writable()
        if full is not None or "full" in str(exc) or "locked" in str(exc) or "busy" in str(exc):
            raise QueueUnavailable(f"cannot open the job store {self.path}: {full or exc}; free space on its disk "
                                   "and start again", full=full is not None or "full" in str(exc)) from None
        raise StoreDamaged(f"{self.path} is not a usable Tessera job store ({exc}). Nothing was changed. "
                           f"Restore it from a backup, or move it aside (mv {self.path} {self.path}.bad) to "
                           "start with an empty store.") from None

    def _keep_reserve(self) -> None:
        # RESERVE_BYTES of ballast next to the store, released when a full disk would stop it from opening
        if self.reserve.exists():
            return
        try:
            st = os.statvfs(self.path.parent)
            if st.f_bavail * st.f_frsize > MIN_FREE_BYTES + 2 * RESERVE_BYTES:
                tmp = self.reserve.with_name(self.reserve.name + f".{os.getpid()}.tmp")
                tmp.write_bytes(b"\0" * RESERVE_BYTES)
                os.replace(tmp, self.reserve)
        except OSError:
            pass

    def _check_file(self) -> None:
        # An empty file would silently become a new, empty store (sqlite treats 0 bytes as a new database):
        # refuse, since it almost always means the real store was truncated (a full disk, a bad copy).
        try:
            size = self.path.stat().st_size
        except FileNotFoundError:
            return
        if size == 0:
            raise StoreDamaged(f"{self.path} is empty (0 bytes): the job store was truncated or not copied, and "
                               "starting would silently lose all job history. Restore it from a backup, or delete it "
                               f"(rm {self.path}) to start with an empty store.")

    def storage_error(self, exc: BaseException):
        msg = str(exc)
        if isinstance(exc, (sqlite3.IntegrityError, sqlite3.ProgrammingError, sqlite3.InterfaceError)):
            return None  # a bug or a constraint, not the store being unavailable: re-raise as it is
        if "full" in msg:
            self._full_until = time.monotonic() + 2.0
            return QueueUnavailable(f"the job store's disk is full ({self.path.parent}): new jobs are refused and "
                                    "running jobs pause until space is freed; finished jobs stay readable", full=True)
        if "locked" in msg or "busy" in msg:
            return QueueUnavailable(f"the job store is busy ({msg})")
        return QueueUnavailable(f"the job store {self.path} failed ({msg})")

    def check(self) -> str | None:
        # quick_check reads every page (not the index-to-table cross checks of integrity_check): damage inside
        # the file that the header check at open cannot see, which would otherwise show up job by job as 503s
        try:
            rows = [r[0] for r in self._db().execute("PRAGMA quick_check(5)").fetchall()]
        except sqlite3.DatabaseError as exc:
            rows = [str(exc)]
        if rows == ["ok"]:
            return None
        return (f"{self.path} is damaged ({'; '.join(rows)[:300]}): jobs stored in the damaged pages cannot be "
                "read; restore the store from a backup, or move it aside to start with an empty one")

    def housekeeping(self) -> None:
        # copy committed pages from the log into the database without blocking readers or writers (PASSIVE);
        # a no-op when there is nothing new
        self._db().execute("PRAGMA wal_checkpoint(PASSIVE)").fetchone()

    def doorbell(self, role: str | None = None):
        from ..doorbell import LocalDoorbell

        return LocalDoorbell(self.path, role)

    def writable(self) -> str | None:
        if time.monotonic() < self._full_until:
            return "the job store's disk is full"
        try:
            st = os.statvfs(self.path.parent)
        except OSError as exc:
            return f"the job store's directory is not accessible ({exc})"
        if st.f_bavail * st.f_frsize < MIN_FREE_BYTES:
            return (f"the job store's disk is full ({st.f_bavail * st.f_frsize // 1024} KiB free in "
                    f"{self.path.parent}, need {MIN_FREE_BYTES // 1024} KiB)")
        return None

    # ------------------------------------------------------------ connections
    def _db(self) -> sqlite3.Connection:
        db = getattr(self._local, "db", None)
        if db is None or getattr(self._local, "pid", None) != os.getpid():
            db = sqlite3.connect(self.path, timeout=self.busy_timeout_ms / 1000, isolation_level=None)
            db.execute(f"PRAGMA page_size = {PAGE_SIZE}")  # before anything creates the file; else ignored
            db.execute(f"PRAGMA busy_timeout = {int(self.busy_timeout_ms)}")
            db.execute("PRAGMA journal_mode = WAL")
            db.execute("PRAGMA synchronous = FULL")
            db.execute("PRAGMA foreign_keys = OFF")
            # The API checkpoints the log in the background (`housekeeping`); a worker's commit checkpoints only
            # past WAL_BYTES (no API running), instead of every 1,000 pages (4 MiB of 4 KiB pages, a few dozen
            # tiles), which stalled the commit that crossed it by a checkpoint's copy and fsync.
            (page,) = db.execute("PRAGMA page_size").fetchone()
            db.execute(f"PRAGMA wal_autocheckpoint = {WAL_BYTES // page}")
            self._local.db = db
            self._local.sync = "FULL"
            self._local.pid = os.getpid()
        return db

    @contextmanager
    def _tx(self, when_full: bool = False, durable: bool = True) -> Iterator[sqlite3.Connection]:
        # Below MIN_FREE_BYTES only `when_full` transactions run (cancel, delete: what frees space); the rest
        # fail before they start, so a nearly full disk never ends a write half-way.
        #
        # `durable` transactions (what a user did: a job stored, cancelled, deleted) are fsynced before they
        # return (synchronous=FULL).  The tile path (leases, heartbeats, results, failures) is not
        # (synchronous=NORMAL): a power cut may roll back its last commits, never a job, and what it rolls back
        # is a tile whose lease then expires and which renders again to the same bits.  An fsync per batch was
        # most of a batch's store time; the next durable commit, of any process, syncs them with it.
        if not when_full:
            full = self.writable()
            if full:
                raise QueueUnavailable(f"{full}: new jobs are refused and running jobs pause until space is "
                                       "freed; finished jobs stay readable", full=True)
        db = self._db()
        sync = "FULL" if durable else "NORMAL"
        if self._local.sync != sync:
            db.execute(f"PRAGMA synchronous = {sync}")
            self._local.sync = sync
        # The threads of one process take turns on a lock of their own before they ask SQLite for its write
        # lock.  SQLite's busy handler polls with growing sleeps and no order among the waiters, so under a
        # burst (16 clients posting at once) one thread could lose every poll for the whole busy timeout and
        # answer 503 while the others kept committing; threads blocked on a lock are woken as it is released,
        # with no poll to lose.  The busy timeout then only covers waiting for other processes (the workers).
        writer = _writer_lock(self._real_path)
        if not writer.acquire(timeout=WRITER_WAIT_S):
            raise QueueUnavailable(f"the job store is busy: this process's writers queued longer than "
                                   f"{WRITER_WAIT_S:g} s for it")
        try:
            db.execute("BEGIN IMMEDIATE")
            try:
                yield db
            except BaseException:
                if db.in_transaction:  # SQLite may already have rolled back (disk full, I/O error)
                    db.execute("ROLLBACK")
                raise
            else:
                try:
                    db.execute("COMMIT")
                except sqlite3.DatabaseError:
                    if db.in_transaction:
                        db.execute("ROLLBACK")
                    raise
        finally:
            writer.release()

    def close(self) -> None:
        db = getattr(self._local, "db", None)
        if db is not None:
            db.close()
            self._local.db = None

    # ------------------------------------------------------------ helpers (inside a transaction)
    @staticmethod
    def _event(db: sqlite3.Connection, job_id: str, kind: str, data: dict[str, Any], t: float) -> int:
        (seq,) = db.execute(
            "UPDATE jobs SET next_event = next_event + 1 WHERE id = ? RETURNING next_event", (job_id,)
        ).fetchone()
        db.execute(
            "INSERT INTO events (job_id, seq, kind, data, created_at) VALUES (?, ?, ?, ?, ?)",
            (job_id, seq, kind, json.dumps(data, separators=(",", ":")), t),
        )
        return seq

    def _finish_job(self, db: sqlite3.Connection, job_id: str, status: str, error: str | None, t: float) -> bool:
        row = db.execute(
            "UPDATE jobs SET status = ?, error = ?, finished_at = ? WHERE id = ? AND status IN ('queued', 'running') "
            "RETURNING tiles_done, tiles_total, rays, samples",
            (status, error, t, job_id),
        ).fetchone()
        if row is None:
            return False
        db.execute(
            "UPDATE tiles SET state = 'cancelled', lease_id = NULL, lease_owner = NULL, lease_expires = NULL "
            "WHERE job_id = ? AND state IN ('queued', 'leased')",
            (job_id,),
        )
        self._event(db, job_id, "final", final_event(status, error, *row), t)
        return True

    @staticmethod
    def _hear(db: sqlite3.Connection, t: float, lease_seconds: float) -> None:
        # a worker's call at t: a silence before it longer than its share of the lease (a full disk, every
        # process stopped) does not count against the leases held (base.py, "Outages").
        #
        # The call is written down only while some tile is leased: with none there is nothing a silence could
        # expire, and the lease that ends it writes the time itself (_started).  So the idle workers' polls of an
        # idle service write nothing, where each used to commit a page to the log (every few hundred
        # milliseconds, day and night, each copied again into the database by the API's checkpoint).
        try:
            row = db.execute("SELECT t FROM heard WHERE id = 0").fetchone()
        except sqlite3.OperationalError as exc:  # a store opened read-only on a full disk, from before the table
            if "no such table" not in str(exc):
                raise
            db.execute(HEARD_TABLE)
            row = None
        if row is not None:
            lost = t - row[0] - lease_seconds / SILENCE_SHARE
            if lost > 0:
                db.execute("UPDATE tiles SET lease_expires = lease_expires + ? WHERE state = 'leased'", (lost,))
            if db.execute("SELECT 1 FROM tiles WHERE state = 'leased' LIMIT 1").fetchone() is None:
                return
        SQLiteQueue._heard(db, t)

    @staticmethod
    def _heard(db: sqlite3.Connection, t: float) -> None:
        # write down a worker's call at t (the latest of the calls written wins)
        db.execute("INSERT INTO heard (id, t) VALUES (0, ?) ON CONFLICT (id) DO UPDATE SET t = MAX(t, excluded.t)",
                   (t,))

    def _poison(self, db: sqlite3.Connection, job_id: str, idx: int, attempts: int, why: str, t: float) -> None:
        self._finish_job(db, job_id, "failed", f"poison tile {idx}: {why} ({attempts} attempts)", t)

    # ------------------------------------------------------------ jobs
    @staticmethod
    def _check_limits(db: sqlite3.Connection, limits: dict | None, jobs: int, pixels: int, what: str) -> None:
        if not limits:
            return
        n, px = db.execute(
            "SELECT COUNT(*), COALESCE(SUM(width * height), 0) FROM jobs WHERE status IN ('queued', 'running')"
        ).fetchone()
        if "max_queued_jobs" in limits and n + jobs > limits["max_queued_jobs"]:
            more = f", the batch adds {jobs}" if what == "batch" else ""
            raise QueueFull("max_queued_jobs", f"the queue is full: {n} jobs queued or running{more} "
                            f"(limit max_queued_jobs={limits['max_queued_jobs']}); retry later")
        if "max_queued_pixels" in limits and px + pixels > limits["max_queued_pixels"]:
            raise QueueFull("max_queued_pixels", f"the queue is full: {px} pixels queued or running, this {what} "
                            f"adds {pixels} (limit max_queued_pixels={limits['max_queued_pixels']}); retry later")

    def _insert_job(self, db: sqlite3.Connection, t: float, job_id: str, job: NewJob) -> None:
        total = len(job.tiles)
        (seq,) = db.execute(
            "INSERT INTO jobs (id, name, status, priority, created_at, width, height, tile_size, tiles_total, "
            "batch_id, scene_json, meta, max_samples) VALUES (?, ?, 'queued', ?, ?, ?, ?, ?, ?, ?, '', ?, ?) "
            "RETURNING seq",
            (job_id, job.name, job.priority, t, job.width, job.height, job.tile_size, total, job.batch_id,
             json.dumps(job.meta or {}), int(job.max_samples)),
        ).fetchone()
        db.execute("INSERT INTO scenes (job_id, scene_json) VALUES (?, ?)", (job_id, job.scene_json))
        db.executemany(
            "INSERT INTO tiles (job_id, idx, x0, y0, x1, y1, state, priority, job_seq) "
            "VALUES (?, ?, ?, ?, ?, ?, 'queued', ?, ?)",
            ((job_id, d["index"], d["x0"], d["y0"], d["x1"], d["y1"], job.priority, seq) for d in job.tiles),
        )
        self._event(db, job_id, "state", queued_event(total), t)
        if not total:
            self._finish_job(db, job_id, "done", None, t)

    def create_job(self, job_id: str, job: NewJob, limits=None) -> JobRecord:
        t = now()
        with self._tx() as db:
            self._check_limits(db, limits, 1, job.pixels, "job")
            self._insert_job(db, t, job_id, job)
        return self.get_job(job_id)

    def create_batch_jobs(self, batch_id, jobs, meta=None, limits=None) -> list[str]:
        t = now()
        with self._tx() as db:  # one transaction: every job and the batch, or nothing
            self._check_limits(db, limits, len(jobs), sum(job.pixels for _, job in jobs), "batch")
            for job_id, job in in_batch(batch_id, jobs):
                self._insert_job(db, t, job_id, job)
            ids = [job_id for job_id, _ in jobs]
            db.execute("INSERT INTO batches (id, created_at, job_ids, meta) VALUES (?, ?, ?, ?)",
                       (batch_id, t, json.dumps(ids), json.dumps(meta or {})))
        return ids

    def get_job(self, job_id: str) -> JobRecord | None:
        return _job(self._db().execute(f"SELECT {_JOB_COLS} FROM jobs WHERE id = ?", (job_id,)).fetchone())

    def get_scene_json(self, job_id: str) -> str | None:
        row = self._db().execute(_SCENE_OF_JOB, (job_id,)).fetchone()
        return None if row is None else row[0]

    def list_jobs(self, status=None, batch_id=None, limit=50, offset=0):
        where, args = [], []
        if status:
            where.append("status = ?")
            args.append(status)
        if batch_id:
            where.append("batch_id = ?")
            args.append(batch_id)
        w = ("WHERE " + " AND ".join(where)) if where else ""
        db = self._db()
        rows = db.execute(f"SELECT {_JOB_COLS} FROM jobs {w} ORDER BY seq DESC LIMIT ? OFFSET ?",
                          (*args, limit, offset)).fetchall()
        (total,) = db.execute(f"SELECT COUNT(*) FROM jobs {w}", args).fetchone()
        return [_job(r) for r in rows], total

    def cancel_job(self, job_id: str) -> JobRecord | None:
        with self._tx(when_full=True) as db:
            self._finish_job(db, job_id, "cancelled", None, now())
        return self.get_job(job_id)

    def fail_job(self, job_id: str, error: str) -> None:
        with self._tx() as db:
            self._finish_job(db, job_id, "failed", error, now())

    def delete_job(self, job_id: str) -> bool:
        with self._tx(when_full=True) as db:
            row = db.execute("SELECT status FROM jobs WHERE id = ?", (job_id,)).fetchone()
            if row is None or row[0] not in ("done", "failed", "cancelled"):
                return False
            for table in ("tiles", "results", "states", "events", "scenes"):
                db.execute(f"DELETE FROM {table} WHERE job_id = ?", (job_id,))
            db.execute("DELETE FROM jobs WHERE id = ?", (job_id,))
        return True

    def set_job_meta(self, job_id: str, key: str, value: Any) -> None:
        with self._tx() as db:
            row = db.execute("SELECT meta FROM jobs WHERE id = ?", (job_id,)).fetchone()
            if row is None:
                return
            meta = json.loads(row[0] or "{}")
            meta[key] = value
            db.execute("UPDATE jobs SET meta = ? WHERE id = ?", (json.dumps(meta), job_id))

    def status_counts(self) -> dict[str, int]:
        rows = self._db().execute("SELECT status, COUNT(*) FROM jobs GROUP BY status").fetchall()
        return {s: n for s, n in rows}

    def tiles_done_since(self, t: float) -> int:
        (n,) = self._db().execute("SELECT COUNT(*) FROM events WHERE kind = 'tile' AND created_at >= ?", (t,)).fetchone()
        return n

    def queued_tiles(self) -> int:
        (n,) = self._db().execute(
            "SELECT COUNT(*) FROM tiles WHERE state IN ('queued', 'leased') AND (state = 'queued' OR lease_expires < ?)",
            (now(),),
        ).fetchone()
        return n

    # ------------------------------------------------------------ tiles
    def lease(self, worker_id: str, lease_seconds: float) -> Lease | None:
        t = now()
        lease_id = uuid.uuid4().hex
        with self._tx(durable=False) as db:
            self._hear(db, t, lease_seconds)
            for job_id, idx, attempts, error in db.execute(
                "SELECT job_id, idx, attempts, error FROM tiles WHERE state = 'leased' AND lease_expires < ? "
                "AND attempts >= ?",
                (t, self.max_attempts),
            ).fetchall():
                self._poison(db, job_id, idx, attempts, f"lease expired, last error: {error or 'worker lost'}", t)
            row = db.execute(
                "UPDATE tiles SET state = 'leased', lease_id = ?, lease_owner = ?, lease_expires = ?, "
                "attempts = attempts + 1 WHERE rowid = (SELECT rowid FROM tiles WHERE state IN ('queued', 'leased') "
                "AND (state = 'queued' OR lease_expires < ?) ORDER BY priority DESC, job_seq, pass, idx LIMIT 1) "
                "RETURNING job_id, idx, x0, y0, x1, y1, attempts, lease_expires, pass",
                (lease_id, worker_id, t + lease_seconds, t),
            ).fetchone()
            if row is None:
                return None
            job_id = row[0]
            job = self._started(db, job_id, t)
        return self._lease_of(lease_id, job_id, row[1:], job)

    def _started(self, db: sqlite3.Connection, job_id: str, t: float) -> tuple:
        # the (name, status, revision) of a job one of whose tiles was just leased: a queued job starts running
        job = db.execute("SELECT name, status, revision FROM jobs WHERE id = ?", (job_id,)).fetchone()
        self._heard(db, t)  # a tile is leased from now: a silence from here on counts against it (_hear)
        if job[1] == "queued":
            db.execute("UPDATE jobs SET status = 'running', started_at = ?, limit_from = COALESCE(limit_from, ?) "
                       "WHERE id = ?", (t, t, job_id))
            self._event(db, job_id, "state", running_event(), t)
        return job

    def _lease_of(self, lease_id: str, job_id: str, r, job) -> Lease:
        # the Lease of tile row r = (idx, x0, y0, x1, y1, attempts, lease_expires, pass) of a job (name, _, revision)
        return Lease(lease_id, job_id, r[0], r[1], r[2], r[3], r[4], r[5], r[6], job[0], self.get_scene_json,
                     pass_no=r[7], revision=job[2], read_state=self.tile_state)

    def lease_more(self, worker_id: str, lease_seconds: float, job_id: str, n: int) -> list[Lease]:
        t = now()
        out: list[Lease] = []
        if n <= 0:
            return out
        with self._tx(durable=False) as db:
            self._hear(db, t, lease_seconds)
            status = db.execute("SELECT status FROM jobs WHERE id = ?", (job_id,)).fetchone()
            if status is None or status[0] not in ("queued", "running"):
                return out
            # leasable as in `lease`; an expired tile out of attempts is left for `lease` to poison
            idxs = db.execute(
                "SELECT idx FROM tiles WHERE job_id = ? AND (state = 'queued' OR (state = 'leased' AND "
                "lease_expires < ? AND attempts < ?)) ORDER BY pass, idx LIMIT ?",
                (job_id, t, self.max_attempts, int(n))).fetchall()
            rows = []
            for (idx,) in idxs:
                lease_id = uuid.uuid4().hex
                rows.append((lease_id, db.execute(
                    "UPDATE tiles SET state = 'leased', lease_id = ?, lease_owner = ?, lease_expires = ?, "
                    "attempts = attempts + 1 WHERE job_id = ? AND idx = ? "
                    "RETURNING idx, x0, y0, x1, y1, attempts, lease_expires, pass",
                    (lease_id, worker_id, t + lease_seconds, job_id, idx)).fetchone()))
            if rows:
                job = self._started(db, job_id, t)
                out = [self._lease_of(lid, job_id, r, job) for lid, r in rows]
        return out

    def heartbeat(self, lease_id: str, lease_seconds: float) -> bool:
        return self.heartbeat_many([lease_id], lease_seconds)[0]

    def heartbeat_many(self, lease_ids: list[str], lease_seconds: float) -> list[bool]:
        with self._tx(durable=False) as db:
            t = now()
            self._hear(db, t, lease_seconds)
            return [db.execute("UPDATE tiles SET lease_expires = ? WHERE lease_id = ? AND state = 'leased'",
                               (t + lease_seconds, i)).rowcount == 1 for i in lease_ids]

    def complete(self, lease_id: str, result: bytes, *, rays: int, samples: int, data: dict | None = None,
                 state: bytes | None = None, more: bool = False, settled: float | None = None) -> Completion:
        return self.complete_many([TileDone(lease_id, result, rays, samples, data, state, more, settled)])[0]

    def complete_many(self, items: list) -> list[Completion]:
        t = now()
        with self._tx(durable=False) as db:  # a batch is stored whole or not at all
            return self._complete_batch(db, [as_done(it) for it in items], t)

    def _complete_batch(self, db: sqlite3.Connection, items: list[TileDone], t: float) -> list[Completion]:
        # Complete a worker's batch of (tile, pass)es inside the transaction `db`, as completing them one after
        # another would, in a fixed number of statements: a tile completion's own statements (its lease, its job's
        # row read and updated twice, its result, state and event) were most of a tile pass's cost beyond its
        # samples (bench/RESULTS.md, section service, "Where the job's time goes").  Its tiles are read in one
        # query, its job rows once, and written back once per job; the rows of each table in one executemany.
        if not items:
            return []
        marks = ", ".join("?" * len(items))
        held = {r[0]: r[1:] for r in db.execute(
            "SELECT lease_id, job_id, idx, x0, y0, x1, y1, attempts, pass FROM tiles WHERE state = 'leased' AND "
            f"lease_id IN ({marks})", [it.lease_id for it in items])}
        jobs: dict[str, dict] = {}
        out: list[Completion] = []
        tile_rows, results, states, events = [], [], [], []
        for it in items:
            row = held.pop(it.lease_id, None)  # (a lease named twice is completed once)
            job_id = row[0] if row else None
            j = jobs.get(job_id) if row else None
            if row is not None and j is None:
                j = jobs[job_id] = self._batch_job(db, job_id, t)
            if row is None or j["finished"]:  # (a job finished by an earlier tile of the batch cancelled the rest)
                out.append(Completion(False))
                continue
            _, idx, x0, y0, x1, y1, attempts, done_pass = row
            j["rays"] += it.rays
            j["samples"] += it.samples
            j["passes"] = max(j["passes"], done_pass + 1)
            stop = j["stop"]
            again = bool(it.more) and (stop is None or done_pass < stop)
            # its next pass: a new lease from the queue, with fresh attempts and no longer settled; or done
            # (settled: what a continue leaves it done at; a tile a time limit ends wanted more, and says None)
            tile_rows.append((it.rays, it.samples, "queued" if again else "done", int(again), int(again),
                              None if it.more else it.settled, job_id, idx))
            results.append((job_id, idx, it.result))
            if it.state is not None:
                states.append((job_id, idx, it.state))
            j["done"] += not again
            j["seq"] += 1
            ev = TileEvent(index=idx, x0=x0, y0=y0, x1=x1, y1=y1, attempts=attempts, rays=it.rays,
                           samples=it.samples, tiles_done=j["done"], tiles_total=j["total"], job_rays=j["rays"],
                           job_samples=j["samples"], elapsed=t - (j["started"] or t), pass_no=done_pass, more=again,
                           max_samples=j["max_samples"])
            events.append((job_id, j["seq"], "tile", json.dumps(ev.data(it.data), separators=(",", ":")), t))
            finished = j["done"] >= j["total"]
            j["finished"] = finished
            out.append(Completion(True, finished))
        # attempts: a tile queued for its next pass starts it with fresh ones
        db.executemany(
            "UPDATE tiles SET lease_id = NULL, lease_owner = NULL, lease_expires = NULL, rays = rays + ?, "
            "samples = samples + ?, error = NULL, state = ?, pass = pass + ?, "
            "attempts = CASE WHEN ? THEN 0 ELSE attempts END, settled = ? "
            "WHERE job_id = ? AND idx = ?", tile_rows)
        # an upsert, not INSERT OR REPLACE: a tile's next pass rewrites its row where it is, where a replace deletes
        # the row (freeing its overflow pages, its index entry) and inserts it anew, about a fifth more per tile pass
        for table, rows in (("results", results), ("states", states)):
            db.executemany(f"INSERT INTO {table} (job_id, idx, data) VALUES (?, ?, ?) "
                           "ON CONFLICT (job_id, idx) DO UPDATE SET data = excluded.data", rows)
        db.executemany("UPDATE jobs SET rays = ?, samples = ?, passes = ?, tiles_done = ?, next_event = ? WHERE id = ?",
                       [(j["rays"], j["samples"], j["passes"], j["done"], j["seq"], job_id) for job_id, j in jobs.items()])
        db.executemany("INSERT INTO events (job_id, seq, kind, data, created_at) VALUES (?, ?, ?, ?, ?)", events)
        for job_id, j in jobs.items():
            if j["finished"]:
                self._finish_job(db, job_id, "done", None, t)
        return out

    @staticmethod
    def _batch_job(db: sqlite3.Connection, job_id: str, t: float) -> dict:
        # what a batch's completion reads of a tile's job, once per job and batch; a time limit that is up ends its
        # refinement here (base.py, "Passes": no refinement pass starts any more, tiles waiting for one keep what
        # they have), before any of the batch's tiles is queued for another pass
        rays, samples, passes, done, total, seq, started, meta, stop, limit_from, max_samples = db.execute(
            "SELECT rays, samples, passes, tiles_done, tiles_total, next_event, started_at, meta, stop_pass, "
            "limit_from, max_samples FROM jobs WHERE id = ?", (job_id,)).fetchone()
        limit = json.loads(meta or "{}").get("time_limit")
        if limit and stop is None and t - (limit_from or started or t) >= limit:
            stop = 0
            db.execute("UPDATE jobs SET stop_pass = ? WHERE id = ?", (stop, job_id))
            done += db.execute("UPDATE tiles SET state = 'done', pass = pass - 1 WHERE job_id = ? AND "
                               "state = 'queued' AND pass > ?", (job_id, stop)).rowcount
        return {"rays": rays, "samples": samples, "passes": passes, "done": done, "total": total, "seq": seq,
                "started": started, "stop": stop, "max_samples": max_samples, "finished": False}

    def continue_job(self, job_id, scene_json, meta, limits=None, max_samples=None, target=None):
        t = now()
        with self._tx() as db:
            row = db.execute("SELECT status, meta, width, height FROM jobs WHERE id = ?", (job_id,)).fetchone()
            if row is None or row[0] != "done" or not json.loads(row[1] or "{}").get("passes"):
                return None
            self._check_limits(db, limits, 1, row[2] * row[3], "job")
            db.execute("INSERT OR REPLACE INTO scenes (job_id, scene_json) VALUES (?, ?)", (job_id, scene_json))
            (rev,) = db.execute(
                "UPDATE jobs SET status = 'running', finished_at = NULL, error = NULL, meta = ?, revision = revision + 1, "
                "tiles_done = 0, stop_pass = NULL, limit_from = ?, scene_json = '', max_samples = COALESCE(?, max_samples) "
                "WHERE id = ? RETURNING revision",
                (json.dumps(meta), t, max_samples, job_id)).fetchone()
            settled = "" if target is None else " AND (settled IS NULL OR settled > ?)"  # the others stay done
            queued = db.execute("UPDATE tiles SET state = 'queued', pass = pass + 1, attempts = 0, lease_id = NULL, "
                                "lease_owner = NULL, lease_expires = NULL WHERE job_id = ?" + settled,
                                (job_id,) if target is None else (job_id, float(target))).rowcount
            db.execute("UPDATE jobs SET tiles_done = tiles_total - ? WHERE id = ?", (queued, job_id))
            self._event(db, job_id, "state", running_event(rev), t)
            if not queued:  # every tile settled at the new target: done as it is
                self._finish_job(db, job_id, "done", None, t)
        return self.get_job(job_id)

    def tile_state(self, job_id: str, index: int) -> bytes | None:
        row = self._db().execute("SELECT data FROM states WHERE job_id = ? AND idx = ?", (job_id, index)).fetchone()
        return bytes(row[0]) if row else None

    def fail(self, lease_id: str, error: str) -> None:
        t = now()
        with self._tx(durable=False) as db:
            row = db.execute("SELECT job_id, idx, attempts FROM tiles WHERE lease_id = ? AND state = 'leased'",
                             (lease_id,)).fetchone()
            if row is None:
                return
            job_id, idx, attempts = row
            if attempts >= self.max_attempts:
                self._poison(db, job_id, idx, attempts, f"failed: {error}", t)
            else:
                db.execute("UPDATE tiles SET state = 'queued', lease_id = NULL, lease_owner = NULL, "
                           "lease_expires = NULL, error = ? WHERE lease_id = ?", (error, lease_id))

    def release(self, lease_id: str) -> None:
        with self._tx(durable=False) as db:
            db.execute("UPDATE tiles SET state = 'queued', lease_id = NULL, lease_owner = NULL, lease_expires = NULL, "
                       "attempts = MAX(attempts - 1, 0) WHERE lease_id = ? AND state = 'leased'", (lease_id,))

    def release_worker(self, worker_id: str, reason: str = "worker died") -> int:
        t = now()
        with self._tx(durable=False) as db:
            rows = db.execute("SELECT job_id, idx, attempts, lease_id FROM tiles WHERE lease_owner = ? AND state = 'leased'",
                              (worker_id,)).fetchall()
            for job_id, idx, attempts, lease_id in rows:
                if attempts >= self.max_attempts:
                    self._poison(db, job_id, idx, attempts, reason, t)
                else:
                    db.execute("UPDATE tiles SET state = 'queued', lease_id = NULL, lease_owner = NULL, "
                               "lease_expires = NULL, error = ? WHERE lease_id = ?", (reason, lease_id))
        return len(rows)

    def lease_owners(self) -> list[str]:
        rows = self._db().execute("SELECT DISTINCT lease_owner FROM tiles WHERE state = 'leased'").fetchall()
        return [r[0] for r in rows if r[0]]

    def tiles(self, job_id: str) -> list[TileInfo]:
        rows = self._db().execute(
            "SELECT t.idx, t.state, t.attempts, t.x0, t.y0, t.x1, t.y1, t.error, "
            "CASE WHEN r.idx IS NULL THEN 0 ELSE t.pass + (t.state = 'done') END "
            "FROM tiles t LEFT JOIN results r ON r.job_id = t.job_id AND r.idx = t.idx WHERE t.job_id = ? ORDER BY t.idx",
            (job_id,)).fetchall()
        return [TileInfo(*r) for r in rows]

    def tile_results(self, job_id: str) -> list[tuple[int, bytes]]:
        rows = self._db().execute("SELECT idx, data FROM results WHERE job_id = ? ORDER BY idx", (job_id,)).fetchall()
        return [(i, bytes(d)) for i, d in rows]

    def tile_result(self, job_id: str, index: int) -> bytes | None:
        row = self._db().execute("SELECT data FROM results WHERE job_id = ? AND idx = ?", (job_id, index)).fetchone()
        return bytes(row[0]) if row else None

    # ------------------------------------------------------------ events
    def events(self, job_id: str, after_seq: int = 0, limit: int = 100) -> list[Event]:
        rows = self._db().execute(
            "SELECT job_id, seq, kind, data, created_at, gid FROM events WHERE job_id = ? AND seq > ? "
            "ORDER BY seq LIMIT ?",
            (job_id, after_seq, limit),
        ).fetchall()
        return [Event(j, s, k, json.loads(d), c, g) for j, s, k, d, c, g in rows]

    def last_gid(self) -> int:
        (g,) = self._db().execute("SELECT COALESCE(MAX(gid), 0) FROM events").fetchone()
        return g

    def changed_jobs(self, after_gid: int, limit: int = 1000) -> tuple[list[str], int]:
        rows = self._db().execute(
            "SELECT job_id, gid FROM events WHERE gid > ? ORDER BY gid LIMIT ?", (after_gid, limit)
        ).fetchall()
        if not rows:
            return [], after_gid
        return sorted({r[0] for r in rows}), rows[-1][1]

    # ------------------------------------------------------------ batches
    def create_batch(self, batch_id: str, job_ids: list[str], meta: dict | None = None) -> None:
        with self._tx() as db:
            db.execute("INSERT INTO batches (id, created_at, job_ids, meta) VALUES (?, ?, ?, ?)",
                       (batch_id, now(), json.dumps(job_ids), json.dumps(meta or {})))

    def get_batch(self, batch_id: str) -> dict | None:
        row = self._db().execute("SELECT id, created_at, job_ids, meta FROM batches WHERE id = ?", (batch_id,)).fetchone()
        if row is None:
            return None
        return {"id": row[0], "created_at": row[1], "job_ids": json.loads(row[2]), "meta": json.loads(row[3])}
