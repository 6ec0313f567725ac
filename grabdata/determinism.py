"""Deterministic torch: a fixed intra-op thread count (and deterministic algorithms) for a block.

Reductions split over threads add in an order that depends on the thread count;
with one thread (the default) the same inputs give byte-identical outputs. Every
grabdata stage that must be reproducible runs its torch work inside
:func:`torch_fixed`.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch

__all__ = ["torch_fixed"]


@contextlib.contextmanager
def torch_fixed(threads: int = 1, *, deterministic_algorithms: bool = True) -> Iterator[None]:
    """Inside: ``threads`` torch threads (and, by default, deterministic algorithms); the previous settings after."""
    old_threads = torch.get_num_threads()
    old_det = torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(threads)
    if deterministic_algorithms:
        torch.use_deterministic_algorithms(True)
    try:
        yield
    finally:
        if deterministic_algorithms:
            torch.use_deterministic_algorithms(old_det)
        torch.set_num_threads(old_threads)
