"""The run log: round trip, torn tails at every offset, damage in the middle, versions, kill -9."""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import pytest
from emass.bench import log as L
from emass.bench.errors import LogFormatError


def _write_sample(path: Path, n: int = 50) -> list[bytes]:
    payloads = [bytes([i % 251]) * (i % 17 + 1) + i.to_bytes(4, "little") for i in range(n)]
    with L.LogWriter(path) as w:
        for i, p in enumerate(payloads):
            w.write(L.RecordKind.RX_FRAME if i % 2 else L.RecordKind.TX_FRAME, i * 1000, 10**18 + i,
                    None if i % 5 == 0 else i * 7, p, L.RecordFlag.RETRANSMIT if i % 7 == 0 else 0)
        w.event("note", 123, text="hello", value=1.5)
    return payloads


def test_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "a.emlog"
    payloads = _write_sample(path)
    recs = list(L.LogReader(path, strict=True))
    assert len(recs) == len(payloads) + 1
    for i, (r, p) in enumerate(zip(recs, payloads, strict=False)):
        assert r.data == p
        assert r.host_mono_ns == i * 1000 and r.wall_ns == 10**18 + i
        assert r.device_us == (None if i % 5 == 0 else i * 7)
        assert bool(r.flags & L.RecordFlag.RETRANSMIT) == (i % 7 == 0)
    ev = recs[-1].event()
    assert ev == {"event": "note", "text": "hello", "value": 1.5}
    rep = L.verify(path)
    assert rep.ok and rep.records == len(payloads) + 1 and rep.good_bytes == rep.file_bytes


def test_torn_tail_at_every_offset(tmp_path: Path) -> None:
    path = tmp_path / "a.emlog"
    _write_sample(path, 5)
    full = path.read_bytes()
    reps = L.verify(path)
    n_good = reps.records
    last_start = list(L.LogReader(path))[-1].offset
    for cut in range(last_start + 1, len(full)):
        p = tmp_path / f"cut{cut}.emlog"
        p.write_bytes(full[:cut])
        rep = L.verify(p)
        assert not rep.ok and rep.torn_tail, cut
        assert rep.records == n_good - 1 and rep.good_bytes == last_start
        assert len(list(L.LogReader(p))) == n_good - 1  # reading stops cleanly before the torn record
        with pytest.raises(LogFormatError):
            list(L.LogReader(p, strict=True))
        rr = L.recover(p)
        assert rr.kept_records == n_good - 1 and rr.removed_bytes == cut - last_start
        assert L.verify(p).ok
        assert Path(rr.backup_path or "").read_bytes() == full[:cut]


def test_damage_in_the_middle_is_salvaged(tmp_path: Path) -> None:
    path = tmp_path / "a.emlog"
    payloads = _write_sample(path, 20)
    recs = list(L.LogReader(path))
    buf = bytearray(path.read_bytes())
    buf[recs[5].offset + L.REC_HDR_LEN + 30] ^= 0x40  # flip a bit in record 5's data
    path.write_bytes(bytes(buf))
    rep = L.verify(path)
    assert not rep.ok and rep.bad_offset == recs[5].offset and rep.resumable_offset == recs[6].offset
    assert "CRC" in (rep.problem or "")
    assert len(list(L.LogReader(path, resync=True))) == len(recs) - 1
    rr = L.recover(path)
    assert rr.kept_records == len(recs) - 1 and rr.salvaged_records == len(recs) - 6
    after = [r.data for r in L.LogReader(path, strict=True)]
    assert after[:5] == payloads[:5] and after[5:-1] == payloads[6:]


def test_append_refuses_a_damaged_log(tmp_path: Path) -> None:
    path = tmp_path / "a.emlog"
    _write_sample(path, 3)
    with open(path, "ab") as f:
        f.write(b"EM\x05")
    with pytest.raises(LogFormatError, match="log recover"):
        L.LogWriter(path)


def test_a_future_minor_with_a_longer_fixed_part_is_read(tmp_path: Path) -> None:
    """A later version may append fields to the fixed part: this reader still finds the data."""
    path = tmp_path / "future.emlog"
    extra = b"\x11\x22\x33\x44"
    fixed = struct.pack("<BBBBqqq", L.RecordKind.RX_FRAME, L.FIXED_LEN_V1 + len(extra), 0, 0, 5, 6, 7) + extra
    body = fixed + b"payload"
    blen = struct.pack("<I", len(body))
    rec = struct.pack("<HII", L.SYNC, len(body), zlib.crc32(body, zlib.crc32(blen))) + body
    path.write_bytes(L.encode_header() + rec)
    (r,) = list(L.LogReader(path, strict=True))
    assert r.data == b"payload" and r.host_mono_ns == 5 and r.device_us == 7


def test_newer_format_and_foreign_files_are_refused_clearly(tmp_path: Path) -> None:
    newer = tmp_path / "newer.emlog"
    newer.write_bytes(L.encode_header(L.FORMAT_VERSION + 1))
    with pytest.raises(LogFormatError, match="newer than this emass"):
        L.LogReader(newer)
    foreign = tmp_path / "foreign.emlog"
    foreign.write_bytes(b"PK\x03\x04 not a log at all")
    with pytest.raises(LogFormatError, match="not an E-MASS log"):
        L.verify(foreign)
    with pytest.raises(LogFormatError, match="no such log"):
        L.LogReader(tmp_path / "missing.emlog")


def test_fsync_happens_while_data_flows(tmp_path: Path) -> None:
    path = tmp_path / "a.emlog"
    with L.LogWriter(path, fsync_interval_s=0.005) as w:
        for i in range(20):
            w.write(L.RecordKind.RX_FRAME, i, i, i, b"x", 0, time.perf_counter())
            time.sleep(0.01)
        syncs_while_running = w.stats.syncs
    assert syncs_while_running >= 5  # not only at close
    assert len(w.stats.latencies_s) == 20


_WRITER = r"""
import sys, time
from emass.bench import log as L
w = L.LogWriter(sys.argv[1])
i = 0
print("ready", flush=True)
while True:
    w.write_batch([(L.RecordKind.RX_FRAME, i, time.time_ns(), i, i.to_bytes(4, "little") * 8, 0),
                   (L.RecordKind.RX_FRAME, i + 1, time.time_ns(), i + 1,
                    (i + 1).to_bytes(4, "little") * 8, 0)])
    i += 2
"""


@pytest.mark.parametrize("delay_s", [0.05, 0.13, 0.31])
def test_kill_9_leaves_a_readable_log(tmp_path: Path, delay_s: float) -> None:
    """A real writer process killed with SIGKILL at an arbitrary moment: nothing but the tail is lost."""
    path = tmp_path / "killed.emlog"
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(path)], stdout=subprocess.PIPE)
    assert proc.stdout is not None and proc.stdout.readline().strip() == b"ready"
    time.sleep(delay_s)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    rep = L.verify(path)
    assert rep.ok or rep.torn_tail, rep.problem
    L.recover(path)
    recs = list(L.LogReader(path, strict=True))
    assert len(recs) > 10
    # every record that survived is intact and in order: nothing in the middle went missing
    for i, r in enumerate(recs):
        assert r.data == i.to_bytes(4, "little") * 8
