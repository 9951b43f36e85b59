"""The loopback side channels of a run: the plant's analogue I/O and the nodes' records. Not the CAN bus.

Both are ``AF_UNIX`` ``SOCK_SEQPACKET`` sockets (connection-oriented, message boundaries kept, in order, never
leaving the host and never visible to ``candump``/``canloop dump``), one listening socket per server:

``plant``     the plant process serves the sensor's analogue input and takes the actuator's analogue output:

              * ``R`` k, t      -> reply y_measured, y_true: the plant output at experiment time t (the sensor's
                                   actual sampling instant), as the sensor reads it and as it truly is;
              * ``W`` k, t, u   -> (no reply): u is applied from experiment time t (the actuator's actual
                                   actuation instant) on.

              Binary (``struct``, little-endian), a few microseconds per message.

``recorder``  nodes send their decoded signals and events to the recorder: each call of
              :class:`canloop.recording.sink.RecordSink` as one JSON object (``{"type": "sample", "sample":
              {...}}``, ``{"type": "event", "node", "kind", "t_s", "detail"}``, ``{"type": "frame", "node",
              "t_s", "direction", "frame": {...}}``, the frame's fields as the recording stores them), which
              the recorder's :meth:`~canloop.realtime.recorder.RecordAssembler.handle` turns back into that
              call. The nodes send no frames here: the recorder hears the CAN bus itself. A node never blocks
              on this channel: a record that does not fit the socket buffer (a stalled recorder) is dropped and
              counted, and the node reports the count in its ``stop`` event.

Addresses: a socket file ``<run dir>/<name>.sock`` when the path fits ``sun_path`` (108 bytes), else the Linux
abstract namespace (``\\0canloop-<hash of the run dir>-<name>``), which leaves no file behind.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import select
import socket
import struct
import time
from pathlib import Path
from typing import Any

_READ = struct.Struct("<cqd")  # b"R", k, t
_WRITE = struct.Struct("<cqdd")  # b"W", k, t, u
_REPLY = struct.Struct("<dd")  # y_measured, y_true
_SUN_PATH_MAX = 107


def address(run_dir: str | os.PathLike[str], name: str) -> str:
    """The address of server ``name`` of the run in ``run_dir`` (see the module docstring)."""
    path = str(Path(run_dir).resolve() / f"{name}.sock")
    if len(path.encode()) <= _SUN_PATH_MAX:
        return path
    digest = hashlib.sha1(str(Path(run_dir).resolve()).encode()).hexdigest()[:16]
    return f"\0canloop-{digest}-{name}"


def listen(addr: str, backlog: int = 8) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    if not addr.startswith("\0"):
        try:
            os.unlink(addr)
        except FileNotFoundError:
            pass
    sock.bind(addr)
    sock.listen(backlog)
    return sock


def connect(addr: str, timeout_s: float = 30.0, should_stop=None) -> socket.socket:
    """Connect to a server, waiting (up to ``timeout_s``) for it to start listening."""
    deadline = time.monotonic() + timeout_s
    while True:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            sock.connect(addr)
            return sock
        except (FileNotFoundError, ConnectionRefusedError):
            sock.close()
            if time.monotonic() > deadline or (should_stop is not None and should_stop()):
                raise TimeoutError(f"no server listening on {addr!r} after {timeout_s:g} s") from None
            time.sleep(0.01)


class MessageServer:
    """A listening seqpacket socket and its connections; :meth:`poll` returns the messages that arrived."""

    def __init__(self, addr: str, max_message: int = 65536):
        self.addr = addr
        self.sock = listen(addr)
        self.conns: list[socket.socket] = []
        self.max_message = max_message

    def poll(self, timeout_s: float | None) -> list[tuple[socket.socket, bytes]]:
        ready, _, _ = select.select([self.sock, *self.conns], [], [], timeout_s)
        out: list[tuple[socket.socket, bytes]] = []
        for sock in ready:
            if sock is self.sock:
                conn, _ = self.sock.accept()
                self.conns.append(conn)
                continue
            while True:  # everything that is queued on this connection, without blocking
                try:
                    data = sock.recv(self.max_message, socket.MSG_DONTWAIT)
                except BlockingIOError:
                    break
                except OSError:
                    data = b""
                if not data:  # peer closed
                    self.conns.remove(sock)
                    sock.close()
                    break
                out.append((sock, data))
        return out

    def close(self) -> None:
        for conn in self.conns:
            conn.close()
        self.sock.close()
        if not self.addr.startswith("\0"):
            try:
                os.unlink(self.addr)
            except FileNotFoundError:
                pass


# --- plant I/O ---------------------------------------------------------------------------------------------


def decode_plant_request(data: bytes) -> tuple[str, int, float, float | None]:
    """(op, k, t, u) of a plant request; ``ValueError`` for anything else."""
    if len(data) == _READ.size and data[:1] == b"R":
        _, k, t = _READ.unpack(data)
        return "R", k, t, None
    if len(data) == _WRITE.size and data[:1] == b"W":
        _, k, t, u = _WRITE.unpack(data)
        return "W", k, t, u
    raise ValueError(f"not a plant request: {data[:16]!r} ({len(data)} bytes)")


def encode_plant_reply(y_measured: float, y_true: float) -> bytes:
    return _REPLY.pack(y_measured, y_true)


class PlantClient:
    """The sensor's and the actuator's end of the plant I/O channel (same interface as an in-process plant)."""

    def __init__(self, addr: str, timeout_s: float = 30.0, should_stop=None):
        self.sock = connect(addr, timeout_s, should_stop)

    def read(self, k: int, t: float) -> tuple[float, float]:
        """(y as the sensor reads it, true y) at experiment time t."""
        self.sock.sendall(_READ.pack(b"R", k, t))
        data = self.sock.recv(64)
        if len(data) != _REPLY.size:
            raise ConnectionError("the plant closed its I/O channel" if not data else "bad reply from the plant")
        return _REPLY.unpack(data)

    def write(self, k: int, t: float, u: float) -> None:
        self.sock.sendall(_WRITE.pack(b"W", k, t, u))

    def close(self) -> None:
        self.sock.close()


# --- records -----------------------------------------------------------------------------------------------


class RecordClient:
    """A node's end of the record side channel, a :class:`~canloop.recording.sink.RecordSink`. Never blocks,
    never raises: drops (and counts) instead."""

    def __init__(self, addr: str, timeout_s: float = 30.0, should_stop=None):
        self.dropped = 0
        self.sent = 0
        try:
            self.sock: socket.socket | None = connect(addr, timeout_s, should_stop)
        except TimeoutError:
            self.sock = None

    def _send(self, obj: dict[str, Any]) -> None:
        if self.sock is None:
            self.dropped += 1
            return
        data = json.dumps(obj, separators=(",", ":"), allow_nan=False, default=float).encode()
        try:
            self.sock.send(data, socket.MSG_DONTWAIT)
            self.sent += 1
        except BlockingIOError:
            self.dropped += 1
        except OSError as err:  # recorder gone: keep the loop running, count what is lost
            if err.errno not in (errno.EPIPE, errno.ECONNRESET, errno.ENOTCONN, errno.ECONNREFUSED):
                raise
            self.sock.close()
            self.sock = None
            self.dropped += 1

    def sample(self, part: dict[str, Any]) -> None:
        self._send({"type": "sample", "sample": _finite(part)})

    def event(self, node: str, kind: str, t_s: float | None, detail: dict[str, Any] | None = None) -> None:
        self._send({"type": "event", "node": node, "kind": kind, "t_s": t_s, "detail": _finite(detail or {})})

    def frame(self, msg: Any, t_s: float, node: str = "recorder", direction: str = "rx") -> None:
        from canloop.recording.mcapfile import frame_fields

        fields = {**frame_fields(msg, msg.channel or ""), "timestamp": msg.timestamp}
        self._send({"type": "frame", "node": node, "t_s": t_s, "direction": direction, "frame": fields})

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None


def _finite(obj: Any) -> Any:
    """NaN/inf -> None, recursively (JSON has no NaN; the recording stores null)."""
    if isinstance(obj, float):
        return obj if obj == obj and obj not in (float("inf"), float("-inf")) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj
