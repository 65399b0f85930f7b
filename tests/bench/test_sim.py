"""End to end against the simulated coil driver: in-process (lockstep, virtual clock) and over a pty."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from emass.bench.catalogue import Catalogue
from emass.bench.cli import main
from emass.bench.log import LogReader, verify
from emass.bench.tables import read_tables

PLAN = Path(__file__).resolve().parents[1] / "data" / "plans" / "four_scenarios.toml"
TABLE2 = {1: (157.5, 202.5), 2: (247.5, 292.5), 3: (22.5, 337.5), 4: (67.5, 112.5), 5: (90.0, 270.0)}


def _check_plan_output(out: dict, data_dir: Path) -> None:
    runs = out["runs"]
    assert out["stopped"] is None and out["succeeded"] == len(runs) == 8
    cat = Catalogue(data_dir, readonly=True)
    for r in runs:
        row = cat.get_run(r["run_id"])
        assert row.status == "success" and row.plan == "four malfunction scenarios"
        want = TABLE2[row.scenario]
        got = (row.final_angle1_deg, row.final_angle2_deg)
        tol = row.start["params"]["SETTLE_TOL_DEG"] + 0.01
        assert abs(got[0] - want[0]) <= tol and abs(got[1] - want[1]) <= tol, (row.scenario, got)
        assert row.settle_time_s is not None and 0 < row.settle_time_s < 30
    # the CoG moves away from the failed motor (eqs. 1-2): motor I at 0 deg -> CoG towards -y
    first = cat.get_run(runs[0]["run_id"])
    assert first.scenario == 1 and first.cog_y_m < -0.004 and abs(first.cog_x_m) < 1e-3
    assert verify(out["log"]).ok


def test_plan_of_the_four_scenarios_in_process(data_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["plan", str(PLAN), "--port", "sim://?clock=virtual&seed=1", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0, out
    _check_plan_output(out, data_dir)
    log = out["log"]
    tables = read_tables(log)
    assert len(tables["scenario_results"]) == 8
    assert len(tables["gate_events"]) > 50 and len(tables["coil_states"]) > 50
    assert tables["link_stats"]["frames_lost"].max() == 0
    assert Path(log).with_suffix(".rrd").stat().st_size > 10_000
    # the clock mapping is stored with every run
    stops = [ev for _, ev in LogReader(log).events("run_stop")]
    assert all(ev["clock_map"]["samples"] > 10 for ev in stops)


@pytest.fixture
def sim_pty() -> str:
    proc = subprocess.Popen([sys.executable, "-m", "emass", "sim", "serve", "--pty", "--seed", "5"],
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    path = proc.stdout.readline().strip()
    assert path.startswith("/dev/"), path
    yield path
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()


def test_scenario_and_neutral_over_a_pty(sim_pty: str, data_dir: Path, tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    plan = tmp_path / "two.toml"
    plan.write_text('name = "pty"\n[defaults]\nlaw = "improved"\n[[step]]\nscenario = 2\n[[step]]\n'
                    'scenario = "neutral"\n')
    rc = main(["plan", str(plan), "--port", sim_pty, "--json", "--no-rrd"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0, out
    assert [r["status"] for r in out["runs"]] == ["success", "success"]
    cat = Catalogue(data_dir, readonly=True)
    row = cat.get_run(out["runs"][0]["run_id"])
    assert row.port == sim_pty and row.backend == "SIMULATED"
    assert abs(row.final_angle1_deg - 247.5) < 1 and abs(row.final_angle2_deg - 292.5) < 1


def test_kill_9_mid_run_then_verify_and_recover(data_dir: Path) -> None:
    """`emass run` killed with SIGKILL in the middle of a run: the log stays readable and repairable."""
    env = {**os.environ, "EMASS_DATA_DIR": str(data_dir)}
    proc = subprocess.Popen([sys.executable, "-m", "emass", "run", "1", "--law", "stepping", "--no-rrd",
                             "--port", "sim://?clock=wall&seed=2"], env=env, stderr=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    row = None
    while time.monotonic() < deadline and row is None:
        time.sleep(0.2)
        try:
            rows = Catalogue(data_dir, readonly=True).list_runs()
        except Exception:  # noqa: BLE001 - the catalogue is created by the child: not there yet
            continue
        row = rows[0] if rows else None
    assert row is not None, "the run never started"
    time.sleep(1.0)  # in the middle of the stepping law's coil-by-coil motion (1 s per coil)
    assert proc.poll() is None
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    log = Path(row.log_path)
    rep = verify(log)
    assert rep.ok or rep.torn_tail, rep.problem
    assert rep.records > 50
    rc = main(["log", "verify", str(log)])
    assert rc == (0 if rep.ok else 1)
    assert main(["log", "recover", str(log)]) == 0
    assert main(["log", "verify", str(log)]) == 0
    names = [ev["event"] for _, ev in LogReader(log).events()]
    assert "run_start" in names and "run_stop" not in names  # killed: the stop record never came
    assert len(read_tables(log)["coil_states"]) > 0
