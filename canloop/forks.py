"""One computation's independent tasks shared with processes forked from this one (:func:`fork_map`): the
diagnosis's candidate fits and held-out folds on the machine's other cores.

Contract: ``fork_map(fn, items, jobs)`` returns ``[fn(x) for x in items]``, the same values to the bit: a forked
process is this one's copy (its imports, its caches, the function and its arguments, never pickled), and only a
task's result comes back, pickled. This process computes tasks too; the tasks are taken in their order, one at a
time, by whichever process is free (a pipe holds their indices). A forked process that dies or raises leaves its
tasks not sent back to this process, which computes them after the others (an exception is then raised here, as
the serial loop raises it). What a task changes in a forked process's memory (a memo a fit fills) is not seen
here: a task must be a pure function of what it inherits, as the diagnosis's fits are (their memos hold what
recomputing gives). A computation inside a forked process's task runs serially (no forks of forks).

Why not :class:`canloop.sim.engine.ForkedPool`: its executor costs about 20 ms a map against about 5 ms here
(one fork per other process; this process computes as well), and a record's diagnosis maps some twenty times.

May import: the standard library. Imported by: :mod:`canloop.diagnosis.selection` (the maps),
:mod:`canloop.diagnosis.diagnose` (the command's default count, :func:`available_cores`).
"""

from __future__ import annotations

import os
import pickle
import signal
import struct
import threading
from typing import Callable, Sequence

#: a forked process's tasks run their own maps serially
_FORKED = False

_TOKEN = struct.Struct("<i")


def available_cores() -> int:
    """The cores this process may run on (its affinity, where the platform says; else the machine's)."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except AttributeError:  # not Linux
        return max(os.cpu_count() or 1, 1)


def fork_map(fn: Callable, items: Sequence, jobs: int) -> list:
    """``[fn(x) for x in items]`` computed by this process and up to ``jobs - 1`` processes forked from it (see
    the module docstring); serially where ``jobs`` < 2, for fewer than two items, inside a forked process's task,
    where the platform cannot fork, and in a process that runs other threads (a thread holding a lock when the
    process forks leaves it held forever in the copy)."""
    n = len(items)
    jobs = min(jobs, n)
    if jobs < 2 or _FORKED or not hasattr(os, "fork") or threading.active_count() > 1:
        return [fn(x) for x in items]
    tokens_r, tokens_w = os.pipe()
    os.write(tokens_w, b"".join(_TOKEN.pack(i) for i in range(n)))  # n small: within the pipe's buffer
    os.close(tokens_w)  # every index written: a read at the end sees end-of-file
    children: dict[int, int] = {}  # pid -> the read end of its results' pipe
    results: dict[int, object] = {}
    try:
        for _ in range(jobs - 1):
            r, w = os.pipe()
            pid = os.fork()
            if pid == 0:  # pragma: no cover - a forked process; its results are what the tests compare
                os.close(r)
                _child(fn, items, tokens_r, w)
            os.close(w)
            children[pid] = r
        for i in _taken(tokens_r):
            results[i] = fn(items[i])
        for pid, r in children.items():
            with os.fdopen(r, "rb") as f:
                children[pid] = -1  # closed by the with
                try:
                    results.update(pickle.load(f))
                except (EOFError, pickle.UnpicklingError):  # it died before sending: its tasks are computed below
                    pass
            os.waitpid(pid, 0)
        children.clear()
    finally:
        os.close(tokens_r)
        for pid, r in children.items():  # interrupted (Ctrl-C, an exception here): the others stop now
            if r >= 0:
                os.close(r)
            try:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
            except (ProcessLookupError, ChildProcessError):
                pass
    return [results[i] if i in results else fn(items[i]) for i in range(n)]


def _taken(tokens_r: int):
    """The indices of the tasks this process takes, one at a time, until none is left (a read of one index from
    a pipe is atomic: no two processes get the same one)."""
    while True:
        b = os.read(tokens_r, _TOKEN.size)
        if len(b) < _TOKEN.size:
            return
        yield _TOKEN.unpack(b)[0]


def _child(fn: Callable, items: Sequence, tokens_r: int, w: int) -> None:  # pragma: no cover - see fork_map
    """A forked process: the tasks it takes, their results pickled to ``w``, then its end without this
    interpreter's exit handlers (they are the parent's: its buffers, its temporary files)."""
    global _FORKED
    _FORKED = True
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a terminal's Ctrl-C reaches the group: the parent decides
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    out = {}
    code = 0
    try:
        for i in _taken(tokens_r):
            try:
                out[i] = fn(items[i])
            except BaseException:  # the parent computes it again and raises there
                break
        with os.fdopen(w, "wb") as f:
            pickle.dump(out, f, protocol=pickle.HIGHEST_PROTOCOL)
    except BaseException:
        code = 1
    finally:
        os._exit(code)
