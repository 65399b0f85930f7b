#!/usr/bin/env python3
"""Throughput, CPU and durability of the bench session's acquisition path.

    .venv/bin/python tests/benchmarks/bench_bench.py --out build/bench/bench.json     # make bench-bench

The session under test is the real :class:`emass.bench.session.Session` (lossless log with fdatasync, run
catalogue, interlocks, clock mapping, and the rerun live view writing an .rrd) connected over TCP
(``socket://127.0.0.1``) to a *streaming device* in a separate process, so that the device's CPU is not
counted as the host's. The device answers the handshake (HELLO, GET_PARAM, ...) like a coil driver and then
streams valid frames (TILT_SAMPLE and MAGNET_STATE with consistent counters and seq, DEVICE HEARTBEAT):

* ``ingest_frames_per_s``: the device sends as fast as the socket takes; frames logged per second by the
  session (the log's record count over the measurement window), with the live view on.
* ``cpu_percent_at_115200``: the device paces its stream to what a 115200-baud 8N1 link carries (11520
  bytes/s); CPU time of the host process (``time.process_time``, all its threads) and of the live view's
  writer process (rerun, ``bench/view_writer.py``) per wall second, in % of one core; the writer's share is
  also reported alone (``view_writer_cpu_percent``).
* ``frame_to_durable_ms_p99``: time from a frame's arrival (the transport read that returned it) to the end
  of the ``fdatasync`` that made it durable, 99th percentile, at 115200 baud; the same at maximal ingest is
  reported as ``frame_to_durable_ms_p99_at_max_ingest``.

Targets: ``TARGETS`` below (ingest >= 50000 frames/s, CPU at 115200 <= 10 %, p99 frame-to-durable <= 50 ms).
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from _targets import check, clear, describe, write_json

DEVICE = Path(__file__).with_name("streaming_device.py")
TARGETS = {
    "ingest_frames_per_s": (">=", 50_000),
    "cpu_percent_at_115200": ("<=", 10.0),
    "frame_to_durable_ms_p99": ("<=", 50.0),
}


def _process_cpu_s(pid: int | None) -> float:
    """User + system CPU seconds of another process so far (Linux /proc), 0 if unknown."""
    if pid is None:
        return 0.0
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _start_device(mode: str, rate_bytes_s: float) -> tuple[subprocess.Popen[str], int]:
    proc = subprocess.Popen(
        [sys.executable, str(DEVICE), mode, str(rate_bytes_s)], stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout is not None
    return proc, int(proc.stdout.readline())


def _measure(mode: str, rate_bytes_s: float, seconds: float, data_dir: Path) -> dict[str, Any]:
    from emass.bench.interlocks import InterlockConfig
    from emass.bench.session import Session, SessionConfig

    proc, port = _start_device(mode, rate_bytes_s)
    try:
        cfg = SessionConfig(
            port=f"socket://127.0.0.1:{port}",
            data_dir=data_dir,
            save_rrd=os.environ.get("BENCH_RRD", "1") == "1",
            install_signal_handlers=False,
            # the stream's content is synthetic: only the tilt interlock applies to it
            interlocks=InterlockConfig(disabled=frozenset({"magnet_lost"})),
        )
        with Session(cfg) as s:
            assert s.log is not None
            deadline = time.monotonic() + 20
            while s.link.seq.received < 2000 and time.monotonic() < deadline:
                time.sleep(0.05)  # past the handshake and the start of streaming
            time.sleep(0.2)
            rec0, frames0 = s.log.stats.records, s.link.seq.received
            lat0 = len(s.log.stats.latencies_s)
            writer = getattr(getattr(s._view, "_writer", None), "proc", None)
            wpid = writer.pid if writer is not None else None
            w0, c0, v0 = time.monotonic(), time.process_time(), _process_cpu_s(wpid)
            time.sleep(seconds)
            w1, c1, v1 = time.monotonic(), time.process_time(), _process_cpu_s(wpid)
            rec1, frames1 = s.log.stats.records, s.link.seq.received
            lat = sorted(s.log.stats.latencies_s[lat0:])
            lost = s.link.seq.lost
            view_dropped = getattr(s._view, "dropped", None)
            view_rendered = getattr(s._view, "rendered", None)
            log_bytes = s.log.stats.bytes
            decoder_errors = s.decoder.stats.resyncs
    finally:
        proc.kill()
        proc.wait()
    wall = w1 - w0

    def pct(q: float) -> float | None:
        return lat[min(len(lat) - 1, int(round(q / 100 * (len(lat) - 1))))] * 1e3 if lat else None

    return {
        "wall_s": wall,
        "records_logged_per_s": (rec1 - rec0) / wall,
        "frames_per_s": (frames1 - frames0) / wall,
        "cpu_percent": 100.0 * (c1 - c0 + v1 - v0) / wall,
        "view_writer_cpu_percent": 100.0 * (v1 - v0) / wall,
        "durable_ms_p50": pct(50),
        "durable_ms_p90": pct(90),
        "durable_ms_p99": pct(99),
        "durable_ms_p99_9": pct(99.9),
        "durable_ms_max": lat[-1] * 1e3 if lat else None,
        "durability_samples": len(lat),
        "frames_lost": lost,
        "decoder_errors": decoder_errors,
        "view_rendered": view_rendered,
        "view_dropped": view_dropped,
        "log_bytes": log_bytes,
    }


def _rounded(value: float | None, digits: int) -> float | None:
    return None if value is None else round(value, digits)  # None: no frame was made durable


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="build/bench/bench.json")
    ap.add_argument("--seconds", type=float, default=5.0, help="measurement window of each case")
    args = ap.parse_args()
    clear(Path(args.out))
    os.environ.setdefault("RERUN_ANALYTICS", "0")
    load_before = os.getloadavg()  # other work on the machine shifts every figure: recorded with them
    with tempfile.TemporaryDirectory() as tmp:
        os.environ.setdefault("XDG_CONFIG_HOME", str(Path(tmp) / "xdg"))
        ingest = _measure("max", 0, args.seconds, Path(tmp) / "max")
        paced = _measure("paced", 115200 / 10, args.seconds, Path(tmp) / "paced")
    result = {
        "ingest_frames_per_s": round(ingest["frames_per_s"]),
        "cpu_percent_at_115200": round(paced["cpu_percent"], 2),
        "frame_to_durable_ms_p99": _rounded(paced["durable_ms_p99"], 2),
        "frame_to_durable_ms_p99_at_max_ingest": _rounded(ingest["durable_ms_p99"], 2),
        "targets": describe(TARGETS),
        "max_ingest": ingest,
        "at_115200_baud": paced,
        "machine": {
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "load_average_1_5_15_before": [round(x, 2) for x in load_before],
            "load_average_1_5_15_after": [round(x, 2) for x in os.getloadavg()],
        },
        "command": "make bench-bench",
    }
    write_json(Path(args.out), result)
    for k in (
        "ingest_frames_per_s",
        "cpu_percent_at_115200",
        "frame_to_durable_ms_p99",
        "frame_to_durable_ms_p99_at_max_ingest",
    ):
        print(f"{k:40s} {result[k]}")
    print(
        f"(max ingest: {ingest['frames_lost']} frames lost, view rendered {ingest['view_rendered']} / "
        f"dropped "
        f"{ingest['view_dropped']}; at 115200: {paced['frames_per_s']:.0f} frames/s)"
    )
    print(f"load average (1/5/15 min) before {result['machine']['load_average_1_5_15_before']}, "
          f"after {result['machine']['load_average_1_5_15_after']} on {os.cpu_count()} CPUs")
    print(f"written {args.out}")
    return check(result, TARGETS)


if __name__ == "__main__":
    raise SystemExit(main())
