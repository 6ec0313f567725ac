"""Summaries of a dataset root: what ``grabdata info`` prints."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

from grabdata.io import parquet
from grabdata.store import Store

__all__ = ["summarise"]


def summarise(root: str | Path) -> dict:
    """Counts of sequences, frames, markers, subjects, objects and intents, plus artifacts per table."""
    store = Store(root)
    artifacts = store.artifacts()
    seq_dir = store.root / "sequences"
    rows = parquet.read_table(seq_dir, "sequences").to_pylist() if seq_dir.is_dir() else []
    tables = Counter(f"{a.table} ({Path(a.path).suffix.lstrip('.')})" for a in artifacts.values())
    return {
        "root": str(store.root),
        "sequences": len(rows),
        "frames": sum(r["n_frames"] for r in rows),
        "duration_s": round(sum(r["duration"] for r in rows), 3),
        "markers": sum(r["n_markers"] for r in rows),
        "subjects": dict(sorted(Counter(r["subject"] for r in rows).items())),
        "objects": dict(sorted(Counter(r["object"] for r in rows).items())),
        "intents": dict(sorted(Counter(r["intent"] for r in rows).items())),
        "writers": dict(sorted(Counter(f"{r['manufacturer_company']} {r['manufacturer_software']}".strip() or "unknown" for r in rows).items())),
        "artifacts": dict(sorted(tables.items())),
        "bytes": sum(a.size for a in artifacts.values()),
    }
