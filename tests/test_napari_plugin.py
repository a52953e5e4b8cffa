"""The napari plugin, headless: npe2 manifest, reader, "Estimate depth" widget function, OME-TIFF writer.

`napari.components.ViewerModel` and npe2 need no Qt binding; without one the widget's function runs in
the calling thread (the GUI path runs it in napari's worker thread).
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

napari = pytest.importorskip("napari")
npe2 = pytest.importorskip("npe2")
# napari's own models use a pydantic option deprecated in pydantic 2
pytestmark = pytest.mark.filterwarnings("ignore:`json_encoders` is deprecated")

from iimdepth.napari_plugin import _reader, _widget  # noqa: E402
from iimdepth.io.inputs import default_input  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
MANIFEST = REPO / "src" / "iimdepth" / "napari_plugin" / "napari.yaml"


@pytest.fixture
def plugin(npe2pm):
    """The plugin registered from its manifest file in npe2's test plugin manager (no discovery)."""
    with npe2pm.tmp_plugin(manifest=str(MANIFEST)):
        yield npe2pm


@pytest.fixture(scope="module")
def sample_layers():
    """The bundled sample capture through the reader (decoded once for the module)."""
    return _reader.read_input(str(default_input()))


def test_manifest_and_entry_point():
    mf = npe2.PluginManifest.from_file(MANIFEST)
    assert mf.name == "iimdepth"
    commands = {c.id: c.python_name for c in mf.contributions.commands}
    for cmd in commands.values():  # every command resolves to a callable
        module, _, attr = cmd.partition(":")
        assert callable(getattr(__import__(module, fromlist=[attr]), attr))
    assert [w.display_name for w in mf.contributions.widgets] == ["Estimate depth"]
    assert mf.contributions.readers[0].accepts_directories
    assert ".ome.tif" in mf.contributions.writers[0].filename_extensions
    project = tomllib.loads((REPO / "pyproject.toml").read_text())
    assert project["project"]["entry-points"]["napari.manifest"] == {"iimdepth": "iimdepth.napari_plugin:napari.yaml"}
    extras = project["project"]["optional-dependencies"]
    assert "iimdepth[napari,dask]" in extras["dev"] and any(r.startswith("napari") for r in extras["napari"])


def test_reader_through_npe2_into_a_viewer(plugin, tmp_path):
    sample = default_input()
    layer_data = npe2.read([str(sample)], stack=False, plugin_name="iimdepth")
    viewer = napari.components.ViewerModel()
    for ld in layer_data:
        viewer.add_layer(napari.layers.Layer.create(*ld))
    centre, views = viewer.layers
    assert centre.data.ndim == 2 and views.data.shape[:3] == (17, 17, 1) and views.data.shape[3:] == centre.data.shape
    np.testing.assert_array_equal(views.data[8, 8, 0], centre.data)
    lateral = 125.0 / 20.0  # the antleg optics: lens pitch 125 um / 20x, one view pixel per lens
    np.testing.assert_allclose(centre.scale, [lateral, lateral])
    np.testing.assert_allclose(views.scale, [1, 1, lateral, lateral, lateral])
    assert [str(u) for u in centre.units] == ["micrometer", "micrometer"]
    # an EIA image file: its white and dark frames found beside it by name, as `iimdepth run` on the folder
    ld = npe2.read([str(sample / "eia.png")], stack=False, plugin_name="iimdepth")[0]
    frames = ld[1]["metadata"]["iimdepth"]["info"]["frames"]
    assert [Path(frames[k]).name for k in ("eia", "white", "dark")] == ["eia.png", "white.png", "dark.png"]
    np.testing.assert_allclose(ld[0], centre.data, atol=1e-6)  # the same decode as the capture folder
    # the same EIA as an OME-TIFF beside its frames: a capture too (it was refused as not an iimdepth map)
    import shutil

    import tifffile

    from iimdepth.io.images import read_raw

    series = tmp_path / "series"
    series.mkdir()
    for name in ("white.png", "dark.png"):
        shutil.copy(sample / name, series / name)
    tifffile.imwrite(series / "eia.ome.tif", read_raw(sample / "eia.png"), ome=True, photometric="minisblack")
    assert _reader.get_reader(str(series / "eia.ome.tif")) is _reader.read_input
    ld = npe2.read([str(series / "eia.ome.tif")], stack=False, plugin_name="iimdepth")[0]
    np.testing.assert_allclose(ld[0], centre.data, atol=1e-6)
    # not ours: a batch folder, a calibration frame, a text file
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    assert _reader.get_reader(str(tmp_path)) is None
    assert _reader.get_reader(str(sample / "white.png")) is None
    (tmp_path / "notes.txt").write_text("x")
    assert _reader.get_reader(str(tmp_path / "notes.txt")) is None
    assert _reader.get_reader([str(sample), str(sample)]) is None


def test_estimate_depth_widget_function_adds_scaled_layers(sample_layers):
    viewer = napari.components.ViewerModel()
    for ld in sample_layers:
        viewer.add_layer(napari.layers.Layer.create(*ld))
    added = _widget.estimate_depth(viewer.layers[0], method="cost-volume", wmf=True, interval=0, optics="",
                                   viewer=viewer)
    names = [layer.name for layer in viewer.layers]
    assert names[2:] == ["sample disparity [px]", "sample depth [um]", "sample point cloud"] == [a.name for a in added]
    disp, depth, cloud = viewer.layers[2:]
    lateral = 125.0 / 20.0
    for layer in (disp, depth):
        assert layer.data.shape == viewer.layers[0].data.shape
        np.testing.assert_allclose(layer.scale, [lateral, lateral])
    assert depth.colormap.name == "viridis" and disp.colormap.name == "turbo"
    # metric depth from the antleg optics (Eq. 3): depth = disparity * (-f_MLA * n_views_per_lens * n / M^2)
    from iimdepth.optics import PRESETS

    o = PRESETS["antleg"]
    loaded = viewer.layers[0].metadata["iimdepth"]["loaded"]
    n_per_lens = loaded.info["views_per_lens"][1]
    np.testing.assert_allclose(depth.data, o.depth_from_disparity(disp.data, view_step_px=o.lens_pitch_px / n_per_lens),
                               rtol=1e-5, atol=1e-4)
    assert np.isfinite(depth.data).all() and float(np.ptp(depth.data)) > 1.0  # a relief of micrometres
    assert cloud.ndim == 3 and len(cloud.data) == depth.data.size  # bright-field: every pixel is a point
    np.testing.assert_allclose(cloud.data[:, 0].min(), depth.data.min(), rtol=1e-5)  # z is the depth
    assert cloud.face_color.shape == (len(cloud.data), 4) and np.ptp(cloud.face_color[:, :3]) > 0
    # the cloud lies over the maps: its y, x span the maps' extent in micrometres
    h, w = depth.data.shape
    np.testing.assert_allclose([cloud.data[:, 1].max(), cloud.data[:, 2].max()], [(h - 1) * lateral, (w - 1) * lateral],
                               rtol=1e-5)


def test_widget_refuses_foreign_layers_and_builds_settings():
    from iimdepth.errors import InputError

    foreign = napari.layers.Image(np.zeros((4, 4), np.float32), name="plain")
    with pytest.raises(InputError, match="not opened by the iimdepth reader"):
        _widget.estimate_depth(foreign)
    s = _widget._settings("default", False, 0, " antleg ")
    assert (s.method, s.wmf, s.interval, s.optics, s.progress) == (None, False, None, "antleg", False)
    assert _widget._settings("epi-st", True, 2, "").interval == 2


def test_writer_saves_depth_as_ome_tiff(plugin, tmp_path, sample_layers):
    from iimdepth.io.ome import read_ome_map

    loaded = sample_layers[0][1]["metadata"]["iimdepth"]["loaded"]
    depth = np.linspace(-5, 5, 21 * 39, dtype=np.float32).reshape(21, 39)
    from iimdepth.optics import PRESETS

    layers = _widget.depth_layers(loaded, depth / 10, depth, _cloud(depth), PRESETS["antleg"], {"name": "test"})
    viewer = napari.components.ViewerModel()
    layer = viewer.add_layer(napari.layers.Layer.create(*layers[1]))
    out = tmp_path / "depth.ome.tif"
    written = npe2.write(str(out), [layer.as_layer_data_tuple()], plugin_name="iimdepth")
    assert written == [str(out)]
    back, info = read_ome_map(out)
    np.testing.assert_array_equal(back, depth)
    assert info == {"quantity": "depth", "unit": "um", "pixel_size_um": pytest.approx(6.25)}
    # and it opens again through the reader at its physical scale
    (data, meta, kind), = npe2.read([str(out)], stack=False, plugin_name="iimdepth")
    reopened = viewer.add_layer(napari.layers.Layer.create(data, meta, kind))
    np.testing.assert_array_equal(reopened.data, depth)
    np.testing.assert_allclose(reopened.scale, [6.25, 6.25])
    assert [str(u) for u in reopened.units] == ["micrometer", "micrometer"] and reopened.colormap.name == "viridis"
    import tifffile

    tifffile.imwrite(tmp_path / "other.ome.tif", depth, ome=True)  # an OME-TIFF that is no iimdepth map
    assert _reader.get_reader(str(tmp_path / "other.ome.tif")) is None
    with pytest.raises(Exception, match="2-D maps"):
        npe2.write(str(tmp_path / "v.ome.tif"), [(np.zeros((2, 3, 4, 5)), {"name": "v"}, "image")],
                   plugin_name="iimdepth")


def _cloud(depth):
    from iimdepth.optics import PRESETS
    from iimdepth.reconstruct import point_cloud

    xyz = PRESETS["antleg"].backproject(depth / 10)
    return point_cloud(xyz, np.ones(depth.shape + (3,), np.float32), unit="um")


def test_reader_passes_on_what_is_not_an_iimdepth_input(tmp_path):
    """napari's contract: None for what the reader cannot read (other readers then try), never an
    exception: a FIFO, no path, and an ordinary image with no white or dark frame beside it."""
    import os

    from iimdepth.io.images import write_image

    os.mkfifo(tmp_path / "fifo")
    write_image(tmp_path / "photo.png", np.random.default_rng(0).uniform(0, 1, (32, 48, 3)).astype(np.float32))
    for path in (tmp_path / "fifo", None, b"x", tmp_path / "photo.png"):
        assert _reader.get_reader(path) is None, path


def test_writer_refuses_bad_targets_and_takes_foreign_metadata(tmp_path):
    from iimdepth.errors import InputError
    from iimdepth.napari_plugin._writer import write_map

    a = np.ones((8, 8), np.float32)
    (tmp_path / "folder").mkdir()
    (tmp_path / "afile").write_text("x")
    with pytest.raises(InputError, match="existing folder"):
        write_map(tmp_path / "folder", a, {})
    with pytest.raises(InputError, match="lies below"):
        write_map(tmp_path / "afile" / "m.ome.tif", a, {})
    assert not list(tmp_path.glob(".*part*"))
    for i, meta in enumerate((None, {"metadata": {"iimdepth": "junk"}}, {"metadata": {"iimdepth": {"method": "x"}}})):
        assert Path(write_map(tmp_path / f"m{i}.ome.tif", a, meta)[0]).is_file()
    with pytest.raises(InputError, match="not opened by the iimdepth reader"):
        _widget._loaded_of(type("L", (), {"metadata": {"iimdepth": {"kind": "views"}}, "name": "x"})())
    for junk in ({"loaded": "garbage"}, {"source": 5}, "not a dict"):  # AttributeError / TypeError before
        with pytest.raises(InputError, match="not opened by the iimdepth reader"):
            _widget._loaded_of(type("L", (), {"metadata": {"iimdepth": junk}, "name": "x"})())
    with pytest.raises(InputError, match="is a depth map, a result"):  # it was decoded as a capture
        _widget._loaded_of(type("L", (), {"metadata": {"iimdepth": {"quantity": "depth", "source": "d.ome.tif"}},
                                          "name": "depth"})())
    # audit 2026-12-23: a blank layer name wrote a file the reader refused, a pixel size written as text
    # and a multiscale layer raised TypeError / ValueError
    from iimdepth.io.ome import read_ome_map

    back, info = read_ome_map(write_map(tmp_path / "blank.ome.tif", a, {"name": " "})[0])
    assert info["quantity"] == "map"
    info = read_ome_map(write_map(tmp_path / "text.ome.tif", a, {"metadata": {"iimdepth": {"pixel_size_um": "6.25"}}})[0])[1]
    assert info["pixel_size_um"] == 6.25
    with pytest.raises(InputError, match="is no number"):
        write_map(tmp_path / "bad.ome.tif", a, {"metadata": {"iimdepth": {"pixel_size_um": "six"}}})
    back, _ = read_ome_map(write_map(tmp_path / "multi.ome.tif", [a, a[::2, ::2]], {})[0])
    assert back.shape == (8, 8)
