"""Commands are written by the thread that issues them, not when the session's I/O thread's read returns.

Why: the MAVLink trigger's budget is 5 ms from a trigger datagram to RUN_SCENARIO on the
coil-driver link; a command that waits for the I/O thread's blocking read misses it. The tests put a
transport between the session and a real peer that records, for every write, which thread wrote and whether
the I/O thread was inside ``read()`` at that moment. They assert causality, never a wall-clock duration:

* a RUN_SCENARIO issued from another thread is written *while* the I/O thread is blocked in a read that only
  returns once the test has seen that write (a session that queues commands for the I/O thread fails here);
* with several threads issuing commands at once, the log's TX records are the wire's byte stream in the same
  order, every command is executed exactly once, and the log verifies;
* on a virtual clock (lockstep) every frame is still written by the I/O thread and a run gives the same
  result each time;
* the run's catalogue row, written after its command, exists when the run id is handed out, and a run the
  catalogue cannot record (another process holds its write lock) is stopped and fails.
"""

from __future__ import annotations

import sqlite3
import sys
import threading
from pathlib import Path
from typing import Any

import pytest
from emass.bench.catalogue import Catalogue
from emass.bench.errors import CatalogueError
from emass.bench.log import LogReader, RecordKind, verify
from emass.bench.session import Session, SessionConfig
from emass.protocol.frames import Decoder
from emass.protocol.messages import TO_DEVICE, TO_HOST, Ack, GetParam, MsgType, Param
from emass.protocol.transport import open_transport, register_scheme

sys.path.insert(0, str(Path(__file__).parent))
from fake_device import FakeConfig, FakeDevice  # noqa: E402

IO_THREAD = "emass-session-io"
READ_HOLD_LIMIT_S = 10.0  # a held read returns after this at the latest (a broken session must not hang)


class RecordingTransport:
    """Wraps a real transport (``rec+<inner url>``); can hold the I/O thread's ``read()`` until released."""

    def __init__(self, url: str, **options: Any) -> None:
        self.url = url
        self.inner = open_transport(url.split("+", 1)[1], **options)
        self.clock = getattr(self.inner, "clock", None)
        self.hold_reads = threading.Event()  # while set, each read blocks until ``release`` is set
        self.release = threading.Event()
        self.in_held_read = threading.Event()
        self._lock = threading.Lock()
        self._reading = 0
        self.writes: list[tuple[str, bool, bytes]] = []  # (writer thread, I/O thread inside read(), bytes)
        self.wrote = threading.Condition(self._lock)

    def read(self, max_bytes: int = 4096, timeout: float | None = 0.1) -> bytes:
        if not self.hold_reads.is_set():
            return self.inner.read(max_bytes, timeout)
        with self._lock:
            self._reading += 1
        self.in_held_read.set()
        try:
            # the worst case of a blocking read: it does not return when bytes arrive, only when released
            self.release.wait(READ_HOLD_LIMIT_S)
            return self.inner.read(max_bytes, 0)
        finally:
            with self._lock:
                self._reading -= 1
            self.in_held_read.clear()

    def write(self, data: bytes) -> None:
        with self._lock:
            self.writes.append((threading.current_thread().name, self._reading > 0, bytes(data)))
            self.wrote.notify_all()
        self.inner.write(data)

    def close(self) -> None:
        self.inner.close()

    def written_frames(self) -> list[tuple[str, bool, int, int]]:
        """(writer, during a read, type, seq) of every frame written, in wire order."""
        with self._lock:
            return _frames(self.writes)


def _frames(writes: list[tuple[str, bool, bytes]]) -> list[tuple[str, bool, int, int]]:
    dec = Decoder(TO_DEVICE)
    out = []
    for thread, reading, data in writes:
        out.extend((thread, reading, int(f.type), int(f.seq)) for f in dec.feed(data))
    return out


register_scheme("rec+socket", RecordingTransport)
register_scheme("rec+sim", RecordingTransport)


@pytest.fixture
def device() -> FakeDevice:
    d = FakeDevice()
    yield d
    d.close()


def _cfg(url: str, data_dir: Path, **kw: Any) -> SessionConfig:
    kw.setdefault("save_rrd", False)
    return SessionConfig(port=url, data_dir=data_dir, install_signal_handlers=False, **kw)


def _tx_records(path: Path) -> list[bytes]:
    return [r.data for r in LogReader(path) if r.kind == RecordKind.TX_FRAME]


def test_command_is_written_while_the_io_thread_is_blocked_in_read(
    device: FakeDevice, data_dir: Path
) -> None:
    with Session(_cfg("rec+" + device.url, data_dir, ack_timeout_s=1.0)) as s:
        s.arm()
        tr: RecordingTransport = s.transport
        tr.hold_reads.set()
        assert tr.in_held_read.wait(5.0), "the I/O thread never entered a read"
        result: dict[str, Any] = {}

        def trigger() -> None:  # as the MAVLink endpoint does: its own thread calls the session
            try:
                result["run_id"] = s.start_scenario(1)
            except Exception as exc:  # noqa: BLE001 - reported by the assertion below
                result["error"] = exc

        caller = threading.Thread(target=trigger, name="trigger-caller")
        caller.start()
        with tr.wrote:  # until RUN_SCENARIO is on the wire, or (a queued command) until the hold limit
            tr.wrote.wait_for(
                lambda: any(f[2] == MsgType.RUN_SCENARIO for f in _frames(tr.writes)),
                READ_HOLD_LIMIT_S / 2,
            )
        tr.hold_reads.clear()
        tr.release.set()
        caller.join(10.0)
        assert "error" not in result, result.get("error")
        runs = [f for f in tr.written_frames() if f[2] == MsgType.RUN_SCENARIO]
        assert len(runs) == 1, runs
        writer, during_read, _, seq = runs[0]
        assert writer == "trigger-caller"
        assert during_read, "RUN_SCENARIO was written only after the I/O thread's read returned"
        assert s.wait_for_run(result["run_id"], timeout_s=10.0).status == "success"
        log_path = s.log_path
    assert device.executed.count((int(MsgType.RUN_SCENARIO), seq)) == 1
    # logged before it was written: the TX record precedes the device's ACK in the log
    recs = [(r.kind, r.data) for r in LogReader(log_path)]
    run_tx = MsgType.RUN_SCENARIO
    tx_at = next(i for i, (k, d) in enumerate(recs) if k == RecordKind.TX_FRAME and _is(d, run_tx))
    ack_at = next(i for i, (k, d) in enumerate(recs) if k == RecordKind.RX_FRAME and _acks(d, seq))
    start_at = next(i for i, (k, d) in enumerate(recs) if k == RecordKind.EVENT and b'"run_start"' in d)
    assert start_at < tx_at < ack_at


def test_concurrent_callers_log_the_wire_order_and_execute_each_command_once(
    device: FakeDevice, data_dir: Path
) -> None:
    callers, per_caller = 4, 15
    params = [Param.I_MAX_A, Param.STATUS_RATE_HZ, Param.WATCHDOG_TIMEOUT_S, Param.CONTROL_LAW]
    errors: list[BaseException] = []
    with Session(_cfg("rec+" + device.url, data_dir)) as s:
        tr: RecordingTransport = s.transport
        start = threading.Barrier(callers)

        def caller(param: Param) -> None:
            start.wait()
            try:
                for _ in range(per_caller):
                    s.command(GetParam(param=int(param)))
            except BaseException as exc:  # noqa: BLE001 - reported below
                errors.append(exc)

        threads = [threading.Thread(target=caller, args=(p,), name=f"caller-{p.name}") for p in params]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30.0)
        s.wait(0.3)  # heartbeats from the I/O thread interleave with the callers' writes meanwhile
        log_path = s.log_path
    assert not errors, errors
    with tr._lock:
        wire = b"".join(d for _, _, d in tr.writes)
    assert b"".join(_tx_records(log_path)) == wire  # the log's TX records are the wire, in its order
    frames = tr.written_frames()
    writers = {f[0] for f in frames}
    assert IO_THREAD in writers and writers & {f"caller-{p.name}" for p in params}
    gets = [(t, q) for _, _, t, q in frames if t == MsgType.GET_PARAM]
    assert len(gets) >= callers * per_caller
    executed_gets = [k for k in device.executed if k[0] == MsgType.GET_PARAM]
    assert len(executed_gets) == len(set(executed_gets))  # exactly once, however often it was sent
    assert len(set(executed_gets)) == len(set(gets)) >= callers * per_caller + 1  # + the handshake's
    assert verify(log_path).ok


def test_virtual_clock_keeps_every_write_on_the_io_thread(data_dir: Path) -> None:
    results = []
    for attempt in range(2):
        with Session(_cfg("rec+sim://?clock=virtual&seed=3", data_dir / str(attempt))) as s:
            run_id = s.start_scenario(1)
            r = s.wait_for_run(run_id, timeout_s=30.0)
            frames = s.transport.written_frames()
        assert {f[0] for f in frames} == {IO_THREAD}
        assert not any(f[1] for f in frames)
        results.append((r.status, r.result, r.settle_time_s, r.final_angles_deg))
    assert results[0][0] == "success"
    assert results[0] == results[1]  # lockstep: the same calls give the same simulated run


def _is(data: bytes, t: MsgType) -> bool:
    fr = Decoder(TO_DEVICE).feed(data)
    return bool(fr) and fr[0].type == t


def _acks(data: bytes, seq: int) -> bool:
    fr = Decoder(TO_HOST).feed(data)
    return bool(fr) and isinstance(fr[0].message, Ack) and fr[0].message.acked_seq == seq


def test_a_run_the_catalogue_cannot_record_is_stopped_and_fails(data_dir: Path) -> None:
    """The catalogue row is written after RUN_SCENARIO (off the trigger's path), but never lost silently:
    another process holding the catalogue's write lock makes the run stop (coils off) and fail."""
    device = FakeDevice(FakeConfig(speed_deg_s=2.0))  # slow magnets: the run is still going meanwhile
    try:
        with Session(_cfg(device.url, data_dir)) as s:
            s.arm()
            assert s.catalogue is not None
            other = sqlite3.connect(s.catalogue.path, timeout=0.1, isolation_level=None)
            other.execute("BEGIN EXCLUSIVE")  # another writer holds the database (SQLite's own locking)
            try:
                with pytest.raises(CatalogueError, match="locked"):
                    s.start_scenario(1)
            finally:
                other.execute("ROLLBACK")
                other.close()
            assert s.active_run_id is None
            types = [t for t, _ in device.received]
            assert MsgType.STOP_SCENARIO in types[types.index(MsgType.RUN_SCENARIO):]  # coils off
            # the catalogue is free again: the next run is recorded before its id is handed out
            run_id = s.start_scenario(1)
            row = Catalogue(data_dir, readonly=True).get_run(run_id)
            assert row.status == "running" and row.number is not None
            s.stop_scenario()
            result = s.wait_for_run(run_id, timeout_s=5.0)
            assert (result.status, result.number) == ("abort", row.number)
            log_path = s.log_path
    finally:
        device.close()
    stops = [ev for _, ev in LogReader(log_path).events("run_stop")]
    assert [ev["status"] for ev in stops] == ["fail", "abort"]
    assert "catalogue" in stops[0]["reason"]
    assert len(list(LogReader(log_path).events("run_start"))) == 2
