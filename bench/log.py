"""The run log: an append-only, crash-safe record of every frame in both directions (the source of truth).

Format (documented in ``bench/docs/LOG_FORMAT.md``, version :data:`FORMAT_VERSION`)::

    file   := header record*
    header := magic "EMASSLOG" (8) | format_version:u16 | header_len:u16 | reserved:u32      (little-endian)
    record := sync:u16 = 0x4D45 | body_len:u32 | crc32:u32 | body[body_len]
    body   := kind:u8 | fixed_len:u8 | flags:u8 | reserved:u8 | host_mono_ns:i64 | wall_ns:i64
              | device_us:i64 | data[body_len - fixed_len]

``crc32`` (zlib) covers ``body_len`` and ``body``, so a torn or corrupted record is never mistaken for a
good one. ``fixed_len`` is the size of the fixed part (28 in version 1): a later version appends fields there
and an older reader still finds ``data``. Durability: every batch of records (the frames of one transport
read) reaches the kernel in one ``os.write`` before the session acts on it, so ``kill -9`` loses at most the
batch being written; a flusher thread ``fdatasync``s at most :data:`DEFAULT_FSYNC_INTERVAL_S` after data was
written, which bounds frame-to-durable latency against power loss too.
"""

from __future__ import annotations

import contextlib
import enum
import errno
import fcntl
import json
import mmap
import os
import struct
import threading
import time
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

from emass.bench.errors import LogDamaged, LogFormatError, LogWriteError

MAGIC = b"EMASSLOG"
FORMAT_VERSION = 1
_HEADER = struct.Struct("<8sHHI")
HEADER_LEN = _HEADER.size  # 16
SYNC = 0x4D45  # "EM" little-endian
_REC_HDR = struct.Struct("<HII")  # sync, body_len, crc32
REC_HDR_LEN = _REC_HDR.size  # 10
_FIXED_V1 = struct.Struct("<BBBBqqq")
FIXED_LEN_V1 = _FIXED_V1.size  # 28
MAX_BODY_LEN = 1 << 20  # a record body larger than 1 MiB is corruption, not data
NO_DEVICE_TIME = -(1 << 63)  # device_us of a record that carries no device time
DEFAULT_FSYNC_INTERVAL_S = 0.010


class RecordKind(enum.IntEnum):
    """What a record holds."""

    RX_FRAME = 1  # a valid frame received from the device: data = its wire bytes incl. the 0x00
    TX_FRAME = 2  # a frame sent to the device: data = its wire bytes
    RX_BAD = 3  # received bytes that did not form a valid frame (kept so the log is lossless)
    EVENT = 4  # a session event: data = UTF-8 JSON object with a "event" key
    EXT_RX = 5  # traffic of another link logged with the run (MAVLink): data = channel:u8 + raw bytes
    EXT_TX = 6


class RecordFlag(enum.IntFlag):
    """Per-record flags."""

    DEVICE_TIME_ESTIMATED = 1  # device_us was mapped from host time, not carried by the frame
    RETRANSMIT = 2  # a TX frame sent again with the same seq (SPEC §4)


@dataclass(slots=True)
class Record:
    """One log record; ``offset`` is where it starts in the file."""

    kind: RecordKind
    host_mono_ns: int
    wall_ns: int
    device_us: int | None
    data: bytes
    flags: int = 0
    offset: int = -1

    def event(self) -> dict[str, Any]:
        """The JSON object of an EVENT record."""
        if self.kind != RecordKind.EVENT:
            raise LogFormatError(f"record at offset {self.offset} is {self.kind.name}, not EVENT")
        return json.loads(self.data.decode("utf-8"))


def encode_record(
    kind: int, host_mono_ns: int, wall_ns: int, device_us: int | None, data: bytes, flags: int = 0
) -> bytes:
    """The bytes of one record (header + body)."""
    dev = NO_DEVICE_TIME if device_us is None else device_us
    body = _FIXED_V1.pack(kind, FIXED_LEN_V1, flags, 0, host_mono_ns, wall_ns, dev) + data
    blen = struct.pack("<I", len(body))
    crc = zlib.crc32(body, zlib.crc32(blen))
    return _REC_HDR.pack(SYNC, len(body), crc) + body


def encode_header(version: int = FORMAT_VERSION) -> bytes:
    return _HEADER.pack(MAGIC, version, HEADER_LEN, 0)


def _decode_body(body: bytes, offset: int) -> Record:
    if len(body) < 2:
        raise LogFormatError(f"record at offset {offset}: body of {len(body)} bytes is too short")
    fixed_len = body[1]
    if fixed_len < FIXED_LEN_V1 or fixed_len > len(body):
        raise LogFormatError(f"record at offset {offset}: fixed part length {fixed_len} is invalid")
    kind, _fl, flags, _res, mono, wall, dev = _FIXED_V1.unpack_from(body, 0)
    try:
        rkind = RecordKind(kind)
    except ValueError:
        rkind = kind  # a kind added by a newer version: kept, callers skip what they do not know
    return Record(
        rkind, mono, wall, None if dev == NO_DEVICE_TIME else dev, bytes(body[fixed_len:]), flags, offset
    )


# ------------------------------------------------------------------------------------------------ writing
@dataclass(slots=True)
class DurabilityStats:
    """Frame-to-durable latency (arrival of a batch to the fdatasync that covers it), in seconds."""

    syncs: int = 0
    batches: int = 0
    records: int = 0
    bytes: int = 0
    latencies_s: list[float] = field(default_factory=list)
    max_samples: int = 200_000

    def percentile_ms(self, q: float) -> float | None:
        if not self.latencies_s:
            return None
        xs = sorted(self.latencies_s)
        i = min(len(xs) - 1, max(0, int(round(q / 100.0 * (len(xs) - 1)))))
        return xs[i] * 1000.0


class LogWriter:
    """Appends records to a log file; thread-safe; a background thread fdatasyncs what was written.

    ``write_batch`` takes several records and writes them with one ``os.write`` (one system call, so a kill
    can tear at most that batch). ``arrival_s`` (``time.perf_counter()`` when the data arrived) feeds the
    frame-to-durable statistics.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        fsync_interval_s: float = DEFAULT_FSYNC_INTERVAL_S,
        track_latency: bool = True,
        reserve_bytes: int = 0,
        on_trouble: Callable[[str], None] | None = None,
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # O_APPEND: every write lands at the end even if the file was recovered/extended meanwhile
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        try:
            # held while the log is written: a reader in another process knows a writer is alive (the kernel
            # drops it when the process dies, kill -9 included), see :func:`writer_alive`
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(self._fd)
            raise LogFormatError(f"{self.path}: another process is writing this log") from None
        try:
            if os.fstat(self._fd).st_size == 0:
                os.write(self._fd, encode_header())
                os.fdatasync(self._fd)
            else:
                # appending to an existing log: it must be ours and end on a record boundary
                report = verify(self.path)
                if not report.ok:
                    raise LogFormatError(
                        f"{self.path}: cannot append to a damaged log ({report.problem}); "
                        f"run `emass log recover {self.path}` first"
                    )
            self._size = os.fstat(self._fd).st_size
            self.reserve_path: Path | None = None
            if reserve_bytes > 0:
                self.reserve_path = reserve_path_of(self.path)
                _make_reserve(self.reserve_path, reserve_bytes)
        except BaseException:
            os.close(self._fd)
            raise
        self.on_trouble = on_trouble
        self.write_errors = 0
        self._sync_error: str | None = None
        # reentrant: a signal handler on the main thread (coils off, then close) may write a record while
        # that thread was interrupted inside a write; a plain lock would deadlock the process there
        self._lock = threading.RLock()
        self._sync_lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._dirty = False
        self._pending_arrivals: list[float] = []
        self._closed = False
        self.fsync_interval_s = fsync_interval_s
        self.track_latency = track_latency
        self.stats = DurabilityStats()
        self._flusher = threading.Thread(target=self._flush_loop, name="emass-log-fsync", daemon=True)
        self._flusher.start()

    # -- writing
    def write(
        self,
        kind: int,
        host_mono_ns: int,
        wall_ns: int,
        device_us: int | None,
        data: bytes,
        flags: int = 0,
        arrival_s: float | None = None,
    ) -> None:
        self.write_raw(encode_record(kind, host_mono_ns, wall_ns, device_us, data, flags), 1, arrival_s)

    def write_batch(
        self, records: Iterable[tuple[int, int, int, int | None, bytes, int]], arrival_s: float | None = None
    ) -> None:
        """Write ``(kind, host_mono_ns, wall_ns, device_us, data, flags)`` tuples in one system call."""
        parts = [encode_record(*r) for r in records]
        if parts:
            self.write_raw(b"".join(parts), len(parts), arrival_s)

    def write_raw(self, blob: bytes, n_records: int, arrival_s: float | None = None) -> None:
        """Append whole records; all or nothing: a failed write is cut off again (the log stays valid).

        When the disk is full, the reserve file (if any) is released and the write tried once more, and
        ``on_trouble`` is told: what is being recorded is not lost, and the owner can stop in order (coils
        off, stop records) in the space the reserve freed. Raises :class:`LogWriteError` otherwise.
        """
        trouble = None
        try:
            with self._lock:
                if self._closed:
                    raise LogFormatError(f"{self.path}: log is closed")
                if self._sync_error is not None:
                    trouble, self._sync_error = self._sync_error, None
                try:
                    self._append(blob)
                except OSError as exc:
                    if exc.errno != errno.ENOSPC or not self._release_reserve():
                        self.write_errors += 1
                        trouble = f"cannot write the run log {self.path}: {exc.strerror or exc}"
                        raise LogWriteError(trouble) from exc
                    trouble = (
                        f"the disk holding the run log {self.path} is full ({exc.strerror}); "
                        f"its reserve of free space was released to end the session in order"
                    )
                    self._append(blob)  # raises (after cutting it off) if even the reserve is too small
                self.stats.batches += 1
                self.stats.records += n_records
                self.stats.bytes += len(blob)
                if self.track_latency and arrival_s is not None:
                    self._pending_arrivals.append(arrival_s)
                if not self._dirty:
                    self._dirty = True
                    self._cond.notify()
        except OSError as exc:  # the retry after releasing the reserve failed too
            self.write_errors += 1
            raise LogWriteError(f"cannot write the run log {self.path}: {exc.strerror or exc}") from exc
        finally:
            if trouble is not None and self.on_trouble is not None:
                self.on_trouble(trouble)  # outside the lock: the owner may write records from it

    def _append(self, blob: bytes) -> None:
        """Write ``blob`` at the end; on an error cut the file back to where it was (under the lock)."""
        view = memoryview(blob)
        try:
            while view:  # a regular file write is complete in practice; loop for correctness anyway
                n = os.write(self._fd, view)
                view = view[n:]
        except OSError:
            with contextlib.suppress(OSError):
                os.ftruncate(self._fd, self._size)  # a partial record would look like damage
            raise
        self._size += len(blob)

    def _release_reserve(self) -> bool:
        """Delete the reserve file; True if there was one (space was freed)."""
        path, self.reserve_path = self.reserve_path, None
        if path is None:
            return False
        try:
            path.unlink()
        except OSError:
            return False
        return True

    def event(
        self, event_name: str, host_mono_ns: int, device_us: int | None = None, /, **fields: Any
    ) -> None:
        """Write an EVENT record ``{"event": event_name, **fields}``."""
        payload = json.dumps({"event": event_name, **fields}, default=_json_default, separators=(",", ":"))
        self.write(RecordKind.EVENT, host_mono_ns, time.time_ns(), device_us, payload.encode("utf-8"))

    def tell(self) -> int:
        with self._lock:
            return os.lseek(self._fd, 0, os.SEEK_END)

    # -- durability
    def _flush_loop(self) -> None:
        while True:
            with self._lock:
                while not self._dirty and not self._closed:
                    self._cond.wait()
                if self._closed and not self._dirty:
                    return
            # let writes accumulate for up to one interval, then make them durable in one fdatasync
            time.sleep(self.fsync_interval_s)
            self.sync()

    def sync(self) -> None:
        """fdatasync what was written so far (the flusher calls it; close() does a last one)."""
        with self._sync_lock:  # one sync at a time; writers are never blocked by it
            with self._lock:
                if self._fd < 0:
                    return
                self._dirty = False
                arrivals, self._pending_arrivals = self._pending_arrivals, []
                fd = self._fd
            # outside the write lock: an fdatasync on a busy disk can take long, and the session's I/O
            # thread (heartbeats!) must never wait for it; close() cannot close fd meanwhile (_sync_lock)
            try:
                os.fdatasync(fd)
            except OSError as exc:  # reported by the next write (and close): data may not be durable
                with self._lock:
                    self._sync_error = f"cannot make the run log {self.path} durable: {exc.strerror or exc}"
                return
            now = time.perf_counter()
            with self._lock:
                self.stats.syncs += 1
                if arrivals:
                    lat = self.stats.latencies_s
                    lat.extend(now - a for a in arrivals)
                    if len(lat) > 2 * self.stats.max_samples:  # keep the most recent samples, bounded
                        del lat[: len(lat) - self.stats.max_samples]

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._cond.notify_all()
        self._flusher.join(timeout=5.0)
        self.sync()
        with self._sync_lock, self._lock:
            os.close(self._fd)
            self._fd = -1
        self._release_reserve()
        if self._sync_error is not None:
            err, self._sync_error = self._sync_error, None
            raise LogWriteError(err)

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def reserve_path_of(log_path: str | Path) -> Path:
    """Where a writer keeps its reserve of free space for ``log_path``."""
    p = Path(log_path)
    return p.with_name(p.name + ".reserve")


def _make_reserve(path: Path, size: int) -> None:
    """A file of ``size`` allocated bytes: released when the disk fills, so that the end is recorded."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        try:
            os.posix_fallocate(fd, 0, size)
        except OSError as exc:
            if exc.errno not in (errno.EOPNOTSUPP, errno.EINVAL, errno.ENOSYS):
                raise
            os.write(fd, bytes(size))  # a file system without fallocate: real blocks of zeros
    except BaseException:
        os.close(fd)
        with contextlib.suppress(OSError):
            path.unlink()
        raise
    os.close(fd)


def writer_alive(log_path: str | Path) -> bool:
    """Whether some process is writing ``log_path`` now (it holds the writer's lock)."""
    try:
        fd = os.open(log_path, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except OSError:
        return True
    finally:
        os.close(fd)  # also drops the shared lock taken just now
    return False


def _json_default(obj: Any) -> Any:
    if isinstance(obj, enum.Enum):
        return obj.name
    if isinstance(obj, bytes):
        return obj.hex()
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "__dataclass_fields__"):
        return {k: getattr(obj, k) for k in obj.__dataclass_fields__}
    raise TypeError(f"cannot store {type(obj).__name__} in a log event")


# ------------------------------------------------------------------------------------------------ reading
@dataclass(slots=True)
class VerifyReport:
    """Result of checking a log file."""

    path: str
    format_version: int
    records: int
    good_bytes: int  # the file is valid up to here
    file_bytes: int
    kinds: dict[str, int]
    problem: str | None = None  # None when the whole file is valid
    bad_offset: int | None = None
    resumable_offset: int | None = None  # first valid record after the damage, if any

    @property
    def ok(self) -> bool:
        return self.problem is None

    @property
    def torn_tail(self) -> bool:
        """Damage only at the end (what a kill during a write leaves), nothing valid after it."""
        return self.problem is not None and self.resumable_offset is None

    def as_dict(self) -> dict[str, Any]:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["ok"] = self.ok
        d["torn_tail"] = self.torn_tail
        return d


def read_header(f: BinaryIO, path: str) -> int:
    """Check the file header; returns the format version."""
    raw = f.read(HEADER_LEN)
    if len(raw) < HEADER_LEN:
        raise LogFormatError(f"{path}: {len(raw)} bytes is too short for an E-MASS log header")
    magic, version, header_len, _ = _HEADER.unpack(raw)
    if magic != MAGIC:
        raise LogFormatError(f"{path}: not an E-MASS log (magic {magic!r}, expected {MAGIC!r})")
    if version > FORMAT_VERSION:
        raise LogFormatError(
            f"{path}: log format version {version} is newer than this emass reads "
            f"({FORMAT_VERSION}); upgrade emass"
        )
    if header_len < HEADER_LEN:
        raise LogFormatError(f"{path}: header length {header_len} is invalid")
    f.seek(header_len)
    return version


def _scan(buf: bytes, start: int) -> Iterator[tuple[int, Record | None, str | None]]:
    """Yield ``(offset, record, None)`` per good record, then ``(offset, None, why)`` at the first bad one."""
    pos = start
    n = len(buf)
    while pos < n:
        if n - pos < REC_HDR_LEN:
            yield pos, None, f"truncated record header ({n - pos} of {REC_HDR_LEN} bytes)"
            return
        sync, blen, crc = _REC_HDR.unpack_from(buf, pos)
        if sync != SYNC:
            yield pos, None, f"bad record sync 0x{sync:04x}"
            return
        if blen > MAX_BODY_LEN or blen < 2:
            yield pos, None, f"implausible record length {blen}"
            return
        end = pos + REC_HDR_LEN + blen
        if end > n:
            yield pos, None, f"truncated record ({n - pos - REC_HDR_LEN} of {blen} body bytes)"
            return
        body = buf[pos + REC_HDR_LEN : end]
        if zlib.crc32(body, zlib.crc32(buf[pos + 2 : pos + 6])) != crc:
            yield pos, None, "record CRC mismatch"
            return
        try:
            rec = _decode_body(body, pos)
        except LogFormatError as exc:
            yield pos, None, str(exc)
            return
        yield pos, rec, None
        pos = end


@contextlib.contextmanager
def _mapped(path: Path) -> Iterator[Any]:
    """The file's current contents, memory-mapped (a long log is not read into memory at once)."""
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        if size == 0:
            yield b""
            return
        with mmap.mmap(f.fileno(), size, access=mmap.ACCESS_READ) as m:
            yield m


def _find_next_record(buf: bytes, start: int) -> int | None:
    """The offset of the next position after ``start`` where a valid record begins (for resync)."""
    sync_bytes = struct.pack("<H", SYNC)
    pos = buf.find(sync_bytes, start + 1)
    while pos >= 0:
        for _off, rec, _why in _scan(buf, pos):
            if rec is not None:
                return pos
            break
        pos = buf.find(sync_bytes, pos + 1)
    return None


class LogReader:
    """Reads a log file: ``for rec in LogReader(path)`` yields the valid records in order.

    Damage in the middle (valid records follow it) raises :class:`LogDamaged`, naming the offset and the
    record: a reader never silently processes only the part before it. ``resync=True`` (what ``--salvage``
    asks for) skips damaged stretches instead, continuing at the next valid record, and lists them in
    ``skipped``. A torn tail (a record cut off at the end: a kill, or a run still writing) ends iteration;
    ``strict=True`` raises on any damage. The file may be growing (a run still writing).
    """

    def __init__(self, path: str | Path, *, strict: bool = False, resync: bool = False) -> None:
        self.path = Path(path)
        self.strict = strict
        self.resync = resync
        if not self.path.exists():
            raise LogFormatError(f"{self.path}: no such log file")
        with open(self.path, "rb") as f:
            self.format_version = read_header(f, str(self.path))
            self._start = f.tell()
        self.problems: list[tuple[int, str]] = []
        self.skipped: list[tuple[int, int, str]] = []  # (offset, bytes skipped, why) with resync
        self.torn_tail: int | None = None  # offset of a torn last record, if iteration ended at one

    def __iter__(self) -> Iterator[Record]:
        with _mapped(self.path) as buf:
            yield from self._iter(buf)

    def _iter(self, buf: Any) -> Iterator[Record]:
        pos = self._start
        good = 0
        while True:
            damaged = False
            for off, rec, why in _scan(buf, pos):
                if rec is None:
                    self.problems.append((off, why or "damaged"))
                    if self.strict:
                        raise LogFormatError(f"{self.path}: offset {off}: {why}")
                    damaged = True
                    pos = off
                    break
                good += 1
                yield rec
            if not damaged:
                return
            nxt = _find_next_record(buf, pos)
            why = self.problems[-1][1]
            if nxt is None:
                self.torn_tail = pos
                if self.resync:
                    self.skipped.append((pos, len(buf) - pos, why))
                elif not why.startswith("truncated"):  # a complete last record that does not check
                    raise LogDamaged(
                        f"{self.path}: damaged at offset {pos} (record {good + 1}, the last one): {why}; "
                        f"read the records before it with --salvage, or repair the log with "
                        f"`emass log recover {self.path}`",
                        offset=pos,
                        record=good + 1,
                        resume_offset=None,
                    )
                return
            if not self.resync:
                raise LogDamaged(
                    f"{self.path}: damaged at offset {pos} (record {good + 1}): {why}; valid records resume "
                    f"at offset {nxt} ({nxt - pos} bytes later): read past it with --salvage, or repair the "
                    f"log with `emass log recover {self.path}`",
                    offset=pos,
                    record=good + 1,
                    resume_offset=nxt,
                )
            self.skipped.append((pos, nxt - pos, why))
            pos = nxt

    def damage_summary(self) -> str | None:
        """What a salvaging read skipped, in one line (None if nothing)."""
        if not self.skipped:
            return None
        total = sum(n for _o, n, _w in self.skipped)
        where = ", ".join(f"offset {o} ({w})" for o, _n, w in self.skipped[:3])
        more = f" and {len(self.skipped) - 3} more" if len(self.skipped) > 3 else ""
        return f"{self.path}: skipped {total} damaged bytes in {len(self.skipped)} stretch(es): {where}{more}"

    def records(self, kinds: Iterable[int] | None = None) -> Iterator[Record]:
        wanted = None if kinds is None else set(int(k) for k in kinds)
        for rec in self:
            if wanted is None or int(rec.kind) in wanted:
                yield rec

    def events(self, name: str | None = None) -> Iterator[tuple[Record, dict[str, Any]]]:
        for rec in self.records([RecordKind.EVENT]):
            ev = rec.event()
            if name is None or ev.get("event") == name:
                yield rec, ev


def verify(path: str | Path) -> VerifyReport:
    """Check every record of a log; says where the first damage is and whether valid data follows it."""
    p = Path(path)
    with open(p, "rb") as f:
        version = read_header(f, str(p))
        start = f.tell()
    kinds: dict[str, int] = {}
    records = 0
    good = start
    with _mapped(p) as buf:
        for off, rec, why in _scan(buf, start):
            if rec is None:
                nxt = _find_next_record(buf, off)
                return VerifyReport(str(p), version, records, off, len(buf), kinds, why, off, nxt)
            records += 1
            name = rec.kind.name if isinstance(rec.kind, RecordKind) else f"KIND_{int(rec.kind)}"
            kinds[name] = kinds.get(name, 0) + 1
            good = off + REC_HDR_LEN + struct.unpack_from("<I", buf, off + 2)[0]
        return VerifyReport(str(p), version, records, good, len(buf), kinds)


def check_readable(path: str | Path, *, salvage: bool = False) -> str | None:
    """Before a command reads a whole log: damage in the middle stops it with :class:`LogDamaged` (one line
    naming the file, the offset and the record) unless ``salvage``; returns a warning to show, if any.

    A torn tail (the last record cut off by a kill, or a run still writing) only warns: every record
    before it is whole.
    """
    rep = verify(path)
    if rep.ok:
        return None
    record = rep.records + 1
    if rep.torn_tail and (rep.problem or "").startswith("truncated"):
        return (
            f"{path}: the last record (record {record}, offset {rep.bad_offset}) is cut off: {rep.problem}; "
            f"the {rep.records} records before it are read"
        )
    resume = (
        f"valid records resume at offset {rep.resumable_offset}"
        if rep.resumable_offset is not None
        else "no valid record follows"
    )
    if salvage:
        return (
            f"{path}: damaged at offset {rep.bad_offset} (record {record}): {rep.problem}; {resume}; "
            f"--salvage: the damaged stretches are skipped"
        )
    raise LogDamaged(
        f"{path}: damaged at offset {rep.bad_offset} (record {record}, after {rep.records} good records): "
        f"{rep.problem}; {resume}. Read around the damage with --salvage, or repair the log with "
        f"`emass log recover {path}`",
        offset=rep.bad_offset or 0,
        record=record,
        resume_offset=rep.resumable_offset,
    )


@dataclass(slots=True)
class RecoverReport:
    path: str
    kept_records: int
    kept_bytes: int
    removed_bytes: int
    salvaged_records: int  # valid records found after a damaged stretch and kept
    backup_path: str | None

    def as_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def recover(path: str | Path, *, backup: bool = True) -> RecoverReport:
    """Repair a log in place: cut a torn tail, and drop damaged stretches in the middle keeping what follows.

    With ``backup`` the original file is kept as ``PATH.damaged`` (nothing is ever lost by recovering).
    All or nothing: if a file cannot be written (a full disk) nothing is changed and nothing partial is
    left; a torn tail without a backup is cut in place, which needs no free space. A reserve file left by
    a killed writer is deleted first (it is free space kept for that writer only).
    """
    p = Path(path)
    if writer_alive(p):
        raise LogFormatError(f"{p}: a session is still writing this log; recover it once that session ended")
    tmp = p.with_name(p.name + ".recovering")
    backup_tmp = p.with_name(p.name + ".damaged.part")
    for leftover in (tmp, backup_tmp, reserve_path_of(p)):  # of a recovery or a writer that was killed
        with contextlib.suppress(FileNotFoundError):
            leftover.unlink()
    report = verify(p)
    if report.ok:
        return RecoverReport(str(p), report.records, report.file_bytes, 0, 0, None)
    buf = p.read_bytes()
    with open(p, "rb") as f:
        read_header(f, str(p))
        start = f.tell()
    out = bytearray(buf[:start])
    kept = salvaged = 0
    pos: int | None = start
    damaged_once = False
    while pos is not None and pos < len(buf):
        bad_at = None
        for off, rec, _why in _scan(buf, pos):
            if rec is None:
                bad_at = off
                break
            end = off + REC_HDR_LEN + struct.unpack_from("<I", buf, off + 2)[0]
            out += buf[off:end]
            kept += 1
            if damaged_once:
                salvaged += 1
        if bad_at is None:
            break
        damaged_once = True
        pos = _find_next_record(buf, bad_at)
    backup_path = str(p) + ".damaged" if backup else None
    written: list[Path] = []
    try:
        if backup_path is not None:
            written.append(backup_tmp)
            _write_durably(backup_tmp, buf)
        if report.torn_tail:
            # only a torn tail: what stays is a prefix of the file, cut in place (atomic, needs no space)
            with open(p, "r+b") as f:
                f.truncate(len(out))
                os.fsync(f.fileno())
        else:
            written.append(tmp)
            _write_durably(tmp, bytes(out))
            os.replace(tmp, p)  # atomic: a kill during recovery leaves either the old or the repaired file
        if backup_path is not None:
            os.replace(backup_tmp, backup_path)
    except OSError as exc:
        for w in written:
            with contextlib.suppress(OSError):
                w.unlink()
        need = (len(buf) if backup else 0) + (0 if report.torn_tail else len(out))
        hint = "" if not backup else "; or pass --no-backup (a torn tail is then cut in place, needing none)"
        raise LogWriteError(
            f"cannot recover {p}: {exc.strerror or exc}; nothing was changed (it needs {need} bytes of free "
            f"space{hint})"
        ) from exc
    return RecoverReport(str(p), kept, len(out), len(buf) - len(out), salvaged, backup_path)


def _write_durably(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
