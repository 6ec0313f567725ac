"""An open, licence-free articulated hand model with MANO's interface.

``HandModel(side="right")`` is a drop-in for MANO where the licensed files are
missing: 16 joints in MANO order, 3 global + 45 hand-pose axis-angle values,
a translation, ``K = 10`` shape coefficients, 21 keypoints (joints plus five
fingertips) and per-vertex part labels in GRAB's contact ids. It is not MANO:
the template is built here, procedurally, and has no pose-corrective blend
shapes, so an adapter swaps the real model in where it exists.

Canonical frame of the **right** hand (metres, rest pose = flat hand):

* origin at the wrist joint (joint 0);
* +x from the wrist towards the middle fingertip;
* +y towards the thumb side (radial);
* +z out of the back of the hand (dorsal); the palm faces -z.

The **left** hand is the mirror image in x (``x -> -x``): its fingers point
along -x, its thumb is still towards +y, faces are re-wound so normals point
outwards, and axis-angle poses mirror as MANO's do, ``(a_x, -a_y, -a_z)``.

In this frame a positive rotation about +y flexes a right-hand finger (the tip
moves towards the palm, -z); abduction is about z, twist about x. Joint limits
and the pose prior are stated in these canonical axes, as MANO's poses are.

The template mesh is a Catmull-Clark subdivided quad cage: a box-like palm
lattice whose knuckle face carries four 2x1 patches and whose radial side
carries one; each patch is extruded into a tapered finger tube closed by the
patch itself. Extrusion and subdivision both keep a closed, oriented 2-manifold
of genus 0, so the mesh is watertight by construction. It is rebuilt on first
use, deterministically (float64 numpy, no randomness).

Keypoints (B, 21, 3), in the smplx MANO ordering: the 16 joints, then the
thumb, index, middle, ring and pinky tips (:data:`KEYPOINT_NAMES`);
:data:`OPENPOSE_FROM_MANO` reorders them to OpenPose's hand order.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

from .lbs import axis_angle_to_matrix, forward_kinematics, linear_blend_skinning
from .parts import MANO_JOINT_NAMES, hand_joint_contact_ids

__all__ = [
    "NUM_JOINTS",
    "NUM_BETAS",
    "PARENTS",
    "JOINT_NAMES",
    "KEYPOINT_NAMES",
    "OPENPOSE_FROM_MANO",
    "BETA_NAMES",
    "HandOutput",
    "HandModel",
    "Template",
    "build_template",
    "mirror_axis_angle",
    "pose_prior_penalty",
    "joint_limit_penalty",
]

#: Joints of the kinematic tree, in MANO order.
NUM_JOINTS = 16

#: Number of shape coefficients (see :data:`BETA_NAMES`).
NUM_BETAS = 10

#: MANO's parents: wrist, then index, middle, pinky, ring, thumb chains.
PARENTS = (-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14)

#: Joint names (index1 = MCP, index2 = PIP, index3 = DIP; thumb1 = CMC).
JOINT_NAMES = MANO_JOINT_NAMES

#: The 21 keypoints: 16 joints then 5 fingertips (smplx MANO order).
KEYPOINT_NAMES = (*JOINT_NAMES, "ThumbTip", "IndexTip", "MiddleTip", "RingTip", "PinkyTip")

#: ``keypoints[:, OPENPOSE_FROM_MANO]`` is in OpenPose hand order: wrist, then
#: thumb, index, middle, ring, pinky, each base to tip.
OPENPOSE_FROM_MANO = (0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20)

#: The shape coefficients, in order. Each is linear; ``beta = +1`` is about
#: one standard deviation of adult variation, scaled by :data:`_BETA_GAIN`.
BETA_NAMES = (
    "size",  # whole hand scaled about the wrist
    "palm_width",  # palm scaled in y, fingers carried sideways
    "palm_length",  # palm scaled in x, fingers carried along
    "palm_thickness",  # palm scaled in z
    "finger_length",  # index, middle, ring, pinky lengthened
    "finger_thickness",  # the four fingers thickened about their axes
    "thumb_length",  # thumb chain lengthened
    "thumb_thickness",  # thumb thickened about its axis
    "index_ring_ratio",  # index longer and ring shorter (2D:4D ratio)
    "pinky_length",  # pinky lengthened
)

#: Relative change per unit beta (0.06 = +6 % at beta = +1).
_BETA_GAIN = {
    "size": 0.06,
    "palm_width": 0.06,
    "palm_length": 0.06,
    "palm_thickness": 0.10,
    "finger_length": 0.06,
    "finger_thickness": 0.08,
    "thumb_length": 0.07,
    "thumb_thickness": 0.08,
    "index_ring_ratio": 0.04,
    "pinky_length": 0.08,
}
assert tuple(_BETA_GAIN) == BETA_NAMES

# Fingers in MANO chain order; joint ids are 1 + 3 * chain + (0, 1, 2).
_CHAINS = ("index", "middle", "pinky", "ring", "thumb")
_TIP_ORDER = ("thumb", "index", "middle", "ring", "pinky")  # keypoints 16..20


@dataclass(frozen=True)
class _Finger:
    """Rest geometry of one finger chain of the right hand (metres).

    base: (3,) first joint (MCP, or CMC for the thumb). direction: (3,) rest
    axis (normalised on use). lengths: (3,) segment lengths, base to tip.
    radii: (4,) skin radius at the three joints and the tip (lateral; the
    dorsal-palmar radius is ``flatness`` times it). blend: (3,) half-widths of
    the skinning transition at each joint.
    """

    base: tuple[float, float, float]
    direction: tuple[float, float, float]
    lengths: tuple[float, float, float]
    radii: tuple[float, float, float, float]
    blend: tuple[float, float, float]
    flatness: float = 0.85


# An adult right hand: wrist to middle tip 0.187 m, knuckle width ~0.085 m.
_FINGERS = {
    #                 base (m)                 direction            lengths (m)             radii (m)                          blend (m)
    "index": _Finger((0.086, 0.033, 0.0), (1.0, 0.09, 0.0), (0.040, 0.024, 0.022), (0.0094, 0.0092, 0.0082, 0.0073), (0.011, 0.007, 0.006)),
    "middle": _Finger((0.090, 0.011, 0.0), (1.0, 0.0, 0.0), (0.045, 0.028, 0.024), (0.0096, 0.0095, 0.0085, 0.0075), (0.011, 0.007, 0.006)),
    "ring": _Finger((0.086, -0.010, 0.0), (1.0, -0.08, 0.0), (0.042, 0.027, 0.023), (0.0090, 0.0088, 0.0078, 0.0070), (0.011, 0.007, 0.006)),
    "pinky": _Finger((0.078, -0.029, 0.0), (1.0, -0.18, 0.0), (0.033, 0.021, 0.020), (0.0080, 0.0078, 0.0070, 0.0064), (0.010, 0.006, 0.005)),
    "thumb": _Finger((0.024, 0.034, -0.010), (0.70, 0.62, -0.32), (0.046, 0.032, 0.028), (0.0130, 0.0105, 0.0095, 0.0085), (0.016, 0.009, 0.007), 0.9),
}  # fmt: skip

#: Catmull-Clark shrinks a coarse cage; cage radii are the skin radii times this.
_CAGE_INFLATE = 1.2

# Palm lattice: x breakpoints (rows, wrist to knuckles; the last one follows
# the knuckle line), lattice width scale and half-thickness per row.
_PALM_X = (-0.016, 0.012, 0.040, 0.064)
_PALM_WIDTH_SCALE = (0.80, 0.90, 0.98, 1.0, 1.0)
_PALM_HALF_THICKNESS = (0.0125, 0.0138, 0.0142, 0.0128)
_PALM_MARGIN = 0.0055  # lattice column outside the index / pinky patches
_THUMB_ROWS = (1, 2)  # palm rows whose radial side faces become the thumb patch
_THUMB_LIFT = 0.007  # the thumb's first cage ring stands this far off the palm's side


# ----------------------------------------------------------------------------
# Mesh construction (numpy, float64)
# ----------------------------------------------------------------------------


def _palm_lattice() -> tuple[np.ndarray, list[list[int]], dict[str, list[list[int]]]]:
    """Closed quad box of the palm, with the five finger patches cut out.

    Returns the cage vertices (V, 3) float64 metres, the quads (F, 4) that
    stay, oriented outwards, and per chain the quads of its patch (2 each).
    """
    order = ("pinky", "ring", "middle", "index")  # ascending y
    ys, patch_cols = [], {}
    ys.append(_FINGERS["pinky"].base[1] - _FINGERS["pinky"].radii[0] * _CAGE_INFLATE - _PALM_MARGIN)
    for name in order:
        f = _FINGERS[name]
        r = f.radii[0] * _CAGE_INFLATE * 0.9
        patch_cols[name] = len(ys)
        ys += [f.base[1] - r, f.base[1], f.base[1] + r]
    ys.append(_FINGERS["index"].base[1] + _FINGERS["index"].radii[0] * _CAGE_INFLATE + _PALM_MARGIN)
    ys = np.array(ys)
    assert np.all(np.diff(ys) > 5e-4), "finger patches overlap on the knuckle face"
    ny = len(ys) - 1
    nx = len(_PALM_X)
    # knuckle line: x and half-thickness of the distal row per y breakpoint
    knuckle_x = np.empty(ny + 1)
    knuckle_h = np.empty(ny + 1)
    for name in order:
        f, c = _FINGERS[name], patch_cols[name]
        knuckle_x[c : c + 3] = f.base[0] - 0.004
        knuckle_h[c : c + 3] = f.radii[0] * _CAGE_INFLATE * f.flatness
    knuckle_x[0], knuckle_x[-1] = knuckle_x[1] - 0.006, knuckle_x[-2] - 0.004
    knuckle_h[0], knuckle_h[-1] = knuckle_h[1], knuckle_h[-2]
    index = {}
    verts = []
    for i in range(nx + 1):
        for j in range(ny + 1):
            for k in (0, 1):
                if i < nx:
                    x, h = _PALM_X[i], _PALM_HALF_THICKNESS[i]
                else:
                    x, h = knuckle_x[j], knuckle_h[j]
                y = ys[j] * _PALM_WIDTH_SCALE[i]
                index[i, j, k] = len(verts)
                verts.append((x, y, h if k else -h))
    verts = np.array(verts)
    quads, tags = [], []

    def add(a, b, c, d, normal, tag=None):
        q = [index[a], index[b], index[c], index[d]]
        la = np.array([a, b, c, d], float)
        if np.dot(np.cross(la[1] - la[0], la[2] - la[0]), normal) < 0:
            q = q[::-1]
        quads.append(q)
        tags.append(tag)

    for i in range(nx):
        for j in range(ny):
            for k, n in ((0, (0, 0, -1)), (1, (0, 0, 1))):
                add((i, j, k), (i + 1, j, k), (i + 1, j + 1, k), (i, j + 1, k), n)
    for j in range(ny):
        add((0, j, 0), (0, j + 1, 0), (0, j + 1, 1), (0, j, 1), (-1, 0, 0))
        tag = next((name for name, c in patch_cols.items() if c <= j < c + 2), None)
        add((nx, j, 0), (nx, j + 1, 0), (nx, j + 1, 1), (nx, j, 1), (1, 0, 0), tag)
    for i in range(nx):
        add((i, 0, 0), (i + 1, 0, 0), (i + 1, 0, 1), (i, 0, 1), (0, -1, 0))
        add((i, ny, 0), (i + 1, ny, 0), (i + 1, ny, 1), (i, ny, 1), (0, 1, 0), "thumb" if i in _THUMB_ROWS else None)
    patches = {name: [q for q, t in zip(quads, tags) if t == name] for name in _CHAINS}
    keep = [q for q, t in zip(quads, tags) if t is None]
    return verts, keep, patches


def _boundary_loop(patch: list[list[int]]) -> list[int]:
    """Vertices of a quad patch's boundary, in the patch's winding order."""
    edges = {(q[i], q[(i + 1) % 4]) for q in patch for i in range(4)}
    nxt = {a: b for a, b in edges if (b, a) not in edges}
    loop = [min(nxt)]
    while nxt[loop[-1]] != loop[0]:
        loop.append(nxt[loop[-1]])
    assert len(loop) == len(nxt), "patch boundary is not a single loop"
    return loop


def _finger_frame(f: _Finger) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit axis a, lateral u and dorsal v with ``u x v = a`` (v has +z)."""
    a = np.asarray(f.direction, float)
    a /= np.linalg.norm(a)
    u = np.cross((0.0, 0.0, 1.0), a)
    u /= np.linalg.norm(u)
    return a, u, np.cross(a, u)


def _radius_at(f: _Finger, s: np.ndarray) -> np.ndarray:
    """Skin radius (metres) at arc length s (metres) from the chain's base joint."""
    knots = np.concatenate([[0.0], np.cumsum(f.lengths)])
    return np.interp(s, knots, f.radii)


def _extrude_fingers(verts: np.ndarray, quads: list, patches: dict) -> tuple[np.ndarray, np.ndarray]:
    """Replace each patch by a tapered tube of rings closed by the patch.

    Each ring has the patch boundary's vertex count; side quads run
    ``(prev_m, prev_m+1, ring_m+1, ring_m)``, opposite to the neighbouring palm
    quads, and the patch's own quads, relabelled onto the last ring, cap the tip,
    so the cage stays closed and consistently oriented. Returns the cage
    vertices (V, 3) float64 metres and quads (F, 4) int64.
    """
    verts = [tuple(v) for v in verts]
    quads = list(quads)
    for name in _CHAINS:
        f, patch = _FINGERS[name], patches[name]
        loop = _boundary_loop(patch)
        a, u, v = _finger_frame(f)
        base = np.asarray(f.base)
        # angle of each loop vertex around the patch centre, in the ring frame
        P = np.array([verts[i] for i in loop])
        c = P.mean(0)
        if name == "thumb":  # patch on the radial (+y) side: its plane is x-z
            pu, pv = np.array([1.0, 0, 0]), np.array([0, 0, -1.0])
            pu, pv = (pu, pv) if np.dot(np.cross(pu, pv), a) > 0 else (pu, -pv)
        else:  # patch on the knuckle face: its plane is y-z
            pu, pv = np.array([0, 1.0, 0]), np.array([0, 0, 1.0])
        ang = np.arctan2((P - c) @ pv, (P - c) @ pu)
        # ring frame: the patch frame carried onto the finger axis (no twist)
        u = pu - (pu @ a) * a
        u /= np.linalg.norm(u)
        v = np.cross(a, u)
        total = sum(f.lengths)
        r_tip = f.radii[3]
        rings = []
        if name == "thumb":
            # the thenar root: the patch itself, lifted off the palm's side and shrunk
            rings.append(c + 0.85 * (P - c) + _THUMB_LIFT * np.array([0.0, 1.0, 0.0]))
            stations = [f.lengths[0], f.lengths[0] + f.lengths[1], total - 0.9 * r_tip]
            scales = [1.0, 1.0, 0.95]
        else:
            stations = [0.007, f.lengths[0], f.lengths[0] + f.lengths[1], total - 0.9 * r_tip]
            scales = [1.0, 1.0, 1.0, 0.95]
        stations.append(total + 0.15 * r_tip)  # a small last ring rounds the tip
        scales.append(0.62)
        for s, k in zip(stations, scales):
            r = _radius_at(f, np.array(s)) * _CAGE_INFLATE * k
            centre = base + s * a
            rings.append(centre + np.outer(r * np.cos(ang), u) + np.outer(r * f.flatness * np.sin(ang), v))
        prev, n = loop, len(loop)
        for pts in rings:
            ring = list(range(len(verts), len(verts) + n))
            verts.extend(tuple(p) for p in pts)
            for m in range(n):
                quads.append([prev[m], prev[(m + 1) % n], ring[(m + 1) % n], ring[m]])
            prev = ring
        relabel = dict(zip(loop, prev))
        for q in patch:
            quads.append([relabel[i] for i in q])
    return np.array(verts), np.array(quads, dtype=np.int64)


def _catmull_clark(verts: np.ndarray, quads: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One Catmull-Clark step on a closed quad mesh (orientation kept).

    verts: (V, 3) float64; quads: (F, 4) int64. Returns (V + E + F, 3) vertices
    (moved vertex points, then edge points, then face points) and (4F, 4) quads.
    """
    V, F = len(verts), len(quads)
    directed = np.stack([quads, np.roll(quads, -1, axis=1)], axis=-1).reshape(-1, 2)
    key = np.sort(directed, axis=1)
    edges, inverse = np.unique(key, axis=0, return_inverse=True)
    inverse = inverse.reshape(F, 4)
    E = len(edges)
    face_pt = verts[quads].mean(1)
    edge_faces = np.zeros((E, 3))
    np.add.at(edge_faces, inverse.ravel(), np.repeat(face_pt, 4, axis=0))
    counts = np.bincount(inverse.ravel(), minlength=E)
    assert np.all(counts == 2), "cage is not a closed 2-manifold"
    edge_pt = (verts[edges].sum(1) + edge_faces) / 4
    valence = np.bincount(edges.ravel(), minlength=V).astype(float)
    f_sum = np.zeros((V, 3))
    np.add.at(f_sum, quads.ravel(), np.repeat(face_pt, 4, axis=0))
    r_sum = np.zeros((V, 3))
    mid = verts[edges].mean(1)
    np.add.at(r_sum, edges[:, 0], mid)
    np.add.at(r_sum, edges[:, 1], mid)
    n = valence[:, None]
    new_v = (f_sum / n + 2 * r_sum / n + (n - 3) * verts) / n
    allv = np.concatenate([new_v, edge_pt, face_pt])
    e = V + inverse  # edge point of edge (i, i+1)
    f = V + E + np.arange(F)
    out = [np.stack([quads[:, i], e[:, i], f, e[:, (i - 1) % 4]], 1) for i in range(4)]
    return allv, np.concatenate(out)


def _triangulate(verts: np.ndarray, quads: np.ndarray) -> np.ndarray:
    """Split each quad along its shorter diagonal, keeping the winding.

    verts: (V, 3) float64; quads: (F, 4) int64. Returns (2F, 3) int64 triangles.
    """
    d02 = np.linalg.norm(verts[quads[:, 0]] - verts[quads[:, 2]], axis=1)
    d13 = np.linalg.norm(verts[quads[:, 1]] - verts[quads[:, 3]], axis=1)
    a = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    b = np.concatenate([quads[:, [0, 1, 3]], quads[:, [1, 2, 3]]])
    use_a = np.concatenate([d02 <= d13, d02 <= d13])
    tri = np.where(use_a[:, None], a, b)
    # interleave so that the two halves of a quad stay neighbours
    F = len(quads)
    return tri.reshape(2, F, 3).transpose(1, 0, 2).reshape(-1, 3)


def _rest_joints() -> np.ndarray:
    """Rest joints (16, 3) float64, metres: the wrist at the origin, chains along their axes."""
    J = np.zeros((NUM_JOINTS, 3))
    for c, name in enumerate(_CHAINS):
        f = _FINGERS[name]
        a = _finger_frame(f)[0]
        s = np.concatenate([[0.0], np.cumsum(f.lengths)[:2]])
        J[1 + 3 * c : 4 + 3 * c] = np.asarray(f.base) + s[:, None] * a
    return J


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance from points (V, 3) to segment a-b and the parameter t in [0, 1]."""
    d = b - a
    t = np.clip((p - a) @ d / (d @ d), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * d), axis=1), t


def _smoothstep(x: np.ndarray) -> np.ndarray:
    """0 below 0, 1 above 1, ``3x^2 - 2x^3`` between (C1-smooth)."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _skinning(verts: np.ndarray, joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Skinning weights (V, 16) and each vertex's chain (V,) int (0..4).

    Each vertex joins the chain (wrist-to-tip polyline) nearest to it; along
    that chain its arc length s is blended between palm, proximal, middle and
    distal bones by smoothsteps centred on the joints.
    """
    V = len(verts)
    best = np.full(V, np.inf)
    chain = np.zeros(V, dtype=np.int64)
    arc = np.zeros(V)
    for c, name in enumerate(_CHAINS):
        f = _FINGERS[name]
        a = _finger_frame(f)[0]
        pts = np.concatenate([[joints[0]], joints[1 + 3 * c : 4 + 3 * c], [joints[3 + 3 * c] + f.lengths[2] * a]])
        seg_len = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        start = np.concatenate([[0.0], np.cumsum(seg_len)[:-1]])
        for k in range(4):
            d, t = _segment_distance(verts, pts[k], pts[k + 1])
            closer = d < best - 1e-12
            best[closer], chain[closer] = d[closer], c
            arc[closer] = start[k] + t[closer] * seg_len[k] - seg_len[0]  # 0 at the base joint
    W = np.zeros((V, NUM_JOINTS))
    for c, name in enumerate(_CHAINS):
        f = _FINGERS[name]
        m = chain == c
        knots = np.concatenate([[0.0], np.cumsum(f.lengths)[:2]])
        g = [_smoothstep((arc[m] - knots[k] + f.blend[k]) / (2 * f.blend[k])) for k in range(3)]
        cols = [0, 1 + 3 * c, 2 + 3 * c, 3 + 3 * c]
        parts = [1 - g[0], g[0] - g[1], g[1] - g[2], g[2]]
        for col, w in zip(cols, parts):
            W[m, col] = np.clip(w, 0.0, 1.0)
    W /= W.sum(1, keepdims=True)
    return W, chain


def _shape_dirs(verts: np.ndarray, joints: np.ndarray, W: np.ndarray, chain: np.ndarray):
    """Linear shape directions for vertices (V, 3, K) and joints (16, 3, K).

    Palm-type directions deform the palm by a field P and carry each finger
    rigidly by P at its base joint; finger-type directions act on one chain in
    its own frame. A vertex mixes the two by its finger weight ``1 - W[:, 0]``,
    so vertices and joints move consistently and the wrist stays at the origin.
    """
    V = len(verts)
    rho = 1.0 - W[:, 0]
    vdirs = np.zeros((V, 3, NUM_BETAS))
    jdirs = np.zeros((NUM_JOINTS, 3, NUM_BETAS))
    bases = joints[[1 + 3 * c for c in range(5)]]  # (5, 3)

    def palm_dir(k: int, field) -> None:
        vdirs[:, :, k] = (1 - rho)[:, None] * field(verts) + rho[:, None] * field(bases[chain])
        for c in range(5):
            jdirs[1 + 3 * c : 4 + 3 * c, :, k] = field(bases[c : c + 1])

    def finger_dir(k: int, gains: dict[str, float], field) -> None:
        for c, name in enumerate(_CHAINS):
            if name not in gains:
                continue
            a = _finger_frame(_FINGERS[name])[0]
            m = chain == c
            vdirs[m, :, k] = gains[name] * rho[m, None] * field(verts[m] - bases[c], a)
            jdirs[1 + 3 * c : 4 + 3 * c, :, k] = gains[name] * field(joints[1 + 3 * c : 4 + 3 * c] - bases[c], a)

    def axial(p, a):
        return np.maximum(p @ a, 0.0)[:, None] * a

    def radial(p, a):
        return p - (p @ a)[:, None] * a

    g = _BETA_GAIN
    e = np.eye(3)
    vdirs[:, :, 0] = g["size"] * verts
    jdirs[:, :, 0] = g["size"] * joints
    palm_dir(1, lambda p: g["palm_width"] * p[:, 1:2] * e[1])
    palm_dir(2, lambda p: g["palm_length"] * np.maximum(p[:, 0:1], 0.0) * e[0])
    palm_dir(3, lambda p: g["palm_thickness"] * p[:, 2:3] * e[2])
    four = ("index", "middle", "ring", "pinky")
    finger_dir(4, {n: g["finger_length"] for n in four}, axial)
    finger_dir(5, {n: g["finger_thickness"] for n in four}, radial)
    finger_dir(6, {"thumb": g["thumb_length"]}, axial)
    finger_dir(7, {"thumb": g["thumb_thickness"]}, radial)
    finger_dir(8, {"index": g["index_ring_ratio"], "ring": -g["index_ring_ratio"]}, axial)
    finger_dir(9, {"pinky": g["pinky_length"]}, axial)
    return vdirs, jdirs


class Template(NamedTuple):
    """The right hand's rest geometry, float64 numpy (see :func:`build_template`)."""

    vertices: np.ndarray  # (V, 3) metres
    faces: np.ndarray  # (F, 3) int64, counter-clockwise seen from outside
    joints: np.ndarray  # (16, 3) metres
    weights: np.ndarray  # (V, 16), rows sum to 1
    shapedirs: np.ndarray  # (V, 3, K) metres per unit beta
    joint_shapedirs: np.ndarray  # (16, 3, K) metres per unit beta
    tip_vertices: np.ndarray  # (5,) int64, thumb, index, middle, ring, pinky
    chain: np.ndarray  # (V,) int64, 0..4 = index, middle, pinky, ring, thumb


@functools.lru_cache(maxsize=1)
def build_template() -> Template:
    """Build the right hand's template mesh, joints, weights and shape space.

    Deterministic: the same bytes on every call and every run. Cached.
    Returns a :class:`Template` of float64 / int64 numpy arrays (read-only).
    """
    verts, quads, patches = _palm_lattice()
    verts, quads = _extrude_fingers(verts, quads, patches)
    verts, quads = _catmull_clark(verts, quads)
    faces = _triangulate(verts, quads)
    joints = _rest_joints()
    W, chain = _skinning(verts, joints)
    vdirs, jdirs = _shape_dirs(verts, joints, W, chain)
    tips = []
    for name in _TIP_ORDER:
        c = _CHAINS.index(name)
        a = _finger_frame(_FINGERS[name])[0]
        cand = np.flatnonzero(chain == c)
        tips.append(cand[np.argmax(verts[cand] @ a)])
    out = Template(verts, faces, joints, W, vdirs, jdirs, np.array(tips, dtype=np.int64), chain)
    for arr in out:
        arr.setflags(write=False)
    return out


# ----------------------------------------------------------------------------
# Joint limits and pose prior (right hand, canonical axes, radians)
# ----------------------------------------------------------------------------


def _flexion_axis(name: str) -> np.ndarray:
    """Axis about which a positive angle curls the chain towards the palm."""
    a = _finger_frame(_FINGERS[name])[0]
    k = np.cross(a, (0.0, 0.0, -1.0))
    return k / np.linalg.norm(k)


def _right_limits() -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper limits (16, 3) float64, radians, per joint and canonical axis (row 0 unused)."""
    lo = np.zeros((NUM_JOINTS, 3))
    hi = np.zeros((NUM_JOINTS, 3))
    # (twist x, flexion y, abduction z) per finger joint: MCP, PIP, DIP
    finger = [
        ((-0.20, 0.20), (-0.35, 1.60), (-0.35, 0.35)),
        ((-0.10, 0.10), (-0.05, 1.75), (-0.10, 0.10)),
        ((-0.10, 0.10), (-0.05, 1.40), (-0.10, 0.10)),
    ]
    # the thumb's axes are oblique to the canonical frame: wide on all three
    thumb = [
        ((-0.90, 0.90), (-0.90, 0.90), (-0.90, 0.90)),
        ((-0.70, 0.70), (-0.70, 0.90), (-0.70, 0.70)),
        ((-0.60, 0.60), (-0.50, 1.20), (-0.60, 0.60)),
    ]
    for c, name in enumerate(_CHAINS):
        table = thumb if name == "thumb" else finger
        for k in range(3):
            for ax in range(3):
                lo[1 + 3 * c + k, ax], hi[1 + 3 * c + k, ax] = table[k][ax]
    return lo, hi


def _right_relaxed() -> np.ndarray:
    """The relaxed hand pose (45,) float64, radians: every joint slightly flexed."""
    pose = np.zeros((NUM_JOINTS, 3))
    flex = {"index": (0.20, 0.30, 0.15), "middle": (0.25, 0.35, 0.18), "ring": (0.30, 0.38, 0.20), "pinky": (0.35, 0.40, 0.22), "thumb": (0.10, 0.20, 0.25)}  # fmt: skip
    for c, name in enumerate(_CHAINS):
        axis = _flexion_axis(name)
        for k in range(3):
            pose[1 + 3 * c + k] = flex[name][k] * axis
    return pose[1:].reshape(45)


def mirror_axis_angle(axis_angle: torch.Tensor) -> torch.Tensor:
    """Mirror axis-angle rotations through the plane x = 0 (right <-> left).

    axis_angle: (..., 3) float, radians. Returns (..., 3): ``(a_x, -a_y, -a_z)``.
    The same holds for flat (..., 3 n) poses, element by element.
    """
    if axis_angle.shape[-1] % 3:
        raise ValueError(f"axis_angle must be (..., 3) or (..., 3n), got {tuple(axis_angle.shape)}")
    sign = torch.tensor([1.0, -1.0, -1.0], dtype=axis_angle.dtype, device=axis_angle.device)
    return (axis_angle.reshape(*axis_angle.shape[:-1], -1, 3) * sign).reshape(axis_angle.shape)


def pose_prior_penalty(hand_pose: torch.Tensor, mean: torch.Tensor, precision: torch.Tensor) -> torch.Tensor:
    """Gaussian pose prior: ``0.5 (p - mean)^T P (p - mean)`` per batch item.

    hand_pose: (B, 45) float, radians. mean: (45,) float, radians.
    precision: (45,) diagonal or (45, 45) full, float, 1 / radians^2.
    Returns (B,) float, dimensionless (a negative log-density up to a constant).
    """
    if hand_pose.ndim != 2 or hand_pose.shape[1] != 45:
        raise ValueError(f"hand_pose must be (B, 45), got {tuple(hand_pose.shape)}")
    d = hand_pose - mean
    if precision.ndim == 1:
        return 0.5 * (d * d * precision).sum(-1)
    return 0.5 * ((d @ precision) * d).sum(-1)


def joint_limit_penalty(hand_pose: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor) -> torch.Tensor:
    """Squared hinge on joint limits: zero inside, quadratic outside.

    hand_pose: (B, 45) float, radians. lower, upper: (15, 3) or (45,) float, radians.
    Returns (B,) float, radians^2 summed over the 45 angles.
    """
    if hand_pose.ndim != 2 or hand_pose.shape[1] != 45:
        raise ValueError(f"hand_pose must be (B, 45), got {tuple(hand_pose.shape)}")
    lo, hi = lower.reshape(45), upper.reshape(45)
    excess = torch.relu(lo - hand_pose) + torch.relu(hand_pose - hi)
    return (excess * excess).sum(-1)


# ----------------------------------------------------------------------------
# The model
# ----------------------------------------------------------------------------


class HandOutput(NamedTuple):
    """Posed hand, from :meth:`HandModel.forward`.

    vertices: (B, V, 3) float, metres. joints: (B, 16, 3) float, metres, MANO
    order. keypoints: (B, 21, 3) float, metres, :data:`KEYPOINT_NAMES` order.
    transforms: (B, 16, 4, 4) float, each joint's world frame (translation included).
    """

    vertices: torch.Tensor
    joints: torch.Tensor
    keypoints: torch.Tensor
    transforms: torch.Tensor


class HandModel(torch.nn.Module):
    """Open articulated hand with MANO's interface (see the module docstring).

    Buffers (V vertices, F faces, J = 16 joints, K = 10 betas):

    * ``v_template`` (V, 3) float, metres, rest vertices;
    * ``faces`` (F, 3) int64, outward (counter-clockwise) winding;
    * ``shapedirs`` (V, 3, K), ``joint_shapedirs`` (J, 3, K) float, metres per beta;
    * ``j_template`` (J, 3) float, metres, rest joints;
    * ``weights`` (V, J) float, skinning weights, rows sum to 1;
    * ``parents`` (J,) int64; ``tip_vertices`` (5,) int64;
    * ``part_labels`` (V,) int64, GRAB contact ids (palm 22 right / 21 left);
    * ``pose_mean`` (45,) float, radians, the relaxed pose (``flat_hand_mean``
      adds it to ``hand_pose`` when False, as smplx does);
    * ``pose_precision`` (45,) float, 1 / radians^2, diagonal prior precision;
    * ``limit_lower``, ``limit_upper`` (15, 3) float, radians, per joint and axis.

    side: "right" or "left". dtype: torch.float32 (default) or torch.float64.
    flat_hand_mean: when True (default, as GRAB uses MANO) a zero ``hand_pose``
    is the flat hand; when False it is the relaxed pose.
    """

    def __init__(self, side: str = "right", dtype: torch.dtype = torch.float32, flat_hand_mean: bool = True):
        super().__init__()
        if side not in ("right", "left"):
            raise ValueError(f'side must be "right" or "left", got {side!r}')
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        self.side = side
        self.flat_hand_mean = flat_hand_mean
        t = build_template()
        verts, joints = t.vertices, t.joints
        vdirs, jdirs, faces = t.shapedirs, t.joint_shapedirs, t.faces
        lo, hi = _right_limits()
        relaxed = _right_relaxed()
        if side == "left":
            flip = np.array([-1.0, 1.0, 1.0])
            verts, joints = verts * flip, joints * flip
            vdirs, jdirs = vdirs * flip[:, None], jdirs * flip[:, None]
            faces = faces[:, ::-1]
            sign = np.array([1.0, -1.0, -1.0])
            lo, hi = np.where(sign > 0, lo, -hi), np.where(sign > 0, hi, -lo)
            relaxed = (relaxed.reshape(15, 3) * sign).reshape(45)
        lo, hi = lo[1:], hi[1:]
        std = (hi - lo).reshape(45) / 4

        def buf(name, arr, dt=dtype):
            self.register_buffer(name, torch.tensor(np.array(arr), dtype=dt))

        buf("v_template", verts)
        buf("faces", faces, torch.int64)
        buf("shapedirs", vdirs)
        buf("j_template", joints)
        buf("joint_shapedirs", jdirs)
        buf("weights", t.weights)
        buf("parents", np.array(PARENTS), torch.int64)
        buf("tip_vertices", t.tip_vertices, torch.int64)
        labels = hand_joint_contact_ids(side)[np.argmax(t.weights, axis=1)]
        buf("part_labels", labels, torch.int64)
        buf("pose_mean", relaxed)
        buf("pose_precision", 1.0 / std**2)
        buf("limit_lower", lo)
        buf("limit_upper", hi)

    @property
    def num_vertices(self) -> int:
        return self.v_template.shape[0]

    @property
    def dtype(self) -> torch.dtype:
        return self.v_template.dtype

    def _param(self, x: torch.Tensor | None, n: int, name: str, B: int | None) -> torch.Tensor | None:
        if x is None:
            return None
        x = torch.as_tensor(x, dtype=self.dtype, device=self.v_template.device)
        if x.ndim != 2 or x.shape[1] != n or (B is not None and x.shape[0] != B):
            expect = f"(B, {n})" if B is None else f"({B}, {n})"
            raise ValueError(f"{name} must have shape {expect}, got {tuple(x.shape)}")
        return x

    def forward(
        self,
        global_orient: torch.Tensor | None = None,
        hand_pose: torch.Tensor | None = None,
        transl: torch.Tensor | None = None,
        betas: torch.Tensor | None = None,
    ) -> HandOutput:
        """Pose and shape the hand.

        global_orient: (B, 3) float, radians, axis-angle of the wrist.
        hand_pose: (B, 45) float, radians, 15 axis-angles in MANO joint order.
        transl: (B, 3) float, metres, added to every output point.
        betas: (B, k) float with k <= 10, shape coefficients (:data:`BETA_NAMES`).
        Missing arguments are zeros; B is taken from whichever is given (1 if none).
        Returns a :class:`HandOutput`.
        """
        given = [x for x in (global_orient, hand_pose, transl, betas) if x is not None]
        B = len(given[0]) if given else 1
        go = self._param(global_orient, 3, "global_orient", B)
        hp = self._param(hand_pose, 45, "hand_pose", B)
        tr = self._param(transl, 3, "transl", B)
        if betas is not None:
            betas = torch.as_tensor(betas, dtype=self.dtype, device=self.v_template.device)
            if betas.ndim != 2 or betas.shape[0] != B or betas.shape[1] > NUM_BETAS:
                raise ValueError(f"betas must have shape ({B}, k) with k <= {NUM_BETAS}, got {tuple(betas.shape)}")
        zeros = self.v_template.new_zeros
        go = zeros(B, 3) if go is None else go
        hp = zeros(B, 45) if hp is None else hp
        if not self.flat_hand_mean:
            hp = hp + self.pose_mean
        if betas is None:
            v_shaped = self.v_template.expand(B, -1, -1)
            j_rest = self.j_template.expand(B, -1, -1)
        else:
            k = betas.shape[1]
            v_shaped = self.v_template + torch.einsum("vck,bk->bvc", self.shapedirs[..., :k], betas)
            j_rest = self.j_template + torch.einsum("jck,bk->bjc", self.joint_shapedirs[..., :k], betas)
        pose = torch.cat([go, hp], dim=1).reshape(B, NUM_JOINTS, 3)
        kin = forward_kinematics(axis_angle_to_matrix(pose), j_rest, PARENTS)
        verts = linear_blend_skinning(v_shaped, self.weights, kin.rel_transforms)
        joints = kin.joints
        transforms = kin.transforms
        if tr is not None:
            verts = verts + tr[:, None]
            joints = joints + tr[:, None]
            transforms = transforms.clone()
            transforms[..., :3, 3] += tr[:, None]
        keypoints = torch.cat([joints, verts[:, self.tip_vertices]], dim=1)
        return HandOutput(verts, joints, keypoints, transforms)

    def pose_prior(self, hand_pose: torch.Tensor) -> torch.Tensor:
        """Gaussian prior around the relaxed pose: (B, 45) radians -> (B,) penalty."""
        return pose_prior_penalty(hand_pose, self.pose_mean, self.pose_precision)

    def limit_penalty(self, hand_pose: torch.Tensor) -> torch.Tensor:
        """Squared excess over the joint limits: (B, 45) radians -> (B,) radians^2."""
        return joint_limit_penalty(hand_pose, self.limit_lower, self.limit_upper)
