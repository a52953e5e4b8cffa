"""EPI structure-tensor disparity (after Wanner and Goldluecke, CVPR 2012 / TPAMI 2014).

In an epipolar-plane image a scene point draws a line whose slope is its disparity. Along star
direction ``(dv, du)`` (see `iimdepth.lightfield`), step t of the star shows the centre image shifted:
``I_t(p) = f(p + D t (dv, du))`` with ``D = k d`` (k the star interval, d the disparity per original view
step). Hence ``dI/dt = D * g_s`` with ``g_s = du dI/dx + dv dI/dy``. The structure tensor

    J = G_rho * [[g_s^2, g_s g_t], [g_s g_t, g_t^2]]

(inner scale: Gaussian pre-smoothing ``inner_sigma`` of every view; outer scale: Gaussian ``outer_sigma``
in space, all steps of the stack) gives the line orientation ``D = tan(phi)``, ``phi = atan2(2 J_st,
J_ss - J_tt) / 2``, and its coherence ``sqrt((J_ss - J_tt)^2 + 4 J_st^2) / (J_ss + J_tt)``.

Local orientation is only reliable for |D| up to about one pixel per step, so (as Wanner and Goldluecke
do for larger disparity ranges) the stacks are sheared by candidate disparities ``s`` spaced
``shear_step`` apart over ``disparity_range``; each shear measures the residual ``D - s``. Per pixel, the
four directions are merged by coherence-weighted averaging, and the shear whose residual lies in its own
interval (|D - s| <= 0.75 shear_step) with the highest coherence wins.

References
----------
.. [1] S. Wanner, B. Goldluecke, "Globally Consistent Depth Labeling of 4D Light Fields", CVPR 2012.
.. [2] S. Wanner, B. Goldluecke, "Variational Light Field Analysis for Disparity Estimation and
   Super-Resolution", IEEE TPAMI 36(3), 2014.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from iimdepth.classical import check_lightfield, check_range, grey, shift_image
from iimdepth.errors import InputError
from iimdepth.lightfield import DIRECTIONS, LightField


def _blur(img: np.ndarray, sigma: float) -> np.ndarray:
    import cv2

    if sigma <= 0:
        return img
    return cv2.GaussianBlur(img, (0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REFLECT)


def _d5(a: np.ndarray, axis: int) -> np.ndarray:
    """Five-point central derivative ``(-a[i+2] + 8 a[i+1] - 8 a[i-1] + a[i-2]) / 12`` (zero on the 2 edges)."""
    out = np.zeros_like(a)
    n = a.shape[axis]

    def sl(lo, hi):
        idx = [slice(None)] * a.ndim
        idx[axis] = slice(lo, n + hi if hi <= 0 else hi)
        return tuple(idx)

    out[sl(2, -2)] = (-a[sl(4, 0)] + 8.0 * a[sl(3, -1)] - 8.0 * a[sl(1, -3)] + a[sl(0, -4)]) / 12.0
    return out


def _orientation(stack: np.ndarray, dvec: tuple[int, int], inner: float, outer: float):
    """Residual slope and coherence at the centre step of one sheared (N, H, W) stack.

    The same five-point derivative is used along the steps and in space, so that the ratio of the two
    stays unbiased for band-limited texture (three-point differences bias the slope by several percent).
    """
    n = stack.shape[0]
    sm = np.stack([_blur(s, inner) for s in stack])
    gy = _d5(sm, 1)
    gx = _d5(sm, 2)
    dv, du = dvec
    gs = (du * gx + dv * gy)[2:-2] if n >= 5 else (du * gx + dv * gy)[1:-1]
    if n >= 5:
        gt = _d5(sm, 0)[2:-2]
        t = np.arange(2, n - 2) - (n - 1) / 2.0
    else:  # three views: central difference
        gt = 0.5 * (sm[2:] - sm[:-2])
        t = np.zeros(1)
    # outer scale: the interior steps, Gaussian-weighted towards the centre, then a spatial Gaussian
    wt = np.exp(-0.5 * (t / max(1.0, (n - 1) / 2.0)) ** 2).astype(np.float32)
    wt /= wt.sum()
    jss = _blur(np.tensordot(wt, gs * gs, axes=1).astype(np.float32), outer)
    jst = _blur(np.tensordot(wt, gs * gt, axes=1).astype(np.float32), outer)
    jtt = _blur(np.tensordot(wt, gt * gt, axes=1).astype(np.float32), outer)
    phi = 0.5 * np.arctan2(2.0 * jst, jss - jtt)
    slope = np.tan(np.clip(phi, -1.5, 1.5))
    coherence = np.sqrt((jss - jtt) ** 2 + 4.0 * jst**2) / (jss + jtt + 1e-9)
    return slope.astype(np.float32), coherence.astype(np.float32)


@dataclass
class EPIStructureTensor:
    """EPI structure-tensor estimator over the four star directions (a `DepthMethod`).

    Parameters
    ----------
    n_views : int
        Views per star direction (odd).
    disparity_range : (float, float)
        Disparities (px per original view step) the shears cover.
    shear_step : float
        Spacing of the shears in pixels per star step (the tensor's reliable range is about +-1).
    inner_sigma, outer_sigma : float
        Inner (pre-smoothing) and outer (integration) Gaussian scales, pixels.
    select_sigma : float
        Gaussian scale (px) over which coherences are compared when choosing the shear (0, the
        default: per pixel; a neighbourhood gained nothing: docs/decisions.md).

    Examples
    --------
    >>> from iimdepth.methods import get_method
    >>> m = get_method("epi-st", outer_sigma=2.0)
    >>> m.name
    'epi-st'
    """

    n_views: int = 9
    disparity_range: tuple[float, float] = (-3.5, 3.5)
    shear_step: float = 1.0
    inner_sigma: float = 0.8
    outer_sigma: float = 2.0
    select_sigma: float = 0.0
    name: str = "epi-st"
    #: |disparity| per star step beyond which its EPIs alias (its default range at interval 1; measured in
    #: docs/evaluation.md, "The star interval per method")
    star_step_limit = 3.5

    def __post_init__(self) -> None:
        self.disparity_range = check_range(self.disparity_range)
        if not (isinstance(self.shear_step, (int, float)) and 0.1 <= self.shear_step <= 2.0):
            raise InputError(f"shear_step must be in [0.1, 2] px per star step, got {self.shear_step!r}")
        for name in ("inner_sigma", "outer_sigma", "select_sigma"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 <= v <= 20):
                raise InputError(f"{name} must be a number in [0, 20] px, got {v!r}")
        if not isinstance(self.n_views, int) or self.n_views < 3 or self.n_views % 2 == 0:
            raise InputError(f"n_views must be an odd integer >= 3, got {self.n_views!r}")

    def estimate_with_confidence(self, lf: LightField, *, interval: int | None = None):
        """(disparity, coherence), both (H, W) float32; disparity per original view step."""
        k = check_lightfield(lf, self.n_views, interval, step_limit=self.star_step_limit)
        star = lf.star(self.n_views, k)
        g = grey(star.views)  # (4, N, H, W)
        n = self.n_views
        half = (n - 1) // 2
        lo, hi = self.disparity_range
        s_lo, s_hi = lo * k, hi * k  # in star pixels per step
        step = float(self.shear_step)
        shears = np.arange(np.floor(s_lo / step), np.ceil(s_hi / step) + 1) * step
        h, w = lf.size
        best = np.zeros((h, w), np.float32)
        best_c = np.full((h, w), -1.0, np.float32)
        best_any = np.zeros((h, w), np.float32)
        best_any_c = np.full((h, w), -1.0, np.float32)
        for s in shears:
            num = np.zeros((h, w), np.float32)
            den = np.zeros((h, w), np.float32)
            for di, (_, (dv, du)) in enumerate(DIRECTIONS):
                sheared = np.stack(
                    [shift_image(g[di, i], -s * (i - half) * dv, -s * (i - half) * du) for i in range(n)]
                )
                slope, coh = _orientation(sheared, (dv, du), self.inner_sigma, self.outer_sigma)
                wgt = coh * coh + 1e-6
                num += wgt * slope
                den += wgt
            resid = num / den
            coh = den / len(DIRECTIONS)
            if self.select_sigma > 0:  # decide on coherence over a neighbourhood: less noise-driven
                coh = _blur(coh.astype(np.float32), self.select_sigma)
            total = (s + resid).astype(np.float32)
            ok = (np.abs(resid) <= 0.75 * step) & (coh > best_c)
            best = np.where(ok, total, best)
            best_c = np.where(ok, coh, best_c)
            better = coh > best_any_c
            best_any = np.where(better, total, best_any)
            best_any_c = np.where(better, coh, best_any_c)
        none = best_c < 0
        best = np.where(none, best_any, best)
        best_c = np.where(none, best_any_c, best_c)
        d = np.clip(best / k, lo, hi).astype(np.float32)
        return d, np.sqrt(np.clip(best_c, 0, None)).astype(np.float32)

    def estimate(self, lf: LightField, *, interval: int | None = None) -> np.ndarray:
        """Centre-view disparity (H, W) float32, pixels per step of ``lf``'s view grid."""
        return self.estimate_with_confidence(lf, interval=interval)[0]

