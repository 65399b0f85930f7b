"""The closed loop over MAVLink: the flight model as the vehicle's autopilot on the link to ``emass mavlink``.

The flight model heartbeats as system 1, component 1 (a quadrotor with a generic autopilot). At the switch it
sends MAV_CMD_INJECT_FAILURE (param1 SYSTEM_MOTOR = 101, param2 OFF = 1, param3 = the autopilot's 1-based
motor number of the failed paper motor through the bridge's quad-X map) to the bridge (component 191), and
repeats it every 0.5 s until a COMMAND_ACK comes (four copies at most, as MAVSDK does). The bridge runs the
motor's scenario on its coil driver and reports the magnets as NAMED_VALUE_FLOAT ``EMASS_A1`` / ``EMASS_A2``
(deg) at ``emass mavlink --telemetry-rate``; the latest pair gives the CoG.

The bridge runs on the wall clock, so the flight is paced to it: ``at(t)`` sleeps until ``t`` seconds have
passed since the first call. RotorPy is slower than real time here (about 1 s of CPU a simulated second), so
the flight lags and the magnets then move faster relative to it than they really would: ``max_lag_s``
says by how much.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from typing import Any

from emass.bench.mavlink_requests import QUAD_X_MOTOR_MAP

MAV_CMD_INJECT_FAILURE = 420
FAILURE_UNIT_SYSTEM_MOTOR = 101
FAILURE_TYPE_OFF = 1
BRIDGE_COMPONENT = 191  # MAV_COMP_ID_ONBOARD_COMPUTER, emass mavlink's default
PAPER_NUMBER = {"I": 1, "II": 2, "III": 3, "IV": 4}


@dataclass
class MavlinkMagnets:
    """``at(t)`` as :class:`emass.flight.model.MagnetSchedule`, with the angles from ``emass mavlink``."""

    mav_url: str                     # e.g. udpout:127.0.0.1:14560 (the bridge listens with udpin)
    motor: str
    start_s: float
    initial_deg: tuple[float, float] = (90.0, 270.0)
    system_id: int = 1
    bridge_component: int = BRIDGE_COMPONENT
    ack_result: int | None = None
    sent: int = 0
    max_lag_s: float = 0.0
    telemetry: int = 0
    trace: list[tuple[float, float, float]] = field(default_factory=list)
    _conn: Any = None
    _t0: float | None = None
    _angles: list[float | None] = field(default_factory=lambda: [None, None])
    _next_hb: float = 0.0
    _next_cmd: float = 0.0

    def open(self) -> MavlinkMagnets:
        from pymavlink import mavutil

        os.environ.setdefault("MAVLINK20", "1")
        self._conn = mavutil.mavlink_connection(self.mav_url, source_system=self.system_id,
                                                source_component=1)
        self._heartbeat()
        return self

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def __enter__(self) -> MavlinkMagnets:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def instance(self) -> int:
        """The autopilot's motor number of the failed paper motor (the bridge's quad-X map, inverted)."""
        n = QUAD_X_MOTOR_MAP.autopilot_motor(PAPER_NUMBER[self.motor])
        assert n is not None
        return n

    def _heartbeat(self) -> None:
        from pymavlink.dialects.v20 import common as mav

        self._conn.mav.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_GENERIC, 0, 0,
                                      mav.MAV_STATE_ACTIVE)

    def _poll(self, t: float) -> None:
        while True:
            msg = self._conn.recv_match(blocking=False)
            if msg is None:
                return
            kind = msg.get_type()
            if kind == "NAMED_VALUE_FLOAT":
                name = msg.name.rstrip("\x00") if isinstance(msg.name, str) else msg.name
                if name in ("EMASS_A1", "EMASS_A2"):
                    self._angles[0 if name == "EMASS_A1" else 1] = float(msg.value)
                    self.telemetry += 1
            elif kind == "COMMAND_ACK" and msg.command == MAV_CMD_INJECT_FAILURE and self.ack_result is None:
                self.ack_result = int(msg.result)

    def at(self, t: float) -> tuple[float, float]:
        """The magnets' angles at flight time ``t``, paced to the wall clock."""
        now = time.monotonic()
        if self._t0 is None:
            self._t0 = now
        wall = now - self._t0
        if wall < t:
            time.sleep(t - wall)
            wall = t
        self.max_lag_s = max(self.max_lag_s, wall - t)
        if wall >= self._next_hb:
            self._heartbeat()
            self._next_hb = wall + 1.0
        if t >= self.start_s and self.ack_result is None and self.sent < 4 and wall >= self._next_cmd:
            self._conn.mav.command_long_send(self.system_id, self.bridge_component, MAV_CMD_INJECT_FAILURE,
                                             self.sent, FAILURE_UNIT_SYSTEM_MOTOR, FAILURE_TYPE_OFF,
                                             self.instance, 0, 0, 0, 0)
            self.sent += 1
            self._next_cmd = wall + 0.5
        self._poll(t)
        if self._angles[0] is None or self._angles[1] is None:
            return self.initial_deg
        a = (float(self._angles[0]), float(self._angles[1]))
        if not self.trace or self.trace[-1][1:] != a:
            self.trace.append((t, *a))
        return a
