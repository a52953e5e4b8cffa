"""Continuous sub-pixel refinement of a disparity map: Gauss-Newton on the photometric error over the views.

A label sweep knows the disparity only at its labels, and shifts the views with bilinear interpolation,
which smooths them by an amount that depends on the fractional shift (so the cost is biased towards
integer shifts, "pixel locking"). Starting from such an estimate, `gauss_newton` minimises per pixel

    E(d) = sum_w sum_v rho( I_v(p - d o_v) - I_c(p) )

over the views ``v`` (offsets ``o_v`` from the centre, in original view steps) of the pixel's chosen
view subset and a small edge-aware window ``w`` (the guided filter of He et al., TPAMI 2013, applied to
the normal equations), ``rho`` the Huber function with threshold ``truncation``. Each step linearises
the warped views with the centre view's gradient (the inverse-compositional form of Lucas-Kanade,
Baker and Matthews, IJCV 2004: at the solution the warped view equals the centre view, so its gradient
is the centre's), evaluates the warp at every pixel's own disparity (slanted and curved surfaces need no
fronto-parallel assumption) with bicubic interpolation, and solves the 1-D normal equation
``d += -sum(w J r) / sum(w J^2)``. Steps are limited to ``max_step`` px, and the total change to
``max_change`` px, so that a step into a textureless region cannot run away.
"""

from __future__ import annotations

import numpy as np

from iimdepth.errors import InputError


def gauss_newton(views: np.ndarray, offsets: np.ndarray, centre: np.ndarray, d0: np.ndarray, *,
                 view_masks: np.ndarray | None = None, subset: np.ndarray | None = None, iterations: int = 4,
                 radius: int = 2, eps: float = 1e-4, truncation: float = 0.1, interp: str = "cubic",
                 bounds: tuple[float, float] | None = None, max_step: float = 0.25,
                 max_change: float = 0.5, window: str = "guided") -> np.ndarray:
    """Refine ``d0`` (H, W) by Gauss-Newton steps on the robust photometric error (module doc).

    Parameters
    ----------
    views : (M, H, W) float32
        Grey views (the centre excluded).
    offsets : (M, 2)
        (dv, du) of each view from the centre, in the view steps ``d0`` is measured in.
    centre : (H, W) float32
        The grey centre view (also the guide of the window).
    d0 : (H, W)
        First estimate.
    view_masks, subset : (S, M) bool and (H, W) int, optional
        View subsets and each pixel's subset (e.g. its unoccluded half-grid); default: all views.
    iterations, radius, eps, truncation, interp, bounds, max_step, max_change
        Gauss-Newton steps; guided-filter window (``radius=0``: per pixel); Huber threshold; ``"cubic"``
        or ``"linear"`` interpolation; the disparity range; the limits of one step and of the total change.
    """
    import cv2

    views = np.asarray(views, np.float32)
    offsets = np.asarray(offsets, np.float32)
    centre = np.ascontiguousarray(centre, np.float32)
    d = np.array(d0, np.float32)
    if views.ndim != 3 or views.shape[1:] != d.shape or centre.shape != d.shape or len(offsets) != len(views):
        raise InputError(f"gauss_newton: views {views.shape}, offsets {offsets.shape}, centre {centre.shape} "
                         f"and d0 {d.shape} do not match")
    if view_masks is None:
        view_masks = np.ones((1, len(views)), bool)
        subset = np.zeros(d.shape, np.int64)
    view_masks = np.asarray(view_masks, bool)
    subset = np.asarray(subset, np.int64)
    flag = {"cubic": cv2.INTER_CUBIC, "linear": cv2.INTER_LINEAR}[interp]
    h, w = d.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    gx = cv2.Sobel(centre, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8, borderType=cv2.BORDER_REPLICATE)
    gy = cv2.Sobel(centre, cv2.CV_32F, 0, 1, ksize=3, scale=1 / 8, borderType=cv2.BORDER_REPLICATE)
    sectors, sector_of = np.unique(view_masks.T, axis=0, return_inverse=True)
    sector_of = sector_of.reshape(-1)
    if window == "guided" and radius > 0:
        gf = cv2.ximgproc.createGuidedFilter(centre, radius, float(eps))
        smooth = lambda x: gf.filter(x)  # noqa: E731
    elif radius > 0:
        smooth = lambda x: cv2.boxFilter(x, -1, (2 * radius + 1,) * 2, borderType=cv2.BORDER_REFLECT)  # noqa: E731
    else:
        smooth = None
    tau = np.float32(truncation)
    lo, hi = bounds if bounds is not None else (-np.inf, np.inf)
    start = d.copy()
    for _ in range(iterations):
        a_sec = np.zeros((len(sectors), h, w), np.float32)
        b_sec = np.zeros((len(sectors), h, w), np.float32)
        for m, (ov, ou) in enumerate(offsets):
            mx, my = xx - d * ou, yy - d * ov
            warped = cv2.remap(views[m], mx, my, flag, borderMode=cv2.BORDER_REPLICATE)
            r = warped - centre
            jac = -(gx * ou + gy * ov)
            wgt = tau / np.maximum(np.abs(r), tau)  # Huber weights
            wgt[(mx < 0) | (mx > w - 1) | (my < 0) | (my > h - 1)] = 0  # seen outside the view: no evidence
            s = sector_of[m]
            a_sec[s] += wgt * jac * jac
            b_sec[s] += wgt * jac * r
        a = np.zeros((h, w), np.float32)
        b = np.zeros((h, w), np.float32)
        for si in range(len(view_masks)):
            sel = subset == si
            if sel.any():
                a[sel] = a_sec[sectors[:, si]].sum(axis=0)[sel]
                b[sel] = b_sec[sectors[:, si]].sum(axis=0)[sel]
        if smooth is not None:
            a, b = np.maximum(smooth(a), 0), smooth(b)
        step = -b / (a + np.float32(1e-9))
        d = d + np.clip(step, -max_step, max_step)
        d = np.clip(d, start - max_change, start + max_change)
        d = np.clip(d, lo, hi).astype(np.float32)
    return d
