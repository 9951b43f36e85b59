"""Sweep speed: experiments per second on this machine, beside today's `canloop table` from the same run.

Prints, from one run (each figure with the machine's load average, as the cores are shared):

1. `canloop table --seeds 30 --json` (302 experiments, the command line and its local Dask cluster included), and
   the same experiments on the ProcessPoolExecutor `canloop table` used before;
2. `canloop sweep sweeps/bench.toml` (10 000 experiments of 40 s) into a fresh file, start-up included, and the
   same command again on the finished file (what a resumed sweep costs when nothing is missing);
3. one process, one core: the event engine's time per experiment (`run_experiment`, 200 of the sweep's) and the
   batch engine's over one block of 2000 rows as a worker computes it (`run_batch`, the median of three runs of
   the block after a warm-up with a row of each of its groups), experiments per second and CPU per experiment of
   each; with --profile where the batch engine's time goes (cProfile, by function).

Usage: .venv/bin/python benchmarks/bench_sweep.py [--profile] [--skip-sweep] [--compensators] [--spec sweeps/bench.toml]
[--quick] [--phases]

--phases: also where `canloop sweep`'s wall time goes, from one more run of the command in a child process with its
steps timed (:func:`phases_child`): the spec's reading and its rows, the local cluster's start, each task's
compute on its worker, the journal's Parquet writes and the final file, and the CPU of each process (this one's
main thread and its other threads, the scheduler's and the client's event loop among them; each worker; the fork
server).

--compensators: also `canloop table --compensators` (wall, and the CPU of the command and its processes).

--quick: the table over 1 seed (in one process, without the analytic cost), a sweep of 4 experiments
(:data:`QUICK_SPEC`), 4 experiments in one process (the suite's check that the benchmark runs, not its figures).
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXE = ROOT / ".venv" / "bin" / "canloop"


#: --quick's sweep: 4 experiments
QUICK_SPEC = """[sweep]
seeds = 2

[axes]
model = [1, 2]

[delays]
specs = ["rd100"]
"""


def load() -> str:
    return "load %.1f %.1f %.1f" % os.getloadavg()


def timed_command(args: list[str]) -> tuple[float, str]:
    wall, _, out = timed_command_cpu(args)
    return wall, out


def timed_command_cpu(args: list[str]) -> tuple[float, float, str]:
    """(wall s, CPU s of the command and the processes it waited for, stdout)."""
    import resource

    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run([str(EXE if EXE.exists() else "canloop"), *args], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        sys.exit(f"{' '.join(args)} failed: {proc.stderr.strip()}")
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime), proc.stdout


#: the phases of `canloop table`'s start-up in the order the command pays them (statements run in a new interpreter)
TABLE_PHASES = [
    ("numpy", "import numpy"),
    ("scipy (linalg, special; its array-API layer loads numpy.testing and numpy.f2py)",
     "import scipy.linalg, scipy.special"),
    ("canloop's modules", "import canloop.cli.app, canloop.cli.commands.table, canloop.sim.tables, "
                          "canloop.sim.batch"),
    ("the DBC's facts (cantools only when the facts file is not this DBC's)",
     "from canloop.busconf.codec import default_facts; default_facts()"),
    ("scipy.optimize (the gamma sequences' solver)", "import scipy.optimize"),
]

_PHASES_CHILD = """
import contextlib, io, json, os, sys, time
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as canloop's main() sets it
marks = [("the interpreter", time.process_time())]
phases, argv = json.loads(sys.argv[1]), json.loads(sys.argv[2])
for label, statement in phases:
    exec(statement)
    marks.append((label, time.process_time()))
from canloop.cli.app import main
with contextlib.redirect_stdout(io.StringIO()):
    main(argv)
marks.append(("the command's run", time.process_time()))
print(json.dumps(marks))
"""


def startup_phases(phases: list[tuple[str, str]], argv: list[str], cached_bytecode: bool = False) -> str:
    """One line: the CPU of each start-up phase of `canloop ARGV` in a new interpreter (``phases``: (label,
    statements) pairs run in turn before the command), then of the command's run. With ``cached_bytecode`` the
    child reads canloop's compiled modules from a cache written by a first run (as a pip-installed wheel has them;
    this machine's editable install under PYTHONDONTWRITEBYTECODE=1 compiles canloop's sources at every start)."""
    env = dict(os.environ)
    with tempfile.TemporaryDirectory() as cache:
        runs = 1
        if cached_bytecode:
            env.pop("PYTHONDONTWRITEBYTECODE", None)
            env["PYTHONPYCACHEPREFIX"] = cache
            runs = 2  # the first writes the cache
        for _ in range(runs):
            out = subprocess.run([sys.executable, "-c", _PHASES_CHILD, json.dumps(phases), json.dumps(argv)],
                                 capture_output=True, text=True, env=env, check=True, cwd=ROOT)
    marks = json.loads(out.stdout.splitlines()[-1])
    parts, before = [], 0.0
    for label, cpu in marks:
        parts.append(f"{label} {cpu - before:.3f}")
        before = cpu
    return f"{'; '.join(parts)}; total {marks[-1][1]:.3f} s CPU"


def table_configs(seeds: int = 30) -> list:
    from canloop import paper
    from canloop.config.experiment import ExperimentConfig

    return [ExperimentConfig(model=m, delay=d, seed=s) for d in paper.DELAY_NAMES for m in (1, 2)
            for s in range(1 if d == "ref" else seeds)]


def previous_table_engine(seeds: int = 30) -> float:
    """The table's experiments on the pool `canloop table` used before (chunks of n / 4 workers)."""
    from concurrent.futures import ProcessPoolExecutor

    from canloop.sim.sweep import run_experiment

    configs = table_configs(seeds)
    workers = os.cpu_count() or 1
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=workers) as pool:
        list(pool.map(run_experiment, configs, chunksize=max(1, len(configs) // (4 * workers))))
    return time.perf_counter() - t0


def phases_child(argv: list[str]) -> int:
    """`canloop sweep ARGV` in this process with its steps timed; prints one JSON document of the phases (what
    --phases reads). Timing wrappers only: the command runs as the user's."""
    import threading

    from canloop.cli import app
    from canloop.sim import engine as en
    from canloop.sim import sweep as sw
    from canloop.sim import sweepfile as sf

    t0 = time.perf_counter()
    doc: dict = {"steps": [], "journal": [0, 0.0, 0.0], "tasks": []}

    def timed(owner, name):
        inner = getattr(owner, name)

        def wrapper(*a, **k):
            start, cpu = time.perf_counter(), time.thread_time()
            try:
                return inner(*a, **k)
            finally:
                doc["steps"].append((name, start - t0, time.perf_counter() - start, time.thread_time() - cpu))
        setattr(owner, name, wrapper)

    timed(sw, "load_spec")
    timed(sw.SweepSpec, "experiments")
    timed(sf.SweepFile, "finish")
    local_cluster = en._local_cluster

    def cluster(workers):
        start, cpu = time.perf_counter(), time.thread_time()
        engine = local_cluster(workers)
        doc["steps"].append(("_local_cluster", start - t0, time.perf_counter() - start, time.thread_time() - cpu))
        from distributed import get_task_stream

        doc["stream"] = get_task_stream(engine.client)  # every task (the plugin records a task as it finishes)
        doc["stream"].__enter__()
        return engine
    en._local_cluster = cluster
    append = sf.SweepFile.append

    def journal(self, rows):
        start, cpu = time.perf_counter(), time.thread_time()
        append(self, rows)
        doc["journal"] = [doc["journal"][0] + 1, doc["journal"][1] + time.perf_counter() - start,
                          doc["journal"][2] + time.thread_time() - cpu]
    sf.SweepFile.append = journal
    def running_of(run):
        def running(self, configs):
            start, first, n = time.perf_counter(), None, 0
            epoch = time.time() - (time.perf_counter() - t0)  # the task stream's clock, as seconds since t0
            for item in run(self, configs):
                first = first or time.perf_counter() - t0
                n += 1
                yield item
            doc.update(run_start=start - t0, first_row=first, all_rows=time.perf_counter() - t0, rows=n,
                       engine=self.name)
            if "stream" in doc:
                stream = doc.pop("stream")
                stream.__exit__(None, None, None)
                for rec in stream.data:
                    for ss in rec["startstops"]:
                        if ss["action"] == "compute":
                            doc["tasks"].append((rec["worker"], ss["start"] - epoch, ss["stop"] - epoch))
        return running
    en.DaskEngine.run = running_of(en.DaskEngine.run)
    en.Engine.run = running_of(en.Engine.run)  # the sweep computed in this process (the default below the rule)
    en.ForkEngine.run = running_of(en.ForkEngine.run)  # on processes forked from this one (the default above it)
    close = en.DaskEngine.close

    def closing(self, abort=False):
        threads = {}
        for th in threading.enumerate():
            try:
                threads[th.name] = time.clock_gettime(time.pthread_getcpuclockid(th.ident))
            except (OSError, ValueError):
                pass
        doc["threads_cpu_s"] = threads
        doc["workers_cpu_s"] = sorted(sum(t[:2]) for t in self.client.run(lambda: tuple(os.times())).values())
        import multiprocessing.forkserver as fs

        pid = getattr(fs._forkserver, "_forkserver_pid", None)
        if pid:
            with open(f"/proc/{pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            doc["forkserver_cpu_s"] = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        close(self, abort)
    en.DaskEngine.close = closing
    code = app.main(["sweep", *argv])
    doc["end"] = time.perf_counter() - t0
    doc["process_cpu_s"] = time.process_time()
    times = os.times()
    doc["children_cpu_s"] = times.children_user + times.children_system  # forked workers, reaped at the pool's close
    print(json.dumps(doc), file=sys.stderr)
    return code


def print_phases(spec: str) -> None:
    """One more `canloop sweep SPEC` into a fresh file, its steps timed in a child process (:func:`phases_child`)."""
    with tempfile.TemporaryDirectory() as tmp:
        before = load()
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, __file__, "--phases-child", spec, "--out", str(Path(tmp) / "p.parquet"),
                               "--json"], capture_output=True, text=True)
        wall = time.perf_counter() - t0
    if proc.returncode != 0:
        sys.exit(f"the timed sweep failed: {proc.stderr.strip()[-2000:]}")
    doc = json.loads(proc.stderr.strip().splitlines()[-1])
    print(f"where the sweep's time goes (one more run, its steps timed in the command's process; {wall:.2f} s from "
          f"the child's start, the interpreter's own start-up before the first step; {before} at start, {load()} at "
          f"the end); seconds since the command's first step:")
    for name, at, dur, cpu in doc["steps"]:
        what = {"load_spec": "reading the sweep file (its imports included)",
                "experiments": "listing the rows and their identities",
                "_local_cluster": "the local cluster's start (its fork server started after the spec was read)",
                "finish": "the final Parquet file (the journal's parts read, every row written once)"}[name]
        print(f"  {at:6.2f} s  +{dur:5.2f} s  ({cpu:4.2f} s CPU of its thread)  {what}")
    print(f"  {doc['run_start']:6.2f} s  the {doc['rows']} rows start; the first arrives at {doc['first_row']:.2f} s, "
          f"the last at {doc['all_rows']:.2f} s")
    n, wall_j, cpu_j = doc["journal"]
    print(f"  the journal: {n} Parquet parts, {wall_j:.2f} s wall, {cpu_j:.2f} s CPU in all")
    for worker, start, stop in sorted(doc["tasks"], key=lambda t: t[1]):
        print(f"  task on worker {worker.rsplit(':', 1)[-1]}: {start:6.2f}-{stop:6.2f} s ({stop - start:.2f} s)")
    print(f"  {doc['end']:6.2f} s  the command returns")
    if "workers_cpu_s" not in doc:  # computed in this process or in processes forked from it: no cluster
        print(f"  CPU: this process {doc['process_cpu_s']:.2f} s, the processes it forked (and waited for) "
              f"{doc['children_cpu_s']:.2f} s ({doc.get('engine')})")
        return
    threads = doc["threads_cpu_s"]
    main_cpu = threads.pop("MainThread", 0.0)
    print(f"  CPU: this process {doc['process_cpu_s']:.2f} s (its main thread {main_cpu:.2f} s, the other threads "
          f"{sum(threads.values()):.2f} s: the scheduler's and the client's event loop); the "
          f"workers {', '.join(f'{c:.2f}' for c in doc['workers_cpu_s'])} s; the fork server "
          f"{doc.get('forkserver_cpu_s', float('nan')):.2f} s")


def main() -> int:
    if sys.argv[1:2] == ["--phases-child"]:
        return phases_child(sys.argv[2:])
    ap = argparse.ArgumentParser()
    ap.add_argument("--profile", action="store_true", help="also print where one process's time goes")
    ap.add_argument("--skip-sweep", action="store_true", help="only the table and the one-process figures")
    ap.add_argument("--spec", default=str(ROOT / "sweeps" / "bench.toml"))
    ap.add_argument("--quick", action="store_true", help="the smallest of each: the suite's check that this runs")
    ap.add_argument("--phases", action="store_true", help="also where the sweep command's time goes (one more run)")
    ap.add_argument("--compensators", action="store_true",
                    help="also time canloop table --compensators (the analytic cost of every run; about 6 s of CPU)")
    args = ap.parse_args()
    seeds, n_profile = (1, 4) if args.quick else (30, 200)
    if args.quick:
        args.spec = str(Path(tempfile.mkdtemp(prefix="canloop-bench-sweep-")) / "quick.toml")
        Path(args.spec).write_text(QUICK_SPEC)
    print(f"{os.cpu_count()} cores; {load()} at start")

    n_table = len(table_configs(seeds))
    t_table, cpu_table, _ = timed_command_cpu(["table", "--seeds", str(seeds), "--json",
                                               *(["--workers", "1", "--no-cost"] if args.quick else [])])
    print(f"canloop table --seeds {seeds}: {n_table} experiments (the ref row has one seed) in {t_table:.2f} s = "
          f"{n_table / t_table:.0f} experiments/s, {cpu_table:.2f} s CPU "
          f"(command line and cluster start-up included; {load()})")
    from canloop.sim.tables import paper_table

    first = time.process_time()
    paper_table(seeds, workers=1)
    again = time.process_time()
    paper_table(seeds, workers=1)
    done = time.process_time()
    print(f"  its computation in one process: {done - again:.2f} s CPU with the imports done (the first call, the "
          f"lazy imports of the simulation and the statistics included: {again - first:.2f} s; {load()})")
    table_argv = ["table", "--seeds", str(seeds), "--json", *(["--workers", "1", "--no-cost"] if args.quick else [])]
    print(f"  its start-up by phase, in a new process (s): {startup_phases(TABLE_PHASES, table_argv)} ({load()})")
    print(f"  the same with canloop's bytecode cached (as a wheel install has it): "
          f"{startup_phases(TABLE_PHASES, table_argv, cached_bytecode=True)} ({load()})")
    if args.compensators:
        t_comp, cpu_comp, _ = timed_command_cpu(["table", "--compensators", "--seeds", str(seeds),
                                                 *(["--workers", "1"] if args.quick else [])])
        print(f"canloop table --compensators --seeds {seeds}: {t_comp:.2f} s wall, {cpu_comp:.2f} s CPU of the "
              f"command and its worker processes ({load()})")
    t_pool = previous_table_engine(seeds)
    print(f"the same {n_table} on the previous engine (a ProcessPoolExecutor over all cores, as canloop table ran "
          f"before the sweeps' engine; in this process, no command line): {t_pool:.2f} s = {n_table / t_pool:.0f} "
          f"experiments/s ({load()})")

    if not args.skip_sweep:
        cores = os.cpu_count() or 1
        # the default (this process, or processes forked from it on every core: sim/engine.py, forked_pool_pays),
        # then this process alone (--workers 1), then a local Dask cluster of every core (--scheduler local)
        for label, extra in (("default", []), ("--workers 1", ["--workers", "1"]),
                             ("--scheduler local", ["--scheduler", "local"])):
            with tempfile.TemporaryDirectory() as tmp:
                out = Path(tmp) / "bench.parquet"
                t_sweep, cpu_sweep, text = timed_command_cpu(["sweep", args.spec, "--out", str(out), "--json",
                                                              *extra])
                doc = json.loads(text)
                n = doc["computed"]
                print(f"canloop sweep {Path(args.spec).name} ({label}): {n} experiments in {t_sweep:.2f} s = "
                      f"{n / t_sweep:.0f} experiments/s with start-up ({doc['wall_s']:.2f} s and "
                      f"{doc['experiments_per_s']:.0f}/s inside the engine; {cpu_sweep:.2f} s CPU of the command and "
                      f"the processes it waited for, a Dask cluster's workers not among them; {doc['engine']}; "
                      f"{load()})")
                import pyarrow.parquet as pq

                cols = pq.read_table(out, columns=["wall_s", "cpu_s"])
                cpu = cols.column("cpu_s").to_pylist()
                wall = cols.column("wall_s").to_pylist()
                mean_cpu = sum(cpu) / len(cpu)
                print(f"  in its process(es): {1000 * mean_cpu:.2f} ms CPU per experiment (wall "
                      f"{1000 * statistics.median(wall):.2f} ms median); on {cores} idle cores that is "
                      f"{cores / mean_cpu:.0f} experiments/s")
                if not extra:
                    t_again, text = timed_command(["sweep", args.spec, "--out", str(out), "--json"])
                    print(f"the same sweep again (all {json.loads(text)['reused']} rows in the file): {t_again:.2f} s")
        if args.phases:
            print_phases(args.spec)

    from canloop.sim.engine import MAX_BLOCK_ROWS
    from canloop.sim.sweep import load_spec, run_batch, run_experiment

    experiments = load_spec(args.spec).experiments()
    # the event engine, one experiment at a time (what every row cost before the batch engine)
    sample = experiments[:: max(1, len(experiments) // n_profile)][:n_profile]
    run_experiment(sample[0].config)
    cpu0, t0 = time.process_time(), time.perf_counter()
    for e in sample:
        run_experiment(e.config)
    event_wall = (time.perf_counter() - t0) / len(sample)
    event_cpu = (time.process_time() - cpu0) / len(sample)
    print(f"event engine, one process: {event_wall * 1000:.2f} ms wall, {event_cpu * 1000:.2f} ms CPU per experiment "
          f"over {len(sample)} of the sweep's = {1 / event_wall:.0f} experiments/s on one core at this load, "
          f"{1 / event_cpu:.0f}/s per idle core ({load()})")
    # the batch engine, one block as a worker computes it (a task's rows are consecutive rows of the sweep)
    block = [e.config for e in experiments[:MAX_BLOCK_ROWS]]
    run_batch(block[:: max(1, len(block) // 50)])  # the lazy imports and caches, with a row of every group
    walls, cpus = [], []
    for _ in range(3):  # the median of three blocks: the cores are shared
        cpu0, t0 = time.process_time(), time.perf_counter()
        rows = run_batch(block)
        walls.append((time.perf_counter() - t0) / len(block))
        cpus.append((time.process_time() - cpu0) / len(block))
    batch_wall, batch_cpu = statistics.median(walls), statistics.median(cpus)
    engines = {name: sum(r["engine"] == name for r in rows) for name in ("batch", "event")}
    print(f"batch engine, one process, a block of {len(block)} rows ({engines['batch']} batch, {engines['event']} sent "
          f"to the event engine): {batch_wall * 1e6:.0f} us wall, {batch_cpu * 1e6:.0f} us CPU per experiment = "
          f"{1 / batch_wall:.0f} experiments/s on one core at this load, {1 / batch_cpu:.0f}/s per idle core, "
          f"{event_cpu / batch_cpu:.0f} times the event engine's; the median of three blocks, their CPU "
          f"{', '.join(f'{c * 1e6:.0f}' for c in cpus)} us per experiment; {load()})")
    spec = load_spec(args.spec)
    cpu0 = time.process_time()
    listed = spec.experiments()
    print(f"the sweep's rows and their identity (SweepSpec.experiments, the digest included): "
          f"{(time.process_time() - cpu0) / len(listed) * 1e6:.0f} µs CPU per row")
    cpu0 = time.process_time()
    for e in experiments[:2000]:
        e.config.digest("x")
    print(f"one row's ExperimentConfig.digest alone (what every row cost before): "
          f"{(time.process_time() - cpu0) / min(2000, len(experiments)) * 1e6:.0f} µs CPU per row")
    if args.profile:
        prof = cProfile.Profile(time.process_time)  # CPU, not wall: the cores are shared
        prof.enable()
        run_batch(block)
        prof.disable()
        stats = pstats.Stats(prof)
        total = stats.total_tt
        print(f"profile of the batch engine over the block of {len(block)} rows ({total:.2f} s under cProfile): "
              "own time by function")
        top = sorted(stats.stats.items(), key=lambda kv: -kv[1][2])[:18]
        for (file, line, name), (_, calls, tottime, cumtime, _) in top:
            where = f"{Path(file).parent.name}/{Path(file).name}:{name}" if line else name
            print(f"  {100 * tottime / total:5.1f} %  {calls:7d} calls  {where}")
    print(f"{load()} at the end")
    return 0


if __name__ == "__main__":
    sys.exit(main())
