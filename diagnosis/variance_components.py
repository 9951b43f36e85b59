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
maximises over (sigma_v, sigma) after fitting tau_bar; sigma = 0 is the constant-delay model, so the comparison
is nested. Individual tau_k are not identifiable unless |u_k - u_{k-1}| is large against the noise (one equation
per unknown), which is why model 2's extra coefficient (eq. 19, b_23) per window or a per-sample Gamma_2/Gamma_3
mixture is ill-posed in the quiet parts of a record; the mean and the standard deviation of the delay are. In
closed loop, row i of J uses u up to t_{i-1} only, so the batch Gaussian likelihood equals the product of the
one-step conditionals (the regressors are predetermined), and the model stays valid with the controller in the
loop. What the data cannot tell is the *shape* of the delay distribution beyond its first two moments; the
standard deviation is the one of tau_k restricted to the samples where the input changed.

A delay in [0, h] with mean m varies at most by :func:`sigma_bound`; a fit at that bound (:func:`at_sigma_bound`)
shows no delay varying inside the period.

May import: numpy, :mod:`.causes`, :mod:`.fitting`. Imported by: :mod:`.model`, :mod:`.intervals`, the selection.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import math

import numpy as np

from .causes import CHI2_1
from .fitting import scalar_search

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


def _spectrum(Jw: np.ndarray, ew: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues s of Jw Jw^T (>= 0) and the squared coordinates (Q^T e)^2 of e in its eigenvectors.

    Only the columns of Jw that are not zero (the samples where the input changed) count: with r of them, the
    thin SVD of the n x r block gives the r eigenvalues that can be non-zero, and the other n - r eigenvalues are
    0 with the rest of e's energy, lumped into one entry (every function of the spectrum used here weighs those
    entries alike). Open-loop staircases change the input at a few samples in ten; closed-loop inputs change at
    every sample, and the n x n eigen-decomposition is used."""
    nz = np.flatnonzero(np.any(Jw != 0.0, axis=0))
    rows = Jw.shape[0]
    if nz.size < 0.6 * rows:
        if nz.size == 0:
            return np.zeros(1), np.array([float(ew @ ew)])
        U, sv, _ = np.linalg.svd(Jw[:, nz], full_matrices=False)
        c = U.T @ ew
        rest = ew - U @ c
        return np.concatenate([sv**2, [0.0]]), np.concatenate([c**2, [float(rest @ rest)]])
    s, Q = np.linalg.eigh(Jw @ Jw.T)
    return np.maximum(s, 0.0), (Q.T @ ew) ** 2


def random_effects_loglik(e: np.ndarray, J: np.ndarray, window: int = 400, sigma_max: float = math.inf):
    """max over (sigma_v, sigma <= sigma_max) of log N(e; 0, sigma_v^2 I + sigma^2 J J^T); returns (loglik, sigma,
    sigma_v, profile, loglik at sigma_max) where profile is an array of (sigma, log likelihood maximised over
    sigma_v) rows. Long records are cut into windows (the coupling across a window edge is one plant settling
    time, ignored).

    With J J^T = Q diag(s) Q^T and lambda = sigma^2 / sigma_v^2, the likelihood is a function of lambda alone once
    sigma_v^2 is profiled out: sigma_v^2 = sum (Q^T e)^2 / (1 + lambda s) / m."""
    n = e.size
    parts = []
    for i0 in range(0, n, window):
        i1 = min(n, i0 + window)
        if i1 - i0 < 10:
            continue
        parts.append(_spectrum(J[i0:i1, :], e[i0:i1]))
    s_all = np.concatenate([p[0] for p in parts])
    e2 = np.concatenate([p[1] for p in parts])
    m = sum(min(n, i0 + window) - i0 for i0 in range(0, n, window) if min(n, i0 + window) - i0 >= 10)
    s_mean = float(np.sum(s_all)) / m

    def ll_lambdas(lams: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = 1.0 + lams[:, None] * s_all[None, :]
        sv2 = np.sum(e2 / d, axis=1) / m
        return -0.5 * (m * np.log(2 * math.pi * sv2) + np.sum(np.log(d), axis=1) + m), sv2

    def ll_lambda(lam: float) -> tuple[float, float]:
        ll, sv2 = ll_lambdas(np.array([lam]))
        return float(ll[0]), float(sv2[0])

    def sv2_lambda(lam: float) -> float:
        """sigma_v^2 of ``ll_lambda`` alone (the same operations: the same bits), for the bisection below."""
        d = 1.0 + np.array([lam])[:, None] * s_all[None, :]
        return float((np.sum(e2 / d, axis=1) / m)[0])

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
        lo, hi = math.log(fine[i - 1]) if fine[i - 1] > 0 else math.log(fine[i]) - 2, math.log(fine[i + 1])
        lam, _, _ = scalar_search(lambda x: -ll_lambda(math.exp(x))[0], np.linspace(lo, hi, 5))
        best_lam = math.exp(lam)
    ll, sv2 = ll_lambda(best_lam)
    profile = np.column_stack([sig_f, ll_f])[allowed]
    # the log likelihood at sigma = sigma_max exactly (sigma grows with lambda): between the last allowed grid
    # point and the first one beyond, by bisection in log lambda
    ll_bound = -math.inf
    beyond = np.flatnonzero(~allowed)
    if math.isfinite(sigma_max) and beyond.size:
        j = int(beyond[0])
        lo, hi = math.log(fine[j - 1]) if fine[j - 1] > 0 else math.log(fine[j]) - 20, math.log(fine[j])
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            sv2_mid = sv2_lambda(math.exp(mid))
            lo, hi = (mid, hi) if math.sqrt(math.exp(mid) * sv2_mid) <= sigma_max else (lo, mid)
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
