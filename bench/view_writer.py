"""The live view's writer process: the rerun recording (an ``.rrd`` file and/or a spawned viewer).

Started by :mod:`emass.bench.view` as ``python -m emass.bench.view_writer``; reads pickles from stdin: one
:class:`~emass.bench.view.ViewConfig`, then :class:`~emass.bench.view.RenderBatch` objects until end of
input, then flushes and closes the recording and exits 0. It imports rerun before it reads anything, so a
writer started early (:func:`~emass.bench.view.prestart_writer`) is ready when the session's first updates
come; one that gets no configuration exits without writing. Ctrl-C in the terminal reaches the whole process
group: the writer ignores it and finishes the file when the session closes its end of the pipe.

pandas is kept out of this process (:class:`_NoPandas`): pyarrow imports it on its first conversion only to
ask whether the data are pandas objects, which here they never are (a quarter of a second of CPU on this
machine); the test of the view compares the file with one written with pandas importable.
"""

from __future__ import annotations

import math
import os
import pickle
import signal
import sys
from typing import Any

_STATE_COLORS = [(230, 60, 60), (60, 60, 230), (20, 180, 20)]
_STATE_LABELS = ["magnet 1", "magnet 2", "CoG ×20"]
_SERIES_STYLE = (
    ("tilt/roll_deg", "roll", (220, 80, 80)),
    ("tilt/pitch_deg", "pitch", (80, 160, 220)),
    ("cog/x_mm", "x_c", (20, 180, 20)),
    ("cog/y_mm", "y_c", (20, 120, 60)),
    ("magnets/angle1_deg", "magnet 1", (230, 60, 60)),
    ("magnets/angle2_deg", "magnet 2", (60, 60, 230)),
)


class _NoPandas:
    """An import hook that makes ``import pandas`` fail in this process (see the module docstring)."""

    def find_spec(self, name: str, path: Any = None, target: Any = None) -> None:
        if name == "pandas" or name.startswith("pandas."):
            raise ModuleNotFoundError(f"No module named {name!r} (not used by the view writer)", name=name)
        return None


def _warm_up(rr: Any) -> None:
    """Build each kind of record once, without logging it: the SDK's first conversions load more code,
    which a prestarted writer then does while it waits for its configuration."""
    import numpy as np

    rr.LineStrips2D([[(0.0, 0.0), (1.0, 1.0)]], colors=[(1, 2, 3)])
    rr.Points2D([(0.0, 0.0)], radii=[0.1], colors=[(1, 2, 3)], labels=["x"])
    rr.SeriesLines(names=["x"], colors=[(1, 2, 3)])
    rr.TextLog("x", level=rr.TextLogLevel.INFO)
    rr.BarChart([0.0, 1.0])
    rr.TimeColumn("t", duration=np.zeros(2))
    rr.Scalars.columns(scalars=np.zeros(2))


class Renderer:
    """One rerun recording; :meth:`render` logs a batch the way the in-process view did."""

    def __init__(self, rr: Any, config: Any) -> None:
        self._rr = rr
        self.rec = rr.RecordingStream(config.app_id, recording_id=config.recording_id)
        sinks: list[Any] = []
        if config.spawn:
            self.rec.spawn(connect=False)
            sinks.append(rr.GrpcSink())
        if config.rrd_path is not None:
            sinks.append(rr.FileSink(str(config.rrd_path)))
        if sinks:
            self.rec.set_sinks(*sinks)
        self._static_done = False

    def render(self, b: Any) -> None:
        import numpy as np

        rr, rec = self._rr, self.rec
        if not self._static_done:
            self._static()
        for t_s, path, text, level in b.texts:
            rec.set_time("t", duration=t_s)
            if level is None:
                rec.log(path, rr.TextLog(text))
            else:
                rec.log(path, rr.TextLog(text, level=getattr(rr.TextLogLevel, level)))
        for path, (ts, vs) in b.series.items():
            # numpy arrays: rerun converts them three times faster than lists
            rec.send_columns(
                path,
                indexes=[rr.TimeColumn("t", duration=np.asarray(ts))],
                columns=rr.Scalars.columns(scalars=np.asarray(vs)),
            )
        if b.mechanism is not None:
            from emass.bench.mechanism import magnet_xy_m

            t_s, a1, a2, x, y, trail = b.mechanism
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
            rec.log("mechanism/cog_trail", rr.LineStrips2D([trail], colors=[(20, 180, 20)]))
        if b.coils is not None:
            t_s, currents = b.coils
            rec.set_time("t", duration=t_s)
            rec.log("coils/current_a", rr.BarChart(currents))

    def _static(self) -> None:
        from emass.bench.mechanism import RADIUS_M, magnet_xy_m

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
        for path, name, color in _SERIES_STYLE:
            self.rec.log(path, rr.SeriesLines(names=[name], colors=[color]), static=True)
        self._static_done = True

    def close(self) -> None:
        """Flush and close the recording: the .rrd is complete after this."""
        try:
            self.rec.flush()
        finally:
            self.rec.disconnect()


def main() -> int:
    """Read the configuration and the batches from stdin until its end; 0 if the recording was closed."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    os.environ.setdefault("RERUN_ANALYTICS", "0")
    sys.meta_path.insert(0, _NoPandas())
    import rerun as rr  # first: this is what a prestarted writer does while the session starts

    _warm_up(rr)

    inp = sys.stdin.buffer
    try:
        config = pickle.load(inp)
    except EOFError:
        return 0  # prestarted and not used
    renderer = Renderer(rr, config)
    failed = 0
    try:
        while True:
            try:
                batch = pickle.load(inp)
            except EOFError:
                break
            try:
                renderer.render(batch)
            except Exception as exc:  # noqa: BLE001 - one bad batch must not lose the rest of the file
                failed += 1
                if failed == 1:
                    print(f"emass view writer: a batch was not rendered: {exc!r}", file=sys.stderr)
    finally:
        renderer.close()
    return 1 if failed else 0


if __name__ == "__main__":
    status = main()
    sys.stderr.flush()
    # the recording is flushed and closed: skip the interpreter's finalisation of rerun, pyarrow and numpy
    # (a third of a second here, which the session would wait for)
    os._exit(status)
