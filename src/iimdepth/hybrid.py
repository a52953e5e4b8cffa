"""``cnn3d2d-cv``: the paper's network, refined by a residual star cost volume around its estimate.

Beyond the paper. The two kinds of estimator fail differently (antinous, shipped weights): the
network is robust -- few gross errors, MSE x100 16.0 against 39.2 for the global cost volume -- but
rarely within 0.07 px (BadPix 0.07: 60 % against 20 %); the cost volume is precise where the
photo-consistency has one clear minimum and wrong by pixels where it has several. Searching the cost
volume only in a narrow window around the network's (filtered) estimate keeps the network's choice of
minimum and the cost volume's sub-pixel precision:

1. ``d0`` = the network (`iimdepth.models.inference.CNNMethod`);
2. ``base`` = the weighted median of ``d0`` guided by the centre view (`iimdepth.refine`): the
   residual volume is aggregated over a window, so its base must be piecewise smooth (with the raw,
   noisy ``d0`` as base: BadPix 44 % instead of 30 % after this step on antinous); where the median
   moved ``d0`` by more than the search half-width it has erased a structure thinner than its window
   (a bar, a wire), and ``d0`` is kept (without this guard a synthetic scene with bars went from
   MSE x100 7.3 to 46 instead of to 3.3);
3. ``d1 = base + argmin`` of the star cost volume (`iimdepth.classical.cost_volume.StarCostVolume`,
   same costs, occlusion-aware arms and guided-filter aggregation) over ``base + [-0.6, 0.6]`` px in
   13 steps, parabola-refined;
4. the same again around the weighted median of ``d1`` over ``[-0.3, 0.3]`` px in 7 steps.

Measured on antinous (no final WMF): with the stage-1 weights the network gave 22.43 MSE x100 /
83.7 % BadPix(0.07) and the refinement 9.15 / 22.4 %; with the shipped stage-2 weights 15.98 / 60.5 %
and 14.49 / 20.38 % (the global cost volume: 39.2 / 19.8 %); on six synthetic test scenes MSE x100
1.7-6.8x lower than the cost volume's and BadPix(0.07) between 2.2 points better and 10.6 points worse
(README, "Beyond the paper"). The window sizes were chosen on antinous with the stage-1 weights and
checked on the synthetic scenes; errors of the network beyond the +-0.9 px of the two passes are not
corrected (antinous' shadowed left side).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from iimdepth.errors import InputError
from iimdepth.lightfield import LightField

#: (half-width px, labels) of the residual searches, coarse to fine
DEFAULT_PASSES = ((0.6, 13), (0.3, 7))


class NetworkCostVolume:
    """A `DepthMethod`: network estimate, then residual cost-volume passes (see the module doc).

    Parameters
    ----------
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

    def __init__(self, *, passes=DEFAULT_PASSES, weights=None, precision: str = "auto", tile: int = 512,
                 device: str = "auto", tta: bool = False, progress: bool = False, cost: dict | None = None,
                 wmf_radius: int = 7, wmf_sigma: float = 25.5, net_method: Any = None) -> None:
        from iimdepth.classical.cost_volume import StarCostVolume

        try:
            self.passes = tuple((float(r), int(n)) for r, n in passes)
        except (TypeError, ValueError):
            raise InputError(f"cnn3d2d-cv: passes must be (half_width, n_labels) pairs, got {passes!r}") from None
        if not self.passes or any(not (r > 0 and n >= 3 and n % 2 == 1) for r, n in self.passes):
            raise InputError(f"cnn3d2d-cv: each pass needs half_width > 0 and an odd n_labels >= 3, got {passes!r}")
        if net_method is None:
            from iimdepth.models.inference import CNNMethod

            net_method = CNNMethod(weights=weights, precision=precision, tile=tile, device=device, tta=tta,
                                   progress=progress)
        self.net = net_method
        cost = dict(cost or {})
        cost.setdefault("n_views", getattr(getattr(self.net, "model", None), "n_views", 9))
        try:
            self.cv = StarCostVolume(**cost)
        except TypeError as exc:
            raise InputError(f"cnn3d2d-cv: bad cost options {sorted(cost)} ({exc})") from None
        self.wmf_radius, self.wmf_sigma = int(wmf_radius), float(wmf_sigma)

    def estimate(self, lf: LightField, *, interval: int | None = None) -> np.ndarray:
        """Centre-view disparity (H, W) float32, pixels per step of ``lf``'s view grid."""
        from iimdepth.classical.cost_volume import subpixel_argmin
        from iimdepth.refine import weighted_median

        d = self.net.estimate(lf, interval=interval)
        guide = lf.centre_view
        for half, n in self.passes:
            smooth = weighted_median(d, guide, radius=self.wmf_radius, sigma=self.wmf_sigma)
            # where the median moved the estimate by more than the search half-width it has erased a
            # structure thinner than its window (bars, wires): keep the estimate there
            base = np.where(np.abs(smooth - d) <= half, smooth, d).astype(np.float32)
            offsets = np.linspace(-half, half, n)
            cost = self.cv.cost_volume(lf, interval=interval, base=base, labels=offsets)
            d = base + subpixel_argmin(cost, offsets)
        return d.astype(np.float32)


def make(**options: Any) -> NetworkCostVolume:
    """Factory for `iimdepth.methods` (``get_method("cnn3d2d-cv", weights=..., passes=...)``)."""
    try:
        return NetworkCostVolume(**options)
    except TypeError as exc:
        raise InputError(f"cnn3d2d-cv: bad options {sorted(options)} ({exc})") from None
