"""End to end: ``emass mavlink`` (the real bench session) with the simulated coil driver and real peers.

MAVProxy's ``long INJECT_FAILURE 101 1 N`` and MAVSDK-Python's failure injection each start the mapped
scenario *on the simulated device*: the test reads the run log afterwards and finds the RUN_SCENARIO frame
sent to the device, the device's SCENARIO_STATUS for that scenario, and the MAVLink traffic (the command, our
COMMAND_ACK) logged next to it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from emass.bench.log import LogReader, RecordKind
from emass.protocol.frames import Decoder
from emass.protocol.messages import TO_DEVICE, TO_HOST, MsgType
from mavlink_support import MavproxyPeer, Peer, free_udp_port, mavsdk_inject

EMASS = os.path.join(os.path.dirname(sys.executable), "emass")
SIM_PORT = "sim://?clock=wall&ideal_sensing=1"


class EmassMavlink:
    """``emass mavlink ... --json`` as a subprocess; its JSON lines collected by a reader thread."""

    def __init__(self, args: list[str], data_dir: Path) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen([EMASS, "mavlink", *args, "--json",
                                      "--data-dir", str(data_dir)],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        self.events: list[dict] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            if line.startswith("{"):
                self.events.append(json.loads(line))

    def wait_event(self, name: str, timeout_s: float = 20.0) -> dict:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            for e in self.events:
                if e.get("event") == name:
                    return e
            if self.proc.poll() is not None:
                break
            time.sleep(0.02)
        err = self.proc.stderr.read() if self.proc.poll() is not None and self.proc.stderr else ""
        raise AssertionError(f"emass mavlink: no {name!r} event; events {self.events}; stderr:\n{err}")

    def stop(self) -> dict:
        if self.proc.poll() is None:
            self.proc.terminate()
        self.proc.wait(timeout=15)
        self._reader.join(timeout=5)
        assert self.proc.returncode == 0, self.proc.stderr.read() if self.proc.stderr else ""
        return self.wait_event("summary", timeout_s=1)


def scenarios_on_the_link(log_path: str) -> tuple[list[int], list[int], list[bytes], list[dict]]:
    """(RUN_SCENARIO ids sent, SCENARIO_STATUS ids received, MAVLink frames logged, events) from a run log."""
    sent, reported, mavlink, events = [], [], [], []
    to_dev, to_host = Decoder(TO_DEVICE), Decoder(TO_HOST)
    for rec in LogReader(log_path).records():
        if rec.kind == RecordKind.TX_FRAME:
            for f in to_dev.feed(rec.data):
                if f.type == MsgType.RUN_SCENARIO:
                    sent.append(int(f.message.scenario))
        elif rec.kind == RecordKind.RX_FRAME:
            for f in to_host.feed(rec.data):
                if f.type == MsgType.SCENARIO_STATUS:
                    reported.append(int(f.message.scenario))
        elif rec.kind in (RecordKind.EXT_RX, RecordKind.EXT_TX):
            assert rec.data[0] == 1  # channel 1 = MAVLink
            mavlink.append(bytes(rec.data[1:]))
        elif rec.kind == RecordKind.EVENT:
            events.append(rec.event())
    return sent, reported, mavlink, events


def diagnosis(log_path: str | None) -> list[dict]:
    """What the device and the session reported (faults, interlock trips, refusals): for failure messages."""
    if not log_path:
        return []
    events = scenarios_on_the_link(log_path)[3]
    return [e for e in events if e.get("event") in ("fault", "interlock_trip", "mavlink_ack", "run_stop")]


# The machine these tests run on is shared (load averages of 5-10 on 2 cores were seen): a 0.5 s host
# heartbeat gap then trips the simulated device's WATCHDOG, which latches a fault (correctly) and makes every
# trigger FAILED. These tests are about MAVLink, so they give the device watchdog more slack.
SLACK = ["--param", "WATCHDOG_TIMEOUT_S=3"]


def _msgid(frame: bytes) -> int:
    return frame[7] | frame[8] << 8 | frame[9] << 16 if frame[0] == 0xFD else frame[5]


def test_mavproxy_triggers_the_scenario_on_the_simulated_device(tmp_path: Path) -> None:
    port = free_udp_port()
    app = EmassMavlink(["--mav", f"udpin:127.0.0.1:{port}", "--port", SIM_PORT, "--enable-injection", *SLACK],
                       tmp_path / "runs")
    peer = None
    failure: AssertionError | None = None
    try:
        ready = app.wait_event("ready")
        assert ready["motor_map"] == "1=I,2=III,3=IV,4=II" and ready["injection_enabled"]
        peer = MavproxyPeer(port, str(tmp_path))
        peer.cmd("long INJECT_FAILURE 101 1 3")  # autopilot motor 3 (front left) -> paper motor IV
        peer.wait_line("Got COMMAND_ACK: INJECT_FAILURE: ACCEPTED", timeout_s=15)
        decision = app.wait_event("decision")
        assert decision["result"] == "ACCEPTED" and "scenario IV started" in decision["text"]
        peer.wait_line("AP: EMASS: motor IV RUNNING", timeout_s=10)
    except AssertionError as exc:
        failure = exc
    finally:
        if peer is not None:
            peer.close()
        summary = app.stop()
    if failure is not None:
        raise AssertionError(f"{failure}\nrun log: {diagnosis(summary.get('log'))}")
    assert summary["scenarios_started"] == 1 and summary["acks"].get("ACCEPTED") == 1
    sent, reported, mavlink, events = scenarios_on_the_link(summary["log"])
    assert sent == [4], sent
    assert 4 in reported  # the device ran scenario IV
    ids = [_msgid(f) for f in mavlink]
    assert 76 in ids and 77 in ids and 0 in ids  # COMMAND_LONG received, COMMAND_ACK and HEARTBEAT sent
    acks = [e for e in events if e.get("event") == "mavlink_ack"]
    assert any("scenario IV started" in e["decision"] for e in acks)
    starts = [e for e in events if e.get("event") == "run_start"]
    assert starts and starts[0]["trigger"]["source"] == "COMMAND_LONG"
    assert starts[0]["trigger"]["autopilot_motor"] == 3


@pytest.mark.parametrize("motor,paper", [(2, 3)])
def test_mavsdk_triggers_the_scenario_on_the_simulated_device(tmp_path: Path, motor: int, paper: int) -> None:
    port = free_udp_port()
    # no autopilot on this bench: `emass mavlink` takes component 1 so that MAVSDK finds it (test_peers.py)
    # `sim://` without a clock option: the CLI runs the simulated device on the wall clock (peers do)
    app = EmassMavlink(["--mav", f"udpout:127.0.0.1:{port}", "--port", "sim://?ideal_sensing=1",
                        "--enable-injection", "--compid", "1", "--autopilot", "generic", *SLACK],
                       tmp_path / "runs")
    try:
        assert app.wait_event("ready")["port"] == "sim://?ideal_sensing=1&clock=wall"
        verdict = mavsdk_inject(port, motor=motor)
    finally:
        summary = app.stop()
    sent, reported, _, events = scenarios_on_the_link(summary["log"])
    # on failure, say what the device and the session reported (faults, interlocks, refusals)
    assert verdict["result"] == "SUCCESS", (verdict, diagnosis(summary["log"]))
    assert sent == [paper] and paper in reported, (sent, diagnosis(summary["log"]))


def test_signing_and_a_retransmit_storm_through_the_cli(tmp_path: Path) -> None:
    """Unsigned: rejected and logged. Signed: 100 copies of OFF motor 2, 100 ACCEPTED, one RUN_SCENARIO."""
    from emass.bench.mavlink_trigger import signing_key_from_passphrase

    port = free_udp_port()
    key_file = tmp_path / "rig.key"
    key_file.write_text("emass-rig-7\n")
    app = EmassMavlink(["--mav", f"udpin:127.0.0.1:{port}", "--port", SIM_PORT, "--enable-injection",
                        "--signing-key-file", str(key_file), *SLACK], tmp_path / "runs")
    unsigned = signed = None
    failure: AssertionError | None = None
    try:
        assert app.wait_event("ready")["signing"] is True
        unsigned = Peer(f"udpout:127.0.0.1:{port}", system=201)
        unsigned.mav.command_long_send(0, 0, 420, 0, 101, 1, 2, 0, 0, 0, 0)
        unsigned.pump(0.5)
        assert unsigned.acks() == []
        signed = Peer(f"udpout:127.0.0.1:{port}", system=203,
                      signing_key=signing_key_from_passphrase("emass-rig-7"))
        for i in range(100):
            signed.mav.command_long_send(0, 0, 420, min(i, 255), 101, 1, 2, 0, 0, 0, 0)
        reply = signed.wait_for("COMMAND_ACK", lambda m: m.command == 420 and signed.mine(m), 10)
        assert reply.result == 0 and reply.target_system == 203 and reply._signed
        signed.pump(2.0)
        storm_acks = [reply.result] + [m.result for m in signed.acks()]
        texts = [m.text for m in signed.received if m.get_type() == "STATUSTEXT"]
        assert len(storm_acks) == 100 and set(storm_acks) == {0}, (storm_acks[:3], texts)
    except AssertionError as exc:
        failure = exc
    finally:
        for p in (unsigned, signed):
            if p is not None:
                p.close()
        summary = app.stop()
    if failure is not None:
        raise AssertionError(f"{failure}\nrun log: {diagnosis(summary.get('log'))}")
    assert summary["rejected_signature"] >= 1
    assert summary["duplicates"] == 99 and summary["scenarios_started"] == 1
    sent, reported, _, events = scenarios_on_the_link(summary["log"])
    assert sent == [3] and 3 in reported  # one run, of the signed request (motor 2 -> III)
    rejected = [e for e in events if e.get("event") == "mavlink_rejected"]
    assert any(e["msg_type"] == "COMMAND_LONG" and e["src_system"] == 201 and "unsigned" in e["reason"]
               for e in rejected)


def test_bad_options_give_clear_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from emass.bench.cli import main

    mav = f"udpin:127.0.0.1:{free_udp_port()}"
    for args, needle in (
        (["--motor-map", "1=V"], "motor map item"),
        (["--watch", "esc-info,nonsense"], "unknown MAVLink watcher"),
        (["--compid", "0"], "component id 0"),
        (["--signing-key-file", str(tmp_path / "missing.key")], "--signing-key-file"),
        (["--mav", "udp127.0.0.1:14550"], "not understood"),
        (["--port", "sim://?clock=virtual"], "wall clock"),
        (["--port", "/dev/emass-no-such-port"], "emass-no-such-port"),
    ):
        rc = main(["mavlink", "--mav", mav, "--port", SIM_PORT, "--data-dir", str(tmp_path), *args])
        err = capsys.readouterr().err
        assert rc == 2, (args, err)
        assert err.startswith("emass: error: ") and needle in err, (args, err)
