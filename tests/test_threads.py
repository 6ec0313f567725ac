"""Shared thread pools: one per process, and a working one again in a forked child."""

from __future__ import annotations

import multiprocessing
import os

import pytest

from grabdata.threads import made_ahead, shared_pool


def test_the_pool_is_shared_within_a_process():
    assert shared_pool("t", 1) is shared_pool("t", 1)
    assert shared_pool("t", 1) is not shared_pool("t", 2)
    assert shared_pool("t", 1).submit(lambda: 41 + 1).result() == 42


def _child_uses_the_pool(_):
    return shared_pool("t", 1).submit(os.getpid).result(timeout=20)


@pytest.mark.skipif("fork" not in multiprocessing.get_all_start_methods(), reason="needs fork")
def test_a_forked_child_gets_a_pool_with_threads():
    shared_pool("t", 1).submit(lambda: None).result()  # the parent's thread is running
    with multiprocessing.get_context("fork").Pool(1) as pool:
        child = pool.map(_child_uses_the_pool, [0])[0]
    assert child != os.getpid()


def test_made_ahead_builds_the_first_here_and_each_next_one_on_the_pool_one_ahead():
    import threading

    started: dict[int, str] = {}
    lock = threading.Lock()

    def make(i):
        with lock:
            started[i] = threading.current_thread().name
        return i * i

    got = []
    for value in made_ahead(make, [0, 1, 2, 3], shared_pool("t-ahead", 1)):
        got.append(value)
        k = len(got) - 1  # the consumer holds item k: item k + 1 may be under way, k + 2 may not
        with lock:
            assert max(started) <= k + 1
    assert got == [0, 1, 4, 9]
    assert started[0] == threading.current_thread().name
    assert all(started[i].startswith("grabdata-t-ahead") for i in (1, 2, 3))


def test_made_ahead_leaves_nothing_running_when_the_caller_stops_early():
    import time

    events: list[str] = []

    def make(i):
        events.append(f"start {i}")
        if i == 1:
            time.sleep(0.2)  # still being made when the caller stops
        events.append(f"done {i}")
        return i

    gen = made_ahead(make, [0, 1, 2], shared_pool("t-ahead-stop", 1))
    assert next(gen) == 0
    gen.close()
    assert "start 2" not in events
    assert "start 1" not in events or "done 1" in events  # cancelled, or waited for


def test_made_ahead_makes_a_single_item_in_the_caller_and_passes_errors_on():
    import threading

    assert list(made_ahead(lambda i: threading.current_thread().name, [0], shared_pool("t-ahead", 1))) == [threading.current_thread().name]
    assert list(made_ahead(lambda i: i, [], shared_pool("t-ahead", 1))) == []

    made = []

    def make(i):
        made.append(i)
        if i == 2:
            raise ValueError("bad row group")
        return i

    with pytest.raises(ValueError, match="bad row group"):
        list(made_ahead(make, [0, 1, 2, 3, 4], shared_pool("t-ahead", 1)))
    assert 4 not in made  # nothing was made beyond the one ahead of the failure


def _share() -> int:
    from grabdata.threads import unit_threads

    return unit_threads()


def test_a_pool_worker_gets_its_share_of_the_cores_and_the_driver_all_of_them(monkeypatch):
    from grabdata.pipeline.executors import LocalExecutor
    from grabdata.threads import UNIT_THREADS_ENV, unit_threads

    monkeypatch.delenv(UNIT_THREADS_ENV, raising=False)
    cores = os.cpu_count() or 1
    assert unit_threads() == cores
    shares = list(LocalExecutor(2).map_unordered(_share, [(), ()]))
    assert shares == [max(1, cores // 2)] * 2
    assert unit_threads() == cores  # the driver's own budget is untouched
    monkeypatch.setenv(UNIT_THREADS_ENV, "3")
    assert unit_threads() == 3
    monkeypatch.setenv(UNIT_THREADS_ENV, "zero")  # garbage: ignored
    assert unit_threads() == cores
