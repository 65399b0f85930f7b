"""Real-fault watchers: synthetic ESC telemetry from a pymavlink "autopilot" trips the matching scenario."""

from __future__ import annotations

import time

import pytest
from emass.bench.mavlink_watchers import WatcherConfig
from emass.protocol.errors import ConfigError
from mavlink_support import Peer, RecordingTarget

ARMED = 128 | 1  # MAV_MODE_FLAG_SAFETY_ARMED | CUSTOM_MODE_ENABLED


def autopilot(peer_factory, port: int) -> Peer:
    """A pymavlink peer posing as the vehicle's flight controller (system 1, component 1)."""
    return peer_factory(port, system=1, component=1)


def heartbeat(peer: Peer, armed: bool) -> None:
    peer.mav.heartbeat_send(2, 12, ARMED if armed else 0, 0, 4)  # MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4


def wait_started(target: RecordingTarget, n: int = 1, timeout_s: float = 3.0) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and len(target.started) < n:
        time.sleep(0.01)


def test_watchers_are_off_by_default(endpoint_factory, peer_factory, target) -> None:
    endpoint, port = endpoint_factory(failure_enabled=True)
    fc = autopilot(peer_factory, port)
    heartbeat(fc, armed=True)
    fc.mav.esc_info_send(0, 0, 1, 4, 1, 0b1111, [0, 0, 32, 0], [0] * 4, [2500] * 4)
    fc.mav.statustext_send(0, b"Potential Thrust Loss (3)")
    fc.pump(0.3)
    assert target.started == [] and endpoint.stats.watcher_trips == 0
    # ... but the ESC messages were decoded with our dialect and logged
    assert target.records_of("rx", "ESC_INFO")


def test_esc_info_failure_flags_trip(endpoint_factory, peer_factory, target) -> None:
    endpoint, port = endpoint_factory(watchers=WatcherConfig.parse("esc-info"))
    fc = autopilot(peer_factory, port)
    heartbeat(fc, armed=True)
    fc.mav.esc_info_send(0, 0, 1, 4, 1, 0b1111, [0, 0, 2, 0], [0] * 4, [2500] * 4)  # over-voltage only
    fc.pump(0.2)
    assert target.started == []
    fc.mav.esc_info_send(0, 0, 2, 4, 1, 0b1011, [0, 0, 32, 0], [0, 0, 1, 0], [2500] * 4)  # ESC 2: stuck
    wait_started(target)
    assert [m for m, _ in target.started] == [4]  # ESC index 2 = motor 3 -> paper IV
    trig = target.started[0][1]
    assert trig.source == "watcher:esc-info" and trig.autopilot_motor == 3
    # latched: the same flags again do not start anything more; SYS_FAILURE_EN does not gate real faults
    fc.mav.esc_info_send(0, 0, 3, 4, 1, 0b1011, [0, 0, 32, 0], [0, 0, 1, 0], [2500] * 4)
    fc.pump(0.2)
    assert len(target.started) == 1 and endpoint.stats.watcher_trips == 1
    assert any("esc-info" in r.note for r in target.records if r.msg_type == "WATCHER_TRIP")


def test_esc_status_rpm_collapse_only_while_armed(endpoint_factory, peer_factory, target) -> None:
    _, port = endpoint_factory(watchers=WatcherConfig.parse("esc-status", rpm_hold_s=0.1))
    fc = autopilot(peer_factory, port)
    heartbeat(fc, armed=False)
    for _ in range(10):  # disarmed: a stopped motor is normal
        fc.mav.esc_status_send(0, 0, [0, 5000, 5000, 5000], [16.0] * 4, [3.0] * 4)
        time.sleep(0.02)
    fc.pump(0.1)
    assert target.started == []
    heartbeat(fc, armed=True)
    fc.mav.esc_status_send(0, 0, [5200, 5100, 300, 5000], [16.0] * 4, [3.0] * 4)  # one glitchy sample
    fc.mav.esc_status_send(0, 0, [5200, 5100, 5100, 5000], [16.0] * 4, [3.0] * 4)
    fc.pump(0.2)
    assert target.started == []
    for _ in range(15):  # motor 2 collapses and stays down
        fc.mav.esc_status_send(0, 0, [5200, 150, 5100, 5000], [16.0] * 4, [0.1, 0.1, 3.0, 3.0])
        time.sleep(0.02)
    wait_started(target)
    assert [m for m, _ in target.started] == [3]  # motor 2 -> paper III
    assert target.started[0][1].source == "watcher:esc-status"


def test_ardupilot_esc_telemetry_and_thrust_loss(endpoint_factory, peer_factory, target) -> None:
    _, port = endpoint_factory(watchers=WatcherConfig.parse("esc-telemetry,thrust-loss", rpm_hold_s=0.05))
    fc = autopilot(peer_factory, port)
    heartbeat(fc, armed=True)
    fc.mav.statustext_send(0, b"Potential Thrust Loss (4)")  # ArduCopter, 1-based motor number
    wait_started(target)
    assert [m for m, _ in target.started] == [2]  # motor 4 -> paper II
    assert target.started[0][1].source == "watcher:thrust-loss"
    # the ArduPilot rpm watcher (ESC_TELEMETRY_1_TO_4) while scenario II is active: a second motor's
    # collapse is reported but cannot start another run (TEMPORARILY_REJECTED, logged)
    for _ in range(10):
        fc.mav.esc_telemetry_1_to_4_send([40] * 4, [1600] * 4, [300] * 4, [0] * 4, [9000, 9100, 200, 9000],
                                         [1] * 4)
        time.sleep(0.02)
    fc.pump(0.2)
    assert len(target.started) == 1
    trips = [r.note for r in target.records if r.msg_type == "WATCHER_TRIP"]
    assert any(n.startswith("esc-telemetry: motor 3") and "TEMPORARILY_REJECTED" in n for n in trips)


def test_watcher_config_errors() -> None:
    with pytest.raises(ConfigError, match="unknown MAVLink watcher"):
        WatcherConfig.parse("esc-info,rpm")
    with pytest.raises(ConfigError, match="rpm_collapse_fraction"):
        WatcherConfig.parse("all", rpm_collapse_fraction=1.5)
    assert WatcherConfig.parse("all").enabled == {"esc-info", "esc-status", "esc-telemetry", "thrust-loss",
                                                  "motor-output"}
    with pytest.raises(ConfigError, match="output_others_max"):
        WatcherConfig.parse("motor-output", output_saturation=0.5, output_others_max=0.6)
    assert WatcherConfig.parse("").enabled == frozenset()


def test_watchers_trust_only_our_vehicles_autopilot(endpoint_factory, peer_factory, target) -> None:
    """System 7's armed HEARTBEAT and collapsing ESC_STATUS, or another component of our system, start
    nothing; our autopilot's do."""
    endpoint, port = endpoint_factory(watchers=WatcherConfig.parse("all", rpm_hold_s=0.05))
    stranger = peer_factory(port, system=7, component=1)
    heartbeat(stranger, armed=True)
    for _ in range(10):
        stranger.mav.esc_status_send(0, 0, [5200, 0, 5100, 5000], [16.0] * 4, [3.0] * 4)
        time.sleep(0.02)
    stranger.mav.esc_info_send(0, 0, 1, 4, 1, 0b1111, [32, 0, 0, 0], [0] * 4, [2500] * 4)
    stranger.mav.statustext_send(0, b"Potential Thrust Loss (3)")
    companion = peer_factory(port, system=1, component=50)  # our system, not its autopilot
    heartbeat(companion, armed=True)
    companion.mav.statustext_send(0, b"Potential Thrust Loss (3)")
    ours = autopilot(peer_factory, port)
    heartbeat(ours, armed=False)  # our vehicle is disarmed: its ESC faults do not trip either
    ours.mav.esc_info_send(0, 0, 1, 4, 1, 0b1111, [32, 0, 0, 0], [0] * 4, [2500] * 4)
    ours.pump(0.3)
    assert target.started == [] and endpoint.stats.watcher_trips == 0
    assert endpoint._watchers.ignored >= 14 and not endpoint._watchers.armed
    heartbeat(ours, armed=True)
    ours.mav.esc_info_send(0, 0, 2, 4, 1, 0b1111, [32, 0, 0, 0], [0] * 4, [2500] * 4)
    wait_started(target)
    assert [m for m, _ in target.started] == [1]  # motor 1 -> paper I
    assert target.started[0][1].sender_system == 1


def test_a_refused_trip_rearms_and_fires_when_it_can(endpoint_factory, peer_factory, target) -> None:
    """The coil driver is busy when ESC 3 fails: the trip is refused, fires again after rearm_s, and starts
    the scenario once the driver is free."""
    endpoint, port = endpoint_factory(watchers=WatcherConfig.parse("esc-info", rearm_s=0.6))
    fc = autopilot(peer_factory, port)
    heartbeat(fc, armed=True)
    target.busy_reason = "the link to sim:// is down"
    fc.mav.esc_info_send(0, 0, 1, 4, 1, 0b1111, [0, 0, 32, 0], [0] * 4, [2500] * 4)
    fc.pump(0.1)
    assert target.started == [] and endpoint.stats.watcher_trips == 1
    target.busy_reason = None
    fc.mav.esc_info_send(0, 0, 2, 4, 1, 0b1111, [0, 0, 32, 0], [0] * 4, [2500] * 4)  # within rearm_s
    fc.pump(0.05)
    assert target.started == []
    time.sleep(0.5)
    fc.mav.esc_info_send(0, 0, 3, 4, 1, 0b1111, [0, 0, 32, 0], [0] * 4, [2500] * 4)  # ESC_INFO at 1 Hz
    wait_started(target)
    assert [m for m, _ in target.started] == [4] and endpoint.stats.watcher_trips == 2


def servo(fc: Peer, outputs: list[int], n: int = 1, period_s: float = 0.02) -> None:
    for _ in range(n):
        fc.mav.servo_output_raw_send(0, 0, *outputs, 0, 0, 0, 0)
        time.sleep(period_s)


def test_motor_output_saturation_trips_after_the_hold(endpoint_factory, peer_factory, target) -> None:
    endpoint, port = endpoint_factory(watchers=WatcherConfig.parse("motor-output", output_hold_s=0.3))
    fc = autopilot(peer_factory, port)
    heartbeat(fc, armed=False)
    servo(fc, [1000, 1000, 2000, 1000], n=20)  # disarmed: anything goes
    heartbeat(fc, armed=True)
    servo(fc, [1500, 1480, 1520, 1510], n=10)  # hover
    servo(fc, [1960, 1970, 1990, 1955], n=25)  # full-throttle climb: every motor high
    servo(fc, [1450, 1400, 1990, 1500], n=5)  # a short manoeuvre (0.1 s < hold)
    servo(fc, [1500, 1480, 1520, 1510], n=5)
    fc.pump(0.1)
    assert target.started == []
    servo(fc, [1450, 1400, 1990, 1500], n=25)  # motor 3 saturated for 0.5 s, the others mid-range
    wait_started(target)
    assert [m for m, _ in target.started] == [4]  # motor 3 -> paper IV
    trig = target.started[0][1]
    assert trig.source == "watcher:motor-output" and "SERVO_OUTPUT_RAW output 3 at 1990" in trig.detail
    assert endpoint.stats.watcher_trips == 1


def test_motor_output_from_actuator_output_status(endpoint_factory, peer_factory, target) -> None:
    _, port = endpoint_factory(watchers=WatcherConfig.parse("motor-output", output_hold_s=0.1))
    fc = autopilot(peer_factory, port)
    heartbeat(fc, armed=True)
    for _ in range(15):
        fc.mav.actuator_output_status_send(0, 8, [1500.0, 2000.0, 1450.0, 1400.0] + [0.0] * 28)
        time.sleep(0.02)
    wait_started(target)
    assert [m for m, _ in target.started] == [3]  # motor 2 -> paper III
