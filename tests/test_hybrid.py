"""cnn3d2d-cv: a residual cost volume around a first estimate keeps its choice and adds precision."""

from __future__ import annotations

import numpy as np
import pytest

from iimdepth.errors import InputError
from iimdepth.hybrid import NetworkCostVolume
from iimdepth.lightfield import LightField
from iimdepth.metrics import badpix, mse_x100


class _Offset:
    """A stand-in first estimate: the GT plus a bias and noise (what an under-trained network gives)."""

    name = "fake"

    def __init__(self, bias, noise, seed=0):
        self.bias, self.noise, self.rng = bias, noise, np.random.default_rng(seed)

    def estimate(self, lf, *, interval=None):
        return (lf.disparity + self.bias + self.noise * self.rng.standard_normal(lf.size)).astype(np.float32)


@pytest.fixture(scope="module")
def scene():
    from iimdepth.synth import generate

    return generate(11, size=96, views=9)


def test_refines_a_biased_noisy_estimate(scene):
    first = _Offset(0.25, 0.1).estimate(scene)
    gt = scene.disparity
    m = NetworkCostVolume(net_method=_Offset(0.25, 0.1))
    d = m.estimate(scene)
    assert d.shape == gt.shape and d.dtype == np.float32
    # the first estimate is almost never within 0.07 px; the refined one mostly is (measured 27.7 %)
    assert badpix(first, gt, border=8) > 90
    assert badpix(d, gt, border=8) < 0.35 * badpix(first, gt, border=8)
    # on this small scene (23 % of its pixels on slopes > 0.05 px/px or edges) the fronto-parallel window
    # search does not lower the MSE (7.31 against 7.27); the residual-only form halves it (3.34), and
    # the default is still far better than the plain cost volume (166.9)
    assert mse_x100(d, gt, border=8) < 1.1 * mse_x100(first, gt, border=8)
    residual = NetworkCostVolume(window=0, passes=[(0.6, 13), (0.3, 7)], net_method=_Offset(0.25, 0.1))
    d_res = residual.estimate(scene)
    assert badpix(d_res, gt, border=8) < 0.5 * badpix(first, gt, border=8)
    assert mse_x100(d_res, gt, border=8) < 0.5 * mse_x100(first, gt, border=8)


def test_residual_volume_equals_the_plain_one_for_a_constant_base(scene):
    """base = c with offsets L is the plain volume at labels c + L (same costs, remap vs warpAffine)."""
    from iimdepth.classical.cost_volume import StarCostVolume

    cv = StarCostVolume(disparity_range=(-0.5, 0.5), n_labels=5)
    plain = cv.cost_volume(scene)
    res = cv.cost_volume(scene, base=np.full(scene.size, 0.25, np.float32), labels=cv.labels - 0.25)
    assert np.abs(plain - res)[:, 4:-4, 4:-4].max() < 1e-4


def test_errors(scene):
    from iimdepth.classical.cost_volume import StarCostVolume

    with pytest.raises(InputError, match="odd n_labels"):
        NetworkCostVolume(passes=[(0.5, 4)], net_method=_Offset(0, 0))
    with pytest.raises(InputError, match="pairs"):
        NetworkCostVolume(passes=[0.5], net_method=_Offset(0, 0))
    with pytest.raises(InputError, match="base disparity"):
        StarCostVolume().cost_volume(scene, base=np.zeros((3, 3), np.float32), labels=[0.0])
    bad = np.zeros(scene.size, np.float32)
    bad[0, 0] = np.nan
    with pytest.raises(InputError, match="base disparity"):
        StarCostVolume().cost_volume(scene, base=bad, labels=[0.0])


def test_registered():
    from iimdepth.methods import _factory, available

    assert "cnn3d2d-cv" in available()
    assert _factory("cnn3d2d-cv") is NetworkCostVolume  # the name resolves to the class tested here


def _dense_windowed(cv, lf, base, half, step):
    """The reference: the dense plain volume masked outside each pixel's window, parabola-refined."""
    k0 = int(np.floor((base.min() - half) / step)) - 1
    k1 = int(np.ceil((base.max() + half) / step)) + 1
    labels = np.arange(k0, k1 + 1) * step
    vol = cv.cost_volume(lf, labels=labels)
    inwin = np.abs(labels[:, None, None] - base[None]) <= half + 1e-6
    idx = np.argmin(np.where(inwin, vol, np.inf), axis=0)
    i0 = np.clip(idx, 1, labels.size - 2)
    take = lambda k: np.take_along_axis(vol, k[None], 0)[0]  # noqa: E731
    c0, cm, cp = take(i0), take(i0 - 1), take(i0 + 1)
    den = cm - 2 * c0 + cp
    with np.errstate(all="ignore"):
        delta = np.clip(np.where(den > 1e-12, (cm - cp) / (2 * den), 0.0), -0.5, 0.5)
    return labels[idx] + np.where(idx == i0, delta, 0.0) * step


def test_windowed_search_streams_the_masked_dense_volume(scene):
    """Slice by slice (skipping unneeded labels) equals the dense masked minimum; it stays in the window."""
    from iimdepth.classical.cost_volume import StarCostVolume
    from iimdepth.hybrid import windowed_argmin

    cv = StarCostVolume()
    rng = np.random.default_rng(3)
    # a base with a gap of unneeded labels between two depths, and a local error
    base = np.where(scene.disparity > np.median(scene.disparity), 1.6, -1.4).astype(np.float32)
    base += (0.2 * rng.standard_normal(scene.size)).astype(np.float32)
    for half, step in ((0.6, 0.1), (0.25, 0.05)):
        d = windowed_argmin(cv, scene, base, half, step)
        ref = _dense_windowed(cv, scene, base, half, step)
        assert d.dtype == np.float32 and d.shape == scene.size
        assert np.abs(d - ref).max() < 1e-5
        assert (np.abs(d - base) <= half + step / 2 + 1e-5).all()


def test_windowed_search_finds_the_plain_minimum_near_the_truth(scene):
    """With a base within the window of the truth, the search gives the cost volume's own answer."""
    from iimdepth.classical.cost_volume import StarCostVolume
    from iimdepth.hybrid import windowed_argmin

    cv = StarCostVolume()
    plain = cv.estimate(scene)
    base = (scene.disparity + 0.3).astype(np.float32)
    d = windowed_argmin(cv, scene, base, 0.6, 0.1)
    # where the plain minimum lies inside the window (not at its edge), both are the same
    # (the plain labels are -3.5 + 0.1 k, the search's 0.1 k: the same grid)
    inside = np.abs(plain - base) < 0.5
    assert inside.mean() > 0.5
    assert np.abs(d - plain)[inside].max() < 1e-4
    assert badpix(d, scene.disparity, border=8) <= badpix(plain, scene.disparity, border=8) + 1e-9


def test_window_options_are_checked(scene):
    from iimdepth.classical.cost_volume import StarCostVolume
    from iimdepth.hybrid import windowed_argmin

    with pytest.raises(InputError, match="window"):
        NetworkCostVolume(window=0.05, step=0.1, net_method=_Offset(0, 0))
    with pytest.raises(InputError, match="nothing to search"):
        NetworkCostVolume(window=0, passes=[], net_method=_Offset(0, 0))
    with pytest.raises(InputError, match="spans"):
        windowed_argmin(StarCostVolume(), scene, np.full(scene.size, 1e4, np.float32) * (scene.disparity > 0), 0.6, 0.1)


def test_network_and_searches_run_at_one_interval_within_the_networks_range():
    """On a 17x17 grid with no known disparity range the network would leave its +-3 px training range at
    interval 2; the hybrid picks the network's interval once and its searches use the same."""
    from iimdepth.models.inference import CNNMethod

    seen = []

    class _Net(_Offset):
        star_step_limit = CNNMethod.star_step_limit

        def estimate(self, lf, *, interval=None):
            seen.append(interval)
            return np.zeros(lf.size, np.float32)

    lf = LightField(np.random.default_rng(0).random((17, 17, 24, 24, 1), dtype=np.float32))
    m = NetworkCostVolume(net_method=_Net(0, 0))
    assert m.star_step_limit == 3.0
    m.estimate(lf)
    assert seen == [1]
    m.estimate(lf, interval=2)
    assert seen[-1] == 2
