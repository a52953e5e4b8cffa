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
    """16-bit PNG of a real-valued map; writes ``<path>.json`` with offset/scale (NaN -> 0, recorded).

    The file is data, not a figure: a `value_range` narrower than the map is widened to its finite
    values, so every pixel reads back to within scale / 2 (a colour figure's percentile range clipped
    the brightest 0.5 % of a map by up to 0.6 px)."""
    a = _check_map(a, "map")
    lo, hi = finite_range(a)
    if value_range is not None:
        lo, hi = min(lo, float(value_range[0])), max(hi, float(value_range[1]))
    scale = (hi - lo) / 65534.0  # 0 is kept for non-finite pixels
    a64 = a.astype(np.float64)  # float32 arithmetic rounded 268 of antinous' pixels to the next code (0.504 step)
    q = np.where(np.isfinite(a64), np.rint((np.clip(a64, lo, hi) - lo) / scale) + 1, 0).astype(np.uint16)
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


def _fonts():
    from PIL import ImageFont

    return ImageFont.load_default(size=10), ImageFont.load_default(size=11)


def _bar_width(lo: float, hi: float, label: str) -> int:
    """Width (px) that `_draw_bar` needs right of its left edge: ramp, ticks, tick labels, axis label."""
    small, _ = _fonts()
    ticks = _ticks(lo, hi)
    tick_w = max(int(small.getlength(t)) for _, t in ticks) if ticks else 0
    return 14 + 4 + tick_w + 8 + (16 if label else 0)


def _draw_bar(canvas, x0: int, y0: int, bar_h: int, lo: float, hi: float, cmap: str, label: str) -> None:
    """A vertical colour bar at (x0, y0), `bar_h` high (`hi` at the top), its ticks and rotated label."""
    from PIL import Image, ImageDraw

    small, font = _fonts()
    bar_w = 14
    ticks = _ticks(lo, hi)
    tick_w = max(int(small.getlength(t)) for _, t in ticks) if ticks else 0
    draw = ImageDraw.Draw(canvas)
    ramp = np.linspace(hi, lo, bar_h, dtype=np.float64)[:, None].repeat(bar_w, axis=1).astype(np.float32)
    canvas.paste(Image.fromarray(colourise(ramp, value_range=(lo, hi), cmap=cmap)), (x0, y0))
    draw.rectangle((x0 - 1, y0 - 1, x0 + bar_w, y0 + bar_h), outline="black")
    for v, text in ticks:
        y = y0 + (hi - v) / (hi - lo) * (bar_h - 1)
        draw.line((x0 + bar_w, y, x0 + bar_w + 3, y), fill="black")
        draw.text((x0 + bar_w + 5, y), text, fill="black", font=small, anchor="lm")
    if label:  # the axis label, turned to read bottom to top
        canvas.paste(_rotated_text(label, font), (x0 + bar_w + 6 + tick_w + 4,
                                                  y0 + max(0, (bar_h - int(font.getlength(label)) - 2) // 2)))


def _rotated_text(text: str, font):
    """`text` in black on white, turned to read bottom to top (an axis label)."""
    from PIL import Image, ImageDraw

    strip = Image.new("RGB", (int(font.getlength(text)) + 2, 14), "white")
    ImageDraw.Draw(strip).text((1, 7), text, fill="black", font=font, anchor="lm")
    return strip.rotate(90, expand=True)


def write_colour_png(
    path: str | os.PathLike, a: np.ndarray, *, value_range: tuple[float, float] | None = None,
    cmap: str = "viridis", label: str = "disparity [px per view step]", title: str | None = None,
) -> Path:
    """A colour-mapped PNG of the map (white where it has no value), with a labelled colour bar and an
    optional title. Each map pixel is one image pixel, or a k x k block for maps under 160 px high
    (microscope views), so that the bar and its labels fit.

    Drawn with Pillow on the map's own pixels: the matplotlib figure it replaces cost 0.25-0.3 s per
    PNG (1.2 s for the first, with pyplot's import) against 0.03 s (docs/performance.md)."""
    from PIL import Image, ImageDraw

    a = _check_map(a, "map")
    lo, hi = value_range or finite_range(a)
    if not hi > lo:
        hi = lo + 1.0
    k = int(max(1, min(np.ceil(160 / a.shape[0]), 1600 // a.shape[1])))
    h, w = a.shape[0] * k, a.shape[1] * k
    _, font = _fonts()
    pad = 8
    top = pad + (18 if title else 0)
    width = pad + w + 2 * pad + _bar_width(lo, hi, label) + pad
    bar_h = max(40, int(0.8 * h))  # the bar: 80 % of the map's height (at least 40 px), hi at the top
    canvas = Image.new("RGB", (width, top + max(h, bar_h) + pad), "white")
    rgb = colourise(a, value_range=(lo, hi), cmap=cmap, missing=(255, 255, 255))
    canvas.paste(Image.fromarray(np.repeat(np.repeat(rgb, k, axis=0), k, axis=1) if k > 1 else rgb), (pad, top))
    if title:
        ImageDraw.Draw(canvas).text((pad + w / 2, pad + 7), title, fill="black", font=font, anchor="mm")
    _draw_bar(canvas, pad + w + 2 * pad, top + max(0, (h - bar_h) // 2), bar_h, lo, hi, cmap, label)
    with atomic_path(path) as tmp:
        canvas.save(tmp, format="PNG")
    return Path(path)


#: the colour of a grid cell that is shaded (`write_grid_png`): light grey
SHADE = (204, 204, 204)


def write_grid_png(
    path: str | os.PathLike, values: np.ndarray, *, shade: np.ndarray | None = None,
    value_range: tuple[float, float] | None = None, cmap: str = "magma", label: str = "",
    title: str = "", xlabel: str = "", ylabel: str = "",
) -> Path:
    """A small (rows, cols) grid of values as square cells with their row and column numbers: finite
    values colour-mapped (with a bar), non-finite cells grey where `shade` is True and white elsewhere.
    `title` may hold several lines. For the view grids of the report (`iimdepth.consistency`).

    Drawn with Pillow: the matplotlib figure it replaces cost 0.7-1.0 s per run, most of it importing
    matplotlib's figure and Agg canvas (docs/performance.md)."""
    from PIL import Image, ImageDraw

    v = _check_map(values, "values")
    rows, cols = v.shape
    finite = np.isfinite(v)
    lo, hi = value_range or (finite_range(v) if finite.any() else (0.0, 1.0))
    if not hi > lo:
        hi = lo + 1e-6
    shade = np.zeros(v.shape, bool) if shade is None else np.asarray(shade, bool)
    if shade.shape != v.shape:
        raise InputError(f"shade has shape {shade.shape} but the values are {v.shape}")
    small, font = _fonts()
    cell = int(np.clip(324 // max(rows, cols), 8, 36))
    pad = 8
    num_w = int(small.getlength(str(rows - 1))) + 4
    left = pad + (16 if ylabel else 0) + num_w
    lines = [t for t in title.split("\n") if t]
    top = pad + 15 * len(lines) + (4 if lines else 0)
    gw, gh = cols * cell, rows * cell
    bar = _bar_width(lo, hi, label) if finite.any() else 0
    width = max(left + gw + 2 * pad + bar + pad, max((int(font.getlength(t)) for t in lines), default=0) + 2 * pad)
    height = top + gh + 14 + (16 if xlabel else 0) + pad
    canvas = Image.new("RGB", (width, height), "white")
    rgb = colourise(v, value_range=(lo, hi), cmap=cmap, missing=(255, 255, 255))
    rgb[~finite & shade] = SHADE
    canvas.paste(Image.fromarray(np.repeat(np.repeat(rgb, cell, axis=0), cell, axis=1)), (left, top))
    draw = ImageDraw.Draw(canvas)
    for i in range(rows + 1):  # thin cell borders, so each view reads as a square
        draw.line((left, top + i * cell, left + gw, top + i * cell), fill=(150, 150, 150))
    for j in range(cols + 1):
        draw.line((left + j * cell, top, left + j * cell, top + gh), fill=(150, 150, 150))
    every = max(1, -(-12 // cell))  # numbers at least 12 px apart
    for i in range(0, rows, every):
        draw.text((left - 3, top + (i + 0.5) * cell), str(i), fill="black", font=small, anchor="rm")
    for j in range(0, cols, every):
        draw.text((left + (j + 0.5) * cell, top + gh + 2), str(j), fill="black", font=small, anchor="mt")
    for n, text in enumerate(lines):
        draw.text((width / 2, pad + 7 + 15 * n), text, fill="black", font=font, anchor="mm")
    if xlabel:
        draw.text((left + gw / 2, top + gh + 22), xlabel, fill="black", font=font, anchor="mm")
    if ylabel:
        strip = _rotated_text(ylabel, font)
        canvas.paste(strip, (pad, top + max(0, (gh - strip.height) // 2)))
    if finite.any():
        bar_h = max(40, int(0.8 * gh))
        _draw_bar(canvas, left + gw + 2 * pad, top + max(0, (gh - bar_h) // 2), bar_h, lo, hi, cmap, label)
    with atomic_path(path) as tmp:
        canvas.save(tmp, format="PNG")
    return Path(path)


def write_disparity_outputs(
    disparity: np.ndarray, out_dir: str | os.PathLike, stem: str = "disparity", *,
    value_range: tuple[float, float] | None = None, label: str = "disparity [px per view step]",
) -> dict[str, Path]:
    """Write ``<stem>.pfm``, ``<stem>.tif`` (float32), ``<stem>.png`` (16-bit + .json scale) and
    ``<stem>_colour.png`` into `out_dir`; return the paths by kind."""
    d = _check_map(disparity)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return {
        "pfm": write_pfm(out / f"{stem}.pfm", d),
        "tiff": write_tiff_float(out / f"{stem}.tif", d),
        "png16": write_png16(out / f"{stem}.png", d),  # its own full range: data, not a figure
        "colour": write_colour_png(out / f"{stem}_colour.png", d, value_range=value_range, label=label),
    }
