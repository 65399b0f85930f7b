"""Independent oracle (numpy, whole arrays) of the plant's sensor models in ``physics/plant.c``: the 32
optical gates and the hanging prototype's tilt seen by an IMU. Tests only.

Gates (ARCHITECTURE.md): 0-based gate g sits between coils g and g+1 at g * 11.25 + 5.625 deg and is blocked
while a magnet body (30 mm = 8.594 deg of arc) covers the beam. Edges are found on the integrator's sub-steps
and their times interpolated linearly between them, then delayed by the configured latency plus a seeded
uniform jitter.

Tilt (Section 6: the prototype, 2.5 kg with E-MASS, hangs from a fixed frame): in each axis a damped pendulum
about a pivot ``pivot_to_cog_m`` above the neutral CoG,
    theta'' = -(g / l) (sin theta - (c / l) cos theta) - 2 zeta omega0 theta',   omega0 = sqrt(g / l),
where c is the horizontal CoG offset of the magnets in that axis (eqs. 1-2 with the hanging mass), so at
rest tan theta = c / l. ``roll`` turns about the x axis and is positive when the +y side (motor I, 0 deg)
dips; ``pitch`` turns about the y axis and is positive when the +x side (motor II, 90 deg) dips.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from emass.sim_backend.physics.config import MechanismConfig, gate_deg


@functools.lru_cache(maxsize=8)
def _gate_angles(n_coils: int) -> np.ndarray:
    return np.array([gate_deg(k, n_coils) for k in range(n_coils)])


def gates_blocked(angles_deg: np.ndarray, cfg: MechanismConfig) -> np.ndarray:
    """True blocked state of every gate for magnet angles (..., n_magnets) -> (..., n_coils) bools."""
    g = cfg.geometry
    gates = _gate_angles(g.n_coils)
    half = 0.5 * g.magnet_arc_deg
    diff = (np.asarray(angles_deg)[..., :, None] - gates + 180.0) % 360.0 - 180.0
    return np.any(np.abs(diff) < half, axis=-2)


def gate_states(angles_deg: np.ndarray, cfg: MechanismConfig) -> np.ndarray:
    """Per row and magnet of ``angles_deg`` (n, n_magnets): the gate the magnet body covers, or -1.

    The body (8.594 deg) is shorter than half the pitch (11.25 deg) between gates, so a magnet can only
    cover the gate nearest to it, gate floor(angle / pitch) (gate g sits at the middle of [g, g+1) pitches);
    the test is gates_blocked's, on that gate alone. Equal rows mean no gate edge between them.
    """
    g = cfg.geometry
    gates = _gate_angles(g.n_coils)
    half = 0.5 * g.magnet_arc_deg
    a = np.asarray(angles_deg)
    k = np.floor(a / (360.0 / g.n_coils)).astype(np.intp) % g.n_coils
    diff = (a - gates[k] + 180.0) % 360.0 - 180.0
    return np.where(np.abs(diff) < half, k, -1)


def gate_states_rows(rows: list[list[float]], cfg: MechanismConfig) -> list[list[int]]:
    """:func:`gate_states` on plain floats (a few rows cost less than the numpy calls), same results."""
    g = cfg.geometry
    gates = _gate_angles(g.n_coils).tolist()
    half = 0.5 * g.magnet_arc_deg
    pitch = 360.0 / g.n_coils
    n = g.n_coils
    out: list[list[int]] = []
    for row in rows:
        st: list[int] = []
        for a in row:
            k = int(math.floor(a / pitch)) % n
            d = (a - gates[k] + 180.0) % 360.0 - 180.0
            st.append(k if abs(d) < half else -1)
        out.append(st)
    return out


def gate_edges(t_prev: float, angles_prev: np.ndarray, times: np.ndarray, angles: np.ndarray,
               cfg: MechanismConfig) -> list[tuple[float, int, bool, int]]:
    """True edges (t, gate, blocked, magnet) along a sampled path; ``angles`` is (n, n_magnets)."""
    g = cfg.geometry
    gates = _gate_angles(g.n_coils)
    half = 0.5 * g.magnet_arc_deg
    t_all = np.concatenate([[t_prev], times])
    a_all = np.vstack([angles_prev[None, :], angles])
    # margin of each magnet to each gate's beam: negative = the magnet covers the beam
    margin = np.abs((a_all[:, :, None] - gates + 180.0) % 360.0 - 180.0) - half
    blocked = np.any(margin < 0, axis=1)
    out: list[tuple[float, int, bool, int]] = []
    rows, cols = np.nonzero(blocked[1:] != blocked[:-1])
    for k, gate in zip(rows.tolist(), cols.tolist(), strict=True):
        m0, m1 = margin[k, :, gate], margin[k + 1, :, gate]
        crossed = np.nonzero(np.sign(m0) != np.sign(m1))[0]
        j = int(crossed[0]) if len(crossed) else int(np.argmin(np.abs(m1)))
        w = m0[j] / (m0[j] - m1[j]) if m0[j] != m1[j] else 1.0
        t_edge = float(t_all[k] + w * (t_all[k + 1] - t_all[k]))
        out.append((t_edge, int(gate), bool(blocked[k + 1, gate]), j))
    out.sort()
    return out


class TiltPendulum:
    """Roll and pitch of the hanging prototype, integrated on the plant's sub-steps."""

    def __init__(self, cfg: MechanismConfig) -> None:
        s = cfg.sensors
        self.l_m = s.pivot_to_cog_m
        self.g = cfg.mechanics.gravity_m_s2
        self.omega0 = math.sqrt(self.g / self.l_m)
        self.zeta = s.tilt_damping_ratio
        self.theta = np.zeros(2)  # roll, pitch (rad)
        self.omega = np.zeros(2)

    def advance(self, offsets_m: np.ndarray, dt_s: float) -> None:
        """Integrate (semi-implicit Euler) over rows of (roll offset = y_c, pitch offset = x_c), each held
        for dt_s; plain floats, as this runs on every plant sub-step."""
        k = self.g / self.l_m
        c = 2.0 * self.zeta * self.omega0
        inv_l = 1.0 / self.l_m
        for axis in range(2):
            th, om = float(self.theta[axis]), float(self.omega[axis])
            for off in offsets_m[:, axis].tolist():
                om += dt_s * (-k * (math.sin(th) - off * inv_l * math.cos(th)) - c * om)
                th += dt_s * om
            self.theta[axis], self.omega[axis] = th, om

    def equilibrium_deg(self, offsets_m: np.ndarray) -> np.ndarray:
        return np.degrees(np.arctan2(offsets_m, self.l_m))
