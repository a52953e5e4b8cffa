"""Inference: tiled == whole, bf16 ~ fp32, weights I/O and errors, the DepthMethod, `iimdepth predict`,
and the rotation equivariance of the shipped model."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from iimdepth.errors import InputError
from iimdepth.lightfield import LightField
from iimdepth.models import build_model
from iimdepth.models.inference import (
    DEFAULT_WEIGHTS, CNNMethod, load_weights, predict_star, save_weights, tile_spans,
)


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    m = build_model("cnn3d2d", width=0.25).eval()
    with torch.no_grad():  # outputs of order 1 px, so that 1e-4 px is a meaningful tolerance
        last = m.pairs[0].convs[-1]
        last.weight.mul_(30)
        m.pairs[1].convs[-1].weight.mul_(30)
    return m


@pytest.fixture(scope="module")
def star():
    return np.random.default_rng(0).random((4, 9, 3, 45, 38), dtype=np.float32)


def test_tile_spans():
    assert tile_spans(10, 4) == [(0, 3), (3, 7), (7, 10)]
    assert tile_spans(5, 8) == [(0, 5)]


def test_tiled_equals_whole(net, star):
    whole = predict_star(net, star, tile=512, precision="fp32")
    assert whole.shape == (45, 38) and whole.std() > 0.05
    for tile in (16, 23):
        tiled = predict_star(net, star, tile=tile, precision="fp32")
        assert np.abs(tiled - whole).max() < 1e-4
    # and the whole-image pass equals the module called directly
    with torch.no_grad():
        direct = net(torch.from_numpy(star)[None])[0].numpy()
    assert np.abs(direct - whole).max() < 1e-4


@pytest.mark.bf16
def test_bf16_close_to_fp32(net, star):
    a = predict_star(net, star, precision="fp32")
    b = predict_star(net, star, precision="bf16")
    assert np.abs(a - b).mean() < 0.02 * np.abs(a).mean() + 1e-3


def test_bad_inputs(net, star):
    with pytest.raises(InputError, match="NaN"):
        bad = star.copy()
        bad[0, 0, 0, 3, 3] = np.nan
        predict_star(net, bad)
    with pytest.raises(InputError, match="9 views"):
        predict_star(net, star[:, :7])
    with pytest.raises(InputError, match=r"\(4, N, C, H, W\)"):
        predict_star(net, star[0])
    with pytest.raises(InputError, match="tile"):
        predict_star(net, star, tile=0)
    with pytest.raises(InputError, match="precision"):
        predict_star(net, star, precision="fp8")


def test_weights_round_trip_and_errors(tmp_path, net, star):
    p = save_weights(net, tmp_path / "w.safetensors", meta={"note": "test"})
    assert p.stat().st_size < 5e6
    info = json.loads((tmp_path / "w.json").read_text())
    assert info["model"] == "cnn3d2d" and info["options"]["width"] == 0.25 and info["note"] == "test"
    m2 = load_weights(p)
    a, b = predict_star(net, star, precision="fp32"), predict_star(m2, star, precision="fp32")
    assert np.abs(a - b).max() < 0.02 * np.abs(a).max()  # bfloat16 storage
    # bf16 storage: what was loaded is exactly what a bf16 path computes with (no second rounding)
    import torch

    for k, v in m2.state_dict().items():
        assert v.dtype == torch.float32 and torch.equal(v, v.to(torch.bfloat16).float()), k
    with pytest.raises(InputError, match="dtype"):
        save_weights(net, tmp_path / "x.safetensors", dtype="int8")
    with pytest.raises(InputError, match="not found") as err:
        load_weights(tmp_path / "missing.safetensors")
    assert "reinstall" not in str(err.value)
    from iimdepth.models.inference import WEIGHTS_DIR
    from iimdepth.models.refiner import load_refiner

    # a file of the package's own weights folder that is missing: the installation is incomplete
    for load in (load_weights, load_refiner):
        with pytest.raises(InputError, match="not found .*reinstall iimdepth"):
            load(WEIGHTS_DIR / "no_such_weights.safetensors")
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x00garbage" * 10)
    (tmp_path / "bad.json").write_text((tmp_path / "w.json").read_text())
    with pytest.raises(InputError, match="corrupt"):
        load_weights(bad)
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(InputError, match="corrupt weights metadata"):
        load_weights(bad)
    # tensors that do not fit the recorded model
    other = tmp_path / "other.safetensors"
    save_weights(build_model("cnn3d2d", width=0.125), other)
    (tmp_path / "other.json").write_text((tmp_path / "w.json").read_text())
    with pytest.raises(InputError, match="do not fit"):
        load_weights(other)


def test_method_errors(net):
    m = CNNMethod(model=net, precision="fp32")
    rng = np.random.default_rng(1)
    with pytest.raises(InputError, match="at least 9x9"):
        m.estimate(LightField(rng.random((5, 5, 16, 16, 3), dtype=np.float32)))
    views = rng.random((9, 9, 16, 16, 3), dtype=np.float32)
    views[3, 3, 2, 2, 1] = np.nan
    with pytest.raises(InputError, match="NaN"):
        m.estimate(LightField(views))
    with pytest.raises(InputError, match="disparity has shape"):
        LightField(rng.random((9, 9, 16, 16, 3), dtype=np.float32), disparity=np.zeros((16, 15), np.float32))
    grey = m.estimate(LightField(rng.random((9, 9, 16, 16, 1), dtype=np.float32)))
    assert grey.shape == (16, 16)
    # test-time augmentation over the 8 rotations/transposes makes the method exactly equivariant
    from iimdepth.lightfield import dihedral

    tta = CNNMethod(model=net, precision="fp32", tta=True)
    lf = LightField(rng.random((9, 9, 20, 20, 3), dtype=np.float32))
    base = tta.estimate(lf)
    v, _, _ = dihedral(lf.views, None, 5)
    _, expected, _ = dihedral(lf.views, base, 5)
    np.testing.assert_allclose(tta.estimate(LightField(np.ascontiguousarray(v))), expected, atol=1e-5)
    # interval: a 17x17 grid at interval 2 returns disparity per step of the original grid
    from iimdepth.epi import star_tensor

    lf = LightField(rng.random((17, 17, 16, 16, 3), dtype=np.float32))
    on_star = predict_star(net, star_tensor(lf.star(interval=2)), precision="fp32")
    np.testing.assert_allclose(m.estimate(lf, interval=2), on_star / 2, atol=1e-6)
    # by default the interval keeps a known disparity bound within the +-3 px per star step of training:
    # 1 where none is known, the largest that fits (2) for a capture's +-1 px
    at_1 = predict_star(net, star_tensor(lf.star(interval=1)), precision="fp32")
    np.testing.assert_allclose(m.estimate(lf), at_1, atol=1e-6)
    capture = LightField(lf.views, meta={"disparity_bound": 1.0})
    np.testing.assert_allclose(m.estimate(capture), on_star / 2, atol=1e-6)


# -- the shipped model ----------------------------------------------------------------------------------
shipped = pytest.mark.skipif(not DEFAULT_WEIGHTS.exists(), reason="no shipped weights")


@pytest.fixture(scope="module")
def scene():
    from iimdepth.synth import generate

    return generate(11, size=64, views=9)


@shipped
def test_registry_loads_the_shipped_weights():
    from iimdepth.methods import get_method

    m = get_method("cnn3d2d")
    assert m.name == "cnn3d2d" and m.model.weights_info["model"] == "cnn3d2d"
    assert DEFAULT_WEIGHTS.stat().st_size < 5e6


@shipped
def test_rotated_input_predicts_the_rotated_output(scene):
    """Equivariance of the trained model under the whole-light-field rotations of the augmentation."""
    from iimdepth.lightfield import dihedral

    m = CNNMethod()  # the fast precision of this machine (bf16 where it has AMX/AVX512-BF16, else fp32)
    base = m.estimate(scene)
    err = np.abs(base - scene.disparity)[8:-8, 8:-8].mean()
    for g in (1, 4, 6):
        v, d, _ = dihedral(scene.views, scene.disparity, g)
        pred = m.estimate(LightField(np.ascontiguousarray(v), disparity=np.ascontiguousarray(d)))
        _, expected, _ = dihedral(scene.views, base, g)
        diff = np.abs(pred - expected)[8:-8, 8:-8].mean()
        # a trained model is only approximately equivariant: the rotated prediction must differ from the
        # rotation of the original by clearly less than either differs from the GT
        assert diff < max(0.8 * err, 0.05), (g, diff, err)


@shipped
@pytest.mark.bf16
def test_bf16_matches_fp32_on_antinous_crop(antinous):
    from iimdepth.metrics import mse_x100

    lf = LightField(np.ascontiguousarray(antinous.views[:, :, 200:296, 200:296]),
                    disparity=np.ascontiguousarray(antinous.disparity[200:296, 200:296]))
    a = CNNMethod(precision="fp32").estimate(lf)
    b = CNNMethod(precision="bf16").estimate(lf)
    # the figure (full antinous in benchmarks/bench_network.py: 0.0009); measured 0.0066 on this crop
    assert abs(mse_x100(a, lf.disparity) - mse_x100(b, lf.disparity)) < 0.01


@shipped
def test_predict_command(tmp_path, scene):
    from click.testing import CliRunner

    from iimdepth.cli import cli
    from iimdepth.io.hci import write_hci
    from iimdepth.io.pfm import read_pfm

    folder = write_hci(scene, tmp_path / "scene")
    res = CliRunner().invoke(cli, ["predict", str(folder), "--out", str(tmp_path / "out")])
    assert res.exit_code == 0, res.output
    d = read_pfm(tmp_path / "out" / "disparity.pfm")
    assert d.shape == (64, 64) and (tmp_path / "out" / "disparity.png").exists()
    assert "mse_x100" in res.output
    res = CliRunner().invoke(cli, ["predict", str(folder), "--out", str(tmp_path / "tta"), "--tta"])
    assert res.exit_code == 0 and "8-fold TTA" in res.output, res.output
    d_tta = read_pfm(tmp_path / "tta" / "disparity.pfm")
    assert d_tta.shape == d.shape and not np.array_equal(d_tta, d)  # a different estimate of the same scene
    assert np.abs(d_tta - d).mean() < 0.5
    res = CliRunner().invoke(cli, ["predict", str(folder), "--out", str(tmp_path / "o2"),
                                   "--weights", str(tmp_path / "nope.safetensors")])
    assert res.exit_code == 2 and "not found" in res.output


@shipped
def test_barely_trained_weights_are_named_where_they_run(tmp_path):
    """The shipped EPI-ORM last validated at BadPix(0.07) 99.5 % (a constant map: 86.6 % on antinous): its
    compute record carries that validation and `run` warns; the paper's network (60.5 %) is not warned about."""
    from iimdepth.methods import get_method
    from iimdepth.models.inference import (BARELY_TRAINED_BADPIX, barely_trained_note, describe_validation,
                                           recorded_validation)
    from iimdepth.pipeline import RunSettings, run
    from iimdepth.synth import generate

    epiorm = get_method("epiorm").compute["weights"]
    assert epiorm["choice"] == "the shipped epiorm weights"
    val = epiorm["validation"]
    assert val["badpix_0.07"] >= BARELY_TRAINED_BADPIX and (val["step"], val["of_steps"]) == (300, 330)
    assert "step 300; saved at step 330" in describe_validation(val)
    assert "epiorm.safetensors is barely trained" in barely_trained_note(epiorm)
    paper = get_method("cnn3d2d").compute["weights"]
    assert 60 < paper["validation"]["badpix_0.07"] < 61 and barely_trained_note(paper) is None
    assert "the saved state" in describe_validation(paper["validation"])
    assert recorded_validation({"trained": {"last_log": {"val_mse_x100": 1.0}}}) is None  # no BadPix: no record
    assert recorded_validation({}) is None and barely_trained_note({"file": "x"}) is None

    from iimdepth.io.hci import write_hci

    folder = write_hci(generate(3, size=32, views=9), tmp_path / "scene")
    res = run(folder, tmp_path / "out", RunSettings(method="epiorm", progress=False))
    assert any("barely trained" in w for w in res.metrics["input"]["warnings"])
    assert res.metrics["compute"]["weights"]["validation"]["step"] == 300


def test_one_line_for_a_network_s_weights_in_every_command():
    """run, predict, the report and evaluate's results.md describe a network's weights by one function
    (they were four f-strings, and the report's left out the width)."""
    from iimdepth.models.inference import describe_weights

    val = {"mse_x100": 15.94, "badpix_0.07": 60.5, "step": 6500, "of_steps": 6500}
    w = {"file": "cnn3d2d.safetensors", "width": 1.0, "choice": "--weights paper", "validation": val}
    assert describe_weights(w) == ("cnn3d2d.safetensors (width 1; --weights paper); MSE x100 15.94, "
                                   "BadPix(0.07) 60.5 % in its last validation (step 6500, the saved state)")
    assert describe_weights(w, validation=False) == "cnn3d2d.safetensors (width 1; --weights paper)"
    assert describe_weights({"file": "x.safetensors", "width": 0.5}) == "x.safetensors (width 0.5)"
    assert describe_weights({}) == "the network"  # a record without a file still reads as a sentence


@shipped
def test_predict_on_a_small_grid_points_to_run_and_its_colour_figure_clips_percentiles(tmp_path, monkeypatch):
    """predict suggested '--method cost-volume --views 3', options it does not have; its colour figure used
    the full range where README (File formats) and run use the 0.5-99.5 percentiles (audit 2026-12-23)."""
    from click.testing import CliRunner

    import iimdepth.io.disparity as disp
    from iimdepth.cli import cli
    from iimdepth.io.hci import write_hci
    from iimdepth.io.pfm import read_pfm
    from iimdepth.synth import generate

    small = write_hci(generate(1, size=32, views=3), tmp_path / "small")
    r = CliRunner().invoke(cli, ["predict", str(small), "--quiet", "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "'iimdepth run --method cost-volume --views N'" in r.output
    assert "e.g. --method" not in r.output
    seen, orig = {}, disp.write_disparity_outputs

    def spy(d, out, *args, **kwargs):  # predict imports it from the module when it runs
        seen["range"] = kwargs.get("value_range")
        return orig(d, out, *args, **kwargs)

    monkeypatch.setattr(disp, "write_disparity_outputs", spy)
    scene = write_hci(generate(2, size=48, views=9), tmp_path / "scene")
    r = CliRunner().invoke(cli, ["predict", str(scene), "--quiet", "--out", str(tmp_path / "p")])
    assert r.exit_code == 0, r.output
    d = read_pfm(tmp_path / "p" / "disparity.pfm")
    assert seen["range"] == pytest.approx(tuple(np.percentile(d, [0.5, 99.5])), rel=1e-5)
