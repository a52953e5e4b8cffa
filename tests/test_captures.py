"""Simulated captures with real capture traits (`iimdepth.synth.captures`), the forward model's lens and
white-frame traits (`iimdepth.iim.simulate`), the fluorescent family, captures that carry their ground
truth, and `evaluate` on captures through the stages of `run`."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import warnings
from dataclasses import replace

import numpy as np
import pytest

from iimdepth.errors import InputError
from iimdepth.iim.decode import decode
from iimdepth.iim.simulate import simulate_capture
from iimdepth.io.capture import Capture, read_capture, write_capture
from iimdepth.lightfield import LightField
from iimdepth.synth.captures import REAL_TRAITS, CaptureTraits, draw_traits, simulate_real_capture

SEEDS = range(9200, 9220)


def _flat_lf(n: int, size: int = 16, level: float = 0.5) -> LightField:
    return LightField(np.full((n, n, size, size, 1), level, np.float32))


def _decode(cap):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # dim low-light frames
        return decode(cap)


def _small_traits(family: str = "specimen", seed: int = 9203) -> CaptureTraits:
    """The traits of `seed` on a small scene (48 x 52 views, 15 views per lens, 9 usable): fast tests."""
    t = draw_traits(seed, family)
    sim = dict(t.simulate, pitch=(15.4, 15.6), aperture=math.sqrt(2) * 9 / 15)
    return replace(t, size=(48, 52), views_per_lens=15, usable_views=9, simulate=sim)


# -- drawn traits -------------------------------------------------------------------------------------------

def test_drawn_traits_lie_in_the_real_ranges():
    for seed in SEEDS:
        t = draw_traits(seed)
        n, m = t.views_per_lens, t.usable_views
        px, py = t.simulate["pitch"]
        assert 15 <= px < 28 and 15 <= py < 28
        assert math.floor(px) == math.floor(py) == n and n % 2 == 1  # odd: a centre view
        assert 9 <= m <= 17 and m % 2 == 1 and m <= n / math.sqrt(2)
        assert all(70 <= s <= 130 for s in t.size)
        assert -1 <= t.simulate["rotation_deg"] <= 1
        assert all(0 <= o <= 1 for o in t.simulate["offset"])
        lo, hi = REAL_TRAITS["exposure"]
        assert lo <= t.simulate["exposure"] <= hi < t.simulate["white_exposure"]  # dim specimen, bright slide
        assert t.simulate["flat_residual"] > 0 and t.simulate["psf_sigma"] > 0
        assert 0.05 <= t.simulate["aperture_edge"] <= 0.16
        assert -1 <= t.disparity_range[0] < 0 < t.disparity_range[1] <= 1
        assert t.family == ("fluorescent", "specimen")[seed % 2]


def test_drawn_traits_are_fixed_by_the_seed():
    assert draw_traits(9200) == draw_traits(9200)
    assert draw_traits(9200) != draw_traits(9201)
    assert draw_traits(9200).family == "fluorescent" and draw_traits(9200, "specimen").family == "specimen"
    with pytest.raises(InputError, match="family"):
        draw_traits(1, "photos")
    with pytest.raises(InputError, match="seed"):
        draw_traits(-1)


def test_the_lens_image_leaves_the_drawn_number_of_usable_views():
    for seed in (9200, 9201, 9202, 9206):
        t = draw_traits(seed)
        lf = _decode(simulate_capture(_flat_lf(t.views_per_lens), **t.simulate))
        assert lf.meta["views_per_lens"] == [t.views_per_lens] * 2
        assert lf.meta["roi_views"] == t.usable_views
        levels = lf.meta["view_levels"]
        assert levels[0, 0] < 0.05  # the corner views lie outside the lens image
    with pytest.raises(InputError, match="aperture_edge"):
        simulate_capture(_flat_lf(9), aperture=1.0, aperture_edge=0.0)


# -- the forward model's traits --------------------------------------------------------------------------

def _noise_free(**kw):
    return dict(shot_noise=None, read_noise=0.0, dark_level=0.0, field_vignetting=0.0, **kw)


def test_shot_noise_variance_follows_the_mean():
    full_well = 2000.0
    stats = []
    for level in (0.2, 0.8):
        cap = simulate_capture(_flat_lf(9, 24, level), shot_noise=full_well, read_noise=0.0, dark_level=0.0,
                               vignetting=0.0, field_vignetting=0.0, exposure=1.0, margin=0, seed=3)
        e = cap.eia[4:-4, 4:-4]  # inside the lattice
        stats.append((float(e.mean()), float(e.var())))
    gain = 65535.0 / full_well  # DN per electron
    for mean, var in stats:
        assert var == pytest.approx(mean * gain, rel=0.1)  # Poisson: variance = mean (in electrons)
    assert stats[1][1] / stats[0][1] == pytest.approx(4.0, rel=0.15)


def test_the_lens_blur_mixes_neighbouring_views_symmetrically():
    views = np.zeros((9, 9, 12, 12, 1), np.float32)
    views[4, 4] = 1.0
    def decoded(**kw):
        cap = simulate_capture(LightField(views), **_noise_free(vignetting=0.0, **kw), seed=0)
        return decode(cap, lattice=cap.meta["lattice"], normalize=None)  # a white frame without lens structure

    sharp, blurred = decoded(), decoded(psf_sigma=0.8)
    assert sharp.views[4, 5].mean() < 1e-3 and sharp.views[4, 4].mean() > 0.99
    left, right, up = (float(blurred.views[4, 3].mean()), float(blurred.views[4, 5].mean()),
                       float(blurred.views[3, 4].mean()))
    assert left > 0.05 and right == pytest.approx(left, rel=0.05) and up == pytest.approx(left, rel=0.05)
    assert float(blurred.views[4, 4].mean()) < float(sharp.views[4, 4].mean())
    with pytest.raises(InputError, match="psf_sigma"):
        simulate_capture(LightField(views), psf_sigma=-1)


def test_the_flat_field_residual_changes_only_the_white_frame():
    lf = _flat_lf(9, 20)
    exact = simulate_capture(lf, **_noise_free(vignetting=0.5), seed=1)
    off = simulate_capture(lf, **_noise_free(vignetting=0.5, flat_residual=0.03), seed=1)
    np.testing.assert_array_equal(exact.eia, off.eia)
    inside = exact.white > 0.5 * exact.white.max()
    ratio = off.white[inside] / exact.white[inside]
    assert float(ratio.std()) == pytest.approx(0.03, rel=0.35)
    # decoded with it, the flat field leaves the residual in the views: a per-lens pattern, not flat
    lattice = exact.meta["lattice"]
    views = decode(off, lattice=lattice, normalize=None).views[4, 4, ..., 0]
    assert float(views.std() / views.mean()) > 0.01
    assert float(decode(exact, lattice=lattice, normalize=None).views[4, 4, ..., 0].std()) < 1e-3
    with pytest.raises(InputError, match="flat_residual"):
        simulate_capture(lf, flat_residual=0.7)


def test_low_light_exposure_and_a_brighter_white_frame():
    cap = simulate_capture(_flat_lf(9, 16, 1.0), **_noise_free(vignetting=0.0), exposure=0.1, white_exposure=0.8,
                           seed=0)
    assert float(cap.white.max()) == pytest.approx(8 * float(cap.eia.max()), rel=0.02)
    assert cap.meta["sensor"]["white_exposure"] == 0.8
    with pytest.raises(InputError, match="white_exposure"):
        simulate_capture(_flat_lf(9), white_exposure=1.5)


# -- the fluorescent family ----------------------------------------------------------------------------

def test_fluorescent_scenes_are_dark_translucent_and_have_gt_on_the_structures_only():
    from iimdepth.pipeline import signal_mask
    from iimdepth.synth import generate

    lf = generate(9200, size=64, views=5, family="fluorescent", disparity_range=(-0.8, 0.8), noise_sigma=0.0)
    grey = lf.centre_view.mean(axis=2)
    assert signal_mask(grey, None)[2]  # the pipeline's dark-field rule holds
    assert float(np.median(grey)) < 0.1
    gt = lf.disparity
    finite = np.isfinite(gt)
    assert 0.03 < finite.mean() < 0.8
    assert float(np.median(grey[~finite])) < float(np.median(grey[finite])) / 3  # no GT on the dark glow
    assert (lf.meta["visible"] <= finite).all()
    assert -0.8 <= np.nanmin(gt) and np.nanmax(gt) <= 0.8


def test_additive_rendering_adds_overlapping_emitters_and_gt_follows_the_brighter():
    from iimdepth.synth import shapes
    from iimdepth.synth.camera import make_rig
    from iimdepth.synth.render import dominant, render_view
    from iimdepth.synth.scenes import SceneBuilder

    rig = make_rig(24, 24, 3, 3, (-1.0, 1.0), focus_distance_m=0.1, depth_spread=25.0)
    b = SceneBuilder(rig, np.random.default_rng(0), (-1.0, 1.0), 1)
    b.emissive = True

    def level(v):
        return lambda rng, h, w, s: np.full((h, w, 3), v, np.float32)

    b.plane("far", b.frame, -0.5, material=level(0.2))
    b.plane("near", (4, 12, 4, 12), 0.5, sdf=shapes.disk(8, 8, 3.5), material=level(0.3))
    img = render_view(b.surfaces, rig, 0.0, 0.0, supersample=1, composite="additive")
    assert img[8, 8, 0] == pytest.approx(0.5, abs=1e-5) and img[20, 20, 0] == pytest.approx(0.2, abs=1e-5)
    nearest = render_view(b.surfaces, rig, 0.0, 0.0, supersample=1)
    assert nearest[8, 8, 0] == pytest.approx(0.3, abs=1e-5)
    yy, xx = np.mgrid[0:24, 0:24].astype(np.float32)
    d, ids, share = dominant(b.surfaces, xx, yy)
    assert d[8, 8] == pytest.approx(0.5) and share[8, 8] == pytest.approx(0.6)
    assert d[20, 20] == pytest.approx(-0.5) and share[20, 20] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="composite"):
        render_view(b.surfaces, rig, 0.0, 0.0, composite="max")


# -- captures with their ground truth -------------------------------------------------------------------

def test_capture_ground_truth_round_trip_and_decode(tmp_path):
    gt = np.linspace(-0.5, 0.5, 12 * 12, dtype=np.float32).reshape(12, 12)
    gt[0, 0] = np.nan
    cap = simulate_capture(_flat_lf(9, 12), seed=0)
    folder = write_capture(replace(cap, disparity=gt), tmp_path / "cap")
    assert json.loads((folder / "capture.json").read_text())["gt_disparity"] == "gt_disp_lowres.pfm"
    back = read_capture(folder)
    np.testing.assert_array_equal(back.disparity, gt)
    np.testing.assert_array_equal(_decode(back).disparity, gt)
    with pytest.raises(InputError, match="ground truth is 5x5"):
        _decode(replace(cap, disparity=np.zeros((5, 5), np.float32)))
    with pytest.raises(InputError, match="2-D float map"):
        Capture(eia=cap.eia, disparity=np.zeros((3, 3), np.int32))
    from iimdepth.commands.info import _describe_capture

    assert any(line.startswith("ground truth: decoded centre view, 12 x 12") for line in _describe_capture(folder))
    (folder / "gt_disp_lowres.pfm").unlink()
    with pytest.raises(InputError, match="which is missing"):
        read_capture(folder)


@pytest.mark.parametrize("family", ["specimen", pytest.param("fluorescent", marks=pytest.mark.slow)])
def test_the_gt_is_the_decoded_centre_views(family, tmp_path):
    """The held-out views warped with the GT match the centre view better than with any disturbed map:
    the GT's scale (px per decoded view step) and sign are the decoded light field's."""
    from iimdepth.consistency import heldout_consistency
    from iimdepth.pipeline import RunSettings, _load_capture

    traits = _small_traits(family, 9200 if family == "fluorescent" else 9203)
    # the geometry of the drawn traits (pitch, rotation, offset, lens image, blur), a bright exact exposure
    traits = replace(traits, simulate=dict(traits.simulate, exposure=0.8, flat_residual=0.0))
    cap, _ = simulate_real_capture(traits)
    folder = write_capture(cap, tmp_path / "cap")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        lf = _load_capture(folder, RunSettings(progress=False)).lightfield
    assert lf.grid == (9, 9) and lf.size == (48, 52)
    gt = lf.disparity
    read = np.zeros(lf.grid, bool)
    read[4, 4] = True

    def mae(d):
        return heldout_consistency(lf, d, read, keep_map=False).heldout_views_mae

    best = mae(gt)
    for other in (gt + 0.1, gt - 0.1, gt * 1.3, -gt):
        assert best < mae(other)


# -- the command and evaluate on captures ---------------------------------------------------------------

def test_synth_preset_refuses_what_it_draws(tmp_path):
    for extra, msg in ((["--size", "64"], "--size"), (["--family", "benchmark"], "--family benchmark")):
        r = subprocess.run([sys.executable, "-m", "iimdepth", "synth", str(tmp_path / "o"), "--preset", "real-traits",
                            *extra], capture_output=True, text=True)
        assert r.returncode == 2, r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and msg in lines[0] and "Traceback" not in r.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_synth_preset_writes_a_capture_with_its_gt(tmp_path):
    r = subprocess.run([sys.executable, "-m", "iimdepth", "synth", str(tmp_path), "--preset", "real-traits",
                        "--scenes", "1", "--seed", "9203"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    cap = read_capture(tmp_path / "specimen_009203_eia")
    t = draw_traits(9203)
    assert cap.disparity.shape == t.size and cap.meta["traits"]["usable_views"] == t.usable_views
    assert cap.eia.ndim == 2  # grey, as microscope cameras
    again, _ = simulate_real_capture(t)  # the same on every machine: fixed seeds, no clock, no RNG state
    np.testing.assert_array_equal(np.rint(np.clip(again.eia, 0, 65535)), cap.eia)
    np.testing.assert_array_equal(again.disparity, cap.disparity)


def _evaluate_and_run(src, tmp_path):
    """(evaluate's rows by (method, wmf), run's result, the evaluation) of cost-volume on `src`."""
    from iimdepth.evaluate import evaluate
    from iimdepth.pipeline import RunSettings, run

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ev = evaluate([src], ["cost-volume"], progress=False)
        res = run(src, tmp_path / "run", RunSettings(method="cost-volume", progress=False, render_size=64))
    return {(r.method, r.wmf): r for r in ev.rows}, res, ev


def test_evaluate_runs_decoded_views_as_run_does(tmp_path):
    """The views `iimdepth decode` wrote are the capture's data: evaluate scores them as run does (the
    capture defaults; it used the +-3.5 px and WMF radius of view folders, so the two disagreed)."""
    from click.testing import CliRunner

    from iimdepth.cli import cli

    cap, _ = simulate_real_capture(_small_traits("specimen", 9203))
    folder = write_capture(cap, tmp_path / "cap")
    r = CliRunner().invoke(cli, ["decode", str(folder), "--out", str(tmp_path / "dec")])
    assert r.exit_code == 0, r.output
    rows, res, ev = _evaluate_and_run(tmp_path / "dec" / "views", tmp_path)
    assert ev.settings["scene_kinds"] == {"views": "capture"}
    np.testing.assert_allclose(rows[("cost-volume", False)].disparity, res.disparity_raw, atol=1e-6)
    np.testing.assert_allclose(rows[("cost-volume", True)].disparity, res.disparity, atol=1e-6)
    assert np.abs(res.disparity_raw).max() <= 1.0 + 1e-6  # the capture's +-1 px


def test_evaluate_runs_a_capture_through_the_run_stages(tmp_path):
    from iimdepth.evaluate import evaluate

    cap, _ = simulate_real_capture(_small_traits("specimen", 9203))
    folder = write_capture(cap, tmp_path / "cap")
    rows, res, ev = _evaluate_and_run(folder, tmp_path)
    assert ev.settings["scene_kinds"] == {"cap": "capture"}
    raw, filt = rows[("cost-volume", False)], rows[("cost-volume", True)]
    gt = res.metrics["ground_truth"]
    for key in ("mse_x100", "badpix_0.07", "badpix_0.03"):  # the same numbers as `run` on the capture
        assert raw.metrics[key] == pytest.approx(gt["raw"][key], rel=1e-6)
        assert filt.metrics[key] == pytest.approx(gt["filtered"][key], rel=1e-6)
    assert raw.metrics["mse_x100"] < 10  # the IIM range of run, not the +-3.5 px of view folders
    assert np.abs(raw.disparity).max() <= 1.0 + 1e-6
    assert raw.metrics["heldout_mae"] is not None and rows[("ground truth", False)].metrics["heldout_mae"] is not None
    # captures only: each method is built once, as run builds it for a capture (a network loads once)
    from iimdepth import methods, pipeline

    built = []
    real = methods.get_method
    with warnings.catch_warnings(), pytest.MonkeyPatch.context() as mp:
        warnings.simplefilter("ignore")
        for module in (methods, pipeline):
            mp.setattr(module, "get_method", lambda name, **o: built.append(name) or real(name, **o))
        evaluate([folder], ["cost-volume", "refined-cv"], progress=False, keep_maps=False)
    assert built == ["cost-volume", "refined-cv"]


def test_evaluate_refuses_a_file_that_is_no_capture(tmp_path):
    from iimdepth.evaluate import evaluate

    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(InputError, match="not an image"):
        evaluate([tmp_path / "notes.txt"], ["cost-volume"], progress=False)


def test_a_fluorescent_view_folder_with_nan_gt_writes_and_scores(tmp_path):
    from iimdepth.evaluate import evaluate, write_results
    from iimdepth.io.hci import read_hci

    r = subprocess.run([sys.executable, "-m", "iimdepth", "synth", str(tmp_path / "s"), "--family", "fluorescent",
                        "--size", "48", "--views", "9", "--seed", "9200", "--disparity-range", "-1", "1"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    folder = tmp_path / "s" / "fluorescent_009200"
    lf = read_hci(folder)
    assert np.isnan(lf.disparity).any() and np.isfinite(lf.disparity).any()
    ev = evaluate([folder], ["cost-volume"], border=4, progress=False)
    row = next(r for r in ev.rows if r.method == "cost-volume" and not r.wmf)
    assert np.isfinite(row.metrics["mse_x100"]) and row.metrics["heldout_mae"] is not None
    write_results(ev, tmp_path / "ev")
    assert (tmp_path / "ev" / "figure_fluorescent_009200.png").is_file()


def test_against_baseline_counts_the_issue_19_rule():
    from iimdepth.evaluate import Row, _baseline_section, against_baseline

    def row(scene, method, mse, bp, ho, wmf=False):
        metrics = {"heldout_mae": ho} if mse is None else {"mse_x100": mse, "badpix_0.07": bp, "heldout_mae": ho}
        return Row(scene, method, wmf, 1.0, metrics)

    rows = [row("a", "ground truth", None, None, 0.01),
            row("a", "base", 2.0, 20.0, 0.03), row("a", "new", 1.0, 10.0, 0.04),   # both lower
            row("b", "base", 2.0, 20.0, 0.03), row("b", "new", 1.0, 25.0, 0.02),   # MSE only: no
            row("real", "base", None, None, 0.030), row("real", "new", None, None, 0.029)]
    got = against_baseline(rows)["new"]
    assert got["baseline"] == "base" and got["gt_scenes"] == 2 and got["lower_mse_and_badpix_0.07"] == ["a"]
    assert got["scenes_without_gt"] == 1 and got["lower_heldout_mae"] == ["real"]
    assert against_baseline(rows, wmf=True) == {}
    assert "| new | no | 1 of 2: a | 1 of 1: real |" in _baseline_section(rows)


def test_evaluate_warns_as_run_does_where_the_gt_lies_beyond_the_searched_range(tmp_path):
    """A capture's +-3 px GT against the +-1 px searched on captures: run warned, evaluate scored 100 %
    BadPix without a word."""
    import dataclasses

    from iimdepth.errors import InputWarning
    from iimdepth.evaluate import evaluate
    from iimdepth.iim.simulate import simulate_capture
    from iimdepth.synth import generate

    lf = generate(0, size=32, views=9, disparity_range=(-3.0, 3.0), supersample=1)
    cap = dataclasses.replace(simulate_capture(lf, seed=0), disparity=lf.disparity)
    folder = write_capture(cap, tmp_path / "wide")
    with pytest.warns(InputWarning, match=r"wide \(cost-volume\): \d+ % of the ground truth .* lies outside the "
                                          r"searched -1 .. 1: widen it with --option cost-volume.disparity_range"):
        evaluate([folder], ["cost-volume"], progress=False, keep_maps=False)
