"""An ISE is printed as the paper's figure only when it is one (issue 9): a window not fully covered is labelled
partial (or absent) everywhere it is printed, and a loop whose output left every sane bound is reported as
diverged, not as a 78-digit ISE."""

from __future__ import annotations

import contextlib
import io
import json
from types import SimpleNamespace

import pytest
from harness import canloop

from canloop.cli.app import main

from canloop.recording.mcapfile import record_trace
from canloop.config.experiment import ExperimentConfig, ise_coverage
from canloop.sim.loop import simulate


def canloop(*argv: str) -> SimpleNamespace:
    """The command in this process (its imports paid once); stdout, stderr and the exit code."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(argv))
    return SimpleNamespace(returncode=code, stdout=out.getvalue(), stderr=err.getvalue())


def test_coverage_counts_the_window_samples_by_hand():
    # window 13-38 s at h = 0.33: k = 40 (13.2 s) .. 115 (37.95 s), 76 samples
    full = ise_coverage(range(122), 0.33, (13.0, 38.0))
    assert full == {"complete": True, "samples": 76, "samples_expected": 76, "covered_s": [40 * 0.33, 115 * 0.33]}
    part = ise_coverage(range(61), 0.33, (13.0, 38.0))  # a 20 s run: k = 40..60
    assert part["complete"] is False and part["samples"] == 21 and part["covered_s"] == [40 * 0.33, 60 * 0.33]
    hole = ise_coverage([k for k in range(122) if k != 77], 0.33, (13.0, 38.0))
    assert hole["complete"] is False and hole["samples"] == 75
    assert ise_coverage(range(10), 0.33, (13.0, 38.0))["covered_s"] is None


@pytest.mark.parametrize("duration, words", [("5", "NONE of the window"), ("20", "PARTIAL: 21 of the window's 76")])
def test_sim_labels_a_run_shorter_than_the_window(duration, words):
    done = canloop("sim", "--duration", duration)
    assert done.returncode == 0, done.stderr
    assert words in done.stdout
    doc = json.loads(canloop("sim", "--duration", duration, "--json").stdout)
    assert doc["ise_complete"] is False


def test_sim_of_a_full_run_is_complete_and_unlabelled():
    done = canloop("sim")
    assert "PARTIAL" not in done.stdout and "NONE" not in done.stdout and "7.6169" in done.stdout
    assert json.loads(canloop("sim", "--json").stdout)["ise_complete"] is True


def test_continuous_ise_of_a_short_run_is_the_covered_part_not_a_traceback():
    done = canloop("sim", "--duration", "20", "--ise", "continuous")
    assert done.returncode == 0 and "Traceback" not in done.stderr and "PARTIAL" in done.stdout


def test_a_diverged_loop_is_reported_as_diverged():
    done = canloop("sim", "--delay", "const:2")
    assert done.returncode == 0
    assert "DIVERGED" in done.stdout and "e+" in done.stdout  # max |y| in scientific notation, no 78 digits
    assert not any(len(word) > 30 for word in done.stdout.split())
    assert json.loads(canloop("sim", "--delay", "const:2", "--json").stdout)["diverged"] is True
    assert simulate(ExperimentConfig()).summary()["diverged"] is False


def test_replay_of_a_recording_that_stops_early_says_partial(tmp_path):
    path = record_trace(simulate(ExperimentConfig(duration_s=25.0)), tmp_path / "short.mcap")
    doc = json.loads(canloop("replay", str(path), "--json").stdout)
    assert doc["ise_complete"] is False and doc["ise_coverage"]["samples"] == 36  # k = 40..75
    text = canloop("replay", str(path)).stdout
    assert "PARTIAL: 36 of the window's 76 samples" in text
    full = json.loads(canloop("replay", str(record_trace(simulate(ExperimentConfig()), tmp_path / "full.mcap")),
                              "--json").stdout)
    assert full["ise_complete"] is True
