"""canloop compare: a recording against the simulation of the same experiment, sample by sample.

Known answers: a recording written from the simulation itself differs from it by exactly zero everywhere; a
copy with one output, one actuation instant and one estimate moved by known amounts shows those amounts at those
samples, and nothing else.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from canloop.analysis.compare import compare_recording
from canloop.errors import InputError
from canloop.config.experiment import ExperimentConfig
from canloop.config.setup import LoopSetup
from canloop.recording.mcapfile import Recorder, read_recording
from canloop.sim.loop import simulate
from harness import canloop, plant_output_at

CFG = ExperimentConfig(model=2, delay="rd75", seed=7)


def write_trace(path, trace, setup, *, dy=None, dt_act=None, dtheta=None, config=True, t_sample=None):
    """Record a simulation trace the way the node processes record a run (same fields, same channels);
    ``t_sample``: the sampling instants to record (default the trace's t_k)."""
    dy, dt_act, dtheta = dy or {}, dt_act or {}, dtheta or {}
    meta = ({"config": setup.cfg.to_json(), "seed": setup.cfg.seed, "speed": setup.speed} if config
            else {"seed": 1})
    with Recorder(path, meta, t0_ns=1_700_000_000_000_000_000) as rec:
        for k in range(trace.t.size):
            t_k = float(trace.t[k] if t_sample is None else t_sample[k])
            theta = [float(v) for v in trace.theta[k]]
            if k in dtheta:
                theta[0] += dtheta[k]
            rec.sample({"k": k, "t_sample_s": t_k, "y": float(trace.y[k]) + dy.get(k, 0.0), "node": "sensor"})
            if np.isfinite(trace.u[k]):  # as the processes record: no controller part for a sample never controlled
                rec.sample({"k": k, "t_sample_s": t_k, "r": float(trace.r[k]), "u": float(trace.u[k]),
                            "theta": theta, "node": "controller"})
            t_act = float(trace.t_act[k]) + dt_act.get(k, 0.0)
            rec.sample({"k": k, "t_sample_s": t_k, "tau_injected_s": float(trace.tau_injected[k]),
                        "t_actuation_s": t_act if np.isfinite(t_act) else None,
                        "overrun": bool(trace.t_act[k] - trace.t[k] > trace.tau_injected[k] + 1e-12),
                        "node": "actuator"})
    return path


@pytest.fixture(scope="module")
def trace():
    return simulate(CFG)


def test_the_simulation_against_itself_differs_nowhere(tmp_path, trace):
    doc = compare_recording(read_recording(write_trace(tmp_path / "sim.mcap", trace, LoopSetup(CFG, 3.0))))
    assert doc["samples"] == doc["samples_recorded"] == CFG.n_samples
    assert doc["speed"] == 3.0
    summary = doc["summary"]
    for name in ("y", "u", "theta", "sampling", "delay", "natural_delay", "tau_injected"):
        s = summary[name]
        assert s["compared"] == (CFG.n_samples if name not in ("delay", "natural_delay") else s["compared"]), name
        assert s["max_abs"] == 0.0, name
        assert s["first_divergence_k"] is None, name
    # the samples that overran (the loop's own delay) are judged as such, the others by the schedule's instant
    overran = sum(r["overrun_simulation"] for r in doc["per_sample"])
    assert overran > 0 and summary["natural_delay"]["compared"] == overran
    assert summary["delay"]["compared"] == CFG.n_samples - overran
    assert doc["ise"]["emulation"] == pytest.approx(doc["ise"]["simulation"], rel=1e-12)
    assert doc["timing"]["overruns_emulation"] == doc["timing"]["overruns_simulation"]
    assert doc["timing"]["overruns_emulation_only"] == 0
    assert_simulation_side_is_the_plant(doc)


def assert_simulation_side_is_the_plant(doc, cfg=CFG):
    """Expectations from outside the code under test for what compare puts on the simulation side: its y is what
    scipy's DOP853 integration of G(s) gives for its u (as the Control frame carries it, float32) written at the
    replay's actuation instants, sampled at the recording's sampling instants; the emulation's ISE is
    h * sum (r - y)^2 over the window, by hand."""
    rows = doc["per_sample"]
    t = np.array([r["t_s"] for r in rows])
    t_read = np.array([r["t_s"] if r["t_sample_emulation_s"] is None else r["t_sample_emulation_s"] for r in rows])
    u = np.array([np.nan if r["u_simulation"] is None else r["u_simulation"] for r in rows], np.float32)
    t_act = np.array([np.nan if r["t_actuation_simulation_s"] is None else r["t_actuation_simulation_s"]
                      for r in rows])
    y_sim = np.array([r["y_simulation"] for r in rows])
    assert np.abs(plant_output_at(t_read, t_act, u) - y_sim).max() < 1e-6  # the recorded y is float32
    window = (t >= cfg.ise_window_s[0] - 1e-9) & (t <= cfg.ise_window_s[1] + 1e-9)
    r = np.array([cfg.reference(tk) for tk in t])
    y_emu = np.array([r_["y_emulation"] for r_ in rows])
    assert doc["ise"]["emulation"] == pytest.approx(cfg.h * np.sum((r[window] - y_emu[window]) ** 2), rel=1e-9)


def test_a_recording_made_through_the_real_record_channel_differs_nowhere(tmp_path, trace):
    """The same check through the real recorder: each node's parts sent by its RecordClient over the AF_UNIX record
    channel, assembled by the recorder's RecordAssembler (the controller's and actuator's parts arriving before
    the sensor's, which carries the measured t_k) and written by its Recorder, as the recorder process does."""
    from canloop.realtime.loopback import MessageServer, RecordClient
    from canloop.realtime.recorder import RecordAssembler

    path = tmp_path / "channel.mcap"
    server = MessageServer(str(tmp_path / "record.sock"))
    clients = {node: RecordClient(server.addr, timeout_s=5.0) for node in ("sensor", "controller", "actuator")}
    recorder = Recorder(path, {"config": CFG.to_json(), "seed": CFG.seed, "speed": 1.0, "runtime": "processes"},
                        t0_ns=1_700_000_000_000_000_000)
    assembler = RecordAssembler(recorder)
    try:
        for k in range(trace.t.size):
            t_k = float(trace.t[k])
            clients["controller"].sample({"k": k, "t_sample_s": t_k, "r": float(trace.r[k]), "u": float(trace.u[k]),
                                          "theta": [float(v) for v in trace.theta[k]], "node": "controller"})
            clients["actuator"].sample({"k": k, "t_sample_s": t_k, "tau_injected_s": float(trace.tau_injected[k]),
                                        "t_actuation_s": float(trace.t_act[k]), "node": "actuator",
                                        "overrun": bool(trace.t_act[k] - t_k > trace.tau_injected[k] + 1e-12)})
            clients["sensor"].sample({"k": k, "t_sample_s": t_k, "y": float(trace.y[k]), "node": "sensor"})
            for _conn, data in server.poll(0.0):
                assembler.handle(data)
        for client in clients.values():
            client.close()
        while server.conns or assembler.counts["samples"] < 3 * trace.t.size:
            messages = server.poll(0.5)
            if not messages and not server.conns:
                break
            for _conn, data in messages:
                assembler.handle(data)
    finally:
        assembler.close()
        server.close()
    assert assembler.counts["bad_records"] == 0 and all(c.dropped == 0 for c in clients.values())
    doc = compare_recording(read_recording(path))
    assert doc["samples"] == doc["samples_recorded"] == CFG.n_samples
    for name in ("y", "u", "delay", "theta", "tau_injected"):
        assert doc["summary"][name]["max_abs"] == 0.0, name
    assert doc["within_tolerance"]
    assert_simulation_side_is_the_plant(doc)


def test_known_perturbations_are_found_where_and_as_large_as_they_are(tmp_path, trace):
    path = write_trace(tmp_path / "moved.mcap", trace, LoopSetup(CFG), dy={50: 0.1, 51: -0.002}, dtheta={70: 0.05})
    doc = compare_recording(read_recording(path))
    y = doc["summary"]["y"]
    assert y["max_abs"] == pytest.approx(0.1, abs=1e-9) and y["k_max"] == 50
    assert y["first_divergence_k"] == 50 and y["samples_over_tolerance"] == 2
    theta = doc["summary"]["theta"]
    assert theta["max_abs"] == pytest.approx(0.05, abs=1e-12) and theta["k_max"] == 70
    assert doc["summary"]["u"]["max_abs"] == 0.0 and doc["summary"]["delay"]["max_abs"] == 0.0
    row = doc["per_sample"][50]
    assert row["dy"] == pytest.approx(0.1, abs=1e-9)
    assert row["y_simulation"] == pytest.approx(float(trace.y[50]))
    # the ISE moves by what the perturbed outputs add: h * ((e - 0.1)^2 - e^2 + (e + 0.002)^2 - e^2)
    e50, e51 = trace.r[50] - trace.y[50], trace.r[51] - trace.y[51]
    expected = CFG.h * ((e50 - 0.1) ** 2 - e50 ** 2 + (e51 + 0.002) ** 2 - e51 ** 2)
    assert doc["ise"]["difference"] == pytest.approx(expected, abs=1e-9)


def _clock_run(cfg, tmp_path, name, *, sample_late_s=None, act_late_s=None):
    """A recording of what the plant does when the clock took sample k ``sample_late_s[k]`` late and wrote u(k)
    ``act_late_s[k]`` after the schedule's instant: the simulation at those instants (the plant integrated exactly
    between them, as the plant process does), recorded as the processes record."""
    from canloop.sim.loop import ClockInstants

    scheduled = simulate(cfg)
    n = scheduled.t.size
    t_sample, t_act = np.full(n, np.nan), np.full(n, np.nan)
    for k, late in (sample_late_s or {}).items():
        t_sample[k] = scheduled.t[k] + late
    for k, late in (act_late_s or {}).items():
        t_act[k] = scheduled.t_act[k] + late
    slipped = simulate(cfg, instants=ClockInstants(t_sample, t_act))
    recorded_t = np.where(np.isfinite(t_sample), t_sample, scheduled.t)
    return scheduled, slipped, write_trace(tmp_path / f"{name}.mcap", slipped, LoopSetup(cfg), t_sample=recorded_t)


def test_clock_slips_within_tolerance_are_the_clocks_and_the_signals_compare_at_the_recorded_instants(tmp_path):
    """An actuation 0.5 ms late at k = 3 and a sample taken 0.2 ms late at k = 5 (both within the 1 ms
    tolerances): against the schedule they move u beyond its tolerance (the adaptive controller's gain in its
    first samples), which is the clock's, not the loop's; at the recorded instants the signals agree exactly, and
    the plant side is what scipy integrates for those instants."""
    scheduled, slipped, path = _clock_run(CFG, tmp_path, "slipped", sample_late_s={5: 2e-4}, act_late_s={3: 5e-4})
    doc = compare_recording(read_recording(path))
    for name in ("y", "u", "theta"):
        assert doc["summary"][name]["max_abs"] == 0.0, name
    assert doc["summary"]["delay"]["k_max"] == 3
    assert doc["summary"]["delay"]["max_abs"] == pytest.approx(5e-4, abs=1e-12)
    assert doc["summary"]["sampling"]["k_max"] == 5
    assert doc["summary"]["sampling"]["max_abs"] == pytest.approx(2e-4, abs=1e-12)
    assert doc["verdict"] == "within" and doc["within_tolerance"]
    sched = doc["against_schedule"]
    assert sched["y"]["max_abs"] == pytest.approx(np.nanmax(np.abs(slipped.y - scheduled.y)), rel=1e-6)
    assert sched["u"]["first_divergence_k"] is not None and sched["u"]["first_divergence_k"] > 3
    assert_simulation_side_is_the_plant(doc)


@pytest.mark.parametrize("where", ["actuation", "sampling"])
def test_an_instant_the_clock_made_late_beyond_tolerance_is_beyond_it_though_the_signals_agree(tmp_path, where):
    """The same run with the actuation (an on-time sample: tau_60 is well above the loop's own delay) or the
    sampling instant 2 ms late: the replay agrees with the signals, and the verdict is still BEYOND, on the
    instant, at that sample."""
    late = {"actuation": {"act_late_s": {60: 2e-3}}, "sampling": {"sample_late_s": {60: 2e-3}}}[where]
    scheduled, _slipped, path = _clock_run(CFG, tmp_path, where, **late)
    assert scheduled.tau_injected[60] > 0.01  # 19.6 ms, ten times the loop's own delay: on time
    doc = compare_recording(read_recording(path))
    for name in ("y", "u", "theta"):
        assert doc["summary"][name]["max_abs"] == 0.0, name
    quantity = doc["summary"]["delay" if where == "actuation" else "sampling"]
    assert quantity["first_divergence_k"] == 60 and quantity["samples_over_tolerance"] == 1
    assert quantity["max_abs"] == pytest.approx(2e-3, abs=1e-12)
    assert doc["verdict"] == "beyond"
    assert canloop("compare", path).returncode == 1


def test_a_wrong_plant_is_beyond_tolerance_at_the_recorded_instants(tmp_path):
    """A recording of a plant with 10 % more gain, whose metadata says the nominal plant: the replay at its own
    instants does not explain its y, from the first sample after the first actuation."""
    from canloop.plant.effects import PlantEffects

    other = simulate(CFG.with_(effects=PlantEffects(gain_ratio=1.1)))
    path = write_trace(tmp_path / "plant.mcap", other, LoopSetup(CFG))
    doc = compare_recording(read_recording(path))
    assert doc["summary"]["y"]["first_divergence_k"] == 1
    assert doc["verdict"] == "beyond"
    assert canloop("compare", path).returncode == 1


@pytest.mark.parametrize("controller_ms, within", [(1.5, True), (2.5, False)])
def test_overruns_are_replayed_at_their_natural_delay_and_judged_by_the_bus_models(tmp_path, controller_ms, within):
    """Under ``ref`` (tau = 0) every sample overruns: its instant is the loop's own delay, the nodes' computation's.
    A recording whose controller took 1.5 ms (the bus model's 1 ms: 0.5 ms more natural delay) compares within
    tolerance, its signals at the replayed instants exactly; one whose controller took 2.5 ms (1.5 ms more than
    the bus model's, beyond the 1 ms delay tolerance) is BEYOND, on natural_delay, though its signals agree too."""
    from dataclasses import replace

    cfg = ExperimentConfig(model=2, delay="ref", seed=7)
    slow = cfg.with_(timing=replace(cfg.timing, controller_s=controller_ms * 1e-3))
    run = simulate(slow)
    path = write_trace(tmp_path / "slow.mcap", run, LoopSetup(cfg))
    doc = compare_recording(read_recording(path))
    for name in ("y", "u", "theta"):
        assert doc["summary"][name]["max_abs"] == 0.0, name
    replayed = doc["replayed"]
    assert len(replayed["clock_decided"]) == len(replayed["loop_own_delay"]) == cfg.n_samples
    assert replayed["natural_delay_over_model_ms"]["median"] == pytest.approx(controller_ms - 1.0, abs=1e-6)
    natural = doc["summary"]["natural_delay"]
    assert natural["median"] == pytest.approx((controller_ms - 1.0) * 1e-3, abs=1e-9)
    assert doc["within_tolerance"] is within
    assert natural["samples_over_tolerance"] == (0 if within else cfg.n_samples)
    assert doc["summary"]["delay"]["compared"] == 0  # no instant of the clock's to judge: all the loop's own
    assert_simulation_side_is_the_plant(doc, cfg)


def test_the_loop_own_delay_is_judged_by_its_median_and_each_below_the_period(tmp_path):
    """Under ``ref``: ten samples whose natural delay is 2.5 ms over the bus model's (a slow controller sample on
    a loaded machine), the rest as modelled: the median is the model's, each is replayed, within tolerance. One
    actuation past the next sampling instant (u(k) after t_(k+1)) is beyond tolerance on its own."""
    cfg = ExperimentConfig(model=2, delay="ref", seed=7)
    slow = {k: 2.5e-3 for k in range(5, 105, 10)}
    _, _, path = _clock_run(cfg, tmp_path, "tail", act_late_s=slow)
    doc = compare_recording(read_recording(path))
    natural = doc["summary"]["natural_delay"]
    assert natural["median"] == pytest.approx(0.0, abs=1e-12)
    assert natural["max_abs"] == pytest.approx(2.5e-3, abs=1e-12) and natural["samples_over_tolerance"] == 0
    assert doc["replayed"]["loop_own_delay_beyond_tolerance"] == sorted(slow)  # reported, each of them
    assert doc["within_tolerance"]
    for name in ("y", "u", "theta"):
        assert doc["summary"][name]["max_abs"] == 0.0, name
    _, _, path = _clock_run(cfg, tmp_path, "past", act_late_s={**slow, 50: cfg.h})
    doc = compare_recording(read_recording(path))
    assert doc["summary"]["natural_delay"]["first_divergence_k"] == 50
    assert doc["summary"]["natural_delay"]["samples_over_tolerance"] == 1 and doc["verdict"] == "beyond"


def test_a_sample_controlled_or_actuated_in_one_runtime_only_is_a_difference(tmp_path):
    """Under frame loss: a recording whose controller evaluated a sample whose Measurement the simulation lost,
    or whose actuator wrote a u(k) whose Control frame the simulation lost, differs there whatever the values."""
    from canloop.config.experiment import BusFaults

    cfg = ExperimentConfig(delay="rd100", seed=11, bus_faults=BusFaults(loss=0.1, seed=11))
    tr = simulate(cfg)
    lost = LoopSetup(cfg).lost_frames
    k_meas = int(np.flatnonzero(lost["Measurement"])[0])
    k_ctrl = int(np.flatnonzero(lost["Control"])[0])
    same = compare_recording(read_recording(write_trace(tmp_path / "same.mcap", tr, LoopSetup(cfg))))
    assert same["within_tolerance"] and same["summary"]["u"]["mismatched"] == []
    controlled = tr.u.copy()
    controlled[k_meas] = 0.0
    doc = compare_recording(read_recording(write_trace(tmp_path / "u.mcap", replace_u(tr, controlled),
                                                       LoopSetup(cfg))))
    assert doc["summary"]["u"]["mismatched"] == [k_meas] and doc["verdict"] == "beyond"
    t_act = tr.t_act.copy()
    t_act[k_ctrl] = tr.t[k_ctrl] + tr.tau_injected[k_ctrl]
    doc = compare_recording(read_recording(write_trace(tmp_path / "act.mcap", replace_t_act(tr, t_act),
                                                       LoopSetup(cfg))))
    assert doc["summary"]["delay"]["mismatched"] == [k_ctrl] and doc["verdict"] == "beyond"


def replace_u(tr, u):
    from dataclasses import replace

    return replace(tr, u=u)


def replace_t_act(tr, t_act):
    from dataclasses import replace

    return replace(tr, t_act=t_act)


def test_a_recording_of_another_sequence_is_flagged_by_tau(tmp_path):
    other = simulate(CFG.with_(seed=8))  # the same delay, another seed: another sequence
    doc = compare_recording(read_recording(write_trace(tmp_path / "other.mcap", other, LoopSetup(CFG))))
    assert doc["summary"]["tau_injected"]["samples_over_tolerance"] > 0.9 * CFG.n_samples


def test_a_recording_without_config_is_refused_by_name(tmp_path, trace):
    path = write_trace(tmp_path / "bare.mcap", trace, LoopSetup(CFG), config=False)
    with pytest.raises(InputError, match="bare.mcap.*config"):
        compare_recording(read_recording(path))


def test_command_line_json_and_text(tmp_path, trace):
    path = write_trace(tmp_path / "cli.mcap", trace, LoopSetup(CFG), dy={20: 0.01})
    done = canloop("compare", path, "--json")
    assert done.returncode == 1  # like diff and cmp: a difference beyond tolerance is exit 1
    doc = json.loads(done.stdout)
    assert doc["within_tolerance"] is False
    assert doc["summary"]["y"]["first_divergence_k"] == 20
    assert len(doc["per_sample"]) == CFG.n_samples
    text = canloop("compare", path, "--top", "3").stdout
    assert "BEYOND tolerance (exit 1)" in text and "ISE" in text and "the 3 samples where y differs most" in text
    rows = [line for line in text.splitlines() if line.strip().startswith("20 ")]
    assert rows and "+1.00e-02" in rows[0]
    bad = canloop("compare", tmp_path / "missing.mcap")
    assert bad.returncode == 2 and "missing.mcap" in bad.stderr and "Traceback" not in bad.stderr


def test_command_line_exits_0_when_everything_is_within_tolerance(tmp_path, trace):
    path = write_trace(tmp_path / "same.mcap", trace, LoopSetup(CFG))
    done = canloop("compare", path)
    assert done.returncode == 0 and "within tolerance (exit 0)" in done.stdout


def test_a_non_default_configuration_is_recorded_whole_and_re_simulated_as_itself(tmp_path):
    """The bug of issue 15: the recording kept 14 hand-picked keys, so compare re-simulated the default plant and
    bus (max |dy| 91 for this experiment). Now the whole configuration travels, and the recording of a
    simulation is that simulation, to the bit."""
    from canloop.plant.effects import PlantEffects
    from canloop.recording.mcapfile import record_trace
    from canloop.config.experiment import BusFaults

    cfg = ExperimentConfig(seed=3, effects=PlantEffects(gain_ratio=1.5), bus_faults=BusFaults(loss=0.1, seed=3))
    trace = simulate(cfg)
    assert simulate(ExperimentConfig(seed=3)).ise != pytest.approx(trace.ise, rel=1e-3)  # the fields matter
    doc = compare_recording(read_recording(record_trace(trace, tmp_path / "nondefault.mcap")))
    assert doc["config_note"] is None and doc["within_tolerance"]
    for name in ("y", "u", "tau_injected"):
        assert doc["summary"][name]["max_abs"] == 0.0, name
    assert doc["ise"]["emulation"] == doc["ise"]["simulation"] == pytest.approx(trace.ise, rel=1e-6)


def test_an_old_recording_without_a_version_is_read_as_before_and_says_so(tmp_path, trace):
    """What canloop wrote before the configuration had a version: 14 keys beside n_samples and speed."""
    legacy = {"model": 2, "delay": "rd75", "seed": 7, "duration_s": 40.0, "h": 0.33, "n_samples": 122, "speed": 1.0,
              "ise_definition": "sampled", "ise_window_s": [13.0, 38.0],
              "reference": {"kind": "square", "amplitude": 1.0, "edges_s": [15.0, 25.0]}, "extra_pole": 0.0,
              "u_limit": None, "bitrate_bps": 500000, "watchdog": None}
    path = tmp_path / "legacy.mcap"
    with Recorder(path, {"config": legacy, "seed": 7}, t0_ns=0) as rec:
        for k in range(trace.t.size):
            rec.sample({"k": k, "t_sample_s": float(trace.t[k]), "y": float(trace.y[k]),
                        "r": float(trace.r[k]), "u": float(trace.u[k]), "node": "controller"})
    doc = compare_recording(read_recording(path))
    assert doc["summary"]["y"]["max_abs"] == 0.0  # the same experiment as CFG
    assert "before version 1" in doc["config_note"] and "12 fields" in doc["config_note"]


def test_a_truncated_recording_has_no_verdict_and_exits_1(tmp_path, trace):
    """Issue 26: a recording truncated to 5000 bytes printed "0 of 122 samples recorded" and then "within
    tolerance (exit 0)". A verdict needs data. This test's recording has smaller metadata than a process run's,
    so 5000 bytes hold its first 8 samples (none of the ISE window: INSUFFICIENT DATA); 3000 bytes hold none
    (NO DATA). Both exit 1 and neither says "within tolerance"."""
    path = write_trace(tmp_path / "whole.mcap", trace, LoopSetup(CFG))
    for size, recorded, kind, words in ((5000, 8, "insufficient_data", "INSUFFICIENT DATA: 0 of the ISE window's 76"),
                                        (3000, 0, "no_data", "NO DATA: 0 of 122 samples recorded")):
        cut = tmp_path / f"cut{size}.mcap"
        cut.write_bytes(path.read_bytes()[:size])
        doc = compare_recording(read_recording(cut))
        assert doc["samples_recorded"] == doc["coverage"]["recorded"] == recorded, size
        assert doc["verdict"] == kind and doc["within_tolerance"] is False, size
        done = canloop("compare", cut)
        assert done.returncode == 1, done.stdout + done.stderr
        assert f"{recorded} of 122 samples recorded" in done.stdout and words in done.stdout, done.stdout
        assert "within tolerance" not in done.stdout


def _keep(trace, ks, tmp_path, name):
    """A recording of the simulation holding only the samples ``ks`` (the others were never recorded)."""
    rec = write_trace(tmp_path / f"{name}-all.mcap", trace, LoopSetup(CFG))
    samples = [s for s in read_recording(rec).samples if s["k"] in ks]
    out = tmp_path / f"{name}.mcap"
    with Recorder(out, {"config": CFG.to_json(), "seed": CFG.seed, "speed": 1.0}, t0_ns=0) as recorder:
        for s in samples:
            recorder.sample({key: value for key, value in s.items() if key not in ("actuation_delay_s",
                                                                                     "actuation_error_s")})
    return out


def test_a_recording_without_the_whole_ise_window_has_no_verdict(tmp_path, trace):
    """The window 13-38 s is k = 40..115 (t_k = 0.33 k); a recording stopped at k = 99 holds 60 of its 76."""
    path = _keep(trace, set(range(100)), tmp_path, "stopped")
    doc = compare_recording(read_recording(path))
    assert doc["coverage"]["window"]["samples"] == 60 and doc["coverage"]["window"]["samples_expected"] == 76
    assert doc["verdict"] == "insufficient_data" and not doc["within_tolerance"]
    done = canloop("compare", path)
    assert done.returncode == 1
    assert "INSUFFICIENT DATA: 60 of the ISE window's 76 samples recorded" in done.stdout


def test_a_partial_recording_that_holds_the_window_states_its_coverage_beside_the_verdict(tmp_path, trace):
    """Samples 0-9 and 118-121 missing (outside the window): a verdict over the 108 recorded, said so."""
    path = _keep(trace, set(range(10, 118)), tmp_path, "partial")
    doc = compare_recording(read_recording(path))
    assert doc["verdict"] == "within" and doc["within_tolerance"]
    assert doc["coverage"]["recorded"] == 108
    done = canloop("compare", path)
    assert done.returncode == 0
    assert "within tolerance over the 108 of 122 samples recorded (PARTIAL) (exit 0)" in done.stdout


def test_the_ise_is_compared_over_equal_coverage(tmp_path):
    """Issue 26: under frame loss the emulation scores no sample whose Measurement was lost (its controller never
    evaluated r), and compare set its ISE over 70 samples against the simulation's over 76 ("difference -2.36").
    Both sides are now over the samples the emulation scored; the whole window's simulated ISE is beside it."""
    from canloop.config.experiment import BusFaults

    cfg = ExperimentConfig(delay="ref", seed=11, bus_faults=BusFaults(loss=0.1, seed=11))
    tr = simulate(cfg)
    lost = LoopSetup(cfg).lost_frames["Measurement"]
    path = tmp_path / "loss.mcap"
    with Recorder(path, {"config": cfg.to_json(), "seed": cfg.seed, "speed": 1.0}, t0_ns=0) as rec:
        for k in range(tr.t.size):  # as the processes record: the sensor's y always, r only when controlled
            rec.sample({"k": k, "t_sample_s": float(tr.t[k]), "y": float(tr.y[k]), "node": "sensor"})
            if not lost[k]:
                rec.sample({"k": k, "t_sample_s": float(tr.t[k]), "r": float(tr.r[k]), "u": float(tr.u[k]),
                            "theta": [float(v) for v in tr.theta[k]], "node": "controller"})
    doc = compare_recording(read_recording(path))
    window = (tr.t >= cfg.ise_window_s[0] - 1e-9) & (tr.t <= cfg.ise_window_s[1] + 1e-9)
    scored = window & ~lost
    assert doc["ise"]["emulation_coverage"]["samples"] == int(scored.sum()) < int(window.sum())
    by_hand = cfg.h * np.sum((tr.r[scored] - tr.y[scored]) ** 2)
    assert doc["ise"]["simulation"] == pytest.approx(by_hand, rel=1e-9)
    assert doc["ise"]["emulation"] == pytest.approx(by_hand, rel=1e-6)  # the recorded y is float32
    assert doc["ise"]["simulation_whole_window"] == pytest.approx(cfg.h * np.sum((tr.r[window] - tr.y[window]) ** 2),
                                                                  rel=1e-9)
    assert abs(doc["ise"]["difference"]) < 1e-5
    assert doc["verdict"] == "within"  # every sample's y recorded: the window is whole
