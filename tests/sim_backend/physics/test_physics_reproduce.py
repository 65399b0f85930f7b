"""`emass sim reproduce` and `emass sim run` end to end; the scipy reference model agrees with the kernel."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from emass.bench.cli import main
from emass.sim_backend.physics import plots
from emass.sim_backend.physics.config import load_config
from emass.sim_backend.physics.dynamics import LawSpec, Model
from emass.sim_backend.physics.reference import simulate_reference
from emass.sim_backend.physics.reproduce import cog_limits, malfunction

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_reproduce_writes_the_issue_keys(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "reproduce", "--out", str(tmp_path), "--no-plots"]) == 0
    d = json.loads((tmp_path / "reproduction.json").read_text())
    assert set(d["force_per_amp"]) >= {"peak_n_per_a", "peak_offset_m"}
    assert d["single_coil_drive"]["t_reach_s"] > 0
    assert d["single_coil_braking"]["settle_s"] == pytest.approx(1.0, rel=0.1)
    assert d["coil_sequence"]["settle_s"] == pytest.approx(1.3, rel=0.1)
    for group in (d, d["improved"]):
        for n in range(1, 5):
            e = group[f"malfunction_{n}"]
            assert set(e) >= {"settle_s", "final_deg", "cog_m"}
            assert len(e["final_deg"]) == 2 and len(e["cog_m"]) == 2
    for n in range(1, 5):
        assert d["improved"][f"malfunction_{n}"]["settle_s"] is not None
    # eq. 13 as written does not settle II and IV on this model; the report must say so
    assert d["malfunction_2"]["settle_s"] is None and d["malfunction_4"]["settle_s"] is None
    report = (tmp_path / "report.md").read_text()
    assert "does not settle" in report and "6 cm" in report and "cannot be right" in report
    assert "wrote" in capsys.readouterr().out


def test_cog_limit_rules_out_6_cm() -> None:
    lim = cog_limits(load_config())
    assert lim["max_shift_theoretical_m"] == pytest.approx(2 * 0.04 * 0.2 / 2.58, rel=1e-3)
    assert lim["shift_at_table2_targets_m"] < 0.006 and not lim["paper_claim_possible"]


def test_plot_is_a_png(tmp_path: Path) -> None:
    model = Model(load_config().replace(**{"drive.coupling": "paper"}))
    res = malfunction(model, 1, "eq13", 2.0, record_dt_s=0.002)
    written: list[str] = []
    plots.malfunction(tmp_path, model.cfg, res, 1, "eq13", written)
    plots.close_all()
    data = (tmp_path / written[0]).read_bytes()
    assert data[:8] == PNG_MAGIC and len(data) > 20_000


def test_a_reused_figure_draws_what_a_new_one_draws(tmp_path: Path) -> None:
    """write_all reuses one figure per grid: emptied, it must draw the next plot as a new figure would."""
    from PIL import Image, ImageChops

    model = Model(load_config().replace(**{"drive.coupling": "paper"}))
    runs = {n: malfunction(model, n, "eq13", 2.0, record_dt_s=0.002) for n in (1, 2)}
    (tmp_path / "reused").mkdir()
    (tmp_path / "new").mkdir()
    written: list[str] = []
    for n in (1, 2):
        plots.malfunction(tmp_path / "reused", model.cfg, runs[n], n, "eq13", written)
    plots.close_all()
    plots.malfunction(tmp_path / "new", model.cfg, runs[2], 2, "eq13", written)
    plots.close_all()
    name = written[-1]
    a = Image.open(tmp_path / "reused" / name).convert("RGB")
    b = Image.open(tmp_path / "new" / name).convert("RGB")
    assert ImageChops.difference(a, b).getbbox() is None


@pytest.mark.slow
def test_reproduce_with_plots(tmp_path: Path) -> None:
    assert main(["sim", "reproduce", "--out", str(tmp_path)]) == 0
    pngs = sorted(tmp_path.glob("*.png"))
    assert len(pngs) >= 12 and all(p.read_bytes()[:8] == PNG_MAGIC for p in pngs)


def test_sim_run_cli(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "run", "--scenario", "3", "--law", "improved", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["settle_s"] is not None and out["final_deg"][0] == pytest.approx(22.5, abs=0.5)
    assert main(["sim", "run", "--scenario", "7"]) == 2
    assert "--scenario must be 1..4" in capsys.readouterr().err


def test_kernel_agrees_with_scipy_reference() -> None:
    cfg = load_config().replace(**{"drive.coupling": "paper"})
    law = LawSpec("eq11", ((1,), ()), (11.25, 0.0))
    ref = simulate_reference(cfg, law, 0.12, n_magnets=1, initial_deg=(0.0, 180.0))
    ours = Model(cfg).simulate(law, 0.12, n_magnets=1, initial_deg=(0.0, 180.0),
                               record_dt_s=cfg.simulation.dt_s)
    s_ref = np.interp(ours.record["t_s"], ref.t_s, ref.s_m[:, 0])
    assert float(np.max(np.abs(ours.record["s1_m"] - s_ref))) < 2e-4   # 0.2 mm over the drive and coast


@pytest.mark.slow
def test_kernel_agrees_with_scipy_reference_on_braking() -> None:
    cfg = load_config().replace(**{"drive.coupling": "paper"})
    law = LawSpec("eq12", ((1,), ()), (11.25, 0.0))
    ref = simulate_reference(cfg, law, 2.5, n_magnets=1, initial_deg=(0.0, 180.0))
    ours = Model(cfg).simulate(law, 2.5, n_magnets=1, initial_deg=(0.0, 180.0))
    assert ours.settle_s() == pytest.approx(ref.settle_s[0], rel=0.01)


def test_plot_workers_draw_what_this_process_draws(tmp_path: Path) -> None:
    """The forked plot workers (jobs pickled to them) write the same files, in the same order, as drawing
    here."""
    from emass.sim_backend.physics.reproduce import PlotWorkers
    from PIL import Image, ImageChops

    model = Model(load_config().replace(**{"drive.coupling": "paper"}))
    runs = {n: malfunction(model, n, "eq13", 2.0, record_dt_s=0.002) for n in (1, 3)}
    jobs = {
        d: [("malfunction", (tmp_path / d, model.cfg, res, n, "eq13")) for n, res in runs.items()]
        for d in ("here", "workers")
    }
    for d in jobs:
        (tmp_path / d).mkdir()
    here = plots.run_jobs(jobs["here"])
    workers = PlotWorkers(2)
    try:
        there = workers.draw(jobs["workers"])
    finally:
        workers.close()
    assert here == there == ["malfunction_1_eq13.png", "malfunction_3_eq13.png"]
    for name in here:
        a = Image.open(tmp_path / "here" / name).convert("RGB")
        b = Image.open(tmp_path / "workers" / name).convert("RGB")
        assert ImageChops.difference(a, b).getbbox() is None
