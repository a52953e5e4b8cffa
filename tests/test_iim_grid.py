"""Lens-lattice estimation (iimdepth.iim.grid) on simulated captures with known lattices, and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from iimdepth.errors import InputError
from iimdepth.iim.grid import Lattice, estimate_lattice
from iimdepth.iim.simulate import simulate_capture
from iimdepth.lightfield import LightField


def _lf(n_views=9, size=48, seed=0, channels=1):
    from scipy import ndimage as ndi

    rng = np.random.default_rng(seed)
    base = ndi.gaussian_filter(rng.random((size, size, channels)), (1.5, 1.5, 0))
    base = (base - base.min()) / np.ptp(base)
    views = np.broadcast_to(base, (n_views, n_views) + base.shape).astype(np.float32)
    return LightField(np.ascontiguousarray(views))


CASES = [
    dict(),  # integer pitch 9, aligned
    dict(pitch=9.37, rotation_deg=0.7, offset=(0.3, 0.6)),
    dict(pitch=(9.5, 9.3), rotation_deg=-1.0, offset=(0.45, 0.1)),
    dict(pitch=11.0, rotation_deg=0.25, vignetting=0.5, field_vignetting=0.4, read_noise=20.0),
    dict(pitch=12.73, rotation_deg=1.0, offset=(0.9, 0.2), shot_noise=2000.0, bits=8),
]


@pytest.mark.parametrize("kw", CASES)
def test_lattice_from_white_frame_matches_truth(kw):
    cap = simulate_capture(_lf(), seed=3, **kw)
    truth = Lattice.from_dict(cap.meta["lattice"])
    lat = estimate_lattice(cap.white)
    assert abs(lat.pitch_x - truth.pitch_x) < 0.01
    assert abs(lat.pitch_y - truth.pitch_y) < 0.01
    assert abs(lat.rotation_deg - truth.rotation_deg) < 0.01
    assert lat.n_lenses == truth.n_lenses
    err = np.abs(lat.centres() - truth.centres()).max()
    assert err < 0.1, f"lens centres off by {err:.3f} px"
    assert lat.residual_px < 0.1
    assert lat.contrast > 0.9


def test_lattice_from_the_capture_itself():
    """Without a white frame the vignetting of each lens still shows the lattice (less precisely: the
    specimen modulates every lens differently)."""
    cap = simulate_capture(_lf(), pitch=10.4, rotation_deg=0.5, vignetting=0.5, seed=1)
    truth = Lattice.from_dict(cap.meta["lattice"])
    lat = estimate_lattice(cap.eia, trim_dark=False)
    assert abs(lat.pitch_x - truth.pitch_x) < 0.01
    assert abs(lat.rotation_deg - truth.rotation_deg) < 0.05
    assert np.abs(lat.centres() - truth.centres()).max() < 0.5


def test_pitch_hint_and_json_round_trip(tmp_path):
    cap = simulate_capture(_lf(), pitch=9.6, seed=2)
    lat = estimate_lattice(cap.white, pitch_hint=9.5)
    assert abs(lat.pitch - 9.6) < 0.01
    path = lat.save(tmp_path / "lattice.json")
    back = Lattice.load(path)
    assert back.n_lenses == lat.n_lenses and back.offset == pytest.approx(lat.offset)
    assert np.allclose(back.centres(), lat.centres())


def test_lenses_outside_the_lit_field_are_trimmed():
    cap = simulate_capture(_lf(size=32), pitch=9.2, margin=30, seed=0)
    truth = Lattice.from_dict(cap.meta["lattice"])
    lat = estimate_lattice(cap.white)
    assert lat.n_lenses == truth.n_lenses
    assert np.abs(lat.centres() - truth.centres()).max() < 0.1


def test_integer_alignment_detection():
    cap = simulate_capture(_lf(), seed=0)
    assert estimate_lattice(cap.white).is_integer_aligned()
    cap2 = simulate_capture(_lf(), pitch=9.0, offset=(0.4, 0.0), seed=0)
    assert not estimate_lattice(cap2.white).is_integer_aligned()


def _hex_white(pitch=10.0, size=400, angle_deg=0.0):
    """Bright spots on a hexagonal lattice of `pitch`: three plane waves 60 deg apart."""
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float64)
    k = 2 / (math.sqrt(3) * pitch)
    img = np.zeros((size, size))
    for j in range(3):
        t = math.radians(angle_deg + 30 + 60 * j)
        img += np.cos(2 * np.pi * k * (math.cos(t) * xx + math.sin(t) * yy))
    return np.exp(img)


def test_hexagonal_lattice_is_reported_unsupported():
    with pytest.raises(InputError, match="hexagonal"):
        estimate_lattice(_hex_white())


@pytest.mark.parametrize(
    "image, match",
    [
        (np.full((200, 200), 0.5), "flat"),
        (np.random.default_rng(0).random((300, 300)), "no (consistent )?lens lattice"),
    ],
)
def test_no_lattice(image, match):
    with pytest.raises(InputError, match=match):
        estimate_lattice(image)


def test_bad_pitch_hints():
    white = simulate_capture(_lf(size=24), seed=0).white
    with pytest.raises(InputError, match="below the smallest"):
        estimate_lattice(white, pitch_hint=2.0)
    with pytest.raises(InputError, match="too large"):
        estimate_lattice(white, pitch_hint=500.0)


def test_a_hint_at_a_harmonic_warns_and_one_far_off_names_the_hint():
    """A --pitch hint near half the pitch fits a finer lattice: it is kept (the user asked for it) but
    warned about (as a hint near the diagonal is: antleg at 20 px, 2026-12-18); a hint near no lattice says so and names --pitch; the right
    hint gives no warning."""
    import warnings

    from iimdepth.errors import InputWarning

    white = simulate_capture(_lf(size=48), pitch=12.0, seed=1).white
    with pytest.warns(InputWarning, match="may be a harmonic or the diagonal"):  # antleg's diagonal too (audit)
        lat = estimate_lattice(white, pitch_hint=6.0)
    assert abs(lat.pitch - 6.0) < 0.1
    with warnings.catch_warnings():
        warnings.simplefilter("error", InputWarning)
        assert abs(estimate_lattice(white, pitch_hint=12.3).pitch - 12.0) < 0.01
    with pytest.raises(InputError, match=r"no lens lattice near the hinted pitch 16 px \(--pitch"):
        estimate_lattice(white, pitch_hint=16.0)


def test_lattice_offset_is_near_zero_for_the_capture_and_half_a_lens_for_a_shifted_white():
    from iimdepth.iim.grid import lattice_offset

    cap = simulate_capture(_lf(size=48), pitch=12.0, seed=1)
    lat = estimate_lattice(cap.white)
    assert lattice_offset(cap.white, lat) < 0.02 and lattice_offset(cap.eia, lat) < 0.1
    shifted = np.roll(cap.white, (6, 6), axis=(0, 1))  # half a lens along both axes
    assert lattice_offset(cap.eia, estimate_lattice(shifted)) > 0.5


def test_an_image_few_lenses_across_that_fits_a_harmonic_is_warned_about():
    """50 px crops of a 9 px white frame: the fundamental's peak is too broad to be prominent, the fit takes
    the 4.5 px harmonic and says that the image holds more power at 9 px (audit 2026-12-18); 64 px crops
    and the whole frame fit 9 px without a warning."""
    import warnings

    from iimdepth.errors import InputWarning

    white = simulate_capture(_lf(size=48), pitch=9.0, seed=3).white
    for y, x in ((0, 0), (100, 120), (200, 200)):
        with pytest.warns(InputWarning, match="periodic at 9.0. px with more power.*took a harmonic"):
            assert abs(estimate_lattice(white[y:y + 50, x:x + 50]).pitch - 4.5) < 0.05
        with warnings.catch_warnings():
            warnings.simplefilter("error", InputWarning)
            assert abs(estimate_lattice(white[y:y + 64, x:x + 64]).pitch - 9.0) < 0.05
    with warnings.catch_warnings():
        warnings.simplefilter("error", InputWarning)
        assert abs(estimate_lattice(white).pitch - 9.0) < 0.01


def test_pitch_below_three_pixels_is_rejected():
    yy, xx = np.mgrid[0:256, 0:256]
    fine = (np.cos(2 * np.pi * xx / 2.5) + 1) * (np.cos(2 * np.pi * yy / 2.5) + 1)
    with pytest.raises(InputError, match="pitch|lattice"):
        estimate_lattice(fine)


def test_bad_arrays():
    with pytest.raises(InputError, match="numpy array"):
        estimate_lattice([[1, 2], [3, 4]])
    with pytest.raises(InputError, match="too small"):
        estimate_lattice(np.zeros((8, 8)))
    bad = np.ones((64, 64))
    bad[3, 3] = np.nan
    with pytest.raises(InputError, match="NaN"):
        estimate_lattice(bad)


def test_smooth_distortion_of_the_lens_centres_is_fitted():
    """A relay lens bends the lattice (the antleg white frame: 0.43 px RMS off a regular lattice):
    a cubic displacement field of the centres is fitted when the regular lattice leaves > 0.1 px."""
    size, pitch = 640, 10.3
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float64)
    c, s = (size - 1) / 2, size / 2

    def delta(x, y):  # displacement of the pattern (px), smooth, up to 1.5 px
        u, v = (x - c) / s, (y - c) / s
        return 1.2 * u**2 - 0.3, 0.8 * u * v + 0.4 * v**3

    # I(x) = P(x - delta(x)): a lens centred at p0 in P appears at p0 + delta(p0) (to first order)
    dx, dy = delta(xx, yy)
    px, py = xx - dx, yy - dy
    white = np.exp(np.cos(2 * np.pi * (px - 4.0) / pitch) + np.cos(2 * np.pi * (py - 6.0) / pitch))
    lat = estimate_lattice(white.astype(np.float32))
    assert lat.distortion and lat.extra["residual_linear_px"] > 0.3
    assert lat.residual_px < 0.1
    cen = lat.centres()
    # truth: solve p = p0 + delta(p) by fixed-point iteration from the nominal regular lattice
    rows, cols = lat.n_lenses
    near = cen.reshape(-1, 2)
    p0x = np.round((near[:, 0] - 4.0) / pitch) * pitch + 4.0
    p0y = np.round((near[:, 1] - 6.0) / pitch) * pitch + 6.0
    tx, ty = p0x.copy(), p0y.copy()
    for _ in range(20):
        ddx, ddy = delta(tx, ty)
        tx, ty = p0x + ddx, p0y + ddy
    err = np.hypot(near[:, 0] - tx, near[:, 1] - ty).reshape(rows, cols)
    assert np.median(err) < 0.05 and err[2:-2, 2:-2].max() < 0.15, (np.median(err), err.max())
    assert estimate_lattice(white.astype(np.float32), distortion_degree=0).residual_px > 0.3


def test_white_frame_with_touching_lenses_at_full_crop_size():
    """Regression: a 2308 px white frame (256 lenses of 9 px, no gaps, a 2 px dark rim) made the coarse
    search take the illumination envelope beside f = 0 for a lattice (pitch ~254,000 px)."""
    cap = simulate_capture(_lf(size=256), seed=3)
    truth = Lattice.from_dict(cap.meta["lattice"])
    lat = estimate_lattice(cap.white)
    assert abs(lat.pitch_x - truth.pitch_x) < 0.01 and abs(lat.pitch_y - truth.pitch_y) < 0.01
    assert lat.n_lenses == truth.n_lenses
    assert np.abs(lat.centres() - truth.centres()).max() < 0.1
