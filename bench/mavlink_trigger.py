"""MAVLink fault trigger: a motor failure on the vehicle's MAVLink network starts the matching scenario.

Split along its seams: the interface to the session (:mod:`emass.bench.mavlink_target`), the link,
signing, long texts and MAVFTP (:mod:`emass.bench.mavlink_link`), the failure bookkeeping and recovery from
latched driver faults (:mod:`emass.bench.mavlink_faults`), the watchers (:mod:`emass.bench.mavlink_watchers`).
This module is the endpoint: its loop, the commands, the parameters and the telemetry.

The bench joins the MAVLink network as a companion component (HEARTBEAT as MAV_TYPE_ONBOARD_CONTROLLER) and
reacts to MAV_CMD_INJECT_FAILURE (420, as COMMAND_LONG or COMMAND_INT) with FAILURE_UNIT_SYSTEM_MOTOR:
FAILURE_TYPE_OFF of autopilot motor N starts the scenario of the paper's motor ``motor_map[N]`` (Table 2),
FAILURE_TYPE_OK returns the magnets to neutral, after clearing latched driver faults (WATCHDOG,
OVER_TEMPERATURE, COIL_ON_TIME; see :mod:`emass.bench.mavlink_faults`). Optional watchers
(:mod:`emass.bench.mavlink_watchers`) do the same for real faults seen in ESC telemetry and motor outputs.

The endpoint knows nothing of the coil driver: it drives a :class:`FaultTarget` (the bench session, or a
test double) through a narrow interface, and hands every MAVLink message it receives, sends or rejects to
``FaultTarget.log_mavlink`` so that the run log holds the MAVLink traffic next to the coil-driver traffic.

Rules (facts checked in shared/notes/mavlink.md):

* instance (param3) is 1-based, 0 = all motors; when param3 is NaN, param4 is a bitmask (bit 0 = motor 1).
* exactly one COMMAND_ACK per received copy, addressed to the sender (its system and component ids);
  commands addressed to another system/component are not ours and get no ACK.
* retransmitted copies never start a second run: a copy identical to the sender's previous accepted trigger
  (same command and parameters, within :attr:`TriggerConfig.duplicate_window_s`, and no other trigger
  executed in between) is answered ACCEPTED and not executed; in addition, OFF for the motor whose scenario
  is running or settled is a no-op (ACCEPTED), whatever the timing. Refused requests are evaluated afresh
  on every copy (a retry after TEMPORARILY_REJECTED can succeed).
* gating: the parameter ``SYS_FAILURE_EN`` (as PX4), readable and settable with PARAM_REQUEST_READ /
  PARAM_REQUEST_LIST / PARAM_SET; 0 -> DENIED. MAVSDK reads it before sending. The watchers' options are
  parameters too (``EMASS_*``, :mod:`emass.bench.mavlink_params`).
* signing (MAVLink 2): with a key every message except HEARTBEAT and RADIO_STATUS must carry a valid
  signature; rejected messages are logged (``direction="rejected"``, as "unsigned", "wrong signature" or
  "replay") and never acted on.
* only our vehicle is trusted: watchers and ``follow_autopilot`` look at messages of our system id from
  its autopilot component (:attr:`TriggerConfig.autopilot_component`) only.
* the driver's health is in HEARTBEAT ``system_status`` (CRITICAL while it cannot act) and in STATUSTEXT;
  texts over 50 characters go out as MAVLink 2 chunks (``id``, ``chunk_seq``).
* MAVFTP requests are NAKed (there are no files), so that ground stations fall back to the parameter
  protocol at once.
"""

from __future__ import annotations

import math
import os
import select
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from emass.bench.mavlink_faults import (
    REMOTE_CLEARABLE_FAULTS,
    DriverHealth,
    FailureBook,
    fault_names,
    health_change,
)
from emass.bench.mavlink_follow import AutopilotFollower, Followed
from emass.bench.mavlink_link import (
    STATUSTEXT_MAX,
    TlogWriter,
    check_mav_url,
    ftp_refusal,
    header_fields,
    parse_signing_key,
    signature_verdict,
    signing_key_from_passphrase,
    statustext_chunks,
)
from emass.bench.mavlink_params import PARAM_FAILURE_ENABLE, ParamTable, bridge_params
from emass.bench.mavlink_requests import (
    FAILURE_TYPE_NAMES,
    FAILURE_TYPE_OFF,
    FAILURE_TYPE_OK,
    FAILURE_UNIT_SYSTEM_MOTOR,
    MAV_CMD_INJECT_FAILURE,
    MOTOR_MAP_PRESETS,
    QUAD_X_MOTOR_MAP,
    FailureRequest,
    InvalidFailureRequest,
    MotorMap,
    parse_inject_failure,
)
from emass.bench.mavlink_target import (
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_FAILED,
    MAV_RESULT_NAMES,
    MAV_RESULT_TEMPORARILY_REJECTED,
    MAV_RESULT_UNSUPPORTED,
    MAV_SEVERITY_CRITICAL,
    MAV_SEVERITY_INFO,
    MAV_SEVERITY_WARNING,
    PAPER_MOTOR_NAMES,
    SCENARIO_NEUTRAL,
    SCENARIO_RESULT_NAMES,
    SCENARIO_STATE_NAMES,
    STATE_RUNNING,
    FaultTarget,
    FaultTargetBusy,
    FaultTargetError,
    MavlinkRecord,
    TargetSnapshot,
    TriggerInfo,
)
from emass.bench.mavlink_watchers import WatcherConfig, WatcherSet, WatcherTrip, build_watchers
from emass.protocol.errors import ConfigError, EmassError, TransportError

__all__ = [  # re-exported: the names callers used before the split
    "FAILURE_TYPE_NAMES", "FAILURE_TYPE_OFF", "FAILURE_TYPE_OK", "FAILURE_UNIT_SYSTEM_MOTOR",
    "MAV_CMD_INJECT_FAILURE", "MOTOR_MAP_PRESETS", "QUAD_X_MOTOR_MAP", "FailureRequest",
    "InvalidFailureRequest", "MotorMap", "parse_inject_failure", "PARAM_FAILURE_ENABLE",
    "MAV_RESULT_ACCEPTED", "MAV_RESULT_DENIED", "MAV_RESULT_FAILED", "MAV_RESULT_NAMES",
    "MAV_RESULT_TEMPORARILY_REJECTED", "MAV_RESULT_UNSUPPORTED", "FaultTarget", "FaultTargetBusy",
    "FaultTargetError", "MavlinkRecord", "TargetSnapshot", "TriggerInfo", "STATUSTEXT_MAX", "check_mav_url",
    "parse_signing_key", "signing_key_from_passphrase", "fault_names",
]

# MAVLink constants used here (values from common.xml; the dialect module defines the same names).
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_GENERIC = 0
MAV_AUTOPILOT_INVALID = 8
MAV_COMP_ID_ONBOARD_COMPUTER = 191
MSG_ID_HEARTBEAT = 0
MSG_ID_RADIO_STATUS = 109
UNSIGNED_ALLOWED_MSG_IDS = frozenset({MSG_ID_HEARTBEAT, MSG_ID_RADIO_STATUS})

NAMED_VALUE_NAME_MAX = 10

# NAMED_VALUE_FLOAT / _INT names (char[10]); checked against NAMED_VALUE_NAME_MAX at import below.
NV_COG_X = "EMASS_CGX"  # CoG x, m (eq. 1)
NV_COG_Y = "EMASS_CGY"  # CoG y, m (eq. 2)
NV_ANGLE_1 = "EMASS_A1"  # magnet 1 angle, deg (paper convention: from y towards x)
NV_ANGLE_2 = "EMASS_A2"  # magnet 2 angle, deg
NV_SCENARIO = "EMASS_SCN"  # NAMED_VALUE_INT: running/last scenario (1..4 motor I..IV, 5 neutral, 0 none)
NV_STATE = "EMASS_ST"  # NAMED_VALUE_INT: scenario state (SPEC §3.3: 0 IDLE 1 RUNNING 2 SETTLED 3 ABORTED ...)
NV_RESULT = "EMASS_RES"  # NAMED_VALUE_INT: scenario result (SPEC §3.3)
for _name in (NV_COG_X, NV_COG_Y, NV_ANGLE_1, NV_ANGLE_2, NV_SCENARIO, NV_STATE, NV_RESULT):
    assert len(_name) <= NAMED_VALUE_NAME_MAX, _name


# ---------------------------------------------------------------- errors


class MavlinkError(EmassError, RuntimeError):
    """The MAVLink endpoint cannot work (connection string, dialect, socket)."""


# ---------------------------------------------------------------- configuration


@dataclass(slots=True)
class TriggerConfig:
    """Configuration of the MAVLink endpoint (every field has a safe default)."""

    mav_url: str
    system_id: int = 1
    component_id: int = MAV_COMP_ID_ONBOARD_COMPUTER
    # MAV_AUTOPILOT_INVALID marks a companion; a bench without a real autopilot can pose as component 1
    # with MAV_AUTOPILOT_GENERIC so that MAVSDK (which only talks to autopilots) finds it.
    heartbeat_autopilot: int = MAV_AUTOPILOT_INVALID
    failure_enabled: bool = False  # initial SYS_FAILURE_EN (PX4's default is 0 too)
    motor_map: MotorMap = QUAD_X_MOTOR_MAP
    signing_key: bytes | None = None
    watchers: WatcherConfig = field(default_factory=WatcherConfig)
    heartbeat_rate_hz: float = 1.0
    telemetry_rate_hz: float = 4.0  # NAMED_VALUE_FLOAT/INT (0 = off)
    duplicate_window_s: float = 3.0  # MAVSDK sends 4 copies 0.5 s apart: the window must cover them
    # On a vehicle the ground station addresses INJECT_FAILURE to the autopilot (component 1), which turns
    # the motor off and ACKs. With follow_autopilot the bench watches such commands and reacts when our
    # system's autopilot ACCEPTS one (then its motor is off), without sending an ACK itself. The autopilot
    # has applied its own gate (PX4: its SYS_FAILURE_EN), so ours is not consulted for these. Commands to
    # every component of our vehicle (target 1/0 or 0/0; PX4 forwards these to its other links) are the
    # autopilot's then too; PX4's failure injector ACKs them to target 0/0.
    follow_autopilot: bool = False
    # our vehicle's autopilot: the one component of our system whose HEARTBEAT (armed state), telemetry
    # and COMMAND_ACKs the watchers and follow_autopilot trust; everything from other systems is ignored
    autopilot_component: int = 1
    # latched driver faults that INJECT_FAILURE OK may clear (mavlink_faults.REMOTE_CLEARABLE_FAULTS)
    remote_clearable_faults: frozenset[str] = REMOTE_CLEARABLE_FAULTS

    def __post_init__(self) -> None:
        check_mav_url(self.mav_url)
        if not 1 <= self.autopilot_component <= 255:
            raise ConfigError(f"autopilot component id {self.autopilot_component} outside 1..255")
        if not 1 <= self.system_id <= 255:
            raise ConfigError(f"MAVLink system id {self.system_id} outside 1..255")
        if not 1 <= self.component_id <= 255:
            raise ConfigError(f"MAVLink component id {self.component_id} outside 1..255")
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise ConfigError(f"a MAVLink signing key has 32 bytes, got {len(self.signing_key)}")
        if self.heartbeat_rate_hz <= 0:
            raise ConfigError("heartbeat_rate_hz must be > 0")
        if self.telemetry_rate_hz < 0 or self.duplicate_window_s < 0:
            raise ConfigError("telemetry_rate_hz and duplicate_window_s must be >= 0")


Params4 = tuple[float, float, float, float]  # params 1-4 of a command


def _param_bits(params: tuple[float, ...]) -> bytes:
    # NaN != NaN, so duplicate detection compares the parameters' bit patterns
    return struct.pack(f"<{len(params)}f", *params)


# ---------------------------------------------------------------- the endpoint


@dataclass(slots=True)
class TriggerStats:
    """Counters of the endpoint (for the CLI summary and the tests)."""

    received: int = 0
    sent: int = 0
    rejected_signature: int = 0
    commands: int = 0
    duplicates: int = 0
    acks: dict[str, int] = field(default_factory=dict)
    scenarios_started: int = 0
    neutral_requests: int = 0
    watcher_trips: int = 0
    watcher_ignored: int = 0  # messages from other vehicles or components the watchers did not look at
    faults_cleared: int = 0  # CLEAR_FAULTS sent for INJECT_FAILURE OK
    preempted: int = 0  # neutral returns pre-empted by a new failure
    ftp_refused: int = 0  # MAVFTP requests NAKed
    rejected_replay: int = 0  # correctly signed frames refused as replays (part of rejected_signature)
    log_errors: int = 0  # MavlinkRecords the target failed to log
    link_errors: int = 0  # failed reads of the MAVLink connection (retried)


class MavlinkTrigger:
    """The MAVLink endpoint: heartbeats, failure commands, parameters, telemetry, watchers, signing.

    ``start()`` runs it in a background thread, ``stop()`` ends it; or call ``poll(timeout)`` yourself.
    """

    def __init__(self, config: TriggerConfig, target: FaultTarget) -> None:
        from emass.bench.mavlink_dialect import DIALECT_NAME, load_dialect
        from pymavlink import mavutil

        self.config = config
        self.target = target
        self.stats = TriggerStats()
        self._dialect = load_dialect()
        os.environ.setdefault("MAVLINK20", "1")  # mavutil picks the v2.0 wire format from this
        try:
            self._conn = mavutil.mavlink_connection(
                config.mav_url, source_system=config.system_id, source_component=config.component_id,
                dialect=DIALECT_NAME, autoreconnect=True)
        except (OSError, ValueError) as exc:
            raise MavlinkError(f"cannot open MAVLink connection {config.mav_url!r}: {exc}") from exc
        except Exception as exc:  # mavutil raises bare Exceptions for unknown URL forms
            raise MavlinkError(f"cannot open MAVLink connection {config.mav_url!r}: {exc}") from exc
        mav = self._conn.mav
        mav.robust_parsing = True
        self._mav = mav
        self._send_lock = threading.Lock()
        if config.signing_key is not None:
            self._conn.setup_signing(config.signing_key, sign_outgoing=True,
                                     allow_unsigned_callback=self._allow_unsigned)
        self._params: ParamTable = bridge_params(config.failure_enabled, lambda: self.config.watchers,
                                                 self._set_watchers)
        self._watchers: WatcherSet = build_watchers(config.watchers, config.system_id,
                                                    config.autopilot_component)
        self._follower = AutopilotFollower(config.system_id, config.autopilot_component)
        # duplicate detection: per sender, the key of its last trigger, when, with what result, and the
        # generation (count of executed triggers) at that time
        self._last_trigger: dict[tuple[int, int], tuple[bytes, float, int, int]] = {}
        self.book = FailureBook(target, config.motor_map, self.stats, self._send_statustext,
                                config.remote_clearable_faults)
        self._last_health: DriverHealth | None = None
        self._statustext_id = 0
        # a tlog of every frame (``.tlog`` beside the run log); set by the CLI before start()
        self.tlog: TlogWriter | None = None
        self._transitions: deque[TargetSnapshot] = deque()
        self._calls: deque[tuple[Callable[[], None], threading.Event]] = deque()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._stop = threading.Event()
        self._closed = False
        self._thread: threading.Thread | None = None
        self._t0 = time.monotonic()
        self._next_heartbeat = 0.0
        self._next_telemetry = 0.0
        self._last_snapshot: TargetSnapshot | None = None
        # (source, MAV_RESULT, explanation) of every executed (non-duplicate) trigger: the CLI prints them
        self.on_decision: Callable[[str, int, str], None] | None = None
        self._listening = False
        self.last_error: str | None = None
        self.fatal: BaseException | None = None  # set if the endpoint thread died of an unexpected error

    @property
    def trigger_log(self) -> deque[tuple[TriggerInfo, str, int]]:
        """Executed requests: (trigger, "start I".."start IV" | "neutral" | "clear", monotonic_ns when the
        target was called); the latency benchmark splits trigger -> RUN_SCENARIO at that instant."""
        return self.book.trigger_log

    # ------------------------------------------------------------ lifecycle

    def start(self) -> MavlinkTrigger:
        """Subscribe to the target's transitions and run the endpoint in a background thread."""
        if self._thread is not None:
            raise MavlinkError("the MAVLink endpoint is already running")
        self._subscribe()
        self._thread = threading.Thread(target=self._run, name="emass-mavlink", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread and close the connection; calling it again does nothing."""
        if self._closed:
            return
        self._stop.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self._closed = True  # from here on _wake() must not touch the (soon reusable) pipe fds
        try:
            self._conn.close()
        finally:
            for fd in (self._wake_r, self._wake_w):
                try:
                    os.close(fd)
                except OSError:
                    pass

    def __enter__(self) -> MavlinkTrigger:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.poll(0.05)
            except MavlinkError as exc:
                # a link error (serial unplugged, network down): count it, tell the operator, and give the
                # connection (pymavlink autoreconnect) another chance instead of dying silently
                self.stats.link_errors += 1
                self.last_error = str(exc)
                self._decided("link", MAV_RESULT_FAILED, str(exc))
                self._stop.wait(0.5)
            except BaseException as exc:
                self.fatal = exc  # a bug: the CLI sees it and exits non-zero
                raise

    def _wake(self) -> None:
        if self._closed:
            return
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass  # pipe full (already woken) or closed (stopping)

    def set_signing_key(self, key: bytes | None) -> None:
        """Require (key) or stop requiring (None) signed messages from now on; runs on the endpoint thread."""
        if key is not None and len(key) != 32:
            raise ConfigError(f"a MAVLink signing key has 32 bytes, got {len(key)}")
        done = threading.Event()
        self._calls.append((lambda: self._apply_signing(key), done))
        self._wake()
        if self._thread is None or threading.current_thread() is self._thread:
            self._run_calls()
        if not done.wait(5.0):
            raise MavlinkError("the MAVLink endpoint did not apply the signing key (thread not running?)")

    def _apply_signing(self, key: bytes | None) -> None:
        self.config.signing_key = key
        if key is None:
            self._conn.disable_signing()
        else:
            self._conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=self._allow_unsigned)

    def _run_calls(self) -> None:
        while self._calls:
            fn, done = self._calls.popleft()
            try:
                fn()
            finally:
                done.set()

    # ------------------------------------------------------------ parameters

    @property
    def failure_enabled(self) -> bool:
        return self._params.get(PARAM_FAILURE_ENABLE).value != 0.0

    def param(self, name: str) -> float:
        return self._params.get(name).value

    def _set_watchers(self, watchers: WatcherConfig) -> None:
        """New watcher options (a PARAM_SET): the watchers start afresh; the armed state is kept."""
        armed = self._watchers.armed
        self.config.watchers = watchers
        self._watchers = build_watchers(watchers, self.config.system_id, self.config.autopilot_component)
        self._watchers.armed = armed

    # ------------------------------------------------------------ the loop

    def _subscribe(self) -> None:
        # at start, not in __init__: the connection can be opened (and its URL checked) before the target
        # (the bench session) exists
        if not self._listening:
            self.target.add_transition_listener(self._on_transition)
            self._listening = True

    def poll(self, timeout: float) -> None:
        """Handle what arrived within ``timeout`` s, send due heartbeats/telemetry/status texts."""
        self._subscribe()
        now = time.monotonic()
        if now >= self._next_heartbeat:
            self._send_heartbeat()
            self._next_heartbeat = now + 1.0 / self.config.heartbeat_rate_hz
        if self.config.telemetry_rate_hz > 0 and now >= self._next_telemetry:
            self._send_telemetry()
            self._next_telemetry = now + 1.0 / self.config.telemetry_rate_hz
        self._run_calls()
        while self._transitions:
            self._send_transition(self._transitions.popleft())
        self._check_health()
        wait = max(0.0, min(timeout, self._next_heartbeat - now,
                            (self._next_telemetry - now) if self.config.telemetry_rate_hz > 0 else timeout))
        fds = [self._wake_r]
        conn_fd = getattr(self._conn, "fd", None)
        if conn_fd is not None:
            fds.append(conn_fd)
        try:
            readable, _, _ = select.select(fds, [], [], wait)
        except (OSError, ValueError):
            if self._stop.is_set():
                return
            readable = []
            time.sleep(wait)
        rx_ns = time.monotonic_ns()
        if self._wake_r in readable:
            try:
                os.read(self._wake_r, 4096)
            except OSError:
                pass
        if conn_fd is None or conn_fd in readable:
            self._drain(rx_ns)

    def _drain(self, rx_ns: int) -> None:
        for _ in range(1000):  # bounded: a flood cannot starve heartbeats forever
            try:
                msg = self._conn.recv_msg()
            except (OSError, TransportError) as exc:
                if self._stop.is_set():
                    return
                raise MavlinkError(f"MAVLink connection {self.config.mav_url!r} failed: {exc}") from exc
            if msg is None:
                return
            self._handle(msg, rx_ns)

    # ------------------------------------------------------------ receiving

    def _allow_unsigned(self, mav: Any, msg_id: int) -> bool:
        return msg_id in UNSIGNED_ALLOWED_MSG_IDS

    def _log(self, direction: str, raw: bytes, msg_type: str, src_system: int, src_component: int,
             note: str = "", mono_ns: int | None = None) -> None:
        record = MavlinkRecord(direction=direction, monotonic_ns=mono_ns or time.monotonic_ns(),
                               wall_ns=time.time_ns(), raw=bytes(raw), msg_type=msg_type,
                               src_system=src_system, src_component=src_component, note=note)
        if self.tlog is not None and raw and direction != "rejected":
            try:
                self.tlog.write(record.raw, record.wall_ns)
            except OSError:
                self.stats.log_errors += 1
        try:
            self.target.log_mavlink(record)
        except Exception:  # noqa: BLE001 - a logging failure must not stop the trigger; counted instead
            self.stats.log_errors += 1

    def _handle(self, msg: Any, rx_ns: int) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            raw = bytes(msg.data)
            reason = str(getattr(msg, "reason", ""))
            if "signature" in reason.lower():
                head = header_fields(raw)
                name = self._msg_name(head.msg_id)
                verdict = signature_verdict(raw, self.config.signing_key)
                note = f"{verdict} {name} rejected"
                self.stats.rejected_signature += 1
                if verdict == "replay":
                    self.stats.rejected_replay += 1
                self._log("rejected", raw, name, head.src_system, head.src_component, note, rx_ns)
            else:
                self._log("rejected", raw, "BAD_DATA", 0, 0, reason, rx_ns)
            return
        self.stats.received += 1
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src == (self.config.system_id, self.config.component_id):
            return  # our own message echoed back (udp broadcast / loop): nothing to do, not logged twice
        self._log("rx", msg.get_msgbuf(), kind, src[0], src[1], mono_ns=rx_ns)
        if kind == "COMMAND_LONG" or kind == "COMMAND_INT":
            self._handle_command(msg, kind, rx_ns)
        elif kind == "COMMAND_ACK" and self.config.follow_autopilot:
            self._handle_autopilot_ack(msg, rx_ns)
        elif kind == "PARAM_REQUEST_READ":
            self._handle_param_read(msg)
        elif kind == "PARAM_REQUEST_LIST":
            if self._addressed_to_us(msg.target_system, msg.target_component):
                for index, param in enumerate(self._params):
                    self._send_param(param.name, index)
        elif kind == "PARAM_SET":
            self._handle_param_set(msg)
        elif kind == "FILE_TRANSFER_PROTOCOL":
            self._handle_ftp(msg)
        for trip in self._watchers.feed(msg, time.monotonic()):
            self._handle_watcher_trip(trip, src, rx_ns)

    def _handle_ftp(self, msg: Any) -> None:
        if not self._addressed_to_us(msg.target_system, msg.target_component):
            return
        reply = ftp_refusal(bytes(msg.payload))
        if reply is None:
            return
        payload, what = reply
        self.stats.ftp_refused += 1
        self._send(self._mav.file_transfer_protocol_encode(0, msg.get_srcSystem(), msg.get_srcComponent(),
                                                           list(payload)), note=what)

    def _msg_name(self, msg_id: int) -> str:
        cls = self._dialect.mavlink_map.get(msg_id)
        return cls.msgname if cls is not None else f"MSG_{msg_id}"

    def _addressed_to_us(self, target_system: int, target_component: int) -> bool:
        return (target_system in (0, self.config.system_id)
                and target_component in (0, self.config.component_id))

    # ------------------------------------------------------------ commands

    def _handle_command(self, msg: Any, kind: str, rx_ns: int) -> None:
        if self.config.follow_autopilot and self._follower.for_the_autopilot(
                msg.command, (msg.target_system, msg.target_component)):
            # the autopilot's (addressed to it or to every component of our vehicle): act once it accepts
            followed = self._follower.command((msg.get_srcSystem(), msg.get_srcComponent()), kind,
                                              (msg.param1, msg.param2, msg.param3, msg.param4), rx_ns)
            if followed is not None:
                self._follow(followed)
            return
        if not self._addressed_to_us(msg.target_system, msg.target_component):
            return  # another component's command: its addressee acks it
        if msg.command != MAV_CMD_INJECT_FAILURE:
            # a broadcast command of another kind is for whoever implements it: answer only if addressed to us
            if (msg.target_system, msg.target_component) == (self.config.system_id, self.config.component_id):
                self._send_ack(msg, MAV_RESULT_UNSUPPORTED)
            return
        self.stats.commands += 1
        sender = (msg.get_srcSystem(), msg.get_srcComponent())
        params = (msg.param1, msg.param2, msg.param3, msg.param4)
        key = struct.pack("<BH", 0 if kind == "COMMAND_LONG" else 1, msg.command) + _param_bits(params)
        result, text, duplicate = self._dedupe_execute(sender, key, params, TriggerInfo(
            source=kind, sender_system=sender[0], sender_component=sender[1], autopilot_motor=None,
            rx_monotonic_ns=rx_ns, detail=f"params {params}"))
        if duplicate:
            self._send_ack(msg, result, note="duplicate copy: not executed again")
            return
        self._send_ack(msg, result, note=text)
        self._decided(f"{kind} from {sender[0]}/{sender[1]}", result, text)
        if text and result != MAV_RESULT_ACCEPTED:
            self._send_statustext(MAV_SEVERITY_WARNING, f"EMASS: {text}")

    def _handle_autopilot_ack(self, ack: Any, rx_ns: int) -> None:
        """``follow_autopilot``: our autopilot ACCEPTED an INJECT_FAILURE (its motor is now off)."""
        if not self._follower.is_autopilot((ack.get_srcSystem(), ack.get_srcComponent())):
            return
        if ack.command != MAV_CMD_INJECT_FAILURE or ack.result != MAV_RESULT_ACCEPTED:
            return
        followed = self._follower.ack((ack.target_system, ack.target_component), rx_ns)
        if followed is not None:
            self._follow(followed)

    def _follow(self, followed: Followed) -> None:
        """React to a command the autopilot accepted like to one addressed to us, without acking (the
        autopilot did). Each ACKed copy goes through the same duplicate filter, keyed by the sender."""
        kind, params, sender = followed.kind, followed.params, followed.sender
        self.stats.commands += 1
        key = b"AP" + struct.pack("<BH", 0 if kind == "COMMAND_LONG" else 1, MAV_CMD_INJECT_FAILURE) \
            + _param_bits(params)
        rx_ns = max(followed.ack_rx_ns, followed.command_rx_ns)  # when we had both
        gap_ms = (followed.ack_rx_ns - followed.command_rx_ns) / 1e6
        trigger = TriggerInfo(source=f"autopilot-ack:{kind}", sender_system=sender[0],
                              sender_component=sender[1], autopilot_motor=None, rx_monotonic_ns=rx_ns,
                              detail=f"params {params}; ACK {gap_ms:+.1f} ms after the command")
        result, text, duplicate = self._dedupe_execute(sender, key, params, trigger, bypass_gate=True)
        note = "duplicate copy: not executed again" if duplicate else text
        self._log("tx", b"", "AUTOPILOT_FOLLOW", self.config.system_id, self.config.component_id,
                  f"autopilot accepted INJECT_FAILURE {params} from {sender[0]}/{sender[1]} -> "
                  f"{MAV_RESULT_NAMES.get(result, result)}: {note}")
        if not duplicate:
            self._decided(f"autopilot-accepted {kind} from {sender[0]}/{sender[1]}", result, text)
            if result != MAV_RESULT_ACCEPTED:
                self._send_statustext(MAV_SEVERITY_WARNING, f"EMASS: {text}")

    def _dedupe_execute(self, sender: tuple[int, int], key: bytes, params: Params4,
                        trigger: TriggerInfo, bypass_gate: bool = False) -> tuple[int, str, bool]:
        """(result, text, was_duplicate): a copy identical to the sender's last *accepted* trigger within
        the window, with no trigger executed since, gets ACCEPTED again and is not executed; anything else
        is evaluated afresh. Refusals are not remembered: a retry after TEMPORARILY_REJECTED (or after the
        gate was opened) must be able to succeed, and evaluating a refused request again starts nothing
        that the state does not allow."""
        now = time.monotonic()
        last = self._last_trigger.get(sender)
        if (last is not None and last[0] == key and now - last[1] <= self.config.duplicate_window_s
                and last[3] == self.book.generation and last[2] == MAV_RESULT_ACCEPTED):
            self.stats.duplicates += 1
            self._last_trigger[sender] = (key, now, last[2], last[3])  # the window slides with the storm
            return last[2], "", True
        result, text = self._execute_failure(params, trigger, bypass_gate=bypass_gate)
        self._last_trigger[sender] = (key, now, result, self.book.generation)
        return result, text, False

    def _execute_failure(self, params: tuple[float, float, float, float],
                         trigger: TriggerInfo, bypass_gate: bool = False) -> tuple[int, str]:
        """Decide and carry out one (non-duplicate) INJECT_FAILURE; returns (MAV_RESULT, explanation)."""
        try:
            request = parse_inject_failure(*params)
        except InvalidFailureRequest as exc:
            return exc.result, str(exc)
        if not self.failure_enabled and not bypass_gate:
            return MAV_RESULT_DENIED, f"failure injection disabled ({PARAM_FAILURE_ENABLE}=0)"
        if request.failure_type == FAILURE_TYPE_OK:
            return self._clear_failure(request, trigger)
        if request.all_motors or len(request.motors) != 1:
            return MAV_RESULT_UNSUPPORTED, f"{request.describe()}: only single-motor failures have a scenario"
        (motor,) = request.motors
        return self._motor_failed(motor, trigger)

    def _motor_failed(self, autopilot_motor: int, trigger: TriggerInfo) -> tuple[int, str]:
        paper = self.config.motor_map.paper_motor(autopilot_motor)
        if paper is None:
            return (MAV_RESULT_DENIED,
                    f"motor {autopilot_motor} has no scenario ({self.config.motor_map.describe()})")
        return self.book.motor_failed(autopilot_motor, paper, trigger, time.monotonic_ns)

    def _clear_failure(self, request: FailureRequest, trigger: TriggerInfo) -> tuple[int, str]:
        result, text = self.book.failure_over(request.motors, request.all_motors, request.describe(), trigger,
                                              time.monotonic_ns)
        if result == MAV_RESULT_ACCEPTED and self.book.active_paper_motor is None:
            self._watchers.reset()
        return result, text

    def _handle_watcher_trip(self, trip: WatcherTrip, src: tuple[int, int], rx_ns: int) -> None:
        self.stats.watcher_trips += 1
        trigger = TriggerInfo(source=f"watcher:{trip.watcher}", sender_system=src[0], sender_component=src[1],
                              autopilot_motor=trip.motor, rx_monotonic_ns=rx_ns, detail=trip.reason)
        self._send_statustext(MAV_SEVERITY_CRITICAL, f"EMASS: {trip.watcher} motor {trip.motor}")
        result, text = self._motor_failed(trip.motor, trigger)
        if result != MAV_RESULT_ACCEPTED:
            self._watchers.refused(trip, time.monotonic())  # fires again if the failure persists
        self._log("tx", b"", "WATCHER_TRIP", self.config.system_id, self.config.component_id,
                  f"{trip.watcher}: motor {trip.motor} ({trip.reason}) -> {MAV_RESULT_NAMES[result]}: {text}")
        self._decided(f"watcher {trip.watcher} ({trip.reason})", result, text)

    def _decided(self, source: str, result: int, text: str) -> None:
        if self.on_decision is not None:
            try:
                self.on_decision(source, result, text)
            except Exception:  # noqa: BLE001 - a printing failure must not stop the trigger
                pass

    # ------------------------------------------------------------ parameters

    def _handle_param_read(self, msg: Any) -> None:
        if not self._addressed_to_us(msg.target_system, msg.target_component):
            return
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode("ascii", "replace")
        name = name.rstrip("\x00")
        if msg.param_index >= 0 and not name:
            param = self._params.by_index(msg.param_index)
            if param is not None:
                self._send_param(param.name, msg.param_index)
            return
        if name in self._params:
            self._send_param(name, self._params.index(name))
        # an unknown name gets no answer: that is how the parameter protocol says "no such parameter"

    def _handle_param_set(self, msg: Any) -> None:
        if not self._addressed_to_us(msg.target_system, msg.target_component):
            return
        name = (msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode("ascii", "replace"))
        name = name.rstrip("\x00")
        if name not in self._params:
            return
        param, cast, error = self._params.set(name, msg.param_value, msg.param_type)
        self._send_param(name, self._params.index(name), cast=cast)
        if error is not None:
            self._send_statustext(MAV_SEVERITY_WARNING, f"EMASS: {name} not set: {error}")
        else:
            self._send_statustext(MAV_SEVERITY_INFO, f"EMASS: {name}={param.value:g}")

    def _send_param(self, name: str, index: int, cast: bool = False) -> None:
        param = self._params.get(name)
        wire = ParamTable.wire(param, cast)
        self._send(self._mav.param_value_encode(name.encode("ascii"), wire, param.ptype, len(self._params),
                                                index))

    # ------------------------------------------------------------ sending

    def _send(self, msg: Any, note: str = "") -> None:
        with self._send_lock:
            try:
                self._mav.send(msg)
            except OSError as exc:
                raise MavlinkError(f"cannot send on {self.config.mav_url!r}: {exc}") from exc
            self.stats.sent += 1
            self._log("tx", msg.get_msgbuf(), msg.get_type(), self.config.system_id, self.config.component_id,
                      note)

    def _send_ack(self, cmd: Any, result: int, note: str = "") -> None:
        name = MAV_RESULT_NAMES.get(result, str(result))
        self.stats.acks[name] = self.stats.acks.get(name, 0) + 1
        self._send(self._mav.command_ack_encode(cmd.command, result, 0, 0, cmd.get_srcSystem(),
                                                cmd.get_srcComponent()),
                   note=f"{name}: {note}" if note else name)

    def _send_heartbeat(self) -> None:
        snap = self._snapshot()
        status = DriverHealth.of(snap).mav_state(running=snap.state == STATE_RUNNING)
        self._send(self._mav.heartbeat_encode(MAV_TYPE_ONBOARD_CONTROLLER, self.config.heartbeat_autopilot,
                                              0, 0, status))

    def _boot_ms(self) -> int:
        return int((time.monotonic() - self._t0) * 1000) & 0xFFFFFFFF

    def _send_telemetry(self) -> None:
        snap = self._snapshot()
        t = self._boot_ms()
        for name, value in ((NV_COG_X, snap.cog_x_m), (NV_COG_Y, snap.cog_y_m),
                            (NV_ANGLE_1, snap.angle1_deg), (NV_ANGLE_2, snap.angle2_deg)):
            if math.isfinite(value):
                self._send(self._mav.named_value_float_encode(t, name.encode("ascii"), float(value)))
        for name, ivalue in ((NV_SCENARIO, snap.scenario), (NV_STATE, snap.state), (NV_RESULT, snap.result)):
            self._send(self._mav.named_value_int_encode(t, name.encode("ascii"), int(ivalue)))

    def _send_statustext(self, severity: int, text: str) -> None:
        """One STATUSTEXT, or MAVLink 2 chunks (a common ``id``, ``chunk_seq`` 0, 1, ...) if it is long."""
        chunks = statustext_chunks(text)
        if len(chunks) == 1:
            self._send(self._mav.statustext_encode(severity, chunks[0]))
            return
        self._statustext_id = self._statustext_id % 0xFFFF + 1  # id 0 means "not chunked"
        for seq, chunk in enumerate(chunks):
            self._send(self._mav.statustext_encode(severity, chunk, self._statustext_id, seq))

    def _snapshot(self) -> TargetSnapshot:
        return self.book.snapshot()

    def _check_health(self) -> None:
        """Tell the ground station at once when the driver's health changes (fault latched, cleared...)."""
        health = DriverHealth.of(self._snapshot())
        change = health_change(self._last_health, health)
        self._last_health = health
        if change is not None:
            self._send_statustext(*change)
            self._send_heartbeat()
            self._next_heartbeat = time.monotonic() + 1.0 / self.config.heartbeat_rate_hz

    def _on_transition(self, snap: TargetSnapshot) -> None:
        self._transitions.append(snap)
        self._wake()

    def _send_transition(self, snap: TargetSnapshot) -> None:
        prev = self._last_snapshot
        self._last_snapshot = snap
        if prev is not None and (prev.scenario, prev.state, prev.result) == (snap.scenario, snap.state,
                                                                             snap.result):
            return
        if snap.scenario == 0:
            return  # no scenario has run yet (the session's first status): nothing to report
        if snap.scenario == SCENARIO_NEUTRAL:
            name = "neutral"
        elif snap.scenario in PAPER_MOTOR_NAMES:
            name = f"motor {PAPER_MOTOR_NAMES[snap.scenario]}"
        else:
            name = f"scenario {snap.scenario}"
        state = SCENARIO_STATE_NAMES.get(snap.state, str(snap.state))
        text = f"EMASS: {name} {state}"
        if snap.result:
            text += f" {SCENARIO_RESULT_NAMES.get(snap.result, snap.result)}"
        severity = MAV_SEVERITY_WARNING if snap.state in (3, 4) else MAV_SEVERITY_INFO
        self._send_statustext(severity, text)
        t = self._boot_ms()
        self._send(self._mav.named_value_int_encode(t, NV_STATE.encode("ascii"), snap.state))
        self._send(self._mav.named_value_int_encode(t, NV_RESULT.encode("ascii"), snap.result))
