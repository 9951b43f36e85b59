"""One network run: the timing of every task and frame (:mod:`canloop.network.timing`), each loop run by the
single-loop runtime with the delays that timing produced, and the bounds of :mod:`canloop.network.analysis`
beside what was observed.

How a loop is run: its tau_k sequence (plus ``extra_delay`` if the network file asks for one) is written, at
full precision, to a delay trace and given to :func:`canloop.sim.loop.simulate` as ``file:PATH`` (the existing
delay machinery: the actuator writes u(k) at t_k + tau_k). The single-loop run is given zero computation times
and the network's bit rate with no other traffic, so its own sensor-to-actuator path (two frames) is never
longer than the network's tau_k (which contains the same two frames, worst-case stuffed, and three tasks): the
actuator applies every u(k) at exactly t_k + tau_k, never as an overrun (``events["actuator.overrun"]`` is
reported, and is 0). The loop's time origin is its first sample (an ``offset_s`` shifts only the network's
timing), and its sampling period is h in the control run, also on a node whose clock drifts (a relative error
of drift_ppm 1e-6 in h, left out).
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import numpy as np

from .analysis import FrameModel, NetworkBounds, TaskModel, analyse
from .model import Network
from .timing import NetworkTiming, simulate_timing

HISTOGRAM_BINS = 20


def analysis_models(net: Network) -> tuple[list[TaskModel], list[FrameModel]]:
    """The network as the holistic analysis sees it (global-time periods, worst-case frame times)."""
    from canloop.busconf.canbus import frame_time_s

    tasks = []
    for t in net.tasks.values():
        node = net.nodes[t.node]
        tasks.append(TaskModel(t.name, t.node, node.scheduler, t.exec_time.high_s, t.exec_time.low_s, t.priority,
                               net.task_deadline_s(t.name),
                               t.period_s * node.clock_factor if t.period_s is not None else None, t.released_by,
                               t.sends))
    frames = []
    for f in net.frames.values():
        # the earliest reception after the start: a background frame with exact stuffing may carry no stuff bit
        best = "nominal" if net.stuffing == "exact" and f.sent_by is None else "worst"
        frames.append(FrameModel(f.name, f.can_id, frame_time_s(net.bitrate_bps, f.dlc),
                                 frame_time_s(net.bitrate_bps, f.dlc, stuffing=best, include_ifs=False),
                                 net.frame_period_s(f.name) if f.sent_by is None else None, f.jitter_s, f.sent_by))
    return tasks, frames


def bounds(net: Network) -> tuple[NetworkBounds, dict[str, float | None]]:
    """The analysis of every task and frame, and each loop's sampling-to-actuation bound (None: none)."""
    tasks, frames = analysis_models(net)
    result = analyse(tasks, frames, net.bitrate_bps)
    by_task, by_frame = {t.name: t for t in tasks}, {f.name: f for f in frames}
    loops = {}
    for p in net.loops:
        b = result.chain_bound_s([p.sensor, p.measurement, p.controller, p.control, p.actuator], by_task, by_frame)
        if b is not None and p.extra_delay is not None:
            from canloop.config.delays import parse_delay

            b += parse_delay(p.extra_delay, p.h).support(p.h)[1]
        loops[p.name] = b
    return result, loops


def _stats(values: np.ndarray) -> tuple[float | None, float | None]:
    if values.size == 0:
        return None, None
    return float(np.max(values)), float(np.percentile(values, 99))


def loop_delays(net: Network, timing: NetworkTiming, seed: int) -> dict[str, np.ndarray]:
    """Each loop's tau_k: the emergent delay plus its ``extra_delay`` (drawn from its own generator)."""
    from canloop.config.delays import parse_delay

    out = {}
    for p in net.loops:
        tau = timing.loops[p.name].tau_s.copy()
        if p.extra_delay is not None:
            tau = tau + parse_delay(p.extra_delay, p.h).values(tau.size, seed, p.h)
        out[p.name] = tau
    return out


def run_loop(net: Network, placement, tau_s: np.ndarray, seed: int):
    """The single-loop run of one placed loop with its delays (module docstring); returns the Trace."""
    from canloop.config.experiment import NodeTiming
    from canloop.sim.loop import simulate

    with tempfile.TemporaryDirectory(prefix="canloop-network-") as tmp:
        path = Path(tmp) / f"{placement.name}.tau"
        path.write_text("".join(f"{v!r}\n" for v in tau_s.tolist()))
        cfg = placement.loop.experiment(model=placement.model, compensator=placement.compensator,
                                        delay=f"file:{path}", seed=seed, duration_s=net.duration_s,
                                        timing=NodeTiming(0.0, 0.0, 0.0), bitrate_bps=int(round(net.bitrate_bps)))
        return simulate(cfg)


def run_network(net: Network, seed: int | None = None, *, control: bool = True) -> dict:
    """The whole report ``canloop network --json`` prints (keys in docs/networks.md). ``control`` False: the
    timing and the bounds only (no loop is run).

    With one BLAS thread (:func:`canloop.blas.one_blas_thread`): with OpenBLAS's default two, a network's small
    matrices kept the second core spinning for nothing (four runs of networks/threeservos_rm.toml: 0.59 s wall for
    1.17 s of CPU, against 0.69 s of CPU with one thread), and two workers of a network sweep spun against each
    other. The same bits either way."""
    from canloop.blas import one_blas_thread

    with one_blas_thread():
        return _run_network(net, seed, control)


def _run_network(net: Network, seed: int | None, control: bool) -> dict:
    seed = net.seed if seed is None else seed
    timing = simulate_timing(net, seed)
    analysed, loop_bounds = bounds(net)
    violations = []

    tasks_out = []
    for name, task in net.tasks.items():
        rec, b, params = timing.tasks[name], analysed.tasks[name], analysed.task_params[name]
        observed_max, observed_p99 = _stats(rec.responses_s)
        edf = net.nodes[task.node].scheduler == "edf"
        within = b.value_s is None or observed_max is None or observed_max <= b.value_s + 1e-12
        if not within:
            violations.append(f"task {name}: observed {observed_max} s > bound {b.value_s} s")
        tasks_out.append({
            "node": task.node, "name": name, "scheduler": "edf" if edf else "fp",
            "priority": None if edf else task.priority, "deadline_s": net.task_deadline_s(name),
            "period_s": params.period_s, "jitter_s": params.jitter_s, "wcet_s": task.exec_time.high_s,
            "bcet_s": task.exec_time.low_s, "jobs": len(rec.completions_s), "deadline_misses": rec.deadline_misses,
            "observed_max_s": observed_max, "observed_p99_s": observed_p99,
            "bound_s": b.value_s, "bound_note": b.reason, "utilisation": b.utilisation, "within_bound": within,
        })

    frames_out = []
    for name, frame in net.frames.items():
        rec, b, params = timing.frames[name], analysed.frames[name], analysed.frame_params[name]
        observed_max, observed_p99 = _stats(rec.responses_s)
        within = b.received_s is None or observed_max is None or observed_max <= b.received_s + 1e-12
        if not within:
            violations.append(f"frame {name}: observed {observed_max} s > bound {b.received_s} s")
        kind = "loop" if frame.sent_by is not None else ("sporadic" if frame.sporadic else "periodic")
        frames_out.append({
            "name": name, "id": frame.can_id, "dlc": frame.dlc, "kind": kind, "period_s": params.period_s,
            "jitter_s": params.jitter_s, "instances": len(rec.received_s),
            "observed_max_s": observed_max, "observed_p99_s": observed_p99,
            "bound_s": b.received_s, "bound_note": b.reason, "utilisation_hep": b.utilisation,
            "within_bound": within,
        })

    loops_out = []
    taus = loop_delays(net, timing, seed)
    for p in net.loops:
        lt, tau = timing.loops[p.name], taus[p.name]
        bound = loop_bounds[p.name]
        within = bound is None or float(np.max(tau)) <= bound + 1e-12
        if not within:
            violations.append(f"loop {p.name}: observed delay {float(np.max(tau))} s > bound {bound} s")
        top = max(p.h, float(np.max(tau)))
        counts, edges = np.histogram(tau, bins=HISTOGRAM_BINS, range=(0.0, top))
        entry = {
            "name": p.name, "loop": p.loop.name, "loop_file": p.loop_file, "model": p.model,
            "compensator": p.compensator, "h_s": p.h, "extra_delay": p.extra_delay, "samples": int(tau.size),
            "delay_mean_s": float(np.mean(tau)), "delay_std_s": float(np.std(tau)),
            "delay_max_s": float(np.max(tau)), "delay_p99_s": float(np.percentile(tau, 99)),
            "delay_bound_s": bound,
            "delay_bound_note": "" if bound is not None else "a stage of the chain has no bound (see its task or "
                                                            "frame)",
            "late_samples": lt.late, "actuated_after_end": lt.after_end,
            "delay_histogram": {"edges_s": [float(e) for e in edges], "counts": [int(c) for c in counts]},
            "within_bound": within,
        }
        if control:
            trace = run_loop(net, p, tau, seed)
            summary = trace.summary()
            entry.update({"ise": trace.ise, "ise_definition": trace.config.ise_definition,
                          "diverged": summary["diverged"], "y_max_abs": summary["y_max_abs"],
                          "overruns": int(trace.events.get("actuator.overrun", 0)),
                          "superseded": int(trace.events.get("actuator.superseded", 0))})
            entry["_trace"] = trace
        loops_out.append(entry)

    return {
        "name": net.name, "description": net.description, "seed": seed, "duration_s": net.duration_s,
        "bitrate_bps": net.bitrate_bps, "stuffing": net.stuffing,
        "bus_utilisation": analysed.bus_utilisation,
        "bus_load_observed": timing.bus_busy_s / max(timing.end_s, net.duration_s),
        "node_utilisation": analysed.node_utilisation,
        "frames": frames_out, "tasks": tasks_out, "loops": loops_out, "violations": violations,
        "_timing": timing,
    }


def strip_traces(doc: dict) -> dict:
    """The report without the loops' traces and the timing records (what is printed as JSON)."""
    return {**{k: v for k, v in doc.items() if k != "_timing"},
            "loops": [{k: v for k, v in loop.items() if k != "_trace"} for loop in doc["loops"]]}


def write_plots(doc: dict, out: Path) -> list[Path]:
    """delays.png (each loop's delay histogram with its bound) and outputs.png (each loop's y and r)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    loops = doc["loops"]
    written = []
    if not loops:
        return written
    fig, axes = plt.subplots(len(loops), 1, figsize=(7, 1.8 * len(loops) + 0.8), squeeze=False)
    for ax, loop in zip(axes[:, 0], loops):
        hist = loop["delay_histogram"]
        edges = np.asarray(hist["edges_s"]) * 1e3
        ax.stairs(hist["counts"], edges, fill=True, alpha=0.6)
        ax.axvline(loop["h_s"] * 1e3, color="k", lw=0.8, ls=":", label="h")
        if loop["delay_bound_s"] is not None:
            ax.axvline(loop["delay_bound_s"] * 1e3, color="r", lw=1.0, label="bound")
        ax.set_ylabel(loop["name"], rotation=0, ha="right", fontsize=8)
        ax.legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("sampling-to-actuation delay (ms)")
    fig.suptitle(f"{doc['name']}: emergent delays", fontsize=9)
    fig.tight_layout()
    path = out / "delays.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    written.append(path)
    traces = [loop.get("_trace") for loop in loops]
    if all(t is not None for t in traces):
        fig, axes = plt.subplots(len(loops), 1, figsize=(7, 1.8 * len(loops) + 0.8), squeeze=False, sharex=True)
        for ax, loop, trace in zip(axes[:, 0], loops, traces):
            ax.plot(trace.t, trace.r, "k--", lw=0.7)
            ax.plot(trace.t, trace.y_true, lw=0.9)
            ax.set_ylabel(loop["name"], rotation=0, ha="right", fontsize=8)
            if loop["diverged"]:  # the axis of a lost loop would hide its first seconds: clip, and say so
                amplitude = 5 * max(abs(trace.config.reference.amplitude), 1.0)
                ax.set_ylim(-amplitude, amplitude)
                ax.set_title("DIVERGED (y clipped to the plot)", fontsize=7, loc="right")
            else:
                ax.set_title(f"ISE {loop['ise']:.3g}", fontsize=7, loc="right")
        axes[-1, 0].set_xlabel("t (s)")
        fig.tight_layout()
        path = out / "outputs.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written


def fmt_s(value: float | None) -> str:
    """Milliseconds for a table, or 'none'."""
    return "none" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value * 1e3:.3f}"
