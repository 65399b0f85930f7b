"""The S500 + E-MASS flight model on RotorPy, a motor failing, and a fault-tolerant controller.

Engine: RotorPy's ``Multirotor`` (PyPI ``rotorpy`` 3.0.0; rigid body, first-order rotor dynamics, rotor drag
with ``aero=True``), fed with the S500 of :mod:`emass.flight.vehicle`. RotorPy puts its body origin at the CoG
and takes the rotor positions relative to it, so a CoG shift c is the rotor geometry p_i - c; each step the
magnets' angles give c (eqs. 1-2, ``cog_xy_m``) and the inertia about the CoG (:func:`mass_properties`),
written into the vehicle before the step. Neglected: the magnets' own momentum (80 g at < 0.5 m/s) and the
drift of the frame's centre relative to the CoG (millimetres).

Controllers:

* before the failure, and as the "no fault tolerance" case after it: RotorPy's ``SE3Control`` (Lee, Leok,
  McClamroch, "Geometric tracking control of a quadrotor UAV on SE(3)", CDC 2010), which allocates to four
  rotors; with one rotor dead it loses the vehicle.
* after the failure: the relaxed-hover controller of Mueller & D'Andrea (ICRA 2014, Sec. V; IJRR 2016):
  an outer position loop sets the desired thrust direction (world) and the total thrust, an LQR on the
  reduced attitude s = (p, q, n_x, n_y) -- body rates and the body-frame components of the desired thrust
  direction -- about the relaxed-hover trim of :mod:`emass.flight.trim` commands the two moments (x, y) the
  three rotors can give at that total thrust; the yaw rate is left to itself (rotor drag damps it). The
  linearisation is by finite differences of the same wrench (:func:`emass.flight.trim.wrench`), re-done
  when the CoG moves.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from emass.sim_backend.physics.config import SCENARIOS, MechanismConfig

from .trim import Trim, hover_axial, hover_relaxed, wrench
from .vehicle import MOTORS, ROTOR_DIRECTIONS, S500, MassProperties, mass_properties

# RotorPy integrates each control step with solve_ivp; RK23 with these tolerances takes one step of 3-4
# right-hand sides per 2 ms control step (RK45 at its defaults takes two of 7) and moves the flights' figures
# by < 1 % (tests/flight/test_model.py)
INTEGRATOR: dict[str, Any] = {"method": "RK23", "rtol": 1e-4, "atol": 1e-6}


def quad_params(vehicle: S500, mp: MassProperties) -> dict[str, Any]:
    """RotorPy's parameter dict for the S500 with the CoG and inertia of ``mp`` (rotors in order I..IV)."""
    j = mp.inertia_kg_m2
    pos = {f"r{i + 1}": np.array([*(vehicle.rotor_xy_m(k) - mp.cog_m), 0.0]) for i, k in enumerate(MOTORS)}
    return {
        "mass": mp.mass_kg, "Ixx": j[0, 0], "Iyy": j[1, 1], "Izz": j[2, 2],
        "Ixy": j[0, 1], "Ixz": j[0, 2], "Iyz": j[1, 2],
        "num_rotors": 4, "rotor_pos": pos,
        "rotor_directions": np.array([ROTOR_DIRECTIONS[k] for k in MOTORS], float),
        "rI": np.zeros(3), "c_Dx": 0.0, "c_Dy": 0.0, "c_Dz": 0.0,
        "k_eta": vehicle.k_eta_n_per_rad2_s2, "k_m": vehicle.k_m_nm_per_rad2_s2,
        "k_d": vehicle.rotor_drag_k_d, "k_z": 0.0, "k_h": 0.0, "k_flap": 0.0,
        "tau_m": vehicle.motor_time_constant_s,
        "rotor_speed_min": 0.0, "rotor_speed_max": vehicle.rotor_speed_max_rad_s, "motor_noise_std": 0.0,
    }


def set_mass_properties(quad: Any, vehicle: S500, mp: MassProperties) -> None:
    """Write the CoG (as the rotor geometry about it) and the inertia into a RotorPy ``Multirotor``."""
    pos = {f"r{i + 1}": np.array([*(vehicle.rotor_xy_m(k) - mp.cog_m), 0.0]) for i, k in enumerate(MOTORS)}
    quad.rotor_pos = pos
    quad.extract_geometry()
    quad.inertia = np.array(mp.inertia_kg_m2, float)
    quad.inv_inertia = np.linalg.inv(quad.inertia)


@dataclass
class MagnetSchedule:
    """The magnets' angles against time: at rest until ``start_s``, then a recorded run (or a jump)."""

    initial_deg: tuple[float, float]
    start_s: float = math.inf
    t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    angles_deg: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))

    def at(self, t: float) -> tuple[float, float]:
        if t < self.start_s or len(self.t_s) == 0:
            return self.initial_deg
        tau = t - self.start_s
        return (float(np.interp(tau, self.t_s, self.angles_deg[:, 0])),
                float(np.interp(tau, self.t_s, self.angles_deg[:, 1])))


def magnet_schedule(cfg: MechanismConfig, motor: str, mode: str, start_s: float,
                    law: str = "improved", duration_s: float = 4.0) -> MagnetSchedule:
    """``off``: magnets stay; ``ideal``: they jump to Table 2's targets at ``start_s``; ``physics``: they move
    as the physics model (``Model.simulate``) moves them under ``law``: ``eq13`` (the paper's Section 3.4 law
    with its coil sets; motors I and III settle in ~1.5 s as in the paper, for II and IV the magnets do not
    reach Table 2 in this model) or ``improved`` (the project's law: all four in 0.25-0.4 s)."""
    init = tuple(float(a) for a in cfg.mechanics.initial_deg)
    sc = next(s for s in SCENARIOS.values() if s.failed_motor == motor)
    if mode == "off":
        return MagnetSchedule(init)  # type: ignore[arg-type]
    if mode == "ideal":
        return MagnetSchedule(init, start_s, np.array([0.0]), np.array([sc.targets_deg], float))  # type: ignore
    from emass.sim_backend.physics.dynamics import LawSpec, Model

    res = Model(cfg).simulate(LawSpec(law, sc.coils, sc.targets_deg), duration_s, record_dt_s=0.005)
    rec = res.record
    ang = np.degrees(np.unwrap(np.radians(np.stack([rec["angle1_deg"], rec["angle2_deg"]], axis=1)), axis=0))
    return MagnetSchedule(init, start_s, np.asarray(rec["t_s"]), ang)  # type: ignore[arg-type]


class RelaxedHoverController:
    """Mueller & D'Andrea's reduced-attitude LQR about the relaxed hover, for one failed rotor."""

    def __init__(self, vehicle: S500, mp: MassProperties, failed: str, kp_pos: float = 1.5,
                 kd_pos: float = 2.0, q_diag: tuple[float, ...] = (1.0, 1.0, 40.0, 40.0),
                 r_diag: float = 2.0) -> None:
        self.vehicle, self.failed = vehicle, failed
        self.working = tuple(k for k in MOTORS if k != failed)
        self.idx = [MOTORS.index(k) for k in self.working]
        self.kp, self.kd = kp_pos, kd_pos
        self.q, self.r = np.diag(q_diag), r_diag * np.eye(2)
        self.trim: Trim | None = None
        self.retrim(mp)

    def retrim(self, mp: MassProperties) -> None:
        """Trim (warm-started from the last one) and LQR gains for the CoG and inertia of ``mp``."""
        from scipy.linalg import solve_continuous_are

        v = self.vehicle
        if self.trim is None:
            self.trim = hover_relaxed(v, mp, self.failed, hover_axial(v, mp, self.failed))
        else:  # the CoG moved a little: follow the same branch
            self.trim = hover_relaxed(v, mp, self.failed, self.trim, warm_only=True)
        self.mp = mp
        self.r_pos = np.array([[*(v.rotor_xy_m(k) - mp.cog_m), 0.0] for k in self.working])
        self.sign = np.array([ROTOR_DIRECTIONS[k] for k in self.working], float)
        self.alloc = np.vstack([np.ones(3), self.r_pos[:, 1], -self.r_pos[:, 0]])
        f_bar = np.array([self.trim.thrusts_n[i] for i in self.idx])
        self.f_sum = float(f_bar.sum())
        self.u_bar = (self.alloc @ f_bar)[1:]
        self.w_bar = np.array(self.trim.omega_rad_s)
        self.n_bar = np.array(self.trim.n_bar)
        # gains scheduled on the spin: at a fraction s of the trim's yaw rate the body rates' set-point is
        # s w_bar, the moments' set-point balances the gyroscopic and drag moments there, the LQR is that
        # of the linearisation there (after the failure the spin builds up from zero)
        red = [0, 1, 3, 4]
        self.schedule_s = np.linspace(0.0, 1.0, 11)
        self.gains, self.u_set = [], []
        for frac in self.schedule_s:
            u = self._balance(frac)
            a, b = self._linearise(frac, u)
            ar, br = a[np.ix_(red, red)], b[red]
            p = solve_continuous_are(ar, br, self.q, self.r)
            self.gains.append(np.linalg.solve(self.r, br.T @ p))
            self.u_set.append(u)
        self.k = self.gains[-1]
        self.closed_loop_eigs = np.linalg.eigvals(ar - br @ self.k)

    def _x(self, frac: float) -> np.ndarray:
        return np.array([*(frac * self.w_bar), self.n_bar[0], self.n_bar[1]])

    def _balance(self, frac: float) -> np.ndarray:
        """Thrust moments that null p-dot and q-dot at the spin fraction ``frac`` (two Newton steps)."""
        u = self.u_bar * frac * frac
        x = self._x(frac)
        for _ in range(3):
            d0 = self._deriv(x, u)[:2]
            jac = np.zeros((2, 2))
            for i in range(2):
                du = np.zeros(2)
                du[i] = 1e-6
                jac[:, i] = (self._deriv(x, u + du)[:2] - d0) / 1e-6
            u = u - np.linalg.solve(jac, d0)
        return u

    def thrusts(self, f_sum: float, u: np.ndarray) -> np.ndarray:
        """The three thrusts giving total ``f_sum`` and thrust moments ``u`` (x, y) about the CoG."""
        return np.linalg.solve(self.alloc, np.array([f_sum, u[0], u[1]]))

    def _deriv(self, xs: np.ndarray, u: np.ndarray) -> np.ndarray:
        w, n_xy = xs[:3], xs[3:5]
        n = np.array([n_xy[0], n_xy[1], math.sqrt(max(0.0, 1.0 - n_xy @ n_xy))])
        f = self.thrusts(self.f_sum, u)
        _, m = wrench(self.vehicle, self.r_pos, self.sign, f, w)
        j = self.mp.inertia_kg_m2
        wdot = np.linalg.solve(j, m - np.cross(w, j @ w))
        ndot = -np.cross(w, n)
        return np.array([*wdot, ndot[0], ndot[1]])

    def _linearise(self, frac: float = 1.0, u0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        x0 = self._x(frac)
        u0 = self.u_bar.copy() if u0 is None else u0
        a, b = np.zeros((5, 5)), np.zeros((5, 2))
        for i in range(5):
            h = 1e-6 * max(1.0, abs(x0[i]))
            dx = np.zeros(5)
            dx[i] = h
            a[:, i] = (self._deriv(x0 + dx, u0) - self._deriv(x0 - dx, u0)) / (2 * h)
        for i in range(2):
            du = np.zeros(2)
            du[i] = 1e-6
            b[:, i] = (self._deriv(x0, u0 + du) - self._deriv(x0, u0 - du)) / 2e-6
        return a, b

    def update(self, state: dict[str, np.ndarray], x_ref: np.ndarray) -> np.ndarray:
        """Four rotor speed commands (the failed one 0)."""
        from scipy.spatial.transform import Rotation

        g = self.vehicle.gravity_m_s2
        a_des = -self.kp * (state["x"] - x_ref) - self.kd * state["v"]
        a_des[:2] = np.clip(a_des[:2], -3.0, 3.0)
        acc = a_des + np.array([0.0, 0.0, g])
        n_world = acc / np.linalg.norm(acc)
        f_sum = self.f_sum * float(np.linalg.norm(acc)) / g
        rot = Rotation.from_quat(state["q"]).as_matrix()
        n_body = rot.T @ n_world
        w = state["w"]
        frac = float(np.clip(w[2] / self.w_bar[2], 0.0, 1.0)) if abs(self.w_bar[2]) > 1e-9 else 1.0
        j = min(int(round(frac * (len(self.schedule_s) - 1))), len(self.schedule_s) - 1)
        err = np.array([w[0] - frac * self.w_bar[0], w[1] - frac * self.w_bar[1],
                        n_body[0] - self.n_bar[0], n_body[1] - self.n_bar[1]])
        u = self.u_set[j] - self.gains[j] @ err
        f = np.clip(self.thrusts(f_sum, u), 0.0, self.vehicle.max_thrust_n)
        cmd = np.zeros(4)
        cmd[self.idx] = np.sqrt(f / self.vehicle.k_eta_n_per_rad2_s2)
        return cmd


@dataclass(frozen=True)
class FlightSpec:
    """One flight: hover at 10 m, ``motor`` off at ``fail_at_s``; controller and E-MASS after it."""

    motor: str = "I"
    fail_at_s: float = 1.0
    duration_s: float = 6.0
    controller: str = "relaxed"     # "se3" (no fault tolerance) or "relaxed"
    emass: str = "physics"          # "off", "physics" (the physics model under ``law``), "ideal" (jump)
    detect_delay_s: float = 0.0
    dt_s: float = 0.002
    law: str = "improved"           # or "eq13" (the paper's law)


@dataclass
class FlightResult:
    """Time series and the figures of one flight."""

    spec: FlightSpec
    t_s: np.ndarray
    pos_m: np.ndarray
    tilt_deg: np.ndarray
    yaw_rate_rad_s: np.ndarray
    cog_m: np.ndarray
    saturated: np.ndarray
    trim: dict[str, Any] | None = None

    def summary(self) -> dict[str, Any]:
        after = self.t_s >= self.spec.fail_at_s
        z0 = float(self.pos_m[0, 2])
        end = self.t_s >= self.t_s[-1] - 1.0
        alt_loss = float(z0 - self.pos_m[after, 2].min())
        drift = float(np.linalg.norm(self.pos_m[-1, :2] - self.pos_m[0, :2]))
        # held: back within 0.5 m of the altitude over the last second, upright within 60 deg (a relaxed hover
        # tilts ~20 deg); the loss on the way and the horizontal drift are reported beside it
        # (None when the flight ends less than 3 s after the failure: too short to tell)
        held: bool | None = bool(abs(float(self.pos_m[end, 2].mean()) - z0) < 0.5
                                 and float(self.tilt_deg[end].max()) < 60.0)
        if self.t_s[-1] - self.spec.fail_at_s < 3.0:
            held = None
        return {
            "motor": self.spec.motor, "fail_at_s": self.spec.fail_at_s, "controller": self.spec.controller,
            "emass": self.spec.emass, "held_altitude": held,
            "altitude_loss_m": round(alt_loss, 3),
            "final_altitude_error_m": round(float(self.pos_m[-1, 2] - z0), 3),
            "horizontal_drift_m": round(drift, 3),
            "max_tilt_deg": round(float(self.tilt_deg[after].max()), 2),
            "final_tilt_deg": round(float(self.tilt_deg[end].mean()), 2),
            "final_yaw_rate_rad_s": round(float(self.yaw_rate_rad_s[end].mean()), 2),
            "saturated_fraction": round(float(self.saturated[after].mean()), 3),
            "final_cog_mm": [round(1000 * float(x), 2) for x in self.cog_m[-1]],
            "trim": self.trim,
        }


def fly(cfg: MechanismConfig, spec: FlightSpec, vehicle: S500 | None = None,
        magnets: Any | None = None) -> FlightResult:
    """Fly ``spec`` on RotorPy: SE(3) hover, the motor off at ``fail_at_s``, then ``spec.controller``, with
    the CoG and inertia from the magnets' angles written into the vehicle every step. ``magnets``: any
    object with ``at(t) -> (deg, deg)`` (e.g. :class:`emass.flight.device.DeviceMagnets`, a coil driver)
    instead of ``spec.emass``'s schedule."""
    from rotorpy.controllers.quadrotor_control import SE3Control
    from rotorpy.vehicles.multirotor import Multirotor
    from scipy.spatial.transform import Rotation

    v = vehicle or S500()
    failed_i = MOTORS.index(spec.motor)
    switch_s = spec.fail_at_s + spec.detect_delay_s
    sched = magnets or magnet_schedule(cfg, spec.motor, spec.emass, switch_s, spec.law)
    mp0 = mass_properties(cfg, sched.at(0.0), v)
    params = quad_params(v, mp0)
    w_hover = math.sqrt(mp0.mass_kg * v.gravity_m_s2 / 4 / v.k_eta_n_per_rad2_s2)
    x_ref = np.array([0.0, 0.0, 10.0])
    state = {"x": x_ref.copy(), "v": np.zeros(3), "q": np.array([0.0, 0.0, 0.0, 1.0]), "w": np.zeros(3),
             "wind": np.zeros(3), "rotor_speeds": np.full(4, w_hover)}
    quad = Multirotor(params, state, control_abstraction="cmd_motor_speeds", aero=True, enable_ground=False,
                      integrator_kwargs=dict(INTEGRATOR))
    se3 = SE3Control(params)
    flat = {"x": x_ref, "x_dot": np.zeros(3), "x_ddot": np.zeros(3), "x_dddot": np.zeros(3),
            "x_ddddot": np.zeros(3), "yaw": 0.0, "yaw_dot": 0.0}
    ftc: RelaxedHoverController | None = None
    n = int(round(spec.duration_s / spec.dt_s)) + 1
    out_t, out_x = np.zeros(n), np.zeros((n, 3))
    out_tilt, out_r, out_c, out_sat = np.zeros(n), np.zeros(n), np.zeros((n, 2)), np.zeros(n, bool)
    last_angles: tuple[float, float] | None = None
    retrim_c = mp0.cog_m.copy()
    mp = mp0
    for i in range(n):
        t = i * spec.dt_s
        angles = sched.at(t)
        if angles != last_angles:
            mp = mass_properties(cfg, angles, v)
            set_mass_properties(quad, v, mp)
            last_angles = angles
        if spec.controller == "relaxed" and t >= switch_s:
            if ftc is None:
                ftc = RelaxedHoverController(v, mp, spec.motor)
                retrim_c = mp.cog_m.copy()
            elif np.linalg.norm(mp.cog_m - retrim_c) > 0.0005:
                ftc.retrim(mp)
                retrim_c = mp.cog_m.copy()
            cmd = ftc.update(state, x_ref)
        else:
            cmd = np.asarray(se3.update(t, state, flat)["cmd_motor_speeds"], float)
        if t >= spec.fail_at_s:
            cmd = cmd.copy()
            cmd[failed_i] = 0.0
        live = np.delete(cmd, failed_i) if t >= spec.fail_at_s else cmd
        sat = bool(np.any(live >= v.rotor_speed_max_rad_s * 0.999))
        rot = Rotation.from_quat(state["q"]).as_matrix()
        out_t[i], out_x[i] = t, state["x"]
        out_tilt[i] = math.degrees(math.acos(max(-1.0, min(1.0, float(rot[2, 2])))))
        out_r[i] = float(state["w"][2])
        out_c[i], out_sat[i] = mp.cog_m, sat
        if i < n - 1:
            state = quad.step(state, {"cmd_motor_speeds": cmd}, spec.dt_s)
            if not np.all(np.isfinite(state["x"])) or abs(state["x"][2] - x_ref[2]) > 1000:
                n = i + 1
                break
    trim = ftc.trim.as_dict() if ftc and ftc.trim else None
    return FlightResult(spec, out_t[:n], out_x[:n], out_tilt[:n], out_r[:n], out_c[:n], out_sat[:n], trim)
