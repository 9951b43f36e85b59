"""Where and how the nominal simulation is wrong: residual diagnostics with their confidence bounds.

- Autocorrelation of the residual e at lags 1..M with the 99 % bound +-2.58/sqrt(N) of a white sequence, and
  the Ljung-Box portmanteau statistic Q = N (N + 2) sum rho_e(k)^2 / (N - k), chi^2 with M degrees of freedom.
- Cross-correlation of e with the input u at lags 0..M. u is far from white (a staircase, or a controller's
  output), so the white-noise bound is wrong for it; the bound used is Ljung's (System Identification, 2nd ed.,
  eq. 16.66): under independence, sqrt(N) rho_eu(tau) is asymptotically N(0, P) with
  P = sum_k rho_e(k) rho_u(k), estimated over |k| <= M.
- The residual against the input's changes: RMS of e in the three samples after the largest |u(k) - u(k-1)|
  (top quartile) against after the smallest (bottom half); the ratio is about 1 when the nominal model is right.
- The residual against time: the intervals where |e| exceeds 3 robust standard deviations (MAD), merged.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import special

Z99 = 2.5758


def _acf(x: np.ndarray, max_lag: int) -> np.ndarray:
    x = x - np.mean(x)
    n = x.size
    den = float(np.dot(x, x)) or 1.0
    return np.array([float(np.dot(x[: n - k], x[k:])) / den for k in range(max_lag + 1)])


def _ccf(e: np.ndarray, u: np.ndarray, max_lag: int) -> np.ndarray:
    """rho_eu(tau) = corr(e(k), u(k - tau)), tau = 0..max_lag."""
    e = e - np.mean(e)
    u = u - np.mean(u)
    n = e.size
    den = math.sqrt(float(np.dot(e, e)) * float(np.dot(u, u))) or 1.0
    return np.array([float(np.dot(e[k:], u[: n - k])) / den for k in range(max_lag + 1)])


#: the level below which a residual is called not white (Ljung-Box p), the report's as its bounds' (99 %)
WHITE_P = 0.01


def ljung_box(e: np.ndarray, max_lag: int = 20) -> tuple[np.ndarray, float, float]:
    """(rho_e at lags 0..M, the Ljung-Box Q, its p-value: chi^2 with M degrees of freedom), M = min(max_lag, N/4)."""
    n = e.size
    max_lag = min(max_lag, n // 4)
    rho_e = _acf(e, max_lag)
    lags = np.arange(1, max_lag + 1)
    q = float(n * (n + 2) * np.sum(rho_e[1:] ** 2 / (n - lags)))
    return rho_e, q, float(special.chdtrc(max_lag, q))  # chi-square survival function


def residual_evidence(t: np.ndarray, e: np.ndarray, u: np.ndarray, max_lag: int = 20) -> dict:
    n = e.size
    rho_e, q, p_white = ljung_box(e, max_lag)
    max_lag = rho_e.size - 1
    bound_acf = Z99 / math.sqrt(n)
    lags = np.arange(1, max_lag + 1)
    rho_eu = _ccf(e, u, max_lag)
    rho_u = _acf(u, max_lag)
    P = float(rho_e[0] * rho_u[0] + 2 * np.sum(rho_e[1:] * rho_u[1:]))
    bound_ccf = Z99 * math.sqrt(max(P, 1e-12) / n)
    du = np.abs(np.diff(np.concatenate([[u[0]], u])))
    after = np.zeros(n)
    for lag in (1, 2, 3):
        after[lag:] = np.maximum(after[lag:], du[:-lag])
    big = after >= np.quantile(after, 0.75)
    small = after <= np.quantile(after, 0.5)
    rms_big = float(np.sqrt(np.mean(e[big] ** 2))) if big.any() else float("nan")
    rms_small = float(np.sqrt(np.mean(e[small] ** 2))) if small.any() else float("nan")
    mad = float(np.median(np.abs(e - np.median(e)))) * 1.4826 or float(np.std(e)) or 1e-12
    flagged = np.abs(e - np.median(e)) > 3 * mad
    intervals = []
    k = 0
    while k < n:
        if flagged[k]:
            j = k
            while j + 1 < n and (flagged[j + 1] or (j + 2 < n and flagged[j + 2])):
                j += 1
            intervals.append({"from_s": float(t[k]), "to_s": float(t[j]),
                              "max_abs_residual": float(np.max(np.abs(e[k:j + 1])))})
            k = j + 1
        else:
            k += 1
    intervals.sort(key=lambda iv: -iv["max_abs_residual"])
    return {
        "rms": float(np.sqrt(np.mean(e ** 2))),
        "mean": float(np.mean(e)),
        "robust_std": mad,
        "autocorrelation": {
            "lags": lags.tolist(),
            "rho": rho_e[1:].tolist(),
            "bound_99": bound_acf,
            "outside": int(np.sum(np.abs(rho_e[1:]) > bound_acf)),
            "ljung_box_q": q,
            "p_white": p_white,
        },
        "cross_correlation_u": {
            "lags": list(range(max_lag + 1)),
            "rho": rho_eu.tolist(),
            "bound_99": bound_ccf,
            "outside": int(np.sum(np.abs(rho_eu) > bound_ccf)),
        },
        "vs_input_changes": {
            "rms_after_large_changes": rms_big,
            "rms_after_small_changes": rms_small,
            "ratio": rms_big / rms_small if rms_small else float("nan"),
        },
        "where": intervals[:5],
        "samples_beyond_3_sigma": int(flagged.sum()),
    }
