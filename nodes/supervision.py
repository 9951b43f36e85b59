"""The controller's supervision: what it knows of the inputs the plant got (:class:`InputLedger`), and of its own
restarts and predicted samples (:class:`RestartState`, :class:`PredictionRun`).

:class:`InputLedger` (acknowledged inputs, issue 9; :mod:`canloop.nodes.controller`'s docstring says why):

- :meth:`~InputLedger.sent`: u(k) was sent and is not acknowledged yet;
- :meth:`~InputLedger.on_actuated`: the actuator's ``Actuated(k, delay, written)`` settles u(k) and, bit i of
  ``written``, u(k-1-i): the history's input becomes u(k) (written) or the value held before it (not written,
  ``input_not_written``), known either way; a value presumed lost and written after all is ``acknowledged_late``;
- :meth:`~InputLedger.presume_lost_before`: an input sent before sample j and not acknowledged by now is taken as
  not applied (``input_unacknowledged``); the history's input becomes what the actuator then wrote: the watchdog's
  safe value or the substitute of the last acknowledged input once the watchdog would have tripped (the first such
  input is :attr:`~InputLedger.tripped_at`, ``off_control``, until an input written after it is acknowledged),
  the bridging value u(i|i-1) after a written u(i-1), else the value held before; unknown, so never identified on;
- :meth:`~InputLedger.keep_substitute`: the (u, u_next) of the Substitute sent after Control(k), kept while the
  inference may need it.

:class:`RestartState`: a node started again mid-run waits for a measurement to fill its past with the steady state
(:attr:`~RestartState.resuming`) and, when the watchdog writes a value it knows, observes n samples first
(:meth:`~RestartState.observe`). :class:`PredictionRun`: how many samples in a row had their u from a predicted y.
"""

from __future__ import annotations

import math
from collections import Counter

from canloop.busconf.messages import WRITTEN_BITS, Actuated

from .actuator import WatchdogSettings
from .history import LoopHistory


class InputLedger:
    """Sent, presumed lost and acknowledged inputs, the off-control trip and the substitutes kept for inference,
    given the actuator's ``watchdog`` (None: unknown, never tripped)."""

    def __init__(self, watchdog: WatchdogSettings | None = None, events: Counter | None = None):
        self.watchdog = watchdog
        self.events: Counter[str] = Counter() if events is None else events
        self._sent: dict[int, float] = {}  # k -> u(k) sent and not acknowledged yet
        self._presumed_lost: dict[int, float] = {}  # k -> u(k) sent, never acknowledged, taken as not applied
        self._last_acknowledged = -1
        # the first input presumed lost after the actuator's watchdog would have tripped (None: in control)
        self._tripped_at: int | None = None
        self._substitutes: dict[int, tuple[float, float]] = {}  # k -> (u, u_next) of the Substitute after Control(k)

    @property
    def last_acknowledged(self) -> int:
        """The newest sample whose input is acknowledged as written (-1: none)."""
        return self._last_acknowledged

    @property
    def tripped_at(self) -> int | None:
        """The first input presumed lost after the watchdog would have tripped; None while in control."""
        return self._tripped_at

    @property
    def off_control(self) -> bool:
        return self._tripped_at is not None

    @property
    def pending(self) -> dict[int, float]:
        """k -> u(k) sent and not acknowledged yet (a copy)."""
        return dict(self._sent)

    @property
    def presumed_lost(self) -> dict[int, float]:
        """k -> u(k) sent, not acknowledged in time, taken as not applied (a copy)."""
        return dict(self._presumed_lost)

    @property
    def substitutes(self) -> dict[int, tuple[float, float]]:
        """k -> (u, u_next) of the Substitute sent after Control(k), those still kept (a copy)."""
        return dict(self._substitutes)

    def sent(self, k: int, u: float) -> None:
        self._sent[k] = u

    def keep_substitute(self, k: int, u: float, u_next: float, depth: int) -> None:
        """The Substitute after Control(k); the older ones go, but the last acknowledged input's (for the
        inference) and those within ``depth`` samples."""
        self._substitutes[k] = (u, u_next)
        keep = min(k - depth, self._last_acknowledged)
        for old in [j for j in self._substitutes if j < keep]:
            del self._substitutes[old]

    def on_actuated(self, report: Actuated, history: LoopHistory) -> None:
        """The actuator wrote u(report.k), and of u(k-1) .. u(k-4) those ``report.written`` has a bit for."""
        k = report.k
        self._settle(k, True, history)
        for i in range(WRITTEN_BITS):
            j = k - 1 - i
            if j >= 0:
                self._settle(j, bool(report.written >> i & 1), history)

    def _settle(self, k: int, written: bool, history: LoopHistory) -> None:
        """What the plant got in sample k is now known: u(k) (written) or the value held before (not written)."""
        if k in self._sent:
            u = self._sent.pop(k)
        elif k in self._presumed_lost:
            u = self._presumed_lost.pop(k)
            if written:  # taken as lost, applied after all (its acknowledgement was lost or late)
                self.events["acknowledged_late"] += 1
        else:
            return  # known already, not sent by this node (a restarted node's predecessor), or no longer held
        if written:
            self._last_acknowledged = max(self._last_acknowledged, k)
            if self._tripped_at is not None and k > self._tripped_at:
                self._tripped_at = None  # an input written after the trip: back in control
        i = history.index(k)
        if i is not None:
            if not written:
                u = history.held_before(i)
                self.events["input_not_written"] += 1
            history.set_input(i, u, True)

    def presume_lost_before(self, j: int, history: LoopHistory) -> None:
        """u(i), i < j, sent and not acknowledged by now: the actuator did not write it (its frame or the
        acknowledgement was lost); the plant held what the actuator then wrote. Acknowledgements come one frame
        after the write, within the period when the delay is, so by the measurement of i + 2 a missing one means
        lost."""
        wd = self.watchdog
        trips_after = None if wd is None else math.ceil(wd.periods + wd.margin)
        for i in sorted(k for k in self._sent if k < j):
            self._presumed_lost[i] = self._sent.pop(i)
            self.events["input_unacknowledged"] += 1
            tripped = trips_after is not None and i - self._last_acknowledged >= trips_after
            if tripped and self._tripped_at is None:
                self._tripped_at = i  # the actuator's watchdog has taken over: the plant is off this node's control
                self.events["off_control"] += 1
            at = history.index(i)
            if at is None:
                continue
            if tripped and wd.action == "safe":
                u = wd.safe_value  # the watchdog has tripped: the actuator wrote its safe value
            elif tripped and self._last_acknowledged in self._substitutes:
                # the watchdog has tripped and written the substitute the last acknowledged input came with
                u = self._substitutes[self._last_acknowledged][0]
            elif i - 1 in self._substitutes and self._last_acknowledged >= i - 1 and i - 1 not in self._presumed_lost:
                # Control(i) missed after a written u(i-1): the actuator bridged it with u(i|i-1) (if its
                # Substitute came; unknown, so never identified on)
                u = self._substitutes[i - 1][1]
            else:
                u = history.held_before(at)
            history.set_input(at, u, False)
        for i in [k for k in self._presumed_lost if k < j - history.depth]:
            del self._presumed_lost[i]


class RestartState:
    """A controller node started again mid-run: waiting for its first measurement, then observing ``listen``
    samples before it controls."""

    def __init__(self) -> None:
        self.resuming = False
        self.listen = 0  # measurements still to observe before controlling

    def resume(self, listen: int) -> None:
        self.resuming = True
        self.listen = int(listen)

    def started(self) -> None:
        """The first measurement after the restart has come (the past is now its steady state)."""
        self.resuming = False

    def observe(self) -> bool:
        """True (and one fewer to go) while the node observes without controlling."""
        if self.listen:
            self.listen -= 1
            return True
        return False


class PredictionRun:
    """Samples in a row whose u came from a predicted y (a measurement timeout)."""

    def __init__(self) -> None:
        self.length = 0

    def allows(self, limit: int) -> bool:
        """Whether one more predicted sample keeps the run below ``limit``."""
        return self.length < limit

    def extend(self, length: int) -> None:
        self.length = length

    def end(self) -> None:
        self.length = 0
