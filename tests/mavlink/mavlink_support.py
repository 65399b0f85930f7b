"""Helpers of the MAVLink tests: a small in-test FaultTarget and a real pymavlink peer (127.0.0.1 UDP)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

from emass.bench.mavlink_dialect import DIALECT_NAME, load_dialect
from emass.bench.mavlink_trigger import (
    FaultTargetBusy,
    MavlinkRecord,
    TargetSnapshot,
    TriggerInfo,
)

os.environ.setdefault("MAVLINK20", "1")
load_dialect()


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class RecordingTarget:
    """A stand-in for the bench session implementing the FaultTarget interface in memory.

    A started scenario is RUNNING until the test calls :meth:`finish`; every request, transition and MAVLink
    record is kept so that tests can assert on them.
    """

    def __init__(self) -> None:
        self.started: list[tuple[int, TriggerInfo]] = []
        self.neutral: list[TriggerInfo] = []
        self.cleared: list[TriggerInfo] = []
        self.records: list[MavlinkRecord] = []
        self.busy_reason: str | None = None
        self._listeners: list[Callable[[TargetSnapshot], None]] = []
        self._snap = TargetSnapshot(angle1_deg=90.0, angle2_deg=270.0, cog_x_m=0.0, cog_y_m=0.0)
        self._lock = threading.Lock()

    def start_scenario(self, paper_motor: int, trigger: TriggerInfo) -> None:
        if self.busy_reason:
            raise FaultTargetBusy(self.busy_reason)
        self.started.append((paper_motor, trigger))
        self._set(TargetSnapshot(scenario=paper_motor, state=1, result=0, angle1_deg=90.0, angle2_deg=270.0,
                                 cog_x_m=0.0, cog_y_m=0.0))

    def return_to_neutral(self, trigger: TriggerInfo) -> None:
        self.neutral.append(trigger)
        self._set(TargetSnapshot(scenario=5, state=1, angle1_deg=self._snap.angle1_deg,
                                 angle2_deg=self._snap.angle2_deg))

    def clear_faults(self, trigger: TriggerInfo) -> None:
        self.cleared.append(trigger)
        self._set(replace(self._snap, faults=0, device_state=0))

    def finish(self, state: int = 2, result: int = 1) -> None:
        s = self._snap
        self._set(TargetSnapshot(scenario=s.scenario, state=state, result=result, angle1_deg=157.5,
                                 angle2_deg=202.5, cog_x_m=0.0, cog_y_m=-0.01))

    def snapshot(self) -> TargetSnapshot:
        return self._snap

    def add_transition_listener(self, callback: Callable[[TargetSnapshot], None]) -> None:
        self._listeners.append(callback)

    def log_mavlink(self, record: MavlinkRecord) -> None:
        with self._lock:
            self.records.append(record)

    def _set(self, snap: TargetSnapshot) -> None:
        self._snap = snap
        for cb in self._listeners:
            cb(snap)

    def records_of(self, direction: str, msg_type: str | None = None) -> list[MavlinkRecord]:
        with self._lock:
            return [r for r in self.records if r.direction == direction
                    and (msg_type is None or r.msg_type == msg_type)]


class Peer:
    """A pymavlink GCS-like peer (its own socket, its own parser) talking to the endpoint over UDP."""

    def __init__(self, url: str, system: int = 255, component: int = 190,
                 signing_key: bytes | None = None) -> None:
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(url, source_system=system, source_component=component,
                                               dialect=DIALECT_NAME)
        self.conn.mav.robust_parsing = True
        if signing_key is not None:
            self.conn.setup_signing(signing_key, sign_outgoing=True)
        self.system, self.component = system, component
        self.received: list[Any] = []

    @property
    def mav(self) -> Any:
        return self.conn.mav

    def pump(self, duration_s: float) -> None:
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            msg = self.conn.recv_match(blocking=True, timeout=max(0.001, end - time.monotonic()))
            if msg is not None:
                self.received.append(msg)

    def wait_for(self, msg_type: str, pred: Callable[[Any], bool] = lambda m: True,
                 timeout_s: float = 3.0) -> Any:
        for m in self.received:
            if m.get_type() == msg_type and pred(m):
                self.received.remove(m)
                return m
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            m = self.conn.recv_match(blocking=True, timeout=max(0.001, end - time.monotonic()))
            if m is None:
                continue
            if m.get_type() == msg_type and pred(m):
                return m
            self.received.append(m)
        raise AssertionError(f"no {msg_type} matching within {timeout_s} s; got "
                             f"{sorted({m.get_type() for m in self.received})}")

    def mine(self, m: Any) -> bool:
        """Addressed to this peer (a udpin endpoint sends every message to every client)."""
        return (m.target_system, m.target_component) == (self.system, self.component)

    def acks(self, command: int = 420) -> list[Any]:
        """COMMAND_ACKs addressed to this peer."""
        return [m for m in self.received
                if m.get_type() == "COMMAND_ACK" and m.command == command and self.mine(m)]

    def close(self) -> None:
        self.conn.close()




VENV_BIN = os.path.dirname(sys.executable)
PEERS_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "peers")


class MavproxyPeer:
    """A headless MAVProxy 1.8.75 process (an independent ground station) driven through its stdin.

    ``--master=udpout:`` so that its first command is delivered at once (with ``udpin:`` it only learns the
    peer's address from our heartbeats); only the ``cmdlong`` and ``signing`` modules are loaded, which
    brings its start-up to about half a second.
    """

    def __init__(self, port: int, workdir: str, modules: str = "cmdlong,signing",
                 extra: tuple[str, ...] = ()) -> None:
        exe = os.path.join(VENV_BIN, "mavproxy.py")
        self.proc = subprocess.Popen(
            [sys.executable, exe, f"--master=udpout:127.0.0.1:{port}", "--no-state", "--mav20",
             f"--default-modules={modules}", "--source-system=255", "--source-component=230", *extra],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=workdir,
            bufsize=1)
        self.lines: list[str] = []
        self._lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._lock:
                self.lines.append(line.rstrip("\n"))

    def cmd(self, line: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def wait_line(self, needle: str, start: int = 0, timeout_s: float = 10.0) -> int:
        """Index of the first output line from ``start`` on that contains ``needle``."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            with self._lock:
                for i in range(start, len(self.lines)):
                    if needle in self.lines[i]:
                        return i
            if self.proc.poll() is not None:
                break
            time.sleep(0.02)
        with self._lock:
            tail = "\n".join(self.lines[-20:])
        raise AssertionError(f"MAVProxy never printed {needle!r} within {timeout_s} s; last lines:\n{tail}")

    def mark(self) -> int:
        with self._lock:
            return len(self.lines)

    def close(self) -> None:
        if self.proc.poll() is None:
            # MAVProxy's "exit" (and SIGTERM) wait for its module threads for seconds; it keeps no state
            # here (--no-state), so a short grace period and then SIGKILL
            self.proc.terminate()
            try:
                self.proc.wait(timeout=0.3)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self.proc.stdin is not None:
            try:
                self.proc.stdin.close()
            except OSError:
                pass


def mavsdk_inject(port: int, motor: int, failure_type: str = "OFF",
                  timeout_s: float = 20.0) -> dict[str, str]:
    """Run the MAVSDK-Python peer (tests/mavlink/peers/mavsdk_inject.py) once; its JSON verdict."""
    proc = subprocess.run([sys.executable, os.path.join(PEERS_DIR, "mavsdk_inject.py"), "--port", str(port),
                           "--motor", str(motor), "--type", failure_type, "--timeout", "10"],
                          capture_output=True, text=True, timeout=timeout_s)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode != 0 or not lines:
        raise AssertionError(f"MAVSDK peer failed (rc {proc.returncode}):\n{proc.stdout}\n"
                             f"{proc.stderr[-2000:]}")
    return json.loads(lines[-1])


def statustexts(peer: Peer, pred: Callable[[str], bool] = lambda t: True,
                timeout_s: float = 5.0) -> list[tuple[int, str]]:
    """(severity, text) of the STATUSTEXTs the peer received that satisfy ``pred``, MAVLink 2 chunks joined
    by their ``id``; waits up to ``timeout_s`` for the first one (AssertionError if none)."""
    end = time.monotonic() + timeout_s
    while True:
        found = _joined_texts(peer.received)
        hits = [(sev, text) for sev, text in found if pred(text)]
        if hits:
            return hits
        if time.monotonic() >= end:
            raise AssertionError(f"no STATUSTEXT matching within {timeout_s} s; got {[t for _, t in found]}")
        peer.pump(0.05)


def _joined_texts(messages: list[Any]) -> list[tuple[int, str]]:
    out: list[tuple[int, str]] = []
    chunks: dict[int, list[tuple[int, str]]] = {}
    severity: dict[int, int] = {}
    order: list[int] = []
    for m in messages:
        if m.get_type() != "STATUSTEXT":
            continue
        text = m.text if isinstance(m.text, str) else bytes(m.text).decode("utf-8", "replace")
        text = text.rstrip("\x00")
        msg_id = getattr(m, "id", 0)
        if not msg_id:
            out.append((m.severity, text))
            continue
        if msg_id not in chunks:
            chunks[msg_id] = []
            severity[msg_id] = m.severity
            order.append(msg_id)
        chunks[msg_id].append((m.chunk_seq, text))
    for msg_id in order:
        out.append((severity[msg_id], "".join(t for _, t in sorted(chunks[msg_id]))))
    return out
