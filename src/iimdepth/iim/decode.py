"""Elemental image array -> orthographic views (the paper's pixel mapping), brightness balance, ROI.

Pixel (a, b) of every elemental image, taken over all lenses, forms view (v, u) = (a, b): the view
row grows with the pixel offset below the lens centre, the view column with the offset to its right,
and view pixel (y, x) is lens (row y, column x). This is the HCI order of `iimdepth.lightfield` (see
`iimdepth.iim.simulate` for why, and ``docs/frontend.md``): decoded light fields obey the package's
disparity sign, checked in ``tests/test_iim_decode.py`` by an independent pinhole ray model.

With ``n`` views per lens the views sample the lens cell at the lattice offsets
``(k - (n - 1) / 2) / n`` (k = 0 .. n-1) of one pitch: one pixel apart when the pitch is the integer
``n``. An integer-pitch, axis-aligned lattice is decoded by an exact reshape of the corrected EIA (a
strided view: no copy); any other lattice by lens-aware bilinear resampling (a sample never mixes in
pixels of a neighbouring lens).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from iimdepth.errors import InputError
from iimdepth.iim.grid import PITCH_FIT_TOLERANCE
from iimdepth.lightfield import IIM_DISPARITY_BOUND, LightField


def describe_star(interval: int, n_star: int) -> str:
    """How a decode's record says whether a star of `n_star` views fits its usable views (decode's summary
    line and ``iimdepth info`` on a decode.json print the same words)."""
    return f"star interval {interval}" if interval else f"no star of {n_star} views fits"


#: A lattice fitted on a capture without its white frame, or on a white frame, whose lens centres sit further
#: than this (px RMS) from it is warned about: the specimen, or a frame without lens structure, shaped the fit
#: (measured: docs/decisions.md).
EIA_FIT_MAX_RESIDUAL = 0.5
#: Views whose white level (relative to the centre view) is at least this are "usable" (the ROI).
ROI_THRESHOLD = 0.5



def _views_per_lens(lattice, views_per_lens) -> tuple[int, int]:
    if views_per_lens is None:
        n_u = int(math.floor(lattice.pitch_x + PITCH_FIT_TOLERANCE))
        n_v = int(math.floor(lattice.pitch_y + PITCH_FIT_TOLERANCE))
        return n_v, n_u
    if isinstance(views_per_lens, (int, np.integer)):
        n_v = n_u = int(views_per_lens)
    else:
        try:
            n_v, n_u = (int(x) for x in views_per_lens)
        except (TypeError, ValueError):
            raise InputError(f"views_per_lens must be an integer or a pair, got {views_per_lens!r}") from None
    if n_v < 1 or n_u < 1:
        raise InputError(f"views_per_lens must be positive, got {views_per_lens!r}")
    if n_u > lattice.pitch_x + 1e-3 or n_v > lattice.pitch_y + 1e-3:
        raise InputError(
            f"views_per_lens {n_v}x{n_u} exceeds the lens pitch {lattice.pitch_y:.2f}x{lattice.pitch_x:.2f} px "
            f"(at most one view per pixel)"
        )
    return n_v, n_u


def lens_labels(lattice, shape: tuple[int, int] | None = None) -> np.ndarray:
    """``(H, W)`` int32 map: ``r * cols + c`` of the lens whose cell holds each pixel, -1 elsewhere."""
    import cv2

    h, w = shape if shape is not None else lattice.image_shape
    rows, cols = lattice.n_lenses
    out = np.empty((h, w), np.int32)
    inv = np.linalg.inv(lattice.basis)
    disp = None
    if lattice.distortion:  # smooth: evaluate on a 16 px grid and interpolate
        gy, gx = np.mgrid[0:h + 16:16, 0:w + 16:16].astype(np.float64)
        ddx, ddy = lattice.displacement(gx, gy)
        disp = [cv2.resize(d.astype(np.float32), None, fx=16, fy=16, interpolation=cv2.INTER_LINEAR)[:h, :w]
                for d in (ddx, ddy)]
    xs = np.arange(w, dtype=np.float64) - lattice.offset[0]
    for y0 in range(0, h, 512):
        ys = np.arange(y0, min(h, y0 + 512), dtype=np.float64) - lattice.offset[1]
        dx = np.broadcast_to(xs[None, :], (len(ys), w))
        dy = np.broadcast_to(ys[:, None], (len(ys), w))
        if disp is not None:
            dx = dx - disp[0][y0:y0 + len(ys)]
            dy = dy - disp[1][y0:y0 + len(ys)]
        c = np.floor(inv[0, 0] * dx + inv[0, 1] * dy + 0.5).astype(np.int64)
        r = np.floor(inv[1, 0] * dx + inv[1, 1] * dy + 0.5).astype(np.int64)
        ok = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
        out[y0:y0 + len(ys)] = np.where(ok, r * cols + c, -1)
    return out


def exact_block(lattice, n_v: int, n_u: int) -> tuple[int, int, int, int, int, int] | None:
    """``(y0, x0, py, px, rows, cols)`` of the lens block when the views are an exact reshape (integer,
    axis-aligned pitch and one view per pixel of the lens cell), else None (the views are resampled)."""
    py, px = int(round(lattice.pitch_y)), int(round(lattice.pitch_x))
    if not (lattice.is_integer_aligned() and (n_v, n_u) == (py, px)):
        return None
    rows, cols = lattice.n_lenses
    x0 = int(round(lattice.offset[0] - (px - 1) / 2))
    y0 = int(round(lattice.offset[1] - (py - 1) / 2))
    return y0, x0, py, px, rows, cols


def _fast_block(img: np.ndarray, block) -> np.ndarray:
    """The exact reshape: ``(p_y, p_x, rows, cols, C)`` strided view of `img` (H, W, C)."""
    y0, x0, py, px, rows, cols = block
    blk = img[y0:y0 + rows * py, x0:x0 + cols * px]
    return blk.reshape(rows, py, cols, px, img.shape[-1]).transpose(1, 3, 0, 2, 4)


def _remap(img: np.ndarray, lattice, n_v: int, n_u: int, labels: np.ndarray, progress: bool = False,
           lens_step: int = 1) -> np.ndarray:
    """Lens-aware bilinear sampling of `img` (H, W, C) -> ``(n_v, n_u, rows, cols, C)`` float32
    (every `lens_step`-th lens along each axis): `iimdepth.iim.kernels.remap_rows`, a few lens rows per
    thread at a time (compiled: numpy needs four fancy-indexed gathers and their temporaries per view row,
    several times slower; docs/performance.md, "Non-integer pitch")."""
    from tqdm.auto import tqdm

    from iimdepth.iim import kernels
    from iimdepth.threads import for_row_chunks, thread_budget

    img = np.ascontiguousarray(img, np.float32)
    rows, cols = lattice.n_lenses
    centres = np.ascontiguousarray(lattice.centres()[::lens_step, ::lens_step], np.float64)
    target = np.ascontiguousarray((np.arange(rows)[:, None] * cols + np.arange(cols)[None, :])
                                  .astype(np.int32)[::lens_step, ::lens_step])
    du = (np.arange(n_u) - (n_u - 1) / 2) / n_u
    dv = (np.arange(n_v) - (n_v - 1) / 2) / n_v
    basis = np.ascontiguousarray(lattice.basis, np.float64)
    labels = np.ascontiguousarray(labels, np.int32)
    out = np.empty((n_v, n_u, *target.shape, img.shape[2]), np.float32)
    workers = thread_budget()
    n_rows = target.shape[0]
    step = max(workers, -(-n_rows // 16))  # lens rows per round: a progress bar that moves, threads kept busy
    with tqdm(total=n_rows, desc="decode", unit="lens row", disable=not progress, leave=False) as bar:
        for r in range(0, n_rows, step):
            e = min(n_rows, r + step)
            for_row_chunks(e - r, lambda r0, r1: kernels.remap_rows(img, labels, centres, basis, du, dv, target, out,
                                                                     r + r0, r + r1), workers=workers)
            bar.update(e - r)
    return out


def _views(img, lattice, n_v, n_u, labels_fn, progress, lens_step: int = 1):
    block = exact_block(lattice, n_v, n_u)
    if block is not None:
        return _fast_block(img, block), True
    return _remap(img, lattice, n_v, n_u, labels_fn(), progress, lens_step), False


def relative_view_levels(views: np.ndarray) -> np.ndarray:
    """``(V, U)`` mean level of each view relative to the centre view (of white-frame views, dark removed,
    or of the EIA's own views)."""
    return levels_from_sums(views.sum(axis=(2, 3, 4), dtype=np.float64))


def levels_from_sums(sums: np.ndarray) -> np.ndarray:
    """``(V, U)`` per-view sums (any common count per view) -> levels relative to the centre view."""
    vc, uc = sums.shape[0] // 2, sums.shape[1] // 2
    return sums / max(sums[vc, uc], 1e-30)


def usable_views(levels: np.ndarray, *, threshold: float = ROI_THRESHOLD) -> int:
    """The largest odd ``n`` such that the central ``n x n`` views all have ``levels >= threshold``."""
    n_v, n_u = levels.shape
    vc, uc = n_v // 2, n_u // 2
    best = 1
    for half in range(1, min(vc, uc, n_v - 1 - vc, n_u - 1 - uc) + 1):
        blk = levels[vc - half:vc + half + 1, uc - half:uc + half + 1]
        if (blk >= threshold).all():
            best = 2 * half + 1
        else:
            break
    return best


def decode(
    capture,
    *,
    lattice=None,
    views_per_lens: int | tuple[int, int] | None = None,
    pitch: float | None = None,
    flat_field: bool = True,
    normalize: str | float | None = "auto",
    roi_threshold: float = ROI_THRESHOLD,
    n_star: int = 9,
    progress: bool = False,
    out: np.ndarray | None = None,
) -> LightField:
    """Decode a capture into a `LightField` of orthographic views.

    Parameters
    ----------
    capture : iimdepth.io.capture.Capture
    lattice : Lattice, optional
        Default: estimated from the white frame (or from the EIA when there is none).
    views_per_lens : int or (n_v, n_u), optional
        Default: ``floor(pitch)`` along each axis.
    pitch : float, optional
        Pitch hint for the lattice estimation (px).
    flat_field : bool
        Divide by the dark-subtracted white frame (when there is one).
    normalize : "auto", float or None
        ``"auto"``: when the 99.9th percentile of the corrected EIA is outside [0.5, 1] (a dim
        fluorescent specimen, say), scale it to 1; a float: multiply by it; None: keep. Values are
        then clipped to [0, 1].
    roi_threshold : float
        Views whose white level is at least this fraction of the centre view's are usable
        (``meta['roi_views']``).
    n_star : int
        Views per star direction for ``meta['star_interval']`` (the largest interval that fits the ROI).
    progress : bool
        Show a progress bar while resampling.
    out : ndarray, optional
        A C-contiguous float32 ``(H, W, C)`` buffer (``(H, W)`` for a grey capture) for the corrected EIA, kept
        by the caller across the frames of a series (`iimdepth.iim.flatfield.correct`). On the exact
        path (integer pitch, one view per pixel) the returned views *are* a reshaped view of `out`:
        decoding the next frame into it overwrites them, so copy what must outlive the next call.

    Returns
    -------
    LightField
        All ``n_v x n_u`` views (float32 [0, 1]), the capture's ground truth as ``disparity`` where it
        has one (simulated captures); ``meta`` holds ``lattice`` (dict), ``views_per_lens``,
        ``exact`` (reshape path), ``view_levels`` (V x U relative white level), ``roi_views``,
        ``star_interval``, ``scale``, ``saturation``.

    Raises
    ------
    InputError
        Bad capture, no lattice, a lattice that does not fit the capture.
    """
    from iimdepth.io.capture import Capture
    from iimdepth.iim.flatfield import check_saturation, correct, flat_field_constants, saturation_threshold

    if not isinstance(capture, Capture):
        raise InputError(f"capture must be a Capture (iimdepth.io.capture), got {type(capture).__name__}")
    if isinstance(roi_threshold, bool) or not isinstance(roi_threshold, (int, float, np.number)) \
            or not 0 < roi_threshold <= 1:  # 0 or less keeps vignetted views, above 1 not even the centre
        raise InputError(f"roi_threshold must be a number in (0, 1], got {roi_threshold!r}")
    if isinstance(n_star, bool) or not isinstance(n_star, (int, np.integer)) or n_star < 3 or n_star % 2 == 0:
        raise InputError(f"n_star must be an odd integer >= 3 (views per star direction), got {n_star!r}")
    h, w = capture.shape
    source = capture.meta.get("source") or {}
    eia_name = source.get("eia") or "capture"  # messages name the files the frames came from
    white_name = f"white frame {source['white']}" if source.get("white") else "white frame"
    lattice = _fit_or_check_lattice(capture, lattice, pitch, eia_name, white_name)
    n_v, n_u = _views_per_lens(lattice, views_per_lens)
    _labels: list = []

    def labels():
        if not _labels:
            _labels.append(lens_labels(lattice, (h, w)))
        return _labels[0]

    level = capture.white_level
    sat_level = saturation_threshold(level)
    if capture.white is not None and flat_field:
        _warn_saturated_white(capture.white, sat_level, level, white_name)
    white = capture.white if flat_field else None
    try:
        consts = flat_field_constants(white, capture.dark, white_level=level)
    except InputError as exc:  # name the frames it is about
        frames = ", ".join(str(source[k]) for k in ("white", "dark") if source.get(k)) or eia_name
        raise InputError(f"{frames}: {exc}") from None
    scale = _normalisation(capture, white, consts, normalize, eia_name)
    # On the exact path the per-view levels (of the white frame when there is one, else of the EIA's
    # own views) are summed in the correction's single pass; a white frame not used for the flat field
    # is read separately (`_view_levels`).
    block = exact_block(lattice, n_v, n_u)
    fuse_levels = block is not None and (capture.white is None or white is not None)
    corr, stats = correct(capture.eia, white=white, dark=capture.dark, constants=consts, gain=scale, clip=True,
                          saturation_level=sat_level, view_block=block if fuse_levels else None,
                          view_sums_of="output" if capture.white is None else "white", out=out)
    # saturation: per lens, counted on the raw frame (the correction's pass says whether there is any)
    sat_info = {"saturated_pixels": 0, "saturated_lenses": 0}
    if stats["n_saturated"]:
        sat_info = check_saturation(capture.eia, level, name=eia_name, labels=labels(),
                                    n_labels=int(np.prod(lattice.n_lenses)))
    views, exact = _views(corr, lattice, n_v, n_u, labels, progress)
    if fuse_levels:
        levels = levels_from_sums(stats["view_sums"])
    else:
        levels = _view_levels(capture, views, lattice, n_v, n_u, labels)
    roi = usable_views(levels, threshold=roi_threshold)
    probe = LightField(np.zeros((roi, roi, 1, 1, 1), np.float32))
    star_interval = probe.max_star_interval(n_star) if roi >= n_star else 0
    meta = {
        "source": capture.meta.get("source"),
        "format": "iim-decode",
        "lattice": lattice.to_dict(),
        "views_per_lens": [n_v, n_u],
        "step_px": [lattice.pitch_y / n_v, lattice.pitch_x / n_u],
        "exact": bool(exact),
        "flat_field": bool(white is not None),
        "scale": scale,
        "view_levels": levels.astype(np.float32),
        "roi_views": int(roi),
        "star_interval": int(star_interval),
        "n_star": int(n_star),
        "saturation": sat_info,
        "disparity_bound": IIM_DISPARITY_BOUND,
    }
    for key in ("optics", "lattice_truth"):
        if key in capture.meta:
            meta[key] = capture.meta[key]
    gt = capture.disparity
    native_u = _views_per_lens(lattice, None)[1]
    if gt is not None and n_u != native_u:
        # the GT is per view step of the lens sampled at its default views (floor of the pitch): with other
        # views per lens a view step is pitch / n_u, so the same shift is native / n_u times as many steps
        gt = (gt * np.float32(native_u / n_u)).astype(np.float32)
    if gt is not None and gt.shape != views.shape[2:4]:
        # the GT has one pixel per lens: a lattice of another lens count is the likelier fault (a pitch hint
        # at a harmonic), said first
        hint = f"; was the pitch hint ({pitch:g} px) right?" if pitch is not None else ""
        raise InputError(f"{eia_name}: the decoded views are {views.shape[3]}x{views.shape[2]} px (one per lens of "
                         f"the fitted lattice, pitch {lattice.pitch:.3f} px), but the ground truth is "
                         f"{gt.shape[1]}x{gt.shape[0]}{hint}")
    return LightField(views=views, disparity=gt, meta=meta)


def _fit_or_check_lattice(capture, lattice, pitch, eia_name: str, white_name: str):
    """The `Lattice` to decode with: `lattice` (a `Lattice` or its dict) or one fitted on the white frame
    (on the EIA when there is none); `InputError` when it does not fit the capture."""
    from iimdepth.iim.grid import MIN_PITCH, Lattice, estimate_lattice

    h, w = capture.shape
    if lattice is None:
        if capture.white is not None:
            lattice = estimate_lattice(capture.white, pitch_hint=pitch, name=white_name)
            shaped_by = (white_name, "white frame", "the frame shows no lens structure of this array (flat, or "
                         "another sensor area)", "check the white frame, or decode without it")
        else:
            lattice = estimate_lattice(capture.eia, pitch_hint=pitch, trim_dark=False, name=eia_name)
            shaped_by = (eia_name, "capture itself (no white frame)", "the specimen shaped the fit", "give --white")
        if lattice.residual_px > EIA_FIT_MAX_RESIDUAL:  # white frames fit to <= 0.05 px (docs/decisions.md)
            import warnings

            from iimdepth.errors import InputWarning

            name, source, why, fix = shaped_by
            warnings.warn(f"{name}: the lens lattice fitted on the {source} leaves {lattice.residual_px:.2f} px RMS "
                          f"between the lens centres it found and the lattice (more than {EIA_FIT_MAX_RESIDUAL} px: "
                          f"{why}): views may mix neighbouring lenses; {fix}", InputWarning, stacklevel=3)
    elif isinstance(lattice, dict):
        lattice = Lattice.from_dict(lattice)
    if not isinstance(lattice, Lattice):
        raise InputError(f"lattice must be a Lattice, got {type(lattice).__name__}")
    if tuple(lattice.image_shape) not in ((0, 0), (h, w)):
        raise InputError(
            f"{eia_name}: the lattice was fitted on a {lattice.image_shape[1]}x{lattice.image_shape[0]} frame "
            f"but the capture is {w}x{h}"
        )
    if min(lattice.n_lenses) < 1:
        raise InputError("the lattice has no complete lens in the capture")
    if min(lattice.pitch_x, lattice.pitch_y) < MIN_PITCH - PITCH_FIT_TOLERANCE:
        raise InputError(f"lattice pitch {lattice.pitch_x:.2f}x{lattice.pitch_y:.2f} px is below the smallest "
                         f"supported pitch of {MIN_PITCH} px")
    return lattice


def _warn_saturated_white(white: np.ndarray, sat_level: float, level: float, white_name: str) -> None:
    """A `CaptureWarning` (attributed to `decode`'s caller) when over 0.1 % of the white frame is at full
    scale: the flat field is clipped there."""
    from iimdepth.iim.flatfield import CaptureWarning

    if float(white.max()) >= sat_level:
        n = int((white >= sat_level).sum())
        if n > 0.001 * white.size:
            import warnings

            warnings.warn(f"{white_name}: {n} pixels at full scale ({level:g}); the flat field is clipped "
                          "there", CaptureWarning, stacklevel=3)


def _normalisation(capture, white, consts, normalize, eia_name: str) -> float:
    """The gain that brings the corrected EIA to [0, 1] (see `decode`'s `normalize`), decided on a row
    sample corrected on its own; `InputError` when the capture holds no signal."""
    from iimdepth.iim.flatfield import correct, sample_rows

    scale = 1.0
    e = capture.eia
    rows = sample_rows(e.shape[0], e[0].size)
    sample = correct(e[rows], white=None if white is None else white[rows],
                     dark=None if capture.dark is None else capture.dark[rows], constants=consts, workers=1)
    p = float(np.percentile(sample, 99.9))
    if p <= 0 and float(correct(e, white=white, dark=capture.dark, constants=consts).max()) <= 0:
        # (the whole frame is read only when the row sample is black)
        below = " at or below the dark frame" if capture.dark is not None else " zero"
        raise InputError(f"{eia_name}: the capture holds no signal (every pixel is{below}); "
                         "check the exposure, the illumination and the dark frame")
    if normalize == "auto":
        if p > 0 and not (0.5 <= p <= 1.0):
            scale = 1.0 / p
    elif normalize is not None:
        if not isinstance(normalize, (int, float)) or not normalize > 0:
            raise InputError(f"normalize must be 'auto', a positive number or None, got {normalize!r}")
        scale = float(normalize)
    return scale


def _view_levels(capture, views, lattice, n_v: int, n_u: int, labels) -> np.ndarray:
    """``(V, U)`` relative white level of each view when the correction did not sum it: of the white
    frame's views (dark removed) when there is one, else of the decoded `views`."""
    if capture.white is None:
        return relative_view_levels(views)
    # the per-view white level is a mean over lenses: every 3rd lens per axis is plenty. Views and
    # their sums are linear in the frame, so the dark frame's per-view sums are subtracted from the
    # white frame's (no full-size white - dark: it was +1x the input at the peak).
    step = 3 if min(lattice.n_lenses) >= 30 else 1

    def view_sums(frame):
        v = _views(frame if frame.ndim == 3 else frame[..., None], lattice, n_v, n_u, labels, False, step)[0]
        return v.sum(axis=(2, 3, 4), dtype=np.float64)

    sums = view_sums(capture.white)
    if capture.dark is not None:
        sums -= view_sums(capture.dark)
    return levels_from_sums(sums)


def roi(lf: LightField) -> LightField:
    """Keep the usable views (``meta['roi_views']``, set by `decode`)."""
    n = int(lf.meta.get("roi_views", min(lf.grid)))
    return lf.crop_views(n) if n < min(lf.grid) else lf


#: ``--balance`` of `run` and `decode`: "auto" balances only a capture decoded without a white frame (the
#: white frame's flat field already evens the views' brightness out). One rule for both commands, so that
#: `run` on `decode`'s views gives the depth `run` gives on the capture.
BALANCE_MODES = ("auto", "on", "off")


def wants_balance(mode: str, decoded: LightField) -> bool:
    """Whether ``--balance mode`` balances the views of `decoded` (`decode`'s result)."""
    if mode not in BALANCE_MODES:
        raise InputError(f"--balance must be one of {', '.join(BALANCE_MODES)}, got {mode!r}")
    return mode == "on" or (mode == "auto" and not decoded.meta.get("flat_field"))


def balance_views(
    lf: LightField, *, mode: str = "affine", quantiles: tuple[float, float] = (0.02, 0.995), clip: bool = True
) -> LightField:
    """Match every view's brightness to the centre view (outer views are darker: vignetting).

    Each view's grey-level quantiles (50 levels in `quantiles`) are fitted to the centre view's:
    ``centre_q = gain * view_q + offset`` (``mode="affine"``, least squares) or ``centre_q = gain *
    view_q`` (``mode="gain"``, the median ratio). Histograms barely change with parallax and occlusion,
    so the fit does not depend on where the specimen sits in each view; the offset absorbs a background
    whose level depends on the view (out-of-focus fluorescence in a light-field microscope). Returns a
    new light field with ``meta['view_gains']`` and ``meta['view_offsets']`` (V x U); views are
    clipped to [0, 1].
    """
    if not isinstance(lf, LightField):
        raise InputError(f"lf must be a LightField, got {type(lf).__name__}")
    if mode not in ("affine", "gain"):
        raise InputError(f"mode must be 'affine' or 'gain', got {mode!r}")
    q0, q1 = quantiles
    if not 0 <= q0 < q1 <= 1:
        raise InputError(f"quantiles must satisfy 0 <= low < high <= 1, got {quantiles!r}")
    qs = np.linspace(q0, q1, 50)
    vc, uc = lf.centre_index
    n_v, n_u = lf.grid

    def grey(v, u):
        a = lf.views[v, u]
        return a[..., 0] if a.shape[-1] == 1 else a.mean(axis=-1)

    ref = np.quantile(grey(vc, uc), qs)
    gains = np.ones((n_v, n_u), np.float64)
    offsets = np.zeros((n_v, n_u), np.float64)
    for v in range(n_v):
        for u in range(n_u):
            if (v, u) == (vc, uc):
                continue
            qv = np.quantile(grey(v, u), qs)
            if mode == "gain":
                ok = (qv > 1e-4) & (ref > 1e-4)
                if ok.sum() >= 5:
                    gains[v, u] = float(np.median(ref[ok] / qv[ok]))
            elif np.ptp(qv) > 1e-6:
                g, o = np.polyfit(qv, ref, 1)
                if g > 0:
                    gains[v, u], offsets[v, u] = g, o
    views = lf.views * gains[:, :, None, None, None].astype(np.float32)
    views += offsets[:, :, None, None, None].astype(np.float32)
    if clip:
        np.clip(views, 0.0, 1.0, out=views)
    meta = dict(lf.meta)
    meta["view_gains"] = gains.astype(np.float32)
    meta["view_offsets"] = offsets.astype(np.float32)
    return replace(lf, views=views.astype(np.float32, copy=False), meta=meta)
