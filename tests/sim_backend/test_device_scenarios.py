"""The four malfunction scenarios through the protocol against the simulated driver, compared with a direct
physics run of the same law.

Stated tolerances:

* ideal sensing (RUN_SCENARIO flag bit0, the controller sees the true positions): the device's settle
  time (``elapsed`` of the SETTLED status minus SETTLE_TIME_S, the instant the magnets entered the band for
  good) is within 0.05 s of the physics run's settle time, and the final true angles within 0.3 deg;
* gate sensing (the device's own estimate): settled, the true final angles within 1.0 deg of Table 2 and the
  settle time within 0.15 s of the same firmware's ideal-sensing run (what sensing by gates costs: measured
  +0.03 to +0.11 s on the default seed, the most for motor III, where the one-way switches push magnet 2).

The difference with the physics run comes from the device's 1 ms control loop (the physics kernel evaluates
the law every 0.1 ms step); with the gates from the estimate's error of a fraction of a degree.
"""

from __future__ import annotations

import functools

import pytest
from emass.protocol.messages import (
    SCENARIOS,
    Arm,
    ControlLaw,
    Fault,
    FaultCode,
    Hello,
    Param,
    RunFlags,
    RunScenario,
    ScenarioResult,
    ScenarioState,
    ScenarioStatus,
    SetEstimate,
    SetParam,
)
from emass.protocol.transport import open_transport
from emass.sim_backend.hostlink import HostLink
from emass.sim_backend.physics import config as pconfig
from emass.sim_backend.physics.config import wrap_deg
from emass.sim_backend.physics.dynamics import LawSpec, Model


@functools.cache
def physics_run(scenario: int) -> tuple[float, tuple[float, float]]:
    """Settle time and final angles of the improved law in the physics model alone (from park)."""
    cfg = pconfig.load_config(None)
    spec = pconfig.SCENARIOS[scenario]
    res = Model(cfg).simulate(LawSpec("improved", spec.coils, spec.targets_deg), 3.0)
    settle = res.settle_s()
    assert settle is not None
    return settle, res.final_deg


def run_scenario(scenario: int, flags: int = 0,
                 url: str = "sim://?clock=virtual") -> tuple[ScenarioStatus, object]:
    tr = open_transport(url)
    link = HostLink(tr)
    link.command(Hello())
    link.command(Arm())
    mark = link.mark()
    ack = link.command(RunScenario.predefined(scenario, law=ControlLaw.IMPROVED, flags=flags))
    assert ack.TYPE.name == "ACK"
    end = link.wait_for(lambda m: isinstance(m, ScenarioStatus) and m.state != ScenarioState.RUNNING, 6.0,
                        since=mark)
    assert end is not None
    return end, tr  # type: ignore[return-value]


@pytest.mark.parametrize("scenario", [1, 2, 3, 4])
def test_ideal_sensing_matches_the_physics_run(scenario: int) -> None:
    end, tr = run_scenario(scenario, flags=RunFlags.IDEAL_SENSING)
    assert end.state == ScenarioState.SETTLED and end.result == ScenarioResult.OK
    settle_s, final = physics_run(scenario)
    device_settle_s = end.elapsed_us / 1e6 - 0.3  # SETTLE_TIME_S default
    assert abs(device_settle_s - settle_s) <= 0.05, (device_settle_s, settle_s)
    true = tr.device.plant.angles_deg  # type: ignore[attr-defined]
    for i in range(2):
        assert abs(wrap_deg(true[i] - final[i])) <= 0.3


@pytest.mark.parametrize("scenario", [1, 2, 3, 4])
def test_gate_sensing_reaches_table2_targets(scenario: int) -> None:
    end, tr = run_scenario(scenario)
    assert end.state == ScenarioState.SETTLED and end.result == ScenarioResult.OK
    spec = SCENARIOS[scenario]
    true = tr.device.plant.angles_deg  # type: ignore[attr-defined]
    assert abs(wrap_deg(true[0] - spec.target1_deg)) <= 1.0
    assert abs(wrap_deg(true[1] - spec.target2_deg)) <= 1.0
    ideal, _ = run_scenario(scenario, flags=RunFlags.IDEAL_SENSING)
    assert ideal.result == ScenarioResult.OK
    assert 0.0 <= (end.elapsed_us - ideal.elapsed_us) / 1e6 <= 0.15, (end.elapsed_us, ideal.elapsed_us)
    # the firmware's estimate is valid for both magnets and neither is lost (MAGNET_STATE.flags)
    assert tr.device.status().estimate_flags == 0b0011  # type: ignore[attr-defined]


def assert_de_energised(tr: object, link: HostLink) -> None:
    """When the FAULT frame arrives the device has already commanded every coil off; the plant's coils
    carry no current from its next step on (the ideal current source follows the command at once)."""
    assert not any(tr.device.coil_currents_a)  # type: ignore[attr-defined]
    link.pump(0.002)
    assert not tr.device.plant.coil_currents_a.any()  # type: ignore[attr-defined]


def test_results_are_seeded_and_machine_independent() -> None:
    a, _ = run_scenario(2, url="sim://?clock=virtual&seed=5")
    b, _ = run_scenario(2, url="sim://?clock=virtual&seed=5")
    assert a == b


def test_wrong_estimate_is_detected_as_magnet_lost() -> None:
    tr = open_transport("sim://?clock=virtual")
    link = HostLink(tr)
    # tell the device magnet 1 is one coil short of where it is (78.75 instead of 90 deg): the coils it
    # drives still move the magnet, whose gate edges then contradict the estimate
    link.command(SetEstimate(angle1_cdeg=7875, angle2_cdeg=27000))
    link.command(Arm())
    mark = link.mark()
    link.command(RunScenario.predefined(1, law=ControlLaw.IMPROVED))
    end = link.wait_for(lambda m: isinstance(m, ScenarioStatus) and m.state != ScenarioState.RUNNING, 3.0,
                        since=mark)
    assert end is not None and end.state == ScenarioState.FAILED
    assert end.result == ScenarioResult.MAGNET_LOST
    faults = link.messages(Fault, since=mark)
    assert faults and faults[0].code == FaultCode.MAGNET_LOST
    assert_de_energised(tr, link)


def test_duty_limit_faults_and_de_energises() -> None:
    tr = open_transport("sim://?clock=virtual")
    link = HostLink(tr)
    link.command(SetParam(param=Param.DUTY_WINDOW_S, value=1.0))
    link.command(SetParam(param=Param.COIL_DUTY_LIMIT, value=0.02))
    link.command(Arm())
    mark = link.mark()
    link.command(RunScenario.predefined(2, law=ControlLaw.EQ13))
    fault = link.wait_for(lambda m: isinstance(m, Fault) and m.code != FaultCode.RESET, 2.0, since=mark)
    assert fault is not None and fault.code == FaultCode.OVER_TEMPERATURE
    assert_de_energised(tr, link)
    end = link.wait_for(lambda m: isinstance(m, ScenarioStatus) and m.state != ScenarioState.RUNNING, 0.5,
                        since=mark)
    assert end is not None and end.state == ScenarioState.FAILED and end.result == ScenarioResult.FAULT


def test_a_flood_of_bad_commands_is_reported_and_switches_the_coils_off() -> None:
    from emass.protocol.messages import DeviceState, SetCoil

    tr = open_transport("sim://?clock=virtual")
    link = HostLink(tr)
    link.command(Arm())
    link.command(SetCoil(coil=2, current_ma=2000))
    mark = link.mark()
    for _ in range(10):
        link.command(SetCoil.unchecked(coil=40, current_ma=0, max_on_ms=0))  # NACK OUT_OF_RANGE
    fault = link.wait_for(lambda m: isinstance(m, Fault) and m.code == FaultCode.BAD_COMMAND, 0.5, since=mark)
    assert fault is not None and fault.detail == 6  # the last error: OUT_OF_RANGE
    assert_de_energised(tr, link)
    assert tr.device.state == DeviceState.ARMED and tr.device.faults == 0  # informational: not latched


def test_unidirectional_driver_scenario() -> None:
    """The prototype's switches (no H-bridge): a coil only ever carries a positive current."""
    from emass.protocol.messages import CoilState

    tr = open_transport("sim://?clock=virtual&bidirectional=0")
    link = HostLink(tr)
    link.command(Arm())
    mark = link.mark()
    link.command(RunScenario.predefined(2, law=ControlLaw.IMPROVED))
    end = link.wait_for(lambda m: isinstance(m, ScenarioStatus) and m.state != ScenarioState.RUNNING, 6.0,
                        since=mark)
    assert tr.device.plant.config.drive.driver == "unidirectional"
    # the improved law copes with one-way switches (a coil pulls magnet 1 and pushes magnet 2)
    assert end is not None and end.result == ScenarioResult.OK
    states = link.messages(CoilState, since=mark)
    assert any(s.energised for s in states)
    assert all(c > 0 for s in states for c in s.current_ma)
