"""The controller node: identification (eqs. 20-21) then pole placement (eqs. 22-23), at every measurement.

``AdaptiveController.on_measurement(m)`` takes the measurement of sample k and returns the control value u(k)
to send, or ``None`` when the measurement must not be used (a duplicate or out-of-order sample). Order within a
sample, as in an indirect self-tuning regulator: update theta with y(k) and phi(k), redesign R, S, T from the new
theta, compute u(k) = [T r(k) - S y(k) - (R - 1) u(k)] (R monic).

Numerical guards (each counted in ``events``):

- the design is refused when A and B nearly share a factor (singular Sylvester matrix) or B(1) is nearly zero;
  the last good R, S, T are kept (``design_refused``);
- covariance wind-up: bounded-trace forgetting in the identifier (``canloop.nodes.identification``);
- a control signal beyond ``u_limit`` is clipped, and the clipped value is what enters the controller's own past
  (R's u(k-i)) and the regressor, so neither the integrator in R nor the identifier winds up (``saturated``).

Sequence supervision (by the sample index k): a k not above the last one is rejected (``duplicate`` or
``out_of_order``); a gap of missing samples is counted (``missing``), the actuator is assumed to have held the last
u through it, and the identifier is not updated until its regressor holds only samples that happened. The
control law still needs y(k-1), y(k-2) of the missed samples: they are filled with the identified model's
one-step predictions under the held u (eq. 19/20/21 with the current theta), an observer's estimate of what the
plant did. (Filling them with the last measured y instead makes the first u after a gap of a few samples during
a transient jump by an order of magnitude: the S polynomial then differentiates a step that never happened.)
The controller cannot see a lost *control* frame (no frame reports back what the actuator applied), so after
one it believes u(k) was applied while the plant held u(k-1).

Restart (:meth:`AdaptiveController.resume`, for a controller node started again mid-run): a new object would
assume the plant at rest before its first sample and feed the identifier a regressor of zeros that never
happened. ``resume(theta)`` instead marks the past unknown: the identifier waits for a regressor of measured
samples, and on the first measurement the control law's past is the steady state of the current output
(y(k-i) = y(k), u(k-i) = y(k) A(1)/B(1), r(k-i) = r(k)), so the first u does not jump. ``theta`` is the estimate
to resume from (the last recorded one), or None to re-initialise from the initial estimate.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable

import numpy as np


from .design import DesignRefused, DesignSpec, RST, pole_placement
from .identification import N_A, RLSSettings, RecursiveLeastSquares, n_b
from canloop.busconf.messages import Control, Measurement


@dataclass
class ControllerSettings:
    model: int = 2
    rls: RLSSettings = field(default_factory=RLSSettings)
    design: DesignSpec = field(default_factory=DesignSpec)
    u_limit: float | None = None  # |u| <= u_limit when set
    t0: float = 0.0  # the sampling instant of sample 0 (t_k = t0 + k h)


class AdaptiveController:
    def __init__(self, settings: ControllerSettings, reference: Callable[[float], float]):
        self.settings = settings
        self.model = settings.model
        self.h = settings.design.h
        self.reference = reference
        self.rls = RecursiveLeastSquares(settings.model, settings.rls)
        nb = n_b(settings.model)
        self._nb = nb
        depth = max(N_A, nb) + 3
        self._y = [0.0] * depth  # y(k-1), y(k-2), ...
        self._u = [0.0] * depth  # u(k-1), u(k-2), ...
        self._r = [0.0] * depth  # r(k-1), ...
        self._valid = depth  # past samples known to have happened (plant at rest before k = 0)
        self.last_k: int | None = None
        self.rst: RST | None = None
        self.events: Counter[str] = Counter()
        self.last_error = float("nan")
        self._resuming = False
        try:
            self.rst = pole_placement(self.rls.theta, settings.design)
        except DesignRefused:
            self.rst = None

    @property
    def theta(self) -> np.ndarray:
        return self.rls.theta

    def resume(self, theta=None) -> None:
        """Start mid-run (a restarted node): see the module docstring. ``theta``: the estimate to resume from."""
        if theta is not None:
            self.rls.theta = [float(v) for v in theta]
            try:
                self.rst = pole_placement(self.design_theta(), self.settings.design)
            except DesignRefused:
                self.events["design_refused"] += 1
        self._valid = 0
        self._resuming = True
        self.events["resumed"] += 1

    def _steady_history(self, y: float, r: float) -> None:
        """Fill the past with the steady state of output y: u = y A(1) / B(1) under the current estimate."""
        theta = self.design_theta()
        a_sum, b_sum = 1.0 - theta[0] - theta[1], sum(theta[N_A:])
        u_ss = y * a_sum / b_sum if abs(b_sum) > 1e-9 and math.isfinite(b_sum) else 0.0
        depth = len(self._y)
        self._y, self._u, self._r = [y] * depth, [u_ss] * depth, [r] * depth

    def on_measurement(self, m: Measurement) -> Control | None:
        k, y = m.k, float(m.y)
        if self._resuming and math.isfinite(y):
            self._resuming = False
            self._steady_history(y, float(self.reference(self.settings.t0 + k * self.h)))
        if self.last_k is not None:
            if k == self.last_k:
                self.events["duplicate"] += 1
                return None
            if k < self.last_k:
                self.events["out_of_order"] += 1
                return None
            gap = k - self.last_k - 1
            if gap > 0:
                self.events["missing"] += gap
                for _ in range(gap):  # no measurement, no u: the actuator held the last value
                    self._push(self._predicted_output(), self._u[0], self._r[0])
                self._valid = 0
        if not math.isfinite(y):
            self.events["non_finite_measurement"] += 1
            return None
        self.last_k = k

        # Identification: phi(k) = [y(k-1), y(k-2), u(k-1), ...] (eq. 20/21), only over samples that happened.
        if self._valid >= max(N_A, self._nb):
            self.last_error = self._identify(k, y)
        else:
            self.last_error = float("nan")

        # Design: solve the Diophantine equation for the new estimate (eqs. 22-23).
        try:
            self.rst = pole_placement(self.design_theta(), self.settings.design)
        except DesignRefused:
            self.events["design_refused"] += 1

        r = float(self.reference(self.settings.t0 + k * self.h))
        u = self._control_law(y, r)
        limit = self.settings.u_limit
        if limit is not None and abs(u) > limit:
            u = math.copysign(limit, u)
            self.events["saturated"] += 1
        self.last_r = r
        self._push(y, u, r)
        self._valid += 1
        return Control(k, u)

    def _identify(self, k: int, y: float) -> float:
        """One identifier step with y(k) and phi(k) (eq. 20/21); the a-priori prediction error. A compensator's
        controller (:mod:`canloop.nodes.compensation`) overrides this and :meth:`design_theta`."""
        return self.rls.update(self.rls.regressor(self._y, self._u), y)

    def design_theta(self) -> list[float]:
        """The model the design solves for, [a_1, a_2, b_1, ..] in eq. 20/21 order: the estimate itself."""
        return self.rls.theta_list()

    def _control_law(self, y: float, r: float) -> float:
        """R u(k) = T r(k) - S y(k): eq. 22 (model 1) or eq. 23 (model 2) with R monic."""
        rst = self.rst
        if rst is None:
            return self._u[0]
        u = 0.0
        T, S, R = rst.T, rst.S, rst.R
        u += T[0] * r - S[0] * y
        for i in range(1, len(T)):
            u += T[i] * self._r[i - 1]
        for i in range(1, len(S)):
            u -= S[i] * self._y[i - 1]
        for i in range(1, len(R)):
            u -= R[i] * self._u[i - 1]
        return u

    def _predicted_output(self) -> float:
        """phi^T theta over the history held now: the model's estimate of a sample that was not measured."""
        y_hat = self.rls.predict(self.rls.regressor(self._y, self._u))
        return y_hat if math.isfinite(y_hat) else self._y[0]

    def _push(self, y: float, u: float, r: float) -> None:
        self._y.insert(0, y)
        self._y.pop()
        self._u.insert(0, u)
        self._u.pop()
        self._r.insert(0, r)
        self._r.pop()
