"""Backends "sim" and "emu": one point per task through the bench session, on the 2-process LocalCluster."""

from __future__ import annotations

from pathlib import Path

import pytest
from emass.sweep.device import ELF
from emass.sweep.results import read_results
from emass.sweep.runner import run_sweep
from emass.sweep.spec import parse_spec

pytestmark = pytest.mark.filterwarnings("ignore::ResourceWarning", "ignore::DeprecationWarning")


def test_sim_sweep_with_link_loss(local_client, tmp_path: Path) -> None:
    raw = {"version": 1, "backend": "sim", "scenarios": [1, 3], "seeds": 2,
           "grid": {"link": {"loss": [0.0, 0.01]}, "mechanics": {"friction_coefficient": [0.05]}}}
    spec = parse_spec(raw)
    res = run_sweep(spec, tmp_path, client=local_client, progress=False)
    assert res.computed == 8 and res.tasks == 8
    df = read_results(tmp_path)
    assert list(df["point_id"]) == list(range(8))
    clean = df[df["link.loss"] == 0.0]
    assert (clean["status"] == "settled").all(), clean[["status", "error"]]
    assert clean["settle_time_s"].between(0.2, 3.0).all()
    assert (clean["peak_coil_temp_c"] > 25.0).all() and clean["final_error_deg"].max() < 1.0
    lossy = df[df["link.loss"] == 0.01]
    assert set(lossy["status"]) <= {"settled", "abort", "fail"}
    assert (lossy[lossy["status"] != "settled"]["error"] != "").all()


def test_sim_point_is_the_same_for_the_same_seed(tmp_path: Path) -> None:
    from emass.sweep.device import run_points
    from emass.sweep.spec import points

    spec = parse_spec({"version": 1, "backend": "sim", "scenarios": [2], "seeds": 2})
    pts = points(spec)
    a, b = run_points(spec, pts), run_points(spec, pts[:1])
    assert a[0]["settle_time_s"] == b[0]["settle_time_s"] and a[0]["final_deg_1"] == b[0]["final_deg_1"]
    assert a[0]["seed"] != a[1]["seed"]


@pytest.mark.emulator
def test_emu_sweep(local_client, tmp_path: Path) -> None:
    if not ELF.exists():
        pytest.skip(f"firmware not built: {ELF} missing")
    spec = parse_spec({"version": 1, "backend": "emu", "scenarios": [1, 4], "duration_s": 20.0})
    res = run_sweep(spec, tmp_path, client=local_client, progress=False)
    assert res.statuses == {"settled": 2}
    df = read_results(tmp_path)
    assert (df["backend"] == "emu").all() and df["settle_time_s"].between(0.2, 3.0).all()
