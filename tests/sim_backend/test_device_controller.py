"""Scenario resolution, settle detection and the coil limits of the simulated driver's controller."""

from __future__ import annotations

import pytest
from emass.sim_backend.controller import (
    CoilLimiter,
    SettleTracker,
    coils_on_the_way,
    progress_pct,
    resolve_scenario,
)


def test_predefined_scenarios_are_table2_and_section34() -> None:
    t = resolve_scenario(1, (0.0, 0.0), ((), ()), (90.0, 270.0))
    assert t.targets_deg == (157.5, 202.5)
    assert t.coils == (tuple(range(9, 15)), tuple(range(23, 17, -1)))  # paper coils 10->15, 24->19
    neutral = resolve_scenario(5, (0.0, 0.0), ((), ()), (80.0, 280.0))
    assert neutral.targets_deg == (80.0, 280.0)
    custom = resolve_scenario(0, (45.0, 315.0), ((4,), ()), (90.0, 270.0))
    assert custom.targets_deg == (45.0, 315.0) and custom.coils == ((4,), ())


def test_every_coil_on_the_way_goes_the_short_way() -> None:
    assert coils_on_the_way(90.0, 157.5) == (8, 9, 10, 11, 12, 13, 14)
    assert coils_on_the_way(270.0, 202.5) == (24, 23, 22, 21, 20, 19, 18)
    assert coils_on_the_way(337.5, 22.5) == (30, 31, 0, 1, 2)


def test_settle_needs_the_whole_hold_time_inside_the_band() -> None:
    st = SettleTracker((157.5, 202.5), tol_deg=0.573, hold_s=0.3)
    assert not st.update(0.0, (157.4, 202.6))
    assert not st.update(0.2, (157.4, 202.6))
    assert not st.update(0.25, (158.2, 202.6))  # left the band: start again
    assert not st.update(0.3, (157.5, 202.5))
    assert st.update(0.6, (157.5, 202.5))


def test_progress() -> None:
    assert progress_pct((90.0, 270.0), (157.5, 202.5), (90.0, 270.0)) == 0
    assert progress_pct((90.0, 270.0), (157.5, 202.5), (123.75, 236.25)) == 50
    assert progress_pct((90.0, 270.0), (157.5, 202.5), (157.5, 202.5)) == 100


def test_max_coils_on_keeps_the_coils_nearest_each_magnet() -> None:
    lim = CoilLimiter()
    request = [0.0] * 32
    for c in (9, 10, 11, 12, 13, 14):
        request[c] = 10.0
    for c in (23, 22, 21, 20, 19, 18):
        request[c] = -10.0
    out = lim.select(request, (90.0, 270.0), 4)
    assert {i for i, c in enumerate(out) if c} == {9, 10, 22, 23}
    assert out[9] == 10.0 and out[23] == -10.0
    assert lim.select(out, (90.0, 270.0), 4) == out  # within the limit: unchanged


def test_on_time_and_pwm_duty_limits() -> None:
    lim = CoilLimiter()
    currents = [0.0] * 32
    currents[5] = 10.0
    t, event = 0.0, None
    while event is None and t < 6.0:
        t += 0.001
        event = lim.account(t, 0.001, currents, window_s=10.0, duty_limit=1.0, max_on_s=5.0, i_max_a=10.0)
    assert event is not None and event.kind == "on_time" and event.coil == 5
    assert t == pytest.approx(5.0, abs=0.002)
    # a 2 A hold is a 20 % PWM duty: within a 50 % limit for ever, over it for a 10 % limit
    lim = CoilLimiter()
    currents[5] = 2.0
    events = []
    for k in range(1, 12001):
        events.append(lim.account(k * 0.001, 0.001, currents, window_s=10.0, duty_limit=0.5, max_on_s=60.0,
                                  i_max_a=10.0))
    assert not any(events)
    lim = CoilLimiter()
    t, event = 0.0, None
    while event is None and t < 12.0:
        t += 0.001
        event = lim.account(t, 0.001, currents, window_s=10.0, duty_limit=0.1, max_on_s=60.0, i_max_a=10.0)
    assert event is not None and event.kind == "duty" and t == pytest.approx(5.0, abs=0.25)
