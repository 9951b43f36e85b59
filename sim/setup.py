"""What every node of a run derives from the configuration, identically in every runtime (:class:`LoopSetup`).

The virtual-time runtime (:func:`canloop.sim.loop.simulate`) and the real-process runtime
(:mod:`canloop.realtime.drivers`) build their sensor, controller and actuator here, from the same
:class:`~canloop.sim.experiment.ExperimentConfig`, and share the rules that depend on the experiment's length
(:meth:`LoopSetup.counts_as_outage`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from canloop.nodes.actuator import Actuator
from canloop.nodes.controller import AdaptiveController
from canloop.nodes.sensor import Sensor
from canloop.sim.experiment import ExperimentConfig


@dataclass
class LoopSetup:
    """The nodes of one experiment. ``speed`` is the real-process runtime's clock factor (1 in virtual time)."""

    cfg: ExperimentConfig
    speed: float = 1.0

    def __post_init__(self) -> None:
        from canloop.sim.delays import parse_delay

        if not (math.isfinite(self.speed) and self.speed > 0):
            raise ValueError(f"speed must be a finite number > 0, got {self.speed!r}")
        self.taus = parse_delay(self.cfg.delay).values(self.cfg.n_samples, self.cfg.seed, self.cfg.h)

    @property
    def n(self) -> int:
        return self.cfg.n_samples

    @property
    def h(self) -> float:
        return self.cfg.h

    @property
    def end_s(self) -> float:
        """Experiment time by which every node is done: the last actuation (t_(n-1) + tau_(n-1), which may be
        more than a period) plus two periods for the frames still in flight."""
        return (self.n - 1) * self.h + max(self.h, float(np.max(self.taus))) + 2 * self.h

    def sensor(self) -> Sensor:
        from canloop.busconf.codec import quantiser

        return Sensor(self.h, quantise=quantiser("Measurement", "y"))

    def controller(self) -> AdaptiveController:
        return AdaptiveController(self.cfg.controller_settings(), self.cfg.reference)

    def actuator(self, computation_s: float = 0.0) -> Actuator:
        """The actuator. ``computation_s``: its modelled computation time (virtual time: the configured
        ``timing.actuator_s``; the processes: 0, their real computation time is in the measured instant)."""
        return Actuator(self.taus, self.h, computation_s=computation_s, watchdog=self.cfg.watchdog)

    def counts_as_outage(self, deadline_s: float) -> bool:
        """A watchdog deadline inside the experiment is an outage; one after its end is the loop's last frame
        having been sent (no trip, in both runtimes)."""
        return deadline_s <= self.cfg.duration_s
