"""Device-to-host clock mapping: unwrap the device's u32 microsecond clock, estimate offset and drift.

SPEC §5: ``device_time_us`` wraps every 2^32 µs; differences are taken modulo 2^32 as signed 32-bit and
accumulated into a 64-bit running time. The host then fits ``host_s = offset_s + (1 + drift) * device_s`` to
(device time carried by a frame, host time of its arrival) pairs. Arrival is always *after* sending, by the
link delay plus scheduling noise, so the least-squares line is shifted down to the lower envelope of the
points (the minimum-delay pairs, as NTP's clock filter does): ``offset_s`` then maps device time to the host
time the frame was sent, up to the smallest link delay seen.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

MIN_SPAN_FOR_DRIFT_S = 10.0
MAX_DRIFT_PPM = 10_000.0
_WRAP = 1 << 32
_HALF = 1 << 31


class DeviceTimeUnwrapper:
    """Turns successive u32 device times into a monotonic 64-bit microsecond count (SPEC §5)."""

    def __init__(self) -> None:
        self._last_raw: int | None = None
        self._total = 0

    def unwrap(self, raw_us: int) -> int:
        raw_us &= 0xFFFFFFFF
        if self._last_raw is None:
            self._last_raw = raw_us
            self._total = raw_us
            return self._total
        diff = (raw_us - self._last_raw) & 0xFFFFFFFF
        if diff >= _HALF:
            diff -= _WRAP  # (int32_t)(a - b): a frame slightly older than the last one
        self._last_raw = raw_us
        self._total += diff
        return self._total

    def reset(self) -> None:
        """Forget the history (the device was reset / reconnected: its clock restarted)."""
        self._last_raw = None
        self._total = 0

    @property
    def last_us(self) -> int | None:
        return None if self._last_raw is None else self._total


@dataclass(slots=True)
class ClockMapping:
    """``host_s = offset_s + (1 + drift_ppm * 1e-6) * device_s`` (device_s from the unwrapped counter)."""

    offset_s: float
    drift_ppm: float
    samples: int
    residual_std_s: float
    min_delay_shift_s: float  # how far the fit was moved down to the lower envelope

    def host_s(self, device_us: int) -> float:
        return self.offset_s + (1.0 + self.drift_ppm * 1e-6) * device_us * 1e-6

    def device_us(self, host_s: float) -> int:
        return int(round((host_s - self.offset_s) / (1.0 + self.drift_ppm * 1e-6) * 1e6))

    def as_dict(self) -> dict[str, float | int]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


class ClockEstimator:
    """Online least-squares fit of host arrival time against device time (numerically stable, O(1) each).

    Uses Welford-style running means and co-moments, so hours of microsecond data keep full precision. The
    lower-envelope shift is tracked against the current fit over a bounded set of the lowest residuals.
    """

    def __init__(self) -> None:
        self.n = 0
        self._mx = 0.0
        self._my = 0.0
        self._cxx = 0.0
        self._cxy = 0.0
        self._cyy = 0.0
        self._x0: float | None = None  # origin of x to keep magnitudes small
        self._y0 = 0.0
        self._lowest: list[tuple[float, float]] = []  # (x, y) of candidates for the lower envelope
        self._x_min = math.inf
        self._x_max = -math.inf

    def add(self, device_us: int, host_s: float) -> None:
        if self._x0 is None:
            self._x0 = device_us * 1e-6
            self._y0 = host_s
        x = device_us * 1e-6 - self._x0
        y = host_s - self._y0
        self._x_min = min(self._x_min, x)
        self._x_max = max(self._x_max, x)
        self.n += 1
        dx = x - self._mx
        self._mx += dx / self.n
        dy = y - self._my
        self._my += dy / self.n
        self._cxx += dx * (x - self._mx)
        self._cxy += dx * (y - self._my)
        self._cyy += dy * (y - self._my)
        # keep the points with the smallest delay relative to the 1:1 line; 64 are plenty for the envelope
        self._lowest.append((x, y))
        if len(self._lowest) > 128:
            self._lowest.sort(key=lambda p: p[1] - p[0])
            del self._lowest[64:]

    def mapping(self) -> ClockMapping | None:
        """The current estimate, or None before the first sample.

        The drift is only fitted once the samples span :data:`MIN_SPAN_FOR_DRIFT_S` of device time (before
        that the noise of the arrival times would dominate it) and is bounded to ±:data:`MAX_DRIFT_PPM`
        (a ceramic resonator is within 0.5%): until then the mapping is an offset only.
        """
        if self.n < 1 or self._x0 is None:
            return None
        span = self._x_max - self._x_min
        if self.n >= 3 and span >= MIN_SPAN_FOR_DRIFT_S and self._cxx > 0.0:
            slope = self._cxy / self._cxx
            slope = min(1.0 + MAX_DRIFT_PPM * 1e-6, max(1.0 - MAX_DRIFT_PPM * 1e-6, slope))
        else:
            slope = 1.0
        intercept = self._my - slope * self._mx
        ss_res = self._cyy - 2 * slope * self._cxy + slope * slope * self._cxx
        resid_var = max(0.0, ss_res / max(1, self.n - 2))
        shift = min((y - (intercept + slope * x)) for x, y in self._lowest) if self._lowest else 0.0
        # offset in absolute terms: host = y0 + intercept + shift + slope * (device_s - x0)
        offset = self._y0 + intercept + shift - slope * self._x0
        return ClockMapping(offset, (slope - 1.0) * 1e6, self.n, math.sqrt(resid_var), shift)

    def reset(self) -> None:
        self.__init__()
