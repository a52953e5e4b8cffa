"""``occlusion-cv``: an occlusion-aware plane sweep over every view, semi-global aggregation, a finer sweep.

The star cost volume (`iimdepth.classical.cost_volume`) compares the 32 star views with the centre
view; near a depth edge the views in which the centre pixel is hidden by an occluder spoil the cost.
This estimator uses all views of the (interval-sampled, ``n_views`` x ``n_views``) grid that the folder
holds -- 80 around the centre of a 9x9 grid, the 32 star views of a star-only folder -- and, per pixel
and candidate disparity, keeps the cost of the best of eight *half-grids*: the views on one side of a
line through the centre, at 0, 45, 90 and 135 degrees (views on the line belong to both sides). An
occluding edge near a pixel hides it only from the views on the occluder's side, so for a straight edge
one half-grid is free of occlusion (Kang, Szeliski and Chai, CVPR 2001, "shiftable windows and temporal
selection"; Wang, Efros and Ramamoorthi, ICCV 2015, for light fields). Steps:

1. Cost: per view the truncated absolute difference of the shifted grey view and the grey centre view
   (bilinear shifts), summed per half-grid and divided by its view count; each half-grid's slice is
   aggregated by a guided filter (He et al., TPAMI 2013) guided by the centre view; the per-pixel
   minimum over half-grids is the cost of the label. Labels every ``label_step`` px.
2. Semi-global aggregation of that volume (`iimdepth.classical.sgm`, Hirschmueller 2008), winner takes
   all, parabolic sub-pixel refinement.
3. A finer sweep: candidates ``base + offset`` per pixel (``residual_labels`` offsets within
   +-``residual_half`` px, so slanted surfaces are followed), ``base`` the weighted median of step 2
   (`iimdepth.refine`) where it stays within that window; the same cost and aggregation, parabola.
4. Pixels whose confidence (below) is under ``fill_confidence`` take the weighted median of their
   confident neighbours.
5. Optional (``refine_iterations``, off by default: it lost BadPix on the validation scenes):
   `iimdepth.classical.subpixel.gauss_newton`, continuous Gauss-Newton steps on the photometric error
   over the pixel's half-grid with bicubic interpolation.

`estimate_with_confidence` also returns a confidence in 0..1 from the local cost curve of step 1:
``1 - c_min / c_alt``, ``c_alt`` the lowest cost more than ``confidence_gap`` px from the minimum (an
unambiguous minimum gives values near 1; a flat or multi-modal curve, as in weak texture or at a
repeated pattern, near 0), and 0 where the final estimate lies more than ``confidence_gap`` px from
that minimum (the cost does not vouch for it there).

Measurements, the alternatives tried and which validation scenes chose each setting: docs/evaluation.md
("The occlusion-aware estimator").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from iimdepth.classical import check_counts, check_lightfield, check_range, grey, shift_image
from iimdepth.classical.cost_volume import subpixel_argmin
from iimdepth.errors import InputError, finite_number
from iimdepth.lightfield import LightField
from iimdepth.threads import ordered_map, per_thread

#: normals (dv, du) of the four lines through the centre that split the grid into half-grids
HALF_GRID_NORMALS = ((0, 1), (1, 0), (1, 1), (1, -1))


def grid_views(lf: LightField, n_views: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The present non-centre views of the ``n_views`` x ``n_views`` grid at interval ``k``.

    Returns ``(offsets, index)``: (M, 2) offsets (dv, du) in original view steps and (M, 2) grid indices.
    """
    if k * ((n_views - 1) // 2) > min(lf.centre_index[0], lf.grid[0] - 1 - lf.centre_index[0],
                                      lf.centre_index[1], lf.grid[1] - 1 - lf.centre_index[1]):
        raise InputError(f"a {n_views}x{n_views} grid at interval {k} does not fit the {lf.grid[0]}x{lf.grid[1]} views")
    present = lf.views_present
    vc, uc = lf.centre_index
    half = (n_views - 1) // 2
    off, idx = [], []
    for i in range(-half, half + 1):
        for j in range(-half, half + 1):
            if (i, j) == (0, 0):
                continue
            v, u = vc + i * k, uc + j * k
            if present[v, u]:
                off.append((i * k, j * k))
                idx.append((v, u))
    if not present[vc, uc]:
        raise InputError("the light field lacks its centre view")
    if len(off) < 2:
        raise InputError(f"only {len(off)} view(s) besides the centre in the {n_views}x{n_views} grid")
    return np.array(off, np.int64), np.array(idx, np.int64)


def half_grid_masks(offsets: np.ndarray) -> np.ndarray:
    """(S, M) bool: the views of each half-grid (both sides of the 4 lines); empty and repeated
    half-grids are dropped. (The whole grid never competes: its mean cost is about the mean of two
    complementary half-grids', so never below the lower of them.)"""
    masks = []
    for n in HALF_GRID_NORMALS:
        s = offsets @ np.array(n)
        masks += [s >= 0, s <= 0]
    masks = np.array(masks)
    keep = masks.any(axis=1)  # half-grids with no view are dropped
    masks = masks[keep]
    _, first = np.unique(masks, axis=0, return_index=True)  # and duplicates (a one-line star)
    return masks[np.sort(first)]


def cost_confidence(cost: np.ndarray, labels: np.ndarray, disparity: np.ndarray, gap: float) -> np.ndarray:
    """``1 - c_min / c_alt`` in 0..1: ``c_min`` the cost at the minimum, ``c_alt`` the lowest cost of labels
    more than ``gap`` px from ``disparity`` (module doc)."""
    c_min = cost.min(axis=0)
    far = np.abs(labels[:, None, None] - disparity[None]) > gap
    c_alt = np.where(far, cost, np.inf).min(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        conf = np.where(np.isfinite(c_alt) & (c_alt > 0), 1.0 - c_min / c_alt, 0.0)
    return np.clip(conf, 0.0, 1.0).astype(np.float32)


@dataclass
class OcclusionCostVolume:
    """Occlusion-aware plane sweep over all views, then Gauss-Newton refinement (a `DepthMethod`; module doc).

    Parameters
    ----------
    n_views : int
        Views per side of the grid used (odd; the grid is sampled at the largest interval that fits).
    disparity_range : (float, float)
        Candidate disparities, px per original view step.
    label_step : float
        Spacing of the candidate disparities (px).
    truncation : float
        Truncation of the per-view absolute grey difference ([0, 1] units).
    radius, eps : int, float
        Guided-filter aggregation of the cost (px, intensity^2).
    half_grids : bool
        Per pixel the best half-grid (True) or every view averaged (False: no occlusion handling).
    colour, colour_guide : bool
        The absolute difference as the mean over the colour channels, and the RGB centre view as the
        aggregation's guide (False: the grey image for both).
    sgm_p1, sgm_p2, sgm_grad : float
        Semi-global aggregation of the cost volume (`iimdepth.classical.sgm`; ``sgm_p2=0``: none):
        penalties of a one-label change and of a jump (cost units), and the guide gradient that halves
        the jump penalty.
    fill_confidence, fill_radius : float, int
        Pixels whose confidence is below ``fill_confidence`` take the weighted median (guided by the
        centre view, `iimdepth.refine.weighted_median`) of the confident pixels within ``fill_radius``
        (``fill_confidence=0``: none).
    residual_half, residual_labels, residual_sgm : float, int, bool
        The finer sweep of step 3 (``residual_labels=0``: none) and whether it is aggregated semi-globally.
    refine_iterations : int
        Gauss-Newton steps (0: none).
    refine_radius, refine_eps : int, float
        The guided-filter window of the Gauss-Newton normal equations.
    refine_interp : str
        ``"cubic"`` or ``"linear"`` view interpolation in the refinement.
    confidence_gap : float
        Distance (px) beyond which a label counts as an alternative minimum in the confidence.
    """

    n_views: int = 9
    disparity_range: tuple[float, float] = (-3.5, 3.5)
    label_step: float = 0.2
    truncation: float = 0.05
    radius: int = 4
    eps: float = 1e-4
    half_grids: bool = True
    colour: bool = False
    colour_guide: bool = False
    sgm_p1: float = 0.001
    sgm_p2: float = 0.01
    sgm_grad: float = 0.05
    fill_confidence: float = 0.1
    residual_half: float = 0.3
    residual_labels: int = 13
    residual_sgm: bool = True
    fill_radius: int = 7
    refine_iterations: int = 0
    refine_radius: int = 2
    refine_eps: float = 1e-4
    refine_interp: str = "cubic"
    refine_window: str = "guided"
    confidence_gap: float = 0.3
    progress: bool = True
    name: str = "occlusion-cv"

    def __post_init__(self) -> None:
        self.disparity_range = check_range(self.disparity_range)
        if not isinstance(self.n_views, int) or self.n_views < 3 or self.n_views % 2 == 0:
            raise InputError(f"n_views must be an odd integer >= 3, got {self.n_views!r}")
        if not (isinstance(self.label_step, (int, float)) and 0 < self.label_step <= 1):
            raise InputError(f"label_step must be in (0, 1] px, got {self.label_step!r}")
        if not (isinstance(self.truncation, (int, float)) and self.truncation > 0):
            raise InputError(f"truncation must be a positive number, got {self.truncation!r}")
        check_counts(self, "radius", "refine_radius", "refine_iterations", "residual_labels")
        for name in ("eps", "refine_eps"):  # eps -1 failed in OpenCV's guided filter, with a traceback
            v = getattr(self, name)
            if not (finite_number(v.item() if isinstance(v, np.generic) else v) and v >= 0):
                raise InputError(f"{name} must be a number >= 0, got {v!r}")
        if self.refine_interp not in ("cubic", "linear"):
            raise InputError(f"refine_interp must be 'cubic' or 'linear', got {self.refine_interp!r}")
        lo, hi = self.disparity_range
        if (hi - lo) / self.label_step > 2048:
            raise InputError(f"{(hi - lo) / self.label_step:.0f} labels: widen label_step or narrow the range")

    @property
    def labels(self) -> np.ndarray:
        lo, hi = self.disparity_range
        n = int(round((hi - lo) / self.label_step)) + 1
        return np.linspace(lo, hi, max(n, 3))

    def cost_volume(self, lf: LightField, *, interval: int | None = None, base: np.ndarray | None = None,
                    labels: np.ndarray | None = None):
        """``(cost, subset, labels, (offsets, masks, k))``: the aggregated (L, H, W) cost per label of the
        original view grid's disparity, the (L, H, W) uint8 index of the winning half-grid, the labels,
        and the views' offsets, half-grids and interval.

        With ``base`` (H, W) the candidates are ``base + label`` per pixel (a residual volume around an
        estimate; `labels` are then the offsets), the views resampled with `cv2.remap`.
        """
        import cv2

        k = check_lightfield(lf, self.n_views, interval)  # the grid's interval: the largest that fits
        offsets, index = grid_views(lf, self.n_views, k)
        masks = half_grid_masks(offsets) if self.half_grids else np.ones((1, len(offsets)), bool)
        colour = self.colour and lf.channels == 3
        pick = (lambda a: np.ascontiguousarray(a)) if colour else grey  # noqa: E731
        centre = pick(lf.centre_view)
        views = [pick(lf.views[v, u]) for v, u in index]
        to_mean = np.full((1, 3), 1.0 / 3.0, np.float32)
        guide = np.ascontiguousarray(lf.centre_view) if self.colour_guide and lf.channels == 3 else grey(lf.centre_view)
        gf = None  # one guided filter per worker thread (its buffers are not shared)
        if self.radius > 0:
            gf = per_thread(lambda: cv2.ximgproc.createGuidedFilter(guide, self.radius, float(self.eps)))
        # views with the same half-grid membership are summed once (a "sector"), then sectors per half-grid
        sectors, sector_of = np.unique(masks.T, axis=0, return_inverse=True)
        sector_of = sector_of.reshape(-1)
        count = masks.sum(axis=1).astype(np.float32)
        labels = self.labels if labels is None else np.asarray(labels, np.float64)
        h, w = lf.size
        if base is not None:
            base = np.asarray(base, np.float32)
            if base.shape != (h, w) or not np.isfinite(base).all():
                raise InputError(f"base disparity must be a finite {h}x{w} map, got {base.shape}")
            yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        cost = np.empty((labels.size, h, w), np.float32)
        subset = np.empty((labels.size, h, w), np.uint8)
        tau = float(self.truncation)

        def one(li: int) -> None:
            d = labels[li]
            acc = np.zeros((len(sectors), h, w), np.float32)
            dd = None if base is None else base + np.float32(d)
            for m, (ov, ou) in enumerate(offsets):
                if dd is None:
                    shifted = shift_image(views[m], -d * ov, -d * ou)
                else:
                    shifted = cv2.remap(views[m], xx - dd * np.float32(ou), yy - dd * np.float32(ov), cv2.INTER_LINEAR,
                                        borderMode=cv2.BORDER_REPLICATE)
                diff = cv2.absdiff(shifted.reshape(centre.shape), centre)
                if colour:
                    diff = cv2.transform(diff, to_mean).reshape(h, w)
                a = acc[sector_of[m]]
                cv2.add(a, cv2.min(diff, tau), dst=a)
            best = np.full((h, w), np.inf, np.float32)
            best_s = np.zeros((h, w), np.uint8)
            for s in range(len(masks)):
                c = acc[sectors[:, s]].sum(axis=0) * (1.0 / count[s])
                if gf is not None:
                    c = gf().filter(c)
                better = c < best
                best[better] = c[better]
                best_s[better] = s
            cost[li], subset[li] = best, best_s

        # labels are independent and OpenCV releases the GIL: one label per thread (docs/performance.md)
        for _ in tqdm(ordered_map(one, range(labels.size)), total=labels.size, desc="occlusion cost", unit="label",
                      leave=False, disable=None if self.progress else True):
            pass
        return cost, subset, labels, (offsets, masks, k)

    def sweep_around(self, lf: LightField, d: np.ndarray, half: float, n: int, *,
                     interval: int | None = None) -> np.ndarray:
        """Step 3 of the module doc: the best of ``n`` candidates ``base + offset`` per pixel, offsets within
        +-``half`` px, ``base`` the weighted median of ``d`` where it stays within ``half`` of it."""
        from iimdepth.classical.sgm import semi_global
        from iimdepth.refine import weighted_median

        d = np.asarray(d, np.float32)
        base = weighted_median(d, lf.centre_view, radius=self.fill_radius)
        base = np.where(np.abs(base - d) <= half, base, d).astype(np.float32)
        offs = np.linspace(-half, half, n)
        rcost = self.cost_volume(lf, interval=interval, base=base, labels=offs)[0]
        if self.sgm_p2 > 0 and self.residual_sgm:
            rcost = semi_global(rcost, grey(lf.centre_view), p1=self.sgm_p1, p2=self.sgm_p2, grad_scale=self.sgm_grad)
        return (base + subpixel_argmin(rcost, offs)).astype(np.float32)

    def estimate_with_confidence(self, lf: LightField, *, interval: int | None = None):
        """(disparity, confidence), (H, W) float32 each; disparity per original view step (module doc)."""
        from iimdepth.classical.sgm import semi_global
        from iimdepth.classical.subpixel import gauss_newton
        from iimdepth.refine import weighted_median

        guide = grey(lf.centre_view)
        cost, subset, labels, (offsets, masks, k) = self.cost_volume(lf, interval=interval)
        d_local = subpixel_argmin(cost, labels)
        conf = cost_confidence(cost, labels, d_local, self.confidence_gap)
        d = d_local
        if self.sgm_p2 > 0:
            d = subpixel_argmin(semi_global(cost, guide, p1=self.sgm_p1, p2=self.sgm_p2, grad_scale=self.sgm_grad), labels)
        if self.residual_labels > 0:
            d = self.sweep_around(lf, d, self.residual_half, self.residual_labels, interval=interval)
        if self.fill_confidence > 0:  # ambiguous pixels from their confident neighbours
            low = conf < self.fill_confidence
            filled = weighted_median(d, lf.centre_view, radius=self.fill_radius, mask=~low)
            d = np.where(np.isfinite(filled) & low, filled, d).astype(np.float32)
        if self.refine_iterations > 0:
            idx = np.clip(np.rint((d - labels[0]) / (labels[1] - labels[0])).astype(np.int64), 0, labels.size - 1)
            chosen = np.take_along_axis(subset, idx[None], 0)[0]
            del cost, subset
            index = grid_views(lf, self.n_views, k)[1]
            views = np.stack([grey(lf.views[v, u]) for v, u in index])
            d = gauss_newton(views, offsets, guide, d, view_masks=masks, subset=chosen,
                             iterations=self.refine_iterations, radius=self.refine_radius, eps=self.refine_eps,
                             truncation=self.truncation, interp=self.refine_interp, window=self.refine_window,
                             bounds=self.disparity_range)
        # where the result left the local cost's minimum, the cost does not vouch for it
        conf = np.where(np.abs(d - d_local) > self.confidence_gap, np.float32(0), conf).astype(np.float32)
        return d.astype(np.float32), conf

    def views_read(self, lf: LightField, *, interval: int | None = None) -> np.ndarray:
        """(K, 2) (v, u) of the views read (`iimdepth.methods.views_read`): every present view of the grid
        and the centre, so `iimdepth.consistency` holds out only the views outside the grid."""
        k = check_lightfield(lf, self.n_views, interval)
        return np.concatenate([grid_views(lf, self.n_views, k)[1], [lf.centre_index]])

    def estimate(self, lf: LightField, *, interval: int | None = None) -> np.ndarray:
        """Centre-view disparity (H, W) float32, pixels per step of ``lf``'s view grid."""
        return self.estimate_with_confidence(lf, interval=interval)[0]

