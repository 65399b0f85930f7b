"""Reports of a comparison: ``metrics.json``, an HTML page with plots, and a rerun ``.rrd`` with both sides.

The plots follow the paper's figures (magnet angle, CoG and tilt against time, Figs. 12-30 and Section 6),
each with the measured curve and the re-simulated one overlaid:

* angles: the replay's magnet angles (lines); the device's gate-based estimates (MAGNET_STATE, dots); and
  each measured gate edge at the magnet centre it implies (a beam edge puts a face on the beam, so the centre
  is half a body length, 4.297 deg, to one side: the side the replay has the magnet on);
* CoG x_c, y_c (eqs. 1-2) from the device's estimates and from the replay;
* tilt (roll, pitch) measured, and predicted plus the run's estimated constant offset;
* gate event time errors (predicted - measured) per gate, and the logged coil currents (the replay's input).
"""

from __future__ import annotations

import html
import json
import os
from pathlib import Path
from typing import Any

import numpy as np
from emass.sim_backend.physics.geometry import cog_xy

from .compare import RunComparison

MAGNET_COLORS = ("#d62728", "#1f77b4")
MAX_PLOT_POINTS = 20000
"""Longest series drawn (an hour-long run is thinned to this, evenly; metrics always use everything)."""


def _thin(n: int) -> slice:
    return slice(None, None, max(1, n // MAX_PLOT_POINTS))


def _mpl() -> Any:
    import matplotlib

    matplotlib.use("Agg")  # files only, never a window
    import matplotlib.pyplot as plt

    return plt


def edge_centres_deg(c: RunComparison) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(times, centre angles, magnet) implied by the measured gate edges (module docstring)."""
    run, tr = c.run, c.trace
    if len(run.gate_t_s) == 0:
        return np.zeros(0), np.zeros(0), np.zeros(0, int)
    beam = run.gate_index * 11.25 + 5.625
    half = 0.5 * np.degrees(0.030 / tr.radius_m)
    sim = tr.angles_at(run.gate_t_s)
    d = (sim - beam[:, None] + 180.0) % 360.0 - 180.0  # replay angle relative to the beam
    mag = np.argmin(np.abs(np.abs(d) - half), axis=1)
    side = np.sign(d[np.arange(len(mag)), mag])
    side[side == 0] = 1.0
    return run.gate_t_s, (beam + side * half) % 360.0, mag


def _unwrap_near(a: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Angles ``a`` shifted by multiples of 360 to be closest to ``ref`` (for plotting on one scale)."""
    return ref + ((a - ref + 180.0) % 360.0 - 180.0)


def plot_run(c: RunComparison, out_dir: Path, stem: str) -> list[Path]:
    """Write the run's PNG figures into ``out_dir``; returns their paths."""
    plt = _mpl()
    run, tr = c.run, c.trace
    t0 = run.run_start_s
    files: list[Path] = []
    in_run = np.nonzero((tr.t_s >= t0 - 0.05) & (tr.t_s <= run.run_end_s))[0]
    in_run = in_run[_thin(len(in_run))]
    ts = tr.t_s[in_run] - t0
    sim_ang = tr.angle_deg[in_run] % 360.0
    mt = _thin(len(run.magnet_t_s))
    mag_t, mag_deg = run.magnet_t_s[mt], run.magnet_deg[mt]

    fig, ax = plt.subplots(figsize=(9, 4.8))
    for j in range(2):
        ref = sim_ang[:, j]
        ax.plot(ts, ref, color=MAGNET_COLORS[j], lw=1.4, label=f"magnet {j + 1} simulated")
        if len(mag_t):
            refm = np.interp(mag_t, tr.t_s, tr.angle_deg[:, j] % 360.0)
            ax.plot(
                mag_t - t0,
                _unwrap_near(mag_deg[:, j], refm),
                "o",
                ms=3,
                color=MAGNET_COLORS[j],
                alpha=0.5,
                label=f"magnet {j + 1} device estimate",
            )
    et, ea, em = edge_centres_deg(c)
    et, ea, em = et[_thin(len(et))], ea[_thin(len(ea))], em[_thin(len(em))]
    for j in range(2):
        sel = em == j
        if sel.any():
            refe = np.interp(et[sel], tr.t_s, tr.angle_deg[:, j] % 360.0)
            ax.plot(
                et[sel] - t0,
                _unwrap_near(ea[sel], refe),
                "x",
                ms=6,
                color="k",
                label="measured gate edges" if j == 0 else None,
            )
    if run.targets_deg:
        for g in run.targets_deg:
            ax.axhline(g, color="grey", ls=":", lw=0.8)
    ax.set_xlabel("time since run start (s)")
    ax.set_ylabel("magnet angle (deg from y axis)")
    ax.set_title(f"{run.label}: magnet angles, measured vs simulated")
    ax.legend(fontsize=7, loc="best")
    ax.grid(alpha=0.3)
    files.append(_save(fig, out_dir / f"{stem}_angles.png"))

    total = 2 * tr.magnet_mass_kg + 2.5
    fig, axs = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    sim_cog = cog_xy(sim_ang, tr.magnet_mass_kg, tr.radius_m, total) * 1e3
    est_cog = cog_xy(mag_deg, tr.magnet_mass_kg, tr.radius_m, total) * 1e3 if len(mag_t) else None
    for k, name in enumerate(("x_c", "y_c")):
        axs[k].plot(ts, sim_cog[:, k], lw=1.4, label=f"{name} simulated")
        if est_cog is not None:
            axs[k].plot(mag_t - t0, est_cog[:, k], "o", ms=3, label=f"{name} from the gates")
        axs[k].set_ylabel(f"{name} (mm)")
        axs[k].grid(alpha=0.3)
        axs[k].legend(fontsize=7)
    axs[0].set_title(f"{run.label}: centre of gravity (eqs. 1-2)")
    axs[1].set_xlabel("time since run start (s)")
    files.append(_save(fig, out_dir / f"{stem}_cog.png"))

    if len(run.tilt_t_s):
        fig, axs = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
        bias = np.asarray(c.tilt.get("bias_deg") or [0.0, 0.0])
        tg = np.nonzero((tr.tilt_t_s >= t0 - 0.05) & (tr.tilt_t_s <= run.run_end_s))[0]
        tg = tg[_thin(len(tg))]
        mt = _thin(len(run.tilt_t_s))
        for k, name in enumerate(("roll", "pitch")):
            axs[k].plot(run.tilt_t_s[mt] - t0, run.tilt_deg[mt, k], ".", ms=3, label=f"{name} measured")
            axs[k].plot(
                tr.tilt_t_s[tg] - t0,
                tr.tilt_deg[tg, k] + bias[k],
                lw=1.4,
                label=f"{name} simulated + offset {bias[k]:+.2f}",
            )
            axs[k].set_ylabel(f"{name} (deg)")
            axs[k].grid(alpha=0.3)
            axs[k].legend(fontsize=7)
        axs[0].set_title(f"{run.label}: tilt of the hanging prototype")
        axs[1].set_xlabel("time since run start (s)")
        files.append(_save(fig, out_dir / f"{stem}_tilt.png"))

    fig, axs = plt.subplots(1, 2, figsize=(10, 3.8))
    sel = _thin(len(c.match.measured))
    err = c.match.errors_s(run, tr)[sel] * 1e3
    gates = run.gate_index[c.match.measured][sel]
    if len(err):
        axs[0].plot(gates, err, "o", ms=3)
    axs[0].axhline(0, color="grey", lw=0.8)
    axs[0].set_xlabel("gate (0-based)")
    axs[0].set_ylabel("predicted - measured (ms)")
    axs[0].set_title("gate event time error")
    axs[0].grid(alpha=0.3)
    if len(run.coil_t_s):
        sel = run.coil_t_s >= t0 - 0.05
        ct = np.append(run.coil_t_s[sel], run.run_end_s) - t0
        if len(ct) > 1:
            axs[1].pcolormesh(
                ct, np.arange(33) - 0.5, run.coil_a[sel].T, cmap="coolwarm", shading="flat", vmin=-10, vmax=10
            )
    axs[1].set_xlabel("time since run start (s)")
    axs[1].set_ylabel("coil (0-based)")
    axs[1].set_title("logged coil currents (A), the replay's input")
    files.append(_save(fig, out_dir / f"{stem}_gates_coils.png"))
    return files


def _save(fig: Any, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def _settle_sim(st: dict[str, Any]) -> Any:
    """The simulated settle time, or the reason it has none ('cut', 'not settled'; settle_metrics)."""
    if st.get("simulated_s") is not None:
        return st["simulated_s"]
    return str((st.get("device_rule") or {}).get("simulated_status", "-")).split(":")[0]


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, list):
        return ", ".join(_fmt(x) for x in v)
    return html.escape(str(v))


def write_html(
    comparisons: list[RunComparison], metrics: dict[str, Any], figures: dict[str, list[Path]], path: Path
) -> Path:
    """One page: a summary table of every run, then each run's metrics and figures."""
    rows = []
    for c, m in zip(comparisons, metrics["runs"], strict=True):
        te = m["gates"]["time_error"]
        rows.append(
            "<tr>"
            + "".join(
                f"<td>{_fmt(x)}</td>"
                for x in (
                    c.run.label,
                    m["run"]["scenario"],
                    m["run"]["status"],
                    m["gates"]["measured"],
                    m["gates"]["matched"],
                    m["gates"]["missing"],
                    m["gates"]["extra"],
                    te["mean_ms"],
                    te["rms_ms"],
                    m["settle"].get("measured_s"),
                    _settle_sim(m["settle"]),
                    m["settle"].get("measured_entry_s"),
                    m["settle"].get("simulated_entry_s"),
                    m["cog"].get("rms_mm"),
                    (m["tilt"].get("rms_deg") or [None, None]),
                )
            )
            + "</tr>"
        )
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>E-MASS analysis</title>",
        "<style>body{font-family:sans-serif;margin:2em;max-width:1100px}table{border-collapse:collapse}"
        "td,th{border:1px solid #ccc;padding:3px 6px;font-size:13px}img{max-width:100%}</style></head><body>",
        "<h1>E-MASS bench runs vs simulation</h1>",
        f"<p>Model config: {html.escape(str(metrics.get('config')))}. Re-simulation: the logged coil "
        "currents replayed through the physics (emass.analysis.resim), "
        f"{html.escape(str(metrics.get('replay')))}; gate edges matched per gate and direction on the device "
        "clock.</p>",
        "<table><tr><th>run</th><th>scenario</th><th>status</th><th>edges measured</th><th>matched</th>"
        "<th>missing</th><th>extra</th><th>time error mean (ms)</th><th>rms (ms)</th>"
        "<th>settle measured (s)</th><th>settle simulated (s)</th><th>band entry measured (s)</th>"
        "<th>band entry simulated (s)</th><th>CoG rms (mm)</th>"
        "<th>tilt rms roll, pitch (deg)</th></tr>",
        *rows,
        "</table>",
        "<p>Settle, the device's rule (SPEC §3.3: both magnets within SETTLE_TOL_DEG of their targets for "
        "SETTLE_TIME_S): measured = the device's report, simulated = the same rule on the replay; 'cut' = "
        "the replay entered the band later than the device and the next run moved the magnets before "
        "SETTLE_TIME_S had passed. Band entry: the last entry into the band within the run window, "
        "measured = the device's report minus SETTLE_TIME_S (or its MAGNET_STATE estimates), simulated = "
        "the replay.</p>",
    ]
    for c, m in zip(comparisons, metrics["runs"], strict=True):
        parts.append(f"<h2>{html.escape(c.run.label)} - {html.escape(str(m['run']['scenario']))}</h2>")
        parts.append(f"<p>log {html.escape(str(c.run.path))}</p>")
        parts.append(
            "<pre>"
            + html.escape(
                json.dumps({k: v for k, v in m.items() if k != "run"}, indent=1, default=str)[:6000]
            )
            + "</pre>"
        )
        for f in figures.get(c.run.run_id, []):
            parts.append(f"<p><img src='{html.escape(os.path.relpath(f, path.parent))}'></p>")
    parts.append("</body></html>")
    path.write_text("\n".join(parts))
    return path


def write_rrd(comparisons: list[RunComparison], path: Path) -> Path:
    """Measured and simulated series of every run, on the device clock, into one rerun recording."""
    os.environ.setdefault("RERUN_ANALYTICS", "0")  # no analytics pings from a lab machine or CI
    import rerun as rr

    rec = rr.RecordingStream("emass_analysis")
    rec.set_sinks(rr.FileSink(str(path)))

    def series(entity: str, t: np.ndarray, v: np.ndarray) -> None:
        if len(t) == 0:
            return
        rec.send_columns(
            entity,
            indexes=[rr.TimeColumn("device_time", duration=np.asarray(t, float))],
            columns=rr.Scalars.columns(scalars=np.asarray(v, float)),
        )

    for c in comparisons:
        run, tr = c.run, c.trace
        base = f"runs/{run.run_id[:8]}"
        step = max(1, len(tr.t_s) // 20000)  # the replay's steps thinned for the viewer
        for j in range(2):
            series(f"{base}/angle_deg/magnet{j + 1}/simulated", tr.t_s[::step], tr.angle_deg[::step, j] % 360)
            if len(run.magnet_t_s):
                series(f"{base}/angle_deg/magnet{j + 1}/measured", run.magnet_t_s, run.magnet_deg[:, j])
        for k, name in enumerate(("roll", "pitch")):
            if len(run.tilt_t_s):
                series(f"{base}/tilt_deg/{name}/measured", run.tilt_t_s, run.tilt_deg[:, k])
                bias = (c.tilt.get("bias_deg") or [0.0, 0.0])[k]
                series(f"{base}/tilt_deg/{name}/simulated", tr.tilt_t_s[::10], tr.tilt_deg[::10, k] + bias)
        if len(c.match.measured):
            series(f"{base}/gate_error_ms", run.gate_t_s[c.match.measured], c.match.errors_s(run, tr) * 1e3)
        rec.log(
            f"{base}/summary", rr.TextDocument(json.dumps(c.as_dict()["gates"]["time_error"])), static=True
        )
    rec.flush()
    rec.disconnect()
    return path


def write_report(
    comparisons: list[RunComparison],
    out_dir: str | Path,
    *,
    config_label: str = "default",
    rrd: bool = True,
    replay: str = "anchored",
) -> dict[str, Any]:
    """``out_dir``/metrics.json, report.html, plots/*.png and (with ``rrd``) analysis.rrd; returns metrics."""
    out = Path(out_dir)
    plots = out / "plots"
    plots.mkdir(parents=True, exist_ok=True)
    metrics = {"config": config_label, "replay": replay, "runs": [c.as_dict() for c in comparisons]}
    figures = {c.run.run_id: plot_run(c, plots, f"run_{c.run.run_id[:8]}") for c in comparisons}
    files = {
        "metrics": str(out / "metrics.json"),
        "html": str(out / "report.html"),
        "plots": [str(f) for fs in figures.values() for f in fs],
    }
    if rrd:
        files["rrd"] = str(write_rrd(comparisons, out / "analysis.rrd"))
    metrics["files"] = files
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1, default=str))
    write_html(comparisons, metrics, figures, out / "report.html")
    return metrics
