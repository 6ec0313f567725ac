"""Atomic file writes: a temporary name in the same folder, fsync, rename.

A reader never sees half a file, and a write that fails part-way leaves nothing
behind. Temporary names are hidden (``.name.tmp-<pid>``) and never end up in
outputs, so they need not be reproducible.

Deferred sync: a stage writes its outputs into a staging folder that the store
moves into the root and records in the manifest afterwards. One ``fsync`` per
staged file (and one per folder) costs ~3 ms each on this ext4 disk, several
times a small file's whole ingest, and buys nothing: a crash before the commit
discards the staging folder anyway. Inside :func:`deferred_sync` the atomic
writes below that folder keep their temporary name and rename but skip the
fsyncs; the store makes a whole batch durable at once (:func:`fsync_paths`)
before the manifest names the files (one ``syncfs`` for a batch, where the
OS has it). A deferred file of :data:`START_WRITEBACK_BYTES` or more has its
write-back started as soon as it is complete (Linux ``sync_file_range``,
which does not wait), and a growing one every :data:`WRITEBACK_BYTES`, so
that the disk writes them while the stage computes its other outputs and the
commit's sync finds little left to do (a 100-marker, 60,000-frame ingest
writes ~190 MB; at ~1.5 GB/s that is ~0.13 s).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os
import sys
import threading
from collections.abc import Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

__all__ = ["atomic_path", "atomic_write_buffers", "atomic_write_bytes", "batch_sync", "write_buffers", "deferred_sync", "ensure_dir", "fsync_dir", "fsync_file", "fsync_paths", "start_writeback", "temp_name",
           "SyncAhead", "WritebackPacer"]

# Threads fsyncing a batch of files at once (fsync_paths).
FSYNC_THREADS = 16
# Threads of a SyncAhead: fsyncs of files handed over one unit at a time.
SYNC_AHEAD_THREADS = 4
# A growing deferred file starts the write-back of each this many new bytes (WritebackPacer).
WRITEBACK_BYTES = 8 << 20
# Deferred files at least this large start their write-back when complete (start_writeback): the
# commit's one syncfs then finds them written (smaller ones it writes itself, at no cost worth a call).
START_WRITEBACK_BYTES = 64 << 10
# A batch of at least this many paths on one file system is made durable with one syncfs(2) where the
# OS has it (fsync_paths): one journal commit and one device flush for all of them.
SYNCFS_MIN_PATHS = 8

# Folders (absolute, with a trailing separator) whose writes skip their fsyncs; see deferred_sync.
_DEFERRED: dict[str, int] = {}
_DEFERRED_LOCK = threading.Lock()


@contextlib.contextmanager
def deferred_sync(folder: str | os.PathLike[str]) -> Iterator[None]:
    """Within the block, atomic writes below ``folder`` skip their fsyncs.

    The caller promises to make the folder's files durable later, all at once
    (:func:`fsync_paths`) before anything refers to them; the store does so in
    ``commit``. Process-wide (writer threads of the block are covered) and
    re-entrant.
    """
    key = os.path.join(os.path.abspath(folder), "")
    with _DEFERRED_LOCK:
        _DEFERRED[key] = _DEFERRED.get(key, 0) + 1
    try:
        yield
    finally:
        with _DEFERRED_LOCK:
            _DEFERRED[key] -= 1
            if not _DEFERRED[key]:
                del _DEFERRED[key]


def _deferred(path: str | os.PathLike[str]) -> bool:
    if not _DEFERRED:
        return False
    p = os.path.abspath(path)
    return any(p.startswith(key) or os.path.join(p, "") == key for key in _DEFERRED)


def _libc(name: str, argtypes: tuple):
    """The Linux libc function ``name`` with its argument types, or None (other systems, an old libc)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        fn = getattr(libc, name)
    except (OSError, AttributeError):
        return None
    fn.argtypes = argtypes
    fn.restype = ctypes.c_int
    return fn


_SYNC_FILE_RANGE = _libc("sync_file_range", (ctypes.c_int, ctypes.c_int64, ctypes.c_int64, ctypes.c_uint))
_SYNC_FILE_RANGE_WRITE = 2  # start write-out of dirty pages, do not wait
_SYNCFS = _libc("syncfs", (ctypes.c_int,))


def start_writeback(fd: int) -> None:
    """Start writing an open file's dirty pages to disk without waiting (Linux; elsewhere a no-op).

    Durability still needs an fsync or syncfs; this only lets the disk work
    while the caller computes, so that the later sync returns sooner. Files
    smaller than :data:`START_WRITEBACK_BYTES` are left to the sync alone (one
    more system call would cost a small file more than it saves).
    """
    if _SYNC_FILE_RANGE is None or os.fstat(fd).st_size < START_WRITEBACK_BYTES:
        return
    _SYNC_FILE_RANGE(fd, 0, 0, _SYNC_FILE_RANGE_WRITE)  # a failure only means no head start


class WritebackPacer:
    """Starts the write-back of a deferred file while it is still being written, each :data:`WRITEBACK_BYTES`.

    A large file (a long sequence's MCAP, ~120 MB) whose write-back starts
    only when it is complete still has most of its pages to write when the
    store's commit fsyncs it, ~50 ms at this disk's ~2 GB/s, all of it on the
    critical path; started as the file grows, the disk keeps up with the
    writer. A no-op for files that are not below a :func:`deferred_sync`
    folder (their own fsync comes at close) and where the OS lacks
    ``sync_file_range``.

    Call :meth:`wrote` after each write with the file's size so far.
    """

    def __init__(self, path: str | os.PathLike[str], fd: int | None = None) -> None:
        self._active = _SYNC_FILE_RANGE is not None and _deferred(path)
        self._path = os.fspath(path)
        self._fd = fd
        self._own_fd = False
        self._synced_to = 0

    def wrote(self, size: int) -> None:
        """The file is now ``size`` bytes long: start writing back what is new, once ``WRITEBACK_BYTES`` have piled up."""
        if not self._active or size - self._synced_to < WRITEBACK_BYTES:
            return
        if self._fd is None:
            self._fd, self._own_fd = os.open(self._path, os.O_RDONLY), True
        _SYNC_FILE_RANGE(self._fd, self._synced_to, size - self._synced_to, _SYNC_FILE_RANGE_WRITE)
        self._synced_to = size

    def close(self) -> None:
        if self._own_fd and self._fd is not None:
            os.close(self._fd)
        self._fd = None


def fsync_file(fh) -> None:
    """fsync an open file, or, below a :func:`deferred_sync` folder, only start its write-back."""
    if _deferred(fh.name):
        start_writeback(fh.fileno())
    else:
        os.fsync(fh.fileno())


def fsync_paths(paths: Iterable[str | os.PathLike[str]]) -> None:
    """Make many files and folders durable at once (a folder's fsync makes the renames into it durable).

    A batch of :data:`SYNCFS_MIN_PATHS` or more on one file system takes one
    ``syncfs`` (Linux): every fsync is a journal commit and a device cache
    flush of its own, ~0.13 ms of CPU each on this VM whatever the file's size
    (150 files of a 50-file ingest: ~25 ms, a seventh of the whole run, and
    the workers slowed beside it); one syncfs commits and flushes them all.
    It also writes out other processes' dirty data on that file system, which
    the writers make small for ours by starting each file's write-back when it
    is complete (:func:`start_writeback`). Otherwise, and where syncfs fails,
    an fsync each, on a small thread pool: concurrent fsyncs share the
    journal's commits (~0.3 ms a file here against ~0.7 ms one by one). A
    missing path raises FileNotFoundError either way.
    """
    unique = sorted({os.fspath(p) for p in paths})
    if not unique:
        return
    if len(unique) >= SYNCFS_MIN_PATHS and _SYNCFS is not None and _syncfs_all(unique):
        return
    if len(unique) == 1:
        _fsync_path(unique[0])
        return
    with ThreadPoolExecutor(min(FSYNC_THREADS, len(unique)), thread_name_prefix="grabdata-fsync") as pool:
        list(pool.map(_fsync_path, unique))


def batch_sync() -> bool:
    """Whether :func:`fsync_paths` makes a batch durable with one syncfs here (Linux): then a caller gains
    nothing by fsyncing files ahead of it (:class:`SyncAhead`), since the writers started their write-back."""
    return _SYNCFS is not None


def _syncfs_all(paths: list[str]) -> bool:
    """One syncfs of the file system holding every one of ``paths``; False when they span several or it failed."""
    if len({os.stat(p).st_dev for p in paths}) != 1:
        return False
    fd = os.open(paths[0], os.O_RDONLY)
    try:
        return _SYNCFS(fd) == 0
    finally:
        os.close(fd)


class SyncAhead:
    """fsyncs started as soon as files are complete, on background threads, and waited for all at once.

    The runner hands over each finished unit's staged files while the next
    units compute; an fsync mostly waits for the disk, so the waits overlap
    the work instead of adding up at the commit (a folder of 50 small C3D
    files: the commit's fsyncs of their 150 outputs took ~67 ms on their own,
    an eighth of the whole ingest). :meth:`wait` returns once every file
    handed over is durable, raising the first error. Usable as a context
    manager; its threads end with it. Where :func:`batch_sync` holds, the
    runner needs none: the commit's one syncfs covers the files.
    """

    def __init__(self, threads: int = SYNC_AHEAD_THREADS) -> None:
        self._threads = threads
        self._pool: ThreadPoolExecutor | None = None
        self._jobs: list = []

    def add(self, paths: Iterable[str | os.PathLike[str]]) -> None:
        """Start fsyncing ``paths`` (files or folders) now, one after the other on one thread (a unit's few
        files: a job per file cost the driver more in futures than the fsyncs it overlapped)."""
        if self._pool is None:
            self._pool = ThreadPoolExecutor(self._threads, thread_name_prefix="grabdata-sync-ahead")
        self._jobs.append(self._pool.submit(_fsync_all, list(paths)))

    def wait(self) -> None:
        """Block until every path handed over so far is durable."""
        jobs, self._jobs = self._jobs, []
        for job in jobs:  # each waited for, so that none is still running when one raised
            job.exception()
        for job in jobs:
            job.result()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        self._jobs = []

    def __enter__(self) -> SyncAhead:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _fsync_all(paths: list) -> None:
    for p in paths:
        _fsync_path(p)


def _fsync_path(p: str | os.PathLike[str]) -> None:
    """Open and fsync a file or folder; a folder whose file system refuses fsync is fine (nothing to flush there)."""
    fd = os.open(p, os.O_RDONLY)
    try:
        os.fsync(fd)
    except OSError:
        if not os.path.isdir(p):
            raise
    finally:
        os.close(fd)


def temp_name(path: Path) -> Path:
    """The hidden temporary sibling of ``path`` used while it is being written."""
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def fsync_dir(folder: Path) -> None:
    """Flush a directory entry (a rename) to disk; a no-op where unsupported or deferred."""
    if _deferred(folder):
        return
    with contextlib.suppress(OSError):  # a folder that cannot be opened (Windows) has nothing to flush
        _fsync_path(folder)


def ensure_dir(folder: str | os.PathLike[str]) -> None:
    """Make ``folder`` and its parents unless it exists.

    Looked up first: ``mkdir`` of a folder that exists still takes its
    parent's lock before failing, and so waits behind every file being
    created there, which waits in turn for the journal commit of a
    concurrent fsync (0.4 ms a call in a small-file ingest, more than its
    Parquet encoding).
    """
    if not os.path.isdir(folder):
        os.makedirs(folder, exist_ok=True)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path to write; on success it replaces ``path`` atomically.

    The caller writes the whole file to the yielded path (any writer that takes a
    path). When the block ends normally the file is fsynced (unless deferred:
    :func:`deferred_sync`) and renamed over ``path``; when it raises, the temporary file is removed and ``path`` is left as
    it was.

    Example::

        with atomic_path(root / "markers.parquet") as tmp:
            pyarrow.parquet.write_table(table, tmp)
    """
    path = Path(path)
    ensure_dir(path.parent)
    tmp = temp_name(path)
    try:
        yield tmp
        deferred = _deferred(path)
        if not deferred or tmp.stat().st_size >= START_WRITEBACK_BYTES:
            with open(tmp, "rb+") as fh:
                (start_writeback if deferred else os.fsync)(fh.fileno())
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


def atomic_write_buffers(path: str | os.PathLike[str], buffers: list, *, hasher=None) -> None:
    """Write the concatenation of ``buffers`` (bytes-likes) to ``path`` atomically, without joining them.

    ``hasher`` (an object with ``update(bytes-like)``, optional) is fed the
    same bytes in order: the caller's content hash without reading the file
    back.
    """
    with atomic_path(path) as tmp:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)
        try:
            write_buffers(fd, buffers)
        finally:
            os.close(fd)
    if hasher is not None:
        for b in buffers:
            hasher.update(b)


def _iov_max() -> int:
    try:
        return max(1, int(os.sysconf("SC_IOV_MAX")))
    except (AttributeError, OSError, ValueError):
        return 1024  # POSIX's minimum is 16; Linux and macOS have 1024


_IOV_MAX = _iov_max()


def write_buffers(fd: int, buffers: list) -> None:
    """Write bytes-likes, in order, to an open file descriptor: one ``os.writev`` per :data:`_IOV_MAX` of them where
    the OS has it (the pieces reach the page cache without being joined first), going on after a short write (a
    signal, a full disk: the next call raises); elsewhere joined, then written."""
    views = [memoryview(b).cast("B") for b in buffers]
    if not hasattr(os, "writev"):
        views = [memoryview(b"".join(views))]
    while views:
        batch = views[:_IOV_MAX]
        written = os.writev(fd, batch) if hasattr(os, "writev") else os.write(fd, batch[0])
        if written == 0 and any(len(v) for v in batch):
            raise OSError(f"fd {fd}: write wrote nothing")
        while views and written >= len(views[0]):
            written -= len(views.pop(0))
        if written:
            views[0] = views[0][written:]
