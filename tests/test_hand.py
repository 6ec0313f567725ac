"""The open hand model: mesh validity, mirroring, parts, shape space, kinematics."""

import math

import numpy as np
import pytest
import torch
import trimesh

from grabdata.models import hand as handmod
from grabdata.models import lbs
from grabdata.models.hand import HandModel, build_template
from grabdata.models.parts import CONTACT_IDS, CONTACT_NAMES, hand_joint_contact_ids

F64 = torch.float64


@pytest.fixture(scope="module")
def right():
    return HandModel("right", dtype=F64)


@pytest.fixture(scope="module")
def left():
    return HandModel("left", dtype=F64)


def _mesh(model, out, b=0):
    return trimesh.Trimesh(out.vertices[b].detach().numpy(), model.faces.numpy(), process=False)


def _random_pose(model, B, seed):
    """Poses drawn uniformly inside the joint limits (right-hand ranges)."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = model.limit_lower.reshape(45), model.limit_upper.reshape(45)
    return lo + (hi - lo) * torch.rand(B, 45, generator=g, dtype=F64)


def _winding_number(mesh, points):
    """Generalised winding number (van Oosterom-Strackee solid angles): 1 inside, 0 outside."""
    tri = mesh.vertices[mesh.faces][None] - points[:, None, None]  # (P, F, 3, 3)
    a, b, c = tri[:, :, 0], tri[:, :, 1], tri[:, :, 2]
    la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
    num = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
    den = la * lb * lc + np.einsum("pfi,pfi->pf", a, b) * lc + np.einsum("pfi,pfi->pf", b, c) * la + np.einsum("pfi,pfi->pf", c, a) * lb
    return 2 * np.arctan2(num, den).sum(1) / (4 * np.pi)


def _self_intersections(mesh):
    """Number of (edge, triangle) pairs, sharing no vertex, where the edge pierces the triangle."""
    V, F = mesh.vertices, mesh.faces
    E = mesh.edges_unique
    elo, ehi = np.minimum(V[E[:, 0]], V[E[:, 1]]), np.maximum(V[E[:, 0]], V[E[:, 1]])
    T = V[F]
    tlo, thi = T.min(1), T.max(1)
    ei, ti = np.nonzero(np.all((elo[:, None] <= thi[None]) & (ehi[:, None] >= tlo[None]), axis=-1))
    keep = ~((F[ti] == E[ei, 0:1]).any(1) | (F[ti] == E[ei, 1:2]).any(1))
    ei, ti = ei[keep], ti[keep]
    p, q, a, b, c = V[E[ei, 0]], V[E[ei, 1]], T[ti, 0], T[ti, 1], T[ti, 2]
    n = np.cross(b - a, c - a)
    dp, dq = ((p - a) * n).sum(1), ((q - a) * n).sum(1)
    crosses = dp * dq < 0
    x = p + (dp / np.where(crosses, dp - dq, 1))[:, None] * (q - p)
    inside = np.ones(len(x), bool)
    for u, w in ((a, b), (b, c), (c, a)):
        inside &= (np.cross(w - u, x - u) * n).sum(1) > 0
    return int((crosses & inside).sum())


def _check_closed(mesh):
    assert mesh.is_watertight
    assert mesh.is_winding_consistent
    assert mesh.euler_number == 2
    assert mesh.volume > 0
    edges = np.sort(mesh.edges, axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert np.all(counts == 2)  # every edge has exactly two faces: manifold


# --- the template --------------------------------------------------------------------


def test_template_resolution_and_size(right):
    V, F = right.v_template.shape[0], right.faces.shape[0]
    assert 700 <= V <= 1300 and F == 2 * V - 4
    out = right()
    kp = out.keypoints[0]
    wrist_to_middle_tip = (kp[18] - kp[0]).norm().item()
    assert 0.18 <= wrist_to_middle_tip <= 0.195
    v = right.v_template.numpy()
    chain = build_template().chain
    knuckles = v[(v[:, 0] > 0.07) & (v[:, 0] < 0.082) & (chain != 4)]
    assert 0.08 <= np.ptp(knuckles[:, 1]) <= 0.095  # palm width, thumb excluded
    assert 0.02 <= np.ptp(knuckles[:, 2]) <= 0.035  # palm thickness


def test_template_deterministic():
    a = build_template()
    build_template.cache_clear()
    b = build_template()
    for x, y in zip(a, b):
        assert x.tobytes() == y.tobytes()


@pytest.mark.parametrize("side", ["right", "left"])
def test_mesh_closed_at_rest_and_posed(side, right, left):
    model = right if side == "right" else left
    _check_closed(_mesh(model, model()))
    pose = _random_pose(right, 3, seed=11)
    if side == "left":
        pose = handmod.mirror_axis_angle(pose)
    out = model(global_orient=torch.tensor([[0.3, -0.2, 1.0]] * 3, dtype=F64), hand_pose=pose)
    for b in range(3):
        _check_closed(_mesh(model, out, b))


def test_normals_point_outwards(right, left):
    for model in (right, left):
        mesh = _mesh(model, model())
        # the dorsal (+z) extreme vertex has an upward normal, the palmar one downward
        n = mesh.vertex_normals
        assert n[np.argmax(mesh.vertices[:, 2]), 2] > 0.5
        assert n[np.argmin(mesh.vertices[:, 2]), 2] < -0.3


def test_no_self_intersections(right, left):
    for model in (right, left):
        assert _self_intersections(_mesh(model, model())) == 0
        assert _self_intersections(_mesh(model, model(hand_pose=model.pose_mean[None]))) == 0


def test_joints_inside_the_mesh(right):
    out = right(hand_pose=_random_pose(right, 1, seed=3) * 0.5)
    mesh = _mesh(right, out)
    w = _winding_number(mesh, out.joints[0, 1:].numpy())  # the wrist sits on the cut
    np.testing.assert_allclose(w, 1.0, atol=1e-6)
    assert abs(_winding_number(mesh, np.array([[0.0, 0.0, 0.5]]))[0]) < 1e-6


# --- left is the mirror of right ------------------------------------------------------


def test_left_mirrors_right(right, left):
    flip = torch.tensor([-1.0, 1.0, 1.0], dtype=F64)
    pose = _random_pose(right, 2, seed=5)
    go = torch.tensor([[0.2, 0.5, -0.7], [1.0, 0.0, 0.3]], dtype=F64)
    tr = torch.tensor([[0.1, 0.2, 0.3], [-0.1, 0.0, 0.05]], dtype=F64)
    betas = torch.linspace(-1, 1, 20, dtype=F64).reshape(2, 10)
    r = right(global_orient=go, hand_pose=pose, transl=tr, betas=betas)
    lft = left(global_orient=handmod.mirror_axis_angle(go), hand_pose=handmod.mirror_axis_angle(pose), transl=tr * flip, betas=betas)
    torch.testing.assert_close(lft.vertices, r.vertices * flip, atol=1e-12, rtol=0)
    torch.testing.assert_close(lft.keypoints, r.keypoints * flip, atol=1e-12, rtol=0)
    for b in range(2):
        vr, vl = _mesh(right, r, b).volume, _mesh(left, lft, b).volume
        assert vr > 0 and vl > 0 and abs(vr - vl) < 1e-12
    # left limits and relaxed pose are the mirrored right ones
    torch.testing.assert_close(left.pose_mean, handmod.mirror_axis_angle(right.pose_mean))
    assert torch.all(left.limit_lower <= left.limit_upper)
    assert left.limit_penalty(handmod.mirror_axis_angle(pose)).abs().max() < 1e-20


# --- part labels ------------------------------------------------------------------------


@pytest.mark.parametrize("side", ["right", "left"])
def test_part_labels(side, right, left):
    model = right if side == "right" else left
    labels = model.part_labels.numpy()
    ids = hand_joint_contact_ids(side)
    assert labels.shape == (model.num_vertices,)
    assert set(np.unique(labels)) == set(ids)  # every part present, nothing else
    palm = CONTACT_IDS["R_Hand" if side == "right" else "L_Hand"]
    v = model.v_template.numpy()
    near_wrist = np.abs(v[:, 0]) < 0.01
    assert np.all(labels[near_wrist] == palm)
    tips = model.tip_vertices.numpy()
    prefix = "R_" if side == "right" else "L_"
    assert [CONTACT_NAMES[labels[t]] for t in tips] == [prefix + n for n in ("Thumb3", "Index3", "Middle3", "Ring3", "Pinky3")]


def test_contact_id_table():
    assert CONTACT_IDS["R_Hand"] == 22 and CONTACT_IDS["L_Hand"] == 21
    assert CONTACT_IDS["L_Index1"] == 26 and CONTACT_IDS["L_Thumb3"] == 40
    assert CONTACT_IDS["R_Index1"] == 41 and CONTACT_IDS["R_Thumb3"] == 55
    assert CONTACT_NAMES[0] == "None" and len(CONTACT_NAMES) == 56


# --- keypoints --------------------------------------------------------------------------


def test_fingertips_on_surface_at_the_tips(right):
    pose = _random_pose(right, 2, seed=8) * 0.6
    out = right(hand_pose=pose)
    for b in range(2):
        mesh = _mesh(right, out, b)
        tips = out.keypoints[b, 16:].numpy()
        dist = np.linalg.norm(mesh.vertices[None] - tips[:, None], axis=-1).min(1)
        assert dist.max() < 1e-12  # each tip is a mesh vertex, so on the surface
        distal = out.joints[b, [15, 3, 6, 12, 9]].numpy()  # thumb3, index3, middle3, ring3, pinky3
        d = np.linalg.norm(tips - distal, axis=1)
        assert np.all((d > 0.015) & (d < 0.035))
    # at rest each tip is its finger's farthest point from the wrist
    v = right.v_template.numpy()
    kp = right().keypoints[0].numpy()
    for k, c in enumerate((4, 0, 1, 3, 2)):  # thumb, index, middle, ring, pinky chains
        chain_v = v[build_template().chain == c]
        assert np.linalg.norm(kp[16 + k]) >= np.linalg.norm(chain_v, axis=1).max() - 0.003


def test_openpose_order():
    names = [handmod.KEYPOINT_NAMES[i] for i in handmod.OPENPOSE_FROM_MANO]
    assert names[:5] == ["Wrist", "Thumb1", "Thumb2", "Thumb3", "ThumbTip"]
    assert names[-4:] == ["Pinky1", "Pinky2", "Pinky3", "PinkyTip"]


# --- kinematics ---------------------------------------------------------------------------


def test_global_orient_and_transl(right):
    go = torch.tensor([[0.0, 0.0, math.pi / 2]], dtype=F64)
    t = torch.tensor([[0.1, -0.2, 0.3]], dtype=F64)
    out = right(global_orient=go, transl=t)
    R = lbs.axis_angle_to_matrix(go)[0]
    rest = right()
    torch.testing.assert_close(out.vertices[0], rest.vertices[0] @ R.T + t, atol=1e-12, rtol=0)
    torch.testing.assert_close(out.transforms[0, :, :3, 3], out.joints[0])


def test_flexion_curls_towards_the_palm(right, left):
    p = torch.zeros(1, 45, dtype=F64)
    p[0, 1] = 1.2  # index MCP, +y
    tip = right(hand_pose=p).keypoints[0, 17]
    assert tip[2] < -0.04  # right palm faces -z
    tip_l = left(hand_pose=handmod.mirror_axis_angle(p)).keypoints[0, 17]
    torch.testing.assert_close(tip_l, tip * torch.tensor([-1.0, 1, 1], dtype=F64))


@pytest.mark.parametrize("finger", range(5))
@pytest.mark.parametrize("joint", range(3))
def test_90_degree_bend_keeps_volume(right, finger, joint):
    j = 1 + 3 * finger + joint
    p = torch.zeros(1, 45, dtype=F64)
    axis = torch.tensor(handmod._flexion_axis(handmod._CHAINS[finger]), dtype=F64)
    p[0, 3 * (j - 1) : 3 * j] = axis * math.pi / 2
    rest, bent = _mesh(right, right()), _mesh(right, right(hand_pose=p))
    assert 0.95 < bent.volume / rest.volume < 1.05
    _check_closed(bent)
    if joint > 0:  # PIP / DIP (and thumb MCP / IP): the finger stays clear of itself
        assert _self_intersections(bent) == 0


def test_bent_finger_does_not_fold_into_itself(right):
    """Index PIP at 90 degrees: distal phalanx skin stays off the proximal bone."""
    p = torch.zeros(1, 45, dtype=F64)
    p[0, 3 * 1 + 1] = math.pi / 2
    out = right(hand_pose=p)
    J = out.joints[0].numpy()
    v = out.vertices[0].numpy()
    labels = right.part_labels.numpy()
    distal = v[labels == CONTACT_IDS["R_Index3"]]
    a, b = J[1], J[2]  # proximal bone, MCP -> PIP
    t = np.clip((distal - a) @ (b - a) / np.dot(b - a, b - a), 0, 1)
    d = np.linalg.norm(distal - (a + t[:, None] * (b - a)), axis=1)
    assert d.min() > 0.006  # more than most of the finger's radius


def test_fist_is_closed_and_keeps_volume(right):
    p = torch.zeros(1, 45, dtype=F64)
    for c in range(4):
        for k, ang in enumerate((1.4, 1.5, 1.0)):
            p[0, 3 * (3 * c + k) + 1] = ang
    mesh = _mesh(right, right(hand_pose=p))
    _check_closed(mesh)
    assert _self_intersections(mesh) == 0
    assert 0.93 < mesh.volume / _mesh(right, right()).volume < 1.02


# --- shape space ---------------------------------------------------------------------------


def _beta(k, value=1.0, B=1):
    b = torch.zeros(B, 10, dtype=F64)
    b[:, k] = value
    return b


def test_size_beta_scales_the_hand(right):
    out, rest = right(betas=_beta(0)), right()
    torch.testing.assert_close(out.vertices, rest.vertices * 1.06)
    torch.testing.assert_close(out.joints, rest.joints * 1.06)


def _finger_length(out, c):
    return (out.keypoints[0, 16 + (1, 2, 4, 3, 0)[c]] - out.joints[0, 1 + 3 * c]).norm().item()


def test_beta_directions_do_what_they_say(right):
    rest = right()
    chain = build_template().chain
    v0 = rest.vertices[0].numpy()
    palm = (v0[:, 0] > 0.02) & (v0[:, 0] < 0.06) & (chain != 4)

    def width(out):
        return np.ptp(out.vertices[0].numpy()[palm, 1])

    def thick(out):
        return np.ptp(out.vertices[0].numpy()[palm, 2])

    def radius(out, c, joint):
        v = out.vertices[0].numpy()[chain == c]
        J = out.joints[0].numpy()
        a, b = J[1 + 3 * c + joint], J[2 + 3 * c + joint]
        mid = (a + b) / 2
        near = np.linalg.norm(v - mid, axis=1) < 0.012
        return np.linalg.norm(v[near] - mid, axis=1).mean()

    o = right(betas=_beta(1))
    assert width(o) / width(rest) > 1.04 and abs(_finger_length(o, 1) - _finger_length(rest, 1)) < 1e-9
    o = right(betas=_beta(2))
    assert (o.joints[0, 4, 0] / rest.joints[0, 4, 0]).item() == pytest.approx(1.06)
    o = right(betas=_beta(3))
    assert thick(o) / thick(rest) > 1.07
    o = right(betas=_beta(4))
    for c in range(4):
        assert _finger_length(o, c) / _finger_length(rest, c) == pytest.approx(1.06, rel=0.01)
    assert _finger_length(o, 4) == pytest.approx(_finger_length(rest, 4))
    torch.testing.assert_close(o.joints[0, 1 + 3 * np.arange(5)], rest.joints[0, 1 + 3 * np.arange(5)])
    o = right(betas=_beta(5))
    assert radius(o, 1, 0) / radius(rest, 1, 0) == pytest.approx(1.08, rel=0.02)
    torch.testing.assert_close(o.joints, rest.joints)
    o = right(betas=_beta(6))
    assert _finger_length(o, 4) / _finger_length(rest, 4) == pytest.approx(1.07, rel=0.01)
    o = right(betas=_beta(7))
    assert radius(o, 4, 1) / radius(rest, 4, 1) > 1.05
    o = right(betas=_beta(8))
    assert _finger_length(o, 0) > _finger_length(rest, 0) and _finger_length(o, 3) < _finger_length(rest, 3)
    o = right(betas=_beta(9))
    assert _finger_length(o, 2) / _finger_length(rest, 2) == pytest.approx(1.08, rel=0.01)
    # every direction keeps the wrist at the origin and the mesh closed
    for k in range(10):
        o = right(betas=_beta(k, 2.0))
        assert o.joints[0, 0].abs().max() < 1e-12
        _check_closed(_mesh(right, o))


def test_joints_follow_shape(right):
    """Joints stay at their ring centres under every beta (no regressor drift)."""
    chain = build_template().chain
    for k in range(10):
        out = right(betas=_beta(k, 2.0))
        v, J = out.vertices[0].numpy(), out.joints[0].numpy()
        for c in range(4):
            pip = J[2 + 3 * c]
            a = J[3 + 3 * c] - pip
            a /= np.linalg.norm(a)
            cv = v[chain == c]
            ring = cv[np.abs((cv - pip) @ a) < 0.002]
            off = ring.mean(0) - pip
            assert np.linalg.norm(off - (off @ a) * a) < 0.0015


# --- pose prior and limits ------------------------------------------------------------------


def test_pose_prior_and_limits(right):
    mean = right.pose_mean[None]
    assert right.pose_prior(mean).item() == pytest.approx(0.0)
    pose = _random_pose(right, 4, seed=2).requires_grad_(True)
    pen = right.pose_prior(pose)
    assert pen.shape == (4,) and (pen > 0).all()
    pen.sum().backward()
    assert torch.isfinite(pose.grad).all()
    assert (right.limit_penalty(pose.detach()) == 0).all()
    assert (right.limit_lower <= right.pose_mean.reshape(15, 3)).all()
    assert (right.pose_mean.reshape(15, 3) <= right.limit_upper).all()
    over = torch.zeros(1, 45, dtype=F64)
    over[0, 1] = 2.6  # index MCP flexion, past its 1.6 rad limit
    assert right.limit_penalty(over).item() == pytest.approx((2.6 - 1.6) ** 2)
    full = torch.diag(right.pose_precision)
    torch.testing.assert_close(handmod.pose_prior_penalty(pose.detach(), right.pose_mean, full), right.pose_prior(pose.detach()))


def test_relaxed_hand_mean(right):
    relaxed = HandModel("right", dtype=F64, flat_hand_mean=False)
    torch.testing.assert_close(relaxed().vertices, right(hand_pose=right.pose_mean[None]).vertices)


# --- autograd, dtypes, validation -----------------------------------------------------------


def test_gradients_flow(right):
    go = torch.tensor([[0.1, 0.2, 0.3]], dtype=F64, requires_grad=True)
    hp = (_random_pose(right, 1, seed=1) * 0.5).requires_grad_(True)
    tr = torch.zeros(1, 3, dtype=F64, requires_grad=True)
    be = torch.zeros(1, 10, dtype=F64, requires_grad=True)
    out = right(global_orient=go, hand_pose=hp, transl=tr, betas=be)
    (out.vertices.square().sum() + out.keypoints.square().sum()).backward()
    for x in (go, hp, tr, be):
        assert torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0
    assert (hp.grad.reshape(15, 3).abs().sum(1) > 0).all()  # every joint moves something


def test_float32_default_and_float64_on_request():
    m32 = HandModel()
    out = m32(hand_pose=torch.zeros(2, 45))
    assert m32.v_template.dtype == torch.float32 and out.vertices.dtype == torch.float32
    assert out.vertices.shape == (2, m32.num_vertices, 3)
    assert out.joints.shape == (2, 16, 3) and out.keypoints.shape == (2, 21, 3)
    m64 = HandModel(dtype=F64)
    torch.testing.assert_close(out.vertices.double(), m64(hand_pose=torch.zeros(2, 45, dtype=F64)).vertices, atol=1e-6, rtol=0)
    assert tuple(m64.parents.tolist()) == handmod.PARENTS


def test_bad_input_names_the_expected_shape(right):
    with pytest.raises(ValueError, match=r"hand_pose must have shape \(1, 45\)"):
        right(global_orient=torch.zeros(1, 3), hand_pose=torch.zeros(1, 15, 3))
    with pytest.raises(ValueError, match="betas must have shape"):
        right(betas=torch.zeros(1, 11))
    with pytest.raises(ValueError, match='side must be "right" or "left"'):
        HandModel("both")
