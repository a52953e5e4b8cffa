"""A multi-view cost volume over the star views (plane sweep), edge-aware aggregation, sub-pixel WTA.

For each candidate disparity d (px per original view step, ``n_labels`` values evenly over
``disparity_range``), every star view at offset ``(v - vc, u - uc)`` is shifted onto the centre view
(`iimdepth.lightfield` convention: centre pixel p is seen at ``p - d (v - vc, u - uc)``) and compared with
it by the truncated absolute colour difference ``min(mean_c |I_v - I_c|, truncation)``.

* Occlusion: each star direction has two arms (the views before and after the centre). An occluder
  usually hides a point from one arm only, so a direction's cost is that of the arm whose cost is lower
  over a (2 ``arm_radius`` + 1)^2 box (deciding on raw per-pixel costs mostly follows noise:
  docs/decisions.md); the four directions are averaged.
* Edge-aware aggregation: each cost slice is smoothed by a guided filter (He et al., TPAMI 2013) guided
  by the centre view (``radius``, ``eps``), so the support follows image edges.
* Winner-takes-all with parabolic sub-pixel refinement: ``delta = (C[-1] - C[+1]) / (2 (C[-1] - 2 C[0] +
  C[+1]))`` label steps, clipped to +-0.5.

References
----------
.. [1] K. He, J. Sun, X. Tang, "Guided Image Filtering", IEEE TPAMI 35(6), 2013.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from iimdepth.classical import check_counts, check_lightfield, check_range, shift_image
from iimdepth.errors import InputError
from iimdepth.lightfield import LightField
from iimdepth.threads import ordered_map, per_thread


def parabola_delta(cm: np.ndarray, c0: np.ndarray, cp: np.ndarray) -> np.ndarray:
    """Offset (label steps, within +-0.5) of the vertex of the parabola through the costs at labels -1,
    0, +1; 0 where it is not convex (or a neighbour is missing, NaN)."""
    den = cm - 2.0 * c0 + cp
    with np.errstate(divide="ignore", invalid="ignore"):
        delta = np.where(den > 1e-12, (cm - cp) / (2.0 * den), 0.0)  # NaN > x is False
    return np.clip(delta, -0.5, 0.5)


def subpixel_argmin(cost: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Per pixel, the parabola-refined minimum of ``cost`` (L, H, W) over evenly spaced ``labels``."""
    n = cost.shape[0]
    idx = np.argmin(cost, axis=0)
    i0 = np.clip(idx, 1, n - 2)
    c0 = np.take_along_axis(cost, i0[None], 0)[0]
    cm = np.take_along_axis(cost, (i0 - 1)[None], 0)[0]
    cp = np.take_along_axis(cost, (i0 + 1)[None], 0)[0]
    delta = np.where(idx == i0, parabola_delta(cm, c0, cp), 0.0)  # the minimum on the first/last label: no refinement
    step = labels[1] - labels[0] if n > 1 else 0.0
    return (labels[idx] + delta * step).astype(np.float32)


@dataclass
class StarCostVolume:
    """Plane-sweep cost volume over the star views (a `DepthMethod`).

    Parameters
    ----------
    n_views : int
        Views per star direction (odd).
    disparity_range : (float, float)
        Range of candidate disparities, px per original view step.
    n_labels : int
        Number of candidate disparities (evenly spaced, ends included).
    truncation : float
        Truncation of the per-view absolute difference (intensity units, [0, 1]).
    radius, eps : int, float
        Guided-filter aggregation window radius (px) and regulariser (intensity^2 units);
        ``radius=0`` disables aggregation.
    occlusion_aware : bool
        Per direction, keep the better of its two arms (True) or average all views (False).
    arm_radius : int
        Radius of the box over which the two arms are compared (0: per pixel).
    colour : bool
        Colour views: per-channel absolute differences and a colour guide (True, the default), or the
        channel mean's differences and a grey guide (False: a lower MSE, but BadPix and the confidence's
        ranking mixed; docs/evaluation.md). Grey views: the same either way.

    Examples
    --------
    >>> from iimdepth.methods import get_method
    >>> get_method("cost-volume", n_labels=33).n_labels
    33
    """

    n_views: int = 9
    disparity_range: tuple[float, float] = (-3.5, 3.5)
    n_labels: int = 71
    truncation: float = 0.1
    radius: int = 4
    eps: float = 1e-4
    occlusion_aware: bool = True
    arm_radius: int = 3
    colour: bool = True
    name: str = "cost-volume"

    def __post_init__(self) -> None:
        self.disparity_range = check_range(self.disparity_range)
        if not isinstance(self.n_labels, int) or not 3 <= self.n_labels <= 1024:
            raise InputError(f"n_labels must be an integer in [3, 1024], got {self.n_labels!r}")
        if not (isinstance(self.truncation, (int, float)) and self.truncation > 0):
            raise InputError(f"truncation must be a positive number, got {self.truncation!r}")
        check_counts(self, "radius", "arm_radius")  # arm_radius -3 or 2.5 reached cv2.blur as a traceback
        if not (isinstance(self.eps, (int, float)) and self.eps > 0):
            raise InputError(f"eps must be a positive number, got {self.eps!r}")
        if not isinstance(self.n_views, int) or self.n_views < 3 or self.n_views % 2 == 0:
            raise InputError(f"n_views must be an odd integer >= 3, got {self.n_views!r}")
        if not isinstance(self.colour, bool):
            raise InputError(f"colour must be true or false, got {self.colour!r}")

    @property
    def labels(self) -> np.ndarray:
        lo, hi = self.disparity_range
        return np.linspace(lo, hi, self.n_labels).astype(np.float64)

    def cost_volume(self, lf: LightField, *, interval: int | None = None, base: np.ndarray | None = None,
                    labels: np.ndarray | None = None) -> np.ndarray:
        """The aggregated cost volume (n_labels, H, W) float32 (lower is better).

        With ``base`` (H, W), the candidates are ``base + label`` per pixel (a residual volume around a
        first estimate, `labels` being the offsets); the views are then resampled with `cv2.remap`.
        """
        labels = self.labels if labels is None else np.asarray(labels, np.float64)
        check_lightfield(lf, self.n_views, interval)  # before its size is read: a clear error for a bare array
        h, w = lf.size
        out = np.empty((labels.size, h, w), np.float32)
        for li, c in self.cost_slices(lf, labels, interval=interval, base=base):
            out[li] = c
        return out

    def cost_slices(self, lf: LightField, labels, *, interval: int | None = None, base: np.ndarray | None = None,
                    needed=None):
        """Yield ``(index, slice)`` of the aggregated cost volume label by label, (H, W) float32 each.

        What `cost_volume` stacks; a caller that reduces the volume as it goes (`iimdepth.hybrid`) keeps
        O(H W) memory. ``needed(index) -> bool`` skips labels no pixel will look at. The slice buffer is
        fresh per label (callers may keep it).
        """
        import cv2

        k = check_lightfield(lf, self.n_views, interval)
        star = lf.star(self.n_views, k)
        views = star.views  # (4, N, H, W, C)
        if not self.colour and views.shape[-1] > 1:
            views = views.mean(axis=-1, keepdims=True, dtype=np.float32)
        n = self.n_views
        half = (n - 1) // 2
        centre = np.ascontiguousarray(views[0, half])
        h, w = lf.size
        offsets = star.indices - np.array(lf.centre_index)  # (4, N, 2) (dv, du) in original steps
        guide = np.ascontiguousarray(centre if centre.shape[-1] == 3 else centre[..., 0])
        gf = None  # one guided filter per worker thread (its buffers are not shared)
        if self.radius > 0:
            gf = per_thread(lambda: cv2.ximgproc.createGuidedFilter(guide, self.radius, float(self.eps)))
        labels = np.asarray(labels, np.float64)
        if base is not None:
            base = np.asarray(base, np.float32)
            if base.shape != (h, w) or not np.isfinite(base).all():
                raise InputError(f"base disparity must be a finite {h}x{w} map, got {base.shape}")
            yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        tau = float(self.truncation)
        n_c = centre.shape[-1]
        to_mean = np.full((1, n_c), 1.0 / n_c, np.float32)  # channel mean (cv2.transform)
        win = 2 * self.arm_radius + 1
        src = [[np.ascontiguousarray(views[di, i]) for i in range(n)] for di in range(4)]

        def one(li: int) -> np.ndarray:
            d = labels[li]
            dd = None if base is None else base + np.float32(d)  # per-pixel candidate, once per label
            dir_cost = np.zeros((h, w), np.float32)
            for di in range(4):
                arms = []
                for side in (range(0, half), range(half + 1, n)):
                    acc = np.zeros((h, w), np.float32)
                    for i in side:
                        ov, ou = offsets[di, i]
                        if base is None:
                            shifted = shift_image(src[di][i], -d * ov, -d * ou)
                        else:  # per-pixel shift by (base + d) view steps
                            shifted = cv2.remap(src[di][i], xx - dd * np.float32(ou), yy - dd * np.float32(ov),
                                                cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
                            shifted = shifted.reshape(src[di][i].shape)
                        diff = cv2.absdiff(shifted, centre)
                        diff = cv2.transform(diff, to_mean) if n_c > 1 else diff.reshape(h, w)
                        cv2.add(acc, cv2.min(diff.reshape(h, w), tau), dst=acc)
                    arms.append(acc * np.float32(1.0 / len(side)))
                if self.occlusion_aware:
                    # pick the arm whose cost is lower over a small neighbourhood (a decision on raw
                    # per-pixel costs would mostly follow noise)
                    a_s = cv2.blur(arms[0], (win, win))
                    b_s = cv2.blur(arms[1], (win, win))
                    cv2.add(dir_cost, np.where(a_s <= b_s, arms[0], arms[1]), dst=dir_cost)
                else:
                    cv2.add(dir_cost, 0.5 * (arms[0] + arms[1]), dst=dir_cost)
            c = dir_cost * np.float32(0.25)
            return gf().filter(c) if gf is not None else c

        todo = [li for li in range(labels.size) if needed is None or needed(li)]
        # labels are independent and OpenCV releases the GIL: one label per thread, the same slices bit
        # for bit; on two cores about 20 % faster (antinous, 71 labels: 2.3-2.8 -> 1.8-2.1 s; OpenCV's own
        # threads inside each call did the rest before; docs/performance.md)
        slices = ordered_map(one, todo)
        for li, c in zip(todo, tqdm(slices, total=len(todo), desc="cost volume", unit="label", leave=False,
                                    disable=None)):
            yield li, c

    def estimate(self, lf: LightField, *, interval: int | None = None) -> np.ndarray:
        """Centre-view disparity (H, W) float32, pixels per step of ``lf``'s view grid."""
        cost = self.cost_volume(lf, interval=interval)
        return subpixel_argmin(cost, self.labels)

    def estimate_with_confidence(self, lf: LightField, *, interval: int | None = None):
        """``(disparity, confidence)``, (H, W) float32 each: the confidence of the same volume
        (`iimdepth.confidence.cost_volume_confidence`: peak ratio and local smoothness)."""
        from iimdepth.confidence import cost_volume_confidence

        cost = self.cost_volume(lf, interval=interval)
        d = subpixel_argmin(cost, self.labels)
        labels = self.labels
        return d, cost_volume_confidence(cost, d, label_step=float(labels[1] - labels[0]))

