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
    m = NetworkCostVolume(net_method=_Offset(0.25, 0.1))
    d = m.estimate(scene)
    gt = scene.disparity
    assert d.shape == gt.shape and d.dtype == np.float32
    # the first estimate is almost never within 0.07 px; the refined one mostly is
    assert badpix(first, gt, border=8) > 90
    assert badpix(d, gt, border=8) < 0.5 * badpix(first, gt, border=8)
    assert mse_x100(d, gt, border=8) < 0.5 * mse_x100(first, gt, border=8)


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
    from iimdepth.methods import available

    assert "cnn3d2d-cv" in available()
    assert isinstance(LightField, type)
