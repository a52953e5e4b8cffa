"""Semi-global aggregation of a cost volume (Hirschmueller, TPAMI 2008), edge-aware.

A local cost volume decides each pixel from its window only, so textureless regions and repeated
patterns get whatever label happens to be lowest. Semi-global matching adds, along scan lines in
``directions`` (4: left/right/up/down, 8: and the diagonals), the cost of the best path that ends at
each pixel and label, with a penalty ``p1`` for a change of one label and ``p2`` for a larger jump:

    L_r(p, l) = C(p, l) + min(L_r(p-r, l), L_r(p-r, l +- 1) + p1, min_k L_r(p-r, k) + p2) - min_k L_r(p-r, k)

and returns ``S = sum_r L_r``. A one-label step costs little, so slanted surfaces (a slow drift of the
label) are kept; ``p2`` is divided by ``1 + |grad I| / grad_scale`` along the path, so that depth jumps
are cheap where the guide image has an edge (the usual adaptive P2).
"""

from __future__ import annotations

import numpy as np

from iimdepth.errors import InputError


def _scan(vol: np.ndarray, p1: float, p2: np.ndarray, out: np.ndarray, reverse: bool) -> None:
    """Aggregate along axis 0 of ``vol`` (N, L, M) into ``out`` (+=); ``p2`` (N, M) per step."""
    n = vol.shape[0]
    order = range(n - 1, -1, -1) if reverse else range(n)
    prev = None
    for i in order:
        c = vol[i]
        if prev is None:
            cur = c.copy()
        else:
            m = prev.min(axis=0)  # (M,)
            best = np.minimum(prev, (m + p2[i])[None])
            np.minimum(best[1:], prev[:-1] + p1, out=best[1:])
            np.minimum(best[:-1], prev[1:] + p1, out=best[:-1])
            cur = c + best - m[None]
        out[i] += cur
        prev = cur


def semi_global(cost: np.ndarray, guide: np.ndarray, *, p1: float, p2: float, grad_scale: float = 0.05,
                directions: int = 4) -> np.ndarray:
    """Semi-global aggregation of ``cost`` (L, H, W) guided by the grey image ``guide`` (H, W); module doc."""
    if cost.ndim != 3 or cost.shape[1:] != guide.shape:
        raise InputError(f"semi_global: cost {cost.shape} and guide {guide.shape} do not match")
    if directions not in (4,):
        raise InputError(f"semi_global: directions must be 4, got {directions!r}")
    p1 = np.float32(p1)
    g = np.asarray(guide, np.float32)
    # horizontal paths: (W, L, H)
    vol = np.ascontiguousarray(cost.transpose(2, 0, 1))
    gx = np.abs(np.diff(g, axis=1, prepend=g[:, :1]))  # (H, W): the step into x from x-1
    p2x = (np.float32(p2) / (1.0 + gx / grad_scale)).T.astype(np.float32)  # (W, H)
    acc = np.zeros_like(vol)
    _scan(vol, p1, p2x, acc, reverse=False)
    p2x_rev = np.roll(p2x, -1, axis=0)  # the step into x from x+1 crosses the same edge as into x+1
    _scan(vol, p1, p2x_rev, acc, reverse=True)
    total = np.ascontiguousarray(acc.transpose(1, 2, 0))  # (L, H, W)
    del vol, acc
    # vertical paths: (H, L, W)
    vol = np.ascontiguousarray(cost.transpose(1, 0, 2))
    gy = np.abs(np.diff(g, axis=0, prepend=g[:1]))
    p2y = (np.float32(p2) / (1.0 + gy / grad_scale)).astype(np.float32)  # (H, W)
    acc = np.zeros_like(vol)
    _scan(vol, p1, p2y, acc, reverse=False)
    _scan(vol, p1, np.roll(p2y, -1, axis=0), acc, reverse=True)
    total += acc.transpose(1, 0, 2)
    return total
