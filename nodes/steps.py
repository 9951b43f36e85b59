"""The loop's steps, written once: what each node does on a reading, a measurement, a measurement's deadline, an
acknowledgement, a control frame, an actuation instant and a watchdog deadline, and what it then sends or when
it acts next.

Both runtimes call these steps and supply only the clock (the instant ``t`` of each call) and the transport (they
carry the frames a step returns, and call the step the frame's arrival triggers). The virtual-time runtime
(:mod:`canloop.sim.loop`) calls them from its event handlers; the node processes (:mod:`canloop.realtime.drivers`)
from their receive loops. So the rules below are the same in both by construction, not by comments kept equal:

- **sensor** (:class:`SensorNode`): the reading y(t_k) as the Measurement frame carries it; a reading the frame
  cannot carry (not finite, out of the signal's range) sends nothing and is counted (``unencodable``).
- **controller** (:class:`ControllerNode`): on Measurement k, identification, design and control law
  (:meth:`~canloop.nodes.controller.AdaptiveController.on_measurement`, eqs. 20-23), and the frames to send: Control
  (u as the frame carries it) and, with the watchdog action ``substitute``, the Substitute right behind it. With a
  measurement timeout, Measurement k is late at t_k + timeout: at that instant, unless it came, u(k) is computed
  from the predicted y(k) (:meth:`~canloop.nodes.controller.AdaptiveController.on_timeout`). A measurement that
  arrives after its deadline, whose timeout the runtime did not get to first (a wait that overshot), has the
  timeout handled before it, so it is late in both runtimes alike; one that arrives exactly at the deadline is in
  time. The running ISE (h (r - y)^2 summed over the measured samples inside the ISE window; a predicted y is no
  measurement and is left out) is kept here too.
- **actuator** (:class:`ActuatorNode`): on Control k, the actuation due at t_k + tau_k
  (:meth:`~canloop.nodes.actuator.Actuator.on_control`) and whether the frame ended a watchdog outage (then the
  watchdog is armed again); at the actuation instant, the value to write, if any, and the Actuated report to send
  back; at a watchdog deadline, the trip or the bridge of a missed frame and the value to write at once, with the
  rule that a deadline after the experiment's end is the loop's last frame, not an outage.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from canloop.busconf.messages import Actuated, Control, Measurement, Substitute

from .actuator import Actuation, Actuator
from .sensor import Sensor

#: a sampling instant within this of the ISE window's ends is inside it (t_k = k h carries rounding)
WINDOW_TOLERANCE_S = 1e-9


def inside_window(t, window: tuple[float, float]):
    """Whether sampling instants ``t`` (a float or an array) lie in the ISE window, ends included. A float is
    compared as a float (the same comparisons without numpy's per-call cost on the controller's path)."""
    if type(t) is float:
        return window[0] - WINDOW_TOLERANCE_S <= t <= window[1] + WINDOW_TOLERANCE_S
    return (np.asarray(t) >= window[0] - WINDOW_TOLERANCE_S) & (np.asarray(t) <= window[1] + WINDOW_TOLERANCE_S)


def _encodable(quantise: Callable[[float], float], value: float) -> float | None:
    """``value`` as its frame carries it, or None when the frame cannot carry it (the quantiser's ValueError)."""
    try:
        return quantise(value)
    except ValueError:
        return None


class SensorNode:
    """The sensor's step: a reading at t_k becomes the Measurement frame to send, or nothing."""

    def __init__(self, sensor: Sensor) -> None:
        self.sensor = sensor
        self.events: Counter[str] = Counter()

    def instant(self, k: int) -> float:
        return self.sensor.instant(k)

    def sample(self, k: int, y: float) -> Measurement | None:
        """Measurement(k, y) as the frame carries it; None (counted ``unencodable``) when it cannot."""
        try:
            return self.sensor.measure(k, y)
        except ValueError:
            self.events["unencodable"] += 1
            return None


@dataclass(frozen=True)
class ControlStep:
    """What the controller did for sample k: the frames to send (None: nothing to send) and what it computed."""

    k: int
    u: float | None  # u(k) as computed (before the frame's quantisation); None: no control value this sample
    control: Control | None  # the Control frame, u as the frame carries it
    substitute: Substitute | None  # the Substitute frame right behind it (watchdog action "substitute")
    predicted: bool  # u(k) came from the predicted y(k) (the measurement's deadline passed)


class ControllerNode:
    """The controller's steps around one controller object (:class:`~canloop.nodes.controller.AdaptiveController`
    or a compensator's), with the frames' quantisers. ``n``: the experiment's samples; ``window``: the ISE window;
    ``reference``: r(t)."""

    def __init__(self, controller, n: int, h: float, window: tuple[float, float],
                 quantise_u: Callable[[float], float], quantise_substitute: Callable[[float], float],
                 quantise_next: Callable[[float], float]) -> None:
        self.controller = controller
        self.n, self.h, self.window = n, h, window
        self._quantise_u, self._quantise_sub, self._quantise_next = quantise_u, quantise_substitute, quantise_next
        self.events: Counter[str] = Counter()
        self.measured: set[int] = set()  # samples whose Measurement reached the controller
        self.timed_out: set[int] = set()  # samples whose deadline was handled
        self.ise = 0.0
        self.last_k: int | None = None  # the last sample a Control frame was computed for

    def replace(self, controller) -> None:
        """A restarted controller node (a new object) takes over these steps; what reached the old one stays
        received."""
        self.controller = controller

    # -- the measurement and its deadline -------------------------------------------------------------------------
    def deadline(self) -> tuple[int, float] | None:
        """The next sample whose measurement can be late, and the instant it is (t_k + timeout): None without a
        timeout, before the first measurement, at the experiment's end, or when that sample was handled."""
        timeout = self.controller.settings.measurement_timeout_s
        last = self.controller.last_k
        if timeout is None or last is None or last + 1 >= self.n:
            return None
        k = last + 1
        if k in self.measured or k in self.timed_out:
            return None
        return k, k * self.h + timeout

    def timeout(self, k: int) -> ControlStep | None:
        """Measurement k's deadline has come (the caller's clock says so). Unless it came or this deadline was
        handled: u(k) from the predicted y(k). None when there is nothing to do; a step (possibly without frames)
        otherwise."""
        if k in self.measured or k in self.timed_out:
            return None
        self.timed_out.add(k)
        return self._step(k, self.controller.on_timeout(k), y=None)

    def measurement(self, m: Measurement, t: float) -> list[ControlStep]:
        """Measurement m received at t: the timeout first when its deadline passed unhandled (module docstring),
        then identification, design and the control law."""
        steps = []
        due = self.deadline()
        if due is not None and m.k == due[0] and t > due[1]:
            late = self.timeout(m.k)
            if late is not None:
                steps.append(late)
        self.measured.add(m.k)
        steps.append(self._step(m.k, self.controller.on_measurement(m), y=m.y))
        return steps

    def actuated(self, report: Actuated) -> None:
        """The actuator's Actuated frame (the measured compensator's delay, an acknowledgement)."""
        self.controller.on_actuated(report)

    # -- what to send -------------------------------------------------------------------------------------------
    def _step(self, k: int, c: Control | None, y: float | None) -> ControlStep:
        if c is None:
            return ControlStep(k, None, None, None, y is None)
        u = _encodable(self._quantise_u, c.u)
        if u is None:
            self.events["unencodable"] += 1
            return ControlStep(c.k, c.u, None, None, y is None)
        control = Control(c.k, u)
        self.last_k = c.k
        if y is not None:
            t_k = c.k * self.h
            if inside_window(t_k, self.window):
                self.ise += self.h * (float(self.controller.reference(t_k)) - y) ** 2
        return ControlStep(c.k, c.u, control, self._substitute(control), y is None)

    def _substitute(self, control: Control) -> Substitute | None:
        sub = self.controller.substitution(control)
        if sub is None:
            return None
        u, u_next = _encodable(self._quantise_sub, sub.u), _encodable(self._quantise_next, sub.u_next)
        if u is None or u_next is None:
            self.events["unencodable"] += 1
            return None
        return Substitute(sub.k, u, u_next)


@dataclass(frozen=True)
class ActuatorStep:
    """The actuator's answer to a Control frame: the actuation it scheduled (None: rejected) and whether the frame
    ended a watchdog outage."""

    actuation: Actuation | None
    recovered: bool


@dataclass(frozen=True)
class Written:
    """An actuation instant: the value written to the plant (None: nothing, a newer sample was written or the
    watchdog tripped) and the Actuated report to send back (None: the actuator does not report)."""

    u: float | None
    report: Actuated | None


@dataclass(frozen=True)
class WatchdogStep:
    """A watchdog deadline: ``kind`` is ``trip`` (an outage: the safe action), ``bridge`` (a missed control frame
    bridged by u(k+1|k)), ``rearm`` (a frame came in time: look again at ``next_s``) or ``none`` (nothing to do:
    tripped already, off, or past the experiment's end). ``write``: the value to write at once, if any;
    ``next_s``: the next deadline to look at, if any."""

    kind: str
    write: float | None
    next_s: float | None


class ActuatorNode:
    """The actuator's steps around one :class:`~canloop.nodes.actuator.Actuator`. ``end_s``: the experiment's
    duration (a watchdog deadline after it is the loop's last frame, not an outage)."""

    def __init__(self, actuator: Actuator, end_s: float) -> None:
        self.actuator = actuator
        self.end_s = end_s

    def counts_as_outage(self, deadline_s: float) -> bool:
        return deadline_s <= self.end_s

    def control(self, t: float, c: Control) -> ActuatorStep:
        """Control c received at t: u(k) is due at t_k + tau_k (or at once: an overrun)."""
        was_tripped = self.actuator.tripped
        a = self.actuator.on_control(t, c)
        return ActuatorStep(a, a is not None and was_tripped and not self.actuator.tripped)

    def substitute(self, s: Substitute) -> None:
        self.actuator.on_substitute(s)

    def write(self, a: Actuation, t: float) -> Written:
        """a's instant t has come: the value to write (None: superseded or dropped) and the report."""
        u = self.actuator.apply(a)
        if u is None:
            return Written(None, None)
        return Written(u, self.actuator.report(a.k, t))

    def watchdog_deadline(self) -> float | None:
        """The next instant the watchdog acts at, when that is an outage inside the experiment; else None."""
        deadline = self.actuator.watchdog_deadline()
        return deadline if deadline is not None and self.counts_as_outage(deadline) else None

    def watchdog(self, t: float) -> WatchdogStep:
        """The watchdog looks at t (a deadline it was armed for)."""
        deadline = self.actuator.watchdog_deadline()
        if deadline is None:
            return WatchdogStep("none", None, None)  # tripped already: the next valid frame re-arms it
        if deadline > t:
            return WatchdogStep("rearm", None, deadline)  # a frame came in time
        if not self.counts_as_outage(t):
            return WatchdogStep("none", None, None)  # the run is over: the loop's last frame is not an outage
        write = self.actuator.on_watchdog(t)
        if self.actuator.tripped:
            return WatchdogStep("trip", write, None)
        return WatchdogStep("bridge", write, self.actuator.watchdog_deadline())  # the trip may follow
