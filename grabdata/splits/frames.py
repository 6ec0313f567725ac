"""Building GrabNet frames from one sequence's arrays: S.9.1 filters -> kept frames -> ``grabnet_frame`` columns.

Pure functions over numpy arrays (no files): :mod:`grabdata.splits.stage`
reads the tables, calls :func:`select_frames` and :func:`frame_columns`, and
writes the results.

Conventions (also in ``schemas/grabnet_frame/v1.json``):

* the object is centred on its volume centroid ``c_w = R c + t`` (world, m)
  but keeps its world orientation ``R``;
* ``transl = body_pose transl - c_w``: ``HandModel("right")(global_orient,
  hand_pose, transl, betas)`` then gives the hand around the centred object
  as it is (the root joint rotates the hand about itself and ``transl`` is
  added afterwards, so shifting ``transl`` shifts the whole hand);
* mirrored rows (a left-hand grasp, :mod:`grabdata.splits.mirror`): hand
  parameters mirrored, ``transl = M (transl_left - c_w)``, object rotation
  ``M R M`` of the mirrored mesh, centroid ``M c_w``, and the BPS of the
  mirrored object (the field queried at ``R.T M b``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from grabdata.models.parts import hand_joint_contact_ids
from grabdata.splits.filters import (
    N_CONTACT_IDS,
    RULE_NAMES,
    FilterResult,
    FilterThresholds,
    FrameContacts,
    filter_frames,
    finger_counts,
)
from grabdata.splits.mirror import MIRROR, mirror_axis_angle, swap_contact_ids

__all__ = ["HANDS", "NO_POSE", "REASONS", "HandCandidate", "SequenceArrays", "frame_columns", "select_frames"]

#: Exclusion code of a frame whose object pose or grasping-hand pose is missing (NaN).
NO_POSE = len(RULE_NAMES) + 1
#: Reason names by code: 0 kept, 1..4 the rules, 5 no_pose.
REASONS: tuple[str, ...] = ("kept",) + RULE_NAMES + ("no_pose",)
#: Candidate grasping hands: the right hand as captured, the left one mirrored.
HANDS: tuple[str, ...] = ("right", "left")
#: betas are zero-padded to this width.
NUM_BETAS = 10


@dataclass(frozen=True)
class SequenceArrays:
    """One sequence's per-frame inputs, aligned on T frames.

    frames: (T,) int32 frame ids, ascending.
    counts: (T, 56) int32 object vertices per GRAB contact id, both hands'
        contact rows summed (each hand only carries its own ids).
    rotation: (T, 3) float64 object axis-angle (object -> world), radians; NaN when missing.
    translation: (T, 3) float64 metres, the object frame's origin in the world; NaN when missing.
    centroid: (3,) float64 metres, the object's volume centroid in its own frame.
    hands: ``{"right": {...}, "left": {...}}`` each with ``global_orient``
        (T, 3) rad, ``pose`` (T, 45) rad, ``transl`` (T, 3) m, ``betas``
        (T, 10) float64 (body_pose columns); NaN rows where the hand is missing.
    """

    frames: np.ndarray
    counts: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    centroid: np.ndarray
    hands: dict

    def __post_init__(self):
        T = len(self.frames)
        if T < 1:
            raise ValueError("a sequence needs at least one frame")
        shapes = {"counts": (T, N_CONTACT_IDS), "rotation": (T, 3), "translation": (T, 3)}
        for k, s in shapes.items():
            if np.shape(getattr(self, k)) != s:
                raise ValueError(f"{k} must have shape {s}, got {np.shape(getattr(self, k))}")
        for side in HANDS:
            h = self.hands[side]
            for k, w in (("global_orient", 3), ("pose", 45), ("transl", 3), ("betas", NUM_BETAS)):
                if np.shape(h[k]) != (T, w):
                    raise ValueError(f"hands[{side!r}][{k!r}] must have shape ({T}, {w}), got {np.shape(h[k])}")

    @property
    def object_ok(self) -> np.ndarray:
        """(T,) bool: the object pose is known."""
        return np.isfinite(self.rotation).all(1) & np.isfinite(self.translation).all(1)

    def hand_ok(self, side: str) -> np.ndarray:
        """(T,) bool: every parameter of that hand is known."""
        h = self.hands[side]
        return np.all([np.isfinite(h[k]).all(1) for k in ("global_orient", "pose", "transl", "betas")], axis=0)


@dataclass(frozen=True)
class HandCandidate:
    """The filters' verdict for one candidate grasping hand over a sequence's T frames.

    result: the :class:`FilterResult` (``code`` may also be :data:`NO_POSE`).
    lift: (T,) float64 metres above the initial height (NaN without an object pose).
    grasp_vertices, other_vertices: (T,) int64 object vertices touching the grasping / the other hand.
    fingers: (T, 5) int64 vertices per finger of the grasping hand (index, middle, pinky, ring, thumb).
    """

    hand: str
    result: FilterResult
    lift: np.ndarray
    grasp_vertices: np.ndarray
    other_vertices: np.ndarray
    fingers: np.ndarray

    @property
    def kept(self) -> np.ndarray:
        return self.result.kept

    def reasons(self) -> list[str]:
        """The reason name of every frame (``REASONS[code]``)."""
        return [REASONS[c] for c in self.result.code.tolist()]


def _object_height(seq: SequenceArrays) -> tuple[np.ndarray, float]:
    h = seq.translation[:, 2].astype(np.float64)
    ok = seq.object_ok
    h0 = float(h[np.flatnonzero(ok)[0]]) if ok.any() else 0.0
    return np.where(ok, h, np.nan), h0


def select_frames(seq: SequenceArrays, thresholds: FilterThresholds = FilterThresholds(),
                  mirror: bool = False) -> dict[str, HandCandidate]:
    """Apply the S.9.1 rules to every frame, for the right hand and (``mirror``) the mirrored left hand.

    The left candidate swaps the hands' contact ids (:func:`swap_contact_ids`),
    so rule (i) asks the left hand to touch and rule (ii) the right hand to be
    free. The initial height is the first frame with a known object pose;
    rule (iii) reads the object translation's z. Frames whose object pose or
    grasping-hand parameters are missing get code :data:`NO_POSE`.
    Returns ``{"right": HandCandidate, "left": HandCandidate (mirror only)}``.
    """
    height, h0 = _object_height(seq)
    out = {}
    for side in HANDS if mirror else ("right",):
        counts = seq.counts if side == "right" else swap_contact_ids(seq.counts)
        res = filter_frames(FrameContacts(np.nan_to_num(height, nan=-np.inf), counts, counts, initial_height=h0),
                            thresholds)
        missing = ~(seq.object_ok & seq.hand_ok(side))
        code = np.where(missing, NO_POSE, res.code).astype(np.int8)
        kept = res.kept & ~missing
        res = FilterResult(kept=kept, code=code, passed=res.passed & ~missing[:, None])
        out[side] = HandCandidate(
            hand=side, result=res, lift=height - h0,
            grasp_vertices=counts[:, hand_joint_contact_ids("right")].astype(np.int64).sum(1),
            other_vertices=counts[:, hand_joint_contact_ids("left")].astype(np.int64).sum(1),
            fingers=finger_counts(counts, "right"))
    return out


def frame_columns(seq: SequenceArrays, candidates: dict[str, HandCandidate],
                  bps_fn: Callable[[np.ndarray], np.ndarray]) -> dict[str, np.ndarray]:
    """The ``grabnet_frame`` columns of the kept frames, ordered by (frame, mirrored).

    bps_fn: (K, 3, 3) orthogonal matrices A -> (K, N) float32 metres, the
        distance from each basis point b to the object surface at ``A.T b``
        (the object's centred own frame): ``A = R`` for a captured frame,
        ``A = M R`` for a mirrored one (``|b - M R x| = |R.T M b - x|``). For
        proper rotations that is :meth:`FieldBPS.encode`.
    Returns numpy arrays: frame (K,) int32, mirrored (K,) bool, bps (K, N)
    float32, global_orient (K, 3), hand_pose (K, 45), transl (K, 3), betas
    (K, 10), object_rotation (K, 3), object_centroid (K, 3), all float32.
    """
    parts = []
    ok = seq.object_ok
    R = np.full((len(seq.frames), 3, 3), np.nan)
    R[ok] = Rotation.from_rotvec(seq.rotation[ok]).as_matrix()
    cw = np.einsum("tij,j->ti", R, seq.centroid) + seq.translation  # (T, 3) world centroid
    for side, cand in candidates.items():
        k = np.flatnonzero(cand.kept)
        h = seq.hands[side]
        go, pose = h["global_orient"][k], h["pose"][k]
        transl, rot, cen = h["transl"][k] - cw[k], seq.rotation[k], cw[k]
        A = R[k]
        if side == "left":
            go, pose, rot = mirror_axis_angle(go), mirror_axis_angle(pose), mirror_axis_angle(rot)
            transl, cen = transl @ MIRROR, cen @ MIRROR
            A = MIRROR @ A
        parts.append({
            "frame": seq.frames[k].astype(np.int32),
            "mirrored": np.full(len(k), side == "left"),
            "global_orient": go, "hand_pose": pose, "transl": transl, "betas": h["betas"][k],
            "object_rotation": rot, "object_centroid": cen, "_A": A,
        })
    cols = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    order = np.lexsort((cols["mirrored"], cols["frame"]))
    cols = {key: v[order] for key, v in cols.items()}
    A = cols.pop("_A")
    cols["bps"] = np.asarray(bps_fn(A), dtype=np.float32) if len(A) else np.zeros((0, 0), np.float32)
    for key in ("global_orient", "hand_pose", "transl", "betas", "object_rotation", "object_centroid"):
        cols[key] = cols[key].astype(np.float32)
    return cols
