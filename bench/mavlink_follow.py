"""``--follow-autopilot``: pair the INJECT_FAILURE commands for our autopilot with its ACCEPTED ACKs.

On a vehicle the ground station addresses MAV_CMD_INJECT_FAILURE to the autopilot (or to every component of
the vehicle); the autopilot turns the motor off and ACKs. The bridge reacts once it has both: the command
(which motor) and the autopilot's ACCEPTED (the motor is off). Facts of PX4 (checked against PX4 SITL):

* PX4 forwards a command addressed to the whole vehicle (target 1/0 or 0/0) to its other links; one
  addressed to it alone (1/1) it keeps: the bridge never sees that one, only the ACK;
* its failure injector ACKs with target 0/0 (nobody in particular), on every link;
* on the forwarding link the ACK can go out before the forwarded command (both leave in the same pass of
  PX4's MAVLink loop), so an ACK may arrive first: it waits :data:`ACK_FIRST_WINDOW_NS` for its command.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

MAV_CMD_INJECT_FAILURE = 420
MAV_RESULT_ACCEPTED = 0
ACK_FIRST_WINDOW_NS = 100_000_000  # an ACK waits this long for the command it acknowledges (PX4: ms)
# a command waits this long for its ACK. The autopilot ACKs in milliseconds, and a refusal (DENIED) goes
# to the sender's link only, so a command still unacknowledged after this was refused: it must not pair
# with the ACK of a later command
PENDING_MAX_AGE_NS = 2_000_000_000

Params4 = tuple[float, float, float, float]
Address = tuple[int, int]


@dataclass(frozen=True, slots=True)
class Followed:
    """A command our autopilot accepted: who sent it, what it said, when the command and the ACK came."""

    sender: Address
    kind: str  # "COMMAND_LONG" or "COMMAND_INT"
    params: Params4
    command_rx_ns: int
    ack_rx_ns: int


class AutopilotFollower:
    """The commands awaiting their ACK (per sender) and the ACKs awaiting their command."""

    def __init__(self, system_id: int, autopilot_component: int) -> None:
        self.system_id = system_id
        self.autopilot_component = autopilot_component
        self._pending: dict[Address, tuple[str, Params4, int]] = {}
        self._early_acks: deque[tuple[Address, int]] = deque(maxlen=16)  # (ACK target, rx_ns)
        self.unmatched_acks = 0

    def for_the_autopilot(self, command: int, target: Address) -> bool:
        return command == MAV_CMD_INJECT_FAILURE and target in (
            (self.system_id, self.autopilot_component), (self.system_id, 0), (0, 0))

    def is_autopilot(self, src: Address) -> bool:
        return src == (self.system_id, self.autopilot_component)

    def command(self, sender: Address, kind: str, params: Params4, rx_ns: int) -> Followed | None:
        """A command for the autopilot; returns it as followed at once if its ACK came first."""
        self._expire(rx_ns)
        for i, (target, ack_ns) in enumerate(self._early_acks):
            if target in (sender, (0, 0)) and rx_ns - ack_ns <= ACK_FIRST_WINDOW_NS:
                del self._early_acks[i]
                return Followed(sender, kind, params, rx_ns, ack_ns)
        self._pending[sender] = (kind, params, rx_ns)
        return None

    def ack(self, target: Address, rx_ns: int) -> Followed | None:
        """An ACCEPTED INJECT_FAILURE ACK of our autopilot; the command it acknowledges if we have it."""
        self._expire(rx_ns)
        sender = target
        if sender == (0, 0) and self._pending:
            # PX4's failure injector ACKs to nobody in particular: the latest command
            sender = max(self._pending, key=lambda s: self._pending[s][2])
        pending = self._pending.pop(sender, None)
        if pending is None:
            self._early_acks.append((target, rx_ns))
            return None
        kind, params, cmd_ns = pending
        return Followed(sender, kind, params, cmd_ns, rx_ns)

    def _expire(self, now_ns: int) -> None:
        for sender in [s for s, p in self._pending.items() if now_ns - p[2] > PENDING_MAX_AGE_NS]:
            del self._pending[sender]
        while self._early_acks and now_ns - self._early_acks[0][1] > ACK_FIRST_WINDOW_NS:
            self._early_acks.popleft()
            self.unmatched_acks += 1  # an ACK of a command we never saw: motor unknown
