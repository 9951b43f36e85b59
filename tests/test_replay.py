"""canloop replay: every number of the JSON report against values worked out by hand from a synthetic
recording; the candump export read back by python-can and decoded by cantools; the bus replay received in order
at its recorded spacing; bad inputs refused with one line and exit code 2, nothing written."""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
from pathlib import Path

import can
import numpy as np
import pytest
from harness import canloop

from canloop.cli import app as cli
from canloop.busconf.codec import DBC_PATH, FrameCodec
from canloop.recording.mcapfile import Recorder

T0_NS = 1_700_000_000_000_000_000
H = 0.5
OFFSET = 0.010  # a constant start-up offset of every sampling instant: not jitter
D_MS = [0, 1, -2, 0, 3, 0, 0, -1]  # jitter of t_k around k h + OFFSET, ms
Y = [0.0, 0.5, 0.8, 0.9, 1.2, 1.0, 0.7, 1.1]  # r = 1 throughout
TAU = {0: 0.1, 1: 0.2, 2: 0.15, 3: 0.05, 4: 0.3, 7: 0.2}  # actuated samples; 5 and 6 never actuated
ERR = {0: 0.0005, 1: 0.001, 2: -0.0003, 3: 0.002, 4: 0.0002, 7: 0.0004}  # t_act - (t_k + tau_k)


def t_sample(k: int) -> float:
    return k * H + OFFSET + D_MS[k] / 1000


def _run(argv: list[str], capsys) -> tuple[int, str, str]:
    code = cli.main(argv)
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture
def synthetic(tmp_path) -> Path:
    """8 samples: measurement k=5 lost on the bus (no u), control k=6 lost (never actuated); a duplicated
    measurement frame; a forged control frame; node events of every counted kind."""
    path = tmp_path / "synthetic.mcap"
    codec = FrameCodec()
    metadata = {"seed": 11, "config": {"model": 2, "delay": "rd100", "h": H, "ise_window_s": [1.0, 3.0]},
                "bus": {"interface": "virtual", "channel": "vcan0"}}
    with Recorder(path, metadata, t0_ns=T0_NS) as rec:
        def frame(msg: can.Message, t_s: float) -> None:
            rec.frame(msg, t_s)

        for k in range(8):
            t = t_sample(k)
            if k != 5:
                measurement = codec.encode("Measurement", {"k": k, "y": Y[k]})
                frame(measurement, t + 0.0002)
                if k == 3:
                    frame(measurement, t + 0.0003)  # the same frame again
            rec.sample({"k": k, "t_sample_s": t, "y": Y[k], "node": "sensor"})
            if k != 5:
                part = {"k": k, "t_sample_s": t, "r": 1.0, "u": 2.0 - Y[k], "theta": [1.7, -0.85, 0.02, 0.11, 0.02]}
                if k == 7:
                    part["ise"] = 0.123
                rec.sample({**part, "node": "controller"})
                if k != 6:
                    frame(codec.encode("Control", {"k": k, "u": 2.0 - Y[k]}), t + 0.0015)
            if k in TAU:
                rec.sample({"k": k, "t_sample_s": t, "tau_injected_s": TAU[k],
                            "t_actuation_s": t + TAU[k] + ERR[k], "overrun": k == 4, "node": "actuator"})
        forged = can.Message(arbitration_id=0x100, is_extended_id=False, data=bytes(range(8)))
        frame(forged, 3.2)
        rec.event("controller", "rejected", 1.5103, {"reason": "duplicate", "k": 3})
        rec.event("actuator", "rejected", 3.2001, {"reason": "crc_mismatch"})
        rec.event("actuator", "overrun", 2.3, {"k": 4})
        rec.event("actuator", "overrun", 2.4, {})
        rec.event("actuator", "watchdog_trip", 3.3, {"periods": 3})
        rec.event("actuator", "late_frame", 3.4, {"k": 6})
        rec.event("sensor", "restart", 3.45, {"pid": 4242})
    return path


def test_replay_json_numbers_match_the_hand_computation(synthetic, capsys):
    code, out, err = _run(["replay", str(synthetic), "--json"], capsys)
    assert code == 0, err
    report = json.loads(out)

    # ISE: h * sum of e^2 over the instants in [1, 3]: t_2..t_5 = 1.008, 1.51, 2.013, 2.51 (t_6 = 3.01 is out),
    # e = 0.2, 0.1, -0.2, 0.0  ->  0.5 * (0.04 + 0.01 + 0.04 + 0) = 0.045
    assert report["ise"] == pytest.approx(0.045, abs=1e-12)
    assert report["ise_window_s"] == [1.0, 3.0] and report["ise_window_source"] == "recording"
    assert report["h_s"] == H
    assert report["ise_recorded"] == 0.123
    assert report["samples"] == 8

    # |t_act - (t_k + tau_k)| in ms: 0.5, 1.0, 0.3, 2.0, 0.2, 0.4 -> sorted 0.2 0.3 0.4 0.5 1.0 2.0
    err_stats = report["actuation_error_ms"]
    assert err_stats["median"] == pytest.approx(0.45, abs=1e-9)
    assert err_stats["p99"] == pytest.approx(1.0 + 0.95 * (2.0 - 1.0), abs=1e-9)  # rank 0.99 * 5 = 4.95
    assert err_stats["max"] == pytest.approx(2.0, abs=1e-9)

    # jitter |t_k - k h - median(t_k - k h)| in ms: 0 1 2 0 3 0 0 1 (the 10 ms offset removed)
    jitter = report["sampling_jitter_ms"]
    assert jitter["median"] == pytest.approx(0.5, abs=1e-9)
    assert jitter["p99"] == pytest.approx(2.0 + 0.93 * (3.0 - 2.0), abs=1e-9)  # rank 0.99 * 7 = 6.93
    assert jitter["max"] == pytest.approx(3.0, abs=1e-9)

    injected_ms = [TAU[k] * 1000 for k in sorted(TAU)]
    actual_ms = [(TAU[k] + ERR[k]) * 1000 for k in sorted(TAU)]
    assert report["delay_injected_ms"]["mean"] == pytest.approx(statistics.mean(injected_ms), abs=1e-9)
    assert report["delay_injected_ms"]["std"] == pytest.approx(statistics.pstdev(injected_ms), abs=1e-9)
    assert report["delay_actual_ms"]["mean"] == pytest.approx(statistics.mean(actual_ms), abs=1e-9)
    assert report["delay_actual_ms"]["std"] == pytest.approx(statistics.pstdev(actual_ms), abs=1e-9)

    frames = report["frames"]
    assert frames["total"] == 7 + 1 + 6 + 1  # measurements (one twice), controls, the forgery
    assert frames["by_message"] == {"Control": 7, "Measurement": 8}
    assert frames["lost"] == 2 and frames["lost_measurement"] == 1 and frames["lost_control"] == 1
    assert frames["rejected"] == 2
    assert frames["invalid"] == {"crc_mismatch": 1, "duplicate": 1}
    assert frames["sequence_gaps"] == {"Control": 2, "Measurement": 1}  # Control 4 -> 7, Measurement 4 -> 6

    assert report["overruns"] == 2  # k = 4 (flag and event: once) and one event without k
    assert report["faults"] == {"watchdog_trips": 1, "late_frames": 1, "rejected_frames": 2, "restarts": 1}
    assert report["events"]["actuator"] == {"rejected": 1, "overrun": 2, "watchdog_trip": 1, "late_frame": 1}
    assert report["recovered"]["complete"] is True and report["recovered"]["truncated_at_bytes"] is None
    assert report["metadata"]["seed"] == 11


def test_replay_of_a_truncated_recording_says_what_it_recovered(synthetic, tmp_path, capsys):
    data = synthetic.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) - 200])  # the summary and footer gone, the data chunk intact
    code, out, err = _run(["replay", str(cut), "--json"], capsys)
    assert code == 0, err
    report = json.loads(out)
    assert report["recovered"]["complete"] is False
    assert report["recovered"]["truncated_at_bytes"] <= len(data) - 200
    assert report["samples"] == 8 and report["ise"] == pytest.approx(0.045, abs=1e-12)

    code, out, err = _run(["replay", str(cut)], capsys)
    assert code == 0 and "TRUNCATED at byte" in out


def test_candump_export_reads_back_with_python_can_and_cantools(synthetic, tmp_path, capsys):
    from canloop.recording.mcapfile import read_recording

    out_log = tmp_path / "out.log"
    code, _, err = _run(["replay", str(synthetic), "--candump", str(out_log)], capsys)
    assert code == 0, err
    recorded = read_recording(synthetic).frames
    with can.LogReader(out_log) as reader:
        exported = list(reader)
    assert len(exported) == len(recorded) == 15
    for msg, frame in zip(exported, recorded):
        assert msg.arbitration_id == frame["id"]
        assert msg.is_extended_id == frame["is_extended"]
        assert msg.channel == "vcan0"
        assert msg.timestamp == pytest.approx((frame["log_time_ns"] // 1000) / 1e6, abs=1e-7)
        import base64

        assert bytes(msg.data) == base64.b64decode(frame["data"])
    assert list(tmp_path.glob(".out.log.*")) == []  # no temporary file left beside it

    decoded = subprocess.run([sys.executable, "-m", "cantools", "decode", str(DBC_PATH)], input=out_log.read_text(),
                             capture_output=True, text=True, timeout=60)
    assert decoded.returncode == 0, decoded.stderr
    assert decoded.stdout.count("Measurement(") == 8
    assert decoded.stdout.count("Control(") == 7
    assert "y: 1.2" in decoded.stdout  # Measurement k = 4, exactly representable in single precision


def test_a_write_that_fails_half_way_leaves_nothing_behind(synthetic, tmp_path, monkeypatch, capsys):
    from canloop.analysis import replay
    from canloop.recording.mcapfile import read_recording

    target = tmp_path / "half.log"
    lines = replay.candump_lines(read_recording(synthetic).frames)

    def write_then_fail(stream):
        stream.writelines(lines[:5])
        stream.flush()
        raise OSError(28, "No space left on device")

    with pytest.raises(OSError):
        replay._write_atomically(target, write_then_fail)
    assert list(tmp_path.iterdir()) == [synthetic]

    target.write_text("previous export\n")  # an older export stays whole when a new one fails
    with pytest.raises(OSError):
        replay._write_atomically(target, write_then_fail)
    assert target.read_text() == "previous export\n"


def test_to_bus_replays_in_order_at_the_recorded_spacing(tmp_path, capsys):
    path = tmp_path / "spacing.mcap"
    offsets_s = [0.0, 0.05, 0.10, 0.20, 0.30]
    with Recorder(path, {}, t0_ns=T0_NS) as rec:
        for i, offset in enumerate(offsets_s):
            rec.frame(can.Message(arbitration_id=0x110 + i, is_extended_id=False, data=bytes([i] * 8)), 2.0 + offset)
    for speed in (1.0, 2.0):
        receiver = can.Bus(interface="virtual", channel="replay-test", receive_own_messages=False)
        try:
            code, out, err = _run(["replay", str(path), "--to-bus", "virtual:replay-test", "--speed", str(speed),
                                   "--json"], capsys)
            assert code == 0, err
            assert json.loads(out)["to_bus"]["frames_sent"] == 5
            received = []
            while (msg := receiver.recv(timeout=0.5)) is not None:
                received.append(msg)
        finally:
            receiver.shutdown()
        assert [m.arbitration_id for m in received] == [0x110 + i for i in range(5)]
        assert [bytes(m.data) for m in received] == [bytes([i] * 8) for i in range(5)]
        for msg, offset in zip(received, offsets_s):
            elapsed = msg.timestamp - received[0].timestamp
            # never early: each frame waits for its recorded instant (how late a loaded machine lets it be is a
            # figure of the timing benchmark, not a bound a test can hold on a shared machine)
            assert elapsed >= offset / speed - 0.002, (speed, offset, elapsed)


@pytest.mark.parametrize("content", [None, b"", b"not an mcap at all\n"])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path, capsys, content):
    path = tmp_path / "in.mcap"
    if content is not None:
        path.write_bytes(content)
    out_log = tmp_path / "out.log"
    plots = tmp_path / "plots"
    code, out, err = _run(["replay", str(path), "--candump", str(out_log), "--plots", str(plots)], capsys)
    assert code == 2
    assert out == ""
    assert err.count("\n") == 1 and err.startswith("canloop replay: error: ") and str(path) in err
    assert "Traceback" not in err
    assert not out_log.exists() and not plots.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ([] if content is None else ["in.mcap"])


def test_bad_input_through_the_installed_command_has_no_traceback(tmp_path):
    path = tmp_path / "empty.mcap"
    path.write_bytes(b"")
    done = canloop("replay", path, "--json", timeout=60)
    assert done.returncode == 2
    assert done.stdout == ""
    assert done.stderr.strip().splitlines() == [f"canloop replay: error: {path}: file is empty (expected an MCAP "
                                                "recording)"]


def test_mcap_that_is_not_a_canloop_recording_is_refused(tmp_path, capsys):
    from mcap.writer import Writer

    path = tmp_path / "other.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start()
        channel = writer.register_channel("/other", "json", 0)
        writer.add_message(channel, log_time=1, data=b"{}", publish_time=1)
        writer.finish()
    code, _, err = _run(["replay", str(path)], capsys)
    assert code == 2 and "not a canloop recording" in err


def test_output_folder_missing_is_refused_before_any_work(synthetic, tmp_path, capsys):
    target = tmp_path / "no" / "such" / "out.log"
    code, _, err = _run(["replay", str(synthetic), "--candump", str(target)], capsys)
    assert code == 2 and "does not exist" in err and not target.parent.exists()


def test_plots_show_the_recorded_signals_and_delays(synthetic, tmp_path, capsys, saved_figures):
    plots = tmp_path / "figs"
    code, out, err = _run(["replay", str(synthetic), "--plots", str(plots), "--json"], capsys)
    assert code == 0, err
    written = sorted(Path(p).name for p in json.loads(out)["plots"])
    assert written == ["replay_delays.png", "replay_signals.png"]
    for name in written:
        saved_figures.assert_drawn(plots / name)
    assert sorted(p.name for p in plots.iterdir()) == written  # no temporary files left
    # the figures' data are the synthetic recording's, worked out by hand (NaN where a sample has no value)
    nan = float("nan")
    ax_y, ax_u = saved_figures["replay_signals.png"].axes
    t = [t_sample(k) for k in range(8)]
    for ax, label, expected in ((ax_y, "r", [1.0 if k != 5 else nan for k in range(8)]), (ax_y, "y", Y),
                                (ax_u, "u", [2.0 - Y[k] if k != 5 else nan for k in range(8)])):
        x, y = saved_figures.line(ax, label)
        np.testing.assert_allclose(x, t, rtol=0, atol=1e-9)
        np.testing.assert_allclose(y, expected, rtol=0, atol=1e-6)  # y travels as float32
    assert (ax_y.get_ylabel(), ax_u.get_ylabel(), ax_u.get_xlabel()) == ("output", "control u", "experiment time (s)")
    (ax_d,) = saved_figures["replay_delays.png"].axes
    k_axis, injected = saved_figures.line(ax_d, "injected tau_k")
    np.testing.assert_array_equal(k_axis, range(8))
    np.testing.assert_allclose(injected, [TAU[k] * 1e3 if k in TAU else nan for k in range(8)], atol=1e-9)
    actual = saved_figures.line(ax_d, "actual t_act - t_k")[1]
    np.testing.assert_allclose(actual, [(TAU[k] + ERR[k]) * 1e3 if k in TAU else nan for k in range(8)], atol=1e-6)
    assert (ax_d.get_xlabel(), ax_d.get_ylabel()) == ("sample k", "sampling-to-actuation delay (ms)")


def test_human_output_names_the_figures(synthetic, capsys):
    code, out, _ = _run(["replay", str(synthetic)], capsys)
    assert code == 0
    assert "ISE         0.0450 over t = 1..3 s" in out
    assert "15 recorded, 2 lost (1 measurement, 1 control), 2 rejected" in out


def test_replay_of_a_simulated_run_agrees_with_the_simulation(tmp_path, capsys):
    """The virtual-time simulation scores its own run; replay, from the recording alone, must agree."""
    from canloop.config.experiment import ExperimentConfig
    from canloop.recording.mcapfile import record_trace
    from canloop.sim.loop import simulate

    trace = simulate(ExperimentConfig(model=2, delay="rd100", seed=3))
    path = record_trace(trace, tmp_path / "sim.mcap")
    code, out, err = _run(["replay", str(path), "--json"], capsys)
    assert code == 0, err
    report = json.loads(out)
    assert report["samples"] == trace.t.size
    # the recording has the measured y (single precision, as the frame carries it); the simulation scored the
    # plant's true output: equal to the frame's rounding, and exactly h * sum (r - y)^2 over [13, 38] of what
    # was measured
    inside = (trace.t >= 13.0 - 1e-9) & (trace.t <= 38.0 + 1e-9)
    measured_ise = 0.33 * float(np.sum((trace.r[inside] - trace.y[inside]) ** 2))
    assert report["ise"] == pytest.approx(measured_ise, rel=1e-12)
    assert report["ise"] == pytest.approx(trace.ise_sampled, rel=1e-6)
    assert report["h_source"] == "recording" and report["ise_window_s"] == [13.0, 38.0]
    tau_actual_ms = (trace.t_act - trace.t) * 1000
    assert report["delay_actual_ms"]["mean"] == pytest.approx(float(np.nanmean(tau_actual_ms)), rel=1e-9)
    assert report["delay_injected_ms"]["std"] == pytest.approx(float(np.std(trace.tau_injected)) * 1000, rel=1e-9)
    assert report["sampling_jitter_ms"]["max"] == pytest.approx(0.0, abs=1e-6)  # virtual time: t_k = k h exactly


@pytest.mark.parametrize("key, value", [("ise_window_s", "[13.0, 38.0"), ("ise_window_s", [13.0]),
                                        ("ise_window_s", [38.0, 13.0]), ("h", "fast"), ("h", -0.33)])
def test_recording_whose_config_metadata_is_damaged_is_refused_in_one_line(tmp_path, capsys, key, value):
    """A damaged config entry (found by the MCAP fuzz test: one flipped bit turned the ISE window's JSON into a
    string) is a bad input, named by key, not a traceback."""
    path = tmp_path / "damaged.mcap"
    config = {"model": 2, "delay": "rd100", "h": H, "ise_window_s": [1.0, 3.0], key: value}
    with Recorder(path, {"seed": 0, "config": config}, t0_ns=T0_NS) as rec:
        rec.sample({"k": 0, "t_sample_s": 0.0, "r": 1.0, "y": 0.0, "u": 0.0, "node": "controller"})
    code, out, err = _run(["replay", str(path), "--json"], capsys)
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and key in err and "damaged.mcap" in err
