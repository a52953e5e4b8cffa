"""Per-pixel confidence of a disparity map, in [0, 1] (higher: more likely within a small error).

The estimators' ``estimate_with_confidence`` (`iimdepth.methods`) build on these measures:

* `peak_ratio`: the ambiguity of a cost curve, ``1 - c1 / c2`` with c1 the lowest cost and c2 the
  lowest cost more than ``exclude`` labels away from it (the "naive peak ratio" PKRN of Hu and
  Mordohai, TPAMI 2012): 0 where a second, distant minimum is as good, towards 1 for one clear minimum.
* `smoothness`: ``exp(-s / scale)`` with s the local standard deviation of the map over a
  (2 ``radius`` + 1)^2 box: estimates that scatter between neighbours are rarely right, and the
  measure needs no cost volume.
* `cost_volume_confidence` (the star cost volume, "cost-volume"): the peak ratio with the second
  minimum more than ``exclude_px`` = 0.2 px away (whatever the label spacing: 2 labels of the default
  0.1 px, 7 of the captures' 0.029 px), eroded (the minimum over a (2 ``erode`` + 1)^2 box: an
  ambiguous neighbour makes a pixel doubtful too, since the aggregation window mixes it in), times
  `smoothness`.
* `residual_confidence` ("cnn3d2d-cv"): the square root of the peak ratio of its last residual cost
  volume (+-0.3 px around the refined estimate, labels 0.1 px apart) times `smoothness`.

Which measures and parameters, and the alternatives tried (cost curvature, the likelihood of the
minimum, the absolute cost, texture, agreement with the network or with the plain cost volume), with the
sparsification figures that chose them: docs/evaluation.md, "Confidence". The sparsification curve
that scores a confidence map against ground truth is `iimdepth.metrics.sparsification`.
"""

from __future__ import annotations

import numpy as np

from iimdepth.errors import InputError

__all__ = ["peak_ratio", "local_std", "smoothness", "cost_volume_confidence", "residual_confidence"]

_EPS = np.float32(1e-6)


def _check_cost(cost) -> np.ndarray:
    c = np.asarray(cost, np.float32)
    if c.ndim != 3 or c.shape[0] < 2:
        raise InputError(f"a cost volume must be (labels >= 2, H, W), got shape {c.shape}")
    return c


def peak_ratio(cost: np.ndarray, *, exclude: int = 2) -> np.ndarray:
    """``1 - c1 / c2`` per pixel of a cost volume (L, H, W), lower cost better (module doc); (H, W) float32.

    c2 is the lowest cost more than `exclude` labels from the minimum; 0 where every label is that close.
    """
    c = _check_cost(cost)
    i1 = np.argmin(c, axis=0)
    c1 = np.take_along_axis(c, i1[None], 0)[0]
    far = np.abs(np.arange(c.shape[0])[:, None, None] - i1[None]) > int(exclude)
    c2 = np.where(far, c, np.inf).min(axis=0)
    c2 = np.where(np.isfinite(c2), c2, c1)
    return np.clip(1.0 - (c1 + _EPS) / (c2 + _EPS), 0.0, 1.0).astype(np.float32)


def local_std(disparity: np.ndarray, *, radius: int = 2) -> np.ndarray:
    """Standard deviation of `disparity` over a (2 `radius` + 1)^2 box around each pixel (H, W) float32."""
    import cv2

    d = np.asarray(disparity, np.float32)
    if d.ndim != 2:
        raise InputError(f"disparity must be (H, W), got shape {d.shape}")
    d = np.where(np.isfinite(d), d, 0.0).astype(np.float32)
    k = (2 * int(radius) + 1,) * 2
    mean = cv2.blur(d, k, borderType=cv2.BORDER_REFLECT)
    var = cv2.blur(d * d, k, borderType=cv2.BORDER_REFLECT) - mean * mean
    return np.sqrt(np.maximum(var, 0.0)).astype(np.float32)


def smoothness(disparity: np.ndarray, *, radius: int = 2, scale: float = 0.1) -> np.ndarray:
    """``exp(-local_std / scale)`` in (0, 1]: 1 on a locally constant map (`scale` in px)."""
    if not scale > 0:
        raise InputError(f"scale must be positive, got {scale!r}")
    return np.exp(-local_std(disparity, radius=radius) / np.float32(scale)).astype(np.float32)


def cost_volume_confidence(cost: np.ndarray, disparity: np.ndarray, *, label_step: float, exclude_px: float = 0.2,
                           erode: int = 4, radius: int = 2, scale: float = 0.1) -> np.ndarray:
    """Confidence of a cost volume's winner-takes-all map: eroded `peak_ratio` (the labels `label_step`
    px apart, the second minimum more than `exclude_px` away) times `smoothness`."""
    import cv2

    if not label_step > 0:
        raise InputError(f"label_step must be positive, got {label_step!r}")
    pk = peak_ratio(cost, exclude=int(round(exclude_px / label_step)))
    if erode > 0:
        pk = cv2.erode(pk, np.ones((2 * int(erode) + 1,) * 2, np.uint8), borderType=cv2.BORDER_REFLECT)
    return (pk * smoothness(disparity, radius=radius, scale=scale)).astype(np.float32)


def residual_confidence(cost: np.ndarray | None, disparity: np.ndarray, *, exclude: int = 1, radius: int = 2,
                        scale: float = 0.1) -> np.ndarray:
    """Confidence of a map refined by a residual cost volume (L, H, W) around it: the square root of its
    `peak_ratio` times `smoothness` (`smoothness` alone where there is no residual volume, `cost` None)."""
    s = smoothness(disparity, radius=radius, scale=scale)
    if cost is None:
        return s
    return (np.sqrt(peak_ratio(cost, exclude=exclude)) * s).astype(np.float32)
