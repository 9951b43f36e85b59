"""canloop diagnose: hidden effects found blind, `none` stays `none`, bad input is one line and exit 2.

Known answers here come from the data generator (which knows the truth and never hands it to diagnose: the CSV
holds t, y, u, r only), from records made outside canloop (scipy's integration of the plant, with the effect,
its size and the tolerance set in the test) and from independent computations (exact event-by-event integration,
scipy's step).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import signal

from canloop.diagnosis.cases import draw_case, tolerance
from canloop.diagnosis.fitting import Projector, fit_linear
from canloop.diagnosis.nominal import NominalPlant
from canloop.cli.app import main
from canloop.plant import ContinuousPlant, PlantIntegrator, discrete_parameters, paper_plant

H = 0.33


def run_cli(capsys, *argv) -> tuple[int, str, str]:
    code = main(["diagnose", *map(str, argv)])
    out, err = capsys.readouterr()
    return code, out, err


def diagnose_json(capsys, path, *extra) -> dict:
    code, out, err = run_cli(capsys, path, "--json", "--no-control-gain", *extra)
    assert code == 0, err
    return json.loads(out)


# one seeded random draw (size, noise 0.005-0.02) per cause, closed and open loop alternating
CASES = [
    ("none", "closed", 11),
    ("none", "open", 12),
    ("fractional_delay", "closed", 13),
    ("constant_delay", "open", 14),
    ("actuator_saturation", "closed", 15),
    ("deadzone", "open", 16),
    ("quantization", "closed", 17),
    ("gain_mismatch", "open", 18),
    ("packet_loss", "closed", 19),
    ("load_disturbance", "open", 20),
    ("sensor_bias", "closed", 21),
    ("fractional_delay", "open", 22),
]


@pytest.mark.parametrize("cause,loop,seed", CASES)
def test_hidden_effect_found_blind(tmp_path, capsys, cause, loop, seed):
    case = draw_case(seed, cause, loop)
    path = tmp_path / "measured.csv"
    case.write_csv(path)
    header = path.read_text().splitlines()[0]
    assert "t_act" not in header  # blind: no actuation instants, no truth in the file
    rep = diagnose_json(capsys, path)
    assert rep["cause"] == cause, (rep["cause"], case.truth, rep["ranking"][:3])
    assert rep["input"]["t_act_used"] is False
    for key, true in case.truth.items():
        tol = tolerance(cause, key, case.truth, H)
        assert abs(rep["estimate"][key] - true) <= tol, (key, rep["estimate"][key], true, tol)
    assert "fit_pct" in rep["nominal"] and "fit_pct" in rep["extended"]
    if cause not in ("none", "quantization"):
        # the extension predicts held-out data better than the nominal model (rounding a prediction does not
        # make it closer to a noisy quantized measurement: quantization has no prediction gain to speak of)
        assert rep["gain"]["prediction"]["extended"]["rms"] < rep["gain"]["prediction"]["nominal"]["rms"]
        assert rep["ranking"][0]["cause"] == cause


def _scipy_open_loop_record(path, gain=1.0, delay_s=0.0, bias=0.0, seed=5):
    """A 60 s open-loop record made outside canloop: seeded random steps of u held 4-10 samples, the plant
    1.5 gain / (s^2 + 0.5 s + 1.5) integrated by scipy (tests/harness.py) with u(k) applied from t_k + delay_s,
    read at t_k, plus bias and white noise of std 0.005."""
    from harness import plant_output_at, staircase

    n, rng = 182, np.random.default_rng(seed)
    u = staircase(rng, n)
    t = np.arange(n) * H
    y = plant_output_at(t, t + delay_s, u, num=(1.5 * gain,)) + bias + 0.005 * rng.standard_normal(n)
    path.write_text("t,y,u\n" + "".join(f"{float(a)!r},{float(b)!r},{float(c)!r}\n" for a, b, c in zip(t, y, u)))
    return path


@pytest.mark.parametrize("cause, effect, key, truth, tol", [
    ("none", {}, None, None, None),
    ("gain_mismatch", {"gain": 1.25}, "gain_ratio", 1.25, 0.0125),  # 1 %
    ("constant_delay", {"delay_s": 0.1}, "delay_s", 0.1, 0.005),  # 5 ms, 1.5 % of h
    ("constant_delay", {"delay_s": 0.25}, "delay_s", 0.25, 0.005),
    ("sensor_bias", {"bias": 0.1}, "bias", 0.1, 0.005),  # the noise's std
])
def test_an_effect_made_outside_canloop_is_found_blind(tmp_path, capsys, cause, effect, key, truth, tol):
    """The truth and the pass bound set here, not by the project's case generator (diagnose_cases)."""
    rep = diagnose_json(capsys, _scipy_open_loop_record(tmp_path / "scipy.csv", **effect))
    assert rep["cause"] == cause, rep["ranking"][:3]
    if key is not None:
        assert abs(rep["estimate"][key] - truth) <= tol, rep["estimate"]


def test_t_act_is_used_and_gives_the_measured_delay_statistics(tmp_path, capsys):
    case = draw_case(31, "fractional_delay", "closed")
    path = tmp_path / "with_tact.csv"
    case.write_csv(path, with_t_act=True)
    rep = diagnose_json(capsys, path)
    tau = case.t_act - case.t
    assert rep["input"]["t_act_used"] is True
    assert rep["cause"] == "fractional_delay"
    assert rep["estimate"]["mean_s"] == pytest.approx(np.mean(tau), abs=1e-9)
    assert rep["estimate"]["std_s"] == pytest.approx(np.std(tau, ddof=1), abs=1e-9)
    assert rep["extended"]["uses_t_act"] is True


def test_packet_loss_rate_from_t_act(tmp_path, capsys):
    case = draw_case(32, "packet_loss", "open")
    path = tmp_path / "loss.csv"
    case.write_csv(path, with_t_act=True)
    rep = diagnose_json(capsys, path)
    assert rep["cause"] == "packet_loss"
    assert rep["estimate"]["rate"] == pytest.approx(np.mean(~np.isfinite(case.t_act)), abs=1e-12)


def test_human_output_and_plots(tmp_path, capsys, saved_figures):
    case = draw_case(33, "constant_delay", "closed")
    path = tmp_path / "d.csv"
    case.write_csv(path)
    code, out, err = run_cli(capsys, path, "--plots", tmp_path / "plots")
    assert code == 0, err
    assert "Cause: constant_delay" in out
    assert "Ranking" in out and "Gain on held-out data" in out
    assert "What each cause does to the loop" in out and "added to the nominal loop: ISE" in out  # issue 27
    for name in ("diagnose_outputs.png", "diagnose_residuals.png"):
        saved_figures.assert_drawn(tmp_path / "plots" / name)


def test_plots_show_the_data_and_the_residual_diagnostics(tmp_path, capsys, saved_figures):
    """The figures' lines are the measured data, the fits and the residual statistics the JSON report gives."""
    case = draw_case(33, "constant_delay", "closed")
    path = tmp_path / "d.csv"
    case.write_csv(path)
    rep = diagnose_json(capsys, path, "--plots", tmp_path / "plots")
    outputs, inputs = saved_figures["diagnose_outputs.png"].axes
    t, y = saved_figures.line(outputs, "measured y")
    np.testing.assert_allclose(t, case.t, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(y, case.y)
    np.testing.assert_array_equal(saved_figures.line(inputs, index=0)[1], case.u)
    labels = [ln.get_label() for ln in outputs.get_lines()]
    assert labels == ["measured y", f"nominal model (fit {rep['nominal']['fit_pct']:.1f} %)",
                      f"extended: constant_delay (fit {rep['extended']['fit_pct']:.1f} %)"]
    nominal = saved_figures.line(outputs, labels[1])[1]
    extended = saved_figures.line(outputs, labels[2])[1]
    # the extension fits the measured y better than the nominal model, as its fit % says
    assert np.sum((y - extended) ** 2) < np.sum((y - nominal) ** 2)
    assert (outputs.get_ylabel(), inputs.get_ylabel(), inputs.get_xlabel()) == (
        "output y", "recorded control value u", "time t (s)")
    residual_ax, _, acf_ax, ccf_ax = saved_figures["diagnose_residuals.png"].axes
    np.testing.assert_allclose(saved_figures.line(residual_ax, index=0)[1], y - nominal, rtol=0, atol=1e-12)
    ev = rep["nominal"]["residual"]
    for ax, key in ((acf_ax, "autocorrelation"), (ccf_ax, "cross_correlation_u")):
        (stem,) = ax.containers
        np.testing.assert_allclose(stem.markerline.get_xdata(), ev[key]["lags"])
        np.testing.assert_allclose(stem.markerline.get_ydata(), ev[key]["rho"])
        bounds = sorted(ln.get_ydata()[0] for ln in ax.get_lines() if ln is not stem.markerline
                        and ln is not stem.baseline and ln.get_ydata()[0] != 0.0)  # not the zero line
        assert bounds == pytest.approx([-ev[key]["bound_99"], ev[key]["bound_99"]])


def test_columns_in_any_order_and_plant_override(tmp_path, capsys):
    case = draw_case(34, "gain_mismatch", "open")
    path = tmp_path / "shuffled.csv"
    lines = ["u,y,t"] + [f"{float(u)!r},{float(y)!r},{float(t)!r}" for t, y, u in zip(case.t, case.y, case.u)]
    path.write_text("\n".join(lines) + "\n")
    rep = diagnose_json(capsys, path)
    assert rep["cause"] == "gain_mismatch"
    g = rep["estimate"]["gain_ratio"]
    assert g == pytest.approx(case.truth["gain_ratio"], rel=0.05)
    # the same data against a nominal plant with the true gain: nothing left to explain
    rep2 = diagnose_json(capsys, path, "--plant", f"{1.5 * case.truth['gain_ratio']!r}/1,0.5,1.5")
    assert rep2["cause"] == "none"


# --- the machinery against independent computations -----------------------------------------------------------

@pytest.mark.parametrize("tau", [0.0, 0.1, 0.33, 0.5, 0.8])
def test_grid_simulation_matches_exact_event_integration(tau):
    n = 60
    rng = np.random.default_rng(1)
    u = rng.normal(size=n)
    model = NominalPlant(paper_plant(), H, n)
    # independent: the plant integrator, input switched at t_k + tau (events in time order)
    plant = PlantIntegrator(paper_plant())
    events = sorted([(k * H, 1, k) for k in range(n)] + [(k * H + tau, 0 if tau == 0 else 2, k) for k in range(n)])
    y = np.empty(n)
    for t, kind, k in events:
        if kind == 1:
            plant.advance_to(t)
            y[k] = plant.output()
        else:
            plant.apply_at(t, u[k])
    assert np.max(np.abs(model.simulate(u, tau) - y)) < 1e-10


@pytest.mark.parametrize("plant", [paper_plant(), ContinuousPlant((2.0,), (1.0, 3.0, 2.0)),
                                   ContinuousPlant((1.0, 0.5), (1.0, 1.0, 2.0, 1.0)), ContinuousPlant((1.0,), (1.0, 0.0))])
def test_closed_form_numerator_matches_the_matrix_exponential(plant):
    # the step-response numerator against eqs. 14-19 computed with expm (plant.discrete_parameters)
    model = NominalPlant(plant, H, 10)
    for tau in (0.0, 0.05, H - 1e-5, H, 0.5, 1.7):
        d = int(np.floor(tau / H + 1e-12))
        ref = discrete_parameters(plant, H, tau, model.order + d + 1)[model.order:]
        assert np.max(np.abs(model.b(tau) - ref)) < 1e-12 * np.max(np.abs(ref)) + 1e-15, tau


def test_batched_searches_match_one_fit_at_a_time():
    # the grid searches' shortcuts against refitting each trial with fit_linear (numpy lstsq on its own)
    n = 80
    rng = np.random.default_rng(3)
    u = np.repeat(rng.uniform(-2, 2, 10), 8)
    model = NominalPlant(paper_plant(), H, n)
    t = np.arange(n) * H
    y = model.simulate(u, 0.2) + model.free @ [0.3, -0.1] + 0.01 * rng.standard_normal(n)
    free = [model.free[:, 0], model.free[:, 1]]
    mask = (np.arange(n) // 16) != 2
    for m in (None, mask):
        proj = Projector(y, free, m)
        taus = np.array([0.0, 0.1, H, 0.7, 1.9])
        ref = [fit_linear(y, model.simulate(u, tau), free, m).rss for tau in taus]
        assert np.allclose(proj.rss_many(model.simulate_delays(u, taus)), ref, rtol=1e-9, atol=1e-12)
        W = np.column_stack([np.clip(u, -c, c) for c in (0.5, 1.0, 3.0)])
        ref = [fit_linear(y, model.simulate(w), free, m).rss for w in W.T]
        assert np.allclose(proj.rss_many(model.simulate_many(W)), ref, rtol=1e-9, atol=1e-12)
        Ts = np.array([2.0, 10.0, 25.0])
        base = model.simulate(u)
        ref = [fit_linear(y, base, [model.step(t - T)] + free, m).rss for T in Ts]
        got = proj.rss_extra_column(base, model.step(t[:, None] - Ts[None, :]))
        assert np.allclose(got, ref, rtol=1e-9, atol=1e-12)


def test_linear_fit_matches_lstsq_and_pinv():
    rng = np.random.default_rng(5)
    n = 50
    cols = [rng.standard_normal(n), 100.0 * rng.standard_normal(n), np.ones(n)]
    y = rng.standard_normal(n)
    base = 0.1 * rng.standard_normal(n)
    mask = np.arange(n) % 5 != 0
    for with_collinear in (False, True):
        cs = cols + ([2.0 * cols[0] - cols[2]] if with_collinear else [])
        X = np.column_stack(cs)[mask]
        coef, *_ = np.linalg.lstsq(X, (y - base)[mask], rcond=None)
        fit = fit_linear(y, base, cs, mask)
        assert np.allclose(X @ fit.coef, X @ coef, atol=1e-10)  # same projection
        assert np.isclose(fit.rss, np.sum(((y - base)[mask] - X @ coef) ** 2), rtol=1e-10)
        if not with_collinear:
            assert np.allclose(fit.coef, coef, rtol=1e-9)
            assert np.allclose(fit.cov_unscaled, np.linalg.inv(X.T @ X), rtol=1e-8)


@pytest.mark.parametrize("changes", [8, 80])
def test_delay_likelihood_spectrum_matches_full_eigendecomposition(changes):
    # few input changes: thin SVD of the non-zero columns; against eigh of J J^T and a dense log-density, the
    # regressors' weighted cross products too
    from canloop.diagnosis.variance_components import _spectrum

    rng = np.random.default_rng(4)
    n = 80
    J = np.tril(rng.standard_normal((n, n)), -1)
    J[:, rng.permutation(n)[changes:]] = 0.0
    e = rng.standard_normal(n)
    X = rng.standard_normal((n, 3))
    s, c, C, (ee, xe, xx) = _spectrum(J, e, X)
    lam = 0.7
    wts = 1.0 / (1.0 + lam * s)
    Minv = np.linalg.inv(np.eye(n) + lam * J @ J.T)
    assert np.isclose(wts @ c**2 + ee, e @ Minv @ e, rtol=1e-10)
    assert np.isclose(np.sum(np.log(1.0 + lam * s)), np.linalg.slogdet(np.eye(n) + lam * J @ J.T)[1], rtol=1e-10)
    assert np.allclose((C * wts[:, None]).T @ c + xe, X.T @ Minv @ e, rtol=1e-9)
    assert np.allclose((C * wts[:, None]).T @ C + xx, X.T @ Minv @ X, rtol=1e-9)


@pytest.mark.parametrize("changes", [8, 80])
def test_delay_likelihood_fits_the_linear_coefficients_with_the_covariance(changes):
    """The variance-components likelihood with regressors X: at its (sigma, sigma_v) it is the dense Gaussian
    log-density of e - X b, b by generalised least squares with that covariance; and it is never below the
    likelihood of e itself (b = 0, the least-squares residual taken as it is), which it exceeds when X holds
    what the covariance explains."""
    from canloop.diagnosis.variance_components import random_effects_loglik

    rng = np.random.default_rng(5)
    n = 90
    J = np.tril(rng.standard_normal((n, n)), -1) * 0.3
    J[:, rng.permutation(n)[changes:]] = 0.0
    X = rng.standard_normal((n, 2))
    y = X @ [0.5, -1.0] + J @ rng.standard_normal(n) + 0.3 * rng.standard_normal(n)
    b_ols, *_ = np.linalg.lstsq(X, y, rcond=None)
    e = y - X @ b_ols
    ll, sigma, sigma_v, _, _ = random_effects_loglik(e, J, X)
    V = sigma_v**2 * np.eye(n) + sigma**2 * J @ J.T
    Vi = np.linalg.inv(V)
    b = np.linalg.solve(X.T @ Vi @ X, X.T @ Vi @ e)
    r = e - X @ b
    dense = -0.5 * (n * np.log(2 * np.pi) + np.linalg.slogdet(V)[1] + r @ Vi @ r)
    assert np.isclose(ll, dense, rtol=1e-9, atol=1e-9)
    ll0 = random_effects_loglik(e, J)[0]
    assert ll > ll0 + 1e-6


def test_step_response_matches_scipy():
    model = NominalPlant(paper_plant(), H, 10)
    t = np.linspace(0, 20, 201)
    _, ref = signal.step(signal.lti([1.5], [1, 0.5, 1.5]), T=t)
    assert np.max(np.abs(model.step(t) - ref)) < 1e-6


# --- bad input --------------------------------------------------------------------------------------------------

def _good_rows(n=60):
    return [f"{k * H!r},{float(np.sin(k / 5))!r},{float(np.cos(k / 7))!r}" for k in range(n)]


@pytest.mark.parametrize(
    "text,needle",
    [
        ("t,u\n" + "\n".join(f"{k * H},{k}" for k in range(60)), "no column 'y'"),
        ("t,y,u\n" + "\n".join(_good_rows()[:10]) + "\n3.3,abc,1\n" + "\n".join(_good_rows()[11:]), "'abc' is not a number"),
        ("t,y,u\n" + "\n".join(_good_rows()[:10]) + "\n3.3,nan,1\n" + "\n".join(_good_rows()[11:]), "not a finite number"),
        ("t,y,u\n" + "\n".join(_good_rows()[:10] + [_good_rows()[9]] + _good_rows()[11:]), "duplicated"),
        ("t,y,u\n" + "\n".join(_good_rows()[:10] + [_good_rows()[5]] + _good_rows()[11:]), "not increasing"),
        ("t,y,u\n" + "\n".join(_good_rows(12)), "at least 40"),
        ("", "empty file"),
    ],
)
def test_bad_csv_is_one_line_exit_2(tmp_path, capsys, text, needle):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    code, out, err = run_cli(capsys, path)
    assert code == 2
    assert needle in err
    assert len(err.strip().splitlines()) == 1
    assert "Traceback" not in err


def test_bad_csv_names_the_line(tmp_path, capsys):
    rows = _good_rows()
    rows[20] = "6.6,1.0,oops"
    path = tmp_path / "bad.csv"
    path.write_text("t,y,u\n" + "\n".join(rows))
    code, _, err = run_cli(capsys, path)
    assert code == 2 and "line 22" in err and "'u'" in err


def _write_mcap(path, case):
    from canloop.recording.mcapfile import Recorder

    with Recorder(path, {"run": {"seed": 1}}) as rec:
        for k in range(case.t.size):
            rec.sample({"k": k, "t_sample_s": float(case.t[k]), "y": float(case.y[k]),
                        "u": float(case.u[k]), "r": float(case.r[k]) if case.r is not None else None})
            rec.sample({"k": k, "t_sample_s": float(case.t[k]),
                        "t_actuation_s": float(case.t_act[k]) if np.isfinite(case.t_act[k]) else None})


def test_mcap_recording_with_injected_delay(tmp_path, capsys):
    case = draw_case(35, "fractional_delay", "closed")
    path = tmp_path / "run.mcap"
    _write_mcap(path, case)
    rep = diagnose_json(capsys, path)
    assert rep["input"]["kind"] == "mcap" and rep["input"]["t_act_used"]
    assert rep["cause"] == "fractional_delay"
    assert rep["estimate"]["mean_s"] == pytest.approx(case.truth["mean_s"], abs=1e-6)
    # and without t_act the mean comes from y and u alone
    rep2 = diagnose_json(capsys, path, "--ignore-t-act")
    assert rep2["cause"] == "fractional_delay"
    assert abs(rep2["estimate"]["mean_s"] - case.truth["mean_s"]) < tolerance("fractional_delay", "mean_s", case.truth, H)


def test_truncated_mcap_is_diagnosed_from_what_it_holds(tmp_path, capsys):
    """A recorder killed mid-run leaves a file without a footer: the samples it holds are diagnosed, and the
    report says so; cut too short to tell causes apart, it is one line and exit 2."""
    case = draw_case(36, "constant_delay", "open")
    path = tmp_path / "run.mcap"
    _write_mcap(path, case)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.7)])
    rep = diagnose_json(capsys, cut)
    assert rep["input"]["truncated"] is True
    assert 40 <= rep["input"]["samples"] < case.t.size
    assert any("truncated recording" in note for note in rep["notes"])
    assert rep["cause"] == "constant_delay"  # read from the t_act it holds
    tau = (case.t_act - case.t)[: rep["input"]["samples"]]
    assert rep["estimate"]["delay_s"] == pytest.approx(np.mean(tau), abs=1e-9)
    tiny = tmp_path / "tiny.mcap"
    tiny.write_bytes(data[: len(data) // 20])
    code, _, err = run_cli(capsys, tiny)
    assert code == 2 and "truncated" in err and len(err.strip().splitlines()) == 1


def _late_readings(jitter_s: float, gain: float = 1.0, seed: int = 7):
    """A 60 s open-loop record made outside canloop (scipy's integrator, tests/harness.py) as a node process on a
    loaded machine makes one: every tenth sample read jitter_s late and its u applied that much later too (the
    loop acts on a reading once taken), noise std 0.005; returned as a record that names its samples (k h)."""
    from harness import plant_output_at

    from canloop.diagnosis.data import MeasuredRecord

    n, rng = 182, np.random.default_rng(seed)
    u = np.repeat(rng.uniform(-1.0, 1.0, n // 6 + 1), 6)[:n]
    grid = np.arange(n) * H
    late = np.where(np.arange(n) % 10 == 3, jitter_s, 0.0)
    t = grid + late
    y = plant_output_at(t, t, u, num=(1.5 * gain,)) + 0.005 * rng.standard_normal(n)
    return MeasuredRecord("late.mcap", t, y, u, None, None, H, "mcap", grid=grid)


@pytest.mark.parametrize("gain", [1.0, 1.3])
def test_readings_taken_late_are_modelled_at_their_instants(gain):
    """Readings up to a third of a period late (and their updates as late) explain nothing: no cause, or the
    true gain; the nominal model fits the record to within its noise. The same data laid on the slots (what a
    record that does not name its samples is read as) carry a misfit of several times the noise."""
    from canloop.diagnosis.diagnose import diagnose
    from canloop.diagnosis.data import MeasuredRecord
    from canloop.plant import paper_plant

    record = _late_readings(0.11, gain)
    rep, _ = diagnose(record, paper_plant(), control_gain=False)
    if gain == 1.0:
        assert rep["cause"] == "none", rep["causes"]
        assert rep["nominal"]["residual"]["rms"] < 0.0065  # the noise's 0.005, and the model's first-order rest
    else:
        assert rep["cause"] == "gain_mismatch" and abs(rep["estimate"]["gain_ratio"] - gain) < 0.01, rep["causes"]
        lo, hi = rep["interval"]["gain_ratio"]
        assert lo <= gain <= hi
    assert any("jitter" in note for note in rep["notes"])
    slots = MeasuredRecord("slots.csv", record.grid, record.y, record.u, None, None, H, "csv")
    unaware, _ = diagnose(slots, paper_plant(), control_gain=False)
    if gain == 1.0:
        assert unaware["nominal"]["residual"]["rms"] > 2 * 0.0065


def test_a_sample_without_a_control_value_is_read_as_the_last_u_held(tmp_path, capsys):
    """Lost Measurement frames (canloop sim --loss): the controller computed no u for those samples. The record
    reads them as the last u held, never applied, and says how many; the record then says what the plant got,
    so nothing is hidden (cause none), and the ranking's measured loss is exactly their share."""
    from canloop.diagnosis.data import read_measured
    from canloop.cli.app import main
    from canloop.config.experiment import BusFaults, ExperimentConfig
    from canloop.config.setup import LoopSetup

    path = tmp_path / "lossy.mcap"
    assert main(["sim", "--delay", "ref", "--seed", "3", "--loss", "0.15", "--loss-messages", "Measurement",
                 "--record", str(path)]) == 0
    capsys.readouterr()
    lost = LoopSetup(ExperimentConfig(delay="ref", seed=3, bus_faults=BusFaults(
        loss=0.15, messages=("Measurement",), seed=3))).lost_frames["Measurement"]
    ks = np.flatnonzero(lost)
    assert 0 < ks.size and ks[-1] < lost.size - 1
    record = read_measured(path)
    assert record.n == lost.size
    assert np.all(~np.isfinite(record.t_act[ks]))
    assert np.array_equal(record.u[ks], record.u[ks - 1]) or ks[0] == 0
    assert any(f"{ks.size} samples without a control value" in note for note in record.notes)
    rep = diagnose_json(capsys, path)
    assert rep["cause"] == "none", rep["causes"]
    loss = next(r for r in rep["ranking"] if r["cause"] == "packet_loss")
    assert loss["estimate"]["rate"] == pytest.approx(ks.size / lost.size)
