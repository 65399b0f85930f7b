"""Decoded tables of a run log as pandas DataFrames, and their export to CSV / Parquet.

Tables (one row per message; every table has ``host_s`` (session clock), ``wall_ns``, ``device_us`` (the
device clock, unwrapped, µs), ``device_time_estimated`` and ``run_id`` (the run the record belongs to, or
None between runs)):

* ``gate_events``: counter, gate, blocked
* ``tilt``: counter, roll_deg, pitch_deg
* ``coil_states``: counter, energised (bit mask), coils_on, current_a_00 .. current_a_31
* ``magnet_states``: counter, angle1_deg, velocity1_deg_s, angle2_deg, velocity2_deg_s, flags,
  cog_x_m, cog_y_m
* ``scenario_status``: scenario, law, state, result, progress_pct, elapsed_s, angle1_deg, angle2_deg
* ``scenario_results``: one row per run stop record (status, reason, result, law, settle_time_s, angles, CoG)
* ``faults``: code, detail
* ``heartbeats``: state, faults, rx_frames, rx_errors, tx_dropped
* ``link_stats``: the session's periodic link statistics (frames received / lost, decoder counters)
* ``commands``: every frame the host sent (type, seq, retransmit)
* ``replies``: ACK / NACK (acked_seq, acked_type, error)
* ``events``: every session event (name and JSON)
* ``raw``: one row per record (kind, length), the index of everything in the file
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import pandas as pd
from emass.bench.errors import ConfigError
from emass.bench.log import LogReader, Record, RecordFlag, RecordKind
from emass.bench.mechanism import cog_m
from emass.protocol.errors import FrameError
from emass.protocol.frames import decode_frame
from emass.protocol.messages import TO_DEVICE, TO_HOST

TABLES = (
    "gate_events",
    "tilt",
    "coil_states",
    "magnet_states",
    "scenario_status",
    "scenario_results",
    "faults",
    "heartbeats",
    "link_stats",
    "commands",
    "replies",
    "events",
    "raw",
)


def _name(v: Any) -> Any:
    return getattr(v, "name", v)


def _flatten(prefix: str, d: dict[str, Any], out: dict[str, Any]) -> None:
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            _flatten(key + ".", v, out)
        elif isinstance(v, list):
            out[key] = json.dumps(v)
        else:
            out[key] = v


def decode_record(rec: Record) -> Any | None:
    """The message of an RX_FRAME / TX_FRAME record (None for other kinds or an undecodable frame)."""
    if rec.kind not in (RecordKind.RX_FRAME, RecordKind.TX_FRAME):
        return None
    direction = TO_HOST if rec.kind == RecordKind.RX_FRAME else TO_DEVICE
    try:
        return decode_frame(rec.data.lstrip(b"\x00"), direction)
    except FrameError:
        return None


def read_tables(
    path: str | Path,
    *,
    run_id: str | None = None,
    tables: tuple[str, ...] | None = None,
    salvage: bool = False,
) -> dict[str, pd.DataFrame]:
    """Decode a log into DataFrames (see the module docstring); ``run_id`` keeps one run (a prefix works).
    Damage in the middle of the log raises :class:`LogDamaged`; ``salvage`` skips damaged stretches."""
    wanted = set(tables or TABLES)
    unknown = wanted - set(TABLES)
    if unknown:
        raise ConfigError(f"unknown table(s) {', '.join(sorted(unknown))}; known: {', '.join(TABLES)}")
    rows: dict[str, list[dict[str, Any]]] = defaultdict(list)
    current: str | None = None
    for rec in LogReader(path, resync=salvage):
        base = {
            "host_s": rec.host_mono_ns / 1e9,
            "wall_ns": rec.wall_ns,
            "device_us": rec.device_us,
            "device_time_estimated": bool(rec.flags & RecordFlag.DEVICE_TIME_ESTIMATED),
        }
        ev: dict[str, Any] | None = None
        if rec.kind == RecordKind.EVENT:
            ev = rec.event()
            if ev.get("event") == "run_start":
                current = ev.get("run_id")
        rid = current
        if ev is not None and ev.get("event") == "run_stop":
            current = None
        if run_id is not None and not (rid or "").startswith(run_id):
            continue
        base["run_id"] = rid
        if "raw" in wanted:
            kind = rec.kind.name if isinstance(rec.kind, RecordKind) else f"KIND_{int(rec.kind)}"
            rows["raw"].append({**base, "kind": kind, "offset": rec.offset, "length": len(rec.data)})
        if ev is not None:
            name = ev.get("event")
            if "events" in wanted:
                rows["events"].append(
                    {
                        **base,
                        "event": name,
                        "fields": json.dumps({k: v for k, v in ev.items() if k != "event"}),
                    }
                )
            if name == "run_stop" and "scenario_results" in wanted:
                r = {**base}
                for k in ("status", "reason", "result", "law", "settle_time_s", "duration_s", "number"):
                    r[k] = ev.get(k)
                angles = ev.get("final_angles_deg") or [None, None]
                cog = ev.get("cog_m") or [None, None]
                r.update(
                    final_angle1_deg=angles[0], final_angle2_deg=angles[1], cog_x_m=cog[0], cog_y_m=cog[1]
                )
                rows["scenario_results"].append(r)
            elif name == "link_stats" and "link_stats" in wanted:
                r = {**base}
                _flatten("", {k: v for k, v in ev.items() if k != "event"}, r)
                rows["link_stats"].append(r)
            continue
        if rec.kind == RecordKind.TX_FRAME:
            fr = decode_record(rec)
            if fr is not None and "commands" in wanted:
                rows["commands"].append(
                    {
                        **base,
                        "type": _name(fr.message.TYPE) if fr.message else fr.type,
                        "seq": fr.seq,
                        "retransmit": bool(rec.flags & RecordFlag.RETRANSMIT),
                        "fields": json.dumps(fr.message.to_fields()) if fr.message else None,
                    }
                )
            continue
        if rec.kind != RecordKind.RX_FRAME:
            continue
        fr = decode_record(rec)
        if fr is None or fr.message is None:
            continue
        m = fr.message
        t = type(m).__name__
        if t == "GateEvent":
            rows["gate_events"].append(
                {**base, "counter": m.counter, "gate": m.gate, "blocked": bool(m.blocked)}
            )
        elif t == "TiltSample":
            rows["tilt"].append(
                {
                    **base,
                    "counter": m.counter,
                    "roll_deg": m.roll_cdeg / 100.0,
                    "pitch_deg": m.pitch_cdeg / 100.0,
                }
            )
        elif t == "CoilState":
            r = {
                **base,
                "counter": m.counter,
                "energised": int(m.energised),
                "coils_on": bin(int(m.energised)).count("1"),
            }
            vals = list(m.current_ma)
            j = 0
            for i in range(32):
                cur = 0.0
                if int(m.energised) >> i & 1 and j < len(vals):
                    cur = vals[j] / 1000.0
                    j += 1
                r[f"current_a_{i:02d}"] = cur
            rows["coil_states"].append(r)
        elif t == "MagnetState":
            a1, a2 = m.angle1_cdeg / 100.0, m.angle2_cdeg / 100.0
            x, y = cog_m(a1, a2)
            rows["magnet_states"].append(
                {
                    **base,
                    "counter": m.counter,
                    "angle1_deg": a1,
                    "velocity1_deg_s": m.velocity1_ddeg_s / 10.0,
                    "angle2_deg": a2,
                    "velocity2_deg_s": m.velocity2_ddeg_s / 10.0,
                    "flags": int(m.flags),
                    "cog_x_m": x,
                    "cog_y_m": y,
                }
            )
        elif t == "ScenarioStatus":
            rows["scenario_status"].append(
                {
                    **base,
                    "scenario": int(m.scenario),
                    "law": int(m.law),
                    "state": _name(m.state),
                    "result": _name(m.result),
                    "progress_pct": m.progress_pct,
                    "elapsed_s": m.elapsed_us / 1e6,
                    "angle1_deg": m.angle1_cdeg / 100.0,
                    "angle2_deg": m.angle2_cdeg / 100.0,
                }
            )
        elif t == "Fault":
            rows["faults"].append({**base, "code": _name(m.code), "detail": m.detail})
        elif t == "DeviceHeartbeat":
            rows["heartbeats"].append(
                {
                    **base,
                    "state": _name(m.state),
                    "faults": int(m.faults),
                    "rx_frames": m.rx_frames,
                    "rx_errors": m.rx_errors,
                    "tx_dropped": m.tx_dropped,
                }
            )
        elif t in ("Ack", "Nack"):
            rows["replies"].append(
                {
                    **base,
                    "reply": t.upper(),
                    "acked_seq": m.acked_seq,
                    "acked_type": _name(m.acked_type),
                    "error": _name(m.error) if t == "Nack" else None,
                }
            )
    return {name: pd.DataFrame(rows.get(name, [])) for name in TABLES if name in wanted}


def export_tables(
    path: str | Path,
    out_dir: str | Path,
    fmt: str = "csv",
    *,
    run_id: str | None = None,
    salvage: bool = False,
) -> list[Path]:
    """Write every non-empty table as ``OUT_DIR/<table>.<csv|parquet>``; returns the files written."""
    if fmt not in ("csv", "parquet"):
        raise ConfigError(f"export format must be csv or parquet, not {fmt!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for name, df in read_tables(path, run_id=run_id, salvage=salvage).items():
        if df.empty:
            continue
        f = out / f"{name}.{fmt}"
        if fmt == "csv":
            df.to_csv(f, index=False)
        else:
            df.to_parquet(f, index=False)
        written.append(f)
    return written
