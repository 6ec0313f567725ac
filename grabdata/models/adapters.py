"""Loaders for the licensed MANO and SMPL-X model files, behind HandModel's and BodyModel's interfaces.

Where a user has the licensed files, ``from_mano_pkl("MANO_RIGHT.pkl")``
returns a :class:`ManoModel` whose ``forward`` takes and returns what
:class:`~grabdata.models.hand.HandModel`'s does (a
:class:`~grabdata.models.hand.HandOutput`), and
``from_smplx_npz("SMPLX_NEUTRAL.npz")`` a :class:`SmplxModel` that stands in
for :class:`~grabdata.models.body.BodyModel` (a
:class:`~grabdata.models.body.BodyOutput`). Both compute what the ``smplx``
package computes: shape blend shapes, joints regressed from the shaped
vertices, pose-corrective blend shapes from ``R - I`` of every non-root joint,
then linear blend skinning (:mod:`grabdata.models.lbs`).

Differences from the open models that a caller must know:

* poses are in the files' own axes: SMPL-X hand poses are in the body frame,
  not HandModel's canonical hand frame; MANO's canonical frame is MANO's;
* the SMPL-X rest pelvis is not at the origin (pass ``model.rest_pelvis(betas)``
  to :func:`~grabdata.models.body.y_up_to_z_up`);
* ``expression`` (B, E) exists only on :class:`SmplxModel`.

Safety. MANO ``.pkl`` files are Python-2 pickles of numpy arrays, scipy sparse
matrices and chumpy objects, and unpickling can run arbitrary code.
:func:`load_mano_pkl` never imports or calls anything the file names except
a fixed allow-list (:data:`ALLOWED_GLOBALS`) of safe reconstructors; any other
global (``os.system``, ``builtins.eval``, a chumpy operator, ...) is refused
with an :class:`AdapterError` naming the file and the global, before anything
runs. chumpy need not be installed: a ``chumpy.ch.Ch`` becomes its array.
SMPL-X ``.npz`` files are read with ``np.load(path, allow_pickle=False)``.
"""

from __future__ import annotations

import os
import pickle
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse
import torch

from ..errors import InputError
from .body import NUM_JOINTS as SMPLX_NUM_JOINTS
from .body import BodyOutput
from .hand import HandOutput
from .lbs import axis_angle_to_matrix, forward_kinematics, linear_blend_skinning
from .parts import hand_joint_contact_ids

__all__ = [
    "AdapterError",
    "ALLOWED_GLOBALS",
    "MANO_KEYS",
    "SMPLX_KEYS",
    "MANO_TIP_VERTICES",
    "SMPLX_TIP_VERTICES",
    "load_mano_pkl",
    "load_smplx_npz",
    "from_mano_pkl",
    "from_smplx_npz",
    "ManoModel",
    "SmplxModel",
]


class AdapterError(InputError):
    """A licensed model file that grabdata cannot (or will not) load; the message names the file."""


#: Keys a MANO pkl must hold (others, e.g. ``bs_style``, are ignored).
MANO_KEYS = (
    "v_template", "f", "weights", "kintree_table", "J_regressor", "shapedirs", "posedirs",
    "hands_components", "hands_mean",
)  # fmt: skip

#: Keys an SMPL-X npz must hold.
SMPLX_KEYS = ("v_template", "f", "weights", "kintree_table", "J_regressor", "shapedirs", "posedirs")

#: MANO's fingertip vertices (thumb, index, middle, ring, pinky), as smplx uses them (778-vertex MANO).
MANO_TIP_VERTICES = (744, 320, 443, 554, 671)

#: SMPL-X's fingertip vertices: left then right thumb, index, middle, ring, pinky (10475-vertex SMPL-X).
SMPLX_TIP_VERTICES = (5361, 4933, 5058, 5169, 5286, 8079, 7669, 7794, 7905, 8022)

#: SMPL-X's shape space size; expression directions follow it in ``shapedirs``
#: (files with fewer columns hold 10 shape and 10 expression directions).
SMPLX_SHAPE_SPACE_DIM = 300


# ----------------------------------------------------------------------------
# Restricted unpickling
# ----------------------------------------------------------------------------


class _Refused(pickle.UnpicklingError):
    """A global outside the allow-list (carries the dotted name)."""

    def __init__(self, name: str, why: str = "not on the allow-list"):
        super().__init__(name)
        self.name, self.why = name, why


def _check_dtype(dt: np.dtype) -> np.dtype:
    if dt.hasobject:
        raise _Refused("numpy object array", "object arrays can hold arbitrary objects")
    return dt


def _reconstruct(subtype, shape, dtype):
    """``numpy.core.multiarray._reconstruct`` restricted to plain ndarrays."""
    if subtype is not np.ndarray:
        raise _Refused(f"ndarray subtype {subtype!r}")
    return np.ndarray.__new__(np.ndarray, shape, _check_dtype(np.dtype(dtype)))


def _dtype(obj, align=False, copy=False):
    """``numpy.dtype`` without object dtypes (its state is set by BUILD afterwards)."""
    return _check_dtype(np.dtype(obj, align, copy))


def _scalar(dtype, data=None):
    """``numpy.core.multiarray.scalar``: a numpy scalar from its raw bytes."""
    dtype = _check_dtype(np.dtype(dtype))
    raw = data.encode("latin1") if isinstance(data, str) else bytes(data or b"")
    return np.frombuffer(raw, dtype=dtype, count=1)[0]


def _encode(text, encoding="utf-8"):
    """``_codecs.encode``, as Python 3 writes bytes at protocol 2: text to bytes only."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1", "utf-8", "utf8"):
        raise _Refused(f"_codecs.encode({type(text).__name__}, {encoding!r})")
    return text.encode(encoding)


class _Stub:
    """Stands in for a class the pickle names; it only records its state."""

    def __new__(cls, *args, **kwargs):
        return object.__new__(cls)

    def __setstate__(self, state):
        if isinstance(state, tuple) and len(state) == 2:  # (dict, slots)
            state = state[0]
        if not isinstance(state, dict):
            raise _Refused(f"{type(self).__name__} state of type {type(state).__name__}")
        self.state = state

    def value(self, path: Path) -> Any:
        raise NotImplementedError


class _ChStub(_Stub):
    """``chumpy.ch.Ch``: a terminal chumpy array; yields its ``x``."""

    def value(self, path):
        if "x" not in getattr(self, "state", {}):
            raise AdapterError(f"{path}: a chumpy object without an 'x' array; re-save the model with plain numpy arrays")
        return np.asarray(_resolve(self.state["x"], path))


class _SparseStub(_Stub):
    """A scipy compressed sparse matrix, rebuilt from data / indices / indptr / shape."""

    cls = scipy.sparse.csc_matrix

    def value(self, path):
        s = {k: _resolve(v, path) for k, v in getattr(self, "state", {}).items()}
        missing = [k for k in ("data", "indices", "indptr") if k not in s]
        shape = s.get("_shape", s.get("shape"))
        if missing or shape is None:
            raise AdapterError(f"{path}: a sparse matrix without {missing or ['_shape']}")
        return self.cls((np.asarray(s["data"]), np.asarray(s["indices"]), np.asarray(s["indptr"])), shape=tuple(shape))


class _CsrStub(_SparseStub):
    cls = scipy.sparse.csr_matrix


def _reconstructor(cls, base, state):
    """``copyreg._reconstructor`` (protocol 0/1 objects), for stubs only."""
    if not (isinstance(cls, type) and issubclass(cls, _Stub)) or base is not object:
        raise _Refused(f"copyreg._reconstructor of {cls!r}")
    return object.__new__(cls)


#: (module, name) -> the safe stand-in the restricted unpickler returns for it.
#: Both Python 2 (``copy_reg``, ``__builtin__``) and Python 3 module names are
#: listed (an overridden ``find_class`` sees the names as written), and numpy
#: 1 and 2 spellings.
ALLOWED_GLOBALS: dict[tuple[str, str], Any] = {
    **{(m, "_reconstruct"): _reconstruct for m in ("numpy.core.multiarray", "numpy._core.multiarray")},
    **{(m, "scalar"): _scalar for m in ("numpy.core.multiarray", "numpy._core.multiarray")},
    ("_codecs", "encode"): _encode,
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): _dtype,
    **{(m, "csc_matrix"): _SparseStub for m in ("scipy.sparse.csc", "scipy.sparse._csc")},
    **{(m, "csr_matrix"): _CsrStub for m in ("scipy.sparse.csr", "scipy.sparse._csr")},
    ("chumpy.ch", "Ch"): _ChStub,
    **{(m, "_reconstructor"): _reconstructor for m in ("copyreg", "copy_reg")},
    **{(m, "object"): object for m in ("builtins", "__builtin__")},
    **{(m, "set"): set for m in ("builtins", "__builtin__")},
    **{(m, "frozenset"): frozenset for m in ("builtins", "__builtin__")},
}


class _RestrictedUnpickler(pickle.Unpickler):
    """Resolves only :data:`ALLOWED_GLOBALS`; everything else raises before it is looked up."""

    def find_class(self, module: str, name: str):
        try:
            return ALLOWED_GLOBALS[module, name]
        except KeyError:
            raise _Refused(f"{module}.{name}") from None


def _resolve(obj: Any, path: Path) -> Any:
    """Replace stubs by their values, through dicts, lists and tuples."""
    if isinstance(obj, _Stub):
        return obj.value(path)
    if isinstance(obj, dict):
        return {(k.decode("latin1") if isinstance(k, bytes) else k): _resolve(v, path) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_resolve(v, path) for v in obj)
    return obj


def load_mano_pkl(path: str | os.PathLike) -> dict[str, Any]:
    """Read a MANO (or SMPL/SMPL-H) ``.pkl`` safely, without chumpy.

    path: the pickle, Python 2 or 3. Returns its dict with numpy arrays,
    scipy sparse matrices (``J_regressor``) and plain Python values; chumpy
    arrays become numpy arrays. Raises :class:`AdapterError` naming the file
    if it is missing, is not a pickle of a dict, or names any global outside
    :data:`ALLOWED_GLOBALS` (nothing the file names is ever called).
    """
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            raw = _RestrictedUnpickler(fh, encoding="latin1").load()
    except FileNotFoundError:
        raise AdapterError(f"{path}: no such file; point grabdata at your MANO_RIGHT.pkl / MANO_LEFT.pkl") from None
    except _Refused as e:
        raise AdapterError(
            f"{path}: refused to unpickle global {e.name!r} ({e.why}); a MANO model file holds only numpy "
            f"arrays, scipy sparse matrices and chumpy arrays. Nothing was executed. If the file is genuine, "
            f"re-save it with numpy only; otherwise delete it."
        ) from None
    except AdapterError:
        raise
    except Exception as e:  # truncated or corrupt pickles raise many types
        raise AdapterError(f"{path}: not a readable model pickle ({type(e).__name__}: {e})") from None
    if not isinstance(raw, dict):
        raise AdapterError(f"{path}: expected a pickled dict of model arrays, got {type(raw).__name__}")
    return _resolve(raw, path)


def load_smplx_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read the arrays of an SMPL-X ``.npz`` (``np.load(..., allow_pickle=False)``).

    Returns {key: array} for every key whose array loads without pickles
    (object arrays such as ``part2num`` are skipped). Raises
    :class:`AdapterError` naming the file if it is missing or not an npz.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as npz:
            out = {}
            for k in npz.files:
                try:
                    out[k] = npz[k]
                except ValueError:  # an object array: needs pickle, not needed here
                    continue
    except FileNotFoundError:
        raise AdapterError(f"{path}: no such file; point grabdata at your SMPLX_NEUTRAL.npz") from None
    except (zipfile.BadZipFile, OSError, ValueError) as e:
        raise AdapterError(f"{path}: not a readable .npz ({type(e).__name__}: {e})") from None
    return out


# ----------------------------------------------------------------------------
# Shared model machinery
# ----------------------------------------------------------------------------


def _require(data: dict, keys: tuple[str, ...], path: Path) -> None:
    missing = [k for k in keys if k not in data]
    if missing:
        raise AdapterError(f"{path}: missing model arrays {missing}; is this the right file?")


def _parents_from_kintree(kintree: np.ndarray, path: Path) -> list[int]:
    """Parents (J,) from a (2, J) kintree table (row 0 parents, row 1 ids; root parent any invalid id)."""
    kt = np.asarray(kintree).astype(np.int64)
    if kt.ndim != 2 or kt.shape[0] != 2:
        raise AdapterError(f"{path}: kintree_table must have shape (2, J), got {kt.shape}")
    col = {int(j): i for i, j in enumerate(kt[1])}
    parents = [-1] + [col.get(int(p), -2) for p in kt[0, 1:]]
    if any(not (0 <= parents[j] < j) for j in range(1, len(parents))):
        raise AdapterError(f"{path}: kintree_table is not a topologically sorted tree: {kt.tolist()}")
    return parents


def _default_tips(weights: np.ndarray, v_template: np.ndarray, joints: np.ndarray, ends: list[int]) -> np.ndarray:
    """A tip vertex per chain end joint: the farthest vertex that joint dominates."""
    owner = weights.argmax(1)
    tips = []
    for j in ends:
        cand = np.flatnonzero(owner == j)
        if len(cand) == 0:
            cand = np.array([int(weights[:, j].argmax())])
        tips.append(cand[np.argmax(np.linalg.norm(v_template[cand] - joints[j], axis=1))])
    return np.array(tips, dtype=np.int64)


class _LbsModel(torch.nn.Module):
    """Buffers and the smplx-style forward pass shared by the MANO and SMPL-X adapters."""

    def _setup(self, data: dict, parents: list[int], num_betas: int, dtype: torch.dtype, path: Path) -> None:
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        v = np.asarray(data["v_template"], np.float64)
        if v.ndim != 2 or v.shape[1] != 3:
            raise AdapterError(f"{path}: v_template must have shape (V, 3), got {v.shape}")
        V, J = len(v), len(parents)
        jreg = data["J_regressor"]
        jreg = jreg.toarray() if scipy.sparse.issparse(jreg) else np.asarray(jreg, np.float64)
        shapedirs = np.asarray(data["shapedirs"], np.float64)
        if shapedirs.ndim == 2:
            shapedirs = shapedirs[:, :, None]
        posedirs = np.asarray(data["posedirs"], np.float64)
        checks = {
            "f": (np.asarray(data["f"]).shape, lambda s: len(s) == 2 and s[1] == 3, "(F, 3)"),
            "weights": (np.asarray(data["weights"]).shape, lambda s: s == (V, J), f"({V}, {J})"),
            "J_regressor": (jreg.shape, lambda s: s == (J, V), f"({J}, {V})"),
            "shapedirs": (shapedirs.shape, lambda s: s[:2] == (V, 3), f"({V}, 3, K)"),
            "posedirs": (posedirs.shape, lambda s: s == (V, 3, 9 * (J - 1)), f"({V}, 3, {9 * (J - 1)})"),
        }
        bad = [f"{k} must have shape {want}, got {got}" for k, (got, ok, want) in checks.items() if not ok(got)]
        if bad:
            raise AdapterError(f"{path}: " + "; ".join(bad))
        self.num_betas = min(num_betas, shapedirs.shape[2])

        def buf(name, arr, dt=dtype):
            self.register_buffer(name, torch.tensor(np.array(arr), dtype=dt))

        buf("v_template", v)
        buf("faces", np.asarray(data["f"]), torch.int64)
        buf("shapedirs", shapedirs[:, :, : self.num_betas])
        buf("posedirs", posedirs)
        buf("J_regressor", jreg)
        buf("weights", np.asarray(data["weights"], np.float64))
        buf("parents", np.array(parents), torch.int64)
        self._parents = parents

    @property
    def num_vertices(self) -> int:
        return self.v_template.shape[0]

    @property
    def dtype(self) -> torch.dtype:
        return self.v_template.dtype

    def _param(self, x, n: int, name: str, B: int) -> torch.Tensor:
        if x is None:
            return self.v_template.new_zeros(B, n)
        x = torch.as_tensor(x, dtype=self.dtype, device=self.v_template.device)
        if x.ndim != 2 or x.shape != (B, n):
            raise ValueError(f"{name} must have shape ({B}, {n}), got {tuple(x.shape)}")
        return x

    def _coeffs(self, x, dirs: torch.Tensor, name: str, B: int) -> torch.Tensor:
        """Blend (B, k) coefficients with (V, 3, >=k) directions -> (B, V, 3) offsets."""
        x = torch.as_tensor(x, dtype=self.dtype, device=self.v_template.device)
        if x.ndim != 2 or x.shape[0] != B or x.shape[1] > dirs.shape[2]:
            raise ValueError(f"{name} must have shape ({B}, k) with k <= {dirs.shape[2]}, got {tuple(x.shape)}")
        return torch.einsum("vck,bk->bvc", dirs[..., : x.shape[1]], x)

    def _lbs(self, pose: torch.Tensor, v_shaped: torch.Tensor, transl: torch.Tensor):
        """Posed vertices (B, V, 3), joints (B, J, 3) and transforms (B, J, 4, 4) from (B, J, 3) axis-angles."""
        B = pose.shape[0]
        joints = torch.einsum("jv,bvc->bjc", self.J_regressor, v_shaped)
        R = axis_angle_to_matrix(pose)
        eye = torch.eye(3, dtype=self.dtype, device=pose.device)
        feature = (R[:, 1:] - eye).reshape(B, -1)
        v_posed = v_shaped + torch.einsum("vcp,bp->bvc", self.posedirs, feature)
        kin = forward_kinematics(R, joints, self._parents)
        verts = linear_blend_skinning(v_posed, self.weights, kin.rel_transforms) + transl[:, None]
        transforms = kin.transforms.clone()
        transforms[..., :3, 3] += transl[:, None]
        return verts, kin.joints + transl[:, None], transforms

    def rest_joints(self, betas: torch.Tensor | None = None) -> torch.Tensor:
        """Rest joints (B, J, 3), metres, regressed from the shaped template; betas (B, k) or None."""
        v = self.v_template[None]
        if betas is not None:
            v = v + self._coeffs(betas, self.shapedirs, "betas", len(betas))
        return torch.einsum("jv,bvc->bjc", self.J_regressor, v)

    def rest_pelvis(self, betas: torch.Tensor | None = None) -> torch.Tensor:
        """The root joint at rest, (B, 3) metres: the pivot of ``global_orient``."""
        return self.rest_joints(betas)[:, 0]


# ----------------------------------------------------------------------------
# MANO
# ----------------------------------------------------------------------------


class ManoModel(_LbsModel):
    """The licensed MANO hand behind :class:`~grabdata.models.hand.HandModel`'s interface.

    Buffers (V vertices, J = 16 joints, K betas): ``v_template`` (V, 3) metres,
    ``faces`` (F, 3) int64, ``shapedirs`` (V, 3, K), ``posedirs`` (V, 3, 135),
    ``J_regressor`` (16, V), ``weights`` (V, 16), ``parents`` (16,),
    ``tip_vertices`` (5,) int64, ``part_labels`` (V,) int64 GRAB contact ids,
    ``pose_mean`` (45,) radians (MANO's ``hands_mean``), ``hands_components``
    (45, 45) (PCA rows, for :meth:`pose_from_pca`).
    """

    def __init__(self, data: dict, side: str = "right", dtype: torch.dtype = torch.float32,
                 flat_hand_mean: bool = True, num_betas: int = 10, path: str | os.PathLike = "<memory>"):  # fmt: skip
        super().__init__()
        path = Path(path)
        if side not in ("right", "left"):
            raise ValueError(f'side must be "right" or "left", got {side!r}')
        _require(data, MANO_KEYS, path)
        parents = _parents_from_kintree(data["kintree_table"], path)
        if len(parents) != 16:
            raise AdapterError(f"{path}: a MANO model has 16 joints, this kintree_table has {len(parents)}")
        self._setup(data, parents, num_betas, dtype, path)
        self.side, self.flat_hand_mean = side, flat_hand_mean
        V = self.num_vertices
        W = np.asarray(data["weights"], np.float64)
        if V == 778:
            tips = np.array(MANO_TIP_VERTICES)
        else:
            rest = self.rest_joints()[0].double().numpy()
            tips = _default_tips(W, np.asarray(data["v_template"], np.float64), rest, [15, 3, 6, 12, 9])
        self.register_buffer("tip_vertices", torch.tensor(tips, dtype=torch.int64))
        self.register_buffer("part_labels", torch.tensor(hand_joint_contact_ids(side)[W.argmax(1)], dtype=torch.int64))
        self.register_buffer("pose_mean", torch.tensor(np.asarray(data["hands_mean"], np.float64).reshape(45), dtype=dtype))
        self.register_buffer("hands_components", torch.tensor(np.asarray(data["hands_components"], np.float64), dtype=dtype))

    def pose_from_pca(self, coeffs: torch.Tensor) -> torch.Tensor:
        """Hand pose (B, 45) radians from (B, n) PCA coefficients, n <= 45 (before ``pose_mean``)."""
        if coeffs.ndim != 2 or coeffs.shape[1] > self.hands_components.shape[0]:
            raise ValueError(f"coeffs must have shape (B, n) with n <= {self.hands_components.shape[0]}, got {tuple(coeffs.shape)}")
        return coeffs.to(self.dtype) @ self.hands_components[: coeffs.shape[1]]

    def forward(self, global_orient=None, hand_pose=None, transl=None, betas=None) -> HandOutput:
        """Pose and shape the hand; arguments and output as :meth:`HandModel.forward`.

        global_orient: (B, 3) radians. hand_pose: (B, 45) radians, MANO axes.
        transl: (B, 3) metres. betas: (B, k) with k <= K. Missing arguments are zeros.
        """
        given = [x for x in (global_orient, hand_pose, transl, betas) if x is not None]
        B = len(given[0]) if given else 1
        go = self._param(global_orient, 3, "global_orient", B)
        hp = self._param(hand_pose, 45, "hand_pose", B)
        tr = self._param(transl, 3, "transl", B)
        if not self.flat_hand_mean:
            hp = hp + self.pose_mean
        v = self.v_template.expand(B, -1, -1)
        if betas is not None:
            v = v + self._coeffs(betas, self.shapedirs, "betas", B)
        pose = torch.cat([go, hp], 1).reshape(B, 16, 3)
        verts, joints, transforms = self._lbs(pose, v, tr)
        return HandOutput(verts, joints, torch.cat([joints, verts[:, self.tip_vertices]], 1), transforms)


def from_mano_pkl(path: str | os.PathLike, side: str | None = None, dtype: torch.dtype = torch.float32,
                  flat_hand_mean: bool = True, num_betas: int = 10) -> ManoModel:  # fmt: skip
    """A :class:`ManoModel` from a licensed ``MANO_RIGHT.pkl`` / ``MANO_LEFT.pkl``.

    side: "right" or "left"; None reads it from the file name ("LEFT" in it ->
    left, else right). The pickle is read by :func:`load_mano_pkl` (restricted,
    nothing executed). Raises :class:`AdapterError` naming the file.
    """
    path = Path(path)
    if side is None:
        side = "left" if "left" in path.name.lower() else "right"
    return ManoModel(load_mano_pkl(path), side, dtype, flat_hand_mean, num_betas, path)


# ----------------------------------------------------------------------------
# SMPL-X
# ----------------------------------------------------------------------------


class SmplxModel(_LbsModel):
    """The licensed SMPL-X body behind :class:`~grabdata.models.body.BodyModel`'s interface.

    Buffers as :class:`ManoModel`'s with J = 55 joints and ``posedirs``
    (V, 3, 486), plus ``expr_dirs`` (V, 3, E), ``left_hand_mean``,
    ``right_hand_mean`` (45,) radians and ``tip_vertices`` (10,) int64.
    """

    def __init__(self, data: dict, dtype: torch.dtype = torch.float32, flat_hand_mean: bool = True,
                 num_betas: int = 10, num_expression: int = 10, path: str | os.PathLike = "<memory>"):  # fmt: skip
        super().__init__()
        path = Path(path)
        _require(data, SMPLX_KEYS, path)
        parents = _parents_from_kintree(data["kintree_table"], path)
        if len(parents) != SMPLX_NUM_JOINTS:
            raise AdapterError(f"{path}: an SMPL-X model has 55 joints, this kintree_table has {len(parents)}")
        shapedirs = np.asarray(data["shapedirs"], np.float64)
        total = shapedirs.shape[-1] if shapedirs.ndim == 3 else 1
        start = SMPLX_SHAPE_SPACE_DIM if total >= SMPLX_SHAPE_SPACE_DIM + num_expression else min(10, total)
        self._setup({**data, "shapedirs": shapedirs[..., : min(num_betas, start)]}, parents, num_betas, dtype, path)
        self.flat_hand_mean = flat_hand_mean
        self.register_buffer("expr_dirs", torch.tensor(shapedirs[..., start : start + num_expression], dtype=dtype))
        for side, key in (("left", "hands_meanl"), ("right", "hands_meanr")):
            mean = np.asarray(data.get(key, np.zeros(45)), np.float64).reshape(45)
            self.register_buffer(f"{side}_hand_mean", torch.tensor(mean, dtype=dtype))
        if self.num_vertices == 10475:
            tips = np.array(SMPLX_TIP_VERTICES)
        else:
            W = np.asarray(data["weights"], np.float64)
            rest = self.rest_joints()[0].double().numpy()
            # chain ends, thumb first: thumb3, index3, middle3, ring3, pinky3 of each hand
            ends = [first + k for first in (25, 40) for k in (14, 2, 5, 11, 8)]
            tips = _default_tips(W, np.asarray(data["v_template"], np.float64), rest, ends)
        self.register_buffer("tip_vertices", torch.tensor(tips, dtype=torch.int64))

    def forward(self, global_orient=None, body_pose=None, left_hand_pose=None, right_hand_pose=None,
                transl=None, betas=None, jaw_pose=None, leye_pose=None, reye_pose=None,
                expression=None) -> BodyOutput:  # fmt: skip
        """Pose and shape the body; arguments and output as :meth:`BodyModel.forward`.

        Hand poses (B, 45) are in SMPL-X's axes (the body frame). expression:
        (B, e) with e <= E, SMPL-X's face expression coefficients.
        """
        args = (global_orient, body_pose, left_hand_pose, right_hand_pose, transl, betas, jaw_pose, leye_pose, reye_pose, expression)
        given = [x for x in args if x is not None]
        B = len(given[0]) if given else 1
        go = self._param(global_orient, 3, "global_orient", B)
        bp = self._param(body_pose, 63, "body_pose", B)
        lh = self._param(left_hand_pose, 45, "left_hand_pose", B)
        rh = self._param(right_hand_pose, 45, "right_hand_pose", B)
        tr = self._param(transl, 3, "transl", B)
        face = [self._param(x, 3, n, B) for x, n in ((jaw_pose, "jaw_pose"), (leye_pose, "leye_pose"), (reye_pose, "reye_pose"))]
        if not self.flat_hand_mean:
            lh, rh = lh + self.left_hand_mean, rh + self.right_hand_mean
        v = self.v_template.expand(B, -1, -1)
        if betas is not None:
            v = v + self._coeffs(betas, self.shapedirs, "betas", B)
        if expression is not None:
            v = v + self._coeffs(expression, self.expr_dirs, "expression", B)
        pose = torch.cat([go, bp, *face, lh, rh], 1).reshape(B, SMPLX_NUM_JOINTS, 3)
        verts, joints, transforms = self._lbs(pose, v, tr)
        return BodyOutput(verts, joints, torch.cat([joints, verts[:, self.tip_vertices]], 1), transforms)


def from_smplx_npz(path: str | os.PathLike, dtype: torch.dtype = torch.float32, flat_hand_mean: bool = True,
                   num_betas: int = 10, num_expression: int = 10) -> SmplxModel:  # fmt: skip
    """A :class:`SmplxModel` from a licensed ``SMPLX_*.npz`` (read with ``allow_pickle=False``).

    Raises :class:`AdapterError` naming the file if it is missing, unreadable
    or lacks an array (:data:`SMPLX_KEYS`).
    """
    path = Path(path)
    return SmplxModel(load_smplx_npz(path), dtype, flat_hand_mean, num_betas, num_expression, path)
