"""Self-check of the identification: runs of the simulated driver with known perturbed parameters
(mu = 0.08, b = 0.2, force scale 0.8, gate latency 2 ms; pendulum 0.2 m, damping ratio 0.08) are identified
within 5% of the truth, starting from the default config (mu 0.05, b 0.15, force scale 1, latency 0.2 ms,
pendulum 0.15 m, 0.05). The pendulum's damping ratio is the exception: a run of about one second holds
barely one swing of the 0.9 s pendulum, which pins it to about +-20% (its confidence interval says so)."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
from pathlib import Path

import pytest
from analysis_helpers import (
    OPEN_LOOP_RMS_MS,
    SIM_GATE_STAMP_S,
    SIM_SYSTEMATIC_REL,
    TRUTH,
    TRUTH_PARAMS,
    record_run,
    write_config,
)
from emass.analysis.fit import FitError, config_toml, fit_runs, parse_param_names, write_config_toml
from emass.analysis.resim import ModelParams
from emass.analysis.runlog import load_runs
from emass.bench.cli import main
from emass.sim_backend.physics.config import load_config

ALL = ("mu", "b", "force_scale", "gate_latency_s", "pivot_to_cog_m", "tilt_damping_ratio")


def _runs(recs: list[dict]) -> list:
    return [r for rec in recs for r in load_runs(rec["log"])]


def test_self_check_identifies_the_perturbed_parameters_within_5_percent(
        truth_runs: tuple[Path, Path, list[dict], list[dict]], tmp_path: Path) -> None:
    data, _, fit_recs, held_recs = truth_runs
    start = ModelParams.from_config(load_config())
    for n in ALL:  # the start is far from the truth
        assert abs(getattr(start, n) / TRUTH_PARAMS[n] - 1) > 0.2
    result = fit_runs(_runs(fit_recs), ALL, validation=_runs(held_recs), jackknife=False)
    for n in ALL:
        rel = 0.15 if n == "tilt_damping_ratio" else 0.05
        assert result.values[n] == pytest.approx(TRUTH_PARAMS[n], rel=rel), (n, result.values[n])
        assert result.stderr[n] is not None and result.ci95[n] is not None
    assert result.success
    # the fit explains the runs to the open loop's spread (analysis_helpers), the tilt to the IMU noise
    for m in result.fit_runs:
        assert m.missing == 0 and m.extra == 0 and m.gate_rms_ms < OPEN_LOOP_RMS_MS
        assert m.tilt_rms_deg is not None and m.tilt_rms_deg < 0.07
    # held-out: a run the fit never saw is predicted much better with the fitted parameters
    (before,), (after,) = result.validation_initial, result.validation_runs
    assert after.missing == 0 and after.extra == 0
    assert after.gate_rms_ms < OPEN_LOOP_RMS_MS
    assert before.missing + before.extra > 0 or before.gate_rms_ms > 10 * after.gate_rms_ms
    # the fitted config is one the simulation and the bench accept: run the simulated driver with it
    out = write_config_toml(result, tmp_path / "fitted.toml", ["self-check"])
    cfg = load_config(out)
    assert cfg.mechanics.force_scale == pytest.approx(result.values["force_scale"])
    assert cfg.sensors.gate_latency_s == pytest.approx(result.values["gate_latency_s"])
    rec = record_run(tmp_path / "data", "2", "improved", 3, out)
    assert rec["status"] == "success"


@pytest.mark.slow
def test_self_check_confidence_intervals_cover_the_truth(
        truth_runs: tuple[Path, Path, list[dict], list[dict]]) -> None:
    _, _, fit_recs, _ = truth_runs
    result = fit_runs(_runs(fit_recs), ALL, jackknife=True)
    for n in ALL:
        lo, hi = result.ci95[n]
        # widened by the simulated board's systematic part (analysis_helpers)
        slack = SIM_GATE_STAMP_S if n == "gate_latency_s" else SIM_SYSTEMATIC_REL * TRUTH_PARAMS[n]
        assert lo - slack <= TRUTH_PARAMS[n] <= hi + slack, (n, result.ci95[n])
        # and the intervals are informative (the damping ratio: see the module docstring)
        width = 0.5 if n == "tilt_damping_ratio" else 0.1  # within +-5% of the value
        assert hi - lo < width * TRUTH_PARAMS[n], (n, result.ci95[n])


def test_self_check_pendulum_confidence_intervals_cover_the_truth(
        truth_runs: tuple[Path, Path, list[dict], list[dict]]) -> None:
    """TILT_SAMPLE as the rig's: the accelerometer reading of the instant the firmware reads it."""
    _, _, fit_recs, _ = truth_runs
    result = fit_runs(_runs(fit_recs), ALL, jackknife=True)
    for n in ("pivot_to_cog_m", "tilt_damping_ratio"):
        lo, hi = result.ci95[n]
        assert lo <= TRUTH_PARAMS[n] <= hi, (n, result.ci95[n])


def test_parameter_names_are_checked() -> None:
    assert parse_param_names("mu, b,mu") == ("mu", "b")
    with pytest.raises(FitError, match="unknown fit parameter 'friction'"):
        parse_param_names("mu,friction")
    with pytest.raises(FitError, match="no parameter to fit"):
        parse_param_names(" , ")


def test_fit_refuses_runs_without_data() -> None:
    with pytest.raises(FitError, match="no run to fit"):
        fit_runs([], ("mu",))


def test_config_toml_round_trips() -> None:
    cfg = load_config().replace(**{"mechanics.friction_coefficient": 0.0731, "drive.coupling": "paper"})
    import tomllib

    from emass.sim_backend.physics.config import from_dict

    back = from_dict(tomllib.loads(config_toml(cfg, ["a header"])))
    assert back == cfg


@pytest.mark.slow
def test_a_long_session_is_identified_with_the_re_anchored_replay(tmp_path: Path) -> None:
    """The four-scenario plan in one session (8 runs, the magnets carried from run to run) with the
    perturbed parameters: fitted with ``replay="anchored"`` (latency from the first run, open loop), every
    parameter within 5% and every later run explained to the gates' jitter, which the open-loop replay
    cannot do there (~35 s CPU)."""
    cfg = write_config(tmp_path / "truth.toml", TRUTH)
    plan = Path(__file__).resolve().parents[1] / "data" / "plans" / "four_scenarios.toml"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["plan", str(plan), "--port", f"sim://?clock=virtual&seed=3&config={cfg}", "--data-dir",
                   str(tmp_path / "d"), "--no-rrd", "--json"])
    assert rc == 0
    runs = load_runs(json.loads(buf.getvalue())["log"])
    assert len(runs) == 8
    names = ("mu", "b", "force_scale", "gate_latency_s")
    result = fit_runs(runs, names, replay="anchored", jackknife=False)
    for n in names:
        assert result.values[n] == pytest.approx(TRUTH_PARAMS[n], rel=0.05), (n, result.values[n])
    assert [s["replay"] for s in result.stages] == ["open_loop", "anchored"]
    assert result.stages[0]["runs"] == 1  # only the session's first run starts from rest
    for m in result.fit_runs:
        assert m.missing == 0 and m.extra == 0 and m.gate_rms_ms < 0.3, m


def test_anchored_fit_of_the_latency_needs_a_run_from_rest(nominal_runs: tuple[Path, list[dict]]) -> None:
    _, recs = nominal_runs
    run = _runs(recs[:1])[0]
    # a run whose segment had coils on before it (a later run of a plan)
    late = dataclasses.replace(run, run_start_s=run.coil_t_s[-1] + 1e-3)
    with pytest.raises(FitError, match="starts from rest"):
        fit_runs([late], ("gate_latency_s",), replay="anchored", jackknife=False)
    with pytest.raises(FitError, match="unknown replay"):
        fit_runs([run], ("mu",), replay="closed")
