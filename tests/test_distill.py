"""Distillation of a slimmer cnn3d2d: filter pruning, teacher targets, the shipped networks' choice."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from iimdepth.errors import InputError
from iimdepth.models.paper import CNN3D2D, pruned_state


def _conv_layers(seq):
    return [m for m in seq if isinstance(m, (torch.nn.Conv2d, torch.nn.Conv3d))]


def test_pruning_keeps_the_strongest_filters_exactly():
    """A wide network whose extra maps are dead (zero filters) computes exactly what its pruned copy
    computes: pruning must find the live maps and slice the next layers' inputs to match (the pair
    stacks read two branches' maps concatenated)."""
    torch.manual_seed(0)
    big, small = CNN3D2D(width=0.5).eval(), CNN3D2D(width=0.25).eval()
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for seq in [b.convs for b in big.branches] + [p.convs for p in big.pairs]:
            for conv in _conv_layers(seq):
                n = conv.out_channels  # half of them live (the one-map output layer keeps its map)
                keep = torch.randperm(n, generator=gen)[: max(1, int(round(n / 2)))]
                dead = torch.ones(n, dtype=torch.bool)
                dead[keep] = False
                conv.weight[dead] = 0
                conv.bias[dead] = 0
                conv.bias[~dead] = 0.01
    state = pruned_state(big.state_dict(), small)
    small.load_state_dict(state)
    x = torch.rand(1, 4, 9, 3, 24, 20, generator=gen)
    with torch.no_grad():
        a, b = big(x), small(x)
    assert torch.allclose(a, b, atol=1e-5), (a - b).abs().max()
    # the live maps were found: no kept filter is all zero
    assert all(state[k].flatten(1).abs().sum(1).min() > 0 for k in state if k.endswith(".weight") and "merge" not in k)


def test_pruning_refuses_weights_that_cannot_be_cut():
    with pytest.raises(InputError, match="fewer than"):
        pruned_state(CNN3D2D(width=0.25).state_dict(), CNN3D2D(width=0.5))
    with pytest.raises(InputError, match="same structure"):
        pruned_state({"x": torch.zeros(1)}, CNN3D2D(width=0.25))


def _teacher(tmp_path: Path) -> Path:
    from iimdepth.models.inference import save_weights

    torch.manual_seed(3)
    return save_weights(CNN3D2D(width=0.125), tmp_path / "teacher.safetensors", dtype="float32")


def test_teacher_targets_replace_the_ground_truth_and_are_cached(tmp_path, monkeypatch):
    from iimdepth.io.hci import write_hci
    from iimdepth.models.inference import load_weights
    from iimdepth.synth import generate
    from iimdepth.train import distill
    from iimdepth.train.data import hci_scene

    write_hci(generate(5, size=32, views=9), tmp_path / "scene")
    scene = hci_scene(tmp_path / "scene", cache=tmp_path / "cache")
    teacher = _teacher(tmp_path)
    [got] = distill.with_teacher_targets([scene], teacher, cache=tmp_path / "cache", interval=1,
                                         progress=False)
    want = distill.teacher_map(load_weights(teacher), scene.views, interval=1)
    assert got.mask is None and np.array_equal(got.disparity, want)
    assert not np.allclose(got.disparity, scene.disparity, atol=0.5)  # an untrained teacher is no GT
    # the second time the cached map is read; the teacher is not run again
    monkeypatch.setattr("iimdepth.models.inference.load_weights",
                        lambda *a, **k: (_ for _ in ()).throw(AssertionError("teacher run twice")))
    [again] = distill.with_teacher_targets([scene], teacher, cache=tmp_path / "cache", interval=1,
                                           progress=False)
    assert np.array_equal(again.disparity, want)
    with pytest.raises(InputError, match="teacher weights not found"):
        distill.with_teacher_targets([scene], tmp_path / "none.safetensors", cache=tmp_path / "cache",
                                     interval=1, progress=False)


def test_star_only_folder_trains_only_with_a_teacher(tmp_path):
    """A folder without GT (the star-only HCI scenes) is training data for distillation, refused without."""
    from iimdepth.io.hci import write_hci
    from iimdepth.synth import generate
    from iimdepth.train.config import config_from_dict
    from iimdepth.train.data import load_scenes
    from iimdepth.train.loop import train

    lf = generate(6, size=40, views=9)
    write_hci(dataclasses.replace(lf, disparity=None), tmp_path / "nogt")  # no GT written
    teacher = _teacher(tmp_path)

    def cfg(**data):
        raw = {"model": {"width": 0.125},
               "data": {"cache": str(tmp_path / "cache"), "patch": 16, "patches_per_epoch": 8,
                        "sources": [{"kind": "hci", "paths": [str(tmp_path / "nogt")]}], **data},
               "train": {"epochs": 1, "batch_size": 4, "out": str(tmp_path / "run"), "bf16": False, "threads": 1,
                         "init": str(teacher.with_name("big.safetensors")), "init_prune": True}}
        return config_from_dict(raw, base=tmp_path)

    from iimdepth.models.inference import save_weights

    torch.manual_seed(4)
    save_weights(CNN3D2D(width=0.25), tmp_path / "big.safetensors", dtype="float32")
    with pytest.raises(InputError, match="needs gt_disp_lowres"):
        load_scenes(cfg().data, progress=False)
    c = cfg(teacher=str(teacher))
    [scene] = load_scenes(c.data, progress=False)
    assert np.isfinite(scene.disparity).all() and scene.mask is None
    summary = train(c, progress=False, max_steps=2)  # pruned init from the width-0.25 net, teacher targets
    assert summary["global_step"] == 2
    from iimdepth.models.inference import read_weights_info
    from iimdepth.train.loop import export_weights

    out = export_weights(tmp_path / "run", tmp_path / "student.safetensors", which="checkpoint")
    assert read_weights_info(out)["distilled_from"] == "teacher.safetensors"
    umask = os.umask(0)
    os.umask(umask)
    assert out.stat().st_mode & 0o777 == 0o666 & ~umask  # as an ordinary open() makes it, not 0600


def test_init_prune_needs_init(tmp_path):
    from iimdepth.train.config import config_from_dict

    with pytest.raises(InputError, match="init_prune needs init"):
        config_from_dict({"train": {"init_prune": True}}, base=tmp_path)


def test_auto_weights_follow_the_compute_path(monkeypatch):
    from iimdepth.models import inference

    monkeypatch.setattr(inference, "resolve_precision", lambda p, d: "fp32")
    monkeypatch.setattr(inference, "SLIM_FOR_FP32_CPUS", True)
    path, why = inference.choose_weights(None, "cpu")
    assert path == inference.SLIM_WEIGHTS and "fp32" in why
    monkeypatch.setattr(inference, "SLIM_FOR_FP32_CPUS", False)  # the paper's, with the hint to the slim one
    path, why = inference.choose_weights(None, "cpu")
    assert path == inference.PAPER_WEIGHTS and "--weights slim" in why
    monkeypatch.setattr(inference, "resolve_precision", lambda p, d: "bf16")
    assert inference.choose_weights("auto", "cpu")[0] == inference.PAPER_WEIGHTS
    assert inference.choose_weights("slim", "cpu")[0] == inference.SLIM_WEIGHTS
    assert inference.choose_weights("paper", "cpu")[0] == inference.PAPER_WEIGHTS
    assert inference.choose_weights("my.safetensors", "cpu")[0] == Path("my.safetensors")



def test_shipped_slim_network_is_the_paper_architecture_at_half_width():
    from iimdepth.models.inference import SLIM_WEIGHTS, load_weights

    net = load_weights(SLIM_WEIGHTS)
    assert isinstance(net, CNN3D2D) and net.width == 0.5 and net.weights_info["model"] == "cnn3d2d"
    assert net.weights_info["distilled_from"] == "cnn3d2d.safetensors"


def _star_only_folder(tmp_path: Path, seed: int = 7, size: int = 48) -> tuple[Path, np.ndarray]:
    """A synthetic scene written as an HCI folder without GT; returns the folder and the GT kept aside."""
    from iimdepth.io.hci import write_hci
    from iimdepth.synth import generate

    lf = generate(seed, size=size, views=9)
    write_hci(dataclasses.replace(lf, disparity=None), tmp_path / f"nogt{seed}")
    return tmp_path / f"nogt{seed}", lf.disparity


def test_method_targets_keep_the_most_confident_pixels_and_are_cached(tmp_path, monkeypatch):
    """Pseudo-labels: a method's estimate of a folder without GT becomes its target on the `keep`
    fraction of highest confidence; those pixels are closer to the truth than the rest; the second
    load reads the cache instead of running the method again."""
    from iimdepth import methods
    from iimdepth.io.hci import read_hci
    from iimdepth.train import distill
    from iimdepth.train.data import hci_scene

    folder, gt = _star_only_folder(tmp_path)
    scene = hci_scene(folder, cache=tmp_path / "cache", require_gt=False)
    assert np.isnan(scene.disparity).all()
    got = distill.with_method_targets(scene, folder, "cost-volume", {}, keep=0.7, cache=tmp_path / "cache")
    want, conf = methods.estimate(methods.get_method("cost-volume"), read_hci(folder))
    assert np.array_equal(got.disparity, want)
    assert got.mask.mean() == pytest.approx(0.7, abs=0.02)
    assert conf[got.mask].min() >= conf[~got.mask].max()  # the most confident, no other
    err = np.abs(want - gt)
    assert err[got.mask].mean() < err[~got.mask].mean()
    monkeypatch.setattr(methods, "get_method", lambda *a, **k: (_ for _ in ()).throw(AssertionError("run twice")))
    again = distill.with_method_targets(scene, folder, "cost-volume", {}, keep=1.0, cache=tmp_path / "cache")
    assert np.array_equal(again.disparity, want) and again.mask.all()  # another keep needs no new estimate
    # other options are another cache entry (here: the method would have to run, and is refused above)
    with pytest.raises(AssertionError, match="run twice"):
        distill.with_method_targets(scene, folder, "cost-volume", {"colour": False}, keep=1.0, cache=tmp_path / "cache")


def test_method_targets_need_a_confidence(tmp_path, monkeypatch):
    from iimdepth import methods
    from iimdepth.train import distill
    from iimdepth.train.data import hci_scene

    folder, _ = _star_only_folder(tmp_path, size=32)
    scene = hci_scene(folder, cache=tmp_path / "cache", require_gt=False)
    monkeypatch.setattr(methods, "estimate", lambda m, lf, **k: (np.zeros(lf.size, np.float32), None))
    with pytest.raises(InputError, match="gives no confidence"):
        distill.with_method_targets(scene, folder, "cost-volume", {}, keep=0.8, cache=tmp_path / "cache")


def test_sources_with_method_targets_and_weights_load_and_train(tmp_path):
    """A config with a pseudo-labelled star-only source beside a synthetic one: its scene carries the
    mask and the weight, the sampler draws it in proportion to area x weight, and a training step runs."""
    from iimdepth.train.config import config_from_dict
    from iimdepth.train.data import PatchSampler, load_scenes
    from iimdepth.train.loop import train

    folder, _ = _star_only_folder(tmp_path, size=48)
    raw = {"model": {"width": 0.125},
           "data": {"cache": str(tmp_path / "cache"), "patch": 16, "patches_per_epoch": 8,
                    "sources": [{"kind": "hci", "paths": [str(folder)], "targets": "cost-volume", "keep": 0.5,
                                 "weight": 3.0},
                                {"kind": "synthetic", "count": 1, "seed": 11, "size": 48}]},
           "train": {"epochs": 1, "batch_size": 4, "out": str(tmp_path / "run"), "bf16": False, "threads": 1}}
    cfg = config_from_dict(raw, base=tmp_path)
    pseudo, synth = load_scenes(cfg.data, progress=False)
    assert pseudo.weight == 3.0 and synth.weight == 1.0
    assert pseudo.mask.mean() == pytest.approx(0.5, abs=0.02) and np.isfinite(pseudo.disparity).all()
    sampler = PatchSampler([pseudo, synth], cfg.data, cfg.augment, seed=0)
    drawn = np.array([sampler._next_origin()[0] for _ in range(4000)])
    assert (drawn == 0).mean() == pytest.approx(0.75, abs=0.03)  # equal areas, weights 3 : 1
    _, _, masks = sampler.batch(16)
    assert 0 < masks.mean() < 1  # the left-out pixels do not count in the loss
    assert train(cfg, progress=False, max_steps=1)["global_step"] == 1


@pytest.mark.parametrize("source, message", [
    ({"kind": "synthetic", "count": 1, "targets": "cost-volume"}, "belong to an hci source"),
    ({"kind": "hci", "paths": ["x"], "targets": "no-such"}, "targets must be a method"),
    ({"kind": "hci", "paths": ["x"], "targets": "cost-volume", "target_options": {"bogus": 1}}, "bogus are not options"),
    ({"kind": "hci", "paths": ["x"], "targets": "cost-volume", "keep": 0.0}, "keep must be in"),
    ({"kind": "hci", "paths": ["x"], "targets": "cost-volume", "keep": 1.5}, "keep must be in"),
    ({"kind": "hci", "paths": ["x"], "keep": 0.5}, "belong to an hci source"),
    ({"kind": "hci", "paths": ["x"], "weight": 0.0}, "weight must be > 0"),
])
def test_bad_method_target_settings_are_refused_at_load(tmp_path, source, message):
    from iimdepth.train.config import config_from_dict

    with pytest.raises(InputError, match=message):
        config_from_dict({"data": {"sources": [source]}}, base=tmp_path)


def test_teacher_and_method_targets_do_not_mix(tmp_path):
    from iimdepth.train.config import config_from_dict

    (tmp_path / "t.safetensors").write_bytes(b"")
    with pytest.raises(InputError, match="cannot be combined"):
        config_from_dict({"data": {"teacher": "t.safetensors", "sources": [
            {"kind": "hci", "paths": ["x"], "targets": "cost-volume"}]}}, base=tmp_path)


def test_the_weights_file_a_method_reads_keys_its_pseudo_labels(tmp_path):
    """New network weights under the same option give new pseudo-labels (another cache folder)."""
    from iimdepth.train.distill import method_targets_key

    a, b = tmp_path / "a.safetensors", tmp_path / "b.safetensors"
    a.write_bytes(b"one")
    b.write_bytes(b"two")
    assert method_targets_key("cnn3d2d-cv", {"weights": str(a)}) != method_targets_key("cnn3d2d-cv", {"weights": str(b)})
    # the same path and option, the file rewritten: another key (the paths above differ in the options anyway)
    before = method_targets_key("cnn3d2d-cv", {"weights": str(a)})
    assert method_targets_key("cnn3d2d-cv", {"weights": str(a)}) == before  # unchanged weights: the same entry
    a.write_bytes(b"retrained")
    assert method_targets_key("cnn3d2d-cv", {"weights": str(a)}) != before
    assert method_targets_key("cost-volume", {}) == method_targets_key("cost-volume", {})
