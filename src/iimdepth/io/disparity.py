"""Disparity (and depth) maps out: PFM, float32 TIFF, 16-bit PNG with its scale, colour PNG with a bar.

The 16-bit PNG stores ``round((d - offset) / scale)``; ``offset`` and ``scale`` are written beside it
in ``<stem>.png.json`` so the map can be read back to within ``scale / 2`` (`read_disparity_png16`).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from iimdepth.errors import InputError
from iimdepth.io.atomic import atomic_path, write_text_atomic
from iimdepth.io.images import read_raw, write_image
from iimdepth.io.pfm import write_pfm


def _check_map(a: np.ndarray, name: str = "disparity") -> np.ndarray:
    a = np.asarray(a)
    if a.ndim != 2 or a.size == 0:
        raise InputError(f"{name} must be a non-empty 2-D (H, W) map, got shape {a.shape}")
    return a.astype(np.float32, copy=False)


def finite_range(a: np.ndarray, *, percentile: float = 0.0) -> tuple[float, float]:
    """(lo, hi) of the finite values (optionally clipped to percentiles); (0, 1) if none are finite."""
    f = a[np.isfinite(a)]
    if f.size == 0:
        return 0.0, 1.0
    lo, hi = (np.percentile(f, [percentile, 100 - percentile]) if percentile else (f.min(), f.max()))
    if hi <= lo:
        hi = lo + 1e-6
    return float(lo), float(hi)


def write_tiff_float(path: str | os.PathLike, a: np.ndarray) -> Path:
    """A float32 TIFF (what image tools such as Fiji read as a real-valued map)."""
    return write_image(path, _check_map(a, "map"), bits=32)


def write_png16(path: str | os.PathLike, a: np.ndarray, *, value_range: tuple[float, float] | None = None) -> Path:
    """16-bit PNG of a real-valued map; writes ``<path>.json`` with offset/scale (NaN -> 0, recorded)."""
    a = _check_map(a, "map")
    lo, hi = value_range or finite_range(a)
    scale = (hi - lo) / 65534.0  # 0 is kept for non-finite pixels
    q = np.where(np.isfinite(a), np.rint((np.clip(a, lo, hi) - lo) / scale) + 1, 0).astype(np.uint16)
    info = {"offset": lo - scale, "scale": scale, "nodata": 0,
            "decode": "value = offset + scale * pixel (pixel 0 = no data)"}
    write_image(path, q)
    write_text_atomic(f"{path}.json", json.dumps(info, indent=2))
    return Path(path)


def read_png16(path: str | os.PathLike) -> np.ndarray:
    """Read back a map written by `write_png16` (float32, NaN where no data)."""
    path = Path(path)
    meta_path = Path(f"{path}.json")
    if not meta_path.is_file():
        raise InputError(f"{path}: missing its scale file {meta_path.name}")
    try:
        info = json.loads(meta_path.read_text())
        offset, scale = float(info["offset"]), float(info["scale"])
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{meta_path}: not a valid scale file ({exc})") from None
    q = read_raw(path)
    if q.dtype != np.uint16 or q.ndim != 2:
        raise InputError(f"{path}: expected a single-channel 16-bit PNG, got {q.dtype} {q.shape}")
    out = (offset + scale * q.astype(np.float64)).astype(np.float32)
    out[q == 0] = np.nan
    return out


def colourise(a: np.ndarray, *, value_range: tuple[float, float] | None = None, cmap: str = "viridis",
              missing: tuple[int, int, int] = (0, 0, 0)) -> np.ndarray:
    """Colour-map a real map to uint8 RGB (H, W, 3); non-finite pixels get the colour `missing`."""
    from matplotlib import colormaps

    a = _check_map(a, "map")
    lo, hi = value_range or finite_range(a)
    t = np.clip((np.nan_to_num(a, nan=lo) - lo) / (hi - lo), 0, 1)
    rgb = (colormaps[cmap](t)[..., :3] * 255 + 0.5).astype(np.uint8)
    rgb[~np.isfinite(a)] = missing
    return rgb


def _ticks(lo: float, hi: float) -> list[tuple[float, str]]:
    """Round tick values inside [lo, hi] (matplotlib's locator: the colour bar's usual ticks), each with
    the fewest decimals that write every tick exactly (0.015 steps need three, 0.5 steps one)."""
    from matplotlib.ticker import MaxNLocator

    values = [float(v) for v in MaxNLocator(nbins=6).tick_values(lo, hi) if lo - 1e-9 <= v <= hi + 1e-9]
    tol = 1e-9 * max([abs(v) for v in values] + [abs(hi - lo), 1e-30])
    decimals = next((d for d in range(7) if all(abs(round(v, d) - v) <= tol for v in values)), 6)
    return [(v, f"{0.0 if round(v, decimals) == 0 else v:.{decimals}f}") for v in values]


def write_colour_png(
    path: str | os.PathLike, a: np.ndarray, *, value_range: tuple[float, float] | None = None,
    cmap: str = "viridis", label: str = "disparity [px]", title: str | None = None,
) -> Path:
    """A colour-mapped PNG of the map (white where it has no value), with a labelled colour bar and an
    optional title. Each map pixel is one image pixel, or a k x k block for maps under 160 px high
    (microscope views), so that the bar and its labels fit.

    Drawn with Pillow on the map's own pixels: the matplotlib figure it replaces cost 0.25-0.3 s per
    PNG (1.2 s for the first, with pyplot's import) against 0.03 s (docs/performance.md)."""
    from PIL import Image, ImageDraw, ImageFont

    a = _check_map(a, "map")
    lo, hi = value_range or finite_range(a)
    if not hi > lo:
        hi = lo + 1.0
    k = int(max(1, min(np.ceil(160 / a.shape[0]), 1600 // a.shape[1])))
    h, w = a.shape[0] * k, a.shape[1] * k
    small, font = ImageFont.load_default(size=10), ImageFont.load_default(size=11)
    ticks = _ticks(lo, hi)
    tick_w = max(int(small.getlength(t)) for _, t in ticks) if ticks else 0
    pad, bar_w = 8, 14
    top = pad + (18 if title else 0)
    width = pad + w + 2 * pad + bar_w + 4 + tick_w + pad + 16 + pad
    bar_h = max(40, int(0.8 * h))  # the bar: 80 % of the map's height (at least 40 px), hi at the top
    canvas = Image.new("RGB", (width, top + max(h, bar_h) + pad), "white")
    rgb = colourise(a, value_range=(lo, hi), cmap=cmap, missing=(255, 255, 255))
    canvas.paste(Image.fromarray(np.repeat(np.repeat(rgb, k, axis=0), k, axis=1) if k > 1 else rgb), (pad, top))
    draw = ImageDraw.Draw(canvas)
    if title:
        draw.text((pad + w / 2, pad + 7), title, fill="black", font=font, anchor="mm")
    y0, x0 = top + max(0, (h - bar_h) // 2), pad + w + 2 * pad
    ramp = np.linspace(hi, lo, bar_h, dtype=np.float64)[:, None].repeat(bar_w, axis=1).astype(np.float32)
    canvas.paste(Image.fromarray(colourise(ramp, value_range=(lo, hi), cmap=cmap)), (x0, y0))
    draw.rectangle((x0 - 1, y0 - 1, x0 + bar_w, y0 + bar_h), outline="black")
    for v, text in ticks:
        y = y0 + (hi - v) / (hi - lo) * (bar_h - 1)
        draw.line((x0 + bar_w, y, x0 + bar_w + 3, y), fill="black")
        draw.text((x0 + bar_w + 5, y), text, fill="black", font=small, anchor="lm")
    if label:  # the axis label, turned to read bottom to top
        lw = int(font.getlength(label)) + 2
        strip = Image.new("RGB", (lw, 14), "white")
        ImageDraw.Draw(strip).text((1, 7), label, fill="black", font=font, anchor="lm")
        strip = strip.rotate(90, expand=True)
        canvas.paste(strip, (x0 + bar_w + 6 + tick_w + pad // 2, y0 + max(0, (bar_h - strip.height) // 2)))
    with atomic_path(path) as tmp:
        canvas.save(tmp, format="PNG")
    return Path(path)


def write_disparity_outputs(
    disparity: np.ndarray, out_dir: str | os.PathLike, stem: str = "disparity", *,
    value_range: tuple[float, float] | None = None, label: str = "disparity [px]",
) -> dict[str, Path]:
    """Write ``<stem>.pfm``, ``<stem>.tif`` (float32), ``<stem>.png`` (16-bit + .json scale) and
    ``<stem>_colour.png`` into `out_dir`; return the paths by kind."""
    d = _check_map(disparity)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return {
        "pfm": write_pfm(out / f"{stem}.pfm", d),
        "tiff": write_tiff_float(out / f"{stem}.tif", d),
        "png16": write_png16(out / f"{stem}.png", d, value_range=value_range),
        "colour": write_colour_png(out / f"{stem}_colour.png", d, value_range=value_range, label=label),
    }
