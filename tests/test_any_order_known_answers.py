"""Known answers for a plant of any order n (issue 21, point 5), each computed outside the code under test.

1. The discrete model theta = [a_1..a_n, b_1..b_nb] (eqs. 10, 14-19) of plants of order 1 to 4, against
   (a) the delayed plant's sampled state space built here, state [x(k); u(k-1)], with Gamma_2 and Gamma_3 each
       from one augmented matrix exponential (Gamma_3 as int_{h - tau}^{h} e^{A s} ds B, not canloop's product of
       eq. 17), its transfer function by scipy.signal.ss2tf, and A(q^-1) also from the continuous poles
       (prod (1 - e^{p h} q^-1), no matrix at all);
   (b) python-control's ZOH: ``sample_system(tf(num, den), h, "zoh")`` at tau = 0, and for tau > 0 the modified
       z-transform built from python-control's ZOH: y(kh) of the plant delayed by tau = d h + tau' is the
       undelayed plant's output tau' before the sample, i.e. (h - tau') after the instant (k - d - 1) h. That is
       the output map C e^{A (h - tau')}, feed-through C Gamma(h - tau') (both from ``sample_system`` at
       h - tau'), and d + 1 delay states: a second construction, splitting the output instead of the input.
2. Pole placement (section 3.2) for n = 1..4 and both models, theta the exact model: the Diophantine identity
   A R + B S = Am Ao (fill) coefficient by coefficient; the eigenvalues of the EXACT sampled plant (its own state
   space, with the delayed input for model 2) closed by the designed R, S (a state-space realisation of the
   controller written here) at the designed locations; and the static gain from r to y equal to 1.
3. RLS (eqs. 20-21) on noise-free data of that state space reaching the parameters of 1(a) for n = 1 and 3.

Tolerances. The coefficients are O(1) sums and differences of matrix-exponential entries that the methods compute
to a few ulps of the largest one: measured agreement is 8e-15 absolute. The relative part (1e-9) covers the tiny
coefficients (b_1 of 1/(s + 1)^3 at tau = 0.9 h is 3e-5, a difference of O(1) numbers); the absolute part (1e-12)
bounds everything else. The characteristic polynomial of the closed loop agrees to 6e-13 (|S| reaches 180 for
n = 3, 4, so A_cl's entries are that large): tolerance 1e-9. Eigenvalues: simple, separated roots move by about
eps ||A_cl|| times their condition number (measured up to 9e-11, for n = 4): tolerance 1e-8. A root of
multiplicity m moves by eps^(1/m) (m = 6 at the origin for n = 4's model 2 under the paper's p_x = 0: 2e-3
measured), so where the design repeats poles the test compares the characteristic polynomial's coefficients,
which stay well conditioned, instead of its roots, and the roots only where they are simple and 0.05 apart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import control
import numpy as np
import pytest
from scipy import linalg, signal

from canloop.nodes.design import DesignSpec, pole_placement
from canloop.nodes.identification import RLSSettings, RecursiveLeastSquares, n_b
from canloop.plant.model import ContinuousPlant, discrete_parameters

H = 0.33
RTOL, ATOL = 1e-9, 1e-12


@dataclass(frozen=True)
class Plant:
    """A test plant given by its gain, zeros and poles, so that its discrete poles e^{p h} are known exactly."""

    name: str
    gain: float
    zeros: tuple[complex, ...]
    poles: tuple[complex, ...]

    @property
    def num(self) -> tuple[float, ...]:
        return tuple(self.gain * np.real(np.poly(self.zeros))) if self.zeros else (self.gain,)

    @property
    def den(self) -> tuple[float, ...]:
        return tuple(np.real(np.poly(self.poles)))

    @property
    def n(self) -> int:
        return len(self.poles)

    def canloop(self) -> ContinuousPlant:
        return ContinuousPlant(self.num, self.den)


_WD2 = math.sqrt(1.5 - 0.25**2)
PLANTS = [
    Plant("lag 2/(s+1)", 2.0, (), (-1.0,)),
    Plant("integrator 1/(s^2+s)", 1.0, (), (0.0, -1.0)),
    Plant("zero (s+1.5)/(s^2+0.5s+1.5)", 1.0, (-1.5,), (complex(-0.25, _WD2), complex(-0.25, -_WD2))),
    Plant("repeated 1/(s+1)^3", 1.0, (), (-1.0, -1.0, -1.0)),
    Plant("fourth 2(s+3)/((s+0.5)(s+2)(s^2+s+3.86))", 2.0, (-3.0,), (-0.5, -2.0, -0.5 + 1.9j, -0.5 - 1.9j)),
]
PLANT_IDS = [f"n{p.n}-{p.name.split()[0]}" for p in PLANTS]


def _assert_coefficients(got, expected, what):
    np.testing.assert_allclose(got, expected, rtol=RTOL, atol=ATOL, err_msg=what)


# --- 1. the discrete model ---------------------------------------------------------------------------------------


def _integral(A, B, t):
    """int_0^t e^{A s} ds B: the top-right block of expm([[A, B], [0, 0]] t) (Van Loan)."""
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n], M[:n, n] = A, B
    return linalg.expm(M * t)[:n, n]


def sampled_delayed_plant(plant: Plant, h: float, tau: float):
    """(Ad, Bd, Cd) of the plant with its input delayed by 0 <= tau < h, sampled at h: state [x(k); u(k-1)].

    Over [kh, kh + h) the input is u(k-1) until kh + tau, then u(k): x(k+1) = Phi x(k) + Gamma_2 u(k)
    + Gamma_3 u(k-1), Gamma_2 = int_0^{h - tau} e^{As} ds B, Gamma_3 = int_{h - tau}^{h} e^{As} ds B.
    """
    A, B, C, _ = signal.tf2ss(plant.num, plant.den)  # scipy's realisation, not canloop's
    B, C = B[:, 0], C[0]
    n = A.shape[0]
    Phi = linalg.expm(A * h)
    Gamma2 = _integral(A, B, h - tau)
    Gamma3 = _integral(A, B, h) - Gamma2
    Ad = np.zeros((n + 1, n + 1))
    Ad[:n, :n], Ad[:n, n] = Phi, Gamma3
    return Ad, np.r_[Gamma2, 1.0], np.r_[C, 0.0]


def independent_theta(plant: Plant, h: float, tau: float) -> np.ndarray:
    """[a_1..a_n, b_1..b_{n+1}] from the transfer function of :func:`sampled_delayed_plant` (scipy.signal.ss2tf).

    Its denominator is q det(qI - Phi) (the u(k-1) state is a pole at 0); divided by q^{n+1} both polynomials read
    as coefficients of q^0, q^-1, ..., q^-(n+1).
    """
    Ad, Bd, Cd = sampled_delayed_plant(plant, h, tau)
    num, den = signal.ss2tf(Ad, Bd[:, None], Cd[None, :], np.zeros((1, 1)))
    num, den = num[0] / den[0], den / den[0]
    n = plant.n
    assert den[-1] == pytest.approx(0.0, abs=1e-14) and num[0] == pytest.approx(0.0, abs=1e-14)
    return np.r_[-den[1 : n + 1], num[1:]]


TAUS = [0.0, 0.4 * H, 0.9 * H]


@pytest.mark.parametrize("tau", TAUS, ids=["tau0", "tau0.4h", "tau0.9h"])
@pytest.mark.parametrize("plant", PLANTS, ids=PLANT_IDS)
def test_discrete_model_against_the_augmented_matrix_exponential(plant, tau):
    n = plant.n
    expected = independent_theta(plant, H, tau)
    # A(q^-1) = prod (1 - e^{p h} q^-1) from the continuous poles alone
    from_poles = -np.real(np.poly(np.exp(np.asarray(plant.poles) * H)))[1:]
    _assert_coefficients(expected[:n], from_poles, "the test's two denominators disagree")
    model2 = discrete_parameters(plant.canloop(), H, tau, n_b(2, n))
    _assert_coefficients(model2, expected, f"model 2 (nb = {n + 1}) at tau = {tau}")
    # model 1 keeps eq. 10's n numerator terms: the exact model at tau = 0, the first n terms otherwise
    model1 = discrete_parameters(plant.canloop(), H, tau, n_b(1, n))
    _assert_coefficients(model1, expected[: 2 * n], f"model 1 (nb = {n}) at tau = {tau}")
    if tau == 0.0:
        assert expected[-1] == pytest.approx(0.0, abs=1e-15)  # no delay, no extra coefficient
    else:
        assert abs(expected[-1]) > 1e-4  # the fractional dead time's coefficient is there to be checked


def _q_inverse(tf, n_den):
    """(den, num) of a python-control SISO transfer function as coefficients of q^0 .. q^-n_den, den monic."""
    num, den = np.atleast_1d(np.squeeze(tf.num[0][0])), np.atleast_1d(np.squeeze(tf.den[0][0]))
    assert len(den) == n_den + 1
    num = np.r_[np.zeros(n_den + 1 - len(num)), num]
    return den / den[0], num / den[0]


def control_theta(plant: Plant, h: float, tau: float) -> tuple[np.ndarray, np.ndarray]:
    """(a, b) from python-control: ``sample_system(..., "zoh")`` at tau = 0; the modified z-transform otherwise."""
    G = control.tf(list(plant.num), list(plant.den))
    n = plant.n
    if tau == 0.0:
        den, num = _q_inverse(control.sample_system(G, h, method="zoh"), n)
        return -den[1:], num[1:]
    d = int(math.floor(tau / h + 1e-12))
    frac = tau - d * h
    sys = control.tf2ss(G)
    at_h = control.sample_system(sys, h, method="zoh")
    early = control.sample_system(sys, h - frac, method="zoh")  # e^{A (h - tau')}, Gamma(h - tau')
    shifted = control.ss(at_h.A, at_h.B, sys.C @ early.A, sys.C @ early.B, h)
    delays = control.tf([1.0], [1.0] + [0.0] * (d + 1), h)  # q^-(d + 1)
    den, num = _q_inverse(control.ss2tf(shifted) * delays, n + d + 1)
    assert np.all(np.abs(den[n + 1 :]) < 1e-14)  # the delay states are poles at 0
    return -den[1 : n + 1], num[1:]


@pytest.mark.parametrize("tau", [0.0, 0.4 * H, 0.9 * H, 1.4 * H, 2.0 * H], ids=["tau0", "0.4h", "0.9h", "1.4h", "2h"])
@pytest.mark.parametrize("plant", PLANTS, ids=PLANT_IDS)
def test_discrete_model_against_python_control(plant, tau):
    a, b = control_theta(plant, H, tau)
    nb = len(b)  # n at tau = 0, n + d + 1 beyond: every non-zero numerator term
    theta = discrete_parameters(plant.canloop(), H, tau, nb)
    _assert_coefficients(theta[: plant.n], a, "denominator")
    _assert_coefficients(theta[plant.n :], b, f"numerator at tau = {tau}")
    if tau == 0.0:
        assert nb == n_b(1, plant.n)


# --- 2. pole placement -------------------------------------------------------------------------------------------


def _exact_plant_and_theta(plant: Plant, model: int, tau_model2: float = 0.4 * H):
    """The exact sampled plant (model 1: tau = 0, model 2: tau = 0.4 h) and theta, its exact model from canloop."""
    tau = 0.0 if model == 1 else tau_model2
    theta = discrete_parameters(plant.canloop(), H, tau, n_b(model, plant.n))
    _assert_coefficients(theta, independent_theta(plant, H, tau)[: len(theta)], "the plant under design")
    return sampled_delayed_plant(plant, H, tau), theta


def _closed_loop(plant_ss, R, S, T=(0.0,)):
    """(A_cl, B_cl, C_cl) from r to y of the sampled plant under R u = T r - S y.

    The controller is realised in transposed direct form II: with R, S, T padded to degree m,
    u(k) = t_0 r - s_0 y + z_1(k),  z_i(k+1) = t_i r - s_i y - r_i u(k) + z_{i+1}(k)  (z_{m+1} = 0).
    Without T (the regulator) m = deg R = nb, the controller's minimal order; T of higher degree (the observer
    Ao for n >= 3) adds states at the origin that r alone drives.
    """
    Ap, Bp, Cp = plant_ss
    m = max(len(R), len(S), len(T)) - 1
    R, S, T = (np.r_[np.asarray(p, float), np.zeros(m + 1 - len(p))] for p in (R, S, T))
    assert R[0] == 1.0
    e1 = np.eye(m)[0]
    k = len(Ap)
    Acl = np.zeros((k + m, k + m))
    Acl[:k, :k] = Ap - S[0] * np.outer(Bp, Cp)
    Acl[:k, k:] = np.outer(Bp, e1)
    Acl[k:, :k] = np.outer(-S[1:] + R[1:] * S[0], Cp)
    Acl[k:, k:] = np.eye(m, k=1) - np.outer(R[1:], e1)
    Bcl = np.r_[Bp * T[0], T[1:] - R[1:] * T[0]]
    Ccl = np.r_[Cp, np.zeros(m)]
    return Acl, Bcl, Ccl


def _designed_poles(spec: DesignSpec, n: int, nb: int) -> np.ndarray:
    """Where section 3.2 and nodes/design.py's docstring put the n + nb closed-loop poles, computed here."""
    def pair(w, z):
        s = complex(-z * w, w * math.sqrt(1.0 - z * z))
        return [np.exp(s * spec.h), np.exp(s.conjugate() * spec.h)]

    am = np.exp(np.asarray(spec.am_poles) * spec.h) if spec.am_poles else pair(spec.wm, spec.zm)
    room = n + nb - len(am)
    if spec.ao_poles:
        ao = list(np.exp(np.asarray(spec.ao_poles) * spec.h))
    else:
        ao = pair(spec.wo, spec.zo) if room >= 2 else [math.exp(-spec.wo * spec.h)] * room
    return np.r_[am, ao, [spec.extra_pole] * (room - len(ao))]


def _rst_for(plant: Plant, model: int, spec: DesignSpec):
    plant_ss, theta = _exact_plant_and_theta(plant, model)
    n, nb = plant.n, n_b(model, plant.n)
    rst = pole_placement(theta, spec, n)
    return plant_ss, theta, rst, n, nb


def _poly_add(p, q):
    k = max(len(p), len(q))
    return np.pad(p, (0, k - len(p))) + np.pad(q, (0, k - len(q)))


@pytest.mark.parametrize("model", [1, 2])
@pytest.mark.parametrize("plant", PLANTS, ids=PLANT_IDS)
def test_diophantine_identity_coefficient_by_coefficient(plant, model):
    spec = DesignSpec(h=H)
    _, theta, rst, n, nb = _rst_for(plant, model, spec)
    A = np.r_[1.0, -theta[:n]]
    B = np.r_[0.0, theta[n:]]
    lhs = _poly_add(np.convolve(A, rst.R), np.convolve(B, rst.S))
    rhs = spec.closed_loop(nb, n)
    assert len(rhs) == n + nb + 1 and len(rst.R) == nb + 1 and len(rst.S) == n + 1
    np.testing.assert_allclose(lhs, np.pad(rhs, (0, len(lhs) - len(rhs))), rtol=0, atol=1e-9)
    # and the right-hand side is the polynomial of the designed poles
    np.testing.assert_allclose(rhs, np.real(np.poly(_designed_poles(spec, n, nb))), rtol=0, atol=1e-12)
    assert rst.R[0] == 1.0 and abs(sum(rst.R)) < 1e-12  # monic, with the factor (1 - q^-1)


@pytest.mark.parametrize("model", [1, 2])
@pytest.mark.parametrize("plant", PLANTS, ids=PLANT_IDS)
def test_closed_loop_characteristic_polynomial_of_the_exact_plant(plant, model):
    """The paper's design (p_x = 0): poles repeated at the origin, so the characteristic polynomial is compared.

    det(zI - A_cl) = z prod (z - p_i): the closed loop has n + 1 + nb states (the plant's x and u(k-1), the
    controller's nb) and A R + B S degree n + nb. The extra pole at 0 is model 2's u(k-1), held by both the plant
    and the controller; for model 1 (tau = 0, Gamma_3 = 0) it is the u(k-1) state that feeds nothing."""
    spec = DesignSpec(h=H)
    plant_ss, _, rst, n, nb = _rst_for(plant, model, spec)
    Acl, _, _ = _closed_loop(plant_ss, rst.R, rst.S)
    expected = np.r_[_designed_poles(spec, n, nb), 0.0]
    assert len(Acl) == len(expected)
    np.testing.assert_allclose(np.poly(Acl), np.real(np.poly(expected)), rtol=0, atol=1e-9)


DISTINCT = {
    # (plant index, model, spec): every designed pole simple and away from the others
    "n1-m1-default": (0, 1, DesignSpec(h=H)),
    "n1-m2-default": (0, 2, DesignSpec(h=H)),
    "n2-m2-px0.2": (2, 2, DesignSpec(h=H, extra_pole=0.2)),
    "n2int-m1-explicit": (1, 1, DesignSpec(h=H, am_poles=(-1.0 + 1.0j, -1.0 - 1.0j), ao_poles=(-2.5, -3.5))),
    "n3-m1-explicit-px": (3, 1, DesignSpec(h=H, extra_pole=0.2, am_poles=(-1.2 + 1.2j, -1.2 - 1.2j),
                                           ao_poles=(-3.0, -4.0 + 1.0j, -4.0 - 1.0j))),
    "n4-m2-explicit-px": (4, 2, DesignSpec(h=H, extra_pole=0.2, am_poles=(-1.5 + 1.0j, -1.5 - 1.0j),
                                           ao_poles=(-2.5 + 0.8j, -2.5 - 0.8j, -3.2, -3.8 + 1.5j, -3.8 - 1.5j,
                                                     -6.5))),
}


def _sorted_roots(z):
    z = np.asarray(z, complex)
    return z[np.lexsort((np.round(z.imag, 6), np.round(z.real, 6)))]


@pytest.mark.parametrize("case", list(DISTINCT), ids=list(DISTINCT))
def test_closed_loop_eigenvalues_are_the_designed_poles(case):
    index, model, spec = DISTINCT[case]
    plant = PLANTS[index]
    plant_ss, _, rst, n, nb = _rst_for(plant, model, spec)
    Acl, _, _ = _closed_loop(plant_ss, rst.R, rst.S)
    expected = np.r_[_designed_poles(spec, n, nb), 0.0]  # 0: u(k-1), as in the test above; simple here
    assert len(Acl) == len(expected)
    gaps = np.abs(expected[:, None] - expected[None, :]) + np.eye(len(expected))
    assert gaps.min() > 0.05, "the case is meant to have separated roots"
    np.testing.assert_allclose(_sorted_roots(np.linalg.eigvals(Acl)), _sorted_roots(expected), rtol=0, atol=1e-8)


@pytest.mark.parametrize("model", [1, 2])
@pytest.mark.parametrize("plant", PLANTS, ids=PLANT_IDS)
def test_static_gain_from_reference_to_output_is_one(plant, model):
    spec = DesignSpec(h=H)
    plant_ss, theta, rst, n, nb = _rst_for(plant, model, spec)
    A1, B1 = 1.0 - theta[:n].sum(), theta[n:].sum()
    R1, S1, T1 = sum(rst.R), sum(rst.S), sum(rst.T)
    assert T1 * B1 / (A1 * R1 + B1 * S1) == pytest.approx(1.0, rel=1e-9)
    # the same from the exact plant's closed loop: y(inf) / r = C (I - A_cl)^-1 B_cl (zero steady-state error)
    Acl, Bcl, Ccl = _closed_loop(plant_ss, rst.R, rst.S, rst.T)
    assert np.max(np.abs(np.linalg.eigvals(Acl))) < 1.0
    assert Ccl @ np.linalg.solve(np.eye(len(Acl)) - Acl, Bcl) == pytest.approx(1.0, rel=1e-9)


# --- 3. identification -------------------------------------------------------------------------------------------


def _prbs(n_samples: int) -> np.ndarray:
    """A maximum-length PRBS, levels +-1: a 7-bit LFSR (x^7 + x^6 + 1, period 127), persistently exciting of
    order far above the 2n + 1 parameters."""
    state = [1] * 7
    out = np.empty(n_samples)
    for k in range(n_samples):
        out[k] = 1.0 if state[6] else -1.0
        state = [state[6] ^ state[5]] + state[:6]
    return out


@pytest.mark.parametrize("model", [1, 2])
@pytest.mark.parametrize("plant", [PLANTS[0], PLANTS[3]], ids=["n1", "n3"])
def test_rls_reaches_the_exact_parameters_on_noise_free_data(plant, model):
    """Forgetting 0.99 (section 4) from theta = 0: the prior's weight decays as 0.99^k (8e-14 after 3000 samples),
    so the estimate is the data's alone; measured error 2e-12. (With forgetting 1 it would decay only as
    1 / (p0 k): 4e-1 after 3000 samples for n = 3 with P(0) = 100 I.) Model 2's data carry a constant delay of
    0.7 h, so its extra coefficient b_(n+1) is 0.37 for n = 1 and 9e-4 for n = 3."""
    n = plant.n
    tau = 0.0 if model == 1 else 0.7 * H
    Ad, Bd, Cd = sampled_delayed_plant(plant, H, tau)
    u = _prbs(3000)
    x = np.zeros(len(Ad))
    y = np.empty(len(u))
    for k, uk in enumerate(u):
        y[k] = Cd @ x
        x = Ad @ x + Bd * uk
    nb = n_b(model, n)
    rls = RecursiveLeastSquares(model, RLSSettings(forgetting=0.99, theta0=(0.0,) * (n + nb)), order=n)
    for k in range(nb, len(u)):
        rls.update(rls.regressor(y[k - 1 :: -1][:n], u[k - 1 :: -1][:nb]), y[k])
    expected = independent_theta(plant, H, tau)[: n + nb]
    if model == 2:
        assert abs(expected[-1]) > 5e-4  # the delay's coefficient is really there, 500 times the tolerance
    np.testing.assert_allclose(rls.theta, expected, rtol=0, atol=1e-6)
