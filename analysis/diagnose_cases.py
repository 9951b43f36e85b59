"""Measured data with one hidden effect, for the tests and the benchmark of ``canloop diagnose``.

The generator knows the truth; diagnose never sees it (it only reads the CSV written from ``Case.record``).
Closed loop: the virtual-time runtime :func:`canloop.sim.loop.simulate` (the adaptive controller of eqs. 20-23 in the
loop, the CAN bus model, the effects on the true-plant side). Open loop: a random staircase input through the
exact plant integrator with the same :class:`~canloop.plant.effects.PlantEffects` signal path and the same delay
sequences; the actuation instants t_act are recorded in both.

Effect sizes are drawn from ranges where the effect is visible above the noise in a 60 s record (stated in
``RANGES``); the estimate tolerances the tests and the benchmark use are ``TOLERANCE``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from canloop.plant import PlantIntegrator, paper_plant
from canloop.plant.effects import PlantEffects

from .diagnose_causes import CAUSES

CAUSES_ALL = ("none", *CAUSES)  # what a hidden-effect case can be: one of the diagnosis's causes, or none

# size ranges (both loops unless split); signs drawn at random where it says +-
RANGES = {
    "fractional_delay": "delay sequence rd75, rd100, norm or invgam (Table 1)",
    "constant_delay": "const:D, D in [0.08, 0.9] s (open loop), [0.08, 0.3] s (closed loop: stays stable)",
    "actuator_saturation": "limit in [0.5, 0.85] x max |u| of the same run without the effect",
    "deadzone": "width in [0.1, 0.4]",
    "quantization": "step in [0.02, 0.1]",
    "gain_mismatch": "ratio in [0.6, 0.85] or [1.15, 1.5]",
    "packet_loss": "rate in [0.1, 0.4]",
    "load_disturbance": "time in [8, 45] s, magnitude +-[0.2, 0.8]",
    "sensor_bias": "bias +-[0.03, 0.3]",
    "none": "noise only",
}


def tolerance(cause: str, key: str, truth: dict[str, float], h: float) -> float:
    """Allowed |estimate - truth| for a key of a cause."""
    v = abs(truth[key])
    return {
        ("fractional_delay", "mean_s"): 0.12 * h,
        ("fractional_delay", "std_s"): 0.5 * truth.get("std_s", 0.0) + 0.02,
        ("constant_delay", "delay_s"): 0.03 * h + 0.05 * v,
        ("actuator_saturation", "limit"): 0.1 * v,
        ("deadzone", "width"): 0.2 * v + 0.02,
        ("quantization", "step"): 0.01 * v,
        ("gain_mismatch", "gain_ratio"): 0.05 * v,
        ("packet_loss", "rate"): 0.5 * v + 0.03,
        ("load_disturbance", "time_s"): 2 * h,
        ("load_disturbance", "magnitude"): 0.2 * v,
        ("sensor_bias", "bias"): 0.2 * v + 0.01,
    }[(cause, key)]


@dataclass
class Case:
    cause: str
    loop: str  # "closed" | "open"
    truth: dict[str, float]
    effects: PlantEffects
    delay: str
    seed: int
    t: np.ndarray
    y: np.ndarray
    u: np.ndarray
    r: np.ndarray | None
    t_act: np.ndarray
    info: dict = field(default_factory=dict)

    def write_csv(self, path, with_t_act: bool = False) -> None:
        from .diagnose_data import write_csv

        write_csv(path, self.t, self.y, self.u, self.r, self.t_act if with_t_act else None)


def open_loop(effects: PlantEffects, delay: str, seed: int, duration_s: float = 60.0, h: float = 0.33):
    """A random staircase u (levels in [-2, 2], held 1-4 s) through the plant with the effects."""
    from canloop.sim.delays import parse_delay

    n = int(math.floor(duration_s / h + 1e-9)) + 1
    rng = np.random.default_rng([seed, 0x0BE11])
    t = np.arange(n) * h
    u = np.empty(n)
    level, until = 0.0, 0.0
    for k in range(n):
        if t[k] >= until:
            level = rng.uniform(-2, 2)
            until = t[k] + rng.uniform(1.0, 4.0)
        u[k] = level
    taus = parse_delay(delay).values(n, seed, h)
    fx_rng = effects.rng()
    noise = fx_rng.standard_normal(n) if effects.noise_std else np.zeros(n)
    lost = fx_rng.random(n) < effects.packet_loss_rate if effects.packet_loss_rate else np.zeros(n, bool)
    events = []  # (time, order, kind, k)
    for k in range(n):
        events.append((t[k], 1, "sample", k))
        if not lost[k]:
            events.append((t[k] + taus[k], 2, "act", k))
    if effects.load_step_time_s is not None:
        events.append((effects.load_step_time_s, 0, "load", -1))
    events.sort()
    plant = PlantIntegrator(paper_plant())
    y = np.empty(n)
    t_act = np.full(n, np.nan)
    held = 0.0
    last_k = -1
    for time, _, kind, k in events:
        if kind == "sample":
            plant.advance_to(time)
            y[k] = effects.measure(plant.output(), noise[k])
        elif kind == "act":
            if k < last_k:  # an older update overtaken by a newer one is dropped by the actuator
                continue
            last_k = k
            held = u[k]
            plant.apply_at(time, effects.actuate(held) + effects.load(time))
            t_act[k] = time
        else:
            plant.apply_at(time, effects.actuate(held) + effects.load(time))
    return t, y, u, t_act, taus


def closed_loop(effects: PlantEffects, delay: str, seed: int, duration_s: float = 60.0):
    from canloop.sim.experiment import ExperimentConfig
    from canloop.sim.loop import simulate

    tr = simulate(ExperimentConfig(model=1, delay=delay, seed=seed, duration_s=duration_s, effects=effects))
    ok = np.isfinite(tr.u)
    u = np.where(ok, tr.u, 0.0)
    return tr.t, tr.y, u, tr.r, tr.t_act


def draw_case(seed: int, cause: str | None = None, loop: str | None = None, duration_s: float = 60.0,
              noise_std: float | None = None) -> Case:
    rng = np.random.default_rng([seed, 0xD1A6])
    cause = cause or str(rng.choice(CAUSES_ALL))
    loop = loop or str(rng.choice(["closed", "open"]))
    noise = float(rng.uniform(0.005, 0.02)) if noise_std is None else noise_std
    sign = float(rng.choice([-1.0, 1.0]))
    fx: dict = {"noise_std": noise, "seed": seed}
    delay = "ref" if loop == "closed" else "const:0"
    truth: dict[str, float] = {}
    if cause == "fractional_delay":
        delay = str(rng.choice(["rd75", "rd100", "norm", "invgam"]))
    elif cause == "constant_delay":
        # closed loop: the model-1 loop goes unstable beyond about one period of dead time
        d = float(rng.uniform(0.08, 0.3) if loop == "closed" else rng.uniform(0.08, 0.9))
        delay = f"const:{d!r}"
        truth["delay_s"] = d
    elif cause == "actuator_saturation":
        # relative to the largest |u| of the same run without the effect, so that the limit binds
        nominal = PlantEffects(noise_std=noise, seed=seed)
        u_nom = (closed_loop(nominal, delay, seed, duration_s) if loop == "closed"
                 else open_loop(nominal, delay, seed, duration_s))[2]
        lim = float(rng.uniform(0.5, 0.85)) * float(np.max(np.abs(u_nom)))
        fx["saturation_limit"] = lim
        truth["limit"] = lim
    elif cause == "deadzone":
        w = float(rng.uniform(0.1, 0.4))
        fx["deadzone_width"] = w
        truth["width"] = w
    elif cause == "quantization":
        q = float(rng.uniform(0.02, 0.1))
        fx["quantization_step"] = q
        truth["step"] = q
    elif cause == "gain_mismatch":
        g = float(rng.uniform(0.6, 0.85) if rng.random() < 0.5 else rng.uniform(1.15, 1.5))
        fx["gain_ratio"] = g
        truth["gain_ratio"] = g
    elif cause == "packet_loss":
        p = float(rng.uniform(0.1, 0.4))
        fx["packet_loss_rate"] = p
        truth["rate"] = p
    elif cause == "load_disturbance":
        T = float(rng.uniform(8.0, min(45.0, duration_s - 10)))
        m = sign * float(rng.uniform(0.2, 0.8))
        fx["load_step_time_s"] = T
        fx["load_step_magnitude"] = m
        truth.update(time_s=T, magnitude=m)
    elif cause == "sensor_bias":
        b = sign * float(rng.uniform(0.03, 0.3))
        fx["sensor_bias"] = b
        truth["bias"] = b
    effects = PlantEffects(**fx)
    if loop == "closed":
        t, y, u, r, t_act = closed_loop(effects, delay, seed, duration_s)
    else:
        t, y, u, t_act, _ = open_loop(effects, delay, seed, duration_s)
        r = None
    if cause == "fractional_delay":
        tau = (t_act - t)[np.isfinite(t_act)]
        truth.update(mean_s=float(np.mean(tau)), std_s=float(np.std(tau)))
    return Case(cause, loop, truth, effects, delay, seed, t, y, u, r, t_act, {"noise_std": noise})
