"""The virtual-time loop: timing semantics, determinism, the reference row, the guards in a closed loop."""

import json

import numpy as np
import pytest

from canloop import paper
from canloop.cli.app import main
from canloop.sim.experiment import ExperimentConfig, NodeTiming
from canloop.plant.effects import PlantEffects
from canloop.sim.loop import simulate


def test_same_seed_same_result_to_the_bit():
    a = simulate(ExperimentConfig(model=2, delay="rd100", seed=5))
    b = simulate(ExperimentConfig(model=2, delay="rd100", seed=5))
    assert a.ise == b.ise
    assert a.u.tobytes() == b.u.tobytes() and a.theta.tobytes() == b.theta.tobytes()
    c = simulate(ExperimentConfig(model=2, delay="rd100", seed=6))
    assert c.ise != a.ise


def test_actuation_at_sampling_instant_plus_injected_delay():
    tr = simulate(ExperimentConfig(model=1, delay="rd100", seed=2))
    late = tr.t_ctrl_rx + ExperimentConfig().timing.actuator_s > tr.t + tr.tau_injected
    on_time = ~late
    assert on_time.sum() > 100
    np.testing.assert_allclose(tr.t_act[on_time], (tr.t + tr.tau_injected)[on_time], atol=1e-12)
    # overruns are applied on arrival (plus the actuator's own computation)
    np.testing.assert_allclose(tr.t_act[late], tr.t_ctrl_rx[late] + 0.0002, atol=1e-12)
    assert tr.events.get("actuator.overrun", 0) == late.sum()


def test_reference_row_within_5_percent_of_the_paper():
    for model in (1, 2):
        tr = simulate(ExperimentConfig(model=model, delay="ref"))
        assert tr.ise == pytest.approx(paper.PUBLISHED["ref"].ise_model1, rel=0.05)


def test_ref_delay_is_computation_plus_mac_access():
    timing = NodeTiming(sensor_s=0.001, controller_s=0.004, actuator_s=0.0005)
    tr = simulate(ExperimentConfig(model=1, delay="ref", timing=timing, bitrate_bps=125_000))
    # two frames on an idle bus plus the three computation times; every sample alike
    frames = tr.tau_actual - (0.001 + 0.004 + 0.0005)
    assert np.ptp(frames) < 1e-12
    assert 2 * 100 / 125_000 < frames[0] < 2 * 160 / 125_000  # 8-byte classic frames: 100-160 bits each


def test_delays_beyond_a_period_keep_the_loop_in_order():
    tr = simulate(ExperimentConfig(model=2, delay="const:0.5"))
    assert np.all(np.diff(tr.t_act[np.isfinite(tr.t_act)]) > 0)
    np.testing.assert_allclose(tr.tau_actual[np.isfinite(tr.tau_actual)], 0.5, atol=1e-9)
    assert np.isfinite(tr.ise)


def test_saturation_keeps_u_bounded_and_loop_finite():
    tr = simulate(ExperimentConfig(model=2, delay="rd100", u_limit=1.5))
    assert np.nanmax(np.abs(tr.u)) <= 1.5
    assert tr.events["controller.saturated"] > 0
    assert np.all(np.isfinite(tr.theta[np.isfinite(tr.theta[:, 0])]))


def test_long_run_without_excitation_stays_finite():
    from canloop.sim.experiment import Reference

    cfg = ExperimentConfig(model=2, delay="ref", duration_s=2000.0, reference=Reference("step", amplitude=0.0))
    tr = simulate(cfg)
    assert np.all(np.isfinite(tr.u)) and np.all(np.isfinite(tr.theta))
    assert np.nanmax(np.abs(tr.y)) < 1e-9  # nothing excites the loop, nothing moves


def test_packet_loss_holds_the_last_value():
    tr = simulate(ExperimentConfig(model=1, delay="ref", effects=PlantEffects(packet_loss_rate=0.2, seed=1)))
    lost = tr.events["bus.lost_control"]
    assert lost > 10
    assert np.isnan(tr.t_act).sum() == lost


def test_cli_sim_json(capsys):
    assert main(["sim", "--model", "1", "--delay", "invgam", "--seed", "3", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert len(doc["theta"]) == 4
    direct = simulate(ExperimentConfig(model=1, delay="invgam", seed=3))
    assert doc["ise"] == direct.ise
    assert doc["delay_mean_ms"] == pytest.approx(float(np.mean(direct.tau_actual)) * 1000)
    assert 0.03 < doc["delay_std_s"] < 0.05


@pytest.mark.parametrize(
    "argv",
    [
        ["sim", "--model", "3"],
        ["sim", "--delay", "nope"],
        ["sim", "--seed", "-1"],
        ["sim", "--duration", "abc"],
        ["table", "--seeds", "0"],
    ],
)
def test_cli_bad_input_is_one_line_exit_2(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        code = main(argv)
        raise SystemExit(code)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_cli_table_json_small(capsys):
    assert main(["table", "--seeds", "2", "--workers", "1", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["seeds"] == 2
    assert [r["delay"] for r in doc["rows"]] == list(paper.DELAY_NAMES)
    row = {r["delay"]: r for r in doc["rows"]}
    assert row["rd100"]["paper"]["ise_model1"] == 8.53
    assert row["ref"]["improvement_pct"] == 0.0
    for key in ("mean_ms", "std_s", "ise_model1", "ise_model2", "improvement_pct", "ise_model1_ci95"):
        assert key in row["invgam"]
    assert row["invgam"]["mean_ms"] == pytest.approx(251, abs=15)


def test_higher_priority_interference_delays_the_loop_and_a_babbler_starves_it():
    from canloop.busconf.canbus import PeriodicSource

    quiet = simulate(ExperimentConfig(model=1, delay="ref", bitrate_bps=125_000))
    # a 0x001 frame every 1.1 ms: each loop frame may wait for one (at 125 kbit/s one frame is ~1.08 ms)
    busy = simulate(
        ExperimentConfig(model=1, delay="ref", bitrate_bps=125_000, interference=(PeriodicSource(0x001, 0.0011),))
    )
    assert np.nanmean(busy.tau_actual) > np.nanmean(quiet.tau_actual) + 0.0005
    assert busy.events["bus.interference.0x1"] > 30_000
    # a babbling node from 20 s to 30 s: no loop frame gets the bus, the plant input is held
    babble = simulate(
        ExperimentConfig(model=1, delay="ref", interference=(PeriodicSource(0x001, 0.0, offset_s=20.0, stop_s=30.0),))
    )
    starved = (babble.t > 20.01) & (babble.t < 29.9)
    assert np.all(babble.t_act[starved] >= 30.0 - 1e-9) or np.all(np.isnan(babble.t_act[starved]))
    assert np.isfinite(babble.ise)


def test_cli_table_sensitivity_runs_every_variant(capsys):
    from canloop.sim.tables import sensitivity_variants

    assert main(["table", "--seeds", "1", "--sensitivity", "--sensitivity-seeds", "1", "--workers", "1", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    variants = doc["sensitivity"]["variants"]
    assert len(variants) == len(sensitivity_variants(ExperimentConfig()))
    by = {v["variant"]: v for v in variants}
    assert by["defaults"]["ise_ref_model1"] == pytest.approx(doc["rows"][0]["ise_model1"])
    # the continuous-error ISE is a different number from the sampled one
    assert by["ISE of the continuous error"]["ise_ref_model1"] != by["defaults"]["ise_ref_model1"]
    for v in variants:
        assert set(v["delays"]) == {"rd100", "invgam"}


def test_cli_u_limit_clips_the_control_signal(capsys):
    assert main(["sim", "--delay", "rd100", "--u-limit", "0.8", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["events"]["controller.saturated"] > 0
    tr = simulate(ExperimentConfig(delay="rd100", u_limit=0.8))
    assert np.nanmax(np.abs(tr.u)) == pytest.approx(0.8)
    assert doc["ise"] == tr.ise


def test_cli_sequences_json_matches_table_1(capsys):
    assert main(["sequences", "--samples", "50000", "--seed", "4", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    rows = {r["delay"]: r for r in doc["rows"]}
    assert set(rows) == {"rd75", "rd100", "norm", "gam", "invgam"}
    for name, row in rows.items():
        assert row["mean_ms"] == pytest.approx(paper.PUBLISHED[name].mean_ms, abs=3.0)
        assert row["std_s"] == pytest.approx(paper.PUBLISHED[name].std_s, abs=0.006)
        assert 0.0 <= row["min_ms"] and row["max_ms"] < paper.H_S * 1000


def test_cli_plots_are_written(tmp_path, capsys):
    from PIL import Image

    assert main(["sim", "--delay", "invgam", "--plots", str(tmp_path / "sim"), "--json"]) == 0
    sim_doc = json.loads(capsys.readouterr().out)
    assert len(sim_doc["plots"]) == 1
    assert main(["table", "--seeds", "1", "--workers", "1", "--plots", str(tmp_path / "table"), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    names = sorted(p.split("/")[-1] for p in doc["plots"])
    assert names == ["delay_sequences.png", "fig5_ref.png", "fig6_rd100.png", "fig7_invgam.png"]
    for path in doc["plots"] + sim_doc["plots"]:
        with Image.open(path) as img:  # a real PNG with content
            assert img.format == "PNG" and img.size[0] > 500 and img.size[1] > 300


def test_cli_sim_record_is_a_recording_replay_reads(tmp_path, capsys):
    from canloop.analysis.replay import summarize
    from canloop.recording.mcapfile import read_recording

    path = tmp_path / "sim.mcap"
    assert main(["sim", "--delay", "gam", "--seed", "5", "--record", str(path), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    rec = read_recording(path)
    assert rec.recovered["complete"] and len(rec.samples) == doc["samples"]
    assert summarize(rec)["ise"] == pytest.approx(doc["ise"], rel=1e-6)  # y as float32 in the recording
    assert not list(tmp_path.glob("*.part"))


@pytest.mark.parametrize("tau", [0.1, 0.165, 0.25])
def test_model2_at_a_constant_delay_realises_the_designed_reference_response(tau):
    """With the delay constant, model 2 is exact (eqs. 14-19), so the loop's output is the designed reference
    response B Am(1) / (B(1) Am) r (section 3.2), computed here independently with scipy's lfilter from the final
    estimate; its ISE is the design's. (Why model 2's ISE is not lower: the design keeps B's delay.)"""
    from scipy import signal

    from canloop.nodes.design import DesignSpec

    tr = simulate(ExperimentConfig(model=2, delay=f"const:{tau}"))
    theta = tr.theta[-1]
    B = np.r_[0.0, theta[2:]]
    Am = DesignSpec().Am
    num = B * Am.sum() / B.sum()
    designed, _ = signal.lfilter(num, Am, tr.r, zi=signal.lfilter_zi(num, Am) * tr.r[0])
    window = (tr.t >= 13.0) & (tr.t <= 38.0)
    assert np.abs(tr.y[window] - designed[window]).max() < 1e-3
    assert tr.ise == pytest.approx(0.33 * np.sum((tr.r[window] - designed[window]) ** 2), rel=1e-3)
