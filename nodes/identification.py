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
from operator import is_, mul

import numpy as np

from canloop import paper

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
        """One RLS step; returns the a-priori prediction error y(k) - phi^T theta(k-1).

        K = P phi / (lambda + phi^T P phi), theta += K e, P = (P - K phi^T P) / lambda. Written on plain floats:
        for 4 or 5 parameters, numpy's per-call overhead costs more than the arithmetic. K and the next P do not
        depend on y(k): when :meth:`prepare` computed them for this phi and this P, they are taken from there
        (the same expressions on the same floats: the same bits), and only the error and theta are computed here.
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
        theta = self._theta
        err = y - sum(map(mul, phi, theta))
        self._theta = [t + g * err for t, g in zip(theta, K)]
        if clamped:
            self.windup_clamps += 1
        self._P = P_next
        self.updates += 1
        return err

    def _gain(self, phi: list[float]) -> tuple[list[float], list[list[float]], bool]:
        """The part of one step that y(k) does not enter: the gain K, the next P, and whether the bounded-trace
        forgetting held P at its bound."""
        lam = self.settings.forgetting
        P = self._P
        Pphi = [sum(map(mul, row, phi)) for row in P]
        denom = lam + sum(map(mul, phi, Pphi))
        K = [v / denom for v in Pphi]
        P = [[p - g * q for p, q in zip(row, Pphi)] for row, g in zip(P, K)]
        scale = 0.5 / lam  # the symmetrisation's 1/2 and the forgetting in one multiplication
        clamped = sum(row[i] for i, row in enumerate(P)) / lam > self.settings.trace_max
        if clamped:
            scale = 0.5  # bounded-trace forgetting: no 1/lambda while the trace is at its bound
        return K, [[scale * (a + b) for a, b in zip(row, col)] for row, col in zip(P, zip(*P))], clamped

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
        """Keep B(1) = b_1 + .. + b_nb within [low, high]: when an update has left it outside, move theta to the
        nearest point of the set in the metric of P^-1 (Goodwin & Sin, *Adaptive Filtering, Prediction and
        Control*, 1984, sec. 3.7; Astrom & Wittenmark, *Adaptive Control*, sec. 11.4): theta += P c (bound -
        c^T theta) / (c^T P c), c selecting the b's, so the directions the data have pinned down move least.
        Returns True when it projected."""
        n_a = self.n_a
        b_sum = math.fsum(self._theta[n_a:])
        if low <= b_sum <= high or not math.isfinite(b_sum):
            return False
        bound = low if b_sum < low else high
        Pc = [math.fsum(row[n_a:]) for row in self._P]  # P c
        cPc = math.fsum(Pc[n_a:])
        if not cPc > 0:
            return False
        step = (bound - b_sum) / cPc
        self._theta = [t + step * v for t, v in zip(self._theta, Pc)]
        return True


# -- the same maths over a stack of N experiments (a leading batch dimension) ------------------------------------

def ordered_sum(terms) -> np.ndarray:
    """terms[0] + terms[1] + ... elementwise, left to right: the order of Python's ``sum`` over one experiment's
    floats (``0 + x`` is x exactly), so a batch of one gives the scalar path's bits."""
    terms = list(terms)
    acc = terms[0]
    for t in terms[1:]:
        acc = acc + t
    return acc


def finite_rows(a: np.ndarray) -> np.ndarray:
    """``np.isfinite(a).all(axis=1)`` for a (N, p), column by column: the same booleans, without numpy's
    reduction over a short inner axis (which cost twice as much at N = 2000, p = 5)."""
    fin = np.isfinite(a[:, 0])
    for j in range(1, a.shape[1]):
        fin &= np.isfinite(a[:, j])
    return fin


def compensated_sum(values: np.ndarray) -> np.ndarray:
    """The sum over the last axis with Neumaier's compensation: ``math.fsum``'s correctly rounded sum for every
    case but ties of the last bit (what :meth:`RecursiveLeastSquares.project_gain` sums with ``fsum``)."""
    s = values[..., 0].copy()
    c = np.zeros_like(s)
    for j in range(1, values.shape[-1]):
        v = values[..., j]
        t = s + v
        c += np.where(np.abs(s) >= np.abs(v), (s - t) + v, (v - t) + s)
        s = t
    return s + c


def rls_update_batch(theta: np.ndarray, P: np.ndarray, phi: np.ndarray, y: np.ndarray, forgetting: np.ndarray,
                     trace_max: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`RecursiveLeastSquares.update` for N experiments at once, in place on ``theta`` (N, p) and ``P``
    (N, p, p), with phi (N, p), y, forgetting, trace_max (N,): the same operations in the same order (each sum
    left to right), so one row gives the scalar update's bits. Rows whose phi or y is not finite are left as they
    are (error NaN). Returns (a-priori errors, rows whose forgetting was suspended by the trace bound)."""
    p = theta.shape[1]
    ok = finite_rows(phi) & np.isfinite(y)
    lam = forgetting
    Pphi = ordered_sum(P[:, :, j] * phi[:, j, None] for j in range(p))
    denom = lam + ordered_sum(phi[:, j] * Pphi[:, j] for j in range(p))
    err = y - ordered_sum(phi[:, j] * theta[:, j] for j in range(p))
    K = Pphi / denom[:, None]
    new_theta = theta + K * err[:, None]
    Pn = P - K[:, :, None] * Pphi[:, None, :]
    clamped = ordered_sum(Pn[:, i, i] for i in range(p)) / lam > trace_max
    scale = np.where(clamped, 0.5, 0.5 / lam)
    Pn += np.swapaxes(Pn, 1, 2)  # Pn + Pn^T (numpy buffers the overlapping operand: the same values)
    if ok.all():  # written into theta and P directly: the same products, no temporaries
        theta[:] = new_theta
        np.multiply(scale[:, None, None], Pn, out=P)
        return err, clamped
    Pn *= scale[:, None, None]
    theta[ok] = new_theta[ok]
    P[ok] = Pn[ok]
    err = np.where(ok, err, np.nan)
    return err, clamped & ok


def project_gain_batch(theta: np.ndarray, P: np.ndarray, n_a: int, low: np.ndarray, high: np.ndarray,
                       sums: list | None = None) -> np.ndarray:
    """:meth:`RecursiveLeastSquares.project_gain` for N experiments, in place on ``theta``; ``low``/``high`` (N,)
    (NaN: no band). Returns the rows it projected. ``sums``: a list that gets the rows' B(1) (the compensated sum
    of b) when no row was projected, so that the design does not sum the same b again."""
    b_sum = compensated_sum(theta[:, n_a:])
    outside = np.isfinite(b_sum) & ((b_sum < low) | (b_sum > high))
    if not outside.any():
        if sums is not None:
            sums.append(b_sum)
        return outside
    bound = np.where(b_sum < low, low, high)
    Pc = compensated_sum(P[:, :, n_a:])
    cPc = compensated_sum(Pc[:, n_a:])
    move = outside & (cPc > 0)
    step = np.where(move, (bound - b_sum) / np.where(move, cPc, 1.0), 0.0)
    theta[move] = theta[move] + step[move, None] * Pc[move]
    return move
