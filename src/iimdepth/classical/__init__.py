"""Non-learned depth estimators behind the `iimdepth.methods.DepthMethod` interface.

* `structure_tensor.EPIStructureTensor` ("epi-st"): local EPI orientation from the structure tensor
  (Wanner and Goldluecke, CVPR 2012 / TPAMI 2014) on the four star directions, over sheared stacks.
* `cost_volume.StarCostVolume` ("cost-volume"): a plane-sweep cost volume over the star views with
  occlusion-aware arms, guided-filter aggregation and parabolic sub-pixel refinement.
"""

from __future__ import annotations

import numpy as np

from iimdepth.errors import InputError
from iimdepth.lightfield import LightField

LUMA = np.array([0.299, 0.587, 0.114], np.float32)


def grey(views: np.ndarray) -> np.ndarray:
    """(..., C) float32 views to (...) luminance (C = 1 or 3)."""
    if views.shape[-1] == 1:
        return np.ascontiguousarray(views[..., 0])
    return np.ascontiguousarray(views @ LUMA)


def check_lightfield(lf, n_views: int, interval: int | None, *, step_limit: float | None = None) -> int:
    """Check the input of an estimator and return the star interval to use (`interval`, or when None the
    one `LightField.star_interval` picks for a method reading at most `step_limit` px per star step)."""
    if not isinstance(lf, LightField):
        raise InputError(f"expected a LightField, got {type(lf).__name__}")
    if interval is not None and (isinstance(interval, bool) or not isinstance(interval, (int, np.integer))
                                 or interval < 1):
        raise InputError(f"interval must be a positive whole number of views, got {interval!r}")
    if interval is None:
        if lf.max_star_interval(n_views) < 1:
            raise InputError(
                f"a star of {n_views} views per direction needs at least {n_views}x{n_views} views, "
                f"this light field has {lf.grid[0]}x{lf.grid[1]}"
            )
        interval = lf.star_interval(n_views, None, step_limit=step_limit)
    return int(interval)


#: the largest |disparity| (px per view step) a search may be asked for: beyond it the outer views of even a
#: 3x3 star are shifted past any image, and the labels are too far apart to mean anything
MAX_SEARCH_DISPARITY = 1000.0


def check_counts(settings, *names: str) -> None:
    """`InputError` unless each field `names` of `settings` is a non-negative integer (not a bool): radii,
    iteration and label counts of the sweeps, which OpenCV or numpy otherwise refused with a traceback."""
    for name in names:
        v = getattr(settings, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise InputError(f"{name} must be a non-negative integer, got {v!r}")


def check_range(disparity_range) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in disparity_range)
    except (TypeError, ValueError):
        raise InputError(f"disparity_range must be (lo, hi), got {disparity_range!r}") from None
    if not (np.isfinite(lo) and np.isfinite(hi) and hi > lo):
        raise InputError(f"disparity_range must be finite with hi > lo, got {disparity_range!r}")
    if max(abs(lo), abs(hi)) > MAX_SEARCH_DISPARITY:  # +-1e300 ran, every pixel at the middle label
        raise InputError(f"disparity_range must lie within +-{MAX_SEARCH_DISPARITY:g} px per view step (views "
                         f"that far apart share no content), got {disparity_range!r}")
    return lo, hi


def shift_image(img: np.ndarray, dy: float, dx: float) -> np.ndarray:
    """``out(y, x) = img(y + dy, x + dx)`` with bilinear interpolation and replicated borders."""
    import cv2

    m = np.array([[1.0, 0.0, dx], [0.0, 1.0, dy]], np.float64)
    h, w = img.shape[:2]
    out = cv2.warpAffine(
        img, m, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE
    )
    return out.reshape(img.shape)
