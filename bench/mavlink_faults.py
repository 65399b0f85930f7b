"""Failure bookkeeping and recovery of the MAVLink trigger: the active motor failure, the driver's health.

:class:`FailureBook` decides and carries out the requests that reach the trigger (a motor failed, the
failure is over) against the :class:`~emass.bench.mavlink_target.FaultTarget`:

* a failed motor starts its scenario unless another motor's failure is active, a scenario of the operator
  runs, or the coil driver cannot (link down, ESTOP, a latched fault); a neutral return in progress is
  pre-empted (the new failure needs the magnets now);
* the failure's end (INJECT_FAILURE OK) returns the magnets to neutral; if the driver has latched faults,
  it first clears them (CLEAR_FAULTS), provided every latched fault is one the configuration lets a
  ground station clear (:data:`REMOTE_CLEARABLE_FAULTS`) and the driver is not in ESTOP. That is the
  documented MAVLink way out of a latched WATCHDOG or OVER_TEMPERATURE; afterwards failures run again.

:class:`DriverHealth` is what the trigger reports of the driver in HEARTBEAT ``system_status``
(MAV_STATE_CRITICAL while the driver cannot act) and in STATUSTEXT when it changes.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from emass.bench.mavlink_target import (
    DEVICE_ESTOP,
    DEVICE_FAULT,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_FAILED,
    MAV_RESULT_TEMPORARILY_REJECTED,
    MAV_SEVERITY_CRITICAL,
    MAV_SEVERITY_INFO,
    MAV_SEVERITY_NOTICE,
    PAPER_MOTOR_NAMES,
    SCENARIO_NEUTRAL,
    SCENARIO_STATE_NAMES,
    STATE_RUNNING,
    STATE_SETTLED,
    FaultTarget,
    FaultTargetBusy,
    TargetSnapshot,
    TriggerInfo,
)
from emass.protocol.errors import EmassError
from emass.protocol.messages import FaultCode

MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_STATE_CRITICAL = 5

# Latched faults a ground station may clear (INJECT_FAILURE OK): their cause is over once the host talks
# again (WATCHDOG) or the coil has cooled, which the driver's own duty guard enforces (OVER_TEMPERATURE,
# COIL_ON_TIME). SUPPLY, MAGNET_LOST (the estimate is wrong) and TILT_LIMIT need someone at the bench.
REMOTE_CLEARABLE_FAULTS = frozenset({"WATCHDOG", "OVER_TEMPERATURE", "COIL_ON_TIME"})
CLEAR_HINT = "clear: INJECT_FAILURE OK (101 0 0)"


def fault_names(mask: int) -> tuple[str, ...]:
    """Names of the faults whose bits (code - 1) are set in a HEARTBEAT.faults mask."""
    names = []
    for bit in range(16):
        if mask >> bit & 1:
            try:
                names.append(FaultCode(bit + 1).name)
            except ValueError:
                names.append(f"FAULT_{bit + 1}")
    return tuple(names)


@dataclass(frozen=True, slots=True)
class DriverHealth:
    """Whether the coil driver can run a scenario now, and if not why (from a :class:`TargetSnapshot`)."""

    connected: bool
    device_state: int
    faults: int

    @classmethod
    def of(cls, snap: TargetSnapshot) -> DriverHealth:
        return cls(snap.connected, snap.device_state, snap.faults)

    @property
    def latched(self) -> tuple[str, ...]:
        names = fault_names(self.faults)
        if not names and self.device_state == DEVICE_FAULT:
            return ("UNKNOWN",)  # the driver says FAULT before the host decoded which one
        return names

    @property
    def ok(self) -> bool:
        return self.connected and not self.latched and self.device_state != DEVICE_ESTOP

    def mav_state(self, running: bool) -> int:
        """HEARTBEAT system_status: CRITICAL while the driver cannot act, ACTIVE while a scenario runs."""
        if not self.ok:
            return MAV_STATE_CRITICAL
        return MAV_STATE_ACTIVE if running else MAV_STATE_STANDBY

    def describe(self) -> str:
        if not self.connected:
            return "coil driver link down"
        if self.device_state == DEVICE_ESTOP:
            return "coil driver in ESTOP (release it at the bench)"
        if self.latched:
            return f"driver fault {','.join(self.latched)} latched, coils off; {CLEAR_HINT}"
        return "coil driver ready"

    def refusal(self) -> tuple[int, str] | None:
        """(MAV_RESULT, why) if no scenario can start now, else None."""
        if not self.connected:
            return MAV_RESULT_TEMPORARILY_REJECTED, self.describe()
        if self.device_state == DEVICE_ESTOP or self.latched:
            return MAV_RESULT_FAILED, self.describe()
        return None


def health_change(prev: DriverHealth | None, new: DriverHealth) -> tuple[int, str] | None:
    """(severity, STATUSTEXT) when the driver's health changed in a way a ground station must hear."""
    if prev is None:
        return None if new.ok else (MAV_SEVERITY_CRITICAL, f"EMASS: {new.describe()}")
    if (prev.connected, prev.device_state == DEVICE_ESTOP, prev.latched) == (
            new.connected, new.device_state == DEVICE_ESTOP, new.latched):
        return None
    if new.ok:
        return MAV_SEVERITY_INFO, "EMASS: coil driver ready"
    return MAV_SEVERITY_CRITICAL, f"EMASS: {new.describe()}"


class BookStats(Protocol):
    scenarios_started: int
    neutral_requests: int
    faults_cleared: int
    preempted: int


class FailureBook:
    """The active motor failure and the requests that change it (see the module docstring)."""

    def __init__(self, target: FaultTarget, motor_map: Any, stats: BookStats,
                 notify: Callable[[int, str], None],
                 remote_clearable: frozenset[str] = REMOTE_CLEARABLE_FAULTS) -> None:
        self.target = target
        self.motor_map = motor_map  # MotorMap: autopilot_motor(paper), describe()
        self.stats = stats
        self.notify = notify  # (severity, text) -> STATUSTEXT
        self.remote_clearable = remote_clearable
        self.active_paper_motor: int | None = None
        self.generation = 0  # count of executed requests (duplicate detection)
        self.neutral_pending = False  # a neutral return we started has not ended yet
        # executed requests: (trigger, "start I".."start IV" | "neutral" | "clear", time.monotonic_ns() when
        # the target was called); the latency benchmark splits trigger -> RUN_SCENARIO at that instant
        self.trigger_log: deque[tuple[TriggerInfo, str, int]] = deque(maxlen=100_000)

    def snapshot(self) -> TargetSnapshot:
        try:
            snap = self.target.snapshot()
        except EmassError:
            return TargetSnapshot(connected=False)
        if self.neutral_pending and snap.scenario == SCENARIO_NEUTRAL and snap.state != STATE_RUNNING \
                and snap.state != 0:
            self.neutral_pending = False
        return snap

    def motor_failed(self, autopilot_motor: int, paper: int, trigger: TriggerInfo,
                     clock_ns: Callable[[], int]) -> tuple[int, str]:
        """Start paper motor ``paper``'s scenario for a failure of ``autopilot_motor``."""
        name = PAPER_MOTOR_NAMES[paper]
        snap = self.snapshot()
        active = self.active_paper_motor
        if active == paper and snap.scenario == paper and snap.state in (STATE_RUNNING, STATE_SETTLED):
            return MAV_RESULT_ACCEPTED, f"motor {name} scenario already {SCENARIO_STATE_NAMES[snap.state]}"
        refusal = DriverHealth.of(snap).refusal()
        if refusal is not None:
            return refusal[0], f"motor {name}: {refusal[1]}"
        if active not in (None, paper):
            return (MAV_RESULT_TEMPORARILY_REJECTED,
                    f"motor {PAPER_MOTOR_NAMES[active]} failure active; clear it first (OK)")
        neutral_running = snap.state == STATE_RUNNING and snap.scenario == SCENARIO_NEUTRAL
        foreign = snap.state == STATE_RUNNING and not neutral_running and not self.neutral_pending
        if foreign and active is None:
            return MAV_RESULT_TEMPORARILY_REJECTED, f"scenario {snap.scenario} running (not ours)"
        preempt = neutral_running or self.neutral_pending
        trigger = TriggerInfo(trigger.source, trigger.sender_system, trigger.sender_component,
                              autopilot_motor, trigger.rx_monotonic_ns, trigger.detail)
        called_ns = clock_ns()
        try:
            self.target.start_scenario(paper, trigger)
        except FaultTargetBusy as exc:
            return MAV_RESULT_TEMPORARILY_REJECTED, f"motor {name}: {exc}"
        except EmassError as exc:
            return MAV_RESULT_FAILED, f"motor {name}: {exc}"
        self.generation += 1
        self.active_paper_motor = paper
        self.neutral_pending = False
        self.stats.scenarios_started += 1
        if preempt:
            self.stats.preempted += 1
        self.trigger_log.append((trigger, f"start {name}", called_ns))
        how = " (neutral return pre-empted)" if preempt else ""
        self.notify(MAV_SEVERITY_NOTICE, f"EMASS: motor {autopilot_motor} failed, scenario {name}{how}")
        return MAV_RESULT_ACCEPTED, f"scenario {name} started{how}"

    def failure_over(self, motors: frozenset[int], all_motors: bool, what: str, trigger: TriggerInfo,
                     clock_ns: Callable[[], int]) -> tuple[int, str]:
        """INJECT_FAILURE OK: clear latched driver faults if any (and allowed), then magnets to neutral."""
        snap = self.snapshot()
        health = DriverHealth.of(snap)
        active = self.active_paper_motor
        concerned = all_motors or (active is not None and self.motor_map.autopilot_motor(active) in motors)
        faulted = bool(health.latched)
        if not concerned and not (faulted and active is None):
            return MAV_RESULT_ACCEPTED, f"{what}: no such failure active, nothing to do"
        cleared = ""
        if not health.connected:
            return MAV_RESULT_TEMPORARILY_REJECTED, f"{what}: {health.describe()}"
        if health.device_state == DEVICE_ESTOP:
            return MAV_RESULT_DENIED, f"{what}: {health.describe()}"
        if faulted:
            barred = [f for f in health.latched if f not in self.remote_clearable]
            if barred:
                return (MAV_RESULT_DENIED, f"{what}: fault {','.join(barred)} cannot be cleared over MAVLink "
                        "(the operator clears it at the bench: emass --clear-faults)")
            called_ns = clock_ns()
            try:
                self.target.clear_faults(trigger)
            except FaultTargetBusy as exc:
                return MAV_RESULT_TEMPORARILY_REJECTED, f"clear faults: {exc}"
            except EmassError as exc:
                return MAV_RESULT_FAILED, f"clear faults: {exc}"
            self.generation += 1
            self.stats.faults_cleared += 1
            self.trigger_log.append((trigger, "clear", called_ns))
            cleared = f"faults {','.join(health.latched)} cleared, "
            self.notify(MAV_SEVERITY_NOTICE, f"EMASS: driver faults {','.join(health.latched)} cleared")
        elif active is None and snap.scenario in (0, SCENARIO_NEUTRAL):
            return MAV_RESULT_ACCEPTED, "already neutral"
        called_ns = clock_ns()
        try:
            self.target.return_to_neutral(trigger)
        except FaultTargetBusy as exc:
            return MAV_RESULT_TEMPORARILY_REJECTED, f"{cleared}return to neutral: {exc}"
        except EmassError as exc:
            return MAV_RESULT_FAILED, f"{cleared}return to neutral: {exc}"
        self.generation += 1
        self.active_paper_motor = None
        self.neutral_pending = True
        self.stats.neutral_requests += 1
        self.trigger_log.append((trigger, "neutral", called_ns))
        self.notify(MAV_SEVERITY_NOTICE, "EMASS: failure cleared, magnets to neutral")
        return MAV_RESULT_ACCEPTED, f"{cleared}returning to neutral"
