"""Clock mapping, run catalogue, interlocks and the plan parser (the parts that need no device)."""

from __future__ import annotations

import random
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest
from emass.bench.catalogue import Catalogue
from emass.bench.clockmap import ClockEstimator, DeviceTimeUnwrapper
from emass.bench.errors import CatalogueError, PlanError
from emass.bench.interlocks import CoilThermalModel, InterlockConfig, Interlocks
from emass.bench.mechanism import cog_m
from emass.bench.plan import ScenarioStep, WaitStep, load_plan, parse_plan
from emass.protocol.errors import ConfigError
from emass.protocol.messages import (
    CoilState,
    ControlLaw,
    GateEvent,
    MagnetState,
    Scenario,
    TiltSample,
)

# ---------------------------------------------------------------- clock mapping


def test_unwrap_across_the_u32_wrap_and_small_reordering() -> None:
    u = DeviceTimeUnwrapper()
    start = 2**32 - 1000
    assert u.unwrap(start) == start
    assert u.unwrap(500) == 2**32 + 500  # wrapped forwards by 1500 µs
    assert u.unwrap(2**32 - 10) == 2**32 - 10  # a slightly older frame maps back, not 71 min ahead
    assert u.unwrap(2000) == 2**32 + 2000


@pytest.mark.parametrize("drift_ppm", [-80.0, 0.0, 120.0])
def test_clock_estimate_recovers_offset_and_drift(drift_ppm: float) -> None:
    rng = random.Random(1)
    est = ClockEstimator()
    u = DeviceTimeUnwrapper()
    raw0 = 2**32 - 3_000_000  # the counter wraps 3 s into the run
    min_delay = 0.004
    for i in range(6000):  # 60 s at 100 Hz
        dev = u.unwrap((raw0 + i * 10_000) & 0xFFFFFFFF)
        host = 50.0 + (dev - raw0) * 1e-6 * (1 + drift_ppm * 1e-6) + min_delay + rng.expovariate(1 / 0.002)
        est.add(dev, host)
    m = est.mapping()
    assert m is not None and m.samples == 6000
    assert abs(m.drift_ppm - drift_ppm) < 20
    # mapped to the send time up to the smallest delay seen (lower envelope), within a millisecond
    dev_mid = raw0 + 3000 * 10_000
    true_send = 50.0 + 3000 * 0.01 * (1 + drift_ppm * 1e-6)
    assert abs(m.host_s(dev_mid) - (true_send + min_delay)) < 1e-3
    assert abs(m.device_us(m.host_s(dev_mid)) - dev_mid) <= 1


# ---------------------------------------------------------------- catalogue


def _begin(cat: Catalogue, run_id: str) -> int:
    return cat.begin_run(run_id=run_id, session_id="s1", kind="scenario", started_wall="2026-01-01T00:00:00Z",
                         log_path="/x.emlog", log_offset_start=16, start={"params": {"I_MAX_A": 10.0}},
                         scenario=1, law=13)


def test_catalogue_round_trip_and_lookup(tmp_path: Path) -> None:
    cat = Catalogue(tmp_path)
    n1 = _begin(cat, "aaaa1111-0000-0000-0000-000000000000")
    n2 = _begin(cat, "aaaa2222-0000-0000-0000-000000000000")
    cat.finish_run("aaaa1111-0000-0000-0000-000000000000", status="success", reason="settled",
                   stopped_wall="2026-01-01T00:00:05Z", log_offset_end=999, stop={"x": 1},
                   results={"settle_time_s": 1.25, "cog_x_m": 0.001})
    assert cat.get_run(str(n1)).settle_time_s == 1.25
    assert cat.get_run("aaaa1111").status == "success"
    assert cat.get_run("aaaa2222-0000").number == n2
    with pytest.raises(CatalogueError, match="ambiguous"):
        cat.get_run("aaaa")
    with pytest.raises(CatalogueError, match="no run"):
        cat.get_run("bbbb")
    with pytest.raises(CatalogueError, match="status"):
        cat.finish_run("aaaa2222-0000-0000-0000-000000000000", status="ok", reason=None, stopped_wall="",
                       log_offset_end=0, stop={})
    assert [r.number for r in cat.list_runs()] == [n2, n1]
    assert sqlite3.connect(cat.path).execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_catalogue_readable_by_another_process_while_a_run_writes(tmp_path: Path) -> None:
    cat = Catalogue(tmp_path)
    _begin(cat, "cccc0000-0000-0000-0000-000000000000")
    code = ("import sys; from emass.bench.catalogue import Catalogue; "
            "c = Catalogue(sys.argv[1], readonly=True); print(c.get_run('cccc').status)")
    with cat._lock:  # hold the writer's connection busy in an open transaction meanwhile
        cat._db.execute("BEGIN IMMEDIATE")
        cat._db.execute("UPDATE runs SET reason='writing' WHERE number=1")
        out = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True,
                             timeout=60)
        cat._db.execute("COMMIT")
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "running"


def test_readonly_catalogue_missing_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(CatalogueError, match="no run catalogue"):
        Catalogue(tmp_path / "nowhere", readonly=True)


# ---------------------------------------------------------------- interlocks


def test_cog_matches_eqs_1_2() -> None:
    x, y = cog_m(90.0, 270.0)  # neutral: magnets opposite each other on the x axis
    assert abs(x) < 1e-12 and abs(y) < 1e-12
    x, y = cog_m(157.5, 202.5)  # Table 2 motor I: both near 180 deg
    assert abs(x) < 1e-12
    assert y == pytest.approx(2 * 0.04 * 0.2 * -0.9238795 / 2.58, rel=1e-6)


def test_tilt_interlock_and_its_explicit_disable() -> None:
    il = Interlocks(InterlockConfig(tilt_limit_deg=10))
    assert il.on_message(TiltSample(counter=0, device_time_us=0, roll_cdeg=999, pitch_cdeg=-999), 0.0) is None
    trip = il.on_message(TiltSample(counter=1, device_time_us=1, roll_cdeg=-1001, pitch_cdeg=0), 0.01)
    assert trip is not None and trip.name == "tilt" and "-10.01" in trip.reason
    off = Interlocks(InterlockConfig(tilt_limit_deg=10, disabled=frozenset({"tilt"})))
    assert off.on_message(TiltSample(counter=0, device_time_us=0, roll_cdeg=5000, pitch_cdeg=0), 0.0) is None
    with pytest.raises(ConfigError, match="unknown interlock"):
        InterlockConfig(disabled=frozenset({"tilt_x"}))


def test_stream_gap_interlock() -> None:
    il = Interlocks(InterlockConfig(max_stream_gap=3))
    assert il.on_message(GateEvent(counter=65534, device_time_us=0, gate=8, blocked=0), 0.0) is None
    assert il.on_message(GateEvent(counter=2, device_time_us=0, gate=8, blocked=0), 0.0) is None  # 3 lost
    trip = il.on_message(GateEvent(counter=7, device_time_us=0, gate=8, blocked=0), 0.0)
    assert trip is not None and trip.name == "stream_gap" and "lost 4" in trip.reason
    il.scenario_running = True
    il.expected_streams = {"TiltSample"}
    il.on_message(TiltSample(counter=0, device_time_us=0, roll_cdeg=0, pitch_cdeg=0), 1.0)
    assert il.poll(1.5) is None
    trip = il.poll(2.2)
    assert trip is not None and "no TiltSample" in trip.reason


def _coil(counter: int) -> CoilState:
    return CoilState(counter=counter, device_time_us=0, energised=1 << 4, current_ma=(10000,))


def _gate(counter: int) -> GateEvent:
    return GateEvent(counter=counter, device_time_us=0, gate=8, blocked=0)


def test_superseded_coil_states_do_not_trip_but_are_counted() -> None:
    """SPEC 3.2: a burst of superseded COIL_STATEs is a counter gap while the link's seq has none."""
    il = Interlocks(InterlockConfig(max_stream_gap=10))
    assert il.on_message(_coil(100), 0.0, seq=500) is None
    assert il.on_message(_coil(120), 0.01, seq=501) is None  # 19 counter values, no frame missing
    assert il.last_superseded is not None and il.last_superseded.count == 19
    assert il.on_message(_gate(0), 0.02, seq=502) is None and il.last_superseded is None
    assert il.on_message(_coil(123), 0.03, seq=503) is None
    acc = il.accounting
    assert acc.coil_states_superseded == 21 and acc.largest_superseded_burst == 19
    assert acc.coil_states_lost == 0 and acc.frames_lost == 0
    # without the frames' seq the link's losses are unknown: the gap is taken as superseded
    bare = Interlocks(InterlockConfig(max_stream_gap=10))
    bare.on_message(_coil(0), 0.0)
    assert bare.on_message(_coil(50), 0.1) is None and bare.accounting.coil_states_superseded == 49


def test_real_loss_trips_the_stream_gap_interlock() -> None:
    cfg = InterlockConfig(max_stream_gap=10)
    # a burst of lost frames on the link (whatever their types)
    il = Interlocks(cfg)
    il.on_message(_coil(0), 0.0, seq=65530)
    trip = il.on_message(_coil(12), 0.1, seq=7)  # seq wraps: 12 frames lost
    assert trip is not None and trip.name == "stream_gap"
    assert trip.reason == "the link lost 12 device frames at once (seq 65530 -> 7, limit 10)"
    # COIL_STATEs lost in small link bursts add up between two COIL_STATEs
    il = Interlocks(cfg)
    il.on_message(_coil(0), 0.0, seq=0)
    for k in range(1, 5):
        assert il.on_message(_gate(k), 0.01 * k, seq=4 * k) is None  # 3 frames lost before each
    trip = il.on_message(_coil(14), 0.1, seq=17)  # 13 counter values: 12 possibly lost, 1 superseded
    assert trip is not None and "CoilState stream lost 12 messages at once" in trip.reason
    assert il.accounting.coil_states_superseded == 1 and il.accounting.frames_lost == 12
    # GATE_EVENTs are never superseded: their counter gap is loss even when the seq shows none
    il = Interlocks(cfg)
    il.on_message(_gate(0), 0.0, seq=0)
    trip = il.on_message(_gate(12), 0.1, seq=1)
    assert trip is not None and "GateEvent stream lost 11 messages" in trip.reason
    # a switched-off interlock still counts
    off = Interlocks(InterlockConfig(max_stream_gap=10, disabled=frozenset({"stream_gap"})))
    off.on_message(_gate(0), 0.0, seq=0)
    assert off.on_message(_gate(1), 0.1, seq=50) is None and off.accounting.frames_lost == 49


def test_magnet_lost_interlock() -> None:
    il = Interlocks()
    il.on_message(MagnetState(counter=0, device_time_us=0, angle1_cdeg=9000, velocity1_ddeg_s=0,
                              angle2_cdeg=27000, velocity2_ddeg_s=0, flags=3), 0.0)
    assert il.on_message(GateEvent(counter=0, device_time_us=0, gate=7, blocked=1), 0.1) is None  # 84.4 deg
    trip = il.on_message(GateEvent(counter=1, device_time_us=0, gate=0, blocked=1), 0.1)  # 5.6 deg
    assert trip is not None and trip.name == "magnet_lost" and "gate 0" in trip.reason
    trip = il.on_message(MagnetState(counter=1, device_time_us=0, angle1_cdeg=9000, velocity1_ddeg_s=0,
                                     angle2_cdeg=27000, velocity2_ddeg_s=0, flags=0b0111), 0.2)
    assert trip is not None and "magnet 1" in trip.reason


def test_coil_thermal_model_and_interlock() -> None:
    cfg = InterlockConfig(coil_temp_limit_c=60)
    th = CoilThermalModel(cfg)
    th.set_currents(0.0, [10.0] + [0.0] * 31)
    th.advance(1.0)
    rise_1s = th.temps_c[0] - cfg.ambient_c
    # adiabatic start: dT/dt = I^2 R / C (about 1.5 K/s at 10 A for Table 1's coil)
    assert rise_1s == pytest.approx(100 * cfg.coil_resistance_ohm / cfg.coil_heat_capacity_j_k, rel=0.05)
    il = Interlocks(cfg)
    il.on_message(CoilState(counter=0, device_time_us=0, energised=1 << 4, current_ma=(10000,)), 0.0)
    assert il.poll(5.0) is None
    trip = il.poll(60.0)
    assert trip is not None and trip.name == "coil_temperature" and "coil 4" in trip.reason


# ---------------------------------------------------------------- plans

PLAN_DIR = Path(__file__).resolve().parents[1] / "data" / "plans"


def test_example_plan_parses() -> None:
    plan = load_plan(PLAN_DIR / "four_scenarios.toml")
    scen = [s for s in plan.steps if isinstance(s, ScenarioStep)]
    motors = [s.scenario for s in scen if s.scenario != Scenario.NEUTRAL]
    assert motors == [Scenario.MOTOR_I, Scenario.MOTOR_II, Scenario.MOTOR_III, Scenario.MOTOR_IV]
    assert all(s.law == ControlLaw.IMPROVED for s in scen)
    assert any(isinstance(s, WaitStep) for s in plan.steps)
    assert plan.run_count == len(scen)


@pytest.mark.parametrize("data, message", [
    ({"step": [{"scenario": 7}]}, "step 1 scenario: unknown scenario 7"),
    ({"step": [{"scenario": 1, "law": "eq14"}]}, "step 1 law: unknown control law"),
    ({"step": [{"scenario": 1, "lawz": 13}]}, "step 1: unknown key(s) lawz"),
    ({"step": [{"wait_s": -1}]}, "step 1 wait_s: must be a non-negative number"),
    ({"step": [{"scenario": 1}, {"set_params": {"I_MAX_A": 11}}]}, "step 2 set_params: parameter I_MAX_A"),
    ({"step": [{"scenario": 1}, {"set_params": {"I_MAXX": 1}}]}, "unknown parameter 'I_MAXX'"),
    ({"step": [{"scenario": "custom"}]}, "needs targets_deg"),
    ({"step": [{"scenario": 2, "targets_deg": [1, 2]}]}, "only for scenario = \"custom\""),
    ({"step": [{"scenario": "custom", "targets_deg": [10, 20], "coils1": [32]}]}, "outside 0..31"),
    ({"step": []}, "no [[step]]"),
    ({"version": 2, "step": [{"scenario": 1}]}, "version 2 is not supported"),
    ({"interlocks": {"disable": ["tilted"]}, "step": [{"scenario": 1}]}, "disable"),
    ({"step": [{"scenario": 1, "repeats": 0}]}, "repeats"),
    ({"step": [{"scenario": 1, "wait_s": 1}]}, "exactly one of"),
])
def test_bad_plans_say_what_and_where(data: dict, message: str) -> None:
    with pytest.raises(PlanError) as exc:
        parse_plan(data)
    assert message in str(exc.value)


def test_plan_file_errors(tmp_path: Path) -> None:
    with pytest.raises(PlanError, match="does not exist"):
        load_plan(tmp_path / "none.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[[step]\nscenario = 1\n")
    with pytest.raises(PlanError, match="not valid TOML"):
        load_plan(bad)
