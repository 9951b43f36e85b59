"""Warm-up before t = 0: each node's real code path, run on throwaway objects, so that the first samples after
t = 0 cost what the others cost.

Why (issue 26): the first samples after t = 0 were the late ones. Traced in the recordings and in a fresh process
(``benchmarks/bench_timing.py`` prints the first samples apart): the controller's first Measurement frame took
2-10 ms against 0.2-0.5 ms for the next ones, because its first call paid, inside the sample, for what only the
first call does: the frame's decode path and its E2E check (the warm-up before only encoded), the controller's
steps and first design through :class:`canloop.nodes.steps.ControllerNode` (the warm-up before called the bare
controller), the record's JSON path, and under ``--loss`` the loss schedule (drawn lazily on the first frame:
2-6 ms; the drivers now draw it when built). The actuator's and the sensor's first samples paid the same kind of
first-call costs (the Receiver, the actuation steps, the heartbeat's first encode).

What :func:`warm_up` does: builds a driver of the node's kind on the run's :class:`~canloop.config.setup.LoopSetup`
with a bus, plant and record sink that go nowhere (:class:`NullBus`, :class:`NullPlant`, :class:`NullSink`, which
serialises a record as :class:`canloop.realtime.loopback.RecordClient` does and sends nothing) and a clock that
jumps to each deadline (:class:`WarmClock`), and drives it through its run loop's own methods for a few samples:
the sensor's ``run`` (every sample: its plant read, encode and send), the controller's ``handle_frame`` for frames
encoded as the sensor encodes them, the actuator's ``handle_frame`` then ``actuate_due``; every driver's heartbeat.
The run's own driver is built afterwards and starts pristine; the throwaway is then collected before
``gc.freeze()`` (:func:`canloop.realtime.clock.prepare_process`).
"""

from __future__ import annotations

import json
from typing import Any

#: samples the controller and actuator are driven through (the first design, the steady path, a sequence gap)
WARM_SAMPLES = 6


class NullBus:
    """A python-can bus that keeps nothing and receives nothing."""

    def send(self, msg: Any, timeout: float | None = None) -> None:
        self.last = msg

    def recv(self, timeout: float | None = None) -> None:
        return None


class NullPlant:
    """A plant port that reads a fixed y and forgets every write."""

    def read(self, k: int, t: float) -> tuple[float, float]:
        return 0.1 * (k % 5), 0.1 * (k % 5)

    def write(self, k: int, t: float, u: float) -> None:
        self.last = (k, t, u)


class NullSink:
    """A record sink that serialises every record as the record channel does (JSON), and sends nothing."""

    dropped = 0
    sent = 0

    def sample(self, part: dict[str, Any]) -> None:
        from canloop.realtime.loopback import _finite as finite

        json.dumps({"type": "sample", "sample": finite(part)}, separators=(",", ":"), allow_nan=False, default=float)

    def event(self, node: str, kind: str, t_s: float | None, detail: dict[str, Any] | None = None) -> None:
        from canloop.realtime.loopback import _finite as finite

        json.dumps({"type": "event", "node": node, "kind": kind, "t_s": t_s, "detail": finite(detail or {})},
                   separators=(",", ":"), allow_nan=False, default=float)


class WarmClock:
    """Experiment time that moves only when a driver sleeps (it jumps to the deadline)."""

    speed = 1.0

    def __init__(self, t: float = 0.0, spin_ns: int = 0) -> None:
        self.t = t
        self.spin_ns = spin_ns

    def now(self) -> float:
        return self.t

    def sleep_until(self, t: float, spin_ns: int | None = None) -> float:
        self.t = max(self.t, t)
        return self.t

    def wall_seconds_until(self, t: float) -> float:
        return t - self.t


def warm_up(name: str, setup: Any, spin_ns: int) -> dict[str, Any]:
    """Run node ``name``'s real code path (module docstring) on throwaway objects; what was run, for the
    node's ready report."""
    from canloop.busconf.codec import FrameCodec
    from canloop.busconf.messages import Control, Measurement
    from canloop.realtime.clock import sleep_until_ns
    from canloop.realtime.drivers import ActuatorDriver, ControllerDriver, SensorDriver

    import time

    sleep_until_ns(time.monotonic_ns() + 2 * spin_ns, spin_ns)  # the ctypes sleep and the spin, once
    clock, bus, sink = WarmClock(0.0, spin_ns), NullBus(), NullSink()
    stop = lambda: False  # noqa: E731
    n = min(WARM_SAMPLES, setup.n)
    sender = FrameCodec()  # encodes as the sending node does: its counters are the frames' own
    if name == "sensor":
        driver = SensorDriver(setup, clock, bus, NullPlant(), sink, stop)
        driver.run()  # every sample: read, sample, encode, send, record, heartbeat
        return {"node": name, "samples": driver.samples}
    if name == "controller":
        driver = ControllerDriver(setup, clock, bus, sink, stop)
        for k in range(n):
            clock.sleep_until(k * setup.h + 5e-4)
            driver.handle_frame(sender.encode_payload(Measurement(k, 0.1 * k)))
            driver.timeout_due()
            driver.send_heartbeat()
        return {"node": name, "samples": n, "frames_sent": driver.frames_sent}
    if name == "actuator":
        driver = ActuatorDriver(setup, clock, bus, NullPlant(), sink, stop)
        for k in range(n):
            clock.sleep_until(k * setup.h + 1e-3)
            driver.handle_frame(sender.encode_payload(Control(k, 0.1 * k)))
            while driver.pending:
                driver.actuate_due()
            driver.next_deadline()
            driver.send_heartbeat()
        return {"node": name, "samples": n, "actuated": driver.actuated}
    raise ValueError(f"warm_up: no driver for node {name!r}")


# -- the rehearsal before each sample -------------------------------------------------------------------------

#: wall seconds before the next sampling instant at which a node rehearses (:class:`Rehearsal`): the rehearsal's
#: own CPU, cold, is at most about 1 ms (a controller's sample, measured by ``bench_timing.py``'s ``work_cpu_us``),
#: so it ends before the sampling instant, and the frame of the sample comes within a millisecond or two after it
REHEARSAL_LEAD_WALL_S = 0.002
#: the controller and the actuator wait for their rehearsal in a bus receive, which returns up to about 1.3 ms
#: after its timeout (python-can's udp_multicast selector takes whole milliseconds; measured in the node
#: processes): they aim this much earlier, so that they wake between the lead and 1.5 ms more before the instant
REHEARSAL_RECEIVE_SLACK_WALL_S = 0.0015
#: no rehearsal when the period is shorter than this in wall time (``--speed`` above about 16 for the paper's h):
#: samples that close keep the caches warm by themselves, and a rehearsal's CPU would be a twentieth of the period
REHEARSAL_MIN_PERIOD_WALL_S = 10 * REHEARSAL_LEAD_WALL_S


def rehearsal_on() -> bool:
    """Whether the node processes rehearse (``CANLOOP_REHEARSAL=0`` turns it off, for comparisons)."""
    import os

    return os.environ.get("CANLOOP_REHEARSAL", "1") != "0"


def rehearsal_wait_s(ahead_s: float, period_wall_s: float, slack_s: float) -> float | None:
    """The one timing rule of every process's rehearsal: wall seconds until it (<= 0: now) for an instant
    ``ahead_s`` away, aimed ``slack_s`` earlier for a wait that may overshoot (a receive's or a poll's timeout);
    None when it is skipped: the instant less than half the lead away, or the period shorter than
    :data:`REHEARSAL_MIN_PERIOD_WALL_S`."""
    if period_wall_s < REHEARSAL_MIN_PERIOD_WALL_S or ahead_s < 0.5 * REHEARSAL_LEAD_WALL_S:
        return None
    return ahead_s - REHEARSAL_LEAD_WALL_S - slack_s


class Rehearsal:
    """A node's last sample, run again on a throwaway twin just before the next one, so that the real sample's
    code and data paths are in the CPU's caches when its frame comes (the sensor: when its instant comes).

    Why (issue 26): between two samples (0.1-0.3 s of wall time) the caches go cold, and every part of a node's
    critical path costs 3-7 times its hot figure (``docs/benchmarks.md``, "The critical path"). The twin is a
    driver of the node's kind on a :class:`NullBus`, :class:`NullSink` and :class:`NullPlant` (a
    :class:`WarmClock` set to each frame's instant), fed the very frames the node handled, in order, one sample
    later: it follows the node's own state one sample behind, so it takes the same code paths (the same
    supervision branches, a design of the same conditioning) and touches objects of the same shapes, and nothing
    it does reaches the bus, the plant or the recording. It never changes what the node computes: the node's
    objects are not touched. A twin that raises is dropped (``failed``) and the node goes on without it.
    """

    def __init__(self, name: str, setup: Any, spin_ns: int = 0) -> None:
        from canloop.realtime.drivers import ActuatorDriver, ControllerDriver, SensorDriver

        self.name = name
        self.clock, self.bus, sink = WarmClock(float("-inf"), 0), NullBus(), NullSink()
        stop = lambda: False  # noqa: E731
        if name == "sensor":  # noted: (k, y) of each sample; rehearsed: the sample's quantisation and encode
            self.twin = SensorDriver(setup, self.clock, self.bus, NullPlant(), sink, stop)
        elif name == "controller":
            self.twin = ControllerDriver(setup, self.clock, self.bus, sink, stop)
        elif name == "actuator":
            self.twin = ActuatorDriver(setup, self.clock, self.bus, NullPlant(), sink, stop)
        else:
            raise ValueError(f"Rehearsal: no twin for node {name!r}")
        self.frames: list[tuple[float, Any]] = []  # (t_rx, frame) handled by the node since the last rehearsal
        self.rehearsals = 0
        self.skipped = 0  # samples whose rehearsal would have come too near their instant
        self.failed: str | None = None

    def note(self, t_rx: float, msg: Any) -> None:
        """The node handled ``msg`` at experiment time ``t_rx`` (the sensor: sampled (k, y) at t_k)."""
        self.frames.append((t_rx, msg))

    def rehearse(self) -> None:
        """Feed the twin the frames noted since the last rehearsal, at their instants, as the node handled them."""
        frames, self.frames = self.frames, []
        if self.failed is not None or not frames:
            return
        twin = self.twin
        try:
            for t_rx, msg in frames:
                self.clock.sleep_until(t_rx)
                if self.name == "sensor":
                    m = twin.sensor.sample(*msg)
                    if m is not None:
                        twin.bus.send(twin.codec.encode_payload(m))
                    continue
                twin.handle_frame(msg)
                if self.name == "actuator":
                    while twin.pending:
                        twin.actuate_due()
        except Exception as err:  # never the node's business: it runs on without the twin
            self.failed = f"{type(err).__name__}: {err}"
            return
        self.rehearsals += 1

    def report(self) -> dict[str, Any]:
        return {"rehearsals": self.rehearsals, "skipped": self.skipped, "failed": self.failed}
