"""The RotorPy flight model of the S500 + E-MASS (flight/model.py): the engine's wrench is the trim's, the
relaxed hover is an equilibrium of RotorPy's dynamics, four motors hover, one motor off loses the vehicle
without fault tolerance and the relaxed-hover controller holds the altitude; the magnets move the CoG as the
physics model moves them."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("rotorpy")

from emass.flight.model import (  # noqa: E402
    FlightSpec,
    RelaxedHoverController,
    fly,
    magnet_schedule,
    quad_params,
    set_mass_properties,
)
from emass.flight.trim import hover_relaxed, wrench  # noqa: E402
from emass.flight.vehicle import MOTORS, ROTOR_DIRECTIONS, S500, mass_properties  # noqa: E402
from emass.sim_backend.physics.config import load_config  # noqa: E402
from emass.sim_backend.physics.plant import cog_xy_m  # noqa: E402

CFG = load_config()
STRONG = S500().with_max_thrust(12.0)  # enough for a relaxed hover of 2.58 kg on three rotors


def _multirotor(v: S500, mp):  # noqa: ANN202
    from rotorpy.vehicles.multirotor import Multirotor

    state = {"x": np.zeros(3), "v": np.zeros(3), "q": np.array([0.0, 0.0, 0.0, 1.0]), "w": np.zeros(3),
             "wind": np.zeros(3), "rotor_speeds": np.zeros(4)}
    return Multirotor(quad_params(v, mp), state, control_abstraction="cmd_motor_speeds", aero=True)


def test_rotorpy_computes_the_wrench_of_the_trim() -> None:
    """With the CoG shifted by the magnets, RotorPy's body wrench equals flight.trim.wrench."""
    v = S500()
    mp = mass_properties(CFG, (150.0, 200.0), v)
    quad = _multirotor(v, mass_properties(CFG, CFG.mechanics.initial_deg, v))
    set_mass_properties(quad, v, mp)
    omega = np.array([0.7, -1.1, 9.0])
    speeds = np.array([800.0, 650.0, 0.0, 720.0])
    f_rp, m_rp = quad.compute_body_wrench(omega, speeds, np.zeros(3))
    r = np.array([[*(v.rotor_xy_m(k) - mp.cog_m), 0.0] for k in MOTORS])
    s = np.array([ROTOR_DIRECTIONS[k] for k in MOTORS], float)
    f, m = wrench(v, r, s, v.k_eta_n_per_rad2_s2 * speeds ** 2, omega)
    assert f_rp == pytest.approx(f, abs=1e-12)
    assert m_rp == pytest.approx(m, abs=1e-12)
    assert quad.inertia == pytest.approx(mp.inertia_kg_m2)


def test_the_relaxed_hover_is_an_equilibrium_of_rotorpy() -> None:
    v = STRONG
    mp = mass_properties(CFG, CFG.mechanics.initial_deg, v)
    trim = hover_relaxed(v, mp, "II")
    quad = _multirotor(v, mp)
    speeds = np.sqrt(np.array(trim.thrusts_n) / v.k_eta_n_per_rad2_s2)
    from scipy.spatial.transform import Rotation

    n_bar = np.array(trim.n_bar)
    axis = np.cross(n_bar, [0.0, 0.0, 1.0])  # the attitude that puts n_bar straight up
    att = Rotation.from_rotvec(axis / np.linalg.norm(axis) * math.asin(float(np.linalg.norm(axis))))
    assert att.apply(n_bar) == pytest.approx([0.0, 0.0, 1.0], abs=1e-12)
    s = np.zeros(20)
    s[6:10] = att.as_quat()
    s[10:13] = trim.omega_rad_s
    s[16:] = speeds
    sdot = quad._s_dot_fn(0.0, s, speeds)
    assert np.max(np.abs(sdot[10:13])) < 1e-9  # body rates constant
    assert float(sdot[5]) == pytest.approx(0.0, abs=1e-9)  # no vertical acceleration: the weight is carried
    assert np.max(np.abs(sdot[16:])) < 1e-9  # the rotors at their trim speeds


def test_it_hovers_trimmed_on_four_motors() -> None:
    r = fly(CFG, FlightSpec(motor="I", fail_at_s=99.0, duration_s=1.0, controller="se3", emass="off"))
    assert np.max(np.abs(r.pos_m - r.pos_m[0])) < 1e-3
    assert float(r.tilt_deg.max()) < 0.05
    assert not r.saturated.any()


def test_one_motor_off_loses_it_without_fault_tolerance() -> None:
    r = fly(CFG, FlightSpec(motor="II", fail_at_s=0.2, duration_s=1.6, controller="se3", emass="off"), STRONG)
    s = r.summary()
    assert not s["held_altitude"]
    assert s["max_tilt_deg"] > 90.0 or s["altitude_loss_m"] > 5.0


def test_the_controller_stabilises_about_the_trim() -> None:
    mp = mass_properties(CFG, CFG.mechanics.initial_deg, STRONG)
    c = RelaxedHoverController(STRONG, mp, "I")
    assert np.all(np.real(c.closed_loop_eigs) < -1.0)
    assert c.trim is not None and c.trim.feasible


@pytest.mark.slow
@pytest.mark.parametrize("motor", ["I", "II"])
def test_the_relaxed_hover_controller_holds_altitude(motor: str) -> None:
    spec = FlightSpec(motor=motor, fail_at_s=0.5, duration_s=9.0, controller="relaxed", emass="physics")
    r = fly(CFG, spec, STRONG)
    s = r.summary()
    assert s["held_altitude"], s
    assert abs(s["final_yaw_rate_rad_s"]) == pytest.approx(abs(s["trim"]["yaw_rate_rad_s"]), rel=0.1)
    assert s["altitude_loss_m"] < 8.0


def test_the_magnets_move_the_cog_as_the_physics_does() -> None:
    """E-MASS paper Section 3.4 / Fig. 18: motor I off, eq. 13 moves the magnets to 157.5/202.5 deg in about
    1.5 s and the CoG towards motor III (-y); the flight model takes the CoG from those angles."""
    sched = magnet_schedule(CFG, "I", "physics", start_s=1.0, law="eq13")
    assert sched.at(0.5) == tuple(CFG.mechanics.initial_deg)
    end = sched.at(1.0 + 4.0)
    assert end == pytest.approx((157.5, 202.5), abs=0.5)
    x, y = cog_xy_m(CFG, np.array(end))
    assert float(x) == pytest.approx(0.0, abs=2e-4) and float(y) == pytest.approx(-0.00573, abs=2e-4)
    # settled (both magnets within 0.5 deg of Table 2 from then on) after about 1.5 s, as the paper says
    ts = np.arange(0.0, 4.0, 0.01)
    target = np.array([157.5, 202.5])
    off = np.array([np.max(np.abs(np.array(sched.at(1.0 + t)) - target)) for t in ts])
    settle = float(ts[np.nonzero(off > 0.5)[0][-1] + 1])
    assert 1.0 < settle < 2.0
    assert math.isclose(mass_properties(CFG, end).cog_m[1], float(y))


@pytest.mark.slow
def test_the_shift_reduces_the_altitude_lost_while_the_spin_builds_up() -> None:
    """What the 5.7 mm buy in this model: with the CoG at the centre the opposite rotor's static share is 0,
    so until the spin builds up the moment about the failed motor's axis can be corrected one way only;
    shifted towards it, that rotor carries m g d / L and the controller has both signs. Motor I, 12 N."""
    loss = {}
    for em in ("off", "ideal"):
        spec = FlightSpec(motor="I", fail_at_s=0.5, duration_s=6.0, controller="relaxed", emass=em)
        loss[em] = fly(CFG, spec, STRONG).summary()["altitude_loss_m"]
    assert loss["ideal"] < 0.5 * loss["off"], loss
