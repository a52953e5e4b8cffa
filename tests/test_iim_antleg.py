"""The real light-field microscope capture ../shared/data/lfm/antleg (skipped when absent)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from iimdepth.iim.decode import balance_views, decode, roi
from iimdepth.iim.grid import estimate_lattice
from iimdepth.io.capture import Capture, read_capture

pytestmark = pytest.mark.shared


@pytest.fixture(scope="module")
def antleg(antleg_dir):
    return read_capture(antleg_dir / "light_field.png", white=antleg_dir / "radiometry_frame.png",
                        dark=antleg_dir / "dark_frame.tif")


@pytest.fixture(scope="module")
def crop(antleg):
    """The central 1024 x 1024 px (about 37 x 37 lenses): the same checks at a third of the cost."""
    sl = (slice(568, 1592), slice(784, 1808))
    return Capture(eia=antleg.eia[sl], white=antleg.white[sl], dark=antleg.dark[sl], meta=dict(antleg.meta))


def test_antleg_lattice(antleg):
    lat = estimate_lattice(antleg.white)
    # README: about 27.5 px per lenslet, axis-aligned to within a fraction of a degree
    assert abs(lat.pitch_x - 27.5) < 0.15 and abs(lat.pitch_y - 27.5) < 0.15
    assert abs(lat.rotation_deg) < 0.5
    assert abs(lat.skew_deg) < 0.05
    assert lat.n_lenses[0] >= 75 and lat.n_lenses[1] >= 90
    assert lat.contrast > 0.95
    assert lat.residual_px < 1.0  # the relay's distortion: the white frame is not a perfect lattice


def _with_pitch_error(lat, dp):
    """The same lattice with the pitch changed by `dp`, keeping the middle lens where it is."""
    rows, cols = lat.n_lenses
    mid = lat.centres()[rows // 2, cols // 2]
    wrong = dataclasses.replace(lat, pitch_x=lat.pitch_x + dp, pitch_y=lat.pitch_y + dp)
    o = mid - wrong.basis @ np.array([cols // 2, rows // 2])
    return dataclasses.replace(wrong, offset=(float(o[0]), float(o[1])))


def _angular_sharpness(lf):
    """Mean squared gradient of the decoded elemental-image profile (each view's mean over all lenses):
    the lens images add up to one crisp disk only when every lens is sampled at its own centre."""
    m = lf.views.mean(axis=(2, 3, 4), dtype=np.float64)
    gy, gx = np.gradient(m)
    return float((gx**2 + gy**2).mean() / m.mean() ** 2)


def test_antleg_decode_is_sharp_only_at_the_right_pitch(crop):
    lat = estimate_lattice(crop.white)
    assert abs(lat.pitch - 27.5) < 0.15
    scores, centre_level = {}, {}
    for dp in (0.0, -0.2, 0.2):
        lf = decode(crop, lattice=_with_pitch_error(lat, dp), views_per_lens=27, flat_field=False, normalize=None)
        scores[dp] = _angular_sharpness(lf)
        centre_level[dp] = float(lf.centre_view.mean())
    assert scores[0.0] > 1.4 * max(scores[-0.2], scores[0.2]), scores
    # the centre view samples the lens centres (the brightest part of each lens) only at the right pitch
    assert centre_level[0.0] > 1.05 * max(centre_level[-0.2], centre_level[0.2]), centre_level


def test_antleg_balanced_views_match_the_centre(crop):
    lf = decode(crop)
    assert lf.meta["flat_field"] and lf.meta["views_per_lens"] == [27, 27]
    n = lf.meta["roi_views"]
    assert 13 <= n <= 21
    assert lf.meta["star_interval"] == (n - 1) // 8
    kept = roi(lf)
    before = kept.views.mean(axis=(2, 3, 4))
    after = balance_views(kept).views.mean(axis=(2, 3, 4))
    c = n // 2
    assert np.abs(before / before[c, c] - 1).max() > 0.1  # there is something to balance
    assert np.abs(after / after[c, c] - 1).max() < 0.05


def test_a_wrong_pitch_hint_on_the_capture_is_named_in_the_error(antleg):
    """Without a white frame, --pitch 14 (half the pitch) or 20 (near the diagonal) on the capture fits a
    lattice that then fails (incoherent, or 45 deg apart): the error names the hint (it said 'is it
    noise?' before, 2026-12-23), and the right hint works."""
    from iimdepth.errors import InputError, InputWarning

    for hint in (14.0, 20.0):
        with pytest.warns(InputWarning, match="may be a harmonic"), \
                pytest.raises(InputError, match=f"near the --pitch hint {hint:g} px: check the hint, or leave --pitch out"):
            estimate_lattice(antleg.eia, pitch_hint=hint, trim_dark=False)
    assert abs(estimate_lattice(antleg.eia, pitch_hint=27.0, trim_dark=False).pitch_x - 27.5) < 0.15


def test_run_on_all_decoded_views_reads_the_usable_ones(antleg_dir, tmp_path):
    """decode --all-views keeps antleg's 27x27 views; run on them read all of them at interval 3 (the
    capture's run: the usable 17x17 at 2; 0.42 px apart on average, audit 2026-12-23). It reads the usable
    views decode recorded now, and says so."""
    from click.testing import CliRunner

    from iimdepth.cli import cli
    from iimdepth.pipeline import RunSettings, load_input

    r = CliRunner().invoke(cli, ["decode", str(antleg_dir), "--all-views", "--quiet", "--out", str(tmp_path / "d")])
    assert r.exit_code == 0, r.output
    loaded = load_input(tmp_path / "d" / "views", RunSettings(progress=False))
    assert loaded.lightfield.grid == (17, 17)
    assert any("reads the 17x17 usable views decode found (of the 27x27" in w for w in loaded.info["warnings"])
