"""The rig's own faults, diagnosed from its recordings (prints figures, asserts nothing; issue 12).

Each condition is injected into a run of the node processes (`canloop run`, what scripts/up.sh starts) and the
recording is diagnosed from the MCAP alone, with the recorded actuation instants and blind (--ignore-t-act): every
named cause with its estimate and 95 % interval. The injected value is in the condition's name; beside it, what
the record holds where the record is the truth: the share of updates the frame loss took (its schedule, drawn from
the seed) and the recorded actuation delays, which are also the loop's own delay (about 2.5 ms of wall time,
--speed times longer in experiment time) and the machine's scheduling lateness: a delay named beside the injected
cause is that one.

    .venv/bin/python benchmarks/bench_rig_diagnose.py [--speed 5] [--repeat 1] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

CONDITIONS = [  # (name, canloop run flags)
    ("gain 1.3", ["--delay", "ref", "--gain-ratio", "1.3"]),
    ("sensor bias 0.2", ["--delay", "ref", "--sensor-bias", "0.2"]),
    ("actuator limit 1.2", ["--delay", "ref", "--actuator-limit", "1.2"]),
    ("Control frames lost, p 0.2", ["--delay", "ref", "--loss", "0.2", "--loss-messages", "Control"]),
    ("constant delay 0.1 s", ["--delay", "const:0.1"]),
    ("controller clip --u-limit 1.2", ["--delay", "ref", "--u-limit", "1.2"]),
]


def _run(run_dir: Path, speed: float, flags: list[str]) -> Path:
    bus = f"udp_multicast,port={random.randint(44000, 60000)}"
    env = {**os.environ, "CANLOOP_RUNS_DIR": str(run_dir.parent)}
    done = subprocess.run([sys.executable, "-m", "canloop", "run", "--run-dir", str(run_dir), "--bus", bus,
                           "--speed", f"{speed:g}", *flags], env=env, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"canloop run {' '.join(flags)} failed: {done.stderr.strip().splitlines()[-1:]}")
    return run_dir / "canloop.mcap"


def _diagnose(path: Path, blind: bool) -> dict:
    done = subprocess.run([sys.executable, "-m", "canloop", "diagnose", str(path), "--json",
                           *(["--ignore-t-act"] if blind else [])], capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"canloop diagnose {path} failed: {done.stderr.strip()}")
    return json.loads(done.stdout)


def _fmt(cause: dict) -> str:
    parts = []
    for key, value in cause["estimate"].items():
        lo, hi = cause["interval"][key]
        parts.append(f"{key} {value:.4g} [{lo:.4g}, {hi:.4g}]")
    return f"{cause['cause']} ({', '.join(parts)})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--speed", type=float, default=5.0)
    ap.add_argument("--repeat", type=int, default=1, help="runs per condition")
    ap.add_argument("--out", metavar="DIR", help="keep the runs here (default: a temporary folder)")
    args = ap.parse_args()
    from canloop.recording.mcapfile import read_recording
    from canloop.sim.experiment import ExperimentConfig
    from canloop.sim.setup import LoopSetup

    root = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="canloop_rig_"))
    print(f"rig runs at speed {args.speed:g}, 40 s each, diagnosed from the MCAP; runs under {root}")
    for i, (name, flags) in enumerate(CONDITIONS):
        for rep_i in range(args.repeat):
            path = _run(root / f"condition{i}-run{rep_i}", args.speed, flags)
            rec = read_recording(path)
            cfg = ExperimentConfig.from_json(rec.metadata["config"])
            acted = [s for s in rec.samples if s.get("t_actuation_s") is not None]
            tau = np.array([s["t_actuation_s"] - s["t_sample_s"] for s in acted])
            late = np.array([s["t_sample_s"] - s["k"] * cfg.h for s in rec.samples if s.get("t_sample_s") is not None])
            lost = LoopSetup(cfg).lost_frames.get("Control")
            print(f"\n{name}: recorded delays mean {tau.mean() * 1e3:.1f} ms, std {tau.std() * 1e3:.1f} ms, "
                  f"max {tau.max() * 1e3:.0f} ms; readings late by up to {late.max() * 1e3:.0f} ms"
                  + (f"; updates lost {lost.sum() / cfg.n_samples:.3f}" if lost is not None else ""))
            for blind in (False, True):
                rep = _diagnose(path, blind)
                named = "; ".join(_fmt(c) for c in rep["causes"]) or "none"
                print(f"  {'blind ' if blind else 't_act '} {named}")


if __name__ == "__main__":
    main()
