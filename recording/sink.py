"""The one record interface: :class:`RecordSink`, what every producer of a run's records writes to and every
record backend implements, with one shape per kind of record.

Times are experiment seconds (since the experiment's t = 0, the time of the paper's figures) everywhere; only a
backend that stores a clock reading maps them to one (the MCAP :class:`~canloop.recording.mcapfile.Recorder`:
``log_time = t0_ns + round(t_s * 1e9)``), so the time base of a recording is set in one place.

``sample(part)``
    (part of) sample k: a dict with ``k``, ``t_sample_s``, any of the signals the Recorder names
    (``SAMPLE_FIELDS``, ``ACTUATION_FIELDS``) and ``node``, who recorded it;
``event(node, kind, t_s, detail=None)``
    an event of ``node`` (``kind``: lowercase words joined by ``_``; ``detail``: a JSON object, its ``k`` the
    event's sample) at ``t_s``, or, with ``t_s`` None, at the latest instant recorded so far;
``frame(msg, t_s, node="recorder", direction="rx")``
    a control-network frame (a ``can.Message``) that ``node`` heard (``rx``) or sent (``tx``) at ``t_s``;
``close()``
    nothing more will come: write what is held, release what is open.

The implementations: the MCAP file (:class:`canloop.recording.mcapfile.Recorder`), memory
(:class:`canloop.realtime.recorder.MemoryBackend`), the recorder's assembly of a sample's parts in front of
either (:class:`canloop.realtime.recorder.RecordAssembler`), a node process's end of the record channel, which
carries each call to the recorder as one JSON message (:class:`canloop.realtime.loopback.RecordClient`), and
:class:`NullSink`, which keeps nothing (a node driven without a recorder).
"""

from __future__ import annotations

from typing import Any, Protocol


class RecordSink(Protocol):
    def sample(self, part: dict[str, Any]) -> None: ...

    def event(self, node: str, kind: str, t_s: float | None, detail: dict[str, Any] | None = None) -> None: ...

    def frame(self, msg: Any, t_s: float, node: str = "recorder", direction: str = "rx") -> None: ...

    def close(self) -> None: ...


class NullSink:
    """A :class:`RecordSink` that keeps nothing."""

    def sample(self, part: dict[str, Any]) -> None:
        pass

    def event(self, node: str, kind: str, t_s: float | None, detail: dict[str, Any] | None = None) -> None:
        pass

    def frame(self, msg: Any, t_s: float, node: str = "recorder", direction: str = "rx") -> None:
        pass

    def close(self) -> None:
        pass
