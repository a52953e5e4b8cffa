"""Capture files (iimdepth.io.capture): folder round trip, single images with white/dark, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from iimdepth.errors import InputError
from iimdepth.iim.simulate import simulate_capture
from iimdepth.io.capture import Capture, read_capture, write_capture
from iimdepth.io.images import write_image
from iimdepth.lightfield import LightField


def _cap(bits=16, channels=1):
    rng = np.random.default_rng(0)
    views = rng.random((5, 5, 12, 12, channels)).astype(np.float32)
    return simulate_capture(LightField(views), bits=bits, seed=0)


@pytest.mark.parametrize("bits", [8, 16])
def test_folder_round_trip(tmp_path, bits):
    cap = _cap(bits)
    folder = write_capture(cap, tmp_path / "cap")
    desc = json.loads((folder / "capture.json").read_text())
    assert desc["eia"] == "eia.png" and desc["white"] == "white.png" and desc["dark"] == "dark.png"
    back = read_capture(folder)
    np.testing.assert_array_equal(back.eia, cap.eia)
    np.testing.assert_array_equal(back.white, cap.white)
    np.testing.assert_array_equal(back.dark, cap.dark)
    assert back.meta["bits"] == bits and back.white_level == 2**bits - 1
    assert back.meta["lattice"]["pitch_x"] == cap.meta["lattice"]["pitch_x"]
    assert back.meta["source"]["white"].endswith("white.png")


def test_float_storage_and_colour(tmp_path):
    cap = _cap(channels=3)
    back = read_capture(write_capture(cap, tmp_path / "c", bits=32))
    assert back.eia.shape == cap.eia.shape and back.eia.ndim == 3
    np.testing.assert_allclose(back.eia, cap.eia)


def test_single_image_with_white_and_dark(tmp_path):
    cap = _cap()
    write_image(tmp_path / "eia.png", cap.eia.astype(np.uint16))
    write_image(tmp_path / "white.tif", cap.white.astype(np.uint16))
    back = read_capture(tmp_path / "eia.png", white=tmp_path / "white.tif", dark=cap.dark)
    np.testing.assert_array_equal(back.eia, cap.eia)
    np.testing.assert_array_equal(back.white, cap.white)
    assert back.white_level == 65535 and back.eia.dtype == np.float32
    assert read_capture(tmp_path / "eia.png", white_level=4095).white_level == 4095  # 12-bit in 16-bit files


def test_capture_json_white_level_is_the_sensors_full_scale(tmp_path):
    """capture.json's meta.white_level (12-bit data in 16-bit files) is used, not the file's 65535; the
    --white-level argument still wins; a white frame identical to the capture is refused."""
    import json

    folder = write_capture(_cap(), tmp_path / "c", bits=16)
    desc = json.loads((folder / "capture.json").read_text())
    desc["meta"]["white_level"] = 4095
    (folder / "capture.json").write_text(json.dumps(desc))
    assert read_capture(folder).white_level == 4095
    assert read_capture(folder, white_level=1000).white_level == 1000
    cap = _cap()
    with pytest.raises(InputError, match="white frame is the capture itself"):
        Capture(eia=cap.eia, white=cap.eia.copy())


def test_writing_a_16_bit_capture_into_8_bit_files_is_refused(tmp_path):
    """Clipping 0..65535 to 255 would destroy the capture (every pixel white): refused, nothing written."""
    cap = Capture(eia=np.full((40, 40), 30000.0, np.float32), meta={"white_level": 65535.0})
    with pytest.raises(InputError, match="do not fit 8-bit files"):
        write_capture(cap, tmp_path / "c8", bits=8)
    assert not (tmp_path / "c8").exists() and not list(tmp_path.iterdir())


def test_white_of_another_size_is_rejected(tmp_path):
    cap = _cap()
    write_image(tmp_path / "eia.png", cap.eia.astype(np.uint16))
    write_image(tmp_path / "white.png", cap.white[:-3].astype(np.uint16))
    with pytest.raises(InputError, match=r"eia\.png: the white frame is .* but the capture is"):
        read_capture(tmp_path / "eia.png", white=tmp_path / "white.png")
    with pytest.raises(InputError, match="dark frame"):
        Capture(eia=cap.eia, dark=np.zeros((4, 4)))


def test_bad_captures(tmp_path):
    with pytest.raises(InputError, match="no such"):
        read_capture(tmp_path / "missing.png")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="capture.json"):
        read_capture(tmp_path / "empty")
    (tmp_path / "badjson").mkdir()
    (tmp_path / "badjson" / "capture.json").write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        read_capture(tmp_path / "badjson")
    (tmp_path / "badjson" / "capture.json").write_bytes('{"eia": "\xe9ia.png"}'.encode("latin-1"))
    with pytest.raises(InputError, match="capture.json: not UTF-8 text"):  # was a UnicodeDecodeError traceback
        read_capture(tmp_path / "badjson")
    with pytest.raises(InputError, match="NaN"):
        Capture(eia=np.full((8, 8), np.nan, np.float32))
    with pytest.raises(InputError, match=r"\(H, W\)"):
        Capture(eia=np.zeros((4, 4, 4, 4)))


def test_nothing_written_on_error(tmp_path, monkeypatch):
    cap = _cap()
    target = tmp_path / "out"
    write_capture(cap, target)
    with pytest.raises(InputError, match="already exists"):
        write_capture(cap, target)

    import iimdepth.io.images as images

    real = images.write_image

    def failing(path, image, **kw):
        if "dark" in str(path):
            raise OSError("disk full")
        return real(path, image, **kw)

    monkeypatch.setattr(images, "write_image", failing)
    with pytest.raises(OSError):
        write_capture(cap, tmp_path / "second")
    assert not (tmp_path / "second").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no partial temporary folder left


def test_folder_frames_sorts_calibration_frames_by_name(tmp_path):
    from iimdepth.io.capture import folder_frames

    for name in ("light_field.png", "Radiometry_Frame.PNG", "dark_frame.tif", "flatworm.png", "black_ant.png",
                 "notes.txt", ".hidden_dark.png"):
        (tmp_path / name).write_bytes(b"")
    (tmp_path / "white_sub").mkdir()  # folders are not frames
    f = folder_frames(tmp_path)
    assert f.frame("white").name == "Radiometry_Frame.PNG" and f.frame("dark").name == "dark_frame.tif"
    assert [x.name for x in f.images] == ["black_ant.png", "flatworm.png", "light_field.png"]
    (tmp_path / "flat-field.tif").write_bytes(b"")
    f = folder_frames(tmp_path)  # two white frames: only asking for the one is an error
    assert len(f.whites) == 2 and f.frame("dark").name == "dark_frame.tif"
    with pytest.raises(InputError, match="several white frames.*--white"):
        f.frame("white")
    (tmp_path / "flat-field.tif").unlink()
    (tmp_path / "white_dark.png").write_bytes(b"")
    with pytest.raises(InputError, match="both a white and a dark frame"):
        folder_frames(tmp_path)


def test_read_capture_of_a_raw_folder_equals_the_explicit_frames(tmp_path):
    from iimdepth.io.images import write_image

    rng = np.random.default_rng(0)
    eia = rng.integers(0, 4000, (20, 30), dtype=np.uint16)
    white = rng.integers(2000, 4000, (20, 30), dtype=np.uint16)
    dark = rng.integers(90, 110, (20, 30), dtype=np.uint16)
    write_image(tmp_path / "specimen.png", eia)
    write_image(tmp_path / "white.png", white)
    write_image(tmp_path / "bias.tif", dark)
    cap = read_capture(tmp_path)
    ref = read_capture(tmp_path / "specimen.png", white=tmp_path / "white.png", dark=tmp_path / "bias.tif")
    for a, b in ((cap.eia, ref.eia), (cap.white, ref.white), (cap.dark, ref.dark)):
        np.testing.assert_array_equal(a, b)
    assert cap.meta["source"]["white"].endswith("white.png")
    write_image(tmp_path / "specimen2.png", eia)  # two candidate EIAs: not one capture
    with pytest.raises(InputError, match="found 2 other image"):
        read_capture(tmp_path)


@pytest.mark.parametrize("eia_bits, frame_bits", [(8, 16), (16, 8)])
def test_frames_of_another_bit_depth_are_read_in_the_eia_units(tmp_path, eia_bits, frame_bits):
    """Each file has its own full scale: an 8-bit EIA with 16-bit white/dark frames (or the reverse)
    gives the same corrected capture as frames of the EIA's depth (a constant centre view was the bug)."""
    from iimdepth.iim.decode import decode

    cap = _cap(bits=8)  # values on the 8-bit scale
    top = {8: 255, 16: 65535}

    def stored(a, b):
        q = np.rint(np.clip(a / 255 * top[b], 0, top[b]))
        return q.astype(np.uint8 if b == 8 else np.uint16)

    write_image(tmp_path / "eia.png", stored(cap.eia, eia_bits))
    for name in ("white", "dark"):
        write_image(tmp_path / f"{name}_same.png", stored(getattr(cap, name), eia_bits))
        write_image(tmp_path / f"{name}_other.png", stored(getattr(cap, name), frame_bits))
    same = read_capture(tmp_path / "eia.png", white=tmp_path / "white_same.png", dark=tmp_path / "dark_same.png")
    other = read_capture(tmp_path / "eia.png", white=tmp_path / "white_other.png", dark=tmp_path / "dark_other.png")
    from iimdepth.iim.grid import Lattice

    lat = Lattice.from_dict(cap.meta["lattice"])
    v_same, v_other = decode(same, lattice=lat).views, decode(other, lattice=lat).views
    assert v_other.std() > 0.05  # not a black / constant light field
    assert np.abs(v_other - v_same).mean() < 0.01
    step = top[eia_bits] / 255  # one 8-bit level in EIA units: the coarser file's rounding
    np.testing.assert_allclose(other.white, same.white, atol=step)
    np.testing.assert_allclose(other.dark, same.dark, atol=step)
    assert other.white_level == top[eia_bits] and set(other.meta["frame_scaling"]) == {"white", "dark"}


def test_float_frames_of_fractions_beside_an_integer_eia_are_scaled_or_named(tmp_path):
    """ImageJ saves normalised frames as 32-bit float (0..1): beside a 16-bit EIA a white of at most 1 count
    is no white frame, so it (and a float dark beside it) is read as fractions of full scale; a float dark
    of fractions beside a white in counts is kept in counts, and both are said."""
    import tifffile

    from iimdepth.errors import InputWarning

    rng = np.random.default_rng(0)
    eia = (rng.random((40, 40)) * 30000 + 20000).astype(np.uint16)
    write_image(tmp_path / "eia.png", eia, bits=16)
    tifffile.imwrite(tmp_path / "white.tif", np.full((40, 40), 0.9, np.float32))
    tifffile.imwrite(tmp_path / "dark.tif", np.full((40, 40), 0.002, np.float32))
    tifffile.imwrite(tmp_path / "white_counts.tif", np.full((40, 40), 59000.0, np.float32))
    with pytest.warns(InputWarning, match=r"white.tif, .*dark.tif: float frame\(s\) with values in 0..1 beside a "
                                          r"16-bit EIA: read as fractions of its full scale \(65535\)"):
        cap = read_capture(tmp_path / "eia.png", white=tmp_path / "white.tif", dark=tmp_path / "dark.tif")
    np.testing.assert_allclose(cap.white, 0.9 * 65535, rtol=1e-6)
    np.testing.assert_allclose(cap.dark, 0.002 * 65535, rtol=1e-5)
    assert cap.meta["frame_scaling"] == {"white": 65535.0, "dark": 65535.0}
    with pytest.warns(InputWarning, match=r"dark.tif: a float dark frame with values in 0..1 .* taken in the EIA's "
                                          r"counts"):
        cap = read_capture(tmp_path / "eia.png", white=tmp_path / "white_counts.tif", dark=tmp_path / "dark.tif")
    np.testing.assert_allclose(cap.dark, 0.002, rtol=1e-6)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # frames in counts, or arrays: taken as they are, nothing said
        cap = read_capture(tmp_path / "eia.png", white=tmp_path / "white_counts.tif",
                           dark=np.full((40, 40), 0.5, np.float32))
    assert float(cap.dark.max()) == 0.5 and "frame_scaling" not in cap.meta
