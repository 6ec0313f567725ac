"""The C kernel of the MCAP marker writer (grabdata/io/_mcap_kernel.c) against the numpy path.

The numpy path of :meth:`grabdata.io.mcap.McapSequenceWriter.write_markers`
is the reference (itself checked against a per-message writer in
tests/test_mcap.py); the kernel must give the same file, byte for byte, for
every layout of the inputs, chunk size, compression, CRC setting and thread
count. Also here: the kernel's argument checks, and the hand-encoded records
around the chunks against ``mcap.records``' own encoder.
"""

from __future__ import annotations

import contextlib
import io
import os
import tempfile
import threading
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.data_stream import RecordBuilder
from mcap.records import (
    Channel, ChunkIndex, DataEnd, Footer, Header, Metadata, MetadataIndex, Schema, Statistics, SummaryOffset,
)
from mcap.stream_reader import StreamReader

from grabdata.io import mcap as gm

kernel = gm._mcap_kernel
needs_kernel = pytest.mark.skipif(kernel is None, reason="grabdata.io._mcap_kernel not built")


def test_kernel_built():
    """CI sets GRABDATA_REQUIRE_NATIVE: there a kernel that failed to build is a failure, not a skip."""
    if not os.environ.get("GRABDATA_REQUIRE_NATIVE"):
        pytest.skip("GRABDATA_REQUIRE_NATIVE not set")
    assert kernel is not None


@contextlib.contextmanager
def _kernel(module):
    """Within the block, write_markers uses `module` (None: the numpy path)."""
    saved = gm._mcap_kernel
    gm._mcap_kernel = module
    try:
        yield
    finally:
        gm._mcap_kernel = saved


def _file_bytes(folder: Path, module, times, points, labels, residuals, *, transforms=False, **kwargs) -> bytes:
    path = folder / f"{'k' if module else 'n'}{kwargs.get('threads', 1)}.mcap"
    with _kernel(module), gm.McapSequenceWriter(path, **kwargs) as w:
        w.add_metadata("grabdata.sequence", {"grabdata.schema": "sequence/1", "n": 3})
        w.write_markers(times, points, labels, residuals)
        if transforms:  # a second stream after the markers (the per-message path, same chunk code)
            T = len(times)
            w.write_frame_transforms("/tf", times, "world", "mug", np.zeros((T, 3)), np.tile([0, 0, 0, 1.0], (T, 1)))
    return path.read_bytes()


# --- random sequences -----------------------------------------------------------

_STARTS = [0.0, 1e-9, 0.5, 1.0, 127.999, 1.7e9, 9.2e9]  # zero, nanos only, whole seconds, far future
_SPECIAL = np.array([np.nan, np.inf, -np.inf, 0.0, -0.0, 1e-45, 3e38, -3e38, 1.0], np.float32)  # 3e38 + 3e38 overflows


@st.composite
def sequences(draw):
    T = draw(st.integers(0, 30))
    # data length varint of 1 byte (< 7 points), 2 bytes, 3 bytes (>= 820 points)
    M = draw(st.sampled_from([0, 1, 2, 5, 7, 31, 900]))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    steps = rng.choice([0.0, 1e-9, 1 / 120, 0.4999999, 1.0], size=T)  # repeated times too
    times = draw(st.sampled_from(_STARTS)) + np.cumsum(steps)
    points = rng.normal(scale=draw(st.sampled_from([1e-3, 1.0, 1e30])), size=(T, M, 3)).astype(np.float32)
    pattern = draw(st.sampled_from(["random", "all_visible", "all_missing", "frames_missing", "special"]))
    if pattern == "random":
        points[rng.random((T, M)) < draw(st.sampled_from([0.05, 0.5, 0.95]))] = np.nan
    elif pattern == "all_missing":
        points[:] = np.nan
    elif pattern == "frames_missing":
        points[rng.random(T) < 0.5] = np.nan
    elif pattern == "special":  # single bad coordinates, infinities, sums that overflow float32
        mask = rng.random((T, M, 3)) < 0.3
        points[mask] = rng.choice(_SPECIAL, size=int(mask.sum()))
    residuals = None
    if draw(st.booleans()):
        residuals = rng.uniform(0, 3e-3, (T, M)).astype(np.float32)
        residuals[rng.random((T, M)) < 0.2] = np.nan
    layout = draw(st.sampled_from(["contiguous", "padded", "fortran", "float64", "reversed"]))
    if layout == "padded":  # the C3D reader's (T, M, 4)[..., :3] view
        points = np.concatenate([points, np.full((T, M, 1), 7.0, np.float32)], axis=2)[..., :3]
    elif layout == "fortran":
        points = np.asfortranarray(points)
    elif layout == "float64":
        points = points.astype(np.float64)
    elif layout == "reversed":  # negative strides
        points = np.ascontiguousarray(points[::-1, ::-1, ::-1])[::-1, ::-1, ::-1]
    labels = [f"m{i}" for i in range(M)]
    return times, points, labels, residuals


@needs_kernel
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seq=sequences(),
    chunk_size=st.one_of(st.sampled_from([0, 1, 200, 3000, gm.CHUNK_SIZE]), st.integers(-5, 20_000)),
    compression=st.sampled_from(["", "lz4", "zstd"]),
    crc=st.booleans(),
    threads=st.sampled_from([1, 2]),
    transforms=st.booleans(),
)
def test_kernel_file_byte_identical_to_numpy_path(seq, chunk_size, compression, crc, threads, transforms):
    times, points, labels, residuals = seq
    kw = {"compression": compression, "chunk_size": chunk_size, "crc": crc, "transforms": transforms}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        expected = _file_bytes(folder, None, times, points, labels, residuals, threads=1, **kw)
        got = _file_bytes(folder, kernel, times, points, labels, residuals, threads=threads, **kw)
    assert got == expected


@needs_kernel
@pytest.mark.parametrize("compression, crc", [("", False), ("", True), ("lz4", False), ("zstd", True)])
def test_kernel_same_bytes_on_a_long_sequence(tmp_path, compression, crc):
    """Many chunks of the default size; frames that cross the chunk limit; the C3D reader's strided layout."""
    rng = np.random.default_rng(3)
    T, M = 6000, 100
    padded = (rng.uniform(-0.5, 0.5, (1, M, 4)) + rng.normal(scale=1e-3, size=(T, M, 4))).astype(np.float32)
    points = padded[..., :3]
    points[rng.random((T, M)) < 0.05] = np.nan
    residuals = rng.uniform(0, 1e-3, (T, M)).astype(np.float32)
    times = np.arange(T) / 120.0
    kw = {"compression": compression, "crc": crc, "chunk_size": 500_000}
    expected = _file_bytes(tmp_path, None, times, points, [f"m{i}" for i in range(M)], residuals, threads=1, **kw)
    for threads in (1, 3):
        got = _file_bytes(tmp_path, kernel, times, points, [f"m{i}" for i in range(M)], residuals, threads=threads, **kw)
        assert got == expected, threads


# --- the kernel itself ---------------------------------------------------------------


def _args(T=4, M=3, residuals=True):
    rng = np.random.default_rng(0)
    points = rng.normal(size=(T, M, 3)).astype(np.float32)
    res = rng.uniform(size=(T, M)).astype(np.float32) if residuals else None
    ns = np.arange(T, dtype=np.int64) * 8_333_333
    return points, res, ns


def _out(T, M, chunk_size=gm.CHUNK_SIZE):
    return np.empty(kernel.capacity(T, M, chunk_size, len(gm._PC_CONSTANT)), np.uint8)


@needs_kernel
def test_chunk_stops_follow_the_streaming_rule():
    """pack_chunk's chunk ends are _chunk_bounds' (the numpy path's) for the same record sizes."""
    rng = np.random.default_rng(8)
    T, M = 200, 9
    points = rng.normal(size=(T, M, 3)).astype(np.float32)
    points[rng.random((T, M)) < 0.4] = np.nan
    ns = np.rint(np.arange(T) * 1e9 / 120.0).astype(np.int64)
    _, index, _ = kernel.pack_chunk(_out(T, M, 10**9), points, None, ns, 0, 10**9, 1, gm._PC_CONSTANT)
    ends = np.frombuffer(index, "<u8").reshape(-1, 2)[1:, 1].astype(np.int64)  # end of record i = start of i + 1
    exact = [int(ends[3]), int(ends[3]) + 1, int(ends[3]) - 1]  # a record that ends exactly at chunk_size closes the chunk
    assert [kernel.pack_chunk(_out(T, M, c), points, None, ns, 0, c, 1, gm._PC_CONSTANT)[2] for c in exact] == [4, 5, 4]
    for chunk_size in (-1, 0, 1, 150, 333, 5000, 10**9, *exact):
        stops, sizes, a = [], [], 0
        while a < T:
            nbytes, index, b = kernel.pack_chunk(_out(T - a, M, chunk_size), points, None, ns, a, chunk_size, 1, gm._PC_CONSTANT)
            entries = np.frombuffer(index, "<u8").reshape(-1, 2)
            assert entries.shape[0] == b - a and entries[:, 0].tolist() == ns[a:b].tolist()
            sizes += np.diff(np.append(entries[:, 1], nbytes)).tolist()
            stops.append((a, b))
            a = b
        assert stops == gm._chunk_bounds(np.array(sizes), chunk_size), chunk_size


@needs_kernel
def test_pack_chunk_releases_the_gil_and_is_reentrant():
    """Several threads packing at once (into their own buffers) get what one thread gets."""
    rng = np.random.default_rng(1)
    T, M = 3000, 40
    points = rng.normal(size=(T, M, 3)).astype(np.float32)
    points[rng.random((T, M)) < 0.1] = np.nan
    ns = np.arange(T, dtype=np.int64) * 1000
    starts = list(range(0, T, 300))

    def pack(a):
        out = _out(T - a, M, 20_000)
        nbytes, index, b = kernel.pack_chunk(out, points, None, ns, a, 20_000, 2, gm._PC_CONSTANT)
        return out[:nbytes].tobytes(), index, b

    expected = [pack(a) for a in starts]
    results: dict[int, list] = {}
    threads = [threading.Thread(target=lambda k=k: results.__setitem__(k, [pack(a) for a in starts])) for k in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(results[k] == expected for k in range(3))


@needs_kernel
@pytest.mark.parametrize(
    "change, error, match",
    [
        ({"points": np.zeros((4, 3, 3))}, TypeError, "points must be a 3-dimensional native float32"),
        ({"points": np.zeros((4, 3), np.float32)}, TypeError, "points must be a 3-dimensional"),
        ({"points": np.zeros((4, 3, 3), ">f4")}, TypeError, "native float32"),
        ({"points": np.zeros((4, 3, 2), np.float32)}, ValueError, r"points must be \(T, M, 3\)"),
        ({"points": [[[0.0, 0.0, 0.0]]]}, TypeError, "bytes-like object is required"),
        ({"residuals": np.zeros((4, 3))}, TypeError, "residuals must be a 2-dimensional native float32"),
        ({"residuals": np.zeros((4, 2), np.float32)}, ValueError, r"residuals must be \(T, M\) = \(4, 3\)"),
        ({"ns": np.zeros(4, np.int32)}, TypeError, "ns must be a 1-dimensional native int64"),
        ({"ns": np.zeros(4)}, TypeError, "ns must be a 1-dimensional native int64"),
        ({"ns": np.zeros(8, np.int64)[::2]}, (ValueError, BufferError), "contiguous"),
        ({"ns": np.zeros(5, np.int64)}, ValueError, "ns must have T=4 entries"),
        ({"ns": np.array([0, 1, -1, 2], np.int64)}, ValueError, r"ns must be >= 0.*at frame 2"),
        ({"start": -1}, ValueError, r"start must be in \[0, T=4\)"),
        ({"start": 4}, ValueError, r"start must be in \[0, T=4\)"),
        ({"channel": 65536}, ValueError, r"channel must be in \[0, 65535\]"),
        ({"channel": -1}, ValueError, r"channel must be in \[0, 65535\]"),
        ({"out": np.empty(100, np.uint8)}, ValueError, "out must hold"),
        ({"out": bytes(100_000)}, TypeError, "read-write"),
        ({"constant": "text"}, TypeError, "bytes-like object is required"),
    ],
)
def test_pack_chunk_bad_arguments(change, error, match):
    points, res, ns = _args()
    args = {"out": _out(4, 3), "points": points, "residuals": res, "ns": ns, "start": 0, "chunk_size": gm.CHUNK_SIZE,
            "channel": 1, "constant": gm._PC_CONSTANT}
    args.update(change)
    with pytest.raises(error, match=match):
        kernel.pack_chunk(*args.values())


@needs_kernel
def test_pack_chunk_refuses_too_many_markers_and_bad_capacity():
    with pytest.raises(ValueError, match="at most 65535 markers"):
        kernel.pack_chunk(np.empty(1 << 20, np.uint8), np.zeros((1, 65536, 3), np.float32), None, np.zeros(1, np.int64), 0, 1, 1, b"")
    for bad in [(-1, 3, 10, 5), (1, 65536, 10, 5), (1, 3, 10, -1)]:
        with pytest.raises(ValueError, match="capacity"):
            kernel.capacity(*bad)
    assert kernel.capacity(0, 3, 10, 5) == 0


@needs_kernel
def test_out_buffer_is_written_only_up_to_capacity():
    """A guard region past `out`'s required size stays untouched, for worst-case records (every marker visible)."""
    T, M = 50, 700
    points = np.ones((T, M, 3), np.float32)
    ns = np.full(T, 9_200_000_000_123_456_789, np.int64)  # longest timestamp varints
    for chunk_size in (0, 1, 30_000, gm.CHUNK_SIZE):
        need = kernel.capacity(T, M, chunk_size, len(gm._PC_CONSTANT))
        buf = np.full(need + 64, 0xAB, np.uint8)
        kernel.pack_chunk(buf[:need], points, None, ns, 0, chunk_size, 1, gm._PC_CONSTANT)
        assert (buf[need:] == 0xAB).all()


# --- records around the chunks ---------------------------------------------------------


def _mcap_encoded(record) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()


_text = st.text(max_size=12)
_u16, _u32, _u64 = st.integers(0, 2**16 - 1), st.integers(0, 2**32 - 1), st.integers(0, 2**64 - 1)
_records = st.one_of(
    st.builds(Header, profile=_text, library=_text),
    st.builds(Schema, id=_u16, name=_text, encoding=_text, data=st.binary(max_size=40)),
    st.builds(Channel, id=_u16, topic=_text, message_encoding=_text, schema_id=_u16, metadata=st.dictionaries(_text, _text, max_size=3)),
    st.builds(Metadata, name=_text, metadata=st.dictionaries(_text, _text, max_size=3)),
    st.builds(MetadataIndex, offset=_u64, length=_u64, name=_text),
    st.builds(Statistics, message_count=_u64, schema_count=_u16, channel_count=_u32, attachment_count=_u32, metadata_count=_u32,
              chunk_count=_u32, message_start_time=_u64, message_end_time=_u64,
              channel_message_counts=st.dictionaries(_u16, _u64, max_size=3)),
    st.builds(ChunkIndex, message_start_time=_u64, message_end_time=_u64, chunk_start_offset=_u64, chunk_length=_u64,
              message_index_offsets=st.dictionaries(_u16, _u64, max_size=3), message_index_length=_u64, compression=_text,
              compressed_size=_u64, uncompressed_size=_u64),
    st.builds(SummaryOffset, group_opcode=st.integers(0, 255), group_start=_u64, group_length=_u64),
    st.builds(Footer, summary_start=_u64, summary_offset_start=_u64, summary_crc=_u32),
    st.builds(DataEnd, data_section_crc=_u32),
)


@settings(max_examples=300, deadline=None)
@given(record=_records)
def test_record_encoder_matches_mcap(record):
    assert gm._record_bytes(record) == _mcap_encoded(record)


@pytest.mark.parametrize("use_kernel", [True, False], ids=["kernel", "numpy"])
def test_every_record_of_a_file_reencodes_to_the_same_bytes(tmp_path, use_kernel):
    """Parse a whole file (two marker topics, transforms, metadata, many chunks) and encode every
    record again with mcap.records: the concatenation is the file."""
    if use_kernel and kernel is None:
        pytest.skip("grabdata.io._mcap_kernel not built")
    module = kernel if use_kernel else None
    rng = np.random.default_rng(5)
    T, M = 120, 6
    points = rng.normal(size=(T, M, 3)).astype(np.float32)
    points[rng.random((T, M)) < 0.2] = np.nan
    times = 2.5 + np.arange(T) / 120.0
    path = tmp_path / "s.mcap"
    with _kernel(module), gm.McapSequenceWriter(path, chunk_size=1500, compression="lz4") as w:
        w.add_metadata("grabdata.sequence", {"a": "b", "n": 2, "é": "ü"})
        w.write_markers(times, points, [f"m{i}" for i in range(M)], rng.uniform(size=(T, M)).astype(np.float32))
        w.write_markers(times, points[:, :2], ["a", "b"], topic="/markers_raw")
        w.write_frame_transforms("/tf", times, "world", "mug", np.zeros((T, 3)), np.tile([0, 0, 0, 1.0], (T, 1)))
    data = path.read_bytes()
    records = list(StreamReader(io.BytesIO(data), emit_chunks=True, validate_crcs=True).records)
    assert {type(r).__name__ for r in records} >= {"Header", "Schema", "Channel", "Metadata", "Chunk", "MessageIndex", "DataEnd",
                                                   "Statistics", "ChunkIndex", "MetadataIndex", "SummaryOffset", "Footer"}
    assert gm.MCAP0_MAGIC + b"".join(map(_mcap_encoded, records)) + gm.MCAP0_MAGIC == data
