"""Dark subtraction, flat-field correction and saturation checks of raw EIA frames."""

from __future__ import annotations

import warnings

import numpy as np

from iimdepth.errors import InputError


class CaptureWarning(UserWarning):
    """A capture is usable but something in it degrades the result (saturation, a weak white frame)."""


def correct(
    eia: np.ndarray,
    *,
    white: np.ndarray | None = None,
    dark: np.ndarray | None = None,
    white_level: float = 1.0,
    floor: float = 0.05,
) -> np.ndarray:
    """Dark-subtract and flat-field a raw EIA into one new float32 ``(H, W, C)`` array.

    ``(eia - dark) / max(white - dark, floor * p99(white - dark))`` with a white frame (1 = as bright
    as the white target), ``(eia - dark) / (white_level - dark)`` without one. Pixels where the white
    frame is below `floor` of its 99th percentile (gaps between lenses) are not amplified beyond
    ``1 / floor``.

    Parameters
    ----------
    eia, white, dark : ndarray (H, W) or (H, W, C), raw units
    white_level : float
        Full-scale value of the raw data (used without a white frame).
    floor : float
        Smallest white level (fraction of its 99th percentile) that divides.
    """
    if not 0 < floor < 1:
        raise InputError(f"floor must be in (0, 1), got {floor}")
    e = eia if eia.ndim == 3 else eia[..., None]
    out = np.empty(e.shape, np.float32)
    d = None if dark is None else (dark if dark.ndim == 3 else dark[..., None])
    if white is None:
        # (eia - dark) * (1 / (white_level - dark level)): one pass less than subtract, then scale
        scale = float(white_level) - (float(np.median(d)) if d is not None else 0.0)
        if scale <= 0:
            raise InputError(f"white_level {white_level} is not above the dark level")
        if d is not None:
            np.subtract(e, d, out=out)
            out *= np.float32(1.0 / scale)
        else:
            np.multiply(e, np.float32(1.0 / scale), out=out, casting="unsafe")
        return out
    if d is not None:
        np.subtract(e, d, out=out)
    else:
        out[...] = e
    if white is not None:
        wv = white if white.ndim == 3 else white[..., None]
        den = np.subtract(wv, d, dtype=np.float32) if d is not None else wv.astype(np.float32, copy=True)
        # percentile on a subsample: exact enough and fast for large frames
        step = max(1, den.size // 1_000_000)
        ref = float(np.percentile(den.reshape(-1)[::step], 99))
        if ref <= 0:
            raise InputError("the white frame is not brighter than the dark frame: cannot flat-field")
        np.maximum(den, np.float32(floor * ref), out=den)
        np.divide(out, den, out=out)
        del den
    return out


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
