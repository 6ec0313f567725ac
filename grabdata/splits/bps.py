"""Basis point set (BPS) encoding of objects: a fixed basis in a ball, nearest-point distances.

GrabNet (GRAB supplementary S.9.1) represents every object by its basis point
set ``BPS_o`` (Prokudin et al., ICCV 2019): 4096 points sampled once in a ball
of radius 150 mm, and for each one the distance to the nearest point of the
object, centred on its centroid. This module builds the basis, encodes point
clouds, samples object surfaces and caches per-object, per-rotation
encodings.

Sampling the basis (``make_basis``)
-----------------------------------
Directions are uniform on the sphere (normalised standard normals). The radius
is where the two published bases differ:

* ``sampling="grabnet"`` (default): ``r = R * sqrt(u)``, ``u ~ U(0, 1)``, so
  ``(r / R)**2`` is uniform. This follows the basis GrabNet ships
  (``bps.npz``, whose ``(r/R)**2`` is roughly uniform; the file itself is not
  bundled here): *not* uniform in the ball but denser near the centre,
  where the objects are (density ~ 1 / r in 3-D).
* ``sampling="uniform"``: ``r = R * u**(1/3)``, uniform in the ball's volume,
  as in the reference ``bps`` library (``generate_random_basis``).

Both are seeded (``numpy.random.default_rng(seed)``) and deterministic:
the same seed gives byte-identical bases on every machine.

Encoding (``encode``)
---------------------
For each basis point ``b_i`` and a cloud ``X``: ``dists[i] = min_j |b_i - x_j|``
and optionally ``deltas[i] = x_nearest - b_i`` (the reference library's sign).
Two exact methods give the same answer:

* ``"kdtree"`` (default): one ``scipy.spatial.cKDTree`` per cloud
  (``leafsize=64, balanced_tree=False``: measured fastest for 4096 x 10,000
  surface samples), queried with the basis: 7-12 ms per catalog object on
  one core, build included (a Gaussian blob of 10,000 points: 3.5 ms).
  Basis points near the centre of a round object are the slow ones: every
  surface point is almost equally near.
* ``"brute"``: blocked brute force in torch (squared distances by matrix
  product in float32, the nearest index then re-measured in float64).
  ~180 ms per cloud on one core, 20x slower than the tree at this size; it
  stays as the obvious cross-check.

Rotations: rotating the object about its centroid by ``R`` is the same as
rotating the basis by ``R.T`` (``|b - R x| = |R.T b - x|``), so
:class:`BPSCache` builds each object's tree once and answers every rotation
with one query of the inversely rotated basis.

Distance field (``FieldBPS``, the fast path for catalog objects)
-----------------------------------------------------------------
:class:`FieldBPS` measures the distance to the object's *surface* (the
mesh, as S.9.1 words it) rather than to 10,000 samples: per object, a
:class:`DistanceField` (an adaptive octree of signed distances over the
whole basis ball, 8 mm cells far away down to 1 mm at creases and curved
parts) is built once, and each rotation is 4096 trilinear lookups of the
inversely rotated basis, batched over rotations. Errors against the exact
surface distance: mean ~0.08 mm, max < 0.5 mm measured on the mug, apple and
stanford bunny (the sample encoding sits above the surface distance by the
sampling gap: 0.13 mm mean, up to ~3 mm on the mug).

The lookup is flat (:meth:`DistanceField.lookup`): walking the octree level
by level cost four rounds of gathers and evaluations per point (97 % of the
basis points go below level 0), so per object three tables are built once
(~2-3 s, ~24 MB for the mug): each level-0 cell's code, a brick of 8**3
slots per split level-0 cell naming the leaf that holds each 1 mm sub-cell,
and every leaf's polynomial re-expressed in its level-0 cell's coordinates.
A point then costs three gathers and one evaluation, whatever its depth:
2.4-3.2x the walk, same values to float32 rounding (``tests/test_bps.py``).
Two of the gathers go to tables bigger than a core's L2 cache, so on a busy
machine memory latency is about half the time.

Units: metres everywhere. Rotations are (3, 3) matrices acting on column
vectors (``x' = R @ x``), as in :mod:`grabdata.models.lbs`.
"""

from __future__ import annotations

import hashlib
import math
import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
import numpy as np
from scipy.spatial import cKDTree

__all__ = [
    "BPS_RADIUS",
    "N_BASIS",
    "N_SURFACE_POINTS",
    "SAMPLINGS",
    "BPSCache",
    "BPSEncoding",
    "DistanceField",
    "FieldBPS",
    "encode",
    "make_basis",
    "object_points",
    "sample_surface",
]

#: Radius of the basis ball, metres (S.9.1: "a sphere of 150 mm radius").
BPS_RADIUS = 0.15
#: Number of basis points (S.9.1: "We empirically found 4096 basis points to be enough").
N_BASIS = 4096
#: Surface samples per object for the encoding (not given in the paper;
#: 10,000 area-weighted samples keep the sampling gap well under a millimetre
#: on GRAB-sized objects).
N_SURFACE_POINTS = 10_000
#: Radius laws of :func:`make_basis`: name -> r / R as a function of u ~ U(0, 1).
SAMPLINGS = {
    "grabnet": np.sqrt,  # (r/R)^2 uniform, as GrabNet's published bps.npz
    "uniform": np.cbrt,  # uniform in the ball's volume, as the reference bps library
}
#: Encoding methods of :func:`encode`.
METHODS = ("kdtree", "brute")

# cKDTree settings measured fastest for 4096 queries into 10,000 surface samples
# (one core; leafsize 8 / 16 / 32 / 64 / 128 -> 10.4 / 8.3 / 7.0 / 6.3 / 6.6 ms on the mug).
_LEAFSIZE = 64
# Basis rows per block of the brute-force method (block x P float32 scratch).
_BRUTE_BLOCK = 1024


def make_basis(n_points: int = N_BASIS, radius: float = BPS_RADIUS, seed: int = 0,
               sampling: str = "grabnet") -> np.ndarray:
    """A seeded basis of ``n_points`` points in the ball of ``radius`` metres about the origin.

    sampling: ``"grabnet"`` (r = R sqrt(u), GrabNet's published basis) or
    ``"uniform"`` (r = R u^(1/3), uniform in volume); see the module docstring.
    Returns (N, 3) float64, metres, every point with ``|b| <= radius``.
    """
    if sampling not in SAMPLINGS:
        raise ValueError(f"sampling must be one of {sorted(SAMPLINGS)}, got {sampling!r}")
    if int(n_points) < 1 or not radius > 0:
        raise ValueError(f"need n_points >= 1 and radius > 0 (metres), got {n_points}, {radius}")
    rng = np.random.default_rng(seed)
    d = rng.standard_normal((int(n_points), 3))
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    norm[norm == 0] = 1.0  # probability zero; keeps the point at the centre
    u = rng.random((int(n_points), 1))
    return (d / norm) * (float(radius) * SAMPLINGS[sampling](u))


@dataclass(frozen=True)
class BPSEncoding:
    """BPS features of B clouds against one basis of N points.

    dists: (B, N) float64, metres, distance from each basis point to the
        nearest cloud point.
    indices: (B, N) int64, index of that nearest point in its cloud.
    deltas: (B, N, 3) float64, metres, ``nearest point - basis point``, or
        None when not asked for.
    """

    dists: np.ndarray
    indices: np.ndarray
    deltas: np.ndarray | None = None


def _as_basis(basis) -> np.ndarray:
    b = np.asarray(basis, dtype=np.float64)
    if b.ndim != 2 or b.shape[1] != 3 or len(b) == 0:
        raise ValueError(f"basis must be (N, 3) metres with N >= 1, got shape {b.shape}; make one with make_basis()")
    return b


def _as_clouds(clouds) -> list[np.ndarray]:
    if isinstance(clouds, np.ndarray) and clouds.ndim == 2:
        clouds = clouds[None]
    out = []
    for i, c in enumerate(clouds):
        c = np.asarray(c, dtype=np.float64)
        if c.ndim != 2 or c.shape[1] != 3 or len(c) == 0:
            raise ValueError(f"cloud {i} must be (P, 3) metres with P >= 1, got shape {c.shape}")
        if not np.isfinite(c).all():
            raise ValueError(f"cloud {i} has NaN or inf coordinates; drop those points before encoding")
        out.append(c)
    if not out:
        raise ValueError("no clouds given: pass (B, P, 3), (P, 3) or a sequence of (P_i, 3) arrays")
    return out


def _nearest_kdtree(cloud: np.ndarray, queries: np.ndarray, workers: int) -> tuple[np.ndarray, np.ndarray]:
    tree = cKDTree(cloud, leafsize=_LEAFSIZE, balanced_tree=False, compact_nodes=False)
    d, j = tree.query(queries, k=1, workers=workers)
    return d, j.astype(np.int64)


def _nearest_brute(cloud: np.ndarray, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    import torch

    x = torch.from_numpy(cloud).float()
    x2 = (x * x).sum(1)
    idx = np.empty(len(queries), dtype=np.int64)
    with torch.no_grad():
        for s in range(0, len(queries), _BRUTE_BLOCK):
            q = torch.from_numpy(queries[s:s + _BRUTE_BLOCK]).float()
            d2 = torch.addmm(x2, q, x.T, alpha=-2.0)  # |x|^2 - 2 q.x (|q|^2 is constant per row)
            idx[s:s + len(q)] = d2.argmin(1).numpy()
    d = np.linalg.norm(cloud[idx] - queries, axis=1)  # re-measured exactly in float64
    return d, idx


def encode(clouds, basis, deltas: bool = False, method: str = "kdtree", workers: int = 1) -> BPSEncoding:
    """Encode B point clouds against one basis, exactly.

    clouds: (B, P, 3) or (P, 3) array, or a sequence of (P_i, 3) arrays,
        metres, already in the basis frame (for GrabNet: the object's surface
        samples, centred on its centroid; see :func:`object_points`).
    basis: (N, 3) float64 metres, e.g. :func:`make_basis`.
    deltas: also return ``nearest point - basis point`` vectors.
    method: ``"kdtree"`` (fast, default) or ``"brute"`` (blocked torch brute
        force, the cross-check); both exact up to ties between equidistant points.
    workers: threads for one cloud's KD-tree query (``-1``: all cores).
    Returns a :class:`BPSEncoding` with B rows.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    b = _as_basis(basis)
    cl = _as_clouds(clouds)
    D = np.empty((len(cl), len(b)))
    J = np.empty((len(cl), len(b)), dtype=np.int64)
    for i, c in enumerate(cl):
        D[i], J[i] = _nearest_kdtree(c, b, workers) if method == "kdtree" else _nearest_brute(c, b)
    dv = np.stack([c[j] - b for c, j in zip(cl, J)]) if deltas else None
    return BPSEncoding(dists=D, indices=J, deltas=dv)


# ---------------------------------------------------------------- objects
def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int = N_SURFACE_POINTS, seed: int = 0,
                   return_faces: bool = False):
    """``n`` points on a triangle mesh, area-weighted, seeded.

    vertices: (V, 3) float64 metres; faces: (F, 3) int indices.
    Returns (n, 3) float64 metres: faces drawn with probability proportional
    to their area, then a uniform point in each (reflected barycentrics);
    with ``return_faces`` also the (n,) int64 face of each point.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise ValueError(f"need vertices (V, 3) and faces (F, 3) with F >= 1, got {v.shape} and {f.shape}")
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if not area.sum() > 0:
        raise ValueError("the mesh has zero surface area; check its faces and units (metres)")
    rng = np.random.default_rng(seed)
    cdf = np.cumsum(area)
    k = np.minimum(np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right"), len(f) - 1)
    u = rng.random((n, 2))
    flip = u.sum(1) > 1
    u[flip] = 1 - u[flip]
    t = tri[k]
    points = t[:, 0] + u[:, :1] * (t[:, 1] - t[:, 0]) + u[:, 1:] * (t[:, 2] - t[:, 0])
    return (points, k) if return_faces else points


def object_points(name: str, n: int = N_SURFACE_POINTS, seed: int = 0) -> np.ndarray:
    """Surface samples of catalog object ``name``, centred on its volume centroid.

    Uses :func:`grabdata.objects.get_object`. Returns (n, 3) float64 metres in
    the object's frame (z up) shifted so that its centroid is the origin, as
    GrabNet centres its objects before encoding.
    """
    from grabdata.objects import get_object

    obj = get_object(name)
    return sample_surface(obj.vertices, obj.faces, n=n, seed=seed) - obj.centroid


def _key(*arrays: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


class BPSCache:
    """Per-object, per-rotation BPS encodings, in memory and optionally on disk.

    State: the basis (N, 3), each object's centred surface samples (P, 3) and
    KD-tree (built on first use), and a dict of encodings keyed by object name
    and the exact bytes of the rotation. With ``cache_dir``, each ``dists``
    row is also written as ``<dir>/<object>_<basis+points key>_<rotation key>.npy``
    (atomic write; the key hashes the basis, the samples and the rotation, so
    a stale file is never read for different inputs) and read back on a miss.

    basis: (N, 3) metres (default: :func:`make_basis` with seed 0).
    n_points, seed: surface samples per object and their seed.
    points_fn: name -> (P, 3) metres centred cloud (default :func:`object_points`),
        for user meshes.
    max_entries: encodings kept in memory, least recently used dropped first
        (each is N float64: 32 KiB for 4096 points; the default 8192 ~ 256 MiB).
    """

    def __init__(self, basis: np.ndarray | None = None, n_points: int = N_SURFACE_POINTS, seed: int = 0,
                 cache_dir: str | os.PathLike | None = None, points_fn=None, max_entries: int = 8192):
        self.basis = _as_basis(make_basis() if basis is None else basis)
        self.n_points, self.seed = int(n_points), int(seed)
        self.cache_dir = None if cache_dir is None else Path(cache_dir)
        self._points_fn = points_fn or (lambda name: object_points(name, self.n_points, self.seed))
        self._objects: dict[str, tuple[np.ndarray, cKDTree, str]] = {}
        self.max_entries = int(max_entries)
        self._enc: OrderedDict[tuple[str, bytes], np.ndarray] = OrderedDict()

    def points(self, name: str) -> np.ndarray:
        """(P, 3) float64 metres: the centred surface samples the encodings of ``name`` use."""
        return self._object(name)[0]

    def _object(self, name: str):
        if name not in self._objects:
            pts = np.asarray(self._points_fn(name), dtype=np.float64)
            pts = _as_clouds(pts)[0]
            tree = cKDTree(pts, leafsize=_LEAFSIZE, balanced_tree=False, compact_nodes=False)
            self._objects[name] = (pts, tree, _key(self.basis, pts))
        return self._objects[name]

    def encode(self, name: str, rotations: np.ndarray | None = None, workers: int = 1) -> np.ndarray:
        """BPS distances of object ``name`` rotated about its centroid.

        rotations: (T, 3, 3) or (3, 3) float64 matrices (column vectors,
            ``x' = R @ x``), or None for the object's own frame.
        workers: threads for the KD-tree query of the missing rotations.
        Returns (T, N) float64 metres ((1, N) for None or a single matrix).
        """
        pts, tree, okey = self._object(name)
        R = np.eye(3)[None] if rotations is None else np.asarray(rotations, dtype=np.float64)
        if R.ndim == 2:
            R = R[None]
        if R.ndim != 3 or R.shape[1:] != (3, 3):
            raise ValueError(f"rotations must be (T, 3, 3) or (3, 3) matrices, got shape {R.shape}")
        out = np.empty((len(R), len(self.basis)))
        todo = []
        for t, r in enumerate(R):
            k = (name, np.ascontiguousarray(r).tobytes())
            hit = self._enc.get(k)
            if hit is not None:
                self._enc.move_to_end(k)
            elif self.cache_dir is not None:
                f = self._file(name, okey, r)
                if f.exists():
                    hit = np.load(f)
                    self._remember(k, hit)
            if hit is None:
                todo.append(t)
            else:
                out[t] = hit
        if todo:
            # |b - R x| = |R.T b - x|; with basis rows, b @ R is R.T @ b for every basis point
            q = np.concatenate([self.basis @ R[t] for t in todo])
            d, _ = tree.query(q, k=1, workers=workers)
            d = d.reshape(len(todo), len(self.basis))
            for t, row in zip(todo, d):
                out[t] = row
                self._remember((name, np.ascontiguousarray(R[t]).tobytes()), row)
                if self.cache_dir is not None:
                    self._save(self._file(name, okey, R[t]), row)
        return out

    def _remember(self, key: tuple[str, bytes], row: np.ndarray) -> None:
        row = row.copy()  # not a view that would keep a whole query block alive
        row.setflags(write=False)
        self._enc[key] = row
        while len(self._enc) > self.max_entries:
            self._enc.popitem(last=False)

    def _file(self, name: str, okey: str, r: np.ndarray) -> Path:
        return self.cache_dir / f"{name}_{okey}_{_key(r)}.npy"

    @staticmethod
    def _save(path: Path, row: np.ndarray) -> None:
        from grabdata.io.atomic import atomic_path

        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                np.save(fh, row)

    def clear_encodings(self) -> None:
        """Forget the in-memory encodings, keep the objects' samples and trees (files on disk stay)."""
        self._enc.clear()

    def clear(self) -> None:
        """Forget the in-memory encodings and trees (files on disk stay)."""
        self._objects.clear()
        self._enc.clear()


# ---------------------------------------------------------------- distance field
#: Coarsest spacing of :class:`DistanceField`, metres (the dense level over the basis ball).
FIELD_SPACING = 0.008
#: Levels of :class:`DistanceField`: spacings FIELD_SPACING / 2**k, k < FIELD_LEVELS (8, 4, 2, 1 mm).
FIELD_LEVELS = 4
#: Estimated trilinear error (metres) above which a cell away from the surface is refined.
FIELD_TOL = 5e-4
#: Margin, metres, of the field's cube beyond the basis radius.
FIELD_MARGIN = 0.001
# the 8 corners of a cell, x fastest: (8, 3)
_CELL_CORNERS = np.array([[dx, dy, dz] for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)], dtype=np.int64)
# points looked up at once (float32 temporaries stay in cache)
_FIELD_CHUNK = 1 << 15


def _trilinear_coefficients(v: np.ndarray) -> np.ndarray:
    """(M, 8) corner values (x fastest) -> (M, 8) coefficients of
    c0 + c1 x + c2 y + c3 z + c4 xy + c5 xz + c6 yz + c7 xyz on the unit cell."""
    v000, v100, v010, v110, v001, v101, v011, v111 = v.T
    return np.stack([
        v000, v100 - v000, v010 - v000, v001 - v000,
        v110 - v100 - v010 + v000, v101 - v100 - v001 + v000, v011 - v010 - v001 + v000,
        v111 - v110 - v101 - v011 + v100 + v010 + v001 - v000,
    ], axis=1)


def _eval_cells(C: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Trilinear polynomial rows C (m, 8) at local coordinates x, y, z (m,) in [0, 1)."""
    c = C.T
    return c[0] + x * (c[1] + y * (c[4] + z * c[7]) + z * c[5]) + y * (c[2] + z * c[6]) + z * c[3]


def _reexpress(C: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Trilinear coefficients C (m, 8) in u = a X + b (a (m,), b (m, 3)) -> coefficients in X, float64.

    Substitutes ``u_k = a X_k + b_k`` into c0 + c1 x + c2 y + c3 z + c4 xy +
    c5 xz + c6 yz + c7 xyz (the order of :func:`_trilinear_coefficients`).
    """
    c0, c1, c2, c3, c4, c5, c6, c7 = C.T
    bx, by, bz = b.T
    return np.stack([
        c0 + c1 * bx + c2 * by + c3 * bz + c4 * bx * by + c5 * bx * bz + c6 * by * bz + c7 * bx * by * bz,
        a * (c1 + c4 * by + c5 * bz + c7 * by * bz),
        a * (c2 + c4 * bx + c6 * bz + c7 * bx * bz),
        a * (c3 + c5 * bx + c6 * by + c7 * bx * by),
        a * a * (c4 + c7 * bz),
        a * a * (c5 + c7 * by),
        a * a * (c6 + c7 * bx),
        a * a * a * c7,
    ], axis=1)


class DistanceField:
    """Unsigned distance to a triangle surface on an adaptive grid over a ball: fast, batched lookups.

    The field lives in the *centred* frame (object frame minus ``centre``)
    and covers the cube of side ``2 (radius + FIELD_MARGIN)`` about the
    origin, so any rotation of a basis in the ball of ``radius`` stays inside.
    Levels k = 0 .. levels-1 have spacing ``spacing / 2**k``; level 0 is dense
    over the cells that meet the ball, and a cell is split into its 8
    children at the next level when

    * a corner lies on the surface (its gradient is undefined), or
    * its estimated trilinear error ``h * spread(g) / 4`` exceeds ``tol``,
      where ``g`` are the signed-distance gradients at the corners (unit,
      outward from the closest surface point) (``spread``: twice the largest deviation from their mean):
      curved level sets (~1/d far away) and creases of the medial axis (the
      middle of a cavity, between a handle and the body) are caught.

    Nodes hold the *signed* distance (smooth across the surface, so flat
    walls need no refinement there) and a lookup returns the absolute value of
    its interpolation. Node values come from
    :func:`grabdata.objects.sdf` (the nearest ``GRID_CANDIDATES`` faces:
    exact near the surface, and equal to the exact distance on the catalog
    far from it as measured; see the tests). A point's value is the trilinear
    interpolation in the finest cell that holds it. In the finest cells the
    error is at most ``h sqrt(3) / 2`` (1-Lipschitz bound; 0.87 mm for 1 mm);
    elsewhere about ``tol`` or less (the estimate is conservative). Deterministic: same mesh and
    parameters, same bytes.
    """

    def __init__(self, radius: float, spacing: float, n0: int, levels: list):
        self.radius, self.spacing, self.n0 = float(radius), float(spacing), int(n0)
        self.lo = -0.5 * self.n0 * self.spacing  # the cube is [lo, -lo]^3
        # level 0: dense (n0^3, 8) coefficients and refine flags; level k > 0: sorted cell keys too
        self.levels = levels

    @classmethod
    def build(cls, vertices: np.ndarray, faces: np.ndarray, centre, radius: float = BPS_RADIUS,
              spacing: float = FIELD_SPACING, levels: int = FIELD_LEVELS, tol: float = FIELD_TOL) -> "DistanceField":
        """Fill the field of a mesh (vertices (V, 3) metres, faces (F, 3)) centred on ``centre`` (3,) metres."""
        from grabdata.objects import sdf as _sdf

        if not (radius > 0 and spacing > 0 and tol > 0) or int(levels) < 1:
            raise ValueError(f"need radius, spacing, tol > 0 (metres) and levels >= 1, got {radius}, {spacing}, {tol}, {levels}")
        ix = _sdf._mesh_index(vertices, faces)
        centre = np.asarray(centre, dtype=np.float64).reshape(3)
        n0 = int(math.ceil(2 * (radius + FIELD_MARGIN) / spacing))
        lo = -0.5 * n0 * spacing

        def dist_dir(p: np.ndarray):
            q = p + centre
            parts = [_sdf._closest(ix, q[s:s + _sdf.POINT_CHUNK], 0.0) for s in range(0, len(q), _sdf.POINT_CHUNK)]
            d = np.concatenate([c.distance for c in parts]) if parts else np.zeros(0)
            cp = np.concatenate([c.points for c in parts]) if parts else np.zeros((0, 3))
            cl = _sdf.ClosestPoints(*(np.concatenate(x) for x in zip(*parts)))
            sign = np.where(((q - cl.points) * _sdf._pseudo_normals(ix, cl)).sum(1) < 0, -1.0, 1.0)
            # signed distance and its gradient (the outward direction, continuous across the surface)
            g = np.divide(q - cp, (sign * d)[:, None], out=np.zeros_like(q), where=d[:, None] > 0)
            return sign * d, g

        # level-0 cells meeting the ball
        ijk = np.stack(np.meshgrid(*(np.arange(n0),) * 3, indexing="ij"), -1).reshape(-1, 3)[:, ::-1]  # x fastest
        near = np.clip(0.0, lo + spacing * ijk, lo + spacing * (ijk + 1))
        cells = ijk[np.linalg.norm(near, axis=1) <= radius + 1e-5]
        out = []
        prev = (np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 3)))  # the parent level's node keys, values, gradients
        for k in range(int(levels)):
            h = spacing / 2**k
            nc = n0 * 2**k
            corners = (cells[:, None, :] + _CELL_CORNERS[None]).reshape(-1, 3)
            nkey = corners[:, 0] + (nc + 1) * (corners[:, 1] + (nc + 1) * corners[:, 2])
            uk, inv = np.unique(nkey, return_inverse=True)
            un = np.stack([uk % (nc + 1), (uk // (nc + 1)) % (nc + 1), uk // (nc + 1) ** 2], 1)
            d, g = np.empty(len(uk)), np.empty((len(uk), 3))
            old = np.zeros(len(uk), dtype=bool)
            if k:  # nodes of the parent lattice keep their values
                even = (un % 2 == 0).all(1)
                pk = un[even] // 2
                pk = pk[:, 0] + (nc // 2 + 1) * (pk[:, 1] + (nc // 2 + 1) * pk[:, 2])
                at = np.minimum(np.searchsorted(prev[0], pk), len(prev[0]) - 1)
                hit = prev[0][at] == pk
                w = np.flatnonzero(even)[hit]
                old[w] = True
                d[w], g[w] = prev[1][at[hit]], prev[2][at[hit]]
            d[~old], g[~old] = dist_dir(lo + h * un[~old])
            prev = (uk, d, g)
            dv, gv = d[inv].reshape(-1, 8), g[inv].reshape(-1, 8, 3)
            spread = 2 * np.linalg.norm(gv - gv.mean(1, keepdims=True), axis=2).max(1)
            split = (np.abs(dv).min(1) <= 1e-9) | (h * spread / 4 > tol)
            if k == int(levels) - 1:
                split[:] = False
            coef = _trilinear_coefficients(dv).astype(np.float32)
            # children of the split cells: 8 in a row, octant dx + 2 dy + 4 dz, in the order of their parents
            child = np.where(split, 8 * (np.cumsum(split) - 1), -1).astype(np.int32)
            if k == 0:  # dense over the cube, indexed by x + n0 (y + n0 z)
                ckey = cells[:, 0] + n0 * (cells[:, 1] + n0 * cells[:, 2])
                C = np.zeros((n0**3, 8), dtype=np.float32)
                B = np.full(n0**3, -1, dtype=np.int32)
                C[ckey], B[ckey] = coef, child
                out.append((C, B))
            else:
                out.append((np.ascontiguousarray(coef), child))
            cells = (2 * cells[split][:, None, :] + _CELL_CORNERS[None]).reshape(-1, 3)
            if not len(cells):
                break
        return cls(radius, spacing, n0, out)

    @property
    def num_cells(self) -> tuple[int, ...]:
        """Cells stored per level (level 0: those meeting the ball)."""
        return (int(np.count_nonzero(self.levels[0][0].any(1))),) + tuple(len(C) for C, _ in self.levels[1:])

    def query_grid_units(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Field at points given in level-0 cell units (``(p - lo) / spacing``), float32 (n,) each.

        Level 0 is one gather per point; a point in a split cell then walks
        down the octree, one gather per level (its octant is the parity of
        its cell index there), and takes the value of its finest cell.
        """
        n0 = self.n0
        ix, iy, iz = x.astype(np.int32), y.astype(np.int32), z.astype(np.int32)  # floor: all positive
        cid = ix + n0 * (iy + n0 * iz)
        C0, B0 = self.levels[0]
        out = _eval_cells(C0[cid], x - ix, y - iy, z - iz)
        pos = B0[cid]
        idx = np.flatnonzero(pos >= 0)
        pos = pos[idx]
        for k in range(1, len(self.levels)):
            if not len(idx):
                break
            C, B = self.levels[k]
            f = np.float32(2**k)
            xs, ys, zs = x[idx] * f, y[idx] * f, z[idx] * f
            jx, jy, jz = xs.astype(np.int32), ys.astype(np.int32), zs.astype(np.int32)
            pos = pos + ((jx & 1) | ((jy & 1) << 1) | ((jz & 1) << 2))
            out[idx] = _eval_cells(C[pos], xs - jx, ys - jy, zs - jz)
            nxt = B[pos]
            keep = nxt >= 0
            idx, pos = idx[keep], nxt[keep]
        return np.abs(out, out=out)

    # ---------------------------------------------------------------- flat lookup (the fast path)
    def leaf_ids(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Global id of the finest cell holding each point (level-0 cell units, float32 (n,) each).

        Ids number the cells of every level one after the other: level 0's
        dense ``n0**3`` first (``x + n0 (y + n0 z)``), then each finer level's
        cells in storage order. The reference walk down the octree, as
        :meth:`query_grid_units` walks it.
        """
        n0 = self.n0
        ix, iy, iz = x.astype(np.int64), y.astype(np.int64), z.astype(np.int64)
        leaf = ix + n0 * (iy + n0 * iz)
        pos = self.levels[0][1][leaf].astype(np.int64)
        idx = np.flatnonzero(pos >= 0)
        pos = pos[idx]
        start = n0**3
        for k in range(1, len(self.levels)):
            if not len(idx):
                break
            C, B = self.levels[k]
            f = np.float32(2**k)
            jx, jy, jz = (x[idx] * f).astype(np.int64), (y[idx] * f).astype(np.int64), (z[idx] * f).astype(np.int64)
            pos = pos + ((jx & 1) | ((jy & 1) << 1) | ((jz & 1) << 2))
            leaf[idx] = start + pos
            start += len(C)
            nxt = B[pos]
            keep = nxt >= 0
            idx, pos = idx[keep], nxt[keep].astype(np.int64)
        return leaf

    def _flat_tables(self):
        """Build (once) the tables of :meth:`lookup`.

        * ``code`` (n0**3, 2) int32 ``[base, mask]``: for a level-0 cell that is
          split, the start of its brick of 8**3 slots and mask 511; otherwise
          the slot holding its own id and mask 0; so ``base + (sub & mask)`` is
          the slot of a point in 1/8-cell ``sub`` (0..511) of that cell.
        * ``slots`` (8**3 bricks + n0**3,) int32: the global leaf id of each
          1/8 cell (the finest level's spacing) of every split level-0 cell,
          then ``0 .. n0**3 - 1``.
        * ``coef`` (cells, 8) float32: every leaf's trilinear polynomial
          re-expressed in the local coordinates of its level-0 cell ([0, 1)^3),
          computed in float64, so one gather and one evaluation answer any
          point whatever its depth.
        """
        if getattr(self, "_flat", None) is not None:
            return self._flat
        n0, L = self.n0, len(self.levels) - 1
        m = 2**L  # finest cells per level-0 cell side
        if m**3 > 512:
            raise ValueError(f"the flat lookup handles up to 4 levels (got {L + 1})")
        B0 = self.levels[0][1]
        split = np.flatnonzero(B0 >= 0)
        code = np.zeros((n0**3, 2), dtype=np.int64)
        code[:, 0] = len(split) * m**3 + np.arange(n0**3)  # unsplit: the slot holding the cell's own id, mask 0
        code[split, 0] = np.arange(len(split)) * m**3  # split: the start of its brick, mask m^3 - 1
        code[split, 1] = m**3 - 1
        # 1/m-cell centres of every split level-0 cell, in level-0 units; sub = sx + m (sy + m sz)
        s = (np.arange(m**3)[:, None] // np.array([1, m, m * m])[None]) % m  # (m^3, 3) x fastest
        cell = np.stack([split % n0, (split // n0) % n0, split // n0**2], 1)  # (S, 3)
        p = (cell[:, None, :] + (s[None] + 0.5) / m).reshape(-1, 3).astype(np.float32)
        ids = self.leaf_ids(*(np.ascontiguousarray(p[:, k]) for k in range(3))) if len(p) else np.zeros(0, np.int64)
        slots = np.concatenate([ids, np.arange(n0**3, dtype=np.int64)])
        # every cell's polynomial in level-0 local coordinates
        sizes = [n0**3] + [len(C) for C, _ in self.levels[1:]]
        starts = np.concatenate([[0], np.cumsum(sizes)])
        coef = np.zeros((starts[-1], 8), dtype=np.float32)
        coef[:n0**3] = self.levels[0][0]
        if len(ids):
            uid, first = np.unique(ids, return_index=True)
            deep = uid >= n0**3
            uid, first = uid[deep], first[deep]
            lvl = np.searchsorted(starts, uid, side="right") - 1
            C = np.concatenate([c for c, _ in self.levels[1:]]).astype(np.float64)[uid - n0**3]
            h = 2.0 ** -lvl  # cell size in level-0 units
            q = p[first].astype(np.float64) - cell[first // m**3]  # a point of the cell, local to its level-0 cell
            o = np.floor(q / h[:, None]) * h[:, None]  # the cell's corner
            coef[uid] = _reexpress(C, 1.0 / h, -o / h[:, None]).astype(np.float32)
        total = starts[-1]
        if max(len(slots), total) >= 2**31:
            raise ValueError(f"field too large for the flat lookup ({total} cells); use lookup='octree'")
        self._flat = (code.astype(np.int32), slots.astype(np.int32), coef)
        return self._flat

    def lookup(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Same as :meth:`query_grid_units` (to float32 rounding), in one pass: (n,) float32 each, level-0 units.

        Per point: the level-0 cell and the point's 1/8-cell in it, one gather
        of the cell's code, one of the leaf id, one of the leaf's 8
        coefficients (already in the level-0 cell's local coordinates) and a
        trilinear evaluation; no walk down the levels.
        """
        code, slots, coef = self._flat_tables()
        n0 = self.n0
        fm = np.float32(2 ** (len(self.levels) - 1))
        m = int(fm)
        # numpy: float32 - int promotes to float64, fancy indexing is slower than take, strided columns are
        # slower than a transposed copy, int32 passes beat intp ones; each choice below was measured
        out = []
        for v in (x, y, z):
            f = np.floor(v)
            i = f.astype(np.int32)
            v = v - f  # local coordinate in the level-0 cell, [0, 1)
            out.append((i, v, (v * fm).astype(np.int32)))
        (ix, fx, sx), (iy, fy, sy), (iz, fz, sz) = out
        iy += n0 * iz
        ix += n0 * iy
        sy += m * sz
        sx += m * sy
        bm = np.take(code, ix, axis=0)  # (n, 2) int32: slot base, sub mask
        sx &= bm[:, 1]
        sx += bm[:, 0]
        leaf = np.take(slots, sx)
        C = np.ascontiguousarray(np.take(coef, leaf, axis=0).T)
        r = C[7] * fz
        r += C[4]
        r *= fy
        r += C[1]
        r += C[5] * fz
        r *= fx
        t = C[6] * fz
        t += C[2]
        t *= fy
        r += t
        r += C[3] * fz
        r += C[0]
        return np.abs(r, out=r)

    def query(self, points: np.ndarray) -> np.ndarray:
        """Distance (metres, float64) at (n, 3) points of the centred frame, each within the ball."""
        p = np.asarray(points, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"points must be (n, 3) metres, got {p.shape}")
        if len(p) and not np.linalg.norm(p, axis=1).max() <= self.radius * (1 + 1e-6):
            raise ValueError(f"points must lie in the field's ball of radius {self.radius} m")
        u = ((p - self.lo) / self.spacing).astype(np.float32)
        return self.query_grid_units(*(np.ascontiguousarray(u[:, k]) for k in range(3))).astype(np.float64)


class FieldBPS:
    """BPS encodings of catalog objects in any rotation from a per-object distance field.

    The default way to encode catalog objects for GrabNet: each object's
    :class:`DistanceField` (the unsigned distance to its *surface*, centred
    on its volume centroid, over the whole basis ball) is built once, on
    first use (~2-6 s per catalog object on one quiet core, flat tables included), and then an encoding
    for rotation ``R`` is the field at the inversely rotated basis ``R.T b``
    (``|b - R x| = |R.T b - x|``): 4096 trilinear lookups, batched over all
    rotations at once, thousands of encodings per second (one thread;
    ``tools/bench/grabnet.py`` compares it with the reference method).
    ``lookup="octree"`` walks the octree instead of the flat tables (same
    values to float32 rounding, 2.4-3.2x slower; the cross-check).

    Definition: ``dists[t, i]`` is the distance from basis point ``b_i`` to
    the object's *surface* (the mesh, as S.9.1 words it: "the distances from
    the basis points to our object meshes"), not to the nearest of
    :data:`N_SURFACE_POINTS` samples as :class:`BPSCache` computes; the sample
    distance is larger by up to the sampling gap (~0.5 mm on the catalog).
    Against the exact surface distance (measured over random rotations of the
    mug, apple and stanford bunny): mean error 0.07-0.09 mm, 99th percentile
    ~0.2 mm, max 0.38-0.46 mm, always below 1 mm (``tests/test_bps.py``
    asserts it, ``tools/bench/grabnet.py`` reports it). On the mug the
    10,000-sample encoding is 0.13 mm larger on average, up to ~3 mm.

    basis: (N, 3) metres inside the ball of ``radius`` (default
        :func:`make_basis` with seed 0). spacing, levels, tol: the field's
        coarsest spacing, number of halvings and refinement tolerance
        (metres; see :class:`DistanceField`). dtype: of the returned
        distances. mesh_fn: name -> (vertices, faces, centre), metres
        (default: the catalog object and its volume centroid). lookup:
        "flat" (default, :meth:`DistanceField.lookup`) or "octree"
        (:meth:`DistanceField.query_grid_units`).

    ``encode`` accepts any orthogonal matrices, mirrors too: with ``A = M R``
    (``M`` a reflection) it gives the BPS of the mirrored object ``M R x``
    (:mod:`grabdata.splits.mirror`).
    """

    def __init__(self, basis: np.ndarray | None = None, radius: float = BPS_RADIUS, spacing: float = FIELD_SPACING,
                 levels: int = FIELD_LEVELS, tol: float = FIELD_TOL, dtype=np.float64, mesh_fn=None,
                 lookup: str = "flat"):
        self.basis = _as_basis(make_basis(radius=radius) if basis is None else basis)
        if not np.linalg.norm(self.basis, axis=1).max() <= radius * (1 + 1e-9):
            raise ValueError(f"basis points must lie in the ball of radius {radius} m the field covers")
        self.radius, self.spacing, self.levels, self.tol = float(radius), float(spacing), int(levels), float(tol)
        if lookup not in ("flat", "octree"):
            raise ValueError(f'lookup must be "flat" (one-pass tables, the fast default) or "octree" (the walk), got {lookup!r}')
        self.lookup = lookup
        self.dtype = np.dtype(dtype)
        self._mesh_fn = mesh_fn or _catalog_mesh
        self._fields: dict[str, DistanceField] = {}

    def field(self, name: str) -> DistanceField:
        """The object's :class:`DistanceField`, built on first use."""
        if name not in self._fields:
            v, f, c = self._mesh_fn(name)
            self._fields[name] = DistanceField.build(v, f, c, radius=self.radius, spacing=self.spacing,
                                                     levels=self.levels, tol=self.tol)
        return self._fields[name]

    def encode(self, name: str, rotations: np.ndarray | None = None) -> np.ndarray:
        """BPS distances of object ``name`` rotated about its centroid.

        rotations: (T, 3, 3) or (3, 3) rotation matrices (column vectors,
            ``x' = R @ x``; orthonormal within 1e-6), or None for the object's
            own frame. Returns (T, N) metres in ``dtype``.
        """
        fld = self.field(name)
        R = np.eye(3)[None] if rotations is None else np.asarray(rotations, dtype=np.float64)
        if R.ndim == 2:
            R = R[None]
        if R.ndim != 3 or R.shape[1:] != (3, 3):
            raise ValueError(f"rotations must be (T, 3, 3) or (3, 3) matrices, got shape {R.shape}")
        if len(R) and not np.abs(R.transpose(0, 2, 1) @ R - np.eye(3)).max() <= 1e-6:
            raise ValueError("rotations must be orthonormal (R.T @ R = I within 1e-6)")
        N = len(self.basis)
        out = np.empty((len(R), N), dtype=self.dtype)
        query = fld.lookup if self.lookup == "flat" else fld.query_grid_units
        bs = (self.basis.T / fld.spacing).astype(np.float32)  # (3, N), level-0 cell units
        off = np.float32(-fld.lo / fld.spacing)
        R32 = R.astype(np.float32)
        step = max(1, _FIELD_CHUNK // N)
        for s in range(0, len(R), step):
            r = R32[s:s + step]
            # component k of R.T b for every basis point: sum_j R[j, k] b_j, plus the offset; element by
            # element in a fixed order (not BLAS), so a rotation gives the same bytes in any batch
            xyz = []
            for k in range(3):
                v = r[:, 0, k, None] * bs[0]
                v += r[:, 1, k, None] * bs[1]
                v += r[:, 2, k, None] * bs[2]
                v += off
                xyz.append(v.ravel())
            out[s:s + step] = query(*xyz).reshape(len(r), N)
        return out

    def clear(self) -> None:
        """Forget the built fields."""
        self._fields.clear()


def _catalog_mesh(name: str):
    from grabdata.objects import get_object

    obj = get_object(name)
    return obj.vertices, obj.faces, obj.centroid
