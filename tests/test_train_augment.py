"""Augmentation of whole 4D light fields keeps the GT valid (warp-by-GT photometric check) and the
patch sampler's samples consistent."""

from __future__ import annotations

import numpy as np
import pytest

from iimdepth.errors import InputError
from iimdepth.lightfield import LightField
from iimdepth import lightfield as lfmod
from iimdepth.train import augment as aug
from iimdepth.warp import photometric_error


@pytest.fixture(scope="module")
def scene() -> LightField:
    from iimdepth.synth import generate

    return generate(7, size=48, views=9, noise_sigma=0.0)


def _check(views, disp, mask, border=6):
    lf = LightField(np.ascontiguousarray(views, np.float32), disparity=np.ascontiguousarray(disp, np.float32))
    good = photometric_error(lf, border=border, mask=np.ascontiguousarray(mask))
    wrong = photometric_error(lf, sign=-1.0, border=border, mask=np.ascontiguousarray(mask))
    return good, wrong


def test_reference_scene_is_consistent(scene):
    good, wrong = _check(scene.views, scene.disparity, scene.meta["visible"])
    assert good < 0.04 and wrong > 3 * good


@pytest.mark.parametrize("g", range(8))
def test_dihedral_keeps_the_warp_check(scene, g):
    base, _ = _check(scene.views, scene.disparity, scene.meta["visible"])
    v, d, m = lfmod.dihedral(scene.views, scene.disparity, g, mask=scene.meta["visible"])
    good, wrong = _check(v, d, m)
    assert good < 1.5 * base + 1e-3 and wrong > 3 * good
    if g:
        assert not np.array_equal(v, scene.views)


def test_dihedral_group_and_axes(scene):
    # g = 2 is a half turn: view (v, u) -> (V-1-v, U-1-u), pixel (y, x) -> (H-1-y, W-1-x)
    v, d, _ = lfmod.dihedral(scene.views, scene.disparity, 2)
    np.testing.assert_array_equal(v[0, 1], scene.views[8, 7][::-1, ::-1])
    # g = 4 is the transpose of both axis pairs
    v, d, _ = lfmod.dihedral(scene.views, scene.disparity, 4)
    np.testing.assert_array_equal(v[2, 5], scene.views[5, 2].transpose(1, 0, 2))
    np.testing.assert_array_equal(d, scene.disparity.T)
    with pytest.raises(InputError):
        lfmod.dihedral(scene.views, scene.disparity, 8)


@pytest.mark.parametrize("g", range(8))
def test_dihedral_inverse_map(scene, g):
    _, d, _ = lfmod.dihedral(scene.views, scene.disparity, g)
    np.testing.assert_array_equal(lfmod.dihedral_inverse_map(d, g), scene.disparity)


def test_a_spatial_flip_alone_breaks_the_warp_check(scene):
    """The reason geometric augmentation must move the angular axes too."""
    base, _ = _check(scene.views, scene.disparity, scene.meta["visible"])
    bad, _ = _check(scene.views[:, :, :, ::-1], scene.disparity[:, ::-1], scene.meta["visible"][:, ::-1])
    assert bad > 2 * base


def test_negate_changes_the_sign(scene):
    v, d = lfmod.negate(scene.views, scene.disparity)
    good, wrong = _check(v, d, scene.meta["visible"])
    assert np.array_equal(d, -scene.disparity)
    assert wrong > 3 * good


def test_rescale_scales_disparity(scene):
    base, _ = _check(scene.views, scene.disparity, scene.meta["visible"])
    v, d, m = aug.rescale(scene.views, scene.disparity, (32, 32), scene.meta["visible"])
    assert v.shape == (9, 9, 32, 32, 3) and d.shape == (32, 32)
    assert np.isclose(np.abs(d).max(), np.abs(scene.disparity).max() * 2 / 3, rtol=0.05)
    good, wrong = _check(v, d, m, border=4)
    assert good < 3 * base + 3e-3 and wrong > 2 * good
    with pytest.raises(InputError, match="one scale"):
        aug.rescale(scene.views, scene.disparity, (32, 40))


def test_photometric_lut_equals_formula():
    rng = np.random.default_rng(0)
    u8 = rng.integers(0, 256, (2, 3, 5, 5, 3), dtype=np.uint8)

    class Cfg:
        brightness, colour, gamma, grey_prob, noise = 0.2, 0.1, (0.8, 1.25), 0.0, 0.0

    p = aug.Photometric.draw(rng, Cfg, 3)
    a = p.apply(u8, rng)
    b = p.apply(u8.astype(np.float32) / 255, rng)
    np.testing.assert_allclose(a, b, atol=1e-5)
    assert a.min() >= 0 and a.max() <= 1


def test_sampler_batches(tmp_path, scene):
    from iimdepth.train.config import config_from_dict
    from iimdepth.train.data import PatchSampler, Scene
    from iimdepth.io.images import to_uint

    cfg = config_from_dict({"data": {"patch": 16, "context": 4, "stride": 8, "sampling": "grid"},
                            "augment": {"scale_prob": 0.5, "noise": 0.02}})
    sc = Scene("s", to_uint(scene.views), scene.disparity)
    s = PatchSampler([sc], cfg.data, cfg.augment, seed=0)
    assert s.grid_patches == 25
    x, y, m = s.batch(6)
    assert x.shape == (6, 4, 9, 3, 24, 24) and y.shape == (6, 16, 16) and m.dtype == bool
    assert x.min() >= 0 and x.max() <= 1
    # the centre view is the same image in all four directions, noise included
    for k in range(1, 4):
        np.testing.assert_array_equal(x[:, k, 4], x[:, 0, 4])
    # resuming the sampler's state continues the same stream
    st = s.state()
    a = s.batch(2)
    s.set_state(st)
    b = s.batch(2)
    for p, q in zip(a, b):
        np.testing.assert_array_equal(p, q)
