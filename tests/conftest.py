"""Shared test fixtures: reading back the figures canloop draws; a test that leaves a python-can bus open errors;
SocketCAN tests that skip in the test guest fail. (Helpers to import, e.g. the ``python -m canloop`` runners,
are in ``harness.py``.)

Every ``can.BusABC`` constructed while a test runs (its function-scoped fixtures included) must be shut down
by the time the test and those fixtures are done (:func:`buses_shut_down`, autouse): one left open is shut
down and the test errors at teardown, naming the bus and where it was opened. python-can's own suite does the
same for its virtual channels (its test/conftest.py asserts ``can.interfaces.virtual.channels`` is empty after
each test); this checks every interface, and holds each bus so that a bus dropped for the garbage collector
to shut down (python-can then only logs "was not properly shut down") fails too.

In the test guest of scripts/vcan-vm.sh (``CANLOOP_IN_VCANVM`` set) vcan0, candump and cantools are there by
construction, so a SocketCAN test that skips has not run: it is reported as a failure there, with its reason, so
that CI cannot pass with the SocketCAN path untested.
"""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path

# One BLAS thread, as the command line runs (cli/app.py): canloop's matrices are a few rows square, and on two
# busy cores OpenBLAS's idle threads spin against the working one (a 3 x 3 expm 12 ms instead of 20 us; see
# canloop/blas.py). Set before numpy is imported; inherited by every process a test starts. A value the caller
# set is kept.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import can
import numpy as np
import pytest

pytest_plugins = ["pytester"]  # tests/test_conftest.py runs leaky tests in a pytest of their own


class SavedFigures:
    """Every matplotlib figure saved while the fixture is active, by file name, plus a check of the PNG written."""

    def __init__(self) -> None:
        self.by_name: dict[str, object] = {}

    def __getitem__(self, name: str):
        return self.by_name[name]

    @staticmethod
    def line(ax, label: str | None = None, index: int | None = None):
        """A line of an axes by its legend label (or by position): its x and y data as float arrays."""
        lines = ax.get_lines()
        found = lines[index] if label is None else next(ln for ln in lines if ln.get_label() == label)
        return np.asarray(found.get_xdata(), float), np.asarray(found.get_ydata(), float)

    @staticmethod
    def assert_drawn(path: str | Path, min_ink: float = 0.02) -> None:
        """The PNG read back is an image with something drawn on it: a share ``min_ink`` of its pixels is not the
        background colour, and it has more than a handful of colours (axes, text and data, not one flat fill)."""
        from matplotlib import image

        pixels = image.imread(str(path))
        assert pixels.ndim == 3 and pixels.shape[0] > 300 and pixels.shape[1] > 500, pixels.shape
        rgb = (np.asarray(pixels[..., :3]) * 255).round().astype(np.uint32).reshape(-1, 3)
        colours, counts = np.unique((rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2], return_counts=True)
        background = counts.max() / counts.sum()
        assert 1.0 - background >= min_ink, f"{path}: {100 * (1 - background):.2f} % of the pixels drawn"
        assert len(colours) > 20, f"{path}: only {len(colours)} colours"


@pytest.fixture()
def saved_figures(monkeypatch) -> SavedFigures:
    """Wraps ``Figure.savefig`` so a test can read the figure objects canloop saved (after ``plt.close`` too)."""
    from matplotlib.figure import Figure

    saved = SavedFigures()
    original = Figure.savefig

    def savefig(self, fname, *args, **kwargs):
        name = fname if isinstance(fname, (str, Path)) else getattr(fname, "name", None)
        if isinstance(name, int):  # a stream opened from a descriptor (os.fdopen): the file it is
            name = os.readlink(f"/proc/self/fd/{name}")
        name = Path(str(name)).name if name else f"figure{len(saved.by_name)}"
        # a file written atomically is drawn into ".NAME.XXXXXX.tmp" first: keep NAME
        saved.by_name[re.sub(r"^\.(.+)\.[^.]+\.tmp$", r"\1", name)] = self
        return original(self, fname, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", savefig)
    return saved


def _opened_at() -> str:
    """Where a test opened the bus being constructed: the innermost frame in a test file (``file:line``), with
    the innermost frame of canloop's own code in between when there is one."""
    here = Path(__file__).resolve()
    tests, can_dir = here.parent, Path(can.__file__).resolve().parent
    frame, inner = sys._getframe(2), None
    while frame is not None:
        path = Path(frame.f_code.co_filename)
        if path.parent == tests and path != here:
            return f"{path.name}:{frame.f_lineno}" + (f" (via {inner})" if inner else "")
        if inner is None and can_dir not in path.parents and path != here:
            inner = f"{path.name}:{frame.f_lineno}"
        frame = frame.f_back
    return inner or "?"


@pytest.fixture(autouse=True)
def buses_shut_down(monkeypatch):
    """Errors the test if a ``can.BusABC`` constructed during it is not shut down at its end (module docstring)."""
    opened: list[tuple[can.BusABC, str]] = []
    init = can.BusABC.__init__

    def tracked_init(bus, *args, **kwargs):
        init(bus, *args, **kwargs)
        opened.append((bus, _opened_at()))

    monkeypatch.setattr(can.BusABC, "__init__", tracked_init)
    yield
    left_open = [(bus, where) for bus, where in opened if not bus._is_shutdown]
    for bus, _ in left_open:
        try:
            bus.shutdown()
        except Exception:  # the leak is reported below; a bus that cannot even shut down adds nothing to it
            pass
    opened.clear()
    if left_open:
        named = ", ".join(f"{type(bus).__name__} {bus.channel_info!r} opened at {where}" for bus, where in left_open)
        pytest.fail(f"left {len(left_open)} python-can bus(es) open: {named}", pytrace=False)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if report.skipped and os.environ.get("CANLOOP_IN_VCANVM") and item.get_closest_marker("socketcan"):
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        report.outcome = "failed"
        report.longrepr = f"skipped in the SocketCAN test guest, where it must run: {reason}"
