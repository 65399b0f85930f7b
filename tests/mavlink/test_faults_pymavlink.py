"""Driver health over MAVLink against a pymavlink peer (in-memory target whose faults the test sets).

What a ground station sees when the coil driver has latched faults or is in ESTOP (HEARTBEAT system_status,
chunked STATUSTEXT, the ACKs), what may be cleared over MAVLink and what not, replayed signed commands,
and MAVFTP refused at once. The real faults on the simulated driver are in test_recovery_e2e.py.
"""

from __future__ import annotations

import struct
from dataclasses import replace

import pytest
from emass.bench.mavlink_link import FTP_OP_ACK, FTP_OP_NAK, statustext_chunks
from emass.bench.mavlink_trigger import signing_key_from_passphrase
from mavlink_support import Peer, RecordingTarget, statustexts

OK, OFF = 0, 1
ACCEPTED, DENIED, FAILED = 0, 2, 4
WATCHDOG, MAGNET_LOST = 1 << 0, 1 << 3
DEVICE_FAULT, DEVICE_ESTOP = 3, 4


def inject(peer: Peer, failure_type: int, instance: int):
    peer.mav.command_long_send(0, 0, 420, 0, 101, failure_type, instance, 0, 0, 0, 0)
    return peer.wait_for("COMMAND_ACK", lambda m: m.command == 420 and peer.mine(m))


def status(peer: Peer, want: set[int]) -> int:
    return peer.wait_for("HEARTBEAT", lambda m: m.get_srcComponent() == 191 and m.system_status in want,
                         timeout_s=3).system_status


def fault(target: RecordingTarget, faults: int, device_state: int = DEVICE_FAULT) -> None:
    target._set(replace(target.snapshot(), faults=faults, device_state=device_state))


def test_latched_fault_reported_refused_and_cleared_by_ok(endpoint_factory, peer_factory, target) -> None:
    endpoint, port = endpoint_factory(failure_enabled=True, heartbeat_rate_hz=5.0)
    peer = peer_factory(port)
    peer.mav.heartbeat_send(6, 8, 0, 0, 0)  # a udpin endpoint answers once it has heard from the peer
    assert status(peer, {3, 5}) == 3  # STANDBY
    fault(target, WATCHDOG)
    assert status(peer, {5}) == 5  # CRITICAL
    (sev, text), = statustexts(peer, lambda t: "WATCHDOG latched" in t)
    assert sev == 2 and text == ("EMASS: driver fault WATCHDOG latched, coils off; clear: INJECT_FAILURE OK "
                                 "(101 0 0)")
    assert inject(peer, OFF, 1).result == FAILED and target.started == []
    assert inject(peer, OK, 0).result == ACCEPTED
    assert len(target.cleared) == 1 and len(target.neutral) == 1  # CLEAR_FAULTS, then neutral
    assert status(peer, {3, 4}) in (3, 4)
    statustexts(peer, lambda t: t == "EMASS: coil driver ready")
    target.finish()
    assert inject(peer, OFF, 1).result == ACCEPTED and [m for m, _ in target.started] == [1]
    assert endpoint.stats.faults_cleared == 1


def test_faults_that_need_the_bench_and_estop_are_not_cleared(endpoint_factory, peer_factory, target) -> None:
    _, port = endpoint_factory(failure_enabled=True)
    peer = peer_factory(port)
    fault(target, WATCHDOG | MAGNET_LOST)
    assert inject(peer, OK, 0).result == DENIED
    assert statustexts(peer, lambda t: "fault MAGNET_LOST cannot be cleared over MAVLink" in t)
    fault(target, 0, DEVICE_ESTOP)
    assert inject(peer, OK, 0).result == DENIED
    assert inject(peer, OFF, 2).result == FAILED
    assert statustexts(peer, lambda t: "ESTOP" in t)
    assert target.cleared == [] and target.neutral == [] and target.started == []


def test_statustext_chunks() -> None:
    assert statustext_chunks("short") == [b"short"]
    chunks = statustext_chunks("x" * 100)
    assert chunks == [b"x" * 50, b"x" * 50, b"\x00"]  # an exact multiple ends with a NUL chunk
    text = "EMASS: é" * 20  # never cut inside a UTF-8 sequence
    assert b"".join(statustext_chunks(text)).decode("utf-8") == text


def test_replayed_signed_command_is_logged_as_replay(endpoint_factory, peer_factory, target) -> None:
    key = signing_key_from_passphrase("emass-bench")
    _, port = endpoint_factory(failure_enabled=True, signing_key=key)
    signed = peer_factory(port, system=203, signing_key=key)
    msg = signed.mav.command_long_encode(0, 0, 420, 0, 101, OFF, 1, 0, 0, 0, 0)
    signed.mav.send(msg)
    assert signed.wait_for("COMMAND_ACK", lambda m: signed.mine(m)).result == ACCEPTED
    signed.conn.write(msg.get_msgbuf())  # the same signed bytes again: a replay
    wrong = peer_factory(port, system=202, signing_key=signing_key_from_passphrase("not-it"))
    wrong.mav.command_long_send(0, 0, 420, 0, 101, OFF, 2, 0, 0, 0, 0)
    signed.pump(0.3)
    notes = sorted(r.note for r in target.records_of("rejected") if r.msg_type == "COMMAND_LONG")
    assert notes == ["replay COMMAND_LONG rejected", "wrong signature COMMAND_LONG rejected"]
    assert len(target.started) == 1


def test_mavftp_is_refused_at_once(endpoint_factory, peer_factory, target) -> None:
    endpoint, port = endpoint_factory()
    peer = peer_factory(port, system=255, component=190)
    path = b"@PARAM/param.pck?withdefaults=1"
    request = struct.pack("<HBBBBBBI", 7, 0, 4, len(path), 0, 0, 0, 0) + path  # OpenFileRO, seq 7
    peer.mav.file_transfer_protocol_send(0, 1, 191, list(request.ljust(251, b"\x00")))
    reply = peer.wait_for("FILE_TRANSFER_PROTOCOL", lambda m: peer.mine(m))
    seq, session, opcode, size, req_opcode = struct.unpack_from("<HBBBB", bytes(reply.payload))
    assert (seq, session, opcode, size, req_opcode) == (8, 0, FTP_OP_NAK, 1, 4)
    assert reply.payload[12] == 10  # FileNotFound
    reset = struct.pack("<HBBBBBBI", 9, 0, 2, 0, 0, 0, 0, 0)  # ResetSessions: ACKed
    peer.mav.file_transfer_protocol_send(0, 1, 191, list(reset.ljust(251, b"\x00")))
    reply = peer.wait_for("FILE_TRANSFER_PROTOCOL", lambda m: peer.mine(m))
    assert reply.payload[3] == FTP_OP_ACK
    assert endpoint.stats.ftp_refused == 2


def test_watcher_options_are_parameters(endpoint_factory, peer_factory, target) -> None:
    """A ground station lists the bridge's parameters, turns a watcher on and sets its hold time; a value
    the configuration rejects is not applied (the reply carries the value in force, a STATUSTEXT why)."""
    endpoint, port = endpoint_factory(failure_enabled=True)
    gcs = peer_factory(port)
    gcs.mav.param_request_list_send(1, 191)
    gcs.pump(0.4)
    listed = {m.param_id: m for m in gcs.received if m.get_type() == "PARAM_VALUE"}
    expected = {"SYS_FAILURE_EN", "EMASS_WATCH", "EMASS_RPM_HOLD", "EMASS_OUT_SAT", "EMASS_REARM_S"}
    assert expected <= listed.keys()
    assert {m.param_count for m in listed.values()} == {len(listed)}
    assert listed["EMASS_OUT_SAT"].param_value == pytest.approx(0.95)
    gcs.received.clear()
    gcs.mav.param_set_send(1, 191, b"EMASS_WATCH", 2.0, 6)  # bit 1 = esc-status (cast, as MAVProxy)
    assert gcs.wait_for("PARAM_VALUE", lambda m: m.param_id == "EMASS_WATCH").param_value == 2.0
    gcs.mav.param_set_send(1, 191, b"EMASS_RPM_HOLD", 0.05, 9)
    assert gcs.wait_for("PARAM_VALUE", lambda m: m.param_id == "EMASS_RPM_HOLD").param_value == \
        pytest.approx(0.05)
    gcs.mav.param_set_send(1, 191, b"EMASS_RPM_FRAC", 1.5, 9)  # outside (0, 1): refused
    assert gcs.wait_for("PARAM_VALUE", lambda m: m.param_id == "EMASS_RPM_FRAC").param_value == 0.25
    assert statustexts(gcs, lambda t: "EMASS_RPM_FRAC not set" in t)
    assert endpoint.config.watchers.enabled == {"esc-status"}
    assert endpoint.config.watchers.rpm_hold_s == pytest.approx(0.05)
    fc = peer_factory(port, system=1, component=1)  # the watcher set from the ground station now trips
    fc.mav.heartbeat_send(2, 12, 129, 0, 4)
    for _ in range(10):
        fc.mav.esc_status_send(0, 0, [5200, 5100, 5000, 80], [16.0] * 4, [3.0] * 4)
        fc.pump(0.02)
    assert [m for m, _ in target.started] == [2]  # motor 4 -> paper II
