"""The interface between the MAVLink trigger and what it drives (the bench session, or a test double).

The endpoint knows nothing of the coil driver: it drives a :class:`FaultTarget` through a narrow interface
and reads back a :class:`TargetSnapshot` (scenario, and the driver's health: link, device state, latched
faults). The MAV_RESULT values of its decisions are defined here because they cross this seam.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from emass.protocol.errors import EmassError

MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MAV_RESULT_FAILED = 4
MAV_RESULT_NAMES = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED"}
MAV_SEVERITY_CRITICAL = 2
MAV_SEVERITY_WARNING = 4
MAV_SEVERITY_NOTICE = 5
MAV_SEVERITY_INFO = 6

PAPER_MOTOR_NAMES = {1: "I", 2: "II", 3: "III", 4: "IV"}
SCENARIO_NEUTRAL = 5  # RUN_SCENARIO scenario id of "back to the park positions" (SPEC §3.3)
SCENARIO_STATE_NAMES = {0: "IDLE", 1: "RUNNING", 2: "SETTLED", 3: "ABORTED", 4: "FAILED"}
SCENARIO_RESULT_NAMES = {0: "none", 1: "OK", 2: "TIMEOUT", 3: "ABORTED", 4: "FAULT", 5: "MAGNET_LOST"}
STATE_RUNNING = 1
STATE_SETTLED = 2
# HEARTBEAT.state of the coil driver (SPEC §3.2); -1 = not known (no device HEARTBEAT yet, no session)
DEVICE_STATE_NAMES = {-1: "UNKNOWN", 0: "IDLE", 1: "ARMED", 2: "RUNNING", 3: "FAULT", 4: "ESTOP"}
DEVICE_FAULT = 3
DEVICE_ESTOP = 4


class FaultTargetError(EmassError, RuntimeError):
    """The fault target (the bench session) could not carry out a scenario request; -> MAV_RESULT_FAILED."""


class FaultTargetBusy(FaultTargetError):
    """The fault target cannot start now (not connected, a scenario running); -> TEMPORARILY_REJECTED."""


@dataclass(frozen=True, slots=True)
class TriggerInfo:
    """Why a scenario request was made: passed to the target for its run log and for latency measurement."""

    source: str  # "COMMAND_LONG", "COMMAND_INT" or "watcher:<name>"
    sender_system: int
    sender_component: int
    autopilot_motor: int | None
    rx_monotonic_ns: int  # time.monotonic_ns() when the datagram was seen readable on the socket
    detail: str = ""


@dataclass(frozen=True, slots=True)
class TargetSnapshot:
    """What the target reports of the mechanism (SPEC §3.3 scenario ids, states and results) and driver."""

    connected: bool = True
    scenario: int = 0  # last/current RUN_SCENARIO id: 1..4 motor I..IV, 5 neutral, 0 none yet
    state: int = 0  # 0 IDLE 1 RUNNING 2 SETTLED 3 ABORTED 4 FAILED
    result: int = 0  # 0 none 1 OK 2 TIMEOUT 3 ABORTED 4 FAULT 5 MAGNET_LOST
    angle1_deg: float = float("nan")
    angle2_deg: float = float("nan")
    cog_x_m: float = float("nan")
    cog_y_m: float = float("nan")
    device_state: int = -1  # DEVICE_STATE_NAMES
    faults: int = 0  # latched faults as in the device HEARTBEAT: bit code-1 (SPEC §3.6)


@dataclass(frozen=True, slots=True)
class MavlinkRecord:
    """One MAVLink message for the run log."""

    direction: str  # "rx", "tx" or "rejected"
    monotonic_ns: int
    wall_ns: int
    raw: bytes  # the complete MAVLink frame as on the wire
    msg_type: str  # e.g. "COMMAND_LONG", "BAD_DATA"
    src_system: int
    src_component: int
    note: str = ""  # e.g. "duplicate", "unsigned", "wrong signature", "replay", the ACK result


class FaultTarget(Protocol):
    """What the MAVLink endpoint needs of the bench session.

    ``start_scenario`` / ``return_to_neutral`` return once RUN_SCENARIO was accepted by the coil driver (or
    raise :class:`FaultTargetBusy` / :class:`FaultTargetError`); ``start_scenario`` pre-empts a neutral
    return in progress. ``clear_faults`` sends CLEAR_FAULTS and returns once the driver accepted it. They
    are called from the endpoint's thread; ``add_transition_listener`` callbacks may be called from any.
    """

    def start_scenario(self, paper_motor: int, trigger: TriggerInfo) -> None: ...

    def return_to_neutral(self, trigger: TriggerInfo) -> None: ...

    def clear_faults(self, trigger: TriggerInfo) -> None: ...

    def snapshot(self) -> TargetSnapshot: ...

    def add_transition_listener(self, callback: Callable[[TargetSnapshot], None]) -> None: ...

    def log_mavlink(self, record: MavlinkRecord) -> None: ...
