"""Scenario control of the simulated coil driver: targets, coil sets, the control law and the safety limits.

A :class:`ScenarioRun` is what the device executes after RUN_SCENARIO (or STEP_MAGNET): it resolves the
scenario (paper Table 2 targets and Section 3.4 coil sets, a custom one, or back to the park positions),
asks the physics engineer's control law (``emass.sim_backend.physics.laws``) for coil currents on the
*positions the device believes in* (gate estimate, or the true ones with ``IDEAL_SENSING``), and decides
when the scenario is over (SETTLED / TIMEOUT) exactly as SPEC §3.3 defines it.

:class:`CoilLimiter` applies the device's own limits to any current request, whoever made it: ``I_MAX_A``,
``MAX_COILS_ON`` (the supply), ``COIL_DUTY_LIMIT`` over ``DUTY_WINDOW_S`` and ``COIL_MAX_ON_S``. When a law
asks for more coils than ``MAX_COILS_ON`` the coils nearest to a magnet are kept (shared fairly between the
two magnets): paper Section 3.3.3 notes that a coil more than a pitch away is "too far", its force is
not felt, so these are the coils that matter.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from emass.protocol.messages import SCENARIOS, ControlLaw, Param, Scenario
from emass.sim_backend.estimator import signed_diff_deg, wrap_deg
from emass.sim_backend.physics.config import MechanismConfig
from emass.sim_backend.physics.laws import LAWS
from emass.sim_backend.physics.laws import ControlLaw as PhysicsLaw

PITCH_DEG = 11.25
COIL_COUNT = 32


@dataclass(slots=True)
class ScenarioTarget:
    """Where the magnets should go and which coils to use (0-based, in order of use; empty = any)."""

    scenario: int
    targets_deg: tuple[float, float]
    coils: tuple[tuple[int, ...], tuple[int, ...]]


def resolve_scenario(scenario: int, targets_deg: tuple[float, float],
                     coils: tuple[tuple[int, ...], tuple[int, ...]],
                     park_deg: tuple[float, float]) -> ScenarioTarget:
    """Targets and coil sets of RUN_SCENARIO ``scenario`` (SPEC §3.3; 1..4 paper Table 2 / Section 3.4)."""
    if scenario in (1, 2, 3, 4):
        spec = SCENARIOS[Scenario(scenario)]
        return ScenarioTarget(scenario, (spec.target1_deg, spec.target2_deg), (spec.coils1, spec.coils2))
    if scenario == Scenario.NEUTRAL:
        return ScenarioTarget(scenario, (wrap_deg(park_deg[0]), wrap_deg(park_deg[1])), ((), ()))
    return ScenarioTarget(scenario, targets_deg, coils)


def coils_on_the_way(start_deg: float, target_deg: float, count: int = COIL_COUNT) -> tuple[int, ...]:
    """Every coil from the one after the start to the target's coil, the short way (SPEC: ``n = 0``)."""
    pitch = 360.0 / count
    k0 = int(round(wrap_deg(start_deg) / pitch)) % count
    k1 = int(round(wrap_deg(target_deg) / pitch)) % count
    d = signed_diff_deg(k1 * pitch, k0 * pitch)
    steps = int(round(abs(d) / pitch))
    step = 1 if d >= 0 else -1
    return tuple((k0 + step * j) % count for j in range(0, steps + 1))


def make_law(law: int, target: ScenarioTarget, start_deg: tuple[float, float], params: dict[Param, float],
             mechanism: MechanismConfig) -> PhysicsLaw:
    """The physics engineer's control law for ``law`` on this scenario, with the device's parameters.

    The law object has ``currents(t_s, angles_deg, velocities_deg_s) -> currents_a`` (ARCHITECTURE.md); the
    device's I_MAX_A and DEAD_BAND_DEG replace the mechanism's, and the start positions set the direction
    of travel of each magnet (the shorter way to its target, as the physics' own runs do).
    """
    coils = tuple(c if c else coils_on_the_way(start_deg[i], target.targets_deg[i])
                  for i, c in enumerate(target.coils))
    changes: dict[str, object] = {
        "mechanics.initial_deg": (float(start_deg[0]), float(start_deg[1])),
        "simulation.dead_band_fraction": min(0.5, params[Param.DEAD_BAND_DEG]
                                             / mechanism.geometry.coil_pitch_deg),
    }
    if params[Param.I_MAX_A] > 0:
        # I_MAX_A = 0 is legal on the wire (coils never on): the device's clamp gives that, the law keeps
        # the mechanism's own limit
        changes["drive.max_current_a"] = params[Param.I_MAX_A]
    config = mechanism.replace(**changes)
    kind = law_name(law)
    extra: dict[str, object] = {"dwell_s": params[Param.STEP_DWELL_S]} if kind == "stepping" else {}
    return LAWS[kind](config, coil_sets=coils, targets_deg=target.targets_deg, **extra)


def law_name(law: int) -> str:
    return {ControlLaw.EQ11: "eq11", ControlLaw.EQ12: "eq12", ControlLaw.EQ13: "eq13",
            ControlLaw.STEPPING: "stepping", ControlLaw.IMPROVED: "improved"}[ControlLaw(law)]


@dataclass(slots=True)
class SettleTracker:
    """SPEC §3.3 result ``OK``: both magnets within ``tol`` of their targets for ``hold_s`` in a row."""

    targets_deg: tuple[float, float]
    tol_deg: float
    hold_s: float
    inside_since_s: float | None = None

    def update(self, t_s: float, angles_deg: tuple[float, float]) -> bool:
        inside = all(abs(signed_diff_deg(a, g)) <= self.tol_deg for a, g in zip(angles_deg, self.targets_deg,
                                                                                strict=True))
        if not inside:
            self.inside_since_s = None
            return False
        if self.inside_since_s is None:
            self.inside_since_s = t_s
        return t_s - self.inside_since_s >= self.hold_s


def progress_pct(start_deg: tuple[float, float], target_deg: tuple[float, float],
                 now_deg: tuple[float, float]) -> int:
    """How far the magnets have come, 0..100 (the mean over both, by remaining arc)."""
    parts = []
    for s, g, a in zip(start_deg, target_deg, now_deg, strict=True):
        total = abs(signed_diff_deg(g, s))
        if total < 1e-9:
            parts.append(1.0)
            continue
        parts.append(max(0.0, min(1.0, 1.0 - abs(signed_diff_deg(g, a)) / total)))
    return int(round(100.0 * sum(parts) / len(parts)))


@dataclass(slots=True)
class LimitEvent:
    """A limit that forces a fault: ``kind`` is ``"duty"`` or ``"on_time"``; ``coil`` the 0-based index."""

    kind: str
    coil: int


@dataclass(slots=True)
class CoilLimiter:
    """Per-coil on-time bookkeeping and the device limits (see the module docstring)."""

    count: int = COIL_COUNT
    buckets: int = 50
    """The duty window is kept as this many buckets of on-time per coil."""
    trimmed: int = 0
    """How often a request had more coils on than MAX_COILS_ON."""
    on_since_s: list[float | None] = field(init=False)
    _bucket_on_s: list[list[float]] = field(init=False)
    _bucket_index: int = field(default=0, init=False)
    _bucket_start_s: float = field(default=0.0, init=False)

    def __post_init__(self) -> None:
        self.on_since_s = [None] * self.count
        self._bucket_on_s = [[0.0] * self.buckets for _ in range(self.count)]

    def select(self, currents_a: list[float], angles_deg: tuple[float, float], max_on: int) -> list[float]:
        """Keep at most ``max_on`` energised coils, the nearest to a magnet first, alternating magnets."""
        on = [i for i, c in enumerate(currents_a) if c != 0.0]
        if len(on) <= max_on:
            return currents_a
        self.trimmed += 1
        by_magnet: list[list[tuple[float, int]]] = [[], []]
        for i in on:
            d = [abs(signed_diff_deg(i * PITCH_DEG, a)) for a in angles_deg]
            m = 0 if d[0] <= d[1] else 1
            by_magnet[m].append((d[m], i))
        for lst in by_magnet:
            lst.sort()
        keep: list[int] = []
        k = 0
        while len(keep) < max_on and (by_magnet[0] or by_magnet[1]):
            lst = by_magnet[k % 2] if by_magnet[k % 2] else by_magnet[(k + 1) % 2]
            keep.append(lst.pop(0)[1])
            k += 1
        out = [0.0] * len(currents_a)
        for i in keep:
            out[i] = currents_a[i]
        return out

    def account(self, t_s: float, dt_s: float, currents_a: list[float], window_s: float, duty_limit: float,
                max_on_s: float, i_max_a: float) -> LimitEvent | None:
        """Book ``dt_s`` of the currents applied until ``t_s``; a :class:`LimitEvent` if a limit is hit.

        Duty is booked as the PWM duty of SPEC §3.1 (``|current| / I_MAX_A`` of the time), so a low holding
        current counts for its share; the continuous on-time counts any non-zero current.
        """
        width = window_s / self.buckets
        while t_s - self._bucket_start_s >= width:
            self._bucket_start_s += width
            self._bucket_index = (self._bucket_index + 1) % self.buckets
            for b in self._bucket_on_s:
                b[self._bucket_index] = 0.0
            if t_s - self._bucket_start_s > window_s:
                # a long idle gap: every bucket is stale
                self._bucket_start_s = t_s
                for b in self._bucket_on_s:
                    b[:] = [0.0] * self.buckets
        event: LimitEvent | None = None
        for i, c in enumerate(currents_a):
            if c == 0.0:
                self.on_since_s[i] = None
                continue
            if self.on_since_s[i] is None:
                self.on_since_s[i] = t_s - dt_s
            pwm = min(1.0, abs(c) / i_max_a) if i_max_a > 0 else 1.0
            self._bucket_on_s[i][self._bucket_index] += dt_s * pwm
            if event is None and t_s - self.on_since_s[i] > max_on_s + 1e-9:
                event = LimitEvent("on_time", i)
            if event is None and sum(self._bucket_on_s[i]) > duty_limit * window_s + 1e-9:
                event = LimitEvent("duty", i)
        return event

    def duty(self, coil: int, window_s: float) -> float:
        """Fraction of the last window that ``coil`` was on."""
        return sum(self._bucket_on_s[coil]) / window_s

    def off_all(self) -> None:
        self.on_since_s = [None] * self.count


def currents_to_ma(currents_a: list[float]) -> list[int]:
    return [int(round(c * 1000.0)) for c in currents_a]

