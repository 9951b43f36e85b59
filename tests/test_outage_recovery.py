"""Issue 9, the last runs model 1 lost: what the plant gets while the controller is gone (the substitution value),
what a restarted controller does first (it observes), how the loop comes back (a reference step from the output),
and that a predicted output never enters a regressor. None of it acts without a fault."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from canloop.busconf.codec import FrameCodec, Receiver
from canloop.busconf.messages import SUBSTITUTE_LIMIT, Actuated, Control, Measurement, Substitute
from canloop.faults.campaign import SCENARIOS, SUPERVISED_WATCHDOG, WATCHDOG, campaign_loop, run_scenario
from canloop.nodes.actuator import Actuator, WatchdogSettings
from canloop.nodes.controller import AdaptiveController
from canloop.nodes.identification import N_A
from canloop.config.experiment import ExperimentConfig
from canloop.sim.loop import simulate

SCENARIO = {s.name: s for s in SCENARIOS}
H = ExperimentConfig().h

# The supervised campaign's runs model 1 did not survive before this part of issue 9 (seeds 0-29; benchmark
# bench_faults.py --seeds 30): the watchdog held u(k) of a transient, a restarted controller started from a
# fictitious past, the recovery ran at the regulator's pace, a predicted output was identified on.
LOST_BEFORE = [(4, "burst-loss-2s"), (4, "controller-silent-2s"), (4, "controller-silent-safe"),
               (4, "controller-reinit"), (4, "babbling-node-2s"), (6, "corrupt-10pct"), (19, "loss-10pct"),
               (26, "burst-loss-2s"), (26, "controller-silent-2s"), (26, "controller-restart"),
               (26, "babbling-node-2s"), (29, "burst-loss-2s"), (29, "controller-silent-2s"),
               (29, "controller-silent-safe"), (29, "controller-reinit"), (29, "babbling-node-2s")]


def _controller(model=1, action="substitute", **settings):
    cfg = ExperimentConfig(model=model, watchdog=WatchdogSettings(periods=3, action=action, safe_value=0.0))
    return AdaptiveController(replace(cfg.controller_settings(), acknowledged=True, **settings), cfg.reference)


# --- the substitution value ------------------------------------------------------------------------------------


def test_the_substitution_value_holds_the_output_at_the_reference_under_the_estimate():
    c = _controller()
    control = c.on_measurement(Measurement(0, 0.0))
    sub = c.substitution(control)
    theta = c.design_theta()
    static_gain = math.fsum(theta[N_A:]) / (1.0 - theta[0] - theta[1])
    assert sub.k == control.k and sub.u == pytest.approx(c.last_r / static_gain)
    assert abs(sub.u) > 0.5  # r = 1 and the initial estimate's static gain 1
    clipped = _controller(u_limit=0.5)
    assert clipped.substitution(clipped.on_measurement(Measurement(0, 0.0))).u == math.copysign(0.5, sub.u)
    # u_next is what the controller itself would send for k + 1 on its model's prediction of y(k + 1)
    twin = _controller()
    twin.on_measurement(Measurement(0, 0.0))
    assert sub.u_next == pytest.approx(twin.on_timeout(1).u)
    for action in ("hold", "safe"):  # only the substitute action sends one
        other = _controller(action=action)
        assert other.substitution(other.on_measurement(Measurement(0, 0.0))) is None


def test_the_substitute_frame_is_protected_and_only_the_actuator_hears_it():
    codec = FrameCodec()
    msg = codec.encode_payload(Substitute(7, -1.0312, 0.25), counter=5)
    got = Receiver(codec, ("Control", "Substitute")).receive(msg)
    assert (got.k, got.u, got.u_next) == (7, pytest.approx(-1.031), pytest.approx(0.25))  # 0.001 per bit
    assert codec.quantiser("Substitute", "u")(SUBSTITUTE_LIMIT) == pytest.approx(SUBSTITUTE_LIMIT)
    with pytest.raises(ValueError):
        codec.quantiser("Substitute", "u_next")(SUBSTITUTE_LIMIT + 0.01)  # the controller clips to the range
    corrupted = msg.data[:]
    corrupted[6] ^= 0x10
    with pytest.raises(Exception, match="crc"):
        codec.decode(type(msg)(arbitration_id=msg.arbitration_id, is_extended_id=False, dlc=8, data=corrupted))
    sub_id = codec.spec("Substitute").frame_id
    assert sub_id in {f["can_id"] for f in codec.receive_filters("Actuator")}
    assert sub_id not in {f["can_id"] for f in codec.receive_filters("Controller")}
    assert codec.spec("Control").frame_id < codec.spec("Measurement").frame_id < sub_id  # never delays the loop


def test_the_actuator_writes_the_newest_substitute_when_it_trips_and_holds_without_one():
    wd = WatchdogSettings(periods=3, action="substitute")
    act = Actuator([0.1] * 50, H, watchdog=wd)
    assert act.on_watchdog(act.watchdog_deadline()) is None and act.tripped  # none received: it holds
    act = Actuator([0.1] * 50, H, watchdog=wd)
    a = act.on_control(0.01, Control(0, 0.7))
    act.apply(a)
    act.on_substitute(Substitute(0, 0.95, 0.5))
    act.on_substitute(Substitute(2, 1.05, 0.5))
    act.on_substitute(Substitute(1, 9.0, 0.5))  # older than the newest: not kept
    written = act.on_watchdog(act.watchdog_deadline())
    assert written == 1.05 and act.u == 1.05 and act.events["substituted"] == 1


def test_a_missed_control_frame_is_bridged_with_the_predicted_input_then_the_trip_substitutes():
    wd = WatchdogSettings(periods=3, action="substitute")
    delays = [0.05] * 50
    act = Actuator(delays, H, watchdog=wd)
    act.apply(act.on_control(0.002, Control(0, 0.7)))
    act.on_substitute(Substitute(0, 0.9, 1.3))
    # Control(1) is due at t_1 + 0.05 but counts as missed only 1.5 h after the last frame
    assert act.watchdog_deadline() == pytest.approx(0.002 + 1.5 * H)
    assert act.on_watchdog(0.002 + 1.4 * H) is None
    assert act.on_watchdog(0.002 + 1.5 * H) == 1.3 and not act.tripped and act.events["bridged"] == 1
    assert act.watchdog_deadline() == pytest.approx(0.002 + 3.5 * H)  # one step only: then the trip
    assert act.on_watchdog(0.002 + 3.5 * H) == 0.9 and act.tripped and act.events["substituted"] == 1
    late = Actuator([0.5 * H] + [0.9 * H] * 49, H, watchdog=wd)  # a long delay: at u(1)'s due instant
    late.apply(late.on_control(0.002, Control(0, 0.7)))
    late.on_substitute(Substitute(0, 0.9, 1.3))
    assert late.watchdog_deadline() == pytest.approx(H + 0.9 * H)
    on_time = Actuator(delays, H, watchdog=wd)  # Control(1) comes: nothing is bridged
    on_time.apply(on_time.on_control(0.002, Control(0, 0.7)))
    on_time.on_substitute(Substitute(0, 0.9, 1.3))
    on_time.on_control(H + 0.002, Control(1, 0.8))
    assert on_time.watchdog_deadline() == pytest.approx(H + 0.002 + 3.5 * H)  # only the trip, from Control(1) on


def test_a_silent_controller_leaves_the_plant_on_its_substitute_not_on_a_transient():
    """Model 1, seed 4: the frames stop at 16 s, just after the reference edge, where u(k) swings between -4.4 and
    +2.7. Holding u(15.84) = 2.05 drove y to +3 against r = -1 (ISE 31, the bound 13.1); the substitute, r A(1)/B(1)
    with r = -1, keeps y near the reference and the run is survived."""
    base = replace(ExperimentConfig(model=1, seed=4))
    held = run_scenario(SCENARIO["controller-silent-2s"], replace(campaign_loop(base), watchdog=WATCHDOG),
                        check_records=False)
    substituted = run_scenario(SCENARIO["controller-silent-2s"], campaign_loop(base), check_records=False)
    assert not held.survived and not held.checks["ise_bounded"]
    assert substituted.survived, substituted.checks
    tr = simulate(SCENARIO["controller-silent-2s"].configure(campaign_loop(base)))
    assert tr.events["actuator.substituted"] == 1
    assert tr.events["bus.injected.loss.Substitute"] >= 1  # a silent controller's substitutes are lost too


# --- a restarted controller observes first -------------------------------------------------------------------


def test_a_restarted_controller_observes_n_a_samples_then_controls_from_what_the_plant_holds():
    c = _controller()
    c.resume(theta=[1.75, -0.82, 0.0, 0.07])
    out = [c.on_measurement(Measurement(k, -2.0 - 0.3 * (k - 50))) for k in range(50, 54)]
    assert out[:N_A] == [None] * N_A and all(isinstance(o, Control) for o in out[N_A:])
    assert c.events["restart_observed"] == N_A
    theta = c.design_theta()
    substitute = c.last_r * (1.0 - theta[0] - theta[1]) / math.fsum(theta[N_A:])
    # the past inputs of the observed samples are the substitute the actuator writes; the outputs the measured ones
    assert c.history.u[N_A] == pytest.approx(substitute)
    assert c.history.y[:3] == (-2.9, -2.6, -2.3)
    hold = _controller(action="hold")
    hold.resume(theta=[1.75, -0.82, 0.0, 0.07])
    assert isinstance(hold.on_measurement(Measurement(50, -2.0)), Control)  # what the plant holds is unknown


# --- the return is a reference step ------------------------------------------------------------------------------


def test_off_control_the_reference_history_follows_the_output():
    c = _controller(action="safe")
    for k in range(3):
        c.on_measurement(Measurement(k, 0.1 * k))
        c.on_actuated(Actuated(k, 0.1, written=0b111 >> (3 - k)))
    for k in range(3, 10):  # no acknowledgement any more: the watchdog trips 4 samples after the last one
        c.on_measurement(Measurement(k, 0.5 + 0.01 * k))
    assert c.events["off_control"] == 1 and c.ledger.tripped_at == 6
    assert c.history.r[0] == pytest.approx(0.59) and c.history.r[1] == pytest.approx(0.58)  # the outputs, not r
    c.on_actuated(Actuated(9, 0.1, written=0))
    c.on_measurement(Measurement(10, 0.6))
    assert c.ledger.tripped_at is None and c.history.r[0] == c.last_r  # back in control: the reference itself


def test_the_fault_free_supervised_loop_is_the_papers_to_the_bit():
    """Substitute frames, the observing restart and the reference tracking act only after a fault."""
    for model, delay, seed in ((1, "rd100", 26), (2, "invgam", 7), (1, "ref", 0)):
        cfg = ExperimentConfig(model=model, delay=delay, seed=seed)
        paper, supervised = simulate(cfg), simulate(campaign_loop(cfg))
        assert supervised.y_true.tobytes() == paper.y_true.tobytes() and supervised.u.tobytes() == paper.u.tobytes()
        assert campaign_loop(cfg).watchdog == SUPERVISED_WATCHDOG
        assert not any(key.endswith(("off_control", "substituted", "restart_observed"))
                       for key in supervised.events)


# --- a predicted output is no measurement --------------------------------------------------------------------------


def test_a_predicted_output_never_enters_a_regressor():
    c = _controller(action="hold", measurement_timeout_s=0.02)
    for k in range(6):
        c.on_measurement(Measurement(k, 0.1 * k))
        c.on_actuated(Actuated(k, 0.1, written=0b1111))
    updates = c.estimator.rls.updates
    assert c.on_timeout(6) is not None  # y(6) predicted
    for k in (7, 8):  # phi(7) and phi(8) hold y(6): no update
        c.on_measurement(Measurement(k, 0.1 * k))
        c.on_actuated(Actuated(k, 0.1, written=0b1111))
    assert c.estimator.rls.updates == updates
    c.on_measurement(Measurement(9, 0.9))  # phi(9) = [y(8), y(7), u(8), u(7)]: measured and acknowledged
    assert c.estimator.rls.updates == updates + 1


# --- the runs model 1 lost ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed,scenario", LOST_BEFORE)
def test_the_runs_model_1_lost_are_survived(seed, scenario):
    row = run_scenario(SCENARIO[scenario], campaign_loop(ExperimentConfig(model=1, seed=seed)), check_records=False)
    assert row.survived, (row.checks, row.ise, row.ise_nominal)
