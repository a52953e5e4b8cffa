"""The occlusion-aware all-view sweep (`occlusion-cv`), the Gauss-Newton refinement and star-only folders."""

from __future__ import annotations

import subprocess
import sys

import cv2
import numpy as np
import pytest

from iimdepth.classical import shift_image
from iimdepth.classical.occlusion import OcclusionCostVolume, grid_views, half_grid_masks
from iimdepth.classical.subpixel import gauss_newton
from iimdepth.errors import InputError
from iimdepth.io.hci import read_hci, star_cams, write_hci
from iimdepth.lightfield import LightField
from iimdepth.methods import get_method


def _texture(rng, h, w, blur=1.5):
    t = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), blur)
    return (t - t.min()) / (t.max() - t.min())


def _edge_scene(rng, *, n=9, h=48, w=48, d_bg=-1.0, d_fg=1.5, pad=30, bg_contrast=1.0):
    """A textured background plane and, on the right half, a nearer plane in front of it (a vertical
    occluding edge at x = w/2); nearest wins in every view. ``bg_contrast`` < 1: a fainter background,
    on which the occluder's texture in the views that do not see a background pixel weighs most."""
    c = n // 2
    bg = 0.5 + bg_contrast * (_texture(rng, h + 2 * pad, w + 2 * pad) - 0.5)
    fg = _texture(rng, h + 2 * pad, w + 2 * pad)
    half = np.zeros((h + 2 * pad, w + 2 * pad), np.float32)
    half[:, pad + w // 2:] = 1.0
    views = np.zeros((n, n, h, w, 1), np.float32)
    for v in range(n):
        for u in range(n):
            b = shift_image(bg, d_bg * (v - c), d_bg * (u - c))
            f = shift_image(fg, d_fg * (v - c), d_fg * (u - c))
            m = shift_image(half, d_fg * (v - c), d_fg * (u - c)) > 0.5
            views[v, u, :, :, 0] = np.where(m, f, b)[pad:pad + h, pad:pad + w]
    gt = np.full((h, w), d_bg, np.float32)
    gt[:, w // 2:] = d_fg
    return LightField(views, disparity=gt)


def _slanted_plane(*, n=9, h=64, w=64, a=0.4, gy=0.01, gx=-0.015, seed=0, pad=40):
    """An exact slanted plane d = a + gy y + gx x: view o shows the centre pixel p at p - d(p) o, so view
    o at q samples the texture at p = (I - o g^T)^-1 (q + a o)."""
    rng = np.random.default_rng(seed)
    tex = _texture(rng, h + 2 * pad, w + 2 * pad)
    c = n // 2
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    g = np.array([gy, gx])
    views = np.zeros((n, n, h, w, 1), np.float32)
    for v in range(n):
        for u in range(n):
            o = np.array([v - c, u - c], float)
            p = (np.stack([yy, xx], -1) + a * o) @ np.linalg.inv(np.eye(2) - np.outer(o, g)).T
            views[v, u, :, :, 0] = cv2.remap(tex, (p[..., 1] + pad).astype(np.float32),
                                             (p[..., 0] + pad).astype(np.float32), cv2.INTER_CUBIC)
    return LightField(views, disparity=(a + gy * yy + gx * xx).astype(np.float32))


def test_half_grids_cover_each_side():
    lf = LightField(np.zeros((9, 9, 4, 4, 1), np.float32))
    off, _ = grid_views(lf, 9, 1)
    masks = half_grid_masks(off)
    assert off.shape == (80, 2) and masks.shape == (8, 80)
    assert (masks.sum(axis=1) == 44).all()  # 36 views on one side plus the 8 on the line
    left = masks[0]  # du >= 0 side of the vertical line ... and its complement
    assert set(map(tuple, off[left & ~masks[1]])) == {(dv, du) for dv, du in map(tuple, off) if du > 0}


def test_occlusion_aware_cost_on_an_edge(rng):
    lf = _edge_scene(rng, bg_contrast=0.3)
    gt = lf.disparity
    near = np.zeros(gt.shape, bool)
    near[8:-8, 24 - 4:24] = True  # the background within 4 px of the occluding edge: hidden in some views
    far = np.zeros(gt.shape, bool)
    far[8:-8, 8:16] = far[8:-8, 32:40] = True
    bad = {}
    cost_only = dict(sgm_p2=0, fill_confidence=0, residual_labels=0, refine_iterations=0, progress=False)
    for half in (True, False):  # the plain winner of the cost volume: what the cost alone gets right
        d = OcclusionCostVolume(half_grids=half, **cost_only).estimate(lf)
        bad[half] = float(np.mean(np.abs(d - gt)[near] > 0.07))
        assert np.mean(np.abs(d - gt)[far] > 0.07) < 0.02
    # every view averaged, the occluder's texture pulls the faint background near the edge to its depth
    assert bad[True] < 0.08 and bad[False] > bad[True] + 0.12, bad
    d = OcclusionCostVolume(progress=False).estimate(lf)  # the whole method keeps it
    assert np.mean(np.abs(d - gt)[near] > 0.07) < 0.05


def test_gauss_newton_converges_on_a_slanted_plane():
    lf = _slanted_plane()
    gt = lf.disparity
    off, idx = grid_views(lf, 9, 1)
    views = np.stack([lf.views[v, u, :, :, 0] for v, u in idx])
    inner = (slice(12, -12), slice(12, -12))
    for start in (gt + 0.06, gt - 0.04 + 0.02 * np.sin(np.arange(64) / 5.0)[None, :]):
        d = gauss_newton(views, off, lf.centre_view[..., 0], start.astype(np.float32), iterations=4, radius=2)
        err = np.abs(d - gt)[inner]
        assert err.max() < 0.01, err.max()
    # the whole method (sweep, parabola, refinement) also gets there
    d = OcclusionCostVolume(refine_iterations=3, refine_radius=2, progress=False).estimate(lf)
    assert np.abs(d - gt)[inner].mean() < 0.01


def test_confidence(rng):
    lf = _edge_scene(rng)
    flat = lf.views.copy()
    flat[:, :, :, :24] = 0.5  # the left half textureless
    d, conf = OcclusionCostVolume(refine_iterations=0, progress=False).estimate_with_confidence(lf.with_views(flat))
    assert conf.dtype == np.float32 and conf.min() >= 0 and conf.max() <= 1
    assert np.median(conf[8:-8, 30:40]) > 0.5 > np.median(conf[8:-8, 4:16])


def _star_only(tmp_path, rng, size=32):
    lf = _edge_scene(rng, h=size, w=size)
    lf = LightField(np.repeat(lf.views, 3, axis=-1), disparity=lf.disparity)
    folder = write_hci(lf, tmp_path / "star", params={"intrinsics": {"focal_length_mm": 100.0, "sensor_size_mm": 35.0},
                                                        "extrinsics": {"baseline_mm": 60.0, "focus_distance_m": 6.9}})
    (folder / "gt_disp_lowres.pfm").unlink()
    keep = star_cams(9, 9)
    for i in range(81):
        if i not in keep:
            (folder / f"input_Cam{i:03d}.png").unlink()
    return folder, lf


def test_star_only_folder(tmp_path, rng):
    folder, full = _star_only(tmp_path, rng)
    assert len(star_cams(9, 9)) == 33
    lf = read_hci(folder)
    assert lf.grid == (9, 9) and lf.views_present.sum() == 33
    assert np.isfinite(lf.star(9, 1).views).all() and np.isnan(lf.views[0, 1]).all()
    for name in ("cost-volume", "occlusion-cv"):  # the star (or the views present) is all they read
        d = get_method(name, **({"progress": False} if name == "occlusion-cv" else {})).estimate(lf)
        assert np.isfinite(d).all() and np.median(np.abs(d - full.disparity)[4:-4, 4:-4]) < 0.05
    from iimdepth.warp import photometric_error

    with pytest.raises(InputError, match="needs the full 9x9 view grid.*33 views"):
        photometric_error(lf, full.disparity)
    # a folder that is neither complete nor a star is still refused
    (folder / "input_Cam040.png").rename(tmp_path / "centre.png")
    with pytest.raises(InputError, match="views missing"):
        read_hci(folder)


def test_info_counts_the_views_beyond_the_star(tmp_path, rng):
    from click.testing import CliRunner

    from iimdepth.cli import cli

    lf = _edge_scene(rng, h=24, w=24)
    folder = write_hci(LightField(np.repeat(lf.views, 3, axis=-1), disparity=lf.disparity), tmp_path / "s",
                       params={"intrinsics": {"focal_length_mm": 100.0, "sensor_size_mm": 35.0},
                               "extrinsics": {"baseline_mm": 60.0, "focus_distance_m": 6.9}})
    (folder / "input_Cam001.png").unlink()  # not a star view: 80 of 81 left
    r = CliRunner().invoke(cli, ["info", str(folder)])
    assert r.exit_code == 0 and "views present: 80 of 81, the star and 47 more" in r.output, r.output


def test_test_time_augmentation_reads_only_the_star_of_a_star_only_folder(tmp_path, rng):
    """The network's 8 turned passes on a star-only folder give what they give on the full grid (the star
    is all they read; the turned light fields carry the map of present views: this raised before)."""
    import torch

    from iimdepth.models.inference import CNNMethod
    from iimdepth.models.paper import CNN3D2D

    folder, _ = _star_only(tmp_path, rng, size=24)
    star_only = read_hci(folder)
    full = LightField(np.where(np.isnan(star_only.views), 0.5, star_only.views).astype(np.float32))
    torch.manual_seed(0)
    net = CNNMethod(name=None, model=CNN3D2D(width=0.125).eval(), precision="fp32", device="cpu", tta=True)
    assert np.allclose(net.estimate(star_only), net.estimate(full), atol=1e-6)


@pytest.mark.slow
def test_star_only_folder_cli(tmp_path, rng):
    folder, _ = _star_only(tmp_path, rng)
    run = lambda *a: subprocess.run([sys.executable, "-m", "iimdepth", *a], capture_output=True, text=True)  # noqa: E731
    info = run("info", str(folder))
    assert info.returncode == 0 and "views present: 33 of 81" in info.stdout, info.stderr
    ev = run("evaluate", str(folder), "--methods", "occlusion-cv,cost-volume", "--no-wmf", "--out", str(tmp_path / "ev"))
    assert ev.returncode == 0, ev.stderr
    assert (tmp_path / "ev" / "results.csv").read_text().count("star") >= 2
    pr = run("predict", str(folder), "--out", str(tmp_path / "pr"))
    assert pr.returncode == 0, pr.stderr
    rn = run("run", str(folder), "--out", str(tmp_path / "rn"))  # the default method reads the star
    assert rn.returncode == 0, rn.stderr
    assert (tmp_path / "rn" / "metrics.json").is_file()
