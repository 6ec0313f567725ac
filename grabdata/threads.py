"""Long-lived thread pools shared by a process, safe across ``fork``.

Starting a thread costs ~0.1 ms on a quiet machine and several ms on a loaded
one; a stage that opens a pool per file (ingest writes its tables on one
thread while the MCAP is written on another) paid that 50 times for a folder
of 50 files. A pool from :func:`shared_pool` lives as long as the process.

Pipeline workers are forked from the driver, and a forked child inherits the
parent's pool objects but none of their threads: work submitted to such a pool
would wait forever. The pools are therefore kept per process id and made anew
in a child.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

__all__ = ["shared_pool"]

_POOLS: dict[tuple[int, str, int], ThreadPoolExecutor] = {}
_LOCK = threading.Lock()


def shared_pool(name: str, workers: int) -> ThreadPoolExecutor:
    """The process's pool called ``name`` with ``workers`` threads (made on first use, and again after a fork)."""
    key = (os.getpid(), name, int(workers))
    pool = _POOLS.get(key)
    if pool is None:
        with _LOCK:
            pool = _POOLS.get(key)
            if pool is None:
                for stale in [k for k in _POOLS if k[0] != key[0]]:
                    del _POOLS[stale]  # a parent's pool: its threads are not in this process
                pool = _POOLS[key] = ThreadPoolExecutor(max_workers=workers, thread_name_prefix=f"grabdata-{name}")
    return pool
