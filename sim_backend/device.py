"""The simulated coil driver: the firmware itself (:mod:`emass.sim_backend.sitl`) against the physics Plant.

There is one implementation of the device, the firmware core in ``firmware_arduino/core``; the simulated
driver is that code compiled for this machine (as ArduPilot SITL runs the autopilot against simulated
sensors), and ``emu://`` is the same code as the AVR binary in simavr. They differ only in timing fidelity:
here a main-loop pass takes ``loop_us`` of device time, the physics advances in windows of ``step_us``.

Each window [t, t + step]: the host bytes that arrive in it enter the firmware's receiver with their arrival
times; the firmware runs its main loop through the window; the plant then advances through the same
window with the coil outputs the firmware switched, each change at its instant (piecewise, so the coils act
exactly when the firmware switched them); the gate edges of the window go to the firmware's gate sampler
with their times (it takes them in its next passes, as from the Mega's sampling ISR ring: an edge reaches
the estimator up to one window late, timestamped exactly); the bytes the firmware sent go onto the link at
the times it wrote them. While the magnets rest under unchanged coil outputs, windows grow to
``IDLE_STEP_S``.

Nothing here reads the wall clock, so the same run gives the same bytes on any machine.
"""

from __future__ import annotations

import math
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

from emass.protocol.errors import ConfigError
from emass.protocol.frames import Decoder
from emass.protocol.messages import (
    Board,
    Capability,
    ControlLaw,
    DeviceState,
    ResetCause,
    ScenarioState,
)
from emass.sim_backend.link import ImpairedLink
from emass.sim_backend.sitl import Firmware, FirmwareStatus

IDLE_STEP_S = 0.01
"""Longest window while both magnets rest under unchanged coil outputs (nothing can move)."""
IMU_PERIOD_S = 0.005
"""The plant's tilt is read for the accelerometer this often (the firmware's TWI reads at 200 Hz)."""
ACCEL_LSB_PER_G = 16384.0
"""MPU-6050 at +-2 g."""
DEFAULT_BAUD = 115200
"""The rig's serial link (USB and the HC-05)."""


def git_build_hash() -> bytes:
    """First 8 bytes of the git commit of this source tree (zeros if git cannot tell)."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent,
                             capture_output=True, text=True, timeout=5, check=True).stdout.strip()
        return bytes.fromhex(out)[:8]
    except (OSError, subprocess.SubprocessError, ValueError):
        return bytes(8)


_BUILD_HASH: bytes | None = None


def build_hash() -> bytes:
    global _BUILD_HASH
    if _BUILD_HASH is None:
        _BUILD_HASH = git_build_hash()
    return _BUILD_HASH


@dataclass(slots=True)
class DeviceOptions:
    """How the simulated driver is built (what HELLO_REPLY announces) and run."""

    imu: bool = True
    bidirectional: bool = False
    """H-bridge drivers (capability BIDIRECTIONAL); the prototype, like the Mega build, switches one way."""
    seed: int = 0
    loop_us: int = 20
    """Device time one main-loop pass takes. The Mega's passes take from ~20 us (an input pass) to ~240 us
    (the worst job; make bench-firmware): the simulation is the same code on a faster clock."""
    step_s: float = 0.001
    """Co-simulation window while anything moves (see the module docstring)."""
    baud: int = DEFAULT_BAUD
    """The firmware's UART rate (0 = unlimited)."""
    ideal_sensing: bool = False
    """Every scenario's law runs on the true positions (RUN_SCENARIO flags bit0 asks for it per run)."""
    mechanism_path: str | None = None
    """A physics TOML file; None = the physics default."""
    record_tx: bool = False
    """Keep every frame put on the link and every valid frame the firmware received (``counters``, tests)."""

    def __post_init__(self) -> None:
        if not 1 <= self.loop_us <= 10_000 or int(self.loop_us) != self.loop_us:
            raise ConfigError(f"device option loop_us must be a whole number of 1..10000 us, "
                              f"got {self.loop_us!r}")
        if not 1e-5 <= self.step_s <= 0.01:
            raise ConfigError(f"device option step_us must be within 10..10000 us, got {self.step_s * 1e6!r}")
        if self.baud < 0:
            raise ConfigError(f"device option baud must be >= 0, got {self.baud!r}")

    @property
    def capabilities(self) -> int:
        caps = Capability.SIMULATED | Capability.SERIAL1
        if self.imu:
            caps |= Capability.IMU
        if self.bidirectional:
            caps |= Capability.BIDIRECTIONAL
        return int(caps)


@dataclass(slots=True)
class DeviceCounters:
    """What the device did, for tests and the demo (beyond what its HEARTBEAT reports)."""

    frames_sent: int = 0
    frames_received: int = 0
    tx_dropped: int = 0
    windows: int = 0
    plant_steps: int = 0
    tx_log: list[tuple[int, int, int | None]] = field(default_factory=list)
    """With ``DeviceOptions.record_tx``: (seq, type, stream counter or None) of each frame sent."""
    rx_log: list[tuple[int, int]] = field(default_factory=list)
    """With ``DeviceOptions.record_tx``: (seq, type) of each valid frame that reached the firmware."""


class SimDevice:
    """The firmware and the plant on one time line (see the module docstring)."""

    def __init__(self, link: ImpairedLink, options: DeviceOptions | None = None,
                 start_s: float = 0.0) -> None:
        from emass.sim_backend.physics.config import load_config
        from emass.sim_backend.physics.plant import Plant

        self.options = options or DeviceOptions()
        self.link = link
        mechanism = load_config(self.options.mechanism_path)
        if not self.options.bidirectional:
            mechanism = mechanism.replace(**{"drive.driver": "unidirectional"})
        self.mechanism = mechanism
        n = mechanism.geometry.n_coils
        if n != 32:
            raise ConfigError(f"the firmware drives 32 coils and 32 gates; the mechanism config has {n}")
        self.plant = Plant(mechanism, seed=self.options.seed)
        self.coil_count = n
        self.t_s = start_s
        self._boot_s = start_s
        self._us = 0  # device time since boot, us, not wrapped
        self._plant_us = 0  # the plant's time, us (it may lag while nothing moves)
        self._coil_on_a = mechanism.drive.max_current_a
        self._currents = [0.0] * n
        self._energised = 0
        self._coils_changed = False  # the outputs changed since the plant's last step
        self._next_imu_us = 0
        self.counters = DeviceCounters()
        self._tx_decoder = Decoder("to_host") if self.options.record_tx else None
        self._rx_decoder = Decoder("to_device") if self.options.record_tx else None
        gate_levels = sum(1 << g for g, b in enumerate(self.plant.gate_blocked) if b)
        baud = self.options.baud
        self.firmware = Firmware(
            capabilities=self.options.capabilities, board=int(Board.SIMULATED), build_hash=build_hash(),
            reset_cause=int(ResetCause.POWER_ON), gate_levels=gate_levels, start_us=0,
            pass_us=self.options.loop_us, baud=(baud, baud), imu_present=self.options.imu,
            force_ideal=self.options.ideal_sensing)
        self._step_us = max(1, int(round(self.options.step_s * 1e6)))
        self._feed_accel()
        self._collect()  # FAULT RESET, the coils-off of begin()

    # ================================================================== time

    def run_until(self, t_s: float, stop_on_tx: bool = False) -> float:
        """Run firmware, plant and link up to simulation time ``t_s`` (or the end of the pass that
        reaches it: the device may be up to one main-loop pass ahead), or with ``stop_on_tx`` only until
        the end of the first pass that sent bytes; returns the simulation time reached."""
        target = int(math.floor((t_s - self._boot_s) * 1e6 + 1e-6))
        step_us = max(1, int(round(self.options.step_s * 1e6)))
        idle_us = int(IDLE_STEP_S * 1e6)
        while self._us < target:
            quiet = self._resting_under_same_coils()
            end = min(target, self._us + (idle_us if quiet else step_us))
            if self._window(end, stop_on_tx) and stop_on_tx:
                break
        # the target microsecond is reached: that is the target (float times differ in their last bits)
        return t_s if self._us >= target else self.t_s

    def _unwrap(self, t_us: int) -> int:
        """A u32 device time near now as microseconds since boot."""
        d = (t_us - self._us) & 0xFFFF_FFFF
        return self._us + (d - (1 << 32) if d >= 1 << 31 else d)

    def _plant_resting(self) -> bool:
        v = self.plant.velocities_deg_s
        return v[0] == 0.0 and v[1] == 0.0

    def _resting_under_same_coils(self) -> bool:
        """Both magnets at rest after a step under the coil outputs they still have: a fixed point of the
        mechanism (static friction holds them, the kernel's stick-slip is exact), so nothing moves until
        the firmware switches a coil."""
        return not self._coils_changed and self._plant_resting()

    def _window(self, end_us: int, stop_on_tx: bool = False) -> bool:
        """One co-simulation window (the module docstring); True if it sent bytes."""
        fw = self.firmware
        self.counters.windows += 1
        self._feed_host(end_us)
        reached_us = self._unwrap(fw.run(end_us, stop_on_tx))
        events = fw.take_coils()
        if events:
            for t, energised, negative in events:
                self._advance_plant(self._unwrap(t), force=True)
                self._set_coils(energised, negative)
        # the plant follows at least every step_s (a window cut short by output does not step it)
        if reached_us - self._plant_us >= self._step_us:
            self._advance_plant(reached_us)
            if self._energised or self.options.ideal_sensing:
                self._feed_truth()
        self._us = reached_us
        self.t_s = self._boot_s + reached_us * 1e-6
        if reached_us >= self._next_imu_us:
            self._feed_accel()
        return self._collect()

    def _advance_plant(self, t_us: int, force: bool = False) -> None:
        """Bring the plant to ``t_us``. While both magnets rest under unchanged coil outputs, nothing can
        change but the damped tilt and the coil temperatures (exact exponentials for constant currents), so
        the plant is then advanced at the latest every IDLE_STEP_S, or when a coil switches."""
        dt_us = t_us - self._plant_us
        if dt_us <= 0:
            return
        if not force and dt_us < IDLE_STEP_S * 1e6 and self._resting_under_same_coils():
            return
        self._plant_us = t_us
        self._coils_changed = False
        self.counters.plant_steps += 1
        fw = self.firmware
        for edge in self.plant.advance(dt_us * 1e-6):
            fw.gate(int(round(edge.t_s * 1e6)), edge.gate, edge.blocked)

    def _set_coils(self, energised: int, negative: int) -> None:
        self._energised = energised
        self._coils_changed = True
        i = self._coil_on_a
        self._currents = [0.0 if not energised >> c & 1 else (-i if negative >> c & 1 else i)
                          for c in range(self.coil_count)]
        self.plant.set_coil_currents(self._currents)

    def _feed_host(self, end_us: int) -> None:
        """Host bytes that reach the device by ``end_us`` enter the firmware's receiver at their arrival."""
        chunks = self.link.to_device.receive_chunks(self._boot_s + end_us * 1e-6)
        for t0, dt, data in chunks:
            t_us = int(round((t0 - self._boot_s) * 1e6))
            self.firmware.rx(0, data, max(t_us, 0), int(round(dt * 1e9)))
            if self._rx_decoder is not None:
                for f in self._rx_decoder.feed(data):
                    self.counters.frames_received += 1
                    self.counters.rx_log.append((f.seq, int(f.type)))

    def _feed_accel(self) -> None:
        """The plant's tilt as MPU-6050 counts: roll about x, pitch about y (as emu://'s co-simulation)."""
        self._next_imu_us = self._us + int(IMU_PERIOD_S * 1e6)
        if not self.options.imu:
            return
        self._advance_plant(self._us, force=True)
        roll, pitch = self.plant.tilt_deg()
        r, p = math.radians(roll), math.radians(pitch)
        g = ACCEL_LSB_PER_G
        self.firmware.accel(round(-math.sin(p) * g), round(math.sin(r) * math.cos(p) * g),
                            round(math.cos(r) * math.cos(p) * g))

    def _feed_truth(self) -> None:
        """The plant's positions for a scenario run with ideal sensing (the firmware ignores them else)."""
        a = self.plant.angles_deg
        v = self.plant.velocities_deg_s
        self.firmware.truth((int(round(a[0] * 1e4)), int(round(a[1] * 1e4))),
                            (int(round(v[0] * 1e3)), int(round(v[1] * 1e3))))

    def _collect(self) -> bool:
        """The firmware's bytes onto the link, at the device times they were written; True if any."""
        boot = self._boot_s
        send = self.link.to_host.send
        chunks = self.firmware.take_tx(0)
        for t, data in chunks:
            send(data, boot + self._unwrap(t) * 1e-6)
            if self._tx_decoder is not None:
                self._record(data)
        self.firmware.take_tx(1)  # the HC-05 link is not connected in the simulation
        return bool(chunks)

    def _record(self, data: bytes) -> None:
        assert self._tx_decoder is not None
        for f in self._tx_decoder.feed(data):
            self.counters.frames_sent += 1
            counter = getattr(f.message, "counter", None)
            self.counters.tx_log.append((f.seq, int(f.type), counter))

    # ================================================================== introspection (tests, demo)

    def status(self) -> FirmwareStatus:
        st = self.firmware.status()
        self.counters.tx_dropped = st.tx_dropped
        return st

    @property
    def state(self) -> DeviceState:
        return DeviceState(self.status().state)

    @property
    def faults(self) -> int:
        return self.status().faults

    @property
    def scenario_state(self) -> ScenarioState:
        return ScenarioState(self.status().scenario_state)

    @property
    def scenario_law(self) -> ControlLaw:
        return ControlLaw(self.status().scenario_law)

    @property
    def coil_currents_a(self) -> list[float]:
        """The currents the coils carry now (A): the firmware's outputs at the driver's on-current."""
        return list(self._currents)

    @property
    def estimates_deg(self) -> tuple[float, float]:
        a = self.status().angle_e4
        return a[0] / 1e4, a[1] / 1e4


__all__ = ["SimDevice", "DeviceOptions", "DeviceCounters", "build_hash"]
