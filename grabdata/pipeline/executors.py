"""Executors: where work units run. One small interface, a local process pool and Ray.

An executor maps a top-level function over argument tuples and yields the
results as they finish (in any order: the runner commits each one as it comes,
and the manifest it writes is sorted, so the order never shows in the output).
"""

from __future__ import annotations

import multiprocessing
import os
import pickle
import sys
import traceback
from collections.abc import Callable, Iterator, Sequence
from multiprocessing.connection import wait
from typing import Any, Protocol

from grabdata.errors import InputError
from grabdata.threads import set_unit_threads

__all__ = ["Executor", "LocalExecutor", "RayExecutor", "WorkerDied", "make_executor", "EXECUTORS"]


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
        yield from _pool_map(fn, args, workers, share)

    def close(self) -> None:
        pass


class WorkerDied(RuntimeError):
    """A pool worker ended (killed, out of memory, crashed) while it ran a unit."""


class _RemoteTraceback(Exception):
    """The worker-side traceback of an exception re-raised in the driver (as its ``__cause__``)."""

    def __str__(self) -> str:
        return self.args[0]


def _pool_map(fn: Callable[..., Any], args: Sequence[tuple], workers: int, share: int) -> Iterator[Any]:
    """``fn(*a)`` for every ``a`` on ``workers`` processes, results as they finish.

    Each worker holds one pipe and one task at a time, and gets the next one
    when it sends its result: no feeder or manager threads, no futures (a
    ``ProcessPoolExecutor`` cost the driver ~0.25 ms of CPU a task, which on a
    2-core machine the workers lose; a 50-file ingest spent ~15 ms of the
    driver's time in it). The first exception a task raises is re-raised here,
    its worker-side traceback as its cause; the remaining work is dropped and
    the workers stopped (a unit writes only into its staging folder, which the
    runner clears).
    """
    ctx = multiprocessing.get_context()  # fork on Linux, as ProcessPoolExecutor's default
    pipes, idle, busy = [], [], {}
    todo = iter(args)
    try:
        for _ in range(workers):
            mine, theirs = ctx.Pipe()
            proc = ctx.Process(target=_serve, args=(theirs, share), name="grabdata-worker")
            proc.start()
            theirs.close()
            pipes.append(mine)
            idle.append((mine, proc))

        def feed(conn, proc) -> None:
            task = next(todo, None)
            if task is None:
                idle.append((conn, proc))
            else:
                conn.send((fn, task))
                busy[conn] = (proc, task)

        starting, idle[:] = idle[:], []
        for conn, proc in starting:
            feed(conn, proc)
        while busy:
            for conn in wait(list(busy)):
                proc, task = busy.pop(conn)
                try:
                    ok, value = conn.recv()
                except (EOFError, OSError):
                    proc.join(1)
                    raise WorkerDied(f"a pool worker (pid {proc.pid}) ended with exit code {proc.exitcode} while running "
                                     f"{fn.__name__}{_brief(task)}; out of memory? try fewer workers (--workers)") from None
                if not ok:
                    exc, remote = value
                    raise exc from _RemoteTraceback(remote)
                feed(conn, proc)
                yield value
    finally:
        for proc, _ in busy.values():  # stopped early (an error, or the caller stopped iterating)
            proc.terminate()
        for conn in pipes:  # the others wait for their next task: told to stop (and their pipes closed)
            _send_quietly(conn, None)
            conn.close()
        # Not joined here: a worker's exit (its address space torn down) took ~3 ms that the runner's
        # commit would wait for; multiprocessing reaps finished children at the next process start,
        # active_children() and interpreter exit.


def _serve(conn, share: int) -> None:
    """A pool worker: run tasks from ``conn`` until it says stop (None) or closes."""
    _worker_init(share)
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError, KeyboardInterrupt):
            return
        if task is None:
            return
        fn, a = task
        try:
            reply = (True, fn(*a))
        except KeyboardInterrupt:  # Ctrl-C reaches the whole process group: the driver stops the run
            return
        except BaseException as exc:  # sent back: the driver decides
            reply = (False, (exc, traceback.format_exc()))
        try:
            conn.send(reply)
        except (pickle.PicklingError, TypeError, AttributeError) as exc:  # a result or an exception that does not pickle
            conn.send((False, (RuntimeError(f"{fn.__name__}: its {'result' if reply[0] else 'exception'} cannot be sent "
                                            f"back from the worker ({exc})"), traceback.format_exc())))
        except OSError:  # the driver is gone (stopped, or killed): nothing left to do
            return


def _send_quietly(conn, message) -> None:
    try:
        conn.send(message)
    except (OSError, ValueError):  # the worker is gone already
        pass


def _brief(task: tuple) -> str:
    text = repr(task)
    return f"({text[1:-1][:120]})" if len(text) > 2 else "()"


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
