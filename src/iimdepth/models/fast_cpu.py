"""Fast CPU inference paths (oneDNN): the same arithmetic as the models' own forward, organised for the CPU.

* `fast_cpu_model(model)`: a copy with bf16 (or fp32) weights in channels-last layouts and every
  ``Conv + ReLU`` pair of an ``nn.Sequential`` fused into one oneDNN call
  (``torch.ops.mkldnn._convolution_pointwise``, the kernel ``torch.compile`` emits on CPU): the ReLU
  becomes a post-op instead of a second pass over the whole activation.
* `TwoStageCNN3D2D`: the paper's network (`iimdepth.models.paper.CNN3D2D`) run in two tiled stages --
  the four 3D branches tile by tile with only the 4 px of context their VALID convolutions need, into one
  channels-last feature buffer per pair, then the 2D stacks tile by tile with their 7 px -- with tiles
  run in parallel, one oneDNN thread each.

Precision: bf16 weights and activations in the heavy layers; the zero-mean normalisation, the first 3D
layer (`fp32_head`, 1.7 % of the FLOPs), the last `fp32_tail` 2D layers and the merge stay fp32. The first
layer's 3x3x3 kernels take differences of neighbouring views, of which bf16's 2^-9 relative rounding is a
large share; a bf16 output is quantised in steps of 2^-6 px at |d| in [2, 4). The shipped weights are
stored in bf16, so the fp32 reference path and this one use the same weights. The bf16 paths are chosen
only where `iimdepth.compute` finds fast bf16 kernels; the measurements behind every choice are in
docs/performance.md (``benchmarks/bench_network.py``).
"""

from __future__ import annotations

import copy
import functools

import torch
import torch.nn.functional as F
from torch import nn

from iimdepth.compute import require_bf16_kernels, to_channels_last


@functools.lru_cache(maxsize=None)  # asked once per convolution call: look it up once
def pointwise_available() -> bool:
    """Whether this torch build has oneDNN's fused convolution (``mkldnn._convolution_pointwise``)."""
    try:
        return bool(torch.backends.mkldnn.is_available()) and hasattr(torch.ops.mkldnn, "_convolution_pointwise")
    except (AttributeError, RuntimeError):
        return False


def conv_relu(x, weight, bias, padding: int, relu: bool):
    """``ReLU(conv(x))`` (2D or 3D by the weight's rank) in one oneDNN call when available."""
    nd = weight.dim() - 2
    if relu and pointwise_available():
        return torch.ops.mkldnn._convolution_pointwise(
            x, weight, bias, [padding] * nd, [1] * nd, [1] * nd, 1, "relu", [None], None)
    y = (F.conv2d if nd == 2 else F.conv3d)(x, weight, bias, padding=padding)
    return torch.relu_(y) if relu else y


class FusedConvReLU(nn.Module):
    """A ``(ConvNd, ReLU)`` pair as one oneDNN call, weights channels-last; casts its input to the weight
    dtype as autocast would (the fp32 normalised input becomes bf16 at the first convolution)."""

    def __init__(self, conv: nn.Conv2d | nn.Conv3d) -> None:
        super().__init__()
        self.fmt = torch.channels_last_3d if isinstance(conv, nn.Conv3d) else torch.channels_last
        self.weight = nn.Parameter(conv.weight.detach().contiguous(memory_format=self.fmt), requires_grad=False)
        self.bias = None if conv.bias is None else nn.Parameter(conv.bias.detach(), requires_grad=False)
        if any(s != 1 for s in conv.stride) or any(d != 1 for d in conv.dilation) or conv.groups != 1:
            raise ValueError("FusedConvReLU supports stride 1, dilation 1, groups 1")
        if isinstance(conv.padding, str) or len(set(conv.padding)) != 1:
            raise ValueError("FusedConvReLU supports one symmetric integer padding")
        self.padding = int(conv.padding[0])

    def forward(self, x):
        x = x.to(self.weight.dtype).contiguous(memory_format=self.fmt)
        return conv_relu(x, self.weight, self.bias, self.padding, True)


def fuse_conv_relu(model: nn.Module) -> int:
    """Replace each ``(ConvNd, ReLU)`` pair inside every ``nn.Sequential`` of `model` by `FusedConvReLU`
    (in place; the model's own forward is unchanged). Returns the number of pairs fused."""
    n = 0
    for seq in [m for m in model.modules() if isinstance(m, nn.Sequential)]:
        names = list(seq._modules)
        for a, b in zip(names, names[1:]):
            conv, act = seq._modules[a], seq._modules[b]
            if (isinstance(conv, (nn.Conv2d, nn.Conv3d)) and isinstance(act, nn.ReLU)
                    and conv.padding_mode == "zeros"):
                try:
                    seq._modules[a] = FusedConvReLU(conv)
                except ValueError:
                    continue
                seq._modules[b] = nn.Identity()
                n += 1
    return n


def fast_cpu_model(model: nn.Module, *, dtype: str = "bf16") -> nn.Module:
    """A copy of `model` with bf16 (or fp32) weights in channels-last layouts and every conv+ReLU fused;
    it takes the same fp32 input (the normalisation stays in fp32)."""
    fast = copy.deepcopy(model).eval()
    if dtype == "bf16":
        require_bf16_kernels(torch.device("cpu"), "a bf16 model")
        fast = fast.to(torch.bfloat16)
    to_channels_last(fast)
    fuse_conv_relu(fast)
    return fast


def supports_two_stage(net) -> bool:
    """`TwoStageCNN3D2D` covers the paper's network when every branch's 3D stack ends with one view."""
    return getattr(net, "registry_name", "") == "cnn3d2d" and all(
        getattr(b, "views_out", None) == 1 for b in getattr(net, "branches", ()))


class TwoStageCNN3D2D:
    """The forward of a `cnn3d2d` network from its weights, in two tiled stages (see the module doc).

    * stage 1, per direction and per output tile: the four 3D convolutions with their 4 px of context
      (not the 11 px of the whole network); the first layer runs as a 2D convolution over the three
      neighbouring views stacked as channels (3 input channels fit oneDNN's AMX kernels poorly); each tile's 128 maps go into a whole-image channels-last buffer per pair
      (bf16: 64 MB per direction at 512x512);
    * stage 2, per pair and per output tile: the seven 2D convolutions with their 7 px of context.

    ``workers`` tiles run at once, one oneDNN thread each: two threads on one small convolution
    synchronise per layer, two tiles keep both cores busy.
    In fp32 (``dtype="fp32"``) the result equals ``net(star)`` to float rounding (tested).
    """

    def __init__(self, net, *, tile: int = 128, dtype: str = "bf16", workers: int = 1, fp32_tail: int = 3,
                 fp32_head: bool = True) -> None:
        if not supports_two_stage(net):
            raise ValueError("TwoStageCNN3D2D needs a cnn3d2d network whose branches end with one view")
        if dtype not in ("bf16", "fp32"):
            raise ValueError(f"dtype must be 'bf16' or 'fp32', got {dtype!r}")
        if dtype == "bf16":
            require_bf16_kernels(torch.device("cpu"), "the bf16 two-stage path")
        self.net, self.tile, self.workers = net, int(tile), max(1, int(workers))
        self.dt = torch.bfloat16 if dtype == "bf16" else torch.float32
        cl3, cl2 = torch.channels_last_3d, torch.channels_last
        self.branches = []
        for br in net.branches:
            convs = [m for m in br.convs if isinstance(m, nn.Conv3d)]
            w1 = convs[0].weight.detach()
            o, c = w1.shape[:2]
            hd = torch.float32 if fp32_head else self.dt  # see the module doc: the input's rounding matters
            first = (w1.permute(0, 2, 1, 3, 4).reshape(o, 3 * c, 3, 3).to(hd).contiguous(memory_format=cl2),
                     convs[0].bias.detach().to(hd))
            rest = [(m.weight.detach().to(self.dt).contiguous(memory_format=cl3), m.bias.detach().to(self.dt))
                    for m in convs[1:]]
            self.branches.append((first, rest))
        self.pairs = []
        for pr in net.pairs:
            convs = [m for m in pr.convs if isinstance(m, nn.Conv2d)]
            n_tail = min(max(0, int(fp32_tail)), len(convs))
            layers = []
            for i, m in enumerate(convs):
                dt = torch.float32 if i >= len(convs) - n_tail else self.dt
                layers.append((m.weight.detach().to(dt).contiguous(memory_format=cl2), m.bias.detach().to(dt)))
            self.pairs.append(layers)
        mc = net.merge_conv
        self.merge = None if mc is None else (mc.weight.detach().float().view(2), mc.bias.detach().float())

    def _branch_tile(self, k: int, xt):
        """xt: (B, C, N, h+8, w+8) fp32 normalised, padded -> (B, F, h, w) features."""
        (w1, rest) = self.branches[k]
        b, c, n, hh, ww = xt.shape
        v = xt.to(w1[0].dtype).permute(0, 2, 3, 4, 1)  # (B, N, h, w, C)
        u = torch.cat([v[:, j:j + n - 2] for j in range(3)], dim=-1)  # (B, N-2, h, w, 3C)
        u = u.reshape(b * (n - 2), hh, ww, 3 * c).permute(0, 3, 1, 2)  # channels-last 2D
        y = conv_relu(u, *w1, 0, True).to(self.dt)  # (B*(N-2), F1, h-2, w-2), channels-last memory
        f1, h1, w1_ = y.shape[1:]
        y = y.permute(0, 2, 3, 1).reshape(b, n - 2, h1, w1_, f1).permute(0, 4, 1, 2, 3)  # channels_last_3d view
        for wb in rest:
            y = conv_relu(y, *wb, 0, True)
        return y[:, :, 0]

    def __call__(self, star, mean=None):
        """``star`` (B, 4, N, C, H, W) fp32 -> (B, H, W) fp32, like ``net(star, mean=mean)``."""
        net, t = self.net, self.tile
        if mean is None:
            mean = net.cuboid_mean(star)
        x = (star.float() - mean.float()[:, :, None, None, None, None]).permute(1, 0, 3, 2, 4, 5)
        B, C, N, H, W = x.shape[1:]
        mode = "replicate" if net.pad_mode == "replicate" else "constant"
        spans = [(a, min(a + t, H), c, min(c + t, W)) for a in range(0, H, t) for c in range(0, W, t)]
        padded = [F.pad(x[k], (4, 4, 4, 4, 0, 0), mode=mode) for k in range(4)]
        f = self.branches[0][1][-1][0].shape[0]
        # Each pair's 2 x F feature maps go straight into one channels-last buffer (no torch.cat).
        zs = [torch.empty(B, 2 * f, H, W, dtype=self.dt, memory_format=torch.channels_last) for _ in range(2)]

        def stage1(job):
            k, (y0, y1, x0, x1) = job
            ft = self._branch_tile(k, padded[k][..., y0:y1 + 8, x0:x1 + 8])
            zs[k // 2][:, (k % 2) * f:(k % 2 + 1) * f, y0:y1, x0:x1] = ft

        m = len(self.pairs[0])  # SAME 3x3 layers: one px of context each
        outs = [torch.empty(B, 1, H, W, dtype=torch.float32) for _ in range(2)]

        def stage2(job):
            p, (y0, y1, x0, x1) = job
            a0, a1, b0, b1 = max(0, y0 - m), min(H, y1 + m), max(0, x0 - m), min(W, x1 + m)
            zt = zs[p][..., a0:a1, b0:b1]
            for i, (w, b) in enumerate(self.pairs[p]):
                zt = conv_relu(zt.to(w.dtype), w, b, 1, i < m - 1)
            outs[p][..., y0:y1, x0:x1] = zt[..., y0 - a0:y1 - a0, x0 - b0:x1 - b0].float()

        jobs1 = [(k, sp) for k in range(4) for sp in spans]
        jobs2 = [(p, sp) for p in range(2) for sp in spans]
        if self.workers <= 1:
            for j in jobs1:
                stage1(j)
            for j in jobs2:
                stage2(j)
        else:
            from concurrent.futures import ThreadPoolExecutor

            threads = torch.get_num_threads()
            infer, grad = torch.is_inference_mode_enabled(), torch.is_grad_enabled()

            def in_mode(fn):  # grad / inference modes are per thread: carry the caller's over
                def run(job):
                    torch.set_num_threads(1)  # the OpenMP thread count is per calling thread
                    with torch.inference_mode(infer), torch.set_grad_enabled(grad):
                        fn(job)
                return run

            try:
                with ThreadPoolExecutor(self.workers) as ex:
                    list(ex.map(in_mode(stage1), jobs1))
                    list(ex.map(in_mode(stage2), jobs2))
            finally:
                torch.set_num_threads(threads)
        y = torch.cat(outs, dim=1)
        if self.merge is None:
            return y.mean(dim=1)
        w, b = self.merge
        return (y * w.view(1, 2, 1, 1)).sum(dim=1) + b
