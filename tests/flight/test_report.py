"""emass flight report: the three designs (the paper's magnets, sized for 60 mm, sized for d*) as trims and
flights, in HTML, PNG, JSON and a rerun recording."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("rotorpy")

from emass.flight.report import write_report  # noqa: E402
from emass.sim_backend.physics.config import load_config  # noqa: E402


def test_the_trim_report(tmp_path: Path) -> None:
    m = write_report(load_config(), tmp_path, flights=False, shifts_m=(0.0,), relaxed=False)
    assert [t["design"].split(" (")[0] for t in m["trims"]] == [
        "paper's magnets", "sized for 60 mm", "sized for d* = L/2"]
    shifts = [t["motors"][0]["emass_shift_m"] for t in m["trims"]]
    assert shifts == pytest.approx([0.00573, 0.060, 0.120], abs=2e-5)
    # the d* design hovers without spinning at its shift, given m g / 2 on the opposite rotor
    row = next(r for r in m["trims"][2]["motors"][0]["rows"] if r["label"].startswith("E-MASS"))
    assert abs(row["static"]["yaw_moment_left_nm"]) < 1e-3
    html = (tmp_path / "report.html").read_text()
    assert "sized for 60 mm" in html and "plots/trim.png" in html
    assert (tmp_path / "plots" / "trim.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "metrics.json").read_text())["flights"] == []


@pytest.mark.slow
def test_the_full_report(tmp_path: Path) -> None:
    m = write_report(load_config(), tmp_path, duration_s=4.0, shifts_m=(0.0, 0.06))
    assert len(m["flights"]) == 5
    assert (tmp_path / "flight.rrd").stat().st_size > 10_000
    assert (tmp_path / "plots" / "flights.png").exists()
