"""The mechanism in lockstep, for the simulated coil driver: set coil currents, advance time, read sensors.

``Plant(config, seed)`` keeps the integrator state between calls; each :meth:`Plant.advance` runs the C kernel
with the currents held (ideal current source, or the RL coil of eq. 9 when ``drive.electrical = "rl"``),
on sub-steps of at most ``simulation.dt_s``, and derives from the sub-steps the gate edges, the tilt of the
hanging prototype and the coil temperatures. Results depend only on the config, the seed and the sequence
of calls, never on the wall clock.

The 32 currents act on both magnets with their polarities (``drive.coupling = "machine"``, the machine as
built). With ``"paper"`` coupling both magnets are attracted by a positive current (polarity ignored), the
closest a single set of 32 currents comes to the paper's separate coil blocks.
"""

from __future__ import annotations

import ctypes as C
import math
from collections.abc import Sequence

import numpy as np
from emass.protocol.errors import EmassError

from . import kernel as K
from .config import MechanismConfig, load_config
from .dynamics import LawSpec, Model
from .forces import coil_heat_capacity_j_per_k
from .sensors import GateEdge, TiltPendulum, gate_edges, gate_states, gate_states_rows, gates_blocked

SCALAR_THERMAL_COILS = 6
"""Up to this many energised coils the thermal update computes them as scalars (the others, which carry no
current, decay in one array operation); beyond, everything runs on the whole array."""
TILT_BATCH_ROWS = 4096
"""Pending tilt sub-steps are integrated at the latest once this many have piled up (bounded memory)."""


class PlantInputError(EmassError, ValueError):
    """A value handed to the plant is unusable (wrong count, not finite, negative time step)."""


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
    """CoG (x_c, y_c) of eqs. 1-2, with each magnet on radius r + r' (eq. 7). Broadcasts over leading axes
    of ``angles_deg`` (..., 2)."""
    a = np.radians(np.asarray(angles_deg, float))
    r = cfg.geometry.radius_m
    if velocities_m_s is not None:
        r = r + radius_increase_m(cfg, velocities_m_s)
    m = cfg.masses.magnet_mass_kg
    total = cfg.total_mass_kg if total_mass_kg is None else total_mass_kg
    x = np.sum(m * r * np.sin(a), axis=-1) / total
    y = np.sum(m * r * np.cos(a), axis=-1) / total
    return x, y


class Plant:
    """The simulated mechanism (both magnets, all coils, gates, tilt, coil temperatures)."""

    def __init__(self, config: MechanismConfig | None = None, seed: int = 0) -> None:
        self.config = config or load_config()
        cfg = self.config
        self._model = Model(cfg)
        self._rng = np.random.default_rng(seed)
        self._n = cfg.geometry.n_coils
        self._run = self._model.run_struct(LawSpec("external"), duration_s=cfg.simulation.dt_s, n_magnets=2)
        self._state = self._model.initial_state()
        self._width = K.REC_FIXED + self._n
        self._currents = np.zeros(self._n)
        self._on: list[int] = []
        self._ideal_source = cfg.drive.electrical == "ideal"
        self._temps = np.full(self._n, cfg.thermal.ambient_c)
        # What the kernel's run struct holds, so that an unchanged array is not copied again per call
        # (None: not copied yet), and the resistances of the present temperatures (None: to recompute).
        self._run_currents: np.ndarray | None = None
        self._run_res: np.ndarray | None = None
        self._res: np.ndarray | None = None
        # coils whose temperature is not exactly ambient (the rest stay so while they carry no current)
        self._hot: set[int] = set()
        # tilt sub-steps not yet integrated: angle rows (each (n, 2)) at one sub-step length
        self._tilt_rows: list[np.ndarray] = []
        self._tilt_h: float | None = None
        self._tilt_count = 0
        # record buffer reused across calls (grown on demand) with its C pointer
        self._rec_buf = np.empty((0, self._width))
        self._rec_ptr = self._rec_buf.ctypes.data_as(C.POINTER(C.c_double))
        self._lib_simulate = self._model.lib.em_simulate
        self._tables_ref = C.byref(self._model.handle.struct)
        self._run_ref = C.byref(self._run)
        self._state_ref = C.byref(self._state)
        self._heat_capacity = coil_heat_capacity_j_per_k(cfg.geometry)
        self._tilt = TiltPendulum(cfg)
        self._tilt.theta = np.arctan2(self._hanging_offsets(self.angles_deg[None, :])[0], self._tilt.l_m)
        self._blocked_true = gates_blocked(self.angles_deg, cfg)
        self._blocked_seen = self._blocked_true.copy()
        self._pending: list[GateEdge] = []

    # ---------------------------------------------------------------- inputs

    def set_coil_currents(self, currents_a: Sequence[float] | np.ndarray) -> None:
        """Command all coil currents (A, signed; beyond the driver's range they are clipped as the
        hardware would: to +-i_max, and to >= 0 for a unidirectional driver). Bad input de-energises
        every coil before the error is raised."""
        arr = np.asarray(currents_a, dtype=float)
        if arr.shape != (self._n,) or not np.all(np.isfinite(arr)):
            self.de_energise()
            what = f"shape {arr.shape}" if arr.shape != (self._n,) else "a non-finite value"
            raise PlantInputError(f"set_coil_currents: need {self._n} finite currents (A), got {what}")
        lo = 0.0 if self.config.drive.driver == "unidirectional" else -self.config.drive.max_current_a
        self._currents = np.ascontiguousarray(np.clip(arr, lo, self.config.drive.max_current_a))
        self._on = np.flatnonzero(self._currents).tolist()

    def de_energise(self) -> None:
        """All coils off (the fault path)."""
        self._currents = np.zeros(self._n)
        self._on = []

    # ---------------------------------------------------------------- time

    def advance(self, dt_s: float) -> list[GateEdge]:
        """Advance ``dt_s`` seconds with the commanded currents held; return the gate edges whose
        reported time (after latency and jitter) falls in this interval, in time order."""
        if not (math.isfinite(dt_s) and dt_s >= 0):
            self.de_energise()
            raise PlantInputError(f"advance: dt_s must be a finite number >= 0, got {dt_s!r}")
        t0 = self._state.t
        if dt_s > 0:
            self._integrate(dt_s)
        if not self._pending:
            return []
        t1 = self._state.t if dt_s > 0 else t0
        if self._pending[0].t_s > t1:  # sorted by time: nothing due yet
            return []
        out = [e for e in self._pending if e.t_s <= t1]
        self._pending = [e for e in self._pending if e.t_s > t1]
        for e in out:
            self._blocked_seen[e.gate] = e.blocked
        return out

    def _integrate(self, dt_s: float) -> None:
        # Called once per device loop (1 ms) or emulator step (~100 us), so the Python around the kernel
        # is what costs. Every number is computed as before, by the same IEEE operations in the same order,
        # so results are identical (tests/sim_backend/physics/test_physics_plant_cached.py):
        # * arrays the kernel already holds are not copied again, the record buffer is reused;
        # * the gate edge search runs only when a magnet's gate coverage changed in the interval;
        # * the tilt pendulum integrates the sub-steps when the tilt is read (or many have piled up);
        # * the thermal update touches only coils that carry current or are not at ambient.
        cfg = self.config
        h_max = cfg.simulation.dt_s
        n = max(1, int(math.ceil(dt_s / h_max - 1e-9)))
        h = dt_s / n
        run = self._run
        run.dt = h
        run.n_steps = n
        run.record_every = 1
        # bulk copies into the struct's arrays (a Python loop over 2 x 32 fields costs more than the physics)
        if self._run_currents is not self._currents:
            C.memmove(C.addressof(run) + K.Run.ext_current.offset, self._currents.ctypes.data, 8 * self._n)
            self._run_currents = self._currents
        if not self._ideal_source:
            # only the RL coil's step reads the resistances (kernel.c)
            if self._res is None:
                self._res = self._resistances()
            if self._run_res is not self._res:
                C.memmove(C.addressof(run) + K.Run.coil_r_ohm.offset, self._res.ctypes.data, 8 * self._n)
                self._run_res = self._res
        if self._rec_buf.shape[0] < n:
            self._rec_buf = np.empty((max(n, 2 * self._rec_buf.shape[0]), self._width))
            self._rec_ptr = self._rec_buf.ctypes.data_as(C.POINTER(C.c_double))
        t_prev = self._state.t
        angles_prev = self.angles_deg
        rows = self._lib_simulate(self._tables_ref, self._run_ref, self._state_ref, self._rec_ptr, n)
        rec = self._rec_buf[:rows]
        r = cfg.geometry.radius_m
        angles = np.degrees(rec[:, 1:3] / r) % 360.0
        # gates: which gate (or none) each magnet covers, before and on every sub-step
        if rows <= 16:
            states = gate_states_rows([angles_prev.tolist(), *angles.tolist()], cfg)
            changed = any(st != states[0] for st in states)
            last = states[-1]
        else:
            arr = gate_states(np.vstack([angles_prev[None, :], angles]), cfg)
            changed = bool((arr != arr[0]).any())
            last = arr[-1].tolist()
        if changed:
            s = cfg.sensors
            for t_true, gate, blocked, magnet in gate_edges(t_prev, angles_prev, rec[:, 0], angles, cfg):
                jitter = self._rng.uniform(-s.gate_jitter_s, s.gate_jitter_s) if s.gate_jitter_s > 0 else 0.0
                t_seen = t_true + s.gate_latency_s + jitter
                self._pending.append(GateEdge(gate, blocked, t_seen, t_true, magnet))
            self._pending.sort(key=lambda e: e.t_s)
            # = gates_blocked(angles[-1], cfg): a gate is blocked iff a magnet covers it
            blocked_true = np.zeros(self._n, dtype=bool)
            for k in last:
                if k >= 0:
                    blocked_true[k] = True
            self._blocked_true = blocked_true
        # tilt: integrated lazily on the same sub-steps (_flush_tilt)
        if self._tilt_h is not None and h != self._tilt_h:
            self._flush_tilt()
        self._tilt_h = h
        self._tilt_rows.append(angles)
        self._tilt_count += rows
        if self._tilt_count >= TILT_BATCH_ROWS:
            self._flush_tilt()
        self._update_temperatures(rec, dt_s)

    def _update_temperatures(self, rec: np.ndarray, dt_s: float) -> None:
        """Coil temperature: exact exponential for the mean I^2 R of the interval (R at the start
        temperature). A coil without current relaxes towards t_ss = ambient exactly, so with the ideal source
        only the energised coils need their I^2 from the record, as scalars (the same IEEE operations as the
        array form, which serves the RL coil and long intervals)."""
        cfg = self.config
        rth = cfg.thermal.thermal_resistance_k_per_w
        tau = rth * self._heat_capacity
        ambient = cfg.thermal.ambient_c
        rows = rec.shape[0]
        if self._ideal_source and not self._on and not self._hot:
            return
        if self._ideal_source and rows <= 16 and len(self._on) <= SCALAR_THERMAL_COILS:
            decay = math.exp(-dt_s / tau)
            old = self._temps
            # every coil without current: t_ss = ambient exactly, one array operation
            temps = ambient + (old - ambient) * decay
            r0 = self._model.coil_r_ohm
            coeff = self.config.drive.copper_temp_coeff_per_k
            for c in self._on:
                col = rec[:, K.REC_FIXED + c].tolist()
                acc = col[0] * col[0]
                for v in col[1:]:
                    acc += v * v  # np.mean over rows: sequential sum, then / n
                i2 = acc / rows
                t_old = float(old[c])
                res = r0 * (1.0 + coeff * (t_old - 25.0))
                t_ss = ambient + i2 * res * rth
                temps[c] = t_ss + (t_old - t_ss) * decay
            self._temps = temps
            self._hot = set(np.flatnonzero(temps != ambient).tolist())
            self._res = None
            return
        res = self._resistances() if self._res is None else self._res
        i2 = np.mean(rec[:, K.REC_FIXED:] ** 2, axis=0)
        t_ss = ambient + i2 * res * rth
        self._temps = t_ss + (self._temps - t_ss) * math.exp(-dt_s / tau)
        self._hot = set(np.flatnonzero(self._temps != ambient).tolist())
        self._res = None

    def _flush_tilt(self) -> None:
        """Integrate the pending tilt sub-steps (TiltPendulum.advance over their rows, in order)."""
        if self._tilt_rows:
            assert self._tilt_h is not None
            rows = self._tilt_rows[0] if len(self._tilt_rows) == 1 else np.concatenate(self._tilt_rows)
            self._tilt.advance(self._hanging_offsets(rows), self._tilt_h)
        self._tilt_rows = []
        self._tilt_count = 0

    def _resistances(self) -> np.ndarray:
        """Coil resistances at their present temperatures (copper's temperature coefficient)."""
        d = self.config.drive
        return np.ascontiguousarray(self._model.coil_r_ohm
                                    * (1.0 + d.copper_temp_coeff_per_k * (self._temps - 25.0)), dtype=float)

    def _hanging_offsets(self, angles_deg: np.ndarray) -> np.ndarray:
        """(roll offset y_c, pitch offset x_c) per row: eqs. 1-2 with the hanging mass (as cog_xy_m)."""
        cfg = self.config
        a = np.radians(angles_deg)
        mr = cfg.masses.magnet_mass_kg * cfg.geometry.radius_m
        total = cfg.sensors.hanging_mass_kg
        out = np.empty((a.shape[0], 2))
        out[:, 0] = np.sum(mr * np.cos(a), axis=-1) / total  # roll <- y_c
        out[:, 1] = np.sum(mr * np.sin(a), axis=-1) / total  # pitch <- x_c
        return out

    # ---------------------------------------------------------------- state and sensors

    @property
    def time_s(self) -> float:
        return float(self._state.t)

    @property
    def angles_deg(self) -> np.ndarray:
        """True magnet angles (deg, in [0, 360)), magnet 1 then magnet 2."""
        r = self.config.geometry.radius_m
        return np.array([math.degrees(self._state.s[j] / r) % 360.0 for j in range(2)])

    @property
    def velocities_deg_s(self) -> np.ndarray:
        r = self.config.geometry.radius_m
        return np.array([math.degrees(self._state.v[j] / r) for j in range(2)])

    @property
    def coil_currents_a(self) -> np.ndarray:
        """Actual coil currents: the ideal source carries the (clipped) command from the instant it is
        set, which is what the kernel's next step starts with; with the RL coil (eq. 9) the present state."""
        if self._ideal_source:
            return self._currents.copy()
        return np.array(self._state.i[: self._n])

    @property
    def gate_blocked(self) -> tuple[bool, ...]:
        """The 32 gate states as the sensor reports them (edges applied after latency and jitter)."""
        return tuple(bool(b) for b in self._blocked_seen)

    @property
    def gate_blocked_true(self) -> tuple[bool, ...]:
        return tuple(bool(b) for b in self._blocked_true)

    @property
    def coil_temperature_c(self) -> np.ndarray:
        return self._temps.copy()

    def cog_m(self) -> tuple[float, float]:
        """(x_c, y_c) of eqs. 1-2 with the radius increase of eq. 7."""
        v = np.array([self._state.v[0], self._state.v[1]])
        x, y = cog_xy_m(self.config, self.angles_deg, v)
        return float(x), float(y)

    def tilt_deg(self) -> tuple[float, float]:
        """(roll, pitch) of the hanging prototype as the IMU reads it: true + bias + seeded noise."""
        s = self.config.sensors
        self._flush_tilt()
        true = np.degrees(self._tilt.theta)
        noise = self._rng.normal(0.0, s.imu_noise_deg, 2) if s.imu_noise_deg > 0 else np.zeros(2)
        val = true + np.asarray(s.imu_bias_deg) + noise
        return float(val[0]), float(val[1])

    def tilt_true_deg(self) -> tuple[float, float]:
        self._flush_tilt()
        t = np.degrees(self._tilt.theta)
        return float(t[0]), float(t[1])
