"""A scripted coil-driver peer on a real TCP socket, for the session tests that need a misbehaving device.

It speaks the real protocol (emass.protocol frames and messages) over ``socket://127.0.0.1:PORT`` on the
wall clock, but its "physics" is a straight ramp of the magnets to their targets: it exists to make the host
face things the simulated driver does not do on purpose (another protocol version, a dropped connection at a
chosen moment, a tilt beyond the limit, lost replies). Scenario physics are tested against the real
simulated driver (``sim://``).
"""

from __future__ import annotations

import socket
import struct
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field

from emass.protocol.frames import Decoder, encode_frame, encode_message
from emass.protocol.messages import (
    PARAM_SPECS,
    SCENARIOS,
    TO_DEVICE,
    Ack,
    Arm,
    Board,
    DeviceHeartbeat,
    DeviceState,
    Disarm,
    ErrorCode,
    Estop,
    Fault,
    GetParam,
    Hello,
    HelloReply,
    MagnetState,
    MsgType,
    Nack,
    ParamValue,
    RunScenario,
    Scenario,
    ScenarioResult,
    ScenarioState,
    ScenarioStatus,
    SetParam,
    StopScenario,
    TiltSample,
    is_command,
)


@dataclass
class FakeConfig:
    protocol: int = 1
    speed_deg_s: float = 400.0
    tilt_cdeg: int = 0  # roll reported in every TILT_SAMPLE while a scenario runs
    drop_connection_after_s: float | None = None  # close the socket this long after a RUN_SCENARIO
    lose_first_reply_to: set[int] = field(default_factory=set)  # message types whose first ACK is "lost"
    noise_every_s: float | None = None  # send line noise (bytes that are no frame) this often
    noise: bytes = b"\x13\x37 line noise \xff\x00\x00"  # the line noise: not a frame, then delimiters
    streams_stop_after_s: float | None = None  # TILT/MAGNET_STATE stop this long into a scenario
    fault_after_s: float | None = None  # this long into a scenario the device faults (coils off, FAILED)
    fault: tuple[int, int] = (2, 9)  # FAULT code and detail (OVER_TEMPERATURE on coil 9)
    fault_frame: str = "after"  # the FAULT frame goes "after" or "before" the FAILED status, or is "lost"
    status_law: int = 13  # SCENARIO_STATUS.law: the law the device says it runs
    coil_count: int = 32  # what HELLO_REPLY reports (raw on the wire: any u8)
    gate_count: int = 32
    report_params: dict[int, float] = field(default_factory=dict)  # PARAM_VALUE as sent (inf, NaN too)
    report_after_set: dict[int, float] = field(default_factory=dict)  # PARAM_VALUE replying to SET_PARAM
    status_angle1_cdeg: int | None = None  # SCENARIO_STATUS.angle1_cdeg as sent (any u16)
    lose_final_status: bool = False  # the SETTLED status is "lost on the link" (not sent)
    ignore_first_arm: bool = False  # ACK the first ARM but stay IDLE (the host's mirror goes stale)


class FakeDevice:
    """Listens on 127.0.0.1; serves one connection at a time (a reconnect gets a new one)."""

    def __init__(self, cfg: FakeConfig | None = None) -> None:
        self.cfg = cfg or FakeConfig()
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(4)
        self.port = self.sock.getsockname()[1]
        self.url = f"socket://127.0.0.1:{self.port}"
        self.executed: list[tuple[int, int]] = []  # (type, seq) of every command executed
        self.received: list[tuple[int, int]] = []  # (type, seq) of every command frame received
        self.connections = 0
        self.arms_ignored = 0
        self.sent = bytearray()  # every byte sent to the host, all connections
        self.sent_at: list[tuple[float, int]] = []  # (time.monotonic(), len(sent)) after each write
        self._stop = threading.Event()
        self.accept_connections = threading.Event()
        self.accept_connections.set()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self.sock.close()
        self._thread.join(timeout=5)

    # ---------------------------------------------------------------- serving
    def _serve(self) -> None:
        self.sock.settimeout(0.05)
        while not self._stop.is_set():
            if not self.accept_connections.is_set():
                time.sleep(0.02)
                continue
            try:
                conn, _ = self.sock.accept()
            except (TimeoutError, OSError):
                continue
            self.connections += 1
            try:
                self._session(conn)
            except OSError:
                pass
            finally:
                conn.close()

    def _session(self, conn: socket.socket) -> None:
        conn.settimeout(0.005)
        dec = Decoder(TO_DEVICE)
        t0 = time.monotonic()
        seq = 0
        state = DeviceState.IDLE
        angles = [90.0, 270.0]
        targets: list[float] | None = None
        scen = 0
        run_started = 0.0
        remembered: OrderedDict[tuple[int, int], list[bytes]] = OrderedDict()
        params = {p: spec.default for p, spec in PARAM_SPECS.items()}
        next_hb = next_tilt = next_status = next_noise = 0.0
        tilt_counter = magnet_counter = 0
        faults = 0
        lost_once: set[int] = set()
        last = time.monotonic()

        def dev_us() -> int:
            return int((time.monotonic() - t0) * 1e6) & 0xFFFFFFFF

        def send(msg: object) -> bytes:
            nonlocal seq
            wire = encode_message(msg, seq)  # type: ignore[arg-type]
            seq = (seq + 1) & 0xFFFF
            put(wire)
            return wire

        def put(data: bytes) -> None:
            conn.sendall(data)
            self.sent += data
            self.sent_at.append((time.monotonic(), len(self.sent)))

        def status(st: ScenarioState, result: ScenarioResult) -> None:
            nonlocal seq
            fields = dict(device_time_us=dev_us(), scenario=scen, law=self.cfg.status_law, state=st,
                          result=result, progress_pct=100 if st == ScenarioState.SETTLED else 50,
                          elapsed_us=int((time.monotonic() - run_started) * 1e6) & 0xFFFFFFFF,
                          angle1_cdeg=int(round(angles[0] * 100)) % 36000,
                          angle2_cdeg=int(round(angles[1] * 100)) % 36000)
            if self.cfg.lose_final_status and st == ScenarioState.SETTLED:
                return
            if self.cfg.status_angle1_cdeg is None:
                send(ScenarioStatus(**fields))
            else:  # an impossible angle, as a broken device would send it (no validation)
                fields["angle1_cdeg"] = self.cfg.status_angle1_cdeg
                payload = ScenarioStatus.unchecked(**fields).to_payload()
                put(encode_frame(int(MsgType.SCENARIO_STATUS), seq, payload))
                seq = (seq + 1) & 0xFFFF

        while not self._stop.is_set():
            now = time.monotonic()
            dt = now - last
            last = now
            if self.cfg.drop_connection_after_s is not None and targets is not None and \
                    now - run_started > self.cfg.drop_connection_after_s:
                self.cfg.drop_connection_after_s = None
                return  # the "Bluetooth link dropped": the connection closes
            try:
                data = conn.recv(4096)
                if not data:
                    return
            except TimeoutError:
                data = b""
            for fr in dec.feed(data):
                msg = fr.message
                if not is_command(fr.type):
                    continue
                key = (fr.type, fr.seq)
                self.received.append(key)
                if key in remembered:  # SPEC §4: a repeated (seq, type) is not executed again
                    for w in remembered[key]:
                        put(w)
                    continue
                self.executed.append(key)
                replies: list[object] = []
                ack = Ack(acked_seq=fr.seq, acked_type=fr.type)
                if isinstance(msg, Hello):
                    replies = [ack, HelloReply(protocol=self.cfg.protocol, protocol_minor=0, fw_major=0,
                                               fw_minor=9, fw_patch=1, build_hash=b"\x01" * 8,
                                               board=Board.SIMULATED, coil_count=32, gate_count=32,
                                               capabilities=5, device_time_us=dev_us(), max_payload=96)]
                elif isinstance(msg, GetParam):
                    replies = [ack] + [ParamValue(param=p, value=v) for p, v in params.items()]
                elif isinstance(msg, SetParam):
                    params[msg.param] = msg.value
                    replies = [ack, ParamValue(param=msg.param, value=msg.value)]
                elif isinstance(msg, Arm):
                    if self.cfg.ignore_first_arm and not self.arms_ignored:
                        self.arms_ignored += 1
                    else:
                        state = DeviceState.ARMED
                    replies = [ack]
                elif isinstance(msg, Disarm | Estop):
                    if targets is not None:
                        targets = None
                    state = DeviceState.IDLE if isinstance(msg, Disarm) else DeviceState.ESTOP
                    replies = [ack]
                elif isinstance(msg, StopScenario):
                    replies = [ack]
                elif isinstance(msg, RunScenario):
                    if state != DeviceState.ARMED:
                        replies = [Nack(acked_seq=fr.seq, acked_type=fr.type, error=ErrorCode.BAD_STATE)]
                    else:
                        spec = SCENARIOS.get(Scenario(msg.scenario))
                        targets = [spec.target1_deg, spec.target2_deg] if spec else [90.0, 270.0]
                        scen = int(msg.scenario)
                        run_started = now
                        state = DeviceState.RUNNING
                        replies = [ack]
                else:
                    replies = [ack]
                wires = []
                for r in replies:
                    wires.append(self._wire(r, seq, isinstance(msg, SetParam)))
                    seq = (seq + 1) & 0xFFFF
                remembered[key] = wires
                while len(remembered) > 8:
                    remembered.popitem(last=False)
                if fr.type in self.cfg.lose_first_reply_to and fr.type not in lost_once:
                    lost_once.add(fr.type)
                    continue  # the reply is "lost on the link"; the host must retransmit
                for w in wires:
                    put(w)
                if isinstance(msg, RunScenario) and targets is not None:
                    status(ScenarioState.RUNNING, ScenarioResult.NONE)
                if isinstance(msg, StopScenario) and targets is not None:
                    targets = None
                    state = DeviceState.ARMED
                    status(ScenarioState.ABORTED, ScenarioResult.ABORTED)
            if targets is not None and self.cfg.fault_after_s is not None and \
                    now - run_started > self.cfg.fault_after_s:
                code, detail = self.cfg.fault
                targets = None
                state = DeviceState.FAULT
                faults |= 1 << (code - 1)
                fault = Fault(device_time_us=dev_us(), code=code, detail=detail)
                if self.cfg.fault_frame == "before":
                    send(fault)
                result = ScenarioResult.MAGNET_LOST if code == 4 else ScenarioResult.FAULT
                status(ScenarioState.FAILED, result)
                if self.cfg.fault_frame == "after":
                    send(fault)
            if targets is not None:
                done = True
                for i in range(2):
                    d = targets[i] - angles[i]
                    step = self.cfg.speed_deg_s * dt
                    if abs(d) > step:
                        angles[i] += step if d > 0 else -step
                        done = False
                    else:
                        angles[i] = targets[i]
                if now >= next_status:
                    next_status = now + 0.1
                    status(ScenarioState.RUNNING, ScenarioResult.NONE)
                if done:
                    targets = None
                    state = DeviceState.ARMED
                    status(ScenarioState.SETTLED, ScenarioResult.OK)
            silent = (self.cfg.streams_stop_after_s is not None and targets is not None
                      and now - run_started > self.cfg.streams_stop_after_s)
            if now >= next_tilt and not silent:
                next_tilt = now + 0.01
                tilt = self.cfg.tilt_cdeg if state == DeviceState.RUNNING else 0
                send(TiltSample(counter=tilt_counter, device_time_us=dev_us(), roll_cdeg=tilt, pitch_cdeg=0))
                tilt_counter = (tilt_counter + 1) & 0xFFFF
                if tilt_counter % 5 == 0:
                    send(MagnetState(counter=magnet_counter, device_time_us=dev_us(),
                                     angle1_cdeg=int(round(angles[0] * 100)) % 36000, velocity1_ddeg_s=0,
                                     angle2_cdeg=int(round(angles[1] * 100)) % 36000, velocity2_ddeg_s=0,
                                     flags=3))
                    magnet_counter = (magnet_counter + 1) & 0xFFFF
            if self.cfg.noise_every_s and now >= next_noise:
                next_noise = now + self.cfg.noise_every_s
                put(self.cfg.noise)
            if now >= next_hb:
                next_hb = now + 0.2
                send(DeviceHeartbeat(device_time_us=dev_us(), state=state, faults=faults, rx_frames=0,
                                     rx_errors=0, tx_dropped=0))

    def _wire(self, r: object, seq: int, after_set: bool) -> bytes:
        """A reply's wire bytes; the values the configuration asks for are written raw (no validation)."""
        if isinstance(r, ParamValue):
            table = self.cfg.report_after_set if after_set else self.cfg.report_params
            if int(r.param) in table:
                payload = struct.pack("<Bf", int(r.param), table[int(r.param)])
                return encode_frame(int(MsgType.PARAM_VALUE), seq, payload)
        if isinstance(r, HelloReply) and (self.cfg.coil_count, self.cfg.gate_count) != (32, 32):
            p = bytearray(r.to_payload())
            p[14], p[15] = self.cfg.coil_count, self.cfg.gate_count
            return encode_frame(int(MsgType.HELLO_REPLY), seq, bytes(p))
        return encode_message(r, seq)  # type: ignore[arg-type]

    def executed_types(self) -> list[int]:
        return [t for t, _ in self.executed]

    def count(self, msg_type: MsgType) -> int:
        return sum(1 for t, _ in self.executed if t == msg_type)
