"""FLOPs of any registered model, counted from its layer shapes with forward hooks.

Every ``Conv1d/2d/3d`` and ``Linear`` module gets a forward hook that reads the shapes of its input and
output; one forward pass (on the ``meta`` device when the model allows it, so no arithmetic is done
and a 512x512 scene costs nothing) then gives, per layer::

    MACs(conv)           = numel(output) * (C_in / groups) * prod(kernel)
    MACs(transposed conv) = numel(input) * (C_out / groups) * prod(kernel)   (each input scattered)
    MACs(linear)         = numel(output) * in_features
    FLOP                 = 2 * MACs            (one multiply + one add per MAC)

Not counted: bias additions, ReLU, padding, normalisation, concatenation -- each one operation per
output element or less, together below 0.1 % for the paper's network (``--extras`` prints them).
Products computed outside these modules (``F.conv2d``, ``torch.einsum`` in a forward) are not seen by
the hooks: the summary compares the total with `torch.utils.flop_counter`, which counts every aten
matrix product and convolution, and prints the difference.

For the paper's 3D-2D CNN at 512x512 with 9 views per direction (``python benchmarks/flops.py``)::

    3D branch (x4), output voxels (views x H x W) and MACs per voxel (27 * C_in * C_out):
      3 -> 32   7 x 518 x 518  x   2,592   =   4.87 GMAC
      32 -> 64  5 x 516 x 516  x  55,296   =  73.6  GMAC
      64 -> 64  3 x 514 x 514  x 110,592   =  87.7  GMAC
      64 -> 128 1 x 512 x 512  x 221,184   =  58.0  GMAC   -> 224.2 GMAC per branch, 896.7 for four
    2D pair stack (x2), 512 x 512 pixels x 9 * (256*128 + 128*64 + 64*32 + 32*32 + 32*16 + 16*8 + 8*1)
      = 262,144 x 402,120 = 105.4 GMAC per pair, 210.8 for two
    merge 1x1 (2 -> 1): 0.5 MMAC
    total 1107.5 GMAC = 2.215 TFLOP

i.e. the issue's "about 2.2 TFLOP". The 3D part is 81 % of it; the padded 520x520 input is what makes the
first three 3D layers larger than 512x512 would.

Usage: ``python benchmarks/flops.py [--model cnn3d2d] [--size 512 512] [--batch 1] [--option width=0.5]``.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

CONVS = (nn.Conv1d, nn.Conv2d, nn.Conv3d)
TRANSPOSED = (nn.ConvTranspose1d, nn.ConvTranspose2d, nn.ConvTranspose3d)
HOOKED = CONVS + TRANSPOSED + (nn.Linear,)


@dataclass
class LayerCount:
    """One hooked call: module name, kind, input/output shapes, multiply-accumulates, extra ops."""

    name: str
    kind: str
    in_shape: tuple[int, ...]
    out_shape: tuple[int, ...]
    macs: int
    bias_adds: int

    @property
    def flops(self) -> int:
        return 2 * self.macs


def layer_macs(module: nn.Module, inp: torch.Tensor, out: torch.Tensor) -> int:
    """Multiply-accumulates of one call of a conv or linear `module` (shapes only)."""
    if isinstance(module, nn.Linear):
        return out.numel() * module.in_features
    if isinstance(module, CONVS):
        return out.numel() * (module.in_channels // module.groups) * math.prod(module.kernel_size)
    if isinstance(module, TRANSPOSED):  # every input value times its group's C_out x kernel weights
        return inp.numel() * (module.out_channels // module.groups) * math.prod(module.kernel_size)
    raise TypeError(f"no FLOP rule for {type(module).__name__}")


def count_flops(model: nn.Module, *inputs: torch.Tensor, **kwargs: Any) -> list[LayerCount]:
    """Run ``model(*inputs, **kwargs)`` once with hooks and return one `LayerCount` per hooked call.

    Parameters
    ----------
    model : nn.Module
        Any module; its Conv1d/2d/3d, ConvTranspose1d/2d/3d and Linear submodules are counted (the model
        itself included).
    *inputs : tensors
        Forward arguments; ``meta`` tensors (with the model moved to ``meta``) avoid all arithmetic.

    Examples
    --------
    >>> counts = count_flops(nn.Conv2d(3, 4, 3, padding=1), torch.zeros(1, 3, 8, 8))
    >>> sum(c.flops for c in counts)  # 2 * (8*8*4) * (3*3*3)
    13824
    """
    names = {m: n or type(model).__name__ for n, m in model.named_modules()}
    counts: list[LayerCount] = []

    def hook(module: nn.Module, args: tuple, out: torch.Tensor) -> None:
        inp = args[0]
        bias = getattr(module, "bias", None)
        counts.append(LayerCount(
            name=names[module], kind=type(module).__name__, in_shape=tuple(inp.shape),
            out_shape=tuple(out.shape), macs=int(layer_macs(module, inp, out)),
            bias_adds=int(out.numel()) if bias is not None else 0,
        ))

    handles = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, HOOKED)]
    try:
        with torch.no_grad():
            model(*inputs, **kwargs)
    finally:
        for h in handles:
            h.remove()
    return counts


def total_flops(counts: list[LayerCount]) -> int:
    return sum(c.flops for c in counts)


def star_input(model: nn.Module, height: int, width: int, *, batch: int = 1,
               device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """A ``(B, 4, N, C, H, W)`` star tensor of the shape registered models read (zeros)."""
    n = int(getattr(model, "n_views", 9))
    c = int(getattr(model, "channels", 3))
    return torch.zeros(batch, 4, n, c, height, width, device=device, dtype=dtype)


def model_flops(name: str, height: int, width_px: int, /, *, batch: int = 1, **options: Any) -> list[LayerCount]:
    """`count_flops` of the registered model `name` (built with `options`) on an HxW star.

    Runs on the ``meta`` device (shapes only); falls back to a real CPU pass when the model's forward
    does not support meta tensors (then keep the size small).
    """
    from iimdepth.models import build_model

    model = build_model(name, **options).eval()
    try:
        meta = model.to("meta")
        return count_flops(meta, star_input(meta, height, width_px, batch=batch, device="meta"))
    except (NotImplementedError, RuntimeError):
        model = build_model(name, **options).eval()
        return count_flops(model, star_input(model, height, width_px, batch=batch))


def aten_flops(name: str, height: int, width_px: int, /, *, batch: int = 1, **options: Any) -> int | None:
    """FLOPs of every aten matrix product and convolution of one forward (`torch.utils.flop_counter`, on
    ``meta``): the check on `model_flops`, which sees only the hooked modules. None where not possible."""
    try:
        from torch.utils.flop_counter import FlopCounterMode

        from iimdepth.models import build_model

        model = build_model(name, **options).eval().to("meta")
        with FlopCounterMode(display=False) as fc, torch.no_grad():
            model(star_input(model, height, width_px, batch=batch, device="meta"))
        return int(fc.get_total_flops())
    except (ImportError, NotImplementedError):  # no flop counter, or an op without a meta kernel; a model bug raises
        return None


def summarize(counts: list[LayerCount]) -> list[list[Any]]:
    """Rows (layer, kind, input shape, output shape, GMAC, share %) for printing."""
    tot = max(1, sum(c.macs for c in counts))
    return [[c.name, c.kind, "x".join(map(str, c.in_shape)), "x".join(map(str, c.out_shape)),
             c.macs / 1e9, 100.0 * c.macs / tot] for c in counts]


def _parse_options(items: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--option must be KEY=VALUE, got {item!r}")
        for conv in (int, float):
            try:
                out[key] = conv(value)
                break
            except ValueError:
                continue
        else:
            out[key] = value
    return out


def main(argv: list[str] | None = None) -> int:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from reference import positive_int, table

    p = argparse.ArgumentParser(description="FLOPs of a registered model from its layer shapes")
    p.add_argument("--model", default="cnn3d2d")
    p.add_argument("--size", type=positive_int, nargs=2, default=(512, 512), metavar=("H", "W"))
    p.add_argument("--batch", type=positive_int, default=1)
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE", help="model option")
    p.add_argument("--layers", action="store_true", help="print every layer")
    p.add_argument("--extras", action="store_true", help="also count bias additions")
    args = p.parse_args(argv)
    counts = model_flops(args.model, *args.size, batch=args.batch, **_parse_options(args.option))
    if args.layers:
        print(table(summarize(counts), ["layer", "kind", "input", "output", "GMAC", "%"]))
        print()
    kinds: dict[str, int] = {}
    for c in counts:
        kinds[c.kind] = kinds.get(c.kind, 0) + c.macs
    rows = [[k, v / 1e9, 2 * v / 1e12] for k, v in kinds.items()]
    rows.append(["total", sum(kinds.values()) / 1e9, total_flops(counts) / 1e12])
    print(f"model {args.model} {args.option or ''} at {args.size[0]}x{args.size[1]}, batch {args.batch}: "
          f"{len(counts)} hooked layer calls")
    print(table(rows, ["kind", "GMAC", "TFLOP"]))
    aten = aten_flops(args.model, *args.size, batch=args.batch, **_parse_options(args.option))
    if aten is not None and aten != total_flops(counts):
        print(f"torch.utils.flop_counter (every aten product): {aten / 1e12:.4g} TFLOP; "
              f"{100 * (aten - total_flops(counts)) / aten:+.2f} % outside the hooked modules "
              "(functional convolutions, einsum, matmul), not in the table")
    if args.extras:
        print(f"bias additions: {sum(c.bias_adds for c in counts) / 1e9:.3f} G "
              f"({100 * sum(c.bias_adds for c in counts) / max(1, total_flops(counts)):.3f} % of the FLOPs)")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from reference import run_main

    sys.exit(run_main(main))
