"""The bench session on emu:// (the AVR firmware in simavr): what the host makes of the firmware's streams.

On the AVR a burst of coil changes outruns the 115200 baud link and the change-driven COIL_STATEs in it are
superseded (SPEC 3.2: counter gaps, no lost frame); the stream_gap interlock must not abort on them. Its
limit is lowered here below the bursts the firmware produces, so that the tests keep telling superseding
from loss whatever the burst sizes of the firmware build. A run that fails names the device's fault, and
the catalogue keeps the law the device reported running.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from emass.bench.catalogue import Catalogue
from emass.bench.interlocks import InterlockConfig
from emass.bench.session import Session, SessionConfig
from emass.protocol.messages import ControlLaw

GAP_LIMIT = 3  # stream_gap limit of these runs (default 10); change-driven COIL_STATEs came in bursts of 4..8

HINT = (
    "; eq. 13 overruns its coil set in scenarios II and IV: the improved law (--law improved, "
    "the device default) settles them"
)


def _session(firmware: tuple[Path, Path], seed: int, data_dir: Path, **params: float) -> Session:
    elf, pinmap = firmware
    url = f"emu://?elf={elf}&pinmap={pinmap}&clock=virtual&seed={seed}"
    cfg = SessionConfig(
        port=url,
        data_dir=data_dir,
        save_rrd=False,
        install_signal_handlers=False,
        params=dict(params),
        interlocks=InterlockConfig(max_stream_gap=GAP_LIMIT),
    )
    return Session(cfg)


def _run(firmware: tuple[Path, Path], scenario: int, law: int | None, seed: int, data_dir: Path,
         **params: float) -> tuple[object, dict]:
    with _session(firmware, seed, data_dir, **params) as s:
        r = s.wait_for_run(s.start_scenario(scenario, law), 30.0)
        return r, s.link_summary()


def test_superseded_coil_states_beyond_the_gap_limit_do_not_abort_a_firmware_run(
    firmware: tuple[Path, Path], tmp_path: Path
) -> None:
    r, link = _run(firmware, 1, ControlLaw.IMPROVED, 1, tmp_path)
    assert r.status == "success", r.reason
    coil = link["streams"]["COIL_STATE"]
    assert link["frames_lost"] == 0 and coil["lost"] == 0, link


@pytest.mark.slow
def test_improved_law_on_the_firmware_never_aborts_on_superseded_coil_states(
    firmware: tuple[Path, Path], tmp_path: Path
) -> None:
    """The four scenarios x three seeds (3 of 12 aborted with 'CoilState stream lost 15 messages')."""
    for seed in (1, 2, 3):
        for scenario in (1, 2, 3, 4):
            r, link = _run(firmware, scenario, ControlLaw.IMPROVED, seed, tmp_path)
            assert r.status == "success", (scenario, seed, r.reason)
            assert link["frames_lost"] == 0, (scenario, seed, link)
            coil = link["streams"]["COIL_STATE"]
            assert coil["lost"] == 0, (scenario, seed, link)


@pytest.mark.slow
def test_a_failed_firmware_run_names_its_fault_and_the_catalogue_the_law(
    firmware: tuple[Path, Path], tmp_path: Path
) -> None:
    # a tight duty limit: the firmware faults OVER_TEMPERATURE on the first coil eq. 13 holds on
    r, _ = _run(firmware, 2, ControlLaw.EQ13, 1, tmp_path, COIL_DUTY_LIMIT=0.01, DUTY_WINDOW_S=1.0)
    assert r.status == "fail" and r.law == 13
    assert r.reason.startswith("device fault OVER_TEMPERATURE on coil "), r.reason
    assert r.reason.endswith("; coils are off" + HINT), r.reason
    # eq. 13 overruns in IV until the device's scenario timeout
    r, _ = _run(firmware, 4, ControlLaw.EQ13, 1, tmp_path, SCENARIO_TIMEOUT_S=2.0)
    assert r.reason == "the scenario failed: TIMEOUT" + HINT, r.reason
    # the device's default law, as the device reported it
    r, _ = _run(firmware, 1, None, 1, tmp_path)
    assert r.status == "success" and r.law == ControlLaw.IMPROVED, r.reason
    row = Catalogue(tmp_path, readonly=True).get_run(r.run_id)
    assert row.law == ControlLaw.IMPROVED and row.start["scenario"]["law"] == "DEFAULT"
