"""The analytic expected cost (canloop.sim.cost) against answers obtained another way: the frozen loop integrated
segment by segment with the plant's own ZOH (not eq. 14's Gamma_2/Gamma_3), one run for a one-point
distribution and 2000 Monte-Carlo runs for rd100 and invgam; scipy's discrete Lyapunov solver for the stationary
variance; a loop that is not mean-square stable seen to grow in simulation."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.linalg import solve_discrete_lyapunov

from canloop.errors import InputError
from canloop.nodes.design import DesignSpec, pole_placement
from canloop.nodes.identification import n_b
from canloop.plant.model import discrete_parameters
from canloop.sim.cost import (DelayDistribution, analytic_cost, closed_loop, delay_distribution,
                              frozen_loop_outputs, rst_from_json)
from canloop.config.experiment import ExperimentConfig, ise_sampled

CFG = ExperimentConfig()


def designed(tau: float, model: int = 2):
    """The paper's controller for the exact model at a constant delay tau (what an identifier converges to)."""
    theta = discrete_parameters(CFG.plant, CFG.h, tau, n_b(model))
    return pole_placement(theta, DesignSpec(h=CFG.h))


def simulated_ise(y: np.ndarray) -> np.ndarray:
    t = np.arange(CFG.n_samples) * CFG.h
    r = CFG.reference.values(t)
    inside = (t >= CFG.ise_window_s[0] - 1e-9) & (t <= CFG.ise_window_s[1] + 1e-9)
    return CFG.h * np.sum((r - np.atleast_2d(y))[:, inside] ** 2, axis=1)


@pytest.mark.parametrize("tau", [0.0, 0.1, 0.165, 0.3])
def test_a_one_point_distribution_gives_the_frozen_loops_simulated_ise(tau):
    rst = designed(0.165)
    doc = analytic_cost(rst, DelayDistribution((tau,), (1.0,)), CFG)
    y = frozen_loop_outputs(rst, CFG, np.full(CFG.n_samples, tau))
    t = np.arange(CFG.n_samples) * CFG.h
    expected = ise_sampled(t, CFG.reference.values(t) - y, CFG.h, CFG.ise_window_s)
    assert doc["mean_square_stable"]
    assert doc["expected_ise"] == pytest.approx(expected, rel=1e-9, abs=1e-9)


@pytest.mark.parametrize("spec", ["rd100", "invgam"])
def test_monte_carlo_over_2000_runs_agrees_within_its_99_percent_interval(spec):
    rst = designed(0.165 if spec == "rd100" else 0.25)
    dist = delay_distribution(spec, CFG.h)
    analytic = analytic_cost(rst, dist, CFG)["expected_ise"]
    rng = np.random.default_rng(20261215)
    taus = rng.choice(np.array(dist.values_s), p=np.array(dist.probabilities), size=(2000, CFG.n_samples))
    ises = simulated_ise(frozen_loop_outputs(rst, CFG, taus))
    half_width = 2.576 * ises.std(ddof=1) / math.sqrt(ises.size)
    assert abs(ises.mean() - analytic) <= half_width, (ises.mean(), analytic, half_width)
    assert half_width < 0.05 * analytic  # the interval is narrow enough to mean something


def test_the_grid_keeps_the_sequences_statistics():
    dist = delay_distribution("rd100", CFG.h)
    assert dist.mean_s == pytest.approx(0.165, abs=0.002) and dist.std_s == pytest.approx(0.33 / math.sqrt(12), abs=2e-3)
    assert delay_distribution("const:0.1", CFG.h) == DelayDistribution((0.1,), (1.0,))


def test_stationary_variance_against_scipys_lyapunov_solver_for_a_constant_delay():
    rst = designed(0.1)
    dist = DelayDistribution((0.1,), (1.0,))
    q, v = 0.02, 1e-4
    doc = analytic_cost(rst, dist, CFG, process_noise=q, measurement_noise=v)
    loop = closed_loop(CFG.plant, CFG.h, rst, dist)
    W = v * np.outer(loop.g[0], loop.g[0])
    W[:loop.nx, :loop.nx] += q * loop.process_cov
    P = solve_discrete_lyapunov(loop.A[0], W)
    assert doc["stationary_output_variance"] == pytest.approx(float(loop.c @ P @ loop.c), rel=1e-9)
    twice = analytic_cost(rst, dist, CFG, process_noise=2 * q, measurement_noise=2 * v)
    assert twice["stationary_output_variance"] == pytest.approx(2 * doc["stationary_output_variance"], rel=1e-9)


def test_a_loop_that_is_not_mean_square_stable_is_reported_and_does_grow():
    rst = rst_from_json({"R": [1, -1], "S": [1.0], "T": [1.0]}, "test")  # an integral controller, far too hot
    doc = analytic_cost(rst, DelayDistribution((0.1,), (1.0,)), CFG)
    assert doc["mean_square_stable"] is False and doc["spectral_radius"] > 1 and doc["expected_ise"] is None
    y = frozen_loop_outputs(rst, CFG, np.full(CFG.n_samples, 0.1))
    assert abs(y[-1]) > 1e3


def test_command_line_from_a_recording_and_from_a_file(tmp_path, capsys):
    from canloop.cli.app import main
    from canloop.recording.mcapfile import record_trace
    from canloop.sim.loop import simulate

    trace = simulate(CFG)
    path = record_trace(trace, tmp_path / "run.mcap")
    assert main(["cost", "--delay", "rd100", "--controller", str(path), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    final = pole_placement(trace.theta[-1], DesignSpec(h=CFG.h))
    assert doc["R"] == pytest.approx(list(final.R)) and doc["S"] == pytest.approx(list(final.S))
    assert doc["mean_square_stable"] is True and doc["expected_ise"] > 0
    controller = tmp_path / "c.json"
    controller.write_text(json.dumps({"R": list(final.R), "S": list(final.S), "T": list(final.T)}))
    assert main(["cost", "--delay", "rd100", "--controller", str(controller), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["expected_ise"] == pytest.approx(doc["expected_ise"], rel=1e-12)


@pytest.mark.parametrize("delay, controller, words", [
    ("const:0.4", '{"R": [1, -1], "S": [1], "T": [1]}', "outside [0, h"),
    ("rd100", '{"R": [2, -1], "S": [1], "T": [1]}', "monic"),
    ("rd100", '{"R": [1, -1], "S": [], "T": [1]}', "S must be"),
    ("rd100", '[1, 2, 3]', "a JSON object with lists R, S and T"),
    ("rd100", "not json", "neither an MCAP recording nor JSON"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, delay, controller, words):
    from canloop.cli.app import main

    path = tmp_path / "c.json"
    path.write_text(controller)
    assert main(["cost", "--delay", delay, "--controller", str(path)]) == 2
    err = capsys.readouterr().err
    assert words in err and len(err.strip().splitlines()) == 1


def test_a_distribution_must_be_one():
    with pytest.raises(InputError):
        DelayDistribution((0.1, 0.2), (0.5, 0.6))
