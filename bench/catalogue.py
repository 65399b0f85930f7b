"""The run catalogue: one SQLite file (WAL mode, readable while a run writes) listing every run.

Each run has its metadata (start record), its files (log, .rrd), its outcome (stop record) and key results
(settle time, final angles, CoG). The log stays the source of truth: the catalogue can be rebuilt from logs.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import socket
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
    status            TEXT NOT NULL,          -- running | success | abort | fail | interrupted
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
# how a run can end; ``interrupted``: its session ended without a stop record (killed, crashed, power lost)
FINAL_STATUSES = ("success", "abort", "fail", "interrupted")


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
        if status not in FINAL_STATUSES:
            raise CatalogueError(f"run status must be one of {', '.join(FINAL_STATUSES)}, not {status!r}")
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

    # -- reconciling with the logs (the source of truth)
    def reconcile_stale(self) -> list[Reconciled]:
        """Runs left ``running`` whose session is gone (no process holds their log's writer lock) get the
        outcome their log records: its stop record if it has one, else ``interrupted``."""
        from emass.bench.log import reserve_path_of, writer_alive

        with self._lock:
            rows = self._db.execute(
                "SELECT run_id, log_path, start_json FROM runs WHERE status = 'running'"
            ).fetchall()
        stale: dict[str, list[str]] = {}
        here = socket.gethostname()
        for run_id, log_path, start_json in rows:
            host = (json.loads(start_json or "{}").get("host") or {}).get("hostname")
            if host not in (None, here):
                continue  # a session on another machine: its lock cannot be seen from here
            if not writer_alive(log_path):
                stale.setdefault(log_path, []).append(run_id)
                with contextlib.suppress(OSError):  # the free space a killed writer kept for itself
                    reserve_path_of(log_path).unlink()
        out: list[Reconciled] = []
        for log_path, run_ids in stale.items():
            out += self.reconcile_log(log_path, only=set(run_ids))
        return out

    def reconcile_log(self, log_path: str | Path, *, only: set[str] | None = None) -> list[Reconciled]:
        """Make the catalogue agree with one log whose session has ended: a run missing from the catalogue
        (its row could not be written) is added, a run still ``running`` gets the log's outcome."""
        outcomes = read_run_outcomes(log_path)
        with self._lock:
            known = {}
            for run_id in set(outcomes) | (only or set()):
                r = self._db.execute("SELECT status FROM runs WHERE run_id = ?", (run_id,)).fetchone()
                if r is not None:
                    known[run_id] = r[0]
        if only is not None:
            for run_id in only:
                outcomes.setdefault(run_id, RunOutcome(run_id, None, None, None, None, 0))
        out: list[Reconciled] = []
        for run_id, oc in outcomes.items():
            if only is not None and run_id not in only:
                continue
            status_now = known.get(run_id)
            if status_now not in (None, "running"):
                continue
            if status_now is None:
                if oc.start is None:
                    continue
                self.begin_run(**_row_from_start(oc.start, str(log_path), oc.start_offset or 0))
            status, reason, stop, results = oc.final(str(log_path))
            with self._tx() as db:  # only a run still running: a session that just ended keeps its own
                db.execute(
                    "UPDATE runs SET status=?, reason=?, stopped_wall=?, log_offset_end=?, stop_json=?,"
                    " settle_time_s=?, final_angle1_deg=?, final_angle2_deg=?, cog_x_m=?, cog_y_m=?"
                    " WHERE run_id=? AND status='running'",
                    (
                        status,
                        reason,
                        stop.get("stopped_wall") or _now_iso(),
                        oc.end_offset,
                        json.dumps(stop, default=str),
                        *[results.get(k) for k in RESULT_COLUMNS],
                        run_id,
                    ),
                )
            out.append(Reconciled(run_id, status_now is None, status, reason))
        return out


@dataclass(slots=True)
class Reconciled:
    """A catalogue row made to agree with its log."""

    run_id: str
    added: bool  # the row was missing (the catalogue could not be written when the run started)
    status: str
    reason: str


@dataclass(slots=True)
class RunOutcome:
    """What a log says of one run: its start and stop records and where its records end."""

    run_id: str
    start: dict[str, Any] | None
    start_offset: int | None
    stop: dict[str, Any] | None
    last_wall_ns: int | None
    end_offset: int
    last_event: str | None = None
    damage: str | None = None

    def final(self, log_path: str) -> tuple[str, str, dict[str, Any], dict[str, float | None]]:
        """(status, reason, stop record, results) for the catalogue."""
        if self.stop is not None:
            st = self.stop
            angles = st.get("final_angles_deg") or (None, None)
            cog = st.get("cog_m") or (None, None)
            results = {
                "settle_time_s": st.get("settle_time_s"),
                "final_angle1_deg": angles[0],
                "final_angle2_deg": angles[1],
                "cog_x_m": cog[0],
                "cog_y_m": cog[1],
            }
            status = st.get("status") if st.get("status") in FINAL_STATUSES else "fail"
            return status, str(st.get("reason") or ""), {**st, "reconciled_from_log": True}, results
        if self.start is None:
            reason = f"its log {log_path} is missing or has no record of the run"
            last = None
        else:
            last = _iso(self.last_wall_ns) if self.last_wall_ns else None
            reason = (
                "the session ended without a stop record (killed, crashed or power lost); "
                f"the run's last logged record is from {last}"
                + (f" (last event {self.last_event})" if self.last_event else "")
            )
        if self.damage:
            reason += f"; the log is damaged: {self.damage}"
        stop = {"status": "interrupted", "reason": reason, "stopped_wall": last, "reconciled_from_log": True}
        return "interrupted", reason, stop, {}


def read_run_outcomes(log_path: str | Path) -> dict[str, RunOutcome]:
    """One pass over a log (damaged stretches skipped): each run's start, stop and last record."""
    from emass.bench.log import FIXED_LEN_V1, REC_HDR_LEN, LogReader, RecordKind

    out: dict[str, RunOutcome] = {}
    try:
        reader = LogReader(log_path, resync=True)
        current: RunOutcome | None = None
        for rec in reader:
            end = rec.offset + REC_HDR_LEN + FIXED_LEN_V1 + len(rec.data)
            if rec.kind == RecordKind.EVENT:
                try:
                    ev = rec.event()
                except ValueError:
                    ev = {}
                name = ev.get("event")
                if name == "run_start" and ev.get("run_id"):
                    current = RunOutcome(str(ev["run_id"]), ev, rec.offset, None, rec.wall_ns, end)
                    out[current.run_id] = current
                    continue
                if current is not None and name == "run_stop" and ev.get("run_id") == current.run_id:
                    current.stop = ev
                    current.last_wall_ns, current.end_offset = rec.wall_ns, end
                    current = None
                    continue
                if current is not None and name:
                    current.last_event = str(name)
            if current is not None:
                current.last_wall_ns, current.end_offset = rec.wall_ns, end
        summary = reader.damage_summary()
        if summary and current is not None:
            current.damage = summary
    except (OSError, ValueError) as exc:  # no log, not a log: the runs say so
        for oc in out.values():
            oc.damage = oc.damage or str(exc)
    return out


def _row_from_start(start: dict[str, Any], log_path: str, offset: int) -> dict[str, Any]:
    dev = start.get("device") or {}
    scen = start.get("scenario") or {}
    return dict(
        run_id=start["run_id"],
        session_id=start.get("session_id") or "",
        kind=start.get("kind") or "scenario",
        started_wall=start.get("started_wall") or _now_iso(),
        log_path=log_path,
        log_offset_start=offset,
        start=start,
        scenario=scen.get("id") if isinstance(scen, dict) else None,
        law=None,
        operator_note=start.get("operator_note"),
        backend=start.get("backend"),
        port=start.get("port"),
        firmware_version=f"{dev['firmware']}+{dev['build_hash']}" if dev.get("firmware") else None,
        protocol_version=f"{dev['protocol']}.{dev['protocol_minor']}" if "protocol" in dev else None,
        plan=start.get("plan"),
        plan_step=start.get("plan_step"),
    )


def _iso(wall_ns: int) -> str:
    return _dt.datetime.fromtimestamp(wall_ns / 1e9, _dt.UTC).isoformat(timespec="milliseconds")


def _now_iso() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds")


def reconcile(data_dir: str | Path) -> list[Reconciled]:
    """Mark the stale runs of a catalogue (the catalogue readers call it first); best effort: a catalogue
    that cannot be written (read-only media, locked) is left as it is."""
    path = Path(data_dir)
    path = path / Catalogue.FILENAME if path.is_dir() else path
    if not path.exists():
        return []
    try:
        with sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=1.0) as db:
            if not db.execute("SELECT 1 FROM runs WHERE status = 'running' LIMIT 1").fetchall():
                return []
    except sqlite3.DatabaseError:
        return []
    try:
        cat = Catalogue(path)
    except CatalogueError:
        return []
    try:
        return cat.reconcile_stale()
    except CatalogueError:
        return []
    finally:
        cat.close()


def _row(r: sqlite3.Row) -> RunRow:
    d = dict(r)
    start = json.loads(d.pop("start_json") or "{}")
    stop_raw = d.pop("stop_json")
    return RunRow(**d, start=start, stop=json.loads(stop_raw) if stop_raw else None)
