"""Continuous plant and its exact discretisation (eqs. 1, 5-19).

Symbols follow the paper: h the sampling period, tau the sampling-to-actuation delay, Phi = e^{A h},
Gamma_1 (eq. 9), Gamma_2 and Gamma_3 (eqs. 16, 17). The paper writes y(t) = x(t) (eqs. 6, 13) for a second-order
plant; we read that as y = C x with x = [y, dy/dt] (controllable-canonical / phase-variable form), which is what makes
the transfer functions of eqs. 10 and 18 second order.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from canloop import paper
from canloop.errors import InputError


@dataclass(frozen=True)
class ContinuousPlant:
    """dx/dt = A x + B u(t - tau), y = C x (eqs. 5-6, 12-13), from a transfer function num/den in s."""

    num: tuple[float, ...]
    den: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.den) < 2 or self.den[0] == 0:
            raise InputError(f"plant denominator {self.den!r}: need degree >= 1 and a non-zero leading coefficient")
        if len(np.trim_zeros(np.asarray(self.num, float), "f")) >= len(self.den):
            raise InputError(f"plant {self.num!r}/{self.den!r}: must be strictly proper (deg num < deg den)")
        if not all(np.isfinite(self.num)) or not all(np.isfinite(self.den)):
            raise InputError(f"plant {self.num!r}/{self.den!r}: coefficients must be finite numbers")

    @cached_property
    def state_space(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A, B, C) with x = [y, dy/dt, ...] when the numerator is a constant (phase-variable form)."""
        den = np.asarray(self.den, float) / self.den[0]
        num = np.asarray(self.num, float) / self.den[0]
        n = len(den) - 1
        num = np.trim_zeros(num, "f")
        if len(num) == 1:
            # y = x1, x_{i+1} = dx_i/dt: the reading of eq. 6 (y is a state).
            A = np.zeros((n, n))
            A[:-1, 1:] = np.eye(n - 1)
            A[-1, :] = -den[:0:-1]
            B = np.zeros(n)
            B[-1] = num[0]
            C = np.zeros(n)
            C[0] = 1.0
            return A, B, C
        from scipy import signal  # imported here: it costs every node process 0.5 s at start-up

        A, B, C, _ = signal.tf2ss(num, den)
        return A, B[:, 0], C[0]

    @property
    def order(self) -> int:
        return len(self.den) - 1

    @property
    def dc_gain(self) -> float:
        return float(self.num[-1] / self.den[-1]) if self.den[-1] != 0 else float("inf")

    @classmethod
    def parse(cls, spec: str) -> "ContinuousPlant":
        """Parse ``"NUM/DEN"`` with comma- or space-separated coefficients, e.g. ``"1.5/1,0.5,1.5"``."""
        try:
            num_s, den_s = spec.split("/")
            num = tuple(float(v) for v in num_s.replace(",", " ").split())
            den = tuple(float(v) for v in den_s.replace(",", " ").split())
        except ValueError:
            raise InputError(
                f"plant {spec!r}: expected NUM/DEN with coefficients highest power first, e.g. '1.5/1,0.5,1.5'"
            ) from None
        if not num or not den:
            raise InputError(f"plant {spec!r}: numerator and denominator need at least one coefficient each")
        return cls(num, den)


def paper_plant() -> ContinuousPlant:
    """G(s) = 1.5 / (s^2 + 0.5 s + 1.5), eq. 1."""
    return ContinuousPlant(paper.PLANT_NUM, paper.PLANT_DEN)


def zoh(A: np.ndarray, B: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """(e^{A t}, int_0^t e^{A s} ds B): eqs. 8-9 for t = h; the building block of eqs. 15-17.

    Computed exactly with Van Loan's augmented matrix exponential, valid for any A (singular, defective).
    """
    from scipy import linalg  # here, not at the top: the sensor, actuator and recorder processes never need it

    n = A.shape[0]
    E = linalg.expm(van_loan_matrix(A, B) * t)
    return E[:n, :n], E[:n, n]


def van_loan_matrix(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Van Loan's augmented matrix M = [[A, B], [0, 0]] ((n + 1) x (n + 1)): e^(M t) = [[e^(A t), Gamma(t)],
    [0, 1]] with Gamma(t) = int_0^t e^(As) ds B, exactly, for any A (singular, defective)."""
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n], M[:n, n] = A, np.asarray(B, float).reshape(-1)
    return M


def process_noise_covariance(A: np.ndarray, B: np.ndarray, h: float) -> np.ndarray:
    """int_0^h e^{As} B B' e^{A's} ds: the covariance over one period of unit-intensity continuous white noise at
    the plant input (Van Loan's augmented matrix exponential)."""
    from scipy.linalg import expm

    n = A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -A
    M[:n, n:] = np.outer(B, B)
    M[n:, n:] = A.T
    E = expm(M * h)
    return E[n:, n:].T @ E[:n, n:]


def fractional_delay_matrices(
    plant: ContinuousPlant, h: float, tau: float
) -> tuple[np.ndarray, list[np.ndarray], int]:
    """Phi_2 (eq. 15) and the input matrices of eq. 14 for a delay tau, which may exceed h.

    With tau = d h + tau' (0 <= tau' < h): y(kh + h) = Phi x(kh) + Gamma_2(tau') u(kh - d h)
    + Gamma_3(tau') u(kh - (d + 1) h). For d = 0 this is eq. 14 exactly; the integer part shifts both terms.
    Returns (Phi, [Gamma for u(k), u(k-1), ...], d) with the list of length d + 2.
    """
    if not np.isfinite(tau) or tau < 0:
        raise InputError(f"delay {tau!r} s: must be a finite number >= 0")
    if not np.isfinite(h) or h <= 0:
        raise InputError(f"sampling period {h!r} s: must be a finite number > 0")
    A, B, _ = plant.state_space
    d = int(np.floor(tau / h + 1e-12))
    frac = max(tau - d * h, 0.0)
    Phi, _ = zoh(A, B, h)
    Phi_hmt, Gamma2 = zoh(A, B, h - frac)  # eq. 16: int_0^{h - tau} e^{As} ds B
    _, int_tau = zoh(A, B, frac)
    Gamma3 = Phi_hmt @ int_tau  # eq. 17: e^{A (h - tau)} int_0^tau e^{As} ds B
    gammas = [np.zeros_like(Gamma2) for _ in range(d)] + [Gamma2, Gamma3]
    return Phi, gammas, d


def discrete_parameters(plant: ContinuousPlant, h: float, tau: float, n_b: int) -> np.ndarray:
    """Exact ARX parameters theta = [a_1..a_n, b_1..b_nb] of the delayed plant, in the order of eqs. 20-21.

    y(k) = a_1 y(k-1) + ... + a_n y(k-n) + b_1 u(k-1) + ... + b_nb u(k-nb), i.e. A(q^-1) = 1 - a_1 q^-1 - ...
    as eq. 19 prints it. The numerator is the transfer function of eq. 18 (eq. 10 when tau = 0); when it needs
    more b terms than n_b, the trailing ones are dropped (that is model 1's error under delay), when fewer, it is
    zero-padded. Computed via the characteristic polynomial and C adj(qI - Phi) Gamma_i, independently of the
    identifier that is expected to converge to it.
    """
    return _discrete_parameters(plant, float(h), float(tau), int(n_b)).copy()


@functools.lru_cache(maxsize=256)
def _discrete_parameters(plant: ContinuousPlant, h: float, tau: float, n_b: int) -> np.ndarray:
    Phi, gammas, _ = fractional_delay_matrices(plant, h, tau)
    _, _, C = plant.state_space
    n = Phi.shape[0]
    den = np.poly(Phi)  # det(qI - Phi) = q^n + c_1 q^{n-1} + ... ; A(q^-1) = 1 + c_1 q^-1 + ...
    a = -np.real(den[1:])
    b = np.zeros(n + len(gammas))  # coefficients of q^-1, q^-2, ...
    for i, Gamma in enumerate(gammas):
        # C (qI - Phi)^-1 Gamma = N(q) / det(qI - Phi), N of degree n-1: N = det(qI - Phi + Gamma C) - det(qI - Phi)
        # (the matrix determinant lemma; scipy.signal.ss2tf's formula for one input and D = 0, without importing
        # scipy.signal, which costs a node process 0.5 s of start-up here and 20 s in the emulated test guest)
        num = np.poly(Phi - np.outer(Gamma, C)) - den
        num = np.real(num)[-n:]  # q^{n-1} .. q^0
        # divided by q^n: q^{n-1-j} -> q^{-(1+j)}; the u(k-i) term adds i more delays.
        b[i : i + n] += num
    b = b[:n_b] if len(b) >= n_b else np.concatenate([b, np.zeros(n_b - len(b))])
    return np.concatenate([a, b])
