"""Classical estimators: known disparities on rendered planes, occlusion, interval scaling, registry."""

from __future__ import annotations

import numpy as np
import pytest

from iimdepth.classical import shift_image
from iimdepth.classical.cost_volume import subpixel_argmin
from iimdepth.errors import InputError
from iimdepth.lightfield import LightField
from iimdepth.methods import DepthMethod, get_method

METHODS = ["epi-st", "cost-volume"]


def _texture(rng, h, w, channels=3, blur=1.2):
    import cv2

    t = rng.random((h, w, channels)).astype(np.float32)
    t = cv2.GaussianBlur(t, (0, 0), blur).reshape(h, w, channels)
    return (t - t.min()) / (t.max() - t.min())


def _layered(rng, *, n=9, h=64, w=64, d_bg=-1.0, d_fg=None, pad=40):
    """A textured plane of disparity d_bg and, optionally, a nearer square (d_fg) in front of it.

    View (v, u) samples the centre image at ``q + d (v - c, u - c)`` (the package's convention); the
    square hides the background in every view (nearest wins).
    """
    c = n // 2
    bg = _texture(rng, h + 2 * pad, w + 2 * pad)
    fg = _texture(rng, h + 2 * pad, w + 2 * pad)
    sq = np.zeros((h + 2 * pad, w + 2 * pad, 1), np.float32)
    sq[pad + h // 4 : pad + 3 * h // 4, pad + w // 4 : pad + 3 * w // 4] = 1.0
    views = np.zeros((n, n, h, w, 3), np.float32)
    for v in range(n):
        for u in range(n):
            img = shift_image(bg, d_bg * (v - c), d_bg * (u - c))
            if d_fg is not None:
                f = shift_image(fg, d_fg * (v - c), d_fg * (u - c))
                m = shift_image(sq, d_fg * (v - c), d_fg * (u - c)) > 0.5
                img = np.where(m, f, img)
            views[v, u] = img[pad : pad + h, pad : pad + w]
    gt = np.full((h, w), d_bg, np.float32)
    if d_fg is not None:
        gt[h // 4 : 3 * h // 4, w // 4 : 3 * w // 4] = d_fg
    return LightField(views, disparity=gt)


@pytest.mark.parametrize("name", METHODS)
@pytest.mark.parametrize("d", [-2.4, -0.7, 0.35, 1.6])
def test_constant_disparity(rng, name, d):
    lf = _layered(rng, d_bg=d, h=48, w=48)
    est = get_method(name).estimate(lf)
    assert est.shape == (48, 48) and est.dtype == np.float32
    inner = est[10:-10, 10:-10]
    assert abs(float(np.median(inner)) - d) < 0.03
    assert np.mean(np.abs(inner - d) > 0.07) < 0.05


@pytest.mark.parametrize("name", METHODS)
def test_occluding_square(rng, name):
    lf = _layered(rng, d_bg=-1.0, d_fg=1.2)
    est = get_method(name).estimate(lf)
    gt = lf.disparity
    # away from the occlusion boundary (> 8 px) both layers are found
    import cv2

    edge = cv2.dilate((np.abs(np.diff(gt, axis=0, prepend=gt[:1])) + np.abs(np.diff(gt, axis=1, prepend=gt[:, :1])) > 0).astype(np.uint8), np.ones((17, 17), np.uint8)) > 0
    keep = ~edge
    keep[:8] = keep[-8:] = False
    keep[:, :8] = keep[:, -8:] = False
    err = np.abs(est - gt)[keep]
    assert np.mean(err > 0.1) < 0.05
    assert abs(float(np.median(est[28:36, 28:36])) - 1.2) < 0.05  # the square
    assert abs(float(np.median(est[2:10, 2:10])) + 1.0) < 0.05  # the background


@pytest.mark.parametrize("name", METHODS)
def test_interval_is_divided_out(rng, name):
    lf = _layered(rng, n=17, h=40, w=40, d_bg=0.45)
    m = get_method(name)
    # interval 2 asked for: left to itself epi-st reads at 1 here (no known disparity bound), so the
    # automatic choice would compare interval 1 with itself
    two = m.estimate(lf, interval=2)
    one = m.estimate(lf, interval=1)
    assert not np.array_equal(two, one)  # another baseline really was read
    for est in (two, one):
        assert abs(float(np.median(est[10:-10, 10:-10])) - 0.45) < 0.03


def test_registry_and_protocol():
    for name in METHODS:
        m = get_method(name)
        assert isinstance(m, DepthMethod) and m.name == name
    with pytest.raises(InputError, match="unknown option nonsense; it takes disparity_range"):
        get_method("epi-st", nonsense=1)
    with pytest.raises(InputError, match="disparity_range"):
        get_method("cost-volume", disparity_range=(2, 1))
    with pytest.raises(InputError, match="n_labels"):
        get_method("cost-volume", n_labels=2)
    with pytest.raises(InputError, match="LightField"):
        get_method("epi-st").estimate(np.zeros((9, 9, 8, 8, 3), np.float32))
    small = LightField(np.zeros((5, 5, 8, 8, 3), np.float32))
    with pytest.raises(InputError, match="9x9"):
        get_method("cost-volume").estimate(small)


def test_subpixel_argmin_recovers_parabola_vertex():
    labels = np.linspace(-2, 2, 21)
    true = np.array([[0.13, -1.37], [1.71, 0.0]])
    cost = (labels[:, None, None] - true[None]) ** 2
    est = subpixel_argmin(cost, labels)
    assert np.allclose(est, true, atol=1e-6)
    # a minimum on the first label is not extrapolated
    assert subpixel_argmin((labels[:, None, None] + 5.0) ** 2, labels)[0, 0] == pytest.approx(-2.0)


def test_confidence_output(rng):
    lf = _layered(rng, d_bg=0.5, h=32, w=32)
    d, conf = get_method("epi-st").estimate_with_confidence(lf)
    assert d.shape == conf.shape == (32, 32)
    assert np.all((conf >= 0) & (conf <= 1.0001))


def test_grey_costs_option_equals_the_sweep_of_the_grey_views():
    from iimdepth.methods import get_method
    from iimdepth.synth import generate

    lf = generate(3, size=40, views=9)
    grey = LightField(np.ascontiguousarray(lf.views.mean(axis=-1, keepdims=True)), disparity=lf.disparity)
    a = get_method("cost-volume", colour=False, n_labels=21).estimate(lf)
    np.testing.assert_allclose(a, get_method("cost-volume", n_labels=21).estimate(grey), atol=1e-5)
    assert not np.allclose(a, get_method("cost-volume", n_labels=21).estimate(lf), atol=1e-3)  # colour differs
    with pytest.raises(InputError, match="colour must be true or false"):
        get_method("cost-volume", colour="no")
