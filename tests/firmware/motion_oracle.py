"""Test oracle: the firmware's motion model (eq. 3) in floating point, from the physics' force tables.

An independent implementation of what firmware_arduino/core/fw_force_tables.h and the estimator's model
compute in fixed point (gen_force_tables.py generates the tables from the same physics), so that
test_force_tables.py can check the firmware's integer tables and steps against it.
"""

from __future__ import annotations

import math


def signed_diff_deg(a_deg: float, b_deg: float) -> float:
    """Shortest signed arc a - b in (-180, 180]."""
    d = math.fmod(a_deg - b_deg, 360.0)
    if d > 180.0:
        d -= 360.0
    elif d <= -180.0:
        d += 360.0
    return d


class PhysicsMotionModel:
    """The firmware's view of the mechanism: force tables f(z) and F_r(d), Coulomb friction and damping.

    Eq. 3 of the paper without the stick-slip subtleties: m a = Σ_c p·i_c·f(z_c) ± F_r(d) − b v, with the
    Coulomb limit μ·N (N from gravity and the centrifugal force, eqs. 4-6) applied by the estimator. The
    tables are the physics' (``emass.sim_backend.physics.forces``); the model uses the *nominal*
    parameters, never the plant's true state.
    """

    def __init__(self, mechanism: object) -> None:
        from emass.sim_backend.physics.forces import force_tables

        cfg = mechanism
        g = cfg.geometry  # type: ignore[attr-defined]
        t = force_tables(g)
        self._f = [float(x) for x in t.f_n_per_a]
        self._z0, self._dz = float(t.z0_m), float(t.dz_m)
        self._fr = [float(x) for x in t.repulsion_n]
        self._d0, self._dd = float(t.d0_m), float(t.dd_m)
        self._r = float(g.radius_m)
        self._pitch = 360.0 / int(g.n_coils)
        self._support_deg = math.degrees(float(t.support_m) / self._r)
        mech = cfg.mechanics  # type: ignore[attr-defined]
        self._m = float(cfg.masses.magnet_mass_kg)  # type: ignore[attr-defined]
        self._scale = float(mech.force_scale)
        self._mu = float(mech.friction_coefficient)
        self._b = float(mech.damping_n_s_per_m)
        self._gravity = float(mech.gravity_m_s2)
        self._k = math.degrees(1.0 / self._r)  # m/s² -> deg/s²

    @staticmethod
    def _lookup(table: list[float], x0: float, dx: float, x: float) -> float:
        u = (x - x0) / dx
        if u <= 0.0:
            return table[0]
        n = len(table) - 1
        if u >= n:
            return table[n]
        i = int(u)
        frac = u - i
        return table[i] + (table[i + 1] - table[i]) * frac

    def coil_force_n(self, angle_deg: float, polarity: int, coil_currents_a: list[float]) -> float:
        f = 0.0
        for c, current in enumerate(coil_currents_a):
            if current == 0.0:
                continue
            dz_deg = signed_diff_deg(angle_deg, c * self._pitch)
            if abs(dz_deg) > self._support_deg:
                continue
            z_m = math.radians(dz_deg) * self._r
            f += polarity * current * self._lookup(self._f, self._z0, self._dz, z_m)
        return f * self._scale

    def accelerations(self, angles_deg: tuple[float, float], velocities_deg_s: tuple[float, float],
                      coil_currents_a: list[float]) -> tuple[tuple[float, float], tuple[float, float]]:
        d_deg = signed_diff_deg(angles_deg[1], angles_deg[0])
        d_m = abs(math.radians(d_deg)) * self._r
        d_max = self._d0 + self._dd * (len(self._fr) - 1)
        rep = self._lookup(self._fr, self._d0, self._dd, d_m) if d_m < d_max else 0.0
        push = (-1.0 if d_deg > 0 else 1.0)  # magnet 1 is pushed away from magnet 2, and vice versa
        acc: list[float] = []
        lim: list[float] = []
        for j in range(2):
            v_m_s = math.radians(velocities_deg_s[j]) * self._r
            f = self.coil_force_n(angles_deg[j], POLARITIES[j], coil_currents_a)
            f += rep * (push if j == 0 else -push)
            f -= self._b * v_m_s
            normal = self._m * math.hypot(self._gravity, v_m_s * v_m_s / self._r)
            acc.append(f / self._m * self._k)
            lim.append(self._mu * normal / self._m * self._k)
        return (acc[0], acc[1]), (lim[0], lim[1])


POLARITIES = (1, -1)
"""Magnet polarities (ARCHITECTURE.md): magnet 1 +1, magnet 2 −1."""
