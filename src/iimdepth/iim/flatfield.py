"""Dark subtraction, flat-field correction and saturation checks of raw EIA frames."""

from __future__ import annotations

import os
import warnings

import numpy as np

from iimdepth.errors import InputError


class CaptureWarning(UserWarning):
    """A capture is usable but something in it degrades the result (saturation, a weak white frame)."""


#: Rows per chunk of the fused correction: about 1 MiB of float32 output, so the three or four ufunc
#: passes over a chunk hit the cache and the frame goes through memory once. 4028x4028x3, no white
#: frame, 2 cores: correction + scale + clip 45 ms in 2 threads, 55 ms in one (a copy into a new array:
#: 56 ms); the whole decode 92 -> 66 ms with the raw maximum taken in the same pass.
CHUNK_BYTES = 1 << 20


def thread_budget() -> int:
    """Threads a numpy/OpenCV stage may use: OpenCV's setting (the batch pool lowers it per process)."""
    try:
        import cv2

        return max(1, int(cv2.getNumThreads()))
    except ImportError:  # pragma: no cover - OpenCV is a dependency
        return max(1, os.cpu_count() or 1)


def for_row_chunks(n_rows: int, row_bytes: int, fn, *, workers: int | None = None,
                   one_per_worker: bool = False) -> list:
    """``fn(r0, r1)`` over consecutive row ranges of about `CHUNK_BYTES` each (or, with
    `one_per_worker`, one range per worker), in `workers` threads (numpy's ufuncs release the GIL); the
    results in row order."""
    workers = thread_budget() if workers is None else max(1, int(workers))
    step = -(-n_rows // workers) if one_per_worker else max(1, CHUNK_BYTES // max(1, row_bytes))
    spans = [(r, min(n_rows, r + step)) for r in range(0, n_rows, step)]
    if workers == 1 or len(spans) < 2:
        return [fn(a, b) for a, b in spans]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(min(workers, len(spans))) as ex:
        return list(ex.map(lambda ab: fn(*ab), spans))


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
    raw_max: bool = False,
    out: np.ndarray | None = None,
) -> np.ndarray | tuple[np.ndarray, float]:
    """Dark-subtract and flat-field a raw EIA into one float32 ``(H, W, C)`` array (new, or `out`).

    ``(eia - dark) / max(white - dark, floor * p99(white - dark))`` with a white frame (1 = as bright
    as the white target), ``(eia - dark) / (white_level - dark)`` without one. Pixels where the white
    frame is below `floor` of its 99th percentile (gaps between lenses) are not amplified beyond
    ``1 / floor``. Then times `gain`, and clipped to [0, 1] with `clip`.

    One fused pass: row chunks of `CHUNK_BYTES` in `workers` threads (default `thread_budget`).

    Parameters
    ----------
    eia, white, dark : ndarray (H, W) or (H, W, C), raw units
    white_level : float
        Full-scale value of the raw data (used without a white frame).
    floor : float
        Smallest white level (fraction of its 99th percentile) that divides.
    gain, clip : the normalisation `iimdepth.iim.decode.decode` applies, folded into the same pass
    constants : dict, optional
        `flat_field_constants` of these frames, when the caller has them already.
    raw_max : bool
        Also return the largest raw EIA value (for the saturation check), read in the same pass.
    out : ndarray, optional
        A C-contiguous float32 ``(H, W, C)`` array (``(H, W)`` for a grey frame) to write into, sharing
        no memory with the inputs: a series of frames decoded into one kept buffer skips the page faults
        of a new array each time (plain 4028 x 4028 x 3 decode 0.072-0.085 -> 0.052-0.056 s,
        benchmarks/bench_pipeline.py).
    """
    if constants is None:
        constants = flat_field_constants(white, dark, white_level=white_level, floor=floor)
    e, d, w = _as3(eia), _as3(dark), _as3(white)
    if out is None:
        out = np.empty(e.shape, np.float32)
    else:
        if isinstance(out, np.ndarray) and out.ndim == 2 and e.shape[2] == 1:
            out = out[..., None]  # a grey frame's (H, W) buffer
        check_out(out, e.shape, [a for a in (e, d, w) if a is not None])
    if w is None:
        factor = np.float32(constants["inv"] * gain)
    else:
        min_white, g = np.float32(constants["min_white"]), np.float32(gain)

    def run(r0: int, r1: int) -> float | None:
        o = out[r0:r1]
        top = float(e[r0:r1].max()) if raw_max else None  # while the chunk is in the cache
        if w is None:
            if d is not None:
                np.subtract(e[r0:r1], d[r0:r1], out=o)
                o *= factor
            else:
                np.multiply(e[r0:r1], factor, out=o, casting="unsafe")
        else:
            if d is not None:
                np.subtract(e[r0:r1], d[r0:r1], out=o)
                den = np.subtract(w[r0:r1], d[r0:r1], dtype=np.float32)
            else:
                o[...] = e[r0:r1]
                den = w[r0:r1].astype(np.float32)
            np.maximum(den, min_white, out=den)
            np.divide(o, den, out=o)
            if gain != 1.0:
                o *= g
        if clip:
            np.clip(o, 0.0, 1.0, out=o)
        return top

    tops = for_row_chunks(e.shape[0], out[0].nbytes, run, workers=workers)
    return (out, max(tops)) if raw_max else out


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
