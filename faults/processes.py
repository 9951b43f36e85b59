"""The fault campaign's real-process scenarios (``canloop faults --processes``): the loop as five OS processes,
a node killed, intruder processes on the bus. Each :class:`ProcessScenario` carries the function that runs and
scores it; :func:`canloop.faults.campaign.run_campaign` calls :func:`run_process_scenarios`.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

from canloop.faults.campaign import ISE_BOUND_FACTOR, WATCHDOG
from canloop.progress import ProgressFn, no_progress
from canloop.config.experiment import ExperimentConfig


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
#   frames, notices (gaps, watchdog), and completes; process-flood-unpaced: the same flood as fast as the
#   intruder's host can send (``--rate 0``, tens of thousands of frames per second on the fallback bus): the
#   nodes' receive path drops what is not theirs (busconf.codec.Receiver: unknown identifier, before any decode),
#   the loop keeps sampling, and the ISE stays within the campaign's bound.

PROCESS_SPEED = 10.0


@dataclass(frozen=True)
class ProcessScenario:
    name: str
    description: str
    unit: str
    run: Callable[[Any], None]  # fills in a _ScenarioRun: what was injected, detected, checked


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
                 bus_spec: str | None = None) -> dict[str, Any]:
    """One run of the five processes on ``bus_spec`` (default: udp_multicast on a free port) with
    ``during(start_json, bus_spec)`` running in a thread once t0 is set."""
    import threading
    import time

    from canloop.busconf.config import load_bus_config
    from canloop.realtime.launcher import Launcher
    from canloop.config.setup import LoopSetup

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
    import json
    import subprocess
    import sys

    def during(start: dict[str, Any], bus_spec: str) -> list[dict[str, Any]]:
        # every intruder is started at once and told the instant to act at, so its Python start-up (seconds on
        # a loaded machine, several periods at speed 10) does not decide when it acts
        procs = []
        for t_s, args in plan:
            at_ns = start["t0_ns"] + int(t_s / speed * 1e9)
            procs.append((args, subprocess.Popen(
                [sys.executable, "-m", "canloop.faults.intruder", "--bus", bus_spec, "--json",
                 "--at-monotonic-ns", str(at_ns), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                text=True)))
        out = []
        for args, proc in procs:
            stdout, stderr = proc.communicate(timeout=120)
            entry = {"args": args, "returncode": proc.returncode, "stderr": stderr.strip()[-300:]}
            if proc.returncode == 0:
                entry.update(json.loads(stdout))
            out.append(entry)
        return out

    return during


def _records_lost_in(samples: list[dict[str, Any]], up_to_k: int | None = None) -> int:
    ks = sorted(int(s["k"]) for s in samples if s.get("t_sample_s") is not None)
    if not ks:
        return 0
    last = ks[-1] if up_to_k is None else min(ks[-1], up_to_k)
    return (last + 1) - len([k for k in ks if k <= last])


def _node_events(summary: dict[str, Any], node: str, kind: str) -> list[dict[str, Any]]:
    return [e for e in summary["_events"] if e.get("node") == node and e.get("kind") == kind]


def run_process_scenarios(base: ExperimentConfig, names: list[str] | None = None,
                          speed: float = PROCESS_SPEED, progress: ProgressFn = no_progress,
                          bus: str | None = None) -> list[dict[str, Any]]:
    """The real-process scenarios (module docstring; :data:`PROCESS_SCENARIOS`), as JSON rows;
    ``progress(label, done, total)`` after each (:mod:`canloop.progress`); ``bus`` a ``--bus`` SPEC (default:
    udp_multicast, hop limit 0, on a free port per scenario; ``canloop faults --processes --bus socketcan:vcan0``)."""
    from canloop.sim.loop import simulate

    base = replace(base, watchdog=base.watchdog or WATCHDOG)
    ise_nominal = float(simulate(base).ise)
    h_wall = base.h / speed
    rows = []
    selected = [s for s in PROCESS_SCENARIOS if names is None or s.name in names]
    for scenario in selected:
        progress("process scenarios", len(rows), len(selected))
        with tempfile.TemporaryDirectory(prefix="canloop-faults-") as tmp:
            rows.append(_run_process_scenario(scenario, base, speed, Path(tmp), ise_nominal, h_wall, bus))
    progress("process scenarios", len(rows), len(selected))
    return rows


def _run_process_scenario(scenario: ProcessScenario, base: ExperimentConfig, speed: float, tmp: Path,
                          ise_nominal: float, h_wall: float, bus: str | None = None) -> dict[str, Any]:
    run = _ScenarioRun(base, speed, tmp, ise_nominal, h_wall, bus)
    scenario.run(run)
    survived = all(run.checks.values())
    return {"name": scenario.name, "description": scenario.description, "runtime": "processes",
            "unit": scenario.unit, "injected": run.injected, "detected": run.detected, "survived": survived,
            "ise": run.ise, "ise_nominal": ise_nominal, "records_lost": run.lost, "checks": run.checks,
            "details": run.details}


@dataclass
class _ScenarioRun:
    """What one process scenario is given (the base run, its speed, a scratch folder) and what it reports."""

    base: ExperimentConfig
    speed: float
    tmp: Path
    ise_nominal: float
    h_wall: float
    bus: str | None = None  # a --bus SPEC; None: udp_multicast on a free port
    injected: int = 0
    detected: int | None = 0
    ise: float | None = None
    lost: int = 0
    checks: dict[str, bool] = field(default_factory=dict)
    details: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.details["speed"] = self.speed
        self.details["bus"] = self.bus or "udp_multicast (a free port)"


def _kill_controller(restart: bool) -> Callable[[_ScenarioRun], None]:
    """SIGKILL the controller process; without restart the launcher must name it and stop the rest, with
    restart it must bring it back and the loop complete."""

    def scenario(r: _ScenarioRun) -> None:
        base, speed, tmp, ise_nominal, h_wall = r.base, r.speed, r.tmp, r.ise_nominal, r.h_wall
        duration, checks, details = base.duration_s, r.checks, r.details
        t_kill = duration * (0.7 if restart else 0.4)
        run = _process_run(base, speed, tmp, restart=restart, during=_kill_at("controller", t_kill, speed),
                           bus_spec=r.bus)
        result, summary = run["result"], run["summary"]
        kill = run["during"] or {}
        r.injected = 1 if kill else 0
        named = [d for d in run["detections"] if d[0] == "controller" and "SIGKILL" in d[2]]
        latency = (named[0][1] - kill["killed_mono"]) if named and kill else None
        r.detected = detected = int(latency is not None and latency <= h_wall)
        details.update({"t_kill_s": t_kill, "detection_latency_wall_s": latency, "period_wall_s": h_wall,
                        "failures": result.failures, "outcome": result.outcome,
                        "restarts": result.nodes.get("controller", {}).get("restarts"),
                        "left_running": run["left_running"], "recording_error": run["recording_error"]})
        checks["recording_readable"] = summary is not None
        checks["nothing_left_running"] = not run["left_running"]
        if summary is not None:
            samples = summary["_samples"]
            if restart:
                r.lost = _records_lost_in(samples)
                r.ise = ise = summary["ise"]
                details["watchdog_trips"] = summary["faults"]["watchdog_trips"]
                checks["completed"] = result.outcome == "completed"
                checks["ise_bounded"] = ise is not None and ise <= ISE_BOUND_FACTOR * ise_nominal
                checks["watchdog_covered_outage"] = summary["faults"]["watchdog_trips"] >= 1
            else:
                k_kill = int(t_kill / base.h)
                r.lost = _records_lost_in(samples, up_to_k=k_kill - 1)
                recorded = [s["k"] for s in samples if s.get("u") is not None]
                details["last_sample_with_u"] = max(recorded) if recorded else None
                checks["stopped_cleanly"] = result.outcome == "node_failed" and bool(named)
                checks["recorded_up_to_fault"] = bool(recorded) and max(recorded) >= k_kill - 2
        checks["detected_within_a_period"] = bool(detected)

    return scenario


def _intruders_against_the_loop(flood: bool, unpaced: bool = False) -> Callable[[_ScenarioRun], None]:
    """Intruder processes against the running loop: forged then replayed Control frames (every one must be
    rejected), or a flood of id 0x001 (the loop must notice and complete), paced at the CAN bus's maximum frame
    rate or, ``unpaced``, as fast as the intruder's host can send (``--rate 0``)."""

    def scenario(r: _ScenarioRun) -> None:
        base, speed, tmp, ise_nominal = r.base, r.speed, r.tmp, r.ise_nominal
        duration, checks, details = base.duration_s, r.checks, r.details
        if not flood:
            plan = [(0.3 * duration, ["--mode", "forged", "--listen", "0.3", "--count", "40", "--rate", "200"]),
                    (0.6 * duration, ["--mode", "replay", "--listen", "0.5", "--count", "40", "--rate", "200"])]
        else:
            plan = [(0.5 * duration, ["--mode", "flood", "--duration", "0.3"] + (["--rate", "0"] if unpaced else []))]
        run = _process_run(base, speed, tmp, during=_intruders(speed, plan), bus_spec=r.bus)
        result, summary = run["result"], run["summary"]
        sent = run["during"] or []
        details.update({"intruders": [{k: v for k, v in e.items() if k != "stderr" or e["returncode"]}
                                      for e in sent], "outcome": result.outcome, "failures": result.failures})
        checks["completed"] = result.outcome == "completed"
        checks["recording_readable"] = summary is not None
        if summary is not None:
            r.ise = ise = summary["ise"]
            r.lost = _records_lost_in(summary["_samples"])
            checks["ise_bounded"] = ise is not None and ise <= ISE_BOUND_FACTOR * ise_nominal
            rejected = _node_events(summary, "actuator", "rejected")
            by_reason: dict[str, int] = {}
            for e in rejected:
                reason = (e.get("detail") or {}).get("reason", "?")
                by_reason[reason] = by_reason.get(reason, 0) + 1
            details["actuator_rejected"] = by_reason
            details["frames"] = {k: summary["frames"][k] for k in ("total", "lost", "rejected")}
            if not flood:
                r.injected = injected = sum(e.get("sent", 0) for e in sent)
                r.detected = detected = sum(by_reason.get(reason, 0)
                                            for reason in ("crc_mismatch", "stale", "duplicate", "malformed"))
                checks["every_intruder_frame_rejected"] = injected > 0 and detected == injected
                checks["intruders_ran"] = all(e["returncode"] == 0 for e in sent) and len(sent) == len(plan)
            else:
                r.injected = 1 if sent and sent[0].get("sent") else 0
                details["flood_frames"] = sent[0].get("sent") if sent else 0
                gaps = sum(n for n in summary["frames"].get("sequence_gaps", {}).values())
                details["sequence_gaps"] = gaps
                r.detected = int(gaps > 0 or summary["faults"]["watchdog_trips"] > 0
                                 or summary["frames"]["lost"] > 0)

    return scenario


#: The real-process scenarios, in table order.
PROCESS_SCENARIOS: tuple[ProcessScenario, ...] = (
    ProcessScenario("process-kill-stop", "SIGKILL the controller process at 40 % of the run; the launcher stops "
                    "the rest", "outages", _kill_controller(restart=False)),
    ProcessScenario("process-kill-restart", "SIGKILL the controller process at 70 % of the run; the launcher "
                    "restarts it (what up.sh --restart is to do)", "outages", _kill_controller(restart=True)),
    ProcessScenario("process-intruder", "an intruder process sends forged, then replayed Control frames at the "
                    "running loop", "frames", _intruders_against_the_loop(flood=False)),
    ProcessScenario("process-flood", "an intruder process floods the bus with id 0x001 at the CAN bus's maximum frame rate for "
                    "0.3 s of wall time", "outages", _intruders_against_the_loop(flood=True)),
    ProcessScenario("process-flood-unpaced", "as process-flood, unpaced (--rate 0): as fast as the intruder's host "
                    "can send, many times a CAN bus's rate", "outages",
                    _intruders_against_the_loop(flood=True, unpaced=True)),
)

