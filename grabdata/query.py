"""Reading a sequence's arrays back out of a dataset root (for later stages, views and users).

Example::

    from grabdata.query import load_markers
    m = load_markers("data", "s1_mug_pass_1")
    m.points.shape        # (T, M, 3) float32 metres, NaN where missing
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from grabdata.errors import InputError
from grabdata.io import parquet
from grabdata.store import Store

__all__ = ["SequenceMarkers", "load_markers", "sequence_ids", "find_table"]


@dataclass(frozen=True)
class SequenceMarkers:
    """One sequence's markers as dense arrays.

    labels: (M,) "model:marker" (or "marker" without a model prefix)
    times: (T,) float64 seconds; points: (T, M, 3) float32 metres, NaN where missing;
    residuals: (T, M) float32 metres, NaN where missing.
    """

    sequence: str
    labels: tuple[str, ...]
    times: np.ndarray
    points: np.ndarray
    residuals: np.ndarray

    @property
    def visible(self) -> np.ndarray:
        """(T, M) bool: the marker was seen."""
        return ~np.isnan(self.points[..., 0])


def sequence_ids(root: str | Path) -> list[str]:
    """Every sequence id in the root, sorted."""
    return sorted({a.unit for a in Store(root).find(stage="ingest", table="sequences")})


def find_table(root: str | Path, sequence: str, table: str) -> Path:
    """The Parquet file of ``table`` for ``sequence``; a clear error when there is none."""
    store = Store(root)
    hits = [a for a in store.find(unit=sequence, table=table) if a.path.endswith(".parquet")]
    if not hits:
        known = sequence_ids(root)
        hint = f"; sequences in {root}: {', '.join(known[:8])}{' …' if len(known) > 8 else ''}" if known else f"; {root} holds no sequences yet (grabdata ingest …)"
        raise InputError(f"no {table} table for sequence {sequence!r}{hint}")
    return store.root / hits[0].path


def load_markers(root: str | Path, sequence: str) -> SequenceMarkers:
    """The markers of one sequence as (T, M, 3) arrays, labels in the file's order."""
    t = parquet.read_table(find_table(root, sequence, "markers"), "markers")
    frame = t.column("frame").to_numpy()
    n = len(frame)
    T = int(frame.max()) + 1 if n else 0
    M = n // T if T else 0
    if T * M != n:
        raise InputError(f"markers of {sequence!r} are not one row per frame and marker ({n} rows, {T} frames)")
    models = t.column("model").to_pylist()[:M]
    names = t.column("marker").to_pylist()[:M]
    labels = tuple(f"{a}:{b}" if a else b for a, b in zip(models, names))
    xyz = np.stack([t.column(c).to_numpy() for c in ("x", "y", "z")], axis=-1).reshape(T, M, 3)
    times = t.column("time").to_numpy().reshape(T, M)[:, 0] if M else np.zeros(T)
    residuals = t.column("residual").to_numpy().reshape(T, M)
    return SequenceMarkers(sequence, labels, times, xyz.astype(np.float32), residuals.astype(np.float32))
