"""Gaussian perturbation of MANO-style hand parameters: RefineNet's training inputs (GRAB S.9.1).

RefineNet learns to correct near-miss grasps. Its inputs are the ground-truth
parameters of the frames selected for GrabNet plus zero-mean Gaussian noise
whose *variances* (not standard deviations) are, per S.9.1:

* finger joint rotations (45 axis-angle values, radians):  sigma^2 = 0.2 rad^2
* root (global) rotation (3 axis-angle values, radians):   sigma^2 = 0.004 rad^2
* translation (3 values, metres):                          sigma^2 = 0.05 m^2

The noise is added to each axis-angle component independently, as GrabNet
does. Draws are seeded (``numpy.random.default_rng(seed)``) and batched; the
same seed and batch give the same noise on every machine.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["NoiseVariances", "MANOParams", "perturb"]


@dataclass(frozen=True)
class NoiseVariances:
    """Variances of the added noise; defaults are the paper's values.

    hand_pose: rad^2, per finger-joint axis-angle component (paper 0.2).
    global_orient: rad^2, per root axis-angle component (paper 0.004).
    transl: m^2, per translation component (paper 0.05).
    """

    hand_pose: float = 0.2  # S.9.1: N(0, sigma^2 = 0.2), MANO finger joints rotation
    global_orient: float = 0.004  # S.9.1: N(0, sigma^2 = 0.004), root rotation
    transl: float = 0.05  # S.9.1: N(0, sigma^2 = 0.05), translation

    def __post_init__(self):
        for k in ("hand_pose", "global_orient", "transl"):
            if not getattr(self, k) >= 0:
                raise ValueError(f"variance {k} must be >= 0 (it is sigma^2, not sigma), got {getattr(self, k)}")


@dataclass(frozen=True)
class MANOParams:
    """A batch of MANO-style right-hand parameters.

    global_orient: (B, 3) float, radians, root axis-angle.
    hand_pose: (B, 45) float, radians, 15 finger joints x axis-angle (MANO order).
    transl: (B, 3) float, metres.
    """

    global_orient: np.ndarray
    hand_pose: np.ndarray
    transl: np.ndarray

    def __post_init__(self):
        B = None
        for k, width in (("global_orient", 3), ("hand_pose", 45), ("transl", 3)):
            a = np.asarray(getattr(self, k))
            if a.ndim != 2 or a.shape[1] != width or (B is not None and len(a) != B):
                raise ValueError(f"{k} must be (B, {width}) with the same B as the others, got shape {a.shape}")
            B = len(a)
            if not np.issubdtype(a.dtype, np.floating):
                a = a.astype(np.float64)
            object.__setattr__(self, k, a)


def perturb(params: MANOParams, seed: int = 0, variances: NoiseVariances = NoiseVariances()) -> MANOParams:
    """``params`` plus independent Gaussian noise of the given variances, seeded.

    params: a :class:`MANOParams` batch of B frames (float32 or float64; the
    dtype is kept). Returns a new :class:`MANOParams`; the inputs are not changed.
    The draw order is fixed (hand_pose, global_orient, transl, each (B, n)),
    so a given seed and B always give the same noise.
    """
    rng = np.random.default_rng(seed)
    out = {}
    for k in ("hand_pose", "global_orient", "transl"):
        a = getattr(params, k)
        noise = rng.standard_normal(a.shape) * np.sqrt(getattr(variances, k))
        out[k] = (a + noise).astype(a.dtype, copy=False)
    return MANOParams(**out)
