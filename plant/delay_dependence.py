"""How the plant's numerator depends on the delay tau_k of each sample, when tau_k is known (eqs. 14-19).

Eq. 14 with a delay that changes from sample to sample is x(k+1) = Phi x(k) + Gamma_2(tau_k) u(k)
+ Gamma_3(tau_k) u(k-1), and Gamma_2 + Gamma_3 = Gamma_1 (eqs. 9, 16, 17: the two integrals split the period),
so the input over sample k is w(k) = Gamma_1 u(k) + Gamma_3(tau_k) (u(k-1) - u(k)). Eliminating x by
Cayley-Hamilton, with det(qI - Phi) = q^n + c_1 q^(n-1) + ... + c_n (eq. 19's denominator, a_i = -c_i):

    y(k) = sum_i a_i y(k-i) + sum_{m=1..n} [ b0_m u(k-m) + d_m(tau_(k-m)) (u(k-m-1) - u(k-m)) ]

    F_m = sum_{i=0..m-1} c_i Phi^(m-1-i)   (c_0 = 1),   b0_m = C F_m Gamma_1,   d_m(tau) = C F_m Gamma_3(tau)

b0 is eq. 10's numerator (the delay-free model); d_m carries the whole delay dependence, and d_m(0) = 0 because
Gamma_3(0) = 0. For a constant tau the coefficients of u(k-1) .. u(k-n-1) are b0_i - d_i(tau) + d_(i-1)(tau):
eq. 18's numerator, model 2's b of eq. 21 (checked against :func:`canloop.plant.model.discrete_parameters`).

Gamma_3(tau) = e^(A (h - tau)) int_0^tau e^(A s) ds B is not polynomial in tau; the identifier
(:mod:`canloop.nodes.compensation`) writes each d_m as a polynomial without constant term in s = tau / h,
d_m(tau) ~ sum_j p_(m,j) s^j, j = 1 .. :data:`BASIS_DEGREE`, which keeps the regression linear in the
parameters [a_1..a_n, b0_1..b0_n, p_(1,1..P), .., p_(n,1..P)]. For the paper's plant (h = 330 ms) the largest
error of the least-squares fit over [0, h) is 4e-4 at degree 2 (0.5 % of max |d_1|), 1.6e-5 at degree 3
(0.02 %), 3e-7 at degree 4 (tests/test_compensation.py computes them against
:func:`~canloop.plant.model.fractional_delay_matrices`).
"""

from __future__ import annotations

import functools

import numpy as np

from .model import ContinuousPlant, fractional_delay_matrices, zoh

#: degree of the polynomial basis in s = tau / h for d_m(tau): 3 (fit error 0.02 % of max |d_1| here)
BASIS_DEGREE = 3
#: points of [0, h) the basis is fitted on
FIT_POINTS = 200


@functools.lru_cache(maxsize=32)
def _structure(plant: ContinuousPlant, h: float):
    """(c, F, C, Gamma_1): the characteristic polynomial's coefficients [1, c_1 .. c_n], the matrices F_m."""
    Phi, gammas, _ = fractional_delay_matrices(plant, h, 0.0)
    _, _, C = plant.state_space
    n = Phi.shape[0]
    c = np.real(np.poly(Phi))
    F = []
    for m in range(1, n + 1):
        F.append(sum(c[i] * np.linalg.matrix_power(Phi, m - 1 - i) for i in range(m)))
    return c, F, C, gammas[0] + gammas[1]


def delay_terms(plant: ContinuousPlant, h: float, tau: float) -> np.ndarray:
    """[d_1(tau) .. d_n(tau)] = C F_m Gamma_3(tau), exactly (0 <= tau < h)."""
    _, F, C, _ = _structure(plant, h)
    _, gammas, d = fractional_delay_matrices(plant, h, tau)
    if d != 0:
        raise ValueError(f"delay {tau!r} s: the delay-dependent model holds delays in [0, h = {h:g} s)")
    return np.array([C @ Fm @ gammas[1] for Fm in F])


def delay_free_parameters(plant: ContinuousPlant, h: float) -> tuple[np.ndarray, np.ndarray]:
    """(a, b0): eq. 19's denominator (A = 1 - a_1 q^-1 - ...) and eq. 10's numerator, b0_m = C F_m Gamma_1."""
    c, F, C, G1 = _structure(plant, h)
    return -c[1:], np.array([C @ Fm @ G1 for Fm in F])


def basis(s: float, degree: int = BASIS_DEGREE) -> list[float]:
    """[s, s^2, .., s^degree] for s = tau / h (no constant: d_m(0) = 0); each power the product of the one before
    and s, so ``s`` may be a float or an array of N (lanes: :mod:`canloop.lanes`)."""
    out, v = [], 1.0
    for _ in range(degree):
        v = v * s
        out.append(v)
    return out


def _delay_terms_on_grid(plant: ContinuousPlant, h: float, points: int) -> tuple[np.ndarray, np.ndarray]:
    """(tau_i, d_m(tau_i)) on tau_i = i h / points: two matrix exponentials, the grid by the semigroup property
    (e^(M i delta) = (e^(M delta))^i for Van Loan's augmented M), so building a controller stays fast."""
    A, B, _ = plant.state_space
    n = A.shape[0]
    _, F, C, _ = _structure(plant, h)
    rows = np.array([C @ Fm for Fm in F])  # (n, n): d_m = rows[m] Gamma_3
    Phi, _ = zoh(A, B, h)
    step_Phi, step_int = zoh(A, B, h / points)
    E, integral = np.eye(n), np.zeros(n)  # e^(A tau), int_0^tau e^(A s) ds B
    taus, out = np.arange(points) * (h / points), np.empty((points, n))
    for i in range(points):
        # Gamma_3(tau) = e^(A (h - tau)) int_0^tau e^(A s) ds B = Phi e^(-A tau) int_0^tau ... (eq. 17)
        out[i] = rows @ (Phi @ np.linalg.solve(E, integral))
        integral = integral + E @ step_int
        E = E @ step_Phi
    return taus, out


@functools.lru_cache(maxsize=32)
def _fit(plant: ContinuousPlant, h: float, degree: int) -> tuple[np.ndarray, float]:
    taus, exact = _delay_terms_on_grid(plant, h, FIT_POINTS)  # (points, n)
    X = np.array([basis(t / h, degree) for t in taus])
    coef, *_ = np.linalg.lstsq(X, exact, rcond=None)  # (degree, n)
    return coef.T.copy(), float(np.max(np.abs(X @ coef - exact)))


def basis_coefficients(plant: ContinuousPlant, h: float, degree: int = BASIS_DEGREE) -> np.ndarray:
    """p (n x degree): the least-squares fit d_m(tau) ~ sum_j p[m-1, j-1] (tau/h)^j over [0, h)."""
    return _fit(plant, float(h), int(degree))[0].copy()


def basis_error(plant: ContinuousPlant, h: float, degree: int = BASIS_DEGREE) -> float:
    """The largest |fit - d_m(tau)| over the fit's points of [0, h), over m."""
    return _fit(plant, float(h), int(degree))[1]


def measured_parameters(plant: ContinuousPlant, h: float, degree: int = BASIS_DEGREE) -> np.ndarray:
    """theta = [a_1..a_n, b0_1..b0_n, p_(1,1..P), .., p_(n,1..P)] of the nominal plant: what the identifier of
    the measured-delay compensator converges to on noise-free data (up to the basis's fit error)."""
    a, b0 = delay_free_parameters(plant, h)
    return np.concatenate([a, b0, basis_coefficients(plant, h, degree).reshape(-1)])


def numerator(b0, d) -> list[float]:
    """[b_1 .. b_(n+1)], the coefficients of u(k-1) .. u(k-n-1) for a constant delay whose d_m are ``d``
    (or for the expected model, with d_m replaced by E[d_m]): b_i = b0_i - d_i + d_(i-1). Element by element, so
    each b0_i and d_i may be a float or an array of N (lanes)."""
    n = len(b0)
    b = [b0[i] - d[i] for i in range(n)] + [0.0]
    for i in range(n):
        b[i + 1] = b[i + 1] + d[i]
    return b
