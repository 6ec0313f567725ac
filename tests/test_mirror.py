"""Left-hand mirroring (grabdata.splits.mirror, frame_columns' mirrored rows): hands, objects, contact ids, BPS."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from grabdata.datasets import object_vertices
from grabdata.models.hand import HandModel
from grabdata.models.hand import mirror_axis_angle as torch_mirror
from grabdata.models.parts import CONTACT_IDS
from grabdata.objects import get_object
from grabdata.objects.sdf import signed_distance
from grabdata.splits.filters import counts_from_ids
from grabdata.splits.frames import SequenceArrays, frame_columns, select_frames
from grabdata.splits.mirror import MIRROR, mirror_axis_angle, mirror_points, mirror_rotation_matrix, swap_contact_ids

CONTACT = 0.0045  # m, the contact stage's default


def test_axis_angle_mirror_is_the_models_and_is_M_R_M():
    rng = np.random.default_rng(0)
    a = rng.normal(0, 1.0, (20, 45))
    np.testing.assert_array_equal(mirror_axis_angle(a), torch_mirror(torch.from_numpy(a)).numpy())
    np.testing.assert_array_equal(mirror_axis_angle(mirror_axis_angle(a)), a)
    r = a[:, :3]
    np.testing.assert_allclose(Rotation.from_rotvec(mirror_axis_angle(r)).as_matrix(),
                               mirror_rotation_matrix(Rotation.from_rotvec(r).as_matrix()), atol=1e-12)
    assert mirror_axis_angle(np.zeros((0, 3))).shape == (0, 3)
    with pytest.raises(ValueError, match="3n"):
        mirror_axis_angle(np.zeros((2, 4)))
    np.testing.assert_array_equal(mirror_points(np.array([[1.0, 2.0, 3.0]])), [[-1.0, 2.0, 3.0]])


def test_swap_contact_ids_maps_left_parts_to_right_parts():
    rng = np.random.default_rng(1)
    c = rng.integers(0, 100, (7, 56)).astype(np.int32)
    s = swap_contact_ids(c)
    assert s.dtype == c.dtype and s.sum() == c.sum()
    np.testing.assert_array_equal(swap_contact_ids(s), c)
    for left, right in (("L_Hand", "R_Hand"), ("L_Index1", "R_Index1"), ("L_Thumb3", "R_Thumb3"), ("L_Ring2", "R_Ring2")):
        np.testing.assert_array_equal(s[:, CONTACT_IDS[right]], c[:, CONTACT_IDS[left]])
        np.testing.assert_array_equal(s[:, CONTACT_IDS[left]], c[:, CONTACT_IDS[right]])
    np.testing.assert_array_equal(s[:, CONTACT_IDS["R_ForeArm"]], c[:, CONTACT_IDS["R_ForeArm"]])


def test_mirrored_left_hand_is_the_right_hand_vertex_for_vertex():
    rng = np.random.default_rng(2)
    B = 4
    go, pose = rng.normal(0, 0.8, (B, 3)), rng.normal(0, 0.3, (B, 45))
    tr, betas = rng.normal(0, 0.2, (B, 3)), rng.normal(0, 1.0, (B, 10))
    t = lambda a: torch.from_numpy(a)  # noqa: E731
    left = HandModel("left", dtype=torch.float64)(t(go), t(pose), t(tr), t(betas)).vertices.numpy()
    right = HandModel("right", dtype=torch.float64)(t(mirror_axis_angle(go)), t(mirror_axis_angle(pose)),
                                                    t(tr @ MIRROR), t(betas)).vertices.numpy()
    np.testing.assert_allclose(right, left @ MIRROR, atol=1e-10)


def _left_grasp(name: str):
    """Two frames of a left hand holding ``name``: frame 0 at rest, frame 1 lifted 2 cm, object centred in the fingers."""
    rng = np.random.default_rng(3)
    obj = get_object(name)
    hand = HandModel("left", dtype=torch.float64)
    go = np.array([[0.3, -1.2, 0.4]] * 2)
    pose = np.tile(rng.normal(0, 0.15, 45) + np.tile([0, 0, 0.5], 15), (2, 1))  # fingers curled a little
    tr = np.array([[0.1, 0.2, 0.8], [0.1, 0.2, 0.82]])
    betas = np.zeros((2, 10))
    verts = hand(*(torch.from_numpy(a) for a in (go, pose, tr, betas))).vertices.numpy()
    rot = np.array([[0.2, 0.5, -0.3]] * 2)
    R = Rotation.from_rotvec(rot).as_matrix()
    # the object's centroid at a point among the fingers: 15 mm from the palm side of the mean vertex
    target = verts.mean(1) + np.array([0.0, 0.0, -0.015])
    transl = target - R @ obj.centroid
    return obj, dict(global_orient=go, pose=pose, transl=tr, betas=betas), verts, rot, R, transl


def test_mirrored_grasp_touches_the_mirrored_object_where_the_original_did():
    name = "apple"
    obj, left, verts, rot, R, transl = _left_grasp(name)
    # the original: distances of the left hand's vertices to the object in the world
    world = np.einsum("tij,vj->tvi", R, obj.vertices) + transl[:, None]
    d_orig = np.stack([signed_distance(world[t], obj.faces, verts[t]) for t in range(2)])
    touching = np.abs(d_orig[1]) <= CONTACT
    assert touching.sum() >= 20  # the construction really touches
    # contact counts that make the LEFT hand a stable grasp in frame 1 (thumb + index, 60 vertices each)
    ids = np.zeros((2, len(obj.vertices)), np.int64)
    ids[:, :60], ids[:, 60:120] = CONTACT_IDS["L_Thumb1"], CONTACT_IDS["L_Index2"]  # both frames; frame 0 not lifted
    counts = counts_from_ids(ids)
    nan = {k: np.full_like(v, np.nan) for k, v in left.items()}
    seq = SequenceArrays(frames=np.arange(2, dtype=np.int32), counts=counts, rotation=rot, translation=transl,
                         centroid=obj.centroid, hands={"right": nan, "left": left})
    cand = select_frames(seq, mirror=True)
    assert cand["left"].kept.tolist() == [False, True] and not cand["right"].kept.any()
    assert cand["right"].reasons()[1] == "no_pose" and cand["left"].reasons()[0] == "lifted"
    basis = np.random.default_rng(4).uniform(-0.05, 0.05, (64, 3))

    def exact_bps(A):  # the definition bps_fn must meet: distance to the object's own centred surface at A.T b
        return np.stack([np.abs(signed_distance(obj.vertices - obj.centroid, obj.faces, basis @ a)) for a in A])

    row = frame_columns(seq, cand, exact_bps)
    assert row["mirrored"].tolist() == [True] and row["frame"].tolist() == [1]
    # the mirrored hand, as GrabNetDataset users pose it: HandModel("right") with the row's values as they are
    t = lambda k: torch.from_numpy(row[k].astype(np.float64))  # noqa: E731
    hv = HandModel("right", dtype=torch.float64)(t("global_orient"), t("hand_pose"), t("transl"), t("betas")).vertices[0].numpy()
    ov = object_vertices(name, row["object_rotation"][0], mirrored=True).astype(np.float64)
    d_mirr = signed_distance(ov, obj.faces[:, ::-1], hv)  # mirrored mesh: faces reversed to stay outward
    np.testing.assert_allclose(d_mirr, d_orig[1], atol=2e-5)  # float32 row values
    assert ((np.abs(d_mirr) <= CONTACT) == touching).mean() > 0.995
    # mirrored world geometry is the mirror of the original, centred on the mirrored centroid
    np.testing.assert_allclose(hv, (verts[1] - (R[1] @ obj.centroid + transl[1])) @ MIRROR, atol=2e-5)
    np.testing.assert_allclose(row["object_centroid"][0], (R[1] @ obj.centroid + transl[1]) @ MIRROR, atol=1e-6)
    # the BPS is that of the mirrored object
    bps_mirr = np.abs(signed_distance(ov, obj.faces[:, ::-1], basis))
    np.testing.assert_allclose(row["bps"][0], bps_mirr, atol=2e-6)
    assert not np.allclose(bps_mirr, exact_bps(R[1:])[0], atol=1e-3)  # and not the unmirrored one's


def test_object_vertices_shapes_and_mirror():
    obj = get_object("cubesmall")
    r = np.array([0.1, -0.4, 1.2])
    v = object_vertices("cubesmall", r)
    assert v.dtype == np.float32 and v.shape == obj.vertices.shape
    np.testing.assert_allclose(v, (obj.vertices - obj.centroid) @ Rotation.from_rotvec(r).as_matrix().T, atol=1e-6)
    vm = object_vertices("cubesmall", mirror_axis_angle(r), mirrored=True)
    np.testing.assert_allclose(vm, v @ MIRROR, atol=1e-6)  # M R M (M x) = M (R x)
    assert object_vertices("cubesmall", torch.zeros(5, 3)).shape == (5, len(obj.vertices), 3)
    with pytest.raises(ValueError, match="axis-angle"):
        object_vertices("cubesmall", np.zeros(4))
