"""The sweep on a real Dask cluster: a `dask scheduler` and two `dask worker` processes started here, on loopback
only (127.0.0.1). The sweep sent to them gives the local run's rows to the bit; a worker killed mid-sweep loses
nothing (its tasks are recomputed on the other; the file has every row once).

The slowest of the sweep tests (about 15-30 s: three processes start and import canloop)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from canloop.sim.engine import Engine, open_engine
from canloop.sim.sweep import MEASURED_COLUMNS, execute, spec_from_document
from canloop.sim.sweepfile import SweepFile

pytestmark = pytest.mark.dask

BIN = Path(sys.executable).parent
SPEC = {
    "sweep": {"seeds": 8},
    "base": {"duration_s": 20.0},
    "axes": {"model": [1, 2]},
    "delays": {"specs": ["rd100", "invgam"], "grid": [{"family": "gamma", "mean_s": [0.1], "std_s": [0.05]}]},
}


def _start(args: list[str], log: Path) -> subprocess.Popen:
    return subprocess.Popen([str(BIN / "dask"), *args], stdout=log.open("w"), stderr=subprocess.STDOUT,
                            start_new_session=True)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """(scheduler address, [worker processes]) for this module's tests; everything stopped afterwards, by pid."""
    tmp_path = tmp_path_factory.mktemp("dask")
    info = tmp_path / "scheduler.json"
    procs = [_start(["scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                     "--scheduler-file", str(info)], tmp_path / "scheduler.log")]
    try:
        deadline = time.monotonic() + 60
        while not info.exists() or not info.read_text().strip():
            assert time.monotonic() < deadline, (tmp_path / "scheduler.log").read_text()
            time.sleep(0.2)
        address = json.loads(info.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        workers = [_start(["worker", address, "--host", "127.0.0.1", "--nthreads", "1", "--no-nanny",
                           "--no-dashboard", "--name", f"w{i}"], tmp_path / f"worker{i}.log") for i in range(2)]
        procs += workers
        yield address, workers
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=3)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()


def _values(table):
    return table.drop(list(MEASURED_COLUMNS)).to_pylist()


def test_cli_sweep_on_the_cluster(cluster, tmp_path):
    address, _ = cluster
    spec = tmp_path / "s.toml"
    spec.write_text('[sweep]\nseeds = 2\n[base]\nduration_s = 20.0\n[axes]\nmodel = [1, 2]\n'
                    '[delays]\nspecs = ["norm"]\n')
    out = tmp_path / "s.parquet"
    proc = subprocess.run([str(BIN / "canloop"), "sweep", str(spec), "--out", str(out), "--scheduler", address,
                           "--json"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["computed"] == 6 and doc["engine"] == f"Dask cluster at {address}"


def test_remote_cluster_matches_local_run_and_survives_a_killed_worker(cluster, tmp_path):
    address, workers = cluster  # runs after the command-line test: it kills a worker
    spec = spec_from_document(SPEC, "dask-test")
    ids = [e.row_id for e in spec.experiments()]
    local, _ = execute(spec, SweepFile(tmp_path / "local.parquet"), Engine())

    engine = open_engine(address)
    try:
        deadline = time.monotonic() + 60
        while engine.workers < 2:  # both workers registered, so both get tasks
            assert time.monotonic() < deadline
            time.sleep(0.2)
        killed = []

        names = {addr: w["name"] for addr, w in engine.client.scheduler_info()["workers"].items()}

        def kill_one_worker(_):
            if not killed:  # at the first finished row, w0 holds tasks that are running or queued
                in_flight = {names.get(addr): len(keys) for addr, keys in engine.client.processing().items()}
                os.killpg(workers[0].pid, signal.SIGKILL)
                killed.append(in_flight.get("w0", 0))

        remote, run = execute(spec, SweepFile(tmp_path / "remote.parquet"), engine, progress=kill_one_worker)
    finally:
        engine.close()
    assert killed and killed[0] > 0, killed  # the killed worker had tasks: they were recomputed on w1
    assert workers[0].wait(timeout=10) == -signal.SIGKILL
    assert run.computed == len(ids)
    assert remote.column("row_id").to_pylist() == ids  # no duplicate, no hole, the sweep's order
    assert _values(remote) == _values(local)  # the same numbers to the bit as in this process
