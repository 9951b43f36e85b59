"""Numerics under stress: the identifier (eqs. 20-21) and the Diophantine design (eqs. 22-23) stay finite and
bounded through long runs without excitation, constant inputs, saturation and restarts."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from canloop.config.experiment import BusFaults, ExperimentConfig, Reference
from canloop.nodes.actuator import WatchdogSettings
from canloop.nodes.design import DesignRefused, DesignSpec, pole_placement
from canloop.nodes.identification import RecursiveLeastSquares, RLSSettings
from canloop.sim.loop import simulate


def test_covariance_windup_known_answer_without_excitation():
    """phi = 0 for 2000 samples: P = P0 / lambda^j while trace(P)/lambda <= trace_max. With P0 = 100 I (5 params)
    and lambda = 0.99 that is j <= ln(1e4 / 500) / ln(1 / 0.99) = 298.07: 298 divisions, then clamped."""
    rls = RecursiveLeastSquares(2, RLSSettings(forgetting=0.99, p0=100.0, trace_max=1e4))
    theta0 = rls.theta.copy()
    for _ in range(2000):
        rls.update([0.0] * 5, 0.3)
    divisions = math.floor(math.log(1e4 / 500.0) / math.log(1 / 0.99))
    assert divisions == 298
    assert rls.windup_clamps == 2000 - divisions
    assert np.trace(rls.P) == pytest.approx(500.0 / 0.99**divisions, rel=1e-9)
    assert rls.theta.tolist() == theta0.tolist()  # nothing to learn from phi = 0


def test_constant_regressor_keeps_p_bounded_and_theta_finite():
    """A plant at rest at a constant input: phi is the same vector every sample (one direction of excitation)."""
    true = np.array([1.6993, -0.8479, 0.0198, 0.1110, 0.0177])
    phi = [1.0, 1.0, 1.0, 1.0, 1.0]
    rls = RecursiveLeastSquares(2, RLSSettings(theta0=(1.5, -0.7, 0.1, 0.1, 0.0)))
    for _ in range(20_000):
        err = rls.update(phi, float(np.dot(phi, true)))
    assert abs(err) < 1e-9 and np.all(np.isfinite(rls.theta))
    assert np.trace(rls.P) <= rls.settings.trace_max * (1 + 1e-9)
    assert np.all(np.linalg.eigvalsh(rls.P) > -1e-9)  # still a covariance


finite = st.floats(-5.0, 5.0, allow_nan=False)


@settings(max_examples=150, deadline=None)
@given(st.lists(finite, min_size=4, max_size=4), st.one_of(st.just(None), finite))
def test_diophantine_solution_or_refusal(theta4, b3):
    """For any estimate, the design either satisfies A R + B S = Am Ao (1 - p_x q^-1)^(nb-2) (checked with numpy's
    convolution, independently of the solver) with finite R, S, T, or refuses; never an exception of another kind."""
    theta = theta4 if b3 is None else theta4 + [b3]
    spec = DesignSpec()
    try:
        rst = pole_placement(theta, spec)
    except DesignRefused:
        return
    A = np.array([1.0, -theta[0], -theta[1]])
    B = np.array([0.0] + theta[2:])
    lhs = np.convolve(A, rst.R)
    rhs_s = np.convolve(B, rst.S)
    n = max(lhs.size, rhs_s.size)
    total = np.pad(lhs, (0, n - lhs.size)) + np.pad(rhs_s, (0, n - rhs_s.size))
    target = spec.Am
    for _ in range(len(theta) - 4):
        target = np.convolve(target, [1.0, -spec.extra_pole])
    target = np.convolve(target, spec.Ao)
    target = np.pad(target, (0, n - target.size))
    assert np.all(np.isfinite(rst.R)) and np.all(np.isfinite(rst.S)) and np.all(np.isfinite(rst.T))
    scale = max(1.0, float(np.abs(rst.R).max()), float(np.abs(rst.S).max()))
    assert np.allclose(total, target, atol=1e-7 * scale * max(1.0, rst.condition))
    assert sum(rst.R) == pytest.approx(0.0, abs=1e-9 * scale)  # integral action: R(1) = 0


@pytest.mark.parametrize("theta", [
    [1.0, 0.0, 0.0, 0.0, 0.0],          # B = 0
    [0.5, 0.5, 1.0, -1.0, 0.0],          # B(1) = 0
    [1.8, -0.81, 0.1, -0.09, 0.0],       # A and B share the root q = 0.9
    [math.nan, 0.0, 0.1, 0.1, 0.0],
    [math.inf, 0.0, 0.1, 0.1, 0.0],
])
def test_degenerate_estimates_are_refused(theta):
    with pytest.raises(DesignRefused):
        pole_placement(theta, DesignSpec())


def _all_finite(tr) -> bool:
    produced = np.isfinite(tr.theta[:, 0])
    return bool(np.all(np.isfinite(tr.theta[produced])) and np.all(np.isfinite(tr.y_true))
                and np.all(np.isfinite(tr.u[np.isfinite(tr.t_meas_rx)])))


@pytest.mark.parametrize("model", [1, 2])
def test_long_run_constant_reference_without_excitation(model):
    """1000 s at r = +1 (no edge: nothing excites the identifier after the first transient)."""
    cfg = ExperimentConfig(model=model, delay="rd100", duration_s=1000.0,
                           reference=Reference("square", 1.0, edges_s=(1e9, 1e9 + 1)))
    tr = simulate(cfg)
    assert _all_finite(tr)
    late = tr.t > 900.0
    assert np.max(np.abs(tr.y_true[late] - 1.0)) < 1e-3  # still tracking, integral action intact
    assert np.max(np.abs(tr.u[late] - 1.0)) < 1e-3  # static gain of eq. 1 is 1


def test_long_saturated_run_does_not_wind_up():
    """400 s of a +-1 square that |u| <= 0.5 can never reach: u stays at the limit, the integrator does not wind
    up (the clipped u is what enters R's past), and when the reference turns, u leaves the limit at once."""
    period = 40.0
    edges = tuple(float(e) for e in (15.0, 15.0 + period / 2))
    cfg = ExperimentConfig(model=2, delay="rd75", duration_s=400.0, u_limit=0.5,
                           reference=Reference("square", 1.0, edges_s=edges))
    tr = simulate(cfg)
    assert _all_finite(tr)
    assert np.nanmax(np.abs(tr.u)) <= 0.5 and tr.events["controller.saturated"] > 100
    # u flipping between -0.5 and +0.5 drives the (underdamped) plant open loop: from +0.5 to -0.5 it overshoots
    # by the step overshoot of eq. 1, M_p = exp(-pi zeta / sqrt(1 - zeta^2)), zeta = 0.5 / (2 sqrt(1.5))
    zeta = 0.5 / (2 * math.sqrt(1.5))
    overshoot = math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))
    assert np.max(np.abs(tr.y_true)) <= 0.5 + overshoot + 0.02
    k_edge = int(np.ceil(edges[0] / cfg.h))
    assert tr.u[k_edge] < 0  # the sign flips with the reference: no wound-up integrator to unwind first


@pytest.mark.parametrize("mode", ["estimate", "initial"])
def test_many_restarts_and_faults_stay_finite(mode):
    """Ten controller restarts, 5 % frame loss and a watchdog over 200 s: finite, bounded, still tracking."""
    restarts = tuple((t, t + 0.9) for t in np.arange(10.0, 200.0, 19.0))
    cfg = ExperimentConfig(model=2, delay="rd100", duration_s=200.0, watchdog=WatchdogSettings(3),
                           controller_restarts=restarts, restart_from=mode, bus_faults=BusFaults(loss=0.05))
    tr = simulate(cfg)
    assert tr.events["controller.resumed"] == len(restarts)
    assert _all_finite(tr)
    assert np.max(np.abs(tr.y_true)) < 3.0
    tail = tr.t > 195.0
    assert np.max(np.abs(tr.r[tail] - tr.y_true[tail])) < 0.2
