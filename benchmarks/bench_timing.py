"""Timing fidelity of the five-process emulation, from one run per speed factor and one pair of runs at once
(prints; asserts nothing).

    .venv/bin/python benchmarks/bench_timing.py [--speeds 1,4] [--duration 40] [--delay rd100] [--seed 0]
                                                [--model 2] [--affinity auto] [--rt auto] [--pair-speed 2]
                                                [--quick] [--keep DIR] [--json]

Each run is ``canloop run --json`` exactly as scripts/up.sh starts it (its own UDP port, a run directory under a
temporary folder), then its recording is read back and compared with ``canloop compare``. Printed per speed, in
milliseconds of WALL time, median (p50) / p99 / max:

- sampling jitter: |t_k - k h - offset| / S, t_k the sensor's measured sampling instant (offset: the median
  lateness, a constant that is not jitter);
- actuation error: |t_act - (k h + tau_k)| / S over the samples that were on time (their control frame arrived
  before t_k + tau_k): how precisely the actuator hits its absolute deadline; and separately the overruns
  (frame after its instant: applied at once), with the natural delay they show;
- both again for the first 10 samples (k < 10) apart from the rest: what start-up leaves in the loop;
- ``canloop compare``'s verdict and exit status, max |dy| and the first sample beyond tolerance;
- the loop's delay up to each sample's Control frame (the recorder's receive instant of Control(k) minus t_k): on
  every sample, where the natural delay is seen only on the overruns;
- frames lost and recorded, CPU per process, the per-sample work of each loop node (wall, and the node thread's
  CPU on the sample's critical path: from the receive call that got its frame, or its wake-up, to its output
  sent, which the machine's load does not inflate), the ISE against the
  simulation's (over equal coverage).

Before the runs, the machine's floor (``--probe S`` seconds on each CPU, 10 by default): a process pinned to the
CPU at SCHED_FIFO 99 (SCHED_OTHER where not permitted, said) wakes every 1 ms on an absolute deadline without a
spin tail and records how late (a cyclictest), beside /proc/stat's steal ticks over the same time (the hypervisor
taking the virtual CPU away). Whatever delays the probe delays every node on that CPU.

Then the two-runs case: seeds SEED + 1 and SEED + 2 at ``--pair-speed`` started 1 s apart, each as above, both
compared. The machine's load average is printed before and after every run: on a shared machine the figures are
those of its load.

--quick: a 0.5 s probe, and only the pair, 5 s at speed 10 (the suite's check that the benchmark runs, printed
as the one-run case is; not its figures).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def stats(values) -> dict:
    v = np.asarray(list(values), float)
    if v.size == 0:
        return {"median": float("nan"), "p99": float("nan"), "max": float("nan"), "n": 0}
    return {"median": float(np.median(v)), "p99": float(np.percentile(v, 99)), "max": float(v.max()), "n": int(v.size)}


FIRST = 10  # the first samples, reported apart


def load() -> str:
    return "load average " + ", ".join(f"{v:.2f}" for v in os.getloadavg())


def probe(cpu: int, seconds: float) -> str:
    """The floor of one CPU (module docstring), as one line."""
    from canloop.realtime.clock import PR_SET_TIMERSLACK, _lib, sleep_until_ns

    os.sched_setaffinity(0, [cpu])
    policy = "SCHED_FIFO 99"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(99))
    except PermissionError:
        policy = "SCHED_OTHER (SCHED_FIFO not permitted)"
    _lib().prctl(PR_SET_TIMERSLACK, 1, 0, 0, 0)
    locked = _lib().mlockall(3) == 0

    def steal() -> int | None:
        with open("/proc/stat") as fh:
            for line in fh:
                if line.startswith(f"cpu{cpu} "):
                    return int(line.split()[8])
        return None

    s0, t = steal(), time.monotonic_ns()
    end, late = t + int(seconds * 1e9), []
    while t < end:
        t += 1_000_000
        late.append((sleep_until_ns(t, spin_ns=0) - t) / 1e3)
    v = np.asarray(late)
    s1 = steal()
    stolen = "-" if s0 is None or s1 is None else f"{s1 - s0}"
    return (f"cpu{cpu}, {policy}{', memory locked' if locked else ''}: {v.size} wake-ups in {seconds:g} s late by "
            f"p50 {np.median(v):.1f} us, p99 {np.percentile(v, 99):.1f} us, p99.9 {np.percentile(v, 99.9):.1f} us, "
            f"max {v.max() / 1e3:.2f} ms; {int(np.sum(v > 1000))} over 1 ms; steal ticks (10 ms each) {stolen}")


def start_run(speed: float, seed: int, args, workdir: Path, tag: str) -> tuple[subprocess.Popen, Path]:
    run_dir = workdir / tag
    port = random.randint(44000, 60000)
    argv = [sys.executable, "-m", "canloop", "run", "--json", "--speed", str(speed), "--duration", str(args.duration),
            "--delay", args.delay, "--seed", str(seed), "--model", str(args.model), "--rt", args.rt,
            "--affinity", args.affinity, "--bus", f"udp_multicast,port={port}", "--run-dir", str(run_dir)]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    return proc, run_dir


def finish_run(proc: subprocess.Popen, speed: float, load_before: str) -> dict:
    out, err = proc.communicate()
    if proc.returncode != 0:
        sys.exit(f"canloop run failed ({proc.returncode}):\n{err}")
    return analyse(json.loads(out), speed, load_before)


def analyse(doc: dict, speed: float, load_before: str) -> dict:
    from canloop.config.experiment import ExperimentConfig
    from canloop.recording.mcapfile import read_recording

    rec = read_recording(doc["recording"])
    cfg = ExperimentConfig.from_json(doc["config"], "canloop run --json: config")
    h, n = cfg.h, cfg.n_samples
    samples = rec.samples
    sampled = [s for s in samples if s.get("t_sample_s") is not None]
    late = np.array([s["t_sample_s"] - s["k"] * h for s in sampled])
    offset = float(np.median(late)) if late.size else 0.0
    jitter = {s["k"]: abs(s["t_sample_s"] - s["k"] * h - offset) * 1e3 / speed for s in sampled}
    on_time = [s for s in samples if s.get("t_actuation_s") is not None and not s.get("overrun")]
    overruns = [s for s in samples if s.get("t_actuation_s") is not None and s.get("overrun")]
    act = {s["k"]: abs(s["t_actuation_s"] - (s["k"] * h + s["tau_injected_s"])) * 1e3 / speed for s in on_time}
    natural_ms = [(s["t_actuation_s"] - s["t_sample_s"]) * 1e3 / speed for s in overruns]
    to_control_ms = control_on_the_bus_ms(rec, {s["k"]: s["t_sample_s"] for s in sampled}, speed, h)
    stops = {e["node"]: e["detail"] for e in rec.events if e["kind"] == "stop"}
    compared = subprocess.run([sys.executable, "-m", "canloop", "compare", doc["recording"], "--json"],
                              capture_output=True, text=True, cwd=ROOT)
    cmp = json.loads(compared.stdout) if compared.stdout.strip() else None
    replay = doc["replay"]

    def split(d: dict) -> dict:
        return {"all": stats(d.values()), "first": stats(v for k, v in d.items() if k < FIRST),
                "rest": stats(v for k, v in d.items() if k >= FIRST)}

    return {
        "speed": speed,
        "seed": cfg.seed,
        "samples": len(samples),
        "n": n,
        "frames_recorded": sum(replay["frames"]["by_message"].get(m, 0) for m in ("Measurement", "Control")),
        "frames_lost": replay["frames"]["lost"],
        "sampling_jitter_ms": split(jitter),
        "actuation_error_ms": split(act),
        "worst_actuation": max(act.items(), key=lambda kv: kv[1]) if act else None,
        "overruns": len(overruns),
        "natural_delay_ms": stats(natural_ms),
        "control_on_bus_ms": stats(to_control_ms),
        "cpu_loop_s": {name: d.get("cpu_loop_s") for name, d in stops.items()},
        "work_us": {name: d.get("work_us") for name, d in stops.items() if d.get("work_us")},
        "work_cpu_us": {name: d.get("work_cpu_us") for name, d in stops.items() if d.get("work_cpu_us")},
        "rehearsal": {name: d.get("rehearsal") for name, d in stops.items() if d.get("rehearsal")},
        "records_dropped": sum(d.get("records_dropped") or 0 for d in stops.values()),
        "wall_loop_s": cfg.duration_s / speed,
        "compare_exit": compared.returncode,
        "compare": None if cmp is None else {
            "verdict": cmp["verdict"], "max_dy": cmp["summary"]["y"]["max_abs"],
            "first_k": min((s["first_divergence_k"] for s in cmp["summary"].values()
                            if s["first_divergence_k"] is not None), default=None),
            "over": {q: s["samples_over_tolerance"] for q, s in cmp["summary"].items() if s["samples_over_tolerance"]},
            "ise_emulation": cmp["ise"]["emulation"], "ise_simulation": cmp["ise"]["simulation"],
            "overruns_emulation_only": cmp["timing"]["overruns_emulation_only"]},
        "realtime": rec.metadata.get("realtime", {}),
        "load_before": load_before,
        "load_after": load(),
        "recording": doc["recording"],
    }


def control_on_the_bus_ms(rec, t_sample: dict[int, float], speed: float, h: float) -> list[float]:
    """Per sample, the loop's delay up to its Control frame, in wall ms: the instant the recorder heard Control(k)
    (its kernel receive stamp, on another CPU) minus the sensor's sampling instant t_k. Every sample has one, not
    only the overruns whose natural delay compare judges: the figure to watch for the loop's own delay."""
    from canloop.busconf.codec import FrameRejected, default_codec
    from canloop.recording.mcapfile import frame_message

    codec = default_codec()
    control_id = codec.spec("Control").frame_id
    out = []
    for frame in rec.frames:
        if frame.get("id") != control_id:
            continue
        try:
            decoded = codec.decode(frame_message(frame, frame["t_s"]))
        except FrameRejected:
            continue
        modulus = codec.spec("Control").seq_modulus  # the frame carries k modulo 2^16: the sample nearest its instant
        k = decoded.seq + modulus * round((frame["t_s"] / h - decoded.seq) / modulus)
        if decoded.name == "Control" and k in t_sample:
            out.append((frame["t_s"] - t_sample[k]) * 1e3 / speed)
    return out


def fmt(s: dict, digits: int = 4) -> str:
    if not s["n"]:
        return "-"
    return f"{s['median']:.{digits}f} / {s['p99']:.{digits}f} / {s['max']:.{digits}f}"


def print_runs(results: list[dict]) -> None:
    print(f"{'speed':>5} {'seed':>4} {'samples':>8} {'lost':>4} {'':4} {'sampling jitter':>24} "
          f"{'actuation error (on time)':>26} {'n':>4} {'overruns':>8}")
    for r in results:
        for part, label in (("all", "all"), ("first", f"k<{FIRST}"), ("rest", f"k>={FIRST}")):
            lead = (f"{r['speed']:>5g} {r['seed']:>4} {r['samples']:>4}/{r['n']:<3} {r['frames_lost']:>4}"
                    if part == "all" else f"{'':>5} {'':>4} {'':>8} {'':>4}")
            print(f"{lead} {label:>5} {fmt(r['sampling_jitter_ms'][part]):>24} "
                  f"{fmt(r['actuation_error_ms'][part]):>26} {r['actuation_error_ms'][part]['n']:>4}"
                  + (f" {r['overruns']:>8}" if part == "all" else ""))
    print()
    for r in results:
        c = r["compare"] or {}
        worst = r["worst_actuation"]
        ise = ("-" if c.get("ise_emulation") is None else
               f"{c['ise_emulation']:.4f} against {c['ise_simulation']:.4f} simulated over the same samples")
        print(f"  speed {r['speed']:g} seed {r['seed']}: canloop compare exit {r['compare_exit']} "
              f"({c.get('verdict')}; max |dy| {c.get('max_dy') or 0:.2e}; first sample beyond tolerance "
              f"{c.get('first_k')}; over tolerance {c.get('over') or '-'}); ISE {ise}; worst actuation error "
              + (f"{worst[1]:.4f} ms at k = {worst[0]}" if worst else "-")
              + f"; natural delay {fmt(r['natural_delay_ms'], 2)} ms; Control(k) on the bus after t_k "
                f"{fmt(r['control_on_bus_ms'], 2)} ms; {r['load_before']} before, "
                f"{r['load_after']} after")
        cpu = ", ".join(f"{name} {v:.2f}" for name, v in sorted(r["cpu_loop_s"].items()) if v is not None)
        work = ", ".join(f"{name} {w['median']:.0f}/{w['p99']:.0f}" for name, w in sorted(r["work_us"].items()))
        work_cpu = ", ".join(f"{name} {w['median']:.0f}/{w['p99']:.0f}"
                             for name, w in sorted(r.get("work_cpu_us", {}).items()))
        rehearsed = ", ".join(f"{name} {v['rehearsals']}" + (f" (failed: {v['failed']})" if v["failed"] else "")
                              for name, v in sorted(r.get("rehearsal", {}).items()))
        print(f"      CPU in the loop (s): {cpu}; work per sample median/p99 (us): wall {work}; its thread CPU "
              f"{work_cpu or '-'}; records dropped {r['records_dropped']}; rehearsals {rehearsed or 'off'}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--speeds", default="1,4")
    p.add_argument("--duration", type=float, default=40.0)
    p.add_argument("--delay", default="rd100")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--model", type=int, default=2)
    p.add_argument("--affinity", default="auto")
    p.add_argument("--rt", default="auto")
    p.add_argument("--pair-speed", type=float, default=2.0, help="the two-runs case's speed (0: not run)")
    p.add_argument("--probe", type=float, default=10.0, metavar="S",
                   help="seconds of the floor probe on each CPU before the runs (0: none)")
    p.add_argument("--probe-cpu", nargs=2, help=argparse.SUPPRESS)
    p.add_argument("--quick", action="store_true",
                   help="only the pair, 5 s at speed 10: the suite's check that this runs")
    p.add_argument("--keep", metavar="DIR", help="keep the run directories here (default: a temporary folder)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    if args.probe_cpu:  # the probe runs in a process of its own (its scheduling class and CPU are its own)
        print(probe(int(args.probe_cpu[0]), float(args.probe_cpu[1])))
        return
    if args.quick:
        args.speeds, args.duration, args.pair_speed, args.probe = "", 5.0, 10.0, 0.5
    floor = []
    for cpu in sorted(os.sched_getaffinity(0)) if args.probe else []:
        done = subprocess.run([sys.executable, __file__, "--probe-cpu", str(cpu), str(args.probe)],
                              capture_output=True, text=True)
        floor.append(done.stdout.strip() or f"cpu{cpu}: probe failed: {done.stderr.strip()[-200:]}")
    floor_load = load()
    speeds = [float(v) for v in args.speeds.split(",") if v]
    workdir = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="canloop-bench-"))
    workdir.mkdir(parents=True, exist_ok=True)
    results = []
    for speed in speeds:
        before = load()
        proc, _ = start_run(speed, args.seed, args, workdir, f"speed{speed:g}")
        results.append(finish_run(proc, speed, before))
    pair = []
    if args.pair_speed:
        before = load()
        first = start_run(args.pair_speed, args.seed + 1, args, workdir, "pair-a")
        time.sleep(1.0)
        second = start_run(args.pair_speed, args.seed + 2, args, workdir, "pair-b")
        pair = [finish_run(first[0], args.pair_speed, before), finish_run(second[0], args.pair_speed, before)]
    if args.json:
        json.dump({"floor": floor, "runs": results, "pair": pair}, sys.stdout, indent=1, default=float)
        print()
        return

    print(f"canloop timing fidelity: model {args.model}, {args.delay}, {args.duration:g} s per run, --rt {args.rt} "
          f"--affinity {args.affinity}, {os.cpu_count()} CPUs; {load()} at the end")
    rt = results[0]["realtime"] if results else pair[0]["realtime"]
    for name, info in sorted(rt.items()):
        if info:
            flags = [info.get("scheduler", "?") + (f" {info['priority']}" if info.get("priority") else ""),
                     f"cpu {info.get('affinity')}",
                     "memory locked" if info.get("memory_locked") else "memory not locked",
                     "gc disabled" if info.get("gc_disabled") else "gc on"]
            print(f"  {name:10s} {', '.join(flags)}" + "".join(f"; {note}" for note in info.get("notes", [])
                                                            if "by design" not in note))
    if floor:
        print()
        print(f"the machine's floor, before the runs ({floor_load} after the probes): a probe on each CPU, woken "
              "every 1 ms")
        for line in floor:
            print(f"  {line}")
    print()
    print("one run per speed; ms of wall time, median / p99 / max; the first samples apart from the rest")
    print_runs(results)
    if not results:
        print("  (no run: --speeds is empty)")
    if pair:
        print()
        print(f"two runs at once at speed {args.pair_speed:g} (seeds {args.seed + 1} and {args.seed + 2}, started "
              f"1 s apart); loop CPUs: " + ", ".join(str((r["realtime"].get("sensor") or {}).get("affinity"))
                                                     for r in pair))
        print_runs(pair)
    print(f"recordings: {', '.join(r['recording'] for r in results + pair)}")


if __name__ == "__main__":
    main()
