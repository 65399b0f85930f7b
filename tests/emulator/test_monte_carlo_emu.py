"""Monte Carlo acceptance on emu:// (the AVR binary in simavr), through the bench session: the four Table 2
scenarios x 10 seeds with the device's default law all settle (0 aborts, 0 faults); eq. 13 settles motors I
and III (tests/sim_backend/test_monte_carlo.py runs the same matrix on sim://)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bench_montecarlo import run_matrix, summarize  # noqa: E402


@pytest.mark.slow
def test_default_law_settles_every_scenario_over_10_seeds(firmware: tuple[Path, Path]) -> None:
    elf, _ = firmware
    runs = run_matrix("emu", "default", (1, 2, 3, 4), range(1, 11), progress=False, elf=elf)
    fig = summarize("emu", runs)
    assert fig["emu_failures"] == [] and fig["emu_settled"] == 40, fig


@pytest.mark.slow
def test_eq13_settles_motors_i_and_iii_on_the_firmware(firmware: tuple[Path, Path]) -> None:
    elf, _ = firmware
    runs = run_matrix("emu", "13", (1, 3), range(1, 4), progress=False, elf=elf)
    fig = summarize("emu", runs)
    assert fig["emu_failures"] == [], fig
