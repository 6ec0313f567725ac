"""Adapters for licensed model files: the restricted unpickler; MANO / SMPL-X forward vs a naive reference."""

import io
import os
import pickle
import struct

import numpy as np
import pytest
import scipy.sparse
import torch
from scipy.spatial.transform import Rotation

from grabdata.models import adapters
from grabdata.models.adapters import AdapterError, from_mano_pkl, from_smplx_npz, load_mano_pkl
from grabdata.models.body import PARENTS as SMPLX_PARENTS
from grabdata.models.hand import PARENTS as MANO_PARENTS

F64 = torch.float64
ROOT = 4294967295  # the root's "parent" in MANO / SMPL kintree tables (uint32 -1)


# --- writing Python-2-style pickles --------------------------------------------------


class Global:
    """A module-level name as a Python-2 pickle names it (written with the GLOBAL opcode)."""

    def __init__(self, module, name):
        self.module, self.name = module, name

    def __call__(self, *args):  # the pickler only checks that a reduce function is callable
        raise TypeError("a stand-in, never called")


class Obj:
    """An object pickled as ``func(*args)`` then ``BUILD state`` (``func`` a Global)."""

    def __init__(self, func, args, state=None):
        self.func, self.args, self.state = func, args, state

    def __reduce__(self):
        return (self.func, self.args) if self.state is None else (self.func, self.args, self.state)


class NewObj:
    """A new-style instance: ``cls.__new__(cls)`` (NEWOBJ) then ``BUILD state``, as protocol 2 writes it."""

    def __init__(self, cls, state):
        self.cls, self.state = cls, state


class Py2Pickler(pickle._Pickler):
    """Writes what Python 2's cPickle wrote at protocol 2: str as BINSTRING, globals by name."""

    dispatch = pickle._Pickler.dispatch.copy()

    def save_py2_str(self, obj):
        n = len(obj)
        self.write((pickle.SHORT_BINSTRING + bytes([n]) if n < 256 else pickle.BINSTRING + struct.pack("<i", n)) + obj)
        self.memoize(obj)

    def save_global_name(self, obj):
        self.write(pickle.GLOBAL + f"{obj.module}\n{obj.name}\n".encode())
        self.memoize(obj)

    def save_newobj(self, obj):
        self.save(obj.cls)
        self.save(())
        self.write(pickle.NEWOBJ)
        self.memoize(obj)
        self.save(obj.state)
        self.write(pickle.BUILD)

    dispatch[bytes] = save_py2_str
    dispatch[Global] = save_global_name
    dispatch[NewObj] = save_newobj


def py2_pickle(obj) -> bytes:
    buf = io.BytesIO()
    Py2Pickler(buf, protocol=2).dump(obj)
    return buf.getvalue()


def py2_dtype(dt):
    dt = np.dtype(dt)
    return Obj(Global("numpy", "dtype"), (dt.str[1:].encode(), 0, 1), (3, dt.str[0].encode(), None, None, None, -1, -1, 0))


def py2_array(a):
    """An ndarray as numpy under Python 2 pickled it."""
    a = np.ascontiguousarray(a)
    state = (1, a.shape, py2_dtype(a.dtype), False, a.tobytes())
    return Obj(Global("numpy.core.multiarray", "_reconstruct"), (Global("numpy", "ndarray"), (0,), b"b"), state)


def py2_chumpy(a):
    state = {b"x": py2_array(a), b"_dirty_vars": Obj(Global("__builtin__", "set"), ([],)), b"_itr": None,
             b"_depends_on_deps": {}, b"_make_dense": False, b"_make_sparse": False}  # fmt: skip
    return NewObj(Global("chumpy.ch", "Ch"), state)


def py2_csc(m):
    m = scipy.sparse.csc_matrix(m)
    state = {b"_shape": m.shape, b"maxprint": 50, b"format": b"csc", b"data": py2_array(m.data),
             b"indices": py2_array(m.indices), b"indptr": py2_array(m.indptr)}  # fmt: skip
    return NewObj(Global("scipy.sparse.csc", "csc_matrix"), state)


# --- a tiny MANO-like and SMPL-X-like model ---------------------------------------------


def _tiny_lbs_arrays(J, V, K, seed):
    rng = np.random.default_rng(seed)
    v = rng.normal(scale=0.05, size=(V, 3))
    W = rng.random((V, J)) ** 4
    W /= W.sum(1, keepdims=True)
    jreg = rng.random((J, V)) * (rng.random((J, V)) < 0.4)
    jreg[:, 0] += 1e-3
    jreg /= jreg.sum(1, keepdims=True)
    return {
        "v_template": v,
        "f": rng.integers(0, V, size=(2 * V, 3)).astype(np.uint32),
        "weights": W,
        "J_regressor": jreg,
        "shapedirs": rng.normal(scale=0.01, size=(V, 3, K)),
        "posedirs": rng.normal(scale=0.01, size=(V, 3, 9 * (J - 1))),
    }


def _kintree(parents):
    return np.array([[ROOT] + list(parents[1:]), list(range(len(parents)))], dtype=np.int64)


@pytest.fixture(scope="module")
def mano_arrays():
    a = _tiny_lbs_arrays(16, 24, 10, seed=0)
    rng = np.random.default_rng(1)
    a["kintree_table"] = _kintree(MANO_PARENTS)
    a["hands_components"] = np.linalg.qr(rng.normal(size=(45, 45)))[0]
    a["hands_mean"] = rng.normal(scale=0.1, size=45)
    return a


@pytest.fixture()
def mano_pkl(tmp_path, mano_arrays):
    a = mano_arrays
    model = {
        b"v_template": py2_array(a["v_template"]),
        b"f": py2_array(a["f"]),
        b"weights": py2_array(a["weights"]),
        b"kintree_table": py2_array(a["kintree_table"]),
        b"J_regressor": py2_csc(a["J_regressor"]),
        b"shapedirs": py2_chumpy(a["shapedirs"]),
        b"posedirs": py2_array(a["posedirs"]),
        b"hands_components": py2_array(a["hands_components"]),
        b"hands_mean": py2_array(a["hands_mean"]),
        b"J": py2_array(a["J_regressor"] @ a["v_template"]),
        b"bs_style": b"lbs",
        b"bs_type": b"lrotmin",
    }
    path = tmp_path / "MANO_RIGHT.pkl"
    path.write_bytes(py2_pickle(model))
    return path


@pytest.fixture(scope="module")
def smplx_arrays():
    a = _tiny_lbs_arrays(55, 80, 20, seed=2)  # 10 shape + 10 expression directions
    rng = np.random.default_rng(3)
    a["kintree_table"] = _kintree(SMPLX_PARENTS)
    a["hands_meanl"] = rng.normal(scale=0.1, size=45)
    a["hands_meanr"] = rng.normal(scale=0.1, size=45)
    a["hands_componentsl"] = np.eye(45)
    a["hands_componentsr"] = np.eye(45)
    return a


@pytest.fixture()
def smplx_npz(tmp_path, smplx_arrays):
    path = tmp_path / "SMPLX_NEUTRAL.npz"
    np.savez(path, **smplx_arrays)
    return path


# --- a slow, obvious reference ------------------------------------------------------------


def naive_lbs(a, parents, pose, betas, transl, expression=None, expr_start=None):
    """smplx's forward pass written out per joint and per vertex in float64 numpy.

    pose: (J, 3) axis-angles; betas: (k,); transl: (3,). Returns vertices (V, 3), joints (J, 3).
    """
    V, J = len(a["v_template"]), len(parents)
    v = a["v_template"] + a["shapedirs"][:, :, : len(betas)] @ betas
    if expression is not None:
        v = v + a["shapedirs"][:, :, expr_start : expr_start + len(expression)] @ expression
    rest = a["J_regressor"] @ v
    R = [Rotation.from_rotvec(p).as_matrix() for p in pose]
    feature = np.concatenate([(R[j] - np.eye(3)).ravel() for j in range(1, J)])
    v = v + a["posedirs"] @ feature
    G = []
    for j in range(J):
        local = np.eye(4)
        local[:3, :3] = R[j]
        local[:3, 3] = rest[j] - (rest[parents[j]] if j else 0)
        G.append(local if j == 0 else G[parents[j]] @ local)
    out = np.zeros((V, 3))
    for i in range(V):
        T = np.zeros((4, 4))
        for j in range(J):
            A = G[j].copy()
            A[:3, 3] -= G[j][:3, :3] @ rest[j]
            T += a["weights"][i, j] * A
        out[i] = (T @ np.append(v[i], 1.0))[:3]
    joints = np.array([g[:3, 3] for g in G])
    return out + transl, joints + transl


# --- the restricted unpickler -------------------------------------------------------------


def test_mano_pkl_loads_without_chumpy(mano_pkl, mano_arrays):
    d = load_mano_pkl(mano_pkl)
    assert set(adapters.MANO_KEYS) <= set(d)
    assert scipy.sparse.issparse(d["J_regressor"]) and d["J_regressor"].format == "csc"
    assert np.array_equal(d["J_regressor"].toarray(), mano_arrays["J_regressor"])
    assert isinstance(d["shapedirs"], np.ndarray) and np.array_equal(d["shapedirs"], mano_arrays["shapedirs"])
    assert np.array_equal(d["f"], mano_arrays["f"]) and d["f"].dtype == np.uint32
    assert d["bs_style"] == "lbs"


def test_protocol_0_objects_load(tmp_path):
    """Protocols 0 and 1 build new-style objects through copy_reg._reconstructor."""
    a = np.arange(12.0).reshape(4, 3)
    ch = Obj(Global("copy_reg", "_reconstructor"), (Global("chumpy.ch", "Ch"), Global("__builtin__", "object"), None),
             {b"x": py2_array(a)})  # fmt: skip
    path = tmp_path / "p0.pkl"
    path.write_bytes(py2_pickle({b"shapedirs": ch}))
    assert np.array_equal(load_mano_pkl(path)["shapedirs"], a)
    # ... but only for the stand-ins, never for an arbitrary class
    evil = Obj(Global("copy_reg", "_reconstructor"), (Global("__builtin__", "object"), Global("__builtin__", "object"), None))
    path.write_bytes(py2_pickle({b"x": evil}))
    with pytest.raises(AdapterError, match="_reconstructor"):
        load_mano_pkl(path)


def test_python3_pickle_of_numpy_also_loads(tmp_path):
    path = tmp_path / "py3.pkl"
    arr = np.arange(6.0).reshape(2, 3)
    path.write_bytes(pickle.dumps({"v_template": arr, "n": np.float64(2.5)}, protocol=2))
    d = load_mano_pkl(path)
    assert np.array_equal(d["v_template"], arr) and d["n"] == 2.5


class _Evil:
    def __init__(self, command):
        self.command = command

    def __reduce__(self):
        return (os.system, (self.command,))


@pytest.mark.parametrize("how", ["py2_global", "py3_reduce"])
def test_code_in_a_pickle_is_refused_and_not_run(tmp_path, how):
    marker = tmp_path / "pwned"
    command = f"touch {marker}"
    path = tmp_path / "MANO_RIGHT.pkl"
    if how == "py2_global":
        data = py2_pickle({b"v_template": py2_array(np.zeros((3, 3))), b"f": Obj(Global("os", "system"), (command.encode(),))})
        refused = "os.system"
    else:
        data = pickle.dumps({"v_template": np.zeros(3), "f": _Evil(command)}, protocol=2)
        refused = f"{os.system.__module__}.system"  # posix.system on Linux
    path.write_bytes(data)
    with pytest.raises(AdapterError, match=refused) as err:
        load_mano_pkl(path)
    assert str(path) in str(err.value) and "Nothing was executed" in str(err.value)
    assert isinstance(err.value, ValueError)
    assert not marker.exists()
    with pytest.raises(AdapterError):
        from_mano_pkl(path)
    assert not marker.exists()


@pytest.mark.parametrize(
    "module, name",
    [("builtins", "eval"), ("__builtin__", "getattr"), ("subprocess", "Popen"), ("chumpy.ch_ops", "add"), ("numpy", "load")],
)
def test_any_other_global_is_refused(tmp_path, module, name):
    path = tmp_path / "m.pkl"
    path.write_bytes(py2_pickle({b"x": Obj(Global(module, name), (b"1",))}))
    with pytest.raises(AdapterError, match="refused to unpickle global"):
        load_mano_pkl(path)


def test_object_arrays_and_subtypes_are_refused(tmp_path):
    path = tmp_path / "m.pkl"
    path.write_bytes(pickle.dumps({"x": np.array([{"a": 1}], dtype=object)}, protocol=2))
    with pytest.raises(AdapterError, match="object arrays"):
        load_mano_pkl(path)
    path.write_bytes(pickle.dumps({"x": np.ma.masked_array([1.0, 2.0])}, protocol=2))
    with pytest.raises(AdapterError, match="refused"):
        load_mano_pkl(path)


def test_bad_files_name_the_file(tmp_path):
    with pytest.raises(AdapterError, match="no such file"):
        load_mano_pkl(tmp_path / "missing.pkl")
    bad = tmp_path / "broken.pkl"
    bad.write_bytes(b"\x80\x02}q\x00(U")  # truncated
    with pytest.raises(AdapterError, match="broken.pkl"):
        load_mano_pkl(bad)
    notdict = tmp_path / "list.pkl"
    notdict.write_bytes(pickle.dumps([1, 2], protocol=2))
    with pytest.raises(AdapterError, match="expected a pickled dict"):
        load_mano_pkl(notdict)
    partial = tmp_path / "partial.pkl"
    partial.write_bytes(py2_pickle({b"v_template": py2_array(np.zeros((3, 3)))}))
    with pytest.raises(AdapterError, match=r"partial.pkl: missing model arrays \['f', 'weights'"):
        from_mano_pkl(partial)
    with pytest.raises(AdapterError, match="no such file"):
        from_smplx_npz(tmp_path / "missing.npz")
    notnpz = tmp_path / "x.npz"
    notnpz.write_bytes(b"not a zip")
    with pytest.raises(AdapterError, match="x.npz"):
        from_smplx_npz(notnpz)


# --- MANO forward --------------------------------------------------------------------------


def test_mano_forward_equals_naive(mano_pkl, mano_arrays):
    model = from_mano_pkl(mano_pkl, dtype=F64)
    assert model.side == "right" and model.num_vertices == 24
    g = torch.Generator().manual_seed(0)
    B = 3
    go, hp = 0.5 * torch.randn(B, 3, generator=g, dtype=F64), 0.5 * torch.randn(B, 45, generator=g, dtype=F64)
    tr, betas = torch.randn(B, 3, generator=g, dtype=F64), torch.randn(B, 7, generator=g, dtype=F64)
    out = model(global_orient=go, hand_pose=hp, transl=tr, betas=betas)
    assert out.vertices.shape == (B, 24, 3) and out.joints.shape == (B, 16, 3) and out.keypoints.shape == (B, 21, 3)
    for b in range(B):
        pose = torch.cat([go[b], hp[b]]).reshape(16, 3).numpy()
        v, j = naive_lbs(mano_arrays, MANO_PARENTS, pose, betas[b].numpy(), tr[b].numpy())
        assert np.allclose(out.vertices[b].numpy(), v, atol=1e-12)
        assert np.allclose(out.joints[b].numpy(), j, atol=1e-12)
        assert np.allclose(out.keypoints[b, 16:].numpy(), v[model.tip_vertices.numpy()], atol=1e-12)
    assert np.allclose(out.transforms[..., :3, 3].numpy(), out.joints.numpy())


def test_mano_hand_mean_pca_labels_and_side(mano_pkl, mano_arrays, tmp_path):
    relaxed = from_mano_pkl(mano_pkl, dtype=F64, flat_hand_mean=False)
    flat = from_mano_pkl(mano_pkl, dtype=F64)
    mean = torch.tensor(mano_arrays["hands_mean"], dtype=F64)[None]
    assert torch.allclose(relaxed().vertices, flat(hand_pose=mean).vertices)
    c = torch.randn(2, 6, generator=torch.Generator().manual_seed(1), dtype=F64)
    assert torch.allclose(flat.pose_from_pca(c), c @ torch.tensor(mano_arrays["hands_components"][:6]))
    assert set(flat.part_labels.tolist()) <= {22, *range(41, 56)}
    left_path = tmp_path / "MANO_LEFT.pkl"
    left_path.write_bytes(mano_pkl.read_bytes())
    left = from_mano_pkl(left_path)
    assert left.side == "left" and set(left.part_labels.tolist()) <= {21, *range(26, 41)}
    assert left().vertices.dtype == torch.float32


def test_mano_gradients_and_bad_shapes(mano_pkl):
    model = from_mano_pkl(mano_pkl, dtype=F64)
    hp = torch.zeros(2, 45, dtype=F64, requires_grad=True)
    model(hand_pose=hp).vertices.square().sum().backward()
    assert torch.isfinite(hp.grad).all() and hp.grad.abs().sum() > 0
    with pytest.raises(ValueError, match=r"hand_pose must have shape \(1, 45\)"):
        model(hand_pose=torch.zeros(1, 44))
    with pytest.raises(ValueError, match=r"betas must have shape \(1, k\) with k <= 10"):
        model(betas=torch.zeros(1, 11))


# --- SMPL-X forward ------------------------------------------------------------------------


def test_smplx_forward_equals_naive(smplx_npz, smplx_arrays):
    model = from_smplx_npz(smplx_npz, dtype=F64)
    assert model.num_vertices == 80 and model.shapedirs.shape[2] == 10 and model.expr_dirs.shape[2] == 10
    g = torch.Generator().manual_seed(2)
    B = 2
    kw = {
        "global_orient": 0.4 * torch.randn(B, 3, generator=g, dtype=F64),
        "body_pose": 0.4 * torch.randn(B, 63, generator=g, dtype=F64),
        "left_hand_pose": 0.4 * torch.randn(B, 45, generator=g, dtype=F64),
        "right_hand_pose": 0.4 * torch.randn(B, 45, generator=g, dtype=F64),
        "transl": torch.randn(B, 3, generator=g, dtype=F64),
        "betas": torch.randn(B, 10, generator=g, dtype=F64),
        "jaw_pose": 0.2 * torch.randn(B, 3, generator=g, dtype=F64),
        "leye_pose": 0.2 * torch.randn(B, 3, generator=g, dtype=F64),
        "reye_pose": 0.2 * torch.randn(B, 3, generator=g, dtype=F64),
        "expression": torch.randn(B, 5, generator=g, dtype=F64),
    }
    out = model(**kw)
    assert out.vertices.shape == (B, 80, 3) and out.joints.shape == (B, 55, 3) and out.keypoints.shape == (B, 65, 3)
    for b in range(B):
        order = ("global_orient", "body_pose", "jaw_pose", "leye_pose", "reye_pose", "left_hand_pose", "right_hand_pose")
        pose = torch.cat([kw[k][b] for k in order])
        v, j = naive_lbs(smplx_arrays, SMPLX_PARENTS, pose.reshape(55, 3).numpy(), kw["betas"][b].numpy(),
                         kw["transl"][b].numpy(), kw["expression"][b].numpy(), expr_start=10)  # fmt: skip
        assert np.allclose(out.vertices[b].numpy(), v, atol=1e-12)
        assert np.allclose(out.joints[b].numpy(), j, atol=1e-12)


def test_smplx_hand_mean_and_rest_pelvis(smplx_npz, smplx_arrays):
    relaxed = from_smplx_npz(smplx_npz, dtype=F64, flat_hand_mean=False)
    flat = from_smplx_npz(smplx_npz, dtype=F64)
    lm = torch.tensor(smplx_arrays["hands_meanl"], dtype=F64)[None]
    rm = torch.tensor(smplx_arrays["hands_meanr"], dtype=F64)[None]
    assert torch.allclose(relaxed().vertices, flat(left_hand_pose=lm, right_hand_pose=rm).vertices)
    pelvis = flat.rest_pelvis()
    assert torch.allclose(pelvis[0], torch.tensor(smplx_arrays["J_regressor"][0] @ smplx_arrays["v_template"]))
    # global_orient turns the body about the rest pelvis
    out = flat(global_orient=torch.tensor([[0.0, 1.0, 0.0]], dtype=F64))
    assert torch.allclose(out.joints[0, 0], pelvis[0])


def test_npz_with_object_array_loads_without_pickle(tmp_path, smplx_arrays):
    path = tmp_path / "SMPLX_MALE.npz"
    np.savez(path, **smplx_arrays, part2num=np.array([{"a": 1}], dtype=object))
    model = from_smplx_npz(path)
    assert model.num_vertices == 80
