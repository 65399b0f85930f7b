"""The bench commands: clear errors for bad input, Ctrl-C safety, catalogue/log/export/replay commands."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pandas as pd
import pytest
from emass.bench.cli import main
from emass.bench.log import LogReader, RecordKind
from emass.protocol.messages import MsgType

sys.path.insert(0, str(Path(__file__).parent))
from fake_device import FakeConfig, FakeDevice  # noqa: E402

SIM = "sim://?clock=virtual&seed=1"


@pytest.mark.parametrize(
    "argv, message",
    [
        (["run", "7", "--port", SIM], "unknown scenario '7'"),
        (["run", "1"], "no port given"),
        (["run", "1", "--port", "/dev/ttyNOPE"], "/dev/ttyNOPE"),
        (["run", "1", "--port", "socket://127.0.0.1:1"], "127.0.0.1:1"),
        (["run", "1", "--port", "nosuch://x"], "unknown URL scheme nosuch://"),
        (
            ["run", "1", "--port", SIM, "--param", "I_MAX_A=11"],
            "I_MAX_A: value 11.0 is outside its range 0..10",
        ),
        (["run", "1", "--port", SIM, "--param", "I_MAX_A"], "expected NAME=VALUE"),
        (["run", "1", "--port", SIM, "--param", "FOO=1"], "unknown parameter 'FOO'"),
        (["run", "1", "--port", SIM, "--law", "eq14"], "unknown control law 'eq14'"),
        (["run", "custom", "--port", SIM], "needs --targets"),
        (["run", "2", "--port", SIM, "--targets", "1", "2"], "only for the custom scenario"),
        (["coil", "40", "--port", SIM], "coil 40 does not exist"),
        (["coil", "3", "--port", SIM, "--current", "12"], "exceeds the device's I_MAX_A of 10 A"),
        (
            ["plan", "/nonexistent/plan.toml", "--port", SIM],
            "plan file /nonexistent/plan.toml does not exist",
        ),
        (["runs", "show", "zzzz"], "no run catalogue"),
        (["log", "verify", "/nonexistent/x.emlog"], "does not exist"),
        (["run", "1", "--port", SIM, "--data-dir", "/proc/emass"], "cannot write the run log and catalogue"),
    ],
)
def test_bad_input_gives_a_clear_error(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("emass: error: ") and message in err, err


def test_bad_plan_names_the_step(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    plan = tmp_path / "p.toml"
    plan.write_text("[[step]]\nscenario = 1\n[[step]]\nscenario = 2\nrepeat = 3\n")
    assert main(["plan", str(plan), "--check"]) == 2
    assert "step 2: unknown key(s) repeat" in capsys.readouterr().err


def test_bad_option_values_are_refused_by_argparse(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["run", "1", "--port", SIM, "--disable-interlock", "everything"])
    assert exc.value.code == 2
    assert "invalid choice: 'everything'" in capsys.readouterr().err


def test_help_explains_every_option(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    out = capsys.readouterr().out
    for opt in (
        "--port",
        "--law",
        "--targets",
        "--param",
        "--view",
        "--no-rrd",
        "--json",
        "--tilt-limit",
        "--disable-interlock",
        "--clear-faults",
        "--timeout",
    ):
        assert opt in out


def test_run_runs_show_export_and_replay(
    data_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["run", "3", "--port", SIM, "--law", "improved", "--json", "--note", "cli test"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["status"] == "success" and abs(res["final_angles_deg"][0] - 22.5) < 1
    assert main(["runs", "list", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert rows[0]["run_id"] == res["run_id"] and rows[0]["operator_note"] == "cli test"
    assert main(["runs", "show", res["run_id"][:6]]) == 0
    shown = capsys.readouterr().out
    assert "success" in shown and "clock map" in shown and "I_MAX_A=10" in shown
    assert main(["log", "verify", str(rows[0]["number"])]) == 0
    assert "OK, format 1" in capsys.readouterr().out
    for fmt in ("csv", "parquet"):
        out_dir = tmp_path / fmt
        assert main(["log", "export", res["run_id"][:8], "--format", fmt, "--out", str(out_dir)]) == 0
        capsys.readouterr()
        read = pd.read_csv if fmt == "csv" else pd.read_parquet
        status = read(out_dir / f"scenario_status.{fmt}")
        assert status["state"].iloc[-1] == "SETTLED"
        assert len(read(out_dir / f"coil_states.{fmt}")) >= 3  # periodic (COIL_STATE_RATE_HZ) and on change
    # replay the run's device bytes to a socket, as if the device were there (python-can style player)
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    got = bytearray()

    def accept() -> None:
        conn, _ = srv.accept()
        while chunk := conn.recv(65536):
            got.extend(chunk)

    t = threading.Thread(target=accept, daemon=True)
    t.start()
    port = srv.getsockname()[1]
    rrd = tmp_path / "replay.rrd"
    assert (
        main(
            [
                "replay",
                res["run_id"][:8],
                "--fast",
                "--to",
                f"socket://127.0.0.1:{port}",
                "--rrd",
                str(rrd),
                "--json",
            ]
        )
        == 0
    )
    stats = json.loads(capsys.readouterr().out)
    t.join(timeout=10)
    srv.close()
    log = Path(res["log"])
    in_run = []
    current = None
    for rec in LogReader(log):
        if rec.kind == RecordKind.EVENT:
            ev = rec.event()
            current = (
                ev.get("run_id")
                if ev["event"] == "run_start"
                else (None if ev["event"] == "run_stop" else current)
            )
        elif rec.kind in (RecordKind.RX_FRAME, RecordKind.RX_BAD) and current == res["run_id"]:
            in_run.append(rec.data)
    assert bytes(got) == b"".join(in_run) and stats["frames"] > 20
    assert rrd.stat().st_size > 1000


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 128 + 15)])
def test_signal_de_energises_the_coils(sig: int, code: int, data_dir: Path) -> None:
    """Ctrl-C (or a kill) while a scenario runs: ESTOP then DISARM reach the device before exit."""
    d = FakeDevice(FakeConfig(speed_deg_s=5.0))
    try:
        env = {**os.environ, "EMASS_DATA_DIR": str(data_dir)}
        proc = subprocess.Popen(
            [sys.executable, "-m", "emass", "run", "1", "--no-rrd", "--port", d.url],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        deadline = time.monotonic() + 30
        while MsgType.RUN_SCENARIO not in d.executed_types() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert MsgType.RUN_SCENARIO in d.executed_types(), "the run never started"
        time.sleep(0.2)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=30)
        executed = d.executed_types()
    finally:
        d.close()
    assert proc.returncode == code, err
    i_run = executed.index(MsgType.RUN_SCENARIO)
    assert executed[i_run + 1 :] == [MsgType.ESTOP, MsgType.DISARM]
