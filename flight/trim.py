"""Trim of the S500 on three rotors as a function of the CoG shift: what the shift buys in hover.

Equilibria are those of Mueller & D'Andrea's relaxed hover (M. W. Mueller, R. D'Andrea, "Stability and
control of a quadrocopter despite the complete loss of one, two, or three propellers", ICRA 2014; and
"Relaxed hover solutions for multicopters", IJRR 35(8), 2016): a constant body angular velocity
w_bar = |w| n_bar parallel to the (constant, body-frame) up direction n_bar, with

    w_bar x (J w_bar) = M(f, w_bar)            (rotational equilibrium about the CoG)
    n_bar . F(f, w_bar) = m g                  (the thrust carries the weight on average)

M and F are the wrench of RotorPy's Multirotor (``compute_body_wrench``) with rotor drag on: thrust f_i
along body z at r_i = p_i - c (rotor position about the CoG c), rotor yaw moment s_i kappa f_i, and the
rotor drag H_i = -w_Ri k_d (w x r_i)_xy, which is what damps a spin in yaw. With n_bar = e_z and w = 0 this is
the ordinary hover; with one rotor off it needs, for the three others,

    sum f_i = m g,   sum f_i p_i = m g c,   sum s_i f_i = 0.                       (H1-H3)

Four equations for three thrusts: a failed motor k has its opposite o (same s) and two sides (the other s),
H3 gives f_o = f_s1 + f_s2 = m g / 2 and the moment about the k-o axis gives c . u_k = -L f_o / (m g), so a
non-spinning hover exists only at the CoG shift

    d* = L / 2 towards the opposite motor  (then f_o = m g / 2, f_s1 + f_s2 = m g / 2),        (H4)

and only if m g / 2 does not exceed the rotor's largest thrust. Below d* the rotors' yaw moments do not
cancel and the vehicle must spin. Spinning about body z (n_bar = e_z) keeps H1-H2, the yaw moment
kappa m g (1 - 2 d / L) is balanced by the rotor drag, k_d w sum w_Ri |r_i|^2:  the spin rate falls linearly
in the shift and vanishes at d*. Tilting n_bar (Mueller's solutions) uses the gyroscopic w x J w to move
thrust onto the opposite rotor; among those we report the one with the smallest largest thrust.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from emass.sim_backend.physics.config import MechanismConfig

from .vehicle import (
    MOTORS,
    OPPOSITE,
    ROTOR_DIRECTIONS,
    S500,
    MassProperties,
    magnet_angles_for_shift,
    mass_properties,
)


@dataclass
class Trim:
    """One equilibrium: thrusts of motors I..IV (N, the failed one 0), body rates, up direction, margins."""

    kind: str                   # "static" (no spin), "axial" (spin about body z), "relaxed" (tilted spin)
    feasible: bool              # the equations hold and 0 <= f_i <= f_max
    thrusts_n: list[float]
    omega_rad_s: list[float]    # body angular velocity (p, q, r)
    n_bar: list[float]          # up direction in body axes
    residual: float             # largest equation error (N or N m)
    max_thrust_ratio: float     # max f_i / f_max
    tilt_deg: float = 0.0       # angle between body z and the vertical
    yaw_rate_rad_s: float = 0.0  # |w| (signed by the rotation about n_bar)
    yaw_moment_left_nm: float = 0.0  # static: the rotors' yaw moment nothing balances (0 at d*)
    note: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {k: (round(v, 6) if isinstance(v, float) else v) for k, v in asdict(self).items()}


def _geometry(vehicle: S500, cog_m: np.ndarray, working: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Rotor positions about the CoG (n x 3) and yaw signs of the ``working`` motors."""
    r = np.array([[*(vehicle.rotor_xy_m(k) - cog_m), 0.0] for k in working])
    s = np.array([ROTOR_DIRECTIONS[k] for k in working], float)
    return r, s


def wrench(vehicle: S500, r: np.ndarray, s: np.ndarray, f: np.ndarray,
           omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Body force and moment about the CoG, as RotorPy's ``compute_body_wrench`` with only rotor drag on and
    no airspeed of the CoG (the hover's average)."""
    w_r = np.sqrt(np.maximum(f, 0.0) / vehicle.k_eta_n_per_rad2_s2)
    local = np.cross(omega, r)                         # hub velocity from the body rotation
    h = -vehicle.rotor_drag_k_d * w_r[:, None] * local
    h[:, 2] = 0.0                                      # RotorPy: k_z (induced inflow) is 0 here
    t = np.zeros_like(r)
    t[:, 2] = f
    force = (t + h).sum(axis=0)
    moment = np.cross(r, t + h).sum(axis=0)
    moment[2] += float(np.sum(s * vehicle.moment_constant_m * f))
    return force, moment


def _residual(vehicle: S500, mp: MassProperties, r: np.ndarray, s: np.ndarray, f: np.ndarray,
              omega: np.ndarray, n: np.ndarray) -> np.ndarray:
    force, moment = wrench(vehicle, r, s, f, omega)
    j = mp.inertia_kg_m2
    rot = np.cross(omega, j @ omega) - moment
    return np.array([*rot, float(n @ force) - mp.mass_kg * vehicle.gravity_m_s2])


def _pack(kind: str, vehicle: S500, mp: MassProperties, working: tuple[str, ...], f: np.ndarray,
          omega: np.ndarray, n: np.ndarray, res: np.ndarray, note: str = "") -> Trim:
    full = {k: 0.0 for k in MOTORS}
    full.update({k: float(v) for k, v in zip(working, f, strict=True)})
    fmax = vehicle.max_thrust_n
    resid = float(np.max(np.abs(res)))
    ok = resid < 1e-6 and float(f.min()) >= -1e-9 and float(f.max()) <= fmax * (1 + 1e-9)
    w = float(np.linalg.norm(omega))
    sign = 1.0 if float(omega @ n) >= 0 else -1.0
    return Trim(kind, bool(ok), [full[k] for k in MOTORS], [float(x) for x in omega], [float(x) for x in n],
                resid, float(f.max()) / fmax, math.degrees(math.acos(max(-1.0, min(1.0, float(n[2]))))),
                sign * w, note=note)


def hover_static(vehicle: S500, mp: MassProperties, failed: str | None) -> Trim:
    """Non-spinning hover (H1-H3). Four rotors: four linear equations, unique thrusts. Three: H1-H2 fix the
    thrusts, H3 then holds only at the shift d* of H4 (its residual is the yaw moment left)."""
    working = tuple(k for k in MOTORS if k != failed)
    r, s = _geometry(vehicle, mp.cog_m, working)
    mg = mp.mass_kg * vehicle.gravity_m_s2
    a = np.vstack([np.ones(len(working)), r[:, 0], r[:, 1]])
    b = np.zeros(3)
    b[0] = mg
    if failed is None:
        a = np.vstack([a, s * vehicle.moment_constant_m])
        b = np.append(b, 0.0)
    f = np.linalg.solve(a, b)
    zero = np.zeros(3)
    res = _residual(vehicle, mp, r, s, f, zero, np.array([0.0, 0.0, 1.0]))
    note = "" if abs(res[2]) < 1e-6 else "the yaw moments do not cancel: it spins"
    t = _pack("static", vehicle, mp, working, f, zero, np.array([0.0, 0.0, 1.0]), res, note)
    t.yaw_moment_left_nm = -float(res[2])
    return t


def hover_axial(vehicle: S500, mp: MassProperties, failed: str) -> Trim:
    """Spin about body z on three rotors: H1-H2 give the thrusts; the yaw moment is balanced by the rotor
    drag k_d w sum w_Ri |r_i|^2 (closed form for w)."""
    working = tuple(k for k in MOTORS if k != failed)
    r, s = _geometry(vehicle, mp.cog_m, working)
    static = hover_static(vehicle, mp, failed)
    f = np.array([static.thrusts_n[MOTORS.index(k)] for k in working])
    w_r = np.sqrt(np.maximum(f, 0.0) / vehicle.k_eta_n_per_rad2_s2)
    yaw = float(np.sum(s * vehicle.moment_constant_m * f))
    damping = vehicle.rotor_drag_k_d * float(np.sum(w_r * np.sum(r[:, :2] ** 2, axis=1)))
    omega = np.array([0.0, 0.0, yaw / damping])
    n = np.array([0.0, 0.0, 1.0])
    res = _residual(vehicle, mp, r, s, f, omega, n)
    return _pack("axial", vehicle, mp, working, f, omega, n, res)


def _up(omega: np.ndarray) -> np.ndarray:
    """n_bar: the unit vector along the body rates that points up in body axes (n_z >= 0)."""
    n = omega / max(float(np.linalg.norm(omega)), 1e-12)
    return -n if n[2] < 0 else n


def hover_relaxed(vehicle: S500, mp: MassProperties, failed: str, start: Trim | None = None,
                  warm_only: bool = False) -> Trim:
    """Mueller & D'Andrea's relaxed hover with the up direction free: the solution whose largest thrust is
    smallest (SLSQP over thrusts and body rates, from ``start`` -- default the axial solution -- and, unless
    ``warm_only`` (follow one branch as the CoG moves), from four tilted starts)."""
    from scipy.optimize import minimize

    working = tuple(k for k in MOTORS if k != failed)
    r, s = _geometry(vehicle, mp.cog_m, working)
    fmax = vehicle.max_thrust_n
    start = start or hover_axial(vehicle, mp, failed)
    f0 = np.array([start.thrusts_n[MOTORS.index(k)] for k in working])
    w0 = np.array(start.omega_rad_s)
    if abs(w0[2]) < 1e-3:
        w0 = np.array([0.0, 0.0, 1e-3])
    scale_f = mp.mass_kg * vehicle.gravity_m_s2

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return x[:3] * scale_f, x[3:6]

    def eqs(x: np.ndarray) -> np.ndarray:
        f, om = unpack(x)
        n = _up(om)
        return _residual(vehicle, mp, r, s, f, om, n) / np.array([1.0, 1.0, 1.0, scale_f])

    cons = [{"type": "eq", "fun": lambda x: eqs(x[:6])},
            {"type": "ineq", "fun": lambda x: x[6] - x[:3]},
            {"type": "ineq", "fun": lambda x: x[:3]}]
    # several starts: the axial solution, and equal thrusts with the spin axis tilted in four directions
    # (at zero shift the axial solution sits on the bound f_o = 0, where SLSQP does not leave it)
    starts = [np.concatenate([f0 / scale_f, w0])]
    w_abs = max(abs(float(w0[2])), 5.0)
    for ang in () if warm_only else (0.0, 0.5 * math.pi, math.pi, 1.5 * math.pi):
        tilt = math.radians(15.0)
        om = w_abs * math.copysign(1.0, float(w0[2])) * np.array(
            [math.sin(tilt) * math.cos(ang), math.sin(tilt) * math.sin(ang), math.cos(tilt)])
        starts.append(np.concatenate([np.full(3, 1.0 / 3.0), om]))
    best = None
    for x in starts:
        x0 = np.concatenate([x, [x[:3].max()]])
        sol = minimize(lambda x: x[6], x0, constraints=cons, method="SLSQP",
                       options={"maxiter": 500, "ftol": 1e-12})
        err = float(np.max(np.abs(eqs(sol.x[:6]))))
        key = (err > 1e-6, float(sol.x[:3].max()))
        if best is None or key < best[0]:
            best = (key, sol)
    sol = best[1]
    f, om = unpack(sol.x[:6])
    n = _up(om)
    res = _residual(vehicle, mp, r, s, f, om, n)
    t = _pack("relaxed", vehicle, mp, working, f, om, n, res, "" if sol.success else str(sol.message))
    t.feasible = t.feasible and float(f.max()) <= fmax
    return t


def limiting_shift_m(vehicle: S500) -> float:
    """The shift towards the opposite motor at which a non-spinning three-rotor hover exists (H4): L / 2."""
    return vehicle.arm_m / 2.0


def magnet_mass_for_shift_kg(cfg: MechanismConfig, shift_m: float) -> float:
    """Mass of each magnet that Table 2's pattern (both 22.5 deg either side of the opposite motor) needs for
    a CoG shift ``shift_m``: d = 2 m r cos(22.5 deg) / (2 m + M) (eqs. 1-2) solved for m, with r and M kept;
    infinite when d >= r cos(22.5 deg)."""
    reach = cfg.geometry.radius_m * math.cos(math.radians(22.5))
    if shift_m >= reach:
        return math.inf
    return shift_m * cfg.masses.non_moving_mass_kg / (2.0 * (reach - shift_m))


def direction_to_opposite(vehicle: S500, failed: str) -> np.ndarray:
    """Unit vector (paper axes) from the centre towards the motor opposite ``failed``."""
    p = vehicle.rotor_xy_m(OPPOSITE[failed])
    return p / np.linalg.norm(p)


def shifted(mp: MassProperties, cog_m: np.ndarray) -> MassProperties:
    """The same body with its CoG moved to ``cog_m`` (a point mass moved with it: the inertia about the CoG
    kept; the shift study isolates the moment arm)."""
    return MassProperties(mp.mass_kg, np.asarray(cog_m, float), mp.inertia_kg_m2)


@dataclass
class ShiftRow:
    """Trim at one CoG shift d towards the opposite motor."""

    shift_m: float
    label: str
    static: Trim
    axial: Trim
    relaxed: Trim | None = None

    def as_dict(self) -> dict[str, Any]:
        return {"shift_m": round(self.shift_m, 9), "label": self.label, "static": self.static.as_dict(),
                "axial": self.axial.as_dict(), "relaxed": self.relaxed.as_dict() if self.relaxed else None}


@dataclass
class MotorTrim:
    """Trim analysis for a failure of one motor."""

    failed: str
    opposite: str
    emass_angles_deg: tuple[float, float]
    emass_cog_m: list[float]
    emass_shift_m: float
    limiting_shift_m: float
    thrust_at_limit_n: list[float]
    rows: list[ShiftRow] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {"failed": self.failed, "opposite": self.opposite,
                "emass_angles_deg": list(self.emass_angles_deg),
                "emass_cog_m": [round(v, 9) for v in self.emass_cog_m],
                "emass_shift_m": round(self.emass_shift_m, 9),
                "limiting_shift_m": round(self.limiting_shift_m, 6),
                "thrust_at_limit_n": [round(v, 4) for v in self.thrust_at_limit_n],
                "rows": [r.as_dict() for r in self.rows]}


def analyse(cfg: MechanismConfig, vehicle: S500 | None = None, shifts_m: tuple[float, ...] | None = None,
            relaxed: bool = True, motors: tuple[str, ...] = MOTORS) -> dict[str, Any]:
    """The trim study: for each failed motor, the E-MASS shift (Table 2 targets, eqs. 1-2), the limiting shift
    d* (H4) and the static / axial / relaxed trims over shifts towards the opposite motor (inertia of the
    neutral magnets, CoG moved), plus the four-rotor trim for reference."""
    v = vehicle or S500()
    neutral = mass_properties(cfg, cfg.mechanics.initial_deg, v)
    d_star = limiting_shift_m(v)
    grid = shifts_m if shifts_m is not None else (0.0, 0.01, 0.02, 0.04, 0.06, 0.08, 0.10, d_star)
    out: dict[str, Any] = {
        "vehicle": {**asdict(v), "max_thrust_n": v.max_thrust_n, "k_m_nm_per_rad2_s2": v.k_m_nm_per_rad2_s2},
        "mass_kg": neutral.mass_kg, "inertia_kg_m2": neutral.inertia_kg_m2.round(6).tolist(),
        "weight_n": neutral.mass_kg * v.gravity_m_s2,
        "emass_max_shift_m": 2 * cfg.masses.magnet_mass_kg * cfg.geometry.radius_m / cfg.total_mass_kg,
        "four_rotor": hover_static(v, neutral, None).as_dict(),
        "magnet_mass_for_shift_kg": {
            "60 mm (the paper's claim)": magnet_mass_for_shift_kg(cfg, 0.06),
            f"{1000 * d_star:.0f} mm (d* = L/2)": magnet_mass_for_shift_kg(cfg, d_star)},
        "motors": []}
    for k in motors:
        angles = magnet_angles_for_shift(cfg, k)
        emp = mass_properties(cfg, angles, v)
        u = direction_to_opposite(v, k)
        e_shift = float(emp.cog_m @ u)
        limit = hover_static(v, shifted(neutral, d_star * u), k)
        mt = MotorTrim(k, OPPOSITE[k], angles, emp.cog_m.tolist(), e_shift, d_star, limit.thrusts_n)
        # the E-MASS point replaces a grid point within a micrometre of it (its row has the magnets' inertia)
        points = sorted({g for g in grid if abs(g - e_shift) > 1e-6} | {e_shift})
        for d in points:
            label = "E-MASS (Table 2)" if d == e_shift else ("d* = L/2" if d == d_star else "")
            if d == e_shift and abs(d - d_star) < 1e-6:
                label = "E-MASS (Table 2) = d*"
            mp = emp if d == e_shift else shifted(neutral, d * u)
            st = hover_static(v, mp, k)
            ax = hover_axial(v, mp, k)
            rl = hover_relaxed(v, mp, k, ax) if relaxed and d < d_star - 1e-6 else None
            mt.rows.append(ShiftRow(d, label, st, ax, rl))
        out["motors"].append(mt.as_dict())
    return out


def format_report(result: dict[str, Any]) -> str:
    """The study as text tables."""
    v = result["vehicle"]
    lines = [
        f"S500 + E-MASS: {result['mass_kg']:.3f} kg ({result['weight_n']:.2f} N), arm {v['arm_m']} m, "
        f"rotor thrust max {v['max_thrust_n']:.2f} N (3 rotors: {3 * v['max_thrust_n']:.2f} N)",
        f"four rotors: thrusts {', '.join(f'{x:.3f}' for x in result['four_rotor']['thrusts_n'])} N "
        f"(m g / 4 = {result['weight_n'] / 4:.3f} N)",
        f"E-MASS largest possible shift (both magnets at one point, eqs. 1-2): "
        f"{1000 * result['emass_max_shift_m']:.2f} mm",
        "magnets needed (each, Table 2's pattern on r, M kept): " + ", ".join(
            f"{k}: {m:.3f} kg" for k, m in result["magnet_mass_for_shift_kg"].items()),
    ]
    for m in result["motors"]:
        lines += [
            "",
            f"motor {m['failed']} failed: non-spinning hover needs the CoG "
            f"{1000 * m['limiting_shift_m']:.0f} mm "
            f"towards motor {m['opposite']} (L/2), thrusts there "
            f"{', '.join(f'{x:.2f}' for x in m['thrust_at_limit_n'])} N; E-MASS (Table 2: "
            f"{m['emass_angles_deg'][0]:g}/{m['emass_angles_deg'][1]:g} deg) shifts it "
            f"{1000 * m['emass_shift_m']:.2f} mm = "
            f"{100 * m['emass_shift_m'] / m['limiting_shift_m']:.1f} % of that",
            f"  {'shift mm':>9} | {'static: yaw N m':>15} | {'axial spin: thrusts N':>26} {'r rad/s':>8} ok "
            f"| {'relaxed: thrusts N':>26} {'tilt':>5} {'|w|':>6} {'fmax%':>5} ok",
        ]
        for row in m["rows"]:
            st, ax, rl = row["static"], row["axial"], row["relaxed"]
            yaw = st["yaw_moment_left_nm"]
            txt = (f"  {1000 * row['shift_m']:9.2f} | {yaw:+15.4f} | "
                   f"{' '.join(f'{x:6.2f}' for x in ax['thrusts_n'])} {ax['yaw_rate_rad_s']:8.2f} "
                   f"{'y ' if ax['feasible'] else 'n '}")
            if rl:
                txt += (f"| {' '.join(f'{x:6.2f}' for x in rl['thrusts_n'])} {rl['tilt_deg']:5.1f} "
                        f"{rl['yaw_rate_rad_s']:6.2f} {100 * rl['max_thrust_ratio']:5.0f} "
                        f"{'y' if rl['feasible'] else 'n'}")
            else:
                txt += f"| {'(static hover)' if st['feasible'] else '':>26}"
            lines.append(txt + (f"  {row['label']}" if row["label"] else ""))
    return "\n".join(lines)
