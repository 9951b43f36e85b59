"""Recursive least squares with forgetting for the ARX models 1 and 2 (section 3.1, eqs. 19-21), for a plant of
any order n (``order``: n_a = n, n_b of :func:`n_b`).

Both models share A(q^-1) = 1 - a_1 q^-1 - ... - a_n q^-n and differ in the numerator:

- model 1 (eq. 20 for n = 2): phi(k) = [y(k-1) .. y(k-n), u(k-1) .. u(k-n)], theta = [a_1..a_n, b_1..b_n]
- model 2 (eq. 21 for n = 2): phi(k) = [y(k-1) .. y(k-n), u(k-1) .. u(k-n-1)], theta = [a_1..a_n, b_1..b_(n+1)]

so that y(k) = phi(k)^T theta. Model 2's extra coefficient is the fractional dead time's: eq. 18's numerator
C adj(qI - Phi) (Gamma_2 + Gamma_3 q^-1) has degree n in q^-1 after the one-sample shift, one more than eq. 10's.

Eq. 11 prints model 1 with a first-order denominator (1 - a_11 q^-1); we read that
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
from operator import is_

import numpy as np

from canloop import paper
from canloop.lanes import all_finite, any_lane, compensated_total, dot, is_finite, select, total


#: the paper's plant order (eq. 1); the default of every ``order`` argument
N_A = 2


def n_b(model: int, order: int = N_A) -> int:
    """Number of numerator coefficients: n for model 1 (eq. 20: 2), n + 1 for model 2 (eq. 21: 3)."""
    if model not in (1, 2):
        raise ValueError(f"model must be 1 or 2, not {model!r}")
    return order if model == 1 else order + 1


@dataclass
class RLSSettings:
    forgetting: float = paper.FORGETTING
    p0: float = 100.0  # P(0) = p0 I
    # theta(0). None: the nominal plant's exact parameters at tau = 0 (eq. 10; b_3 = 0 for model 2), i.e. the
    # identifier starts from what the designer knows of the plant and learns the delay's effect on line.
    theta0: tuple[float, ...] | None = None
    trace_max: float = 1e4

    def initial_theta(self, model: int, order: int = N_A) -> np.ndarray:
        """theta(0) for ``model`` on a plant of order ``order``: ``theta0``, or a model-1 estimate given to model 2
        (b_(n+1) = 0), or a model-2 estimate given to model 1 (b_(n+1) dropped)."""
        nb = n_b(model, order)
        if self.theta0 is None:
            if order != N_A:
                raise ValueError(f"theta0: no default for a plant of order {order} (the default is the paper's plant)")
            from canloop.plant.model import discrete_parameters, paper_plant

            return discrete_parameters(paper_plant(), paper.H_S, 0.0, nb)
        th = np.asarray(self.theta0, float)
        if th.size == order + nb:
            return th.copy()
        if th.size == 2 * order and nb == order + 1:  # a model-1 estimate given to model 2: b_(n+1) = 0
            return np.concatenate([th, [0.0]])
        if th.size == 2 * order + 1 and nb == order:  # a model-2 estimate given to model 1: b_(n+1) dropped
            return th[: 2 * order].copy()
        raise ValueError(f"theta0 has {th.size} values; model {model} of a plant of order {order} needs "
                         f"{order + nb}")


@dataclass
class RecursiveLeastSquares:
    """theta(k) = theta(k-1) + K(k) (y(k) - phi(k)^T theta(k-1)), with exponential forgetting lambda."""

    model: int
    settings: RLSSettings = field(default_factory=RLSSettings)
    order: int = N_A  # n, the plant's order: n_a = n

    def __post_init__(self) -> None:
        self.n_a = int(self.order)
        self.theta = self.settings.initial_theta(self.model, self.n_a)
        self.P = np.eye(self.theta.size) * self.settings.p0
        self.updates = 0
        self.windup_clamps = 0
        self._prepared: tuple | None = None  # (P, phi, gain) of :meth:`prepare`

    @property
    def n_params(self) -> int:
        return len(self._theta)

    def regressor(self, y_past: list[float], u_past: list[float]) -> list[float]:
        """phi(k) of eq. 20/21 from y_past = [y(k-1) .. y(k-n)] and u_past = [u(k-1), u(k-2), ...]."""
        nb = self.n_params - self.n_a
        return list(y_past[:self.n_a]) + list(u_past[:nb])

    def predict(self, phi) -> float:
        return math.fsum(float(p) * t for p, t in zip(phi, self._theta))

    def update(self, phi, y: float) -> float:
        """One RLS step (:func:`rls_gain`, :func:`rls_correct`); returns the a-priori prediction error
        y(k) - phi^T theta(k-1).

        On plain floats (lanes of one experiment: :mod:`canloop.lanes`): for 4 or 5 parameters, numpy's
        per-call overhead costs more than the arithmetic. K and the next P do not depend on y(k): when
        :meth:`prepare` computed them for this phi and this P, they are taken from there (the same expressions on
        the same floats: the same bits), and only the error and theta are computed here.
        """
        phi = [float(v) for v in phi]
        y = float(y)
        if not (all(map(math.isfinite, phi)) and math.isfinite(y)):
            return float("nan")
        prepared, self._prepared = self._prepared, None
        if (prepared is not None and prepared[0] is self._P and len(prepared[1]) == len(phi)
                and all(map(is_, prepared[1], phi))):
            K, P_next, clamped = prepared[2]
        else:
            K, P_next, clamped = self._gain(phi)
        self._theta, err = rls_correct(self._theta, K, phi, y)
        if clamped:
            self.windup_clamps += 1
        self._P = P_next
        self.updates += 1
        return err

    def _gain(self, phi: list[float]) -> tuple[list[float], list[list[float]], bool]:
        return rls_gain(self._P, phi, self.settings.forgetting, self.settings.trace_max)

    def prepare(self, phi) -> None:
        """Compute now the part of the next :meth:`update` that does not depend on its y: K and the next P for the
        regressor ``phi`` (the node processes call it after a Control frame is sent, so that the next sample's
        identification, on its critical path, is left with the error and theta). Used by the next update only
        when it gets the very same phi values (the same float objects) and P has not changed since; else that
        update computes them itself. Never changes a result."""
        phi = [float(v) for v in phi]
        if not all(map(math.isfinite, phi)):
            self._prepared = None
            return
        self._prepared = (self._P, phi, self._gain(phi))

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
        """Keep B(1) within [low, high] (:func:`gain_band`). Returns True when it projected."""
        theta, moved, _ = gain_band(self._theta, self._P, self.n_a, low, high)
        if moved:
            self._theta = theta
        return moved


# -- the maths, on lanes: one experiment's floats or N experiments' arrays (canloop.lanes) -----------------------------

def rls_gain(P, phi, forgetting, trace_max):
    """The part of an RLS step (eq. 19's estimator for the regressors of eqs. 20-21) that y(k) does not enter:
    K = P phi / (lambda + phi^T P phi) and the next P = (P - K phi^T P) / lambda, symmetrised ((P + P^T) / 2),
    with bounded-trace forgetting (no 1/lambda while trace(P - K phi^T P) / lambda exceeds ``trace_max``).

    On lanes: P a p x p nested sequence, phi p values, ``forgetting`` and ``trace_max`` one value each.
    Returns (K (p), the next P (p x p, exactly symmetric), whether the trace bound held P)."""
    Pphi = [dot(row, phi) for row in P]
    denom = forgetting + dot(phi, Pphi)
    K = [v / denom for v in Pphi]
    P = [[p - g * q for p, q in zip(row, Pphi)] for row, g in zip(P, K)]
    clamped = total(row[i] for i, row in enumerate(P)) / forgetting > trace_max
    scale = select(clamped, 0.5, 0.5 / forgetting)  # the symmetrisation's 1/2 and the forgetting in one product
    n = len(P)
    sym = [[None] * n for _ in range(n)]
    for i in range(n):
        for j in range(i, n):  # a + b == b + a exactly: the lower triangle is the upper one's values
            sym[i][j] = sym[j][i] = scale * (P[i][j] + P[j][i])
    return K, sym, clamped


def rls_correct(theta, K, phi, y):
    """theta(k) = theta(k-1) + K e with e = y(k) - phi^T theta(k-1), on lanes; returns (theta(k), e)."""
    err = y - dot(phi, theta)
    return [t + g * err for t, g in zip(theta, K)], err


def gain_band(theta, P, n_a: int, low, high):
    """Keep B(1) = b_1 + .. + b_nb within [low, high]: where an update has left it outside, move theta to the
    nearest point of the set in the metric of P^-1 (Goodwin & Sin, *Adaptive Filtering, Prediction and Control*,
    1984, sec. 3.7; Astrom & Wittenmark, *Adaptive Control*, sec. 11.4): theta += P c (bound - c^T theta) /
    (c^T P c), c selecting the b's, so the directions the data have pinned down move least. Each sum is
    :func:`canloop.lanes.compensated_total` (B(1) near zero is a difference of nearly equal terms).

    On lanes (a NaN bound: no band). Returns (theta, which lanes moved, B(1) before the projection)."""
    b_sum = compensated_total(theta[n_a:])
    outside = is_finite(b_sum) & ((b_sum < low) | (b_sum > high))
    if not any_lane(outside):
        return theta, outside, b_sum
    bound = select(b_sum < low, low, high)
    Pc = [compensated_total(row[n_a:]) for row in P]  # P c
    cPc = compensated_total(Pc[n_a:])
    move = outside & (cPc > 0)
    step = select(move, (bound - b_sum) / select(move, cPc, 1.0), 0.0)
    return [select(move, t + step * v, t) for t, v in zip(theta, Pc)], move, b_sum


def rls_update_batch(theta: np.ndarray, P: np.ndarray, phi, y: np.ndarray, forgetting: np.ndarray,
                     trace_max: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`RecursiveLeastSquares.update` for N experiments at once: :func:`rls_gain` and :func:`rls_correct`
    on lanes of N, in place on ``theta`` (p, N) and ``P`` (p, p, N) (lane-major: each lane contiguous), with phi p
    lanes (N,), y, forgetting, trace_max (N,). Rows whose phi or y is not finite are left as they are (error
    NaN). Returns (a-priori errors, rows whose forgetting was suspended by the trace bound)."""
    ok = all_finite(phi) & np.isfinite(y)
    K, P_next, clamped = rls_gain(P, phi, forgetting, trace_max)
    new_theta, err = rls_correct(theta, K, phi, y)
    if ok.all():
        theta[...] = new_theta
        P[...] = P_next
        return err, clamped
    np.copyto(theta, np.array(new_theta), where=ok)
    np.copyto(P, np.array(P_next), where=ok)
    return np.where(ok, err, np.nan), clamped & ok


def project_gain_batch(theta: np.ndarray, P: np.ndarray, n_a: int, low: np.ndarray, high: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`gain_band` for N experiments, in place on ``theta`` (p, N) with P (p, p, N); ``low``/``high`` (N,)
    (NaN: no band). Returns (the rows it projected, every row's B(1) before the projection)."""
    new_theta, moved, b_sum = gain_band(theta, P, n_a, low, high)
    if moved.any():
        theta[...] = new_theta
    return moved, b_sum
