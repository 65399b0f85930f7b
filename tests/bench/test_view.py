"""The live view's writer process: the .rrd is complete when LiveView.close returns, has every stream, and is
the same as one written in this process with pandas importable (the writer keeps pandas out)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from emass.bench import view
from emass.bench.view_writer import Renderer
from emass.protocol.messages import (
    CoilState,
    Fault,
    FaultCode,
    GateEvent,
    MagnetState,
    ScenarioResult,
    ScenarioState,
    ScenarioStatus,
    TiltSample,
)

rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402


@pytest.fixture(autouse=True)
def _quiet_rerun(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("RERUN_ANALYTICS", "0")
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "xdg"))


_WALL_CLOCK_COLUMNS = ("RecordingInfo:start_time", "log_time")


def _rows(path: Path) -> list[tuple[str, bool, str, str]]:
    """Every chunk's entity, staticness, columns (name, Arrow type, nullability, rerun's field metadata) and
    data (row ids and wall-clock stamps left out)."""
    out = []
    for chunk in RrdReader(str(path)).store().stream():
        rb = chunk.to_record_batch()
        keep = [n for n in rb.schema.names if "RowId" not in n and n not in _WALL_CLOCK_COLUMNS]
        rb = rb.select(keep)
        fields = repr([(f.name, str(f.type), f.nullable, sorted((f.metadata or {}).items()))
                       for f in rb.schema])  # fmt: skip
        out.append((str(chunk.entity_path), bool(chunk.is_static), fields, repr(rb.to_pydict())))
    return sorted(out)


def _messages() -> list[tuple[float, Any]]:
    msgs: list[tuple[float, Any]] = []
    for i in range(40):
        t = i * 0.05
        msgs.append((t, TiltSample(i, int(t * 1e6), 10 * i, -5 * i)))
        msgs.append((t, MagnetState(i, int(t * 1e6), 9000 + 10 * i, 0, 27000 - 10 * i, 0, 0)))
        if i % 4 == 0:
            msgs.append((t, CoilState(i, int(t * 1e6), 0b11 << 9, (1500, 1200))))
            msgs.append((t, GateEvent(i, int(t * 1e6), 8, i % 8 == 0)))
    run = ScenarioStatus(0, 1, 0, ScenarioState.RUNNING, ScenarioResult.NONE, 50, 0, 9000, 27000)
    msgs.append((1.0, run))
    msgs.append((1.5, Fault(0, next(iter(FaultCode)), 3)))
    return msgs


def test_the_rrd_is_complete_with_every_stream_when_close_returns(tmp_path: Path) -> None:
    view.prestart_writer()
    rrd = tmp_path / "session.rrd"
    lv = view.LiveView(rrd, recording_id="test-view")
    for t, msg in _messages():
        lv.submit_message(t, msg)
    lv.submit("event", 2.0, {"what": "stop"})
    lv.close()
    assert lv.writer_status == 0
    assert lv.dropped == 0
    entities = {row[0] for row in _rows(rrd)}
    for path in (
        "/tilt/roll_deg", "/magnets/angle1_deg", "/cog/x_mm", "/gates/8", "/scenario/state", "/events",
        "/mechanism/state", "/mechanism/cog_trail", "/coils/current_a", "/mechanism/coils",
    ):  # fmt: skip
        assert path in entities


def test_the_writer_process_writes_what_the_sdk_writes(tmp_path: Path) -> None:
    """The writer (Arrow arrays through rerun_bindings, in its process) and the public SDK here write the same
    recording: the same chunks, column types, descriptors and values."""
    lv = view.LiveView(None)  # only for its digest of the messages; it writes nothing
    batch = lv._digest([(type(m).__name__, t, m) for t, m in _messages()])
    lv.close()
    config = view.ViewConfig(str(tmp_path / "here.rrd"), recording_id="same", scene=view.scene())
    here = Renderer(rr, config)
    here.render(batch)
    here.close()

    writer = view._Writer()
    assert writer.send(view.ViewConfig(str(tmp_path / "there.rrd"), recording_id="same", scene=view.scene()))
    assert writer.send(batch)
    assert writer.finish() == 0
    assert _rows(tmp_path / "there.rrd") == _rows(tmp_path / "here.rrd")


def test_an_unused_prestarted_writer_writes_nothing(tmp_path: Path) -> None:
    writer = view._Writer()
    assert writer.finish() == 0
    assert list(tmp_path.glob("*.rrd")) == []


_UNPICKLE_PROBE = """
import json, pickle, sys
import pyarrow, rerun_bindings
config, batch = pickle.loads(sys.stdin.buffer.read())
print(json.dumps(sorted(m for m in sys.modules if m.startswith(("emass", "rerun", "pandas", "matplotlib")))))
"""


def test_the_writer_needs_no_project_module_nor_the_rerun_package() -> None:
    """What the writer receives unpickles with emass.bench.view_writer alone (the geometry is computed by the
    session's process), and its .rrd path loads rerun's native module only."""
    import json
    import pickle
    import subprocess
    import sys

    lv = view.LiveView(None)
    batch = lv._digest([(type(m).__name__, t, m) for t, m in _messages()])
    lv.close()
    data = pickle.dumps((view.ViewConfig(None, scene=view.scene()), batch))
    out = subprocess.run([sys.executable, "-c", _UNPICKLE_PROBE], input=data, capture_output=True, check=True)
    loaded = json.loads(out.stdout)
    assert [m for m in loaded if m.startswith("emass")] == ["emass", "emass.bench", "emass.bench.view_writer"]
    assert "rerun" not in loaded and not any(m.startswith(("pandas", "matplotlib")) for m in loaded)


_SDK_WITHOUT_PANDAS = """
import pickle, sys
import emass.bench.view_writer as w
sys.meta_path.insert(0, w._NoPandas())
import rerun as rr
config, batch = pickle.loads(sys.stdin.buffer.read())
r = w.Renderer(rr, config)
r.render(batch)
r.close()
assert "pandas" not in sys.modules
"""


def test_the_sdk_renderer_of_view_writes_the_same_without_pandas(tmp_path: Path) -> None:
    """With --view the writer uses the public SDK, pandas kept out as always: the file is the same."""
    import pickle
    import subprocess
    import sys

    lv = view.LiveView(None)
    batch = lv._digest([(type(m).__name__, t, m) for t, m in _messages()])
    lv.close()
    here = Renderer(rr, view.ViewConfig(str(tmp_path / "here.rrd"), recording_id="same", scene=view.scene()))
    here.render(batch)
    here.close()
    config = view.ViewConfig(str(tmp_path / "there.rrd"), recording_id="same", scene=view.scene())
    cmd = [sys.executable, "-W", "error", "-c", _SDK_WITHOUT_PANDAS]
    subprocess.run(cmd, input=pickle.dumps((config, batch)), check=True)
    assert _rows(tmp_path / "there.rrd") == _rows(tmp_path / "here.rrd")
