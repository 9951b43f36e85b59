"""Your own loop (issue 21): the loop file, its errors, every command's --loop, and the paper's loop unchanged.

The pinned digest: the paper's 30-seed table (both models, the six delays, seeds 0-29, ``ref`` once) hashed over
what crossed the bus, y as the Measurement frame carries it and u as the Control frame carries it (the DBC's
quantisation), so the pin holds the loop's behaviour to the frame's resolution, not to the last bit of a float
that another numpy or scipy may round differently. It was computed on the code before the loop became general
(commit 68fdc83) and again after: the same.
"""

from __future__ import annotations

import hashlib
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from canloop import paper
from canloop.config.experiment import ExperimentConfig
from canloop.config.loop import Loop, paper_loop, parse_loop, read_loop
from canloop.errors import InputError
from canloop.plant.model import ContinuousPlant, discrete_parameters

ROOT = Path(__file__).resolve().parents[1]
LOOPS = sorted((ROOT / "loops").glob("*.toml"))

#: SHA-256 of the paper's table's y and u (module docstring)
TABLE_DIGEST = "c0edd3c016df94d1ede0f77a4ec669505a1cccd5f7476fb4581ccf197bac102e"


def table_digest() -> str:
    from canloop.busconf.codec import quantiser
    from canloop.sim.loop import simulate

    quantise_u = np.vectorize(quantiser("Control", "u"))
    digest = hashlib.sha256()
    for delay in paper.DELAY_NAMES:
        for model in (1, 2):
            for seed in range(1 if delay == "ref" else 30):
                trace = simulate(ExperimentConfig(model=model, delay=delay, seed=seed))
                digest.update(np.ascontiguousarray(trace.y, float).tobytes())
                digest.update(np.ascontiguousarray(quantise_u(trace.u), float).tobytes())
    return digest.hexdigest()


def test_the_papers_table_is_unchanged_to_the_frame():
    assert table_digest() == TABLE_DIGEST


def test_the_shipped_paper_file_is_the_default_loop():
    loop = read_loop(ROOT / "loops" / "paper.toml")
    assert loop.fields() == paper_loop().fields()
    assert loop.experiment(model=1) == ExperimentConfig(model=1)


def test_the_smallest_file_takes_the_papers_choices():
    loop = parse_loop({"h_s": 0.2, "plant": {"num": [2.0], "den": [1.0, 1.0]}}, "small.toml")
    default = paper_loop()
    assert loop.h == 0.2 and loop.plant == ContinuousPlant((2.0,), (1.0, 1.0)) and loop.order == 1
    for name in ("design", "extra_pole", "rls", "reference", "ise_window_s", "ise_definition", "duration_s"):
        assert getattr(loop, name) == getattr(default, name), name


@pytest.mark.parametrize("path", LOOPS, ids=[p.stem for p in LOOPS])
def test_every_shipped_loop_reads_and_names_itself(path):
    loop = read_loop(path)
    assert loop.name == path.stem
    assert loop.description or path.read_text().startswith("#")  # says what it is


@pytest.mark.parametrize("doc, says", [
    ({"h_s": 0.3, "plant": {"num": [1], "den": [1, 1]}, "gain": 2}, "unknown key 'gain'"),
    ({"h_s": 0.3, "plant": {"num": [1], "den": [1, 1], "zeros": []}}, "[plant]: unknown key 'zeros'"),
    ({"plant": {"num": [1], "den": [1, 1]}}, "h_s is missing"),
    ({"h_s": 0.3}, "[plant] with num and den is missing"),
    ({"h_s": -1, "plant": {"num": [1], "den": [1, 1]}}, "h_s = -1: must be > 0"),
    ({"h_s": 0.3, "plant": {"num": [1, 1], "den": [1, 1]}}, "strictly proper"),
    ({"h_s": 0.3, "plant": {"num": ["x"], "den": [1, 1]}}, "[plant] num[0] = 'x'"),
    ({"h_s": 0.3, "plant": {"num": [1], "den": [1, 1]}, "design": {"am_poles": [-1, -2], "ao_poles": [-3]}},
     "at most 2 poles"),
    ({"h_s": 0.3, "plant": {"num": [1], "den": [1, 1, 1]}, "design": {"am_poles": ["-1+1j"]}},
     "needs its conjugate"),
    ({"h_s": 0.3, "plant": {"num": [1], "den": [1, 1, 1]}, "design": {"am_poles": [0.5, -1]}}, "must be stable"),
    ({"h_s": 0.3, "plant": {"num": [1], "den": [1, 1, 1]}, "identification": {"theta0": [1, 2, 3]}},
     "theta0 has 3 values; a plant of order 2 needs 4"),
    # (s + 1) / ((s + 1)(s + 2)): A and B share the factor of the cancelled pole; the Sylvester matrix is singular
    ({"h_s": 0.3, "plant": {"num": [1, 1], "den": [1, 3, 2]}}, "admits no pole placement"),
    ({"h_s": 0.3, "plant": {"num": [1, 0], "den": [1, 3, 2]}}, "admits no pole placement"),  # B(1) = 0
])
def test_a_bad_loop_file_is_one_error_naming_the_file_and_key(doc, says):
    with pytest.raises(InputError) as err:
        parse_loop(doc, "my.toml")
    assert str(err.value).startswith("my.toml") and says in str(err.value), str(err.value)


def test_explicit_poles_place_the_closed_loop_where_the_file_says():
    loop = parse_loop({"h_s": 0.25, "plant": {"num": [1.0], "den": [1.0, 1.0, 0.0]},
                       "design": {"am_poles": [[-1.0, 1.0], "-1-1j"], "ao_poles": [-4.0, -5.0]}}, "motor.toml")
    spec = loop.design.spec(loop.h, loop.extra_pole)
    roots = np.sort_complex(np.roots(spec.closed_loop(2, 2)))
    expected = np.sort_complex(np.exp(np.array([-1 + 1j, -1 - 1j, -4, -5]) * 0.25))
    assert np.allclose(roots, expected, atol=1e-12)


def _canloop(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "canloop", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=300)


def test_sim_prints_theta_in_the_papers_convention_for_any_order():
    """[a_1..a_n, b_1..b_nb], A = 1 - a_1 q^-1 - ...: for 2 / (s + 1) under the reference delay, a_1 is near the
    exact e^(-h) (positive, as A = 1 - a_1 q^-1 writes it), and model 2 holds one b more than model 1."""
    path = ROOT / "loops" / "first_order_lag.toml"
    docs = {}
    for model in (1, 2):
        out = _canloop("sim", "--loop", path, "--model", model, "--delay", "ref", "--json")
        assert out.returncode == 0, out.stderr
        docs[model] = json.loads(out.stdout)
    assert len(docs[1]["theta"]) == 2 and len(docs[2]["theta"]) == 3
    exact_a1 = discrete_parameters(ContinuousPlant((2.0,), (1.0, 1.0)), 0.33, 0.0, 1)[0]
    assert exact_a1 == pytest.approx(math.exp(-0.33))
    assert docs[1]["theta"][0] == pytest.approx(exact_a1, abs=0.05)
    assert not docs[1]["diverged"] and math.isfinite(docs[1]["ise"])


def test_a_third_order_loop_runs_in_sim_and_its_recording_carries_the_loop(tmp_path):
    path = ROOT / "loops" / "third_order_lag.toml"
    rec = tmp_path / "r.mcap"
    out = _canloop("sim", "--loop", path, "--delay", "rd75", "--duration", "20", "--record", rec, "--json")
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    assert len(doc["theta"]) == 7  # 3 + 4: model 2 of a third-order plant
    from canloop.recording.mcapfile import read_recording

    cfg = ExperimentConfig.from_json(read_recording(rec).metadata["config"])
    assert cfg.plant == read_loop(path).plant and cfg.duration_s == 20.0
    # another loop than the recording's: one line, exit 2
    other = _canloop("replay", rec, "--loop", ROOT / "loops" / "paper.toml")
    assert other.returncode == 2 and other.stderr.count("\n") == 1 and "plant" in other.stderr, other.stderr
    assert "Traceback" not in other.stderr


def test_cost_designs_from_a_recording_of_any_order(tmp_path):
    rec = tmp_path / "r.mcap"
    path = ROOT / "loops" / "dc_motor.toml"
    assert _canloop("sim", "--loop", path, "--delay", "rd75", "--record", rec).returncode == 0
    out = _canloop("cost", "--controller", rec, "--delay", "rd75", "--json")
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    assert doc["mean_square_stable"] and doc["expected_ise"] > 0


@pytest.mark.parametrize("args, says", [
    (["sim", "--loop", "no-such.toml"], "no such file"),
    (["table", "--loop", "no-such.toml", "--seeds", "1"], "no such file"),
    (["run", "--loop", "no-such.toml", "--duration", "1"], "no such file"),
    (["faults", "--loop", "no-such.toml"], "no such file"),
])
def test_every_command_refuses_a_missing_loop_file_in_one_line(args, says, tmp_path):
    out = _canloop(*args, cwd=tmp_path)
    assert out.returncode == 2, (out.stdout, out.stderr)
    assert out.stderr.count("\n") == 1 and says in out.stderr and "Traceback" not in out.stderr
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_a_bad_loop_file_fails_the_command_before_anything_is_written(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('h_s = 0.3\n[plant]\nnum = [1, 2, 3]\nden = [1, 1]\n')
    out = _canloop("sim", "--loop", bad, "--record", tmp_path / "out.mcap", "--plots", tmp_path / "figs")
    assert out.returncode == 2 and "bad.toml" in out.stderr and "strictly proper" in out.stderr, out.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]


def test_a_loop_axis_sweeps_loops_of_different_orders(tmp_path):
    spec = tmp_path / "s.toml"
    spec.write_text('[sweep]\nseeds = 1\nref = false\n[axes]\nmodel = [1, 2]\n'
                    f'loop = ["{ROOT / "loops" / "paper.toml"}", "{ROOT / "loops" / "third_order_lag.toml"}"]\n'
                    '[delays]\nspecs = ["rd100"]\n')
    from canloop.sim.sweep import load_spec

    experiments = load_spec(spec).experiments()
    assert [(e.labels["loop"], e.config.model, e.config.plant.order) for e in experiments] == [
        ("paper", 1, 2), ("third_order_lag", 1, 3), ("paper", 2, 2), ("third_order_lag", 2, 3)]  # the file's order
    assert experiments[0].config == ExperimentConfig(model=1, delay="rd100", seed=0)


def test_a_loop_is_what_the_experiment_runs():
    cfg = ExperimentConfig(model=1, delay="gam", h=0.2, plant=ContinuousPlant((1.0,), (1.0, 2.0, 1.0)))
    loop = Loop.of(cfg, "mine")
    assert loop.experiment(model=1, delay="gam") == cfg
    assert loop.differences(ExperimentConfig()) == ["plant", "h"]


@pytest.mark.parametrize("name", ["first_order_lag", "third_order_lag"])
@pytest.mark.parametrize("compensator", ["buffered", "measured"])
def test_the_compensators_run_a_loop_of_any_order(name, compensator):
    """The buffered compensator's model is the nominal plant at tau = d; the measured one's is the delay-dependent
    model of eq. 14 for n states (2n + n P parameters)."""
    from canloop.sim.loop import simulate

    loop = read_loop(ROOT / "loops" / f"{name}.toml")
    trace = simulate(loop.experiment(model=2, delay="rd75", compensator=compensator))
    summary = trace.summary()
    n = loop.order
    assert not summary["diverged"] and math.isfinite(summary["ise"])
    from canloop.plant.delay_dependence import BASIS_DEGREE

    assert len(summary["theta"]) == (2 * n + 1 if compensator == "buffered" else 2 * n + n * BASIS_DEGREE)
    assert len(summary["design_theta"]) == 2 * n + 1


@pytest.mark.parametrize("path", LOOPS, ids=[p.stem for p in LOOPS])
def test_diagnose_reads_the_loop_of_a_recording_of_every_shipped_loop(path, tmp_path):
    """Every loop the file format accepts works in diagnose (repeated and integrating poles included): the
    recording's own plant is the nominal model, so a run without an injected effect names no cause."""
    rec = tmp_path / "r.mcap"
    made = _canloop("sim", "--loop", path, "--delay", "ref", "--duration", "30", "--record", rec)
    assert made.returncode == 0, made.stderr
    out = _canloop("diagnose", rec, "--json", "--no-control-gain")
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    loop = read_loop(path)
    assert doc["input"]["plant"] == {"num": list(loop.plant.num), "den": list(loop.plant.den)}
    assert doc["cause"] == "none", doc["cause"]
    same = _canloop("diagnose", rec, "--loop", path, "--json", "--no-control-gain")
    assert same.returncode == 0 and json.loads(same.stdout)["cause"] == "none"
    if path.stem != "paper":
        other = _canloop("diagnose", rec, "--loop", ROOT / "loops" / "paper.toml")
        assert other.returncode == 2 and "another loop" in other.stderr and other.stderr.count("\n") == 1
