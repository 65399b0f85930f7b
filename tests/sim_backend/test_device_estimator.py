"""Gate-based magnet estimator (sim_backend/estimator.py) on synthetic trajectories with known truth."""

from __future__ import annotations

import math
from collections.abc import Callable

import pytest
from emass.sim_backend.estimator import (
    EstimatorConfig,
    GateEstimator,
    drive_sign,
    signed_diff_deg,
    wrap_deg,
)

CFG = EstimatorConfig()


def blocked_gates(angles_deg: tuple[float, float]) -> set[int]:
    """Ground truth: gates covered by either magnet body."""
    out = set()
    for g in range(CFG.coil_count):
        for a in angles_deg:
            if abs(signed_diff_deg(a, CFG.gate_deg(g))) < CFG.half_body_deg:
                out.add(g)
    return out


def run(traj: Callable[[float], tuple[float, float]], t_end: float, drive: Callable[[float], tuple[int, int]]
        = lambda t: (0, 0), dt: float = 1e-4, skip_s: float = 0.0) -> tuple[GateEstimator, float, list]:
    """Feed the gate edges of a trajectory; returns the estimator, the max error after ``skip_s`` and any
    lost events."""
    est = GateEstimator(traj(0.0))
    prev = blocked_gates(traj(0.0))
    max_err = 0.0
    lost = []
    t = 0.0
    while t < t_end:
        t += dt
        now = blocked_gates(traj(t))
        for g in sorted(now ^ prev):
            ev = est.on_edge(g, g in now, t, drive(t))
            if ev:
                lost.append(ev)
        prev = now
        est.predict(t)
        truth = traj(t)
        if t < skip_s:
            continue
        for i in range(2):
            max_err = max(max_err, abs(signed_diff_deg(est.magnets[i].angle_deg, truth[i])))
    return est, max_err, lost


def test_constant_speed_is_tracked_through_many_gates() -> None:
    # both magnets at 60 deg/s in opposite directions for 1.5 s: 90 deg, 8 gates each
    # (the speed is unknown until the first beam has been crossed: skip that)
    est, err, lost = run(lambda t: (90.0 + 60.0 * t, 270.0 - 60.0 * t), 1.5, skip_s=0.25)
    assert not lost
    assert est.stats.passes == 16 and est.stats.reversals == 0
    assert err < 1.5
    assert est.velocities_deg_s()[0] > 0 > est.velocities_deg_s()[1]


def test_speed_from_blocking_time() -> None:
    # one gate passed at 100 deg/s; the speed right after it is a body length / blocked time
    est2 = GateEstimator((90.0, 270.0))
    g = 8  # gate at 95.625
    t_in = (CFG.gate_deg(g) - CFG.half_body_deg - 90.0) / 100.0
    t_out = (CFG.gate_deg(g) + CFG.half_body_deg - 90.0) / 100.0
    est2.on_edge(g, True, t_in)
    est2.on_edge(g, False, t_out)
    assert est2.magnets[0].velocity_deg_s == pytest.approx(100.0, rel=1e-6)
    assert est2.magnets[0].angle_deg == pytest.approx(CFG.gate_deg(g) + CFG.half_body_deg, abs=1e-5)


def test_settling_magnet_ends_at_the_coil_centre() -> None:
    # a damped approach to coil 14 (157.5 deg) with one overshoot into gate 14's beam and back
    def traj(t: float) -> tuple[float, float]:
        a = 157.5 - 67.5 * math.exp(-3.0 * t) * math.cos(4.0 * t)
        return (a, 270.0)

    def drive(t: float) -> tuple[int, int]:
        a = traj(t)[0]
        return (1 if a < 157.5 else -1, 0)  # eq. 12-like braking towards the centre

    est, _, lost = run(traj, 3.0, drive)
    assert not lost
    assert est.stats.reversals >= 1
    assert abs(signed_diff_deg(est.angles_deg()[0], 157.5)) < 0.6
    assert est.flags() == 0b11


def test_reversal_without_braking_force_is_not_assumed() -> None:
    # a clear under no drive force means the magnet went through (friction cannot turn it back)
    est = GateEstimator((90.0, 270.0))
    g = 8
    est.on_edge(g, True, 0.0)
    est.on_edge(g, False, 0.5, (0, 0))
    assert CFG.slot_of(est.angles_deg()[0]) == 9
    est = GateEstimator((90.0, 270.0))
    est.magnets[0].velocity_deg_s = 20.0
    est.on_edge(g, True, 0.0)
    # entered at ~20 deg/s, braked, came back out after 0.1 s: v*T = 2 deg < one body length -> reversal
    est.on_edge(g, False, 0.1, (-1, 0))
    assert CFG.slot_of(est.angles_deg()[0]) == 8
    assert est.velocities_deg_s()[0] < 0


def test_a_gate_no_magnet_can_reach_declares_it_lost() -> None:
    est = GateEstimator((90.0, 270.0))
    ev = est.on_edge(12, True, 0.1)  # gate at 140.6 deg: three slots away from magnet 1
    assert ev is not None and ev.magnet == 0 and ev.gate == 12
    assert est.flags() & 0b0100 and not est.flags() & 0b0001
    # the other magnet is still tracked
    assert est.on_edge(24, True, 0.2) is None


def test_two_magnets_near_one_gate_take_the_nearer() -> None:
    est = GateEstimator((112.5, 123.75 - 1.0))
    # gate 10 at 118.125 deg lies between the two
    assert est.on_edge(10, True, 0.0) is None
    assert est.magnets[1].in_gate == 10 and est.magnets[0].in_gate is None


def test_drive_sign_follows_polarity_and_side() -> None:
    currents = [0.0] * 32
    currents[14] = 10.0  # coil 15 (paper) at 157.5 deg
    assert drive_sign(150.0, +1, currents) == 1
    assert drive_sign(160.0, +1, currents) == -1
    assert drive_sign(150.0, -1, currents) == -1  # a positive current pushes magnet 2 away
    assert drive_sign(100.0, +1, currents) == 0  # too far


def test_wrap_helpers() -> None:
    assert wrap_deg(-1.0) == 359.0 and wrap_deg(361.0) == pytest.approx(1.0)
    assert signed_diff_deg(1.0, 359.0) == pytest.approx(2.0)
    assert CFG.slot_of(359.0) == 0 and CFG.slot_of(5.0) == 0 and CFG.slot_of(6.0) == 1


@pytest.mark.parametrize("scenario", [1, 2])
def test_model_estimator_follows_the_physics_plant(scenario: int) -> None:
    """Feed a passive model-based estimator the gate edges of a real plant run (the improved law on true
    positions drives the coils) and compare it with the truth all along."""
    from emass.sim_backend.estimator import PhysicsMotionModel
    from emass.sim_backend.physics.config import SCENARIOS, load_config
    from emass.sim_backend.physics.laws import ImprovedLaw
    from emass.sim_backend.physics.plant import Plant

    cfg = load_config(None)
    spec = SCENARIOS[scenario]
    plant = Plant(cfg, seed=1)
    law = ImprovedLaw(cfg, coil_sets=spec.coils, targets_deg=spec.targets_deg)
    est = GateEstimator((90.0, 270.0), model=PhysicsMotionModel(cfg))
    dt = 0.001
    errors = []
    for k in range(1, 1001):
        t = k * dt
        currents = [float(c) for c in law.currents(t, tuple(plant.angles_deg), tuple(plant.velocities_deg_s))]
        plant.set_coil_currents(currents)
        est.set_coil_currents(currents, t - dt)
        for edge in plant.advance(dt):
            assert est.on_edge(edge.gate, edge.blocked, edge.t_s) is None
        est.predict(t)
        truth = plant.angles_deg
        errors.append(max(abs(signed_diff_deg(est.angles_deg()[i], truth[i])) for i in range(2)))
    assert est.stats.inconsistent == 0
    # within about a third of a gate pitch while moving at up to ~1 m/s, and on target at the end
    assert max(errors) < 4.0
    assert errors[-1] < 0.6
