"""The open-loop replay reproduces runs of the simulated driver: every gate edge, the tilt, the CoG."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from analysis_helpers import ANCHORED_RMS_MS, OPEN_LOOP_RMS_MS, record_run, write_config
from emass.analysis.compare import compare_run
from emass.analysis.errors import RunDataError
from emass.analysis.resim import ModelParams, Resimulator
from emass.analysis.runlog import load_runs
from emass.sim_backend.physics.config import load_config

# The simulated driver is the firmware against the plant in a co-simulation: the plant is advanced in windows
# cut where the firmware switched a coil and where the co-simulation's windows end, the replay in intervals
# between the logged coil changes. The same kernel on two partitions of the time line: at a magnet's
# breakaway and reversals (stick-slip) the fixed step's error depends on the partition, by up to tens of
# microseconds per edge, and under the improved law's 1 ms switching the open-loop replay amplifies that
# into a sub-millisecond spread late in a run. Re-anchored at every measured edge (the comparison's default)
# each edge is predicted from the one before: the error is the gates' jitter (+-50 us uniform, default.toml,
# for both edges), the firmware's 20 us gate sampling and one passage of that spread.


def test_replay_of_a_nominal_run_matches_every_gate_edge(nominal_runs: tuple[Path, list[dict]]) -> None:
    _, runs = nominal_runs
    for rec in runs:
        run = load_runs(rec["log"])[0]
        open_loop = compare_run(run, Resimulator().simulate(run, anchored=False)).as_dict()["gates"]
        assert open_loop["measured"] > 20
        assert open_loop["matched"] >= 0.9 * open_loop["measured"]
        assert open_loop["time_error"]["rms_ms"] < OPEN_LOOP_RMS_MS
        c = compare_run(run, Resimulator().simulate(run))
        d = c.as_dict()
        assert d["gates"]["missing"] == 0 and d["gates"]["extra"] == 0
        err = d["gates"]["time_error"]
        assert err["rms_ms"] < ANCHORED_RMS_MS and abs(err["mean_ms"]) < 0.3, err
        # tilt: IMU noise 0.05 deg, bias (0.1, -0.1) deg in default.toml
        assert max(d["tilt"]["rms_deg"]) < 0.07
        assert d["tilt"]["bias_deg"] == pytest.approx([0.1, -0.1], abs=0.03)
        assert d["cog"]["rms_mm"] < 0.5


def test_replay_without_jitter_agrees_to_the_firmware_s_gate_sampling(tmp_path: Path) -> None:
    cfg = write_config(tmp_path / "nojitter.toml", {"sensors": {"gate_jitter_s": 0.0, "imu_noise_deg": 0.0,
                                                                "imu_bias_deg": [0.0, 0.0]}})
    rec = record_run(tmp_path / "data", "3", "improved", 4, cfg)
    run = load_runs(rec["log"])[0]
    c = compare_run(run, Resimulator(load_config(cfg)).simulate(run))
    err = c.match.errors_s(run, c.trace)
    assert len(err) == len(run.gate_t_s) > 20
    # the firmware sees a gate at its next 20 us sample; the rest is the two partitions' step error (above)
    assert np.median(np.abs(err)) <= 15e-6 and np.percentile(np.abs(err), 90) <= 60e-6, err
    # tilt: the linearised, exactly discretised pendulum vs the plant's nonlinear one, both noise-free (the
    # wire carries centidegrees): ~0.01 deg at the ~4 deg swing of a scenario; and the simulated board's
    # accelerometer holds the plant's state of up to 5 ms before the firmware reads it (the co-simulation
    # feeds it every 5 ms, the firmware reads every 5 ms on its own schedule), 0.16 deg at the swing's
    # fastest (31 deg/s) for 5 ms, about 2 ms on average
    assert max(c.tilt["measured_range_deg"]) > 3.0
    assert max(c.tilt["max_abs_deg"]) < 0.16


def test_a_perturbed_model_is_seen_in_the_metrics(nominal_runs: tuple[Path, list[dict]]) -> None:
    run = load_runs(nominal_runs[1][0]["log"])[0]
    rs = Resimulator()
    good = compare_run(run, rs.simulate(run, anchored=False)).gate_stats["time_error"]["rms_ms"]
    bad_trace = rs.simulate(run, rs.base.with_values(force_scale=0.9), anchored=False)
    bad = compare_run(run, bad_trace).as_dict()["gates"]
    assert bad["missing"] + bad["extra"] > 0 or bad["time_error"]["rms_ms"] > 20 * good


def test_latency_shifts_every_predicted_edge(nominal_runs: tuple[Path, list[dict]]) -> None:
    run = load_runs(nominal_runs[1][0]["log"])[0]
    rs = Resimulator()
    a = rs.simulate(run, with_tilt=False, anchored=False)
    b = rs.simulate(run, rs.base.with_values(gate_latency_s=rs.base.gate_latency_s + 0.001), with_tilt=False,
                    anchored=False)
    assert len(a.edge_t_s) == len(b.edge_t_s)
    assert np.allclose(b.edge_t_s - a.edge_t_s, 0.001, atol=1e-12)


def test_debounce_drops_glitch_pairs() -> None:
    t = np.array([0.0, 0.0001, 0.01, 0.02, 0.0201])
    gate = np.array([3, 3, 3, 5, 4])
    keep = Resimulator.debounce(t, gate, np.zeros(5, bool), np.zeros(5, int), 0.0002)
    assert keep.tolist() == [False, False, True, True, True]


def test_bad_inputs_name_what_is_wrong(tmp_path: Path, nominal_runs: tuple[Path, list[dict]]) -> None:
    with pytest.raises(RunDataError, match="does not exist"):
        load_runs(tmp_path / "none.emlog")
    with pytest.raises(RunDataError, match="no run with id 'ffffffff'"):
        load_runs(nominal_runs[1][0]["log"], ["ffffffff"])
    with pytest.raises(Exception, match="unknown model parameter 'nu'"):
        ModelParams().with_values(nu=1.0)
    run = load_runs(nominal_runs[1][0]["log"])[0]
    with pytest.raises(RunDataError, match="nothing to re-simulate"):
        Resimulator().integrate(run.coil_t_s, run.coil_a, 1.0, 0.5, run.initial_deg, ModelParams())


def test_fast_log_reader_agrees_with_the_bench_tables(nominal_runs: tuple[Path, list[dict]]) -> None:
    from emass.analysis.runlog import _TABLES, read_log_tables
    from emass.bench.tables import read_tables

    for rec in nominal_runs[1]:
        fast = read_log_tables(rec["log"])
        ref = read_tables(rec["log"], tables=_TABLES)
        for name in _TABLES:
            a, b = fast[name], ref[name]
            assert len(a) == len(b) > 0 or name == "faults", name
            for col in a.columns:
                if col == "fields":
                    continue
                # NaN == NaN here
                same = [x == y or (x != x and y != y) for x, y in zip(a[col], b[col], strict=True)]
                assert all(same), (name, col)


def test_a_synthetic_log_is_replayed_edge_for_edge(tmp_path: Path) -> None:
    from emass.analysis.synth import write_synthetic_log

    info = write_synthetic_log(tmp_path / "synth.emlog", 20.0, seed=3)
    assert info.tilt_samples > 1900 and info.gate_events > 200
    (run,) = load_runs(info.path)
    assert run.run_id == info.run_id and len(run.gate_t_s) == info.gate_events
    d = compare_run(run, Resimulator().simulate(run, anchored=False)).as_dict()
    assert d["gates"]["matched"] >= info.gate_events - 2  # the generator's jitter can flip a debounce
    assert d["gates"]["time_error"]["rms_ms"] < 0.04
    assert max(d["tilt"]["rms_deg"]) < 0.07
