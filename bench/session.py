"""The bench session: one link to a coil driver, logged losslessly, with runs, interlocks and a live view.

Length: over 2,400 lines; the seams are the connection (reconnect), the device mirror, the run recorder
with the catalogue worker and the lifecycle facade, with one host protocol client shared with the
simulated-driver tools: the split is not yet made.

Use it as a context manager; leaving it (normally, by an exception, by Ctrl-C/SIGTERM, or at interpreter
exit) always sends ESTOP then DISARM so the coils are de-energised (SPEC §6 step 4)::

    from emass.bench.session import Session, SessionConfig
    with Session(SessionConfig(port="sim://?clock=virtual", data_dir="runs")) as s:
        run_id = s.start_scenario(1)                 # motor I failed (Table 2): arms, RUN_SCENARIO
        result = s.wait_for_run(run_id, timeout_s=30)
        print(result.status, result.settle_time_s, result.cog_m)

API for other threads (the MAVLink trigger, bench/mavlink*.py). Every method below is thread-safe and may
be called from any thread except the session's own I/O thread (i.e. not from inside a callback):

* ``start_scenario(motor, law=None, ...) -> run_id``: motor 1..4 = paper motor I..IV (``Scenario`` ids).
  Arms the device if needed, sends RUN_SCENARIO and returns once the device ACKed it (a few ms on a real
  link). Raises :class:`ScenarioBusy` while a run is active, :class:`CommandRejected` on a NACK,
  :class:`DeviceFault` if the device has a latched fault, :class:`LinkLost` when the link is down.
* ``neutral() -> run_id``: stops a running scenario if any, then runs scenario 5 (park positions).
* ``stop_scenario()``: STOP_SCENARIO (coils off, the device stays armed); the active run ends ``abort``.
* ``scenario_state() -> ScenarioSnapshot``: the latest state, result, progress, magnet angles and CoG.
* ``wait_for_run(run_id, timeout_s) -> RunResult``.
* ``add_status_callback(cb)``: ``cb(snapshot)`` on every SCENARIO_STATUS and run start/end;
  ``add_event_callback(cb)``: ``cb(name, fields)`` on session events (run_start, run_stop, link_lost,
  link_restored, interlock_trip, fault). Callbacks run on the I/O thread (run start/stop also on the thread
  that started or stopped the run): keep them short, never block,
  never call back into blocking session methods (hand work to your own thread or queue).
* ``log_external(channel, direction, data)``: put another link's traffic (MAVLink) into the same run log.

On a wall clock a command is written by the thread that issues it, at once, under a transmit lock that makes
"log the TX record, write the bytes" one step (the log's TX order is the wire order); the I/O thread writes
heartbeats and retransmissions under the same lock and handles every link loss, whichever thread saw the
write fail. A run's bookkeeping that is not needed to send its command (catalogue row, live view, listeners)
comes after the command; the run id is returned once the catalogue row exists. On a virtual clock every
frame is written by the I/O thread, as in lockstep it must be.

Timing: every protocol timeout, heartbeat and retry uses ``transport.clock`` (ARCHITECTURE.md "Time"), so
the session runs in lockstep with ``sim://?clock=virtual``. On a virtual clock time moves only while some
caller waits in the session (``wait_for_run``, ``wait``, a command) unless ``free_run=True``; on a real
link the I/O thread runs continuously. Link loss is noticed when no valid device frame arrived for
``link_timeout_s`` (default 1 s: the device heartbeats at 5 Hz) or the transport reports an error.
"""

from __future__ import annotations

import atexit
import collections
import datetime as _dt
import enum
import functools
import math
import os
import queue
import signal
import socket
import threading
import time
import uuid
import weakref
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from emass.bench.catalogue import Catalogue, default_data_dir
from emass.bench.clockmap import ClockEstimator, ClockMapping, DeviceTimeUnwrapper
from emass.bench.errors import (
    CommandRejected,
    ConfigError,
    DeviceError,
    DeviceFault,
    DeviceTimeout,
    EmassError,
    InterlockTripped,
    LinkLost,
    LogWriteError,
    ScenarioBusy,
    SessionError,
    TransportError,
    VersionMismatch,
)
from emass.bench.interlocks import InterlockConfig, Interlocks, Trip
from emass.bench.log import LogWriter, RecordFlag, RecordKind
from emass.bench.mechanism import cog_m
from emass.protocol.clock import WALL_CLOCK, Clock, VirtualClock
from emass.protocol.errors import MessageError
from emass.protocol.frames import DELIMITER, Decoder, LinkTracker, encode_message
from emass.protocol.messages import (
    COIL_COUNT,
    GATE_COUNT,
    PARAM_SPECS,
    PROTOCOL_VERSION,
    SCENARIOS,
    TO_HOST,
    Ack,
    Arm,
    Board,
    Capability,
    ClearFaults,
    ControlLaw,
    DeviceHeartbeat,
    DeviceState,
    Disarm,
    ErrorCode,
    Estop,
    Fault,
    FaultCode,
    GetParam,
    Hello,
    HelloReply,
    HostHeartbeat,
    MagnetState,
    Message,
    MsgType,
    Nack,
    Param,
    ParamValue,
    RunFlags,
    RunScenario,
    Scenario,
    ScenarioResult,
    ScenarioState,
    ScenarioStatus,
    SetCoil,
    SetParam,
    StepMagnet,
    StopScenario,
    fault_codes,
    param_spec,
)

from emass import __version__

READ_TIMEOUT_S = 0.02
HANDSHAKE_ATTEMPTS = 3  # PARAM_VALUE requests of a SET_PARAM
HANDSHAKE_BUDGET = 5.0  # the handshake retries for up to this many handshake_timeout_s on a lossy link
LOSSY_HOLD_S = 10.0  # a lossy link keeps the faster heartbeat this long after the last loss seen
REPLY_DATA_TIMEOUT_S = 0.5  # data that follows an ACK (HELLO_REPLY, PARAM_VALUE) is due within this
CATALOGUE_WAIT_S = 30.0  # a new run's catalogue row (SQLite may wait this long for another writer)
FAULT_FRAME_WAIT_S = 0.5  # a status FAILED by a fault waits this long for the FAULT frame that names it
# free space the log writer keeps in a file next to the log: released when the disk fills, it holds the
# records of an orderly end (coils-off commands and their replies, the run's stop, the catalogue's update)
LOG_RESERVE_BYTES = 64 * 1024
_SAFETY_COMMANDS = (Estop, Disarm, StopScenario)  # sent even after the session failed
# device messages range-checked before the host acts on them (the streams at high rates are not: cost)
_CHECKED_MESSAGES = frozenset({ScenarioStatus, DeviceHeartbeat, Fault})
_TERMINAL = {ScenarioState.SETTLED, ScenarioState.ABORTED, ScenarioState.FAILED}
# a scenario that ended like this leaves the device ARMED (SPEC §3.2: RUNNING = "armed, scenario active")
_ENDED_ARMED = {ScenarioState.SETTLED, ScenarioState.ABORTED}
_STATE_AFTER_ACK = {
    MsgType.ARM: DeviceState.ARMED,
    MsgType.DISARM: DeviceState.IDLE,
    MsgType.ESTOP: DeviceState.ESTOP,
    MsgType.CLEAR_FAULTS: DeviceState.IDLE,
    MsgType.RUN_SCENARIO: DeviceState.RUNNING,
}


def _utc_iso(wall_ns: int | None = None) -> str:
    t = time.time_ns() if wall_ns is None else wall_ns
    return _dt.datetime.fromtimestamp(t / 1e9, _dt.UTC).isoformat(timespec="milliseconds")


class LinkState(enum.Enum):
    CONNECTING = "connecting"
    UP = "up"
    DOWN = "down"  # lost; reconnecting
    CLOSED = "closed"


@dataclass(slots=True)
class SessionConfig:
    """How to connect and what to do; every field has a safe default."""

    port: str
    data_dir: str | Path | None = None  # default: emass.bench.catalogue.default_data_dir()
    operator_note: str | None = None
    ack_timeout_s: float = 0.25  # per attempt; a 104-byte frame takes 108 ms at 9600 baud
    retries: int = 8  # retransmissions of a command with the same seq (SPEC §4)
    heartbeat_period_s: float | None = None  # default WATCHDOG_TIMEOUT_S / 4 (SPEC §4 asks for <= 1/3)
    link_timeout_s: float = 1.0
    reconnect: bool = True
    reconnect_timeout_s: float = 10.0
    reconnect_interval_s: float = 0.5
    handshake_timeout_s: float = 3.0
    interlocks: InterlockConfig = field(default_factory=InterlockConfig)
    params: dict[str, float] = field(default_factory=dict)  # SET_PARAM after the handshake
    view: bool = False  # open a rerun viewer
    save_rrd: bool = True  # every run log gets an .rrd next to it
    free_run: bool | None = None  # None: run continuously unless the clock is virtual
    transport_options: dict[str, Any] = field(default_factory=dict)
    min_firmware: tuple[int, int, int] | None = None  # refuse older firmware (both versions named)
    install_signal_handlers: bool = True
    log_path: str | Path | None = None  # default: DATA_DIR/logs/<date>-<session>.emlog
    stats_period_s: float = 1.0  # link_stats events in the log
    clear_link_faults_on_reconnect: bool = True  # a WATCHDOG fault caused by the link gap only (logged)
    log_reserve_bytes: int = LOG_RESERVE_BYTES  # 0: no reserve (a full disk then loses the session's end)

    def __post_init__(self) -> None:
        if not self.port or not isinstance(self.port, str):
            raise ConfigError("a port URL is required (e.g. /dev/ttyUSB0, socket://host:port, sim://)")
        for name in (
            "ack_timeout_s",
            "link_timeout_s",
            "reconnect_timeout_s",
            "reconnect_interval_s",
            "handshake_timeout_s",
            "stats_period_s",
        ):
            if not getattr(self, name) > 0:
                raise ConfigError(f"session option {name} must be > 0, got {getattr(self, name)}")
        if self.retries < 0:
            raise ConfigError(f"session option retries must be >= 0, got {self.retries}")
        for name, value in self.params.items():
            param_spec(name).check(value)


@dataclass(slots=True)
class DeviceInfo:
    """What HELLO_REPLY said."""

    protocol: int
    protocol_minor: int
    firmware: str
    build_hash: str
    board: str
    coil_count: int
    gate_count: int
    capabilities: list[str]

    @classmethod
    def from_reply(cls, r: HelloReply) -> DeviceInfo:
        caps = [c.name for c in Capability if c and int(r.capabilities) & int(c)]
        board = r.board.name if isinstance(r.board, Board) else f"board {int(r.board)}"
        return cls(
            int(r.protocol),
            int(r.protocol_minor),
            f"{r.fw_major}.{r.fw_minor}.{r.fw_patch}",
            bytes(r.build_hash).hex(),
            board,
            int(r.coil_count),
            int(r.gate_count),
            caps,
        )


@dataclass(slots=True)
class ScenarioSnapshot:
    """The scenario state as the host sees it now."""

    run_id: str | None
    scenario: int | None
    law: int | None
    state: str  # ScenarioState name, or "NONE" before any SCENARIO_STATUS
    result: str
    progress_pct: int
    elapsed_s: float
    angles_deg: tuple[float, float] | None
    cog_m: tuple[float, float] | None
    device_state: str
    link: str


@dataclass(slots=True)
class RunResult:
    """How a run ended (the stop record)."""

    run_id: str
    status: str  # success | abort | fail
    reason: str
    result: str | None = None  # ScenarioResult name from the device
    settle_time_s: float | None = None
    final_angles_deg: tuple[float, float] | None = None
    cog_m: tuple[float, float] | None = None
    number: int | None = None
    law: int | None = None  # the law the device ran (SCENARIO_STATUS.law), else the one requested

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(slots=True)
class _Pending:
    msg: Message
    seq: int
    wire: bytes
    done: threading.Event = field(default_factory=threading.Event)
    deadline_s: float = 0.0
    attempts: int = 0
    reply: Ack | Nack | None = None
    error: BaseException | None = None


@dataclass(slots=True)
class _Run:
    run_id: str
    number: int | None  # the catalogue's run number, once its row is written (``catalogued``)
    kind: str
    scenario: int | None
    law: int | None
    started_mono_s: float
    log_offset: int
    done: threading.Event = field(default_factory=threading.Event)
    result: RunResult | None = None
    saw_running: bool = False
    acked: bool = False  # the device ACKed the run's command: its SCENARIO_STATUS now belongs to this run
    max_settle_time_s: float | None = None
    cmd: Message | None = None
    catalogued: threading.Event = field(default_factory=threading.Event)
    catalogue_error: BaseException | None = None
    # what _announce_run does once the run's command is on the wire: the catalogue row, the live view and
    # the listeners (none of it may delay the command)
    start: dict[str, Any] = field(default_factory=dict)
    catalogue_row: dict[str, Any] = field(default_factory=dict)
    announced: bool = False
    law_ran: int | None = None  # SCENARIO_STATUS.law: the law the device runs (its default resolved)
    failed_status: ScenarioStatus | None = None  # FAILED by a fault whose FAULT frame has not arrived yet
    fault_wait_until_s: float | None = None
    armed_heartbeats: int = 0  # device HEARTBEATs saying ARMED after the run's last RUNNING status


_live_sessions: weakref.WeakSet[Session] = weakref.WeakSet()


def _close_all_at_exit() -> None:
    for s in list(_live_sessions):
        try:
            s.close()
        except Exception:  # noqa: BLE001 - best effort at interpreter exit: coils off is all that matters
            pass


atexit.register(_close_all_at_exit)


class Session:
    """A connection to one coil driver; see the module docstring."""

    def __init__(
        self,
        config: SessionConfig,
        *,
        catalogue: Catalogue | None = None,
        view: Any | None = None,
        plan: str | None = None,
    ) -> None:
        self.config = config
        self.session_id = str(uuid.uuid4())
        self.data_dir = Path(config.data_dir) if config.data_dir else default_data_dir()
        self.plan = plan
        self._own_catalogue = catalogue is None
        self.catalogue = catalogue
        self._view = view
        self.transport: Any = None
        self.clock: Clock = WALL_CLOCK
        self.device: DeviceInfo | None = None
        self.params: dict[str, float] = {}
        self.device_state: DeviceState | int | None = None
        self.device_faults = 0
        self.link_state = LinkState.CONNECTING
        self.last_status: ScenarioStatus | None = None
        self.angles_deg: tuple[float, float] | None = None
        self.interlocks = Interlocks(config.interlocks)
        self.link = LinkTracker()
        self.decoder = Decoder(TO_HOST)
        self.unwrapper = DeviceTimeUnwrapper()
        self.clock_est = ClockEstimator()
        self.log: LogWriter | None = None
        self.log_path: Path | None = None
        self.rrd_path: Path | None = None
        self.counters = collections.Counter[str]()
        self._seq = 0
        self._rx_partial = b""
        self._outbox: collections.deque[_Pending] = collections.deque()
        self._inflight: dict[tuple[int, int], _Pending] = {}
        # Frames go out from two threads: the I/O thread (heartbeats, retransmissions, replies to the
        # handshake) and, on a free-running wall clock, the thread that submits a command (it writes at
        # once instead of when the I/O thread's read returns: the MAVLink trigger's budget is 5 ms).
        # This lock makes "log the record, then write the bytes" one step and guards the in-flight table,
        # so the log's TX order is the wire order. Order: _tx_lock, then _cond, then the log's lock.
        self._tx_lock = threading.RLock()
        self._direct_tx = False  # set in open(): free-running on a wall clock
        self._tx_failure: str | None = None  # a write failed; handled on the I/O thread (_take_tx_failure)
        self._tx_owner: int | None = None  # thread ident of a caller inside _service_from_caller
        self._deferred_signal: int | None = None  # a signal that arrived during that (handled right after)
        self._cond = threading.Condition()
        self._waiters = 0
        self._unmet: list[Callable[[], bool]] = []
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._fatal: BaseException | None = None
        self._ready = threading.Event()
        self._run: _Run | None = None
        self._run_lock = threading.RLock()
        self._status_cbs: list[Callable[[ScenarioSnapshot], None]] = []
        self._event_cbs: list[Callable[[str, dict[str, Any]], None]] = []
        self._next_hb_s = 0.0
        self._next_stats_s = 0.0
        self._last_rx_s = 0.0
        self._link_lost_at_s: float | None = None
        self._next_reconnect_s = 0.0
        self._closed = False
        self._old_handlers: dict[int, Any] = {}
        self._free_run = True
        self._trip: Trip | None = None
        self._starting = False
        self._last_fault: str | None = None  # the run's latest latching fault (_fault_text)
        self._safety_pending: list[_Pending] = []
        self._last_rx_before_loss_s = 0.0
        self._results: dict[str, RunResult] = {}
        self._log_open = False
        # a fault that ends the session while the link still works (the run log cannot be written): coils
        # are off already; every wait but those of the coils-off commands raises it
        self._failure: EmassError | None = None
        self._last_requests: list[_Pending] = []  # of _handshake_commands
        self._operator_estop = False  # estop() was called and no disarm() since
        self._lossy_until_s = -1.0  # heartbeats go faster until then (the link was losing frames)
        self._device_rx_errors: int | None = None  # the device's count of bad host frames (its HEARTBEAT)
        self._resyncs_seen = 0  # our decoder's count of bad device frames, when last looked at
        self._bad_params: dict[str, str] = {}  # device-reported values the SPEC does not allow: why
        self._failure_reported = False
        self._failure_handled = False
        self._cat_jobs: queue.Queue[Callable[[], None] | None] = queue.Queue()
        self._cat_thread = threading.Thread(
            target=self._catalogue_worker, name="emass-catalogue", daemon=True
        )

    # ------------------------------------------------------------------------------------------ lifecycle
    def __enter__(self) -> Session:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def open(self) -> Session:
        """Open the link, the log, the catalogue and the view, and handshake; raises on failure."""
        from emass.protocol.transport import open_transport

        cfg = self.config
        stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%d-%H%M%S")
        self.log_path = (
            Path(cfg.log_path)
            if cfg.log_path
            else self.data_dir / "logs" / f"{stamp}-{self.session_id[:8]}.emlog"
        )
        # the log first, then the signal handlers, then the port: a signal at any moment of the start is
        # handled (logged, everything opened is released) rather than killing the process unrecorded
        try:
            self.log = LogWriter(
                self.log_path, reserve_bytes=cfg.log_reserve_bytes, on_trouble=self._on_log_trouble
            )
            self._log_open = True
            if self.catalogue is None:
                self.catalogue = Catalogue(self.data_dir)
        except OSError as exc:
            self.close()  # nothing was sent yet: release whatever was opened
            raise ConfigError(
                f"cannot write the run log and catalogue under {self.data_dir}: "
                f"{exc.strerror or exc}; choose another --data-dir (or EMASS_DATA_DIR)"
            ) from exc
        except BaseException:
            self.close()
            raise
        _live_sessions.add(self)
        self._install_signal_handlers()
        try:
            self.transport = open_transport(cfg.port, **cfg.transport_options)
            self.clock = getattr(self.transport, "clock", None) or WALL_CLOCK
            self._free_run = (
                cfg.free_run if cfg.free_run is not None else not isinstance(self.clock, VirtualClock)
            )
            # lockstep on a virtual clock keeps every write on the I/O thread: its behaviour must not change
            self._direct_tx = self._free_run and not isinstance(self.clock, VirtualClock)
            if self._view is None and (cfg.save_rrd or cfg.view):
                from emass.bench.view import LiveView

                self.rrd_path = self.log_path.with_suffix(".rrd") if cfg.save_rrd else None
                self._view = LiveView(self.rrd_path, spawn=cfg.view, recording_id=self.session_id)
        except BaseException as exc:
            self._event("session_error", error=f"{type(exc).__name__}: {exc}", port=cfg.port)
            self.close()  # nothing was sent yet: release the port and whatever else was opened
            if isinstance(exc, OSError) and not isinstance(exc, EmassError):
                raise SessionError(f"cannot start the session on {cfg.port}: {exc.strerror or exc}") from exc
            raise
        self._cat_thread.start()
        self._event(
            "session_start",
            session_id=self.session_id,
            emass_version=__version__,
            port=cfg.port,
            log_format=1,
            config=_config_dict(cfg),
            clock=type(self.clock).__name__,
            rrd_path=str(self.rrd_path) if self.rrd_path else None,
        )
        for name in sorted(cfg.interlocks.disabled):
            self._event("interlock_disabled", interlock=name, by="configuration")
        self._reconcile_catalogue()
        self._thread = threading.Thread(target=self._io_main, name="emass-session-io", daemon=True)
        self._thread.start()
        try:
            self._wait(
                lambda: self._ready.is_set(),
                cfg.handshake_timeout_s * (HANDSHAKE_BUDGET + 1),
                "the handshake",
                check_link=False,
            )
            for name, value in cfg.params.items():
                self.set_param(name, value)
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        """ESTOP then DISARM (if the link is up), end an active run, stop the I/O thread, close files.

        Every step runs whatever failed before it (a full disk, a broken link): the port, the threads and
        the files are always released. A session failure nobody was told of yet is raised at the end.
        """
        if self._closed:
            return
        self._closed = True
        try:
            if self._thread is not None and self._thread.is_alive() and self.link_state == LinkState.UP:
                self._safe_stop("session end")
                if self._run is not None:
                    if self._failure is not None:
                        self._finish_run("fail", str(self._failure))
                    else:
                        self._finish_run("abort", "session closed while the run was active")
        except Exception as exc:  # noqa: BLE001 - the rest of the close must run; the log says what failed
            self._event("close_error", error=f"{type(exc).__name__}: {exc}")
        finally:
            self._release()
        if self._failure is not None and not self._failure_reported:
            self._failure_reported = True
            raise self._failure

    def _release(self) -> None:
        """The second half of close(): each step runs even if one before it failed."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        self.link_state = LinkState.CLOSED
        if self.log is not None and self._rx_partial:  # an unfinished frame at close is kept too
            now = self.clock.monotonic()
            partial, self._rx_partial = self._rx_partial, b""
            self._log_call(self.log.write, RecordKind.RX_BAD, int(now * 1e9), time.time_ns(), None, partial)
        steps: list[tuple[str, Callable[[], None]]] = [
            (
                "session_stop",
                lambda: self._event(
                    "session_stop",
                    link=self.link_summary(),
                    clock_map=self._mapping_dict(),
                    counters=dict(self.counters),
                ),
            ),
            ("signal handlers", self._restore_signal_handlers),
            ("transport", self._close_transport),
            ("catalogue writes", self._drain_catalogue),  # pending writes first: they may log an error
            ("live view", lambda: self._view.close() if self._view is not None else None),
            ("log", self._close_log),
            (
                "catalogue",
                lambda: self.catalogue.close() if self.catalogue and self._own_catalogue else None,
            ),
        ]
        for what, step in steps:
            try:
                step()
            except Exception as exc:  # noqa: BLE001 - release the rest; a failed log close is reported
                if isinstance(exc, LogWriteError) and self._failure is None:
                    self._failure = exc
                self.counters[f"close_error_{what}"] += 1
        _live_sessions.discard(self)

    def _close_transport(self) -> None:
        if self.transport is not None:
            try:
                with self._tx_lock:  # not under a caller's frame write that got past the checks
                    self.transport.close()
            except Exception:  # noqa: BLE001 - closing a broken link must not hide the real error
                pass

    def _drain_catalogue(self) -> None:
        self._cat_jobs.put(None)
        if self._cat_thread.is_alive():
            self._cat_thread.join(timeout=30.0)

    def _close_log(self) -> None:
        if self.log is not None:
            self._log_open = False
            self.log.close()

    def _reconcile_catalogue(self) -> None:
        """Runs that an earlier session left ``running`` (it was killed) get what their log says."""
        assert self.catalogue is not None
        try:
            fixed = self.catalogue.reconcile_stale()
        except Exception as exc:  # noqa: BLE001 - the catalogue stays as it was; this session can still run
            self._event("catalogue_error", error=f"reconciling stale runs: {type(exc).__name__}: {exc}")
            return
        for r in fixed:
            self._event("run_reconciled", run_id=r.run_id, status=r.status, reason=r.reason, added=r.added)

    def _safe_stop(self, why: str) -> None:
        """Coils off: ESTOP then DISARM, each retried; errors are logged, not raised."""
        for msg in (Estop(), Disarm()):
            try:
                self.command(msg, check=False, priority=True)
            except Exception as exc:  # noqa: BLE001 - keep trying the next step, the log says what failed
                self._event("safe_stop_error", command=msg.NAME, error=str(exc), why=why)
        self._event("coils_off", why=why)

    def _install_signal_handlers(self) -> None:
        if (
            not self.config.install_signal_handlers
            or threading.current_thread() is not threading.main_thread()
        ):
            return
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            try:
                self._old_handlers[sig] = signal.signal(sig, self._on_signal)
            except (ValueError, OSError):
                pass

    def _restore_signal_handlers(self) -> None:
        for sig, old in self._old_handlers.items():
            try:
                signal.signal(sig, old)
            except (ValueError, OSError, TypeError):
                pass
        self._old_handlers.clear()

    def _on_signal(self, signum: int, _frame: Any) -> None:
        if self._tx_owner == threading.get_ident():
            # the main thread was interrupted while writing a frame (it may hold the log's lock, which is
            # not reentrant): coils off as soon as that write is complete, in _service_from_caller
            self._deferred_signal = signum
            return
        name = signal.Signals(signum).name
        self._event("signal", signal=name)
        self.close()  # ESTOP + DISARM before anything else happens
        if signum == signal.SIGINT:
            raise KeyboardInterrupt
        raise SystemExit(128 + signum)

    # ------------------------------------------------------------------------------------------ public API
    def add_status_callback(self, cb: Callable[[ScenarioSnapshot], None]) -> None:
        self._status_cbs.append(cb)

    def add_event_callback(self, cb: Callable[[str, dict[str, Any]], None]) -> None:
        self._event_cbs.append(cb)

    def command(
        self, msg: Message, *, check: bool = True, priority: bool = False, timeout_s: float | None = None
    ) -> Ack | Nack:
        """Send a command and wait for its ACK/NACK (retransmitted with the same seq on timeout).

        Raises :class:`CommandRejected` on a NACK (unless ``check=False``), :class:`DeviceTimeout` if no reply
        came after the retries, :class:`LinkLost` if the link went down meanwhile.
        """
        return self._command(msg, check=check, priority=priority, timeout_s=timeout_s)

    def _command(
        self,
        msg: Message,
        *,
        check: bool = True,
        priority: bool = False,
        timeout_s: float | None = None,
        on_sent: Callable[[], None] | None = None,
    ) -> Ack | Nack:
        """:meth:`command`; ``on_sent()`` runs once the command is submitted (written, on a wall clock)."""
        if threading.current_thread() is self._thread:
            raise SessionError(
                "session.command() called from the session's I/O thread (a callback); "
                "hand the work to another thread"
            )
        safety = isinstance(msg, _SAFETY_COMMANDS)
        if self._failure is not None and not safety:
            self._failure_reported = True
            raise self._failure
        if self.link_state != LinkState.UP and not self._thread_alive():
            raise LinkLost(f"the link to {self.config.port} is closed")
        if self.link_state != LinkState.UP:
            if not self.config.reconnect or self._closed:
                raise LinkLost(f"the link to {self.config.port} is {self.link_state.value}")
            # the link is being re-established: wait for the handshake and safe stop, not interleave with it
            self._wait(
                lambda: self.link_state == LinkState.UP,
                self.config.reconnect_timeout_s,
                f"the link to {self.config.port} to come back",
                check_link=False,
            )
        p = self._submit(msg, priority)
        if on_sent is not None:
            on_sent()  # bookkeeping that must not delay the command; its reply may be on its way already
        budget = (
            timeout_s
            if timeout_s is not None
            else self.config.ack_timeout_s * (self.config.retries + 1) + 1.0
        )
        try:
            self._wait(p.done.is_set, budget, f"the reply to {msg.NAME}", check_link=False, safety=safety)
        except DeviceTimeout:
            p.error = p.error or DeviceTimeout(
                f"no reply to {msg.NAME} (seq {p.seq}) from {self.config.port}"
            )
        if p.error is not None:
            raise p.error
        assert p.reply is not None
        if check and isinstance(p.reply, Nack):
            raise _rejected(msg, p.reply)
        return p.reply

    def set_param(self, name: str | int, value: float) -> float:
        """SET_PARAM (range-checked first); returns the value the device reports."""
        spec = param_spec(name)
        spec.check(value)
        previous = self.params.pop(spec.name, None)  # wait for the PARAM_VALUE this command produces
        self._bad_params.pop(spec.name, None)
        self.command(SetParam(param=spec.param, value=float(value)))
        for attempt in range(HANDSHAKE_ATTEMPTS):
            try:
                self._wait(
                    lambda: spec.name in self.params or spec.name in self._bad_params,
                    REPLY_DATA_TIMEOUT_S,
                    f"PARAM_VALUE {spec.name}",
                )
                break
            except DeviceTimeout:
                if attempt == HANDSHAKE_ATTEMPTS - 1:
                    raise
                self.command(GetParam(param=int(spec.param)))  # the PARAM_VALUE was lost: ask again
        if spec.name in self._bad_params:
            if previous is not None:
                self.params[spec.name] = previous  # the last value the SPEC allows stays in use
            raise DeviceError(
                f"after SET_PARAM {spec.name}={value:g} the device on {self.config.port} reports "
                f"{self._bad_params[spec.name]}: the coils were commanded off"
            )
        self._event("param_set", name=spec.name, value=float(value), applied=self.params.get(spec.name))
        return self.params[spec.name]

    def arm(self) -> None:
        if self.device_faults:
            names = ", ".join(getattr(c, "name", str(c)) for c in fault_codes(self.device_faults))
            raise DeviceFault(
                f"the device has latched faults ({names}); clear them with "
                f"--clear-faults (emass) or session.clear_faults() after fixing the cause",
                code=None,
            )
        reply = self.command(Arm(), check=False)
        if isinstance(reply, Nack):
            if reply.error == ErrorCode.FAULT_ACTIVE:
                raise DeviceFault(
                    "the device refused ARM: a latched fault is active; clear it with "
                    "--clear-faults (session.clear_faults()) after fixing the cause"
                )
            state = self._fresh_device_state() if reply.error == ErrorCode.BAD_STATE else None
            if state == DeviceState.ESTOP and self._operator_estop:
                raise DeviceError(
                    "the device is in ESTOP (session.estop()): disarm it (session.disarm()) before a new run"
                )
            if state == DeviceState.ESTOP:  # the DISARM after our coils-off ESTOP was lost: send it again
                self.command(Disarm(), check=False)
                reply = self.command(Arm(), check=False)
                state = DeviceState.ARMED if isinstance(reply, Ack) else self._fresh_device_state()
            if state != DeviceState.ARMED:
                assert isinstance(reply, Nack)  # an ACKed second ARM left it ARMED
                raise _rejected(Arm(), reply)
            # armed (our mirror was stale, or a retransmitted ARM was executed twice): fine
        self._wait(
            lambda: self.device_state in (DeviceState.ARMED, DeviceState.RUNNING),
            2.0,
            "the device to report ARMED",
        )

    def _fresh_device_state(self) -> DeviceState | int | None:
        """The device state of the next device HEARTBEAT (up to 1 s): after a BAD_STATE NACK our mirror
        of it (heartbeats and the states ACKs imply) may be stale on a lossy or busy link."""
        hb0 = self.counters["heartbeats"]
        try:
            self._wait(lambda: self.counters["heartbeats"] > hb0, 1.0, "a device HEARTBEAT")
        except DeviceTimeout:
            return None
        return self.device_state

    def _send_run_command(self, run: _Run, msg: Message) -> None:
        """A run's command; on a BAD_STATE NACK with the device found IDLE (our mirror said ARMED) or ARMED
        (a retransmission executed twice), armed if needed and sent once more as a new command."""
        try:
            self._command(msg, on_sent=lambda: self._announce_run(run))
            return
        except CommandRejected as exc:
            if exc.error != ErrorCode.BAD_STATE:
                raise
            state = self._fresh_device_state()
            if state not in (DeviceState.IDLE, DeviceState.ARMED):
                raise
        self.counters["run_command_resent"] += 1
        self._event("run_command_resent", False, command=msg.NAME, device_state=_name(state))
        if state == DeviceState.IDLE:
            self.arm()
        self._command(msg)

    def disarm(self) -> None:
        self.command(Disarm(), check=False)
        self._operator_estop = False

    def estop(self) -> None:
        """ESTOP by the caller: the device stays in ESTOP until :meth:`disarm` (never left automatically)."""
        self._operator_estop = True
        self.command(Estop(), check=False, priority=True)

    def clear_faults(self) -> None:
        """CLEAR_FAULTS (logged): the device returns to IDLE, disarmed."""
        self.command(ClearFaults())
        self.device_faults = 0
        self._trip = None
        self._event("faults_cleared")

    def start_scenario(
        self,
        motor: int | Scenario,
        law: int | ControlLaw | None = None,
        *,
        targets_deg: tuple[float, float] | None = None,
        coils1: tuple[int, ...] = (),
        coils2: tuple[int, ...] = (),
        ideal_sensing: bool = False,
        note: str | None = None,
        plan_step: int | None = None,
        max_settle_time_s: float | None = None,
        trigger: dict[str, Any] | None = None,
    ) -> str:
        """Start a scenario and return its run id once the device ACKed RUN_SCENARIO (module docstring)."""
        scen = Scenario(int(motor))
        msg = self._run_message(scen, law, targets_deg, coils1, coils2, ideal_sensing)
        kind = {Scenario.NEUTRAL: "neutral", Scenario.CUSTOM: "custom"}.get(scen, "scenario")
        run = self._claim_and_begin(
            kind,
            int(scen),
            int(msg.law),
            msg,
            note=note,
            plan_step=plan_step,
            extra={"scenario": _scenario_dict(msg), "trigger": trigger},
        )
        run.max_settle_time_s = max_settle_time_s
        try:
            self._send_run_command(run, msg)
        except BaseException as exc:
            self._finish_run("fail", f"RUN_SCENARIO not accepted: {exc}")
            raise
        self._await_catalogue(run)
        return run.run_id

    def _claim_and_begin(
        self, kind: str, scenario: int | None, law: int | None, msg: Message | None, **kw: Any
    ) -> _Run:
        """Reserve the session for a new run, arm if needed (no lock held), write the start record."""
        with self._run_lock:
            if self._run is not None or self._starting:
                active = self._run.run_id[:8] if self._run else "(starting)"
                raise ScenarioBusy(f"run {active} is still active; stop it or wait for it first")
            if self.link_state != LinkState.UP:
                raise LinkLost(f"the link to {self.config.port} is {self.link_state.value}")
            self._starting = True
        try:
            # coils-off commands of an interlock trip go out (and are answered) before anything new
            self._wait(
                lambda: all(p.done.is_set() for p in self._safety_pending),
                5.0,
                "the interlock's ESTOP/DISARM",
            )
            self._safety_pending.clear()
            if msg is not None and self.device_state != DeviceState.ARMED:
                self.arm()
            with self._run_lock:
                run = self._begin_run(kind, scenario, law, **kw)
                run.cmd = msg
        finally:
            self._starting = False
        return run

    def neutral(self, law: int | ControlLaw | None = None, **kw: Any) -> str:
        """Return the magnets to their park positions (scenario 5), stopping a running scenario first."""
        if self._run is not None:
            self.stop_scenario()
        return self.start_scenario(Scenario.NEUTRAL, law, **kw)

    def stop_scenario(self) -> None:
        """STOP_SCENARIO: coils off, the device stays armed; the active run ends ``abort``."""
        self.command(StopScenario(), check=False, priority=True)
        if self._run is not None:
            self._finish_run("abort", "stopped by the host (STOP_SCENARIO)")

    def wait_run_done(self, run_id: str, timeout_s: float) -> RunResult | None:
        """Wait up to ``timeout_s`` (session clock) for a run to end; None if it is still running."""
        with self._run_lock:
            run = self._run if self._run is not None and self._run.run_id == run_id else None
        if run is not None:
            try:
                self._wait(run.done.is_set, timeout_s, f"run {run_id[:8]}", check_link=False)
            except DeviceTimeout:
                if not run.done.is_set():
                    return None
        # a run aborted by an interlock is over once its coils-off commands are answered
        pending = list(self._safety_pending)
        if pending:
            try:
                self._wait(
                    lambda: all(p.done.is_set() for p in pending),
                    5.0,
                    "the interlock's ESTOP/DISARM",
                    check_link=False,
                )
            except DeviceTimeout as exc:
                self._event("safe_stop_error", error=str(exc), why="interlock")
        return run.result if run is not None else self._result_of(run_id)

    def wait_for_run(
        self, run_id: str, timeout_s: float = 60.0, *, waited_s: float | None = None
    ) -> RunResult:
        """Wait (on the session clock) for a run to end; on timeout the scenario is stopped, the run fails.
        ``waited_s``: the caller's whole timeout when it waited in steps before (the failure names it)."""
        result = self.wait_run_done(run_id, timeout_s)
        if result is not None:
            return result
        try:
            self.command(StopScenario(), check=False, priority=True)
        except Exception as exc:  # noqa: BLE001 - the run fails either way; record why
            self._event("stop_error", error=str(exc))
        limit = timeout_s if waited_s is None else waited_s
        self._finish_run("fail", f"host timeout: no result within {limit:g} s", hint=True)
        result = self.wait_run_done(run_id, 0.0)
        assert result is not None
        return result

    def wait(self, seconds: float) -> None:
        """Let ``seconds`` pass on the session clock (streams keep flowing and being logged)."""
        self._wait(lambda: False, seconds, "", timeout_ok=True)

    def scenario_state(self) -> ScenarioSnapshot:
        st = self.last_status
        run = self._run
        angles = self.angles_deg
        if st is not None and angles is None:
            angles = (st.angle1_cdeg / 100.0, st.angle2_cdeg / 100.0)
        return ScenarioSnapshot(
            run_id=run.run_id if run else None,
            scenario=int(st.scenario) if st else None,
            law=int(st.law) if st else None,
            state=_name(st.state) if st else "NONE",
            result=_name(st.result) if st else "NONE",
            progress_pct=int(st.progress_pct) if st else 0,
            elapsed_s=st.elapsed_us / 1e6 if st else 0.0,
            angles_deg=angles,
            cog_m=cog_m(*angles) if angles else None,
            device_state=_name(self.device_state) if self.device_state is not None else "UNKNOWN",
            link=self.link_state.value,
        )

    def step_magnet(self, magnet: int, steps: int) -> str:
        """STEP_MAGNET as a run of kind ``step`` (arms first); returns the run id after the ACK."""
        return self._manual_run("step", StepMagnet(magnet=magnet, steps=steps))

    def set_coil(self, coil: int, current_a: float, max_on_s: float = 0.0) -> str:
        """SET_COIL as a run of kind ``coil``: the device NACKs out-of-range currents/on-times."""
        return self._manual_run(
            "coil",
            SetCoil(
                coil=coil, current_ma=int(round(current_a * 1000)), max_on_ms=int(round(max_on_s * 1000))
            ),
        )

    def begin_monitor_run(self, note: str | None = None) -> str:
        """A run with no command: streams only (``emass monitor``)."""
        run = self._claim_and_begin("monitor", None, None, None, note=note)
        self._announce_run(run)
        self._await_catalogue(run)
        return run.run_id

    def end_run(self, status: str = "success", reason: str = "ended by the operator") -> RunResult | None:
        """End the active manual/monitor run."""
        run = self._run
        if run is None:
            return None
        self._finish_run(status, reason)
        return run.result

    def log_external(
        self, channel: int, direction: str, data: bytes, host_mono_s: float | None = None
    ) -> None:
        """Log another link's bytes (``direction`` "rx" or "tx"; ``channel`` 1 = MAVLink) with the run."""
        kind = RecordKind.EXT_RX if direction == "rx" else RecordKind.EXT_TX
        t = self.clock.monotonic() if host_mono_s is None else host_mono_s
        if self.log is not None and self._log_open:
            self._log_call(
                self.log.write,
                kind,
                int(t * 1e9),
                time.time_ns(),
                self._device_us_estimate(t),
                bytes([channel & 0xFF]) + bytes(data),
                RecordFlag.DEVICE_TIME_ESTIMATED,
            )

    def log_event(self, name: str, **fields: Any) -> None:
        """Write an application event (e.g. a MAVLink trigger decision) into the log."""
        self._event(name, **fields)

    @property
    def active_run_id(self) -> str | None:
        run = self._run
        return run.run_id if run else None

    @property
    def clock_mapping(self) -> ClockMapping | None:
        return self.clock_est.mapping()

    def disable_interlock(self, name: str, by: str = "operator") -> None:
        """Switch an interlock off explicitly; logged."""
        cfg = self.interlocks.cfg
        new = InterlockConfig(
            **{
                **{k: getattr(cfg, k) for k in cfg.__dataclass_fields__},
                "disabled": frozenset(cfg.disabled | {name}),
            }
        )
        self.interlocks.cfg = new
        self.interlocks.thermal.cfg = new
        self._event("interlock_disabled", interlock=name, by=by)

    # ------------------------------------------------------------------------------------------ runs
    def _run_message(
        self,
        scen: Scenario,
        law: int | ControlLaw | None,
        targets_deg: tuple[float, float] | None,
        coils1: tuple[int, ...],
        coils2: tuple[int, ...],
        ideal: bool,
    ) -> RunScenario:
        flags = RunFlags.IDEAL_SENSING if ideal else RunFlags.NONE
        law_v = ControlLaw(int(law)) if law is not None else ControlLaw.DEFAULT
        if scen == Scenario.CUSTOM:
            if targets_deg is None:
                raise ConfigError("a custom scenario needs target angles (targets_deg)")
            if not all(math.isfinite(a) and 0.0 <= a <= 360.0 for a in targets_deg):
                raise ConfigError(f"custom scenario targets must be 0..360 deg, got {tuple(targets_deg)}")
            t1, t2 = (int(round(a * 100)) % 36000 for a in targets_deg)
            return RunScenario(
                scenario=scen,
                law=law_v,
                flags=flags,
                target1_cdeg=t1,
                target2_cdeg=t2,
                coils1=tuple(coils1),
                coils2=tuple(coils2),
            )
        if targets_deg is not None or coils1 or coils2:
            raise ConfigError(
                f"scenario {scen.name} has fixed targets and coil sets; use the custom scenario"
            )
        return RunScenario(scenario=scen, law=law_v, flags=flags)

    def _manual_run(self, kind: str, msg: Message) -> str:
        run = self._claim_and_begin(kind, None, None, msg, extra={"command": msg.to_fields()})
        try:
            self._command(msg, on_sent=lambda: self._announce_run(run))
        except BaseException as exc:
            self._finish_run("fail", f"{msg.NAME} not accepted: {exc}")
            raise
        self._await_catalogue(run)
        return run.run_id

    def _begin_run(
        self,
        kind: str,
        scenario: int | None,
        law: int | None,
        *,
        note: str | None = None,
        plan_step: int | None = None,
        extra: dict[str, Any] | None = None,
    ) -> _Run:
        assert self.log is not None and self.catalogue is not None and self.log_path is not None
        run_id = str(uuid.uuid4())
        now_s = self.clock.monotonic()
        wall = _utc_iso()
        offset = self.log.tell()
        dev = self.device
        start = {
            "run_id": run_id,
            "session_id": self.session_id,
            "kind": kind,
            "started_wall": wall,
            "started_host_mono_s": now_s,
            "operator_note": note or self.config.operator_note,
            "backend": dev.board if dev else None,
            "port": self.config.port,
            "device": asdict(dev) if dev else None,
            # hostname and pid: how the next command tells that this session is gone, if it never ends the run
            "host": {
                "emass": __version__,
                "protocol": PROTOCOL_VERSION,
                "hostname": socket.gethostname(),
                "pid": os.getpid(),
            },
            "params": dict(self.params),
            "config": _config_dict(self.config),
            "plan": self.plan,
            "plan_step": plan_step,
            "interlocks_disabled": sorted(self.interlocks.cfg.disabled),
            **(extra or {}),
        }
        # the start record goes into the log now, before the run's command (log readers give a run every
        # record after its run_start); its listeners hear of it in _announce_run, after the command
        self._event("run_start", False, **start)
        run = _Run(run_id, None, kind, scenario, law, now_s, offset, start=start)
        run.catalogue_row = dict(
            run_id=run_id,
            session_id=self.session_id,
            kind=kind,
            started_wall=wall,
            log_path=str(self.log_path),
            log_offset_start=offset,
            start=start,
            scenario=scenario,
            law=law,
            operator_note=note or self.config.operator_note,
            backend=dev.board if dev else None,
            port=self.config.port,
            firmware_version=f"{dev.firmware}+{dev.build_hash}" if dev else None,
            protocol_version=f"{dev.protocol}.{dev.protocol_minor}" if dev else None,
            plan=self.plan,
            plan_step=plan_step,
            rrd_path=str(self.rrd_path) if self.rrd_path else None,
        )
        self._last_fault = None
        self._run = run
        self.interlocks.scenario_running = kind in ("scenario", "neutral", "custom")
        # streams that must keep flowing while a scenario runs (their silence trips ``stream_gap``)
        expected = set()
        if self.params.get("TILT_RATE_HZ", 0) > 0 and dev is not None and "IMU" in dev.capabilities:
            expected.add("TiltSample")
        if self.params.get("MAGNET_STATE_RATE_HZ", 0) > 0:
            expected.add("MagnetState")
        self.interlocks.expected_streams = expected
        return run

    def _announce_run(self, run: _Run) -> None:
        """Queue the run's catalogue row, tell the live view and the listeners; once per run.

        Called right after the run's command was submitted (on a wall clock: written), or before the run
        ends if that comes first. The catalogue row is written on the catalogue thread: an SQLite commit
        takes milliseconds, and the queue is FIFO, so the row exists before the run's stop is written.
        """
        with self._run_lock:
            if run.announced:
                return
            run.announced = True
            self._cat_jobs.put(functools.partial(self._catalogue_begin, run, run.catalogue_row))
        if self._view is not None:
            self._view.submit(
                "run", run.started_mono_s, {"run_id": run.run_id, "kind": run.kind, "scenario": run.scenario}
            )
        self._announce_event("run_start", run.started_mono_s, run.start)
        self._notify_status()

    def _catalogue_begin(self, run: _Run, row: dict[str, Any]) -> None:
        """On the catalogue thread: insert the run's row; its number goes to the run (and its result)."""
        assert self.catalogue is not None
        try:
            number = self.catalogue.begin_run(**row)
        except BaseException as exc:
            run.catalogue_error = exc
            raise  # the worker logs it (catalogue_error)
        else:
            with self._run_lock:  # _finish_run reads the number under this lock
                run.number = number
                if run.result is not None:
                    run.result.number = number
        finally:
            run.catalogued.set()

    def _await_catalogue(self, run: _Run) -> None:
        """Before a run id is handed out: its catalogue row must exist (``emass runs show ID`` works).

        Waited for after the run's command went out, so the SQLite commit overlaps the device's reply
        instead of delaying the command. A run the catalogue cannot record does not go on: coils off, the
        run fails, the error is raised (the run log has its start and stop records).
        """
        timeout_s = CATALOGUE_WAIT_S
        if run.catalogued.wait(timeout_s) and run.catalogue_error is None:
            return
        err = run.catalogue_error or SessionError(
            f"the run catalogue under {self.data_dir} did not record run {run.run_id[:8]} within "
            f"{timeout_s:g} s (another process holding it?)"
        )
        still_running = run.cmd is not None and run.result is None
        if still_running:  # coils off before anything is logged (the disk may be full)
            self._coils_off_now("the run catalogue could not record the run")
        # the run ends before the ACKed stop, so that the device's ABORTED status (the stop's echo) is not
        # taken for its end
        self._finish_run("fail", f"the run catalogue could not record the run: {err}")
        if still_running:
            try:
                self.command(StopScenario(), check=False, priority=True)
            except Exception as exc:  # noqa: BLE001 - the run has failed either way; record why
                self._event("stop_error", error=str(exc))
        raise err

    def _finish_run(
        self, status: str, reason: str, st: ScenarioStatus | None = None, *, hint: bool = False
    ) -> None:
        """End the active run; ``hint``: the device's behaviour ended it (a law known to fail is named)."""
        with self._run_lock:
            run = self._run
            if run is None or run.result is not None:
                return
            law = run.law_ran if run.law_ran is not None else run.law
            if hint and status != "success":
                reason += _law_hint(run.kind, run.scenario, law, self.params.get("CONTROL_LAW"))
            self._announce_run(run)  # ended before its command went out: its start comes first everywhere
            st = st or self.last_status
            angles = self.angles_deg
            if st is not None and run.saw_running:
                angles = (st.angle1_cdeg / 100.0, st.angle2_cdeg / 100.0)
            settle = None
            if st is not None and st.state == ScenarioState.SETTLED and run.saw_running:
                settle = st.elapsed_us / 1e6
            if (
                status == "success"
                and run.max_settle_time_s is not None
                and settle is not None
                and settle > run.max_settle_time_s
            ):
                status, reason = (
                    "fail",
                    f"settled in {settle:.3f} s, slower than the plan's limit of {run.max_settle_time_s:g} s",
                )
            cog = cog_m(*angles) if angles else None
            result = RunResult(
                run.run_id,
                status,
                reason,
                _name(st.result) if (st is not None and run.saw_running) else None,
                settle,
                angles,
                cog,
                run.number,
                law,
            )
            assert self.log is not None and self.catalogue is not None
            now_s = self.clock.monotonic()
            stop = {
                **result.as_dict(),
                "stopped_wall": _utc_iso(),
                "stopped_host_mono_s": now_s,
                "duration_s": now_s - run.started_mono_s,
                "clock_map": self._mapping_dict(),
                "link": self.link_summary(),
                "device_state": _name(self.device_state),
            }
            self._event("run_stop", **stop)
            # the catalogue write runs on its own thread: SQLite may wait for another writer (busy
            # timeout), and the I/O thread, which often ends runs, must keep heartbeating meanwhile
            results = {
                "settle_time_s": settle,
                "final_angle1_deg": angles[0] if angles else None,
                "final_angle2_deg": angles[1] if angles else None,
                "cog_x_m": cog[0] if cog else None,
                "cog_y_m": cog[1] if cog else None,
            }
            self._cat_jobs.put(
                functools.partial(
                    self.catalogue.finish_run,
                    run.run_id,
                    status=status,
                    reason=reason,
                    stopped_wall=stop["stopped_wall"],
                    log_offset_end=self.log.tell(),
                    stop=stop,
                    results=results,
                    law=law,
                )
            )
            self._results[run.run_id] = result
            run.result = result
            self._run = None
            self.interlocks.scenario_running = False
        run.done.set()
        if self._view is not None:
            self._view.submit("run_end", now_s, result.as_dict())
        self._notify_status()
        with self._cond:
            self._cond.notify_all()

    def _result_of(self, run_id: str) -> RunResult:
        if run_id in self._results:
            return self._results[run_id]
        assert self.catalogue is not None
        row = self.catalogue.get_run(run_id)
        if row.status == "running":
            raise SessionError(f"run {run_id[:8]} belongs to another session and is still running")
        stop = row.stop or {}
        return RunResult(
            row.run_id,
            row.status,
            row.reason or "",
            stop.get("result"),
            row.settle_time_s,
            (row.final_angle1_deg, row.final_angle2_deg) if row.final_angle1_deg is not None else None,
            (row.cog_x_m, row.cog_y_m) if row.cog_x_m is not None else None,
            row.number,
            row.law,
        )

    # ------------------------------------------------------------------------------------------ waiting
    def _thread_alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _wait(
        self,
        pred: Callable[[], bool],
        timeout_s: float,
        what: str,
        *,
        check_link: bool = True,
        timeout_ok: bool = False,
        safety: bool = False,
    ) -> None:
        """Wait on the session clock until ``pred()``; ``safety``: a coils-off command's reply, awaited even
        after a session failure."""
        deadline = self.clock.monotonic() + timeout_s
        real_deadline = time.monotonic() + max(60.0, timeout_s * 10)  # a frozen clock must not hang us

        def unmet() -> bool:
            return not pred() and self.clock.monotonic() < deadline

        with self._cond:
            self._waiters += 1
            self._unmet.append(unmet)
        self._wake.set()
        try:
            with self._cond:
                while not pred():
                    if self._fatal is not None:
                        raise self._fatal
                    if self._failure is not None and not safety:
                        self._failure_reported = True
                        raise self._failure
                    if check_link and self.link_state == LinkState.DOWN and not self.config.reconnect:
                        raise LinkLost(f"the link to {self.config.port} was lost")
                    if (
                        self.clock.monotonic() >= deadline
                        or not self._thread_alive()
                        or time.monotonic() > real_deadline
                    ):
                        if timeout_ok:
                            return
                        if self._fatal is not None:
                            raise self._fatal
                        raise DeviceTimeout(
                            f"timed out after {timeout_s:g} s waiting for {what} on {self.config.port}"
                        )
                    self._cond.wait(0.05)
        finally:
            with self._cond:
                self._waiters -= 1
                self._unmet.remove(unmet)

    def _submit(self, msg: Message, priority: bool) -> _Pending:
        with self._cond:
            seq = self._seq
            self._seq = (self._seq + 1) & 0xFFFF
            p = _Pending(msg, seq, encode_message(msg, seq))
            if priority:
                self._outbox.appendleft(p)
            else:
                self._outbox.append(p)
        self._wake.set()
        if self._direct_tx and self._thread is not None and threading.current_thread() is not self._thread:
            # write it now rather than when the I/O thread's read returns (up to READ_TIMEOUT_S later)
            self._service_from_caller()
        return p

    def _service_from_caller(self) -> None:
        """Send queued commands from a caller's thread; only while the link is up (checked under the lock).

        A write failure is left to the I/O thread (``_tx_failure``): link-loss handling runs there only.
        """
        with self._tx_lock:
            if self.link_state != LinkState.UP or self._stop.is_set():
                return  # the I/O thread owns the link while it connects, reconnects or closes
            self._tx_owner = threading.get_ident()
            try:
                self._service_locked(self.clock.monotonic())
            finally:
                self._tx_owner = None
        if self._deferred_signal is not None and threading.current_thread() is threading.main_thread():
            signum, self._deferred_signal = self._deferred_signal, None
            self._on_signal(signum, None)

    # ------------------------------------------------------------------------------------------ I/O thread
    def _io_main(self) -> None:
        try:
            self._connect(initial=True)
            self.link_state = LinkState.UP
            self._ready.set()
            while not self._stop.is_set():
                self._step()
        except BaseException as exc:  # noqa: BLE001 - any failure: coils off, tell the waiters
            self._fatal = exc if isinstance(exc, Exception) else SessionError(f"session stopped: {exc!r}")
            self._emergency_coils_off("I/O thread error")  # first: before any logging that may fail
            self._event("session_error", error=f"{type(exc).__name__}: {exc}")
            self._fail_pending(self._fatal)
            if self._run is not None:
                self._finish_run("fail", f"session error: {exc}")
        finally:
            with self._cond:
                self._cond.notify_all()

    def _emergency_coils_off(self, why: str) -> None:
        """From the I/O thread, without waiting for replies: write ESTOP and DISARM directly."""
        if self.link_state != LinkState.UP:
            return
        self._coils_off_now(why)

    def _coils_off_now(self, why: str) -> int:
        """ESTOP then DISARM straight onto the wire, no reply awaited, logged only after they were written:
        a fault path (the log itself may be failing) commands the coils off before anything else."""
        if self.transport is None:
            return 0
        sent: list[tuple[float, bytes]] = []
        with self._tx_lock:
            for msg in (Estop(), Disarm()):
                seq = self._next_seq()
                wire = encode_message(msg, seq)
                try:
                    self.transport.write(wire)
                except Exception:  # noqa: BLE001 - the link is failing; nothing more can be sent
                    break
                now = self.clock.monotonic()
                sent.append((now, wire))
                # in flight like any command: retransmitted if its ACK does not come, and the ACK sets the
                # device state (a heartbeat sent before the device saw them must not be the last word)
                p = _Pending(msg, seq, wire, attempts=1, deadline_s=now + self.config.ack_timeout_s)
                self._inflight[(seq, int(msg.TYPE))] = p
            if len(sent) == 2:
                self.device_state = DeviceState.IDLE  # what ESTOP then DISARM leave (heartbeats confirm it)
        for t, wire in sent:
            self.counters["tx"] += 1
            if self.log is not None and self._log_open:
                self._log_call(
                    self.log.write,
                    RecordKind.TX_FRAME,
                    int(t * 1e9),
                    time.time_ns(),
                    self._device_us_estimate(t),
                    wire,
                    RecordFlag.DEVICE_TIME_ESTIMATED,
                )
        self._event("coils_off", why=why, acknowledged=False, sent=len(sent))
        return len(sent)

    def _on_log_trouble(self, reason: str) -> None:
        """The log writer's report of a full disk or a write error (on the thread that wrote): coils off at
        once, then the session fails; the I/O thread ends the run (``_handle_failure``)."""
        self.counters["log_trouble"] += 1
        if self._failure is not None:
            return
        self._failure = LogWriteError(
            f"{reason}; the coils were commanded off and the session stopped; free space, then check the "
            f"log with `emass log verify {self.log_path}`"
        )
        self._coils_off_now("the run log cannot be written")
        self._event("log_write_failed", reason=reason)
        self._wake.set()

    def _handle_failure(self) -> None:
        """On the I/O thread, once: fail the commands other than coils-off ones, end the run as failed."""
        self._failure_handled = True
        assert self._failure is not None
        with self._tx_lock, self._cond:
            pend = [
                p
                for p in list(self._inflight.values()) + list(self._outbox)
                if not isinstance(p.msg, _SAFETY_COMMANDS)
            ]
            for p in pend:
                self._inflight.pop((p.seq, int(p.msg.TYPE)), None)
                if p in self._outbox:
                    self._outbox.remove(p)
        for p in pend:
            p.error = self._failure
            p.done.set()
        if self._run is not None:
            self._finish_run("fail", str(self._failure))
        with self._cond:
            self._cond.notify_all()

    def _log_call(self, fn: Callable[..., None], *args: Any) -> bool:
        """Write to the log; False if it failed (the writer has told ``_on_log_trouble`` already)."""
        try:
            fn(*args)
        except LogWriteError:
            self.counters["log_records_lost"] += 1
            return False
        return True

    def _next_seq(self) -> int:
        with self._cond:
            s = self._seq
            self._seq = (self._seq + 1) & 0xFFFF
            return s

    def _idle(self) -> bool:
        if self._free_run or self._outbox or self._inflight:
            return False
        # lockstep: simulated time advances only while some caller waits for something not yet true, so
        # the same sequence of calls gives the same simulated run (no time slips in between calls)
        with self._cond:
            waits = list(self._unmet)
        return not any(_safe_pred(w) for w in waits)

    def _step(self) -> None:
        if self._failure is not None and not self._failure_handled:
            self._handle_failure()
        if self.link_state == LinkState.DOWN:
            self._try_reconnect()
            return
        if self._idle():
            # virtual clock and nobody waiting: time stands still until someone submits or waits
            self._wake.wait(0.05)
            self._wake.clear()
            return
        now = self.clock.monotonic()
        self._service(now)
        # a fixed read timeout: reads return as soon as bytes arrive, and a constant value spares serial
        # ports a reconfiguration per read; heartbeats and retransmissions are at most one step late
        try:
            data = self.transport.read(4096, timeout=READ_TIMEOUT_S)
        except (TransportError, OSError) as exc:
            self._on_link_lost(f"read failed: {exc}")
            return
        if data:
            self._ingest(data, time.perf_counter())
        self._take_tx_failure()  # a caller's direct write may have failed meanwhile
        if self.link_state != LinkState.UP:
            return
        now = self.clock.monotonic()
        if now - self._last_rx_s > self.config.link_timeout_s:
            self._on_link_lost(
                f"no valid frame from the device for {now - self._last_rx_s:.2f} s "
                f"(link timeout {self.config.link_timeout_s:g} s)"
            )
            return
        trip = self.interlocks.poll(now)
        if trip:
            self._on_trip(trip)
        run = self._run
        if run is not None and run.fault_wait_until_s is not None and now >= run.fault_wait_until_s:
            latched = ", ".join(_name(c) for c in fault_codes(self.device_faults)) or "none reported"
            st = run.failed_status
            self._finish_run(
                "fail",
                f"the scenario failed: {_name(st.result) if st else 'FAULT'} "
                f"(no FAULT frame arrived; latched faults: {latched})",
                st,
                hint=True,
            )
        if now >= self._next_stats_s:
            self._next_stats_s = now + self.config.stats_period_s
            self._event(
                "link_stats",
                **self.link_summary(),
                retransmits=self.counters["retransmit"],
                tx_frames=self.counters["tx"],
                view_dropped=getattr(self._view, "dropped", 0),
            )

    def _service(self, now: float) -> None:
        """On the I/O thread: send queued commands, retransmit overdue ones, send a heartbeat when due."""
        with self._tx_lock:
            self._service_locked(now)
        self._take_tx_failure()

    def _take_tx_failure(self) -> None:
        """On the I/O thread: a failed write (from any thread) means the link is lost."""
        reason, self._tx_failure = self._tx_failure, None
        if reason is not None:
            self._on_link_lost(reason)

    def _service_locked(self, now: float) -> None:
        cfg = self.config
        while self._outbox and len(self._inflight) < 4:
            with self._cond:
                p = self._outbox.popleft()
            p.attempts = 1
            p.deadline_s = now + cfg.ack_timeout_s
            self._inflight[(p.seq, int(p.msg.TYPE))] = p
            self._write_frame(p.wire, 0)
        for key, p in list(self._inflight.items()):
            if now >= p.deadline_s:
                if p.attempts > cfg.retries:
                    del self._inflight[key]
                    p.error = DeviceTimeout(
                        f"no ACK/NACK for {p.msg.NAME} (seq {p.seq}) after {p.attempts} "
                        f"attempts of {cfg.ack_timeout_s:g} s on {cfg.port}"
                    )
                    p.done.set()
                    continue
                p.attempts += 1
                p.deadline_s = now + cfg.ack_timeout_s
                self.counters["retransmit"] += 1
                self._lossy_until_s = now + LOSSY_HOLD_S  # a command or its reply was lost
                self._write_frame(p.wire, RecordFlag.RETRANSMIT)  # same seq: the device will not re-execute
        if now >= self._next_hb_s:
            self._next_hb_s = now + self._heartbeat_period()
            hb = HostHeartbeat(host_time_ms=int(now * 1000) & 0xFFFFFFFF)
            self._write_frame(encode_message(hb, self._next_seq()), 0)

    def _heartbeat_period(self) -> float:
        """WATCHDOG_TIMEOUT_S / 4; / 8 while the link loses frames (either direction, in the last
        LOSSY_HOLD_S), so that a few heartbeats lost in a row do not let the device's watchdog trip."""
        if self.config.heartbeat_period_s:
            return self.config.heartbeat_period_s
        base = self.params.get("WATCHDOG_TIMEOUT_S", 0.5) / 4.0
        return base / 2.0 if self.clock.monotonic() < self._lossy_until_s else base

    def _note_loss(self, errors_seen: int) -> None:
        """The device's count of bad host frames, or ours of bad device frames, has grown."""
        if errors_seen > 0:
            self._lossy_until_s = self.clock.monotonic() + LOSSY_HOLD_S

    def _write_frame(self, wire: bytes, flags: int) -> None:
        now = self.clock.monotonic()
        assert self.log is not None
        # logged before it is written: a frame the device may have seen is always in the log (unless the
        # log cannot be written: the frame still goes out, the coils-off commands above all)
        if not self._log_call(
            self.log.write,
            RecordKind.TX_FRAME,
            int(now * 1e9),
            time.time_ns(),
            self._device_us_estimate(now),
            wire,
            flags | RecordFlag.DEVICE_TIME_ESTIMATED,
        ):
            self.counters["tx_unlogged"] += 1
        self.counters["tx"] += 1
        try:
            self.transport.write(wire)
        except (TransportError, OSError) as exc:
            # not handled here: the caller may be another thread holding _tx_lock (link loss ends runs,
            # fails pending commands and closes the transport, which is the I/O thread's job)
            if self._tx_failure is None:
                self._tx_failure = f"write failed: {exc}"
            self._wake.set()

    def _device_us_estimate(self, host_s: float) -> int | None:
        m = self.clock_est.mapping()
        return m.device_us(host_s) if m else None

    def _ingest(self, data: bytes, arrival: float) -> None:
        """Split at delimiters, decode, log (one write for the batch), then act on each message."""
        assert self.log is not None
        now = self.clock.monotonic()
        mono_ns = int(now * 1e9)
        wall = time.time_ns()
        buf = self._rx_partial + data
        parts = buf.split(DELIMITER)
        self._rx_partial = parts.pop()  # bytes after the last delimiter: an unfinished frame
        hoard = b""
        if len(self._rx_partial) > 4096:  # garbage without delimiters: log it rather than hoard it
            hoard, self._rx_partial = self._rx_partial, b""
        records: list[tuple[int, int, int, int | None, bytes, int]] = []
        messages: list[tuple[Any, int]] = []
        lead = b""
        decoder = self.decoder
        for part in parts:
            if not part:
                lead += DELIMITER  # delimiter runs are kept with the next record: the log stays byte-exact
                continue
            seg = lead + part + DELIMITER
            lead = b""
            frames = decoder.feed(part + DELIMITER)
            if frames:
                fr = frames[0]
                msg = fr.message
                dev_raw = getattr(msg, "device_time_us", None)
                flags = 0
                if dev_raw is not None:
                    dev = self.unwrapper.unwrap(int(dev_raw))
                    self.clock_est.add(dev, now)
                else:
                    dev = self._device_us_estimate(now)
                    flags = RecordFlag.DEVICE_TIME_ESTIMATED
                records.append((RecordKind.RX_FRAME, mono_ns, wall, dev, seg, flags))
                self.link.observe(fr)
                messages.append((msg, fr.seq))
            else:
                records.append((RecordKind.RX_BAD, mono_ns, wall, None, seg, 0))
        if lead or hoard:
            # exactly the bytes received: no delimiter is added to a hoard the device has not ended yet
            records.append((RecordKind.RX_BAD, mono_ns, wall, None, lead + hoard, 0))
            if hoard:
                decoder.feed(hoard)  # the decoder drops it as oversize and skips the rest to the delimiter
        if records and not self._log_call(self.log.write_batch, records, arrival):
            self.counters["rx_unlogged"] += len(records)
        if messages:
            self._last_rx_s = now
        for msg, seq in messages:
            self._dispatch(msg, now, seq)
        if messages:
            with self._cond:
                self._cond.notify_all()

    def _dispatch(self, msg: Any, now: float, seq: int | None = None) -> None:
        t = type(msg)
        if t in _CHECKED_MESSAGES and not self._valid(msg):
            return
        if t is Ack or t is Nack:
            with self._tx_lock:  # the in-flight table is shared with callers' direct writes
                p = self._inflight.pop((int(msg.acked_seq), int(msg.acked_type)), None)
            if p is None:
                self.counters["late_or_duplicate_reply"] += 1
                return
            run = self._run
            if run is not None and run.cmd is p.msg and t is Ack:
                run.acked = True
            if t is Ack:
                # the ACK is authoritative for the state it implies; heartbeats confirm it later
                implied = _STATE_AFTER_ACK.get(int(msg.acked_type))
                if implied is not None:
                    self.device_state = implied
                elif msg.acked_type == MsgType.STOP_SCENARIO and self.device_state == DeviceState.RUNNING:
                    # SPEC §3.1: the scenario ends, the device stays armed. Known now rather than at the next
                    # 5 Hz HEARTBEAT, so that a run started right after a stop needs no ARM round trip first
                    self.device_state = DeviceState.ARMED
            p.reply = msg
            p.done.set()
            return
        if t is DeviceHeartbeat:
            self.device_state = msg.state
            self.device_faults = int(msg.faults)
            self.counters["heartbeats"] += 1
            rx_errors = int(msg.rx_errors)
            if self._device_rx_errors is not None:
                self._note_loss((rx_errors - self._device_rx_errors) & 0xFFFF)
            self._device_rx_errors = rx_errors
            resyncs = self.decoder.stats.resyncs
            self._note_loss(resyncs - self._resyncs_seen)
            self._resyncs_seen = resyncs
            self._check_end_unseen(msg)
        elif t is ParamValue:
            self._on_param_value(msg)
        elif t is HelloReply:
            self.device = DeviceInfo.from_reply(msg)
        elif t is ScenarioStatus:
            self._on_status(msg, now)
        elif t is MagnetState:
            self.angles_deg = (msg.angle1_cdeg / 100.0, msg.angle2_cdeg / 100.0)
        elif t is Fault:
            self._on_fault(msg)
        trip = self.interlocks.on_message(msg, now, seq)
        sup = self.interlocks.last_superseded
        if sup is not None and sup.count > self.interlocks.cfg.max_stream_gap:
            # more than a loss would be allowed: logged, so that a reader of the log sees why it did not trip
            self._event(
                "coil_state_superseded",
                False,
                superseded=sup.count,
                lost=sup.lost,
                counter_from=sup.counter_from,
                counter_to=sup.counter_to,
            )
        if trip:
            self._on_trip(trip)
        if self._view is not None:
            self._view.submit_message(now, msg)

    def _check_end_unseen(self, hb: DeviceHeartbeat) -> None:
        """A run whose final SCENARIO_STATUS frames were all lost (three frames on a lossy link): the device
        HEARTBEAT says ARMED, twice, after the run's last RUNNING status, with no fault latched. By the
        SPEC's states the scenario then ended SETTLED (the host did not stop it; ABORTED needs that), unless
        it ran into SCENARIO_TIMEOUT_S; the run ends so, its reason saying that the end was inferred."""
        run, st = self._run, self.last_status
        if (
            run is None
            or not run.acked
            or not run.saw_running
            or run.result is not None
            or run.failed_status is not None
            or st is None
            or run.scenario is None
            or int(st.scenario) != run.scenario
            or st.state != ScenarioState.RUNNING
        ):
            return
        after = 0 < ((int(hb.device_time_us) - int(st.device_time_us)) & 0xFFFFFFFF) < 0x80000000
        if not (after and hb.state == DeviceState.ARMED and int(hb.faults) == 0):
            run.armed_heartbeats = 0
            return
        run.armed_heartbeats += 1
        if run.armed_heartbeats < 2:
            return
        self.counters["run_end_inferred"] += 1
        timeout_s = self.params.get("SCENARIO_TIMEOUT_S", float("inf"))
        if st.elapsed_us / 1e6 + 0.5 < timeout_s:
            self._finish_run(
                "success",
                "settled (inferred: the device left RUNNING without a fault, well within SCENARIO_TIMEOUT_S, "
                "and every SCENARIO_STATUS of the end was lost on the link; settle time unknown)",
                st,
            )
        else:
            self._finish_run(
                "fail",
                "the scenario ended near SCENARIO_TIMEOUT_S and every SCENARIO_STATUS of its end was lost "
                "on the link: settled or timed out, unknown",
                st,
            )

    def _valid(self, msg: Message) -> bool:
        """A device message the host acts on (state, faults, a run's end) must hold values the SPEC allows;
        one that does not is dropped, counted and logged (the first few), not believed."""
        try:
            msg.validate()
        except MessageError as exc:
            self.counters["invalid_device_messages"] += 1
            if self.counters["invalid_device_messages"] <= 10:
                self._event("invalid_device_message", False, message=msg.NAME, error=str(exc))
            return False
        return True

    def _on_param_value(self, msg: ParamValue) -> None:
        """Keep a device-reported value only if the SPEC allows it; an impossible one (inf, NaN, out of range)
        is never used (the heartbeat period derives from WATCHDOG_TIMEOUT_S): the handshake refuses such a
        device, and later the coils are commanded off and the run fails."""
        name = msg.param.name if isinstance(msg.param, Param) else f"PARAM_{int(msg.param)}"
        value = float(msg.value)
        spec = PARAM_SPECS.get(msg.param) if isinstance(msg.param, Param) else None
        problem = None
        if spec is not None:
            try:
                spec.check(value)
            except ConfigError as exc:
                problem = str(exc)
        elif not math.isfinite(value):
            problem = f"parameter {name}: value {value!r} is not a finite number"
        if problem is None:
            self.params[name] = value
            self._bad_params.pop(name, None)
            return
        self._bad_params[name] = problem
        self.counters["bad_param_value"] += 1
        if self.link_state == LinkState.UP:
            self._coils_off_now(f"the device reported an impossible {name}")
            self._event("bad_param_value", name=name, value=repr(value), problem=problem)
            if self._run is not None:
                self._finish_run("fail", f"the device reported an impossible parameter: {problem}")
        else:
            self._event("bad_param_value", name=name, value=repr(value), problem=problem)

    def _check_device(self, dev: DeviceInfo) -> None:
        """Refuse a device whose HELLO_REPLY describes something other than the mechanism (SPEC §3.1)."""
        if dev.coil_count != COIL_COUNT or dev.gate_count != GATE_COUNT:
            raise DeviceError(
                f"the device on {self.config.port} reports {dev.coil_count} coils and "
                f"{dev.gate_count} gates; this emass drives the mechanism of {COIL_COUNT} coils and "
                f"{GATE_COUNT} gates: refusing it"
            )

    def _on_status(self, st: ScenarioStatus, now: float) -> None:
        self.last_status = st
        if st.state in _ENDED_ARMED and self.device_state == DeviceState.RUNNING:
            self.device_state = DeviceState.ARMED  # as the next HEARTBEAT will say: no ARM before a new run
        self.angles_deg = (st.angle1_cdeg / 100.0, st.angle2_cdeg / 100.0)
        run = self._run
        if (
            run is not None
            and not run.acked
            and run.announced
            and run.scenario is not None
            and int(st.scenario) == run.scenario
            and st.state == ScenarioState.RUNNING
        ):
            # the device runs the scenario this run sent (its ACK was lost on the way): a previous run's
            # trailing statuses are terminal, never RUNNING, so from here its statuses are this run's
            run.acked = True
            self.counters["run_started_before_ack"] += 1
        if run is not None and run.scenario is not None and int(st.scenario) == run.scenario and run.acked:
            run.law_ran = int(st.law)
            if st.state == ScenarioState.RUNNING:
                run.saw_running = True
            elif st.state in _TERMINAL and run.failed_status is None:
                run.saw_running = True
                if st.state == ScenarioState.SETTLED:
                    self._finish_run("success", "settled: both magnets within tolerance of their targets", st)
                elif st.state == ScenarioState.ABORTED:
                    self._finish_run("abort", f"the device aborted the scenario ({_name(st.result)})", st)
                elif st.result in (ScenarioResult.FAULT, ScenarioResult.MAGNET_LOST):
                    self.device_state = DeviceState.FAULT
                    if self._last_fault is not None:
                        why = f"device fault {self._last_fault}; coils are off"
                        self._finish_run("fail", why, st, hint=True)
                    else:  # the FAULT frame that names the fault follows the status
                        run.failed_status = st
                        run.fault_wait_until_s = now + FAULT_FRAME_WAIT_S
                else:
                    self._finish_run("fail", f"the scenario failed: {_name(st.result)}", st, hint=True)
        self._notify_status()

    def _on_fault(self, f: Fault) -> None:
        code = f.code.name if isinstance(f.code, FaultCode) else f"code {int(f.code)}"
        self._event("fault", code=code, detail=int(f.detail))
        for cb in self._event_cbs:
            _safe_cb(cb, "fault", {"code": code, "detail": int(f.detail)})
        if int(f.code) == FaultCode.RESET:
            # the device restarted: its clock, seq and stream counters start again, its state is lost
            self.unwrapper.reset()
            self.clock_est.reset()
            self.link.reset()
            self.interlocks.reset_streams()
            if self._run is not None and self._run.acked:
                self._finish_run("fail", f"the device reset during the run (cause 0x{int(f.detail):02x})")
        if isinstance(f.code, FaultCode) and f.code.latches:  # SPEC §3.6
            self._last_fault = _fault_text(f)
            self.device_faults |= 1 << (int(f.code) - 1)
            self.device_state = DeviceState.FAULT  # latched: do not wait for the next heartbeat to know it
            run = self._run
            if run is not None:
                self._finish_run(
                    "fail", f"device fault {self._last_fault}; coils are off", run.failed_status, hint=True
                )

    def _on_trip(self, trip: Trip) -> None:
        if (
            self._trip is not None
            and self._run is None
            and self.device_state not in (DeviceState.ARMED, DeviceState.RUNNING)
        ):
            return  # already tripped and safe: do not flood the log with the same trip
        self._trip = trip
        self.counters[f"trip_{trip.name}"] += 1
        # coils off at once (no waiting on this thread): ESTOP first, then DISARM, both retried; written
        # before the trip is logged
        for msg in (Disarm(), Estop()):  # each goes to the front: ESTOP is sent first, then DISARM
            self._safety_pending.append(self._submit(msg, priority=True))
        if threading.current_thread() is self._thread:
            with self._tx_lock:
                self._service_locked(self.clock.monotonic())
        self._event("interlock_trip", interlock=trip.name, reason=trip.reason)
        for cb in self._event_cbs:
            _safe_cb(cb, "interlock_trip", {"name": trip.name, "reason": trip.reason})
        if self._run is not None:
            self._finish_run("abort", f"interlock {trip.name}: {trip.reason}", hint=True)

    def _fail_pending(self, exc: BaseException) -> None:
        # _tx_lock first: a caller's write in progress finishes before its command is failed
        with self._tx_lock, self._cond:
            pend = list(self._inflight.values()) + list(self._outbox)
            self._inflight.clear()
            self._outbox.clear()
        for p in pend:
            p.error = exc
            p.done.set()

    # ------------------------------------------------------------------------------------------ link
    def _connect(self, initial: bool) -> None:
        """Handshake on the I/O thread: HELLO, version check, GET_PARAM all. Raises on failure."""
        cfg = self.config
        self.decoder.reset()
        self._resyncs_seen = 0
        self._device_rx_errors = None
        self._rx_partial = b""
        self._tx_failure = None  # a new transport: a failure on the old one was handled already
        self.unwrapper.reset()
        self.clock_est.reset()
        self.link.reset()
        self.interlocks.reset_streams()
        self.device = None
        now = self.clock.monotonic()
        self._last_rx_s = now
        self._next_hb_s = now
        # CONNECTING until the handshake (and, on a reconnect, the safe stop) is done: callers' commands wait
        self.link_state = LinkState.CONNECTING
        # HELLO_REPLY and PARAM_VALUE are not acknowledged: on a lossy link one may be lost after its ACK,
        # so the request is repeated (a new command, a new seq) until the data came, waiting longer each
        # time, for as long as the handshake's budget lasts once the device has shown any sign of life
        budget_end = now + cfg.handshake_timeout_s * HANDSHAKE_BUDGET
        attempt = 0
        while self.device is None:
            attempt += 1
            if attempt == 1:  # with its retransmissions: a port where nothing answers fails here
                reply = self._handshake_command(
                    Hello(host_protocol=PROTOCOL_VERSION), budget_end, lambda: self.device is not None
                )
            else:
                reply = self._request_round(
                    Hello(host_protocol=PROTOCOL_VERSION), lambda: self.device is not None
                )
            if isinstance(reply, Nack):
                raise VersionMismatch(
                    f"the device refused HELLO (protocol {PROTOCOL_VERSION}): {_name(reply.error)}"
                )
            if self.device is None and attempt == 1:
                try:
                    self._inline_wait(lambda: self.device is not None, REPLY_DATA_TIMEOUT_S, "HELLO_REPLY")
                except DeviceTimeout:
                    pass
            if self.device is None and (
                self.clock.monotonic() >= budget_end or not self.decoder.stats.frames
            ):
                raise DeviceTimeout(
                    f"no HELLO_REPLY from {cfg.port} after {attempt} HELLOs "
                    f"({self.clock.monotonic() - now:.1f} s): is a coil driver connected there, at the "
                    f"right baud rate, on a link that delivers?"
                )
        dev = self.device
        assert dev is not None
        self._check_device(dev)
        if dev.protocol != PROTOCOL_VERSION:
            raise VersionMismatch(
                f"protocol version mismatch: this emass speaks protocol {PROTOCOL_VERSION}, "
                f"the device on {cfg.port} speaks {dev.protocol}.{dev.protocol_minor} "
                f"(firmware {dev.firmware}); update the one that is older"
            )
        if cfg.min_firmware is not None:
            fw = tuple(int(x) for x in dev.firmware.split("."))
            if fw < cfg.min_firmware:
                raise VersionMismatch(
                    f"firmware {dev.firmware} on {cfg.port} is older than the "
                    f"{'.'.join(map(str, cfg.min_firmware))} this emass requires; "
                    f"flash a newer build (emass flash)"
                )
        self.params.clear()
        self._bad_params.clear()

        def missing() -> list[Param]:
            return [
                p
                for p in PARAM_SPECS
                if PARAM_SPECS[p].name not in self.params and PARAM_SPECS[p].name not in self._bad_params
            ]

        self._handshake_commands([GetParam()], budget_end, lambda _m: not missing())
        try:
            self._inline_wait(lambda: not missing(), REPLY_DATA_TIMEOUT_S, "the parameter values")
        except DeviceTimeout:
            self._request_missing(missing, budget_end)
        if self._bad_params:
            raise DeviceError(
                f"the device on {cfg.port} reports impossible parameter values ("
                + "; ".join(self._bad_params.values())
                + "): refusing it (its safety limits cannot be trusted); check its firmware"
            )
        self._event("handshake", device=asdict(dev), params=dict(self.params), initial=initial)

    def _request_round(self, msg: Message, have_data: Callable[[], bool]) -> Ack | Nack | None:
        """A handshake request for one round (an ACK timeout and a grace for the data behind the ACK), not
        retransmitted: the next round is a new command, which the device executes again (a retransmission
        would only repeat the ACK)."""
        pend = self._submit(msg, priority=False)
        try:
            self._inline_wait(
                lambda: have_data() or isinstance(pend.reply, Nack),
                self.config.ack_timeout_s + 0.2,
                f"the reply to {msg.NAME}",
            )
        except DeviceTimeout:
            pass
        finally:
            with self._tx_lock, self._cond:
                self._inflight.pop((pend.seq, int(pend.msg.TYPE)), None)
                if pend in self._outbox:
                    self._outbox.remove(pend)
            pend.done.set()
        if isinstance(pend.error, LinkLost):
            raise pend.error
        return pend.reply

    def _request_missing(self, missing: Callable[[], list[Param]], budget_end: float) -> None:
        """Ask for the parameters again (GET_PARAM all, one round each) until every PARAM_VALUE came: one
        request brings every value, which on a lossy link beats asking for each."""
        requests = 1
        while missing():
            if self.clock.monotonic() >= budget_end:
                names = ", ".join(PARAM_SPECS[p].name for p in missing())
                raise DeviceTimeout(
                    f"no PARAM_VALUE for {names} from {self.config.port} after {requests} requests"
                )
            self._request_round(GetParam(), lambda: not missing())
            requests += 1

    def _handshake_command(
        self, msg: Message, budget_end: float, have_data: Callable[[], bool] | None = None
    ) -> Ack | Nack | None:
        """A handshake request; None if its replies were lost (the caller asks again) or the data it asks
        for came even though its ACK did not (``have_data``). A link on which nothing valid has arrived yet
        fails at once; a device that has shown a sign of life is retried while the budget lasts."""
        self._handshake_commands([msg], budget_end, lambda _m: have_data() if have_data else False)
        p = self._last_requests[0]
        return p.reply if p.error is None else None

    def _handshake_commands(
        self, msgs: list[Message], budget_end: float, have_data: Callable[[Message], bool]
    ) -> None:
        """Several handshake requests at once (pipelined: their round trips overlap); done when each is
        answered or has brought its data; what is left unanswered is given up (the caller asks again
        with new commands, which the device executes again: a retransmission would only repeat the ACK)."""
        pend = [self._submit(m, priority=False) for m in msgs]
        self._last_requests = pend
        try:
            self._inline_wait(
                lambda: all(p.done.is_set() or have_data(p.msg) for p in pend),
                self.config.ack_timeout_s * (self.config.retries + 2),
                f"the replies to {msgs[0].NAME}",
            )
        except DeviceTimeout:
            if self.clock.monotonic() >= budget_end or not self.decoder.stats.frames:
                raise
        open_ = [p for p in pend if not p.done.is_set()]
        if open_:
            with self._tx_lock, self._cond:
                for p in open_:
                    self._inflight.pop((p.seq, int(p.msg.TYPE)), None)
                    if p in self._outbox:
                        self._outbox.remove(p)
            for p in open_:
                p.error = DeviceTimeout(f"{p.msg.NAME} given up (its data came, or it is asked again)")
                p.done.set()
        failed = [p for p in pend if p.error is not None and not isinstance(p.error, DeviceTimeout)]
        if failed:
            raise failed[0].error  # type: ignore[misc]
        self.counters["handshake_retries"] += sum(1 for p in pend if p.error is not None)

    def _inline_command(self, msg: Message) -> Ack | Nack:
        p = self._submit(msg, priority=False)
        self._inline_wait(
            p.done.is_set, self.config.ack_timeout_s * (self.config.retries + 2), f"the reply to {msg.NAME}"
        )
        if p.error is not None:
            raise p.error
        assert p.reply is not None
        return p.reply

    def _inline_wait(self, pred: Callable[[], bool], timeout_s: float, what: str) -> None:
        deadline = self.clock.monotonic() + timeout_s
        while not pred():
            if self._stop.is_set():
                raise SessionError("session closed during the handshake")
            if self.clock.monotonic() >= deadline:
                raise DeviceTimeout(
                    f"no {what} from {self.config.port} within {timeout_s:g} s: is a coil "
                    f"driver connected there, at the right baud rate?"
                )
            now = self.clock.monotonic()
            self._service(now)
            try:
                data = self.transport.read(4096, timeout=0.01)
            except (TransportError, OSError) as exc:
                raise LinkLost(f"read from {self.config.port} failed during the handshake: {exc}") from exc
            if data:
                self._ingest(data, time.perf_counter())
            if self.link_state == LinkState.DOWN:
                raise LinkLost(f"the link to {self.config.port} failed during the handshake")

    def _on_link_lost(self, reason: str) -> None:
        if self.link_state in (LinkState.DOWN, LinkState.CLOSED):
            return
        now = self.clock.monotonic()
        self.link_state = LinkState.DOWN
        self._link_lost_at_s = now
        self._last_rx_before_loss_s = self._last_rx_s
        self._next_reconnect_s = now
        assert self.log is not None
        if self._rx_partial:
            partial, self._rx_partial = self._rx_partial, b""
            self._log_call(self.log.write, RecordKind.RX_BAD, int(now * 1e9), time.time_ns(), None, partial)
        self._event("link_lost", reason=reason, last_rx_host_mono_s=self._last_rx_s)
        for cb in self._event_cbs:
            _safe_cb(cb, "link_lost", {"reason": reason})
        self._fail_pending(LinkLost(f"link to {self.config.port} lost: {reason}"))
        if self._run is not None:
            # never resume blind: the run is over; the device's watchdog has switched the coils off
            self._finish_run("abort", f"link lost: {reason}")
        try:
            self.transport.close()
        except Exception:  # noqa: BLE001 - the link is already broken
            pass
        if not self.config.reconnect:
            self._fatal = LinkLost(f"link to {self.config.port} lost ({reason}); reconnect is off")
            self._stop.set()
        self._notify_status()

    def _try_reconnect(self) -> None:
        from emass.protocol.transport import open_transport

        cfg = self.config
        assert self._link_lost_at_s is not None
        # while the link is down, time passes on the wall clock (a virtual clock has nothing to drive it)
        clock = self.clock
        now = clock.monotonic()
        if now - self._link_lost_at_s > cfg.reconnect_timeout_s:
            self._fatal = LinkLost(
                f"link to {cfg.port} lost and not re-established within {cfg.reconnect_timeout_s:g} s"
            )
            self._event("reconnect_failed", after_s=now - self._link_lost_at_s)
            self._stop.set()
            return
        if now < self._next_reconnect_s:
            clock.sleep(min(0.05, self._next_reconnect_s - now))
            return
        self._next_reconnect_s = now + cfg.reconnect_interval_s
        self.counters["reconnect_attempts"] += 1
        try:
            self.transport = open_transport(cfg.port, **cfg.transport_options)
            self.clock = getattr(self.transport, "clock", None) or WALL_CLOCK
            self._connect(initial=False)
        except Exception as exc:  # noqa: BLE001 - any failure here just means "try again later"
            self.link_state = LinkState.DOWN
            self._event("reconnect_attempt_failed", error=f"{type(exc).__name__}: {exc}")
            try:
                if self.transport is not None:
                    self.transport.close()
            except Exception:  # noqa: BLE001
                pass
            return
        # the gap in the data: from the last frame before the loss to the link being usable again
        gap = self.clock.monotonic() - self._last_rx_before_loss_s if self.clock is clock else None
        # the device may still be armed or have faulted during the gap: make it safe before anything else
        for msg in (Estop(), Disarm()):
            try:
                self._inline_command(msg)
            except Exception as exc:  # noqa: BLE001
                self._event("safe_stop_error", command=msg.NAME, error=str(exc), why="reconnect")
        self._clear_link_faults()
        self.link_state = LinkState.UP
        self._event("link_restored", gap_s=gap, attempts=self.counters["reconnect_attempts"])
        for cb in self._event_cbs:
            _safe_cb(cb, "link_restored", {"gap_s": gap})
        self._link_lost_at_s = None
        self._notify_status()

    def _catalogue_worker(self) -> None:
        while True:
            job = self._cat_jobs.get()
            if job is None:
                return
            try:
                job()
            except Exception as exc:  # noqa: BLE001 - the log has the stop record; say the catalogue missed it
                self._event("catalogue_error", error=f"{type(exc).__name__}: {exc}")

    def _clear_link_faults(self) -> None:
        """After a reconnect: a latched WATCHDOG fault that the link gap itself caused is cleared (logged).

        The device's watchdog did its job during the gap (coils off). Any other latched fault stays for the
        operator to look at.
        """
        hb0 = self.counters["heartbeats"]
        try:
            self._inline_wait(lambda: self.counters["heartbeats"] > hb0, 1.0, "a device HEARTBEAT")
        except DeviceTimeout:
            return
        watchdog = 1 << (FaultCode.WATCHDOG - 1)
        if self.device_faults == watchdog and self.config.clear_link_faults_on_reconnect:
            try:
                self._inline_command(ClearFaults())
            except Exception as exc:  # noqa: BLE001 - stays latched; the operator sees it in the log and status
                self._event("faults_clear_error", error=str(exc))
                return
            self.device_faults = 0
            self._event(
                "faults_cleared", faults=["WATCHDOG"], why="the link gap made the device's watchdog trip"
            )

    # ------------------------------------------------------------------------------------------ helpers
    def _event(self, event_name: str, announce: bool = True, /, **fields: Any) -> None:
        """Log an event; ``announce``: also tell the live view and the event listeners now."""
        if self.log is None or not self._log_open:
            return
        now = self.clock.monotonic()
        try:
            self.log.event(event_name, int(now * 1e9), self._device_us_estimate(now), **fields)
        except LogWriteError:  # the writer has told _on_log_trouble already
            self.counters["log_records_lost"] += 1
        if announce:
            self._announce_event(event_name, now, fields)

    def _announce_event(self, event_name: str, now: float, fields: dict[str, Any]) -> None:
        if event_name in ("run_start", "run_stop", "link_lost", "link_restored", "interlock_trip"):
            if self._view is not None:
                self._view.submit(
                    "event",
                    now,
                    {
                        "event": event_name,
                        **{k: v for k, v in fields.items() if k in ("reason", "status", "run_id")},
                    },
                )
        if event_name in ("run_start", "run_stop"):
            for cb in self._event_cbs:
                _safe_cb(cb, event_name, fields)

    def link_summary(self) -> dict[str, Any]:
        """The link's loss statistics; COIL_STATE counter values superseded on the device are not lost.

        SPEC §3.2 lets a superseded change-driven COIL_STATE show as a counter gap: of the stream's counter
        gaps, ``lost`` keeps those the link may have lost and ``superseded`` counts the others.
        """
        out = self.link.summary(self.decoder.stats)
        acc = self.interlocks.accounting
        coil = out.get("streams", {}).get("COIL_STATE")
        if coil is not None:
            coil["lost"] = max(0, coil["lost"] - acc.coil_states_superseded)
            coil["superseded"] = acc.coil_states_superseded
            coil["largest_superseded_burst"] = acc.largest_superseded_burst
        return out

    def _mapping_dict(self) -> dict[str, Any] | None:
        m = self.clock_est.mapping()
        return m.as_dict() if m else None

    def _notify_status(self) -> None:
        if not self._status_cbs:
            return
        snap = self.scenario_state()
        for cb in self._status_cbs:
            _safe_cb(cb, snap)


def _safe_cb(cb: Callable[..., None], *args: Any) -> None:
    try:
        cb(*args)
    except Exception:  # noqa: BLE001 - a listener's bug must not stop acquisition
        pass


def _safe_pred(fn: Callable[[], bool]) -> bool:
    try:
        return bool(fn())
    except Exception:  # noqa: BLE001 - a broken predicate keeps time moving rather than freezing the run
        return True


def _fault_text(f: Fault) -> str:
    """A FAULT frame in words, with its detail as SPEC §3.6 defines it (coil, magnet)."""
    code, detail = int(f.code), int(f.detail)
    name = f.code.name if isinstance(f.code, FaultCode) else f"code {code}"
    if code in (FaultCode.OVER_TEMPERATURE, FaultCode.COIL_ON_TIME):
        return f"{name} on coil {detail} (paper coil {detail + 1})"
    if code == FaultCode.MAGNET_LOST:
        return f"{name}: magnet {detail + 1} (detail {detail})"
    return f"{name} (detail {detail})" if detail else name


def _law_hint(kind: str, scenario: int | None, law: int | None, default_law: float | None) -> str:
    """Why a run of eq. 13 in scenario II or IV failed, and the law that settles it; else ''."""
    if kind != "scenario" or scenario not in (Scenario.MOTOR_II, Scenario.MOTOR_IV) or law != ControlLaw.EQ13:
        return ""
    default = ", the device default" if default_law == ControlLaw.IMPROVED else ""
    return (
        "; eq. 13 overruns its coil set in scenarios II and IV: the improved law "
        f"(--law improved{default}) settles them"
    )


def _name(v: Any) -> str:
    return v.name if isinstance(v, enum.Enum) else str(v)


def _rejected(msg: Message, nack: Nack) -> CommandRejected:
    return CommandRejected(
        f"the device rejected {msg.NAME}: {_name(nack.error)}", msg_type=int(msg.TYPE), error=int(nack.error)
    )


def _scenario_dict(msg: RunScenario) -> dict[str, Any]:
    d: dict[str, Any] = {
        "scenario": _name(msg.scenario),
        "id": int(msg.scenario),
        "law": _name(msg.law),
        "flags": int(msg.flags),
    }
    spec = SCENARIOS.get(msg.scenario) if isinstance(msg.scenario, Scenario) else None
    if spec is not None:
        d.update(
            motor=spec.motor,
            targets_deg=[spec.target1_deg, spec.target2_deg],
            coils1=list(spec.coils1),
            coils2=list(spec.coils2),
        )
    elif int(msg.scenario) == Scenario.CUSTOM:
        d.update(
            targets_deg=[msg.target1_cdeg / 100.0, msg.target2_cdeg / 100.0],
            coils1=list(msg.coils1),
            coils2=list(msg.coils2),
        )
    return d


def _config_dict(cfg: SessionConfig) -> dict[str, Any]:
    d = {k: getattr(cfg, k) for k in cfg.__dataclass_fields__}
    d["interlocks"] = {
        k: (sorted(v) if isinstance(v, frozenset) else v) for k, v in asdict(cfg.interlocks).items()
    }
    d["data_dir"] = str(d["data_dir"]) if d["data_dir"] else None
    d["log_path"] = str(d["log_path"]) if d["log_path"] else None
    return d


# re-exported for callers that catch what start_scenario raises
__all__ = [
    "Session",
    "SessionConfig",
    "ScenarioSnapshot",
    "RunResult",
    "DeviceInfo",
    "LinkState",
    "ScenarioBusy",
    "CommandRejected",
    "DeviceFault",
    "LinkLost",
    "InterlockTripped",
    "ScenarioResult",
    "MsgType",
]
