"""The sensor node: samples at t_k = t0 + k h on an absolute schedule, sends Measurement(k, y)."""

from __future__ import annotations

from collections.abc import Callable

from canloop.busconf.messages import Measurement


class Sensor:
    def __init__(self, h: float, t0: float = 0.0, quantise: Callable[[float], float] | None = None):
        self.h = h
        self.t0 = t0
        self._quantise = quantise or float

    def instant(self, k: int) -> float:
        """The sampling instant t_k (absolute: k h from t0, never accumulated, so it does not drift)."""
        return self.t0 + k * self.h

    def measure(self, k: int, y: float) -> Measurement:
        """The measurement frame's content for the reading y taken at t_k (quantised as the frame carries it)."""
        return Measurement(k, self._quantise(y))
