"""The wall-clock runtime: drivers that run the sensor, controller and actuator objects on the real clock.

The node logic is the loop's steps (:mod:`canloop.nodes.steps`) that :func:`canloop.sim.loop.simulate` calls in
virtual time, built the same way from the same :class:`~canloop.config.experiment.ExperimentConfig`
(:class:`canloop.config.setup.LoopSetup`); a driver supplies only the clock and the transport. For each sample:

1. sensor, at t_k = k h on the absolute schedule (:meth:`canloop.realtime.clock.Clock.sleep_until`): read y(t_k) from
   the plant's analogue input, ``SensorNode.sample``, send the Measurement frame;
2. controller, on each Measurement frame: ``ControllerNode.measurement`` (the timeout first when its deadline
   passed), send the Control frame (and, when the actuator's watchdog action is ``substitute``, the Substitute
   frame right behind it); at a measurement's deadline ``ControllerNode.timeout``;
3. actuator, on each Control frame: ``ActuatorNode.control`` (due at t_k + tau_k, tau_k of the injected sequence
   ``parse_delay(delay).values(n, seed, h)``, or at once when the frame comes after that instant: an overrun);
   at the due instant (absolute sleep with a busy-wait tail) ``ActuatorNode.write`` and write u to the plant; at
   the watchdog's deadline ``ActuatorNode.watchdog``.

A driver only needs a python-can bus (``send``/``recv``), a plant port (``read(k, t) -> (y, y_true)``,
``write(k, t, u)``), a record sink (:class:`canloop.recording.sink.RecordSink`: the driver records its samples
and its events under its node's name, ``event(name, kind, t_s, detail)``), a
:class:`~canloop.realtime.clock.Clock` and a stop flag. The node processes give it a udp_multicast or SocketCAN bus and
loopback sockets (:mod:`canloop.realtime.node_main`); the in-process runtime gives it python-can's virtual
bus, a shared in-memory plant and threads (:mod:`canloop.realtime.inprocess`).

Frames are encoded and checked by :mod:`canloop.busconf.codec` (DBC layout, AUTOSAR E2E profile 2, sequence
guard); a rejected frame is an event with its reason, never applied. Timing is in experiment seconds
throughout (``--speed S``: the clock runs S times faster).

Frame loss (``cfg.bus_faults.loss``, ``--loss``): the receiving driver drops, on arrival, the frames the
simulation's bus drops (:attr:`~canloop.config.setup.LoopSetup.lost_frames`, one schedule drawn from the seed), so
the emulation loses the same frames as the simulation of the same configuration; each is an ``injected_loss``
event. The other bus faults are the virtual-time campaign's (:func:`not_emulated`).

The actuator's watchdog (``cfg.watchdog``, :class:`~canloop.nodes.actuator.WatchdogSettings`) is checked at its
deadline like any other timed action, with the simulation's rule (no trip after the experiment's end).

Heartbeats (:mod:`canloop.nodes.heartbeat`): every driver sends its node's heartbeat every period of experiment
time (the DBC's ``GenMsgCycleTime``, 1 s) when its sample work is done: the sensor right after its Measurement
frame (below the loop's priorities: :func:`canloop.realtime.clock.below_the_loop`), the controller after its
Control frame (or when no frame came for a poll interval), the actuator when no
actuation or watchdog deadline is within :data:`HEARTBEAT_QUIET_WALL_S`; ``BootUp`` first, ``Stopped`` last when
the driver ends cleanly. A heartbeat therefore never sits between a sampling instant and its control frame or its
actuation.

Hooks for supervision (issue 5): every driver has small methods (``handle_frame``, ``idle``, and the
actuator's ``next_deadline``) and keeps all state in attributes, and a restarted node resumes: the sensor starts
at the first sample whose instant is still ahead, the controller and actuator accept the next sample they are
given (the controller's sequence guard can be primed from the clock: :meth:`ControllerDriver.prime`).
"""

from __future__ import annotations

import heapq
import math
import time
from collections import Counter
from typing import Any, Callable, Protocol


from canloop.realtime import clock as wallclock
from canloop.realtime.warmup import (REHEARSAL_LEAD_WALL_S, REHEARSAL_MIN_PERIOD_WALL_S,
                                     REHEARSAL_RECEIVE_SLACK_WALL_S, rehearsal_wait_s)
from canloop.recording.sink import RecordSink
from canloop.config.setup import LoopSetup
from canloop.nodes.actuator import Actuation
from canloop.nodes.heartbeat import HeartbeatProducer
from canloop.busconf.messages import Actuated, Control, Measurement, Substitute

#: wall seconds a receiving loop waits at most before it looks at its stop flag and the clock again
POLL_WALL_S = 0.05
#: the actuator sends a due heartbeat only when its next deadline is at least this far away (wall seconds)
HEARTBEAT_QUIET_WALL_S = 0.002
#: the actuator leaves its receive wait this long (wall seconds) before an actuation's spin tail and sleeps the rest
#: in :meth:`~canloop.realtime.clock.Clock.sleep_until`: the Python path from the wait to the sleep (cold after the
#: 0.1-0.3 s between actuations: 0.1-0.2 ms) then runs before the deadline, not inside the spin tail (issue 26:
#: the on-time actuations 0.1-0.15 ms late, far from any other node's work, were that path plus the wake-up
#: exceeding the 0.2 ms tail). A frame that arrives in this last stretch is read after the actuation.
ACTUATION_WAKE_AHEAD_WALL_S = 0.001


def heartbeat_period_s(node: str = "Sensor") -> float:
    """The heartbeat period of a DBC node (``GenMsgCycleTime`` of its heartbeat message), experiment seconds."""
    from canloop.busconf.codec import default_codec

    period = default_codec().spec(f"{node}Heartbeat").cycle_time_s
    if not period:
        raise ValueError(f"the DBC gives {node}Heartbeat no GenMsgCycleTime")
    return period


def not_emulated(cfg) -> list[str]:
    """What of an :class:`~canloop.config.experiment.ExperimentConfig` the wall-clock runtimes do not reproduce
    (empty: all of it). Of the bus faults they emulate frame loss (:meth:`_Driver.injected_loss`); duplicates,
    reordering, corruption and intruders are the virtual-time campaign's (the process campaign starts real
    intruder processes instead); the plant effect ``packet_loss_rate`` is the virtual-time shorthand for lost
    Control frames (``bus_faults.loss`` with ``messages=("Control",)`` is the one the processes apply)."""
    faults = cfg.bus_faults
    gaps = [f"bus_faults.{name} = {getattr(faults, name)!r}" for name in ("duplicate", "reorder", "corrupt")
            if getattr(faults, name)]
    if faults.intruder is not None:
        gaps.append(f"bus_faults.intruder = {faults.intruder!r}")
    if cfg.effects.packet_loss_rate:
        gaps.append(f"effects.packet_loss_rate = {cfg.effects.packet_loss_rate!r} (use bus_faults.loss)")
    substitutes = cfg.watchdog is not None and cfg.watchdog.action == "substitute"
    if faults.loss and (cfg.acknowledge or cfg.measurement_timeout_s is not None or cfg.compensation.entry.info.reports_actuation
                        or substitutes):
        # the loss schedule is the loop's two frames per sample: no Actuated or Substitute frame, no predicted Control
        gaps.append("bus_faults.loss with acknowledgements, a measurement timeout, the measured compensator or "
                    "the watchdog's substitute action")
    return gaps


class PlantPort(Protocol):
    def read(self, k: int, t: float) -> tuple[float, float]: ...

    def write(self, k: int, t: float, u: float) -> None: ...


class EventMirror:
    """Turns a node object's ``events`` Counter into recorded events of ``node`` (one per increment, with sample k)."""

    def __init__(self, counter: Counter, sink: RecordSink, node: str, rename: dict[str, str] | None = None,
                 skip: tuple[str, ...] = ()):
        self.counter = counter
        self.sink = sink
        self.node = node
        self.rename = rename or {}
        self.skip = skip
        self.seen: Counter = Counter(counter)
        self._seen_total = self.counter.total()

    def sync(self, t_s: float, k: int | None) -> None:
        total = self.counter.total()
        if total == self._seen_total:  # counts only grow: nothing new (the usual case, on the actuator's path)
            return
        self._seen_total = total
        for kind, count in self.counter.items():
            new = count - self.seen[kind]
            if new > 0 and kind not in self.skip:
                detail: dict[str, Any] = {"count": new}
                if k is not None:
                    detail["k"] = k
                self.sink.event(self.node, self.rename.get(kind, kind), t_s, detail)
            self.seen[kind] = count


def _frame_id(msg: Any) -> str:
    return f"0x{msg.arbitration_id:03X}"


class _Driver:
    name = "node"
    dbc_node = "Node"  # the node's name in the DBC (its heartbeat message is f"{dbc_node}Heartbeat")

    def __init__(self, setup: LoopSetup, clock, bus, sink: RecordSink, should_stop: Callable[[], bool]):
        self.setup = setup
        self.clock = clock
        self.bus = bus
        self.sink = sink
        self.should_stop = should_stop
        self.frames_sent = 0
        self.frames_received = 0
        self.rejected: Counter[str] = Counter()
        self.injected: Counter[str] = Counter()  # frames dropped by the injected loss (--loss), by message
        self.work_ns: list[int] = []  # per sample: wall ns from the triggering instant to the output sent
        # per sample: this thread's CPU ns on the sample's critical path (:meth:`summary`'s ``work_cpu_us``),
        # from the receive call that got the sample's frame (the sensor: its wake-up) to the output sent
        self.work_cpu_ns: list[int] = []
        self._recv_cpu_ns: int | None = None  # thread CPU when the run loop's pending receive call began
        self._frame_cpu0 = 0  # the controller's and actuator's: the start of the frame in hand's critical path
        self.resumed = False  # set by the process runtime when this node is a restart (its heartbeat index moves on)
        self.heartbeat: HeartbeatProducer | None = None
        self.heartbeats_sent = 0
        # drawn here, before t = 0: drawn lazily, on the first frame, it made sample 0's control frame 2-10 ms
        # late under --loss (issue 26), which the adaptive loop then carried through theta from k = 1
        self.lost = setup.lost_frames
        # the last sample again on a throwaway twin before the next (canloop.realtime.warmup.Rehearsal), set by the
        # process runtime for the sensor, the controller and the actuator; None: no rehearsal
        self.rehearsal = None

    def _rejected_total(self) -> int:
        receiver = getattr(self, "receiver", None)
        return receiver.rejected_total if receiver is not None else sum(self.rejected.values())

    def send_heartbeat(self, final: bool = False) -> None:
        """Send the heartbeat that is due now (BootUp first), or with ``final`` the Stopped one."""
        if self.heartbeat is None:
            self.heartbeat = HeartbeatProducer(self.dbc_node, heartbeat_period_s(self.dbc_node), resumed=self.resumed)
        now = self.clock.now()
        if now < 0.0 and not final:
            return  # the run starts at t = 0: a node waiting for it is not yet up
        hb = self.heartbeat.stopped(now, self._rejected_total()) if final else \
            self.heartbeat.due(now, self._rejected_total())
        if hb is None:
            return
        try:
            self.bus.send(self.codec.encode_payload(hb))
        except Exception as err:  # a full socket buffer must not stop the loop; the silence is what supervision sees
            self.sink.event(self.name, "heartbeat_send_failed", now, {"why": f"{type(err).__name__}: {err}"})
            return
        self.heartbeats_sent += 1

    def injected_loss(self, msg: Any, t: float) -> bool:
        """True when ``msg`` is a frame the bus fault ``--loss`` drops (:attr:`LoopSetup.lost_frames`: the frames
        the simulation's bus drops): it was sent and is on the bus (the recorder hears it), and this node drops
        it on arrival, before its receive path sees it, as a frame the simulation never delivers. The wrapped
        sequence index is read as the sample nearest the clock (frames arrive within periods of their instant)."""
        lost = self.lost
        if not lost:
            return False
        from canloop.busconf.codec import FrameRejected

        try:
            decoded = self.codec.decode(msg)
        except FrameRejected:
            return False  # the receive path rejects it, with its reason
        schedule = lost.get(decoded.name)
        if schedule is None or decoded.seq is None or decoded.name not in self.receiver.messages:
            return False
        modulus = self.codec.spec(decoded.name).seq_modulus
        k = decoded.seq + modulus * round((t / self.setup.h - decoded.seq) / modulus)
        if not (0 <= k < schedule.size and schedule[k]):
            return False
        self.injected[decoded.name] += 1
        self.sink.event(self.name, "injected_loss", t, {"message": decoded.name, "k": k})
        return True

    def reject(self, err: Any, msg: Any, t: float) -> None:
        self.rejected[err.reason] += 1
        self.sink.event(self.name, "rejected", t, {"reason": err.reason, "id": _frame_id(msg), "why": str(err)})

    def rehearsal_wait(self, k_next: int, slack_s: float = REHEARSAL_RECEIVE_SLACK_WALL_S) -> float | None:
        """Wall seconds until this node rehearses before sample ``k_next``'s instant (<= 0: now), or None when
        there is nothing to rehearse, the instant is too near for it (less than half the lead ahead) or the period
        too short to need one (:data:`~canloop.realtime.warmup.REHEARSAL_MIN_PERIOD_WALL_S`). ``slack_s``: how much
        earlier to aim, for a wait that may overshoot (a bus receive's timeout; the sensor's clock sleep: 0)."""
        r = self.rehearsal
        if r is None or not r.frames or r.failed is not None:
            return None
        period = self.setup.h / self.clock.speed
        wait = rehearsal_wait_s(self.clock.wall_seconds_until(k_next * self.setup.h), period, slack_s)
        if wait is None:  # skipped: the next rehearsal starts from the next frames
            r.frames.clear()
            r.skipped += period >= REHEARSAL_MIN_PERIOD_WALL_S  # counted: too late for this sample
        return wait

    def _rehearsal_imminent(self, k_next: int) -> bool:
        """True when the rehearsal before sample ``k_next`` is due within :data:`HEARTBEAT_QUIET_WALL_S`: a due
        heartbeat waits until after it (its cold encode and send, up to a millisecond, would otherwise take the
        rehearsal's time before the instant)."""
        wait = self.rehearsal_wait(k_next)
        return wait is not None and wait < HEARTBEAT_QUIET_WALL_S

    def _receive(self, timeout_s: float) -> Any:
        """``bus.recv``, with this thread's CPU noted at its start (the receive path is on the sample's critical
        path: ``work_cpu_us``)."""
        self._recv_cpu_ns = time.thread_time_ns()
        return self.bus.recv(timeout_s)

    def _receive_cpu_start(self) -> int:
        """The thread CPU reading when the receive call that got the frame in hand began (now when a frame was
        handed over otherwise), and forget it."""
        start, self._recv_cpu_ns = self._recv_cpu_ns, None
        return time.thread_time_ns() if start is None else start

    def summary(self) -> dict[str, Any]:
        """The counters, and per sample ``work_us`` (wall) and ``work_cpu_us`` (this thread's CPU: what the
        node's own code costs whatever the machine's load), median / p99 / max in microseconds."""

        def stats(values: list[int]) -> dict[str, Any] | None:
            v = sorted(values)
            if not v:
                return None
            return {"median": v[len(v) // 2] / 1e3, "p99": v[min(len(v) - 1, int(0.99 * len(v)))] / 1e3,
                    "max": v[-1] / 1e3, "n": len(v)}

        return {"frames_sent": self.frames_sent, "frames_received": self.frames_received,
                "heartbeats_sent": self.heartbeats_sent, "rejected": dict(self.rejected),
                "injected_loss": dict(self.injected), "work_us": stats(self.work_ns),
                "work_cpu_us": stats(self.work_cpu_ns),
                "rehearsal": None if self.rehearsal is None else self.rehearsal.report()}


class SensorDriver(_Driver):
    """Samples every h on the absolute schedule t_k = t0 + k h (no drift) and sends Measurement(k, y)."""

    name = "sensor"
    dbc_node = "Sensor"

    def __init__(self, setup: LoopSetup, clock, bus, plant: PlantPort, sink: RecordSink,
                 should_stop: Callable[[], bool], codec=None):
        super().__init__(setup, clock, bus, sink, should_stop)
        from canloop.busconf.codec import FrameCodec

        self.plant = plant
        self.sensor = setup.sensor_node()
        self.codec = codec or FrameCodec()
        self.samples = 0
        self.next_k = 0

    def first_sample(self) -> int:
        """The first sample whose instant is still ahead: 0 at start, the next one after a restart."""
        now = self.clock.now()
        return max(0, math.ceil((now + 1e-6) / self.setup.h)) if now > 0 else 0

    def run(self) -> None:
        k = self.next_k = self.first_sample()
        n = self.setup.n
        while k < n and not self.should_stop():
            if self.rehearsal_wait(k, 0.0) is not None:
                # no busy-wait tail: only the sampling instant below is kept to the microsecond
                self.clock.sleep_until(self.sensor.instant(k) - REHEARSAL_LEAD_WALL_S * self.clock.speed, 0)
                self.rehearsal.rehearse()
            t_k = self.clock.sleep_until(self.sensor.instant(k))
            if self.should_stop():
                break
            woke, woke_cpu = time.perf_counter_ns(), time.thread_time_ns()
            y, _y_true = self.plant.read(k, t_k)
            m = self.sensor.sample(k, y)
            if self.rehearsal is not None:
                self.rehearsal.note(t_k, (k, y))
            if m is None:  # a reading the frame cannot carry: nothing is sent, as in the simulation
                self.sink.event(self.name, "unencodable", t_k, {"k": k, "y": y})
            else:
                self.bus.send(self.codec.encode_payload(m))
                self.work_ns.append(time.perf_counter_ns() - woke)
                self.work_cpu_ns.append(time.thread_time_ns() - woke_cpu)
                self.frames_sent += 1
                self.samples += 1
            # the record and a due heartbeat below the loop's priorities: at the sensor's own (SCHED_FIFO 80, above
            # the controller's 60) they delayed the controller's receive of the frame just sent, the loop's own
            # delay (issue 26: 60-115 us per sample, 200-300 us more when a heartbeat was due, of 1.7-1.9 ms at
            # speed 2); below it, the controller and the actuator take the CPU first and they run after them
            with wallclock.below_the_loop():
                if m is not None:
                    self.sink.sample({"k": k, "t_sample_s": t_k, "y": m.y, "node": self.name})
                self.send_heartbeat()
            k = self.next_k = k + 1
        self.send_heartbeat(final=True)

    def summary(self) -> dict[str, Any]:
        return {**super().summary(), "samples": self.samples}


class ControllerDriver(_Driver):
    """On each valid Measurement frame: identify, redesign, compute u(k) (eqs. 20-23), send Control(k, u)."""

    name = "controller"
    dbc_node = "Controller"
    RENAME = {"missing": "sequence_gap"}

    def __init__(self, setup: LoopSetup, clock, bus, sink: RecordSink, should_stop: Callable[[], bool], codec=None):
        super().__init__(setup, clock, bus, sink, should_stop)
        from canloop.busconf.codec import FrameCodec, Receiver

        self.control = setup.controller_node()
        self.codec = codec or FrameCodec()
        # the actuator's reports (Actuated: the measured compensator's delays, the acknowledgements of issue 9)
        reports = ("Actuated",) if setup.reports_actuation else ()
        self.receiver = Receiver(self.codec, messages=("Measurement",) + reports)
        self.mirror = EventMirror(self.controller.events, sink, self.name, self.RENAME)
        # called with (k, theta) after every control frame; the process runtime saves the estimate there so that a
        # restarted controller resumes from it (canloop.realtime.node_main)
        self.checkpoint: Callable[[int, list[float]], None] | None = None

    @property
    def controller(self):
        """The controller object the steps drive."""
        return self.control.controller

    @property
    def ise(self) -> float:
        """The running ISE over the measured samples (:class:`canloop.nodes.steps.ControllerNode`)."""
        return self.control.ise

    @property
    def last_k(self) -> int | None:
        """The last sample a Control frame was sent for."""
        return self.control.last_k

    def prime(self, k: int) -> None:
        """After a restart: frames of samples before k are stale."""
        self.receiver.guard.prime("Measurement", k)

    def handle_frame(self, msg: Any) -> None:
        from canloop.busconf.codec import FrameRejected

        t_rx = self.clock.now()
        rx_ns = time.perf_counter_ns()
        self._frame_cpu0 = self._receive_cpu_start()
        self.frames_received += 1
        if self.rehearsal is not None:
            self.rehearsal.note(t_rx, msg)
        if self.injected_loss(msg, t_rx):
            return
        try:
            m = self.receiver.receive(msg)
        except FrameRejected as err:
            self.reject(err, msg, t_rx)
            return
        if isinstance(m, Actuated):
            self.control.actuated(m)
            self.mirror.sync(t_rx, m.k)
            return
        if not isinstance(m, Measurement):
            return
        for step in self.control.measurement(m, t_rx):  # a late one: its timeout first, as in the simulation
            self._control(step, t_rx, rx_ns)

    def timeout_due(self) -> float | None:
        """The experiment instant at which the next sample's measurement is late (``ControllerNode.deadline``)."""
        due = self.control.deadline()
        return None if due is None else due[1]

    def on_timeout(self) -> None:
        """The next measurement has not come by its deadline: ``ControllerNode.timeout``, as the simulation does."""
        due = self.control.deadline()
        if due is None:
            return
        step = self.control.timeout(due[0])
        if step is not None:
            self._frame_cpu0 = time.thread_time_ns()
            self._control(step, self.clock.now(), time.perf_counter_ns())

    def _control(self, step, t_rx: float, rx_ns: int) -> None:
        """Send what the controller computed (:class:`canloop.nodes.steps.ControlStep`), then record it."""
        c = step.control
        if c is not None:
            self.bus.send(self.codec.encode_payload(c))
            self.work_ns.append(time.perf_counter_ns() - rx_ns)
            self.work_cpu_ns.append(time.thread_time_ns() - self._frame_cpu0)
            self.frames_sent += 1
            if step.substitute is not None:  # right behind Control (the watchdog action "substitute")
                self.bus.send(self.codec.encode_payload(step.substitute))
                self.frames_sent += 1
        self.mirror.sync(t_rx, step.k)
        if c is None:
            return
        t_k = c.k * self.setup.h
        r = float(self.controller.reference(t_k))
        theta = [float(v) for v in self.controller.theta]
        self.sink.sample({"k": c.k, "t_sample_s": t_k, "r": r, "u": step.u, "theta": theta, "ise": self.ise,
                          "node": self.name})
        if self.checkpoint is not None:  # after the frame is sent: off the sample's critical path
            self.checkpoint(c.k, theta)
        prepare_next = getattr(self.controller, "prepare_next", None)
        if prepare_next is not None:  # the next sample's RLS gain, now rather than on its critical path
            prepare_next()

    def idle(self) -> None:
        """Called when no frame came for a poll interval (issue 5's supervision hooks in here)."""

    def run(self) -> None:
        n, end_s = self.setup.n, self.setup.end_s
        while not self.should_stop():
            if self.last_k is not None and self.last_k >= n - 1:
                break
            if self.clock.now() > end_s:
                break
            due = self.timeout_due()
            wait = POLL_WALL_S if due is None else min(POLL_WALL_S, self.clock.wall_seconds_until(due))
            if wait <= 0:
                self.on_timeout()
                continue
            rehearse = self.rehearsal_wait(0 if self.last_k is None else self.last_k + 1)
            if rehearse is not None and rehearse <= 0:
                self.rehearsal.rehearse()
                continue
            if rehearse is not None:
                wait = min(wait, rehearse)
            msg = self._receive(wait)
            if msg is None:
                self.idle()
            else:
                self.handle_frame(msg)
            if not self._rehearsal_imminent(0 if self.last_k is None else self.last_k + 1):
                self.send_heartbeat()  # after the control frame (or a quiet poll interval)
        self.send_heartbeat(final=True)

    def summary(self) -> dict[str, Any]:
        return {**super().summary(), "last_k": self.last_k, "ise": self.ise,
                "events": dict(self.controller.events), "guard_lost": dict(self.receiver.guard.lost)}


class ActuatorDriver(_Driver):
    """Applies u(k) at t_k + tau_k (absolute sleep, busy-wait tail), or at once when its frame comes late."""

    name = "actuator"
    dbc_node = "Actuator"
    RENAME = {"late": "late_frame", "missing": "sequence_gap"}

    def __init__(self, setup: LoopSetup, clock, bus, plant: PlantPort, sink: RecordSink,
                 should_stop: Callable[[], bool], codec=None):
        super().__init__(setup, clock, bus, sink, should_stop)
        from canloop.busconf.codec import FrameCodec, Receiver

        self.plant = plant
        self.actuation = setup.actuator_node()
        self.codec = codec or FrameCodec()
        # Substitute: the controller's substitution value, for the watchdog action "substitute"
        self.receiver = Receiver(self.codec, messages=("Control", "Substitute"))
        # overruns are recorded with their own detail (how late), the rest mirrored from the Actuator's counter
        self.mirror = EventMirror(self.actuator.events, sink, self.name, self.RENAME, skip=("overrun",))
        self.pending: list[tuple[float, int, Actuation]] = []
        self.overruns: dict[int, tuple[float, dict[str, Any]]] = {}  # k -> (arrival, detail), recorded when written
        self.recorded: set[int] = set()
        self.actuated = 0
        self.frame_cpu_ns: dict[int, int] = {}  # k -> CPU of receiving and handling Control(k) (work_cpu_us)

    @property
    def actuator(self):
        """The actuator object the steps drive."""
        return self.actuation.actuator

    def handle_frame(self, msg: Any) -> None:
        from canloop.busconf.codec import FrameRejected

        t_rx = self.clock.now()
        cpu0 = self._receive_cpu_start()
        self.frames_received += 1
        if self.rehearsal is not None:
            self.rehearsal.note(t_rx, msg)
        if self.injected_loss(msg, t_rx):
            return
        try:
            c = self.receiver.receive(msg)
        except FrameRejected as err:
            self.reject(err, msg, t_rx)
            return
        if isinstance(c, Substitute):
            self.actuation.substitute(c)
            return
        if not isinstance(c, Control):
            return
        a = self.actuation.control(t_rx, c).actuation
        if a is None:
            self.mirror.sync(t_rx, c.k)
            return
        heapq.heappush(self.pending, (a.t_apply, a.k, a))
        self.frame_cpu_ns[a.k] = time.thread_time_ns() - cpu0
        if a.overrun:  # recorded once u(k) is written: the record's send is not on the late sample's path
            self.overruns[a.k] = (t_rx, {"k": a.k, "late_by_s": t_rx - a.t_due, "t_due_s": a.t_due})
            if self.pending[0][2] is a:
                # due already and nothing due before it: written now, not after a turn of the run loop (the
                # loop's own delay, issue 26); this frame's events (a sequence gap, watchdog_recover) are
                # recorded right after the write, at their instant t_rx
                self.actuate_due(frame_events=(t_rx, c.k))
                return
        self.mirror.sync(t_rx, c.k)  # includes watchdog_recover when this frame ended an outage

    def actuate_due(self, frame_events: tuple[float, int] | None = None) -> None:
        """Apply the next pending actuation at its instant (the caller made sure it is within the spin tail).
        ``frame_events``: (t_rx, k) of the frame whose counted events are recorded after the write (an overrun
        written from :meth:`handle_frame`)."""
        _, _, a = heapq.heappop(self.pending)
        t = self.clock.sleep_until(a.t_apply)
        woke, woke_cpu = time.perf_counter_ns(), time.thread_time_ns()
        written = self.actuation.write(a, t)
        t_act = None
        frame_cpu = self.frame_cpu_ns.pop(a.k, 0)
        if written.u is not None:
            self.plant.write(a.k, t, written.u)
            self.work_ns.append(time.perf_counter_ns() - woke)
            self.work_cpu_ns.append(frame_cpu + time.thread_time_ns() - woke_cpu)
            t_act = t
            self.actuated += 1
            if written.report is not None:  # when u(k) was written, back to the controller (delays, acks)
                self.bus.send(self.codec.encode_payload(written.report))
                self.frames_sent += 1
        if frame_events is not None:
            self.mirror.sync(*frame_events)
        if a.k in self.overruns:
            t_rx, detail = self.overruns.pop(a.k)
            self.sink.event(self.name, "overrun", t_rx, detail)
        self.mirror.sync(t, a.k)
        self.recorded.add(a.k)
        self.sink.sample({
            "k": a.k, "t_sample_s": a.k * self.setup.h, "tau_injected_s": self.actuator.tau(a.k),
            "t_actuation_s": t_act, "overrun": a.overrun, "node": self.name,
        })

    def idle(self) -> None:
        """Called when no frame came for a poll interval and nothing is due (a hook for further supervision)."""

    def next_deadline(self) -> tuple[float, str] | None:
        """The next instant the actuator must act at: a pending actuation or the watchdog's deadline."""
        candidates = []
        if self.pending:
            candidates.append((self.pending[0][0], "actuate"))
        deadline = self.actuation.watchdog_deadline()
        if deadline is not None:
            candidates.append((deadline, "watchdog"))
        return min(candidates) if candidates else None

    def check_watchdog(self) -> None:
        """At the watchdog's deadline (the same rule as the simulation): trip, and write the safe value if any.

        Frames already queued on the bus arrived before the deadline (the node was just late to read them): they
        are handled first and, being valid, re-arm the watchdog instead of tripping it."""
        queued = False
        while True:
            msg = self.bus.recv(0)
            if msg is None:
                break
            queued = True
            self.handle_frame(msg)
        if queued:
            return
        t = self.clock.sleep_until(self.actuator.watchdog_deadline())
        step = self.actuation.watchdog(t)
        if step.kind == "bridge":  # a missed control frame bridged; the trip may follow
            self.sink.event(self.name, "bridged", t, {"u": step.write, "k": self.actuator.last_scheduled_k + 1})
            self.mirror.seen["bridged"] = self.actuator.events["bridged"]
        elif step.kind == "trip":
            self.sink.event(self.name, "watchdog_trip", t, {"action": self.actuator.watchdog.action,
                                                            "safe_value": step.write,
                                                            "last_k": self.actuator.last_scheduled_k})
            self.mirror.seen["watchdog_trip"] = self.actuator.events["watchdog_trip"]
        if step.write is not None:
            self.plant.write(-1, t, step.write)

    def done(self) -> bool:
        last = self.actuator.last_scheduled_k
        return not self.pending and last is not None and last >= self.setup.n - 1

    def run(self) -> None:
        end_s = self.setup.end_s
        spin_s = self.clock.spin_ns / 1e9
        while not self.should_stop():
            if self.done() or (not self.pending and self.clock.now() > end_s):
                break
            due = self.next_deadline()
            rehearse = None
            # never between a Control frame and its actuation, nor just before the watchdog's deadline
            if not self.pending and (due is None or
                                     self.clock.wall_seconds_until(due[0]) > 2 * REHEARSAL_LEAD_WALL_S):
                last = self.actuator.last_scheduled_k
                rehearse = self.rehearsal_wait(0 if last is None else last + 1)
                if rehearse is not None and rehearse <= 0:
                    self.rehearsal.rehearse()
                    continue
            cap = POLL_WALL_S if rehearse is None else min(POLL_WALL_S, rehearse)
            if due is not None:
                ahead = ACTUATION_WAKE_AHEAD_WALL_S if due[1] == "actuate" else 0.0
                wait = self.clock.wall_seconds_until(due[0]) - spin_s - ahead
                if wait <= 0:
                    if due[1] == "actuate":
                        self.actuate_due()
                    else:
                        self.check_watchdog()
                    continue
                msg = self._receive(min(wait, cap))
            else:
                msg = self._receive(cap)
                if msg is None:
                    self.idle()
            if msg is not None:
                self.handle_frame(msg)
            self._heartbeat_when_quiet(spin_s)
        self.send_heartbeat(final=True)
        self.finish()

    def _heartbeat_when_quiet(self, spin_s: float) -> None:
        """Send a due heartbeat unless an actuation or the watchdog's deadline is imminent."""
        if self.heartbeat is not None and self.clock.now() < (self.heartbeat.next_due_s() or 0.0):
            return
        last = self.actuator.last_scheduled_k
        if not self.pending and self._rehearsal_imminent(0 if last is None else last + 1):
            return
        due = self.next_deadline()
        if due is not None and self.clock.wall_seconds_until(due[0]) - spin_s < HEARTBEAT_QUIET_WALL_S:
            return
        self.send_heartbeat()

    def finish(self) -> None:
        """Record the samples that were never actuated (up to the last sample the clock reached), so that the
        recording holds the injected delay and the actuation outcome of every sample."""
        reached = min(self.setup.n - 1, int(math.floor(self.clock.now() / self.setup.h)))
        for k in range(reached + 1):
            if k not in self.recorded:
                self.sink.sample({"k": k, "t_sample_s": k * self.setup.h, "tau_injected_s": self.actuator.tau(k),
                                  "t_actuation_s": None, "node": self.name})
                self.recorded.add(k)

    def summary(self) -> dict[str, Any]:
        return {**super().summary(), "actuated": self.actuated, "events": dict(self.actuator.events)}
