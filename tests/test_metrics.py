"""Metrics against hand-computed values and an independent restatement of the HCI toolkit's rules."""

from __future__ import annotations

import math

import numpy as np
import pytest

from iimdepth import metrics as M
from iimdepth.errors import InputError


def _hand_case():
    """40x40, GT 0; inside the 15 px border (10x10 = 100 px): 10 errors +0.05, 5 errors -0.2, 2 of +0.02."""
    gt = np.zeros((40, 40), np.float32)
    est = np.zeros((40, 40), np.float32)
    est[:15] = 9.0  # border: must be ignored
    est[:, 36:] = -9.0
    inner = est[15:25, 15:25]
    inner.flat[:10] = 0.05
    inner.flat[10:15] = -0.2
    inner.flat[15:17] = 0.02
    return est, gt


def test_hand_computed_values():
    est, gt = _hand_case()
    # mean e^2 = (10 * 0.0025 + 5 * 0.04 + 2 * 0.0004) / 100 = 0.002258
    assert M.mse_x100(est, gt) == pytest.approx(0.2258, rel=1e-5)
    assert M.rmse(est, gt) == pytest.approx(math.sqrt(0.002258), rel=1e-5)
    assert M.badpix(est, gt, 0.07) == pytest.approx(5.0)
    assert M.badpix(est, gt, 0.03) == pytest.approx(15.0)
    assert M.badpix(est, gt, 0.01) == pytest.approx(17.0)
    all_ = M.error_metrics(est, gt)
    assert set(all_) == {"mse_x100", "rmse", "badpix_0.07", "badpix_0.03", "badpix_0.01"}
    assert all_["badpix_0.01"] == pytest.approx(17.0)


def test_mask_and_non_finite_gt_are_excluded():
    est, gt = _hand_case()
    mask = np.ones_like(gt, bool)
    mask[15:25, 15:25].flat[10:15] = False  # drop the five -0.2 errors
    # 95 pixels left: (10 * 0.0025 + 2 * 0.0004) / 95
    assert M.mse_x100(est, gt, mask=mask) == pytest.approx(100 * 0.0258 / 95, rel=1e-5)
    gt2 = gt.copy()
    gt2[15:25, 15:25].flat[10:15] = np.nan
    assert M.mse_x100(est, gt2) == pytest.approx(M.mse_x100(est, gt, mask=mask))


def _hci_toolkit_restated(algo, gt, mask, thresh):
    """The HCI toolkit's definitions (evaluation_toolkit/source/toolkit/metrics): crop a 15 px boundary,
    MSE = average of (algo - gt)^2 weighted by the mask, times 100; BadPix = share of masked pixels with
    |algo - gt| > thresh, times 100."""
    b = 15
    a, g, m = algo[b:-b, b:-b], gt[b:-b, b:-b], mask[b:-b, b:-b].astype(float)
    mse = np.average((a - g) ** 2, weights=m) * 100
    bad = np.average((np.abs(a - g) > thresh).astype(float), weights=m) * 100
    return mse, bad


def test_agrees_with_independent_restatement(rng):
    gt = rng.uniform(-3, 3, (64, 80))
    est = gt + rng.normal(0, 0.05, gt.shape) + (rng.random(gt.shape) < 0.05) * rng.normal(0, 1, gt.shape)
    mask = rng.random(gt.shape) > 0.2
    for t in M.BADPIX_THRESHOLDS:
        mse, bad = _hci_toolkit_restated(est, gt, mask, t)
        assert M.mse_x100(est, gt, mask=mask) == pytest.approx(mse, rel=1e-9)
        assert M.badpix(est, gt, t, mask=mask) == pytest.approx(bad, rel=1e-9)
    assert M.rmse(est, gt, mask=mask) == pytest.approx(math.sqrt(_hci_toolkit_restated(est, gt, mask, 0)[0] / 100))


def test_bad_input():
    a = np.zeros((40, 40))
    with pytest.raises(InputError, match="shape"):
        M.mse_x100(a, np.zeros((40, 41)))
    with pytest.raises(InputError, match="border"):
        M.mse_x100(np.zeros((20, 20)), np.zeros((20, 20)))
    b = a.copy()
    b[20, 20] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        M.rmse(b, a)
    with pytest.raises(InputError, match="mask"):
        M.badpix(a, a, mask=np.ones((3, 3), bool))
    with pytest.raises(InputError, match="2-D"):
        M.rmse(np.zeros((40, 40, 2)), a)
    # a negative or NaN threshold counted every pixel bad (or none) without a word
    for bad in (-0.07, float("nan"), "0.07", True):
        with pytest.raises(InputError, match="threshold must be a non-negative number"):
            M.error_metrics(a, a, thresholds=(0.07, bad))
        with pytest.raises(InputError, match="threshold must be a non-negative number"):
            M.sparsification(a, a, np.ones_like(a), threshold=bad)
    assert M.error_metrics(a, a, thresholds=(np.float32(0.03), 1))["badpix_1"] == 0.0


def test_to_8bit():
    x = np.array([[0.0, 1 / 3], [2 / 3, 1.0]])
    assert M.to_8bit(x).tolist() == [[0, 85], [170, 255]]
    assert M.to_8bit(x * 4 - 2).tolist() == [[0, 85], [170, 255]]  # scale-free
    assert M.to_8bit(x, value_range=(0, 2)).tolist() == [[0, 42], [85, 128]]
    assert M.to_8bit(np.full((3, 3), 7.0)).max() == 0
    u = np.arange(9, dtype=np.uint8).reshape(3, 3)
    assert M.to_8bit(u) is u


def test_discrete_entropy_hand_values():
    assert M.discrete_entropy(np.arange(256, dtype=np.uint8).reshape(16, 16)) == pytest.approx(8.0)
    assert M.discrete_entropy(np.array([[0, 0], [255, 255]], np.uint8)) == pytest.approx(1.0)
    assert M.discrete_entropy(np.zeros((5, 5))) == 0.0
    # float maps are quantised first: 4 equally frequent levels -> 2 bits, whatever the units
    x = np.repeat(np.array([-1.0, 0.0, 1.0, 2.0]), 25).reshape(10, 10)
    assert M.discrete_entropy(x) == pytest.approx(2.0)
    # p = (1/2, 1/4, 1/4) -> 1.5 bits
    y = np.array([[0, 0, 1, 2]], np.uint8)
    assert M.discrete_entropy(y) == pytest.approx(1.5)
    # restated with an explicit histogram
    rng = np.random.default_rng(0)
    z = rng.normal(size=(50, 50))
    q = np.clip(np.rint((z - z.min()) / (z.max() - z.min()) * 255), 0, 255).astype(int)
    p = np.array([np.mean(q == i) for i in range(256)])
    p = p[p > 0]
    assert M.discrete_entropy(z) == pytest.approx(-(p * np.log2(p)).sum())
    # pixels without depth (NaN) are not a grey level
    x_nan = x.copy()
    x_nan[0, :5] = np.nan  # 5 of the 25 at level 0 removed: p = (20, 25, 25, 25) / 95
    p2 = np.array([20, 25, 25, 25]) / 95
    assert M.discrete_entropy(x_nan) == pytest.approx(-(p2 * np.log2(p2)).sum())
    with pytest.raises(InputError):
        M.discrete_entropy(np.zeros((4, 4, 3)))


def test_psd_hand_values():
    n = 8
    c = 10.0
    # constant image: DC power (c n^2)^2, every other frequency 0 -> floored at 1e-12
    expected = (math.log10((c * n * n) ** 2) + (n * n - 1) * -12.0) / (n * n)
    assert M.power_spectrum_density(np.full((n, n), c)) == pytest.approx(expected)
    # independent: an explicit DFT matrix
    rng = np.random.default_rng(3)
    img = rng.random((6, 10)) * 255
    fy = np.exp(-2j * np.pi * np.outer(np.arange(6), np.arange(6)) / 6)
    fx = np.exp(-2j * np.pi * np.outer(np.arange(10), np.arange(10)) / 10)
    spec = fy @ img @ fx.T
    assert M.power_spectrum_density(img) == pytest.approx(np.mean(np.log10(np.abs(spec) ** 2)))
    # RGB -> grey first
    rgb = np.stack([img, img, img], -1)
    assert M.power_spectrum_density(rgb) == pytest.approx(M.power_spectrum_density(img))
    with pytest.raises(InputError, match="NaN"):
        M.power_spectrum_density(np.full((4, 4), np.nan))
