"""numba, where it is importable, and the launch rule for the library's compiled batch
kernels (the QP interior point and active set here, the simulator's and the lower level's
kernels in :mod:`blct`). Without numba, ``njit`` is the identity and ``AVAILABLE`` is False,
so every caller keeps its torch path.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Literal, TypeVar

_F = TypeVar("_F", bound=Callable[..., Any])

# The one kernel switch of both packages (``NativeOptions.kernel``, the simulator's, the
# rows' and the geometry's ``kernel=``): "auto" runs the compiled kernel where it applies
# (numba importable, CPU tensors, no gradient), "torch" forces torch, "numba" requires the
# kernel (an error where it cannot run).
Kernel = Literal["auto", "torch", "numba"]
KERNELS: tuple[str, ...] = ("auto", "torch", "numba")


def check_kernel(kernel: object, where: str = "kernel") -> None:
    """Raise ValueError unless ``kernel`` is one of :data:`KERNELS` (a bool, the old
    ``compiled=`` spelling, included)."""
    if not isinstance(kernel, str) or kernel not in KERNELS:
        raise ValueError(f"{where} must be auto|torch|numba, not {kernel!r}")

if TYPE_CHECKING:
    # For the type checker a kernel keeps its Python signature (numba's Dispatcher type
    # does not describe the compiled call), and prange is range.
    import numba

    AVAILABLE: bool
    prange = range

    def njit(*args: Any, **kwargs: Any) -> Callable[[_F], _F]: ...
else:
    try:
        import numba
        from numba import njit, prange

        AVAILABLE = True
    except ImportError:  # pragma: no cover - numba is a dependency; keep working without it
        AVAILABLE = False
        prange = range

        def njit(*args, **kwargs):
            def wrap(fn):
                return fn

            return wrap

# Below this many instances per thread a batch kernel runs on one thread: splitting would
# cost more in thread wake-ups than it saves (and single environments never start a pool).
MIN_PER_THREAD = 128


_POOL_PID: int | None = None  # the process in which the kernels first ran multi-threaded


def kernel_threads(n: int) -> int:
    """Threads for a compiled batch kernel over ``n`` instances.

    Follows ``torch.get_num_threads()``, so one setting governs torch and the kernels (and
    benchmarks at "1 thread" are single-threaded throughout), capped by numba's pool and
    by ``n / MIN_PER_THREAD``. Sets numba's thread count when more than one is used.

    A process forked after its parent ran multi-threaded kernels stays single-threaded:
    numba's ``omp`` layer (GNU OpenMP, the default on Linux without TBB) cannot start a
    parallel region there (the child would be terminated or hang).
    """
    global _POOL_PID
    if not AVAILABLE or n < 2 * MIN_PER_THREAD:  # one thread whatever the settings: no query
        return 1
    import torch

    pool = numba.config.NUMBA_NUM_THREADS  # type: ignore[attr-defined]  # set at import
    threads = min(torch.get_num_threads(), pool,
                  n // MIN_PER_THREAD)
    if threads <= 1:
        return 1
    pid = os.getpid()
    if _POOL_PID is None:
        _POOL_PID = pid
    elif _POOL_PID != pid and numba.threading_layer() == "omp":
        return 1
    numba.set_num_threads(threads)
    return threads


def launch(serial, parallel, n: int, *args) -> None:
    """Run ``serial(*args)`` or, with more than one :func:`kernel_threads`,
    ``parallel(threads, *args)`` (the same per-instance code over contiguous chunks)."""
    threads = kernel_threads(n)
    if threads > 1:
        parallel(threads, *args)
    else:
        serial(*args)


__all__ = ["AVAILABLE", "MIN_PER_THREAD", "kernel_threads", "launch", "njit", "prange"]
