import numpy as np
import pytest

from iimdepth import DIRECTIONS, InputError, LightField, StarStack
from iimdepth.lightfield import star_offsets


def _lf(V=9, U=9, H=8, W=10, C=3, **kw):
    # Each view is filled with a code of its own (v, u), so selections can be read back.
    views = np.zeros((V, U, H, W, C), np.float32)
    for v in range(V):
        for u in range(U):
            views[v, u] = (100 * v + u) / 10000.0
    return LightField(views, **kw)


def code(view):
    return int(round(float(view.flat[0]) * 10000))


def test_shape_properties_and_centre():
    lf = _lf(9, 7)
    assert lf.grid == (9, 7) and lf.size == (8, 10) and lf.channels == 3
    assert lf.centre_index == (4, 3)
    assert code(lf.centre_view) == 403


def test_star_order_is_the_documented_one():
    lf = _lf(9, 9)
    s = lf.star(n_views=9, interval=1)
    assert s.views.shape == (4, 9, 8, 10, 3) and s.interval == 1
    # 0 deg: row 4, left to right; 90 deg: column 4, bottom to top;
    # 45 deg: bottom-left to top-right; 135 deg: bottom-right to top-left.
    assert [code(v) for v in s.views[0]] == [400 + u for u in range(9)]
    assert [code(v) for v in s.views[1]] == [100 * v + 4 for v in range(8, -1, -1)]
    assert [code(v) for v in s.views[2]] == [100 * (8 - t) + t for t in range(9)]
    assert [code(v) for v in s.views[3]] == [100 * (8 - t) + (8 - t) for t in range(9)]
    assert [d for d, _ in DIRECTIONS] == [0, 90, 45, 135]
    # every direction passes through the centre view at its middle
    assert all(code(s.views[d, 4]) == 404 for d in range(4))
    assert code(s.centre_view) == 404


def test_star_interval_and_automatic_choice():
    lf = _lf(39, 39, H=4, W=4)
    assert lf.max_star_interval(9) == 4  # the paper: 39 usable views, interval 4
    s = lf.star(9, interval=None)
    assert s.interval == 4
    assert [code(v) for v in s.views[0]] == [1900 + 19 + 4 * t for t in range(-4, 5)]
    np.testing.assert_array_equal(s.indices[0, :, 1], 19 + 4 * np.arange(-4, 5))
    with pytest.raises(InputError, match="largest interval that fits is 4"):
        lf.star(9, interval=5)


def test_star_needs_enough_views():
    with pytest.raises(InputError, match="at least 9x9"):
        _lf(7, 7).star(9)
    with pytest.raises(InputError, match="odd integer"):
        _lf().star(8)
    with pytest.raises(InputError, match="positive integer"):
        _lf().star(9, interval=0)


def test_star_offsets_move_points_the_same_way_in_every_direction():
    # A point of disparity d moves by -d * t along (dv, du) per step: offsets are t * (dv, du).
    off = star_offsets(5, 2)
    assert off.shape == (4, 5, 2)
    for d, (_, (dv, du)) in enumerate(DIRECTIONS):
        np.testing.assert_array_equal(off[d], np.outer(np.arange(-2, 3) * 2, [dv, du]))


def test_crop_views_keeps_centre():
    lf = _lf(53, 53, H=2, W=2)
    roi = lf.crop_views(39)
    assert roi.grid == (39, 39)
    assert code(roi.centre_view) == code(lf.centre_view)


@pytest.mark.parametrize(
    "views, message",
    [
        (np.zeros((9, 9, 4, 4), np.float32), "5-D"),
        (np.zeros((9, 9, 4, 4, 2), np.float32), "1 or 3 channels"),
        (np.zeros((9, 9, 4, 4, 3), np.uint8), "float32"),
        (np.zeros((9, 0, 4, 4, 3), np.float32), "empty axis"),
        ([[1.0]], "5-D"),
    ],
)
def test_bad_views_rejected(views, message):
    with pytest.raises(InputError, match=message):
        LightField(views)


def test_views_with_nan_or_on_another_scale_rejected():
    # The readers refuse such files; a LightField built from arrays in Python must be refused as well
    # (the plain cost volume ran on NaN views and on 0..255 floats and returned a saturated map).
    views = np.full((5, 5, 6, 6, 1), 0.5, np.float32)
    views[2, 2, 3, 3] = np.nan
    with pytest.raises(InputError, match="1 NaN or infinite"):
        LightField(views)
    with pytest.raises(InputError, match=r"values 0 \.\. 255.*divide 8-bit data by 255"):
        LightField(np.linspace(0, 255, 5 * 5 * 36, dtype=np.float32).reshape(5, 5, 6, 6, 1))
    LightField(np.full((5, 5, 6, 6, 1), 1.2, np.float32))  # a highlight a little above 1 is kept


def test_views_a_star_folder_lacks_may_be_nan_and_crop_keeps_the_map():
    views = np.full((9, 9, 4, 4, 1), np.nan, np.float32)
    present = np.zeros((9, 9), bool)
    present[4, :] = present[:, 4] = True
    views[present] = 0.25
    lf = LightField(views, meta={"views_present": present})
    roi = lf.crop_views(5)
    assert roi.views_present.shape == (5, 5) and roi.views_present.sum() == 9
    views[4, 0, 0, 0] = np.nan  # a NaN in a view that is present is still refused
    with pytest.raises(InputError, match="NaN"):
        LightField(views, meta={"views_present": present})


def test_gt_shape_checked():
    with pytest.raises(InputError, match="disparity has shape"):
        _lf(disparity=np.zeros((3, 3), np.float32))
    lf = _lf(disparity=np.zeros((8, 10), np.float64))
    assert lf.disparity.dtype == np.float32


def test_starstack_validation():
    with pytest.raises(InputError):
        StarStack(np.zeros((3, 9, 4, 4, 3), np.float32))
    with pytest.raises(InputError, match="odd number"):
        StarStack(np.zeros((4, 4, 4, 4, 3), np.float32))


def test_dihedral_element_must_be_an_integer():
    from iimdepth.lightfield import dihedral, dihedral_inverse_map

    views = np.zeros((3, 3, 4, 4, 1), np.float32)
    for g in (1.5, 8, -1, True):
        with pytest.raises(InputError, match="integer in 0..7"):
            dihedral(views, None, g)
        with pytest.raises(InputError, match="integer in 0..7"):
            dihedral_inverse_map(np.zeros((4, 4)), g)
    assert dihedral(views, None, np.int64(5))[0].shape == views.shape


def test_an_automatic_interval_keeps_a_limited_method_within_its_range():
    # a plane sweep takes the longest baseline; a method that reads at most 3 px per star step (a network)
    # takes the interval that keeps the input's known disparity within it, and 1 where nothing is known
    views = np.zeros((25, 25, 4, 4, 1), np.float32)
    unknown = LightField(views)
    assert unknown.disparity_bound is None
    assert unknown.star_interval(9) == 3 and unknown.star_interval(9, step_limit=3.0) == 1
    hci = LightField(views, meta={"params": {"meta": {"disp_min": -1.4, "disp_max": 0.9}}})
    assert hci.disparity_bound == pytest.approx(1.4)
    assert hci.star_interval(9, step_limit=3.0) == 2  # 2 x 1.4 = 2.8 <= 3
    capture = LightField(views, meta={"disparity_bound": 1.0})
    assert capture.star_interval(9, step_limit=3.0) == 3  # capped by the grid
    assert capture.star_interval(9, 1, step_limit=3.0) == 1  # a given interval is kept
    wide = LightField(views, meta={"params": {"meta": {"disp_min": -6.0, "disp_max": 5.0}}})
    assert wide.star_interval(9, step_limit=3.0) == 1
    assert wide.star(9, None, step_limit=3.0).interval == 1
