"""The recorder: every frame it hears on the CAN bus and every record the nodes send, into one MCAP file.

Frames come from the bus itself (the recorder is the DBC's passive ``Monitor`` node): :class:`FrameListener`, a
``can.Listener`` under a ``can.Notifier`` (python-can's pattern: the Notifier's thread reads the bus and hands
every frame to its listeners), stamps each with its receive time, python-can's timestamp (the kernel's receive
time on SocketCAN and udp_multicast, a wall clock) mapped to experiment time (:func:`frame_time`). A receive
error (a malformed datagram on the fallback bus) is counted and the reading goes on; when the Notifier stops,
the listener records what is still queued on the bus. Signals and events come over the loopback record channel
(:mod:`.loopback`), already in experiment time. Everything goes through one
:class:`canloop.recording.sink.RecordSink` interface into :class:`canloop.recording.mcapfile.Recorder` (small
zstd chunks, so a recorder killed with SIGKILL leaves a file whose complete chunks are readable).

Sampling instants: only the sensor knows the actual sampling instant of sample k (the frames carry k, not a
time); :class:`RecordAssembler` holds the controller's and actuator's parts of sample k until the sensor's part
has arrived and writes them with the sensor's ``t_sample_s``, so that all of a sample's records carry the same,
measured, t_k (and ``actuation_delay_s = t_act - t_k`` is the delay the plant really saw).
"""

from __future__ import annotations

import json
import threading
import time
from collections import defaultdict
from typing import Any

import can

from canloop.recording.sink import RecordSink


class MemoryBackend:
    """A :class:`~canloop.recording.sink.RecordSink` that keeps what it is given (in-process runs): the samples
    merged by k, the events (``t_s`` experiment seconds) and the frames as ``(msg, node, t_s)``."""

    def __init__(self) -> None:
        self.samples: dict[int, dict[str, Any]] = {}
        self.events: list[dict[str, Any]] = []
        self.frames: list[tuple[Any, str, float]] = []

    def sample(self, part: dict[str, Any]) -> None:
        merged = self.samples.setdefault(int(part["k"]), {})
        for key, value in part.items():
            if value is not None and key != "node":
                merged[key] = value

    def event(self, node: str, kind: str, t_s: float | None, detail: dict[str, Any] | None = None) -> None:
        self.events.append({"node": node, "kind": kind, "detail": dict(detail or {}), "t_s": t_s})

    def frame(self, msg: Any, t_s: float, node: str = "recorder", direction: str = "rx") -> None:
        self.frames.append((msg, node, t_s))

    def close(self) -> None:
        pass


class RecordAssembler:
    """A :class:`~canloop.recording.sink.RecordSink` in front of another (a Recorder or a :class:`MemoryBackend`)
    that writes each part of sample k with the sensor's sampling instant (module docstring); thread-safe."""

    def __init__(self, backend: RecordSink):
        self.backend = backend
        self._lock = threading.Lock()
        self._t_sample: dict[int, float] = {}
        self._waiting: dict[int, list[dict[str, Any]]] = defaultdict(list)
        self.counts = {"samples": 0, "events": 0, "frames": 0, "bad_records": 0}

    def sample(self, part: dict[str, Any]) -> None:
        with self._lock:
            k = int(part["k"])
            if part.get("node") == "sensor":
                self._t_sample[k] = float(part["t_sample_s"])
                self._write_sample(part)
                for waiting in self._waiting.pop(k, ()):
                    self._write_sample({**waiting, "t_sample_s": self._t_sample[k]})
            elif k in self._t_sample:
                self._write_sample({**part, "t_sample_s": self._t_sample[k]})
            else:
                self._waiting[k].append(part)

    def _write_sample(self, part: dict[str, Any]) -> None:
        self.backend.sample(part)
        self.counts["samples"] += 1

    def event(self, node: str, kind: str, t_s: float | None, detail: dict[str, Any] | None = None) -> None:
        with self._lock:
            self.backend.event(node, kind, t_s, detail or {})
            self.counts["events"] += 1

    def frame(self, msg: Any, t_s: float, node: str = "recorder", direction: str = "rx") -> None:
        self.backend.frame(msg, t_s, node, direction)
        self.counts["frames"] += 1

    def handle(self, data: bytes) -> None:
        """One message of the record channel (JSON, see :mod:`.loopback`): the RecordSink call it carries."""
        from canloop.recording.mcapfile import frame_message

        try:
            obj = json.loads(data)
            if obj["type"] == "sample":
                self.sample(obj["sample"])
            elif obj["type"] == "event":
                self.event(obj["node"], obj["kind"], obj.get("t_s"), obj.get("detail"))
            elif obj["type"] == "frame":
                fields = obj["frame"]
                msg = frame_message(fields, fields.get("timestamp") or 0.0, obj["direction"] == "rx")
                self.frame(msg, float(obj["t_s"]), obj["node"], obj["direction"])
            else:
                raise ValueError(obj["type"])
        except (ValueError, KeyError, TypeError, AttributeError):
            self.counts["bad_records"] += 1

    def flush_waiting(self) -> None:
        """Write the parts whose sensor part never came (the sensor died), with their nominal t_k."""
        with self._lock:
            for k in sorted(self._waiting):
                for part in self._waiting[k]:
                    self._write_sample(part)
            self._waiting.clear()

    def close(self) -> None:
        self.flush_waiting()
        self.backend.close()


#: wall seconds a received frame's bus timestamp may be older than its reading and still be trusted
BACKLOG_TRUSTED_S = 60.0


class MonitorHeartbeat:
    """The recorder's own heartbeat (the DBC's Monitor node, 0x704), sent from its main loop on the bus it
    records and recorded as a ``tx`` frame (the bus does not hand a sender its own frames back)."""

    def __init__(self, bus: Any, sink: RecordSink, clock: Any) -> None:
        from canloop.busconf.codec import FrameCodec
        from canloop.nodes.heartbeat import HeartbeatProducer
        from canloop.realtime.drivers import heartbeat_period_s

        self.bus = bus
        self.sink = sink
        self.clock = clock
        self.codec = FrameCodec()
        self.producer = HeartbeatProducer("Monitor", heartbeat_period_s("Monitor"))
        self.errors = 0

    def send(self, final: bool = False) -> None:
        now = self.clock.now()
        if now < 0.0 and not final:
            return  # the run starts at t = 0
        hb = self.producer.stopped(now) if final else self.producer.due(now)
        if hb is None:
            return
        msg = self.codec.encode_payload(hb, timestamp=time.time())
        try:
            self.bus.send(msg)
        except Exception:  # a full socket buffer: the silence is what supervision sees
            self.errors += 1
            return
        self.sink.frame(msg, now, node="recorder", direction="tx")


def frame_time(msg: Any, clock: Any, t0_wall_ns: int) -> float:
    """Experiment time of a received frame: its bus timestamp (the kernel's receive time, a wall clock, on
    SocketCAN and udp_multicast) when it is plausible, else the receive instant on the monotonic clock.

    Plausible: not ahead of now (by more than a second) and not older than :data:`BACKLOG_TRUSTED_S`; a timestamp
    of another clock (a hardware counter, seconds since boot) is hours or years off. A reader that fell behind
    (a second or more of frames queued in its socket: seen in the emulated test guest) still stamps each frame
    with the instant it was received, so the recording keeps the bus's order and candump's timestamps."""
    now = clock.now()
    if msg.timestamp:
        t = (msg.timestamp * 1e9 - t0_wall_ns) * clock.speed / 1e9
        if -BACKLOG_TRUSTED_S * clock.speed < t - now < 1.0 * clock.speed:
            return t
    return now


class FrameListener(can.Listener):
    """The recorder's ``can.Listener``: every frame a ``can.Notifier`` hands it goes to ``sink`` at its
    :func:`frame_time`; a receive error (or a frame the sink refuses) is counted (``errors``) and the Notifier
    reads on; :meth:`stop` (which the Notifier calls once its thread has ended) records what is still queued on
    ``bus``, for up to ``drain_s`` wall seconds::

        frames = FrameListener(bus, assembler, clock, t0_wall_ns)
        notifier = can.Notifier(bus, [frames], timeout=POLL_WALL_S)
        ...
        notifier.stop()
    """

    def __init__(self, bus: Any, sink: RecordSink, clock: Any, t0_wall_ns: int, drain_s: float = 0.2):
        self.bus = bus
        self.sink = sink
        self.clock = clock
        self.t0_wall_ns = t0_wall_ns
        self.drain_s = drain_s
        self.errors = 0

    def on_message_received(self, msg: can.Message) -> None:
        self.sink.frame(msg, frame_time(msg, self.clock, self.t0_wall_ns))

    def on_error(self, exc: Exception) -> None:
        self.errors += 1  # a malformed datagram on the fallback bus must not stop the recording

    def stop(self) -> None:
        deadline = time.monotonic() + self.drain_s
        while time.monotonic() < deadline:
            try:
                msg = self.bus.recv(0)
            except Exception:
                break
            if msg is None:
                break
            self.on_message_received(msg)
