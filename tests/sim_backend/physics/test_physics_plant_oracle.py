"""The C plant (physics/plant.c) against an independent numpy oracle of its sensor models
(sensor_oracle.py): gate edges, tilt pendulum and coil temperatures along a real scenario path."""

from __future__ import annotations

import math

import numpy as np
from emass.sim_backend.physics.config import SCENARIOS, gate_deg, load_config
from emass.sim_backend.physics.forces import coil_heat_capacity_j_per_k
from emass.sim_backend.physics.plant import Plant
from hypothesis import given, settings
from hypothesis import strategies as st
from kernel_laws import scenario_law
from sensor_oracle import TiltPendulum, gate_edges, gate_states, gates_blocked

CFG = load_config()
HALF = 0.5 * CFG.geometry.magnet_arc_deg
H = CFG.simulation.dt_s


def _blocked_from_states(states: np.ndarray) -> np.ndarray:
    out = np.zeros(CFG.geometry.n_coils, dtype=bool)
    out[states[states >= 0]] = True
    return out


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(0.0, 360.0, exclude_max=True), min_size=2, max_size=2),
       st.sampled_from([0.0, HALF, -HALF, np.nextafter(HALF, 0.0), np.nextafter(HALF, 1.0), 5.625, -5.625]),
       st.integers(0, 31))
def test_gate_states_give_gates_blocked(angles: list[float], offset: float, gate: int) -> None:
    # the oracle's two forms agree (the plant uses the nearest-gate form)
    for a in (np.array(angles), np.array([(gate_deg(gate) + offset) % 360.0, angles[1]])):
        states = gate_states(a[None, :], CFG)[0]
        np.testing.assert_array_equal(_blocked_from_states(states), gates_blocked(a, CFG))


def _path(law_name: str, scenario: int, steps: int, seed: int = 0):
    """One kernel sub-step per call, so that every sub-step of the plant is visible to the oracle."""
    cfg = CFG.replace(**{"sensors.gate_jitter_s": 0.0})
    plant = Plant(cfg, seed=seed)
    law = scenario_law(law_name, SCENARIOS[scenario], cfg)
    times, angles, edges, tilts, temps, currents = [plant.time_s], [plant.angles_deg], [], [], [], []
    for _ in range(steps):
        cur = law.currents(plant.time_s, plant.angles_deg, plant.velocities_deg_s)
        plant.set_coil_currents(cur)
        currents.append(plant.coil_currents_a)
        edges += plant.advance(H)
        times.append(plant.time_s)
        angles.append(plant.angles_deg)
        tilts.append(plant.tilt_true_deg())
        temps.append(plant.coil_temperature_c)
    return cfg, plant, np.array(times), np.array(angles), edges, np.array(tilts), np.array(temps), currents


def test_gate_edges_match_the_oracle_along_a_scenario() -> None:
    cfg, plant, t, a, edges, *_ = _path("eq13", 1, 6000)
    expect = gate_edges(t[0], a[0], t[1:], a[1:], cfg)
    lat = cfg.sensors.gate_latency_s
    due = [e for e in expect if e[0] + lat <= t[-1]]
    assert len(due) > 50  # eq. 13 hunts: many edges
    assert [(g, b, m) for _, g, b, m in due] == [(e.gate, e.blocked, e.magnet) for e in edges]
    np.testing.assert_allclose([e.true_t_s for e in edges], [x[0] for x in due], rtol=0, atol=1e-12)
    np.testing.assert_allclose([e.t_s for e in edges], [x[0] + lat for x in due], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(plant.gate_blocked_true, gates_blocked(a[-1], cfg))


def test_tilt_matches_the_pendulum_oracle() -> None:
    cfg, plant, t, a, _, tilts, *_ = _path("improved", 2, 4000)
    pend = TiltPendulum(cfg)
    mr = cfg.masses.magnet_mass_kg * cfg.geometry.radius_m / cfg.sensors.hanging_mass_kg
    rad = np.radians(a)
    offs = np.stack([mr * np.cos(rad).sum(1), mr * np.sin(rad).sum(1)], axis=1)
    pend.theta = np.arctan2(offs[0], pend.l_m)
    out = []
    for k in range(1, len(a)):
        pend.advance(offs[k:k + 1], H)
        out.append(np.degrees(pend.theta.copy()))
    np.testing.assert_allclose(tilts, np.array(out), rtol=0, atol=1e-9)
    assert np.abs(tilts).max() > 0.5  # the shift tilts the prototype


def test_coil_temperatures_follow_the_exact_exponential() -> None:
    cfg, _, _, _, _, _, temps, currents = _path("improved", 1, 3000)
    th, g, d = cfg.thermal, cfg.geometry, cfg.drive
    tau = th.thermal_resistance_k_per_w * coil_heat_capacity_j_per_k(g)
    from emass.sim_backend.physics.dynamics import Model
    r0 = Model(cfg).coil_r_ohm
    temp = np.full(g.n_coils, th.ambient_c)
    for k, cur in enumerate(currents):
        res = r0 * (1.0 + d.copper_temp_coeff_per_k * (temp - 25.0))
        t_ss = th.ambient_c + cur ** 2 * res * th.thermal_resistance_k_per_w
        temp = t_ss + (temp - t_ss) * math.exp(-H / tau)
        np.testing.assert_allclose(temps[k], temp, rtol=0, atol=1e-9)
    assert temps[-1].max() > th.ambient_c + 0.1


def test_one_call_equals_its_sub_steps() -> None:
    """advance(1 ms) runs the same sub-steps as five advance(0.2 ms): the same path, edges and tilt."""
    law = scenario_law("improved", SCENARIOS[3], CFG)
    big, small = Plant(CFG, seed=3), Plant(CFG, seed=3)
    eb, es = [], []
    for _ in range(1500):
        cur = law.currents(big.time_s, big.angles_deg, big.velocities_deg_s)
        big.set_coil_currents(cur)
        small.set_coil_currents(cur)
        eb += big.advance(5 * H)
        for _ in range(5):
            es += small.advance(H)
        np.testing.assert_allclose(big.angles_deg, small.angles_deg, rtol=0, atol=1e-9)
    assert [(e.gate, e.blocked) for e in eb] == [(e.gate, e.blocked) for e in es] and len(eb) > 20
    np.testing.assert_allclose(big.tilt_true_deg(), small.tilt_true_deg(), rtol=0, atol=1e-9)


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
