"""S.9.1 frame filters, object-held-out splits and RefineNet noise, on constructed inputs with known answers."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from grabdata.models.parts import CONTACT_IDS
from grabdata.objects import list_objects
from grabdata.splits import (
    RULE_NAMES,
    FilterThresholds,
    FrameContacts,
    MANOParams,
    NoiseVariances,
    SplitConfig,
    SplitError,
    assign_split,
    check_disjoint,
    counts_from_ids,
    filter_frames,
    perturb,
)


# ---------------------------------------------------------------- filters
def _frame(**touch: int) -> np.ndarray:
    """One (56,) count row: name -> object vertices touching that part."""
    row = np.zeros(56, dtype=np.int32)
    for name, n in touch.items():
        row[CONTACT_IDS[name]] += n
    return row


# a stable grasp: thumb tip + index tip, 50 vertices each (the paper's minimum)
GOOD = dict(R_Thumb3=50, R_Index3=50)


@pytest.mark.parametrize("row,height,code", [
    (_frame(**GOOD), 0.10, 0),                                    # kept
    (_frame(), 0.10, 1),                                          # (i) right hand touches nothing
    (_frame(**GOOD, L_Index2=1), 0.10, 2),                        # (ii) one left-hand vertex
    (_frame(**GOOD, L_Hand=3), 0.10, 2),                          # (ii) left palm counts too
    (_frame(**GOOD), 0.0049, 3),                                  # (iii) lifted 4.9 mm only
    (_frame(**GOOD), 0.005, 0),                                   # (iii) exactly 5 mm is enough
    (_frame(**GOOD), -0.01, 3),                                   # (iii) lowered is not lifted
    (_frame(R_Thumb3=50, R_Index3=49), 0.10, 4),                  # (v) index has 49 < 50
    (_frame(R_Thumb1=20, R_Thumb2=20, R_Thumb3=10, R_Ring1=50), 0.10, 0),  # (v) summed over segments
    (_frame(R_Index3=200, R_Middle3=200), 0.10, 4),               # (iv) no thumb
    (_frame(R_Thumb3=500), 0.10, 4),                              # (iv) thumb alone
    (_frame(R_Thumb3=50, R_Hand=500), 0.10, 4),                   # (iv) palm is not a finger
    (_frame(R_Hand=5), 0.001, 3),                                 # first failing rule wins: (iii) before (iv)
    (_frame(L_Hand=5), 0.0, 1),                                   # (i) before (ii) and (iii)
])
def test_each_rule_on_constructed_frames(row, height, code):
    T = 2  # frame 0 rests at height 0, frame 1 is the case
    counts = np.stack([_frame(), row])
    res = filter_frames(FrameContacts(object_height=np.array([0.0, height]), right=counts, left=counts))
    assert res.code.dtype == np.int8 and res.code.shape == (T,)
    assert int(res.code[1]) == code
    assert bool(res.kept[1]) == (code == 0)
    assert res.reason(1) == ("kept" if code == 0 else RULE_NAMES[code - 1])


def test_passed_columns_and_summary():
    rows = [_frame(**GOOD), _frame(), _frame(**GOOD, L_Thumb1=9), _frame(R_Thumb3=60)]
    h = np.array([0.02, 0.02, 0.02, 0.0])
    counts = np.stack(rows)
    res = filter_frames(FrameContacts(h, counts, counts, initial_height=0.0))
    expected = np.array([
        [1, 1, 1, 1],
        [0, 1, 1, 0],
        [1, 0, 1, 1],
        [1, 1, 0, 0],
    ], bool)
    assert (res.passed == expected).all()
    assert res.code.tolist() == [0, 1, 2, 3]
    assert res.summary() == {"kept": 1, "right_contact": 1, "left_free": 1, "lifted": 1, "thumb_and_finger": 0}


def test_thresholds_are_parameters():
    counts = np.stack([_frame(), _frame(R_Thumb3=30, R_Index3=30, L_Index3=2)])
    frames = FrameContacts(np.array([0.0, 0.003]), counts, counts)
    assert filter_frames(frames).code[1] == 2
    loose = FilterThresholds(max_left_vertices=2, min_lift=0.002, min_finger_vertices=30)
    assert filter_frames(frames, loose).kept[1]
    # the paper's wording "different from its initial one": a 5 mm drop counts with absolute_lift
    down = FrameContacts(np.array([0.0, -0.006]), np.stack([_frame(), _frame(**GOOD)]), np.zeros((2, 56), np.int32))
    assert filter_frames(down).code[1] == 3
    assert filter_frames(down, FilterThresholds(absolute_lift=True)).kept[1]


def test_separate_hand_arrays_read_only_their_ids():
    # the right array's left-hand ids and the left array's right-hand ids are ignored
    right = np.stack([_frame(), _frame(**GOOD, L_Hand=100)])
    left = np.stack([_frame(), _frame(R_Hand=100)])
    res = filter_frames(FrameContacts(np.array([0.0, 0.01]), right, left))
    assert res.kept.tolist() == [False, True]


def test_counts_from_ids_matches_loop():
    rng = np.random.default_rng(0)
    ids = rng.integers(0, 56, size=(5, 300))
    c = counts_from_ids(ids)
    assert c.dtype == np.int32 and c.shape == (5, 56)
    for t in range(5):
        assert (c[t] == np.array([(ids[t] == k).sum() for k in range(56)])).all()
    with pytest.raises(ValueError, match="0..55"):
        counts_from_ids(np.array([[56]]))


def test_frame_contacts_rejects_bad_shapes():
    with pytest.raises(ValueError, match=r"\(T, 56\)"):
        FrameContacts(np.zeros(3), np.zeros((3, 55), np.int32), np.zeros((3, 56), np.int32))
    with pytest.raises(ValueError, match="non-negative integer"):
        FrameContacts(np.zeros(1), np.full((1, 56), 0.5), np.zeros((1, 56), np.int32))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 120), st.integers(0, 120), st.integers(0, 3),
                          st.integers(0, 2), st.floats(-0.02, 0.02)), min_size=1, max_size=12))
def test_filters_agree_with_a_per_frame_reading_of_the_rules(frames):
    rows, heights = [], []
    for thumb, index, palm, left, dh in frames:
        rows.append(_frame(R_Thumb2=thumb, R_Index1=index, R_Hand=palm, L_Middle3=left))
        heights.append(dh)
    counts = np.stack(rows)
    res = filter_frames(FrameContacts(np.array(heights), counts, counts, initial_height=0.0))
    for t, (thumb, index, palm, left, dh) in enumerate(frames):
        rules = [thumb + index + palm > 0, left == 0, dh >= 0.005 - 1e-12, thumb >= 50 and index >= 50]
        first = next((k + 1 for k, ok in enumerate(rules) if not ok), 0)
        assert res.code[t] == first


# ---------------------------------------------------------------- splits
def test_default_splits_are_the_papers():
    cfg = SplitConfig()
    s = cfg.splits()
    assert s["val"] == tuple(sorted(["apple", "toothbrush", "elephant", "hand"]))
    assert s["test"] == tuple(sorted(["mug", "wineglass", "camera", "binoculars", "fryingpan", "toothpaste"]))
    assert len(s["train"]) == 41 and len(list_objects()) == 51
    assert set(s["train"]) | set(s["val"]) | set(s["test"]) == set(list_objects())
    check_disjoint(s)
    assert assign_split("mug") == "test" and assign_split("apple") == "val" and assign_split("banana") == "train"


def test_splits_are_disjoint_and_validated():
    with pytest.raises(SplitError, match="'mug' in val and test"):
        SplitConfig(val=("mug",), test=("mug",))
    with pytest.raises(SplitError, match="unknown objects"):
        SplitConfig(val=("teacup",))
    with pytest.raises(SplitError, match="in no split"):
        assign_split("teacup")
    custom = SplitConfig(val=("a",), test=("b", "c"), objects=("a", "b", "c", "d", "e"))
    assert custom.train == ("d", "e") and custom.assign("c") == "test"


def test_random_split_is_seeded_and_disjoint():
    a, b = SplitConfig.random(seed=3), SplitConfig.random(seed=3)
    assert a == b and a != SplitConfig.random(seed=4)
    s = a.splits()
    assert (len(s["val"]), len(s["test"]), len(s["train"])) == (4, 6, 41)
    check_disjoint(s)
    with pytest.raises(SplitError, match="lower"):
        SplitConfig.random(n_val=40, n_test=20)


# ---------------------------------------------------------------- RefineNet noise
def test_noise_variances_are_recovered():
    B = 40_000
    rng = np.random.default_rng(1)
    gt = MANOParams(rng.normal(size=(B, 3)), rng.normal(size=(B, 45)), rng.normal(size=(B, 3)))
    noisy = perturb(gt, seed=7)
    v = NoiseVariances()
    assert (v.hand_pose, v.global_orient, v.transl) == (0.2, 0.004, 0.05)  # S.9.1, variances
    for k, var in (("hand_pose", 0.2), ("global_orient", 0.004), ("transl", 0.05)):
        e = getattr(noisy, k) - getattr(gt, k)
        assert abs(e.mean()) < 5 * np.sqrt(var / e.size)
        np.testing.assert_allclose(e.var(axis=0), var, rtol=0.05)  # every component, within 5 %
        assert abs(e.var() / var - 1) < 0.02


def test_noise_is_seeded_keeps_dtype_and_inputs():
    gt = MANOParams(np.zeros((8, 3), np.float32), np.zeros((8, 45), np.float32), np.zeros((8, 3), np.float32))
    a, b = perturb(gt, seed=2), perturb(gt, seed=2)
    assert a.hand_pose.dtype == np.float32 and a.hand_pose.tobytes() == b.hand_pose.tobytes()
    assert not np.array_equal(perturb(gt, seed=3).transl, a.transl)
    assert not gt.hand_pose.any()
    zero = perturb(gt, seed=2, variances=NoiseVariances(0.0, 0.0, 0.0))
    assert not zero.transl.any()
    with pytest.raises(ValueError, match=r"\(B, 45\)"):
        MANOParams(np.zeros((8, 3)), np.zeros((8, 48)), np.zeros((8, 3)))
    with pytest.raises(ValueError, match="sigma"):
        NoiseVariances(hand_pose=-1.0)
