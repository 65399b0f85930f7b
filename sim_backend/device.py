"""The simulated coil driver: protocol/SPEC.md's device side on top of the physics plant, in lockstep.

:class:`SimDevice` behaves like the firmware (issue 5) as SPEC.md defines it: handshake, parameters with
their SPEC §3.4 ranges, arming, the host-heartbeat watchdog, ESTOP, latched faults that de-energise every
coil first, one ACK or NACK per command with the 8-entry duplicate suppression of SPEC §4, per-stream
counters and rate-limited streams, scenarios run by the physics engineer's control laws on the positions
*estimated from the gates* (:mod:`emass.sim_backend.estimator`).

Time: the device runs a fixed control loop (``loop_dt_s``, 1 ms by default, like a firmware main loop) and
advances the plant with it; :meth:`SimDevice.run_until` moves device, plant and link together to a given
simulation time. Nothing here reads the wall clock, so the same run gives the same bytes on any machine.

Bytes: the device reads what the host → device channel of an :class:`~emass.sim_backend.link.ImpairedLink`
delivers and writes into the device → host channel, whose (paced) backlog stands for the firmware's transmit
ring: a frame that does not fit is dropped and counted in ``tx_dropped``. A dropped frame still consumes its
``seq``, so the host's seq-gap count covers it.

Choices where SPEC.md leaves room (the firmware may differ; the conformance suite accepts either where the
SPEC does):

* SET_COIL while disarmed is NACKed ``NOT_ARMED``, while a scenario runs ``BAD_STATE`` (the scenario owns
  the coils); RUN_SCENARIO / STEP_MAGNET while not armed ``BAD_STATE`` (SPEC §3.3).
* A law asking for more than ``MAX_COILS_ON`` coils gets the ones nearest a magnet (controller.CoilLimiter);
  the improved law uses two per magnet, eq. 13 asks for every coil ahead of the magnet.
* Duty (``COIL_DUTY_LIMIT``) is booked as PWM duty ``|I| / I_MAX_A``; a coil at it latches
  ``OVER_TEMPERATURE``, one on for longer than ``COIL_MAX_ON_S`` in a row ``COIL_ON_TIME``. A SET_COIL
  pulse simply ends at its ``max_on_ms``.
* STEP_MAGNET runs the improved law to the centre of the coil ``steps`` away (eq. 13 at I_MAX_A overshoots
  a short step by several coils) and refuses a step onto or past the other magnet (``OUT_OF_RANGE``).
* ``BAD_COMMAND``: after 10 NACKs within 1 s (at most one a second), coils off first like every fault.
* The final SCENARIO_STATUS is repeated twice at ``STATUS_RATE_HZ``; stream frames may fill only half of
  the transmit ring, so that replies, statuses, faults and heartbeats get through a saturated link.
"""

from __future__ import annotations

import subprocess
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from emass.protocol.errors import ConfigError
from emass.protocol.frames import Decoder, Frame, encode_message
from emass.protocol.messages import (
    MAX_PAYLOAD,
    PARAM_SPECS,
    PROTOCOL_MINOR,
    PROTOCOL_VERSION,
    STREAM_TYPES,
    Ack,
    Board,
    Capability,
    CoilState,
    ControlLaw,
    DeviceHeartbeat,
    DeviceState,
    ErrorCode,
    Fault,
    FaultCode,
    GateEvent,
    GetParam,
    HelloReply,
    MagnetState,
    Message,
    MsgType,
    Nack,
    Param,
    ParamValue,
    ResetCause,
    RunFlags,
    RunScenario,
    ScenarioResult,
    ScenarioState,
    ScenarioStatus,
    SetCoil,
    SetEstimate,
    SetParam,
    StepMagnet,
    TiltSample,
    is_command,
    to_f32,
)
from emass.sim_backend.controller import (
    CoilLimiter,
    ScenarioTarget,
    SettleTracker,
    make_law,
    progress_pct,
    resolve_scenario,
)
from emass.sim_backend.estimator import (
    EstimatorConfig,
    GateEstimator,
    PhysicsMotionModel,
    wrap_deg,
)
from emass.sim_backend.link import TIME_EPS_S, ImpairedLink

FW_VERSION = (0, 1, 0)
"""Version of the simulated driver reported in HELLO_REPLY."""
HEARTBEAT_PERIOD_S = 0.2
"""Device HEARTBEAT at 5 Hz (SPEC §4)."""
IMU_RATE_HZ = 100.0
"""The IMU is read at least this often (the TILT_LIMIT interlock), whatever TILT_RATE_HZ is."""
PLANT_BATCH_S = 0.01
"""Longest deferral of the plant while it rests with every coil off (see SimDevice._advance_plant)."""
TX_BUFFER_BYTES = 512
"""Transmit ring of the simulated firmware (the real one has a comparable ring per UART)."""
STREAM_TX_SHARE_BYTES = 256
"""Stream frames are queued only while the ring holds less than this (see SimDevice._send)."""
FINAL_STATUS_REPEATS = 2
"""Extra copies of a scenario's final SCENARIO_STATUS (at STATUS_RATE_HZ): the end is sent only on a
state change, and a host on a lossy link must not miss it."""
BAD_COMMAND_COUNT = 10
BAD_COMMAND_WINDOW_S = 1.0
"""FAULT BAD_COMMAND (informational) after this many NACKs within this window."""
DUPLICATE_MEMORY = 8
"""Commands remembered for duplicate suppression (SPEC §4)."""
POLARITY = (1, -1)
"""Magnet polarities (ARCHITECTURE.md): magnet 1 +1, magnet 2 −1."""
VALID_LAWS = frozenset({ControlLaw.STEPPING, ControlLaw.IMPROVED, ControlLaw.EQ11, ControlLaw.EQ12,
                        ControlLaw.EQ13})
LATCHING = frozenset(c for c in FaultCode if c.latches)


def git_build_hash() -> bytes:
    """First 8 bytes of the git commit of this source tree (zeros if git cannot tell)."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent,
                             capture_output=True, text=True, timeout=5, check=True).stdout.strip()
        return bytes.fromhex(out)[:8]
    except (OSError, subprocess.SubprocessError, ValueError):
        return bytes(8)


_BUILD_HASH: bytes | None = None


def build_hash() -> bytes:
    global _BUILD_HASH
    if _BUILD_HASH is None:
        _BUILD_HASH = git_build_hash()
    return _BUILD_HASH


@dataclass(slots=True)
class DeviceOptions:
    """How the simulated driver is built (what HELLO_REPLY announces) and run."""

    imu: bool = True
    bidirectional: bool = True
    seed: int = 0
    loop_dt_s: float = 0.001
    ideal_sensing: bool = False
    """Force IDEAL_SENSING on for every scenario (the ``ideal_sensing`` option; RUN_SCENARIO bit0 too)."""
    mechanism_path: str | None = None
    """A physics TOML file; None = the physics default."""
    record_tx: bool = False
    """Keep (seq, type, stream counter) of every frame put on the link in ``counters.tx_log`` (tests)."""

    def __post_init__(self) -> None:
        if not 1e-5 <= self.loop_dt_s <= 0.01:
            raise ConfigError(f"device option loop_dt_s must be within 1e-05..0.01 s, got {self.loop_dt_s!r}")

    @property
    def capabilities(self) -> int:
        caps = Capability.SIMULATED
        if self.imu:
            caps |= Capability.IMU
        if self.bidirectional:
            caps |= Capability.BIDIRECTIONAL
        return int(caps)


@dataclass(slots=True)
class DeviceCounters:
    """What the device did, for tests and the demo (not on the wire except rx/tx in HEARTBEAT)."""

    frames_sent: int = 0
    tx_dropped: int = 0
    commands_executed: int = 0
    duplicates_suppressed: int = 0
    nacks: int = 0
    executions: dict[tuple[int, int], int] = field(default_factory=dict)
    """(seq, type) -> how many times it was executed (SPEC §4: never more than once within 8 commands)."""
    tx_log: list[tuple[int, int, int | None]] = field(default_factory=list)
    """With ``DeviceOptions.record_tx``: (seq, type, stream counter or None) of each frame sent."""


@dataclass(slots=True)
class _ManualCoil:
    current_a: float
    off_at_s: float


@dataclass(slots=True)
class _Run:
    """A running scenario."""

    target: ScenarioTarget
    law_id: int
    law: object
    ideal: bool
    start_s: float
    start_deg: tuple[float, float]
    settle: SettleTracker
    timeout_s: float
    state: ScenarioState = ScenarioState.RUNNING
    result: ScenarioResult = ScenarioResult.NONE
    next_status_s: float = 0.0
    settled_at_s: float | None = None
    final_repeats: int = 0
    """The final status is sent twice more at STATUS_RATE_HZ, so that a lossy link rarely loses the end."""


class SimDevice:
    """The simulated coil driver (see the module docstring)."""

    def __init__(self, link: ImpairedLink, options: DeviceOptions | None = None,
                 start_s: float = 0.0) -> None:
        from emass.sim_backend.physics.config import load_config
        from emass.sim_backend.physics.plant import Plant

        self.options = options or DeviceOptions()
        self.link = link
        mechanism = load_config(self.options.mechanism_path)
        if not self.options.bidirectional:
            # the prototype's switches: the plant (and the laws) can only switch a coil on
            mechanism = mechanism.replace(**{"drive.driver": "unidirectional"})
        self.mechanism = mechanism
        self.plant = Plant(self.mechanism, seed=self.options.seed)
        self.coil_count = self.mechanism.geometry.n_coils
        self.t_s = start_s
        self._ticks = 0
        self._boot_s = start_s
        # as applied: binary32 like every value that crossed the wire (SPEC §3.4)
        self.params: dict[Param, float] = {p: to_f32(spec.default) for p, spec in PARAM_SPECS.items()}
        self.state = DeviceState.IDLE
        self.faults = 0
        self.counters = DeviceCounters()
        self._seq = 0
        self._rx_errors_seen = 0
        self._decoder = Decoder("to_device", on_reject=self._on_reject)
        self._replies: OrderedDict[tuple[int, int], list[Message]] = OrderedDict()
        self._nack_times: deque[float] = deque()
        self._bad_command_sent_s = -float("inf")
        self._last_host_frame_s = start_s
        self._next_heartbeat_s = start_s
        self._next_tilt_s = start_s
        self._next_magnet_s = start_s
        self._next_coil_state_s = start_s
        self._stream_counter = {MsgType.GATE_EVENT: 0, MsgType.TILT_SAMPLE: 0, MsgType.COIL_STATE: 0,
                                MsgType.MAGNET_STATE: 0}
        self._coil_a = [0.0] * self.coil_count
        self._manual: dict[int, _ManualCoil] = {}
        self._limiter = CoilLimiter(count=self.coil_count)
        self._run: _Run | None = None
        self._hold_coils: dict[int, float] = {}
        self._tilt_tare = (0.0, 0.0)
        self._plant_t_s = start_s
        self._next_imu_s = start_s
        self._imu_tilt = self.plant.tilt_deg() if self.options.imu else (0.0, 0.0)
        geo = self.mechanism.geometry
        self.estimator = GateEstimator(
            (self.params[Param.PARK_DEG_1], self.params[Param.PARK_DEG_2]),
            EstimatorConfig(coil_count=geo.n_coils, radius_m=geo.radius_m,
                            magnet_length_m=geo.magnet_length_m),
            time_s=start_s, model=PhysicsMotionModel(self.mechanism))
        self.estimator.config.edge_grace_s = self._edge_grace_s()
        # debounce: raw state per gate, when it last changed, and the state reported
        self._gate_raw = list(self.plant.gate_blocked)
        self._gate_raw_since = [start_s] * self.coil_count
        self._gate_reported = list(self._gate_raw)
        self._gate_pending: list[int] = []
        # SPEC §3.6: FAULT RESET once after a reset (a simulated power-on)
        self._send(Fault(device_time_us=self.device_time_us(), code=FaultCode.RESET,
                         detail=int(ResetCause.POWER_ON)))

    # ================================================================== time

    def device_time_us(self, t_s: float | None = None) -> int:
        t = self.t_s if t_s is None else t_s
        return int(round((t - self._boot_s) * 1e6)) & 0xFFFF_FFFF

    def run_until(self, t_s: float) -> None:
        """Run the control loop (and with it plant and link) up to simulation time ``t_s``."""
        dt = self.options.loop_dt_s
        while True:
            # tick times from an integer count: no drift from adding dt a million times
            t_next = self._boot_s + (self._ticks + 1) * dt
            if t_next > t_s + TIME_EPS_S:
                break
            self._ticks += 1
            self._tick(t_next)
        if t_s > self.t_s:
            # a partial loop period: deliver host bytes that arrived, without a control update
            self._poll_rx(t_s)

    def next_output_s(self) -> float | None:
        """When the next device byte reaches the host (None if nothing is in flight)."""
        return self.link.to_host.next_arrival_s()

    # ================================================================== loop

    def _tick(self, t_s: float) -> None:
        dt = t_s - self.t_s
        self.t_s = t_s
        self._advance_plant(t_s)
        self._read_imu(t_s)
        self._poll_rx(t_s)
        self._debounce(t_s)
        self._watchdog(t_s)
        self._control(t_s, dt)
        self._streams(t_s)

    def _advance_plant(self, t_s: float, force: bool = False) -> None:
        """Bring the plant to ``t_s``. While it is at rest with every coil off nothing can change but the
        (damped) tilt, so the plant is then advanced in batches of up to PLANT_BATCH_S: a simulation-speed
        measure only, it does not change what the device sees beyond delaying a magnet pushed off its rest
        by the other's repulsion by at most that long."""
        dt = t_s - self._plant_t_s
        if dt <= 0:
            return
        if not force and dt < PLANT_BATCH_S and not any(self._coil_a):
            v = self.plant.velocities_deg_s
            if v[0] == 0.0 and v[1] == 0.0 and not self.plant.coil_currents_a.any():
                return
        self._plant_t_s = t_s
        for edge in self.plant.advance(dt):
            self._raw_gate_edge(edge.gate, edge.blocked, self._boot_s + edge.t_s)

    def _read_imu(self, t_s: float) -> None:
        """Sample the IMU at IMU_RATE_HZ (or the faster TILT_RATE_HZ) and apply the TILT_LIMIT interlock."""
        if not self.options.imu or t_s < self._next_imu_s:
            return
        rate = max(IMU_RATE_HZ, self.params[Param.TILT_RATE_HZ])
        self._next_imu_s = max(self._next_imu_s + 1.0 / rate, t_s)
        self._advance_plant(t_s, force=True)
        self._imu_tilt = self.plant.tilt_deg()
        tilt = max(abs(self._imu_tilt[0]), abs(self._imu_tilt[1]))
        if self._armed() and tilt > self.params[Param.TILT_LIMIT_DEG]:
            self._fault(FaultCode.TILT_LIMIT, 0)

    def _poll_rx(self, t_s: float) -> None:
        data = self.link.to_device.receive(t_s)
        if not data:
            return
        for frame in self._decoder.feed(data):
            self._last_host_frame_s = t_s
            self._handle(frame)

    # ------------------------------------------------------------------ gates

    def _raw_gate_edge(self, gate: int, blocked: bool, time_s: float) -> None:
        g = gate % self.coil_count
        if self._gate_raw[g] == blocked:
            return
        self._gate_raw[g] = blocked
        self._gate_raw_since[g] = time_s
        if g not in self._gate_pending:
            self._gate_pending.append(g)

    def _debounce(self, t_s: float) -> None:
        """Report a gate edge once the raw level has been stable for GATE_DEBOUNCE_US (timestamp = edge)."""
        if not self._gate_pending:
            return
        hold = self.params[Param.GATE_DEBOUNCE_US] * 1e-6
        ready = [g for g in self._gate_pending if t_s - self._gate_raw_since[g] >= hold - 1e-12]
        for g in sorted(ready, key=lambda g: self._gate_raw_since[g]):
            self._gate_pending.remove(g)
            blocked = self._gate_raw[g]
            if blocked == self._gate_reported[g]:
                continue  # a glitch shorter than the debounce time
            self._gate_reported[g] = blocked
            t_edge = self._gate_raw_since[g]
            self._send_stream(GateEvent(counter=0, device_time_us=self.device_time_us(t_edge), gate=g,
                                        blocked=int(blocked)))
            # the estimator knows the coil commands (_apply), so it tells a pass from a reversal itself
            lost = self.estimator.on_edge(g, blocked, t_edge)
            ideal_run = self._running() and self._run is not None and self._run.ideal
            if lost is not None and not ideal_run:  # an ideal-sensing run does not use the estimate
                self._fault(FaultCode.MAGNET_LOST, lost.magnet)

    # ------------------------------------------------------------------ safety

    def _armed(self) -> bool:
        return self.state in (DeviceState.ARMED, DeviceState.RUNNING)

    def _watchdog(self, t_s: float) -> None:
        # ">=": the coils are off once WATCHDOG_TIMEOUT_S has passed, not one loop later
        timeout_s = self.params[Param.WATCHDOG_TIMEOUT_S]
        if self._armed() and t_s - self._last_host_frame_s >= timeout_s - TIME_EPS_S:
            self._fault(FaultCode.WATCHDOG, 0)

    def _coils_off(self) -> None:
        """De-energise every coil now (before anything else is reported)."""
        self._manual.clear()
        self._hold_coils.clear()
        changed = any(self._coil_a)
        self._apply([0.0] * self.coil_count)
        self._limiter.off_all()
        if changed:
            self._send_coil_state()

    def _apply(self, currents_a: list[float]) -> None:
        """Command the coils (plant) and tell the estimator (it predicts from the device's own commands)."""
        self._advance_plant(self.t_s, force=True)  # the old currents acted until now
        self._coil_a = currents_a
        self.plant.set_coil_currents(currents_a)
        self.estimator.set_coil_currents(currents_a, self.t_s)

    def _fault(self, code: FaultCode, detail: int) -> None:
        """SPEC §3.6: coils off first, then the FAULT frame; latching codes put the device in FAULT."""
        self._coils_off()
        if self._run is not None and self._run.state == ScenarioState.RUNNING:
            result = ScenarioResult.MAGNET_LOST if code == FaultCode.MAGNET_LOST else ScenarioResult.FAULT
            self._end_run(ScenarioState.FAILED, result)
        self._send(Fault(device_time_us=self.device_time_us(), code=code, detail=detail & 0xFF))
        if code in LATCHING:
            self.faults |= code.mask
            if self.state != DeviceState.ESTOP:
                self.state = DeviceState.FAULT

    # ------------------------------------------------------------------ control

    def _control(self, t_s: float, dt: float) -> None:
        p = self.params
        if not self._armed():
            if any(self._coil_a):
                self._coils_off()
            return
        request = [0.0] * self.coil_count
        run = self._run
        if run is not None and run.state == ScenarioState.RUNNING:
            angles, velocities = self._positions(run.ideal)
            request = list(run.law.currents(t_s - run.start_s, angles, velocities))  # type: ignore[attr-defined]
            i_max = p[Param.I_MAX_A]
            request = [max(-i_max, min(i_max, c)) for c in request]
            if not self.options.bidirectional:
                request = [max(0.0, c) for c in request]
            request = self._limiter.select(request, angles, int(p[Param.MAX_COILS_ON]))
            self._scenario_progress(t_s, angles)
        else:
            for i, h in self._hold_coils.items():
                request[i] = h
        for i, mc in list(self._manual.items()):
            if t_s >= mc.off_at_s:
                del self._manual[i]  # its requested on-time is over
            else:
                request[i] = mc.current_a
        if request != self._coil_a:
            self._apply(request)
            self._send_coil_state()
        event = self._limiter.account(t_s, dt, self._coil_a, p[Param.DUTY_WINDOW_S], p[Param.COIL_DUTY_LIMIT],
                                      p[Param.COIL_MAX_ON_S], p[Param.I_MAX_A])
        if event is not None:
            self._fault(FaultCode.COIL_ON_TIME if event.kind == "on_time" else FaultCode.OVER_TEMPERATURE,
                        event.coil)

    def _positions(self, ideal: bool) -> tuple[tuple[float, float], tuple[float, float]]:
        if ideal:
            self._advance_plant(self.t_s, force=True)
            a = self.plant.angles_deg
            v = self.plant.velocities_deg_s
            return (float(a[0]), float(a[1])), (float(v[0]), float(v[1]))
        self.estimator.predict(self.t_s)
        return self.estimator.angles_deg(), self.estimator.velocities_deg_s()

    def _scenario_progress(self, t_s: float, angles: tuple[float, float]) -> None:
        run = self._run
        assert run is not None
        if run.settle.update(t_s, angles):
            self._end_run(ScenarioState.SETTLED, ScenarioResult.OK)
            hold = self.params[Param.HOLD_CURRENT_A]
            if hold > 0:
                # keep the target coils on (a positive current attracts magnet 1, a negative one magnet 2)
                for m, tgt in enumerate(run.target.targets_deg):
                    coil = int(round(wrap_deg(tgt) / (360.0 / self.coil_count))) % self.coil_count
                    sign = POLARITY[m] if self.options.bidirectional else 1
                    self._hold_coils[coil] = sign * hold
            return
        if t_s - run.start_s >= run.timeout_s:
            self._end_run(ScenarioState.FAILED, ScenarioResult.TIMEOUT)
            return
        if t_s >= run.next_status_s:
            self._send_status()

    def _end_run(self, state: ScenarioState, result: ScenarioResult) -> None:
        run = self._run
        assert run is not None
        run.state = state
        run.result = result
        run.settled_at_s = self.t_s
        if self.state == DeviceState.RUNNING:
            self.state = DeviceState.ARMED
        # scenario coils off (the next control step applies HOLD_CURRENT_A if set)
        if any(self._coil_a):
            self._apply([0.0] * self.coil_count)
            self._send_coil_state()
        self._send_status()

    # ------------------------------------------------------------------ streams

    def _streams(self, t_s: float) -> None:
        p = self.params
        if t_s >= self._next_heartbeat_s:
            self._next_heartbeat_s = t_s + HEARTBEAT_PERIOD_S
            st = self._decoder.stats
            self._send(DeviceHeartbeat(device_time_us=self.device_time_us(), state=self.state,
                                       faults=self.faults, rx_frames=st.frames & 0xFFFF,
                                       rx_errors=st.resyncs & 0xFFFF,
                                       tx_dropped=self.counters.tx_dropped & 0xFFFF))
        run = self._run
        if (run is not None and run.state != ScenarioState.RUNNING
                and run.final_repeats < FINAL_STATUS_REPEATS and t_s >= run.next_status_s):
            run.final_repeats += 1
            self._send_status()
        rate = p[Param.TILT_RATE_HZ]
        if self.options.imu and rate > 0 and t_s >= self._next_tilt_s:
            self._next_tilt_s = max(self._next_tilt_s + 1.0 / rate, t_s)
            roll, pitch = self._imu_tilt
            r = _clamp_i16(round((roll - self._tilt_tare[0]) * 100))
            q = _clamp_i16(round((pitch - self._tilt_tare[1]) * 100))
            self._send_stream(TiltSample(counter=0, device_time_us=self.device_time_us(), roll_cdeg=r,
                                         pitch_cdeg=q))
        rate = p[Param.MAGNET_STATE_RATE_HZ]
        if rate > 0 and t_s >= self._next_magnet_s:
            self._next_magnet_s = max(self._next_magnet_s + 1.0 / rate, t_s)
            self.estimator.predict(t_s)
            a = self.estimator.angles_deg()
            v = self.estimator.velocities_deg_s()
            self._send_stream(MagnetState(
                counter=0, device_time_us=self.device_time_us(),
                angle1_cdeg=_cdeg(a[0]), velocity1_ddeg_s=_clamp_i16(round(v[0] * 10)),
                angle2_cdeg=_cdeg(a[1]), velocity2_ddeg_s=_clamp_i16(round(v[1] * 10)),
                flags=self.estimator.flags()))
        rate = p[Param.COIL_STATE_RATE_HZ]
        if rate > 0 and t_s >= self._next_coil_state_s:
            self._send_coil_state()

    def _send_coil_state(self) -> None:
        rate = self.params[Param.COIL_STATE_RATE_HZ]
        self._next_coil_state_s = self.t_s + (1.0 / rate if rate > 0 else float("inf"))
        ma = [int(round(c * 1000.0)) for c in self._coil_a]
        self._send_stream(CoilState.from_currents(0, self.device_time_us(), ma))

    def _send_status(self) -> None:
        run = self._run
        if run is None:
            return
        run.next_status_s = self.t_s + 1.0 / self.params[Param.STATUS_RATE_HZ]
        angles, _ = self._positions(run.ideal)
        elapsed = (self.t_s - run.start_s) if run.settled_at_s is None else (run.settled_at_s - run.start_s)
        self._send(ScenarioStatus(
            device_time_us=self.device_time_us(), scenario=run.target.scenario, law=run.law_id,
            state=run.state, result=run.result,
            progress_pct=100 if run.result == ScenarioResult.OK else
            progress_pct(run.start_deg, run.target.targets_deg, angles),
            elapsed_us=int(round(elapsed * 1e6)) & 0xFFFF_FFFF,
            angle1_cdeg=_cdeg(angles[0]), angle2_cdeg=_cdeg(angles[1])))

    def _send_stream(self, msg: Message) -> None:
        t = msg.TYPE
        msg.counter = self._stream_counter[t]  # type: ignore[attr-defined]
        self._stream_counter[t] = (self._stream_counter[t] + 1) & 0xFFFF
        self._send(msg)

    def _send(self, msg: Message) -> None:
        seq = self._seq
        wire = encode_message(msg, seq)
        self._seq = (self._seq + 1) & 0xFFFF
        # streams may fill only part of the ring: on a slow link (an HC-05 at 9600 baud carries 960 bytes/s,
        # TILT_SAMPLE at 100 Hz alone needs 1600) they are dropped first, and replies, statuses, faults and
        # heartbeats still get through
        room = STREAM_TX_SHARE_BYTES if msg.TYPE in STREAM_TYPES else TX_BUFFER_BYTES
        if self.link.to_host.backlog_bytes(self.t_s) + len(wire) > room:
            self.counters.tx_dropped += 1
            return
        self.counters.frames_sent += 1
        if self.options.record_tx:
            self.counters.tx_log.append((seq, int(msg.TYPE), getattr(msg, "counter", None)))
        self.link.to_host.send(wire, self.t_s)

    # ================================================================== commands

    def _on_reject(self, msg_type: int, seq: int, reason: str) -> None:
        """Decoder callback for CRC-valid frames it dropped: NACK commands (SPEC §2.1, §4)."""
        self._last_host_frame_s = self.t_s  # a CRC-valid frame: the host is alive
        if not is_command(msg_type):
            return
        error = ErrorCode.UNKNOWN_TYPE if reason == "unknown_type" else ErrorCode.BAD_LENGTH

        def refuse() -> list[Message]:
            nack = Nack(acked_seq=seq, acked_type=msg_type, error=error)
            self._send(nack)
            return [nack]

        self._reply_once(seq, msg_type, refuse)

    def _note_bad_command(self, error: int) -> None:
        """SPEC §3.6 BAD_COMMAND (informational, not latched): BAD_COMMAND_COUNT NACKs within
        BAD_COMMAND_WINDOW_S; reported at most once per window; detail = the last error code."""
        t = self.t_s
        self._nack_times.append(t)
        while self._nack_times and t - self._nack_times[0] > BAD_COMMAND_WINDOW_S:
            self._nack_times.popleft()
        if len(self._nack_times) >= BAD_COMMAND_COUNT and t - self._bad_command_sent_s > BAD_COMMAND_WINDOW_S:
            self._bad_command_sent_s = t
            # SPEC §3.6: every fault, this informational one too, de-energises every coil first
            self._fault(FaultCode.BAD_COMMAND, error)

    def _handle(self, frame: Frame) -> None:
        if frame.type == MsgType.HEARTBEAT:
            return  # its arrival fed the watchdog
        if not is_command(frame.type):
            return
        msg = frame.message
        assert msg is not None
        self._reply_once(frame.seq, frame.type, lambda: self._execute(frame.seq, msg))

    def _reply_once(self, seq: int, msg_type: int, execute: Callable[[], list[Message]]) -> None:
        """Execute (seq, type) once; a repeat within the last 8 commands re-sends the remembered reply.

        ``execute`` runs the command, sends its reply and returns it (to be remembered)."""
        key = (seq, msg_type)
        remembered = self._replies.get(key)
        if remembered is not None:
            self.counters.duplicates_suppressed += 1
            for m in remembered:
                self._send(m)
            return
        replies: list[Message] = execute()
        self.counters.executions[key] = self.counters.executions.get(key, 0) + 1
        self.counters.commands_executed += 1
        if isinstance(replies[0], Nack):
            self.counters.nacks += 1
            self._note_bad_command(int(replies[0].error))
        self._replies[key] = replies
        while len(self._replies) > DUPLICATE_MEMORY:
            self._replies.popitem(last=False)

    def _execute(self, seq: int, msg: Message) -> list[Message]:
        """Run one command; returns the reply (ACK/NACK first, then its data), already sent."""
        handler = _HANDLERS.get(msg.TYPE)
        t = int(msg.TYPE)
        if handler is None:
            reply: list[Message] = [Nack(acked_seq=seq, acked_type=t, error=ErrorCode.UNKNOWN_TYPE)]
            self._send(reply[0])
            return reply
        error, data, after = handler(self, msg)
        if error is not None:
            reply = [Nack(acked_seq=seq, acked_type=t, error=error)]
            self._send(reply[0])
            return reply
        reply = [Ack(acked_seq=seq, acked_type=t), *data]
        for m in reply:  # SPEC §4: the ACK goes before any data the command produces
            self._send(m)
        if after is not None:
            after()
        return reply

    # Each handler returns (error or None, data messages to send after the ACK, an action to run after).

    def _cmd_hello(self, msg: Message) -> _Result:
        return None, [HelloReply(
            protocol=PROTOCOL_VERSION, protocol_minor=PROTOCOL_MINOR, fw_major=FW_VERSION[0],
            fw_minor=FW_VERSION[1], fw_patch=FW_VERSION[2], build_hash=build_hash(), board=Board.SIMULATED,
            coil_count=self.coil_count, gate_count=self.coil_count, capabilities=self.options.capabilities,
            device_time_us=self.device_time_us(), max_payload=MAX_PAYLOAD)], None

    def _cmd_arm(self, msg: Message) -> _Result:
        if self.faults or self.state == DeviceState.FAULT:
            return ErrorCode.FAULT_ACTIVE, [], None
        if self.state == DeviceState.ESTOP:
            return ErrorCode.BAD_STATE, [], None
        if self.state == DeviceState.IDLE:
            self.state = DeviceState.ARMED
            self._last_host_frame_s = self.t_s
        return None, [], None

    def _stop_everything(self) -> None:
        if self._run is not None and self._run.state == ScenarioState.RUNNING:
            self._coils_off()
            self._end_run(ScenarioState.ABORTED, ScenarioResult.ABORTED)
        self._coils_off()

    def _cmd_disarm(self, msg: Message) -> _Result:
        self._stop_everything()
        self.state = DeviceState.FAULT if self.faults else DeviceState.IDLE
        return None, [], None

    def _cmd_estop(self, msg: Message) -> _Result:
        self._stop_everything()
        self.state = DeviceState.ESTOP
        return None, [], None

    def _running(self) -> bool:
        return self._run is not None and self._run.state == ScenarioState.RUNNING

    def _cmd_set_param(self, msg: Message) -> _Result:
        assert isinstance(msg, SetParam)
        spec = PARAM_SPECS.get(msg.param)  # type: ignore[call-overload]
        if spec is None:
            return ErrorCode.BAD_PARAM, [], None
        if self._running():
            return ErrorCode.BAD_STATE, [], None
        try:
            value = spec.check(float(msg.value))
        except ConfigError:
            return ErrorCode.OUT_OF_RANGE, [], None
        self.params[spec.param] = value
        if spec.param == Param.GATE_DEBOUNCE_US:
            self.estimator.config.edge_grace_s = self._edge_grace_s()
        return None, [ParamValue(param=spec.param, value=value)], None

    def _edge_grace_s(self) -> float:
        """How late a gate edge can reach the estimator: sensor latency and jitter, debounce, one loop."""
        s = self.mechanism.sensors
        return (s.gate_latency_s + s.gate_jitter_s + self.params[Param.GATE_DEBOUNCE_US] * 1e-6
                + self.options.loop_dt_s)

    def _cmd_get_param(self, msg: Message) -> _Result:
        assert isinstance(msg, GetParam)
        if msg.param == 0xFF:
            return None, [ParamValue(param=p, value=v) for p, v in sorted(self.params.items())], None
        if msg.param not in self.params:
            return ErrorCode.BAD_PARAM, [], None
        return None, [ParamValue(param=Param(msg.param), value=self.params[Param(msg.param)])], None

    def _cmd_set_coil(self, msg: Message) -> _Result:
        assert isinstance(msg, SetCoil)
        p = self.params
        if msg.coil >= self.coil_count:
            return ErrorCode.OUT_OF_RANGE, [], None
        if not self._armed():
            return ErrorCode.NOT_ARMED, [], None
        if self._running():
            return ErrorCode.BAD_STATE, [], None  # the scenario owns the coils
        if msg.current_ma < 0 and not self.options.bidirectional:
            return ErrorCode.OUT_OF_RANGE, [], None
        if abs(msg.current_ma) > p[Param.I_MAX_A] * 1000.0 + 1e-6 \
                or msg.max_on_ms > p[Param.COIL_MAX_ON_S] * 1000.0 + 1e-6:
            return ErrorCode.OUT_OF_RANGE, [], None
        if msg.current_ma == 0:
            self._manual.pop(msg.coil, None)
            return None, [], None
        on = {i for i, c in enumerate(self._coil_a) if c} | set(self._manual)
        if msg.coil not in on and len(on) >= int(p[Param.MAX_COILS_ON]):
            return ErrorCode.LIMIT, [], None
        if self._limiter.duty(msg.coil, p[Param.DUTY_WINDOW_S]) >= p[Param.COIL_DUTY_LIMIT]:
            return ErrorCode.LIMIT, [], None
        on_s = msg.max_on_ms / 1000.0 if msg.max_on_ms else p[Param.COIL_MAX_ON_S]
        self._hold_coils.clear()
        self._manual[msg.coil] = _ManualCoil(msg.current_ma / 1000.0, self.t_s + on_s)
        return None, [], None

    def _cmd_run_scenario(self, msg: Message) -> _Result:
        assert isinstance(msg, RunScenario)
        if msg.law != ControlLaw.DEFAULT and msg.law not in VALID_LAWS:
            return ErrorCode.BAD_LAW, [], None
        if msg.scenario > 5:
            return ErrorCode.OUT_OF_RANGE, [], None
        if msg.scenario == 0:
            if msg.target1_cdeg >= 36000 or msg.target2_cdeg >= 36000:
                return ErrorCode.OUT_OF_RANGE, [], None
            if any(c >= self.coil_count for c in (*msg.coils1, *msg.coils2)):
                return ErrorCode.OUT_OF_RANGE, [], None
        if self.state != DeviceState.ARMED or self._running():
            return ErrorCode.BAD_STATE, [], None
        law_id = int(msg.law) if msg.law != ControlLaw.DEFAULT else int(self.params[Param.CONTROL_LAW])
        ideal = bool(msg.flags & RunFlags.IDEAL_SENSING) or self.options.ideal_sensing
        target = resolve_scenario(int(msg.scenario), (msg.target1_cdeg / 100.0, msg.target2_cdeg / 100.0),
                                  (tuple(msg.coils1), tuple(msg.coils2)),
                                  (self.params[Param.PARK_DEG_1], self.params[Param.PARK_DEG_2]))
        return None, [], lambda: self._start(target, law_id, ideal)

    def _start(self, target: ScenarioTarget, law_id: int, ideal: bool) -> None:
        p = self.params
        self._manual.clear()
        self._hold_coils.clear()
        start, _ = self._positions(ideal)
        law = make_law(law_id, target, start, p, self.mechanism)
        settle = SettleTracker(target.targets_deg, p[Param.SETTLE_TOL_DEG], p[Param.SETTLE_TIME_S])
        self._run = _Run(target=target, law_id=law_id, law=law, ideal=ideal, start_s=self.t_s,
                         start_deg=start, settle=settle, timeout_s=p[Param.SCENARIO_TIMEOUT_S])
        self.state = DeviceState.RUNNING
        self._send_status()

    def _cmd_stop_scenario(self, msg: Message) -> _Result:
        return None, [], self._stop_everything if self._running() else None

    def _cmd_tare_tilt(self, msg: Message) -> _Result:
        if not self.options.imu:
            return ErrorCode.NO_IMU, [], None
        self._tilt_tare = self._imu_tilt
        return None, [], None

    def _cmd_step_magnet(self, msg: Message) -> _Result:
        assert isinstance(msg, StepMagnet)
        if msg.magnet > 1:
            return ErrorCode.OUT_OF_RANGE, [], None
        if self.state != DeviceState.ARMED or self._running():
            return ErrorCode.BAD_STATE, [], None
        pitch = 360.0 / self.coil_count
        angles = self.estimator.angles_deg()
        slots = [int(round(wrap_deg(a) / pitch)) % self.coil_count for a in angles]
        targets = [slots[0] * pitch, slots[1] * pitch]
        targets[msg.magnet] = wrap_deg((slots[msg.magnet] + msg.steps) * pitch)
        # Magnets cannot pass each other: refuse a step onto or past the other magnet, measured along the
        # circle in the step's direction (the law goes the short way, so also at most half a turn).
        other = 1 - msg.magnet
        ahead = (angles[other] - angles[msg.magnet]) % 360.0 if msg.steps > 0 else \
            (angles[msg.magnet] - angles[other]) % 360.0
        travel = abs(msg.steps) * pitch
        if travel > 180.0 - pitch / 2 or (msg.steps and travel >= ahead - pitch / 2):
            return ErrorCode.OUT_OF_RANGE, [], None
        target = ScenarioTarget(0, (targets[0], targets[1]), ((), ()))
        # the improved law: eq. 13 at I_MAX_A overshoots a short step by several coils
        law_id = int(ControlLaw.IMPROVED)
        return None, [], lambda: self._start(target, law_id, self.options.ideal_sensing)

    def _cmd_set_estimate(self, msg: Message) -> _Result:
        assert isinstance(msg, SetEstimate)
        if msg.angle1_cdeg >= 36000 or msg.angle2_cdeg >= 36000:
            return ErrorCode.OUT_OF_RANGE, [], None
        if self._running():
            return ErrorCode.BAD_STATE, [], None
        self.estimator.reset((msg.angle1_cdeg / 100.0, msg.angle2_cdeg / 100.0), self.t_s)
        return None, [], None

    def _cmd_clear_faults(self, msg: Message) -> _Result:
        self.faults = 0
        self._coils_off()
        if self.state != DeviceState.ESTOP:
            self.state = DeviceState.IDLE
        # a lost magnet stays lost until SET_ESTIMATE: clearing the fault does not make the estimate true
        return None, [], None

    # ================================================================== introspection (tests, demo)

    @property
    def coil_currents_a(self) -> list[float]:
        """The currents the device applies now (A)."""
        return list(self._coil_a)

    @property
    def scenario_state(self) -> ScenarioState | None:
        return None if self._run is None else self._run.state


_Result = tuple[ErrorCode | None, list[Message], object]

_HANDLERS = {
    MsgType.HELLO: SimDevice._cmd_hello,
    MsgType.ARM: SimDevice._cmd_arm,
    MsgType.DISARM: SimDevice._cmd_disarm,
    MsgType.ESTOP: SimDevice._cmd_estop,
    MsgType.SET_PARAM: SimDevice._cmd_set_param,
    MsgType.GET_PARAM: SimDevice._cmd_get_param,
    MsgType.SET_COIL: SimDevice._cmd_set_coil,
    MsgType.RUN_SCENARIO: SimDevice._cmd_run_scenario,
    MsgType.STOP_SCENARIO: SimDevice._cmd_stop_scenario,
    MsgType.TARE_TILT: SimDevice._cmd_tare_tilt,
    MsgType.STEP_MAGNET: SimDevice._cmd_step_magnet,
    MsgType.SET_ESTIMATE: SimDevice._cmd_set_estimate,
    MsgType.CLEAR_FAULTS: SimDevice._cmd_clear_faults,
}


def _cdeg(angle_deg: float) -> int:
    return int(round(wrap_deg(angle_deg) * 100.0)) % 36000


def _clamp_i16(v: float) -> int:
    return int(max(-32768, min(32767, v)))


__all__ = ["SimDevice", "DeviceOptions", "DeviceCounters", "build_hash"]
