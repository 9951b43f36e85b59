"""The live view (Foxglove's WebSocket protocol), checked with an independent client: a small ``websockets`` client
speaking the protocol's subprotocol, not foxglove-sdk. It subscribes to every channel the server advertises and
compares what it receives with the recording, read with the ``mcap`` library directly (not canloop's reader).

Protocol facts used (Foxglove WebSocket protocol spec, ws-protocol docs/spec.md): the client offers the subprotocol
in the handshake; the server sends ``serverInfo`` then ``advertise`` (channels: id, topic, encoding, schemaName,
schema); the client sends ``subscribe`` with ``subscriptions: [{id, channelId}]``; each message arrives as a
binary frame ``0x01 | uint32 subscription id | uint64 log time (ns) | payload``, little-endian.
"""

from __future__ import annotations

import json
import os
import random
import re
import signal
import struct
import threading
import time
from pathlib import Path

import pytest

websockets_sync = pytest.importorskip("websockets.sync.client")
from websockets.exceptions import ConnectionClosed  # noqa: E402
from harness import canloop, start_canloop  # noqa: E402

SUBPROTOCOL = "foxglove.sdk.v1"


class FoxgloveClient:
    """Connects, subscribes to every channel as it is advertised, and keeps (topic, log_time_ns, payload)."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.ws = None
        self.opened = threading.Event()
        self.server_info: dict | None = None
        self.channels: dict[int, dict] = {}  # channel id -> advertisement
        self.subscriptions: dict[int, int] = {}  # subscription id -> channel id
        self.received: list[tuple[str, int, dict]] = []
        self.errors: list[str] = []
        self.closed = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        assert self.opened.wait(15), f"could not connect to {url}"

    def _run(self) -> None:
        try:
            with websockets_sync.connect(self.url, subprotocols=[SUBPROTOCOL], open_timeout=10) as ws:
                self.ws = ws
                self.opened.set()
                self._receive(ws)
        except ConnectionClosed:  # the server went away (the run ended)
            pass
        except Exception as err:  # anything else is a finding: the test asserts there is none
            self.errors.append(f"{type(err).__name__}: {err}")
        finally:
            self.closed.set()

    def _receive(self, ws) -> None:
        for message in ws:
            if isinstance(message, str):
                self._on_text(json.loads(message))
                continue
            opcode, sub_id, log_time = struct.unpack_from("<BIQ", message, 0)
            if opcode != 0x01:  # Message Data is the only binary message subscribed data comes in
                self.errors.append(f"binary opcode {opcode}")
                continue
            channel = self.channels[self.subscriptions[sub_id]]
            self.received.append((channel["topic"], log_time, json.loads(message[13:])))

    def _on_text(self, op: dict) -> None:
        if op["op"] == "serverInfo":
            self.server_info = op
        elif op["op"] == "status" and op.get("level", 0) >= 1:  # warning or error (e.g. "Unknown channel ID")
            self.errors.append(op["message"])
        elif op["op"] == "advertise":
            new = []
            for channel in op["channels"]:
                self.channels[channel["id"]] = channel
                sub_id = len(self.subscriptions) + 1
                self.subscriptions[sub_id] = channel["id"]
                new.append({"id": sub_id, "channelId": channel["id"]})
            self.ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))

    def wait(self, predicate, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate():
                return True
            time.sleep(0.02)
        return predicate()

    def close(self) -> None:
        self.ws.close()
        self._thread.join(5)


def mcap_messages(path: Path) -> list[tuple[str, int, dict]]:
    """(topic, log_time_ns, payload) of every message in the file, read with the mcap library."""
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        return [(channel.topic, message.log_time, json.loads(message.data))
                for _schema, channel, message in make_reader(fh).iter_messages(log_time_order=True)]


def mcap_schemas(path: Path) -> dict[str, tuple[str, dict]]:
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    return {ch.topic: (summary.schemas[ch.schema_id].name, json.loads(summary.schemas[ch.schema_id].data))
            for ch in summary.channels.values()}


def _url_from(stream, pattern: str, timeout_s: float, seen: list[str]) -> str:
    """Read lines of a child's stderr until one holds the live view's URL."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = stream.readline()
        if not line:
            break
        seen.append(line)
        match = re.search(pattern, line)
        if match:
            return match.group(1)
    raise AssertionError(f"no live view URL in: {''.join(seen)}")


@pytest.fixture(scope="module")
def small_recording(tmp_path_factory):
    """A recording with every kind of channel: frames (loop and heartbeats), samples, actuations, events."""
    from canloop.busconf.codec import FrameCodec, Heartbeat
    from canloop.busconf.messages import Control, Measurement
    from canloop.recording.mcapfile import Recorder

    path = tmp_path_factory.mktemp("live") / "small.mcap"
    t0 = 1_700_000_000_000_000_000
    codec = FrameCodec()
    with Recorder(path, {"config": {"h": 0.33}, "seed": 0, "bus": {"interface": "udp_multicast", "channel": "x"}},
                  t0_ns=t0) as rec:
        for k in range(12):
            t_k = k * 0.33
            rec.frame(codec.encode_payload(Measurement(k, 0.1 * k)), t_k + 100e-9)
            rec.frame(codec.encode_payload(Control(k, -0.2 * k)), t_k + 900e-6)
            rec.sample({"k": k, "t_sample_s": t_k, "r": 1.0, "y": 0.1 * k, "u": -0.2 * k,
                        "theta": [1.7, -0.85, 0.02, 0.11, 0.018], "tau_injected_s": 0.1, "t_actuation_s": t_k + 0.1})
            if k % 3 == 0:
                rec.frame(codec.encode_payload(Heartbeat("Sensor", "Operational", k // 3)), t_k + 2e-3)
        rec.event("actuator", "overrun", 1.4, {"k": 4, "late_by_s": 0.01})
        rec.event("controller", "rejected", 2.0, {"reason": "stale"})
    return path


def test_replay_live_serves_exactly_the_recordings_messages_to_an_independent_client(small_recording):
    proc = start_canloop("replay", small_recording, "--live", "0", "--speed", "20")
    client = None
    try:
        seen: list[str] = []
        url = _url_from(proc.stderr, r"live view: (ws://127\.0\.0\.1:\d+) \(reachable from this machine only\)",
                        60, seen)
        client = FoxgloveClient(url)
        expected = mcap_messages(small_recording)
        assert client.wait(lambda: len(client.received) >= len(expected), 30), (len(client.received), len(expected))
        time.sleep(0.3)  # nothing more comes
    finally:
        proc.send_signal(signal.SIGINT)  # Ctrl-C: the replay's way to stop serving
        out, err = proc.communicate(timeout=30)
        if client is not None:
            client.close()
    assert proc.returncode == 0, err
    assert client.errors == []
    assert f"sent {len(expected)} messages of {small_recording}" in err
    assert client.server_info["op"] == "serverInfo" and client.ws.subprotocol == SUBPROTOCOL
    # the same channels with the same JSON schemas as the file
    advertised = {c["topic"]: (c["schemaName"], c["encoding"], c["schemaEncoding"], json.loads(c["schema"]))
                  for c in client.channels.values()}
    assert advertised == {topic: (name, "json", "jsonschema", schema)
                          for topic, (name, schema) in mcap_schemas(small_recording).items()}
    # and every message, in order, with its recorded log time and payload
    assert client.received == expected
    assert "ISE" in out  # the replay's report came first, as without --live


@pytest.mark.processes
def test_a_live_run_with_a_hung_node_serves_what_the_recording_holds_and_both_notice_the_silence(tmp_path):
    """One run of the five processes (with --live) for two things: what the live view serves is what the recording
    holds, message for message; and a node that hangs (SIGSTOP: the process is still there, os.wait4 sees nothing)
    is noticed from the bus alone, by the launcher (which kills it) and by canloop replay from the recording."""
    run_dir = tmp_path / "runs" / "live"
    bus = f"udp_multicast,port={random.randint(44000, 60000)}"
    env = {**os.environ, "CANLOOP_RUNS_DIR": str(run_dir.parent)}
    proc = start_canloop("run", "--run-dir", run_dir, "--bus", bus, "--speed", "10", "--duration", "20", "--live", "0",
                         "--json", env=env)
    seen: list[str] = []
    url = _url_from(proc.stderr, r"live view: (ws://127\.0\.0\.1:\d+)", 120, seen)
    client = FoxgloveClient(url)
    start_file = run_dir / "start.json"
    deadline = time.monotonic() + 60
    while not start_file.exists() and time.monotonic() < deadline:
        time.sleep(0.02)
    pids = json.loads(start_file.read_text())["pids"]
    time.sleep(1.0)  # t0 is 0.3 s after start.json: about 7 s of experiment time
    os.kill(pids["sensor"], signal.SIGSTOP)
    out, err = proc.communicate(timeout=120)
    err = "".join(seen) + err
    assert proc.returncode == 1, err  # a node failed: the run says so
    assert f"node sensor (pid {pids['sensor']}): heartbeat lost: none for" in err
    assert "while its process is there: hung, SIGKILL" in err
    assert client.closed.wait(10)  # the recorder stopped its server at the end of the run
    assert client.errors == []
    doc = json.loads(out)
    assert doc["live"] == url and doc["outcome"] == "node_failed"
    record = Path(doc["recording"])

    # the live view: every message the client got is one the recording holds, to the bit (payload and log time)
    recorded = mcap_messages(record)
    received = client.received
    topics = {topic for topic, _, _ in received}
    assert {"/can/frames", "/loop/sample", "/loop/actuation"} <= topics
    assert any(t.startswith("/nodes/") and t.endswith("/events") for t in topics)
    by_key = {(topic, log_time, json.dumps(payload, sort_keys=True)) for topic, log_time, payload in recorded}
    assert [m for m in received if (m[0], m[1], json.dumps(m[2], sort_keys=True)) not in by_key] == []
    samples = [p for topic, _, p in received if topic == "/loop/sample"]
    # each part once (the sensor's y and the controller's u of a sample are two messages, merged by readers)
    assert len({(p["k"], p["node"]) for p in samples}) == len(samples)
    # the client subscribed before the loop started (t0 is 0.3 s after the URL line): every sample until the hang
    recorded_ks = {p["k"] for topic, _, p in recorded if topic == "/loop/sample"}
    assert {p["k"] for p in samples} == recorded_ks and len(recorded_ks) >= 15
    heartbeats = [p for topic, _, p in received if topic == "/can/frames" and 0x701 <= p["id"] <= 0x704]
    assert {p["id"] for p in heartbeats} == {0x701, 0x702, 0x703, 0x704}

    # the recording alone says the same as the launcher: the sensor fell silent with its last sample
    from canloop.analysis.replay import summarize
    from canloop.recording.mcapfile import read_recording

    rec = read_recording(record)
    report = summarize(rec)
    (loss,) = report["heartbeats"]["lost"]
    assert loss["node"] == "Sensor" and loss["until_s"] is None and loss["last_state"] == "Operational"
    last_measured = max(s["t_sample_s"] for s in rec.samples if s["y"] is not None)
    assert last_measured - 1.0 <= loss["last_s"] <= last_measured + 0.5
    assert {node: info["last_state"] for node, info in report["heartbeats"]["nodes"].items()} == {
        "Sensor": "Operational", "Controller": "Stopped", "Actuator": "Stopped", "Monitor": "Stopped"}
    text = canloop("replay", record, timeout=60).stdout
    assert f"lost: Sensor silent from t = {loss['last_s']:.2f} s (Operational) to the end of the recording" in text
