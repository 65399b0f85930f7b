"""Independent MAVLink peers against the endpoint (in-test FaultTarget): MAVSDK-Python and MAVProxy.

MAVSDK-Python 4.1.0 (libcmavsdk, C++) only talks to an *autopilot*: it waits for a HEARTBEAT from component 1
with an autopilot type other than MAV_AUTOPILOT_INVALID, and addresses its failure command to that
component. On a real vehicle that is the flight controller, not us. These tests therefore configure the
endpoint as component 1 with MAV_AUTOPILOT_GENERIC (``emass mavlink --compid 1 --autopilot generic``): the
bench-only set-up, where no autopilot is present and the bench takes the autopilot's place. With
``--autopilot px4`` MAVSDK also reads SYS_FAILURE_EN first (PX4 only), which the second test checks.
MAVProxy 1.8.75 sends ``long INJECT_FAILURE ...`` to target 0/0 (broadcast), which a companion at 191 takes.
"""

from __future__ import annotations

import struct
import time
from collections.abc import Iterator

import pytest
from emass.bench.mavlink_trigger import (
    MAV_AUTOPILOT_GENERIC,
    MavlinkTrigger,
    TriggerConfig,
    signing_key_from_passphrase,
)
from mavlink_support import MavproxyPeer, RecordingTarget, free_udp_port, mavsdk_inject

MAV_AUTOPILOT_PX4 = 12


def _mavsdk_endpoint(target: RecordingTarget, **kw) -> tuple[MavlinkTrigger, int]:
    port = free_udp_port()
    config = TriggerConfig(mav_url=f"udpout:127.0.0.1:{port}", component_id=1, **kw)
    return MavlinkTrigger(config, target).start(), port


def test_mavsdk_failure_injection_starts_the_mapped_scenario() -> None:
    target = RecordingTarget()
    endpoint, port = _mavsdk_endpoint(target, heartbeat_autopilot=MAV_AUTOPILOT_GENERIC, failure_enabled=True)
    try:
        verdict = mavsdk_inject(port, motor=2)
        assert verdict["result"] == "SUCCESS", verdict
        assert [m for m, _ in target.started] == [3]  # autopilot motor 2 (rear left) -> paper motor III
        trig = target.started[0][1]
        assert trig.source == "COMMAND_LONG" and trig.autopilot_motor == 2
        acks = [r for r in target.records_of("tx", "COMMAND_ACK") if "scenario III started" in r.note]
        assert len(acks) == 1
        # addressed to MAVSDK's own ids (GROUND_STATION: 245/190), which MAVSDK checked before SUCCESS
        assert (trig.sender_system, trig.sender_component) == (245, 190)
        target.finish()
        verdict = mavsdk_inject(port, motor=2, failure_type="OK")
        assert verdict["result"] == "SUCCESS", verdict
        assert len(target.neutral) == 1
    finally:
        endpoint.stop()


def test_mavsdk_reads_the_gate_and_is_denied_when_disabled() -> None:
    target = RecordingTarget()
    endpoint, port = _mavsdk_endpoint(target, heartbeat_autopilot=MAV_AUTOPILOT_PX4, failure_enabled=False)
    try:
        verdict = mavsdk_inject(port, motor=1)
        # MAVSDK reads SYS_FAILURE_EN and sends the command concurrently: if our PARAM_VALUE (0) arrives
        # first it gives up with DISABLED without sending, otherwise our COMMAND_ACK says DENIED
        assert verdict["result"] in ("DENIED", "DISABLED"), verdict
        assert target.started == []
        reads = target.records_of("rx", "PARAM_REQUEST_READ")
        assert reads, "MAVSDK did not read SYS_FAILURE_EN"
        answers = [r for r in target.records_of("tx", "PARAM_VALUE")]
        assert answers and b"SYS_FAILURE_EN" in answers[0].raw
        payload_value = struct.unpack("<i", answers[0].raw[10:14])[0]  # bytewise INT32 = 0
        assert payload_value == 0
    finally:
        endpoint.stop()


@pytest.fixture(scope="module")
def mavproxy_rig(tmp_path_factory) -> Iterator[tuple[MavproxyPeer, MavlinkTrigger, RecordingTarget]]:
    """One MAVProxy process for the module (its start-up is the slow part) and one endpoint."""
    target = RecordingTarget()
    port = free_udp_port()
    endpoint = MavlinkTrigger(TriggerConfig(mav_url=f"udpin:127.0.0.1:{port}", failure_enabled=True),
                              target).start()
    peer = MavproxyPeer(port, str(tmp_path_factory.mktemp("mavproxy")))
    try:
        yield peer, endpoint, target
    finally:
        peer.close()
        endpoint.stop()


def _settle_and_clear(peer: MavproxyPeer, target: RecordingTarget, motor: int) -> None:
    target.finish()
    mark = peer.mark()
    peer.cmd(f"long INJECT_FAILURE 101 0 {motor}")
    peer.wait_line("INJECT_FAILURE: ACCEPTED", mark)
    target.finish()


def test_mavproxy_unsigned_long_inject_failure_each_motor(mavproxy_rig) -> None:
    peer, endpoint, target = mavproxy_rig
    expected = {1: 1, 2: 3, 3: 4, 4: 2}
    for motor, paper in expected.items():
        mark = peer.mark()
        peer.cmd(f"long INJECT_FAILURE 101 1 {motor}")
        peer.wait_line("Got COMMAND_ACK: INJECT_FAILURE: ACCEPTED", mark)
        assert target.started[-1][0] == paper
        assert target.started[-1][1].sender_system == 255 and target.started[-1][1].sender_component == 230
        _settle_and_clear(peer, target, motor)
    assert [m for m, _ in target.started] == list(expected.values())
    # the endpoint's STATUSTEXTs reach MAVProxy's console
    peer.wait_line("AP: EMASS: motor IV RUNNING")


def test_mavproxy_signing(mavproxy_rig) -> None:
    peer, endpoint, target = mavproxy_rig
    n_started = len(target.started)
    endpoint.set_signing_key(signing_key_from_passphrase("emass-rig-7"))
    # unsigned: rejected and logged, no ACK
    peer.cmd("long INJECT_FAILURE 101 1 1")
    # wrong passphrase: rejected and logged
    peer.cmd("signing key not-the-rig-key")
    peer.wait_line("Setup signing key")
    mark = peer.mark()
    peer.cmd("long INJECT_FAILURE 101 1 1")
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and len([r for r in target.records_of("rejected")
                                                if r.msg_type == "COMMAND_LONG"]) < 2:
        time.sleep(0.02)
    notes = [r.note for r in target.records_of("rejected") if r.msg_type == "COMMAND_LONG"]
    assert "unsigned COMMAND_LONG rejected" in notes and "wrong signature COMMAND_LONG rejected" in notes
    assert len(target.started) == n_started
    assert not any("INJECT_FAILURE: ACCEPTED" in ln for ln in peer.lines[mark:])
    # the rig's passphrase: accepted
    peer.cmd("signing key emass-rig-7")
    mark = peer.mark()
    peer.cmd("long INJECT_FAILURE 101 1 3")
    peer.wait_line("Got COMMAND_ACK: INJECT_FAILURE: ACCEPTED", mark)
    assert target.started[-1][0] == 4
    assert endpoint.stats.rejected_signature >= 2
    _settle_and_clear(peer, target, 3)


def test_mavproxy_gets_the_parameters_at_once_and_sets_the_gate(tmp_path) -> None:
    """MAVProxy asks for parameters over MAVFTP first: NAKed, it falls back to PARAM_REQUEST_LIST at once
    (ignored, it waited ~14 s: tests/mavlink/peers/mavproxy_param_time.py), and `param set` then works."""
    target = RecordingTarget()
    port = free_udp_port()
    endpoint = MavlinkTrigger(TriggerConfig(mav_url=f"udpin:127.0.0.1:{port}"), target).start()
    # a lab's MAVProxy targets the vehicle (system 1); the bridge is its component 191
    peer = MavproxyPeer(port, str(tmp_path), modules="param,ftp,cmdlong",
                        extra=("--target-system=1", "--target-component=191"))
    try:
        t0 = time.monotonic()
        peer.wait_line("Received 11 parameters", timeout_s=8)
        assert time.monotonic() - t0 < 8
        assert endpoint.stats.ftp_refused >= 1
        peer.cmd("param set SYS_FAILURE_EN 1")
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and not endpoint.failure_enabled:
            time.sleep(0.02)
        assert endpoint.failure_enabled
        assert not any("Unable to find parameter" in ln for ln in peer.lines)
        mark = peer.mark()
        peer.cmd("long INJECT_FAILURE 101 1 4")
        peer.wait_line("INJECT_FAILURE: ACCEPTED", mark)
        assert [m for m, _ in target.started] == [2]
    finally:
        peer.close()
        endpoint.stop()


def test_mavproxy_shows_the_chunked_fault_text_and_clears_the_fault(mavproxy_rig) -> None:
    """MAVProxy reassembles our MAVLink 2 STATUSTEXT chunks into one line; its `long INJECT_FAILURE 101 0 0`
    clears the latched fault after OFF was refused."""
    from dataclasses import replace

    peer, endpoint, target = mavproxy_rig
    endpoint.set_signing_key(None)  # the signing test before may have left a key
    mark = peer.mark()
    target._set(replace(target.snapshot(), faults=1, device_state=3))  # WATCHDOG latched
    line = peer.wait_line("driver fault WATCHDOG latched", mark)
    assert peer.lines[line].endswith("clear: INJECT_FAILURE OK (101 0 0)"), peer.lines[line]  # one line
    mark = peer.mark()
    peer.cmd("long INJECT_FAILURE 101 1 2")
    peer.wait_line("Got COMMAND_ACK: INJECT_FAILURE: FAILED", mark)
    mark = peer.mark()
    peer.cmd("long INJECT_FAILURE 101 0 0")
    peer.wait_line("Got COMMAND_ACK: INJECT_FAILURE: ACCEPTED", mark)
    assert len(target.cleared) == 1
    peer.wait_line("AP: EMASS: coil driver ready", mark)
