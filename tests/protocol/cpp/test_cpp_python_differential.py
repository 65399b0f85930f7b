"""Differential test: the C++ FrameDecoder and the Python Decoder on the same random streams.

Beyond the shared vectors, both implementations must agree frame for frame and counter for counter on
streams made of valid frames, frames of unknown types or short payloads, other versions, truncations,
single-bit flips, oversize runs, delimiter runs and noise. Python is fed in random chunks (its chunk
handling is the part the byte-wise C++ decoder does not have); the C++ side is the
``emass_decode_stream`` binary built by ``make cpp``.
"""

from __future__ import annotations

import random
import struct
import subprocess
from pathlib import Path

import pytest
from emass.protocol.frames import MAX_ENCODED, MAX_PAYLOAD, Decoder, encode_frame
from emass.protocol.messages import MESSAGES_TO_DEVICE, MESSAGES_TO_HOST, TO_DEVICE, TO_HOST, Direction

ROOT = Path(__file__).resolve().parents[3]
DECODE_STREAM = ROOT / "build" / "host" / "tests" / "protocol" / "cpp" / "emass_decode_stream"
STAT_NAMES = ("frames", "bad_cobs", "too_short", "bad_crc", "bad_version", "unknown_type", "bad_length",
              "oversize", "bytes_discarded")
STREAMS = 600

Result = tuple[list[tuple[int, int, bytes]], list[tuple[str, int, int]], dict[str, int]]


def _random_frame(rng: random.Random, direction: Direction) -> bytes:
    """A frame that is valid, or CRC-valid but unknown / too short / of another version."""
    known = sorted(MESSAGES_TO_HOST if direction == TO_HOST else MESSAGES_TO_DEVICE)
    kind = rng.random()
    msg_type = rng.choice(known) if kind < 0.8 else rng.randrange(256)
    if msg_type in (0x48, 0x09) and rng.random() < 0.7:
        # COIL_STATE / RUN_SCENARIO with counts that may or may not match the payload
        if msg_type == 0x48:
            bits = rng.getrandbits(32) & rng.getrandbits(32) & rng.getrandbits(32)
            n = bin(bits).count("1") + rng.choice((-1, 0, 0, 0, 1))
            payload = struct.pack("<HII", rng.getrandbits(16), rng.getrandbits(32), bits)
            payload += bytes(rng.getrandbits(8) for _ in range(2 * max(n, 0)))
        else:
            n1, n2 = rng.randrange(40), rng.randrange(40)
            extra = rng.choice((-1, 0, 0, 0, 2))
            payload = bytes(rng.getrandbits(8) for _ in range(7)) + bytes((n1, n2))
            payload += bytes(rng.randrange(32) for _ in range(max(n1 + n2 + extra, 0)))
        payload = payload[:MAX_PAYLOAD]
    else:
        payload = bytes(rng.choice((0, 0, 1, 0xFF, rng.getrandbits(8))) for _ in range(rng.randrange(0, 30)))
    version = 1 if rng.random() < 0.95 else rng.choice((0, 2, 255))
    return encode_frame(msg_type, rng.getrandbits(16), payload, version=version)


def _random_stream(rng: random.Random, direction: Direction) -> bytes:
    parts: list[bytes] = []
    for _ in range(rng.randrange(1, 25)):
        r = rng.random()
        frame = _random_frame(rng, direction)
        if r < 0.55:
            parts.append(frame)
        elif r < 0.65:  # truncated: bytes missing before its delimiter
            parts.append(frame[: rng.randrange(1, len(frame))] + b"\x00")
        elif r < 0.75:  # one flipped bit anywhere, the delimiter included
            bad = bytearray(frame)
            bad[rng.randrange(len(bad))] ^= 1 << rng.randrange(8)
            parts.append(bytes(bad))
        elif r < 0.82:  # oversize, terminated or not
            run = bytes(rng.randrange(1, 256) for _ in range(rng.randrange(MAX_ENCODED - 2, 2 * MAX_ENCODED)))
            parts.append(run + (b"\x00" if rng.random() < 0.8 else b""))
        elif r < 0.9:
            parts.append(b"\x00" * rng.randrange(1, 5))
        else:  # noise rich in zeros and 0xFF codes
            noise = (rng.choice((0, 0xFF, rng.getrandbits(8))) for _ in range(rng.randrange(1, 150)))
            parts.append(bytes(noise))
    return b"".join(parts)


def _python(direction: Direction, wire: bytes, rng: random.Random) -> Result:
    rejects: list[tuple[str, int, int]] = []
    dec = Decoder(direction, on_reject=lambda t, s, why: rejects.append((why, t, s)))
    frames: list[tuple[int, int, bytes]] = []
    i = 0
    while i < len(wire):
        n = rng.randrange(1, 60)
        frames += [(f.type, f.seq, bytes(f.payload)) for f in dec.feed(wire[i : i + n])]
        i += n
    return frames, rejects, {name: getattr(dec.stats, name) for name in STAT_NAMES}


def _cpp(streams: list[tuple[Direction, bytes]]) -> list[Result]:
    records = b"".join(
        bytes((direction == TO_DEVICE,)) + struct.pack("<I", len(wire)) + wire for direction, wire in streams
    )
    run = subprocess.run([str(DECODE_STREAM)], input=records, capture_output=True, check=True, timeout=60)
    out = run.stdout
    results: list[Result] = []
    frames: list[tuple[int, int, bytes]] = []
    rejects: list[tuple[str, int, int]] = []
    for line in out.decode().splitlines():
        tag, *fields = line.split(" ")
        if tag == "F":
            frames.append((int(fields[0]), int(fields[1]), bytes.fromhex(fields[2])))
        elif tag == "R":
            rejects.append((fields[0], int(fields[1]), int(fields[2])))
        else:
            results.append((frames, rejects, dict(zip(STAT_NAMES, map(int, fields), strict=True))))
            frames, rejects = [], []
    return results


@pytest.mark.skipif(not DECODE_STREAM.exists(), reason=f"{DECODE_STREAM} not built (run `make cpp`)")
def test_cpp_and_python_decoders_agree_on_random_streams() -> None:
    rng = random.Random(20261212)
    streams = [(TO_HOST if k % 3 else TO_DEVICE, _random_stream(rng, TO_HOST if k % 3 else TO_DEVICE))
               for k in range(STREAMS)]
    cpp = _cpp(streams)
    assert len(cpp) == len(streams)
    delivered = dropped = 0
    for k, ((direction, wire), got_cpp) in enumerate(zip(streams, cpp, strict=True)):
        got_py = _python(direction, wire, random.Random(k))
        assert got_cpp == got_py, f"stream {k} ({direction}, {len(wire)} bytes): {wire.hex()}"
        delivered += got_py[2]["frames"]
        dropped += sum(v for name, v in got_py[2].items() if name not in ("frames", "bytes_discarded"))
    # the generator really produced both outcomes in bulk (else the comparison would prove little)
    print(f"{len(streams)} streams: {delivered} frames delivered, {dropped} dropped, C++ == Python")
    assert delivered > 2000 and dropped > 2000
