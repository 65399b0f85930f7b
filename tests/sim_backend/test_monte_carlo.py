"""Monte Carlo acceptance on sim:// (the firmware core on the host), through the bench session: the four
Table 2 scenarios x 50 seeds with the device's default law all settle (0 aborts, 0 faults); eq. 13 settles
motors I and III. The same matrix runs on emu:// in tests/emulator/test_monte_carlo_emu.py; both are the
figures of make bench-montecarlo."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bench_montecarlo import run_matrix, summarize  # noqa: E402


@pytest.mark.slow
def test_default_law_settles_every_scenario_over_50_seeds() -> None:
    runs = run_matrix("sim", "default", (1, 2, 3, 4), range(1, 51), progress=False)
    fig = summarize("sim", runs)
    assert fig["sim_failures"] == [] and fig["sim_settled"] == 200, fig


@pytest.mark.slow
def test_eq13_settles_motors_i_and_iii() -> None:
    runs = run_matrix("sim", "13", (1, 3), range(1, 11), progress=False)
    fig = summarize("sim", runs)
    assert fig["sim_failures"] == [], fig


def test_a_few_seeds_of_each_scenario_settle() -> None:
    """The same path in make test: the default law, scenarios I-IV, two seeds each."""
    runs = run_matrix("sim", "default", (1, 2, 3, 4), (1, 2), progress=False)
    assert [(o.scenario, o.seed, o.status, o.reason) for o in runs if o.status != "success"] == []
