"""Rotations, forward kinematics and skinning against slow, obvious references."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from grabdata.models import lbs


def _random_axis_angle(n, rng, lo=0.0, hi=math.pi):
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = rng.uniform(lo, hi, size=(n, 1))
    return torch.tensor(axis * angle, dtype=torch.float64)


def _rodrigues_np(aa):
    """Textbook Rodrigues for one axis-angle (3,) -> (3, 3)."""
    t = np.linalg.norm(aa)
    if t == 0:
        return np.eye(3)
    k = aa / t
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(t) * K + (1 - math.cos(t)) * K @ K


# --- the convention --------------------------------------------------------------


def test_convention_z90():
    """+90 degrees about +z maps x-hat to y-hat: column vectors, x' = R x."""
    R = lbs.axis_angle_to_matrix(torch.tensor([0.0, 0.0, math.pi / 2], dtype=torch.float64))
    x = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    torch.testing.assert_close(R @ x, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), atol=1e-12, rtol=0)
    torch.testing.assert_close(R[:, 0], torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), atol=1e-12, rtol=0)
    q = lbs.axis_angle_to_quaternion(torch.tensor([0.0, 0.0, math.pi / 2], dtype=torch.float64))
    s = math.sqrt(0.5)
    torch.testing.assert_close(q, torch.tensor([s, 0, 0, s], dtype=torch.float64))  # wxyz
    T = lbs.make_transform(R, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    torch.testing.assert_close(T @ torch.tensor([1.0, 0, 0, 1], dtype=torch.float64), torch.tensor([0.0, 1, 1, 1], dtype=torch.float64), atol=1e-12, rtol=0)


def test_forward_kinematics_convention():
    """Rotating the root by +90 about z carries a child at +x to +y."""
    rest = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]]], dtype=torch.float64)
    aa = torch.zeros(1, 3, 3, dtype=torch.float64)
    aa[0, 0, 2] = math.pi / 2
    kin = lbs.forward_kinematics(lbs.axis_angle_to_matrix(aa), rest, [-1, 0, 1])
    expect = torch.tensor([[[0.0, 0, 0], [0, 1, 0], [0, 2, 0]]], dtype=torch.float64)
    torch.testing.assert_close(kin.joints, expect, atol=1e-12, rtol=0)
    # a vertex on the last bone goes with it
    v = lbs.linear_blend_skinning(torch.tensor([[[1.5, 0.0, 0.0]]], dtype=torch.float64), torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64), kin.rel_transforms)
    torch.testing.assert_close(v, torch.tensor([[[0.0, 1.5, 0.0]]], dtype=torch.float64), atol=1e-12, rtol=0)


# --- round trips -------------------------------------------------------------------


@pytest.mark.parametrize("lo,hi", [(0.0, 1e-9), (1e-9, 1e-3), (1e-3, 3.0), (3.0, math.pi - 1e-4), (math.pi - 1e-4, math.pi - 1e-9)])
def test_axis_angle_matrix_round_trip(lo, hi):
    aa = _random_axis_angle(500, np.random.default_rng(1), lo, hi)
    R = lbs.axis_angle_to_matrix(aa)
    ref = torch.tensor(np.stack([_rodrigues_np(a) for a in aa.numpy()]))
    torch.testing.assert_close(R, ref, atol=1e-13, rtol=0)
    torch.testing.assert_close(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(500, 3, 3), atol=1e-13, rtol=0)
    back = lbs.matrix_to_axis_angle(R)
    # near pi the axis sign is ambiguous: compare rotations, and the angle itself
    torch.testing.assert_close(lbs.axis_angle_to_matrix(back), R, atol=1e-12, rtol=0)
    torch.testing.assert_close(back.norm(dim=-1), aa.norm(dim=-1), atol=1e-7 if hi > 3 else 1e-12, rtol=0)
    if hi < 3.0:
        torch.testing.assert_close(back, aa, atol=1e-12, rtol=0)


def test_exact_half_turns():
    for axis in torch.eye(3, dtype=torch.float64):
        R = lbs.axis_angle_to_matrix(axis * math.pi)
        back = lbs.matrix_to_axis_angle(R)
        assert abs(back.norm().item() - math.pi) < 1e-12
        torch.testing.assert_close(lbs.axis_angle_to_matrix(back), R, atol=1e-12, rtol=0)


@pytest.mark.parametrize("lo,hi", [(0.0, 1e-6), (1e-6, 3.0), (3.0, math.pi)])
def test_quaternion_round_trips(lo, hi):
    aa = _random_axis_angle(400, np.random.default_rng(2), lo, hi)
    R = lbs.axis_angle_to_matrix(aa)
    q = lbs.matrix_to_quaternion(R)
    torch.testing.assert_close(q.norm(dim=-1), torch.ones(400, dtype=torch.float64))
    assert (q[:, 0] >= 0).all()
    torch.testing.assert_close(lbs.quaternion_to_matrix(q), R, atol=1e-13, rtol=0)
    q2 = lbs.axis_angle_to_quaternion(aa)
    torch.testing.assert_close(lbs.quaternion_to_matrix(q2), R, atol=1e-13, rtol=0)
    torch.testing.assert_close(lbs.axis_angle_to_matrix(lbs.quaternion_to_axis_angle(q2)), R, atol=1e-12, rtol=0)
    torch.testing.assert_close(lbs.quaternion_to_axis_angle(-q2), lbs.quaternion_to_axis_angle(q2))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-10, 10, allow_nan=False), min_size=6, max_size=6))
def test_6d_round_trip(values):
    d6 = torch.tensor(values, dtype=torch.float64)
    a1, a2 = d6[:3], d6[3:]
    if a1.norm() < 1e-3 or torch.linalg.cross(a1 / a1.norm(), a2).norm() < 1e-3:
        return  # degenerate: no frame to orthonormalise
    R = lbs.rotation_6d_to_matrix(d6)
    torch.testing.assert_close(R.T @ R, torch.eye(3, dtype=torch.float64), atol=1e-12, rtol=0)
    assert abs(torch.linalg.det(R).item() - 1) < 1e-12
    torch.testing.assert_close(R[:, 0], a1 / a1.norm())  # first column is a1's direction
    torch.testing.assert_close(lbs.rotation_6d_to_matrix(lbs.matrix_to_rotation_6d(R)), R, atol=1e-12, rtol=0)


def test_6d_columns():
    R = lbs.axis_angle_to_matrix(_random_axis_angle(10, np.random.default_rng(3)))
    d6 = lbs.matrix_to_rotation_6d(R)
    torch.testing.assert_close(d6[:, :3], R[:, :, 0])
    torch.testing.assert_close(d6[:, 3:], R[:, :, 1])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dtypes_kept(dtype):
    aa = _random_axis_angle(8, np.random.default_rng(4)).to(dtype)
    R = lbs.axis_angle_to_matrix(aa)
    for out in (R, lbs.matrix_to_axis_angle(R), lbs.matrix_to_quaternion(R), lbs.rotation_6d_to_matrix(lbs.matrix_to_rotation_6d(R))):
        assert out.dtype == dtype
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(lbs.axis_angle_to_matrix(lbs.matrix_to_axis_angle(R)), R, atol=tol, rtol=0)


# --- gradients ---------------------------------------------------------------------


def test_gradients_finite_at_identity_and_half_turn():
    for aa in (torch.zeros(2, 3, dtype=torch.float64), torch.tensor([[1e-5, 0, 0], [0, 0, math.pi - 1e-3]], dtype=torch.float64)):
        aa = aa.clone().requires_grad_(True)
        R = lbs.axis_angle_to_matrix(aa)
        (R * torch.arange(9.0, dtype=torch.float64).reshape(3, 3)).sum().backward()
        assert torch.isfinite(aa.grad).all()
        Rm = R.detach().requires_grad_(True)
        lbs.matrix_to_axis_angle(Rm).sum().backward()
        assert torch.isfinite(Rm.grad).all()
    # d R / d aa at 0 is the skew generator
    aa = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    jac = torch.autograd.functional.jacobian(lbs.axis_angle_to_matrix, aa)
    torch.testing.assert_close(jac[..., 2], lbs.skew(torch.tensor([0.0, 0, 1], dtype=torch.float64)))


def test_gradcheck():
    aa = _random_axis_angle(4, np.random.default_rng(5)).requires_grad_(True)
    assert torch.autograd.gradcheck(lbs.axis_angle_to_matrix, (aa,))
    assert torch.autograd.gradcheck(lambda x: lbs.matrix_to_axis_angle(lbs.axis_angle_to_matrix(x)), (aa.detach().clone().mul(0.9).requires_grad_(True),))
    d6 = torch.randn(4, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(0), requires_grad=True)
    assert torch.autograd.gradcheck(lbs.rotation_6d_to_matrix, (d6,))


# --- kinematics and skinning against a per-vertex loop ---------------------------


def _naive_fk(R, J, parents):
    """Per-joint recursion in numpy: (J, 3, 3), (J, 3) -> (J, 4, 4)."""
    G = []
    for j, p in enumerate(parents):
        L = np.eye(4)
        L[:3, :3] = R[j]
        L[:3, 3] = J[j] - (J[p] if p >= 0 else 0)
        G.append(L if p < 0 else G[p] @ L)
    return np.stack(G)


def _naive_lbs(v, W, G, J):
    """Per-vertex loop: v (V, 3), W (V, J), G (J, 4, 4), rest joints (J, 3)."""
    out = np.zeros_like(v)
    for i in range(len(v)):
        acc = np.zeros(3)
        for j in range(len(J)):
            p = G[j, :3, :3] @ (v[i] - J[j]) + G[j, :3, 3]
            acc += W[i, j] * p
        out[i] = acc
    return out


@pytest.mark.parametrize("B,V,J", [(1, 1, 1), (2, 7, 3), (3, 40, 16), (2, 120, 6)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_lbs_matches_naive_loop(B, V, J, dtype):
    rng = np.random.default_rng(B * 1000 + V * 10 + J)
    parents = [-1] + [int(rng.integers(0, j)) for j in range(1, J)]
    rest = rng.normal(size=(B, J, 3))
    aa = rng.normal(size=(B, J, 3))
    verts = rng.normal(size=(B, V, 3))
    W = rng.random((V, J)) ** 3
    W /= W.sum(1, keepdims=True)
    R = lbs.axis_angle_to_matrix(torch.tensor(aa, dtype=dtype))
    kin = lbs.forward_kinematics(R, torch.tensor(rest, dtype=dtype), parents)
    out = lbs.linear_blend_skinning(torch.tensor(verts, dtype=dtype), torch.tensor(W, dtype=dtype), kin.rel_transforms)
    assert out.dtype == dtype and out.shape == (B, V, 3)
    tol = 1e-4 if dtype == torch.float32 else 1e-10
    for b in range(B):
        G = _naive_fk(R[b].double().numpy(), rest[b], parents)
        np.testing.assert_allclose(kin.transforms[b].double().numpy(), G, atol=tol)
        np.testing.assert_allclose(kin.joints[b].double().numpy(), G[:, :3, 3], atol=tol)
        np.testing.assert_allclose(out[b].double().numpy(), _naive_lbs(verts[b], W, G, rest[b]), atol=tol)
    rel = lbs.relative_transforms(kin.transforms, torch.tensor(rest, dtype=dtype))
    torch.testing.assert_close(rel, kin.rel_transforms)
    # per-batch weights give the same result
    out_b = lbs.linear_blend_skinning(torch.tensor(verts, dtype=dtype), torch.tensor(W, dtype=dtype).expand(B, V, J), kin.rel_transforms)
    torch.testing.assert_close(out_b, out)


def test_skinning_gradients_flow():
    rng = np.random.default_rng(7)
    rest = torch.tensor(rng.normal(size=(1, 4, 3)))
    aa = torch.tensor(rng.normal(size=(1, 4, 3)), requires_grad=True)
    verts = torch.tensor(rng.normal(size=(1, 10, 3)), requires_grad=True)
    W = torch.full((10, 4), 0.25, dtype=torch.float64)
    kin = lbs.forward_kinematics(lbs.axis_angle_to_matrix(aa), rest, [-1, 0, 1, 1])
    lbs.linear_blend_skinning(verts, W, kin.rel_transforms).square().sum().backward()
    assert torch.isfinite(aa.grad).all() and aa.grad.abs().sum() > 0
    assert torch.isfinite(verts.grad).all()


# --- validation ---------------------------------------------------------------------


def test_bad_shapes_say_what_is_expected():
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        lbs.axis_angle_to_matrix(torch.zeros(4, 2))
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
        lbs.matrix_to_quaternion(torch.zeros(4, 3))
    with pytest.raises(ValueError, match="parents"):
        lbs.forward_kinematics(torch.eye(3).expand(1, 2, 3, 3), torch.zeros(1, 2, 3), [-1, 1])
    with pytest.raises(ValueError, match=r"weights must be \(V, J\)"):
        lbs.linear_blend_skinning(torch.zeros(1, 5, 3), torch.zeros(4, 2), torch.eye(4).expand(1, 2, 4, 4))
