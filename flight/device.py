"""The magnets' angles from a coil driver (``--port``: sim://, emu://, the rig) instead of the physics model.

A bench :class:`~emass.bench.session.Session` on the port; at the switch time the failed motor's scenario
(Table 2) starts, and every ``sync_s`` of flight time the session's clock is let run as long
(``Session.wait``) and the device's latest MAGNET_STATE angles become the flight model's CoG. On a virtual
clock (``sim://?clock=virtual``) the two run in lockstep; on a wall clock (a rig) the flight model must keep
up with real time, which RotorPy on this machine does not (about 1 s of CPU per simulated second), so the
magnets then move as fast as they really do while the flight lags: use it for the mechanism's timing, not for
a real-time test. Not yet: the failure announced over MAVLink (``emass mavlink``) instead of by this call.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

MOTOR_NUMBER = {"I": 1, "II": 2, "III": 3, "IV": 4}


@dataclass
class DeviceMagnets:
    """``at(t)`` as :class:`emass.flight.model.MagnetSchedule`, with the angles read from the device."""

    port: str
    motor: str
    start_s: float
    data_dir: str | Path | None = None
    sync_s: float = 0.01
    initial_deg: tuple[float, float] = (90.0, 270.0)
    run_id: str | None = None
    _session: Any = None
    _t_s: float = 0.0
    _angles: tuple[float, float] | None = None
    trace: list[tuple[float, float, float]] = field(default_factory=list)

    def open(self) -> DeviceMagnets:
        from emass.bench.session import Session, SessionConfig

        cfg = SessionConfig(port=self.port, data_dir=self.data_dir, install_signal_handlers=False,
                            save_rrd=False, operator_note=f"emass flight: motor {self.motor} fails")
        self._session = Session(cfg).open()
        st = self._session.scenario_state()
        if st.angles_deg is not None:
            self._angles = tuple(float(a) for a in st.angles_deg)  # type: ignore[assignment]
        return self

    def close(self) -> None:
        if self._session is not None:
            self._session.close()
            self._session = None

    def __enter__(self) -> DeviceMagnets:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def at(self, t: float) -> tuple[float, float]:
        """The device's angles at flight time ``t`` (the session's clock is run up to it first)."""
        s = self._session
        if s is None:
            raise RuntimeError("DeviceMagnets.at before open()")
        if self.run_id is None and t >= self.start_s:
            self.run_id = s.start_scenario(MOTOR_NUMBER[self.motor], note="emass flight sim")
        if t - self._t_s >= self.sync_s:
            s.wait(t - self._t_s)
            self._t_s = t
            st = s.scenario_state()
            if st.angles_deg is not None:
                self._angles = (float(st.angles_deg[0]), float(st.angles_deg[1]))
                self.trace.append((t, *self._angles))
        return self._angles or self.initial_deg
