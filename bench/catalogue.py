"""The run catalogue: one SQLite file (WAL mode, readable while a run writes) listing every run.

Each run has its metadata (start record), its files (log, .rrd), its outcome (stop record) and key results
(settle time, final angles, CoG). The log stays the source of truth: the catalogue can be rebuilt from logs.
"""

from __future__ import annotations

import json
import os
import sqlite3
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from emass.bench.errors import CatalogueError

SCHEMA_VERSION = 1

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS runs (
    number            INTEGER PRIMARY KEY AUTOINCREMENT,
    run_id            TEXT NOT NULL UNIQUE,
    session_id        TEXT NOT NULL,
    kind              TEXT NOT NULL,          -- scenario | neutral | custom | monitor | step | coil
    scenario          INTEGER,                -- SPEC §3.3 scenario id (1..4 motor I..IV, 0 custom, 5 neutral)
    law               INTEGER,                -- SPEC §3.3 law the device ran (SCENARIO_STATUS.law)
    started_wall      TEXT NOT NULL,          -- ISO 8601 UTC
    stopped_wall      TEXT,
    status            TEXT NOT NULL,          -- running | success | abort | fail
    reason            TEXT,
    operator_note     TEXT,
    backend           TEXT,
    port              TEXT,
    firmware_version  TEXT,
    protocol_version  TEXT,
    plan              TEXT,
    plan_step         INTEGER,
    log_path          TEXT NOT NULL,
    log_offset_start  INTEGER NOT NULL,
    log_offset_end    INTEGER,
    rrd_path          TEXT,
    settle_time_s     REAL,
    final_angle1_deg  REAL,
    final_angle2_deg  REAL,
    cog_x_m           REAL,
    cog_y_m           REAL,
    start_json        TEXT NOT NULL,          -- the full start record (parameters, config, scenario)
    stop_json         TEXT
);
CREATE INDEX IF NOT EXISTS runs_started ON runs(started_wall);
"""

RESULT_COLUMNS = ("settle_time_s", "final_angle1_deg", "final_angle2_deg", "cog_x_m", "cog_y_m")


@dataclass(slots=True)
class RunRow:
    """One catalogue row."""

    number: int
    run_id: str
    session_id: str
    kind: str
    scenario: int | None
    law: int | None
    started_wall: str
    stopped_wall: str | None
    status: str
    reason: str | None
    operator_note: str | None
    backend: str | None
    port: str | None
    firmware_version: str | None
    protocol_version: str | None
    plan: str | None
    plan_step: int | None
    log_path: str
    log_offset_start: int
    log_offset_end: int | None
    rrd_path: str | None
    settle_time_s: float | None
    final_angle1_deg: float | None
    final_angle2_deg: float | None
    cog_x_m: float | None
    cog_y_m: float | None
    start: dict[str, Any] = field(default_factory=dict)
    stop: dict[str, Any] | None = None

    def as_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def default_data_dir() -> Path:
    """``$EMASS_DATA_DIR``, else ``$XDG_DATA_HOME/emass``, else ``~/.local/share/emass``."""
    env = os.environ.get("EMASS_DATA_DIR")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_DATA_HOME")
    return (Path(xdg) if xdg else Path.home() / ".local" / "share") / "emass"


class Catalogue:
    """The runs database. Thread-safe (one connection, serialised by a lock); other processes may read it."""

    FILENAME = "runs.sqlite"

    def __init__(self, path: str | Path, *, readonly: bool = False) -> None:
        self.path = Path(path)
        if self.path.is_dir():
            self.path = self.path / self.FILENAME
        self._lock = threading.Lock()
        try:
            if readonly:
                if not self.path.exists():
                    raise CatalogueError(
                        f"no run catalogue at {self.path} (no run was recorded there yet; "
                        f"use --data-dir to point at another one)"
                    )
                self._db = sqlite3.connect(
                    f"file:{self.path}?mode=ro", uri=True, check_same_thread=False, timeout=5.0
                )
            else:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._db = sqlite3.connect(self.path, check_same_thread=False, timeout=5.0)
                # WAL: readers (emass runs list in another shell) never block the writer and vice versa
                self._db.execute("PRAGMA journal_mode=WAL")
                self._db.execute("PRAGMA synchronous=NORMAL")
                self._db.executescript(_SCHEMA)
                self._db.execute(
                    "INSERT OR IGNORE INTO meta VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),)
                )
                self._db.commit()
            self._db.row_factory = sqlite3.Row
        except sqlite3.DatabaseError as exc:
            raise CatalogueError(f"cannot open the run catalogue {self.path}: {exc}") from exc

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            try:
                with self._db:
                    yield self._db
            except sqlite3.DatabaseError as exc:
                raise CatalogueError(f"run catalogue {self.path}: {exc}") from exc

    def begin_run(
        self,
        *,
        run_id: str,
        session_id: str,
        kind: str,
        started_wall: str,
        log_path: str,
        log_offset_start: int,
        start: dict[str, Any],
        scenario: int | None = None,
        law: int | None = None,
        operator_note: str | None = None,
        backend: str | None = None,
        port: str | None = None,
        firmware_version: str | None = None,
        protocol_version: str | None = None,
        plan: str | None = None,
        plan_step: int | None = None,
        rrd_path: str | None = None,
    ) -> int:
        """Insert a run in state ``running``; returns its number."""
        with self._tx() as db:
            cur = db.execute(
                "INSERT INTO runs (run_id, session_id, kind, scenario, law, started_wall, status,"
                " operator_note, backend, port, firmware_version, protocol_version, plan, plan_step,"
                " log_path, log_offset_start, rrd_path, start_json)"
                " VALUES (?,?,?,?,?,?,'running',?,?,?,?,?,?,?,?,?,?,?)",
                (
                    run_id,
                    session_id,
                    kind,
                    scenario,
                    law,
                    started_wall,
                    operator_note,
                    backend,
                    port,
                    firmware_version,
                    protocol_version,
                    plan,
                    plan_step,
                    log_path,
                    log_offset_start,
                    rrd_path,
                    json.dumps(start, default=str),
                ),
            )
            return int(cur.lastrowid or 0)

    def finish_run(
        self,
        run_id: str,
        *,
        status: str,
        reason: str | None,
        stopped_wall: str,
        log_offset_end: int,
        stop: dict[str, Any],
        results: dict[str, float | None] | None = None,
        law: int | None = None,
    ) -> None:
        """Record a run's outcome; ``law``: the law the device reported running (kept as begun if None)."""
        if status not in ("success", "abort", "fail"):
            raise CatalogueError(f"run status must be success, abort or fail, not {status!r}")
        res = {k: (results or {}).get(k) for k in RESULT_COLUMNS}
        with self._tx() as db:
            cur = db.execute(
                "UPDATE runs SET status=?, reason=?, stopped_wall=?, log_offset_end=?, stop_json=?,"
                " settle_time_s=?, final_angle1_deg=?, final_angle2_deg=?, cog_x_m=?, cog_y_m=?,"
                " law=COALESCE(?, law) WHERE run_id=?",
                (
                    status,
                    reason,
                    stopped_wall,
                    log_offset_end,
                    json.dumps(stop, default=str),
                    *[res[k] for k in RESULT_COLUMNS],
                    law,
                    run_id,
                ),
            )
            if cur.rowcount != 1:
                raise CatalogueError(f"run {run_id} is not in the catalogue {self.path}")

    def list_runs(self, limit: int | None = None, status: str | None = None) -> list[RunRow]:
        q = "SELECT * FROM runs"
        args: list[Any] = []
        if status:
            q += " WHERE status = ?"
            args.append(status)
        q += " ORDER BY number DESC"
        if limit:
            q += " LIMIT ?"
            args.append(int(limit))
        with self._lock:
            rows = self._db.execute(q, args).fetchall()
        return [_row(r) for r in rows]

    def get_run(self, ident: str | int) -> RunRow:
        """A run by its number, its UUID, or a unique UUID prefix (at least 4 characters)."""
        s = str(ident).strip()
        if not s.isdigit() and len(s) < 4:
            raise CatalogueError(
                f"run id {s!r} is too short: give the run number or at least 4 characters of its UUID"
            )
        with self._lock:
            rows = []
            if s.isdigit() and len(s) < 8:
                rows = self._db.execute("SELECT * FROM runs WHERE number = ?", (int(s),)).fetchall()
            if not rows and len(s) >= 4:  # a UUID prefix (which may be all digits)
                rows = self._db.execute(
                    "SELECT * FROM runs WHERE run_id LIKE ? ORDER BY number", (s.lower() + "%",)
                ).fetchall()
        if not rows:
            raise CatalogueError(f"no run {s!r} in {self.path} (see `emass runs list`)")
        if len(rows) > 1:
            ids = ", ".join(r["run_id"][:8] for r in rows[:5])
            raise CatalogueError(f"run id {s!r} is ambiguous ({ids}...): give more characters")
        return _row(rows[0])

    def close(self) -> None:
        with self._lock:
            self._db.close()


def _row(r: sqlite3.Row) -> RunRow:
    d = dict(r)
    start = json.loads(d.pop("start_json") or "{}")
    stop_raw = d.pop("stop_json")
    return RunRow(**d, start=start, stop=json.loads(stop_raw) if stop_raw else None)
