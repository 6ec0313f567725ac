"""Per-frame selection of stable right-hand grasps for GrabNet (GRAB supplementary S.9.1).

A frame is kept when every rule holds, checked in this order:

(i)   ``right_contact``: the right hand (palm or any finger segment) touches
      the object;
(ii)  ``left_free``: the left hand has no contact;
(iii) ``lifted``: the object is at least 5 mm above its initial height
      (S.9.1: "at least 5 mm different from its initial one (i.e. it should
      be lifted from the resting table)");
(iv)  ``thumb_and_finger``: the right thumb and at least one more right
      finger are contacting fingers, where (v) a finger is *contacting* when
      at least 50 object vertices touch it (summed over its three segments).

Input is :class:`FrameContacts`: per frame, the number of object vertices
whose GRAB contact id (:mod:`grabdata.models.parts`, 0-55) is each id --
one (T, 56) int32 array per hand. Each rule reads only its own hand's ids
(right: ``R_Hand`` 22 and 41-55; left: ``L_Hand`` 21 and 26-40), so a single
combined array (one bincount of the per-vertex ids) may be passed for both.
:func:`counts_from_ids` builds it from per-vertex ids.

Output is :class:`FilterResult`: the kept mask, each rule's pass mask, and
for every frame the code of the *first* rule that excluded it (0 = kept,
``k`` = rule ``RULE_NAMES[k - 1]``), so the S.11 sensitivity study and users
can see why a frame went.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from grabdata.models.parts import CONTACT_IDS, FIRST_FINGER_ID, HAND_ID

__all__ = [
    "FINGERS",
    "KEPT",
    "N_CONTACT_IDS",
    "RULE_NAMES",
    "FilterResult",
    "FilterThresholds",
    "FrameContacts",
    "counts_from_ids",
    "filter_frames",
    "finger_counts",
]

#: Width of a count row: GRAB contact ids 0 (none) .. 55 (R_Thumb3).
N_CONTACT_IDS = 56
#: The rules, in the order they are checked; exclusion code k is RULE_NAMES[k - 1].
RULE_NAMES: tuple[str, ...] = ("right_contact", "left_free", "lifted", "thumb_and_finger")
#: Exclusion code of a kept frame.
KEPT = 0
#: Fingers in MANO order, each with three segments (proximal .. distal).
FINGERS: tuple[str, ...] = ("Index", "Middle", "Pinky", "Ring", "Thumb")


@dataclass(frozen=True)
class FilterThresholds:
    """The S.9.1 thresholds; defaults are the paper's values.

    min_hand_vertices: object vertices touching a hand for it to be "in
        contact" (rule i); the paper counts any contact, i.e. 1.
    max_left_vertices: most object vertices the left hand may touch (rule ii);
        the paper allows none, i.e. 0.
    min_lift: metres above the initial height (rule iii); paper 0.005 (5 mm).
    absolute_lift: when True, ``|h - h0| >= min_lift`` (the paper's wording,
        "different"); when False (default), ``h - h0 >= min_lift`` ("lifted").
    min_finger_vertices: object vertices for a contacting finger (rule v); paper 50.
    min_other_fingers: contacting fingers besides the thumb (rule iv); paper 1.
    """

    min_hand_vertices: int = 1  # paper: "should be in contact"
    max_left_vertices: int = 0  # paper: "should not have any contact"
    min_lift: float = 0.005  # paper: 5 mm
    absolute_lift: bool = False
    min_finger_vertices: int = 50  # paper: 50 object vertices
    min_other_fingers: int = 1  # paper: "at least one more finger"


@dataclass(frozen=True)
class FrameContacts:
    """One sequence's per-frame inputs to the filters.

    object_height: (T,) float64 metres, the object's vertical position (e.g.
        its translation z) in each frame.
    right, left: (T, 56) int32, ``[t, k]`` = object vertices with contact id
        ``k`` at frame ``t`` for that hand (other ids are ignored; the same
        combined array may be given for both).
    initial_height: metres, the resting height; default ``object_height[0]``.
    """

    object_height: np.ndarray
    right: np.ndarray
    left: np.ndarray
    initial_height: float | None = None

    def __post_init__(self):
        h = np.asarray(self.object_height, dtype=np.float64)
        if h.ndim != 1 or len(h) == 0:
            raise ValueError(f"object_height must be (T,) metres with T >= 1, got shape {h.shape}")
        T = len(h)
        for side in ("right", "left"):
            c = np.asarray(getattr(self, side))
            if c.shape != (T, N_CONTACT_IDS):
                raise ValueError(f"{side} must be (T, {N_CONTACT_IDS}) = ({T}, {N_CONTACT_IDS}) vertex counts per "
                                 f"contact id, got shape {c.shape}; build it with counts_from_ids()")
            if not np.issubdtype(c.dtype, np.integer) or (c < 0).any():
                raise ValueError(f"{side} must hold non-negative integer vertex counts, got dtype {c.dtype}")
            object.__setattr__(self, side, c.astype(np.int32, copy=False))
        object.__setattr__(self, "object_height", h)

    @property
    def num_frames(self) -> int:
        return len(self.object_height)


@dataclass(frozen=True)
class FilterResult:
    """What :func:`filter_frames` decided.

    kept: (T,) bool, every rule holds.
    code: (T,) int8, 0 when kept, else ``k`` for the first failing rule
        ``RULE_NAMES[k - 1]``.
    passed: (T, 4) bool, each rule's own verdict (columns in RULE_NAMES order).
    rule_names: the names of the columns / codes.
    """

    kept: np.ndarray
    code: np.ndarray
    passed: np.ndarray
    rule_names: tuple[str, ...] = RULE_NAMES

    def reason(self, t: int) -> str:
        """``"kept"`` or the name of the rule that excluded frame ``t`` first."""
        c = int(self.code[t])
        return "kept" if c == KEPT else self.rule_names[c - 1]

    def summary(self) -> dict[str, int]:
        """Frames per outcome: ``{"kept": n, "right_contact": n, ...}`` (first failing rule)."""
        counts = np.bincount(self.code.astype(np.int64), minlength=len(self.rule_names) + 1)
        return {"kept": int(counts[0]), **{n: int(counts[i + 1]) for i, n in enumerate(self.rule_names)}}


def _hand_ids(side: str) -> np.ndarray:
    return np.array([HAND_ID[side]] + [FIRST_FINGER_ID[side] + j for j in range(15)], dtype=np.int64)


def finger_counts(counts: np.ndarray, side: str = "right") -> np.ndarray:
    """Object vertices touching each finger of one hand, summed over its 3 segments.

    counts: (T, 56) int vertex counts per contact id. Returns (T, 5) int64 in
    :data:`FINGERS` order (index, middle, pinky, ring, thumb).
    """
    if side not in HAND_ID:
        raise ValueError(f'side must be "left" or "right", got {side!r}')
    first = FIRST_FINGER_ID[side]
    return np.asarray(counts)[:, first:first + 15].astype(np.int64).reshape(-1, 5, 3).sum(-1)


def counts_from_ids(contact_ids: np.ndarray) -> np.ndarray:
    """Per-frame vertex counts per contact id from GRAB's per-vertex ids.

    contact_ids: (T, V) int, each object vertex's contact id (0 = none, 1-55).
    Returns (T, 56) int32.
    """
    ids = np.asarray(contact_ids)
    if ids.ndim != 2 or not np.issubdtype(ids.dtype, np.integer):
        raise ValueError(f"contact_ids must be (T, V) integers, got shape {ids.shape} dtype {ids.dtype}")
    if ids.size and (ids.min() < 0 or ids.max() >= N_CONTACT_IDS):
        raise ValueError(f"contact ids must lie in 0..{N_CONTACT_IDS - 1}, got {ids.min()}..{ids.max()}")
    T = ids.shape[0]
    flat = (ids.astype(np.int64) + N_CONTACT_IDS * np.arange(T)[:, None]).ravel()
    return np.bincount(flat, minlength=T * N_CONTACT_IDS).reshape(T, N_CONTACT_IDS).astype(np.int32)


def filter_frames(frames: FrameContacts, thresholds: FilterThresholds = FilterThresholds()) -> FilterResult:
    """Apply the S.9.1 rules to every frame of one sequence; see the module docstring.

    frames: a :class:`FrameContacts`; thresholds: a :class:`FilterThresholds`.
    Returns a :class:`FilterResult` over the T frames.
    """
    th = thresholds
    right_total = frames.right[:, _hand_ids("right")].astype(np.int64).sum(1)
    left_total = frames.left[:, _hand_ids("left")].astype(np.int64).sum(1)
    h0 = frames.object_height[0] if frames.initial_height is None else float(frames.initial_height)
    dh = frames.object_height - h0
    if th.absolute_lift:
        dh = np.abs(dh)
    fingers = finger_counts(frames.right, "right") >= th.min_finger_vertices  # (T, 5)
    thumb = fingers[:, FINGERS.index("Thumb")]
    others = fingers.sum(1) - thumb
    passed = np.stack([
        right_total >= th.min_hand_vertices,
        left_total <= th.max_left_vertices,
        dh >= th.min_lift - 1e-12,  # float slack: exactly 5 mm counts as lifted
        thumb & (others >= th.min_other_fingers),
    ], axis=1)
    kept = passed.all(1)
    first_fail = np.argmin(passed, axis=1) + 1  # argmin of bool: first False
    code = np.where(kept, KEPT, first_fail).astype(np.int8)
    return FilterResult(kept=kept, code=code, passed=passed)


assert CONTACT_IDS["R_Thumb1"] == FIRST_FINGER_ID["right"] + 12  # thumb is the 5th finger
