"""Marker layouts: where the 1.5 mm hemispherical mocap markers sit on an object.

GRAB put markers "in areas less likely to be contacted, according to object
affordances" and a few elsewhere against occlusion (supplementary S.10).
:func:`place_markers` does the same deterministically:

1. candidates are triangle centroids on the object's *exposed* outer surface
   -- within a small depth of the convex hull and facing the same way as
   the nearest hull facet -- so no marker lands inside a mug, in a crevice,
   astride a sharp edge, or on or next to the face resting on the table;
2. farthest-point sampling over them, each distance weighted up by how far
   the candidate lies from the likely grasp centre, spreads the markers out
   (pairwise ~2 cm or more on hand-sized objects) and away from the hand.

A marker is stored as its centre ON the surface and the outward unit normal
there; the hemisphere of radius :data:`MARKER_RADIUS` rises along it.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull

#: Radius of GRAB's hemispherical object markers, metres (S.10).
MARKER_RADIUS = 0.0015
#: Markers never go this close to the table plane (z = 0), metres.
TABLE_CLEARANCE = 0.002
#: A candidate face's normal must agree this well (cosine) with its corners'
#: vertex normals, which keeps hemispheres off sharp edges and corners.
SMOOTH_DOT = 0.9
#: Wanted pairwise marker distance on hand-sized objects, metres.
MIN_SEPARATION = 0.02
#: Base weight of a candidate right at the grasp centre; 1 + this at the farthest point.
GRASP_WEIGHT_FLOOR = 0.35


#: Most candidate triangles considered (an even stride over the faces).
MAX_CANDIDATES = 1000
#: Most vertices spanning the reference convex hull (an even stride; the
#: hull of a subset lies slightly inside, which only loosens the test).
MAX_HULL_POINTS = 800


def _hull_depth(centroids: np.ndarray, normals: np.ndarray, vertices: np.ndarray):
    """Depth below the convex hull (N,) metres, and whether each point faces
    the same way as its nearest hull facet (N,) bool."""
    pts = vertices[:: max(1, -(-len(vertices) // MAX_HULL_POINTS))]
    eq = ConvexHull(pts).equations  # (H, 4): n . x + d <= 0 inside
    s = centroids @ eq[:, :3].T + eq[:, 3]
    nearest = np.argmax(s, axis=1)
    below = -s[np.arange(len(s)), nearest]
    facing = np.einsum("ij,ij->i", normals, eq[nearest, :3]) > 0.5
    return below, facing


def place_markers(vertices: np.ndarray, faces: np.ndarray, n: int = 8,
                  grasp: tuple[float, float, float] = (0.5, 0.5, 0.5),
                  min_separation: float | None = None):
    """A deterministic, well-spread marker layout on a closed mesh.

    vertices: (V, 3) float64, metres, object frame, z = 0 the table plane.
    faces: (F, 3) int64, counter-clockwise from outside.
    n: number of markers (>= 3 for a rigid fit; the catalog uses 8).
    grasp: likely grasp centre as fractions (0..1) of the bounding box per
        axis; markers are pushed away from it.
    min_separation: metres; markers closer than this to an earlier one are
        taken only when no other candidate is left. Default
        ``min(MIN_SEPARATION, diagonal / 6)``.

    Returns ``(markers, normals, names)``: markers (K, 3) float64 metres,
    centres on the surface; normals (K, 3) float64 unit, outward; names
    ``["M01", ...]`` of length K = n.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"vertices must be (V, 3) and faces (F, 3); got {vertices.shape} and {faces.shape}")
    if not 1 <= n <= len(faces):
        raise ValueError(f"n must be between 1 and the face count {len(faces)}, got {n}")
    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    normals = cross / np.maximum(2.0 * area, 1e-300)[:, None]
    centroids = tri.mean(axis=1)
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    diag = float(np.linalg.norm(hi - lo))

    vn = np.zeros_like(vertices)
    for j in range(3):
        np.add.at(vn, faces[:, j], cross)
    vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)
    # Preferences, dropped in turn while too few faces pass (coarse user meshes):
    # no slivers (noisy normals), clear of the table, not astride a crease.
    rules = [area > 0.25 * np.median(area),
             centroids[:, 2] >= lo[2] + TABLE_CLEARANCE,
             np.einsum("fkj,fj->fk", vn[faces], normals).min(axis=1) > SMOOTH_DOT]
    ok = np.ones(len(faces), dtype=bool)
    for rule in rules:
        if (ok & rule).sum() >= n:
            ok &= rule
    idx = np.flatnonzero(ok)
    idx = idx[:: max(1, -(-len(idx) // MAX_CANDIDATES))]
    below, facing = _hull_depth(centroids[idx], normals[idx], vertices)
    depth = max(0.001, 0.01 * diag)
    while ((below <= depth) & facing).sum() < 20 * n and depth < diag:
        depth *= 2.0
    cand = (below <= depth) & facing
    idx = idx[cand] if cand.sum() >= n else idx

    p = centroids[idx]
    g = lo + np.asarray(grasp, dtype=np.float64) * (hi - lo)
    w = np.linalg.norm(p - g, axis=1)
    w = GRASP_WEIGHT_FLOOR + w / max(float(w.max()), 1e-12)
    chosen = [int(np.argmax(w))]
    dmin = np.linalg.norm(p - p[chosen[0]], axis=1)
    sep = min(MIN_SEPARATION, diag / 6.0) if min_separation is None else float(min_separation)
    for _ in range(n - 1):
        score = dmin * w
        score[dmin < sep] -= score.max() + 1.0  # crowded: only if nothing else is left
        nxt = int(np.argmax(score))
        chosen.append(nxt)
        dmin = np.minimum(dmin, np.linalg.norm(p - p[nxt], axis=1))
    sel = idx[chosen]
    names = [f"M{i + 1:02d}" for i in range(n)]
    return centroids[sel].copy(), normals[sel].copy(), names
