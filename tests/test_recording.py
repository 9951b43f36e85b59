"""canloop.recording.mcapfile: a recording reads back exactly; a killed or truncated one reads back up to its last
complete chunk and says so; a file that is not a recording is refused with the file's name."""

from __future__ import annotations

import base64
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import can
import pytest

from canloop.errors import InputError
from canloop.recording.mcapfile import (
    ACTUATION_TOPIC,
    FRAMES_TOPIC,
    SAMPLE_TOPIC,
    SCHEMAS,
    Recorder,
    read_recording,
)

T0_NS = 1_700_000_000_123_456_789  # an epoch reading for t = 0, as the real-process runtime would give

FRAMES = [
    # (t_ns after t0, id, extended, data, node, direction)
    (0, 0x110, False, bytes([0x12, 0x34, 0, 0, 0, 0, 0x80, 0x3F]), "recorder", "rx"),
    (1_500_000, 0x100, False, bytes(8), "recorder", "rx"),
    (330_000_001, 0x110, False, b"\x01", "sensor", "tx"),
    (331_999_999, 0x1ABCDEF0, True, b"\xde\xad\xbe\xef", "controller", "rx"),
    (660_000_000, 0x701, False, b"", "actuator", "rx"),
]


def _write_known(path: Path) -> dict:
    metadata = {
        "seed": 7,
        "config": {"model": 2, "delay": "rd100", "h": 0.33, "ise_window_s": [13.0, 38.0]},
        "bus": {"interface": "udp_multicast", "channel": "239.74.163.2", "options": {"hop_limit": 0}},
    }
    with Recorder(path, metadata, t0_ns=T0_NS) as rec:
        for t_ns, ident, ext, data, node, direction in FRAMES:
            msg = can.Message(arbitration_id=ident, is_extended_id=ext, data=data, timestamp=12.5)
            rec.frame(msg, t_ns / 1e9, node, direction=direction)
        # sample 0 in one call, sample 1 in three parts as three nodes would record it
        rec.sample({"k": 0, "t_sample_s": 0.0, "r": 1.0, "y": 0.0, "u": 0.25, "theta": [1.5, -0.75, 0.1],
                    "ise": 0.33, "tau_injected_s": 0.1, "t_actuation_s": 0.1003})
        rec.sample({"k": 1, "t_sample_s": 0.3301, "y": 0.125, "node": "sensor"})
        rec.sample({"k": 1, "t_sample_s": 0.3301, "r": 1.0, "u": -2.5, "theta": [1.0], "node": "controller"})
        rec.sample({"k": 1, "t_sample_s": 0.3301, "tau_injected_s": 0.2, "t_actuation_s": 0.5301,
                    "overrun": True, "node": "actuator"})
        rec.sample({"k": 2, "t_sample_s": 0.66, "r": 1.0, "y": float("nan"), "u": None})
        rec.event("actuator", "overrun", 0.5301, {"k": 1, "late_by_s": 0.002})
        rec.event("controller", "rejected", 0.7, {"reason": "crc", "id": 0x110})
        rec.record_metadata("nodes", {"sensor": {"pid": 101}})
        rec.record_metadata("nodes", {"actuator": {"pid": 103}})
    return metadata


def test_recording_reads_back_exactly(tmp_path):
    path = tmp_path / "known.mcap"
    metadata = _write_known(path)
    rec = read_recording(path)

    assert rec.recovered["complete"] is True
    assert rec.recovered["truncated_at_bytes"] is None
    assert rec.recovered["messages"] == 5 + 4 + 2 + 2  # frames, sample parts, actuation parts, events
    assert rec.topics[FRAMES_TOPIC] == 5
    assert rec.topics[SAMPLE_TOPIC] == 4  # k=0, k=1 sensor part, k=1 controller part, k=2
    assert rec.topics[ACTUATION_TOPIC] == 2
    assert rec.topics["/nodes/actuator/events"] == 1 and rec.topics["/nodes/controller/events"] == 1

    assert len(rec.frames) == len(FRAMES)
    for frame, (t_ns, ident, ext, data, node, direction) in zip(rec.frames, FRAMES):
        assert frame["log_time_ns"] == T0_NS + t_ns
        stamp = frame["header"]["stamp"]
        assert stamp["sec"] * 1_000_000_000 + stamp["nsec"] == T0_NS + t_ns
        assert frame["t_s"] == pytest.approx(t_ns / 1e9, abs=1e-9)
        assert (frame["id"], frame["is_extended"], frame["dlc"]) == (ident, ext, len(data))
        assert base64.b64decode(frame["data"]) == data
        assert (frame["node"], frame["direction"], frame["channel"]) == (node, direction, "239.74.163.2")
        assert frame["bus_timestamp_s"] == 12.5
    messages = rec.can_messages()
    assert [bytes(m.data) for m in messages] == [f[3] for f in FRAMES]
    assert [m.arbitration_id for m in messages] == [f[1] for f in FRAMES]

    assert [s["k"] for s in rec.samples] == [0, 1, 2]
    s0, s1, s2 = rec.samples
    assert s0["theta"] == [1.5, -0.75, 0.1] and s0["ise"] == 0.33 and s0["u"] == 0.25
    assert s0["actuation_delay_s"] == pytest.approx(0.1003)
    assert s0["actuation_error_s"] == pytest.approx(0.0003)
    assert s0["overrun"] is None
    # the three parts of sample 1 merged into one
    assert (s1["y"], s1["r"], s1["u"], s1["theta"]) == (0.125, 1.0, -2.5, [1.0])
    assert s1["tau_injected_s"] == 0.2 and s1["t_actuation_s"] == 0.5301 and s1["overrun"] is True
    assert s1["actuation_delay_s"] == pytest.approx(0.2) and s1["actuation_error_s"] == pytest.approx(0.0)
    assert s2["y"] is None and s2["u"] is None and s2["t_actuation_s"] is None  # NaN is stored as null

    assert [(e["node"], e["kind"], e["k"]) for e in rec.events] == [("actuator", "overrun", 1),
                                                                   ("controller", "rejected", None)]
    assert rec.events[1]["detail"] == {"reason": "crc", "id": 0x110}
    assert rec.events[0]["t_s"] == pytest.approx(0.5301)

    for key, value in metadata.items():
        assert rec.metadata[key] == value
    assert rec.metadata["nodes"] == {"sensor": {"pid": 101}, "actuator": {"pid": 103}}
    assert rec.metadata["timebase"]["t0_ns"] == T0_NS
    assert set(rec.metadata["versions"]) >= {"canloop", "python-can", "cantools", "mcap", "numpy"}
    assert rec.metadata["versions"]["python-can"] == can.__version__


def test_standard_mcap_tools_read_it_with_foxglove_shapes(tmp_path):
    """The file is ordinary MCAP (mcap's own indexed reader agrees), channels are JSON with jsonschema schemas,
    every time is a {sec, nsec} object equal to the message's log time."""
    from mcap.reader import make_reader

    path = tmp_path / "known.mcap"
    _write_known(path)
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary.statistics.message_count == 13
        assert {c.message_encoding for c in summary.channels.values()} == {"json"}
        assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
        assert {s.name for s in summary.schemas.values()} == set(SCHEMAS)
        compressions = {index.compression for index in summary.chunk_indexes}
        assert compressions == {"zstd"}
        for schema, channel, message in reader.iter_messages():
            payload = json.loads(message.data)
            stamp = payload["header"]["stamp"] if channel.topic == FRAMES_TOPIC else payload["stamp"]
            assert set(stamp) == {"sec", "nsec"} and 0 <= stamp["nsec"] < 1_000_000_000
            assert stamp["sec"] * 1_000_000_000 + stamp["nsec"] == message.log_time
            assert set(payload) <= set(json.loads(schema.data)["properties"])
    time_schema = SCHEMAS["canloop.LoopSample"]["properties"]["stamp"]
    assert set(time_schema["required"]) == {"sec", "nsec"}


def test_sample_log_time_is_the_sampling_instant_and_actuation_the_actuation_instant(tmp_path):
    from mcap.reader import make_reader

    path = tmp_path / "times.mcap"
    with Recorder(path, {}, t0_ns=5_000_000_000) as rec:
        rec.sample({"k": 3, "t_sample_s": 0.99, "y": 1.0, "tau_injected_s": 0.1, "t_actuation_s": 1.0905})
        rec.sample({"k": 4, "t_sample_s": 1.32, "tau_injected_s": 0.1})  # never actuated
    with open(path, "rb") as stream:
        times = {(c.topic, json.loads(m.data)["k"]): m.log_time for _, c, m in make_reader(stream).iter_messages()}
    assert times[(SAMPLE_TOPIC, 3)] == 5_990_000_000
    assert times[(ACTUATION_TOPIC, 3)] == 6_090_500_000
    assert times[(ACTUATION_TOPIC, 4)] == 6_320_000_000


def test_sample_refuses_unknown_fields_and_missing_keys(tmp_path):
    with Recorder(tmp_path / "x.mcap", {}) as rec:
        with pytest.raises(ValueError, match="unknown field"):
            rec.sample({"k": 0, "t_sample_s": 0.0, "yy": 1.0})
        with pytest.raises(ValueError, match="required"):
            rec.sample({"k": 0, "y": 1.0})
        with pytest.raises(ValueError, match="kind"):
            rec.event("sensor", "Bad Kind", None)


def _chunk_offsets(path: Path) -> list[tuple[int, int]]:
    """(offset, end) of each chunk record, read from mcap's own summary index (independent of our scanner)."""
    from mcap.reader import make_reader

    with open(path, "rb") as stream:
        indexes = make_reader(stream).get_summary().chunk_indexes
    return [(ix.chunk_start_offset, ix.chunk_start_offset + ix.chunk_length) for ix in indexes]


def test_truncated_file_recovers_every_complete_chunk(tmp_path):
    full = tmp_path / "full.mcap"
    with Recorder(full, {"seed": 1}) as rec:
        for k in range(12):
            rec.sample({"k": k, "t_sample_s": 0.33 * k, "r": 1.0, "y": k / 10})
            if k % 3 == 2:
                rec.flush()  # chunks of samples {0,1,2}, {3,4,5}, ...
    chunks = _chunk_offsets(full)
    assert len(chunks) == 4
    data = full.read_bytes()
    cuts = [
        (chunks[0][0] + 1, 0),  # inside the first chunk: nothing but metadata
        (chunks[1][0] - 1, 3),  # just after the first chunk (inside its message index)
        (chunks[2][0] + 40, 6),  # in the middle of the third chunk
        (chunks[3][1] - 1, 9),  # one byte short of the last chunk
        (chunks[3][1] + 5, 12),  # all chunks, no footer
    ]
    for cut, samples in cuts:
        cut_path = tmp_path / f"cut{cut}.mcap"
        cut_path.write_bytes(data[:cut])
        rec = read_recording(cut_path)
        assert [s["k"] for s in rec.samples] == list(range(samples)), cut
        assert [s["y"] for s in rec.samples] == [k / 10 for k in range(samples)]
        assert rec.recovered["complete"] is False
        assert rec.recovered["messages"] == samples
        assert rec.recovered["chunks"] == samples // 3
        assert 0 < rec.recovered["truncated_at_bytes"] <= cut
        assert rec.metadata["seed"] == 1  # written before the data, outside chunks


def test_corrupted_chunk_stops_the_reader_there(tmp_path):
    path = tmp_path / "c.mcap"
    with Recorder(path, {}) as rec:
        for k in range(6):
            rec.sample({"k": k, "t_sample_s": 0.1 * k, "y": 1.0})
            if k % 3 == 2:
                rec.flush()
    (c0, _), (c1, c1_end) = _chunk_offsets(path)
    data = bytearray(path.read_bytes())
    data[c1_end - 3] ^= 0xFF  # inside the second chunk's compressed payload
    path.write_bytes(bytes(data))
    rec = read_recording(path)
    assert [s["k"] for s in rec.samples] == [0, 1, 2]
    assert rec.recovered["complete"] is False and rec.recovered["truncated_at_bytes"] == c1


_KILLED_WRITER = textwrap.dedent(
    """
    import sys, time
    from canloop.recording.mcapfile import Recorder
    rec = Recorder(sys.argv[1], {"seed": 3}, chunk_span_s=0.05)
    k = 0
    while True:
        rec.sample({"k": k, "t_sample_s": k * 0.001, "r": 1.0, "y": k * 0.5, "u": -k * 1.0})
        print(k, flush=True)
        k += 1
        time.sleep(0.0005)
    """
)


def test_writer_killed_with_sigkill_leaves_its_complete_chunks_readable(tmp_path):
    path = tmp_path / "killed.mcap"
    child = subprocess.Popen([sys.executable, "-c", _KILLED_WRITER, str(path)], stdout=subprocess.PIPE, text=True)
    last = -1
    try:
        for line in child.stdout:
            last = int(line)
            if last >= 400:  # about 0.3 s of writing, several 0.05 s chunks
                break
    finally:
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=10)
    assert child.returncode == -signal.SIGKILL

    rec = read_recording(path)
    assert rec.recovered["complete"] is False
    assert rec.recovered["truncated_at_bytes"] is not None
    assert rec.recovered["truncated_at_bytes"] <= path.stat().st_size
    recovered = [s["k"] for s in rec.samples]
    # a contiguous prefix, most of what was written: at most ~one 0.05 s chunk (plus the kill latency) lost
    assert recovered == list(range(len(recovered)))
    assert len(recovered) >= 200
    assert len(recovered) <= last + 5  # no more than the child had written when it died
    assert all(s["y"] == s["k"] * 0.5 and s["u"] == -s["k"] * 1.0 for s in rec.samples)
    assert rec.metadata["seed"] == 3


@pytest.mark.parametrize(
    "content, expected",
    [(None, "no such file"), (b"", "empty"), (b"(0.0) vcan0 123#00\n", "not an MCAP"),
     (b"\x89MC", "not an MCAP")],
)
def test_not_a_recording_is_an_input_error_naming_the_file(tmp_path, content, expected):
    path = tmp_path / "input.mcap"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(InputError, match=expected) as info:
        read_recording(path)
    assert str(path) in str(info.value)
    assert "\n" not in str(info.value)


def test_magic_only_file_is_an_empty_truncated_recording(tmp_path):
    path = tmp_path / "magic.mcap"
    path.write_bytes(b"\x89MCAP0\r\n")
    rec = read_recording(path)
    assert rec.samples == [] and rec.frames == []
    assert rec.recovered == {"complete": False, "messages": 0, "truncated_at_bytes": 8, "chunks": 0, "bytes": 8}


def test_non_finite_theta_entries_become_null(tmp_path):
    path = tmp_path / "nan.mcap"
    with Recorder(path, {}) as rec:
        rec.sample({"k": 0, "t_sample_s": 0.0, "theta": [1.0, math.inf, -2.0]})
    assert read_recording(path).samples[0]["theta"] == [1.0, None, -2.0]


def test_a_backlogged_frame_keeps_its_kernel_timestamp_and_a_foreign_clock_does_not():
    """The recorder stamps a frame with its bus timestamp (the kernel's receive time) even when it reads it seconds
    late (a backlog, as in the emulated test guest, reordered the recording when a second was the limit); a
    timestamp of another clock, or from the future, gives way to the receive instant."""
    import can

    from canloop.realtime.recorder import frame_time

    class Clock:
        speed = 2.0

        def now(self):
            return 30.0

    t0_wall_ns = 1_700_000_000 * 10**9
    at = lambda t_s: can.Message(timestamp=(t0_wall_ns + t_s / Clock.speed * 1e9) / 1e9)  # noqa: E731
    assert frame_time(at(25.0), Clock(), t0_wall_ns) == pytest.approx(25.0, abs=1e-6)  # 2.5 s of wall behind
    assert frame_time(at(30.5), Clock(), t0_wall_ns) == pytest.approx(30.5, abs=1e-6)
    assert frame_time(at(40.0), Clock(), t0_wall_ns) == 30.0  # 5 s ahead: not this clock
    assert frame_time(can.Message(timestamp=12345.6), Clock(), t0_wall_ns) == 30.0  # seconds since boot
    assert frame_time(can.Message(timestamp=0.0), Clock(), t0_wall_ns) == 30.0
