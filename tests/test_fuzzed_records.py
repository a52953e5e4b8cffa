"""Records edited by hand or by a fuzzer: each reader names the file and the field, never a traceback or a hang.

The cases are what a fuzzer of the readers found: numbers beyond a float's range (a 400-digit integer is
valid JSON and TOML and overflowed ``math.isfinite``), integers of over 4300 digits (Python's int() refuses
them with a ValueError that is not a JSONDecodeError), nesting deep enough for a RecursionError, lists where
objects belong, and header fields that are words.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from iimdepth.errors import InputError

HUGE = 10**400                       # valid JSON / TOML, above the largest float
TOO_LONG = "1" * 5000                # int() refuses over 4300 digits: a ValueError
DEEP = "[" * 100_000 + "]" * 100_000  # RecursionError in json.loads


# -- lattice.json --------------------------------------------------------------------------------------


def _lattice_dict(**changes):
    from iimdepth.iim.grid import Lattice

    d = Lattice(pitch_x=9.0, pitch_y=9.0, rotation_deg=0.0, offset=(4.0, 4.0), n_lenses=(10, 10),
                image_shape=(90, 90)).to_dict()
    d.update(changes)
    return d


def test_a_written_lattice_reads_back():
    from iimdepth.iim.grid import Lattice

    d = _lattice_dict(distortion={"degree": 1, "centre": [45.0, 45.0], "scale": 45.0,
                                  "cx": [0.0, 0.1, 0.0], "cy": [0.0, 0.0, 0.1]})
    lat = Lattice.from_dict(json.loads(json.dumps(d)))
    assert (lat.pitch_x, tuple(lat.n_lenses), lat.distortion["degree"]) == (9.0, (10, 10), 1)


@pytest.mark.parametrize("changes, field", [
    ({"pitch_x": float("inf")}, "pitch_x"),
    ({"pitch_y": "9"}, "pitch_y"),
    ({"rotation_deg": True}, "rotation_deg"),
    ({"skew_deg": HUGE}, "skew_deg"),
    ({"residual_px": -1.0}, "residual_px"),
    ({"offset": [1.0]}, "offset"),
    ({"n_lenses": [10.5, 10]}, "n_lenses"),
    ({"n_lenses": [10**9, 10]}, "n_lenses"),  # more lenses than a 90 px image holds
    ({"image_shape": [-1, 90]}, "image_shape"),
    ({"distortion": [1, 2]}, "distortion"),
    ({"distortion": {"degree": 10**20, "centre": [0, 0], "scale": 1, "cx": [], "cy": []}}, "distortion"),
    ({"distortion": {"degree": 1, "centre": [0, 0], "scale": 1, "cx": [0, 0], "cy": [0, 0, 0]}}, "distortion"),
    ({"distortion": {"degree": 1, "centre": [0, 0], "scale": 0, "cx": [0] * 3, "cy": [0] * 3}}, "distortion"),
])
def test_a_lattice_field_no_fit_writes_is_refused_by_name(changes, field):
    from iimdepth.iim.grid import Lattice

    t = time.perf_counter()
    with pytest.raises(InputError, match=f"lattice description: {field} must be"):
        Lattice.from_dict(_lattice_dict(**changes))
    assert time.perf_counter() - t < 1.0  # a degree of 1e20 is refused, not evaluated


@pytest.mark.parametrize("text", [DEEP, '"a lattice"', "[1, 2]"])
def test_a_lattice_file_that_is_not_an_object_is_refused(text, tmp_path):
    from iimdepth.iim.grid import Lattice

    p = tmp_path / "lattice.json"
    p.write_text(text)
    with pytest.raises(InputError, match="lattice"):
        Lattice.load(p)


# -- capture.json --------------------------------------------------------------------------------------


@pytest.fixture()
def capture_folder(tmp_path):
    from iimdepth.iim.simulate import simulate_capture
    from iimdepth.io.capture import write_capture
    from iimdepth.synth import generate

    lf = generate(3, size=24, views=9, family="specimen", disparity_range=(-1.0, 1.0), supersample=1)
    return write_capture(simulate_capture(lf, seed=3), tmp_path / "capture")


def _edit_capture(folder, edit):
    p = folder / "capture.json"
    if callable(edit):
        desc = json.loads(p.read_text())
        edit(desc)
        p.write_text(json.dumps(desc))
    else:
        p.write_text(edit)


@pytest.mark.parametrize("edit, words", [
    (lambda d: d.setdefault("meta", {}).update(source=[1, 2]), "meta.source must be an object"),
    (lambda d: d.setdefault("meta", {}).update(frame_scaling="x"), "meta.frame_scaling must be an object"),
    (lambda d: d.setdefault("meta", {}).update(white_level=HUGE), "meta.white_level must be a positive number"),
    (lambda d: d.setdefault("meta", {}).update(white_level=1e300), "meta.white_level must be a positive number up"),
    ('{"eia": "eia.png", "meta": {"white_level": ' + TOO_LONG + "}}", "not valid JSON"),
    (DEEP, "nested too deeply"),
])
def test_a_capture_json_edited_by_hand_is_refused_by_field(edit, words, capture_folder):
    from iimdepth.io.capture import read_capture

    _edit_capture(capture_folder, edit)
    with pytest.raises(InputError, match=words) as e:
        read_capture(capture_folder)
    assert "capture.json" in str(e.value)


@pytest.mark.parametrize("entry, words", [(".", "not a file"), ("capture.json", "cannot read image"),
                                          ("gone.png", "no such file")])
def test_a_capture_json_naming_no_image_says_which_entry(entry, words, capture_folder):
    from iimdepth.io.capture import read_capture

    _edit_capture(capture_folder, lambda d: d.update(eia=entry))
    with pytest.raises(InputError, match=f"capture.json: its 'eia' is '{entry}': .*{words}"):
        read_capture(capture_folder)


# -- parameters.cfg of an HCI folder -------------------------------------------------------------------


@pytest.fixture()
def hci_folder(tmp_path):
    from iimdepth.io.hci import write_hci
    from iimdepth.synth import generate

    return write_hci(generate(0, size=24, views=9, disparity_range=(-1.0, 1.0), supersample=1), tmp_path / "scene")


def _set_cfg(folder, key, value):
    p = folder / "parameters.cfg"
    lines = [f"{key} = {value}" if line.split("=")[0].strip() == key else line for line in p.read_text().splitlines()]
    p.write_text("\n".join(lines) + "\n")


def test_a_percent_sign_in_a_cfg_value_is_text(hci_folder):
    from iimdepth.io.hci import read_cfg

    p = hci_folder / "parameters.cfg"
    p.write_text(p.read_text() + "\n[notes]\ncomment = lit at 100% power\n")
    assert read_cfg(p)["notes"]["comment"] == "lit at 100% power"


def test_a_cfg_number_beyond_a_float_is_refused_as_not_finite(hci_folder):
    from iimdepth.io.hci import read_cfg, read_hci

    _set_cfg(hci_folder, "baseline_mm", "1" + "0" * 400)
    with pytest.raises(InputError, match="baseline_mm must be a finite number"):
        read_cfg(hci_folder / "parameters.cfg")
    with pytest.raises(InputError, match="baseline_mm must be a finite number"):
        read_hci(hci_folder)


def test_a_cfg_grid_far_larger_than_the_views_is_refused_at_once(hci_folder):
    from iimdepth.io.hci import read_hci

    _set_cfg(hci_folder, "num_cams_x", "99999999999")
    t = time.perf_counter()
    with pytest.raises(InputError, match="views missing for a"):
        read_hci(hci_folder)
    assert time.perf_counter() - t < 5.0  # counted from the views found, not enumerated


# -- napari-LF metadata, README optics, optics tables ----------------------------------------------------


def _napari_metadata(folder, text):
    (folder / "metadata.txt").write_text(text)
    return folder / "metadata.txt"


@pytest.mark.parametrize("text, words", [
    (json.dumps({"calibrate": {"ulens_pitch": 1.0}}).replace("1.0", "1" + "0" * 400), "ulens_pitch must be a positive"),
    ('{"calibrate": {"ulens_pitch": ' + TOO_LONG + "}}", "invalid JSON"),
    (DEEP, "nested too deeply"),
])
def test_napari_lf_metadata_beyond_reason_is_refused(text, words, tmp_path):
    from iimdepth.io.napari_lf import read_lf_metadata

    with pytest.raises(InputError, match=words):
        read_lf_metadata(_napari_metadata(tmp_path, text))


def test_a_readme_giving_a_field_twice_with_two_values_is_refused(tmp_path):
    from iimdepth.io.optics_meta import readme_optics

    section = ("SUMMARY OF OPTICAL PARAMETERS\n-----\n\npixel-size 4.55 um\npitch 125 um\nfocal-length 2433 um\n"
               "magnification 20 x\nna 0.5\nmedium-index 1.33\n")
    (tmp_path / "same").write_text(section + "pitch 125 um\n")
    assert readme_optics(tmp_path / "same")["pitch_um"] == 125.0  # said twice alike: fine
    (tmp_path / "README").write_text(section + "pitch 150 um\n")
    with pytest.raises(InputError, match="pitch is given twice, as 125.0 um and 150.0 um"):
        readme_optics(tmp_path / "README")


def test_an_optics_value_beyond_a_float_is_refused():
    from iimdepth.optics import IIMOptics

    with pytest.raises(InputError, match="pitch_um must be a positive number"):
        IIMOptics(pitch_um=HUGE, f_mla_um=2433.0, f_camera_mm=50.0, gap_mm=2.5, sensor_pixel_um=4.55,
                  objective_magnification=20.0)


def test_a_toml_integer_too_long_or_nesting_too_deep_is_refused(tmp_path):
    from iimdepth.io.tomlfile import read_toml

    (tmp_path / "long.toml").write_text(f"x = {TOO_LONG}\n")
    with pytest.raises(InputError, match="long.toml: not a valid TOML file"):
        read_toml(tmp_path / "long.toml")
    (tmp_path / "deep.toml").write_text("x = " + "[" * 50_000 + "]" * 50_000 + "\n")
    with pytest.raises(InputError, match="deep.toml: not a valid TOML file"):
        read_toml(tmp_path / "deep.toml")


# -- PFM headers ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("head, words", [
    (b"Pf\n", "lacks the width, height and scale"),
    (b"Pf\n4 x\n-1.0\n", "width and height must be whole numbers"),
    (b"Pf\n4 4\nnan\n", "scale must be a non-zero finite number, got 'nan'"),
    (b"Pf\n4 4\n1_0\n", "scale must be a non-zero finite number, got '1_0'"),
    (b"Pf\n4 4\n-1e999\n", "scale must be a non-zero finite number"),
])
def test_a_pfm_header_with_words_for_numbers_is_named(head, words, tmp_path):
    from iimdepth.io.pfm import read_pfm

    p = tmp_path / "map.pfm"
    p.write_bytes(head + b"\x00" * 64)
    with pytest.raises(InputError, match=words):
        read_pfm(p)


def test_a_pfm_still_reads_back(tmp_path):
    from iimdepth.io.pfm import read_pfm, write_pfm

    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    np.testing.assert_array_equal(read_pfm(write_pfm(tmp_path / "a.pfm", a)), a)


# -- info on a record edited by hand -------------------------------------------------------------------


def test_info_refuses_a_decode_record_with_lists_for_numbers(tmp_path):
    from iimdepth.commands.info import _describe_decode_record

    good = {"views_per_lens": [9, 9], "roi_views": 7, "star_interval": 1, "written_views": [7, 7],
            "frames": {"white": None, "dark": None}}
    (tmp_path / "decode.json").write_text(json.dumps(good))
    assert "9x9 views per lens, 7x7 usable" in _describe_decode_record(tmp_path / "decode.json")[0]
    (tmp_path / "decode.json").write_text(json.dumps({**good, "roi_views": [7], "frames": "white.png"}))
    with pytest.raises(InputError, match=r"roi_views \[7\]; frames 'white.png'"):
        _describe_decode_record(tmp_path / "decode.json")


def test_a_stray_file_named_like_a_view_is_named_not_enumerated(hci_folder, tmp_path):
    """A screenshot named with its date and time beside 9x9 views spans a 20240102 x 123457 grid: counted
    and named at once (listing its holes took all memory)."""
    import shutil

    from iimdepth.io.views import read_view_folder

    grid = tmp_path / "grid"
    grid.mkdir()
    for v in range(9):
        for u in range(9):
            shutil.copy(hci_folder / f"input_Cam{9 * v + u:03d}.png", grid / f"view_{v:02d}_{u:02d}.png")
    assert read_view_folder(grid).views.shape[:2] == (9, 9)
    shutil.copy(hci_folder / "input_Cam000.png", grid / "Screenshot_20240101_123456.png")
    t = time.perf_counter()
    with pytest.raises(InputError, match=r"2498782272532 view\(s\) missing from the 20240102x123457 grid: "
                                         r"\(v=0, u=9\).*because of Screenshot_20240101_123456.png"):
        read_view_folder(grid)
    assert time.perf_counter() - t < 5.0


# -- training configs ------------------------------------------------------------------------------------


@pytest.mark.parametrize("raw, words", [
    ({"train": {"lr": HUGE}}, r"\[train\]: lr must be a positive number"),
    ({"augment": {"gamma": [1, HUGE]}}, r"\[augment\]: gamma must be"),
    ({"data": {"sources": [{"kind": "synthetic", "count": 1, "weight": HUGE}]}}, r"#1: weight must be > 0"),
    ({"data": {"sources": [{"kind": "synthetic", "count": 1, "disparity_range": [-HUGE, 1]}]}}, "disparity_range"),
])
def test_a_training_config_number_beyond_a_float_is_refused_by_key(raw, words, tmp_path):
    """TOML reads a 400-digit integer; math.isfinite raised OverflowError on it (a traceback)."""
    from iimdepth.train.config import config_from_dict

    with pytest.raises(InputError, match=words):
        config_from_dict(raw, base=tmp_path)
