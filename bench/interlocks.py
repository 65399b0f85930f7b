"""Host-side safety interlocks (like Bluesky's suspenders and a test stand's cut-offs).

They are evaluated on every decoded device message, in addition to the firmware's own limits, and each trip
makes the session abort to coils-off (ESTOP, DISARM) with the reason logged. An interlock is disabled only
explicitly (``--disable-interlock NAME``), and the session logs that it was.

* ``tilt``: roll or pitch of a TILT_SAMPLE beyond ``tilt_limit_deg``.
* ``coil_temperature``: a first-order thermal model of each coil driven by the COIL_STATE currents exceeds
  ``coil_temp_limit_c`` (see :class:`CoilThermalModel`).
* ``magnet_lost``: the device flags a magnet lost (MAGNET_STATE flags bits 2-3), or a gate is blocked far
  from both estimated magnets (the gate sequence is inconsistent with the estimate).
* ``stream_gap``: the link lost more than ``max_stream_gap`` device frames at once (a gap in the frames'
  ``seq``), a stream lost more than that many messages at once, or a stream that should flow (tilt, magnet
  state) was silent for ``stream_silence_s`` while a scenario runs. A COIL_STATE counter gap is not loss by
  itself: a change-driven state superseded on the device before it was reported still takes a counter value
  (SPEC §3.2). Of such a gap, only as many states as the link lost frames meanwhile may have been lost; the
  rest were superseded, and are counted (:class:`StreamAccounting`), not tripped on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from emass.bench.errors import ConfigError

INTERLOCK_NAMES = ("tilt", "coil_temperature", "magnet_lost", "stream_gap")

COIL_PITCH_DEG = 11.25  # 32 coils on the circle (paper Table 1, ARCHITECTURE.md)
GATE_OFFSET_DEG = 5.625  # gate g sits between coils g and g+1
COPPER_RHO_OHM_M = 1.68e-8
COPPER_ALPHA_PER_K = 0.00393
COPPER_DENSITY_KG_M3 = 8960.0
COPPER_HEAT_J_KG_K = 385.0


def _coil_defaults() -> tuple[float, float]:
    """Resistance (Ω at 20 °C) and heat capacity (J/K) of one coil from paper Table 1.

    46 turns of 0.85 mm copper wire on a 20 mm former: 46 × 0.85 mm = 39.1 mm ≈ the 39.27 mm coil length, so
    a single layer with a mean turn diameter of 20.85 mm, i.e. 3.01 m of wire: 0.089 Ω and 15 g of copper.
    """
    wire_m = 46 * math.pi * (20e-3 + 0.85e-3)
    area_m2 = math.pi * (0.85e-3 / 2) ** 2
    return COPPER_RHO_OHM_M * wire_m / area_m2, wire_m * area_m2 * COPPER_DENSITY_KG_M3 * COPPER_HEAT_J_KG_K


_R20, _HEAT_CAP = _coil_defaults()


@dataclass(slots=True)
class InterlockConfig:
    """Limits of the host-side interlocks; ``disabled`` names the ones switched off on purpose."""

    tilt_limit_deg: float = 30.0
    coil_temp_limit_c: float = 80.0  # the printed tube softens well below the wire's enamel rating
    ambient_c: float = 25.0
    coil_resistance_ohm: float = _R20
    coil_heat_capacity_j_k: float = _HEAT_CAP
    coil_thermal_resistance_k_w: float = 30.0  # assumed (free convection of a small coil); not in the paper
    magnet_gate_margin_deg: float = 2 * COIL_PITCH_DEG
    max_magnet_speed_deg_s: float = 720.0  # how far an estimate may have moved since it was sent
    max_stream_gap: int = 10
    stream_silence_s: float = 1.0
    disabled: frozenset[str] = field(default_factory=frozenset)

    def __post_init__(self) -> None:
        unknown = set(self.disabled) - set(INTERLOCK_NAMES)
        if unknown:
            raise ConfigError(
                f"unknown interlock(s) {', '.join(sorted(unknown))}; known: {', '.join(INTERLOCK_NAMES)}"
            )
        for name in (
            "tilt_limit_deg",
            "coil_temp_limit_c",
            "coil_resistance_ohm",
            "coil_heat_capacity_j_k",
            "coil_thermal_resistance_k_w",
            "magnet_gate_margin_deg",
            "stream_silence_s",
        ):
            if not getattr(self, name) > 0:
                raise ConfigError(f"interlock setting {name} must be > 0, got {getattr(self, name)}")
        if self.max_stream_gap < 1:
            raise ConfigError(f"interlock setting max_stream_gap must be >= 1, got {self.max_stream_gap}")


@dataclass(slots=True)
class StreamAccounting:
    """What the ``stream_gap`` interlock has seen since the session began."""

    frames_lost: int = 0  # device frames missing from the link's seq
    largest_frame_gap: int = 0
    coil_states_superseded: int = 0  # COIL_STATE counter values superseded on the device: not loss
    largest_superseded_burst: int = 0
    coil_states_lost: int = 0  # COIL_STATE counter values that may have been lost on the link
    coil_changes_lost: int = 0  # coil output changes missing from COIL_RECORD (index gaps, SPEC §3.2.1)
    coil_changes_not_recorded: int = 0  # of them, the ones the device could not record (its `lost` grew)


@dataclass(slots=True)
class Superseded:
    """A COIL_STATE counter gap read as states superseded on the device (SPEC §3.2), not as loss."""

    count: int  # counter values superseded
    lost: int  # counter values of the gap that the link may have lost
    counter_from: int
    counter_to: int


@dataclass(slots=True)
class Trip:
    """Why an interlock fired."""

    name: str
    reason: str


class CoilThermalModel:
    """Estimated temperature of each coil: C dT/dt = I² R(T) − (T − T_amb) / R_th (exact step)."""

    def __init__(self, cfg: InterlockConfig, coil_count: int = 32) -> None:
        self.cfg = cfg
        self.temps_c = [cfg.ambient_c] * coil_count
        self.currents_a = [0.0] * coil_count
        self._t_s: float | None = None

    def set_currents(self, t_s: float, currents_a: list[float]) -> None:
        self.advance(t_s)
        self.currents_a = list(currents_a)

    def advance(self, t_s: float) -> None:
        if self._t_s is None:
            self._t_s = t_s
            return
        dt = t_s - self._t_s
        if dt <= 0:
            return
        self._t_s = t_s
        c = self.cfg
        tau = c.coil_heat_capacity_j_k * c.coil_thermal_resistance_k_w
        decay = math.exp(-dt / tau)
        for i, cur in enumerate(self.currents_a):
            r = c.coil_resistance_ohm * (1.0 + COPPER_ALPHA_PER_K * (self.temps_c[i] - 20.0))
            t_inf = c.ambient_c + cur * cur * r * c.coil_thermal_resistance_k_w
            self.temps_c[i] = t_inf + (self.temps_c[i] - t_inf) * decay

    def hottest(self) -> tuple[int, float]:
        i = max(range(len(self.temps_c)), key=self.temps_c.__getitem__)
        return i, self.temps_c[i]


def _angle_diff_deg(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


class Interlocks:
    """Evaluates every interlock on each message; :meth:`check` returns a :class:`Trip` or None.

    Messages are the dataclasses of :mod:`emass.protocol.messages`, recognised by class name so that this
    module has no hard dependency on the decoder.
    """

    def __init__(self, cfg: InterlockConfig | None = None, coil_count: int = 32) -> None:
        self.cfg = cfg or InterlockConfig()
        self.thermal = CoilThermalModel(self.cfg, coil_count)
        self.angles_deg: tuple[float, float] | None = None
        self.angles_t_s = 0.0
        self.angles_device_us: int | None = None
        self.velocities_deg_s = (0.0, 0.0)
        self._last_counter: dict[str, int] = {}
        self._last_seen_s: dict[str, float] = {}
        self._last_seq: int | None = None
        self._lost_at: dict[str, int] = {}  # accounting.frames_lost at a stream's previous message
        self.accounting = StreamAccounting()
        self.last_superseded: Superseded | None = None  # of the latest message (None if it had no gap)
        self._record_next: int | None = None  # the next COIL_RECORD's index in an unbroken history
        self._record_lost: int | None = None
        self.scenario_running = False
        self.expected_streams: set[str] = set()  # streams whose silence trips while a scenario runs

    def enabled(self, name: str) -> bool:
        return name not in self.cfg.disabled

    def on_message(self, msg: Any, t_s: float, seq: int | None = None) -> Trip | None:
        """Update the state with one device message received at host time ``t_s`` in a frame of ``seq``.

        Without ``seq`` the link's losses are unknown, and a COIL_STATE counter gap counts as superseded.
        """
        kind = type(msg).__name__
        trip = None
        self.last_superseded = None
        if seq is not None:
            trip = self._check_seq(int(seq))
        counter = getattr(msg, "counter", None)
        if counter is not None:
            gap_trip = self._check_gap(kind, int(counter), t_s, seq is not None)  # always: it counts
            trip = trip or gap_trip
        if kind == "TiltSample":
            trip = trip or self._check_tilt(msg)
        elif kind == "CoilState":
            currents = [0.0] * len(self.thermal.currents_a)
            bits = int(msg.energised)
            values = list(msg.current_ma)
            j = 0
            for i in range(len(currents)):
                if bits >> i & 1 and j < len(values):
                    currents[i] = values[j] / 1000.0
                    j += 1
            self.thermal.set_currents(t_s, currents)
            trip = trip or self._check_temperature()
        elif kind == "MagnetState":
            self.angles_deg = (msg.angle1_cdeg / 100.0, msg.angle2_cdeg / 100.0)
            self.velocities_deg_s = (msg.velocity1_ddeg_s / 10.0, msg.velocity2_ddeg_s / 10.0)
            self.angles_t_s = t_s
            self.angles_device_us = int(msg.device_time_us)
            if self.enabled("magnet_lost") and int(msg.flags) & 0b1100:
                which = "1" if int(msg.flags) & 0b0100 else "2"
                trip = trip or Trip(
                    "magnet_lost",
                    f"the device lost track of magnet {which} (MAGNET_STATE flags 0x{int(msg.flags):02x})",
                )
        elif kind == "CoilRecord":
            self._check_record(int(msg.index), int(len(msg.entries)), int(msg.lost))
        elif kind == "GateEvent":
            trip = trip or self._check_gate(int(msg.gate), bool(msg.blocked), t_s, int(msg.device_time_us))
        return trip

    def poll(self, t_s: float) -> Trip | None:
        """Time-driven checks (thermal model advance, stream silence); call a few times a second."""
        self.thermal.advance(t_s)
        trip = self._check_temperature()
        if trip or not self.enabled("stream_gap") or not self.scenario_running:
            return trip
        for name in self.expected_streams:
            last = self._last_seen_s.get(name)
            if last is not None and t_s - last > self.cfg.stream_silence_s:
                return Trip(
                    "stream_gap",
                    f"no {name} for {t_s - last:.2f} s "
                    f"(limit {self.cfg.stream_silence_s} s) while a scenario runs",
                )
        return None

    def reset_streams(self) -> None:
        """Forget seq and stream counters (after a reconnect the device may have restarted them)."""
        self._last_counter.clear()
        self._last_seen_s.clear()
        self._last_seq = None
        self._lost_at.clear()
        self._record_next = self._record_lost = None

    def _check_seq(self, seq: int) -> Trip | None:
        last = self._last_seq
        self._last_seq = seq
        if last is None:
            return None
        lost = (seq - last - 1) & 0xFFFF
        if lost >= 0x8000:  # an old or repeated frame (or a reset device), not a gap
            return None
        acc = self.accounting
        acc.frames_lost += lost
        acc.largest_frame_gap = max(acc.largest_frame_gap, lost)
        if lost > self.cfg.max_stream_gap and self.enabled("stream_gap"):
            return Trip(
                "stream_gap",
                f"the link lost {lost} device frames at once (seq {last} -> {seq}, "
                f"limit {self.cfg.max_stream_gap})",
            )
        return None

    def _check_record(self, index: int, entries: int, lost: int) -> None:
        """COIL_RECORD loss (SPEC §3.2.1): changes missing between records, and how many of them the device
        could not record. Counted, never tripped on: the record is the coils' history (for analysis), the
        coils are watched through COIL_STATE; and on a lossy link a long record frame is lost far more often
        than the short frames of the streams that ``stream_gap`` watches."""
        expected, last_lost = self._record_next, self._record_lost
        self._record_next, self._record_lost = (index + entries + 1) & 0xFFFF, lost
        if expected is None:
            return None
        gap = (index - expected) & 0xFFFF
        if gap == 0 or gap >= 0x8000:
            return None
        acc = self.accounting
        not_recorded = min(gap, (lost - last_lost) & 0xFFFF) if last_lost is not None else 0
        acc.coil_changes_lost += gap
        acc.coil_changes_not_recorded += not_recorded
        return None

    def _check_gap(self, kind: str, counter: int, t_s: float, seq_known: bool) -> Trip | None:
        last = self._last_counter.get(kind)
        self._last_counter[kind] = counter
        self._last_seen_s[kind] = t_s
        acc = self.accounting
        link_lost = acc.frames_lost - self._lost_at.get(kind, acc.frames_lost) if seq_known else 0
        self._lost_at[kind] = acc.frames_lost
        if last is None:
            return None
        gap = (counter - last - 1) & 0xFFFF
        if gap == 0 or gap >= 0x8000:  # no gap, or an old or repeated message
            return None
        if kind == "CoilState":
            # SPEC §3.2: a superseded change-driven state takes a counter value; at most as many states as
            # the link lost frames since the previous COIL_STATE can have been lost, the rest were superseded
            lost = min(gap, link_lost)
            superseded = gap - lost
            acc.coil_states_lost += lost
            if superseded:
                acc.coil_states_superseded += superseded
                acc.largest_superseded_burst = max(acc.largest_superseded_burst, superseded)
                self.last_superseded = Superseded(superseded, lost, last, counter)
        else:
            lost, superseded = gap, 0
        if kind == "CoilRecord":
            # the coil record is the history (for analysis): counted, not tripped on; the coils are watched
            # by COIL_STATE, and a long record frame is lost far more often than a short one on a lossy link
            return None
        if lost > self.cfg.max_stream_gap and self.enabled("stream_gap"):
            also = f", {superseded} more superseded on the device" if superseded else ""
            return Trip(
                "stream_gap",
                f"{kind} stream lost {lost} messages at once (counter {last} -> "
                f"{counter}{also}, limit {self.cfg.max_stream_gap})",
            )
        return None

    def _check_tilt(self, msg: Any) -> Trip | None:
        if not self.enabled("tilt"):
            return None
        roll = msg.roll_cdeg / 100.0
        pitch = msg.pitch_cdeg / 100.0
        worst = max(abs(roll), abs(pitch))
        if worst > self.cfg.tilt_limit_deg:
            return Trip(
                "tilt",
                f"tilt roll {roll:.2f} deg / pitch {pitch:.2f} deg beyond the limit of "
                f"{self.cfg.tilt_limit_deg} deg",
            )
        return None

    def _check_temperature(self) -> Trip | None:
        if not self.enabled("coil_temperature"):
            return None
        i, t = self.thermal.hottest()
        if t > self.cfg.coil_temp_limit_c:
            return Trip(
                "coil_temperature",
                f"coil {i} estimated at {t:.1f} C, above the limit of {self.cfg.coil_temp_limit_c} C",
            )
        return None

    def _check_gate(self, gate: int, blocked: bool, t_s: float, device_us: int) -> Trip | None:
        if not blocked or self.angles_deg is None or not self.enabled("magnet_lost"):
            return None
        gate_deg = gate * COIL_PITCH_DEG + GATE_OFFSET_DEG
        if self.angles_device_us is not None:
            # exact age of the estimate on the device clock (u32 difference as signed, SPEC §5)
            d = (device_us - self.angles_device_us) & 0xFFFFFFFF
            age = max(0.0, (d - (1 << 32) if d >= 1 << 31 else d) / 1e6)
        else:
            age = max(0.0, t_s - self.angles_t_s)
        # where each magnet can be by now: its estimate plus what it can have travelled since
        dists = [
            max(0.0, _angle_diff_deg(a, gate_deg) - max(abs(v), self.cfg.max_magnet_speed_deg_s) * age)
            for a, v in zip(self.angles_deg, self.velocities_deg_s, strict=True)
        ]
        if min(dists) > self.cfg.magnet_gate_margin_deg:
            a1, a2 = self.angles_deg
            return Trip(
                "magnet_lost",
                f"gate {gate} ({gate_deg:.3f} deg) blocked, but the magnets are "
                f"estimated at {a1:.2f} and {a2:.2f} deg (gate sequence inconsistent "
                f"with the estimate)",
            )
        return None
