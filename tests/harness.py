"""Helpers shared by the tests (imported as ``harness``: pytest puts this folder on sys.path)."""

from __future__ import annotations

import math
from typing import Any


class VirtualClock:
    """Experiment time the test sets: the real node drivers without a wall clock (``sleep_until`` returns at once,
    having moved the time to its deadline)."""

    spin_ns = 0

    def __init__(self, t: float = 0.0) -> None:
        self.t = t

    def now(self) -> float:
        return self.t

    def sleep_until(self, t: float) -> float:
        self.t = max(self.t, t)
        return self.t

    def wall_seconds_until(self, t: float) -> float:
        return t - self.t


class PlantInput:
    """The plant's analogue input as the actuator sees it: every write (k, u), in order."""

    def __init__(self) -> None:
        self.writes: list[tuple[int, float]] = []

    def read(self, k: int, t: float) -> tuple[float, float]:
        raise AssertionError("the actuator does not read the plant")

    def write(self, k: int, t: float, u: float) -> None:
        self.writes.append((k, u))


class ActuatorNode:
    """The actuator as its process runs it: :class:`canloop.realtime.drivers.ActuatorDriver` (the node's Receiver
    with E2E and freshness checks, then the Actuator, then the plant's input), driven frame by frame on a
    :class:`VirtualClock`: ``take(msg)`` is what the driver's run loop does with a received frame, and the
    actuations it schedules are carried out at their instants."""

    def __init__(self, delay: str = "const:0.01", codec: Any = None) -> None:
        from canloop.realtime.drivers import ActuatorDriver, LoopSetup, NullSink
        from canloop.sim.experiment import ExperimentConfig

        self.clock, self.plant = VirtualClock(), PlantInput()
        self.driver = ActuatorDriver(LoopSetup(ExperimentConfig(delay=delay)), self.clock, None, self.plant,
                                     NullSink(), lambda: True, codec)

    def take(self, msg: Any, t: float | None = None) -> None:
        if t is not None:
            self.clock.t = max(self.clock.t, t)
        self.driver.handle_frame(msg)
        while self.driver.pending:
            self.driver.actuate_due()

    @property
    def applied(self) -> list[float]:
        return [u for _, u in self.plant.writes]

    @property
    def receiver(self):
        return self.driver.receiver

    @property
    def events(self):
        return self.driver.actuator.events


def finite(values) -> bool:
    return all(math.isfinite(v) for v in values)
