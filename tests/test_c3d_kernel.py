"""The C kernel of the C3D reader (grabdata/io/_c3d_kernel.c) against the numpy path, its reference.

Same bits for every processor (Intel, DEC, MIPS) × storage (float, int) and
every instruction-set version the machine runs, over random words with the
edge cases (missing, NaN with any payload, ±inf, negative, huge and
out-of-int32-range 4th words, denormals, raw garbage bits), analog words after
the points, odd and zero point counts, one frame, many threads; and clear
errors for bad arguments.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from grabdata.io import c3d
from grabdata.io.c3d import read_c3d
from grabdata.io.c3d_writer import PROCESSORS, STORAGES, write_c3d

K = c3d._c3d_kernel
needs_kernel = pytest.mark.skipif(K is None, reason="the C kernel was not built (no compiler)")
ISAS = list(K.isas()) if K is not None else []
FORMATS = [(p, s) for p in PROCESSORS for s in STORAGES]
# 4th-word and coordinate values where the conversion's rules bite (float storage).
SPECIAL = np.array([np.nan, -np.nan, np.inf, -np.inf, 3e9, -3e9, 2.0 ** 31, -(2.0 ** 31), 2.0 ** 31 - 128,
                    -(2.0 ** 31) + 128, -1.0, -0.999, -0.5, -0.0, 0.0, 0.999, 255.9, 256.0, 65535.0, 65536.5,
                    1e-45, -1e-45, 1e-39, 3e38, -3e38, 16777217.0], dtype=np.float32)
EXAMPLES = settings(max_examples=60, deadline=None)


def test_kernel_built():
    if not os.environ.get("GRABDATA_REQUIRE_NATIVE"):
        pytest.skip("GRABDATA_REQUIRE_NATIVE is not set")
    assert K is not None, "grabdata.io._c3d_kernel did not build"


@pytest.fixture(params=ISAS or ["none"])
def isa(request):
    """Each instruction-set version the machine runs, restored to the best afterwards."""
    if K is None:
        pytest.skip("the C kernel was not built (no compiler)")
    K.isa(request.param)
    yield request.param
    K.isa("best")


def random_block(rng, T: int, M: int, A: int, processor: str, storage: str) -> np.ndarray:
    """(T·(4M + A)·word,) uint8: a data block in the file's byte order, edge cases mixed in."""
    n = T * (4 * M + A)
    if storage == "int":
        words = rng.integers(-(2 ** 15), 2 ** 15, n, dtype=np.int16)
        words[rng.random(n) < 0.3] = rng.integers(0, 2 ** 15, 1, dtype=np.int16)[0]  # plenty of valid points
        return words.astype(">i2" if processor == "mips" else "<i2").view(np.uint8)
    values = rng.normal(0.0, 1000.0, n).astype(np.float32)
    fourth = np.zeros(n, dtype=bool)
    fourth[3:4 * M * T:4] = True  # 4th words (before analog ones only if A == 0; near enough)
    values[fourth] = np.abs(values[fourth])  # mostly present points
    pick = rng.random(n) < 0.15
    values[pick] = rng.choice(SPECIAL, int(pick.sum()))
    bits = values.view(np.uint32)
    garbage = rng.random(n) < 0.05
    bits[garbage] = rng.integers(0, 2 ** 32, int(garbage.sum()), dtype=np.uint64).astype(np.uint32)
    nan = rng.random(n) < 0.03  # NaNs with random payloads and signs
    bits[nan] = (0x7F800001 + rng.integers(0, 0x7FFFFF, int(nan.sum()))).astype(np.uint32) | \
        (rng.integers(0, 2, int(nan.sum())).astype(np.uint32) << 31)
    if processor == "dec":  # any bits: the decoding is what is compared
        return rng.integers(0, 256, 4 * n, dtype=np.uint8) if rng.random() < 0.3 else bits.view(np.uint8).copy()
    return values.astype(">f4" if processor == "mips" else "<f4").view(np.uint8)


def both_paths(block, T, M, A, processor, storage, scale=0.1, factor=1e-3):
    """(numpy result, kernel result) of `_convert_block`, each on its own copy of `block`, as bytes."""
    is_float = storage == "float"
    F = 4 * M + A
    out = []
    for kernel in (False, K):
        data = np.array(block, dtype=np.uint8, copy=True)
        with np.errstate(all="ignore"):  # as read_c3d runs it: garbage words overflow to inf / NaN
            points, residuals, cameras, analog = c3d._convert_block(data, T, F, M, processor, is_float, scale,
                                                                    factor, True, kernel=kernel)
        assert points.shape == (T, M, 3) and points.dtype == np.float32
        assert residuals.shape == (T, M) and residuals.dtype == np.float32
        assert cameras.shape == (T, M) and cameras.dtype == np.uint8
        four = None
        if is_float:  # float storage: the 4 converted words of each point (the 4th scaled too)
            words = np.lib.stride_tricks.as_strided(points, (T, M, 4), points.strides[:2] + (4,))
            four = np.ascontiguousarray(words).tobytes()
        out.append(dict(points=np.ascontiguousarray(points).tobytes(), residuals=residuals.tobytes(),
                        cameras=cameras.tobytes(), four=four,
                        analog=np.ascontiguousarray(analog.astype(analog.dtype.newbyteorder("="))).tobytes(),
                        strides=(points.strides, residuals.strides)))
    return out


def assert_same(ref, got):
    for key in ref:
        assert ref[key] == got[key], f"{key} differ"


@needs_kernel
@EXAMPLES
@given(fmt=st.sampled_from(FORMATS), T=st.integers(1, 40), M=st.integers(0, 37), A=st.integers(0, 7),
       seed=st.integers(0, 2 ** 32 - 1), scale=st.sampled_from([0.1, 1.0, 0.0123, 3.7e-5, 7.0]),
       factor=st.sampled_from([1e-3, 1e-2, 1.0]))
def test_kernel_matches_numpy_on_random_words(fmt, T, M, A, seed, scale, factor):
    processor, storage = fmt
    if M == 0 and A == 0:
        A = 1  # a frame holds at least one word
    block = random_block(np.random.default_rng(seed), T, M, A, processor, storage)
    for name in ISAS:
        K.isa(name)
        try:
            ref, got = both_paths(block, T, M, A, processor, storage, scale, factor)
        finally:
            K.isa("best")
        assert_same(ref, got)


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("T, M, A", [(1, 1, 0), (1, 7, 3), (3, 513, 0), (2, 1031, 5), (5, 3, 1)])
def test_kernel_matches_numpy_on_shapes(isa, fmt, T, M, A):
    """Odd point counts, one frame, point runs longer than the kernel's (512), analog words."""
    processor, storage = fmt
    block = random_block(np.random.default_rng(T * 1000 + M), T, M, A, processor, storage)
    ref, got = both_paths(block, T, M, A, processor, storage)
    assert_same(ref, got)


def test_every_special_fourth_word(isa):
    """Each special value as the 4th word of an otherwise valid float point, each processor."""
    n = SPECIAL.size
    pts = np.full((n, 4), 12.5, dtype=np.float32)
    pts[:, 3] = SPECIAL
    for processor in ("intel", "mips"):
        block = pts.astype(">f4" if processor == "mips" else "<f4").view(np.uint8).reshape(-1)
        ref, got = both_paths(block, 1, n, 0, processor, "float")
        assert_same(ref, got)
        present = ~np.isnan(np.frombuffer(got["residuals"], dtype=np.float32))
        # numpy's truncation: -1 < v < 2**31 is present on x86-64 (huge values are 0x80000000 there)
        expect = np.isfinite(SPECIAL) & (SPECIAL > -1) & ((SPECIAL < 2.0 ** 31) | (c3d._INT32_OF_HUGE >= 0))
        np.testing.assert_array_equal(present, expect)


def test_missing_points_are_numpys_nan():
    """The NaN written for a missing point is np.nan as float32 (0x7fc00000), in every output."""
    if K is None:
        pytest.skip("the C kernel was not built (no compiler)")
    for storage in STORAGES:
        word = np.array([1, 2, 3, -5], dtype="<i2") if storage == "int" else \
            np.array([1, np.nan, 3, 4], dtype="<f4")
        data = word.view(np.uint8).copy()
        points, residuals, cameras, _ = c3d._convert_block(data, 1, 4, 1, "intel", storage == "float", 1.0, 1.0,
                                                           False, kernel=K)
        assert np.ascontiguousarray(points).view(np.uint32).tolist() == [[[0x7FC00000] * 3]]
        assert residuals.view(np.uint32).tolist() == [[0x7FC00000]] and cameras.tolist() == [[0]]


def test_huge_value_matches_numpys_cast():
    with np.errstate(all="ignore"):
        cast = np.full(64, 3e9, dtype=np.float32).astype("<i4")
    assert int(cast[0]) == c3d._INT32_OF_HUGE


@needs_kernel
@pytest.mark.parametrize("storage", STORAGES)
@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # numpy on pool threads: errstate does not reach them
def test_threaded_spans_match_numpy(monkeypatch, storage):
    """Big files: frames shared between threads in spans; the result does not depend on it."""
    monkeypatch.setattr(c3d, "KERNEL_CHUNK_POINTS", 50)
    monkeypatch.setattr(c3d, "CHUNK_POINTS", 70)
    T, M, A = 97, 11, 2
    block = random_block(np.random.default_rng(7), T, M, A, "intel", storage)
    assert len(c3d.frame_spans(T, M, c3d.KERNEL_CHUNK_POINTS)) >= c3d.MIN_CHUNKS_FOR_THREADS
    ref, got = both_paths(block, T, M, A, "intel", storage)
    assert_same(ref, got)


def _recording_equal(a, b):
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert x.shape == y.shape and x.dtype == y.dtype and x.strides == y.strides, f.name
            assert np.ascontiguousarray(x).tobytes() == np.ascontiguousarray(y).tobytes(), f.name
        else:
            assert x == y, f.name


@needs_kernel
@pytest.mark.parametrize("fmt", FORMATS)
def test_read_c3d_same_with_and_without_kernel(tmp_path, monkeypatch, fmt):
    processor, storage = fmt
    rng = np.random.default_rng(3)
    T, M = 33, 5
    pts = rng.uniform(-2000, 2000, (T, M, 3))
    pts[rng.random((T, M)) < 0.2] = np.nan
    analog = rng.normal(0, 5, (T * 2, 3))
    path = write_c3d(tmp_path / f"{processor}_{storage}.c3d", pts, [f"P{i}" for i in range(M)], 100.0,
                     processor=processor, storage=storage, analog=analog, analog_rate=200.0,
                     residuals=rng.uniform(0, 2, (T, M)), camera_masks=rng.integers(0, 128, (T, M)))
    with_kernel = read_c3d(path)
    monkeypatch.setattr(c3d, "_c3d_kernel", None)
    _recording_equal(read_c3d(path), with_kernel)


# ----------------------------------------------------------------- bad arguments


def _args(T=2, M=3, F=None, storage="float"):
    """Valid convert_points arguments for a (T, M) block; tests spoil one at a time."""
    F = 4 * M if F is None else F
    is_float = storage == "float"
    data = np.zeros(T * F * (4 if is_float else 2), dtype=np.uint8)
    points = None if is_float else np.empty((T, M, 3), dtype=np.float32)
    return [data, points, np.empty((T, M), np.float32), np.empty((T, M), np.uint8), M, F, 0, T, 84, is_float,
            1.0, 1.0, c3d._INT32_OF_HUGE]


@needs_kernel
def test_valid_arguments_run():
    for storage in STORAGES:
        assert K.convert_points(*_args(storage=storage)) is None


@needs_kernel
@pytest.mark.parametrize("spoil, error, match", [
    (lambda a: a.__setitem__(0, a[0][:-1]), ValueError, "whole number"),
    (lambda a: a.__setitem__(0, np.zeros(24, np.float32)), TypeError, "data must hold 1-byte"),
    (lambda a: a.__setitem__(0, bytes(24)), ValueError, "writable"),
    (lambda a: a.__setitem__(0, np.zeros(48, np.uint8)[::2]), ValueError, "C-contiguous"),
    (lambda a: a.__setitem__(0, np.zeros(97, np.uint8)[1:]), ValueError, "aligned"),
    (lambda a: a.__setitem__(1, np.empty((2, 3, 3), np.float32)), ValueError, "points must be None"),
    (lambda a: a.__setitem__(2, np.empty((2, 4), np.float32)), ValueError, "residuals holds 32 bytes, 24"),
    (lambda a: a.__setitem__(2, np.empty((2, 3), np.float64)), TypeError, "residuals must hold f"),
    (lambda a: a.__setitem__(2, np.empty((2, 6), np.float32)[:, ::2]), ValueError, "C-contiguous"),
    (lambda a: a.__setitem__(2, np.empty((2, 3), ">f4")), TypeError, "residuals must hold f"),
    (lambda a: a.__setitem__(3, np.empty((2, 3), np.int16)), TypeError, "cameras"),
    (lambda a: a.__setitem__(3, np.empty(5, np.uint8)), ValueError, "cameras holds 5 bytes"),
    (lambda a: a.__setitem__(3, np.empty(6, np.uint8).view()), None, None),
    (lambda a: a.__setitem__(4, -1), ValueError, "0 <= 4\\*M <= F"),
    (lambda a: a.__setitem__(5, 11), ValueError, "0 <= 4\\*M <= F"),
    (lambda a: a.__setitem__(5, 0), ValueError, "F >= 1"),
    (lambda a: a.__setitem__(4, 2 ** 62), ValueError, "4\\*M"),
    (lambda a: a.__setitem__(5, 2 ** 62), OverflowError, "overflow"),
    (lambda a: a.__setitem__(6, 3), ValueError, "start <= stop"),
    (lambda a: a.__setitem__(7, 3), ValueError, "stop <= T"),
    (lambda a: a.__setitem__(6, -1), ValueError, "0 <= start"),
    (lambda a: a.__setitem__(8, 87), ValueError, "processor"),
    (lambda a: a.__setitem__(12, 2 ** 31), ValueError, "huge"),
    (lambda a: a.__setitem__(10, "x"), TypeError, None),
    (lambda a: a.__setitem__(4, 1.5), TypeError, None),
    (lambda a: a.pop(), TypeError, "13 arguments"),
])
def test_bad_arguments_raise_clearly(spoil, error, match):
    args = _args()
    spoil(args)
    if error is None:
        K.convert_points(*args)
        return
    with pytest.raises(error, match=match):
        K.convert_points(*args)


@needs_kernel
def test_bad_int_storage_arguments():
    args = _args(storage="int")
    args[1] = None
    with pytest.raises(ValueError, match="points must be a C-contiguous, writable"):
        K.convert_points(*args)
    args = _args(storage="int")
    args[1] = np.empty((2, 3, 4), np.float32)
    with pytest.raises(ValueError, match="points holds 96 bytes, 72"):
        K.convert_points(*args)
    args = _args(storage="int")
    args[1] = np.empty((2, 3, 3), np.float32)
    args[1].flags.writeable = False
    with pytest.raises(ValueError, match="points must be a C-contiguous, writable"):
        K.convert_points(*args)
    args = _args(storage="int")  # int storage only reads the data: read-only is fine
    args[0] = bytes(args[0])
    K.convert_points(*args)


@needs_kernel
def test_read_only_outputs_are_refused():
    args = _args()
    args[2].flags.writeable = False
    with pytest.raises(ValueError, match="residuals must be a C-contiguous, writable"):
        K.convert_points(*args)


@needs_kernel
def test_isa_switch():
    assert K.isa() in K.isas() and K.isas()[-1] == "baseline"
    try:
        assert K.isa("baseline") == "baseline"
        with pytest.raises(ValueError, match="not one this processor runs"):
            K.isa("sse9")
        with pytest.raises(TypeError):
            K.isa(3)
    finally:
        assert K.isa("best") == K.isas()[0]
