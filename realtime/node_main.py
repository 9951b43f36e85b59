"""One node process (``canloop node NAME --run-dir DIR``): wire a driver to the bus, the side channels and the clock.

Start-up, in order: name the process and tie it to the launcher (so ``ps`` shows it and it never outlives the
launcher), read the run's ``config.json``, open the bus (:func:`canloop.busconf.busio.open_bus`: hop limit 0 on
udp_multicast) and the loopback channels, build and warm up the node objects, then
:func:`canloop.realtime.clock.prepare_process` (SCHED_FIFO, affinity, ``gc.freeze``), say ``ready``, wait for the
launcher's start instant t0, and run. SIGTERM (or SIGINT) ends the run cleanly: the node stops its loop, records
a ``stop`` event with its counters and exits 0. Any error is a traceback in ``<run dir>/<node>.log`` and exit
code 1, which the launcher reports by name.
"""

from __future__ import annotations

import os
import sys
import time
from typing import Any

from canloop.realtime import clock as wallclock
from canloop.realtime.rundir import NODES, RunDir


#: how often a ready node looks for the launcher's start file: well inside the launcher's lead (0.3 s or more);
#: five nodes looking every 2 ms took a noticeable share of the emulated test guest's CPU from the nodes still
#: starting
START_POLL_S = 0.01
#: the loop's node processes by their DBC node names (busconf/canloop.dbc BU_)
DBC_NODE = {"sensor": "Sensor", "controller": "Controller", "actuator": "Actuator"}


def _wall_offset_ns() -> int:
    """CLOCK_REALTIME - CLOCK_MONOTONIC, now (to map kernel receive timestamps to the monotonic base)."""
    a = time.monotonic_ns()
    w = time.time_ns()
    b = time.monotonic_ns()
    return w - (a + b) // 2


def _bus_facts(bus: Any) -> dict[str, Any]:
    """What the opened bus's socket says (read back, not configured): the multicast hop limit on udp_multicast."""
    try:
        from canloop.busconf.busio import multicast_hops

        return {"multicast_hops": multicast_hops(bus)}
    except Exception:  # not a socket-based multicast bus
        return {}


def run_node(name: str, run_dir: str) -> int:
    if name not in NODES:
        raise ValueError(f"unknown node {name!r} (nodes: {', '.join(NODES)})")
    stop = wallclock.StopFlag().install()
    wallclock.set_process_name(wallclock.PROCESS_TITLES.get(name, f"canloop-{name}"))
    wallclock.set_parent_death_signal()
    rd = RunDir(run_dir)
    conf = rd.config()
    launcher_pid = conf.get("launcher_pid")
    if launcher_pid and os.getppid() != launcher_pid:
        print(f"{name}: launcher {launcher_pid} is gone before start-up; exiting", file=sys.stderr)
        return 1

    from canloop.config.setup import LoopSetup
    from canloop.config.experiment import ExperimentConfig
    from canloop.realtime import loopback

    setup = LoopSetup(ExperimentConfig.from_json(conf["experiment"], f"{rd.config_path}: experiment"), float(conf["speed"]))
    spin_ns = int(conf.get("spin_ns", wallclock.DEFAULT_SPIN_NS))
    connect_s = float(conf.get("connect_timeout_s", 60.0))
    startup_s = float(conf.get("startup_timeout_s", 120.0))

    def bus_open():
        """The loop's nodes hear only what the DBC names them a receiver of (kernel filters on SocketCAN) and no
        error frames; the recorder (the DBC's Monitor) hears everything, as candump does."""
        from canloop.busconf.config import load_bus_config
        from canloop.busconf.busio import open_bus

        b = conf["bus"]
        config = load_bus_config(conf["bus_spec"], b.get("bitrate"), config_path=conf.get("bus_config"))
        if name not in DBC_NODE:
            return open_bus(config)
        from canloop.busconf.codec import FrameCodec

        return open_bus(config, can_filters=FrameCodec().receive_filters(DBC_NODE[name]), error_frames=False)

    resources: list[Any] = []
    try:
        if name == "plant":
            from canloop.realtime.plant_process import PlantState

            server = loopback.MessageServer(loopback.address(run_dir, "plant"))
            resources.append(server)
            state = PlantState(setup.cfg.plant, setup.cfg.effects, setup.n)
            state.read(0, 0.0)  # warm-up on a throwaway copy of the state
            state = PlantState(setup.cfg.plant, setup.cfg.effects, setup.n)
            sink = loopback.RecordClient(loopback.address(run_dir, "recorder"), connect_s, stop)
            driver = None
        elif name == "recorder":
            return _run_recorder(rd, conf, setup, stop, spin_ns, bus_open)
        else:
            bus = bus_open()
            resources.append(bus)
            sink = loopback.RecordClient(loopback.address(run_dir, "recorder"), connect_s, stop)
            plant = None
            if name in ("sensor", "actuator"):
                plant = loopback.PlantClient(loopback.address(run_dir, "plant"), connect_s, stop)
                resources.append(plant)
            driver = _build_driver(name, setup, bus, plant, sink, stop, spin_ns)

        report = wallclock.prepare_process(name, conf.get("rt", "auto"), conf.get("affinity", "none"),
                                           conf.get("loop_cpu"))
        bus_facts = _bus_facts(driver.bus) if driver is not None else {}
        rd.mark_ready(name, {"pid": os.getpid(), "realtime": report.to_json(), "bus": bus_facts})
        start = rd.wait_start(stop, timeout_s=startup_s, poll_s=START_POLL_S)
        if not start:
            return 0
        clock = wallclock.Clock(start["t0_ns"], setup.speed, spin_ns, should_stop=stop)
        if driver is not None:
            driver.clock = clock
        sink.event(name, "start", clock.now(), {"pid": os.getpid(), "realtime": report.to_json()})
        if name == "controller":
            experiment = setup.cfg.digest()
            driver.checkpoint = lambda k, theta: _save_estimate(rd, k, theta, experiment)
        if driver is not None and clock.now() > 0.0:
            _resume_after_restart(name, driver, rd, clock, sink)
        cpu_start = time.process_time()
        if name == "plant":
            from canloop.realtime.plant_process import PlantRehearsal, serve

            def on_event(kind: str, t: float | None, detail: dict) -> None:
                sink.event(name, kind, clock.now() if t is None else t, detail)

            rehearsal = None
            from canloop.realtime.warmup import rehearsal_on

            if rehearsal_on():  # the plant's side of the rehearsal
                rehearsal = PlantRehearsal(setup.cfg.plant, setup.cfg.effects, setup.n, setup.h, clock)
            serve(state, server, stop, on_event=on_event, rehearsal=rehearsal)
            wallclock.relax()
            summary = state.summary()
            if rehearsal is not None:
                summary["rehearsal"] = rehearsal.report()
        else:
            driver.run()
            wallclock.relax()
            summary = driver.summary()
        summary["cpu_loop_s"] = time.process_time() - cpu_start  # CPU of the run itself, without start-up
        summary["records_dropped"] = sink.dropped
        summary["records_sent"] = sink.sent
        summary["stopped_by"] = "signal" if stop else "done"
        sink.event(name, "stop", clock.now(), summary)
        sink.close()
        return 0
    finally:
        for res in reversed(resources):
            try:
                res.close() if hasattr(res, "close") else res.shutdown()
            except Exception:
                pass


ESTIMATE_FILE = "controller-estimate.json"


def _save_estimate(rd: RunDir, k: int, theta: list[float], experiment: str) -> None:
    """The controller's estimate after sample k, replaced atomically (a reader never sees half a file), with the
    digest of the experiment's configuration (:meth:`ExperimentConfig.digest`) it belongs to."""
    import json

    path = rd.path / ESTIMATE_FILE
    tmp = path.with_suffix(".tmp")  # a fixed name: one writer, and its mode is open()'s, 0666 minus the umask
    tmp.write_text(json.dumps({"k": k, "theta": theta, "experiment": experiment}))
    os.replace(tmp, path)


def _load_estimate(rd: RunDir, n_params: int, experiment: str) -> tuple[int, list[float]] | None:
    """The saved estimate, or None when there is none, it is damaged, or it is another experiment's."""
    import json
    import math

    try:
        doc = json.loads((rd.path / ESTIMATE_FILE).read_text())
        theta = [float(v) for v in doc["theta"]]
        k = int(doc["k"])
        if doc["experiment"] != experiment:
            return None
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if len(theta) != n_params or not all(math.isfinite(v) for v in theta):
        return None
    return k, theta


def _resume_after_restart(name: str, driver: Any, rd: RunDir, clock: Any, sink: Any) -> None:
    """A loop node that starts after t0 is a restart (``canloop run --restart``).

    The sensor picks up the next sampling instant by itself (``SensorDriver.first_sample``). The controller resumes
    from its last saved estimate (the one it used for its last control frame; re-initialised from the nominal
    model when there is none) with its past marked unknown, so the identifier waits for measured samples
    (``AdaptiveController.resume``). Controller and actuator treat frames of samples before the restart as stale.
    The restart is recorded as an event.
    """
    import math

    k_next = max(0, math.ceil(clock.now() / driver.setup.h - 1e-9))
    detail: dict[str, Any] = {"k_next": k_next}
    driver.resumed = True  # its heartbeat index continues after the last one the dead instance may have sent
    if name == "controller":
        saved = _load_estimate(rd, len(driver.controller.theta), driver.setup.cfg.digest())
        if saved is None:
            driver.controller.resume(None)
            detail["resumed_from"] = "initial estimate (no saved estimate)"
        else:
            driver.controller.resume(saved[1])
            detail.update(resumed_from="last saved estimate", estimate_k=saved[0])
        driver.prime((k_next - 1) % 65536)  # the frame carries k modulo 2^16
    elif name == "actuator":
        driver.receiver.guard.prime("Control", (k_next - 1) % 65536)
    sink.event(name, "restart", clock.now(), detail)


def _build_driver(name, setup, bus, plant, sink, stop, spin_ns):
    from canloop.busconf.codec import FrameCodec
    from canloop.realtime.drivers import ActuatorDriver, ControllerDriver, SensorDriver
    from canloop.realtime.warmup import Rehearsal, rehearsal_on, warm_up

    clock = wallclock.Clock(time.monotonic_ns(), setup.speed, spin_ns, should_stop=stop)  # replaced at start
    # the node's real code path on throwaway objects (imports, first calls, the first design, the loss schedule),
    # so that the run's objects start pristine and its first samples cost what the others cost
    warm_up(name, setup, spin_ns)
    codec = FrameCodec()
    if name == "sensor":
        driver = SensorDriver(setup, clock, bus, plant, sink, stop, codec)
    elif name == "controller":
        driver = ControllerDriver(setup, clock, bus, sink, stop, codec)
    else:
        driver = ActuatorDriver(setup, clock, bus, plant, sink, stop, codec)
    if rehearsal_on():
        # the last sample again on a throwaway twin before each sample (canloop.realtime.warmup.Rehearsal)
        driver.rehearsal = Rehearsal(name, setup)
    return driver


def _run_recorder(rd: RunDir, conf: dict, setup, stop, spin_ns: int, bus_open) -> int:
    import can

    from canloop.realtime import loopback
    from canloop.realtime.drivers import POLL_WALL_S
    from canloop.realtime.recorder import FrameListener, MonitorHeartbeat, RecordAssembler
    from canloop.recording.mcapfile import Recorder

    bus = bus_open()
    server = loopback.MessageServer(loopback.address(rd.path, "recorder"))
    live = None
    notifier: can.Notifier | None = None
    try:
        ready: dict[str, Any] = {"pid": os.getpid(), "bus": _bus_facts(bus)}
        if conf.get("live"):
            from canloop.errors import InputError
            from canloop.recording.live import LiveServer

            try:
                live = LiveServer(conf["live"]["host"], int(conf["live"]["port"]))
            except InputError as err:  # one line in the log, which the launcher quotes
                print(f"recorder: {err}", file=sys.stderr, flush=True)
                return 1
            ready["live"] = {"host": live.host, "port": live.port, "url": live.url}
            live.advertise_recording_channels(NODES)  # all of them before any client connects: see its docstring
        report = wallclock.prepare_process("recorder", conf.get("rt", "auto"), conf.get("affinity", "none"),
                                           conf.get("loop_cpu"))
        rd.mark_ready("recorder", {**ready, "realtime": report.to_json()})
        start = rd.wait_start(stop, timeout_s=float(conf.get("startup_timeout_s", 120.0)), poll_s=START_POLL_S)
        if not start:
            return 0
        clock = wallclock.Clock(start["t0_ns"], setup.speed, spin_ns, should_stop=stop)
        t0_wall_ns = int(start["t0_wall_ns"])
        ready = rd.ready()
        metadata = {
            "config": setup.cfg.to_json(),
            "seed": setup.cfg.seed,
            "model": setup.cfg.model,
            "delay": setup.cfg.delay,
            "speed": setup.speed,
            "runtime": "processes",
            "emulated_cpu": wallclock.emulated_cpu(),
            "run_dir": str(rd.path),
            "bus": conf["bus"],
            "nodes": {node: {"pid": pid, "comm": wallclock.PROCESS_TITLES.get(node)}
                      for node, pid in start.get("pids", {}).items()},
            "realtime": {node: info.get("realtime") for node, info in ready.items()},
            "bus_sockets": {node: info.get("bus") for node, info in ready.items() if info.get("bus")},
            "clock": {"base": "CLOCK_MONOTONIC", "t0_monotonic_ns": int(start["t0_ns"]), "t0_wall_ns": t0_wall_ns,
                      "speed": setup.speed, "experiment_time_s": "(monotonic_ns - t0_monotonic_ns) * speed / 1e9",
                      "log_time_ns": "t0_wall_ns + experiment_time_s * 1e9"},
        }
        if live is not None:
            metadata["live"] = {"url": live.url}
        recorder = Recorder(conf["record"], metadata, t0_ns=t0_wall_ns, default_channel=conf["bus"].get("channel"),
                            live=live)
        assembler = RecordAssembler(recorder)
        assembler.event("recorder", "start", clock.now(), {"pid": os.getpid(), "realtime": report.to_json()})
        cpu_start = time.process_time()
        frames = FrameListener(bus, assembler, clock, t0_wall_ns)
        notifier = can.Notifier(bus, [frames], timeout=POLL_WALL_S)
        heartbeat = MonitorHeartbeat(bus, assembler, clock)
        while not stop:
            for _conn, data in server.poll(0.05):
                assembler.handle(data)
            heartbeat.send()
        # the launcher stops the recorder last: drain what the nodes sent before they exited
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            batch = server.poll(0.02)
            if not batch and not server.conns:
                break
            for _conn, data in batch:
                assembler.handle(data)
        heartbeat.send(final=True)
        notifier.stop()  # its thread ends, then the listener records what is still queued on the bus
        assembler.event("recorder", "stop", clock.now(), {**assembler.counts, "bus_errors": frames.errors,
                                                         "cpu_loop_s": time.process_time() - cpu_start})
        assembler.close()
        return 0
    finally:
        if notifier is not None and not notifier.stopped:
            notifier.stop()
        if live is not None:
            live.close()
        server.close()
        bus.shutdown()
