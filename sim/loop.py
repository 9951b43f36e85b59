"""The virtual-time runtime: the three nodes and the plant on a CAN bus model, deterministic and fast.

Each sample reads top to bottom in time order (the same order the real processes follow):

1. t_k = k h: the plant is integrated exactly to t_k; the sensor reads y and queues its Measurement frame after
   its computation time.
2. The bus model transmits it (arbitration by identifier among pending frames, frame time from the bit rate);
   the controller receives it, identifies, redesigns, and queues its Control frame after its computation time.
3. The actuator receives the Control frame and writes u(k) to the plant at t_k + tau_k, or on arrival when the
   frame comes after that instant (overrun).

The plant's own effects (saturation, gain, load, sensor bias, packet loss ...: :mod:`canloop.plant.effects`) are
applied on the true-plant side. Same seed, same result, to the bit.

Faults (issue 5, all off by default; :class:`canloop.config.experiment.BusFaults`): with any bus fault or intruder
configured, every loop frame is really encoded (DBC layout, AUTOSAR E2E profile 2, sequence counter) and each
receiver runs the real :class:`canloop.busconf.codec.Receiver` (decode, E2E check, freshness), so a lost,
duplicated, reordered or corrupted frame, and an intruder's, meets the checks the node processes use. The
actuator's watchdog (``cfg.watchdog``) is checked at its deadlines (:meth:`Actuator.watchdog_deadline`). A
babbling node is a :class:`canloop.busconf.canbus.PeriodicSource` with period 0 in ``cfg.interference``: arbitration
gives it the bus whenever its identifier is lower, so lower-priority loop frames wait until it stops.
"""

from __future__ import annotations

import functools
import heapq
import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from enum import IntEnum

import numpy as np

from canloop.config.experiment import LOOP_MESSAGES, ExperimentConfig, diverged, ise_continuous, ise_coverage, ise_sampled
from canloop.config.setup import LoopSetup
from canloop.nodes.actuator import Actuation
from canloop.busconf.messages import Control, Measurement, Substitute
from canloop.plant.integrator import PlantIntegrator

from canloop.busconf.codec import default_codec, default_facts
from canloop.busconf.canbus import CanBusModel

@dataclass
class Trace:
    """Everything a run produced, one entry per sample k (NaN where a sample produced nothing)."""

    config: ExperimentConfig
    t: np.ndarray  # sampling instants t_k
    r: np.ndarray
    y: np.ndarray  # measured (what the sensor sent)
    y_true: np.ndarray
    u: np.ndarray  # controller output u(k)
    tau_injected: np.ndarray
    t_act: np.ndarray  # instant u(k) was written to the plant
    t_meas_rx: np.ndarray  # measurement frame received by the controller
    t_ctrl_rx: np.ndarray  # control frame received by the actuator
    theta: np.ndarray  # estimate after sample k, eq. 20/21 order (measured: canloop.nodes.compensation's)
    prediction_error: np.ndarray
    ise_sampled: float
    events: dict[str, int] = field(default_factory=dict)
    output_at: Callable[[np.ndarray], np.ndarray] | None = field(default=None, repr=False)  # exact y(t)

    @functools.cached_property
    def ise_continuous(self) -> float:
        """The integral of the continuous error (computed on first use: it evaluates y(t) on a fine grid)."""
        start, end = self.config.ise_window_s
        end = min(end, self.config.duration_s)  # a run shorter than the window: the part it covers (ise_coverage)
        if end <= start:
            return 0.0
        return ise_continuous(self.output_at, self.config.reference, (start, end))

    @property
    def ise(self) -> float:
        """The ISE under the configured definition (``config.ise_definition``)."""
        return self.ise_continuous if self.config.ise_definition == "continuous" else self.ise_sampled
    watchdog_log: list[tuple[float, str]] = field(default_factory=list)  # (instant, "trip" | "recover")
    applied_k: list[int] = field(default_factory=list)  # sample index of every value written, in write order
    design_theta: np.ndarray | None = None  # the model the last design solved for (eq. 20/21 order)

    @property
    def tau_actual(self) -> np.ndarray:
        return self.t_act - self.t

    def summary(self) -> dict:
        tau = self.tau_actual
        ok = np.isfinite(tau)
        lost = diverged(self.y_true, self.config.reference)
        y_seen = self.y_true[np.isfinite(self.y_true)]
        coverage = ise_coverage(np.flatnonzero(np.isfinite(self.y)), self.config.h, self.config.ise_window_s)
        return {
            "ise_complete": coverage["complete"],
            "ise_coverage": coverage,
            "diverged": lost,
            "y_max_abs": float(np.max(np.abs(y_seen))) if y_seen.size else None,
            "model": self.config.model,
            "delay": self.config.delay,
            "seed": self.config.seed,
            "samples": int(self.t.size),
            "ise": self.ise,
            "ise_definition": self.config.ise_definition,
            "ise_sampled": self.ise_sampled,
            "ise_continuous": self.ise_continuous,
            "theta": [float(v) for v in self.theta[-1]],
            "compensator": self.config.compensator,
            "design_theta": None if self.design_theta is None else [float(v) for v in self.design_theta],
            "delay_mean_ms": float(np.mean(tau[ok]) * 1000.0),
            "delay_std_s": float(np.std(tau[ok])),
            "delay_injected_mean_ms": float(np.mean(self.tau_injected) * 1000.0),
            "delay_injected_std_s": float(np.std(self.tau_injected)),
            "events": dict(self.events),
        }


class EventKind(IntEnum):
    """What can happen at an instant of virtual time. At equal instants events run in this order (the value is
    the tie-break; then the order they were scheduled in): a sample is taken before anything else happening at
    its instant, a load step changes the plant input before an actuation written at the same instant, an
    actuation is written before frames arriving then are handled, the controller's frame before the sensor's,
    and the watchdog looks last, after every frame that arrived in time."""

    SAMPLE = 0
    LOAD = 1
    ACTUATE = 2
    DELIVER_CTRL = 3
    DELIVER_MEAS = 4
    WATCHDOG = 5
    INTRUDE = 6
    RESTART = 7
    DELIVER_REPORT = 8  # the measured compensator's Actuated frame; last, so it moves nothing else
    MEAS_TIMEOUT = 9  # the controller's deadline for a measurement (ControllerSettings.measurement_timeout_s)
    DELIVER_SUBSTITUTE = 10  # the controller's substitution value (watchdog action "substitute"); moves nothing


@dataclass(frozen=True)
class ClockInstants:
    """Instants a wall clock decided, for :func:`simulate` to take instead of its own (``canloop compare`` replays
    a recording's clock with them): ``sample_s[k]`` the instant sample k was taken, ``actuation_s[k]`` the
    instant u(k) was written; NaN (or a sample beyond the arrays) keeps the simulation's own instant (k h; t_k +
    tau_k, or the bus model's arrival for an overrun). An actuation instant replaces the one the actuator's rules
    give only for the value the simulation writes; whether a value is written (superseded, dropped) stays the
    rules'. The watchdog's writes keep their own deadlines."""

    sample_s: np.ndarray
    actuation_s: np.ndarray

    def sample(self, k: int, own_s: float) -> float:
        return _instant(self.sample_s, k, own_s)

    def actuation(self, k: int, own_s: float) -> float:
        return _instant(self.actuation_s, k, own_s)


def _instant(values: np.ndarray, k: int, own_s: float) -> float:
    if 0 <= k < values.size and math.isfinite(values[k]):
        return float(values[k])
    return own_s


def simulate(cfg: ExperimentConfig, integrator=PlantIntegrator, instants: ClockInstants | None = None) -> Trace:
    """One experiment. ``integrator`` builds the plant (``integrator(plant, record=True)``); the default is exact.
    ``instants``: sampling and actuation instants to take instead of the simulation's own (:class:`ClockInstants`:
    a recording's clock, replayed); None, the default: the simulation's own, every one."""
    return _Run(cfg, integrator, instants).run()


class _Run:
    """One experiment's state, and one handler per :class:`EventKind` (``_on_sample``, ``_on_deliver_meas``, ...).

    :meth:`run` owns the event heap and calls the handler of each event in time order; a handler does what its
    node does at that instant and schedules what follows (:meth:`at`). One sample, in the order of the module
    docstring: ``_on_sample`` (plant to t_k, sensor, Measurement frame on the bus) -> ``_on_deliver_meas``
    (controller: identify, design, Control frame on the bus) -> ``_on_deliver_ctrl`` (actuator: due at
    t_k + tau_k) -> ``_on_actuate`` (u(k) written to the plant)."""

    def __init__(self, cfg: ExperimentConfig, integrator, instants: ClockInstants | None = None) -> None:
        self.cfg = cfg
        self.instants = instants
        h, n = cfg.h, cfg.n_samples
        self.n = n
        self.fx = fx = cfg.effects
        self.noise, self.lost = fx.draws(n)

        facts = default_facts()  # frame layouts and quantisation from busconf/canloop.dbc
        self.meas_spec, self.ctrl_spec = facts.spec("Measurement"), facts.spec("Control")
        self.report_spec = facts.spec("Actuated")
        self.substitute_spec = facts.spec("Substitute")

        self.plant = integrator(cfg.plant, record=True)
        self.setup = setup = LoopSetup(cfg)  # the nodes and their steps, built as the processes build them
        self.sensor, self.control = setup.sensor_node(), setup.controller_node()
        self.actuation = setup.actuator_node(computation_s=cfg.timing.actuator_s)
        self.actuator = self.actuation.actuator
        # A babbling source (period 0) that never stops would hold the bus past the end of the run: stop it there.
        sources = [
            src if src.period_s > 0 or src.stop_s <= cfg.duration_s else replace(src, stop_s=cfg.duration_s)
            for src in cfg.interference
        ]
        self.bus = CanBusModel(cfg.bitrate_bps, sources=sources, seed=cfg.seed)
        self.timing = cfg.timing
        self.link = (_FramedLink(default_codec(), cfg.bus_faults, h, setup.reports_actuation)
                     if cfg.bus_faults.active else _PlainLink())

        nan = np.full(n, np.nan)
        self.t_s = np.arange(n) * h
        self.y_m, self.y_t, self.u_k = nan.copy(), nan.copy(), nan.copy()
        self.t_act, self.t_mrx, self.t_crx, self.pe = nan.copy(), nan.copy(), nan.copy(), nan.copy()
        self.theta = np.full((n, self.control.controller.theta.size), np.nan)
        self.applied_k: list[int] = []
        self.watchdog_log: list[tuple[float, str]] = []
        self.controller_down = False
        self.retired_events: list = []  # events of controller objects that died

        self.queue: list = []
        self.seq = 0
        self.handlers = {
            EventKind.SAMPLE: self._on_sample,
            EventKind.LOAD: self._on_load,
            EventKind.ACTUATE: self._on_actuate,
            EventKind.DELIVER_CTRL: self._on_deliver_ctrl,
            EventKind.DELIVER_MEAS: self._on_deliver_meas,
            EventKind.WATCHDOG: self._on_watchdog,
            EventKind.INTRUDE: self._on_intrude,
            EventKind.RESTART: self._on_restart,
            EventKind.DELIVER_REPORT: self._on_deliver_report,
            EventKind.MEAS_TIMEOUT: self._on_meas_timeout,
            EventKind.DELIVER_SUBSTITUTE: self._on_deliver_substitute,
        }

    def at(self, t: float, kind: EventKind, payload=None) -> None:
        heapq.heappush(self.queue, (t, kind, self.seq, payload))
        self.seq += 1

    def run(self) -> Trace:
        cfg = self.cfg
        self.at(0.0 if self.instants is None else self.instants.sample(0, 0.0), EventKind.SAMPLE, 0)
        if cfg.watchdog is not None:
            self.at(self.actuator.watchdog_deadline(), EventKind.WATCHDOG)
        for t_intrude in self.link.intruder_instants(cfg.duration_s):
            self.at(t_intrude, EventKind.INTRUDE)
        for t_down, t_up in cfg.controller_restarts:
            self.at(t_down, EventKind.RESTART, "down")
            self.at(t_up, EventKind.RESTART, "up")
        if self.fx.load_step_time_s is not None and self.fx.load_step_time_s <= cfg.duration_s:
            self.at(self.fx.load_step_time_s, EventKind.LOAD)

        queue, handlers = self.queue, self.handlers
        while queue:
            t, kind, _, payload = heapq.heappop(queue)
            handlers[kind](t, payload)
        return self._trace()

    # -- one handler per event kind, in the order of a sample ---------------------------------------------------
    def _on_sample(self, t: float, k: int) -> None:
        """t_k: the plant is integrated to t_k; the sensor reads y and sends its Measurement frame."""
        self.plant.advance_to(t)
        self.y_t[k] = self.plant.output()
        m = self.sensor.sample(k, self.fx.measure(self.y_t[k], self.noise[k]))
        if m is not None:  # None: a reading the frame cannot carry (not finite, out of range); nothing is sent
            self.y_m[k] = m.y
            tx = self.bus.transmit(t + self.timing.sensor_s, self.meas_spec.frame_id, self.meas_spec.dlc)
            for t_rx, frame in self.link.send("Measurement", m, tx, self.bus):
                self.at(t_rx, EventKind.DELIVER_MEAS, frame)
        if k + 1 < self.n:
            t_next = self.sensor.instant(k + 1)
            if self.instants is not None:
                t_next = self.instants.sample(k + 1, t_next)
            self.at(t_next, EventKind.SAMPLE, k + 1)
        timeout = self.control.controller.settings.measurement_timeout_s
        if timeout is not None:  # from the scheduled instant t_k (the controller's deadline does not move with it)
            self.at(self.sensor.instant(k) + timeout, EventKind.MEAS_TIMEOUT, k)

    def _on_meas_timeout(self, t: float, k: int) -> None:
        """The controller's deadline for Measurement k: if it has not come, u(k) from the predicted y(k)."""
        if self.controller_down:
            return
        step = self.control.timeout(k)
        if step is not None and step.u is not None:
            self._control(t, step)

    def _on_deliver_meas(self, t: float, frame) -> None:
        """The controller receives a Measurement: identification, design, and its Control frame on the bus."""
        if self.controller_down:
            self.retired_events.append({"lost_while_down": 1})
            return
        m: Measurement | None = self.link.to_controller(frame, self.n)
        if m is None:
            return
        self.t_mrx[m.k] = t
        for step in self.control.measurement(m, t):
            self._control(t, step)

    def _control(self, t: float, step) -> None:
        """What the controller computed at t (:class:`canloop.nodes.steps.ControlStep`): its Control frame on the
        bus, and the Substitute right behind it."""
        controller = self.control.controller
        self.theta[step.k] = controller.theta
        self.pe[step.k] = controller.last_error
        if step.u is None:
            return
        self.u_k[step.k] = step.u
        c = step.control
        if c is None:  # a value the frame cannot carry: nothing is sent
            return
        tx = self.bus.transmit(t + self.timing.controller_s, self.ctrl_spec.frame_id, self.ctrl_spec.dlc)
        if not self.lost[c.k]:
            for t_rx, frame in self.link.send("Control", c, tx, self.bus):
                self.at(t_rx, EventKind.DELIVER_CTRL, frame)
        sub = step.substitute
        if sub is not None:  # after Control, on the bus right behind it (watchdog action "substitute")
            tx = self.bus.transmit(tx.end_s, self.substitute_spec.frame_id, self.substitute_spec.dlc)
            for t_rx, frame in self.link.send("Substitute", sub, tx, self.bus):
                self.at(t_rx, EventKind.DELIVER_SUBSTITUTE, frame)

    def _on_deliver_substitute(self, t: float, frame) -> None:
        """The actuator receives the controller's substitution value: kept for the watchdog (nothing written)."""
        sub = self.link.to_actuator(frame, self.n)
        if isinstance(sub, Substitute):
            self.actuation.substitute(sub)

    def _on_deliver_ctrl(self, t: float, frame) -> None:
        """The actuator receives a Control frame: u(k) is due at t_k + tau_k (or at once: an overrun)."""
        c: Control | None = self.link.to_actuator(frame, self.n)
        if c is None:
            return
        self.t_crx[c.k] = t
        step = self.actuation.control(t, c)
        if step.actuation is not None:
            a = step.actuation
            if self.instants is not None:
                a = replace(a, t_apply=self.instants.actuation(a.k, a.t_apply))
            self.at(a.t_apply, EventKind.ACTUATE, a)
        if step.recovered:
            self.watchdog_log.append((t, "recover"))
            self.at(self.actuator.watchdog_deadline(), EventKind.WATCHDOG)

    def _on_actuate(self, t: float, a: Actuation) -> None:
        """u(k) is written to the plant (unless a newer value superseded it)."""
        written = self.actuation.write(a, t)
        if written.u is not None:
            self.plant.apply_at(t, self.fx.actuate(written.u) + self.fx.load(t))
            self.t_act[a.k] = t
            self.applied_k.append(a.k)
            report = written.report
            if report is not None:  # Actuated(k, delay) back to the controller (measured delays, acknowledgements)
                tx = self.bus.transmit(t + self.timing.actuator_s, self.report_spec.frame_id, self.report_spec.dlc)
                for t_rx, frame in self.link.send("Actuated", report, tx, self.bus):
                    self.at(t_rx, EventKind.DELIVER_REPORT, frame)

    def _on_deliver_report(self, t: float, frame) -> None:
        """The controller receives an Actuated frame: u(k) was written, and when (the measured compensator's delay,
        the acknowledgement of ``cfg.acknowledge``)."""
        if self.controller_down:
            return
        report = self.link.to_controller(frame, self.n)
        if report is not None:
            self.control.actuated(report)

    def _on_load(self, t: float, _payload) -> None:
        self.plant.apply_at(t, self.fx.actuate(self.actuator.u) + self.fx.load(t))

    def _on_watchdog(self, t: float, _payload) -> None:
        step = self.actuation.watchdog(t)
        if step.kind == "trip":
            self.watchdog_log.append((t, "trip"))
        if step.next_s is not None:  # a frame came in time, or a missed one was bridged: look again then
            self.at(step.next_s, EventKind.WATCHDOG)
        if step.write is not None:
            self.plant.apply_at(t, self.fx.actuate(step.write) + self.fx.load(t))

    def _on_restart(self, t: float, what: str) -> None:
        """The controller node dies ("down") or a new one starts ("up"), resuming as configured."""
        if what == "down":
            self.controller_down = True
            return
        self.controller_down = False
        old = self.control.controller
        self.retired_events.append(dict(old.events))
        new = self.setup.controller()
        new.resume(old.theta if self.cfg.restart_from == "estimate" else None)
        self.control.replace(new)
        self.link.controller_restarted(t)

    def _on_intrude(self, t: float, _payload) -> None:
        for t_rx, frame in self.link.intrude(t, self.bus):
            self.at(t_rx, EventKind.DELIVER_CTRL, frame)

    # -- the result -------------------------------------------------------------------------------------------
    def _trace(self) -> Trace:
        cfg, plant, fx = self.cfg, self.plant, self.fx
        end = max(plant.t, cfg.duration_s)
        plant.advance_to(end)
        r = cfg.reference.values(self.t_s)
        ise_s = ise_sampled(self.t_s, r - self.y_t, cfg.h, cfg.ise_window_s)
        controller_events = Counter(self.control.controller.events)
        for retired in self.retired_events:
            controller_events.update(retired)
        events = {f"controller.{k}": v for k, v in controller_events.items()}
        events.update({f"actuator.{k}": v for k, v in self.actuator.events.items()})
        if fx.packet_loss_rate:
            events["bus.lost_control"] = int(self.lost.sum())
        unencodable = self.sensor.events["unencodable"] + self.control.events["unencodable"]
        if unencodable:
            events["bus.unencodable"] = unencodable
        for source, count in self.bus.frames_by_source.items():
            events[f"bus.interference.{source}"] = count
        events.update(self.link.events())
        return Trace(
            config=cfg,
            t=self.t_s,
            r=r,
            y=self.y_m,
            y_true=self.y_t,
            u=self.u_k,
            tau_injected=self.setup.taus,
            t_act=self.t_act,
            t_meas_rx=self.t_mrx,
            t_ctrl_rx=self.t_crx,
            theta=self.theta,
            prediction_error=self.pe,
            ise_sampled=ise_s,
            events=events,
            output_at=plant.outputs,
            watchdog_log=self.watchdog_log,
            applied_k=self.applied_k,
            design_theta=np.array(self.control.controller.design_theta()),
        )


class _PlainLink:
    """The loop's frames without bytes (no fault configured): each node message arrives as sent, at the end of
    its frame on the bus. The frames' quantisation is applied by the nodes (the sensor) and :class:`_Run` (u), so
    the result is the same, to the bit, as the framed path without faults."""

    def send(self, name: str, obj, tx, bus) -> list:
        return [(tx.end_s, obj)]

    def to_controller(self, obj, n: int):
        return obj

    def to_actuator(self, obj, n: int):
        return obj

    def intruder_instants(self, duration_s: float) -> list[float]:
        return []

    def intrude(self, t: float, bus) -> list:
        return []

    def controller_restarted(self, t: float) -> None:
        pass

    def events(self) -> dict[str, int]:
        return {}


class _FramedLink:
    """The loop's frames as bytes, with the faults of :class:`canloop.config.experiment.BusFaults` (see its docstring).

    ``send`` encodes a node's frame (the sender's own alive counter), decides its faults and returns what the
    receiver gets, as (arrival instant, (can.Message, origin)); ``receive`` runs the receiver's
    :class:`~canloop.busconf.codec.Receiver` and counts by origin what was accepted and what rejected, so the
    campaign can tell that no corrupted or foreign frame was ever applied. Origins: ``loop``, ``duplicate``,
    ``reordered``, ``corrupted``, and ``intruder.random`` / ``intruder.forged`` / ``intruder.replay``.
    """

    def __init__(self, codec, faults, h: float, reports: bool = False) -> None:
        from collections import Counter

        from canloop.busconf.codec import Receiver

        self.codec = codec
        self.faults = faults
        self.h = h
        self.draws = faults.frame_draws()
        self.intruder_rng = np.random.default_rng(np.random.SeedSequence([int(faults.seed), 0x1A7]))
        # the actuator's reports and the controller's substitution values draw from streams of their own
        self.side_rngs = {"Actuated": np.random.default_rng(np.random.SeedSequence([int(faults.seed), 0xAC4])),
                          "Substitute": np.random.default_rng(np.random.SeedSequence([int(faults.seed), 0x5B5]))}
        self.counters = {"Measurement": 0, "Control": 0, "Actuated": 0, "Substitute": 0}
        self.controller_messages = ("Measurement", "Actuated") if reports else ("Measurement",)
        self.controller_rx = Receiver(codec, self.controller_messages)
        self.retired_rx: list = []  # receivers of controller nodes that were restarted
        self.actuator_rx = Receiver(codec, ("Control", "Substitute"))
        self.sent_control: list = []  # valid Control frames as sent (what an intruder can record and replay)
        self.injected: Counter[str] = Counter()
        self.accepted: Counter[str] = Counter()
        self.rejected: Counter[str] = Counter()  # "origin/reason"
        self.out_of_range = 0

    def _encode(self, name: str, obj):
        counter = self.counters[name]
        self.counters[name] = (counter + 1) % 16
        return self.codec.encode_payload(obj, counter=counter)

    def send(self, name: str, obj, tx, bus) -> list:
        msg = self._encode(name, obj)
        if name == "Control":
            self.sent_control.append(msg)
        f = self.faults
        if name in LOOP_MESSAGES:  # always one draw per frame: the fault stream does not shift with the rates
            draw, where, flip = next(self.draws)
        else:  # the reports and substitutes draw from their own streams: the loop's frames meet the same faults with
            rng = self.side_rngs[name]  # and without them
            draw, where, flip = rng.random(4), int(rng.integers(0, 8)), int(rng.integers(1, 256))
        if name not in f.messages or not f.inside(tx.ready_s):
            return [(tx.end_s, (msg, "loop"))]
        if draw[0] < f.loss:
            self.injected[f"loss.{name}"] += 1
            return []
        origin, t_rx = "loop", tx.end_s
        if draw[3] < f.corrupt:
            data = bytearray(msg.data)
            data[where] ^= flip
            msg = _with_data(msg, bytes(data))
            origin = "corrupted"
            self.injected[f"corrupt.{name}"] += 1
        if draw[2] < f.reorder:
            t_rx += f.reorder_delay_periods * self.h
            origin = "reordered" if origin == "loop" else origin
            self.injected[f"reorder.{name}"] += 1
        out = [(t_rx, (msg, origin))]
        if draw[1] < f.duplicate:
            again = bus.transmit(tx.end_s, msg.arbitration_id, msg.dlc)
            out.append((again.end_s + (t_rx - tx.end_s), (msg, "duplicate" if origin == "loop" else origin)))
            self.injected[f"duplicate.{name}"] += 1
        return out

    def to_controller(self, frame, n: int):
        return self.receive(self.controller_rx, frame, n)

    def to_actuator(self, frame, n: int):
        return self.receive(self.actuator_rx, frame, n)

    def controller_restarted(self, t: float) -> None:
        """A new controller node: frames of samples sampled before it started are stale to it."""

        from canloop.busconf.codec import Receiver

        self.retired_rx.append(self.controller_rx)
        self.controller_rx = Receiver(self.codec, self.controller_messages)
        self.controller_rx.guard.prime("Measurement", math.ceil(t / self.h - 1e-9) - 1)

    def intruder_instants(self, duration_s: float) -> list[float]:
        f = self.faults
        if f.intruder is None:
            return []
        start, stop = max(0.0, f.window_s[0]), min(duration_s, f.window_s[1])
        times, i = [], 0
        while start + i * f.intruder_period_s <= stop:
            times.append(start + i * f.intruder_period_s)
            i += 1
        return times

    def intrude(self, t: float, bus) -> list:
        """One intruder frame with Control's identifier (kinds in :class:`canloop.config.experiment.BusFaults`)."""
        from canloop.busconf.forgery import next_forgery, random_control

        kind = self.faults.intruder
        spec = self.codec.spec("Control")
        rng = self.intruder_rng
        if kind == "random":
            msg = random_control(self.codec, bytes(int(v) for v in rng.integers(0, 256, spec.dlc)))
        elif kind == "forged":
            # what an intruder holding the DBC but not the data IDs sends after the last valid frame on the wire
            msg = next_forgery(self.codec, self.sent_control[-1] if self.sent_control else None,
                               self.faults.intruder_u)
        else:  # replay
            lag = self.faults.replay_lag
            if len(self.sent_control) < lag:
                return []
            msg = self.sent_control[-lag]
        self.injected[f"intruder.{kind}"] += 1
        tx = bus.transmit(t, spec.frame_id, spec.dlc)
        return [(tx.end_s, (msg, f"intruder.{kind}"))]

    def receive(self, receiver, frame, n: int):
        """The receiver's verdict on one delivered frame: the node message, or None (rejected / not for it)."""
        from canloop.busconf.codec import FrameRejected

        msg, origin = frame
        try:
            obj = receiver.receive(msg)
        except FrameRejected as err:
            self.rejected[f"{origin}/{err.reason}"] += 1
            return None
        if obj is None:
            return None
        self.accepted[origin] += 1
        if not 0 <= obj.k < n:  # only a frame that is not the loop's can carry such a k
            self.out_of_range += 1
            return None
        return obj

    def events(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for key, count in self.injected.items():
            out[f"bus.injected.{key}"] = count
        for origin, count in self.accepted.items():
            out[f"bus.accepted.{origin}"] = count
        for key, count in self.rejected.items():
            out[f"bus.rejected.{key}"] = count
        for node, rx in [("controller", r) for r in self.retired_rx + [self.controller_rx]] + [
                ("actuator", self.actuator_rx)]:
            for reason, count in rx.rejected.items():
                out[f"{node}.rejected.{reason}"] = out.get(f"{node}.rejected.{reason}", 0) + count
        if self.out_of_range:
            out["bus.accepted_out_of_range"] = self.out_of_range
        return out


def _with_data(msg, data: bytes):
    import can

    return can.Message(timestamp=msg.timestamp, arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                       dlc=msg.dlc, data=data)
