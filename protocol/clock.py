"""Clocks for protocol timing: the wall clock, and a virtual clock for lockstep simulation.

Host code takes its protocol timing (heartbeat period, ACK timeouts, watchdogs) from ``transport.clock``
rather than from :mod:`time`, so the same session code runs against a real board on the wall clock and
against the simulated coil driver in lockstep on a virtual clock (the approach of ArduPilot SITL's lockstep
scheduler): simulated time then advances only while the host waits, and a run's results do not depend on
how fast the machine is.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Protocol


class Clock(Protocol):
    """What protocol code needs of a clock."""

    def monotonic(self) -> float:
        """Seconds on a monotonic time line (origin arbitrary)."""
        ...

    def sleep(self, seconds: float) -> None:
        """Let ``seconds`` pass on this clock."""
        ...


class WallClock:
    """The real monotonic clock of the host."""

    def monotonic(self) -> float:
        return time.monotonic()

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)


WALL_CLOCK = WallClock()

AdvanceHook = Callable[[float, float], None]


class VirtualClock:
    """A clock whose time moves only when somebody waits on it.

    ``sleep(s)`` (and transports' ``read(timeout=s)`` that find no data) call :meth:`advance`, which runs the
    registered hooks with ``(t_from, t_to)`` before the time is updated; a simulator registers a hook that
    steps the plant and the device up to ``t_to``. A hook may call :meth:`stop_early` to end the advance at
    an earlier instant (for instance when the device has produced bytes the host should read now).
    """

    def __init__(self, start_s: float = 0.0) -> None:
        self._now = float(start_s)
        self._hooks: list[AdvanceHook] = []
        self._lock = threading.RLock()
        self._stop_at: float | None = None

    def monotonic(self) -> float:
        return self._now

    def add_hook(self, hook: AdvanceHook) -> None:
        """Call ``hook(t_from, t_to)`` on every advance."""
        with self._lock:
            self._hooks.append(hook)

    def remove_hook(self, hook: AdvanceHook) -> None:
        with self._lock:
            if hook in self._hooks:
                self._hooks.remove(hook)

    def stop_early(self, at_s: float) -> None:
        """From inside a hook: end the current advance at ``at_s`` instead of its target."""
        if self._stop_at is None or at_s < self._stop_at:
            self._stop_at = at_s

    def advance(self, seconds: float, allow_early_stop: bool = True) -> float:
        """Advance by up to ``seconds``; returns the time actually advanced (hooks may stop early)."""
        if seconds < 0:
            raise ValueError(f"cannot advance a clock by a negative time ({seconds} s)")
        with self._lock:
            t_from = self._now
            t_to = t_from + seconds
            self._stop_at = None
            for hook in list(self._hooks):
                hook(t_from, t_to)
            stop = self._stop_at if allow_early_stop else None
            end = t_to if stop is None else max(t_from, min(t_to, stop))
            self._stop_at = None
            self._now = end
            return end - t_from

    def sleep(self, seconds: float) -> None:
        """Advance the full ``seconds`` (in as many hook calls as early stops require)."""
        target = self._now + max(0.0, seconds)
        while self._now < target:
            if self.advance(target - self._now) == 0.0:
                # a hook keeps asking to stop "now": sleeping must still make progress
                self.advance(target - self._now, allow_early_stop=False)
