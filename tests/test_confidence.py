"""Confidence maps (`iimdepth.confidence`, ``estimate_with_confidence``) and the sparsification curve."""

from __future__ import annotations

import numpy as np
import pytest

from iimdepth.confidence import cost_volume_confidence, local_std, peak_ratio, residual_confidence, smoothness
from iimdepth.errors import InputError
from iimdepth.methods import estimate, get_method
from iimdepth.metrics import sparsification


def test_peak_ratio_separates_clear_and_ambiguous_minima():
    labels = np.arange(11, dtype=np.float32)[:, None, None]
    clear = np.abs(labels - 5) * 0.1 + 0.01  # one minimum
    twin = np.minimum(np.abs(labels - 2), np.abs(labels - 8)) * 0.1 + 0.01  # two equal minima
    cost = np.concatenate([clear, twin], axis=2)  # (11, 1, 2)
    pk = peak_ratio(cost)
    assert pk.shape == (1, 2) and pk.dtype == np.float32
    assert pk[0, 0] > 0.7 and pk[0, 1] == pytest.approx(0.0, abs=1e-6)
    assert peak_ratio(np.ones((3, 2, 2), np.float32), exclude=5).max() == 0.0  # no label far enough
    with pytest.raises(InputError, match="cost volume"):
        peak_ratio(np.ones((4, 4), np.float32))


def test_smoothness_and_its_range(rng):
    flat = np.full((16, 16), 1.5, np.float32)
    assert np.allclose(smoothness(flat), 1.0) and np.allclose(local_std(flat), 0.0, atol=1e-5)
    noisy = flat + rng.normal(0, 0.5, flat.shape).astype(np.float32)
    s = smoothness(noisy)
    assert 0 < s.min() and s.max() < 0.2
    cost = rng.random((7, 16, 16)).astype(np.float32)
    for c in (cost_volume_confidence(cost, noisy, label_step=0.1), residual_confidence(cost, noisy), residual_confidence(None, flat)):
        assert c.shape == (16, 16) and c.min() >= 0 and c.max() <= 1


def test_sparsification_curve_and_oracle(rng):
    gt = np.zeros((64, 64), np.float32)
    est = rng.normal(0, 0.05, gt.shape).astype(np.float32)  # BadPix(0.07) about 16 %
    err = np.abs(est)
    perfect = sparsification(est, gt, -err, border=0)
    assert np.allclose(perfect["badpix"], perfect["oracle_badpix"]) and perfect["ause_badpix"] == pytest.approx(0)
    assert perfect["badpix"][0] == pytest.approx(perfect["badpix_all"])
    assert perfect["badpix_kept_80"] < 0.5 * perfect["badpix_all"]
    rand = sparsification(est, gt, rng.random(gt.shape), border=0)
    assert abs(rand["badpix"][-1] - rand["badpix"][0]) < 8  # a random order keeps the error level
    assert rand["ause_badpix"] > 5 * max(perfect["ause_badpix"], 1e-3)
    assert all(o <= c + 1e-9 for o, c in zip(rand["oracle_mse_x100"], rand["mse_x100"]))
    with pytest.raises(InputError, match="confidence has shape"):
        sparsification(est, gt, np.ones((3, 3)), border=0)


@pytest.fixture(scope="module")
def scene():
    """A 96 x 96 benchmark scene (disparity -3..3) on which the cost volume has BadPix(0.07) 10 %: the
    80 % criterion needs BadPix below 33 % (removing 20 % of the pixels can at best remove 20 points)."""
    from iimdepth.synth import generate

    return generate(12, size=96, views=9)


def test_cost_volume_confidence_sparsification_falls_on_a_synthetic_scene(scene):
    m = get_method("cost-volume")
    d, conf = estimate(m, scene)
    np.testing.assert_array_equal(d, m.estimate(scene))  # the same disparity as estimate
    assert conf.shape == scene.size and 0 <= conf.min() and conf.max() <= 1
    sp = sparsification(d, scene.disparity, conf)
    bp = np.array(sp["badpix"])
    assert bp[-1] < 0.5 * bp[0]
    assert np.all(np.diff(bp) <= 0.5)  # falls (up to small wiggles) as the least confident go
    assert sp["badpix_kept_80"] <= 0.5 * sp["badpix_all"], sp
    assert np.array(sp["mse_x100"])[-1] < np.array(sp["mse_x100"])[0]


def test_hybrid_confidence_falls_on_a_synthetic_scene(scene):
    from iimdepth.hybrid import NetworkCostVolume

    class Net:  # a rough, network-like estimate: the GT, blurred and biased
        name, n_views = "net", 9

        def estimate(self, lf, *, interval=None):
            import cv2

            return cv2.GaussianBlur(lf.disparity, (0, 0), 2.0) + np.float32(0.12)

    m = NetworkCostVolume(net_method=Net())
    d, conf = m.estimate_with_confidence(scene)
    np.testing.assert_allclose(d, m.estimate(scene), atol=1e-6)
    sp = sparsification(d, scene.disparity, conf)
    assert sp["badpix"][-1] < sp["badpix"][0] and sp["badpix_kept_80"] < sp["badpix_all"], sp
    assert sp["ause_badpix"] < sparsification(d, scene.disparity, np.ones_like(conf))["ause_badpix"]


def test_estimate_without_confidence_and_epi_st():
    from iimdepth.lightfield import LightField

    lf = LightField(np.random.default_rng(0).random((9, 9, 24, 24, 1), np.float32))

    class Plain:
        name = "plain"

        def estimate(self, lf, *, interval=None):
            return np.zeros(lf.size, np.float32)

    d, conf = estimate(Plain(), lf)
    assert conf is None and d.shape == lf.size
    d, conf = estimate(get_method("epi-st"), lf)
    assert conf.shape == lf.size and 0 <= conf.min() and conf.max() <= 1
