"""One compute thread per process: several processes with default BLAS/numba pools on few cores thrash."""

from __future__ import annotations

import os

THREAD_VARIABLES = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "NUMBA_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "NUMEXPR_NUM_THREADS",
)


def pin_environment(env: dict[str, str] | None = None) -> dict[str, str]:
    """Set the thread-count variables (before numpy/numba are imported); returns the mapping it changed."""
    target = os.environ if env is None else env
    for name in THREAD_VARIABLES:
        target.setdefault(name, "1")
    return target  # type: ignore[return-value]


def pin_loaded_libraries() -> None:
    """Limit the BLAS/OpenMP pools that are already loaded (threadpoolctl keeps the limit for the process),
    and numba's pool when numba is loaded.

    Measured (issue 4): two processes on two cores with OpenBLAS's default threads each ran the eigen solve
    and K-SVD 15-25x slower than with one thread each (oversubscribed BLAS threads spin-wait on each other).
    numba's own pool is a second source of the same fight: its kernels decide serial vs threaded per call
    (``sparseshape.sparse.SERIAL_BELOW``), and with one thread they never wake a pool at all.
    """
    import sys

    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1)
    if "numba" in sys.modules:
        import numba

        numba.set_num_threads(1)  # per thread; NUMBA_NUM_THREADS=1 (pin_environment) covers the whole process
