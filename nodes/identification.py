"""Recursive least squares with forgetting for the ARX models 1 and 2 (section 3.1, eqs. 19-21).

Both models share A(q^-1) = 1 - a_1 q^-1 - a_2 q^-2 and differ in the numerator:

- model 1, regressor of eq. 20: phi(k) = [y(k-1), y(k-2), u(k-1), u(k-2)],        theta = [a_1, a_2, b_1, b_2]
- model 2, regressor of eq. 21: phi(k) = [y(k-1), y(k-2), u(k-1), u(k-2), u(k-3)], theta = [a_1, a_2, b_1, b_2, b_3]

so that y(k) = phi(k)^T theta. Eq. 11 prints model 1 with a first-order denominator (1 - a_11 q^-1); we read that
as a misprint: the plant is second order, eq. 10 gives a second-order denominator, eq. 20 regresses on y(k-2),
and the control law of eq. 22 has s_2 y(k-2), which only a second-order A produces. Model 1 is therefore eq. 19's
denominator with eq. 11's two-term numerator.

Guards for what real runs hit: the covariance P grows as lambda^-k when the data carry no excitation (covariance
wind-up); the forgetting is suspended while trace(P) exceeds ``trace_max`` (bounded-trace forgetting), so P stays
bounded through long constant stretches. Non-finite data are refused without touching the estimate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from operator import mul

import numpy as np

from canloop import paper

N_A = 2


def n_b(model: int) -> int:
    """Number of numerator coefficients: 2 for model 1 (eq. 20), 3 for model 2 (eq. 21)."""
    if model not in (1, 2):
        raise ValueError(f"model must be 1 or 2, not {model!r}")
    return 2 if model == 1 else 3


@dataclass
class RLSSettings:
    forgetting: float = paper.FORGETTING
    p0: float = 100.0  # P(0) = p0 I
    # theta(0). None: the nominal plant's exact parameters at tau = 0 (eq. 10; b_3 = 0 for model 2), i.e. the
    # identifier starts from what the designer knows of the plant and learns the delay's effect on line.
    theta0: tuple[float, ...] | None = None
    trace_max: float = 1e4

    def initial_theta(self, model: int) -> np.ndarray:
        nb = n_b(model)
        if self.theta0 is None:
            from canloop.plant.model import discrete_parameters, paper_plant

            return discrete_parameters(paper_plant(), paper.H_S, 0.0, nb)
        th = np.asarray(self.theta0, float)
        if th.size == N_A + nb:
            return th.copy()
        if th.size == N_A + 2 and nb == 3:  # a model-1 estimate given to model 2: b_3 = 0
            return np.concatenate([th, [0.0]])
        if th.size == N_A + 3 and nb == 2:  # a model-2 estimate given to model 1: b_3 dropped
            return th[: N_A + 2].copy()
        raise ValueError(f"theta0 has {th.size} values; model {model} needs {N_A + nb}")


@dataclass
class RecursiveLeastSquares:
    """theta(k) = theta(k-1) + K(k) (y(k) - phi(k)^T theta(k-1)), with exponential forgetting lambda."""

    model: int
    settings: RLSSettings = field(default_factory=RLSSettings)

    def __post_init__(self) -> None:
        self.theta = self.settings.initial_theta(self.model)
        self.P = np.eye(self.theta.size) * self.settings.p0
        self.updates = 0
        self.windup_clamps = 0

    @property
    def n_params(self) -> int:
        return len(self._theta)

    def regressor(self, y_past: list[float], u_past: list[float]) -> list[float]:
        """phi(k) of eq. 20/21 from y_past = [y(k-1), y(k-2)] and u_past = [u(k-1), u(k-2), ...]."""
        nb = self.n_params - N_A
        return list(y_past[:N_A]) + list(u_past[:nb])

    def predict(self, phi) -> float:
        return math.fsum(float(p) * t for p, t in zip(phi, self._theta))

    def update(self, phi, y: float) -> float:
        """One RLS step; returns the a-priori prediction error y(k) - phi^T theta(k-1).

        K = P phi / (lambda + phi^T P phi), theta += K e, P = (P - K phi^T P) / lambda. Written on plain floats:
        for 4 or 5 parameters, numpy's per-call overhead costs more than the arithmetic.
        """
        phi = [float(v) for v in phi]
        y = float(y)
        if not (all(map(math.isfinite, phi)) and math.isfinite(y)):
            return float("nan")
        lam = self.settings.forgetting
        P = self._P
        Pphi = [sum(map(mul, row, phi)) for row in P]
        denom = lam + sum(map(mul, phi, Pphi))
        theta = self._theta
        err = y - sum(map(mul, phi, theta))
        K = [v / denom for v in Pphi]
        self._theta = [t + g * err for t, g in zip(theta, K)]
        P = [[p - g * q for p, q in zip(row, Pphi)] for row, g in zip(P, K)]
        scale = 0.5 / lam  # the symmetrisation's 1/2 and the forgetting in one multiplication
        if sum(row[i] for i, row in enumerate(P)) / lam > self.settings.trace_max:
            scale = 0.5  # bounded-trace forgetting: no 1/lambda while the trace is at its bound
            self.windup_clamps += 1
        self._P = [[scale * (a + b) for a, b in zip(row, col)] for row, col in zip(P, zip(*P))]
        self.updates += 1
        return err

    @property
    def theta(self) -> np.ndarray:
        return np.array(self._theta)

    @theta.setter
    def theta(self, value) -> None:
        self._theta = [float(v) for v in value]

    @property
    def P(self) -> np.ndarray:
        return np.array(self._P)

    @P.setter
    def P(self, value) -> None:
        self._P = [[float(v) for v in row] for row in np.asarray(value)]

    def theta_list(self) -> list[float]:
        return list(self._theta)

    def project_gain(self, low: float, high: float) -> bool:
        """Keep B(1) = b_1 + .. + b_nb within [low, high]: when an update has left it outside, move theta to the
        nearest point of the set in the metric of P^-1 (Goodwin & Sin, *Adaptive Filtering, Prediction and
        Control*, 1984, sec. 3.7; Astrom & Wittenmark, *Adaptive Control*, sec. 11.4): theta += P c (bound -
        c^T theta) / (c^T P c), c selecting the b's, so the directions the data have pinned down move least.
        Returns True when it projected."""
        b_sum = math.fsum(self._theta[N_A:])
        if low <= b_sum <= high or not math.isfinite(b_sum):
            return False
        bound = low if b_sum < low else high
        Pc = [math.fsum(row[N_A:]) for row in self._P]  # P c
        cPc = math.fsum(Pc[N_A:])
        if not cPc > 0:
            return False
        step = (bound - b_sum) / cPc
        self._theta = [t + step * v for t, v in zip(self._theta, Pc)]
        return True
