"""Re-simulate a logged run: drive the physics with the coil currents the device reported, read its sensors.

The coil driver closes its loop on gate estimates; we do not re-run that loop. A ``COIL_STATE`` is sent on
every change of the coil currents (SPEC §3.2), so the log holds the plant's *input* exactly, and the
mechanism can be replayed open loop: from the segment start (magnets at rest at the logged initial angles)
the physics kernel (:mod:`emass.sim_backend.physics`: eq. 3 with stick-slip friction, eqs. 4-7, the coil
force F = i f(z) of eq. 10 scaled by ``force_scale``) integrates each interval between two COIL_STATEs with
those currents held. What differs between log and replay is then the model alone, which is what
comparison and identification need.

The sensors are computed from the replayed path as the plant defines them (``physics/plant.c``):

* gates: 0-based gate g at g * 11.25 + 5.625 deg is blocked while a magnet body (30 mm = 8.594 deg) covers
  it; an edge is where a face crosses a beam, interpolated linearly between integrator steps, reported
  ``gate_latency_s`` later; edge pairs closer than the device's GATE_DEBOUNCE_US are dropped as the
  device's debounce does. Vectorised over the whole path (a face crossing is a change of
  ``floor((face - 5.625) / 11.25)``), so an hour of log is replayed in seconds.
* tilt: the hanging prototype as the damped pendulum of ``physics/plant.c`` driven by the CoG offset
  of eqs. 1-2 (with the hanging mass), linearised about its equilibrium tan(theta) = c / l and discretised
  exactly (zero-order hold over 1 ms), which is one linear filter over the whole run (scipy.signal.lfilter).
  At the 4 deg swings of the scenarios this differs from the plant's nonlinear pendulum by about 0.01 deg
  (the pendulum's period grows with amplitude), a fifth of the IMU noise (tests/analysis/test_resim.py).

Open loop, and re-anchored. Under a law that switches its coils every millisecond (the improved law brakes
and drives in turn), the replay is chaotic: a difference in the last bit of a time step grows tenfold every
quarter of a second (measured against the simulated driver's own plant: 1e-13 deg at the start of a plan,
1 deg after 3.7 s). A pure open-loop replay (``anchored=False``) is therefore exact to the gates' jitter for
the first seconds after the magnets start from rest, which is what identification uses (:mod:`.fit`: it
must see the gate latency, which re-anchoring would hide), and drifts apart later in a long session. The
default for comparison (``anchored=True``) re-anchors the replay at every measured gate edge: the magnet
whose face the edge puts on the beam is moved there (its velocity kept), so each edge is predicted from the
state at the edges before it, as a one-step-ahead prediction error, and the replay follows a session of
any length. An edge the replay had not made yet when it was measured is then dated by when its face would
have reached the beam at its speed.

The driver. The replay models the coil driver the device has, read from the run's logged HELLO_REPLY
(:func:`emass.analysis.runlog.driver_info`: capability BIDIRECTIONAL absent = one-way switches), not the
model config's ``drive.driver``: the kernel then carries the logged currents as that driver can (one-way:
>= 0; with the RL coil model the freewheel diode stops a current at 0). On one-way switches the COIL_STATE
currents are positive and, the magnets having opposite polarities (ARCHITECTURE.md), a positive current
pulls magnet 1 and pushes magnet 2, which the physics does by itself.

What the replay needs of the log: every state the coils were in, stamped with the time the outputs took
it. A device of protocol_minor 1 sends that as COIL_RECORD (SPEC §3.2.1; :mod:`.runlog` reads it, and reports
what it lacks as loss). An older firmware (the checked-in emulator log, tests/analysis/test_emu.py) stamped a
COIL_STATE when its frame was built and withdrew states replaced before they went out, so a third of the
states never reached the log; ``runlog`` notes that such a log's input may be incomplete.

The simulated driver is the firmware in a co-simulation whose plant is stepped on another partition of the
time line than the replay's: at stick-slip the fixed step's error differs by tens of microseconds per edge,
which the open loop amplifies under 1 ms switching. A replay of sim:// or emu:// is therefore exact only to
its re-anchoring (tests/analysis/analysis_helpers.py says how close).

:class:`ModelParams` are the parameters identification works on; everything else comes from the
:class:`~emass.sim_backend.physics.config.MechanismConfig`.
"""

from __future__ import annotations

import ctypes as C
import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import numpy as np
from emass.sim_backend.physics import kernel as K
from emass.sim_backend.physics.config import MechanismConfig, load_config
from emass.sim_backend.physics.dynamics import LawSpec, Model
from emass.sim_backend.physics.geometry import cog_xy
from scipy import linalg, signal

from .errors import ConfigError, RunDataError
from .runlog import DRIVERS, RunLog

TILT_STEP_S = 0.001
"""Grid of the tilt filter (the IMU is sampled at 100 Hz; the pendulum's period is ~0.8 s)."""
REST_PROBE_STEPS = 20
"""Steps integrated to check that stuck magnets stay stuck before the rest of an interval is skipped."""
ANCHOR_TOL_DEG = 4.0
"""A magnet is re-anchored at a gate edge only if the replay has it this close to where the edge puts it:
below half the 8.6 deg between the two places an edge of one beam can put a magnet's centre (half a body
before and after it), so the side is never in doubt, and wide enough that a replay that fell a few degrees
behind a fast passage (a 20 % speed error over a gate pitch is 2 deg) is caught again."""
ANCHOR_RECOVER_DEG = 11.25
ANCHOR_RECOVER_MARGIN_DEG = 4.0
"""Beyond ANCHOR_TOL_DEG, up to a coil pitch, a magnet is re-anchored when the edge's next explanation (the
other side of the beam, the other magnet) is this much farther: the replay is caught again where it had
drifted off between two edges instead of never following the run again."""
ANCHOR_EPS_DEG = 1e-7
ANCHOR_MIN_SPEED_DEG_S = 1.0
ANCHOR_MAX_WAIT_S = 0.05
CHUNK_STEPS = 250
"""Steps per kernel call within an interval (between two calls the replay checks for stuck magnets)."""


@dataclass(frozen=True, slots=True)
class ModelParams:
    """The identifiable parameters (SI units), named as ``emass fit --params`` takes them."""

    mu: float = 0.05
    """Coulomb friction coefficient of eq. 3 (mechanics.friction_coefficient)."""
    b: float = 0.15
    """Viscous damping of eq. 3, N s/m (mechanics.damping_n_s_per_m)."""
    force_scale: float = 1.0
    """Multiplies the coil force profile f(z) of eq. 10 (mechanics.force_scale)."""
    gate_latency_s: float = 0.0002
    """Optical gate + input filter delay (sensors.gate_latency_s)."""
    mu_static_ratio: float = 1.0
    """Static / kinetic friction (mechanics.static_friction_ratio)."""
    pivot_to_cog_m: float = 0.15
    """Pendulum length of the hanging prototype (sensors.pivot_to_cog_m)."""
    tilt_damping_ratio: float = 0.05
    """Damping ratio of the pendulum (sensors.tilt_damping_ratio)."""

    CONFIG_KEYS = {
        "mu": "mechanics.friction_coefficient",
        "b": "mechanics.damping_n_s_per_m",
        "force_scale": "mechanics.force_scale",
        "gate_latency_s": "sensors.gate_latency_s",
        "mu_static_ratio": "mechanics.static_friction_ratio",
        "pivot_to_cog_m": "sensors.pivot_to_cog_m",
        "tilt_damping_ratio": "sensors.tilt_damping_ratio",
    }

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    @classmethod
    def from_config(cls, cfg: MechanismConfig) -> ModelParams:
        m, s = cfg.mechanics, cfg.sensors
        return cls(
            mu=m.friction_coefficient,
            b=m.damping_n_s_per_m,
            force_scale=m.force_scale,
            gate_latency_s=s.gate_latency_s,
            mu_static_ratio=m.static_friction_ratio,
            pivot_to_cog_m=s.pivot_to_cog_m,
            tilt_damping_ratio=s.tilt_damping_ratio,
        )

    def to_config(self, cfg: MechanismConfig) -> MechanismConfig:
        """``cfg`` with these parameters (validated by the physics config: out of range is a ConfigError)."""
        return cfg.replace(**{self.CONFIG_KEYS[k]: v for k, v in asdict(self).items()})

    def with_values(self, **values: float) -> ModelParams:
        unknown = sorted(set(values) - set(self.names()))
        if unknown:
            raise ConfigError(f"unknown model parameter {unknown[0]!r} (known: {', '.join(self.names())})")
        return replace(self, **{k: float(v) for k, v in values.items()})


@dataclass
class SimTrace:
    """The replayed path and its sensor readings, on the device clock (seconds)."""

    t_s: np.ndarray
    angle_deg: np.ndarray
    """(N, 2) unwrapped magnet angles (deg) at the integrator steps."""
    velocity_deg_s: np.ndarray
    edge_t_s: np.ndarray
    """Reported gate edge times (true crossing + latency), debounced, sorted."""
    edge_gate: np.ndarray
    edge_blocked: np.ndarray
    edge_magnet: np.ndarray
    tilt_t_s: np.ndarray
    tilt_deg: np.ndarray
    """(M, 2) true roll, pitch (deg) on the tilt grid (no IMU bias, no noise)."""
    hanging_mass_kg: float
    magnet_mass_kg: float
    radius_m: float
    recoveries: int = 0
    """Re-anchorings by more than ANCHOR_TOL_DEG: the replay had drifted off between two edges."""

    def angles_at(self, t_s: np.ndarray) -> np.ndarray:
        """(n, 2) angles (deg, wrapped to [0, 360)) at the given device times."""
        t = np.asarray(t_s, float)
        out = np.stack([np.interp(t, self.t_s, self.angle_deg[:, j]) for j in range(2)], axis=-1)
        return out % 360.0

    def tilt_at(self, t_s: np.ndarray) -> np.ndarray:
        t = np.asarray(t_s, float)
        return np.stack([np.interp(t, self.tilt_t_s, self.tilt_deg[:, j]) for j in range(2)], axis=-1)

    def cog_at(self, t_s: np.ndarray, total_mass_kg: float) -> np.ndarray:
        """(n, 2) CoG (x_c, y_c) in metres, eqs. 1-2 (without the small eq. 7 radius increase)."""
        return cog_xy(self.angles_at(t_s), self.magnet_mass_kg, self.radius_m, total_mass_kg)


def run_ref(run: K.Run, n_steps: int) -> Any:
    """``run`` set to integrate ``n_steps``, by reference for the kernel."""
    run.n_steps = n_steps
    return C.byref(run)


class _PathBuffer:
    """Preallocated (t, s, v) of a replay, filled from the kernel's record rows (first five columns)."""

    def __init__(self, capacity: int) -> None:
        self.rows = np.empty((capacity, 5))
        self.n = 0

    def add(self, rec: np.ndarray, rows: int) -> None:
        if self.n + rows > len(self.rows):  # not expected: the capacity counts every step
            self.rows = np.vstack([self.rows, np.empty((max(rows, len(self.rows)), 5))])
        self.rows[self.n:self.n + rows] = rec[:rows, :5]
        self.n += rows

    def add_point(self, t: float, s1: float, s2: float, v1: float, v2: float) -> None:
        self.add(np.array([[t, s1, s2, v1, v2]]), 1)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        r = self.rows[: self.n]
        return r[:, 0], r[:, 1:3], r[:, 3:5]  # views: an hour of replay is 18 million rows


class Resimulator:
    """Open-loop replay of logged coil currents through the physics kernel (see the module docstring)."""

    def __init__(self, config: MechanismConfig | None = None) -> None:
        self.config = config or load_config()
        self.model = Model(self.config)
        self.base = ModelParams.from_config(self.config)
        g = self.config.geometry
        self._pitch = g.coil_pitch_deg
        self._half = 0.5 * g.magnet_arc_deg
        self._r = g.radius_m
        self._n = g.n_coils
        self.recoveries = 0

    # ---------------------------------------------------------------- integration

    def _run_struct(self, params: ModelParams, driver: str | None = None) -> K.Run:
        run = self.model.run_struct(LawSpec("external"), duration_s=self.config.simulation.dt_s, n_magnets=2)
        if driver is not None:
            # the device's driver, not the config's (runlog.driver_info): the kernel clips the logged
            # currents as that driver can carry them (one-way: >= 0) and a one-way RL coil freewheels to 0
            if driver not in DRIVERS:
                raise ConfigError(f"unknown coil driver {driver!r} (known: {', '.join(DRIVERS)})")
            run.driver = DRIVERS.index(driver)
        run.mu = params.mu
        run.b = params.b
        run.force_scale = params.force_scale
        run.mu_static_ratio = params.mu_static_ratio
        run.record_every = 1
        return run

    def integrate(
        self,
        coil_t_s: np.ndarray,
        coil_a: np.ndarray,
        t0_s: float,
        t_end_s: float,
        initial_deg: tuple[float, float],
        params: ModelParams,
        driver: str | None = None,
    ) -> tuple[np.ndarray, ...]:
        """(t, s, v) at every integrator step from ``t0_s`` to ``t_end_s``; s, v (N, 2) in m and m/s;
        ``driver`` (``bidirectional`` / ``unidirectional``) overrides the config's drive.driver."""
        t, s, v, _ = self.integrate_anchored(coil_t_s, coil_a, t0_s, t_end_s, initial_deg, params,
                                             driver=driver)
        return t, s, v

    def integrate_anchored(
        self,
        coil_t_s: np.ndarray,
        coil_a: np.ndarray,
        t0_s: float,
        t_end_s: float,
        initial_deg: tuple[float, float],
        params: ModelParams,
        anchors: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
        driver: str | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[tuple[int, int, float]]]:
        """Like :meth:`integrate`, re-anchored at ``anchors`` = (true edge times, gate, blocked): at each,
        the magnet whose face the edge puts on the beam is moved there (velocity kept), if the replay has it
        within ANCHOR_TOL_DEG. Returns also the corrections as (index of the sample after it, gate, time at
        which the replay's own face would have reached the beam, for an edge it had not made yet)."""
        if t_end_s <= t0_s:
            raise RunDataError(f"nothing to re-simulate: end {t_end_s:.6f} s is not after start {t0_s:.6f} s")
        if coil_a.ndim != 2 or coil_a.shape[1] < self._n or len(coil_a) != len(coil_t_s):
            raise RunDataError(f"coil currents must be (K, {self._n}) with K times, got {coil_a.shape}")
        lib = self.model.lib
        tables = C.byref(self.model.handle.struct)
        run = self._run_struct(params, driver)
        st = self.model.initial_state(initial_deg)
        st.t = t0_s
        st_ref = C.byref(st)
        h_max = self.config.simulation.dt_s
        ideal = self.config.drive.electrical == "ideal"
        width = K.REC_FIXED + self._n
        # interval boundaries: t0, every coil change and anchor inside (t0, t_end), t_end; the currents of an
        # interval are the last logged ones at its start (zero before the first COIL_STATE)
        inner = coil_t_s[(coil_t_s > t0_s) & (coil_t_s < t_end_s)]
        if anchors is not None and len(anchors[0]):
            in_a = (anchors[0] > t0_s) & (anchors[0] < t_end_s)
            a_t, a_gate, a_blocked = anchors[0][in_a], anchors[1][in_a], anchors[2][in_a]
            order = np.argsort(a_t, kind="stable")
            a_t, a_gate, a_blocked = a_t[order], a_gate[order], a_blocked[order]
        else:
            a_t, a_gate, a_blocked = np.zeros(0), np.zeros(0, int), np.zeros(0, bool)
        times = np.unique(np.concatenate([[t0_s], inner, a_t, [t_end_s]]))
        row = np.searchsorted(coil_t_s, times, side="right") - 1
        spans = np.diff(times)
        steps = np.maximum(1, np.ceil(spans / h_max - 1e-9).astype(np.int64))
        out = _PathBuffer(int(steps.sum()) + 2 * len(times) + 1)
        out.add_point(t0_s, st.s[0], st.s[1], 0.0, 0.0)
        scratch = np.zeros((CHUNK_STEPS, width))
        ptr = scratch.ctypes.data_as(C.POINTER(C.c_double))
        zeros = np.zeros(self._n)
        last_row = -2
        ai = 0
        jumps: list[tuple[int, int, float]] = []
        for k in range(len(times) - 1):
            n = int(steps[k])
            c = coil_a[row[k], : self._n] if row[k] >= 0 else zeros
            if row[k] != last_row:
                for i in range(self._n):
                    run.ext_current[i] = float(c[i])
                last_row = row[k]
            run.dt = spans[k] / n
            # With an ideal current source the currents are constant over the interval, so once both
            # magnets are stuck (v = 0 and a probe of a few steps moves nothing: the applied force is within
            # static friction) they stay stuck to its end, and the rest is skipped. The RL coil's current
            # changes within an interval: there every step is integrated.
            can_skip = ideal or not c.any()
            remaining = n
            while remaining > 0:
                if can_skip and remaining > 2 * REST_PROBE_STEPS and st.v[0] == 0.0 and st.v[1] == 0.0:
                    s_before = (st.s[0], st.s[1])
                    out.add(scratch, lib.em_simulate(tables, run_ref(run, REST_PROBE_STEPS), st_ref, ptr,
                                                     REST_PROBE_STEPS))
                    remaining -= REST_PROBE_STEPS
                    if st.v[0] == 0.0 and st.v[1] == 0.0 and (st.s[0], st.s[1]) == s_before:
                        st.t = times[k + 1]
                        out.add_point(times[k + 1], st.s[0], st.s[1], 0.0, 0.0)
                        break
                chunk = min(remaining, CHUNK_STEPS)
                out.add(scratch, lib.em_simulate(tables, run_ref(run, chunk), st_ref, ptr, chunk))
                remaining -= chunk
            st.t = times[k + 1]  # exactly on the boundary (the steps' sum may differ in the last bit)
            while ai < len(a_t) and a_t[ai] <= times[k + 1]:
                jump = self._anchor(st, int(a_gate[ai]), bool(a_blocked[ai]))
                if jump is not None:
                    out.add_point(st.t, st.s[0], st.s[1], st.v[0], st.v[1])
                    jumps.append((out.n - 1, int(a_gate[ai]), st.t + jump))
                ai += 1
        t, s_out, v_out = out.arrays()
        return t, s_out, v_out, jumps

    def _anchor(self, st: K.State, gate: int, blocked: bool) -> float | None:
        """Move the magnet that made this edge to where the edge says it is; returns the time its replayed
        face still needed to reach the beam (0 if it was past it), None if no magnet is near enough."""
        r = self._r
        beam = (gate + 0.5) * self._pitch
        cands: list[tuple[float, int, float, float]] = []
        for j in range(2):
            a = math.degrees(st.s[j] / r)
            beam_u = a + ((beam - a + 180.0) % 360.0 - 180.0)  # the beam on the magnet's unwrapped scale
            for side in (-1.0, 1.0):  # the centre half a body below / above the beam
                c = beam_u + side * self._half
                cands.append((abs(a - c), j, c, side))
        cands.sort()
        d, j, c, side = cands[0]
        # near: the edge is this magnet's; farther (a replay that drifted away between edges, e.g. two magnets
        # pushing each other for a while): only if no other magnet or side comes close to explaining it
        if d > ANCHOR_TOL_DEG and (d > ANCHOR_RECOVER_DEG or cands[1][0] - d < ANCHOR_RECOVER_MARGIN_DEG):
            return None
        a = math.degrees(st.s[j] / r)
        # covered iff the centre is inside the half body of the beam: put it just on the measured side
        inside = -side
        target = c + (inside if blocked else -inside) * ANCHOR_EPS_DEG
        v_deg = abs(math.degrees(st.v[j] / r))
        # the replay had not made this edge yet when its face is still on the far side of the beam
        was_covered = abs(a - (c - side * self._half)) < self._half
        late = was_covered != blocked
        wait = min(abs(target - a) / max(v_deg, ANCHOR_MIN_SPEED_DEG_S), ANCHOR_MAX_WAIT_S) if late else 0.0
        if abs(target - a) > ANCHOR_TOL_DEG:
            self.recoveries += 1
        st.s[j] = math.radians(target) * r
        return wait

    # ---------------------------------------------------------------- sensors

    def gate_edges(self, t: np.ndarray, angle_deg: np.ndarray,
                   jumps: list[tuple[int, int, float]] | None = None) -> tuple[np.ndarray, ...]:
        """True edges (t, gate, blocked, magnet) along a path of unwrapped angles (N, 2), time order. A
        re-anchoring (``jumps`` from :meth:`integrate_anchored`) that moves a face across its beam is the
        replay's edge, at the time its face would have got there."""
        pitch, half = self._pitch, self._half
        g0 = 0.5 * pitch
        cand_k: list[np.ndarray] = []
        cand_level: list[np.ndarray] = []
        cand_face: list[np.ndarray] = []
        cand_mag: list[np.ndarray] = []
        for j in range(2):
            for sign in (1.0, -1.0):
                face = angle_deg[:, j] + sign * half
                q = np.floor((face - g0) / pitch)
                k = np.nonzero(q[1:] != q[:-1])[0]
                if len(k) == 0:
                    continue
                level = np.maximum(q[k], q[k + 1])  # the beam crossed between samples k and k+1
                cand_k.append(k)
                cand_level.append(level)
                cand_face.append(np.full(len(k), sign))
                cand_mag.append(np.full(len(k), j))
        if not cand_k:
            empty = np.zeros(0)
            return empty, empty.astype(int), empty.astype(bool), empty.astype(int)
        k = np.concatenate(cand_k)
        level = np.concatenate(cand_level)
        face_sign = np.concatenate(cand_face)
        mag = np.concatenate(cand_mag)
        beam = g0 + level * pitch
        gate = (level.astype(np.int64) % self._n).astype(int)

        def covered(rows: np.ndarray) -> np.ndarray:
            d = (angle_deg[rows, :] - beam[:, None] + 180.0) % 360.0 - 180.0
            return np.any(np.abs(d) < half, axis=1)

        before, after = covered(k), covered(k + 1)
        changed = before != after
        k, beam, gate, mag, face_sign, after = (
            k[changed],
            beam[changed],
            gate[changed],
            mag[changed],
            face_sign[changed],
            after[changed],
        )
        f0 = angle_deg[k, mag] + face_sign * half
        f1 = angle_deg[k + 1, mag] + face_sign * half
        w = np.where(f1 != f0, (beam - f0) / np.where(f1 != f0, f1 - f0, 1.0), 1.0)
        te = t[k] + np.clip(w, 0.0, 1.0) * (t[k + 1] - t[k])
        if jumps:
            j_idx = np.array([x[0] for x in jumps])
            j_gate = np.array([x[1] for x in jumps])
            j_time = np.array([x[2] for x in jumps])
            pos = np.searchsorted(j_idx, k + 1)
            hit = (pos < len(j_idx)) & (j_idx[np.minimum(pos, len(j_idx) - 1)] == k + 1)
            hit &= j_gate[np.minimum(pos, len(j_idx) - 1)] == gate
            te = np.where(hit, j_time[np.minimum(pos, len(j_idx) - 1)], te)
        # two faces crossing the same beam in one step report one change (as the plant does)
        order = np.lexsort((gate, te))
        te, gate, after, mag = te[order], gate[order], after[order], mag[order]
        if len(te) > 1:
            dup = np.zeros(len(te), bool)
            dup[1:] = (np.diff(k[order]) == 0) & (np.diff(gate) == 0)
            te, gate, after, mag = te[~dup], gate[~dup], after[~dup], mag[~dup]
        return te, gate, after, mag

    @staticmethod
    def debounce(
        t: np.ndarray, gate: np.ndarray, blocked: np.ndarray, mag: np.ndarray, hold_s: float
    ) -> np.ndarray:
        """Mask of the edges the device reports: an edge followed on the same gate within ``hold_s`` is a
        glitch, and it and the edge that ends it are dropped (device: level stable for GATE_DEBOUNCE_US)."""
        keep = np.ones(len(t), bool)
        if hold_s <= 0 or len(t) < 2:
            return keep
        order = np.lexsort((t, gate))
        tg, gg = t[order], gate[order]
        short = (np.diff(gg) == 0) & (np.diff(tg) < hold_s)
        i = 0
        while i < len(short):
            if short[i] and keep[order[i]]:
                keep[order[i]] = keep[order[i + 1]] = False
                i += 2
                continue
            i += 1
        return keep

    def tilt(
        self, t: np.ndarray, angle_deg: np.ndarray, t0_s: float, t_end_s: float, params: ModelParams
    ) -> tuple[np.ndarray, np.ndarray]:
        """True roll, pitch (deg) of the hanging prototype on a TILT_STEP_S grid (module docstring)."""
        cfg = self.config
        grid = np.arange(t0_s, t_end_s + TILT_STEP_S, TILT_STEP_S)
        ang = np.stack([np.interp(grid, t, angle_deg[:, j]) for j in range(2)], axis=-1)
        cog = cog_xy(ang, cfg.masses.magnet_mass_kg, self._r, cfg.sensors.hanging_mass_kg)
        # roll <- y_c, pitch <- x_c (sensors.py: roll dips the +y side, pitch the +x side)
        offsets = np.stack([cog[:, 1], cog[:, 0]], axis=-1)
        length = params.pivot_to_cog_m
        u = np.arctan2(offsets, length)  # equilibrium angle of the nonlinear pendulum, tan(theta) = c / l
        w0 = math.sqrt(cfg.mechanics.gravity_m_s2 / length)
        zeta = params.tilt_damping_ratio
        a = np.array([[0.0, 1.0], [-w0 * w0, -2.0 * zeta * w0]])
        bvec = np.array([[0.0], [w0 * w0]])
        ad = linalg.expm(a * TILT_STEP_S)
        bd = np.linalg.solve(a, (ad - np.eye(2)) @ bvec)
        num, den = signal.ss2tf(ad, bd, np.array([[1.0, 0.0]]), np.zeros((1, 1)))
        num = num[0]
        zi0 = signal.lfilter_zi(num, den)
        out = np.empty_like(u)
        for axis in range(2):
            # start at rest in the equilibrium of the first offset (the plant starts its pendulum there)
            out[:, axis], _ = signal.lfilter(num, den, u[:, axis], zi=zi0 * u[0, axis])
        return grid, np.degrees(out)

    # ---------------------------------------------------------------- the whole replay

    def driver_of(self, run: RunLog) -> str:
        """The driver the replay of ``run`` models: the device's (runlog.driver_info), else the config's."""
        return run.driver.driver or self.config.drive.driver

    def simulate(
        self,
        run: RunLog,
        params: ModelParams | None = None,
        *,
        with_tilt: bool = True,
        t_end_s: float | None = None,
        anchored: bool = True,
    ) -> SimTrace:
        """Replay ``run`` from its segment start to its replay end (or ``t_end_s``) with ``params``;
        ``anchored``: re-anchored at every measured gate edge (module docstring), else purely open loop."""
        p = params or self.base
        t0 = run.segment_start_s
        t1 = run.replay_end_s if t_end_s is None else t_end_s
        anchors = None
        if anchored and len(run.anchor_t_s):
            anchors = (run.anchor_t_s - p.gate_latency_s, run.anchor_gate, run.anchor_blocked)
        self.recoveries = 0
        t, s, v, jumps = self.integrate_anchored(run.coil_t_s, run.coil_a, t0, t1, run.initial_deg, p,
                                                 anchors, driver=self.driver_of(run))
        t = np.ascontiguousarray(t)  # searched and interpolated many times by the comparison
        ang = np.degrees(s / self._r)
        te, gate, blocked, mag = self.gate_edges(t, ang, jumps)
        te = te + p.gate_latency_s
        hold = float(run.params.get("GATE_DEBOUNCE_US", 0.0)) * 1e-6
        keep = self.debounce(te, gate, blocked, mag, hold)
        if with_tilt:
            tg, tilt = self.tilt(t, ang, t0, t1, p)
        else:
            tg, tilt = np.array([t0, t1]), np.zeros((2, 2))
        cfg = self.config
        return SimTrace(
            t_s=t,
            angle_deg=ang,
            velocity_deg_s=np.degrees(v / self._r),
            edge_t_s=te[keep],
            edge_gate=gate[keep],
            edge_blocked=blocked[keep],
            edge_magnet=mag[keep],
            tilt_t_s=tg,
            tilt_deg=tilt,
            hanging_mass_kg=cfg.sensors.hanging_mass_kg,
            magnet_mass_kg=cfg.masses.magnet_mass_kg,
            radius_m=self._r,
            recoveries=self.recoveries,
        )
