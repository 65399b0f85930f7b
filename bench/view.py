"""The live view (rerun-sdk 0.41): magnets on the circle, CoG point and trail, coil currents, gates, tilt,
scenario state. Every session saves an ``.rrd`` next to its log; ``--view`` also spawns the viewer.

The view never slows acquisition: the session hands updates to :meth:`LiveView.submit_message`, which
rate-limits per stream and puts them in a bounded queue without blocking; when the queue is full the
update is dropped and counted (``dropped``). Log records are written before the view is ever involved.
The view thread renders in batches every :data:`BATCH_PERIOD_S` (time series as rerun columns).
"""

from __future__ import annotations

import math
import os
import queue
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
from emass.bench.mechanism import RADIUS_M, cog_m, magnet_xy_m

QUEUE_SIZE = 4096
# Per-stream maximal view rates (Hz): a human cannot follow more, and it bounds the view thread's CPU
MAX_RATE_HZ = {"TiltSample": 100.0, "MagnetState": 50.0, "CoilState": 20.0, "DeviceHeartbeat": 2.0}
# updates are rendered in batches: one rerun call per series per batch (a rerun call costs 25-300 us of CPU;
# a BarChart ~0.3 ms, a labelled Points2D ~0.1 ms on this machine), the mechanism picture once per batch
BATCH_PERIOD_S = 0.2
TRAIL_POINTS = 500
_STATE_COLORS = [(230, 60, 60), (60, 60, 230), (20, 180, 20)]
_STATE_LABELS = ["magnet 1", "magnet 2", "CoG ×20"]


def _quiet_rerun_env() -> None:
    # no analytics pings from a lab machine or CI unless the user opted in explicitly
    os.environ.setdefault("RERUN_ANALYTICS", "0")


class LiveView:
    """A rerun recording fed from a bounded queue by one background thread."""

    def __init__(
        self,
        rrd_path: str | Path | None,
        *,
        spawn: bool = False,
        recording_id: str | None = None,
        app_id: str = "emass_bench",
    ) -> None:
        _quiet_rerun_env()
        import rerun as rr

        self._rr = rr
        self.rrd_path = Path(rrd_path) if rrd_path else None
        self.rec = rr.RecordingStream(app_id, recording_id=recording_id)
        sinks: list[Any] = []
        if spawn:
            self.rec.spawn(connect=False)
            sinks.append(rr.GrpcSink())
        if self.rrd_path is not None:
            self.rrd_path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(self.rrd_path)))
        if sinks:
            self.rec.set_sinks(*sinks)
        self._q: queue.Queue[tuple[str, float, Any]] = queue.Queue(QUEUE_SIZE)
        self.dropped = 0
        self.submitted = 0
        self.rendered = 0
        self._next_allowed: dict[str, float] = {}
        self._trail: deque[tuple[float, float]] = deque(maxlen=TRAIL_POINTS)
        self._closed = False
        self._thread = threading.Thread(target=self._loop, name="emass-view", daemon=True)
        self._static_done = False
        self._thread.start()

    # -- producer side (the session's I/O thread): must never block
    def submit_message(self, t_s: float, msg: Any) -> None:
        kind = type(msg).__name__
        rate = MAX_RATE_HZ.get(kind)
        if rate is not None:
            nxt = self._next_allowed.get(kind, -1.0)
            if t_s < nxt:
                return  # decimated, not dropped: the log has every sample
            self._next_allowed[kind] = t_s + 1.0 / rate
        self.submit(kind, t_s, msg)

    def submit(self, kind: str, t_s: float, payload: Any) -> None:
        if self._closed:
            return
        try:
            self._q.put_nowait((kind, t_s, payload))
            self.submitted += 1
        except queue.Full:
            self.dropped += 1

    # -- consumer side: wakes every BATCH_PERIOD_S, drains the queue, sends series as columns
    def _loop(self) -> None:
        while True:
            items: list[tuple[str, float, Any]] = []
            try:
                items.append(self._q.get(timeout=BATCH_PERIOD_S))
                while len(items) < QUEUE_SIZE:
                    items.append(self._q.get_nowait())
            except queue.Empty:
                pass
            closing = any(k == "__close__" for k, _, _ in items)
            if items:
                try:
                    self._render_batch([it for it in items if it[0] != "__close__"])
                except Exception:  # noqa: BLE001 - a view problem must never reach acquisition
                    self.dropped += len(items)
            if closing:
                return
            time.sleep(BATCH_PERIOD_S)  # let updates accumulate: one column per series and batch

    def _render_batch(self, items: list[tuple[str, float, Any]]) -> None:
        rr = self._rr
        rec = self.rec
        if not self._static_done:
            self._static()
        series: dict[str, tuple[list[float], list[float]]] = {}

        def add(path: str, t: float, v: float) -> None:
            ts, vs = series.setdefault(path, ([], []))
            ts.append(t)
            vs.append(v)

        last: dict[str, tuple[float, Any]] = {}
        for kind, t_s, m in items:
            self.rendered += 1
            if kind == "TiltSample":
                add("tilt/roll_deg", t_s, m.roll_cdeg / 100.0)
                add("tilt/pitch_deg", t_s, m.pitch_cdeg / 100.0)
            elif kind == "MagnetState":
                a1, a2 = m.angle1_cdeg / 100.0, m.angle2_cdeg / 100.0
                x, y = cog_m(a1, a2)
                add("magnets/angle1_deg", t_s, a1)
                add("magnets/angle2_deg", t_s, a2)
                add("cog/x_mm", t_s, x * 1000)
                add("cog/y_mm", t_s, y * 1000)
                self._trail.append((x * 20, y * 20))
                last[kind] = (t_s, (a1, a2, x, y))
            elif kind == "GateEvent":
                add(f"gates/{int(m.gate)}", t_s, 1.0 if m.blocked else 0.0)
            elif kind == "CoilState":
                last[kind] = (t_s, m)
            elif kind == "ScenarioStatus":
                add("scenario/progress_pct", t_s, float(m.progress_pct))
                rec.set_time("t", duration=t_s)
                state = getattr(m.state, "name", str(m.state))
                result = getattr(m.result, "name", str(m.result))
                rec.log("scenario/state", rr.TextLog(f"scenario {int(m.scenario)} {state} {result}"))
            elif kind == "Fault":
                rec.set_time("t", duration=t_s)
                rec.log(
                    "events",
                    rr.TextLog(
                        f"FAULT {getattr(m.code, 'name', m.code)} detail {int(m.detail)}",
                        level=rr.TextLogLevel.ERROR,
                    ),
                )
            elif kind in ("event", "run", "run_end"):
                rec.set_time("t", duration=t_s)
                rec.log("events", rr.TextLog(f"{kind}: {m}", level=rr.TextLogLevel.INFO))
        for path, (ts, vs) in series.items():
            # numpy arrays: rerun converts them three times faster than lists
            rec.send_columns(
                path,
                indexes=[rr.TimeColumn("t", duration=np.asarray(ts))],
                columns=rr.Scalars.columns(scalars=np.asarray(vs)),
            )
        if "MagnetState" in last:
            # the picture of the mechanism: its latest state per batch (the plots have every sample)
            t_s, (a1, a2, x, y) = last["MagnetState"]
            rec.set_time("t", duration=t_s)
            rec.log(
                "mechanism/state",
                rr.Points2D(
                    [magnet_xy_m(a1), magnet_xy_m(a2), (x * 20, y * 20)],
                    radii=[0.008, 0.008, 0.006],
                    colors=_STATE_COLORS,
                    labels=_STATE_LABELS,
                ),
            )
            rec.log("mechanism/cog_trail", rr.LineStrips2D([list(self._trail)], colors=[(20, 180, 20)]))
        if "CoilState" in last:
            t_s, m = last["CoilState"]
            currents = [0.0] * 32
            vals = list(m.current_ma)
            j = 0
            for i in range(32):
                if int(m.energised) >> i & 1 and j < len(vals):
                    currents[i] = vals[j] / 1000.0
                    j += 1
            rec.set_time("t", duration=t_s)
            rec.log("coils/current_a", rr.BarChart(currents))

    def _static(self) -> None:
        rr = self._rr
        circle = [
            (RADIUS_M * math.sin(math.radians(a)), RADIUS_M * math.cos(math.radians(a)))
            for a in range(0, 361, 3)
        ]
        self.rec.log("mechanism/tube", rr.LineStrips2D([circle], colors=[(120, 120, 120)]), static=True)
        coils = [magnet_xy_m(i * 11.25) for i in range(32)]
        self.rec.log(
            "mechanism/coils",
            rr.Points2D(coils, radii=0.004, colors=[(90, 90, 160)], labels=[str(i) for i in range(32)]),
            static=True,
        )
        motors = [magnet_xy_m(a, RADIUS_M * 1.25) for a in (0, 90, 180, 270)]
        self.rec.log(
            "mechanism/motors",
            rr.Points2D(motors, radii=0.01, colors=[(200, 200, 200)], labels=["I", "II", "III", "IV"]),
            static=True,
        )
        for path, name, color in (
            ("tilt/roll_deg", "roll", (220, 80, 80)),
            ("tilt/pitch_deg", "pitch", (80, 160, 220)),
            ("cog/x_mm", "x_c", (20, 180, 20)),
            ("cog/y_mm", "y_c", (20, 120, 60)),
            ("magnets/angle1_deg", "magnet 1", (230, 60, 60)),
            ("magnets/angle2_deg", "magnet 2", (60, 60, 230)),
        ):
            self.rec.log(path, rr.SeriesLines(names=[name], colors=[color]), static=True)
        self._static_done = True

    def close(self) -> None:
        """Render what is queued, then flush and close the recording (the .rrd is complete after this)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._q.put(("__close__", 0.0, None), timeout=5.0)
        except queue.Full:
            pass
        self._thread.join(timeout=10.0)
        try:
            self.rec.flush()
        finally:
            self.rec.disconnect()
