"""The readers of one loop of a network recording (``--network-loop LOOP`` of ``canloop replay``, ``compare`` and
``diagnose``):
the loop's samples in its own time, its configuration, its frames decoded under the network's identifiers, and
the comparison with its own simulation; a recording whose delay trace file is not on this machine compared with
the tau_k it recorded; and bad input (one line, exit 2)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from canloop.cli.app import main
from canloop.network.file import read_network
from canloop.network.run import run_network

ROOT = Path(__file__).resolve().parents[1]
#: eight loops at 125 kbit/s: loop_3's sensor is released 1.4 ms after t = 0 of the network, so its samples are
#: stamped off k h in the network's time
EIGHT = ROOT / "networks" / "bus125k_eight_loops.toml"


@pytest.fixture(scope="module")
def eight(tmp_path_factory):
    """(the network recording of EIGHT, the same run's report)."""
    path = tmp_path_factory.mktemp("net") / "eight.mcap"
    assert main(["network", str(EIGHT), "--record", str(path)]) == 0
    return path, run_network(read_network(EIGHT))


def _measured_ise(trace) -> float:
    """The ISE a reader recomputes: of the measured y (the Measurement's value), where the run's own ``ise`` is of
    the plant's output (they differ by the frame's quantisation, about 1e-8 relative)."""
    from canloop.config.experiment import ise_sampled

    return ise_sampled(trace.t, trace.r - trace.y, trace.config.h, trace.config.ise_window_s)


def _json(capsys, *argv, code=0) -> dict:
    assert main([*argv, "--json"]) == code
    return json.loads(capsys.readouterr().out)


def test_replay_of_one_loop_is_that_loops_samples_and_frames(eight, capsys):
    path, doc = eight
    capsys.readouterr()
    for lp in doc["loops"]:
        report = _json(capsys, "replay", str(path), "--network-loop", lp["name"])
        trace = lp["_trace"]
        assert report["network_loop"] == lp["name"] and report["samples"] == len(trace.t)
        assert report["h_source"] == "recording" and report["h_s"] == trace.config.h
        assert report["ise"] == pytest.approx(_measured_ise(trace), rel=1e-12)
        # the loop's own frames only, decoded as the template's messages they carry: none refused, none missing
        assert report["frames"]["by_message"] == {"Control": len(trace.t), "Measurement": len(trace.t)}
        assert report["frames"]["invalid"] == {} and not any(report["frames"]["sequence_gaps"].values())
        assert report["delay_actual_ms"]["mean"] == pytest.approx(lp["delay_mean_s"] * 1e3, rel=1e-9)


def test_replay_of_the_whole_network_names_each_loops_frames(eight, capsys):
    path, doc = eight
    capsys.readouterr()
    report = _json(capsys, "replay", str(path))
    assert report["network_loop"] is None and report["network_loops"] == sorted(lp["name"] for lp in doc["loops"])
    for lp in doc["loops"]:
        n = len(lp["_trace"].t)
        assert report["frames"]["by_message"][f"Measurement_{lp['name']}"] == n
        assert report["frames"]["by_message"][f"Control_{lp['name']}"] == n
    # the loops' frames decode (E2E and sequence included); only the background frames are not the codec's
    assert set(report["frames"]["invalid"]) <= {"unknown_id"} and not any(report["frames"]["sequence_gaps"].values())
    assert main(["replay", str(path)]) == 0
    assert "--network-loop LOOP" in capsys.readouterr().out


def test_compare_of_each_loop_agrees_with_its_own_simulation(eight, capsys):
    path, doc = eight
    capsys.readouterr()
    for lp in doc["loops"]:
        cmp = _json(capsys, "compare", str(path), "--network-loop", lp["name"])
        trace = lp["_trace"]
        assert cmp["within_tolerance"], (lp["name"], cmp["verdict"])
        assert cmp["network_loop"] == lp["name"] and "recording's own tau_k" in cmp["delays_note"]
        for name in ("y", "u", "theta", "sampling", "delay"):
            assert cmp["summary"][name]["samples_over_tolerance"] == 0
        assert cmp["ise"]["emulation"] == pytest.approx(_measured_ise(trace), rel=1e-12)
        assert cmp["ise"]["simulation"] == pytest.approx(_measured_ise(trace), rel=1e-12)


def test_diagnose_of_one_loop_names_its_emergent_delay(tmp_path, capsys):
    """servo_270ms of the rate-monotonic three servos: its delay, emergent from the schedule and the bus, varies
    (mean 161 ms, std 37 ms at h = 270 ms): diagnose reads it from the loop's t_act and names a fractional delay,
    whose ISE change is the loop's own ISE against its nominal loop's."""
    net_file = ROOT / "networks" / "threeservos_rm.toml"
    path = tmp_path / "three.mcap"
    assert main(["network", str(net_file), "--record", str(path)]) == 0
    doc = run_network(read_network(net_file))
    lp = next(lp for lp in doc["loops"] if lp["name"] == "servo_270ms")
    capsys.readouterr()
    report = _json(capsys, "diagnose", str(path), "--network-loop", "servo_270ms")
    assert report["cause"] == "fractional_delay"
    low, high = report["interval"]["mean_s"]
    assert low <= lp["delay_mean_s"] <= high
    adding = report["causes"][0]["loop_ise"]["adding"]
    assert adding["ise_with"] == pytest.approx(lp["ise"], rel=1e-6)
    assert main(["diagnose", str(path)]) == 2
    assert "--network-loop LOOP" in capsys.readouterr().err


def test_a_network_loop_compared_in_the_networks_time_would_differ(eight):
    """The check above can fail: without the shift to the loop's own time, loop_3's samples are 1.4 ms off k h."""
    from canloop.recording.mcapfile import read_recording

    path, _doc = eight
    rec = read_recording(path, loop="loop_3")
    phase = rec.metadata["network_loop_phase_s"]
    assert phase > 1e-3
    h = rec.metadata["config"]["loop"]["h"]
    stamped = np.array([s["t_sample_s"] for s in rec.samples]) + phase
    assert np.all(np.abs(stamped - h * np.arange(stamped.size)) > 1e-3)


def test_a_recording_whose_delay_file_is_gone_is_compared_with_its_recorded_delays(tmp_path, capsys):
    trace = tmp_path / "tau.txt"
    trace.write_text("".join(f"{0.02 + 0.3 * abs(math.sin(k)):.6f}\n" for k in range(50)))
    rec = tmp_path / "run.mcap"
    assert main(["sim", "--delay", f"file:{trace}", "--record", str(rec)]) == 0
    capsys.readouterr()
    here = _json(capsys, "compare", str(rec))
    assert here["within_tolerance"] and here["delays_note"] is None
    trace.unlink()
    gone = _json(capsys, "compare", str(rec))
    assert gone["within_tolerance"] and str(trace) in gone["delays_note"]
    assert gone["ise"] == here["ise"]
    assert main(["compare", str(rec)]) == 0
    assert "the recording's own tau_k" in capsys.readouterr().out


@pytest.mark.parametrize("argv, words", [
    (["compare", "{net}"], "a network recording of 8 loops"),
    (["compare", "{net}", "--network-loop", "loop_9"], "no loop 'loop_9' in this network recording"),
    (["replay", "{net}", "--network-loop", "nope"], "no loop 'nope'"),
    (["compare", "{single}", "--network-loop", "loop_1"], "not a network recording"),
    (["replay", "{single}", "--network-loop", "loop_1"], "not a network recording"),
    (["diagnose", "{net}", "--network-loop", "nope"], "no loop 'nope'"),
    (["diagnose", "{single}", "--network-loop", "loop_1"], "not a network recording"),
    (["diagnose", "{csv}", "--network-loop", "loop_1"], "a CSV holds one loop"),
])
def test_bad_input_is_one_line_and_exit_2(eight, tmp_path, capsys, argv, words):
    single = tmp_path / "single.mcap"
    assert main(["sim", "--record", str(single)]) == 0
    capsys.readouterr()
    csv = tmp_path / "data.csv"
    csv.write_text("t,y,u\n" + "".join(f"{0.33 * k},{0.0},{1.0}\n" for k in range(60)))
    argv = [a.format(net=eight[0], single=single, csv=csv) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and words in err, err
