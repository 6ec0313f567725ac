"""Rerun recordings of a root's sequences: what ``grabdata view`` writes.

The recording holds the markers on a ``frame`` timeline (occluded markers
absent), coloured by the Vicon model they belong to. Later stages add fitted
meshes, contact and rollouts through :class:`grabdata.io.rrd.SequenceRecording`.
"""

from __future__ import annotations

from pathlib import Path

from grabdata.io.rrd import SequenceRecording
from grabdata.query import load_markers

__all__ = ["RECORDINGS", "write_recording"]

RECORDINGS = "recordings"  # folder of the root that holds the .rrd views (not in the manifest)


def write_recording(root: str | Path, sequence: str, *, out: str | Path | None = None) -> Path:
    """Write ``ROOT/recordings/SEQUENCE.rrd`` (or ``out``) and return its path."""
    m = load_markers(root, sequence)
    path = Path(out) if out else Path(root) / RECORDINGS / f"{sequence}.rrd"
    path.parent.mkdir(parents=True, exist_ok=True)
    with SequenceRecording(path, sequence_id=sequence) as rec:
        rec.markers(m.times, m.points, m.labels)
    return path
