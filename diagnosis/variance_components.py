"""A delay varying inside a period, without t_act: the variance-components likelihood.

With tau_k varying inside a period, the input switches from u(k-1) to u(k) at t_k + tau_k (eqs. 12-17). The
output at t_i is y_i = sum_j (u_j - u_{j-1}) S(t_i - t_j - tau_j) + v_i (S the step response). Linearised around
the mean delay tau_bar:

    y_i = ybar_i(tau_bar) + sum_{j < i} J_ij (tau_j - tau_bar) + v_i,   J_ij = -(u_j - u_{j-1}) g(t_i - t_j - tau_bar)

(g = S' the impulse response, :func:`delay_jacobian`). Two things follow. (1) The mean delay moves the
deterministic part ybar: it is identified like a constant dead time, from the timing of the response to every
input change. (2) The sample-to-sample variation enters only through the random term, whose covariance
sigma^2 J J^T grows with the input's changes (u_j - u_{j-1})^2: after large input changes the residual is larger
than the noise, after small ones it is not. With tau_j independent, the residual is
N(0, sigma_v^2 I + sigma^2 J J^T), a variance-components model whose likelihood :func:`random_effects_loglik`
maximises over (sigma_v, sigma) after fitting tau_bar, the model's linear coefficients (a gain, a bias, the
initial state) fitted with that covariance (generalised least squares) at each sigma; sigma = 0 is the
constant-delay model, so the comparison is nested. Individual tau_k are not identifiable unless |u_k - u_{k-1}|
is large against the noise (one equation per unknown), which is why model 2's extra coefficient (eq. 19, b_23)
per window or a per-sample Gamma_2/Gamma_3 mixture is ill-posed in the quiet parts of a record; the mean and the
standard deviation of the delay are. In closed loop, row i of J uses u up to t_{i-1} only, so the batch Gaussian
likelihood equals the product of the one-step conditionals (the regressors are predetermined), and the model stays
valid with the controller in the loop. What the data cannot tell is the *shape* of the delay distribution beyond
its first two moments; the standard deviation is the one of tau_k restricted to the samples where the input
changed.

A delay in [0, h] with mean m varies at most by :func:`sigma_bound`; a fit at that bound (:func:`at_sigma_bound`)
shows no delay varying inside the period.

May import: numpy, :mod:`.causes`. Imported by: :mod:`.model`, :mod:`.intervals`, the selection.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import math

import numpy as np

from .causes import CHI2_1

if TYPE_CHECKING:  # annotations only: .model imports this module
    from .model import Context, Evaluation


def delay_jacobian(ctx: Context, tau_bar: float, du: np.ndarray | None = None) -> np.ndarray:
    """J_ij = -(u_j - u_{j-1}) g(t_i - t_j - tau_bar) for t_i - t_j > tau_bar. On the grid t_i - t_j = (i - j) h,
    so J is a lower-triangular Toeplitz matrix times diag(du): g is evaluated on n lags, not n^2. ``du``: the
    plant input's changes (default: the recorded u's)."""
    n, h = ctx.n, ctx.plant.h
    if du is None:
        du = np.diff(np.concatenate([[0.0], ctx.u]))
    lag = np.arange(n) * h - tau_bar
    g = ctx.plant.impulse(lag) * (lag > 0)
    diff = np.subtract.outer(np.arange(n), np.arange(n))
    return -np.where(diff >= 0, g[np.maximum(diff, 0)], 0.0) * du[None, :]


def _spectrum(Jw: np.ndarray, ew: np.ndarray, Xw: np.ndarray) -> tuple:
    """The window's coordinates in the eigenvectors of Jw Jw^T: (its eigenvalues s >= 0, the coordinates c of ew,
    those C of the columns of Xw, and the rest: (e'e, X'e, X'X) of the part of the window outside them, or zeros).

    Only the columns of Jw that are not zero (the samples where the input changed) count: with r of them, the
    thin SVD of the n x r block gives the r eigenvalues that can be non-zero, and the other n - r eigenvalues are
    0, their part of e and X taken together as the rest (every function of the spectrum used here weighs those
    coordinates alike). Open-loop staircases change the input at a few samples in ten; closed-loop inputs change at
    every sample, and the n x n eigen-decomposition is used."""
    nz = np.flatnonzero(np.any(Jw != 0.0, axis=0))
    rows, k = Jw.shape[0], Xw.shape[1]
    if nz.size < 0.6 * rows:
        if nz.size == 0:
            return np.zeros(0), np.zeros(0), np.zeros((0, k)), (float(ew @ ew), Xw.T @ ew, Xw.T @ Xw)
        U, sv, _ = np.linalg.svd(Jw[:, nz], full_matrices=False)
        c, C = U.T @ ew, U.T @ Xw
        return sv**2, c, C, (float(ew @ ew - c @ c), Xw.T @ ew - C.T @ c, Xw.T @ Xw - C.T @ C)
    s, Q = np.linalg.eigh(Jw @ Jw.T)
    return np.maximum(s, 0.0), Q.T @ ew, Q.T @ Xw, (0.0, np.zeros(k), np.zeros((k, k)))


def random_effects_loglik(e: np.ndarray, J: np.ndarray, X: np.ndarray | None = None, window: int = 400,
                          sigma_max: float = math.inf):
    """max over (sigma_v, sigma <= sigma_max) and the linear coefficients b of log N(e - X b; 0, sigma_v^2 I +
    sigma^2 J J^T); returns (loglik, sigma, sigma_v, profile, loglik at sigma_max) where profile is an array of
    (sigma, log likelihood maximised over sigma_v and b) rows. ``e``: the residual of a least-squares fit of the
    linear coefficients on the columns of ``X`` (none: nothing fitted); at each sigma they are fitted again by
    generalised least squares, with the covariance, so that the likelihood is the model's, maximised over all its
    parameters: taken at the least-squares residual, a free coefficient that takes up some of the delay's
    variation there (a gain, beside a varying delay) would count as a better fit of the covariance. Long records
    are cut into windows (the coupling across a window edge is one plant settling time, ignored).

    With J J^T = Q diag(s) Q^T and lambda = sigma^2 / sigma_v^2, the likelihood is a function of lambda alone once
    sigma_v^2 and b are profiled out: with weights 1 / (1 + lambda s), b by weighted least squares on the rotated
    coordinates and sigma_v^2 = sum (Q^T (e - X b))^2 / (1 + lambda s) / m."""
    n = e.size
    if X is None or X.shape[1] == 0:
        X = np.zeros((n, 0))
    else:
        # an orthonormal basis of the columns' span (the residual depends on the span alone): the weighted cross
        # products below are then well conditioned, the initial state's columns and a bias nearly collinear or not
        Ux, sx, _ = np.linalg.svd(X, full_matrices=False)
        X = Ux[:, sx > 1e-10 * sx[0]] if sx[0] > 0 else np.zeros((n, 0))
    k = X.shape[1]
    parts = []
    for i0 in range(0, n, window):
        i1 = min(n, i0 + window)
        if i1 - i0 < 10:
            continue
        parts.append(_spectrum(J[i0:i1, :], e[i0:i1], X[i0:i1]))
    s_all = np.concatenate([p[0] for p in parts])
    c_all = np.concatenate([p[1] for p in parts])
    C_all = np.concatenate([p[2] for p in parts])
    rest_ee = sum(p[3][0] for p in parts)
    rest_xe = sum(p[3][1] for p in parts)
    rest_xx = sum(p[3][2] for p in parts)
    cc, Cc = c_all**2, C_all * c_all[:, None]
    CC = (C_all[:, :, None] * C_all[:, None, :]).reshape(C_all.shape[0], k * k)
    m = sum(min(n, i0 + window) - i0 for i0 in range(0, n, window) if min(n, i0 + window) - i0 >= 10)
    s_mean = float(np.sum(s_all)) / m

    def sv2_lambdas(lams: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(sigma_v^2, the weights' log determinant term sum log(1 + lambda s)) at each lambda."""
        d = 1.0 + lams[:, None] * s_all[None, :]
        wts = 1.0 / d
        rss = wts @ cc + rest_ee
        if k:
            xe = wts @ Cc + rest_xe
            xx = (wts @ CC).reshape(-1, k, k) + rest_xx
            b = np.linalg.solve(xx, xe[:, :, None])[:, :, 0]
            rss = rss - np.einsum("li,li->l", b, xe)
        return np.maximum(rss, 1e-300) / m, np.sum(np.log(d), axis=1)

    def ll_lambdas(lams: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        sv2, logdet = sv2_lambdas(lams)
        return -0.5 * (m * np.log(2 * math.pi * sv2) + logdet + m), sv2

    def ll_lambda(lam: float) -> tuple[float, float]:
        ll, sv2 = ll_lambdas(np.array([lam]))
        return float(ll[0]), float(sv2[0])

    # the profile over sigma: on a fine lambda grid, sigma(lambda) = sqrt(lambda sv2(lambda)) with its log
    # likelihood; the maximum among the sigmas a delay can have (<= sigma_max), refined between grid neighbours
    fine = np.concatenate([[0.0], np.logspace(-4, 6, 300)]) / max(s_mean, 1e-300)
    ll_f, sv2_f = ll_lambdas(fine)
    sig_f = np.sqrt(fine * sv2_f)
    allowed = sig_f <= sigma_max
    allowed[0] = True
    i = int(np.argmax(np.where(allowed, ll_f, -np.inf)))
    best_lam = fine[i]
    if 0 < i < len(fine) - 1 and allowed[i + 1]:
        # between the grid neighbours, in log lambda: the best of 17 points, three times around the last best (a
        # spacing of 1 / 1024 of the neighbours' span at the end; one vectorised call a round, where a
        # golden-section search made 19 calls of one lambda each)
        lo, hi = math.log(fine[i - 1]) if fine[i - 1] > 0 else math.log(fine[i]) - 2, math.log(fine[i + 1])
        x_best, ll_best = math.log(fine[i]), float(ll_f[i])
        for _ in range(3):
            xs = np.linspace(lo, hi, 17)
            lls = ll_lambdas(np.exp(xs))[0]
            j = int(np.argmax(lls))
            if lls[j] > ll_best:
                x_best, ll_best = float(xs[j]), float(lls[j])
            step = xs[1] - xs[0]
            lo, hi = x_best - step, x_best + step
        best_lam = math.exp(x_best)
    ll, sv2 = ll_lambda(best_lam)
    profile = np.column_stack([sig_f, ll_f])[allowed]
    # the log likelihood at sigma = sigma_max exactly (sigma grows with lambda): between the last allowed grid
    # point and the first one beyond, narrowed in log lambda four times to the last allowed of 17 points (1 / 16^4
    # of the first step, a log likelihood unchanged to about 1e-4; one vectorised call a step)
    ll_bound = -math.inf
    beyond = np.flatnonzero(~allowed)
    if math.isfinite(sigma_max) and beyond.size:
        j = int(beyond[0])
        lo, hi = math.log(fine[j - 1]) if fine[j - 1] > 0 else math.log(fine[j]) - 20, math.log(fine[j])
        for _ in range(4):
            steps = np.linspace(lo, hi, 17)
            inside = np.flatnonzero(np.sqrt(np.exp(steps) * sv2_lambdas(np.exp(steps))[0]) <= sigma_max)
            last = int(inside[-1]) if inside.size else 0
            lo, hi = float(steps[last]), float(steps[min(last + 1, 16)])
        ll_bound = ll_lambda(math.exp(lo))[0]
    return ll, math.sqrt(best_lam * sv2), math.sqrt(sv2), profile, ll_bound


def at_sigma_bound(ev: Evaluation) -> bool:
    """True when a fitted fractional delay's standard deviation cannot be told from the largest one a delay in
    [0, h] with its mean can have (:func:`sigma_bound`, reached only by the two-point distribution on 0 and h):
    the bound lies inside the 95 % profile interval (log likelihood there within chi2_1(0.95) / 2 of the
    maximum). Such a fit does not show a delay varying inside the period: the updates applied at once or a full
    period late are lost updates, or the variance components took up misfit another cause leaves after the
    input's changes."""
    if ev.re is None or len(ev.re) < 5:
        return False
    return bool(ev.re[4] >= ev.re[0] - CHI2_1 / 2)


def sigma_bound(mean_s: float, h: float) -> float:
    """The largest standard deviation a delay in [0, h] with this mean can have (Bhatia and Davis, 2000:
    var <= (mean - 0) (h - mean), reached by the two-point distribution on 0 and h)."""
    m = min(max(mean_s, 0.0), h)
    return math.sqrt(m * (h - m))
