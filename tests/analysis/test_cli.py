"""`emass analyze`, `emass fit` and `emass summary` on runs made by `emass run` against the simulated coil
driver."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest
from analysis_helpers import ANCHORED_RMS_MS, OPEN_LOOP_RMS_MS, SIM_GATE_STAMP_S, TRUTH, write_config
from emass.bench.cli import main
from emass.sim_backend.physics.config import load_config

RERUN = shutil.which("rerun") or str(Path(__import__("sys").executable).with_name("rerun"))


def test_analyze_writes_metrics_report_and_rrd(
    nominal_runs: tuple[Path, list[dict]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data, runs = nominal_runs
    out = tmp_path / "out"
    # one run by catalogue number, one by its log file
    rc = main(["analyze", "1", runs[1]["log"], "--out", str(out), "--data-dir", str(data)])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "MOTOR_II" in text and "MOTOR_I " in text
    metrics = json.loads((out / "metrics.json").read_text())
    assert [m["run"]["run_id"] for m in metrics["runs"]] == [runs[0]["run_id"], runs[1]["run_id"]]
    for m in metrics["runs"]:
        assert m["gates"]["matched"] == m["gates"]["measured"] > 20
        assert m["gates"]["time_error"]["rms_ms"] < ANCHORED_RMS_MS
        assert len(m["gates"]["per_gate"]) > 4
        assert m["final_angles"]["simulated_deg"] and m["final_angles"]["measured_deg"]
        assert m["cog"]["rms_mm"] < 0.5 and m["tilt"]["samples"] > 10
    for m, rec in zip(metrics["runs"], runs, strict=True):
        assert m["run"]["status"] == rec["status"] and m["settle"]["measured_s"] == rec["settle_time_s"]
        if rec["status"] == "success":
            # the device judges on its gate estimates, the replay on true angles: close, not equal (a replay
            # still in the band when the session's ESTOP ended the run is "cut": no simulated time)
            st = m["settle"]
            assert st["simulated_s"] is not None or st["device_rule"]["simulated_status"].startswith("cut")
            if st["simulated_s"] is not None:
                assert abs(st["simulated_s"] - rec["settle_time_s"]) < 0.3
    html = (out / "report.html").read_text()
    assert html.count("<img") == len(metrics["files"]["plots"]) >= 8
    for p in metrics["files"]["plots"]:
        assert Path(p).stat().st_size > 10_000
    rrd = Path(metrics["files"]["rrd"])
    assert rrd.stat().st_size > 10_000
    res = subprocess.run([RERUN, "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr


def test_fit_cli_writes_a_config_the_simulation_loads(
    truth_runs: tuple[Path, Path, list[dict], list[dict]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data, _, fit_recs, held_recs = truth_runs
    # start from a config with the true mechanics and the default latency: only the latency is to find
    start = write_config(tmp_path / "start.toml", {"mechanics": TRUTH["mechanics"]})
    out = tmp_path / "fitted.toml"
    rc = main(
        [
            "fit",
            *[r["run_id"][:8] for r in fit_recs[:2]],
            fit_recs[2]["log"],
            "--validate",
            held_recs[0]["log"],
            "--params",
            "gate_latency_s",
            "--config",
            str(start),
            "--out",
            str(out),
            "--data-dir",
            str(data),
        ]
    )
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "gate_latency_s" in text and "held-out, fitted" in text
    cfg = load_config(out)
    assert abs(cfg.sensors.gate_latency_s - TRUTH["sensors"]["gate_latency_s"]) <= SIM_GATE_STAMP_S
    # everything else is the start config's
    assert cfg.mechanics.force_scale == TRUTH["mechanics"]["force_scale"]
    assert cfg.sensors.pivot_to_cog_m == load_config().sensors.pivot_to_cog_m
    report = json.loads(out.with_suffix(".fit.json").read_text())
    assert set(report["params"]) == {"gate_latency_s"}
    lo, hi = report["params"]["gate_latency_s"]["ci95"]
    assert lo - SIM_GATE_STAMP_S <= TRUTH["sensors"]["gate_latency_s"] <= hi + SIM_GATE_STAMP_S
    assert len(report["fit_runs"]) == 3 and len(report["validation_runs"]) == 1
    assert report["validation"]["fitted"][0]["gate_rms_ms"] < OPEN_LOOP_RMS_MS
    assert "gate_latency_s" in out.read_text().splitlines()[2]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["analyze", "/nonexistent/x.emlog", "--out", "OUT"], "does not exist"),
        (["analyze", "9999", "--out", "OUT"], "no run '9999'"),
        (["fit", "1", "--params", "mu,nu", "--out", "OUT/f.toml"], "unknown fit parameter 'nu'"),
        (["analyze", "1", "--out", "OUT", "--config", "/nonexistent.toml"], "does not exist"),
        (["summary", "--scenario", "V"], "unknown scenario"),
    ],
)
def test_bad_arguments_give_one_clear_error(
    argv: list[str],
    message: str,
    nominal_runs: tuple[Path, list[dict]],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    data, _ = nominal_runs
    argv = [a.replace("OUT", str(tmp_path / "o")) for a in argv] + ["--data-dir", str(data)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("emass: error:") and message in err, err


def test_summary_filters_by_scenario_backend_status_and_date(
    nominal_runs: tuple[Path, list[dict]], capsys: pytest.CaptureFixture[str]
) -> None:
    data, runs = nominal_runs
    assert main(["summary", "--data-dir", str(data), "--json"]) == 0
    groups = json.loads(capsys.readouterr().out)
    ok = [int(r["status"] == "success") for r in runs]
    assert {(g["scenario"], g["law"], g["runs"], g["success"]) for g in groups} == {
        (2, "IMPROVED", 1, ok[0]),
        (1, "EQ13", 1, ok[1]),
    }
    assert main(["summary", "--data-dir", str(data), "--scenario", "II", "--runs", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["scenario"] for r in rows] == [2] and rows[0]["status"] == "success"
    assert (
        main(
            [
                "summary",
                "--data-dir",
                str(data),
                "--status",
                "success",
                "--backend",
                "sim",
                "--runs",
                "--json",
            ]
        )
        == 0
    )
    want = [s for s, r in zip((2, 1), runs, strict=True) if r["status"] == "success"]
    assert [r["scenario"] for r in json.loads(capsys.readouterr().out)] == want
    assert main(["summary", "--data-dir", str(data), "--backend", "emu", "--runs", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == []
    assert main(["summary", "--data-dir", str(data), "--until", "2000-01-01"]) == 0
    assert "no runs match" in capsys.readouterr().out
    assert main(["summary", "--data-dir", str(data), "--since", "2000-01-01"]) == 0
    assert "IMPROVED" in capsys.readouterr().out


def test_analyze_a_plan_of_the_four_scenarios(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The four malfunctions and the returns to neutral in one session (what a demo or a lab plan makes):
    one replay of the whole link segment carries the magnets from run to run."""
    plan = Path(__file__).resolve().parents[1] / "data" / "plans" / "four_scenarios.toml"
    data = tmp_path / "data"
    assert main(["plan", str(plan), "--port", "sim://?clock=virtual&seed=1", "--data-dir", str(data),
                 "--no-rrd", "--json"]) in (0, 1)
    log = json.loads(capsys.readouterr().out)["log"]
    out = tmp_path / "out"
    assert main(["analyze", log, "--out", str(out), "--no-rrd", "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    assert metrics["replay"] == "anchored" and len(metrics["runs"]) >= 4
    scenarios = [m["run"]["scenario"] for m in metrics["runs"]]
    assert scenarios[:4] == ["MOTOR_I", "NEUTRAL", "MOTOR_II", "NEUTRAL"]
    for m in metrics["runs"]:
        # re-anchored at every measured edge, the replay cannot drift away over the session: every edge
        # is predicted, each from the state at the one before (the error includes two edges' jitter)
        g = m["gates"]
        assert g["missing"] == 0 and g["extra"] == 0 and g["matched"] == g["measured"] > 0, m["run"]
        assert g["time_error"]["rms_ms"] < 1.0
        # settle, like for like: a run the device settled has a simulated value by its rule, or is "cut"
        # (the replay entered the band later and the next run moved the magnets), and a band entry on both
        st = m["settle"]
        assert st["device_rule"]["measured_s"] == st["measured_s"] is not None
        status = st["device_rule"]["simulated_status"]
        assert status == "settled" or status.startswith("cut"), status
        assert (st["simulated_s"] is None) == status.startswith("cut")
        ent = st["entry_rule"]
        assert ent["measured_s"] == pytest.approx(st["measured_s"] - st["hold_s"])
        assert 0.0 < ent["simulated_s"] <= st["window_s"] and "difference_s" in ent, ent
    # the first run of the session, open loop: every edge, within the open loop's spread (later runs drift
    # apart, the replay being chaotic under the improved law's chattering)
    assert main(["analyze", log, "--out", str(tmp_path / "ol"), "--no-rrd", "--json", "--open-loop"]) == 0
    first = json.loads(capsys.readouterr().out)["runs"][0]["gates"]
    assert first["matched"] == first["measured"] and first["time_error"]["rms_ms"] < OPEN_LOOP_RMS_MS


def test_every_help_text_is_printed_as_written() -> None:
    """argparse %-formats argument help but not descriptions: a '%%' or a stray '%(' shows up verbatim."""
    import argparse

    from emass.bench.cli import build_parser

    def walk(p: argparse.ArgumentParser, path: str):  # noqa: ANN202 - a local generator
        yield path, p
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, sub in a.choices.items():
                    yield from walk(sub, f"{path} {name}")

    seen = []
    for path, p in walk(build_parser(), "emass"):
        text = p.format_help()
        seen.append(path)
        assert "%%" not in text and "%(" not in text, (path, [ln for ln in text.splitlines() if "%" in ln])
    assert {"emass analyze", "emass fit", "emass summary"} <= set(seen)
    fit = dict(walk(build_parser(), "emass"))["emass fit"].format_help()
    assert "95% confidence" in " ".join(fit.split())
