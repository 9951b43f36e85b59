"""Known answers for the plant: eqs. 14-19 against direct integrals, the issue's numbers, exact integration."""

import numpy as np
import pytest
from scipy import integrate, linalg

from canloop.errors import InputError
from canloop.plant import ContinuousPlant, PlantIntegrator, discrete_parameters, fractional_delay_matrices, paper_plant

H = 0.33


def test_state_space_is_eq1():
    A, B, C = paper_plant().state_space
    # C (sI - A)^-1 B at a few s equals 1.5 / (s^2 + 0.5 s + 1.5)
    for s in (0.3j, 1.0 + 2j, 2.0):
        g = C @ np.linalg.solve(s * np.eye(2) - A, B)
        assert g == pytest.approx(1.5 / (s * s + 0.5 * s + 1.5), rel=1e-12)


@pytest.mark.parametrize("tau", [0.0, 0.05, 0.165, 0.3])
def test_gammas_against_direct_integral(tau):
    A, B, _ = paper_plant().state_space
    Phi, gammas, d = fractional_delay_matrices(paper_plant(), H, tau)
    assert d == 0
    g2 = integrate.quad_vec(lambda s: linalg.expm(A * s) @ B, 0, H - tau)[0]  # eq. 16
    g3 = linalg.expm(A * (H - tau)) @ integrate.quad_vec(lambda s: linalg.expm(A * s) @ B, 0, tau)[0]  # eq. 17
    np.testing.assert_allclose(Phi, linalg.expm(A * H), rtol=1e-12)
    np.testing.assert_allclose(gammas[0], g2, atol=1e-12)
    np.testing.assert_allclose(gammas[1], g3, atol=1e-12)


def test_issue_parameters_at_half_period_and_zero():
    np.testing.assert_allclose(
        discrete_parameters(paper_plant(), H, H / 2, 3), [1.6993, -0.8479, 0.0198, 0.1110, 0.0177], atol=6e-5
    )
    np.testing.assert_allclose(discrete_parameters(paper_plant(), H, 0.0, 2), [1.6993, -0.8479, 0.0763, 0.0722], atol=6e-5)


def _simulate_delayed(tau, u, h=H):
    """y(k) of the plant with input delay tau, by exact integration of the piecewise-constant input."""
    p = PlantIntegrator(paper_plant())
    events = sorted([(k * h + tau, uk) for k, uk in enumerate(u)])
    y = []
    ei = 0
    for k in range(len(u)):
        while ei < len(events) and events[ei][0] <= k * h + 1e-12:
            p.apply_at(events[ei][0], events[ei][1])
            ei += 1
        p.advance_to(k * h)
        y.append(p.output())
    return np.array(y)


@pytest.mark.parametrize("tau", [0.1, 0.33, 0.5, 0.8])
def test_parameters_predict_the_delayed_plant_exactly(tau):
    """Delays of a period or more: integer plus fractional part; the difference equation reproduces the plant."""
    rng = np.random.default_rng(3)
    u = rng.standard_normal(60)
    y = _simulate_delayed(tau, u)
    nb = 2 + int(np.floor(tau / H + 1e-12)) + 1
    th = discrete_parameters(paper_plant(), H, tau, nb)
    pred = [th[0] * y[k - 1] + th[1] * y[k - 2] + sum(th[2 + i] * u[k - 1 - i] for i in range(nb)) for k in range(10, 60)]
    np.testing.assert_allclose(pred, y[10:], atol=1e-10)


def test_integrator_matches_fine_ode_solution():
    plant = paper_plant()
    A, B, C = plant.state_space
    switch = [(0.0, 1.0), (0.37, -2.0), (0.41, 0.5), (1.9, 3.0)]
    p = PlantIntegrator(plant, record=True)
    for t, u in switch:
        p.apply_at(t, u)
    p.advance_to(3.0)

    def u_of(t):
        return [u for ts, u in switch if ts <= t][-1]

    sol = integrate.solve_ivp(lambda t, x: A @ x + B * u_of(t), (0, 3.0), [0, 0], rtol=1e-11, atol=1e-12, max_step=0.001)
    assert p.output() == pytest.approx(C @ sol.y[:, -1], abs=1e-7)
    grid = np.linspace(0, 3.0, 31)
    ref = integrate.solve_ivp(lambda t, x: A @ x + B * u_of(t), (0, 3.0), [0, 0], t_eval=grid, rtol=1e-11, atol=1e-12, max_step=0.001)
    np.testing.assert_allclose(p.outputs(grid), C @ ref.y, atol=1e-7)


def test_defective_plant_falls_back_to_expm():
    plant = ContinuousPlant((1.0,), (1.0, 2.0, 1.0))  # double pole at -1: not diagonalisable
    p = PlantIntegrator(plant)
    p.apply_at(0.0, 1.0)
    p.advance_to(2.0)
    # step response of 1/(s+1)^2: 1 - e^-t (1 + t)
    assert p.output() == pytest.approx(1 - np.exp(-2.0) * 3.0, rel=1e-10)


@pytest.mark.parametrize("spec", ["1.5", "a/b", "1,2/1", "1/0,1", "/1,2"])
def test_bad_plant_specs(spec):
    with pytest.raises(InputError):
        ContinuousPlant.parse(spec)


def test_eq_10_against_python_control_zoh():
    """Model 1's exact parameters (eq. 10, tau = 0) equal python-control's zero-order-hold discretisation of eq. 1,
    an independent implementation."""
    import control

    G = control.tf([1.5], [1.0, 0.5, 1.5])
    Gd = control.sample_system(G, H, method="zoh")
    num = np.squeeze(Gd.num[0][0])
    den = np.squeeze(Gd.den[0][0])
    num, den = num / den[0], den / den[0]  # den = z^2 + c1 z + c2, num = n1 z + n2
    theta = discrete_parameters(paper_plant(), H, 0.0, 2)
    np.testing.assert_allclose(theta[:2], -den[1:], rtol=1e-10)
    np.testing.assert_allclose(theta[2:], num[-2:], rtol=1e-10)
