"""The Python implementation against the shared vectors (protocol/vectors/), which the C++ tests load too."""

from __future__ import annotations

import json
import random
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from emass.protocol.frames import Decoder, encode_frame, encode_message
from emass.protocol.messages import (
    ALL_MESSAGES,
    MAX_PAYLOAD,
    MESSAGES_TO_DEVICE,
    MESSAGES_TO_HOST,
    PROTOCOL_VERSION,
    MsgType,
    message_class,
)

SPEC_NAMES = {
    "HELLO", "HEARTBEAT", "HELLO_REPLY", "ACK", "NACK", "PARAM_VALUE", "SCENARIO_STATUS", "GATE_EVENT",
    "TILT_SAMPLE", "COIL_STATE", "MAGNET_STATE", "FAULT", "TEXT", "ARM", "DISARM", "ESTOP", "SET_PARAM",
    "GET_PARAM", "SET_COIL", "RUN_SCENARIO", "STOP_SCENARIO", "TARE_TILT", "STEP_MAGNET", "SET_ESTIMATE",
    "CLEAR_FAULTS", "COIL_RECORD",
}  # fmt: skip


def _fields_for_class(vec: dict[str, Any]) -> dict[str, Any]:
    fields = dict(vec["fields"])
    if vec["name"] == "RUN_SCENARIO":
        assert fields.pop("n1") == len(fields["coils1"])
        assert fields.pop("n2") == len(fields["coils2"])
    return fields


def test_header(message_vectors: dict[str, Any]) -> None:
    assert message_vectors["protocol_version"] == PROTOCOL_VERSION
    assert message_vectors["max_payload"] == MAX_PAYLOAD


def test_every_message_type_and_direction_has_vectors(message_vectors: dict[str, Any]) -> None:
    seen = {(v["type"], v["direction"]) for v in message_vectors["messages"]}
    expected = {(t, "to_host") for t in MESSAGES_TO_HOST} | {(t, "to_device") for t in MESSAGES_TO_DEVICE}
    missing = sorted(expected - seen)
    assert not missing, f"message types without a vector: {missing}"
    assert {v["name"] for v in message_vectors["messages"]} == SPEC_NAMES
    assert {c.NAME for c in ALL_MESSAGES} == SPEC_NAMES
    per_type: dict[tuple[int, str], int] = {}
    for v in message_vectors["messages"]:
        per_type[(v["type"], v["direction"])] = per_type.get((v["type"], v["direction"]), 0) + 1
    assert min(per_type.values()) >= 2, "each type needs several vectors"


def test_vectors_cover_edges(message_vectors: dict[str, Any]) -> None:
    msgs = message_vectors["messages"]
    assert {0, 65535} <= {v["seq"] for v in msgs}
    assert any(len(v["payload_hex"]) // 2 == MAX_PAYLOAD for v in msgs), "a frame of exactly MAX_PAYLOAD"
    assert any(
        "00" in [v["payload_hex"][i : i + 2] for i in range(0, len(v["payload_hex"]), 2)] for v in msgs
    )


_MESSAGES = json.loads((Path(__file__).resolve().parents[2] / "protocol/vectors/messages.json").read_text())
_IDS = [f"{i:03d}-{v['name']}-{v['direction']}" for i, v in enumerate(_MESSAGES["messages"])]


@pytest.mark.parametrize("vec", _MESSAGES["messages"], ids=_IDS)
def test_message_vector(vec: dict[str, Any]) -> None:
    cls = message_class(vec["type"], vec["direction"])
    assert cls is not None and cls.NAME == vec["name"] and MsgType(vec["type"]).name == vec["name"]
    # encode: fields -> payload and frame, byte-identical
    msg = cls.from_fields(_fields_for_class(vec))
    payload = bytes.fromhex(vec["payload_hex"])
    assert msg.to_payload() == payload
    assert encode_message(msg, vec["seq"]) == bytes.fromhex(vec["frame_hex"])
    assert encode_frame(vec["type"], vec["seq"], payload) == bytes.fromhex(vec["frame_hex"])
    # decode: frame -> fields
    dec = Decoder(vec["direction"])
    frames = dec.feed(bytes.fromhex(vec["frame_hex"]))
    assert len(frames) == 1 and dec.stats.resyncs == 0
    f = frames[0]
    assert (f.type, f.seq, f.payload) == (vec["type"], vec["seq"], payload)
    assert f.raw == bytes.fromhex(vec["frame_hex"])
    assert f.message == msg
    got = f.message.to_fields()
    if vec["name"] == "RUN_SCENARIO":
        got = {**got, "n1": len(got["coils1"]), "n2": len(got["coils2"])}
    assert got == vec["fields"]


def _feed(direction: str, chunks: list[bytes]) -> tuple[list[dict[str, Any]], dict[str, int]]:
    dec = Decoder(direction)  # type: ignore[arg-type]
    frames = [f for c in chunks for f in dec.feed(c)]
    assert dec.pending_bytes <= 103
    return (
        [{"type": f.type, "seq": f.seq, "payload_hex": f.payload.hex()} for f in frames],
        dec.stats.as_dict(),
    )


def _check(stream: dict[str, Any], chunks: list[bytes]) -> None:
    frames, stats = _feed(stream["direction"], chunks)
    assert frames == stream["expect_frames"]
    assert {k: stats[k] for k in stream["expect_stats"]} == stream["expect_stats"]
    errors = sum(v for k, v in stream["expect_stats"].items() if k not in ("frames", "bytes_discarded"))
    assert stats["resyncs"] == errors


REQUIRED_STREAMS = (
    "bad_crc_then_valid", "bad_cobs_then_valid", "too_short_then_valid", "bad_version_then_valid",
    "unknown_type_to_host", "unknown_type_to_device", "bad_length_to_host", "bad_length_to_device",
    "oversize_then_valid", "garbage_between_frames", "zero_runs", "truncated_frames",
    "flipped_byte_each_position", "mixed_realistic_to_host", "split_every_offset",
)  # fmt: skip
STAT_KEYS = {
    "frames", "bad_cobs", "too_short", "bad_crc", "bad_version", "unknown_type", "bad_length", "oversize",
    "bytes_discarded",
}  # fmt: skip


def test_stream_names(stream_vectors: list[dict[str, Any]]) -> None:
    names = {s["name"] for s in stream_vectors}
    assert not set(REQUIRED_STREAMS) - names
    for s in stream_vectors:
        assert set(s["expect_stats"]) == STAT_KEYS


def test_streams_whole_bytewise_and_random_chunks(stream_vectors: list[dict[str, Any]]) -> None:
    rng = random.Random(7)
    for s in stream_vectors:
        wire = bytes.fromhex(s["wire_hex"])
        _check(s, [wire])
        _check(s, [wire[i : i + 1] for i in range(len(wire))])
        for _ in range(5):
            chunks, i = [], 0
            while i < len(wire):
                n = rng.randint(1, 64)
                chunks.append(wire[i : i + n])
                i += n
            _check(s, chunks)


def test_streams_split_at_every_offset(stream_vectors: list[dict[str, Any]]) -> None:
    for s in stream_vectors:
        wire = bytes.fromhex(s["wire_hex"])
        if len(wire) > 600:
            continue
        for k in range(len(wire) + 1):
            _check(s, [wire[:k], wire[k:]])


def test_checked_in_vectors_equal_generator_output(vectors_dir: Path) -> None:
    r = subprocess.run(
        [sys.executable, str(vectors_dir / "generate.py"), "--check"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, f"protocol/vectors/ drifted from generate.py; rerun it:\n{r.stderr}"
