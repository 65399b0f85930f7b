"""The conformance suite (tests/conformance/) against the real firmware binary in the emulator.

The suite's own backend list takes extra URLs from ``EMASS_CONFORMANCE_URLS``; this module runs the same test
functions with an ``emu://`` device without needing that variable, so ``make test`` always includes the
emulated firmware. Lockstep steps of 200 us: gate edges reach the pins at their exact cycles whatever the
step, and the coils act at most 200 us late (below a coil's L/R time constant).
Malfunction scenarios: motor I here, motors II-IV behind ``-m slow``.
"""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from emass.protocol.messages import Disarm, Estop
from emass.protocol.transport import open_transport
from emass.sim_backend.hostlink import HostLink

_SUITE_DIR = Path(__file__).resolve().parents[1] / "conformance"
sys.path.insert(0, str(_SUITE_DIR))
from conformance_helper import Device  # noqa: E402

_spec = importlib.util.spec_from_file_location("emu_conformance_suite", _SUITE_DIR / "test_conformance.py")
assert _spec and _spec.loader
suite = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(suite)

EMU_STEP_US = 200


@pytest.fixture
def device(firmware: tuple[Path, Path]) -> Iterator[Device]:
    """A freshly reset emulated board running the firmware, on the AVR's clock, with the physics."""
    elf, pinmap = firmware
    transport = open_transport(f"emu://?elf={elf}&pinmap={pinmap}&clock=virtual&step_us={EMU_STEP_US}")
    link = HostLink(transport)
    try:
        yield Device(link, "emu")
    finally:
        try:
            link.send(Estop())
            link.send(Disarm())
        finally:
            transport.close()


# every test of the suite, under its own name, except the scenarios (re-parametrized below)
for _name in dir(suite):
    if _name.startswith("test_") and _name != "test_malfunction_scenario_reaches_table2_targets":
        globals()[_name] = getattr(suite, _name)


@pytest.mark.parametrize(
    "scenario", [1, pytest.param(2, marks=pytest.mark.slow), pytest.param(3, marks=pytest.mark.slow),
                 pytest.param(4, marks=pytest.mark.slow)],
)  # fmt: skip
def test_malfunction_scenario_reaches_table2_targets(device: Device, scenario: int) -> None:
    suite.test_malfunction_scenario_reaches_table2_targets(device, scenario)
