"""`iimdepth run` end to end: simulated specimen captures with known height fields, outputs, atomicity,
bad input, the default method choice, HCI input, and batch mode."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from iimdepth.errors import InputError
from iimdepth.lightfield import LightField
from iimdepth.optics import PRESETS
from iimdepth.batch import run_batch
from iimdepth.io.inputs import default_input, detect_input
from iimdepth.pipeline import RunSettings, choose_method, is_finished, run
from iimdepth.io.ply import read_ply

N_VIEWS = 9  # views per lens of the simulated captures = pixels per lens (integer pitch)
EXPECTED = [
    "centre_view.png", "disparity_raw.pfm", "disparity_raw.tif", "disparity_raw.png", "disparity_raw.png.json",
    "disparity_raw_colour.png", "disparity.pfm", "disparity.tif", "disparity.png", "disparity.png.json",
    "disparity_colour.png", "depth.tif", "depth.ome.tif", "disparity.ome.tif", "depth_colour.png", "cloud.ply", "cloud_dense.ply", "render_top.png",
    "render_oblique.png", "render_side.png", "report.html", "metrics.json",
]


def _specimen(seed: int, size: int = 48, drange: float = 1.0):
    from iimdepth.synth import generate

    return generate(seed, size=size, views=N_VIEWS, family="specimen", disparity_range=(-drange, drange))


def _capture_folder(lf, folder: Path, seed: int, optics: str = "paper-iim") -> Path:
    from iimdepth.iim.simulate import simulate_capture
    from iimdepth.io.capture import Capture, write_capture

    cap = simulate_capture(lf, seed=seed)
    cap = Capture(eia=cap.eia, white=cap.white, dark=cap.dark, meta={**cap.meta, "optics": optics})
    return write_capture(cap, folder)


def _true_height(lf, optics_name: str = "paper-iim") -> np.ndarray:
    """The specimen's height field in micrometres: the synthetic scene is defined in disparity space,
    and the IIM maps disparity to depth by Eq. 3 of iimdepth.optics with n views per lens."""
    o = PRESETS[optics_name]
    return o.depth_from_disparity(lf.disparity, view_step_px=o.lens_pitch_px / N_VIEWS)


def _cloud_vs_height(ply: Path, height: np.ndarray, optics_name: str = "paper-iim", border: int = 4,
                     dense: bool = False):
    """Per point of the cloud: (z, true height at the point's position), points within `border` px of the
    edge dropped. The dense cloud's points lie between pixels: the height is interpolated there."""
    from scipy.ndimage import map_coordinates

    o = PRESETS[optics_name]
    pc = read_ply(ply)
    h, w = height.shape
    s = o.lateral_um_per_px
    fc = pc.points[:, 0] / s + (w - 1) / 2
    fr = pc.points[:, 1] / s + (h - 1) / 2
    col, row = np.rint(fc).astype(int), np.rint(fr).astype(int)
    if dense:
        true = map_coordinates(height, [fr, fc], order=1)
    else:
        # orthographic views: every point sits exactly on its pixel's lateral position
        np.testing.assert_allclose(fc, col, atol=1e-4)
        true = height[row, col]
    keep = (row >= border) & (row < h - border) & (col >= border) & (col < w - border)
    return pc.points[keep, 2].astype(np.float64), true[keep]


# -- an exact "method" (the GT disparity) isolates capture -> views -> depth -> cloud ---------------------

_ORACLE: dict = {}


class _Oracle:
    name = "oracle-test"

    def estimate(self, lf, *, interval=None):
        d = _ORACLE["disparity"]
        assert d.shape == lf.size
        return d.copy()


def _make_oracle(**_):
    return _Oracle()


@pytest.fixture
def oracle(monkeypatch):
    from iimdepth import methods

    monkeypatch.setitem(methods._REGISTRY, "oracle-test", f"{__name__}:_make_oracle")
    yield _ORACLE
    _ORACLE.clear()


def test_end_to_end_geometry_is_exact_with_exact_disparity(tmp_path, oracle):
    """Capture -> decode -> depth (Eq. 3) -> cloud -> PLY: with the true disparity the cloud's depth is the
    specimen's height field to float32 precision."""
    lf = _specimen(1)
    cap = _capture_folder(lf, tmp_path / "cap", seed=1)
    oracle["disparity"] = lf.disparity
    res = run(cap, tmp_path / "out", RunSettings(method="oracle-test", wmf=False, progress=False))
    z, true = _cloud_vs_height(tmp_path / "out" / "cloud.ply", _true_height(lf), border=0)
    assert z.size == lf.size[0] * lf.size[1]
    rng = np.ptp(true)
    assert rng > 100  # um: the specimen spans a real depth range
    assert np.max(np.abs(z - true)) < 1e-4 * rng
    m = res.metrics
    assert m["input"]["kind"] == "capture" and m["input"]["views_per_lens"] == [N_VIEWS, N_VIEWS]
    assert m["optics"]["kind"] == "iim"
    assert m["optics"]["source"] == f"found with the input ({cap / 'capture.json'} (optics 'paper-iim'))"
    # the dense cloud lies on the same surface (subdivision smooths; edges are dropped, not smeared)
    dz, dtrue = _cloud_vs_height(tmp_path / "out" / "cloud_dense.ply", _true_height(lf), border=0, dense=True)
    assert np.median(np.abs(dz - dtrue)) < 0.02 * rng


@pytest.mark.parametrize("seed", [1, 2])
def test_end_to_end_specimen_depth_within_tolerance(tmp_path, seed):
    """The acceptance test with a real estimator (cost-volume, WMF on) on simulated 48x48-lens captures of
    synthetic specimens (9x9 views per lens, height range 250-290 um).

    Stated tolerance, on the cloud's points 4 px or more inside the border: the median depth error is
    below 10 % of the specimen's height range, the median signed error (a scale or offset error of the
    depth conversion) below 10 %, and the capture -> decode -> depth chain adds little to the estimator's
    own error: median at most 1.5x that of the same estimator on the source views, plus 2 % of the range.
    Measured (synth of Dec 13 04:20): seed 1: 7.2 % (source views 4.6 %), bias -6.6 %; seed 2: 5.8 %
    (4.8 %), bias -1.9 %. Over seeds 1-6 the median error is 0.8-9.9 %; the 75th percentile is 8-73 %:
    the classical estimator fails on large parts of some specimens (the exact-geometry test above
    isolates the pipeline).
    """
    from iimdepth.methods import get_method

    lf = _specimen(seed)
    cap = _capture_folder(lf, tmp_path / "cap", seed=seed)
    options = {"disparity_range": [-1.2, 1.2]}
    res = run(cap, tmp_path / "out", RunSettings(method="cost-volume", method_options=options, progress=False))
    z, true = _cloud_vs_height(tmp_path / "out" / "cloud.ply", _true_height(lf))
    rng = np.ptp(true)
    err = (z - true) / rng
    assert np.median(np.abs(err)) < 0.10, np.median(np.abs(err))
    assert abs(np.median(err)) < 0.10, np.median(err)
    o = PRESETS["paper-iim"]
    source = o.depth_from_disparity(get_method("cost-volume", **options).estimate(lf),
                                    view_step_px=o.lens_pitch_px / N_VIEWS)
    b = 4
    src_err = np.median(np.abs(source - _true_height(lf))[b:-b, b:-b]) / rng
    assert np.median(np.abs(err)) <= 1.5 * src_err + 0.02, (np.median(np.abs(err)), src_err)
    # depth.tif holds the same depth as the cloud
    import tifffile

    depth = tifffile.imread(tmp_path / "out" / "depth.tif")
    np.testing.assert_allclose(depth, res.depth)
    assert res.metrics["point_cloud"]["densify_ratio"] > 10


def test_outputs_metrics_and_report(tmp_path):
    lf = _specimen(2, size=32)
    cap = _capture_folder(lf, tmp_path / "cap", seed=2)
    res = run(cap, tmp_path / "out", RunSettings(method="epi-st", progress=False))
    out = tmp_path / "out"
    for name in EXPECTED:
        assert (out / name).is_file(), name
    assert not list(out.glob(".*part*"))
    m = json.loads((out / "metrics.json").read_text())
    assert m == json.loads(json.dumps(res.metrics))
    assert m["status"] == "complete" and is_finished(out)
    assert set(m["timings_s"]) == {"load", "estimate", "refine", "depth", "reconstruct", "render", "metrics",
                                   "write", "report", "total"}
    mm = m["metrics"]
    assert 0 < mm["discrete_entropy_depth"] <= 8
    assert mm["psd_centre_view"] > 0 and mm["psd_render_top"] > 0
    assert m["method"] == {"name": "epi-st", "choice": "requested", "interval": 1, "n_views": 9, "options": {},
                           "defaults_for_captures": {"disparity_range": [-1.0, 1.0]}}
    assert m["settings"]["wmf"] is True and m["wmf"]["applied"] is True
    assert m["compute"]["network"] is False and "cpu_flags" in m["compute"]  # a classical method
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 7
    assert "http://" not in html and "https://" not in html  # self-contained
    assert f"{mm['discrete_entropy_depth']:.6g}" in html
    ply = (out / "cloud.ply").read_bytes()
    assert ply.startswith(b"ply\nformat binary_little_endian") and b"comment unit um" in ply
    from iimdepth.io.ome import read_ome_map

    depth_ome, info = read_ome_map(out / "depth.ome.tif")
    np.testing.assert_array_equal(depth_ome, res.depth)
    assert info == {"quantity": "depth", "unit": "um",
                    "pixel_size_um": pytest.approx(PRESETS["paper-iim"].lateral_um_per_px)}
    disp_ome, info = read_ome_map(out / "disparity.ome.tif")
    np.testing.assert_array_equal(disp_ome, res.disparity)
    assert info["unit"] == "px per view step" and m["outputs"]["depth_ome_tiff"] == "depth.ome.tif"


@pytest.mark.slow
def test_capture_run_writes_the_consistency_score_and_the_confidence(tmp_path, oracle):
    """A simulated capture: metrics.json's consistency section, confidence.tif in 0..1, their figures in the
    report; the score is lower for the true disparity than for a disturbed one; --min-confidence thins
    the cloud and needs a method that gives a confidence."""
    import tifffile

    lf = _specimen(4, size=32)
    cap = _capture_folder(lf, tmp_path / "cap", seed=4)
    res = run(cap, tmp_path / "cv", RunSettings(method="cost-volume", progress=False))
    out = tmp_path / "cv"
    c = res.metrics["consistency"]
    assert c["views_read"] == 33 and c["views_held_out"] == 48 and len(c["per_view"]) == 48
    assert c["heldout_views_mae"] > 0 and c["heldout_views_mae_raw"] > 0 and c["reason"] is None
    conf = tifffile.imread(out / "confidence.tif")
    assert conf.shape == lf.size and conf.min() >= 0 and conf.max() <= 1
    np.testing.assert_array_equal(conf, res.confidence)
    for name in ("confidence_colour.png", "consistency_map_colour.png", "consistency_views.png"):
        assert (out / name).stat().st_size > 1000, name
    html = (out / "report.html").read_text()
    assert "Quality without ground truth" in html and f"{c['heldout_views_mae']:.6g}" in html
    # the true disparity is more consistent with the held-out views than a disturbed one
    scores = []
    for k, d in enumerate((lf.disparity, lf.disparity + 0.3)):
        oracle["disparity"] = d
        m = run(cap, tmp_path / f"o{k}", RunSettings(method="oracle-test", wmf=False, progress=False)).metrics
        scores.append(m["consistency"]["heldout_views_mae"])
        # no filter ran: the one map is scored once, and the section says so
        assert m["consistency"]["disparity"] == "raw (no filter)"
        assert m["consistency"]["heldout_views_mae_raw"] == scores[-1]
        assert m["confidence"] is None and not (tmp_path / f"o{k}" / "confidence.tif").exists()
    assert scores[0] < 0.8 * scores[1], scores
    with pytest.raises(InputError, match=r"gives no confidence map \(methods that do: cnn3d2d-cv, cost-volume, epi-st, occlusion-cv, refined-cv\)"):
        run(cap, tmp_path / "x", RunSettings(method="oracle-test", min_confidence=0.5, progress=False))
    thin = run(cap, tmp_path / "thin", RunSettings(method="cost-volume", min_confidence=float(np.median(conf)),
                                                  progress=False)).metrics
    assert thin["point_cloud"]["points"] < res.metrics["point_cloud"]["points"]
    assert thin["confidence"]["pixels_left_out"] > 0.3 * conf.size


def test_interrupted_rerun_keeps_the_earlier_result_whole_and_the_next_run_cleans_up(tmp_path, monkeypatch):
    lf = _specimen(3, size=32)
    cap = _capture_folder(lf, tmp_path / "cap", seed=3)
    out = tmp_path / "out"
    settings = RunSettings(method="epi-st", progress=False)
    run(cap, out, settings)  # a complete earlier run in the same folder
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    from iimdepth import pipeline

    real = pipeline.write_ply
    calls = []

    def dying_write_ply(path, cloud, **kw):
        calls.append(path)
        if len(calls) == 2:  # die while the dense cloud is being written
            from iimdepth.io.atomic import atomic_path

            with atomic_path(path) as tmp:
                tmp.write_bytes(b"ply\nformat binary_little_endian 1.0\n")  # half a file
                raise KeyboardInterrupt
        return real(path, cloud, **kw)

    monkeypatch.setattr(pipeline, "write_ply", dying_write_ply)
    with pytest.raises(KeyboardInterrupt):
        run(cap, out, settings)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # the earlier result, untouched
    assert is_finished(out)
    assert not list(tmp_path.glob(".*part*"))  # no temporary left behind
    monkeypatch.setattr(pipeline, "write_ply", real)
    # a hard kill leaves the temporary folder beside the result: the next run removes it
    (tmp_path / ".out.999999999-abcd1234.part").mkdir()
    (tmp_path / ".out.999999999-abcd1234.part" / "cloud.ply").write_bytes(b"partial")
    res = run(cap, out, settings)
    assert res.metrics["stale_partial_files_removed"] == 1
    assert is_finished(out) and not list(tmp_path.glob(".*part*"))
    for name in EXPECTED:
        assert (out / name).is_file(), name


def test_hci_folder_input_uses_the_cfg_optics(tmp_path):
    from iimdepth.io.hci import write_hci
    from iimdepth.synth import generate

    lf = generate(5, size=40, views=9, disparity_range=(-1.5, 1.5))
    write_hci(lf, tmp_path / "scene")
    assert detect_input(tmp_path / "scene") == "hci"
    res = run(tmp_path / "scene", tmp_path / "out",
              RunSettings(method="cost-volume", method_options={"n_labels": 31}, progress=False))
    m = res.metrics
    assert m["optics"]["kind"] == "camera-grid" and m["depth"]["unit"] == "m"
    assert set(m["ground_truth"]) == {"raw", "filtered", "depth_mae_m"}  # the GT depth is in m too
    assert m["ground_truth"]["filtered"]["mse_x100"] >= 0
    ok = np.isfinite(lf.depth) & np.isfinite(res.depth)
    ok[:15], ok[-15:], ok[:, :15], ok[:, -15:] = False, False, False, False  # the 15 px border, as BadPix has it
    assert m["ground_truth"]["depth_mae_m"] == pytest.approx(np.mean(np.abs(res.depth[ok] - lf.depth[ok])), rel=1e-5)
    # depth follows the cfg formula from the filtered disparity
    from iimdepth.optics import optics_from_hci_params

    o = optics_from_hci_params(lf.meta["params"])
    np.testing.assert_allclose(res.depth, o.depth_from_disparity(res.disparity), rtol=1e-5)
    assert (tmp_path / "out" / "gt_disparity_colour.png").is_file()


def test_pixels_without_depth_are_counted_and_warned(tmp_path):
    # cfg optics under which part of the disparity range lies behind the camera: those pixels have no depth
    # and no point; the record said pixels_left_out 0 and nothing warned
    from iimdepth.io.hci import write_hci
    from iimdepth.synth import generate

    lf = generate(5, size=40, views=9, disparity_range=(-1.5, 1.5))
    params = {s: dict(v) for s, v in lf.meta["params"].items()}
    i, e = params["intrinsics"], params["extrinsics"]
    f_px = i["focal_length_mm"] / i["sensor_size_mm"] * lf.size[1]
    e["focus_distance_m"] = 4 * e["baseline_mm"] / 1000.0 * f_px  # B f / F = 0.25 px: d <= -0.25 is behind
    write_hci(lf, tmp_path / "scene", params=params)
    res = run(tmp_path / "scene", tmp_path / "out", RunSettings(method="cost-volume", wmf=False, progress=False))
    pc = res.metrics["point_cloud"]
    no_depth = int((~np.isfinite(res.depth)).sum())
    assert no_depth > 0.05 * res.depth.size
    assert pc["pixels_without_depth"] == no_depth and pc["pixels_left_out"] == res.depth.size - pc["points"]
    assert any("have no depth" in w for w in res.metrics["input"]["warnings"])


def test_the_interval_is_chosen_per_method_on_a_large_grid(tmp_path):
    """17x17 views: the plane sweep at the longest baseline that fits (2), the structure tensor at the
    interval that keeps the cfg's disparity range within its +-3.5 px per star step (1: it aliased at 2)."""
    from iimdepth.io.hci import write_hci
    from iimdepth.synth import generate

    scene = write_hci(generate(1, size=40, views=17, disparity_range=(-2.5, 2.5)), tmp_path / "s")
    got = {}
    for method in ("cost-volume", "epi-st"):
        m = run(scene, tmp_path / method, RunSettings(method=method, wmf=False, progress=False)).metrics
        got[method] = m["method"]["interval"]
        assert len(m["consistency"]["per_view"]) == 17 * 17 - 33  # the held-out views follow that interval
    assert got == {"cost-volume": 2, "epi-st": 1}
    from iimdepth.methods import get_method, method_interval, star_step_limit
    from iimdepth.io.hci import read_hci

    lf = read_hci(scene)
    assert star_step_limit(get_method("cost-volume")) is None
    assert method_interval(get_method("epi-st"), lf) == 1 and method_interval(get_method("cost-volume"), lf) == 2


def test_a_small_grid_is_refused_with_a_command_that_works(tmp_path):
    # following the first hint (--views 5) with the default method was a second refusal
    lf = LightField(np.random.default_rng(0).random((5, 5, 20, 20, 1), dtype=np.float32))
    with pytest.raises(InputError, match=r"e\.g\. --method cost-volume --views 5"):
        lf.star_interval(9)
    with pytest.raises(InputError, match=r"\(cost-volume, epi-st, occlusion-cv, refined-cv\), e\.g\. --method "
                                         r"cost-volume --views 5"):
        choose_method("cnn3d2d-cv", n_views=5)


def test_a_folder_of_views_in_an_unknown_naming_is_refused_before_any_capture_runs(tmp_path):
    # img-V-U.png views: every image was tried as a raw capture (a lattice fit each) before the hint
    from iimdepth.io.images import write_image
    from iimdepth.io.views import view_grid_pattern
    from iimdepth.synth import generate

    lf = generate(3, size=32, views=5)
    folder = tmp_path / "gen"
    folder.mkdir()
    for v in range(5):
        for u in range(5):
            write_image(folder / f"img-{v + 1}-{u + 1}.png", lf.views[v, u])
    files = sorted(folder.iterdir())
    assert view_grid_pattern(files) == ("img-{v}-{u}.png", 5, 5)
    assert view_grid_pattern(files[:-1]) is None  # an incomplete grid is no view grid
    with pytest.raises(InputError, match=r"named like the views of a 5x5 light field .* --pattern 'img-\{v\}-\{u\}\.png'"):
        run_batch(folder, tmp_path / "out", RunSettings(method="cost-volume", progress=False))
    assert not (tmp_path / "out").exists()
    res = run(folder, tmp_path / "one", RunSettings(method="cost-volume", n_views=5, pattern="img-{v}-{u}.png",
                                                    progress=False))
    assert res.metrics["input"]["grid"] == [5, 5]


def test_a_series_of_captures_named_like_a_grid_is_still_a_batch(tmp_path):
    from iimdepth.batch import _refuse_a_view_grid
    from iimdepth.iim.simulate import simulate_capture
    from iimdepth.io.images import write_image
    from iimdepth.io.views import view_grid_pattern
    from iimdepth.synth import generate

    eia = simulate_capture(generate(1, size=16, views=9), seed=0).eia
    eia = eia / eia.max()
    files = []
    for t in range(3):
        for z in range(3):
            files.append(tmp_path / f"t{t}_z{z}.png")
            write_image(files[-1], eia)
    assert view_grid_pattern(files) == ("t{v}_z{u}.png", 3, 3)  # the names alone look like a 3x3 view grid ...
    assert _refuse_a_view_grid(tmp_path, files) is None  # ... but the first image holds a lens lattice: no refusal


def test_an_estimate_piled_at_the_search_ends_is_warned_without_ground_truth():
    from iimdepth.methods import get_method
    from iimdepth.pipeline import estimate_at_range_edge

    cv = get_method("cost-volume")  # -3.5 .. 3.5 in 71 labels
    d = np.zeros((20, 20), np.float32)
    assert estimate_at_range_edge(d, cv, 1) is None
    d[:4] = 3.5  # 20 % at the upper end
    assert "20 % of the estimate sits at the ends of the searched -3.5 .. 3.5" in estimate_at_range_edge(d, cv, 1)
    background = np.ones((20, 20), bool)
    background[:4] = False  # ... but those are pixels without signal (a dark-field background): no warning
    assert estimate_at_range_edge(d, cv, 1, background) is None

    class Net:
        star_step_limit = 3.0
        model = None

    d = np.full((10, 10), 1.0, np.float32)
    d[:2] = 2.0  # at interval 2: 4 px per star step, beyond the network's 3
    assert estimate_at_range_edge(d, Net(), 1) is None
    assert "20 % of the estimate lies beyond the +-3 px per star step" in estimate_at_range_edge(d, Net(), 2)


def test_a_cloud_without_any_depth_is_refused():
    from iimdepth.pipeline import reconstruct

    with pytest.raises(InputError, match="no pixel has a finite depth"):
        reconstruct(np.full((6, 6, 3), np.nan, np.float32), np.full((6, 6, 3), 0.5, np.float32),
                    RunSettings(progress=False))


def test_default_method_choice_is_explicit(monkeypatch):
    from iimdepth import methods

    method, info = choose_method(None)
    assert info == {"name": "cnn3d2d-cv", "choice": "default"}
    monkeypatch.setitem(methods._REGISTRY, "cnn3d2d-cv", f"{__name__}:_no_weights")
    method, info = choose_method(None)
    assert info["name"] == "occlusion-cv"
    assert info["choice"].startswith("default fallback") and "cnn3d2d-cv" in info["choice"]
    monkeypatch.setitem(methods._REGISTRY, "occlusion-cv", f"{__name__}:_no_weights")
    method, info = choose_method(None)
    assert info["name"] == "cost-volume"
    monkeypatch.setitem(methods._REGISTRY, "cost-volume", f"{__name__}:_no_weights")
    method, info = choose_method(None)
    assert info["name"] == "epi-st" and "cost-volume" in info["choice"]
    _, info = choose_method("epi-st")
    assert info["choice"] == "requested"
    monkeypatch.undo()
    # raw captures: the range-limited cost volume (the network has seen no real microscope views)
    method, info = choose_method(None, kind="capture")
    assert info == {"name": "cost-volume", "choice": "default",
                    "defaults_for_captures": {"disparity_range": [-1.0, 1.0]}}
    assert method.disparity_range == (-1.0, 1.0)


def _no_weights(**_):  # a method whose factory fails, like a network without weights
    raise InputError("cnn3d2d.safetensors: weights file not found")


def test_bundled_sample_is_small_licensed_and_runs(tmp_path):
    sample = default_input()
    files = {p.name: p.stat().st_size for p in sample.iterdir()}
    assert {"capture.json", "eia.png", "white.png", "dark.png", "LICENSE"} <= set(files)
    assert sum(files.values()) < 3_000_000
    assert "BSD" in (sample / "LICENSE").read_text() or "Redistribution" in (sample / "LICENSE").read_text()
    assert detect_input(sample) == "capture"
    res = run(None, tmp_path / "demo", RunSettings(method="epi-st", progress=False))
    m = res.metrics
    assert m["input"]["bundled_default"] is True and m["optics"]["name"].startswith("antleg")
    assert m["input"]["lattice"]["pitch_x"] == pytest.approx(27.5, abs=0.3)
    # the depth factor the record states is the one the depth map was made with (it was that of a view step
    # of one sensor pixel: 1.75 % off for 27 views under a 27.47 px lens)
    ok = np.isfinite(res.depth) & (np.abs(res.disparity) > 1e-3)
    factor = m["optics"]["derived"]["depth_um_per_px_disparity"]
    assert m["optics"]["derived"]["view_step_px"] == pytest.approx(m["input"]["view_step_px"])
    np.testing.assert_allclose(res.depth[ok] / res.disparity[ok], factor, rtol=1e-4)


def test_decoded_views_of_a_capture_get_its_method_range_and_view_step(tmp_path):
    """`iimdepth decode`'s views folder is the capture's data: the same default method and +-1 px search,
    and with --optics the same depth per disparity pixel (its view step was 1 px, depth 1.75 % off)."""
    from click.testing import CliRunner

    from iimdepth.cli import cli

    r = CliRunner().invoke(cli, ["decode", str(default_input()), "--out", str(tmp_path / "dec")])
    assert r.exit_code == 0, r.output
    views = tmp_path / "dec" / "views"
    assert detect_input(views) == "hci"
    from iimdepth.io.hci import read_hci

    assert read_hci(views).disparity_bound == 1.0  # every reader (evaluate too) knows the capture's bound
    res = run(views, tmp_path / "out", RunSettings(optics="antleg", progress=False))
    m = res.metrics
    assert m["method"]["name"] == "cost-volume" and m["input"]["decoded_capture"] is True
    assert m["method"]["defaults_for_captures"]["disparity_range"] == [-1.0, 1.0]
    step = 27.47 / 27  # the sample's lens pitch over its views per lens
    assert m["input"]["view_step_px"] == pytest.approx(step, rel=0.01)
    assert m["optics"]["derived"]["depth_um_per_px_disparity"] == pytest.approx(-218.4, rel=0.002)
    # the result folder itself is its views (its contact sheet and lens overlay are no captures to run), and
    # the optics decode recorded for the capture come with them
    assert detect_input(tmp_path / "dec") == "hci"
    own = run(tmp_path / "dec", tmp_path / "out2", RunSettings(progress=False)).metrics
    assert own["optics"]["name"] == m["optics"]["name"] and "decode.json" in own["optics"]["source"]
    assert own["optics"]["derived"]["depth_um_per_px_disparity"] == pytest.approx(-218.4, rel=0.002)


@pytest.mark.parametrize(
    "make, settings, message",
    [
        (lambda p: p / "missing", {}, "no such file or folder"),
        (lambda p: (p / "notes.txt").write_text("x") and p / "notes.txt", {}, "not an image"),
        (lambda p: (p / "empty").mkdir() or p / "empty", {}, "empty folder"),
        (lambda p: _noise_image(p), {}, "no lens lattice found"),
        (lambda p: _hci(p), {"white": "w.png"}, "apply to raw captures"),
        (lambda p: _hci(p, views=5), {}, "needs a view grid of at least 9x9"),
        (lambda p: _hci(p), {"optics": "no-such-preset"}, "neither a TOML file nor a preset"),
        (lambda p: _hci(p), {"method": "no-such-method"}, "unknown method"),
    ],
)
def test_bad_input_is_an_input_error_and_writes_nothing(tmp_path, make, settings, message):
    src = make(tmp_path)
    out = tmp_path / "out"
    with pytest.raises(InputError, match=message):
        run(src, out, RunSettings(progress=False, **settings))
    assert not (out / "metrics.json").exists()


def _noise_image(p: Path) -> Path:
    from iimdepth.io.images import write_image

    rng = np.random.default_rng(0)
    return write_image(p / "noise.png", rng.random((200, 200)).astype(np.float32))


def _hci(p: Path, views: int = 9) -> Path:
    from iimdepth.io.hci import write_hci
    from iimdepth.synth import generate

    return write_hci(generate(0, size=24, views=views), p / f"scene{views}")


def test_signal_mask_dark_and_bright_field():
    from iimdepth.pipeline import signal_mask

    rng = np.random.default_rng(0)
    dark = 0.05 + 0.01 * rng.random((40, 40))
    dark[10:20, 10:30] = 0.8  # a fluorescent object on a black background
    mask, t, is_dark = signal_mask(dark, None)
    assert is_dark and t == 0.15 and mask[15, 15] and not mask[30, 5]
    assert mask.sum() == 200
    bright = 1.0 - dark  # bright field: keep everything by default
    mask, t, is_dark = signal_mask(bright, None)
    assert mask is None and not is_dark and t == 0.0
    assert signal_mask(dark, 0.0)[0] is None


@pytest.mark.parametrize("kw, message", [({"n_views": 4}, "odd"), ({"balance": "x"}, "balance"),
                                         ({"min_signal": 1.5}, "min_signal"),
                                         ({"densify_levels": 9}, "densify_levels"), ({"render_size": 8}, "render_size"),
                                         ({"wmf_radius": 0}, "wmf_radius")])
def test_bad_settings(kw, message):
    with pytest.raises(InputError, match=message):
        RunSettings(**kw)


def test_cli_run_and_errors(tmp_path):
    from click.testing import CliRunner

    from iimdepth.cli import cli

    lf = _specimen(4, size=24)
    cap = _capture_folder(lf, tmp_path / "cap", seed=4)
    r = CliRunner().invoke(cli, ["run", str(cap), "--out", str(tmp_path / "o"), "--method", "cost-volume",
                                 "-o", "disparity_range=[-1.2, 1.2]", "-o", "n_labels=25", "--no-wmf", "--quiet"])
    assert r.exit_code == 0, r.output
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["method"]["options"] == {"disparity_range": [-1.2, 1.2], "n_labels": 25}
    assert m["wmf"]["applied"] is False
    r = CliRunner().invoke(cli, ["run", str(tmp_path / "nope"), "--out", str(tmp_path / "o2")])
    assert r.exit_code == 2 and "no such file or folder" in r.output
    r = CliRunner().invoke(cli, ["run", str(cap), "--out", str(tmp_path / "o3"), "-o", "1bad"])
    assert r.exit_code == 2 and "KEY=VALUE" in r.output


@pytest.mark.slow
def test_batch_skips_finished_and_survives_a_bad_capture(tmp_path):
    root = tmp_path / "captures"
    root.mkdir()
    for seed in (6, 7):
        _capture_folder(_specimen(seed, size=24), root / f"cap{seed}", seed=seed)
    bad = root / "broken"
    bad.mkdir()
    (bad / "capture.json").write_text("{not json")
    assert detect_input(root) == "batch"
    settings = RunSettings(method="cost-volume", method_options={"n_labels": 25, "disparity_range": [-1.2, 1.2]},
                           progress=False)
    summary = run_batch(root, tmp_path / "out", settings, workers=2)
    assert [Path(r["input"]).name for r in summary["complete"]] == ["cap6", "cap7"]
    assert [Path(r["input"]).name for r in summary["failed"]] == ["broken"]
    assert "not valid JSON" in summary["failed"][0]["error"]
    assert is_finished(tmp_path / "out" / "cap6") and is_finished(tmp_path / "out" / "cap7")
    assert json.loads((tmp_path / "out" / "batch.json").read_text())["failed"][0]["input"].endswith("broken")
    again = run_batch(root, tmp_path / "out", settings, workers=1)
    assert len(again["skipped"]) == 2 and len(again["failed"]) == 1 and not again["complete"]
    # other settings: the finished results are not theirs, so the inputs run again (and are replaced)
    other = RunSettings(method="epi-st", wmf=False, progress=False)
    assert not is_finished(tmp_path / "out" / "cap6", other.to_dict())
    redo = run_batch(root, tmp_path / "out", other, workers=1)
    assert len(redo["complete"]) == 2 and not redo["skipped"]
    m = json.loads((tmp_path / "out" / "cap6" / "metrics.json").read_text())
    assert m["method"]["name"] == "epi-st" and m["wmf"]["applied"] is False
    # an input whose files were rewritten since is redone, the unchanged one is skipped (both were skipped)
    frame = sorted(p for p in (root / "cap6").iterdir() if p.is_file())[0]
    os.utime(frame, ns=(frame.stat().st_atime_ns, frame.stat().st_mtime_ns + 10**9))
    changed = run_batch(root, tmp_path / "out", other, workers=1)
    assert [Path(r["input"]).name for r in changed["complete"]] == ["cap6"]
    assert [Path(r["input"]).name for r in changed["skipped"]] == ["cap7"]


def test_input_fingerprint_follows_the_files_a_run_reads(tmp_path):
    from iimdepth.pipeline import input_fingerprint

    (tmp_path / "v").mkdir()
    (tmp_path / "v" / "a.png").write_bytes(b"1234")
    first = input_fingerprint(tmp_path / "v")
    assert input_fingerprint(tmp_path / "v") == first
    (tmp_path / "v" / "a.png").write_bytes(b"12345")
    assert input_fingerprint(tmp_path / "v") != first
    grown = input_fingerprint(tmp_path / "v")
    (tmp_path / "v" / "b.png").write_bytes(b"x")
    assert input_fingerprint(tmp_path / "v") != grown
    (tmp_path / "w.png").write_bytes(b"w")
    assert input_fingerprint(tmp_path / "v", white=str(tmp_path / "w.png")) != input_fingerprint(tmp_path / "v")
    # the optics file given and a README beside a file input: a rerun with edited optics redoes the input
    # (a batch reported "6 skipped" with the old magnification, audit 2026-12-23)
    optics = tmp_path / "optics.toml"
    optics.write_text("a")
    with_optics = input_fingerprint(tmp_path / "v", optics=str(optics))
    assert with_optics != input_fingerprint(tmp_path / "v")
    optics.write_text("ab")
    assert input_fingerprint(tmp_path / "v", optics=str(optics)) != with_optics
    assert input_fingerprint(tmp_path / "v", optics="antleg") == input_fingerprint(tmp_path / "v")  # a preset
    cap = tmp_path / "v" / "a.png"
    alone = input_fingerprint(cap)
    (tmp_path / "v" / "README").write_text("optics")
    assert input_fingerprint(cap) != alone
    # another input with the same name and file stats (copied with their times) is another input
    import shutil

    shutil.copytree(tmp_path / "v", tmp_path / "copy" / "v", copy_function=shutil.copy2)
    assert input_fingerprint(tmp_path / "copy" / "v") != input_fingerprint(tmp_path / "v")


@pytest.mark.slow
def test_the_network_runs_in_the_pipeline(tmp_path, monkeypatch):
    """cnn3d2d through the pipeline (an untrained, narrow network: the plumbing, not the accuracy), and
    the default choice picks it when its weights load."""
    pytest.importorskip("torch")
    from iimdepth.models import build_model
    from iimdepth.models.inference import save_weights

    weights = save_weights(build_model("cnn3d2d", width=0.125), tmp_path / "w.safetensors")
    lf = _specimen(8, size=24)
    cap = _capture_folder(lf, tmp_path / "cap", seed=8)
    res = run(cap, tmp_path / "out", RunSettings(method="cnn3d2d", method_options={"weights": str(weights)},
                                                 progress=False))
    assert res.metrics["method"]["name"] == "cnn3d2d"
    assert "defaults_for_captures" not in res.metrics["method"]  # the network takes no disparity range
    import torch

    from iimdepth.compute import bf16_fast

    compute = res.metrics["compute"]  # the network's compute path, as `iimdepth info` prints it
    assert compute["network"] is True and compute["device"] == "cpu" and compute["isa"]
    assert compute["precision"] == ("bf16" if bf16_fast(torch.device("cpu")) else "fp32")
    from click.testing import CliRunner

    from iimdepth.cli import cli

    r = CliRunner().invoke(cli, ["run", str(cap), "--out", str(tmp_path / "cli"), "--method", "cnn3d2d",
                                 "-o", f"weights={weights}"])
    assert r.exit_code == 0, r.output
    line = next(x for x in r.output.splitlines() if x.startswith("  network on "))
    assert f"cpu, {compute['precision']}, ISA {compute['isa']}" in line
    wline = next(x for x in r.output.splitlines() if x.startswith("  network ") and "width" in x)
    assert Path(weights).name in wline and compute["weights"]["file"] == Path(weights).name
    assert res.disparity_raw.shape == lf.size and np.isfinite(res.disparity_raw).all()
    assert is_finished(tmp_path / "out")
    _, info = choose_method("cnn3d2d", {"weights": str(weights)})
    assert info == {"name": "cnn3d2d", "choice": "requested"}


@pytest.mark.shared
@pytest.mark.slow
def test_antleg_full_capture(antleg_dir, tmp_path):
    """The acceptance command on the real capture: the full output folder, with the capture's optics."""
    from click.testing import CliRunner

    from iimdepth.cli import cli

    out = tmp_path / "antleg"
    r = CliRunner().invoke(cli, ["run", str(antleg_dir / "light_field.png"), "--white",
                                 str(antleg_dir / "radiometry_frame.png"), "--dark", str(antleg_dir / "dark_frame.tif"),
                                 "--optics", "antleg", "--method", "cost-volume", "--out", str(out), "--quiet"])
    assert r.exit_code == 0, r.output
    for name in EXPECTED:
        assert (out / name).is_file(), name
    m = json.loads((out / "metrics.json").read_text())
    assert m["input"]["lattice"]["pitch_x"] == pytest.approx(27.5, abs=0.2)
    assert m["input"]["pitch_vs_optics"]["relative_difference"] < 0.01
    assert m["input"]["grid"][0] >= 9 and m["method"]["interval"] >= 1
    assert m["point_cloud"]["dark_field"] is True and m["point_cloud"]["points"] > 500
    d = m["depth"]
    assert d["unit"] == "um" and -500 < d["min"] < d["max"] < 500  # within +-1 px/view of disparity


def _eia_series(root: Path, seeds, *, name: str = "eia{seed}.png", white: str | None = "white.png",
                dark: str | None = "dark.png") -> Path:
    """A folder of raw 16-bit EIA images of simulated specimens, with the white and dark frames of the
    last one beside them (the simulated optics share them)."""
    from iimdepth.iim.simulate import simulate_capture
    from iimdepth.io.images import write_image

    root.mkdir(parents=True, exist_ok=True)
    for seed in seeds:
        cap = simulate_capture(_specimen(seed, size=24), seed=seed)
        write_image(root / name.format(seed=seed), np.rint(cap.eia).astype(np.uint16))
    if white:
        write_image(root / white, np.rint(cap.white).astype(np.uint16))
    if dark:
        write_image(root / dark, np.rint(cap.dark).astype(np.uint16))
    return root


def test_decode_of_an_image_file_takes_the_frames_beside_it_as_run_does(tmp_path):
    """decode image.png went without the white and dark frames beside it while run image.png used them:
    two commands, two sets of views from one capture. Both now find them by name; --white still wins."""
    from click.testing import CliRunner

    from iimdepth.cli import cli
    from iimdepth.io.hci import read_hci

    root = _eia_series(tmp_path / "cap", (9,), name="specimen.png", white="radiometry_frame.png",
                       dark="dark_frame.tif")
    r = CliRunner().invoke(cli, ["decode", str(root / "specimen.png"), "--out", str(tmp_path / "d"), "--quiet"])
    assert r.exit_code == 0, r.output
    assert "white frame: radiometry_frame.png, dark frame: dark_frame.tif" in r.stderr
    summary = json.loads((tmp_path / "d" / "decode.json").read_text())
    assert summary["flat_field"] is True
    assert summary["frames"]["white"].endswith("radiometry_frame.png")
    assert summary["frames"]["dark"].endswith("dark_frame.tif")
    views_file = read_hci(tmp_path / "d" / "views").views
    r = CliRunner().invoke(cli, ["decode", str(root), "--out", str(tmp_path / "f"), "--quiet"])  # its folder
    assert r.exit_code == 0, r.output
    np.testing.assert_array_equal(read_hci(tmp_path / "f" / "views").views, views_file)
    other = tmp_path / "other_white.png"
    other.write_bytes((root / "radiometry_frame.png").read_bytes())
    r = CliRunner().invoke(cli, ["decode", str(root / "specimen.png"), "--white", str(other), "--out",
                                 str(tmp_path / "g"), "--quiet"])
    assert r.exit_code == 0, r.output
    assert "white frame: other_white.png, dark frame: dark_frame.tif" in r.stderr
    # info on the image says which frames those commands take, and on a frame what it is by its name
    r = CliRunner().invoke(cli, ["info", str(root / "specimen.png")])
    assert ("as a capture: run and decode take the white frame radiometry_frame.png and dark frame dark_frame.tif "
            "beside it") in r.output, r.output
    r = CliRunner().invoke(cli, ["info", str(root / "dark_frame.tif")])
    assert "by its name a dark frame" in r.output, r.output
    r = CliRunner().invoke(cli, ["info", str(other)])  # its own name makes it one
    assert "by its name a white frame" in r.output, r.output
    plain = tmp_path / "plain" / "scan.png"
    plain.parent.mkdir()
    plain.write_bytes((root / "specimen.png").read_bytes())
    r = CliRunner().invoke(cli, ["info", str(plain)])  # no frame beside it: no such line
    assert "as a capture" not in r.output and "by its name" not in r.output, r.output


def test_batch_of_image_files_sharing_one_calibration(tmp_path):
    """A folder of raw EIA images with one white and one dark frame beside them (CLI, one worker)."""
    from click.testing import CliRunner

    from iimdepth.cli import cli

    root = _eia_series(tmp_path / "eias", (9, 10))
    r = CliRunner().invoke(cli, ["run", str(root), "--white", str(root / "white.png"), "--dark",
                                 str(root / "dark.png"), "--out", str(tmp_path / "out"), "--workers", "1",
                                 "--method", "cost-volume", "-o", "n_labels=21", "--quiet"])
    assert r.exit_code == 0, r.output
    assert "2 complete, 0 skipped, 0 failed" in r.output
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["batch.json", "eia10", "eia9"]
    m = json.loads((tmp_path / "out" / "eia9" / "metrics.json").read_text())
    assert m["input"]["flat_field"] is True and m["settings"]["white"].endswith("white.png")


def test_batch_folder_uses_its_own_named_calibration_frames(tmp_path):
    """Without --white/--dark, the folder's 'radiometry_frame' and 'dark_frame' calibrate every EIA in it
    and are not inputs themselves; one EIA with them is a single capture."""
    root = _eia_series(tmp_path / "series", (9, 10), name="t{seed:03d}.png", white="radiometry_frame.png",
                       dark="dark_frame.tif")
    assert detect_input(root) == "batch"
    settings = RunSettings(method="cost-volume", method_options={"n_labels": 21}, progress=False)
    summary = run_batch(root, tmp_path / "out", settings, workers=1)
    assert [Path(r["input"]).name for r in summary["complete"]] == ["t009.png", "t010.png"]
    assert not summary["failed"]
    m = json.loads((tmp_path / "out" / "t009" / "metrics.json").read_text())
    assert m["input"]["flat_field"] is True
    assert m["input"]["frames"]["white"].endswith("radiometry_frame.png")
    assert m["input"]["frames"]["dark"].endswith("dark_frame.tif")

    (root / "flat_field.png").write_bytes((root / "radiometry_frame.png").read_bytes())
    with pytest.raises(InputError, match="several white frames"):  # which one? only --white can say
        run_batch(root, tmp_path / "out2", settings, workers=1)
    chosen = RunSettings(method="cost-volume", method_options={"n_labels": 21}, progress=False,
                         white=str(root / "flat_field.png"))
    summary = run_batch(root, tmp_path / "out3", chosen, workers=1)
    assert len(summary["complete"]) == 2  # neither white frame became an input
    (root / "flat_field.png").unlink()

    (root / "t010.png").unlink()  # one EIA beside its frames: one capture, decoded with them
    assert detect_input(root) == "capture"
    res = run(root, tmp_path / "single", settings)
    assert res.metrics["input"]["frames"]["white"].endswith("radiometry_frame.png")
    assert res.metrics["input"]["flat_field"] is True
    assert res.metrics["optics"]["source"] == "none (depth in pixels)"
    # a README with the microscope's optical parameters beside it: metric depth without --optics
    (root / "README").write_text("SUMMARY OF OPTICAL PARAMETERS\n\npixel-size 1.0 um\npitch 7 um\n"
                                 "focal-length 80 um\nmagnification 10 x\n")
    res = run(root, tmp_path / "with_readme", settings)
    assert res.metrics["optics"]["source"].startswith("found with the input") and "README" in res.metrics["optics"]["source"]
    assert res.metrics["depth"]["unit"] == "um" and res.metrics["optics"]["pitch_um"] == 7.0
    (root / "t009.png").unlink()
    with pytest.raises(InputError, match="calibration frames only"):
        detect_input(root)


def test_generic_view_folder_without_optics_gives_depth_in_pixels(tmp_path):
    from iimdepth.io.images import write_image
    from iimdepth.synth import generate

    lf = generate(11, size=24, views=9, disparity_range=(-1.0, 1.0))
    folder = tmp_path / "views"
    folder.mkdir()
    for v in range(9):
        for u in range(9):
            write_image(folder / f"scene_{v + 1:02d}_{u + 1:02d}.png", lf.views[v, u])
    assert detect_input(folder) == "views"
    res = run(folder, tmp_path / "out", RunSettings(method="cost-volume", method_options={"n_labels": 21},
                                                    progress=False))
    m = res.metrics
    assert m["input"]["kind"] == "views" and m["optics"]["kind"] == "pixels" and m["depth"]["unit"] == "px"
    assert m["optics"]["source"] == "none (depth in pixels)"
    np.testing.assert_allclose(res.depth, -res.disparity)
    assert m["ground_truth"] is None


def test_batch_workers_share_the_cores(monkeypatch):
    """Each pool process gets cores // processes threads (OMP_NUM_THREADS before torch is imported)."""
    import cv2

    from iimdepth.batch import _init_batch_worker

    before = cv2.getNumThreads()
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    try:
        _init_batch_worker(1)
        assert os.environ["OMP_NUM_THREADS"] == "1" and cv2.getNumThreads() == 1
    finally:
        cv2.setNumThreads(before)


def test_captures_sharing_a_white_frame_fit_its_lattice_once(tmp_path, monkeypatch):
    """A series with one white frame: the lattice is fitted on the first capture and reused (same views),
    and fitted again when the white frame file changes."""
    from iimdepth import pipeline
    from iimdepth.iim import grid

    monkeypatch.setattr(pipeline, "_LATTICES", {})
    fits = []
    real = grid.estimate_lattice
    monkeypatch.setattr(grid, "estimate_lattice", lambda *a, **k: fits.append(1) or real(*a, **k))
    root = _eia_series(tmp_path / "series", (3, 4), dark=None)
    paths, white = [root / "eia3.png", root / "eia4.png"], root / "white.png"
    settings = RunSettings(white=str(white), progress=False)
    first = pipeline.load_input(paths[0], settings)
    again = pipeline.load_input(paths[0], settings)
    pipeline.load_input(paths[1], settings)
    assert len(fits) == 1
    np.testing.assert_array_equal(first.lightfield.views, again.lightfield.views)
    assert first.info["lattice"] == again.info["lattice"]
    os.utime(white, ns=(1, 1))  # the white frame changed on disk: fitted again
    pipeline.load_input(paths[0], settings)
    assert len(fits) == 2


def test_ground_truth_beyond_the_search_range_is_warned_about():
    """A simulated capture whose GT reaches beyond the +-1 px searched on captures: run says so (the
    estimate would pile up inside the range); within it, or a method without a range: nothing."""
    from iimdepth.classical.cost_volume import StarCostVolume
    from iimdepth.lightfield import LightField
    from iimdepth.pipeline import ground_truth_beyond_range

    views = np.zeros((9, 9, 8, 8, 1), np.float32)
    gt = np.linspace(-2.9, 0.6, 64, dtype=np.float32).reshape(8, 8)
    narrow = StarCostVolume(disparity_range=(-1.0, 1.0))
    note = ground_truth_beyond_range(LightField(views, disparity=gt), narrow)
    assert note is not None and "-2.90 .. 0.60" in note and "-o disparity_range" in note
    assert ground_truth_beyond_range(LightField(views, disparity=np.clip(gt, -1, 1)), narrow) is None
    assert ground_truth_beyond_range(LightField(views, disparity=gt), object()) is None
    # refined-cv searches through its base cost volume: its range is that one's (it was not warned about)
    from iimdepth.methods import get_method

    refined = get_method("refined-cv", disparity_range=(-1.0, 1.0))
    assert refined.disparity_range == (-1.0, 1.0)
    assert "lies outside the searched -1 .. 1" in ground_truth_beyond_range(LightField(views, disparity=gt), refined)


def test_run_settings_check_types_and_take_numpy_numbers():
    """API use: a string flag is no boolean ('no' would filter), bools are no counts, numpy numbers are
    numbers, and run wants a RunSettings, not a dict."""
    from iimdepth.errors import InputError

    for kwargs, message in ((dict(wmf="no"), "wmf must be True or False"), (dict(interval=True), "whole number"),
                            (dict(wmf_sigma="a"), "must be a number"), (dict(pattern=5), "must be a string"),
                            (dict(balance="yes"), "balance .* must be one of auto, on, off")):
        with pytest.raises(InputError, match=message):
            RunSettings(**kwargs)
    s = RunSettings(n_views=np.int64(9), interval=np.int64(2), min_signal=np.float32(0.25))
    assert (type(s.n_views), type(s.interval), type(s.min_signal)) == (int, int, float)
    with pytest.raises(InputError, match="settings must be a RunSettings"):
        run(None, "unused_out", {"method": "cost-volume"})


def test_the_dense_cloud_is_capped_unless_levels_are_given():
    from iimdepth.pipeline import MAX_DENSE_POINTS, dense_levels

    assert dense_levels(512 * 512) == 2  # a benchmark scene: about 4.2 million points
    assert dense_levels(1500 * 1500) == 1  # 36 million at 2 levels (a 940 MB PLY): one level
    assert dense_levels(MAX_DENSE_POINTS // 16) == 2 and dense_levels(MAX_DENSE_POINTS // 16 + 1) == 1
    with pytest.raises(InputError, match="densify_levels"):
        RunSettings(densify_levels=0)


def test_a_filter_window_wider_than_half_the_view_is_warned_about(tmp_path):
    from iimdepth.io.hci import write_hci
    from iimdepth.pipeline import RunSettings, run, wide_filter_note
    from iimdepth.synth import generate

    assert wide_filter_note(9, (32, 40)).startswith("--wmf-radius 9 spans more than half of the 40x32 px views")
    assert wide_filter_note(8, (32, 40)) is None and wide_filter_note(2, (32, 40)) is None
    scene = write_hci(generate(1, size=32, views=9), tmp_path / "s")
    wide = run(scene, tmp_path / "o", RunSettings(method="epi-st", wmf_radius=12, progress=False))
    assert any("--wmf-radius 12 spans" in w for w in wide.metrics["input"]["warnings"])


def test_batch_output_folders_that_clash_with_the_inputs_are_handled(tmp_path):
    """Audit 2026-12-23: --out inside the input folder ran as an input on the rerun; --out equal to the
    input folder, or inside one of its inputs, is refused up front; an input named batch.json.png (its
    output folder: batch.json) crashed after all the work when the summary was written."""
    root = tmp_path / "captures"
    root.mkdir()
    _capture_folder(_specimen(6, size=24), root / "cap6", seed=6)
    settings = RunSettings(method="cost-volume", method_options={"n_labels": 25, "disparity_range": [-1.2, 1.2]},
                           progress=False)
    for out, message in ((root, "is the input folder"), (root / "cap6" / "res", "lies inside the input")):
        with pytest.raises(InputError, match=message):
            run_batch(root, out, settings, workers=1)
    first = run_batch(root, root / "results", settings, workers=1)
    again = run_batch(root, root / "results", settings, workers=1)
    assert [Path(r["input"]).name for r in first["complete"]] == ["cap6"]
    assert [Path(r["input"]).name for r in again["skipped"]] == ["cap6"] and not again["failed"]
    import shutil

    shutil.copytree(root / "cap6", root / "batch.json")
    with pytest.raises(InputError, match="batch.json, the batch summary's name"):
        run_batch(root, tmp_path / "out", settings, workers=1)


@pytest.mark.slow
def test_a_worker_that_dies_fails_only_its_own_capture(tmp_path, monkeypatch):
    """A dead worker breaks the whole process pool: the other captures then run again on a fresh pool,
    and where that breaks too, one per pool, so that only the capture that killed its worker fails
    (audit 2026-12-23: one kill -9 failed 5 of 6)."""
    from iimdepth.io.atomic import KILL_ENV

    root = tmp_path / "captures"
    root.mkdir()
    for seed in (6, 7, 8):
        _capture_folder(_specimen(seed, size=24), root / f"cap{seed}", seed=seed)
    monkeypatch.setenv(KILL_ENV, "batch-job:cap7")  # the spawned workers inherit it
    settings = RunSettings(method="cost-volume", method_options={"n_labels": 25, "disparity_range": [-1.2, 1.2]},
                           progress=False)
    summary = run_batch(root, tmp_path / "out", settings, workers=2)
    assert [Path(r["input"]).name for r in summary["complete"]] == ["cap6", "cap8"]
    assert [Path(r["input"]).name for r in summary["failed"]] == ["cap7"]
    assert "worker crashed" in summary["failed"][0]["error"]
    assert is_finished(tmp_path / "out" / "cap6") and is_finished(tmp_path / "out" / "cap8")


def test_the_disparity_figures_share_a_scale_that_holds_the_ground_truth():
    """A GT beyond the estimate (a capture searched at -1..1 px whose GT reaches 3 px) was painted on the
    estimate's scale: 91 % of it clipped (audit 2026-12-23)."""
    from iimdepth.pipeline import shared_colour_range

    rng = np.random.default_rng(0)
    est = rng.uniform(-1, 1, (64, 64)).astype(np.float32)
    gt = rng.uniform(-2.8, 3.0, (64, 64)).astype(np.float32)
    lo, hi = shared_colour_range(est, est, gt)
    assert lo < -2.5 and hi > 2.8  # the estimate alone: -0.99 .. 0.99
    assert shared_colour_range(est, est, None) == shared_colour_range(est, est)
    assert shared_colour_range(np.full((4, 4), np.nan, np.float32), None) is None


def test_run_on_one_image_takes_the_frames_beside_it(tmp_path):
    """`run eia.png` decoded without the white and dark frames beside it, while `run` on its folder, a batch
    of the folder and the napari reader used them: two maps of one capture (2026-12-23). Given frames win."""
    from iimdepth.io.inputs import default_input
    from iimdepth.io.pfm import read_pfm

    sample = default_input()
    settings = RunSettings(method="cost-volume", progress=False)
    one = run(sample / "eia.png", tmp_path / "one", settings).metrics
    assert [Path(one["input"]["frames"][k]).name for k in ("white", "dark")] == ["white.png", "dark.png"]
    run(sample, tmp_path / "folder", settings)
    np.testing.assert_array_equal(read_pfm(tmp_path / "one" / "disparity.pfm"),
                                  read_pfm(tmp_path / "folder" / "disparity.pfm"))
    given = run(sample / "eia.png", tmp_path / "given", RunSettings(method="cost-volume", dark=str(sample / "dark.png"),
                                                                    white=str(sample / "white.png"), progress=False))
    assert given.metrics["input"]["fingerprint"] == one["input"]["fingerprint"]  # the same files either way


def test_optics_that_flatten_the_relief_are_warned_about():
    """sensor_size_mm = 1e-300 in a cfg mapped every disparity onto one depth without a word."""
    from iimdepth.pipeline import flat_depth_note

    disp = np.linspace(-2, 3, 100, dtype=np.float32).reshape(10, 10)
    assert "disparities of -2 .. 3 px onto one depth (6.123 m)" in flat_depth_note(disp, np.full_like(disp, 6.123), "m")
    assert flat_depth_note(disp, 5.0 + disp * 0.01, "m") is None  # a relief, however shallow
    assert flat_depth_note(np.full_like(disp, 1.0), np.full_like(disp, 6.0), "m") is None  # a flat scene is flat
