"""Coil force profile f(z) of eq. 10 and magnet-magnet repulsion F_r(d), derived from Table 1's geometry.

Physical model (coaxial filaments, exact elliptic-integral formulas; the coil's curvature is neglected, as in
the paper's FEM model of Section 3.1.1):

* the axially magnetised magnet (remanence B_r, radius R_m, length L_m) is its equivalent surface current,
  a sheet of K = B_r / mu0 ampere per metre on its side, split into ``magnet_filaments`` loops;
* the coil is ``coil_turns`` loops of radius (inner diameter + wire diameter) / 2, evenly spread over
  turns x wire diameter (a single layer), each carrying the coil current;
* the axial force between two coaxial loops is I1 I2 dM/dh with the Maxwell mutual inductance
  M = mu0 sqrt(ab) [(2/k - k) K(k) - (2/k) E(k)], k^2 = 4ab / ((a+b)^2 + h^2).

``f(z)`` is the force on a polarity +1 magnet per ampere of positive coil current, z = magnet centre minus
coil centre along the tube: odd in z, negative for z > 0 (a positive current pulls the magnet to the coil
centre, Section 3.1.1). ``F_r(d)`` is the repulsion between two like-poles-facing magnets whose centres are d
apart (contact at d = L_m), positive = apart. Both are tabulated once per geometry (about 0.2 s) and
interpolated linearly; the tables are cached in-process and on disk (``$EMASS_CACHE_DIR``, default
``~/.cache/emass``, as the C kernel: a ``.npz`` named by a hash of the geometry, this file and the scipy
version), so that a process that finds them there imports neither scipy nor spends the 0.2 s (the
simulated device's start, ``emass run --port sim://``): the arrays loaded are the ones computed, bit for
bit. The self-inductance of a coil (for the RL option, eq. 9) comes from the same mutual-inductance formula.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from emass.protocol.errors import ConfigError

from .config import MU0, Geometry, MechanismConfig
from .kernel import cache_dir

FORCE_TABLE_STEP_M = 0.00025
REPULSION_TABLE_STEP_M = 0.0005


def loop_mutual_inductance(a: np.ndarray | float, b: np.ndarray | float, h: np.ndarray | float) -> np.ndarray:
    """Mutual inductance (H) of two coaxial circular loops of radii a, b whose planes are h apart."""
    a, b, h = np.asarray(a, float), np.asarray(b, float), np.asarray(h, float)
    m = 4.0 * a * b / ((a + b) ** 2 + h**2)
    k = np.sqrt(m)
    from scipy.special import ellipe, ellipk  # here: a process that finds the tables cached needs no scipy

    return MU0 * np.sqrt(a * b) * ((2.0 / k - k) * ellipk(m) - (2.0 / k) * ellipe(m))


def loop_axial_force(a: np.ndarray | float, b: np.ndarray | float, h: np.ndarray | float) -> np.ndarray:
    """dM/dh (N/A^2): axial force on loop b (at +h from loop a) for unit currents in the same sense.

    Negative for h > 0: parallel currents attract. Derivative of :func:`loop_mutual_inductance` in closed
    form, dM/dh = -mu0 h k / (4 sqrt(ab)) [(2 - k^2) / (1 - k^2) E(k) - 2 K(k)].
    """
    a, b, h = np.asarray(a, float), np.asarray(b, float), np.asarray(h, float)
    m = 4.0 * a * b / ((a + b) ** 2 + h**2)
    k = np.sqrt(m)
    from scipy.special import ellipe, ellipk

    return -MU0 * h * k / (4.0 * np.sqrt(a * b)) * ((2.0 - m) / (1.0 - m) * ellipe(m) - 2.0 * ellipk(m))


def _magnet_filaments(g: Geometry, n: int) -> tuple[np.ndarray, float]:
    """Axial positions (about the magnet centre) and current (A) of the magnet's equivalent loops."""
    sheet_a_per_m = g.magnet_remanence_t / MU0
    z = (np.arange(n) + 0.5) / n * g.magnet_length_m - 0.5 * g.magnet_length_m
    return z, sheet_a_per_m * g.magnet_length_m / n


def _coil_filaments(g: Geometry) -> np.ndarray:
    winding_length = g.coil_turns * g.wire_diameter_m
    return (np.arange(g.coil_turns) + 0.5) / g.coil_turns * winding_length - 0.5 * winding_length


def coil_force_per_amp(g: Geometry, z_m: np.ndarray, magnet_filaments: int = 60) -> np.ndarray:
    """f(z) of eq. 10 (N/A) computed directly from the filament model (no table)."""
    z_m = np.atleast_1d(np.asarray(z_m, float))
    zc = _coil_filaments(g)
    zm, i_mag = _magnet_filaments(g, magnet_filaments)
    a = g.coil_winding_radius_m
    b = 0.5 * g.magnet_diameter_m
    # h = position of a magnet loop minus position of a coil loop, for every pair and every z.
    h = z_m[:, None, None] + zm[None, None, :] - zc[None, :, None]
    return i_mag * loop_axial_force(a, b, h).sum(axis=(1, 2))


def repulsion_force(g: Geometry, d_m: np.ndarray, magnet_filaments: int = 40) -> np.ndarray:
    """F_r(d) (N, positive = apart) of two like-poles-facing magnets with centres d apart (d >= L_m)."""
    d_m = np.atleast_1d(np.asarray(d_m, float))
    zm, i_mag = _magnet_filaments(g, magnet_filaments)
    b = 0.5 * g.magnet_diameter_m
    h = d_m[:, None, None] + zm[None, None, :] - zm[None, :, None]
    # Opposite magnetisation = opposite sheet currents: the attraction formula with a minus sign.
    return -i_mag * i_mag * loop_axial_force(b, b, h).sum(axis=(1, 2))


def coil_self_inductance_h(g: Geometry) -> float:
    """Self-inductance of one coil: sum of the loops' mutual inductances plus each loop's own (thin wire).
    Cached like the force tables (in-process and on disk), the value computed bit for bit."""
    return _self_inductance((g.coil_winding_radius_m, g.coil_turns, g.wire_diameter_m), g)


@functools.lru_cache(maxsize=8)
def _self_inductance(key: tuple[float, ...], g: Geometry) -> float:
    path = _cache_path("coil_inductance", key)
    try:
        with np.load(path, allow_pickle=False) as data:
            return float(data["inductance_h"])
    except (OSError, KeyError, ValueError):
        pass
    value = _compute_self_inductance(g)
    _save_npz(path, {"inductance_h": np.float64(value)})
    return value


def _compute_self_inductance(g: Geometry) -> float:
    zc = _coil_filaments(g)
    a = g.coil_winding_radius_m
    rho = 0.5 * g.wire_diameter_m
    h = zc[:, None] - zc[None, :]
    off = ~np.eye(len(zc), dtype=bool)
    mutual = float(loop_mutual_inductance(a, a, h[off]).sum())
    own = len(zc) * MU0 * a * (math.log(8.0 * a / rho) - 1.75)
    return mutual + own


def coil_resistance_ohm(g: Geometry, resistivity_ohm_m: float) -> float:
    """DC resistance of one coil from its wire length (turns x 2 pi r) and cross-section."""
    length = g.coil_turns * 2.0 * math.pi * g.coil_winding_radius_m
    return resistivity_ohm_m * length / (math.pi * (0.5 * g.wire_diameter_m) ** 2)


def coil_heat_capacity_j_per_k(g: Geometry) -> float:
    """Heat capacity of one coil's copper (8960 kg/m^3, 385 J/(kg K))."""
    length = g.coil_turns * 2.0 * math.pi * g.coil_winding_radius_m
    return 8960.0 * 385.0 * length * math.pi * (0.5 * g.wire_diameter_m) ** 2


@dataclass(frozen=True)
class ForceTables:
    """Uniformly tabulated f(z) (odd, on [-z_max, z_max]) and F_r(d) (on [L_m, d_max])."""

    z0_m: float
    dz_m: float
    f_n_per_a: np.ndarray
    d0_m: float
    dd_m: float
    repulsion_n: np.ndarray
    support_m: float

    @property
    def peak_n_per_a(self) -> float:
        return float(np.max(np.abs(self.f_n_per_a)))

    @property
    def peak_offset_m(self) -> float:
        """|z| where |f| peaks."""
        z = self.z0_m + self.dz_m * np.arange(len(self.f_n_per_a))
        return float(abs(z[int(np.argmax(np.abs(self.f_n_per_a)))]))

    def f(self, z_m: np.ndarray | float) -> np.ndarray:
        """f(z) interpolated, zero outside the support."""
        z = np.asarray(z_m, float)
        zt = self.z0_m + self.dz_m * np.arange(len(self.f_n_per_a))
        return np.interp(z, zt, self.f_n_per_a, left=0.0, right=0.0)

    def repulsion(self, d_m: np.ndarray | float) -> np.ndarray:
        """F_r(d) interpolated; held at the contact value below L_m, zero beyond the table."""
        d = np.asarray(d_m, float)
        dt = self.d0_m + self.dd_m * np.arange(len(self.repulsion_n))
        return np.interp(d, dt, self.repulsion_n, left=float(self.repulsion_n[0]), right=0.0)


def _tables_key(g: Geometry) -> tuple[float, ...]:
    return (g.coil_winding_radius_m, g.coil_turns, g.wire_diameter_m, g.magnet_diameter_m, g.magnet_length_m,
            g.magnet_remanence_t, g.radius_m)


def _cache_path(kind: str, key: tuple[float, ...]) -> Path:
    """The cache file of ``kind`` for ``key``: named by the key, the table steps, this source and scipy."""
    h = hashlib.sha256(repr((kind, key, FORCE_TABLE_STEP_M, REPULSION_TABLE_STEP_M)).encode())
    h.update(Path(__file__).read_bytes())
    try:
        h.update(importlib.metadata.version("scipy").encode())
    except importlib.metadata.PackageNotFoundError:
        pass
    return cache_dir() / f"{kind}_{h.hexdigest()[:16]}.npz"


def _tables_cache_path(key: tuple[float, ...]) -> Path:
    return _cache_path("force_tables", key)


_TABLE_FIELDS = ("z0_m", "dz_m", "f_n_per_a", "d0_m", "dd_m", "repulsion_n", "support_m")


def _load_tables(path: Path) -> ForceTables | None:
    try:
        with np.load(path, allow_pickle=False) as data:
            v = {name: data[name] for name in _TABLE_FIELDS}
    except (OSError, KeyError, ValueError):
        return None  # absent or unreadable: computed again
    scalars = {k: float(x) for k, x in v.items() if x.ndim == 0}
    return ForceTables(**scalars, f_n_per_a=v["f_n_per_a"], repulsion_n=v["repulsion_n"])


def _save_tables(path: Path, t: ForceTables) -> None:
    _save_npz(path, {name: getattr(t, name) for name in _TABLE_FIELDS})


def _save_npz(path: Path, arrays: dict[str, Any]) -> None:
    """Write atomically (a temporary file renamed), so that concurrent processes never read half a file."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.stem, suffix=".tmp.npz")
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
    except OSError:
        pass  # a read-only cache only costs the next process the computation


@functools.lru_cache(maxsize=8)
def _build_tables(key: tuple[float, ...], g: Geometry) -> ForceTables:
    path = _tables_cache_path(key)
    cached = _load_tables(path)
    if cached is not None:
        return cached
    tables = _compute_tables(g)
    _save_tables(path, tables)
    return tables


def _compute_tables(g: Geometry) -> ForceTables:
    z_max = 4.0 * g.coil_length_m
    n = 2 * int(round(z_max / FORCE_TABLE_STEP_M)) + 1  # odd: z = 0 is a node
    z = np.linspace(-z_max, z_max, n)
    half = coil_force_per_amp(g, z[n // 2:])
    f = np.concatenate([-half[:0:-1], half])  # exactly odd: f(-z) = -f(z)
    # Support: where |f| falls below 1e-3 of its peak (the tail is ~ 1/z^4, a dipole in a gradient).
    above = np.nonzero(np.abs(f) > 1e-3 * np.max(np.abs(f)))[0]
    support = float(max(abs(z[above[0]]), abs(z[above[-1]])))
    f = np.where(np.abs(z) <= support, f, 0.0)
    d_max = 0.5 * g.circumference_m + g.magnet_length_m
    nd = int(round((d_max - g.magnet_length_m) / REPULSION_TABLE_STEP_M)) + 1
    d = np.linspace(g.magnet_length_m, d_max, nd)
    fr = repulsion_force(g, d)
    return ForceTables(float(z[0]), float(z[1] - z[0]), f, float(d[0]), float(d[1] - d[0]), fr, support)


def _read_csv(path: str, columns: tuple[str, str]) -> tuple[np.ndarray, np.ndarray]:
    """Two named columns of a CSV file with a header row, sorted and checked."""
    import csv

    try:
        with open(path, newline="") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as exc:
        raise ConfigError(f"force table {path}: {exc}") from exc
    if not rows or any(c not in rows[0] for c in columns):
        raise ConfigError(f"force table {path}: needs a header with columns {', '.join(columns)}")
    try:
        x = np.array([float(r[columns[0]]) for r in rows])
        y = np.array([float(r[columns[1]]) for r in rows])
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"force table {path}: non-numeric value ({exc})") from exc
    if len(x) < 4 or not np.all(np.isfinite(x)) or not np.all(np.isfinite(y)):
        raise ConfigError(f"force table {path}: needs at least 4 finite rows")
    order = np.argsort(x)
    x, y = x[order], y[order]
    if np.any(np.diff(x) <= 0):
        raise ConfigError(f"force table {path}: repeated {columns[0]} values")
    return x, y


def tables_from_csv(g: Geometry, coil_profile_csv: str = "", repulsion_csv: str = "") -> ForceTables:
    """Tables with f(z) and/or F_r(d) taken from CSV files (the others from the filament model), resampled
    onto the uniform grids the integrator needs. A profile given for z >= 0 only is mirrored (f is odd)."""
    base = force_tables(g)
    z0, dz, f, support = base.z0_m, base.dz_m, base.f_n_per_a, base.support_m
    if coil_profile_csv:
        z, fz = _read_csv(coil_profile_csv, ("z_m", "f_n_per_a"))
        if z[0] >= 0:
            z, fz = np.concatenate([-z[::-1], z]), np.concatenate([-fz[::-1], fz])
            z, idx = np.unique(z, return_index=True)
            fz = fz[idx]
        z_max = min(abs(z[0]), abs(z[-1]))
        n = 2 * int(round(z_max / FORCE_TABLE_STEP_M)) + 1
        grid = np.linspace(-z_max, z_max, n)
        f = np.interp(grid, z, fz)
        above = np.nonzero(np.abs(f) > 1e-3 * np.max(np.abs(f)))[0]
        support = float(max(abs(grid[above[0]]), abs(grid[above[-1]])))
        z0, dz = float(grid[0]), float(grid[1] - grid[0])
    d0, dd, fr = base.d0_m, base.dd_m, base.repulsion_n
    if repulsion_csv:
        d, fd = _read_csv(repulsion_csv, ("d_m", "force_n"))
        nd = int(round((d[-1] - d[0]) / REPULSION_TABLE_STEP_M)) + 1
        grid = np.linspace(d[0], d[-1], nd)
        fr = np.interp(grid, d, fd)
        d0, dd = float(grid[0]), float(grid[1] - grid[0])
    return ForceTables(z0, dz, f, d0, dd, fr, support)


def tables_for_config(cfg: MechanismConfig) -> ForceTables:
    """The force tables a config asks for: the filament model, or its ``[forces]`` CSV files."""
    fc = cfg.forces
    if fc.coil_profile_csv or fc.repulsion_csv:
        return tables_from_csv(cfg.geometry, fc.coil_profile_csv, fc.repulsion_csv)
    return force_tables(cfg.geometry)


def force_tables(g: Geometry) -> ForceTables:
    """The (cached) force tables of geometry ``g``."""
    if g.magnet_diameter_m / 2 >= g.coil_winding_radius_m:
        raise ConfigError("config key geometry.magnet_diameter_m: the magnet does not fit in the coil")
    return _build_tables(_tables_key(g), g)
