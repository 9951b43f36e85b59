"""The expected cost of a frozen loop under a random delay, computed, not sampled (what Jitterbug does).

For a fixed controller R u(k) = T r(k) - S y(k) (:class:`canloop.nodes.design.RST`, coefficients in q^-1, R
monic) and a sampling-to-actuation delay tau_k drawn independently at every sample from a distribution on a
grid of values in [0, h) with probabilities p_i, the closed loop is a jump-linear system. Its state

    z(k) = [x(k), u(k-1) .. u(k-nR), y(k-1) .. y(k-nS), r(k-1) .. r(k-nT)]

(x the plant's state, [y, dy/dt]) evolves as z(k+1) = A(tau_k) z(k) + b(tau_k) r(k) + g(tau_k) v(k) (+ w(k) on x):
the plant over one period with the input changing from u(k-1) to u(k) at t_k + tau_k is eq. 14,
x(k+1) = Phi x(k) + Gamma_2(tau_k) u(k) + Gamma_3(tau_k) u(k-1) (eqs. 15-17), and u(k) is the control law of
eqs. 22-23 applied to y(k) = C x(k) (+ measurement noise v). tau_k is independent of z(k), so the mean m and
the second moment P of z propagate exactly:

    m(k+1) = sum_i p_i (A_i m(k) + b_i r(k))
    P(k+1) = sum_i p_i (A_i P A_i' + A_i m b_i' r + b_i m' A_i' r + b_i b_i' r^2 + G_i Q G_i')

and the expected squared error E[(r(k) - y(k))^2] = r^2 - 2 r C m + C P C'. The expected ISE is h times its sum
over the samples in the ISE window (the sampled reading, what ``canloop sim`` reports), the loop starting from
rest at t = 0 under the paper's reference. The loop is mean-square stable when the spectral radius of
sum_i p_i A_i (x) A_i is below 1; then the stationary second moment under white noise (process noise of
intensity ``q`` at the plant input, continuous; measurement noise of variance ``rv``) solves
vec P = (I - sum p_i A_i (x) A_i)^-1 vec(sum p_i G_i Q G_i'), and the output's stationary variance is C P C'.

The distribution of a delay spec is discretised on a grid by drawing from its own generator
(:func:`delay_distribution`); a constant delay is its one point.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from canloop.errors import InputError
from canloop.nodes.design import RST
from canloop.plant.model import ContinuousPlant, fractional_delay_matrices, zoh
from canloop.config.experiment import ExperimentConfig

#: draws and bins of a delay spec's distribution (a histogram with bins of h/GRID_BINS; the draw's
#: sampling error per bin is below 0.3 % of its probability at 200 000 draws for bins holding 1 %)
GRID_BINS = 66
DRAWS = 200_000


@dataclass(frozen=True)
class DelayDistribution:
    """Delay values tau_i in [0, h) (seconds) with probabilities p_i summing to 1."""

    values_s: tuple[float, ...]
    probabilities: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.values_s) != len(self.probabilities) or not self.values_s:
            raise InputError("delay distribution: values and probabilities must be non-empty and of equal length")
        p = np.asarray(self.probabilities, float)
        if np.any(p < 0) or not math.isclose(float(p.sum()), 1.0, rel_tol=0, abs_tol=1e-9):
            raise InputError(f"delay distribution: probabilities must be >= 0 and sum to 1 (sum {p.sum():.6g})")

    @property
    def mean_s(self) -> float:
        return float(np.dot(self.values_s, self.probabilities))

    @property
    def std_s(self) -> float:
        v, p = np.asarray(self.values_s), np.asarray(self.probabilities)
        return float(math.sqrt(max(0.0, float(np.dot(p, (v - self.mean_s) ** 2)))))


def delay_distribution(spec: str, h: float, bins: int = GRID_BINS, draws: int = DRAWS,
                       seed: int = 0) -> DelayDistribution:
    """The distribution of a delay spec (``rd100``, ``const:0.1``, ``file:...``, ...) on a grid of ``bins`` cells
    of [0, h): drawn from the spec's own generator, so it is the distribution the simulation draws from. A
    constant is one point. Mass outside [0, h) is an InputError (this model holds delays shorter than h)."""
    from canloop.config.delays import parse_delay

    values = np.asarray(parse_delay(spec).values(draws, seed, h), float)
    if values.size == 0 or not np.all(np.isfinite(values)):
        raise InputError(f"delay {spec!r}: its draws are not finite numbers")
    outside = float(np.mean((values < 0) | (values >= h)))
    if outside > 0:
        raise InputError(f"delay {spec!r}: {outside:.1%} of its mass is outside [0, h = {h:g} s); the analytic "
                         "cost holds delays shorter than a period")
    if np.ptp(values) == 0:
        return DelayDistribution((float(values[0]),), (1.0,))
    edges = np.linspace(0.0, h, bins + 1)
    counts, _ = np.histogram(values, bins=edges)
    # each cell's point is the mean of the draws in it (the grid keeps the distribution's mean exactly)
    index = np.clip(np.searchsorted(edges, values, side="right") - 1, 0, bins - 1)
    sums = np.bincount(index, weights=values, minlength=bins)
    keep = counts > 0
    points = sums[keep] / counts[keep]
    return DelayDistribution(tuple(float(v) for v in points), tuple(float(c) / values.size for c in counts[keep]))


@dataclass
class JumpLinearLoop:
    """The closed loop of one controller and one plant as the jump-linear system of the module docstring."""

    A: np.ndarray  # (M, n, n): one closed-loop matrix per delay value
    b: np.ndarray  # (M, n): the reference's input vector
    g: np.ndarray  # (M, n): the measurement noise's input vector
    c: np.ndarray  # (n,): y(k) = c z(k)
    probabilities: np.ndarray  # (M,)
    process_cov: np.ndarray  # (nx, nx): unit-intensity white noise at the plant input, over one period
    nx: int


def closed_loop(plant: ContinuousPlant, h: float, rst: RST, delays: DelayDistribution) -> JumpLinearLoop:
    """The matrices of z(k+1) = A(tau) z(k) + b(tau) r(k) + g(tau) v(k) (+ w(k) on x) for each delay value."""
    R, S, T = (np.asarray(p, float) for p in (rst.R, rst.S, rst.T))
    if not R.size or not math.isclose(R[0], 1.0, rel_tol=0, abs_tol=1e-12):
        raise InputError(f"controller R = {list(R)}: must be monic (R[0] = 1)")
    Ac, Bc, C = plant.state_space
    nx = Ac.shape[0]
    n_u, n_y, n_r = max(len(R) - 1, 1), max(len(S) - 1, 0), max(len(T) - 1, 0)
    iu, iy, ir = nx, nx + n_u, nx + n_u + n_y  # offsets of the u, y and r histories in z
    n = nx + n_u + n_y + n_r

    # u(k) = kz z(k) + kr r(k) + kv v(k): the control law (eqs. 22-23) with y(k) = C x(k) + v(k)
    kz = np.zeros(n)
    kz[:nx] = -S[0] * C
    for i in range(1, len(R)):
        kz[iu + i - 1] -= R[i]
    for i in range(1, len(S)):
        kz[iy + i - 1] -= S[i]
    for i in range(1, len(T)):
        kz[ir + i - 1] += T[i]
    kr, kv = T[0], -S[0]

    A_all, b_all = np.zeros((len(delays.values_s), n, n)), np.zeros((len(delays.values_s), n))
    g_all = np.zeros_like(b_all)
    for j, tau in enumerate(delays.values_s):
        Phi, gammas, d = fractional_delay_matrices(plant, h, tau)
        if d != 0:
            raise InputError(f"delay {tau!r} s: the analytic cost holds delays in [0, h = {h:g} s)")
        G2, G3 = gammas
        A, b, g = A_all[j], b_all[j], g_all[j]
        A[:nx, :nx] = Phi  # x(k+1) = Phi x + Gamma_2 u(k) + Gamma_3 u(k-1): eq. 14
        A[:nx, :] += np.outer(G2, kz)
        A[:nx, iu] += G3
        b[:nx], g[:nx] = G2 * kr, G2 * kv
        A[iu, :], b[iu], g[iu] = kz, kr, kv  # u(k) enters the u history
        for i in range(1, n_u):
            A[iu + i, iu + i - 1] = 1.0
        if n_y:
            A[iy, :nx], g[iy] = C, 1.0  # y(k) = C x(k) + v(k) enters the y history
            for i in range(1, n_y):
                A[iy + i, iy + i - 1] = 1.0
        if n_r:
            b[ir] = 1.0
            for i in range(1, n_r):
                A[ir + i, ir + i - 1] = 1.0
    c = np.zeros(n)
    c[:nx] = C
    return JumpLinearLoop(A_all, b_all, g_all, c, np.asarray(delays.probabilities, float),
                          _process_noise_cov(Ac, Bc, h), nx)


def _process_noise_cov(A: np.ndarray, B: np.ndarray, h: float) -> np.ndarray:
    """int_0^h e^{As} B B' e^{A's} ds: unit-intensity white noise at the plant input over one period (Van Loan)."""
    from scipy.linalg import expm

    n = A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -A
    M[:n, n:] = np.outer(B, B)
    M[n:, n:] = A.T
    E = expm(M * h)
    return E[n:, n:].T @ E[:n, n:]


def spectral_radius(loop: JumpLinearLoop) -> float:
    """Of sum_i p_i A_i (x) A_i: below 1 iff the loop is mean-square stable."""
    n = loop.A.shape[1]
    K = np.zeros((n * n, n * n))
    for p, A in zip(loop.probabilities, loop.A):
        K += p * np.kron(A, A)
    return float(np.max(np.abs(np.linalg.eigvals(K))))


def expected_ise(loop: JumpLinearLoop, cfg: ExperimentConfig) -> float:
    """E[ISE] of the loop from rest under cfg's reference, window, h and duration (no noise)."""
    n = loop.A.shape[1]
    p, A, b = loop.probabilities, loop.A, loop.b
    EA = np.tensordot(p, A, axes=1)
    Eb = p @ b
    At = A.transpose(0, 2, 1)
    pb = p[:, None] * b  # sum_i p_i b_i (A_i m)' = pb' Am
    Ebb = b.T @ pb
    m = np.zeros(n)
    P = np.zeros((n, n))
    t = np.arange(cfg.n_samples) * cfg.h
    r_all = cfg.reference.values(t)
    lo, hi = cfg.ise_window_s
    total = 0.0
    c = loop.c
    for k in range(cfg.n_samples):
        r = float(r_all[k])
        if lo - 1e-9 <= t[k] <= hi + 1e-9:
            total += r * r - 2.0 * r * float(c @ m) + float(c @ P @ c)
        Am = A @ m  # (M, n)
        P_next = np.tensordot(p, A @ P @ At, axes=1)
        cross = (pb.T @ Am) * r
        P_next += cross + cross.T + Ebb * (r * r)
        m = EA @ m + Eb * r
        P = P_next
    return float(cfg.h * total)


def stationary_output_variance(loop: JumpLinearLoop, process_noise: float, measurement_noise: float) -> float:
    """C P C' of the stationary second moment under white noise (r = 0); inf when not mean-square stable."""
    n, nx = loop.A.shape[1], loop.nx
    K = np.zeros((n * n, n * n))
    W = np.zeros((n, n))
    for p, A, g in zip(loop.probabilities, loop.A, loop.g):
        K += p * np.kron(A, A)
        W += p * measurement_noise * np.outer(g, g)
    W[:nx, :nx] += process_noise * loop.process_cov
    if np.max(np.abs(np.linalg.eigvals(K))) >= 1.0:
        return math.inf
    P = np.linalg.solve(np.eye(n * n) - K, W.reshape(-1)).reshape(n, n)
    return float(loop.c @ P @ loop.c)


def analytic_cost(rst: RST, delays: DelayDistribution, cfg: ExperimentConfig | None = None,
                  process_noise: float = 0.0, measurement_noise: float = 0.0) -> dict:
    """The whole report: expected ISE, mean-square stability (and the spectral radius), stationary variance."""
    cfg = cfg or ExperimentConfig()
    loop = closed_loop(cfg.plant, cfg.h, rst, delays)
    rho = spectral_radius(loop)
    stable = rho < 1.0
    doc = {
        "mean_square_stable": bool(stable),
        "spectral_radius": rho,
        "expected_ise": expected_ise(loop, cfg) if stable else None,
        "stationary_output_variance": (stationary_output_variance(loop, process_noise, measurement_noise)
                                       if stable else None),
        "process_noise_intensity": process_noise,
        "measurement_noise_variance": measurement_noise,
        "delay": {"points": len(delays.values_s), "mean_s": delays.mean_s, "std_s": delays.std_s},
        "R": list(rst.R), "S": list(rst.S), "T": list(rst.T),
        "h": cfg.h, "ise_window_s": list(cfg.ise_window_s), "reference": cfg.reference.spec,
    }
    return doc


def frozen_loop_outputs(rst: RST, cfg: ExperimentConfig, taus: np.ndarray) -> np.ndarray:
    """y(t_k) of the frozen loop for one delay sequence (one entry per sample), integrated segment by segment
    with the plant's own ZOH (``zoh`` over t_k -> t_k + tau_k -> t_(k+1)), independently of eq. 14's Gamma_2
    and Gamma_3: the reference :func:`expected_ise` is checked against. ``taus`` may be (runs, n) for many runs
    at once; then the result is (runs, n)."""
    Ac, Bc, C = cfg.plant.state_space
    taus = np.atleast_2d(np.asarray(taus, float))
    runs, n = taus.shape
    R, S, T = (np.asarray(p, float) for p in (rst.R, rst.S, rst.T))
    Phi_h, _ = zoh(Ac, Bc, cfg.h)
    cache: dict[float, tuple] = {}
    x = np.zeros((runs, Ac.shape[0]))
    u_hist = np.zeros((runs, max(len(R) - 1, 1)))
    y_hist = np.zeros((runs, max(len(S) - 1, 1)))
    r_hist = np.zeros(max(len(T) - 1, 1))
    r_all = cfg.reference.values(np.arange(n) * cfg.h)
    out = np.zeros((runs, n))
    for k in range(n):
        y = x @ C
        out[:, k] = y
        r = float(r_all[k])
        u = T[0] * r - S[0] * y
        u += sum(T[i] * r_hist[i - 1] for i in range(1, len(T)))
        u -= sum(S[i] * y_hist[:, i - 1] for i in range(1, len(S)))
        u -= sum(R[i] * u_hist[:, i - 1] for i in range(1, len(R)))
        u_prev = u_hist[:, 0].copy()
        x_next = np.empty_like(x)
        for tau in np.unique(taus[:, k]):
            rows = taus[:, k] == tau
            if tau not in cache:
                E1, F1 = zoh(Ac, Bc, tau)          # old input over [t_k, t_k + tau)
                E2, F2 = zoh(Ac, Bc, cfg.h - tau)  # new input over [t_k + tau, t_(k+1))
                cache[tau] = (E1, F1, E2, F2)
            E1, F1, E2, F2 = cache[tau]
            mid = x[rows] @ E1.T + np.outer(u_prev[rows], F1)
            x_next[rows] = mid @ E2.T + np.outer(u[rows], F2)
        x = x_next
        u_hist = np.column_stack([u, u_hist[:, :-1]])
        y_hist = np.column_stack([y, y_hist[:, :-1]])
        r_hist = np.concatenate([[r], r_hist[:-1]])
    return out if runs > 1 else out[0]


def rst_from_json(doc: object, where: str) -> RST:
    """A controller file ``{"R": [...], "S": [...], "T": [...]}`` (increasing powers of q^-1, R[0] = 1)."""
    if not isinstance(doc, dict) or not all(key in doc for key in ("R", "S", "T")):
        raise InputError(f"{where}: a controller file is a JSON object with lists R, S and T")
    polys = []
    for key in ("R", "S", "T"):
        value = doc[key]
        if (not isinstance(value, list) or not value
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                           for v in value)):
            raise InputError(f"{where}: {key} must be a non-empty list of finite numbers")
        polys.append(tuple(float(v) for v in value))
    if not math.isclose(polys[0][0], 1.0, rel_tol=0, abs_tol=1e-12):
        raise InputError(f"{where}: R[0] = {polys[0][0]!r}; R must be monic (R[0] = 1)")
    return RST(polys[0], polys[1], polys[2], condition=float("nan"))


def held_distribution(delays: DelayDistribution, hold_s: float) -> DelayDistribution:
    """The delay the plant sees under the buffered compensator, max(d, tau) (:mod:`canloop.nodes.compensation`):
    every value below d moves to d, its probability with it."""
    if not (math.isfinite(hold_s) and hold_s >= 0):
        raise InputError(f"buffer {hold_s!r} s: must be a finite number >= 0")
    merged: dict[float, float] = {}
    for v, p in zip(delays.values_s, delays.probabilities):
        key = max(float(hold_s), float(v))
        merged[key] = merged.get(key, 0.0) + float(p)
    values = sorted(merged)
    return DelayDistribution(tuple(values), tuple(merged[v] for v in values))
