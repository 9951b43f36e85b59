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
from dataclasses import dataclass, field

import numpy as np

from canloop.errors import InputError
from canloop.nodes.design import RST
from canloop.plant.model import ContinuousPlant, process_noise_covariance, zoh
from canloop.config.experiment import ExperimentConfig
# the distribution of a delay spec on a grid: in config, where the node builders read it too
from canloop.config.delays import (DRAWS, GRID_BINS, DelayDistribution, delay_distribution,  # noqa: F401
                                   held_distribution)
from canloop.nodes.lqg_design import LQGDesign, LQGWeights, jump_model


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
    # u(k) = u_row z(k) + u_noise v(k) (+ a multiple of r(k)): the control the cost weighs
    u_row: np.ndarray | None = None
    u_noise: float = 0.0
    # the integral of the error z(k) = z_row z(k) at r = 0 (stationary_cost); None: the controller has no
    # integral action, so E[z^2] grows without bound
    z_row: np.ndarray | None = None
    _moment_operator: np.ndarray | None = field(default=None, repr=False, compare=False)  # moment_operator's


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

    for tau in delays.values_s:
        if int(np.floor(tau / h + 1e-12)) != 0:  # as fractional_delay_matrices splits tau
            raise InputError(f"delay {tau!r} s: the analytic cost holds delays in [0, h = {h:g} s)")
    # Phi, Gamma_2(tau_j), Gamma_3(tau_j) of eq. 14 at every delay value, computed once per (plant, h, values)
    Phi, _, G2, G3 = jump_model(plant, h, delays.values_s)
    M = len(delays.values_s)
    A_all, b_all, g_all = np.zeros((M, n, n)), np.zeros((M, n)), np.zeros((M, n))
    A_all[:, :nx, :nx] = Phi  # x(k+1) = Phi x + Gamma_2 u(k) + Gamma_3 u(k-1): eq. 14
    A_all[:, :nx, :] += G2[:, :, None] * kz[None, None, :]
    A_all[:, :nx, iu] += G3
    b_all[:, :nx], g_all[:, :nx] = G2 * kr, G2 * kv
    A_all[:, iu, :], b_all[:, iu], g_all[:, iu] = kz, kr, kv  # u(k) enters the u history
    for i in range(1, n_u):
        A_all[:, iu + i, iu + i - 1] = 1.0
    if n_y:
        A_all[:, iy, :nx], g_all[:, iy] = C, 1.0  # y(k) = C x(k) + v(k) enters the y history
        for i in range(1, n_y):
            A_all[:, iy + i, iy + i - 1] = 1.0
    if n_r:
        b_all[:, ir] = 1.0
        for i in range(1, n_r):
            A_all[:, ir + i, ir + i - 1] = 1.0
    c = np.zeros(n)
    c[:nx] = C
    return JumpLinearLoop(A_all, b_all, g_all, c, np.asarray(delays.probabilities, float),
                          process_noise_covariance(Ac, Bc, h), nx, kz, kv,
                          _rst_integral_row(R, S, h, n, iu, iy, n_y))


def _rst_integral_row(R: np.ndarray, S: np.ndarray, h: float, n: int, iu: int, iy: int, n_y: int
                      ) -> np.ndarray | None:
    """z(k) = h sum_(j<k) (r - y_m)(j) at r = 0 as a function of the RST loop's state, when R has integral action
    (R = (1 - q^-1) R', R(1) = 0) and S(1) != 0: summing (1 - q^-1) R' u = -S y_m from rest,
    R' u(k-1) = -S(1) Y(k-1) + sum_i s_i sum_(l<i) y_m(k-1-l), Y(k-1) = sum_(j<=k-1) y_m(j), and z(k) = -h Y(k-1).
    None when R(1) != 0 (no integral action: E[z^2] is infinite)."""
    scale = max(float(np.max(np.abs(R))), 1.0)
    S1 = float(np.sum(S))
    if abs(float(np.sum(R))) > 1e-9 * scale or abs(S1) < 1e-12:
        return None
    r_prime = np.cumsum(R)[:-1]  # R' = R / (1 - q^-1): coefficients of u(k-1) .. u(k-nR)
    row = np.zeros(n)
    row[iu:iu + len(r_prime)] = r_prime
    for l in range(n_y):  # y_m(k-1-l) weighs sum_(i>l) s_i
        row[iy + l] -= float(np.sum(S[l + 1:]))
    return (h / S1) * row


def lqg_closed_loop(plant: ContinuousPlant, h: float, design: LQGDesign, delays: DelayDistribution
                    ) -> JumpLinearLoop:
    """The LQG controller of :mod:`canloop.nodes.lqg_design` on the plant whose delay has distribution ``delays``
    (which may differ from the design's: the naive designs), as a jump-linear system with the state
    [x(k), x^(k|k-1), u(k-1), z(k)]: y_m = C x + v, x^(k|k) = x^ + K (y_m - C x^), u(k) = u_r r - L [x^(k|k) -
    x_r r; u(k-1) - u_r r; z] + M (y_m - C x^(k|k)), x(k+1) = Phi x + Gamma_2(tau_k) u + Gamma_3(tau_k) u(k-1) + w, and the filter's
    prediction x^(k+1|k) = Phi x^(k|k) + G_2 u + G_3 u(k-1) with G = Gamma(tau_k) when the design is told the
    delays (``design.reported``), E[Gamma] over the design's own delay points otherwise; u(k) also has the term
    M eps(k) on the filter's residual."""
    Phi, C, G2, G3 = jump_model(plant, h, delays.values_s)
    nx = Phi.shape[0]
    n = 2 * nx + 2
    ix, ih, iu, iz = 0, nx, 2 * nx, 2 * nx + 1
    K, L = design.K, design.L
    Lx, Lu, Lz = L[:nx], float(L[nx]), float(L[nx + 1])
    IKC = np.eye(nx) - np.outer(K, C)
    ku = np.zeros(n)  # u(k) = ku state + kr r + kv v
    ku[ix:ix + nx] = -(Lx @ K) * C
    ku[ih:ih + nx] = -Lx @ IKC
    ku[iu], ku[iz] = -Lu, -Lz
    kr = design.u_ref * (1.0 + Lu) + float(Lx @ design.x_ref)
    kv = -float(Lx @ K)
    # + M eps, eps = y_m - C x^(k|k) = (1 - C K) (C x + v - C x^)
    m_eps = design.M * (1.0 - float(C @ K))
    ku[ix:ix + nx] += m_eps * C
    ku[ih:ih + nx] -= m_eps * C
    kv += m_eps
    M = len(delays.values_s)
    A_all, b_all, g_all = np.zeros((M, n, n)), np.zeros((M, n)), np.zeros((M, n))
    for j in range(M):
        A, b, g = A_all[j], b_all[j], g_all[j]
        G2h, G3h = (G2[j], G3[j]) if design.reported else (design.EG2, design.EG3)
        A[ix:ix + nx, ix:ix + nx] = Phi
        A[ix:ix + nx, :] += np.outer(G2[j], ku)
        A[ix:ix + nx, iu] += G3[j]
        b[ix:ix + nx], g[ix:ix + nx] = G2[j] * kr, G2[j] * kv
        A[ih:ih + nx, ix:ix + nx] = Phi @ np.outer(K, C)
        A[ih:ih + nx, ih:ih + nx] = Phi @ IKC
        A[ih:ih + nx, :] += np.outer(G2h, ku)
        A[ih:ih + nx, iu] += G3h
        b[ih:ih + nx], g[ih:ih + nx] = G2h * kr, Phi @ K + G2h * kv
        A[iu, :], b[iu], g[iu] = ku, kr, kv
        A[iz, ix:ix + nx], A[iz, iz], b[iz], g[iz] = -h * C, 1.0, h, -h
    c = np.zeros(n)
    c[:nx] = C
    z_row = np.zeros(n)
    z_row[iz] = 1.0
    Ac, Bc, _ = plant.state_space
    return JumpLinearLoop(A_all, b_all, g_all, c, np.asarray(delays.probabilities, float),
                          process_noise_covariance(Ac, Bc, h), nx, ku, kv, z_row)


def moment_operator(loop: JumpLinearLoop) -> np.ndarray:
    """K = sum_i p_i A_i (x) A_i, (n^2, n^2): vec P(k+1) = K vec P(k) for the second moment's homogeneous part
    (vec row by row: (A P A')[a, c] = sum_(b, d) A[a, b] P[b, d] A[c, d]). One matrix product over the delay
    values, computed once per loop."""
    if loop._moment_operator is None:
        A, p = loop.A, loop.probabilities
        M, n = A.shape[0], A.shape[1]
        flat = A.reshape(M, n * n)
        # [(a, b), (c, d)] = sum_i p_i A_i[a, b] A_i[c, d], then ordered [(a, c), (b, d)]
        K = ((p[:, None] * flat).T @ flat).reshape(n, n, n, n).transpose(0, 2, 1, 3).reshape(n * n, n * n)
        loop._moment_operator = np.ascontiguousarray(K)
    return loop._moment_operator


def spectral_radius(loop: JumpLinearLoop) -> float:
    """Of sum_i p_i A_i (x) A_i: below 1 iff the loop is mean-square stable.

    Computed on the symmetric matrices, which K maps to themselves: K is the map P -> sum_i p_i A_i P A_i', a
    positive map, whose spectral radius is an eigenvalue with a positive semidefinite eigenvector (the Perron-
    Frobenius theorem for positive maps on matrices; Costa, Fragoso & Marques 2005, ch. 3). So the radius is that
    of K restricted to the n (n + 1) / 2 dimensional space of symmetric matrices, a quarter of the eigenvalue
    problem's size and about an eighth of its work."""
    n = loop.A.shape[1]
    K = moment_operator(loop)
    a, c = np.triu_indices(n)
    upper, lower = a * n + c, c * n + a  # vec positions of P[a, c] (a <= c) and of its mirror P[c, a]
    # a symmetric P = sum_(a <= c) s_ac (E_ac + E_ca) (E_aa once): its image's upper triangle
    K_sym = K[np.ix_(upper, upper)] + np.where(a != c, 1.0, 0.0)[None, :] * K[np.ix_(upper, lower)]
    return float(np.max(np.abs(np.linalg.eigvals(K_sym))))


def expected_ise(loop: JumpLinearLoop, cfg: ExperimentConfig) -> float:
    """E[ISE] of the loop from rest under cfg's reference, window, h and duration (no noise): the mean and second
    moment's recursions of the module docstring, the second moment's homogeneous part as one product with
    :func:`moment_operator` (:func:`expected_ises` of one loop)."""
    return expected_ises([loop], cfg)[0]


def expected_ises(loops: list[JumpLinearLoop], cfg: ExperimentConfig) -> list[float]:
    """:func:`expected_ise` of each of ``loops`` under one experiment ``cfg``: the loops of one state size
    propagated together, each step one stacked product per moment (a table's hundreds of frozen controllers cost
    about a third of one at a time)."""
    out: list[float] = [math.nan] * len(loops)
    by_size: dict[int, list[int]] = {}
    for i, loop in enumerate(loops):
        by_size.setdefault(loop.A.shape[1], []).append(i)
    for rows in by_size.values():
        for i, value in zip(rows, _expected_ises_of_one_size([loops[i] for i in rows], cfg)):
            out[i] = float(value)
    return out


def _expected_ises_of_one_size(loops: list[JumpLinearLoop], cfg: ExperimentConfig) -> np.ndarray:
    N, n = len(loops), loops[0].A.shape[1]
    EA = np.stack([np.tensordot(loop.probabilities, loop.A, axes=1) for loop in loops])
    Eb = np.stack([loop.probabilities @ loop.b for loop in loops])
    K = np.stack([moment_operator(loop) for loop in loops])
    # sum_i p_i b_i (A_i m)' = X m with X[a, c, d] = sum_i p_i b_i[a] A_i[c, d]
    X = np.stack([((loop.probabilities[:, None] * loop.b).T @ loop.A.reshape(loop.A.shape[0], n * n))
                  .reshape(n * n, n) for loop in loops])
    Ebb = np.stack([(loop.b.T @ (loop.probabilities[:, None] * loop.b)).reshape(-1) for loop in loops])
    c = np.stack([loop.c for loop in loops])
    cc = np.stack([np.outer(loop.c, loop.c).reshape(-1) for loop in loops])  # c P c' = cc . vec P
    m = np.zeros((N, n))
    P = np.zeros((N, n * n))
    t = np.arange(cfg.n_samples) * cfg.h
    r_all = cfg.reference.values(t)
    lo, hi = cfg.ise_window_s
    total = np.zeros(N)
    for k in range(cfg.n_samples):
        r = float(r_all[k])
        if lo - 1e-9 <= t[k] <= hi + 1e-9:
            total += r * r - 2.0 * r * np.einsum("ia,ia->i", c, m) + np.einsum("ia,ia->i", cc, P)
        cross = np.einsum("iab,ib->ia", X, m).reshape(N, n, n) * r
        P_next = np.einsum("iab,ib->ia", K, P)
        P_next += (cross + cross.transpose(0, 2, 1)).reshape(N, n * n)
        P_next += Ebb * (r * r)
        m = np.einsum("iab,ib->ia", EA, m) + Eb * r
        P = P_next
    return cfg.h * total


def stationary_moment(loop: JumpLinearLoop, process_noise: float, measurement_noise: float) -> np.ndarray | None:
    """The stationary second moment P of the loop's state under white noise (r = 0); None when the loop is not
    mean-square stable."""
    n, nx = loop.A.shape[1], loop.nx
    K = moment_operator(loop)
    W = measurement_noise * np.einsum("i,ia,ic->ac", loop.probabilities, loop.g, loop.g)
    W[:nx, :nx] += process_noise * loop.process_cov
    if spectral_radius(loop) >= 1.0:
        return None
    return np.linalg.solve(np.eye(n * n) - K, W.reshape(-1)).reshape(n, n)


def stationary_output_variance(loop: JumpLinearLoop, process_noise: float, measurement_noise: float) -> float:
    """C P C' of the stationary second moment under white noise (r = 0); inf when not mean-square stable."""
    P = stationary_moment(loop, process_noise, measurement_noise)
    return math.inf if P is None else float(loop.c @ P @ loop.c)


def stationary_cost(loop: JumpLinearLoop, weights: LQGWeights) -> dict:
    """The criterion every method is measured by (:mod:`canloop.nodes.lqg_design`), at r = 0 under the weights'
    noises: J = E[y^2] + rho E[u^2] + integral_weight E[z^2], and its parts. ``J`` is None when it is infinite:
    the loop is not mean-square stable, or it has no integral action (E[z^2] grows without bound)."""
    P = stationary_moment(loop, weights.process_noise, weights.measurement_noise)
    if P is None:
        return {"J": None, "E_y2": None, "E_u2": None, "E_z2": None}
    y2 = float(loop.c @ P @ loop.c)
    u2 = float(loop.u_row @ P @ loop.u_row) + loop.u_noise ** 2 * weights.measurement_noise
    z2 = None if loop.z_row is None else float(loop.z_row @ P @ loop.z_row)
    J = None if z2 is None else y2 + weights.rho * u2 + weights.integral_weight * z2
    return {"J": J, "E_y2": y2, "E_u2": u2, "E_z2": z2}


def loop_report(loop: JumpLinearLoop, cfg: ExperimentConfig, weights: LQGWeights) -> dict:
    """J (:func:`stationary_cost`), the expected ISE of cfg's experiment, mean-square stability."""
    radius = spectral_radius(loop)
    stable = radius < 1.0
    doc = {"mean_square_stable": bool(stable), "spectral_radius": radius,
           "expected_ise": expected_ise(loop, cfg) if stable else None}
    doc.update(stationary_cost(loop, weights) if stable else _NO_COST)
    return doc


def analytic_cost(rst: RST, delays: DelayDistribution, cfg: ExperimentConfig | None = None,
                  process_noise: float = 0.0, measurement_noise: float = 0.0,
                  weights: LQGWeights | None = None) -> dict:
    """The whole report: expected ISE, mean-square stability (and the spectral radius), stationary variance, and
    with ``weights`` the stationary cost J of :func:`stationary_cost` (under the weights' own noises)."""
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
    if weights is not None:
        doc.update(stationary_cost(loop, weights) if stable else _NO_COST)
    return doc


_NO_COST = {"J": None, "E_y2": None, "E_u2": None, "E_z2": None}


def frozen_expected_ise(rst: RST, delays: DelayDistribution, cfg: ExperimentConfig) -> float | None:
    """:func:`analytic_cost`'s ``expected_ise`` alone (None when the loop is not mean-square stable), computed once
    per distinct controller, distribution and experiment (the seeds of a delay whose runs converge to one design,
    the LQG's, share it): :func:`frozen_expected_ises` of one."""
    return frozen_expected_ises([(rst, delays, cfg)])[0]


def frozen_expected_ises(requests: list[tuple[RST, DelayDistribution, ExperimentConfig]]) -> list[float | None]:
    """:func:`frozen_expected_ise` of each (rst, delays, cfg): the distinct ones not computed yet in this process,
    those of one experiment together (:func:`expected_ises`)."""
    keys = [(tuple(rst.R), tuple(rst.S), tuple(rst.T), tuple(delays.values_s), tuple(delays.probabilities),
             cfg.plant, cfg.h, cfg.n_samples, cfg.reference, tuple(cfg.ise_window_s))  # all that the cost reads
            for rst, delays, cfg in requests]
    if len(_FROZEN_COSTS) + len(keys) > FROZEN_COSTS_KEPT:
        _FROZEN_COSTS.clear()
    todo: dict[tuple, tuple[list, ExperimentConfig]] = {}  # the experiment's part of the key -> (keys, its cfg)
    loops: dict[tuple, JumpLinearLoop] = {}
    for key, (rst, delays, cfg) in zip(keys, requests):
        if key in _FROZEN_COSTS or key in loops:
            continue
        loop = closed_loop(cfg.plant, cfg.h, rst, delays)
        if spectral_radius(loop) < 1.0:
            loops[key] = loop
            todo.setdefault(key[6:], ([], cfg))[0].append(key)
        else:
            _FROZEN_COSTS[key] = None
    for group, cfg in todo.values():
        for key, value in zip(group, expected_ises([loops[key] for key in group], cfg)):
            _FROZEN_COSTS[key] = value
    return [_FROZEN_COSTS[key] for key in keys]


#: frozen_expected_ise's results kept in a process (a few hundred bytes each)
FROZEN_COSTS_KEPT = 4096
_FROZEN_COSTS: dict[tuple, float | None] = {}

#: the LQG designs canloop cost computes (``--controller NAME``): name -> (what it is designed for, told the delays)
LQG_DESIGNS = {
    "lqg": ("the delay distribution; the filter told each past delay (Nilsson's optimum)", True),
    "lqg-unreported": ("the delay distribution; the filter never told a delay (E[Gamma])", False),
    "lqg-zero": ("a constant delay 0 (the naive design that ignores the delay)", False),
    "lqg-mean": ("a constant delay at the distribution's mean (the naive design for the mean)", False),
}


def lqg_design_for(name: str, plant: ContinuousPlant, h: float, delays: DelayDistribution,
                   weights: LQGWeights) -> LQGDesign:
    """The design ``name`` of :data:`LQG_DESIGNS` for a plant whose delay has the distribution ``delays``."""
    from canloop.nodes.lqg_design import design_lqg

    if name not in LQG_DESIGNS:
        raise InputError(f"LQG design {name!r}: use one of {', '.join(LQG_DESIGNS)}")
    if name == "lqg-zero":
        return design_lqg(plant, h, [0.0], [1.0], weights, reported=False)
    if name == "lqg-mean":
        return design_lqg(plant, h, [delays.mean_s], [1.0], weights, reported=False)
    return design_lqg(plant, h, delays.values_s, delays.probabilities, weights, reported=LQG_DESIGNS[name][1])


def lqg_cost(name: str, delays: DelayDistribution, cfg: ExperimentConfig, weights: LQGWeights) -> dict:
    """The report of :func:`analytic_cost` for the LQG design ``name`` (:data:`LQG_DESIGNS`) on the plant of cfg
    whose delay has the distribution ``delays``: J, the expected ISE, mean-square stability, and the gains."""
    design = lqg_design_for(name, cfg.plant, cfg.h, delays, weights)
    loop = lqg_closed_loop(cfg.plant, cfg.h, design, delays)
    doc = loop_report(loop, cfg, weights)
    doc.update({
        "stationary_output_variance": (stationary_output_variance(loop, weights.process_noise,
                                                                  weights.measurement_noise)
                                       if doc["mean_square_stable"] else None),
        "process_noise_intensity": weights.process_noise,
        "measurement_noise_variance": weights.measurement_noise,
        "delay": {"points": len(delays.values_s), "mean_s": delays.mean_s, "std_s": delays.std_s},
        "lqg": {"design": name, "designed_for": LQG_DESIGNS[name][0], "reported_delays": design.reported,
                "L": [float(v) for v in design.L], "K": [float(v) for v in design.K],
                "design_delay_points": int(design.values_s.size)},
        "h": cfg.h, "ise_window_s": list(cfg.ise_window_s), "reference": cfg.reference.spec,
    })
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
