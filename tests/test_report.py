"""report.html: self-contained, every number present, escaping, small figures enlarged, atomic writes."""

from __future__ import annotations

import base64
import re

import numpy as np
import pytest

from iimdepth.errors import InputError
from iimdepth.report import FIGURES, _png_size, build_report, write_report


def _result(path="/data/<cap>&1"):
    return {
        "status": "complete",
        "iimdepth_version": "0.1.0",
        "input": {"path": path, "kind": "capture", "bundled_default": False, "grid": [17, 17], "size": [29, 31],
                  "lattice": {"pitch_x": 27.57}},
        "method": {"name": "cost-volume", "choice": "requested", "interval": 2, "n_views": 9, "options": {}},
        "wmf": {"applied": True, "radius": 2, "sigma": 25.5},
        "optics": {"source": "found with the input", "unit": "um", "kind": "iim", "name": "antleg",
                   "pitch_um": 125.0, "derived": {"lens_pitch_px": 27.47}},
        "disparity_px": {"raw": {"min": -0.3, "max": 0.2}, "filtered": {"min": -0.25, "max": 0.12}},
        "depth": {"unit": "um", "min": -26.3, "max": 55.0},
        "point_cloud": {"points": 899, "dense_points": 13000, "densify_ratio": 14.46, "render_z_exaggeration": 2.0},
        "metrics": {"discrete_entropy_depth": 6.74952, "discrete_entropy_depth_raw": 7.2744,
                    "psd_centre_view": 5.41805, "psd_render_top": 5.84995,
                    "psd_renders": {"top": 5.84995, "oblique": 7.2087, "side": 7.3249}},
        "ground_truth": {"raw": {"mse_x100": 1.5, "badpix_0.07": 30.0}, "filtered": {"mse_x100": 1.2, "badpix_0.07": 25.0}},
        "timings_s": {"load": 1.19, "estimate": 0.07, "total": 3.06},
        "settings": {"method": None, "wmf": True},
        "outputs": {"cloud_ply": "cloud.ply"},
    }


def _png(path, h, w):
    from iimdepth.io.images import write_image

    write_image(path, np.linspace(0, 1, h * w * 3, dtype=np.float32).reshape(h, w, 3))


def test_report_holds_numbers_figures_and_escapes(tmp_path):
    _png(tmp_path / "centre_view.png", 29, 31)  # tiny: enlarged in the page
    _png(tmp_path / "render_top.png", 480, 480)
    _png(tmp_path / "depth_colour.png", 300, 400)
    html = build_report(_result(), tmp_path)
    assert html.startswith("<!DOCTYPE html>") and html.rstrip().endswith("</html>")
    # figures embedded, nothing referenced outside the page
    imgs = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', html)
    assert len(imgs) == 3
    assert base64.b64decode(imgs[0]) == (tmp_path / "centre_view.png").read_bytes()
    assert not re.search(r'(src|href)="(?!data:)', html)
    # the tiny centre view is shown enlarged by an integer factor, pixels kept sharp
    assert 'style="width:279px;image-rendering:pixelated"' in html  # 31 px * 9
    # numbers: entropy, PSDs, GT metrics, timings, densification, exaggeration
    for text in ("6.74952", "5.41805", "5.84995", "7.2087", "1.5", "25", "1.19", "14.46", "13,000", "27.47",
                 "depth x2"):
        assert text in html, text
    assert "Depth from the optics [um]" in html
    # the path is escaped
    assert "/data/&lt;cap&gt;&amp;1" in html and "<cap>" not in html


def test_report_without_figures_or_gt():
    r = _result()
    r["ground_truth"] = None
    html = build_report(r)
    assert "Against ground truth" not in html and "<img" not in html
    assert "6.74952" in html


def test_report_shows_the_inputs_warnings_first():
    """What run prints as 'warning:' (e.g. a lens pitch that disagrees with the optics) is on the page too,
    above the summary, escaped; no box without warnings."""
    r = _result()
    assert "Warnings" not in build_report(r)
    r["input"]["warnings"] = ["measured lens pitch 27.1 px differs from the optics' <26.0> px by 4.2 %"]
    html = build_report(r)
    assert "<b>Warnings</b>" in html and "&lt;26.0&gt; px by 4.2 %" in html
    assert html.index("Warnings") < html.index("<h2>Summary</h2>")


def test_report_of_a_path_that_is_not_utf8(tmp_path):
    """A Linux folder name need not be UTF-8 (Python holds its bytes as surrogates): the page is written,
    the name shown with U+FFFD."""
    import os

    r = _result()
    r["input"]["path"] = os.fsdecode(b"/data/bad\xff\xfename")
    path = write_report(tmp_path / "report.html", r)
    text = path.read_text(encoding="utf-8")
    assert "bad\ufffd\ufffdname" in text


def test_write_report_atomic(tmp_path):
    p = write_report(tmp_path / "sub" / "report.html", _result(), None)
    assert p.read_text(encoding="utf-8").startswith("<!DOCTYPE html>")
    assert not list((tmp_path / "sub").glob(".*part*"))


def test_png_size_and_bad_input(tmp_path):
    _png(tmp_path / "a.png", 7, 11)
    assert _png_size((tmp_path / "a.png").read_bytes()) == (11, 7)
    assert _png_size(b"GIF89a") is None
    with pytest.raises(InputError, match="dict"):
        build_report(["not", "a", "dict"])
    assert {name for name, _ in FIGURES} >= {"centre_view.png", "render_side.png", "disparity_colour.png"}


def test_report_names_the_compute_path_depth_stats_and_what_a_run_without_optics_shows(tmp_path):
    r = _result()
    r["depth"].update(mean=12.5, median=11.25)
    r["compute"] = {"network": True, "device": "cpu", "precision": "fp32", "isa": "AVX2", "threads": 2,
                    "bf16_kernels": False, "bf16_fast": False, "forced_fp32": False, "torch": "2.13.0+cpu",
                    "weights": {"file": "cnn3d2d.safetensors"}}  # as metrics.json records it
    r["consistency"] = {"heldout_views_mae": None, "pixels": 9216, "reason": "reads every view"}
    html = build_report(r)
    assert "cpu, fp32, ISA AVX2 (bf16: no kernels), 2 thread(s), torch 2.13.0+cpu; weights cnn3d2d.safetensors" in html
    assert "12.5" in html and "11.25" in html
    assert "pixels scored" not in html  # no score, so no count of scored pixels beside it
    _png(tmp_path / "depth_colour.png", 30, 30)
    r["optics"] = {"kind": "pixels", "unit": "px", "name": "uncalibrated (pixels)", "source": "none"}
    assert "Depth without optics: the negated disparity [px]" in build_report(r, tmp_path)
    r["timings_s"] = {"load": 1.25, "estimate": 2.5, "report": None}  # as run writes it: no total yet
    assert "sum of the stages above" in build_report(r) and "3.75" in build_report(r)


def test_report_shows_the_filter_radius_searched_range_weights_and_what_the_clouds_leave_out():
    """Numbers metrics.json held and the page did not (audit 2026-12-23)."""
    r = _result()
    r["method"]["defaults_for_captures"] = {"disparity_range": [-1.0, 1.0]}
    r["point_cloud"].update(pixels_left_out=5717, min_signal=0.15, dark_field=True, pixels_without_depth=3)
    r["compute"] = {"network": True, "device": "cpu", "precision": "fp32", "isa": "AVX2", "threads": 2,
                    "bf16_kernels": False, "bf16_fast": False, "forced_fp32": False, "torch": "2.13.0+cpu",
                    "weights": {"file": "cnn3d2d.safetensors", "choice": "auto: the paper's network",
                                "validation": {"mse_x100": 15.94, "badpix_0.07": 60.5, "step": 6500, "of_steps": 6500}}}
    html = build_report(r)
    assert "on (radius 2 px, guide sigma 25.5 grey levels)" in html
    assert "-1 .. 1 (the default on captures)" in html
    assert ("cnn3d2d.safetensors (auto: the paper&#x27;s network); MSE x100 15.94, BadPix(0.07) 60.5 % in its last "
            "validation (step 6500, the saved state)") in html
    assert "5,717 (below 0.15 of the way from background to signal (dark-field input)" in html
    r["method"]["options"] = {"disparity_range": [-2, 2]}
    assert "-2 .. 2 (given)" in build_report(r)
    r["wmf"]["applied"] = False
    assert "<td>weighted median filter</td><td>off</td>" in build_report(r)
