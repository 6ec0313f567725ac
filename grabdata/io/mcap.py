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
are assembled directly rather than through ``mcap.writer.Writer.add_message``.
The records around the chunks (header, schema, channel, metadata, summary,
footer) are written with ``mcap.records``.
"""

from __future__ import annotations

import json
import os
import struct
import zlib
from pathlib import Path
from typing import Any, Mapping, Sequence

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
    Chunk,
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

from grabdata import __version__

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
# Measured on 100 markers x 60k frames (1 mm noise, 5 % occluded), 2-core VM,
# whole write: none 0.48 s / 123 MB, lz4 0.57 s / 116 MB, zstd-1 0.67 s / 99 MB,
# zstd-3 1.0 s / 89 MB. zstd level 1 is the best size for well under a second.
DEFAULT_COMPRESSION = "zstd"
ZSTD_LEVEL = 1
# Largest marker count the uint16 marker field can index.
MAX_MARKERS = 65535

_NS_PER_S = 1_000_000_000
# Message record prefix: opcode u8, record length u64, channel u16,
# sequence u32, log_time u64, publish_time u64.
_MESSAGE_HEADER = struct.Struct("<BQHIQQ")
_MESSAGE_FIXED = _MESSAGE_HEADER.size - 9  # record body bytes before the payload

# PointCloud point fields: (name, byte offset, PackedElementField type);
# write_markers fills the (N, 5) 4-byte words in this order.
_POINT_FIELDS = [
    ("x", 0, PackedElementField.FLOAT32),
    ("y", 4, PackedElementField.FLOAT32),
    ("z", 8, PackedElementField.FLOAT32),
    ("residual", 12, PackedElementField.FLOAT32),
    ("marker", 16, PackedElementField.UINT16),
]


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


def _varints(values: np.ndarray) -> list[bytes]:
    """(N,) non-negative ints < 2**63 → N protobuf varints (vectorised)."""
    v = np.asarray(values, dtype=np.uint64)
    groups = ((v[:, None] >> (7 * np.arange(10, dtype=np.uint64))) & np.uint64(0x7F)).astype(np.uint8)  # (N, 10)
    high = v[:, None] >> (7 * np.arange(10, dtype=np.uint64))  # (N, 10) value left at each group
    n = np.maximum((high > 0).sum(axis=1), 1)  # (N,) bytes per varint
    groups[np.arange(10) < (n[:, None] - 1)] |= 0x80  # continuation bits
    flat = groups.tobytes()
    return [flat[10 * i : 10 * i + k] for i, k in enumerate(n.tolist())]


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


def _file_descriptor_set(message_class: Any) -> bytes:
    """Serialized FileDescriptorSet of `message_class` and all its imports
    (the MCAP ``protobuf`` schema encoding), dependencies first."""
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
# input validation
# =============================================================================


def _check_times(times: Any, name: str = "times") -> np.ndarray:
    """(T,) float64 seconds, finite, >= 0, non-decreasing → (T,) int64 ns."""
    t = np.asarray(times, dtype=np.float64)
    if t.ndim != 1:
        raise ValueError(f"{name} must be (T,) float64 seconds, got shape {t.shape}")
    if not np.all(np.isfinite(t)) or np.any(t < 0):
        raise ValueError(f"{name} must be finite and >= 0 seconds (MCAP times are unsigned)")
    ns = np.rint(t * _NS_PER_S).astype(np.int64)
    if np.any(np.diff(ns) < 0):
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
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        compression: str = DEFAULT_COMPRESSION,
        chunk_size: int = CHUNK_SIZE,
    ) -> None:
        if compression not in ("zstd", "lz4", ""):
            raise ValueError(f"compression must be 'zstd', 'lz4' or '', got {compression!r}")
        self.path = Path(path)
        if not self.path.parent.is_dir():
            raise ValueError(f"{self.path}: folder {self.path.parent} does not exist; create it first")
        self._compress = _compressor(compression)
        self._compression = compression
        self._chunk_size = int(chunk_size)
        self._tmp = self.path.with_name(f".{self.path.name}.tmp")
        self._file = open(self._tmp, "wb")
        self._closed = False
        self._schemas: dict[str, Schema] = {}
        self._channels: dict[str, Channel] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._message_counts: dict[int, int] = {}
        self._time_range: tuple[int, int] | None = None
        self._metadata_count = 0
        self._chunk_count = 0
        self._write(MCAP0_MAGIC)
        self._write_record(Header(profile="", library=LIBRARY))

    # --- lifecycle -------------------------------------------------------------

    def __enter__(self) -> McapSequenceWriter:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def close(self) -> None:
        """Write summary and footer, fsync, and move the file into place."""
        if self._closed:
            return
        try:
            self._finish()
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
            os.replace(self._tmp, self.path)
            _fsync_dir(self.path.parent)
        except BaseException:
            self.abort()
            raise
        self._closed = True

    def abort(self) -> None:
        """Drop everything written so far; `path` is left as it was."""
        if self._closed:
            return
        self._closed = True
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
        offset = self._file.tell()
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
        # visible where x, y and z are all finite (a sum of floats is finite
        # only if every term is; cheaper than isfinite(P).all(axis=2)).
        visible = np.isfinite(P[..., 0] + P[..., 1] + P[..., 2])  # (T, M) bool

        # Gather the visible points once, (N, 5) 4-byte words in the PointCloud
        # point layout: x, y, z, residual, marker (little-endian u16 + 2 zero
        # bytes). Rows are taken as opaque 12-byte records (fast numpy take).
        idx = np.flatnonzero(visible)  # (N,) into T*M, frame-major
        rec = np.empty((idx.size, POINT_STRIDE // 4), dtype=np.float32)
        xyz = np.ascontiguousarray(P).view(np.dtype((np.void, 12))).reshape(T * M)
        rec[:, :3] = xyz.take(idx).view(np.float32).reshape(-1, 3)
        rec[:, 3] = np.nan if residuals is None else R.reshape(T * M).take(idx)
        rec.view(np.uint32)[:, 4] = (idx % M).astype(np.uint32)
        data = memoryview(rec).cast("B")
        sizes = visible.sum(axis=1) * POINT_STRIDE  # (T,) bytes of data per frame
        ends = np.cumsum(sizes).tolist()
        stamps = _timestamp_fields(_PC_TIMESTAMP, ns)
        data_lengths = _varints(sizes)

        channel_id = self._channel(
            topic, PointCloud, {SCHEMA_KEY: MARKERS_SCHEMA}
        )
        self.add_metadata(
            MARKERS_METADATA_NAME,
            {SCHEMA_KEY: MARKERS_SCHEMA, "topic": topic, LABELS_KEY: json.dumps(labels, ensure_ascii=False)},
        )

        def payloads():
            start = 0
            for stamp, length, end in zip(stamps, data_lengths, ends):
                if end == start:  # nothing visible: proto3 omits an empty bytes field
                    yield (stamp, _PC_CONSTANT)
                else:
                    yield (stamp, _PC_CONSTANT, _PC_DATA, length, data[start:end])
                start = end

        self._write_messages(channel_id, ns, payloads())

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

    def _write(self, data: bytes) -> None:
        self._file.write(data)

    def _write_record(self, record: Any) -> int:
        builder = RecordBuilder()
        record.write(builder)
        data = builder.end()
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
        the i-th tuple of parts) into chunks of about `chunk_size` bytes."""
        pack = _MESSAGE_HEADER.pack
        opcode = Opcode.MESSAGE
        parts: list[Any] = []
        index: list[tuple[int, int]] = []  # (log_time, offset in chunk)
        size = 0
        for seq, (t, pieces) in enumerate(zip(ns.tolist(), payloads)):
            n = 0
            for p in pieces:
                n += len(p)
            index.append((t, size))
            parts.append(pack(opcode, _MESSAGE_FIXED + n, channel_id, seq, t, t))
            parts.extend(pieces)
            size += _MESSAGE_HEADER.size + n
            if size >= self._chunk_size:
                self._write_chunk(channel_id, parts, index)
                parts, index, size = [], [], 0
        if index:
            self._write_chunk(channel_id, parts, index)
        if ns.size:
            lo, hi = int(ns.min()), int(ns.max())
            if self._time_range is not None:
                lo, hi = min(lo, self._time_range[0]), max(hi, self._time_range[1])
            self._time_range = (lo, hi)
        self._message_counts[channel_id] += int(ns.size)

    def _write_chunk(self, channel_id: int, parts: list[Any], index: list[tuple[int, int]]) -> None:
        """One Chunk record + its MessageIndex record + a ChunkIndex entry."""
        raw = b"".join(parts)
        times = [t for t, _ in index]
        compressed = self._compress(raw)
        chunk = Chunk(
            message_start_time=min(times),
            message_end_time=max(times),
            uncompressed_size=len(raw),
            uncompressed_crc=zlib.crc32(raw),
            compression=self._compression,
            data=compressed,
        )
        chunk_offset = self._file.tell()
        chunk_length = self._write_record(chunk)
        # MessageIndex: channel u16, records byte length u32, (log_time u64, offset u64)*
        pairs = np.asarray(index, dtype="<u8").tobytes()
        message_index = struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 2 + 4 + len(pairs), channel_id, len(pairs)) + pairs
        index_offset = self._file.tell()
        self._write(message_index)
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=chunk.message_start_time,
                message_end_time=chunk.message_end_time,
                chunk_start_offset=chunk_offset,
                chunk_length=chunk_length,
                message_index_offsets={channel_id: index_offset},
                message_index_length=len(message_index),
                compression=self._compression,
                compressed_size=len(compressed),
                uncompressed_size=len(raw),
            )
        )
        self._chunk_count += 1

    def _finish(self) -> None:
        """DataEnd, summary section (schemas, channels, statistics, chunk and
        metadata indexes), summary offsets, footer, closing magic."""
        self._write_record(DataEnd(data_section_crc=0))
        summary_start = self._file.tell()
        builder = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records: list[Any]) -> None:
            if not records:
                return
            start = builder.count
            for r in records:
                r.write(builder)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start, group_length=builder.count - start))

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
        group(Opcode.SCHEMA, list(self._schemas.values()))
        group(Opcode.CHANNEL, list(self._channels.values()))
        group(Opcode.STATISTICS, [stats])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + builder.count
        for o in offsets:
            o.write(builder)
        summary = builder.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start), crc)
        self._write(summary)
        self._write_record(Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc))
        self._write(MCAP0_MAGIC)


def _compressor(name: str):
    """bytes → compressed bytes for an MCAP chunk compression name."""
    if name == "zstd":
        import zstandard

        return zstandard.ZstdCompressor(level=ZSTD_LEVEL).compress
    if name == "lz4":
        import lz4.frame

        return lz4.frame.compress
    return bytes


def _fsync_dir(folder: Path) -> None:
    """Make a rename in `folder` durable (no-op where directories can't be opened)."""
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


def write_markers_mcap(
    path: str | os.PathLike,
    times: Any,
    points: Any,
    labels: Sequence[str],
    residuals: Any = None,
    *,
    sequence_metadata: Mapping[str, Any] | None = None,
) -> None:
    """Write a markers-only MCAP file in one call.

    times : (T,) float64 seconds; points : (T, M, 3) float32 metres, NaN where
    occluded; labels : (M,) str; residuals : (T, M) float32 metres or None;
    sequence_metadata : flat dict of str → str/number for ``grabdata.sequence``.
    """
    with McapSequenceWriter(path) as w:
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
