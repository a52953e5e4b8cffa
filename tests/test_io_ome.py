"""OME-TIFF maps: physical size and value unit, checked with tifffile's own OME parser."""

from __future__ import annotations

import numpy as np
import pytest
import tifffile

from iimdepth.errors import InputError
from iimdepth.io.ome import OME_NAMESPACE, lateral_sampling_um, read_ome_map, write_ome_map
from iimdepth.optics import PRESETS, CameraGridOptics, PixelOptics


def test_lateral_sampling_is_the_lens_pitch_in_object_space():
    antleg = PRESETS["antleg"]
    assert lateral_sampling_um(antleg) == pytest.approx(antleg.pitch_um / antleg.objective_magnification)
    assert lateral_sampling_um(PixelOptics()) is None
    grid = CameraGridOptics(baseline_mm=1, focal_length_mm=50, sensor_size_mm=36, width_px=512, focus_distance_m=1)
    assert lateral_sampling_um(grid) is None


def test_ome_map_scale_and_unit_read_by_tifffile(tmp_path, rng):
    a = rng.normal(size=(9, 13)).astype(np.float32)
    a[2, 3] = np.nan
    path = write_ome_map(tmp_path / "depth.ome.tif", a, quantity="depth", unit="um", pixel_size_um=6.25,
                         description="optics antleg")
    with tifffile.TiffFile(path) as tif:
        assert tif.is_ome
        ome = tifffile.xml2dict(tif.ome_metadata)["OME"]
        page = tif.pages[0]
        x_res = page.tags["XResolution"].value
        assert page.dtype == np.float32
    pixels = ome["Image"]["Pixels"]
    assert (pixels["SizeX"], pixels["SizeY"]) == (13, 9)
    assert pixels["PhysicalSizeX"] == pytest.approx(6.25) and pixels["PhysicalSizeY"] == pytest.approx(6.25)
    assert pixels["PhysicalSizeXUnit"] == "µm" and pixels["PhysicalSizeYUnit"] == "µm"
    assert pixels["Channel"]["Name"] == "depth [um]"
    ann = ome["StructuredAnnotations"]["MapAnnotation"]
    assert ann["Namespace"] == OME_NAMESPACE
    assert {m["K"]: m["value"] for m in ann["Value"]["M"]} == {"quantity": "depth", "unit": "um"}
    assert x_res[0] / x_res[1] == pytest.approx(1e4 / 6.25)  # pixels per cm for non-OME readers
    back, info = read_ome_map(path)
    np.testing.assert_array_equal(back, a)
    assert info == {"quantity": "depth", "unit": "um", "pixel_size_um": pytest.approx(6.25)}


def test_ome_map_without_scale_and_bad_input(tmp_path):
    path = write_ome_map(tmp_path / "d.ome.tif", np.zeros((4, 5)), quantity="disparity", unit="px per view step")
    _, info = read_ome_map(path)
    assert info["pixel_size_um"] is None and info["unit"] == "px per view step"
    with pytest.raises(InputError, match="2-D"):
        write_ome_map(tmp_path / "x.ome.tif", np.zeros((2, 3, 4)), quantity="depth", unit="um")
    with pytest.raises(InputError, match="pixel_size_um"):
        write_ome_map(tmp_path / "x.ome.tif", np.zeros((2, 3)), quantity="depth", unit="um", pixel_size_um=-1.0)
    assert not list(tmp_path.glob("x*")) and not list(tmp_path.glob(".x*"))
    tifffile.imwrite(tmp_path / "plain.tif", np.zeros((3, 3), np.float32))
    with pytest.raises(InputError, match="not an OME-TIFF"):
        read_ome_map(tmp_path / "plain.tif")


def test_info_describes_an_ome_map(tmp_path):
    from click.testing import CliRunner

    from iimdepth.cli import cli

    path = write_ome_map(tmp_path / "depth.ome.tif", np.full((3, 4), 12.5), quantity="depth", unit="um",
                         pixel_size_um=6.25)
    r = CliRunner().invoke(cli, ["info", str(path)])
    assert r.exit_code == 0, r.output
    assert "OME-TIFF map of depth, 4 x 3 px, 6.25 um per pixel" in r.output and "12.5 .. 12.5" in r.output


def test_ome_map_bytes_are_deterministic_and_uuid_follows_the_content(tmp_path, rng):
    """Two writes of the same map are byte-identical (tifffile's default UUID is random per write), and
    another map gets another UUID."""
    a = rng.normal(size=(6, 7)).astype(np.float32)
    p1 = write_ome_map(tmp_path / "a.ome.tif", a, quantity="depth", unit="um", pixel_size_um=6.25)
    p2 = write_ome_map(tmp_path / "b.ome.tif", a, quantity="depth", unit="um", pixel_size_um=6.25)
    p3 = write_ome_map(tmp_path / "c.ome.tif", a + 1, quantity="depth", unit="um", pixel_size_um=6.25)
    assert p1.read_bytes() == p2.read_bytes()

    def uuid_of(p):
        with tifffile.TiffFile(p) as tif:
            return tifffile.xml2dict(tif.ome_metadata)["OME"]["UUID"]

    assert uuid_of(p1).startswith("urn:uuid:") and uuid_of(p1) != uuid_of(p3)


def _with_xml(src, dst, edit):
    """A copy of the OME map `src` whose OME-XML has been changed by `edit` (str -> str)."""
    with tifffile.TiffFile(src) as tif:
        a, xml = tif.asarray(), tif.ome_metadata
    tifffile.imwrite(dst, a, description=edit(xml).encode("utf-8"), photometric="minisblack", metadata=None)
    return dst


@pytest.mark.parametrize("edit, message", [
    (lambda x: x.replace('PhysicalSizeY="6.25"', 'PhysicalSizeY="12.5"'), "differ; iimdepth's maps have square"),
    (lambda x: x.replace('PhysicalSizeX="6.25"', 'PhysicalSizeX="NaN"'), "PhysicalSizeX is nan, not a positive length"),
    (lambda x: x.replace('PhysicalSizeX="6.25"', 'PhysicalSizeX="-6.25"'), "not a positive length"),
    (lambda x: x.replace('PhysicalSizeX="6.25"', 'PhysicalSizeX="0"'), "not a positive length"),
    (lambda x: x.replace('PhysicalSizeX="6.25"', 'PhysicalSizeX="abc"'), "not a positive length"),
    (lambda x: x.replace('PhysicalSizeYUnit="µm"', 'PhysicalSizeYUnit="pc"'), "in 'pc'; expected nm"),
    (lambda x: x[:x.index("<Image")] + x[x.index("</Image>") + len("</Image>"):], "describes no image"),
])
def test_ome_maps_with_damaged_or_contradictory_xml_are_refused_in_one_line(tmp_path, edit, message):
    """Audit 2026-12-23: PhysicalSizeY was ignored (a 12.5 um Y size read as 6.25), NaN and negative sizes
    became napari scales, and XML without an Image raised KeyError."""
    src = write_ome_map(tmp_path / "m.ome.tif", np.ones((4, 5), np.float32), quantity="depth", unit="um",
                        pixel_size_um=6.25)
    with pytest.raises(InputError, match=message):
        read_ome_map(_with_xml(src, tmp_path / "bad.ome.tif", edit))


def test_ome_maps_read_back_what_was_written_at_the_edges(tmp_path):
    """A Y size in nm is converted; an empty annotation value reads as ''; one-row and one-pixel maps keep
    their two axes (np.squeeze made them 1-D and 0-D: refused on reading); text XML cannot hold is refused
    when writing (a NUL gave a file no reader could parse)."""
    src = write_ome_map(tmp_path / "m.ome.tif", np.ones((4, 5), np.float32), quantity="depth", unit="um",
                        pixel_size_um=6.25)
    nm = _with_xml(src, tmp_path / "nm.ome.tif",
                   lambda x: x.replace('PhysicalSizeY="6.25" PhysicalSizeYUnit="µm"',
                                       'PhysicalSizeY="6250" PhysicalSizeYUnit="nm"'))
    assert read_ome_map(nm)[1]["pixel_size_um"] == pytest.approx(6.25)
    empty = _with_xml(src, tmp_path / "e.ome.tif", lambda x: x.replace('<M K="unit">um</M>', '<M K="unit"></M>'))
    assert read_ome_map(empty)[1]["unit"] == ""
    no_value = _with_xml(src, tmp_path / "v.ome.tif", lambda x: x.replace(
        '<Value><M K="quantity">depth</M><M K="unit">um</M></Value>', "<Value></Value>"))
    assert read_ome_map(no_value)[1]["quantity"] == "depth"  # the image's name
    for shape in ((1, 20), (1, 1), (20, 1)):
        a = np.arange(np.prod(shape), dtype=np.float32).reshape(shape)
        back, _ = read_ome_map(write_ome_map(tmp_path / f"s{shape[0]}x{shape[1]}.ome.tif", a, quantity="depth",
                                             unit="um"))
        np.testing.assert_array_equal(back, a)
    for bad in ({"quantity": "de\x00pth"}, {"quantity": " "}, {"unit": "u\x07m"}):
        kwargs = {"quantity": "depth", "unit": "um", **bad}
        with pytest.raises(InputError, match="must be printable text"):
            write_ome_map(tmp_path / "x.ome.tif", np.ones((2, 2)), **kwargs)
    assert not (tmp_path / "x.ome.tif").exists()


def test_an_ome_eia_pixel_size_is_recorded_and_named_where_it_cannot_give_depth(tmp_path):
    """A capture's OME PhysicalSize is a sensor scale, not the lens optics depth needs: run records it and,
    where no optics are found, says so (audit 2026-12-23: ignored without a word)."""
    import shutil

    from iimdepth.io.images import read_raw
    from iimdepth.io.inputs import default_input
    from iimdepth.io.ome import ome_pixel_size_um
    from iimdepth.pipeline import RunSettings, run

    sample = default_input()
    for name in ("white.png", "dark.png"):
        shutil.copy(sample / name, tmp_path / name)
    eia = tmp_path / "eia.ome.tif"
    tifffile.imwrite(eia, read_raw(sample / "eia.png"), ome=True, photometric="minisblack",
                     metadata={"axes": "YX", "PhysicalSizeX": 0.3, "PhysicalSizeY": 0.3})
    assert ome_pixel_size_um(eia) == pytest.approx(0.3) and ome_pixel_size_um(sample / "eia.png") is None
    settings = dict(method="cost-volume", white=str(tmp_path / "white.png"), dark=str(tmp_path / "dark.png"),
                    progress=False)
    m = run(eia, tmp_path / "out", RunSettings(**settings)).metrics
    assert m["input"]["ome_pixel_size_um"] == pytest.approx(0.3) and m["depth"]["unit"] == "px"
    assert any("records a pixel size of 0.3 um, which does not give depth" in w for w in m["input"]["warnings"])
    m = run(eia, tmp_path / "out2", RunSettings(**settings, optics="antleg")).metrics
    assert not any("records a pixel size" in w for w in m["input"].get("warnings", []))


@pytest.mark.parametrize("bigtiff", [False, True])
def test_a_cut_short_ome_map_is_called_cut_short_not_a_plain_tiff(tmp_path, rng, bigtiff):
    """A map copied only in part lost its OME-XML (written after the image) and was called 'not an
    OME-TIFF' inside a 'cannot be read as an OME-TIFF' that named the file twice."""
    path = write_ome_map(tmp_path / "d.ome.tif", rng.random((60, 70)), quantity="depth", unit="um")
    if bigtiff:  # the same check on a BigTIFF, whose IFD entries are 20 bytes with 8-byte offsets
        tifffile.imwrite(path, rng.random((60, 70)).astype(np.float32), bigtiff=True,
                         description="x" * 200)
    data = path.read_bytes()
    for keep in (len(data) - 1, len(data) - 150, len(data) // 2):
        cut = tmp_path / f"cut{keep}.ome.tif"
        cut.write_bytes(data[:keep])
        with pytest.raises(InputError) as err:
            read_ome_map(cut)
        msg = str(err.value)
        assert "is cut short" in msg and msg.count(str(cut)) == 1, msg
    if bigtiff:  # whole, it is a plain TIFF
        with pytest.raises(InputError, match="a TIFF without OME-XML"):
            read_ome_map(path)
    else:  # whole, it reads
        assert read_ome_map(path)[0].shape == (60, 70)


@pytest.mark.parametrize("pixel_size_um", [1e-7, 1e14])
def test_a_pixel_size_beyond_a_tiff_rational_keeps_its_ome_size_only(tmp_path, pixel_size_um):
    """TIFF resolution is two 32-bit integers: optics with a 1e8x objective (1e-7 um pixels) gave tifffile's
    ValueError as a traceback at the end of a run; the OME-XML still records the size."""
    p = write_ome_map(tmp_path / "m.ome.tif", np.ones((3, 4), np.float32), quantity="depth", unit="um",
                      pixel_size_um=pixel_size_um)
    assert read_ome_map(p)[1]["pixel_size_um"] == pytest.approx(pixel_size_um)
    with tifffile.TiffFile(p) as tif:
        assert tif.pages[0].tags["XResolution"].value == (1, 1)  # tifffile's default: no resolution given
    ok = write_ome_map(tmp_path / "ok.ome.tif", np.ones((3, 4), np.float32), quantity="depth", unit="um",
                       pixel_size_um=6.25)
    with tifffile.TiffFile(ok) as tif:
        assert tif.pages[0].tags["XResolution"].value == (1600, 1)
