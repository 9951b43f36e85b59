"""SIGINT and SIGTERM stop `canloop sweep` on this machine's cores (issue 24; processes forked from the sweep's by
default, or a local Dask cluster): the finished rows are kept in the journal, the exit code is 130 / 143, the lock
and the workers' processes are gone, and the same command computes only the rest. The signal is sent to the
process as `kill`, `timeout -s INT` or a supervisor send it, and also with SIGINT ignored on entry (what a shell
gives a command it starts in the background).

No wall-clock bound is asserted (the suite measures speed in benchmarks); the `communicate` timeout only keeps a
hung sweep from hanging the suite. How soon it stops is measured by benchmarks/bench_sweep.py."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import time

import psutil
import pyarrow.parquet as pq
import pytest
from harness import canloop, start_canloop

from canloop.sim.sweepfile import SweepFile

pytestmark = pytest.mark.dask

# event-engine rows (acknowledged inputs): about 4 s of work for two workers, so the signal lands mid-sweep
SPEC = ('[sweep]\nseeds = 200\n[base]\nacknowledge = true\n[axes]\nmodel = [1, 2]\n'
        '[delays]\nspecs = ["rd100", "invgam"]\n')


def _ignore_sigint():
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _alive(processes, within_s: float = 60.0) -> list:
    """Those of ``processes`` still running after ``within_s`` (a local Dask cluster's fork server leaves when it
    sees the command's end of its pipe closed, just after the command; the timeout only bounds a hung one)."""
    _, alive = psutil.wait_procs(processes, timeout=within_s)
    running = []
    for p in alive:
        with contextlib.suppress(psutil.NoSuchProcess):
            if p.status() != psutil.STATUS_ZOMBIE:
                running.append(p)
    return running


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="one core: the rows run in the command's process")
@pytest.mark.parametrize("signum, code, ignored_on_entry, where", [
    (signal.SIGINT, 130, False, ()), (signal.SIGTERM, 143, False, ()), (signal.SIGINT, 130, True, ()),
    (signal.SIGINT, 130, False, ("--scheduler", "local")), (signal.SIGTERM, 143, False, ("--scheduler", "local"))])
def test_a_signal_stops_the_sweep_on_this_machines_cores_and_keeps_the_rows(tmp_path, signum, code,
                                                                           ignored_on_entry, where):
    """Without --workers, every core: processes forked from the sweep's (or a local Dask cluster's)."""
    spec = tmp_path / "s.toml"
    spec.write_text(SPEC)
    out = tmp_path / "s.parquet"
    args = ("sweep", spec, "--out", out, "--json", *where)
    proc = start_canloop(*args, preexec_fn=_ignore_sigint if ignored_on_entry else None)
    parts = tmp_path / "s.parquet.parts"
    deadline = time.monotonic() + 120
    while not list(parts.glob("part-*.parquet")):
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.05)
    workers = psutil.Process(proc.pid).children(recursive=True)
    assert workers  # the rows run in other processes
    proc.send_signal(signum)
    try:
        _, err = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise
    word = "terminated" if signum == signal.SIGTERM else "interrupted"
    assert proc.returncode == code and err.count("\n") == 1 and word in err, err
    assert not out.exists() and not (tmp_path / "s.parquet.lock").exists()
    assert not _alive(workers)
    kept = SweepFile(out).done_ids()
    total = 2 * (1 + 2 * 200)
    assert 0 < len(kept) < total
    if signum == signal.SIGTERM:  # the same command finishes: the kept rows are reused, the rest computed
        done = canloop(*args, timeout=300)
        doc = json.loads(done.stdout)
        assert (doc["reused"], doc["computed"], doc["rows"]) == (len(kept), total - len(kept), total)
        assert len(set(pq.read_table(out).column("row_id").to_pylist())) == total


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="one core: the cells run in the command's process")
def test_a_signal_stops_a_network_sweep_with_nothing_written_and_no_worker_left(tmp_path):
    """A network sweep (one network per cell, its file written once every cell has run) on its forked workers:
    SIGTERM stops it with 143, one line, no file and no worker left."""
    out = tmp_path / "bus.parquet"
    proc = start_canloop("sweep", "sweeps/network_bus_load.toml", "--out", out)
    deadline = time.monotonic() + 120
    workers = []
    while len(workers) < 2:  # the pool is up: its two workers run the first cells
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.05)
        workers = psutil.Process(proc.pid).children(recursive=True)
    proc.send_signal(signal.SIGTERM)
    try:
        _, err = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise
    assert proc.returncode == 143 and err.count("\n") == 1, err
    assert "terminated" in err and "nothing was written" in err, err
    assert not out.exists() and not list(tmp_path.iterdir())
    assert not _alive(workers)


@pytest.mark.parametrize("signum, code, word", [(signal.SIGINT, 130, "interrupted"),
                                                (signal.SIGTERM, 143, "terminated")])
def test_a_signal_before_the_rows_stops_the_sweep_with_nothing_written(tmp_path, signum, code, word):
    """A signal while the spec is still being read (a named pipe no one has written yet: the command blocks in
    its read) stops the command with its exit status and nothing written, with SIGINT ignored on entry as a
    shell's background job has it: the handlers cover the command from its first step, not the run alone."""
    import os

    fifo = tmp_path / "spec.toml"
    os.mkfifo(fifo)
    out = tmp_path / "s.parquet"
    proc = start_canloop("sweep", fifo, "--out", out, preexec_fn=_ignore_sigint)
    writer = None
    try:
        for _ in range(600):  # the command has opened the pipe for reading once a writer's open succeeds
            try:
                writer = os.open(fifo, os.O_WRONLY | os.O_NONBLOCK)
                break
            except OSError:
                if proc.poll() is not None:
                    break
                time.sleep(0.1)
        assert writer is not None, proc.communicate(timeout=5)
        time.sleep(0.2)  # the open has returned in the command: it waits in its read of the spec
        proc.send_signal(signum)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if writer is not None:
            os.close(writer)
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == code, stderr
    assert "Traceback" not in stderr
    assert f"canloop sweep: {word} before any row was computed; nothing was written" in stderr
    assert not out.exists() and not SweepFile(out).journal.exists()


def test_a_stop_dropped_where_python_cannot_raise_is_raised_at_the_next_row(capfd):
    """Python runs a signal's handler at the main thread's next bytecode; in a finaliser or a garbage collector's
    callback (distributed registers one) its exception is printed as "ignored" and dropped, and the sweep ran on
    to exit 0 (CI, stop 34). The stop is kept: the next row's check raises it, and nothing is printed for it."""
    from canloop.cli.commands.sweep import Terminated, _stopped_by_signals

    class Finalised:
        def __del__(self):
            signal.raise_signal(signal.SIGTERM)  # the handler runs here, inside the finaliser

    before = signal.getsignal(signal.SIGTERM)
    with _stopped_by_signals() as stops:
        Finalised()  # dropped at once: its finaliser runs, and the handler's Terminated is dropped with it
        assert stops.requested is Terminated
        with pytest.raises(Terminated):
            stops.check()
    assert "ignored" not in capfd.readouterr().err
    assert signal.getsignal(signal.SIGTERM) is before


def test_other_exceptions_dropped_in_a_finaliser_still_reach_the_hook_before(monkeypatch):
    import sys

    from canloop.cli.commands.sweep import _stopped_by_signals

    seen = []
    monkeypatch.setattr(sys, "unraisablehook", lambda info: seen.append(info.exc_value))

    class Finalised:
        def __del__(self):
            raise ValueError("a finaliser's own error")

    with _stopped_by_signals() as stops:
        Finalised()
        stops.check()  # no signal: nothing to raise
    assert [str(e) for e in seen] == ["a finaliser's own error"]
