"""The recorder's records, end to end: a scripted recorder session (frames heard on a bus, node records over the
record channel, out of order) and a virtual-time recording write the messages pinned here.

The session's messages are pinned to the byte: they hold only the literal frames and records below and Python's
own arithmetic on them, nothing numpy or scipy computed, so their bytes are the same wherever the tests run. The
virtual-time recording holds a simulation's floats, whose last bits move with the numpy and scipy that pip
resolves (its SHA-256 was f02e5d6... where it was pinned and is 907bc2d... with numpy 2.4.6 and scipy 1.17.1, from
the same code), so it is pinned by what it means: topics, schemas, field names, counts, log times, and every
value to 1e-9.

The pins were taken before the record interface became one Protocol and the recorder a ``can.Listener`` under a
``can.Notifier`` (issue 15): the same frames and records must give the same recording content.
"""

from __future__ import annotations

import hashlib
import json
import queue
import threading
import time

import can
import pytest

from canloop.recording.mcapfile import raw_messages

T0_WALL_NS = 1_700_000_000_123_456_789
NOW_S = 10.0  # the experiment time the scripted session is at


class QueuedBus(can.BusABC):
    """A bus that hands over the frames queued in it (an exception object in the queue is raised by ``recv``,
    as a malformed datagram is on the fallback bus) and keeps what is sent."""

    def __init__(self, frames=()):
        super().__init__(channel="queued")
        self.queue: queue.Queue = queue.Queue()
        for frame in frames:
            self.queue.put(frame)
        self.sent: list[can.Message] = []

    def _recv_internal(self, timeout):
        try:
            item = self.queue.get(timeout=timeout) if timeout else self.queue.get_nowait()
        except queue.Empty:
            return None, False
        if isinstance(item, Exception):
            raise item
        return item, False

    def send(self, msg, timeout=None):
        self.sent.append(msg)


class StillClock:
    """Experiment time standing at :data:`NOW_S` (the recorder reads ``now`` and ``speed``)."""

    speed = 2.0

    def now(self) -> float:
        return NOW_S


def heard_frames() -> list:
    """Frames as the recorder's bus hands them over: bus timestamps near NOW_S (trusted), one a timestamp of
    another clock (seconds since boot: replaced by the receive instant), one a malformed datagram."""
    stamp = lambda t_s: (T0_WALL_NS + t_s / StillClock.speed * 1e9) / 1e9  # noqa: E731
    return [
        can.Message(arbitration_id=0x110, data=bytes([1, 2, 3, 4, 5, 6, 7, 8]), timestamp=stamp(9.25), channel="vcan0"),
        can.Message(arbitration_id=0x100, data=bytes(8), timestamp=stamp(9.5)),
        ValueError("a datagram that is not a CAN frame"),
        can.Message(arbitration_id=0x1ABCDEF0, is_extended_id=True, data=b"\xde\xad", timestamp=stamp(9.75)),
        can.Message(arbitration_id=0x701, data=b"\x05", timestamp=12345.678),
        can.Message(arbitration_id=0x080, is_error_frame=True, dlc=8, data=bytes(8), timestamp=stamp(9.9)),
    ]


NODE_RECORDS = [
    {"type": "sample", "sample": {"k": 29, "t_sample_s": 9.57, "u": 0.5, "r": 1.0, "theta": [1.5, -0.25],
                                  "ise": 0.125, "node": "controller"}},
    {"type": "sample", "sample": {"k": 29, "t_sample_s": 9.57, "tau_injected_s": 0.1, "t_actuation_s": 9.6705,
                                  "overrun": False, "node": "actuator"}},
    {"type": "sample", "sample": {"k": 29, "t_sample_s": 9.5700125, "y": 0.75, "node": "sensor"}},
    {"type": "event", "node": "actuator", "kind": "overrun", "t_s": 9.8, "detail": {"k": 29, "late_by_s": 0.01}},
    {"type": "event", "node": "controller", "kind": "rejected", "t_s": None, "detail": {"reason": "crc"}},
    {"type": "nonsense"},
    {"type": "sample", "sample": {"k": 30, "t_sample_s": 9.9, "u": -0.5, "node": "controller"}},  # no sensor part
]


def scripted_session(path) -> dict:
    """A recorder session as the recorder process runs one, on a queued bus and a still clock; its counts."""
    from canloop.realtime.drivers import POLL_WALL_S
    from canloop.realtime.recorder import FrameListener, RecordAssembler
    from canloop.recording.mcapfile import Recorder

    bus = QueuedBus(heard_frames())
    recorder = Recorder(path, {"seed": 3, "bus": {"interface": "virtual", "channel": "queued"}}, t0_ns=T0_WALL_NS,
                        default_channel="queued")
    assembler = RecordAssembler(recorder)
    assembler.event("recorder", "start", NOW_S - 1.0, {"pid": 1})
    frames = FrameListener(bus, assembler, StillClock(), T0_WALL_NS)
    notifier = can.Notifier(bus, [frames], timeout=POLL_WALL_S)
    deadline = time.monotonic() + 30.0
    while not bus.queue.empty() and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.1)  # the frame taken last is recorded
    notifier.stop()
    for record in NODE_RECORDS:
        assembler.handle(json.dumps(record).encode())
    tx = can.Message(arbitration_id=0x704, data=b"\x01\x00", timestamp=0.0)
    assembler.frame(tx, NOW_S, node="recorder", direction="tx")
    assembler.event("recorder", "stop", NOW_S, {**assembler.counts, "bus_errors": frames.errors})
    assembler.close()
    bus.shutdown()
    return {**assembler.counts, "bus_errors": frames.errors}


def digest(path) -> tuple[int, str]:
    """How many messages a recording holds and a SHA-256 of all of them (topic, schema, log time, bytes)."""
    h = hashlib.sha256()
    messages = raw_messages(path)
    for topic, schema, schema_data, log_time_ns, data in messages:
        h.update(f"{topic}\0{schema}\0{log_time_ns}\0".encode() + hashlib.sha256(schema_data).digest() + data)
    return len(messages), h.hexdigest()


def test_a_recorder_session_writes_the_pinned_messages(tmp_path):
    path = tmp_path / "session.mcap"
    counts = scripted_session(path)
    assert counts == {"samples": 4, "events": 4, "frames": 6, "bad_records": 1, "bus_errors": 1}
    from canloop.recording.mcapfile import read_recording

    rec = read_recording(path)
    assert [f["t_s"] for f in rec.frames] == pytest.approx([9.25, 9.5, 9.75, 9.9, NOW_S, NOW_S], abs=1e-6)
    assert [(f["id"], f["direction"]) for f in rec.frames[-2:]] == [(0x701, "rx"), (0x704, "tx")]
    assert {s["k"]: s["t_sample_s"] for s in rec.samples} == {29: 9.5700125, 30: 9.9}
    assert digest(path) == (14, "3971755a0727cfaa721259a0fdc30a2c50ea369b9560e7889286afe55d68c40c")


#: The virtual-time recording of ExperimentConfig(delay="rd100", duration_s=3.0, seed=5) (model 2, the paper's
#: loop): per sample k, y(k), u(k), theta(k) (eq. 21 order) and the injected delay tau_k (rd100's draw), to 12
#: significant digits. theta(0) is the nominal plant's exact model at tau = 0 (eq. 10, b_3 = 0).
VIRTUAL_TIME_SAMPLES = [
    (0, 0.0, 1.56642714723, (1.69934626142, -0.847893704088, 0.0763264947200, 0.0722209479455, 0.0),
     0.276680238192),
    (1, 0.00330935185775, 1.45447867201, (1.69934626142, -0.847893704088, 0.00240793447773, 0.0722209479455, 0.0),
     0.120885537065),
    (2, 0.155656784773, 1.07891041126, (1.69939098089, -0.847893704088, 0.00248612960590, 0.0933881685970, 0.0),
     0.0731613017022),
    (3, 0.461162090302, 0.385857856723,
     (1.70311740243, -0.847812889885, 0.00246031646977, 0.0935441026125, 0.0382520708768), 0.0711182294951),
    (4, 0.780152022839, 1.11253344982,
     (1.63477381438, -0.880924916665, 0.00277121024157, 0.0936519826536, 0.0435422595984), 0.194679603093),
    (5, 1.00404095650, 0.911218562334,
     (1.64982075044, -0.805632910110, 0.00613088026650, 0.0903673007751, 0.0389470759486), 0.241855782427),
    (6, 1.19082617760, 0.420632132733,
     (1.63130027912, -0.739526331176, 0.00255703625366, 0.0978296745306, 0.0332001364672), 0.199906133907),
    (7, 1.30932593346, 0.689636705279,
     (1.66149106372, -0.783814932852, 0.00346429688150, 0.0984054149671, 0.0280327809506), 0.290531781842),
    (8, 1.29092872143, 1.19663282829,
     (1.68703156526, -0.819180562482, 0.00201548095598, 0.101238769139, 0.0238185271727), 0.325868375248),
    (9, 1.17101204395, 1.47814053580,
     (1.70531953893, -0.842600822846, 0.000706803199512, 0.101311235063, 0.0229874056521), 0.254612397612),
]

#: Each channel of a virtual-time recording: its topic, schema name and the schema's fields with their JSON types.
VIRTUAL_TIME_CHANNELS = {
    "/loop/sample": ("canloop.LoopSample", {
        "stamp": "object", "k": "integer", "t_sample_s": "number", "r": ["number", "null"],
        "y": ["number", "null"], "u": ["number", "null"], "theta": ["array", "null"], "ise": ["number", "null"],
        "node": "string"}),
    "/loop/actuation": ("canloop.LoopActuation", {
        "stamp": "object", "k": "integer", "t_sample_s": "number", "tau_injected_s": ["number", "null"],
        "t_actuation_s": ["number", "null"], "actuation_delay_s": ["number", "null"],
        "actuation_error_s": ["number", "null"], "overrun": ["boolean", "null"], "node": "string"}),
}


def test_a_virtual_time_recording_writes_the_pinned_messages(tmp_path):
    from canloop.recording.mcapfile import read_recording, record_trace
    from canloop.config.experiment import ExperimentConfig
    from canloop.sim.loop import simulate

    config = ExperimentConfig(delay="rd100", duration_s=3.0, seed=5)
    path = record_trace(simulate(config), tmp_path / "vt.mcap")
    messages = raw_messages(path)
    # ten samples, each a controller record at t_k and an actuator record at its actuation instant, in time order
    assert [topic for topic, *_ in messages] == ["/loop/sample", "/loop/actuation"] * 10
    for topic, schema_name, schema_data, _log_time_ns, _data in messages:
        name, fields = VIRTUAL_TIME_CHANNELS[topic]
        schema = json.loads(schema_data)
        assert (schema_name, schema["title"]) == (name, name)
        assert {key: spec["type"] for key, spec in schema["properties"].items()} == fields
        assert schema["required"] == ["stamp", "k", "t_sample_s"]
    payloads = [(topic, log_time_ns, json.loads(data)) for topic, _, _, log_time_ns, data in messages]
    for topic, log_time_ns, payload in payloads:
        assert list(payload) == list(VIRTUAL_TIME_CHANNELS[topic][1]), topic  # every field, in schema order
        assert payload["stamp"] == {"sec": log_time_ns // 10**9, "nsec": log_time_ns % 10**9}
        assert payload["node"] == ""
    samples = [p for topic, _, p in payloads if topic == "/loop/sample"]
    actuations = [p for topic, _, p in payloads if topic == "/loop/actuation"]
    sample_times = [t for topic, t, _ in payloads if topic == "/loop/sample"]
    actuation_times = [t for topic, t, _ in payloads if topic == "/loop/actuation"]
    for (k, y, u, theta, tau), sample, actuation, t_sample_ns, t_actuation_ns in zip(
            VIRTUAL_TIME_SAMPLES, samples, actuations, sample_times, actuation_times, strict=True):
        t_k = k * config.h
        assert (sample["k"], actuation["k"]) == (k, k)
        assert sample["t_sample_s"] == pytest.approx(t_k, abs=1e-12) == actuation["t_sample_s"]
        assert abs(t_sample_ns - t_k * 1e9) <= 1.0
        assert (sample["r"], sample["ise"]) == (1.0, None)
        assert (sample["y"], sample["u"]) == (pytest.approx(y, abs=1e-9), pytest.approx(u, abs=1e-9)), k
        assert sample["theta"] == pytest.approx(list(theta), abs=1e-9), k
        assert actuation["tau_injected_s"] == pytest.approx(tau, abs=1e-9), k
        # the virtual-time actuator applies u(k) exactly tau_k after t_k, never late
        assert actuation["t_actuation_s"] == pytest.approx(t_k + tau, abs=1e-9)
        assert actuation["actuation_delay_s"] == pytest.approx(tau, abs=1e-9)
        assert actuation["actuation_error_s"] == pytest.approx(0.0, abs=1e-12)
        assert actuation["overrun"] is None
        assert abs(t_actuation_ns - actuation["t_actuation_s"] * 1e9) <= 1.0
    # the recording carries the loop it was made with (the configuration, its design included)
    metadata = read_recording(path).metadata
    assert ExperimentConfig.from_json(metadata["config"]) == config
    assert (metadata["seed"], metadata["runtime"]) == (5, "virtual-time")


# --- one interface ---------------------------------------------------------------------------------------------


def backends():
    from canloop.realtime.loopback import RecordClient
    from canloop.realtime.recorder import MemoryBackend, RecordAssembler
    from canloop.recording.mcapfile import Recorder
    from canloop.recording.sink import NullSink

    return [Recorder, MemoryBackend, RecordAssembler, RecordClient, NullSink]


@pytest.mark.parametrize("backend", backends(), ids=lambda cls: cls.__name__)
def test_every_record_backend_has_the_protocols_methods_with_its_parameters(backend):
    import inspect

    from canloop.recording.sink import RecordSink

    for name in ("sample", "event", "frame", "close"):
        expected = [(p.name, p.default) for p in inspect.signature(getattr(RecordSink, name)).parameters.values()]
        found = [(p.name, p.default) for p in inspect.signature(getattr(backend, name)).parameters.values()]
        # the parameter names may differ only where the call is positional (sample's one argument)
        if name == "sample":
            expected, found = [d for _, d in expected], [d for _, d in found]
        assert found == expected, f"{backend.__name__}.{name}"


def test_the_record_channel_carries_each_call_as_it_was_made(tmp_path):
    """A RecordClient's calls, through the AF_UNIX record channel and the recorder's handle(), reach the backend
    as the same calls made directly on it."""
    from canloop.realtime.loopback import MessageServer, RecordClient
    from canloop.realtime.recorder import MemoryBackend, RecordAssembler

    frame = can.Message(arbitration_id=0x1ABCDEF0, is_extended_id=True, data=b"\x01\x02\x03", timestamp=1234.5,
                        channel="vcan0", is_rx=False)
    calls = [
        ("sample", ({"k": 3, "t_sample_s": 0.99, "y": 0.5, "node": "sensor"},)),
        ("event", ("plant", "read_before_input", 1.25, {"k": 3, "lag_s": 0.001})),
        ("event", ("controller", "rejected", None, {"reason": "crc"})),
        ("frame", (frame, 1.5, "actuator", "tx")),
    ]
    direct = MemoryBackend()
    for name, args in calls:
        getattr(direct, name)(*args)

    server = MessageServer(str(tmp_path / "record.sock"))
    client = RecordClient(server.addr, timeout_s=5.0)
    through = MemoryBackend()
    assembler = RecordAssembler(through)
    try:
        for name, args in calls:
            getattr(client, name)(*args)
        client.close()
        deadline = time.monotonic() + 30.0
        while sum(assembler.counts.values()) < len(calls) and time.monotonic() < deadline:
            for _conn, data in server.poll(0.1):
                assembler.handle(data)
    finally:
        server.close()
    assert assembler.counts == {"samples": 1, "events": 2, "frames": 1, "bad_records": 0}
    assert through.samples == direct.samples and through.events == direct.events
    (msg, node, t_s), = through.frames
    assert (node, t_s) == ("actuator", 1.5)
    assert msg.equals(frame, timestamp_delta=0.0)  # id, flags, dlc, data, channel, timestamp, direction


def test_the_frame_listener_records_what_is_still_queued_when_it_stops():
    from canloop.realtime.recorder import FrameListener, MemoryBackend

    queued = [can.Message(arbitration_id=0x110 + i, data=bytes([i])) for i in range(3)]
    bus = QueuedBus(queued)
    sink = MemoryBackend()
    FrameListener(bus, sink, StillClock(), T0_WALL_NS).stop()  # what the Notifier calls once its thread ended
    bus.shutdown()
    assert [(msg.arbitration_id, t_s) for msg, _node, t_s in sink.frames] == [(0x110, NOW_S), (0x111, NOW_S),
                                                                              (0x112, NOW_S)]


@pytest.mark.parametrize("record", [
    {"type": "frame", "node": "actuator", "t_s": 1.0, "direction": "tx", "frame": ["not", "an", "object"]},
    {"type": "frame", "node": "actuator", "t_s": 1.0, "direction": "tx",
     "frame": {"id": 0x110, "is_extended": False, "dlc": 1, "data": "not base64!"}},
    {"type": "frame", "node": "actuator", "direction": "tx",
     "frame": {"id": 0x110, "is_extended": False, "dlc": 1, "data": "AQ=="}},
    {"type": "event", "node": "sensor"},
    {"type": "sample", "sample": [1, 2]},
    ["type", "sample"],
], ids=["frame-not-an-object", "frame-bad-data", "frame-no-time", "event-no-kind", "sample-not-an-object",
        "not-an-object"])
def test_a_malformed_record_is_counted_and_writes_nothing(record):
    from canloop.realtime.recorder import MemoryBackend, RecordAssembler

    backend = MemoryBackend()
    assembler = RecordAssembler(backend)
    assembler.handle(json.dumps(record).encode())
    assert assembler.counts == {"samples": 0, "events": 0, "frames": 0, "bad_records": 1}
    assert (backend.samples, backend.events, backend.frames) == ({}, [], [])
