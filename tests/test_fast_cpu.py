"""The fast CPU paths compute what the models' own forward computes (fp32 to float rounding; bf16 close)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from iimdepth.models import build_model
from iimdepth.models.fast_cpu import (FusedConvReLU, TwoStageCNN3D2D, fast_cpu_model, fuse_conv_relu,
                                      supports_two_stage)
from iimdepth.models.inference import predict_star


def _net(**options):
    torch.manual_seed(0)
    m = build_model("cnn3d2d", width=0.25, **options).eval()
    with torch.no_grad():  # outputs of order 1 px, so that 1e-4 px is a meaningful tolerance
        for p in m.pairs:
            p.convs[-1].weight.mul_(30)
    return m


@pytest.fixture(scope="module")
def star():
    return torch.from_numpy(np.random.default_rng(1).random((1, 4, 9, 3, 45, 38), dtype=np.float32))


@pytest.mark.parametrize("options", [{}, {"merge": "mean"}, {"pad_mode": "zeros"}])
@pytest.mark.parametrize("tile, workers", [(128, 1), (16, 1), (16, 2)])
def test_two_stage_fp32_equals_forward(star, options, tile, workers):
    net = _net(**options)
    with torch.inference_mode():
        ref = net(star)
        out = TwoStageCNN3D2D(net, tile=tile, dtype="fp32", workers=workers)(star)
    assert ref.std() > 0.05
    assert (out - ref).abs().max().item() < 1e-4


@pytest.mark.bf16
def test_two_stage_bf16_close(star):
    net = _net()
    with torch.inference_mode():
        ref = net(star)
        out = TwoStageCNN3D2D(net, tile=16, workers=2)(star)
    assert out.dtype == torch.float32
    err = (out - ref).abs().mean().item()
    assert 0 < err < 0.02 * ref.abs().mean().item() + 1e-3


@pytest.mark.bf16
def test_two_stage_first_layer_in_fp32_is_closer(star):
    """The first 3D layer reads view differences: in fp32 (the default) it removes most of the bf16 error."""
    net = _net()
    with torch.inference_mode():
        ref = net(star)
        head32 = TwoStageCNN3D2D(net, tile=16)
        head16 = TwoStageCNN3D2D(net, tile=16, fp32_head=False)
        assert head32.branches[0][0][0].dtype == torch.float32
        assert head16.branches[0][0][0].dtype == torch.bfloat16
        assert head32.branches[0][1][0][0].dtype == torch.bfloat16  # the heavy layers stay bf16
        e32 = (head32(star) - ref).abs().mean().item()
        e16 = (head16(star) - ref).abs().mean().item()
    assert 0 < e32 < e16


def test_fused_model_equals_forward(star):
    net = _net()
    fused = fast_cpu_model(net, dtype="fp32")
    assert fuse_conv_relu(build_model("cnn3d2d", width=0.25)) == 4 * 4 + 2 * 6  # every conv+ReLU pair
    # the model compared below is fused itself (an unfused copy would equal the forward trivially)
    assert sum(isinstance(m, FusedConvReLU) for m in fused.modules()) == 4 * 4 + 2 * 6
    with torch.inference_mode():
        assert (fused(star) - net(star)).abs().max().item() < 1e-4


@pytest.mark.bf16
def test_predict_star_fast_path_matches(star):
    net = _net()
    s = star[0].numpy()
    ref = predict_star(net, s, precision="fp32")
    fast = predict_star(net, s, precision="bf16", tile=20)  # outer tiles of 20 px, inner fast tiles
    plain = predict_star(net, s, precision="bf16", fast=False)
    for d in (fast, plain):
        assert np.abs(d - ref).mean() < 0.02 * np.abs(ref).mean() + 1e-3
    assert not np.array_equal(fast, plain)  # the fast path really ran (other rounding than autocast)


def test_supports_two_stage():
    assert supports_two_stage(build_model("cnn3d2d", width=0.25))
    assert not supports_two_stage(build_model("epinet"))
    with pytest.raises(ValueError, match="cnn3d2d"):
        TwoStageCNN3D2D(build_model("epinet"))
