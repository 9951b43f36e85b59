"""The actuator node: applies u(k) at t_k + tau_k, tau_k from the injected delay sequence (section 4).

``on_control(t_arrival, c)`` schedules the actuation of a control frame and returns it; the runtime calls
``apply(actuation, t)`` when its instant comes and gets the value to write to the plant, or ``None``.

Rules, shared by both runtimes:

- due instant t_k + tau_k, measured from the sampling instant; a frame that arrives after it (plus the actuator's
  own computation time) is applied on arrival and counted as an ``overrun``;
- a frame for a sample not above the last scheduled one is rejected (``duplicate`` / ``out_of_order``), never
  applied;
- late frames (a delay of a period or more: u(k) due after t_(k+1)) are applied in sample order; when the
  actuation of a newer sample has already been written, the older one is superseded (``superseded``), so the
  plant never sees u(k) after u(k+1).
- sequence supervision: a frame whose k jumps past the next expected sample counts the samples in between as
  ``missing`` (their control frames never arrived; the plant held the last value through them).

Watchdog (optional, :class:`WatchdogSettings`; CANopen's heartbeat consumer and SYNC supervision are the model):
``periods`` consecutive valid control frames (frames ``on_control`` accepted) missed means the controller or the
bus is gone. Frames come about h apart, so the deadline is (last valid arrival, or t0 before the first) +
(periods + margin) h, ``margin`` (default half a period) absorbing arrival jitter the way a CANopen heartbeat
consumer time is set above the producer's period. At ``watchdog_deadline()`` the runtime calls
``on_watchdog(t)``: the actuator trips (``tripped`` is set, ``watchdog_trip`` counted once per outage) and
takes the configured safe action: ``hold`` keeps the last written value (nothing new is written), ``safe``
writes ``safe_value`` (returned to the runtime to apply at once), ``substitute`` writes the last substitution value
the controller sent (``Substitute(k, u, u_next)``, :meth:`on_substitute`: u, the input that holds the output at
the reference under its estimate), or holds like ``hold`` when none has come. With ``substitute`` a missed control
frame is bridged before any trip: when Control(k+1) has not come by u(k+1)'s due instant (and not before
(1 + margin) h after the last valid frame), the actuator writes u_next = u(k+1|k) of the Substitute that came with
Control(k) (:meth:`bridge_deadline`; ``bridged``), once; the trip follows at its own deadline. While tripped,
actuations of frames accepted
before the trip are dropped (``watchdog_dropped``): after a trip the plant sees only the safe action until a new
frame comes. The next valid frame recovers (``watchdog_recover``, ``tripped`` cleared) and is applied by the
rules above. A frame that arrives exactly at the deadline is in time.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from canloop.busconf.messages import WRITTEN_BITS, Actuated, Control, Substitute


#: what the watchdog writes when it trips (:class:`WatchdogSettings`)
WATCHDOG_ACTIONS = ("hold", "safe", "substitute")


@dataclass(frozen=True, slots=True)
class WatchdogSettings:
    """The actuator's supervision of the control stream (rules in the module docstring)."""

    periods: int = 3  # trip after this many consecutive control frames missed
    action: str = "hold"  # "hold": keep the last value; "safe": write safe_value; "substitute": the controller's
    safe_value: float = 0.0
    margin: float = 0.5  # periods of arrival jitter tolerated beyond ``periods``

    def __post_init__(self) -> None:
        if not (isinstance(self.periods, int) and self.periods >= 1):
            raise ValueError(f"watchdog periods {self.periods!r}: must be an integer >= 1")
        if self.action not in WATCHDOG_ACTIONS:
            raise ValueError(f"watchdog action {self.action!r}: must be one of {', '.join(WATCHDOG_ACTIONS)}")
        if not (math.isfinite(self.margin) and 0.0 <= self.margin < 1.0):
            raise ValueError(f"watchdog margin {self.margin!r}: must be in [0, 1) periods")
        if not math.isfinite(self.safe_value):
            raise ValueError(f"watchdog safe value {self.safe_value!r}: must be finite")


@dataclass(frozen=True, slots=True)
class Actuation:
    k: int
    u: float
    t_due: float  # t_k + tau_k
    t_apply: float  # max(t_due, arrival + computation)
    overrun: bool


class Actuator:
    def __init__(self, delays_s: Sequence[float], h: float, t0: float = 0.0, computation_s: float = 0.0,
                 watchdog: WatchdogSettings | None = None, report: Callable[[float], float] | None = None):
        self.delays_s = delays_s
        self.h = h
        self.t0 = t0
        self.computation_s = computation_s
        self.last_scheduled_k: int | None = None
        self.last_applied_k: int | None = None
        self.u = 0.0
        self.events: Counter[str] = Counter()
        self.watchdog = watchdog
        self.tripped = False
        self.last_valid_arrival = t0  # the watchdog is armed from t0: the first frame must come in time too
        self._report = report  # None: the paper's actuator, silent; else the quantiser of the reported delay
        self._written: deque[int] = deque(maxlen=WRITTEN_BITS + 1)  # the last samples written (for ``report``)
        self.substitute: Substitute | None = None  # the newest substitution value received (``substitute`` action)
        self._bridged: int | None = None  # the sample whose missed control frame u(k|k-1) stood in for

    def tau(self, k: int) -> float:
        """Injected delay of sample k (the sequence is repeated if the run outlasts it)."""
        return float(self.delays_s[k % len(self.delays_s)])

    def due_delay(self, k: int) -> float:
        """When u(k) is due, after t_k: the injected delay (a compensator's actuator may hold it longer)."""
        return self.tau(k)

    def report(self, k: int, t: float) -> Actuated | None:
        """What the actuator tells the controller after writing u(k) at t: nothing (the paper's actuator), or,
        built with ``report`` (the measured compensator's delay reports, the acknowledgements of issue 9),
        ``Actuated(k, t - t_k)`` with the delay as the frame carries it."""
        if self._report is None:
            return None
        written = sum(1 << i for i in range(WRITTEN_BITS) if k - 1 - i in self._written)
        return Actuated(k, self._report(max(0.0, t - (self.t0 + k * self.h))), written)

    def on_control(self, t_arrival: float, c: Control) -> Actuation | None:
        if self.last_scheduled_k is not None and c.k <= self.last_scheduled_k:
            self.events["duplicate" if c.k == self.last_scheduled_k else "out_of_order"] += 1
            return None
        if self.last_scheduled_k is not None and c.k > self.last_scheduled_k + 1:
            self.events["missing"] += c.k - self.last_scheduled_k - 1
        self.last_scheduled_k = c.k
        self.last_valid_arrival = max(self.last_valid_arrival, t_arrival)
        if self.tripped:
            self.tripped = False
            self.events["watchdog_recover"] += 1
        t_k = self.t0 + c.k * self.h
        t_due = t_k + self.due_delay(c.k)
        t_ready = t_arrival + self.computation_s
        overrun = t_ready > t_due
        if overrun:
            self.events["overrun"] += 1
        if t_arrival > t_k + self.h:
            self.events["late"] += 1
        return Actuation(c.k, c.u, t_due, max(t_due, t_ready), overrun)

    def on_substitute(self, s: Substitute) -> None:
        """The controller's substitution value after Control(s.k): kept (the newest) for the watchdog's
        ``substitute`` action; nothing is written now."""
        if self.substitute is None or s.k > self.substitute.k:
            self.substitute = s

    def apply(self, a: Actuation) -> float | None:
        """The value to write to the plant at a.t_apply, or None when a newer sample was already written."""
        if self.tripped:
            self.events["watchdog_dropped"] += 1
            return None
        if self.last_applied_k is not None and a.k <= self.last_applied_k:
            self.events["superseded"] += 1
            return None
        self.last_applied_k = a.k
        self.u = a.u
        if self._report is not None:
            self._written.append(a.k)
        return a.u

    def watchdog_deadline(self) -> float | None:
        """When the watchdog acts unless a valid frame arrives first: it trips, or, with action ``substitute``,
        bridges a missed control frame first (:meth:`bridge_deadline`); None when off or already tripped."""
        if self.watchdog is None or self.tripped:
            return None
        trip = self.last_valid_arrival + (self.watchdog.periods + self.watchdog.margin) * self.h
        bridge = self.bridge_deadline()
        return trip if bridge is None else min(trip, bridge)

    def bridge_deadline(self) -> float | None:
        """With action ``substitute`` and the Substitute that came with the last scheduled sample k: when Control(k+1)
        counts as missed and u(k+1|k) is written in its place (packetized predictive control, one step): at u(k+1)'s
        due instant, but not before (1 + margin) h after the last valid frame (frames come h apart; a frame on time
        is never bridged). None when there is nothing to bridge, or it is bridged already."""
        s, k = self.substitute, self.last_scheduled_k
        if (self.watchdog is None or self.watchdog.action != "substitute" or s is None or k is None or s.k != k
                or self._bridged == k + 1):
            return None
        due = self.t0 + (k + 1) * self.h + self.due_delay(k + 1)
        return max(due, self.last_valid_arrival + (1.0 + self.watchdog.margin) * self.h)

    def on_watchdog(self, t: float) -> float | None:
        """Check the watchdog at t: the value to write at once, else None. Before the trip (action ``substitute``,
        Control(k+1) missed) u(k+1|k); at the trip (``tripped`` set) the safe value or the newest substitute."""
        deadline = self.watchdog_deadline()
        if deadline is None or t < deadline:
            return None
        if t < self.last_valid_arrival + (self.watchdog.periods + self.watchdog.margin) * self.h:
            self._bridged = self.last_scheduled_k + 1  # a frame missed, no outage yet
            self.u = self.substitute.u_next
            self.events["bridged"] += 1
            return self.u
        self.tripped = True
        self.events["watchdog_trip"] += 1
        if self.watchdog.action == "safe":
            self.u = self.watchdog.safe_value
            return self.u
        if self.watchdog.action == "substitute" and self.substitute is not None:
            self.u = self.substitute.u
            self.events["substituted"] += 1
            return self.u
        return None
