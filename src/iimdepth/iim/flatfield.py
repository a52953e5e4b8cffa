"""Dark subtraction, flat-field correction and saturation checks of raw EIA frames."""

from __future__ import annotations

import warnings

import numpy as np

from iimdepth.errors import InputError
from iimdepth.threads import for_row_chunks


class CaptureWarning(UserWarning):
    """A capture is usable but something in it degrades the result (saturation, a weak white frame)."""


def sample_rows(n_rows: int, row_elems: int, target: int = 1_000_000) -> slice:
    """Every k-th row, about `target` elements: a statistic over whole rows reads contiguous memory (an
    element-strided sample of a 4028x4028x3 frame touches a cache line per element)."""
    return slice(None, None, max(1, (n_rows * row_elems) // target))


def _as3(a: np.ndarray | None) -> np.ndarray | None:
    return None if a is None else (a if a.ndim == 3 else a[..., None])


def flat_field_constants(white: np.ndarray | None = None, dark: np.ndarray | None = None, *,
                         white_level: float = 1.0, floor: float = 0.05) -> dict:
    """The per-frame numbers of `correct`, from a row sample (`sample_rows`): without a white frame
    ``inv = 1 / (white_level - median dark)``, with one ``min_white = floor * p99(white - dark)``."""
    if not 0 < floor < 1:
        raise InputError(f"floor must be in (0, 1), got {floor}")
    d = _as3(dark)
    if white is None:
        dl = 0.0
        if d is not None:
            rows = sample_rows(d.shape[0], d[0].size)
            dl = float(np.median(d[rows]))
        scale = float(white_level) - dl
        if scale <= 0:
            raise InputError(f"white_level {white_level} is not above the dark level")
        return {"inv": 1.0 / scale}
    w = _as3(white)
    rows = sample_rows(w.shape[0], w[0].size)
    den = np.subtract(w[rows], d[rows], dtype=np.float32) if d is not None else w[rows].astype(np.float32)
    ref = float(np.percentile(den, 99))
    if ref <= 0:
        raise InputError("the white frame is not brighter than the dark frame: cannot flat-field")
    return {"min_white": floor * ref}


def correct(
    eia: np.ndarray,
    *,
    white: np.ndarray | None = None,
    dark: np.ndarray | None = None,
    white_level: float = 1.0,
    floor: float = 0.05,
    gain: float = 1.0,
    clip: bool = False,
    constants: dict | None = None,
    workers: int | None = None,
    saturation_level: float | None = None,
    view_block: tuple[int, int, int, int, int, int] | None = None,
    view_sums_of: str = "output",
    out: np.ndarray | None = None,
) -> np.ndarray | tuple[np.ndarray, dict]:
    """Dark-subtract and flat-field a raw EIA into one float32 ``(H, W, C)`` array (new, or `out`).

    ``(eia - dark) / max(white - dark, floor * p99(white - dark))`` with a white frame (1 = as bright
    as the white target), ``(eia - dark) / (white_level - dark)`` without one. Pixels where the white
    frame is below `floor` of its 99th percentile (gaps between lenses) are not amplified beyond
    ``1 / floor``. Then times `gain`, and clipped to [0, 1] with `clip`.

    One pass over memory (`iimdepth.iim.kernels.correct_rows`), one row range per thread
    (`workers`, default `thread_budget`).

    Parameters
    ----------
    eia, white, dark : ndarray (H, W) or (H, W, C), raw units (white and dark may be grey for an RGB EIA)
    white_level : float
        Full-scale value of the raw data (used without a white frame).
    floor : float
        Smallest white level (fraction of its 99th percentile) that divides.
    gain, clip : the normalisation `iimdepth.iim.decode.decode` applies, folded into the same pass
    constants : dict, optional
        `flat_field_constants` of these frames, when the caller has them already.
    saturation_level : float, optional
        Also count the raw EIA values ``>= saturation_level`` (``stats["n_saturated"]``).
    view_block : (y0, x0, py, px, rows, cols), optional
        An exact lens block (`iimdepth.iim.decode.exact_block`): also sum, per view (pixel of the lens
        cell), over all its lenses and channels (``stats["view_sums"]``, float64 ``(py, px)``) the
        corrected output (`view_sums_of` = "output") or ``white - dark`` ("white").
    out : ndarray, optional
        A C-contiguous float32 ``(H, W, C)`` array (``(H, W)`` for a grey frame) to write into, sharing
        no memory with the inputs: a series of frames decoded into one kept buffer skips the page faults
        of a new array each time (benchmarks/bench_pipeline.py).

    Returns
    -------
    out, or ``(out, stats)`` when `saturation_level` or `view_block` is given.
    """
    from iimdepth.iim import kernels

    if constants is None:
        constants = flat_field_constants(white, dark, white_level=white_level, floor=floor)
    # the kernel reads whole rows as flat runs: C-contiguous float32 (a Capture's frames already are;
    # a row sample e[::k] is copied here, it is small)
    e, d, w = (None if a is None else np.ascontiguousarray(a, np.float32) for a in (_as3(eia), _as3(dark), _as3(white)))
    for name, a in (("dark", d), ("white", w)):
        if a is not None and (a.shape[:2] != e.shape[:2] or a.shape[2] not in (1, e.shape[2])):
            raise InputError(f"the {name} frame is {a.shape[1]}x{a.shape[0]}x{a.shape[2]} but the EIA is "
                             f"{e.shape[1]}x{e.shape[0]}x{e.shape[2]}")
    if out is None:
        out = np.empty(e.shape, np.float32)
    else:
        if isinstance(out, np.ndarray) and out.ndim == 2 and e.shape[2] == 1:
            out = out[..., None]  # a grey frame's (H, W) buffer
        check_out(out, e.shape, [a for a in (e, d, w) if a is not None])
    if view_sums_of not in ("output", "white"):
        raise InputError(f"view_sums_of must be 'output' or 'white', got {view_sums_of!r}")
    if view_sums_of == "white" and view_block is not None and w is None:
        raise InputError("view sums of the white frame need a white frame")
    if w is None:
        mode = kernels.SCALE if d is None else kernels.DARK_SCALE
        factor, min_white = constants["inv"] * gain, 0.0
    else:
        mode = kernels.FLAT if d is not None else kernels.FLAT_NO_DARK
        factor, min_white = 1.0, constants["min_white"]
    # (fastmath assumes finite numbers: no count wanted = the largest float32)
    thr = np.float32(np.finfo(np.float32).max if saturation_level is None else saturation_level)
    if view_block is None:
        block, acc_shape = np.zeros(6, np.int64), (0, 0)
    else:
        block = np.asarray(view_block, np.int64)
        y0, x0, py, px, rows, cols = (int(v) for v in block)
        if min(y0, x0) < 0 or y0 + rows * py > e.shape[0] or x0 + cols * px > e.shape[1] or min(py, px, rows, cols) < 1:
            raise InputError(f"view_block {tuple(block)} does not fit the {e.shape[1]}x{e.shape[0]} EIA")
        acc_shape = (py, px * e.shape[2])
    sum_of = kernels.SUM_OUTPUT if view_sums_of == "output" else kernels.SUM_WHITE
    dummy = np.zeros((1, 1, 1), np.float32)

    def run(r0: int, r1: int):
        acc = np.zeros(acc_shape, np.float64)
        n = kernels.correct_rows(e, dummy if d is None else d, dummy if w is None else w, out, r0, r1, mode,
                                 np.float32(factor), np.float32(min_white), np.float32(gain), bool(clip),
                                 thr, block, acc, sum_of)
        return n, acc

    parts = for_row_chunks(e.shape[0], run, workers=workers)
    if saturation_level is None and view_block is None:
        return out
    stats = {"n_saturated": int(sum(n for n, _ in parts)) if saturation_level is not None else None,
             "view_sums": None}
    if view_block is not None:
        acc = np.sum([a for _, a in parts], axis=0)
        stats["view_sums"] = acc.reshape(acc_shape[0], -1, e.shape[2]).sum(axis=2)
    return out, stats


def check_out(out, shape: tuple, inputs) -> None:
    """`out` must be a writeable C-contiguous float32 array of `shape` that shares no memory with `inputs`."""
    if not isinstance(out, np.ndarray) or out.dtype != np.float32 or out.shape != tuple(shape) \
            or not out.flags.c_contiguous or not out.flags.writeable:
        got = f"{out.dtype} {out.shape}" if isinstance(out, np.ndarray) else type(out).__name__
        raise InputError(f"out must be a writeable C-contiguous float32 array of shape {tuple(shape)}, got {got}")
    if any(np.may_share_memory(out, a) for a in inputs):  # bounds only: no exhaustive overlap search
        raise InputError("out shares memory with the capture's frames: decode into a separate buffer")


def saturation_threshold(white_level: float) -> float:
    """Raw values at or above this are saturated: the full-scale integer (``level - 0.5`` for 8/16-bit
    DN) or the full-scale value itself for float data."""
    return float(white_level) - 0.5 if white_level >= 2 else float(white_level)


def check_saturation(
    frame: np.ndarray, white_level: float, *, name: str = "capture", labels: np.ndarray | None = None,
    n_labels: int = 0, lens_fraction: float = 0.01,
) -> dict:
    """Count pixels at full scale; warn (`CaptureWarning`) when any lens has more than `lens_fraction`
    of its pixels saturated. ``labels`` (H, W) gives each pixel's lens (-1 outside lenses)."""
    sat = frame >= np.float32(saturation_threshold(white_level))
    if sat.ndim == 3:
        sat = sat.any(axis=-1)
    n_sat = int(sat.sum())
    info = {"saturated_pixels": n_sat, "saturated_lenses": 0}
    if n_sat == 0:
        return info
    if labels is not None and n_labels > 0:
        ok = labels >= 0
        per = np.bincount(labels[ok & sat], minlength=n_labels)
        tot = np.maximum(np.bincount(labels[ok], minlength=n_labels), 1)
        bad = int((per / tot > lens_fraction).sum())
        info["saturated_lenses"] = bad
        if bad:
            warnings.warn(
                f"{name}: {bad} of {n_labels} lenses have more than {lens_fraction:.0%} of their pixels at "
                f"full scale ({white_level:g}); their views are clipped (reduce the exposure)",
                CaptureWarning, stacklevel=3,
            )
    elif n_sat > lens_fraction * sat.size:
        warnings.warn(f"{name}: {n_sat} pixels at full scale ({white_level:g})", CaptureWarning, stacklevel=3)
    return info
