"""canloop diagnose with a nominal plant of any order: repeated poles, an integrator, first and third order, a
zero, a zero in the right half-plane.

The records are made outside canloop (scipy's DOP853 integration of the plant, tests/harness.py), open loop: a
seeded staircase u, white noise of std 0.005. Known answers: scipy's step and impulse responses, and the
matrix-exponential discretisation (:func:`canloop.plant.discrete_parameters`) for the numerator at a delay.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import signal

from canloop.diagnosis.nominal import NominalPlant
from canloop.cli.app import main
from canloop.plant import ContinuousPlant, discrete_parameters

H = 0.33
NOISE_STD = 0.005
# (the --plant spec, num, den): the plants of issue 21's examples, the repeated poles of its bug report
PLANTS = {
    "third_order_lag": ("1/1,3,3,1", (1.0,), (1.0, 3.0, 3.0, 1.0)),
    "double_pole": ("1/1,2,1", (1.0,), (1.0, 2.0, 1.0)),
    "dc_motor": ("1/1,1,0", (1.0,), (1.0, 1.0, 0.0)),
    "first_order_lag": ("2/1,1", (2.0,), (1.0, 1.0)),
    "with_a_zero": ("1,1.5/1,0.5,1.5", (1.0, 1.5), (1.0, 0.5, 1.5)),
    "non_minimum_phase": ("-1,1.5/1,1,1.5", (-1.0, 1.5), (1.0, 1.0, 1.5)),
}


def _scipy_record(path, num, den, delay_s=0.0, seed=5, n=182, with_t_act=False):
    """An open-loop record of num/den made by scipy: u(k) applied from t_k + delay_s, y read at t_k plus noise."""
    from harness import plant_output_at, staircase

    u = staircase(np.random.default_rng(seed), n)
    t = np.arange(n) * H
    y = plant_output_at(t, t + delay_s, u, num=num, den=den)
    y = y + NOISE_STD * np.random.default_rng(seed + 1).standard_normal(n)
    columns = [t, y, u] + ([t + delay_s] if with_t_act else [])
    header = "t,y,u" + (",t_act" if with_t_act else "")
    path.write_text(header + "\n" + "".join(",".join(repr(float(v)) for v in row) + "\n" for row in zip(*columns)))
    return path


def _diagnose(capsys, path, spec, *extra) -> dict:
    code = main(["diagnose", str(path), f"--plant={spec}", "--json", *extra])
    out, err = capsys.readouterr()
    assert code == 0, err
    return json.loads(out)


@pytest.mark.parametrize("name", PLANTS)
def test_the_nominal_plant_responses_match_scipy_and_the_matrix_exponential(name):
    """Step and impulse responses at instants on and off the grid, in a 1-D and a 2-D array (the load-step
    search's and the measured events' shape), and the numerator b(tau) of eqs. 14-19."""
    _, num, den = PLANTS[name]
    plant = ContinuousPlant(num, den)
    model = NominalPlant(plant, H, 12)
    t = np.linspace(0.0, 12.0, 97)
    _, step = signal.step(signal.lti(num, den), T=t)
    _, impulse = signal.impulse(signal.lti(num, den), T=t)
    scale = max(float(np.max(np.abs(step))), 1.0)
    assert np.max(np.abs(model.step(t) - step)) < 1e-6 * scale
    assert np.max(np.abs(model.impulse(t) - impulse)) < 1e-6 * scale
    grid = t.reshape(-1, 1) - np.array([0.0, 0.4, 3.05])[None, :]
    expected = np.column_stack([np.where(col > 0, np.interp(col, t, step), 0.0) for col in grid.T])
    on_grid = grid[:, 0] > 0
    assert model.step(grid).shape == grid.shape
    assert np.max(np.abs(model.step(grid)[:, 0] - expected[:, 0])[on_grid]) < 1e-6 * scale
    for tau in (0.0, 0.05, H, 0.5, 1.7):
        d = int(np.floor(tau / H + 1e-12))
        ref = discrete_parameters(plant, H, tau, model.order + d + 1)[model.order:]
        assert np.max(np.abs(model.b(tau) - ref)) < 1e-10 * np.max(np.abs(ref)) + 1e-14, tau


@pytest.mark.parametrize("name", PLANTS)
def test_a_record_with_no_hidden_effect_has_no_cause(tmp_path, capsys, name):
    """The record's own plant as the nominal one: nothing to explain, and the nominal model fits to the noise."""
    spec, num, den = PLANTS[name]
    rep = _diagnose(capsys, _scipy_record(tmp_path / f"{name}.csv", num, den), spec, "--no-control-gain")
    assert rep["cause"] == "none", rep["causes"]
    assert rep["causes"] == []
    assert rep["nominal"]["residual"]["rms"] < 1.2 * NOISE_STD
    assert rep["input"]["plant"] == {"num": list(num), "den": list(den)}


def test_a_constant_delay_on_a_third_order_plant_is_named_blind(tmp_path, capsys):
    """1/(s + 1)^3 with its input applied 0.5 s late (one and a half periods): named from y and u alone, the delay
    within 5 ms. The control gain is asked for: whether or not the loop's simulation runs with a third-order
    plant, the diagnosis completes."""
    spec, num, den = PLANTS["third_order_lag"]
    rep = _diagnose(capsys, _scipy_record(tmp_path / "delayed.csv", num, den, delay_s=0.5), spec)
    assert rep["cause"] == "constant_delay", rep["ranking"][:3]
    assert abs(rep["estimate"]["delay_s"] - 0.5) < 0.005, rep["estimate"]
    lo, hi = rep["interval"]["delay_s"]
    assert lo <= 0.5 <= hi


def test_a_measured_delay_on_a_plant_with_repeated_poles_is_read_from_t_act(tmp_path, capsys):
    """With t_act the delay explanation switches the input at the measured instants (the step response on the
    outputs x events matrix): the delay is the measured one to rounding."""
    spec, num, den = PLANTS["double_pole"]
    rep = _diagnose(capsys, _scipy_record(tmp_path / "measured.csv", num, den, delay_s=0.2, with_t_act=True), spec,
                    "--no-control-gain")
    assert rep["input"]["t_act_used"] is True
    assert rep["cause"] == "constant_delay", rep["causes"]
    assert rep["estimate"]["delay_s"] == pytest.approx(0.2, abs=1e-12)
    assert rep["extended"]["fit_pct"] > rep["nominal"]["fit_pct"] + 5


def test_readings_taken_late_on_a_plant_with_repeated_poles_are_modelled_at_their_instants():
    """A node process's late readings (every tenth sample read 0.11 s late, its update as late) on 1/(s + 1)^2:
    modelled at their instants (the rate's response by the matrix exponential), nothing is left to explain."""
    from harness import plant_output_at, staircase

    from canloop.diagnosis.diagnose import diagnose
    from canloop.diagnosis.data import MeasuredRecord

    _, num, den = PLANTS["double_pole"]
    n = 182
    u = staircase(np.random.default_rng(7), n)
    grid = np.arange(n) * H
    t = grid + np.where(np.arange(n) % 10 == 3, 0.11, 0.0)
    y = plant_output_at(t, t, u, num=num, den=den) + NOISE_STD * np.random.default_rng(8).standard_normal(n)
    record = MeasuredRecord("late.mcap", t, y, u, None, None, H, "mcap", grid=grid)
    rep, _ = diagnose(record, ContinuousPlant(num, den), control_gain=False)
    assert any("jitter up to 110 ms" in note and "C B != 0" not in note for note in rep["notes"]), rep["notes"]
    assert rep["cause"] == "none", rep["causes"]
    assert rep["nominal"]["residual"]["rms"] < 1.3 * NOISE_STD


def test_the_delay_distribution_decides_only_where_it_can():
    """The per-sample delay distribution's verdict (issue 27): a varying delay with the Beta 1 above the two-point
    distribution; lost updates when the Beta's second parameter does not pay BIC's log(samples) / 2 by that
    margin; in between, no verdict (the fits' BIC order the two)."""
    from canloop.diagnosis.selection import MIXING_MARGIN, mixing_supports

    def verdict(samples, advantage):
        return {"samples": samples, "loglik_two_point": -40.0, "loglik_beta": -40.0 + advantage}

    assert mixing_supports(verdict(8, MIXING_MARGIN)) == "fractional_delay"
    assert mixing_supports(verdict(400, 0.99 * MIXING_MARGIN)) == "packet_loss"  # log(400) / 2 = 3.0
    assert mixing_supports(verdict(8, 0.0)) == "packet_loss"  # log(8) / 2 = 1.04: just past the margin
    assert mixing_supports(verdict(5, 0.0)) is None  # log(5) / 2 = 0.80: five changes cannot tell
    assert mixing_supports(verdict(20, 0.6)) is None  # 0.6 - 1.50 = -0.90


def test_a_varying_delay_on_a_slow_plant_is_not_named_lost_updates_for_want_of_evidence(tmp_path, capsys):
    """A varying delay on the third-order lag, closed loop, 60 s, blind (the benchmark's development record
    81002): the third-order plant shows only 5 changes within the samples the delay evidence reads, equally likely
    under "0 or a full period" and a continuous distribution. The fits decide: the varying delay's BIC is 86
    lower than the lost updates'. It was named lost updates at a rate of 0.28 before."""
    from pathlib import Path

    from canloop.config.loop import read_loop
    from canloop.diagnosis.cases import draw_case

    loop_file = Path(__file__).resolve().parent.parent / "loops" / "third_order_lag.toml"
    case = draw_case(81002, plant_loop=read_loop(loop_file))
    assert case.causes == ("fractional_delay",) and case.loop == "closed"
    path = tmp_path / "slow.csv"
    case.write_csv(path)
    code = main(["diagnose", str(path), "--loop", str(loop_file), "--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    rep = json.loads(out)
    assert [c["cause"] for c in rep["causes"]] == ["fractional_delay"], rep["causes"]
    assert "supports" not in rep["delay_distribution"] and rep["delay_distribution"]["samples"] < 55
    est = rep["causes"][0]["estimate"]
    lo, hi = rep["causes"][0]["interval"]["mean_s"]
    assert lo <= case.truths["fractional_delay"]["mean_s"] <= hi, (est, lo, hi)


@pytest.mark.parametrize("name, excluded", [("dc_motor", True), ("third_order_lag", False), ("first_order_lag", False)])
def test_a_sensor_bias_on_a_plant_with_an_integrator_is_said_not_identifiable(tmp_path, capsys, name, excluded):
    """1/(s (s + 1)) read with a bias of 0.3 (made by scipy): a constant offset of y is where the integrator
    started, which every model fits as the initial state, so no fit can see the bias. The report says so under
    ``excluded`` and names no cause (before, sensor_bias was searched, ranked at delta BIC -5 and the report was
    silent). Plants without a pole at s = 0 keep sensor_bias as a candidate, and name the same bias."""
    spec, num, den = PLANTS[name]
    path = _scipy_record(tmp_path / f"{name}.csv", num, den)
    lines = path.read_text().splitlines()
    rows = [[float(v) for v in line.split(",")] for line in lines[1:]]
    path.write_text(lines[0] + "\n" + "".join(f"{t!r},{y + 0.3!r},{u!r}\n" for t, y, u in rows))
    rep = _diagnose(capsys, path, spec, "--no-control-gain")
    if excluded:
        assert "not identifiable" in rep["excluded"]["sensor_bias"]
        assert rep["cause"] == "none" and all(r["cause"] != "sensor_bias" for r in rep["ranking"])
    else:
        assert "sensor_bias" not in rep["excluded"]
        assert rep["cause"] == "sensor_bias" and abs(rep["estimate"]["bias"] - 0.3) < 0.01, rep["estimate"]
