"""The three estimator refinements taken back from the firmware (firmware_arduino/docs/DESIGN.md,
"Magnet estimation"): revisable pass/reversal guess, entry speed over the slot just crossed, and the
pass/reversal decision from the device's own coil currents while the magnet is in the beam."""

from __future__ import annotations

import pytest
from emass.sim_backend.estimator import EstimatorConfig, GateEstimator

CFG = EstimatorConfig()
BODY = 2.0 * CFG.half_body_deg      # 8.594 deg
SLOT_GAP = CFG.pitch_deg - BODY     # 2.656 deg between two beams


def test_a_wrong_pass_guess_is_corrected_by_the_next_gate_not_declared_lost() -> None:
    est = GateEstimator((90.0, 270.0))
    # magnet 1 (slot 8) enters gate 8's beam at unknown speed and comes out with no coil on: the rule
    # takes a pass (friction cannot turn a magnet back) ...
    assert est.on_edge(8, True, 0.0) is None
    assert est.on_edge(8, False, 0.05) is None
    assert CFG.slot_of(est.angles_deg()[0]) == 9
    # ... but it had turned back (a bounce): gate 7 below slot 8 blocks next, which only the other side
    # of gate 8 explains
    assert est.on_edge(7, True, 0.08) is None
    m = est.magnets[0]
    assert est.stats.corrected == 1 and est.stats.inconsistent == 0
    assert m.in_gate == 7 and m.entry_dir == -1 and not m.lost
    # the alternative is spent: a gate two slots from both magnets is still a lost magnet
    assert est.on_edge(7, False, 0.1) is None
    ev = est.on_edge(11, True, 0.2)
    assert ev is not None and ev.magnet == 0


def test_the_alternative_is_not_used_when_the_estimate_explains_the_block() -> None:
    est = GateEstimator((90.0, 270.0))
    est.on_edge(8, True, 0.0)
    est.on_edge(8, False, 0.05)   # taken as a pass into slot 9
    assert est.on_edge(9, True, 0.1) is None   # slot 9 borders gate 9: the guess stands
    assert est.stats.corrected == 0 and est.magnets[0].in_gate == 9


def test_entry_speed_is_measured_over_the_slot_just_crossed() -> None:
    est = GateEstimator((90.0, 270.0))
    v = 100.0
    t_in = (CFG.gate_deg(8) - CFG.half_body_deg - 90.0) / v
    est.on_edge(8, True, t_in)
    t_out = t_in + BODY / v
    est.on_edge(8, False, t_out)
    est.predict(t_out + 0.01)
    # the estimate's speed decays between edges; the next block measures it again from the 2.656 deg gap
    t_next = t_out + SLOT_GAP / v
    est.on_edge(9, True, t_next)
    m = est.magnets[0]
    assert m.entry_known
    assert m.entry_speed_deg_s == pytest.approx(v, rel=1e-9)


def _through_gate_8(est: GateEstimator, blocked_s: float, v: float = 100.0) -> None:
    """Magnet 1 crosses the slot into gate 8 at ``v`` (a measured entry) and stays ``blocked_s``."""
    t0 = 0.0
    est.on_edge(7, True, t0)
    t1 = t0 + BODY / v
    est.on_edge(7, False, t1)
    t2 = t1 + SLOT_GAP / v
    est.on_edge(8, True, t2)
    est.on_edge(8, False, t2 + blocked_s)


def test_a_magnet_driven_along_its_entry_passed_however_long_it_took() -> None:
    est = GateEstimator((78.75, 270.0))
    coils = [0.0] * 32
    coils[9] = 5.0  # coil 9 (101.25 deg), above gate 8: pulls magnet 1 (+1) onwards while in the beam
    est.set_coil_currents(coils, 0.0)
    _through_gate_8(est, blocked_s=0.5)  # v*T = 50 deg, far beyond two bodies: only the drive says pass
    assert est.stats.reversals == 0
    assert CFG.slot_of(est.angles_deg()[0]) == 9


def test_a_measured_entry_that_stays_too_long_turned_back() -> None:
    est = GateEstimator((78.75, 270.0))
    _through_gate_8(est, blocked_s=0.5)  # no coil on: v*T = 50 deg > 2.5 bodies -> it turned back
    assert est.stats.reversals == 1
    assert CFG.slot_of(est.angles_deg()[0]) == 8
    assert est.velocities_deg_s()[0] < 0


def test_a_measured_entry_within_the_pass_band_passed() -> None:
    est = GateEstimator((78.75, 270.0))
    _through_gate_8(est, blocked_s=1.2 * BODY / 100.0)  # decelerating pass: v*T = 1.2 bodies
    assert est.stats.passes == 2 and est.stats.reversals == 0
    est = GateEstimator((78.75, 270.0))
    _through_gate_8(est, blocked_s=0.3 * BODY / 100.0)  # out far too soon for its speed: a shallow bounce
    assert est.stats.reversals == 1


def test_a_braked_re_entry_of_unknown_speed_turned_back() -> None:
    est = GateEstimator((90.0, 270.0))
    coils = [0.0] * 32
    coils[8] = 5.0  # coil 8 (90 deg), below gate 8: pulls magnet 1 back while in the beam
    est.set_coil_currents(coils, 0.0)
    est.on_edge(8, True, 0.01)
    est.on_edge(8, False, 0.05)
    assert est.stats.reversals == 1 and CFG.slot_of(est.angles_deg()[0]) == 8
