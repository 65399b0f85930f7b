"""The mechanism's geometry and centre of gravity, for every part (bench, physics, analysis).

Conventions (ARCHITECTURE.md): angles in degrees from the y axis (0 deg, motor I) towards the x axis
(90 deg, motor II); the magnets move on the circle of radius r (0.2 m: Table 1's "2 cm" contradicts its own
coil length). The CoG of eqs. 1-2:
    x_c = sum_j m_j r_j sin(phi_j) / (m_1 + m_2 + M),   y_c = sum_j m_j r_j cos(phi_j) / (m_1 + m_2 + M),
with r_j = r + r'(v_j) of eq. 7 for a moving magnet (the centrifugal force presses it outwards in the tube).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .config import MechanismConfig

MOTOR_ANGLES_DEG = {1: 0.0, 2: 90.0, 3: 180.0, 4: 270.0}
"""Motors I..IV (read from Table 2: a failed motor sends the magnets around the opposite one)."""


def cog_xy(angles_deg: np.ndarray | Sequence[float], magnet_mass_kg: float, radius_m: float | np.ndarray,
           total_mass_kg: float) -> np.ndarray:
    """(..., 2) CoG (x_c, y_c) in metres of eqs. 1-2 for angles (..., 2) of two equal magnets on radius
    ``radius_m`` (a scalar, or per magnet (..., 2) with eq. 7's increase)."""
    a = np.radians(np.asarray(angles_deg, float))
    k = magnet_mass_kg * np.asarray(radius_m, float) / total_mass_kg
    return np.stack([np.sum(k * np.sin(a), axis=-1), np.sum(k * np.cos(a), axis=-1)], axis=-1)


def radius_increase_m(cfg: MechanismConfig, velocity_m_s: np.ndarray | float) -> np.ndarray:
    """r' of eq. 7: (r_p - r_m) sin(gamma), gamma = atan(F_c / F_g), F_c = m v^2 / r (eqs. 4-5)."""
    g = cfg.geometry
    m = cfg.masses.magnet_mass_kg
    v = np.asarray(velocity_m_s, float)
    fc = m * v * v / g.radius_m
    fg = m * cfg.mechanics.gravity_m_s2
    return 0.5 * (g.tube_inner_diameter_m - g.magnet_diameter_m) * np.sin(np.arctan2(fc, fg))


def cog_xy_m(cfg: MechanismConfig, angles_deg: Sequence[float] | np.ndarray,
             velocities_m_s: Sequence[float] | np.ndarray | None = None,
             total_mass_kg: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """CoG (x_c, y_c) of eqs. 1-2 for a mechanism config, each magnet on radius r + r' (eq. 7) when its
    velocity is given. Broadcasts over leading axes of ``angles_deg`` (..., 2)."""
    r: float | np.ndarray = cfg.geometry.radius_m
    if velocities_m_s is not None:
        r = r + radius_increase_m(cfg, velocities_m_s)
    total = cfg.total_mass_kg if total_mass_kg is None else total_mass_kg
    xy = cog_xy(angles_deg, cfg.masses.magnet_mass_kg, r, total)
    return xy[..., 0], xy[..., 1]


def magnet_xy_m(angle_deg: float, radius_m: float) -> tuple[float, float]:
    """Position of a magnet on the circle (x = r sin phi, y = r cos phi)."""
    a = np.radians(angle_deg)
    return float(radius_m * np.sin(a)), float(radius_m * np.cos(a))
