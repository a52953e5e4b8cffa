"""Warping views onto the centre view with a disparity map (the HCI sign convention).

Public API (the tests use it to check the disparity sign of data sets, renderers and augmentations):
with the right disparity and sign, every warped view matches the centre view except at occlusions and
noise, so `photometric_error` of an estimate also scores it where there is no ground truth.
"""

from __future__ import annotations

import cv2
import numpy as np

from iimdepth.errors import InputError
from iimdepth.lightfield import LightField


def warp_view_to_centre(view: np.ndarray, disparity: np.ndarray, dv: float, du: float) -> np.ndarray:
    """Resample `view` (H, W, C), taken at offset (dv, du) from the centre, onto the centre view grid.

    Centre pixel (y, x) is looked up at (y - d*dv, x - d*du) with bilinear interpolation.
    """
    h, w = disparity.shape
    if view.shape[:2] != (h, w):
        raise InputError(f"view is {view.shape[:2]} but disparity is {(h, w)}")
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    d = disparity.astype(np.float32)
    out = cv2.remap(
        np.ascontiguousarray(view, np.float32), xx - d * np.float32(du), yy - d * np.float32(dv),
        interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE,
    )
    return out.reshape(view.shape)


def photometric_error(
    lf: LightField, disparity: np.ndarray | None = None, *, sign: float = 1.0, border: int = 15,
    mask: np.ndarray | None = None,
) -> float:
    """Mean absolute difference (in [0, 1] units) between the centre view and every other view warped
    onto it with ``sign * disparity`` (default: the light field's GT), ignoring `border` px and pixels
    where `mask` is False."""
    d = lf.disparity if disparity is None else disparity
    if d is None:
        raise InputError("photometric_error needs a disparity map (the light field has no GT)")
    lf.require_full_grid("photometric_error")
    vc, uc = lf.centre_index
    centre = lf.centre_view
    h, w = lf.size
    keep = np.zeros((h, w), bool)
    keep[border : h - border, border : w - border] = True
    if mask is not None:
        keep &= mask
    errs = []
    for v in range(lf.grid[0]):
        for u in range(lf.grid[1]):
            if (v, u) == (vc, uc):
                continue
            warped = warp_view_to_centre(lf.views[v, u], sign * d, v - vc, u - uc)
            errs.append(np.abs(warped - centre).mean(axis=-1)[keep].mean())
    return float(np.mean(errs))
