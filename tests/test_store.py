"""The dataset root: manifest, lock, atomic commits, validation."""

import json
import multiprocessing as mp
import os
import time

import pytest

from grabdata.errors import StoreError
from grabdata.io.atomic import atomic_path
from grabdata.store import Artifact, Store, hash_file


def stage_file(store, unit, rel, data=b"hello"):
    staged = store.staging(unit)
    (staged / rel).parent.mkdir(parents=True, exist_ok=True)
    (staged / rel).write_bytes(data)
    art = Artifact(path=rel, table="blob", schema="blob/1", hash=hash_file(staged / rel), size=len(data), stage="test", unit=unit, inputs={"x": "1"})
    return staged, art


def test_commit_moves_files_and_records_them(tmp_path):
    store = Store(tmp_path)
    with store.lock():
        staged, art = stage_file(store, "u1", "blobs/a.bin")
        store.commit(staged, [art])
    assert (tmp_path / "blobs/a.bin").read_bytes() == b"hello"
    assert store.artifacts()["blobs/a.bin"] == art
    assert not staged.exists()
    doc = json.loads((tmp_path / "manifest.json").read_text())
    assert list(doc["artifacts"]) == ["blobs/a.bin"]


def test_manifest_is_independent_of_commit_order(tmp_path):
    roots = []
    for order in (["a", "b", "c"], ["c", "a", "b"]):
        store = Store(tmp_path / "".join(order))
        with store.lock():
            for u in order:
                staged, art = stage_file(store, u, f"blobs/{u}.bin", u.encode())
                store.commit(staged, [art])
        roots.append((store.root / "manifest.json").read_bytes())
    assert roots[0] == roots[1]


def test_recommitting_a_unit_drops_its_stale_artifacts(tmp_path):
    store = Store(tmp_path)
    with store.lock():
        staged, a = stage_file(store, "u1", "blobs/old.bin")
        store.commit(staged, [a])
        staged, b = stage_file(store, "u1", "blobs/new.bin")
        store.commit(staged, [b], replace_unit=("test", "u1"))
    assert set(store.artifacts()) == {"blobs/new.bin"}
    assert not (tmp_path / "blobs/old.bin").exists()


@pytest.mark.parametrize("bad", ["../escape.bin", "/etc/passwd", "a/../../b", ".staging/x"])
def test_paths_leaving_the_root_are_refused(tmp_path, bad):
    store = Store(tmp_path)
    with pytest.raises(StoreError, match="outside the dataset root"):
        store.path(bad)
    doc = {"format": "grabdata.manifest/1", "artifacts": {bad: {"table": "t", "schema": "t/1", "hash": "0", "size": 0, "stage": "s", "unit": "u"}}}
    (tmp_path / "manifest.json").write_text(json.dumps(doc))
    with pytest.raises(StoreError, match="outside the dataset root"):
        store.artifacts()


def test_validate_names_missing_changed_and_orphan_files(tmp_path):
    store = Store(tmp_path)
    with store.lock():
        for u in ("a", "b"):
            staged, art = stage_file(store, u, f"blobs/{u}.bin", u.encode())
            store.commit(staged, [art])
    assert store.validate() == []
    (tmp_path / "blobs/a.bin").write_bytes(b"changed")
    (tmp_path / "blobs/b.bin").unlink()
    (tmp_path / "blobs/orphan.bin").write_bytes(b"?")
    problems = "\n".join(store.validate())
    assert "blobs/a.bin: content differs" in problems
    assert "blobs/b.bin: missing" in problems
    assert "blobs/orphan.bin: not in the manifest" in problems


def test_atomic_path_leaves_nothing_when_the_writer_fails(tmp_path):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("disk full")
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]


def test_atomic_write_buffers_survives_short_writes_and_hashes_what_it_wrote(tmp_path, monkeypatch):
    """Buffers go out whole even when writev writes only part of them; the hasher sees exactly the file's bytes."""
    from grabdata.io import atomic
    from grabdata.store import content_hasher

    buffers = [b"abc", memoryview(b"defghij"), bytearray(b""), b"k" * 5000, memoryview(bytes(range(256)) * 3)[7:]]
    real = os.writev
    calls = []

    def short(fd, views):  # at most 1000 bytes a call, cut inside a buffer
        calls.append(len(views))
        data = b"".join(bytes(v) for v in views)[:1000]
        return real(fd, [data])

    monkeypatch.setattr(os, "writev", short)
    h = content_hasher()
    atomic.atomic_write_buffers(tmp_path / "f.bin", buffers, hasher=h)
    expected = b"".join(bytes(b) for b in buffers)
    assert (tmp_path / "f.bin").read_bytes() == expected and len(calls) > 5
    assert h.hexdigest() == hash_file(tmp_path / "f.bin")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.bin"]


def _hold_lock(root, ready, release):
    with Store(root).lock():
        ready.set()
        release.wait(10)


def test_a_second_writer_waits_or_names_the_holder(tmp_path):
    ctx = mp.get_context("spawn")
    ready, release = ctx.Event(), ctx.Event()
    p = ctx.Process(target=_hold_lock, args=(str(tmp_path), ready, release))
    p.start()
    try:
        assert ready.wait(30)
        with pytest.raises(StoreError, match=rf"locked by pid {p.pid}"):
            with Store(tmp_path).lock(timeout=0.3):
                pass
        release.set()
        t0 = time.monotonic()
        with Store(tmp_path).lock(timeout=20):
            pass
        assert time.monotonic() - t0 < 20
    finally:
        release.set()
        p.join(10)


def _commit_many(root, prefix, n):
    store = Store(root)
    for i in range(n):
        with store.lock():
            staged, art = stage_file(store, f"{prefix}{i}", f"blobs/{prefix}{i}.bin", os.urandom(64))
            store.commit(staged, [art])


def test_two_processes_writing_one_root_never_corrupt_it(tmp_path):
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_commit_many, args=(str(tmp_path), p, 15)) for p in ("a", "b")]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    store = Store(tmp_path)
    assert len(store.artifacts()) == 30
    assert store.validate() == []


def _record_fsyncs(monkeypatch):
    """The paths that os.fsync is called on (Linux: the fd's /proc link)."""
    seen: list[str] = []
    real = os.fsync

    def spy(fd):
        seen.append(os.path.realpath(f"/proc/self/fd/{fd}"))
        return real(fd)

    monkeypatch.setattr(os, "fsync", spy)
    return seen


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="needs /proc to name fsynced files")
def test_staged_writes_defer_their_fsyncs_to_the_commit(tmp_path, monkeypatch):
    """Inside deferred_sync a staged write skips fsync; the commit then fsyncs the file, its new folders and the manifest."""
    from grabdata.io.atomic import atomic_write_bytes, deferred_sync

    store = Store(tmp_path / "root")
    seen = _record_fsyncs(monkeypatch)
    with store.lock():
        area = store.staging_area("test")
        with deferred_sync(area):
            atomic_write_bytes(area / "blobs/x=1/a.bin", b"hello")
            atomic_write_bytes(tmp_path / "outside.bin", b"durable now")
        assert not any("a.bin" in p for p in seen), seen  # deferred
        assert any("outside.bin" in p for p in seen)  # not below the staged folder: synced at once
        seen.clear()
        art = Artifact(path="blobs/x=1/a.bin", table="blob", schema="blob/1", hash=hash_file(area / "blobs/x=1/a.bin"), size=5, stage="test", unit="u")
        store.commit_many([(area, [art], None)], cleanup=False)
    root = os.path.realpath(tmp_path / "root")
    for p in ("blobs/x=1/a.bin", "blobs/x=1", "blobs", ""):
        assert os.path.join(root, p).rstrip("/") in seen, (p, seen)
    assert any(p.endswith("manifest.json") or ".manifest.json.tmp" in p for p in seen)
    assert (tmp_path / "root/blobs/x=1/a.bin").read_bytes() == b"hello"


def test_large_deferred_files_start_their_writeback_early(tmp_path, monkeypatch):
    """A deferred write of START_WRITEBACK_BYTES or more starts its write-back (no wait) when complete; a small one does not."""
    from grabdata.io import atomic

    started: list[int] = []
    monkeypatch.setattr(atomic, "START_WRITEBACK_BYTES", 1000)
    real = atomic.start_writeback
    monkeypatch.setattr(atomic, "start_writeback", lambda fd: (started.append(os.fstat(fd).st_size), real(fd)))
    seen = _record_fsyncs(monkeypatch)
    area = tmp_path / "staging"
    with atomic.deferred_sync(area):
        atomic.atomic_write_bytes(area / "big.bin", b"x" * 5000)
        atomic.atomic_write_bytes(area / "small.bin", b"x" * 10)
    assert started == [5000]
    assert not any("big.bin" in p for p in seen)  # started, not waited for: the commit's fsync makes it durable
    assert (area / "big.bin").stat().st_size == 5000


def test_a_growing_deferred_file_starts_its_writeback_as_it_grows(tmp_path, monkeypatch):
    """WritebackPacer: below a deferred folder, each WRITEBACK_BYTES written start their write-back (a range, no wait); elsewhere nothing."""
    from grabdata.io import atomic

    if atomic._SYNC_FILE_RANGE is None:
        pytest.skip("no sync_file_range on this OS")
    calls: list[tuple[int, int]] = []
    real = atomic._SYNC_FILE_RANGE
    monkeypatch.setattr(atomic, "WRITEBACK_BYTES", 1000)
    monkeypatch.setattr(atomic, "_SYNC_FILE_RANGE", lambda fd, start, n, flags: (calls.append((start, n)), real(fd, start, n, flags))[1])
    area = tmp_path / "staging"
    area.mkdir()

    def grow(path):
        with open(path, "wb") as f:
            pacer = atomic.WritebackPacer(path)
            for size in (400, 1200, 1500, 2600, 3000):
                f.write(b"x" * (size - f.tell()))
                f.flush()
                pacer.wrote(size)
            pacer.close()

    grow(tmp_path / "durable.bin")  # not deferred: its own fsync comes at close
    assert calls == []
    with atomic.deferred_sync(area):
        grow(area / "staged.bin")
    assert calls == [(0, 1200), (1200, 1400)]


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="needs /proc to name fsynced files")
def test_sync_ahead_makes_every_file_durable_before_wait_returns(tmp_path, monkeypatch):
    """SyncAhead fsyncs what it is handed on its threads; wait() returns once all are done and raises the first failure."""
    from grabdata.io.atomic import SyncAhead

    files = [tmp_path / f"f{i}.bin" for i in range(6)]
    for f in files:
        f.write_bytes(b"data")
    seen = _record_fsyncs(monkeypatch)
    with SyncAhead(threads=3) as ahead:
        ahead.add(files[:4])
        ahead.add(files[4:])
        ahead.wait()
        assert sorted(seen) == sorted(os.path.realpath(f) for f in files)
        ahead.add([tmp_path / "missing.bin", files[0]])
        with pytest.raises(FileNotFoundError):
            ahead.wait()
        ahead.wait()  # the failure was reported once; nothing is pending


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="needs /proc to name fsynced files")
def test_a_commit_of_files_synced_ahead_syncs_only_the_folders(tmp_path, monkeypatch):
    """commit_many(files_synced=True): the runner made the staged files durable; the renames' folders and the manifest still are synced."""
    from grabdata.io.atomic import atomic_write_bytes, deferred_sync

    store = Store(tmp_path / "root")
    with store.lock():
        area = store.staging_area("test")
        with deferred_sync(area):
            atomic_write_bytes(area / "blobs/x=1/a.bin", b"hello")
        seen = _record_fsyncs(monkeypatch)
        art = Artifact(path="blobs/x=1/a.bin", table="blob", schema="blob/1", hash=hash_file(area / "blobs/x=1/a.bin"), size=5, stage="test", unit="u")
        store.commit_many([(area, [art], None)], cleanup=False, files_synced=True)
    root = os.path.realpath(tmp_path / "root")
    assert os.path.join(root, "blobs/x=1/a.bin") not in seen
    for p in ("blobs/x=1", "blobs", ""):
        assert os.path.join(root, p).rstrip("/") in seen, (p, seen)
    assert any(p.endswith("manifest.json") or ".manifest.json.tmp" in p for p in seen)
    assert Store(tmp_path / "root").validate() == []


def test_ensure_dir_makes_missing_folders_and_leaves_existing_ones(tmp_path, monkeypatch):
    from grabdata.io.atomic import ensure_dir

    ensure_dir(tmp_path / "a/b/c")
    assert (tmp_path / "a/b/c").is_dir()
    made = []
    monkeypatch.setattr(os, "makedirs", lambda *a, **k: made.append(a))
    ensure_dir(tmp_path / "a/b/c")  # exists: not even asked for
    assert made == []
    (tmp_path / "file").write_text("x")
    monkeypatch.undo()
    with pytest.raises(FileExistsError):
        ensure_dir(tmp_path / "file")  # a file in the way is an error, not a folder


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="needs /proc to name fsynced files")
def test_a_batch_is_made_durable_with_one_syncfs_and_a_few_paths_with_an_fsync_each(tmp_path, monkeypatch):
    """fsync_paths: SYNCFS_MIN_PATHS or more paths on one file system → one syncfs and no fsync; fewer → an fsync
    each; a missing path raises either way; where syncfs fails, or without it (other systems, where the runner
    syncs ahead with SyncAhead), an fsync each."""
    from grabdata.io import atomic

    if atomic._SYNCFS is None:
        pytest.skip("no syncfs here")
    files = [tmp_path / f"f{i}.bin" for i in range(atomic.SYNCFS_MIN_PATHS)]
    for f in files:
        f.write_bytes(b"data")
    syncs: list[str] = []
    real = atomic._SYNCFS
    monkeypatch.setattr(atomic, "_SYNCFS", lambda fd: (syncs.append(os.path.realpath(f"/proc/self/fd/{fd}")), real(fd))[1])
    seen = _record_fsyncs(monkeypatch)
    atomic.fsync_paths(files + [tmp_path])
    assert len(syncs) == 1 and seen == []
    atomic.fsync_paths(files[:3])
    assert len(syncs) == 1 and sorted(seen) == sorted(os.path.realpath(f) for f in files[:3])
    with pytest.raises(FileNotFoundError):
        atomic.fsync_paths(files + [tmp_path / "missing.bin"])
    with pytest.raises(FileNotFoundError):
        atomic.fsync_paths([tmp_path / "missing.bin"])
    monkeypatch.setattr(atomic, "_SYNCFS", lambda fd: (syncs.append(fd), -1)[1])  # syncfs failed: an fsync each
    seen.clear()
    atomic.fsync_paths(files)
    assert sorted(seen) == sorted(os.path.realpath(f) for f in files)
    monkeypatch.setattr(atomic, "_SYNCFS", lambda fd: (syncs.append(os.path.realpath(f"/proc/self/fd/{fd}")), real(fd))[1])

    assert atomic.batch_sync()
    syncs.clear(), seen.clear()
    monkeypatch.setattr(atomic, "_SYNCFS", None)  # elsewhere: fsynced ahead on the threads
    assert not atomic.batch_sync()
    with atomic.SyncAhead() as ahead:
        ahead.add(files)
        ahead.wait()
    assert syncs == [] and sorted(seen) == sorted(os.path.realpath(f) for f in files)


def test_an_ingest_commit_is_one_syncfs_and_its_large_files_start_their_writeback_when_written(tmp_path, monkeypatch):
    """The runner's commit of many staged files: one syncfs for their bytes and their folders (no file fsynced on
    its own), and the large ones (the markers Parquet, the MCAP) had their write-back started by the writer; the
    root validates."""
    from grabdata.io import atomic
    from grabdata.io.c3d_writer import write_c3d
    from grabdata.pipeline.executors import LocalExecutor
    from grabdata.pipeline.runner import run_stage

    if atomic._SYNCFS is None or atomic._SYNC_FILE_RANGE is None:
        pytest.skip("no syncfs / sync_file_range here")
    import numpy as np

    rng = np.random.default_rng(0)
    for i in range(4):
        write_c3d(tmp_path / "cap" / "s1" / f"mug_lift_{i + 1}.c3d", rng.uniform(-500, 500, (800, 20, 3)), [f"M{j}" for j in range(20)], 120.0)
    syncs, started = [], []
    real_sync, real_start = atomic._SYNCFS, atomic.start_writeback
    monkeypatch.setattr(atomic, "_SYNCFS", lambda fd: (syncs.append(fd), real_sync(fd))[1])
    monkeypatch.setattr(atomic, "start_writeback", lambda fd: (started.append(os.fstat(fd).st_size), real_start(fd)))
    seen = _record_fsyncs(monkeypatch)
    report = run_stage("ingest", Store(tmp_path / "root"), {"sources": [str(tmp_path / "cap")]}, executor=LocalExecutor(1), progress=False)
    assert len(report.ran) == 4
    assert len(syncs) >= 1
    assert not [p for p in seen if p.endswith((".parquet", ".mcap"))], seen  # only the manifest is fsynced alone
    assert sum(1 for n in started if n >= atomic.START_WRITEBACK_BYTES) >= 8  # markers + MCAP of each file
    assert Store(tmp_path / "root").validate() == []


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="needs /proc to name fsynced files")
def test_without_syncfs_the_runner_fsyncs_each_staged_file_ahead_of_the_commit(tmp_path, monkeypatch):
    """Other systems (no syncfs): every output is fsynced on its own, and the root validates."""
    from grabdata.io import atomic
    from grabdata.io.c3d_writer import write_c3d
    from grabdata.pipeline.executors import LocalExecutor
    from grabdata.pipeline.runner import run_stage
    import numpy as np

    rng = np.random.default_rng(0)
    for i in range(3):
        write_c3d(tmp_path / "cap" / "s1" / f"mug_lift_{i + 1}.c3d", rng.uniform(-500, 500, (200, 10, 3)), [f"M{j}" for j in range(10)], 120.0)
    monkeypatch.setattr(atomic, "_SYNCFS", None)
    seen = _record_fsyncs(monkeypatch)
    run_stage("ingest", Store(tmp_path / "root"), {"sources": [str(tmp_path / "cap")]}, executor=LocalExecutor(1), progress=False)
    store = Store(tmp_path / "root")
    synced = {os.path.basename(p) for p in seen}
    assert {os.path.basename(a.path) for a in store.artifacts().values()} <= synced  # staged names are the same
    assert store.validate() == []
