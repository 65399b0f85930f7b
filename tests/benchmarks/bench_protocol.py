#!/usr/bin/env python3
"""Throughput of the Python protocol implementation on a realistic device->host stream.

    .venv/bin/python tests/benchmarks/bench_protocol.py --out build/bench/protocol.json  # make bench-protocol

The stream is what a host receives during a scenario: TILT_SAMPLE at 100 Hz and GATE_EVENTs (two edges per
coil crossing), interleaved, with consecutive seq and per-stream counters. Decoding is measured as the
session does it: ``Decoder("to_host").feed()`` on 4096-byte reads, full message decoding included. Each
figure is the median of several repeats (time.perf_counter) on one core; the JSON also records the machine.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

from _targets import check, clear, describe, write_json
from cobs import cobs
from emass.protocol.frames import Decoder, encode_message
from emass.protocol.messages import GateEvent, Message, TiltSample

TARGETS = {"decode_frames_per_s": (">=", 200_000)}  # the host must never be the bottleneck


def realistic_messages(n_frames: int) -> list[Message]:
    """2 tilt samples per gate event: 100 Hz tilt while gates toggle at about 50 Hz during a move."""
    msgs: list[Message] = []
    tilt = gate = 0
    t_us = 1_000_000
    blocked = [0] * 32
    while len(msgs) < n_frames:
        t_us += 5_000
        if len(msgs) % 3 == 2:
            g = (gate // 2) % 32
            blocked[g] ^= 1
            msgs.append(GateEvent(gate & 0xFFFF, t_us & 0xFFFF_FFFF, g, blocked[g]))
            gate += 1
        else:
            roll = (tilt * 37) % 2000 - 1000
            msgs.append(TiltSample(tilt & 0xFFFF, t_us & 0xFFFF_FFFF, roll, -roll // 2))
            tilt += 1
    return msgs


def _median_rate(fn: Any, count: int, repeats: int) -> tuple[float, list[float]]:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return count / statistics.median(times), times


def machine() -> dict[str, Any]:
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cpus_online": os.cpu_count(),
        "python": platform.python_version(),
        "implementation": platform.python_implementation(),
        "platform": platform.platform(),
        "cobs_c_extension": bool(getattr(cobs, "_using_extension", False)),
        "load_average_1min": os.getloadavg()[0],
    }


def run(n_frames: int, repeats: int, chunk: int) -> dict[str, Any]:
    msgs = realistic_messages(n_frames)
    wire_frames = [encode_message(m, i & 0xFFFF) for i, m in enumerate(msgs)]
    wire = b"".join(wire_frames)
    chunks = [wire[i : i + chunk] for i in range(0, len(wire), chunk)]

    def decode() -> None:
        dec = Decoder("to_host")
        feed = dec.feed
        n = 0
        for c in chunks:
            n += len(feed(c))
        assert n == n_frames and dec.stats.resyncs == 0

    def decode_frames_only() -> None:
        dec = Decoder("to_host", decode_messages=False)
        for c in chunks:
            dec.feed(c)
        assert dec.stats.frames == n_frames

    def decode_bytewise_sample() -> None:
        dec = Decoder("to_host")
        for i in range(len(wire) // 10):
            dec.feed(wire[i : i + 1])

    def encode() -> None:
        for i, m in enumerate(msgs):
            encode_message(m, i & 0xFFFF)

    decode()  # warm-up, and checks that every frame comes out
    dec_rate, dec_times = _median_rate(decode, n_frames, repeats)
    raw_rate, _ = _median_rate(decode_frames_only, n_frames, repeats)
    enc_rate, enc_times = _median_rate(encode, n_frames, repeats)
    byte_rate, _ = _median_rate(decode_bytewise_sample, len(wire) // 10, max(1, repeats // 2))
    bytes_per_frame = len(wire) / n_frames
    return {
        "decode_frames_per_s": round(dec_rate),
        "decode_mb_per_s": round(dec_rate * bytes_per_frame / 1e6, 3),
        "encode_frames_per_s": round(enc_rate),
        "decode_frames_only_per_s": round(raw_rate),
        "decode_bytewise_bytes_per_s": round(byte_rate),
        "targets": describe(TARGETS),
        "stream": {
            "description": "device->host scenario stream: TILT_SAMPLE (100 Hz) and GATE_EVENT "
            "interleaved 2:1, "
            "consecutive seq and stream counters, fed to Decoder('to_host') in reads of "
            f"{chunk} bytes with full message decoding",
            "frames": n_frames,
            "bytes": len(wire),
            "bytes_per_frame": round(bytes_per_frame, 2),
            "read_size_bytes": chunk,
        },
        "method": f"time.perf_counter, median of {repeats} repeats, one thread",
        "decode_times_s": [round(t, 6) for t in dec_times],
        "encode_times_s": [round(t, 6) for t in enc_times],
        "machine": machine(),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="JSON file to write")
    ap.add_argument("--frames", type=int, default=200_000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--chunk", type=int, default=4096, help="read size fed to the decoder")
    args = ap.parse_args(argv)
    clear(args.out)
    result = run(args.frames, args.repeats, args.chunk)
    write_json(args.out, result)
    for key in ("decode_frames_per_s", "decode_mb_per_s", "encode_frames_per_s", "decode_frames_only_per_s",
                "decode_bytewise_bytes_per_s"):  # fmt: skip
        print(f"{key:30s} {result[key]:>14,}")
    print(f"stream: {result['stream']['frames']} frames, {result['stream']['bytes']} bytes; "
          f"{result['machine']['cpu']}; written to {args.out}")  # fmt: skip
    return check(result, TARGETS)


if __name__ == "__main__":
    sys.exit(main())
