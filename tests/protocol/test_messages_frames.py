"""Unit tests of messages (validation, decoding, tables) and frames (encoder, decoder, loss tracking)."""

from __future__ import annotations

import importlib.util
import math
import struct
from pathlib import Path

import pytest
from emass.protocol.errors import ConfigError, FrameError, MessageError, ProtocolError
from emass.protocol.frames import (
    Decoder,
    LinkTracker,
    crc16_xmodem,
    decode_frame,
    encode_frame,
    encode_message,
    seq_gap,
)
from emass.protocol.messages import (
    MESSAGES_TO_DEVICE,
    MESSAGES_TO_HOST,
    PARAM_SPECS,
    SCENARIOS,
    CoilState,
    ControlLaw,
    DeviceHeartbeat,
    DeviceState,
    ErrorCode,
    FaultCode,
    GateEvent,
    GetParam,
    Hello,
    HelloReply,
    MsgType,
    Nack,
    Param,
    RunScenario,
    Scenario,
    ScenarioStatus,
    SetCoil,
    SetParam,
    StepMagnet,
    Text,
    TiltSample,
    fault_codes,
    is_command,
    param_spec,
)

VECTORS = Path(__file__).resolve().parents[2] / "protocol" / "vectors"


def _generator():  # the vector generator holds an independent table of minimum payload lengths
    spec = importlib.util.spec_from_file_location("emass_vectors_generate", VECTORS / "generate.py")
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# ---------------------------------------------------------------- messages: validation


@pytest.mark.parametrize(
    ("make", "pattern"),
    [
        (lambda: SetCoil(coil=32, current_ma=100), r"SetCoil\.coil = 32.*0\.\.31"),
        (lambda: SetCoil(coil=1, current_ma=10001), r"SetCoil\.current_ma = 10001"),
        (lambda: SetCoil(coil=1, current_ma=5, max_on_ms=60001), r"SetCoil\.max_on_ms = 60001"),
        (
            lambda: GateEvent(counter=70000, device_time_us=0, gate=0, blocked=0),
            r"GateEvent\.counter = 70000.*u16",
        ),
        (lambda: GateEvent(counter=0, device_time_us=-1, gate=0, blocked=0), r"device_time_us = -1"),
        (lambda: GateEvent(counter=0, device_time_us=0, gate=0, blocked=2), r"blocked = 2"),
        (lambda: TiltSample(0, 0, 40000, 0), r"roll_cdeg = 40000.*i16"),
        (lambda: StepMagnet(magnet=2, steps=1), r"StepMagnet\.magnet = 2"),
        (lambda: StepMagnet(magnet=0, steps=200), r"steps = 200.*i8"),
        (lambda: SetParam(param=Param.I_MAX_A, value=10.5), r"I_MAX_A.*10\.5.*0\.\.10"),
        (lambda: SetParam(param=Param.CONTROL_LAW, value=5.0), r"CONTROL_LAW.*not one of"),
        (lambda: SetParam(param=99, value=1.0), r"SetParam\.param = 99.*not a Param"),
        (lambda: SetParam(param=Param.I_MAX_A, value=math.nan), r"finite"),
        (lambda: GetParam(param=50), r"GetParam\.param = 50"),
        (lambda: Nack(1, 2, 0), r"Nack\.error = 0.*ErrorCode"),
        (lambda: DeviceHeartbeat(0, 9, 0, 0, 0, 0), r"state = 9.*DeviceState"),
        (lambda: ScenarioStatus(0, 0, 0, 0, 0, 101, 0, 0, 0), r"progress_pct = 101"),
        (lambda: ScenarioStatus(0, 0, 0, 0, 0, 1, 0, 36000, 0), r"angle1_cdeg = 36000.*0\.\.35999"),
        (lambda: RunScenario(scenario=Scenario.MOTOR_I, target1_cdeg=1), r"predefined scenario"),
        (lambda: RunScenario(scenario=Scenario.NEUTRAL, coils1=(1,)), r"predefined scenario"),
        (lambda: RunScenario(scenario=0, law=3), r"law = 3.*ControlLaw"),
        (lambda: RunScenario(scenario=0, coils1=(32,)), r"coil index 32"),
        (lambda: RunScenario(scenario=0, coils1=tuple(range(32)) * 2, coils2=(1,)), r"more than 64"),
        (lambda: CoilState(0, 0, 0b101, (1,)), r"current_ma.*1 values.*2 bits"),
        (lambda: Text(level=1, text="\u00e9" * 48), r"96 UTF-8 bytes"),
        (lambda: HelloReply(1, 0, 0, 0, 0, b"short", 1, 32, 32, 0, 0, 96), r"build_hash.*8 bytes"),
        (lambda: HelloReply(1, 0, 0, 0, 0, bytes(8), 1, 33, 32, 0, 0, 96), r"coil_count = 33"),
        (lambda: Hello(host_protocol=1.5), r"host_protocol = 1\.5.*integer"),  # type: ignore[arg-type]
    ],
)
def test_out_of_range_fields_name_field_and_value(make, pattern: str) -> None:
    with pytest.raises(MessageError, match=pattern) as info:
        make()
    assert isinstance(info.value, ProtocolError) and isinstance(info.value, ValueError)


def test_unchecked_builds_bad_commands_for_nack_tests() -> None:
    msg = SetCoil.unchecked(coil=40, current_ma=20000)
    assert msg.max_on_ms == 0  # default applied
    assert msg.to_payload() == struct.pack("<BhH", 40, 20000, 0)
    bad = SetCoil.unchecked(coil=400, current_ma=1)
    with pytest.raises(MessageError, match=r"SetCoil\.coil = 400.*u8"):
        bad.to_payload()
    with pytest.raises(TypeError, match="missing field 'current_ma'"):
        SetCoil.unchecked(coil=1)
    run = RunScenario.unchecked(scenario=1, law=77, flags=0, target1_cdeg=36000, target2_cdeg=0, coils1=(99,))
    assert RunScenario.from_payload(run.to_payload()) == run


def test_decoding_keeps_values_the_constructor_refuses() -> None:
    # a peer's message is delivered as sent; judging it (and NACKing) is the receiver's business
    payload = struct.pack("<BhH", 40, -20000, 65535)
    msg = SetCoil.from_payload(payload)
    assert (msg.coil, msg.current_ma, msg.max_on_ms) == (40, -20000, 65535)
    status = ScenarioStatus.from_payload(struct.pack("<IBBBBBIHH", 1, 9, 99, 7, 8, 200, 2, 36000, 65535))
    assert status.scenario == 9 and status.law == 99 and status.angle2_cdeg == 65535
    hb = DeviceHeartbeat.from_payload(struct.pack("<IBHHHH", 5, DeviceState.ARMED, 0, 0, 0, 0))
    assert hb.state is DeviceState.ARMED
    assert DeviceHeartbeat.from_payload(struct.pack("<IBHHHH", 5, 42, 0, 0, 0, 0)).state == 42


def test_trailing_bytes_are_ignored_forward_compat() -> None:
    base = GateEvent(1, 2, 3, 1)
    assert GateEvent.from_payload(base.to_payload() + b"\x01\x02\x03") == base
    cs = CoilState(1, 2, 0b11, (5, -5))
    assert CoilState.from_payload(cs.to_payload() + b"\xff") == cs
    run = RunScenario(scenario=0, coils1=(1, 2), coils2=(3,))
    assert RunScenario.from_payload(run.to_payload() + b"\x00\x09") == run
    long_text = b"\x01" + b"a" * 100  # a later minor could append fields after 95 bytes of text
    assert Text.from_payload(long_text).text == "a" * 95


@pytest.mark.parametrize(
    ("cls", "payload", "pattern"),
    [
        (GateEvent, bytes(7), "shorter than its 8-byte fixed part"),
        (CoilState, struct.pack("<HII", 0, 0, 0b111) + bytes(4), "too short for 3 currents"),
        (RunScenario, bytes(8), "shorter than its 9-byte"),
        (RunScenario, bytes(7) + bytes((2, 1)) + bytes(2), "too short for n1 = 2, n2 = 1"),
        (RunScenario, bytes(7) + bytes((40, 25)) + bytes(65), "exceeds 64"),
        (Text, b"", "level byte"),
        (HelloReply, bytes(22), "23-byte"),
    ],
)
def test_bad_length_payloads(cls, payload: bytes, pattern: str) -> None:
    with pytest.raises(MessageError, match=pattern):
        cls.from_payload(payload)


def test_text_with_invalid_utf8_round_trips_bytes() -> None:
    raw = b"\x02" + b"ok \xff\xfe"
    msg = Text.from_payload(raw)
    assert msg.to_payload() == raw


def test_min_payload_matches_independent_table() -> None:
    gen = _generator()
    assert {t: c.MIN_PAYLOAD for t, c in MESSAGES_TO_HOST.items()} == gen.MIN_LEN_TO_HOST
    assert {t: c.MIN_PAYLOAD for t, c in MESSAGES_TO_DEVICE.items()} == gen.MIN_LEN_TO_DEVICE


def test_type_ranges_and_directions() -> None:
    for t, cls in MESSAGES_TO_DEVICE.items():
        assert cls.DIRECTION == "to_device" and (0x01 <= t <= 0x3F)
    for t, cls in MESSAGES_TO_HOST.items():
        assert cls.DIRECTION == "to_host" and (0x40 <= t <= 0x7F or t == MsgType.HEARTBEAT)
    assert is_command(MsgType.ARM) and not is_command(MsgType.HEARTBEAT) and not is_command(MsgType.ACK)


# ---------------------------------------------------------------- tables


def test_param_specs_cover_spec_table() -> None:
    assert sorted(PARAM_SPECS) == list(range(1, 22))
    for p, spec in PARAM_SPECS.items():
        assert spec.param is p and spec.name == p.name
        assert spec.min <= spec.default <= spec.max
        assert spec.check(spec.default) == pytest.approx(spec.default, rel=1e-7)
    law = PARAM_SPECS[Param.CONTROL_LAW]
    assert law.default == ControlLaw.IMPROVED and law.allowed == {1, 2, 11, 12, 13}
    assert PARAM_SPECS[Param.MAX_COILS_ON].check(3.6) == 4.0  # integer parameters round to nearest
    # comparisons in binary32, as on the device: 0.01 arrives as 0.0099999998 and is accepted
    assert PARAM_SPECS[Param.STEP_DWELL_S].check(struct.unpack("<f", struct.pack("<f", 0.01))[0]) > 0
    with pytest.raises(ConfigError, match="STEP_DWELL_S.*0.005.*0.01..10"):
        PARAM_SPECS[Param.STEP_DWELL_S].check(0.005)
    with pytest.raises(ConfigError, match="outside"):
        PARAM_SPECS[Param.I_MAX_A].check(1e300)


def test_param_spec_lookup() -> None:
    assert param_spec("i_max_a").param is Param.I_MAX_A
    assert param_spec(4).name == "CONTROL_LAW"
    with pytest.raises(ConfigError, match="unknown parameter 'I_MAX'.*I_MAX_A"):
        param_spec("I_MAX")


def test_scenarios_match_table2_and_section_3_4() -> None:
    coil_deg = 11.25
    park = {1: 90.0, 2: 270.0}
    targets = {1: (157.5, 202.5), 2: (247.5, 292.5), 3: (22.5, 337.5), 4: (67.5, 112.5)}
    for s, spec in SCENARIOS.items():
        assert (spec.target1_deg, spec.target2_deg) == targets[s]
        for magnet, coils, target in ((1, spec.coils1, spec.target1_deg), (2, spec.coils2, spec.target2_deg)):
            assert coils[-1] * coil_deg == target  # the last coil is centred on the target
            start = round(park[magnet] / coil_deg)
            assert abs(coils[0] - start) == 1  # the first coil is the park coil's neighbour
            steps = {b - a for a, b in zip(coils, coils[1:], strict=False)}
            assert steps <= {1} or steps <= {-1}  # consecutive coils, one direction
    assert SCENARIOS[Scenario.MOTOR_I].coils1 == tuple(range(9, 15))  # paper coils 10..15
    assert SCENARIOS[Scenario.MOTOR_IV].coils2 == tuple(range(23, 9, -1))  # paper coils 24..11


def test_fault_bits() -> None:
    assert FaultCode.WATCHDOG.mask == 1 and FaultCode.RESET.mask == 1 << 8
    assert fault_codes(0b1000001) == [FaultCode.WATCHDOG, FaultCode.COIL_ON_TIME]
    assert not FaultCode.RESET.latches and FaultCode.TILT_LIMIT.latches
    assert ErrorCode.BUSY == 11


# ---------------------------------------------------------------- frames


def test_crc_check_value() -> None:
    assert crc16_xmodem(b"123456789") == 0x31C3


def test_encode_frame_layout() -> None:
    wire = encode_frame(0x46, 0x1234, b"\xaa\x00\xbb")
    assert wire[-1] == 0 and 0 not in wire[:-1]
    from cobs import cobs

    raw = cobs.decode(wire[:-1])
    assert raw[:4] == bytes((1, 0x46, 0x34, 0x12)) and raw[4:-2] == b"\xaa\x00\xbb"
    assert int.from_bytes(raw[-2:], "little") == crc16_xmodem(raw[:-2])


def test_encode_frame_errors() -> None:
    with pytest.raises(FrameError, match="97 bytes exceeds MAX_PAYLOAD = 96"):
        encode_frame(0x4B, 0, bytes(97))
    with pytest.raises(FrameError, match="seq 65536"):
        encode_frame(0x4B, 65536, b"")
    with pytest.raises(FrameError, match="type 256"):
        encode_frame(256, 0, b"")


def test_decode_frame_single() -> None:
    wire = encode_message(GateEvent(1, 2, 3, 1), 9)
    f = decode_frame(wire, "to_host")
    assert f.message == GateEvent(1, 2, 3, 1) and f.seq == 9 and f.raw == wire
    assert decode_frame(wire[:-1], "to_host").seq == 9
    with pytest.raises(FrameError, match="unknown_type"):
        decode_frame(wire, "to_device")
    bad = bytearray(wire)
    bad[3] ^= 0x40
    with pytest.raises(FrameError, match="bad_crc"):
        decode_frame(bytes(bad), "to_host")


def test_decoder_on_reject_reports_type_and_seq() -> None:
    rejects: list[tuple[int, int, str]] = []
    dec = Decoder("to_device", on_reject=lambda t, s, r: rejects.append((t, s, r)))
    dec.feed(encode_frame(0x3F, 17, b""))  # unknown command
    dec.feed(encode_frame(0x08, 18, b"\x01\x02"))  # SET_COIL too short
    dec.feed(encode_message(Hello(), 19))
    dec.feed(encode_frame(0x08, 20, b"\x01\x02", version=2))  # not CRC/version valid: no NACK
    assert rejects == [(0x3F, 17, "unknown_type"), (0x08, 18, "bad_length")]
    s = dec.stats
    assert (s.frames, s.unknown_type, s.bad_length, s.bad_version, s.resyncs) == (1, 1, 1, 1, 3)


def test_decoder_without_message_decoding_still_checks_length() -> None:
    dec = Decoder("to_host", decode_messages=False)
    frames = dec.feed(encode_message(GateEvent(1, 2, 3, 1), 1) + encode_frame(0x46, 2, bytes(3)))
    assert len(frames) == 1 and frames[0].message is None and dec.stats.bad_length == 1


def test_decoder_rejects_bad_direction() -> None:
    with pytest.raises(FrameError, match="direction"):
        Decoder("sideways")  # type: ignore[arg-type]


def test_decoder_accepts_bytearray_and_memoryview() -> None:
    wire = encode_message(TiltSample(1, 2, 3, 4), 5)
    assert Decoder("to_host").feed(bytearray(wire))[0].seq == 5
    assert Decoder("to_host").feed(memoryview(wire))[0].seq == 5


# ---------------------------------------------------------------- loss tracking


def test_seq_gap_wraps() -> None:
    assert seq_gap(5, 6) == 0 and seq_gap(65535, 0) == 0 and seq_gap(65534, 1) == 2


def test_link_tracker_counts_every_lost_frame() -> None:
    wire = []
    seq = 0
    kept = []
    for i in range(200):
        msg = GateEvent(i // 2, i, i % 32, i & 1) if i % 2 else TiltSample(i // 2, i, 0, 0)
        frame = encode_message(msg, (65500 + seq) & 0xFFFF)  # crosses the seq wrap
        seq += 1
        wire.append(frame)
        if i % 7 != 3 or i == 199:  # lose every 7th frame (a loss at the very end cannot be seen)
            kept.append(frame)
    tracker = LinkTracker()
    dec = Decoder("to_host")
    for f in dec.feed(b"".join(kept)):
        tracker.observe(f)
    lost = 200 - len(kept)
    summary = tracker.summary(dec.stats)
    assert summary["frames_lost"] == lost and summary["frames_received"] == len(kept)
    streams = summary["streams"]
    assert streams["GATE_EVENT"]["lost"] + streams["TILT_SAMPLE"]["lost"] == lost
    assert summary["decoder"]["frames"] == len(kept)


def test_link_tracker_duplicates_and_resets() -> None:
    tracker = LinkTracker()
    dec = Decoder("to_host")
    frames = dec.feed(
        encode_message(GateEvent(10, 0, 0, 0), 100)
        + encode_message(GateEvent(10, 0, 0, 0), 100)  # duplicate
        + encode_message(GateEvent(11, 0, 0, 0), 3)  # device reset: seq jumped back
    )
    for f in frames:
        tracker.observe(f)
    s = tracker.summary()
    assert s["frames_lost"] == 0 and s["seq_duplicates"] == 1 and s["seq_jumps"] == 1
    tracker.reset()
    tracker.observe(dec.feed(encode_message(GateEvent(0, 0, 0, 0), 0))[0])
    assert tracker.summary()["frames_lost"] == 0


def test_from_fields_checks_names_and_derived_counts() -> None:
    ok = RunScenario.from_fields({"scenario": 0, "n1": 2, "n2": 0, "coils1": [1, 2], "coils2": []})
    assert ok.coils1 == (1, 2)
    with pytest.raises(MessageError, match=r"RUN_SCENARIO\.n1 = 3 disagrees"):
        RunScenario.from_fields({"scenario": 0, "n1": 3, "coils1": [1, 2]})
    with pytest.raises(MessageError, match=r"unknown fields \['colour'\]"):
        GateEvent.from_fields({"counter": 1, "device_time_us": 1, "gate": 1, "blocked": 1, "colour": 2})
    with pytest.raises(MessageError, match=r"missing fields \['gate', 'blocked'\]"):
        GateEvent.from_fields({"counter": 1, "device_time_us": 1})
    assert HelloReply.from_fields(
        HelloReply(1, 0, 0, 1, 0, bytes(range(8)), 1, 32, 32, 0, 5, 96).to_fields()
    ).build_hash == bytes(range(8))


def test_generated_decoders_equal_the_generic_code(message_vectors: dict) -> None:
    from emass.protocol.messages import Message, message_class

    generic_build = Message.__dict__["_build"].__func__
    checked = set()
    for vec in message_vectors["messages"]:
        cls = message_class(vec["type"], vec["direction"])
        payload = bytes.fromhex(vec["payload_hex"])
        values = cls._STRUCT.unpack_from(payload)
        fast, slow = cls._build(values), generic_build(cls, values)
        for name in cls._NAMES:
            a, b = getattr(fast, name), getattr(slow, name)
            assert a == b and type(a) is type(b), (cls.NAME, name)
        # unknown enum values stay ints in both
        checked.add(cls)
    assert len(checked) == len(MESSAGES_TO_HOST) + len(MESSAGES_TO_DEVICE)
    odd = DeviceHeartbeat._build((1, 77, 0, 0, 0, 0))
    assert odd.state == 77 and type(odd.state) is int
