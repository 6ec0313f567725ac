"""Contact labels from hand-object distances: binary contact, GRAB part ids, S.4 correspondences, penetration.

Input is what :mod:`grabdata.contact.distance` measures per frame; output is,
per frame, which object and hand vertices are in contact, which hand part
touches each contacting object vertex (GRAB contact ids, 0 = none, 1-55,
:mod:`grabdata.models.parts`), the closest point on the hand surface for each
(face id + barycentric weights: GRAB S.4's fine-grained labels), and the
hand's penetration into the object (S.5's max / mean / median per frame).

Rules (GRAB S.7, without its ring filter, which lives in ``rings.py``):

* an object vertex is in contact when its signed distance to the hand
  surface is ``<= contact_distance`` (inside the hand counts, at any depth);
* a hand vertex is in contact when its signed distance to the object surface
  is ``<= contact_distance``;
* a contacting object vertex takes the part id of the nearest hand vertex
  (S.7: "the closest SMPL-X/MANO bone"; the open hand's vertices carry the
  id of their dominant joint).
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import numpy as np

from grabdata.contact.distance import SurfaceDistance

__all__ = ["CONTACT_DISTANCE", "ContactLabels", "contact_labels", "penetration_stats"]

#: Contact threshold, metres: a vertex this close to the other surface, or
#: inside it, is in contact. 4.5 mm is the depth that 96 % of GRAB's "use"
#: grasps stay under (S.5: 3.25 ± 0.68 mm mean, 67 % <= 3.5 mm, 86 % <= 4 mm,
#: 96 % <= 4.5 mm): the scale of the skin deformation that a rigid-skinned
#: hand cannot show, so a gap of that size on one side is as much contact as
#: a penetration of that size on the other. S.11 shows the heatmaps barely
#: move with such thresholds. The pipeline config overrides it.
CONTACT_DISTANCE = 0.0045


class ContactLabels(NamedTuple):
    """Per-frame contact of one hand with one object, from :func:`contact_labels`.

    object_contact: (B, N) bool. object_parts: (B, N) uint8 GRAB contact id of
    each object vertex (0 where not in contact). hand_contact: (B, V) bool.
    hand_face: (B, N) int64, hand face of the closest hand point of each
    contacting object vertex (-1 elsewhere). hand_barycentric: (B, N, 3)
    float64, that point's weights (zeros elsewhere). penetration: (B, 3)
    float64 metres, max / mean / median penetration depth over the hand
    vertices inside the object (0 where none).
    """

    object_contact: np.ndarray
    object_parts: np.ndarray
    hand_contact: np.ndarray
    hand_face: np.ndarray
    hand_barycentric: np.ndarray
    penetration: np.ndarray


def penetration_stats(hand_sdf: np.ndarray) -> np.ndarray:
    """Max, mean and median penetration depth per frame (S.5, Fig. S.2).

    hand_sdf: (B, V) float metres, hand vertices to the object surface,
    positive outside. Returns (B, 3) float64 metres over the vertices with
    ``sdf < 0`` (depth ``-sdf``); zeros in frames with none; NaN in frames
    whose distances are NaN (pose missing).
    """
    d = np.asarray(hand_sdf, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"hand_sdf must be (B, V), got {d.shape}")
    depth = np.where(d < 0, -d, np.nan)
    out = np.zeros((len(d), 3))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows: no penetration
        out[:, 0] = np.nanmax(depth, axis=1, initial=-np.inf) if depth.shape[1] else -np.inf
        out[:, 1] = np.nanmean(depth, axis=1)
        out[:, 2] = np.nanmedian(depth, axis=1)
    out[~np.isfinite(out)] = 0.0
    out[np.isnan(d).any(1)] = np.nan
    return out


def contact_labels(hand_sdf: np.ndarray, surface: SurfaceDistance, part_labels: np.ndarray,
                   contact_distance: float = CONTACT_DISTANCE) -> ContactLabels:
    """Label contact from the two distance fields.

    hand_sdf: (B, V) float metres, hand vertices to the object surface
    (:func:`grabdata.contact.distance.hand_to_object`). surface: object
    vertices to the hand surface (:func:`~grabdata.contact.distance.object_to_hand`).
    part_labels: (V,) int, GRAB contact id per hand vertex (HandModel.part_labels).
    contact_distance: metres (:data:`CONTACT_DISTANCE`); must lie inside the
    band the distances were computed in. Returns :class:`ContactLabels`.
    """
    hs = np.asarray(hand_sdf, dtype=np.float64)
    parts = np.asarray(part_labels)
    if hs.ndim != 2 or parts.shape != hs.shape[1:]:
        raise ValueError(f"hand_sdf must be (B, V) and part_labels (V,); got {hs.shape} and {parts.shape}")
    if surface.distance.shape[0] != hs.shape[0]:
        raise ValueError(f"surface has {surface.distance.shape[0]} frames, hand_sdf {hs.shape[0]}")
    if parts.size and (parts.min() < 0 or parts.max() > 55):
        raise ValueError("part_labels must be GRAB contact ids 0..55 (grabdata.models.parts)")
    obj = surface.distance <= contact_distance  # NaN and +inf compare False
    hand = hs <= contact_distance
    lab = np.where(obj, parts.astype(np.uint8)[np.maximum(surface.vertex, 0)], 0).astype(np.uint8)
    face = np.where(obj, surface.face, -1)
    bary = np.where(obj[..., None], surface.barycentric, 0.0)
    return ContactLabels(obj, lab, hand, face, bary, penetration_stats(hs))
