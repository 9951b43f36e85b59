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
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field, replace

import numpy as np

from canloop.delays import parse_delay
from canloop.experiment import ExperimentConfig, ise_continuous, ise_sampled
from canloop.nodes.actuator import Actuation, Actuator
from canloop.nodes.controller import AdaptiveController
from canloop.nodes.messages import Control, Measurement
from canloop.nodes.sensor import Sensor
from canloop.plant.integrator import PlantIntegrator

from canloop.busconf.codec import default_codec
from canloop.canbus import CanBusModel

_SAMPLE, _LOAD, _ACTUATE, _DELIVER_CTRL, _DELIVER_MEAS = range(5)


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
    ise: float
    ise_sampled: float
    ise_continuous: float
    events: dict[str, int] = field(default_factory=dict)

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
    actuator = Actuator(taus, h, computation_s=cfg.timing.actuator_s)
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
                at(tx.end_s, _DELIVER_MEAS, m)
            if k + 1 < n:
                at(sensor.instant(k + 1), _SAMPLE, k + 1)
        elif kind == _DELIVER_MEAS:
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
                at(tx.end_s, _DELIVER_CTRL, c)
        elif kind == _DELIVER_CTRL:
            t_crx[payload.k] = t
            a = actuator.on_control(t, payload)
            if a is not None:
                at(a.t_apply, _ACTUATE, a)
        elif kind == _ACTUATE:
            a: Actuation = payload
            u = actuator.apply(a)
            if u is not None:
                plant.apply_at(t, fx.actuate(u) + fx.load(t))
                t_act[a.k] = t
        elif kind == _LOAD:
            plant.apply_at(t, fx.actuate(actuator.u) + fx.load(t))

    end = max(plant.t, cfg.duration_s)
    plant.advance_to(end)
    r = cfg.reference.values(t_s)
    ise_s = ise_sampled(t_s, r - y_t, h, cfg.ise_window_s)
    ise_c = ise_continuous(plant.outputs, cfg.reference, cfg.ise_window_s)
    events = {f"controller.{k}": v for k, v in controller.events.items()}
    events.update({f"actuator.{k}": v for k, v in actuator.events.items()})
    if fx.packet_loss_rate:
        events["bus.lost_control"] = int(lost.sum())
    if unencodable:
        events["bus.unencodable"] = unencodable
    for source, count in bus.frames_by_source.items():
        events[f"bus.interference.{source}"] = count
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
        ise=ise_c if cfg.ise_definition == "continuous" else ise_s,
        ise_sampled=ise_s,
        ise_continuous=ise_c,
        events=events,
    )
