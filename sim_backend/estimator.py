"""Magnet position estimator from the optical gates, as the coil-driver firmware does it.

The device's controller never sees the true magnet positions: it sees gate edges (gate index, blocked or
cleared, device time) and its own coil commands. This module turns those edges into an angle and an angular
velocity per magnet (paper convention: degrees from the y axis towards the x axis).

Geometry (ARCHITECTURE.md, paper Section 3.3): 0-based gate ``g`` sits at ``g·11.25° + 5.625°``, between
coil ``g`` and coil ``g+1``. A magnet body 30 mm long covers 8.594° of arc at r = 0.2 m, less than the
11.25° between two gates, so a magnet blocks at most one gate at a time and a magnet resting at a coil centre
blocks none. What the gates tell:

* a gate going *blocked*: a magnet's leading face is at the beam, so its centre is half a body length before
  the gate in the direction it came from (the only neighbouring slot a magnet can come from);
* a gate *cleared*: its trailing face is at the beam; whether it went through or turned back inside the beam
  is decided from the coil currents the device commanded while it was in the beam, the time the beam stayed
  blocked against the entry speed, and the motion model's prediction (see
  :meth:`GateEstimator._decide_pass`). The guess is revisable: the other side of the cleared gate is kept,
  and a next block that only that side explains adopts it instead of declaring the magnet lost;
* speed: the slot between two beams (11.25 − 8.594 = 2.656°) divided by the time from clearing one gate to
  blocking the next (the *entry speed*), a body length divided by the time a beam stayed blocked, or the
  gate pitch over the time between blocking two neighbouring gates when a clear was missed.

Between edges the estimate is *predicted*, and always kept where the gates allow it to be (between two
gates: within the slot's coil centre ± 1.33°, since a magnet cannot leave a slot without blocking a gate;
in a beam: within half a body length of it):

* with a :class:`MotionModel` (what the simulated driver uses: :class:`PhysicsMotionModel`, the force
  tables a firmware would carry as a lookup table), eq. 3 is integrated from the device's own coil
  currents, the magnets' repulsion, Coulomb friction and damping; the speed after a reversal is bounded
  from the time the beam stayed blocked (see :meth:`GateEstimator._on_cleared`);
* without one, by dead reckoning with a friction-like speed decay.

A blocked gate that neither magnet can have reached from its slot (nor from the other side of its last
cleared gate) is inconsistent with the estimate: that magnet is *lost* (SPEC §3.6 fault ``MAGNET_LOST``).

Relation to the firmware (``firmware_arduino/core/fw_estimator.*``, a fixed-point port of this module): its
three refinements (DESIGN.md, "Magnet estimation") are taken back here: the revisable guess, the entry
speed over the slot just crossed, and the pass/reversal rule from the coil outputs during the stay. Where
this module differs, on purpose: with a model, the *measured* entry speed starts the model's run through
the beam, where the firmware's model mode keeps the model's own speed, which carries the model's force and
friction error (20 % high where eq. 13 on scenario I lost magnet 2; with it the improved law misses its
±30 % model-error target, tests/sim_backend/physics/test_physics_improved_gates.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

COIL_COUNT = 32
RADIUS_M = 0.2
MAGNET_LENGTH_M = 0.030


def wrap_deg(angle_deg: float) -> float:
    """Angle in [0, 360)."""
    a = math.fmod(angle_deg, 360.0)
    return a + 360.0 if a < 0 else a


def _sign(x: float) -> int:
    return 1 if x > 0 else (-1 if x < 0 else 0)


def signed_diff_deg(a_deg: float, b_deg: float) -> float:
    """Shortest signed arc a − b in (−180, 180]."""
    d = math.fmod(a_deg - b_deg, 360.0)
    if d > 180.0:
        d -= 360.0
    elif d <= -180.0:
        d += 360.0
    return d


@dataclass(slots=True)
class EstimatorConfig:
    """Geometry and tuning of the gate estimator (SI units; angles in degrees)."""

    coil_count: int = COIL_COUNT
    radius_m: float = RADIUS_M
    magnet_length_m: float = MAGNET_LENGTH_M
    # Dead reckoning between edges lets the estimated speed decay with this time constant: with no gate edge
    # the magnet is being braked (friction, the holding coil), so a constant-speed guess would overshoot.
    velocity_decay_s: float = 0.5
    # With the speed decayed below this, the best position guess in a slot is its coil centre: a magnet at
    # rest between two gates is held there by the coil it was driven to (eqs. 12-13 keep that coil on).
    rest_speed_deg_s: float = 2.0
    rest_relax_s: float = 0.2
    # integration step of the model-based prediction
    model_step_s: float = 0.0005
    # how late a gate edge may arrive after the prediction reached the gate (latency + jitter + debounce)
    edge_grace_s: float = 0.002
    # no estimate is faster than this (the physics model reaches ~1100 deg/s; firmware kMaxSpeedMdegS)
    max_speed_deg_s: float = 2000.0
    # a coasting or braked magnet took for a pass only if entry speed x blocked time lies within
    # [pass_min_bodies, 2] body lengths (see GateEstimator._decide_pass)
    pass_min_bodies: float = 0.7

    @property
    def pitch_deg(self) -> float:
        return 360.0 / self.coil_count

    @property
    def half_body_deg(self) -> float:
        """Half the magnet's length as an arc (4.297° for 30 mm at r = 0.2 m)."""
        return math.degrees(self.magnet_length_m / self.radius_m) / 2.0

    def gate_deg(self, gate: int) -> float:
        """Angle of 0-based gate ``gate`` (between coil ``gate`` and coil ``gate+1``)."""
        return (gate % self.coil_count) * self.pitch_deg + self.pitch_deg / 2.0

    def slot_of(self, angle_deg: float) -> int:
        """Index of the coil whose slot (between its two gates) contains ``angle_deg``."""
        return int(math.floor(wrap_deg(angle_deg) / self.pitch_deg + 0.5)) % self.coil_count


@dataclass(slots=True)
class MagnetEstimate:
    """What the estimator believes about one magnet."""

    angle_deg: float
    velocity_deg_s: float = 0.0
    valid: bool = True
    lost: bool = False
    # gate currently blocked by this magnet, or None; with the direction it entered (+1 / −1) and when
    in_gate: int | None = None
    entry_dir: int = 0
    entry_time_s: float = 0.0
    entry_speed_deg_s: float = 0.0
    # last gate this magnet blocked and when (for the pitch / transit-time speed)
    last_block_gate: int | None = None
    last_block_time_s: float = -math.inf
    last_update_s: float = 0.0
    # entry speed measured from the slot (or pitch) just crossed, not a guess
    entry_known: bool = False
    # while in a beam: seconds the device's coils pushed it along (+) / against (−) its entry direction
    drive_s: float = 0.0
    # last gate this magnet cleared (None once it blocked one since), the side it was taken to leave it
    # to, and when
    last_clear_gate: int | None = None
    last_clear_dir: int = 0
    last_clear_time_s: float = -math.inf
    # the other side of the last cleared gate, while the pass/reversal guess may still be proved wrong
    alt_angle_deg: float | None = None
    # since when the prediction has been held at a gate it should have reached (None: not held)
    clamped_since_s: float | None = None


@dataclass(slots=True)
class EstimatorStats:
    """Counters of what the estimator has seen (for logs and tests)."""

    edges: int = 0
    passes: int = 0
    reversals: int = 0
    corrected: int = 0
    """Pass/reversal guesses a later block proved wrong (and corrected)."""
    inconsistent: int = 0


@dataclass(slots=True)
class LostEvent:
    """A gate edge no magnet can explain: ``magnet`` (0 or 1) is declared lost."""

    magnet: int
    gate: int
    time_s: float


class GateEstimator:
    """Two-magnet estimator fed with debounced gate edges (see the module docstring)."""

    def __init__(self, initial_deg: tuple[float, float], config: EstimatorConfig | None = None,
                 time_s: float = 0.0, model: MotionModel | None = None) -> None:
        self.config = config or EstimatorConfig()
        self.model = model
        """With a model, the estimate is predicted between edges from the device's own coil currents
        (:meth:`set_coil_currents`); without, it is dead-reckoned with a decaying speed."""
        self.stats = EstimatorStats()
        self.magnets: list[MagnetEstimate] = []
        self._t = time_s
        self._currents: list[float] = [0.0] * self.config.coil_count
        self.reset(initial_deg, time_s)

    def set_coil_currents(self, currents_a: list[float], time_s: float) -> None:
        """The currents the device commands from ``time_s`` on (the model's prediction, and the
        pass/reversal decision of a magnet in a beam)."""
        self.predict(time_s)
        self._book_drive(time_s)
        self._currents = [float(c) for c in currents_a]

    def _book_drive(self, time_s: float) -> None:
        """Add the time since the last booking to the drive of each magnet in a beam (the currents held)."""
        dt = time_s - self._drive_t
        if dt <= 0.0:
            return
        self._drive_t = time_s
        for j, m in enumerate(self.magnets):
            if m.in_gate is not None:
                m.drive_s += self._gate_drive_sign(j) * dt

    def _gate_drive_sign(self, j: int) -> int:
        """Sign of the force along its entry direction on magnet ``j`` in gate g's beam, from the two coils
        beside the gate (g below, g+1 above; farther coils are "too far", paper Section 3.3.3): a coil pulls
        a magnet with polarity·current > 0 towards its centre and pushes one with < 0 away."""
        m = self.magnets[j]
        assert m.in_gate is not None
        n = self.config.coil_count
        p = POLARITIES[j]
        below = p * self._currents[m.in_gate % n]
        above = p * self._currents[(m.in_gate + 1) % n]
        f = _sign(_sign(above) - _sign(below))
        return f if m.entry_dir >= 0 else -f

    # ------------------------------------------------------------------ state

    def reset(self, angles_deg: tuple[float, float], time_s: float) -> None:
        """Set both estimates (park positions at start, or SET_ESTIMATE): valid, at rest, not lost."""
        self.magnets = [MagnetEstimate(angle_deg=wrap_deg(a), last_update_s=time_s) for a in angles_deg]
        self._t = time_s
        self._drive_t = time_s

    def angles_deg(self) -> tuple[float, float]:
        return (self.magnets[0].angle_deg, self.magnets[1].angle_deg)

    def velocities_deg_s(self) -> tuple[float, float]:
        return (self.magnets[0].velocity_deg_s, self.magnets[1].velocity_deg_s)

    def flags(self) -> int:
        """MAGNET_STATE.flags (SPEC §3.2): bit0/1 estimate valid, bit2/3 magnet lost."""
        f = 0
        for i, m in enumerate(self.magnets):
            if m.valid and not m.lost:
                f |= 1 << i
            if m.lost:
                f |= 1 << (2 + i)
        return f

    # ------------------------------------------------------------------ time

    def predict(self, time_s: float) -> None:
        """Predict both magnets up to ``time_s`` (call before using the estimate)."""
        if self.model is not None:
            self._predict_model(time_s)
            return
        cfg = self.config
        for m in self.magnets:
            dt = time_s - m.last_update_s
            if dt <= 0:
                continue
            m.last_update_s = time_s
            if m.lost or not m.valid:
                continue
            decay = math.exp(-dt / cfg.velocity_decay_s)
            # distance travelled while the speed decays exponentially: v·τ·(1 − e^(−dt/τ))
            travel = m.velocity_deg_s * cfg.velocity_decay_s * (1.0 - decay)
            m.velocity_deg_s *= decay
            angle = m.angle_deg + travel
            if m.in_gate is not None:
                # inside a beam the centre is within half a body length of the gate
                g = cfg.gate_deg(m.in_gate)
                lim = cfg.half_body_deg
                off = max(-lim, min(lim, signed_diff_deg(angle, g)))
                m.angle_deg = wrap_deg(g + off)
            else:
                centre = cfg.slot_of(m.angle_deg) * cfg.pitch_deg
                off = signed_diff_deg(angle, centre)
                lim = cfg.pitch_deg / 2.0 - cfg.half_body_deg
                if abs(off) > lim:
                    # it would have blocked a gate by now, and none did: it stopped (or turned) before
                    off = math.copysign(lim, off)
                    m.velocity_deg_s = 0.0
                if abs(m.velocity_deg_s) < cfg.rest_speed_deg_s:
                    off *= math.exp(-dt / cfg.rest_relax_s)
                m.angle_deg = wrap_deg(centre + off)

    def _predict_model(self, time_s: float) -> None:
        """Integrate eq. 3 with the model's forces (semi-implicit Euler, Coulomb friction that can stop a
        magnet but never push it), then keep each magnet where the gates say it can be."""
        assert self.model is not None
        cfg = self.config
        step = cfg.model_step_s
        if not any(self._currents) and all(m.velocity_deg_s == 0.0 for m in self.magnets):
            acc, lim = self.model.accelerations(self.angles_deg(), (0.0, 0.0), self._currents)
            if abs(acc[0]) <= lim[0] and abs(acc[1]) <= lim[1]:
                # at rest, coils off, repulsion within static friction: nothing moves
                self._t = max(self._t, time_s)
                for m in self.magnets:
                    m.last_update_s = self._t
                return
        while self._t < time_s - 1e-12:
            h = min(step, time_s - self._t)
            self._t += h
            acc, lim = self.model.accelerations(self.angles_deg(), self.velocities_deg_s(), self._currents)
            for j, m in enumerate(self.magnets):
                m.last_update_s = self._t
                if m.lost or not m.valid:
                    continue
                v, a, mu = m.velocity_deg_s, acc[j], lim[j]
                if v == 0.0 and abs(a) <= mu:
                    continue  # static friction holds it
                direction = math.copysign(1.0, v if v != 0.0 else a)
                v_new = v + (a - direction * mu) * h
                if v != 0.0 and v_new * v < 0.0 and abs(a) <= mu:
                    v_new = 0.0  # friction stopped it; it cannot reverse it
                m.velocity_deg_s = v_new
                self._constrain(m, m.angle_deg + v_new * h)

    def _constrain(self, m: MagnetEstimate, angle: float) -> None:
        """Place ``m`` at ``angle``, limited to where the gate states allow it to be."""
        cfg = self.config
        if m.in_gate is not None:
            g = cfg.gate_deg(m.in_gate)
            lim = cfg.half_body_deg
        else:
            g = cfg.slot_of(m.angle_deg) * cfg.pitch_deg
            lim = cfg.pitch_deg / 2.0 - cfg.half_body_deg
        off = signed_diff_deg(angle, g)
        if abs(off) > lim:
            off = math.copysign(lim, off)
            # Between two gates: it would have blocked a gate by now. Its edge may still be on its way
            # (sensor latency, debounce): keep the speed that long, then conclude it stopped short.
            # (Inside a beam the limits are where the beam clears, which a debounce may hide likewise.)
            if m.in_gate is None and m.velocity_deg_s * off > 0:
                if m.clamped_since_s is None:
                    m.clamped_since_s = self._t
                elif self._t - m.clamped_since_s > cfg.edge_grace_s:
                    m.velocity_deg_s = 0.0
        else:
            m.clamped_since_s = None
        m.angle_deg = wrap_deg(g + off)

    # ------------------------------------------------------------------ edges

    def on_edge(self, gate: int, blocked: bool, time_s: float,
                drive_signs: tuple[int, int] = (0, 0)) -> LostEvent | None:
        """Feed one debounced gate edge; returns a :class:`LostEvent` if no magnet can explain it.

        The pass/reversal decision at a clear uses the coil currents the device commanded while the magnet
        was in the beam (:meth:`set_coil_currents`). ``drive_signs`` serves a caller that never tells the
        currents: per magnet, the sign of the force its coils exert at the clear (+1 towards increasing
        angle, 0 none / unknown, see :func:`drive_sign`), taken as held during the whole stay in the beam.
        """
        self.predict(time_s)
        self._book_drive(time_s)
        self.stats.edges += 1
        if blocked:
            return self._on_blocked(gate, time_s)
        return self._on_cleared(gate, time_s, drive_signs)

    def _candidates(self, gate: int, alternative: bool) -> list[tuple[float, int, int]]:
        """Magnets that can block ``gate`` now: (distance, magnet index, direction of approach).

        With ``alternative`` the other side of each magnet's last cleared gate is tried instead of the
        estimate (see :meth:`_on_blocked`)."""
        cfg = self.config
        g_deg = cfg.gate_deg(gate)
        out: list[tuple[float, int, int]] = []
        for i, m in enumerate(self.magnets):
            if m.lost or m.in_gate is not None:
                continue
            if alternative and m.alt_angle_deg is None:
                continue
            a = m.alt_angle_deg if alternative and m.alt_angle_deg is not None else m.angle_deg
            slot = cfg.slot_of(a)
            # slot k is bounded by gate k−1 (below) and gate k (above)
            if slot == gate % cfg.coil_count:
                direction = +1
            elif slot == (gate + 1) % cfg.coil_count:
                direction = -1
            else:
                continue
            out.append((abs(signed_diff_deg(a, g_deg)), i, direction))
        out.sort()
        return out

    def _on_blocked(self, gate: int, time_s: float) -> LostEvent | None:
        cfg = self.config
        n = cfg.coil_count
        cands = self._candidates(gate, alternative=False)
        if not cands:
            # The pass/reversal guess at the last clear may have been wrong: a block that only the other
            # side of that gate explains (its neighbouring gate there) proves it, and corrects it, where a
            # lost magnet would otherwise be declared (firmware refinement 1, see DESIGN.md).
            cands = self._candidates(gate, alternative=True)
            if not cands:
                return self._inconsistent(gate, time_s)
            m = self.magnets[cands[0][1]]
            assert m.alt_angle_deg is not None
            self.stats.corrected += 1
            m.angle_deg = m.alt_angle_deg
            m.last_clear_dir = -m.last_clear_dir
            # its speed is unknown (the wrong guess gave it the wrong sign)
            m.velocity_deg_s = 0.0
        _, i, direction = cands[0]
        m = self.magnets[i]
        g_deg = cfg.gate_deg(gate)
        speed = abs(m.velocity_deg_s) if m.velocity_deg_s * direction > 0 else 0.0
        m.entry_known = True
        if (m.last_clear_gate is not None and m.last_clear_dir == direction
                and (m.last_clear_gate + direction) % n == gate % n):
            # it crossed the slot from the neighbouring gate's beam to this one: a pitch less a body length
            # (11.25 − 8.594 = 2.656°); a measurement, where the model's speed is a prediction that drifts
            # (firmware refinement 2)
            dt = time_s - m.last_clear_time_s
            if dt > 0:
                speed = (cfg.pitch_deg - 2.0 * cfg.half_body_deg) / dt
        elif (m.last_clear_gate is None and m.last_block_gate is not None
              and (m.last_block_gate + direction) % n == gate % n):
            # blocked the neighbouring gate before without a clear seen since (a missed edge): one pitch
            dt = time_s - m.last_block_time_s
            if dt > 0:
                speed = cfg.pitch_deg / dt
        else:
            # a re-entry after turning back in the slot, or the first move from rest: the prediction's speed
            m.entry_known = False
        speed = min(speed, cfg.max_speed_deg_s)
        m.in_gate = gate % n
        m.clamped_since_s = None
        m.drive_s = 0.0
        m.entry_dir = direction
        m.entry_time_s = time_s
        m.entry_speed_deg_s = speed
        m.velocity_deg_s = direction * speed
        # the leading face reached the beam at time_s; we are a debounce later
        late = max(0.0, self._t - time_s) if self.model is not None else 0.0
        m.angle_deg = wrap_deg(g_deg - direction * cfg.half_body_deg + direction * speed * late)
        m.last_block_gate = m.in_gate
        m.last_block_time_s = time_s
        m.last_update_s = time_s
        m.alt_angle_deg = None
        m.last_clear_gate = None
        return None

    def _decide_pass(self, m: MagnetEstimate, blocked_s: float, drive_along_s: float,
                     model_passed: bool | None) -> bool:
        """Did ``m`` go through the beam it just cleared (True) or turn back inside it?

        ``drive_along_s`` is how long the coils pushed it along (+) / against (−) its entry direction while
        in the beam; ``model_passed`` the side the motion model followed it to (None without a model).

        With a model, the model's side: it integrated the device's coil currents through the beam from
        the measured entry speed, with the other magnet's repulsion, which can stop a magnet in a beam and
        bounce it back, or slow it to a crawl through it, without any coil. Without one, the firmware's rule
        (refinement 3 of firmware_arduino/docs/DESIGN.md), with v the entry speed, T the blocked time and
        L a body length:

        1. a coil that pushed it along its entry direction for more than a quarter of the stay cannot have
           turned it back, and friction alone cannot either (a magnet that stopped inside the beam would
           keep it blocked): it passed;
        2. with a measured v, a pass under a constant deceleration covers L with L <= v·T <= 2L while a
           reversal that went d deep takes v·T = 4d: a pass for v·T in [0.7 L, 2 L] (0.7: v is an average
           over the slot before, and a magnet may speed up in the beam);
        3. a re-entry of unknown speed against a braking coil turned back; otherwise v·T <= 2L is a pass.

        Either way the guess stays revisable (:meth:`_on_blocked`).
        """
        cfg = self.config
        body_deg = 2.0 * cfg.half_body_deg
        vt = m.entry_speed_deg_s * blocked_s
        quarter = blocked_s / 4.0
        if model_passed is not None:
            return model_passed
        if drive_along_s > quarter:
            return True
        if m.entry_known:
            return cfg.pass_min_bodies * body_deg <= vt <= 2.0 * body_deg
        if drive_along_s < -quarter:
            return False
        return vt <= 2.0 * body_deg

    def _on_cleared(self, gate: int, time_s: float, drive_signs: tuple[int, int]) -> LostEvent | None:
        cfg = self.config
        owner = next((i for i, m in enumerate(self.magnets) if m.in_gate == gate % cfg.coil_count), None)
        if owner is None:
            # a clear without a block we attributed: a missed edge, not proof of anything yet
            self.stats.inconsistent += 1
            return None
        m = self.magnets[owner]
        g_deg = cfg.gate_deg(gate)
        blocked_s = max(time_s - m.entry_time_s, 1e-6)
        body_deg = 2.0 * cfg.half_body_deg
        drive_along_s = m.drive_s
        if drive_along_s == 0.0 and drive_signs[owner] != 0:
            drive_along_s = drive_signs[owner] * m.entry_dir * blocked_s
        # the model followed the magnet through the beam: which side is it on now?
        model_passed = None if self.model is None else signed_diff_deg(m.angle_deg, g_deg) * m.entry_dir > 0
        passed = self._decide_pass(m, blocked_s, drive_along_s, model_passed)
        late = max(0.0, self._t - time_s) if self.model is not None else 0.0
        direction = m.entry_dir if passed else -m.entry_dir
        if self.model is not None and not passed:
            # It turned back inside the beam. Two lower bounds of its exit speed, each poor where the other
            # is good: (1) under the (nearly constant) deceleration a the model gives in the beam, going in
            # and out took T = 2 v / a, so v = a T / 2 (good for a coil braking it, where the entry speed
            # estimate may lag); (2) the force field held during the stay is conservative, so it leaves as
            # fast as it came, less the friction work over twice its penetration d = v T / 4 (good for a
            # bounce off the other magnet's stiff repulsion, which (1) underestimates).
            probe = wrap_deg(g_deg - m.entry_dir * cfg.half_body_deg / 2.0)
            angles = [probe if k == owner else x.angle_deg for k, x in enumerate(self.magnets)]
            acc, lim = self.model.accelerations((angles[0], angles[1]), (0.0, 0.0), self._currents)
            decel = max(0.0, -m.entry_dir * acc[owner] + lim[owner])
            v_in = m.entry_speed_deg_s
            depth = min(v_in * blocked_s / 4.0, 2.0 * cfg.half_body_deg)
            speed = max(decel * blocked_s / 2.0, math.sqrt(max(0.0, v_in * v_in - 4.0 * lim[owner] * depth)))
        elif self.model is not None and m.velocity_deg_s * direction > 0:
            speed = abs(m.velocity_deg_s)
        elif passed:
            speed = body_deg / blocked_s
        else:
            # constant deceleration: the exit speed equals the entry speed
            speed = m.entry_speed_deg_s
        speed = min(speed, cfg.max_speed_deg_s)
        if passed:
            self.stats.passes += 1
        else:
            self.stats.reversals += 1
        m.in_gate = None
        m.velocity_deg_s = direction * speed
        # trailing face at the beam (then a debounce of travel); nudged into the new slot so that
        # slot_of() is unambiguous
        travel = min(speed * late, cfg.pitch_deg / 2.0 - cfg.half_body_deg)
        m.angle_deg = wrap_deg(g_deg + direction * (cfg.half_body_deg + 1e-6 + travel))
        m.alt_angle_deg = wrap_deg(g_deg - direction * (cfg.half_body_deg + 1e-6))
        m.last_clear_gate = gate % cfg.coil_count
        m.last_clear_dir = direction
        m.last_clear_time_s = time_s
        m.last_update_s = time_s
        return None

    def _inconsistent(self, gate: int, time_s: float) -> LostEvent | None:
        """A gate blocked that neither magnet can reach from its slot: the nearest live magnet is lost."""
        self.stats.inconsistent += 1
        cfg = self.config
        g_deg = cfg.gate_deg(gate)
        live = [(abs(signed_diff_deg(m.angle_deg, g_deg)), i)
                for i, m in enumerate(self.magnets) if not m.lost]
        if not live:
            return None
        _, i = min(live)
        self.magnets[i].lost = True
        self.magnets[i].valid = False
        self.magnets[i].in_gate = None
        return LostEvent(magnet=i, gate=gate % cfg.coil_count, time_s=time_s)


@dataclass(slots=True)
class EstimateError:
    """Accumulated estimate-vs-truth error of a run (for tests and the demo)."""

    max_abs_deg: list[float] = field(default_factory=lambda: [0.0, 0.0])

    def add(self, estimate_deg: tuple[float, float], truth_deg: tuple[float, float]) -> None:
        for i in range(2):
            e = abs(signed_diff_deg(estimate_deg[i], truth_deg[i]))
            self.max_abs_deg[i] = max(self.max_abs_deg[i], e)


def drive_sign(angle_deg: float, polarity: int, coil_currents_a: list[float],
               pitch_deg: float = 11.25) -> int:
    """Sign of the force the energised coils near a magnet exert on it (+1: towards increasing angle).

    Uses only the device's own coil commands and the convention of ARCHITECTURE.md: a positive current pulls
    a +1 magnet towards the coil centre (and pushes a −1 magnet away). Coils more than 1.5 pitches away are
    ignored (their force is negligible, paper Section 3.3.3: coil 5 "is too far").
    """
    total = 0.0
    for i, current in enumerate(coil_currents_a):
        if current == 0.0:
            continue
        d = signed_diff_deg(i * pitch_deg, angle_deg)
        if abs(d) > 1.5 * pitch_deg or d == 0.0:
            continue
        total += polarity * current * (1.0 if d > 0 else -1.0)
    return 0 if total == 0.0 else (1 if total > 0 else -1)


class MotionModel(Protocol):
    """What the estimator may know of the mechanism to predict between gate edges."""

    def accelerations(self, angles_deg: tuple[float, float], velocities_deg_s: tuple[float, float],
                      coil_currents_a: list[float]) -> tuple[tuple[float, float], tuple[float, float]]:
        """Per magnet: (acceleration without friction, friction limit), both in deg/s²."""
        ...


class PhysicsMotionModel:
    """The firmware's view of the mechanism: force tables f(z) and F_r(d), Coulomb friction and damping.

    Eq. 3 of the paper without the stick-slip subtleties: m a = Σ_c p·i_c·f(z_c) ± F_r(d) − b v, with the
    Coulomb limit μ·N (N from gravity and the centrifugal force, eqs. 4-6) applied by the estimator. The
    tables are the physics engineer's (``emass.sim_backend.physics.forces``), as a firmware would carry a
    lookup table of them; the model uses the *nominal* parameters, never the plant's true state.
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
