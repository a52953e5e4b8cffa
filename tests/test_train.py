"""Training: config parsing and errors, a few steps on tiny data, resume == uninterrupted, export."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from iimdepth.errors import InputError
from iimdepth.train.config import config_from_dict, load_config


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    from iimdepth.io.hci import write_hci
    from iimdepth.synth import generate

    root = tmp_path_factory.mktemp("train_data")
    write_hci(generate(3, size=40, views=9), root / "sceneA")
    return root


def _with_source(cfg_dict, cache):
    cfg_dict.setdefault("data", {})["sources"] = [{"kind": "hci", "paths": [str(cache / "sceneA")]}]
    return cfg_dict


def make_cfg(tmp_path, cache, **train):
    t = {"epochs": 2, "batch_size": 4, "out": str(tmp_path / "run"), "bf16": False, "threads": 1,
         "checkpoint_minutes": 100.0}
    t.update(train)
    raw = {
        "model": {"width": 0.125},
        "data": {"cache": str(tmp_path / "cache"), "patch": 16, "stride": 8, "patches_per_epoch": 8},
        "augment": {"scale_prob": 0.5},
        "train": t,
    }
    return config_from_dict(_with_source(raw, cache), base=tmp_path)


def test_shipped_config_loads():
    from pathlib import Path

    cfg = load_config(Path(__file__).resolve().parents[1] / "configs" / "cnn3d2d_cpu.toml")
    assert cfg.model.name == "cnn3d2d" and cfg.model.options["width"] == 1.0
    assert cfg.data.patch == 32 and cfg.train.batch_size == 32 and cfg.train.lr == 4e-4
    assert cfg.validation.scenes and cfg.validation.scenes[0].endswith("antinous")
    assert all(s.kind == "synthetic" for s in cfg.data.sources)


def test_every_committed_config_loads():
    """Each configs/*.toml parses as `iimdepth train` reads it (a network or a refiner config), so a
    config left behind by a change of the option names fails here rather than in a user's training."""
    from pathlib import Path

    from iimdepth.io.tomlfile import read_toml
    from iimdepth.train.refiner import is_refiner_config, refiner_config

    root = Path(__file__).resolve().parents[1]
    paths = sorted((root / "configs").glob("*.toml"))
    assert len(paths) >= 10
    kinds, outs = set(), set()
    for p in paths:
        raw = read_toml(p, what="config file")
        if is_refiner_config(raw):
            cfg, kind = refiner_config(raw, where=str(p), base=root), "refiner"
        else:
            cfg = load_config(p, raw=raw)
            kind = cfg.model.name
        kinds.add(kind)
        out = Path(cfg.train.out)
        # run folders are git-ignored, and no two configs share one (a run would refuse to resume)
        assert out.parent == root / "runs" and out not in outs, p
        outs.add(out)
    assert {"refiner", "cnn3d2d", "epinet"} <= kinds


def test_gpu_stage3_config_continues_the_shipped_weights():
    """The prepared GPU config (scripts/device_train.sh) loads, starts from the shipped weights, draws its
    batches in worker processes and validates on antinous, which none of its sources contains."""
    from pathlib import Path

    from iimdepth.models.inference import load_weights
    from iimdepth.train.loop import initial_weights

    root = Path(__file__).resolve().parents[1]
    cfg = load_config(root / "configs" / "cnn3d2d_gpu_stage3.toml")
    assert Path(cfg.train.init) == root / "src" / "iimdepth" / "models" / "weights" / "cnn3d2d.safetensors"
    assert cfg.data.workers > 0 and cfg.data.sampling == "random" and cfg.train.device == "auto"
    assert cfg.validation.scenes[0].endswith("antinous") and all(s.kind == "synthetic" for s in cfg.data.sources)
    assert 0 < cfg.train.ema < 1  # the export is the moving average
    model = load_weights(cfg.train.init)
    state = initial_weights(cfg.train.init, model)
    assert set(state) == set(model.state_dict())


@pytest.mark.parametrize(
    "raw, match",
    [({"trian": {}}, "unknown section"), ({"train": {"lr_decya": 0.9}}, "unknown key.*lr_decya"),
     ({"train": {"lr": "fast"}}, "lr must be a number"), ({"train": {"epochs": 1.5}}, "must be an integer"),
     ({"model": {"width": 2.0, "dpeth": 1}}, "bad options"), ({"model": {"name": "nope"}}, "unknown model"),
     ({"data": {"sources": [{"kind": "lytro"}]}}, "kind must be"),
     ({"data": {"sources": [{"kind": "synthetic", "count": 1, "colour": 3}]}}, "unknown key.*colour"),
     ({"augment": {"gamma": [2.0, 1.0]}}, "gamma"), ({"data": {"sampling": "sobol"}}, "sampling"),
     ({"data": {"sources": [{"kind": "hci", "paths": ["x"]}]}, "validation": {"scenes": ["x"]}}, "never be trained on"),
     ({"data": {"workers": -1}}, "workers must be an integer >= 0"),
     ({"data": {"workers": 2, "sampling": "grid"}}, "needs sampling = 'random'")],
)
def test_config_errors(raw, match, tmp_path):
    with pytest.raises(InputError, match=match):
        config_from_dict(raw, base=tmp_path)


def test_config_file_errors(tmp_path):
    with pytest.raises(InputError, match="no such config"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[train\nlr = 1")
    with pytest.raises(InputError, match="not a valid TOML file"):
        load_config(bad)
    unk = tmp_path / "unk.toml"
    unk.write_text("[train]\nbatchsize = 4\n")
    with pytest.raises(InputError, match=r"unk.toml \[train\]: unknown key\(s\) batchsize"):
        load_config(unk)


def test_train_resume_equals_uninterrupted(tmp_path, cache):
    from iimdepth.train.loop import load_checkpoint, train

    a = make_cfg(tmp_path / "a", cache)
    sa = train(a, progress=False)
    assert sa["epoch"] == 2 and sa["global_step"] == 4
    rows = list(csv.DictReader(open(tmp_path / "a" / "run" / "log.csv")))
    assert [int(r["epoch"]) for r in rows] == [1, 2] and float(rows[0]["train_mae"]) > 0
    assert (tmp_path / "a" / "run" / "curves.png").stat().st_size > 1000

    b = make_cfg(tmp_path / "b", cache)
    sb1 = train(b, progress=False, max_steps=3)
    assert sb1["reason"] == "max_steps" and sb1["global_step"] == 3
    with pytest.raises(InputError, match="--resume"):
        train(b, progress=False)
    sb = train(b, resume=True, progress=False)
    assert sb["global_step"] == 4 and sb["epoch"] == 2
    wa = load_checkpoint(tmp_path / "a" / "run" / "checkpoint.pt")["model"]
    wb = load_checkpoint(tmp_path / "b" / "run" / "checkpoint.pt")["model"]
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k

    other = make_cfg(tmp_path / "b", cache, lr=1e-3)
    with pytest.raises(InputError, match="another config.*train.lr"):
        train(other, resume=True, progress=False)
    # settings that do not change the result may differ on resume (threads, memory layout, budget)
    more = make_cfg(tmp_path / "b", cache, epochs=2, threads=2, channels_last=True, max_minutes=5.0)
    assert more.digest() == b.digest()
    assert train(more, resume=True, progress=False)["global_step"] == 4
    # a larger epochs extends the finished run; a smaller one is refused
    assert train(make_cfg(tmp_path / "b", cache, epochs=3), resume=True, progress=False)["global_step"] == 6
    with pytest.raises(InputError, match="beyond"):
        train(make_cfg(tmp_path / "b", cache, epochs=1), resume=True, progress=False)
    with pytest.raises(InputError, match="no checkpoint"):
        train(make_cfg(tmp_path / "c", cache), resume=True, progress=False)


def test_training_with_data_workers(tmp_path, cache):
    """Batches drawn by 2 spawned DataLoader workers: the run trains, checkpoints and resumes (on a new
    patch stream); the worker count is a runtime setting (the same run with 0 workers continues it)."""
    import dataclasses

    from iimdepth.train.loop import load_checkpoint, train

    base = make_cfg(tmp_path, cache, epochs=2)
    cfg = dataclasses.replace(base, data=dataclasses.replace(base.data, workers=2))
    assert cfg.digest() == base.digest()
    s1 = train(cfg, progress=False, max_steps=3)
    assert s1["global_step"] == 3 and s1["reason"] == "max_steps"
    ck = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert ck["sampler"] is None  # worker streams are not resumed exactly
    assert all(torch.isfinite(v).all() for v in ck["model"].values())
    s2 = train(base, resume=True, progress=False)
    assert s2["global_step"] == 4 and s2["epoch"] == 2
    rows = list(csv.DictReader(open(tmp_path / "run" / "log.csv")))
    assert [int(r["epoch"]) for r in rows] == [1, 2] and all(float(r["train_mae"]) > 0 for r in rows)


def test_missing_synthetic_scenes_render_in_parallel_as_in_series(tmp_path):
    from iimdepth.train.data import load_scenes

    def cfg(cache, workers):
        raw = {"data": {"cache": str(cache), "workers": workers, "patch": 16,
                        "sources": [{"kind": "synthetic", "count": 2, "seed": 5, "size": 24}]}}
        return config_from_dict(raw, base=tmp_path).data

    par = load_scenes(cfg(tmp_path / "par", 2), progress=False)
    ser = load_scenes(cfg(tmp_path / "ser", 0), progress=False)
    assert [s.name for s in par] == [s.name for s in ser] and len(par) == 2
    for a, b in zip(par, ser):
        np.testing.assert_array_equal(np.asarray(a.views), np.asarray(b.views))
        np.testing.assert_array_equal(a.disparity, b.disparity)


def test_budget_minutes_counts_all_sessions(tmp_path, cache):
    from iimdepth.train.loop import train

    cfg = make_cfg(tmp_path, cache, epochs=5, budget_minutes=1e-9)  # spent after the first step
    s1 = train(cfg, progress=False)
    assert s1["reason"] == "budget_minutes" and s1["global_step"] == 1
    # resuming does no more work: the budget is of the run, not of the session
    s2 = train(cfg, resume=True, progress=False)
    assert s2["reason"] == "budget_minutes" and s2["global_step"] == 1
    # a larger budget is a runtime setting: the same run continues
    more = make_cfg(tmp_path, cache, epochs=5, budget_minutes=100.0)
    assert more.digest() == cfg.digest()
    assert train(more, resume=True, progress=False, max_steps=1)["global_step"] == 2


def test_init_starts_a_second_stage_from_earlier_weights(tmp_path, cache):
    from iimdepth.models import build_model
    from iimdepth.train.loop import export_weights, initial_weights, load_checkpoint, train

    s1 = make_cfg(tmp_path / "s1", cache, epochs=1)
    train(s1, progress=False)
    first = load_checkpoint(tmp_path / "s1" / "run" / "checkpoint.pt")["model"]
    # a stage-2 config with its own schedule starts from stage 1's weights, not a fresh initialisation
    s2 = make_cfg(tmp_path / "s2", cache, epochs=1, lr=1e-9, seed=7, init=str(tmp_path / "s1" / "run" / "checkpoint.pt"))
    assert s2.train.init.endswith("checkpoint.pt") and s2.digest() != make_cfg(tmp_path / "s2", cache).digest()
    train(s2, progress=False, max_steps=1)
    second = load_checkpoint(tmp_path / "s2" / "run" / "checkpoint.pt")
    assert second["global_step"] == 1 and second["epoch"] == 0
    w = "branches.0.convs.0.weight" if "branches.0.convs.0.weight" in first else next(iter(first))
    delta = (second["model"][w] - first[w]).abs().max().item()
    fresh = make_cfg(tmp_path / "s3", cache, epochs=1, lr=1e-9, seed=7)  # what seed 7 alone would start from
    train(fresh, progress=False, max_steps=1)
    delta_fresh = (load_checkpoint(tmp_path / "s3" / "run" / "checkpoint.pt")["model"][w] - first[w]).abs().max().item()
    assert delta < 1e-6 < 0.01 < delta_fresh, (delta, delta_fresh)
    # a .safetensors export works as init too
    exported = export_weights(tmp_path / "s1" / "run", tmp_path / "s1.safetensors", which="checkpoint")
    model = build_model("cnn3d2d", width=0.125)
    state = initial_weights(exported, model)
    assert torch.allclose(state[w], first[w].float(), atol=1e-3)
    # clear errors: missing file, weights of another width
    with pytest.raises(InputError, match="init weights not found"):
        initial_weights(tmp_path / "nope.pt", model)
    with pytest.raises(InputError, match="do not fit"):
        initial_weights(exported, build_model("cnn3d2d", width=0.25))


def test_validation_and_export(tmp_path, cache):
    from iimdepth.models.inference import load_weights
    from iimdepth.train.loop import export_weights, train

    raw = {
        "model": {"width": 0.125},
        "data": {"cache": str(tmp_path / "cache"), "patch": 16, "patches_per_epoch": 4},
        "train": {"epochs": 1, "batch_size": 4, "out": str(tmp_path / "run"), "threads": 1},
        "validation": {"scenes": [str(cache / "sceneA")], "border": 4},
    }
    # validating on a training scene is refused ...
    with pytest.raises(InputError, match="never be trained on"):
        config_from_dict(_with_source(dict(raw), cache), base=tmp_path)
    # ... so train on a synthetic scene and validate on the HCI folder
    raw["data"]["sources"] = [{"kind": "synthetic", "count": 1, "size": 32, "seed": 5}]
    cfg = config_from_dict(raw, base=tmp_path)
    s = train(cfg, progress=False)
    assert np.isfinite(s["best_val_mse_x100"])
    row = next(csv.DictReader(open(tmp_path / "run" / "log.csv")))
    assert float(row["val_mse_x100"]) > 0 and 0 <= float(row["val_badpix_0.07"]) <= 100
    assert list((tmp_path / "cache").glob("synth-benchmark-32px-9v-seed5/views.npy"))
    p = export_weights(tmp_path / "run", tmp_path / "w.safetensors")
    m = load_weights(p)
    assert m.options["width"] == 0.125 and m.weights_info["trained"]["global_step"] == 1


def test_train_command_errors(tmp_path):
    from click.testing import CliRunner

    from iimdepth.cli import cli

    cfg = tmp_path / "c.toml"
    cfg.write_text("[train]\nepochz = 3\n")
    res = CliRunner().invoke(cli, ["train", "--config", str(cfg)])
    assert res.exit_code == 2 and "unknown key(s) epochz" in res.output
    res = CliRunner().invoke(cli, ["train", "--config", str(tmp_path / "none.toml")])
    assert res.exit_code == 2 and "no such config" in res.output


def test_bf16_asked_for_without_fast_bf16_trains_in_fp32_and_says_so_once(tmp_path, cache, monkeypatch, capsys):
    from iimdepth.compute import FORCE_FP32_ENV
    from iimdepth.train.loop import train

    monkeypatch.setenv(FORCE_FP32_ENV, "1")
    cfg = make_cfg(tmp_path, cache, epochs=2, bf16=True)
    s = train(cfg, progress=False)
    assert s["reason"] == "done"
    out = capsys.readouterr().out
    assert out.count("training and validation run in fp32") == 1 and FORCE_FP32_ENV in out


def test_moving_average_of_the_weights_is_resumed_validated_and_exported(tmp_path, cache):
    """[train] ema: the average follows decay * average + (1 - decay) * weights after every step from the
    initial weights, survives --resume bit for bit, and is what the export writes."""
    from iimdepth.models import build_model
    from iimdepth.models.inference import load_weights
    from iimdepth.train.loop import ema_weights, export_weights, load_checkpoint, save_state, train

    one = make_cfg(tmp_path / "one", cache, ema=0.75)
    train(one, progress=False, max_steps=1)
    st = load_checkpoint(tmp_path / "one" / "run" / "checkpoint.pt")
    torch.manual_seed(one.train.seed)
    init = build_model(one.model.name, **one.model.options).state_dict()
    avg = ema_weights(st)
    for k, w in st["model"].items():
        assert not torch.equal(w, init[k]) or k.endswith("bias"), k  # the step moved the weights
        torch.testing.assert_close(avg[k], 0.75 * init[k] + 0.25 * w, rtol=1e-6, atol=1e-7)

    a, b = make_cfg(tmp_path / "a", cache, ema=0.75), make_cfg(tmp_path / "b", cache, ema=0.75)
    train(a, progress=False)
    train(b, progress=False, max_steps=3)
    train(b, resume=True, progress=False)
    ea = ema_weights(load_checkpoint(tmp_path / "a" / "run" / "checkpoint.pt"))
    eb = ema_weights(load_checkpoint(tmp_path / "b" / "run" / "checkpoint.pt"))
    assert all(torch.equal(ea[k], eb[k]) for k in ea)

    m = load_weights(export_weights(tmp_path / "a" / "run", tmp_path / "w.safetensors", which="checkpoint"))
    assert m.weights_info["trained"]["ema"] == 0.75
    for k, v in m.state_dict().items():  # stored as bfloat16 (save_weights' default)
        torch.testing.assert_close(v, ea[k].to(torch.bfloat16).float(), rtol=0, atol=0)

    # a checkpoint written before the setting existed resumes under a config that leaves it at its default
    old = make_cfg(tmp_path / "old", cache)
    train(old, progress=False, max_steps=1)
    path = tmp_path / "old" / "run" / "checkpoint.pt"
    st = load_checkpoint(path, ())
    del st["config"]["train"]["ema"], st["ema"]
    save_state(path, st)
    assert train(old, resume=True, progress=False)["global_step"] == 4
    with pytest.raises(InputError, match="train.ema"):
        train(make_cfg(tmp_path / "old", cache, ema=0.5, epochs=3), resume=True, progress=False)


def test_ema_out_of_range_is_refused(tmp_path, cache):
    with pytest.raises(InputError, match="ema"):
        make_cfg(tmp_path, cache, ema=1.0)


def test_a_new_run_refuses_a_folder_of_other_files(tmp_path, cache):
    from iimdepth.train.loop import train

    cfg = make_cfg(tmp_path, cache)
    run = tmp_path / "run"
    run.mkdir()
    (run / "my_config.toml").write_text("x")
    with pytest.raises(InputError, match=r"run: \[train\] out holds other files \(my_config.toml\)"):
        train(cfg, progress=False, max_steps=1)
    (run / "my_config.toml").unlink()
    (run / "log.csv").write_text("")  # a run's own file (an earlier run without a checkpoint): fine
    assert train(cfg, progress=False, max_steps=1)["global_step"] == 1


def test_running_out_of_memory_in_training_names_the_batch_settings(tmp_path, monkeypatch):
    from click.testing import CliRunner

    import iimdepth.train.loop as loop
    from iimdepth.cli import cli

    def too_large(*a, **k):
        raise MemoryError("Unable to allocate 90.0 GiB for an array")

    monkeypatch.setattr(loop, "train", too_large)
    cfg = tmp_path / "big.toml"
    cfg.write_text(f'[model]\nname = "cnn3d2d"\n[train]\nbatch_size = 100000\nout = "{tmp_path / "run"}"\n')
    r = CliRunner().invoke(cli, ["train", "--config", str(cfg), "--max-steps", "1", "--quiet"])
    assert r.exit_code == 2, r.output
    assert "big.toml: out of memory while training (Unable to allocate 90.0 GiB for an array); lower [train] " \
           "batch_size (now 100000)" in r.stderr


def test_a_star_of_other_views_than_the_network_reads_names_both_keys(tmp_path, cache):
    from iimdepth.train.loop import train

    raw = {"model": {"width": 0.125}, "data": {"cache": str(tmp_path / "cache"), "n_views": 7, "patch": 16},
           "train": {"out": str(tmp_path / "run"), "bf16": False}}
    cfg = config_from_dict(_with_source(raw, cache), base=tmp_path)
    with pytest.raises(InputError, match=r"\[data\] n_views = 7, but the cnn3d2d network reads 9 views per direction "
                                         r"\(\[model\] n_views\)"):
        train(cfg, progress=False, max_steps=1)
    assert not (tmp_path / "run").exists()  # refused before any work


def test_a_network_of_other_channels_than_the_scenes_names_the_key(tmp_path, cache):
    from iimdepth.train.loop import train

    cfg = config_from_dict(_with_source({"model": {"width": 0.125, "channels": 1},
                                         "data": {"cache": str(tmp_path / "cache"), "patch": 16},
                                         "train": {"out": str(tmp_path / "run"), "bf16": False}}, cache), base=tmp_path)
    with pytest.raises(InputError, match=r"\[model\] channels = 1, but the training scene .* has 3 channel\(s\)"):
        train(cfg, progress=False, max_steps=1)
