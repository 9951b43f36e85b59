"""The delay compensators of issue 11 (canloop.nodes.compensation, canloop.plant.delay_dependence): known answers
computed another way (eq. 18 through ss2tf, the plant integrated segment by segment with its own ZOH, Table 1's
sequences), the buffered actuator's constant delay, the measured identifier's convergence, and bad input."""

from __future__ import annotations

import numpy as np
import pytest

from canloop.errors import InputError
from canloop.nodes.compensation import COMPENSATORS, measured_regressor
from canloop.nodes.identification import RecursiveLeastSquares, RLSSettings
from canloop.plant.delay_dependence import (
    basis,
    basis_coefficients,
    basis_error,
    delay_free_parameters,
    delay_terms,
    measured_parameters,
    numerator,
)
from canloop.plant.model import discrete_parameters, fractional_delay_matrices, paper_plant, zoh
from canloop.config.experiment import ExperimentConfig
from canloop.sim.loop import simulate
from canloop.config.setup import LoopSetup, default_buffer_s, natural_delay_s

H = 0.33
PLANT = paper_plant()


def _open_loop_data(n: int, seed: int):
    """y(t_k) of the plant under random u(k) applied at t_k + tau_k, tau_k uniform on [0, h): integrated segment
    by segment with the plant's ZOH (u(k-1) over [t_k, t_k + tau_k), u(k) after), not with Gamma_2, Gamma_3."""
    A, B, C = PLANT.state_space
    rng = np.random.default_rng(seed)
    u, tau = rng.standard_normal(n), rng.uniform(0.0, H, n)
    x, y, u_prev = np.zeros(2), np.zeros(n), 0.0
    for k in range(n):
        y[k] = C @ x
        E1, F1 = zoh(A, B, tau[k])
        E2, F2 = zoh(A, B, H - tau[k])
        x = E2 @ (E1 @ x + F1 * u_prev) + F2 * u[k]
        u_prev = u[k]
    return y, u, tau


def test_the_registry_names_every_compensator_and_its_bus_cost():
    assert list(COMPENSATORS) == ["none", "buffered", "measured", "lqg"]
    assert [c.bytes_per_sample for c in COMPENSATORS.values()] == [16, 16, 24, 24]
    assert [c.reports_actuation for c in COMPENSATORS.values()] == [False, False, True, True]


@pytest.mark.parametrize("tau", [0.0, 0.05, 0.165, 0.3, 0.329])
def test_a_constant_delay_gives_eq_18s_numerator(tau):
    # b_i = b0_i - d_i + d_(i-1) against discrete_parameters (eq. 18 by ss2tf of each Gamma): the same numbers
    # by another route; b0 is eq. 10's numerator (model 1 at tau = 0)
    a, b0 = delay_free_parameters(PLANT, H)
    exact = discrete_parameters(PLANT, H, tau, 3)
    np.testing.assert_allclose(a, exact[:2], atol=1e-13)
    np.testing.assert_allclose(numerator(b0, delay_terms(PLANT, H, tau)), exact[2:], atol=1e-13)
    np.testing.assert_allclose(b0, discrete_parameters(PLANT, H, 0.0, 2)[2:], atol=1e-13)


def test_the_delay_dependent_model_explains_data_with_a_different_delay_every_sample_exactly():
    # y(k) = a y + b0 u + d_1(tau_(k-1)) (u(k-2) - u(k-1)) + d_2(tau_(k-2)) (u(k-3) - u(k-2)), eq. 14 with
    # Cayley-Hamilton, holds to rounding on data integrated without Gamma_2 / Gamma_3
    y, u, tau = _open_loop_data(40, seed=4)
    a, b0 = delay_free_parameters(PLANT, H)
    worst = 0.0
    for k in range(3, 40):
        d1, d2 = delay_terms(PLANT, H, tau[k - 1])[0], delay_terms(PLANT, H, tau[k - 2])[1]
        y_hat = (a[0] * y[k - 1] + a[1] * y[k - 2] + b0[0] * u[k - 1] + b0[1] * u[k - 2]
                 + d1 * (u[k - 2] - u[k - 1]) + d2 * (u[k - 3] - u[k - 2]))
        worst = max(worst, abs(y_hat - y[k]))
    assert worst < 1e-12
    # while the constant-delay model 2 at the mean delay misses by far more
    th2 = discrete_parameters(PLANT, H, float(tau.mean()), 3)
    miss = max(abs(th2 @ [y[k - 1], y[k - 2], u[k - 1], u[k - 2], u[k - 3]] - y[k]) for k in range(3, 40))
    assert miss > 1e-3


@pytest.mark.parametrize("degree, bound", [(1, 0.02), (2, 4.2e-4), (3, 1.7e-5), (4, 3.6e-7)])
def test_the_basis_fits_gamma_3_over_the_whole_period_as_stated(degree, bound):
    # d_m(tau) = C F_m Gamma_3(tau), Gamma_3 from fractional_delay_matrices (eq. 17), on a grid the fit never saw
    grid = np.linspace(0.0, H, 56)[:-1] + 0.0029
    p = basis_coefficients(PLANT, H, degree)
    err = max(np.abs(p @ basis(t / H, degree) - delay_terms(PLANT, H, t)).max() for t in grid)
    assert err < bound
    assert basis_error(PLANT, H, degree) == pytest.approx(err, rel=0.25)
    # and d_m is Gamma_3 seen through C F_m: with F_1 = I, d_1 = C Gamma_3 exactly
    _, gammas, _ = fractional_delay_matrices(PLANT, H, 0.2)
    assert delay_terms(PLANT, H, 0.2)[0] == pytest.approx(PLANT.state_space[2] @ gammas[1], abs=1e-15)


def test_rls_on_the_delay_dependent_parameters_converges_to_the_exact_ones_on_noise_free_data():
    y, u, tau = _open_loop_data(200, seed=1)
    exact = measured_parameters(PLANT, H)
    rls = RecursiveLeastSquares(2, RLSSettings(forgetting=1.0, p0=1e4, trace_max=1e12))
    rls.theta, rls.P = [0.0] * exact.size, np.eye(exact.size) * 1e4  # from nothing: not from the answer
    for k in range(3, y.size):
        phi = measured_regressor([y[k - 1], y[k - 2]], [u[k - 1], u[k - 2], u[k - 3]], [tau[k - 1], tau[k - 2]], H)
        rls.update(phi, y[k])
    theta = rls.theta
    np.testing.assert_allclose(theta[:4], exact[:4], atol=5e-5)  # a_1, a_2, b0_1, b0_2
    grid = np.linspace(0.0, H, 97, endpoint=False)
    p = theta[4:].reshape(2, -1)
    curve_err = max(np.abs(p @ basis(t / H) - delay_terms(PLANT, H, t)).max() for t in grid)
    assert curve_err < 3 * basis_error(PLANT, H)  # the delay dependence, to the basis's own accuracy


def test_buffered_at_a_constant_delay_the_plant_sees_exactly_d():
    cfg = ExperimentConfig(delay="const:0.1", compensator="buffered", buffer_s=0.2)
    tr = simulate(cfg)
    np.testing.assert_allclose(tr.t_act - tr.t, 0.2, atol=1e-12)
    assert "actuator.buffer_late" not in tr.events and "actuator.overrun" not in tr.events
    # the controller started from the exact model at tau = d, and the data agree with it: it stays there
    np.testing.assert_allclose(tr.theta[-1], discrete_parameters(PLANT, H, 0.2, 3), atol=1e-5)


def test_buffered_holds_each_sample_to_max_d_tau_and_counts_the_late_ones():
    cfg = ExperimentConfig(delay="rd100", seed=2, compensator="buffered", buffer_s=0.25)
    tr = simulate(cfg)
    expected = np.maximum(0.25, tr.tau_injected)
    late = tr.tau_injected > 0.25
    np.testing.assert_allclose((tr.t_act - tr.t)[tr.tau_injected > natural_delay_s(cfg)],
                               expected[tr.tau_injected > natural_delay_s(cfg)], atol=1e-12)
    assert tr.events["actuator.buffer_late"] == int(late.sum()) > 0


def test_the_default_buffer_is_the_stated_percentile_and_never_below_the_loops_own_delay():
    rd100 = default_buffer_s(ExperimentConfig(delay="rd100", compensator="buffered"))
    assert rd100 == pytest.approx(0.99 * H, abs=1e-3)  # uniform on [0, h): the 99th percentile is 0.99 h
    assert default_buffer_s(ExperimentConfig(delay="rd100", compensator="buffered",
                                             buffer_percentile=50.0)) == pytest.approx(H / 2, abs=2e-3)
    ref = ExperimentConfig(delay="ref", compensator="buffered")
    assert default_buffer_s(ref) == pytest.approx(natural_delay_s(ref) + 1e-4)
    # 0.2 + 1 + 0.2 ms of computation and two 135-bit frames at 500 kbit/s
    assert natural_delay_s(ref) == pytest.approx(0.0014 + 2 * 135 / 500_000)
    tr = simulate(ref)
    assert "actuator.buffer_late" not in tr.events


def test_measured_controller_knows_the_actual_delays_and_designs_for_their_moments():
    cfg = ExperimentConfig(delay="invgam", seed=1, compensator="measured")
    setup = LoopSetup(cfg)
    tr = simulate(cfg)
    assert not any(key.startswith("controller.delay") for key in tr.events)  # every delay reported in time
    # the moments the design used at the end: the reports' delays (the actual ones, to the frame's 1 us)
    # of samples <= n-3, exponentially forgotten with lambda, computed here from the trace
    s = np.round(tr.t_act - tr.t, 6)[: cfg.n_samples - 2] / H
    w = cfg.rls.forgetting ** np.arange(s.size)[::-1]
    moments = [float(np.sum(w * s**j) / np.sum(w)) for j in (1, 2, 3)]
    th = tr.theta[-1]
    d = [th[4 + 3 * m: 7 + 3 * m] @ moments for m in (0, 1)]
    np.testing.assert_allclose(tr.design_theta, list(th[:2]) + numerator(th[2:4], d), atol=1e-12)
    # noise-free, from the nominal model: the identifier holds the exact parameters to the basis's accuracy,
    # and its one-step prediction error is far below model 2's under the same delays
    np.testing.assert_allclose(th[:4], measured_parameters(PLANT, H)[:4], atol=1e-4)
    model2 = simulate(cfg.with_(compensator="none"))
    w13 = (tr.t >= 13) & (tr.t <= 38)
    assert np.sqrt(np.nanmean(tr.prediction_error[w13] ** 2)) < 0.1 * np.sqrt(
        np.nanmean(model2.prediction_error[w13] ** 2))
    assert setup.compensator.frames_per_sample == 3


def test_measured_from_a_wrong_start_learns_the_delay_dependence_in_closed_loop():
    generic = (1.0, -0.25, 0.1, 0.1) + (0.0,) * 6
    cfg = ExperimentConfig(delay="rd100", seed=0, compensator="measured", rls=RLSSettings(theta0=generic))
    tr = simulate(cfg)
    exact = measured_parameters(PLANT, H)
    # two reference edges in 40 s are little excitation: the delay-free part comes within 1e-2 (it started 0.7
    # away), and the model predicts y(k) several times better than model 2 from the same generic start
    np.testing.assert_allclose(tr.theta[-1][:4], exact[:4], atol=1e-2)
    model2 = simulate(ExperimentConfig(delay="rd100", seed=0, rls=RLSSettings(theta0=generic[:5])))
    w = (tr.t >= 13) & (tr.t <= 38)
    rms = [np.sqrt(np.nanmean(t.prediction_error[w] ** 2)) for t in (tr, model2)]
    assert rms[0] < 0.3 * rms[1]


def test_a_lost_control_frame_is_never_fed_to_the_measured_identifier():
    from canloop.config.experiment import BusFaults

    cfg = ExperimentConfig(delay="invgam", compensator="measured",
                           bus_faults=BusFaults(loss=1.0, messages=("Control",), window_s=(20.0, 20.5)))
    tr = simulate(cfg)
    assert tr.events["bus.injected.loss.Control"] == 2
    assert tr.events["controller.delay_unreported"] == 2  # the two samples whose write was never reported
    assert tr.events["controller.identification_skipped"] >= 2


@pytest.mark.parametrize("changes, words", [
    ({"compensator": "buffered", "buffer_s": 0.4}, "0 <= d < h"),
    ({"compensator": "buffered", "buffer_s": -0.1}, "0 <= d < h"),
    ({"buffer_s": 0.1}, "only the buffered"),
    ({"compensator": "measured", "model": 1}, "model 2's structure"),
    ({"compensator": "smith"}, "use one of none, buffered, measured"),
    ({"compensator": "buffered", "buffer_percentile": 0.0}, "(0, 100]"),
])
def test_a_bad_compensator_configuration_is_refused_by_name(changes, words):
    with pytest.raises(InputError, match=words.replace("(", r"\(").replace(")", r"\)").replace("[", r"\[")):
        ExperimentConfig(**changes)


@pytest.mark.parametrize("changes, words", [
    ({"compensator": "measured", "delay": "const:0.4"}, "not within the period"),
    ({"compensator": "buffered", "delay": "const:0.35"}, "99th percentile, 0.35 s, is not within the period"),
])
def test_a_sequence_the_compensator_cannot_hold_is_refused_before_a_node_is_built(changes, words):
    with pytest.raises(InputError, match=words):
        LoopSetup(ExperimentConfig(**changes))


@pytest.mark.parametrize("flags, words", [
    (["--compensator", "buffered", "--buffer", "0.4"], "0 <= d < h"),
    (["--compensator", "measured", "--delay", "const:0.5"], "not within the period"),
    (["--compensator", "buffered", "--delay", "const:1"], "give --buffer D below h"),
])
def test_command_line_bad_compensator_input_is_one_line_and_exit_2(flags, words, capsys):
    from canloop.cli.app import main

    assert main(["sim", *flags]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and words in err


def test_cost_of_a_measured_recording_designs_for_the_runs_expected_numerator(tmp_path, capsys):
    import json

    from canloop.cli.app import main
    from canloop.nodes.design import DesignSpec, pole_placement
    from canloop.recording.mcapfile import record_trace

    tr = simulate(ExperimentConfig(delay="rd100", compensator="measured"))
    path = tmp_path / "measured.mcap"
    record_trace(tr, path)
    assert main(["cost", "--delay", "rd100", "--controller", str(path), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    rst = pole_placement(tr.design_theta, DesignSpec())
    np.testing.assert_allclose(doc["R"], rst.R, atol=1e-9)
    np.testing.assert_allclose(doc["S"], rst.S, atol=1e-9)


@pytest.mark.parametrize("text", ['{"R": [1, 0.5], "S": [1]}', "not json at all", '{"R": [2, 1], "S": [1], "T": [1]}'])
def test_a_controller_file_that_is_not_one_is_one_line_and_exit_2(tmp_path, capsys, text):
    from canloop.cli.app import main

    path = tmp_path / "controller.json"
    path.write_text(text)
    assert main(["cost", "--delay", "rd100", "--controller", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "controller" in err


# --- both runtimes: the wall-clock loop (threads on python-can's virtual bus) against the simulation ----------

@pytest.fixture(scope="module", params=[("measured", None), ("buffered", 0.2)], ids=["measured", "buffered"])
def wallclock_run(request, tmp_path_factory):
    from canloop.realtime.inprocess import run_inprocess
    from canloop.recording.mcapfile import read_recording

    compensator, buffer_s = request.param
    # delays drawn uniformly on [80, 250] ms: 80 ms of experiment time (27 ms of wall time at speed 3) from the
    # loop's own delay and from the next sample, so that a loaded machine's scheduling hiccups (the threads
    # share a GIL) do not make the wall-clock loop another experiment
    folder = tmp_path_factory.mktemp("compensated")
    delays = folder / "delays.txt"
    delays.write_text("\n".join(f"{v:.6f}" for v in np.random.default_rng(11).uniform(0.08, 0.25, 60)))
    cfg = ExperimentConfig(delay=f"file:{delays}", duration_s=10.0, compensator=compensator, buffer_s=buffer_s)
    path = folder / "loop.mcap"
    run = run_inprocess(cfg, speed=3.0, record=path, start_lead_s=3.0)  # the drivers are built after t0 is set
    return cfg, run, read_recording(path), simulate(cfg)


def test_the_wall_clock_loop_runs_the_compensator_and_compare_holds_it_to_the_simulation(wallclock_run):
    from canloop.analysis.compare import compare_recording

    cfg, run, rec, trace = wallclock_run
    assert run.errors == {}
    n = cfg.n_samples
    assert [s["k"] for s in rec.samples] == list(range(n))
    actuated = sum(s["t_actuation_s"] is not None for s in rec.samples)
    assert actuated >= n - 2  # a frame the loaded machine made late may be superseded by the next one
    by_id = {i: sum(f["id"] == i for f in rec.frames) for i in (0x100, 0x110, 0x120)}
    # one Measurement and one Control frame per sample, and under measured one Actuated per value written
    assert by_id == {0x100: n, 0x110: n, 0x120: actuated if cfg.compensator == "measured" else 0}
    doc = compare_recording(rec)
    assert doc["summary"]["tau_injected"]["max_abs"] == 0.0
    assert all(doc["summary"][q]["compared"] >= n - 2 for q in ("y", "u", "theta"))
    assert doc["summary"]["delay"]["compared"] + doc["summary"]["natural_delay"]["compared"] >= n - 2
    # at the recording's own instants the compensator's loop is the simulation's, every sample (compare replays
    # them; the clock's own timing is judged apart)
    assert all(doc["summary"][q]["samples_over_tolerance"] == 0 for q in ("y", "u", "theta")), doc["summary"]
    # the same objects in the same order: u agrees with the simulation sample by sample except where the wall
    # clock's timing made a difference (a sample or an actuation late by a loaded machine's scheduling, times
    # the speed factor), which the adaptive loop then carries
    # (how close u stays to the simulation's is the machine's business: canloop compare reports it)
    du = np.array([abs(s["u"] - trace.u[s["k"]]) for s in rec.samples])
    assert du[0] == pytest.approx(0.0, abs=1e-12)
    if cfg.compensator == "buffered":  # u(k) is never written before t_k + max(d, tau_k), the buffer's instant
        t_act = np.array([np.nan if s["t_actuation_s"] is None else s["t_actuation_s"] for s in rec.samples])
        k = np.array([s["k"] for s in rec.samples])
        done = np.isfinite(t_act)
        assert np.all(t_act[done] - k[done] * cfg.h >= np.maximum(0.2, trace.tau_injected[k[done]]) - 1e-8)
    # and where they differ, it is the timing, never the logic: the frames the controller received (the recorder
    # heard them in the same order on the virtual bus), fed to a controller object of the same setup, give the
    # recorded u and theta to the bit, Actuated reports included
    from canloop.busconf.codec import FrameCodec, Receiver
    from canloop.busconf.messages import Actuated, Measurement

    codec = FrameCodec()
    receiver = Receiver(codec, ("Measurement", "Actuated"))
    controller = LoopSetup(cfg).controller()
    recorded = {s["k"]: s for s in rec.samples}
    checked = reports = 0
    for frame in sorted(rec.frames, key=lambda f: f["header"]["seq"]):
        obj = receiver.receive(_can_message(frame))
        if isinstance(obj, Actuated):
            controller.on_actuated(obj)
            reports += 1
        elif isinstance(obj, Measurement):
            c = controller.on_measurement(obj)
            assert c.u == recorded[c.k]["u"]
            assert list(controller.theta) == recorded[c.k]["theta"]
            checked += 1
    assert checked == n and reports == (actuated if cfg.compensator == "measured" else 0)


def _can_message(frame: dict):
    import base64

    import can

    return can.Message(arbitration_id=frame["id"], is_extended_id=frame["is_extended"], dlc=frame["dlc"],
                       data=base64.b64decode(frame["data"]))


def test_table_compensators_puts_both_beside_models_1_and_2_with_the_same_runs(capsys):
    import json

    from canloop.cli.app import main

    assert main(["table", "--seeds", "1", "--compensators", "--no-cost", "--workers", "1", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    comp = doc["compensators"]
    assert comp["loops"] == ["model 1", "model 2", "buffered", "measured", "lqg"]
    for row, paper_row in zip(comp["rows"], doc["rows"]):
        assert row["delay"] == paper_row["delay"]
        # models 1 and 2 in the comparison are the paper table's runs, to the bit
        assert row["loops"]["model 1"]["ise"]["mean"] == paper_row["ise_model1"]
        assert row["loops"]["model 2"]["ise"]["mean"] == paper_row["ise_model2"]
    ref = comp["rows"][0]["loops"]
    assert ref["measured"]["ise"]["mean"] == pytest.approx(ref["model 2"]["ise"]["mean"], abs=5e-3)


def test_the_comparison_prices_each_converged_controller_analytically():
    from canloop.nodes.design import DesignSpec, pole_placement
    from canloop.sim.comparison import compensator_table, run_with_cost
    from canloop.sim.cost import analytic_cost, delay_distribution, held_distribution

    doc = compensator_table(seeds=2, delays=("rd100",), loops=("buffered", "measured"), workers=1)
    for name in ("buffered", "measured"):
        e = doc["rows"][0]["loops"][name]
        assert e["adaptation"]["mean"] == pytest.approx(e["ise"]["mean"] - e["expected_ise_converged"]["mean"])
    # one buffered run by hand: its final design, frozen, under max(d, tau) of rd100's distribution
    cfg = ExperimentConfig(delay="rd100", seed=1, compensator="buffered")
    tr = simulate(cfg)
    d = LoopSetup(cfg).buffer_s
    by_hand = analytic_cost(pole_placement(tr.design_theta, DesignSpec()),
                            held_distribution(delay_distribution("rd100", H), d), cfg)["expected_ise"]
    assert run_with_cost(cfg).expected_ise == pytest.approx(by_hand, rel=1e-12)
    # a constant d and the exact model from the start: the frozen loop is the adaptive one (no late frame here)
    assert by_hand == pytest.approx(tr.ise, abs=2e-3)
