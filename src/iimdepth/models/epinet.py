"""EPINET (Shin, Jeon, Yoon, Kweon, Kim, CVPR 2018), registered as ``"epinet"``.

"EPINET: A Fully-Convolutional Neural Network Using Epipolar Geometry for Depth from Light Field Images",
arXiv:1804.02379. Architecture as in the paper's Fig. 2 and the authors' code
(``chshin10/epinet``, ``epinet_fun/func_epinetmodel.py``):

* four streams, one per star direction (0, 90, 45, 135 deg); each stream's input is the direction's N = 9
  grey views stacked as image channels, ``(B, 9, H, W)``;
* per stream three blocks "Conv-ReLU-Conv-BN-ReLU", every convolution 2x2, 'valid', 70 maps
  (separate weights per stream);
* the four 70-map outputs are concatenated (280 maps) and go through seven blocks
  "Conv-ReLU-Conv-BN-ReLU" with 280 maps, then "Conv-ReLU-Conv" with 280 and 1 map(s), all 2x2 'valid';
  the last convolution is linear, so any sign of disparity can be output;
* 22 'valid' 2x2 convolutions shrink each side by 11 px: ``margin = pad = 11``.

Parameter count at the paper's sizes (RGB or grey star, N = 9): **5,118,681** trainable parameters
(the paper: "about 5.1 M"; Keras' summary adds 5,600 BatchNorm running statistics), pinned by
``tests/test_models_compare.py``.

Choices the paper leaves open, or that this port makes differently (documented, not hidden):

* **Grey input**: the authors' code converts RGB to grey (BT.601 luma) and scales to [0, 1]; here the
  network takes the package's RGB star and does the same conversion inside (``grey=True``, default);
  ``grey=False`` stacks the N x C channels instead (27 input channels).
* **Spatial size**: the original returns an output 22 px smaller than its input; here a whole image is
  edge-replicated by 11 px first (``pad_mode``) so the output has the input's size, the contract of
  `iimdepth.models`. Training patches cut with ``[data] context = 11`` see only real pixels.
* **View order inside a stream** follows `iimdepth.lightfield.DIRECTIONS` (the 135 deg stream runs
  bottom-right to top-left; the original's -45 deg stream runs top-left to bottom-right). Trained from
  scratch, the order only has to be consistent, which it is.
* **BatchNorm**: Keras defaults (eps = 1e-3, momentum 0.99, i.e. torch momentum 0.01).
* **Training recipe** of the paper (RMSprop at 1e-5, 23 x 23 patches, MAE, its own augmentation, masking
  of reflective regions) is replaced by the package's shared recipe (``configs/epinet.toml``) so that all
  networks compare on the same data, augmentation and wall-clock budget.
* Initialisation: PyTorch defaults (the original: Keras' glorot-uniform).

Output: disparity ``(B, H, W)`` in pixels per step of the star.

References
----------
.. [1] Shin, Jeon, Yoon, Kweon, Kim, "EPINET: A Fully-Convolutional Neural Network
   Using Epipolar Geometry for Depth from Light Field Images", CVPR 2018, arXiv:1804.02379.
   Code: https://github.com/chshin10/epinet
"""

from __future__ import annotations

import torch
from torch import nn

from iimdepth.models import register_model
from iimdepth.models.comparison import check_choice, check_int, check_odd_views, check_star, pad_hw, to_grey

#: The paper's sizes: 70 maps per stream, 7 merged blocks.
FILTERS = 70
DEPTH = 7


def _bn(c: int) -> nn.BatchNorm2d:
    return nn.BatchNorm2d(c, eps=1e-3, momentum=0.01)


def _block(c_in: int, c: int) -> list[nn.Module]:
    """Conv(2x2) - ReLU - Conv(2x2) - BN - ReLU, all 'valid'."""
    return [nn.Conv2d(c_in, c, 2), nn.ReLU(inplace=True), nn.Conv2d(c, c, 2), _bn(c), nn.ReLU(inplace=True)]


@register_model("epinet")
class EPINET(nn.Module):
    """EPINET: four-direction multi-stream fully convolutional network.

    Parameters
    ----------
    n_views : int, default 9
        Views per direction (odd, >= 3).
    channels : int, default 3
        Colour channels of the star (3 = RGB, 1 = grey).
    grey : bool, default True
        Convert an RGB star to grey inside (the paper's input). False: all N x C channels per stream.
    filters : int, default 70
        Maps per stream (the merged part has 4 x filters).
    depth : int, default 7
        Number of merged "Conv-ReLU-Conv-BN-ReLU" blocks.
    pad_mode : {"replicate", "zeros"}, default "replicate"
        How a whole image is padded by `margin` px so the output keeps its size.

    Examples
    --------
    >>> import torch
    >>> net = EPINET(filters=8, depth=2)
    >>> net(torch.rand(1, 4, 9, 3, 15, 17)).shape
    torch.Size([1, 15, 17])
    """

    n_views = 9
    channels = 3
    margin = 3 + DEPTH + 1  # 22 'valid' 2x2 convolutions: 11 px on each side
    pad = margin

    def __init__(self, *, n_views: int = 9, channels: int = 3, grey: bool = True, filters: int = FILTERS,
                 depth: int = DEPTH, pad_mode: str = "replicate") -> None:
        super().__init__()
        check_odd_views("epinet", n_views, low=3)
        check_choice("epinet", "channels", channels, (1, 3))
        check_choice("epinet", "grey", grey, (True, False))
        check_int("epinet", "filters", filters, low=1, high=1024)
        check_int("epinet", "depth", depth, low=0, high=32)
        check_choice("epinet", "pad_mode", pad_mode, ("replicate", "zeros"))
        self.n_views, self.channels, self.grey, self.pad_mode = n_views, channels, grey, pad_mode
        self.options = dict(n_views=n_views, channels=channels, grey=grey, filters=filters, depth=depth,
                            pad_mode=pad_mode)
        self.margin = self.pad = 3 + depth + 1
        c_in = n_views * (1 if grey else channels)
        self.streams = nn.ModuleList([
            nn.Sequential(*_block(c_in, filters), *_block(filters, filters), *_block(filters, filters))
            for _ in range(4)
        ])
        merged: list[nn.Module] = []
        for _ in range(depth):
            merged += _block(4 * filters, 4 * filters)
        self.merged = nn.Sequential(*merged)
        self.last = nn.Sequential(nn.Conv2d(4 * filters, 4 * filters, 2), nn.ReLU(inplace=True),
                                  nn.Conv2d(4 * filters, 1, 2))

    def forward(self, star: torch.Tensor, *, mean: torch.Tensor | None = None,
                pre_padded: bool = False) -> torch.Tensor:
        """Disparity ``(B, H, W)`` of a star ``(B, 4, N, C, H, W)`` (`mean` is not used: EPINET does not
        normalise); ``pre_padded=True``: the star carries `pad` px of real context, output ``(H-22, W-22)``."""
        check_star("epinet", star, n_views=self.n_views, channels=self.channels,
                   min_size=2 * self.pad + 1 if pre_padded else 1)
        x = to_grey(star) if self.grey else star
        b, _, n, c, h, w = x.shape
        x = x.reshape(b, 4, n * c, h, w)
        if not pre_padded:
            x = pad_hw(x, self.pad, self.pad_mode)
        feats = [stream(x[:, k]) for k, stream in enumerate(self.streams)]
        y = self.last(self.merged(torch.cat(feats, dim=1)))
        return y[:, 0]


def method(**options):
    """`iimdepth.methods` factory: ``get_method("epinet", weights=..., precision=...)``."""
    from iimdepth.models.comparison import comparison_method

    return comparison_method("epinet", **options)
