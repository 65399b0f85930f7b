"""Lockstep co-simulation on the AVR test program, which mirrors its gate inputs (port K) onto its coil
outputs (port A): a gate edge the plant reports at an exact time must reach the pins at that cycle, and the
coil it switches must reach the plant as a time-weighted current in the next step.

The plant here is a scripted stand-in with the Plant API (ARCHITECTURE.md): it records the currents it is
given and reports gate edges at chosen times, so the lockstep arithmetic can be checked exactly; the real
physics runs against the real firmware in test_firmware_*.py.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import pytest
from emass.protocol.errors import ConfigError
from emass.sim_backend.emu.board import EmulatedBoard
from emass.sim_backend.emu.cosim import CoSimConfig, CoSimulation
from emass.sim_backend.emu.pinmap import PinMap

F = 16_000_000


@dataclass
class Edge:
    t_s: float
    gate: int
    blocked: bool


class ScriptedPlant:
    def __init__(self, edges: list[Edge], gates: int = 8, tilt: tuple[float, float] = (0.0, 0.0)) -> None:
        self.edges = sorted(edges, key=lambda e: e.t_s)
        self.time_s = 0.0
        self.gate_blocked = [False] * gates
        self.currents: list[tuple[float, list[float]]] = []
        self.tilt = tilt

    def set_coil_currents(self, currents_a: list[float]) -> None:
        self.currents.append((self.time_s, list(currents_a)))

    def advance(self, dt_s: float) -> list[Edge]:
        end = self.time_s + dt_s
        due = [e for e in self.edges if self.time_s <= e.t_s < end]
        for e in due:
            if e.gate < len(self.gate_blocked):
                self.gate_blocked[e.gate] = e.blocked
        self.time_s = end
        return due

    def tilt_deg(self) -> tuple[float, float]:
        return self.tilt


def _cosim(elf: Path, pinmap: Path, plant: ScriptedPlant) -> CoSimulation:
    board = EmulatedBoard(elf)
    try:
        config = CoSimConfig(step_s=100e-6, coil_on_current_a=10.0)
        return CoSimulation(board, PinMap.load(pinmap), plant, config)
    except Exception:
        board.close()
        raise


def test_gate_edge_reaches_the_pin_at_its_cycle_and_the_coil_current_follows(
    echo_elf: Path, echo_pinmap: Path
) -> None:
    t_on, t_off = 1.23456e-3, 2.5e-3
    plant = ScriptedPlant([Edge(t_on, 3, True), Edge(t_off, 3, False)])
    sim = _cosim(echo_elf, echo_pinmap, plant)
    try:
        sim.advance_to(4e-3)
        on = [e for e in sim.coil_events if e.coil == 3]
        assert [e.sign for e in on] == [1, 0]
        # the test program copies PINK to PORTA within a few dozen cycles of the edge
        assert 0 <= on[0].cycle - round(t_on * F) < 100
        assert 0 <= on[1].cycle - round(t_off * F) < 100
        currents = {round(t * 1e4): c[3] for t, c in plant.currents}  # keyed by step (0.1 ms)
        # step 12 [1.2, 1.3) ms holds the edge: the plant gets its on-fraction one step later (step 13)
        assert currents[12] == 0.0
        assert currents[13] == pytest.approx(10.0 * (1.3e-3 - t_on) / 1e-4, abs=0.1)
        assert currents[14] == 10.0
        assert currents[25] == 10.0  # on for all of step 24
        assert currents[26] == pytest.approx(0.0, abs=0.1)  # off from 2.5 ms (+ loop latency)
        assert all(c[0] == 0.0 for _t, c in plant.currents)
    finally:
        sim.board.close()


def test_initial_gate_states_are_applied_before_the_first_step(echo_elf: Path, echo_pinmap: Path) -> None:
    plant = ScriptedPlant([])
    plant.gate_blocked[0] = plant.gate_blocked[7] = True
    sim = _cosim(echo_elf, echo_pinmap, plant)
    try:
        sim.advance_to(0.5e-3)
        assert sim.coil_signs == [1, 0, 0, 0, 0, 0, 0, 1]
        assert sim.coils_on == 2
    finally:
        sim.board.close()


def test_tilt_reaches_the_imu_registers(echo_elf: Path, echo_pinmap: Path) -> None:
    plant = ScriptedPlant([], tilt=(0.0, 10.0))
    sim = _cosim(echo_elf, echo_pinmap, plant)
    try:
        sim.advance_to(2e-3)
        sim.board.send_uart(0, b"I")
        sim.advance_to(8e-3)
        reply = sim.take_uart(0)
        assert reply[:2] == b"B\x01"
        i = reply.index(b"I", 2)
        ax = int.from_bytes(reply[i + 3 : i + 5], "big", signed=True)
        assert ax == round(-math.sin(math.radians(10.0)) * 16384)
    finally:
        sim.board.close()


def test_plant_and_pin_map_must_agree_on_the_gates(echo_elf: Path, echo_pinmap: Path) -> None:
    with pytest.raises(ConfigError, match="16 gates but the pin map"):
        _cosim(echo_elf, echo_pinmap, ScriptedPlant([], gates=16))
    sim = _cosim(echo_elf, echo_pinmap, ScriptedPlant([Edge(1e-4, 12, True)]))
    try:
        with pytest.raises(ConfigError, match="gate 12"):
            sim.advance_to(1e-3)
    finally:
        sim.board.close()


def test_lockstep_runs_are_identical(echo_elf: Path, echo_pinmap: Path) -> None:
    def run() -> tuple[list, list]:
        edges = [Edge(0.1e-3 + k * 0.137e-3, k % 8, k % 3 != 0) for k in range(40)]
        plant = ScriptedPlant(edges)
        sim = _cosim(echo_elf, echo_pinmap, plant)
        try:
            sim.advance_to(7e-3)
            return sim.coil_events, plant.currents
        finally:
            sim.board.close()

    assert run() == run()


def test_bad_step_is_refused() -> None:
    with pytest.raises(ConfigError, match="step_s"):
        CoSimConfig(step_s=0.5)


def test_a_failed_emulator_leaves_no_current_in_the_plant(echo_elf: Path, echo_pinmap: Path) -> None:
    from emass.sim_backend.emu.board import EmulatorError

    plant = ScriptedPlant([])
    plant.gate_blocked[2] = True  # mirrored: coil 2 on
    sim = _cosim(echo_elf, echo_pinmap, plant)
    sim.advance_to(1e-3)
    assert sim.coil_signs[2] == 1 and plant.currents[-1][1][2] == 10.0
    sim.board._proc.kill()  # the emulator dies mid-run
    sim.board._proc.wait()
    with pytest.raises(EmulatorError, match="exited"):
        sim.advance_to(2e-3)
    assert plant.currents[-1][1] == [0.0] * 8
    assert sim.coils_on == 0
    sim.board.close()
