"""PFM, images, disparity writers: exact round trips and rejection of corrupt files."""

import json
from pathlib import Path

import numpy as np
import pytest

from iimdepth import InputError
from iimdepth.io.disparity import read_png16, write_colour_png, write_disparity_outputs, write_png16
from iimdepth.io.images import read_image, read_raw, write_image
from iimdepth.io.pfm import read_pfm, write_pfm


@pytest.mark.parametrize("little_endian", [True, False])
@pytest.mark.parametrize("shape", [(7, 5), (6, 4, 3)])
def test_pfm_round_trip_exact(tmp_path, rng, little_endian, shape):
    a = rng.normal(size=shape).astype(np.float32)
    a.flat[0] = np.inf  # special values survive too
    p = write_pfm(tmp_path / "a.pfm", a, little_endian=little_endian)
    b = read_pfm(p)
    assert b.dtype == np.float32 and b.shape == shape
    np.testing.assert_array_equal(a, b)


def test_pfm_rows_are_stored_bottom_to_top(tmp_path):
    a = np.array([[1, 2], [3, 4]], np.float32)
    write_pfm(tmp_path / "a.pfm", a)
    raw = (tmp_path / "a.pfm").read_bytes()
    data = np.frombuffer(raw[-16:], "<f4")
    np.testing.assert_array_equal(data, [3, 4, 1, 2])
    assert raw.startswith(b"Pf\n2 2\n-1.0\n")


def test_pfm_reads_hci_ground_truth(antinous_dir):
    d = read_pfm(antinous_dir / "gt_disp_lowres.pfm")
    assert d.shape == (512, 512)
    assert -3.2 < d.min() < -3.0 and 2.6 < d.max() < 2.8  # the data README: -3.13..2.69


@pytest.mark.parametrize(
    "content, message",
    [
        (b"P6\n2 2\n255\n" + bytes(12), "not a PFM"),
        (b"Pf\n2 2\n-1.0\n" + bytes(8), "truncated"),
        (b"Pf\n2 2\n-1.0\n" + bytes(20), "more than"),
        (b"Pf\n100000 100000\n-1.0\n" + bytes(64), "truncated"),
        (b"Pf\n2 2\n0.0\n" + bytes(16), "scale"),
        (b"Pf\n0 2\n-1.0\n", "empty"),
        (b"", "not a PFM"),
    ],
)
def test_pfm_corrupt_rejected(tmp_path, content, message):
    p = tmp_path / "bad.pfm"
    p.write_bytes(content)
    with pytest.raises(InputError, match=message) as exc:
        read_pfm(p)
    assert "bad.pfm" in str(exc.value)


def test_pfm_missing_file(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_pfm(tmp_path / "nope.pfm")


@pytest.mark.parametrize("bits, dtype", [(8, np.uint8), (16, np.uint16)])
@pytest.mark.parametrize("suffix", [".png", ".tif"])
def test_images_8_and_16_bit_to_float(tmp_path, rng, bits, dtype, suffix):
    top = 2**bits - 1
    q = rng.integers(0, top + 1, size=(5, 6, 3)).astype(dtype)
    write_image(tmp_path / f"a{suffix}", q)
    assert read_raw(tmp_path / f"a{suffix}").dtype == dtype
    f = read_image(tmp_path / f"a{suffix}")
    assert f.dtype == np.float32 and f.shape == (5, 6, 3)
    np.testing.assert_allclose(f, q / top, atol=1e-7)
    # float -> quantised -> float is exact to half a level
    write_image(tmp_path / f"b{suffix}", f, bits=bits)
    np.testing.assert_allclose(read_image(tmp_path / f"b{suffix}"), f, atol=0.5 / top + 1e-7)


def test_grey_and_alpha_images(tmp_path):
    write_image(tmp_path / "g.png", np.full((3, 4), 255, np.uint8))
    assert read_image(tmp_path / "g.png").shape == (3, 4, 1)
    assert read_image(tmp_path / "g.png", channels="rgb").shape == (3, 4, 3)
    write_image(tmp_path / "a.png", np.full((3, 4, 4), 128, np.uint8))
    assert read_image(tmp_path / "a.png").shape == (3, 4, 3)


def test_corrupt_image_rejected(tmp_path):
    p = tmp_path / "x.png"
    p.write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    with pytest.raises(InputError, match="x.png: a corrupt PNG: a PNG signature without the header chunk"):
        read_image(p)
    p.write_bytes(b"not an image at all")
    with pytest.raises(InputError, match="x.png: cannot read image: a corrupt file, or not the format its name"):
        read_image(p)


def test_png16_round_trip_within_half_a_step(tmp_path, rng):
    d = rng.uniform(-3, 3, size=(20, 30)).astype(np.float32)
    d[0, 0] = np.nan
    write_png16(tmp_path / "d.png", d)
    info = json.loads((tmp_path / "d.png.json").read_text())
    back = read_png16(tmp_path / "d.png")
    assert np.isnan(back[0, 0])
    assert np.nanmax(np.abs(back - d)) <= info["scale"] / 2 + 1e-6
    assert info["scale"] < 1e-4  # 6 px over 65534 steps


def test_png16_is_never_clipped_to_a_figure_range(tmp_path, rng):
    # run passes the colour figure's 0.5-99.5 percentile range; the 16-bit file must still hold every value
    d = rng.normal(0, 1, size=(40, 40)).astype(np.float32)
    d[3, 3] = 9.0
    write_png16(tmp_path / "d.png", d, value_range=(-0.5, 0.5))
    info = json.loads((tmp_path / "d.png.json").read_text())
    assert np.nanmax(np.abs(read_png16(tmp_path / "d.png") - d)) <= info["scale"] / 2 + 1e-6
    paths = write_disparity_outputs(d, tmp_path / "o", "disp", value_range=(-0.5, 0.5))
    assert abs(float(read_png16(paths["png16"])[3, 3]) - 9.0) < 1e-3


def test_disparity_outputs_all_written(tmp_path, rng):
    d = rng.uniform(-1, 1, size=(32, 48)).astype(np.float32)
    paths = write_disparity_outputs(d, tmp_path / "out", "disp")
    assert set(paths) == {"pfm", "tiff", "png16", "colour"}
    np.testing.assert_array_equal(read_pfm(paths["pfm"]), d)
    np.testing.assert_array_equal(read_raw(paths["tiff"]), d)
    colour = read_raw(paths["colour"])
    assert colour.ndim == 3 and colour.shape[0] >= 32 and colour.shape[1] > 48  # map plus a colour bar
    # no temporary files are left behind
    assert not [p for p in (tmp_path / "out").iterdir() if ".part" in p.name]


def test_colour_png_shows_the_map_its_bar_and_labels(tmp_path, rng):
    """The map's pixels are its colour-mapped values (white where it has none), a small map is enlarged
    by whole pixels, and the bar's ramp and labels are drawn beside it."""
    from PIL import Image

    from iimdepth.io.disparity import _ticks, colourise

    d = rng.uniform(-1, 2, size=(40, 30)).astype(np.float32)
    d[3, 4] = np.nan
    write_colour_png(tmp_path / "c.png", d, value_range=(-1.0, 2.0), label="disparity [px]")
    img = np.asarray(Image.open(tmp_path / "c.png"))
    write_colour_png(tmp_path / "t.png", d, value_range=(-1.0, 2.0), title="a title")
    titled = np.asarray(Image.open(tmp_path / "t.png"))
    assert titled.shape[0] > img.shape[0] and (titled[:12] != 255).any()  # the title above the map
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    k = 4  # 40 px high -> 4 x 4 blocks (at least 160 px)
    ys, xs = np.nonzero((img != 255).any(axis=2))
    top, left = ys.min(), xs.min()
    block = img[top:top + 40 * k, left:left + 30 * k]
    want = np.repeat(np.repeat(colourise(d, value_range=(-1.0, 2.0), missing=(255, 255, 255)), k, 0), k, 1)
    np.testing.assert_array_equal(block, want)
    right = img[:, left + 30 * k + 4:]
    assert (right != 255).any(axis=2).sum() > 500  # the ramp, its frame, ticks and text
    # a map only a few pixels high still gets a whole bar (the canvas grows to hold it)
    write_colour_png(tmp_path / "w.png", rng.uniform(0, 1, size=(3, 2000)).astype(np.float32))
    assert np.asarray(Image.open(tmp_path / "w.png")).shape[0] >= 40 + 16
    assert [t for _, t in _ticks(-1.0, 2.0)] == ["-1.0", "-0.5", "0.0", "0.5", "1.0", "1.5", "2.0"]
    assert [t for _, t in _ticks(-0.0404, 0.0199)] == ["-0.030", "-0.015", "0.000", "0.015"]


def test_grid_png_colours_each_cell(tmp_path):
    """The per-view figure's grid: a finite cell in its colour-map colour, a shaded one grey, the rest
    white, each `cell` x `cell` px; a bar right of the grid; a two-line title above it."""
    from PIL import Image

    from iimdepth.io.disparity import SHADE, colourise, write_grid_png

    v = np.full((9, 9), np.nan, np.float32)
    v[0, 0], v[8, 8] = 0.0, 0.02
    shade = np.zeros((9, 9), bool)
    shade[4, :] = True
    write_grid_png(tmp_path / "g.png", v, shade=shade, value_range=(0.0, 0.02), label="mae",
                   title="line one\nline two", xlabel="u", ylabel="v")
    img = np.asarray(Image.open(tmp_path / "g.png"))
    cell = 36  # 324 px // 9 views
    is_grey = (img == SHADE).all(axis=2)
    rows = np.nonzero(is_grey.sum(axis=1) > 200)[0]  # the grey row of cells (text may hold grey pixels too)
    top = rows.min() - 4 * cell - 1  # row 4, inside its 1 px border
    left = np.nonzero(is_grey[rows[0]])[0].min() - 1
    assert rows.size == cell - 1
    def centre(i, j):
        return img[top + i * cell + cell // 2, left + j * cell + cell // 2]
    want = colourise(np.array([[0.0, 0.02]], np.float32), value_range=(0.0, 0.02), cmap="magma")[0]
    np.testing.assert_array_equal(centre(0, 0), want[0])
    np.testing.assert_array_equal(centre(8, 8), want[1])
    np.testing.assert_array_equal(centre(4, 3), SHADE)
    np.testing.assert_array_equal(centre(2, 5), [255, 255, 255])
    assert (img[:top, :] != 255).any(axis=2).sum() > 100  # the title
    assert (img[:, left + 9 * cell + 4:] != 255).any(axis=2).sum() > 500  # the bar, its ticks and label
    with pytest.raises(InputError, match="shade"):
        write_grid_png(tmp_path / "bad.png", v, shade=np.zeros((3, 3), bool))
    assert not (tmp_path / "bad.png").exists()


def test_writers_reject_bad_maps(tmp_path):
    with pytest.raises(InputError, match="2-D"):
        write_colour_png(tmp_path / "c.png", np.zeros((2, 2, 2)))
    assert not (tmp_path / "c.png").exists()


def test_file_names_that_are_not_utf8(tmp_path):
    """Linux file names are bytes: a name that is not valid UTF-8 reads, writes and is named in messages.
    OpenCV segfaults on such a path, so the check runs in a child process (a crash fails the test, not the
    suite)."""
    import os
    import subprocess
    import sys

    folder = os.fsencode(tmp_path)
    script = (
        "import os, sys, numpy as np\n"
        "from iimdepth.io.images import read_raw, write_image\n"
        "folder = os.fsdecode(sys.argv[1].encode('utf-8', 'surrogateescape'))\n"
        "name = os.path.join(folder, os.fsdecode(b'caf\\xe9_views.png'))\n"
        "a = (np.arange(48, dtype=np.uint8).reshape(4, 4, 3) * 5)\n"
        "write_image(name, a)\n"
        "assert np.array_equal(read_raw(name), a)\n"
        "print('ok')\n"
    )
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1] / "src"))
    r = subprocess.run([sys.executable, "-c", script, os.fsdecode(folder)], capture_output=True, text=True,
                       env=env, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "ok", (r.returncode, r.stderr[-500:])
    bad = tmp_path / os.fsdecode(b"caf\xe9_views.png")
    assert bad.is_file()
    # the command line names the file, escaped, instead of crashing on the message
    r = subprocess.run([sys.executable, "-m", "iimdepth", "info", os.fsencode(bad)], capture_output=True,
                       env=env, timeout=120)
    assert r.returncode == 0, r.stderr[-500:]
    assert b"caf\\udce9_views.png" in r.stdout and b"kind: image, 4 x 4 px, 3 channel(s)" in r.stdout
    missing = os.fsencode(tmp_path) + b"/no\xff.png"
    r = subprocess.run([sys.executable, "-m", "iimdepth", "info", missing], capture_output=True, env=env, timeout=120)
    assert r.returncode == 2 and r.stderr.count(b"\n") == 1 and b"no\\udcff.png: no such file" in r.stderr


def test_tiff_axes_decide_colour_stack_or_first_image(tmp_path):
    """A TIFF is read by its axes: planar RGB (S or a 3-plane C axis) is colour, channels last; a stack of
    pages or time points is refused naming what it holds; further images are left out with a warning."""
    import warnings

    import tifffile

    rgb = np.arange(3 * 4 * 5, dtype=np.uint8).reshape(3, 4, 5)
    tifffile.imwrite(tmp_path / "planar.tif", rgb, photometric="rgb", planarconfig="separate")
    np.testing.assert_array_equal(read_raw(tmp_path / "planar.tif"), np.moveaxis(rgb, 0, -1))
    tifffile.imwrite(tmp_path / "c3.ome.tif", rgb, metadata={"axes": "CYX"})
    assert read_raw(tmp_path / "c3.ome.tif").shape == (4, 5, 3)
    tifffile.imwrite(tmp_path / "one.tif", rgb[:1].astype(np.uint16), photometric="minisblack")
    assert read_raw(tmp_path / "one.tif").shape == (4, 5)  # a single page of a stack is an image
    tifffile.imwrite(tmp_path / "pages.tif", np.zeros((5, 4, 5), np.uint16), photometric="minisblack")
    with pytest.raises(InputError, match=r"pages.tif: a stack of images \(5 along pages"):
        read_raw(tmp_path / "pages.tif")
    tifffile.imwrite(tmp_path / "t.ome.tif", np.zeros((2, 1, 4, 5), np.uint16), metadata={"axes": "TCYX"})
    with pytest.raises(InputError, match="2 along time"):
        read_raw(tmp_path / "t.ome.tif")
    with tifffile.TiffWriter(tmp_path / "two.tif") as t:
        t.write(np.ones((4, 5), np.uint16))
        t.write(np.zeros((2, 2), np.uint16))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        a = read_raw(tmp_path / "two.tif")
    assert a.shape == (4, 5) and a.max() == 1
    assert any("holds 2 images" in str(w.message) for w in caught)


def test_a_light_field_built_from_arrays_writes_a_scene_that_reads_back(tmp_path):
    """write_hci of a LightField without camera parameters (9x7 views, grey): the folder reads back with
    its grid and views, its cfg says no camera, and run gives depth in disparity pixels."""
    from iimdepth.io.hci import read_cfg, write_hci
    from iimdepth.io.views import read_lightfield
    from iimdepth.lightfield import LightField

    views = np.random.default_rng(1).uniform(0, 1, (9, 7, 12, 16, 1)).astype(np.float32)
    folder = write_hci(LightField(views), tmp_path / "scene", bits=16)
    back = read_lightfield(folder)
    assert back.grid == (9, 7) and back.size == (12, 16)
    np.testing.assert_allclose(back.views, views, atol=1.0 / 65535)
    assert read_cfg(folder / "parameters.cfg")["meta"]["kind"] == "no-camera"
    with pytest.raises(InputError, match="writes a LightField"):
        write_hci(views, tmp_path / "x")


def test_a_tiff_of_two_images_warns_as_iimdepth_does(tmp_path):
    """The first image is read and the rest named in an InputWarning (the CLI's one-line form), not a bare
    UserWarning with a source line (audit 2026-12-23)."""
    import tifffile

    from iimdepth.errors import InputWarning
    from iimdepth.io.images import read_raw

    with tifffile.TiffWriter(tmp_path / "two.tif") as tw:
        tw.write(np.full((6, 7), 3, np.uint16))
        tw.write(np.zeros((4, 4), np.uint16))
    with pytest.warns(InputWarning, match="holds 2 images; read the first"):
        a = read_raw(tmp_path / "two.tif")
    assert a.shape == (6, 7) and int(a[0, 0]) == 3


def test_a_16_bit_map_reads_back_within_half_a_step(tmp_path):
    """write_png16 quantised float32 maps in float32 arithmetic: 268 of antinous' pixels one code off
    (0.504 of a step, audit 2026-12-23); in float64 every pixel is within scale / 2."""
    from iimdepth.io.disparity import read_png16, write_png16

    a = (np.random.default_rng(1).random((512, 512)) * 7.5 - 4).astype(np.float32)
    b = read_png16(write_png16(tmp_path / "d.png", a))
    scale = json.loads((tmp_path / "d.png.json").read_text())["scale"]
    assert np.abs(b.astype(np.float64) - a).max() <= 0.5 * scale * (1 + 1e-3)


def test_an_image_beyond_opencvs_pixel_limit_names_the_limit_and_how_to_raise_it(tmp_path):
    """OpenCV refuses images of more than OPENCV_IO_MAX_IMAGE_PIXELS (2**30 by default; read once per
    process, so a subprocess with a small limit stands in for a 40000 x 40000 px mosaic)."""
    import os
    import subprocess
    import sys

    import cv2

    cv2.imwrite(str(tmp_path / "mosaic.png"), np.zeros((20, 20), np.uint8))
    code = ("from iimdepth.io.images import read_image\nfrom iimdepth.errors import InputError\n"
            "try:\n    read_image('mosaic.png')\nexcept InputError as e:\n    print(e)\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=60,
                       env={**os.environ, "OPENCV_IO_MAX_IMAGE_PIXELS": "100"})
    assert "mosaic.png: the image has more pixels than OpenCV reads (100)" in r.stdout, r.stdout + r.stderr
    assert "set OPENCV_IO_MAX_IMAGE_PIXELS" in r.stdout


def test_a_tiff_larger_than_the_memory_available_is_refused_before_reading(tmp_path, monkeypatch):
    import tifffile

    import iimdepth.io.images as images

    tifffile.imwrite(tmp_path / "big.tif", np.zeros((64, 50), np.uint16))
    assert read_image(tmp_path / "big.tif").shape[:2] == (64, 50)
    monkeypatch.setattr(images, "available_memory", lambda: 64 * 50 * 6 - 1)  # one byte short of uint16 + float32
    with pytest.raises(InputError, match=r"big.tif: a 64 x 50 uint16 image needs 0.0 GiB to read .* crop or bin"):
        read_image(tmp_path / "big.tif")
    monkeypatch.setattr(images, "available_memory", lambda: None)  # unknown: read
    assert read_image(tmp_path / "big.tif").shape[:2] == (64, 50)


def test_a_complex_valued_tiff_is_refused_by_name(tmp_path):
    import tifffile

    tifffile.imwrite(tmp_path / "c64.tif", np.ones((8, 8), np.complex64))
    with pytest.raises(InputError, match=r"c64.tif: a complex-valued image \(complex64\)"):
        read_raw(tmp_path / "c64.tif")


@pytest.mark.parametrize("name", ["view.png", "frame.tif"])
def test_an_empty_image_file_is_called_empty(tmp_path, name):
    (tmp_path / name).write_bytes(b"")
    with pytest.raises(InputError, match=rf"{name}: an empty file \(0 bytes\), not an image"):
        read_raw(tmp_path / name)


def test_palette_tiffs_read_as_their_colours_and_cmyk_is_refused(tmp_path):
    from PIL import Image

    g = (np.random.default_rng(0).random((20, 30)) * 255).astype(np.uint8)
    Image.fromarray(np.stack([g, 255 - g, g // 2], -1)).convert("P", palette=Image.Palette.ADAPTIVE).save(
        tmp_path / "pal.tif")
    want = np.asarray(Image.open(tmp_path / "pal.tif").convert("RGB"))
    got = read_raw(tmp_path / "pal.tif")
    assert got.shape == (20, 30, 3) and got.dtype == np.uint16
    np.testing.assert_array_equal(got >> 8, want)  # TIFF colour maps are 16-bit (PIL stores value x 256)
    Image.fromarray(g).convert("CMYK").save(tmp_path / "cmyk.tif")
    with pytest.raises(InputError, match="cmyk.tif: a CMYK TIFF"):
        read_raw(tmp_path / "cmyk.tif")


def test_an_ome_tiff_whose_metadata_claims_missing_frames_is_named(tmp_path):
    """OME-XML claiming 3 time points over a file of one page: tifffile fills the two missing frames with
    zeros (a warning on its logger), and the reader called it 'a stack of images'."""
    import tifffile

    one = tmp_path / "one.ome.tif"
    tifffile.imwrite(one, np.ones((16, 16), np.uint16), ome=True, metadata={"axes": "YX"})
    with tifffile.TiffFile(one) as t:
        xml = t.ome_metadata.replace('SizeT="1"', 'SizeT="3"')
    bad = tmp_path / "bad.ome.tif"
    tifffile.imwrite(bad, np.ones((16, 16), np.uint16), description=xml, metadata=None)
    with pytest.raises(InputError, match=r"bad.ome.tif: its OME metadata describes 3 frames \(3 along time\) but "
                                         r"the file holds 1 of them"):
        read_image(bad)
    assert read_image(one).shape == (16, 16, 1)  # the same frame with true metadata reads
