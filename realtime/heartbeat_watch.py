"""The launcher's heartbeat consumer on the bus itself: a thread that hears every node's heartbeat and says which
one went silent (:class:`~canloop.nodes.heartbeat.HeartbeatConsumer` holds the rule).

A heartbeat's instant is its receive timestamp (the kernel's wall clock on SocketCAN and udp_multicast) mapped to
experiment time, and the silence is judged only once the socket is drained, so a launcher that is itself late to
read the bus (a loaded host) never takes its own lateness for a node's silence; the thread therefore runs at a
lower priority than the nodes (:data:`WATCH_NICE`): under a flood it reads every frame too, and on a host where the
nodes have no real-time priority (``--rt off``) it would otherwise take CPU from them (measured with the campaign's
process-flood on this 2-core machine at load 10, ``--rt off``: 2 of 4 runs survived with the thread at normal
priority, 4 of 4 at nice 10, as 4 of 4 did before the supervision existed). Frames are checked as every
receiver checks them (:class:`canloop.busconf.codec.Receiver`: DBC, E2E, freshness): a forged or replayed
heartbeat does not keep a dead node alive.
"""

from __future__ import annotations

import os
import threading
import time
from typing import Any, Callable

from canloop.nodes.heartbeat import HeartbeatChange, HeartbeatConsumer, consumer_timeout_s

#: nice value of the supervision thread: it reads every frame on the bus, so it yields to the loop's processes
#: (its lateness cannot raise a false alarm: silences are judged on receive timestamps, after draining the socket)
WATCH_NICE = 10

#: the DBC node of each supervised process, and back
DBC_NODE_OF = {"sensor": "Sensor", "controller": "Controller", "actuator": "Actuator", "recorder": "Monitor"}
PROCESS_OF = {dbc: process for process, dbc in DBC_NODE_OF.items()}


class HeartbeatWatch:
    """Feeds the heartbeats heard on ``bus`` to a consumer of every process in :data:`DBC_NODE_OF`.

    ``now_s`` returns the present experiment time; ``t0_wall_ns`` and ``speed`` map receive timestamps to it.
    :meth:`changes` hands over (and forgets) what was noticed since the last call; thread-safe.
    """

    def __init__(self, bus: Any, now_s: Callable[[], float], t0_wall_ns: int, speed: float,
                 poll_s: float = 0.02) -> None:
        from canloop.busconf.codec import FrameCodec, Receiver
        from canloop.realtime.drivers import heartbeat_period_s

        self.bus = bus
        self.now_s = now_s
        self.t0_wall_ns = int(t0_wall_ns)
        self.speed = float(speed)
        self.poll_s = poll_s
        names = [f"{node}Heartbeat" for node in DBC_NODE_OF.values()]
        codec = FrameCodec()
        self.receiver = Receiver(codec, messages=names)
        self._ids = {codec.spec(name).frame_id for name in names}
        period = heartbeat_period_s()
        self.consumer = HeartbeatConsumer(tuple(DBC_NODE_OF.values()), period, start_s=0.0,
                                          timeout_s=consumer_timeout_s(period, self.speed))
        self._lock = threading.Lock()
        self._changes: list[HeartbeatChange] = []
        self._stop = threading.Event()
        self.errors = 0
        self.thread = threading.Thread(target=self._run, name="launcher-heartbeats", daemon=True)

    @property
    def timeout_s(self) -> float:
        return self.consumer.timeout_s

    def start(self) -> "HeartbeatWatch":
        self.thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self.thread.join(2.0)

    def expect_boot(self, process: str) -> None:
        """``process`` is being restarted: do not call it lost before its new instance has booted."""
        node = DBC_NODE_OF[process]
        with self._lock:
            self.consumer.expect_boot(node, self.now_s())
            # the new instance's index may jump past the guard's window (a restart takes a second of wall time)
            self.receiver.guard.reset(f"{node}Heartbeat")

    def changes(self) -> list[HeartbeatChange]:
        with self._lock:
            out, self._changes = self._changes, []
        return out

    def _time_of(self, msg: Any) -> float:
        if msg.timestamp:
            return (msg.timestamp * 1e9 - self.t0_wall_ns) * self.speed / 1e9
        return self.now_s()

    def _handle(self, msg: Any) -> None:
        from canloop.busconf.codec import FrameRejected

        if msg.arbitration_id not in self._ids or msg.is_extended_id:
            return
        with self._lock:
            try:
                heartbeat = self.receiver.receive(msg)
            except FrameRejected:
                return
            if heartbeat is None:
                return
            change = self.consumer.heard(heartbeat, self._time_of(msg))
            if change is not None:
                self._changes.append(change)

    def _run(self) -> None:
        try:  # below the nodes: a launcher busy reading a flood must not take the CPU from the loop (Linux: per thread)
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), WATCH_NICE)
        except (AttributeError, OSError):
            pass
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(self.poll_s)
                while msg is not None:
                    self._handle(msg)
                    msg = self.bus.recv(0)
            except Exception:  # a malformed datagram on the fallback bus must not end the supervision
                self.errors += 1
                time.sleep(self.poll_s)
                continue
            now = self.now_s()
            if now < 0:
                continue
            with self._lock:
                self._changes.extend(self.consumer.check(now))
