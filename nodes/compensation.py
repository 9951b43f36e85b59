"""Compensators of the varying sampling-to-actuation delay beside the paper's two models (the registry
:data:`COMPENSATORS`; :class:`canloop.config.setup.LoopSetup` builds their nodes for both runtimes).

``none``: the paper's loop, model 1 (eq. 20) or model 2 (eq. 21); the actuator applies u(k) at t_k + tau_k.

``buffered`` (Luck & Ray, 1990, "An observer-based compensator for distributed delays", Automatica 26):
    the actuator holds every u(k) until the fixed instant t_k + d (:class:`BufferedActuator`), so the plant sees
    the constant delay d whenever the control frame came in time, and the controller identifies and designs
    for that constant delay: model 2's structure (eq. 21) is then exact, and its theta(0) is the nominal plant's
    exact parameters at tau = d (eq. 18). A frame that comes after t_k + d (an injected delay beyond d, or an
    overrun) is applied on arrival and counted (``buffer_late``). Assumes: the actuator knows t_k (the nodes
    share the time base: t_k = t0 + k h) and d is chosen to cover the delays (0 <= d < h).

``lqg``: the stochastic-optimal controller for the delay distribution (:mod:`canloop.nodes.lqg_design`, the node
    :mod:`canloop.nodes.lqg`): a Kalman filter told each past delay and Nilsson's LQ gain with the expectation over
    the current one, designed once from the nominal plant; the actuator reports as for ``measured``.

``measured`` (timestamps, in the spirit of Nilsson, Bernhardsson & Wittenmark, "Stochastic analysis and control
    of real-time systems with random time delays", Automatica 34, 1998): the actuator reports the instant it
    wrote each u(k) (the ``Actuated`` frame of busconf/canloop.dbc, the delay from t_k in microseconds:
    :class:`ReportingActuator`), so the controller knows the past delays. Its identifier is an RLS on the
    parameters of the delay-dependent model of :mod:`canloop.plant.delay_dependence` (eq. 14 with
    Gamma_2(tau_k), Gamma_3(tau_k) of eqs. 16-17, x eliminated by Cayley-Hamilton, Gamma_3 on a polynomial
    basis in tau / h): theta = [a_1, a_2, b0_1, b0_2, p_(1,1..P), p_(2,1..P)] and

        y(k) = a_1 y(k-1) + a_2 y(k-2) + b0_1 u(k-1) + b0_2 u(k-2)
               + sum_j p_(1,j) s_(k-1)^j (u(k-2) - u(k-1)) + sum_j p_(2,j) s_(k-2)^j (u(k-3) - u(k-2)),
        s_i = tau_i / h,

    an RLS on how the numerator depends on tau, not on an average delay. The design is model 2's (eq. 23) for the
    next sample's delay by its distribution: B = E[B(tau)] over the delays measured so far (exponentially
    forgotten with the RLS's lambda), which the basis makes exact from the moments E[s^j] (B is linear in d_m,
    d_m linear in s^j), not B at the mean delay. Assumes: the nodes share the time base, each delay is below a
    period, and tau_(k) is independent of the past (what E[B] over past delays presumes).

What the measured controller knows, frame by frame, in sample k (delays below h):

1. t_(k-1) + tau_(k-1): the actuator writes u(k-1) and sends ``Actuated(k-1, tau_(k-1))``; it reaches the
   controller one frame later, usually before Measurement k (sent at t_k), but not always (tau_(k-1) near h, or
   the processes' own delay at a high speed factor), so tau_(k-1) is not used in sample k.
2. Measurement k arrives: the controller holds tau_j for j <= k-2 (each reported more than a period ago).
   It folds tau_(k-2) into the delay distribution's moments, identifies y(k-1), whose regressor needs
   tau_(k-2) and tau_(k-3) (the identifier runs one sample behind the measurements, so that what it uses never
   depends on which of two frames came first: both runtimes then identify alike), designs for E[B(tau_k)],
   and sends Control k.

A delay not reported by then (its control frame lost, its report lost) is counted (``delay_unreported``); the
identifier skips the samples that need it, so it is never fed an input the plant did not get at a known
instant. A report of a delay of a period or more (``delay_report_outside_period``) is not used.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from canloop.busconf.messages import Actuated, Control
from canloop.lanes import dot, select
from canloop.plant.delay_dependence import BASIS_DEGREE, basis, numerator

from .actuator import Actuation, Actuator
from .controller import AdaptiveController, ControllerSettings
from .estimator import Estimator
from .history import LoopHistory
from .identification import N_A, RLSSettings


@dataclass(frozen=True)
class Compensator:
    """One choice of delay compensation: what it assumes and what it costs on the bus."""

    name: str
    source: str
    assumes: str
    frames_per_sample: int  # 8-byte classic CAN frames of the loop per sample
    reports_actuation: bool  # the actuator sends Actuated(k, delay) after every write

    @property
    def bytes_per_sample(self) -> int:
        return 8 * self.frames_per_sample


COMPENSATORS = {c.name: c for c in (
    Compensator("none", "the paper (models 1 and 2, eqs. 20-21)",
                "model 1: no delay; model 2: a constant fractional dead time, identified on line", 2, False),
    Compensator("buffered", "Luck & Ray, Automatica 26 (1990)",
                "shared time base; a fixed actuation instant t_k + d, 0 <= d < h, that covers the delays", 2, False),
    Compensator("measured", "Nilsson, Bernhardsson & Wittenmark, Automatica 34 (1998)",
                "shared time base; delays below a period, reported by the actuator; independent from sample to "
                "sample", 3, True),
    Compensator("lqg", "Nilsson, Real-Time Control Systems with Delays, Lund (1998), chs. 5-6",
                "the nominal plant and the delay distribution (i.i.d., below a period) known to the designer; "
                "shared time base; each applied delay reported by the actuator (canloop.nodes.lqg)", 3, True),
)}


def measured_regressor(y_past: Sequence[float], u_past: Sequence[float], tau_past: Sequence[float], h: float,
                       degree: int = BASIS_DEGREE, n_a: int = N_A) -> list[float]:
    """phi(k) of the delay-dependent model (module docstring) from y_past = [y(k-1) .. y(k-n)], u_past = [u(k-1)
    .. u(k-n-1)] and tau_past = [tau_(k-1) .. tau_(k-n)]: y(k) = phi(k)^T theta (n = ``n_a``). On lanes
    (:mod:`canloop.lanes`): each past value a float, or an array of N experiments'."""
    phi = list(y_past[:n_a]) + list(u_past[:n_a])
    for m in range(n_a):
        du = u_past[m + 1] - u_past[m]  # u(k-m-2) - u(k-m-1)
        phi += [v * du for v in basis(tau_past[m] / h, degree)]
    return phi


def expected_model(theta: Sequence[float], moments: Sequence[float], degree: int = BASIS_DEGREE,
                   n_a: int = N_A) -> list[float]:
    """[a_1..a_n, b_1..b_(n+1)] (eq. 21 order) of the delay-dependent estimate ``theta`` with the numerator
    E[B(tau)]: b_i = b0_i - E[d_i] + E[d_(i-1)], E[d_m] = sum_j p_(m,j) E[s^j], ``moments`` = E[s^j]
    (:func:`canloop.plant.delay_dependence.numerator`). On lanes."""
    th = list(theta)
    d = [dot(th[2 * n_a + i * degree: 2 * n_a + (i + 1) * degree], moments) for i in range(n_a)]
    return th[:n_a] + numerator(th[n_a: 2 * n_a], d)


def fold_delay(weight, sums, tau, h: float, forgetting, degree: int = BASIS_DEGREE):
    """One reported delay tau folded into the exponentially forgotten moments' weight and sums, on lanes: the
    weight lambda w + 1, each sum lambda s_j + (tau / h)^j. Returns (weight, sums)."""
    return forgetting * weight + 1.0, [forgetting * v + b for v, b in zip(sums, basis(tau / h, degree))]


def moments_of(weight, sums) -> list:
    """E[s^j] = sums / weight, 0 where no delay is folded in yet (weight 0), on lanes."""
    folded = weight != 0.0
    return [select(folded, v / select(folded, weight, 1.0), 0.0) for v in sums]


def delay_moments(delays_s: Sequence[float], h: float, forgetting: float, degree: int = BASIS_DEGREE) -> list[float]:
    """E[s^j], s = tau / h, over delays in the order they were reported, exponentially forgotten (the newest
    weighs 1, the one before lambda, ...): what the controller holds after folding them in."""
    weight, sums = 0.0, [0.0] * degree
    for tau in delays_s:
        weight, sums = fold_delay(weight, sums, float(tau), h, forgetting, degree)
    return moments_of(weight, sums)


class BufferedActuator(Actuator):
    """Holds u(k) until t_k + max(d, tau_k): the fixed actuation instant t_k + d unless the frame comes later
    (then on arrival, counted as ``buffer_late``, as every rule of :class:`Actuator` still applies)."""

    def __init__(self, delays_s: Sequence[float], h: float, hold_s: float, **kwargs: Any):
        super().__init__(delays_s, h, **kwargs)
        self.hold_s = float(hold_s)

    def due_delay(self, k: int) -> float:
        return max(self.hold_s, self.tau(k))

    def on_control(self, t_arrival: float, c: Control) -> Actuation | None:
        a = super().on_control(t_arrival, c)
        if a is not None and a.t_apply > self.t0 + c.k * self.h + self.hold_s:
            self.events["buffer_late"] += 1
        return a


class ReportingActuator(Actuator):
    """The paper's actuator, which also reports each write: ``Actuated(k, t - t_k)`` (quantised as the frame
    carries it, ``quantise``): :meth:`Actuator.report`."""

    def __init__(self, delays_s: Sequence[float], h: float, quantise: Callable[[float], float] | None = None,
                 **kwargs: Any):
        super().__init__(delays_s, h, report=quantise or float, **kwargs)


class MeasuredDelayEstimator(Estimator):
    """The estimator of the ``measured`` compensator (module docstring): an RLS on the delay-dependent model, one
    sample behind the measurements, fed the delays the actuator reports (:meth:`on_delay`, folded into the delay
    distribution's moments by :meth:`fold`); its design model is E[B(tau)] (:func:`expected_model`).

    ``theta0``: theta(0), all of this model's parameters; ``h``: the sampling period (s = tau / h).
    """

    def __init__(self, settings: RLSSettings, theta0: Sequence[float], h: float, order: int = N_A,
                 degree: int = BASIS_DEGREE, events=None):
        # model 2's identifier from the delay-free part of theta(0) [a, b0] (b_(n+1) = 0), then this model's
        # theta(0), P(0)
        super().__init__(2, replace(settings, theta0=tuple(float(v) for v in theta0[: 2 * order])), order, None,
                         events)
        self.h = float(h)
        self.degree = int(degree)
        n_params = 2 * self.n_a + self.n_a * self.degree
        self.rls.theta = [float(v) for v in theta0]
        self.rls.P = np.eye(n_params) * settings.p0
        self.forgetting = settings.forgetting
        self.delays: dict[int, float] = {}  # k -> tau_k reported (seconds), the last few samples
        self._folded = -1  # the delays of samples <= this one are in the moments
        self._weight = 0.0
        self._sums = [0.0] * self.degree
        self._pending: tuple[int, float, tuple[float, ...], tuple[float, ...]] | None = None

    def on_delay(self, k: int, tau: float) -> None:
        """u(k) was written at t_k + tau (seconds), as the actuator reported."""
        if not (math.isfinite(tau) and 0.0 <= tau < self.h):
            self.events["delay_report_outside_period"] += 1
            return
        if k in self.delays or k <= self._folded:
            self.events["delay_report_late_or_repeated"] += 1
            return
        self.delays[k] = tau

    def _delay(self, k: int) -> float | None:
        """tau_k, 0 before the experiment (the plant was at rest: its input differences are 0 anyway)."""
        return 0.0 if k < 0 else self.delays.get(k)

    @property
    def delay_moments(self) -> list[float]:
        """E[s^j], j = 1 .. degree, s = tau / h, over the delays folded in so far (0 before the first)."""
        return moments_of(self._weight, self._sums)

    def fold(self, upto: int) -> None:
        """Fold the delays of the samples up to ``upto`` into the moments (``delay_unreported`` for a missing one)."""
        lam = self.forgetting
        for j in range(self._folded + 1, upto + 1):
            tau = self.delays.get(j)
            if tau is None:
                self.events["delay_unreported"] += 1
                continue
            self._weight, self._sums = fold_delay(self._weight, self._sums, tau, self.h, lam, self.degree)
        self._folded = max(self._folded, upto)
        for j in [j for j in self.delays if j < upto - max(4, self.n_a + 2)]:  # the identifier needs the last n + 1
            del self.delays[j]

    def restart(self) -> None:
        """A restarted node identifies nothing from the sample kept before the restart."""
        self._pending = None

    def prepare(self, history: LoopHistory) -> None:
        """Nothing: this estimator's regressor (the measured delays') is not the history's."""

    def identify(self, k: int, y: float, history: LoopHistory) -> float:
        """Identify y(k-1) (one sample behind: the module docstring), keep sample k's regressor for the next."""
        n_a = self.n_a
        previous, self._pending = self._pending, (k, y, history.y[:n_a], history.u[:n_a + 1])
        if previous is None or previous[0] != k - 1:
            return float("nan")
        j, y_j, ys, us = previous
        taus = [self._delay(j - 1 - m) for m in range(n_a)]
        if any(tau is None for tau in taus):
            self.events["identification_skipped"] += 1
            return float("nan")
        return self.rls.update(measured_regressor(ys, us, taus, self.h, self.degree, n_a), y_j)

    def design_model(self) -> list[float]:
        """The model of E[B(tau)] the design solves for (:func:`expected_model`)."""
        return expected_model(self.rls.theta_list(), self.delay_moments, self.degree, self.n_a)

    def predict(self, history: LoopHistory) -> float:
        """Eq. 21 with the design's model (the expected numerator) over the history held now."""
        th = self.design_model()
        y_past = history.y
        phi = y_past[:self.n_a] + history.u[:len(th) - self.n_a]
        y_hat = math.fsum(p * t for p, t in zip(phi, th))
        return y_hat if math.isfinite(y_hat) else y_past[0]


class MeasuredDelayController(AdaptiveController):
    """The adaptive controller of the ``measured`` compensator (module docstring): model 2's control law and
    design (eq. 23), its estimator a :class:`MeasuredDelayEstimator`, the delays from ``on_actuated``.

    ``nominal``: the nominal plant's parameters of this model (:func:`canloop.plant.delay_dependence.
    measured_parameters`), theta(0) unless ``settings.rls.theta0`` holds all of them; a theta0 of model 1 or 2
    (4 or 5 values, the delay-free plant) gives a_1, a_2, b0_1, b0_2 and the p's are the nominal ones (the
    designer knows the plant, hence how its numerator depends on the delay, not the delays).
    """

    def __init__(self, settings: ControllerSettings, reference: Callable[[float], float], nominal: Sequence[float],
                 degree: int = BASIS_DEGREE):
        if settings.model != 2:
            raise ValueError("the measured-delay controller has model 2's structure (eq. 21, 23); model must be 2")
        n_a = int(settings.order)
        n_params = 2 * n_a + n_a * int(degree)
        nominal = [float(v) for v in nominal]
        if len(nominal) != n_params:
            raise ValueError(f"nominal parameters: {len(nominal)} values, the model has {n_params}")
        given = settings.rls.theta0
        if given is not None and len(given) == n_params:
            theta0 = [float(v) for v in given]
        elif given is not None:
            theta0 = [float(v) for v in given[: 2 * n_a]] + nominal[2 * n_a:]
        else:
            theta0 = nominal
        super().__init__(settings, reference,
                         MeasuredDelayEstimator(settings.rls, theta0, settings.design.h, n_a, degree))

    @property
    def degree(self) -> int:
        return self.estimator.degree

    @property
    def delays(self) -> dict[int, float]:
        """k -> tau_k reported (seconds), the last few samples."""
        return self.estimator.delays

    @property
    def delay_moments(self) -> list[float]:
        """E[s^j], j = 1 .. degree, s = tau / h, over the delays folded in so far (0 before the first)."""
        return self.estimator.delay_moments

    def on_actuated(self, report: Actuated) -> None:
        """u(k) was written at t_k + delay_s (the ``Actuated`` frame): an acknowledgement too, with
        ``settings.acknowledged``, and a delay for the estimator."""
        super().on_actuated(report)
        self.estimator.on_delay(report.k, float(report.delay_s))

    def on_measurement(self, m):
        if self.last_k is None or m.k > self.last_k:
            self.estimator.fold(m.k - 2)
        return super().on_measurement(m)
