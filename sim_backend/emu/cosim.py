"""Co-simulation: the emulated firmware and the physics Plant advanced together, step by step.

Each step of ``step_s`` (default 25 us of AVR time):

1. the coil currents the plant sees are those the coil pins commanded during the previous step (zero-order
   hold, time-weighted, so a PWM'd pin gives its mean current): current = ``coil_on_current_a`` x fraction of
   the step the pin was on x direction sign (H-bridge direction pin per the pin map, else +1);
2. the plant advances ``step_s`` and returns its gate edges with their exact times (paper Fig. 8 gates, with
   the configured sensor latency); each edge is scheduled on its gate's input pin at the exact AVR cycle;
3. the AVR runs to the end of the step, so it sees every edge at the right cycle.

The coils therefore act one step (25 us) late, while gate timing, which the firmware timestamps, is exact.
The step is that short because the lag adds up: with 100 us steps, the analysis of runs that start where
the previous one ended (its replay switches the coils at their logged instants, as the rig does) was off the
device's settle time by up to 10.2 %, with 25 us by at most 6.1 % (tests/analysis/emu_acceptance.py
--chain); an emulated run then takes about twice the wall time.

The tilt is written into the MPU-6050 registers every ``imu_period_s`` (accelerometer at +-2 g: 16384 LSB/g;
roll about the paper's x axis, pitch about y: a = (-sin pitch, sin roll cos pitch, cos roll cos pitch) g, so
roll = atan2(a_y, a_z), pitch = atan2(-a_x, hypot(a_y, a_z))).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Protocol

from emass.protocol.errors import ConfigError

from .board import EmulatedBoard, EmulatorError, PortChange, UartByte
from .pinmap import PinMap

__all__ = ["CoSimConfig", "CoSimulation", "CoilEvent", "PlantLike"]

ACCEL_LSB_PER_G = 16384.0
GYRO_LSB_PER_DEG_S = 131.0


class PlantLike(Protocol):
    """What the co-simulation needs of :class:`emass.sim_backend.physics.plant.Plant` (ARCHITECTURE.md)."""

    def set_coil_currents(self, currents_a: Any) -> None: ...

    def advance(self, dt_s: float) -> list[Any]: ...

    @property
    def gate_blocked(self) -> Any: ...

    def tilt_deg(self) -> tuple[float, float]: ...


@dataclass(frozen=True, slots=True)
class CoSimConfig:
    """Lockstep settings; ``coil_on_current_a`` None takes the plant's drive.max_current_a (paper: 10 A)."""

    step_s: float = 25e-6
    coil_on_current_a: float | None = None
    imu_period_s: float = 1e-3

    def __post_init__(self) -> None:
        if not 1e-6 <= self.step_s <= 0.01:
            raise ConfigError(f"co-simulation step_s must be 1 us..10 ms, got {self.step_s}")
        if self.coil_on_current_a is not None and not 0 < self.coil_on_current_a <= 100:
            raise ConfigError(f"coil_on_current_a must be in (0, 100] A, got {self.coil_on_current_a}")
        if not self.imu_period_s > 0:
            raise ConfigError(f"imu_period_s must be positive, got {self.imu_period_s}")


@dataclass(frozen=True, slots=True)
class CoilEvent:
    """Coil ``coil`` (0-based) changed to ``sign`` (0 off, +1/-1 on) at AVR ``cycle``."""

    cycle: int
    coil: int
    sign: int


def _edge_fields(edge: Any) -> tuple[float, int, bool]:
    """(reported time t_s, gate, blocked) of a plant GateEdge (emass.sim_backend.physics.plant)."""
    try:
        return float(edge.t_s), int(edge.gate), bool(edge.blocked)
    except AttributeError as exc:
        raise ConfigError(f"plant gate edge {edge!r} lacks t_s/gate/blocked (Plant API)") from exc


@dataclass(slots=True)
class _Totals:
    steps: int = 0
    gate_edges: int = 0
    wall_s: float = 0.0
    uart_bytes: dict[int, int] = field(default_factory=dict)


class CoSimulation:
    """The board and (optionally) a plant in lockstep. Without a plant only the pins and UARTs run."""

    def __init__(
        self,
        board: EmulatedBoard,
        pinmap: PinMap,
        plant: PlantLike | None = None,
        config: CoSimConfig | None = None,
    ) -> None:
        self.board = board
        self.pinmap = pinmap
        self.plant = plant
        self.config = config or CoSimConfig()
        self.step_cycles = max(1, board.cycles(self.config.step_s))
        current = self.config.coil_on_current_a
        if current is None:
            drive = getattr(getattr(plant, "config", None), "drive", None)
            current = float(getattr(drive, "max_current_a", 10.0))
        self.coil_on_current_a = current
        self.port_levels: dict[str, int] = {}
        self._signs = [0] * pinmap.coil_count
        self._fraction = [0.0] * pinmap.coil_count
        self.coil_events: list[CoilEvent] = []
        self.uart_out: dict[int, bytearray] = {0: bytearray(), 1: bytearray()}
        self.uart_log: list[UartByte] = []
        self.keep_uart_log = False  # True: every UART byte is also kept in uart_log with its cycle
        self.resets: list[int] = []
        self.stopped: str | None = None
        self.totals = _Totals()
        self._plant_origin_cycle = board.cycle
        self._next_imu_cycle = board.cycle
        self._imu_period_cycles = max(1, board.cycles(self.config.imu_period_s))
        self._last_imu: tuple[int, ...] | None = None
        if plant is not None:
            blocked = list(plant.gate_blocked)
            if len(blocked) != pinmap.gate_count:
                raise ConfigError(
                    f"the plant has {len(blocked)} gates but the pin map {pinmap.source or ''} wires "
                    f"{pinmap.gate_count}"
                )
            self._apply_gates(blocked, board.cycle)

    # ------------------------------------------------------------ inputs

    def _apply_gates(self, blocked: list[bool], cycle: int) -> None:
        levels = self.pinmap.gate_levels(blocked)
        for port, mask in self.pinmap.gate_masks().items():
            self.board.set_pins(port, mask, levels.get(port, 0) & mask, cycle)

    def _set_gate(self, gate: int, blocked: bool, cycle: int) -> None:
        if not 0 <= gate < self.pinmap.gate_count:
            raise ConfigError(f"plant reported gate {gate}, the pin map has {self.pinmap.gate_count} gates")
        pin = self.pinmap.gates[gate]
        level = self.pinmap.gate_blocked_level if blocked else 1 - self.pinmap.gate_blocked_level
        self.board.set_pins(pin.port, 1 << pin.bit, level << pin.bit, cycle)

    def _update_imu(self) -> None:
        assert self.plant is not None
        roll, pitch = self.plant.tilt_deg()
        r, p = math.radians(roll), math.radians(pitch)
        accel = (-math.sin(p), math.sin(r) * math.cos(p), math.cos(r) * math.cos(p))
        raw = tuple(round(a * ACCEL_LSB_PER_G) for a in accel)
        if raw != self._last_imu:  # one line per change keeps the control channel quiet at rest
            self.board.set_imu_raw(raw, 0, (0, 0, 0))  # type: ignore[arg-type]
            self._last_imu = raw

    # ------------------------------------------------------------ outputs

    def _account_pins(self, changes: list[PortChange], c0: int, c1: int) -> None:
        """Time-weighted coil commands over [c0, c1] from the port changes of the step."""
        n = self.pinmap.coil_count
        if not changes:
            self._fraction = [float(s) for s in self._signs]
            return
        acc = [0.0] * n
        t = c0
        signs = self._signs
        for ch in changes:
            at = min(max(ch.cycle, c0), c1)
            if at > t:
                for i, s in enumerate(signs):
                    if s:
                        acc[i] += s * (at - t)
                t = at
            self.port_levels[ch.port] = ch.value
            new = self.pinmap.coil_signs(self.port_levels)
            for i in range(n):
                if new[i] != signs[i]:
                    self.coil_events.append(CoilEvent(ch.cycle, i, new[i]))
            signs = new
        if c1 > t:
            for i, s in enumerate(signs):
                if s:
                    acc[i] += s * (c1 - t)
        self._signs = signs
        span = max(1, c1 - c0)
        self._fraction = [a / span for a in acc]

    def _de_energise(self) -> None:
        """The board is gone (emulator failed): no coil current stays on in the physics either."""
        self._signs = [0] * self.pinmap.coil_count
        self._fraction = [0.0] * self.pinmap.coil_count
        if self.plant is not None:
            self.plant.set_coil_currents([0.0] * self.pinmap.coil_count)

    @property
    def coil_signs(self) -> list[int]:
        """Each coil now: 0 off, +1/-1 on (from the pin levels)."""
        return list(self._signs)

    @property
    def coils_on(self) -> int:
        return sum(1 for s in self._signs if s)

    # ------------------------------------------------------------ stepping

    @property
    def time_s(self) -> float:
        """AVR time since reset."""
        return self.board.seconds()

    def step(self, until_cycle: int | None = None) -> list[UartByte]:
        """One lockstep step (shortened to end at ``until_cycle``); returns the UART bytes sent during it."""
        c0 = self.board.cycle
        c1 = c0 + self.step_cycles
        if until_cycle is not None and c0 < until_cycle < c1:
            c1 = until_cycle
        if self.plant is not None:
            self.plant.set_coil_currents([f * self.coil_on_current_a for f in self._fraction])
            edges = self.plant.advance((c1 - c0) / self.board.frequency_hz)
            for edge in edges:
                t_s, gate, blocked = _edge_fields(edge)
                cycle = self._plant_origin_cycle + round(t_s * self.board.frequency_hz)
                self._set_gate(gate, blocked, max(cycle, c0))
            self.totals.gate_edges += len(edges)
            if c0 >= self._next_imu_cycle:
                self._update_imu()
                self._next_imu_cycle = c0 + self._imu_period_cycles
        try:
            result = self.board.run_until(c1)
        except EmulatorError:
            self._de_energise()
            raise
        self._account_pins(result.port_changes, c0, result.cycle)
        for b in result.uart_bytes:
            self.uart_out.setdefault(b.uart, bytearray()).append(b.byte)
            self.totals.uart_bytes[b.uart] = self.totals.uart_bytes.get(b.uart, 0) + 1
        if self.keep_uart_log:
            self.uart_log.extend(result.uart_bytes)
        self.resets.extend(result.resets)
        if result.stopped and self.stopped is None:
            self.stopped = result.stopped
        self.totals.steps += 1
        return result.uart_bytes

    def advance_to(self, t_s: float, *, stop_on_uart: int | None = None, realtime: bool = False) -> bool:
        """Step until the AVR time reaches ``t_s``; True if it stopped early on ``stop_on_uart`` bytes.

        ``realtime`` paces the steps to the wall clock (the emulated board then runs like the real one, as
        long as the machine keeps up).
        """
        target = self.board.cycles(t_s)
        wall0 = time.perf_counter()
        emu0 = self.board.cycle
        while self.board.cycle < target:
            out = self.step(target)
            if realtime:
                ahead = (self.board.cycle - emu0) / self.board.frequency_hz - (time.perf_counter() - wall0)
                if ahead > 0.002:
                    time.sleep(ahead)
            if stop_on_uart is not None and any(b.uart == stop_on_uart for b in out):
                self.totals.wall_s += time.perf_counter() - wall0
                return True
        self.totals.wall_s += time.perf_counter() - wall0
        return False

    def take_uart(self, uart: int = 0, max_bytes: int | None = None) -> bytes:
        """Remove and return bytes the firmware sent on ``uart``."""
        buf = self.uart_out.setdefault(uart, bytearray())
        n = len(buf) if max_bytes is None else min(max_bytes, len(buf))
        data = bytes(buf[:n])
        del buf[:n]
        return data
