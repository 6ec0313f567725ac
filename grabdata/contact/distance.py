"""Signed distances between a posed hand and a rigid object, per frame, in both directions.

Two quantities, both in metres and both **positive outside, negative inside**
(the convention of :mod:`grabdata.objects.sdf`):

* hand → object: the signed distance of every hand vertex to the object's
  surface. The hand vertices are moved into the object's frame
  (``x_obj = Rᵀ (x_world − t)``, the inverse of object_pose's
  ``x_world = R x_obj + t``) and looked up in the object's grid SDF
  (:func:`grabdata.objects.sdf.object_sdf`, built once per object); vertices
  inside the contact band get the exact distance (``query(refine=True)``).
  A hand vertex's penetration depth is ``-d`` where ``d < 0``.
* object → hand: the signed distance of every object vertex to the posed
  hand's surface (the hand is not rigid, so no grid: exact point-to-mesh per
  frame), with the closest hand face and its barycentric weights (the S.4
  correspondences) and the nearest hand vertex. Only the (object vertex,
  hand face) pairs that can lie within the band are measured; they are found
  rigorously from the hand faces the grid already places near the object (a
  k-d tree over the object's vertices, built once, joined with one over
  those faces). The rest report ``+inf``.

``exact=True`` in either function replaces everything by the slow, obvious
reference (brute force over every triangle, sign by winding number), for
tests and ``--exact``.

Shapes: B frames, V hand vertices, F hand faces, N object vertices.
"""

from __future__ import annotations

import functools
import hashlib
from typing import NamedTuple

import numpy as np
import torch
from scipy.spatial import cKDTree

from grabdata.objects import sdf as _sdf
from grabdata.objects.sdf import ObjectSDF, exact_signed_distance, winding_number

__all__ = [
    "CONTACT_BAND",
    "GRID_MARGIN",
    "SurfaceDistance",
    "to_object_frame",
    "hand_to_object",
    "object_to_hand",
]

#: Band (metres) inside which distances are exact on the fast path. Contact
#: thresholds (:mod:`grabdata.contact.labels`, 4.5 mm) live well inside it;
#: GRAB's penetrations stay under 5.8 mm in 99.9 % of "use" frames (S.5).
CONTACT_BAND = 0.010
#: Bound (metres) on how far the grid SDF may read above the true distance,
#: outside its refine band and inside its box: trilinear interpolation of a
#: 1-Lipschitz field errs by at most the half cell diagonal (sqrt(3)/2 x 4 mm
#: = 3.5 mm on the coarse level), plus 0.5 mm for far nodes, whose values come
#: from the 24 nearest faces (a hair high; objects/sdf.py). Beyond the box the
#: grid reads ``sdf(clamped) + |p - clamped|``, which can exceed the true value
#: by up to twice the distance to the box; that slack is added per point.
#: Used only to widen the object → hand prefilter, which stays rigorous.
GRID_MARGIN = 0.004
#: Face-size classes of the object → hand k-d tree joins (each joins at its
#: own largest face radius; more classes, fewer wasted pairs, more calls).
_RADIUS_CLASSES = 2
#: Object vertices processed at once by the brute-force reference.
_EXACT_POINTS = 256


def to_object_frame(points: np.ndarray, rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """World points into the object's frame, per frame.

    points: (B, P, 3) float metres, world. rotation: (B, 3, 3) float, the
    object's rotation matrix (object → world); translation: (B, 3) float
    metres. Returns (B, P, 3) float64 metres, ``Rᵀ (x − t)``.
    """
    p = np.asarray(points, dtype=np.float64)
    R = np.asarray(rotation, dtype=np.float64)
    t = np.asarray(translation, dtype=np.float64)
    B = p.shape[0] if p.ndim == 3 else -1
    if p.ndim != 3 or p.shape[2] != 3 or R.shape != (B, 3, 3) or t.shape != (B, 3):
        raise ValueError(f"points must be (B, P, 3), rotation (B, 3, 3), translation (B, 3); got {p.shape}, {R.shape}, {t.shape}")
    return np.einsum("bji,bpj->bpi", R, p - t[:, None, :])


def hand_to_object(object_sdf: ObjectSDF, points: np.ndarray, band: float = CONTACT_BAND, exact: bool = False,
                   inside_band: float | None = None) -> np.ndarray:
    """Signed distance of points (hand vertices) to the object's surface.

    object_sdf: the object's grid (:func:`grabdata.objects.sdf.object_sdf`).
    points: (B, V, 3) float metres, **object frame** (see :func:`to_object_frame`).
    band: metres; where the grid reads within it the value is the exact
    distance, elsewhere the grid's interpolation (sign right, magnitude off
    by up to :data:`GRID_MARGIN` far from the surface). inside_band: metres
    (default ``band``), exact also where the grid reads between
    ``-inside_band`` and ``-band`` (penetration depths; the contact stage
    needs them deeper than its outside band). exact: brute force for every
    point instead (slow reference).
    Returns (B, V) float64 metres, positive outside the object.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 3 or p.shape[2] != 3:
        raise ValueError(f"points must be (B, V, 3), got {p.shape}")
    flat = np.ascontiguousarray(p.reshape(-1, 3))
    inside_band = band if inside_band is None else float(inside_band)
    if exact:
        d = exact_signed_distance(object_sdf.vertices, object_sdf.faces, flat) if len(flat) else np.zeros(0)
    else:
        with torch.no_grad():
            d = object_sdf.query(torch.from_numpy(flat), refine=True, refine_band=band).numpy()
        deep = (d <= -band) & (d > -inside_band)  # penetrating deeper than band: exact down to inside_band
        if deep.any():
            d = d.copy()
            d[deep] = _sdf.signed_distance(object_sdf.vertices, object_sdf.faces, flat[deep])
    return d.reshape(p.shape[:2])


class SurfaceDistance(NamedTuple):
    """Object vertices against the posed hand's surface, from :func:`object_to_hand`.

    distance: (B, N) float64 metres, signed (negative inside the hand); +inf
    where the vertex is at least ``band`` away (not computed on the fast path).
    face: (B, N) int64, the hand face holding the closest point, -1 where
    +inf. barycentric: (B, N, 3) float64, that point's weights on the face's
    vertices (zeros where +inf). vertex: (B, N) int64, the nearest hand vertex
    (the one whose part labels the contact), -1 where +inf.
    """

    distance: np.ndarray
    face: np.ndarray
    barycentric: np.ndarray
    vertex: np.ndarray


@functools.lru_cache(maxsize=8)
def _edge_mates(key: bytes, faces_bytes: bytes, F: int) -> np.ndarray:
    """(F, 3) int64: the face across edge ab, bc, ca of each face (itself on a border)."""
    f = np.frombuffer(faces_bytes, dtype=np.int64).reshape(F, 3)
    e = np.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=1).reshape(-1, 2)
    _, inv = np.unique(np.sort(e, axis=1), axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    order = np.argsort(inv, kind="stable")
    mate = np.arange(3 * F)
    # each undirected edge holds two half-edges (closed manifold): swap them
    srt = inv[order]
    pair = np.flatnonzero(srt[1:] == srt[:-1])
    a, b = order[pair], order[pair + 1]
    mate[a], mate[b] = b, a
    return (mate // 3).reshape(F, 3)


def _hand_index(vertices: np.ndarray, faces: np.ndarray, mates: np.ndarray) -> "_sdf._MeshIndex":
    """The closest-point index of one posed hand (built per frame; no cache; adjacency from :func:`_edge_mates`)."""
    return _sdf._build_index(vertices, faces, mates)


@functools.lru_cache(maxsize=16)
def _object_tree(key: bytes, vertices_bytes: bytes) -> cKDTree:
    return cKDTree(np.frombuffer(vertices_bytes, dtype=np.float64).reshape(-1, 3))


def _digest(a: np.ndarray) -> bytes:
    return hashlib.blake2b(a.tobytes(), digest_size=16).digest()


def _brute_closest(tri: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact closest point on triangles ``tri`` (F, 3, 3) to points p (N, 3), brute force.

    Returns distance (N,) float64, face (N,) int64, barycentric (N, 3) float64.
    """
    F = len(tri)
    dist = np.empty(len(p))
    face = np.empty(len(p), dtype=np.int64)
    bary = np.empty((len(p), 3))
    for s in range(0, len(p), _EXACT_POINTS):
        q = p[s : s + _EXACT_POINTS]
        n = len(q)
        qq = np.repeat(q, F, axis=0)
        t = np.tile(tri, (n, 1, 1))
        b, _ = _sdf._closest_on_triangles(qq, t[:, 0], t[:, 1], t[:, 2])
        cp = np.einsum("mk,mkc->mc", b, t)
        d = np.sqrt(((cp - qq) ** 2).sum(-1)).reshape(n, F)
        j = d.argmin(1)
        r = np.arange(n)
        dist[s : s + n], face[s : s + n] = d[r, j], j
        bary[s : s + n] = b.reshape(n, F, 3)[r, j]
    return dist, face, bary


def _closest_pairs(ix, faces: np.ndarray, tree: cKDTree, ov: np.ndarray, band: float):
    """Exact closest hand-surface point of every object vertex closer than ``band`` to the hand.

    faces: (m,) int64, the hand faces that may come within ``band`` of the
    object (the caller's prefilter). A face f can hold a point within ``u``
    of vertex o only if ``|o - c_f| - r_f <= u`` (c_f its centroid, r_f its
    radius), for ``u = band`` and for ``u =`` the distance from o to its
    nearest hand vertex (a point of the surface). One k-d tree join of the
    faces' centroids with the object's vertices gives the pairs under the
    first bound, the second prunes them, and the rest are measured exactly
    (Ericson). Returns vertex ids (k,) int64 and, for them, distance (k,)
    float64 (< band), face (k,) int64, barycentric (k, 3), feature (k,) int8
    and nearest hand vertex (k,) int64. The joins run per face-size class
    (:data:`_RADIUS_CLASSES`, split at radius quantiles), and the distance to each face's
    bounding box, a tighter lower bound than the sphere's, prunes again.
    """
    empty = (np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, np.int8), np.zeros(0, np.int64))
    rf = ix.face_radius[faces]
    tri = ix.vertices[ix.faces[faces]]  # (m, 3, 3)
    cen, lo, hi = tri.mean(1), tri.min(1), tri.max(1)
    # one k-d tree join per face-size class: the join radius band + r_f stays tight
    fi_, o_ = [], []
    edges = np.quantile(rf, np.linspace(0, 1, _RADIUS_CLASSES + 1)[1:-1])
    cls = np.searchsorted(edges, rf)
    for c in range(_RADIUS_CLASSES):
        sel = cls == c
        if not sel.any():
            continue
        pairs = cKDTree(cen[sel]).sparse_distance_matrix(tree, band + float(rf[sel].max()), output_type="ndarray")
        k = np.flatnonzero(sel)[pairs["i"]]
        ok = pairs["v"] - rf[k] <= band
        fi_.append(k[ok])
        o_.append(pairs["j"][ok].astype(np.int64))
    k, o = np.concatenate(fi_), np.concatenate(o_)
    if len(o) == 0:
        return empty
    # a tighter lower bound: the distance to the face's bounding box
    p = ov[o]
    g = np.maximum(np.maximum(lo[k] - p, p - hi[k]), 0.0)
    lb = np.sqrt((g * g).sum(1))
    ok = lb <= band
    k, o, lb = k[ok], o[ok], lb[ok]
    if len(o) == 0:
        return empty
    fi = faces[k]
    verts, inv = np.unique(o, return_inverse=True)
    dv, vtx = ix.vertex_tree.query(ov[verts])
    ok = lb <= dv[inv]
    fi, o, inv = fi[ok], o[ok], inv[ok]
    tri = ix.vertices[ix.faces[fi]]
    w, feat = _sdf._closest_on_triangles(ov[o], tri[:, 0], tri[:, 1], tri[:, 2])
    d = np.sqrt(((np.einsum("mk,mkc->mc", w, tri) - ov[o]) ** 2).sum(-1))
    order = np.lexsort((fi, d, inv))  # per vertex: the nearest face, ties to the lowest face id
    first = order[np.r_[True, inv[order][1:] != inv[order][:-1]]]
    first = first[d[first] < band]
    k = inv[first]
    return verts[k], d[first], fi[first], w[first], feat[first], vtx[k]


def object_to_hand(hand_vertices: np.ndarray, hand_faces: np.ndarray, object_vertices: np.ndarray,
                   hand_sdf: np.ndarray | None = None, band: float = CONTACT_BAND, exact: bool = False) -> SurfaceDistance:
    """Signed distance of every object vertex to the posed hand's surface, per frame.

    hand_vertices: (B, V, 3) float metres, object frame. hand_faces: (F, 3)
    int, a closed outward-wound mesh (HandModel.faces). object_vertices:
    (N, 3) float metres, object frame (rigid, so one set for every frame).
    hand_sdf: (B, V) float metres from :func:`hand_to_object`, the
    prefilter (required on the fast path). band: metres; vertices at least
    this far from the hand report +inf. exact: brute force over every hand
    face for every object vertex, sign by winding number (slow reference;
    nothing is +inf).

    Prefilter (rigorous): a hand face can hold a point q within ``band`` of
    an object vertex o only if ``|sdf(q)| < band`` (o lies on the object's
    surface), and then, sdf being 1-Lipschitz, each corner i has ``|sdf| <=
    band + e_i`` (e_i the longest edge at that corner). Only those
    faces are joined with the object's vertices (:func:`_closest_pairs`:
    k-d trees, sphere, box and nearest-vertex bounds); the surviving pairs
    are measured exactly and signed by the pseudo-normal of the closest
    feature, as :func:`grabdata.objects.sdf.signed_distance` does.
    Returns a :class:`SurfaceDistance`.
    """
    hv = np.asarray(hand_vertices, dtype=np.float64)
    hf = np.ascontiguousarray(np.asarray(hand_faces), dtype=np.int64)
    ov = np.ascontiguousarray(np.asarray(object_vertices, dtype=np.float64))
    if hv.ndim != 3 or hv.shape[2] != 3:
        raise ValueError(f"hand_vertices must be (B, V, 3), got {hv.shape}")
    if hf.ndim != 2 or hf.shape[1] != 3:
        raise ValueError(f"hand_faces must be (F, 3), got {hf.shape}")
    if ov.ndim != 2 or ov.shape[1] != 3:
        raise ValueError(f"object_vertices must be (N, 3), got {ov.shape}")
    B, N = hv.shape[0], len(ov)
    dist = np.full((B, N), np.inf)
    face = np.full((B, N), -1, dtype=np.int64)
    bary = np.zeros((B, N, 3))
    vert = np.full((B, N), -1, dtype=np.int64)
    if exact:
        for b in range(B):
            d, f, w = _brute_closest(hv[b][hf], ov)
            inside = winding_number(hv[b], hf, ov) > _sdf.WINDING_INSIDE
            dist[b] = np.where(inside, -d, d)
            face[b], bary[b] = f, w
            vert[b] = cKDTree(hv[b]).query(ov)[1]
        return SurfaceDistance(dist, face, bary, vert)
    if hand_sdf is None:
        raise ValueError("object_to_hand needs hand_sdf (B, V) from hand_to_object on the fast path; pass it, or use exact=True")
    hs = np.asarray(hand_sdf, dtype=np.float64)
    if hs.shape != hv.shape[:2]:
        raise ValueError(f"hand_sdf must be {hv.shape[:2]} (B, V), got {hs.shape}")
    mates = _edge_mates(_digest(hf), hf.tobytes(), len(hf))
    tree = _object_tree(_digest(ov), ov.tobytes())
    lo, hi = ov.min(0), ov.max(0)
    for b in range(B):
        v = hv[b]
        ix = _hand_index(v, hf, mates)
        # faces that may hold a point within band of the object's surface. A
        # lower bound on |sdf| at each hand vertex: the grid may read high by
        # GRID_MARGIN, and by 2x the distance beyond the object's box (the
        # grid's box is larger still: this only widens); and the surface lies
        # inside the object's box, so the distance to the box bounds it too.
        box = np.linalg.norm(v - np.clip(v, lo, hi), axis=1)
        lower = np.maximum(np.abs(hs[b]) - (GRID_MARGIN + 2 * box), box)
        # sdf is 1-Lipschitz and a point q of the face is within e_i (the
        # longest edge at corner i) of every corner i: |sdf(q)| >= max_i (lower_i - e_i)
        tri = v[hf]
        e = np.linalg.norm(tri - tri[:, [1, 2, 0]], axis=2)  # edges ab, bc, ca
        reach = np.maximum(e, e[:, [2, 0, 1]])  # longest edge at a, b, c
        near = (lower[hf] - reach).max(1) <= band
        if not near.any():
            continue
        sel, d, f, w, feat, vtx = _closest_pairs(ix, np.flatnonzero(near), tree, ov, band)
        if len(sel) == 0:
            continue
        p = ov[sel]
        cp = _sdf.ClosestPoints(np.einsum("nj,njc->nc", w, v[hf[f]]), d, f, w, feat)
        inside = ((p - cp.points) * _sdf._pseudo_normals(ix, cp)).sum(1) < 0
        dist[b, sel] = np.where(inside, -d, d)
        face[b, sel], bary[b, sel], vert[b, sel] = f, w, vtx
    return SurfaceDistance(dist, face, bary, vert)
