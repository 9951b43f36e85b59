"""The whole wall-clock loop in one process on python-can's virtual bus (canloop.realtime.inprocess): the same
node objects as the simulation, driven by the real clock, recorded to MCAP and read back.

Also the pieces that loop is made of and that a wrong implementation would get visibly wrong: the plant process's
exact integration under reordered requests, the recorder's merging of a sample's parts onto the sensor's
measured sampling instant, and the experiment clock's arithmetic.
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from canloop.realtime import clock as wallclock
from canloop.config.experiment import ExperimentConfig, ise_sampled
from canloop.plant.integrator import PlantIntegrator
from canloop.plant.model import paper_plant
from canloop.realtime.plant_process import PlantState
from harness import plant_output_at


@pytest.fixture(scope="module")
def inprocess_run(tmp_path_factory):
    from canloop.realtime.inprocess import run_inprocess
    from canloop.recording.mcapfile import read_recording
    from canloop.sim.loop import simulate

    cfg = ExperimentConfig(model=2, delay="rd100", seed=3)
    path = tmp_path_factory.mktemp("inprocess") / "loop.mcap"
    run = run_inprocess(cfg, speed=10.0, record=path)
    return cfg, run, read_recording(path), simulate(cfg)


def test_every_sample_is_measured_controlled_and_actuated(inprocess_run):
    cfg, run, rec, _ = inprocess_run
    assert run.errors == {}
    n = cfg.n_samples
    assert n == 122  # 40 s / 0.33 s, k = 0 .. 121
    assert [s["k"] for s in rec.samples] == list(range(n))
    for s in rec.samples:
        assert s["y"] is not None and s["u"] is not None and s["theta"] is not None, s["k"]
        assert s["t_actuation_s"] is not None, f"sample {s['k']} never actuated"
    # one Measurement and one Control frame per sample, heard by the recorder on the bus itself
    by_id = Counter(f["id"] for f in rec.frames)
    assert by_id[0x110] == n and by_id[0x100] == n
    # and each node's heartbeats (no recorder process here, so no Monitor): one per second of experiment time
    assert set(by_id) == {0x100, 0x110, 0x701, 0x702, 0x703}
    for node_id in (0x701, 0x702, 0x703):
        beats = heartbeats(rec, node_id)
        indices = [j for j, _, _ in beats]
        # strictly increasing (a slot the GIL made a node miss is skipped, never sent twice or out of order)
        assert indices[0] == 0 and all(b > a for a, b in zip(indices, indices[1:])), hex(node_id)
        assert beats[0][1] == "BootUp" and beats[-1][1] == "Stopped"
        assert {state for _, state, _ in beats[1:-1]} == {"Operational"}
        assert indices[-1] >= 40 and len(beats) >= 30  # slots 0 .. 39 s at least, then Stopped
        # each sent at or after its slot (j s of experiment time) and before the next one
        for j, state, t in beats[:-1]:
            assert j <= t < j + 1, (hex(node_id), j, t)
    assert run.plant["reads"] == n and run.plant["writes"] == n


def heartbeats(rec, frame_id):
    """(index j, state, experiment time) of one node's recorded heartbeats, decoded by cantools directly."""
    import base64

    import cantools

    from canloop.busconf.codec import DBC_PATH

    db = cantools.database.load_file(str(DBC_PATH))
    out = []
    for f in rec.frames:
        if f["id"] == frame_id:
            signals = db.decode_message(frame_id, base64.b64decode(f["data"]))
            out.append((signals["count"], str(signals["state"]), f["t_s"]))
    return out


def test_injected_sequence_is_the_simulations_and_never_applied_early(inprocess_run):
    cfg, _, rec, trace = inprocess_run
    tau = np.array([s["tau_injected_s"] for s in rec.samples])
    assert np.array_equal(tau, trace.tau_injected)  # same sequence from the same seed, to the bit
    for s in rec.samples:
        due = s["k"] * cfg.h + s["tau_injected_s"]
        # the actuator sleeps to an absolute deadline: never before t_k + tau_k (the deadline is rounded to
        # the nanosecond of wall time: 10 ns of experiment time at speed 10)
        assert s["t_actuation_s"] >= due - 1e-8, s["k"]
        if not s["overrun"]:
            # and the sampling instant it is measured from is the sensor's, never before k h either
            assert s["t_sample_s"] >= s["k"] * cfg.h - 1e-8


def test_sampling_instants_follow_the_absolute_schedule(inprocess_run):
    cfg, _, rec, _ = inprocess_run
    t = np.array([s["t_sample_s"] for s in rec.samples])
    late = t - np.arange(t.size) * cfg.h
    assert np.all(late >= -1e-8)
    # no drift: on an absolute schedule (t_k = t0 + k h) a late wake-up does not delay the next sample, so the
    # lateness goes down again; an accumulated schedule (t_(k+1) = t_k + h) adds every wake-up latency and its
    # lateness never decreases. How late the wake-ups are is the timing benchmark's figure, not a bound here.
    assert np.any(np.diff(late) < 0)
    assert np.sum(np.diff(late) < 0) >= t.size // 10


def test_the_controller_is_the_same_object_as_the_simulations_whatever_the_timing(inprocess_run):
    """The wall clock decides what the plant saw, not what the controller computes from it: a fresh controller
    built by LoopSetup, fed the measurements the run recorded in their order, reproduces every recorded u and
    theta to the bit. (How close the emulation's ISE comes to the simulation's depends on the machine's load:
    `canloop compare` and benchmarks/bench_timing.py report it.)"""
    from canloop.busconf.messages import Measurement
    from canloop.config.setup import LoopSetup

    cfg, _, rec, trace = inprocess_run
    controller = LoopSetup(cfg).controller()
    measured = [s for s in rec.samples if s["y"] is not None]  # what reached the controller, in order
    assert len(measured) >= 10  # how many arrived is test_every_sample_...'s business; here: what it computed
    for s in measured:
        c = controller.on_measurement(Measurement(s["k"], s["y"]))
        assert c is not None and c.u == s["u"], s["k"]
        assert list(controller.theta) == s["theta"], s["k"]
    # and the recorded running ISE is the one of the recorded signals, over the paper's window
    r = np.array([s["r"] for s in measured])
    y = np.array([s["y"] for s in measured])
    ise = ise_sampled(np.array([s["k"] for s in measured]) * cfg.h, r - y, cfg.h, cfg.ise_window_s)
    assert measured[-1]["ise"] == pytest.approx(ise, rel=1e-9)


def test_compare_reports_the_inprocess_run_against_the_simulation(inprocess_run):
    from canloop.analysis.compare import compare_recording

    cfg, _, rec, trace = inprocess_run
    doc = compare_recording(rec)
    assert doc["samples"] == doc["samples_recorded"] == 122
    assert doc["summary"]["tau_injected"]["max_abs"] == 0.0
    rows = doc["per_sample"]
    # each side against an expectation from outside the code under test: the ISE of each is h sum (r - y)^2 over
    # the window, by hand from the y compare shows; the simulation's y is scipy's integration of G(s) under its u
    t = np.array([r_["t_s"] for r_ in rows])
    window = (t >= cfg.ise_window_s[0] - 1e-9) & (t <= cfg.ise_window_s[1] + 1e-9)
    r = np.array([cfg.reference(tk) for tk in t])
    for side in ("emulation", "simulation"):
        y = np.array([r_[f"y_{side}"] for r_ in rows], float)
        if side == "emulation":
            if not np.all(np.isfinite(y)):
                continue  # a sample the run lost (the wall clock's business: test_every_sample_is_measured_...)
            # the window holds the samples whose measured sampling instant is in it
            t_k = np.array([r_["t_sample_emulation_s"] for r_ in rows], float)
            window = (t_k >= cfg.ise_window_s[0] - 1e-9) & (t_k <= cfg.ise_window_s[1] + 1e-9)
        assert doc["ise"][side] == pytest.approx(cfg.h * np.sum((r[window] - y[window]) ** 2), rel=1e-9), side
    # (the simulation at the recording's own instants: sampled when the sensor sampled, written when u was written)
    u_sim = np.array([r_["u_simulation"] for r_ in rows], np.float32)
    t_read = np.array([r_["t_s"] if r_["t_sample_emulation_s"] is None else r_["t_sample_emulation_s"] for r_ in rows])
    t_act_sim = np.array([np.nan if r_["t_actuation_simulation_s"] is None else r_["t_actuation_simulation_s"]
                          for r_ in rows])
    assert np.abs(plant_output_at(t_read, t_act_sim, u_sim) - [r_["y_simulation"] for r_ in rows]).max() < 1e-6
    assert doc["summary"]["u"]["max_abs"] == pytest.approx(
        max(abs(s["u"] - r_["u_simulation"]) for s, r_ in zip(rec.samples, rows) if s["u"] is not None))


def test_recorded_output_is_what_the_plant_does_with_the_recorded_inputs(inprocess_run):
    """Outside the code under test: scipy integrates G(s) with each recorded u (float32, as the Control frame
    carries it) from its recorded actuation instant, and reads it at each recorded sampling instant; the recorded y
    (float32, as the Measurement frame carries it) is that. Whatever the wall clock did, the plant process
    integrated exactly the inputs the actuator wrote when it wrote them. (A read answered before a write for an
    earlier instant arrived did not see that write; the plant counts each one, and only those may differ.)"""
    _, run, rec, _ = inprocess_run
    measured = [s for s in rec.samples if s["y"] is not None and s["t_sample_s"] is not None]
    written = [s for s in rec.samples if s["u"] is not None and s["t_actuation_s"] is not None]
    assert len(measured) > 20 and len(written) > 20  # how many the run got is the wall clock's business
    y = plant_output_at([s["t_sample_s"] for s in measured], [s["t_actuation_s"] for s in written],
                        np.array([s["u"] for s in written], np.float32))
    off = np.abs(y - [s["y"] for s in measured]) > 1e-6  # the recorded y is float32
    events = run.plant["events"]
    assert off.sum() <= events.get("read_before_input", 0) + events.get("read_reordered", 0), (off.sum(), events)


# --- the plant process's logic ------------------------------------------------------------------------------


def _direct(events, t_end):
    """Reference: a PlantIntegrator driven in time order by (t, u) input changes, read at t_end."""
    p = PlantIntegrator(paper_plant())
    for t, u in sorted(events):
        p.apply_at(t, u)
    p.advance_to(t_end)
    return p.output()


def test_plant_state_reads_do_not_move_the_trajectory():
    state = PlantState(paper_plant())
    state.write(0, 0.1, 1.0)
    for t in (0.2, 0.25, 0.3):
        y, y_true = state.read(0, t)
        assert y == y_true == pytest.approx(_direct([(0.1, 1.0)], t), abs=1e-13)
    state.write(1, 0.4, -0.5)
    assert state.read(1, 0.9)[1] == pytest.approx(_direct([(0.1, 1.0), (0.4, -0.5)], 0.9), abs=1e-13)
    assert dict(state.events) == {}


def test_plant_state_write_overtaken_by_a_read_keeps_the_trajectory_exact():
    state = PlantState(paper_plant())
    state.write(0, 0.1, 1.0)
    y_early = state.read(1, 0.5)[1]  # served before the write at 0.45 arrived
    assert y_early == pytest.approx(_direct([(0.1, 1.0)], 0.5), abs=1e-13)
    state.write(1, 0.45, 2.0)  # arrives late: applied at its own instant, not at the read's
    assert state.events["read_before_input"] == 1
    assert state.max_read_before_input_s == pytest.approx(0.05)
    exact = _direct([(0.1, 1.0), (0.45, 2.0)], 1.0)
    assert state.read(2, 1.0)[1] == pytest.approx(exact, abs=1e-13)
    # had the write been clamped to the read instant, the output would differ measurably
    assert abs(_direct([(0.1, 1.0), (0.5, 2.0)], 1.0) - exact) > 1e-3


def test_plant_state_read_before_the_last_write_uses_the_state_before_it():
    state = PlantState(paper_plant())
    state.write(0, 0.1, 1.0)
    state.write(1, 0.6, -1.0)
    y = state.read(1, 0.5)[1]  # the sensor's request for 0.5 arrived after the actuator's for 0.6
    assert y == pytest.approx(_direct([(0.1, 1.0)], 0.5), abs=1e-13)
    assert dict(state.events) == {}


def test_plant_state_applies_the_true_plant_effects_like_the_simulation():
    from canloop.plant.effects import PlantEffects

    fx = PlantEffects(gain_ratio=0.5, saturation_limit=1.0, sensor_bias=0.1, noise_std=0.01, seed=4)
    state = PlantState(paper_plant(), fx, n_samples=5)
    noise = fx.rng().standard_normal(5)  # the simulation's draws, in its order
    state.write(0, 0.0, 3.0)  # saturated to 1, halved
    y, y_true = state.read(2, 0.66)
    assert y_true == pytest.approx(_direct([(0.0, 0.5)], 0.66), abs=1e-13)
    assert y == pytest.approx(y_true + 0.1 + 0.01 * noise[2], abs=1e-13)


# --- the recorder's assembly of a sample --------------------------------------------------------------------


def test_assembler_writes_every_part_with_the_sensors_sampling_instant():
    from canloop.realtime.recorder import MemoryBackend, RecordAssembler

    backend = MemoryBackend()
    asm = RecordAssembler(backend)
    # the controller's part arrives before the sensor's (two connections, either order)
    asm.sample({"k": 4, "t_sample_s": 1.32, "u": 0.5, "node": "controller"})
    assert 4 not in backend.samples  # held until the measured instant is known
    asm.sample({"k": 4, "t_sample_s": 1.3200412, "y": 0.25, "node": "sensor"})
    asm.sample({"k": 4, "t_sample_s": 1.32, "t_actuation_s": 1.40, "tau_injected_s": 0.08, "node": "actuator"})
    assert backend.samples[4] == {"k": 4, "t_sample_s": 1.3200412, "u": 0.5, "y": 0.25, "t_actuation_s": 1.40,
                                  "tau_injected_s": 0.08}
    # a sample whose sensor part never comes is still written, at close, with its nominal instant
    asm.sample({"k": 5, "t_sample_s": 1.65, "u": 0.1, "node": "controller"})
    asm.close()
    assert backend.samples[5]["t_sample_s"] == 1.65


# --- the clock ----------------------------------------------------------------------------------------------


def test_clock_speed_scales_experiment_time():
    clock = wallclock.Clock(t0_ns=5_000_000_000, speed=4.0)
    assert clock.experiment_time(5_000_000_000 + 250_000_000) == pytest.approx(1.0)  # 0.25 s wall = 1 s
    assert clock.monotonic_ns(0.33) == 5_000_000_000 + 82_500_000  # h / 4 of wall time
    assert clock.experiment_time(clock.monotonic_ns(12.345)) == pytest.approx(12.345, abs=1e-9)


def test_sleep_until_never_returns_before_its_deadline():
    import time

    start = time.monotonic_ns()
    for i in range(1, 6):
        deadline = start + i * 2_000_000
        assert wallclock.sleep_until_ns(deadline) >= deadline
    past = time.monotonic_ns() - 1_000_000
    before = time.monotonic_ns()
    assert wallclock.sleep_until_ns(past) - before < 1_000_000  # a passed deadline returns at once


def test_cpu_list_and_affinity_policy():
    assert wallclock.parse_cpu_list("0,2-3") == [0, 2, 3]
    with pytest.raises(ValueError):
        wallclock.parse_cpu_list("a-b")
    assert wallclock.affinity_for("sensor", "none") is None
    cpus = sorted(__import__("os").sched_getaffinity(0))
    if len(cpus) >= 2:
        loop = {tuple(wallclock.affinity_for(n, "auto")) for n in ("plant", "sensor", "controller", "actuator")}
        assert loop == {(cpus[-1],)}  # the whole chain on one CPU
        assert cpus[-1] not in wallclock.affinity_for("recorder", "auto")


# --- the actuator driver's watchdog (issue 5's rule, shared with the simulation) ----------------------------


class ScheduledBus:
    """A bus that delivers given frames at given experiment times (and nothing else)."""

    def __init__(self, clock, schedule):
        self.clock = clock
        self.schedule = sorted(schedule, key=lambda item: item[0])
        self.delivered = []  # experiment time each frame was handed over

    def _deliver(self):
        if self.schedule and self.clock.now() >= self.schedule[0][0]:
            self.delivered.append(self.clock.now())
            return self.schedule.pop(0)[1]
        return None

    def recv(self, timeout):
        import time

        msg = self._deliver()
        if msg is not None or timeout == 0:
            return msg
        wait = timeout
        if self.schedule:
            wait = min(timeout, max(0.0, self.clock.wall_seconds_until(self.schedule[0][0])))
        time.sleep(wait)
        return self._deliver()

    def send(self, msg):
        raise AssertionError("the actuator sends nothing")


class RecordingPlant:
    def __init__(self):
        self.writes = []

    def read(self, k, t):
        raise AssertionError("the actuator does not read")

    def write(self, k, t, u):
        self.writes.append((k, t, u))


def test_actuator_driver_trips_its_watchdog_and_recovers():
    import time

    from canloop.busconf.codec import FrameCodec
    from canloop.nodes.actuator import WatchdogSettings
    from canloop.busconf.messages import Control
    from canloop.realtime.drivers import ActuatorDriver
    from canloop.realtime.recorder import MemoryBackend
    from canloop.config.setup import LoopSetup

    cfg = ExperimentConfig(delay="const:0.1", duration_s=4.0,
                           watchdog=WatchdogSettings(periods=2, action="safe", safe_value=-0.25))
    setup = LoopSetup(cfg, speed=20.0)
    codec = FrameCodec()
    h = cfg.h
    # control frames for k = 0..3 (2 ms after each sampling instant), then an outage, then k = 9..12 again
    schedule = [(k * h + 0.002, codec.encode_payload(Control(k, 0.1 * (k + 1)))) for k in (0, 1, 2, 3, 9, 10, 11, 12)]
    plant, sink = RecordingPlant(), MemoryBackend()
    clock = wallclock.Clock(time.monotonic_ns(), 20.0)
    bus = ScheduledBus(clock, schedule)
    driver = ActuatorDriver(setup, clock, bus, plant, sink, lambda: False, codec)
    clock.t0_ns = time.monotonic_ns() + 50_000_000  # t = 0 in 50 ms of wall time, once everything is built
    driver.run()
    trips = [e["t_s"] for e in sink.events if e["kind"] == "watchdog_trip"]
    assert len(trips) == 1 and {e["node"] for e in sink.events} == {"actuator"}
    # deadline = last valid arrival (k = 3) + (2 + 0.5) h; the trip is at it (never before), and before the
    # stream returns (how soon after the deadline is timing, measured by benchmarks/bench_timing.py)
    deadline = bus.delivered[3] + 2.5 * h
    assert deadline - 1e-8 <= trips[0] < bus.delivered[4]
    safe_writes = [w for w in plant.writes if w[2] == -0.25]
    assert len(safe_writes) == 1 and safe_writes[0][1] == pytest.approx(trips[0], abs=1e-6)
    assert any(e["kind"] == "watchdog_recover" for e in sink.events)
    applied = [w[0] for w in plant.writes if w[0] >= 0]
    assert applied == [0, 1, 2, 3, 9, 10, 11, 12]  # after recovery the stream is applied again
    for k, t, _u in plant.writes:
        if k >= 0:
            assert t >= k * h + 0.1 - 1e-8  # at t_k + tau_k (const 0.1 s), never before


def test_actuator_driver_writes_the_controllers_substitute_when_it_trips():
    """The process actuator keeps the newest Substitute frame, bridges the first missed control frame with its u_next
    and writes its u at the trip (the simulation's rule)."""
    import time

    from canloop.busconf.codec import FrameCodec
    from canloop.busconf.messages import Control, Substitute
    from canloop.nodes.actuator import WatchdogSettings
    from canloop.realtime.drivers import ActuatorDriver
    from canloop.realtime.recorder import MemoryBackend
    from canloop.config.setup import LoopSetup

    cfg = ExperimentConfig(delay="const:0.1", duration_s=4.0, watchdog=WatchdogSettings(periods=2, action="substitute"))
    setup = LoopSetup(cfg, speed=20.0)
    codec = FrameCodec()
    h = cfg.h
    schedule = []
    for k in (0, 1, 2, 3, 9, 10, 11, 12):
        schedule.append((k * h + 0.002, codec.encode_payload(Control(k, 0.1 * (k + 1)), counter=k % 16)))
        schedule.append((k * h + 0.0025, codec.encode_payload(Substitute(k, -0.5 - 0.125 * k, 0.25 + 0.125 * k),
                                                              counter=k % 16)))
    plant, sink = RecordingPlant(), MemoryBackend()
    clock = wallclock.Clock(time.monotonic_ns(), 20.0)
    driver = ActuatorDriver(setup, clock, ScheduledBus(clock, schedule), plant, sink, lambda: False, codec)
    clock.t0_ns = time.monotonic_ns() + 50_000_000
    driver.run()
    trips = [e for e in sink.events if e["kind"] == "watchdog_trip"]
    assert len(trips) == 1 and trips[0]["detail"]["action"] == "substitute"
    bridged = [e for e in sink.events if e["kind"] == "bridged"]
    assert len(bridged) == 1 and bridged[0]["detail"]["k"] == 4 and bridged[0]["t_s"] < trips[0]["t_s"]
    # Control(4) missed: u(4|3) stands in for it; then the trip writes the substitute of k = 3, the last before
    assert [w[2] for w in plant.writes if w[0] == -1] == [0.25 + 0.125 * 3, -0.5 - 0.125 * 3]
    assert [w[0] for w in plant.writes if w[0] >= 0] == [0, 1, 2, 3, 9, 10, 11, 12]


class _StepClock:
    """Experiment time that moves only when the driver waits (a receive timeout) or sleeps: deterministic."""

    spin_ns = 200_000

    def __init__(self) -> None:
        self.t = 0.0
        self.sleeps: list[tuple[float, float]] = []  # (instant asked for, how far ahead it was asked)

    def now(self) -> float:
        return self.t

    def wall_seconds_until(self, t: float) -> float:
        return t - self.t

    def sleep_until(self, t: float) -> float:
        self.sleeps.append((t, t - self.t))
        self.t = max(self.t, t)
        return self.t


class _StepBus:
    def __init__(self, clock: _StepClock, frames: list) -> None:
        self.clock, self.frames = clock, list(frames)

    def send(self, msg, timeout=None) -> None:
        pass

    def recv(self, timeout=None):
        if self.frames:
            return self.frames.pop(0)
        self.clock.t += timeout or 0.0
        return None


class _Sink:
    def __init__(self) -> None:
        self.records: list[tuple] = []

    def sample(self, part) -> None:
        self.records.append(("sample", part.get("k"), part.get("t_actuation_s")))

    def event(self, node, kind, t_s, detail=None) -> None:
        self.records.append(("event", kind, t_s, detail))


def _actuator(delay: str, frames_at: list[float]):
    from canloop.busconf.codec import FrameCodec
    from canloop.busconf.messages import Control
    from canloop.config.setup import LoopSetup
    from canloop.realtime.drivers import ActuatorDriver

    class Plant:  # logs its writes among the records, to see what came first
        def write(self, k, t, u):
            sink.records.append(("write", k, t))

    setup = LoopSetup(ExperimentConfig(delay=delay, seed=3, duration_s=1.0), 1.0)
    clock, sink, codec = _StepClock(), _Sink(), FrameCodec()
    bus = _StepBus(clock, [codec.encode_payload(Control(k, 0.1 * (k + 1))) for k in range(len(frames_at))])
    driver = ActuatorDriver(setup, clock, bus, Plant(), sink, lambda: driver.actuated >= len(frames_at))
    return setup, clock, sink, driver


def test_the_actuator_leaves_its_receive_wait_before_the_spin_tail_of_an_actuation():
    """Issue 26: the on-time actuations 0.1-0.15 ms late were the Python path from the receive wait to the sleep
    (cold after the 0.1-0.3 s between actuations) falling inside the 0.2 ms spin tail. The actuator now leaves the
    wait ACTUATION_WAKE_AHEAD_WALL_S before the tail, and the sleep to the instant is asked that far ahead."""
    from canloop.realtime.drivers import ACTUATION_WAKE_AHEAD_WALL_S

    setup, clock, sink, driver = _actuator("const:0.05", [0.0])
    driver.run()
    (instant, ahead), = [s for s in clock.sleeps if s[0] == pytest.approx(setup.taus[0])]
    assert ahead == pytest.approx(ACTUATION_WAKE_AHEAD_WALL_S + clock.spin_ns / 1e9, abs=1e-12)
    assert ("sample", 0, pytest.approx(0.05)) in sink.records


def test_an_overrun_is_recorded_after_its_write_with_its_arrival_instant():
    """The overrun's event is recorded once u(k) is written (its record's send is not on the late sample's path),
    stamped with the frame's arrival and how late it was, as before."""
    setup, clock, sink, driver = _actuator("ref", [0.0])
    clock.t = 0.002  # the frame arrives 2 ms after its instant t_0 + tau_0 = 0
    driver.run()
    kinds = [r[0] if r[0] == "write" else r[1] for r in sink.records if r[0] == "write" or r[1] == "overrun"]
    assert kinds == ["write", "overrun"]
    event = next(r for r in sink.records if r[0] == "event" and r[1] == "overrun")
    assert event[2] == pytest.approx(0.002) and event[3]["late_by_s"] == pytest.approx(0.002)


def test_an_overrun_is_written_by_the_frame_itself_and_its_gap_recorded_after_at_its_arrival():
    """An overrun (its frame after t_k + tau_k) is written while the frame is handled, not after a turn of the run
    loop (issue 26: the loop's own delay); the events its frame counted (here a sequence gap: Control 2 after
    Control 0) are recorded after the write, stamped with the frame's arrival as before."""
    from canloop.busconf.codec import FrameCodec
    from canloop.busconf.messages import Control

    setup, clock, sink, driver = _actuator("ref", [0.0])
    codec = FrameCodec()
    clock.t = 0.002
    driver.handle_frame(codec.encode_payload(Control(0, 0.1)))  # 2 ms after t_0 + tau_0: an overrun
    assert ("write", 0, pytest.approx(0.002)) in sink.records and not driver.pending
    clock.t = 2 * setup.h + 0.003
    driver.handle_frame(codec.encode_payload(Control(2, 0.3)))  # another overrun, after a gap of one sample
    writes = [r for r in sink.records if r[0] == "write"]
    assert writes[-1] == ("write", 2, pytest.approx(2 * setup.h + 0.003))
    gap = [r for r in sink.records if r[0] == "event" and r[1] == "sequence_gap"]
    assert len(gap) == 1 and gap[0][2] == pytest.approx(2 * setup.h + 0.003) and gap[0][3] == {"count": 1, "k": 2}
    assert sink.records.index(gap[0]) > sink.records.index(writes[-1])
