"""Session after session on one powered device, through the command line as an operator runs it.

The device is the firmware core (``emass sim serve``: the core compiled for the host; ``emass emu serve``:
the AVR binary in simavr). Every ``emass run`` is a new session whose seq starts at 0 again: HELLO must
start it clean (SPEC §4), or commands of the new session are taken for retransmissions of the old one's.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from emass.bench.log import LogReader, RecordFlag, RecordKind
from emass.protocol.frames import Decoder
from emass.protocol.messages import Message, MsgType

ROOT = Path(__file__).resolve().parents[2]
ELF = ROOT / "firmware_arduino" / "build" / "emass_fw.elf"
EMASS = [sys.executable, "-m", "emass"]


def _serve(args: list[str]) -> Iterator[tuple[str, subprocess.Popen[str]]]:
    proc = subprocess.Popen([*EMASS, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        where = proc.stdout.readline().strip()
        assert where.startswith("127.0.0.1:"), proc.stderr.read() if proc.stderr else where
        yield where, proc
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _run(port: str, scenario: str, data: Path, *extra: str) -> dict:
    env = dict(os.environ, EMASS_DATA_DIR=str(data))
    p = subprocess.run(
        [*EMASS, "run", scenario, "--port", port, "--no-rrd", "--json", "--timeout", "20", *extra],
        capture_output=True, text=True, timeout=120, env=env,
    )  # fmt: skip
    assert p.stdout, p.stderr
    out = json.loads(p.stdout)
    out["returncode"] = p.returncode
    out["stderr"] = p.stderr
    return out


def _status(r: dict) -> str:
    return str(r.get("status"))


def _commands(log: Path) -> list[Message]:
    """The commands a session sent (no heartbeats, no retransmissions), from its log."""
    out = []
    for r in LogReader(log):
        if r.kind == RecordKind.TX_FRAME and not r.flags & RecordFlag.RETRANSMIT:
            for f in Decoder("to_device").feed(r.data):
                if f.type != MsgType.HEARTBEAT:
                    out.append(f.message)
    return out


def _three_sessions(port: str, data: Path, *extra: str) -> list[dict]:
    """Three runs, each a session from seq 0: to motor I's targets, back to park, and again."""
    runs = [_run(port, sc, data, *extra) for sc in ("1", "neutral", "1")]
    for i, r in enumerate(runs):
        assert r["returncode"] == 0 and _status(r) == "success", (i, r)
        # every command was executed as sent: GET_PARAM(all) answered at once (an old reply to a
        # remembered seq has no PARAM_VALUE after it, and the host then asks for each one)
        names = [type(m).__name__ for m in _commands(Path(r["log"]))]
        assert names == ["Hello", "GetParam", "Arm", "RunScenario", "Estop", "Disarm"], (i, names)
    return runs


def test_three_sessions_on_one_simulated_device(tmp_path: Path) -> None:
    for where, _proc in _serve(["sim", "serve", "--tcp", "0"]):
        _three_sessions(f"socket://{where}", tmp_path)


@pytest.mark.slow
@pytest.mark.skipif(not ELF.is_file(), reason="firmware not built (make firmware)")
def test_three_sessions_on_one_emulated_board(tmp_path: Path) -> None:
    for where, _proc in _serve(["emu", "serve", "--tcp", "0", "--elf", str(ELF)]):
        # simavr runs the board at about half of real time on a loaded 2-core machine, and the host keeps
        # wall-clock time: its stream-gap interlock and link timeout would measure the emulator's speed
        _three_sessions(f"socket://{where}", tmp_path, "--disable-interlock", "stream_gap",
                        "--link-timeout", "5", "--ack-timeout", "1")


def test_a_host_timeout_names_the_timeout_it_waited(tmp_path: Path) -> None:
    r = _run("sim://", "2", tmp_path, "--timeout", "0.25")
    assert r["returncode"] != 0
    assert "no result within 0.25 s" in json.dumps(r), r
