"""The one process setup for processes that compute on untrusted meshes (API query children, workers), and
their memory ceiling (`limit_address_space`).

Three steps, in this order: pin the thread-count variables (before numpy/numba are imported), limit the
BLAS/OpenMP/numba pools that are already loaded, and cap the decoders that parse untrusted files. This module
imports only ``os`` at the top, so it is safe to import before numpy.
"""

from __future__ import annotations

import os

# One compute thread per process: several processes with default BLAS/numba pools on few cores thrash.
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


def harden_decoders() -> None:
    """Process-wide decoder limits for parsing untrusted meshes: texture images are capped at 64 Mpixel
    (Pillow raises ``DecompressionBombError`` past twice its limit; trimesh then drops the texture)."""
    try:
        from PIL import Image
    except ImportError:
        return
    Image.MAX_IMAGE_PIXELS = 32 * 1024 * 1024


def prepare_compute_process(preload: tuple[str, ...] = ()) -> None:
    """The whole setup for a process that parses and describes untrusted meshes.

    ``preload`` names modules to import between pinning the environment and limiting the loaded pools (a
    worker loads trimesh once at start rather than inside its first job).
    """
    import importlib

    pin_environment()
    for module in preload:
        importlib.import_module(module)
    harden_decoders()
    pin_loaded_libraries()


def limit_address_space(memory_mb: int) -> None:
    """Cap this process's address space at ``memory_mb`` MB (``RLIMIT_AS``; 0: no cap). An allocation past it
    raises ``MemoryError`` in numpy/scipy/numba instead of the kernel's OOM killer taking whatever it picks."""
    import resource

    if memory_mb > 0:
        ceiling = memory_mb * 1024 * 1024
        resource.setrlimit(resource.RLIMIT_AS, (ceiling, ceiling))
