"""EPI cuboids of a star and training patches.

The network reads the four star directions as EPI cuboids: for direction d, the N views of the
direction stacked along a view axis, ``(N, C, H, W)``; all four together form the *star tensor*
``(4, N, C, H, W)`` (`iimdepth.models` contract, batch axis added by the caller). Along every
direction a point of disparity d moves by ``-d * k`` pixels along the direction vector per view step
(see `iimdepth.lightfield`), so the four cuboids share one slope sign and one network reads them all.

Training patches follow the paper: ``patch`` x ``patch`` pixels (32) at a stride (13), which gives the
paper's 38 x 38 = 1444 patches per 512 x 512 scene (the last row/column of patches is aligned to the
image edge), cut with ``context`` extra pixels on each side so the network sees real image content where
it would otherwise pad.

Examples
--------
>>> import numpy as np
>>> from iimdepth.lightfield import LightField
>>> lf = LightField(np.zeros((9, 9, 64, 64, 3), np.float32))
>>> star_tensor(lf.star()).shape
(4, 9, 3, 64, 64)
>>> len(patch_origins(512, 512, patch=32, stride=13))
1444
"""

from __future__ import annotations

import numpy as np

from iimdepth.errors import InputError
from iimdepth.lightfield import LightField, StarStack, star_offsets


def star_tensor(star: StarStack | np.ndarray) -> np.ndarray:
    """The four EPI cuboids of `star` as one float32 array ``(4, N, C, H, W)`` (network layout).

    Parameters
    ----------
    star : StarStack or ndarray (4, N, H, W, C)
    """
    views = star.views if isinstance(star, StarStack) else star
    if not isinstance(views, np.ndarray) or views.ndim != 5 or views.shape[0] != 4:
        shape = getattr(views, "shape", type(views).__name__)
        raise InputError(f"star must be a StarStack or a (4, N, H, W, C) array, got {shape}")
    return np.ascontiguousarray(np.moveaxis(views, -1, 2), dtype=np.float32)


def star_views_from_lf(lf_views: np.ndarray, *, n_views: int = 9, interval: int = 1) -> np.ndarray:
    """The star ``(4, N, H, W, C)`` of a raw ``(V, U, H, W, C)`` array (no checks of LightField; fast path)."""
    V, U = lf_views.shape[:2]
    off = star_offsets(n_views, interval)
    vi = off[..., 0] + V // 2
    ui = off[..., 1] + U // 2
    if vi.min() < 0 or ui.min() < 0 or vi.max() >= V or ui.max() >= U:
        raise InputError(
            f"a star of {n_views} views at interval {interval} does not fit a {V}x{U} view grid"
        )
    return lf_views[vi, ui]


def patch_origins(height: int, width: int, *, patch: int = 32, stride: int = 13) -> list[tuple[int, int]]:
    """Top-left corners ``(y, x)`` of the grid of training patches.

    Corners run ``0, stride, 2*stride, ...``; when the last one does not reach the image edge one more
    patch aligned to the edge is added (so a 512 px side gives 38 positions, as in the paper).
    """
    if patch < 1 or stride < 1:
        raise InputError(f"patch and stride must be positive, got patch={patch}, stride={stride}")
    if height < patch or width < patch:
        raise InputError(f"a {height}x{width} image is smaller than the {patch}x{patch} training patch")

    def axis(n: int) -> list[int]:
        pos = list(range(0, n - patch + 1, stride))
        if pos[-1] != n - patch:
            pos.append(n - patch)
        return pos

    return [(y, x) for y in axis(height) for x in axis(width)]


def crop_with_context(a: np.ndarray, y: int, x: int, size: int, context: int, *, axes: tuple[int, int]) -> np.ndarray:
    """Crop ``a[..., y - context : y + size + context, x - context : ...]`` on `axes` (H, W), edge-replicating
    where the window leaves the array."""
    ay, ax = axes
    h, w = a.shape[ay], a.shape[ax]
    ys = np.clip(np.arange(y - context, y + size + context), 0, h - 1)
    xs = np.clip(np.arange(x - context, x + size + context), 0, w - 1)
    if ys[0] == y - context and ys[-1] == y + size + context - 1:
        out = _slice(a, ay, ys[0], ys[-1] + 1)  # inside the array: a view, no copy
    else:
        out = np.take(a, ys, axis=ay)
    if xs[0] == x - context and xs[-1] == x + size + context - 1:
        out = _slice(out, ax, xs[0], xs[-1] + 1)
    else:
        out = np.take(out, xs, axis=ax)
    return out


def _slice(a: np.ndarray, axis: int, start: int, stop: int) -> np.ndarray:
    idx = [slice(None)] * a.ndim
    idx[axis] = slice(int(start), int(stop))
    return a[tuple(idx)]
