"""MAV_CMD_INJECT_FAILURE as the trigger reads it: the motor numbering and the decoded request.

Facts (shared/notes/mavlink.md): param1 FAILURE_UNIT (SYSTEM_MOTOR 101), param2 FAILURE_TYPE (OK 0, OFF 1,
...), param3 the 1-based instance, 0 = all; when param3 is NaN, param4 is an instance bitmask (bit 0 =
motor 1).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from emass.bench.mavlink_target import (
    MAV_RESULT_DENIED,
    MAV_RESULT_UNSUPPORTED,
    PAPER_MOTOR_NAMES,
)
from emass.protocol.errors import ConfigError, EmassError

MAV_CMD_INJECT_FAILURE = 420
FAILURE_UNIT_SYSTEM_MOTOR = 101
FAILURE_TYPE_OK = 0
FAILURE_TYPE_OFF = 1
FAILURE_TYPE_NAMES = {0: "OK", 1: "OFF", 2: "STUCK", 3: "GARBAGE", 4: "WRONG", 5: "SLOW", 6: "DELAYED",
                      7: "INTERMITTENT"}
_ROMAN = {"I": 1, "II": 2, "III": 3, "IV": 4}


# ---------------------------------------------------------------- motor numbering


@dataclass(frozen=True, slots=True)
class MotorMap:
    """Autopilot motor number (1-based output order) -> paper motor I..IV (1..4) of Fig. 8 / Table 2.

    Default (:data:`QUAD_X_MOTOR_MAP`, the same for PX4 and ArduPilot): both autopilots number a quad-X as
    1 front-right, 2 rear-left, 3 front-left, 4 rear-right (PX4 airframe 4001 rotor geometry; ArduPilot
    ``AP_MotorsMatrix`` quad X: MOT_1 at 45 deg, MOT_2 at -135, MOT_3 at -45, MOT_4 at 135). The paper's
    motors I..IV sit at 0, 90, 180, 270 deg of the ring, measured from its y axis (0 deg) towards its x axis
    (90 deg), i.e. clockwise seen from above with x to the right (ARCHITECTURE.md). Mounting the ring with its
    0 deg over motor 1 gives 90 deg over motor 4, 180 deg over motor 2, 270 deg over motor 3:
    1 -> I, 2 -> III, 3 -> IV, 4 -> II. What must hold for the scenarios to help is that opposite motors map
    to opposite paper motors (Table 2 gathers the magnets around the motor opposite the failed one): quad-X
    1/2 and 3/4 are diagonal pairs, and I/III, II/IV are opposite, so the default keeps it. A ring mounted
    mirrored (0 deg over motor 1, 90 deg over motor 3) needs ``1=I,2=III,3=II,4=IV``; other mountings are
    other rotations of the same cycle.
    """

    autopilot_to_paper: tuple[tuple[int, int], ...]

    def __post_init__(self) -> None:
        seen_paper: set[int] = set()
        seen_autopilot: set[int] = set()
        for autopilot, paper in self.autopilot_to_paper:
            if not 1 <= autopilot <= 16:
                raise ConfigError(f"motor map: autopilot motor {autopilot} outside 1..16")
            if paper not in PAPER_MOTOR_NAMES:
                raise ConfigError(f"motor map: paper motor {paper} outside I..IV (1..4)")
            if autopilot in seen_autopilot or paper in seen_paper:
                raise ConfigError(f"motor map {self.describe()}: each motor may appear once on each side")
            seen_autopilot.add(autopilot)
            seen_paper.add(paper)

    def paper_motor(self, autopilot_motor: int) -> int | None:
        """The paper motor (1..4) for an autopilot motor, or None if it has no E-MASS scenario."""
        for autopilot, paper in self.autopilot_to_paper:
            if autopilot == autopilot_motor:
                return paper
        return None

    def autopilot_motor(self, paper_motor: int) -> int | None:
        for autopilot, paper in self.autopilot_to_paper:
            if paper == paper_motor:
                return autopilot
        return None

    def describe(self) -> str:
        return ",".join(f"{a}={PAPER_MOTOR_NAMES.get(p, p)}" for a, p in self.autopilot_to_paper)

    @classmethod
    def parse(cls, text: str) -> MotorMap:
        """A preset name (see MOTOR_MAP_PRESETS) or pairs like ``1=I,2=III,3=IV,4=II``."""
        preset = MOTOR_MAP_PRESETS.get(text.strip().lower())
        if preset is not None:
            return preset
        pairs: list[tuple[int, int]] = []
        for item in text.split(","):
            m = re.fullmatch(r"\s*(\d+)\s*=\s*(I{1,3}|IV|[1-4])\s*", item, flags=re.IGNORECASE)
            if not m:
                raise ConfigError(f"motor map item {item.strip()!r}: expected AUTOPILOT_MOTOR=PAPER_MOTOR "
                                  f"like 1=I (paper motors I..IV or 1..4), or a preset: "
                                  f"{', '.join(sorted(MOTOR_MAP_PRESETS))}")
            paper_text = m.group(2).upper()
            pairs.append((int(m.group(1)), _ROMAN.get(paper_text) or int(paper_text)))
        return cls(tuple(pairs))


QUAD_X_MOTOR_MAP = MotorMap(((1, 1), (2, 3), (3, 4), (4, 2)))
MOTOR_MAP_PRESETS: dict[str, MotorMap] = {
    "quad-x": QUAD_X_MOTOR_MAP,
    "px4-quad-x": QUAD_X_MOTOR_MAP,
    "ardupilot-quad-x": QUAD_X_MOTOR_MAP,
    "identity": MotorMap(((1, 1), (2, 2), (3, 3), (4, 4))),
}


# ---------------------------------------------------------------- failure requests


@dataclass(frozen=True, slots=True)
class FailureRequest:
    """A decoded MAV_CMD_INJECT_FAILURE."""

    unit: int
    failure_type: int
    motors: frozenset[int]  # autopilot motor numbers (1-based); empty with all_motors=True for instance 0
    all_motors: bool

    def describe(self) -> str:
        which = "all motors" if self.all_motors else "motor " + ",".join(str(m) for m in sorted(self.motors))
        return f"{FAILURE_TYPE_NAMES.get(self.failure_type, self.failure_type)} {which}"


class InvalidFailureRequest(EmassError, ValueError):
    """MAV_CMD_INJECT_FAILURE parameters that cannot be honoured; ``result`` is the MAV_RESULT to send."""

    def __init__(self, message: str, result: int) -> None:
        super().__init__(message)
        self.result = result


def _as_int(value: float, what: str) -> int:
    if not math.isfinite(value) or value != round(value) or value < 0:
        raise InvalidFailureRequest(f"{what} must be a non-negative integer, got {value!r}",
                                    MAV_RESULT_DENIED)
    return int(value)


def parse_inject_failure(param1: float, param2: float, param3: float, param4: float,
                         max_motor: int = 16) -> FailureRequest:
    """Decode params 1-4 of MAV_CMD_INJECT_FAILURE (unit, type, instance; param4 bitmask if param3 NaN)."""
    unit = _as_int(param1, "param1 (failure unit)")
    failure_type = _as_int(param2, "param2 (failure type)")
    if unit != FAILURE_UNIT_SYSTEM_MOTOR:
        raise InvalidFailureRequest(f"failure unit {unit} is not FAILURE_UNIT_SYSTEM_MOTOR (101)",
                                    MAV_RESULT_UNSUPPORTED)
    if failure_type not in (FAILURE_TYPE_OK, FAILURE_TYPE_OFF):
        raise InvalidFailureRequest(f"failure type {FAILURE_TYPE_NAMES.get(failure_type, failure_type)} of a "
                                    "motor has no E-MASS reaction (only OFF and OK)", MAV_RESULT_UNSUPPORTED)
    if math.isnan(param3):
        mask = _as_int(param4, "param4 (instance bitmask)")
        if mask == 0:
            raise InvalidFailureRequest("instance bitmask (param4) is 0: no motor selected",
                                        MAV_RESULT_DENIED)
        if mask >= 1 << max_motor:
            raise InvalidFailureRequest(f"instance bitmask 0x{mask:x} names motors above {max_motor}",
                                        MAV_RESULT_DENIED)
        motors = frozenset(bit + 1 for bit in range(max_motor) if mask >> bit & 1)
        return FailureRequest(unit, failure_type, motors, all_motors=False)
    instance = _as_int(param3, "param3 (instance)")
    if instance == 0:
        return FailureRequest(unit, failure_type, frozenset(), all_motors=True)
    if instance > max_motor:
        raise InvalidFailureRequest(f"instance {instance} above motor {max_motor}", MAV_RESULT_DENIED)
    return FailureRequest(unit, failure_type, frozenset({instance}), all_motors=False)
