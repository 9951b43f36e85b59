"""How equal the batch engine is to the event engine, row by row, over the verification sweep of tests/test_batch.py.

Prints, from one run: the rows sent back to the event engine, and, by compensator and by plant kind (modal: no
matrix exponential in the plant's step; non-modal: dc_motor, third_order_lag), how many rows are equal to the bit
in everything (ISE, final theta, the design's model, every y and u), and the largest relative deviation of y, u
and the ISE. The CPU of each engine over the sweep. Usage: OPENBLAS_NUM_THREADS=1 .venv/bin/python
benchmarks/bench_batch_exactness.py [--rows N] [--quick] (default 2000 rows, the test's; --quick: 40 rows, the
suite's check that this runs, not its figures).
"""

from __future__ import annotations

import argparse
import collections
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from test_batch import _modal, _verification_configs  # noqa: E402  (the test's own draw of rows)

from canloop.sim.batch import simulate_batch  # noqa: E402
from canloop.sim.loop import simulate  # noqa: E402

TRACE = [0.1, 0.45, 0.05, 0.2, 0.7, 0.0, 0.3, 0.001, 0.32, 0.15]  # the test's trace file


def relative(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    diff = np.where(np.isnan(a) & np.isnan(b), 0.0, np.abs(a - b) / np.maximum(np.abs(b), 1e-300))
    return float(np.max(diff, initial=0.0))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rows", type=int, default=2000)
    ap.add_argument("--quick", action="store_true", help="40 rows: the suite's check that this runs")
    args = ap.parse_args()
    if args.quick:
        args.rows = 40
    with tempfile.TemporaryDirectory() as tmp:
        trace = Path(tmp) / "delays.csv"
        trace.write_text("\n".join(str(v) for v in TRACE) + "\n")
        configs = _verification_configs(args.rows, trace)
        cpu0 = time.process_time()
        traces = simulate_batch(configs)
        cpu_batch = time.process_time() - cpu0
        exact, total = collections.Counter(), collections.Counter()
        worst: dict[tuple, float] = collections.defaultdict(float)
        cpu_event = 0.0
        for cfg, tr in zip(configs, traces):
            if tr is None:
                continue
            cpu0 = time.process_time()
            ev = simulate(cfg)
            cpu_event += time.process_time() - cpu0
            key = (cfg.compensator, "modal" if _modal(cfg) else "non-modal")
            pairs = {"y": (tr.y_true, ev.y_true), "u": (tr.u, ev.u), "ise": ([tr.ise_sampled], [ev.ise]),
                     "theta": (tr.theta, ev.theta[-1]), "design": (tr.design_theta, ev.design_theta)}
            total[key] += 1
            exact[key] += all(np.array_equal(np.asarray(a, float), np.asarray(b, float), equal_nan=True)
                              for a, b in pairs.values())
            for name, (a, b) in pairs.items():
                worst[key + (name,)] = max(worst[key + (name,)], relative(a, b))
    sent_back = sum(tr is None for tr in traces)
    print(f"{len(configs)} rows, {sent_back} sent back to the event engine; CPU: batch engine {cpu_batch:.1f} s, "
          f"event engine {cpu_event:.1f} s")
    print("compensator  plant      rows  equal to the bit  largest relative deviation: y, u, ISE, theta, design")
    for key in sorted(total):
        devs = ", ".join(f"{worst[key + (n,)]:.2g}" for n in ("y", "u", "ise", "theta", "design"))
        print(f"{key[0]:<12} {key[1]:<10} {total[key]:>4}  {exact[key]:>16}  {devs}")
    print(f"in all: {sum(exact.values())} of {sum(total.values())} equal to the bit")
    return 0


if __name__ == "__main__":
    sys.exit(main())
