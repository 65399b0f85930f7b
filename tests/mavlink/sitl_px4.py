"""PX4 SITL (SIH, headless) in the loop: the autopilot hovers, a motor is failed through the autopilot itself,
the bridge follows the autopilot's acceptance and runs the scenario on the simulated coil driver.

    make test-sitl          # = .venv/bin/python -m pytest tests/mavlink/sitl_px4.py -v -s

Not collected by ``make test`` (the file name does not start with ``test_``); it needs a PX4 SITL build,
made by ``tests/mavlink/sitl/build_px4.sh`` into ``build/px4/build`` (or ``EMASS_PX4_BUILD``), and skips
without one, saying so.

Topology, as on a vehicle with a companion computer: PX4's GCS link (its UDP 18570 -> 14550) carries a
pymavlink ground station; its onboard link (14580 -> 14540) carries ``emass mavlink --follow-autopilot``.
The ground station sends MAV_CMD_INJECT_FAILURE to every component of the vehicle (target 1/0): PX4 executes
it (its failure injector ACKs ACCEPTED when SYS_FAILURE_EN=1, to target 0/0) and forwards the command to
its other links; the bridge sees both and starts the mapped scenario. What is measured: ground station
send -> the bridge's receipt of PX4's ACK (the trigger) and -> RUN_SCENARIO written to the coil driver.

SIH does not model a failed rotor: PX4's failure injection there changes only what its failure detector sees
(``FailureInjector::manipulateEscStatus``), so the vehicle keeps hovering. What this test proves is the
MAVLink path through a real autopilot: its parameter gate, its ACK, its forwarding.
"""

from __future__ import annotations

import os
import struct
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from emass.bench.log import LogReader, RecordKind
from emass.protocol.frames import Decoder
from emass.protocol.messages import TO_DEVICE, MsgType
from mavlink_support import free_udp_port  # noqa: F401 - also sets MAVLINK20 and loads the dialect
from pymavlink import mavutil
from test_cli_e2e import EmassMavlink, diagnosis, scenarios_on_the_link

ROOT = Path(__file__).resolve().parents[2]
PX4_BUILD = Path(os.environ.get("EMASS_PX4_BUILD", ROOT / "build" / "px4" / "build"))
PX4_BIN = PX4_BUILD / "bin" / "px4"
GCS_PORT = 14550  # PX4 SITL instance 0: GCS link remote port
ONBOARD_PORT = 14540  # PX4 SITL instance 0: onboard (offboard API) link remote port

pytestmark = pytest.mark.skipif(not PX4_BIN.exists(), reason=f"no PX4 SITL build at {PX4_BIN}: run "
                                "tests/mavlink/sitl/build_px4.sh (see its header)")


def bytewise(value: int) -> float:
    """An INT32 parameter value as PX4 expects it in PARAM_SET (bytewise in the float)."""
    return struct.unpack("<f", struct.pack("<i", value))[0]


class Px4Sih:
    """``px4 -d`` with the SIH quad-X airframe (10040), in its own working directory."""

    def __init__(self, workdir: Path) -> None:
        workdir.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ, PX4_SIM_MODEL="sihsim_quadx", PX4_SIMULATOR="sihsim")
        self.log_path = workdir / "px4.log"
        self._log = open(self.log_path, "w")  # noqa: SIM115 - closed in close()
        self.proc = subprocess.Popen([str(PX4_BIN), "-d", str(PX4_BUILD / "etc"), "-w", str(workdir)],
                                     env=env, stdout=self._log, stderr=subprocess.STDOUT)

    def tail(self, n: int = 30) -> str:
        return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._log.close()


class GroundStation:
    """A pymavlink GCS on PX4's GCS link: heartbeats at 2 Hz, commands to the autopilot."""

    def __init__(self) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{GCS_PORT}", source_system=255,
                                               source_component=190)
        self.texts: list[str] = []
        self._stop = threading.Event()
        self._lock = threading.Lock()
        if self.conn.wait_heartbeat(timeout=60) is None:
            raise AssertionError("no HEARTBEAT from PX4 on its GCS link within 60 s")
        threading.Thread(target=self._heartbeats, daemon=True).start()

    def _heartbeats(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                self.conn.mav.heartbeat_send(6, 8, 0, 0, 0)
            self._stop.wait(0.5)

    def recv(self, types: list[str], timeout_s: float, pred: Any = lambda m: True) -> Any:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            m = self.conn.recv_match(blocking=True, timeout=max(0.01, end - time.monotonic()))
            if m is None:
                continue
            if m.get_type() == "STATUSTEXT":
                self.texts.append(m.text)
            if m.get_type() in types and pred(m):
                return m
        return None

    def set_int_param(self, name: str, value: int) -> None:
        """PARAM_SET, repeated (as ground stations do) until PX4 echoes the value."""
        for _ in range(4):
            with self._lock:
                self.conn.mav.param_set_send(1, 1, name.encode(), bytewise(value), 6)
            echo = self.recv(["PARAM_VALUE"], 1.5, lambda m: m.param_id == name)
            if echo is not None and struct.unpack("<i", struct.pack("<f", echo.param_value))[0] == value:
                return
        raise AssertionError(f"PX4 did not confirm {name}={value}")

    def command(self, command: int, *params: float, target: tuple[int, int] = (1, 1)) -> tuple[Any, int]:
        """(COMMAND_ACK or None, monotonic_ns just before the first copy); up to 4 copies 1 s apart, as
        ground stations retransmit."""
        p = list(params) + [0.0] * (7 - len(params))
        first_ns = 0
        for confirmation in range(4):
            with self._lock:
                sent_ns = time.monotonic_ns()
                self.conn.mav.command_long_send(target[0], target[1], command, confirmation, *p)
            first_ns = first_ns or sent_ns
            ack = self.recv(["COMMAND_ACK"], 1.0, lambda m: m.command == command)
            if ack is not None:
                return ack, first_ns
        return None, first_ns

    def close(self) -> None:
        self._stop.set()
        self.conn.close()


def run_scenario_wall_ns(log_path: str) -> list[tuple[int, int]]:
    """(wall_ns, scenario) of each RUN_SCENARIO the session wrote to the coil driver."""
    out: list[tuple[int, int]] = []
    dec = Decoder(TO_DEVICE)
    for rec in LogReader(log_path).records():
        if rec.kind == RecordKind.TX_FRAME:
            out.extend((rec.wall_ns, int(f.message.scenario)) for f in dec.feed(rec.data)
                       if f.type == MsgType.RUN_SCENARIO)
    return out


def tlog_commands(path: str) -> list[str]:
    """The INJECT_FAILURE commands and ACKs in the bridge's .tlog (for failure messages)."""
    tlog = mavutil.mavlink_connection(path)
    out = []
    while (m := tlog.recv_match(type=["COMMAND_LONG", "COMMAND_ACK"])) is not None:
        if m.command == 420:
            out.append(f"{m._timestamp:.3f} {m.get_type()} {m.get_srcSystem()}/{m.get_srcComponent()} "
                       f"{m.to_dict()}")
    return out


def test_px4_sih_hovers_a_motor_fails_through_the_autopilot_and_the_scenario_runs(tmp_path: Path) -> None:
    px4 = Px4Sih(tmp_path / "px4")
    gcs = app = None
    failure: AssertionError | None = None
    figures: dict[str, float] = {}
    try:
        gcs = GroundStation()
        app = EmassMavlink(["--mav", f"udpin:127.0.0.1:{ONBOARD_PORT}", "--port", "sim://?ideal_sensing=1",
                            "--follow-autopilot", "--param", "WATCHDOG_TIMEOUT_S=3"], tmp_path / "runs")
        app.wait_event("ready")
        gcs.set_int_param("COM_RC_IN_MODE", 4)  # no RC in this loop
        # PX4 gates injection itself: with SYS_FAILURE_EN=0 it DENIES, and the bridge starts nothing
        gcs.set_int_param("SYS_FAILURE_EN", 0)  # (PX4 SITL's rcS defaults it to 1)
        time.sleep(2.0)  # PX4's mavlink instances re-read their parameters in their own loop
        denied, _ = gcs.command(420, 101, 1, 1, target=(1, 0))
        assert denied is not None and denied.result == 2, denied  # MAV_RESULT_DENIED
        gcs.set_int_param("SYS_FAILURE_EN", 1)
        # arm (retried while the estimator converges) and take off to the default 2.5 m
        end = time.monotonic() + 60
        while True:
            ack, _ = gcs.command(400, 1)
            if ack is not None and ack.result == 0:
                break
            assert time.monotonic() < end, f"PX4 never armed; texts {gcs.texts[-10:]}"
            time.sleep(1.0)
        ack, _ = gcs.command(22, 0, 0, 0, float("nan"), float("nan"), float("nan"), float("nan"))
        assert ack is not None and ack.result == 0, ack
        hover = gcs.recv(["GLOBAL_POSITION_INT"], 40, lambda m: m.relative_alt > 2000)
        assert hover is not None, f"PX4 never climbed above 2 m; texts {gcs.texts[-10:]}"
        gcs.recv(["HEARTBEAT"], 2)  # hovering
        # motor 1 off, through the autopilot: PX4 ACCEPTS, the bridge follows (motor 1 -> paper motor I)
        wall_sent = time.time_ns()
        ack, mono_sent = gcs.command(420, 101, 1, 1, target=(1, 0))
        assert ack is not None and ack.result == 0, ack
        figures["px4_ack_ms"] = (time.monotonic_ns() - mono_sent) / 1e6
        decision = app.wait_event("decision", timeout_s=10)
        assert decision["result"] == "ACCEPTED" and "scenario I started" in decision["text"], decision
        ok, _ = gcs.command(420, 101, 0, 1, target=(1, 0))  # the failure is over: neutral
        assert ok is not None and ok.result == 0, ok
        alive = gcs.recv(["GLOBAL_POSITION_INT"], 5, lambda m: m.relative_alt > 1000)
        assert alive is not None  # SIH keeps hovering (its rotors never fail)
        time.sleep(1.0)
    except AssertionError as exc:
        failure = exc
    finally:
        summary = app.stop() if app is not None else {}
        if gcs is not None:
            gcs.close()
        px4.close()
    if failure is not None:
        raise AssertionError(f"{failure}\nPX4 log tail:\n{px4.tail()}\n"
                             f"run log: {diagnosis(summary.get('log'))}")
    sent, _, _, events = scenarios_on_the_link(summary["log"])
    decisions = [e["text"] for e in app.events if e.get("event") == "decision"]
    if sent != [1, 5]:
        print("\n".join(tlog_commands(summary["tlog"])))
    assert sent == [1, 5], (sent, decisions)
    start = next(e for e in events if e.get("event") == "run_start" and e.get("trigger"))
    assert start["trigger"]["source"] == "autopilot-ack:COMMAND_LONG"
    figures["send_to_trigger_ms"] = (start["trigger"]["rx_monotonic_ns"] - mono_sent) / 1e6
    first_run = run_scenario_wall_ns(summary["log"])[0]
    assert first_run[1] == 1
    figures["send_to_run_scenario_ms"] = (first_run[0] - wall_sent) / 1e6
    print(f"\nPX4 SIH in the loop: {figures}")
    assert 0 < figures["send_to_trigger_ms"] < 1000 and 0 < figures["send_to_run_scenario_ms"] < 1000
