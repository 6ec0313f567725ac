"""Executors: where work units run. One small interface, a local process pool and Ray.

An executor maps a top-level function over argument tuples and yields the
results as they finish (in any order: the runner commits each one as it comes,
and the manifest it writes is sorted, so the order never shows in the output).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any, Protocol

from grabdata.errors import InputError
from grabdata.threads import set_unit_threads

__all__ = ["Executor", "LocalExecutor", "RayExecutor", "make_executor", "EXECUTORS"]


class Executor(Protocol):
    name: str

    def map_unordered(self, fn: Callable[..., Any], args: Sequence[tuple]) -> Iterator[Any]: ...

    def close(self) -> None: ...


def _worker_init(unit_threads: int = 1) -> None:
    """Start of every pool worker: its share of the cores, and one torch intra-op thread, set before any torch op.

    Workers are forked from a driver whose torch (OpenMP) thread pool may already
    be running (a synthetic capture, a fit in this process); a forked child that
    enters that pool waits forever for threads it does not have. One thread per
    worker is also the right split when there is a worker per core, and what the
    stages' determinism assumes (:func:`grabdata.determinism.torch_fixed`).
    A worker whose driver has not imported torch (``grabdata ingest``) does not
    import it either (~1.5 s a worker): the environment tells a later import.
    """
    set_unit_threads(unit_threads)
    os.environ["OMP_NUM_THREADS"] = "1"
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)


class LocalExecutor:
    """A process pool over work units on this machine (the default: all cores).

    With one worker, or one unit, work runs in this process: no start-up cost, and
    tracebacks stay readable.
    """

    name = "local"

    def __init__(self, workers: int | None = None):
        self.workers = max(1, workers or os.cpu_count() or 1)

    def map_unordered(self, fn, args):
        if self.workers == 1 or len(args) <= 1:
            for a in args:
                yield fn(*a)
            return
        workers = min(self.workers, len(args))
        share = max(1, (os.cpu_count() or 1) // workers)
        with ProcessPoolExecutor(max_workers=workers, initializer=_worker_init, initargs=(share,)) as pool:
            futures = [pool.submit(fn, *a) for a in args]
            for fut in as_completed(futures):
                yield fut.result()

    def close(self) -> None:
        pass


class RayExecutor:
    """Ray tasks, on a local Ray instance or a cluster (``address``; needs the extra ``grabdata[ray]``).

    Workers must see the dataset root at the same path (a shared file system on a
    cluster): they write their staged outputs there and the driver commits them.
    """

    name = "ray"

    def __init__(self, address: str | None = None, workers: int | None = None):
        try:
            import ray
        except ImportError:
            raise InputError("the Ray executor needs Ray: pip install 'grabdata[ray]'") from None
        self._ray = ray
        self._owns = not ray.is_initialized()
        if self._owns:
            kwargs: dict[str, Any] = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
            if address:
                kwargs["address"] = address
            else:
                kwargs["num_cpus"] = workers or os.cpu_count() or 1
            ray.init(**kwargs)

    def map_unordered(self, fn, args):
        ray = self._ray
        remote = ray.remote(num_cpus=1)(fn)
        pending = [remote.remote(*a) for a in args]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield ray.get(done[0])

    def close(self) -> None:
        if self._owns:
            self._ray.shutdown()


EXECUTORS = {"local": LocalExecutor, "ray": RayExecutor}


def make_executor(name: str = "local", *, workers: int | None = None, address: str | None = None) -> Executor:
    if name == "local":
        if address:
            raise InputError("--address is for the Ray executor: add --executor ray")
        return LocalExecutor(workers)
    if name == "ray":
        return RayExecutor(address=address, workers=workers)
    raise InputError(f"unknown executor {name!r}; choose one of: {', '.join(EXECUTORS)}")
