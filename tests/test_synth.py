"""Synthetic light fields: GT consistency (warp check), occlusion, determinism, HCI output, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from iimdepth.errors import InputError
from iimdepth.synth import generate
from iimdepth.warp import photometric_error


@pytest.fixture(scope="module")
def small_lf():
    return generate(7, size=96, views=7, noise_sigma=0.004)


def _mask(lf, erode=2):
    return ndimage.binary_erosion(lf.meta["visible"], iterations=erode)


def test_shapes_and_ranges(small_lf):
    lf = small_lf
    assert lf.views.shape == (7, 7, 96, 96, 3) and lf.views.dtype == np.float32
    assert 0.0 <= lf.views.min() and lf.views.max() <= 1.0
    assert np.isfinite(lf.disparity).all() and np.isfinite(lf.depth).all()
    assert -3.0 - 1e-4 <= lf.disparity.min() and lf.disparity.max() <= 3.0 + 1e-4
    # the scene spans most of the range
    assert lf.disparity.max() - lf.disparity.min() > 3.0
    assert lf.meta["visible"].dtype == bool and 0.05 < lf.meta["visible"].mean() < 1.0


@pytest.mark.parametrize("seed", [7, 11])
def test_gt_warps_every_view_onto_centre(seed):
    sigma = 0.004
    lf = small_lf_for(seed, sigma)
    mask = _mask(lf)
    assert mask.mean() > 0.05
    err = photometric_error(lf, mask=mask, border=6)
    wrong = photometric_error(lf, sign=-1.0, mask=mask, border=6)
    # noise of two views: E|n1 - n2| = 2 sigma_eff / sqrt(pi) <= 1.13 sigma; plus bilinear resampling
    assert err < 1.13 * sigma + 0.008, err
    assert wrong > 3 * err, (err, wrong)


def small_lf_for(seed, sigma):
    return generate(seed, size=96, views=7, noise_sigma=sigma)


def test_noise_free_warp_is_near_exact_on_smooth_texture():
    """On a noise-free render the warp residual is resampling error only."""
    lf = generate(3, size=80, views=5, noise_sigma=0.0)
    err = photometric_error(lf, mask=_mask(lf), border=6)
    assert err < 0.01


def test_antinous_same_convention(antinous):
    err = photometric_error(antinous)
    wrong = photometric_error(antinous, sign=-1.0)
    assert err < 0.012, err
    assert wrong > 2.5 * err, (err, wrong)


def test_occlusion_near_object_wins_in_every_view():
    from iimdepth.synth import shapes
    from iimdepth.synth.camera import make_rig
    from iimdepth.synth.render import cast, render_view
    from iimdepth.synth.scenes import SceneBuilder

    rig = make_rig(64, 64, 7, 7, (-3.0, 3.0))
    b = SceneBuilder(rig, np.random.default_rng(0), (-3.0, 3.0), 2)
    b.ambient = 1.0  # unshaded: the colours below are exact
    blue, red = np.array([0.1, 0.2, 0.9], np.float32), np.array([0.9, 0.1, 0.1], np.float32)
    far_d, near_d, r = -2.0, 2.5, 10.0

    def solid(col):
        return lambda h, w: np.broadcast_to(col, (h, w, 3)).copy()

    x0, y0, *_ = b._grid(b.frame)
    b.plane("far", b.frame, far_d, albedo=solid(blue)(*x0.shape))
    bb = (32 - r - 2, 32 + r + 2, 32 - r - 2, 32 + r + 2)
    x0, y0, *_ = b._grid(bb)
    b.plane("near", bb, near_d, sdf=shapes.disk(32, 32, r), albedo=solid(red)(*x0.shape))
    # build order must not matter: put the near object first
    surfaces = b.surfaces[::-1]
    for _, _, dv, du in rig.offsets():
        img = render_view(surfaces, rig, du, dv, supersample=2)
        cy, cx = 32 - near_d * dv, 32 - near_d * du  # where the disk centre appears in this view
        np.testing.assert_allclose(img[int(round(cy)), int(round(cx))], red, atol=1e-5)
        # a pixel just outside the disk's image shows the far plane
        np.testing.assert_allclose(img[int(round(cy)), int(round(cx + r + 3))], blue, atol=1e-5)
        d, ids = cast(surfaces, np.array([[cx]], np.float32), np.array([[cy]], np.float32), du, dv, with_ids=True)
        assert surfaces[ids[0, 0]].name == "near" and abs(d[0, 0] - near_d) < 1e-5
    # (38, 38) lies on the disk in the centre view but is disoccluded (far plane) in the corner view
    assert np.allclose(render_view(surfaces, rig, 0, 0)[38, 38], red, atol=1e-5)
    assert np.allclose(render_view(surfaces, rig, 3, 3)[38, 38], blue, atol=1e-5)


def test_visible_mask_marks_occluded_background():
    from iimdepth.synth.compose import build_scene, visibility
    from iimdepth.synth.render import cast

    rig, b = build_scene(5, (64, 64), (5, 5), (-3.0, 3.0), "benchmark", 2)
    yy, xx = np.mgrid[0:64, 0:64].astype(np.float32)
    d = cast(b.surfaces, xx, yy, 0, 0)
    vis = visibility(b.surfaces, rig, d)
    # pixels far from any depth edge are visible; occluded ones sit next to a nearer neighbour
    edges = ndimage.maximum_filter(d, size=2 * 3 * 2 + 1) - d
    assert vis[edges < 1e-3].all()
    assert not vis.all()


def test_deterministic_per_seed():
    a = generate(3, size=40, views=3)
    b = generate(3, size=40, views=3)
    c = generate(4, size=40, views=3)
    np.testing.assert_array_equal(a.views, b.views)
    np.testing.assert_array_equal(a.disparity, b.disparity)
    assert a.meta["scene"] == b.meta["scene"]
    assert not np.array_equal(a.disparity, c.disparity)


def test_params_match_depth_and_write_hci(tmp_path, small_lf):
    from iimdepth.io.hci import read_hci, write_hci

    lf = small_lf
    p = lf.meta["params"]
    f_px = p["intrinsics"]["focal_length_mm"] / p["intrinsics"]["sensor_size_mm"] * lf.size[1]
    b_m = p["extrinsics"]["baseline_mm"] / 1000.0
    d = b_m * f_px * (1.0 / lf.depth.astype(np.float64) - 1.0 / p["extrinsics"]["focus_distance_m"])
    np.testing.assert_allclose(d, lf.disparity, atol=2e-4)
    out = write_hci(lf, tmp_path / "scene")
    back = read_hci(out)
    np.testing.assert_array_equal(back.disparity, lf.disparity)
    assert back.grid == (7, 7) and np.abs(back.views - lf.views).max() <= 0.5 / 255 + 1e-6
    # the GT depth keeps its unit, so that run scores it (it was read without one and never scored)
    assert back.meta["depth_unit"] == "m"
    np.testing.assert_array_equal(back.depth, lf.depth)


def test_a_synthetic_scene_gets_its_depth_scored(tmp_path, small_lf):
    from iimdepth.io.hci import write_hci
    from iimdepth.pipeline import RunSettings, run

    scene = write_hci(small_lf, tmp_path / "scene")
    m = run(scene, tmp_path / "out", RunSettings(method="cost-volume", n_views=7, wmf=False,
                                                           progress=False)).metrics
    assert 0 < m["ground_truth"]["depth_mae_m"] < 1.0
    # a cfg and folder that say nothing of the unit: the depth stays unscored rather than compared in m
    cfg = (scene / "parameters.cfg").read_text().replace("depth_unit = m", "")
    (scene / "parameters.cfg").write_text(cfg)
    from iimdepth.io.hci import read_hci

    assert "depth_unit" not in read_hci(scene).meta


@pytest.mark.parametrize(
    "kwargs, word",
    [
        ({"seed": -1}, "seed"),
        ({"seed": 1.5}, "seed"),
        ({"seed": 0, "size": 8}, "size"),
        ({"seed": 0, "size": "big"}, "size"),
        ({"seed": 0, "views": 4}, "views"),
        ({"seed": 0, "views": (3, 4)}, "views"),
        ({"seed": 0, "disparity_range": (2, 1)}, "disparity_range"),
        ({"seed": 0, "disparity_range": "x"}, "disparity_range"),
        ({"seed": 0, "family": "nope"}, "family"),
        ({"seed": 0, "noise_sigma": -0.1}, "noise_sigma"),
        ({"seed": 0, "supersample": 0}, "supersample"),
    ],
)
def test_bad_arguments(kwargs, word):
    seed = kwargs.pop("seed")
    with pytest.raises(InputError, match=word):
        generate(seed, **kwargs)


# -- specimen family -----------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["gear", "chip", "seed_pod"])
def test_specimen_gt_warps_and_depth_range_is_narrow(kind):
    # find a seed of this kind quickly (the kind is drawn first from the scene rng)
    seed = next(s for s in range(50) if _specimen_kind(s) == kind)
    lf = generate(seed, size=96, views=5, family="specimen", noise_sigma=0.003)
    assert lf.meta["scene"]["surfaces"][0]["specimen"] == kind
    mask = _mask(lf)
    err = photometric_error(lf, mask=mask, border=6)
    wrong = photometric_error(lf, sign=-1.0, mask=mask, border=6)
    assert err < 1.13 * 0.003 + 0.006, err
    assert wrong > 1.5 * err, (err, wrong)
    z = lf.depth
    assert (z.max() - z.min()) / z.mean() < 0.15  # a few per cent of the working distance
    assert lf.disparity.max() - lf.disparity.min() > 2.0  # but most of the disparity range


def _specimen_kind(seed):
    from iimdepth.synth.compose import build_scene

    _, b = build_scene(seed, (32, 32), (3, 3), (-3.0, 3.0), "specimen", 1)
    return next(i["specimen"] for i in b.items if "specimen" in i)


def test_height_field_rays_converge():
    """Newton's solve on a height field meets the surface in the corner views."""
    from iimdepth.synth.compose import build_scene
    from iimdepth.synth.render import HeightSurface

    seed = next(s for s in range(50) if _specimen_kind(s) == "seed_pod")
    rig, b = build_scene(seed, (96, 96), (9, 9), (-3.0, 3.0), "specimen", 2)
    hs = [s for s in b.surfaces if isinstance(s, HeightSurface)]
    assert hs
    for s in hs:
        for du, dv in [(4, 4), (-4, 0), (0, -4), (-4, 4)]:
            x0, x1, y0, y1 = s.view_bbox(du, dv)
            yy, xx = np.mgrid[int(y0) : int(y1) + 1, int(x0) : int(x1) + 1].astype(np.float32)
            d, a = s.solve(xx, yy, du, dv)
            f = s.field_.sample(xx + d * du, yy + d * dv)
            res = np.abs(f[..., 0] - d)[a >= 0.5]
            assert res.size > 0 and res.max() < 1e-3  # the surface is met in every corner view (none skipped)


def test_noise_is_separable_and_deterministic():
    from iimdepth.synth import add_sensor_noise, noise_level

    clean = generate(2, size=32, views=3, noise_sigma=0.0)
    noisy = generate(2, size=32, views=3)
    sigma = noise_level(2)
    assert 0.002 <= sigma <= 0.012 and noisy.meta["scene"]["noise_sigma"] == sigma
    np.testing.assert_array_equal(add_sensor_noise(clean.views, sigma, 2), noisy.views)
    resid = (noisy.views - clean.views)[(clean.views > 0.05) & (clean.views < 0.95)]
    assert 0.3 * sigma < resid.std() < 1.2 * sigma


def _disk_scene(scale, r=10.3, centre=(32.4, 31.7)):
    from iimdepth.synth import shapes
    from iimdepth.synth.camera import make_rig
    from iimdepth.synth.scenes import SceneBuilder

    rig = make_rig(64, 64, 5, 5, (-3.0, 3.0))
    b = SceneBuilder(rig, np.random.default_rng(0), (-3.0, 3.0), scale)
    b.ambient = 1.0  # unshaded: flat colours
    x0, _, *_ = b._grid(b.frame)
    b.plane("far", b.frame, -2.0, albedo=np.zeros(x0.shape + (3,), np.float32))
    cx, cy = centre
    bb = (cx - r - 2, cx + r + 2, cy - r - 2, cy + r + 2)
    x0, _, *_ = b._grid(bb)
    b.plane("near", bb, 1.5, sdf=shapes.disk(cx, cy, r), albedo=np.ones(x0.shape + (3,), np.float32))
    return rig, b.surfaces


def test_supersampling_antialiases_edges():
    from iimdepth.synth.render import render_view

    r = 10.3
    levels = {}
    for ss in (1, 4):
        rig, surfaces = _disk_scene(ss, r)
        img = render_view(surfaces, rig, 2, -1, supersample=ss)[..., 0]
        partial = (img > 0.01) & (img < 0.99)
        levels[ss] = (partial.sum(), img.sum())
    assert levels[1][0] == 0  # point sampling: every pixel is all disk or all background
    assert levels[4][0] > 2 * np.pi * r * 0.5  # the outline's pixels are mixed
    assert abs(levels[4][1] - np.pi * r * r) < 0.01 * np.pi * r * r  # coverage integrates the area


def test_photo_textures_ship_with_scikit_image():
    from iimdepth.synth.textures import PHOTOS, available_photos

    assert len(available_photos()) >= len(PHOTOS) - 2
    from iimdepth.synth.textures import photo

    t = photo(np.random.default_rng(0), 50, 70, 2.0)
    assert t.shape == (50, 70, 3) and t.dtype == np.float32 and t.std() > 0.01


# -- CLI -------------------------------------------------------------------------------------------

def _cli(args):
    from click.testing import CliRunner

    from iimdepth.cli import cli

    return CliRunner().invoke(cli, args)


def test_cli_writes_hci_folders(tmp_path):
    from iimdepth.io.hci import read_hci

    r = _cli(["synth", str(tmp_path / "out"), "--scenes", "2", "--seed", "3", "--size", "32", "--views", "3",
              "--family", "mixed"])
    assert r.exit_code == 0, r.output
    a = tmp_path / "out" / "benchmark_000003"
    b = tmp_path / "out" / "specimen_000004"
    for folder in (a, b):
        for f in ("parameters.cfg", "gt_disp_lowres.pfm", "scene.json", "contact_sheet.png", "mask_visible.png"):
            assert (folder / f).is_file(), f
    lf = read_hci(a)
    ref = generate(3, size=32, views=3)
    np.testing.assert_array_equal(lf.disparity, ref.disparity)
    assert np.abs(lf.views - ref.views).max() <= 0.5 / 255 + 1e-6
    # existing folders are refused, nothing overwritten
    r = _cli(["synth", str(tmp_path / "out"), "--seed", "3", "--size", "32", "--views", "3"])
    assert r.exit_code == 2 and "already exists" in r.output


def test_cli_eia(tmp_path):
    pytest.importorskip("iimdepth.iim.simulate")
    from iimdepth.io.capture import read_capture

    r = _cli(["synth", str(tmp_path), "--size", "24", "--views", "5", "--eia", "--eia-jitter"])
    assert r.exit_code == 0, r.output
    cap = read_capture(tmp_path / "benchmark_000000_eia")
    assert cap.white is not None and cap.dark is not None
    assert cap.shape[0] > 24 * 5 and cap.shape[1] > 24 * 5  # non-integer pitch > views
    # the capture carries the scene's ground truth (one value per lens), so run/evaluate score it
    from iimdepth.io.hci import read_hci

    assert cap.disparity is not None
    np.testing.assert_array_equal(cap.disparity, read_hci(tmp_path / "benchmark_000000").disparity)


@pytest.mark.parametrize("args, word", [
    (["--scenes", "0"], "--scenes"),
    (["--seed", "-2"], "--seed"),
    (["--views", "4"], "views"),
    (["--size", "4"], "size"),
    (["--disparity-range", "2", "1"], "disparity_range"),
    (["--noise", "2"], "--noise"),
    (["--eia-jitter"], "--eia"),
])
def test_cli_bad_arguments(tmp_path, args, word):
    r = _cli(["synth", str(tmp_path / "o"), "--size", "32", "--views", "3"] + args)
    assert r.exit_code == 2 and word in r.output, r.output
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


@pytest.mark.parametrize("family", ["benchmark", "specimen"])
def test_many_seeds_small_and_wide_grids(family):
    """Every seed renders on small views and wide grids (slopes are limited to what the grid allows)."""
    for seed in range(6):
        lf = generate(seed, size=24, views=11 if seed % 2 else 3, family=family, supersample=1, noise_sigma=0.0)
        assert np.isfinite(lf.views).all() and np.isfinite(lf.disparity).all()
        assert lf.disparity.min() >= -3.0 - 1e-4 and lf.disparity.max() <= 3.0 + 1e-4


def test_contact_sheet_and_gallery():
    from iimdepth.synth.contact import contact_sheet, gallery

    lf = generate(0, size=40, views=3, noise_sigma=0.0)
    sheet = contact_sheet(lf, max_side=20, gap=2)
    assert sheet.shape == (20, 4 * 20 + 3 * 2, 3) and sheet.dtype == np.float32
    np.testing.assert_allclose(sheet[:, 22:42], _down(lf.centre_view, 20), atol=1e-5)
    g = gallery([lf, lf], max_side=20, gap=2, captions=["a", "b"])
    assert g.shape == (2 * (16 + 20) + 2, 3 * 20 + 2 * 2, 3) and 0 <= g.min() and g.max() <= 1
    with pytest.raises(InputError, match="GT"):
        contact_sheet(type(lf)(views=lf.views))


def _down(img, side):
    import cv2

    return cv2.resize(img, (side, side), interpolation=cv2.INTER_AREA)


def test_quiet_hides_the_progress_bars_of_every_command_that_draws_them(tmp_path):
    """--quiet is one option (iimdepth.commands.quiet_option) on every command with bars; synth with two
    scenes draws its bar (tqdm writes it even off a terminal when enabled) unless --quiet, and decode's too."""
    from click.testing import CliRunner

    from iimdepth.cli import cli

    for name in ("run", "predict", "evaluate", "decode", "synth", "train"):
        r = CliRunner().invoke(cli, [name, "--help"])
        assert "--quiet" in r.output, name
    loud = _cli(["synth", str(tmp_path / "a"), "--scenes", "2", "--size", "24", "--views", "3", "--eia"])
    quiet = _cli(["synth", str(tmp_path / "b"), "--scenes", "2", "--size", "24", "--views", "3", "--eia", "--quiet"])
    assert loud.exit_code == quiet.exit_code == 0, loud.output + quiet.output
    assert "synth:" in loud.stderr and "synth:" not in quiet.stderr and quiet.stdout.count("wrote") == 4
    from iimdepth.errors import InputWarning

    with pytest.warns(InputWarning, match="no star of 9 views fits the 3x3 usable views"):  # 3 views: said
        loud = _cli(["decode", str(tmp_path / "a" / "benchmark_000000_eia"), "--out", str(tmp_path / "d1")])
        quiet = _cli(["decode", str(tmp_path / "a" / "benchmark_000000_eia"), "--out", str(tmp_path / "d2"),
                      "--quiet"])
    assert loud.exit_code == quiet.exit_code == 0, loud.output + quiet.output
    assert "lens row" in loud.stderr and "lens row" not in quiet.stderr and "lattice:" in quiet.stderr
