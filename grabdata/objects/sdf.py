"""Signed distance from points to an object's closed triangle surface: exact and gridded.

Sign convention (every function here, and every caller in grabdata):
**the signed distance is POSITIVE outside the object and NEGATIVE inside**, in
metres; a point's penetration depth is ``-sdf`` where ``sdf < 0``. (trimesh's
``proximity.signed_distance`` uses the opposite sign.)

Three tools, slow to fast:

* :func:`exact_signed_distance` -- the slow, obvious reference: brute-force
  point-to-triangle distance over every face, chunked over points, signed by
  the generalised winding number (robust on closed meshes, no normals needed).
* :func:`closest_points` / :func:`signed_distance` -- also exact, but only the
  triangles that can be closest are visited (a k-d tree over face centroids
  with a rigorous stopping bound); the sign comes from the angle-weighted
  pseudo-normal of the closest feature (Baerentzen & Aanaes 2005), which agrees
  with the winding number on closed, consistently wound meshes. This is what
  refines distances inside a contact band; its one-round variant (the 24
  nearest faces) fills the grids.
* :class:`ObjectSDF` -- a sparse multi-resolution grid of one object in its own
  frame, queried by differentiable trilinear interpolation in torch: a dense
  coarse lattice over the padded bounding box, plus finer lattices that exist
  only in narrow bands around the surface (the finest, 1 mm by default, sees
  both sides of a 2-3 mm cup wall). ``query(..., refine=True)`` replaces the
  value inside the band by the exact distance while keeping the grid's gradient.
  :func:`object_sdf` builds it once per object and process, and keeps it on
  disk too (deterministic bytes) where ``GRABDATA_SDF_CACHE`` names a folder.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from scipy.spatial import cKDTree

__all__ = [
    "ClosestPoints",
    "closest_points",
    "signed_distance",
    "exact_signed_distance",
    "winding_number",
    "ObjectSDF",
    "object_sdf",
]

#: Pairs (point, triangle) processed at once by the brute-force reference;
#: bounds its temporaries to some tens of MB.
BRUTE_CHUNK_PAIRS = 200_000
#: Candidate triangles first tried per point by :func:`closest_points`
#: (quadrupled for the points whose stopping bound is not yet met).
CANDIDATES = 16
#: Candidate triangles per grid node: one round over the nearest face
#: centroids, no stopping bound (proving exactness costs ~2x more; on the
#: catalog this matches the exact distance to 1e-12 in the bands, see tests).
GRID_CANDIDATES = 24
#: Grid nodes farther than this (metres) skip the exactness rounds.
GRID_EXACT_WITHIN = 0.0
#: Nearest candidate faces always evaluated; the rest only where their lower
#: bound (centroid distance minus face radius) beats the best of these.
PRUNE_FIRST = 4
#: Points processed at once by :func:`closest_points`.
POINT_CHUNK = 4096
#: Generalised winding number above which a point is inside (exactly 1 inside
#: and 0 outside a closed mesh; 0.5 splits the difference robustly).
WINDING_INSIDE = 0.5

#: Default grid levels of :meth:`ObjectSDF.build`: (spacing, band) in metres,
#: coarse to fine. The first is dense over the padded box; each later one only
#: stores nodes within ``band`` of the surface. 1 mm sees both sides of the
#: catalog's thinnest walls (2 mm wine glass); 2 mm out to 10 mm keeps the band
#: where contact and grasp optimisation look accurate (~0.1 mm outside the
#: object; up to half a spacing inside thin parts, where the field has a crease).
DEFAULT_LEVELS = ((0.004, math.inf), (0.002, 0.010), (0.001, 0.003))
#: Default padding of the dense coarse lattice around the bounding box, metres.
DEFAULT_PADDING = 0.02
#: Environment variable naming a folder where :func:`object_sdf` keeps built
#: grids on disk (opt-in; unset, grids live in memory only).
CACHE_ENV = "GRABDATA_SDF_CACHE"
#: Version of the on-disk grid format and fill; a change invalidates old files.
CACHE_VERSION = 1
_MAGIC = b"GRABSDF\n"
#: Default band, metres, inside which ``query(..., refine=True)`` returns the
#: exact distance (contact thresholds live well inside it).
DEFAULT_REFINE_BAND = 0.01


# ----------------------------------------------------------------------------
# Exact geometry (numpy, float64)
# ----------------------------------------------------------------------------


def _as_mesh(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must be (V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must be (F, 3) integer, got {f.shape} {f.dtype}")
    if len(f) == 0 or f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"faces must index vertices 0..{len(v) - 1} and not be empty")
    return v, f.astype(np.int64)


def _as_points(points) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {p.shape}")
    return p


def _closest_on_triangles(p, a, b, c) -> tuple[np.ndarray, np.ndarray]:
    """Closest point of triangles (a, b, c) to points p, all (M, 3) float64.

    Ericson, Real-Time Collision Detection, 5.1.5, vectorised over M pairs
    (components kept apart: dot products of 3-vectors are cheaper that way).
    Returns the barycentric coordinates (M, 3) float64 and the feature (M,)
    int8 the closest point lies on: 0 the face, 1-3 vertex a/b/c, 4-6 edge
    ab/bc/ca.
    """

    def dot(u, v):
        return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]

    P, A, B, C = (np.ascontiguousarray(x.T) for x in (p, a, b, c))
    ab, ac, ap, bp, cp = B - A, C - A, P - A, P - B, P - C
    d1, d2, d3, d4, d5, d6 = dot(ab, ap), dot(ac, ap), dot(ab, bp), dot(ac, bp), dot(ab, cp), dot(ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    M = len(d1)
    bary = np.empty((M, 3))
    feature = np.zeros(M, dtype=np.int8)
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        bary[:, 1] = vb / denom
        bary[:, 2] = vc / denom
        bary[:, 0] = 1 - bary[:, 1] - bary[:, 2]
        # edges, then vertices, lowest priority first so Ericson's order wins
        e43, e56 = d4 - d3, d5 - d6
        for mask, code, num, den, (i, j) in (
            ((va <= 0) & (e43 >= 0) & (e56 >= 0), 5, e43, e43 + e56, (1, 2)),
            ((vb <= 0) & (d2 >= 0) & (d6 <= 0), 6, d2, d2 - d6, (0, 2)),
            ((vc <= 0) & (d1 >= 0) & (d3 <= 0), 4, d1, d1 - d3, (0, 1)),
        ):
            t = num[mask] / den[mask]
            t = np.where(np.isfinite(t), t, 0.0)
            bary[mask] = 0.0
            bary[mask, i], bary[mask, j] = 1 - t, t
            feature[mask] = code
    for mask, code, i in (
        ((d6 >= 0) & (d5 <= d6), 3, 2),
        ((d3 >= 0) & (d4 <= d3), 2, 1),
        ((d1 <= 0) & (d2 <= 0), 1, 0),
    ):
        bary[mask] = 0.0
        bary[mask, i] = 1.0
        feature[mask] = code
    bad = ~np.isfinite(bary).all(1)  # a degenerate face: fall back to vertex a
    if bad.any():
        bary[bad], feature[bad] = (1.0, 0.0, 0.0), 1
    return bary, feature


def winding_number(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Generalised winding number of a triangle mesh at points.

    vertices: (V, 3) float64 metres; faces: (F, 3) int64 outward winding;
    points: (N, 3) float64 metres. Returns (N,) float64: 1 inside and 0
    outside a closed mesh (Jacobson et al. 2013; Van Oosterom-Strackee solid
    angles), chunked over points.
    """
    v, f = _as_mesh(vertices, faces)
    p = _as_points(points)
    tri = v[f]  # (F, 3, 3)
    out = np.empty(len(p))
    step = max(1, BRUTE_CHUNK_PAIRS // len(f))
    for s in range(0, len(p), step):
        r = tri[None] - p[s : s + step, None, None]  # (n, F, 3, 3)
        a, b, c = r[:, :, 0], r[:, :, 1], r[:, :, 2]
        la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
        det = (a * np.cross(b, c)).sum(-1)
        den = la * lb * lc + (a * b).sum(-1) * lc + (b * c).sum(-1) * la + (c * a).sum(-1) * lb
        out[s : s + step] = np.arctan2(det, den).sum(-1) / (2 * np.pi)
    return out


def exact_signed_distance(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Exact signed distance by brute force: the slow, obvious reference.

    vertices: (V, 3) float64 metres; faces: (F, 3) int64, a closed mesh;
    points: (N, 3) float64 metres. Returns (N,) float64 metres, positive
    outside, negative inside (sign from :func:`winding_number`). Every point
    visits every triangle, BRUTE_CHUNK_PAIRS pairs at a time: O(N F).
    """
    v, f = _as_mesh(vertices, faces)
    p = _as_points(points)
    tri = v[f]
    dist = np.empty(len(p))
    step = max(1, BRUTE_CHUNK_PAIRS // len(f))
    for s in range(0, len(p), step):
        q = p[s : s + step]
        n = len(q)
        qq = np.repeat(q, len(f), axis=0)  # (n F, 3): pair (point, face) row-major
        t = np.tile(tri, (n, 1, 1))  # (n F, 3, 3)
        bary, _ = _closest_on_triangles(qq, t[:, 0], t[:, 1], t[:, 2])
        cp = np.einsum("mk,mkc->mc", bary, t)
        dist[s : s + step] = np.sqrt(((cp - qq) ** 2).sum(-1)).reshape(n, len(f)).min(1)
    inside = winding_number(v, f, p) > WINDING_INSIDE
    return np.where(inside, -dist, dist)


class ClosestPoints(NamedTuple):
    """Closest surface points, from :func:`closest_points`.

    points: (N, 3) float64 metres, on the surface. distance: (N,) float64
    metres, unsigned. face: (N,) int64, the triangle holding each point.
    barycentric: (N, 3) float64, weights of that face's vertices. feature:
    (N,) int8, 0 face interior, 1-3 a vertex, 4-6 an edge (ab, bc, ca).
    """

    points: np.ndarray
    distance: np.ndarray
    face: np.ndarray
    barycentric: np.ndarray
    feature: np.ndarray


@dataclass(frozen=True, eq=False)
class _MeshIndex:
    """Acceleration and sign data of one mesh, built once (see :func:`_mesh_index`)."""

    vertices: np.ndarray  # (V, 3)
    faces: np.ndarray  # (F, 3)
    centroid_tree: cKDTree
    vertex_tree: cKDTree
    max_radius: float  # largest centroid-to-corner distance of any face
    face_radius: np.ndarray  # (F,) centroid-to-farthest-corner distance per face
    face_normals: np.ndarray  # (F, 3) unit (zero for degenerate faces)
    vertex_normals: np.ndarray  # (V, 3) angle-weighted pseudo-normals
    edge_normals: np.ndarray  # (F, 3, 3) pseudo-normal of edge ab, bc, ca of each face


def _build_index(v: np.ndarray, f: np.ndarray, mates: np.ndarray | None = None) -> _MeshIndex:
    """The index of mesh (v, f). mates: optional (F, 3) int64, the face across edge ab, bc, ca of
    each face, for a closed mesh whose adjacency is known (a posed hand, rebuilt every frame):
    it skips finding the edges again."""
    tri = v[f]
    cen = tri.mean(1)
    face_radius = np.linalg.norm(tri - cen[:, None], axis=-1).max(1)
    radius = float(face_radius.max())
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    fn = np.divide(n, ln, out=np.zeros_like(n), where=ln > 0)
    # angle-weighted vertex pseudo-normals; the per-frame hand path sums with bincount (faster
    # than np.add.at, same values to ~1e-15; each path keeps its own bytes)
    vn = np.zeros_like(v)
    for k in range(3):
        e1 = tri[:, (k + 1) % 3] - tri[:, k]
        e2 = tri[:, (k + 2) % 3] - tri[:, k]
        cos = (e1 * e2).sum(1) / np.maximum(np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1), 1e-300)
        w = fn * np.arccos(np.clip(cos, -1, 1))[:, None]
        if mates is None:
            np.add.at(vn, f[:, k], w)
        else:
            for c in range(3):
                vn[:, c] += np.bincount(f[:, k], weights=w[:, c], minlength=len(v))
    # edge pseudo-normals: the sum of the two incident face normals
    if mates is not None:
        en = fn[:, None, :] + fn[mates]
    else:
        e = np.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=1).reshape(-1, 2)
        key = np.sort(e, axis=1)
        _, inv = np.unique(key, axis=0, return_inverse=True)
        acc = np.zeros((inv.max() + 1, 3))
        np.add.at(acc, inv, np.repeat(fn, 3, axis=0))
        en = acc[inv].reshape(-1, 3, 3)
    return _MeshIndex(v, f, cKDTree(cen), cKDTree(v), radius, face_radius, fn, vn, en)


#: Mesh indices by content hash (a few objects per process; oldest dropped first).
_INDEX_CACHE: dict[str, _MeshIndex] = {}
_INDEX_CACHE_SIZE = 32


def _mesh_digest(v: np.ndarray, f: np.ndarray) -> str:
    """Hex digest of a mesh's vertex (float64) and face (int64) bytes."""
    h = hashlib.blake2b(np.ascontiguousarray(v, dtype="<f8").tobytes(), digest_size=16)
    h.update(np.ascontiguousarray(f, dtype="<i8").tobytes())
    return h.hexdigest()


def _mesh_index(vertices, faces) -> _MeshIndex:
    """The acceleration structure of a mesh, cached on a hash of its bytes."""
    v, f = _as_mesh(vertices, faces)
    key = _mesh_digest(v, f)
    if key not in _INDEX_CACHE:
        if len(_INDEX_CACHE) >= _INDEX_CACHE_SIZE:
            _INDEX_CACHE.pop(next(iter(_INDEX_CACHE)))
        _INDEX_CACHE[key] = _build_index(v.copy(), f.copy())
    return _INDEX_CACHE[key]


def _pair_distances(ix: _MeshIndex, p, ci, pairs, d, bary, feat) -> None:
    """Fill d, bary, feat (n, k, ...) at pairs (rows, cols): point p[row] to face ci[row, col]."""
    rows, cols = pairs
    if len(rows) == 0:
        return
    tri = ix.vertices[ix.faces[ci[rows, cols]]]  # (m, 3, 3)
    q = p[rows]
    b, f = _closest_on_triangles(q, tri[:, 0], tri[:, 1], tri[:, 2])
    cp = np.einsum("mj,mjc->mc", b, tri)
    d[rows, cols] = np.sqrt(((cp - q) ** 2).sum(-1))
    bary[rows, cols], feat[rows, cols] = b, f


def _closest(ix: _MeshIndex, p: np.ndarray, exact_within: float = math.inf) -> ClosestPoints:
    """Closest points using the k-d tree over face centroids.

    A face f can beat the current best distance d only if its centroid lies
    within ``d + max_radius`` of the point; the k nearest centroids are
    examined and k grows until the k-th lies beyond that bound (or k = F).
    Points found farther than ``exact_within`` stop after the first round
    (:data:`GRID_CANDIDATES` faces): the grid fill is exact near the surface
    and within a hair of exact far from it, at a fraction of the cost.
    """
    exact = math.isinf(exact_within)
    F = len(ix.faces)
    N = len(p)
    # upper bound on the distance: a vertex is on the surface (only the exact search needs it)
    best_d = ix.vertex_tree.query(p)[0] if exact else np.full(N, np.inf)
    out_face = np.zeros(N, dtype=np.int64)
    out_bary = np.zeros((N, 3))
    out_feat = np.zeros(N, dtype=np.int8)
    out_d = np.full(N, np.inf)
    todo = np.arange(N)
    k = min(CANDIDATES if exact else GRID_CANDIDATES, F)
    while len(todo):
        cd, ci = ix.centroid_tree.query(p[todo], k=k)
        cd, ci = cd.reshape(len(todo), k), ci.reshape(len(todo), k)
        n = len(todo)
        d = np.full((n, k), np.inf)
        bary = np.zeros((n, k, 3))
        feat = np.zeros((n, k), dtype=np.int8)
        # the nearest few first; then only faces whose lower bound |p - c_f| - r_f beats them
        k0 = min(PRUNE_FIRST, k)
        rows = np.repeat(np.arange(n), k0), np.tile(np.arange(k0), n)
        _pair_distances(ix, p[todo], ci, rows, d, bary, feat)
        if k > k0:
            ub = d[:, :k0].min(1)
            rest = (cd[:, k0:] - ix.face_radius[ci[:, k0:]]) < ub[:, None]
            r_, c_ = np.nonzero(rest)
            _pair_distances(ix, p[todo], ci, (r_, c_ + k0), d, bary, feat)
        j = np.argmin(d, axis=1)
        r = np.arange(len(todo))
        dmin = d[r, j]
        better = dmin < out_d[todo]
        sel = todo[better]
        out_d[sel], out_face[sel] = dmin[better], ci[r, j][better]
        out_bary[sel], out_feat[sel] = bary[r, j][better], feat[r, j][better]
        bound = np.minimum(best_d[todo], out_d[todo]) + ix.max_radius
        done = (cd[:, -1] >= bound) | (k >= F) | (out_d[todo] > exact_within)
        todo = todo[~done]
        k = min(4 * k, F)
    pts = np.einsum("nj,njc->nc", out_bary, ix.vertices[ix.faces[out_face]])
    return ClosestPoints(pts, out_d, out_face, out_bary, out_feat)


def closest_points(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> ClosestPoints:
    """Exact closest point on a triangle mesh for each query point.

    vertices: (V, 3) float64 metres; faces: (F, 3) int64; points: (N, 3)
    float64 metres. Returns :class:`ClosestPoints` (points, unsigned distance,
    face id, barycentric coordinates, feature). Exact: only triangles that
    cannot be closest are skipped (k-d tree with a rigorous bound). The mesh's
    index is cached on its bytes, so repeated calls on one object are cheap.
    """
    ix = _mesh_index(vertices, faces)
    p = _as_points(points)
    parts = [_closest(ix, p[s : s + POINT_CHUNK]) for s in range(0, len(p), POINT_CHUNK)]
    if not parts:
        return ClosestPoints(np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int64), np.zeros((0, 3)),
                             np.zeros(0, np.int8))
    return ClosestPoints(*(np.concatenate(x) for x in zip(*parts)))


def _pseudo_normals(ix: _MeshIndex, cp: ClosestPoints) -> np.ndarray:
    """(N, 3) pseudo-normal of the closest feature (face, edge or vertex)."""
    n = ix.face_normals[cp.face].copy()
    vert = (cp.feature >= 1) & (cp.feature <= 3)
    n[vert] = ix.vertex_normals[ix.faces[cp.face[vert], cp.feature[vert] - 1]]
    edge = cp.feature >= 4
    n[edge] = ix.edge_normals[cp.face[edge], cp.feature[edge] - 4]
    return n


def signed_distance(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray,
                    exact_within: float = math.inf) -> np.ndarray:
    """Exact signed distance, fast: :func:`closest_points` plus pseudo-normal sign.

    vertices: (V, 3) float64 metres; faces: (F, 3) int64, a closed outward-wound
    mesh; points: (N, 3) float64 metres. Returns (N,) float64 metres, positive
    outside, negative inside. Agrees with :func:`exact_signed_distance` on
    closed meshes (the pseudo-normal sign test is exact there). Points
    farther than ``exact_within`` (metres) look at the :data:`GRID_CANDIDATES`
    nearest faces only (fast; possibly a hair high), as the grid fill does.
    """
    ix = _mesh_index(vertices, faces)
    p = _as_points(points)
    parts = [_closest(ix, p[s : s + POINT_CHUNK], exact_within) for s in range(0, len(p), POINT_CHUNK)]
    cp = ClosestPoints(*(np.concatenate(x) for x in zip(*parts))) if parts else closest_points(ix.vertices, ix.faces, p)
    n = _pseudo_normals(ix, cp)
    inside = ((p - cp.points) * n).sum(1) < 0
    return np.where(inside, -cp.distance, cp.distance)


# ----------------------------------------------------------------------------
# The grid
# ----------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _Level:
    """One lattice of an :class:`ObjectSDF`: nodes ``origin + spacing * (i, j, k)``.

    keys: (M,) int64 sorted linear node ids ``i + nx (j + ny k)`` of the nodes
    stored (all of them on the dense level); values: (M,) float64 metres.
    """

    spacing: float
    band: float
    shape: tuple[int, int, int]
    keys: np.ndarray
    values: np.ndarray


class ObjectSDF:
    """Sparse multi-resolution signed-distance grid of one object, in its frame.

    Holds, per level (coarse to fine, see :data:`DEFAULT_LEVELS`), the sorted
    ids and signed distances (metres, positive outside) of its lattice
    nodes, sharing one origin; the dense coarse level covers the padded
    bounding box ``[lo, hi]``. It also keeps the mesh for exact refinement.
    Build it with :meth:`build` (or the cached :func:`object_sdf`); query it
    with :meth:`query` (torch, differentiable) or :meth:`query_numpy`.

    A query point takes the finest level whose eight cell corners are all
    stored; beyond the box it gets ``sdf(clamped) + |p - clamped|`` (a
    conservative upper bound that still points the gradient at the object).
    """

    def __init__(self, name: str, vertices: np.ndarray, faces: np.ndarray, origin: np.ndarray,
                 levels: tuple[_Level, ...]):
        self.name = name
        self.vertices, self.faces = vertices, faces
        self.origin = np.asarray(origin, dtype=np.float64)
        self.levels = levels
        top = levels[0]
        self.lo = self.origin
        self.hi = self.origin + top.spacing * (np.array(top.shape) - 1)
        self._torch: dict = {}

    # -- construction -------------------------------------------------------
    @classmethod
    def build(cls, obj, spacing: float | None = None, padding: float = DEFAULT_PADDING,
              levels: tuple[tuple[float, float], ...] | None = None) -> "ObjectSDF":
        """Fill the grid of ``obj`` (an ObjectModel, or anything with
        ``vertices`` (V, 3) float64 metres, ``faces`` (F, 3) int64 and ``name``).

        spacing: finest spacing, metres (default 1 mm); the default levels are
        scaled by ``spacing / 0.001``. padding: metres of dense coarse lattice
        around the bounding box. levels: explicit ((spacing, band), ...)
        coarse to fine; every spacing must divide the first (an integer
        ratio). Node values are signed distances to the GRID_CANDIDATES
        nearest faces (equal to the exact ones near the surface); a finer
        level stores every node within ``band + spacing * sqrt(3)`` of the
        surface (found with a rigorous Lipschitz bound from the level above),
        so every cell that touches the band has all its corners.
        Deterministic: the same mesh and levels give byte-identical arrays.
        """
        v, f = _as_mesh(obj.vertices, obj.faces)
        if levels is None:
            s = 1.0 if spacing is None else spacing / DEFAULT_LEVELS[-1][0]
            levels = tuple((h * s, b * s if math.isfinite(b) else b) for h, b in DEFAULT_LEVELS)
        elif spacing is not None:
            raise ValueError("give either spacing or levels, not both")
        if not levels or any(not (h > 0) or not (b > 0) for h, b in levels):
            raise ValueError(f"levels must be ((spacing, band), ...) with positive metres, got {levels!r}")
        H = levels[0][0]
        ratios = [H / h for h, _ in levels]
        if any(abs(r - round(r)) > 1e-9 or round(r) < 1 for r in ratios):
            raise ValueError(f"every level spacing must divide the coarsest {H}; got {[h for h, _ in levels]}")
        lo = np.floor((v.min(0) - padding) / H) * H
        hi = np.ceil((v.max(0) + padding) / H) * H
        ix = _mesh_index(v, f)
        built: list[_Level] = []
        # dense coarse level
        shape0 = tuple(int(round(x)) + 1 for x in (hi - lo) / H)
        keys = np.arange(int(np.prod(shape0)), dtype=np.int64)
        values = _signed(ix, lo + H * _unravel(keys, shape0))
        built.append(_Level(H, math.inf, shape0, keys, values))
        for h, band in levels[1:]:
            r = int(round(H / h))
            shape = tuple((n - 1) * r + 1 for n in shape0)
            keys = _band_candidates(built[-1], shape, h, band)
            vals = _signed(ix, lo + h * _unravel(keys, shape))
            keep = np.abs(vals) <= band + h * math.sqrt(3)
            built.append(_Level(h, band, shape, keys[keep], vals[keep]))
        return cls(getattr(obj, "name", "mesh"), v, f, lo, tuple(built))

    # -- bytes on disk -----------------------------------------------------
    def to_bytes(self) -> bytes:
        """The grid as deterministic bytes: magic, a JSON header (sorted keys),
        then each level's keys (int64) and values (float64), little-endian."""
        header = {
            "version": CACHE_VERSION,
            "name": self.name,
            "origin": [float(x) for x in self.origin],
            "levels": [{"spacing": lv.spacing, "band": lv.band if math.isfinite(lv.band) else None,
                        "shape": list(lv.shape), "nodes": len(lv.keys)} for lv in self.levels],
            "mesh": _mesh_digest(self.vertices, self.faces),
        }
        head = json.dumps(header, sort_keys=True).encode()
        parts = [_MAGIC, len(head).to_bytes(8, "little"), head]
        for lv in self.levels:
            parts += [lv.keys.astype("<i8").tobytes(), lv.values.astype("<f8").tobytes()]
        return b"".join(parts)

    @classmethod
    def from_bytes(cls, data: bytes, obj) -> "ObjectSDF":
        """Read :meth:`to_bytes` output back for ``obj`` (whose mesh it must be
        built from; ValueError otherwise, or for another format version)."""
        if data[: len(_MAGIC)] != _MAGIC:
            raise ValueError("not a grabdata SDF file (bad magic); rebuild it with ObjectSDF.build")
        n = int.from_bytes(data[len(_MAGIC) : len(_MAGIC) + 8], "little")
        at = len(_MAGIC) + 8
        header = json.loads(data[at : at + n])
        at += n
        if header["version"] != CACHE_VERSION:
            raise ValueError(f"SDF file has format version {header['version']}, this grabdata reads "
                             f"{CACHE_VERSION}; delete it and it is rebuilt")
        v, f = _as_mesh(obj.vertices, obj.faces)
        if header["mesh"] != _mesh_digest(v, f):
            raise ValueError(f"SDF file was built from another mesh than {getattr(obj, 'name', 'this one')!r}")
        levels = []
        for lv in header["levels"]:
            m = lv["nodes"]
            keys = np.frombuffer(data, "<i8", m, at).astype(np.int64)
            at += 8 * m
            values = np.frombuffer(data, "<f8", m, at).astype(np.float64)
            at += 8 * m
            band = math.inf if lv["band"] is None else lv["band"]
            levels.append(_Level(lv["spacing"], band, tuple(lv["shape"]), keys, values))
        return cls(header["name"], v, f, np.array(header["origin"]), tuple(levels))

    # -- queries ----------------------------------------------------------
    def _tensors(self, dtype: torch.dtype, device) -> list:
        """Per level: (nodes,) int32 slot of each lattice node (-1 absent), (M + 1,) values."""
        key = (dtype, str(device))
        if key not in self._torch:
            tensors = []
            for lv in self.levels:
                slots = torch.full((int(np.prod(lv.shape)),), -1, dtype=torch.int32)
                slots[torch.as_tensor(lv.keys)] = torch.arange(len(lv.keys), dtype=torch.int32)
                vals = torch.as_tensor(np.append(lv.values, 0.0), dtype=dtype)
                tensors.append((slots.to(device), vals.to(device)))
            self._torch[key] = tensors
        return self._torch[key]

    def query(self, points: torch.Tensor, refine: bool = False,
              refine_band: float = DEFAULT_REFINE_BAND) -> torch.Tensor:
        """Signed distance at points by trilinear interpolation (autograd-differentiable).

        points: (..., 3) float32 or float64 tensor, metres, object frame.
        Returns (...,) same dtype, metres, positive outside. refine: replace
        the value of points within ``refine_band`` of the surface by the exact
        distance (:func:`signed_distance`, numpy) while keeping the grid's
        gradient (``exact + grid - grid.detach()``).
        """
        if not isinstance(points, torch.Tensor) or points.shape[-1:] != (3,):
            got = tuple(points.shape) if isinstance(points, torch.Tensor) else type(points).__name__
            raise ValueError(f"points must be a torch.Tensor of shape (..., 3), got {got}")
        if points.dtype not in (torch.float32, torch.float64):
            raise ValueError(f"points must be float32 or float64, got {points.dtype}")
        shape = points.shape[:-1]
        p = points.reshape(-1, 3)
        dt, dev = p.dtype, p.device
        lo = torch.as_tensor(self.lo, dtype=dt, device=dev)
        hi = torch.as_tensor(self.hi, dtype=dt, device=dev)
        pc = torch.minimum(torch.maximum(p, lo), hi)
        outside = torch.linalg.vector_norm(p - pc, dim=-1)
        value = None
        for lv, (slots, vals) in zip(self.levels, self._tensors(dt, dev)):
            v, ok = _trilinear(pc, lo, lv, slots, vals)
            value = v if value is None else torch.where(ok, v, value)
        value = value + outside
        if refine and len(p):
            with torch.no_grad():
                near = (value.abs() < refine_band).cpu().numpy()
            if near.any():
                exact = np.zeros(len(p))
                pn = p.detach().cpu().numpy()[near].astype(np.float64)
                exact[near] = signed_distance(self.vertices, self.faces, pn)
                ex = torch.as_tensor(exact, dtype=dt, device=dev)
                m = torch.as_tensor(near, device=dev)
                value = torch.where(m, ex + value - value.detach(), value)
        return value.reshape(shape)

    def query_numpy(self, points: np.ndarray, refine: bool = False) -> np.ndarray:
        """:meth:`query` on (N, 3) float metres as numpy; returns (N,) float64 metres."""
        p = np.asarray(points, dtype=np.float64)
        if p.shape[-1:] != (3,):
            raise ValueError(f"points must be (..., 3), got {p.shape}")
        with torch.no_grad():
            return self.query(torch.from_numpy(np.ascontiguousarray(p)), refine=refine).numpy()

    @property
    def num_nodes(self) -> tuple[int, ...]:
        """Stored nodes per level, coarse to fine."""
        return tuple(len(lv.keys) for lv in self.levels)

    def __repr__(self) -> str:
        lv = ", ".join(f"{l.spacing * 1e3:g} mm: {len(l.keys)}" for l in self.levels)
        return f"ObjectSDF({self.name!r}, nodes per level {{{lv}}})"


def _unravel(keys: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """(M, 3) float64 lattice indices of linear node ids ``i + nx (j + ny k)``."""
    nx, ny, _ = shape
    return np.stack([keys % nx, (keys // nx) % ny, keys // (nx * ny)], axis=1).astype(np.float64)


def _signed(ix: _MeshIndex, p: np.ndarray) -> np.ndarray:
    return signed_distance(ix.vertices, ix.faces, p, exact_within=GRID_EXACT_WITHIN)


def complete_cells(level: _Level) -> tuple[np.ndarray, np.ndarray]:
    """The level's stored cells: (C, 3) int64 lower corners of the cells whose
    eight corners are all stored, and (C,) float64 the smallest ``|value|`` at
    their corners (the cell's distance to the surface is at least that minus
    its diagonal)."""
    nx, ny, nz = level.shape
    stored = level.keys
    idx = _unravel(stored, level.shape).astype(np.int64)
    corner = idx[(idx[:, 0] < nx - 1) & (idx[:, 1] < ny - 1) & (idx[:, 2] < nz - 1)]
    dmin = np.full(len(corner), np.inf)
    complete = np.ones(len(corner), dtype=bool)
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                c = corner + (dx, dy, dz)
                k = c[:, 0] + nx * (c[:, 1] + ny * c[:, 2])
                pos = np.clip(np.searchsorted(stored, k), 0, len(stored) - 1)
                hit = stored[pos] == k
                complete &= hit
                dmin = np.minimum(dmin, np.where(hit, np.abs(level.values[pos]), np.inf))
    return corner[complete], dmin[complete]


def _band_candidates(parent: _Level, shape: tuple[int, int, int], h: float, band: float) -> np.ndarray:
    """Sorted ids of the fine nodes in every parent cell that may hold a point
    within ``band + h sqrt(3)`` of the surface (distance is 1-Lipschitz, so a
    cell whose corners are all farther than that plus its diagonal is skipped)."""
    H = parent.spacing
    r = int(round(H / h))
    pnx, pny, _ = parent.shape
    stored = parent.keys
    corner, dmin = complete_cells(parent)
    need = dmin <= band + h * math.sqrt(3) + H * math.sqrt(3)
    cells = corner[need]
    off = np.stack(np.meshgrid(*(np.arange(r + 1),) * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    fine = (cells[:, None] * r + off[None]).reshape(-1, 3)
    nx, ny, _ = shape
    keys = np.unique(fine[:, 0] + nx * (fine[:, 1] + ny * fine[:, 2]))
    # per node: the parent's trilinear estimate e and its error bound
    # sum_i w_i |x - x_i| (distance is 1-Lipschitz); drop nodes that cannot be in the band
    idx = _unravel(keys, shape).astype(np.int64)
    cell = np.minimum(idx // r, np.array(parent.shape) - 2)
    t = (idx - cell * r) / r
    est = np.zeros(len(keys))
    bound = np.zeros(len(keys))
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                c = cell + (dx, dy, dz)
                k = c[:, 0] + pnx * (c[:, 1] + pny * c[:, 2])
                pos = np.clip(np.searchsorted(stored, k), 0, len(stored) - 1)
                delta = t - (dx, dy, dz)
                w = np.prod(np.where((dx, dy, dz), t, 1 - t), axis=1)
                est += w * parent.values[pos]
                bound += w * H * np.linalg.norm(delta, axis=1)
    return keys[np.abs(est) - bound <= band + h * math.sqrt(3)]


_CORNERS = torch.tensor([[dx, dy, dz] for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)])


def _trilinear(pc: torch.Tensor, lo: torch.Tensor, lv: _Level, slots: torch.Tensor, vals: torch.Tensor):
    """Trilinear value (N,) at points pc (N, 3) inside the box from one level,
    and (N,) bool: whether all eight corners are stored there.

    slots: (nx ny nz,) int32, each lattice node's index into vals, -1 where
    the node is not stored; vals: (M + 1,) values, the last one a zero pad.
    """
    nx, ny, nz = lv.shape
    u = (pc - lo) / lv.spacing
    limit = torch.tensor([nx - 2, ny - 2, nz - 2], device=pc.device)
    i0 = torch.minimum(torch.floor(u.detach()).long().clamp(min=0), limit)
    t = u - i0.to(u.dtype)  # (N, 3) in [0, 1]
    c = i0[:, None, :] + _CORNERS.to(pc.device)  # (N, 8, 3)
    slot = slots[c[..., 0] + nx * (c[..., 1] + ny * c[..., 2])]  # (N, 8)
    ok = (slot >= 0).all(1)
    corner_vals = vals[slot]  # -1 reads the zero pad
    cw = _CORNERS.to(pc.device, pc.dtype)
    w = (cw * t[:, None, :] + (1 - cw) * (1 - t[:, None, :])).prod(-1)  # (N, 8)
    return (w * corner_vals).sum(1), ok


@functools.lru_cache(maxsize=64)
def object_sdf(obj, levels: tuple[tuple[float, float], ...] = DEFAULT_LEVELS) -> ObjectSDF:
    """The :class:`ObjectSDF` of ``obj`` (an ObjectModel) with these levels,
    built once per object instance and kept in memory (catalog objects are
    themselves cached, so this is once per name and levels per process).

    Where the environment variable ``GRABDATA_SDF_CACHE`` names a folder, the
    grid is also kept there, as ``<name>-<digest>.sdf`` (the digest covers
    the mesh, the levels and the format version), written atomically, so
    worker processes and later runs load it instead of building it again.
    """
    folder = os.environ.get(CACHE_ENV)
    if not folder:
        return ObjectSDF.build(obj, levels=levels)
    v, f = _as_mesh(obj.vertices, obj.faces)
    spec = json.dumps([CACHE_VERSION, GRID_CANDIDATES, DEFAULT_PADDING,
                       [[h, b if math.isfinite(b) else None] for h, b in levels]]).encode()
    digest = hashlib.blake2b(_mesh_digest(v, f).encode() + spec, digest_size=8).hexdigest()
    path = Path(folder) / f"{getattr(obj, 'name', 'mesh')}-{digest}.sdf"
    if path.is_file():
        try:
            return ObjectSDF.from_bytes(path.read_bytes(), obj)
        except (ValueError, KeyError, json.JSONDecodeError):
            pass  # a stale or damaged file: rebuild and replace it
    sdf = ObjectSDF.build(obj, levels=levels)
    from grabdata.io.atomic import atomic_write_bytes

    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, sdf.to_bytes())
    return sdf
