"""One BLAS thread for the diagnosis's small matrices (:func:`single_threaded_blas`).

Contract: the block runs with every loaded OpenBLAS (numpy's and scipy's) set to one thread, and the previous
counts are restored after it, also on an exception; off Linux nothing changes. Results are the same either way.

May import: the standard library only. Imported by: :mod:`.diagnose`.
"""

from __future__ import annotations

import contextlib

_BLAS_SETTERS = ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads", "openblas_set_num_threads64_",
                 "openblas_set_num_threads")

_BLAS_GETTERS = ("scipy_openblas_get_num_threads64_", "scipy_openblas_get_num_threads", "openblas_get_num_threads64_",
                 "openblas_get_num_threads")


def _loaded_openblas() -> list[tuple]:
    """(get, set) ctypes functions of every OpenBLAS the process has loaded (numpy and scipy each ship one)."""
    import ctypes
    import os

    try:
        with open("/proc/self/maps") as maps:
            paths = sorted({line.split()[-1] for line in maps if "openblas" in line.rsplit("/", 1)[-1].lower()})
    except OSError:  # not Linux: leave the thread counts alone
        return []
    found = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path, mode=os.RTLD_NOLOAD | os.RTLD_LAZY)
        except OSError:
            continue
        get = next((getattr(lib, n) for n in _BLAS_GETTERS if hasattr(lib, n)), None)
        put = next((getattr(lib, n) for n in _BLAS_SETTERS if hasattr(lib, n)), None)
        if get is not None and put is not None:
            get.restype = ctypes.c_int
            found.append((get, put))
    return found


@contextlib.contextmanager
def single_threaded_blas():
    """Run the block with one BLAS thread, then restore the previous counts.

    Diagnosis works on matrices of a few hundred rows, where OpenBLAS's threads gain little on a quiet machine and
    lose a lot on a busy one: with two cores and another process running, a 182 x 182 ``eigh`` takes 12 ms with
    two threads (they spin waiting for each other) against 2.7 ms with one. The results are the same.
    """
    libs = _loaded_openblas()
    before = [get() for get, _ in libs]
    for _, put in libs:
        put(1)
    try:
        yield
    finally:
        for (_, put), n in zip(libs, before):
            put(n)
