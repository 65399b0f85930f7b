"""The lockstep Plant: gates, tilt, IMU, CoG (eqs. 1-2, 7), coil temperatures, determinism, fault paths."""

from __future__ import annotations

import math

import numpy as np
import pytest
from emass.protocol.errors import EmassError
from emass.sim_backend.physics.config import SCENARIOS, gate_deg, load_config
from emass.sim_backend.physics.forces import coil_heat_capacity_j_per_k
from emass.sim_backend.physics.geometry import cog_xy_m, radius_increase_m
from emass.sim_backend.physics.plant import Plant, PlantInputError
from kernel_laws import scenario_law
from sensor_oracle import gates_blocked

CFG = load_config()
HALF_ARC = 0.5 * math.degrees(0.030 / 0.2)  # 4.297 deg


def test_cog_equations_1_2() -> None:
    m, r, total = 0.04, 0.2, 2.58
    x, y = cog_xy_m(CFG, np.array([90.0, 270.0]))
    assert x == pytest.approx(0.0, abs=1e-15) and y == pytest.approx(0.0, abs=1e-15)
    a, b = math.radians(157.5), math.radians(202.5)
    x, y = cog_xy_m(CFG, np.array([157.5, 202.5]))
    assert x == pytest.approx((m * r * math.sin(a) + m * r * math.sin(b)) / total, abs=1e-15)
    assert y == pytest.approx((m * r * math.cos(a) + m * r * math.cos(b)) / total)
    assert y == pytest.approx(-0.00573, abs=1e-5)          # towards motor III (180 deg) when motor I fails
    # eq. 7: moving magnets run on a slightly larger radius; at rest r' = 0
    assert radius_increase_m(CFG, 0.0) == 0.0
    rp = radius_increase_m(CFG, 3.0)
    fc, fg = 0.04 * 9.0 / 0.2, 0.04 * 9.81
    assert rp == pytest.approx(0.001 * math.sin(math.atan(fc / fg)))
    _, y_moving = cog_xy_m(CFG, np.array([0.0, 0.0]), np.array([3.0, 3.0]))
    assert y_moving == pytest.approx(2 * m * (r + rp) / total)


def test_gate_blocking_geometry() -> None:
    g0 = gate_deg(0)
    assert gates_blocked(np.array([g0, 180.0]), CFG)[0]
    assert gates_blocked(np.array([g0 + HALF_ARC - 0.01, 180.0]), CFG)[0]
    assert not gates_blocked(np.array([g0 + HALF_ARC + 0.01, 180.0]), CFG)[0]
    # a magnet centred on a coil covers neither neighbouring gate (8.59 deg body, 11.25 deg pitch)
    assert not np.any(gates_blocked(np.array([90.0, 270.0]), CFG))
    # across 0/360: gate 31 at 354.375 deg
    assert gates_blocked(np.array([357.0, 180.0]), CFG)[31]


def _run_to_first_gate(plant: Plant) -> list:
    cur = np.zeros(32)
    cur[9] = 10.0  # pull magnet 1 from 90 deg towards coil index 9 (101.25 deg) through gate 8
    plant.set_coil_currents(cur)
    edges = []
    for _ in range(400):
        edges += plant.advance(0.0005)
    return edges


def test_gate_edges_at_the_geometric_crossing_plus_latency() -> None:
    cfg = CFG.replace(**{"sensors.gate_latency_s": 0.001, "sensors.gate_jitter_s": 0.0})
    plant = Plant(cfg, seed=3)
    edges = _run_to_first_gate(plant)
    first = [e for e in edges if e.gate == 8]
    assert first and first[0].blocked and first[0].magnet == 0
    e = first[0]
    assert e.t_s == pytest.approx(e.true_t_s + 0.001, abs=1e-12)
    # replay finely and find when the leading face reaches the beam (gate 8 at 95.625 deg)
    fine = Plant(cfg.replace(**{"simulation.dt_s": 1e-5}), seed=3)
    cur = np.zeros(32)
    cur[9] = 10.0
    fine.set_coil_currents(cur)
    t_cross = None
    while fine.time_s < 0.2:
        fine.advance(1e-5)
        if fine.angles_deg[0] >= gate_deg(8) - HALF_ARC:
            t_cross = fine.time_s
            break
    assert t_cross is not None and e.true_t_s == pytest.approx(t_cross, abs=2e-4)
    # the sensor view lags the truth by the latency
    assert plant.gate_blocked[8] == plant.gate_blocked_true[8]


def test_determinism_and_seeded_jitter() -> None:
    a = _run_to_first_gate(Plant(CFG, seed=1))
    b = _run_to_first_gate(Plant(CFG, seed=1))
    c = _run_to_first_gate(Plant(CFG, seed=2))
    assert a == b
    assert [e.true_t_s for e in a] == [e.true_t_s for e in c]
    assert [e.t_s for e in a] != [e.t_s for e in c]
    for e in a:
        assert abs(e.t_s - e.true_t_s - CFG.sensors.gate_latency_s) <= CFG.sensors.gate_jitter_s + 1e-12


def test_scenario_through_the_lockstep_api_and_tilt() -> None:
    cfg = CFG.replace(**{"sensors.imu_noise_deg": 0.2})
    plant = Plant(cfg, seed=5)
    law = scenario_law("improved", SCENARIOS[1], cfg)
    for _ in range(2500):   # 2.5 s at 1 kHz, as the simulated driver would
        plant.set_coil_currents(law.currents(plant.time_s, plant.angles_deg, plant.velocities_deg_s))
        plant.advance(0.001)
    np.testing.assert_allclose(plant.angles_deg, [157.5, 202.5], atol=0.5)
    x, y = plant.cog_m()
    assert y == pytest.approx(-0.0057, abs=2e-4)
    for _ in range(20):     # let the pendulum ring down (zeta = 0.05, omega0 = 8 rad/s)
        plant.advance(1.0)
    roll, pitch = plant.tilt_true_deg()
    _, y_h = cog_xy_m(cfg, plant.angles_deg, total_mass_kg=cfg.sensors.hanging_mass_kg)
    assert roll == pytest.approx(math.degrees(math.atan2(float(y_h), cfg.sensors.pivot_to_cog_m)), abs=0.02)
    assert abs(pitch) < 0.02
    samples = np.array([plant.tilt_deg() for _ in range(4000)])
    assert samples[:, 0].mean() == pytest.approx(roll + cfg.sensors.imu_bias_deg[0], abs=0.02)
    assert samples[:, 0].std() == pytest.approx(0.2, rel=0.1)


def test_coil_temperature_follows_i2r() -> None:
    plant = Plant(CFG, seed=0)
    cur = np.zeros(32)
    cur[0] = 10.0
    plant.set_coil_currents(cur)
    for _ in range(300):
        plant.advance(0.1)
    # reference: Euler integration of C dT/dt = i^2 R(T) - (T - Ta) / R_th
    cap = coil_heat_capacity_j_per_k(CFG.geometry)
    r0 = plant._model.coil_r_ohm
    t_ref, ta, rth = CFG.thermal.ambient_c, CFG.thermal.ambient_c, CFG.thermal.thermal_resistance_k_per_w
    for _ in range(30000):
        t_ref += 0.001 * (100.0 * r0 * (1 + 0.00393 * (t_ref - 25.0)) - (t_ref - ta) / rth) / cap
    temps = plant.coil_temperature_c
    assert temps[0] == pytest.approx(t_ref, rel=0.01)
    assert temps[0] > 60.0 and np.all(temps[1:] == ta)


def test_bad_input_de_energises_and_raises() -> None:
    plant = Plant(CFG)
    cur = np.zeros(32)
    cur[9] = 10.0
    plant.set_coil_currents(cur)
    plant.advance(0.01)
    assert plant.coil_currents_a[9] == 10.0
    with pytest.raises(PlantInputError, match="32 finite currents") as info:
        plant.set_coil_currents([1.0] * 31)
    assert isinstance(info.value, EmassError)
    plant.advance(0.001)
    assert np.all(plant.coil_currents_a == 0.0)
    plant.set_coil_currents(cur)
    with pytest.raises(PlantInputError, match="non-finite"):
        plant.set_coil_currents([float("nan")] * 32)
    plant.advance(0.001)
    assert np.all(plant.coil_currents_a == 0.0)
    with pytest.raises(PlantInputError, match="dt_s"):
        plant.advance(-1.0)


def test_driver_limits_are_applied() -> None:
    plant = Plant(CFG.replace(**{"drive.driver": "unidirectional"}))
    cur = np.full(32, -5.0)
    cur[3] = 50.0
    plant.set_coil_currents(cur)
    plant.advance(0.001)
    got = plant.coil_currents_a
    assert got[3] == 10.0 and np.all(np.delete(got, 3) == 0.0)
