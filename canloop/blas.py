"""One BLAS thread for a block of small-matrix work (:func:`one_blas_thread`), by threadpoolctl.

Contract: inside the block every BLAS the process has loaded (numpy's and scipy's OpenBLAS each) runs one thread,
and the previous counts are restored after it, also on an exception. Results are the same to the bit (canloop's
matrices are far below OpenBLAS's threading thresholds; the compensators' table is compared in docs/batch.md).

Why: on two cores with another process busy, OpenBLAS's idle threads spin against the one that works. A 3 x 3
``scipy.linalg.expm`` measured 12-14 ms with the default two threads at a load of 5-8, against 19-23 us with one
(benchmarks/bench_lqg.py says the same of the LQG's design).

May import: the standard library, numpy, scipy and threadpoolctl. Imported by: canloop.sim.comparison,
canloop.sim.batch, canloop.diagnosis.diagnose and the command line (cli/app.py).
"""

from __future__ import annotations

import contextlib


_CONTROLLER = []  # threadpoolctl's ThreadpoolController, made once (finding the libraries takes milliseconds)


@contextlib.contextmanager
def one_blas_thread():
    """Run the block with one BLAS thread (threadpoolctl's ``ThreadpoolController.limit(1, "blas")``), then
    restore. The libraries are found once per process, after numpy's and scipy's linear algebra are loaded; a
    block then costs about 25 us."""
    if not _CONTROLLER:
        import numpy.linalg  # noqa: F401 - both OpenBLAS libraries loaded before they are looked for
        import scipy.linalg  # noqa: F401
        from threadpoolctl import ThreadpoolController

        _CONTROLLER.append(ThreadpoolController())
    with _CONTROLLER[0].limit(limits=1, user_api="blas"):
        yield
