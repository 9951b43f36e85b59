"""MCAP recordings of a canloop experiment: one writer (:class:`Recorder`), one reader (:func:`read_recording`).

A recording holds every control-network frame raw and the decoded signals of the loop, in JSON-schema channels
that Foxglove plots without configuration (every time is a ``foxglove.Timestamp``-style ``{sec, nsec}`` object,
bytes are base64 strings with ``contentEncoding: base64``), compressed in small zstd chunks so that a recorder
killed with SIGKILL leaves all but its last second of data readable.

Time base
---------
Every record is stamped twice with the same instant: as float seconds of *experiment time* in the payload
(``t_s``, ``t_sample_s``, ``t_actuation_s``: seconds since the experiment's t = 0, the time the paper's figures
and ISE window use) and as the MCAP ``log_time`` in integer nanoseconds, ``log_time = t0_ns + t_s * 1e9``.
``t0_ns`` is the clock reading of t = 0 (wall-clock epoch nanoseconds in the real-process runtime, 0 in the
virtual-time runtime); it is stored in the ``timebase`` metadata record. ``publish_time`` equals ``log_time``.

Channels (message encoding ``json``, schema encoding ``jsonschema``)
--------------------------------------------------------------------
``/can/frames`` (schema ``canloop.CanFrame``, modelled on ROS ``can_msgs/Frame``): every control-network frame,
raw, once as it appeared on the bus::

    header      {seq: int, stamp: {sec, nsec}, frame_id: str}   frame_id = the bus channel (as in ROS)
    id          int          arbitration id
    is_extended bool         29-bit id
    is_rtr      bool         remote frame
    is_error    bool         error frame
    dlc         int
    data        str          payload, base64
    channel     str          bus channel name (python-can's ``msg.channel``, else the bus config's channel)
    node        str          node that sent or received it (``recorder`` when the recorder heard it on the bus)
    direction   "rx" | "tx"
    t_s         float        experiment time of ``header.stamp``
    bus_timestamp_s  float|null  python-can's own ``msg.timestamp`` (e.g. the receiver's kernel wall clock)

``/loop/sample`` (schema ``canloop.LoopSample``): the controller-side signals of sample k, logged at the
sampling instant t_k::

    stamp {sec, nsec}, k int, t_sample_s float (the actual sampling instant t_k), r, y, u float|null,
    theta [float] | null (the identifier's estimate after sample k, in the order of eq. 20 / eq. 21),
    ise float|null (running ISE as the node computes it), node str

``/loop/actuation`` (schema ``canloop.LoopActuation``): the actuator-side record of sample k, logged at the
actual actuation instant (at t_k when u(k) was never applied)::

    stamp {sec, nsec}, k int, t_sample_s float, tau_injected_s float|null (tau_k of the injected sequence),
    t_actuation_s float|null (when u(k) was actually applied; null: never), actuation_delay_s float|null
    (t_actuation_s - t_sample_s, the measured sampling-to-actuation delay), actuation_error_s float|null
    (t_actuation_s - (t_sample_s + tau_injected_s)), overrun bool|null (the frame arrived after its instant and
    was applied at once), node str

``/nodes/<name>/events`` (schema ``canloop.NodeEvent``): one channel per node::

    stamp {sec, nsec}, t_s float, node str, kind str, k int|null, detail object

Event kinds the analysis counts (see :data:`EVENT_KINDS`): ``overrun``, ``rejected`` (``detail.reason``: why a
frame was refused, e.g. ``crc``, ``counter``, ``stale``, ``unknown_id``), ``late_frame``, ``watchdog_trip``,
``watchdog_recover``, ``restart``, ``sequence_gap``, ``duplicate``, ``out_of_order``, ``start``, ``stop``.
Other lowercase kinds are recorded as given.

A node may record sample k in parts (the sensor its y, the controller its u and theta, the actuator its
actuation): the reader merges all records with the same k into one sample.

Metadata records (MCAP Metadata, values are JSON texts)
-------------------------------------------------------
Each top-level key of the ``metadata`` dict given to :class:`Recorder` whose value is a dict becomes a metadata
record of that name (e.g. ``config``, ``bus``, ``nodes``); the scalar top-level keys (e.g. ``seed``) go into
the record ``run``. The recorder adds ``versions`` (python, canloop, python-can, cantools, mcap, numpy) and
``timebase`` (``t0_ns``). :meth:`Recorder.record_metadata` adds records later (e.g. each node's process id once
known: ``record_metadata("nodes", {"sensor": {"pid": 1234}})``); the reader merges records of the same name.
The reader returns the metadata in the shape it was given (scalars at the top level again).
"""

from __future__ import annotations

import base64
import json
import math
import os
import re
import struct
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from canloop.errors import InputError

FRAMES_TOPIC = "/can/frames"
SAMPLE_TOPIC = "/loop/sample"
ACTUATION_TOPIC = "/loop/actuation"
EVENTS_TOPIC_PREFIX = "/nodes/"
EVENTS_TOPIC_SUFFIX = "/events"
#: a network recording's channel set of loop NAME (canloop network --record): /loops/NAME/sample, .../actuation,
#: the same schemas as /loop/sample and /loop/actuation; read_recording(path, loop=NAME) reads them as the loop
LOOP_TOPIC_PREFIX = "/loops/"


def loop_topics(loop: str | None) -> tuple[str, str]:
    """(sample topic, actuation topic) of one loop of a network recording, or the single loop's for None."""
    if loop is None:
        return SAMPLE_TOPIC, ACTUATION_TOPIC
    return f"{LOOP_TOPIC_PREFIX}{loop}/sample", f"{LOOP_TOPIC_PREFIX}{loop}/actuation"

EVENT_KINDS = (
    "overrun",
    "rejected",
    "late_frame",
    "watchdog_trip",
    "watchdog_recover",
    "restart",
    "sequence_gap",
    "duplicate",
    "out_of_order",
    "start",
    "stop",
)

# Fields of Recorder.sample's dict and the channel each goes to (k and t_sample_s go to both).
SAMPLE_FIELDS = ("r", "y", "u", "theta", "ise")
ACTUATION_FIELDS = ("tau_injected_s", "t_actuation_s", "overrun")
_KEY_FIELDS = ("k", "t_sample_s")
_ALL_SAMPLE_KEYS = frozenset(_KEY_FIELDS + SAMPLE_FIELDS + ACTUATION_FIELDS + ("node",))

# Everything a sample has after the reader merged its parts, in this order.
MERGED_SAMPLE_FIELDS = (
    "k",
    "t_sample_s",
    "r",
    "y",
    "u",
    "theta",
    "ise",
    "tau_injected_s",
    "t_actuation_s",
    "actuation_delay_s",
    "actuation_error_s",
    "overrun",
)

_NODE_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")
_EVENT_KIND = re.compile(r"^[a-z][a-z0-9_]*$")
_MCAP_MAGIC = b"\x89MCAP0\r\n"

# --- JSON schemas (Foxglove: time = {sec, nsec}; bytes = base64 string) -------------------------------------

_TIME = {
    "type": "object",
    "title": "time",
    "description": "foxglove.Timestamp: seconds and nanoseconds since the recording's epoch",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
    },
    "required": ["sec", "nsec"],
}
_NUM = {"type": ["number", "null"]}

SCHEMAS: dict[str, dict[str, Any]] = {
    "canloop.CanFrame": {
        "title": "canloop.CanFrame",
        "description": "One raw CAN frame, modelled on ROS can_msgs/Frame, plus bus channel and node",
        "type": "object",
        "properties": {
            "header": {
                "type": "object",
                "properties": {
                    "seq": {"type": "integer"},
                    "stamp": _TIME,
                    "frame_id": {"type": "string"},
                },
            },
            "id": {"type": "integer", "minimum": 0},
            "is_extended": {"type": "boolean"},
            "is_rtr": {"type": "boolean"},
            "is_error": {"type": "boolean"},
            "dlc": {"type": "integer", "minimum": 0},
            "data": {"type": "string", "contentEncoding": "base64"},
            "channel": {"type": "string"},
            "node": {"type": "string"},
            "direction": {"type": "string", "enum": ["rx", "tx"]},
            "t_s": {"type": "number"},
            "bus_timestamp_s": _NUM,
        },
        "required": ["header", "id", "is_extended", "dlc", "data"],
    },
    "canloop.LoopSample": {
        "title": "canloop.LoopSample",
        "description": "Controller-side signals of sample k, at the sampling instant t_k",
        "type": "object",
        "properties": {
            "stamp": _TIME,
            "k": {"type": "integer"},
            "t_sample_s": {"type": "number"},
            "r": _NUM,
            "y": _NUM,
            "u": _NUM,
            "theta": {"type": ["array", "null"], "items": {"type": "number"}},
            "ise": _NUM,
            "node": {"type": "string"},
        },
        "required": ["stamp", "k", "t_sample_s"],
    },
    "canloop.LoopActuation": {
        "title": "canloop.LoopActuation",
        "description": "Actuator-side record of sample k: injected and actual sampling-to-actuation delay",
        "type": "object",
        "properties": {
            "stamp": _TIME,
            "k": {"type": "integer"},
            "t_sample_s": {"type": "number"},
            "tau_injected_s": _NUM,
            "t_actuation_s": _NUM,
            "actuation_delay_s": _NUM,
            "actuation_error_s": _NUM,
            "overrun": {"type": ["boolean", "null"]},
            "node": {"type": "string"},
        },
        "required": ["stamp", "k", "t_sample_s"],
    },
    "canloop.NodeEvent": {
        "title": "canloop.NodeEvent",
        "description": "Something a node noticed: overrun, rejected frame (with reason), watchdog trip, restart",
        "type": "object",
        "properties": {
            "stamp": _TIME,
            "t_s": {"type": "number"},
            "node": {"type": "string"},
            "kind": {"type": "string"},
            "k": {"type": ["integer", "null"]},
            "detail": {"type": "object"},
        },
        "required": ["stamp", "node", "kind"],
    },
}


def frame_fields(msg: Any, channel: str) -> dict[str, Any]:
    """A frame's own fields (``can.Message``) as a recording stores them on ``/can/frames`` and the record channel
    carries them: id, flags, dlc, the data as base64, the bus channel; read back by :func:`frame_message`."""
    return {
        "id": int(msg.arbitration_id),
        "is_extended": bool(msg.is_extended_id),
        "is_rtr": bool(msg.is_remote_frame),
        "is_error": bool(msg.is_error_frame),
        "dlc": int(msg.dlc),
        "data": base64.b64encode(bytes(msg.data or b"")).decode("ascii"),
        "channel": str(channel),
    }


def frame_message(fields: dict[str, Any], timestamp: float, is_rx: bool = True) -> Any:
    """The ``can.Message`` of :func:`frame_fields`' fields, with ``timestamp`` (seconds)."""
    import can

    return can.Message(
        timestamp=timestamp,
        arbitration_id=fields["id"],
        is_extended_id=fields["is_extended"],
        is_remote_frame=fields.get("is_rtr", False),
        is_error_frame=fields.get("is_error", False),
        dlc=fields["dlc"],
        data=base64.b64decode(fields["data"]),
        channel=fields.get("channel") or None,
        is_rx=is_rx,
    )


def _stamp(log_time_ns: int) -> dict[str, int]:
    sec, nsec = divmod(int(log_time_ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _float_or_none(value: Any, name: str) -> float | None:
    """A payload number; non-finite values become null, since JSON (and so Foxglove) has no NaN."""
    if value is None:
        return None
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"sample: {name} must be a number or None, got {value!r}") from None
    return number if math.isfinite(number) else None


def _jsonable(value: Any) -> Any:
    """Metadata values JSON does not know: dataclasses (a config) as dicts, numpy values as lists/numbers."""
    import dataclasses

    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.asdict(value)
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} {value!r} cannot be stored as JSON")


def package_versions() -> dict[str, str]:
    """Versions of the packages a recording depends on (``"absent"`` when one is not installed)."""
    import platform
    from importlib import metadata as importlib_metadata

    versions = {"python": platform.python_version()}
    for dist in ("canloop", "python-can", "cantools", "mcap", "numpy"):
        try:
            versions[dist] = importlib_metadata.version(dist)
        except importlib_metadata.PackageNotFoundError:
            versions[dist] = "absent"
    return versions


# --- writer --------------------------------------------------------------------------------------------------


class Recorder:
    """Write one experiment to an MCAP file.

    ``Recorder(path, metadata)`` opens the file and writes the metadata records at once; then the calls of
    :class:`canloop.recording.sink.RecordSink`, :meth:`frame`, :meth:`sample`, :meth:`event` (thread-safe: the
    real recorder process hears frames on a python-can Notifier thread and node records on another), each
    stamped ``log_time = t0_ns + round(t_s * 1e9)``, and finally :meth:`close` (also on ``with`` exit). A chunk
    is written and flushed to the OS whenever it spans ``chunk_span_s`` of log time or of wall time, or reaches
    ``chunk_bytes``, so SIGKILL loses at most the last chunk.

    ``t0_ns`` is the clock reading of experiment time 0 (see the module docstring); ``default_channel`` names
    the bus for frames whose ``msg.channel`` is unset (defaults to ``metadata["bus"]["channel"]`` if given).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        metadata: dict[str, Any] | None = None,
        *,
        t0_ns: int = 0,
        default_channel: str | None = None,
        compression: str = "zstd",
        chunk_span_s: float = 1.0,
        chunk_bytes: int = 256 * 1024,
        live: Any = None,
    ) -> None:
        from mcap.writer import CompressionType, Writer

        import canloop

        compressions = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if compression not in compressions:
            raise ValueError(f"compression must be one of {sorted(compressions)}, got {compression!r}")
        metadata = dict(metadata or {})
        self.path = Path(path)
        self.t0_ns = int(t0_ns)
        bus = metadata.get("bus")
        if default_channel is None and isinstance(bus, dict) and bus.get("channel") is not None:
            default_channel = str(bus["channel"])
        self.default_channel = default_channel or ""
        self.live = live  # a canloop.recording.live.LiveServer: every message also goes out live
        self._lock = threading.Lock()
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, chunk_size=chunk_bytes, compression=compressions[compression])
        self._writer.start(profile="", library=f"canloop/{canloop.__version__}")
        self._schema_ids: dict[str, int] = {}
        self._channel_ids: dict[str, int] = {}
        self._frame_seq = 0
        self._last_log_time_ns = self.t0_ns
        self._chunk_span_ns = int(chunk_span_s * 1e9)
        self._chunk_span_s = float(chunk_span_s)
        self._chunk_first_ns: int | None = None
        self._last_flush_wall = time.monotonic()
        self._closed = False

        scalars = {key: value for key, value in metadata.items() if not isinstance(value, dict)}
        if scalars:
            self._add_metadata("run", scalars)
        for key, value in metadata.items():
            if isinstance(value, dict):
                self._add_metadata(key, value)
        self._add_metadata("versions", package_versions())
        self._add_metadata("timebase", {"t0_ns": self.t0_ns, "experiment_time_s": "(log_time - t0_ns) / 1e9"})
        for topic, schema in ((FRAMES_TOPIC, "canloop.CanFrame"), (SAMPLE_TOPIC, "canloop.LoopSample"),
                              (ACTUATION_TOPIC, "canloop.LoopActuation")):
            self._channel(topic, schema)
        self._writer.flush()

    # -- plumbing

    def _add_metadata(self, name: str, data: dict[str, Any]) -> None:
        try:
            encoded = {str(key): json.dumps(value, sort_keys=True, default=_jsonable) for key, value in data.items()}
        except (TypeError, ValueError) as err:
            raise ValueError(f"metadata record {name!r} is not JSON-serialisable: {err}") from None
        self._writer.add_metadata(name, encoded)

    def _channel(self, topic: str, schema_name: str) -> int:
        channel_id = self._channel_ids.get(topic)
        if channel_id is None:
            schema_id = self._schema_ids.get(schema_name)
            if schema_id is None:
                schema_id = self._writer.register_schema(
                    name=schema_name, encoding="jsonschema", data=json.dumps(SCHEMAS[schema_name]).encode()
                )
                self._schema_ids[schema_name] = schema_id
            channel_id = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=schema_id)
            self._channel_ids[topic] = channel_id
            if self.live is not None:
                self.live.advertise(topic, schema_name)
        return channel_id

    def _log_time(self, t_s: float) -> int:
        log_time = self.t0_ns + round(t_s * 1e9)
        if log_time < 0:
            raise ValueError(f"time {t_s} s is before the recording's epoch (t0_ns = {self.t0_ns})")
        return log_time

    def _write(self, topic: str, schema_name: str, log_time_ns: int, payload: dict[str, Any], seq: int = 0) -> None:
        if self._closed:
            raise RuntimeError(f"recording {self.path} is closed")
        channel_id = self._channel(topic, schema_name)
        data = json.dumps(payload, separators=(",", ":"), allow_nan=False).encode()
        self._writer.add_message(channel_id, log_time=log_time_ns, data=data, publish_time=log_time_ns, sequence=seq)
        if self.live is not None:
            self.live.publish(topic, schema_name, log_time_ns, data)
        self._last_log_time_ns = max(self._last_log_time_ns, log_time_ns)
        if self._chunk_first_ns is None:
            self._chunk_first_ns = log_time_ns
        now = time.monotonic()
        if (abs(log_time_ns - self._chunk_first_ns) >= self._chunk_span_ns
                or now - self._last_flush_wall >= self._chunk_span_s):
            self._flush_chunk(now)

    def _flush_chunk(self, now: float) -> None:
        self._writer.flush()  # finishes the chunk, writes it and its message index, flushes the file object
        self._chunk_first_ns = None
        self._last_flush_wall = now

    # -- API

    def frame(self, msg: Any, t_s: float, node: str = "recorder", direction: str = "rx") -> None:
        """Record one control-network frame (a ``can.Message``) that ``node`` heard or sent at ``t_s``."""
        if direction not in ("rx", "tx"):
            raise ValueError(f"direction must be 'rx' or 'tx', got {direction!r}")
        t_ns = self._log_time(t_s)
        channel = msg.channel if msg.channel is not None else self.default_channel
        with self._lock:
            self._frame_seq += 1
            payload = {
                "header": {"seq": self._frame_seq, "stamp": _stamp(t_ns), "frame_id": str(channel)},
                **frame_fields(msg, channel),
                "node": str(node),
                "direction": direction,
                "t_s": (t_ns - self.t0_ns) / 1e9,
                "bus_timestamp_s": float(msg.timestamp) if msg.timestamp else None,
            }
            self._write(FRAMES_TOPIC, "canloop.CanFrame", t_ns, payload, seq=self._frame_seq)

    def sample(self, sample: dict[str, Any]) -> None:
        """Record (part of) sample k: a dict with ``k``, ``t_sample_s`` and any of ``r, y, u, theta, ise``
        (to ``/loop/sample``) and ``tau_injected_s, t_actuation_s, overrun`` (to ``/loop/actuation``); optional
        ``node`` (who recorded it). Missing fields and non-finite numbers are null; an unknown key is a ValueError (a typo would
        otherwise vanish silently)."""
        self._sample(sample, SAMPLE_TOPIC, ACTUATION_TOPIC)

    def loop_sample(self, loop: str, sample: dict[str, Any]) -> None:
        """:meth:`sample` for one loop of a network recording, to that loop's own channels (:func:`loop_topics`)."""
        self._sample(sample, *loop_topics(loop))

    def _sample(self, sample: dict[str, Any], sample_topic: str, actuation_topic: str) -> None:
        unknown = set(sample) - _ALL_SAMPLE_KEYS
        if unknown:
            raise ValueError(f"sample: unknown field(s) {sorted(unknown)}; accepted: {sorted(_ALL_SAMPLE_KEYS)}")
        if "k" not in sample or "t_sample_s" not in sample:
            raise ValueError("sample: 'k' and 't_sample_s' are required")
        k = int(sample["k"])
        t_sample_s = float(sample["t_sample_s"])
        node = str(sample.get("node", ""))
        with self._lock:
            if any(name in sample for name in SAMPLE_FIELDS):
                theta = sample.get("theta")
                payload = {
                    "stamp": _stamp(self._log_time(t_sample_s)),
                    "k": k,
                    "t_sample_s": t_sample_s,
                    **{name: _float_or_none(sample.get(name), name) for name in ("r", "y", "u")},
                    "theta": None if theta is None else [_float_or_none(value, "theta") for value in theta],
                    "ise": _float_or_none(sample.get("ise"), "ise"),
                    "node": node,
                }
                self._write(sample_topic, "canloop.LoopSample", self._log_time(t_sample_s), payload, seq=k)
            if any(name in sample for name in ACTUATION_FIELDS):
                tau = _float_or_none(sample.get("tau_injected_s"), "tau_injected_s")
                t_act = _float_or_none(sample.get("t_actuation_s"), "t_actuation_s")
                overrun = sample.get("overrun")
                log_time = self._log_time(t_act if t_act is not None else t_sample_s)
                payload = {
                    "stamp": _stamp(log_time),
                    "k": k,
                    "t_sample_s": t_sample_s,
                    "tau_injected_s": tau,
                    "t_actuation_s": t_act,
                    "actuation_delay_s": None if t_act is None else t_act - t_sample_s,
                    "actuation_error_s": None if t_act is None or tau is None else t_act - (t_sample_s + tau),
                    "overrun": None if overrun is None else bool(overrun),
                    "node": node,
                }
                self._write(actuation_topic, "canloop.LoopActuation", log_time, payload, seq=k)

    def event(self, node: str, kind: str, t_s: float | None, detail: dict[str, Any] | None = None) -> None:
        """Record a node event on ``/nodes/<node>/events``. ``detail`` is any JSON object (``k`` in it, if
        any, is also stored as the event's ``k``). ``t_s`` None: at the latest log time recorded so far,
        which keeps virtual-time runs deterministic; pass it whenever the event's instant is known."""
        if not _NODE_NAME.match(str(node)):
            raise ValueError(f"event: node name {node!r} must match {_NODE_NAME.pattern}")
        if not _EVENT_KIND.match(str(kind)):
            raise ValueError(f"event: kind {kind!r} must be lowercase words joined by '_'")
        detail = dict(detail or {})
        with self._lock:
            log_time = self._last_log_time_ns if t_s is None else self._log_time(t_s)
            k = detail.get("k")
            payload = {
                "stamp": _stamp(log_time),
                "t_s": (log_time - self.t0_ns) / 1e9,
                "node": str(node),
                "kind": str(kind),
                "k": None if k is None else int(k),
                "detail": detail,
            }
            topic = f"{EVENTS_TOPIC_PREFIX}{node}{EVENTS_TOPIC_SUFFIX}"
            self._write(topic, "canloop.NodeEvent", log_time, payload)

    def record_metadata(self, name: str, data: dict[str, Any]) -> None:
        """Add a metadata record (merged by name on reading), e.g. node process ids once they are known."""
        with self._lock:
            if self._closed:
                raise RuntimeError(f"recording {self.path} is closed")
            self._add_metadata(name, data)
            self._writer.flush()

    def flush(self) -> None:
        """Write the chunk in progress now (the recorder process calls this on its way down)."""
        with self._lock:
            if not self._closed:
                self._flush_chunk(time.monotonic())

    def close(self) -> None:
        """Write the last chunk, the summary and the footer; the file is then a complete MCAP. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.finish()
            finally:
                self._file.close()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --- reader --------------------------------------------------------------------------------------------------


@dataclass
class Recording:
    """What :func:`read_recording` found. ``frames``, ``events``: payload dicts in log-time order, each with
    ``log_time_ns`` added; ``samples``: one merged dict per k (keys :data:`MERGED_SAMPLE_FIELDS`), by k;
    ``recovered``: ``{complete, messages, truncated_at_bytes, chunks, bytes}`` (``complete`` is False and
    ``truncated_at_bytes`` the offset of the first incomplete record when the file has no footer)."""

    path: Path
    frames: list[dict[str, Any]] = field(default_factory=list)
    samples: list[dict[str, Any]] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    metadata: dict[str, Any] = field(default_factory=dict)
    recovered: dict[str, Any] = field(default_factory=dict)
    topics: dict[str, int] = field(default_factory=dict)

    @property
    def t0_ns(self) -> int:
        return int(self.metadata.get("timebase", {}).get("t0_ns", 0))

    def can_messages(self) -> list[Any]:
        """The frames as ``can.Message`` objects, timestamped with their recorded instant (``log_time``) in
        seconds of the recording's clock."""
        messages = []
        for frame in self.frames:
            messages.append(frame_message(frame, frame["log_time_ns"] / 1e9, frame.get("direction", "rx") == "rx"))
        return messages


def _scan(data: bytes, path: Path) -> tuple[list[tuple[int, Any]], dict[str, Any]]:
    """The complete top-level records of an MCAP byte string, chunks opened, in file order; stops at the first
    record that is incomplete or whose chunk fails to decompress or to match its CRC."""
    from io import BytesIO

    from mcap.data_stream import ReadDataStream
    from mcap.opcode import Opcode
    from mcap.records import Channel, Chunk, Footer, Message, Metadata, Schema
    from mcap.stream_reader import breakup_chunk

    readers = {
        Opcode.CHUNK: Chunk.read,
        Opcode.METADATA: Metadata.read,
        Opcode.SCHEMA: Schema.read,
        Opcode.CHANNEL: Channel.read,
        Opcode.FOOTER: Footer.read,
    }
    records: list[tuple[int, Any]] = []
    pos = len(_MCAP_MAGIC)
    end = len(data)
    chunks = 0
    complete = False
    truncated_at: int | None = None
    while True:
        if pos + 9 > end:
            truncated_at = pos
            break
        opcode, length = struct.unpack_from("<BQ", data, pos)
        body_start = pos + 9
        if body_start + length > end:
            truncated_at = pos
            break
        body = data[body_start:body_start + length]
        try:
            if opcode == Opcode.MESSAGE:
                record = Message.read(ReadDataStream(BytesIO(body)), length)
            elif opcode in readers:
                record = readers[opcode](ReadDataStream(BytesIO(body)))
            else:
                record = None  # indexes, statistics, summary offsets, data end: not needed to read the data
            if isinstance(record, Chunk):
                inner = breakup_chunk(record, validate_crc=True)
                chunks += 1
                records.extend((pos, item) for item in inner)
            elif record is not None:
                records.append((pos, record))
        except Exception:  # a complete-length record that does not parse: corrupt from here on
            truncated_at = pos
            break
        pos = body_start + length
        if opcode == Opcode.FOOTER:
            complete = data[pos:pos + len(_MCAP_MAGIC)] == _MCAP_MAGIC
            if not complete:
                truncated_at = pos
            break
    return records, {"complete": complete, "chunks": chunks, "truncated_at_bytes": None if complete else truncated_at}


def _merge_sample(into: dict[str, Any], part: dict[str, Any], fields: tuple[str, ...]) -> None:
    for name in fields:
        value = part.get(name)
        if value is not None:
            into[name] = value


def read_recording(path: str | os.PathLike[str], loop: str | None = None) -> Recording:
    """Read a canloop MCAP recording, complete or truncated (a recorder killed mid-run: no footer, a last chunk
    cut short). Raises :class:`InputError` naming the file when it is missing, empty, or not MCAP. ``loop``: the
    loop of a network recording whose channels (:func:`loop_topics`) are read as the samples, and whose
    configuration (its ``loop.LOOP`` metadata) becomes the recording's ``config`` (an InputError when the
    recording has no such loop)."""
    sample_topic, actuation_topic = loop_topics(loop)
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError(f"{path}: no such file (expected an MCAP recording made by canloop)") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a directory, not an MCAP recording") from None
    except OSError as err:
        raise InputError(f"{path}: cannot be read ({err.strerror})") from None
    if not data:
        raise InputError(f"{path}: file is empty (expected an MCAP recording)")
    if not data.startswith(_MCAP_MAGIC):
        raise InputError(f"{path}: not an MCAP file (it does not start with the MCAP magic bytes)")

    from mcap.records import Channel, Message, Metadata, Schema

    records, recovered = _scan(data, path)
    recording = Recording(path=path)
    topics: dict[int, str] = {}
    raw_metadata: dict[str, dict[str, Any]] = {}
    samples: dict[int, dict[str, Any]] = {}
    messages = 0
    for offset, record in records:
        if isinstance(record, Metadata):
            merged = raw_metadata.setdefault(record.name, {})
            for key, text in record.metadata.items():
                try:
                    merged[key] = json.loads(text)
                except json.JSONDecodeError:
                    merged[key] = text  # written by another tool: keep the text
        elif isinstance(record, Channel):
            topics[record.id] = record.topic
        elif isinstance(record, Schema):
            pass
        elif isinstance(record, Message):
            topic = topics.get(record.channel_id)
            if topic is None:
                raise InputError(f"{path}: message at byte {offset} on channel {record.channel_id} that was never "
                                 "declared (not a recording canloop can read)")
            messages += 1
            recording.topics[topic] = recording.topics.get(topic, 0) + 1
            is_ours = topic in (FRAMES_TOPIC, sample_topic, actuation_topic) or (
                topic.startswith(EVENTS_TOPIC_PREFIX) and topic.endswith(EVENTS_TOPIC_SUFFIX))
            if not is_ours:
                continue
            try:
                payload = json.loads(record.data)
            except (json.JSONDecodeError, UnicodeDecodeError):
                raise InputError(f"{path}: message on {topic} in the chunk at byte {offset} is not JSON") from None
            payload["log_time_ns"] = record.log_time
            if topic == FRAMES_TOPIC:
                recording.frames.append(payload)
            elif topic == sample_topic:
                sample = samples.setdefault(int(payload["k"]), dict.fromkeys(MERGED_SAMPLE_FIELDS))
                _merge_sample(sample, payload, ("k", "t_sample_s") + SAMPLE_FIELDS)
            elif topic == actuation_topic:
                sample = samples.setdefault(int(payload["k"]), dict.fromkeys(MERGED_SAMPLE_FIELDS))
                _merge_sample(sample, payload, ("k", "t_sample_s", "tau_injected_s", "t_actuation_s",
                                                "actuation_delay_s", "actuation_error_s", "overrun"))
            else:
                recording.events.append(payload)
    recording.frames.sort(key=lambda frame: (frame["log_time_ns"], frame["header"]["seq"]))
    recording.events.sort(key=lambda event: event["log_time_ns"])
    recording.samples = [samples[k] for k in sorted(samples)]

    metadata: dict[str, Any] = dict(raw_metadata.pop("run", {}))
    metadata.update(raw_metadata)
    recording.metadata = metadata
    if loop is not None:
        _select_loop(recording, loop)
    recording.recovered = {
        "complete": recovered["complete"],
        "messages": messages,
        "truncated_at_bytes": recovered["truncated_at_bytes"],
        "chunks": recovered["chunks"],
        "bytes": len(data),
    }
    return recording


def network_loops(metadata: dict[str, Any]) -> list[str]:
    """The loops of a network recording (its ``loop.LOOP`` metadata, :mod:`canloop.network.recording`), sorted;
    empty for a single loop's recording."""
    return sorted(key[len("loop."):] for key, value in metadata.items()
                  if key.startswith("loop.") and isinstance(value, dict))


def network_loop_hint(recording: Recording) -> str | None:
    """What to say when a reader of one loop is given a network recording without a loop: None for a single
    loop's recording, or for one already read as one of its loops."""
    loops = network_loops(recording.metadata)
    if not loops or "network_loop" in recording.metadata:
        return None
    return (f"{recording.path}: a network recording of {len(loops)} loops ({', '.join(loops)}): choose one with "
            f"--network-loop LOOP")


def _select_loop(recording: Recording, loop: str) -> None:
    """Make ``recording``, read with loop ``loop``'s channels, that loop's: its configuration (``loop.LOOP``) as
    ``config`` and the name as ``network_loop`` in the metadata, and its samples' instants in the loop's own time
    (t = 0 at its sensor's first release, which is ``network_loop_phase_s`` in the network's time). An
    InputError when it has no such loop."""
    loops = network_loops(recording.metadata)
    if not loops:
        raise InputError(f"{recording.path}: not a network recording (no loop.LOOP metadata), so there is no loop "
                         f"{loop!r} to choose: leave --network-loop out")
    if loop not in loops:
        raise InputError(f"{recording.path}: no loop {loop!r} in this network recording (its loops: "
                         f"{', '.join(loops)})")
    recording.metadata["config"] = recording.metadata[f"loop.{loop}"]
    recording.metadata["network_loop"] = loop
    # the loop's own time: its run (canloop.network.run.run_loop) starts at its sensor's first release, t_0 in
    # the network's time, where the recording stamps its samples
    phase = recording.samples[0]["t_sample_s"] if recording.samples and recording.samples[0]["k"] == 0 else None
    if phase:
        for sample in recording.samples:
            for key in ("t_sample_s", "t_actuation_s"):
                if sample.get(key) is not None:
                    sample[key] -= phase
    recording.metadata["network_loop_phase_s"] = phase or 0.0


def raw_messages(path: str | os.PathLike[str]) -> list[tuple[str, str, bytes, int, bytes]]:
    """Every message of an MCAP file as ``(topic, schema name, schema bytes, log_time_ns, data)``, in log-time
    order, complete or truncated (the same recovery as :func:`read_recording`; the same InputErrors)."""
    from mcap.records import Channel, Message, Schema

    path = Path(path)
    read_recording(path)  # the checks and their one-line errors (missing, empty, not MCAP, undeclared channel)
    records, _ = _scan(path.read_bytes(), path)
    schemas: dict[int, Any] = {}
    channels: dict[int, Any] = {}
    out = []
    for _offset, record in records:
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Message):
            channel = channels[record.channel_id]
            schema = schemas.get(channel.schema_id)
            out.append((channel.topic, schema.name if schema else "", bytes(schema.data) if schema else b"",
                        int(record.log_time), bytes(record.data)))
    out.sort(key=lambda item: item[3])
    return out


def record_trace(trace: Any, path: str | os.PathLike[str], metadata: dict[str, Any] | None = None) -> Path:
    """Write a virtual-time run (:class:`canloop.sim.loop.Trace`) as a recording: its config, seed and per-sample
    signals (``/loop/sample``, ``/loop/actuation``), with experiment time as log time (``t0_ns`` = 0). The
    virtual-time runtime has no raw frames, so ``/can/frames`` stays empty; NaN entries (a sample that produced
    nothing) are stored as null."""
    config = trace.config
    meta = {"config": config.to_json(), "seed": config.seed, "runtime": "virtual-time",
            "ise_simulated": float(trace.ise), **(metadata or {})}
    with Recorder(path, meta) as rec:
        for k in range(len(trace.t)):
            def number(array: Any) -> float | None:
                value = float(array[k])
                return value if math.isfinite(value) else None

            t_k = float(trace.t[k])
            rec.sample({
                "k": k, "t_sample_s": t_k, "r": number(trace.r), "y": number(trace.y), "u": number(trace.u),
                "theta": [float(v) for v in trace.theta[k]], "tau_injected_s": number(trace.tau_injected),
                "t_actuation_s": number(trace.t_act),
            })
    return Path(path)
