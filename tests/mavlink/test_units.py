"""Pure functions of the MAVLink part: motor map, INJECT_FAILURE decoding, signing keys, the dialect."""

from __future__ import annotations

import hashlib
import os
import struct

import pytest
from emass.bench.mavlink_dialect import load_dialect
from emass.bench.mavlink_trigger import (
    FAILURE_TYPE_OFF,
    FAILURE_TYPE_OK,
    MAV_RESULT_DENIED,
    MAV_RESULT_UNSUPPORTED,
    QUAD_X_MOTOR_MAP,
    InvalidFailureRequest,
    MotorMap,
    TriggerConfig,
    parse_inject_failure,
    parse_signing_key,
    signing_key_from_passphrase,
)
from emass.protocol.errors import ConfigError, EmassError

NAN = float("nan")


def test_default_motor_map_keeps_opposite_motors_opposite() -> None:
    # quad-X (PX4 and ArduPilot): 1 front-right, 2 rear-left, 3 front-left, 4 rear-right
    assert [QUAD_X_MOTOR_MAP.paper_motor(m) for m in (1, 2, 3, 4)] == [1, 3, 4, 2]
    diagonal_pairs = [(1, 2), (3, 4)]
    for a, b in diagonal_pairs:
        pa, pb = QUAD_X_MOTOR_MAP.paper_motor(a), QUAD_X_MOTOR_MAP.paper_motor(b)
        assert abs(pa - pb) == 2  # I/III or II/IV: 180 deg apart on the ring (ARCHITECTURE.md)
    assert QUAD_X_MOTOR_MAP.paper_motor(5) is None
    assert QUAD_X_MOTOR_MAP.autopilot_motor(2) == 4
    assert MotorMap.parse("px4-quad-x") == MotorMap.parse("ardupilot-quad-x") == QUAD_X_MOTOR_MAP


def test_motor_map_parse_and_errors() -> None:
    m = MotorMap.parse("1=I, 2=III ,3=II,4=iv")
    assert m.describe() == "1=I,2=III,3=II,4=IV"
    assert MotorMap.parse("1=1,2=3,3=4,4=2") == QUAD_X_MOTOR_MAP
    for bad, match in (("1=V", "expected"), ("1=I,1=II", "once"), ("1=I,2=I", "once"), ("0=I", "outside"),
                       ("quad-plus", "expected")):
        with pytest.raises(ConfigError, match=match):
            MotorMap.parse(bad)


@pytest.mark.parametrize(("params", "motors", "all_motors", "ftype"), [
    ((101, 1, 1, 0), {1}, False, FAILURE_TYPE_OFF),
    ((101, 0, 4, 0), {4}, False, FAILURE_TYPE_OK),
    ((101, 1, 0, 0), set(), True, FAILURE_TYPE_OFF),
    ((101, 1, NAN, 0b0100), {3}, False, FAILURE_TYPE_OFF),
    ((101, 1, NAN, 0b1001), {1, 4}, False, FAILURE_TYPE_OFF),
    ((101, 1, 2, NAN), {2}, False, FAILURE_TYPE_OFF),  # MAVSDK sends param4 NaN with a valid param3
])
def test_parse_inject_failure(params, motors, all_motors, ftype) -> None:
    req = parse_inject_failure(*map(float, params))
    assert req.motors == motors and req.all_motors == all_motors and req.failure_type == ftype


@pytest.mark.parametrize(("params", "result", "match"), [
    ((100, 1, 1, 0), MAV_RESULT_UNSUPPORTED, "not FAILURE_UNIT_SYSTEM_MOTOR"),
    ((101, 2, 1, 0), MAV_RESULT_UNSUPPORTED, "STUCK"),
    ((101, 7, 1, 0), MAV_RESULT_UNSUPPORTED, "INTERMITTENT"),
    ((101, 1, -1, 0), MAV_RESULT_DENIED, "param3"),
    ((101, 1, 2.5, 0), MAV_RESULT_DENIED, "param3"),
    ((101, 1, 17, 0), MAV_RESULT_DENIED, "above motor 16"),
    ((101, 1, NAN, 0), MAV_RESULT_DENIED, "no motor"),
    ((101, 1, NAN, NAN), MAV_RESULT_DENIED, "param4"),
    ((101, 1, NAN, 1 << 16), MAV_RESULT_DENIED, "above 16"),
    ((NAN, 1, 1, 0), MAV_RESULT_DENIED, "param1"),
])
def test_parse_inject_failure_rejects(params, result, match) -> None:
    with pytest.raises(InvalidFailureRequest, match=match) as info:
        parse_inject_failure(*map(float, params))
    assert info.value.result == result
    assert isinstance(info.value, EmassError)


def test_signing_keys() -> None:
    assert signing_key_from_passphrase("pw") == hashlib.sha256(b"pw").digest()
    hexkey = "ab" * 32
    assert parse_signing_key(hexkey) == bytes.fromhex(hexkey)
    assert parse_signing_key("my rig") == hashlib.sha256(b"my rig").digest()
    with pytest.raises(ConfigError, match="empty"):
        signing_key_from_passphrase("")
    with pytest.raises(ConfigError, match="32 bytes"):
        TriggerConfig(mav_url="udpin:127.0.0.1:1", signing_key=b"short")
    with pytest.raises(ConfigError, match="component id"):
        TriggerConfig(mav_url="udpin:127.0.0.1:1", component_id=0)
    with pytest.raises(ConfigError, match="connection string"):
        TriggerConfig(mav_url="")


def _mavsdk_message_table() -> dict[int, tuple[int, int, int]]:
    """msgid -> (crc_extra, min_len, max_len) from the MAVLink table compiled into MAVSDK's libcmavsdk.so.

    mavlink_msg_entry_t is {uint32 msgid; uint8 crc_extra, min_len, max_len, flags, target_system_ofs,
    target_component_ofs} padded to 12 bytes, sorted by msgid; HEARTBEAT (0, crc 50, len 9) starts it.
    """
    import mavsdk

    lib = os.path.join(os.path.dirname(mavsdk.__file__), "lib", "libcmavsdk.so")
    blob = open(lib, "rb").read()
    start = blob.find(struct.pack("<IBBB", 0, 50, 9, 9))
    assert start >= 0, "no MAVLink message table in libcmavsdk.so"
    table: dict[int, tuple[int, int, int]] = {}
    prev = -1
    for off in range(start, len(blob) - 12, 12):
        msgid, crc, lo, hi = struct.unpack_from("<IBBB", blob, off)
        if msgid <= prev or msgid > 1 << 24:
            break
        table[msgid] = (crc, lo, hi)
        prev = msgid
    return table


def test_dialect_matches_an_independent_mavlink_implementation() -> None:
    """Our ESC_* definitions must be byte-compatible with real autopilots: compare CRC_EXTRA and lengths
    with the table MAVSDK's C++ core was compiled with (upstream common.xml / ardupilotmega.xml)."""
    dialect = load_dialect()
    table = _mavsdk_message_table()
    assert len(table) > 200
    for cls in (dialect.MAVLink_esc_info_message, dialect.MAVLink_esc_status_message,
                dialect.MAVLink_command_long_message, dialect.MAVLink_command_int_message,
                dialect.MAVLink_named_value_float_message, dialect.MAVLink_statustext_message):
        crc, _, max_len = table[cls.id]
        assert cls.crc_extra == crc, cls.msgname
        assert cls.unpacker.size == max_len, cls.msgname
    # ESC_TELEMETRY_1_TO_4 is ArduPilot-only (not in MAVSDK's common table): pin its CRC_EXTRA instead
    assert dialect.MAVLink_esc_telemetry_1_to_4_message.crc_extra == 144
    assert dialect.ESC_FAILURE_MOTOR_STUCK == 32 and dialect.ESC_FAILURE_GENERIC == 64


def test_mav_url_forms() -> None:
    from emass.bench.mavlink_trigger import check_mav_url

    for ok in ("udpin:0.0.0.0:14550", "udpout:127.0.0.1:14540", "tcp:localhost:5760", "/dev/ttyACM0,57600",
               "/dev/ttyUSB0"):
        check_mav_url(ok)
    for bad, match in (("bogus:thing", "not understood"), ("udpin:127.0.0.1:70000", "outside"),
                       ("udpin:127.0.0.1", "not understood"), ("", "no MAVLink connection")):
        with pytest.raises(ConfigError, match=match):
            check_mav_url(bad)


def test_follower_pairs_commands_and_acks_in_either_order_and_drops_refused_ones() -> None:
    """What PX4 SITL showed: the ACK may come before the forwarded command; a refused command (its DENIED
    goes to the sender's link only) must not pair with the ACK of a later one."""
    from emass.bench.mavlink_follow import AutopilotFollower

    ms = 1_000_000
    f = AutopilotFollower(system_id=1, autopilot_component=1)
    off1, ok1 = (101.0, 1.0, 1.0, 0.0), (101.0, 0.0, 1.0, 0.0)
    gcs = (255, 190)
    assert f.for_the_autopilot(420, (1, 0)) and f.for_the_autopilot(420, (1, 1))
    assert not f.for_the_autopilot(420, (1, 191)) and not f.for_the_autopilot(400, (1, 1))
    assert f.command(gcs, "COMMAND_LONG", off1, 0) is None  # refused by the autopilot: no ACK for us
    t = 9_000 * ms
    assert f.ack((0, 0), t) is None  # ACK first (the stale refused command is not its command) ...
    got = f.command(gcs, "COMMAND_LONG", off1, t + 5 * ms)  # ... then its command
    assert got is not None and got.params == off1 and got.ack_rx_ns == t
    assert f.command(gcs, "COMMAND_LONG", ok1, t + 20 * ms) is None  # command first, then the ACK
    got = f.ack((0, 0), t + 22 * ms)
    assert got is not None and got.params == ok1
    assert f.ack((0, 0), t + 30 * ms) is None  # an ACK whose command never comes ...
    assert f.command(gcs, "COMMAND_LONG", off1, t + 500 * ms) is None  # ... does not pair 470 ms later
    assert f.unmatched_acks == 1


def test_a_simulated_coil_driver_runs_on_the_wall_clock_behind_the_bridge() -> None:
    from emass.bench.cli import CliError
    from emass.bench.mavlink_cli import coil_driver_url

    assert coil_driver_url("sim://") == "sim://?clock=wall"
    assert coil_driver_url("emu://?seed=2") == "emu://?seed=2&clock=wall"
    assert coil_driver_url("emu://?clock=wall") == "emu://?clock=wall"
    assert coil_driver_url("/dev/ttyUSB0") == "/dev/ttyUSB0"
    with pytest.raises(CliError, match=r"emu://\?clock=wall"):
        coil_driver_url("emu://?clock=virtual")
