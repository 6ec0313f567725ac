"""Atomic file writes: a temporary name in the same folder, fsync, rename.

A reader never sees half a file, and a write that fails part-way leaves nothing
behind. Temporary names are hidden (``.name.tmp-<pid>``) and never end up in
outputs, so they need not be reproducible.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

__all__ = ["atomic_path", "atomic_write_bytes", "fsync_dir", "temp_name"]


def temp_name(path: Path) -> Path:
    """The hidden temporary sibling of ``path`` used while it is being written."""
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def fsync_dir(folder: Path) -> None:
    """Flush a directory entry (a rename) to disk; a no-op where unsupported."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path to write; on success it replaces ``path`` atomically.

    The caller writes the whole file to the yielded path (any writer that takes a
    path). When the block ends normally the file is fsynced and renamed over
    ``path``; when it raises, the temporary file is removed and ``path`` is left as
    it was.

    Example::

        with atomic_path(root / "markers.parquet") as tmp:
            pyarrow.parquet.write_table(table, tmp)
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_name(path)
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    fsync_dir(path.parent)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_path`)."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
