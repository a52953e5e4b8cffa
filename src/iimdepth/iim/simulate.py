"""Forward model of the integral-imaging microscope: a light field -> an elemental image array (EIA).

The exact inverse of `iimdepth.iim.decode.decode` (pixel mapping): lens (r, c) of the lattice records
spatial pixel (y=r, x=c) of every view, and the pixel at normalised offset ``(dv, du)`` from the lens
centre (lattice units, each in [-1/2, 1/2)) records view::

    v = dv * V + (V - 1) / 2,     u = du * U + (U - 1) / 2

(bilinear between views when that is not an integer). The view index therefore grows in the same
direction as the pixel offset under the lens. Why that is the HCI order: a lens maps ray directions to
positions behind it, so a pixel right of the lens centre receives the rays that travel towards +x,
i.e. light from the scene's left heading to an observer on the right; such a view is the one an
HCI camera displaced to the right (larger u) records. The image inside each lens is inverted (the
pixel offsets are mirrored relative to the *viewing* direction), the camera position is not.
`tests/test_iim_decode.py` checks this with an independent pinhole ray model.

The optics and the sensor add: the lens image (`aperture`: the objective's pupil imaged by each lens,
a disc with a soft edge that leaves the outer views dark, as on real captures), per-lens vignetting
(falls off to ``1 - vignetting`` at the cell corners), the lens's blur on the sensor (`psf_sigma`: a
Gaussian PSF, which mixes neighbouring pixels under a lens, i.e. neighbouring views: a symmetric
defocus blur of about ``|d| * psf_sigma`` px in every view that leaves the centre view's disparity
unchanged), field vignetting (``1 - field_vignetting`` at the sensor corners), a dark offset, Poisson
shot noise and Gaussian read noise, and 8- or 16-bit quantisation. The white frame is the same model
applied to a uniform light field of radiance 1 (an average of `white_frames` exposures, at
`white_exposure`), times a flat-field residual (`flat_residual`: a smooth gain field and a per-lens gain
that the specimen exposure does not share, as when the radiometry slide is imaged on another day); the
dark frame is the bias (an average of `white_frames` read-noise frames).
"""

from __future__ import annotations

import math

import numpy as np

from iimdepth.errors import InputError
from iimdepth.lightfield import LightField


def _pair(x, name: str) -> tuple[float, float]:
    if isinstance(x, (int, float, np.integer, np.floating)):
        return float(x), float(x)
    try:
        a, b = x
        return float(a), float(b)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number or a pair of numbers, got {x!r}") from None


def simulate_capture(
    lf: LightField,
    *,
    pitch: float | tuple[float, float] | None = None,
    rotation_deg: float = 0.0,
    offset: tuple[float, float] = (0.0, 0.0),
    margin: int = 2,
    vignetting: float = 0.3,
    field_vignetting: float = 0.2,
    exposure: float = 0.8,
    dark_level: float = 0.02,
    shot_noise: float | None = 20000.0,
    read_noise: float = 3.0,
    white_frames: int = 16,
    bits: int = 16,
    supersample: int = 1,
    aperture: float | None = None,
    aperture_edge: float = 0.04,
    psf_sigma: float = 0.0,
    flat_residual: float = 0.0,
    white_exposure: float | None = None,
    seed: int = 0,
) -> "Capture":
    """Render the EIA, white and dark frames of a light field seen through a lens lattice.

    Parameters
    ----------
    lf : LightField
        ``(V, U, H, W, C)``: V x U views per lens, H x W lenses.
    pitch : float or (pitch_x, pitch_y), optional
        Lens pitch in px; default ``(U, V)`` (one pixel per view: integer pitch).
    rotation_deg : float
        Lattice rotation (lens rows turned from +x towards +y).
    offset : (x, y)
        Shift of the whole lattice in px (sub-pixel values give a non-aligned lattice).
    margin : int
        Pixels of sensor beyond the lattice on each side.
    vignetting, field_vignetting : float in [0, 1)
        Relative loss at the lens-cell corners and at the sensor corners.
    exposure : float
        Fraction of full scale that radiance 1 reaches (before vignetting).
    dark_level : float
        Dark offset as a fraction of full scale.
    shot_noise : float or None
        Full-well capacity in electrons at full scale (Poisson noise); None or 0: no shot noise.
    read_noise : float
        Read noise, electrons RMS (only when `shot_noise` is set; otherwise a fraction 1e-4 of full
        scale per electron).
    white_frames : int
        Exposures averaged into the white and dark frames (their noise is lower by its square root).
    bits : {8, 16}
        Quantisation of the sensor.
    supersample : int
        Sub-pixel samples per axis (pixels on a lens border integrate both lenses).
    aperture : float, optional
        Radius of each lens's image (the objective's pupil) in units of half the pitch: 1 touches the
        cell's sides, ``sqrt(2)`` covers its corners. Views outside it receive no light, so about
        ``aperture * n / sqrt(2)`` of the ``n`` views per axis stay usable
        (`iimdepth.iim.decode.usable_views`). None: the whole cell.
    aperture_edge : float
        Width of the lens image's edge in pitches (a linear ramp centred on the radius; real lens images
        have soft edges: about 0.15 on antleg).
    psf_sigma : float
        Standard deviation in px of the lens's Gaussian blur on the sensor (EIA and white frame).
    flat_residual : float
        Relative RMS gain of the white frame that the EIA does not share: half a smooth field over the
        sensor, half a gain per lens (independent of the noise seed's stream). 0: the white frame
        matches exactly.
    white_exposure : float, optional
        Exposure of the white frame (default: `exposure`); a dim specimen is exposed lower than the bright
        radiometry slide.
    seed : int
        Noise seed (deterministic).

    Returns
    -------
    Capture
        eia, white and dark in raw units (0..2**bits-1), ``meta['lattice']`` the true lattice.
    """
    from iimdepth.io.capture import Capture
    from iimdepth.iim.grid import Lattice

    if not isinstance(lf, LightField):
        raise InputError(f"lf must be a LightField, got {type(lf).__name__}")
    if bits not in (8, 16):
        raise InputError(f"bits must be 8 or 16, got {bits!r}")
    n_v, n_u, n_r, n_c, n_ch = lf.views.shape
    px, py = _pair(pitch if pitch is not None else (n_u, n_v), "pitch")
    if px < 3 or py < 3:
        raise InputError(f"pitch must be at least 3 px, got {px}x{py}")
    ox, oy = _pair(offset, "offset")
    white_exposure = exposure if white_exposure is None else white_exposure
    _check_sensor(vignetting, field_vignetting, exposure, supersample)
    _check_optics(aperture, aperture_edge, psf_sigma, flat_residual, white_exposure)
    basis, origin, (h, w) = _place_lattice(px, py, rotation_deg, (ox, oy), margin, n_r, n_c)
    full = float(2**bits - 1)
    rng = np.random.default_rng(seed)

    inv = np.linalg.inv(basis)
    lens_image = None if aperture is None else (aperture, aperture_edge)
    radiance, lens_gain = _integrate_lenses(lf.views, inv, origin, (h, w), vignetting, int(supersample), lens_image)
    if psf_sigma > 0:  # the lens's blur on the sensor: the lens images (and the white frame's) alike
        radiance, lens_gain = _blur(radiance, psf_sigma), _blur(lens_gain, psf_sigma)
    field = _field_vignetting((h, w), field_vignetting)
    gain = lens_gain * field  # white frame: vignetting only
    if flat_residual > 0:
        gain = gain * _flat_residual(inv, origin, (h, w), (n_r, n_c), flat_residual, seed)

    def expose(signal_fs: np.ndarray, frames: int) -> np.ndarray:
        return _expose(signal_fs, frames, rng, full=full, shot_noise=shot_noise, read_noise=read_noise,
                       dark_level=dark_level)

    eia = expose(exposure * radiance * field[..., None], 1)  # radiance already holds the lens vignetting
    white = expose(white_exposure * np.broadcast_to(gain[..., None], (h, w, n_ch)).astype(np.float32), white_frames)
    dark = expose(np.zeros((h, w, n_ch), np.float32), white_frames)
    if n_ch == 1:
        eia, white, dark = eia[..., 0], white[..., 0], dark[..., 0]
    lattice = Lattice(pitch_x=px, pitch_y=py, rotation_deg=rotation_deg, offset=(origin[0], origin[1]),
                      n_lenses=(n_r, n_c), image_shape=(h, w))
    meta = {
        "simulated": True,
        "bits": bits,
        "white_level": full,
        "lattice": lattice.to_dict(),
        "views": [n_v, n_u],
        "sensor": {"exposure": exposure, "white_exposure": white_exposure, "dark_level": dark_level,
                   "shot_noise": shot_noise, "read_noise": read_noise, "vignetting": vignetting,
                   "field_vignetting": field_vignetting, "aperture": aperture, "aperture_edge": aperture_edge, "psf_sigma": psf_sigma,
                   "flat_residual": flat_residual, "supersample": int(supersample), "seed": seed},
    }
    if lf.disparity is not None:
        meta["disparity_range"] = [float(lf.disparity.min()), float(lf.disparity.max())]
    return Capture(eia=eia, white=white, dark=dark, meta=meta)


def _check_sensor(vignetting, field_vignetting, exposure, supersample) -> None:
    """`InputError` for sensor options outside their ranges."""
    for name, val in (("vignetting", vignetting), ("field_vignetting", field_vignetting)):
        if not 0 <= val < 1:
            raise InputError(f"{name} must be in [0, 1), got {val}")
    if not 0 < exposure <= 1:
        raise InputError(f"exposure must be in (0, 1], got {exposure}")
    if supersample < 1 or int(supersample) != supersample:
        raise InputError(f"supersample must be a positive integer, got {supersample}")


def _check_optics(aperture, aperture_edge, psf_sigma, flat_residual, white_exposure) -> None:
    """`InputError` for lens and white-frame options outside their ranges."""
    if aperture is not None and not 0.2 <= aperture <= 1.5:
        raise InputError(f"aperture must be in [0.2, 1.5] (half pitches) or None, got {aperture}")
    if not 0 < aperture_edge <= 0.5:
        raise InputError(f"aperture_edge must be in (0, 0.5] pitches, got {aperture_edge}")
    if not 0 <= psf_sigma <= 5:
        raise InputError(f"psf_sigma must be in [0, 5] px, got {psf_sigma}")
    if not 0 <= flat_residual < 0.5:
        raise InputError(f"flat_residual must be in [0, 0.5), got {flat_residual}")
    if not 0 < white_exposure <= 1:
        raise InputError(f"white_exposure must be in (0, 1], got {white_exposure}")


def _blur(a: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur of an (h, w) or (h, w, C) float32 image, per channel (edges reflected)."""
    import cv2

    k = 2 * int(math.ceil(3 * sigma)) + 1
    out = cv2.GaussianBlur(np.ascontiguousarray(a, np.float32), (k, k), sigma, borderType=cv2.BORDER_REFLECT)
    return out.reshape(a.shape)


def _flat_residual(inv, origin, shape, n_lenses, amplitude, seed) -> np.ndarray:
    """``(h, w)`` float32 gain ``1 + r``: r has RMS `amplitude`, half from a smooth field (a 4 x 4 grid of
    random values, bicubic), half from a random gain per lens; its own random stream (`seed`)."""
    import cv2

    h, w = shape
    n_r, n_c = n_lenses
    rng = np.random.default_rng([int(seed), 0xF1A7])
    smooth = cv2.resize(rng.standard_normal((4, 4)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    smooth /= max(float(smooth.std()), 1e-6)
    per_lens = rng.standard_normal(n_r * n_c).astype(np.float32)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    _, _, c, r = _lens_of(inv, xx - origin[0], yy - origin[1])
    lens = np.clip(r.astype(np.int64), 0, n_r - 1) * n_c + np.clip(c.astype(np.int64), 0, n_c - 1)
    part = np.float32(amplitude / math.sqrt(2.0))
    return (1.0 + part * smooth + part * per_lens[lens].reshape(h, w)).astype(np.float32)


def _lens_of(inv, dx, dy):
    """``(cf, rf, c, r)`` (flat float64): the lattice coordinates of the sensor points ``(dx, dy)`` px
    from lens (0, 0) and the column and row of the lens holding each (unclipped)."""
    cf = (inv[0, 0] * dx + inv[0, 1] * dy).ravel()
    rf = (inv[1, 0] * dx + inv[1, 1] * dy).ravel()
    return cf, rf, np.floor(cf + 0.5), np.floor(rf + 0.5)


def _place_lattice(px, py, rotation_deg, offset, margin, n_r, n_c):
    """``(basis, origin, (h, w))``: the lattice basis (columns: lens steps in px), the centre of lens
    (0, 0) and the sensor size, so that the bounding box of all cell corners starts `margin` px in."""
    ox, oy = offset
    t = math.radians(rotation_deg)
    basis = np.array([[px * math.cos(t), -py * math.sin(t)], [px * math.sin(t), py * math.cos(t)]])
    cr = np.array([[-0.5, -0.5], [n_c - 0.5, -0.5], [-0.5, n_r - 0.5], [n_c - 0.5, n_r - 0.5]])
    corners = cr @ basis.T  # (x, y) relative to lens (0, 0)
    lo = corners.min(axis=0)
    hi = corners.max(axis=0)
    origin = np.array([margin - 0.5 - lo[0] + ox, margin - 0.5 - lo[1] + oy])
    w = int(math.ceil(hi[0] - lo[0] + 2 * margin + max(ox, 0.0)))
    h = int(math.ceil(hi[1] - lo[1] + 2 * margin + max(oy, 0.0)))
    return basis, origin, (h, w)


def _integrate_lenses(views, inv, origin, shape, vignetting, s, lens_image=None):
    """``(radiance (h, w, C), lens_gain (h, w))``: every sensor pixel's view sample (bilinear between
    views) times the lens vignetting (and the lens image, ``(aperture, edge)``), and that gain alone,
    averaged over ``s x s`` sub-samples; processed in chunks of rows of about 1 M pixels."""
    n_v, n_u, n_r, n_c, n_ch = views.shape
    h, w = shape
    # flat (V*U*R*C, C) table: one np.take per bilinear corner is much faster than 4-D fancy indexing
    flat = np.ascontiguousarray(views, np.float32).reshape(n_v * n_u * n_r * n_c, n_ch)
    radiance = np.zeros((h, w, n_ch), np.float32)
    lens_gain = np.zeros((h, w), np.float32)
    sub = (np.arange(s) + 0.5) / s - 0.5
    xs = np.arange(w, dtype=np.float64)
    rows_per_chunk = max(1, 1_000_000 // max(w, 1))
    for y0 in range(0, h, rows_per_chunk):
        ys = np.arange(y0, min(h, y0 + rows_per_chunk), dtype=np.float64)
        acc = np.zeros((len(ys) * w, n_ch), np.float32)
        gacc = np.zeros(len(ys) * w, np.float32)
        for sy in sub:
            for sx in sub:
                val, g = _sample_views(flat, views.shape, inv, (ys + sy - origin[1])[:, None],
                                       (xs + sx - origin[0])[None, :], vignetting, lens_image)
                acc += val * g[:, None]
                gacc += g
        sl = slice(y0, y0 + len(ys))
        radiance[sl] = (acc / (s * s)).reshape(len(ys), w, n_ch)
        lens_gain[sl] = (gacc / (s * s)).reshape(len(ys), w)
    return radiance, lens_gain


def _sample_views(flat, shape, inv, dy, dx, vignetting, lens_image=None):
    """``(value (N, C), gain (N,))`` at the sensor points ``(dx, dy)`` px from lens (0, 0): the lens
    holding each point, the view its offset under the lens selects (bilinear between views), and the
    lens vignetting times the lens image's disc (`lens_image`: ``(aperture, edge)``; 0 outside the
    lattice)."""
    n_v, n_u, n_r, n_c, _ = shape
    plane = n_r * n_c
    cf, rf, c, r = _lens_of(inv, dx, dy)
    du = (cf - c).astype(np.float32)
    dv = (rf - r).astype(np.float32)
    c = c.astype(np.int64)
    r = r.astype(np.int64)
    inside = (c >= 0) & (c < n_c) & (r >= 0) & (r < n_r)
    base = np.clip(r, 0, n_r - 1) * n_c + np.clip(c, 0, n_c - 1)
    uu = np.clip(du * n_u + (n_u - 1) / 2, 0, n_u - 1)
    vv = np.clip(dv * n_v + (n_v - 1) / 2, 0, n_v - 1)
    u0 = np.minimum(uu.astype(np.int64), max(n_u - 2, 0))
    v0 = np.minimum(vv.astype(np.int64), max(n_v - 2, 0))
    fu = (uu - u0)[:, None]
    fv = (vv - v0)[:, None]
    u1 = np.minimum(u0 + 1, n_u - 1)
    v1 = np.minimum(v0 + 1, n_v - 1)

    def at(v, u):
        return np.take(flat, (v * n_u + u) * plane + base, axis=0)

    val = (1 - fv) * ((1 - fu) * at(v0, u0) + fu * at(v0, u1)) + fv * ((1 - fu) * at(v1, u0) + fu * at(v1, u1))
    g = (1.0 - vignetting * 2.0 * (du**2 + dv**2)) * inside
    if lens_image is not None:  # the disc of radius aperture / 2 pitches, a linear edge `edge` pitches wide
        aperture, edge = lens_image
        rho = np.sqrt(du**2 + dv**2)
        g = g * np.clip((0.5 * aperture - rho) / edge + 0.5, 0.0, 1.0)
    return val, g


def _field_vignetting(shape, field_vignetting) -> np.ndarray:
    """``(h, w)`` float32 gain: 1 at the sensor centre, ``1 - field_vignetting`` at its corners."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    rr = ((xx - (w - 1) / 2) ** 2 + (yy - (h - 1) / 2) ** 2) / (((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)
    return (1.0 - field_vignetting * rr).astype(np.float32)


def _expose(signal_fs: np.ndarray, frames: int, rng, *, full, shot_noise, read_noise, dark_level) -> np.ndarray:
    """Signal in fractions of full scale -> raw DN with noise and dark offset, averaged over `frames`."""
    if shot_noise:
        lam = np.maximum(signal_fs * (float(shot_noise) * frames), 0.0)
        # Poisson where few electrons; above 400 its normal limit (indistinguishable, 10x faster)
        noisy = lam + np.sqrt(lam) * rng.standard_normal(lam.shape, dtype=np.float32)
        few = (lam > 0) & (lam <= 400.0)
        if few.any():
            noisy[few] = rng.poisson(lam[few])
        noisy[lam == 0] = 0.0
        noisy = noisy / frames + rng.standard_normal(lam.shape, dtype=np.float32) * (read_noise / math.sqrt(frames))
        dn = noisy * (full / float(shot_noise))
    else:
        dn = signal_fs * full + rng.standard_normal(signal_fs.shape, dtype=np.float32) * (
            read_noise * 1e-4 * full / math.sqrt(frames))
    dn = dn + dark_level * full
    return np.clip(np.rint(dn), 0, full).astype(np.float32)
