"""Where experiments run: in this process, in processes forked from it on this machine's cores, on a local Dask
cluster (``local``), or on an existing one (``tcp://HOST:PORT``).

:func:`open_engine` returns an engine whose :meth:`Engine.run` takes experiments and yields (index, row)
pairs as batches finish, in no particular order; the caller puts them in order (a sweep writes them by row id,
:func:`run_configs` returns them in the order asked). Every backend computes a row with the same function,
:func:`canloop.sim.sweep.run_batch`, so where a row was computed does not change a bit of it.

On this machine (the default) the rows run on a pool of processes forked from this one (:class:`ForkEngine`, the
standard library's ``ProcessPoolExecutor``): each starts with this process's imports and the experiments, in
milliseconds. Dask (``dask.distributed``) brings the scheduling beyond it: blocks of rows are tasks (each computed
by the batch engine where it covers the rows, :mod:`canloop.sim.batch`); a worker that dies takes
its running tasks with it, and the scheduler gives them to another worker (the rows are deterministic, so a
recomputed batch is the same batch). A local cluster has one single-threaded worker process per core (the
simulation is pure Python: threads would share one interpreter lock).
"""

from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Callable, Iterator, Sequence

from canloop import __version__
from canloop.errors import InputError
from canloop.config.experiment import ExperimentConfig

CONNECT_TIMEOUT_S = 5.0
WORKER_WAIT_S = 30.0


#: the largest block of rows one task computes (the batch engine runs it in chunks of bounded memory,
#: canloop.sim.batch.MAX_ROW_SAMPLES, so a worker stays far below 1 GiB whatever the sweep's size: docs/batch.md)
MAX_BLOCK_ROWS = 2000


def batch_size(n: int, workers: int) -> int:
    """Rows per task (a block, :func:`canloop.sim.sweep.run_batch`): about 4 tasks per worker (balance, little
    lost when a worker dies, and blocks large enough for the batch engine's lockstep), at most
    :data:`MAX_BLOCK_ROWS`, at least 1."""
    return max(1, min(MAX_BLOCK_ROWS, math.ceil(n / (4 * max(1, workers)))))


#: rows per block in this process (Engine): a sweep interrupted here keeps every block finished before (a block of
#: 2000 rows is about 0.4 s of CPU; 500 rows paid a lockstep's 50 ms, whatever its rows, four times as often)
INLINE_BLOCK_ROWS = MAX_BLOCK_ROWS


def _worker_version() -> str:
    import canloop

    return canloop.__version__


def rows_pickled(configs: list[ExperimentConfig]) -> bytes:
    """A Dask task: the rows of :func:`canloop.sim.sweep.run_batch`, pickled here. One bytes object is one frame
    for Dask to send; a list of dicts is serialised by the worker's event loop while its next task holds the
    interpreter: a block of 1000 rows reached the client 52-432 ms after its compute (median 192 ms), pickled
    2-169 ms (median 49 ms; two busy cores, docs/benchmarks.md). Pickle gives the same floats back to the bit."""
    import pickle

    from canloop.sim.sweep import run_batch

    return pickle.dumps(run_batch(configs), protocol=pickle.HIGHEST_PROTOCOL)


class Engine:
    """Runs batches; ``workers`` says how many run at once."""

    name = "this process"
    workers = 1

    def run(self, configs: Sequence[ExperimentConfig]) -> Iterator[tuple[int, dict]]:
        """The batch engine's rows in blocks of at most :data:`INLINE_BLOCK_ROWS`, each of one lockstep
        (:func:`canloop.sim.batch.lockstep_blocks`), then the event engine's one at a time (each yielded as it
        finishes, so an interrupted sweep keeps all but the row it was computing)."""
        from canloop.sim.batch import covers_each, lockstep_blocks
        from canloop.sim.sweep import run_batch

        covered = [i for i, batch in enumerate(covers_each(list(configs))) if batch]
        for block in lockstep_blocks([configs[i] for i in covered], INLINE_BLOCK_ROWS):
            rows = [covered[j] for j in block]
            yield from zip(rows, run_batch([configs[i] for i in rows]))
        for i in sorted(set(range(len(configs))) - set(covered)):
            yield i, run_batch([configs[i]])[0]

    def close(self, abort: bool = False) -> None:
        """Release the engine; ``abort``: the sweep was interrupted, drop what is still running."""

    def __enter__(self):
        return self

    def __exit__(self, kind, *exc) -> None:
        self.close(abort=kind is not None and issubclass(kind, KeyboardInterrupt))


class DaskEngine(Engine):
    def __init__(self, client, cluster=None, name: str = "dask") -> None:
        self.client = client
        self.cluster = cluster
        self.name = name
        self._futures: dict = {}  # key -> future of the tasks not yet finished

    @property
    def workers(self) -> int:
        info = self.client.scheduler_info(n_workers=-1) if _accepts_n_workers(self.client) else \
            self.client.scheduler_info()
        return max(1, sum(w.get("nthreads", 1) for w in info.get("workers", {}).values()))

    def run(self, configs: Sequence[ExperimentConfig]) -> Iterator[tuple[int, dict]]:
        import pickle

        from distributed import as_completed

        from canloop.sim.batch import lockstep_blocks

        if not configs:
            return
        # each task's rows one lockstep of the batch engine (or the event engine's rows), near-equal blocks
        blocks = lockstep_blocks(list(configs), batch_size(len(configs), self.workers))
        tag = os.urandom(6).hex()
        rows_of = {}
        pending = as_completed(with_results=True)
        for b, rows in enumerate(blocks):
            future = self.client.submit(rows_pickled, [configs[i] for i in rows], pure=False,
                                        key=f"canloop-batch-{tag}-{b}")
            rows_of[future.key] = rows
            self._futures[future.key] = future
            pending.add(future)
        for future, packed in pending:
            rows = rows_of.pop(future.key)
            self._futures.pop(future.key, None)
            future.release()
            yield from zip(rows, pickle.loads(packed))

    def close(self, abort: bool = False) -> None:
        """Close the client (and the local cluster). ``abort`` (an interrupt): this sweep's tasks are cancelled
        first, and a local cluster's worker processes, each busy in a task it cannot leave, are killed (by pid) so
        that the cluster closes at once instead of after their tasks, seconds later. Nothing is lost: a row is
        journalled when it reaches this process, and the same command computes the rest."""
        try:
            if abort:
                _silence_teardown()
                with contextlib.suppress(Exception):
                    self.client.cancel(list(self._futures.values()), force=True)
                if self.cluster is not None:
                    _kill_workers(self.cluster)
            self.client.close()
        finally:
            if self.cluster is not None:
                self.cluster.close()


class ForkedPool:
    """Tasks computed in ``workers`` processes forked from this one (:class:`concurrent.futures.ProcessPoolExecutor`
    with the ``fork`` start method). Each worker starts with everything this process has imported and with the
    tasks themselves (the function and its arguments are inherited, never pickled: only a task's key goes to a
    worker, and its result comes back pickled). A worker that dies breaks the pool: a new one computes every task
    whose result has not come back (a task must be deterministic, so a recomputed one is the same); after
    :data:`FORK_RETRIES` breaks without a result received, the run raises there. Its workers ignore SIGINT (a
    terminal's Ctrl-C goes to the whole process group: this process decides) and die of SIGTERM;
    :meth:`close` with ``abort`` kills them."""

    def __init__(self, workers: int) -> None:
        self.workers = workers
        self._pool = None
        #: the pids of the pool's worker processes (a new pool, after a worker died, has new ones)
        self.pids: set[int] = set()

    def map_unordered(self, fn: Callable, args: dict) -> Iterator[tuple]:
        """(key, fn(args[key])) for every key of ``args``, as they finish."""
        from concurrent.futures import FIRST_COMPLETED, wait
        from concurrent.futures.process import BrokenProcessPool

        todo = dict(args)  # key -> argument, until its result is here
        breaks = 0  # since the last result received
        while todo:
            running = self._submit(fn, todo)
            try:
                while running:
                    # a timeout, so that a signal's handler runs in this thread within FORK_POLL_S
                    finished, _ = wait(running, timeout=FORK_POLL_S, return_when=FIRST_COMPLETED)
                    for future in finished:
                        result = future.result()  # raises if the pool broke: the task stays to do
                        key = running.pop(future)
                        del todo[key]
                        breaks = 0
                        yield key, result
            except BrokenProcessPool as err:  # a worker died: what it was computing is still in todo
                self._close_pool(kill=True)
                breaks += 1
                if breaks >= FORK_RETRIES:
                    raise BrokenProcessPool(f"{breaks} pools of forked workers died without finishing a task "
                                            "(out of memory? killed?)") from err

    def _submit(self, fn: Callable, todo: dict) -> dict:
        """A new pool of :attr:`workers` processes forked now, computing ``todo``: {future: key}."""
        global _FORKED_TASKS
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        self._close_pool(kill=False)
        before = set(multiprocessing.active_children())
        _FORKED_TASKS = (fn, todo)
        try:
            self._pool = ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("fork"),
                                             initializer=_forked_worker)
            # the fork start method starts every worker at the first task, before the pool's own threads
            running = {self._pool.submit(_forked_task, key): key for key in todo}
        finally:
            _FORKED_TASKS = None
        self.pids = {p.pid for p in set(multiprocessing.active_children()) - before}
        return running

    def _close_pool(self, kill: bool) -> None:
        import signal

        if kill:
            for pid in self.pids:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.kill(pid, signal.SIGKILL)
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
        self._pool, self.pids = None, set()

    def close(self, abort: bool = False) -> None:
        """Stop the workers: at once (SIGKILL) on ``abort``, each busy in a task it cannot leave."""
        self._close_pool(kill=abort)

    def __enter__(self):
        return self

    def __exit__(self, kind, *exc) -> None:
        self.close(abort=kind is not None)


#: the task a forked pool's workers compute, (function, {key: argument}): set while the pool forks them, so that
#: each inherits its copy
_FORKED_TASKS: tuple | None = None


def _forked_task(key):
    """A forked worker's task: the inherited function of the inherited argument of ``key``."""
    fn, args = _FORKED_TASKS
    return fn(args[key])


def _forked_worker() -> None:
    """A forked worker leaves an interrupt to this process (which stops the pool) and a SIGTERM ends it: the
    command's handlers, inherited, would raise in the worker's task."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


class ForkEngine(Engine):
    """The rows on this machine's cores in ``workers`` processes forked from this one (:class:`ForkedPool`): the
    pool costs about :data:`FORK_COST_S` where a local Dask cluster costs :data:`LOCAL_CLUSTER_COST_S`. Blocks of
    rows of one lockstep each (:func:`forked_blocks`), computed by the same :func:`rows_pickled` as Dask's tasks;
    a worker that dies has its blocks computed by a new pool."""

    def __init__(self, workers: int) -> None:
        self.workers = workers
        self.name = f"{workers} processes forked from this one"
        self.pool = ForkedPool(workers)

    @property
    def pids(self) -> set[int]:
        return self.pool.pids

    def run(self, configs: Sequence[ExperimentConfig]) -> Iterator[tuple[int, dict]]:
        import pickle

        blocks = dict(enumerate(forked_blocks(list(configs), self.workers)))

        def rows_of(block: list[int]) -> bytes:
            return rows_pickled([configs[i] for i in block])

        for b, packed in self.pool.map_unordered(rows_of, blocks):
            yield from zip(blocks[b], pickle.loads(packed))

    def close(self, abort: bool = False) -> None:
        """Stop the workers: at once (SIGKILL) on ``abort``, each busy in a block it cannot leave."""
        self.pool.close(abort)


#: the fewest rows in a forked pool's block of the batch engine: a lockstep costs about 50 ms whatever its rows and
#: a row about 0.25 ms (BATCH_CPU_S), so a block of 200 rows spends as much on its rows as on its lockstep
FORK_MIN_BLOCK_ROWS = 200


def forked_blocks(configs: list[ExperimentConfig], workers: int) -> list[list[int]]:
    """The blocks of a forked pool of ``workers``: the batch engine's rows about two blocks a worker (when one
    worker is slow, the other takes its second), of :data:`FORK_MIN_BLOCK_ROWS` to :data:`MAX_BLOCK_ROWS` rows
    (:func:`canloop.sim.batch.lockstep_blocks`: one lockstep group each); the event engine's rows, which cost the
    same one at a time, about four blocks a worker (:func:`batch_size`)."""
    from canloop.sim.batch import covers_each, lockstep_blocks

    batch = covers_each(configs)
    blocks = []
    for covered in (True, False):
        rows = [i for i, b in enumerate(batch) if b == covered]
        if not rows:
            continue
        size = (min(MAX_BLOCK_ROWS, max(FORK_MIN_BLOCK_ROWS, math.ceil(len(rows) / (2 * workers)))) if covered
                else batch_size(len(rows), workers))
        blocks += [[rows[j] for j in block] for block in lockstep_blocks([configs[i] for i in rows], size)]
    return blocks


#: pools a forked engine starts, one after the other, each broken by a worker's death before a block came back
FORK_RETRIES = 3
#: how often a forked pool's waiting sweep looks up (a signal's handler runs between two looks)
FORK_POLL_S = 0.2


def _silence_teardown() -> None:
    """No log lines while an interrupted sweep is torn down: the client's trackers of the cancelled tasks and the
    scheduler log, at ERROR, the connections the killed workers close (a traceback each, where the user asked to
    stop and is told once what was kept)."""
    import logging

    names = [n for n in list(logging.root.manager.loggerDict) if n.split(".")[0] in ("distributed", "tornado")]
    for name in {"distributed", "tornado", *names}:  # distributed's logging config sets tornado.application's own
        logging.getLogger(name).setLevel(logging.CRITICAL + 1)


def _kill_workers(cluster) -> None:
    """SIGKILL to the worker processes of a local cluster this engine started (their pids from its nannies)."""
    import signal

    for nanny in list(getattr(cluster, "workers", {}).values()):
        pid = getattr(getattr(nanny, "process", None), "pid", None)
        if pid:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(pid, signal.SIGKILL)


def _accepts_n_workers(client) -> bool:
    import inspect

    return "n_workers" in inspect.signature(client.scheduler_info).parameters


#: CPU per experiment of 122 samples, measured on two quiet cores (docs/benchmarks.md, seventh pass): the batch
#: engine's in a block of 2000 rows (229 us; 270 us in a cluster's workers), the event engine's (13-19 ms)
BATCH_CPU_S, EVENT_CPU_S = 0.00025, 0.015
#: what a local cluster costs in wall time besides its rows: its start (the fork server's imports, the workers'
#: start), the rows' trips to and from the workers and its close. Measured on two quiet cores: bench.toml's 10 004
#: rows took 5.05 s on the cluster and 4.59 s in one process (medians of five alternations), whose rows take 2.29 s
#: of CPU there and 2.7 s in the workers: 5.05 - (4.59 - 2.29) - 2.7 / 2 = 1.4 s
LOCAL_CLUSTER_COST_S = 1.4


def estimated_cpu_s(configs: Sequence[ExperimentConfig]) -> float:
    """The CPU seconds ``configs`` take, from the measured costs per sample of each engine (``BATCH_CPU_S``,
    ``EVENT_CPU_S``)."""
    from canloop.sim.batch import covers_each

    return sum((BATCH_CPU_S if batch else EVENT_CPU_S) * cfg.n_samples / 122
               for cfg, batch in zip(configs, covers_each(list(configs))))


def local_cluster_pays(cpu_s: float, workers: int) -> bool:
    """Whether rows of ``cpu_s`` seconds of CPU finish sooner on a local cluster of ``workers`` processes than in
    this one: cpu_s / workers + :data:`LOCAL_CLUSTER_COST_S` < cpu_s, i.e. cpu_s > C w / (w - 1) (2.8 s on two
    cores, 1.6 s on eight)."""
    return workers > 1 and cpu_s > LOCAL_CLUSTER_COST_S * workers / (workers - 1)


#: what a pool of forked processes costs in wall time besides its rows' CPU shared over the workers: forking them,
#: each one's first block (its pages copied as it writes them, its caches cold), the lockstep's fixed cost paid
#: once per block and the blocks' trips back. Measured on two quiet cores (docs/batch.md, "Where a sweep runs"):
#: random samples of 800-6400 of bench.toml's rows took 0.31-0.37 s (medians of five) more than half this
#: process's time for them
FORK_COST_S = 0.33


def forked_pool_pays(cpu_s: float, workers: int, cost_s: float = FORK_COST_S) -> bool:
    """Whether work of ``cpu_s`` seconds of CPU finishes sooner on a pool of ``workers`` forked processes than in
    this one: cpu_s / workers + C < cpu_s, i.e. cpu_s > C w / (w - 1), with C = ``cost_s``, the pool's own cost
    (for a sweep's rows :data:`FORK_COST_S`: 0.66 s on two cores, about 2600 of bench.toml's rows)."""
    return workers > 1 and cpu_s > cost_s * workers / (workers - 1)


def can_fork() -> bool:
    """Whether this platform forks a process safely (Linux: elsewhere the system's own libraries can leave a
    forked child unable to run, so the local sweeps go to a local Dask cluster there)."""
    import multiprocessing
    import sys

    return sys.platform.startswith("linux") and "fork" in multiprocessing.get_all_start_methods()


def daemonic() -> bool:
    """Whether this process is a daemonic worker (multiprocessing's or a process pool's), which may not start
    processes of its own: every sweep there runs in the process itself."""
    import multiprocessing

    return multiprocessing.current_process().daemon


def open_engine(scheduler: str | None = None, workers: int | None = None, n_experiments: int | None = None,
                configs: Sequence[ExperimentConfig] | None = None) -> Engine:
    """The engine for ``scheduler``: None, this machine's cores (``workers`` processes, default all cores);
    "inline", this process; "local", a local Dask cluster; else the address of a Dask scheduler.

    On this machine a sweep of fewer than 8 experiments, or one worker, runs in this process; so does one whose
    ``configs`` (when given, and ``workers`` not) would not finish sooner on every core
    (:func:`forked_pool_pays`, :func:`estimated_cpu_s`). The rest runs on a pool forked from this process
    (:class:`ForkEngine`), or where the platform cannot fork (:func:`can_fork`), on a local Dask cluster where
    that finishes sooner (:func:`local_cluster_pays`). A daemonic worker computes in its own process."""
    if scheduler == "inline":
        return Engine()
    if scheduler == "local":
        return _local_cluster(workers or os.cpu_count() or 1)
    if scheduler is None:
        if daemonic():
            return Engine()
        fork = can_fork()
        pays = forked_pool_pays if fork else local_cluster_pays
        small = workers is None and configs is not None and not pays(estimated_cpu_s(configs), os.cpu_count() or 1)
        workers = workers or os.cpu_count() or 1
        if workers == 1 or (n_experiments is not None and n_experiments < 8) or small:
            return Engine()
        return ForkEngine(workers) if fork else _local_cluster(workers)
    return _connect(scheduler)


def _quiet_dask() -> None:
    import logging

    import dask

    dask.config.set({"logging.distributed": "error"})
    for name in ("distributed", "distributed.core", "distributed.worker", "distributed.scheduler",
                 "distributed.nanny", "distributed.comm"):
        logging.getLogger(name).setLevel(logging.ERROR)


# imported once by the fork server, so each worker process starts with the simulation loaded
FORKSERVER_PRELOAD = ("distributed", "numpy", "scipy", "scipy.optimize", "threadpoolctl", "canloop.sim.sweep",
                      "canloop.sim.loop", "canloop.sim.batch", "canloop.config.delays")


def start_fork_server() -> None:
    """Start the fork server the local cluster's workers are forked from (it imports :data:`FORKSERVER_PRELOAD`
    once), unless it runs already."""
    import multiprocessing
    import multiprocessing.forkserver

    # before Dask's first use of the context (distributed.utils.get_mp_context), which sets a preload list of
    # its own: the list the server started with is the one that holds
    multiprocessing.get_context("forkserver").set_forkserver_preload(list(FORKSERVER_PRELOAD))
    multiprocessing.forkserver.ensure_running()


def start_fork_server_for(n_experiments: int, n_samples: int, workers: int | None = None) -> None:
    """:func:`start_fork_server` now when :func:`open_engine` will start a local cluster for ``n_experiments``
    of ``n_samples`` samples each, so that the server's imports (about 1.5 s of CPU) run beside this process's
    work until then (listing the rows, importing distributed). Its rule, with every row costed as the batch
    engine's (a lower bound: a sweep this says no to may still get a cluster, its server started then)."""
    processes = workers or os.cpu_count() or 1
    if can_fork() or daemonic():  # the sweep runs on a forked pool, or in this process: no cluster
        return
    cpu_s = n_experiments * BATCH_CPU_S * n_samples / 122
    if processes > 1 and n_experiments >= 8 and (workers is not None or local_cluster_pays(cpu_s, processes)):
        start_fork_server()


def _local_cluster(workers: int) -> DaskEngine:
    """One single-threaded worker process per core, started by a fork server that has imported canloop once
    (Dask's default, spawn, imports everything again in every worker: about 1 s more to start and 2 s more to
    close on this machine)."""
    import logging
    import warnings

    import dask

    _quiet_dask()
    dask.config.set({"distributed.worker.multiprocessing-method": "forkserver",
                     # no dashboard reads them: the workers' statistical profiler (a stack sample every 10 ms)
                     # and the system monitor's disk counters only cost the cores the sweep runs on
                     "distributed.worker.profile.enabled": False,
                     "distributed.admin.system-monitor.disk": False})
    from distributed import Client, LocalCluster

    start_fork_server()  # or already started (start_fork_server_for)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address=None, worker_dashboard_address=None,
                               silence_logs=logging.ERROR, scheduler_port=0)
        client = Client(cluster)
    return DaskEngine(client, cluster, name=f"local Dask cluster ({workers} workers)")


def _connect(address: str) -> DaskEngine:
    if not address.startswith(("tcp://", "tls://", "inproc://", "ucx://")):
        raise InputError(f"--scheduler {address!r}: give the scheduler's address as tcp://HOST:PORT, or 'local'")
    _quiet_dask()
    import warnings

    from distributed import Client

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            client = Client(address, timeout=CONNECT_TIMEOUT_S)
    except (OSError, TimeoutError) as err:
        reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise InputError(f"--scheduler {address}: cannot reach a Dask scheduler there within "
                         f"{CONNECT_TIMEOUT_S:g} s ({reason[:160]})") from None
    except ValueError as err:
        raise InputError(f"--scheduler {address}: {err}") from None
    try:
        client.wait_for_workers(1, timeout=WORKER_WAIT_S)
    except (TimeoutError, OSError):
        client.close()
        raise InputError(f"--scheduler {address}: the scheduler has no worker after {WORKER_WAIT_S:g} s") from None
    versions = client.run(_worker_version)
    wrong = {w: v for w, v in versions.items() if v != __version__}
    if wrong:
        client.close()
        worker, version = next(iter(wrong.items()))
        raise InputError(f"--scheduler {address}: worker {worker} runs canloop {version}, this is {__version__}: "
                         "install the same canloop on every worker")
    return DaskEngine(client, name=f"Dask cluster at {address}")


def run_configs(configs: Sequence[ExperimentConfig], workers: int | None = None, scheduler: str | None = None,
                progress=None) -> list[dict]:
    """The rows of ``configs``, in their order (what :mod:`canloop.sim.tables` uses)."""
    out: list[dict | None] = [None] * len(configs)
    with open_engine(scheduler, workers, len(configs), configs) as engine:
        for i, row in engine.run(configs):
            out[i] = row
            if progress is not None:
                progress(1)
    return out  # type: ignore[return-value]
