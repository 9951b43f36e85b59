"""Effects of the real world that the nominal model of eq. 1 does not contain.

The simulation applies them on the plant side of the loop (the "true" plant), the diagnosis tool
(:mod:`canloop.diagnosis`) must find them in measured data, and the fault campaign injects some of them.
All default to "absent", so ``PlantEffects()`` is the nominal plant.

Signal path, in order::

    u(k) from the controller --[packet loss: actuator holds the last u]--> saturation --> deadzone --> x gain
         --> (+ load disturbance step) --> plant --> y --> (+ sensor bias) --> (+ noise) --> quantisation --> sensor
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from canloop.errors import InputError


@dataclass(frozen=True)
class PlantEffects:
    gain_ratio: float = 1.0  # true plant gain / nominal gain
    saturation_limit: float | None = None  # |u| clipped to this at the actuator
    deadzone_width: float | None = None  # |u| < width gives 0, beyond it u - sign(u) width
    quantization_step: float | None = None  # measurement rounded to a multiple of this
    sensor_bias: float = 0.0
    noise_std: float = 0.0  # white measurement noise, standard deviation
    load_step_time_s: float | None = None  # a step entering at the plant input
    load_step_magnitude: float = 0.0
    packet_loss_rate: float = 0.0  # probability that a control update never reaches the actuator
    seed: int = 0  # for noise and packet loss

    def __post_init__(self) -> None:
        """Values the plant side can apply (InputError otherwise, naming the field): finite numbers; a loss rate
        in [0, 1]; a noise std, a limit and a deadzone width >= 0; a quantisation step > 0; a load step at
        t >= 0 (the run starts at 0: a step before it would be one at 0)."""
        def bad(field: str, why: str):
            return InputError(f"effects.{field} = {getattr(self, field)!r}: {why}")

        for field in ("gain_ratio", "sensor_bias", "noise_std", "load_step_magnitude", "packet_loss_rate"):
            if not math.isfinite(getattr(self, field)):
                raise bad(field, "must be a finite number")
        for field in ("saturation_limit", "deadzone_width", "quantization_step", "load_step_time_s"):
            value = getattr(self, field)
            if value is not None and not math.isfinite(value):
                raise bad(field, "must be a finite number")
        if not 0.0 <= self.packet_loss_rate <= 1.0:
            raise bad("packet_loss_rate", "must be a probability in [0, 1]")
        for field in ("noise_std", "saturation_limit", "deadzone_width"):
            value = getattr(self, field)
            if value is not None and value < 0.0:
                raise bad(field, "must be >= 0")
        if self.quantization_step is not None and self.quantization_step <= 0.0:
            raise bad("quantization_step", "must be > 0 (None: no quantisation)")
        if self.load_step_time_s is not None and self.load_step_time_s < 0.0:
            raise bad("load_step_time_s", "must be >= 0 s (the run starts at 0)")

    def actuate(self, u: float) -> float:
        """The plant input produced by the actuator command u (saturation, deadzone, gain)."""
        if self.saturation_limit is not None:
            u = min(max(u, -self.saturation_limit), self.saturation_limit)
        if self.deadzone_width is not None:
            w = self.deadzone_width
            u = 0.0 if abs(u) <= w else u - math.copysign(w, u)
        return u * self.gain_ratio

    def load(self, t: float) -> float:
        """Load disturbance at the plant input at time t."""
        if self.load_step_time_s is not None and t >= self.load_step_time_s:
            return self.load_step_magnitude
        return 0.0

    def measure(self, y: float, noise: float) -> float:
        """The sensor reading of the true output y, given this sample's standard-normal noise draw."""
        y = y + self.sensor_bias + self.noise_std * noise
        if self.quantization_step:
            y = self.quantization_step * round(y / self.quantization_step)
        return y

    def rng(self) -> np.random.Generator:
        return np.random.default_rng(np.random.SeedSequence([self.seed, 0xE77EC7]))

    def draws(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """The run's random effects for samples 0..n-1, from one stream (:meth:`rng`), in this order: each
        sample's standard-normal measurement noise (zeros without noise), then whether its control update is lost
        (False without packet loss). Both engines draw them here, so a row's draws are the same to the bit."""
        rng = self.rng()
        noise = rng.standard_normal(n) if self.noise_std else np.zeros(n)
        lost = rng.random(n) < self.packet_loss_rate if self.packet_loss_rate else np.zeros(n, bool)
        return noise, lost

    @property
    def nominal(self) -> bool:
        return self == PlantEffects(seed=self.seed)
