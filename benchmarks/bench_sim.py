"""Speed of the virtual-time simulation, and its accuracy against a fine-step ODE solution of the same loop.

Prints, from one run: the median wall time of one 40 s experiment, the ratio of simulated to wall time, the time
of the 30-seed table (both cores), and, side by side on the same experiment, the loop with the plant integrated
by scipy's solve_ivp (RK45, max step 1 ms, rtol 1e-10) instead of the exact integrator: ISE agreement and speed
ratio. Usage: .venv/bin/python benchmarks/bench_sim.py [--repeats N]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from scipy import integrate

from canloop.config.experiment import ExperimentConfig
from canloop.sim.loop import simulate


class OdePlant:
    """The plant integrated numerically (the reference), with the PlantIntegrator interface simulate() uses."""

    def __init__(self, plant, record=True, max_step=0.001):
        self.A, self.B, self.C = plant.state_space
        self.t, self.u, self.xv = 0.0, 0.0, np.zeros(self.A.shape[0])
        self.max_step = max_step
        self.dense: list = []  # (t0, t1, OdeSolution)

    def advance_to(self, t):
        if t <= self.t:
            return
        u = self.u
        sol = integrate.solve_ivp(
            lambda _, x: self.A @ x + self.B * u, (self.t, t), self.xv, rtol=1e-10, atol=1e-12,
            max_step=self.max_step, dense_output=True,
        )
        self.dense.append((self.t, t, sol.sol))
        self.xv, self.t = sol.y[:, -1], t

    def set_input(self, u):
        self.u = float(u)

    def apply_at(self, t, u):
        self.advance_to(t)
        self.set_input(u)

    def output(self):
        return float(self.C @ self.xv)

    def outputs(self, times):
        starts = np.array([d[0] for d in self.dense])
        out = np.empty(len(times))
        for i, t in enumerate(times):
            j = max(0, int(np.searchsorted(starts, t, side="right")) - 1)
            out[i] = self.C @ self.dense[j][2](t)
        return out


def timed(fn, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), result


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=50)
    args = ap.parse_args()
    cfg = ExperimentConfig(model=2, delay="rd100", seed=0)
    simulate(cfg)  # warm caches and imports
    t_exact, tr = timed(lambda: simulate(cfg), args.repeats)
    print(f"one 40 s experiment (model 2, rd100): median {t_exact * 1000:.2f} ms over {args.repeats} runs, "
          f"{cfg.duration_s / t_exact:.0f}x real time (aim: < 10 ms, 4000x)")

    t_ode, tr_ode = timed(lambda: simulate(cfg, integrator=OdePlant), 3)
    for name in ("ise_sampled", "ise_continuous"):
        a, b = getattr(tr, name), getattr(tr_ode, name)
        print(f"{name:15}: exact {a:.9f}  solve_ivp {b:.9f}  relative difference {abs(a - b) / b:.2e}")
    print(f"max |y exact - y solve_ivp| over the samples: {np.nanmax(np.abs(tr.y_true - tr_ode.y_true)):.2e}")
    print(f"solve_ivp loop: {t_ode * 1000:.0f} ms, {t_ode / t_exact:.0f}x slower than the exact integrator")

    root = Path(__file__).resolve().parents[1]
    exe = root / ".venv" / "bin" / "canloop"
    cmd = [str(exe) if exe.exists() else "canloop", "table", "--seeds", "30", "--json"]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    t_table = time.perf_counter() - t0
    print(f"`canloop table --seeds 30` ({os.cpu_count()} cores, 6 delays x 2 models x 30 seeds, the command "
          f"line included): {t_table:.2f} s (aim: < 5 s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
