"""The bench session as the MAVLink trigger's :class:`~emass.bench.mavlink_target.FaultTarget`.

Maps the trigger's requests onto :class:`emass.bench.session.Session` (``start_scenario`` / ``neutral`` /
``clear_faults``; a motor failure stops a neutral return in progress first), its snapshot onto the session's
``scenario_state()`` and the device's state and latched faults, and puts every MAVLink frame into the
session's run log (``log_external`` channel :data:`MAVLINK_LOG_CHANNEL`, the raw frame as on the wire) with
the trigger's decisions as log events (``mavlink_rejected``, ``mavlink_ack``, ``mavlink_watcher``,
``mavlink_preempt``, ``mavlink_clear_faults``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from emass.bench.errors import (
    CommandRejected,
    DeviceFault,
    DeviceTimeout,
    EmassError,
    LinkLost,
    ScenarioBusy,
    SessionError,
)
from emass.bench.mavlink_target import (
    FaultTargetBusy,
    FaultTargetError,
    MavlinkRecord,
    TargetSnapshot,
    TriggerInfo,
)
from emass.protocol.messages import ErrorCode, ScenarioResult, ScenarioState

MAVLINK_LOG_CHANNEL = 1  # Session.log_external: channel 1 = MAVLink
_HEALTH_EVENTS = frozenset({"fault", "link_lost", "link_restored", "interlock_trip"})


def _trigger_dict(trigger: TriggerInfo) -> dict[str, Any]:
    return {"source": trigger.source, "sender_system": trigger.sender_system,
            "sender_component": trigger.sender_component, "autopilot_motor": trigger.autopilot_motor,
            "rx_monotonic_ns": trigger.rx_monotonic_ns, "detail": trigger.detail}


class SessionFaultTarget:
    """Adapter: trigger requests -> session runs; session status -> trigger snapshot; MAVLink -> run log."""

    def __init__(self, session: Any | None = None) -> None:
        self.session = session  # may be attached later (before MavlinkTrigger.start())
        self.run_ids: list[str] = []
        self._neutral_run: str | None = None  # the run id of our last neutral return

    def start_scenario(self, paper_motor: int, trigger: TriggerInfo) -> None:
        note = f"MAVLink {trigger.source}: autopilot motor {trigger.autopilot_motor} failed"

        def start() -> str:
            try:
                return self.session.start_scenario(paper_motor, trigger=_trigger_dict(trigger), note=note)
            except ScenarioBusy:
                if self._neutral_run is None or self.session.active_run_id != self._neutral_run:
                    raise
            # our neutral return is still running: the failure pre-empts it (coils off, then the scenario)
            self.session.log_event("mavlink_preempt", neutral_run=self._neutral_run, motor=paper_motor)
            self.session.stop_scenario()
            return self.session.start_scenario(paper_motor, trigger=_trigger_dict(trigger), note=note)

        self.run_ids.append(self._call(start))
        self._neutral_run = None

    def clear_faults(self, trigger: TriggerInfo) -> None:
        """CLEAR_FAULTS on the device (logged as the session's ``faults_cleared`` event)."""
        self.session.log_event("mavlink_clear_faults", source=trigger.source,
                               sender=f"{trigger.sender_system}/{trigger.sender_component}")

        def clear() -> str:
            self.session.clear_faults()
            return ""

        self._call(clear)

    def return_to_neutral(self, trigger: TriggerInfo) -> None:
        note = f"MAVLink {trigger.source}: failure cleared"

        def neutral() -> str:
            try:
                return self.session.neutral(trigger=_trigger_dict(trigger), note=note)
            except CommandRejected as exc:
                if exc.error != int(ErrorCode.BAD_STATE):
                    raise
                # the device still runs a scenario whose run the session has already closed (ended by a
                # host-side event): stop it on the device, then go to neutral once
                self.session.stop_scenario()
                return self.session.neutral(trigger=_trigger_dict(trigger), note=note)

        run_id = self._call(neutral)
        self.run_ids.append(run_id)
        self._neutral_run = run_id

    @staticmethod
    def _call(fn: Callable[[], str]) -> str:
        try:
            return fn()
        except (ScenarioBusy, LinkLost) as exc:
            raise FaultTargetBusy(str(exc)) from exc
        except DeviceFault as exc:
            raise FaultTargetError(f"device fault: {exc}") from exc
        except (CommandRejected, DeviceTimeout, SessionError) as exc:
            raise FaultTargetError(str(exc)) from exc
        except EmassError as exc:
            raise FaultTargetError(str(exc)) from exc

    def snapshot(self) -> TargetSnapshot:
        snap = self.session.scenario_state()
        state = ScenarioState[snap.state] if snap.state in ScenarioState.__members__ else ScenarioState.IDLE
        result = (ScenarioResult[snap.result] if snap.result in ScenarioResult.__members__
                  else ScenarioResult.NONE)
        angles = snap.angles_deg or (float("nan"), float("nan"))
        cog = snap.cog_m or (float("nan"), float("nan"))
        device = self.session.device_state
        return TargetSnapshot(connected=snap.link == "up", scenario=int(snap.scenario or 0), state=int(state),
                              result=int(result), angle1_deg=float(angles[0]), angle2_deg=float(angles[1]),
                              cog_x_m=float(cog[0]), cog_y_m=float(cog[1]),
                              device_state=-1 if device is None else int(device),
                              faults=int(self.session.device_faults or 0))

    def add_transition_listener(self, callback: Callable[[TargetSnapshot], None]) -> None:
        # the session calls status callbacks on its I/O thread: the trigger's callback only queues
        self.session.add_status_callback(lambda _snap: callback(self.snapshot()))
        # a fault or a link change is not a status change: it must reach the ground station too
        self.session.add_event_callback(
            lambda name, _fields: callback(self.snapshot()) if name in _HEALTH_EVENTS else None)

    def log_mavlink(self, record: MavlinkRecord) -> None:
        if record.raw:
            direction = "tx" if record.direction == "tx" else "rx"
            self.session.log_external(MAVLINK_LOG_CHANNEL, direction, record.raw)
        if record.direction == "rejected":
            self.session.log_event("mavlink_rejected", msg_type=record.msg_type, src_system=record.src_system,
                                   src_component=record.src_component, reason=record.note)
        elif record.msg_type == "COMMAND_ACK":
            self.session.log_event("mavlink_ack", decision=record.note)
        elif record.msg_type == "WATCHER_TRIP":
            self.session.log_event("mavlink_watcher", decision=record.note)
