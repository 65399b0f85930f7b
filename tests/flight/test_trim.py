"""The three-rotor trim against hand calculations (flight/trim.py, H1-H4 in its docstring)."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from emass.flight.trim import (
    direction_to_opposite,
    hover_axial,
    hover_relaxed,
    hover_static,
    limiting_shift_m,
    shifted,
)
from emass.flight.vehicle import MOTORS, S500, mass_properties
from emass.sim_backend.physics.config import load_config

CFG = load_config()
V = S500()
NEUTRAL = mass_properties(CFG, CFG.mechanics.initial_deg, V)
MG = CFG.total_mass_kg * V.gravity_m_s2
KAPPA = V.moment_constant_m


def at_shift(failed: str, d_m: float):
    return shifted(NEUTRAL, d_m * direction_to_opposite(V, failed))


def test_the_symmetric_quad_hovers_on_m_g_over_4() -> None:
    assert NEUTRAL.mass_kg == pytest.approx(2.58)
    assert np.allclose(NEUTRAL.cog_m, 0.0, atol=1e-12)
    t = hover_static(V, NEUTRAL, None)
    assert t.feasible
    assert t.thrusts_n == pytest.approx([MG / 4] * 4, rel=1e-12)
    assert t.omega_rad_s == [0.0, 0.0, 0.0]


@pytest.mark.parametrize("failed", MOTORS)
def test_a_failed_motor_with_no_shift_has_no_non_spinning_hover(failed: str) -> None:
    t = hover_static(V, NEUTRAL, failed)
    assert not t.feasible
    # H1-H2 leave the opposite rotor idle and the two sides at m g / 2; their yaw moments, kappa m g, are left
    thr = dict(zip(MOTORS, t.thrusts_n, strict=True))
    opp = {"I": "III", "II": "IV", "III": "I", "IV": "II"}[failed]
    assert thr[opp] == pytest.approx(0.0, abs=1e-9)
    assert sorted(thr.values())[-2:] == pytest.approx([MG / 2, MG / 2])
    assert abs(t.yaw_moment_left_nm) == pytest.approx(KAPPA * MG, rel=1e-9)


@pytest.mark.parametrize("failed", MOTORS)
def test_the_limiting_shift_is_half_the_arm(failed: str) -> None:
    d_star = limiting_shift_m(V)
    assert d_star == pytest.approx(V.arm_m / 2)
    strong = V.with_max_thrust(MG)  # enough for m g / 2 on the opposite rotor
    t = hover_static(strong, at_shift(failed, d_star), failed)
    assert t.feasible and t.residual < 1e-9
    thr = dict(zip(MOTORS, t.thrusts_n, strict=True))
    opp = {"I": "III", "II": "IV", "III": "I", "IV": "II"}[failed]
    assert thr[opp] == pytest.approx(MG / 2)
    assert sorted(thr.values()) == pytest.approx([0.0, MG / 4, MG / 4, MG / 2], abs=1e-9)
    # the x500 rotor (8.55 N) cannot carry m g / 2 = 12.65 N: no non-spinning hover for this S500 at all
    assert not hover_static(V, at_shift(failed, d_star), failed).feasible
    # the yaw moment left falls linearly, kappa m g (1 - 2 d / L), and only d* cancels it
    for d in (0.0, 0.03, 0.09, d_star - 0.001, d_star + 0.001):
        left = hover_static(strong, at_shift(failed, d), failed).yaw_moment_left_nm
        assert abs(left) == pytest.approx(KAPPA * MG * abs(1 - 2 * d / V.arm_m), rel=1e-9, abs=1e-12)
        assert not hover_static(strong, at_shift(failed, d), failed).feasible


def test_the_axial_spin_rate_by_hand() -> None:
    """Spin about body z with the CoG d towards motor III (motor I off): f_III = m g d / L, the sides
    m g (1 - d/L) / 2; yaw moment kappa m g (1 - 2 d/L) = k_d w sum w_Ri |r_i|^2 with |r_III| = L - d and
    |r_side| = sqrt(L^2 + d^2)."""
    L, d = V.arm_m, 0.03
    f_o, f_s = MG * d / L, MG * (1 - d / L) / 2
    w_r = lambda f: math.sqrt(f / V.k_eta_n_per_rad2_s2)  # noqa: E731
    damping = V.rotor_drag_k_d * (w_r(f_o) * (L - d) ** 2 + 2 * w_r(f_s) * (L * L + d * d))
    w = KAPPA * MG * (1 - 2 * d / L) / damping
    t = hover_axial(V, at_shift("I", d), "I")
    assert t.thrusts_n == pytest.approx([0.0, f_s, f_o, f_s])
    assert abs(t.yaw_rate_rad_s) == pytest.approx(w, rel=1e-9)
    assert t.residual < 1e-9
    # the band where the x500 rotors carry it: f_o, f_s <= 8.55 N, i.e. d/L in [1 - 2 fmax/mg, fmax/mg]
    fmax = V.max_thrust_n
    lo, hi = (1 - 2 * fmax / MG) * L, fmax / MG * L
    assert hover_axial(V, at_shift("I", (lo + hi) / 2), "I").feasible
    assert not hover_axial(V, at_shift("I", lo - 0.002), "I").feasible
    assert not hover_axial(V, at_shift("I", hi + 0.002), "I").feasible


def test_the_emass_shift_from_table_2() -> None:
    """Table 2 puts the magnets 22.5 deg either side of the opposite motor: d = 2 m r cos 22.5 / (2 m + M)."""
    from emass.flight.trim import analyse

    out = analyse(CFG, V, shifts_m=(), relaxed=False)
    hand = 2 * 0.040 * 0.2 * math.cos(math.radians(22.5)) / 2.58
    for m in out["motors"]:
        assert m["emass_shift_m"] == pytest.approx(hand, rel=1e-5)  # 5.73 mm
        assert m["limiting_shift_m"] / m["emass_shift_m"] > 20
    assert out["emass_max_shift_m"] == pytest.approx(2 * 0.040 * 0.2 / 2.58)  # 6.2 mm
    # the magnets for 60 mm and for d*: m = d M / (2 (r cos 22.5 - d)); checked back through eqs. 1-2
    for d, m in zip((0.06, 0.12), out["magnet_mass_for_shift_kg"].values(), strict=True):
        assert m == pytest.approx(d * 2.5 / (2 * (0.2 * math.cos(math.radians(22.5)) - d)))
        # (past the config's 1 kg bound for a magnet: replaced directly, not through the validated path)
        big = dataclasses.replace(CFG, masses=dataclasses.replace(CFG.masses, magnet_mass_kg=m))
        assert float(-mass_properties(big, (157.5, 202.5), V).cog_m[1]) == pytest.approx(d)


def test_the_relaxed_hover_tilts_load_onto_the_opposite_rotor() -> None:
    """Mueller & D'Andrea's tilted spin: with no shift, part of the weight goes to the opposite rotor, the
    largest thrust falls below the axial spin's m g / 2, and the equations hold."""
    ax = hover_axial(V, NEUTRAL, "II")
    rl = hover_relaxed(V, NEUTRAL, "II", ax)
    assert rl.residual < 1e-6
    thr = dict(zip(MOTORS, rl.thrusts_n, strict=True))
    assert thr["II"] == 0.0 and thr["IV"] > 0.2 * MG
    assert max(rl.thrusts_n) < 0.8 * max(ax.thrusts_n)
    assert 5.0 < rl.tilt_deg < 40.0
    assert thr["I"] == pytest.approx(thr["III"], rel=1e-3)  # the sides share by symmetry


def test_the_inertia_about_the_cog() -> None:
    """Both magnets at one point: the parallel-axis result equals the sum over the bodies about the CoG."""
    mp = mass_properties(CFG, (180.0, 180.0), V)
    m, r, M = 0.040, 0.2, 2.5
    c = -2 * m * r / (2 * m + M)
    assert mp.cog_m == pytest.approx([0.0, c], abs=1e-12)
    # about x (the axis through the CoG along x): drone + ring about the centre, moved by c; magnets at r + c
    jxx = 0.021667 + 0.5 * r * r / 2 + M * c * c + 2 * m * (r + c) ** 2
    assert mp.inertia_kg_m2[0, 0] == pytest.approx(jxx, rel=1e-12)
    assert mp.inertia_kg_m2[1, 1] == pytest.approx(0.021667 + 0.5 * r * r / 2, rel=1e-12)


def test_the_command_prints_json(capsys: pytest.CaptureFixture[str]) -> None:
    from emass.bench.cli import main

    assert main(["flight", "trim", "--json", "--motor", "I", "--shift-mm", "0", "--no-relaxed"]) == 0
    out = json.loads(capsys.readouterr().out)
    (m,) = out["motors"]
    assert m["failed"] == "I" and m["limiting_shift_m"] == pytest.approx(0.12)
    assert [r["shift_m"] for r in m["rows"]] == pytest.approx([0.0, m["emass_shift_m"]])
