"""The lockstep Plant's per-call shortcuts change nothing (Plant.advance speed).

Plant.advance skips the gate-edge search when no magnet's gate coverage changed, keeps the kernel's
arrays when unchanged and skips the thermal update of idle cold coils. These tests check the pieces those
shortcuts rest on against the plain computations, and the ideal source's current reading.
"""

from __future__ import annotations

import numpy as np
import pytest
from emass.sim_backend.physics.config import SCENARIOS, gate_deg, load_config
from emass.sim_backend.physics.plant import Plant
from emass.sim_backend.physics.sensors import gate_edges, gate_states, gates_blocked
from hypothesis import given, settings
from hypothesis import strategies as st
from kernel_laws import scenario_law

CFG = load_config()
HALF = 0.5 * CFG.geometry.magnet_arc_deg


def _blocked_from_states(states: np.ndarray) -> np.ndarray:
    out = np.zeros(CFG.geometry.n_coils, dtype=bool)
    out[states[states >= 0]] = True
    return out


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(0.0, 360.0, exclude_max=True), min_size=2, max_size=2),
       st.sampled_from([0.0, HALF, -HALF, np.nextafter(HALF, 0.0), np.nextafter(HALF, 1.0), 5.625, -5.625]),
       st.integers(0, 31))
def test_gate_states_give_gates_blocked(angles: list[float], offset: float, gate: int) -> None:
    # random angles and angles exactly at (and one ulp either side of) a beam's edges
    for a in (np.array(angles), np.array([(gate_deg(gate) + offset) % 360.0, angles[1]])):
        states = gate_states(a[None, :], CFG)[0]
        np.testing.assert_array_equal(_blocked_from_states(states), gates_blocked(a, CFG))


def test_edge_search_is_skipped_only_where_it_finds_nothing() -> None:
    """Along a real scenario path (2 s of eq. 13 on sub-steps), every interval whose coverage states
    agree has no edge by the full search, and every edge lies in an interval where they differ."""
    plant = Plant(CFG, seed=0)
    law = scenario_law("eq13", SCENARIOS[1], CFG)
    path = [plant.angles_deg.copy()]
    times = [plant.time_s]
    for _ in range(4000):
        plant.set_coil_currents(law.currents(plant.time_s, plant.angles_deg, plant.velocities_deg_s))
        plant.advance(0.0005)
        path.append(plant.angles_deg.copy())
        times.append(plant.time_s)
    angles = np.array(path)
    states = gate_states(angles, CFG)
    quiet = skipped = 0
    for k in range(len(angles) - 1):
        edges = gate_edges(times[k], angles[k], np.array([times[k + 1]]), angles[k + 1:k + 2], CFG)
        if (states[k] == states[k + 1]).all():
            assert edges == []
            quiet += 1
        else:
            skipped += 1
            assert edges
    assert quiet > 0 and skipped > 50  # eq. 13 hunts: many edges


def test_ideal_source_reads_the_command_at_once_and_rl_lags() -> None:
    plant = Plant(CFG, seed=0)
    cur = np.zeros(32)
    cur[9] = 12.0  # beyond i_max: clipped as the hardware would
    plant.set_coil_currents(cur)
    assert plant.coil_currents_a[9] == CFG.drive.max_current_a
    plant.advance(0.001)
    assert plant.coil_currents_a[9] == CFG.drive.max_current_a  # and the kernel carried the same
    plant.de_energise()
    assert not plant.coil_currents_a.any()
    rl = Plant(CFG.replace(**{"drive.electrical": "rl"}), seed=0)
    rl.set_coil_currents(cur)
    assert rl.coil_currents_a[9] == 0.0  # an inductance: nothing flows before time passes
    rl.advance(0.001)
    assert 0.0 < rl.coil_currents_a[9] < CFG.drive.max_current_a


def test_idle_cold_coils_stay_exactly_at_ambient_and_warm_coils_cool() -> None:
    plant = Plant(CFG, seed=0)
    for _ in range(50):
        plant.advance(0.01)
    assert np.all(plant.coil_temperature_c == CFG.thermal.ambient_c)
    cur = np.zeros(32)
    cur[3] = 10.0
    plant.set_coil_currents(cur)
    plant.advance(1.0)
    warm = plant.coil_temperature_c[3]
    assert warm > CFG.thermal.ambient_c
    plant.de_energise()
    plant.advance(1.0)
    assert CFG.thermal.ambient_c < plant.coil_temperature_c[3] < warm


def _drive(plant: Plant, steps: int, step_s: float, read_tilt_every: int) -> list[tuple[float, float]]:
    law = scenario_law("improved", SCENARIOS[2], CFG)
    tilts = []
    for k in range(steps):
        plant.set_coil_currents(law.currents(plant.time_s, plant.angles_deg, plant.velocities_deg_s))
        plant.advance(step_s)
        if k % read_tilt_every == 0:
            tilts.append(plant.tilt_true_deg())
    return tilts


def test_lazy_tilt_and_scalar_thermal_update_give_the_same_numbers(monkeypatch: pytest.MonkeyPatch) -> None:
    """The tilt read after every call or only now and then, the thermal update on scalars (energised and
    warm coils) or on the whole array: bit-identical."""
    from emass.sim_backend.physics import plant as plant_module

    # the scalar form for any number of warm coils (by default it serves up to SCALAR_THERMAL_COILS)
    monkeypatch.setattr(plant_module, "SCALAR_THERMAL_COILS", 32)
    eager = Plant(CFG, seed=4)
    eager_tilts = _drive(eager, 1500, 0.001, 1)
    lazy = Plant(CFG, seed=4)
    lazy_tilts = _drive(lazy, 1500, 0.001, 50)
    assert lazy_tilts == eager_tilts[::50]
    assert eager.tilt_true_deg() == lazy.tilt_true_deg()
    array_form = Plant(CFG, seed=4)
    array_form._ideal_source = False  # the RL coil's path: whole-array thermal update (kernel unaffected)
    _drive(array_form, 1500, 0.001, 50)
    np.testing.assert_array_equal(array_form.coil_temperature_c, lazy.coil_temperature_c)
    assert np.sum(lazy.coil_temperature_c > CFG.thermal.ambient_c) > 6  # the scalar form on many coils
    np.testing.assert_array_equal(array_form.angles_deg, lazy.angles_deg)
