"""EPI-ORM (Li, Zhang, Sun, Zhang, Gao, 2020), registered as ``"epiorm"``.

"EPI-based Oriented Relation Networks for Light Field Depth Estimation", arXiv:2007.04538. Architecture as
in the authors' released Keras code (``lkyahpu/EPI_ORM``, ``func_epimodel.py``; README: "the network
predicts the depth of the centre pixel from the pair of EPI patches" of size 9 x 29 x 3):

* input per pixel: its **horizontal and vertical EPI patches**, 9 views x 29 pixels x RGB (the 0 and
  90 deg directions of the star, 14 pixels on each side of the pixel along the direction);
* per EPI, separate weights:

  - **ORM** (oriented relation module): two 1x1 convs (128 maps) give u and v; the relation of every EPI
    position with each of the 29 centre-view pixels, ``relu(u_centre . v)``, is appended to the input
    (3 + 29 = 32 channels);
  - four blocks "Conv-ReLU-Conv-BN-ReLU" of 2x2 'valid' convs with 128 maps (9 x 29 -> 1 x 21);
  - three such blocks of 1x2 convs (-> 1 x 15);
  - a second ORM on the 15 positions (+15 channels, 143);
  - a 1x1 conv (128) + ReLU and six residual blocks of two 1x2 convs (BN, ReLU, shortcut cropped by one
    on each side) (-> 1 x 3);

* the two EPIs' features are concatenated (256) and go through "Conv(1x2)-ReLU-Conv(1x2)-BN-ReLU" with 128
  maps, a 1x1 conv with 256 maps + ReLU and a linear 1x1 conv to the disparity (any sign).

Parameter count (RGB, 128 maps): **2,380,289** trainable parameters (the released model's summary adds
BatchNorm running statistics; the paper gives no count that we could read), printed by the tests.

The one structural choice this port makes -- ``relation``:

* ``"patch"`` is the released network exactly: every output pixel cuts its own pair of 9 x 29 patches and
  the relations use positions *inside that patch* (channel i = relation with the patch's i-th centre
  pixel). It is not convolutional -- no computation is shared between neighbouring pixels -- and costs
  about 1.17e8 multiply-adds per pixel (docs/model_card_epiorm.md): a reference for small inputs.
* ``"relative"`` (default) indexes the relations by **offset from the EPI position itself** (channel m =
  relation with the centre-view pixel at offset m - 14 from that position; in the second ORM, with the
  position at offset m - 7). At the pixel the network predicts (the patch centre) both indexings are the
  same; elsewhere in the patch the relative one re-orders the same kind of relation so that every layer
  becomes a convolution along the EPI line, shared by all pixels of the line, about 17x less work per
  pixel, which makes the network trainable on a CPU. Each output pixel then sees 35 px along each
  direction (``margin = pad = 35``; 14 in ``"patch"`` mode).
  The same weights run in both modes (the tests check that the modes agree exactly once the relations
  are switched off, i.e. that the convolutional rewrite is the released network).

Other choices left open or changed (documented, not hidden):

* Input values are the [0, 1] RGB views (the released code feeds RGB without normalisation).
* The vertical EPI runs along the 90 deg direction of the star (bottom to top); a whole image is
  edge-replicated by `pad` px so the output keeps its size; training patches cut with
  ``[data] context = 35`` see only real pixels (``pre_padded``).
* The **refocusing-based data augmentation** of the paper (re-synthesising the light field at other
  focus planes to get other EPI slopes) is a training-data step, not part of the network; every network
  of the package is trained on the same data and augmentation (its scale augmentation also changes slopes).
* ORM 1x1 convs start from a truncated normal (std 0.05, weights and biases) as released; other layers
  use PyTorch's default initialisation; BatchNorm uses Keras defaults (eps 1e-3, momentum 0.99).
* The released training (RMSprop at 1e-4, MAE, one pixel per sample) is replaced by the package's shared
  recipe (``configs/epiorm.toml``).

Output: disparity ``(B, H, W)`` in pixels per step of the star.

References
----------
.. [1] Li, Zhang, Sun, Zhang, Gao, "EPI-based Oriented Relation Networks for Light Field
   Depth Estimation", arXiv:2007.04538, 2020. Code: https://github.com/lkyahpu/EPI_ORM
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from iimdepth.models import register_model
from iimdepth.models.comparison import check_choice, check_int, check_star, pad_hw

N_VIEWS = 9  # the released network is built for 9 x 29 EPI patches
WIDTH = 29  # EPI patch width
HALF = WIDTH // 2  # 14
WIDTH2 = 15  # positions left for the second ORM
HALF2 = WIDTH2 // 2  # 7
#: Star directions read (indices into `iimdepth.lightfield.DIRECTIONS`): 0 deg (horizontal), 90 deg (vertical).
EPI_DIRECTIONS = (0, 1)
MARGIN_RELATIVE = HALF + HALF2 + HALF  # ORM1 + ORM2 windows + the 28 px the convolutions consume
EVAL_CHUNK = 16  # EPI lines (or pixels x 32 in patch mode) per chunk when no gradient is needed


def _bn(c: int) -> nn.BatchNorm2d:
    return nn.BatchNorm2d(c, eps=1e-3, momentum=0.01)


def _block(c_in: int, c: int, k: tuple[int, int]) -> list[nn.Module]:
    return [nn.Conv2d(c_in, c, k), nn.ReLU(inplace=True), nn.Conv2d(c, c, k), _bn(c), nn.ReLU(inplace=True)]


def _orm_conv(c_in: int, c: int) -> nn.Conv2d:
    conv = nn.Conv2d(c_in, c, 1)
    nn.init.trunc_normal_(conv.weight, std=0.05, a=-0.1, b=0.1)
    nn.init.trunc_normal_(conv.bias, std=0.05, a=-0.1, b=0.1)
    return conv


class ResBlock(nn.Module):
    """Conv(1x2)-ReLU-Conv(1x2)-BN-ReLU plus the input cropped by one position on each side."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.body = nn.Sequential(*_block(c, c, (1, 2)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x) + x[..., 1:-1]


class EPIStream(nn.Module):
    """One EPI direction: ORM, 2x2 blocks, 1x2 blocks, ORM, residual blocks.

    ``(R, C, 9, L) -> (R, F, 1, L - 68)`` in ``"relative"`` mode (R EPI lines of length L);
    ``(P, C, 9, 29) -> (P, F, 1, 3)`` in ``"patch"`` mode (P patches).
    """

    def __init__(self, *, channels: int, filters: int) -> None:
        super().__init__()
        self.orm1_u, self.orm1_v = _orm_conv(channels, filters), _orm_conv(channels, filters)
        layers = _block(channels + WIDTH, filters, (2, 2))
        for _ in range((N_VIEWS - 1) // 2 - 1):
            layers += _block(filters, filters, (2, 2))
        self.conv2x2 = nn.Sequential(*layers)
        self.conv1x2 = nn.Sequential(*[m for _ in range(3) for m in _block(filters, filters, (1, 2))])
        self.orm2_u, self.orm2_v = _orm_conv(filters, filters), _orm_conv(filters, filters)
        self.res_in = nn.Sequential(nn.Conv2d(filters + WIDTH2, filters, 1), nn.ReLU(inplace=True))
        self.res = nn.Sequential(*[ResBlock(filters) for _ in range(6)])

    def forward(self, e: torch.Tensor, mode: str) -> torch.Tensor:
        c = N_VIEWS // 2
        u = self.orm1_u(e)[:, :, c]  # (R, F, L): the centre view's u
        v = self.orm1_v(e)  # (R, F, 9, L)
        if mode == "patch":  # channel i: relation with the patch's i-th centre-view pixel
            rel = torch.einsum("rfi,rfsj->risj", u, v)
            x = torch.cat([e, rel.relu()], dim=1)
        else:  # channel m: relation with the centre-view pixel at offset m - 14 from the position
            uw = u.unfold(-1, WIDTH, 1)  # (R, F, L - 28, 29)
            rel = torch.einsum("rfqm,rfsq->rmsq", uw, v[..., HALF:-HALF])
            x = torch.cat([e[..., HALF:-HALF], rel.relu()], dim=1)
        x = self.conv1x2(self.conv2x2(x))  # (R, F, 1, L')
        u2 = self.orm2_u(x)[:, :, 0]
        v2 = self.orm2_v(x)[:, :, 0]  # (R, F, L')
        if mode == "patch":  # position i, channel j: u_i . v_j (released layout)
            rel2 = torch.einsum("rfi,rfj->rji", u2, v2)[:, :, None]
        else:  # position p, channel m: u_p . v_{p + m - 7}
            vw = v2.unfold(-1, WIDTH2, 1)  # (R, F, L' - 14, 15)
            rel2 = torch.einsum("rfq,rfqm->rmq", u2[..., HALF2:-HALF2], vw)[:, :, None]
            x = x[..., HALF2:-HALF2]
        x = torch.cat([x, rel2.relu()], dim=1)
        return self.res(self.res_in(x))


@register_model("epiorm")
class EPIORM(nn.Module):
    """EPI-ORM: oriented relation networks on the horizontal and vertical EPIs of every pixel.

    Parameters
    ----------
    n_views : int, default 9
        Views per direction; the released network is built for 9 (other values are refused).
    channels : int, default 3
        Colour channels (3 = RGB as in the paper, 1 = grey).
    filters : int, default 128
    relation : {"relative", "patch"}, default "relative"
        How the oriented relations are indexed; see the module docstring.
    pad_mode : {"replicate", "zeros"}, default "replicate"

    Examples
    --------
    >>> import torch
    >>> net = EPIORM(filters=8)
    >>> net(torch.rand(1, 4, 9, 3, 6, 5)).shape
    torch.Size([1, 6, 5])
    """

    n_views = N_VIEWS
    channels = 3
    margin = MARGIN_RELATIVE
    pad = MARGIN_RELATIVE

    def __init__(self, *, n_views: int = N_VIEWS, channels: int = 3, filters: int = 128,
                 relation: str = "relative", pad_mode: str = "replicate") -> None:
        super().__init__()
        check_choice("epiorm", "n_views", n_views, (N_VIEWS,))
        check_choice("epiorm", "channels", channels, (1, 3))
        check_int("epiorm", "filters", filters, low=1, high=1024)
        check_choice("epiorm", "relation", relation, ("relative", "patch"))
        check_choice("epiorm", "pad_mode", pad_mode, ("replicate", "zeros"))
        self.n_views, self.channels, self.relation, self.pad_mode = n_views, channels, relation, pad_mode
        self.options = dict(n_views=n_views, channels=channels, filters=filters, relation=relation,
                            pad_mode=pad_mode)
        self.margin = self.pad = MARGIN_RELATIVE if relation == "relative" else HALF
        self.streams = nn.ModuleList([EPIStream(channels=channels, filters=filters) for _ in EPI_DIRECTIONS])
        self.head1 = nn.Conv2d(2 * filters, filters, (1, 2))
        self.head2 = nn.Sequential(nn.Conv2d(filters, filters, (1, 2)), _bn(filters), nn.ReLU(inplace=True),
                                   nn.Conv2d(filters, 2 * filters, 1), nn.ReLU(inplace=True),
                                   nn.Conv2d(2 * filters, 1, 1))

    # -- helpers -------------------------------------------------------------------------------------
    def _run_stream(self, k: int, lines: torch.Tensor) -> torch.Tensor:
        """Stream `k` on EPI lines ``(R, C, 9, L)``, chunked when no gradient is needed."""
        stream = self.streams[k]
        if torch.is_grad_enabled() or lines.shape[0] <= EVAL_CHUNK:
            return stream(lines, self.relation)
        return torch.cat([stream(lines[i : i + EVAL_CHUNK], self.relation)
                          for i in range(0, lines.shape[0], EVAL_CHUNK)], dim=0)

    def _forward_relative(self, star: torch.Tensor, h: int, w: int) -> torch.Tensor:
        """`star` padded by `pad` px on each side; output ``(B, h, w)``."""
        p = self.pad
        b, _, n, c, hp, wp = star.shape
        # horizontal EPIs of the h rows wanted; each line gives w + 2 positions (x - 1 .. x + w) for the
        # head's two 1x2 convolutions
        xh = star[:, EPI_DIRECTIONS[0], :, :, p : p + h, :]  # (B, N, C, h, wp)
        xh = xh.permute(0, 3, 2, 1, 4).reshape(b * h, c, n, wp)
        fx = self._run_stream(0, xh)  # (B*h, F, 1, w + 2)
        fx = fx.reshape(b, h, -1, w + 2).permute(0, 2, 1, 3)  # (B, F, h, w+2)
        yv = star[:, EPI_DIRECTIONS[1], :, :, :, p : p + w]  # (B, N, C, hp, w)
        yv = yv.permute(0, 4, 2, 1, 3).reshape(b * w, c, n, hp)
        fy = self._run_stream(1, yv)  # (B*w, F, 1, h + 2)
        fy = fy.reshape(b, w, -1, h + 2).permute(0, 2, 3, 1)  # (B, F, h+2, w)
        # head1 over the concatenated 1x3 windows, split into its x part (along W) and y part (along H)
        f = fx.shape[1]
        wx, wy = self.head1.weight[:, :f], self.head1.weight[:, f:]
        ax = F.conv2d(fx, wx)  # (B, F, h, w+1)
        ay = F.conv2d(fy, wy.transpose(-1, -2))  # (B, F, h+1, w)
        bias = self.head1.bias.view(1, -1, 1, 1)
        z = [torch.relu(ax[..., k : k + w] + ay[:, :, k : k + h] + bias) for k in (0, 1)]
        z = torch.stack(z, dim=-1).reshape(b, f, h * w, 2)
        return self.head2(z).reshape(b, h, w)

    def _forward_patch(self, star: torch.Tensor, h: int, w: int) -> torch.Tensor:
        """`star` padded by 14 px; every pixel's pair of 9 x 29 patches through the released network."""
        p = self.pad
        b, _, n, c, hp, wp = star.shape
        xh = star[:, EPI_DIRECTIONS[0], :, :, p : p + h, :]  # (B, N, C, h, wp)
        xh = xh.unfold(-1, WIDTH, 1)  # (B, N, C, h, w, 29)
        xh = xh.permute(0, 3, 4, 2, 1, 5).reshape(b * h * w, c, n, WIDTH)
        yv = star[:, EPI_DIRECTIONS[1], :, :, :, p : p + w]  # (B, N, C, hp, w)
        yv = yv.unfold(-2, WIDTH, 1)  # (B, N, C, h, w, 29)
        yv = yv.permute(0, 3, 4, 2, 1, 5).reshape(b * h * w, c, n, WIDTH)
        chunk = len(xh) if torch.is_grad_enabled() else 32 * EVAL_CHUNK
        out = []
        for i in range(0, len(xh), chunk):
            f = torch.cat([self.streams[0](xh[i : i + chunk], "patch"),
                           self.streams[1](yv[i : i + chunk], "patch")], dim=1)  # (P, 2F, 1, 3)
            out.append(self.head2(torch.relu(self.head1(f))).reshape(-1))
        return torch.cat(out).reshape(b, h, w)

    def forward(self, star: torch.Tensor, *, mean: torch.Tensor | None = None,
                pre_padded: bool = False) -> torch.Tensor:
        """Disparity ``(B, H, W)`` of a star ``(B, 4, 9, C, H, W)`` (`mean` is not used).

        ``pre_padded=True``: the star carries `pad` px of real context on each side; output
        ``(B, H - 2 pad, W - 2 pad)``.
        """
        check_star("epiorm", star, n_views=self.n_views, channels=self.channels,
                   min_size=2 * self.pad + 1 if pre_padded else 1)
        _, _, _, _, h, w = star.shape
        if pre_padded:
            h, w = h - 2 * self.pad, w - 2 * self.pad
        else:
            star = pad_hw(star, self.pad, self.pad_mode)
        if self.relation == "patch":
            return self._forward_patch(star, h, w)
        return self._forward_relative(star, h, w)


def method(**options):
    """`iimdepth.methods` factory: ``get_method("epiorm", weights=..., precision=...)``."""
    from iimdepth.models.comparison import comparison_method

    return comparison_method("epiorm", **options)
