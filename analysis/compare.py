"""``canloop compare FILE.mcap``: the emulation (a recorded run of the real processes) against the simulation.

The recording's ``config`` metadata names the model, the delay sequence, the seed and the experiment's settings;
:func:`canloop.sim.loop.simulate` runs the same experiment in virtual time (the speed factor does not enter it: the
simulation has no wall clock) twice, and the recording is compared with them sample by sample:

- **the schedule** (the simulation at its own instants: t_k = k h, u(k) at t_k + tau_k, or at the bus model's
  arrival when that is later, an overrun) judges the recording's **timing**, the wall clock's part:

  - ``sampling``: the actual sampling instant t_k against k h;
  - ``delay``: the actual sampling-to-actuation delay t_act,k - t_k (emulation: measured from the sensor's actual
    sampling instant; simulation: the injected tau_k, or the bus model's natural delay for an overrun). A sample
    the clock made late is beyond tolerance here, and so is an overrun whose natural delay (the processes' sensor,
    two frames, controller and actuator) is further than the tolerance from the bus model's, or that overran in the
    emulation only by more than the tolerance past its tau_k;
  - ``tau_injected``: must be identical (the same sequence from the same seed): a difference means the recording
    and the simulation do not describe the same experiment;

- **the replay** (:class:`canloop.sim.loop.ClockInstants`: the same simulation at the recording's own sampling and
  actuation instants) judges its **signals**, the loop's part, free of the clock's:

  - ``y``: the measured output at sample k (what the sensor sent);
  - ``u``: the controller's u(k); a sample controlled in one runtime and not the other is beyond tolerance;
  - ``theta``: the identifier's estimate after sample k (largest absolute difference over its components).

Why two: the plant process integrates eq. 1 exactly between the instants the nodes stamped, so a recording's y
is the plant's at its own instants. Against the schedule, a sub-tolerance slip of the clock moves y by
1e-5..1e-4 and, through the adaptive controller's gain early in the run, u beyond its tolerance (a speed-2 run:
an actuation 0.12 ms off at k = 3, then |dy| 1e-4 and |du| 1.65e-3 at k = 6, identifier and design included); and an
overrun's actuation instant is decided by the processes' computation times, which the bus model only stands for.
A tolerance on u derived from that gain would move with theta along the run; the replay removes the clock
instead, so y, u and theta then differ only where the loop's code, the plant or an injected condition differ
(the node processes and the replay agree to the bit where they are the same), while the clock is judged, with
its own tolerances, on the instants themselves. What the slips moved is reported beside (``against_schedule``,
not judged); the overruns whose instant the clock decided, and how far from the schedule, in ``replayed``.
``first_divergence`` is the first sample where a quantity differs by more than its tolerance, and ``largest``
lists the samples where the outputs differ the most.

The ISE is compared over equal coverage: the simulation's (replayed) over the samples the emulation scored (those
whose r and y it recorded: a sample whose Measurement frame was lost has no r, its controller never evaluated it),
with the simulation's over the whole window beside it.

A verdict needs data (:func:`data_coverage`): a recording with no sample, or without every sample of the ISE
window (truncated, stopped early), gets no verdict: ``NO DATA`` or ``INSUFFICIENT DATA``, exit 1. One that holds
the window but not every sample states its coverage beside the verdict.

Exit status, like ``diff`` and ``cmp``: 0 when the recording holds the ISE window and every quantity is within
its tolerance at every compared sample, 1 when any is beyond it or there is not the data for a verdict, 2 for
bad input.
"""

from __future__ import annotations

import argparse
import contextlib
import math
from collections.abc import Iterator
from typing import Any

HELP = "emulation vs simulation, sample by sample: rerun a recording's experiment in virtual time and compare"

#: default tolerances for "differs": y and u in their units, delay in seconds, theta in parameter units
TOLERANCES = {"y": 1e-3, "u": 1e-3, "delay": 1e-3, "sampling": 1e-3, "theta": 1e-3}
QUANTITIES = ("y", "u", "theta", "sampling", "delay", "natural_delay", "tau_injected")
#: the quantities in seconds (printed in ms)
TIMES = ("sampling", "delay", "natural_delay", "tau_injected")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE.mcap", help="a recording made by scripts/up.sh / canloop run")
    parser.add_argument("--loop", metavar="FILE.toml", default=None,
                        help="check that the recording was made with this loop file (default: its own loop)")
    parser.add_argument("--network-loop", metavar="LOOP", default=None,
                        help="of a network recording (canloop network --record), compare this loop")
    parser.add_argument("--json", action="store_true", help="print one JSON document (every sample) on stdout")
    parser.add_argument("--top", type=int, default=10, metavar="N",
                        help="show the N samples where y differs most (default 10)")
    parser.add_argument("--all", action="store_true", help="show every sample")
    for name, tol in TOLERANCES.items():
        parser.add_argument(f"--tol-{name}", type=float, default=tol, metavar="X",
                            help=f"tolerance for {name} (default {tol:g}{' s' if name in TIMES else ''})")


def _num(value: Any) -> float:
    return math.nan if value is None else float(value)


def _finite_or_none(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def scored_ise(samples: list[dict], trace: Any, cfg: Any) -> dict[str, Any]:
    """The ISE over equal coverage: the emulation's over the recorded samples whose r and y it has, and the
    simulation's (``trace``) over the same samples, by the same definition
    (:func:`canloop.analysis.replay.recomputed_ise`). ``{"emulation", "simulation", "samples": [k, ...]}``; the
    ISEs None when no sample was scored. ``canloop run`` prints the same figure beside its partial ISE."""
    from canloop.analysis.replay import recomputed_ise

    n = trace.t.size
    rows = sorted((int(s["k"]), s["t_sample_s"], s["r"], s["y"]) for s in samples
                  if s.get("t_sample_s") is not None and s.get("r") is not None and s.get("y") is not None
                  and 0 <= int(s["k"]) < n)
    ks = [v[0] for v in rows]
    if not rows:
        return {"emulation": None, "simulation": None, "samples": ks}
    return {"emulation": recomputed_ise([v[1] for v in rows], [v[2] for v in rows], [v[3] for v in rows],
                                        cfg.ise_window_s, cfg.h),
            "simulation": recomputed_ise(list(trace.t[ks]), list(trace.r[ks]), list(trace.y[ks]), cfg.ise_window_s,
                                         cfg.h),
            "samples": ks}


def data_coverage(by_k: dict[int, dict], n: int, h: float, window_s: tuple[float, float]) -> dict[str, Any]:
    """What of the experiment the recording holds: ``recorded`` of its ``samples`` (a sample counts when its
    measured y was recorded), and of the ISE window's samples (:func:`canloop.config.experiment.ise_coverage`)
    how many (of those the experiment has: a short run has only the window's first ones, or none). ``enough`` is
    False when there is nothing to compare (no sample) or the window, which the
    experiment's figure of merit is computed over, is not whole: no verdict can then be given on the experiment,
    only on the part of it that was recorded."""
    from canloop.config.experiment import ise_coverage

    measured = [k for k, s in by_k.items() if 0 <= k < n and s.get("y") is not None]
    # the window's samples that the experiment has (a run shorter than the window has only its first ones)
    window = ise_coverage(measured, h, (window_s[0], min(window_s[1], (n - 1) * h)))
    return {"recorded": len(measured), "samples": n, "window": window,
            "enough": bool(measured) and window["complete"]}


def verdict(data: dict[str, Any], summary: dict[str, Any]) -> str:
    """``no_data`` (nothing recorded), ``insufficient_data`` (the ISE window not whole), else ``within`` or
    ``beyond`` tolerance: every quantity within its tolerance at every compared sample, or not."""
    if not data["recorded"]:
        return "no_data"
    if not data["window"]["complete"]:
        return "insufficient_data"
    return "within" if all(summary[name]["samples_over_tolerance"] == 0 for name in QUANTITIES) else "beyond"


def _recorded(recording: Any, n: int, width: int) -> dict[str, Any]:
    """The recording's samples as arrays over k (NaN where a record or a field is missing), and which node's part
    of each sample is there: ``controlled`` (the controller's: it evaluated the sample) and ``actuator`` (the
    actuator's: it recorded the sample's outcome, actuated or not)."""
    import numpy as np

    by_k = {int(s["k"]): s for s in recording.samples}
    emu = {name: np.full(n, np.nan) for name in ("y", "u", "delay", "tau_injected", "t_sample", "t_act")}
    emu["theta"] = np.full((n, width), np.nan)
    emu["overrun"] = np.zeros(n, bool)
    emu["controlled"] = np.zeros(n, bool)
    emu["actuator"] = np.zeros(n, bool)
    for k in range(n):
        s = by_k.get(k)
        if s is None:
            continue
        emu["y"][k] = _num(s.get("y"))
        emu["u"][k] = _num(s.get("u"))
        emu["tau_injected"][k] = _num(s.get("tau_injected_s"))
        emu["t_sample"][k] = _num(s.get("t_sample_s"))
        emu["t_act"][k] = _num(s.get("t_actuation_s"))
        emu["delay"][k] = _num(s.get("actuation_delay_s"))
        emu["overrun"][k] = bool(s.get("overrun"))
        emu["controlled"][k] = s.get("u") is not None
        emu["actuator"][k] = s.get("tau_injected_s") is not None
        theta = s.get("theta")
        if theta is not None and len(theta) == width:
            emu["theta"][k] = [_num(v) for v in theta]
    emu["by_k"] = by_k
    return emu


def _quantity(d: Any, tolerance: float, mismatched: Any = None, over: Any = None) -> dict[str, Any]:
    """One quantity's summary over the samples where both sides have it (``d`` finite), and ``mismatched``: the
    samples one side has and the other not (a sample controlled or actuated in one runtime only), each beyond
    tolerance whatever the tolerance. ``over``: which samples are beyond it (default: those whose |d| is)."""
    import numpy as np

    both = np.isfinite(d)
    a = np.abs(d[both])
    if over is None:
        over = both & (np.abs(np.nan_to_num(d)) > tolerance)
    if mismatched is not None:
        over = over | mismatched
    over_k = np.flatnonzero(over)
    return {
        "compared": int(both.sum()),
        "max_abs": float(a.max()) if a.size else None,
        "k_max": int(np.flatnonzero(both)[np.argmax(a)]) if a.size else None,
        "rms": float(np.sqrt(np.mean(a ** 2))) if a.size else None,
        "tolerance": tolerance,
        "samples_over_tolerance": int(over_k.size),
        "mismatched": [int(k) for k in np.flatnonzero(mismatched)] if mismatched is not None else [],
        "first_divergence_k": int(over_k[0]) if over_k.size else None,
    }


def _natural_quantity(excess: Any, delay: Any, h: float, tolerance: float) -> dict[str, Any]:
    """The loop's own delay over the samples it decided (``excess`` finite: the emulation's natural delay minus the
    bus model's). The bus model's computation times are fixed values standing for typical ones (TrueTime's kernel
    blocks); the processes' vary sample to sample (Python's work on the node's CPU, longer on a loaded machine),
    and each sample's own is replayed. So the natural delay is judged as the model states it: its median against
    the bus model's, within the delay tolerance (a systematic difference, e.g. at speed 2 the processes' work is
    twice as long in experiment time, is beyond it: every sample beyond tolerance is then counted); and each one
    below the period h (u(k) before t_(k+1), the paper's premise tau < h; one later is beyond tolerance alone)."""
    import numpy as np

    own = np.isfinite(excess)
    median = float(np.median(excess[own])) if own.any() else None
    over = own & (np.nan_to_num(delay) >= h)
    if median is not None and abs(median) > tolerance:
        over |= own & (np.abs(np.nan_to_num(excess)) > tolerance)
    return {**_quantity(excess, tolerance, over=over), "median": median,
            "judged": "median against the tolerance; each against the period h"}


def compare_recording(recording: Any, tolerances: dict[str, float] | None = None) -> dict[str, Any]:
    """The comparison document for a :class:`canloop.recording.mcapfile.Recording` (the ``--json`` output).

    Two simulations of the recording's experiment (module docstring): ``scheduled`` (the experiment as configured,
    every instant the simulation's own), against which the recording's timing is judged (``sampling``, ``delay``,
    ``tau_injected``), and ``replayed`` (:class:`canloop.sim.loop.ClockInstants`: the recorded sampling and
    actuation instants), against which its signals are (``y``, ``u``, ``theta``)."""
    from canloop.errors import InputError
    from canloop.config.experiment import ExperimentConfig, config_field
    from canloop.recording.mcapfile import network_loop_hint

    config = recording.metadata.get("config")
    hint = network_loop_hint(recording)
    if hint is not None:
        raise InputError(hint)
    if not isinstance(config, dict) or "model" not in config or config_field(config, "delay") is None:
        raise InputError(f"{recording.path}: the recording has no 'config' metadata with model and delay "
                         "(made by canloop run / scripts/up.sh?), so there is nothing to simulate")
    cfg = ExperimentConfig.from_json(config, f"{recording.path}: metadata config")
    with recorded_delays(cfg, recording) as (cfg, delays_note):
        doc = _compare(recording, cfg, config, {**TOLERANCES, **(tolerances or {})})
    doc["delays_note"] = delays_note
    doc["network_loop"] = recording.metadata.get("network_loop")
    return doc


@contextlib.contextmanager
def recorded_delays(cfg: Any, recording: Any) -> Iterator[tuple[Any, str | None]]:
    """``(cfg, None)``; or, when cfg's delay is a trace file that is not on this machine (a network loop's, written
    to a temporary folder for its run, :func:`canloop.network.run.run_loop`; a recording brought from another
    machine) and the recording holds every sample's injected tau_k, ``(cfg with that trace, a note saying so)``,
    the trace in a temporary file for the context's duration. The values are the recorded floats (JSON keeps
    them exactly), so the simulation is the one the recording was made with. An InputError when some tau_k is not
    recorded."""
    import tempfile
    from pathlib import Path

    from canloop.errors import InputError

    spec = cfg.delay
    path = spec[len("file:"):].partition("#")[0] if spec.startswith("file:") else ""
    if not path or Path(path).is_file():
        yield cfg, None
        return
    taus = {int(s["k"]): s.get("tau_injected_s") for s in recording.samples if s.get("k") is not None}
    missing = [k for k in range(cfg.n_samples) if taus.get(k) is None]
    if missing:
        raise InputError(f"{recording.path}: delay {spec!r}: {path} is not on this machine, and the recording has "
                         f"no tau_k at {len(missing)} of {cfg.n_samples} samples (first k = {missing[0]}) to stand "
                         "for it")
    with tempfile.TemporaryDirectory(prefix="canloop-compare-") as tmp:
        trace = Path(tmp) / "tau_recorded.txt"
        trace.write_text("".join(f"{float(taus[k])!r}\n" for k in range(cfg.n_samples)))
        yield cfg.with_(delay=f"file:{trace}"), (f"delays: the recording's own tau_k ({path} is not on this "
                                                 "machine)")


def _compare(recording: Any, cfg: Any, config: dict[str, Any], tol: dict[str, float]) -> dict[str, Any]:
    """:func:`compare_recording`'s document for the experiment ``cfg`` (read from the metadata ``config``)."""
    import numpy as np

    from canloop.config.experiment import legacy_note
    from canloop.config.setup import LoopSetup, natural_delay_s
    from canloop.sim.loop import ClockInstants, simulate

    trace = simulate(cfg)  # the schedule
    n = trace.t.size
    emu = _recorded(recording, n, trace.theta.shape[1])
    by_k = emu["by_k"]
    replay = simulate(cfg, instants=ClockInstants(emu["t_sample"], emu["t_act"]))

    sim = {"y": replay.y, "u": replay.u, "theta": replay.theta,
           "delay": trace.t_act - trace.t, "tau_injected": trace.tau_injected}
    due = trace.tau_injected  # when u(k) was due after t_k: tau_k, or max(d, tau_k) under the buffer
    hold = LoopSetup(cfg).buffer_s
    if hold is not None:
        due = np.maximum(hold, due)
    overrun_sim = np.isfinite(trace.t_act) & (trace.t_act - trace.t > due + 1e-12)
    overrun_emu = emu["overrun"]

    def theta_diff(theta_sim: Any) -> Any:
        d = np.nanmax(np.abs(emu["theta"] - theta_sim), axis=1, initial=-np.inf)
        d[~np.isfinite(d)] = np.nan
        return d

    diff = {name: emu[name] - sim[name] for name in ("y", "u", "delay", "tau_injected")}
    diff["theta"] = theta_diff(replay.theta)
    diff["sampling"] = emu["t_sample"] - trace.t
    tol["tau_injected"] = 1e-12
    # a sample evaluated by one controller and not the other (a frame lost in one runtime only), or actuated by
    # one actuator and not the other, differs whatever its values
    taken = np.isfinite(emu["y"])  # the sample was taken and its measurement recorded
    mismatched = {
        "u": taken & (emu["controlled"] != np.isfinite(replay.u)),
        "delay": emu["actuator"] & (np.isfinite(emu["t_act"]) != np.isfinite(replay.t_act)),
    }
    # The loop's own delay: a sample that overran in the emulation where the schedule's instant was the loop's own
    # delay too, or within the tolerance of it (tau_k not beyond the bus model's natural delay by more than the
    # tolerance). Its instant is the processes' computation's (sensor, controller, actuator, two frames), not the
    # clock's: replayed, and judged as the loop's own delay (:func:`_natural_quantity`). Every other instant is
    # the clock's, judged against the schedule's sample by sample (``delay``).
    d_model = np.where(overrun_sim, sim["delay"], natural_delay_s(cfg))
    own = overrun_emu & np.isfinite(diff["delay"]) & (due <= d_model + tol["delay"])
    tol["natural_delay"] = tol["delay"]
    summary = {name: _quantity(diff[name], tol[name], mismatched.get(name))
               for name in QUANTITIES if name not in ("delay", "natural_delay")}
    summary["delay"] = _quantity(np.where(own, np.nan, diff["delay"]), tol["delay"], mismatched["delay"])
    summary["natural_delay"] = _natural_quantity(np.where(own, emu["delay"] - d_model, np.nan), emu["delay"], cfg.h,
                                                 tol["delay"])
    summary = {name: summary[name] for name in QUANTITIES}

    # what the clock's slips moved: the signals against the schedule's simulation (reported, not judged)
    scheduled = {"y": emu["y"] - trace.y, "u": emu["u"] - trace.u, "theta": theta_diff(trace.theta)}
    against_schedule = {name: _quantity(d, tol[name]) for name, d in scheduled.items()}

    samples = []
    for k in range(n):
        samples.append({
            "k": k,
            "t_s": float(trace.t[k]),
            "t_sample_emulation_s": _finite_or_none(emu["t_sample"][k]),
            "dt_sample_s": _finite_or_none(diff["sampling"][k]),
            "y_emulation": _finite_or_none(emu["y"][k]), "y_simulation": _finite_or_none(sim["y"][k]),
            "dy": _finite_or_none(diff["y"][k]),
            "y_scheduled": _finite_or_none(trace.y[k]),
            "u_emulation": _finite_or_none(emu["u"][k]), "u_simulation": _finite_or_none(sim["u"][k]),
            "du": _finite_or_none(diff["u"][k]),
            "delay_emulation_s": _finite_or_none(emu["delay"][k]),
            "delay_simulation_s": _finite_or_none(sim["delay"][k]),
            "ddelay_s": _finite_or_none(diff["delay"][k]),
            "t_actuation_simulation_s": _finite_or_none(replay.t_act[k]),
            "tau_injected_s": _finite_or_none(sim["tau_injected"][k]),
            "overrun_emulation": bool(overrun_emu[k]), "overrun_simulation": bool(overrun_sim[k]),
            "dtheta_max": _finite_or_none(diff["theta"][k]),
            "theta_emulation": ([_finite_or_none(v) for v in emu["theta"][k]] if np.isfinite(emu["theta"][k]).any()
                                else None),
            "theta_simulation": [float(v) for v in sim["theta"][k]],
        })

    from canloop.analysis.replay import recomputed_ise
    from canloop.config.experiment import ise_coverage

    # the emulation's ISE over the samples whose r and y it recorded; the simulation's over the same samples
    # (equal coverage: a sample the emulation cannot score, its Measurement lost so its controller never
    # evaluated r, or a record missing, is left out on both sides) and, beside it, over the whole window
    scored = scored_ise(recording.samples, replay, cfg)
    ise_emu, ise_sim_same, scored_k = scored["emulation"], scored["simulation"], scored["samples"]
    # the simulation's ISE by the same definition and from the same signal (the measured y the frames carried)
    ise_sim = recomputed_ise(list(replay.t), list(replay.r), list(replay.y), cfg.ise_window_s, cfg.h)
    ise_emu_coverage = ise_coverage(scored_k, cfg.h, cfg.ise_window_s)
    data = data_coverage(by_k, n, cfg.h, cfg.ise_window_s)
    natural = diff["delay"][~overrun_emu & ~overrun_sim & np.isfinite(diff["delay"])]
    emu_only = int(np.sum(overrun_emu & ~overrun_sim))
    sim_only = int(np.sum(overrun_sim & ~overrun_emu))
    over_emu_delay = emu["delay"][overrun_emu & np.isfinite(emu["delay"])]
    over_sim_delay = sim["delay"][overrun_sim & np.isfinite(sim["delay"])]
    # the samples whose actuation instant the clock decided (the frame came after its instant: applied on arrival),
    # and how far their delay was from the schedule's (the bus model's natural delay, or tau_k where it overran
    # in the emulation only)
    decided = overrun_emu & np.isfinite(diff["delay"])
    natural_off = (emu["delay"] - d_model)[own]
    missing = [k for k in range(n) if k not in by_k]
    not_actuated = [k for k in range(n) if k in by_k and not math.isfinite(emu["t_act"][k])]
    return {
        "file": str(recording.path),
        "config": config,
        "config_note": legacy_note(config),
        "speed": recording.metadata.get("speed", config.get("speed")),
        "within_tolerance": data["enough"] and all(summary[name]["samples_over_tolerance"] == 0
                                                   for name in QUANTITIES),
        "verdict": verdict(data, summary),
        "coverage": data,
        "samples": n,
        "samples_recorded": n - len(missing),
        "samples_missing": missing,
        "samples_not_actuated": not_actuated,
        "ise": {
            "emulation": ise_emu,
            "emulation_complete": ise_emu_coverage["complete"],
            "emulation_coverage": ise_emu_coverage,
            "window_s": list(cfg.ise_window_s),
            "simulation": ise_sim_same,
            "difference": None if ise_emu is None else ise_emu - ise_sim_same,
            "simulation_whole_window": ise_sim,
            "simulation_own": float(trace.ise),
            "definition": "sampled, from the measured y on both sides (h * sum (r - y)^2 over the window, as "
                          "canloop replay), over the samples the emulation scored (its r and y recorded) on both "
                          "sides, the simulation's at the recorded instants; simulation_whole_window: the "
                          "simulation's over every sample of the window; simulation_own: the scheduled "
                          "simulation's ISE by its configured definition",
        },
        "summary": summary,
        "against_schedule": against_schedule,
        "replayed": {
            "sampling_instants": int(np.isfinite(emu["t_sample"]).sum()),
            "actuation_instants": int(np.isfinite(emu["t_act"]).sum()),
            "clock_decided": [int(k) for k in np.flatnonzero(decided)],
            "loop_own_delay": [int(k) for k in np.flatnonzero(own)],
            # each one further from the bus model's than the tolerance (reported; judged by the median and by h)
            "loop_own_delay_beyond_tolerance": [int(k) for k in np.flatnonzero(
                own & (np.abs(np.nan_to_num(emu["delay"] - d_model)) > tol["delay"]))],
            "natural_delay_model_ms": natural_delay_s(cfg) * 1e3,
            "natural_delay_over_model_ms": {
                "median": float(np.median(natural_off) * 1e3) if natural_off.size else None,
                "max_abs": float(np.max(np.abs(natural_off)) * 1e3) if natural_off.size else None,
            },
        },
        "timing": {
            "actuation_error_when_on_time_ms": {
                "median": float(np.median(np.abs(natural)) * 1e3) if natural.size else None,
                "max": float(np.max(np.abs(natural)) * 1e3) if natural.size else None,
            },
            "overruns_emulation": int(overrun_emu.sum()),
            "overruns_simulation": int(overrun_sim.sum()),
            "overruns_emulation_only": emu_only,
            "overruns_simulation_only": sim_only,
            "natural_delay_emulation_ms": float(np.median(over_emu_delay) * 1e3) if over_emu_delay.size else None,
            "natural_delay_simulation_ms": float(np.median(over_sim_delay) * 1e3) if over_sim_delay.size else None,
        },
        "per_sample": samples,
    }


def _fmt(value: Any, spec: str = ".5f") -> str:
    return "-" if value is None else format(value, spec)


def verdict_line(doc: dict[str, Any]) -> str:
    """The verdict with its exit status and, when the recording does not hold every sample, its coverage."""
    data = doc["coverage"]
    window = data["window"]
    over = f"{data['recorded']} of {data['samples']} samples"
    if doc["verdict"] == "no_data":
        return f"NO DATA: {over} recorded, nothing to compare (exit 1)"
    if doc["verdict"] == "insufficient_data":
        lo, hi = doc["ise"]["window_s"]
        return (f"INSUFFICIENT DATA: {window['samples']} of the ISE window's {window['samples_expected']} samples "
                f"recorded ({lo:g}-{hi:g} s needs every one), {over} in all: no verdict on the experiment "
                f"(exit 1)")
    words = "within" if doc["verdict"] == "within" else "BEYOND"
    partial = "" if data["recorded"] == data["samples"] else f" over the {over} recorded (PARTIAL)"
    return f"{words} tolerance{partial} (exit {0 if doc['within_tolerance'] else 1})"


def _ise_coverage_words(doc: dict[str, Any]) -> str:
    """Over which samples the two ISE figures are: the same ones on both sides, and the whole window's when
    the emulation scored fewer."""
    from canloop.config.experiment import ise_partial_note

    ise = doc["ise"]
    cov = ise["emulation_coverage"]
    if ise["emulation"] is None:
        return ise_partial_note(cov, tuple(ise["window_s"]))
    if cov["complete"]:
        return f", over all {cov['samples_expected']} samples of the window on both sides"
    return (f", both over the same {cov['samples']} of the window's {cov['samples_expected']} samples (the "
            f"emulation scored no others: no r and y recorded for them); the simulation over all "
            f"{cov['samples_expected']}: {_fmt(ise['simulation_whole_window'], '.4f')}")


def _loop_name(cfg: dict[str, Any]) -> str:
    """model 1 / model 2, or the compensator's name (a recording made before compensators: model N)."""
    from canloop.config.compensators import label
    from canloop.config.experiment import config_field

    return label(config_field(cfg, "compensator", "none"), cfg["model"])


def human(doc: dict[str, Any], top: int = 10, show_all: bool = False) -> str:
    from canloop.config.experiment import config_field

    cfg = doc["config"]
    lines = [
        f"recording   {doc['file']}"
        + (f" (loop {doc['network_loop']} of the network)" if doc.get("network_loop") else "")
        + f": {_loop_name(cfg)}, {config_field(cfg, 'delay')}, seed {cfg['seed']}, speed "
        f"{_fmt(doc['speed'], 'g')}; {doc['samples_recorded']} of {doc['samples']} samples recorded"
        + (f", {len(doc['samples_not_actuated'])} never actuated" if doc["samples_not_actuated"] else ""),
        *([f"config      {doc['config_note']}"] if doc.get("config_note") else []),
        *([f"delays      {doc['delays_note'].removeprefix('delays: ')}"] if doc.get("delays_note") else []),
        f"verdict     {verdict_line(doc)}",
        f"ISE         emulation {_fmt(doc['ise']['emulation'], '.4f')}, simulation "
        f"{_fmt(doc['ise']['simulation'], '.4f')} (difference {_fmt(doc['ise']['difference'], '+.4f')})"
        + _ise_coverage_words(doc),
    ]
    t = doc["timing"]
    lines.append(
        f"timing      overruns: emulation {t['overruns_emulation']}, simulation {t['overruns_simulation']} "
        f"(emulation only {t['overruns_emulation_only']}, simulation only {t['overruns_simulation_only']}); "
        f"natural delay (median over overruns): emulation {_fmt(t['natural_delay_emulation_ms'], '.2f')} ms, "
        f"simulation {_fmt(t['natural_delay_simulation_ms'], '.2f')} ms; actuation |error| on time: median "
        f"{_fmt(t['actuation_error_when_on_time_ms']['median'], '.3f')} ms, max "
        f"{_fmt(t['actuation_error_when_on_time_ms']['max'], '.3f')} ms (experiment time)")
    rp, sched = doc["replayed"], doc["against_schedule"]
    off = rp["natural_delay_over_model_ms"]
    own = rp["loop_own_delay"]
    listed = ", ".join(str(k) for k in own[:8]) + (" ..." if len(own) > 8 else "")
    lines.append(
        f"replayed    the simulation at the recorded instants ({rp['sampling_instants']} sampling, "
        f"{rp['actuation_instants']} actuation): y, u, theta are judged against it; of the "
        f"{len(rp['clock_decided'])} overruns, {len(own)} at the loop's own delay" + (f" (k = {listed})" if own else "")
        + f": over the bus model's natural delay ({rp['natural_delay_model_ms']:.2f} ms) by median "
          f"{_fmt(off['median'], '+.3f')}, max |{_fmt(off['max_abs'], '.3f')}| ms, "
          f"{len(rp['loop_own_delay_beyond_tolerance'])} by more than the tolerance (natural_delay: its median is "
          f"judged against the tolerance, each one against h)")
    lines.append(
        f"schedule    against the simulation at its own instants (what the clock's slips moved; not judged): max "
        f"|dy| {_fmt(sched['y']['max_abs'], '.2e')}, |du| {_fmt(sched['u']['max_abs'], '.2e')}, |dtheta| "
        f"{_fmt(sched['theta']['max_abs'], '.2e')}; beyond tolerance from k = "
        f"{_fmt(min((sched[q]['first_divergence_k'] for q in sched if sched[q]['first_divergence_k'] is not None), default=None), 'd')}")
    lines.append("")
    lines.append(f"{'quantity':<16}{'compared':>9}{'max |diff|':>13}{'at k':>6}{'rms':>12}{'tolerance':>11}"
                 f"{'over':>6}{'first k':>9}")
    for name in QUANTITIES:
        s = doc["summary"][name]
        # the delays in ms, as every command prints them (the JSON keeps seconds)
        scale, label = (1e3, f"{name} ms") if name in TIMES else (1.0, name)
        ms = {key: None if s[key] is None else s[key] * scale for key in ("max_abs", "rms", "tolerance")}
        lines.append(f"{label:<16}{s['compared']:>9}{_fmt(ms['max_abs'], '.3e'):>13}{_fmt(s['k_max'], 'd'):>6}"
                     f"{_fmt(ms['rms'], '.3e'):>12}{ms['tolerance']:>11.0e}{s['samples_over_tolerance']:>6}"
                     f"{_fmt(s['first_divergence_k'], 'd'):>9}")
    rows = doc["per_sample"]
    if not show_all:
        rows = sorted((r for r in rows if r["dy"] is not None), key=lambda r: -abs(r["dy"]))[:top]
        rows.sort(key=lambda r: r["k"])
        lines.append("")
        lines.append(f"the {len(rows)} samples where y differs most:")
    else:
        lines.append("")
    lines.append(f"{'k':>4}{'t (s)':>8}{'y emu':>10}{'y sim':>10}{'dy':>11}{'u emu':>10}{'u sim':>10}{'du':>11}"
                 f"{'delay emu ms':>13}{'delay sim ms':>13}{'ddelay ms':>11}{'dtheta':>10}  overrun")
    for r in rows:
        flags = ("E" if r["overrun_emulation"] else "-") + ("S" if r["overrun_simulation"] else "-")
        ms = {key: None if r[key] is None else r[key] * 1e3 for key in ("delay_emulation_s", "delay_simulation_s",
                                                                          "ddelay_s")}
        lines.append(
            f"{r['k']:>4}{r['t_s']:>8.2f}{_fmt(r['y_emulation'], '.5f'):>10}{_fmt(r['y_simulation'], '.5f'):>10}"
            f"{_fmt(r['dy'], '+.2e'):>11}{_fmt(r['u_emulation'], '.5f'):>10}{_fmt(r['u_simulation'], '.5f'):>10}"
            f"{_fmt(r['du'], '+.2e'):>11}{_fmt(ms['delay_emulation_s'], '.2f'):>13}"
            f"{_fmt(ms['delay_simulation_s'], '.2f'):>13}{_fmt(ms['ddelay_s'], '+.3f'):>11}"
            f"{_fmt(r['dtheta_max'], '.1e'):>10}"
            f"  {flags}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    import json
    import sys

    from canloop.errors import InputError
    from canloop.config.loop import check_recording
    from canloop.recording.mcapfile import read_recording

    if args.top < 1:
        raise InputError(f"--top {args.top}: must be >= 1")
    tolerances = {}
    for name in TOLERANCES:
        value = getattr(args, f"tol_{name}")
        if not (math.isfinite(value) and value >= 0):
            raise InputError(f"--tol-{name} {value}: must be a finite number >= 0")
        tolerances[name] = value
    recording = read_recording(args.file, loop=args.network_loop)
    check_recording(recording.metadata, args.loop, args.file)  # the recording's own loop is what it simulates
    doc = compare_recording(recording, tolerances)
    if args.json:
        json.dump(doc, sys.stdout, indent=2, allow_nan=True, default=float)
        sys.stdout.write("\n")
    else:
        print(human(doc, args.top, args.all))
    return 0 if doc["within_tolerance"] else 1
