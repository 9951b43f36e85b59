"""The whole wall-clock loop in one process: the same drivers on python-can's ``virtual`` bus, one thread each.

The sensor, controller and actuator drivers of :mod:`canloop.realtime.drivers` run in three threads on their own
``virtual`` buses of one private channel, the plant is a :class:`~canloop.realtime.plant_process.PlantState` behind a
lock (the same class the plant process serves), the drivers record straight into the same
:class:`~canloop.realtime.recorder.RecordAssembler` (a :class:`~canloop.recording.sink.RecordSink`), which the
recorder's :class:`~canloop.realtime.recorder.FrameListener` under a ``can.Notifier`` feeds with the frames of a
fourth bus, into an MCAP file (:class:`canloop.recording.mcapfile.Recorder`) or into memory. Only the
transport differs from the five-process run, so this is what the tests use to check the loop's behaviour
without starting processes. The GIL serialises the threads, so timing is coarser than with processes: use a
moderate speed factor.
"""

from __future__ import annotations

import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from canloop.realtime import clock as wallclock


class LockedPlant:
    """A :class:`PlantState` shared by the sensor and actuator threads."""

    def __init__(self, state: Any):
        self.state = state
        self._lock = threading.Lock()

    def read(self, k: int, t: float) -> tuple[float, float]:
        with self._lock:
            return self.state.read(k, t)

    def write(self, k: int, t: float, u: float) -> None:
        with self._lock:
            self.state.write(k, t, u)


@dataclass
class InprocessRun:
    setup: Any
    samples: dict[int, dict[str, Any]]  # merged records per k (empty when recorded to a file)
    events: list[dict[str, Any]]
    summaries: dict[str, dict[str, Any]]
    plant: dict[str, Any]
    frames: int
    record: Path | None = None
    errors: dict[str, str] = field(default_factory=dict)
    wall_s: float = 0.0


def run_inprocess(cfg: Any, speed: float = 10.0, record: str | Path | None = None, *,
                  spin_ns: int = wallclock.DEFAULT_SPIN_NS, start_lead_s: float = 1.0,
                  timeout_s: float | None = None) -> InprocessRun:
    """Run one experiment (an :class:`~canloop.config.experiment.ExperimentConfig`) in threads at ``speed``."""

    import can

    from canloop.busconf.config import load_bus_config
    from canloop.busconf.busio import open_bus
    from canloop.realtime.drivers import POLL_WALL_S, ActuatorDriver, ControllerDriver, SensorDriver
    from canloop.config.setup import LoopSetup
    from canloop.realtime.recorder import FrameListener, MemoryBackend, RecordAssembler
    from canloop.realtime.plant_process import PlantState

    setup = LoopSetup(cfg, speed)
    channel = f"canloop-inprocess-{uuid.uuid4().hex[:8]}"
    bus_config = load_bus_config(f"virtual:{channel}", environ={})
    buses = {name: open_bus(bus_config) for name in ("sensor", "controller", "actuator", "recorder")}
    plant = LockedPlant(PlantState(cfg.plant, cfg.effects, setup.n))
    stop_event = threading.Event()
    should_stop = stop_event.is_set

    # the node objects are built (and their first-call imports done) before t0 is chosen, so that a slow start-up
    # on a loaded machine cannot eat into the lead and make the loop start late
    placeholder = wallclock.Clock(time.monotonic_ns(), speed, spin_ns, should_stop=should_stop)
    assembler = RecordAssembler(MemoryBackend())  # its backend is chosen below, once t0 is known
    drivers = {
        "sensor": SensorDriver(setup, placeholder, buses["sensor"], plant, assembler, should_stop),
        "controller": ControllerDriver(setup, placeholder, buses["controller"], assembler, should_stop),
        "actuator": ActuatorDriver(setup, placeholder, buses["actuator"], plant, assembler, should_stop),
    }
    t0_ns = time.monotonic_ns() + int(start_lead_s * 1e9)
    t0_wall_ns = time.time_ns() + (t0_ns - time.monotonic_ns())
    clock = wallclock.Clock(t0_ns, speed, spin_ns, should_stop=should_stop)
    if record is not None:
        from canloop.recording.mcapfile import Recorder

        assembler.backend = Recorder(record, {"config": setup.cfg.to_json(), "seed": cfg.seed, "model": cfg.model,
                                              "delay": cfg.delay, "speed": speed, "runtime": "inprocess",
                                              "bus": {"interface": "virtual", "channel": channel, "options": {}}},
                                     t0_ns=t0_wall_ns, default_channel=channel)
    backend = assembler.backend
    for driver in drivers.values():
        driver.clock = clock
    errors: dict[str, str] = {}

    def body(name: str) -> None:
        try:
            drivers[name].run()
        except Exception as err:  # reported in the result; the others are stopped
            errors[name] = f"{type(err).__name__}: {err}"
            stop_event.set()

    frames = FrameListener(buses["recorder"], assembler, clock, t0_wall_ns)
    notifier = can.Notifier(buses["recorder"], [frames], timeout=POLL_WALL_S)
    threads = [threading.Thread(target=body, args=(name,), name=f"canloop-{name}", daemon=True) for name in drivers]
    started = time.monotonic()
    for thread in threads:
        thread.start()
    limit = timeout_s if timeout_s is not None else start_lead_s + setup.end_s / speed + 10.0
    for thread in threads:
        thread.join(max(0.0, started + limit - time.monotonic()))
    if any(thread.is_alive() for thread in threads):
        errors["runtime"] = f"threads still running after {limit:.1f} s"
        stop_event.set()
        for thread in threads:
            thread.join(2.0)
    notifier.stop()  # its thread ends, then the listener records what is still queued on the bus
    summaries = {name: driver.summary() for name, driver in drivers.items()}
    for name, summary in summaries.items():
        assembler.event(name, "stop", clock.now(), summary)
    assembler.close()
    for bus in buses.values():
        bus.shutdown()
    return InprocessRun(
        setup=setup,
        samples=getattr(backend, "samples", {}),
        events=getattr(backend, "events", []),
        summaries=summaries,
        plant=plant.state.summary(),
        frames=assembler.counts["frames"],
        record=None if record is None else Path(record),
        errors=errors,
        wall_s=time.monotonic() - started,
    )
