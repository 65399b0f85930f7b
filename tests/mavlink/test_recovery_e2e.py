"""Recovery over MAVLink from latched coil-driver faults, end to end with real faults on the simulated driver.

``emass mavlink`` (the real bench session) drives the firmware core on the host; a pymavlink ground station
is the peer. The faults are the device's own: WATCHDOG latches because the bridge process is stopped
(SIGSTOP) for longer than WATCHDOG_TIMEOUT_S while the device runs on in its own process (``emass sim
serve``), as on a machine so loaded that the host's heartbeats lapse; OVER_TEMPERATURE latches because the
duty limit is set so low that the first scenario exceeds it. Each test checks what the ground station sees
(HEARTBEAT system_status, STATUSTEXT, COMMAND_ACK) and what went over the coil-driver link (the run log).
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

from emass.bench.log import LogReader, RecordKind
from emass.bench.mavlink_dialect import DIALECT_NAME
from emass.protocol.frames import Decoder
from emass.protocol.messages import TO_DEVICE, MsgType
from mavlink_support import Peer, free_udp_port, mavsdk_inject, statustexts
from pymavlink import mavutil
from test_cli_e2e import EMASS, EmassMavlink, diagnosis, scenarios_on_the_link

MAV_STATE_STANDBY, MAV_STATE_ACTIVE, MAV_STATE_CRITICAL = 3, 4, 5
ACCEPTED, FAILED = 0, 4


def device_commands(log_path: str) -> list[int]:
    """Types of the commands the session sent to the device, in order (from the run log)."""
    types: list[int] = []
    dec = Decoder(TO_DEVICE)
    for rec in LogReader(log_path).records():
        if rec.kind == RecordKind.TX_FRAME:
            types.extend(int(f.type) for f in dec.feed(rec.data) if f.type != MsgType.HEARTBEAT)
    return types


def bridge_status(peer: Peer, want: set[int], timeout_s: float = 5.0) -> int:
    """The bridge's next HEARTBEAT system_status in ``want``."""
    hb = peer.wait_for("HEARTBEAT", lambda m: m.get_srcComponent() == 191 and m.system_status in want,
                       timeout_s)
    return hb.system_status


def command(peer: Peer, p2: float, p3: float, timeout_s: float = 10.0):
    """INJECT_FAILURE (motor unit) type p2, instance p3; the ACK addressed to ``peer``."""
    peer.mav.command_long_send(0, 0, 420, 0, 101, p2, p3, 0, 0, 0, 0)
    return peer.wait_for("COMMAND_ACK", lambda m: m.command == 420 and peer.mine(m), timeout_s)


class SimServe:
    """``emass sim serve --tcp 0``: the simulated coil driver in a process of its own."""

    def __init__(self) -> None:
        self.proc = subprocess.Popen([EMASS, "sim", "serve", "--tcp", "0", "--ideal-sensing"],
                                     stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout is not None
        self.address = self.proc.stdout.readline().strip()

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def test_watchdog_from_a_stalled_host_is_reported_cleared_over_mavlink_and_failures_run_again(
        tmp_path: Path) -> None:
    device = SimServe()
    port = free_udp_port()
    app = EmassMavlink(["--mav", f"udpin:127.0.0.1:{port}", "--port", f"socket://{device.address}",
                        "--enable-injection"], tmp_path / "runs")
    peer = None
    failure: AssertionError | None = None
    try:
        app.wait_event("ready")
        peer = Peer(f"udpout:127.0.0.1:{port}")
        peer.mav.heartbeat_send(6, 8, 0, 0, 0)
        assert bridge_status(peer, {MAV_STATE_STANDBY, MAV_STATE_CRITICAL}) == MAV_STATE_STANDBY
        # the host stalls for 0.9 s: more than WATCHDOG_TIMEOUT_S (0.5 s), less than the link timeout (1 s)
        os.kill(app.proc.pid, signal.SIGSTOP)
        time.sleep(0.9)
        os.kill(app.proc.pid, signal.SIGCONT)
        assert bridge_status(peer, {MAV_STATE_CRITICAL}) == MAV_STATE_CRITICAL
        texts = statustexts(peer, lambda t: "WATCHDOG latched" in t)
        assert texts and texts[0][0] == 2, texts  # CRITICAL; longer than 50 characters: sent as chunks
        assert len(texts[0][1]) > 50 and texts[0][1].endswith("clear: INJECT_FAILURE OK (101 0 0)")

        refused = command(peer, 1, 1)  # motor 1 off: the driver cannot act
        assert refused.result == FAILED
        assert statustexts(peer, lambda t: "motor I: driver fault WATCHDOG latched" in t)

        cleared = command(peer, 0, 0)  # OK, all motors: clear the faults, magnets to neutral
        assert cleared.result == ACCEPTED
        assert statustexts(peer, lambda t: "driver faults WATCHDOG cleared" in t)
        assert bridge_status(peer, {MAV_STATE_STANDBY, MAV_STATE_ACTIVE}) in (MAV_STATE_STANDBY,
                                                                              MAV_STATE_ACTIVE)
        statustexts(peer, lambda t: "neutral SETTLED" in t, timeout_s=15)

        again = command(peer, 1, 2)  # motor 2 off -> paper motor III runs
        assert again.result == ACCEPTED
        assert statustexts(peer, lambda t: "motor III RUNNING" in t)
    except AssertionError as exc:
        failure = exc
    finally:
        if peer is not None:
            peer.close()
        summary = app.stop()
        device.close()
    if failure is not None:
        raise AssertionError(f"{failure}\nrun log: {diagnosis(summary.get('log'))}")
    sent, _reported, _, events = scenarios_on_the_link(summary["log"])
    assert sent == [5, 3], sent  # no RUN_SCENARIO for the refused request
    assert any(e.get("event") == "fault" and e.get("code") == "WATCHDOG" for e in events)
    cmds = device_commands(summary["log"])
    clear_at = cmds.index(MsgType.CLEAR_FAULTS)
    assert cmds.index(MsgType.RUN_SCENARIO) > clear_at  # cleared before the neutral return
    assert any(e.get("event") == "mavlink_clear_faults" for e in events)


def test_over_temperature_is_reported_and_cleared_over_mavlink(tmp_path: Path) -> None:
    port = free_udp_port()
    # a duty limit so low that scenario I overheats a coil for real (the device's coil guard latches it)
    app = EmassMavlink(["--mav", f"udpin:127.0.0.1:{port}", "--port", "sim://?ideal_sensing=1",
                        "--enable-injection", "--param", "COIL_DUTY_LIMIT=0.02", "--param", "DUTY_WINDOW_S=1",
                        "--param", "WATCHDOG_TIMEOUT_S=3"], tmp_path / "runs")
    peer = None
    failure: AssertionError | None = None
    try:
        app.wait_event("ready")
        peer = Peer(f"udpout:127.0.0.1:{port}")
        assert command(peer, 1, 1).result == ACCEPTED
        texts = statustexts(peer, lambda t: "OVER_TEMPERATURE latched" in t)
        assert texts[0][0] == 2
        assert bridge_status(peer, {MAV_STATE_CRITICAL}) == MAV_STATE_CRITICAL
        # motor I's failure is active and the driver has faulted: another motor is refused with the reason
        other = command(peer, 1, 3)
        assert other.result == FAILED
        assert statustexts(peer, lambda t: "motor IV: driver fault OVER_TEMPERATURE" in t)
        assert command(peer, 0, 1).result == ACCEPTED  # OK for motor 1: its failure is over
        assert statustexts(peer, lambda t: "driver faults OVER_TEMPERATURE cleared" in t)
    except AssertionError as exc:
        failure = exc
    finally:
        if peer is not None:
            peer.close()
        summary = app.stop()
    if failure is not None:
        raise AssertionError(f"{failure}\nrun log: {diagnosis(summary.get('log'))}")
    sent, _, _, events = scenarios_on_the_link(summary["log"])
    assert sent == [1, 5], sent
    assert any(e.get("event") == "fault" and e.get("code") == "OVER_TEMPERATURE" for e in events)
    assert MsgType.CLEAR_FAULTS in device_commands(summary["log"])


def test_a_failure_during_the_neutral_return_preempts_it(tmp_path: Path) -> None:
    """OFF 1 -> scenario I settles; OK -> neutral return; OFF 2 while it runs -> ACCEPTED, the neutral run
    is stopped on the device and scenario III runs. No spurious "scenario 0" text before the first run."""
    port = free_udp_port()
    app = EmassMavlink(["--mav", f"udpin:127.0.0.1:{port}", "--port", "sim://?ideal_sensing=1",
                        "--enable-injection", "--param", "WATCHDOG_TIMEOUT_S=3"], tmp_path / "runs")
    peer = None
    failure: AssertionError | None = None
    try:
        app.wait_event("ready")
        peer = Peer(f"udpout:127.0.0.1:{port}")
        assert command(peer, 1, 1).result == ACCEPTED
        statustexts(peer, lambda t: "motor I SETTLED" in t, timeout_s=15)
        assert command(peer, 0, 1).result == ACCEPTED
        statustexts(peer, lambda t: "neutral RUNNING" in t)
        reply = command(peer, 1, 2)
        assert reply.result == ACCEPTED
        assert statustexts(peer, lambda t: "scenario III (neutral return pre-empted)" in t)
        statustexts(peer, lambda t: "motor III RUNNING" in t)
        texts = [t for _, t in statustexts(peer)]
        assert not any("scenario 0" in t for t in texts), texts
    except AssertionError as exc:
        failure = exc
    finally:
        if peer is not None:
            peer.close()
        summary = app.stop()
    if failure is not None:
        raise AssertionError(f"{failure}\nrun log: {diagnosis(summary.get('log'))}")
    sent, _, _, events = scenarios_on_the_link(summary["log"])
    assert sent == [1, 5, 3], sent
    cmds = device_commands(summary["log"])
    runs = [i for i, c in enumerate(cmds) if c == MsgType.RUN_SCENARIO]
    assert MsgType.STOP_SCENARIO in cmds[runs[1]:runs[2]]  # the neutral run stopped before scenario III
    assert any(e.get("event") == "mavlink_preempt" for e in events)
    # the .tlog beside the run log: pymavlink's log reader (MAVProxy's) replays both directions
    assert summary["tlog"] == str(Path(summary["log"]).with_suffix(".tlog"))
    tlog = mavutil.mavlink_connection(summary["tlog"], dialect=DIALECT_NAME)
    seen: list[tuple[str, int]] = []
    while (m := tlog.recv_match()) is not None:
        seen.append((m.get_type(), m.get_srcSystem()))
        assert abs(m._timestamp - time.time()) < 600  # the tlog's own time stamps (s since the epoch)
    assert seen.count(("COMMAND_LONG", 255)) == 3 and seen.count(("COMMAND_ACK", 1)) == 3
    assert ("HEARTBEAT", 1) in seen and ("STATUSTEXT", 1) in seen


def test_mavsdk_sees_the_fault_refusal_and_clears_it(tmp_path: Path) -> None:
    """MAVSDK-Python (its C++ core) as the ground station: a real OVER_TEMPERATURE refuses the next failure
    (FAILED), its FAILURE_TYPE_OK for all motors clears the fault (SUCCESS)."""
    port = free_udp_port()
    app = EmassMavlink(["--mav", f"udpout:127.0.0.1:{port}", "--port", "sim://?ideal_sensing=1",
                        "--enable-injection", "--compid", "1", "--autopilot", "generic",
                        "--param", "COIL_DUTY_LIMIT=0.02", "--param", "DUTY_WINDOW_S=1",
                        "--param", "WATCHDOG_TIMEOUT_S=3"], tmp_path / "runs")
    verdicts: list[dict] = []
    try:
        app.wait_event("ready")
        verdicts.append(mavsdk_inject(port, motor=1))  # scenario I runs, overheats a coil: latched
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not any("OVER_TEMPERATURE" in e.get("text", "")
                                                      for e in app.events):
            time.sleep(0.05)
            if app.proc.poll() is not None:
                break
        verdicts.append(mavsdk_inject(port, motor=2))  # refused while the fault is latched
        verdicts.append(mavsdk_inject(port, motor=0, failure_type="OK"))  # clear, neutral
    finally:
        summary = app.stop()
    # MAVSDK 4.1.0's FailureResult has no FAILED: it reports our MAV_RESULT_FAILED as UNKNOWN
    assert [v["result"] for v in verdicts] == ["SUCCESS", "UNKNOWN", "SUCCESS"], (verdicts,
                                                                                    diagnosis(summary["log"]))
    decisions = [e["text"] for e in app.events if e.get("event") == "decision"]
    assert any("FAILED (motor III: driver fault OVER_TEMPERATURE latched" in t for t in decisions), decisions
    sent, _, _, events = scenarios_on_the_link(summary["log"])
    assert sent == [1, 5], sent
    assert summary["faults_cleared"] == 1
