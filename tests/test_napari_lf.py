"""napari-LF's metadata.txt: frames, light field and optics of a capture folder."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from iimdepth.errors import InputError
from iimdepth.io.capture import napari_lf_files
from iimdepth.io.napari_lf import find_lf_metadata, read_lf_metadata
from iimdepth.io.optics_meta import readme_optics
from iimdepth.optics import optics_from_dict

#: The antleg README's numbers in napari-LF's keys (pixel-size 4.55 um, pitch 125 um, focal-length 2433 um,
#: 20x, NA 0.5, tube lens 180 mm, 510 nm, n = 1.33), plus keys iimdepth ignores.
ANTLEG_CALIBRATE = {
    "ulens_pitch": 125.0, "pixel_size": 4.55, "ulens_focal_length": 2433.0, "ulens_focal_distance": 2433.0,
    "objective_magnification": 20, "objective_na": 0.5, "tubelens_focal_length": 180.0,
    "center_wavelength": 510.0, "medium_index": 1.33, "num_slices": 10, "ulens_profile": "rect",
}


def write_metadata(folder, *, light_field="leg.png", white="rad.png", dark="bias_off.tif", **calibrate):
    cal = {"radiometry_frame_file": white, "dark_frame_file": dark, "output_filename": "calibration.lfc",
           **ANTLEG_CALIBRATE, **calibrate}
    doc = {"main": {"comments": ""}, "calibrate": cal,
           "rectify": {"input_file": light_field, "calibration_file": None},
           "deconvolve": {"input_file": light_field, "solver": "rl"}, "hw": {"gpu_id": "none"}}
    (folder / "metadata.txt").write_text(json.dumps(doc, indent=4))
    return folder / "metadata.txt"


def _images(folder, *names):
    from iimdepth.io.images import write_image

    for n in names:
        write_image(folder / n, np.zeros((8, 8), np.uint16), bits=16)


def test_metadata_names_frames_light_field_and_optics(tmp_path):
    _images(tmp_path, "leg.png", "rad.png", "bias_off.tif")
    meta = read_lf_metadata(write_metadata(tmp_path))
    assert (meta.light_field.name, meta.white.name, meta.dark.name) == ("leg.png", "rad.png", "bias_off.tif")
    assert meta.recorded == {"tubelens_focal_length": 180.0, "center_wavelength": 510.0}
    o = optics_from_dict(meta.optics)
    assert (o.pitch_um, o.sensor_pixel_um, o.f_mla_um, o.objective_magnification, o.medium_index,
            o.numerical_aperture) == (125.0, 4.55, 2433.0, 20.0, 1.33, 0.5)
    assert o.lens_pitch_px == pytest.approx(125.0 / 4.55)
    assert napari_lf_files(tmp_path)[:3] == (meta.light_field, meta.white, meta.dark)
    assert find_lf_metadata(tmp_path).path == meta.path
    (tmp_path / "empty").mkdir()
    assert find_lf_metadata(tmp_path / "empty") is None


def test_metadata_optics_equal_the_readme_reader(tmp_path):
    """The same numbers through both readers give the same microscope (so the same depth)."""
    (tmp_path / "README").write_text("SUMMARY OF OPTICAL PARAMETERS\n-----\n\npixel-size 4.55 um\npitch 125 um\n"
                                     "focal-length 2433 um\nmagnification 20 x\nna 0.5\nmedium-index 1.33\n")
    _images(tmp_path, "leg.png", "rad.png", "bias_off.tif")
    a = optics_from_dict(read_lf_metadata(write_metadata(tmp_path)).optics)
    b = optics_from_dict(readme_optics(tmp_path / "README"))
    d = np.linspace(-1, 1, 7)
    np.testing.assert_allclose(a.depth_from_disparity(d, view_step_px=2.5), b.depth_from_disparity(d, view_step_px=2.5))
    assert (a.lens_pitch_px, a.lateral_um_per_px) == (b.lens_pitch_px, b.lateral_um_per_px)


def test_metadata_without_light_field_takes_the_one_other_image(tmp_path):
    _images(tmp_path, "leg.png", "rad.png", "bias_off.tif")
    meta = read_lf_metadata(write_metadata(tmp_path, light_field=None))
    assert meta.light_field is None and napari_lf_files(tmp_path)[0].name == "leg.png"
    _images(tmp_path, "leg2.png")
    assert napari_lf_files(tmp_path) is None  # a series sharing the frames: a batch (next test)
    # no frames, no light field, no optics: nothing to use (the folder reads as without the file)
    (tmp_path / "metadata.txt").write_text(json.dumps({"main": {}, "calibrate": {"radiometry_frame_file": ""}}))
    meta = read_lf_metadata(tmp_path / "metadata.txt")
    assert napari_lf_files(tmp_path) is None and meta.optics is None


@pytest.mark.parametrize("change, message", [
    ({"ulens_pitch": "125um"}, r"calibrate\.ulens_pitch must be a positive number \(um\), got '125um'"),
    ({"objective_magnification": -20}, r"calibrate\.objective_magnification must be a positive number"),
    ({"medium_index": True}, r"calibrate\.medium_index must be a positive number"),
    ({"pixel_size": None}, r"names some optical parameters but not pixel_size"),
    ({"white": "missing.tif"}, r"calibrate\.radiometry_frame_file names 'missing.tif', which is not a file"),
    ({"dark": 7}, r"calibrate\.dark_frame_file must be a file name, got 7"),
])
def test_bad_values_are_one_clear_error(tmp_path, change, message):
    _images(tmp_path, "leg.png", "rad.png", "bias_off.tif")
    frames = {k: change.pop(k) for k in ("white", "dark") if k in change}
    f = write_metadata(tmp_path, **frames, **change)
    with pytest.raises(InputError, match=message) as err:
        read_lf_metadata(f)
    assert str(err.value).startswith(str(f)) and "\n" not in str(err.value)


def test_not_json_and_not_an_object(tmp_path):
    (tmp_path / "metadata.txt").write_text("pitch = 125\n")
    with pytest.raises(InputError, match="invalid JSON"):
        read_lf_metadata(tmp_path / "metadata.txt")
    (tmp_path / "metadata.txt").write_text("[1, 2]")
    with pytest.raises(InputError, match="JSON object"):
        read_lf_metadata(tmp_path / "metadata.txt")
    (tmp_path / "metadata.txt").write_text('{"calibrate": [1]}')
    with pytest.raises(InputError, match="'calibrate' section must be an object"):
        read_lf_metadata(tmp_path / "metadata.txt")


def _antleg_crop(antleg_dir, folder, names: dict, rows=slice(800, 1400), cols=slice(1000, 1800)):
    """A crop of the shared antleg capture (about 22 x 29 lenses) under the file names `names`."""
    from iimdepth.io.images import read_raw, write_image

    folder.mkdir(parents=True)
    for src, dst in names.items():
        a = read_raw(antleg_dir / src)[rows, cols]
        if dst.endswith(".tif"):
            import tifffile

            tifffile.imwrite(folder / dst, a)
        else:
            write_image(folder / dst, a, bits=16)
    return folder


@pytest.mark.shared
@pytest.mark.slow
def test_napari_lf_folder_runs_like_the_readme_folder(antleg_dir, tmp_path):
    """run, decode and info on a napari-LF folder find its frames and optics in metadata.txt (names no
    other rule would recognise); the depth equals that of the same crop with the archive's README."""
    from click.testing import CliRunner

    from iimdepth.cli import cli
    from iimdepth.io.inputs import detect_input
    from iimdepth.pipeline import RunSettings, run

    files = ("light_field.png", "radiometry_frame.png", "dark_frame.tif")
    readme_dir = _antleg_crop(antleg_dir, tmp_path / "readme", dict(zip(files, files)))
    (readme_dir / "README").write_text((antleg_dir / "README").read_text())
    lfm_dir = _antleg_crop(antleg_dir, tmp_path / "lfm", dict(zip(files, ("leg.png", "rad.png", "df.tif"))))
    write_metadata(lfm_dir, dark="df.tif")
    assert detect_input(lfm_dir) == "capture"
    settings = RunSettings(method="cost-volume", render_size=64, densify_levels=1, progress=False)
    by_readme = run(readme_dir, tmp_path / "out_readme", settings)
    by_metadata = run(lfm_dir, tmp_path / "out_lfm", settings)
    m = by_metadata.metrics
    assert {k: Path(v).name for k, v in m["input"]["frames"].items()} == {"eia": "leg.png", "white": "rad.png",
                                                                          "dark": "df.tif"}
    assert m["optics"]["source"].endswith("metadata.txt)") and m["optics"]["unit"] == "um"
    assert by_readme.metrics["optics"]["source"].endswith("README)")
    np.testing.assert_array_equal(by_metadata.depth, by_readme.depth)
    assert float(np.ptp(by_metadata.depth)) > 10  # metric depth in um, no flags
    # metadata.txt outranks a README beside it, --optics outranks both
    (lfm_dir / "README").write_text((antleg_dir / "README").read_text().replace("pitch 125 um", "pitch 150 um"))
    from iimdepth.pipeline import load_input

    assert load_input(lfm_dir, settings).optics.pitch_um == 125.0
    r = CliRunner().invoke(cli, ["info", str(lfm_dir)])
    assert r.exit_code == 0, r.output
    assert "white frame: " in r.output and "rad.png" in r.output and "df.tif" in r.output
    assert "pitch 125 um" in r.output and "metadata.txt" in r.output
    r = CliRunner().invoke(cli, ["decode", str(lfm_dir), "--out", str(tmp_path / "dec")])
    assert r.exit_code == 0, r.output
    dec = json.loads((tmp_path / "dec" / "decode.json").read_text())
    assert Path(dec["frames"]["white"]).name == "rad.png" and dec["optics"]["file"].endswith("metadata.txt")
    # a bad value is one line and exit code 2
    write_metadata(lfm_dir, dark="df.tif", ulens_pitch=-125)
    r = CliRunner().invoke(cli, ["run", str(lfm_dir), "--out", str(tmp_path / "bad")])
    assert r.exit_code == 2 and "calibrate.ulens_pitch must be a positive number" in r.output
    assert len(r.output.strip().splitlines()) == 1 and not (tmp_path / "bad").exists()


def test_metadata_in_other_encodings_and_impossible_optics(tmp_path):
    """Audit 2026-12-23: a latin-1 metadata.txt raised UnicodeDecodeError, a UTF-8 byte-order mark was
    refused, and medium_index 0.5 or an NA above n were taken (depth 2.7x too small)."""
    _images(tmp_path, "leg.png", "rad.png", "bias_off.tif")
    path = write_metadata(tmp_path)
    text = path.read_text()
    path.write_bytes(b"\xef\xbb\xbf" + text.encode())  # a BOM: read as UTF-8
    assert optics_from_dict(read_lf_metadata(path).optics).medium_index == 1.33
    path.write_bytes(text.replace('"comments": ""', '"comments": "\xe9chantillon"').encode("latin-1"))
    with pytest.raises(InputError, match="not UTF-8 text"):
        read_lf_metadata(path)
    for bad, message in (({"medium_index": 0.5}, "no immersion medium"), ({"objective_na": 1.4}, "exceeds the medium")):
        write_metadata(tmp_path, **bad)
        with pytest.raises(InputError, match=message):
            optics_from_dict(read_lf_metadata(tmp_path / "metadata.txt").optics)
    write_metadata(tmp_path, objective_na=1.4, medium_index=1.52)  # an oil objective
    assert optics_from_dict(read_lf_metadata(tmp_path / "metadata.txt").optics).numerical_aperture == 1.4


def test_a_napari_lf_series_runs_as_a_batch_with_its_frames_and_optics(tmp_path):
    """A napari-LF folder whose metadata.txt names the frames and optics but no light field, with several
    captures: each runs with those frames and optics (audit 2026-12-23: refused as a whole, and one image
    of it run alone ignored the metadata's optics)."""
    import shutil

    from iimdepth.batch import run_batch
    from iimdepth.iim.simulate import simulate_capture
    from iimdepth.io.images import write_image
    from iimdepth.io.inputs import detect_input
    from iimdepth.pipeline import RunSettings, run
    from iimdepth.synth import generate

    cap = simulate_capture(generate(3, size=24, views=9, family="specimen", disparity_range=(-1, 1)), seed=3)
    for name, a in (("t001.png", cap.eia), ("rad.png", cap.white), ("bias_off.png", cap.dark)):
        write_image(tmp_path / name, np.rint(a).astype(np.uint16), bits=16)
    shutil.copy(tmp_path / "t001.png", tmp_path / "t002.png")
    write_metadata(tmp_path, light_field=None, white="rad.png", dark="bias_off.png")
    assert detect_input(tmp_path) == "batch"
    settings = RunSettings(method="cost-volume", method_options={"n_labels": 21}, progress=False)
    summary = run_batch(tmp_path, tmp_path.parent / "out", settings, workers=1)
    assert [Path(r["input"]).name for r in summary["complete"]] == ["t001.png", "t002.png"]
    m = json.loads((tmp_path.parent / "out" / "t001" / "metrics.json").read_text())
    assert Path(m["input"]["frames"]["white"]).name == "rad.png" and Path(m["input"]["frames"]["dark"]).name == "bias_off.png"
    assert m["optics"]["source"].endswith("metadata.txt)") and m["depth"]["unit"] == "um"
    one = run(tmp_path / "t001.png", tmp_path.parent / "one",  # one image of it: the same optics
              RunSettings(method="cost-volume", method_options={"n_labels": 21}, white=str(tmp_path / "rad.png"),
                          dark=str(tmp_path / "bias_off.png"), progress=False))
    assert one.metrics["optics"]["source"].endswith("metadata.txt)")


def test_recorded_only_parameters_in_another_unit_are_warned_about(tmp_path):
    """A wavelength in um (0.51) or a tube lens in m (0.18) was recorded without a word; depth does not use
    them, so they are warned about and kept, not refused."""
    import warnings

    from iimdepth.errors import InputWarning

    _images(tmp_path, "leg.png", "rad.png", "bias_off.tif")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_lf_metadata(write_metadata(tmp_path))  # the antleg numbers: no warning
    with pytest.warns(InputWarning) as seen:
        meta = read_lf_metadata(write_metadata(tmp_path, center_wavelength=0.51, tubelens_focal_length=0.18))
    text = " ".join(str(w.message) for w in seen)
    assert "center_wavelength 0.51 is outside 150-3000 nm" in text and "593, not 0.593 um" in text
    assert "tubelens_focal_length 0.18" in text and str(tmp_path / "metadata.txt") in text
    assert meta.recorded == {"tubelens_focal_length": 0.18, "center_wavelength": 0.51}
