#!/usr/bin/env python3
"""Generate the shared protocol test vectors (deterministic): messages.json, streams.json, corpus/.

Length: over 800 lines: an independent reference model of SPEC 2-3 (framing and every message layout),
kept in one file on purpose, apart from protocol/, so that the vectors do not come from the code they test.

    .venv/bin/python protocol/vectors/generate.py          # (re)write the files next to this script
    .venv/bin/python protocol/vectors/generate.py --check  # exit 1 if the checked-in files differ

Message vectors come from the Python encoder. Stream expectations do *not* come from the Python decoder:
each stream is assembled from delimited chunks, and a small reference model written here from SPEC §2.1
(byte-wise COBS decoding, a hand-written table of minimum payload lengths) says what every chunk must
count. The generator then checks that ``emass.protocol.frames.Decoder`` agrees, fed at once and byte by
byte, before it writes anything.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import random
import struct
import sys
from binascii import crc_hqx
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from emass.protocol.frames import Decoder, encode_frame, encode_message
from emass.protocol.messages import (
    F32_MAX,
    GET_PARAM_ALL,
    PARAM_SPECS,
    PROTOCOL_VERSION,
    Ack,
    Arm,
    Board,
    Capability,
    ClearFaults,
    CoilOutputs,
    CoilRecord,
    CoilState,
    ControlLaw,
    DeviceHeartbeat,
    DeviceState,
    Disarm,
    ErrorCode,
    Estop,
    Fault,
    FaultCode,
    GateEvent,
    GetParam,
    Hello,
    HelloReply,
    HostHeartbeat,
    MagnetFlags,
    MagnetState,
    Message,
    MsgType,
    Nack,
    Param,
    ParamValue,
    RunFlags,
    RunScenario,
    Scenario,
    ScenarioResult,
    ScenarioState,
    ScenarioStatus,
    SetCoil,
    SetEstimate,
    SetParam,
    StepMagnet,
    StopScenario,
    TareTilt,
    Text,
    TextLevel,
    TiltSample,
)

HERE = Path(__file__).resolve().parent
MESSAGES_JSON = "messages.json"
STREAMS_JSON = "streams.json"
CORPUS_DIR = "corpus"
COUNTERS = (
    "frames",
    "bad_cobs",
    "too_short",
    "bad_crc",
    "bad_version",
    "unknown_type",
    "bad_length",
    "oversize",
)


def f32(x: float) -> float:
    """``x`` rounded to binary32 (so that the JSON number is exactly the wire value)."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


# ---------------------------------------------------------------- message vectors


def message_vectors() -> list[tuple[Message, int]]:
    """(message, seq) pairs: every type at edge values (zeros, maxima, 0x00 bytes, empty/full parts)."""
    h = "to_host"
    del h
    v: list[tuple[Message, int]] = []
    # host -> device
    v += [(Hello(host_protocol=1), 0), (Hello(host_protocol=0), 65535), (Hello(host_protocol=255), 256)]
    v += [(HostHeartbeat(0), 0), (HostHeartbeat(0xFFFF_FFFF), 65535), (HostHeartbeat(0x0100_0001), 1)]
    for cls in (Arm, Disarm, Estop, StopScenario, TareTilt, ClearFaults):
        v += [(cls(), 0), (cls(), 65535), (cls(), 0x0100)]
    for spec in PARAM_SPECS.values():
        v.append((SetParam(param=spec.param, value=f32(spec.default)), int(spec.param)))
    v += [
        (SetParam(param=Param.I_MAX_A, value=0.0), 0),
        (SetParam(param=Param.I_MAX_A, value=10.0), 65535),
        (SetParam(param=Param.STEP_DWELL_S, value=f32(0.01)), 2),
        (SetParam(param=Param.DUTY_WINDOW_S, value=600.0), 3),
        (SetParam(param=Param.CONTROL_LAW, value=11.0), 4),
        (SetParam(param=Param.HOLD_CURRENT_A, value=1.25), 5),
    ]
    v += [(GetParam(param=GET_PARAM_ALL), 0), (GetParam(param=Param.I_MAX_A), 65535)]
    v += [(GetParam(param=Param.HOLD_CURRENT_A), 7)]
    v += [
        (SetCoil(coil=0, current_ma=0, max_on_ms=0), 0),
        (SetCoil(coil=31, current_ma=10000, max_on_ms=60000), 65535),
        (SetCoil(coil=8, current_ma=-10000, max_on_ms=5000), 9),
        (SetCoil(coil=16, current_ma=-1, max_on_ms=256), 0x1234),
    ]
    v += [
        (RunScenario(scenario=Scenario.MOTOR_I), 0),
        (RunScenario(scenario=Scenario.MOTOR_IV, law=ControlLaw.EQ13, flags=RunFlags.IDEAL_SENSING), 65535),
        (RunScenario(scenario=Scenario.MOTOR_II, law=ControlLaw.STEPPING), 2),
        (RunScenario(scenario=Scenario.MOTOR_III, law=ControlLaw.EQ11), 3),
        (RunScenario(scenario=Scenario.NEUTRAL, law=ControlLaw.IMPROVED), 4),
        (RunScenario(scenario=Scenario.CUSTOM, law=ControlLaw.EQ12, target1_cdeg=0, target2_cdeg=35999), 5),
        (
            RunScenario(
                scenario=Scenario.CUSTOM,
                law=ControlLaw.EQ13,
                target1_cdeg=15750,
                target2_cdeg=20250,
                coils1=tuple(range(9, 15)),
                coils2=tuple(range(23, 17, -1)),
            ),
            6,
        ),
        (
            RunScenario(
                scenario=Scenario.CUSTOM,
                law=ControlLaw.STEPPING,
                target1_cdeg=256,
                target2_cdeg=35999,
                coils1=tuple(i % 32 for i in range(32)),
                coils2=tuple(31 - i % 32 for i in range(32)),
            ),
            7,
        ),
        (RunScenario(scenario=Scenario.CUSTOM, target1_cdeg=100, coils1=(0,), coils2=()), 8),
        (RunScenario(scenario=Scenario.CUSTOM, target2_cdeg=100, coils1=(), coils2=(31, 0)), 9),
    ]
    v += [(StepMagnet(magnet=0, steps=0), 0), (StepMagnet(magnet=1, steps=127), 65535)]
    v += [(StepMagnet(magnet=0, steps=-128), 2), (StepMagnet(magnet=1, steps=-1), 3)]
    v += [(SetEstimate(0, 0), 0), (SetEstimate(35999, 35999), 65535), (SetEstimate(9000, 27000), 256)]
    # device -> host
    v += [
        (DeviceHeartbeat(0, DeviceState.IDLE, 0, 0, 0, 0), 0),
        (DeviceHeartbeat(0xFFFF_FFFF, DeviceState.ESTOP, 0x1FF, 0xFFFF, 0xFFFF, 0xFFFF), 65535),
        (
            DeviceHeartbeat(
                200_000, DeviceState.FAULT, FaultCode.WATCHDOG.mask | FaultCode.TILT_LIMIT.mask, 5, 1, 0
            ),
            3,
        ),
        (DeviceHeartbeat(1_000_000, DeviceState.ARMED, 0, 256, 0, 1), 4),
        (DeviceHeartbeat(2_000_000, DeviceState.RUNNING, 0, 1000, 2, 0), 5),
    ]
    v += [
        (
            HelloReply(
                1,
                0,
                0,
                1,
                0,
                bytes.fromhex("7a475d6dbacb42f7"),
                Board.ARDUINO_MEGA_2560,
                32,
                32,
                Capability.IMU | Capability.SERIAL1 | Capability.HW_WATCHDOG,
                1234567,
                96,
            ),
            0,
        ),
        (HelloReply(0, 0, 0, 0, 0, bytes(8), Board.UNKNOWN, 0, 0, Capability.NONE, 0, 0), 65535),
        (
            HelloReply(
                255,
                255,
                255,
                255,
                255,
                b"\xff" * 8,
                Board.EMULATED,
                32,
                32,
                Capability(0x1F),
                0xFFFF_FFFF,
                255,
            ),
            1,
        ),
        (
            HelloReply(
                1,
                0,
                0,
                2,
                3,
                bytes.fromhex("00010203040506ff"),
                Board.SIMULATED,
                32,
                32,
                Capability.IMU | Capability.BIDIRECTIONAL | Capability.SIMULATED,
                0,
                96,
            ),
            2,
        ),
    ]
    v += [(Ack(0, MsgType.HELLO), 0), (Ack(65535, MsgType.CLEAR_FAULTS), 65535), (Ack(256, MsgType.ARM), 1)]
    v += [(Nack(0, MsgType.HELLO, ErrorCode.UNKNOWN_TYPE), 0), (Nack(65535, 0xFF, ErrorCode.BUSY), 65535)]
    v += [
        (Nack(7, 0x3F, ErrorCode.UNKNOWN_TYPE), 7),
        (Nack(12, MsgType.SET_COIL, ErrorCode.OUT_OF_RANGE), 12),
    ]
    v += [
        (Nack(13, MsgType.SET_PARAM, ErrorCode.BAD_PARAM), 13),
        (Nack(14, MsgType.ARM, ErrorCode.FAULT_ACTIVE), 14),
    ]
    for spec in PARAM_SPECS.values():
        v.append((ParamValue(spec.param, f32(spec.default)), 100 + int(spec.param)))
    v += [
        (ParamValue(Param.I_MAX_A, 0.0), 0),
        (ParamValue(Param.HOLD_CURRENT_A, F32_MAX), 65535),
        (ParamValue(Param.DEAD_BAND_DEG, -F32_MAX), 1),
        (ParamValue(Param.STEP_DWELL_S, -1.25), 2),
        (ParamValue(Param.STEP_DWELL_S, 0.5), 3),
        (ParamValue(Param.PARK_DEG_1, f32(1.401298464324817e-45)), 4),  # smallest subnormal
    ]
    v += [
        (
            ScenarioStatus(
                0, Scenario.CUSTOM, ControlLaw.DEFAULT, ScenarioState.IDLE, ScenarioResult.NONE, 0, 0, 0, 0
            ),
            0,
        ),
        (
            ScenarioStatus(
                0xFFFF_FFFF,
                Scenario.NEUTRAL,
                ControlLaw.EQ13,
                ScenarioState.FAILED,
                ScenarioResult.MAGNET_LOST,
                100,
                0xFFFF_FFFF,
                35999,
                35999,
            ),
            65535,
        ),
        (
            ScenarioStatus(
                1_500_000,
                Scenario.MOTOR_I,
                ControlLaw.EQ13,
                ScenarioState.RUNNING,
                ScenarioResult.NONE,
                42,
                500_000,
                12000,
                24000,
            ),
            10,
        ),
        (
            ScenarioStatus(
                3_000_000,
                Scenario.MOTOR_I,
                ControlLaw.EQ13,
                ScenarioState.SETTLED,
                ScenarioResult.OK,
                100,
                2_000_000,
                15750,
                20250,
            ),
            11,
        ),
        (
            ScenarioStatus(
                4_000_000,
                Scenario.MOTOR_II,
                ControlLaw.STEPPING,
                ScenarioState.FAILED,
                ScenarioResult.TIMEOUT,
                80,
                10_000_000,
                24000,
                29250,
            ),
            12,
        ),
        (
            ScenarioStatus(
                5_000_000,
                Scenario.MOTOR_III,
                ControlLaw.EQ11,
                ScenarioState.ABORTED,
                ScenarioResult.ABORTED,
                10,
                256,
                2250,
                33750,
            ),
            13,
        ),
        (
            ScenarioStatus(
                6_000_000,
                Scenario.MOTOR_IV,
                ControlLaw.IMPROVED,
                ScenarioState.FAILED,
                ScenarioResult.FAULT,
                5,
                1,
                6750,
                11250,
            ),
            14,
        ),
    ]
    v += [
        (GateEvent(0, 0, 0, 0), 0),
        (GateEvent(65535, 0xFFFF_FFFF, 31, 1), 65535),
        (GateEvent(256, 0x0001_0000, 8, 1), 256),
        (GateEvent(1, 123_456, 24, 0), 1),
    ]
    v += [
        (TiltSample(0, 0, 0, 0), 0),
        (TiltSample(65535, 0xFFFF_FFFF, 32767, 32767), 65535),
        (TiltSample(1, 10_000, -32768, -32768), 1),
        (TiltSample(256, 20_000, -150, 275), 256),
    ]
    v += [
        (CoilState(0, 0, 0, ()), 0),
        (CoilState(65535, 0xFFFF_FFFF, 0xFFFF_FFFF, tuple(range(-16000, 16000, 1000))), 65535),
        (CoilState(1, 100, 1 << 9, (10000,)), 1),
        (CoilState(2, 200, (1 << 0) | (1 << 31), (-10000, 256)), 2),
        (CoilState(3, 300, 0xFFFF_FFFF, (32767,) * 16 + (-32768,) * 16), 3),
        (CoilState.from_currents(4, 400, [0] * 9 + [5000, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, -5000]), 4),
    ]
    # COIL_RECORD (SPEC 3.2.1): references, one- and two-run literals, the STATE forms (mask, reversed
    # coils, custom currents), the time-step escape, the all-off state, 96 bytes, and the improved law's
    # drive/brake alternation the firmware records most
    off, drive, brake = CoilOutputs(), CoilOutputs(0b11 << 9), CoilOutputs(0b11 << 11)
    both = CoilOutputs((0b11 << 9) | (0b11 << 20))
    v += [
        (CoilRecord(0, 0, 0, 0, 0, off, ()), 0),
        (CoilRecord(65535, 65535, 65535, 0xFFFF_FFFF, 10000, CoilOutputs(0xFFFF_FFFF), ()), 65535),
        (CoilRecord(1, 17, 0, 1_000_000, 10000, off,
                    ((1040, drive), (980, brake), (1000, drive), (1020, brake), (2000, both), (960, drive),
                     (8190, off), (8191, drive), (0xFFFF_FFFF, off))), 1),
        (CoilRecord(2, 300, 4, 5000, 10000, drive,
                    ((10, CoilOutputs(0x5555_5555)),  # more than 7 runs: the mask form
                     (20, CoilOutputs((1 << 0) | (1 << 31), 1 << 31)),  # a reversed coil
                     (30, CoilOutputs(0b111 << 4, 0, (3000, 10000, 250))),  # custom currents
                     (40, CoilOutputs(0xFF << 8)),  # a run of 8
                     (50, CoilOutputs(0x1FF << 8)),  # 9 coils: two runs
                     (60, CoilOutputs(0b111 << 4, 0, (3000, 10000, 250))),  # custom again: never a reference
                     (70, drive))), 2),
        (CoilRecord(3, 7, 0, 123, 5000, CoilOutputs(0b11, 0b10, (5000, 7000)),
                    ((1, CoilOutputs(0b11, 0b10)),)), 3),
    ]
    chatter = tuple((1000 + 7 * k, (drive, brake, both)[k % 3] if k % 5 else off) for k in range(60))
    full = CoilRecord(4, 1000, 0, 42, 10000, brake, ())
    n = 0
    while len(CoilRecord.unchecked(4, 1000, 0, 42, 10000, brake, chatter[: n + 1]).to_payload()) <= 96:
        n += 1
    v += [(dataclasses.replace(full, entries=chatter[:n]), 4)]
    assert len(v[-1][0].to_payload()) >= 95
    all_flags = MagnetFlags(0xF)
    v += [
        (MagnetState(0, 0, 0, 0, 0, 0, MagnetFlags.NONE), 0),
        (MagnetState(65535, 0xFFFF_FFFF, 35999, 32767, 35999, 32767, all_flags), 65535),
        (
            MagnetState(
                1, 1000, 9000, -32768, 27000, -32768, MagnetFlags.MAGNET1_VALID | MagnetFlags.MAGNET2_VALID
            ),
            1,
        ),
        (
            MagnetState(
                256, 2000, 15750, 125, 20250, -125, MagnetFlags.MAGNET1_VALID | MagnetFlags.MAGNET2_LOST
            ),
            2,
        ),
    ]
    v += [(Fault(0, FaultCode.WATCHDOG, 0), 0), (Fault(0xFFFF_FFFF, FaultCode.RESET, 0xFF), 65535)]
    v += [
        (Fault(1234, FaultCode(c), c) if c != 9 else Fault(1, FaultCode.RESET, 0b0001), c)
        for c in range(2, 10)
    ]
    v += [
        (Text(TextLevel.DEBUG, ""), 0),
        (Text(TextLevel.ERROR, "x" * 95), 65535),  # payload of exactly MAX_PAYLOAD bytes
        (Text(TextLevel.INFO, "E-MASS fw 0.1.0 ready"), 1),
        (Text(TextLevel.WARNING, "coil 9 at 0.5 duty, 20\u00b0C \u2192 ok"), 2),
        (Text(TextLevel.INFO, "\u00e9" * 47 + "z"), 3),  # 95 bytes of 2-byte UTF-8 + 1
    ]
    return v


def vector_fields(msg: Message) -> dict[str, Any]:
    fields = msg.to_fields()
    if isinstance(msg, RunScenario):
        # the format writes n1/n2 explicitly after the targets (wire order)
        ordered: dict[str, Any] = {}
        for k, val in fields.items():
            if k == "coils1":
                ordered["n1"] = msg.n1
                ordered["n2"] = msg.n2
            ordered[k] = val
        fields = ordered
    return fields


def build_messages() -> dict[str, Any]:
    out = []
    for msg, seq in message_vectors():
        payload = msg.to_payload()
        # the vector holds what a receiver decodes, so it is exact (f32 values, enum ints)
        decoded = type(msg).from_payload(payload)
        if decoded.to_payload() != payload or decoded != msg:
            raise SystemExit(f"vector does not round-trip: {msg!r}")
        out.append(
            {
                "name": msg.NAME,
                "type": int(msg.TYPE),
                "direction": msg.DIRECTION,
                "seq": seq,
                "fields": vector_fields(decoded),
                "payload_hex": payload.hex(),
                "frame_hex": encode_message(msg, seq).hex(),
            }
        )
    return {"protocol_version": PROTOCOL_VERSION, "max_payload": 96, "messages": out}


# ---------------------------------------------------------------- reference receiver model (SPEC §2.1)

# Minimum payload lengths by direction, written from SPEC §3 independently of messages.py.
MIN_LEN_TO_DEVICE = {
    0x01: 1,
    0x02: 4,
    0x03: 0,
    0x04: 0,
    0x05: 0,
    0x06: 5,
    0x07: 1,
    0x08: 5,
    0x09: 9,
    0x0A: 0,
    0x0B: 0,
    0x0C: 2,
    0x0D: 4,
    0x0E: 0,
}
MIN_LEN_TO_HOST = {
    0x02: 13,  # device HEARTBEAT: u32 u8 u16 u16 u16 u16
    0x41: 23,
    0x42: 3,
    0x43: 4,
    0x44: 5,
    0x45: 17,
    0x46: 8,
    0x47: 10,
    0x48: 10,
    0x49: 15,
    0x4A: 6,
    0x4B: 1,
    0x4C: 14,  # COIL_RECORD: counter index lost t0_us level_ma n, and the base state's code
}


def ref_cobs_decode(enc: bytes) -> bytes | None:
    """Byte-wise COBS decoding; None when a code byte points past the end (or a 0x00 is present)."""
    out = bytearray()
    i = 0
    while i < len(enc):
        code = enc[i]
        if code == 0 or i + code > len(enc):
            return None
        out += enc[i + 1 : i + code]
        i += code
        if code < 0xFF and i < len(enc):
            out.append(0)
    return bytes(out)


def ref_coil_record_ok(p: bytes) -> bool:
    """Whether a COIL_RECORD payload holds its n entries (SPEC 3.2.1), by a walk written from the SPEC."""
    pos = 13

    def state(kind: int) -> bool:
        nonlocal pos
        if kind in (5, 6):
            pos += kind - 4
            return pos <= len(p)
        if pos >= len(p):
            return False
        code = p[pos]
        pos += 1
        if code >= 0x40 or (code & 0x20 and code & 0x07):
            return False
        if code & 0x20:
            energised = int.from_bytes(p[pos:pos + 4], "little")
            pos += 4
        else:
            energised = 0
            for b in p[pos:pos + (code & 7)]:
                for k in range((b >> 5) + 1):
                    energised |= 1 << ((b & 31) + k) % 32
            pos += code & 7
        pos += 4 if code & 0x08 else 0
        pos += 2 * bin(energised).count("1") if code & 0x10 else 0
        return pos <= len(p)

    if not state(7):
        return False
    known = 1
    for _ in range(p[12]):
        if pos + 2 > len(p):
            return False
        tok = p[pos] | p[pos + 1] << 8
        pos += 2 + (4 if tok & 0x1FFF == 0x1FFF else 0)
        ref = tok >> 13
        if ref <= 4:
            if ref + 1 >= known:
                return False
        elif not state(ref):
            return False
        else:
            known = min(known + 1, 6)
        if pos > len(p):
            return False
    return True


def ref_outcome(enc: bytes, direction: str) -> str:
    """What a receiver counts for the encoded bytes of one delimited chunk (non-empty)."""
    if len(enc) > 103:
        return "oversize"
    frame = ref_cobs_decode(enc)
    if frame is None:
        return "bad_cobs"
    if len(frame) < 6:
        return "too_short"
    if crc_hqx(frame[:-2], 0) != frame[-2] + 256 * frame[-1]:
        return "bad_crc"
    if frame[0] != 1:
        return "bad_version"
    table = MIN_LEN_TO_HOST if direction == "to_host" else MIN_LEN_TO_DEVICE
    t = frame[1]
    if t not in table:
        return "unknown_type"
    p = frame[4:-2]
    if len(p) < table[t]:
        return "bad_length"
    if direction == "to_host" and t == 0x48:
        energised = int.from_bytes(p[6:10], "little")
        if len(p) < 10 + 2 * bin(energised).count("1"):
            return "bad_length"
    if direction == "to_host" and t == 0x4C and not ref_coil_record_ok(p):
        return "bad_length"
    if direction == "to_device" and t == 0x09:
        n1, n2 = p[7], p[8]
        if n1 + n2 > 64 or len(p) < 9 + n1 + n2:
            return "bad_length"
    return "frames"


def ref_expect(wire: bytes, direction: str) -> tuple[list[dict[str, Any]], dict[str, int]]:
    """Expected frames and stats of a whole stream under the reference model."""
    stats = dict.fromkeys((*COUNTERS, "bytes_discarded"), 0)
    frames: list[dict[str, Any]] = []
    chunks = wire.split(b"\x00")
    tail = chunks.pop()  # bytes after the last delimiter: an unfinished frame
    for enc in chunks:
        if not enc:
            continue
        outcome = ref_outcome(enc, direction)
        stats[outcome] += 1
        if outcome == "frames":
            frame = ref_cobs_decode(enc)
            assert frame is not None
            frames.append(
                {"type": frame[1], "seq": frame[2] | frame[3] << 8, "payload_hex": frame[4:-2].hex()}
            )
        else:
            stats["bytes_discarded"] += len(enc)
    if len(tail) > 103:  # an unfinished frame is dropped as soon as it exceeds 103 bytes
        stats["oversize"] += 1
        stats["bytes_discarded"] += len(tail)
    return frames, stats


# ---------------------------------------------------------------- streams


def frame_hex_payload(msg_type: int, seq: int, payload: bytes, version: int = 1) -> bytes:
    return encode_frame(msg_type, seq, payload, version=version)


def cobs_raw(frame: bytes) -> bytes:
    """COBS-encode arbitrary frame bytes (with whatever CRC they carry) and delimit them."""
    from cobs import cobs

    return cobs.encode(frame) + b"\x00"


def with_crc(body: bytes) -> bytes:
    crc = crc_hqx(body, 0)
    return body + bytes((crc & 0xFF, crc >> 8))


def stream_defs() -> list[tuple[str, str, str, bytes]]:
    """(name, direction, description, wire bytes)."""
    rng = random.Random(20261212)
    gate = encode_message(GateEvent(7, 1_000_000, 12, 1), 1)
    gate2 = encode_message(GateEvent(8, 1_000_250, 12, 0), 2)
    tilt = encode_message(TiltSample(3, 1_000_500, -150, 275), 3)
    s: list[tuple[str, str, str, bytes]] = []

    s.append(("valid_single", "to_host", "one GATE_EVENT frame", gate))
    s.append(
        (
            "valid_with_leading_delimiter",
            "to_host",
            "a 0x00 before the frame (sender resync after idle) is not an error",
            b"\x00" + gate,
        )
    )

    bad = bytearray(gate)
    bad[-3] ^= 0x01  # the CRC's high byte, still non-zero
    s.append(
        (
            "bad_crc_then_valid",
            "to_host",
            "a GATE_EVENT with a corrupted CRC byte, then a valid one",
            bytes(bad) + gate2,
        )
    )

    s.append(
        (
            "bad_cobs_then_valid",
            "to_host",
            "a COBS code byte pointing past the delimiter, then a frame",
            b"\x05\x01\x02\x00" + gate,
        )
    )
    s.append(
        (
            "bad_cobs_last_code",
            "to_host",
            "valid COBS blocks followed by a last code byte that points past the end",
            b"\x02\x01\x03\x00" + gate,
        )
    )

    s.append(
        (
            "too_short_then_valid",
            "to_host",
            "decoded frames of 0..5 bytes, each delimited, then a frame",
            b"".join(cobs_raw(bytes(range(1, 1 + n))) for n in range(0, 6)) + gate,
        )
    )

    s.append(
        (
            "bad_version_then_valid",
            "to_host",
            "a CRC-valid GATE_EVENT of protocol version 2, then version 1",
            encode_frame(0x46, 9, GateEvent(1, 2, 3, 1).to_payload(), version=2)
            + encode_frame(0x46, 10, GateEvent(1, 2, 3, 1).to_payload(), version=0)
            + gate,
        )
    )

    s.append(
        (
            "unknown_type_to_host",
            "to_host",
            "CRC-valid frames of types a host does not know: 0x40, 0x7F, 0x80, 0xFF and commands 0x01, 0x03",
            b"".join(
                encode_frame(t, 20 + i, b"\x01\x02")
                for i, t in enumerate((0x40, 0x7F, 0x80, 0xFF, 0x01, 0x03))
            )
            + gate,
        )
    )
    s.append(
        (
            "unknown_type_to_device",
            "to_device",
            "CRC-valid frames of types a device does not know: 0x0F, 0x3F, 0x00 and device types 0x41, 0x46",
            b"".join(encode_frame(t, 30 + i, b"") for i, t in enumerate((0x0F, 0x3F, 0x00, 0x41, 0x46)))
            + encode_message(Arm(), 40),
        )
    )

    short_to_host = [
        encode_frame(0x46, 50, GateEvent(1, 2, 3, 1).to_payload()[:7]),
        encode_frame(0x47, 51, b""),
        encode_frame(0x02, 52, HostHeartbeat(5).to_payload()),  # host layout is too short for a device HB
        encode_frame(0x41, 53, b"\x01" * 22),
        encode_frame(0x48, 54, CoilState(1, 2, 0b111, (1, 2, 3)).to_payload()[:-2]),  # 3 bits, 2 currents
        encode_frame(0x48, 55, struct.pack("<HII", 1, 2, 0xFFFF_FFFF) + b"\x01\x00" * 31),
        encode_frame(0x4B, 56, b""),
        encode_frame(0x4A, 57, b"\x00" * 5),
    ]
    rec = CoilRecord(1, 2, 0, 3, 10000, CoilOutputs(0b11),
                     ((1000, CoilOutputs(0b1100)), (1000, CoilOutputs(0b11))))
    rec_p = rec.to_payload()
    short_to_host += [
        encode_frame(0x4C, 58, rec_p[:13]),  # no base state
        encode_frame(0x4C, 59, rec_p[:-2]),  # n = 2 but one entry
        encode_frame(0x4C, 60, rec_p[:12] + b"\x01\x00" + struct.pack("<H", 1000 | 1 << 13)),  # state 2 of 1
        encode_frame(0x4C, 61, rec_p[:12] + b"\x00\x40"),  # reserved bits of a state code
        encode_frame(0x4C, 62, rec_p[:12] + b"\x00\x11\x09\x10"),  # custom currents cut short
    ]
    s.append(
        (
            "bad_length_to_host",
            "to_host",
            "CRC-valid frames too short for their type (fixed part, COIL_STATE currents vs popcount, TEXT, "
            "COIL_RECORD entries, references and states)",
            b"".join(short_to_host) + gate,
        )
    )
    run = RunScenario(
        scenario=0, target1_cdeg=100, target2_cdeg=200, coils1=(1, 2, 3), coils2=(4,)
    ).to_payload()
    short_to_device = [
        encode_frame(0x01, 60, b""),
        encode_frame(0x06, 61, b"\x01\x00\x00\x20"),
        encode_frame(0x08, 62, b"\x00\x10\x00\x00"),
        encode_frame(0x09, 63, run[:-1]),  # n1 + n2 = 4 but only 3 coil bytes
        encode_frame(0x09, 64, run[:7] + bytes((40, 25)) + bytes(65)),  # n1 + n2 = 65 > 64, bytes present
        encode_frame(0x09, 65, run[:8]),  # no n2
        encode_frame(0x0C, 66, b"\x01"),
        encode_frame(0x0D, 67, b"\x10\x27\x30"),
        encode_frame(0x02, 68, b"\x00\x00\x00"),
    ]
    s.append(
        (
            "bad_length_to_device",
            "to_device",
            "CRC-valid commands too short for their type (fixed part, RUN_SCENARIO n1+n2 vs length and > 64)",
            b"".join(short_to_device) + encode_message(Arm(), 69),
        )
    )

    s.append(
        (
            "longer_payload_accepted_to_host",
            "to_host",
            "payloads longer than the known fields are delivered (SPEC §7): "
            "GATE_EVENT +4, COIL_STATE +1, TEXT 96, COIL_RECORD +2",
            encode_frame(0x46, 70, GateEvent(1, 2, 3, 1).to_payload() + b"\x00\xaa\x00\xbb")
            + encode_frame(0x4C, 74, rec_p + b"\x01\x02")
            + encode_frame(0x48, 71, CoilState(1, 2, 0b11, (5, -5)).to_payload() + b"\x07")
            + encode_frame(0x4B, 72, b"\x01" + b"t" * 95)
            + encode_frame(0x02, 73, DeviceHeartbeat(1, 0, 0, 0, 0, 0).to_payload() + b"\x00" * 10),
        )
    )
    s.append(
        (
            "longer_payload_accepted_to_device",
            "to_device",
            "longer command payloads are delivered: device HEARTBEAT layout read as host HEARTBEAT, "
            "RUN_SCENARIO with bytes after its coils, ARM with a payload",
            encode_frame(0x02, 80, DeviceHeartbeat(1, 0, 0, 0, 0, 0).to_payload())
            + encode_frame(0x09, 81, run + b"\x00\x01")
            + encode_frame(0x03, 82, b"\x00"),
        )
    )

    s.append(
        (
            "oversize_then_valid",
            "to_host",
            "300 non-zero bytes before a delimiter, then a valid frame",
            bytes(rng.randrange(1, 256) for _ in range(300)) + b"\x00" + gate,
        )
    )
    s.append(
        (
            "oversize_boundary",
            "to_host",
            "103 bytes 0x01 (the longest legal encoding: it decodes to 102 zero bytes whose CRC 0x0000 is "
            "valid, so bad_version, not oversize), then 104 bytes 0x01 (oversize)",
            b"\x01" * 103 + b"\x00" + b"\x01" * 104 + b"\x00" + gate,
        )
    )
    s.append(
        (
            "oversize_unterminated",
            "to_host",
            "a valid frame, then 200 non-zero bytes without a delimiter: oversize is counted at the "
            "104th byte "
            "and every byte of it counts as discarded as it arrives",
            gate + b"\x02" * 200,
        )
    )
    s.append(
        (
            "unterminated_tail",
            "to_host",
            "a valid frame, then the first half of another (not counted)",
            gate + gate2[: len(gate2) // 2],
        )
    )

    s.append(
        (
            "zero_runs",
            "to_host",
            "runs of 0x00 before, between and after frames are ignored",
            b"\x00" * 5 + gate + b"\x00" * 17 + tilt + b"\x00" * 3 + gate2 + b"\x00" * 8,
        )
    )
    s.append(("only_zeros", "to_host", "300 delimiters and nothing else", b"\x00" * 300))

    garbage_parts = []
    for i in range(6):
        junk = bytes(rng.randrange(1, 256) for _ in range(rng.randrange(1, 40)))
        garbage_parts.append(
            junk + b"\x00" + encode_message(GateEvent(100 + i, 3_000_000 + i, i, i & 1), 100 + i)
        )
    s.append(
        (
            "garbage_between_frames",
            "to_host",
            "random non-zero junk ended by a delimiter before each of 6 valid frames",
            b"".join(garbage_parts),
        )
    )
    noisy = bytes(rng.randrange(0, 256) for _ in range(400))
    s.append(
        (
            "random_noise_then_valid",
            "to_host",
            "400 random bytes (zeros included), then 0x00 and 2 frames",
            noisy + b"\x00" + gate + tilt,
        )
    )

    truncated = []
    for cut in (1, 2, 3, 5, len(gate) - 2):
        truncated.append(gate[: len(gate) - 1 - cut] + b"\x00" + gate2)
    s.append(
        (
            "truncated_frames",
            "to_host",
            "GATE_EVENT frames missing their last 1, 2, 3, 5 and all but one bytes before the delimiter, "
            "each followed by a valid frame",
            b"".join(truncated),
        )
    )

    flips = []
    for pos in range(len(gate) - 1):
        b = bytearray(gate)
        b[pos] ^= 0x01
        flips.append(bytes(b) + tilt)
    s.append(
        (
            "flipped_byte_each_position",
            "to_host",
            "a GATE_EVENT with bit 0 flipped at each encoded position (a flip may create a 0x00), "
            "each followed by a valid TILT_SAMPLE",
            b"".join(flips),
        )
    )
    flips = []
    for pos in range(len(tilt) - 1):
        b = bytearray(tilt)
        b[pos] ^= 0x80
        flips.append(bytes(b) + gate)
    s.append(
        (
            "flipped_high_bit_each_position",
            "to_host",
            "a TILT_SAMPLE with bit 7 flipped at each encoded position, each followed by a GATE_EVENT",
            b"".join(flips),
        )
    )

    longest = encode_message(Text(TextLevel.INFO, "".join(chr(0x41 + i % 26) for i in range(95))), 0x0100)
    s.append(
        (
            "split_every_offset",
            "to_host",
            "one frame of MAX_PAYLOAD bytes (payload with a 0x00-containing seq); tests feed it split "
            "at every "
            "offset",
            longest,
        )
    )
    zeros_payload = encode_frame(0x4B, 0, b"\x00" * 96)
    s.append(
        (
            "max_payload_all_zero",
            "to_host",
            "a TEXT frame whose 96 payload bytes are all 0x00 (many COBS blocks), seq 0",
            zeros_payload,
        )
    )

    # A realistic session as a host sees it.
    seq = 0
    counter = {t: 0 for t in ("gate", "tilt", "coil", "mag")}
    parts: list[bytes] = [b"\x00"]

    def send(msg: Message) -> None:
        nonlocal seq
        parts.append(encode_message(msg, seq & 0xFFFF))
        seq += 1

    send(Ack(0, MsgType.HELLO))
    send(
        HelloReply(
            1,
            0,
            0,
            1,
            0,
            bytes.fromhex("7a475d6dbacb42f7"),
            Board.ARDUINO_MEGA_2560,
            32,
            32,
            Capability.IMU | Capability.SERIAL1,
            10_000,
            96,
        )
    )
    t_us = 10_000
    for k in range(120):
        t_us += 2_500
        if k % 4 == 0:
            send(TiltSample(counter["tilt"], t_us, rng.randrange(-500, 500), rng.randrange(-500, 500)))
            counter["tilt"] += 1
        if k % 3 == 0:
            send(GateEvent(counter["gate"], t_us + 7, (k // 3) % 32, (k // 3) & 1))
            counter["gate"] += 1
        if k % 20 == 0:
            currents = [0] * 32
            currents[9 + k // 20] = 10_000
            send(CoilState.from_currents(counter["coil"], t_us, currents))
            counter["coil"] += 1
        if k % 10 == 0:
            send(
                MagnetState(
                    counter["mag"],
                    t_us,
                    9000 + k * 10,
                    300,
                    27000 - k * 10,
                    -300,
                    MagnetFlags.MAGNET1_VALID | MagnetFlags.MAGNET2_VALID,
                )
            )
            counter["mag"] += 1
        if k % 40 == 0:
            send(DeviceHeartbeat(t_us, DeviceState.RUNNING, 0, 3 + k, 0, 0))
        if k == 50:
            parts.append(b"\x13\x37\xde\xad\x00")  # line noise
        if k == 70:
            b = bytearray(encode_message(GateEvent(counter["gate"], t_us, 1, 1), seq))
            b[5] ^= 0x10
            parts.append(bytes(b))  # corrupted, counts bad_crc; the host sees a seq and counter gap
            seq += 1
            counter["gate"] += 1
        if k == 90:
            send(
                ScenarioStatus(
                    t_us,
                    Scenario.MOTOR_I,
                    ControlLaw.EQ13,
                    ScenarioState.RUNNING,
                    ScenarioResult.NONE,
                    75,
                    t_us - 10_000,
                    14000,
                    21000,
                )
            )
    send(
        ScenarioStatus(
            t_us,
            Scenario.MOTOR_I,
            ControlLaw.EQ13,
            ScenarioState.SETTLED,
            ScenarioResult.OK,
            100,
            t_us - 10_000,
            15750,
            20250,
        )
    )
    send(Text(TextLevel.INFO, "scenario 1 settled"))
    s.append(
        (
            "mixed_realistic_to_host",
            "to_host",
            "a scenario as a host receives it: HELLO_REPLY, tilt/gate/coil/magnet streams, heartbeats, "
            "status, "
            "one burst of line noise and one corrupted GATE_EVENT",
            b"".join(parts),
        )
    )

    cmd_parts: list[bytes] = []
    cmds: Iterable[Message] = (
        Hello(),
        HostHeartbeat(0),
        GetParam(GET_PARAM_ALL),
        SetParam(Param.CONTROL_LAW, 13.0),
        SetParam(Param.I_MAX_A, 2.5),
        Arm(),
        HostHeartbeat(150),
        RunScenario.predefined(Scenario.MOTOR_II),
        HostHeartbeat(300),
        StopScenario(),
        SetCoil(9, 1500, 200),
        StepMagnet(0, -2),
        SetEstimate(9000, 27000),
        TareTilt(),
        Estop(),
        Disarm(),
        ClearFaults(),
    )
    for i, c in enumerate(cmds):
        cmd_parts.append(encode_message(c, i))
        if i == 6:
            cmd_parts.append(b"\xff\xfe\x00")  # noise from a Bluetooth link coming up
    s.append(
        (
            "mixed_commands_to_device",
            "to_device",
            "a host session as a device receives it, with one burst of noise",
            b"".join(cmd_parts),
        )
    )
    return s


def build_streams() -> dict[str, Any]:
    out = []
    for name, direction, description, wire in stream_defs():
        frames, stats = ref_expect(wire, direction)
        out.append(
            {
                "name": name,
                "direction": direction,
                "description": description,
                "wire_hex": wire.hex(),
                "expect_frames": frames,
                "expect_stats": stats,
            }
        )
    return {"streams": out}


def check_against_decoder(streams: dict[str, Any]) -> None:
    """The Python decoder must agree with the reference model, fed at once and byte by byte."""
    for s in streams["streams"]:
        wire = bytes.fromhex(s["wire_hex"])
        for chunks in ([wire], [wire[i : i + 1] for i in range(len(wire))]):
            dec = Decoder(s["direction"])
            frames = [f for c in chunks for f in dec.feed(c)]
            got = [{"type": f.type, "seq": f.seq, "payload_hex": f.payload.hex()} for f in frames]
            stats = dec.stats.as_dict()
            got_stats = {k: stats[k] for k in s["expect_stats"]}
            if got != s["expect_frames"] or got_stats != s["expect_stats"]:
                raise SystemExit(
                    f"stream {s['name']}: Decoder disagrees with the reference model\n"
                    f"  expected {s['expect_stats']}\n  got      {got_stats}"
                )


# ---------------------------------------------------------------- output


def dump(obj: Any) -> str:
    return json.dumps(obj, indent=1, ensure_ascii=False) + "\n"


def render() -> dict[str, bytes]:
    """Every output file (relative path -> content)."""
    messages = build_messages()
    streams = build_streams()
    check_against_decoder(streams)
    files = {MESSAGES_JSON: dump(messages).encode(), STREAMS_JSON: dump(streams).encode()}
    for i, m in enumerate(messages["messages"]):
        files[f"{CORPUS_DIR}/msg_{i:03d}_{m['name'].lower()}_{m['direction']}.bin"] = bytes.fromhex(
            m["frame_hex"]
        )
    for s in streams["streams"]:
        files[f"{CORPUS_DIR}/stream_{s['name']}.bin"] = bytes.fromhex(s["wire_hex"])
    return files


def differences(root: Path, files: dict[str, bytes]) -> list[str]:
    """Paths whose checked-in content differs from ``files`` (or that should not exist)."""
    diff = [
        p for p, content in files.items() if not (root / p).is_file() or (root / p).read_bytes() != content
    ]
    corpus = root / CORPUS_DIR
    if corpus.is_dir():
        diff += [
            f"{CORPUS_DIR}/{p.name} (stale)"
            for p in sorted(corpus.iterdir())
            if f"{CORPUS_DIR}/{p.name}" not in files
        ]
    return diff


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--out", type=Path, default=HERE, help="directory to write (default: next to this script)"
    )
    ap.add_argument("--check", action="store_true", help="compare instead of writing; exit 1 on difference")
    args = ap.parse_args(argv)
    files = render()
    if args.check:
        diff = differences(args.out, files)
        for d in diff:
            print(f"differs: {d}", file=sys.stderr)
        return 1 if diff else 0
    (args.out / CORPUS_DIR).mkdir(parents=True, exist_ok=True)
    for p in sorted((args.out / CORPUS_DIR).iterdir()):
        if f"{CORPUS_DIR}/{p.name}" not in files:
            p.unlink()
    for rel, content in files.items():
        path = args.out / rel
        if not path.is_file() or path.read_bytes() != content:
            path.write_bytes(content)
    n_msg = sum(1 for k in files if k.startswith(f"{CORPUS_DIR}/msg_"))
    n_str = sum(1 for k in files if k.startswith(f"{CORPUS_DIR}/stream_"))
    print(f"wrote {args.out}: {n_msg} message vectors, {n_str} streams, {len(files) - 2} corpus files")
    return 0


if __name__ == "__main__":
    sys.exit(main())
