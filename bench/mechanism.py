"""The mechanism's geometry and masses as the host needs them (paper Table 1, eqs. 1-2, ARCHITECTURE.md)."""

from __future__ import annotations

import math

RADIUS_M = 0.2  # radius of the magnets' circle (ARCHITECTURE.md: Table 1's "2 cm" is 0.2 m)
MAGNET_MASS_KG = 0.040  # m1 = m2 (Table 1)
NON_MOVING_MASS_KG = 2.5  # M, drone + stationary parts of the mechanism (Table 1)
COIL_COUNT = 32
COIL_PITCH_DEG = 360.0 / COIL_COUNT  # 11.25
MOTOR_ANGLES_DEG = {1: 0.0, 2: 90.0, 3: 180.0, 4: 270.0}  # motors I..IV


def cog_m(
    angle1_deg: float,
    angle2_deg: float,
    *,
    m1_kg: float = MAGNET_MASS_KG,
    m2_kg: float = MAGNET_MASS_KG,
    mass_kg: float = NON_MOVING_MASS_KG,
    radius_m: float = RADIUS_M,
) -> tuple[float, float]:
    """Centre of gravity (x_c, y_c) in metres, eqs. (1)-(2); angles from the y axis towards the x axis."""
    a = math.radians(angle1_deg)
    b = math.radians(angle2_deg)
    total = m1_kg + m2_kg + mass_kg
    x = (m1_kg * radius_m * math.sin(a) + m2_kg * radius_m * math.sin(b)) / total
    y = (m1_kg * radius_m * math.cos(a) + m2_kg * radius_m * math.cos(b)) / total
    return x, y


def magnet_xy_m(angle_deg: float, radius_m: float = RADIUS_M) -> tuple[float, float]:
    """Position of a magnet on the circle (x = r sin φ, y = r cos φ, the paper's convention)."""
    a = math.radians(angle_deg)
    return radius_m * math.sin(a), radius_m * math.cos(a)
