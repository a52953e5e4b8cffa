"""The comparison networks (EPINET, 3D-CNN-LF, EPI-ORM, MANET): contract, parameter counts, sign, training.

Small widths keep the forward/backward tests fast; the parameter counts are taken at the papers' sizes.
"""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from iimdepth.errors import InputError  # noqa: E402
from iimdepth.lightfield import LightField  # noqa: E402
from iimdepth.models import build_model, model_class, model_names  # noqa: E402
from iimdepth.models.comparison import count_parameters  # noqa: E402

NAMES = ("epinet", "cnn3dlf", "epiorm", "manet")

#: Small versions for the forward/backward tests (the architectures are unchanged otherwise).
SMALL = {
    "epinet": dict(filters=8, depth=2),
    "cnn3dlf": dict(),
    "epiorm": dict(filters=8),
    "manet": dict(n_labels=16, max_disp=2.0),
}

#: Trainable parameters at the papers' sizes (RGB star). EPINET's paper says "about 5.1 M"; the other
#: papers give no count we could read, so these pin our implementation against accidental change.
PARAMS = {
    "epinet": 5_118_681,
    "cnn3dlf": 664_865,
    "epiorm": 2_380_289,
    "manet": 1_574_994,
}


def _star(name: str, h: int, w: int, *, batch: int = 1, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    n = model_class(name).n_views
    return torch.rand(batch, 4, n, 3, h, w, generator=g)


@pytest.fixture(autouse=True)
def _seed_and_one_thread():
    """Fixed seed; one intra-op thread (on a shared 2-core machine two threads that wait on each other
    make these small-tensor tests about 50x slower)."""
    torch.manual_seed(0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


# -- registry --------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_registry_round_trip(name, tmp_path):
    from iimdepth.models.inference import load_weights, save_weights

    assert name in model_names()
    net = build_model(name, **SMALL[name])
    assert type(net).registry_name == name
    assert net.options == {**net.options, **SMALL[name]}
    assert build_model(name, **net.options).options == net.options  # options rebuild the same network
    net.eval()
    path = save_weights(net, tmp_path / f"{name}.safetensors", dtype="float32")
    back = load_weights(path)
    assert type(back) is type(net) and back.options == net.options
    x = _star(name, 9, 10)
    with torch.no_grad():
        np.testing.assert_allclose(back(x).numpy(), net(x).numpy(), atol=1e-5)


@pytest.mark.parametrize("name", NAMES)
def test_bad_options_and_input(name):
    with pytest.raises(InputError, match=name):
        build_model(name, no_such_option=1)
    with pytest.raises(InputError, match="channels"):
        build_model(name, channels=2)
    net = build_model(name, **SMALL[name]).eval()
    n = net.n_views
    with pytest.raises(InputError, match="views per direction"):
        net(torch.rand(1, 4, n + 2, 3, 8, 8))
    with pytest.raises(InputError, match="channel"):
        net(torch.rand(1, 4, n, 1, 8, 8))
    with pytest.raises(InputError, match="4 star directions"):
        net(torch.rand(1, 2, n, 3, 8, 8))
    with pytest.raises(InputError, match="smaller"):
        net(torch.rand(1, 4, n, 3, 2 * net.pad, 2 * net.pad), pre_padded=True)


# -- shapes --------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("hw", [(13, 11), (7, 9), (1, 3)])
def test_odd_sizes_keep_shape(name, hw):
    net = build_model(name, **SMALL[name]).eval()
    with torch.no_grad():
        y = net(_star(name, *hw, batch=2))
    assert y.shape == (2, *hw)
    assert torch.isfinite(y).all()


@pytest.mark.parametrize("name", NAMES)
def test_pre_padded_drops_the_context(name):
    net = build_model(name, **SMALL[name]).eval()
    p = net.pad
    h, w = 8 + 2 * p, 9 + 2 * p
    if name == "manet":  # the cost-volume branch needs no alignment, but keep the patch the loop uses
        h, w = 32 + 2 * p, 32 + 2 * p
    with torch.no_grad():
        y = net(_star(name, h, w), pre_padded=True)
    assert y.shape == (1, h - 2 * p, w - 2 * p)


@pytest.mark.parametrize("name", NAMES)
def test_parameter_counts(name):
    net = build_model(name)
    n = count_parameters(net)
    print(f"{name}: {n:,} trainable parameters")
    assert n == PARAMS[name]


def test_epinet_has_the_papers_5_1_million_parameters():
    n = count_parameters(build_model("epinet"))
    assert 5.05e6 < n < 5.15e6  # "about 5.1 M" (Shin et al. 2018)
    # grey input is converted inside: an RGB and a grey EPINET have the same parameters
    assert count_parameters(build_model("epinet", channels=1)) == n


# -- learning and sign ---------------------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_gradient_steps_reduce_loss_and_reach_negative_disparity(name):
    """A few Adam steps towards a negative target on a tiny batch lower the MAE and the outputs become
    negative: no final ReLU (or other clamp at zero) sits on the output."""
    net = build_model(name, **SMALL[name]).train()
    x = _star(name, 8, 8, batch=2, seed=3)
    target = torch.full((2, 8, 8), -1.0)
    opt = torch.optim.Adam(net.parameters(), lr=5e-4 if name == "cnn3dlf" else 1e-3)
    losses = []
    for _ in range(15):
        y = net(x)
        loss = (y - target).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert min(losses[-5:]) < 0.8 * losses[0], losses
    assert float((y.detach() < 0).float().mean()) > 0.9, float(y.detach().mean())


def test_cnn3dlf_last_layer_is_linear():
    net = build_model("cnn3dlf")
    assert isinstance(net.head[-1], torch.nn.Conv2d)
    with torch.no_grad():
        net.head[-1].bias.fill_(-2.0)
        net.head[-1].weight.zero_()
    assert torch.allclose(net(_star("cnn3dlf", 5, 5)), torch.tensor(-2.0))


# -- tiling (the network engineer's predict_star) ----------------------------------------------------
@pytest.mark.parametrize("name", ["epinet", "cnn3dlf", "epiorm"])
def test_tiled_prediction_equals_whole_image(name):
    from iimdepth.models.inference import predict_star

    net = build_model(name, **SMALL[name]).eval()
    star = _star(name, 13, 11, seed=5)[0].numpy()
    whole = predict_star(net, star, tile=64, precision="fp32")
    tiled = predict_star(net, star, tile=6, precision="fp32")
    np.testing.assert_allclose(tiled, whole, atol=1e-4)


# -- EPI-ORM: the convolutional rewrite is the released per-patch network ------------------------------
def test_epiorm_relative_equals_patch_mode_without_relations():
    net = build_model("epiorm", filters=8).eval()
    with torch.no_grad():
        for s in net.streams:
            for conv in (s.orm1_u, s.orm2_u):
                conv.weight.zero_()
                conv.bias.zero_()
    x = _star("epiorm", 5, 6, seed=7)
    patch = build_model("epiorm", filters=8, relation="patch").eval()
    patch.load_state_dict(net.state_dict())
    assert patch.margin == 14 and net.margin == 35
    with torch.no_grad():
        np.testing.assert_allclose(patch(x).numpy(), net(x).numpy(), atol=1e-5)


def test_epiorm_patch_mode_runs_with_relations():
    """With relations on, the released per-patch mode runs on the same weights (finite, right shape)."""
    net = build_model("epiorm", filters=8).eval()
    patch = build_model("epiorm", filters=8, relation="patch").eval()
    patch.load_state_dict(net.state_dict())
    x = _star("epiorm", 4, 5, seed=8)
    with torch.no_grad():
        a, b = net(x), patch(x)
    assert a.shape == b.shape == (1, 4, 5)
    assert torch.isfinite(a).all() and torch.isfinite(b).all()


# -- MANET: the cost volume warps every view onto the centre (sign convention) ---------------------------
def test_manet_cost_volume_aligns_views_at_the_true_disparity(rng):
    from iimdepth.epi import star_tensor

    d = 1  # px per view step: a label of the default grid (-4, -3.9, ..., 3.9)
    h = w = 24
    tex = rng.random((h, w)).astype(np.float32)
    V = U = 7
    views = np.empty((V, U, h, w, 1), np.float32)
    for v in range(V):
        for u in range(U):  # view(y', x') = centre(y' + d (v - vc), x' + d (u - uc)), periodic texture
            views[v, u, ..., 0] = np.roll(tex, (-d * (v - 3), -d * (u - 3)), axis=(0, 1))
    star = torch.from_numpy(star_tensor(LightField(views).star(n_views=7)))  # (4, 7, 1, h, w)
    net = build_model("manet", channels=1)
    feats = star[None, :2]  # the two cost-volume directions, raw intensities as "features"
    cv = net.cost_volume(feats, level=0)  # (1, 2*7*1, 80, h, w)
    labels = net.labels.numpy()
    j = int(np.argmin(np.abs(labels - d)))
    assert abs(labels[j] - d) < 1e-6
    inner = (slice(4, -4), slice(4, -4))
    centre = tex[inner]
    slice_true = cv[0, :, j].numpy()
    for c in range(slice_true.shape[0]):
        np.testing.assert_allclose(slice_true[c][inner], centre, atol=1e-5)
    wrong = cv[0, :, int(np.argmin(np.abs(labels + d)))].numpy()  # the opposite sign misaligns
    assert np.abs(wrong[0][inner] - centre).mean() > 0.1


# -- DepthMethod wrappers ------------------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_method_without_weights_says_how_to_get_them(name, monkeypatch, tmp_path):
    import iimdepth.models.comparison as cmp
    from iimdepth.methods import available, get_method

    assert name in available()
    monkeypatch.setattr(cmp, "weights_path", lambda n: tmp_path / f"{n}.safetensors")
    with pytest.raises(InputError, match=f"configs/{name}.toml"):
        get_method(name)


def test_method_runs_with_trained_weights_and_refuses_foreign_ones(tmp_path):
    from iimdepth.methods import get_method
    from iimdepth.models.inference import save_weights

    net = build_model("cnn3dlf").eval()
    path = save_weights(net, tmp_path / "c.safetensors")
    lf = LightField(np.random.default_rng(0).random((9, 9, 12, 14, 3), dtype=np.float32))
    m = get_method("cnn3dlf", weights=str(path), precision="fp32")
    assert m.name == "cnn3dlf"
    d = m.estimate(lf, interval=1)
    assert d.shape == (12, 14) and np.isfinite(d).all()
    with pytest.raises(InputError, match="not 'epinet'"):
        get_method("epinet", weights=str(path))
    # the paper's network and the default hybrid refuse them too (they ran cnn3dlf labelled cnn3d2d)
    for name in ("cnn3d2d", "cnn3d2d-cv"):
        with pytest.raises(InputError, match=r"c\.safetensors: these weights are for model 'cnn3dlf', not 'cnn3d2d'"):
            get_method(name, weights=str(path))
    # `iimdepth predict` runs whatever network the weights hold, and names it
    from iimdepth.models.inference import CNNMethod

    assert CNNMethod(name=None, weights=path).name == "cnn3dlf"


# -- the shared training protocol ------------------------------------------------------------------------
def _toml(name: str) -> dict:
    import tomllib
    from pathlib import Path

    return tomllib.loads((Path(__file__).resolve().parents[1] / "configs" / f"{name}.toml").read_text())


@pytest.mark.parametrize("name", NAMES)
def test_config_shares_the_paper_networks_protocol(name):
    """Same data, augmentation, schedule and validation as configs/cnn3d2d_cpu.toml; the context each
    patch carries is the network's `pad` (what ``pre_padded`` expects)."""
    from pathlib import Path

    from iimdepth.train.config import load_config

    ref, c = _toml("cnn3d2d_cpu"), _toml(name)
    assert c["model"]["name"] == name
    assert c["data"]["sources"] == ref["data"]["sources"]
    assert c["augment"] == ref["augment"]
    for k in ("cache", "n_views", "interval", "patch", "stride", "sampling", "patches_per_epoch"):
        assert c["data"][k] == ref["data"][k], k
    for k in ("epochs", "batch_size", "lr", "lr_decay", "lr_decay_every", "warmup_steps", "bf16", "threads",
              "seed", "device"):
        assert c["train"][k] == ref["train"][k], k
    # the wall-clock budget over all sessions = the stage-1 run of the shipped cnn3d2d (72 min)
    assert c["train"]["budget_minutes"] == 72.0
    assert c["validation"]["scenes"] == ref["validation"]["scenes"]
    opts = {k: v for k, v in c["model"].items() if k != "name"}
    assert c["data"]["context"] == build_model(name, **opts).pad
    cfg = load_config(Path(__file__).resolve().parents[1] / "configs" / f"{name}.toml")
    assert cfg.model.name == name


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory):
    from iimdepth.io.hci import write_hci
    from iimdepth.synth import generate

    root = tmp_path_factory.mktemp("compare_data") / "scene"
    write_hci(generate(4, size=40, views=9), root)
    return root


@pytest.mark.parametrize("name", NAMES)
def test_trains_with_the_shared_loop_and_runs_as_a_method(name, tmp_path, tiny_scene):
    """Two steps of the paper network's training loop from the committed config (small widths, tiny data),
    export, and `get_method` on the exported weights: trained and inferred by the same code."""
    from iimdepth.io.hci import read_hci
    from iimdepth.methods import get_method
    from iimdepth.train.config import config_from_dict
    from iimdepth.train.loop import export_weights, train

    raw = _toml(name)
    raw["model"].update(SMALL[name])
    raw["data"].update(cache=str(tmp_path / "cache"), patch=16, patches_per_epoch=4,
                       sources=[{"kind": "hci", "paths": [str(tiny_scene)]}])
    raw["train"].update(epochs=1, batch_size=2, out=str(tmp_path / "run"), bf16=False, threads=1,
                        checkpoint_minutes=100.0, max_minutes=0.0, warmup_steps=0)
    raw["validation"] = {"scenes": []}
    cfg = config_from_dict(raw, base=tmp_path)
    summary = train(cfg, resume=False, progress=False)
    assert summary["global_step"] == 2
    path = export_weights(cfg.train.out, tmp_path / f"{name}.safetensors", which="checkpoint")
    lf = read_hci(tiny_scene)
    d = get_method(name, weights=str(path), precision="fp32").estimate(lf, interval=1)
    assert d.shape == lf.size and np.isfinite(d).all()
