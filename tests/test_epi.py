"""Star tensors (the EPI cuboids), patch origins and crops with context."""

from __future__ import annotations

import numpy as np
import pytest

from iimdepth.epi import crop_with_context, patch_origins, star_tensor
from iimdepth.errors import InputError
from iimdepth.lightfield import DIRECTIONS, LightField


def _plane_lf(d: int = 1, n: int = 9, h: int = 40, w: int = 44, seed: int = 0) -> LightField:
    """A fronto-parallel textured plane of integer disparity d: view (v, u) = centre shifted by -d*(v-c, u-c)."""
    rng = np.random.default_rng(seed)
    pad = d * n
    tex = rng.random((h + 2 * pad, w + 2 * pad, 3), dtype=np.float32)
    c = n // 2
    views = np.empty((n, n, h, w, 3), np.float32)
    for v in range(n):
        for u in range(n):
            # view pixel (y, x) shows the centre's (y + d*(v-c), x + d*(u-c))
            y0, x0 = pad + d * (v - c), pad + d * (u - c)
            views[v, u] = tex[y0 : y0 + h, x0 : x0 + w]
    return LightField(views, disparity=np.full((h, w), float(d), np.float32))


def test_star_tensor_layout():
    lf = _plane_lf()
    star = lf.star(n_views=9, interval=1)
    t = star_tensor(star)
    assert t.shape == (4, 9, 3, 40, 44) and t.dtype == np.float32 and t.flags.c_contiguous
    for d in range(4):
        for s in range(9):
            v, u = star.indices[d, s]
            np.testing.assert_array_equal(t[d, s], np.moveaxis(lf.views[v, u], -1, 0))


def test_epi_slope_is_the_same_in_every_direction():
    """A point of disparity d moves by -d px along (dv, du) per step in every cuboid (one slope sign)."""
    d = 1
    lf = _plane_lf(d=d)
    t = star_tensor(lf.star())
    centre = t[0, 4]
    for k, (_, (dv, du)) in enumerate(DIRECTIONS):
        for s in range(9):
            step = s - 4
            # the centre's pixel (y, x) appears in step s at (y - d*step*dv, x - d*step*du)
            sy, sx = -d * step * dv, -d * step * du
            a = t[k, s][:, 10 + sy : 30 + sy, 10 + sx : 30 + sx]
            np.testing.assert_array_equal(a, centre[:, 10:30, 10:30])


def test_patch_origins_paper_count_and_edges():
    o = patch_origins(512, 512, patch=32, stride=13)
    assert len(o) == 1444  # the paper's 38 x 38 per 512 x 512 scene
    ys = sorted({y for y, _ in o})
    assert ys[0] == 0 and ys[-1] == 480 and ys[1] == 13
    assert patch_origins(32, 45, patch=32, stride=13) == [(0, 0), (0, 13)]
    assert patch_origins(32, 47, patch=32, stride=13) == [(0, 0), (0, 13), (0, 15)]
    with pytest.raises(InputError, match="smaller"):
        patch_origins(20, 64)
    with pytest.raises(InputError):
        patch_origins(64, 64, stride=0)


def test_crop_with_context_replicates_edges():
    a = np.arange(10 * 12, dtype=np.float32).reshape(10, 12)
    inner = crop_with_context(a, 3, 4, 4, 2, axes=(0, 1))
    np.testing.assert_array_equal(inner, a[1:9, 2:10])
    edge = crop_with_context(a, 0, 0, 4, 2, axes=(0, 1))
    assert edge.shape == (8, 8)
    np.testing.assert_array_equal(edge[0], edge[2])  # replicated rows above the image
    np.testing.assert_array_equal(edge[2:, 2:], a[:6, :6])


def test_star_tensor_refuses_what_is_not_a_star():
    with pytest.raises(InputError, match="StarStack"):
        star_tensor(np.zeros((3, 9, 8, 8, 3), np.float32))
