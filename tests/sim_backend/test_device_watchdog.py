"""Stopping heartbeats de-energises every coil within the watchdog time, checked on the virtual clock against
the plant's own coil currents (what the coils really carry)."""

from __future__ import annotations

import pytest
from emass.protocol.messages import (
    Arm,
    CoilState,
    ControlLaw,
    DeviceState,
    Fault,
    FaultCode,
    Hello,
    Param,
    RunScenario,
    ScenarioResult,
    ScenarioStatus,
    SetCoil,
    SetParam,
)
from emass.protocol.transport import open_transport
from emass.sim_backend.hostlink import HostLink

STEP_S = 0.0005
LOOPS_3 = 0.003 + 1e-9


def coils_off_after_silence(link: HostLink, limit_s: float) -> tuple[float, float]:
    """Stop heartbeats now; returns (silence start, instant the plant's coils are all off)."""
    dev = link.transport.device
    link.heartbeats = False
    t_silent = link.last_sent_s  # when the host wrote its last frame
    assert t_silent is not None
    clock = link.clock
    while clock.monotonic() - t_silent < limit_s:
        clock.sleep(STEP_S)
        if not dev.plant.coil_currents_a.any():
            return t_silent, clock.monotonic()
    raise AssertionError(f"coils still on {limit_s} s after the host fell silent")


@pytest.mark.parametrize("timeout_s", [0.5, 0.1])
def test_silence_de_energises_every_coil_within_the_watchdog_time(timeout_s: float) -> None:
    tr = open_transport("sim://?clock=virtual")
    link = HostLink(tr, heartbeat_period_s=min(0.1, timeout_s / 3))
    link.command(Hello())
    link.command(SetParam(param=Param.WATCHDOG_TIMEOUT_S, value=timeout_s))
    link.command(Arm())
    for coil in (3, 9, 20):
        link.command(SetCoil(coil=coil, current_ma=5000))
    link.pump(0.3)  # heartbeats keep it alive meanwhile
    assert tr.device.plant.coil_currents_a.any()
    t_silent, t_off = coils_off_after_silence(link, 2 * timeout_s)
    # Off within three 1 ms loop periods of the timeout, and not before it: the last frame is taken in at
    # the device's next loop, the expiry is seen at a loop (WATCHDOG_TIMEOUT_S is an f32, a hair above 0.1),
    # and the plant's coils follow the command at its next step.
    assert timeout_s <= t_off - t_silent <= timeout_s + LOOPS_3
    link.heartbeats = True
    faults = [f for f in link.pump(0.1) if isinstance(f.message, Fault)]
    assert faults and faults[0].message.code == FaultCode.WATCHDOG
    assert tr.device.state == DeviceState.FAULT


def test_silence_during_a_scenario_fails_it_and_de_energises() -> None:
    tr = open_transport("sim://?clock=virtual")
    link = HostLink(tr)
    link.command(Arm())
    mark = link.mark()
    # the improved law keeps two coils per magnet on until it settles (~0.67 s for motor II)
    link.command(RunScenario.predefined(2, law=ControlLaw.IMPROVED))
    link.pump(0.05)
    assert tr.device.plant.coil_currents_a.any()
    t_silent, t_off = coils_off_after_silence(link, 1.0)
    assert t_off - t_silent <= 0.5 + LOOPS_3
    link.heartbeats = True
    link.pump(0.3)
    statuses = link.messages(ScenarioStatus, since=mark)
    assert statuses[-1].result == ScenarioResult.FAULT


def test_heartbeats_keep_an_armed_device_alive() -> None:
    tr = open_transport("sim://?clock=virtual")
    link = HostLink(tr)
    link.command(Arm())
    link.command(SetCoil(coil=5, current_ma=1000, max_on_ms=4000))
    link.pump(3.0)
    assert tr.device.state == DeviceState.ARMED
    # the coil's switch is on (it carries the driver's full current: the set-point is what COIL_STATE says)
    assert tr.device.plant.coil_currents_a[5] > 0
    states = [m for m in link.messages(CoilState) if m.energised]
    assert states and states[-1].energised == 1 << 5 and states[-1].current_ma == (1000,)
