"""Real-fault watchers: recognise a failed motor from the vehicle's own telemetry (not from injection).

Each watcher is fed every decoded MAVLink message and returns a :class:`WatcherTrip` naming the failed motor
in the *autopilot's* numbering (1-based, as in the ESC index + 1) the first time its condition holds; the
trigger endpoint maps that motor to the paper's I..IV and starts the scenario exactly as for
MAV_CMD_INJECT_FAILURE. All watchers are off by default (a false trip moves 80 g of magnets in flight);
:func:`build_watchers` turns on the ones named in the configuration.

Only our vehicle is trusted: :class:`WatcherSet` feeds the watchers only messages of the vehicle's system id
from its autopilot component, takes the armed state from that autopilot's HEARTBEAT only, and no watcher
trips while the vehicle is disarmed. A trip the trigger could not act on (refused) re-arms after
:attr:`WatcherConfig.rearm_s`, so that a failure that persists is reported again.

* ``esc-info``: ESC_INFO (290) ``failure_flags[i]`` has a bit of :attr:`WatcherConfig.esc_failure_mask` set.
* ``esc-status``: ESC_STATUS (291) rpm collapse while armed (see :class:`RpmCollapseWatcher`).
* ``esc-telemetry``: ArduPilot's ESC_TELEMETRY_1_TO_4 (11030) rpm collapse while armed.
* ``thrust-loss``: ArduPilot's STATUSTEXT "Potential Thrust Loss (N)", N the 1-based motor number.
* ``motor-output``: PWM ESCs without telemetry: the autopilot drives one motor's output to saturation
  (SERVO_OUTPUT_RAW or ACTUATOR_OUTPUT_STATUS; see :class:`OutputSaturationWatcher`).
"""

from __future__ import annotations

import re
import statistics
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, Protocol

from emass.protocol.errors import ConfigError

WATCHER_NAMES = ("esc-info", "esc-status", "esc-telemetry", "thrust-loss", "motor-output")

# ESC_FAILURE_FLAGS (see bench/mavlink_dialect/emass_esc.xml)
ESC_FAILURE_OVER_CURRENT = 1
ESC_FAILURE_OVER_VOLTAGE = 2
ESC_FAILURE_OVER_TEMPERATURE = 4
ESC_FAILURE_OVER_RPM = 8
ESC_FAILURE_INCONSISTENT_CMD = 16
ESC_FAILURE_MOTOR_STUCK = 32
ESC_FAILURE_GENERIC = 64
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_TYPE_GCS = 6

# ArduCopter's thrust-loss check sends, at MAV_SEVERITY_EMERGENCY, "Potential Thrust Loss (%d)" with motor + 1
# the message types a watcher or the armed state looks at (others are not even checked for their source)
WATCHED_TYPES = frozenset({"HEARTBEAT", "ESC_INFO", "ESC_STATUS", "ESC_TELEMETRY_1_TO_4", "STATUSTEXT",
                           "SERVO_OUTPUT_RAW", "ACTUATOR_OUTPUT_STATUS"})
_THRUST_LOSS_RE = re.compile(r"Potential Thrust Loss \((\d+)\)")


@dataclass(frozen=True, slots=True)
class WatcherTrip:
    """A watcher's verdict: autopilot motor ``motor`` (1-based) has failed, because ``reason``."""

    watcher: str
    motor: int
    reason: str


@dataclass(slots=True)
class WatcherConfig:
    """Which watchers run, and their thresholds (all off by default)."""

    enabled: frozenset[str] = frozenset()
    # ESC_INFO: the failure bits that mean "this motor gives no thrust" (over-voltage alone does not).
    esc_failure_mask: int = (ESC_FAILURE_OVER_CURRENT | ESC_FAILURE_OVER_TEMPERATURE | ESC_FAILURE_MOTOR_STUCK
                             | ESC_FAILURE_GENERIC | ESC_FAILURE_INCONSISTENT_CMD)
    # rpm collapse: one motor below this fraction of the median of the others ...
    rpm_collapse_fraction: float = 0.25
    # ... while the others spin at least this fast (so idle on the ground or spool-up never trips) ...
    rpm_min_spinning: float = 1000.0
    # ... for this long (a single glitchy sample never trips).
    rpm_hold_s: float = 0.2
    motor_count: int = 4
    # motor outputs (channel n = motor n): the range of a motor output (PWM us; ACTUATOR_OUTPUT_STATUS uses
    # the same units on PX4's PWM outputs) ...
    output_min: float = 1000.0
    output_max: float = 2000.0
    # ... one motor at or above this fraction of the range ...
    output_saturation: float = 0.95
    # ... while the median of the others stays at or below this fraction (not a full-throttle climb) ...
    output_others_max: float = 0.75
    # ... for this long
    output_hold_s: float = 0.3
    # a refused trip fires again after this long if its condition still holds
    rearm_s: float = 1.0

    def __post_init__(self) -> None:
        unknown = set(self.enabled) - set(WATCHER_NAMES)
        if unknown:
            raise ConfigError(f"unknown MAVLink watcher(s) {sorted(unknown)}; "
                              f"known: {', '.join(WATCHER_NAMES)}")
        if not 0.0 < self.rpm_collapse_fraction < 1.0:
            raise ConfigError(f"rpm_collapse_fraction must be in (0, 1), got {self.rpm_collapse_fraction}")
        if self.rpm_min_spinning <= 0 or self.rpm_hold_s < 0:
            raise ConfigError("rpm_min_spinning must be > 0 and rpm_hold_s >= 0")
        if not self.output_min < self.output_max:
            raise ConfigError(f"output_min ({self.output_min}) must be below output_max ({self.output_max})")
        if not 0.0 < self.output_others_max < self.output_saturation <= 1.0:
            raise ConfigError("need 0 < output_others_max < output_saturation <= 1, got "
                              f"{self.output_others_max} and {self.output_saturation}")
        if self.output_hold_s < 0:
            raise ConfigError(f"output_hold_s must be >= 0, got {self.output_hold_s}")
        if self.rearm_s < 0:
            raise ConfigError(f"rearm_s must be >= 0, got {self.rearm_s}")
        if not 2 <= self.motor_count <= 16:
            raise ConfigError(f"motor_count must be 2..16, got {self.motor_count}")

    @classmethod
    def parse(cls, names: str | Iterable[str] | None, **thresholds: Any) -> WatcherConfig:
        """``"esc-info,thrust-loss"`` (or a list, ``"all"``, ``"none"``/empty) -> config."""
        if names is None:
            items: list[str] = []
        elif isinstance(names, str):
            items = [n.strip() for n in names.split(",") if n.strip()]
        else:
            items = [n.strip() for n in names]
        if items == ["all"]:
            items = list(WATCHER_NAMES)
        elif items == ["none"]:
            items = []
        return cls(enabled=frozenset(items), **thresholds)


class Watcher(Protocol):
    name: str

    def feed(self, msg: Any, now_s: float, armed: bool) -> WatcherTrip | None:
        """Look at one decoded message; return a trip the first time the condition holds."""
        ...

    def reset(self) -> None:
        """Forget latched trips (after the failure has been cleared)."""
        ...

    def rearm(self, motor: int) -> None:
        """Forget the latched trip of one motor (its trip was refused): it fires again if it still holds."""
        ...


class EscInfoWatcher:
    """ESC_INFO failure_flags: a set bit of the mask on ESC i trips motor i + 1 (latched until reset)."""

    name = "esc-info"

    def __init__(self, config: WatcherConfig) -> None:
        self._mask = config.esc_failure_mask
        self._motor_count = config.motor_count
        self._tripped: set[int] = set()

    def feed(self, msg: Any, now_s: float, armed: bool) -> WatcherTrip | None:
        if msg.get_type() != "ESC_INFO" or not armed:
            return None
        for i, flags in enumerate(msg.failure_flags):
            motor = msg.index + i + 1
            if motor > min(self._motor_count, msg.count or self._motor_count):
                break
            if flags & self._mask and motor not in self._tripped:
                self._tripped.add(motor)
                return WatcherTrip(self.name, motor, f"ESC_INFO failure_flags[{msg.index + i}]=0x{flags:04x}")
        return None

    def reset(self) -> None:
        self._tripped.clear()

    def rearm(self, motor: int) -> None:
        self._tripped.discard(motor)


class RpmCollapseWatcher:
    """One motor's rpm collapses while the others keep spinning, with the vehicle armed.

    Used for ESC_STATUS (PX4, int32 rpm) and ESC_TELEMETRY_1_TO_4 (ArduPilot, uint16 rpm). A motor trips
    when, for ``rpm_hold_s`` of consecutive samples, its |rpm| is below ``rpm_collapse_fraction`` x the median
    |rpm| of the other motors and that median is at least ``rpm_min_spinning``. Disarmed samples reset it.
    """

    def __init__(self, name: str, msg_type: str, config: WatcherConfig) -> None:
        self.name = name
        self._msg_type = msg_type
        self._cfg = config
        self._low_since: dict[int, float] = {}
        self._tripped: set[int] = set()
        self._rpm: dict[int, float] = {}

    def feed(self, msg: Any, now_s: float, armed: bool) -> WatcherTrip | None:
        if msg.get_type() != self._msg_type:
            return None
        first = getattr(msg, "index", 0)  # ESC_TELEMETRY_1_TO_4 has no index: ESCs 1..4
        for i, rpm in enumerate(msg.rpm):
            if first + i < self._cfg.motor_count:
                self._rpm[first + i + 1] = abs(float(rpm))
        if not armed:
            self._low_since.clear()
            return None
        if len(self._rpm) < self._cfg.motor_count:
            return None  # not every motor reported yet (ESC_STATUS comes in blocks of 4)
        for motor, rpm in sorted(self._rpm.items()):
            others = [r for m, r in self._rpm.items() if m != motor]
            reference = statistics.median(others)
            if reference >= self._cfg.rpm_min_spinning and rpm < self._cfg.rpm_collapse_fraction * reference:
                since = self._low_since.setdefault(motor, now_s)
                if now_s - since >= self._cfg.rpm_hold_s and motor not in self._tripped:
                    self._tripped.add(motor)
                    return WatcherTrip(self.name, motor, f"{self._msg_type} rpm {rpm:.0f} vs median "
                                       f"{reference:.0f} of the others for {now_s - since:.2f} s")
            else:
                self._low_since.pop(motor, None)
        return None

    def reset(self) -> None:
        self._tripped.clear()

    def rearm(self, motor: int) -> None:
        self._tripped.discard(motor)
        self._low_since.clear()


class ThrustLossWatcher:
    """ArduPilot's STATUSTEXT "Potential Thrust Loss (N)" trips motor N (any severity; our autopilot's)."""

    name = "thrust-loss"

    def __init__(self, config: WatcherConfig) -> None:
        self._motor_count = config.motor_count
        self._tripped: set[int] = set()

    def feed(self, msg: Any, now_s: float, armed: bool) -> WatcherTrip | None:
        if msg.get_type() != "STATUSTEXT" or not armed:
            return None
        text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("utf-8", "replace")
        match = _THRUST_LOSS_RE.search(text)
        if not match:
            return None
        motor = int(match.group(1))
        if not 1 <= motor <= self._motor_count or motor in self._tripped:
            return None
        self._tripped.add(motor)
        return WatcherTrip(self.name, motor, f"STATUSTEXT {text.strip()!r}")

    def reset(self) -> None:
        self._tripped.clear()

    def rearm(self, motor: int) -> None:
        self._tripped.discard(motor)


class OutputSaturationWatcher:
    """A motor whose output the autopilot holds at saturation while the others are well below it.

    With PWM ESCs there is no telemetry; what shows a lost motor (or propeller) is the controller: it asks
    the failed motor for ever more thrust, so its output saturates, while the others, which still produce
    thrust, stay in the middle of the range. Motor n trips when, armed, for ``output_hold_s`` its output is
    at least ``output_saturation`` of the range (``output_min``..``output_max``) and the median of the
    other motors at most ``output_others_max`` of it. Channel n (1-based: servo n_raw, actuator[n-1]) is
    motor n. A full-throttle climb (every motor high) or a hard manoeuvre shorter than the hold never trips.
    """

    name = "motor-output"

    def __init__(self, config: WatcherConfig) -> None:
        self._cfg = config
        self._held_since: dict[int, float] = {}
        self._tripped: set[int] = set()

    def _outputs(self, msg: Any) -> list[float] | None:
        n = self._cfg.motor_count
        kind = msg.get_type()
        if kind == "SERVO_OUTPUT_RAW":
            if getattr(msg, "port", 0) != 0:
                return None  # port 0 = outputs 1..16
            return [float(getattr(msg, f"servo{i + 1}_raw", 0)) for i in range(n)]
        if kind == "ACTUATOR_OUTPUT_STATUS":
            if msg.active < n:
                return None
            return [float(v) for v in msg.actuator[:n]]
        return None

    def feed(self, msg: Any, now_s: float, armed: bool) -> WatcherTrip | None:
        outputs = self._outputs(msg)
        if outputs is None:
            return None
        if not armed:
            self._held_since.clear()
            return None
        span = self._cfg.output_max - self._cfg.output_min
        frac = [(v - self._cfg.output_min) / span for v in outputs]
        for i, f in enumerate(frac):
            motor = i + 1
            others = statistics.median(frac[:i] + frac[i + 1:])
            if f >= self._cfg.output_saturation and others <= self._cfg.output_others_max:
                since = self._held_since.setdefault(motor, now_s)
                if now_s - since >= self._cfg.output_hold_s and motor not in self._tripped:
                    self._tripped.add(motor)
                    return WatcherTrip(self.name, motor, f"{msg.get_type()} output {motor} at "
                                       f"{outputs[i]:.0f} ({f:.0%} of range), others' median {others:.0%}, "
                                       f"for {now_s - since:.2f} s")
            else:
                self._held_since.pop(motor, None)
        return None

    def reset(self) -> None:
        self._tripped.clear()
        self._held_since.clear()

    def rearm(self, motor: int) -> None:
        self._tripped.discard(motor)


@dataclass(slots=True)
class WatcherSet:
    """The enabled watchers, fed only our vehicle's autopilot, and its armed state (from its HEARTBEAT).

    ``vehicle_system`` None trusts every system (the watchers' own tests); the trigger passes its system id.
    """

    watchers: list[Watcher] = field(default_factory=list)
    armed: bool = False
    vehicle_system: int | None = None
    autopilot_component: int = 1
    rearm_s: float = 1.0
    ignored: int = 0  # messages of other systems/components not looked at (telemetry types only)
    _rearm_due: dict[tuple[str, int], float] = field(default_factory=dict)

    def trusted(self, msg: Any) -> bool:
        """From our vehicle's autopilot."""
        if self.vehicle_system is None:  # any system; the armed state still only from an autopilot
            return msg.get_type() != "HEARTBEAT" or msg.get_srcComponent() == self.autopilot_component
        return (msg.get_srcSystem() == self.vehicle_system
                and msg.get_srcComponent() == self.autopilot_component)

    def feed(self, msg: Any, now_s: float) -> list[WatcherTrip]:
        kind = msg.get_type()
        if kind not in WATCHED_TYPES:
            return []
        if not self.trusted(msg):
            self.ignored += 1
            return []
        if kind == "HEARTBEAT":
            if msg.type != MAV_TYPE_GCS:
                self.armed = bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
        for key, due in list(self._rearm_due.items()):
            if now_s >= due:
                del self._rearm_due[key]
                for watcher in self.watchers:
                    if watcher.name == key[0]:
                        watcher.rearm(key[1])
        trips = []
        for watcher in self.watchers:
            trip = watcher.feed(msg, now_s, self.armed)
            if trip is not None:
                trips.append(trip)
        return trips

    def refused(self, trip: WatcherTrip, now_s: float) -> None:
        """The trigger could not act on ``trip``: let it fire again after ``rearm_s``."""
        self._rearm_due[(trip.watcher, trip.motor)] = now_s + self.rearm_s

    def reset(self) -> None:
        self._rearm_due.clear()
        for watcher in self.watchers:
            watcher.reset()


def build_watchers(config: WatcherConfig, vehicle_system: int | None = None,
                   autopilot_component: int = 1) -> WatcherSet:
    """The watchers ``config.enabled`` names, in a fixed order, trusting ``vehicle_system`` only."""
    watchers: list[Watcher] = []
    if "esc-info" in config.enabled:
        watchers.append(EscInfoWatcher(config))
    if "esc-status" in config.enabled:
        watchers.append(RpmCollapseWatcher("esc-status", "ESC_STATUS", config))
    if "esc-telemetry" in config.enabled:
        watchers.append(RpmCollapseWatcher("esc-telemetry", "ESC_TELEMETRY_1_TO_4", config))
    if "thrust-loss" in config.enabled:
        watchers.append(ThrustLossWatcher(config))
    if "motor-output" in config.enabled:
        watchers.append(OutputSaturationWatcher(config))
    return WatcherSet(watchers=watchers, vehicle_system=vehicle_system,
                      autopilot_component=autopilot_component, rearm_s=config.rearm_s)
