"""The MAVLink endpoint against a real pymavlink peer over 127.0.0.1 UDP (in-test FaultTarget)."""

from __future__ import annotations

import math
import struct
import time

import pytest
from emass.bench.mavlink_trigger import (
    MAV_CMD_INJECT_FAILURE,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_TEMPORARILY_REJECTED,
    MAV_RESULT_UNSUPPORTED,
    NAMED_VALUE_NAME_MAX,
    PARAM_FAILURE_ENABLE,
    signing_key_from_passphrase,
)
from mavlink_support import Peer, RecordingTarget

MOTOR = 101
OFF, OK, STUCK = 1, 0, 2
NAN = float("nan")


def send_long(peer: Peer, p1: float, p2: float, p3: float, p4: float = 0.0, *, target=(0, 0),
              command: int = MAV_CMD_INJECT_FAILURE, confirmation: int = 0) -> None:
    peer.mav.command_long_send(target[0], target[1], command, confirmation, p1, p2, p3, p4, 0, 0, 0)


def send_int(peer: Peer, p1: float, p2: float, p3: float, p4: float = 0.0, *, target=(0, 0)) -> None:
    peer.mav.command_int_send(target[0], target[1], 0, MAV_CMD_INJECT_FAILURE, 0, 0, p1, p2, p3, p4, 0, 0,
                              0.0)


def wait_records(target: RecordingTarget, direction: str, msg_type: str, timeout_s: float = 2.0) -> list:
    """The endpoint logs a sent message right after writing it: give its thread a moment."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and not target.records_of(direction, msg_type):
        time.sleep(0.005)
    return target.records_of(direction, msg_type)


def ack(peer: Peer, timeout_s: float = 3.0):
    """The next COMMAND_ACK for INJECT_FAILURE addressed to ``peer``."""
    return peer.wait_for("COMMAND_ACK", lambda m: m.command == MAV_CMD_INJECT_FAILURE and peer.mine(m),
                         timeout_s)


def test_command_long_off_starts_mapped_scenario_and_acks_the_sender(endpoint_factory, peer_factory,
                                                                     target: RecordingTarget) -> None:
    endpoint, port = endpoint_factory(failure_enabled=True)
    peer = peer_factory(port, system=250, component=190)
    send_long(peer, MOTOR, OFF, 1)
    reply = ack(peer)
    assert reply.result == MAV_RESULT_ACCEPTED
    assert (reply.target_system, reply.target_component) == (250, 190)
    assert (reply.get_srcSystem(), reply.get_srcComponent()) == (1, 191)
    assert [m for m, _ in target.started] == [1]  # autopilot motor 1 (front right) -> paper motor I
    trig = target.started[0][1]
    assert trig.source == "COMMAND_LONG" and trig.autopilot_motor == 1
    assert (trig.sender_system, trig.sender_component) == (250, 190)
    text = peer.wait_for("STATUSTEXT", lambda m: "scenario I" in m.text)
    assert text.text.startswith("EMASS: motor 1 failed")


@pytest.mark.parametrize(("motor", "paper"), [(1, 1), (2, 3), (3, 4), (4, 2)])
def test_command_int_uses_the_default_quad_x_map(endpoint_factory, peer_factory, target, motor,
                                                 paper) -> None:
    _, port = endpoint_factory(failure_enabled=True)
    peer = peer_factory(port)
    send_int(peer, MOTOR, OFF, motor)
    assert ack(peer).result == MAV_RESULT_ACCEPTED
    assert [m for m, _ in target.started] == [paper]
    assert target.started[0][1].source == "COMMAND_INT"


def test_gating_parameter_read_set_list(endpoint_factory, peer_factory, target) -> None:
    endpoint, port = endpoint_factory()  # SYS_FAILURE_EN defaults to 0, as on PX4
    peer = peer_factory(port)
    send_long(peer, MOTOR, OFF, 1)
    assert ack(peer).result == MAV_RESULT_DENIED
    assert target.started == []
    denial = peer.wait_for("STATUSTEXT", lambda m: "disabled" in m.text)
    assert PARAM_FAILURE_ENABLE in denial.text

    peer.mav.param_request_read_send(1, 191, PARAM_FAILURE_ENABLE.encode(), -1)
    value = peer.wait_for("PARAM_VALUE", lambda m: m.param_id == PARAM_FAILURE_ENABLE)
    assert value.param_type == 6 and value.param_count == 11 and value.param_index == 0
    assert struct.unpack("<i", struct.pack("<f", value.param_value))[0] == 0

    # bytewise INT32 set (PX4/MAVSDK convention): the float whose bits are the integer 1
    one_bytewise = struct.unpack("<f", struct.pack("<i", 1))[0]
    peer.mav.param_set_send(1, 191, PARAM_FAILURE_ENABLE.encode(), one_bytewise, 6)
    echo = peer.wait_for("PARAM_VALUE", lambda m: m.param_id == PARAM_FAILURE_ENABLE)
    assert struct.unpack("<i", struct.pack("<f", echo.param_value))[0] == 1
    assert endpoint.failure_enabled
    send_long(peer, MOTOR, OFF, 3)
    assert ack(peer).result == MAV_RESULT_ACCEPTED
    assert [m for m, _ in target.started] == [4]

    # cast set (ArduPilot/MAVProxy convention) back to 0, echoed in the setter's encoding
    peer.mav.param_set_send(0, 0, PARAM_FAILURE_ENABLE.encode(), 0.0, 9)
    peer.wait_for("PARAM_VALUE", lambda m: m.param_id == PARAM_FAILURE_ENABLE)
    assert not endpoint.failure_enabled
    peer.mav.param_set_send(1, 191, PARAM_FAILURE_ENABLE.encode(), 1.0, 6)
    echo = peer.wait_for("PARAM_VALUE", lambda m: m.param_id == PARAM_FAILURE_ENABLE)
    assert echo.param_value == 1.0 and endpoint.failure_enabled

    peer.mav.param_request_list_send(1, 191)
    listed = peer.wait_for("PARAM_VALUE", lambda m: m.param_index == 0)
    assert listed.param_id == PARAM_FAILURE_ENABLE
    # a PARAM_SET for another component is not ours
    peer.mav.param_set_send(1, 50, PARAM_FAILURE_ENABLE.encode(), 0.0, 9)
    peer.pump(0.3)
    assert endpoint.failure_enabled


def test_instance_forms_all_and_bitmask(endpoint_factory, peer_factory, target) -> None:
    _, port = endpoint_factory(failure_enabled=True)
    peer = peer_factory(port)
    send_long(peer, MOTOR, OFF, 0)  # all motors: no single-motor scenario exists for that
    assert ack(peer).result == MAV_RESULT_UNSUPPORTED
    send_long(peer, MOTOR, OFF, NAN, 0b0110)  # motors 2 and 3
    assert ack(peer).result == MAV_RESULT_UNSUPPORTED
    send_long(peer, MOTOR, OFF, NAN, 0)
    assert ack(peer).result == MAV_RESULT_DENIED
    assert target.started == []
    send_long(peer, MOTOR, OFF, NAN, 0b1000)  # bit 3 = motor 4 -> paper II
    assert ack(peer).result == MAV_RESULT_ACCEPTED
    assert [m for m, _ in target.started] == [2]
    target.finish()
    send_long(peer, MOTOR, OK, 0)  # clear all -> neutral
    assert ack(peer).result == MAV_RESULT_ACCEPTED
    assert len(target.neutral) == 1


def test_unsupported_and_invalid_requests(endpoint_factory, peer_factory, target) -> None:
    _, port = endpoint_factory(failure_enabled=True)
    peer = peer_factory(port)
    send_long(peer, 0, OFF, 1)  # gyro
    assert ack(peer).result == MAV_RESULT_UNSUPPORTED
    send_long(peer, MOTOR, STUCK, 1)
    assert ack(peer).result == MAV_RESULT_UNSUPPORTED
    send_long(peer, MOTOR, OFF, 5)  # a hexacopter's motor 5 has no E-MASS scenario
    assert ack(peer).result == MAV_RESULT_DENIED
    send_long(peer, MOTOR, OFF, 1.5)
    assert ack(peer).result == MAV_RESULT_DENIED
    assert target.started == []
    # addressed to another component: not ours, no ACK
    send_long(peer, MOTOR, OFF, 1, target=(1, 1))
    # another command addressed to us: UNSUPPORTED; the same broadcast: silence
    send_long(peer, 0, 0, 0, command=400, target=(1, 191))
    reply = peer.wait_for("COMMAND_ACK", lambda m: m.command == 400)
    assert reply.result == MAV_RESULT_UNSUPPORTED
    send_long(peer, 0, 0, 0, command=400)
    peer.pump(0.3)
    assert peer.acks() == [] and peer.acks(400) == []
    assert target.started == []


def test_off_busy_ok_and_second_failure(endpoint_factory, peer_factory, target) -> None:
    _, port = endpoint_factory(failure_enabled=True)
    peer = peer_factory(port)
    send_long(peer, MOTOR, OFF, 1)
    assert ack(peer).result == MAV_RESULT_ACCEPTED
    send_long(peer, MOTOR, OFF, 3)  # another motor while scenario I runs
    assert ack(peer).result == MAV_RESULT_TEMPORARILY_REJECTED
    target.finish()
    send_long(peer, MOTOR, OFF, 3)  # still: motor 1's failure is active (magnets at its targets)
    assert ack(peer).result == MAV_RESULT_TEMPORARILY_REJECTED
    send_long(peer, MOTOR, OK, 3)  # clearing a failure that is not active: nothing to do
    assert ack(peer).result == MAV_RESULT_ACCEPTED
    assert target.neutral == []
    send_long(peer, MOTOR, OK, 1)
    assert ack(peer).result == MAV_RESULT_ACCEPTED
    assert len(target.neutral) == 1
    target.finish()
    send_long(peer, MOTOR, OFF, 3)
    assert ack(peer).result == MAV_RESULT_ACCEPTED
    assert [m for m, _ in target.started] == [1, 4]
    target.busy_reason = "coil driver not connected"
    target.finish()
    send_long(peer, MOTOR, OK, 0)
    assert ack(peer).result == MAV_RESULT_ACCEPTED
    target.finish()
    send_long(peer, MOTOR, OFF, 2)
    assert ack(peer).result == MAV_RESULT_TEMPORARILY_REJECTED


def test_retransmit_storm_starts_one_run_and_acks_every_copy(endpoint_factory, peer_factory, target) -> None:
    endpoint, port = endpoint_factory(failure_enabled=True)
    peer = peer_factory(port)
    copies = 200
    for i in range(copies):
        send_long(peer, MOTOR, OFF, 2, confirmation=min(i, 255))
    peer.pump(1.0)
    acks = peer.acks()
    assert len(acks) == copies
    assert {a.result for a in acks} == {MAV_RESULT_ACCEPTED}
    assert [m for m, _ in target.started] == [3]
    # the scenario ends badly; late copies of the same request still do not start a second run
    target.finish(state=4, result=2)
    for _ in range(20):
        send_long(peer, MOTOR, OFF, 2)
    peer.pump(0.5)
    assert len(peer.acks()) == copies + 20
    assert [m for m, _ in target.started] == [3]
    assert endpoint.stats.duplicates >= copies - 1 + 20
    # another sender's request is not a retransmit: after the FAILED run it is a retry and runs again;
    # while that run is RUNNING (and later SETTLED) further OFFs of the same motor are no-ops
    other = peer_factory(port, system=254, component=1)
    send_long(other, MOTOR, OFF, 2)
    assert ack(other).result == MAV_RESULT_ACCEPTED
    assert [m for m, _ in target.started] == [3, 3]
    third = peer_factory(port, system=253, component=1)
    send_long(third, MOTOR, OFF, 2)
    assert ack(third).result == MAV_RESULT_ACCEPTED
    target.finish()
    send_long(third, MOTOR, OFF, 2, confirmation=1)  # SETTLED: nothing new either
    assert ack(third).result == MAV_RESULT_ACCEPTED
    assert [m for m, _ in target.started] == [3, 3]
    # a genuine new cycle (OK, then OFF again) from the first sender is executed, not taken for a copy
    peer.received.clear()  # the storm's ACKs, already counted
    send_long(peer, MOTOR, OK, 2)
    assert ack(peer).result == MAV_RESULT_ACCEPTED
    target.finish()
    send_long(peer, MOTOR, OFF, 2)
    assert ack(peer).result == MAV_RESULT_ACCEPTED
    assert [m for m, _ in target.started] == [3, 3, 3] and len(target.neutral) == 1


def test_everything_goes_to_the_run_log(endpoint_factory, peer_factory, target) -> None:
    _, port = endpoint_factory(failure_enabled=True)
    peer = peer_factory(port, system=240, component=190)
    peer.mav.heartbeat_send(6, 8, 0, 0, 0)
    send_long(peer, MOTOR, OFF, 4)
    reply = ack(peer)
    rx = target.records_of("rx", "COMMAND_LONG")
    assert len(rx) == 1 and (rx[0].src_system, rx[0].src_component) == (240, 190)
    assert rx[0].raw[0] == 0xFD and rx[0].raw[7] == 76  # MAVLink 2 frame of msgid 76 as received
    assert target.records_of("rx", "HEARTBEAT")
    tx_acks = wait_records(target, "tx", "COMMAND_ACK")
    assert len(tx_acks) == 1 and tx_acks[0].raw == reply.get_msgbuf()
    assert "ACCEPTED" in tx_acks[0].note
    assert target.records_of("tx", "HEARTBEAT")
    assert target.records_of("tx", "STATUSTEXT")
    assert all(r.monotonic_ns > 0 and r.wall_ns > 0 for r in target.records)


def test_telemetry_names_and_transition_texts(endpoint_factory, peer_factory, target) -> None:
    _, port = endpoint_factory(failure_enabled=True, telemetry_rate_hz=20.0)
    peer = peer_factory(port)
    peer.mav.heartbeat_send(6, 8, 0, 0, 0)
    send_long(peer, MOTOR, OFF, 1)
    assert ack(peer).result == MAV_RESULT_ACCEPTED
    peer.wait_for("STATUSTEXT", lambda m: m.text == "EMASS: motor I RUNNING")
    target.finish()
    done = peer.wait_for("STATUSTEXT", lambda m: m.text.startswith("EMASS: motor I SETTLED"))
    assert done.text == "EMASS: motor I SETTLED OK"
    peer.pump(0.4)
    floats = {m.name: m.value for m in peer.received if m.get_type() == "NAMED_VALUE_FLOAT"}
    ints = {m.name: m.value for m in peer.received if m.get_type() == "NAMED_VALUE_INT"}
    assert set(floats) == {"EMASS_CGX", "EMASS_CGY", "EMASS_A1", "EMASS_A2"}
    assert floats["EMASS_A1"] == pytest.approx(157.5) and floats["EMASS_A2"] == pytest.approx(202.5)
    assert floats["EMASS_CGY"] == pytest.approx(-0.01)
    assert ints["EMASS_SCN"] == 1 and ints["EMASS_ST"] == 2 and ints["EMASS_RES"] == 1
    assert all(len(n) <= NAMED_VALUE_NAME_MAX for n in [*floats, *ints])
    hb = peer.wait_for("HEARTBEAT", lambda m: m.get_srcComponent() == 191)
    assert hb.type == 18 and hb.autopilot == 8  # MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID


def test_signing_accepts_signed_rejects_unsigned_and_wrong_key(endpoint_factory, peer_factory,
                                                               target) -> None:
    key = signing_key_from_passphrase("emass-bench")
    _, port = endpoint_factory(failure_enabled=True, signing_key=key)
    unsigned = peer_factory(port, system=201)
    wrong = peer_factory(port, system=202, signing_key=signing_key_from_passphrase("not-it"))
    signed = peer_factory(port, system=203, signing_key=key)
    send_long(unsigned, MOTOR, OFF, 1)
    send_long(wrong, MOTOR, OFF, 1)
    unsigned.pump(0.3)
    assert target.started == []
    rejected = target.records_of("rejected")
    notes = sorted(r.note for r in rejected if r.msg_type == "COMMAND_LONG")
    assert notes == ["unsigned COMMAND_LONG rejected", "wrong signature COMMAND_LONG rejected"]
    assert {r.src_system for r in rejected if r.msg_type == "COMMAND_LONG"} == {201, 202}
    send_long(signed, MOTOR, OFF, 1)
    reply = ack(signed)
    assert reply.result == MAV_RESULT_ACCEPTED and reply.target_system == 203
    assert reply._signed  # our reply is signed with the same key
    assert [m for m, _ in target.started] == [1]
    # neither rejected sender got an ACK (the wrong-key peer cannot verify ours either)
    assert unsigned.acks() == []
    assert all(a.target_system == 203 for a in wrong.acks())


def test_nan_safe_duplicate_key(endpoint_factory, peer_factory, target) -> None:
    _, port = endpoint_factory(failure_enabled=True)
    peer = peer_factory(port)
    for _ in range(5):
        send_long(peer, MOTOR, OFF, NAN, 1)
    peer.pump(0.5)
    assert len(peer.acks()) == 5 and [m for m, _ in target.started] == [1]
    assert all(math.isfinite(a.result) for a in peer.acks())


def test_follow_autopilot_reacts_to_the_autopilots_acceptance(endpoint_factory, peer_factory, target) -> None:
    endpoint, port = endpoint_factory(follow_autopilot=True)  # SYS_FAILURE_EN stays 0: the autopilot gates
    gcs = peer_factory(port, system=255, component=190)
    fc = peer_factory(port, system=1, component=1)  # the vehicle's autopilot, on the same network
    send_long(gcs, MOTOR, OFF, 2, target=(1, 1))
    gcs.pump(0.3)
    assert target.started == [] and gcs.acks() == []  # addressed to the autopilot: not ours to ACK
    fc.mav.command_ack_send(420, MAV_RESULT_DENIED, 0, 0, 255, 190)  # the autopilot refuses: nothing
    fc.pump(0.3)
    assert target.started == []
    for _ in range(3):  # the GCS retransmits, the autopilot accepts every copy
        send_long(gcs, MOTOR, OFF, 2, target=(1, 1))
        time.sleep(0.05)
        fc.mav.command_ack_send(420, MAV_RESULT_ACCEPTED, 0, 0, 255, 190)
    gcs.pump(0.5)
    assert [m for m, _ in target.started] == [3]  # motor 2 -> paper III, once
    assert target.started[0][1].source == "autopilot-ack:COMMAND_LONG"
    assert gcs.acks() == [] and endpoint.stats.duplicates == 2
    follow = [r.note for r in target.records if r.msg_type == "AUTOPILOT_FOLLOW"]
    assert len(follow) == 3 and "ACCEPTED: scenario III started" in follow[0]


def test_follow_autopilot_px4_style_vehicle_command_and_broadcast_ack(endpoint_factory, peer_factory,
                                                                      target) -> None:
    """PX4 forwards an INJECT_FAILURE addressed to the whole vehicle (1/0) to its other links and its failure
    injector ACKs with target 0/0: followed; other systems' ACKs and ACKs of unseen commands start nothing."""
    endpoint, port = endpoint_factory(follow_autopilot=True)
    gcs = peer_factory(port, system=255, component=190)
    fc = peer_factory(port, system=1, component=1)
    stranger = peer_factory(port, system=7, component=1)
    fc.mav.command_ack_send(420, MAV_RESULT_ACCEPTED, 0, 0, 0, 0)  # a command we never saw: motor unknown
    gcs.pump(0.3)  # longer than an ACK waits for its command
    send_long(gcs, MOTOR, OFF, 4, target=(1, 0))
    stranger.mav.command_ack_send(420, MAV_RESULT_ACCEPTED, 0, 0, 0, 0)  # not our vehicle's autopilot
    gcs.pump(0.3)
    assert target.started == [] and gcs.acks() == []  # the autopilot ACKs, we follow
    fc.mav.command_ack_send(420, MAV_RESULT_ACCEPTED, 0, 0, 0, 0)
    gcs.pump(0.3)
    assert [m for m, _ in target.started] == [2]  # motor 4 -> paper II
    assert (target.started[0][1].sender_system, target.started[0][1].sender_component) == (255, 190)
    assert endpoint._follower.unmatched_acks == 1
    # PX4 may send its ACK before the forwarded command (same pass of its MAVLink loop): still paired
    send_long(gcs, MOTOR, OK, 4, target=(1, 0))
    time.sleep(0.02)
    fc.mav.command_ack_send(420, MAV_RESULT_ACCEPTED, 0, 0, 0, 0)
    gcs.pump(0.2)
    target.finish()
    fc.mav.command_ack_send(420, MAV_RESULT_ACCEPTED, 0, 0, 0, 0)
    send_long(gcs, MOTOR, OFF, 3, target=(1, 0))  # after OK: motor 3 -> paper IV, ACK first
    gcs.pump(0.3)
    assert len(target.neutral) == 1 and [m for m, _ in target.started] == [2, 4], target.started


def test_serial_link_over_a_pty_pair(tmp_path, target) -> None:
    """The companion's usual link to the autopilot is a UART (TELEM2): a socat pty pair stands in for it."""
    import shutil
    import subprocess

    from emass.bench.mavlink_trigger import MavlinkTrigger, TriggerConfig

    socat = shutil.which("socat")
    if socat is None:
        pytest.skip("socat is not installed (apt-get install socat)")
    a, b = tmp_path / "ttyA", tmp_path / "ttyB"
    proc = subprocess.Popen([socat, f"pty,raw,echo=0,link={a}", f"pty,raw,echo=0,link={b}"])
    try:
        end = time.monotonic() + 5
        while time.monotonic() < end and not (a.exists() and b.exists()):
            time.sleep(0.02)
        endpoint = MavlinkTrigger(TriggerConfig(mav_url=f"{a},57600", failure_enabled=True), target).start()
        peer = Peer(f"{b},57600", system=255, component=190)
        try:
            send_long(peer, MOTOR, OFF, 4)
            assert ack(peer).result == MAV_RESULT_ACCEPTED
            assert [m for m, _ in target.started] == [2]  # motor 4 -> paper II
            # the cable is pulled: the endpoint counts link errors and keeps running (reconnect attempts)
            proc.terminate()
            proc.wait(timeout=5)
            end = time.monotonic() + 5
            while time.monotonic() < end and endpoint.stats.link_errors == 0:
                time.sleep(0.05)
            assert endpoint.stats.link_errors >= 1 and "failed" in (endpoint.last_error or "")
            assert endpoint.fatal is None and endpoint._thread is not None and endpoint._thread.is_alive()
        finally:
            peer.close()
            endpoint.stop()
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(timeout=5)


def test_a_refused_request_is_evaluated_again_on_retry(endpoint_factory, peer_factory, target) -> None:
    endpoint, port = endpoint_factory()
    peer = peer_factory(port)
    send_long(peer, MOTOR, OFF, 1)
    assert ack(peer).result == MAV_RESULT_DENIED  # gate closed
    peer.mav.param_set_send(1, 191, PARAM_FAILURE_ENABLE.encode(), 1.0, 9)
    peer.wait_for("PARAM_VALUE", lambda m: m.param_id == PARAM_FAILURE_ENABLE)
    target.busy_reason = "coil driver reconnecting"
    send_long(peer, MOTOR, OFF, 1)  # the very same request, within the duplicate window
    assert ack(peer).result == MAV_RESULT_TEMPORARILY_REJECTED
    target.busy_reason = None
    send_long(peer, MOTOR, OFF, 1)  # and again: now it can run
    assert ack(peer).result == MAV_RESULT_ACCEPTED
    send_long(peer, MOTOR, OFF, 1)  # a copy of the accepted one: not executed again
    assert ack(peer).result == MAV_RESULT_ACCEPTED
    assert [m for m, _ in target.started] == [1] and endpoint.stats.duplicates == 1
