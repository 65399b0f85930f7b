"""The live view's writer process: the rerun recording (an ``.rrd`` file and/or a spawned viewer).

Started by :mod:`emass.bench.view` as ``python -m emass.bench.view_writer``; reads pickles from stdin: one
:class:`~emass.bench.view.ViewConfig`, then :class:`~emass.bench.view.RenderBatch` objects until end of
input, then flushes and closes the recording and exits 0. It imports rerun before it reads anything, so a
writer started early (:func:`~emass.bench.view.prestart_writer`) is ready when the session's first updates
come; one that gets no configuration exits without writing. Ctrl-C in the terminal reaches the whole process
group: the writer ignores it and finishes the file when the session closes its end of the pipe.

Two renderers write the same recording. :class:`ArrowRenderer`, for an ``.rrd`` file alone (every session),
builds the records' Arrow arrays itself and hands them to the SDK's native module (``rerun_bindings``, the
calls the SDK's ``log``, ``set_time`` and ``send_columns`` make): the ``rerun`` package's import, 0.4-0.5 s
of CPU on this machine, is then not needed (``pyarrow`` and the native module take about 0.05 s). The
array types and component descriptors are those of rerun-sdk 0.41 (pinned in pyproject.toml); the test of
the view compares the file with the one :class:`Renderer` (the public SDK) writes, schema and data. With
``--view`` the SDK itself (:class:`Renderer`) spawns the viewer and records.

pandas is kept out of this process (:class:`_NoPandas`): pyarrow imports it on its first conversion only to
ask whether the data are pandas objects, which here they never are (a quarter of a second of CPU).
"""

from __future__ import annotations

import os
import pickle
import signal
import sys
import uuid
from dataclasses import dataclass, field
from typing import Any


@dataclass(slots=True)
class Scene:
    """The mechanism's fixed picture, computed by the session's process (bench/mechanism.py): the tube's
    circle, the 32 coils and the four motors (m), so that this process needs none of the project's
    modules."""

    tube: list[tuple[float, float]]
    coils: list[tuple[float, float]]
    motors: list[tuple[float, float]]


@dataclass(slots=True)
class ViewConfig:
    """What the writer process records: the .rrd file, a spawned viewer, the recording's identity."""

    rrd_path: str | None
    spawn: bool = False
    recording_id: str | None = None
    app_id: str = "emass_bench"
    scene: Scene | None = None


@dataclass(slots=True)
class RenderBatch:
    """One batch of view updates as plain numbers, in the order the writer logs them: texts, series, then
    the latest mechanism picture and coil currents."""

    texts: list[tuple[float, str, str, str | None]] = field(default_factory=list)  # t, path, text, level
    series: dict[str, tuple[list[float], list[float]]] = field(default_factory=dict)  # path: (times, values)
    # t, the positions of magnet 1, magnet 2 and of the CoG ×20 (m), the CoG trail ×20 (m)
    mechanism: tuple[float, list[tuple[float, float]], list[tuple[float, float]]] | None = None
    coils: tuple[float, list[float]] | None = None  # t, the 32 coil currents (A)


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


_ARCHETYPE = "rerun.archetypes."
_COMPONENT = "rerun.components."


class ArrowRenderer:
    """One recording to an .rrd file through ``rerun_bindings``: :meth:`render` logs a batch as
    :class:`Renderer` does, with the same Arrow types and descriptors."""

    def __init__(self, config: Any) -> None:
        import pyarrow as pa
        import rerun_bindings as rb

        self._pa, self._rb = pa, rb
        recording_id = config.recording_id if config.recording_id is not None else uuid.uuid4().hex
        self._rec = rb.new_recording(
            application_id=config.app_id,
            recording_id=str(recording_id),
            make_default=False,
            make_thread_default=False,
            default_enabled=True,
            send_properties=True,
            batcher_config=None,
        )
        if config.rrd_path is not None:
            rb.set_sinks([rb.FileSink(str(config.rrd_path))], default_blueprint=None, recording=self._rec)
        self._descriptors: dict[tuple[str, str, str], Any] = {}
        self._scene = config.scene
        self._static_done = False
        self._vec2 = pa.list_(pa.field("item", pa.float32(), nullable=False), 2)
        self._strip = pa.list_(pa.field("item", self._vec2, nullable=False))
        self._tensor = _tensor_type(pa)

    # -- the Arrow arrays of the components used by the view
    def _d(self, archetype: str, component: str, component_type: str) -> Any:
        key = (archetype, component, component_type)
        if key not in self._descriptors:
            self._descriptors[key] = self._rb.ComponentDescriptor(
                f"{archetype}:{component}",
                archetype=_ARCHETYPE + archetype,
                component_type=_COMPONENT + component_type,
            )
        return self._descriptors[key]

    def _colors(self, rgbs: list[tuple[int, int, int]]) -> Any:
        packed = [(r << 24) | (g << 16) | (b << 8) | 0xFF for r, g, b in rgbs]
        return self._pa.array(packed, self._pa.uint32())

    def _points(self, xy: list[tuple[float, float]]) -> Any:
        pa = self._pa
        flat = pa.array([float(v) for p in xy for v in p], pa.float32())
        return pa.FixedSizeListArray.from_arrays(flat, type=self._vec2)

    def _log(self, path: str, components: dict[Any, Any], static: bool = False) -> None:
        self._rb.log_arrow_msg(path, components=components, static_=static, recording=self._rec)

    def _set_time(self, t_s: float) -> None:
        self._rb.set_time_duration_nanos("t", round(1e9 * float(t_s)), recording=self._rec)

    def _text_log(self, path: str, text: str, level: str | None) -> None:
        pa = self._pa
        comps = {self._d("TextLog", "text", "Text"): pa.array([text], pa.string())}
        if level is not None:
            comps[self._d("TextLog", "level", "TextLogLevel")] = pa.array([level], pa.string())
        self._log(path, comps)

    def _points2d(self, path: str, xy: list[tuple[float, float]], radii: list[float],
                  colors: list[tuple[int, int, int]], labels: list[str], static: bool = False) -> None:
        pa = self._pa
        self._log(path, {
            self._d("Points2D", "positions", "Position2D"): self._points(xy),
            self._d("Points2D", "radii", "Radius"): pa.array(radii, pa.float32()),
            self._d("Points2D", "colors", "Color"): self._colors(colors),
            self._d("Points2D", "labels", "Text"): pa.array(labels, pa.string()),
        }, static)  # fmt: skip

    def _strips2d(self, path: str, strip: list[tuple[float, float]], color: tuple[int, int, int],
                  static: bool = False) -> None:
        pa = self._pa
        strips = pa.ListArray.from_arrays(pa.array([0, len(strip)], pa.int32()), self._points(strip),
                                          type=self._strip)  # fmt: skip
        self._log(path, {
            self._d("LineStrips2D", "strips", "LineStrip2D"): strips,
            self._d("LineStrips2D", "colors", "Color"): self._colors([color]),
        }, static)  # fmt: skip

    def _bar_chart(self, path: str, values: list[float]) -> None:
        pa = self._pa
        union = self._tensor.field("buffer").type
        children = [pa.nulls(0, type=f.type) for f in list(union)]
        children[11] = pa.ListArray.from_arrays(  # F64, as the SDK stores a list of Python floats
            pa.array([0, len(values)], pa.int32()), pa.array(values, pa.float64()), type=union.field(11).type
        )
        ids, offsets = pa.array([11], pa.int8()), pa.array([0], pa.int32())
        buffer = pa.Array.from_buffers(type=union, length=1, children=children,
                                       buffers=[None, ids.buffers()[1], offsets.buffers()[1]])  # fmt: skip
        shape = pa.ListArray.from_arrays(pa.array([0, 1], pa.int32()), pa.array([len(values)], pa.uint64()),
                                         type=self._tensor.field("shape").type)  # fmt: skip
        names = pa.nulls(1, self._tensor.field("names").type)
        data = pa.StructArray.from_arrays([shape, names, buffer], fields=list(self._tensor))
        self._log(path, {self._d("BarChart", "values", "TensorData"): data})

    # -- the same calls as Renderer
    def render(self, b: Any) -> None:
        import numpy as np

        pa = self._pa
        if not self._static_done:
            self._static()
        for t_s, path, text, level in b.texts:
            self._set_time(t_s)
            self._text_log(path, text, level)
        scalars = self._d("Scalars", "scalars", "Scalar")
        for path, (ts, vs) in b.series.items():
            n = len(ts)
            times = pa.array((np.asarray(ts) * 1e9).astype("timedelta64[ns]"), pa.duration("ns"))
            column = pa.ListArray.from_arrays(pa.array(np.arange(n + 1, dtype=np.int32)),
                                              pa.array(np.asarray(vs, dtype=np.float64)))  # fmt: skip
            self._rb.send_arrow_chunk(path, timelines={"t": times}, components={scalars: column},
                                      recording=self._rec)  # fmt: skip
        if b.mechanism is not None:
            t_s, points, trail = b.mechanism
            self._set_time(t_s)
            self._points2d("mechanism/state", points, [0.008, 0.008, 0.006], _STATE_COLORS, _STATE_LABELS)
            self._strips2d("mechanism/cog_trail", trail, (20, 180, 20))
        if b.coils is not None:
            t_s, currents = b.coils
            self._set_time(t_s)
            self._bar_chart("coils/current_a", currents)

    def _static(self) -> None:
        pa = self._pa
        if self._scene is not None:
            sc = self._scene
            self._strips2d("mechanism/tube", sc.tube, (120, 120, 120), static=True)
            labels = [str(i) for i in range(len(sc.coils))]
            self._points2d("mechanism/coils", sc.coils, [0.004], [(90, 90, 160)], labels, True)
            self._points2d("mechanism/motors", sc.motors, [0.01], [(200, 200, 200)], ["I", "II", "III", "IV"],
                           True)  # fmt: skip
        for path, name, color in _SERIES_STYLE:
            self._log(path, {
                self._d("SeriesLines", "colors", "Color"): self._colors([color]),
                self._d("SeriesLines", "names", "Name"): pa.array([name], pa.string()),
            }, static=True)  # fmt: skip
        self._static_done = True

    def close(self) -> None:
        """Flush and close the recording: the .rrd is complete after this."""
        try:
            self._rb.flush(timeout_sec=1e38, recording=self._rec)
        finally:
            self._rb.disconnect(recording=self._rec)


def _tensor_type(pa: Any) -> Any:
    """rerun.datatypes.TensorData's Arrow type (BarChart:values)."""
    names = ["U8", "U16", "U32", "U64", "I8", "I16", "I32", "I64", "F16", "F32", "F64"]
    elements = [pa.uint8(), pa.uint16(), pa.uint32(), pa.uint64(), pa.int8(), pa.int16(), pa.int32(),
                pa.int64(), pa.float16(), pa.float32(), pa.float64()]  # fmt: skip
    fields = [pa.field("_null_markers", pa.null(), nullable=True)]
    for name, t in zip(names, elements, strict=True):
        fields.append(pa.field(name, pa.list_(pa.field("item", t, nullable=False)), nullable=False))
    return pa.struct([
        pa.field("shape", pa.list_(pa.field("item", pa.uint64(), nullable=False)), nullable=False),
        pa.field("names", pa.list_(pa.field("item", pa.string(), nullable=False)), nullable=True),
        pa.field("buffer", pa.dense_union(fields, type_codes=list(range(12))), nullable=True),
    ])  # fmt: skip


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
        self._scene = config.scene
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
            t_s, points, trail = b.mechanism
            rec.set_time("t", duration=t_s)
            rec.log(
                "mechanism/state",
                rr.Points2D(
                    points,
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
        rr = self._rr
        if self._scene is not None:
            sc = self._scene
            self.rec.log("mechanism/tube", rr.LineStrips2D([sc.tube], colors=[(120, 120, 120)]), static=True)
            self.rec.log(
                "mechanism/coils",
                rr.Points2D(sc.coils, radii=0.004, colors=[(90, 90, 160)],
                            labels=[str(i) for i in range(len(sc.coils))]),
                static=True,
            )  # fmt: skip
            self.rec.log(
                "mechanism/motors",
                rr.Points2D(sc.motors, radii=0.01, colors=[(200, 200, 200)], labels=["I", "II", "III", "IV"]),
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
    import numpy  # noqa: F401 - first: this is what a prestarted writer does while the session starts
    import pyarrow  # noqa: F401
    import rerun_bindings  # noqa: F401

    inp = sys.stdin.buffer
    try:
        config = pickle.load(inp)
    except EOFError:
        return 0  # prestarted and not used
    renderer: ArrowRenderer | Renderer
    if config.spawn:
        import rerun as rr

        renderer = Renderer(rr, config)
    else:
        renderer = ArrowRenderer(config)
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
