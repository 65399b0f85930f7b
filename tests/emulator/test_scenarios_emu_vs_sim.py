"""The four malfunction scenarios (paper Table 2) on the emulated firmware and on the simulated coil driver
give the same outcome within stated tolerances:

* both end SETTLED / OK;
* on both, the true magnet positions (from each backend's plant, not the device's estimate) are within
  ``TRUE_TOL_DEG`` of the Table 2 targets: SETTLE_TOL_DEG (0.573 deg, 2 mm of arc) on the estimate plus
  the estimate's own error, for which one gate pitch / 20 (0.5625 deg) is allowed;
* the two backends' final true positions differ by at most ``2 * TRUE_TOL_DEG``;
* their times to settle differ by at most a factor ``TIME_RATIO`` (different implementations of the same
  law: the firmware's integer arithmetic and 1 ms control tick against the simulator's floating point).

Slow (several seconds of AVR time each): ``make test-slow``. ``make test`` runs scenario 1 through the
conformance suite (test_conformance_emu.py).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from emass.protocol.messages import SCENARIOS, Arm, RunScenario, ScenarioResult, ScenarioState, ScenarioStatus
from emass.protocol.transport import open_transport
from emass.sim_backend.hostlink import HostLink
from test_conformance_emu import EMU_STEP_US, Device

TRUE_TOL_DEG = 0.573 + 0.5625
TIME_RATIO = 2.0


def _angle_err(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


def _run(url: str, plant_of: Callable[[Any], Any], scenario: int) -> tuple[ScenarioStatus, list[float]]:
    transport = open_transport(url)
    try:
        dev = Device(HostLink(transport), url.split(":")[0])
        dev.hello()
        dev.ack(Arm())
        mark = dev.link.mark()
        dev.ack(RunScenario.predefined(scenario, law=2))
        end = dev.scenario_end(8.0, since=mark)
        return end, [float(a) for a in plant_of(transport).angles_deg]
    finally:
        transport.close()


@pytest.mark.slow
@pytest.mark.parametrize("scenario", [1, 2, 3, 4])
def test_emulated_firmware_and_simulator_agree(firmware: tuple[Path, Path], scenario: int) -> None:
    elf, pinmap = firmware
    emu_url = f"emu://?elf={elf}&pinmap={pinmap}&clock=virtual&step_us={EMU_STEP_US}"
    sim_end, sim_true = _run("sim://?clock=virtual", lambda t: t.engine.device.plant, scenario)
    emu_end, emu_true = _run(emu_url, lambda t: t.cosim.plant, scenario)
    spec = SCENARIOS[scenario]
    targets = (spec.target1_deg, spec.target2_deg)
    for name, end, true in (("sim", sim_end, sim_true), ("emu", emu_end, emu_true)):
        assert (end.state, end.result) == (ScenarioState.SETTLED, ScenarioResult.OK), f"{name}: {end}"
        for magnet in (0, 1):
            assert _angle_err(true[magnet], targets[magnet]) <= TRUE_TOL_DEG, f"{name} magnet {magnet + 1}"
    for magnet in (0, 1):
        assert _angle_err(sim_true[magnet], emu_true[magnet]) <= 2 * TRUE_TOL_DEG
    ratio = max(sim_end.elapsed_us, emu_end.elapsed_us) / max(1, min(sim_end.elapsed_us, emu_end.elapsed_us))
    assert ratio <= TIME_RATIO, f"settle times {sim_end.elapsed_us} us (sim) vs {emu_end.elapsed_us} us (emu)"
