"""The exact nearest triangle of many query points at once, from candidate (point, triangle) pairs pruned by bounds.

Both directions of :mod:`grabdata.contact.distance` reduce to the same step:
a k-d tree join hands over candidate pairs -- a query point (a group) and a
triangle whose bounding sphere may reach it -- and the nearest triangle of
each group is wanted exactly (Ericson's point-triangle test,
:func:`grabdata.objects.sdf._closest_on_triangles`). Measuring every
candidate is what made the old path slow: a hand face is as large as the
contact band, so each object vertex meets some thirty of them. Here
(:func:`nearest_faces`) rigorous bounds leave a few per group:

* lower bounds, cheapest first: the bounding sphere, the triangle's
  axis-aligned box, then its plane and edge lines (``sqrt(plane^2 +
  max(0, edge lines)^2)``, exact outside the corner regions);
* upper bounds: whatever the caller knows (the band, a surface point such as
  the nearest centroid or mesh vertex), then the exact distance to the
  triangle with the smallest lower bound, measured first;
* a pair is dropped only when its lower bound exceeds the group's upper bound
  by more than :data:`PRUNE_SLACK` (bounds are floating-point numbers), so
  every triangle that could be nearest or tie is measured, and the answer --
  the nearest measured triangle, ties to the lowest face id -- is the one
  that measuring every candidate gives.

:func:`signed_distance` applies it to a fixed mesh (the object, whose index
:func:`grabdata.objects.sdf._mesh_index` builds once): the exact signed
distance of the hand vertices inside the contact band, the grid's refinement.
"""

from __future__ import annotations

import functools
import itertools
from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from grabdata.objects import sdf as _sdf

__all__ = ["PRUNE_SLACK", "FaceBounds", "face_bounds", "nearest_faces", "signed_distance"]

#: Metres. A candidate is dropped only when its lower bound exceeds the upper
#: bound by more than this: bounds computed in floating point may be a few
#: ulps off, and this keeps every triangle that could tie the nearest one.
PRUNE_SLACK = 1e-12
#: A triangle's plane and edge-line bounds are used only where its normals are
#: accurate: |e1 x e2| at least this times (|e1| + |e2|) times its largest
#: coordinate, and every edge at least this times that coordinate. Rounding
#: then tilts the normals by under 1e-13 rad, which moves the bounds by well
#: under PRUNE_SLACK at the few centimetres they are used over; slivers, and
#: triangles metres from the origin, fall back to sphere and box.
_PLANE_COND = 1e-3
#: Query points per k-d tree join of :func:`signed_distance` (bounds the
#: candidate pairs in memory: some tens per point).
POINT_CHUNK = 2048
#: Leaf size of the face-centroid k-d tree that :func:`signed_distance` queries
#: (large leaves: fewer nodes visited per ball, brute force within a leaf).
_CENTROID_LEAF = 64


class FaceBounds(NamedTuple):
    """What the bounds need of M triangles, from :func:`face_bounds`.

    tri: (M, 3, 3) float64 corners. radius: (M,) float64, centroid to the
    farthest corner. lo, hi: (3, M) float64, the axis-aligned box, one row per
    axis. planes: (4, 4, M) float64, for the unit normal and the three
    outward in-plane edge normals (ab, bc, ca): x, y, z and offset, so that
    ``n . p - offset`` is p's signed distance from that plane; all zero for
    the triangles whose normals are not accurate enough to bound with (the
    bounds then read 0 and leave the sphere's and box's). good: (M,) bool,
    the others.
    """

    tri: np.ndarray
    radius: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    planes: np.ndarray
    good: np.ndarray


def face_bounds(tri: np.ndarray) -> FaceBounds:
    """The :class:`FaceBounds` of triangles (M, 3, 3) float64 (radius as grabdata.objects.sdf computes it)."""
    cen = tri.mean(1)
    radius = np.linalg.norm(tri - cen[:, None], axis=-1).max(1)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    e1, e2 = b - a, c - a
    n = np.cross(e1, e2)
    ln = np.linalg.norm(n, axis=1)
    size = np.abs(tri).max((1, 2))
    l1, l2, l3 = np.linalg.norm(e1, axis=1), np.linalg.norm(e2, axis=1), np.linalg.norm(c - b, axis=1)
    good = (ln >= _PLANE_COND * size * (l1 + l2)) & (np.minimum(np.minimum(l1, l2), l3) >= _PLANE_COND * size)
    n = np.where(good[:, None], n / np.where(good, ln, 1.0)[:, None], 0.0)  # zero: no plane bounds
    planes = np.zeros((4, 4, len(tri)))
    planes[0, :3] = n.T
    planes[0, 3] = (n * a).sum(1)
    for k, (u, v) in enumerate(((a, b), (b, c), (c, a))):  # edge u -> v: (v - u) x n points away from the face
        m = np.cross(v - u, n)  # zero where n is
        lm = np.linalg.norm(m, axis=1)
        m = m / np.where(lm > 0, lm, 1.0)[:, None]
        planes[k + 1, :3] = m.T
        planes[k + 1, 3] = (m * u).sum(1)
    return FaceBounds(tri, radius, tri.min(1).T.copy(), tri.max(1).T.copy(), planes, good)


def _exact(points: np.ndarray, tri: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distance (m,), barycentric (m, 3), feature (m,) of points (m, 3) to triangles (m, 3, 3), pairwise."""
    w, feat = _sdf._closest_on_triangles(points, tri[:, 0], tri[:, 1], tri[:, 2])
    d = np.sqrt(((np.einsum("mk,mkc->mc", w, tri) - points) ** 2).sum(-1))
    return d, w, feat


def nearest_faces(fb: FaceBounds, face_id: np.ndarray, m: np.ndarray, key: np.ndarray, point: np.ndarray,
                  coords: tuple, cd: np.ndarray, ub: np.ndarray):
    """The exact nearest triangle of each group among its candidate pairs.

    fb: the M triangles' bounds; face_id: (M,) int64, the id that breaks
    ties (lowest wins). Candidate pairs, P of them: m (P,) int64 triangle
    rows; key (P,) int64 group ids in ``[0, len(ub))``; point (P,) int64, the
    query point's row in coords, three (Q,) float64 arrays (x, y, z: the
    points' coordinates, axis by axis); cd (P,) float64, the query point's
    distance to the triangle's centroid, or None (no sphere test). ub: (K,)
    float64, an upper bound on each group's distance (a surface point's
    distance, or the band beyond which nothing is wanted); lowered in place
    as triangles are measured.

    Returns (key, m, distance, barycentric, feature) of the winners, one
    row per group that has a candidate within its bound, sorted by key:
    (k,) int64, (k,) int64, (k,) float64 metres (<= ub + PRUNE_SLACK),
    (k, 3) float64, (k,) int8 (0 face, 1-3 vertex, 4-6 edge).
    """
    if cd is not None:  # the sphere
        ok = cd - fb.radius[m] <= ub[key] + PRUNE_SLACK
        m, key, point = m[ok], key[ok], point[ok]
    q = tuple(x[point] for x in coords)
    # the plane (where its normal is accurate; elsewhere it reads 0)
    pl = fb.planes
    bound = ub[key] + PRUNE_SLACK
    side0 = pl[0, 0][m] * q[0] + pl[0, 1][m] * q[1] + pl[0, 2][m] * q[2] - pl[0, 3][m]
    ok = np.abs(side0) <= bound
    m, key, side0, bound = m[ok], key[ok], side0[ok], bound[ok]
    q = tuple(x[ok] for x in q)
    # the box, coordinate by coordinate (squared distances from here on)
    lb2 = np.zeros(len(m))
    for ax in range(3):
        g = np.maximum(np.maximum(fb.lo[ax][m] - q[ax], q[ax] - fb.hi[ax][m]), 0.0)
        lb2 += g * g
    ok = lb2 <= bound * bound
    m, key, lb2, side0 = m[ok], key[ok], lb2[ok], side0[ok]
    q = tuple(x[ok] for x in q)
    # the edge lines
    side = [pl[k, 0][m] * q[0] + pl[k, 1][m] * q[1] + pl[k, 2][m] * q[2] - pl[k, 3][m] for k in (1, 2, 3)]
    out = np.maximum(np.maximum(np.maximum(side[0], side[1]), side[2]), 0.0)
    lb2 = np.maximum(side0 * side0 + out * out, lb2)
    # measure the triangle with the smallest lower bound first, then those that may still beat it
    lbmin = np.full(len(ub), np.inf)
    np.minimum.at(lbmin, key, lb2)
    first = lb2 == lbmin[key]
    p = np.stack(q, axis=1)
    d = np.full(len(m), np.inf)
    w = np.zeros((len(m), 3))
    feat = np.zeros(len(m), np.int8)
    d[first], w[first], feat[first] = _exact(p[first], fb.tri[m[first]])
    np.minimum.at(ub, key[first], d[first])
    bound = ub[key] + PRUNE_SLACK
    rest = ~first & (lb2 <= bound * bound)
    d[rest], w[rest], feat[rest] = _exact(p[rest], fb.tri[m[rest]])
    done = first | rest
    m, key, d, w, feat = m[done], key[done], d[done], w[done], feat[done]
    # per group: the nearest triangle, ties to the lowest face id
    fid = face_id[m]
    dmin = np.full(len(ub), np.inf)
    np.minimum.at(dmin, key, d)
    win = d == dmin[key]
    fmin = np.full(len(ub), np.iinfo(np.int64).max)
    np.minimum.at(fmin, key[win], fid[win])
    sel = np.flatnonzero(win & (fid == fmin[key]))
    sel = sel[np.argsort(key[sel], kind="stable")]
    return key[sel], m[sel], d[sel], w[sel], feat[sel]


@functools.lru_cache(maxsize=16)
def _mesh_bounds(ix) -> FaceBounds:
    """The bounds of a cached mesh index's faces (keyed on the index object, which the sdf module caches)."""
    return face_bounds(ix.vertices[ix.faces])


@functools.lru_cache(maxsize=16)
def _centroid_tree(ix) -> cKDTree:
    """A k-d tree over a cached mesh index's face centroids with large leaves (fewer nodes to visit per
    ball query than the index's own tree; the same points, so the same balls)."""
    return cKDTree(ix.centroid_tree.data, leafsize=_CENTROID_LEAF)


def _closest_chunk(ix, fb: FaceBounds, p: np.ndarray) -> _sdf.ClosestPoints:
    N = len(p)
    ub = ix.vertex_tree.query(p)[0]  # a mesh vertex is a surface point
    # every face whose sphere reaches the nearest vertex's distance: a ball per point, radius ub + max radius
    balls = _centroid_tree(ix).query_ball_point(p, ub + (ix.max_radius + PRUNE_SLACK), return_sorted=False)
    count = np.fromiter(map(len, balls), np.int64, N)
    m = np.fromiter(itertools.chain.from_iterable(balls), np.int64, int(count.sum()))
    key = np.repeat(np.arange(N), count)
    k, f, d, w, feat = nearest_faces(fb, np.arange(len(ix.faces)), m, key, key,
                                     tuple(np.ascontiguousarray(x) for x in p.T), None, ub)
    if not np.array_equal(k, np.arange(N)):  # a face holding the nearest vertex always qualifies
        raise RuntimeError("nearest_faces lost a query point: its bounds are inconsistent (a bug)")
    pts = np.einsum("nj,njc->nc", w, fb.tri[f])
    return _sdf.ClosestPoints(pts, d, f, w, feat)


def signed_distance(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Exact signed distance of points to a fixed closed mesh: grabdata.objects.sdf.signed_distance, faster.

    vertices: (V, 3) float64 metres; faces: (F, 3) int64, closed and
    outward-wound; points: (N, 3) float64 metres. Returns (N,) float64
    metres, positive outside. The same closest points and pseudo-normal sign
    test as grabdata.objects.sdf (and its cached mesh index), but one ball
    query per point instead of rounds of nearest-centroid queries: each
    point's nearest mesh vertex bounds its distance, the ball lists the faces
    whose centroid lies within that plus the largest face radius, and
    :func:`nearest_faces` measures the few that can be nearest. Meant for
    points near the surface (the balls grow with the distance).
    """
    ix = _sdf._mesh_index(vertices, faces)
    p = np.ascontiguousarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {p.shape}")
    if len(p) == 0:
        return np.zeros(0)
    fb = _mesh_bounds(ix)
    parts = [_closest_chunk(ix, fb, p[s : s + POINT_CHUNK]) for s in range(0, len(p), POINT_CHUNK)]
    cp = _sdf.ClosestPoints(*(np.concatenate(x) for x in zip(*parts)))
    inside = ((p - cp.points) * _sdf._pseudo_normals(ix, cp)).sum(1) < 0
    return np.where(inside, -cp.distance, cp.distance)
