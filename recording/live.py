"""The recording, served live: the same channels, JSON schemas and payloads as the MCAP file
(:mod:`.mcapfile`), over Foxglove's WebSocket protocol, with the foxglove-sdk package.

:class:`LiveServer` is what ``canloop run --live`` (``scripts/up.sh --live``) hands the recorder's
:class:`~canloop.recording.mcapfile.Recorder`: every message the recorder writes to the file it also logs on a
channel of the same topic and schema (``/can/frames``, ``/loop/sample``, ``/loop/actuation``,
``/nodes/<node>/events``), with the same log time. ``canloop replay FILE.mcap --live`` serves a finished recording
the same way (:func:`advertise_recording`, :func:`publish_recording`). Opening Foxglove on ``ws://127.0.0.1:PORT`` (Open connection, Foxglove
WebSocket) shows the channels with their schemas, nothing to configure; ``docs/foxglove-layout.json`` arranges the
useful panels.

The server binds the loopback address by default (:data:`DEFAULT_HOST`): the live view is then reachable from
this machine only. Binding another address (``--live-host``) is the caller's explicit choice, and the command
says so when it starts. A client that subscribes late gets the messages from then on (Foxglove's protocol has no
history); the recording has them all.
"""

from __future__ import annotations

import json
import threading
from typing import Any

from canloop.errors import InputError

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
SUBPROTOCOL = "foxglove.sdk.v1"  # what foxglove-sdk's server speaks (it also accepts foxglove.websocket.v1)


def is_loopback(host: str) -> bool:
    import ipaddress

    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class LiveServer:
    """A Foxglove WebSocket server (foxglove-sdk) on ``host:port`` (port 0: any free port, see :attr:`port`)."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, name: str = "canloop") -> None:
        import foxglove

        if not 0 <= int(port) <= 65535:
            raise InputError(f"live view port {port}: must be 0..65535 (0: any free port)")
        self.host = host
        self._foxglove = foxglove
        self._context = foxglove.Context()  # only canloop's channels, never the SDK's global context
        self._channels: dict[str, Any] = {}
        self._lock = threading.Lock()
        self._subscribed = threading.Event()
        self.published = 0
        listener = _Listener(self._subscribed)
        try:
            self._server = foxglove.start_server(name=name, host=host, port=int(port), context=self._context,
                                                 server_listener=listener)
        except RuntimeError as err:  # FoxgloveError: address in use, unknown host, ...
            reason = str(err).split(": ", 1)[-1]
            raise InputError(f"live view on {host}:{port}: cannot serve ({reason})") from None
        self._listener = listener  # the server holds a reference too; keep ours for its lifetime

    @property
    def port(self) -> int:
        return int(self._server.port)

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def advertise(self, topic: str, schema_name: str) -> None:
        """Offer ``topic`` to clients with the recording's JSON schema ``schema_name`` (idempotent)."""
        from canloop.recording.mcapfile import SCHEMAS

        self._channel(topic, schema_name, json.dumps(SCHEMAS[schema_name]).encode())

    def advertise_recording_channels(self, nodes: Any) -> None:
        """Every channel a recording of ``nodes`` will have, offered now: a client that connects then sees them
        all in its first ``advertise`` and subscribes once (a channel created while a client is subscribing to
        another one can be answered "Unknown channel ID" by the server: seen with foxglove-sdk 0.30)."""
        from canloop.recording.mcapfile import (ACTUATION_TOPIC, EVENTS_TOPIC_PREFIX, EVENTS_TOPIC_SUFFIX, FRAMES_TOPIC,
                                                SAMPLE_TOPIC)

        for topic, schema in ((FRAMES_TOPIC, "canloop.CanFrame"), (SAMPLE_TOPIC, "canloop.LoopSample"),
                              (ACTUATION_TOPIC, "canloop.LoopActuation")):
            self.advertise(topic, schema)
        for node in nodes:
            self.advertise(f"{EVENTS_TOPIC_PREFIX}{node}{EVENTS_TOPIC_SUFFIX}", "canloop.NodeEvent")

    def _channel(self, topic: str, schema_name: str, schema: bytes) -> Any:
        with self._lock:
            channel = self._channels.get(topic)
            if channel is None:
                fox = self._foxglove
                channel = fox.Channel(topic, schema=fox.Schema(name=schema_name, encoding="jsonschema", data=schema),
                                      message_encoding="json", context=self._context)
                self._channels[topic] = channel
            return channel

    def publish(self, topic: str, schema_name: str, log_time_ns: int, data: bytes,
                schema: bytes | None = None) -> None:
        """Log one JSON message (the recording's bytes) on ``topic`` at ``log_time_ns``."""
        if schema is None:
            from canloop.recording.mcapfile import SCHEMAS

            schema = json.dumps(SCHEMAS[schema_name]).encode()
        self._channel(topic, schema_name, schema).log(data, log_time=int(log_time_ns))
        self.published += 1

    def wait_for_subscriber(self, timeout_s: float | None = None) -> bool:
        """Block until a client has subscribed to a channel (True), or the timeout passed (False)."""
        return self._subscribed.wait(timeout_s)

    def close(self) -> None:
        self._server.stop()


class _Listener:
    """foxglove-sdk's ServerListener protocol: only the first subscription matters here."""

    def __init__(self, subscribed: threading.Event) -> None:
        self._subscribed = subscribed

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self._subscribed.set()

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        pass


def advertise_recording(server: LiveServer, path: Any) -> list[tuple[str, str, bytes, int, bytes]]:
    """Offer the channels of the recording at ``path`` (its own topics and schemas,
    :func:`canloop.recording.mcapfile.raw_messages`) and return its messages, for :func:`publish_recording`."""
    from canloop.recording.mcapfile import raw_messages

    messages = raw_messages(path)
    for topic, schema_name, schema, _log_time, _data in messages:
        server._channel(topic, schema_name, schema)
    return messages


#: wall seconds between a client's first subscription and the first message, so that a client subscribing to
#: several channels in one request is subscribed to all of them when the replay starts
SUBSCRIBE_GRACE_S = 0.3


def publish_recording(server: LiveServer, messages: list[tuple[str, str, bytes, int, bytes]], speed: float = 1.0,
                      should_stop: Any = None) -> int:
    """Publish a recording's messages (:func:`advertise_recording`) on ``server`` in log-time order, spaced as
    recorded divided by ``speed``, each with its recorded log time, so that the live view of a replay is the
    recording, message for message; returns how many were sent."""
    import time

    if not messages:
        return 0
    first_log = messages[0][3]
    time.sleep(SUBSCRIBE_GRACE_S)
    start = time.monotonic()
    sent = 0
    for topic, schema_name, schema, log_time, data in messages:
        if should_stop is not None and should_stop():
            break
        due = start + (log_time - first_log) / 1e9 / speed
        while True:
            left = due - time.monotonic()
            if left <= 0 or (should_stop is not None and should_stop()):
                break
            time.sleep(min(left, 0.05))
        server.publish(topic, schema_name, log_time, data, schema)
        sent += 1
    return sent
