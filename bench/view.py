"""The live view (rerun-sdk 0.41): magnets on the circle, CoG point and trail, coil currents, gates, tilt,
scenario state. Every session saves an ``.rrd`` next to its log; ``--view`` also spawns the viewer.

The view never slows acquisition: the session hands updates to :meth:`LiveView.submit_message`, which
rate-limits per stream and puts them in a bounded queue without blocking; when the queue is full the
update is dropped and counted (``dropped``). Log records are written before the view is ever involved.

The rerun SDK itself runs in a writer process (:mod:`emass.bench.view_writer`), not in the session's: its
import and first use cost about half a second of CPU, which there runs on another core while the session
handshakes and runs, and never competes with acquisition for the interpreter. The view thread here digests
the queue every :data:`BATCH_PERIOD_S` into a :class:`RenderBatch` of plain numbers (time series as columns,
the latest mechanism picture and coil currents) and pipes it to the writer. :func:`prestart_writer` starts
the writer before the session exists (the command line does it first), so that its import overlaps the
device's start. :meth:`LiveView.close` waits for the writer to exit: the ``.rrd`` is complete when it
returns (and so when ``emass run`` returns).
"""

from __future__ import annotations

import os
import pickle
import queue
import subprocess
import sys
import threading
from collections import deque
from pathlib import Path
from typing import IO, Any

from emass.bench.mechanism import COIL_COUNT, COIL_PITCH_DEG, MOTOR_ANGLES_DEG, RADIUS_M, cog_m, magnet_xy_m
from emass.bench.view_writer import RenderBatch, Scene, ViewConfig

__all__ = ["LiveView", "RenderBatch", "Scene", "ViewConfig", "prestart_writer", "scene"]

QUEUE_SIZE = 4096
# Per-stream maximal view rates (Hz): a human cannot follow more, and it bounds the view thread's CPU
MAX_RATE_HZ = {"TiltSample": 100.0, "MagnetState": 50.0, "CoilState": 20.0, "DeviceHeartbeat": 2.0}
# updates are rendered in batches: one rerun call per series per batch (a rerun call costs 25-300 us of CPU;
# a BarChart ~0.3 ms, a labelled Points2D ~0.1 ms on this machine), the mechanism picture once per batch
BATCH_PERIOD_S = 0.2
TRAIL_POINTS = 500
WRITER_MODULE = "emass.bench.view_writer"
WRITER_EXIT_TIMEOUT_S = 60.0  # the writer renders what is queued and flushes the .rrd before it exits


def scene() -> Scene:
    """The mechanism's fixed picture: the tube, the coils' centres and the motors (outside the tube)."""
    tube = [magnet_xy_m(a) for a in range(0, 361, 3)]
    coils = [magnet_xy_m(i * COIL_PITCH_DEG) for i in range(COIL_COUNT)]
    motors = [magnet_xy_m(a, RADIUS_M * 1.25) for a in MOTOR_ANGLES_DEG.values()]
    return Scene(tube, coils, motors)


def _writer_env() -> dict[str, str]:
    env = dict(os.environ)
    # no analytics pings from a lab machine or CI unless the user opted in explicitly
    env.setdefault("RERUN_ANALYTICS", "0")
    return env


class _Writer:
    """The writer process and the pipe to it; every failure is counted, never raised to the session."""

    def __init__(self) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", WRITER_MODULE],
            stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL,  # it writes nothing there: a caller reading our stdout is not kept
            env=_writer_env(),
            close_fds=True,
        )
        self.broken = False

    def send(self, obj: Any) -> bool:
        """Pickle ``obj`` down the pipe; False (and broken from then on) if the writer is gone."""
        if self.broken:
            return False
        stdin: IO[bytes] | None = self.proc.stdin
        try:
            assert stdin is not None
            stdin.write(pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL))
            stdin.flush()
            return True
        except (OSError, ValueError):
            self.broken = True
            return False

    def finish(self, timeout_s: float = WRITER_EXIT_TIMEOUT_S) -> int | None:
        """End of input; wait for the writer to flush and exit. Its exit status, None if it was killed."""
        try:
            if self.proc.stdin is not None:
                self.proc.stdin.close()
        except OSError:
            self.broken = True
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            return None


_prestarted: _Writer | None = None
_prestart_lock = threading.Lock()


def prestart_writer() -> None:
    """Start a writer process now, for the next :class:`LiveView` to use: its import of rerun then overlaps
    whatever comes before the view (opening the link, the device's start). Unused, it exits with this
    process and writes nothing."""
    global _prestarted
    with _prestart_lock:
        if _prestarted is None or _prestarted.proc.poll() is not None:
            try:
                _prestarted = _Writer()
            except OSError:
                _prestarted = None


class _NoWriter:
    """Stands for a writer process that could not be started: every batch is dropped (and counted)."""

    broken = True

    def send(self, obj: Any) -> bool:
        return False

    def finish(self, timeout_s: float = 0.0) -> int | None:
        return None


def _take_writer() -> _Writer | _NoWriter:
    global _prestarted
    with _prestart_lock:
        writer, _prestarted = _prestarted, None
    if writer is not None and writer.proc.poll() is None:
        return writer
    try:
        return _Writer()
    except OSError as exc:
        print(f"emass: warning: the live view's writer cannot start ({exc}); no .rrd", file=sys.stderr)
        return _NoWriter()


class LiveView:
    """A rerun recording fed from a bounded queue by one background thread through a writer process."""

    def __init__(
        self,
        rrd_path: str | Path | None,
        *,
        spawn: bool = False,
        recording_id: str | None = None,
        app_id: str = "emass_bench",
    ) -> None:
        self.rrd_path = Path(rrd_path) if rrd_path else None
        if self.rrd_path is not None:
            self.rrd_path.parent.mkdir(parents=True, exist_ok=True)
        self._writer = _take_writer()
        path = str(self.rrd_path) if self.rrd_path else None
        self._writer.send(ViewConfig(path, spawn, recording_id, app_id, scene()))
        self._q: queue.Queue[tuple[str, float, Any]] = queue.Queue(QUEUE_SIZE)
        self.dropped = 0
        self.submitted = 0
        self.rendered = 0
        self.writer_status: int | None = None  # the writer's exit status after close (0: .rrd complete)
        self._next_allowed: dict[str, float] = {}
        self._trail: deque[tuple[float, float]] = deque(maxlen=TRAIL_POINTS)
        self._closed = False
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="emass-view", daemon=True)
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

    # -- consumer side: wakes every BATCH_PERIOD_S (at once on close), drains the queue, pipes a batch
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
            items = [it for it in items if it[0] != "__close__"]
            if items:
                try:
                    batch = self._digest(items)
                except Exception:  # noqa: BLE001 - a view problem must never reach acquisition
                    self.dropped += len(items)
                else:
                    if not self._writer.send(batch):
                        self.dropped += len(items)
            if closing:
                return
            self._closing.wait(BATCH_PERIOD_S)  # let updates accumulate: one column per series and batch

    def _digest(self, items: list[tuple[str, float, Any]]) -> RenderBatch:
        """The batch's updates as plain numbers (what used to be rendered here, without rerun)."""
        b = RenderBatch()

        def add(path: str, t: float, v: float) -> None:
            ts, vs = b.series.setdefault(path, ([], []))
            ts.append(t)
            vs.append(v)

        last_magnets: tuple[float, list[tuple[float, float]]] | None = None
        last_coils: tuple[float, Any] | None = None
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
                last_magnets = (t_s, [magnet_xy_m(a1), magnet_xy_m(a2), (x * 20, y * 20)])
            elif kind == "GateEvent":
                add(f"gates/{int(m.gate)}", t_s, 1.0 if m.blocked else 0.0)
            elif kind == "CoilState":
                last_coils = (t_s, m)
            elif kind == "ScenarioStatus":
                add("scenario/progress_pct", t_s, float(m.progress_pct))
                state = getattr(m.state, "name", str(m.state))
                result = getattr(m.result, "name", str(m.result))
                b.texts.append((t_s, "scenario/state", f"scenario {int(m.scenario)} {state} {result}", None))
            elif kind == "Fault":
                text = f"FAULT {getattr(m.code, 'name', m.code)} detail {int(m.detail)}"
                b.texts.append((t_s, "events", text, "ERROR"))
            elif kind in ("event", "run", "run_end"):
                b.texts.append((t_s, "events", f"{kind}: {m}", "INFO"))
        if last_magnets is not None:
            # the picture of the mechanism: its latest state per batch (the plots have every sample)
            b.mechanism = (*last_magnets, list(self._trail))
        if last_coils is not None:
            t_s, m = last_coils
            currents = [0.0] * 32
            vals = list(m.current_ma)
            j = 0
            for i in range(32):
                if int(m.energised) >> i & 1 and j < len(vals):
                    currents[i] = vals[j] / 1000.0
                    j += 1
            b.coils = (t_s, currents)
        return b

    def close(self) -> None:
        """Send what is queued, wait for the writer to flush and exit: the .rrd is complete after this."""
        if self._closed:
            return
        self._closed = True
        try:
            self._q.put(("__close__", 0.0, None), timeout=5.0)
        except queue.Full:
            pass
        self._closing.set()
        self._thread.join(timeout=10.0)
        self.writer_status = self._writer.finish()
        if self.writer_status != 0:
            print(
                f"emass: warning: the live view's writer failed (exit status {self.writer_status}); "
                f"{self.rrd_path or 'the recording'} may be incomplete",
                file=sys.stderr,
            )
