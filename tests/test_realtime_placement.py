"""Where the node processes go (issue 26): under ``--affinity auto`` each run's loop claims a CPU of its own, the one
the fewest other live runs' loops use, so that two runs at once do not share one CPU under SCHED_FIFO; the loop's
nodes run with the cyclic collector off (their steps make no reference cycles)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from canloop.realtime import clock


@pytest.fixture
def claims_dir(tmp_path, monkeypatch):
    import tempfile

    monkeypatch.setattr(tempfile, "gettempdir", lambda: str(tmp_path))
    return tmp_path


def _launcher(code: str) -> subprocess.Popen:
    """A process named as a launcher (canloop-run) that runs ``code`` then waits for stdin to close."""
    script = ("import sys; from canloop.realtime import clock; clock.set_process_name('canloop-run'); " + code
              + "; print(flush=True); sys.stdin.read()")
    return subprocess.Popen([sys.executable, "-c", script], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs")
def test_two_runs_get_two_cpus_and_a_third_the_least_used(claims_dir):
    cpus = sorted(os.sched_getaffinity(0))
    first = clock.claim_loop_cpu(pid=os.getpid())
    assert first == cpus[-1]  # one run alone: the last CPU, where it always was
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        # a second launcher (alive, named canloop-run): its claim is counted, so this one gets another CPU
        clock._update_claims(lambda claims: claims.update({other.pid: cpus[-1]}))
        clock.release_loop_cpu(pid=os.getpid())
        assert clock.claim_loop_cpu(pid=os.getpid()) == cpus[-1]  # the other is not a launcher: its claim is dropped
        clock.release_loop_cpu(pid=os.getpid())
    finally:
        other.kill()
        other.wait()
    launcher = _launcher(f"import tempfile; tempfile.gettempdir = lambda: {str(claims_dir)!r}; "
                         "print(clock.claim_loop_cpu(), end='')")
    try:
        assert int(launcher.stdout.readline()) == cpus[-1]
        assert clock.claim_loop_cpu(pid=os.getpid()) == cpus[-2]  # the live launcher holds the last CPU
        assert clock.affinity_for("sensor", "auto", cpus[-2]) == [cpus[-2]]
        assert cpus[-2] not in clock.affinity_for("recorder", "auto", cpus[-2])
    finally:
        launcher.stdin.close()
        launcher.wait()
    clock.release_loop_cpu(pid=os.getpid())
    assert clock.claim_loop_cpu(pid=os.getpid()) == cpus[-1]  # the launcher is gone: its claim with it
    clock.release_loop_cpu(pid=os.getpid())


def test_a_loop_node_runs_with_the_collector_off_and_the_recorder_with_it_on():
    """In a process of its own (prepare_process names the process and ties it to its parent)."""
    code = ("import gc, json; from canloop.realtime import clock; "
            "c = clock.prepare_process('controller', rt='off', affinity='none'); a = gc.isenabled(); clock.relax(); "
            "b = gc.isenabled(); r = clock.prepare_process('recorder', rt='off', affinity='none'); "
            "print(json.dumps([c.gc_disabled, a, c.memory_locked, b, r.gc_disabled, gc.isenabled()]))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    import json

    assert json.loads(done.stdout) == [True, False, False, True, False, True]


def test_bookkeeping_runs_below_every_loop_priority_and_the_node_returns_to_its_own():
    """The sensor's record and heartbeat after its frame (issue 26) run at BOOKKEEPING_PRIORITY, below every loop
    node's SCHED_FIFO priority, then the node is back at its own; without SCHED_FIFO it is a no-op. In a child
    process (its scheduling class is its own)."""
    code = ("import os; from canloop.realtime import clock; "
            "r = clock.prepare_process('sensor', 'auto', 'none'); "
            "assert r.scheduler == 'SCHED_FIFO', 'not permitted'\n"
            "with clock.below_the_loop(): inside = os.sched_getparam(0).sched_priority\n"
            "print(inside, os.sched_getparam(0).sched_priority, os.sched_getscheduler(0) == os.SCHED_FIFO)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if "not permitted" in done.stderr:
        pytest.skip("SCHED_FIFO is not permitted here")
    inside, after, fifo = done.stdout.split()
    assert int(inside) == clock.BOOKKEEPING_PRIORITY < min(clock.FIFO_PRIORITY.values())
    assert int(after) == clock.FIFO_PRIORITY["sensor"] and fifo == "True"
    with clock.below_the_loop():  # this test process is not SCHED_FIFO: nothing changes
        assert os.sched_getscheduler(0) == os.SCHED_OTHER
