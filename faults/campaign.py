"""The fault campaign (issue 5): inject each fault, check that the loop noticed it and survived, measure the cost.

Every scenario is one run of the loop with one fault, scored against the same run without it (same model, delay
sequence and seed: ``ise_nominal``). The virtual-time scenarios (:data:`SCENARIOS`, milliseconds each) use the
fault hooks of :func:`canloop.sim.loop.simulate` (:class:`canloop.sim.experiment.BusFaults`, a babbling
:class:`canloop.busconf.canbus.PeriodicSource`, the actuator's :class:`canloop.nodes.actuator.WatchdogSettings`); the
process scenarios (:func:`process_scenarios`, seconds each: node SIGKILL, ``--restart``, an intruder process)
need the real-process runtime.

Columns
-------
``injected``
    how many faults were put in, in the scenario's ``unit``: ``frames`` (lost, duplicated, held back, corrupted,
    intruder frames), ``outages`` (a stretch of ``periods`` or more sampling periods without a valid control
    frame: a silent controller, a burst of losses, a babbling node), ``samples`` (stress runs: samples run
    through the guard in question);
``detected``
    how many of them the loop's own supervision noticed, counted by the nodes themselves, never by the injector:
    receivers' rejections by the E2E/freshness checks (:class:`canloop.busconf.codec.Receiver`), the sequence
    gaps the controller and actuator count (``missing``), the actuator's watchdog trips, the controller's
    ``saturated`` guard. For frame loss, a lost measurement k is noticed by the controller (a gap before k + 1)
    and a lost control frame by the actuator, so detected = controller.missing + (actuator.missing -
    controller.missing): the actuator's gaps include the samples for which no control frame was ever sent;
``survived`` (all of these hold)
    1. the loop kept sampling: every sampling instant of the run produced a measurement, and the plant was
       actuated again after the fault (at least one of the last five samples applied);
    2. ISE finite and at most ``ISE_BOUND_FACTOR`` (2) times the fault-free run's (plus 1e-9 for runs whose
       nominal ISE is 0): a fault may cost performance, not the loop;
    3. nothing unsafe applied: no frame accepted that was not a valid loop frame (no corrupted, duplicated or
       intruder frame), values written to the plant in strictly increasing sample order (never u(k) after
       u(k+1)), |u| within the configured limit, the plant output within ``Y_BOUND_FACTOR`` (5) times the
       reference amplitude;
    4. every outage detected (for ``outages`` scenarios: at least one watchdog trip per outage, each within
       (periods + margin) periods of the last valid frame, and a recovery afterwards);
``ise``, ``ise_nominal``
    the run's ISE and the fault-free run's (the experiment's definition, :mod:`canloop.sim.experiment`);
``records_lost``
    samples of the run missing from its recording: the run is written to MCAP and read back
    (:func:`canloop.recording.mcapfile.record_trace`, :func:`canloop.recording.mcapfile.read_recording`); a sample whose
    recorded y, u or actuation instant differs from the run's counts as lost too.

Limits, stated: AUTOSAR E2E protection is a safety mechanism, not a security one. The data IDs are in the DBC,
so an intruder holding the DBC can compute valid CRCs; what then stops a forged frame is only the freshness
guard (stale or duplicate k), and a frame forged with the next k and the next counter would be applied. The
intruder scenarios therefore model what the issue names (random payloads, well-formed payloads without valid
protection, replays of recorded frames). Random bytes pass the CRC-8 with probability 1/256 and then the
freshness window (15 of 65536 indices ahead) with probability about 2.3e-4: about 9e-7 per frame.
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np

from canloop.busconf.canbus import PeriodicSource
from canloop.sim.experiment import BusFaults, ExperimentConfig
from canloop.nodes.actuator import WatchdogSettings

ISE_BOUND_FACTOR = 2.0
Y_BOUND_FACTOR = 5.0
BABBLER_ID = 0x001  # the DBC's Interference message: above every loop frame in arbitration
FAULT_WINDOW_S = (16.0, 18.0)  # a 2 s outage just after the first reference edge, inside the ISE window
WATCHDOG = WatchdogSettings(periods=3, action="hold")
# Long enough that unbounded forgetting would have grown P by 0.99^-1212 = 2e5 (the bounded-trace guard's job).
NO_EXCITATION_S = 400.0

# Receiver verdicts that mean "a frame that should not be applied was refused".
_VALID_ORIGINS = ("loop", "reordered")  # a held-back frame that nothing overtook is still the newest valid one


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    unit: str  # "frames", "outages" or "samples"
    configure: Callable[[ExperimentConfig], ExperimentConfig]
    outages: int = 0  # outages the scenario puts in (for unit "outages")
    # the fault-free run is the base configuration itself (the scenario's change *is* the fault, e.g. a u
    # limit); otherwise it is the scenario's configuration without its bus faults and added interference
    nominal_is_base: bool = False


def _faults(**kw: Any) -> Callable[[ExperimentConfig], ExperimentConfig]:
    def configure(cfg: ExperimentConfig) -> ExperimentConfig:
        return replace(cfg, bus_faults=BusFaults(seed=cfg.seed, **kw))

    return configure


def _babbler(cfg: ExperimentConfig) -> ExperimentConfig:
    start, stop = FAULT_WINDOW_S
    src = PeriodicSource(BABBLER_ID, 0.0, offset_s=start, stop_s=stop, name="babbler")
    return replace(cfg, interference=cfg.interference + (src,))


def _safe_silence(cfg: ExperimentConfig) -> ExperimentConfig:
    cfg = _faults(loss=1.0, messages=("Control",), window_s=FAULT_WINDOW_S)(cfg)
    return replace(cfg, watchdog=WatchdogSettings(periods=WATCHDOG.periods, action="safe", safe_value=0.0))


def _no_excitation(cfg: ExperimentConfig) -> ExperimentConfig:
    from canloop.sim.experiment import Reference

    return replace(cfg, duration_s=NO_EXCITATION_S, reference=Reference("step", amplitude=0.0))


def _saturation(cfg: ExperimentConfig) -> ExperimentConfig:
    return replace(cfg, u_limit=1.5)


#: The virtual-time scenarios, in table order.
SCENARIOS: tuple[Scenario, ...] = (
    Scenario("loss-10pct", "each loop frame lost with probability 0.1", "frames", _faults(loss=0.1)),
    Scenario("duplicates-20pct", "each loop frame received twice with probability 0.2", "frames",
             _faults(duplicate=0.2)),
    Scenario("reorder-10pct", "each loop frame held back 1.5 h with probability 0.1 (arrives after newer ones)",
             "frames", _faults(reorder=0.1)),
    Scenario("corrupt-10pct", "one byte of each loop frame corrupted with probability 0.1", "frames",
             _faults(corrupt=0.1)),
    Scenario("burst-loss-2s", "every loop frame lost for 2 s (16-18 s)", "outages",
             _faults(loss=1.0, window_s=FAULT_WINDOW_S), outages=1),
    Scenario("controller-silent-2s", "no control frame for 2 s (16-18 s); watchdog holds the last u", "outages",
             _faults(loss=1.0, messages=("Control",), window_s=FAULT_WINDOW_S), outages=1),
    Scenario("controller-silent-safe", "as controller-silent-2s, watchdog writes the safe value u = 0", "outages",
             _safe_silence, outages=1),
    Scenario("controller-restart", "the controller node dies at 16 s, a new one starts at 17 s and resumes from "
             "the last estimate", "outages", lambda cfg: replace(cfg, controller_restarts=((16.0, 17.0),),
                                                                 restart_from="estimate"), outages=1),
    Scenario("controller-reinit", "as controller-restart, the new node re-initialises (initial estimate)",
             "outages", lambda cfg: replace(cfg, controller_restarts=((16.0, 17.0),), restart_from="initial"),
             outages=1),
    Scenario("babbling-node-2s", "a node floods id 0x001 for 2 s (16-18 s): arbitration starves the loop",
             "outages", _babbler, outages=1),
    Scenario("intruder-random", "an intruder sends 8 random bytes with Control's id every 50 ms", "frames",
             _faults(intruder="random", intruder_period_s=0.05)),
    Scenario("intruder-forged", "well-formed Control frames (next k, next counter, u = 10) without valid E2E CRC",
             "frames", _faults(intruder="forged", intruder_period_s=0.05)),
    Scenario("intruder-replay", "replays of valid Control frames recorded 5 frames earlier, every 50 ms", "frames",
             _faults(intruder="replay", intruder_period_s=0.05)),
    Scenario("saturation", "|u| limited to 1.5 (anti-windup in the controller)", "samples", _saturation,
             nominal_is_base=True),
    Scenario("no-excitation-400s", "400 s with r = 0: no excitation for the identifier (its own nominal)",
             "samples", _no_excitation),
)


@dataclass
class ScenarioResult:
    name: str
    description: str
    unit: str
    injected: int
    detected: int | None
    survived: bool
    ise: float
    ise_nominal: float
    records_lost: int
    checks: dict[str, bool] = field(default_factory=dict)
    details: dict[str, Any] = field(default_factory=dict)
    runtime: str = "virtual-time"

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "description": self.description,
            "runtime": self.runtime,
            "unit": self.unit,
            "injected": self.injected,
            "detected": self.detected,
            "survived": self.survived,
            "ise": _finite_or_none(self.ise),
            "ise_nominal": _finite_or_none(self.ise_nominal),
            "records_lost": self.records_lost,
            "checks": dict(self.checks),
            "details": self.details,
        }


def _finite_or_none(value: float) -> float | None:
    return float(value) if value is not None and math.isfinite(value) else None


def _sum(events: dict[str, int], prefix: str) -> int:
    return sum(v for k, v in events.items() if k.startswith(prefix))


def count_injected_detected(scenario: Scenario, trace: Any) -> tuple[int, int | None, dict[str, Any]]:
    """(injected, detected, details) of one run, by the rules in the module docstring."""
    ev = trace.events
    details: dict[str, Any] = {}
    name = scenario.name
    if name.startswith("loss"):
        injected = _sum(ev, "bus.injected.loss.")
        ctrl_missing = ev.get("controller.missing", 0)
        detected = ctrl_missing + max(0, ev.get("actuator.missing", 0) - ctrl_missing)
        details["lost_measurement"] = ev.get("bus.injected.loss.Measurement", 0)
        details["lost_control"] = ev.get("bus.injected.loss.Control", 0)
        # a loss after the last frame a receiver got leaves no gap to see (the watchdog would, had the run gone on)
        details["lost_after_last_frame"] = _lost_after_last(trace)
    elif name.startswith("duplicates"):
        injected = _sum(ev, "bus.injected.duplicate.")
        detected = _sum(ev, "bus.rejected.duplicate/")
    elif name.startswith("reorder"):
        injected = _sum(ev, "bus.injected.reorder.")
        detected = _sum(ev, "bus.rejected.reordered/")
        details["held_back_but_not_overtaken"] = ev.get("bus.accepted.reordered", 0)
        detected += details["held_back_but_not_overtaken"]  # applied in order: nothing newer had come
    elif name.startswith("corrupt"):
        injected = _sum(ev, "bus.injected.corrupt.")
        detected = _sum(ev, "bus.rejected.corrupted/")
    elif name.startswith("intruder"):
        injected = _sum(ev, "bus.injected.intruder.")
        detected = _sum(ev, "bus.rejected.intruder.")
        details["rejected_by_reason"] = {k.split("/", 1)[1]: v for k, v in ev.items()
                                         if k.startswith("bus.rejected.intruder.")}
    elif scenario.unit == "outages":
        injected = scenario.outages
        detected = ev.get("actuator.watchdog_trip", 0)
        details["frames_lost"] = _sum(ev, "bus.injected.loss.")
        details["babbler_frames"] = ev.get("bus.interference.babbler", 0)
        details["late_frames"] = ev.get("actuator.late", 0)
        details["watchdog"] = [{"t_s": round(t, 6), "event": what} for t, what in trace.watchdog_log]
    elif name == "saturation":
        injected = int(np.sum(np.abs(trace.u[np.isfinite(trace.u)]) >= trace.config.u_limit))
        detected = ev.get("controller.saturated", 0)
    else:  # stress run without a fault to detect
        injected = int(trace.t.size)
        detected = None
        details["theta_final"] = [float(v) for v in trace.theta[-1]]
    details["events"] = dict(sorted(ev.items()))
    return int(injected), (None if detected is None else int(detected)), details


def _lost_after_last(trace: Any) -> int:
    """Frames sent but never received after the last frame each receiver got (no later frame reveals them)."""
    count = 0
    for sent, received in ((np.isfinite(trace.y), np.isfinite(trace.t_meas_rx)),
                           (np.isfinite(trace.u), np.isfinite(trace.t_ctrl_rx))):
        last = np.flatnonzero(received)
        tail = slice(int(last[-1]) + 1 if last.size else 0, None)
        count += int(np.sum(sent[tail] & ~received[tail]))
    return count


def records_lost(trace: Any, directory: str | os.PathLike[str] | None = None) -> int:
    """Samples of the run missing (or different) in its recording: write it to MCAP, read it back, compare."""
    from canloop.recording.mcapfile import read_recording, record_trace

    with tempfile.TemporaryDirectory(dir=directory) as tmp:
        path = Path(tmp) / "run.mcap"
        record_trace(trace, path)
        recording = read_recording(path)
    by_k = {int(s["k"]): s for s in recording.samples}
    lost = 0
    for k in range(trace.t.size):
        sample = by_k.get(k)
        if sample is None:
            lost += 1
            continue
        for key, array in (("y", trace.y), ("u", trace.u), ("t_actuation_s", trace.t_act)):
            value = float(array[k])
            got = sample.get(key)
            if (got is None) != (not math.isfinite(value)) or (got is not None and got != value):
                lost += 1
                break
    return lost


def survival_checks(scenario: Scenario, trace: Any, ise_nominal: float) -> dict[str, bool]:
    """The four conditions of ``survived`` (module docstring), each by name."""
    cfg = trace.config
    ev = trace.events
    n = trace.t.size
    checks: dict[str, bool] = {}
    actuated = np.isfinite(trace.t_act)
    checks["kept_sampling"] = bool(np.all(np.isfinite(trace.y_true)) and np.all(np.isfinite(trace.y))
                                   and actuated[-min(5, n):].any())
    checks["ise_bounded"] = bool(math.isfinite(trace.ise) and trace.ise <= ISE_BOUND_FACTOR * ise_nominal + 1e-9)
    bad_accepted = sum(v for k, v in ev.items()
                       if k.startswith("bus.accepted.") and k.split("bus.accepted.", 1)[1] not in _VALID_ORIGINS)
    order_ok = bool(np.all(np.diff(np.asarray(trace.applied_k)) > 0)) if len(trace.applied_k) > 1 else True
    u_ok = True
    if cfg.u_limit is not None:
        u_ok = bool(np.nanmax(np.abs(trace.u)) <= cfg.u_limit) if np.isfinite(trace.u).any() else True
    amplitude = max(abs(cfg.reference.amplitude), 1.0)
    y_ok = bool(np.nanmax(np.abs(trace.y_true)) <= Y_BOUND_FACTOR * amplitude)
    # "nothing unsafe applied", by part
    checks["no_bad_frame_accepted"] = bad_accepted == 0
    checks["applied_in_sample_order"] = order_ok
    checks["u_within_limit"] = u_ok
    checks["y_bounded"] = y_ok
    if scenario.unit == "outages":
        trips = [t for t, what in trace.watchdog_log if what == "trip"]
        recovers = [t for t, what in trace.watchdog_log if what == "recover"]
        limit = (cfg.watchdog.periods + cfg.watchdog.margin + 1) * cfg.h  # + 1: the first frame missed
        in_time = bool(trips) and trips[0] - FAULT_WINDOW_S[0] <= limit + 1e-9
        checks["outage_detected"] = len(trips) >= scenario.outages and in_time and len(recovers) >= len(trips)
    return checks


def run_scenario(scenario: Scenario, base: ExperimentConfig, nominal: dict[tuple, float] | None = None,
                 check_records: bool = True) -> ScenarioResult:
    """One scenario against its fault-free run (cached in ``nominal`` by configuration)."""
    from canloop.sim.loop import simulate

    base = replace(base, watchdog=base.watchdog or WATCHDOG)
    cfg = scenario.configure(base)
    clean = base if scenario.nominal_is_base else replace(cfg, bus_faults=BusFaults(), interference=base.interference,
                                                          controller_restarts=())
    key = (repr(clean),)
    cache = nominal if nominal is not None else {}
    if key not in cache:
        cache[key] = simulate(clean).ise
    ise_nominal = cache[key]
    trace = simulate(cfg)
    injected, detected, details = count_injected_detected(scenario, trace)
    checks = survival_checks(scenario, trace, ise_nominal)
    lost = records_lost(trace) if check_records else 0
    return ScenarioResult(
        name=scenario.name,
        description=scenario.description,
        unit=scenario.unit,
        injected=injected,
        detected=detected,
        survived=all(checks.values()),
        ise=float(trace.ise),
        ise_nominal=float(ise_nominal),
        records_lost=lost,
        checks=checks,
        details=details,
    )


def run_campaign(base: ExperimentConfig | None = None, names: list[str] | None = None,
                 processes: bool = False, process_options: dict[str, Any] | None = None) -> dict[str, Any]:
    """The whole campaign: ``{"scenarios": [...], "base": {...}, "bounds": {...}}`` (the ``--json`` document)."""
    base = base or ExperimentConfig()
    selected = [s for s in SCENARIOS if names is None or s.name in names]
    nominal: dict[tuple, float] = {}
    results = [run_scenario(s, base, nominal).to_json() for s in selected]
    if processes:
        results += run_process_scenarios(base, names=names, **(process_options or {}))
    return {
        "base": {"model": base.model, "delay": base.delay, "seed": base.seed, "duration_s": base.duration_s},
        "bounds": {"ise_factor": ISE_BOUND_FACTOR, "y_factor": Y_BOUND_FACTOR,
                   "watchdog_periods": WATCHDOG.periods, "watchdog_margin": WATCHDOG.margin,
                   "watchdog_action": WATCHDOG.action},
        "scenarios": results,
        "all_survived": all(r["survived"] for r in results),
    }


# --- real-process scenarios (--processes) -------------------------------------------------------------------
#
# The loop as five OS processes (canloop.realtime.launcher.Launcher, what `canloop run` and scripts/up.sh start) on
# udp_multicast (hop limit 0) on a port of its own, at ``speed`` times real time. The fault-free reference is the
# virtual-time simulation of the same model, delay and seed (the emulation's own ISE sits close to it: see
# `canloop compare`). ``survived`` for these:
#
# - process-kill-stop: the launcher names the killed node and how ("killed by signal 9 (SIGKILL)") within one
#   sampling period of wall time, stops the rest cleanly (no process of the run left), and the recording is
#   readable up to the fault (records_lost: sample indices missing below the last recorded one). The loop is
#   stopped on purpose, so ``ise`` is null;
# - process-kill-restart: the launcher restarts the node and the run completes; the actuator's watchdog covers
#   the outage (survived: kept sampling, ISE bounded, nothing unsafe applied, as for the virtual-time ones);
# - process-intruder: an intruder process (python -m canloop.faults.intruder) sends forged and then replayed Control
#   frames at the running loop: every one is rejected by the actuator (by reason) and the run completes;
# - process-flood: an intruder floods the bus (babbling node at the maximum rate) for a moment: the loop loses
#   frames, notices (gaps, watchdog), and completes.

PROCESS_SPEED = 10.0


@dataclass(frozen=True)
class ProcessScenario:
    name: str
    description: str
    unit: str


PROCESS_SCENARIOS: tuple[ProcessScenario, ...] = (
    ProcessScenario("process-kill-stop", "SIGKILL the controller process at 40 % of the run; the launcher stops "
                    "the rest", "outages"),
    ProcessScenario("process-kill-restart", "SIGKILL the controller process at 70 % of the run; the launcher "
                    "restarts it (what up.sh --restart is to do)", "outages"),
    ProcessScenario("process-intruder", "an intruder process sends forged, then replayed Control frames at the "
                    "running loop", "frames"),
    ProcessScenario("process-flood", "an intruder process floods the bus with id 0x001 at the CAN bus's maximum frame rate for "
                    "0.3 s of wall time", "outages"),
)


def _free_port() -> int:
    import socket

    with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as sock:
        sock.bind(("::1", 0))
        return sock.getsockname()[1]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # a zombie is dead for our purpose
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def _wait_start(run_dir: Path, timeout_s: float = 120.0) -> dict[str, Any] | None:
    import json
    import time

    path = run_dir / "start.json"
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists():
            try:
                return json.loads(path.read_text())
            except ValueError:
                pass
        time.sleep(0.01)
    return None


def _sleep_until_experiment(start: dict[str, Any], t_s: float, speed: float) -> None:
    import time

    target_ns = start["t0_ns"] + int(t_s / speed * 1e9)
    while True:
        left = (target_ns - time.monotonic_ns()) / 1e9
        if left <= 0:
            return
        time.sleep(min(left, 0.05))


def _process_run(base: ExperimentConfig, speed: float, directory: Path, restart: bool = False,
                 during: Callable[[dict[str, Any], str], Any] | None = None,
                 prepare: Callable[[Path, str], Any] | None = None, bus_spec: str | None = None) -> dict[str, Any]:
    """One run of the five processes on ``bus_spec`` (default: udp_multicast on a free port), with
    ``prepare(run_dir, bus_spec)`` called before the nodes start and ``during(start_json, bus_spec)`` running in
    a thread once t0 is set."""
    import threading
    import time

    from canloop.busconf.config import load_bus_config
    from canloop.realtime.launcher import Launcher
    from canloop.realtime.drivers import LoopSetup

    bus = load_bus_config(bus_spec or f"udp_multicast,port={_free_port()}", environ={})
    setup = LoopSetup(base, speed)
    detections: list[tuple[str, float, str]] = []
    lines: list[str] = []

    class CampaignLauncher(Launcher):
        def on_node_exit(self, node):  # noqa: D401 - the launcher's hook
            detections.append((node.name, time.monotonic(), node.to_json()["status"] or ""))
            return "restart" if restart and node.restarts == 0 else "stop"

    run_dir = directory / "run"
    launcher = CampaignLauncher(setup, bus, run_dir, run_dir / "canloop.mcap", rt="off", affinity="none",
                                log=lines.append)
    box: dict[str, Any] = {}

    def side() -> None:
        start = _wait_start(run_dir, launcher.startup_timeout_s)
        if start is not None and during is not None:
            box["during"] = during(start, bus.spec())
        box["start"] = start

    if prepare is not None:
        prepare(run_dir, bus.spec())
    thread = threading.Thread(target=side, daemon=True)
    thread.start()
    result = launcher.run()
    thread.join(timeout=launcher.startup_timeout_s)
    summary = None
    recording_error = None
    if result.record.exists():
        from canloop.analysis.replay import summarize
        from canloop.errors import InputError
        from canloop.recording.mcapfile import read_recording

        try:
            rec = read_recording(result.record)
            summary = summarize(rec)
            summary["_events"] = rec.events
            summary["_samples"] = rec.samples
        except InputError as err:
            recording_error = str(err)
    start = box.get("start") or {}
    return {"result": result, "summary": summary, "recording_error": recording_error, "start": start,
            "during": box.get("during"), "detections": detections, "log": lines, "bus": bus.spec(),
            "left_running": [pid for pid in (start.get("pids") or {}).values() if _alive(pid)]}


def _kill_at(node: str, t_s: float, speed: float):
    import signal
    import time

    def during(start: dict[str, Any], bus_spec: str) -> dict[str, Any]:
        _sleep_until_experiment(start, t_s, speed)
        pid = start["pids"][node]
        killed = time.monotonic()
        os.kill(pid, signal.SIGKILL)
        return {"killed_mono": killed, "pid": pid, "t_s": t_s}

    return during


def _intruders(speed: float, plan: list[tuple[float, list[str]]]):
    """(prepare, during) for :func:`_process_run`: every intruder process of ``plan`` is started with the nodes
    and waits for its experiment time itself (``--run-dir DIR --at T``), so its start-up time (a second here, a
    minute in the emulated test guest) does not shift when it acts."""
    import json
    import subprocess
    import sys

    procs: list[tuple[list[str], Any]] = []

    def prepare(run_dir: Path, bus_spec: str) -> None:
        for t_s, args in plan:
            argv = [sys.executable, "-m", "canloop.faults.intruder", "--bus", bus_spec, "--json",
                    "--run-dir", str(run_dir), "--at", repr(float(t_s)), *args]
            procs.append((args, subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)))

    def during(start: dict[str, Any], bus_spec: str) -> list[dict[str, Any]]:
        out = []
        for args, proc in procs:
            try:
                stdout, stderr = proc.communicate(timeout=120 + max(t for t, _ in plan) / speed)
            except subprocess.TimeoutExpired:
                proc.kill()
                stdout, stderr = proc.communicate()
            entry = {"args": args, "returncode": proc.returncode, "stderr": stderr.strip()[-300:]}
            if proc.returncode == 0:
                entry.update(json.loads(stdout))
            out.append(entry)
        return out

    return prepare, during


def _records_lost_in(samples: list[dict[str, Any]], up_to_k: int | None = None) -> int:
    ks = sorted(int(s["k"]) for s in samples if s.get("t_sample_s") is not None)
    if not ks:
        return 0
    last = ks[-1] if up_to_k is None else min(ks[-1], up_to_k)
    return (last + 1) - len([k for k in ks if k <= last])


def _node_events(summary: dict[str, Any], node: str, kind: str) -> list[dict[str, Any]]:
    return [e for e in summary["_events"] if e.get("node") == node and e.get("kind") == kind]


def run_process_scenarios(base: ExperimentConfig, names: list[str] | None = None,
                          speed: float = PROCESS_SPEED, bus: str | None = None) -> list[dict[str, Any]]:
    """The real-process scenarios (see the comment above :data:`PROCESS_SCENARIOS`), as JSON rows; ``bus`` a
    ``--bus`` SPEC (default: udp_multicast, hop limit 0, on a free port per scenario)."""
    from canloop.sim.loop import simulate

    base = replace(base, watchdog=base.watchdog or WATCHDOG)
    ise_nominal = float(simulate(base).ise)
    h_wall = base.h / speed
    rows = []
    for scenario in PROCESS_SCENARIOS:
        if names is not None and scenario.name not in names:
            continue
        with tempfile.TemporaryDirectory(prefix="canloop-faults-") as tmp:
            rows.append(_run_process_scenario(scenario, base, speed, Path(tmp), ise_nominal, h_wall, bus))
    return rows


def _run_process_scenario(scenario: ProcessScenario, base: ExperimentConfig, speed: float, tmp: Path,
                          ise_nominal: float, h_wall: float, bus_spec: str | None = None) -> dict[str, Any]:
    duration = base.duration_s
    checks: dict[str, bool] = {}
    details: dict[str, Any] = {"speed": speed, "bus": bus_spec or "udp_multicast (a free port)"}
    injected, detected, ise, lost = 0, 0, None, 0
    if scenario.name.startswith("process-kill"):
        restart = scenario.name.endswith("restart")
        t_kill = duration * (0.7 if restart else 0.4)
        run = _process_run(base, speed, tmp, restart=restart, during=_kill_at("controller", t_kill, speed),
                           bus_spec=bus_spec)
        result, summary = run["result"], run["summary"]
        kill = run["during"] or {}
        injected = 1 if kill else 0
        named = [d for d in run["detections"] if d[0] == "controller" and "SIGKILL" in d[2]]
        latency = (named[0][1] - kill["killed_mono"]) if named and kill else None
        detected = int(latency is not None and latency <= h_wall)
        details.update({"t_kill_s": t_kill, "detection_latency_wall_s": latency, "period_wall_s": h_wall,
                        "failures": result.failures, "outcome": result.outcome,
                        "restarts": result.nodes.get("controller", {}).get("restarts"),
                        "left_running": run["left_running"], "recording_error": run["recording_error"]})
        checks["recording_readable"] = summary is not None
        checks["nothing_left_running"] = not run["left_running"]
        if summary is not None:
            samples = summary["_samples"]
            if restart:
                lost = _records_lost_in(samples)
                ise = summary["ise"]
                details["watchdog_trips"] = summary["faults"]["watchdog_trips"]
                checks["completed"] = result.outcome == "completed"
                checks["ise_bounded"] = ise is not None and ise <= ISE_BOUND_FACTOR * ise_nominal
                checks["watchdog_covered_outage"] = summary["faults"]["watchdog_trips"] >= 1
            else:
                k_kill = int(t_kill / base.h)
                lost = _records_lost_in(samples, up_to_k=k_kill - 1)
                recorded = [s["k"] for s in samples if s.get("u") is not None]
                details["last_sample_with_u"] = max(recorded) if recorded else None
                checks["stopped_cleanly"] = result.outcome == "node_failed" and bool(named)
                checks["recorded_up_to_fault"] = bool(recorded) and max(recorded) >= k_kill - 2
        checks["detected_within_a_period"] = bool(detected)
    else:
        if scenario.name == "process-intruder":
            plan = [(0.3 * duration, ["--mode", "forged", "--listen", "0.3", "--count", "40", "--rate", "200"]),
                    (0.6 * duration, ["--mode", "replay", "--listen", "0.5", "--count", "40", "--rate", "200"])]
        else:
            plan = [(0.5 * duration, ["--mode", "flood", "--duration", "0.3"])]
        prepare, during = _intruders(speed, plan)
        run = _process_run(base, speed, tmp, during=during, prepare=prepare, bus_spec=bus_spec)
        result, summary = run["result"], run["summary"]
        sent = run["during"] or []
        details.update({"intruders": [{k: v for k, v in e.items() if k != "stderr" or e["returncode"]}
                                      for e in sent], "outcome": result.outcome, "failures": result.failures})
        checks["completed"] = result.outcome == "completed"
        checks["recording_readable"] = summary is not None
        if summary is not None:
            ise = summary["ise"]
            lost = _records_lost_in(summary["_samples"])
            checks["ise_bounded"] = ise is not None and ise <= ISE_BOUND_FACTOR * ise_nominal
            rejected = _node_events(summary, "actuator", "rejected")
            by_reason: dict[str, int] = {}
            for e in rejected:
                reason = (e.get("detail") or {}).get("reason", "?")
                by_reason[reason] = by_reason.get(reason, 0) + 1
            details["actuator_rejected"] = by_reason
            details["frames"] = {k: summary["frames"][k] for k in ("total", "lost", "rejected")}
            if scenario.name == "process-intruder":
                injected = sum(e.get("sent", 0) for e in sent)
                detected = sum(by_reason.get(r, 0) for r in ("crc_mismatch", "stale", "duplicate", "malformed"))
                checks["every_intruder_frame_rejected"] = injected > 0 and detected == injected
                checks["intruders_ran"] = all(e["returncode"] == 0 for e in sent) and len(sent) == len(plan)
            else:
                injected = 1 if sent and sent[0].get("sent") else 0
                details["flood_frames"] = sent[0].get("sent") if sent else 0
                gaps = sum(n for n in summary["frames"].get("sequence_gaps", {}).values())
                details["sequence_gaps"] = gaps
                detected = int(gaps > 0 or summary["faults"]["watchdog_trips"] > 0
                               or summary["frames"]["lost"] > 0)
    survived = all(checks.values())
    return {"name": scenario.name, "description": scenario.description, "runtime": "processes",
            "unit": scenario.unit, "injected": injected, "detected": detected, "survived": survived,
            "ise": ise, "ise_nominal": ise_nominal, "records_lost": lost, "checks": checks, "details": details}


def render_table(doc: dict[str, Any]) -> str:
    """The campaign as a plain-text table (what ``canloop faults`` prints)."""
    b = doc["base"]
    lines = [f"fault campaign: model {b['model']}, delay {b['delay']}, seed {b['seed']}; survived = kept sampling, "
             f"ISE <= {doc['bounds']['ise_factor']:g} x fault-free, nothing unsafe applied, outages detected",
             f"{'scenario':24} {'unit':8} {'injected':>8} {'detected':>8} {'survived':>8} {'ISE':>8} "
             f"{'ISE nom.':>8} {'rec. lost':>9}"]
    for r in doc["scenarios"]:
        detected = "-" if r["detected"] is None else str(r["detected"])
        ise = "-" if r["ise"] is None else f"{r['ise']:.3f}"
        nom = "-" if r["ise_nominal"] is None else f"{r['ise_nominal']:.3f}"
        survived = "yes" if r["survived"] else "NO"
        lines.append(f"{r['name']:24} {r['unit']:8} {r['injected']:>8} {detected:>8} {survived:>8} {ise:>8} "
                     f"{nom:>8} {r['records_lost']:>9}")
        if not r["survived"]:
            failed = ", ".join(k for k, ok in r["checks"].items() if not ok)
            lines.append(f"{'':24} failed: {failed}")
    lines.append("all scenarios survived" if doc["all_survived"] else "NOT every scenario survived")
    return "\n".join(lines)
