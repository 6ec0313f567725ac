"""BPS: basis statistics, encodings against a brute-force reference, surface sampling, the cache."""

import numpy as np
import pytest
from scipy import stats

from grabdata.splits import bps
from grabdata.splits.bps import BPSCache, FieldBPS, encode, make_basis, object_points, sample_surface


def reference_dists(cloud: np.ndarray, basis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The obvious way: every basis-to-point distance in float64, then the minimum."""
    d = np.sqrt(((basis[:, None, :] - cloud[None, :, :]) ** 2).sum(-1))
    return d.min(1), d.argmin(1)


def _rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    return q * np.linalg.det(q)  # det +1


# ---------------------------------------------------------------- basis
@pytest.mark.parametrize("sampling", ["grabnet", "uniform"])
def test_basis_shape_radius_and_determinism(sampling):
    b = make_basis(seed=3, sampling=sampling)
    assert b.shape == (bps.N_BASIS, 3) and b.dtype == np.float64
    assert np.linalg.norm(b, axis=1).max() <= bps.BPS_RADIUS + 1e-15
    assert make_basis(seed=3, sampling=sampling).tobytes() == b.tobytes()
    assert not np.array_equal(make_basis(seed=4, sampling=sampling), b)


def test_grabnet_basis_has_uniform_squared_radius():
    r = np.linalg.norm(make_basis(seed=0, sampling="grabnet"), axis=1) / bps.BPS_RADIUS
    assert stats.kstest(r**2, "uniform").pvalue > 1e-3
    assert stats.kstest(r**3, "uniform").pvalue < 1e-6  # and it is not uniform in the ball


def test_uniform_basis_is_uniform_in_volume():
    b = make_basis(seed=0, sampling="uniform")
    r = np.linalg.norm(b, axis=1) / bps.BPS_RADIUS
    assert stats.kstest(r**3, "uniform").pvalue > 1e-3
    # directions isotropic: each coordinate of the unit direction is U(-1, 1) in 3-D
    for k in range(3):
        assert stats.kstest(b[:, k] / (r * bps.BPS_RADIUS), "uniform", args=(-1, 2)).pvalue > 1e-3


def test_basis_rejects_bad_arguments():
    with pytest.raises(ValueError, match="sampling"):
        make_basis(sampling="grid")
    with pytest.raises(ValueError, match="radius"):
        make_basis(radius=0.0)


# ---------------------------------------------------------------- encoding vs reference
@pytest.mark.parametrize("method", ["kdtree", "brute"])
@pytest.mark.parametrize("n_basis,n_points,seed", [
    (1, 1, 0), (5, 3, 1), (64, 100, 2), (300, 2000, 3), (4096, 500, 4), (2000, 3000, 5),
])
def test_encode_matches_reference(method, n_basis, n_points, seed):
    rng = np.random.default_rng(seed)
    basis = make_basis(n_basis, seed=seed)
    cloud = rng.normal(scale=0.04, size=(n_points, 3))
    enc = encode(cloud, basis, deltas=True, method=method)
    d_ref, _ = reference_dists(cloud, basis)
    assert enc.dists.shape == (1, n_basis) and enc.indices.shape == (1, n_basis)
    tol = 1e-12 if method == "kdtree" else 1e-6  # brute ranks in float32, re-measures in float64
    np.testing.assert_allclose(enc.dists[0], d_ref, rtol=0, atol=tol)
    # deltas point from the basis point to the cloud point it found, at that distance
    np.testing.assert_allclose(basis + enc.deltas[0], cloud[enc.indices[0]], atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(enc.deltas[0], axis=1), enc.dists[0], atol=1e-12)


def test_encode_batched_and_ragged_clouds():
    rng = np.random.default_rng(7)
    basis = make_basis(256, seed=7)
    batch = rng.normal(scale=0.05, size=(4, 300, 3))
    enc = encode(batch, basis)
    assert enc.dists.shape == (4, 256) and enc.deltas is None
    for i in range(4):
        np.testing.assert_allclose(enc.dists[i], reference_dists(batch[i], basis)[0], atol=1e-12)
    ragged = [batch[0], batch[1, :17]]
    enc2 = encode(ragged, basis, method="brute")
    np.testing.assert_allclose(enc2.dists[1], reference_dists(batch[1, :17], basis)[0], atol=1e-6)


def test_kdtree_and_brute_agree_at_full_size():
    rng = np.random.default_rng(11)
    basis = make_basis(seed=11)
    cloud = rng.normal(scale=0.03, size=(10_000, 3))
    a = encode(cloud, basis, method="kdtree").dists
    b = encode(cloud, basis, method="brute").dists
    np.testing.assert_allclose(a, b, atol=1e-6)


def test_encode_rejects_bad_input():
    basis = make_basis(8)
    with pytest.raises(ValueError, match=r"\(P, 3\)"):
        encode(np.zeros((4, 2)), basis)
    with pytest.raises(ValueError, match="NaN"):
        encode(np.full((4, 3), np.nan), basis)
    with pytest.raises(ValueError, match="basis"):
        encode(np.zeros((4, 3)), np.zeros((8, 2)))
    with pytest.raises(ValueError, match="method"):
        encode(np.zeros((4, 3)), basis, method="balltree")


# ---------------------------------------------------------------- surface samples
def test_sample_surface_on_a_box_is_area_weighted():
    # a 0.1 x 0.02 x 0.01 m box as 12 triangles: each face pair gets its share of the area
    a = np.array([0.1, 0.02, 0.01])
    corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], float) * a - a / 2
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = np.array([t for q in quads for t in ((q[0], q[1], q[2]), (q[0], q[2], q[3]))])
    p = sample_surface(corners, faces, n=40_000, seed=0)
    assert p.shape == (40_000, 3)
    on_face = np.isclose(np.abs(p), a / 2, atol=1e-15)  # (n, 3): which axis-face each point is on
    assert on_face.any(1).all() and (np.abs(p) <= a / 2 + 1e-15).all()
    area = np.array([a[1] * a[2], a[0] * a[2], a[0] * a[1]])
    frac = on_face.mean(0)
    np.testing.assert_allclose(frac, area / area.sum(), atol=0.01)
    assert sample_surface(corners, faces, n=100, seed=1).tobytes() == sample_surface(corners, faces, n=100, seed=1).tobytes()


def test_object_points_centred_on_centroid():
    from grabdata.objects import get_object

    p = object_points("cubesmall", n=5000, seed=0)
    obj = get_object("cubesmall")
    # a cube's surface samples average to its centroid
    np.testing.assert_allclose(p.mean(0), 0.0, atol=1e-3)
    assert np.linalg.norm(p, axis=1).max() < bps.BPS_RADIUS
    assert np.allclose(obj.centroid, [0, 0, 0.02], atol=1e-6)


# ---------------------------------------------------------------- cache
def test_cache_rotations_match_direct_encoding(tmp_path):
    rng = np.random.default_rng(5)
    cloud = rng.normal(scale=0.03, size=(800, 3))
    basis = make_basis(512, seed=5)
    R = np.stack([_rotation(rng) for _ in range(3)])
    cache = BPSCache(basis, points_fn=lambda name: cloud, cache_dir=tmp_path)
    got = cache.encode("blob", R)
    for t in range(3):
        direct = encode(cloud @ R[t].T, basis).dists[0]  # object rotated about its centroid (origin)
        np.testing.assert_allclose(got[t], direct, atol=1e-12)
    assert len(list(tmp_path.glob("blob_*.npy"))) == 3
    # a fresh cache reads the files back byte for byte; in memory it returns the same rows
    class NoQuery:
        def query(self, *a, **k):
            raise AssertionError("recomputed instead of reading the cache file")

    again = BPSCache(basis, points_fn=lambda name: cloud, cache_dir=tmp_path)
    pts, _, key = again._object("blob")
    again._objects["blob"] = (pts, NoQuery(), key)
    assert again.encode("blob", R).tobytes() == got.tobytes()
    assert cache.encode("blob", R[1]).tobytes() == got[1:2].tobytes()
    np.testing.assert_allclose(cache.encode("blob")[0], encode(cloud, basis).dists[0], atol=1e-12)


def test_cache_on_catalog_object():
    cache = BPSCache(make_basis(1024, seed=0), n_points=2000)
    d = cache.encode("apple")
    assert d.shape == (1, 1024) and (d > 0).all() and (d < 2 * bps.BPS_RADIUS).all()
    np.testing.assert_allclose(d[0], reference_dists(cache.points("apple"), cache.basis)[0], atol=1e-12)
    with pytest.raises(ValueError, match="rotations"):
        cache.encode("apple", np.eye(4))


def test_cache_keeps_at_most_max_entries():
    rng = np.random.default_rng(9)
    cloud = rng.normal(scale=0.03, size=(200, 3))
    cache = BPSCache(make_basis(64, seed=9), points_fn=lambda name: cloud, max_entries=2)
    R = np.stack([_rotation(rng) for _ in range(5)])
    first = cache.encode("blob", R)
    assert len(cache._enc) == 2
    np.testing.assert_array_equal(cache.encode("blob", R), first)  # evicted ones are recomputed, same bytes


# ---------------------------------------------------------------- distance field
def _exact_surface_dists(name: str, basis: np.ndarray, R: np.ndarray) -> np.ndarray:
    """|signed distance| of the object's surface at R.T b for each rotation: (T, N) metres."""
    from grabdata.objects import get_object
    from grabdata.objects.sdf import signed_distance

    obj = get_object(name)
    return np.stack([np.abs(signed_distance(obj.vertices, obj.faces, basis @ r + obj.centroid)) for r in R])


@pytest.fixture(scope="module")
def mug_field():
    return FieldBPS()  # the default basis and field; the mug (thin walls, a handle) is the hard case


def test_field_matches_exact_surface_distance(mug_field):
    rng = np.random.default_rng(21)
    R = np.stack([np.eye(3)] + [_rotation(rng) for _ in range(3)])
    got = mug_field.encode("mug", R)
    assert got.shape == (4, bps.N_BASIS) and got.dtype == np.float64
    err = np.abs(got - _exact_surface_dists("mug", mug_field.basis, R))
    # measured on the mug, apple and stanford bunny over random rotations: max 0.38-0.46 mm,
    # mean 0.07-0.09 mm, 99th percentile ~0.2 mm (tools/bench/grabnet.py reports them)
    assert err.max() < 1e-3
    assert err.mean() < 1.5e-4
    assert np.quantile(err, 0.99) < 4e-4


def test_field_close_to_sample_encoding(mug_field):
    # the 10,000-sample encoding is the surface distance plus the sampling gap (>= 0, up to ~3 mm on the mug)
    rng = np.random.default_rng(22)
    R = np.stack([_rotation(rng) for _ in range(2)])
    field = mug_field.encode("mug", R)
    samples = BPSCache(mug_field.basis).encode("mug", R)
    diff = samples - field
    assert diff.min() > -1e-3 and diff.max() < 4e-3 and abs(diff.mean()) < 5e-4  # measured: -0.006 mm .. 2.8 mm


def test_field_batching_is_exact(mug_field):
    rng = np.random.default_rng(23)
    R = np.stack([_rotation(rng) for _ in range(19)])  # not a multiple of the lookup chunk
    batch = mug_field.encode("mug", R)
    for t in (0, 7, 18):
        assert mug_field.encode("mug", R[t]).tobytes() == batch[t:t + 1].tobytes()
    assert mug_field.encode("mug", R[3:11]).tobytes() == batch[3:11].tobytes()
    np.testing.assert_array_equal(mug_field.encode("mug"), mug_field.encode("mug", np.eye(3)))


def test_field_is_deterministic_and_exact_on_a_cube():
    # a cube: the field is exact on its flat faces and within the bound around its edges and corners
    rng = np.random.default_rng(24)
    R = np.stack([_rotation(rng) for _ in range(3)])
    basis = make_basis(1024, seed=24)
    a, b = FieldBPS(basis), FieldBPS(basis)
    da, db = a.encode("cubesmall", R), b.encode("cubesmall", R)
    assert da.tobytes() == db.tobytes()
    for fa, fb in zip(a.field("cubesmall").levels, b.field("cubesmall").levels):
        assert all(x.tobytes() == y.tobytes() for x, y in zip(fa, fb))
    err = np.abs(da - _exact_surface_dists("cubesmall", basis, R))
    assert err.max() < 1e-3 and err.mean() < 1.5e-4


def test_field_float32_and_bad_input(mug_field):
    f32 = FieldBPS(mug_field.basis, dtype=np.float32)
    f32._fields["mug"] = mug_field.field("mug")  # share the built field
    d32 = f32.encode("mug")
    assert d32.dtype == np.float32
    np.testing.assert_allclose(d32, mug_field.encode("mug"), rtol=0, atol=1e-7)
    with pytest.raises(ValueError, match="orthonormal"):
        mug_field.encode("mug", 2 * np.eye(3))
    with pytest.raises(ValueError, match="rotations"):
        mug_field.encode("mug", np.eye(4))
    with pytest.raises(ValueError, match="ball"):
        FieldBPS(np.array([[0.2, 0.0, 0.0]]))


# ---------------------------------------------------------------- flat lookup vs brute force
def brute_surface_dists(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, block: int = 32) -> np.ndarray:
    """Unsigned distance from each point to the nearest of ALL triangles (Ericson's closest point, float64).

    The slow, obvious reference: (P, F) point-triangle pairs, no acceleration structure.
    """
    tri = np.asarray(vertices, np.float64)[np.asarray(faces)]
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    ab, ac = b - a, c - a
    out = np.empty(len(points))
    for s in range(0, len(points), block):
        p = np.asarray(points[s:s + block], np.float64)[:, None, :]  # (B, 1, 3)
        ap, bp, cp = p - a, p - b, p - c
        d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
        d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
        d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
        va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
        with np.errstate(divide="ignore", invalid="ignore"):
            denom = va + vb + vc
            v, w = vb / denom, vc / denom  # interior
            q = a + v[..., None] * ab + w[..., None] * ac
            regions = [
                ((d1 <= 0) & (d2 <= 0), np.broadcast_to(a, q.shape)),
                ((d3 >= 0) & (d4 <= d3), np.broadcast_to(b, q.shape)),
                ((d6 >= 0) & (d5 <= d6), np.broadcast_to(c, q.shape)),
                ((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + (d1 / (d1 - d3))[..., None] * ab),
                ((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + (d2 / (d2 - d6))[..., None] * ac),
                ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0),
                 b + ((d4 - d3) / ((d4 - d3) + (d5 - d6)))[..., None] * (c - b)),
            ]
        closest = q  # interior unless a vertex / edge region applies
        for mask, pt in reversed(regions):  # Ericson's order: the earlier regions win
            closest = np.where(mask[..., None], pt, closest)
        out[s:s + block] = np.sqrt(((p - closest) ** 2).sum(-1)).min(1)
    return out


def test_brute_reference_on_a_box():
    import trimesh

    box = trimesh.creation.box(extents=(0.06, 0.04, 0.02))
    h = np.array([0.03, 0.02, 0.01])
    rng = np.random.default_rng(30)
    p = rng.uniform(-0.08, 0.08, (300, 3))
    q = np.abs(p) - h
    exact = np.where((q <= 0).all(1), -q.max(1), np.linalg.norm(np.maximum(q, 0), axis=1))
    np.testing.assert_allclose(brute_surface_dists(box.vertices, box.faces, p), exact, atol=1e-12)


def test_flat_lookup_matches_the_octree_walk(mug_field):
    fld = mug_field.field("mug")
    p = make_basis(20_000, seed=31, sampling="uniform")  # everywhere in the ball, all depths
    u = ((p - fld.lo) / fld.spacing).astype(np.float32)
    xyz = [np.ascontiguousarray(u[:, k]) for k in range(3)]
    flat, walk = fld.lookup(*xyz), fld.query_grid_units(*xyz)
    assert np.abs(flat - walk).max() < 2e-6  # the same polynomials, re-expressed: float32 rounding only
    assert len(fld.levels) == 4


@pytest.mark.parametrize("lookup", ["flat", "octree"])
def test_field_bps_against_brute_force(mug_field, lookup):
    from grabdata.objects import get_object

    obj = get_object("mug")
    fb = FieldBPS(mug_field.basis, lookup=lookup)
    fb._fields["mug"] = mug_field.field("mug")
    rng = np.random.default_rng(32)
    pick = rng.choice(len(fb.basis), 160, replace=False)
    R = np.stack([np.eye(3), _rotation(rng), _rotation(rng), np.diag([-1.0, 1, 1]) @ _rotation(rng)])  # last: mirrored
    got = fb.encode("mug", R)[:, pick]
    exact = np.stack([brute_surface_dists(obj.vertices, obj.faces, fb.basis[pick] @ r + obj.centroid) for r in R])
    err = np.abs(got - exact)
    assert err.max() <= 5e-4, f"max error {err.max() * 1e3:.3f} mm"  # the stated bound: 0.5 mm
    assert err.mean() < 1.5e-4
