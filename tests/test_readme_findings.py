"""The manual's findings, as regression tests: each fails if the number a page states moves beyond the interval or
tolerance the page (or, where it states none, this file) gives it.

The reference values are the pages' own: the reproduced tables are read from the page they live on
(docs/paper.md, docs/faults.md: so the text and the tests cannot drift apart), and the numbers stated in sentences
are quoted below and checked to still be on their pages (:data:`PAGES`: docs/paper.md, docs/bus.md,
docs/faults.md; "README" below means those pages, where the README's findings moved). The paper's published numbers live in :mod:`canloop.paper`; they are not what is pinned here.

=====================================================  ===========================================================
test                                                   README sentence it pins
=====================================================  ===========================================================
test_delay_statistics_row_by_row                       "The paper's tables, reproduced": the delay table
                                                       (mean ms, std s of the actual delay)
test_reference_row_is_reproduced                       "The reference row is reproduced (6.18 against 6.24)"
test_model2_raises_the_ise_in_every_delayed_row        "Under the default readings, model 2 does not lower the ISE:
                                                       it raises it, by 13-23 % of the delay's damage, for every
                                                       sequence" and the ISE table's values and 95 % intervals
test_identification_model2_predicts_better             identification table, prediction error columns; "Model 2
                                                       predicts better (up to 4x for invgam)"
test_identification_bias_of_b1_and_a1                  identification table, bias columns; "estimates the static
                                                       gain B(1) without bias, while model 1 underestimates it by up
                                                       to 19 % (B(1) = 0.1485 exactly)"
test_model2_realises_its_designed_response_at_half_h   "at a constant delay of h/2, model 2's output stays within
                                                       2.5e-4 of the designed response ..., and its ISE (7.486) is
                                                       the design's (7.485); model 1's output departs from its own
                                                       design by 0.10, and its ISE is lower (7.25)"
test_model1_is_the_faster_up_to_about_0_85_h           "for delays up to about 0.85 h (0.28 s) it happens to be the
                                                       faster of the two. At a constant delay of 0.3 s (0.9 h),
                                                       model 1's loop degrades and model 2 wins (9.41 against 8.57)"
test_step_reading_flips_the_sign                       "What the sign depends on": the step 0 -> 2 -> 0 row (10
                                                       seeds: 8.267 / 7.230, +49.6; 9.459 / 8.037, +43.3), "6.18",
                                                       and "12.5 [6.4, 18.5]" for model 1's rd100 over 30 seeds
test_udp_multicast_receive_buffer                      "enlarges the receive buffer (python-can's default keeps about
                                                       166 frames for a reader that is not reading; ours about 6500
                                                       here)"
test_udp_multicast_drops_and_counts_foreign_datagrams  "datagrams from any address that is not this host's are
                                                       dropped and counted"
test_process_flood_at_the_bus_rate_costs_no_frame      the fault table's process-flood row (survived, 0 records
                                                       lost, detected 0 "because the loop never lost a frame to
                                                       it"); not its ISE (see the test's docstring)
=====================================================  ===========================================================

The fault campaign's seed table ("Across seeds the campaign is survived, on every seed"): the runs model 1 lost
before the last part of issue 9 are pinned as survived in
tests/test_outage_recovery.py::test_the_runs_model_1_lost_are_survived, and the paper's loop without faults to the
bit in tests/test_outage_recovery.py::test_the_fault_free_supervised_loop_is_the_papers_to_the_bit (the whole
table is a benchmark: benchmarks/bench_faults.py --seeds 30).

The restarted controller's estimate continuity in the real processes is checked in
tests/test_processes.py::test_restart_brings_a_killed_controller_back_from_its_last_estimate (it reuses that run).

Cost: the 30-seed table once (module fixture, both cores, a few seconds), 60 step-reading runs, a handful of
constant-delay runs; the udp_multicast checks take about a second; the process-flood run (marker ``processes``)
about ten seconds.
"""

from __future__ import annotations

import os
import re
import time
from pathlib import Path

import numpy as np
import pytest
from scipy import signal

from canloop import paper
from canloop.config.experiment import ExperimentConfig, Reference, improvement_pct
from canloop.sim.loop import simulate
from canloop.sim.tables import improvement_ci, mean_ci, paper_table, run_many

#: the pages the findings tested here live on (they were the README's sections before the manual)
PAGES = ("docs/paper.md", "docs/bus.md", "docs/faults.md")
README = "\n\n".join((Path(__file__).resolve().parents[1] / page).read_text() for page in PAGES)
DELAYED = ("rd75", "rd100", "norm", "gam", "invgam")
NUMBER = r"[-+]?\d+(?:\.\d+)?"


def stated(sentence: str) -> None:
    """The pages still say this (whitespace-insensitive): the number tested is the number published."""
    flat = " ".join(README.split())
    assert " ".join(sentence.split()) in flat, f"{', '.join(PAGES)} no longer say {sentence!r}: update this test"


def readme_table(header_start: str) -> dict[str, list[str]]:
    """The markdown table whose header row starts with ``header_start``: {first cell: [the other cells]}."""
    lines = README.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(header_start))
    rows = {}
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        rows[cells[0]] = cells[1:]
    return rows


def value_and_interval(cell: str) -> tuple[float, tuple[float, float] | None]:
    """'7.052 [6.90, 7.21]' -> (7.052, (6.90, 7.21)); '6.180' -> (6.180, None)."""
    numbers = [float(v) for v in re.findall(NUMBER, cell)]
    return numbers[0], (tuple(numbers[1:3]) if len(numbers) == 3 else None)


DELAY_TABLE = readme_table("| delay | mean (ms)")
ISE_TABLE = readme_table("| delay | ISE model 1")
IDENT_TABLE = readme_table("| delay | one-step prediction error")


@pytest.fixture(scope="module")
def table():
    """`canloop table`'s result (30 seeds, default readings): the code that produced the README's tables."""
    return {row["delay"]: row for row in paper_table(seeds=30, workers=min(2, os.cpu_count() or 1))["rows"]}


# --- the paper's tables, reproduced ------------------------------------------------------------------------------


def test_delay_statistics_row_by_row(table):
    assert set(DELAY_TABLE) == set(paper.DELAY_NAMES)
    for delay, cells in DELAY_TABLE.items():
        mean_ms, std_s = float(cells[0]), float(cells[2])
        # printed to 0.1 ms and 1 ms of std: the stated precision, with one unit of slack
        assert table[delay]["mean_ms"] == pytest.approx(mean_ms, abs=0.1), delay
        assert table[delay]["std_s"] == pytest.approx(std_s, abs=0.001), delay


def test_reference_row_is_reproduced(table):
    stated("The reference row is reproduced (6.18 against 6.24, 1 % low)")
    ise1, _ = value_and_interval(ISE_TABLE["ref"][0])
    ise2, _ = value_and_interval(ISE_TABLE["ref"][2])
    assert table["ref"]["ise_model1"] == pytest.approx(ise1, abs=5e-4)
    assert table["ref"]["ise_model2"] == pytest.approx(ise2, abs=5e-4)
    assert table["ref"]["ise_model1"] / paper.PUBLISHED["ref"].ise_model1 - 1 == pytest.approx(-0.01, abs=0.005)


def test_model2_raises_the_ise_in_every_delayed_row(table):
    stated("model 2 does not lower the ISE: it raises it, by 13-23 % of the delay's damage, for every sequence.")
    for delay in DELAYED:
        row = table[delay]
        cells = ISE_TABLE[delay]
        ise1, ci1 = value_and_interval(cells[0])
        ise2, ci2 = value_and_interval(cells[2])
        imp, ci_imp = value_and_interval(cells[4])
        # the means inside the README's 95 % intervals (Student t over seeds; paired bootstrap for the improvement)
        assert ci1[0] <= row["ise_model1"] <= ci1[1], (delay, row["ise_model1"], ci1)
        assert ci2[0] <= row["ise_model2"] <= ci2[1], (delay, row["ise_model2"], ci2)
        assert ci_imp[0] <= row["improvement_pct"] <= ci_imp[1], (delay, row["improvement_pct"], ci_imp)
        # and the printed means are the measured ones to their printed precision
        assert row["ise_model1"] == pytest.approx(ise1, abs=5e-4) and row["ise_model2"] == pytest.approx(ise2, abs=5e-4)
        # the finding: model 2's mean above model 1's, the improvement's whole interval below zero, within 13-23 %
        assert row["ise_model2"] > row["ise_model1"], delay
        assert row["improvement_pct_ci95"][1] < 0.0, (delay, row["improvement_pct_ci95"])
        assert -23.5 <= row["improvement_pct"] <= -12.5, (delay, row["improvement_pct"])
        # the improvement is the paper's last column, (ISE1 - ISE2) / (ISE1 - ISE_ref), recomputed here by hand
        by_hand = 100.0 * (row["ise_model1"] - row["ise_model2"]) / (row["ise_model1"] - table["ref"]["ise_model1"])
        assert row["improvement_pct"] == pytest.approx(by_hand, rel=1e-12)


def test_identification_model2_predicts_better(table):
    stated("Model 2 predicts better (up to 4x for invgam)")
    ratios = {}
    for delay in DELAYED:
        ident = table[delay]["identification"]
        pe1, pe2 = (ident[f"model{m}"]["prediction_error_rms"] for m in (1, 2))
        readme_pe1, readme_pe2 = float(IDENT_TABLE[delay][0]), float(IDENT_TABLE[delay][1])
        # the README's numbers inside the 95 % interval over seeds of today's, and equal to the printed precision
        for readme, measured in ((readme_pe1, pe1), (readme_pe2, pe2)):
            assert measured["ci95"][0] <= readme <= measured["ci95"][1], (delay, readme, measured)
            assert measured["mean"] == pytest.approx(readme, abs=5e-5), (delay, readme, measured["mean"])
        assert pe2["mean"] < pe1["mean"], delay
        ratios[delay] = pe1["mean"] / pe2["mean"]
    assert max(ratios, key=ratios.get) == "invgam"
    assert 3.5 <= ratios["invgam"] <= 4.5, ratios  # "up to 4x"


def test_identification_bias_of_b1_and_a1(table):
    """B(1) of the exact discretisation (eq. 10) from python-control, not from canloop: the static gain of G is
    G(0) = 1, so B(1) = A(1) = 1 + a1 + a2 = 0.1485."""
    import control

    stated("model 1 underestimates it by up to 19 % (B(1) = 0.1485 exactly)")
    gd = control.sample_system(control.tf(list(paper.PLANT_NUM), list(paper.PLANT_DEN)), paper.H_S, "zoh")
    num, den = (np.ravel(v) for v in control.tfdata(gd))
    exact_b1 = float(np.sum(num))
    assert exact_b1 == pytest.approx(0.1485, abs=5e-5) and float(np.sum(den)) == pytest.approx(exact_b1, rel=1e-9)
    worst = 0.0
    for delay in DELAYED:
        ident = table[delay]["identification"]
        cells = IDENT_TABLE[delay]
        a1_bias = (float(cells[2]), float(cells[3]))  # README: bias of a1, model 1 and model 2
        b1_bias = (float(cells[4]), float(cells[5]))  # README: bias of B(1), model 1 and model 2
        for m in (1, 2):
            # printed to 3 and 4 decimals; one unit of the last printed digit of slack
            assert ident[f"model{m}"]["a_bias"][0] == pytest.approx(a1_bias[m - 1], abs=1e-3), (delay, m)
            assert ident[f"model{m}"]["b_sum_bias"] == pytest.approx(b1_bias[m - 1], abs=1e-4), (delay, m)
        b1, b2 = ident["model1"]["b_sum_bias"], ident["model2"]["b_sum_bias"]
        assert b1 < 0.0, delay  # model 1 underestimates the gain in every row
        assert abs(b2) < 0.25 * abs(b1) and abs(b2) / exact_b1 < 0.02, delay  # model 2: no bias to speak of
        assert abs(ident["model2"]["a_bias"][0]) < 0.01 < ident["model1"]["a_bias"][0], delay
        worst = min(worst, b1 / exact_b1)
    assert -0.195 <= worst <= -0.185, worst  # "up to 19 %"


# --- why better identification does not buy a lower ISE ---------------------------------------------------------


def designed_response(trace) -> np.ndarray:
    """B Am(1) / (B(1) Am) r (section 3.2), with scipy's lfilter on the final estimate: not canloop's loop."""
    from canloop.nodes.design import DesignSpec

    theta = trace.theta[-1]
    b = np.r_[0.0, theta[2:]]
    am = DesignSpec().Am
    num = b * am.sum() / b.sum()
    out, _ = signal.lfilter(num, am, trace.r, zi=signal.lfilter_zi(num, am) * trace.r[0])
    return out


def window(trace) -> np.ndarray:
    lo, hi = paper.ISE_WINDOW_S
    return (trace.t >= lo) & (trace.t <= hi)


def test_model2_realises_its_designed_response_at_half_h():
    stated("model 2's output stays within 2.5e-4 of the designed response")
    stated("its ISE (7.486) is the design's (7.485); model 1's output departs from its own design by 0.10, and "
           "its ISE is lower (7.25)")
    half_h = f"const:{paper.H_S / 2}"
    two, one = simulate(ExperimentConfig(model=2, delay=half_h)), simulate(ExperimentConfig(model=1, delay=half_h))
    w2, w1 = window(two), window(one)
    d2, d1 = designed_response(two), designed_response(one)
    assert np.abs(two.y[w2] - d2[w2]).max() < 2.5e-4
    assert two.ise == pytest.approx(7.486, abs=5e-4)
    assert paper.H_S * np.sum((two.r[w2] - d2[w2]) ** 2) == pytest.approx(7.485, abs=5e-4)
    assert np.abs(one.y[w1] - d1[w1]).max() == pytest.approx(0.10, abs=0.005)
    assert one.ise == pytest.approx(7.25, abs=5e-3) and one.ise < two.ise


def test_model1_is_the_faster_up_to_about_0_85_h():
    stated("for delays up to about 0.85 h (0.28 s) it happens to be the faster of the two")
    stated("model 1's loop degrades and model 2 wins (9.41 against 8.57")
    ise = {(m, tau): simulate(ExperimentConfig(model=m, delay=f"const:{tau}")).ise
           for m in (1, 2) for tau in (0.1, 0.2, 0.28, 0.29, 0.3)}
    for tau in (0.1, 0.2, 0.28):
        assert ise[(1, tau)] < ise[(2, tau)], tau
    for tau in (0.29, 0.3):
        assert ise[(2, tau)] < ise[(1, tau)], tau
    assert ise[(1, 0.3)] == pytest.approx(9.41, abs=5e-3)
    assert ise[(2, 0.3)] == pytest.approx(8.57, abs=5e-3)


# --- what the sign depends on -----------------------------------------------------------------------------------


def test_step_reading_flips_the_sign():
    """The step 0 -> 2 -> 0 reading: the sensitivity table's row (seeds 0-9), its reference row, and the 30-seed
    mean of model 1 for rd100 quoted in the text. The claim is about the means (per seed model 2 wins in 7 of 10
    rd100 seeds and 9 of 10 invgam seeds), so the means and their paired bootstrap intervals are tested."""
    stated("| **reference 0 -> 2 -> 0 (step, same edge height)** | **6.18** | **8.267 / 7.230** | **+49.6** | "
           "**9.459 / 8.037** | **+43.3** |")
    stated("12.5 [6.4, 18.5]")
    step = ExperimentConfig(reference=Reference("step", amplitude=2.0))
    ref1 = simulate(step.with_(model=1, delay="ref")).ise
    assert ref1 == pytest.approx(6.18, abs=5e-3)
    configs = [step.with_(model=m, delay=d, seed=s) for d in ("rd100", "invgam") for m in (1, 2) for s in range(10)]
    configs += [step.with_(model=1, delay="rd100", seed=s) for s in range(10, 30)]
    ise = [r.ise for r in run_many(configs, workers=min(2, os.cpu_count() or 1))]
    readme = {"rd100": (8.267, 7.230, 49.6), "invgam": (9.459, 8.037, 43.3)}
    for i, delay in enumerate(("rd100", "invgam")):
        i1, i2 = ise[20 * i:20 * i + 10], ise[20 * i + 10:20 * i + 20]
        imp, lo, _hi = improvement_ci(i1, i2, ref1)
        assert np.mean(i1) == pytest.approx(readme[delay][0], abs=5e-4)
        assert np.mean(i2) == pytest.approx(readme[delay][1], abs=5e-4)
        assert imp == pytest.approx(readme[delay][2], abs=0.05)
        assert imp == pytest.approx(improvement_pct(float(np.mean(i1)), float(np.mean(i2)), ref1))
        assert lo > 0.0, (delay, lo)  # the sign: model 2 wins, the whole interval above zero
    rd100_model1_30 = ise[0:10] + ise[40:]
    m, lo, hi = mean_ci(rd100_model1_30)
    assert (round(m, 1), round(lo, 1), round(hi, 1)) == (12.5, 6.4, 18.5)


# --- the bus ----------------------------------------------------------------------------------------------------

PORT = 43000 + (os.getpid() * 11) % 8000  # our own ports: other tests' and runs' traffic never reaches us


def _udp(port: int):
    from canloop.busconf.config import load_bus_config

    return load_bus_config(f"udp_multicast,port={port}", environ={})


def _drain(bus) -> int:
    n = 0
    while bus.recv(0.05) is not None:
        n += 1
    return n


def test_udp_multicast_receive_buffer():
    """A reader that is not reading: 12 000 frames are sent, then each bus is drained. python-can's own bus keeps
    what the kernel's default buffer holds (about 166 frames here); open_bus's keeps about 40 times more (its 4 MiB
    request, capped by net.core.rmem_max). The counts scale with the buffer size the kernel reports, so the test
    checks that proportion everywhere and the README's numbers on a host with this machine's limits."""
    from can.interfaces.udp_multicast import UdpMulticastBus

    from canloop.busconf.busio import DEFAULT_RECEIVE_BUFFER_BYTES, open_bus, receive_buffer_bytes
    from canloop.busconf.codec import FrameCodec
    from canloop.busconf.messages import Control

    stated("python-can's default keeps about 166 frames for a reader that is not reading; ours about 6500")
    cfg = _udp(PORT)
    ours = open_bus(cfg)
    theirs = UdpMulticastBus(channel=cfg.channel, port=PORT, hop_limit=0)
    sender = open_bus(cfg)
    try:
        codec = FrameCodec()
        frames = [codec.encode_payload(Control(k, 0.5)) for k in range(12_000)]
        for msg in frames:
            sender.send(msg)
        time.sleep(0.2)
        got_ours, got_theirs = _drain(ours), _drain(theirs)
        buf_ours, buf_theirs = receive_buffer_bytes(ours), receive_buffer_bytes(theirs)
    finally:
        for bus in (ours, theirs, sender):
            bus.shutdown()
    assert buf_ours > buf_theirs
    assert 0 < got_theirs < got_ours <= len(frames)
    if got_ours < len(frames):  # both buffers overflowed: what each kept is proportional to its size
        assert got_ours / got_theirs == pytest.approx(buf_ours / buf_theirs, rel=0.1)
    rmem = {name: int(Path(f"/proc/sys/net/core/{name}").read_text()) for name in ("rmem_default", "rmem_max")}
    if rmem == {"rmem_default": 212_992, "rmem_max": DEFAULT_RECEIVE_BUFFER_BYTES}:
        assert got_theirs == pytest.approx(166, rel=0.05)
        assert got_ours == pytest.approx(6500, rel=0.05)


def test_udp_multicast_drops_and_counts_foreign_datagrams(monkeypatch):
    """A datagram on the group from an address that is not this host's: dropped, counted, never a frame. The
    sender here is this host (it is the only one a test can use), so the bus is made to believe its non-loopback
    addresses belong to another machine; a second bus, opened normally, shows the frames were on the group."""
    from canloop.busconf import busio
    from canloop.busconf.codec import FrameCodec
    from canloop.busconf.messages import Control

    stated("datagrams from any address that is not this host's are dropped and counted")
    cfg = _udp(PORT + 1)
    normal = busio.open_bus(cfg)
    monkeypatch.setattr(busio, "_local_addresses", lambda: frozenset({"::1", "127.0.0.1"}))
    confined = busio.open_bus(cfg)
    sender = busio.open_bus(cfg)
    try:
        codec = FrameCodec()
        sent = [codec.encode_payload(Control(k, 0.25)) for k in range(5)]
        for msg in sent:
            sender.send(msg)
        heard = [normal.recv(1.0) for _ in sent]
        assert all(m is not None for m in heard), "the frames did not reach the normally opened bus"
        if confined.recv(0.5) is not None:
            # the datagrams came from a loopback address (a host with no other address): never foreign
            pytest.skip("this host sends multicast from a loopback address; no foreign sender to imitate")
        assert [bytes(m.data) for m in heard] == [bytes(m.data) for m in sent]
        assert confined.foreign_datagrams_dropped == len(sent)
        assert normal.foreign_datagrams_dropped == 0
    finally:
        for bus in (normal, confined, sender):
            bus.shutdown()


# --- faults -----------------------------------------------------------------------------------------------------


@pytest.mark.processes
def test_process_flood_at_the_bus_rate_costs_no_frame():
    """The five processes on udp_multicast, an intruder process flooding id 0x001 at the CAN bus's maximum frame
    rate for 0.3 s of wall time. The README's row: survived, 0 records lost, detected 0 because the loop lost no
    frame, ISE 7.623 against the fault-free 7.617. Only the fault-free findings are pinned: the flood ran at the
    bus's rate and cost the loop no frame, no sample and no record. The ISE and "survived" are not: on a loaded
    machine the flood delays the nodes without costing a frame and the loop can diverge (README, "What the table
    does not show"); that is the controller's robustness, not what this test is about."""
    from canloop.faults.processes import run_process_scenarios

    row = readme_table("| scenario | unit")["process-flood"]
    assert row[:3] == ["outages", "1", "0"] and row[3] == "yes" and row[6] == "0"
    stated('"detected" for process-flood is 0 because the loop never lost a frame to it')
    base = ExperimentConfig()
    (result,) = run_process_scenarios(base, names=["process-flood"])
    d = result["details"]
    (flood,) = d["intruders"]
    assert flood["returncode"] == 0 and flood["sent"] > 0
    # at the CAN bus's maximum rate: a classic 8-byte frame is at least 111 bits with the interframe space (SOF 1,
    # id 11, RTR, IDE, r0, DLC 4, data 64, CRC 15, delimiters, ACK 2, EOF 7, IFS 3), so 500 kbit/s carry 4505/s
    assert flood["rate_hz"] == pytest.approx(500_000 / 111)
    assert flood["sent"] <= flood["rate_hz"] * flood["elapsed_s"] + 1
    assert d["outcome"] == "completed" and result["records_lost"] == 0
    # "the loop never lost a frame to it"; (the watchdog, which "detected" also counts, is timing: under load it
    # may trip on frames that are late, not lost)
    assert d["frames"]["lost"] == 0 and d["sequence_gaps"] == 0, d
    # the flood's frames are valid Interference frames: traffic for nobody in the loop, neither applied nor rejected
    assert d["frames"]["rejected"] == 0 and d["actuator_rejected"] == {}


def test_the_bootstrap_interval_is_the_one_of_a_mean_per_resample_to_the_bit():
    # the interval as improvement_ci computed it before its means were taken all at once (one mean per resample,
    # the same fixed resampling seed): the published intervals must not move by a bit
    rng = np.random.default_rng(3)
    for n in (2, 10, 30):
        a, b = rng.gamma(4.0, 2.0, n), rng.gamma(4.0, 1.7, n)
        idx = np.random.default_rng(12345).integers(0, n, (2000, n))
        boot = [improvement_pct(float(a[i].mean()), float(b[i].mean()), 5.0) for i in idx]
        lo, hi = np.nanpercentile(boot, [2.5, 97.5])
        assert improvement_ci(list(a), list(b), 5.0) == (improvement_pct(float(a.mean()), float(b.mean()), 5.0),
                                                         float(lo), float(hi))
