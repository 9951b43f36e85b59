"""CANopen-like heartbeats (NMT error control): what every node sends, and how a listener notices one that stops.

Producer (:class:`HeartbeatProducer`, one per node: sensor, controller, actuator and the monitor, i.e. the
recorder)
    Heartbeat j (the DBC's ``count``) is due at t = j * period, period = the DBC's ``GenMsgCycleTime`` of the
    heartbeat messages (1 s), in *experiment time* (``--speed S`` sends S heartbeats per wall second, so the
    supervision scales with the loop it supervises). A node sends it at the first moment it is free after that
    instant: after the sample work it was doing (the sensor after its Measurement frame, the controller after its
    Control frame, the actuator when no actuation is imminent), so a heartbeat never delays a loop frame; it is
    therefore up to one sampling period late. The first heartbeat of a node is ``BootUp`` (index 0 at the start
    of the run; after a restart the slot after the present one, so that the index keeps increasing and an
    observer's freshness check accepts it), then ``Operational``; a node that stops cleanly sends ``Stopped`` as
    its last (the next index). Slots a node could not serve (it was busy for longer than a period) are skipped,
    not sent late in a burst: the jump in j shows them.

Consumer (:class:`HeartbeatConsumer`, the launcher's and ``canloop replay``'s supervision)
    For each expected node: the instant and state of its last heartbeat. A node is *lost* when no heartbeat of it
    came for ``timeout_s`` (:func:`consumer_timeout_s`: :data:`CONSUMER_PERIODS` periods, the producer being up to
    a sampling period late on each side, and at least :data:`CONSUMER_MIN_WALL_S` of wall time, so that a loaded
    host raises no false alarm) since the last one, or since supervision began
    for a node never heard. Each silence is reported once; a heartbeat after it is a recovery (a ``BootUp`` one:
    the node was restarted). A node whose last heartbeat was ``Stopped`` left on purpose and is no longer
    supervised; :meth:`HeartbeatConsumer.expect_boot` pauses a node's supervision until its next ``BootUp`` (a
    restart in progress). Times are whatever the caller uses (experiment seconds in canloop); nothing here reads
    a clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from canloop.busconf.messages import Heartbeat

#: heartbeat periods of silence after which a node is lost (CANopen's consumer heartbeat time, above the producer's)
CONSUMER_PERIODS = 3.0
#: ... and at least this much wall time: a process without real-time priority on a loaded host is at times not
#: scheduled for a tenth of a second or more, which at ``--speed 20`` is 3 periods of experiment time already
CONSUMER_MIN_WALL_S = 0.5


def consumer_timeout_s(period_s: float, speed: float = 1.0) -> float:
    """The silence (experiment seconds) after which a node is lost at ``speed``: :data:`CONSUMER_PERIODS`
    periods, and at least :data:`CONSUMER_MIN_WALL_S` of wall time (3 s at speed 1 to 10, 10 s at speed 20)."""
    return max(CONSUMER_PERIODS * period_s, CONSUMER_MIN_WALL_S * speed)

BOOT_UP = "BootUp"
OPERATIONAL = "Operational"
STOPPED = "Stopped"


class HeartbeatProducer:
    """The heartbeat schedule of one node (rules in the module docstring). No I/O: the driver sends what it returns."""

    def __init__(self, node: str, period_s: float, *, resumed: bool = False) -> None:
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"heartbeat period {period_s!r}: must be a finite number of seconds > 0")
        self.node = node
        self.period_s = float(period_s)
        self.resumed = resumed
        self.last_index: int | None = None
        self.sent = 0

    def next_due_s(self) -> float | None:
        """When the next heartbeat is due (None: the first one, due at once)."""
        return None if self.last_index is None else (self.last_index + 1) * self.period_s

    def due(self, t_s: float, rejected: int = 0) -> Heartbeat | None:
        """The heartbeat to send at ``t_s``, or None when none is due."""
        slot = math.floor(t_s / self.period_s + 1e-9)
        if self.last_index is None:
            index = max(0, slot + 1) if self.resumed else max(0, slot)
            return self._emit(BOOT_UP, index, rejected)
        if slot <= self.last_index:
            return None
        return self._emit(OPERATIONAL, slot, rejected)

    def stopped(self, t_s: float, rejected: int = 0) -> Heartbeat:
        """The last heartbeat of a node that stops cleanly."""
        slot = math.floor(t_s / self.period_s + 1e-9)
        index = max(slot, 0 if self.last_index is None else self.last_index + 1)
        return self._emit(STOPPED, index, rejected)

    def _emit(self, state: str, index: int, rejected: int) -> Heartbeat:
        self.last_index = index
        self.sent += 1
        return Heartbeat(self.node, state, index, int(rejected))


@dataclass(frozen=True)
class HeartbeatChange:
    """What the consumer noticed: ``kind`` is ``lost`` or ``recovered``.

    ``lost``: no heartbeat of ``node`` since ``last_s`` (None: never heard since supervision began at
    ``since_s``), noticed at ``t_s``, its last state ``last_state``. ``recovered``: a heartbeat (``state``) came
    again at ``t_s`` after a loss that began at ``last_s``.
    """

    kind: str
    node: str
    t_s: float
    last_s: float | None
    last_state: str | None
    since_s: float
    state: str | None = None

    def describe(self, timeout_s: float) -> str:
        """One clause for a message about the node (the caller names it)."""
        if self.kind == "lost":
            if self.last_s is None:
                return (f"no heartbeat within {timeout_s:g} s of t = {self.since_s:.2f} s "
                        f"(noticed at t = {self.t_s:.2f} s)")
            return (f"heartbeat lost: none for {self.t_s - self.last_s:.2f} s after t = "
                    f"{self.last_s:.2f} s (last state {self.last_state})")
        return f"heartbeat back at t = {self.t_s:.2f} s ({self.state}) after a loss since t = " \
               f"{self.last_s if self.last_s is not None else self.since_s:.2f} s"


class _Supervised:
    __slots__ = ("last_s", "last_state", "since_s", "lost", "paused", "heard")

    def __init__(self, since_s: float) -> None:
        self.last_s: float | None = None
        self.last_state: str | None = None
        self.since_s = since_s
        self.lost = False
        self.paused = False
        self.heard = 0


class HeartbeatConsumer:
    """Supervises the heartbeats of ``nodes`` from ``start_s`` on (rules in the module docstring)."""

    def __init__(self, nodes: tuple[str, ...] | list[str], period_s: float, *, start_s: float = 0.0,
                 timeout_s: float | None = None) -> None:
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"heartbeat period {period_s!r}: must be a finite number of seconds > 0")
        self.period_s = float(period_s)
        self.timeout_s = CONSUMER_PERIODS * self.period_s if timeout_s is None else float(timeout_s)
        self.nodes = {node: _Supervised(start_s) for node in nodes}

    def heard(self, heartbeat: Heartbeat, t_s: float) -> HeartbeatChange | None:
        """A valid heartbeat at ``t_s``; returns the recovery it means, if any. Unknown nodes are ignored."""
        state = self.nodes.get(heartbeat.node)
        if state is None:
            return None
        change = None
        if state.lost:
            change = HeartbeatChange("recovered", heartbeat.node, t_s, state.last_s, state.last_state, state.since_s,
                                     heartbeat.state)
        if state.paused and heartbeat.state != BOOT_UP:
            return None  # a restart in progress: the old instance's frames still in flight are not the new one
        state.paused = False
        state.lost = False
        state.last_s = t_s
        state.last_state = heartbeat.state
        state.heard += 1
        return change

    def expect_boot(self, node: str, t_s: float) -> None:
        """Pause ``node``'s supervision until its next BootUp heartbeat (it is being restarted)."""
        state = self.nodes.get(node)
        if state is not None:
            state.paused = True
            state.lost = False
            state.since_s = t_s

    def check(self, t_s: float) -> list[HeartbeatChange]:
        """The nodes whose silence exceeds the timeout at ``t_s`` (each silence reported once)."""
        lost = []
        for node, state in self.nodes.items():
            if state.lost or state.paused or state.last_state == STOPPED:
                continue
            reference = state.since_s if state.last_s is None else state.last_s
            if t_s - reference > self.timeout_s:
                state.lost = True
                lost.append(HeartbeatChange("lost", node, t_s, state.last_s, state.last_state, state.since_s))
        return lost

    def status(self) -> dict[str, dict]:
        """Per node: heartbeats heard, the last one's instant and state, whether it is lost now."""
        return {node: {"heard": s.heard, "last_s": s.last_s, "last_state": s.last_state, "lost": s.lost}
                for node, s in self.nodes.items()}
