"""Issue 9: the loop keeps control under faults. Acknowledged inputs, the B(1) band, re-entry after an outage,
the outputs of missing samples, and that none of it moves the paper's loop when nothing is wrong."""

from __future__ import annotations

import hashlib
import math
from dataclasses import replace

import numpy as np
import pytest

from canloop.busconf.codec import FrameCodec
from canloop.busconf.messages import WRITTEN_BITS, Actuated, Control, Measurement
from canloop.faults.campaign import SCENARIOS, run_campaign, run_scenario
from canloop.nodes.actuator import Actuator
from canloop.nodes.controller import AdaptiveController, ControllerSettings
from canloop.nodes.identification import RecursiveLeastSquares
from canloop.config.experiment import BusFaults, ExperimentConfig, Reference
from canloop.sim.loop import simulate

SCENARIO = {s.name: s for s in SCENARIOS}


def _fingerprint(**fields) -> str:
    h = hashlib.sha256()
    for model in (1, 2):
        for delay in ("rd100", "invgam"):
            for seed in (0, 7, 26):
                tr = simulate(ExperimentConfig(model=model, delay=delay, seed=seed, **fields))
                h.update(tr.y_true.tobytes())
                h.update(tr.u.tobytes())
    return h.hexdigest()


def test_acknowledged_inputs_change_nothing_when_nothing_is_lost():
    """Every acknowledgement arrives before the next measurement, so the supervised loop is the paper's loop to
    the bit; and the guards that are always on (the B(1) band, re-entry, the gap fill) never act without faults."""
    assert _fingerprint(acknowledge=True) == _fingerprint()
    tr = simulate(ExperimentConfig(model=1, seed=26, acknowledge=True))  # the table's lowest B(1) estimate
    assert not any(k.endswith(("gain_projected", "reentered", "input_unacknowledged", "identification_paused"))
                   for k in tr.events), tr.events


def test_the_acknowledgement_says_which_earlier_samples_were_written():
    act = Actuator([0.1] * 20, 0.33, report=float)
    for k in (0, 1, 3, 4):  # sample 2's control frame never came
        a = act.on_control(k * 0.33 + 0.01, Control(k, float(k)))
        assert act.apply(a) == float(k)
    report = act.report(4, 4 * 0.33 + 0.1)
    assert report.k == 4 and report.written == 0b1101  # u(3), -, u(1), u(0): bit i is u(4 - 1 - i)
    codec = FrameCodec()
    back = codec.to_payload(codec.decode(codec.encode_payload(report)))
    assert (back.k, back.written) == (4, 0b1101) and back.delay_s == pytest.approx(0.1, abs=1e-6)
    assert WRITTEN_BITS == 4
    assert Actuator([0.1], 0.33).report(0, 0.1) is None  # the paper's actuator says nothing


def _controller(model: int = 2, **settings) -> AdaptiveController:
    cfg = ExperimentConfig(model=model)
    return AdaptiveController(replace(cfg.controller_settings(), acknowledged=True, **settings), cfg.reference)


def test_a_lost_control_frame_is_held_in_the_controllers_past_and_not_identified_on():
    c = _controller()
    sent = {}
    for k in range(6):
        sent[k] = c.on_measurement(Measurement(k, 0.1 * k)).u
        if k != 3:  # u(3)'s frame is lost: no acknowledgement
            c.on_actuated(Actuated(k, 0.1, written=sum(1 << i for i in range(4) if k - 1 - i not in (3,)
                                                        and k - 1 - i >= 0)))
    # by the measurement of 5, the acknowledgement of 4 said u(3) was not written: the plant held u(2)
    assert c.history.u[c.history.index(3)] == sent[2]
    assert c.events["input_not_written"] == 1
    paused = c.events["identification_paused"]
    c.on_measurement(Measurement(6, 0.6))  # phi(6) = [.., u(5), u(4), u(3)]: u(3) is known (held), so it identifies
    assert c.events["identification_paused"] == paused


def test_a_lost_acknowledgement_is_made_good_by_the_next():
    c = _controller()
    u = [c.on_measurement(Measurement(0, 0.0)).u]
    c.on_actuated(Actuated(0, 0.1))
    u.append(c.on_measurement(Measurement(1, 0.1)).u)  # its acknowledgement is lost
    u.append(c.on_measurement(Measurement(2, 0.2)).u)
    c.on_actuated(Actuated(2, 0.1, written=0b11))  # u(1) and u(0) were written
    assert c.history.u[:3] == (u[2], u[1], u[0]) and all(c.history.ok[1:3])
    assert c.events["input_not_written"] == 0


def test_an_input_never_acknowledged_is_taken_as_not_written_two_samples_on():
    c = _controller(model=1)
    u0 = c.on_measurement(Measurement(0, 0.0)).u
    c.on_actuated(Actuated(0, 0.1))
    c.on_measurement(Measurement(1, 0.1))  # u(1): no acknowledgement, ever
    c.on_measurement(Measurement(2, 0.2))
    c.on_measurement(Measurement(3, 0.3))  # now u(1) is two samples old: presumed not written, the plant held u(0)
    assert c.events["input_unacknowledged"] >= 1
    assert c.history.u[c.history.index(1)] == u0 and not c.history.ok[c.history.index(1)]


def test_the_projection_keeps_b1_in_its_band_and_moves_along_p():
    rls = RecursiveLeastSquares(2)
    rls.P = np.diag([1.0, 1.0, 4.0, 1.0, 1.0])
    rls.theta = [1.7, -0.85, -0.3, 0.1, 0.05]  # B(1) = -0.15: the wrong sign
    assert rls.project_gain(0.06, 0.37)
    th = rls.theta
    assert math.isclose(th[2:].sum(), 0.06, rel_tol=1e-12)
    assert np.allclose(th[:2], [1.7, -0.85])  # P has no coupling to the a's here: they do not move
    moved = th[2:] - np.array([-0.3, 0.1, 0.05])
    assert math.isclose(moved[0] / moved[1], 4.0)  # the b the data pinned least (largest P) moves most
    assert not rls.project_gain(0.06, 0.37)  # inside: nothing to do


def test_gain_band_is_centred_on_the_nominal_b1():
    c = _controller(model=1)
    b0 = sum(c.settings.rls.theta0[2:])
    assert c.estimator.gain_bounds == pytest.approx((b0 / 2.5, b0 * 2.5))
    assert _controller(gain_band=None).estimator.gain_bounds is None


def test_an_outage_of_measurements_is_re_entered_without_a_kick():
    """After the 2 s burst loss the controller re-enters from the present output (no derivative kick from a
    past it did not see), and the first u is what the plant holds plus the designed correction, not a jump."""
    cfg = replace(ExperimentConfig(model=2, seed=29, acknowledge=True), watchdog=None)
    tr = simulate(SCENARIO["burst-loss-2s"].configure(cfg))
    assert tr.events["controller.reentered"] == 1
    k = int(np.flatnonzero((tr.t > 18.0) & np.isfinite(tr.u))[0])  # the first control after the outage
    held = tr.u[np.flatnonzero((tr.t < 16.0) & np.isfinite(tr.t_act))[-1]]
    assert abs(tr.u[k] - held) < 5.0, (tr.u[k], held)


def test_a_silent_controller_no_longer_winds_up_with_acknowledged_inputs():
    """Model 1, seed 0, controller-silent-2s: without acknowledgements the controller believes its u(k) reach
    the plant through the 2 s, its integrator runs away and the ISE is 3.9 x the fault-free one; with them it
    knows the plant holds the last value, and the run is survived."""
    base = ExperimentConfig(model=1, seed=0)
    paper = run_scenario(SCENARIO["controller-silent-2s"], replace(base, acknowledge=False), check_records=False)
    supervised = run_scenario(SCENARIO["controller-silent-2s"], replace(base, acknowledge=True), check_records=False)
    assert not paper.survived and not paper.checks["ise_bounded"]
    assert supervised.survived, supervised.checks
    assert supervised.ise < paper.ise / 2


def test_the_loss_that_diverged_model_2_is_survived():
    """Model 2, seed 21, 10 % loss: before issue 9 the loop diverged (ISE 2.4e78); the gap fill and the B(1) band
    keep it, with and without acknowledgements."""
    for acknowledge in (False, True):
        row = run_scenario(SCENARIO["loss-10pct"], ExperimentConfig(model=2, seed=21, acknowledge=acknowledge),
                           check_records=False)
        assert row.survived, (acknowledge, row.checks, row.ise)


def test_lost_acknowledgements_are_faults_of_their_own_and_leave_the_loops_draws_alone():
    """The bus faults hit Actuated frames from a stream of their own: the loop's frames meet the same faults."""
    faults = BusFaults(loss=0.1, seed=3)
    plain = simulate(ExperimentConfig(model=2, seed=3, bus_faults=faults))
    acked = simulate(ExperimentConfig(model=2, seed=3, bus_faults=faults, acknowledge=True))
    for name in ("Measurement", "Control"):
        assert plain.events[f"bus.injected.loss.{name}"] == acked.events[f"bus.injected.loss.{name}"]
    assert acked.events.get("bus.injected.loss.Actuated", 0) > 0
    assert "bus.injected.loss.Actuated" not in plain.events
    with pytest.raises(Exception, match="must be one of"):
        BusFaults(loss=0.1, messages=("Heartbeat",))


def test_the_campaign_runs_the_supervised_loop_unless_told_not_to():
    doc = run_campaign(ExperimentConfig(), names=["loss-10pct"])
    assert doc["base"]["acknowledge"] is True
    assert run_campaign(ExperimentConfig(), names=["loss-10pct"], acknowledge=False)["base"]["acknowledge"] is False
    assert simulate(ExperimentConfig(reference=Reference(), acknowledge=True)).events.get(
        "controller.input_unacknowledged") is None


def test_a_late_measurement_is_predicted_and_the_real_one_then_dropped():
    c = _controller(measurement_timeout_s=0.02)
    for k in range(4):
        c.on_measurement(Measurement(k, 0.1 * k))
    updates = c.estimator.rls.updates
    predicted = c.on_timeout(4)
    assert predicted is not None and predicted.k == 4
    assert c.events["measurement_predicted"] == 1 and c.estimator.rls.updates == updates  # the identifier is not fed it
    assert c.on_measurement(Measurement(4, 0.4)) is None  # the real one, too late: u(4) is out already
    assert c.events["late_after_prediction"] == 1
    assert c.on_measurement(Measurement(5, 0.5)).k == 5
    assert c.on_timeout(5) is None  # not for a sample already measured
    # at most reentry_gap - 1 samples in a row: beyond that it is an outage (re-entry)
    assert c.on_timeout(6) is not None and c.on_timeout(7) is not None and c.on_timeout(8) is None


def test_the_measurement_lost_at_a_reference_edge_is_predicted_and_the_run_survived():
    """Model 2, seed 26, 10 % loss: Measurement 46 (the edge at 15.18 s) is lost. Waiting, the controller left
    the plant on u(45) for a period and the ISE was 2.1 x the fault-free run's; with the timeout it sends u(46)
    from the predicted y(46), and the supervised campaign survives it (the paper's loop does not)."""
    base = ExperimentConfig(model=2, seed=26)
    doc = run_campaign(base, names=["loss-10pct"])
    (row,) = doc["scenarios"]
    assert doc["base"]["measurement_timeout_s"] == 0.02
    assert row["survived"], row["checks"]
    assert row["details"]["events"]["controller.measurement_predicted"] >= 1
    (paper,) = run_campaign(base, names=["loss-10pct"], acknowledge=False)["scenarios"]
    assert not paper["survived"] and not paper["checks"]["ise_bounded"]
    tr = simulate(replace(base, measurement_timeout_s=0.02))
    assert "controller.measurement_predicted" not in tr.events  # every measurement came in time
    with pytest.raises(Exception, match="within the sampling period"):
        ExperimentConfig(measurement_timeout_s=0.5)
