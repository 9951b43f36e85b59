"""Shared test configuration.

In the test guest of scripts/vcan-vm.sh (``CANLOOP_IN_VCANVM`` set) vcan0, candump and cantools are there by
construction, so a SocketCAN test that skips has not run: it is reported as a failure there, with its reason, so
that CI cannot pass with the SocketCAN path untested.
"""

from __future__ import annotations

import os

import pytest


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if report.skipped and os.environ.get("CANLOOP_IN_VCANVM") and item.get_closest_marker("socketcan"):
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        report.outcome = "failed"
        report.longrepr = f"skipped in the SocketCAN test guest, where it must run: {reason}"
