"""The controller's parts, each through its public methods: the history, the estimator, the designer, the control
law and the supervision (:mod:`canloop.nodes.controller`'s docstring lists them)."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest

from canloop.busconf.messages import SUBSTITUTE_LIMIT, Actuated
from canloop.nodes.actuator import WatchdogSettings
from canloop.nodes.control_law import ControlLaw
from canloop.nodes.design import RST, Designer, DesignSpec
from canloop.nodes.estimator import Estimator
from canloop.nodes.history import LoopHistory
from canloop.nodes.identification import RLSSettings
from canloop.nodes.supervision import InputLedger, PredictionRun, RestartState

THETA = (1.6, -0.64, 0.05, 0.03)  # model 1 of a second-order plant: A = (1 - 0.8 q^-1)^2, B(1) = 0.08


def _history(*samples, depth=5):
    """A history with ``samples`` (y, u, r) pushed, oldest first."""
    h = LoopHistory(depth)
    for y, u, r in samples:
        h.push(y, u, r)
    return h


# --- LoopHistory ---------------------------------------------------------------------------------------------


def test_the_history_starts_at_rest_and_pushes_newest_first():
    h = LoopHistory(4)
    assert h.y == h.u == h.r == (0.0,) * 4 and h.ok == (True,) * 4 and h.hold == (False,) * 4
    assert h.head == -1 and h.known == 4 and h.depth == 4
    h.start(10)
    h.push(1.0, 2.0, 3.0, ok=False)
    h.push(1.5, 2.5, 3.5)
    assert h.head == 11  # samples 10 and 11
    assert h.y == (1.5, 1.0, 0.0, 0.0) and h.u == (2.5, 2.0, 0.0, 0.0) and h.r == (3.5, 3.0, 0.0, 0.0)
    assert h.ok == (True, False, True, True)
    assert h.index(11) == 0 and h.index(10) == 1 and h.index(12) is None and h.index(7) is None
    assert not h.applied(2) and h.applied(1)


def test_a_held_sample_follows_the_input_it_holds_when_that_input_becomes_known():
    h = _history((0.1, 1.0, 0.5), (0.2, 2.0, 0.5))
    h.hold_last(0.3)
    h.hold_last(0.4)
    assert h.u[:3] == (2.0, 2.0, 2.0) and h.hold[:3] == (True, True, False) and h.r[:2] == (0.5, 0.5)
    assert h.held_before(2) == 1.0 and h.held_before(h.depth - 1) == h.u[-1]
    h.set_input(2, 7.0, False)  # u of the last sent sample was not what the plant got: the holds follow it
    assert h.u[:4] == (7.0, 7.0, 7.0, 1.0) and h.ok[:4] == (False, False, False, True)


def test_known_samples_are_counted_and_forgotten():
    h = LoopHistory(3)
    h.forget()
    assert h.known == 0
    h.push(1.0, 0.0, 0.0)
    h.count()
    h.count()
    assert h.known == 2


def test_steady_state_fill_and_bumpless_reentry():
    h = _history((0.1, 1.0, 0.5), (0.2, 2.0, 0.6), depth=3)
    h.set_input(0, 2.0, False)
    h.reenter(0.9, 1.0)
    assert h.y == (0.9,) * 3 and h.r == (1.0,) * 3 and h.u == (2.0,) * 3
    assert h.ok == (False,) * 3 and h.hold == (True,) * 3
    h.fill_steady(0.4, 3.0, 0.5)
    assert h.y == (0.4,) * 3 and h.u == (3.0,) * 3 and h.r == (0.5,) * 3
    assert h.ok == (True,) * 3 and h.hold == (False,) * 3


def test_the_filled_outputs_share_the_correction_in_proportion():
    h = _history((1.0, 0.0, 0.0), (2.0, 0.0, 0.0), (3.0, 0.0, 0.0), depth=4)
    h.correct_outputs(2, 0.5)
    assert h.y == (3.5, 2.25, 1.0, 0.0)


# --- Estimator -----------------------------------------------------------------------------------------------


def _estimator(model=1, theta=THETA, band=2.5):
    return Estimator(model, RLSSettings(theta0=theta), 2, band, Counter())


def test_the_gain_band_is_centred_on_the_initial_b1_with_its_sign():
    assert _estimator().gain_bounds == pytest.approx((0.08 / 2.5, 0.08 * 2.5))
    assert _estimator(theta=(1.6, -0.64, -0.05, -0.03)).gain_bounds == pytest.approx((-0.2, -0.032))
    assert _estimator(band=None).gain_bounds is None
    assert _estimator().samples_needed == 2 and _estimator(model=2).samples_needed == 3
    assert _estimator(model=2).inputs_needed == 3


def test_prediction_and_static_input_of_the_estimate():
    e = _estimator()
    h = _history((0.5, 1.0, 0.0), (0.7, 2.0, 0.0))  # y(k-1) = 0.7, y(k-2) = 0.5, u(k-1) = 2, u(k-2) = 1
    assert e.predict(h) == pytest.approx(1.6 * 0.7 - 0.64 * 0.5 + 0.05 * 2.0 + 0.03 * 1.0, abs=1e-15)
    assert e.static_input(2.0) == pytest.approx(2.0 * 0.04 / 0.08)
    assert _estimator(theta=(1.6, -0.64, 0.05, -0.05)).static_input(1.0) is None  # B(1) = 0


def test_the_estimator_reaches_the_exact_parameters_on_noise_free_data():
    truth = np.array(THETA)
    e = _estimator(theta=(1.0, 0.0, 0.1, 0.1), band=None)
    h = LoopHistory(5)
    rng = np.random.default_rng(3)
    for _ in range(1000):  # the slow plant's outputs are nearly collinear: RLS needs many samples
        u = float(rng.normal())
        y = float(truth @ np.array([h.y[0], h.y[1], h.u[0], h.u[1]]))
        e.identify(0, y, h)
        h.push(y, u, 0.0)
    assert np.allclose(e.theta, truth, rtol=0.0, atol=1e-5)
    assert e.design_model() == e.theta_list()


def test_an_estimate_leaving_the_gain_band_is_projected_back_and_counted():
    e = _estimator()
    h = _history((0.0, 1.0, 0.0), (0.0, 1.0, 0.0))  # phi = [0, 0, 1, 1]: only the b's move
    e.identify(0, -5.0, h)  # y far below: B(1) would turn negative
    assert e.events["gain_projected"] == 1
    assert math.fsum(e.theta_list()[2:]) == pytest.approx(0.08 / 2.5)
    e.set_theta(THETA)
    assert e.theta_list() == list(THETA)


# --- Designer ------------------------------------------------------------------------------------------------


def test_the_design_solves_the_diophantine_equation_with_integral_action():
    spec = DesignSpec()
    rst = Designer(spec, 2).initial(THETA)
    A = [1.0, -THETA[0], -THETA[1]]
    B = [0.0, THETA[2], THETA[3]]
    assert rst.R[0] == 1.0 and sum(rst.R) == pytest.approx(0.0, abs=1e-12)  # monic, (1 - q^-1) a factor
    closed = np.polynomial.polynomial.polyadd(np.convolve(A, rst.R), np.convolve(B, rst.S))
    assert np.allclose(closed, spec.closed_loop(2, 2), atol=1e-12)


def test_a_refused_design_keeps_the_last_good_one():
    d = Designer(DesignSpec(), 2, Counter())
    assert d.initial((1.6, -0.64, 0.0, 0.0)) is None and d.events["design_refused"] == 0  # B = 0: refused
    good = d.redesign(THETA)
    assert good is not None and d.rst is good
    assert d.redesign((1.6, -0.64, 0.0, 0.0)) is good and d.events["design_refused"] == 1


# --- ControlLaw ----------------------------------------------------------------------------------------------


def test_the_control_law_over_the_history():
    rst = RST(R=(1.0, -0.5), S=(2.0, -1.0), T=(0.5, 0.25), condition=1.0)
    h = _history((0.3, 4.0, 1.0))  # y(k-1) = 0.3, u(k-1) = 4, r(k-1) = 1
    # u = T0 r + T1 r(k-1) - S0 y - S1 y(k-1) - R1 u(k-1)
    assert ControlLaw.compute(rst, h, 0.2, 2.0) == pytest.approx(0.5 * 2 + 0.25 * 1 - 2 * 0.2 + 1.0 * 0.3 + 0.5 * 4)
    assert ControlLaw.compute(None, h, 0.2, 2.0) == 4.0  # no design yet: the last input


def test_the_limits_clip_and_count():
    law = ControlLaw(2.0, Counter())
    assert law.limit(-3.0) == -2.0 and law.limit(1.5) == 1.5 and law.events["saturated"] == 1
    assert law.clip_fallback(5.0) == 2.0
    assert ControlLaw().limit(1e6) == 1e6
    assert ControlLaw().clip_fallback(-1e6) == -SUBSTITUTE_LIMIT


# --- InputLedger ---------------------------------------------------------------------------------------------


def _sent_history(ledger, us, depth=6):
    """Samples 0.. with inputs ``us`` sent (not known applied), each recorded in the ledger."""
    h = LoopHistory(depth)
    h.start(0)
    for k, u in enumerate(us):
        h.push(0.0, u, 0.0, ok=False)
        ledger.sent(k, u)
    return h


def test_an_acknowledgement_settles_the_input_and_its_written_bits():
    ledger = InputLedger(None, Counter())
    h = _sent_history(ledger, [1.0, 2.0, 3.0])
    ledger.on_actuated(Actuated(2, 0.1, written=0b10), h)  # u(2) written, u(1) not, u(0) written
    assert h.u[:3] == (3.0, 1.0, 1.0) and h.ok[:3] == (True, True, True)
    assert ledger.last_acknowledged == 2 and ledger.pending == {}
    assert ledger.events["input_not_written"] == 1


def test_an_unacknowledged_input_is_presumed_lost_and_restored_if_written_after_all():
    ledger = InputLedger(None, Counter())
    h = _sent_history(ledger, [1.0, 2.0, 3.0])
    ledger.on_actuated(Actuated(0, 0.1), h)
    ledger.presume_lost_before(2, h)  # u(1) not acknowledged by now: the plant held u(0)
    assert ledger.presumed_lost == {1: 2.0} and ledger.pending == {2: 3.0}
    assert h.u[h.index(1)] == 1.0 and not h.ok[h.index(1)]
    ledger.on_actuated(Actuated(2, 0.1, written=0b1), h)  # u(1) was written after all
    assert ledger.events["acknowledged_late"] == 1 and h.u[h.index(1)] == 2.0 and h.ok[h.index(1)]
    assert not ledger.off_control


def test_the_watchdogs_trip_takes_the_plant_off_control_until_a_later_input_is_written():
    ledger = InputLedger(WatchdogSettings(periods=3, action="safe", safe_value=-1.0), Counter())
    h = _sent_history(ledger, [1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    ledger.on_actuated(Actuated(0, 0.1), h)
    ledger.presume_lost_before(6, h)  # u(1)..u(5) lost; the watchdog trips 4 samples after the last written one
    assert ledger.tripped_at == 4 and ledger.off_control and ledger.events["off_control"] == 1
    assert h.u[h.index(4)] == h.u[h.index(5)] == -1.0  # the safe value
    assert h.u[h.index(3)] == h.u[h.index(1)] == 1.0  # held before the trip
    ledger.on_actuated(Actuated(5, 0.1), h)
    assert ledger.tripped_at is None and h.u[h.index(5)] == 6.0


def test_a_missed_control_after_a_written_one_is_bridged_by_its_substitute():
    ledger = InputLedger(WatchdogSettings(action="substitute"), Counter())
    h = _sent_history(ledger, [1.0, 2.0])
    ledger.keep_substitute(0, 0.7, 1.5, h.depth)
    ledger.on_actuated(Actuated(0, 0.1), h)
    ledger.presume_lost_before(2, h)
    assert h.u[h.index(1)] == 1.5 and not h.ok[h.index(1)]  # u(1|0), the bridging value
    for k in range(1, 20):
        ledger.keep_substitute(k, 0.0, 0.0, h.depth)
    assert sorted(ledger.substitutes)[0] == 0  # the last acknowledged input's is kept for the inference
    ledger.sent(19, 0.0)
    ledger.on_actuated(Actuated(19, 0.1), h)  # no longer in the history, but acknowledged
    ledger.keep_substitute(20, 0.0, 0.0, h.depth)
    assert sorted(ledger.substitutes)[0] == 20 - h.depth


# --- RestartState, PredictionRun -----------------------------------------------------------------------------


def test_a_restart_waits_then_observes_its_samples():
    s = RestartState()
    assert not s.resuming and not s.observe()
    s.resume(2)
    assert s.resuming
    s.started()
    assert not s.resuming and [s.observe() for _ in range(3)] == [True, True, False]


def test_the_run_of_predicted_samples():
    run = PredictionRun()
    assert run.allows(2) and run.length == 0
    run.extend(2)
    assert not run.allows(2) and run.allows(3)
    run.end()
    assert run.length == 0
