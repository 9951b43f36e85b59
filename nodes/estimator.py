"""The controller's estimator: :class:`Estimator`, the recursive least squares of eqs. 20-21 on the controller's
past (:class:`canloop.nodes.history.LoopHistory`), with the B(1) gain band and the one-step prediction.

Contract:

- :meth:`Estimator.identify` makes one RLS step with y(k) and phi(k) = [y(k-1) .. y(k-n), u(k-1) .. u(k-nb)] taken
  from the history, then keeps B(1) of the estimate within [B0(1) / ``gain_band``, B0(1) ``gain_band``], B0 the
  initial (nominal) estimate's, by projection in the metric of P (``gain_projected`` in ``events``); it returns the
  a-priori prediction error. Whether the regressor may be used (conditional updating) is the caller's decision:
  :attr:`Estimator.samples_needed` and :attr:`Estimator.inputs_needed` say what it spans.
- :meth:`Estimator.design_model` is the model the design solves for ([a_1..a_n, b_1, ..], eq. 20/21 order): the
  estimate itself here; a compensator's estimator (:class:`canloop.nodes.compensation.MeasuredDelayEstimator`)
  gives another.
- :meth:`Estimator.predict` is phi^T theta over the history held now (the model's estimate of a sample that was
  not measured); the last output when that is not finite.
- :meth:`Estimator.static_input` is level A(1) / B(1) under the design model: the input that holds the output at
  ``level`` (the static gain of eqs. 18-21), None when B(1) is (nearly) zero or the model not finite.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np

from .history import LoopHistory
from .identification import N_A, RLSSettings, RecursiveLeastSquares, n_b


class Estimator:
    """RLS on model 1 or 2 of a plant of order ``order`` (n), with the gain band (None: off)."""

    def __init__(self, model: int, settings: RLSSettings, order: int = N_A, gain_band: float | None = 2.5,
                 events: Counter | None = None):
        self.n_a = n_a = int(order)
        self.n_b = n_b(model, n_a)
        self.rls = RecursiveLeastSquares(model, settings, order=n_a)
        self.events: Counter[str] = Counter() if events is None else events
        b_nominal = math.fsum(self.rls.settings.initial_theta(model, n_a)[n_a:])
        self.gain_bounds: tuple[float, float] | None = None
        if gain_band is not None and b_nominal > 0:
            self.gain_bounds = (b_nominal / gain_band, b_nominal * gain_band)
        elif gain_band is not None and b_nominal < 0:
            self.gain_bounds = (b_nominal * gain_band, b_nominal / gain_band)

    @property
    def theta(self) -> np.ndarray:
        return self.rls.theta

    def theta_list(self) -> list[float]:
        return self.rls.theta_list()

    def set_theta(self, theta) -> None:
        """Resume from the estimate ``theta``."""
        self.rls.theta = [float(v) for v in theta]

    @property
    def samples_needed(self) -> int:
        """How many past samples the regressor spans."""
        return max(self.n_a, self.n_b)

    @property
    def inputs_needed(self) -> int:
        """How many past inputs the regressor holds."""
        return self.n_b

    def restart(self) -> None:
        """The node starts again mid-run (nothing to drop here)."""

    def identify(self, k: int, y: float, history: LoopHistory) -> float:
        """One identifier step with y(k) and phi(k) (eq. 20/21), then the projection of B(1) into its band; the
        a-priori prediction error."""
        err = self.rls.update(self.rls.regressor(history.y, history.u), y)
        if self.gain_bounds is not None and self.rls.project_gain(*self.gain_bounds):
            self.events["gain_projected"] += 1
        return err

    def prepare(self, history: LoopHistory) -> None:
        """What the next :meth:`identify` needs and the history already fixes (:meth:`RecursiveLeastSquares.prepare`
        for the regressor the history holds now); changes no result."""
        self.rls.prepare(self.rls.regressor(history.y, history.u))

    def design_model(self) -> list[float]:
        """The model the design solves for, [a_1..a_n, b_1, ..] in eq. 20/21 order: the estimate itself."""
        return self.rls.theta_list()

    def predict(self, history: LoopHistory) -> float:
        """phi^T theta over the history held now: the model's estimate of a sample that was not measured."""
        y_past = history.y
        y_hat = self.rls.predict(self.rls.regressor(y_past, history.u))
        return y_hat if math.isfinite(y_hat) else y_past[0]

    def static_input(self, level: float) -> float | None:
        """The input that holds the output at ``level`` under the design model: level A(1) / B(1) (the static gain
        of eq. 18-21); None when B(1) is (nearly) zero or the model is not finite."""
        theta = self.design_model()
        n_a = self.n_a
        a_sum = 1.0
        for a in theta[:n_a]:  # A(1) = 1 - a_1 - ... - a_n, in the order the paper's n = 2 wrote it
            a_sum -= a
        b_sum = math.fsum(theta[n_a:])
        if not (math.isfinite(a_sum) and math.isfinite(b_sum) and abs(b_sum) > 1e-9):
            return None
        return level * a_sum / b_sum
