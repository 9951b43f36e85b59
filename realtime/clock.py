"""Soft real time for the node processes: one shared time base, absolute-deadline sleeps, process preparation.

Time base
    Every process of a run reads ``CLOCK_MONOTONIC`` (``time.monotonic_ns``, the same clock in every process of
    the host, immune to wall-clock steps). The launcher picks the start instant ``t0`` a little in the future
    and hands it to all nodes; experiment time is ``t = (monotonic - t0) * speed`` seconds, so ``--speed S``
    runs the whole loop S times faster (a sampling period of h / S of wall time) and every node, the plant and
    the recording still speak experiment seconds (the paper's h = 0.33 s, tau_k, the ISE window).

Sleeping to an absolute deadline
    :func:`sleep_until_ns` sleeps with ``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`` (libc through ctypes,
    which releases the GIL) to ``spin_ns`` before the deadline, then busy-waits the rest on ``monotonic_ns``.
    The deadline is absolute, so a late wake-up never shifts the following ones (no drift: t_k = t0 + k h / S,
    never accumulated). The kernel's wake-up latency (timer slack, scheduler) lands inside the spin window
    instead of after the deadline. ``timer_slack`` is set to 1 ns for the process (SCHED_OTHER's default is
    50 us).

Process preparation (:func:`prepare_process`)
    ``prctl(PR_SET_NAME)`` so ``ps``/``top``/``pgrep`` show the node (:data:`PROCESS_TITLES`), ``PR_SET_PDEATHSIG``
    so a node never outlives its launcher, ``gc.collect(); gc.freeze()`` after start-up so that the cyclic
    collector does not walk the start-up objects inside the loop, and in the loop's nodes ``gc.disable()`` (their
    steps make no cycles) and ``mlockall`` (:func:`lock_memory`), and, when permitted, ``SCHED_FIFO`` at a
    per-node priority and a CPU affinity. Each step reports what it did, or why not (:class:`RealtimeReport`),
    and the report goes into the recording: measured, not assumed.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import errno
import gc
import os
import signal
import time
from dataclasses import asdict, dataclass, field
from typing import Any

CLOCK_MONOTONIC = 1
TIMER_ABSTIME = 1
PR_SET_PDEATHSIG = 1
PR_SET_NAME = 15
PR_SET_TIMERSLACK = 29

#: Default busy-wait tail before a deadline: longer than the usual wake-up latency of a loaded 2-core machine
#: under SCHED_OTHER, short enough to cost nothing (0.2 ms of 330 ms).
DEFAULT_SPIN_NS = 200_000

#: The kernel's comm name of each process (at most 15 bytes: ``canloop-controller`` would be cut, so the long
#: names are abbreviated here rather than by the kernel). ``pgrep -l canloop`` lists a whole run.
PROCESS_TITLES = {
    "plant": "canloop-plant",
    "sensor": "canloop-sensor",
    "controller": "canloop-control",
    "actuator": "canloop-actuate",
    "recorder": "canloop-record",
    "launcher": "canloop-run",
}

#: SCHED_FIFO priorities: the instants that define the loop (sampling, actuation) above the plant, which
#: answers them, above the controller, whose latency only shortens the slack before t_k + tau_k. The recorder
#: stays SCHED_OTHER: it must never take the CPU from the loop.
FIFO_PRIORITY = {"sensor": 80, "actuator": 80, "plant": 70, "controller": 60}
#: the SCHED_FIFO priority a loop node drops to for what it does after its sample's output (:func:`below_the_loop`):
#: below every loop node's, so that the nodes its output wakes run first, and above SCHED_OTHER (the recorder, the
#: machine's other work)
BOOKKEEPING_PRIORITY = 50


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


_libc = None


def _lib():
    global _libc
    if _libc is None:
        _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        _libc.clock_nanosleep.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec),
                                          ctypes.POINTER(_Timespec)]
        _libc.prctl.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong]
    return _libc


def sleep_until_ns(deadline_ns: int, spin_ns: int = DEFAULT_SPIN_NS, should_stop=None) -> int:
    """Sleep until ``time.monotonic_ns() >= deadline_ns``; returns the monotonic reading on return.

    Coarse part: absolute ``clock_nanosleep`` to ``deadline_ns - spin_ns`` (retried on EINTR unless
    ``should_stop()`` says to give up, e.g. after SIGTERM); fine part: busy-wait. Returns at once (with the
    current reading) if the deadline has passed.
    """
    now = time.monotonic_ns()
    coarse = deadline_ns - spin_ns
    if now < coarse:
        lib = _lib()
        ts = _Timespec(coarse // 1_000_000_000, coarse % 1_000_000_000)
        while True:
            rc = lib.clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, ctypes.byref(ts), None)
            if rc != errno.EINTR:
                break
            if should_stop is not None and should_stop():
                return time.monotonic_ns()
    while True:
        now = time.monotonic_ns()
        if now >= deadline_ns:
            return now


class Clock:
    """Experiment time of a run: ``t = (monotonic_ns - t0_ns) * speed / 1e9`` seconds (module docstring)."""

    def __init__(self, t0_ns: int, speed: float = 1.0, spin_ns: int = DEFAULT_SPIN_NS, should_stop=None):
        if not speed > 0:
            raise ValueError(f"speed must be > 0, got {speed!r}")
        self.t0_ns = int(t0_ns)
        self.speed = float(speed)
        self.spin_ns = int(spin_ns)
        self.should_stop = should_stop

    def now(self) -> float:
        return (time.monotonic_ns() - self.t0_ns) * self.speed / 1e9

    def experiment_time(self, monotonic_ns: int) -> float:
        return (monotonic_ns - self.t0_ns) * self.speed / 1e9

    def monotonic_ns(self, t: float) -> int:
        """The monotonic reading at which experiment time is ``t``."""
        return self.t0_ns + round(t * 1e9 / self.speed)

    def wall_seconds_until(self, t: float) -> float:
        """Wall seconds from now until experiment time ``t`` (negative once it has passed)."""
        return (self.monotonic_ns(t) - time.monotonic_ns()) / 1e9

    def sleep_until(self, t: float, spin_ns: int | None = None) -> float:
        """Sleep until experiment time ``t`` (absolute deadline, busy-wait tail of ``spin_ns``, the clock's own
        when None; 0: none); returns the time on waking."""
        spin = self.spin_ns if spin_ns is None else spin_ns
        return self.experiment_time(sleep_until_ns(self.monotonic_ns(t), spin, self.should_stop))


# --- process preparation ----------------------------------------------------------------------------------


@dataclass
class RealtimeReport:
    """What :func:`prepare_process` did to this process, and why not where it could not."""

    pid: int
    name: str
    comm: str | None = None
    scheduler: str = "SCHED_OTHER"
    priority: int | None = None
    affinity: list[int] = field(default_factory=list)
    gc_frozen: int | None = None
    gc_disabled: bool = False
    memory_locked: bool = False
    timer_slack_ns: int | None = None
    parent_death_signal: str | None = None
    notes: list[str] = field(default_factory=list)

    def to_json(self) -> dict:
        return asdict(self)


def set_process_name(title: str) -> bool:
    """prctl(PR_SET_NAME): the comm name ``ps -e``, ``top`` and ``pgrep`` show (15 bytes at most)."""
    buf = ctypes.create_string_buffer(title.encode()[:15])  # kept alive across the call
    try:
        return _lib().prctl(PR_SET_NAME, ctypes.addressof(buf), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def process_comm(pid: int | str = "self") -> str | None:
    try:
        with open(f"/proc/{pid}/comm") as fh:
            return fh.read().strip()
    except OSError:
        return None


def set_parent_death_signal(sig: int = signal.SIGTERM) -> bool:
    """prctl(PR_SET_PDEATHSIG): this process gets ``sig`` when its parent dies (no orphaned nodes)."""
    try:
        return _lib().prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def parse_cpu_list(text: str) -> list[int]:
    """``"0,2-3"`` -> [0, 2, 3] (the kernel's cpu-list syntax)."""
    cpus: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        lo, sep, hi = part.partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise ValueError(f"CPU list {text!r}: {part!r} is not N or N-M")
        cpus.update(range(int(lo), int(hi if sep else lo) + 1))
    if not cpus:
        raise ValueError(f"CPU list {text!r} is empty")
    return sorted(cpus)


#: the loop CPUs claimed by the runs on this host: {launcher pid: cpu}, under an flock (:func:`claim_loop_cpu`)
LOOP_CPU_CLAIMS = "canloop-loop-cpus.json"


def _claims_path():
    import tempfile
    from pathlib import Path

    return Path(tempfile.gettempdir()) / LOOP_CPU_CLAIMS


def _update_claims(change) -> Any:
    """Read the claims file under an exclusive flock, drop the claims of launchers that are gone, apply
    ``change(claims) -> result``, write it back; returns the result (None when the file cannot be used)."""
    import fcntl
    import json

    path = _claims_path()
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        with os.fdopen(os.dup(fd), "r+") as fh:
            try:
                claims = {int(pid): int(cpu) for pid, cpu in json.loads(fh.read() or "{}").items()}
            except (ValueError, AttributeError):
                claims = {}
            claims = {pid: cpu for pid, cpu in claims.items()
                      if process_comm(pid) == PROCESS_TITLES["launcher"] or pid == os.getpid()}
            result = change(claims)
            fh.seek(0)
            fh.truncate()
            fh.write(json.dumps({str(pid): cpu for pid, cpu in claims.items()}))
        return result
    except OSError:
        return None
    finally:
        os.close(fd)


def claim_loop_cpu(pid: int | None = None) -> int | None:
    """The CPU this run's loop (plant, sensor, controller, actuator) goes on under ``--affinity auto``: the one
    the fewest other live runs on this host have claimed, the last on a tie (so one run alone is where it always
    was). Claimed for launcher ``pid`` (default: this process) until :func:`release_loop_cpu` or its death.
    None on a 1-CPU machine or when the claims file cannot be used.

    Why: two runs whose loops share one CPU under SCHED_FIFO delay each other's sampling and actuation instants
    (the lower-numbered priorities of one run wait for the other's); on two CPUs each loop has one to itself and
    its recorder runs on the other run's CPU, below that run's SCHED_FIFO loop."""
    available = sorted(os.sched_getaffinity(0))
    if len(available) < 2:
        return None
    me = os.getpid() if pid is None else pid

    def choose(claims: dict[int, int]) -> int:
        claims.pop(me, None)
        taken = [cpu for cpu in claims.values()]
        cpu = min(reversed(available), key=taken.count)
        claims[me] = cpu
        return cpu

    return _update_claims(choose)


def release_loop_cpu(pid: int | None = None) -> None:
    me = os.getpid() if pid is None else pid
    _update_claims(lambda claims: claims.pop(me, None))


def affinity_for(name: str, policy: str, loop_cpu: int | None = None) -> list[int] | None:
    """The CPUs a node is pinned to under ``policy``: ``none`` (no pinning), ``auto`` (the four loop processes,
    plant, sensor, controller and actuator, on the last CPU and the recorder on the others; nothing on a 1-CPU
    machine), or a cpu list applied to every node.

    Why ``auto`` puts the loop on one CPU: the loop is a chain (sensor -> plant -> sensor -> bus -> controller
    -> bus -> actuator -> plant) in which one process runs at a time, and a SCHED_FIFO task woken by another
    is pushed to a different CPU when it can be, which on a virtual machine costs an inter-processor interrupt
    and an idle exit at every hop (measured here: 77 us per AF_UNIX round trip unpinned against 7 us on one
    CPU). On one CPU the woken node simply runs when the waker blocks.

    ``loop_cpu``: the CPU the launcher claimed for this run's loop (:func:`claim_loop_cpu`: with several runs at
    once, each loop on its own CPU); None: the last CPU.
    """
    if policy == "none":
        return None
    available = sorted(os.sched_getaffinity(0))
    if policy == "auto":
        if len(available) < 2:
            return None
        loop = [loop_cpu] if loop_cpu in available else available[-1:]
        if name in ("sensor", "actuator", "plant", "controller"):
            return loop
        return [c for c in available if c not in loop]
    wanted = parse_cpu_list(policy)
    return [c for c in wanted if c in available] or None


def prepare_process(name: str, rt: str = "auto", affinity: str = "none", loop_cpu: int | None = None) -> RealtimeReport:
    """Name the process, tie it to its parent, set timer slack, affinity and (``rt`` = ``auto``) SCHED_FIFO.

    Call it after start-up, with the loop's objects built and warmed up: it ends with ``gc.freeze()``.
    Every refusal is a note in the report, never an exception: the run goes on in SCHED_OTHER and says so.
    """
    report = RealtimeReport(pid=os.getpid(), name=name)
    global _initial_affinity
    if _initial_affinity is None:
        _initial_affinity = sorted(os.sched_getaffinity(0))
    title = PROCESS_TITLES.get(name, f"canloop-{name}")
    if set_process_name(title):
        report.comm = process_comm()
    else:
        report.notes.append("prctl(PR_SET_NAME) failed: ps shows the python command line only")
    if set_parent_death_signal(signal.SIGTERM):
        report.parent_death_signal = "SIGTERM"
    try:
        if _lib().prctl(PR_SET_TIMERSLACK, 1, 0, 0, 0) == 0:
            report.timer_slack_ns = 1
    except (OSError, AttributeError):
        report.notes.append("prctl(PR_SET_TIMERSLACK) failed: wake-ups may be up to 50 us late")

    cpus = affinity_for(name, affinity, loop_cpu)
    if cpus:
        try:
            os.sched_setaffinity(0, cpus)
        except OSError as err:
            report.notes.append(f"CPU affinity {cpus} refused ({err.strerror})")
    try:
        report.affinity = sorted(os.sched_getaffinity(0))
    except OSError:
        pass

    priority = FIFO_PRIORITY.get(name)
    if rt == "off":
        report.notes.append("SCHED_FIFO not requested (--rt off)")
    elif priority is None:
        report.notes.append(f"{name} stays SCHED_OTHER by design (it must not take the CPU from the loop)")
    else:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            report.scheduler, report.priority = "SCHED_FIFO", priority
            global _fifo_priority
            _fifo_priority = priority
        except PermissionError:
            report.notes.append(
                "SCHED_FIFO not permitted (needs root, CAP_SYS_NICE or an rtprio limit in "
                "/etc/security/limits.conf): running SCHED_OTHER, expect more jitter under load")
        except (OSError, AttributeError) as err:
            report.notes.append(f"SCHED_FIFO unavailable ({err}): running SCHED_OTHER")

    if name in FIFO_PRIORITY and rt != "off":
        lock_memory(report)
    gc.collect()
    gc.freeze()
    report.gc_frozen = gc.get_freeze_count()
    if name in FIFO_PRIORITY:
        # the loop's steps allocate no reference cycles (measured: gc.collect() finds 0 unreachable objects after
        # 100 samples of the controller's and the actuator's drivers), so the cyclic collector has nothing to do
        # in the loop but walk the young objects at a moment of its choosing, inside a sample
        gc.disable()
        report.gc_disabled = True
    return report


MCL_CURRENT, MCL_FUTURE = 1, 2


def lock_memory(report: RealtimeReport) -> None:
    """``mlockall(MCL_CURRENT | MCL_FUTURE)``: every page mapped now is faulted in and locked, and every page
    mapped later is locked when it is (no major fault, no page reclaimed, inside a sample). Refused without
    CAP_IPC_LOCK when the process maps more than RLIMIT_MEMLOCK (8 MB by default, a Python process with numpy
    maps far more): then a note, and the pages fault in as the loop touches them (the warm-up touched them
    first)."""
    try:
        rc = _lib().mlockall(MCL_CURRENT | MCL_FUTURE)
    except (OSError, AttributeError) as err:
        report.notes.append(f"mlockall unavailable ({err}): memory not locked")
        return
    if rc == 0:
        report.memory_locked = True
        return
    err = ctypes.get_errno()
    report.notes.append(f"mlockall refused ({os.strerror(err)}; needs CAP_IPC_LOCK or a larger RLIMIT_MEMLOCK): "
                        "memory not locked, pages may fault in the loop")


_initial_affinity: list[int] | None = None
_fifo_priority: int | None = None  # this process's SCHED_FIFO priority from prepare_process (None: not SCHED_FIFO)


@contextlib.contextmanager
def below_the_loop():
    """Run the body at :data:`BOOKKEEPING_PRIORITY` when this process runs SCHED_FIFO (:func:`prepare_process`),
    then at its own priority again; a no-op otherwise (SCHED_OTHER: the scheduler decides, as before). For work
    after a sample's output that the nodes it wakes must not wait for (the sensor's record and heartbeat behind
    its Measurement frame): they run as soon as the body lowers the priority, the body when they are done. Two
    ``sched_setscheduler`` calls, a few microseconds."""
    global _fifo_priority
    own = _fifo_priority
    try:
        if own is not None:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(BOOKKEEPING_PRIORITY))
    except OSError:
        own = None  # refused: the body runs at the node's own priority, as before
    try:
        yield
    finally:
        if own is not None:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(own))
            except OSError:  # cannot happen once permitted; the node then stays below the loop, and stops trying
                _fifo_priority = None


def relax() -> None:
    """Back to SCHED_OTHER on every CPU: a node that has finished its part of the loop calls this before it
    tears down, so that its exit (interpreter finalisation, tens of milliseconds) never delays a node that is
    still working on the same CPU. The cyclic collector is on again."""
    global _fifo_priority
    _fifo_priority = None
    gc.enable()
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass
    try:
        if _initial_affinity:
            os.sched_setaffinity(0, _initial_affinity)
    except OSError:
        pass


class StopFlag:
    """Set by SIGTERM/SIGINT (:meth:`install`): the node's loops check it and shut down cleanly."""

    def __init__(self) -> None:
        self.signal: int | None = None

    def __bool__(self) -> bool:
        return self.signal is not None

    def __call__(self) -> bool:
        return self.signal is not None

    def set(self, signum: int = signal.SIGTERM) -> None:
        self.signal = signum

    def install(self, signals=(signal.SIGTERM, signal.SIGINT, signal.SIGHUP)) -> "StopFlag":
        for sig in signals:
            signal.signal(sig, lambda signum, _frame: self.set(signum))
        return self


#: set by the test guest (scripts/vcan-vm.sh) in every command it runs
EMULATED_CPU_ENV = "CANLOOP_IN_VCANVM"
#: printed beside every timing figure measured there
EMULATED_TIMING_NOTE = ("timing measured on an emulated CPU (the QEMU test guest of scripts/vcan-vm.sh, Python 10-40x "
                        "slower than on the host): not the host's timing; this run shows behaviour only")


def emulated_cpu() -> bool:
    """Whether this process runs in canloop's emulated test guest (QEMU TCG), whose timing is not the host's."""
    return bool(os.environ.get(EMULATED_CPU_ENV))
