"""Issue 5 in virtual time: the actuator's watchdog, sequence supervision, late frames, bus faults, intruders,
and the campaign that measures them. Known answers are worked out from the timing rules by hand, not read
from the code under test."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from canloop.busconf.canbus import PeriodicSource, frame_time_s
from canloop.cli.app import main
from canloop.config.experiment import BusFaults, ExperimentConfig
from canloop.nodes.actuator import Actuator, WatchdogSettings
from canloop.busconf.messages import Control
from canloop.plant.integrator import PlantIntegrator
from canloop.sim.loop import simulate

H = 0.33
WD = WatchdogSettings(periods=3)


class LoggingPlant(PlantIntegrator):
    """The exact plant, logging every input change (t, u) the actuator makes."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.inputs: list[tuple[float, float]] = []

    def apply_at(self, t, u):
        self.inputs.append((float(t), float(u)))
        return super().apply_at(t, u)


def _plant_log():
    made = []

    def build(plant, record=True):
        p = LoggingPlant(plant, record=record)
        made.append(p)
        return p

    return build, made


# --- the actuator's watchdog, on its own ------------------------------------------------------------------------


def test_watchdog_trips_after_periods_plus_margin_and_recovers():
    act = Actuator([0.1] * 100, H, watchdog=WatchdogSettings(periods=3, margin=0.5))
    assert act.watchdog_deadline() == pytest.approx(3.5 * H)  # armed from t0 = 0
    act.on_control(0.002, Control(0, 1.0))
    assert act.watchdog_deadline() == pytest.approx(0.002 + 3.5 * H)
    assert act.on_watchdog(0.002 + 3.5 * H - 1e-6) is None and not act.tripped
    assert act.on_watchdog(0.002 + 3.5 * H) is None  # hold: nothing new to write
    assert act.tripped and act.events["watchdog_trip"] == 1
    assert act.watchdog_deadline() is None  # one trip per outage
    assert act.on_watchdog(5.0) is None and act.events["watchdog_trip"] == 1
    a = act.on_control(5 * H + 0.002, Control(5, 2.0))
    assert not act.tripped and act.events["watchdog_recover"] == 1
    assert act.events["missing"] == 4  # samples 1..4 never came
    assert act.apply(a) == 2.0


def test_watchdog_safe_value_and_pending_actuations_are_dropped():
    act = Actuator([3.0] * 10, H, watchdog=WatchdogSettings(periods=2, action="safe", safe_value=-0.25))
    a = act.on_control(0.002, Control(0, 1.0))  # due at 3.0 s: after the trip at 0.002 + 2.5 h
    assert act.on_watchdog(0.002 + 2.5 * H) == -0.25 and act.u == -0.25
    assert act.apply(a) is None and act.events["watchdog_dropped"] == 1  # the safe action wins


@pytest.mark.parametrize("bad", [dict(periods=0), dict(action="brake"), dict(margin=1.0), dict(safe_value=math.nan)])
def test_watchdog_settings_are_checked(bad):
    with pytest.raises(ValueError):
        WatchdogSettings(**bad)


def test_watchdog_off_by_default_keeps_results_identical():
    a = simulate(ExperimentConfig(delay="rd100", seed=4))
    b = simulate(ExperimentConfig(delay="rd100", seed=4, watchdog=WD))
    assert a.ise == b.ise and a.u.tobytes() == b.u.tobytes()
    assert "actuator.watchdog_trip" not in b.events and b.watchdog_log == []


# --- the framed path ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("delay", ["rd100", "const:0.5"])
def test_framed_path_without_faults_is_bit_identical(delay):
    """Encoding every frame (E2E, counters) and decoding it through Receiver changes nothing: same bits."""
    a = simulate(ExperimentConfig(model=2, delay=delay, seed=2))
    b = simulate(ExperimentConfig(model=2, delay=delay, seed=2, bus_faults=BusFaults(encode_frames=True)))
    for name in ("u", "y", "t_act", "theta", "t_ctrl_rx"):
        assert getattr(a, name).tobytes() == getattr(b, name).tobytes(), name
    assert b.events["bus.accepted.loop"] == 2 * a.t.size  # every measurement and control frame, decoded


def test_bus_faults_config_is_checked():
    from canloop.errors import InputError

    for bad in (dict(loss=1.5), dict(messages=("Heartbeat",)), dict(intruder="spoof", intruder_period_s=1.0),
                dict(intruder="random"), dict(window_s=(5.0, 1.0))):
        with pytest.raises(InputError):
            BusFaults(**bad)


def test_lost_measurements_pause_the_identifier_exactly_where_the_regressor_lacks_samples():
    """Model 2's regressor holds y(k-1), y(k-2), u(k-1..k-3): after a missing measurement the identifier may
    update again only once three real samples precede (worked out per sample from which frames arrived)."""
    tr = simulate(ExperimentConfig(model=2, delay="rd100", seed=1, watchdog=WD,
                                   bus_faults=BusFaults(loss=0.15, messages=("Measurement",), seed=1)))
    got = np.isfinite(tr.t_meas_rx)
    assert (~got).sum() == tr.events["bus.injected.loss.Measurement"] > 5
    expected = np.array([got[k] and all(got[k - j] for j in (1, 2, 3) if k - j >= 0) for k in range(got.size)])
    updated = np.isfinite(tr.prediction_error)
    assert np.array_equal(updated, expected)
    last = np.flatnonzero(got)[-1]
    assert tr.events["controller.missing"] == int((~got[: last + 1]).sum())


def test_gap_fill_keeps_the_first_u_after_an_outage_bounded():
    """After 2 s without measurements during a transient, u stays of the size the loop uses anyway (the
    model fills the missed samples; holding the last y would make u jump about tenfold)."""
    base = ExperimentConfig(model=2, delay="rd100", seed=3, watchdog=WD)
    clean = simulate(base)
    tr = simulate(replace(base, bus_faults=BusFaults(loss=1.0, window_s=(16.0, 18.0))))
    assert np.nanmax(np.abs(tr.u)) < 1.5 * np.nanmax(np.abs(clean.u))


def test_duplicates_are_all_rejected_and_change_nothing():
    base = ExperimentConfig(model=2, delay="rd75", seed=5)
    clean = simulate(base)
    tr = simulate(replace(base, bus_faults=BusFaults(duplicate=0.3, seed=5)))
    injected = sum(v for k, v in tr.events.items() if k.startswith("bus.injected.duplicate."))
    assert injected > 20
    rejected = sum(v for k, v in tr.events.items() if k.startswith("bus.rejected.duplicate/"))
    assert rejected == injected and "bus.accepted.duplicate" not in tr.events
    assert tr.ise == clean.ise  # the second copies took bus time only after their originals arrived


def test_corrupted_frames_are_rejected_by_the_e2e_crc():
    tr = simulate(ExperimentConfig(delay="rd100", seed=2, bus_faults=BusFaults(corrupt=0.2, seed=2)))
    injected = sum(v for k, v in tr.events.items() if k.startswith("bus.injected.corrupt."))
    assert injected > 30
    assert tr.events["bus.rejected.corrupted/crc_mismatch"] == injected
    assert "bus.accepted.corrupted" not in tr.events
    assert tr.events["controller.rejected.crc_mismatch"] == tr.events["bus.injected.corrupt.Measurement"]


def test_reordered_frames_never_reach_the_plant_out_of_order():
    tr = simulate(ExperimentConfig(delay="rd100", seed=7, bus_faults=BusFaults(reorder=0.2, seed=7)))
    held = sum(v for k, v in tr.events.items() if k.startswith("bus.injected.reorder."))
    stale = tr.events.get("bus.rejected.reordered/stale", 0)
    assert held > 20 and stale > 0
    assert stale + tr.events.get("bus.accepted.reordered", 0) == held
    assert np.all(np.diff(tr.applied_k) > 0)


@pytest.mark.parametrize("kind, reason", [("random", None), ("forged", "crc_mismatch"), ("replay", "stale")])
def test_intruder_frames_are_never_applied(kind, reason):
    base = ExperimentConfig(delay="rd100", seed=1)
    clean = simulate(base)
    tr = simulate(replace(base, bus_faults=BusFaults(intruder=kind, intruder_period_s=0.1)))
    injected = tr.events[f"bus.injected.intruder.{kind}"]
    # one at every 0.1 i s, i = 0..400; a replay of the frame 5 back needs 5 sent: control frame 4 leaves at
    # 4 h + 1.5 ms = 1.3215 s, so replays start at 1.4 s (i = 14)
    assert injected == (387 if kind == "replay" else 401)
    rejected = {k.split("/")[1]: v for k, v in tr.events.items() if k.startswith(f"bus.rejected.intruder.{kind}/")}
    assert sum(rejected.values()) == injected
    if reason is not None:
        assert rejected == {reason: injected}
    assert tr.ise == clean.ise and tr.u.tobytes() == clean.u.tobytes()  # not one value changed


def test_babbling_node_starves_the_loop_until_it_stops():
    start, stop = 16.0, 18.0
    babbler = PeriodicSource(0x001, 0.0, offset_s=start, stop_s=stop, name="babbler")
    tr = simulate(ExperimentConfig(delay="rd100", seed=0, interference=(babbler,), watchdog=WD))
    during = (tr.t >= start) & (tr.t < stop)
    # every frame of those samples was received only once the babbler's last frame was off the bus
    frame_s = frame_time_s(500_000, 8)
    assert np.all(tr.t_meas_rx[during] >= stop) and np.all(tr.t_meas_rx[during] < stop + 20 * frame_s)
    assert abs(tr.events["bus.interference.babbler"] - (stop - start) / frame_s) <= 2
    # the actuator noticed (watchdog, late frames) and applied the late ones in sample order only
    assert [e for _, e in tr.watchdog_log] == ["trip", "recover"]
    assert tr.events["actuator.late"] >= 5
    assert np.all(np.diff(tr.applied_k) > 0)


def test_watchdog_known_answer_in_closed_loop_hold_and_safe():
    """Control frames stop at 16 s: the last one (sample 48, t = 15.84 s) arrives at t_rx; the trip is at
    t_rx + 3.5 h, the recovery when sample 55's frame (18.15 s) arrives. Hold writes nothing in between; safe
    writes exactly one 0 at the trip instant."""
    faults = BusFaults(loss=1.0, messages=("Control",), window_s=(16.0, 18.0))
    base = ExperimentConfig(model=1, delay="rd75", seed=3, bus_faults=faults)
    for action in ("hold", "safe"):
        build, made = _plant_log()
        wd = WatchdogSettings(periods=3, action=action, safe_value=0.0)
        tr = simulate(replace(base, watchdog=wd), integrator=build)
        rx48, rx55 = tr.t_ctrl_rx[48], tr.t_ctrl_rx[55]
        assert np.all(np.isnan(tr.t_ctrl_rx[49:55]))
        assert tr.watchdog_log == [(pytest.approx(rx48 + 3.5 * H), "trip"), (rx55, "recover")]
        inside = [(t, u) for t, u in made[0].inputs if tr.t_act[48] < t < rx55]
        assert inside == ([] if action == "hold" else [(pytest.approx(rx48 + 3.5 * H), 0.0)])


# --- restarts ------------------------------------------------------------------------------------------------


def test_resumed_controller_feeds_the_identifier_only_measured_samples():
    """A controller started mid-run must not take its zero-initialised past for samples (model 2: the first
    update needs three measured samples before it)."""
    from canloop.nodes.controller import AdaptiveController
    from canloop.busconf.messages import Measurement

    cfg = ExperimentConfig(model=2)
    naive = AdaptiveController(cfg.controller_settings(), cfg.reference)
    resumed = AdaptiveController(cfg.controller_settings(), cfg.reference)
    resumed.resume(theta=[1.6, -0.8, 0.07, 0.07, 0.0])
    assert resumed.theta.tolist() == [1.6, -0.8, 0.07, 0.07, 0.0]
    for k in range(100, 104):
        naive.on_measurement(Measurement(k, 0.7))
        resumed.on_measurement(Measurement(k, 0.7))
    assert naive.estimator.rls.updates == 4  # fed regressors of zeros that never happened
    assert resumed.estimator.rls.updates == 1  # only at k = 103, over y(100..102), u(100..102)


def test_controller_restart_in_closed_loop():
    """Down at 16 s, up at 17 s: measurements of samples 49-51 are lost, the watchdog trips at the last valid
    frame + 3.5 h and recovers with sample 52's control frame; the identifier restarts at sample 55."""
    base = ExperimentConfig(model=2, delay="rd100", seed=0, watchdog=WD)
    for mode in ("estimate", "initial"):
        tr = simulate(replace(base, controller_restarts=((16.0, 17.0),), restart_from=mode))
        assert tr.events["controller.lost_while_down"] == 3 and np.all(np.isnan(tr.u[49:52]))
        assert [e for _, e in tr.watchdog_log] == ["trip", "recover"]
        assert tr.watchdog_log[0][0] == pytest.approx(tr.t_ctrl_rx[48] + 3.5 * H)
        assert tr.watchdog_log[1][0] == tr.t_ctrl_rx[52]
        updated = np.isfinite(tr.prediction_error)
        assert not updated[49:55].any() and updated[55:].all()
        if mode == "estimate":  # the estimate carried over: theta right after the restart is the one before it
            assert tr.theta[52].tolist() == tr.theta[48].tolist()


# --- the campaign ------------------------------------------------------------------------------------------------


def test_records_lost_counts_samples_the_recording_lacks(monkeypatch):
    import canloop.recording.mcapfile as recording
    from canloop.faults.campaign import records_lost

    tr = simulate(ExperimentConfig(delay="rd75", seed=1))
    assert records_lost(tr) == 0
    real = recording.read_recording

    def lossy(path):
        rec = real(path)
        rec.samples = [s for s in rec.samples if s["k"] not in (3, 40)]
        rec.samples[10]["u"] = 123.0
        return rec

    monkeypatch.setattr(recording, "read_recording", lossy)
    assert records_lost(tr) == 3


def test_canloop_faults_json_every_scenario_survives(capsys):
    code = main(["faults", "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert code == 0 and doc["all_survived"]
    names = [s["name"] for s in doc["scenarios"]]
    for required in ("loss-10pct", "duplicates-20pct", "reorder-10pct", "corrupt-10pct", "babbling-node-2s",
                     "intruder-random", "intruder-forged", "intruder-replay", "controller-silent-2s"):
        assert required in names
    for s in doc["scenarios"]:
        assert {"name", "injected", "detected", "survived", "ise", "ise_nominal", "records_lost"} <= set(s)
        assert s["records_lost"] == 0 and s["survived"]
        if s["name"].startswith("intruder") or s["name"] in ("duplicates-20pct", "corrupt-10pct"):
            assert s["detected"] == s["injected"] > 0
        if s["unit"] == "outages":
            assert s["detected"] >= s["injected"] == 1
    loss = next(s for s in doc["scenarios"] if s["name"] == "loss-10pct")
    # every loss is detected except those after the last frame a receiver got (nothing later reveals them)
    assert loss["detected"] + loss["details"]["lost_after_last_frame"] == loss["injected"]


def test_canloop_faults_table_and_bad_scenario(capsys):
    assert main(["faults", "--only", "intruder-replay", "--only", "corrupt-10pct"]) == 0
    out = capsys.readouterr().out
    assert "intruder-replay" in out and "corrupt-10pct" in out and "loss-10pct" not in out
    assert main(["faults", "--only", "nope"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "nope" in err and "intruder-replay" in err


def test_a_scenario_that_breaks_a_rule_is_reported_not_survived():
    """The survival checks can fail: an actuator that applied an intruder's frame would be caught."""
    from canloop.faults.campaign import SCENARIOS, survival_checks

    scenario = next(s for s in SCENARIOS if s.name == "intruder-forged")
    tr = simulate(scenario.configure(ExperimentConfig(watchdog=WD)))
    tr.events["bus.accepted.intruder.forged"] = 1
    assert survival_checks(scenario, tr, tr.ise)["no_bad_frame_accepted"] is False
    tr.events.pop("bus.accepted.intruder.forged")
    assert survival_checks(scenario, tr, tr.ise / 3)["ise_bounded"] is False
