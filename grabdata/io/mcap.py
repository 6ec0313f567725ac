"""MCAP time streams for grabdata sequences: marker point clouds and frame transforms.

Formats only: this module knows how a sequence looks inside an MCAP file, not
where files live in a dataset root.

Layout of a grabdata MCAP file
------------------------------
- Topic ``/markers``: one ``foxglove.PointCloud`` (protobuf) message per frame,
  holding only the markers visible in that frame. Point fields, all
  little-endian, stride ``POINT_STRIDE`` bytes:
  ``x, y, z`` float32 metres (offsets 0, 4, 8), ``residual`` float32 metres
  (offset 12, NaN where unknown), ``marker`` uint16 index into the label list
  (offset 16; bytes 18-19 are zero padding so points stay 4-byte aligned).
  ``frame_id = "world"``, identity pose. Channel metadata
  ``{"grabdata.schema": MARKERS_SCHEMA}``.
- Topics written by :meth:`McapSequenceWriter.write_frame_transforms`:
  ``foxglove.FrameTransforms`` messages, one per frame.
- Metadata record ``grabdata.sequence``: the caller's flat sequence metadata.
- Metadata record ``grabdata.markers``: the label list as a JSON string.
- Every grabdata-defined name carries its version: metadata records hold a
  ``grabdata.schema`` key (``"sequence/1"``, ``"markers/2"``), channels carry
  it in their metadata, and a JSON-schema channel would be named
  ``grabdata.<table>.v<N>``.

Message log_time and publish_time are the frame time in integer nanoseconds;
nothing in the file depends on the wall clock, so the same inputs give a
byte-identical file.

Speed: messages are hand-encoded in the protobuf wire format (the constant part
of each message is encoded once with the official classes, in the same field
order that ``SerializeToString`` uses, so the bytes are identical), and chunks
are built directly rather than through ``mcap.writer.Writer.add_message``.
Marker chunks are packed by the optional C kernel ``_mcap_kernel`` (one call
per chunk: every record of the chunk and its MessageIndex entries in one pass
over the points, into one buffer reused from chunk to chunk); without it, with
numpy for all frames of a chunk at once (see "vectorised marker records"
below), the reference the kernel is tested against (same bytes). Uncompressed
chunks reach the file through ``os.writev``, never joined. Chunks are
compressed on a small thread pool (zstd, lz4 and zlib.crc32 release the GIL,
and so does the kernel), each independently with the same settings and
written in order, so the bytes do not depend on the thread count. The records
around the chunks (header, schema, channel, metadata, summary, footer) are
``mcap.records`` objects, encoded by hand to the same bytes (a small file's
fixed cost). On 100 markers: ~0.65 ms for 600 frames, ~55 ms CPU for 60,000
(uncompressed, no CRC, no fsync; 2-vCPU VM).
"""

from __future__ import annotations

import functools
import itertools
import json
import os
import struct
import sys
import threading
import zlib
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.writer import MCAP0_MAGIC

from grabdata.io.atomic import WritebackPacer, fsync_dir, fsync_file, write_buffers
from grabdata import __version__
from grabdata.threads import unit_threads

try:  # optional C kernel: a chunk's marker records in one pass (grabdata/io/_mcap_kernel.c)
    from grabdata.io import _mcap_kernel
except ImportError:  # no compiler at install time: the numpy path below
    _mcap_kernel = None

# --- schema versions -------------------------------------------------------
# Version of the markers stream layout (point fields, topic, label record).
# Readers refuse files whose channel names a newer version.
MARKERS_SCHEMA = "markers/2"
# Version of the sequence metadata record's layout.
SEQUENCE_SCHEMA = "sequence/1"
# Key under which a channel / metadata record names its grabdata schema.
SCHEMA_KEY = "grabdata.schema"

# --- names -------------------------------------------------------------------
MARKERS_TOPIC = "/markers"
# Metadata record holding the caller's flat sequence metadata.
SEQUENCE_METADATA_NAME = "grabdata.sequence"
# Metadata record holding the marker label list (key LABELS_KEY, JSON list).
MARKERS_METADATA_NAME = "grabdata.markers"
LABELS_KEY = "labels"
# Key inside grabdata.sequence recording the Python type of non-string values
# (JSON object key -> "int" | "float" | "bool"), so that readers restore them.
VALUE_TYPES_KEY = "grabdata.value_types"
# Reference frame of marker positions.
WORLD_FRAME = "world"
# MCAP header library string: fixed per grabdata version (no wall clock, no host).
LIBRARY = f"grabdata/{__version__}"

# --- encoding ------------------------------------------------------------------
# Bytes per point in PointCloud.data: x, y, z, residual float32 + marker uint16
# + 2 bytes zero padding (keeps every float 4-byte aligned).
POINT_STRIDE = 20
# Uncompressed bytes per chunk before it is closed. Larger chunks compress a
# little better; 4 MiB keeps seeking in Foxglove responsive.
CHUNK_SIZE = 4 * 1024 * 1024
# Chunk compression: "zstd" (level ZSTD_LEVEL) or "lz4" or "" (none).
# Measured on 100 markers x 60k frames (1 mm noise, 5 % occluded), one core of
# a 2-vCPU VM, whole write incl. fsync: none 0.31 s / 123 MB, lz4 0.43 s /
# 117 MB, zstd-1 0.55 s / 99 MB (~0.25 s of it zstd itself); zstd-3 is about
# 0.35 s slower for 89 MB. zstd level 1 is the best size for well under a second;
# with free cores the chunks compress in parallel (`threads`).
DEFAULT_COMPRESSION = "zstd"
ZSTD_LEVEL = 1
# Largest marker count the uint16 marker field can index.
MAX_MARKERS = 65535

# Most threads that compress chunks at once (see McapSequenceWriter `threads`).
MAX_THREADS = 4
# Longest protobuf varint (a uint64).
VARINT_MAX_BYTES = 10

_NS_PER_S = 1_000_000_000
# Every MCAP record starts with opcode u8 + record length u64 (bytes after it).
_RECORD_START = 9
# Message record prefix: opcode u8, record length u64, channel u16,
# sequence u32, log_time u64, publish_time u64.
_MESSAGE_HEADER = struct.Struct("<BQHIQQ")
_MESSAGE_DTYPE = np.dtype(
    [("opcode", "u1"), ("length", "<u8"), ("channel", "<u2"), ("sequence", "<u4"), ("log_time", "<u8"), ("publish_time", "<u8")]
)
assert _MESSAGE_DTYPE.itemsize == _MESSAGE_HEADER.size == 31
_MESSAGE_FIXED = _MESSAGE_HEADER.size - _RECORD_START  # record body bytes before the payload
# Chunk record up to its compression name: opcode u8, record length u64,
# message_start_time u64, message_end_time u64, uncompressed_size u64,
# uncompressed_crc u32; then compression (u32 length + UTF-8), records
# (u64 length + bytes).
_CHUNK_HEAD = struct.Struct("<BQQQQI")
# MessageIndex record up to its entries: opcode u8, record length u64,
# channel u16, entries byte length u32; then (log_time u64, offset u64) pairs.
_MESSAGE_INDEX_HEAD = struct.Struct("<BQHI")

# PointCloud point fields: (name, byte offset, PackedElementField type);
# write_markers fills _POINT_DTYPE records in this layout.
_POINT_FIELDS = [
    ("x", 0, PackedElementField.FLOAT32),
    ("y", 4, PackedElementField.FLOAT32),
    ("z", 8, PackedElementField.FLOAT32),
    ("residual", 12, PackedElementField.FLOAT32),
    ("marker", 16, PackedElementField.UINT16),
]
# One point as write_markers builds it: x, y, z moved as one opaque 12-byte
# item, the marker index written as a little-endian u32 (= u16 + 2 zero bytes).
_POINT_DTYPE = np.dtype(
    {"names": ["xyz", "residual", "marker"], "formats": ["V12", "<f4", "<u4"], "offsets": [0, 12, 16], "itemsize": POINT_STRIDE}
)


# =============================================================================
# protobuf wire helpers
# =============================================================================


def _varint(value: int) -> bytes:
    """Protobuf base-128 varint of a non-negative int."""
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def _varint_matrix(values: Any) -> tuple[np.ndarray, np.ndarray]:
    """(N,) non-negative ints < 2**64 → protobuf varints, vectorised.

    Returns ``(digits, lengths)``: digits (N, VARINT_MAX_BYTES) uint8, row i
    holding the varint of ``values[i]`` left-aligned and zero padded;
    lengths (N,) int64, its byte count (1..10).
    """
    rest = np.asarray(values, dtype=np.uint64).reshape(-1).copy()
    digits = np.zeros((rest.shape[0], VARINT_MAX_BYTES), dtype=np.uint8)
    lengths = np.ones(rest.shape[0], dtype=np.int64)
    for j in range(VARINT_MAX_BYTES):  # one 7-bit group per pass, while any is left
        digits[:, j] = rest & np.uint64(0x7F)
        rest >>= np.uint64(7)
        more = rest != 0
        if not more.any():
            break
        digits[:, j] |= more.view(np.uint8) << 7  # continuation bit
        lengths += more
    return digits, lengths


def _varints(values: np.ndarray) -> list[bytes]:
    """(N,) non-negative ints < 2**64 → N protobuf varints."""
    digits, lengths = _varint_matrix(values)
    flat = digits.tobytes()
    w = VARINT_MAX_BYTES
    return [flat[w * i : w * i + k] for i, k in enumerate(lengths.tolist())]


def _tag(message_class: Any, field: str, wire_type: int) -> bytes:
    """Encoded key of `field` in `message_class`, numbers read from the descriptor."""
    number = message_class.DESCRIPTOR.fields_by_name[field].number
    return _varint((number << 3) | wire_type)


_WIRE_VARINT, _WIRE_I64, _WIRE_LEN = 0, 1, 2
_PC_TIMESTAMP = _tag(PointCloud, "timestamp", _WIRE_LEN)
_PC_DATA = _tag(PointCloud, "data", _WIRE_LEN)
_TS_SECONDS = b"\x08"  # google.protobuf.Timestamp.seconds, varint
_TS_NANOS = b"\x10"  # google.protobuf.Timestamp.nanos, varint


def _timestamp_fields(tag: bytes, ns: np.ndarray) -> list[bytes]:
    """(N,) int64 ns → N encoded google.protobuf.Timestamp fields with key `tag`
    (zero seconds / nanos omitted, as SerializeToString does)."""
    seconds, nanos = np.divmod(np.asarray(ns, dtype=np.int64), _NS_PER_S)
    sec_v, nano_v = _varints(seconds), _varints(nanos)
    out = []
    for s_, n_, sv, nv in zip(seconds.tolist(), nanos.tolist(), sec_v, nano_v):
        body = (_TS_SECONDS + sv if s_ else b"") + (_TS_NANOS + nv if n_ else b"")
        out.append(tag + _SMALL_VARINTS[len(body)] + body)
    return out


_SMALL_VARINTS = [bytes([i]) for i in range(128)]


def _point_cloud_constant() -> bytes:
    """Fields 2-5 of every marker PointCloud (frame_id, pose, stride, fields)."""
    F = PackedElementField
    msg = PointCloud(
        frame_id=WORLD_FRAME,
        pose=Pose(position=Vector3(x=0, y=0, z=0), orientation=Quaternion(x=0, y=0, z=0, w=1)),
        point_stride=POINT_STRIDE,
        fields=[F(name=name, offset=offset, type=kind) for name, offset, kind in _POINT_FIELDS],
    )
    return msg.SerializeToString(deterministic=True)


_PC_CONSTANT = _point_cloud_constant()
# The C kernel writes these keys and this stride as constants (its header
# comment); it is used only while the schema still gives the same ones.
_KERNEL_LAYOUT = _PC_TIMESTAMP == b"\x0a" and _PC_DATA == b"\x32" and POINT_STRIDE == 20


# =============================================================================
# vectorised marker records
# =============================================================================
#
# One marker frame is one MCAP Message record; all of them are built with
# numpy, a whole chunk at a time (no Python loop over frames). Byte layout of
# the record of frame i (k_i visible points, D_i = k_i * POINT_STRIDE):
#
#   offset  bytes        field
#   0       1            opcode 0x05 (Message)
#   1       8            record length = 22 + payload length        (u64 LE)
#   9       2            channel id                                  (u16 LE)
#   11      4            sequence = i                                (u32 LE)
#   15      8            log_time = ns[i]                            (u64 LE)
#   23      8            publish_time = ns[i]                        (u64 LE)
#   31      payload = PointCloud protobuf, in SerializeToString's order:
#           1            key of field 1 `timestamp` (0x0a)
#           1            its length S_i (<= 12)
#           0 or 1+s     0x08 + varint(seconds)        (omitted if 0)
#           0 or 1+n     0x10 + varint(nanos)          (omitted if 0)
#           C            _PC_CONSTANT: fields 2-5 (frame_id, pose, stride, fields)
#           0 or 1+d     key of field 6 `data` (0x32) + varint(D_i)  (omitted if D_i = 0)
#           D_i          the visible points, POINT_STRIDE bytes each
#
# Everything before the points is the record's "prefix"; prefixes are built
# for all frames at once into rows of a (T, _PREFIX_ROW) matrix. A chunk's
# records are then packed next to their points, one view per record
# (_RecordBlocks): an uncompressed chunk goes to the file with os.writev,
# straight from those views (the kernel's copy into the page cache is the only
# one after the packing); a compressed one is joined first.

_TS_FIELD_WIDTH = 1 + VARINT_MAX_BYTES  # key + varint, as written (zero padded)
assert len(_PC_CONSTANT) >= _TS_FIELD_WIDTH  # it covers the padding of the timestamp fields
_PREFIX_WIDTH = (
    _MESSAGE_HEADER.size + len(_PC_TIMESTAMP) + 1 + 2 * _TS_FIELD_WIDTH + len(_PC_CONSTANT) + len(_PC_DATA) + VARINT_MAX_BYTES
)


_POINT_ITEM = np.dtype((np.void, POINT_STRIDE))  # a point as one opaque item
_PREFIX_SLOTS = -(-_PREFIX_WIDTH // POINT_STRIDE)  # 20-byte items that hold the longest prefix
_PREFIX_SLOT_BYTES = _PREFIX_SLOTS * POINT_STRIDE
_PREFIX_ROW = _PREFIX_SLOT_BYTES + len(_PC_DATA) + VARINT_MAX_BYTES  # + room for the data key, written padded


def _windows(buf: np.ndarray, width: int) -> np.ndarray:
    """(B,) contiguous uint8 → (B - width + 1, width) view, row o = ``buf[o : o + width]``.

    Like ``sliding_window_view(buf, width, writeable=True)``, without its
    per-call overhead (it is called a few hundred times per stream).
    """
    return np.ndarray((buf.size - width + 1, width), dtype=np.uint8, buffer=buf, strides=(1, 1))


def _put_rows(buf: np.ndarray, offsets: np.ndarray, rows: np.ndarray) -> None:
    """``buf[offsets[i] : offsets[i] + L] = rows[i]`` for all i in one call.

    buf (B,) contiguous uint8; offsets (n,) int; rows (n, L) or (L,) uint8
    (broadcast). The target ranges must not overlap one another.
    """
    width = rows.shape[-1]
    if width and len(offsets):
        _windows(buf, width)[offsets] = rows


def _keyed(key: bytes, digits: np.ndarray) -> np.ndarray:
    """One-byte field key + (n, 10) varint digits → (n, 11) uint8 rows."""
    out = np.empty((digits.shape[0], len(key) + digits.shape[1]), dtype=np.uint8)
    out[:, : len(key)] = np.frombuffer(key, dtype=np.uint8)
    out[:, len(key) :] = digits
    return out


def _point_cloud_prefixes(channel_id: int, ns: np.ndarray, data_sizes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The prefix (every byte but the points) of each frame's Message record.

    channel_id : MCAP channel; ns : (T,) int64 log/publish time (sequence is
    the frame index); data_sizes : (T,) int64 bytes of PointCloud.data.

    Returns prefixes (T, _PREFIX_ROW) uint8, row i holding frame i's prefix
    right-aligned to column _PREFIX_SLOT_BYTES (the points follow it there,
    see _RecordBlocks; the bytes before it and the columns after are
    scratch), and prefix_lengths (T,) int64.
    """
    T = ns.shape[0]
    seconds, nanos = np.divmod(ns, _NS_PER_S)
    sec_digits, sec_len = _varint_matrix(seconds)
    nano_digits, nano_len = _varint_matrix(nanos)
    size_digits, size_len = _varint_matrix(data_sizes)
    has_sec, has_nanos, has_data = seconds != 0, nanos != 0, data_sizes != 0
    sec_field = np.where(has_sec, len(_TS_SECONDS) + sec_len, 0)
    nanos_field = np.where(has_nanos, len(_TS_NANOS) + nano_len, 0)
    stamp_body = sec_field + nanos_field  # (T,) <= 12: its length is one byte
    data_key = np.where(has_data, len(_PC_DATA) + size_len, 0)
    payload = len(_PC_TIMESTAMP) + 1 + stamp_body + len(_PC_CONSTANT) + data_key + data_sizes
    prefix_lengths = _MESSAGE_HEADER.size + payload - data_sizes

    header = np.empty(T, dtype=_MESSAGE_DTYPE)
    header["opcode"] = Opcode.MESSAGE
    header["length"] = _MESSAGE_FIXED + payload
    header["channel"] = channel_id
    header["sequence"] = np.arange(T)
    header["log_time"] = ns
    header["publish_time"] = ns

    prefixes = np.zeros((T, _PREFIX_ROW), dtype=np.uint8)
    flat = prefixes.reshape(-1)
    start = np.arange(T, dtype=np.int64) * _PREFIX_ROW + (_PREFIX_SLOT_BYTES - prefix_lengths)
    _put_rows(flat, start, header.view(np.uint8).reshape(T, _MESSAGE_HEADER.size))
    start = start + _MESSAGE_HEADER.size
    _put_rows(flat, start, np.frombuffer(_PC_TIMESTAMP, np.uint8))
    start = start + len(_PC_TIMESTAMP)
    flat[start] = stamp_body
    start = start + 1
    # Variable-position fields, each written 11 bytes wide (key + 10 varint
    # digits): the zero padding past a field's real end is overwritten by the
    # field written next (nanos, then the constant, which is longer than 11),
    # or, after the last, falls in the row's scratch columns.
    _put_rows(flat, start[has_sec], _keyed(_TS_SECONDS, sec_digits[has_sec]))
    start = start + sec_field
    _put_rows(flat, start[has_nanos], _keyed(_TS_NANOS, nano_digits[has_nanos]))
    start = start + nanos_field
    _put_rows(flat, start, np.frombuffer(_PC_CONSTANT, np.uint8))
    start = start + len(_PC_CONSTANT)
    _put_rows(flat, start[has_data], _keyed(_PC_DATA, size_digits[has_data]))
    return prefixes, prefix_lengths


def _xyz_items(points: np.ndarray) -> np.ndarray:
    """(T, M, 3) float32 → (T*M,) 12-byte void items, each one point's x, y, z.

    A view, without copying, where each point's coordinates are adjacent and
    the frames evenly spaced (C-contiguous input, or an (T, M, 4) array's
    ``[..., :3]`` as the C3D reader returns); a contiguous copy otherwise.
    """
    T, M, _ = points.shape
    s_frame, s_marker, s_coord = points.strides
    item = np.dtype((np.void, 12))
    if points.dtype == np.float32 and points.size and s_coord == 4 and s_marker >= 12 and s_frame == M * s_marker:
        interface = {
            "shape": (T * M,),
            "typestr": item.str,
            "strides": (s_marker,),
            "data": (points.__array_interface__["data"][0], not points.flags.writeable),
            "version": 3,
        }
        return np.asarray(_ArrayInterface(points, interface))
    return np.ascontiguousarray(points).view(item).reshape(T * M)


class _ArrayInterface:
    """Exposes ``interface`` as ``__array_interface__`` and keeps `owner` (whose
    memory it describes) alive as long as the numpy view made from it."""

    def __init__(self, owner: np.ndarray, interface: dict) -> None:
        self.owner = owner
        self.__array_interface__ = interface


class _RecordBlocks:
    """The Message records of a run of frames (a chunk, ~4 MiB), one view per record.

    A frame's record is its prefix then its visible points. Every chunk is
    built in two passes: the chunk's frames are copied into a dense block of
    20-byte items, per frame :data:`_PREFIX_SLOTS` items holding the prefix
    (right-aligned: the junk is in front) and then M point records (x, y, z
    as one 12-byte item, the residual; the marker index written once, at
    construction); a boolean index on the block seen as plain 20-byte items
    (numpy's fast path: 6x ``np.compress`` on structured records) keeps the
    prefix items and the visible points. Each record is then one contiguous
    run of the packed bytes, handed out as a view. A third of the time of
    gathering the points field by field and concatenating prefixes and points.
    """

    def __init__(self, xyz: np.ndarray, residuals: np.ndarray | None, visible: np.ndarray, counts: np.ndarray,
                 prefixes: np.ndarray, prefix_lengths: np.ndarray, frames: int) -> None:
        M = visible.shape[1]
        slot = _PREFIX_SLOT_BYTES
        self._xyz, self._residuals, self._visible = xyz, residuals, visible
        self._lengths = prefix_lengths
        self._counts = counts  # (T,) visible points per frame
        self._prefixes = prefixes[:, :slot]  # right-aligned: row i ends where frame i's points begin
        self._dense = np.empty((frames, slot + M * POINT_STRIDE), dtype=np.uint8)
        self._points = self._dense[:, slot:].view(_POINT_DTYPE)  # (frames, M) point records
        self._points["marker"] = np.arange(M, dtype=np.uint32)  # little-endian u32 = u16 + 2 zero bytes
        if residuals is None:
            self._points["residual"] = np.nan
        self._keep = np.ones((frames, _PREFIX_SLOTS + M), dtype=bool)

    def __call__(self, a: int, b: int) -> tuple[list[memoryview], np.ndarray]:
        """Frames a..b-1 → (their b - a records as byte views, each record's offset in their concatenation)."""
        n = b - a
        self._dense[:n, :_PREFIX_SLOT_BYTES] = self._prefixes[a:b]
        points = self._points[:n]
        points["xyz"] = self._xyz[a:b]
        if self._residuals is not None:
            points["residual"] = self._residuals[a:b]
        keep = self._keep[:n]
        keep[:, _PREFIX_SLOTS:] = self._visible[a:b]
        packed = memoryview(self._dense[:n].view(_POINT_ITEM)[keep].view(np.uint8))
        ends = np.cumsum(_PREFIX_SLOTS + self._counts[a:b]) * POINT_STRIDE  # end of each frame's items
        sizes = self._lengths[a:b] + self._counts[a:b] * POINT_STRIDE
        views = list(map(packed.__getitem__, map(slice, (ends - sizes).tolist(), ends.tolist())))
        return views, np.cumsum(sizes) - sizes


def _chunk_bounds(record_sizes: np.ndarray, chunk_size: int) -> list[tuple[int, int]]:
    """(T,) record byte sizes → [(start, stop)] frame ranges of the chunks.

    The same split as a streaming writer: a chunk is closed right after the
    record that brings it to ``>= chunk_size`` bytes.
    """
    ends = np.cumsum(record_sizes)
    bounds = []
    start, base, T = 0, 0, len(record_sizes)
    while start < T:
        stop = int(np.searchsorted(ends, base + chunk_size, side="left")) + 1
        stop = min(max(stop, start + 1), T)
        bounds.append((start, stop))
        start, base = stop, int(ends[stop - 1])
    return bounds


@functools.lru_cache(maxsize=None)
def _file_descriptor_set(message_class: Any) -> bytes:
    """Serialized FileDescriptorSet of `message_class` and all its imports
    (the MCAP ``protobuf`` schema encoding), dependencies first; built once
    per class and process (it never changes)."""
    fds = FileDescriptorSet()
    seen: set[str] = set()

    def add(file_descriptor: Any) -> None:
        for dep in file_descriptor.dependencies:
            if dep.name not in seen:
                seen.add(dep.name)
                add(dep)
        file_descriptor.CopyToProto(fds.file.add())

    add(message_class.DESCRIPTOR.file)
    return fds.SerializeToString(deterministic=True)


# FrameTransform submessage: timestamp(1), parent(2), child(3), translation(4),
# rotation(5); Vector3 x,y,z and Quaternion x,y,z,w are doubles 1..4.
_FT = FrameTransform
_FTS_TRANSFORMS = _tag(FrameTransforms, "transforms", _WIRE_LEN)
_FT_TIMESTAMP = _tag(_FT, "timestamp", _WIRE_LEN)
_FT_PARENT = _tag(_FT, "parent_frame_id", _WIRE_LEN)
_FT_CHILD = _tag(_FT, "child_frame_id", _WIRE_LEN)
_FT_TRANSLATION = _tag(_FT, "translation", _WIRE_LEN)
_FT_ROTATION = _tag(_FT, "rotation", _WIRE_LEN)
_VEC_DTYPE = np.dtype([("t0", "u1"), ("x", "<f8"), ("t1", "u1"), ("y", "<f8"), ("t2", "u1"), ("z", "<f8")])
_QUAT_DTYPE = np.dtype(
    [("t0", "u1"), ("x", "<f8"), ("t1", "u1"), ("y", "<f8"), ("t2", "u1"), ("z", "<f8"), ("t3", "u1"), ("w", "<f8")]
)


def _doubles_fields(values: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """(N, K) float64 → (N,) bytes rows of K always-present double fields 1..K."""
    names = [n for n in dtype.names if not n.startswith("t")]
    rec = np.empty(values.shape[0], dtype=dtype)
    for k, name in enumerate(names):
        rec[f"t{k}"] = ((k + 1) << 3) | _WIRE_I64
        rec[name] = values[:, k]
    return rec


# =============================================================================
# records around the chunks
# =============================================================================
#
# The same bytes as ``record.write(mcap.data_stream.RecordBuilder())`` (checked
# record by record in tests/test_mcap_kernel.py), with one struct.pack and a
# join per record instead of a BytesIO write per field: a few dozen records
# per file, ~0.1 ms of a small file's write.

_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
_OPCODE_LENGTH = struct.Struct("<BQ")


def _string(value: str) -> bytes:
    """MCAP string: u32 byte length + UTF-8."""
    data = value.encode()
    return _U32.pack(len(data)) + data


def _string_map(values: Mapping[str, str]) -> bytes:
    """MCAP map<string, string>: u32 byte length + (key, value) strings, in the dict's order."""
    body = b"".join(_string(k) + _string(v) for k, v in values.items())
    return _U32.pack(len(body)) + body


def _id_map(values: Mapping[int, int]) -> bytes:
    """MCAP map<uint16, uint64>: u32 byte length + (u16, u64) pairs, in the dict's order."""
    return _U32.pack(10 * len(values)) + b"".join(struct.pack("<HQ", k, v) for k, v in values.items())


_RECORD_BODIES = {
    Header: (Opcode.HEADER, lambda r: _string(r.profile) + _string(r.library)),
    Schema: (Opcode.SCHEMA, lambda r: _U16.pack(r.id) + _string(r.name) + _string(r.encoding) + _U32.pack(len(r.data)) + bytes(r.data)),
    Channel: (Opcode.CHANNEL, lambda r: struct.pack("<HH", r.id, r.schema_id) + _string(r.topic) + _string(r.message_encoding)
              + _string_map(r.metadata)),
    Metadata: (Opcode.METADATA, lambda r: _string(r.name) + _string_map(r.metadata)),
    MetadataIndex: (Opcode.METADATA_INDEX, lambda r: struct.pack("<QQ", r.offset, r.length) + _string(r.name)),
    Statistics: (Opcode.STATISTICS, lambda r: struct.pack(
        "<QHIIIIQQ", r.message_count, r.schema_count, r.channel_count, r.attachment_count, r.metadata_count, r.chunk_count,
        r.message_start_time, r.message_end_time) + _id_map(r.channel_message_counts)),
    ChunkIndex: (Opcode.CHUNK_INDEX, lambda r: struct.pack("<QQQQ", r.message_start_time, r.message_end_time, r.chunk_start_offset,
                                                           r.chunk_length) + _id_map(r.message_index_offsets)
                 + _U64.pack(r.message_index_length) + _string(r.compression) + struct.pack("<QQ", r.compressed_size, r.uncompressed_size)),
    SummaryOffset: (Opcode.SUMMARY_OFFSET, lambda r: struct.pack("<BQQ", r.group_opcode, r.group_start, r.group_length)),
    Footer: (Opcode.FOOTER, lambda r: struct.pack("<QQI", r.summary_start, r.summary_offset_start, r.summary_crc)),
    DataEnd: (Opcode.DATA_END, lambda r: _U32.pack(r.data_section_crc)),
}


def _record_bytes(record: Any) -> bytes:
    """An ``mcap.records`` record → its bytes (opcode, u64 length, body); other record types through mcap's RecordBuilder."""
    encoder = _RECORD_BODIES.get(type(record))
    if encoder is None:
        builder = RecordBuilder()
        record.write(builder)
        return builder.end()
    opcode, body = encoder[0], encoder[1](record)
    return _OPCODE_LENGTH.pack(opcode, len(body)) + body


_DATA_END = _record_bytes(DataEnd(data_section_crc=0))


# =============================================================================
# input validation
# =============================================================================


def _check_times(times: Any, name: str = "times") -> np.ndarray:
    """(T,) float64 seconds, finite, >= 0, non-decreasing → (T,) int64 ns."""
    t = np.asarray(times, dtype=np.float64)
    if t.ndim != 1:
        raise ValueError(f"{name} must be (T,) float64 seconds, got shape {t.shape}")
    # min/max propagate NaN, which fails both comparisons: two reductions
    # instead of isfinite, all, less and any (a fixed cost of every file)
    if t.size and not (t.min() >= 0 and t.max() < np.inf):
        raise ValueError(f"{name} must be finite and >= 0 seconds (MCAP times are unsigned)")
    ns = np.rint(t * _NS_PER_S).astype(np.int64)
    if (ns[1:] < ns[:-1]).any():
        raise ValueError(f"{name} must be non-decreasing")
    return ns


def _metadata_strings(name: str, data: Mapping[str, Any]) -> dict[str, str]:
    """Flat str → str/int/float/bool dict → sorted str → str dict for an MCAP
    Metadata record; non-string types are recorded under VALUE_TYPES_KEY."""
    if not isinstance(data, Mapping):
        raise ValueError(f"metadata {name!r} must be a flat dict of str -> str/number")
    out: dict[str, str] = {}
    types: dict[str, str] = {}
    for key in sorted(data):
        value = data[key]
        if not isinstance(key, str):
            raise ValueError(f"metadata {name!r}: key {key!r} must be a str")
        if key == VALUE_TYPES_KEY:
            raise ValueError(f"metadata {name!r}: key {VALUE_TYPES_KEY!r} is reserved")
        if isinstance(value, str):
            out[key] = value
            continue
        if isinstance(value, (bool, np.bool_)):
            out[key], types[key] = ("true" if value else "false"), "bool"
        elif isinstance(value, (int, np.integer)):
            out[key], types[key] = str(int(value)), "int"
        elif isinstance(value, (float, np.floating)):
            out[key], types[key] = repr(float(value)), "float"
        else:
            raise ValueError(
                f"metadata {name!r}: value of {key!r} is {type(value).__name__}; "
                "expected str, int, float or bool (flatten nested values first)"
            )
    if types:
        out[VALUE_TYPES_KEY] = json.dumps(types, sort_keys=True, separators=(",", ":"))
    return out


def _metadata_values(data: Mapping[str, str]) -> dict[str, Any]:
    """Inverse of `_metadata_strings`."""
    data = dict(data)
    types = json.loads(data.pop(VALUE_TYPES_KEY, "{}"))
    parse = {"int": int, "float": float, "bool": lambda s: s == "true"}
    return {k: parse[types[k]](v) if k in types else v for k, v in data.items()}


def _schema_version(tag: str) -> int:
    """ "markers/2" → 2."""
    try:
        return int(tag.rsplit("/", 1)[1])
    except (IndexError, ValueError):
        raise ValueError(f"malformed schema tag {tag!r}, expected '<table>/<int>'") from None


# =============================================================================
# writer
# =============================================================================


class McapSequenceWriter:
    """Writes one sequence's MCAP file, atomically.

    State it owns: an open temporary file ``.<name>.tmp`` next to `path`, the
    schemas and channels registered so far, the chunk and metadata indexes and
    the statistics for the summary section. Lifecycle::

        with McapSequenceWriter(path) as w:      # opens the temp file, header
            w.add_metadata("grabdata.sequence", {...})
            w.write_markers(times, points, labels)
            w.write_frame_transforms(...)        # any number of streams
        # on clean exit: summary + footer, fsync, os.replace(tmp, path)
        # on exception: temp file removed, `path` untouched

    Each ``write_*`` call writes its whole stream (all frames) at once, in its
    own chunks; chunks of different channels may overlap in time, which MCAP
    readers (and Foxglove) handle through the chunk index.

    Parameters
    ----------
    path : str or Path
        Destination ``.mcap`` file; its folder must exist.
    compression : str
        "zstd" (default), "lz4" or "" for none.
    chunk_size : int
        Uncompressed bytes per chunk.
    threads : int or None
        Threads compressing chunks (and computing their CRCs) while the next
        ones are built; None: ``min(MAX_THREADS, usable CPUs)``. The file's
        bytes are the same for any value.
    crc : bool
        Write each chunk's CRC-32 (default). ``False`` writes 0, which the MCAP
        spec defines as "do not validate": zlib's CRC runs at ~1 GB/s here, a
        third of an uncompressed marker stream's write, and a file recorded in
        a dataset root is already covered by the manifest's BLAKE3.
    durable : bool
        fsync the file and its folder on ``close`` (default; below a
        :func:`grabdata.io.atomic.deferred_sync` folder only the write-back is
        started). ``False`` skips both, for a caller that syncs a whole
        staging folder itself before anything refers to the file.
    hasher : object with ``update(bytes-like)``, optional
        Fed every byte of the file, in order, as it is written (the file is
        written front to back, never patched): the caller's content hash
        without reading the file back.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        compression: str = DEFAULT_COMPRESSION,
        chunk_size: int = CHUNK_SIZE,
        threads: int | None = None,
        crc: bool = True,
        durable: bool = True,
        hasher: Any = None,
    ) -> None:
        if compression not in ("zstd", "lz4", ""):
            raise ValueError(f"compression must be 'zstd', 'lz4' or '', got {compression!r}")
        threads = _default_threads() if threads is None else int(threads)
        if threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        self.path = Path(path)
        if not self.path.parent.is_dir():
            raise ValueError(f"{self.path}: folder {self.path.parent} does not exist; create it first")
        self._compress = _compressor(compression)
        self._compression = compression
        self._chunk_size = int(chunk_size)
        self._threads = threads
        self._crc = bool(crc)
        self._durable = bool(durable)
        self._hasher = hasher
        self._tmp = self.path.with_name(f".{self.path.name}.tmp")
        # unbuffered: what is written is gathered in _pending and goes out with
        # os.writev, straight from the views (see _flush)
        self._file = open(self._tmp, "wb", buffering=0)
        self._pending: list[Any] = []
        self._offset = 0  # bytes of the file so far, written or pending
        self._writeback = WritebackPacer(self._tmp, self._file.fileno())
        self._closed = False
        self._schemas: dict[str, Schema] = {}
        self._channels: dict[str, Channel] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._message_counts: dict[int, int] = {}
        self._time_range: tuple[int, int] | None = None
        self._metadata_count = 0
        self._chunk_count = 0
        self._write(MCAP0_MAGIC + _record_bytes(Header(profile="", library=LIBRARY)))

    # --- lifecycle -------------------------------------------------------------

    def __enter__(self) -> McapSequenceWriter:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def close(self) -> None:
        """Write summary and footer, fsync (when ``durable``), and move the file into place."""
        if self._closed:
            return
        try:
            self._finish()
            self._flush()
            if self._durable:
                fsync_file(self._file)
            self._file.close()
            os.replace(self._tmp, self.path)
            if self._durable:
                fsync_dir(self.path.parent)
        except BaseException:
            self.abort()
            raise
        self._closed = True

    def abort(self) -> None:
        """Drop everything written so far; `path` is left as it was."""
        if self._closed:
            return
        self._closed = True
        self._pending = []
        self._file.close()
        self._tmp.unlink(missing_ok=True)

    def __del__(self) -> None:
        # A writer dropped without close() (no `with`) leaves no temp file behind.
        if getattr(self, "_closed", True) is False:
            self.abort()

    # --- public streams ------------------------------------------------------

    def add_metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """Add a Metadata record `name` from a flat dict of str → str/int/float/bool.

        Keys are written sorted (deterministic bytes); non-string values are
        written as text and their types recorded under ``VALUE_TYPES_KEY`` so
        that :func:`read_metadata_mcap` restores them.
        """
        self._check_open()
        record = Metadata(name=str(name), metadata=_metadata_strings(name, data))
        offset = self._tell()
        length = self._write_record(record)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=record.name))
        self._metadata_count += 1

    def write_markers(
        self,
        times: Any,
        points: Any,
        labels: Sequence[str],
        residuals: Any = None,
        *,
        topic: str = MARKERS_TOPIC,
    ) -> None:
        """Write the marker stream as foxglove.PointCloud messages, one per frame.

        Parameters
        ----------
        times : (T,) float64, seconds, >= 0, non-decreasing
        points : (T, M, 3) float32, metres, NaN where occluded (a marker is
            visible only where all three coordinates are finite)
        labels : (M,) str, marker names; written to the ``grabdata.markers``
            Metadata record, and indexed by each point's ``marker`` field
        residuals : (T, M) float32, metres, or None (written as NaN)
        topic : str
        """
        self._check_open()
        ns = _check_times(times)
        T = ns.shape[0]
        P = np.asarray(points, dtype=np.float32)
        if P.ndim != 3 or P.shape[0] != T or P.shape[2] != 3:
            raise ValueError(f"points must be (T, M, 3) float32 with T={T}, got shape {P.shape}")
        M = P.shape[1]
        labels = [str(s) for s in labels]
        if len(labels) != M:
            raise ValueError(f"labels must have M={M} entries (points is {P.shape}), got {len(labels)}")
        if len(set(labels)) != M:
            raise ValueError("labels must be unique")
        if M > MAX_MARKERS:
            raise ValueError(f"at most {MAX_MARKERS} markers fit the uint16 marker field, got {M}")
        if residuals is not None:
            R = np.asarray(residuals, dtype=np.float32)
            if R.shape != (T, M):
                raise ValueError(f"residuals must be (T, M) = ({T}, {M}) float32 metres, got {R.shape}")
        else:
            R = None
        channel_id = self._channel(topic, PointCloud, {SCHEMA_KEY: MARKERS_SCHEMA})
        self.add_metadata(
            MARKERS_METADATA_NAME,
            {SCHEMA_KEY: MARKERS_SCHEMA, "topic": topic, LABELS_KEY: json.dumps(labels, ensure_ascii=False)},
        )
        if _mcap_kernel is not None and _KERNEL_LAYOUT:
            self._write_chunks(channel_id, self._kernel_chunks(channel_id, P, R, ns), None)
        else:
            self._write_chunks(channel_id, *self._numpy_chunks(channel_id, P, R, ns))
        self._count_messages(channel_id, ns)

    def _kernel_chunks(self, channel_id: int, P: np.ndarray, R: np.ndarray | None, ns: np.ndarray):
        """The marker chunks from the C kernel, one call per chunk (see _write_chunks for what is yielded).

        Where chunks are written one at a time (no compression pool), each is
        flushed before the next is packed, so one buffer serves them all: its
        pages are touched once per stream, not once per chunk.
        """
        pack, T, M = _mcap_kernel.pack_chunk, ns.shape[0], P.shape[1]
        size, constant = max(-1, min(self._chunk_size, sys.maxsize)), _PC_CONSTANT  # a Py_ssize_t, same chunks
        shared = None if self._pooled() else np.empty(_mcap_kernel.capacity(T, M, size, len(constant)), np.uint8)
        a = 0
        while a < T:
            out = shared if shared is not None else np.empty(_mcap_kernel.capacity(T - a, M, size, len(constant)), np.uint8)
            nbytes, index, b = pack(out, P, R, ns, a, size, channel_id, constant)
            yield memoryview(out)[:nbytes], int(ns[a]), int(ns[b - 1]), index
            a = b

    def _numpy_chunks(self, channel_id: int, P: np.ndarray, R: np.ndarray | None, ns: np.ndarray):
        """(the marker chunks built with numpy, their count): the reference the kernel is tested against."""
        T, M = P.shape[:2]
        # visible where x, y and z are all finite (a sum of floats is finite
        # only if every term is; cheaper than isfinite(P).all(axis=2)); inf -
        # inf and an overflowing sum are meant, not worth a warning
        with np.errstate(invalid="ignore", over="ignore"):
            visible = np.isfinite(P[..., 0] + P[..., 1] + P[..., 2])  # (T, M) bool

        counts = visible.sum(axis=1)  # (T,) visible points per frame
        data_sizes = counts * POINT_STRIDE  # (T,) bytes of PointCloud.data
        # x, y, z of each sample as one opaque 12-byte item (fast numpy copies)
        xyz = _xyz_items(P).reshape(T, M)
        prefixes, prefix_lengths = _point_cloud_prefixes(channel_id, ns, data_sizes)
        bounds = _chunk_bounds(prefix_lengths + data_sizes, self._chunk_size)
        records = _RecordBlocks(xyz, R, visible, counts, prefixes, prefix_lengths,
                                max((b - a for a, b in bounds), default=0))

        def chunks():
            for a, b in bounds:
                views, offsets = records(a, b)
                yield views, int(ns[a]), int(ns[b - 1]), _index_entries(ns[a:b], offsets)

        return chunks(), len(bounds)

    def write_frame_transforms(
        self,
        topic: str,
        times: Any,
        parent: str,
        child: str | Sequence[str],
        translations: Any,
        quaternions: Any,
        *,
        schema: str | None = None,
    ) -> None:
        """Write poses as foxglove.FrameTransforms messages, one per frame.

        Parameters
        ----------
        topic : str, e.g. "/tf/objects"
        times : (T,) float64, seconds, >= 0, non-decreasing
        parent : str, parent frame id, e.g. "world"
        child : str or (K,) str, child frame id(s)
        translations : (T, 3) or (T, K, 3) float64, metres, child origin in parent
        quaternions : (T, 4) or (T, K, 4) float64, xyzw, child orientation in
            parent (written as given; normalise first)
        schema : str or None
            grabdata schema tag for the channel metadata, e.g. "object_pose/1".

        Frames whose translation or quaternion has a NaN are skipped for that
        child (a message with no transforms is still written for the frame).
        """
        self._check_open()
        ns = _check_times(times)
        T = ns.shape[0]
        children = [child] if isinstance(child, str) else [str(c) for c in child]
        K = len(children)
        t = np.asarray(translations, dtype=np.float64)
        q = np.asarray(quaternions, dtype=np.float64)
        if isinstance(child, str):
            t, q = t[:, None] if t.ndim == 2 else t, q[:, None] if q.ndim == 2 else q
        if t.shape != (T, K, 3):
            raise ValueError(f"translations must be (T, 3) or (T, K, 3) = ({T}, {K}, 3) float64, got {np.shape(translations)}")
        if q.shape != (T, K, 4):
            raise ValueError(f"quaternions must be (T, 4) or (T, K, 4) = ({T}, {K}, 4) float64 xyzw, got {np.shape(quaternions)}")
        ok = np.isfinite(t).all(axis=2) & np.isfinite(q).all(axis=2)  # (T, K)
        vec = _doubles_fields(t.reshape(-1, 3), _VEC_DTYPE).reshape(T, K)
        quat = _doubles_fields(q.reshape(-1, 4), _QUAT_DTYPE).reshape(T, K)
        vec_len, quat_len = _varint(_VEC_DTYPE.itemsize), _varint(_QUAT_DTYPE.itemsize)
        frames = [
            _FT_PARENT + _varint(len(parent.encode())) + parent.encode()
            + _FT_CHILD + _varint(len(c.encode())) + c.encode()
            for c in children
        ]
        metadata = {} if schema is None else {SCHEMA_KEY: schema}
        channel_id = self._channel(topic, FrameTransforms, metadata)

        def payloads():
            for i, stamp in enumerate(_timestamp_fields(_FT_TIMESTAMP, ns)):
                parts = []
                for k in range(K):
                    if not ok[i, k]:
                        continue
                    body = b"".join(
                        (stamp, frames[k], _FT_TRANSLATION, vec_len, vec[i, k].tobytes(),
                         _FT_ROTATION, quat_len, quat[i, k].tobytes())
                    )
                    parts += [_FTS_TRANSFORMS, _varint(len(body)), body]
                yield tuple(parts)

        self._write_messages(channel_id, ns, payloads())

    # --- internals -------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"{self.path}: writer is closed")

    def _tell(self) -> int:
        """Offset in the file of the next byte written."""
        return self._offset

    def _write(self, data: Any) -> None:
        """Append bytes-like ``data`` (kept as it is: not copied, not to be changed) to the file."""
        self._pending.append(data)
        self._offset += memoryview(data).nbytes

    def _write_views(self, views: list[Any], nbytes: int) -> None:
        """Append a list of byte views of ``nbytes`` bytes in all."""
        self._pending.extend(views)
        self._offset += nbytes

    def _flush(self) -> None:
        """Write out what is pending (grabdata.io.atomic.write_buffers: os.writev straight from the views)."""
        write_buffers(self._file.fileno(), self._pending)
        if self._hasher is not None:
            for data in self._pending:
                self._hasher.update(data)
        self._pending = []
        self._writeback.wrote(self._offset)

    def _write_record(self, record: Any) -> int:
        """Append an ``mcap.records`` record; returns its length in bytes."""
        data = _record_bytes(record)
        self._write(data)
        return len(data)

    def _channel(self, topic: str, message_class: Any, metadata: dict[str, str]) -> int:
        """Register the schema of `message_class` (once) and a new channel `topic`."""
        if topic in self._channels:
            raise ValueError(f"{self.path}: topic {topic!r} was already written; each stream is written once")
        name = message_class.DESCRIPTOR.full_name
        if name not in self._schemas:
            schema = Schema(
                id=len(self._schemas) + 1, name=name, encoding="protobuf", data=_file_descriptor_set(message_class)
            )
            self._schemas[name] = schema
            self._write_record(schema)
        channel = Channel(
            id=len(self._channels) + 1,
            topic=topic,
            message_encoding="protobuf",
            schema_id=self._schemas[name].id,
            metadata=dict(sorted(metadata.items())),
        )
        self._channels[topic] = channel
        self._message_counts[channel.id] = 0
        self._write_record(channel)
        return channel.id

    def _write_messages(self, channel_id: int, ns: np.ndarray, payloads: Any) -> None:
        """Write messages (log_time = publish_time = ns[i], payload = b"".join of
        the i-th tuple of parts) into chunks of about `chunk_size` bytes.

        The per-message path, for streams with few messages (frame transforms);
        marker frames are built vectorised in :meth:`write_markers`.
        """

        def chunks():
            pack = _MESSAGE_HEADER.pack
            opcode = Opcode.MESSAGE
            parts: list[Any] = []
            times: list[int] = []
            offsets: list[int] = []
            size = 0
            for seq, (t, pieces) in enumerate(zip(ns.tolist(), payloads)):
                n = 0
                for p in pieces:
                    n += len(p)
                times.append(t)
                offsets.append(size)
                parts.append(pack(opcode, _MESSAGE_FIXED + n, channel_id, seq, t, t))
                parts.extend(pieces)
                size += _MESSAGE_HEADER.size + n
                if size >= self._chunk_size:
                    yield b"".join(parts), min(times), max(times), _index_entries(times, offsets)
                    parts, times, offsets, size = [], [], [], 0
            if times:
                yield b"".join(parts), min(times), max(times), _index_entries(times, offsets)

        self._write_chunks(channel_id, chunks(), None)
        self._count_messages(channel_id, ns)

    def _count_messages(self, channel_id: int, ns: np.ndarray) -> None:
        """Add a written stream's messages to the summary statistics."""
        if ns.size:
            lo, hi = int(ns.min()), int(ns.max())
            if self._time_range is not None:
                lo, hi = min(lo, self._time_range[0]), max(hi, self._time_range[1])
            self._time_range = (lo, hi)
        self._message_counts[channel_id] += int(ns.size)

    def _write_chunks(self, channel_id: int, chunks: Iterable[tuple[Any, int, int, Any]], count: int | None) -> None:
        """Compress and write chunks, in order.

        chunks : iterable of (records, start, end, index): the Message records
            of one chunk (bytes-like, or a list of byte views in order, valid
            as long as referenced), the least and greatest log time of its
            messages, and its MessageIndex entries (bytes-like: per message
            its log time and its offset in `records`, u64 LE each).
        count : number of chunks if known; None: the thread pool is started
            only once a second chunk is there (no pool for 0 or 1).

        With ``threads > 1``, up to `threads` chunks are compressed at once on
        a pool while the next ones are built; results are written in order.
        """
        encode = self._encode_chunk
        if not self._pooled() or (count is not None and count <= 1):
            for records, start, end, index in chunks:
                self._write_chunk(channel_id, records, start, end, index, *encode(records))
            return
        chunks = iter(chunks)
        first = next(chunks, None)
        second = next(chunks, None) if first is not None else None
        if second is None:  # at most one chunk: no pool
            if first is not None:
                self._write_chunk(channel_id, *first, *encode(first[0]))
            return
        with ThreadPoolExecutor(self._threads, thread_name_prefix="grabdata-mcap") as pool:
            pending: deque = deque()
            for chunk in itertools.chain((first, second), chunks):
                pending.append((chunk, pool.submit(encode, chunk[0])))
                if len(pending) > self._threads:
                    chunk, job = pending.popleft()
                    self._write_chunk(channel_id, *chunk, *job.result())
            while pending:
                chunk, job = pending.popleft()
                self._write_chunk(channel_id, *chunk, *job.result())

    def _pooled(self) -> bool:
        """Whether _write_chunks compresses (or CRCs) several chunks at once on
        a pool (if there are several); else each chunk is written, and
        flushed, before the next one is taken from the iterable."""
        return self._threads > 1 and bool(self._crc or self._compression)

    def _encode_chunk(self, records: Any) -> tuple[int, Any]:
        """records (bytes-like, or a list of byte views) → (CRC-32 of records or 0, compressed records); thread-safe.

        Without CRC and compression the records pass through as they are (a
        list stays a list, for os.writev)."""
        if not (self._crc or self._compression):
            return 0, records
        records = _joined(records)
        return zlib.crc32(records) if self._crc else 0, self._compress(records)

    def _write_chunk(self, channel_id: int, records: Any, start: int, end: int, index: Any, crc: int, compressed: Any) -> None:
        """One Chunk record + its MessageIndex record + a ChunkIndex entry.

        records : uncompressed Message records (bytes-like or a list of byte
        views); start, end : least and greatest log time; index : the
        MessageIndex entries (bytes-like, 16 bytes per message); crc,
        compressed : from :meth:`_encode_chunk`.
        """
        uncompressed_size = _nbytes(records)
        compressed_size = _nbytes(compressed)
        name = self._compression.encode()
        body = _CHUNK_HEAD.size - _RECORD_START + 4 + len(name) + 8 + compressed_size
        chunk_offset = self._tell()
        self._write(
            _CHUNK_HEAD.pack(Opcode.CHUNK, body, start, end, uncompressed_size, crc)
            + struct.pack("<I", len(name)) + name + struct.pack("<Q", compressed_size)
        )
        if isinstance(compressed, list):
            self._write_views(compressed, compressed_size)
        else:
            self._write(compressed)
        # MessageIndex: channel u16, entries byte length u32, (log_time u64, offset u64)*
        entries = memoryview(index).nbytes
        index_offset = self._tell()
        self._write(_MESSAGE_INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, _MESSAGE_INDEX_HEAD.size - _RECORD_START + entries, channel_id, entries))
        self._write(index)
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=start,
                message_end_time=end,
                chunk_start_offset=chunk_offset,
                chunk_length=_RECORD_START + body,
                message_index_offsets={channel_id: index_offset},
                message_index_length=_MESSAGE_INDEX_HEAD.size + entries,
                compression=self._compression,
                compressed_size=compressed_size,
                uncompressed_size=uncompressed_size,
            )
        )
        self._chunk_count += 1
        # a chunk at a time: the pending views never hold more than one, and
        # _kernel_chunks may pack the next chunk into the same buffer
        self._flush()

    def _finish(self) -> None:
        """DataEnd, summary section (schemas, channels, statistics, chunk and
        metadata indexes), summary offsets, footer, closing magic."""
        self._write(_DATA_END)
        summary_start = self._tell()
        parts: list[bytes] = []
        offsets: list[bytes] = []
        size = 0

        def group(opcode: Opcode, records: Iterable[Any]) -> None:
            nonlocal size
            encoded = [_record_bytes(r) for r in records]
            if not encoded:
                return
            length = sum(map(len, encoded))
            offsets.append(_record_bytes(SummaryOffset(group_opcode=opcode, group_start=summary_start + size, group_length=length)))
            parts.extend(encoded)
            size += length

        lo, hi = self._time_range or (0, 0)
        stats = Statistics(
            message_count=sum(self._message_counts.values()),
            schema_count=len(self._schemas),
            channel_count=len(self._channels),
            attachment_count=0,
            metadata_count=self._metadata_count,
            chunk_count=self._chunk_count,
            message_start_time=lo,
            message_end_time=hi,
            channel_message_counts=dict(self._message_counts),
        )
        group(Opcode.SCHEMA, self._schemas.values())
        group(Opcode.CHANNEL, self._channels.values())
        group(Opcode.STATISTICS, [stats])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + size
        summary = b"".join(parts + offsets)
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start), crc)
        self._write(summary)
        self._write(_record_bytes(Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc)))
        self._write(MCAP0_MAGIC)


def _index_entries(log_times: Any, offsets: Any) -> bytes:
    """(n,) log times and (n,) record offsets → MessageIndex entries (log_time u64, offset u64 LE each)."""
    pairs = np.empty((len(offsets), 2), dtype="<u8")
    pairs[:, 0] = log_times
    pairs[:, 1] = offsets
    return pairs.tobytes()


def _joined(data: Any) -> Any:
    """A list of byte views → one bytes object; anything else as it is."""
    return b"".join(data) if isinstance(data, list) else data


def _nbytes(data: Any) -> int:
    """Byte length of a bytes-like object or of a list of byte views."""
    return sum(map(len, data)) if isinstance(data, list) else memoryview(data).nbytes


def _compressor(name: str):
    """bytes-like → compressed bytes-like for an MCAP chunk compression name.

    Safe to call from several threads at once (zstd: one compressor per
    thread, all with the same settings, so the bytes are the same)."""
    if name == "zstd":
        import zstandard

        local = threading.local()

        def compress(data: Any) -> bytes:
            compressor = getattr(local, "compressor", None)
            if compressor is None:
                compressor = local.compressor = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
            return compressor.compress(data)

        return compress
    if name == "lz4":
        import lz4.frame

        return lz4.frame.compress
    return lambda data: data


def _default_threads() -> int:
    """min(MAX_THREADS, CPUs this process may run on, a pool worker's share of them: grabdata.threads.unit_threads)."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cpus = os.cpu_count() or 1
    return max(1, min(MAX_THREADS, cpus, unit_threads()))


def write_markers_mcap(
    path: str | os.PathLike,
    times: Any,
    points: Any,
    labels: Sequence[str],
    residuals: Any = None,
    *,
    sequence_metadata: Mapping[str, Any] | None = None,
    compression: str = DEFAULT_COMPRESSION,
    threads: int | None = None,
    crc: bool = True,
    hasher: Any = None,
) -> None:
    """Write a markers-only MCAP file in one call.

    times : (T,) float64 seconds; points : (T, M, 3) float32 metres, NaN where
    occluded; labels : (M,) str; residuals : (T, M) float32 metres or None;
    sequence_metadata : flat dict of str → str/number for ``grabdata.sequence``;
    compression, threads, crc, hasher : as for :class:`McapSequenceWriter`.
    """
    with McapSequenceWriter(path, compression=compression, threads=threads, crc=crc, hasher=hasher) as w:
        w.add_metadata(SEQUENCE_METADATA_NAME, {SCHEMA_KEY: SEQUENCE_SCHEMA, **(sequence_metadata or {})})
        w.write_markers(times, points, labels, residuals)


# =============================================================================
# reader
# =============================================================================


def read_metadata_mcap(path: str | os.PathLike) -> dict[str, dict[str, Any]]:
    """All Metadata records of an MCAP file: name → dict (types restored where
    written by grabdata)."""
    from mcap.reader import make_reader

    out: dict[str, dict[str, Any]] = {}
    with open(path, "rb") as f:
        for record in make_reader(f).iter_metadata():
            out[record.name] = _metadata_values(record.metadata)
    return out


def read_markers_mcap(
    path: str | os.PathLike, *, topic: str = MARKERS_TOPIC
) -> tuple[dict[str, Any], np.ndarray, np.ndarray, list[str]]:
    """Read back a marker stream written by :class:`McapSequenceWriter`.

    Returns
    -------
    sequence_metadata : dict
        The ``grabdata.sequence`` record (without its ``grabdata.schema`` key),
        values typed as written; {} if absent.
    times : (T,) float64, seconds
    points : (T, M, 3) float32, metres, NaN where a marker was not in the frame
    labels : (M,) list of str

    Raises
    ------
    ValueError
        Naming `path`: no such topic, a markers schema newer than
        ``MARKERS_SCHEMA``, or a missing label record.
    """
    from mcap.reader import make_reader

    path = Path(path)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        if summary is None:
            raise ValueError(f"{path}: MCAP file has no summary section; rewrite it with grabdata")
        channels = [c for c in summary.channels.values() if c.topic == topic]
        if not channels:
            raise ValueError(f"{path}: no {topic!r} channel; topics are {sorted(c.topic for c in summary.channels.values())}")
        tag = channels[0].metadata.get(SCHEMA_KEY, "")
        if not tag.startswith("markers/"):
            raise ValueError(f"{path}: channel {topic!r} names schema {tag!r}, expected {MARKERS_SCHEMA!r}")
        if _schema_version(tag) > _schema_version(MARKERS_SCHEMA):
            raise ValueError(
                f"{path}: markers schema {tag!r} is newer than this grabdata ({__version__}) reads "
                f"({MARKERS_SCHEMA!r}); upgrade grabdata to read it"
            )
        records = [(r.name, r.metadata) for r in reader.iter_metadata()]
        label_records = [
            m for n, m in records if n == MARKERS_METADATA_NAME and m.get("topic", topic) == topic and LABELS_KEY in m
        ]
        if not label_records:
            raise ValueError(f"{path}: missing Metadata record {MARKERS_METADATA_NAME!r} with the labels of {topic!r}")
        labels = json.loads(label_records[0][LABELS_KEY])
        sequence = _metadata_values(next((m for n, m in records if n == SEQUENCE_METADATA_NAME), {}))
        sequence.pop(SCHEMA_KEY, None)

        times: list[int] = []
        frames: list[bytes] = []
        offsets = None
        for _schema, _channel, message in reader.iter_messages(topics=[topic], log_time_order=True):
            cloud = PointCloud.FromString(message.data)
            if offsets is None:
                offsets = {fld.name: fld.offset for fld in cloud.fields}
                stride = cloud.point_stride
            times.append(message.log_time)
            frames.append(cloud.data)

    M = len(labels)
    T = len(times)
    points = np.full((T, M, 3), np.nan, dtype=np.float32)
    if T and offsets is not None:
        counts = np.array([len(d) // stride for d in frames])
        dtype = np.dtype(
            {
                "names": ["x", "y", "z", "marker"],
                "formats": ["<f4", "<f4", "<f4", "<u2"],
                "offsets": [offsets[n] for n in ("x", "y", "z", "marker")],
                "itemsize": stride,
            }
        )
        rec = np.frombuffer(b"".join(frames), dtype=dtype)
        frame = np.repeat(np.arange(T), counts)
        marker = rec["marker"].astype(np.int64)
        if np.any(marker >= M):
            raise ValueError(f"{path}: marker index {int(marker.max())} out of range for {M} labels")
        points[frame, marker] = np.stack([rec["x"], rec["y"], rec["z"]], axis=1)
    return sequence, np.asarray(times, dtype=np.float64) / _NS_PER_S, points, labels
