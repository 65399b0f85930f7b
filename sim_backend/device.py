"""The simulated coil driver: the firmware itself (:mod:`emass.sim_backend.sitl`) against the physics Plant.

There is one implementation of the device, the firmware core in ``firmware_arduino/core``; the simulated
driver is that code compiled for this machine (as ArduPilot SITL runs the autopilot against simulated
sensors), and ``emu://`` is the same code as the AVR binary in simavr. They differ only in timing fidelity:
here a main-loop pass takes ``loop_us`` of device time, the physics advances in windows of ``step_us``.

The host's bytes enter the firmware's receiver with their arrival times; the co-simulation loop
(``cosim.c``, :mod:`emass.sim_backend.cosim`) then runs windows of firmware passes and plant steps in C:
each window [t, t + step] the firmware runs through the window, the plant follows with the coil outputs
the firmware switched, each change at its instant, and the gate edges go to the firmware's gate sampler
with their times (an edge reaches the estimator up to one window late, timestamped exactly, as from the
Mega's sampling ISR ring). While the magnets rest under unchanged coil outputs, windows grow to
``IDLE_STEP_S``. The bytes the firmware sent go onto the link at the times it wrote them.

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
from emass.sim_backend.cosim import CoSim
from emass.sim_backend.link import ImpairedLink
from emass.sim_backend.sitl import Firmware, FirmwareStatus

IDLE_STEP_S = 0.01
"""Longest window while both magnets rest under unchanged coil outputs (nothing can move)."""
ACCEL_LSB_PER_G = 16384.0
"""MPU-6050 at +-2 g."""
DEFAULT_BAUD = 115200
"""The rig's serial link (USB and the HC-05)."""
HOST_SLICE_US = 20_000
"""While host bytes are in flight the co-simulation runs in slices of this much device time, each with
the bytes that have arrived by its end in the receiver."""
MAX_SLICE_US = 100_000
"""Longest run of the co-simulation between two takes of the firmware's output (its buffer is finite)."""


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
        self._coil_on_a = mechanism.drive.max_current_a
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
        self._cosim = CoSim(self.firmware, self.plant, step_us=max(1, int(round(self.options.step_s * 1e6))),
                            idle_us=int(IDLE_STEP_S * 1e6), imu=self.options.imu,
                            ideal_sensing=self.options.ideal_sensing,
                            coil_on_a=self._coil_on_a, accel_lsb_per_g=ACCEL_LSB_PER_G)
        self._cosim.feed_accel()
        self._collect()  # FAULT RESET, the coils-off of begin()

    # ================================================================== time

    def run_until(self, t_s: float, stop_on_tx: bool = False) -> float:
        """Run firmware, plant and link up to simulation time ``t_s`` (or the end of the pass that
        reaches it: the device may be up to one main-loop pass ahead), or with ``stop_on_tx`` only until
        the end of the first window that sent bytes; returns the simulation time reached."""
        target = int(math.floor((t_s - self._boot_s) * 1e6 + 1e-6))
        cosim = self._cosim
        while self._us < target:
            # host bytes enter the receiver with their arrival times; while some are in flight, in slices
            # (the receiver holds what is on the wire, not a whole backlog)
            in_flight = self.link.to_device.next_arrival_s() is not None
            end = min(target, self._us + (HOST_SLICE_US if in_flight else MAX_SLICE_US))
            self._feed_host(end)
            stopped = cosim.run(end, stop_on_tx)
            self._us = cosim.us
            self.t_s = self._boot_s + self._us * 1e-6
            sent = self._collect()
            if stopped or (sent and stop_on_tx):
                break
        self.counters.windows = cosim.windows
        self.counters.plant_steps = cosim.plant_steps
        # the target microsecond is reached: that is the target (float times differ in their last bits)
        return t_s if self._us >= target else self.t_s

    def _unwrap(self, t_us: int) -> int:
        """A u32 device time near now as microseconds since boot."""
        d = (t_us - self._us) & 0xFFFF_FFFF
        return self._us + (d - (1 << 32) if d >= 1 << 31 else d)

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
        e, neg, i = self._cosim.energised, self._cosim.negative, self._coil_on_a
        return [0.0 if not e >> c & 1 else (-i if neg >> c & 1 else i) for c in range(self.coil_count)]

    @property
    def estimates_deg(self) -> tuple[float, float]:
        a = self.status().angle_e4
        return a[0] / 1e4, a[1] / 1e4


__all__ = ["SimDevice", "DeviceOptions", "DeviceCounters", "build_hash"]
