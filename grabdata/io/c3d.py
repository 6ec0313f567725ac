"""Reading C3D motion-capture files into metre-valued numpy arrays, fast.

The header and parameter section are parsed by the `c3d` package (py-c3d);
the data block is then read with numpy in one go and converted with whole-array
operations, whatever the processor format (Intel, DEC, MIPS) and storage
(int16 × POINT:SCALE, or float when POINT:SCALE < 0).

Conventions (see DESIGN.md): coordinates in metres, converted once from
POINT:UNITS; a point is missing (NaN) when its residual word is negative or any
of its coordinates is not finite, whatever the residual says. The 4th word of
each point follows the C3D specification: high byte = camera mask, low byte =
residual in units of |POINT:SCALE| (ezc3d swaps the two bytes; py-c3d keeps
invalid points' raw coordinates — neither is copied here).

Every problem with a file raises one `C3DError` naming the file, the problem
and what to do; disagreements that can be resolved from what is on disk
(header vs parameters) become entries in `C3DRecording.warnings`.
"""

from __future__ import annotations

import io
import math
import os
import struct
import warnings as _warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import c3d as _pyc3d
import numpy as np

from grabdata.errors import InputError

__all__ = ["C3DError", "C3DRecording", "read_c3d", "UNIT_TO_METRES"]

# Size of a C3D block; the header is block 1, the data starts on a block.
BLOCK_BYTES = 512
# Second byte of the header: the C3D "magic" key.
C3D_KEY = 0x50
# The parameter section opens with 4 bytes: reserved, key, block count, processor.
PARAM_PREAMBLE_BYTES = 4
# Processor codes (byte 4 of the parameter section) → names.
PROCESSOR_NAMES = {_pyc3d.PROCESSOR_INTEL: "intel", _pyc3d.PROCESSOR_DEC: "dec",
                   _pyc3d.PROCESSOR_MIPS: "mips"}
# POINT:UNITS spellings (lower case, stripped) → metres per unit.
UNIT_TO_METRES = {
    "mm": 1e-3, "millimeter": 1e-3, "millimeters": 1e-3, "millimetre": 1e-3, "millimetres": 1e-3,
    "cm": 1e-2, "centimeter": 1e-2, "centimeters": 1e-2, "centimetre": 1e-2, "centimetres": 1e-2,
    "m": 1.0, "meter": 1.0, "meters": 1.0, "metre": 1.0, "metres": 1.0,
}
# POINT:UNITS assumed when the parameter is absent (the C3D default).
DEFAULT_UNITS = "mm"
# Frame numbers and counts held in one 16-bit word saturate here.
UINT16_MAX = 0xFFFF
# Two 16-bit words (TRIAL:ACTUAL_*_FIELD) combine as low + high × 2**16.
WORD_BASE = 1 << 16
# Masks of the 4th point word: low byte = residual, high byte = camera mask.
RESIDUAL_BYTE_MASK = 0xFF
CAMERA_BYTE_SHIFT = 8
# VAX F-float: exponent bias 2 above IEEE's, 16-bit words swapped. Decoding
# swaps the words and lowers the exponent by 2 (one step of the top byte),
# leaving values whose top exponent bits are zero as they are, as py-c3d does.
DEC_EXPONENT_TOP_MASK = np.uint32(0x7F000000)
DEC_EXPONENT_STEP = np.uint32(0x01000000)
# Four numpy booleans, all True, read as one native uint32.
ALL_FINITE_WORD = np.frombuffer(np.ones(4, dtype=bool).tobytes(), dtype=np.uint32)[0]
# Points converted per chunk (~1 MiB of float words): temporaries stay in cache.
CHUNK_POINTS = 1 << 16
# Files with at least this many chunks are converted on threads …
MIN_CHUNKS_FOR_THREADS = 4
# … with at most this many of them.
MAX_THREADS = 8
# Relative tolerance when checking that ANALOG:RATE is a multiple of POINT:RATE.
RATE_RATIO_TOL = 1e-4
# Where unresolved labels get their name: "M" + zero-based point index.
EMPTY_LABEL_FORMAT = "M{:03d}"
# Separator of Vicon subject prefixes ("s1:RTHM").
SUBJECT_SEPARATOR = ":"


# What py-c3d and numpy raise on malformed parameters (beyond struct and size checks).
_GARBAGE_ERRORS = (AssertionError, struct.error, TypeError, ValueError, IndexError, KeyError,
                   OverflowError, ZeroDivisionError, UnicodeError)


class C3DError(InputError):
    """A C3D file that cannot be read; the message names the file, the problem and what to do."""


@dataclass(frozen=True)
class C3DRecording:
    """One C3D file's contents, in SI units.

    Attributes
    ----------
    path : str
    labels : (M,) str — final unique labels, e.g. "s1:RTHM".
    subjects : (M,) str — Vicon subject prefix before ":" or "".
    markers : (M,) str — marker name after the prefix.
    points : (T, M, 3) float32, metres, NaN where missing. For float files
        this is a strided view into the converted frame buffer (no copy);
        use ``np.ascontiguousarray`` where a contiguous array is needed.
    residuals : (T, M) float32, metres, NaN where missing.
    camera_masks : (T, M) uint8, bit k set when camera k+1 saw the point; 0 where missing.
    rate : float, Hz (POINT:RATE).
    first_frame : int, number of the first frame.
    processor : "intel" | "dec" | "mips".
    storage : "float" | "int".
    units : str, POINT:UNITS as found (e.g. "mm").
    scale : float, POINT:SCALE as found (negative for float storage), in `units`.
    manufacturer : {str: str}, MANUFACTURER group parameters (empty if absent).
    analog : (T*S, C) float32, physical units (ANALOG:UNITS), or None when C = 0.
    analog_labels, analog_units : (C,) str.
    analog_rate : float, Hz; S = analog_rate / rate samples per frame.
    renamed : ((original, new), …) for labels that were empty or duplicated.
    warnings : (str, …) disagreements found and how they were resolved.
    """

    path: str
    labels: tuple[str, ...]
    subjects: tuple[str, ...]
    markers: tuple[str, ...]
    points: np.ndarray
    residuals: np.ndarray
    camera_masks: np.ndarray
    rate: float
    first_frame: int
    processor: str
    storage: str
    units: str
    scale: float
    manufacturer: dict[str, str] = field(default_factory=dict)
    analog: np.ndarray | None = None
    analog_labels: tuple[str, ...] = ()
    analog_units: tuple[str, ...] = ()
    analog_rate: float = 0.0
    renamed: tuple[tuple[str, str], ...] = ()
    warnings: tuple[str, ...] = ()

    @property
    def n_frames(self) -> int:
        """T, the number of point frames."""
        return int(self.points.shape[0])

    @property
    def n_markers(self) -> int:
        """M, the number of points (markers)."""
        return int(self.points.shape[1])


class _Reader(_pyc3d.Reader):
    """py-c3d's reader without its consistency asserts: disagreements are resolved here."""

    def _check_metadata(self):  # noqa: D401 - overrides an assert-only check
        pass


def _fail(path, problem: str, todo: str) -> C3DError:
    return C3DError(f"{path}: {problem}. {todo}")


def _float_param(reader, key: str) -> float | None:
    p = reader.get(key)
    if p is None or not p.bytes:
        return None
    if p.bytes_per_element == 4:
        return float(p.float_value)
    if p.bytes_per_element == 2:
        return float(p.uint16_value)
    if p.bytes_per_element == 1:
        return float(p.uint8_value)
    return None


def _int_param(reader, key: str) -> int | None:
    p = reader.get(key)
    if p is None or not p.bytes or (p.dimensions and p.num_elements == 0):
        return None
    if p.bytes_per_element == 4:  # some writers store counts as floats
        value = float(p.float_value)
        return int(value) if math.isfinite(value) else None
    if p.bytes_per_element == 2:
        return int(p.uint16_value)
    if p.bytes_per_element == 1:
        return int(p.uint8_value)
    return None


def _strings(reader, key: str) -> list[str]:
    p = reader.get(key)
    if p is None or p.bytes_per_element != -1 or not p.bytes:
        return []
    if len(p.dimensions) <= 1:
        return [_decode(p.bytes).strip()]
    width = p.dimensions[0]  # strings are stored column-major: (width, count …)
    raw = p.bytes
    return [_decode(raw[i:i + width]).strip() for i in range(0, len(raw) - width + 1, width)]


def _decode(raw: bytes) -> str:
    """Parameter text: UTF-8 where valid, else Latin-1 (as py-c3d), without NULs."""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")
    return text.replace("\x00", "")


def _numbers(reader, key: str, n: int, default: float, signed: bool = True) -> np.ndarray:
    """(n,) float64 from a numeric parameter (scalar or array, any processor), padded with `default`."""
    out = np.full(n, default, dtype=np.float64)
    p = reader.get(key)
    if p is None or not p.bytes or n == 0 or p.bytes_per_element not in (1, 2, 4):
        return out
    processor = reader.proc_type.lower()
    size = p.bytes_per_element
    raw = p.bytes[: len(p.bytes) // size * size]
    if size == 4 and processor == "dec":
        values = _decode_dec(np.frombuffer(raw, dtype="<u4"))
    else:
        kind = "f" if size == 4 else "i" if signed else "u"
        order = ">" if processor == "mips" else "<"
        values = np.frombuffer(raw, dtype=f"{order}{kind}{size}")
    k = min(n, values.size)
    out[:k] = values[:k]
    return out


def _point_labels(reader) -> list[str]:
    """POINT:LABELS followed by LABELS2, LABELS3 … (stop at the first absent one)."""
    labels = _strings(reader, "POINT:LABELS")
    k = 2
    while reader.get(f"POINT:LABELS{k}") is not None:
        labels += _strings(reader, f"POINT:LABELS{k}")
        k += 1
    return labels


def _unique_labels(raw: list[str], n: int) -> tuple[list[str], list[tuple[str, str]]]:
    """Make n labels unique and non-empty, deterministically.

    Empty (or absent) label i → "M{i:03d}" (zero-based index); a repeat of an
    earlier label → "NAME_2", "NAME_3" … (skipping names already taken).
    Returns (labels, renamed pairs (original, new)).
    """
    raw = (list(raw) + [""] * n)[:n]
    taken = set(s for s in raw if s)
    seen: set[str] = set()
    out, renamed = [], []
    for i, name in enumerate(raw):
        new = name
        if not name:
            new = EMPTY_LABEL_FORMAT.format(i)
            k = 2
            while new in taken:
                new = f"{EMPTY_LABEL_FORMAT.format(i)}_{k}"
                k += 1
        elif name in seen:
            k = 2
            while f"{name}_{k}" in taken:
                k += 1
            new = f"{name}_{k}"
        if new != name:
            renamed.append((name, new))
        taken.add(new)
        seen.add(new)
        out.append(new)
    return out, renamed


def _frame_candidates(reader) -> tuple[list[int], int]:
    """Frame counts the file declares, most trusted first; and the first frame number."""
    header = reader.header
    first = int(header.first_frame)
    start = reader.get("TRIAL:ACTUAL_START_FIELD")
    if start is not None and start.bytes_per_element == 2 and start.num_elements >= 2:
        lo, hi = (int(w) for w in start.uint16_array.ravel()[:2])
        first = lo + hi * WORD_BASE
    counts = []
    end = reader.get("TRIAL:ACTUAL_END_FIELD")
    if end is not None and end.bytes_per_element == 2 and end.num_elements >= 2:
        lo, hi = (int(w) for w in end.uint16_array.ravel()[:2])
        counts.append(lo + hi * WORD_BASE - first + 1)
    for key in ("POINT:LONG_FRAMES", "POINT:FRAMES"):
        value = _int_param(reader, key)
        if value is not None:
            counts.append(value)
    counts.append(int(header.last_frame) - int(header.first_frame) + 1)
    return counts, first


def _decode_dec(raw_u32: np.ndarray) -> np.ndarray:
    """(…) uint32 VAX F-float words (little-endian 16-bit pairs) → (…) float32 IEEE."""
    w = (raw_u32 >> np.uint32(16)) | (raw_u32 << np.uint32(16))
    w -= np.where((w & DEC_EXPONENT_TOP_MASK) != 0, DEC_EXPONENT_STEP, np.uint32(0))
    return w.view(np.float32)


def read_c3d(path) -> C3DRecording:
    """Read a C3D file (any processor, float or integer storage) into a `C3DRecording`.

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    C3DRecording
        points (T, M, 3) float32 metres with NaN where missing, residuals
        (T, M) float32 metres, camera_masks (T, M) uint8, analog (T*S, C)
        float32 physical units, labels, rates and metadata.

    Raises
    ------
    C3DError
        The file is missing, not C3D, truncated, holds zero frames, declares
        more data than it holds, or has an unusable scale, rate or unit.
    """
    path = os.fspath(path)
    try:
        with np.errstate(all="ignore"):  # garbage words may overflow; they stay inf / NaN
            return _read(path)
    except C3DError:
        raise
    except _GARBAGE_ERRORS as exc:  # py-c3d's accessors assert or fail on malformed parameters
        raise _fail(path, f"the parameters cannot be interpreted ({type(exc).__name__}: {exc})",
                    "The file is corrupt; export it again") from exc


def _read(path: str) -> C3DRecording:
    try:
        with open(path, "rb") as f:
            # One read into a writable buffer: the point data is converted in place.
            blob = np.empty(os.fstat(f.fileno()).st_size, dtype=np.uint8)
            f.readinto(blob)
    except OSError as exc:
        raise _fail(path, f"cannot open the file ({exc.strerror or exc})",
                    "Check the path and the file's permissions") from exc
    notes: list[str] = []
    reader = _parse_metadata(path, blob)
    header = reader.header
    processor = reader.proc_type.lower()

    # Scale and storage.
    scale = _float_param(reader, "POINT:SCALE")
    if scale is None:
        scale = float(header.scale_factor)
        notes.append(f"POINT:SCALE absent; used the header scale {scale}")
    elif not math.isclose(scale, float(header.scale_factor), rel_tol=1e-6):
        notes.append(f"header scale {header.scale_factor} != POINT:SCALE {scale}; used POINT:SCALE")
    if not math.isfinite(scale) or scale == 0:
        raise _fail(path, f"POINT:SCALE is {scale}, not a usable non-zero number",
                    "Rewrite the file with a finite POINT:SCALE (negative for float data)")
    is_float = scale < 0
    storage = "float" if is_float else "int"

    # Rate.
    rate = _float_param(reader, "POINT:RATE")
    if rate is None:
        raise _fail(path, "POINT:RATE is missing",
                    "Add POINT:RATE (frames per second) to the file's parameters")
    if not (math.isfinite(rate) and rate > 0):
        raise _fail(path, f"POINT:RATE is {rate}, not a positive frame rate",
                    "Fix POINT:RATE in the file's parameters")
    if not math.isclose(rate, float(header.frame_rate), rel_tol=1e-6):
        notes.append(f"header rate {header.frame_rate} Hz != POINT:RATE {rate} Hz; used POINT:RATE")

    # Units.
    units_list = _strings(reader, "POINT:UNITS")
    units = units_list[0] if units_list else ""
    if not units:
        units = DEFAULT_UNITS
        notes.append(f"POINT:UNITS absent; assumed {DEFAULT_UNITS}")
    factor = UNIT_TO_METRES.get(units.strip().lower())
    if factor is None:
        raise _fail(path, f"POINT:UNITS is {units!r}, which is not a known length unit",
                    f"Use one of {sorted(set(k for k in UNIT_TO_METRES if len(k) <= 2))}")

    # Analog layout.
    analog_used = _int_param(reader, "ANALOG:USED")
    if analog_used is None:
        analog_used = int(header.analog_count // max(header.analog_per_frame, 1))
    analog_rate = _float_param(reader, "ANALOG:RATE")
    if analog_rate is None or not math.isfinite(analog_rate) or analog_rate <= 0:
        analog_rate = float(header.analog_per_frame) * rate
    S = int(round(analog_rate / rate)) if analog_used else 0
    if analog_used and (S < 1 or abs(S * rate - analog_rate) > RATE_RATIO_TOL * analog_rate):
        raise _fail(path, f"ANALOG:RATE {analog_rate} Hz is not a whole multiple of POINT:RATE {rate} Hz",
                    "Fix ANALOG:RATE so each point frame holds a whole number of analog samples")
    if analog_used and header.analog_count != analog_used * S:
        notes.append(f"header analog words per frame {header.analog_count} != ANALOG:USED "
                     f"{analog_used} × {S} samples; used the parameters")

    # Layout: pick the point count and frame count that the data block holds.
    used = _int_param(reader, "POINT:USED")
    point_counts = [c for c in dict.fromkeys([used, int(header.point_count)]) if c is not None]
    frame_counts, first_frame = _frame_candidates(reader)
    data_start = (int(header.data_block) - 1) * BLOCK_BYTES
    if header.data_block < 1 or data_start > len(blob):
        raise _fail(path, f"the data block starts at block {header.data_block}, beyond the "
                    f"file's {len(blob)} bytes", "The file is truncated or corrupt; export it again")
    available = len(blob) - data_start
    word = 4 if is_float else 2
    M, T = _choose_layout(path, point_counts, frame_counts, analog_used * S, word, available)
    if len(point_counts) > 1:
        notes.append(f"POINT:USED {used} != header point count {header.point_count}; the data "
                     f"block holds {M} points per frame, used {M}")
    # A 16-bit count (header last frame, POINT:FRAMES) saturates on long files: not a disagreement.
    saturated = {UINT16_MAX, UINT16_MAX - int(header.first_frame) + 1} if T > UINT16_MAX else set()
    if any(c != T and c not in saturated for c in frame_counts):
        notes.append(f"declared frame counts {frame_counts} disagree; the data block holds {T} frames, used {T}")

    # Data block: one read, one view, whole-array conversion.
    F = 4 * M + analog_used * S
    words = _native_words(blob[data_start:data_start + T * F * word], processor, is_float).reshape(T, F)
    points, residuals, cameras = _convert_points(words, M, abs(scale), factor, is_float)

    analog = None
    analog_labels: tuple[str, ...] = ()
    analog_units: tuple[str, ...] = ()
    if analog_used:
        analog = _convert_analog(reader, words[:, 4 * M:], analog_used, S, is_float)
        analog_labels = tuple((_strings(reader, "ANALOG:LABELS") + [""] * analog_used)[:analog_used])
        analog_units = tuple((_strings(reader, "ANALOG:UNITS") + [""] * analog_used)[:analog_used])

    labels, renamed = _unique_labels(_point_labels(reader), M)
    split = [s.partition(SUBJECT_SEPARATOR) for s in labels]
    subjects = tuple(a if sep else "" for a, sep, _ in split)
    markers = tuple(b if sep else a for a, sep, b in split)

    return C3DRecording(
        path=path, labels=tuple(labels), subjects=subjects, markers=markers,
        points=points, residuals=residuals, camera_masks=cameras,
        rate=float(rate), first_frame=int(first_frame), processor=processor, storage=storage,
        units=units, scale=float(scale), manufacturer=_manufacturer(reader),
        analog=analog, analog_labels=analog_labels, analog_units=analog_units,
        analog_rate=float(analog_rate) if analog_used else 0.0,
        renamed=tuple(renamed), warnings=tuple(notes),
    )


def _parse_metadata(path, blob: bytes):
    """Header + parameter section through py-c3d; any failure becomes a C3DError."""
    if len(blob) < BLOCK_BYTES:
        raise _fail(path, f"the file holds {len(blob)} bytes, less than a C3D header ({BLOCK_BYTES})",
                    "The file is truncated or not C3D; export it again")
    if blob[1] != C3D_KEY:
        raise _fail(path, f"byte 2 is {blob[1]:#04x}, not the C3D key {C3D_KEY:#04x}",
                    "This is not a C3D file; check the path")
    param_start = (int(blob[0]) - 1) * BLOCK_BYTES
    if blob[0] < 2 or param_start + PARAM_PREAMBLE_BYTES > len(blob):
        raise _fail(path, f"the parameter section (block {blob[0]}) lies outside the file",
                    "The file is truncated or corrupt; export it again")
    if blob[param_start + 3] not in PROCESSOR_NAMES:
        raise _fail(path, f"processor code {blob[param_start + 3]} is not Intel (84), DEC (85) or MIPS (86)",
                    "The parameter section is corrupt; export the file again")
    # py-c3d sees only the header and parameter blocks, never the data.
    param_end = param_start + int(blob[param_start + 2]) * BLOCK_BYTES
    prefix = blob[:max(param_end, param_start + PARAM_PREAMBLE_BYTES)].tobytes()
    try:
        with _warnings.catch_warnings():
            _warnings.simplefilter("ignore")
            return _Reader(io.BytesIO(prefix))
    except Exception as exc:  # py-c3d raises anything on garbage: struct.error, AssertionError …
        raise _fail(path, f"the parameter section cannot be parsed ({type(exc).__name__}: {exc})",
                    "The file is truncated or corrupt; export it again") from exc


def _choose_layout(path, point_counts: list[int], frame_counts: list[int], analog_words: int,
                   word: int, available: int) -> tuple[int, int]:
    """(M, T) among the declared counts whose data fits `available` bytes.

    Prefers, in declaration order, a layout whose data ends in the file's last
    block (the rest is padding), then one that leaves less than a block and a
    frame over, then any that fits. Never trusts a count before checking its
    bytes against the file size.
    """
    fitting = []
    for M in point_counts:
        frame_bytes = (4 * M + analog_words) * word
        if frame_bytes <= 0:
            continue
        for T in dict.fromkeys(frame_counts):
            if T <= 0:
                continue
            need = T * frame_bytes
            if need <= available:
                exact = available <= -(-need // BLOCK_BYTES) * BLOCK_BYTES
                tight = available - need < BLOCK_BYTES + frame_bytes
                fitting.append((0 if exact else 1 if tight else 2, M, T))
    if not fitting:
        if all(T <= 0 for T in frame_counts):
            raise _fail(path, "the file declares zero frames", "Export a recording with at least one frame")
        raise _fail(path, f"the header and parameters declare {max(frame_counts)} frames of "
                    f"{max(point_counts)} points, more than the {available} data bytes hold",
                    "The file is truncated; export it again")
    _, M, T = min(fitting, key=lambda t: t[0])
    return M, T


def _native_words(data: np.ndarray, processor: str, is_float: bool) -> np.ndarray:
    """(N·word,) uint8 data block → (N,) native float32 or int16 words, in place where possible."""
    if not is_float:
        return data.view(">i2" if processor == "mips" else "<i2").astype(np.int16, copy=False)
    if processor == "mips":
        words = data.view(">f4")
        words.byteswap(inplace=True)
        return words.view(np.float32)
    if processor == "dec":
        return _decode_dec(data.view("<u4"))
    return data.view(np.float32)


def _convert_points(words: np.ndarray, M: int, scale_mag: float, factor: float, is_float: bool):
    """(T, F) native frame words, the first 4·M of each frame the points → points, residuals, masks.

    Returns points (T, M, 3) float32 metres, residuals (T, M) float32 metres,
    camera masks (T, M) uint8; NaN / 0 where missing (4th word negative, or
    any coordinate or the 4th word not finite). Float words are converted in
    place, so `points` is then a (T, M, 3) view of `words`. The work runs in
    cache-sized chunks of frames (no large temporaries), on threads for big
    files; the results do not depend on the chunking.
    """
    T = words.shape[0]
    raw = words[:, :4 * M].reshape(T, M, 4)
    points = raw[..., :3] if is_float else np.empty((T, M, 3), dtype=np.float32)
    residuals = np.empty((T, M), dtype=np.float32)
    cameras = np.empty((T, M), dtype=np.uint8)
    coord_step = factor if is_float else factor * scale_mag  # metres per stored unit
    # The residual byte counts steps of |scale| file units: metres = byte × |scale| × factor.
    residual_step = scale_mag * factor
    step = max(1, CHUNK_POINTS // max(M, 1))
    spans = [(a, min(a + step, T)) for a in range(0, T, step)]

    def convert(span):
        a, b = span
        _convert_chunk(words[a:b], M, points[a:b], residuals[a:b], cameras[a:b],
                       coord_step, residual_step, is_float)

    if len(spans) >= MIN_CHUNKS_FOR_THREADS and _thread_count() > 1:
        list(_pool().map(convert, spans))
    else:
        for span in spans:
            convert(span)
    return points, residuals, cameras


def _convert_chunk(words, M: int, points, residuals, cameras, coord_step: float,
                   residual_step: float, is_float: bool) -> None:
    """Convert (t, F) C-contiguous frame words into the (t, M, 3) / (t, M) / (t, M) outputs given."""
    t, F = words.shape
    raw = words[:, :4 * M].reshape(t, M, 4)
    last = raw[..., 3].astype(np.int32)  # float words truncate toward zero, as py-c3d does
    missing = last < 0
    if is_float:
        finite = np.empty(raw.shape, dtype=bool)  # C-contiguous: 4 booleans per uint32
        np.isfinite(raw, out=finite)
        missing |= finite.view(np.uint32).reshape(missing.shape) != ALL_FINITE_WORD
        np.multiply(raw, np.float32(coord_step), out=raw)  # `points` is a view of `raw`
    else:
        np.multiply(raw[..., :3], np.float32(coord_step), out=points)
    np.multiply(last & RESIDUAL_BYTE_MASK, np.float32(residual_step), out=residuals, dtype=np.float32)
    np.right_shift(last, CAMERA_BYTE_SHIFT, out=last)
    last &= RESIDUAL_BYTE_MASK
    np.copyto(cameras, last, casting="unsafe")
    # Missing points are few: write NaN / 0 through flat indices (much faster than masks).
    idx = np.flatnonzero(missing)
    if idx.size:
        if is_float:  # point m of frame r starts at word r·F + 4·m
            flat, base = words.reshape(-1), idx * 4 + (idx // M) * (F - 4 * M)
        else:
            flat, base = points.reshape(-1), idx * 3
        for k in range(3):
            flat[base + k] = np.nan
        residuals.reshape(-1)[idx] = np.nan
        cameras.reshape(-1)[idx] = 0


_POOL: ThreadPoolExecutor | None = None


def _thread_count() -> int:
    return min(os.cpu_count() or 1, MAX_THREADS)


def _pool() -> ThreadPoolExecutor:
    """A shared pool for the chunked conversion (numpy releases the GIL in its loops)."""
    global _POOL
    if _POOL is None:
        _POOL = ThreadPoolExecutor(max_workers=_thread_count(), thread_name_prefix="grabdata-c3d")
    return _POOL


def _convert_analog(reader, raw: np.ndarray, C: int, S: int, is_float: bool) -> np.ndarray:
    """(T, S*C) words → (T*S, C) float32: (raw − ANALOG:OFFSET) × ANALOG:SCALE × ANALOG:GEN_SCALE."""
    unsigned = any(s.upper() == "UNSIGNED" for s in _strings(reader, "ANALOG:FORMAT"))
    values = raw.reshape(-1, C)
    if not is_float and unsigned:
        values = values.view(values.dtype.str.replace("i", "u"))  # same byte order, uint16
    offsets = _numbers(reader, "ANALOG:OFFSET", C, 0.0, signed=not unsigned)
    scales = _numbers(reader, "ANALOG:SCALE", C, 1.0)
    gen = _float_param(reader, "ANALOG:GEN_SCALE")
    gen = 1.0 if gen is None or not math.isfinite(gen) else gen
    return ((values.astype(np.float64) - offsets) * (scales * gen)).astype(np.float32)


def _manufacturer(reader) -> dict[str, str]:
    """MANUFACTURER group → {parameter name: value as text}; empty when absent."""
    group = reader.get("MANUFACTURER")
    if group is None:
        return {}
    out = {}
    for name, p in group.param_items():
        if p.bytes_per_element == -1:
            out[name] = " ".join(_strings(reader, f"MANUFACTURER:{name}"))
        else:
            values = _numbers(reader, f"MANUFACTURER:{name}", max(p.num_elements, 1), 0.0)
            out[name] = " ".join(f"{v:g}" for v in values)
    return out
