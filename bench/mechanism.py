"""The mechanism's geometry and masses as the host needs them: Table 1's values (the physics config's
defaults, sim_backend/physics/config.py) and the CoG of eqs. 1-2 (sim_backend/physics/geometry.py)."""

from __future__ import annotations

from emass.protocol.messages import COIL_COUNT
from emass.sim_backend.physics import geometry
from emass.sim_backend.physics.config import Geometry, Masses
from emass.sim_backend.physics.geometry import MOTOR_ANGLES_DEG, cog_xy

RADIUS_M = Geometry().radius_m
MAGNET_MASS_KG = Masses().magnet_mass_kg  # m1 = m2
NON_MOVING_MASS_KG = Masses().non_moving_mass_kg  # M, drone + stationary parts of the mechanism
COIL_PITCH_DEG = 360.0 / COIL_COUNT

__all__ = ["COIL_COUNT", "COIL_PITCH_DEG", "MAGNET_MASS_KG", "MOTOR_ANGLES_DEG", "NON_MOVING_MASS_KG",
           "RADIUS_M", "cog_m", "magnet_xy_m"]


def cog_m(angle1_deg: float, angle2_deg: float, *, mass_kg: float = NON_MOVING_MASS_KG,
          radius_m: float = RADIUS_M, magnet_mass_kg: float = MAGNET_MASS_KG) -> tuple[float, float]:
    """Centre of gravity (x_c, y_c) in metres of eqs. 1-2 for two equal magnets."""
    x, y = cog_xy((angle1_deg, angle2_deg), magnet_mass_kg, radius_m, 2.0 * magnet_mass_kg + mass_kg)
    return float(x), float(y)


def magnet_xy_m(angle_deg: float, radius_m: float = RADIUS_M) -> tuple[float, float]:
    """Position of a magnet on the circle (x = r sin phi, y = r cos phi)."""
    return geometry.magnet_xy_m(angle_deg, radius_m)
