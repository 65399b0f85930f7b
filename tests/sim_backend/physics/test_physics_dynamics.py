"""Integrator: convergence, energy conservation, stick-slip, contact, coupling and driver options."""

from __future__ import annotations

import numpy as np
import pytest
from emass.sim_backend.physics.config import SCENARIOS, load_config
from emass.sim_backend.physics.dynamics import LawSpec, Model
from emass.sim_backend.physics.forces import force_tables

CFG = load_config()
PAPER = CFG.replace(**{"drive.coupling": "paper"})


def _ext(currents: dict[int, float]) -> LawSpec:
    cur = [0.0] * 32
    for c, i in currents.items():
        cur[c] = i
    return LawSpec("external", external_currents_a=tuple(cur))


def _settle_times(model: Model) -> list[float | None]:
    out = [
        model.simulate(LawSpec("eq12", ((1,), ()), (11.25, 0.0)), 2.5, n_magnets=1,
                       initial_deg=(0.0, 180.0)).settle_s(),
        model.simulate(LawSpec("eq13", ((1, 2, 3, 4), ()), (22.5, 0.0)), 2.5, n_magnets=1,
                       initial_deg=(0.0, 180.0)).settle_s(),
    ]
    for n in (1, 3):
        sc = SCENARIOS[n]
        out.append(model.simulate(LawSpec("eq13", sc.coils, sc.targets_deg), 3.0).settle_s())
    for sc in SCENARIOS.values():
        out.append(model.simulate(LawSpec("improved", sc.coils, sc.targets_deg), 2.0).settle_s())
    return out


def test_halving_the_step_changes_settle_times_below_1_percent() -> None:
    dt = PAPER.simulation.dt_s
    coarse = _settle_times(Model(PAPER))
    fine = _settle_times(Model(PAPER.replace(**{"simulation.dt_s": dt / 2})))
    for a, b in zip(coarse, fine, strict=True):
        assert a is not None and b is not None
        assert abs(a - b) / b < 0.01, (coarse, fine)


def test_energy_conserved_without_friction_and_damping() -> None:
    cfg = CFG.replace(**{"mechanics.friction_coefficient": 0.0, "mechanics.damping_n_s_per_m": 0.0})
    model = Model(cfg)
    i = 10.0
    res = model.simulate(_ext({1: i}), 2.0, n_magnets=1, initial_deg=(0.0, 180.0),
                         record_dt_s=cfg.simulation.dt_s)
    rec = res.record
    tab = force_tables(cfg.geometry)
    zt = tab.z0_m + tab.dz_m * np.arange(len(tab.f_n_per_a))
    # potential of the coil's force on the magnet: U(z) = -i * integral_0^z f, z = s - coil centre
    u_tab = -i * np.concatenate([[0.0], np.cumsum(0.5 * (tab.f_n_per_a[1:] + tab.f_n_per_a[:-1]) * tab.dz_m)])
    z = rec["s1_m"] - cfg.geometry.circumference_m / 32
    energy = 0.5 * cfg.masses.magnet_mass_kg * rec["v1_m_s"] ** 2 + np.interp(z, zt, u_tab)
    e_scale = float(np.max(0.5 * cfg.masses.magnet_mass_kg * rec["v1_m_s"] ** 2))
    assert e_scale > 0.03  # it does swing through the coil (about 1.6 m/s)
    drift = float(np.max(np.abs(energy - energy[0]))) / e_scale
    assert drift < 0.01, f"energy error {drift:.2%} of the kinetic energy scale"
    # and it keeps swinging between the two turning points (no loss, no gain)
    turning_point = 2 * cfg.geometry.circumference_m / 32
    assert float(np.max(rec["s1_m"][-2000:])) == pytest.approx(turning_point, abs=1e-3)


def _force_on_magnet_at_rest(model: Model, i: float) -> float:
    return -i * float(model.tables.f(-model.cfg.geometry.circumference_m / 32))


@pytest.mark.parametrize("ratio", [1.0, 1.5])
def test_stick_slip_holds_below_static_friction_and_slips_above(ratio: float) -> None:
    cfg = CFG.replace(**{"mechanics.static_friction_ratio": ratio})
    model = Model(cfg)
    mu_n = cfg.mechanics.friction_coefficient * cfg.masses.magnet_mass_kg * cfg.mechanics.gravity_m_s2
    per_amp = _force_on_magnet_at_rest(model, 1.0)  # coil 1 pulling a magnet resting on coil 0's centre
    for factor, moves in ((0.98 * ratio, False), (1.05 * ratio, True)):
        i = factor * mu_n / per_amp
        res = model.simulate(_ext({1: i}), 0.5, n_magnets=1, initial_deg=(0.0, 180.0), record_dt_s=0.001)
        if moves:
            assert res.final_deg[0] > 1.0
        else:
            assert np.all(res.record["v1_m_s"] == 0.0), "a magnet below static friction must not creep"
            assert res.final_deg[0] == 0.0


def test_no_chattering_once_stopped() -> None:
    res = Model(PAPER).simulate(LawSpec("eq12", ((1,), ()), (11.25, 0.0)), 3.0, n_magnets=1,
                                initial_deg=(0.0, 180.0), record_dt_s=PAPER.simulation.dt_s)
    v = res.record["v1_m_s"]
    t = res.record["t_s"]
    moving = np.nonzero(v != 0.0)[0]
    t_stop = float(t[moving[-1]])
    assert t_stop < 2.0 and t[-1] - t_stop > 1.0, "it stops for good, well before the end"
    # chattering would be a velocity that flips sign on consecutive steps; stick-slip never does
    sign = np.sign(v)
    flips = sign[1:] * sign[:-1] < 0
    assert not np.any(flips[1:] & flips[:-1])
    assert res.final_velocity_m_s[0] == 0.0


def test_magnets_never_pass_or_overlap() -> None:
    # brute force: 10x the force and 100 A pull both magnets onto one coil (more than the contact repulsion)
    cfg = PAPER.replace(**{"mechanics.force_scale": 10.0, "drive.max_current_a": 100.0,
                           "mechanics.initial_deg": [100.0, 125.0]})
    res = Model(cfg).simulate(_ext({10: 100.0}), 0.3, record_dt_s=cfg.simulation.dt_s)
    gap = res.record["s2_m"] - res.record["s1_m"]
    assert res.contacts > 0
    assert float(np.min(gap)) >= cfg.geometry.magnet_length_m - 1e-9
    # with the real force the repulsion alone keeps them apart
    cfg2 = PAPER.replace(**{"mechanics.initial_deg": [100.0, 125.0]})
    res2 = Model(cfg2).simulate(_ext({10: 10.0}), 0.5, record_dt_s=cfg2.simulation.dt_s)
    assert res2.contacts == 0
    assert float(np.min(res2.record["s2_m"] - res2.record["s1_m"])) > cfg.geometry.magnet_length_m


def test_polarity_bidirectional_and_unidirectional_driver() -> None:
    model = Model(CFG.replace(**{"mechanics.initial_deg": [5.0, 185.0]}))
    # +10 A on coil 1 (11.25 deg) pulls magnet 1 (+1) in;
    # +10 A on coil 17 (191.25 deg) pushes magnet 2 (-1) off
    res = model.simulate(_ext({1: 10.0, 17: 10.0}), 0.05, initial_deg=(5.0, 185.0))
    assert res.final_deg[0] > 5.5 and res.final_deg[1] < 184.5
    # a negative current attracts magnet 2 with an H-bridge
    res = model.simulate(_ext({17: -10.0}), 0.05, initial_deg=(5.0, 185.0))
    assert res.final_deg[1] > 185.5
    # a unidirectional switch cannot make a negative current: nothing happens
    uni = Model(CFG.replace(**{"drive.driver": "unidirectional", "mechanics.initial_deg": [5.0, 185.0]}))
    res = uni.simulate(_ext({17: -10.0}), 0.05, initial_deg=(5.0, 185.0))
    assert res.final_deg == (5.0, 185.0)


def test_unidirectional_eq13_pushes_magnet_2_away() -> None:
    sc = SCENARIOS[1]
    law = LawSpec("eq13", sc.coils, sc.targets_deg)
    bi = Model(CFG).simulate(law, 4.0)
    uni = Model(CFG.replace(**{"drive.driver": "unidirectional"})).simulate(law, 4.0)
    assert bi.settle_s() is not None
    assert uni.settle_s(1) is None
    assert abs((uni.final_deg[1] - 202.5 + 180) % 360 - 180) > 20.0


def test_paper_option_gives_each_magnet_its_own_coil_block() -> None:
    # magnet 1's block asks coil 25 (281.25 deg) for current; magnet 2 sits 11.25 deg from it at 270 deg
    law = LawSpec("eq13", ((25,), ()), (281.25, 270.0))
    paper = Model(PAPER).simulate(law, 0.3)
    machine = Model(CFG).simulate(law, 0.3)
    assert paper.final_deg[1] == 270.0            # separate blocks: magnet 2 feels nothing
    assert machine.final_deg[1] < 268.0           # the real coil pushes the -1 magnet away
    assert paper.final_deg[0] == machine.final_deg[0] == 90.0   # coil 25 is out of magnet 1's reach


def test_results_do_not_depend_on_the_wall_clock() -> None:
    sc = SCENARIOS[2]
    a = Model(CFG).simulate(LawSpec("improved", sc.coils, sc.targets_deg), 1.0, record_dt_s=0.001)
    b = Model(CFG).simulate(LawSpec("improved", sc.coils, sc.targets_deg), 1.0, record_dt_s=0.001)
    np.testing.assert_array_equal(a.record["s1_m"], b.record["s1_m"])
    batch = Model(CFG).simulate_batch(LawSpec("improved", sc.coils, sc.targets_deg), 1.0, [{}, {}])
    assert batch[0].final_deg == a.final_deg == batch[1].final_deg


def test_rl_option_tracks_the_command() -> None:
    cfg = CFG.replace(**{"drive.electrical": "rl"})
    model = Model(cfg)
    tau = model.coil_l_h / model.coil_r_ohm
    assert 1e-4 < tau < 1e-3
    cfg_fine = cfg.replace(**{"simulation.dt_s": tau / 50})
    m2 = Model(cfg_fine)
    # magnet far away (no back EMF): the coil current rises as 1 - exp(-t / tau) to the commanded value
    res = m2.simulate(_ext({16: 10.0}), tau, record_dt_s=tau / 50)
    assert res.record["currents_a"][-1, 16] == pytest.approx(10.0 * (1 - np.exp(-1)), rel=0.02)
    res = m2.simulate(_ext({16: 10.0}), 10 * tau)
    full = m2.simulate(_ext({16: 10.0}), 10 * tau, record_dt_s=tau)
    assert full.record["currents_a"][-1, 16] == pytest.approx(10.0, rel=0.01)
    # and a whole scenario behaves like the ideal source (L/R = 0.2 ms is short)
    sc = SCENARIOS[1]
    ideal = Model(CFG).simulate(LawSpec("improved", sc.coils, sc.targets_deg), 2.0)
    rl = model.simulate(LawSpec("improved", sc.coils, sc.targets_deg), 2.0)
    assert rl.settle_s() == pytest.approx(ideal.settle_s(), rel=0.1)


@pytest.mark.parametrize("driver", ["bidirectional", "unidirectional"])
def test_fast_forward_at_a_fixed_point_changes_nothing(driver: str) -> None:
    """The kernel stops integrating once the magnets rest under a constant command; results are identical."""
    model = Model(CFG.replace(**{"drive.driver": driver}))
    variants = [{"force_scale": fs, "mu": mu} for fs in (0.7, 1.0, 1.3) for mu in (0.035, 0.065)]
    for sc in SCENARIOS.values():
        for kind in ("improved", "eq13"):
            law = LawSpec(kind, sc.coils, sc.targets_deg)
            fast = model.simulate_batch(law, 2.5, variants)
            full = model.simulate_batch(law, 2.5, [dict(v, no_fast_forward=1) for v in variants])
            for a, b in zip(fast, full, strict=True):
                assert (a.final_deg, a.final_velocity_m_s, a.last_out_s, a.max_overshoot_m, a.contacts) == (
                    b.final_deg, b.final_velocity_m_s, b.last_out_s, b.max_overshoot_m, b.contacts)
    # an external command that leaves a magnet resting outside its band keeps it "not settled"
    res = model.simulate(LawSpec("external", targets_deg=(20.0, 0.0)), 3.0, n_magnets=1,
                         initial_deg=(0.0, 180.0))
    assert res.last_out_s[0] == pytest.approx(3.0) and res.settle_s() is None
