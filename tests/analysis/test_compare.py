"""Alignment of gate edges and the settle-time rule, on hand-made data with known answers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from emass.analysis.compare import match_edges, settle_metrics, settle_time_s
from emass.analysis.resim import SimTrace
from emass.analysis.runlog import RunLog


def _m(t: list[float], g: list[int], b: list[bool]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return np.array(t), np.array(g), np.array(b)


def test_matching_pairs_per_gate_and_direction() -> None:
    meas = _m([0.100, 0.110, 0.200, 0.210], [3, 3, 4, 4], [True, False, True, False])
    pred = _m([0.1005, 0.1102, 0.2001, 0.2098], [3, 3, 4, 4], [True, False, True, False])
    m = match_edges(*meas, *pred, window_s=0.005)
    assert sorted(zip(m.measured.tolist(), m.predicted.tolist(), strict=True)) == [(0, 0), (1, 1), (2, 2),
                                                                                   (3, 3)]
    assert len(m.missing) == 0 and len(m.extra) == 0


def test_a_missed_passage_does_not_shift_later_pairs() -> None:
    # gate 5 blocked three times; the replay misses the second passage
    meas = _m([1.0, 2.0, 3.0], [5, 5, 5], [True, True, True])
    pred = _m([1.001, 3.002], [5, 5], [True, True])
    m = match_edges(*meas, *pred, window_s=0.01)
    assert dict(zip(m.measured.tolist(), m.predicted.tolist(), strict=True)) == {0: 0, 2: 1}
    assert m.missing.tolist() == [1] and len(m.extra) == 0


def test_direction_and_gate_must_agree_and_extras_are_counted() -> None:
    meas = _m([1.0], [5], [True])
    pred = _m([1.0, 1.0, 1.5], [5, 6, 5], [False, True, True])
    m = match_edges(*meas, *pred, window_s=0.01)
    assert len(m.measured) == 0 and m.missing.tolist() == [0] and sorted(m.extra.tolist()) == [0, 1, 2]


def test_settle_time_follows_the_device_rule() -> None:
    t = np.arange(0.0, 2.0, 0.001)
    # magnet 1 reaches its target at 0.5 s, leaves the band at 0.9 s for 0.05 s, back for good at 0.95 s
    a1 = np.where(t < 0.5, 100.0, 150.0)
    a1 = np.where((t >= 0.9) & (t < 0.95), 151.0, a1)
    a2 = np.full_like(t, 200.0)
    angles = np.stack([a1, a2], axis=1)
    got = settle_time_s(t, angles, (150.0, 200.0), tol_deg=0.5, hold_s=0.3, run_start_s=0.1)
    assert abs(got - (0.5 + 0.3 - 0.1)) < 1e-9
    got = settle_time_s(t, angles, (150.0, 200.0), tol_deg=0.5, hold_s=0.45, run_start_s=0.0)
    assert abs(got - (0.95 + 0.45)) < 1e-9
    # never within tolerance
    assert settle_time_s(t, angles, (10.0, 200.0), 0.5, 0.3, 0.0) is None
    # wrap-around: 359.9 is 0.2 deg from 0.1
    ang = np.stack([np.full_like(t, 359.9), a2], axis=1)
    assert settle_time_s(t, ang, (0.1, 200.0), 0.5, 0.3, 0.0) is not None


def _run_and_trace(
    entry_s: float, leave_s: float, reported_s: float | None, run_end_s: float
) -> tuple[RunLog, SimTrace]:
    """A run of targets (150, 200) deg from t = 0 and a replay in the band from entry_s to leave_s."""
    t = np.arange(0.0, 2.0, 0.001)
    a1 = np.where((t >= entry_s) & (t < leave_s), 150.0, 140.0)
    angles = np.stack([a1, np.full_like(t, 200.0)], axis=1)
    z = np.zeros(0)
    run = RunLog(
        path=Path("x.emlog"), run_id="r", start={"scenario": {"targets_deg": [150.0, 200.0]}},
        stop={"settle_time_s": reported_s}, params={"SETTLE_TOL_DEG": 0.5, "SETTLE_TIME_S": 0.3},
        segment_start_s=0.0, run_start_s=0.0, run_end_s=run_end_s, replay_end_s=run_end_s + 1.0,
        initial_deg=(90.0, 270.0), coil_t_s=z, coil_a=np.zeros((0, 32)), gate_t_s=z,
        gate_index=z.astype(int), gate_blocked=z.astype(bool), tilt_t_s=z, tilt_deg=np.zeros((0, 2)),
        magnet_t_s=z, magnet_deg=np.zeros((0, 2)), magnet_flags=z.astype(int))
    trace = SimTrace(t_s=t, angle_deg=angles, velocity_deg_s=np.zeros_like(angles), edge_t_s=z,
                     edge_gate=z.astype(int), edge_blocked=z.astype(bool), edge_magnet=z.astype(int),
                     tilt_t_s=t, tilt_deg=np.zeros_like(angles), hanging_mass_kg=2.5, magnet_mass_kg=0.04,
                     radius_m=0.2)
    return run, trace


def test_settle_by_both_rules_for_measured_and_simulated() -> None:
    # the device settled at 0.557 s (in band from 0.257 s); the replay entered at 0.3 s and the next run
    # moved the magnets at 0.57 s: the device rule cannot be decided on the replay ("cut"), the entry can
    run, trace = _run_and_trace(0.3, 0.57, 0.557, 0.557)
    s = settle_metrics(run, trace, 0.557)
    dev, ent = s["device_rule"], s["entry_rule"]
    assert dev["measured_s"] == 0.557 and dev["simulated_s"] is None
    assert dev["simulated_status"].startswith("cut")
    assert ent["measured_s"] == pytest.approx(0.257) and ent["simulated_s"] == pytest.approx(0.3)
    assert ent["difference_s"] == pytest.approx(0.043)
    assert ent["measured_in_band_after_s"] == pytest.approx(0.3)
    assert not ent["measured_qualifies_physics_rule"] and not ent["simulated_qualifies_physics_rule"]
    # the replay stays in the band: the device rule on it gives entry + SETTLE_TIME_S
    run, trace = _run_and_trace(0.25, 9.0, 0.557, 0.557)
    dev = settle_metrics(run, trace, 0.557)["device_rule"]
    assert dev["simulated_status"] == "settled" and dev["simulated_s"] == pytest.approx(0.55)
    assert dev["difference_s"] == pytest.approx(-0.007)
    # a long run in band for over a second after its entry meets the physics simulation's rule too
    run, trace = _run_and_trace(0.2, 9.0, None, 1.9)
    s = settle_metrics(run, trace, None)
    assert s["entry_rule"]["simulated_qualifies_physics_rule"] and s["entry_rule"]["measured_s"] is None
    # never in the band
    run, trace = _run_and_trace(5.0, 9.0, None, 1.9)
    assert settle_metrics(run, trace, None)["device_rule"]["simulated_status"] == "not settled"
