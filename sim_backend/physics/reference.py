"""A plain ``scipy.integrate.solve_ivp`` implementation of the same model, for cross-checks and the benchmark.

Same equations as the C kernel (eq. 3 with eqs. 4-7, eq. 10 with the tables of forces.py, repulsion from both
arcs, the eq. 11-13 laws written out again in numpy), but the Coulomb term is the regularised
mu F_N tanh(v / v_eps) that an ODE solver needs (a true stick phase cannot be represented), and the solver is
adaptive (RK45). As in the kernel (and in a digital controller), the law is sampled every
``simulation.dt_s`` and its currents held in between, so solve_ivp integrates one control period per call:
integrated across the law's discontinuities it stalls when a magnet chatters on the dead band's edge.
Only the `paper` coupling with the ideal current source is implemented here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from emass.protocol.errors import ConfigError
from scipy.integrate import solve_ivp

from .config import MechanismConfig
from .dynamics import SETTLE_WINDOW_S, LawSpec
from .forces import tables_for_config


@dataclass
class ReferenceResult:
    t_s: np.ndarray
    s_m: np.ndarray          # (n, n_magnets)
    v_m_s: np.ndarray
    settle_s: tuple[float | None, ...]
    final_deg: tuple[float, ...]
    n_rhs: int


def _wrap(x: np.ndarray | float, period: float) -> np.ndarray:
    return (np.asarray(x) + 0.5 * period) % period - 0.5 * period


def simulate_reference(cfg: MechanismConfig, law: LawSpec, duration_s: float, *, n_magnets: int = 2,
                       initial_deg: Sequence[float] | None = None, v_eps_m_s: float = 1e-4,
                       rtol: float = 1e-6, max_step_s: float = 1e-3) -> ReferenceResult:
    """Integrate the model with solve_ivp; ``law.kind`` must be eq11, eq12 or eq13."""
    if law.kind not in ("eq11", "eq12", "eq13"):
        raise ConfigError(f"reference model implements eq11/eq12/eq13, not {law.kind!r}")
    g = cfg.geometry
    tab = tables_for_config(cfg)
    r = g.radius_m
    circ = g.circumference_m
    pitch = circ / g.n_coils
    m = cfg.masses.magnet_mass_kg
    mech = cfg.mechanics
    mu, b, grav = mech.friction_coefficient, mech.damping_n_s_per_m, mech.gravity_m_s2
    scale = cfg.mechanics.force_scale
    clearance = 0.5 * (g.tube_inner_diameter_m - g.magnet_diameter_m)
    i_max = cfg.drive.max_current_a
    delta = math.radians(cfg.dead_band_deg) * r
    init = tuple(initial_deg) if initial_deg is not None else cfg.mechanics.initial_deg
    sets = [np.array(law.coil_sets[j], dtype=int) for j in range(n_magnets)]
    centres = [c * pitch for c in sets]
    targets = [math.radians(law.targets_deg[j]) * r for j in range(n_magnets)]
    zt = tab.z0_m + tab.dz_m * np.arange(len(tab.f_n_per_a))
    dtab = tab.d0_m + tab.dd_m * np.arange(len(tab.repulsion_n))
    counter = [0]

    def currents(j: int, s: float) -> np.ndarray:
        ec = _wrap(s - centres[j], circ)
        if law.kind == "eq11":                                    # eq. 11
            on = ec < 0
        elif law.kind == "eq12":                                  # eq. 12
            on = (ec < -delta) | (ec > delta)
        else:                                                     # eq. 13
            ed = _wrap(s - targets[j], circ)
            on = ((ec < 0) & (ed < -delta)) | ((ec > 0) & (ed > delta))
        return np.where(on, i_max, 0.0)

    def rhs(_t: float, y: np.ndarray, held: list[np.ndarray]) -> np.ndarray:
        counter[0] += 1
        out = np.empty_like(y)
        s_all = y[0::2]
        fr = np.zeros(n_magnets)
        if n_magnets == 2:
            dfwd = (s_all[1] - s_all[0]) % circ
            dback = circ - dfwd
            fr[0] = (np.interp(dback, dtab, tab.repulsion_n, right=0.0)
                     - np.interp(dfwd, dtab, tab.repulsion_n, right=0.0))
            fr[1] = -fr[0]
        for j in range(n_magnets):
            s, v = y[2 * j], y[2 * j + 1]
            z = _wrap(s - centres[j], circ)
            fcoil = scale * float(np.dot(held[j], np.interp(z, zt, tab.f_n_per_a, left=0.0, right=0.0)))
            fg = m * grav
            fc = m * v * v / r
            rp = clearance * math.sin(math.atan2(fc, fg))        # eq. 7
            fc = m * v * v / (r + rp)                            # eq. 5
            fn = math.hypot(fg, fc)                              # eq. 6
            acc = (fcoil + fr[j] - mu * fn * math.tanh(v / v_eps_m_s) - b * v) / m   # eq. 3
            out[2 * j] = v
            out[2 * j + 1] = acc
        return out

    y = np.zeros(2 * n_magnets)
    for j in range(n_magnets):
        y[2 * j] = math.radians(init[j]) * r
    h = cfg.simulation.dt_s
    n_periods = int(round(duration_s / h))
    ts = [0.0]
    ys = [y.copy()]
    for k in range(n_periods):
        held = [currents(j, y[2 * j]) for j in range(n_magnets)]  # the law, sampled (zero-order hold)
        sol = solve_ivp(rhs, (k * h, (k + 1) * h), y, method="RK45", rtol=rtol, atol=1e-9,
                        max_step=max_step_s, args=(held,))
        y = sol.y[:, -1]
        ts.append((k + 1) * h)
        ys.append(y.copy())
    t = np.array(ts)
    yy = np.array(ys).T
    s_m = yy[0::2].T
    v = yy[1::2].T
    settle: list[float | None] = []
    tol = cfg.simulation.settle_tolerance_m
    for j in range(n_magnets):
        e = np.abs(_wrap(s_m[:, j] - targets[j], circ))
        out_idx = np.nonzero(e > tol)[0]
        if len(out_idx) == 0:
            settle.append(0.0)
            continue
        k = out_idx[-1]
        if k + 1 < len(t):
            w = (e[k] - tol) / (e[k] - e[k + 1])
            ts = float(t[k] + w * (t[k + 1] - t[k]))
        else:
            ts = float(t[k])
        settle.append(ts if duration_s - ts >= SETTLE_WINDOW_S else None)
    final = tuple(math.degrees(s_m[-1, j] / r) % 360.0 for j in range(n_magnets))
    return ReferenceResult(t, s_m, v, tuple(settle), final, counter[0])
