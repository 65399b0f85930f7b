"""``emass flight report --out DIR``: the three designs side by side -- the paper's magnets, magnets sized for
the paper's 60 mm, magnets sized for the non-spinning hover's d* = L/2 -- as trims against the shift and as
flights on RotorPy: DIR/metrics.json, DIR/report.html, DIR/plots/*.png and DIR/flight.rrd (rerun).

Each design is the physics config with only the magnets' mass changed (r and M kept, Table 2's pattern;
:func:`emass.flight.trim.magnet_mass_for_shift_kg`), so its CoG still comes from eqs. 1-2. The flights use
rotors of 12 N for the paper's design and 1.3 m g / 3 for the heavier ones (the least any three-rotor hover
needs is m g / 3), motor I failing at 1 s.
"""

from __future__ import annotations

import dataclasses
import html
import json
import os
from pathlib import Path
from typing import Any

import numpy as np
from emass.sim_backend.physics.config import MechanismConfig

from .model import FlightResult, FlightSpec, fly
from .trim import analyse, limiting_shift_m, magnet_mass_for_shift_kg
from .vehicle import S500


def designs(cfg: MechanismConfig, vehicle: S500) -> list[tuple[str, MechanismConfig]]:
    """(label, config): the paper's magnets, 60 mm, d*."""
    out = [("paper's magnets (40 g)", cfg)]
    for label, d in (("sized for 60 mm", 0.06), ("sized for d* = L/2", limiting_shift_m(vehicle))):
        m = magnet_mass_for_shift_kg(cfg, d)
        # past the config's 1 kg bound for a magnet: replaced directly, not through the validated path
        big = dataclasses.replace(cfg, masses=dataclasses.replace(cfg.masses, magnet_mass_kg=m))
        out.append((f"{label} ({m:.3f} kg each)", big))
    return out


def _flights(cfg: MechanismConfig, label: str, duration_s: float,
             first: bool) -> list[tuple[str, FlightResult]]:
    mg = cfg.total_mass_kg * S500().gravity_m_s2
    fmax = 12.0 if first else 1.3 * mg / 3.0
    v = S500().with_max_thrust(fmax)
    runs = [("off", FlightSpec(motor="I", fail_at_s=1.0, duration_s=duration_s, emass="off")),
            ("ideal", FlightSpec(motor="I", fail_at_s=1.0, duration_s=duration_s, emass="ideal"))]
    if first:
        runs.insert(1, ("physics (improved law)", FlightSpec(motor="I", fail_at_s=1.0, duration_s=duration_s,
                                                              emass="physics")))
    return [(f"{label}, {fmax:.1f} N rotors, E-MASS {name}", fly(cfg, spec, v)) for name, spec in runs]


def _plot_trims(trims: list[tuple[str, dict[str, Any]]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for label, t in trims:
        (m,) = t["motors"]
        d = np.array([r["shift_m"] for r in m["rows"]]) * 1000
        rel = [max(r["relaxed"]["thrusts_n"]) if r["relaxed"] else np.nan for r in m["rows"]]
        ax_ = [max(r["axial"]["thrusts_n"]) for r in m["rows"]]
        line, = axes[0].plot(d, rel, "o-", label=f"{label}: relaxed hover")
        axes[0].plot(d, ax_, "s--", color=line.get_color(), alpha=0.6, label=f"{label}: spin about z")
        axes[0].axvline(m["emass_shift_m"] * 1000, color=line.get_color(), lw=0.8, ls=":")
        axes[1].plot(d, [abs(r["axial"]["yaw_rate_rad_s"]) for r in m["rows"]], "s--", color=line.get_color(),
                     label=label)
    axes[0].axhline(S500().max_thrust_n, color="k", lw=0.8, label="x500 rotor, 8.55 N")
    axes[0].set(xlabel="CoG shift towards the opposite motor (mm)", ylabel="largest rotor thrust (N)",
                title="motor II off: thrust needed on three rotors")
    axes[1].set(xlabel="CoG shift (mm)", ylabel="yaw rate (rad/s)", title="spin about z: yaw rate")
    axes[0].legend(fontsize=6)
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_flights(flights: list[tuple[str, FlightResult]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    for label, r in flights:
        axes[0, 0].plot(r.t_s, r.pos_m[:, 2] - r.pos_m[0, 2], label=label)
        axes[0, 1].plot(r.t_s, r.tilt_deg)
        axes[1, 0].plot(r.t_s, r.yaw_rate_rad_s)
        axes[1, 1].plot(r.t_s, 1000 * np.hypot(r.cog_m[:, 0], r.cog_m[:, 1]))
    for ax, yl in zip(axes.flat, ("altitude change (m)", "tilt (deg)", "yaw rate (rad/s)", "CoG shift (mm)"),
                      strict=True):
        ax.set_ylabel(yl)
        ax.grid(alpha=0.3)
    axes[1, 0].set_xlabel("t (s)")
    axes[1, 1].set_xlabel("t (s)")
    axes[0, 0].legend(fontsize=6)
    fig.suptitle("motor I off at 1 s: relaxed-hover controller on RotorPy")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_rrd(flights: list[tuple[str, FlightResult]], path: Path) -> Path:
    """Every flight's altitude, tilt, yaw rate and CoG on the flight clock, one rerun recording."""
    os.environ.setdefault("RERUN_ANALYTICS", "0")
    import rerun as rr

    rec = rr.RecordingStream("emass_flight")
    rec.set_sinks(rr.FileSink(str(path)))
    for k, (label, r) in enumerate(flights):
        base = f"flights/{k}"
        rec.log(f"{base}/label", rr.TextDocument(label), static=True)
        t = rr.TimeColumn("flight_time", duration=np.asarray(r.t_s, float))
        for name, v in (("altitude_m", r.pos_m[:, 2]), ("tilt_deg", r.tilt_deg),
                        ("yaw_rate_rad_s", r.yaw_rate_rad_s), ("cog_x_m", r.cog_m[:, 0]),
                        ("cog_y_m", r.cog_m[:, 1])):
            rec.send_columns(f"{base}/{name}", indexes=[t], columns=rr.Scalars.columns(scalars=np.asarray(v)))
    rec.flush()
    rec.disconnect()
    return path


def write_report(cfg: MechanismConfig, out_dir: str | Path, *, flights: bool = True, duration_s: float = 8.0,
                 rrd: bool = True, shifts_m: tuple[float, ...] | None = None,
                 relaxed: bool = True) -> dict[str, Any]:
    """The report; returns what metrics.json holds."""
    out = Path(out_dir)
    plots = out / "plots"
    plots.mkdir(parents=True, exist_ok=True)
    v = S500()
    grid = shifts_m if shifts_m is not None else (0.0, 0.02, 0.04, 0.06, 0.08, 0.10, limiting_shift_m(v))
    trims = [(label, analyse(c, v, grid, relaxed=relaxed, motors=("II",))) for label, c in designs(cfg, v)]
    _plot_trims(trims, plots / "trim.png")
    flown: list[tuple[str, FlightResult]] = []
    if flights:
        for k, (label, c) in enumerate(designs(cfg, v)[:2]):
            flown += _flights(c, label, duration_s, k == 0)
        _plot_flights(flown, plots / "flights.png")
        if rrd:
            write_rrd(flown, out / "flight.rrd")
    metrics = {"trims": [{"design": label, **t} for label, t in trims],
               "flights": [{"label": label, **{k: v for k, v in r.summary().items() if k != "trim"}}
                           for label, r in flown]}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1, default=float))
    _write_html(out / "report.html", trims, metrics["flights"], bool(flown))
    return metrics


def _write_html(path: Path, trims: list[tuple[str, dict[str, Any]]], flights: list[dict[str, Any]],
                with_flights: bool) -> None:
    e = html.escape
    parts = ["<!doctype html><html><head><meta charset='utf-8'><title>E-MASS on an S500: flight</title>",
             "<style>body{font-family:sans-serif;max-width:1100px;margin:auto}td,th{padding:2px 8px;"
             "border-bottom:1px solid #ddd;text-align:right}th{background:#f3f3f3}</style></head><body>",
             "<h1>What the CoG shift buys an S500 with a failed motor</h1>",
             "<p>Trim: Mueller &amp; D'Andrea's relaxed hover on three rotors (flight/trim.py); flights: "
             "RotorPy with the CoG and inertia from the magnets each step (flight/model.py). Motor II off "
             "for the trims (the others by symmetry), motor I for the flights.</p>",
             "<h2>Designs</h2><table><tr><th>design</th><th>mass kg</th><th>E-MASS shift mm</th>"
             "<th>d* mm</th><th>opposite rotor at d* N</th><th>largest thrust, relaxed, at the shift N</th>"
             "<th>spin about z at the shift rad/s</th></tr>"]
    for label, t in trims:
        (m,) = t["motors"]
        row = next(r for r in m["rows"] if r["label"].startswith("E-MASS"))
        rel = max(row["relaxed"]["thrusts_n"]) if row["relaxed"] else float("nan")
        parts.append(f"<tr><td style='text-align:left'>{e(label)}</td><td>{t['mass_kg']:.3f}</td>"
                     f"<td>{1000 * m['emass_shift_m']:.2f}</td><td>{1000 * m['limiting_shift_m']:.0f}</td>"
                     f"<td>{max(m['thrust_at_limit_n']):.2f}</td><td>{rel:.2f}</td>"
                     f"<td>{abs(row['axial']['yaw_rate_rad_s']):.2f}</td></tr>")
    parts.append("</table><p><img src='plots/trim.png' width='100%'></p>")
    if with_flights:
        parts.append("<h2>Flights</h2><table><tr><th>flight</th><th>held</th><th>altitude lost m</th>"
                     "<th>drift m</th><th>max tilt deg</th><th>final spin rad/s</th><th>saturated</th></tr>")
        for f in flights:
            parts.append(f"<tr><td style='text-align:left'>{e(f['label'])}</td><td>{f['held_altitude']}</td>"
                         f"<td>{f['altitude_loss_m']:.2f}</td><td>{f['horizontal_drift_m']:.2f}</td>"
                         f"<td>{f['max_tilt_deg']:.1f}</td><td>{f['final_yaw_rate_rad_s']:.2f}</td>"
                         f"<td>{100 * f['saturated_fraction']:.0f} %</td></tr>")
        parts.append("</table><p><img src='plots/flights.png' width='100%'></p>"
                     "<p>Series in flight.rrd (rerun).</p>")
    parts.append("</body></html>")
    path.write_text("\n".join(parts))
