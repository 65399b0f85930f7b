"""The mechanism in lockstep, for the simulated coil driver: set coil currents, advance time, read sensors.

``Plant(config, seed)`` is the C plant of ``plant.c`` (built with the kernel, ``kernel.py``) in memory this
object owns: each :meth:`Plant.advance` runs the integrator with the currents held (ideal current source, or
the RL coil of eq. 9 when ``drive.electrical = "rl"``) on sub-steps of at most ``simulation.dt_s``, and
derives on the sub-steps the gate edges, the tilt of the hanging prototype and the coil temperatures (the
sensor models are described in plant.c). Results depend only on the config, the seed and the sequence of
calls, never on the wall clock. The simulated driver's co-simulation loop (``sim_backend/cosim.c``) steps
the same memory without Python in between.

The 32 currents act on both magnets with their polarities (``drive.coupling = "machine"``, the machine as
built). With ``"paper"`` coupling both magnets are attracted by a positive current (polarity ignored), the
closest a single set of 32 currents comes to the paper's separate coil blocks.
"""

from __future__ import annotations

import ctypes as C
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from emass.protocol.errors import EmassError

from . import kernel as K
from .config import MechanismConfig, gate_deg, load_config
from .dynamics import LawSpec, Model
from .forces import coil_heat_capacity_j_per_k
from .geometry import cog_xy_m

MAX_SUB = 64
"""EM_PLANT_MAX_SUB of plant.h."""
MAX_EDGES = 256
"""EM_PLANT_EDGES of plant.h."""


class PlantInputError(EmassError, ValueError):
    """A value handed to the plant is unusable (wrong count, not finite, negative time step)."""


@dataclass(frozen=True, slots=True)
class GateEdge:
    """A change of one gate's state as the sensor reports it."""

    gate: int          # 0-based gate index
    blocked: bool      # True: the beam became blocked
    t_s: float         # reported time (true crossing + latency + jitter)
    true_t_s: float    # when the magnet body actually reached / left the beam
    magnet: int        # 0-based magnet that caused it


class Edge(C.Structure):
    """em_gate_edge."""

    _fields_ = [("t_s", C.c_double), ("true_t_s", C.c_double), ("gate", C.c_int32), ("blocked", C.c_int32),
                ("magnet", C.c_int32), ("pad", C.c_int32)]


class PlantStruct(C.Structure):
    """em_plant (plant.h)."""

    _fields_ = [
        ("T", C.c_void_p), ("run", K.Run), ("h_max_s", C.c_double), ("ideal_source", C.c_int32),
        ("unidirectional", C.c_int32), ("i_max_a", C.c_double), ("gate_deg", C.c_double * K.MAX_COILS),
        ("half_arc_deg", C.c_double), ("gate_latency_s", C.c_double), ("gate_jitter_s", C.c_double),
        ("imu_noise_deg", C.c_double), ("imu_bias_deg", C.c_double * 2), ("ambient_c", C.c_double),
        ("rth_k_per_w", C.c_double), ("tau_s", C.c_double), ("coil_r0_ohm", C.c_double),
        ("copper_coeff_per_k", C.c_double), ("pivot_l_m", C.c_double), ("g_m_s2", C.c_double),
        ("tilt_zeta", C.c_double), ("mr_over_hanging_m", C.c_double), ("seed", C.c_uint64),
        ("st", K.State), ("currents_a", C.c_double * K.MAX_COILS), ("temps_c", C.c_double * K.MAX_COILS),
        ("theta", C.c_double * 2), ("omega", C.c_double * 2), ("cover", C.c_int32 * 2),
        ("blocked_true", C.c_uint64), ("blocked_seen", C.c_uint64), ("rng", C.c_uint64),
        ("n_pending", C.c_int32), ("hot", C.c_int32), ("pending", Edge * MAX_EDGES),
        ("rec", C.c_double * (MAX_SUB * (K.REC_FIXED + K.MAX_COILS))),
    ]


_BOUND = False


def plant_lib() -> C.CDLL:
    """The kernel library with the plant's entry points typed (and its struct size checked)."""
    global _BOUND
    L = K.lib()
    if not _BOUND:
        P = C.POINTER(PlantStruct)
        L.em_plant_sizeof.restype = C.c_int32
        if L.em_plant_sizeof() != C.sizeof(PlantStruct):
            raise K.KernelBuildError(f"em_plant: C struct has {L.em_plant_sizeof()} bytes, ctypes mirror "
                                     f"{C.sizeof(PlantStruct)}")
        L.em_plant_init.argtypes = [P]
        L.em_plant_set_currents.argtypes = [P, C.POINTER(C.c_double)]
        L.em_plant_set_currents.restype = C.c_int32
        L.em_plant_set_outputs.argtypes = [P, C.c_uint32, C.c_uint32, C.c_double]
        L.em_plant_advance.argtypes = [P, C.c_double, C.POINTER(Edge), C.c_int32]
        L.em_plant_advance.restype = C.c_int32
        L.em_plant_angles.argtypes = [P, C.POINTER(C.c_double), C.POINTER(C.c_double)]
        L.em_plant_tilt.argtypes = [P, C.POINTER(C.c_double), C.c_int32]
        L.em_plant_resting.argtypes = [P]
        L.em_plant_resting.restype = C.c_int32
        _BOUND = True
    return L


class Plant:
    """The simulated mechanism (both magnets, all coils, gates, tilt, coil temperatures)."""

    def __init__(self, config: MechanismConfig | None = None, seed: int = 0) -> None:
        self.config = config or load_config()
        cfg = self.config
        self._model = Model(cfg)  # owns the force tables the struct points into
        self._n = cfg.geometry.n_coils
        self._lib = L = plant_lib()
        p = PlantStruct()
        p.T = C.addressof(self._model.handle.struct)
        p.run = self._model.run_struct(LawSpec("external"), duration_s=cfg.simulation.dt_s, n_magnets=2)
        p.st = self._model.initial_state()
        p.h_max_s = cfg.simulation.dt_s
        p.ideal_source = int(cfg.drive.electrical == "ideal")
        p.unidirectional = int(cfg.drive.driver == "unidirectional")
        p.i_max_a = cfg.drive.max_current_a
        for k in range(self._n):
            p.gate_deg[k] = gate_deg(k, self._n)
        s = cfg.sensors
        p.half_arc_deg = 0.5 * cfg.geometry.magnet_arc_deg
        p.gate_latency_s, p.gate_jitter_s = s.gate_latency_s, s.gate_jitter_s
        p.imu_noise_deg = s.imu_noise_deg
        p.imu_bias_deg[0], p.imu_bias_deg[1] = s.imu_bias_deg
        th = cfg.thermal
        p.ambient_c, p.rth_k_per_w = th.ambient_c, th.thermal_resistance_k_per_w
        p.tau_s = th.thermal_resistance_k_per_w * coil_heat_capacity_j_per_k(cfg.geometry)
        p.coil_r0_ohm = self._model.coil_r_ohm
        p.copper_coeff_per_k = cfg.drive.copper_temp_coeff_per_k
        p.pivot_l_m, p.tilt_zeta = s.pivot_to_cog_m, s.tilt_damping_ratio
        p.g_m_s2 = cfg.mechanics.gravity_m_s2
        p.mr_over_hanging_m = cfg.masses.magnet_mass_kg * cfg.geometry.radius_m / s.hanging_mass_kg
        p.seed = seed & 0xFFFF_FFFF_FFFF_FFFF
        self._p = p
        self._ref = C.byref(p)
        L.em_plant_init(self._ref)
        self._edges = (Edge * MAX_EDGES)()
        self._a = (C.c_double * 2)()
        self._v = (C.c_double * 2)()
        self._cmd = (C.c_double * self._n)()

    @property
    def address(self) -> int:
        """Address of the em_plant struct (for the C co-simulation loop)."""
        return C.addressof(self._p)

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
        C.memmove(self._cmd, np.ascontiguousarray(arr).ctypes.data, 8 * self._n)
        self._lib.em_plant_set_currents(self._ref, self._cmd)

    def set_outputs(self, energised: int, negative: int, on_a: float) -> None:
        """Coil outputs as the driver's switches: energised coils carry +on_a (-on_a where negative)."""
        self._lib.em_plant_set_outputs(self._ref, energised, negative, on_a)

    def de_energise(self) -> None:
        """All coils off (the fault path)."""
        self._lib.em_plant_set_outputs(self._ref, 0, 0, 0.0)

    # ---------------------------------------------------------------- time

    def advance(self, dt_s: float) -> list[GateEdge]:
        """Advance ``dt_s`` seconds with the commanded currents held; return the gate edges whose
        reported time (after latency and jitter) falls in this interval, in time order."""
        if not (math.isfinite(dt_s) and dt_s >= 0):
            self.de_energise()
            raise PlantInputError(f"advance: dt_s must be a finite number >= 0, got {dt_s!r}")
        out: list[GateEdge] = []
        while True:
            n = self._lib.em_plant_advance(self._ref, dt_s, self._edges, MAX_EDGES)
            for k in range(n):
                e = self._edges[k]
                out.append(GateEdge(e.gate, bool(e.blocked), e.t_s, e.true_t_s, e.magnet))
            if n < MAX_EDGES:
                return out
            dt_s = 0.0

    # ---------------------------------------------------------------- state and sensors

    @property
    def time_s(self) -> float:
        return float(self._p.st.t)

    def _angles(self) -> None:
        self._lib.em_plant_angles(self._ref, self._a, self._v)

    @property
    def angles_deg(self) -> np.ndarray:
        """True magnet angles (deg, in [0, 360)), magnet 1 then magnet 2."""
        self._angles()
        return np.array([self._a[0], self._a[1]])

    @property
    def velocities_deg_s(self) -> np.ndarray:
        self._angles()
        return np.array([self._v[0], self._v[1]])

    @property
    def resting(self) -> bool:
        """Both magnets at rest (v = 0 exactly: the kernel's stick-slip holds them)."""
        return bool(self._lib.em_plant_resting(self._ref))

    @property
    def coil_currents_a(self) -> np.ndarray:
        """Actual coil currents: the ideal source carries the (clipped) command from the instant it is
        set, which is what the kernel's next step starts with; with the RL coil (eq. 9) the present state."""
        if self._p.ideal_source:
            return np.array(self._p.currents_a[: self._n])
        return np.array(self._p.st.i[: self._n])

    @property
    def gate_blocked(self) -> tuple[bool, ...]:
        """The 32 gate states as the sensor reports them (edges applied after latency and jitter)."""
        m = self._p.blocked_seen
        return tuple(bool(m >> g & 1) for g in range(self._n))

    @property
    def gate_blocked_true(self) -> tuple[bool, ...]:
        m = self._p.blocked_true
        return tuple(bool(m >> g & 1) for g in range(self._n))

    @property
    def coil_temperature_c(self) -> np.ndarray:
        return np.array(self._p.temps_c[: self._n])

    def cog_m(self) -> tuple[float, float]:
        """(x_c, y_c) of eqs. 1-2 with the radius increase of eq. 7."""
        v = np.array([self._p.st.v[0], self._p.st.v[1]])
        x, y = cog_xy_m(self.config, self.angles_deg, v)
        return float(x), float(y)

    def tilt_deg(self) -> tuple[float, float]:
        """(roll, pitch) of the hanging prototype as the IMU reads it: true + bias + seeded noise."""
        out = (C.c_double * 2)()
        self._lib.em_plant_tilt(self._ref, out, 1)
        return float(out[0]), float(out[1])

    def tilt_true_deg(self) -> tuple[float, float]:
        out = (C.c_double * 2)()
        self._lib.em_plant_tilt(self._ref, out, 0)
        return float(out[0]), float(out[1])
