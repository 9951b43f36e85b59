"""The shared fixtures can fail: a test that leaves a python-can bus open errors (conftest.buses_shut_down), run
here on deliberately leaky tests in a pytest of their own (pytester) with this folder's conftest."""

from __future__ import annotations

from pathlib import Path

CONFTEST = Path(__file__).with_name("conftest.py")

LEAKY_TESTS = '''
import gc

import can


def test_shuts_its_bus_down():
    with can.Bus(interface="virtual", channel="tidy", receive_own_messages=False):
        pass


def test_leaves_a_bus_open():
    bus = can.Bus(interface="virtual", channel="left-open")
    bus.send(can.Message(arbitration_id=0x110))


def test_drops_a_bus_for_the_garbage_collector():
    bus = can.Bus(interface="virtual", channel="dropped")
    del bus
    gc.collect()


def test_fails_and_leaks():
    can.Bus(interface="virtual", channel="failed")
    assert 1 == 2


def test_leaks_nothing_after_the_leaky_ones():
    from can.interfaces import virtual

    assert virtual.channels == {}  # every bus the tests before left open was shut down by the fixture
'''


def test_a_test_that_leaves_a_bus_open_errors_and_names_it(pytester):
    pytester.makeconftest(CONFTEST.read_text())
    pytester.makepyfile(test_leaky=LEAKY_TESTS)
    result = pytester.runpytest_subprocess("-p", "no:cacheprovider", "-rE")
    result.assert_outcomes(passed=4, failed=1, errors=3)
    errors = [line for line in result.outlines if line.startswith("ERROR ")]
    assert [line.split(" - ")[0] for line in errors] == [
        "ERROR test_leaky.py::test_leaves_a_bus_open",
        "ERROR test_leaky.py::test_drops_a_bus_for_the_garbage_collector",
        "ERROR test_leaky.py::test_fails_and_leaks",
    ]
    result.stdout.fnmatch_lines([
        "*ERROR at teardown of test_leaves_a_bus_open*",
        "left 1 python-can bus(es) open: VirtualBus 'Virtual bus channel left-open' opened at test_leaky.py:12",
        "*ERROR at teardown of test_drops_a_bus_for_the_garbage_collector*",
        "left 1 python-can bus(es) open: VirtualBus 'Virtual bus channel dropped' opened at test_leaky.py:17",
        "*ERROR at teardown of test_fails_and_leaks*",
        "left 1 python-can bus(es) open: VirtualBus 'Virtual bus channel failed' opened at test_leaky.py:23",
    ])
