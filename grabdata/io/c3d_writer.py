"""Writing C3D motion-capture files in any processor format (Intel, DEC, MIPS), float or integer.

The writer is product code: the synthetic capture module writes Vicon-like
Intel-float files with it, and the tests use it to emulate other writers
(Vicon 370 DEC integer files, MIPS big-endian files, Nexus NaN coordinates …).

A C3D file is a sequence of 512-byte blocks::

    block 1          header (counts, scale, rate, first/last frame)
    block 2 …        parameter section (groups POINT, ANALOG, TRIAL, MANUFACTURER …)
    block D …        data: per frame, M points × (X, Y, Z, residual/camera word),
                     then S analog samples × C channels

Every word is written in the processor's byte order (DEC floats in VAX
F-float), all at once with numpy. The bytes depend only on the inputs, and the
file appears atomically (temporary file in the same folder, fsync, rename).

Example::

    write_c3d("trial.c3d", points_mm, ["s1:RTHM", "s1:LTHM"], rate=120.0,
              manufacturer={"COMPANY": "Vicon", "SOFTWARE": "Nexus"})
"""

from __future__ import annotations

import struct
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from grabdata.io.atomic import atomic_path

__all__ = ["PROCESSORS", "STORAGES", "write_c3d"]

# Size of a C3D block; header, parameter section and data all start on one.
BLOCK_BYTES = 512
# Second byte of the header and of the parameter section: the C3D "magic" key.
C3D_KEY = 0x50
# First byte of the parameter section (reserved, conventionally 1).
PARAM_SECTION_FIRST_BYTE = 1
# The parameter section's 4-byte preamble (first byte, key, block count, processor).
PARAM_SECTION_PREAMBLE = 4
# Block where the parameter section starts (right after the header).
PARAMETER_BLOCK = 2
# Size of a parameter record's "offset to next record" field.
OFFSET_FIELD_BYTES = 2
# Processor codes stored in byte 4 of the parameter section (83 + type).
PROCESSORS = {"intel": 84, "dec": 85, "mips": 86}
# Storage kinds: float words (negative POINT:SCALE) or int16 words.
STORAGES = ("float", "int")
# Largest value of a 16-bit field (header frame numbers, POINT:FRAMES as int).
UINT16_MAX = 0xFFFF
# Most strings or elements a parameter dimension can hold (dimensions are uint8).
MAX_PARAM_DIM = 255
# Largest camera mask a valid point can carry: bit 7 of the 4th word's high byte
# is its sign, which marks the point invalid.
MAX_CAMERA_MASK = 0x7F
# Largest residual byte (low byte of the 4th word).
MAX_RESIDUAL_BYTE = 0xFF
# The camera mask sits in the high byte of the 4th word.
CAMERA_BYTE_SHIFT = 8
# Relative tolerance when checking that analog_rate is a multiple of rate.
RATE_RATIO_TOL = 1e-6
# The 4th word of an invalid (missing) point.
INVALID_WORD = -1
# Integer storage: largest |int16| used when a scale is chosen from the data,
# leaving headroom below 32767.
INT_SCALE_TARGET = 32000
# Float storage: default |POINT:SCALE|, which only scales the residual byte
# (0.1 units per step, as Vicon Nexus writes).
DEFAULT_FLOAT_SCALE = 0.1
# Parameter element sizes (bytes per element; -1 marks characters).
ELEM_CHAR, ELEM_INT16, ELEM_FLOAT = -1, 2, 4
# VAX F-float exponent bias exceeds IEEE's by 2: DEC value = IEEE bits × 4.
DEC_FACTOR = 4.0


def _float_bytes(values, processor: str) -> bytes:
    """Encode float32 values in the processor's float format.

    values : (N,) float, any unit. DEC cannot hold NaN or infinity.
    """
    v = np.asarray(values, dtype=np.float32).ravel() + np.float32(0.0)  # -0 → +0
    if processor == "mips":
        return v.astype(">f4").tobytes()
    if processor == "intel":
        return v.astype("<f4").tobytes()
    return _ieee_to_dec_words(v).astype("<u4").tobytes()


def _ieee_to_dec_words(v: np.ndarray) -> np.ndarray:
    """(N,) float32 IEEE → (N,) uint32 VAX F-float bit patterns (×4, 16-bit words swapped)."""
    bits = (v * np.float32(DEC_FACTOR)).view(np.uint32)
    return (bits >> np.uint32(16)) | (bits << np.uint32(16))


def _int16_bytes(values, processor: str) -> bytes:
    """Encode integers as 16-bit words in the processor's byte order (values may be 0…65535)."""
    v = np.asarray(values, dtype=np.int64).ravel() & UINT16_MAX
    order = ">" if processor == "mips" else "<"
    return v.astype(order + "u2").tobytes()


def _char_param(value) -> tuple[int, list[int], bytes]:
    """A string or a list of strings → (element size, dims, data) padded with spaces."""
    if isinstance(value, str):
        data = value.encode("utf-8")
        return ELEM_CHAR, [len(data)], data
    rows = [str(s).encode("utf-8") for s in value]
    width = max([len(r) for r in rows] + [1])
    if width > MAX_PARAM_DIM or len(rows) > MAX_PARAM_DIM:
        raise ValueError(f"string parameter too large: {len(rows)} strings of up to {width} "
                         f"characters; at most {MAX_PARAM_DIM} of each fit")
    return ELEM_CHAR, [width, len(rows)], b"".join(r.ljust(width) for r in rows)


def _encode_param(value, kind: str | None, processor: str) -> tuple[int, list[int], bytes]:
    """(value, kind) → (element size, dims, data). kind: "char" | "int16" | "float" | None (inferred)."""
    if kind is None:
        if isinstance(value, str) or (isinstance(value, (list, tuple)) and value
                                      and all(isinstance(s, str) for s in value)):
            kind = "char"
        elif np.asarray(value).dtype.kind in "iub":
            kind = "int16"
        else:
            kind = "float"
    if kind == "char":
        return _char_param(value)
    arr = np.asarray(value)
    if arr.ndim > 1:
        raise ValueError(f"parameter arrays must be scalars or 1-D, got shape {arr.shape}")
    dims = [] if arr.ndim == 0 else [arr.size]
    if arr.size > MAX_PARAM_DIM:
        raise ValueError(f"parameter array of {arr.size} elements; at most {MAX_PARAM_DIM} fit")
    if kind == "int16":
        return ELEM_INT16, dims, _int16_bytes(arr, processor)
    return ELEM_FLOAT, dims, _float_bytes(arr, processor)


def _chunks(strings: Sequence[str], name: str) -> list[tuple[str, list[str]]]:
    """Split a long string list over NAME, NAME2, NAME3 … (255 strings each)."""
    out = []
    for k, start in enumerate(range(0, max(len(strings), 1), MAX_PARAM_DIM)):
        out.append((name if k == 0 else f"{name}{k + 1}", list(strings[start:start + MAX_PARAM_DIM])))
    return out


def _parameter_section(groups: dict[str, dict[str, tuple]], processor: str) -> bytes:
    """Encode parameter groups into whole 512-byte blocks.

    groups : {group name: {param name: (value, kind)}} in writing order; kind as
    in `_encode_param`, value None omits the parameter.

    Each record is: name length, group id (negative for a group), name, the
    offset from that offset field to the next record, then the body. The last
    record's offset is 0, which ends the section.
    """
    order = ">" if processor == "mips" else "<"
    records: list[tuple[bytes, bytes]] = []  # (name length + id + name, body after the offset)
    for gid, (gname, params) in enumerate(groups.items(), start=1):
        gn = gname.encode("ascii")
        records.append((struct.pack("bb", len(gn), -gid) + gn, b"\x00"))  # empty description
        for pname, (value, kind) in params.items():
            if value is None:
                continue
            elem, dims, data = _encode_param(value, kind, processor)
            pn = pname.encode("ascii")
            body = struct.pack("bB", elem, len(dims)) + bytes(dims) + data + b"\x00"
            records.append((struct.pack("bb", len(pn), gid) + pn, body))
    chunks = []
    for i, (head, body) in enumerate(records):
        offset = 0 if i == len(records) - 1 else OFFSET_FIELD_BYTES + len(body)
        chunks.append(head + struct.pack(order + "h", offset) + body)
    body = b"".join(chunks)
    n_blocks = -(-(PARAM_SECTION_PREAMBLE + len(body)) // BLOCK_BYTES)
    first = bytes([PARAM_SECTION_FIRST_BYTE, C3D_KEY, n_blocks, PROCESSORS[processor]])
    return (first + body).ljust(n_blocks * BLOCK_BYTES, b"\x00")


def _header(processor: str, *, n_points: int, n_analog_words: int, first_frame: int,
            last_frame: int, scale: float, data_block: int, analog_per_frame: int,
            rate: float) -> bytes:
    """The 512-byte header block (frame numbers clipped to 16 bits; no events)."""
    order = ">" if processor == "mips" else "<"

    def ints(*values: int) -> bytes:
        return struct.pack(order + "H" * len(values), *values)

    head = (bytes([PARAMETER_BLOCK, C3D_KEY])
            + ints(n_points, n_analog_words, min(first_frame, UINT16_MAX),
                   min(last_frame, UINT16_MAX), 0)
            + _float_bytes([scale], processor)
            + ints(data_block, analog_per_frame)
            + _float_bytes([rate], processor))
    return head.ljust(BLOCK_BYTES, b"\x00")


def _check_points(points, labels, residuals, camera_masks):
    """Coerce and validate the point inputs; returns (points, residuals, masks, missing)."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 3 or pts.shape[2] != 3:
        raise ValueError(f"points must be (T, M, 3), got shape {pts.shape}")
    T, M, _ = pts.shape
    if T == 0 or M == 0:
        raise ValueError(f"points must hold at least one frame and one marker, got shape {pts.shape}")
    if len(labels) != M:
        raise ValueError(f"labels must have M={M} entries, got {len(labels)}")
    missing = ~np.isfinite(pts).all(axis=2)
    res = np.zeros((T, M)) if residuals is None else np.asarray(residuals, dtype=np.float64)
    if res.shape != (T, M):
        raise ValueError(f"residuals must be (T, M) = {(T, M)}, got shape {res.shape}")
    masks = np.zeros((T, M), np.int64) if camera_masks is None else np.asarray(camera_masks)
    if masks.shape != (T, M):
        raise ValueError(f"camera_masks must be (T, M) = {(T, M)}, got shape {masks.shape}")
    if masks.dtype.kind not in "iub" or masks.min() < 0 or masks.max() > MAX_CAMERA_MASK:
        raise ValueError(f"camera_masks must be integers in 0…{MAX_CAMERA_MASK} "
                         "(bit 7 is the C3D invalid flag)")
    if np.any(res[~missing] < 0) or not np.isfinite(res[~missing]).all():
        raise ValueError("residuals must be finite and ≥ 0 where points are present")
    res = np.where(missing, 0.0, res)  # a missing point's residual is not stored
    return pts, res, masks.astype(np.int64), missing


def write_c3d(path, points, labels: Sequence[str], rate: float, *, units: str = "mm",
              processor: str = "intel", storage: str = "float", scale: float | None = None,
              residuals=None, camera_masks=None, first_frame: int = 1,
              nan_coordinates: bool = False, analog=None,
              analog_labels: Sequence[str] | None = None,
              analog_units: Sequence[str] | None = None, analog_rate: float | None = None,
              manufacturer: Mapping[str, str] | None = None,
              parameters: Mapping[str, object] | None = None) -> Path:
    """Write a C3D file; returns its path.

    Parameters
    ----------
    path : str or Path
        Output file; its folder must exist. Replaced atomically.
    points : (T, M, 3) float, in `units`, NaN where missing
        A missing point is written as residual word -1 with zero coordinates
        (as Vicon does), or with NaN coordinates and a valid residual word
        when `nan_coordinates` (as some Vicon Nexus files do; not for DEC,
        whose float format has no NaN).
    labels : (M,) str
        POINT:LABELS; past 255 points they spill into LABELS2, LABELS3 …
    rate : float
        POINT:RATE, frames per second (Hz).
    units : str
        POINT:UNITS, e.g. "mm", "cm", "m".
    processor : "intel" | "dec" | "mips"
    storage : "float" | "int"
        Float words (POINT:SCALE negative) or int16 words times POINT:SCALE.
    scale : float > 0, optional
        |POINT:SCALE| in `units` per integer step. Integer storage: coordinate
        resolution, default max|coordinate| / 32000. Float storage: only the
        residual's resolution, default 0.1.
    residuals : (T, M) float, in `units`, ≥ 0, optional
        Stored as the low byte round(residual / scale), clipped to 0…255. Default 0.
    camera_masks : (T, M) int in 0…127, optional
        Stored as the high byte of the 4th word. Default 0.
    first_frame : int ≥ 1
        Number of the first frame (header, and TRIAL:ACTUAL_START_FIELD when long).
    analog : (T*S, C) float, physical units, optional
        S = analog_rate / rate samples per frame. Float storage writes the values
        as they are; integer storage writes int16 with a per-channel ANALOG:SCALE.
    analog_labels, analog_units : (C,) str, optional
    analog_rate : float, optional
        ANALOG:RATE in Hz, an integer multiple of `rate`; default `rate`.
    manufacturer : {str: str}, optional
        MANUFACTURER group, e.g. {"COMPANY": "Vicon", "SOFTWARE": "Nexus",
        "VERSION_LABEL": "2.12"}.
    parameters : {"GROUP:NAME": value}, optional
        Extra or replacement parameters (str or list of str → characters,
        integers → int16, floats → float; None removes one), for emulating
        particular writers.

    Notes
    -----
    Beyond 65,535 frames the 16-bit counts (header last frame, POINT:FRAMES)
    saturate and the true range is in TRIAL:ACTUAL_START_FIELD /
    ACTUAL_END_FIELD (two 16-bit words each) and POINT:LONG_FRAMES (float).
    Past 255 points, labels spill into POINT:LABELS2, LABELS3 …
    """
    if processor not in PROCESSORS:
        raise ValueError(f"processor must be one of {sorted(PROCESSORS)}, got {processor!r}")
    if storage not in STORAGES:
        raise ValueError(f"storage must be one of {STORAGES}, got {storage!r}")
    if not (np.isfinite(rate) and rate > 0):
        raise ValueError(f"rate must be a positive number of frames per second, got {rate}")
    if first_frame < 1:
        raise ValueError(f"first_frame must be ≥ 1, got {first_frame}")
    if nan_coordinates and processor == "dec":
        raise ValueError("nan_coordinates needs an IEEE processor (intel or mips): DEC floats have no NaN")
    if nan_coordinates and storage != "float":
        raise ValueError("nan_coordinates needs float storage")
    labels = [str(s) for s in labels]
    pts, res, masks, missing = _check_points(points, labels, residuals, camera_masks)
    T, M, _ = pts.shape
    is_float = storage == "float"

    if scale is None:
        if is_float:
            scale = DEFAULT_FLOAT_SCALE
        else:
            peak = float(np.abs(pts[~missing]).max()) if (~missing).any() else 0.0
            scale = peak / INT_SCALE_TARGET if peak > 0 else 1.0
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be a positive magnitude, got {scale}")
    signed_scale = -float(scale) if is_float else float(scale)

    # Analog inputs.
    analog_rate = float(rate) if analog_rate is None else float(analog_rate)
    S = int(round(analog_rate / rate))
    if S < 1 or abs(S * rate - analog_rate) > RATE_RATIO_TOL * analog_rate:
        raise ValueError(f"analog_rate ({analog_rate} Hz) must be an integer multiple of rate ({rate} Hz)")
    if analog is None:
        ana = np.zeros((T * S, 0))
    else:
        ana = np.asarray(analog, dtype=np.float64)
        if ana.ndim != 2 or ana.shape[0] != T * S:
            raise ValueError(f"analog must be (T*S, C) = ({T * S}, C), got shape {ana.shape}")
        if not np.isfinite(ana).all():
            raise ValueError("analog values must be finite")
    C = ana.shape[1]
    analog_labels = [f"A{c + 1}" for c in range(C)] if analog_labels is None else list(analog_labels)
    analog_units = ["V"] * C if analog_units is None else list(analog_units)
    if len(analog_labels) != C or len(analog_units) != C:
        raise ValueError(f"analog_labels and analog_units must have C={C} entries")

    # The 4th word: camera mask in the high byte, residual byte in the low one.
    res_byte = np.clip(np.rint(res / scale), 0, MAX_RESIDUAL_BYTE).astype(np.int64)
    fourth = np.where(missing, INVALID_WORD, (masks << CAMERA_BYTE_SHIFT) | res_byte)
    if nan_coordinates:
        fourth = np.where(missing, res_byte, fourth)
        xyz = np.where(missing[..., None], np.nan, pts)
    else:
        xyz = np.where(missing[..., None], 0.0, pts)

    if is_float:
        word_dtype = np.float32
        coords = xyz
        ana_scales = np.ones(C)
        ana_raw = ana
    else:
        word_dtype = np.int64
        coords = np.rint(xyz / scale)
        if np.abs(coords).max(initial=0) > np.iinfo(np.int16).max:
            raise ValueError(f"scale {scale} too small: coordinates overflow int16")
        peak = np.abs(ana).max(axis=0, initial=0.0)
        ana_scales = np.where(peak > 0, peak / INT_SCALE_TARGET, 1.0)
        ana_raw = np.rint(ana / ana_scales)

    frame_words = 4 * M + C * S
    words = np.empty((T, frame_words), dtype=word_dtype)
    words[:, :4 * M] = np.concatenate([coords, fourth[..., None]], axis=2).reshape(T, 4 * M)
    words[:, 4 * M:] = ana_raw.reshape(T, S * C)
    data = (_float_bytes(words, processor) if is_float else _int16_bytes(words, processor))

    # Parameters.
    last_frame = first_frame + T - 1
    long = last_frame > UINT16_MAX
    point: dict[str, tuple] = {
        "USED": (M, "int16"),
        "SCALE": (signed_scale, "float"),
        "RATE": (float(rate), "float"),
        "DATA_START": (0, "int16"),  # patched below once the section size is known
        # ezc3d insists on an integer; long files saturate it and carry TRIAL:ACTUAL_*_FIELD.
        "FRAMES": (min(T, UINT16_MAX), "int16"),
        "UNITS": (units, "char"),
    }
    for name, chunk in _chunks(labels, "LABELS"):
        point[name] = (chunk, "char")
    for name, chunk in _chunks(labels, "DESCRIPTIONS"):
        point[name] = ([""] * len(chunk), "char")
    if long:
        point["LONG_FRAMES"] = (float(T), "float")
    analog_group = {
        "USED": (C, "int16"),
        "LABELS": (analog_labels, "char"),
        "DESCRIPTIONS": ([""] * C, "char"),
        "UNITS": (analog_units, "char"),
        "SCALE": (ana_scales.tolist(), "float"),
        "OFFSET": ([0] * C, "int16"),
        "GEN_SCALE": (1.0, "float"),
        "RATE": (analog_rate, "float"),
        "FORMAT": ("SIGNED", "char"),
    }
    groups: dict[str, dict[str, tuple]] = {"POINT": point, "ANALOG": analog_group}
    # Always present (ezc3d requires the group); the frame fields only when long.
    groups["TRIAL"] = {}
    if long:
        groups["TRIAL"] = {
            "ACTUAL_START_FIELD": ([first_frame & UINT16_MAX, first_frame >> 16], "int16"),
            "ACTUAL_END_FIELD": ([last_frame & UINT16_MAX, last_frame >> 16], "int16"),
        }
    if manufacturer:
        groups["MANUFACTURER"] = {k.upper(): (str(v), "char") for k, v in manufacturer.items()}
    for key, value in (parameters or {}).items():
        gname, _, pname = key.upper().partition(":")
        if not pname:
            raise ValueError(f"parameters keys must be 'GROUP:NAME', got {key!r}")
        groups.setdefault(gname, {})[pname] = (value, None)

    section = _parameter_section(groups, processor)  # its size does not depend on DATA_START
    data_block = PARAMETER_BLOCK + len(section) // BLOCK_BYTES
    if point["DATA_START"] == (0, "int16"):  # not replaced through `parameters`
        point["DATA_START"] = (data_block, "int16")
        section = _parameter_section(groups, processor)
    header = _header(processor, n_points=M, n_analog_words=C * S, first_frame=first_frame,
                     last_frame=last_frame, scale=signed_scale, data_block=data_block,
                     analog_per_frame=S, rate=float(rate))
    pad = -len(data) % BLOCK_BYTES
    _atomic_write(Path(path), [header, section, data, b"\x00" * pad])
    return Path(path)


def _atomic_write(path: Path, parts: Sequence[bytes]) -> None:
    """Write the parts to ``path`` atomically (see :func:`grabdata.io.atomic.atomic_path`)."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        for part in parts:
            f.write(part)