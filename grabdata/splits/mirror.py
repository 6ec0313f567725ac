"""Left-hand mirroring for GrabNet (GRAB supplementary S.9.1): a left-hand grasp becomes a right-hand one.

The mirror is the world plane x = 0, ``M = diag(-1, 1, 1)``, the same plane
that relates grabdata's two hand models (``HandModel("left")`` is
``HandModel("right")`` with every rest vertex, joint and shape direction
multiplied by M, vertex for vertex). So for any left-hand parameters::

    M @ HandModel("left")(go, pose, transl, betas).vertices[i]
      == HandModel("right")(mirror(go), mirror(pose), M @ transl, betas).vertices[i]

with ``mirror = grabdata.models.hand.mirror_axis_angle`` (``(a_x, -a_y,
-a_z)`` per joint): mirroring a rotation R gives ``M R M``, whose axis-angle
is that. The object is mirrored through the same plane: its world points
``R x + t`` become ``M (R x + t) = (M R M)(M x) + M t``, i.e. the *mirrored
mesh* ``M x`` (vertex order kept, faces reversed to keep them outward) under
the rotation ``M R M`` and translation ``M t``. Distances are preserved, so
the mirrored hand touches the mirrored object exactly where the left hand
touched the original, and contact ids map left part -> right part
(:func:`swap_contact_ids`).

Units: metres, radians; rotations act on column vectors (``x' = R @ x``).
"""

from __future__ import annotations

import numpy as np

from grabdata.models.parts import FIRST_FINGER_ID, HAND_ID

__all__ = ["MIRROR", "mirror_axis_angle", "mirror_points", "mirror_rotation_matrix", "swap_contact_ids"]

#: The reflection through the world plane x = 0, (3, 3) float64.
MIRROR = np.diag([-1.0, 1.0, 1.0])


def mirror_axis_angle(axis_angle: np.ndarray) -> np.ndarray:
    """Mirror axis-angle rotations through x = 0: (..., 3n) radians -> same shape, ``(a_x, -a_y, -a_z)`` each.

    The numpy twin of :func:`grabdata.models.hand.mirror_axis_angle` (which
    takes torch tensors; ``tests/test_mirror.py`` checks they agree); both give ``M R M`` for every rotation R.
    """
    a = np.array(axis_angle, copy=True)
    if a.shape[-1] % 3:
        raise ValueError(f"axis_angle must be (..., 3) or (..., 3n), got shape {a.shape}")
    v = a.reshape(*a.shape[:-1], a.shape[-1] // 3, 3)
    v[..., 1:] *= -1
    return v.reshape(a.shape)


def mirror_points(points: np.ndarray) -> np.ndarray:
    """(..., 3) metres -> (..., 3): x negated (the reflection M through x = 0)."""
    p = np.array(points, dtype=np.result_type(np.asarray(points).dtype, np.float32), copy=True)
    if p.shape[-1] != 3:
        raise ValueError(f"points must be (..., 3), got shape {p.shape}")
    p[..., 0] *= -1
    return p


def mirror_rotation_matrix(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> ``M R M`` (still rotations, det +1)."""
    R = np.asarray(R)
    return MIRROR @ R @ MIRROR


def swap_contact_ids(counts: np.ndarray) -> np.ndarray:
    """Swap left- and right-hand GRAB contact ids in (T, 56) per-id vertex counts.

    Left ``L_Hand`` (21) and finger segments 26-40 trade places with right
    ``R_Hand`` (22) and 41-55, segment for segment, so the filters read a
    mirrored left-hand grasp as a right-hand one. Other ids are kept.
    Returns a new (T, 56) array of the same dtype.
    """
    c = np.asarray(counts)
    perm = np.arange(c.shape[-1])
    lh, rh = HAND_ID["left"], HAND_ID["right"]
    lf, rf = FIRST_FINGER_ID["left"], FIRST_FINGER_ID["right"]
    perm[lh], perm[rh] = rh, lh
    perm[lf:lf + 15], perm[rf:rf + 15] = np.arange(rf, rf + 15), np.arange(lf, lf + 15)
    return c[..., perm]
