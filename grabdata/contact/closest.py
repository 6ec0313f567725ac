"""Object vertices against a posed hand: exact closest points on a deforming mesh, within a band, over many frames.

The object -> hand direction of :mod:`grabdata.contact.distance`: every object
vertex (fixed, in the object's frame) against the posed hand's surface (a new
mesh every frame, so nothing is built per mesh but its topology). Only the
(frame, object vertex) pairs closer than ``band`` matter; for them the
closest hand point is exact, with its face, barycentric weights and feature,
and the pseudo-normal that signs it.

How it stays cheap without any per-frame index over the whole hand:

1. The caller's prefilter names, per frame, the hand faces that may come
   within ``band`` of the object (:func:`band_faces`, from the hand's grid
   distances).
2. One k-d tree join per face-size class (:data:`_CLASS_QUANTILES`), over a
   whole chunk of frames at once, pairs those faces' centroids with the
   object's vertices (whose tree is built once per object).
3. :func:`grabdata.contact.nearest.nearest_faces` keeps, per (frame, object
   vertex), only the faces that sphere, box, plane and edge-line bounds
   cannot rule out against the nearest paired centroid (a surface point) or
   the best face measured so far; a few faces per vertex are measured, and
   the answer is the one measuring every candidate gives (ties to the lowest
   face id).
4. Signs use pseudo-normals of the winning features only (:func:`pseudo_normals`:
   face, edge or vertex normals from the cached topology), summed in the
   order of :func:`grabdata.objects.sdf._build_index`.

Every step is one vectorised call over a chunk of frames (:data:`CHUNK_FRAMES`),
so the Python-level cost is per chunk, not per frame.

Shapes: B frames, V mesh vertices, F faces, N query points, k result rows.
"""

from __future__ import annotations

import functools
import hashlib
from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from grabdata.contact import nearest as _nearest

__all__ = ["CHUNK_FRAMES", "Topology", "topology", "point_tree", "band_faces", "InBand", "closest_in_band",
           "point_columns", "pseudo_normals"]

#: Frames measured at once: enough that the per-call overhead fades, few
#: enough that the candidate pairs (some 30-50 thousand per frame at a 5.5 mm
#: band, ~100 bytes each in flight) stay in tens of MB.
CHUNK_FRAMES = 8
#: Face-size classes of the k-d tree joins, split at these quantiles of the
#: face radius over a chunk's candidate faces; each class joins at its own
#: largest radius plus the band, so the few large faces do not widen the
#: join for the rest (finer splits cost more traversals than they save).
_CLASS_QUANTILES = (0.5, 0.8, 0.95, 0.99)
#: How the joins' k-d trees are built: sliding-midpoint splits, no node
#: shrinking (faster to build and, for these joins, to traverse; the pairs
#: found are the same either way).
_TREE = dict(balanced_tree=False, compact_nodes=False)


class Topology(NamedTuple):
    """Connectivity of a closed triangle mesh, from :func:`topology` (cached on the faces' bytes).

    faces: (F, 3) int64. mates: (F, 3) int64, the face across edge ab, bc, ca
    of each face (itself on a border). edges: (E, 2) int64, the undirected
    edges; edge_of: (F, 3) int64, the edge id of ab, bc, ca. incident: three
    (V, D_k) int64 tables, per corner slot k, the faces whose corner k is each
    vertex, ascending, padded with -1 (the order :func:`numpy.bincount` sums
    them in).
    """

    faces: np.ndarray
    mates: np.ndarray
    edges: np.ndarray
    edge_of: np.ndarray
    incident: tuple[np.ndarray, np.ndarray, np.ndarray]


def _digest(a: np.ndarray) -> bytes:
    return hashlib.blake2b(np.ascontiguousarray(a).tobytes(), digest_size=16).digest()


def topology(faces: np.ndarray, num_vertices: int) -> Topology:
    """The :class:`Topology` of faces (F, 3) int over ``num_vertices`` vertices, built once per mesh."""
    f = np.ascontiguousarray(faces, dtype=np.int64)
    return _topology(_digest(f), f.tobytes(), len(f), int(num_vertices))


@functools.lru_cache(maxsize=8)
def _topology(key: bytes, faces_bytes: bytes, F: int, V: int) -> Topology:
    f = np.frombuffer(faces_bytes, dtype=np.int64).reshape(F, 3).copy()
    e = np.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=1).reshape(-1, 2)
    edges, inv = np.unique(np.sort(e, axis=1), axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    order = np.argsort(inv, kind="stable")
    mate = np.arange(3 * F)
    # each undirected edge holds two half-edges (closed manifold): swap them
    srt = inv[order]
    pair = np.flatnonzero(srt[1:] == srt[:-1])
    a, b = order[pair], order[pair + 1]
    mate[a], mate[b] = b, a
    incident = []
    for k in range(3):
        vert = f[:, k]
        srt = np.argsort(vert, kind="stable")  # faces ascending within each vertex
        count = np.bincount(vert, minlength=V)
        start = np.concatenate([[0], np.cumsum(count)[:-1]])
        table = np.full((V, max(int(count.max()), 1)), -1, dtype=np.int64)
        table[vert[srt], np.arange(F) - start[vert[srt]]] = srt
        incident.append(table)
    return Topology(f, (mate // 3).reshape(F, 3), edges, inv.reshape(F, 3), tuple(incident))


@functools.lru_cache(maxsize=16)
def _point_tree(key: bytes, points_bytes: bytes) -> cKDTree:
    return cKDTree(np.frombuffer(points_bytes, dtype=np.float64).reshape(-1, 3), **_TREE)


@functools.lru_cache(maxsize=16)
def _columns_of(key: bytes, points_bytes: bytes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    p = np.frombuffer(points_bytes, dtype=np.float64).reshape(-1, 3)
    return tuple(np.ascontiguousarray(x) for x in p.T)


def point_columns(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x, y, z of fixed points (N, 3), each (N,) contiguous (what the bounds gather from), once per point set."""
    p = np.ascontiguousarray(points, dtype=np.float64)
    return _columns_of(_digest(p), p.tobytes())


def point_tree(points: np.ndarray) -> cKDTree:
    """The k-d tree of fixed points (N, 3) float64 (the object's vertices), built once per point set."""
    p = np.ascontiguousarray(points, dtype=np.float64)
    return _point_tree(_digest(p), p.tobytes())


def band_faces(vertices: np.ndarray, topo: Topology, lower: np.ndarray, band: float) -> np.ndarray:
    """Faces that may hold a point within ``band`` of the query points' surface, per frame.

    vertices: (B, V, 3) float64; topo: the mesh's :class:`Topology`; lower:
    (B, V) float64 metres, a lower bound on each vertex's unsigned distance
    to the surface the query points lie on. The distance is 1-Lipschitz and
    every point of a face is within e_i (the longest edge at corner i) of
    corner i, so a face whose ``max_i (lower_i - e_i)`` exceeds ``band``
    holds no point within ``band`` of that surface. Returns (B, F) bool.
    """
    ea, eb = topo.edges[:, 0], topo.edges[:, 1]
    length = np.linalg.norm(vertices[:, ea] - vertices[:, eb], axis=-1)  # (B, E)
    e = length[:, topo.edge_of]  # (B, F, 3): ab, bc, ca
    reach = np.maximum(e, e[..., [2, 0, 1]])  # longest edge at a, b, c
    return (lower[:, topo.faces] - reach).max(-1) <= band


class InBand(NamedTuple):
    """Query points closer than the band to the mesh, one row each, from :func:`closest_in_band`.

    frame, point: (k,) int64, the frame (within the call) and query point.
    distance: (k,) float64 metres, unsigned, < band. face: (k,) int64, the
    face holding the closest point (the lowest id among equally close
    faces). barycentric: (k, 3) float64, that point's weights. feature: (k,)
    int8, 0 face interior, 1-3 vertex a/b/c, 4-6 edge ab/bc/ca.
    Rows are sorted by (frame, point).
    """

    frame: np.ndarray
    point: np.ndarray
    distance: np.ndarray
    face: np.ndarray
    barycentric: np.ndarray
    feature: np.ndarray


def _empty() -> InBand:
    z = np.zeros(0, np.int64)
    return InBand(z, z, np.zeros(0), z, np.zeros((0, 3)), np.zeros(0, np.int8))


def closest_in_band(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, tree: cKDTree,
                    near: np.ndarray, band: float, columns: tuple | None = None) -> InBand:
    """Exact closest mesh point of every (frame, query point) pair closer than ``band``.

    vertices: (B, V, 3) float64 metres, the mesh per frame; faces: (F, 3)
    int64; points: (N, 3) float64 metres, fixed over the frames; tree: their
    k-d tree (:func:`point_tree`); near: (B, F) bool, the faces that may come
    within ``band`` of any query point (:func:`band_faces`; a face left out
    is never measured). columns: the points' x, y, z arrays
    (:func:`point_columns`; looked up when not given). Returns
    :class:`InBand`. Exact: a face is skipped
    only when a rigorous bound shows it is farther than ``band`` or than a
    point of the surface already found (:func:`grabdata.contact.nearest.nearest_faces`).
    """
    bn, fn = np.nonzero(near)  # candidate faces, frame-major
    if len(bn) == 0:
        return _empty()
    N = len(points)
    fb = _nearest.face_bounds(vertices[bn[:, None], faces[fn]])  # (M, ...)
    cen = fb.tri.mean(1)
    # one join per face-size class: (candidate face m, point o) with |o - c_m| <= band + r_m
    ms, os_, cs = [], [], []
    cls = np.searchsorted(np.quantile(fb.radius, _CLASS_QUANTILES), fb.radius)
    for c in range(len(_CLASS_QUANTILES) + 1):
        sel = np.flatnonzero(cls == c)
        if len(sel) == 0:
            continue
        reach = band + float(fb.radius[sel].max()) + _nearest.PRUNE_SLACK
        pairs = cKDTree(cen[sel], **_TREE).sparse_distance_matrix(tree, reach, output_type="ndarray")
        m = sel[pairs["i"]]
        ok = pairs["v"] - fb.radius[m] <= band + _nearest.PRUNE_SLACK
        ms.append(m[ok])
        os_.append(pairs["j"][ok].astype(np.int64))
        cs.append(pairs["v"][ok])
    m, o, cd = np.concatenate(ms), np.concatenate(os_), np.concatenate(cs)
    if len(m) == 0:
        return _empty()
    # upper bound per (frame, point): the band, and its nearest paired centroid (a point of the surface)
    key = bn[m] * N + o
    ub = np.full((int(bn[-1]) + 1) * N, float(band))
    np.minimum.at(ub, key, cd)
    cols = point_columns(points) if columns is None else columns
    key, m, d, w, feat = _nearest.nearest_faces(fb, fn, m, key, o, cols, cd, ub)
    keep = d < band
    key, m = key[keep], m[keep]
    return InBand(key // N, key % N, d[keep], fn[m], w[keep], feat[keep])


def _face_normals(tri: np.ndarray) -> np.ndarray:
    """(k, 3) unit normals of triangles (k, 3, 3), zero where degenerate (as sdf._build_index)."""
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, ln, out=np.zeros_like(n), where=ln > 0)


def _vertex_normals(vertices: np.ndarray, topo: Topology, frame: np.ndarray, vertex: np.ndarray) -> np.ndarray:
    """(k, 3) angle-weighted pseudo-normals of mesh vertices ``vertex`` (k,) in frames ``frame`` (k,).

    The incident faces' normals weighted by their angle at the vertex, summed
    per corner slot in ascending face order, then over the slots: the order
    of :func:`grabdata.objects.sdf._build_index`'s bincounts."""
    out = np.zeros((len(vertex), 3))
    f = topo.faces
    for k, table in enumerate(topo.incident):
        acc = np.zeros((len(vertex), 3))
        for j in range(table.shape[1]):
            g = table[vertex, j]
            has = np.flatnonzero(g >= 0)
            if len(has) == 0:
                continue
            tri = vertices[frame[has, None], f[g[has]]]  # (h, 3, 3)
            e1 = tri[:, (k + 1) % 3] - tri[:, k]
            e2 = tri[:, (k + 2) % 3] - tri[:, k]
            cos = (e1 * e2).sum(1) / np.maximum(np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1), 1e-300)
            acc[has] += _face_normals(tri) * np.arccos(np.clip(cos, -1, 1))[:, None]
        out += acc
    return out


def pseudo_normals(vertices: np.ndarray, topo: Topology, frame: np.ndarray, face: np.ndarray,
                   feature: np.ndarray) -> np.ndarray:
    """(k, 3) pseudo-normal of each closest feature (Baerentzen & Aanaes 2005).

    vertices: (B, V, 3) float64; frame, face: (k,) int64; feature: (k,) int8
    as in :class:`InBand`. The face normal inside a face, the sum of the two
    incident face normals on an edge, the angle-weighted vertex normal at a
    vertex; its sign against ``query - closest`` says inside (negative) or out.
    """
    f = topo.faces
    n = _face_normals(vertices[frame[:, None], f[face]])
    edge = np.flatnonzero(feature >= 4)
    if len(edge):
        mate = topo.mates[face[edge], feature[edge] - 4]
        n[edge] = n[edge] + _face_normals(vertices[frame[edge, None], f[mate]])
    vert = np.flatnonzero((feature >= 1) & (feature <= 3))
    if len(vert):
        n[vert] = _vertex_normals(vertices, topo, frame[vert], f[face[vert], feature[vert] - 1])
    return n
