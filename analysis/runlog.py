"""A run as the analysis needs it: logged coil commands, gate events, tilt and estimates on the device clock.

The bench log (``bench/docs/LOG_FORMAT.md``) is the source of truth; :func:`load_runs` reads it with the
format's record layout in one pass over the file and decodes each received frame with the protocol's
message classes (:func:`read_log_tables`: the columns of :func:`emass.bench.tables.read_tables`, which it is
tested against, at a fraction of the cost on hour-long logs; a damaged log or an irregular frame falls back
to the bench's own readers), and cuts out, for each run:

* the device-time window of the run (from the first RUNNING ``SCENARIO_STATUS``: ``device time - elapsed``,
  which is when the device executed RUN_SCENARIO, to the last record of the run);
* every change of the coil outputs in the link segment the run is in, from the segment start (a
  ``handshake`` event: the device clock's unwrapping restarts there) to the run's end: the ``COIL_RECORD``
  frames (SPEC §3.2.1; with the loss they show), or for an older device the ``COIL_STATE``s; re-simulation
  starts at the segment start with the magnets at rest where the device's estimates put them (they need not
  be the park positions), so that the state at the run's start follows from everything the coils did before
  (earlier runs of a plan, manual steps);
* the run's ``GATE_EVENT``, ``TILT_SAMPLE`` and ``MAGNET_STATE`` records.

All times here are device times in seconds (``device_us / 1e6``), the clock the coil driver stamps its
frames with: alignment with the simulation is by device time, never by host time.
"""

from __future__ import annotations

import json
import math
import struct
import zlib
from binascii import crc_hqx
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

import numpy as np
import pandas as pd
from cobs import cobs
from emass.bench.log import FIXED_LEN_V1, REC_HDR_LEN, SYNC, LogReader, RecordFlag, RecordKind, read_header
from emass.bench.tables import read_tables
from emass.protocol.errors import ConfigError
from emass.protocol.messages import TO_HOST, message_class
from emass.sim_backend.physics.config import load_config

from .errors import RunDataError

N_COILS = 32
DRIVERS = ("bidirectional", "unidirectional")
_TABLES = ("gate_events", "tilt", "coil_states", "magnet_states", "scenario_status", "events", "faults")
NO_DEVICE_TIME = -(2**63)
TAIL_S = 1.0
"""How much of the segment after a run's end is replayed with it."""


@dataclass(frozen=True, slots=True)
class DriverInfo:
    """The coil driver a run was made with, as the log tells it (never assumed).

    ``driver`` is ``"bidirectional"`` (H-bridges: HELLO_REPLY capability BIDIRECTIONAL) or
    ``"unidirectional"`` (one-way switches: a coil can only be switched on, so a positive current pulls
    magnet 1 and pushes magnet 2, ARCHITECTURE.md), or None when the log does not say (then the model
    config's ``drive.driver`` is used and :attr:`source` says so)."""

    driver: str | None
    source: str
    board: str | None = None
    capabilities: tuple[str, ...] = ()
    plant_config: str | None = None
    """The physics config the port URL named for a simulated/emulated plant (``config=PATH``), if any."""
    notes: tuple[str, ...] = ()

    def as_dict(self) -> dict[str, Any]:
        return {"driver": self.driver, "source": self.source, "board": self.board,
                "capabilities": list(self.capabilities), "plant_config": self.plant_config}


def _url_options(port: str) -> tuple[str, dict[str, str]]:
    parts = urlsplit(port)
    return parts.scheme, {k: v[-1] for k, v in parse_qs(parts.query, keep_blank_values=True).items()}


def driver_info(start: dict[str, Any]) -> DriverInfo:
    """The driver of a run from its ``run_start`` record: the HELLO_REPLY it logged (board, capabilities:
    BIDIRECTIONAL present or absent), cross-checked with the port URL's options (``sim://...
    bidirectional=0``, ``config=PATH`` whose ``drive.driver`` the plant used)."""
    dev = start.get("device") or {}
    port = str(start.get("port") or (start.get("config") or {}).get("port") or "")
    scheme, opts = _url_options(port) if "://" in port else ("", {})
    board = dev.get("board")
    caps = tuple(str(c) for c in dev.get("capabilities") or ())
    plant_cfg = opts.get("config") or None
    notes: list[str] = []
    url_driver: str | None = None
    if scheme == "sim" and "bidirectional" in opts:
        url_driver = "bidirectional" if opts["bidirectional"].lower() in ("1", "true", "yes", "on") \
            else "unidirectional"
    if plant_cfg:
        try:
            cfg_driver = load_config(plant_cfg).drive.driver
        except ConfigError as exc:  # a moved or edited file: the device's word decides
            notes.append(f"the plant config {plant_cfg} named by the port URL cannot be read ({exc})")
        else:
            if scheme == "sim" and url_driver is None:
                url_driver = cfg_driver
            elif scheme != "sim" and cfg_driver != "bidirectional":
                # an emulated board's plant: the firmware's pins decide, the config only clips
                notes.append(f"the plant config {plant_cfg} has drive.driver = {cfg_driver}")
    if dev and "capabilities" in dev:
        driver = "bidirectional" if "BIDIRECTIONAL" in caps else "unidirectional"
        source = (f"HELLO_REPLY of {board or 'the device'}: capability BIDIRECTIONAL "
                  f"{'present' if driver == 'bidirectional' else 'absent'}")
        if url_driver is not None and url_driver != driver:
            notes.append(f"the port URL ({port}) implies a {url_driver} driver, HELLO_REPLY a {driver} one: "
                         "HELLO_REPLY is used")
        return DriverInfo(driver, source, board, caps, plant_cfg, tuple(notes))
    if url_driver is not None:
        return DriverInfo(url_driver, f"port URL {port}", board, caps, plant_cfg, tuple(notes))
    return DriverInfo(None, "not in the log (no HELLO_REPLY recorded): the model config's drive.driver",
                      board, caps, plant_cfg, tuple(notes))


@dataclass
class RunLog:
    """One run cut out of a log, on the device clock (seconds)."""

    path: Path
    run_id: str
    start: dict[str, Any]
    stop: dict[str, Any] | None
    params: dict[str, float]
    segment_start_s: float
    """Device time of the first record of the link segment (the re-simulation starts here, at rest)."""
    run_start_s: float
    run_end_s: float
    replay_end_s: float
    """End of the replay: the run's end plus TAIL_S, with what the segment logged after the run (the coils
    that held the magnets until the session switched them off), so that settling is seen to its end."""
    initial_deg: tuple[float, float]
    """Magnet angles the device believed at the segment start (first MAGNET_STATE; park positions)."""
    coil_t_s: np.ndarray
    coil_a: np.ndarray
    """(K, 32) coil currents (A) from ``coil_t_s[k]`` on; the segment's COIL_STATE records up to run end."""
    gate_t_s: np.ndarray
    gate_index: np.ndarray
    gate_blocked: np.ndarray
    tilt_t_s: np.ndarray
    tilt_deg: np.ndarray
    """(N, 2) roll, pitch (deg) as the device reported them (IMU reading minus any tare)."""
    magnet_t_s: np.ndarray
    magnet_deg: np.ndarray
    """(N, 2) the device's gate-based estimates of the magnet angles (deg)."""
    magnet_flags: np.ndarray
    coil_state_gaps: int = 0
    anchor_t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Every GATE_EVENT of the segment up to the replay end (device time), with ``anchor_gate`` and
    ``anchor_blocked``: where the replay is re-anchored to what the gates saw (resim, ``anchored``)."""
    anchor_gate: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    anchor_blocked: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    """COIL_STATE frames lost on the link in the segment (counter gaps): the replay may miss a change."""
    coil_record_loss: RecordLoss | None = None
    """The coil record's missing changes in the segment (None: the log has no COIL_RECORD)."""
    notes: list[str] = field(default_factory=list)

    @property
    def label(self) -> str:
        number = self.start.get("number") or (self.stop or {}).get("number")
        return f"run {number} ({self.run_id[:8]})" if number else f"run {self.run_id[:8]}"

    @property
    def scenario(self) -> dict[str, Any]:
        return self.start.get("scenario") or {}

    @property
    def targets_deg(self) -> tuple[float, float] | None:
        sc = self.scenario
        t = sc.get("targets_deg")
        if isinstance(t, list | tuple) and len(t) == 2:
            return float(t[0]), float(t[1])
        if str(sc.get("scenario", "")).upper() == "NEUTRAL":  # back to the park positions (SPEC §3.3)
            return float(self.params.get("PARK_DEG_1", 90.0)), float(self.params.get("PARK_DEG_2", 270.0))
        return None

    @property
    def driver(self) -> DriverInfo:
        """The coil driver the run was made with (:func:`driver_info`)."""
        return driver_info(self.start)

    @property
    def duration_s(self) -> float:
        return self.run_end_s - self.run_start_s

    def summary(self) -> dict[str, Any]:
        return {
            "run_id": self.run_id,
            "log": str(self.path),
            "scenario": self.scenario.get("name") or self.scenario.get("scenario"),
            "law": self.scenario.get("law"),
            "status": (self.stop or {}).get("status"),
            "result": (self.stop or {}).get("result"),
            "run_start_device_s": self.run_start_s,
            "duration_s": self.duration_s,
            "gate_events": int(len(self.gate_t_s)),
            "coil_states": int(len(self.coil_t_s)),
            "tilt_samples": int(len(self.tilt_t_s)),
            "coil_state_gaps": self.coil_state_gaps,
            "coil_record_loss": self.coil_record_loss.as_dict() if self.coil_record_loss else None,
            "driver": self.driver.as_dict(),
        }


@dataclass(frozen=True, slots=True)
class RecordLoss:
    """Output changes missing from a segment's coil record (SPEC 3.2.1: gaps in the change index)."""

    changes: int = 0
    """Changes missing (index gaps)."""
    overflow: int = 0
    """Of them, the ones the device could not record (its ``lost`` count grew)."""
    unknown_s: float = 0.0
    """Total time from the last change before each gap to the first after it: the currents are unknown."""
    intervals: tuple[tuple[float, float], ...] = ()

    def as_dict(self) -> dict[str, Any]:
        return {"changes": self.changes, "overflow": self.overflow, "unknown_s": self.unknown_s,
                "intervals": [list(x) for x in self.intervals]}


def _segment_record(
    rec: pd.DataFrame | None, seg_host0: float, seg_host1: float, end_s: float
) -> tuple[np.ndarray, np.ndarray, RecordLoss] | None:
    """The COIL_RECORD changes of a segment as (device times s, (K, 32) currents A, loss), or None.

    A record frame carries no device time the log can take (its changes have their own): the log maps one
    from the host clock, good to the clock mapping's milliseconds, and each change's u32 time is unwrapped
    against it (SPEC 5)."""
    if rec is None or rec.empty:
        return None
    rec = rec[(rec["host_s"] >= seg_host0) & (rec["host_s"] < seg_host1)]
    rec = rec[rec["device_us"] != NO_DEVICE_TIME]
    if rec.empty:
        return None
    ref = rec["device_us"].to_numpy(np.int64)
    raw = rec["time_u32"].to_numpy(np.int64)
    d = (raw - ref) % (1 << 32)
    t_us = ref + np.where(d >= 1 << 31, d - (1 << 32), d)
    index = rec["index"].to_numpy(np.int64)
    lost = rec["lost"].to_numpy(np.int64)
    t_s = t_us / 1e6
    # changes in the order the device made them (records arrive in order; index wraps at 2^16)
    keep = np.ones(len(index), bool)
    keep[1:] = np.diff(index) % 65536 != 0  # a record received twice
    t_s, index, lost = t_s[keep], index[keep], lost[keep]
    cur = rec[[f"current_a_{i:02d}" for i in range(N_COILS)]].to_numpy(float)[keep]
    gap = (np.diff(index) - 1) % 65536
    at = np.nonzero(gap)[0]
    overflow = int(np.sum((np.diff(lost) % 65536)[at])) if len(at) else 0
    intervals = tuple((float(t_s[k]), float(t_s[k + 1])) for k in at)
    loss = RecordLoss(changes=int(gap.sum()), overflow=overflow,
                      unknown_s=float(sum(b - a for a, b in intervals)), intervals=intervals)
    inside = t_s <= end_s + 1e-9
    return t_s[inside], cur[inside], loss


_TABLE_COLUMNS = {
    "gate_events": ("counter", "gate", "blocked"),
    "tilt": ("counter", "roll_deg", "pitch_deg"),
    "magnet_states": ("counter", "angle1_deg", "angle2_deg", "flags", "velocity1_deg_s", "velocity2_deg_s"),
    "coil_states": ("counter", "energised"),
    "coil_record": ("counter", "index", "lost", "time_u32", "energised"),
    "scenario_status": ("scenario", "state", "elapsed_s", "angle1_deg", "angle2_deg"),
    "faults": ("code", "detail"),
}
_BASE_COLUMNS = ("host_s", "device_us", "device_time_estimated", "run_id")
_REC = struct.Struct("<HII")
_ESTIMATED = int(RecordFlag.DEVICE_TIME_ESTIMATED)
_EVENT, _RX_FRAME = int(RecordKind.EVENT), int(RecordKind.RX_FRAME)
_FIXED = struct.Struct("<BBBBqqq")


def _scan_records(path: Path) -> list[tuple[int, int, int, int, bytes]] | None:
    """(kind, flags, host_mono_ns, device_us, data) of every record, by one pass over the file's bytes;
    None if anything is irregular (damage, a newer fixed part): then the bench's LogReader reads it."""
    buf = path.read_bytes()
    with path.open("rb") as f:
        read_header(f, str(path))
        pos = f.tell()
    out = []
    n = len(buf)
    while pos < n:
        if pos + REC_HDR_LEN > n:
            return None
        sync, blen, crc = _REC.unpack_from(buf, pos)
        body_end = pos + REC_HDR_LEN + blen
        if sync != SYNC or body_end > n or blen < FIXED_LEN_V1:
            return None
        # CRC-32 over the 4 bytes of body_len, then the body (LOG_FORMAT.md)
        if zlib.crc32(buf[pos + REC_HDR_LEN:body_end], zlib.crc32(buf[pos + 2:pos + 6])) != crc:
            return None
        kind, fixed, flags, _, mono, _wall, dev = _FIXED.unpack_from(buf, pos + REC_HDR_LEN)
        if fixed != FIXED_LEN_V1:
            return None
        out.append((kind, flags, mono, dev, buf[pos + REC_HDR_LEN + fixed:body_end]))
        pos = body_end
    return out


def _records(path: Path, salvage: bool = False) -> list[tuple[int, int, int, int, bytes]]:
    fast = _scan_records(path)
    if fast is not None:
        return fast
    return [(int(r.kind), int(r.flags), r.host_mono_ns,
             NO_DEVICE_TIME if r.device_us is None else r.device_us, r.data)
            for r in LogReader(path, resync=salvage)]


def _decode_rx(data: bytes) -> Any | None:
    """The message of an RX_FRAME record's wire bytes (None if it does not check: then the slow path)."""
    enc = data.strip(b"\x00")
    frame = cobs.decode(enc)
    if len(frame) < 6 or crc_hqx(frame[:-2], 0) != frame[-2] | frame[-1] << 8:
        return None
    cls = message_class(frame[1], TO_HOST)
    return cls.from_payload(frame[4:-2]) if cls is not None else False


def _currents_row(energised: int, current_ma: tuple[int, ...]) -> list[float]:
    """32 coil currents (A) from an energised mask and its set-points (mA, ascending coil index)."""
    row = [0.0] * N_COILS
    it = iter(current_ma)
    for i in range(N_COILS):
        if energised >> i & 1:
            row[i] = next(it, 0) / 1000.0
    return row


def read_log_tables(path: str | Path, salvage: bool = False) -> dict[str, pd.DataFrame]:
    """The tables the analysis uses (``_TABLES``) with read_tables' columns, in one pass (see the module).
    Damage in the middle of the log raises LogDamaged; ``salvage`` skips damaged stretches."""
    p = Path(path)
    rows: dict[str, list[tuple[Any, ...]]] = {k: [] for k in _TABLE_COLUMNS}
    coil_currents: list[list[float]] = []
    record_currents: list[list[float]] = []
    events: list[dict[str, Any]] = []
    current: str | None = None
    for kind, flags, mono, dev, data in _records(p, salvage):
        host_s = mono / 1e9
        if kind == _EVENT:
            ev = json.loads(data.decode("utf-8"))
            name = ev.get("event")
            if name == "run_start":
                current = ev.get("run_id")
            events.append({"host_s": host_s, "device_us": None if dev == NO_DEVICE_TIME else dev,
                           "run_id": current, "event": name,
                           "fields": json.dumps({k: v for k, v in ev.items() if k != "event"})})
            if name == "run_stop":
                current = None
            continue
        if kind != _RX_FRAME:
            continue
        try:
            m = _decode_rx(data)
        except Exception:  # noqa: BLE001 - any surprise in a frame: let the bench's reader handle the file
            m = None
        if m is None:
            return read_tables(p, tables=_TABLES)
        base = (host_s, dev, bool(flags & _ESTIMATED), current)
        t = type(m).__name__
        if t == "TiltSample":
            rows["tilt"].append((*base, m.counter, m.roll_cdeg / 100.0, m.pitch_cdeg / 100.0))
        elif t == "GateEvent":
            rows["gate_events"].append((*base, m.counter, m.gate, bool(m.blocked)))
        elif t == "MagnetState":
            rows["magnet_states"].append((*base, m.counter, m.angle1_cdeg / 100.0, m.angle2_cdeg / 100.0,
                                          int(m.flags), m.velocity1_ddeg_s / 10.0, m.velocity2_ddeg_s / 10.0))
        elif t == "CoilState":
            en = int(m.energised)
            rows["coil_states"].append((*base, m.counter, en))
            coil_currents.append(_currents_row(en, m.current_ma))
        elif t == "CoilRecord":
            for tr in m.transitions():
                rows["coil_record"].append((*base, m.counter, tr.index, m.lost, tr.device_time_us,
                                            tr.energised))
                record_currents.append(_currents_row(tr.energised, tr.current_ma))
        elif t == "ScenarioStatus":
            rows["scenario_status"].append((*base, int(m.scenario), getattr(m.state, "name", m.state),
                                            m.elapsed_us / 1e6, m.angle1_cdeg / 100.0, m.angle2_cdeg / 100.0))
        elif t == "Fault":
            rows["faults"].append((*base, getattr(m.code, "name", m.code), m.detail))
    out = {k: pd.DataFrame(v, columns=[*_BASE_COLUMNS, *_TABLE_COLUMNS[k]]) for k, v in rows.items()}
    for table, currents in (("coil_states", coil_currents), ("coil_record", record_currents)):
        cur = np.array(currents).reshape(-1, N_COILS)
        for i in range(N_COILS):
            out[table][f"current_a_{i:02d}"] = cur[:, i]
    out["events"] = pd.DataFrame(events, columns=["host_s", "device_us", "run_id", "event", "fields"])
    return out


def _dev_s(df: pd.DataFrame) -> np.ndarray:
    if df.empty:
        return np.zeros(0)
    return df["device_us"].to_numpy(dtype=np.int64) / 1e6


def _real(df: pd.DataFrame) -> pd.DataFrame:
    """Rows with a device time from the frame itself (not estimated by the clock mapping)."""
    if df.empty:
        return df
    keep = (~df["device_time_estimated"].astype(bool)) & (df["device_us"] != NO_DEVICE_TIME)
    return df[keep]


INITIAL_LATE_S = 0.05
"""An estimate this soon after the first energised coil still stands for the magnets' rest position (they
move a fraction of a degree in the first milliseconds)."""


def _initial_estimate(
    mags: pd.DataFrame, status: pd.DataFrame, first_on_s: float
) -> tuple[tuple[float, float] | None, str]:
    """The device's estimate of the magnets at rest before the first energised coil of a segment, and where
    it comes from: the last MAGNET_STATE before it; else the angles of the first RUNNING SCENARIO_STATUS
    (sent as the scenario starts) or the first MAGNET_STATE, if within INITIAL_LATE_S of that coil."""
    if not mags.empty:
        rest = mags[_dev_s(mags) < first_on_s]
        if not rest.empty:
            m0 = rest.iloc[-1]
            return (float(m0["angle1_deg"]), float(m0["angle2_deg"])), "the last MAGNET_STATE before the run"
    candidates: list[tuple[float, tuple[float, float], str]] = []
    if not status.empty and "angle1_deg" in status:
        running = status[status["state"] == "RUNNING"]
        if not running.empty:
            r0 = running.iloc[0]
            angles = (float(r0["angle1_deg"]), float(r0["angle2_deg"]))
            candidates.append((float(r0["device_us"]) / 1e6, angles, "the first RUNNING SCENARIO_STATUS"))
    if not mags.empty:
        m0 = mags.iloc[0]
        candidates.append((float(m0["device_us"]) / 1e6, (float(m0["angle1_deg"]), float(m0["angle2_deg"])),
                           "the first MAGNET_STATE"))
    for t_s, angles, what in sorted(candidates):
        if t_s <= first_on_s + INITIAL_LATE_S:
            return angles, f"{what} ({(t_s - first_on_s) * 1e3:+.1f} ms from the first energised coil)"
    return None, ""


def _counter_gaps(counters: np.ndarray) -> int:
    if len(counters) < 2:
        return 0
    d = np.diff(counters.astype(np.int64)) % 65536
    return int(np.sum(np.where(d > 1, d - 1, 0)))


def load_runs(
    path: str | Path, run_ids: list[str] | None = None, skipped: list[str] | None = None,
    salvage: bool = False,
) -> list[RunLog]:
    """Every run of the log at ``path`` (or those whose id starts with one of ``run_ids``), in log order.

    Without ``run_ids``, runs that cannot be re-simulated (a coil jog or monitor run has no scenario) are
    left out, and why is appended to ``skipped``; a run asked for by id that cannot be used is an error."""
    p = Path(path)
    if not p.exists():
        raise RunDataError(f"log file {p} does not exist")
    t = read_log_tables(p, salvage)
    ev = t["events"]
    if ev.empty:
        raise RunDataError(f"{p}: no session events (not an E-MASS run log, or an empty one)")
    handshakes = ev.loc[ev["event"] == "handshake", "host_s"].to_numpy()
    starts = ev[ev["event"] == "run_start"]
    stops = {json.loads(f).get("run_id"): json.loads(f) for f in ev.loc[ev["event"] == "run_stop", "fields"]}
    out: list[RunLog] = []
    for _, row in starts.iterrows():
        start = json.loads(row["fields"])
        rid = start.get("run_id", "")
        if run_ids and not any(rid.startswith(r) for r in run_ids):
            continue
        try:
            out.append(_cut_run(p, t, start, stops.get(rid), float(row["host_s"]), handshakes))
        except RunDataError as exc:
            if run_ids:
                raise
            if skipped is not None:
                skipped.append(str(exc))
    if run_ids:
        missing = [r for r in run_ids if not any(x.run_id.startswith(r) for x in out)]
        if missing:
            raise RunDataError(f"{p}: no run with id {missing[0]!r} in this log")
    if not out:
        why = f" ({'; '.join(skipped)})" if skipped else ""
        raise RunDataError(f"{p}: the log holds no run that can be re-simulated{why}")
    return out


def _cut_run(
    path: Path,
    t: dict[str, pd.DataFrame],
    start: dict[str, Any],
    stop: dict[str, Any] | None,
    start_host_s: float,
    handshakes: np.ndarray,
) -> RunLog:
    rid = start.get("run_id", "")
    before = handshakes[handshakes <= start_host_s]
    seg_host0 = float(before[-1]) if len(before) else -math.inf
    after = handshakes[handshakes > start_host_s]
    seg_host1 = float(after[0]) if len(after) else math.inf

    def seg(df: pd.DataFrame) -> pd.DataFrame:
        df = _real(df)
        if df.empty:
            return df
        return df[(df["host_s"] >= seg_host0) & (df["host_s"] < seg_host1)]

    def of_run(df: pd.DataFrame) -> pd.DataFrame:
        df = _real(df)
        if df.empty:
            return df
        return df[df["run_id"] == rid]

    status = of_run(t["scenario_status"])
    running = status[status["state"] == "RUNNING"] if not status.empty else status
    label = f"{path.name} run {rid[:8]}"
    if running.empty:
        raise RunDataError(
            f"{label}: no RUNNING SCENARIO_STATUS, cannot tell when the run started on the "
            "device (a monitor or coil-jog run has nothing to re-simulate)"
        )
    r0 = running.iloc[0]
    run_start_s = float(r0["device_us"]) / 1e6 - float(r0["elapsed_s"])
    run_times = [
        _dev_s(of_run(t[k]))
        for k in ("gate_events", "tilt", "coil_states", "magnet_states", "scenario_status")
    ]
    run_end_s = max(float(x.max()) for x in run_times if len(x))
    coils = seg(t["coil_states"])
    coil_t = _dev_s(coils)
    # past the end of the log the last logged currents are held (after a session's ESTOP: all off)
    replay_end_s = run_end_s + TAIL_S
    keep = coil_t <= replay_end_s + 1e-9
    coils = coils[keep]
    coil_t = coil_t[keep]
    cur_cols = [f"current_a_{i:02d}" for i in range(N_COILS)]
    coil_a = coils[cur_cols].to_numpy(float) if len(coils) else np.zeros((0, N_COILS))
    gaps = _counter_gaps(coils["counter"].to_numpy()) if len(coils) else 0
    record = _segment_record(t.get("coil_record"), seg_host0, seg_host1, replay_end_s)
    if record is not None:
        # every change of the outputs (COIL_RECORD); before the segment's first one, the last COIL_STATE
        rec_t, rec_a, loss = record
        first = rec_t[0]
        before_rec = coil_t < first
        coil_t = np.concatenate([coil_t[before_rec][-1:], rec_t])
        coil_a = np.concatenate([coil_a[before_rec][-1:], rec_a])
        gaps = 0
    else:
        loss = None
    mags_seg = seg(t["magnet_states"])
    seg_times = [_dev_s(seg(t[k])) for k in ("tilt", "magnet_states", "coil_states", "gate_events")]
    seg_times = [x for x in seg_times if len(x)]
    segment_start_s = min(float(x.min()) for x in seg_times) if seg_times else run_start_s
    notes: list[str] = []
    # the magnets are at rest until a coil is first energised: the device's estimate from then is the
    # initial state (where the log says they were: a run need not start from the park positions)
    on = np.any(coil_a != 0.0, axis=1) if len(coil_a) else np.zeros(0, bool)
    first_on_s = float(coil_t[np.argmax(on)]) if on.any() else math.inf
    initial, source = _initial_estimate(mags_seg, seg(t["scenario_status"]), first_on_s)
    if initial is None:
        # no estimate in the segment at all (a run started right after power-on): the estimator's own
        # start, the park positions, is what the device believed
        p = start.get("params") or {}
        initial = (float(p.get("PARK_DEG_1", 90.0)), float(p.get("PARK_DEG_2", 270.0)))
        source = "PARK_DEG_1/2 (the log holds no estimate of the device before the run)"
        notes.append(f"initial angles = {source}")
    elif not source.startswith("the last MAGNET_STATE"):
        notes.append(f"initial angles from {source}")
    if len(coil_t) and coil_t[0] < segment_start_s:
        segment_start_s = float(coil_t[0])
    gates = of_run(t["gate_events"])
    seg_gates = seg(t["gate_events"])
    seg_gate_t = _dev_s(seg_gates)
    keep_g = seg_gate_t <= replay_end_s + 1e-9
    seg_gates, seg_gate_t = seg_gates[keep_g], seg_gate_t[keep_g]
    tilt = of_run(t["tilt"])
    mags = of_run(t["magnet_states"])
    if record is None and len(coil_t):
        notes.append("no COIL_RECORD in the segment (a device of protocol_minor 0): its COIL_STATEs need not "
                     "be every change of the coils (stamped late, or states never reported: "
                     "emass.analysis.resim)")
    if gaps:
        notes.append(
            f"{gaps} COIL_STATE frame(s) lost in the segment: the replayed currents may miss a change"
        )
    if loss is not None and loss.changes:
        notes.append(
            f"the coil record lacks {loss.changes} output change(s) in the segment ({loss.overflow} not "
            f"recorded by the device, its buffer full; the rest lost on the link), over "
            f"{loss.unknown_s * 1e3:.1f} ms in which the coil currents are not known"
        )
    return RunLog(
        path=path,
        run_id=rid,
        start=start,
        stop=stop,
        params=dict(start.get("params") or {}),
        segment_start_s=segment_start_s,
        run_start_s=run_start_s,
        run_end_s=run_end_s,
        replay_end_s=replay_end_s,
        initial_deg=initial,
        coil_t_s=coil_t,
        coil_a=coil_a,
        gate_t_s=_dev_s(gates),
        gate_index=gates["gate"].to_numpy(int) if len(gates) else np.zeros(0, int),
        gate_blocked=gates["blocked"].to_numpy(bool) if len(gates) else np.zeros(0, bool),
        tilt_t_s=_dev_s(tilt),
        tilt_deg=tilt[["roll_deg", "pitch_deg"]].to_numpy(float) if len(tilt) else np.zeros((0, 2)),
        magnet_t_s=_dev_s(mags),
        magnet_deg=mags[["angle1_deg", "angle2_deg"]].to_numpy(float) if len(mags) else np.zeros((0, 2)),
        magnet_flags=mags["flags"].to_numpy(int) if len(mags) else np.zeros(0, int),
        coil_state_gaps=gaps,
        coil_record_loss=loss,
        anchor_t_s=seg_gate_t,
        anchor_gate=seg_gates["gate"].to_numpy(int) if len(seg_gates) else np.zeros(0, int),
        anchor_blocked=seg_gates["blocked"].to_numpy(bool) if len(seg_gates) else np.zeros(0, bool),
        notes=notes,
    )
