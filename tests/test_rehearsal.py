"""The rehearsal before each sample (issue 26, :class:`canloop.realtime.warmup.Rehearsal`): the controller's and
the actuator's last sample run again on a throwaway twin, so that the next sample's path is in the caches. It must
never change what a node sends or writes, keep nothing of its own on the bus, and a twin that fails is dropped."""

from __future__ import annotations

import math

import pytest

from canloop.busconf.codec import FrameCodec
from canloop.busconf.messages import Control, Measurement
from canloop.config.experiment import ExperimentConfig
from canloop.config.setup import LoopSetup
from canloop.realtime.drivers import ActuatorDriver, ControllerDriver
from canloop.realtime.warmup import (REHEARSAL_LEAD_WALL_S, REHEARSAL_MIN_PERIOD_WALL_S,
                                     REHEARSAL_RECEIVE_SLACK_WALL_S, NullBus, NullPlant, NullSink, Rehearsal,
                                     WarmClock)


class Bus(NullBus):
    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def send(self, msg, timeout=None) -> None:
        self.sent.append((msg.arbitration_id, bytes(msg.data)))


class Plant(NullPlant):
    def __init__(self) -> None:
        self.writes: list[tuple[int, float, float]] = []

    def write(self, k: int, t: float, u: float) -> None:
        self.writes.append((k, t, u))


def _setup(**kw) -> LoopSetup:
    return LoopSetup(ExperimentConfig(delay="rd75", seed=4, duration_s=12.0, **kw))


def _controller_run(setup: LoopSetup, rehearse: bool):
    """A controller driver fed the sensor's Measurement frames of a varying y, with or without a rehearsal
    between them; (frames sent, final theta, the driver)."""
    clock, bus, sensor = WarmClock(0.0), Bus(), FrameCodec()
    driver = ControllerDriver(setup, clock, bus, NullSink(), lambda: False)
    if rehearse:
        driver.rehearsal = Rehearsal("controller", setup)
    for k in range(setup.n):
        if rehearse and k:
            driver.rehearsal.rehearse()
        clock.sleep_until(k * setup.h + 4e-4)
        driver.handle_frame(sensor.encode_payload(Measurement(k, math.sin(0.7 * k) + 0.3 * math.cos(2.1 * k))))
    return bus.sent, list(driver.controller.theta), driver


def test_the_controller_sends_the_same_frames_with_its_rehearsal_and_the_twin_follows_it():
    setup = _setup()
    plain, theta_plain, _ = _controller_run(setup, rehearse=False)
    rehearsed, theta, driver = _controller_run(setup, rehearse=True)
    assert len(plain) == setup.n and rehearsed == plain and theta == theta_plain
    twin = driver.rehearsal.twin
    assert driver.rehearsal.rehearsals == setup.n - 1 and driver.rehearsal.failed is None
    # the twin took every frame but the last, the node's own path one sample behind: its estimate is the node's
    # after sample n - 2, so it ran the same identification and designs
    driver.rehearsal.rehearse()
    assert list(twin.controller.theta) == theta and twin.frames_sent == setup.n
    assert twin.bus is not driver.bus and twin.sink is not driver.sink


def test_the_actuator_writes_the_same_values_at_the_same_instants_with_its_rehearsal():
    setup = _setup()

    def run(rehearse: bool):
        clock, plant, controller = WarmClock(0.0), Plant(), FrameCodec()
        driver = ActuatorDriver(setup, clock, Bus(), plant, NullSink(), lambda: False)
        if rehearse:
            driver.rehearsal = Rehearsal("actuator", setup)
        for k in range(setup.n):
            if rehearse and k:
                driver.rehearsal.rehearse()
            clock.sleep_until(k * setup.h + 1e-3)
            driver.handle_frame(controller.encode_payload(Control(k, 0.25 * math.sin(k))))
            while driver.pending:
                driver.actuate_due()
        return plant.writes, driver

    plain, _ = run(False)
    writes, driver = run(True)
    assert len(plain) == setup.n and writes == plain
    assert driver.rehearsal.rehearsals == setup.n - 1 and driver.rehearsal.twin.actuated == setup.n - 1


def test_the_sensor_sends_the_same_frames_and_its_twin_encodes_each_sample_again():
    from canloop.realtime.drivers import SensorDriver

    setup = _setup()

    class Readings(NullPlant):
        def read(self, k: int, t: float) -> tuple[float, float]:
            return math.sin(0.3 * k), math.sin(0.3 * k)

    def run(rehearse: bool):
        bus = Bus()
        driver = SensorDriver(setup, WarmClock(0.0), bus, Readings(), NullSink(), lambda: False)
        if rehearse:
            driver.rehearsal = Rehearsal("sensor", setup)
            driver.rehearsal.twin.bus = twin_bus = Bus()
        driver.run()
        return bus.sent, (twin_bus.sent if rehearse else None), driver

    plain, _, _ = run(False)
    sent, twin_sent, driver = run(True)
    measurement_id = FrameCodec().encode_payload(Measurement(0, 0.0)).arbitration_id
    measurements = [f for f in plain if f[0] == measurement_id]
    assert sent == plain and len(measurements) == setup.n
    # every sample but the last encoded again by the twin before the next one: the node's Measurement frames
    assert driver.rehearsal.rehearsals == setup.n - 1 and twin_sent == measurements[:-1]


def test_a_twin_that_fails_is_dropped_and_the_node_goes_on():
    setup = _setup()
    rehearsal = Rehearsal("controller", setup)

    def broken(msg):
        raise RuntimeError("twin broke")

    rehearsal.twin.handle_frame = broken
    rehearsal.note(0.0, FrameCodec().encode_payload(Measurement(0, 0.1)))
    rehearsal.rehearse()
    assert rehearsal.failed == "RuntimeError: twin broke" and rehearsal.rehearsals == 0
    driver = ControllerDriver(setup, WarmClock(0.0), Bus(), NullSink(), lambda: False)
    driver.rehearsal = rehearsal
    rehearsal.note(0.1, FrameCodec().encode_payload(Measurement(1, 0.1)))
    assert driver.rehearsal_wait(5) is None  # a failed twin is never rehearsed again


class WallClock(WarmClock):
    """Experiment time at speed 1 for :meth:`rehearsal_wait`'s arithmetic."""


def test_the_rehearsal_comes_its_lead_before_the_instant_and_never_too_near_it():
    setup = _setup()
    clock = WallClock(0.0)
    driver = ControllerDriver(setup, clock, Bus(), NullSink(), lambda: False)
    assert driver.rehearsal_wait(1) is None  # no rehearsal set
    driver.rehearsal = Rehearsal("controller", setup)
    assert driver.rehearsal_wait(1) is None  # nothing handled yet: nothing to rehearse
    driver.rehearsal.note(0.0, FrameCodec().encode_payload(Measurement(0, 0.1)))
    clock.t = 0.05
    # a bus receive waits for it, which may overshoot: aimed the receive's slack earlier; the sensor's clock: exact
    assert driver.rehearsal_wait(1) == pytest.approx(setup.h - 0.05 - REHEARSAL_LEAD_WALL_S
                                                     - REHEARSAL_RECEIVE_SLACK_WALL_S)
    assert driver.rehearsal_wait(1, 0.0) == pytest.approx(setup.h - 0.05 - REHEARSAL_LEAD_WALL_S)
    clock.t = setup.h - 0.4 * REHEARSAL_LEAD_WALL_S  # too near sample 1's instant: skipped, frames forgotten
    assert driver.rehearsal_wait(1) is None and driver.rehearsal.frames == []
    fast = WallClock(0.0)
    fast.speed = setup.h / (0.9 * REHEARSAL_MIN_PERIOD_WALL_S)  # a period shorter than a rehearsal is worth
    driver.clock = fast
    driver.rehearsal.note(0.0, FrameCodec().encode_payload(Measurement(0, 0.1)))
    assert driver.rehearsal_wait(1) is None and driver.rehearsal.frames == []
    with pytest.raises(ValueError, match="plant"):
        Rehearsal("plant", setup)


def test_the_plants_twin_answers_its_requests_again_and_the_plant_is_untouched():
    """The plant process's side (canloop.realtime.plant_process.PlantRehearsal): the same requests answered with
    and without it, and the twin, fed them one sample behind, ends where the plant is."""
    from canloop.realtime.plant_process import PlantRehearsal, PlantState

    setup = _setup()
    cfg = setup.cfg

    def run(rehearse: bool):
        state = PlantState(cfg.plant, cfg.effects, setup.n)
        rehearsal = PlantRehearsal(cfg.plant, cfg.effects, setup.n, setup.h, WallClock(0.0)) if rehearse else None
        replies = []
        for k in range(setup.n):
            if rehearsal is not None:
                rehearsal.rehearse()
            t = k * setup.h
            replies.append(state.read(k, t))
            state.write(k, t + 0.3 * setup.h, 0.5 * math.sin(0.4 * k))
            if rehearsal is not None:
                rehearsal.note(t, True, k, 0.0)
                rehearsal.note(t + 0.3 * setup.h, False, k, 0.5 * math.sin(0.4 * k))
        return replies, state, rehearsal

    plain, plain_state, _ = run(False)
    replies, state, rehearsal = run(True)
    assert replies == plain and state.summary() == plain_state.summary()
    assert rehearsal.rehearsals == setup.n - 1 and rehearsal.next_k == setup.n
    rehearsal.rehearse()
    assert rehearsal.twin.summary() == state.summary() and rehearsal.twin.main.output() == state.main.output()
    fresh = PlantRehearsal(cfg.plant, cfg.effects, setup.n, setup.h, WallClock(0.0))
    assert fresh.wait_s() is None  # nothing handled yet
    fresh.note(0.0, True, 0, 0.0)
    fresh.clock.t = 0.05
    assert fresh.wait_s() == pytest.approx(setup.h - 0.05 - REHEARSAL_LEAD_WALL_S - REHEARSAL_RECEIVE_SLACK_WALL_S)
    fresh.clock.t = setup.h - 0.4 * REHEARSAL_LEAD_WALL_S
    assert fresh.wait_s() is None and fresh.requests == []
