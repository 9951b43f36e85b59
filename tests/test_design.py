"""Pole placement: the Diophantine identity, integral action, the closed-loop poles, and the guards."""

import cmath
import math

import numpy as np
import pytest

from canloop.nodes.design import DesignRefused, DesignSpec, diophantine, discrete_second_order, pole_placement
from canloop.plant import discrete_parameters, paper_plant

H = 0.33


def _poly_add(p, q):
    n = max(len(p), len(q))
    return np.pad(p, (0, n - len(p))) + np.pad(q, (0, n - len(q)))


def test_am_has_the_discretised_poles():
    s = complex(-0.7 * 1.8, 1.8 * math.sqrt(1 - 0.49))
    z = cmath.exp(s * H)
    Am = discrete_second_order(1.8, 0.7, H)
    # 1 + c1 q^-1 + c2 q^-2 = (1 - z q^-1)(1 - conj(z) q^-1)
    np.testing.assert_allclose(Am, [1.0, -2 * z.real, abs(z) ** 2], rtol=1e-12)


@pytest.mark.parametrize("model,tau", [(1, 0.0), (2, 0.165), (2, 0.3), (1, 0.2)])
def test_diophantine_identity_and_integral_action(model, tau):
    nb = 2 if model == 1 else 3
    theta = discrete_parameters(paper_plant(), H, tau, nb)
    spec = DesignSpec()
    rst = pole_placement(theta, spec)
    A = np.r_[1.0, -theta[:2]]
    B = np.r_[0.0, theta[2:]]
    lhs = _poly_add(np.convolve(A, rst.R), np.convolve(B, rst.S))
    rhs = np.convolve(spec.Am, spec.observer(nb))
    np.testing.assert_allclose(lhs, np.pad(rhs, (0, len(lhs) - len(rhs))), atol=1e-10)
    assert sum(rst.R) == pytest.approx(0.0, abs=1e-12)  # R(1) = 0: the (1 - q^-1) factor
    assert len(rst.R) == nb + 1 and len(rst.S) == 3
    # unit static gain of the reference response B T / (A R + B S)
    assert B.sum() * sum(rst.T) / rhs.sum() == pytest.approx(1.0, rel=1e-12)


def test_model1_control_law_has_the_form_of_eq_22():
    theta = discrete_parameters(paper_plant(), H, 0.0, 2)
    R = pole_placement(theta, DesignSpec()).R
    r11 = R[1] + 1.0  # R = 1 + (r11 - 1) q^-1 - r11 q^-2
    assert R[2] == pytest.approx(-r11)


def test_common_factor_is_refused():
    # A = (1 - 0.5 q^-1)(1 - 0.8 q^-1), B = q^-1 (1 - 0.5 q^-1): a common factor
    A = np.convolve([1, -0.5], [1, -0.8])
    theta = np.r_[-A[1:], [1.0, -0.5]]
    with pytest.raises(DesignRefused):
        pole_placement(theta, DesignSpec())


def test_zero_static_gain_is_refused():
    with pytest.raises(DesignRefused):
        pole_placement(np.array([1.7, -0.85, 0.1, -0.1]), DesignSpec())


def test_diophantine_against_hand_solution():
    # A = 1 - 0.5 q^-1 (first order), B = q^-1 -> A(1-q^-1) R' + B S = 1 with R' = 1, S = s0 + s1 q^-1:
    # (1 - 1.5 q^-1 + 0.5 q^-2) + s0 q^-1 + s1 q^-2 = 1  ->  s0 = 1.5, s1 = -0.5
    R, S, _ = diophantine(np.array([1.0, -0.5]), np.array([0.0, 1.0]), np.array([1.0]))
    np.testing.assert_allclose(R, [1.0, -1.0])
    np.testing.assert_allclose(S, [1.5, -0.5])
