"""PNG plots of the reproduction report, laid out like the paper's Figs. 5-6 and 9-30 (matplotlib, Agg)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .config import SCENARIOS, MechanismConfig  # noqa: E402
from .dynamics import Model, RunResult  # noqa: E402
from .geometry import cog_xy_m  # noqa: E402

DPI = 90
MAX_POINTS = 1500  # per line: the records hold up to 20000 rows, more than a figure can show
# Fixed margins per grid (fractions of the figure) instead of matplotlib's constrained layout, which spent
# more than half of `emass sim reproduce` measuring every tick label of every panel for each figure; these
# leave room for the titles, the axis labels and tick labels of up to 7 characters.
MARGINS = {
    (1, 2): dict(left=0.07, right=0.985, bottom=0.13, top=0.91, wspace=0.22),
    (2, 4): dict(left=0.045, right=0.99, bottom=0.08, top=0.88, wspace=0.3, hspace=0.42),
    (5, 2): dict(left=0.065, right=0.985, bottom=0.035, top=0.95, wspace=0.2, hspace=0.42),
}
# Titles at a fixed height above their panel (no panel has ticks on top): matplotlib otherwise measures the
# panel's tick labels at every draw to place its title.
_RC = {"axes.titley": 1.0}
_figures: dict[tuple[int, int], tuple[plt.Figure, np.ndarray]] = {}


def _subplots(rows: int, cols: int, figsize: tuple[float, float]) -> tuple[plt.Figure, np.ndarray]:
    """A figure with a rows x cols grid at fixed margins. The next plot of the same grid gets the same figure
    again, emptied: its panels and their ticks are reused (creating them was a third of the drawing)."""
    if (rows, cols) in _figures:
        fig, ax = _figures[rows, cols]
        for a in fig.axes:
            _empty(a)
        return fig, ax
    with plt.rc_context(_RC):
        fig, ax = plt.subplots(rows, cols, figsize=figsize)
    fig.subplots_adjust(**MARGINS[rows, cols])
    _figures[rows, cols] = (fig, ax)
    return fig, ax


def _empty(a: plt.Axes) -> None:
    """A panel as it was created: no data, legend, title or labels; colours, aspect and limits automatic."""
    for artist in [*a.lines, *a.collections, *a.texts]:
        artist.remove()
    legend = a.get_legend()
    if legend is not None:
        legend.remove()
    a.set_prop_cycle(None)
    a.set(title="", xlabel="", ylabel="", aspect="auto")
    a.relim()
    a.set_autoscale_on(True)


def close_all() -> None:
    """Close the reused figures (after the last plot)."""
    for fig, _ in _figures.values():
        plt.close(fig)
    _figures.clear()


def _thin(record: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    step = max(1, len(record["t_s"]) // MAX_POINTS)
    return {k: v[::step] for k, v in record.items()}


def _save(fig: plt.Figure, out: Path, name: str, written: list[str]) -> None:
    fig.savefig(out / name, dpi=DPI, pil_kwargs={"compress_level": 3})  # zlib 6: 1.5x the time, 7 % smaller
    written.append(name)


def force_profile(out: Path, model: Model, written: list[str]) -> None:
    t = model.tables
    fig, ax = _subplots(1, 2, (11, 4))
    z = np.linspace(-0.1, 0.1, 801)
    ax[0].plot(z * 1000, t.f(z))
    ax[0].set(xlabel="magnet offset from coil centre z (mm)", ylabel="f(z) (N/A)",
              title="Coil force per ampere on a +1 magnet (eq. 10)")
    ax[0].grid(True)
    d = np.linspace(model.cfg.geometry.magnet_length_m, 0.2, 400)
    ax[1].semilogy(d * 1000, t.repulsion(d))
    ax[1].set(xlabel="centre distance d (mm)", ylabel="F_r (N)", title="Magnet repulsion (like poles facing)")
    ax[1].grid(True, which="both")
    _save(fig, out, "force_profile.png", written)


def single(out: Path, res: RunResult, name: str, title: str, coils: tuple[int, ...],
           written: list[str]) -> None:
    """Figs. 9-14: currents, magnetic, friction, damping and total force, acceleration, velocity, position."""
    r = _thin(res.record)
    t = r["t_s"]
    fig, ax = _subplots(2, 4, (15, 6.5))
    ax = ax.ravel()
    for c in coils:
        ax[0].plot(t, r["currents_a"][:, c], label=f"coil {c + 1}")
    ax[0].legend(fontsize=7)
    panels = [("coil current (A)", None), ("magnetic force (N)", "f_coil1_n"),
              ("Coulomb friction force (N)", "f_friction1_n"), ("damping force (N)", "f_damping1_n"),
              ("total force (N)", None), ("acceleration (m/s^2)", "a1_m_s2"), ("velocity (m/s)", "v1_m_s"),
              ("position z (m)", "s1_m")]
    for k, (label, key) in enumerate(panels):
        if key:
            ax[k].plot(t, r[key])
        ax[k].set(title=label, xlabel="t (s)")
        ax[k].grid(True)
    ax[4].plot(t, r["f_coil1_n"] + r["f_friction1_n"] + r["f_damping1_n"])
    fig.suptitle(title)
    _save(fig, out, name, written)


def malfunction(out: Path, cfg: MechanismConfig, res: RunResult, number: int, law: str,
                written: list[str]) -> None:
    """Figs. 16-30: per-magnet coil currents and forces, accelerations, velocities, angles, CoG."""
    sc = SCENARIOS[number]
    r = _thin(res.record)
    t = r["t_s"]
    fig, ax = _subplots(5, 2, (12, 15))
    for j in range(2):
        for c in sc.coils[j]:
            ax[0, j].plot(t, np.abs(r["currents_a"][:, c]), label=f"{c + 1}")
        ax[0, j].set(title=f"magnet {j + 1}: |current| (A) of its Section 3.4 coils "
                     f"{sc.paper_coils[j][0]}..{sc.paper_coils[j][-1]}", xlabel="t (s)")
        ax[0, j].legend(fontsize=6, ncol=4)
        ax[1, j].plot(t, r[f"f_coil{j + 1}_n"], label="coils")
        ax[1, j].plot(t, r[f"f_repulsion{j + 1}_n"], label="repulsion")
        ax[1, j].set(title=f"magnet {j + 1}: forces (N)", xlabel="t (s)")
        ax[1, j].legend(fontsize=7)
        ax[2, j].plot(t, r[f"a{j + 1}_m_s2"])
        ax[2, j].set(title=f"magnet {j + 1}: acceleration (m/s^2)", xlabel="t (s)")
        ax[3, 0].plot(t, r[f"v{j + 1}_m_s"], label=f"magnet {j + 1}")
        ax[3, 1].plot(t, r[f"angle{j + 1}_deg"], label=f"magnet {j + 1}")
        ax[3, 1].axhline(sc.targets_deg[j], color="grey", ls=":", lw=0.8)
    ax[3, 0].set(title="velocities (m/s)", xlabel="t (s)")
    ax[3, 1].set(title="angular positions (deg)", xlabel="t (s)")
    ax[3, 0].legend(fontsize=7)
    ax[3, 1].legend(fontsize=7)
    # CoG (Figs. 18b, 22b, 26b, 30b), with the radius increase of eq. 7
    v = np.stack([r["v1_m_s"], r["v2_m_s"]], axis=-1)
    x, y = cog_xy_m(cfg, np.stack([r["angle1_deg"], r["angle2_deg"]], axis=-1), v)
    ax[4, 0].plot(t, x * 1000, label="x_c")
    ax[4, 0].plot(t, y * 1000, label="y_c")
    ax[4, 0].set(title="CoG coordinates (mm)", xlabel="t (s)")
    ax[4, 0].legend(fontsize=7)
    ax[4, 1].plot(x * 1000, y * 1000)
    ax[4, 1].plot([x[-1] * 1000], [y[-1] * 1000], "o")
    lim = 1.15 * max(7.0, float(np.max(np.abs(np.concatenate([x, y])))) * 1000)
    ax[4, 1].set(title="CoG path (mm)", xlabel="x_c (mm)", ylabel="y_c (mm)", aspect="equal",
                 xlim=(-lim, lim), ylim=(-lim, lim))
    for a in ax.ravel():
        a.grid(True)
    fig.suptitle(f"Malfunction of motor {sc.failed_motor} ({law})")
    _save(fig, out, f"malfunction_{number}_{law}.png", written)


PlotJob = tuple[str, tuple[Any, ...]]  # a plot function's name and its arguments but `written`


def run_job(name: str, args: tuple[Any, ...]) -> list[str]:
    """Draw one plot (``force_profile``, ``single`` or ``malfunction``); the names written."""
    plots: dict[str, Callable[..., None]] = {
        "force_profile": force_profile, "single": single, "malfunction": malfunction,
    }  # fmt: skip
    plot = plots[name]
    written: list[str] = []
    plot(*args, written)
    return written


def run_jobs(jobs: list[PlotJob]) -> list[str]:
    """Draw the plots here, one after the other (reusing one figure per grid); the names written."""
    try:
        return [name for job in jobs for name in run_job(*job)]
    finally:
        close_all()


def write_all(out: Path, model: Model, singles: dict[str, RunResult], paper_runs: dict[int, RunResult],
              improved_runs: dict[int, RunResult], machine_cfg: MechanismConfig) -> list[str]:
    """Every plot of the reproduction report, drawn here; the names written, in the report's order."""
    from .reproduce import plot_jobs

    return run_jobs(plot_jobs(out, model, singles, paper_runs, improved_runs, machine_cfg))
