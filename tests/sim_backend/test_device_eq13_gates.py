"""The paper's eq. 13 on the firmware's gate estimates through the protocol, over seeds.

Eq. 13 hunts around its target coil: a magnet oscillating at the edge of a beam toggles that gate, and two
magnets bounce off each other's repulsion inside beams. The firmware's estimator must tell passes from
reversals there and revise a wrong guess instead of declaring the magnet lost.

Acceptance: scenarios I and III settle for 10 of 10 seeds; II and IV (where eq. 13 as printed overruns, a
physics finding) end without a false MAGNET_LOST, the estimate in the slot where the magnets really are.
"""

from __future__ import annotations

import pytest
from emass.protocol.messages import (
    Arm,
    ControlLaw,
    Fault,
    FaultCode,
    Hello,
    RunFlags,
    RunScenario,
    ScenarioResult,
    ScenarioState,
    ScenarioStatus,
    SetEstimate,
)
from emass.protocol.transport import open_transport
from emass.sim_backend.hostlink import HostLink
from emass.sim_backend.physics.config import wrap_deg


def run_eq13(scenario: int, seed: int, timeout_s: float = 8.0,
             flags: int = 0) -> tuple[ScenarioStatus, object, HostLink, int]:
    tr = open_transport(f"sim://?clock=virtual&seed={seed}")
    link = HostLink(tr)
    link.command(Hello())
    link.command(Arm())
    mark = link.mark()
    ack = link.command(RunScenario.predefined(scenario, law=ControlLaw.EQ13, flags=flags))
    assert ack.TYPE.name == "ACK"
    end = link.wait_for(lambda m: isinstance(m, ScenarioStatus) and m.state != ScenarioState.RUNNING,
                        timeout_s, since=mark)
    assert end is not None, "the scenario did not end"
    return end, tr, link, mark  # type: ignore[return-value]


def estimate_error_deg(tr: object) -> float:
    dev = tr.device  # type: ignore[attr-defined]
    true = dev.plant.angles_deg
    est = dev.estimates_deg
    return max(abs(wrap_deg(est[i] - true[i])) for i in range(2))


@pytest.mark.parametrize("scenario", [1, 3])
def test_eq13_settles_on_gate_estimates_for_every_seed(scenario: int) -> None:
    from emass.protocol.messages import SCENARIOS

    spec = SCENARIOS[scenario]
    for seed in range(10):
        end, tr, _, _ = run_eq13(scenario, seed)
        assert (end.state, end.result) == (ScenarioState.SETTLED, ScenarioResult.OK), (seed, end)
        true = tr.device.plant.angles_deg  # type: ignore[attr-defined]
        assert abs(wrap_deg(true[0] - spec.target1_deg)) <= 1.5, (seed, true)
        assert abs(wrap_deg(true[1] - spec.target2_deg)) <= 1.5, (seed, true)
        assert estimate_error_deg(tr) < 1.5, seed
        assert tr.device.status().estimate_flags == 0b0011  # type: ignore[attr-defined]


@pytest.mark.parametrize("scenario", [2, 4])
def test_eq13_overrun_ends_cleanly_without_a_false_magnet_lost(scenario: int) -> None:
    for seed in (0, 3):
        # (the firmware gives a scenario SCENARIO_TIMEOUT_S = 10 s)
        end, tr, link, mark = run_eq13(scenario, seed, timeout_s=12.0)
        assert end.state in (ScenarioState.SETTLED, ScenarioState.FAILED), end
        assert end.result != ScenarioResult.MAGNET_LOST, (seed, end)
        faults = [f.code for f in link.messages(Fault, since=mark)]
        assert FaultCode.MAGNET_LOST not in faults
        if end.result == ScenarioResult.FAULT:
            # eq. 13 keeps the coil ahead of the stalled magnet on until its on-time or duty limit
            assert faults and faults[0] in (FaultCode.COIL_ON_TIME, FaultCode.OVER_TEMPERATURE), faults
            assert not any(tr.device.coil_currents_a)  # type: ignore[attr-defined]
        # the estimate is where the magnets really are: in the right slot (within half a coil pitch) after
        # the magnet overran through many beams
        assert estimate_error_deg(tr) < 5.625, seed
        if seed == 0:
            # and the run ends as it does on the true positions (the overrun is eq. 13's, not the gates')
            ideal, tr_ideal, link_ideal, mark_ideal = run_eq13(scenario, seed, timeout_s=12.0,
                                                               flags=RunFlags.IDEAL_SENSING)
            assert (ideal.state, ideal.result) == (end.state, end.result)
            ideal_faults = [f.code for f in link_ideal.messages(Fault, since=mark_ideal)]
            assert ideal_faults[:1] == faults[:1]
            # (where the magnets end after ten seconds of eq. 13 hunting past its coil set is chaotic: the
            # positions of the two runs are not compared)


def test_a_magnet_two_coils_off_is_still_lost_under_eq13() -> None:
    # the revisable pass/reversal guess explains one slot on the other side of a cleared gate, never more:
    # an estimate two coils short (67.5 instead of 90 deg) is contradicted by the first gate magnet 1 blocks
    tr = open_transport("sim://?clock=virtual")
    link = HostLink(tr)
    link.command(SetEstimate(angle1_cdeg=6750, angle2_cdeg=27000))
    link.command(Arm())
    mark = link.mark()
    link.command(RunScenario.predefined(1, law=ControlLaw.EQ13))
    end = link.wait_for(lambda m: isinstance(m, ScenarioStatus) and m.state != ScenarioState.RUNNING, 3.0,
                        since=mark)
    assert end is not None and end.state == ScenarioState.FAILED
    assert end.result == ScenarioResult.MAGNET_LOST
    faults = link.messages(Fault, since=mark)
    assert faults and faults[0].code == FaultCode.MAGNET_LOST and faults[0].detail == 0
    assert not any(tr.device.coil_currents_a)  # type: ignore[attr-defined]
