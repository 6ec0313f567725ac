"""GRAB's contact ids: the integer label of each body part a contact can touch.

GRAB (otaheri/GRAB) stores, per object vertex and frame, the id of the body
part touching it: 0 for no contact, 1-25 for SMPL-X body parts (the body
joints' parts, both whole hands, jaw and eyes), 26-40 for the left-hand
finger segments and 41-55 for the right-hand ones. Finger segments follow
MANO's joint order (index, middle, pinky, ring, thumb; 1 = proximal,
3 = distal), so hand joint ``j`` (1..15) of side ``s`` has contact id
``FIRST_FINGER_ID[s] + j - 1`` and the palm (joint 0) has ``HAND_ID[s]``.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "NO_CONTACT",
    "CONTACT_IDS",
    "CONTACT_NAMES",
    "HAND_ID",
    "FIRST_FINGER_ID",
    "MANO_JOINT_NAMES",
    "hand_joint_contact_ids",
]

#: Contact id of an object vertex that touches nothing.
NO_CONTACT = 0

_BODY = [
    "Body", "L_Thigh", "R_Thigh", "Spine", "L_Calf", "R_Calf", "Spine1", "L_Foot",
    "R_Foot", "Spine2", "L_Toes", "R_Toes", "Neck", "L_Shoulder", "R_Shoulder",
    "Head", "L_UpperArm", "R_UpperArm", "L_ForeArm", "R_ForeArm",
    "L_Hand", "R_Hand", "Jaw", "L_Eye", "R_Eye",
]  # fmt: skip
_FINGERS = ["Index", "Middle", "Pinky", "Ring", "Thumb"]
_SEGMENTS = [f"{finger}{k}" for finger in _FINGERS for k in (1, 2, 3)]

#: The 16 MANO joints, in MANO order: wrist, then index, middle, pinky, ring,
#: thumb, each proximal (1) to distal (3).
MANO_JOINT_NAMES: tuple[str, ...] = ("Wrist", *_SEGMENTS)

#: Name -> GRAB contact id, 1..55 (0 is :data:`NO_CONTACT`).
CONTACT_IDS: dict[str, int] = {
    name: i + 1
    for i, name in enumerate(_BODY + [f"L_{s}" for s in _SEGMENTS] + [f"R_{s}" for s in _SEGMENTS])
}

#: GRAB contact id -> name; index 0 is "None".
CONTACT_NAMES: tuple[str, ...] = ("None", *CONTACT_IDS)

#: Contact id of the whole hand (the palm, joint 0) per side.
HAND_ID = {"left": CONTACT_IDS["L_Hand"], "right": CONTACT_IDS["R_Hand"]}

#: Contact id of the first finger segment (Index1) per side.
FIRST_FINGER_ID = {"left": CONTACT_IDS["L_Index1"], "right": CONTACT_IDS["R_Index1"]}


def hand_joint_contact_ids(side: str) -> np.ndarray:
    """Contact id of each MANO hand joint's part.

    side: "left" or "right". Returns (16,) int64: ``[HAND_ID, Index1, ..., Thumb3]``.
    """
    if side not in HAND_ID:
        raise ValueError(f'side must be "left" or "right", got {side!r}')
    return np.array([HAND_ID[side]] + [FIRST_FINGER_ID[side] + j for j in range(15)], dtype=np.int64)


assert len(CONTACT_IDS) == 55 and CONTACT_IDS["R_Thumb3"] == 55 and CONTACT_IDS["L_Hand"] == 21
