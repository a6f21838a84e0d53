"""numpy's BLAS held to one thread while our own threads run (threadpoolctl)."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator
from typing import Any

_lock = threading.Lock()
_depth = 0
_limiter: Any = None


@contextlib.contextmanager
def single_thread() -> Iterator[None]:
    """Hold numpy's BLAS to one thread while a run is active (restored when the last run ends).

    Our threads (query workers, the build's helpers) and KISS-ICP's TBB pool are the parallelism: BLAS
    pools inside them oversubscribe the cores, and OpenBLAS called from two threads at once splits
    its work differently from call to call, so results change in the last bit (a point then lands in
    another voxel). threadpoolctl's limit is process-wide, so nested or parallel runs share one limiter.
    """
    global _depth, _limiter
    with _lock:
        _depth += 1
        if _depth == 1:
            from threadpoolctl import threadpool_limits

            _limiter = threadpool_limits(limits=1, user_api="blas")
    try:
        yield
    finally:
        with _lock:
            _depth -= 1
            if _depth == 0 and _limiter is not None:
                _limiter.restore_original_limits()
                _limiter = None
