"""Alignment of gate edges and the settle-time rule, on hand-made data with known answers."""

from __future__ import annotations

import numpy as np
from emass.analysis.compare import match_edges, settle_time_s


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
