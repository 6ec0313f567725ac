"""Shared thread pools: one per process, and a working one again in a forked child."""

from __future__ import annotations

import multiprocessing
import os

import pytest

from grabdata.threads import shared_pool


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
