"""canloop.forks.fork_map: the values of the serial loop, with this process and forked ones sharing the tasks;
a forked process that dies or raises costs time, never a value; no process is left behind.

The tests that fork run in a new interpreter (:func:`fresh`): a process that runs threads forks nothing, and a
test session's may run one left by another test (and have other children, which ``waitpid`` would see)."""

from __future__ import annotations

import functools
import os
import signal
import subprocess
import sys
import threading

import numpy as np
import pytest

from canloop import forks

FRESH = os.environ.get("CANLOOP_TEST_FRESH_INTERPRETER") == "1"


def fresh(test):
    """The test run by pytest in a new interpreter of its own, its result this test's."""
    @functools.wraps(test)
    def run(*args, **kwargs):
        if FRESH:
            return test(*args, **kwargs)
        done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                               f"{__file__}::{test.__name__}"], capture_output=True, text=True,
                              env={**os.environ, "CANLOOP_TEST_FRESH_INTERPRETER": "1"})
        assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-2000:]
    return run


def no_children_left() -> bool:
    try:
        os.waitpid(-1, os.WNOHANG)
    except ChildProcessError:
        return True
    return False


def work(x):
    """Some arithmetic whose bits depend on every step (a forked process computes the same bits)."""
    rng = np.random.default_rng(x)
    a = rng.normal(size=(40, 40))
    return float(np.linalg.eigvalsh(a @ a.T).sum()), forks._FORKED


def wait_for_a_forked_one(started) -> None:
    """In a forked process, say it took a task; in this one, leave the tasks to the others until one of them has
    (a wait for liveness, at most a minute: no time is asserted)."""
    if forks._FORKED:
        started.touch()
        return
    waited = started.with_name("waited")
    if waited.exists():  # once: a serial map fails the test in a minute, not a minute a task
        return
    waited.touch()
    for _ in range(6000):
        if started.exists():
            return
        threading.Event().wait(0.01)


@fresh
def test_the_values_are_the_serial_loop_s_and_forked_processes_compute_some(tmp_path):
    def shared(x):
        wait_for_a_forked_one(tmp_path / "started")
        return work(x)

    items = list(range(24))
    serial = [work(x)[0] for x in items]
    got = forks.fork_map(shared, items, 3)
    assert [v for v, _ in got] == serial  # the same bits, in the items' order
    assert any(forked for _, forked in got) and not all(forked for _, forked in got)
    assert no_children_left()


def test_one_worker_a_single_item_and_a_thread_running_are_serial():
    assert all(not forked for _, forked in forks.fork_map(work, range(5), 1))
    assert all(not forked for _, forked in forks.fork_map(work, [7], 4))
    stop = threading.Event()
    t = threading.Thread(target=stop.wait)
    t.start()
    try:
        assert all(not forked for _, forked in forks.fork_map(work, range(6), 2))
    finally:
        stop.set()
        t.join()


@fresh
def test_a_forked_process_that_dies_leaves_its_tasks_to_this_one():
    def dies_when_forked(x):
        if forks._FORKED:
            os.kill(os.getpid(), signal.SIGKILL)
        return work(x)[0]

    items = list(range(10))
    assert forks.fork_map(dies_when_forked, items, 2) == [work(x)[0] for x in items]
    assert no_children_left()


@fresh
def test_an_exception_in_a_task_is_raised_here_as_the_serial_loop_raises_it():
    def fails_on_three(x):
        if x == 3:
            raise ValueError(f"item {x}")
        return x * x

    with pytest.raises(ValueError, match="item 3"):
        forks.fork_map(fails_on_three, list(range(8)), 2)
    assert no_children_left()


@fresh
def test_a_task_s_map_inside_a_forked_process_is_serial(tmp_path):
    def inner(x):
        wait_for_a_forked_one(tmp_path / "started")
        return forks._FORKED, os.getpid(), forks.fork_map(lambda _: os.getpid(), [x, x + 1, x + 2], 2)

    got = forks.fork_map(inner, list(range(8)), 2)
    assert any(forked for forked, _, _ in got)
    for forked, pid, pids in got:
        if forked:  # its inner map ran in that forked process alone
            assert set(pids) == {pid}
    assert no_children_left()


def group_members(pgid: int) -> list[int]:
    """The processes of a process group, read from /proc."""
    members = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                if os.getpgid(int(entry)) == pgid:
                    members.append(int(entry))
            except (ProcessLookupError, PermissionError):
                pass
    return members


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="reads the process group from /proc")
def test_ctrl_c_while_the_command_s_fits_are_forked_stops_them_all(tmp_path):
    """A terminal's Ctrl-C reaches the whole group: `canloop diagnose` exits 130 with nothing on stdout, its forked
    processes ended, none left behind."""
    import time

    from canloop.diagnosis.cases import draw_pair_case

    path = tmp_path / "pair.csv"
    draw_pair_case(20001).write_csv(path)
    exe = os.path.join(os.path.dirname(sys.executable), "canloop")
    # as at a terminal: a suite started as a background job (a script's `cmd &`) inherits SIGINT ignored, and
    # so would the command; a handler here (not ignored) leaves the command the default one
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        p = subprocess.Popen([exe, "diagnose", str(path), "--json", "--workers", "2"], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, start_new_session=True, text=True)
    finally:
        signal.signal(signal.SIGINT, previous)
    try:
        forked = False
        for _ in range(6000):  # until a map has forked (liveness only: at most a minute)
            forked = len(group_members(p.pid)) > 1
            if forked or p.poll() is not None:
                break
            time.sleep(0.005)
        assert forked, "no fork seen while the command ran"
        os.killpg(p.pid, signal.SIGINT)  # its first map comes within a second of a diagnosis of several
        out, _ = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    assert p.returncode == 130 and out == ""
    for _ in range(500):  # the forked processes are reaped by the command before it exits
        if not group_members(p.pid):
            break
        time.sleep(0.01)
    assert group_members(p.pid) == []
