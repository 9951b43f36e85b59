"""RLS convergence to the exact parameters of eqs. 10 and 14-19, and its guards."""

import numpy as np
import pytest

from canloop.nodes.identification import RLSSettings, RecursiveLeastSquares
from canloop.plant import discrete_parameters, paper_plant
from tests.test_plant import H, _simulate_delayed


def _identify(model, tau, n=1500, forgetting=0.99):
    # n: the prior's weight decays as 0.99^n (3e-7 at 1500), so the estimate is the data's alone
    rng = np.random.default_rng(7)
    u = np.sign(rng.standard_normal(n))  # PRBS-like, persistently exciting
    y = _simulate_delayed(tau, u)
    rls = RecursiveLeastSquares(model, RLSSettings(forgetting=forgetting, theta0=(0.0,) * (4 if model == 1 else 5)))
    for k in range(3, n):
        phi = rls.regressor([y[k - 1], y[k - 2]], [u[k - 1], u[k - 2], u[k - 3]])
        rls.update(phi, y[k])
    return rls.theta


def test_model2_converges_to_eqs_14_19_at_half_period():
    np.testing.assert_allclose(_identify(2, H / 2), [1.6993, -0.8479, 0.0198, 0.1110, 0.0177], atol=1e-4)


def test_model1_converges_to_eq_10_without_delay():
    np.testing.assert_allclose(_identify(1, 0.0), [1.6993, -0.8479, 0.0763, 0.0722], atol=1e-4)


def test_model2_converges_for_other_delays():
    for tau in (0.05, 0.25):
        np.testing.assert_allclose(_identify(2, tau), discrete_parameters(paper_plant(), H, tau, 3), atol=1e-6)


def test_covariance_stays_bounded_without_excitation():
    rls = RecursiveLeastSquares(2, RLSSettings(theta0=(1.7, -0.85, 0.02, 0.11, 0.02), trace_max=1e4))
    for _ in range(5000):  # a constant regressor carries no information in 4 of 5 directions
        rls.update(np.array([1.0, 1.0, 0.5, 0.5, 0.5]), 0.85)
    assert np.all(np.isfinite(rls.P)) and np.all(np.isfinite(rls.theta))
    assert np.trace(rls.P) <= 1e4 / 0.99 + 1e-6
    assert rls.windup_clamps > 0
    unguarded = RecursiveLeastSquares(2, RLSSettings(theta0=(1.7, -0.85, 0.02, 0.11, 0.02), trace_max=np.inf))
    for _ in range(2000):
        unguarded.update(np.array([1.0, 1.0, 0.5, 0.5, 0.5]), 0.85)
    assert np.trace(unguarded.P) > 1e6  # what the guard prevents: P grows as 0.99^-k


def test_non_finite_data_leave_the_estimate_alone():
    rls = RecursiveLeastSquares(1, RLSSettings(theta0=(1.0, 0.0, 0.1, 0.1)))
    before = rls.theta.copy()
    assert np.isnan(rls.update(np.array([np.nan, 0, 0, 0]), 1.0))
    assert np.isnan(rls.update(np.array([1.0, 0, 0, 0]), np.inf))
    np.testing.assert_array_equal(rls.theta, before)


def test_theta0_size_is_checked():
    with pytest.raises(ValueError):
        RLSSettings(theta0=(1.0, 2.0, 3.0)).initial_theta(2)


def _run_controller(prepare: bool, cfg_kwargs: dict, ys, skip=()):
    """u(k) and theta(k) of a controller fed measurements ys (samples in ``skip`` missing), with or without the
    node processes' prepare_next after each Control."""
    from canloop.busconf.messages import Measurement
    from canloop.config.experiment import ExperimentConfig
    from canloop.config.setup import LoopSetup

    ctl = LoopSetup(ExperimentConfig(**cfg_kwargs)).controller()
    calls = {"gain": 0}
    gain = ctl.rls._gain

    def counted(phi):
        calls["gain"] += 1
        return gain(phi)

    ctl.rls._gain = counted
    out = []
    for k, y in enumerate(ys):
        if k in skip:
            continue
        c = ctl.on_measurement(Measurement(k, y))
        out.append((k, None if c is None else c.u.hex(), [v.hex() for v in ctl.theta_list()]
                    if hasattr(ctl, "theta_list") else [float(v).hex() for v in ctl.theta]))
        if prepare:
            ctl.prepare_next()
    return out, calls["gain"], ctl.rls.updates


@pytest.mark.parametrize("cfg_kwargs", [dict(model=2, delay="rd100", seed=3), dict(model=1, delay="ref", seed=5),
                                        dict(model=2, delay="rd75", seed=8)])
def test_the_prepared_gain_changes_no_bit_and_is_used(cfg_kwargs):
    """The node processes compute the next RLS gain after a Control frame is sent (issue 26): u and theta equal to
    the last bit to the controller that computes it inside the update, and the update then computes no gain of its
    own (one per sample, the prepared one, not two) unless the history changed under it (the gap)."""
    rng = np.random.default_rng(1)
    ys = list(np.cumsum(rng.normal(0, 0.05, 60)))
    plain, plain_gains, updates = _run_controller(False, cfg_kwargs, ys, skip=(30, 31))
    prepared, prepared_gains, updates_p = _run_controller(True, cfg_kwargs, ys, skip=(30, 31))
    assert prepared == plain
    assert updates_p == updates > 40
    assert plain_gains == updates  # without prepare: every update computes its gain
    # with it: one gain per prepare (one per Control sent), none inside the updates that found theirs prepared
    controls = sum(1 for _k, u, _th in prepared if u is not None)
    assert prepared_gains < updates + controls - 30
