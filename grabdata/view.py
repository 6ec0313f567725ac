"""Rerun recordings of a root's sequences: what ``grabdata view`` writes.

The recording holds the markers on a ``frame`` timeline (occluded markers
absent), coloured by the Vicon model they belong to; the objects' meshes moved
by their ``object_pose`` and the hands posed from ``body_pose`` where the root
has them (after fitting); and, with ``truth=``, the ground truth of a synthetic
capture beside them under ``truth/``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from grabdata.io.rrd import SequenceRecording
from grabdata.poses import object_tracks, posed_hands
from grabdata.query import load_markers

__all__ = ["RECORDINGS", "write_recording"]

RECORDINGS = "recordings"  # folder of the root that holds the .rrd views (not in the manifest)
HAND_COLOUR = (224, 172, 138)  # skin, RGB
TRUTH_HAND_COLOUR = (120, 200, 120)  # ground truth drawn green, beside the fit
OBJECT_COLOUR = (90, 130, 200)


def _add_geometry(rec: SequenceRecording, root: Path, sequence: str, times: np.ndarray, prefix: str, hand_colour) -> None:
    from grabdata.objects import get_object, list_objects

    known = set(list_objects())
    for track in object_tracks(root, sequence):
        if track.name not in known:
            continue
        obj = get_object(track.name)
        name = f"{prefix}{track.name}"
        rec.static_mesh(name, obj.vertices.astype(np.float32), obj.faces.astype(np.int32), np.tile(np.array(OBJECT_COLOUR, np.uint8), (len(obj.vertices), 1)))
        q = track.quaternion_wxyz
        rec.transforms(name, times[track.frames], track.translation, np.concatenate([q[:, 1:], q[:, :1]], axis=1), frames=track.frames)
    for hand in posed_hands(root, sequence):
        colours = np.tile(np.array(hand_colour, np.uint8), (hand.vertices.shape[1], 1))
        rec.mesh_sequence(f"{prefix}{hand.model}", times[hand.frames], hand.vertices, hand.faces, colours, frames=hand.frames)


def write_recording(root: str | Path, sequence: str, *, out: str | Path | None = None, truth: str | Path | None = None) -> Path:
    """Write ``ROOT/recordings/SEQUENCE.rrd`` (or ``out``) and return its path.

    ``truth``: a ground-truth root (``grabdata capture`` writes ``OUT/truth``) whose
    meshes are shown beside the markers.
    """
    root = Path(root)
    m = load_markers(root, sequence)
    path = Path(out) if out else root / RECORDINGS / f"{sequence}.rrd"
    path.parent.mkdir(parents=True, exist_ok=True)
    with SequenceRecording(path, sequence_id=sequence) as rec:
        rec.markers(m.times, m.points, m.labels)
        _add_geometry(rec, root, sequence, m.times, "", HAND_COLOUR)
        if truth is not None:
            _add_geometry(rec, Path(truth), sequence, m.times, "truth/", TRUTH_HAND_COLOUR)
    return path
