"""Backend "physics": rows from the kernel's batch agree with Model.simulate / simulate_batch."""

from __future__ import annotations

import math

import numpy as np
from emass.sim_backend.physics.config import SCENARIOS, load_config
from emass.sim_backend.physics.dynamics import ImprovedParams, LawSpec, Model
from emass.sim_backend.physics.forces import coil_heat_capacity_j_per_k, coil_resistance_ohm
from emass.sweep.physics import run_points
from emass.sweep.spec import parse_spec, points
from sweep_helpers import small_spec


def test_rows_match_the_batch_of_the_model() -> None:
    spec = parse_spec(small_spec())
    pts = points(spec, list(range(0, 240, 7)))
    rows = run_points(spec, pts)
    assert [r["point_id"] for r in rows] == [p.point_id for p in pts]
    model = Model(load_config())
    for sc in (1, 3):
        mine = [(p, r) for p, r in zip(pts, rows, strict=True) if p.scenario == sc]
        law = LawSpec("improved", SCENARIOS[sc].coils, SCENARIOS[sc].targets_deg)
        ref = model.simulate_batch(law, 2.0, [{"mu": p.params["mechanics.friction_coefficient"],
                                               "force_scale": p.params["mechanics.force_scale"]}
                                              for p, _ in mine])
        for (_p, r), res in zip(mine, ref, strict=True):
            assert (r["final_deg_1"], r["final_deg_2"]) == res.final_deg
            assert r["settle_time_s"] == res.settle_s()
            assert r["status"] == ("settled" if res.settle_s() is not None else "not_settled")
            assert math.isclose(r["overshoot_deg"], math.degrees(max(res.max_overshoot_m) / 0.2))
            assert r["contacts"] == res.contacts


def test_model_level_and_law_parameters() -> None:
    raw = small_spec(scenarios=[2], grid={"geometry": {"coil_turns": [30, 60]},
                                          "law": {"brake_decel_m_s2": [6.0, 12.0]}}, random={})
    spec = parse_spec(raw)
    rows = run_points(spec, points(spec))
    assert len(rows) == 4
    sc = SCENARIOS[2]
    for r in rows:
        cfg = load_config().replace(**{"geometry.coil_turns": r["geometry.coil_turns"]})
        law = LawSpec("improved", sc.coils, sc.targets_deg,
                      improved=ImprovedParams(brake_decel_m_s2=r["law.brake_decel_m_s2"]))
        ref = Model(cfg).simulate(law, 2.0)
        assert (r["final_deg_1"], r["final_deg_2"]) == ref.final_deg
        x = 0.04 * 0.2 * (math.sin(math.radians(ref.final_deg[0])) + math.sin(math.radians(ref.final_deg[1])))
        assert math.isclose(r["cog_x_m"], x / cfg.total_mass_kg, abs_tol=1e-15)
    assert len({(r["final_deg_1"], r["final_deg_2"]) for r in rows}) > 1


def test_invalid_combination_is_a_row() -> None:
    # each value valid alone, together the magnet does not fit the tube
    raw = small_spec(scenarios=[1], random={}, grid={"geometry": {"magnet_diameter_m": [0.015, 0.0169],
                                                                  "tube_inner_diameter_m": [0.017, 0.016]}})
    spec = parse_spec(raw)
    rows = run_points(spec, points(spec))
    assert [r["status"] == "invalid" for r in rows] == [False, False, False, True]
    assert "tube_inner_diameter_m" in rows[3]["error"] and rows[3]["mechanism_mass_kg"] == 0.58


def test_electrical_metrics_from_the_recorded_run() -> None:
    raw = small_spec(scenarios=[1], random={}, grid={}, physics={"electrical": True})
    spec = parse_spec(raw)
    (row,) = run_points(spec, points(spec))
    cfg = load_config()
    sc = SCENARIOS[1]
    law = LawSpec("improved", sc.coils, sc.targets_deg)
    ref = Model(cfg).simulate(law, 2.0, record_dt_s=cfg.simulation.dt_s)
    cur = ref.record["currents_a"]
    r_ohm = coil_resistance_ohm(cfg.geometry, cfg.drive.copper_resistivity_ohm_m)
    assert row["final_deg_1"] == ref.final_deg[0]
    assert row["peak_current_a"] == np.abs(cur).max() > 0
    energy = (cur**2).sum() * r_ohm * cfg.simulation.dt_s
    assert math.isclose(row["energy_j"], energy, rel_tol=1e-12)
    # the run is short against the thermal time constant: close to the adiabatic rise of the hottest coil
    cap = coil_heat_capacity_j_per_k(cfg.geometry)
    adiabatic = (cur**2).sum(axis=0).max() * r_ohm * cfg.simulation.dt_s / cap
    rise = row["peak_coil_temp_c"] - cfg.thermal.ambient_c
    assert 0.9 * adiabatic < rise <= adiabatic


def test_coil_temperature_is_the_exact_first_order_response() -> None:
    from emass.sweep.physics import electrical_figures

    cfg = load_config()
    rng = np.random.default_rng(1)
    cur = np.zeros((3000, 32))
    for k in range(0, 3000, 300):  # held currents, some coils on, some off
        cur[k:k + 300, rng.integers(0, 32, 3)] = rng.uniform(-10, 10, 3)
    r_ohm, dt = 0.3, 1e-3
    for rth in (20.0, 0.01):  # minutes of time constant (closed form), and shorter than the run (loop)
        c = cfg.replace(**{"thermal.thermal_resistance_k_per_w": rth})
        tau = rth * coil_heat_capacity_j_per_k(c.geometry)
        a = math.exp(-dt / tau)
        x = np.zeros(32)
        peak = 0.0
        for row in cur:  # step by step
            ss = rth * row * row * r_ohm
            x = ss + (x - ss) * a
            peak = max(peak, x.max())
        got = electrical_figures(cur, dt, r_ohm, c)
        assert math.isclose(got["peak_coil_temp_c"] - 25.0, peak, rel_tol=1e-9)
        assert math.isclose(got["energy_j"], (cur**2).sum() * r_ohm * dt, rel_tol=1e-12)
        assert got["peak_current_a"] == np.abs(cur).max()


def test_fast_run_fields_equal_run_struct() -> None:
    """The per-point fast path (a copied base run, fields set) gives the same kernel struct as run_struct."""
    import copy
    import ctypes

    from emass.sweep.physics import RUN_FIELDS, _apply_run_fields, _fast_config, law_for

    model = Model(load_config())
    values = {"masses.magnet_mass_kg": 0.05, "mechanics.friction_coefficient": 0.07,
              "mechanics.static_friction_ratio": 1.3, "mechanics.damping_n_s_per_m": 0.2,
              "mechanics.gravity_m_s2": 9.0, "mechanics.force_scale": 1.1,
              "simulation.settle_tolerance_m": 0.003, "drive.supply_voltage_v": 12.0,
              "drive.switch_drop_v": 0.5,
              "law.brake_decel_m_s2": 7.0, "law.switch_ahead_m": 0.004, "law.hold_enter_m": 0.002,
              "law.hold_enter_v_m_s": 0.06, "law.hold_exit_m": 0.005, "law.dwell_s": 0.5}
    assert set(values) == set(RUN_FIELDS)
    for extra in ({}, {"drive.max_current_a": 3.0}, {"drive.max_current_a": 8.0, "law.hold_current_a": 5.0},
                  {"law.hold_current_a": 2.0}):
        params = {**values, **extra}
        for kind in ("improved", "stepping"):
            view = copy.copy(model)
            base = view.run_struct(law_for(kind, 2, {}), 2.0)
            fast = type(base).from_buffer_copy(base)
            _apply_run_fields(fast, params)
            view.cfg = _fast_config(model.cfg, params)
            ref = view.run_struct(law_for(kind, 2, params), 2.0)
            assert ctypes.string_at(ctypes.addressof(fast), ctypes.sizeof(fast)) == \
                ctypes.string_at(ctypes.addressof(ref), ctypes.sizeof(ref)), (kind, extra)


def test_coil_count_sweep_maps_the_coil_sets() -> None:
    from emass.sweep.physics import coil_sets

    assert coil_sets(1, 32) == SCENARIOS[1].coils
    s16 = coil_sets(1, 16)
    assert all(0 <= c < 16 for s in s16 for c in s) and len(set(s16[0])) == len(s16[0])
    # coil 9 (0-based) sits at 101.25 deg, between coils 4 and 5 of a 16-coil ring
    assert coil_sets(1, 16)[0][0] in (4, 5)
    raw = small_spec(scenarios=[1], random={}, grid={"geometry": {"n_coils": [24, 32]}})
    spec = parse_spec(raw)
    rows = run_points(spec, points(spec))
    assert [r["geometry.n_coils"] for r in rows] == [24, 32] and all(r["status"] != "invalid" for r in rows)
    sc = SCENARIOS[1]
    ref = Model(load_config()).simulate(LawSpec("improved", sc.coils, sc.targets_deg), 2.0)
    assert (rows[1]["final_deg_1"], rows[1]["final_deg_2"]) == ref.final_deg
