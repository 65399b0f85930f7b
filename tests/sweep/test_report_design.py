"""``emass sweep report`` (Pareto front, failure rates, sensitivity) and ``emass design``, and the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from emass.protocol.errors import ConfigError
from emass.sweep.__main__ import main
from emass.sweep.design import design
from emass.sweep.physics import run_points
from emass.sweep.report import analyse, pareto_mask
from emass.sweep.results import open_store, write_part
from emass.sweep.spec import parse_spec, points


def test_pareto_mask() -> None:
    v = np.array([[1, 5], [2, 2], [3, 1], [3, 3], [2, 2], [5, 5], [1, 6]], dtype=float)
    assert pareto_mask(v).tolist() == [True, True, True, False, False, False, False]
    rng = np.random.default_rng(0)
    w = rng.random((300, 3))
    m = pareto_mask(w)
    for i in range(300):  # brute force: on the front iff nothing dominates it
        dominated = np.any(np.all(w <= w[i], axis=1) & np.any(w < w[i], axis=1))
        assert m[i] == (not dominated)


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small electrical sweep written without Dask (the store is the same)."""
    raw = {"version": 1, "backend": "physics", "scenarios": [1, 2], "laws": ["improved", "eq13"],
           "duration_s": 2.5, "physics": {"electrical": True},
           "grid": {"masses": {"magnet_mass_kg": [0.03, 0.04, 0.06]}},
           "random": {"n": 6, "mechanics": {"force_scale": [0.7, 1.3]}}}
    spec = parse_spec(raw)
    out = tmp_path_factory.mktemp("sweep")
    open_store(out, spec)
    pts = points(spec)
    write_part(out, spec, [p.point_id for p in pts], run_points(spec, pts))
    return out


def test_report_html_and_json(sweep_dir: Path) -> None:
    a = analyse(sweep_dir)
    df = a.pop("_df")
    assert a["points"] == 72 and sum(a["statuses"].values()) == 72
    by_law = {r[0]: r for r in a["failure_by"]["law"]}
    assert by_law["improved"][2] == (df[df.law == "improved"].status != "settled").sum()
    assert set(a["objectives"]) == {"settle_time_s", "cog_shift_m", "peak_current_a", "energy_j",
                                    "peak_coil_temp_c", "mechanism_mass_kg"}
    front = a.pop("_front")
    assert 0 < len(front) <= (df.status == "settled").sum()
    fastest = df[df.status == "settled"].groupby("scenario")["settle_time_s"].idxmin()
    assert set(fastest) <= set(front.index)  # the fastest of each scenario is on its front
    assert {r["parameter"] for r in a["sensitivity"]} == {"masses.magnet_mass_kg", "mechanics.force_scale"}
    assert main(["report", str(sweep_dir)]) == 0
    html = (sweep_dir / "report.html").read_text()
    assert "Pareto front" in html and "Sensitivity" in html and html.count("data:image/png") == 2
    assert json.loads((sweep_dir / "report.json").read_text())["points"] == 72


def test_design(sweep_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    found, counts = design([sweep_dir], total_mass_kg=2.6, arm_m=0.3, shift_mm=3.0, time_s=1.0, top=50)
    assert counts["configurations"] == 36 and found
    masses = [c.mechanism_mass_kg for c in found]
    assert masses == sorted(masses)
    for c in found:
        assert c.settle_time_s <= 1.0 and c.shift_mm >= 3.0 and c.coil_temp_margin_c > 0
        assert len(c.point_ids) == 2  # both scenarios
    # heavier magnets move the CoG further: a larger shift needs them
    big, _ = design([sweep_dir], total_mass_kg=2.6, arm_m=0.3, shift_mm=7.0, time_s=1.0)
    assert all(c.params["masses.magnet_mass_kg"] == 0.06 for c in big)
    assert design([sweep_dir], 2.6, arm_m=0.1, shift_mm=3.0, time_s=1.0)[0] == []  # the ring is 0.2 m
    # a condition, not a choice: the configuration must qualify at every force scale drawn
    robust, counts = design([sweep_dir], 2.6, 0.3, 3.0, 1.0, top=50, worst_over=("mechanics.force_scale",))
    assert counts["configurations"] == 6 and all(len(c.point_ids) == 12 for c in robust)
    chosen = {c.params["masses.magnet_mass_kg"] for c in found}
    assert {c.params["masses.magnet_mass_kg"] for c in robust} <= chosen
    with pytest.raises(ConfigError, match="not swept"):
        design([sweep_dir], 2.6, 0.3, 3.0, 1.0, worst_over=("mechanics.mu",))
    assert main(["design", str(sweep_dir), "--total-mass", "2.6", "--arm-m", "0.3", "--shift-mm", "3",
                 "--time-s", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["candidates"][0]["mechanism_mass_kg"] == masses[0]


def test_cli_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = tmp_path / "s.toml"
    spec.write_text("version = 1\nbackend = 'physics'\ncolour = 1\n")
    assert main([str(spec), "--out", str(tmp_path / "o")]) == 2
    assert "unknown key colour" in capsys.readouterr().err
    assert main([str(spec)]) == 2
    assert "--out DIR is required" in capsys.readouterr().err
    assert main(["report", str(tmp_path)]) == 2
    assert "not a sweep directory" in capsys.readouterr().err


def test_failure_rates_by_combination(sweep_dir: Path) -> None:
    a = analyse(sweep_dir)
    df = a.pop("_df")
    combo = {(r[0], r[1]): r[2:] for r in a["failure_by_combination"]}
    assert set(combo) == {(1, "improved"), (1, "eq13"), (2, "improved"), (2, "eq13")}
    for (sc, law), (n, failed, rate) in combo.items():
        g = df[(df.scenario == sc) & (df.law == law)]
        assert n == len(g) == 18 and failed == (g.status != "settled").sum() and rate == failed / n
    assert combo[(2, "eq13")][1] > 0 == combo[(1, "improved")][1]  # eq. 13 does not settle malfunction II


def test_cli_sweep_on_its_own_local_cluster(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``emass sweep SPEC --out DIR --workers 1``: the cluster it makes, the dashboard's address, the progress
    bar, the summary; then --json of a rerun with nothing left."""
    spec = tmp_path / "s.toml"
    spec.write_text('version = 1\nscenarios = [1]\npoints_per_task = 5\n[grid]\n'
                    'mechanics.friction_coefficient = [0.03, 0.04, 0.05, 0.06, 0.07, 0.08]\n')
    assert main([str(spec), "--out", str(tmp_path / "o"), "--workers", "1"]) == 0
    cap = capsys.readouterr()
    assert "on 1 workers" in cap.err and "Dask dashboard at http://127.0.0.1:" in cap.err
    assert "[" + "#" * 30 + "] 6/6 points" in cap.err
    assert "sweep: 6 points computed (settled 6)" in cap.out
    assert main([str(spec), "--out", str(tmp_path / "o"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["already_done"] == 6
