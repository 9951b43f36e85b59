"""canloop diagnose on what real records hold (issue 12): negligible effects are minor, not causes; two causes at
once are both named; short records carry honest intervals; every estimate has one; the report is readable.

Every record is drawn at random by :mod:`canloop.diagnosis.cases` (seeds 31000-31999 here; the benchmark
uses 1000-69999 and the calibration of the mixing margin 570000-570015), written as a CSV without the truth or
t_act, and diagnosed blind through the command line. Tolerances are ``canloop.diagnosis.cases.tolerance``.
"""

from __future__ import annotations

import base64
import json
import re
from html.parser import HTMLParser

import numpy as np
import pytest

from canloop.diagnosis.cases import draw_case, draw_minor_case, draw_pair_case, tolerance
from canloop.cli.app import main

H = 0.33


def diagnose_json(capsys, path, *extra) -> dict:
    code = main(["diagnose", str(path), "--json", *map(str, extra)])
    out, err = capsys.readouterr()
    assert code == 0, err
    return json.loads(out)


def blind(tmp_path, case, name="measured.csv"):
    path = tmp_path / name
    case.write_csv(path)
    assert "t_act" not in path.read_text().splitlines()[0]
    return path


def assert_estimates(rep: dict, case) -> None:
    found = {r["cause"]: r for r in rep["causes"]}
    for cause, truth in case.truths.items():
        for key, true in truth.items():
            est = found[cause]["estimate"][key]
            assert abs(est - true) <= tolerance(cause, key, truth, H), (cause, key, est, true)


def assert_pair_named(tmp_path, capsys, seed: int, loop: str, causes: set[str]) -> None:
    """The benchmark's development pair record ``seed`` (its loop and causes as stated), diagnosed blind through
    the command without the ISE changes: both causes named, nothing else, each estimate within tolerance."""
    case = draw_pair_case(seed)
    assert case.loop == loop and set(case.causes) == causes
    rep = diagnose_json(capsys, blind(tmp_path, case), "--no-control-gain")
    named = [r["cause"] for r in rep["causes"]]
    assert set(named) == causes, named
    assert_estimates(rep, case)


# --- practical significance: a detectable effect that changes nothing is minor ---------------------------------

@pytest.mark.parametrize("seed,loop", [(31001, "closed"), (31002, "open")])
def test_a_computation_delay_is_minor_not_a_cause(tmp_path, capsys, seed, loop):
    """The false alarm of issue 12: a loop's computation delay of a couple of milliseconds, in data quiet enough
    that it is detectable, is reported under minor (size, gain, why) and the cause is none."""
    case = draw_minor_case(seed, loop, "computation_delay")
    rep = diagnose_json(capsys, blind(tmp_path, case))
    assert rep["cause"] == "none" and rep["causes"] == []
    delays = [m for m in rep["minor"] if m["cause"] in ("constant_delay", "fractional_delay")]
    assert delays, rep["ranking"][:3]
    m = delays[0]
    key = "delay_s" if m["cause"] == "constant_delay" else "mean_s"
    true = case.minor["delay_s"]
    assert abs(m["estimate"][key] - true) < 0.5e-3  # its size, to half a millisecond
    assert m["delta_bic"] > rep["selection"]["margin"]  # detectable ...
    assert m["gain"] < rep["selection"]["significance"]["fit_gain_min_points"]  # ... but negligible,
    assert abs(m["ise_change_pct"]) < rep["selection"]["significance"]["ise_change_min_pct"]  # for the loop too
    assert "negligible" in m["why"]


@pytest.mark.parametrize("seed,effect", [(31003, "gain"), (31004, "bias")])
def test_a_negligible_gain_or_bias_is_not_a_cause(tmp_path, capsys, seed, effect):
    case = draw_minor_case(seed, None, effect)
    rep = diagnose_json(capsys, blind(tmp_path, case))
    assert rep["cause"] == "none" and rep["causes"] == []
    for m in rep["minor"]:
        assert m["gain"] < 1.0 and "why" in m


def test_the_same_delay_large_is_named(tmp_path, capsys):
    """The rule names what matters: a constant delay of 0.2 s in the same kind of quiet record is the cause."""
    case = draw_case(31005, "constant_delay", "open", noise_std=0.001)
    rep = diagnose_json(capsys, blind(tmp_path, case))
    assert rep["cause"] == "constant_delay"
    assert rep["causes"][0]["gain"] >= rep["selection"]["significance"]["fit_gain_min_points"]


# --- several causes at once -----------------------------------------------------------------------------------

# the pairs the issue names, in both loops, sizes drawn at random
NAMED_PAIRS = [
    (("fractional_delay", "actuator_saturation"), "open", 31101),
    (("gain_mismatch", "sensor_bias"), "closed", 31102),
    (("gain_mismatch", "sensor_bias"), "open", 31103),
    (("packet_loss", "quantization"), "open", 31104),
    (("packet_loss", "quantization"), "closed", 31105),
]


@pytest.mark.parametrize("causes,loop,seed", NAMED_PAIRS)
def test_two_causes_both_named_with_their_estimates(tmp_path, capsys, causes, loop, seed):
    case = draw_case(seed, loop=loop, causes=causes)
    rep = diagnose_json(capsys, blind(tmp_path, case), "--no-control-gain")
    named = [r["cause"] for r in rep["causes"]]
    assert set(named) == set(causes), (named, case.truths)
    assert rep["cause"] == named[0]  # `cause` stays: the first, the largest gain
    gains = [r["gain"] for r in rep["causes"]]
    assert gains == sorted(gains, reverse=True)
    assert_estimates(rep, case)
    assert set(rep["extended"]["causes"]) == set(causes)  # one extended model holds both
    modelled = [c for c in causes if c != "quantization"]  # (quantization is read from the values, not fitted)
    if len(modelled) == 2:  # ... and its gain over each single-cause model is shown
        assert set(rep["gain"]["over_single"]) == set(causes)
        assert all(o["fit_pct_gain"] > 0 for o in rep["gain"]["over_single"].values())


def test_random_pairs_blind(tmp_path, capsys):
    """Ten pairs drawn at random (PAIRS, random sizes, closed or open loop): at least eight named exactly (the
    benchmark names 85-90 % of pairs exactly), and every estimate of a pair named exactly within tolerance.
    Blind, a fractional delay with lost updates cannot be held at once (the README's stated limit): named as
    the one of the two the record supports, which counts as exact here, its estimate then holds both (a lost
    update reads as a delay of a full period) and is not checked; named as the lost updates with the delay's
    mean (constant_delay), it counts as exact when the rate and that mean are within tolerance."""
    exact = 0
    for seed in range(31200, 31210):
        case = draw_pair_case(seed)
        rep = diagnose_json(capsys, blind(tmp_path, case, f"pair{seed}.csv"), "--no-control-gain")
        named = {r["cause"]: r for r in rep["causes"]}
        expected = set(case.causes)
        if expected == {"fractional_delay", "packet_loss"} and len(named) == 1 and set(named) < expected:
            exact += 1
            continue
        if expected == {"fractional_delay", "packet_loss"} and set(named) == {"packet_loss", "constant_delay"}:
            fd, pl = case.truths["fractional_delay"], case.truths["packet_loss"]
            assert abs(named["constant_delay"]["estimate"]["delay_s"] - fd["mean_s"]) <= tolerance(
                "fractional_delay", "mean_s", fd, H), (seed, named, fd)
            assert abs(named["packet_loss"]["estimate"]["rate"] - pl["rate"]) <= tolerance(
                "packet_loss", "rate", pl, H), (seed, named, pl)
            exact += 1
            continue
        if set(named) != expected:
            continue
        exact += 1
        for cause in expected:
            truth = case.truths[cause]
            for key, true in truth.items():
                assert abs(named[cause]["estimate"][key] - true) <= tolerance(cause, key, truth, H), (
                    seed, cause, key, named[cause]["estimate"][key], true)
    assert exact >= 8


def test_a_limit_fitted_first_does_not_stand_in_for_a_deadzone_and_a_load_step(tmp_path, capsys):
    """Closed loop, a deadzone of width 0.40 and a load step of -0.65 at 16.7 s (the benchmark's pair record 20055,
    development seed 0). Alone, a saturation fits it best (delta BIC 564 against the deadzone's 203): chosen
    first, lost updates and a bias were added beside it and no drop or swap of one cause reached the pair (BIC
    -282 against the pair's -1022). The selection made again without the first cause finds the pair, and the
    swap rule keeps it (:meth:`canloop.diagnosis.selection.Selection._restart`)."""
    assert_pair_named(tmp_path, capsys, 20055, "closed", {"deadzone", "load_disturbance"})


def test_a_varying_delay_in_place_of_lost_updates_is_judged_by_the_bic(tmp_path, capsys):
    """Closed loop, a varying delay (mean 0.15 s, std 0.09 s) with a gain of 0.81 (the benchmark's pair record 20053,
    development seed 0). The greedy took a saturation with lost updates; the selection made again found the pair,
    333 lower in BIC, but 3.9 points worse on held-out data, and the swap rule's held-out test kept the
    saturation. Between a varying delay and lost updates the held-out fit leans to the losses by construction (the
    delay's mean alone against losses decoded from the whole record), so blind the swap rule judges that exchange
    by the BIC alone (:meth:`canloop.diagnosis.selection.Selection._better`)."""
    assert_pair_named(tmp_path, capsys, 20053, "closed", {"fractional_delay", "gain_mismatch"})


def test_a_map_beside_a_varying_delay_is_judged_with_its_coefficients_fitted_with_the_covariance(tmp_path, capsys):
    """Closed loop, a varying delay uniform over the period with a deadzone of 0.35 (the benchmark's pair record
    20043, development seed 0), named a gain with the delay: the variance-components likelihood was taken at the
    least-squares residual, where a free gain takes up some of the delay's variation (at the truth: the gain's log
    likelihood 355.5 against the deadzone's 324.4, their residuals alike). With the linear coefficients fitted
    with the covariance (:func:`canloop.diagnosis.variance_components.random_effects_loglik`) the deadzone has
    the higher likelihood (400.9 against 382.7)."""
    assert_pair_named(tmp_path, capsys, 20043, "closed", {"fractional_delay", "deadzone"})


def test_two_effects_that_cancel_are_found_beside_the_cause_that_mimics_their_sum(tmp_path, capsys):
    """Closed loop, a sensor bias of 0.29 and a load step of -0.30 at 9.5 s that takes it back (the benchmark's pair
    record 20057, development seed 0). Each alone is barely detectable (delta BIC 17.9 and -9.3); lost updates
    decoded in the first 10 s mimic their sum and were named alone. The residual the losses leave is not white
    (:meth:`canloop.diagnosis.selection.Selection._misfit`), so the selection is made again without them; there
    the load step, scored again beside the minor bias, is detectable (delta BIC about 1000) and judged with it."""
    assert_pair_named(tmp_path, capsys, 20057, "closed", {"load_disturbance", "sensor_bias"})


def test_the_report_is_the_same_for_any_number_of_workers(tmp_path):
    """The selection's independent fits shared among forked processes (``--workers``) give the report of one
    process, to the bit: a closed-loop pair record whose selection is made again (development record 20001). Each
    run is a new interpreter, as a user's command is (a process that runs threads, as a test session may, forks
    nothing), which counts the processes it forks."""
    import subprocess
    import sys

    path = blind(tmp_path, draw_pair_case(20001))
    script = (
        "import json, os, sys\n"
        "from canloop.cli.app import main\n"
        "forks = []\n"
        "fork = os.fork\n"
        "def counted():\n"
        "    pid = fork()\n"
        "    if pid:\n"
        "        forks.append(pid)\n"
        "    return pid\n"
        "os.fork = counted\n"
        "code = main(sys.argv[1:])\n"
        "print(json.dumps({'code': code, 'forks': len(forks)}))\n")
    reports = {}
    for w in (1, 3):
        run = subprocess.run([sys.executable, "-c", script, "diagnose", str(path), "--json", "--no-control-gain",
                              "--workers", str(w)], capture_output=True, text=True, check=True)
        report, counts = run.stdout.strip().rsplit("\n", 1)
        counts = json.loads(counts)
        assert counts["code"] == 0 and (counts["forks"] > 0) == (w > 1), counts
        reports[w] = json.loads(report)
        reports[w].pop("elapsed_s")
    assert len(reports[1]["causes"]) >= 2
    assert reports[1] == reports[3]


def test_two_causes_with_t_act(tmp_path, capsys):
    """With the actuation instants both timing effects are measured: lost updates and a constant delay."""
    case = draw_case(31106, loop="open", causes=("constant_delay", "packet_loss"))
    path = tmp_path / "with_tact.csv"
    case.write_csv(path, with_t_act=True)
    rep = diagnose_json(capsys, path, "--no-control-gain")
    assert {r["cause"] for r in rep["causes"]} == {"constant_delay", "packet_loss"}
    found = {r["cause"]: r["estimate"] for r in rep["causes"]}
    tau = (case.t_act - case.t)[np.isfinite(case.t_act)]
    assert found["packet_loss"]["rate"] == pytest.approx(np.mean(~np.isfinite(case.t_act)), abs=1e-12)
    assert found["constant_delay"]["delay_s"] == pytest.approx(np.mean(tau), abs=1e-9)


# --- short records, intervals ---------------------------------------------------------------------------------

def test_short_record_fractional_delay_intervals_cover_the_truth(tmp_path, capsys):
    """40 s of closed loop, two large reference changes: the blind mean of a fractional delay is rough, and the
    tool says so: its 95 % interval covers the record's true mean delay in at least 8 of 10 records."""
    covered = named = 0
    for seed in range(31300, 31310):
        case = draw_case(seed, "fractional_delay", "closed", duration_s=40.0)
        rep = diagnose_json(capsys, blind(tmp_path, case, f"short{seed}.csv"))
        found = {r["cause"]: r for r in rep["causes"]}
        if "fractional_delay" not in found:
            continue
        named += 1
        lo, hi = found["fractional_delay"]["interval"]["mean_s"]
        covered += lo <= case.truth["mean_s"] <= hi
    assert named >= 9 and covered >= 8, (named, covered)


def test_every_estimate_has_an_interval(tmp_path, capsys):
    case = draw_case(31401, loop="closed", causes=("gain_mismatch", "load_disturbance"))
    rep = diagnose_json(capsys, blind(tmp_path, case), "--no-control-gain")
    rows = rep["causes"] + rep["minor"] + rep["ranking"]
    assert rows
    for r in rows:
        assert set(r["interval"]) == set(r["estimate"]), r
        for key, value in r["estimate"].items():
            lo, hi = r["interval"][key]
            assert lo <= value <= hi, (r["cause"], key, lo, value, hi)
    assert rep["interval"] == rep["causes"][0]["interval"]  # the first cause's, beside `estimate`


# --- figures and the HTML report ------------------------------------------------------------------------------

def test_residual_figures_label_every_axis_and_lags_are_integers(tmp_path):
    import matplotlib.pyplot as plt

    from canloop.diagnosis.diagnose import diagnose
    from canloop.diagnosis.data import read_measured
    from canloop.diagnosis.plots import figures
    from canloop.plant import paper_plant

    case = draw_case(31501, "constant_delay", "closed")
    report, arrays = diagnose(read_measured(blind(tmp_path, case)), paper_plant(), control_gain=False)
    figs = figures(report, arrays)
    assert [name for name, _ in figs] == ["diagnose_outputs", "diagnose_residuals"]
    for name, fig in figs:
        fig.canvas.draw()
        for ax in fig.axes:
            assert ax.get_xlabel() and ax.get_ylabel(), (name, ax.get_title())
            if "lag" in ax.get_xlabel():
                ticks = [t for t in ax.get_xticks() if ax.get_xlim()[0] <= t <= ax.get_xlim()[1]]
                assert ticks and all(float(t).is_integer() for t in ticks), ticks
        plt.close(fig)


class _Collect(HTMLParser):
    def __init__(self):
        super().__init__()
        self.tags, self.srcs, self.text = [], [], []

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        self.srcs += [v for k, v in attrs if k in ("src", "href")]

    def handle_data(self, data):
        self.text.append(data)


def test_html_report_is_self_contained(tmp_path, capsys):
    case = draw_case(31502, loop="open", causes=("gain_mismatch", "sensor_bias"))
    out = tmp_path / "report.html"
    code = main(["diagnose", str(blind(tmp_path, case)), "--no-control-gain", "--html", str(out)])
    capsys.readouterr()
    assert code == 0
    page = _Collect()
    page.feed(out.read_text())
    text = " ".join(page.text)
    assert "gain_mismatch" in text and "sensor_bias" in text and "95 % interval" in text
    assert "held-out" in text and "Ranking" in text
    assert page.tags.count("img") == 2 and page.tags.count("table") >= 3
    assert all(src.startswith("data:image/png;base64,") for src in page.srcs)  # nothing fetched from elsewhere
    for src in page.srcs:
        png = base64.b64decode(src.split(",", 1)[1])
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    est = re.search(r"gain_ratio = ([0-9.]+) \[([0-9.]+), ([0-9.]+)\]", text)
    assert est and float(est[2]) <= case.truths["gain_mismatch"]["gain_ratio"] <= float(est[3])


def test_html_to_a_missing_folder_is_one_line_exit_2(tmp_path, capsys):
    case = draw_case(31503, "none", "open")
    code = main(["diagnose", str(blind(tmp_path, case)), "--html", str(tmp_path / "no" / "r.html")])
    _, err = capsys.readouterr()
    assert code == 2 and "does not exist" in err and len(err.strip().splitlines()) == 1


# --- two explanations of late switching: reported both when the record cannot choose -------------------------
@pytest.mark.parametrize("delta_bic,held_alt,held_named,varies,expected", [
    (5.0, 90.0, 90.5, True, "alike"),         # not detectably worse, within a point held out
    (10.0, 90.0, 90.99, False, "alike"),      # both at the rule's thresholds
    (10.01, 90.0, 90.0, True, None),          # detectably worse, and no better held out: the named set is better
    (-457.4, 91.7, 93.5, True, "opposite"),   # a varying delay: a lower BIC, 1.8 points worse held out
    (-20.0, 92.0, 93.0, True, "opposite"),    # exactly a point worse held out: the swap rule no longer prefers it
    (30.0, 95.0, 92.0, True, "opposite"),     # a varying delay predicting better held out, its BIC higher
    (263.9, 91.1, 76.9, False, None),         # better held out than a varying delay, and only that: no evidence
    (452.0, 73.0, 98.9, True, None),          # worse on both counts
    (-20.0, 93.0, 93.5, True, "alike"),       # better by the swap rule, yet not visibly different: the first rule
    (-20.0, 95.0, 93.5, False, None),         # better on both counts
])
def test_the_record_cannot_choose_when_the_criteria_disagree(delta_bic, held_alt, held_named, varies, expected):
    """selection.undecided, by hand from its rules: the rule's thresholds (BIC margin 10, 1 fit point); the swap
    rule read both ways (lower BIC and held out not a point worse); a held-out advantage over a varying delay,
    alone, no evidence."""
    from canloop.diagnosis.selection import undecided

    assert undecided(delta_bic, held_alt, held_named, varies) == expected


def test_a_varying_delay_the_record_cannot_rule_out_is_reported_beside_the_losses(tmp_path, capsys):
    """A closed-loop varying delay with lost updates, blind (seed 31501): named as lost updates with a constant
    delay (the held-out fit's choice), while the varying delay has the lower BIC. Both are reported: the varying
    delay as the ``alternative`` in --json, the text ("as well explained by") and the HTML page."""
    case = draw_case(31501, loop="closed", causes=("fractional_delay", "packet_loss"))
    path = blind(tmp_path, case)
    rep = diagnose_json(capsys, path)
    assert {r["cause"] for r in rep["causes"]} == {"packet_loss", "constant_delay"}
    alt = rep["alternative"]
    assert alt["causes"] == ["fractional_delay"]
    assert alt["delta_bic"] < 0  # better supported by the likelihood ...
    assert alt["heldout_fit_pct"] <= rep["gain"]["prediction"]["extended"]["fit_pct"] - 1  # ... worse held out
    lo, hi = alt["intervals"]["fractional_delay"]["mean_s"]
    assert lo <= alt["estimates"]["fractional_delay"]["mean_s"] <= hi
    assert main(["diagnose", str(path), "--html", str(tmp_path / "r.html")]) == 0
    text = capsys.readouterr().out
    assert "as well explained by: fractional_delay" in text and "does not decide between them" in text
    assert "As well explained by: fractional_delay" in (tmp_path / "r.html").read_text()


def test_the_held_out_fit_of_a_set_no_step_fitted_is_made_when_asked():
    """The pair swap of the refinement asks whether each cause of a constant delay with lost updates matters
    beside the rest, which reads the held-out fit of sets the selection never fitted; it raised KeyError
    (frozenset({'packet_loss', 'load_disturbance'}) on a development record). The set is fitted when asked, and
    its held-out fit starts from that fit as for any other set."""
    from canloop.diagnosis.data import MeasuredRecord
    from canloop.diagnosis.diagnose import _candidates, _on_the_grid
    from canloop.diagnosis.model import Model, evaluate
    from canloop.diagnosis.selection import Selection
    from canloop.plant import paper_plant

    case = draw_case(31401, loop="closed", causes=("gain_mismatch", "load_disturbance"), duration_s=40.0)
    record = MeasuredRecord("r", case.t, case.y, case.u, case.r, None, H, "csv")
    ctx, _ = _on_the_grid(record, paper_plant(), None, [])
    candidates, _ = _candidates(ctx)
    sel = Selection(ctx, paper_plant(), evaluate(ctx, Model()), candidates, False)
    pair = {"packet_loss", "load_disturbance"}
    assert frozenset(pair) not in sel.fits_by_set
    held = sel.heldout(pair)
    assert frozenset(pair) in sel.fits_by_set
    assert 0.0 < held["fit_pct"] <= 100.0 and held["yhat"].shape == case.y.shape


def test_the_varying_delays_mean_is_the_likelihoods_maximum_over_the_period():
    """Development pair 220043 (closed loop, a varying delay of mean 0.12 s with a saturation at 1.33): beside the
    limit the coordinate descent's output-error mean is 0.02 s, and the variance-components search around it alone
    (0.2 h either side) stopped at the edge of its grid, 0.086 s, 7 below the likelihood's maximum. The search
    also tries the period's quarters, and finds the maximum over [0, h) on a fine grid of means. (With the linear
    coefficients fitted with the covariance the profile here has one maximum, at 0.112 s, 1.5 above that edge:
    the search must still reach it, and it lies within the benchmark's tolerance of the true mean.)"""
    from canloop.diagnosis.data import MeasuredRecord
    from canloop.diagnosis.diagnose import _on_the_grid
    from canloop.diagnosis.model import Model, evaluate
    from canloop.diagnosis.searches import search
    from canloop.plant import paper_plant

    case = draw_pair_case(220043)
    record = MeasuredRecord("r", case.t, case.y, case.u, case.r, None, H, "csv")
    ctx, _ = _on_the_grid(record, paper_plant(), None, [])
    far = Model({"actuator_saturation": {"limit": 1.2777}, "fractional_delay": {"delay_s": 0.0198}})
    model = search(ctx, far, "fractional_delay")
    found = evaluate(ctx, model).loglik
    fine = [evaluate(ctx, far.with_("fractional_delay", delay_s=float(d))).loglik
            for d in np.linspace(0.0, H, 34, endpoint=False)]
    assert found >= max(fine) - 0.05
    truth = case.truths["fractional_delay"]
    assert abs(model.delay_s - truth["mean_s"]) <= tolerance("fractional_delay", "mean_s", truth, H)
