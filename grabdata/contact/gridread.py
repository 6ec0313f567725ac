"""An object's grid SDF read at many hand vertices, each fine level only where it can apply.

:meth:`grabdata.objects.sdf.ObjectSDF.query` interpolates every point on
every level (a dense coarse lattice, then finer ones that exist only in
narrow bands around the surface) and keeps the finest level whose eight cell
corners are all stored. Most hand vertices of a frame are centimetres from
the object, where no fine cell is complete, so that work is thrown away (it
was about a third of the hand -> object cost per frame).

:func:`grid_values` returns the same bytes, reading a fine level only at the
points whose coarse cell, or a neighbour of it, holds a complete fine cell
(a mask per level, built once per grid from its stored keys: rigorous, so no
point that could use the level skips it; the neighbours absorb the
floating-point disagreement between a point's coarse and fine cell index at
cell borders). The per-point arithmetic is the grid's own
(:func:`grabdata.objects.sdf._trilinear`, the same torch operations).
"""

from __future__ import annotations

import weakref

import numpy as np
import torch
from scipy import ndimage

from grabdata.objects import sdf as _sdf

__all__ = ["grid_values"]

#: Per grid (weakly keyed): per fine level, a bool mask over the coarse cells.
_MASKS: "weakref.WeakKeyDictionary[_sdf.ObjectSDF, list[np.ndarray]]" = weakref.WeakKeyDictionary()


def _level_masks(sdf: _sdf.ObjectSDF) -> list[np.ndarray]:
    """Per fine level: (cx, cy, cz) bool over the coarse cells, True where the cell or a neighbour holds a
    complete cell of that level."""
    masks = _MASKS.get(sdf)
    if masks is None:
        top = sdf.levels[0]
        cells = tuple(n - 1 for n in top.shape)
        masks = []
        for lv in sdf.levels[1:]:
            r = int(round(top.spacing / lv.spacing))
            m = np.zeros(cells, dtype=bool)
            c = _sdf.complete_cells(lv)[0] // r
            m[c[:, 0], c[:, 1], c[:, 2]] = True
            masks.append(ndimage.binary_dilation(m, structure=np.ones((3, 3, 3), dtype=bool)))
        _MASKS[sdf] = masks
    return masks


def grid_values(sdf: _sdf.ObjectSDF, points: np.ndarray) -> np.ndarray:
    """``sdf.query(points)`` (no refinement, no gradient), skipping the fine levels where they cannot apply.

    sdf: an :class:`~grabdata.objects.sdf.ObjectSDF`; points: (N, 3)
    float64 metres, the object's frame. Returns (N,) float64 metres,
    positive outside: byte for byte what ``query`` returns.
    """
    p = np.ascontiguousarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {p.shape}")
    top = sdf.levels[0]
    with torch.no_grad():
        pt = torch.from_numpy(p)
        lo = torch.as_tensor(sdf.lo, dtype=pt.dtype)
        hi = torch.as_tensor(sdf.hi, dtype=pt.dtype)
        pc = torch.minimum(torch.maximum(pt, lo), hi)
        outside = torch.linalg.vector_norm(pt - pc, dim=-1)
        tensors = sdf._tensors(pt.dtype, pt.device)
        value, _ = _sdf._trilinear(pc, lo, top, *tensors[0])
        if len(sdf.levels) > 1:
            # each point's coarse cell, as the grid indexes it
            cell = np.floor((pc.numpy() - sdf.lo) / top.spacing).astype(np.int64)
            cell = np.clip(cell, 0, np.array(top.shape) - 2)
            for lv, (slots, vals), mask in zip(sdf.levels[1:], tensors[1:], _level_masks(sdf)):
                idx = np.flatnonzero(mask[cell[:, 0], cell[:, 1], cell[:, 2]])
                if len(idx) == 0:
                    continue
                it = torch.from_numpy(idx)
                v, ok = _sdf._trilinear(pc[it], lo, lv, slots, vals)
                value[it] = torch.where(ok, v, value[it])
        return (value + outside).numpy()
