"""The shared example logs (tests/data/logs/, python-can style): every later emass must read them as written.

MANIFEST.json was written by the emass version that made each file (make_example_logs.py); a reader change
that loses or misreads anything in an older file fails here.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from emass.bench.log import LogReader, RecordKind, verify
from emass.bench.player import LogPlayer
from emass.bench.tables import read_tables
from emass.protocol.frames import Decoder

LOGS = Path(__file__).resolve().parents[1] / "data" / "logs"
MANIFEST = json.loads((LOGS / "MANIFEST.json").read_text())


@pytest.mark.parametrize("name", sorted(MANIFEST))
def test_example_log_reads_as_recorded(name: str) -> None:
    want = MANIFEST[name]
    path = LOGS / name
    rep = verify(path)
    assert rep.ok and rep.format_version == want["format_version"]
    assert rep.records == want["records"] and rep.kinds == want["kinds"]
    tables = read_tables(path)
    assert {k: len(v) for k, v in tables.items()} == want["table_rows"]
    runs = [
        {
            "status": r["status"],
            "result": r["result"],
            "final_angle1_deg": r["final_angle1_deg"],
            "final_angle2_deg": r["final_angle2_deg"],
        }
        for _, r in tables["scenario_results"].iterrows()
    ]
    assert runs == want["runs"]


@pytest.mark.parametrize("name", sorted(MANIFEST))
def test_writer_and_reader_round_trip_the_example(name: str, tmp_path: Path) -> None:
    """Re-writing every record of an example with the current writer gives a log that reads back the same."""
    from emass.bench.log import LogWriter

    src = list(LogReader(LOGS / name, strict=True))
    copy = tmp_path / name
    with LogWriter(copy) as w:
        for r in src:
            w.write(r.kind, r.host_mono_ns, r.wall_ns, r.device_us, r.data, r.flags)
    back = list(LogReader(copy, strict=True))
    assert [(r.kind, r.host_mono_ns, r.wall_ns, r.device_us, r.data, r.flags) for r in back] == [
        (r.kind, r.host_mono_ns, r.wall_ns, r.device_us, r.data, r.flags) for r in src
    ]


@pytest.mark.parametrize("name", sorted(MANIFEST))
def test_player_replays_every_received_byte(name: str) -> None:
    path = LOGS / name
    rx = [r for r in LogReader(path) if r.kind in (RecordKind.RX_FRAME, RecordKind.RX_BAD)]
    played = list(LogPlayer(path, speed=0))
    assert [r.data for r in played] == [r.data for r in rx]
    # decoding the replayed byte stream from scratch finds exactly the frames the session logged
    dec = Decoder("to_host")
    frames = dec.feed(b"".join(r.data for r in played))
    assert len(frames) == MANIFEST[name]["kinds"].get("RX_FRAME", 0)
    assert dec.stats.resyncs == MANIFEST[name]["kinds"].get("RX_BAD", 0) - _delimiter_only(rx)


def _delimiter_only(records: list) -> int:
    # RX_BAD records that are only delimiters (a run of 0x00) are not frames the decoder rejects
    return sum(1 for r in records if r.kind == RecordKind.RX_BAD and not r.data.strip(b"\x00"))
