"""Optics: Eq. 1-3 of the IIM, the HCI cfg formula, TOML loading, presets, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from iimdepth.errors import InputError
from iimdepth.optics import (
    PRESETS,
    CameraGridOptics,
    IIMOptics,
    PixelOptics,
    load_optics,
    optics_from_dict,
    optics_from_hci_params,
    preset_names,
)


def _eq1(o: IIMOptics, i: float, x: float, z: float) -> float:
    """The paper's Eq. 1 restated (sensor micrometres)."""
    f, fc, phi, g = o.f_mla_um, o.f_camera_mm * 1e3, o.pitch_um, o.gap_mm * 1e3
    return (f * fc * (i * phi - x) - fc * i * phi * (z - f)) / ((g - f) * (z - f))


def test_presets_exist_and_match_their_sources():
    assert {"paper-iim", "antleg"} <= set(preset_names())
    antleg = PRESETS["antleg"]
    # README: effective pixel 4.55 um, 125 um pitch -> about 27.5 px per lens (the measured pitch).
    assert antleg.sensor_pixel_um / antleg.relay_magnification == pytest.approx(4.55, abs=1e-3)
    assert antleg.lens_pitch_px == pytest.approx(27.47, abs=0.01)
    assert antleg.medium_index == 1.33
    paper = PRESETS["paper-iim"]
    assert paper.lens_pitch_px == pytest.approx(53.0, abs=0.01)  # 4028 px / 76 lenses
    assert paper.mla_f_number == pytest.approx(19.2)


def test_eq2_is_the_within_lens_shift_of_eq1():
    o = PRESETS["paper-iim"]
    x, z = 37.0, o.f_mla_um + 5000.0
    lattice_step = -o.relay_magnification * o.pitch_um  # image of the lens centres (z -> infinity)
    shift = _eq1(o, 3, x, z) - _eq1(o, 2, x, z) - lattice_step
    assert shift == pytest.approx(float(o.ei_shift_um(z)), rel=1e-12)
    assert float(o.ei_shift_um(z, lens_step=3)) == pytest.approx(3 * shift, rel=1e-12)


def test_view_disparity_is_the_dual_of_eq2():
    """Simulate a point through the pinhole-lens model of Eq. 1 and measure its disparity between views."""
    o = PRESETS["antleg"]
    pix = o.sensor_pixel_um
    for zeta in (-800.0, -50.0, 120.0, 3000.0):  # micrometres in front of the MLA
        z = o.f_mla_um + zeta
        x = 3.3 * o.pitch_um
        lenses = np.arange(-40, 41)
        # within-lens offset (sensor px) of the point's image in each lens
        offset = (np.array([_eq1(o, i, x, z) for i in lenses]) + o.relay_magnification * lenses * o.pitch_um) / pix
        # view a sees the point through the (fractional) lens where the offset equals a
        lens_at = lambda a: np.interp(a, offset[::-1], lenses[::-1]) if offset[0] > offset[-1] else np.interp(
            a, offset, lenses)
        shift_per_view = lens_at(1.0) - lens_at(0.0)  # view pixels (lenses) per view step
        d_expected = -shift_per_view  # HCI: x_view = x_c - d * (u - uc)
        d = float(o.disparity_from_depth(zeta / o.axial_magnification))
        assert d == pytest.approx(d_expected, rel=1e-6)
        assert float(o.image_offset_from_disparity(d)) == pytest.approx(zeta, rel=1e-9)


def test_iim_depth_round_trip_sign_and_view_step():
    o = PRESETS["paper-iim"]
    d = np.linspace(-0.5, 0.5, 11)
    depth = o.depth_from_disparity(d)
    np.testing.assert_allclose(o.disparity_from_depth(depth), d, atol=1e-12)
    assert depth[0] > 0 > depth[-1]  # positive disparity = nearer the objective = negative depth
    # resampled decode: a view step of 0.5 sensor px doubles the depth per px of disparity
    np.testing.assert_allclose(o.depth_from_disparity(d, view_step_px=0.5), 2 * depth)
    # hand value: zeta = -d f_MLA n_lens ; depth = zeta n / M^2
    expected = -0.1 * 2400.0 * o.lens_pitch_px * 1.0 / 100.0
    assert float(o.depth_from_disparity(0.1)) == pytest.approx(expected)


def test_iim_backproject_is_orthographic():
    o = PRESETS["antleg"]
    d = np.zeros((5, 7))
    d[2, 3] = 0.2
    xyz = o.backproject(d)
    assert xyz.shape == (5, 7, 3) and xyz.dtype == np.float32
    np.testing.assert_allclose(xyz[0, 1, 0] - xyz[0, 0, 0], o.lateral_um_per_px, rtol=1e-6)
    np.testing.assert_allclose(xyz[1, 0, 1] - xyz[0, 0, 1], o.lateral_um_per_px, rtol=1e-6)
    assert xyz[2, 3, 0] == pytest.approx(0.0) and xyz[2, 3, 1] == pytest.approx(0.0)  # centre pixel
    assert xyz[2, 3, 2] == pytest.approx(float(o.depth_from_disparity(0.2)), rel=1e-6)


def test_hci_formula_against_hand_values():
    params = {"intrinsics": {"focal_length_mm": 100.0, "sensor_size_mm": 35.0, "image_resolution_x_px": 512},
              "extrinsics": {"baseline_mm": 100.0, "focus_distance_m": 7.0}, "meta": {"scene": "antinous"}}
    o = optics_from_hci_params(params)
    f_px = 100.0 / 35.0 * 512
    assert o.f_px == pytest.approx(f_px)
    z = np.array([3.0, 7.0, 12.0])
    d = 0.1 * f_px * (1 / z - 1 / 7.0)
    np.testing.assert_allclose(o.disparity_from_depth(z), d)
    np.testing.assert_allclose(o.depth_from_disparity(d), z)
    assert o.disparity_from_depth(7.0) == pytest.approx(0.0)
    # behind the cameras: NaN, not a negative depth
    assert np.isnan(o.depth_from_disparity(-1e6))
    xyz = o.backproject(np.zeros((4, 512)))
    assert xyz[0, 0, 2] == pytest.approx(7.0)
    assert xyz[0, 511, 0] == pytest.approx(255.5 * 7.0 / f_px)


def test_hci_antinous_cfg(antinous_dir):
    from iimdepth.io.hci import read_cfg

    o = optics_from_hci_params(read_cfg(antinous_dir / "parameters.cfg"))
    assert o.focus_distance_m == 7.0 and o.width_px == 512


def test_pixel_optics():
    o = PixelOptics()
    np.testing.assert_allclose(o.depth_from_disparity([1.0, -2.0]), [-1.0, 2.0])
    assert o.backproject(np.ones((2, 3))).shape == (2, 3, 3)


def test_toml_round_trip_and_table(tmp_path):
    p = tmp_path / "o.toml"
    p.write_text('kind = "iim"\npitch_um = 100\nf_mla_um = 2000\nf_camera_mm = 50\ngap_mm = 40\n'
                 'sensor_pixel_um = 5\nobjective_magnification = 20\n')
    o = load_optics(p)
    assert isinstance(o, IIMOptics) and o.pitch_um == 100 and o.medium_index == 1.0
    q = tmp_path / "q.toml"
    q.write_text('[optics]\nkind = "camera-grid"\nbaseline_mm = 50\nfocal_length_mm = 50\n'
                 'sensor_size_mm = 36\nwidth_px = 640\nfocus_distance_m = 2\n')
    assert isinstance(load_optics(q), CameraGridOptics)
    assert load_optics(o) is o
    assert optics_from_dict(o.to_dict()) == o


@pytest.mark.parametrize(
    "text, message",
    [
        ('kind = "iim"\npitch_um = 100\n', "missing optics field"),
        ('kind = "lens"\n', "unknown optics kind"),
        ('kind = "pixels"\nzscale = 2\n', "unknown optics field(s) zscale"),
        ('kind = "pixels"\nz_scale = -2\n', "z_scale must be a positive number"),
        ('kind = "pixels"\nz_scale = "big"\n', "must be a number"),
        ('kind = = 1', "not a valid TOML"),
        ('kind = "iim"\npitch_um = 100\nf_mla_um = 2000\nf_camera_mm = 50\ngap_mm = 1\n'
         'sensor_pixel_um = 5\nobjective_magnification = 20\n', "must exceed the MLA focal length"),
    ],
)
def test_bad_toml(tmp_path, text, message):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(InputError, match=message.replace("(", r"\(").replace(")", r"\)")) as info:
        load_optics(p)
    assert "bad.toml" in str(info.value)


def test_a_folder_named_like_a_preset_does_not_hide_it(tmp_path, monkeypatch):
    # the README's data layout has an antleg/ folder beside the command, and so does `--out antleg`
    monkeypatch.chdir(tmp_path)
    (tmp_path / "antleg").mkdir()
    assert load_optics("antleg") == load_optics(PRESETS["antleg"])


def test_bad_spec():
    with pytest.raises(InputError, match="neither a TOML file nor a preset"):
        load_optics("no-such-preset")
    with pytest.raises(InputError, match="no such optics file"):
        load_optics("/nonexistent/o.toml")
    with pytest.raises(InputError, match="view_step_px"):
        PRESETS["antleg"].depth_from_disparity(0.1, view_step_px=0)
    with pytest.raises(InputError, match="2-D"):
        PRESETS["antleg"].backproject(np.zeros(5))


README_TEXT = """An example capture.

SUMMARY OF OPTICAL PARAMETERS
-----------------------------

pixel-size 4.55 um
pitch 0.125 mm
focal-length 2433 um
magnification 20 x
na 0.5
medium-index 1.33

Other notes follow.
wavelength 510
"""


def optics_from_readme(path):
    from iimdepth.io.optics_meta import readme_optics
    from iimdepth.optics import optics_from_dict

    fields = readme_optics(path)
    return None if fields is None else optics_from_dict(fields, source=str(path))


def test_optics_from_a_readme_section(tmp_path):
    from iimdepth.io.optics_meta import find_readme_optics

    f = tmp_path / "README"
    f.write_text(README_TEXT)
    o = optics_from_readme(f)
    assert (o.pitch_um, o.f_mla_um, o.sensor_pixel_um, o.objective_magnification) == (125.0, 2433.0, 4.55, 20.0)
    assert o.medium_index == 1.33 and o.numerical_aperture == 0.5
    assert o.lens_pitch_px == pytest.approx(125.0 / 4.55)  # the effective pixel: unit relay
    assert find_readme_optics(tmp_path)[1] == f
    (tmp_path / "README").write_text("no optics here\n")
    assert optics_from_readme(f) is None and find_readme_optics(tmp_path) is None
    f.write_text(README_TEXT.replace("magnification 20 x\n", ""))
    with pytest.raises(InputError, match="lack 'magnification'"):
        optics_from_readme(f)
    f.write_text(README_TEXT.replace("pitch 0.125 mm", "pitch 125 furlong"))
    with pytest.raises(InputError, match="unknown length unit"):
        optics_from_readme(f)


def test_the_antleg_readme_gives_the_antleg_preset_depth(antleg_dir):
    """The shared capture's README describes the same microscope as the hand-made preset: same lens
    pitch in pixels and the same depth for any disparity."""

    o, preset = optics_from_readme(antleg_dir / "README"), PRESETS["antleg"]
    assert o.lens_pitch_px == pytest.approx(preset.lens_pitch_px, rel=1e-6)
    d = np.array([[-0.5, 0.0, 0.25, 1.0]])
    step = preset.lens_pitch_px / 27
    np.testing.assert_allclose(o.depth_from_disparity(d, view_step_px=step),
                               preset.depth_from_disparity(d, view_step_px=step), rtol=1e-9)
