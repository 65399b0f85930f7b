"""Replay of a run log through the live interface (python-can's ``Player`` for the E-MASS log).

:class:`LogPlayer` yields the records of a log (or of one run in it) paced by their recorded host time, at
``speed`` times real time (``speed=0``: as fast as possible). :func:`replay` sends the device's bytes
exactly as they were received to a transport (``--to URL``: a pty or socket another program reads, like a
recorded device), and/or through the live view (rerun) with the same decoding the session uses.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from emass.bench.errors import ConfigError
from emass.bench.log import LogReader, Record, RecordKind
from emass.bench.tables import decode_record


class LogPlayer:
    """Iterate over a log's records in recorded time; ``run_id`` (or a prefix) keeps one run."""

    def __init__(
        self,
        path: str | Path,
        *,
        run_id: str | None = None,
        speed: float = 1.0,
        kinds: tuple[int, ...] = (RecordKind.RX_FRAME, RecordKind.RX_BAD),
        sleep: Callable[[float], None] = time.sleep,
        salvage: bool = False,
    ) -> None:
        if speed < 0:
            raise ConfigError(f"replay speed must be >= 0 (0 = as fast as possible), got {speed}")
        self.path = Path(path)
        self.run_id = run_id
        self.speed = speed
        self.kinds = set(int(k) for k in kinds)
        self._sleep = sleep
        self.salvage = salvage  # skip damaged stretches instead of stopping at them (LogDamaged)

    def records(self) -> Iterator[Record]:
        """The selected records, without pacing."""
        current: str | None = None
        for rec in LogReader(self.path, resync=self.salvage):
            if rec.kind == RecordKind.EVENT:
                ev = rec.event()
                if ev.get("event") == "run_start":
                    current = ev.get("run_id")
                elif ev.get("event") == "run_stop":
                    if self.run_id is not None and (current or "").startswith(self.run_id):
                        current = None
                        if int(RecordKind.EVENT) in self.kinds:
                            yield rec
                        continue
                    current = None
            if self.run_id is not None and not (current or "").startswith(self.run_id):
                continue
            if int(rec.kind) in self.kinds:
                yield rec

    def __iter__(self) -> Iterator[Record]:
        t0_rec: float | None = None
        t0_wall = 0.0
        for rec in self.records():
            t = rec.host_mono_ns / 1e9
            if self.speed > 0:
                if t0_rec is None:
                    t0_rec, t0_wall = t, time.monotonic()
                due = t0_wall + (t - t0_rec) / self.speed
                delay = due - time.monotonic()
                if delay > 0:
                    self._sleep(delay)
            yield rec


@dataclass(slots=True)
class ReplayStats:
    records: int = 0
    frames: int = 0
    bytes_sent: int = 0
    messages: dict[str, int] | None = None

    def as_dict(self) -> dict[str, Any]:
        return {
            "records": self.records,
            "frames": self.frames,
            "bytes_sent": self.bytes_sent,
            "messages": self.messages or {},
        }


def replay(
    path: str | Path,
    *,
    run_id: str | None = None,
    speed: float = 1.0,
    to_url: str | None = None,
    view: Any | None = None,
    on_message: Callable[[float, Any], None] | None = None,
    salvage: bool = False,
) -> ReplayStats:
    """Replay the device→host traffic of a log (see the module docstring); returns what was replayed."""
    transport = None
    if to_url:
        from emass.protocol.transport import open_transport

        transport = open_transport(to_url)
    stats = ReplayStats(messages={})
    assert stats.messages is not None
    try:
        for rec in LogPlayer(path, run_id=run_id, speed=speed, salvage=salvage):
            stats.records += 1
            if transport is not None:
                transport.write(rec.data)
                stats.bytes_sent += len(rec.data)
            if rec.kind != RecordKind.RX_FRAME:
                continue
            fr = decode_record(rec)
            if fr is None or fr.message is None:
                continue
            stats.frames += 1
            name = type(fr.message).__name__
            stats.messages[name] = stats.messages.get(name, 0) + 1
            t = rec.host_mono_ns / 1e9
            if view is not None:
                view.submit_message(t, fr.message)
            if on_message is not None:
                on_message(t, fr.message)
    finally:
        if transport is not None:
            transport.close()
    return stats
