"""The no-ground-truth score (`iimdepth.consistency`): exact disparity ~0, disturbed grows, held-out views."""

from __future__ import annotations

import numpy as np
import pytest

from iimdepth.consistency import heldout_consistency, heldout_views, per_view_figure
from iimdepth.errors import InputError
from iimdepth.lightfield import LightField
from iimdepth.methods import get_method, views_read


def _plane_lightfield(rng=None, d: int = 1, size: int = 48) -> LightField:
    """A noise-free fronto-parallel plane of integer disparity `d` (exact integer shifts of one texture,
    so warping with `d` is exact): the fixture of tests/test_epi.py."""
    from test_epi import _plane_lf

    return _plane_lf(d=d, h=size, w=size)


def test_heldout_views_of_the_star():
    lf = LightField(np.zeros((9, 9, 8, 8, 1), np.float32))
    read = views_read(get_method("cost-volume"), lf)
    assert read.shape == (36, 2)  # 4 directions x 9 views, the centre four times
    held = heldout_views(lf.grid, read)
    assert held.sum() == 81 - 33 and not held[4, 4]
    assert not held[4].any() and not held[:, 4].any() and not held[np.arange(9), np.arange(9)].any()
    # a 17x17 grid at the largest interval (2): 256 held out
    lf17 = LightField(np.zeros((17, 17, 4, 4, 1), np.float32))
    assert heldout_views(lf17.grid, views_read(get_method("epi-st"), lf17)).sum() == 289 - 33
    with pytest.raises(InputError, match="outside"):
        heldout_views((9, 9), np.array([[9, 0]]))


def test_score_is_zero_for_the_exact_disparity_and_grows_when_disturbed(rng):
    lf = _plane_lightfield(rng)
    read = views_read(get_method("cost-volume"), lf)
    exact = heldout_consistency(lf, lf.disparity, read)
    assert exact.heldout_views_mae < 1e-6
    assert exact.pixels > 0.5 * lf.size[0] * lf.size[1]
    scores = [heldout_consistency(lf, lf.disparity + e, read).heldout_views_mae for e in (0.1, 0.3, 0.6)]
    assert scores[0] > 1e-3 and scores[0] < scores[1] < scores[2]
    noisy = lf.disparity + rng.normal(0, 0.3, lf.size).astype(np.float32)
    assert heldout_consistency(lf, noisy, read).heldout_views_mae > 10 * max(exact.heldout_views_mae, 1e-4)
    # the per-view figures and the map tell the same story
    assert np.isnan(exact.per_view[4, 4]) and np.isnan(exact.per_view[0, 4])  # centre, a star view
    assert np.nanmax(exact.per_view) < 1e-6 and np.isfinite(exact.per_view[0, 1])
    assert exact.map.shape == lf.size and np.nanmax(exact.map) < 1e-6
    d = exact.to_dict()
    assert d["views_read"] == 33 and d["views_held_out"] == 48 and len(d["per_view"]) == 48


def test_views_the_folder_lacks_are_neither_read_nor_held_out(rng, tmp_path):
    """A star-only folder with one extra view (as EPINET's kitchen has: Cam021 at v 2, u 3): that view is
    the only one held out, the 47 absent ones are not counted as read, and the figure says so."""
    import dataclasses

    lf = _plane_lightfield(rng)
    present = np.zeros(lf.grid, bool)
    present[4, :] = present[:, 4] = True
    present[np.arange(9), np.arange(9)] = present[np.arange(9), np.arange(9)[::-1]] = True
    present[2, 3] = True
    views = np.where(present[:, :, None, None, None], lf.views, np.nan).astype(np.float32)
    partial = dataclasses.replace(lf, views=views, meta={**lf.meta, "views_present": present})
    c = heldout_consistency(partial, lf.disparity, views_read(get_method("cost-volume"), partial))
    d = c.to_dict()
    assert d["views_read"] == 33 and d["views_held_out"] == 1
    assert [(e["v"], e["u"]) for e in d["per_view"]] == [(2, 3)] and d["per_view"][0]["mae"] < 1e-6
    assert c.held_out.sum() == 1 and not (c.read & ~present).any()
    png = per_view_figure(c, tmp_path / "views.png")
    assert png.stat().st_size > 1000


def test_score_ranks_the_truth_first_on_a_rendered_scene():
    """A rendered, noise-free synthetic scene with occlusions: the GT scores better than disturbed maps."""
    from iimdepth.synth import generate

    lf = generate(3, size=64, views=9, noise_sigma=0.0)
    read = views_read(get_method("cost-volume"), lf)
    gt = heldout_consistency(lf, lf.disparity, read)
    rng = np.random.default_rng(5)
    worse = [lf.disparity + 0.3, lf.disparity + rng.normal(0, 0.3, lf.size).astype(np.float32),
             np.full(lf.size, float(np.median(lf.disparity)), np.float32)]
    for d in worse:
        assert heldout_consistency(lf, d, read).heldout_views_mae > 1.3 * gt.heldout_views_mae
    assert 0 < gt.extra["occluded_fraction"] < 0.5


def test_mask_no_held_out_view_and_bad_input(rng):
    lf = _plane_lightfield(rng, size=24)
    mask = np.zeros(lf.size, bool)
    mask[5:15, 5:15] = True
    c = heldout_consistency(lf, lf.disparity + 0.5, np.zeros((0, 2), int), mask=mask)
    assert c.pixels <= 100 and np.isnan(c.map[0, 0]) and c.to_dict()["views_held_out"] == 80
    everything = np.ones(lf.grid, bool)
    none = heldout_consistency(lf, lf.disparity, everything)
    assert none.heldout_views_mae is None and "every view" in none.reason
    empty = heldout_consistency(lf, lf.disparity, np.zeros((0, 2), int), mask=np.zeros(lf.size, bool))
    assert empty.heldout_views_mae is None and "signal" in empty.reason
    with pytest.raises(InputError, match="disparity has shape"):
        heldout_consistency(lf, np.zeros((3, 3), np.float32), everything)
    with pytest.raises(InputError, match="mask has shape"):
        heldout_consistency(lf, lf.disparity, everything, mask=np.ones((3, 3), bool))


def test_views_read_follows_the_method():
    lf = LightField(np.zeros((9, 9, 8, 8, 1), np.float32))

    class AllViews:
        name = "all"

        def views_read(self, lf, *, interval=None):
            return np.argwhere(np.ones(lf.grid, bool))

    assert views_read(AllViews(), lf).shape == (81, 2)
    small = views_read(get_method("cost-volume", n_views=5), lf, interval=2)
    assert {tuple(x) for x in small} >= {(4, 0), (4, 8), (0, 0), (8, 8), (0, 8)}
    assert len({tuple(x) for x in small}) == 17


def test_a_method_reading_every_view_gets_no_score(rng):
    """occlusion-cv reads its whole 9x9 grid: on a 9x9 light field nothing is held out (the reason is
    given); on a 13x13 grid the views outside its grid at interval 1 are."""
    from iimdepth.consistency import heldout_consistency

    lf = _plane_lightfield(rng, size=24)
    m = get_method("occlusion-cv")
    assert views_read(m, lf).shape == (81, 2)
    c = heldout_consistency(lf, lf.disparity, views_read(m, lf))
    assert c.heldout_views_mae is None and "every view" in c.reason
    big = LightField(np.zeros((13, 13, 8, 8, 1), np.float32))
    assert heldout_views(big.grid, views_read(m, big, interval=1)).sum() == 169 - 81
