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

Faults (issue 5, all off by default; :class:`canloop.sim.experiment.BusFaults`): with any bus fault or intruder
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

import numpy as np

from canloop.sim.delays import parse_delay
from canloop.sim.experiment import ExperimentConfig, ise_continuous, ise_sampled
from canloop.nodes.actuator import Actuation, Actuator
from canloop.nodes.controller import AdaptiveController
from canloop.busconf.messages import Control, Measurement
from canloop.nodes.sensor import Sensor
from canloop.plant.integrator import PlantIntegrator

from canloop.busconf.codec import default_codec
from canloop.busconf.canbus import CanBusModel

_SAMPLE, _LOAD, _ACTUATE, _DELIVER_CTRL, _DELIVER_MEAS, _WATCHDOG, _INTRUDE, _RESTART = range(8)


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
    theta: np.ndarray  # estimate after sample k, eq. 20/21 order
    prediction_error: np.ndarray
    ise_sampled: float
    events: dict[str, int] = field(default_factory=dict)
    output_at: Callable[[np.ndarray], np.ndarray] | None = field(default=None, repr=False)  # exact y(t)

    @functools.cached_property
    def ise_continuous(self) -> float:
        """The integral of the continuous error (computed on first use: it evaluates y(t) on a fine grid)."""
        return ise_continuous(self.output_at, self.config.reference, self.config.ise_window_s)

    @property
    def ise(self) -> float:
        """The ISE under the configured definition (``config.ise_definition``)."""
        return self.ise_continuous if self.config.ise_definition == "continuous" else self.ise_sampled
    watchdog_log: list[tuple[float, str]] = field(default_factory=list)  # (instant, "trip" | "recover")
    applied_k: list[int] = field(default_factory=list)  # sample index of every value written, in write order

    @property
    def tau_actual(self) -> np.ndarray:
        return self.t_act - self.t

    def summary(self) -> dict:
        tau = self.tau_actual
        ok = np.isfinite(tau)
        return {
            "model": self.config.model,
            "delay": self.config.delay,
            "seed": self.config.seed,
            "samples": int(self.t.size),
            "ise": self.ise,
            "ise_definition": self.config.ise_definition,
            "ise_sampled": self.ise_sampled,
            "ise_continuous": self.ise_continuous,
            "theta": [float(v) for v in self.theta[-1]],
            "delay_mean_ms": float(np.mean(tau[ok]) * 1000.0),
            "delay_std_s": float(np.std(tau[ok])),
            "delay_injected_mean_ms": float(np.mean(self.tau_injected) * 1000.0),
            "delay_injected_std_s": float(np.std(self.tau_injected)),
            "events": dict(self.events),
        }


def simulate(cfg: ExperimentConfig, integrator=PlantIntegrator) -> Trace:
    """One experiment. ``integrator`` builds the plant (``integrator(plant, record=True)``); the default is exact."""
    h, n = cfg.h, cfg.n_samples
    taus = parse_delay(cfg.delay).values(n, cfg.seed, h)
    fx = cfg.effects
    rng = fx.rng()
    noise = rng.standard_normal(n) if fx.noise_std else np.zeros(n)
    lost = rng.random(n) < fx.packet_loss_rate if fx.packet_loss_rate else np.zeros(n, bool)

    codec = default_codec()  # frame layouts and quantisation from busconf/canloop.dbc
    meas_spec, ctrl_spec = codec.spec("Measurement"), codec.spec("Control")
    quantise_u = codec.quantiser("Control", "u")

    plant = integrator(cfg.plant, record=True)
    sensor = Sensor(h, quantise=codec.quantiser("Measurement", "y"))
    controller = AdaptiveController(cfg.controller_settings(), cfg.reference)
    actuator = Actuator(taus, h, computation_s=cfg.timing.actuator_s, watchdog=cfg.watchdog)
    # A babbling source (period 0) that never stops would hold the bus past the end of the run: stop it there.
    sources = [
        src if src.period_s > 0 or src.stop_s <= cfg.duration_s else replace(src, stop_s=cfg.duration_s)
        for src in cfg.interference
    ]
    bus = CanBusModel(cfg.bitrate_bps, sources=sources, seed=cfg.seed)
    timing = cfg.timing

    nan = np.full(n, np.nan)
    t_s, y_m, y_t, u_k = np.arange(n) * h, nan.copy(), nan.copy(), nan.copy()
    t_act, t_mrx, t_crx, pe = nan.copy(), nan.copy(), nan.copy(), nan.copy()
    theta = np.full((n, controller.theta.size), np.nan)

    queue: list = []
    seq = 0
    unencodable = 0

    def at(t: float, kind: int, payload) -> None:
        nonlocal seq
        heapq.heappush(queue, (t, kind, seq, payload))
        seq += 1

    at(0.0, _SAMPLE, 0)
    link = _FramedLink(codec, cfg.bus_faults, h) if cfg.bus_faults.active else None
    watchdog_armed = cfg.watchdog is not None
    if watchdog_armed:
        at(actuator.watchdog_deadline(), _WATCHDOG, None)
    if link is not None and cfg.bus_faults.intruder is not None:
        for t_intrude in link.intruder_instants(cfg.duration_s):
            at(t_intrude, _INTRUDE, None)
    applied_k: list[int] = []
    watchdog_log: list[tuple[float, str]] = []
    controller_down = False
    retired_events: list = []  # events of controller objects that died
    for t_down, t_up in cfg.controller_restarts:
        at(t_down, _RESTART, "down")
        at(t_up, _RESTART, "up")
    if fx.load_step_time_s is not None and fx.load_step_time_s <= cfg.duration_s:
        at(fx.load_step_time_s, _LOAD, None)

    while queue:
        t, kind, _, payload = heapq.heappop(queue)
        if kind == _SAMPLE:
            k = payload
            plant.advance_to(t)
            y_t[k] = plant.output()
            try:
                m = sensor.measure(k, fx.measure(y_t[k], noise[k]))
            except ValueError:  # a reading the frame cannot carry (not finite, out of range): nothing is sent
                unencodable += 1
            else:
                y_m[k] = m.y
                tx = bus.transmit(t + timing.sensor_s, meas_spec.frame_id, meas_spec.dlc)
                if link is None:
                    at(tx.end_s, _DELIVER_MEAS, m)
                else:
                    for t_rx, frame in link.send("Measurement", m, tx, bus):
                        at(t_rx, _DELIVER_MEAS, frame)
            if k + 1 < n:
                at(sensor.instant(k + 1), _SAMPLE, k + 1)
        elif kind == _DELIVER_MEAS:
            if controller_down:
                retired_events.append({"lost_while_down": 1})
                continue
            if link is not None:
                m = link.receive(link.controller_rx, payload, n)
                if m is None:
                    continue
            else:
                m: Measurement = payload
            t_mrx[m.k] = t
            c = controller.on_measurement(m)
            theta[m.k] = controller.theta
            pe[m.k] = controller.last_error
            if c is None:
                continue
            u_k[m.k] = c.u
            try:
                c = Control(c.k, quantise_u(c.u))
            except ValueError:
                unencodable += 1
                continue
            tx = bus.transmit(t + timing.controller_s, ctrl_spec.frame_id, ctrl_spec.dlc)
            if not lost[c.k]:
                if link is None:
                    at(tx.end_s, _DELIVER_CTRL, c)
                else:
                    for t_rx, frame in link.send("Control", c, tx, bus):
                        at(t_rx, _DELIVER_CTRL, frame)
        elif kind == _DELIVER_CTRL:
            if link is not None:
                payload = link.receive(link.actuator_rx, payload, n)
                if payload is None:
                    continue
            t_crx[payload.k] = t
            was_tripped = actuator.tripped
            a = actuator.on_control(t, payload)
            if a is not None:
                at(a.t_apply, _ACTUATE, a)
                if was_tripped and not actuator.tripped:
                    watchdog_log.append((t, "recover"))
                    at(actuator.watchdog_deadline(), _WATCHDOG, None)
        elif kind == _ACTUATE:
            a: Actuation = payload
            u = actuator.apply(a)
            if u is not None:
                plant.apply_at(t, fx.actuate(u) + fx.load(t))
                t_act[a.k] = t
                applied_k.append(a.k)
        elif kind == _LOAD:
            plant.apply_at(t, fx.actuate(actuator.u) + fx.load(t))
        elif kind == _WATCHDOG:
            deadline = actuator.watchdog_deadline()
            if deadline is None:
                continue  # tripped already: the next valid frame re-arms it
            if deadline > t:
                at(deadline, _WATCHDOG, None)  # a frame came in time: check again at the new deadline
                continue
            if t > cfg.duration_s:
                continue  # the run is over: the loop's last frame is not an outage
            safe = actuator.on_watchdog(t)
            watchdog_log.append((t, "trip"))
            if safe is not None:
                plant.apply_at(t, fx.actuate(safe) + fx.load(t))
        elif kind == _RESTART:
            if payload == "down":
                controller_down = True
                continue
            controller_down = False
            old = controller
            retired_events.append(dict(old.events))
            controller = AdaptiveController(cfg.controller_settings(), cfg.reference)
            controller.resume(old.theta if cfg.restart_from == "estimate" else None)
            if link is not None:  # a new node: frames of samples sampled before it started are stale
                from canloop.busconf.codec import Receiver

                link.retired_rx.append(link.controller_rx)
                link.controller_rx = Receiver(codec, ("Measurement",))
                link.controller_rx.guard.prime("Measurement", math.ceil(t / h - 1e-9) - 1)
        elif kind == _INTRUDE:
            for t_rx, frame in link.intrude(t, bus):
                at(t_rx, _DELIVER_CTRL, frame)

    end = max(plant.t, cfg.duration_s)
    plant.advance_to(end)
    r = cfg.reference.values(t_s)
    ise_s = ise_sampled(t_s, r - y_t, h, cfg.ise_window_s)
    controller_events = Counter(controller.events)
    for retired in retired_events:
        controller_events.update(retired)
    events = {f"controller.{k}": v for k, v in controller_events.items()}
    events.update({f"actuator.{k}": v for k, v in actuator.events.items()})
    if fx.packet_loss_rate:
        events["bus.lost_control"] = int(lost.sum())
    if unencodable:
        events["bus.unencodable"] = unencodable
    for source, count in bus.frames_by_source.items():
        events[f"bus.interference.{source}"] = count
    if link is not None:
        events.update(link.events())
    return Trace(
        config=cfg,
        t=t_s,
        r=r,
        y=y_m,
        y_true=y_t,
        u=u_k,
        tau_injected=taus,
        t_act=t_act,
        t_meas_rx=t_mrx,
        t_ctrl_rx=t_crx,
        theta=theta,
        prediction_error=pe,
        ise_sampled=ise_s,
        events=events,
        output_at=plant.outputs,
        watchdog_log=watchdog_log,
        applied_k=applied_k,
    )


class _FramedLink:
    """The loop's frames as bytes, with the faults of :class:`canloop.sim.experiment.BusFaults` (see its docstring).

    ``send`` encodes a node's frame (the sender's own alive counter), decides its faults and returns what the
    receiver gets, as (arrival instant, (can.Message, origin)); ``receive`` runs the receiver's
    :class:`~canloop.busconf.codec.Receiver` and counts by origin what was accepted and what rejected, so the
    campaign can tell that no corrupted or foreign frame was ever applied. Origins: ``loop``, ``duplicate``,
    ``reordered``, ``corrupted``, and ``intruder.random`` / ``intruder.forged`` / ``intruder.replay``.
    """

    def __init__(self, codec, faults, h: float) -> None:
        from collections import Counter

        from canloop.busconf.codec import Receiver

        self.codec = codec
        self.faults = faults
        self.h = h
        self.rng = np.random.default_rng(np.random.SeedSequence([int(faults.seed), 0xFA017]))
        self.intruder_rng = np.random.default_rng(np.random.SeedSequence([int(faults.seed), 0x1A7]))
        self.counters = {"Measurement": 0, "Control": 0}
        self.controller_rx = Receiver(codec, ("Measurement",))
        self.retired_rx: list = []  # receivers of controller nodes that were restarted
        self.actuator_rx = Receiver(codec, ("Control",))
        self.sent_control: list = []  # valid Control frames as sent (what an intruder can record and replay)
        self.injected: Counter[str] = Counter()
        self.accepted: Counter[str] = Counter()
        self.rejected: Counter[str] = Counter()  # "origin/reason"
        self.out_of_range = 0

    def _encode(self, name: str, obj):
        counter = self.counters[name]
        self.counters[name] = (counter + 1) % 16
        fields = {"k": obj.k, "y": obj.y} if name == "Measurement" else {"k": obj.k, "u": obj.u}
        return self.codec.encode(name, fields, counter=counter)

    def send(self, name: str, obj, tx, bus) -> list:
        msg = self._encode(name, obj)
        if name == "Control":
            self.sent_control.append(msg)
        f = self.faults
        draw = self.rng.random(4)  # always four draws per frame: the fault stream does not shift with the rates
        where = int(self.rng.integers(0, 8))
        flip = int(self.rng.integers(1, 256))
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

    def intruder_instants(self, duration_s: float) -> list[float]:
        f = self.faults
        start, stop = max(0.0, f.window_s[0]), min(duration_s, f.window_s[1])
        times, i = [], 0
        while start + i * f.intruder_period_s <= stop:
            times.append(start + i * f.intruder_period_s)
            i += 1
        return times

    def intrude(self, t: float, bus) -> list:
        """One intruder frame with Control's identifier (kinds in :class:`canloop.sim.experiment.BusFaults`)."""
        import can

        from cantools.autosar.end_to_end import compute_profile2_crc

        kind = self.faults.intruder
        spec = self.codec.spec("Control")
        rng = self.intruder_rng
        if kind == "random":
            data = bytes(int(v) for v in rng.integers(0, 256, spec.dlc))
            msg = can.Message(arbitration_id=spec.frame_id, is_extended_id=spec.is_extended, dlc=spec.dlc, data=data)
        elif kind == "forged":
            # What an intruder holding the DBC but not the data IDs sends: the next sample on the wire, the next
            # counter, its own u, and a CRC-8/AUTOSAR computed with data ID 0 (the real ones are 0x20..0x2F).
            last = self.sent_control[-1] if self.sent_control else None
            k = (self.codec.decode(last).seq + 1) if last is not None else 0
            counter = ((last.data[1] & 0x0F) + 1) % 16 if last is not None else 0
            valid = self.codec.encode("Control", {"k": k, "u": self.faults.intruder_u}, counter=counter)
            data = bytearray(valid.data)
            data[0] = compute_profile2_crc(bytes(data), 0x00)
            msg = _with_data(valid, bytes(data))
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
