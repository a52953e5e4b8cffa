"""MANET (Li, Zhang, Wang, Lafruit, ICASSP 2020), registered as ``"manet"``.

"MANet: Multi-scale Aggregated Network for Light Field Depth Estimation". The architecture follows the
authors' released TensorFlow code (``YanWQ/MANet``: ``model.py``, ``submodule.py``, ``dataset.py``,
``infer.py``), which is what the paper's pretrained model runs (the sources: docs/model_card_manet.md):

* input: N = 7 grey views per direction in [0, 1] (``input_chns = 7``), four directions;
* **cost-volume branch** (multi-scale, uses the 90 and 0 deg directions): a feature extractor shared by
  all views of both directions -- twice [2x2 stride-2 conv, then 2x2 'same' conv + BN + ReLU] with 8 and
  16 maps -- gives features at 1/2 and 1/4 resolution. At each scale s (2, 4) a cost volume is built by
  bilinearly shifting every view's features to the centre view for disparity labels covering
  [-4, 4) px (80 labels at full resolution, 80/s at scale s) and concatenating the N views' features of
  both directions. Each cost volume is aggregated by a 3D hourglass (two 3x3x3 conv+BN+ReLU with F maps;
  a stride-2 3x3x3 conv and two 3x3x3 convs with 2F maps; a stride-2 transposed conv back to F maps plus
  the skip; a final stride-2 transposed conv to one map, negated), with F = 16 at 1/2 and 32 at 1/4
  resolution; the 1/4 result is upsampled x2 (nearest), so both reach 80 labels at full resolution.
  Softmax over labels and soft-argmin regression give one disparity map per scale; they are averaged;
* **2D branch** (no cost volume, all four directions): per direction 4 px reflection padding and a 2x2
  'same' conv + BN + ReLU with 40 maps; concatenated (160 maps), eight 2x2 'valid' conv + BN + ReLU
  (160 maps), a 2x2 'same' conv to 80 label maps, softmax and soft-argmin regression;
* output: the average of the two branches (the released model's last output).

Parameter count (N = 7, 80 labels): **1,574,994** trainable parameters (printed by the tests; the paper
gives no count that we could read).

Choices left open, or made differently from the released code (documented, not hidden):

* **Grey conversion** inside the network (BT.601 luma) from the package's RGB star; ``grey=False`` is not
  offered (the feature extractor of the released code reads one channel per view).
* **Disparity range** ``[-max_disp, max_disp)`` with ``n_labels`` labels is an option (default the
  released 4 px and 80 labels). The soft-argmin output can never leave that range: widen it for data with
  larger disparities per star step.
* **A bug of the released code is not reproduced**: in ``compute_cost_volume`` the view counter is not
  advanced past the centre view, so the views after the centre are shifted with the next view's offset
  and the last view is never used. Here every view is shifted by its own offset.
* **Sizes not divisible by 8** (the hourglass halves three times): the released ``infer.py`` reflects the
  input to a multiple of 8; here the cost-volume branch reflects (edge-replicates when too small) to a
  multiple of 8 and crops back, so any size works.
* **Padding of 'same' convs** follows TensorFlow for the 2x2 kernels (the extra row/column at the bottom/
  right); the 3x3x3 stride-2 convs pad symmetrically (PyTorch), a one-voxel alignment difference.
* **Training losses**: the released model exposes the cost-volume, 2D and averaged outputs; the training
  code is not released. The package trains on the averaged output (MAE), as for every network.
* **Tiling**: the cost-volume branch's receptive field is large and its stride-8 grid depends on the tile
  origin, so tiled inference (``margin = 64``) matches a whole-image pass only approximately; the default
  tile (512 px) runs the benchmark scenes in one pass.
* BatchNorm with Keras defaults (eps = 1e-3, momentum 0.99); bilinear sampling clamps at the border, as
  the released sampler does.

Output: disparity ``(B, H, W)`` in pixels per step of the star.

References
----------
.. [1] Li, Zhang, Wang, Lafruit, "MANet: Multi-scale Aggregated Network for Light Field Depth
   Estimation", ICASSP 2020. Code: https://github.com/YanWQ/MANet
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from iimdepth.errors import InputError
from iimdepth.lightfield import DIRECTIONS
from iimdepth.models import register_model
from iimdepth.models.comparison import check_choice, check_int, check_odd_views, check_star, to_grey

#: Star directions of the cost-volume branch (indices into `DIRECTIONS`): 0 and 90 deg.
CV_DIRECTIONS = (0, 1)
FEAT_MAPS = (8, 16)  # feature extractor maps at 1/2 and 1/4 resolution
AGG_MAPS = {1: 16, 2: 32}  # hourglass base maps per pyramid level
BRANCH2D_MAPS = 40
BRANCH2D_BLOCKS = 8


def _bn2(c: int) -> nn.BatchNorm2d:
    return nn.BatchNorm2d(c, eps=1e-3, momentum=0.01)


def _bn3(c: int) -> nn.BatchNorm3d:
    return nn.BatchNorm3d(c, eps=1e-3, momentum=0.01)


class SameConv2x2(nn.Module):
    """A 2x2 stride-1 convolution with TensorFlow's 'same' padding (one zero row/column bottom/right)."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(F.pad(x, (0, 1, 0, 1)))


class FeatureExtractor(nn.Module):
    """Shared per-view features ``(B', 1, H, W) -> [(B', 8, H/2, W/2), (B', 16, H/4, W/4)]``."""

    def __init__(self) -> None:
        super().__init__()
        layers = []
        c = 1
        for m in FEAT_MAPS:
            layers.append(nn.ModuleDict({
                "down": nn.Conv2d(c, m, 2, stride=2),
                "conv": nn.Sequential(SameConv2x2(m, m), _bn2(m), nn.ReLU(inplace=True)),
            }))
            c = m
        self.levels = nn.ModuleList(layers)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        out = []
        for lv in self.levels:
            x = lv["conv"](lv["down"](x))
            out.append(x)
        return out


def _cbr3(c_in: int, c_out: int, stride: int = 1) -> list[nn.Module]:
    return [nn.Conv3d(c_in, c_out, 3, stride=stride, padding=1), _bn3(c_out), nn.ReLU(inplace=True)]


class Hourglass3D(nn.Module):
    """The released ``cost_aggregation`` with one down-sampling: ``(B, C, D, h, w) -> (B, 1, 2D, 2h, 2w)``."""

    def __init__(self, c_in: int, f: int) -> None:
        super().__init__()
        self.pre = nn.Sequential(*_cbr3(c_in, f), *_cbr3(f, f))
        self.down = nn.Sequential(*_cbr3(f, 2 * f, stride=2), *_cbr3(2 * f, 2 * f), *_cbr3(2 * f, 2 * f))
        self.up = nn.Sequential(nn.ConvTranspose3d(2 * f, f, 3, stride=2, padding=1, output_padding=1), _bn3(f),
                                nn.ReLU(inplace=True))
        self.out = nn.ConvTranspose3d(f, 1, 3, stride=2, padding=1, output_padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        c0 = self.pre(x)
        u = self.up(self.down(c0)) + c0
        return -self.out(u)


def soft_argmin(cost: torch.Tensor, labels: torch.Tensor, dim: int) -> torch.Tensor:
    """``sum_j softmax(cost)_j * labels_j`` along `dim` (the released ``soft_min_reg`` after a softmax)."""
    p = torch.softmax(cost.float(), dim=dim)
    shape = [1] * cost.ndim
    shape[dim] = -1
    return (p * labels.view(shape)).sum(dim=dim)


def shift_axis(x: torch.Tensor, offsets: torch.Tensor, *, axis: int) -> torch.Tensor:
    """Linear resampling along one spatial axis: ``out[b, j, t, ..., p] = x[b, j|0, t, ..., p + offsets[j, t]]``.

    `x` is ``(B, 1 or D, N, C, h, w)``, `offsets` ``(D, N)`` in pixels; positions are clamped to the axis
    (border replication). Returns ``(B, D, N, C, h, w)``.
    """
    if axis == -2:
        return shift_axis(x.transpose(-1, -2), offsets, axis=-1).transpose(-1, -2)
    b, _, n, c, h, w = x.shape
    d = offsets.shape[0]
    pos = (torch.arange(w, device=x.device, dtype=torch.float32)[None, None, :] + offsets[:, :, None]).clamp(0, w - 1)
    i0 = pos.floor()
    frac = (pos - i0).to(x.dtype).view(1, d, n, 1, 1, w)
    i0 = i0.long()
    i1 = (i0 + 1).clamp(max=w - 1)
    src = x.expand(b, d, n, c, h, w)
    shape = (b, d, n, c, h, w)
    a = src.gather(-1, i0.view(1, d, n, 1, 1, w).expand(shape))
    bb = src.gather(-1, i1.view(1, d, n, 1, 1, w).expand(shape))
    return a + frac * (bb - a)


def _pad_reflect(x: torch.Tensor, pads: tuple[int, int, int, int]) -> torch.Tensor:
    """Reflect-pad the last two axes of a 4-D tensor (edge replication where the input is too small)."""
    if not any(pads):
        return x
    h, w = x.shape[-2:]
    ok = max(pads[0], pads[1]) < w and max(pads[2], pads[3]) < h
    return F.pad(x, pads, mode="reflect" if ok else "replicate")


@register_model("manet")
class MANET(nn.Module):
    """MANET: multi-scale aggregated cost volumes plus a 2D multi-stream branch.

    Parameters
    ----------
    n_views : int, default 7
        Views per direction (odd, >= 3; the released model reads 7).
    channels : int, default 3
        Channels of the star (converted to grey inside; 1 = already grey).
    max_disp : float, default 4.0
        Labels cover ``[-max_disp, max_disp)`` pixels per star step.
    n_labels : int, default 80
        Number of disparity labels at full resolution (a multiple of 8).

    Examples
    --------
    >>> import torch
    >>> net = MANET()
    >>> net(torch.rand(1, 4, 7, 3, 13, 11)).shape
    torch.Size([1, 13, 11])
    """

    n_views = 7
    channels = 3
    pad = 4  # the 2D branch's reflection padding: the context ``pre_padded`` stars carry
    margin = 64

    def __init__(self, *, n_views: int = 7, channels: int = 3, max_disp: float = 4.0, n_labels: int = 80) -> None:
        super().__init__()
        check_odd_views("manet", n_views, low=3)
        check_choice("manet", "channels", channels, (1, 3))
        if isinstance(max_disp, bool) or not isinstance(max_disp, (int, float)) or not 0 < max_disp <= 64:
            raise InputError(f"manet: max_disp must be a number in (0, 64], got {max_disp!r}")
        check_int("manet", "n_labels", n_labels, low=8, high=512)
        if n_labels % 8:
            raise InputError(f"manet: n_labels must be a multiple of 8 (three halvings), got {n_labels}")
        self.n_views, self.channels = n_views, channels
        self.max_disp, self.n_labels = float(max_disp), n_labels
        self.options = dict(n_views=n_views, channels=channels, max_disp=float(max_disp), n_labels=n_labels)
        self.register_buffer("labels", -self.max_disp + torch.arange(n_labels, dtype=torch.float32)
                             * (2 * self.max_disp / n_labels), persistent=False)

        self.features = FeatureExtractor()
        n_cv = len(CV_DIRECTIONS) * n_views
        self.aggregate = nn.ModuleDict({str(lv): Hourglass3D(n_cv * FEAT_MAPS[lv - 1], AGG_MAPS[lv]) for lv in (1, 2)})
        self.stream2d = nn.ModuleList([
            nn.Sequential(SameConv2x2(n_views, BRANCH2D_MAPS), _bn2(BRANCH2D_MAPS), nn.ReLU(inplace=True))
            for _ in range(4)
        ])
        c = 4 * BRANCH2D_MAPS
        blocks: list[nn.Module] = []
        for _ in range(BRANCH2D_BLOCKS):
            blocks += [nn.Conv2d(c, c, 2), _bn2(c), nn.ReLU(inplace=True)]
        self.blocks2d = nn.Sequential(*blocks)
        self.labels2d = SameConv2x2(c, n_labels)

    # -- cost-volume branch -----------------------------------------------------------------------
    def cost_volume(self, feats: torch.Tensor, level: int) -> torch.Tensor:
        """``feats (B, 2, N, C, h, w)`` (the two CV directions) -> cost volume ``(B, 2 N C, D, h, w)``.

        View t of direction (dv, du) is sampled bilinearly at ``(y - d t dv, x - d t du)`` for each label d
        (in pixels of this level), i.e. every view is warped onto the centre view (HCI sign convention);
        coordinates are clamped to the image (border replication), as in the released sampler.
        """
        b, nd, n, c, h, w = feats.shape
        scale = 2 ** level
        n_lab = self.n_labels // scale
        dev = feats.device
        disps = (-self.max_disp + torch.arange(n_lab, device=dev, dtype=torch.float32)
                 * (2 * self.max_disp / n_lab)) / scale  # labels in pixels of this level
        t = torch.arange(n, device=dev, dtype=torch.float32) - (n - 1) / 2
        per_dir = []
        for i, k in enumerate(CV_DIRECTIONS):
            dv, du = DIRECTIONS[k][1]
            x = feats[:, i].unsqueeze(1)  # (B, 1, N, C, h, w)
            if dv:
                x = shift_axis(x, -disps[:, None] * t[None, :] * dv, axis=-2)
            if du:
                x = shift_axis(x, -disps[:, None] * t[None, :] * du, axis=-1)
            per_dir.append(x.expand(b, n_lab, n, c, h, w))
        cv = torch.stack(per_dir, dim=2)  # (B, D, nd, N, C, h, w)
        return cv.permute(0, 2, 3, 4, 1, 5, 6).reshape(b, nd * n * c, n_lab, h, w)

    def cv_branch(self, grey: torch.Tensor) -> torch.Tensor:
        """``grey (B, 4, N, H, W)`` with H, W multiples of 8 -> disparity ``(B, H, W)``."""
        b, _, n, h, w = grey.shape
        x = grey[:, list(CV_DIRECTIONS)].reshape(b * len(CV_DIRECTIONS) * n, 1, h, w)
        feats = self.features(x)
        outs = []
        for level in (2, 1):
            f = feats[level - 1]
            f = f.reshape(b, len(CV_DIRECTIONS), n, f.shape[1], f.shape[2], f.shape[3])
            cost = self.aggregate[str(level)](self.cost_volume(f, level))  # (B, 1, D', h', w')
            if level == 2:
                cost = F.interpolate(cost, scale_factor=2, mode="nearest")
            outs.append(soft_argmin(cost[:, 0], self.labels, dim=1))
        return (outs[0] + outs[1]) / 2

    # -- 2D branch ------------------------------------------------------------------------------------
    def branch2d(self, grey: torch.Tensor, pre_padded: bool) -> torch.Tensor:
        """``grey (B, 4, N, H, W)`` -> disparity ``(B, H, W)`` (``(H - 8, W - 8)`` when pre-padded)."""
        feats = []
        for k, stream in enumerate(self.stream2d):
            x = grey[:, k]
            if not pre_padded:
                x = _pad_reflect(x, (self.pad,) * 4)
            feats.append(stream(x))
        logits = self.labels2d(self.blocks2d(torch.cat(feats, dim=1)))
        return soft_argmin(logits, self.labels, dim=1)

    def forward(self, star: torch.Tensor, *, mean: torch.Tensor | None = None,
                pre_padded: bool = False) -> torch.Tensor:
        """Disparity ``(B, H, W)`` of a star ``(B, 4, N, C, H, W)`` (`mean` is not used).

        ``pre_padded=True``: the star carries 4 px of real context on each side; output ``(B, H-8, W-8)``.
        """
        check_star("manet", star, n_views=self.n_views, channels=self.channels,
                   min_size=2 * self.pad + 1 if pre_padded else 1)
        grey = to_grey(star)[:, :, :, 0]  # (B, 4, N, H, W)
        b, _, n, h, w = grey.shape
        hp, wp = 8 * math.ceil(h / 8), 8 * math.ceil(w / 8)
        top, left = (hp - h) // 2, (wp - w) // 2
        g = _pad_reflect(grey.reshape(b, 4 * n, h, w), (left, wp - w - left, top, hp - h - top))
        d_cv = self.cv_branch(g.reshape(b, 4, n, hp, wp))[:, top : top + h, left : left + w]
        d_2d = self.branch2d(grey, pre_padded)
        if pre_padded:
            p = self.pad
            d_cv = d_cv[:, p : h - p, p : w - p]
        return (d_cv + d_2d) / 2


def method(**options):
    """`iimdepth.methods` factory: ``get_method("manet", weights=..., precision=...)``."""
    from iimdepth.models.comparison import comparison_method

    return comparison_method("manet", **options)
