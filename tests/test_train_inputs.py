"""Training configs and caches a user can get wrong: one clear error each, and no silently wrong data
(a cache entry of another folder, of an older state of the folder, truncated or of the wrong shape)."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from iimdepth.errors import InputError
from iimdepth.io.hci import write_hci
from iimdepth.synth import generate
from iimdepth.train.config import config_from_dict
from iimdepth.train.data import hci_scene, load_scenes


def _load(raw: dict, tmp_path: Path):
    return config_from_dict(raw, base=tmp_path)


@pytest.mark.parametrize("raw, message", [
    ({"model": 3}, r"\[model\]: must be a table"),
    ({"data": 3}, r"\[data\]: must be a table"),
    ({"data": {"sources": [{"count": 2}]}}, "needs kind"),
    ({"data": {"sources": [{"kind": "hci", "paths": [1]}]}}, "a path must be a non-empty string"),
    ({"validation": {"scenes": [3]}}, "a path must be a non-empty string"),
    ({"data": {"sources": [{"kind": "synthetic", "count": 1, "disparity_range": ["a", "b"]}]}}, "disparity_range"),
    ({"data": {"sources": [{"kind": "synthetic", "count": 1, "disparity_range": [-float("inf"), 1.0]}]}},
     r"#1: disparity_range"),
    ({"augment": {"gamma": [float("inf"), float("inf")]}}, "gamma must be"),
    ({"augment": {"scale_range": [0.5, float("inf")]}}, "scale_range must be"),
    ({"train": {"threads": 10**9}}, "threads must be an integer in 0..1024"),
    ({"train": {"batch_size": 0}}, "batch_size must be an integer >= 1"),
    ({"data": {"sources": [{"kind": "hci", "paths": ["x"], "targets": "cnn3d2d"}]}}, "gives no confidence"),
    ({"data": {"teacher": "missing.safetensors"}}, "no such weights file"),
])
def test_bad_configs_are_refused_at_load(tmp_path, raw, message):
    with pytest.raises(InputError, match=message):
        _load(raw, tmp_path)


def test_a_synthetic_validation_scene_of_a_training_seed_is_refused(tmp_path):
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-m", "iimdepth", "synth", str(tmp_path / "val"), "--scenes", "1",
                           "--seed", "3", "--size", "32"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    [folder] = (tmp_path / "val").iterdir()
    src = {"kind": "synthetic", "count": 2, "seed": 2, "size": 32}
    with pytest.raises(InputError, match=r"synthetic seed 3.*never be trained on"):
        _load({"data": {"sources": [src]}, "validation": {"scenes": [str(folder)]}}, tmp_path)
    _load({"data": {"sources": [{**src, "seed": 4}]}, "validation": {"scenes": [str(folder)]}}, tmp_path)  # no overlap


def _nogt(tmp_path: Path, where: str, seed: int) -> Path:
    lf = generate(seed, size=32, views=9)
    return write_hci(dataclasses.replace(lf, disparity=None), tmp_path / where / "s1")


def test_folders_of_one_name_are_different_scenes_with_their_own_labels(tmp_path):
    a, b = _nogt(tmp_path, "one", 1), _nogt(tmp_path, "two", 2)
    raw = {"data": {"cache": str(tmp_path / "cache"), "patch": 16,
                    "sources": [{"kind": "hci", "paths": [str(a), str(b)], "targets": "cost-volume"}]}}
    sa, sb = load_scenes(_load(raw, tmp_path).data, progress=False)
    assert sa.name != sb.name and not np.allclose(sa.disparity, sb.disparity)


def test_a_changed_folder_is_read_again(tmp_path):
    folder = write_hci(generate(1, size=32, views=9), tmp_path / "s")
    first = hci_scene(folder, cache=tmp_path / "cache")
    shutil.copy(write_hci(generate(2, size=32, views=9), tmp_path / "other") / "input_Cam040.png",
                folder / "input_Cam040.png")
    second = hci_scene(folder, cache=tmp_path / "cache")
    assert first.name != second.name and not np.array_equal(first.views[4, 4], second.views[4, 4])


def test_a_folder_cached_without_gt_is_still_refused_without_targets(tmp_path):
    folder = _nogt(tmp_path, "one", 1)
    hci_scene(folder, cache=tmp_path / "cache", require_gt=False)  # as a targets run caches it
    with pytest.raises(InputError, match="needs gt_disp_lowres"):
        hci_scene(folder, cache=tmp_path / "cache")


def _cached_synthetic(tmp_path: Path) -> tuple[dict, Path]:
    raw = {"data": {"cache": str(tmp_path / "cache"), "patch": 16,
                    "sources": [{"kind": "synthetic", "count": 1, "seed": 5, "size": 32}]}}
    load_scenes(_load(raw, tmp_path).data, progress=False)
    [folder] = (tmp_path / "cache").glob("synth-*")
    return raw, folder


def test_cached_scenes_are_whole_folders_with_the_umask_permissions(tmp_path):
    """A cache entry is written through io.atomic.atomic_dir: no temporary sibling left, permissions of the
    umask (mkdtemp's 0700 kept other users of a shared cache out), and a second write replaces it whole."""
    import os

    from iimdepth.train.data import _save_scene

    old = os.umask(0o022)
    try:
        _, folder = _cached_synthetic(tmp_path)
        assert folder.stat().st_mode & 0o777 == 0o755
        assert [p.name for p in folder.parent.iterdir()] == [folder.name]
        lf = generate(6, size=32, views=9)
        _save_scene(folder, lf, None, {"seed": 6})
        assert sorted(p.name for p in folder.iterdir()) == ["disparity.npy", "info.json", "views.npy"]
        assert [p.name for p in folder.parent.iterdir()] == [folder.name]
    finally:
        os.umask(old)


@pytest.mark.parametrize("damage, message", [
    (lambda f: (f / "views.npy").write_bytes((f / "views.npy").read_bytes()[:100]), "corrupt cache file"),
    (lambda f: (f / "disparity.npy").write_bytes(b""), "corrupt cache file"),
    (lambda f: np.save(f / "disparity.npy", np.zeros((20, 20), np.float32)), "do not fit together"),
    (lambda f: np.save(f / "mask.npy", np.ones((5, 5), bool)), "do not fit together"),
    (lambda f: np.save(f / "mask.npy", np.zeros((32, 32), bool)), "no pixel has a target"),
])
def test_damaged_cache_entries_are_named(tmp_path, damage, message):
    raw, folder = _cached_synthetic(tmp_path)
    damage(folder)
    with pytest.raises(InputError, match=message) as info:
        load_scenes(_load(raw, tmp_path).data, progress=False)
    assert "synth-" in str(info.value)  # names the entry to delete


def test_a_cache_that_cannot_be_written_is_refused_before_any_work(tmp_path):
    (tmp_path / "file").write_text("")
    raw = {"data": {"cache": str(tmp_path / "file" / "cache"),
                    "sources": [{"kind": "synthetic", "count": 1, "seed": 5, "size": 32}]}}
    with pytest.raises(InputError, match="cache folder cannot be written"):
        load_scenes(_load(raw, tmp_path).data, progress=False)


def test_files_that_are_not_checkpoints_are_named(tmp_path):
    from iimdepth.train.loop import _CHECKPOINT_KEYS, export_weights, load_checkpoint

    torch.save([1, 2], tmp_path / "list.pt")
    torch.save({"config": {}}, tmp_path / "partial.pt")
    with pytest.raises(InputError, match="not a checkpoint of `iimdepth train` \\(a list\\)"):
        load_checkpoint(tmp_path / "list.pt")
    with pytest.raises(InputError, match="no model, optimizer, epoch"):
        load_checkpoint(tmp_path / "partial.pt", _CHECKPOINT_KEYS)
    with pytest.raises(InputError, match="no such run folder"):
        export_weights(tmp_path / "nothing", tmp_path / "w.safetensors")


def test_a_star_wider_than_the_renderer_names_the_config_keys(tmp_path):
    raw = {"data": {"cache": str(tmp_path / "cache"), "n_views": 9, "interval": 4,
                    "sources": [{"kind": "synthetic", "count": 1, "size": 32}]}}
    with pytest.raises(InputError, match=r"\[data\] n_views = 9 at interval = 4 needs synthetic scenes of 33x33 "
                                         r"views; the renderer makes at most 31x31"):
        load_scenes(_load(raw, tmp_path).data, progress=False)
