"""The paper's 3D-2D CNN: parameter count, shapes on any size, normalisation, merge, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from iimdepth.errors import InputError
from iimdepth.models import build_model, model_names


def _net(**kw):
    torch.manual_seed(0)
    return build_model("cnn3d2d", width=kw.pop("width", 0.25), **kw).eval()


def test_registered_and_parameter_count():
    from iimdepth.models.paper import CNN3D2D, count_parameters

    assert "cnn3d2d" in model_names()
    net = build_model("cnn3d2d")
    assert isinstance(net, CNN3D2D)
    # 4 branches x (2624 + 55360 + 110656 + 221312) + 2 stacks x 402401 + learned merge (2 + 1)
    assert count_parameters(net) == 2_364_613
    assert count_parameters(build_model("cnn3d2d", merge="mean")) == 2_364_610
    assert net.n_views == 9 and net.margin == 11
    convs3 = [m for m in net.branches[0].modules() if isinstance(m, torch.nn.Conv3d)]
    assert [c.out_channels for c in convs3] == [32, 64, 64, 128]
    assert all(c.kernel_size == (3, 3, 3) and c.padding == (0, 0, 0) for c in convs3)
    convs2 = [m for m in net.pairs[0].modules() if isinstance(m, torch.nn.Conv2d)]
    assert [c.out_channels for c in convs2] == [128, 64, 32, 32, 16, 8, 1]
    assert convs2[0].in_channels == 256 and all(c.padding == (1, 1) for c in convs2)


@pytest.mark.parametrize("hw", [(13, 21), (32, 32), (40, 17)])
def test_fully_convolutional_any_size(hw):
    net = _net()
    x = torch.rand(2, 4, 9, 3, *hw)
    with torch.no_grad():
        y = net(x)
        y_pre = net(torch.rand(1, 4, 9, 3, hw[0] + 8, hw[1] + 8), pre_padded=True)
    assert y.shape == (2, *hw) and torch.isfinite(y).all()
    assert y_pre.shape == (1, *hw)


def test_zero_mean_normalisation():
    net = _net()  # norm="batch", the paper's
    x = torch.rand(2, 4, 9, 3, 16, 16) * 0.5
    x[1] += 0.2
    with torch.no_grad():
        y = net(x)
        y_shift = net(x + 0.3)  # a global brightness offset is removed by the normalisation
        batch_mean = x.mean(dim=(0, 2, 3, 4, 5))[None].expand(2, 4)
        y_explicit = net(x, mean=batch_mean)
        y_single = net(x[:1])  # the batch mean differs from sample 0's own mean
    assert torch.allclose(y, y_shift, atol=1e-5)
    assert torch.allclose(y, y_explicit, atol=1e-6)
    assert not torch.allclose(y[:1], y_single, atol=1e-4)
    per_sample = _net(norm="sample")
    with torch.no_grad():
        assert torch.allclose(per_sample(x)[:1], per_sample(x[:1]), atol=1e-6)


def test_merges():
    net = _net(merge="learned")
    x = torch.rand(1, 4, 9, 3, 12, 12)
    with torch.no_grad():
        pairs = net.pair_outputs(x)
        y = net(x)
        mean_net = _net(merge="mean")
        mean_net.load_state_dict({k: v for k, v in net.state_dict().items() if not k.startswith("merge_conv")})
        y_mean = mean_net(x)
    assert pairs.shape == (1, 2, 12, 12)
    assert torch.allclose(y, pairs.mean(1), atol=1e-6)  # the learned merge starts as the average
    assert torch.allclose(y_mean, pairs.mean(1), atol=1e-6)


def test_width_and_grey_and_more_views():
    from iimdepth.models.paper import count_parameters

    half = build_model("cnn3d2d", width=0.5)
    assert count_parameters(half) < count_parameters(build_model("cnn3d2d")) / 3
    grey = _net(channels=1, n_views=11)
    with torch.no_grad():
        assert grey(torch.rand(1, 4, 11, 1, 10, 10)).shape == (1, 10, 10)


@pytest.mark.parametrize(
    "shape, match",
    [((1, 4, 7, 3, 16, 16), "9 views"), ((1, 3, 9, 3, 16, 16), "4 star directions"), ((1, 4, 9, 1, 16, 16), "channel"),
     ((4, 9, 3, 16, 16), r"\(B, 4, N, C, H, W\)")],
)
def test_bad_input(shape, match):
    with pytest.raises(InputError, match=match):
        _net()(torch.rand(*shape))


@pytest.mark.parametrize("opts", [{"n_views": 7}, {"n_views": 10}, {"width": 0}, {"merge": "max"}, {"channels": 2},
                                  {"pad_mode": "reflect"}, {"norm": "instance"}, {"depth": 3}])
def test_bad_options(opts):
    with pytest.raises(InputError):
        build_model("cnn3d2d", **opts)


def test_he_initialisation_keeps_the_signal():
    """Without normalisation layers the default init shrinks the signal ~2x per layer; He init does not."""
    torch.manual_seed(0)
    net = build_model("cnn3d2d", width=0.25).eval()
    x = torch.rand(1, 4, 9, 3, 24, 24) * 0.5
    acts = []
    hooks = [m.register_forward_hook(lambda _m, _i, o: acts.append(float(o.std()))) for m in net.modules()
             if isinstance(m, (torch.nn.Conv2d, torch.nn.Conv3d)) and m.out_channels > 2]
    with torch.no_grad():
        net(x)
    for h in hooks:
        h.remove()
    first, last = acts[0], acts[-1]
    assert last > 0.05 * first  # default init: ~1e-3 of it after 10 layers


def test_trains_on_a_constant_disparity_patch():
    """A few Adam steps on one patch reduce the MAE (the network and its gradients are wired up)."""
    torch.manual_seed(0)
    net = build_model("cnn3d2d", width=0.125)
    rng = np.random.default_rng(0)
    x = torch.from_numpy(rng.random((1, 4, 9, 3, 12, 12), dtype=np.float32))
    gt = torch.full((1, 12, 12), 0.7)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    losses = []
    for _ in range(12):
        loss = (net(x) - gt).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.6 * losses[0]
