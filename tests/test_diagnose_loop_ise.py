"""Issue 27: every cause judged by what it does to the loop (the record's experiment with and without it).

Known answers: the ISE changes are recomputed here by running :func:`canloop.sim.loop.simulate` directly on the
experiment with the effect written into :class:`canloop.plant.effects.PlantEffects` by hand, not through the
diagnosis's mapping; the rule's bound by hand.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from canloop.cli.app import main
from canloop.config.experiment import ExperimentConfig
from canloop.diagnosis.control_gain import LoopExperiment, rule_value
from canloop.plant.effects import PlantEffects
from canloop.sim.loop import simulate


def _diagnose(capsys, path, *flags):
    capsys.readouterr()
    assert main(["diagnose", str(path), "--json", *flags]) == 0
    return json.loads(capsys.readouterr().out)


def test_the_lost_frames_of_issue_27_are_named_for_what_they_cost_the_loop(tmp_path, capsys):
    """`--delay ref --seed 11 --loss 0.1`: the loss was `minor` (held-out fit gain 0.4 points < 1) though it
    costs the loop ISE; now it is the cause, its ISE change shown both ways with a range from its interval."""
    rec = tmp_path / "loss.mcap"
    assert main(["sim", "--delay", "ref", "--seed", "11", "--loss", "0.1", "--record", str(rec)]) == 0
    rep = _diagnose(capsys, rec)
    assert rep["cause"] == "packet_loss"
    loss = rep["causes"][0]
    li = loss["loop_ise"]
    assert li["available"] and loss["ise_rule_pct"] >= rep["selection"]["significance"]["ise_change_min_pct"]
    lo, hi = li["adding"]["interval_pct"]
    assert lo <= li["adding"]["change_pct"] <= hi
    # the adding direction recomputed by hand: the recording's experiment (model 2, ref, seed 11), nominal, and
    # with the estimated rate of lost updates, on the same 5 seeds
    rate = loss["estimate"]["rate"]
    n = li["adding"]["seeds"]
    base = [simulate(ExperimentConfig(model=2, delay="ref", seed=11 + j, effects=PlantEffects(seed=j))).ise
            for j in range(n)]
    lossy = [simulate(ExperimentConfig(model=2, delay="ref", seed=11 + j,
                                       effects=PlantEffects(packet_loss_rate=rate, seed=j))).ise for j in range(n)]
    assert li["adding"]["ise_without"] == pytest.approx(np.mean(base), rel=1e-12)
    assert li["adding"]["change_pct"] == pytest.approx(100 * (np.mean(lossy) - np.mean(base)) / np.mean(base),
                                                       rel=1e-9)
    # the text report says it too, for every cause
    assert main(["diagnose", str(rec)]) == 0
    text = capsys.readouterr().out
    assert "Cause: packet_loss" in text and "What each cause does to the loop" in text
    for m in rep["minor"]:
        assert m["loop_ise"]["available"] and m["cause"] in text.split("What each cause")[1]


def test_a_gain_mismatch_changes_the_ise_as_the_simulation_says():
    """LoopExperiment.change against two direct simulations of the paper's experiment (deterministic: 1 seed)."""
    exp = LoopExperiment(ExperimentConfig(model=2, delay="ref", seed=3))
    got = exp.change("gain_mismatch", {"gain_ratio": 1.3}, {})
    without = simulate(ExperimentConfig(model=2, delay="ref", seed=3)).ise
    with_ = simulate(ExperimentConfig(model=2, delay="ref", seed=3, effects=PlantEffects(gain_ratio=1.3))).ise
    assert got["seeds"] == 1
    assert got["change_pct"] == pytest.approx(100 * (with_ - without) / without, rel=1e-12)
    # beside a constant delay of 0.1 s: the experiment with both against the delay alone
    got = exp.change("gain_mismatch", {"gain_ratio": 1.3}, {"constant_delay": {"delay_s": 0.1}})
    d = simulate(ExperimentConfig(model=2, delay="const:0.1", seed=3)).ise
    dg = simulate(ExperimentConfig(model=2, delay="const:0.1", seed=3, effects=PlantEffects(gain_ratio=1.3))).ise
    assert got["change_pct"] == pytest.approx(100 * (dg - d) / d, rel=1e-12)


def test_the_rule_reads_the_bound_of_the_range_nearest_no_change():
    rep = {"adding": {"interval_pct": [0.0, 3.1]}, "removing": {"interval_pct": [-0.2, 3.2]}}
    assert rule_value(rep) == 0.0  # both ranges hold no change: the record does not establish that it matters
    rep = {"adding": {"interval_pct": [2.5, 9.0]}, "removing": {"interval_pct": [1.5, 4.0]}}
    assert rule_value(rep) == 2.5  # both establish a rise: the larger of the bounds nearest no change
    rep = {"adding": {"interval_pct": [-9.0, -0.4]}, "removing": {"interval_pct": [-4.0, -1.5]}}
    assert rule_value(rep) == -1.5
    rep = {"adding": {"interval_pct": [0.0, 0.0]}, "removing": {"interval_pct": [8.0, 8.9]}}
    assert rule_value(rep) == 8.0  # a direction holding no change does not contradict the other
    # a rise one way and a fall the other: the record does not say which way it moves the loop
    rep = {"adding": {"interval_pct": [2.5, 9.0]}, "removing": {"interval_pct": [-4.0, -1.5]}}
    assert rule_value(rep) == 0.0
    rep = {"adding": {"interval_pct": [0.4, 9.0]}, "removing": {"interval_pct": [-4.0, -1.5]}}
    assert rule_value(rep) == 0.0


def test_a_record_too_short_for_the_ise_window_says_so_for_each_cause_and_reports_the_rest(tmp_path, capsys):
    """20 s of an open-loop record with a gain 1.4 times the nominal: the gain is named from the fit; the loop's
    ISE window (13-38 s) is not inside the record's experiment, which each cause says."""
    from canloop.diagnosis.cases import draw_case

    case = draw_case(27001, "gain_mismatch", "open", duration_s=20.0, noise_std=0.01)
    path = tmp_path / "short.csv"
    case.write_csv(path)
    rep = _diagnose(capsys, path)
    assert rep["cause"] == "gain_mismatch"
    assert abs(rep["estimate"]["gain_ratio"] - case.truth["gain_ratio"]) < 0.05 * case.truth["gain_ratio"]
    for entry in rep["causes"] + rep["minor"]:
        assert entry["loop_ise"]["available"] is False
        assert "too short" in entry["loop_ise"]["reason"]
        assert entry["ise_change_pct"] is None


LOOPS = sorted((__import__("pathlib").Path(__file__).resolve().parent.parent / "loops").glob("*.toml"))


@pytest.mark.parametrize("path", LOOPS, ids=[p.stem for p in LOOPS])
def test_a_gain_on_a_recording_of_every_shipped_loop_is_named_with_what_it_does_to_that_loop(path, tmp_path,
                                                                                              capsys):
    """The recording's own loop is the experiment: a plant gain 1.3 times its nominal one is named, and its ISE
    change is that loop's (recomputed here from the loop file, its experiment with and without the gain)."""
    from canloop.config.loop import read_loop

    rec = tmp_path / "r.mcap"
    assert main(["sim", "--loop", str(path), "--delay", "ref", "--gain-ratio", "1.3", "--seed", "4",
                 "--record", str(rec)]) == 0
    rep = _diagnose(capsys, rec)
    assert rep["cause"] == "gain_mismatch", (path.stem, [c["cause"] for c in rep["causes"]])
    gain = rep["causes"][0]
    li = gain["loop_ise"]
    assert li["available"], li
    loop = read_loop(path)
    ratio = gain["estimate"]["gain_ratio"]
    without = simulate(loop.experiment(model=2, delay="ref", seed=4)).ise
    with_ = simulate(loop.experiment(model=2, delay="ref", seed=4, effects=PlantEffects(gain_ratio=ratio))).ise
    assert li["adding"]["change_pct"] == pytest.approx(100 * (with_ - without) / without, rel=1e-9, abs=1e-9)
