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
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

from .messages import Control


@dataclass(frozen=True, slots=True)
class Actuation:
    k: int
    u: float
    t_due: float  # t_k + tau_k
    t_apply: float  # max(t_due, arrival + computation)
    overrun: bool


class Actuator:
    def __init__(self, delays_s: Sequence[float], h: float, t0: float = 0.0, computation_s: float = 0.0):
        self.delays_s = delays_s
        self.h = h
        self.t0 = t0
        self.computation_s = computation_s
        self.last_scheduled_k: int | None = None
        self.last_applied_k: int | None = None
        self.u = 0.0
        self.events: Counter[str] = Counter()

    def tau(self, k: int) -> float:
        """Injected delay of sample k (the sequence is repeated if the run outlasts it)."""
        return float(self.delays_s[k % len(self.delays_s)])

    def on_control(self, t_arrival: float, c: Control) -> Actuation | None:
        if self.last_scheduled_k is not None and c.k <= self.last_scheduled_k:
            self.events["duplicate" if c.k == self.last_scheduled_k else "out_of_order"] += 1
            return None
        self.last_scheduled_k = c.k
        t_k = self.t0 + c.k * self.h
        t_due = t_k + self.tau(c.k)
        t_ready = t_arrival + self.computation_s
        overrun = t_ready > t_due
        if overrun:
            self.events["overrun"] += 1
        if t_arrival > t_k + self.h:
            self.events["late"] += 1
        return Actuation(c.k, c.u, t_due, max(t_due, t_ready), overrun)

    def apply(self, a: Actuation) -> float | None:
        """The value to write to the plant at a.t_apply, or None when a newer sample was already written."""
        if self.last_applied_k is not None and a.k <= self.last_applied_k:
            self.events["superseded"] += 1
            return None
        self.last_applied_k = a.k
        self.u = a.u
        return a.u
