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
from emass.bench.session import Session, SessionConfig
from emass.bench.tables import read_tables
from emass.protocol.messages import ControlLaw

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
    assert Path(log).with_suffix(".rrd").stat().st_size > 10_000
    # the clock mapping is stored with every run
    stops = [ev for _, ev in LogReader(log).events("run_stop")]
    assert all(ev["clock_map"]["samples"] > 10 for ev in stops)
    assert all(ev["law"] == 2 for ev in stops)  # the plan asks for the improved law; the device says so


def test_an_unimpaired_sim_link_loses_no_frames(data_dir: Path) -> None:
    """At 115200 baud the device's streams fit the link: no frame dropped on the device or lost."""
    cfg = SessionConfig(port="sim://?clock=virtual&seed=1", save_rrd=False, install_signal_handlers=False)
    with Session(cfg) as s:
        r = s.wait_for_run(s.start_scenario(1, ControlLaw.IMPROVED), 30.0)
        link = s.link_summary()
    assert r.status == "success", r.reason
    assert link["frames_lost"] == 0 and link["streams"]["GATE_EVENT"]["lost"] == 0, link


@pytest.mark.parametrize("scenario", [1, 2, 3, 4])
def test_improved_law_runs_on_sim_pass_the_stream_gap_interlock(scenario: int, data_dir: Path) -> None:
    """At 115200 baud, from power-on: the link's small losses and COIL_STATE counter gaps do not abort."""
    for seed in (1, 2, 3):
        url = f"sim://?clock=virtual&seed={seed}"
        with Session(SessionConfig(port=url, save_rrd=False, install_signal_handlers=False)) as s:
            r = s.wait_for_run(s.start_scenario(scenario, ControlLaw.IMPROVED), 30.0)
            coil = s.link_summary()["streams"]["COIL_STATE"]
        assert r.status == "success", (seed, r.reason)
        assert {"superseded", "largest_superseded_burst"} <= coil.keys()


HINT = (
    "; eq. 13 overruns its coil set in scenarios II and IV: the improved law (--law improved, "
    "the device default) settles them"
)


def _run_json(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, dict]:
    rc = main(["run", *argv, "--port", "sim://?clock=virtual&seed=1", "--json", "--no-rrd"])
    return rc, json.loads(capsys.readouterr().out)


def test_a_failed_run_names_the_fault_and_the_law_that_settles_it(
    data_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # a tight duty limit makes the device fault OVER_TEMPERATURE on the first coil eq. 13 holds on too long
    duty = ("--param", "COIL_DUTY_LIMIT=0.01", "--param", "DUTY_WINDOW_S=1")
    rc, res = _run_json(capsys, "2", "--law", "13", *duty)
    assert rc == 1 and res["status"] == "fail" and res["law"] == 13
    assert res["reason"].startswith("device fault OVER_TEMPERATURE on coil "), res["reason"]
    assert "(paper coil " in res["reason"] and res["reason"].endswith("; coils are off" + HINT)
    # the same fault under the improved law or in scenario I: no hint about eq. 13
    rc, res = _run_json(capsys, "1", "--law", "13", *duty)
    assert rc == 1 and res["reason"].startswith("device fault OVER_TEMPERATURE on coil ")
    assert res["reason"].endswith("; coils are off"), res["reason"]
    # eq. 13 overruns in IV: the device gives up at its scenario timeout
    rc, res = _run_json(capsys, "4", "--law", "13", "--param", "SCENARIO_TIMEOUT_S=2")
    assert rc == 1 and res["reason"] == "the scenario failed: TIMEOUT" + HINT, res["reason"]
    rows = Catalogue(data_dir, readonly=True).list_runs()
    assert [r.reason for r in rows][0] == res["reason"] and all(r.law == 13 for r in rows)


def test_the_catalogue_records_the_law_the_device_ran(
    data_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc, res = _run_json(capsys, "1")  # no --law: the device's CONTROL_LAW
    assert rc == 0 and res["law"] == 2, res
    row = Catalogue(data_dir, readonly=True).get_run(res["run_id"])
    assert row.law == 2 and row.start["scenario"]["law"] == "DEFAULT" and row.stop["law"] == 2
    assert main(["runs", "list"]) == 0
    assert " improved " in capsys.readouterr().out
    assert main(["runs", "show", res["run_id"]]) == 0
    assert "law                2 (improved)" in capsys.readouterr().out


@pytest.fixture
def sim_pty() -> str:
    proc = subprocess.Popen(
        [sys.executable, "-m", "emass", "sim", "serve", "--pty", "--seed", "5"],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    path = proc.stdout.readline().strip()
    assert path.startswith("/dev/"), path
    yield path
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()


def test_scenario_and_neutral_over_a_pty(
    sim_pty: str, data_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    plan = tmp_path / "two.toml"
    plan.write_text(
        # a loaded machine can starve the device process: allow 3 s of stream silence before tripping
        'name = "pty"\n[defaults]\nlaw = "improved"\n[interlocks]\nstream_silence_s = 3.0\n'
        '[[step]]\nscenario = 2\n[[step]]\nscenario = "neutral"\n'
    )
    # a generous device watchdog: this machine may be loaded, and the pty device runs on the wall clock
    rc = main(["plan", str(plan), "--port", sim_pty, "--json", "--no-rrd", "--param", "WATCHDOG_TIMEOUT_S=2"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err + captured.out
    out = json.loads(captured.out)
    assert [r["status"] for r in out["runs"]] == ["success", "success"]
    cat = Catalogue(data_dir, readonly=True)
    row = cat.get_run(out["runs"][0]["run_id"])
    assert row.port == sim_pty and row.backend == "SIMULATED"
    assert abs(row.final_angle1_deg - 247.5) < 1 and abs(row.final_angle2_deg - 292.5) < 1


def test_kill_9_mid_run_then_verify_and_recover(data_dir: Path) -> None:
    """`emass run` killed with SIGKILL in the middle of a run: the log stays readable and repairable."""
    env = {**os.environ, "EMASS_DATA_DIR": str(data_dir)}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "emass",
            "run",
            "1",
            "--law",
            "stepping",
            "--no-rrd",
            "--port",
            "sim://?clock=wall&seed=2",
            "--param",
            "WATCHDOG_TIMEOUT_S=2",
        ],
        env=env,
        stderr=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
    )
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


def test_tilt_interlock_trips_on_the_simulated_tilt(
    data_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The simulated IMU tilts as the CoG moves (eqs. 1-2): a low host-side limit aborts to coils-off."""
    rc = main(
        [
            "run",
            "1",
            "--law",
            "improved",
            "--port",
            "sim://?clock=virtual&seed=1",
            "--tilt-limit",
            "0.3",
            "--json",
            "--no-rrd",
        ]
    )
    res = json.loads(capsys.readouterr().out)
    assert rc == 1 and res["status"] == "abort"
    assert res["reason"].startswith("interlock tilt: ") and "beyond the limit of 0.3 deg" in res["reason"]
    names = [ev["event"] for _, ev in LogReader(res["log"]).events()]
    i = names.index("interlock_trip")
    assert names.index("run_stop") > i and "coils_off" in names[i:]


def test_manual_commands_and_monitor(data_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    sim = "sim://?clock=virtual&seed=1"
    assert main(["step", "1", "2", "--port", sim, "--json", "--no-rrd"]) == 0
    step = json.loads(capsys.readouterr().out)
    assert abs(step["angles_deg"][0] - (90 + 2 * 11.25)) < 1.0 and abs(step["angles_deg"][1] - 270) < 0.5
    assert main(["coil", "9", "--current", "3", "--on-time", "0.3", "--port", sim, "--json", "--no-rrd"]) == 0
    coil = json.loads(capsys.readouterr().out)
    assert coil["angles_deg"][0] > 92  # coil 9 (101.25 deg) pulled magnet 1 (polarity +1) from 90 deg
    assert main(["monitor", "--duration", "1", "--port", sim, "--json", "--no-rrd"]) == 0
    mon = json.loads(capsys.readouterr().out)
    assert mon["link"]["streams"]["TILT_SAMPLE"]["received"] >= 90 and mon["link"]["frames_lost"] == 0
    kinds = [r.kind for r in Catalogue(data_dir, readonly=True).list_runs()]
    assert kinds == ["monitor", "coil", "step"]


def test_firmware_older_than_required_names_both_versions(data_dir: Path) -> None:
    from emass.bench.errors import VersionMismatch
    from emass.bench.session import Session, SessionConfig

    cfg = SessionConfig(
        port="sim://?clock=virtual",
        data_dir=data_dir,
        save_rrd=False,
        min_firmware=(9, 0, 0),
        install_signal_handlers=False,
    )
    with pytest.raises(
        VersionMismatch,
        match=r"firmware \d+\.\d+\.\d+ on sim://\?clock=virtual is older than "
        r"the 9\.0\.0 this emass requires",
    ):
        Session(cfg).open()


def test_mavlink_traffic_is_logged_with_the_run(data_dir: Path) -> None:
    from emass.bench.log import RecordKind
    from emass.bench.session import Session, SessionConfig

    cfg = SessionConfig(
        port="sim://?clock=virtual", data_dir=data_dir, save_rrd=False, install_signal_handlers=False
    )
    with Session(cfg) as s:
        run_id = s.start_scenario(2, 2, trigger={"source": "mavlink", "motor": 2})
        s.log_external(1, "rx", b"\xfd\x09mavlink")
        s.log_event("mavlink_ack", result="ACCEPTED")
        s.wait_for_run(run_id, 30)
        log = s.log_path
    ext = [r for r in LogReader(log) if r.kind == RecordKind.EXT_RX]
    assert [r.data for r in ext] == [b"\x01\xfd\x09mavlink"]
    start = next(ev for _, ev in LogReader(log).events("run_start"))
    assert start["trigger"] == {"source": "mavlink", "motor": 2}
    tables = read_tables(log, run_id=run_id)
    assert "mavlink_ack" in set(tables["events"]["event"])


def test_link_drop_and_reconnect_with_the_simulated_driver(data_dir: Path) -> None:
    """`emass sim serve --tcp` with SIM_LINK_DISCONNECT_S: the session notices, aborts the run, reconnects."""
    from emass.bench.session import Session, SessionConfig

    proc = subprocess.Popen(
        [sys.executable, "-m", "emass", "sim", "serve", "--tcp", "0", "--disconnect", "1.5", "--down", "1.5"],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        addr = proc.stdout.readline().strip()
        cfg = SessionConfig(
            port=f"socket://{addr}",
            data_dir=data_dir,
            save_rrd=False,
            link_timeout_s=0.5,
            reconnect_interval_s=0.2,
            install_signal_handlers=False,
        )
        with Session(cfg) as s:
            r1 = s.wait_for_run(s.start_scenario(1, 1), 20)  # the stepping law: still running at 1.5 s
            s._wait(lambda: s.link_state.value == "up", 10, "the link to come back")
            # the session works on the new link: parameters, arming, a fresh run that records streams
            assert s.set_param("SETTLE_TIME_S", 0.4) == pytest.approx(0.4)
            s.arm()
            rx_before = s.link.seq.received
            mon = s.begin_monitor_run("after the reconnect")
            s.wait(0.5)
            r2 = s.end_run("success", "monitor after reconnect")
            assert s.link.seq.received - rx_before > 20
            log = s.log_path
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    assert r1.status == "abort" and r1.reason.startswith("link lost: no valid frame from the device for"), r1
    assert r2 is not None and r2.run_id == mon and r2.status == "success"  # a new run, not the old resumed
    events = [ev for _, ev in LogReader(log).events()]
    names = [ev["event"] for ev in events]
    assert names.index("link_lost") < names.index("link_restored")
    restored = events[names.index("link_restored")]
    assert 1.3 < restored["gap_s"] < 10.0, restored
    # the device's watchdog latched during the gap; the session made it safe and cleared only that fault
    cleared = [ev for ev in events if ev["event"] == "faults_cleared"]
    assert cleared and cleared[0]["faults"] == ["WATCHDOG"], names
    assert names.index("handshake", names.index("link_lost")) < names.index("link_restored")


@pytest.mark.slow
def test_plan_of_the_four_scenarios_over_a_pty(
    sim_pty: str, data_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The whole four-scenario plan against `emass sim serve --pty` on the wall clock (make test-slow)."""
    plan = tmp_path / "four.toml"
    plan.write_text(PLAN.read_text().replace("[interlocks]", "[interlocks]\nstream_silence_s = 3.0"))
    rc = main(["plan", str(plan), "--port", sim_pty, "--json", "--no-rrd", "--param", "WATCHDOG_TIMEOUT_S=2"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err + captured.out
    out = json.loads(captured.out)
    _check_plan_output(out, data_dir)
