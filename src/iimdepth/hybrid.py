"""``cnn3d2d-cv``: the paper's network, refined by a residual star cost volume around its estimate.

Beyond the paper. The two kinds of estimator fail differently: the network is robust (few gross
errors) but rarely within 0.07 px; the cost volume is precise where the photo-consistency has one
clear minimum and wrong by pixels where it has several. Searching the cost volume only in a narrow
window around the network's (filtered) estimate keeps the network's choice of minimum and the cost
volume's sub-pixel precision:

1. ``d0`` = the network (`iimdepth.models.inference.CNNMethod`);
2. ``base`` = the weighted median of ``d0`` guided by the centre view (`iimdepth.refine`): the
   volume is aggregated over a window, so its base must be piecewise smooth; where the median moved
   ``d0`` by more than the search half-width it has erased a structure thinner than its window (a
   bar, a wire), and ``d0`` is kept;
3. ``d1`` = the minimum of the *plain* star cost volume (`iimdepth.classical.cost_volume.StarCostVolume`,
   fronto-parallel labels every 0.1 px, the cost-volume method's own spacing) within ``base +- 0.6``
   px, parabola-refined: the cost volume's own answer wherever its minimum lies near the network's,
   the nearest local minimum elsewhere. Labels no pixel's window reaches are not computed, and the
   minimum is taken label by label (O(H W) memory). A residual volume here instead mixes, through its
   guided-filter aggregation, the costs of neighbours whose base is off by different amounts;
4. ``d2`` = ``base' + argmin`` of a *residual* volume over ``base' + [-0.3, 0.3]`` px in 7 steps,
   ``base'`` the weighted median of ``d1``: per-pixel candidates follow slanted surfaces, which
   fronto-parallel labels cannot.

Errors of the network beyond the +-0.9 px of the two searches are not corrected. The measurements
behind each step and the alternatives tried are in docs/decisions.md; the scores in README
("Beyond the paper") and docs/model_card_cnn3d2d.md.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from iimdepth.errors import InputError
from iimdepth.lightfield import LightField

#: half-width (px) of the search of the plain cost volume around the smoothed network estimate
DEFAULT_WINDOW = 0.6
#: label spacing (px) of that search: the cost-volume method's (7 px range / 70 steps)
DEFAULT_STEP = 0.1
#: (half-width px, labels) of the residual searches that follow, coarse to fine
DEFAULT_PASSES = ((0.3, 7),)


def windowed_argmin(cost_volume, lf: LightField, base: np.ndarray, half: float, step: float, *,
                    interval: int | None = None) -> np.ndarray:
    """Per pixel, the parabola-refined minimum of the plain cost volume over labels within ``base +- half``.

    Labels are the multiples of `step` covering ``[min(base) - half, max(base) + half]`` plus one on each
    side (the parabola's neighbours); `cost_volume` is a `StarCostVolume`. The same result as masking the
    dense volume outside each pixel's window and taking `subpixel_argmin` (the neighbours of a minimum at
    a window edge are real costs, so it is refined too), computed slice by slice.
    """
    from iimdepth.classical.cost_volume import parabola_delta

    base = np.asarray(base, np.float32)
    if not (half >= step > 0):
        raise InputError(f"cnn3d2d-cv: the window half-width ({half}) must be >= its label step ({step}) > 0")
    if not np.isfinite(base).all():
        raise InputError("cnn3d2d-cv: the network estimate has non-finite pixels")
    k0 = int(np.floor((float(base.min()) - half) / step)) - 1
    k1 = int(np.ceil((float(base.max()) + half) / step)) + 1
    labels = np.arange(k0, k1 + 1, dtype=np.float64) * step
    if labels.size > 4096:
        raise InputError(f"cnn3d2d-cv: the network estimate spans {base.min():.1f}..{base.max():.1f} px, "
                         f"{labels.size} labels of {step} px; is the input's view grid right?")
    # a label is needed where it lies in some pixel's window, or next to it (parabola neighbours)
    hist_edges = np.arange(k0, k1 + 2, dtype=np.float64) * step - step / 2  # label bins
    in_bin = np.histogram(base, bins=hist_edges)[0] > 0
    reach = int(np.ceil(half / step + 0.5)) + 1  # a base anywhere in its bin, plus the parabola neighbour
    needed_mask = np.convolve(in_bin.astype(np.int64), np.ones(2 * reach + 1, np.int64), mode="same") > 0
    h, w = base.shape
    best = np.full((h, w), np.inf, np.float32)
    best_i = np.full((h, w), -1, np.int64)
    c_minus = np.full((h, w), np.nan, np.float32)
    c_plus = np.full((h, w), np.nan, np.float32)
    prev, prev_i = None, None
    tol = np.float32(1e-6)
    for i, c in cost_volume.cost_slices(lf, labels, interval=interval, needed=lambda j: bool(needed_mask[j])):
        if prev_i == i - 1:  # the pixels whose best so far is the previous label get their right neighbour
            np.copyto(c_plus, c, where=best_i == i - 1)
        better = (np.abs(np.float32(labels[i]) - base) <= np.float32(half) + tol) & (c < best)
        best[better] = c[better]
        best_i[better] = i
        c_plus[better] = np.nan
        c_minus[better] = prev[better] if prev_i == i - 1 else np.nan
        prev, prev_i = c, i
    delta = parabola_delta(c_minus, best, c_plus)
    return (labels[best_i] + delta * step).astype(np.float32)


class NetworkCostVolume:
    """A `DepthMethod`: network estimate, a windowed search of the plain cost volume, residual passes (module doc).

    Parameters
    ----------
    window, step : float
        Half-width and label spacing (px) of the search of the plain cost volume (step 3 of the module
        doc); ``window=0`` skips it.
    passes : sequence of (half_width, n_labels)
        Residual searches, each around the weighted median of the previous estimate.
    weights, precision, tile, device, tta, progress
        Options of the network (`iimdepth.models.inference.CNNMethod`).
    cost : dict
        Options of `StarCostVolume` (truncation, radius, eps, occlusion_aware, arm_radius).
    wmf_radius, wmf_sigma : int, float
        The weighted median that smooths each base.
    """

    name = "cnn3d2d-cv"

    def __init__(self, *, window: float = DEFAULT_WINDOW, step: float = DEFAULT_STEP, passes=DEFAULT_PASSES,
                 weights=None, precision: str = "auto", tile: int = 512,
                 device: str = "auto", tta: bool = False, progress: bool = False, cost: dict | None = None,
                 wmf_radius: int = 7, wmf_sigma: float = 25.5, net_method: Any = None) -> None:
        from iimdepth.classical.cost_volume import StarCostVolume

        try:
            self.passes = tuple((float(r), int(n)) for r, n in passes)
        except (TypeError, ValueError):
            raise InputError(f"cnn3d2d-cv: passes must be (half_width, n_labels) pairs, got {passes!r}") from None
        try:
            self.window, self.step = float(window), float(step)
        except (TypeError, ValueError):
            raise InputError(f"cnn3d2d-cv: window and step must be numbers, got {window!r}, {step!r}") from None
        if self.window < 0 or (self.window > 0 and not self.window >= self.step > 0):
            raise InputError(f"cnn3d2d-cv: need window = 0 or window >= step > 0, got {window!r}, {step!r}")
        if not self.passes and self.window == 0:
            raise InputError("cnn3d2d-cv: nothing to search (window = 0 and no passes)")
        if any(not (r > 0 and n >= 3 and n % 2 == 1) for r, n in self.passes):
            raise InputError(f"cnn3d2d-cv: each pass needs half_width > 0 and an odd n_labels >= 3, got {passes!r}")
        if net_method is None:
            from iimdepth.models.inference import CNNMethod

            net_method = CNNMethod(weights=weights, precision=precision, tile=tile, device=device, tta=tta,
                                   progress=progress)
        elif isinstance(net_method, str):  # a method's name, as `-o net_method=epinet` gives it
            from iimdepth import methods

            if net_method == "cnn3d2d-cv":
                raise InputError("cnn3d2d-cv: net_method cannot be cnn3d2d-cv itself")
            net_method = methods.get_method(net_method)
        if not callable(getattr(net_method, "estimate", None)):
            raise InputError(f"cnn3d2d-cv: net_method must be a depth method or its name, got {net_method!r}")
        self.net = net_method
        cost = dict(cost or {})
        cost.setdefault("n_views", getattr(getattr(self.net, "model", None), "n_views", 9))
        # per-channel costs and a colour guide: around the network's estimate they keep more pixels within
        # 0.07 px than grey ones (docs/evaluation.md, "Grey costs for the plain sweep"), whatever the sweep's default
        cost.setdefault("colour", True)
        try:
            self.cv = StarCostVolume(**cost)
        except TypeError as exc:
            raise InputError(f"cnn3d2d-cv: bad cost options {sorted(cost)} ({exc})") from None
        self.wmf_radius, self.wmf_sigma = int(wmf_radius), float(wmf_sigma)

    @property
    def compute(self) -> dict:
        """The compute path of the network inside (`iimdepth.models.inference.CNNMethod.compute`)."""
        return self.net.compute

    @property
    def star_step_limit(self) -> float | None:
        """The network's (`iimdepth.methods.star_step_limit`): the searches run at its interval."""
        from iimdepth.methods import star_step_limit

        return star_step_limit(self.net)

    def estimate(self, lf: LightField, *, interval: int | None = None) -> np.ndarray:
        """Centre-view disparity (H, W) float32, pixels per step of ``lf``'s view grid."""
        return self._refine(lf, interval)[0]

    def estimate_with_confidence(self, lf: LightField, *, interval: int | None = None):
        """``(disparity, confidence)``: the confidence from the last residual volume and the map's local
        smoothness (`iimdepth.confidence.residual_confidence`), no extra work."""
        from iimdepth.confidence import residual_confidence

        d, cost = self._refine(lf, interval)
        return d, residual_confidence(cost, d)

    def _refine(self, lf: LightField, interval: int | None):
        """(disparity, the last residual cost volume or None): the steps of the module doc."""
        from iimdepth.classical.cost_volume import subpixel_argmin
        from iimdepth.methods import method_interval
        from iimdepth.refine import weighted_median

        interval = method_interval(self, lf, interval)  # once, so that the network and the searches agree
        d = np.asarray(self.net.estimate(lf, interval=interval), np.float32)
        guide = lf.centre_view

        def smoothed(d, half):
            smooth = weighted_median(d, guide, radius=self.wmf_radius, sigma=self.wmf_sigma)
            # where the median moved the estimate by more than the search half-width it has erased a
            # structure thinner than its window (bars, wires): keep the estimate there
            return np.where(np.abs(smooth - d) <= half, smooth, d).astype(np.float32)

        if self.window > 0:
            d = windowed_argmin(self.cv, lf, smoothed(d, self.window), self.window, self.step, interval=interval)
        cost = None
        for half, n in self.passes:
            base = smoothed(d, half)
            offsets = np.linspace(-half, half, n)
            cost = self.cv.cost_volume(lf, interval=interval, base=base, labels=offsets)
            d = base + subpixel_argmin(cost, offsets)
        return d.astype(np.float32), cost

