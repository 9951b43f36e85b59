"""Injected conditions (issue 12): the options of ``canloop sim`` and ``canloop run`` that put a plant effect or
frame loss into the loop, stored in the configuration, applied the same way by the simulation and by the
wall-clock drivers (the node processes' code, run here in one process)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from canloop.cli.app import main
from canloop.errors import InputError
from canloop.config.experiment import BusFaults, ExperimentConfig
from canloop.sim.loop import simulate
from canloop.config.setup import LoopSetup


def _lost_in_trace(tr) -> dict[str, np.ndarray]:
    """Which frames a simulated run lost, read from what it produced: no u(k) (the controller never had y(k)),
    or a u(k) that was never applied."""
    return {"Measurement": ~np.isfinite(tr.u), "Control": np.isfinite(tr.u) & ~np.isfinite(tr.t_act)}


@pytest.mark.parametrize("messages", [("Measurement", "Control"), ("Control",), ("Measurement",)])
def test_the_loss_schedule_is_the_frames_the_simulated_bus_drops(messages):
    cfg = ExperimentConfig(delay="rd100", seed=3, bus_faults=BusFaults(loss=0.2, messages=messages, seed=3))
    schedule = LoopSetup(cfg).lost_frames
    lost = _lost_in_trace(simulate(cfg))
    for name in ("Measurement", "Control"):
        assert np.array_equal(schedule[name], lost[name]), name
        assert schedule[name].any() == (name in messages)


def test_a_lost_measurement_sends_no_control_frame_and_draws_none():
    """Every sample's Control frame is lost when its Measurement is not: the schedule then holds no sample with
    both lost, and the draws that would have been a lost Measurement's Control are the next frame's."""
    both = LoopSetup(ExperimentConfig(seed=5, bus_faults=BusFaults(loss=0.3, seed=5))).lost_frames
    assert not np.any(both["Measurement"] & both["Control"])
    assert both["Measurement"].sum() > 20 and both["Control"].sum() > 10


def test_the_drivers_lose_the_frames_the_simulation_loses():
    """The wall-clock drivers (the node processes' code) drop on arrival exactly the scheduled frames: the same
    samples go without a control value and the same updates are never applied as in the simulation."""
    from canloop.realtime.inprocess import run_inprocess

    cfg = ExperimentConfig(delay="rd100", seed=3, duration_s=20.0, bus_faults=BusFaults(loss=0.2, seed=3))
    run = run_inprocess(cfg, speed=5.0)
    assert not run.errors
    ks = sorted(run.samples)
    assert ks == list(range(cfg.n_samples))
    u = np.array([np.nan if run.samples[k].get("u") is None else run.samples[k]["u"] for k in ks])
    t_act = np.array([np.nan if run.samples[k].get("t_actuation_s") is None else run.samples[k]["t_actuation_s"]
                      for k in ks])
    schedule = LoopSetup(cfg).lost_frames
    assert np.array_equal(~np.isfinite(u), schedule["Measurement"])
    assert np.array_equal(np.isfinite(u) & ~np.isfinite(t_act), schedule["Control"])
    assert run.summaries["controller"]["injected_loss"] == {"Measurement": int(schedule["Measurement"].sum())}
    assert run.summaries["actuator"]["injected_loss"] == {"Control": int(schedule["Control"].sum())}
    events = [e for e in run.events if e.get("kind") == "injected_loss"]
    assert len(events) == int(schedule["Measurement"].sum() + schedule["Control"].sum())


def test_sim_options_are_stored_in_the_recordings_configuration(tmp_path, capsys):
    from canloop.recording.mcapfile import read_recording

    path = tmp_path / "fx.mcap"
    code = main(["sim", "--delay", "ref", "--seed", "4", "--gain-ratio", "1.25", "--sensor-bias", "-0.05",
                 "--actuator-limit", "1.5", "--noise", "0.01", "--loss", "0.1", "--loss-messages", "Control",
                 "--record", str(path), "--json"])
    assert code == 0
    doc = json.loads(capsys.readouterr().out)
    cfg = ExperimentConfig.from_json(read_recording(path).metadata["config"])
    fx, bf = cfg.effects, cfg.bus_faults
    assert (fx.gain_ratio, fx.sensor_bias, fx.saturation_limit, fx.noise_std, fx.seed) == (1.25, -0.05, 1.5, 0.01, 4)
    assert (bf.loss, bf.messages, bf.seed) == (0.1, ("Control",), 4)
    assert doc["events"]["bus.injected.loss.Control"] == int(LoopSetup(cfg).lost_frames["Control"].sum()) > 0
    # and the run is what the library gives for that configuration
    assert doc["ise"] == simulate(cfg).ise


def test_without_a_condition_the_configuration_is_the_default_whatever_the_seed(tmp_path, capsys):
    from canloop.recording.mcapfile import read_recording

    path = tmp_path / "plain.mcap"
    assert main(["sim", "--delay", "ref", "--seed", "7", "--duration", "5", "--record", str(path), "--json"]) == 0
    capsys.readouterr()
    cfg = ExperimentConfig.from_json(read_recording(path).metadata["config"])
    assert cfg == ExperimentConfig(delay="ref", seed=7, duration_s=5.0)


def test_the_processes_refuse_a_fault_they_do_not_emulate(tmp_path):
    from canloop.busconf.config import load_bus_config
    from canloop.realtime.launcher import Launcher

    bus = load_bus_config("udp_multicast", environ={})
    for faults, needle in ((BusFaults(duplicate=0.1), "bus_faults.duplicate"),
                           (BusFaults(intruder="random", intruder_period_s=0.1), "bus_faults.intruder")):
        setup = LoopSetup(ExperimentConfig(bus_faults=faults), 10.0)
        with pytest.raises(InputError, match=needle):
            Launcher(setup, bus, tmp_path / "run", tmp_path / "run" / "canloop.mcap")
    assert not (tmp_path / "run").exists()


# Issue 26: each injected condition, emulated by the node processes at speed 1, compares with the simulation of the
# same configuration (canloop compare, its default tolerances) with exit 0. compare judges the signals (y, u, theta)
# against the simulation at the recording's own sampling and actuation instants, every sample of the run, and the
# instants against the schedule (canloop.analysis.compare). 5 s (16 samples) each under rd100 (on-time actuations
# and the odd overrun; the ISE window, 13-38 s, is beyond the run, so the verdict is on the samples alone), and the
# issue's own case, ``--delay ref --seed 11 --loss 0.1`` over the whole 40 s: every actuation at the loop's own
# delay, 21 samples never actuated.
CONDITIONS = {
    "gain": ["--delay", "rd100", "--duration", "5", "--gain-ratio", "1.3"],
    "bias": ["--delay", "rd100", "--duration", "5", "--sensor-bias", "0.2"],
    "actuator_limit": ["--delay", "rd100", "--duration", "5", "--actuator-limit", "1.2"],
    "noise": ["--delay", "rd100", "--duration", "5", "--noise", "0.01"],
    "loss": ["--delay", "rd100", "--duration", "5", "--loss", "0.2"],
    "ref_loss_40s": ["--delay", "ref", "--loss", "0.1"],
}
#: what compare judges the clock by (its timing quantities); any other beyond tolerance is the loop's emulation
TIMING = ("sampling", "delay", "natural_delay")


def _late_instants(doc, cfg) -> set[int]:
    """The samples whose instant the recording itself shows off its schedule by more than compare's tolerance,
    read from the recorded instants and the configuration: a sampling instant off k h; the actuation of a sample
    that was on time off t_k + tau_k; an overrun's where tau_k was beyond the bus model's natural delay by more than
    the tolerance (the injected delay was not delivered)."""
    from canloop.config.setup import natural_delay_s

    tol_s, tol_d = doc["summary"]["sampling"]["tolerance"], doc["summary"]["delay"]["tolerance"]
    late = set()
    for r in doc["per_sample"]:
        if r["t_sample_emulation_s"] is not None and abs(r["t_sample_emulation_s"] - r["t_s"]) > tol_s:
            late.add(r["k"])
        delay, tau = r["delay_emulation_s"], r["tau_injected_s"]
        if delay is None:
            continue
        if (not r["overrun_emulation"] and abs(delay - tau) > tol_d) or (
                r["overrun_emulation"] and tau > natural_delay_s(cfg) + tol_d and delay - tau > tol_d):
            late.add(r["k"])
    return late


def _natural_delay_off(doc, cfg) -> bool:
    """Whether the loop's own delay (the delay of the overruns whose tau_k was within the tolerance of the model's
    delay: the simulation's where it overran too, else the bus model's natural delay) is further from the model's
    than the tolerance by its median, or one of them past h: the model's delay as compare reads it (this helper
    read the natural delay alone, also for a sample the simulation overran, and once disagreed with compare's
    summary in a suite run beside other work; not reproduced alone)."""
    from canloop.config.setup import natural_delay_s

    tol = doc["summary"]["delay"]["tolerance"]
    model = {r["k"]: r["delay_simulation_s"] if r["overrun_simulation"] else natural_delay_s(cfg)
             for r in doc["per_sample"]}
    own = [r for r in doc["per_sample"] if r["overrun_emulation"] and r["ddelay_s"] is not None
           and r["tau_injected_s"] <= model[r["k"]] + tol]
    if not own:
        return False
    excess = [r["delay_emulation_s"] - model[r["k"]] for r in own]
    return abs(np.median(excess)) > tol or max(r["delay_emulation_s"] for r in own) >= cfg.h


def _flagged(doc) -> set[int]:
    """The samples compare found beyond tolerance in sampling or delay (its per-sample figures, its tolerances)."""
    own = set(doc["replayed"]["loop_own_delay"])
    flagged = set()
    for r in doc["per_sample"]:
        if r["dt_sample_s"] is not None and abs(r["dt_sample_s"]) > doc["summary"]["sampling"]["tolerance"]:
            flagged.add(r["k"])
        if (r["ddelay_s"] is not None and r["k"] not in own
                and abs(r["ddelay_s"]) > doc["summary"]["delay"]["tolerance"]):
            flagged.add(r["k"])
    return flagged


@pytest.mark.processes
@pytest.mark.parametrize("flags", list(CONDITIONS.values()), ids=list(CONDITIONS))
def test_a_process_run_at_speed_1_with_the_condition_compares_as_simulated(tmp_path, flags):
    import random

    from harness import canloop

    from canloop.recording.mcapfile import read_recording

    run_dir = tmp_path / "run"
    done = canloop("run", "--run-dir", run_dir, "--speed", "1", "--seed", "11",
                   "--bus", f"udp_multicast,port={random.randint(44000, 60000)}", *flags, timeout=240)
    assert done.returncode == 0, done.stderr
    rec = read_recording(run_dir / "canloop.mcap")
    cfg = ExperimentConfig.from_json(rec.metadata["config"])
    assert cfg != ExperimentConfig(delay=cfg.delay, seed=11, duration_s=cfg.duration_s)  # the condition is in it
    compared = canloop("compare", run_dir / "canloop.mcap", "--json", timeout=120)
    doc = json.loads(compared.stdout)
    assert doc["samples_recorded"] == cfg.n_samples and doc["verdict"] in ("within", "beyond")
    # The condition is emulated as simulated, every sample of the run: y, u and theta within tolerance of the
    # simulation at the recorded instants (a condition emulated wrong moves y at once, by far more: a gain, a limit
    # in the plant's response, a bias or the noise in the measurement, a lost frame in a sample never controlled).
    for name in ("y", "u", "theta", "tau_injected"):
        assert doc["summary"][name]["samples_over_tolerance"] == 0, (name, doc["summary"][name])
    if "--loss" in flags:  # the same frames lost: the same samples never controlled, the same never actuated
        lost = LoopSetup(cfg).lost_frames
        assert lost["Measurement"].any() and lost["Control"].any()
        assert np.array_equal([r["u_emulation"] is None for r in doc["per_sample"]], lost["Measurement"])
        assert doc["samples_not_actuated"] == sorted(np.flatnonzero(lost["Measurement"] | lost["Control"]).tolist())
    # The verdict is exit 0 but where the clock was late, which the recording shows by itself: a sampling or on-time
    # actuation instant off its schedule by more than the tolerance, or the loop's own delay (the overruns'
    # natural delay) with its median further from the bus model's than the tolerance. Then compare says BEYOND on
    # that timing alone, at exactly those samples (a loaded machine's clock, measured by bench_timing; a
    # signal beyond tolerance is never excused by it).
    late, natural_off = _late_instants(doc, cfg), _natural_delay_off(doc, cfg)
    assert _flagged(doc) == late
    assert (doc["summary"]["natural_delay"]["samples_over_tolerance"] > 0) == natural_off
    if late or natural_off:
        print(f"the clock was late at k = {sorted(late)}; the loop's own delay off the bus model's: {natural_off}")
        assert compared.returncode == 1 and doc["verdict"] == "beyond"
    else:
        assert compared.returncode == 0 and doc["verdict"] == "within", doc["summary"]


def test_the_loss_schedule_is_drawn_when_a_driver_is_built_not_on_its_first_frame():
    """Issue 26: drawn lazily, on the first frame, the schedule made sample 0's Control frame 2-10 ms late in the
    processes under --loss, which the adaptive loop carried through theta from k = 1."""
    from canloop.realtime.drivers import ActuatorDriver, ControllerDriver
    from canloop.realtime.warmup import NullBus, NullPlant, NullSink, WarmClock

    for build in (lambda s: ControllerDriver(s, WarmClock(0), NullBus(), NullSink(), lambda: False),
                  lambda s: ActuatorDriver(s, WarmClock(0), NullBus(), NullPlant(), NullSink(), lambda: False)):
        setup = LoopSetup(ExperimentConfig(seed=11, bus_faults=BusFaults(loss=0.1, seed=11)))
        assert "lost_frames" not in vars(setup)
        driver = build(setup)
        assert "lost_frames" in vars(setup) and driver.lost is setup.lost_frames


def test_the_warm_up_runs_each_nodes_real_path_on_throwaway_objects():
    """What the node processes run before t = 0 (canloop.realtime.warmup): the sensor every sample, the controller
    and the actuator their first samples through the drivers' own methods, frames sent and values written."""
    from canloop.realtime.warmup import WARM_SAMPLES, warm_up

    setup = LoopSetup(ExperimentConfig(delay="rd100", seed=3, duration_s=5.0, bus_faults=BusFaults(loss=0.2, seed=3)))
    lost = setup.lost_frames
    sensor = warm_up("sensor", setup, 0)
    assert sensor["samples"] == setup.n
    controller = warm_up("controller", setup, 0)
    assert controller["frames_sent"] == WARM_SAMPLES - int(lost["Measurement"][:WARM_SAMPLES].sum())
    actuator = warm_up("actuator", setup, 0)
    assert actuator["actuated"] == WARM_SAMPLES - int(lost["Control"][:WARM_SAMPLES].sum())
    with pytest.raises(ValueError, match="plant"):
        warm_up("plant", setup, 0)
