"""Shared pieces of the comparison networks (EPINET, 3D-CNN-LF, EPI-ORM, MANET).

Each comparison network follows the `iimdepth.models` contract and, on top of it, the conventions of the
paper's network (`iimdepth.models.paper`) so that the same training loop and tiled inference serve it:

* ``forward(star, *, mean=None, pre_padded=False)``: `mean` (``(B, 4)`` cuboid means of the whole image,
  passed by tiled inference) is used by the networks that zero-mean their input and ignored by the
  others; ``pre_padded=True`` means the star already carries ``model.pad`` pixels of real context on each
  side (training patches cut with ``[data] context = pad``) and the output is ``(H - 2 pad, W - 2 pad)``;
* attributes ``n_views``, ``channels`` (what `iimdepth.models.inference.CNNMethod` feeds it), ``margin``
  (context each output pixel needs), ``pad`` and ``options`` (constructor keywords, saved with weights).

The networks that read grey views (EPINET, MANET, as in their papers) still take the RGB star the training
loop produces and convert it inside with the ITU-R BT.601 luma weights, the conversion the papers' code
uses (OpenCV/PIL ``convert('L')``); a one-channel star is read as it is.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

from iimdepth.errors import InputError

#: ITU-R BT.601 luma weights (OpenCV's RGB -> grey).
LUMA = (0.299, 0.587, 0.114)


def check_star(name: str, star: Any, *, n_views: int, channels: int, min_size: int = 1) -> None:
    """Raise `InputError` unless `star` is a float ``(B, 4, n_views, channels, H, W)`` tensor."""
    if not isinstance(star, torch.Tensor) or star.ndim != 6:
        shape = tuple(star.shape) if isinstance(star, torch.Tensor) else type(star).__name__
        raise InputError(f"{name}: input must be a (B, 4, N, C, H, W) tensor, got {shape}")
    _, d, n, c, h, w = star.shape
    if d != 4:
        raise InputError(f"{name}: input must hold 4 star directions on axis 1, got {d}")
    if n != n_views:
        raise InputError(f"{name}: this network reads {n_views} views per direction, got {n}")
    if c != channels:
        raise InputError(f"{name}: this network reads {channels} channel(s), got {c}")
    if h < 1 or w < 1:
        raise InputError(f"{name}: empty spatial size {h}x{w}")
    if h < min_size or w < min_size:
        raise InputError(f"{name}: spatial size {h}x{w} is smaller than the {min_size} px this input needs")
    if not star.is_floating_point():
        raise InputError(f"{name}: input must be a float tensor, got {star.dtype}")


def to_grey(star: torch.Tensor) -> torch.Tensor:
    """``(B, 4, N, 3, H, W) -> (B, 4, N, 1, H, W)`` with the BT.601 luma weights (1 channel: unchanged)."""
    if star.shape[3] == 1:
        return star
    w = torch.tensor(LUMA, dtype=star.dtype, device=star.device).view(1, 1, 1, 3, 1, 1)
    return (star * w).sum(dim=3, keepdim=True)


def pad_hw(x: torch.Tensor, p: int | tuple[int, int, int, int], mode: str = "replicate") -> torch.Tensor:
    """Pad the last two axes of `x` (any rank >= 3) by `p` px (or ``(left, right, top, bottom)``)."""
    if isinstance(p, int):
        p = (p, p, p, p)
    if not any(p):
        return x
    shape = x.shape
    y = x.reshape(-1, 1, shape[-2], shape[-1])
    y = F.pad(y, p, mode="constant" if mode == "zeros" else mode)
    return y.reshape(*shape[:-2], y.shape[-2], y.shape[-1])


def check_choice(name: str, key: str, value: Any, choices: tuple) -> None:
    if value not in choices:
        raise InputError(f"{name}: {key} must be one of {', '.join(map(repr, choices))}, got {value!r}")


def check_int(name: str, key: str, value: Any, *, low: int, high: int | None = None) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < low or (high is not None and value > high):
        rng = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise InputError(f"{name}: {key} must be an integer {rng}, got {value!r}")


def check_odd_views(name: str, n_views: Any, *, low: int = 3, high: int | None = None) -> None:
    if (isinstance(n_views, bool) or not isinstance(n_views, int) or n_views < low or n_views % 2 == 0
            or (high is not None and n_views > high)):
        rng = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise InputError(f"{name}: n_views must be an odd integer {rng}, got {n_views!r}")


def count_parameters(model: torch.nn.Module) -> int:
    """Number of trainable parameters (the papers' "parameters"; BatchNorm running statistics excluded)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def weights_path(name: str) -> Path:
    """Where the shipped weights of comparison network `name` live (they may not exist yet)."""
    from iimdepth.models.inference import WEIGHTS_DIR

    return WEIGHTS_DIR / f"{name}.safetensors"


def comparison_method(name: str, **options: Any):
    """`iimdepth.methods` factory: the network engineer's `CNNMethod` wrapper around network `name`.

    ``weights`` defaults to the shipped ``iimdepth/models/weights/<name>.safetensors``; every other option
    (``precision``, ``tile``, ``device``, ``progress``) is passed through. A weights file recorded for
    another network is refused.
    """
    from iimdepth.models.inference import CNNMethod

    opts = dict(options)
    if opts.get("model") is None:
        w = opts.get("weights")
        path = Path(os.fspath(w)) if w is not None else weights_path(name)
        if not path.is_file():
            hint = (f" (no weights are shipped for {name!r} yet: train them with "
                    f"'iimdepth train --config configs/{name}.toml' and pass weights=PATH, on the command "
                    f"line --option {name}.weights=PATH; see docs/comparison.md)") if w is None else ""
            raise InputError(f"{path}: weights file not found{hint}")
        opts["weights"] = path
    method = CNNMethod(name=name, **opts)  # refuses weights recorded for another network
    if opts.get("model") is None and opts.get("weights") is not None and options.get("weights") is None:
        method.weights_choice = f"the shipped {name} weights"  # not a file the user gave
    return method
