"""refined-cv: the learned refiner of the star cost volume, its features, training, resume and export."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from iimdepth.errors import InputError
from iimdepth.models.refiner import OFFSETS, RefinedCostVolume, build_refiner, features, load_refiner, run_refiner


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """Three small synthetic HCI folders with GT (two to train on, one to validate)."""
    from iimdepth.io.hci import write_hci
    from iimdepth.synth import generate

    root = tmp_path_factory.mktemp("refiner_scenes")
    for split, seeds in (("train", (21, 22)), ("val", (23,))):
        for s in seeds:
            lf = generate(s, size=64, views=9, disparity_range=(-1.0, 1.0))
            write_hci(lf, root / split / f"scene_{s}")
    return root


def _config(root, out, **train):
    from iimdepth.train.refiner import refiner_config

    raw = {"model": {"name": "refiner", "width": 8, "dilations": [1, 2], "gate": True},
           "data": {"train": [str(root / "train")], "validation": [str(root / "val")], "cache": str(out / "cache"),
                    "method": {"disparity_range": [-1.5, 1.5], "n_labels": 31}},
           "train": {"steps": 24, "batch_size": 4, "crop": 32, "validate_every": 8, "seed": 3, "out": str(out / "run"),
                     **train}}
    return refiner_config(raw, where="test.toml", base=out)


def test_features_are_relative_to_the_minimum_and_blind_to_the_disparity_level(rng):
    cost = rng.uniform(0.02, 0.1, (13, 20, 24)).astype(np.float32)
    base = rng.normal(0, 0.3, (20, 24)).astype(np.float32)
    grey = rng.uniform(0, 1, (20, 24)).astype(np.float32)
    f = features(cost, base, grey, 0.1)
    assert f.shape == (16, 20, 24) and f.dtype == np.float32
    assert np.allclose(f[:13].min(axis=0), 0) and np.allclose(f[13], cost.min(axis=0) / 0.1)
    # a constant added to the whole map changes no channel: the refiner sees structure, not the level
    assert np.allclose(features(cost, base + 2.5, grey, 0.1), f, atol=1e-5)
    with pytest.raises(InputError):
        features(cost, base[:5], grey, 0.1)


@pytest.mark.parametrize("gate", [False, True])
def test_untrained_refiner_is_the_soft_minimum_of_the_cost_curve(gate):
    """At initialisation the refiner returns (near) the minimum of each pixel's residual cost curve (with
    the gate: 95 % of it, sigmoid(3))."""
    net = build_refiner(width=8, gate=gate).eval()
    offs = np.asarray(OFFSETS)
    truth = np.array([-0.4, 0.0, 0.25])
    cost = (0.02 + 0.5 * (offs[:, None] - truth[None]) ** 2).astype(np.float32)[:, None, :] * np.ones((1, 4, 1), np.float32)
    f = features(np.minimum(cost, 0.1), np.zeros((4, 3), np.float32), np.zeros((4, 3), np.float32), 0.1)
    off, p = run_refiner(net, f)
    assert np.allclose(p.sum(axis=0), 1, atol=1e-5)
    assert np.abs(off - truth[None]).max() < (0.08 if gate else 0.06)


def test_refiner_options_are_checked():
    with pytest.raises(InputError, match="offsets"):
        build_refiner(offsets=(0.1, 0.0, 0.2))
    with pytest.raises(InputError, match="width"):
        build_refiner(width=2)
    with pytest.raises(InputError, match="bad options"):
        build_refiner(colour=True)
    with pytest.raises(InputError, match="gate"):
        build_refiner(gate="yes")


def test_config_keys_are_checked(scenes, tmp_path):
    from iimdepth.train.refiner import refiner_config

    with pytest.raises(InputError, match="unknown key"):
        refiner_config({"model": {"name": "refiner"}, "data": {"train": ["x"]}, "train": {"stpes": 3}},
                       where="c.toml", base=tmp_path)
    with pytest.raises(InputError, match="unknown section"):
        refiner_config({"model": {"name": "refiner"}, "data": {"train": ["x"]}, "augment": {}},
                       where="c.toml", base=tmp_path)
    with pytest.raises(InputError, match="lists no scenes"):
        refiner_config({"model": {"name": "refiner"}}, where="c.toml", base=tmp_path)
    ok = {"model": {"name": "refiner"}, "data": {"train": ["x"]}}
    with pytest.raises(InputError, match="loss must be"):
        refiner_config({**ok, "train": {"loss": "l2"}}, where="c.toml", base=tmp_path)
    with pytest.raises(InputError, match="select must be"):
        refiner_config({**ok, "train": {"select": "train_mae"}}, where="c.toml", base=tmp_path)
    assert refiner_config({**ok, "train": {"loss": "log", "select": "val_badpix_0.07"}}, where="c.toml",
                          base=tmp_path).train.loss == "log"


def test_training_resumes_exactly_and_exports(scenes, tmp_path):
    """24 steps are too few to promise a lower error (0.079 -> 0.093 px measured); that the training lowers
    it is test_training_beats_the_cost_volume_it_refines (150 steps)."""
    from iimdepth.train.refiner import export, train

    torch.set_num_threads(1)
    one = _config(scenes, tmp_path / "a")
    s = train(one, progress=False)
    assert s["reason"] == "done" and s["global_step"] == 24
    log = (tmp_path / "a" / "run" / "log.csv").read_text().splitlines()
    assert len(log) == 4  # header + a row every 8 steps
    # the same run in two sessions (stopped after 10 steps, resumed) ends with the same weights
    two = _config(scenes, tmp_path / "b")
    assert train(two, progress=False, max_steps=10)["reason"] == "max_steps"
    with pytest.raises(InputError, match="--resume"):
        train(two, progress=False)
    assert train(two, progress=False, resume=True)["global_step"] == 24
    sa = torch.load(tmp_path / "a" / "run" / "checkpoint.pt", weights_only=False)["model"]
    sb = torch.load(tmp_path / "b" / "run" / "checkpoint.pt", weights_only=False)["model"]
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    other = _config(scenes, tmp_path / "b", lr=5e-4)
    with pytest.raises(InputError, match="another refiner config"):
        train(other, progress=False, resume=True)

    path = export(one, tmp_path / "r.safetensors")
    net = load_refiner(path)
    assert net.options["width"] == 8 and net.weights_info["training"]["train_scenes"] == ["scene_21", "scene_22"]
    # the exported refiner as a method: the shape and range of a DepthMethod, a confidence in [0, 1]
    from iimdepth.methods import accepts, get_method
    from iimdepth.synth import generate

    lf = generate(23, size=64, views=9, disparity_range=(-1.0, 1.0))
    m = get_method("refined-cv", weights=path, disparity_range=(-1.5, 1.5), n_labels=31)
    d, conf = m.estimate_with_confidence(lf)
    assert d.shape == lf.size and d.dtype == np.float32 and np.isfinite(d).all()
    assert conf.shape == lf.size and 0 <= conf.min() and conf.max() <= 1
    base = m.cv.estimate(lf)
    assert np.abs(d - base).max() <= max(OFFSETS) + 1e-5
    assert accepts("refined-cv", "disparity_range") and accepts("refined-cv", "n_views")


def test_training_beats_the_cost_volume_it_refines(scenes, tmp_path):
    """Long enough to learn: the refined maps of the validation scene are closer to the GT than the base."""
    from iimdepth.train.refiner import train

    torch.set_num_threads(2)
    cfg = _config(scenes, tmp_path, steps=150, validate_every=150, lr=3e-3, batch_size=8, loss="log")
    train(cfg, progress=False)
    import csv

    row = list(csv.DictReader(open(tmp_path / "run" / "log.csv")))[-1]
    assert float(row["val_mae"]) < float(row["base_val_mae"])


def test_wrong_weights_are_refused(tmp_path):
    with pytest.raises(InputError, match="not found"):
        RefinedCostVolume(weights=tmp_path / "none.safetensors")
    from iimdepth.models.inference import PAPER_WEIGHTS

    with pytest.raises(InputError, match="not the refiner"):
        RefinedCostVolume(weights=PAPER_WEIGHTS)


@pytest.mark.parametrize("seed", [9401, 9403])
def test_shipped_capture_refiner_beats_the_cost_volume_on_a_simulated_capture(seed, tmp_path):
    """A small simulated opaque specimen with real capture traits (a seed in neither the training
    captures, 9300-9359, nor the fixed evaluation set, 9200-9205), decoded by run's load stage: the
    shipped refiner lowers both MSE x100 and BadPix(0.07) of the cost volume it refines."""
    import math
    import warnings
    from dataclasses import replace

    from iimdepth.io.capture import write_capture
    from iimdepth.metrics import badpix, mse_x100
    from iimdepth.pipeline import RunSettings, choose_method, load_input
    from iimdepth.synth.captures import draw_traits, simulate_real_capture

    t = draw_traits(seed, "specimen")
    t = replace(t, size=(64, 72), views_per_lens=15, usable_views=9,
                simulate=dict(t.simulate, pitch=(15.4, 15.6), aperture=math.sqrt(2) * 9 / 15))
    cap, _ = simulate_real_capture(t)
    folder = write_capture(cap, tmp_path / "cap")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        lf = load_input(folder, RunSettings(progress=False)).lightfield
    gt = lf.disparity
    refined, info = choose_method("refined-cv", kind="capture")
    assert info["defaults_for_captures"] == {"disparity_range": [-1.0, 1.0]}
    plain, _ = choose_method("cost-volume", kind="capture")
    d_ref, d_cv = refined.estimate(lf, interval=1), plain.estimate(lf, interval=1)
    assert mse_x100(d_ref, gt, border=8) < mse_x100(d_cv, gt, border=8)
    assert badpix(d_ref, gt, 0.07, border=8) < badpix(d_cv, gt, 0.07, border=8)


def test_a_refiner_of_another_method_refines_that_method(scenes, tmp_path):
    """``[data] base``: the features are built around that method's estimate, the export records it and
    the method built from the weights starts from it."""
    from iimdepth.train.refiner import export, refiner_config, train

    raw = {"model": {"name": "refiner", "width": 8, "dilations": [1]},
           "data": {"train": [str(scenes / "train")], "cache": str(tmp_path / "cache"), "base": "epi-st"},
           "train": {"steps": 4, "batch_size": 2, "crop": 32, "validate_every": 4, "out": str(tmp_path / "run")}}
    cfg = refiner_config(raw, where="t.toml", base=tmp_path)
    train(cfg, progress=False)
    path = export(cfg, tmp_path / "r.safetensors")
    from iimdepth.methods import get_method
    from iimdepth.synth import generate

    m = get_method("refined-cv", weights=path)
    assert m.base == "epi-st" and m.base_method.name == "epi-st"
    lf = generate(23, size=48, views=9, disparity_range=(-1.0, 1.0))
    d = m.estimate(lf)
    assert np.abs(d - m.base_method.estimate(lf)).max() <= max(OFFSETS) + 1e-5
    with pytest.raises(InputError, match="not a method"):
        refiner_config({**raw, "data": {**raw["data"], "base": "sgm"}}, where="t.toml", base=tmp_path)
