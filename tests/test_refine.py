"""Weighted median filter: exactness against the numpy reference, precision, edges, NaN, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from iimdepth.errors import InputError
from iimdepth.refine import weighted_median, weighted_median_reference


def _edge_width(d: np.ndarray, lo: float, hi: float) -> float:
    """Mean over rows of the number of pixels strictly between 10 % and 90 % of the step lo -> hi."""
    a, b = lo + 0.1 * (hi - lo), lo + 0.9 * (hi - lo)
    return float(((d > a) & (d < b)).sum(axis=1).mean())


@pytest.mark.parametrize("weight", ["exp", "iv1", "iv2", "off"])
def test_matches_reference_grey_guide(rng, weight):
    g = (rng.random((30, 34)) * 255).astype(np.uint8)
    d = rng.normal(size=(30, 34)).astype(np.float32)
    out = weighted_median(d, g, radius=3, sigma=20.0, weight=weight)
    ref = weighted_median_reference(d, g, radius=3, sigma=20.0, weight=weight)
    # exact up to the quantisation bound (tolerance 1e-3) plus float32 rounding
    assert np.abs(out - ref).max() <= 1.05e-3
    # and it is a real filter: most pixels change
    assert (np.abs(out - d) > 1e-2).mean() > 0.5


def test_precision_on_smooth_ramp_beats_opencv_float_path(rng):
    import cv2

    yy, xx = np.mgrid[0:64, 0:64]
    ramp = (0.05 * xx + 0.043 * yy - 3.0).astype(np.float32)  # ~5.9 px range
    g = (rng.random((64, 64)) * 255).astype(np.uint8)
    ref = weighted_median_reference(ramp, g, radius=4)
    err = np.abs(weighted_median(ramp, g, radius=4) - ref).max()
    assert err < 1.05e-3  # well under 0.01 px
    tight = np.abs(weighted_median(ramp, g, radius=4, tolerance=2e-4) - ref).max()
    assert tight < 2.5e-4
    naive = np.abs(cv2.ximgproc.weightedMedianFilter(g, ramp, 4, sigma=25.5) - ref).max()
    assert naive > 5 * err  # the trap the wrapper avoids (OpenCV's 256 float clusters)


def test_impulse_noise_and_sharp_edge(rng):
    h, w = 48, 64
    clean = np.where(np.arange(w)[None, :] < 30, -1.0, 1.5) * np.ones((h, 1))
    guide = np.where(np.arange(w)[None, :] < 30, 40, 200) * np.ones((h, 1))
    guide = np.clip(guide + rng.normal(0, 3, (h, w)), 0, 255).astype(np.uint8)
    noisy = clean.copy()
    hit = rng.random((h, w)) < 0.08
    noisy[hit] = rng.uniform(-3, 3, hit.sum())
    noisy = noisy.astype(np.float32)
    out = weighted_median(noisy, guide, radius=3, sigma=15.0)
    mse_before = np.mean((noisy - clean) ** 2)
    mse_after = np.mean((out - clean) ** 2)
    assert mse_after < 0.02 * mse_before
    width_before = _edge_width(noisy, -1.0, 1.5)
    width_after = _edge_width(out, -1.0, 1.5)
    assert width_after <= 0.1  # still a one-pixel step (0 pixels in the transition band)
    assert width_after < width_before
    # the step stays at the same column in every row
    assert np.all(out[:, 29] < 0) and np.all(out[:, 30] > 1)
    # contrast: a box mean of the same size widens the edge to several pixels
    import cv2

    box = cv2.blur(noisy, (7, 7))
    assert _edge_width(box, -1.0, 1.5) >= 4


def test_nan_and_mask(rng):
    g = (rng.random((24, 24)) * 255).astype(np.uint8)
    d = rng.normal(size=(24, 24)).astype(np.float32)
    dn = d.copy()
    dn[5:8, 5:8] = np.nan
    out = weighted_median(dn, g, radius=2)
    assert np.isfinite(out).all()  # filled from valid neighbours
    mask = np.isfinite(dn)
    ref = weighted_median_reference(np.where(mask, d, 0), g, radius=2, mask=mask)
    assert np.abs(out - ref).max() <= 1.05e-3
    # an explicit mask does the same as NaN
    out_m = weighted_median(np.where(mask, d, 1e6).astype(np.float32), g, radius=2, mask=mask)
    assert np.abs(out_m - out).max() <= 1.05e-3
    # a window with no valid pixel gives NaN, and an all-NaN map stays NaN
    dn2 = d.copy()
    dn2[:, :12] = np.nan
    assert np.isnan(weighted_median(dn2, g, radius=2)[:, :9]).all()
    assert np.isnan(weighted_median(np.full((8, 8), np.nan, np.float32), g[:8, :8], radius=1)).all()


def test_colour_guide_deterministic_and_exact_for_few_colours(rng):
    d = rng.normal(size=(32, 32)).astype(np.float32)
    g3 = (rng.random((32, 32, 3)) * 255).astype(np.uint8)
    a = weighted_median(d, g3, radius=3)
    b = weighted_median(d, g3, radius=3)
    assert np.array_equal(a, b)
    # few colours (on the 6-bit grid OpenCV clusters on): no clustering loss, so exact except for
    # near-ties that OpenCV's float32 balance cannot resolve (weights of far colours below 1e-7)
    palette = np.array([[0, 0, 0], [200, 40, 120], [40, 200, 80], [120, 120, 240]], np.uint8)
    blocks = palette[(np.arange(32)[:, None] // 8 + np.arange(32)[None, :] // 16) % 4]
    out = weighted_median(d, blocks, radius=3, sigma=60.0)
    ref = weighted_median_reference(d, blocks, radius=3, sigma=60.0)
    assert np.mean(np.abs(out - ref) <= 1.05e-3) > 0.99


def test_float_guide_and_constant_map():
    g = np.linspace(0, 1, 16 * 16, dtype=np.float32).reshape(16, 16, 1)
    out = weighted_median(np.full((16, 16), 0.25, np.float32), g, radius=2)
    assert out.dtype == np.float32 and np.all(out == 0.25)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"guide": np.zeros((10, 11), np.uint8)}, "guide is 10x11"),
        ({"guide": np.zeros((12, 12, 2), np.uint8)}, "guide must be"),
        ({"guide": np.zeros((12, 12), np.int32)}, "dtype"),
        ({"radius": 0}, "radius"),
        ({"sigma": -1.0}, "sigma"),
        ({"weight": "gauss"}, "weight"),
        ({"mask": np.ones((3, 3), bool)}, "mask has shape"),
        ({"disparity": np.zeros((12, 12, 2), np.float32)}, "disparity"),
    ],
)
def test_bad_input_raises_before_opencv(kwargs, match):
    args = {"disparity": np.zeros((12, 12), np.float32), "guide": np.zeros((12, 12), np.uint8)}
    args.update(kwargs)
    d, g = args.pop("disparity"), args.pop("guide")
    with pytest.raises(InputError, match=match):
        weighted_median(d, g, **args)


def test_colour_guided_filter_is_safe_and_identical_in_threads():
    """OpenCV's colour-guided weighted median is not thread-safe (two threads corrupted the heap): the
    wrapper serialises its calls, so threads get the serial results; a 0..255 float guide is refused."""
    from concurrent.futures import ThreadPoolExecutor

    rng = np.random.default_rng(3)
    guides = [rng.random((40, 40, 3)).astype(np.float32) for _ in range(2)]
    d = rng.normal(size=(40, 40)).astype(np.float32)
    serial = [weighted_median(d, g, radius=3) for g in guides]
    for _ in range(10):
        with ThreadPoolExecutor(2) as ex:
            out = [f.result() for f in [ex.submit(weighted_median, d, g, radius=3) for g in guides]]
        for a, b in zip(out, serial):
            np.testing.assert_array_equal(a, b)
    with pytest.raises(InputError, match="float guide must lie in 0..1"):
        weighted_median(d, guides[0] * 255, radius=3)
    assert weighted_median(d, guides[0], radius=3, tolerance=np.float32(1e-3)).shape == d.shape
    with pytest.raises(InputError, match="positive finite"):
        weighted_median(d, guides[0], radius=3, tolerance=float("inf"))
