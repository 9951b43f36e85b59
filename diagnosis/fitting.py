"""Least squares with the initial state, one-parameter searches and profile intervals, the fit measures.

Contract: :func:`fit_linear` is numpy's ``lstsq`` (minimum norm, its cut-off) with the unscaled covariance of
``pinv``; :class:`Projector` gives the same residual sums of squares for many bases without refitting;
:func:`scalar_search` minimises on a grid, then by golden section; :func:`profile_interval` bisects to the
threshold on both sides; :func:`nrmse_fit_pct` is MATLAB's ``compare`` fit; :func:`one_step_prediction` the ARX
predictor of eqs. 20-21 around a simulated output. Plain numpy: nothing here knows a cause.

May import: numpy. Imported by: the diagnosis's models, searches and selection.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass
class LinearFit:
    coef: np.ndarray
    yhat: np.ndarray  # over all samples
    rss: float  # over the fitted samples
    cov_unscaled: np.ndarray  # (X^T X)^-1 on the fitted samples
    dof: int


def fit_linear(y: np.ndarray, base: np.ndarray, cols: list[np.ndarray], mask: np.ndarray | None = None) -> LinearFit:
    """y ~ base + sum c_i cols_i by least squares on the masked samples; prediction on all samples.

    One SVD of the (column-scaled) regressors gives both the minimum-norm solution (numpy's ``lstsq`` cut-off,
    eps max(m, k) times the largest singular value) and the unscaled covariance pinv(X^T X) (pinv's cut-off:
    eigenvalues of X^T X below 1e-15 times the largest dropped)."""
    X = np.column_stack(cols) if cols else np.zeros((len(y), 0))
    m = slice(None) if mask is None else mask
    target = (y - base)[m]
    Xm = X[m]
    if Xm.shape[1]:
        # scale columns for conditioning
        scale = np.sqrt(np.sum(Xm**2, axis=0))
        scale[scale == 0] = 1.0
        Xs = Xm / scale
        try:
            U, sv, Vt = np.linalg.svd(Xs, full_matrices=False)
        except np.linalg.LinAlgError:  # pragma: no cover
            k = X.shape[1]
            return LinearFit(np.full(k, np.nan), np.full(len(y), np.nan), math.nan, np.full((k, k), np.nan), 0)
        smax = float(sv[0]) if sv.size else 0.0
        keep_ls = sv > np.finfo(float).eps * max(Xs.shape) * smax
        inv_ls = np.divide(1.0, sv, out=np.zeros_like(sv), where=keep_ls)
        coef = (Vt.T @ (inv_ls * (U.T @ target))) / scale
        keep_pi = sv**2 > 1e-15 * smax**2
        inv_pi = np.divide(1.0, sv, out=np.zeros_like(sv), where=keep_pi)
        cov = ((Vt.T * inv_pi**2) @ Vt) / np.outer(scale, scale)
    else:
        coef = np.zeros(0)
        cov = np.zeros((0, 0))
    yhat = base + X @ coef
    rss = float(np.sum((y - yhat)[m] ** 2))
    return LinearFit(coef, yhat, rss, cov, int(np.size(target) - X.shape[1]))


class Projector:
    """The residual sum of squares of ``fit_linear(y, base, cols, mask)`` for many bases (and optionally one more
    column each), without refitting: the masked, scaled columns' left singular vectors U (same cut-off as
    ``lstsq``) are computed once; the residual of r is r - U U^T r. For the grid searches, where only the base
    (a simulation with a trial parameter) or one extra column (a trial load-step time) changes."""

    def __init__(self, y: np.ndarray, cols: list[np.ndarray], mask: np.ndarray | None = None):
        self.y = y
        self.mask = slice(None) if mask is None else mask
        X = np.column_stack(cols) if cols else np.zeros((len(y), 0))
        Xm = X[self.mask]
        if Xm.shape[1]:
            scale = np.sqrt(np.sum(Xm**2, axis=0))
            scale[scale == 0] = 1.0
            U, sv, _ = np.linalg.svd(Xm / scale, full_matrices=False)
            self.U = U[:, sv > np.finfo(float).eps * max(Xm.shape) * (float(sv[0]) if sv.size else 0.0)]
        else:
            self.U = np.zeros((Xm.shape[0], 0))

    def _residual(self, R: np.ndarray) -> np.ndarray:
        return R - self.U @ (self.U.T @ R)

    def rss(self, base: np.ndarray) -> float:
        r = self._residual((self.y - base)[self.mask])
        return float(r @ r)

    def rss_many(self, bases: np.ndarray) -> np.ndarray:
        """rss for each column of ``bases`` (n x G)."""
        R = self._residual((self.y[:, None] - bases)[self.mask])
        return np.sum(R * R, axis=0)

    def rss_extra_column(self, base: np.ndarray, extra: np.ndarray) -> np.ndarray:
        """rss with each column of ``extra`` (n x G, or n) fitted too, besides ``cols``."""
        r = self._residual((self.y - base)[self.mask])
        E = np.asarray(extra)[self.mask]
        E = E if E.ndim == 2 else E[:, None]
        raw = np.sum(E * E, axis=0)
        E = self._residual(E)
        cc = np.sum(E * E, axis=0)
        # a column zero on the masked samples, or inside span(cols) to rounding, adds nothing (as in lstsq)
        ok = (raw > 0) & (cc > (np.finfo(float).eps * len(r)) ** 2 * raw)
        rc = E.T @ r
        return float(r @ r) - np.divide(rc * rc, cc, out=np.zeros_like(cc), where=ok)


def scalar_search(fun, grid: np.ndarray, refine: int = 12, fun_many=None) -> tuple[float, float, dict[float, float]]:
    """Minimise a 1-D function of a parameter: grid, then golden-section search around the best grid point.

    ``fun_many``, when given, evaluates the same function on the whole grid at once (array in, array out).
    Returns (argmin, min, all evaluations) so that a profile-likelihood interval can be read off.
    """
    evals: dict[float, float] = {}

    def f(x: float) -> float:
        x = float(x)
        if x not in evals:
            evals[x] = float(fun(x))
        return evals[x]

    grid = np.unique(np.asarray(grid, float))
    if fun_many is not None:
        vals = np.asarray(fun_many(grid), float)
        evals.update(zip(grid.tolist(), vals.tolist()))
    else:
        vals = np.array([f(x) for x in grid])
    i = int(np.argmin(vals))
    lo = grid[max(i - 1, 0)]
    hi = grid[min(i + 1, len(grid) - 1)]
    g = (math.sqrt(5) - 1) / 2
    a, b = lo, hi
    if b > a:
        c, d = b - g * (b - a), a + g * (b - a)
        fc, fd = f(c), f(d)
        for _ in range(refine):
            if fc < fd:
                b, d, fd = d, c, fc
                c = b - g * (b - a)
                fc = f(c)
            else:
                a, c, fc = c, d, fd
                d = a + g * (b - a)
                fd = f(d)
    best = min(evals, key=evals.get)
    return best, evals[best], evals


def profile_interval(fun, best: float, fmin: float, threshold: float, lower: float, upper: float,
                     start_step: float, bisections: int = 20) -> tuple[float, float]:
    """The interval around ``best`` where fun <= fmin + threshold (bisection on both sides)."""
    out = []
    for direction, bound in ((-1.0, lower), (1.0, upper)):
        step = start_step
        inside = best
        outside = None
        for _ in range(40):
            x = best + direction * step
            if (direction < 0 and x <= bound) or (direction > 0 and x >= bound):
                x = bound
                if fun(x) <= fmin + threshold:
                    inside = x
                    outside = None
                    break
                outside = x
                break
            if fun(x) <= fmin + threshold:
                inside = x
                step *= 2
            else:
                outside = x
                break
        if outside is not None:
            for _ in range(bisections):
                mid = 0.5 * (inside + outside)
                if fun(mid) <= fmin + threshold:
                    inside = mid
                else:
                    outside = mid
        out.append(inside)
    return out[0], out[1]


def nrmse_fit_pct(y: np.ndarray, yhat: np.ndarray) -> float:
    """100 (1 - ||y - yhat|| / ||y - mean(y)||): MATLAB's ``compare`` fit."""
    den = float(np.linalg.norm(y - np.mean(y)))
    if den == 0:
        return float("nan")
    return 100.0 * (1.0 - float(np.linalg.norm(y - yhat)) / den)


def one_step_prediction(a: np.ndarray, y: np.ndarray, ysim: np.ndarray) -> np.ndarray:
    """The ARX one-step predictor of eqs. 20-21 around a model's simulated output:

    yhat(k|k-1) = ysim(k) + sum_i a_i (y(k-i) - ysim(k-i)), which is exactly a_1 y(k-1) + ... + B w(k-1) when
    ysim follows y(k) = a_1 y(k-1) + ... + B w, and extends to the nonlinear and time-varying extensions.
    """
    e = y - ysim
    pred = ysim.copy()
    for i, ai in enumerate(a, start=1):
        pred[i:] += ai * e[:-i]
    return pred
