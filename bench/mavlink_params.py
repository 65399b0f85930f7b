"""The bridge's own parameters, as a ground station lists and sets them (PARAM_REQUEST_LIST / PARAM_SET).

``SYS_FAILURE_EN`` gates INJECT_FAILURE (PX4's name: MAVSDK reads exactly this one). The ``EMASS_*``
parameters are the watchers' options (:class:`~emass.bench.mavlink_watchers.WatcherConfig`): which watchers
run (``EMASS_WATCH``, a bitmask over :data:`~emass.bench.mavlink_watchers.WATCHER_NAMES`) and their
thresholds. A value the configuration rejects is not applied: the reply carries the value in force and a
STATUSTEXT says why, as PX4 and ArduPilot do.

Integer parameters travel bytewise (PX4, MAVSDK) or cast to float (ArduPilot, MAVProxy); replies use the
encoding the setter used.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass, replace

from emass.bench.mavlink_watchers import WATCHER_NAMES, WatcherConfig
from emass.protocol.errors import ConfigError

MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9
PARAM_ID_MAX = 16  # PARAM_VALUE.param_id is char[16]
PARAM_FAILURE_ENABLE = "SYS_FAILURE_EN"
PARAM_WATCH = "EMASS_WATCH"

# parameter name -> WatcherConfig field (REAL32)
WATCHER_PARAMS = {
    "EMASS_RPM_FRAC": "rpm_collapse_fraction",
    "EMASS_RPM_MIN": "rpm_min_spinning",
    "EMASS_RPM_HOLD": "rpm_hold_s",
    "EMASS_OUT_MIN": "output_min",
    "EMASS_OUT_MAX": "output_max",
    "EMASS_OUT_SAT": "output_saturation",
    "EMASS_OUT_OTHERS": "output_others_max",
    "EMASS_OUT_HOLD": "output_hold_s",
    "EMASS_REARM_S": "rearm_s",
}
for _name in (PARAM_FAILURE_ENABLE, PARAM_WATCH, *WATCHER_PARAMS):
    assert len(_name) <= PARAM_ID_MAX, _name


def watch_mask(enabled: frozenset[str]) -> int:
    return sum(1 << i for i, name in enumerate(WATCHER_NAMES) if name in enabled)


def watch_names(mask: int) -> frozenset[str]:
    if mask < 0 or mask >> len(WATCHER_NAMES):
        raise ConfigError(f"{PARAM_WATCH}={mask}: bits above {len(WATCHER_NAMES) - 1} name no watcher "
                          f"({', '.join(f'{1 << i}={n}' for i, n in enumerate(WATCHER_NAMES))})")
    return frozenset(name for i, name in enumerate(WATCHER_NAMES) if mask >> i & 1)


@dataclass(slots=True)
class Param:
    """One parameter: its value in force, its MAV_PARAM_TYPE, and how a new value is checked and applied."""

    name: str
    value: float
    ptype: int
    # the value to apply -> the value applied; raises ConfigError if it cannot be
    apply: Callable[[float], float]


class ParamTable:
    """The parameters in a fixed order (their PARAM_VALUE index)."""

    def __init__(self, params: list[Param]) -> None:
        self._params = {p.name: p for p in params}
        self._names = [p.name for p in params]

    def __len__(self) -> int:
        return len(self._names)

    def __iter__(self):  # noqa: ANN204 - an iterator of Param
        return (self._params[n] for n in self._names)

    def __contains__(self, name: object) -> bool:
        return name in self._params

    def index(self, name: str) -> int:
        return self._names.index(name)

    def by_index(self, index: int) -> Param | None:
        return self._params[self._names[index]] if 0 <= index < len(self._names) else None

    def get(self, name: str) -> Param:
        return self._params[name]

    def set(self, name: str, raw: float, param_type: int) -> tuple[Param, bool, str | None]:
        """(parameter, setter used a cast, error or None); the value is applied only without error."""
        param = self._params[name]
        value, cast = decode_value(raw, param_type)
        try:
            param.value = float(param.apply(value))
        except ConfigError as exc:
            return param, cast, str(exc)
        return param, cast, None

    @staticmethod
    def wire(param: Param, cast: bool) -> float:
        """The float PARAM_VALUE carries: an INT32 bytewise unless the peer uses the cast convention."""
        if param.ptype == MAV_PARAM_TYPE_INT32 and not cast:
            return struct.unpack("<f", struct.pack("<i", int(param.value)))[0]
        return param.value


def decode_value(raw: float, param_type: int) -> tuple[float, bool]:
    """(value, peer_used_cast). An integer-valued float >= 1 can only be a cast value: bytewise the integers
    that small are denormals, and integers >= 0x3F800000 are far outside any of our parameters."""
    if param_type == MAV_PARAM_TYPE_REAL32:
        return float(raw), True
    if math.isfinite(raw) and raw == round(raw) and abs(raw) >= 1.0:
        return float(raw), True
    return float(struct.unpack("<i", struct.pack("<f", raw))[0]), False


def bridge_params(failure_enabled: bool, watchers: Callable[[], WatcherConfig],
                  set_watchers: Callable[[WatcherConfig], None]) -> ParamTable:
    """SYS_FAILURE_EN and the watcher parameters; ``set_watchers`` receives a validated new config."""

    def gate(value: float) -> float:
        return 1.0 if value != 0 else 0.0

    def watch(value: float) -> float:
        if value != round(value):
            raise ConfigError(f"{PARAM_WATCH} is a bitmask, got {value!r}")
        set_watchers(replace(watchers(), enabled=watch_names(int(value))))
        return float(watch_mask(watchers().enabled))

    def field_setter(field_name: str) -> Callable[[float], float]:
        def apply(value: float) -> float:
            if not math.isfinite(value):
                raise ConfigError(f"{field_name} must be finite, got {value!r}")
            set_watchers(replace(watchers(), **{field_name: value}))
            return float(getattr(watchers(), field_name))
        return apply

    cfg = watchers()
    params = [Param(PARAM_FAILURE_ENABLE, gate(float(failure_enabled)), MAV_PARAM_TYPE_INT32, gate),
              Param(PARAM_WATCH, float(watch_mask(cfg.enabled)), MAV_PARAM_TYPE_INT32, watch)]
    params += [Param(name, float(getattr(cfg, field_name)), MAV_PARAM_TYPE_REAL32, field_setter(field_name))
               for name, field_name in WATCHER_PARAMS.items()]
    return ParamTable(params)
