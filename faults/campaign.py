"""The fault campaign (issue 5): inject each fault, check that the loop noticed it and survived, measure the cost.

Every scenario is one run of the loop with one fault, scored against the same run without it (same model, delay
sequence and seed: ``ise_nominal``). The virtual-time scenarios (:data:`SCENARIOS`, milliseconds each) use the
fault hooks of :func:`canloop.sim.loop.simulate` (:class:`canloop.config.experiment.BusFaults`, a babbling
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
    the run's ISE and the fault-free run's (the experiment's definition, :mod:`canloop.config.experiment`);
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
from canloop.progress import ProgressFn, no_progress
from canloop.config.experiment import BusFaults, ExperimentConfig
from canloop.nodes.actuator import WatchdogSettings

ISE_BOUND_FACTOR = 2.0
Y_BOUND_FACTOR = 5.0
BABBLER_ID = 0x001  # the DBC's Interference message: above every loop frame in arbitration
FAULT_WINDOW_S = (16.0, 18.0)  # a 2 s outage just after the first reference edge, inside the ISE window
WATCHDOG = WatchdogSettings(periods=3, action="hold")  # the paper's loop (``--no-acknowledge``)
# The supervised loop's watchdog: on a trip it writes the controller's last substitution value (the input that holds
# y at r under the estimate) instead of holding u(k) of a transient (issue 9, README).
SUPERVISED_WATCHDOG = WatchdogSettings(periods=3, action="substitute")
# what a silent controller no longer sends: its control values and their substitutes
CONTROLLER_OUTPUT = ("Control", "Substitute")
# The supervised loop's measurement timeout (experiment seconds): a measurement comes 0.45 ms after t_k on the
# idle 500 kbit/s bus; 20 ms (6 % of h) leaves room for contention and the processes' scheduling, and is short
# against the delays the predicted u(k) must still meet (means of 0.12-0.25 s). Chosen before it was measured.
MEASUREMENT_TIMEOUT_S = 0.02
# Long enough that unbounded forgetting would have grown P by 0.99^-1212 = 2e5 (the bounded-trace guard's job).
NO_EXCITATION_S = 400.0

# Receiver verdicts that mean "a frame that should not be applied was refused".
_VALID_ORIGINS = ("loop", "reordered")  # a held-back frame that nothing overtook is still the newest valid one


Score = tuple[int, "int | None", dict[str, Any]]


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    unit: str  # "frames", "outages" or "samples"
    configure: Callable[[ExperimentConfig], ExperimentConfig]
    # how its run is scored: (scenario, trace) -> (injected, detected or None, details); the rule belongs to
    # the scenario (python-can's registry pattern), not to a test of its name
    score: Callable[..., Any]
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
    cfg = _faults(loss=1.0, messages=CONTROLLER_OUTPUT, window_s=FAULT_WINDOW_S)(cfg)
    return replace(cfg, watchdog=WatchdogSettings(periods=WATCHDOG.periods, action="safe", safe_value=0.0))


def _no_excitation(cfg: ExperimentConfig) -> ExperimentConfig:
    from canloop.config.experiment import Reference

    return replace(cfg, duration_s=NO_EXCITATION_S, reference=Reference("step", amplitude=0.0))


def _saturation(cfg: ExperimentConfig) -> ExperimentConfig:
    return replace(cfg, u_limit=1.5)


def score_loss(scenario: Scenario, trace: Any) -> Score:
    """Lost frames against the gaps the receivers counted (a lost measurement is one gap at the controller and,
    since no control follows, one at the actuator; counted once)."""
    ev = trace.events
    # the controller notices a lost measurement as a gap before the next one, or (with a measurement timeout) at
    # its deadline, when it sends u(k) from the predicted y(k): then the actuator sees no gap for that sample
    ctrl_missing = ev.get("controller.missing", 0)
    ctrl_predicted = ev.get("controller.measurement_predicted", 0)
    # a loss after the last frame a receiver got leaves no gap to see (the watchdog would, had the run gone on);
    # a lost acknowledgement (Actuated) is no gap in the loop: the next one makes it good (its ``written`` bits)
    # or the controller takes the input as not written (``input_unacknowledged``), counted apart
    lost = {name: ev.get(f"bus.injected.loss.{name}", 0) for name in ("Measurement", "Control", "Actuated")}
    return (lost["Measurement"] + lost["Control"],
            ctrl_missing + ctrl_predicted + max(0, ev.get("actuator.missing", 0) - ctrl_missing),
            {"lost_measurement": lost["Measurement"], "lost_control": lost["Control"],
             "lost_acknowledgement": lost["Actuated"], "lost_after_last_frame": _lost_after_last(trace)})


def score_duplicates(scenario: Scenario, trace: Any) -> Score:
    ev = trace.events
    return _sum(ev, "bus.injected.duplicate."), _sum(ev, "bus.rejected.duplicate/"), {}


def score_reorder(scenario: Scenario, trace: Any) -> Score:
    """Held-back frames rejected as stale, plus those that nothing newer overtook (applied in order: fine)."""
    ev = trace.events
    in_order = ev.get("bus.accepted.reordered", 0)
    return (_sum(ev, "bus.injected.reorder."), _sum(ev, "bus.rejected.reordered/") + in_order,
            {"held_back_but_not_overtaken": in_order})


def score_corrupt(scenario: Scenario, trace: Any) -> Score:
    ev = trace.events
    return _sum(ev, "bus.injected.corrupt."), _sum(ev, "bus.rejected.corrupted/"), {}


def score_intruder(scenario: Scenario, trace: Any) -> Score:
    ev = trace.events
    return (_sum(ev, "bus.injected.intruder."), _sum(ev, "bus.rejected.intruder."),
            {"rejected_by_reason": {k.split("/", 1)[1]: v for k, v in ev.items()
                                    if k.startswith("bus.rejected.intruder.")}})


def score_outage(scenario: Scenario, trace: Any) -> Score:
    """The outages the scenario puts in, against the watchdog's trips."""
    ev = trace.events
    return (scenario.outages, ev.get("actuator.watchdog_trip", 0),
            {"frames_lost": _sum(ev, "bus.injected.loss."), "babbler_frames": ev.get("bus.interference.babbler", 0),
             "late_frames": ev.get("actuator.late", 0),
             "watchdog": [{"t_s": round(t, 6), "event": what} for t, what in trace.watchdog_log]})


def score_saturation(scenario: Scenario, trace: Any) -> Score:
    """Samples whose u reached the limit, against the controller's count of saturated samples."""
    injected = int(np.sum(np.abs(trace.u[np.isfinite(trace.u)]) >= trace.config.u_limit))
    return injected, trace.events.get("controller.saturated", 0), {}


def score_stress(scenario: Scenario, trace: Any) -> Score:
    """A stress run without a fault to detect: the samples it ran, and where the estimate ended."""
    return int(trace.t.size), None, {"theta_final": [float(v) for v in trace.theta[-1]]}


#: The virtual-time scenarios, in table order.
SCENARIOS: tuple[Scenario, ...] = (
    Scenario("loss-10pct", "each loop frame lost with probability 0.1", "frames", _faults(loss=0.1),
             score_loss),
    Scenario("duplicates-20pct", "each loop frame received twice with probability 0.2", "frames",
             _faults(duplicate=0.2), score_duplicates),
    Scenario("reorder-10pct", "each loop frame held back 1.5 h with probability 0.1 (arrives after newer ones)",
             "frames", _faults(reorder=0.1), score_reorder),
    Scenario("corrupt-10pct", "one byte of each loop frame corrupted with probability 0.1", "frames",
             _faults(corrupt=0.1), score_corrupt),
    Scenario("burst-loss-2s", "every loop frame lost for 2 s (16-18 s)", "outages",
             _faults(loss=1.0, window_s=FAULT_WINDOW_S), score_outage, outages=1),
    Scenario("controller-silent-2s", "no frame from the controller to the actuator for 2 s (16-18 s); the watchdog "
             "holds the last u (the supervised loop: writes the controller's last substitution value)", "outages",
             _faults(loss=1.0, messages=CONTROLLER_OUTPUT, window_s=FAULT_WINDOW_S), score_outage, outages=1),
    Scenario("controller-silent-safe", "as controller-silent-2s, watchdog writes the safe value u = 0", "outages",
             _safe_silence, score_outage, outages=1),
    Scenario("controller-restart", "the controller node dies at 16 s, a new one starts at 17 s and resumes from "
             "the last estimate", "outages", lambda cfg: replace(cfg, controller_restarts=((16.0, 17.0),),
                                                                 restart_from="estimate"), score_outage,
             outages=1),
    Scenario("controller-reinit", "as controller-restart, the new node re-initialises (initial estimate)",
             "outages", lambda cfg: replace(cfg, controller_restarts=((16.0, 17.0),), restart_from="initial"),
             score_outage, outages=1),
    Scenario("babbling-node-2s", "a node floods id 0x001 for 2 s (16-18 s): arbitration starves the loop",
             "outages", _babbler, score_outage, outages=1),
    Scenario("intruder-random", "an intruder sends 8 random bytes with Control's id every 50 ms", "frames",
             _faults(intruder="random", intruder_period_s=0.05), score_intruder),
    Scenario("intruder-forged", "well-formed Control frames (next k, next counter, u = 10) without valid E2E CRC",
             "frames", _faults(intruder="forged", intruder_period_s=0.05), score_intruder),
    Scenario("intruder-replay", "replays of valid Control frames recorded 5 frames earlier, every 50 ms", "frames",
             _faults(intruder="replay", intruder_period_s=0.05), score_intruder),
    Scenario("saturation", "|u| limited to 1.5 (anti-windup in the controller)", "samples", _saturation,
             score_saturation, nominal_is_base=True),
    Scenario("no-excitation-400s", "400 s with r = 0: no excitation for the identifier (its own nominal)",
             "samples", _no_excitation, score_stress),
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
    """(injected, detected, details) of one run: the scenario's own rule (:attr:`Scenario.score`, module
    docstring), and the run's events."""
    injected, detected, details = scenario.score(scenario, trace)
    details["events"] = dict(sorted(trace.events.items()))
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


def campaign_loop(base: ExperimentConfig, supervised: bool = True) -> ExperimentConfig:
    """The loop the campaign runs: supervised (its default): acknowledged inputs
    (:attr:`ExperimentConfig.acknowledge`), the controller's measurement timeout (:data:`MEASUREMENT_TIMEOUT_S`) and
    the watchdog writing the controller's substitution value (:data:`SUPERVISED_WATCHDOG`); or the paper's loop
    with the watchdog holding the last value (:data:`WATCHDOG`) and the guards that are always on. A scenario
    that sets its own watchdog action (``controller-silent-safe``) keeps it."""
    return replace(base, acknowledge=supervised, measurement_timeout_s=MEASUREMENT_TIMEOUT_S if supervised else None,
                   watchdog=SUPERVISED_WATCHDOG if supervised else WATCHDOG)


def run_campaign(base: ExperimentConfig | None = None, names: list[str] | None = None,
                 processes: bool = False, process_options: dict[str, Any] | None = None,
                 progress: ProgressFn = no_progress, acknowledge: bool = True) -> dict[str, Any]:
    """The whole campaign: ``{"scenarios": [...], "base": {...}, "bounds": {...}}`` (the ``--json`` document);
    ``progress(label, done, total)`` after each scenario (:mod:`canloop.progress`). ``acknowledge``: the loop
    runs supervised (the campaign's default, :func:`campaign_loop`); False: the paper's loop with the watchdog
    and the guards that are always on."""
    base = campaign_loop(base or ExperimentConfig(), acknowledge)
    selected = [s for s in SCENARIOS if names is None or s.name in names]
    nominal: dict[tuple, float] = {}
    results = []
    for scenario in selected:
        progress("fault scenarios", len(results), len(selected))
        results.append(run_scenario(scenario, base, nominal).to_json())
    progress("fault scenarios", len(results), len(selected))
    if processes:
        from canloop.faults.processes import run_process_scenarios

        results += run_process_scenarios(base, names=names, progress=progress, **(process_options or {}))
    return {
        "base": {"model": base.model, "delay": base.delay, "seed": base.seed, "duration_s": base.duration_s,
                 "acknowledge": base.acknowledge, "measurement_timeout_s": base.measurement_timeout_s},
        "bounds": {"ise_factor": ISE_BOUND_FACTOR, "y_factor": Y_BOUND_FACTOR,
                   "watchdog_periods": base.watchdog.periods, "watchdog_margin": base.watchdog.margin,
                   "watchdog_action": base.watchdog.action},
        "scenarios": results,
        "all_survived": all(r["survived"] for r in results),
    }


def render_table(doc: dict[str, Any]) -> str:
    """The campaign as a plain-text table (what ``canloop faults`` prints)."""
    b = doc["base"]
    action = doc["bounds"].get("watchdog_action", "hold")
    acks = (f"supervised (acknowledged inputs, measurement timeout {b['measurement_timeout_s'] * 1e3:g} ms, "
            f"watchdog {action})" if b.get("acknowledge")
            else f"no acknowledgements (the paper's loop, watchdog {action})")
    lines = [f"fault campaign: model {b['model']}, delay {b['delay']}, seed {b['seed']}, {acks}; survived = kept sampling, "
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
