"""Conformance of a coil driver to protocol/SPEC.md, through the protocol only (see conftest.py backends).

Each test names the SPEC section it checks. Times are measured on the link's clock (virtual in-process,
the wall clock over a pty), so the timing assertions hold on both.
"""

from __future__ import annotations

import pytest
from conformance_helper import Device
from emass.protocol.frames import encode_frame
from emass.protocol.messages import (
    PARAM_SPECS,
    SCENARIOS,
    Ack,
    Arm,
    Capability,
    ClearFaults,
    CoilState,
    DeviceState,
    Disarm,
    ErrorCode,
    Estop,
    Fault,
    FaultCode,
    GateEvent,
    GetParam,
    MagnetState,
    MsgType,
    Nack,
    Param,
    ParamValue,
    RunScenario,
    ScenarioResult,
    ScenarioState,
    ScenarioStatus,
    SetCoil,
    SetEstimate,
    SetParam,
    StepMagnet,
    StopScenario,
    TareTilt,
    TiltSample,
    to_f32,
)

# ---------------------------------------------------------- §6 session, §3.2 HELLO_REPLY, §4 heartbeats


def test_hello_reply_follows_its_ack(device: Device) -> None:
    mark = device.link.mark()
    reply = device.hello()
    assert reply.protocol == 1
    assert reply.coil_count == 32 and reply.gate_count == 32
    assert reply.max_payload == 96
    assert len(reply.build_hash) == 8
    # SPEC §4: the ACK is sent before the data the command produces
    frames = [r.frame for r in device.link.received[mark:]]
    i_ack = next(i for i, f in enumerate(frames) if f.type == MsgType.ACK)
    i_reply = next(i for i, f in enumerate(frames) if f.type == MsgType.HELLO_REPLY)
    assert i_ack < i_reply


def test_device_heartbeat_at_5_hz_and_idle_after_reset(device: Device) -> None:
    first = device.heartbeat()
    beats = [first]
    while len(beats) < 8:
        beats.append(device.heartbeat())
    assert all(b.state == DeviceState.IDLE for b in beats)
    assert first.faults == 0
    # 5 Hz on the device's clock, and that clock is monotonic in microseconds (SPEC §4, §5)
    steps_us = [(b.device_time_us - a.device_time_us) & 0xFFFF_FFFF
                for a, b in zip(beats, beats[1:], strict=False)]
    assert all(abs(d - 200_000) <= 2_000 for d in steps_us), steps_us


# ------------------------------------------------------------------ §3.4 parameters


def test_get_all_parameters_reports_spec_defaults(device: Device) -> None:
    mark = device.link.mark()
    device.ack(GetParam(param=0xFF))
    device.link.pump(0.3)
    values = {int(m.param): m.value for m in device.link.messages(ParamValue, since=mark)}
    assert set(values) == {int(p) for p in PARAM_SPECS}
    for p, spec in PARAM_SPECS.items():
        assert values[int(p)] == pytest.approx(to_f32(spec.default), rel=1e-6), spec.name


def test_set_param_range_rounding_and_refusals(device: Device) -> None:
    assert device.set_param(Param.WATCHDOG_TIMEOUT_S, 1.5) == pytest.approx(1.5)
    assert device.set_param(Param.MAX_COILS_ON, 3.4) == 3.0  # integer parameters are rounded
    assert device.set_param(Param.STEP_DWELL_S, to_f32(0.01)) == pytest.approx(0.01)  # bound in binary32
    assert device.nack(SetParam.unchecked(param=Param.I_MAX_A, value=10.5)) == ErrorCode.OUT_OF_RANGE
    assert device.nack(SetParam.unchecked(param=Param.CONTROL_LAW, value=7.0)) == ErrorCode.OUT_OF_RANGE
    assert device.nack(SetParam.unchecked(param=99, value=1.0)) == ErrorCode.BAD_PARAM
    assert device.nack(GetParam.unchecked(param=99)) == ErrorCode.BAD_PARAM
    # a refused value is not applied
    assert device.param(Param.I_MAX_A) == pytest.approx(10.0)


# ------------------------------------------------------------------ §3.1 arming, coils, ESTOP


def test_coils_need_arm_and_respect_limits(device: Device) -> None:
    assert device.nack(SetCoil(coil=3, current_ma=1000)) in (ErrorCode.NOT_ARMED, ErrorCode.BAD_STATE)
    device.ack(Arm())
    device.expect_state(DeviceState.ARMED)
    assert device.nack(SetCoil.unchecked(coil=32, current_ma=1000, max_on_ms=0)) == ErrorCode.OUT_OF_RANGE
    assert device.nack(SetCoil.unchecked(coil=3, current_ma=10001, max_on_ms=0)) == ErrorCode.OUT_OF_RANGE
    assert device.nack(SetCoil.unchecked(coil=3, current_ma=1000, max_on_ms=5001)) == ErrorCode.OUT_OF_RANGE
    mark = device.link.mark()
    device.ack(SetCoil(coil=3, current_ma=1500, max_on_ms=0))
    cs = device.link.wait_for(lambda m: isinstance(m, CoilState) and m.energised, 1.0, since=mark)
    assert cs is not None and cs.currents_by_coil() == {3: 1500}  # type: ignore[attr-defined]
    for c in (4, 5, 6):
        device.ack(SetCoil(coil=c, current_ma=500))
    # MAX_COILS_ON = 4 (default): a fifth coil is refused
    assert device.nack(SetCoil(coil=7, current_ma=500)) == ErrorCode.LIMIT
    mark = device.link.mark()
    device.ack(Disarm())
    cs = device.link.wait_for(lambda m: isinstance(m, CoilState) and m.energised == 0, 1.0, since=mark)
    assert cs is not None, "DISARM must switch every coil off"
    device.expect_state(DeviceState.IDLE)


def test_coil_switches_off_at_its_max_on_time(device: Device) -> None:
    device.ack(Arm())
    mark = device.link.mark()
    device.ack(SetCoil(coil=10, current_ma=2000, max_on_ms=200))
    on = device.link.wait_for(lambda m: isinstance(m, CoilState) and m.energised >> 10 & 1, 1.0, since=mark)
    assert on is not None
    after_on = next(i for i, r in enumerate(device.link.received) if r.frame.message is on) + 1
    off = device.link.wait_for(lambda m: isinstance(m, CoilState) and not m.energised >> 10 & 1, 1.5,
                               since=after_on)
    assert off is not None
    # measured on the device's clock (its COIL_STATE timestamps): on for max_on_ms, within a loop or two
    on_s = ((off.device_time_us - on.device_time_us) & 0xFFFF_FFFF) / 1e6
    assert 0.19 <= on_s <= 0.22


def test_estop_latches_until_disarm(device: Device) -> None:
    device.ack(Arm())
    device.ack(SetCoil(coil=12, current_ma=3000))
    mark = device.link.mark()
    device.ack(Estop())
    assert device.link.wait_for(lambda m: isinstance(m, CoilState) and m.energised == 0, 1.0, since=mark)
    device.expect_state(DeviceState.ESTOP)
    assert device.nack(Arm()) in (ErrorCode.BAD_STATE, ErrorCode.FAULT_ACTIVE)
    assert device.nack(SetCoil(coil=12, current_ma=3000)) in (ErrorCode.NOT_ARMED, ErrorCode.BAD_STATE)
    device.ack(Disarm())
    device.expect_state(DeviceState.IDLE)
    device.ack(Arm())


# ------------------------------------------------------------------ §4 watchdog, §3.6 faults


def test_watchdog_de_energises_within_timeout_and_latches(device: Device) -> None:
    device.ack(Arm())
    device.ack(SetCoil(coil=8, current_ma=4000))
    device.link.pump(0.2)
    device.link.heartbeats = False
    t_stop = device.link.last_sent_s  # the host's last frame
    assert t_stop is not None
    mark = device.link.mark()
    fault = device.link.wait_for(lambda m: isinstance(m, Fault) and m.code == FaultCode.WATCHDOG, 2.0,
                                 since=mark)
    assert fault is not None, "no FAULT WATCHDOG after heartbeats stopped"
    t_fault = device.link.received_at(fault)
    # the last host frame was sent just before t_stop; coils must be off within WATCHDOG_TIMEOUT_S (0.5 s).
    # The margin covers the link and, on wall-clock backends, the OS scheduling both processes on a busy
    # machine (the exact bound is checked on the virtual clock in tests/sim_backend/test_device_watchdog.py)
    margin = 0.01 if device.name == "sim" else 0.3
    assert t_fault - t_stop <= 0.5 + margin
    received = [r.frame.message for r in device.link.received[mark:]]
    i_fault = received.index(fault)
    offs = [i for i, m in enumerate(received) if isinstance(m, CoilState) and m.energised == 0]
    assert offs and offs[0] < i_fault, "every coil is de-energised before the FAULT frame is sent"
    device.link.heartbeats = True
    hb = device.heartbeat()
    assert hb.state == DeviceState.FAULT and hb.faults & FaultCode.WATCHDOG.mask
    assert device.nack(Arm()) == ErrorCode.FAULT_ACTIVE
    device.ack(ClearFaults())
    hb = device.heartbeat()
    assert hb.state == DeviceState.IDLE and hb.faults == 0
    device.ack(Arm())


# ------------------------------------------------------------------ §4 reliability


def test_duplicate_command_is_answered_not_executed(device: Device) -> None:
    device.ack(Arm())
    seq = device.link.next_seq()
    run = RunScenario.predefined(1, law=2)
    mark = device.link.mark()
    device.link.send(run, seq)
    first = device.link.wait_for(lambda m: isinstance(m, Ack | Nack) and m.acked_seq == seq, 1.0, since=mark)
    assert isinstance(first, Ack)
    # the same (seq, type) again while it runs: executing it would be NACKed BAD_STATE
    mark = device.link.mark()
    device.link.send(run, seq)
    again = device.link.wait_for(lambda m: isinstance(m, Ack | Nack) and m.acked_seq == seq, 1.0, since=mark)
    assert isinstance(again, Ack), "a repeated (seq, type) must get the remembered reply"
    # a new seq is a new command
    assert device.nack(RunScenario.predefined(1, law=2)) == ErrorCode.BAD_STATE
    device.ack(StopScenario())


def test_bad_frames_are_counted_not_answered(device: Device) -> None:
    before = device.heartbeat()
    seq = device.link.next_seq()
    wire = bytearray(encode_frame(MsgType.ARM, seq, b""))
    wire[2] ^= 0x40  # corrupt a byte: CRC error
    mark = device.link.mark()
    device.link.send_raw(bytes(wire))
    device.link.send_raw(b"\x00\x00\x00")  # delimiter runs are not errors
    device.link.pump(0.5)
    assert not [m for m in device.link.messages((Ack, Nack), since=mark) if m.acked_seq == seq]
    after = device.heartbeat()
    assert (after.rx_errors - before.rx_errors) & 0xFFFF == 1
    device.expect_state(DeviceState.IDLE)  # the corrupted ARM was not executed


def test_unknown_command_and_bad_length_are_nacked(device: Device) -> None:
    seq = device.link.next_seq()
    mark = device.link.mark()
    device.link.send_raw(encode_frame(0x3E, seq, b"\x01"))
    nack = device.link.wait_for(lambda m: isinstance(m, Nack) and m.acked_seq == seq, 1.0, since=mark)
    assert nack is not None and nack.error == ErrorCode.UNKNOWN_TYPE and nack.acked_type == 0x3E
    seq = device.link.next_seq()
    mark = device.link.mark()
    device.link.send_raw(encode_frame(MsgType.SET_PARAM, seq, b"\x01\x00"))  # needs 5 bytes
    nack = device.link.wait_for(lambda m: isinstance(m, Nack) and m.acked_seq == seq, 1.0, since=mark)
    assert nack is not None and nack.error == ErrorCode.BAD_LENGTH


# ------------------------------------------------------------------ §3.3 scenarios


def test_run_scenario_refusals(device: Device) -> None:
    assert device.nack(RunScenario.predefined(1)) == ErrorCode.BAD_STATE  # not armed
    device.ack(Arm())
    assert device.nack(RunScenario.unchecked(scenario=1, law=7, flags=0, target1_cdeg=0, target2_cdeg=0)) \
        == ErrorCode.BAD_LAW
    assert device.nack(RunScenario.unchecked(scenario=0, law=13, flags=0, target1_cdeg=36000,
                                             target2_cdeg=100)) == ErrorCode.OUT_OF_RANGE
    assert device.nack(RunScenario.unchecked(scenario=0, law=13, flags=0, target1_cdeg=9000,
                                             target2_cdeg=27000, coils1=(40,), coils2=())) \
        == ErrorCode.OUT_OF_RANGE


@pytest.mark.parametrize("scenario", [1, 2, 3, 4])
def test_malfunction_scenario_reaches_table2_targets(device: Device, scenario: int) -> None:
    """Paper Table 2 through the protocol, with the device's own (gate-based) position estimate."""
    device.hello()
    device.ack(Arm())
    mark = device.link.mark()
    device.ack(RunScenario.predefined(scenario, law=2))  # the improved law: eq. 13 does not settle II, IV
    end = device.scenario_end(6.0, since=mark)
    assert end.state == ScenarioState.SETTLED and end.result == ScenarioResult.OK
    spec = SCENARIOS[scenario]
    for got, want in ((end.angle1_cdeg, spec.target1_deg), (end.angle2_cdeg, spec.target2_deg)):
        err = abs((got / 100.0 - want + 180.0) % 360.0 - 180.0)
        assert err <= 0.573 + 0.01  # SETTLE_TOL_DEG, on the device's estimate
    statuses = device.link.messages(ScenarioStatus, since=mark)
    assert statuses[0].state == ScenarioState.RUNNING
    assert device.link.messages(GateEvent, since=mark), "magnets moving past gates produce GATE_EVENTs"
    device.expect_state(DeviceState.ARMED)  # a finished scenario leaves the device armed


def _end_angles(end: ScenarioStatus) -> tuple[float, float]:
    return end.angle1_cdeg / 100.0, end.angle2_cdeg / 100.0


def _near(a: float, b: float, tol: float = 0.573 + 0.01) -> bool:
    return abs((a - b + 180.0) % 360.0 - 180.0) <= tol


def test_step_magnet_moves_one_magnet_by_whole_coils(device: Device) -> None:
    device.ack(Arm())
    mark = device.link.mark()
    device.ack(StepMagnet(magnet=0, steps=2))
    end = device.scenario_end(5.0, since=mark)
    assert end.result == ScenarioResult.OK
    a1, a2 = _end_angles(end)
    assert _near(a1, 90.0 + 2 * 11.25) and _near(a2, 270.0)
    # onto or past the other magnet, or a magnet that does not exist: refused
    assert device.nack(StepMagnet(magnet=0, steps=14)) == ErrorCode.OUT_OF_RANGE
    assert device.nack(StepMagnet(magnet=1, steps=-14)) == ErrorCode.OUT_OF_RANGE
    assert device.nack(StepMagnet.unchecked(magnet=2, steps=1)) == ErrorCode.OUT_OF_RANGE


def test_custom_targets_then_neutral_returns_to_park(device: Device) -> None:
    device.ack(Arm())
    mark = device.link.mark()
    device.ack(RunScenario(scenario=0, law=2, target1_cdeg=4500, target2_cdeg=31500))
    end = device.scenario_end(6.0, since=mark)
    assert end.result == ScenarioResult.OK
    assert all(_near(a, t) for a, t in zip(_end_angles(end), (45.0, 315.0), strict=True))
    mark = device.link.mark()
    device.ack(RunScenario.predefined(5, law=2))  # neutral: PARK_DEG_1 / PARK_DEG_2
    end = device.scenario_end(6.0, since=mark)
    assert end.result == ScenarioResult.OK and end.scenario == 5
    assert all(_near(a, t) for a, t in zip(_end_angles(end), (90.0, 270.0), strict=True))


def test_stop_scenario_aborts_and_stays_armed(device: Device) -> None:
    device.ack(Arm())
    mark = device.link.mark()
    device.ack(RunScenario.predefined(2, law=13))
    device.link.pump(0.1)
    device.ack(StopScenario())
    end = device.scenario_end(1.0, since=mark)
    assert end.state == ScenarioState.ABORTED and end.result == ScenarioResult.ABORTED
    assert device.link.wait_for(lambda m: isinstance(m, CoilState) and m.energised == 0, 1.0, since=mark)
    device.expect_state(DeviceState.ARMED)


def test_set_estimate_only_while_not_running(device: Device) -> None:
    device.ack(SetEstimate(angle1_cdeg=9000, angle2_cdeg=27000))
    assert device.nack(SetEstimate.unchecked(angle1_cdeg=36000, angle2_cdeg=0)) == ErrorCode.OUT_OF_RANGE
    device.ack(Arm())
    device.ack(RunScenario.predefined(3, law=2))
    assert device.nack(SetEstimate(angle1_cdeg=9000, angle2_cdeg=27000)) == ErrorCode.BAD_STATE
    assert device.nack(SetParam(param=Param.I_MAX_A, value=5.0)) == ErrorCode.BAD_STATE


# ------------------------------------------------------------------ §4 streams and their counters


def test_streams_rates_and_counters(device: Device) -> None:
    caps = device.hello().capabilities
    mark = device.link.mark()
    device.link.pump(1.0)

    def rate_hz(msgs: list) -> float:
        """Messages per second of the device's own clock (a real-time peer may lag the host's clock)."""
        span_us = (msgs[-1].device_time_us - msgs[0].device_time_us) & 0xFFFF_FFFF
        return (len(msgs) - 1) / (span_us / 1e6)

    mags = device.link.messages(MagnetState, since=mark)
    assert len(mags) >= 10 and abs(rate_hz(mags) - 20.0) <= 1.0  # MAGNET_STATE_RATE_HZ = 20
    assert all((b.counter - a.counter) & 0xFFFF == 1 for a, b in zip(mags, mags[1:], strict=False))
    assert all(m.flags & 0b11 == 0b11 for m in mags)  # both estimates valid after reset
    tilts = device.link.messages(TiltSample, since=mark)
    if caps & Capability.IMU:
        assert len(tilts) >= 50 and abs(rate_hz(tilts) - 100.0) <= 5.0  # TILT_RATE_HZ = 100
        assert all((b.counter - a.counter) & 0xFFFF == 1 for a, b in zip(tilts, tilts[1:], strict=False))
        device.set_param(Param.TILT_RATE_HZ, 0)
        mark = device.link.mark()
        device.link.pump(0.3)
        assert not device.link.messages(TiltSample, since=mark)
    else:
        assert not tilts
    assert device.link.tracker.seq.lost == 0  # a clean link loses nothing


def test_tare_tilt(device: Device) -> None:
    caps = device.hello().capabilities
    if not caps & Capability.IMU:
        assert device.nack(TareTilt()) == ErrorCode.NO_IMU
        return
    device.ack(TareTilt())
    mark = device.link.mark()
    device.link.pump(0.3)
    tilts = device.link.messages(TiltSample, since=mark)
    assert tilts
    mean_roll = sum(t.roll_cdeg for t in tilts) / len(tilts)
    mean_pitch = sum(t.pitch_cdeg for t in tilts) / len(tilts)
    assert abs(mean_roll) < 20 and abs(mean_pitch) < 20  # within 0.2 deg of zero after tare


def test_acks_carry_seq_and_type(device: Device) -> None:
    reply = device.link.command(GetParam(param=Param.SETTLE_TIME_S))
    assert isinstance(reply, Ack) and reply.acked_type == MsgType.GET_PARAM
