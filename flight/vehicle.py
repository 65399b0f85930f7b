"""The S500 quadrotor carrying E-MASS: geometry, propulsion, and the mass properties from the magnets.

Frame and numbering follow the paper (ARCHITECTURE.md, Fig. 8): body x at 90 deg, y at 0 deg, z up; motor
I..IV at 0, 90, 180, 270 deg from the y axis towards x, so motor k sits at L (sin t_k, cos t_k, 0) -- a "+"
layout in the paper's axes. Opposite motors turn the same way (I, III: yaw-moment sign +1; II, IV: -1).

Sources of the numbers (none is in the paper, which gives only Table 1's masses):

* Arm length L = 0.24 m: the Holybro S500 V2 frame's 480 mm motor-to-motor wheelbase, halved.
* Propulsion and the bare drone's inertia: PX4's Gazebo model of the Holybro X500 (500 mm class, the same
  2.0 kg as Table 1's "mass of drone (with battery pack)"), PX4-Autopilot
  ``Tools/simulation/gz/models/x500/model.sdf``: ``motorConstant`` 8.54858e-06 N/(rad/s)^2,
  ``momentConstant`` 0.016 m, ``maxRotVelocity`` 1000 rad/s (8.55 N a rotor), ``timeConstantUp`` 0.0125 s,
  ``rotorDragCoefficient`` 8.06428e-05 N/(rad/s * m/s), base link ixx = iyy = 0.021667, izz = 0.04 kg m^2.
  The S500's own motors (2216-class, 10-inch props) are not in that file; the largest rotor thrust is the
  figure the three-rotor hover depends on most, so it is a parameter (``max_thrust_n``).
* E-MASS (Table 1 via the physics config): coils and tube 0.5 kg as a thin ring of radius r, two 40 g
  magnets as point masses on it; all in the plane of the CoG (no products of inertia with z).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from emass.sim_backend.physics.config import MOTOR_DEG, MechanismConfig, load_config
from emass.sim_backend.physics.plant import cog_xy_m

MOTORS: tuple[str, ...] = ("I", "II", "III", "IV")
OPPOSITE: dict[str, str] = {"I": "III", "II": "IV", "III": "I", "IV": "II"}
# yaw-moment sign of each rotor (RotorPy's rotor_directions): opposite rotors turn the same way
ROTOR_DIRECTIONS: dict[str, int] = {"I": 1, "II": -1, "III": 1, "IV": -1}


@dataclass(frozen=True)
class S500:
    """The airframe and propulsion; masses come from the mechanism config (Table 1)."""

    arm_m: float = 0.24                       # Holybro S500 V2: 480 mm wheelbase / 2
    k_eta_n_per_rad2_s2: float = 8.54858e-06  # thrust = k_eta w^2 (PX4 x500 motorConstant)
    moment_constant_m: float = 0.016          # yaw moment / thrust (PX4 x500 momentConstant)
    rotor_speed_max_rad_s: float = 1000.0     # PX4 x500 maxRotVelocity
    motor_time_constant_s: float = 0.0125     # PX4 x500 timeConstantUp
    rotor_drag_k_d: float = 8.06428e-05       # H = -w k_d v_hub (PX4 x500 rotorDragCoefficient; RotorPy k_d)
    drone_inertia_kg_m2: tuple[float, float, float] = (0.021667, 0.021667, 0.04)  # PX4 x500 base link
    gravity_m_s2: float = 9.81

    @property
    def k_m_nm_per_rad2_s2(self) -> float:
        """Yaw moment coefficient: k_m = k_eta * momentConstant."""
        return self.k_eta_n_per_rad2_s2 * self.moment_constant_m

    @property
    def max_thrust_n(self) -> float:
        """The largest thrust of one rotor, k_eta w_max^2."""
        return self.k_eta_n_per_rad2_s2 * self.rotor_speed_max_rad_s ** 2

    def with_max_thrust(self, max_thrust_n: float) -> S500:
        """The same airframe with a stronger or weaker motor (w_max scaled, k_eta kept)."""
        return replace(self, rotor_speed_max_rad_s=math.sqrt(max_thrust_n / self.k_eta_n_per_rad2_s2))

    def rotor_xy_m(self, motor: str) -> np.ndarray:
        """Position of rotor ``motor`` about the geometric centre (paper axes)."""
        t = math.radians(MOTOR_DEG[motor])
        return np.array([self.arm_m * math.sin(t), self.arm_m * math.cos(t)])


@dataclass(frozen=True)
class MassProperties:
    """Total mass, CoG (x, y) about the geometric centre and inertia tensor about the CoG (body axes)."""

    mass_kg: float
    cog_m: np.ndarray
    inertia_kg_m2: np.ndarray


def magnet_angles_for_shift(cfg: MechanismConfig, motor: str) -> tuple[float, float]:
    """Table 2's magnet targets for a failure of ``motor`` (from the physics config's scenarios)."""
    from emass.sim_backend.physics.config import SCENARIOS

    for sc in SCENARIOS.values():
        if sc.failed_motor == motor:
            return sc.targets_deg
    raise KeyError(motor)


def mass_properties(cfg: MechanismConfig, angles_deg: Sequence[float],
                    vehicle: S500 | None = None) -> MassProperties:
    """Mass, CoG (eqs. 1-2 through ``cog_xy_m``) and inertia about the CoG for the magnets at ``angles_deg``.

    Inertia about the geometric centre: the drone's (PX4 x500), the coil ring's (m r^2 about z, m r^2 / 2
    about x and y) and the magnets' as points; then moved to the CoG by the parallel-axis theorem,
    J_cog = J_o - m_tot (|c|^2 1 - c c^T)."""
    v = vehicle or S500()
    m_tot = cfg.total_mass_kg
    x, y = cog_xy_m(cfg, np.asarray(angles_deg, float))
    c = np.array([float(x), float(y), 0.0])
    r = cfg.geometry.radius_m
    j = np.diag(np.asarray(v.drone_inertia_kg_m2, float))
    ring = cfg.masses.coils_and_tube_mass_kg
    j = j + np.diag([ring * r * r / 2.0, ring * r * r / 2.0, ring * r * r])
    for a in np.radians(np.asarray(angles_deg, float)):
        p = np.array([r * math.sin(a), r * math.cos(a), 0.0])
        j = j + cfg.masses.magnet_mass_kg * (p @ p * np.eye(3) - np.outer(p, p))
    j = j - m_tot * (c @ c * np.eye(3) - np.outer(c, c))
    return MassProperties(m_tot, c[:2], j)


def default_config() -> MechanismConfig:
    """The physics config (Table 1), the one source of the masses and the magnets' radius."""
    return load_config()
