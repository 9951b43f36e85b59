"""The heartbeat schedule and its supervision (canloop.nodes.heartbeat), on hand-made timelines."""

from __future__ import annotations

import pytest

from canloop.busconf.messages import Heartbeat
from canloop.nodes.heartbeat import HeartbeatConsumer, HeartbeatProducer


def test_producer_sends_one_heartbeat_per_slot_after_its_instant_and_skips_missed_slots():
    p = HeartbeatProducer("Sensor", 1.0)
    sent = []
    # a sensor's moments of freedom: right after each sample (h = 0.33 s), then a 2.5 s stall after t = 4.62
    for t in [k * 0.33 + 0.001 for k in range(15)] + [7.2, 7.5, 8.1]:
        hb = p.due(t, rejected=2)
        if hb is not None:
            sent.append((round(t, 3), hb.state, hb.count))
    assert sent == [(0.001, "BootUp", 0), (1.321, "Operational", 1), (2.311, "Operational", 2),
                    (3.301, "Operational", 3), (4.291, "Operational", 4), (7.2, "Operational", 7),
                    (8.1, "Operational", 8)]  # slots 5 and 6 fell in the stall: skipped, not sent in a burst
    last = p.stopped(8.3, rejected=3)
    assert (last.state, last.count, last.rejected) == ("Stopped", 9, 3)  # the next index, so it is fresh


def test_a_restarted_producer_continues_the_index():
    dead = HeartbeatProducer("Controller", 1.0)
    for t in (0.0, 1.0, 2.0, 3.0, 3.9):
        dead.due(t)
    assert dead.last_index == 3
    restarted = HeartbeatProducer("Controller", 1.0, resumed=True)
    first = restarted.due(3.95)  # still inside slot 3, which the dead instance already used
    assert (first.state, first.count) == ("BootUp", 4)
    assert restarted.due(4.5) is None and restarted.due(5.0).count == 5


def test_consumer_notices_a_silence_once_and_the_recovery():
    c = HeartbeatConsumer(("Sensor", "Controller"), 1.0, start_s=0.0)  # timeout 3 s
    assert c.timeout_s == 3.0
    for j in range(6):
        c.heard(Heartbeat("Sensor", "Operational", j), j + 0.3)
        if j <= 2:
            c.heard(Heartbeat("Controller", "Operational", j), j + 0.2)
    assert c.check(5.1) == []  # controller last heard at 2.2: 2.9 s of silence is within the timeout
    (lost,) = c.check(5.3)
    assert (lost.kind, lost.node, lost.last_s, lost.last_state) == ("lost", "Controller", 2.2, "Operational")
    assert lost.describe(c.timeout_s) == "heartbeat lost: none for 3.10 s after t = 2.20 s (last state Operational)"
    assert c.check(8.2) == [] and c.status()["Controller"]["lost"]  # reported once (the sensor: 2.9 s)
    back = c.heard(Heartbeat("Controller", "BootUp", 10), 9.5)
    assert (back.kind, back.state, back.last_s) == ("recovered", "BootUp", 2.2)
    assert [x.node for x in c.check(9.6)] == ["Sensor"]  # its last heartbeat was at 5.3


def test_consumer_lets_a_stopped_node_go_and_waits_for_a_restarted_one():
    c = HeartbeatConsumer(("Sensor", "Actuator"), 1.0)
    c.heard(Heartbeat("Sensor", "Stopped", 4), 3.9)
    c.heard(Heartbeat("Actuator", "Operational", 4), 4.0)
    c.expect_boot("Actuator", 4.1)  # the launcher restarts it
    c.heard(Heartbeat("Actuator", "Operational", 5), 5.0)  # a late frame of the old instance: not a boot
    assert c.check(20.0) == []  # neither the stopped sensor nor the restarting actuator is lost
    c.heard(Heartbeat("Actuator", "BootUp", 21), 20.5)
    assert [x.node for x in c.check(23.6)] == ["Actuator"]


def test_never_heard_node_is_lost_after_the_timeout_and_bad_periods_refused():
    c = HeartbeatConsumer(("Monitor",), 0.5, start_s=10.0)
    assert c.check(11.4) == []
    (lost,) = c.check(11.6)
    assert lost.last_s is None and "no heartbeat within 1.5 s of t = 10.00 s" in lost.describe(c.timeout_s)
    with pytest.raises(ValueError):
        HeartbeatProducer("Sensor", 0.0)
    with pytest.raises(ValueError):
        HeartbeatConsumer(("Sensor",), float("nan"))


def test_the_timeout_is_three_periods_and_at_least_half_a_second_of_wall_time():
    from canloop.nodes.heartbeat import consumer_timeout_s

    assert consumer_timeout_s(1.0, 1.0) == 3.0 and consumer_timeout_s(1.0, 6.0) == 3.0
    assert consumer_timeout_s(1.0, 10.0) == 5.0 and consumer_timeout_s(1.0, 20.0) == 10.0  # 0.5 s of wall time
