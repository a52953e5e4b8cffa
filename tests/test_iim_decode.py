"""EIA -> views decoding (iimdepth.iim.decode) against the forward model and an independent ray model."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from iimdepth.errors import InputError
from iimdepth.iim.decode import balance_views, decode, roi
from iimdepth.iim.flatfield import CaptureWarning
from iimdepth.iim.grid import Lattice
from iimdepth.iim.simulate import simulate_capture
from iimdepth.io.capture import Capture
from iimdepth.lightfield import LightField
from iimdepth.warp import photometric_error


def _shifted_lf(n_views=9, size=40, d=0.6, channels=1, seed=0):
    """A light field of one textured fronto-parallel plane with disparity `d` (HCI sign)."""
    import cv2
    from scipy import ndimage as ndi

    rng = np.random.default_rng(seed)
    pad = int(abs(d) * n_views) + 4
    base = ndi.gaussian_filter(rng.random((size + 2 * pad, size + 2 * pad, channels)), (1.5, 1.5, 0))
    base = ((base - base.min()) / np.ptp(base) * 0.8 + 0.1).astype(np.float32)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    c = n_views // 2
    views = np.empty((n_views, n_views, size, size, channels), np.float32)
    for v in range(n_views):
        for u in range(n_views):
            # view (v, u) at (y, x) shows the centre view's point (y + d (v - c), x + d (u - c))
            img = cv2.remap(base, xx + pad + d * (u - c), yy + pad + d * (v - c), cv2.INTER_CUBIC)
            views[v, u] = img.reshape(size, size, channels)
    return LightField(views, disparity=np.full((size, size), d, np.float32))


def _psnr(a, b, border=3):
    e = float(((a[:, :, border:-border, border:-border] - b[:, :, border:-border, border:-border]) ** 2).mean())
    return 10 * np.log10(1.0 / e)


def _truth(cap):
    return Lattice.from_dict(cap.meta["lattice"])


def test_integer_pitch_round_trip_is_exact_reshape():
    lf = _shifted_lf()
    cap = simulate_capture(lf, seed=1)
    out = decode(cap)
    assert out.meta["exact"] is True
    assert out.views.shape == lf.views.shape
    assert not out.views.flags["C_CONTIGUOUS"] and out.views.base is not None  # a strided view, no copy
    assert _psnr(out.views, lf.views) >= 40


@pytest.mark.parametrize(
    "kw",
    [dict(pitch=9.37, rotation_deg=0.7, offset=(0.3, 0.6)), dict(pitch=(9.5, 9.3), rotation_deg=-1.0)],
)
def test_fractional_pitch_round_trip(kw):
    lf = _shifted_lf()
    cap = simulate_capture(lf, seed=2, **kw)
    out = decode(cap, views_per_lens=9)
    assert out.meta["exact"] is False
    assert abs(out.meta["lattice"]["pitch_x"] - _truth(cap).pitch_x) < 0.01
    assert _psnr(out.views, lf.views) >= 30


def test_decoded_disparity_sign_follows_hci_convention():
    """Forward model with a known GT disparity, decode: warping with +d must beat -d by far."""
    lf = _shifted_lf(d=0.7)
    cap = simulate_capture(lf, pitch=9.4, rotation_deg=0.4, seed=3)
    out = decode(cap, views_per_lens=9)
    out = LightField(np.ascontiguousarray(out.views), disparity=lf.disparity)
    good = photometric_error(out, border=4)
    bad = photometric_error(out, sign=-1.0, border=4)
    assert good < 0.01
    assert bad > 4 * good


def _pinhole_eia(pitch: int, n_lens: int, gap: float, depth: float, seed=0):
    """An independent ray model of a pinhole array in front of a sensor (not the package's simulator).

    Lens c has its pinhole above sensor x = c * pitch + (pitch - 1) / 2. Sensor pixel X behind lens c
    records the ray through the pinhole, which met the textured plane at distance `depth` in front of
    the array (negative: a virtual object behind it) at world x = l - (X - l) * depth / gap.
    """
    rng = np.random.default_rng(seed)
    freqs = rng.uniform(-0.18, 0.18, size=(6, 2)) / pitch  # resolvable by views of one lens per pixel
    phases = rng.uniform(0, 2 * np.pi, 6)

    def texture(x, y):
        t = sum(np.cos(2 * np.pi * (f[0] * x + f[1] * y) + p) for f, p in zip(freqs, phases))
        return 0.5 + 0.4 * t / 6  # within [0.1, 0.9]: never clipped

    size = pitch * n_lens
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float64)
    cx = (xx // pitch) * pitch + (pitch - 1) / 2
    cy = (yy // pitch) * pitch + (pitch - 1) / 2
    wx = cx - (xx - cx) * depth / gap
    wy = cy - (yy - cy) * depth / gap
    return texture(wx, wy).astype(np.float32)


@pytest.mark.parametrize("ratio", [0.5, -0.5])
def test_disparity_sign_against_pinhole_ray_model(ratio):
    """Physics check of the view order: a plane at distance Z in front of the lens array (light that
    converges before the array) moves by Z / (gap * pitch) lenses per view step towards +x, i.e. HCI
    disparity d = -Z / (gap * pitch); behind the array (Z < 0) the sign flips."""
    pitch, n_lens, gap = 9, 40, 30.0
    depth = ratio * gap * pitch
    eia = _pinhole_eia(pitch, n_lens, gap, depth)
    cap = Capture(eia=eia, meta={"white_level": 1.0})
    lat = Lattice(pitch_x=pitch, pitch_y=pitch, offset=((pitch - 1) / 2, (pitch - 1) / 2),
                  n_lenses=(n_lens, n_lens), image_shape=eia.shape)
    out = decode(cap, lattice=lat, normalize=None)
    d = -depth / (gap * pitch)
    lf = LightField(np.ascontiguousarray(out.views), disparity=np.full((n_lens, n_lens), d, np.float32))
    good = photometric_error(lf, border=6)
    bad = photometric_error(lf, sign=-1.0, border=6)
    assert good < 0.02 and bad > 3 * good
    # and the forward model is the inverse of this decode: re-simulating gives the ray model's EIA
    again = simulate_capture(lf, shot_noise=None, read_noise=0.0, vignetting=0.0, field_vignetting=0.0,
                             dark_level=0.0, exposure=1.0, margin=0)
    np.testing.assert_allclose(again.eia / again.white_level, eia, atol=2e-4)


def test_colour_capture_and_views_per_lens_override():
    lf = _shifted_lf(channels=3, size=24)
    cap = simulate_capture(lf, seed=4)
    out = decode(cap, views_per_lens=7)
    assert out.views.shape == (7, 7, 24, 24, 3)
    assert out.meta["exact"] is False
    with pytest.raises(InputError, match="exceeds the lens pitch"):
        decode(cap, views_per_lens=12)


def test_balance_and_roi_on_vignetted_capture():
    lf = _shifted_lf(d=0.3)
    cap = simulate_capture(lf, pitch=9.0, vignetting=0.7, field_vignetting=0.3, seed=5)
    raw = decode(cap, flat_field=False, normalize=None)
    m = raw.views.mean(axis=(2, 3, 4))
    c = m[4, 4]
    assert m.min() < 0.8 * c  # outer views are darker without flat-fielding
    bal = balance_views(raw)
    mb = bal.views.mean(axis=(2, 3, 4))
    assert np.abs(mb / mb[4, 4] - 1).max() < 0.05
    assert bal.meta["view_gains"][0, 0] > 1.2
    # ROI: the corner views lose most of their light
    full = decode(cap)
    assert 3 <= full.meta["roi_views"] < 9
    kept = roi(full)
    assert kept.grid == (full.meta["roi_views"],) * 2
    expect = kept.max_star_interval(3)
    assert decode(cap, n_star=3).meta["star_interval"] == expect


def test_saturated_lenses_warn():
    lf = _shifted_lf(size=24)
    cap = simulate_capture(lf, seed=6)
    eia = cap.eia.copy()
    eia[20:60, 20:60] = cap.white_level  # about 16 lenses clipped
    bad = Capture(eia=eia, white=cap.white, dark=cap.dark, meta=cap.meta)
    with pytest.warns(CaptureWarning, match="lenses have more than"):
        out = decode(bad)
    assert out.meta["saturation"]["saturated_lenses"] >= 9
    with warnings.catch_warnings():
        warnings.simplefilter("error", CaptureWarning)
        decode(cap)  # an unsaturated capture does not warn


def test_bad_decode_input():
    lf = _shifted_lf(size=16)
    cap = simulate_capture(lf, seed=0)
    with pytest.raises(InputError, match="Capture"):
        decode(cap.eia)
    wrong = Lattice(pitch_x=9, pitch_y=9, n_lenses=(4, 4), image_shape=(100, 100))
    with pytest.raises(InputError, match="fitted on a 100x100"):
        decode(cap, lattice=wrong)
    with pytest.raises(InputError, match="normalize"):
        decode(cap, normalize=-1.0)
    for bad in (0.0, 1.5, "0.5", float("nan")):  # Python callers have no CLI check in front of them
        with pytest.raises(InputError, match="roi_threshold must be a number in"):
            decode(cap, roi_threshold=bad)
    for bad in (8, 1, 9.0):
        with pytest.raises(InputError, match="n_star must be an odd integer"):
            decode(cap, n_star=bad)
    flat = Capture(eia=np.full((200, 200), 100.0, np.float32))
    with pytest.raises(InputError, match="flat"):
        decode(flat)


def test_lattice_with_too_small_a_pitch_is_rejected():
    cap = simulate_capture(_shifted_lf(size=16), seed=0)
    tiny = Lattice(pitch_x=2.5, pitch_y=2.5, offset=(1.0, 1.0), n_lenses=(10, 10), image_shape=cap.shape)
    with pytest.raises(InputError, match="below the smallest"):
        decode(cap, lattice=tiny)


def test_view_levels_of_the_strided_reshape_equal_the_plain_mean():
    """Levels of the exact-reshape (strided) views are the plain per-view mean, relative to the centre."""
    from iimdepth.iim.decode import relative_view_levels

    rng = np.random.default_rng(3)
    img = rng.random((7 * 5, 6 * 5, 3), dtype=np.float32)  # 7 x 6 lenses of 5 x 5 px
    strided = img.reshape(7, 5, 6, 5, 3).transpose(1, 3, 0, 2, 4)  # (V, U, rows, cols, C) view
    assert strided.strides[2] > strided.strides[0]
    plain = np.ascontiguousarray(strided)
    m = plain.mean(axis=(2, 3, 4), dtype=np.float64)
    expected = m / m[2, 2]
    np.testing.assert_allclose(relative_view_levels(strided), expected, rtol=1e-6)
    np.testing.assert_allclose(relative_view_levels(plain), expected, rtol=1e-12)


@pytest.mark.parametrize("grey_frames", [False, True])
def test_correction_pass_counts_saturation_and_sums_the_views(grey_frames):
    """The single pass's by-products: the count of raw values at full scale, and per-view sums over an
    exact lens block (with margins around it) of the output or of white - dark."""
    from iimdepth.iim.flatfield import correct

    rng = np.random.default_rng(5)
    y0, x0, py, px, rows, cols = 3, 2, 5, 4, 6, 7
    h, w = y0 + rows * py + 4, x0 + cols * px + 3
    fc = 1 if grey_frames else 3
    dark = (100 + rng.normal(0, 2, (h, w, fc))).astype(np.float32)
    white = (3000 * rng.random((h, w, fc)) + 500).astype(np.float32)
    eia = (dark + 3600 * rng.random((h, w, 3))).astype(np.float32)
    eia[0, 0, 0] = eia[-1, -1, 2] = eia[10, 10, 1] = 4095.0  # at full scale (two outside the block)
    block = (y0, x0, py, px, rows, cols)

    def per_view(a):  # (H, W, C) -> (py, px) sums over the block's lenses and channels
        blk = np.broadcast_to(a, eia.shape)[y0:y0 + rows * py, x0:x0 + cols * px].astype(np.float64)
        return blk.reshape(rows, py, cols, px, 3).sum(axis=(0, 2, 4))

    for workers in (1, 2, 3):
        out, stats = correct(eia, dark=dark, white_level=4095.0, clip=True, saturation_level=4094.5,
                             view_block=block, workers=workers)
        assert stats["n_saturated"] == 3
        np.testing.assert_allclose(stats["view_sums"], per_view(out), rtol=1e-6)
        out, stats = correct(eia, white=white, dark=dark, view_block=block, view_sums_of="white", workers=workers)
        assert stats["n_saturated"] is None
        np.testing.assert_allclose(stats["view_sums"], per_view(white - dark), rtol=1e-6)
    with pytest.raises(InputError, match="does not fit"):
        correct(eia, view_block=(y0, x0, py, px, rows + 2, cols))
    with pytest.raises(InputError, match="need a white frame"):
        correct(eia, view_block=block, view_sums_of="white")
    with pytest.raises(InputError, match="dark frame is"):
        correct(eia, dark=dark[:-1], white_level=4095.0)


def test_decode_levels_from_the_fused_pass_equal_those_of_the_views():
    """On the exact path the view levels come from the correction's pass: the same as averaging the
    decoded views (no white frame) or the white frame's views."""
    from iimdepth.iim.decode import relative_view_levels

    rng = np.random.default_rng(8)
    pitch, n = 7, 9
    lattice = Lattice(pitch_x=float(pitch), pitch_y=float(pitch), offset=((pitch - 1) / 2 + 2, (pitch - 1) / 2 + 1),
                      n_lenses=(n, n), image_shape=(n * pitch + 4, n * pitch + 5))
    h, w = lattice.image_shape
    yy, xx = np.mgrid[0:pitch, 0:pitch]
    vignette = 1 - 0.03 * ((yy - 3) ** 2 + (xx - 3) ** 2)  # corners at 0.49 of the centre
    white = np.full((h, w), 200.0, np.float32)
    white[1:1 + n * pitch, 2:2 + n * pitch] = 200 + 3000 * np.tile(vignette, (n, n))
    eia = (white[..., None] * rng.random((h, w, 3))).astype(np.float32)
    meta = {"white_level": 4095.0, "bits": 12}
    plain = decode(Capture(eia, meta=meta), lattice=lattice)
    assert plain.meta["exact"]
    np.testing.assert_allclose(plain.meta["view_levels"], relative_view_levels(plain.views), rtol=1e-6)
    flat = decode(Capture(eia, white=white, meta=meta), lattice=lattice)
    wviews = white[1:1 + n * pitch, 2:2 + n * pitch, None].reshape(n, pitch, n, pitch, 1).transpose(1, 3, 0, 2, 4)
    np.testing.assert_allclose(flat.meta["view_levels"], relative_view_levels(wviews), rtol=1e-6)
    assert flat.meta["view_levels"][0, 0] < 0.5 <= flat.meta["view_levels"][1, 1]
    assert flat.meta["roi_views"] == 5  # the corners of the 7x7 cell are below the 0.5 threshold


@pytest.mark.parametrize("frames", ["white+dark", "white", "dark", "none"])
def test_fused_correction_equals_the_formula(frames):
    """The compiled, threaded correction is the plain formula, whatever the thread count."""
    from iimdepth.iim.flatfield import correct, flat_field_constants

    rng = np.random.default_rng(3)
    h, w = 61, 47
    dark = (100 + rng.normal(0, 2, (h, w))).astype(np.float32)
    white = (3000 * rng.random((h, w)) + 200).astype(np.float32)
    white[:3] = 90  # below the floor: not amplified beyond 1 / floor
    eia = (dark[..., None] + 3500 * rng.random((h, w, 3))).astype(np.float32)
    wt = white if "white" in frames else None
    dk = dark if "dark" in frames else None
    consts = flat_field_constants(wt, dk, white_level=4095.0)
    d3 = 0.0 if dk is None else dk[..., None].astype(np.float64)
    if wt is None:
        ref = (eia - d3) * consts["inv"]
    else:
        ref = (eia - d3) / np.maximum(wt[..., None] - d3, consts["min_white"])
    ref = np.clip(ref * 0.7, 0, 1)
    one = correct(eia, white=wt, dark=dk, white_level=4095.0, gain=0.7, clip=True, workers=1)
    two = correct(eia, white=wt, dark=dk, white_level=4095.0, gain=0.7, clip=True, workers=3)  # uneven spans
    assert one.dtype == np.float32 and one.shape == (h, w, 3)
    assert np.array_equal(one, two)
    assert np.abs(one - ref).max() < 1e-5
    assert 0 < one.mean() < 1 and (one < 1).any()
    if wt is not None:  # brighter than the white target somewhere: clipped
        assert (one == 1).any()


def test_auto_normalisation_scales_a_dim_capture_to_one():
    lf = _shifted_lf(size=40)
    cap = simulate_capture(lf, seed=1)
    dim = Capture(eia=cap.eia * 0.2 + 0.8 * cap.dark if cap.dark is not None else cap.eia * 0.2,
                  white=cap.white, dark=cap.dark, meta=cap.meta)
    out = decode(dim)
    assert out.meta["scale"] > 2  # p99.9 of the corrected EIA was ~0.2 of the white target
    assert 0.9 < np.percentile(out.views, 99.9) <= 1.0


def test_decode_into_a_kept_buffer():
    """A series decoded into one buffer: the same views as fresh decodes; the exact views alias `out`."""
    lf = _shifted_lf(channels=3)
    frames = [simulate_capture(lf, seed=s) for s in (1, 2)]
    out = np.empty(frames[0].eia.shape if frames[0].eia.ndim == 3 else frames[0].eia.shape + (1,), np.float32)
    first = decode(frames[0], out=out)
    assert first.meta["exact"] and np.shares_memory(first.views, out)
    expected = decode(frames[1])
    second = decode(frames[1], out=out)
    assert np.array_equal(second.views, expected.views)
    assert second.meta["view_levels"].shape == expected.meta["view_levels"].shape
    np.testing.assert_array_equal(second.meta["view_levels"], expected.meta["view_levels"])
    # a non-exact decode (views resampled) only uses `out` as scratch
    frac = simulate_capture(lf, seed=1, pitch=9.37)
    buf = np.empty(frac.eia.shape if frac.eia.ndim == 3 else frac.eia.shape + (1,), np.float32)
    assert np.array_equal(decode(frac, out=buf).views, decode(frac).views)


def test_decode_out_is_checked():
    cap = simulate_capture(_shifted_lf(size=16), seed=0)
    shape = cap.eia.shape if cap.eia.ndim == 3 else cap.eia.shape + (1,)
    for bad in (np.empty(shape, np.float64), np.empty(shape[:2] + (2,), np.float32),
                np.empty(shape[::-1], np.float32).T, [0.0]):
        with pytest.raises(InputError, match="out must be"):
            decode(cap, out=bad)
    alias = Capture(eia=np.ascontiguousarray(cap.eia, np.float32), white=cap.white, dark=cap.dark, meta=cap.meta)
    with pytest.raises(InputError, match="shares memory"):
        decode(alias, out=alias.eia)
    # a grey capture's (H, W) buffer is accepted
    grey_buf = np.empty(cap.shape, np.float32)
    assert np.array_equal(decode(cap, out=grey_buf).views, decode(cap).views)


@pytest.mark.parametrize("lens_step, channels", [(1, 3), (3, 1)])
def test_compiled_remap_equals_the_numpy_reference(lens_step, channels):
    """The kernel resampling of the non-integer-pitch path equals the numpy implementation it replaced, on a
    rotated, non-integer lattice (some samples fall outside their lens and are renormalised)."""
    from iimdepth.iim.decode import _remap, lens_labels
    from iimdepth.iim.grid import lattice_from_basis

    def _numpy_remap(img: np.ndarray, lattice, n_v: int, n_u: int, labels: np.ndarray, progress: bool = False,
               lens_step: int = 1) -> np.ndarray:
        """The numpy implementation the compiled `_remap` replaced (2.33 s per call at 4028x4028x3 against
        0.29 s), kept as the reference it must equal."""

        h, w, ch = img.shape
        rows, cols = lattice.n_lenses
        cen = lattice.centres()[::lens_step, ::lens_step]
        basis = lattice.basis
        target = (np.arange(rows)[:, None] * cols + np.arange(cols)[None, :]).astype(np.int32)[::lens_step, ::lens_step]
        rows, cols = target.shape
        du = (np.arange(n_u) - (n_u - 1) / 2) / n_u
        out = np.empty((n_v, n_u, rows, cols, ch), np.float32)
        for a in range(n_v):
            dv = (a - (n_v - 1) / 2) / n_v
            X = cen[None, :, :, 0] + basis[0, 0] * du[:, None, None] + basis[0, 1] * dv
            Y = cen[None, :, :, 1] + basis[1, 0] * du[:, None, None] + basis[1, 1] * dv
            x0 = np.floor(X).astype(np.int64)
            y0 = np.floor(Y).astype(np.int64)
            fx = (X - x0).astype(np.float32)
            fy = (Y - y0).astype(np.float32)
            acc = np.zeros((n_u, rows, cols, ch), np.float32)
            wsum = np.zeros((n_u, rows, cols), np.float32)
            for oy, ox, wgt in ((0, 0, (1 - fy) * (1 - fx)), (0, 1, (1 - fy) * fx), (1, 0, fy * (1 - fx)), (1, 1, fy * fx)):
                yi = np.clip(y0 + oy, 0, h - 1)
                xi = np.clip(x0 + ox, 0, w - 1)
                wv = wgt * (labels[yi, xi] == target[None])
                acc += wv[..., None] * img[yi, xi]
                wsum += wv
            bad = wsum < 1e-6
            if bad.any():  # no neighbour inside the lens (cannot happen for n <= pitch): nearest pixel
                yi = np.clip(np.rint(Y), 0, h - 1).astype(np.int64)
                xi = np.clip(np.rint(X), 0, w - 1).astype(np.int64)
                acc[bad] = img[yi[bad], xi[bad]]
                wsum[bad] = 1.0
            out[a] = acc / wsum[..., None]
        return out

    rng = np.random.default_rng(4)
    a = np.deg2rad(1.5)
    basis = 9.3 * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    lat = lattice_from_basis(basis, (10.0, 11.0), (100, 110))
    img = rng.random((100, 110, channels), dtype=np.float32)
    labels = lens_labels(lat, (100, 110))
    n = 8
    got = _remap(img, lat, n, n, labels, lens_step=lens_step)
    want = _numpy_remap(img, lat, n, n, labels, lens_step=lens_step)
    assert got.shape == want.shape == (n, n, *lat.centres()[::lens_step, ::lens_step].shape[:2], channels)
    np.testing.assert_allclose(got, want, atol=2e-6)


def test_an_exact_three_px_lattice_decodes_to_three_views():
    """The smallest pitch: a 24-lens capture of a 3x3 light field fits its white frame at 2.9987 px, which
    was refused as below the 3 px minimum; it decodes to the 3x3 views it holds (the view count rounds
    with the same tolerance)."""
    from iimdepth.iim.grid import MIN_PITCH, PITCH_FIT_TOLERANCE, estimate_lattice
    from iimdepth.iim.simulate import simulate_capture
    from iimdepth.synth import generate

    cap = simulate_capture(generate(0, size=24, views=3), seed=0)
    lat = estimate_lattice(cap.white)
    assert MIN_PITCH - PITCH_FIT_TOLERANCE < lat.pitch_x < MIN_PITCH
    lf = decode(cap)
    assert lf.grid == (3, 3) and lf.size == (24, 24)


def test_the_ground_truth_follows_the_views_per_lens():
    """decode with another number of views per lens than the pitch's: a view step is pitch / n, so the GT
    (per view step) scales by native / n (audit 2026-12-23: copied unchanged, 9/7 off at --views 7)."""
    from iimdepth.synth import generate

    lf = generate(0, size=32, views=9, disparity_range=(-1.0, 1.0))
    cap = simulate_capture(lf, seed=0)
    cap = Capture(eia=cap.eia, white=cap.white, dark=cap.dark, meta=cap.meta, disparity=lf.disparity)
    np.testing.assert_allclose(decode(cap).disparity, lf.disparity)
    np.testing.assert_allclose(decode(cap, views_per_lens=7).disparity, lf.disparity * 9 / 7, rtol=1e-6)


def test_lattices_that_cannot_be_trusted_are_warned_about_in_decode_too(tmp_path):
    """A capture decoded without its white frame fits the lattice on the specimen (1.9 px residual on a
    simulated capture: views mixing lenses, no word); a white frame of another alignment was warned about
    by run but not by decode (audit 2026-12-23)."""
    from click.testing import CliRunner

    from iimdepth.cli import cli
    from iimdepth.errors import InputWarning
    from iimdepth.iim.decode import EIA_FIT_MAX_RESIDUAL
    from iimdepth.io.capture import write_capture
    from iimdepth.synth import generate

    cap = simulate_capture(generate(0, size=64, views=9), seed=0)
    with pytest.warns(InputWarning, match="fitted on the capture itself"):
        lf = decode(Capture(eia=cap.eia, meta=cap.meta))
    assert lf.meta["lattice"]["residual_px"] > EIA_FIT_MAX_RESIDUAL
    with warnings.catch_warnings():
        warnings.simplefilter("error", InputWarning)
        decode(cap)  # with its white frame: no warning
    shifted = Capture(eia=np.roll(cap.eia, (4, 4), axis=(0, 1)), white=cap.white, dark=cap.dark, meta=cap.meta)
    folder = write_capture(shifted, tmp_path / "shifted")
    with pytest.warns(InputWarning, match="lens pitch off the white frame's lattice"):  # main() prints it
        r = CliRunner().invoke(cli, ["decode", str(folder), "--quiet", "--out", str(tmp_path / "d")])
    assert r.exit_code == 0, r.output


def test_a_white_frame_without_lens_structure_is_warned_about():
    """A white frame flat under the lenses (no vignetting, no aperture) fitted a spurious 18.4 px lattice
    at 4.7 px RMS on a 9 px array and decoded 18x18 views without a word; real and simulated white frames
    fit to <= 0.05 px (antleg 0.04)."""
    from iimdepth.errors import InputWarning
    from iimdepth.synth import generate

    lf = generate(3, size=64, views=9, disparity_range=(-0.5, 0.5))
    flat = simulate_capture(lf, shot_noise=None, read_noise=0.0, vignetting=0, field_vignetting=0, dark_level=0)
    with pytest.warns(InputWarning, match="fitted on the white frame leaves .* no lens structure"):
        decode(flat)
    with warnings.catch_warnings():
        warnings.simplefilter("error", InputWarning)
        decode(simulate_capture(lf, pitch=14.3, rotation_deg=3.0, aperture=0.8, psf_sigma=0.5, flat_residual=0.05))


def test_a_pitch_hint_at_a_harmonic_is_named_where_the_ground_truth_does_not_fit():
    """The GT has one pixel per lens: at half the pitch the views are twice its size, and the hint, not the
    GT, is what is wrong."""
    import warnings

    from iimdepth.errors import InputError
    from iimdepth.iim.decode import decode
    from iimdepth.iim.simulate import simulate_capture
    from iimdepth.synth import generate

    import dataclasses

    lf = generate(3, size=24, views=9, family="specimen", disparity_range=(-1.0, 1.0), supersample=1)
    cap = dataclasses.replace(simulate_capture(lf, seed=3), disparity=lf.disparity)  # as synth --eia writes it
    assert decode(cap).disparity.shape == (24, 24)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the harmonic warning before it
        with pytest.raises(InputError, match=r"the decoded views are 48x48 px \(one per lens of the fitted lattice, "
                                             r"pitch 4.500 px\), but the ground truth is 24x24; was the pitch hint "
                                             r"\(4.5 px\) right\?"):
            decode(cap, pitch=4.5)
