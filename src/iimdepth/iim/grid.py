"""The microlens lattice: a square (or rectangular) grid of lens centres, and its estimation.

Coordinates are pixel coordinates ``(x, y)``: x = column, y = row, the centre of pixel ``[row, col]`` is at
``(col, row)``. The centre of lens (row ``r``, column ``c``) is::

    centre(r, c) = offset + c * a_col + r * a_row
    a_col = pitch_x * (cos t, sin t)                 # the step to the next lens of the same row
    a_row = pitch_y * (-sin(t + s), cos(t + s))      # the step to the next lens of the same column

with ``t = rotation_deg`` and ``s = skew_deg`` (0 for a square lattice). A positive rotation turns the
lens rows from +x towards +y, i.e. clockwise as the image is displayed (rows run down).
``offset`` is the centre of lens (0, 0), the top-left lens that lies completely on the sensor; lenses
cut by the sensor edge are not counted in ``n_lenses = (rows, cols)``.

Estimation (`estimate_lattice`) works on a white (radiometry) frame or on the capture itself:

1. the power spectrum, whitened by its median in rings of equal frequency, shows the lattice as peaks;
   the two shortest independent peak vectors are the reciprocal basis (90 deg apart for a square lattice,
   60 deg for a hexagonal one, which is reported as unsupported);
2. each reciprocal vector is refined to a small fraction of a frequency bin from the phase of its Fourier
   component in tiles of about 8x8 lenses (the phase grows linearly across the image when the frequency
   is slightly wrong);
3. the global phase of the two components gives the lens centres modulo one pitch and, of the four
   centre/corner candidates that the phase allows, the brightest one is taken as the lens centre;
4. the tile phases left after the fit give the residual (lens-centre displacement, px RMS).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from iimdepth.errors import InputError, finite_number

#: The smallest lens pitch (px) that the decoder accepts.
MIN_PITCH = 3.0
#: How far below an integer a *fitted* pitch may land and still count as it: the smallest pitch accepted is
#: `MIN_PITCH` minus this, and the decoder's default view count is ``floor(pitch + this)`` (exact lattices
#: fit a little below their pitch: docs/decisions.md; a view 0.01 px wider than the lens pitch is harmless).
PITCH_FIT_TOLERANCE = 0.01
#: A regular-lattice residual (px RMS) above which a smooth distortion of the lens centres is fitted.
DISTORTION_MIN_PX = 0.1


@dataclass(frozen=True)
class Lattice:
    """A fitted lens lattice (see the module docstring for the geometry).

    Parameters
    ----------
    pitch_x, pitch_y : float
        Lens spacing along the lens rows and columns, px.
    rotation_deg : float
        Angle of the lens rows from the image x axis (clockwise as displayed), degrees.
    offset : (float, float)
        ``(x, y)`` of the centre of lens (0, 0), the top-left lens lying completely on the sensor.
    n_lenses : (int, int)
        ``(rows, cols)`` of complete lenses.
    residual_px : float
        RMS displacement (px) of the local lattice (tiles of about 8x8 lenses) from the global fit.
    skew_deg : float
        Deviation of the lens columns from perpendicular to the rows (0 for a square lattice).
    image_shape : (int, int)
        ``(H, W)`` of the frame the lattice belongs to.
    contrast : float
        Coherence of the lattice signal over the tiles, 0..1 (1 = one perfect lattice everywhere).
    distortion : dict
        Optional smooth displacement of the lens centres from the regular lattice (a relay lens's
        distortion): ``{"degree", "centre": [x, y], "scale", "cx": [...], "cy": [...]}``, polynomial
        coefficients of the x and y displacement (px) in ``((x, y) - centre) / scale``. Empty: none.
    """

    pitch_x: float
    pitch_y: float
    rotation_deg: float = 0.0
    offset: tuple[float, float] = (0.0, 0.0)
    n_lenses: tuple[int, int] = (0, 0)
    residual_px: float = 0.0
    skew_deg: float = 0.0
    image_shape: tuple[int, int] = (0, 0)
    contrast: float = 1.0
    distortion: dict = field(default_factory=dict, compare=False)
    extra: dict = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        for name in ("pitch_x", "pitch_y"):
            p = getattr(self, name)
            if not (isinstance(p, (int, float, np.floating)) and math.isfinite(p) and p > 0):
                raise InputError(f"lattice {name} must be a positive number, got {p!r}")
        object.__setattr__(self, "pitch_x", float(self.pitch_x))
        object.__setattr__(self, "pitch_y", float(self.pitch_y))
        object.__setattr__(self, "rotation_deg", float(self.rotation_deg))
        object.__setattr__(self, "skew_deg", float(self.skew_deg))
        object.__setattr__(self, "offset", (float(self.offset[0]), float(self.offset[1])))
        object.__setattr__(self, "n_lenses", (int(self.n_lenses[0]), int(self.n_lenses[1])))
        object.__setattr__(self, "image_shape", (int(self.image_shape[0]), int(self.image_shape[1])))

    # -- geometry ------------------------------------------------------------------------------------
    @property
    def pitch(self) -> float:
        """The mean pitch, px."""
        return 0.5 * (self.pitch_x + self.pitch_y)

    @property
    def basis(self) -> np.ndarray:
        """2x2 matrix whose columns are ``a_col`` and ``a_row`` (x, y components)."""
        t = math.radians(self.rotation_deg)
        s = math.radians(self.rotation_deg + self.skew_deg)
        return np.array(
            [[self.pitch_x * math.cos(t), -self.pitch_y * math.sin(s)],
             [self.pitch_x * math.sin(t), self.pitch_y * math.cos(s)]]
        )

    def centres(self) -> np.ndarray:
        """``(rows, cols, 2)`` array of lens centres ``(x, y)`` (with the distortion, if any)."""
        rows, cols = self.n_lenses
        r, c = np.mgrid[0:rows, 0:cols].astype(np.float64)
        a = self.basis
        x = self.offset[0] + c * a[0, 0] + r * a[0, 1]
        y = self.offset[1] + c * a[1, 0] + r * a[1, 1]
        if self.distortion:
            dx, dy = self.displacement(x, y)
            x, y = x + dx, y + dy
        return np.stack([x, y], axis=-1)

    def displacement(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """The distortion's ``(dx, dy)`` displacement (px) of lens centres near ``(x, y)``."""
        x = np.asarray(x, np.float64)
        y = np.asarray(y, np.float64)
        if not self.distortion:
            return np.zeros_like(x), np.zeros_like(y)
        d = self.distortion
        terms = _poly_terms((x - d["centre"][0]) / d["scale"], (y - d["centre"][1]) / d["scale"], int(d["degree"]))
        dx = sum(cf * t for cf, t in zip(d["cx"], terms))
        dy = sum(cf * t for cf, t in zip(d["cy"], terms))
        return dx, dy

    def is_integer_aligned(self, tol: float = 0.02) -> bool:
        """True when every lens cell is an exact block of whole pixels (exact reshape decoding)."""
        if self.distortion:
            return False
        px, py = self.pitch_x, self.pitch_y
        if abs(px - round(px)) > tol / 4 or abs(py - round(py)) > tol / 4:
            return False
        rows, cols = self.n_lenses
        span = max(rows * py, cols * px, 1.0)
        if abs(math.radians(self.rotation_deg)) * span > tol or abs(math.radians(self.skew_deg)) * span > tol:
            return False
        # cell start = centre - (p - 1) / 2 must be a whole pixel, and the total drift small
        for o, p, n in ((self.offset[0], px, cols), (self.offset[1], py, rows)):
            start = o - (round(p) - 1) / 2
            if abs(start - round(start)) > tol or abs(p - round(p)) * n > tol:
                return False
        return True

    # -- serialisation -------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        d = asdict(self)
        d["offset"] = list(self.offset)
        d["n_lenses"] = list(self.n_lenses)
        d["image_shape"] = list(self.image_shape)
        d["lattice_type"] = "square"
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Lattice":
        keys = ("pitch_x", "pitch_y", "rotation_deg", "offset", "n_lenses", "residual_px", "skew_deg",
                "image_shape", "contrast", "distortion", "extra")
        if not isinstance(d, dict):
            raise InputError(f"lattice description must be an object of fields, got {type(d).__name__}")
        missing = [k for k in ("pitch_x", "pitch_y") if k not in d]
        if missing:
            raise InputError(f"lattice description lacks {', '.join(missing)}")
        _check_description(d)
        return cls(**{k: d[k] for k in keys if k in d})

    def save(self, path: str | os.PathLike) -> Path:
        from iimdepth.io.atomic import write_text_atomic

        return write_text_atomic(path, json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Lattice":
        p = Path(path)
        if not p.is_file():
            raise InputError(f"{p}: no such lattice file")
        try:
            return cls.from_dict(json.loads(p.read_text(encoding="utf-8")))
        except (OSError, ValueError, TypeError, AttributeError, RecursionError) as exc:  # ValueError: bad JSON or not UTF-8
            raise InputError(f"{p}: not a lattice JSON file ({type(exc).__name__}: {exc})") from None


#: The highest degree of a lattice's distortion polynomial that a description may give (fits use 3).
MAX_DISTORTION_DEGREE = 8


def _check_description(d: dict) -> None:
    """`InputError` for a field of a lattice description (a lattice.json) that no fit writes: a number that is
    not finite, lens counts or an image size that are not whole numbers >= 0 (or more lenses than the image
    holds), a distortion that is not the polynomial `Lattice.displacement` evaluates. Such values were
    tracebacks (OverflowError, KeyError) or hangs (a distortion of degree 1e20) where the lattice was used."""

    def number(v) -> bool:  # numpy scalars too: `Lattice.to_dict` of a fit holds them
        return finite_number(v) or (isinstance(v, (np.integer, np.floating)) and bool(np.isfinite(v)))

    def numbers(v, n: int | None = None) -> bool:
        return isinstance(v, (list, tuple)) and (n is None or len(v) == n) and all(number(x) for x in v)

    def bad(key: str, what: str) -> InputError:
        return InputError(f"lattice description: {key} must be {what}, got {d[key]!r:.80}")

    for key in ("pitch_x", "pitch_y", "rotation_deg", "residual_px", "skew_deg", "contrast"):
        if key in d and not number(d[key]):
            raise bad(key, "a finite number")
    if d.get("residual_px", 0) < 0:
        raise bad("residual_px", "a number >= 0")
    if "offset" in d and not numbers(d["offset"], 2):
        raise bad("offset", "two finite numbers [x, y]")
    for key in ("n_lenses", "image_shape"):
        v = d.get(key, (0, 0))
        if not (isinstance(v, (list, tuple)) and len(v) == 2
                and all(isinstance(x, (int, np.integer)) and not isinstance(x, bool) and x >= 0 for x in v)):
            raise bad(key, "two whole numbers >= 0 [rows, columns]")
    (rows, cols), (h, w) = d.get("n_lenses", (0, 0)), d.get("image_shape", (0, 0))
    pitch = min(d["pitch_x"], d["pitch_y"])
    if (h or w) and pitch > 0 and max(rows, cols) > math.hypot(h, w) / pitch + 1:
        raise bad("n_lenses", f"lenses that fit the {w}x{h} px image at a pitch of {pitch:.4g} px")
    for key in ("distortion", "extra"):
        if not isinstance(d.get(key, {}), dict):
            raise bad(key, "an object")
    dist = d.get("distortion") or {}
    if dist:
        deg = dist.get("degree")
        terms = (deg + 1) * (deg + 2) // 2 if isinstance(deg, int) and not isinstance(deg, bool) else -1
        if not (0 <= terms and 0 <= deg <= MAX_DISTORTION_DEGREE and numbers(dist.get("centre"), 2)
                and number(dist.get("scale")) and dist["scale"] > 0
                and numbers(dist.get("cx"), terms) and numbers(dist.get("cy"), terms)):
            raise bad("distortion", f"{{}} or {{degree: 0..{MAX_DISTORTION_DEGREE}, centre: [x, y], scale > 0, cx, cy: "
                                    f"(degree + 1)(degree + 2)/2 coefficients each}}")


def _poly_terms(u: np.ndarray, v: np.ndarray, degree: int) -> list[np.ndarray]:
    """Monomials ``u**i * v**j`` with ``i + j <= degree`` in a fixed order."""
    return [u**i * v**j for n in range(degree + 1) for i in range(n, -1, -1) for j in [n - i]]


def _fit_distortion(points: np.ndarray, disp: np.ndarray, wgt: np.ndarray, shape, degree: int = 3):
    """Weighted least-squares polynomial displacement field; returns (dict, rms residual after fit)."""
    h, w = shape
    centre = [(w - 1) / 2, (h - 1) / 2]
    scale = max(h, w) / 2
    terms = _poly_terms((points[:, 0] - centre[0]) / scale, (points[:, 1] - centre[1]) / scale, degree)
    A = np.stack(terms, axis=1)
    sw = np.sqrt(wgt)[:, None]
    cx, *_ = np.linalg.lstsq(A * sw, disp[:, 0] * sw[:, 0], rcond=None)
    cy, *_ = np.linalg.lstsq(A * sw, disp[:, 1] * sw[:, 0], rcond=None)
    fit = np.stack([A @ cx, A @ cy], axis=1)
    rms = float(np.sqrt((wgt * ((disp - fit) ** 2).sum(axis=1)).sum() / max(wgt.sum(), 1e-30)))
    return {"degree": degree, "centre": centre, "scale": scale, "cx": cx.tolist(), "cy": cy.tolist()}, rms


def lattice_from_basis(basis: np.ndarray, origin: tuple[float, float], image_shape: tuple[int, int], **kw) -> Lattice:
    """A `Lattice` from basis columns ``a_col, a_row`` and any lens centre `origin`; the lenses are
    re-indexed so that lens (0, 0) is the top-left lens lying completely inside `image_shape`."""
    a = np.asarray(basis, np.float64)
    h, w = image_shape
    pitch_x = float(np.hypot(*a[:, 0]))
    pitch_y = float(np.hypot(*a[:, 1]))
    rot = math.degrees(math.atan2(a[1, 0], a[0, 0]))
    rot_row = math.degrees(math.atan2(-a[0, 1], a[1, 1]))
    skew = rot_row - rot
    (r0, r1), (c0, c1) = _complete_block(a, np.asarray(origin, np.float64), h, w)
    if r1 <= r0 or c1 <= c0:
        raise InputError(
            f"no complete lens fits in the {w}x{h} image with pitch {pitch_x:.2f}x{pitch_y:.2f} px"
        )
    o = np.asarray(origin, np.float64) + a @ np.array([c0, r0], np.float64)
    return Lattice(pitch_x=pitch_x, pitch_y=pitch_y, rotation_deg=rot, skew_deg=skew, offset=(o[0], o[1]),
                   n_lenses=(r1 - r0, c1 - c0), image_shape=(h, w), **kw)


def _complete_block(a: np.ndarray, origin: np.ndarray, h: int, w: int) -> tuple[tuple[int, int], tuple[int, int]]:
    """Index ranges [r0, r1) x [c0, c1) of the largest block of lenses whose cells all lie in the image."""
    inv = np.linalg.inv(a)
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]]) - origin
    lc = corners @ inv.T  # (c, r) of the image corners
    cmin, rmin = np.floor(lc.min(axis=0)).astype(int) - 1
    cmax, rmax = np.ceil(lc.max(axis=0)).astype(int) + 1
    cc, rr = np.meshgrid(np.arange(cmin, cmax + 1), np.arange(rmin, rmax + 1))
    cell = np.array([[-0.5, -0.5], [0.5, -0.5], [-0.5, 0.5], [0.5, 0.5]])  # cell corners, lattice units
    ok = np.ones(cc.shape, bool)
    for dc, dr in cell:
        x = origin[0] + (cc + dc) * a[0, 0] + (rr + dr) * a[0, 1]
        y = origin[1] + (cc + dc) * a[1, 0] + (rr + dr) * a[1, 1]
        ok &= (x >= -0.5 - 1e-6) & (x <= w - 0.5 + 1e-6) & (y >= -0.5 - 1e-6) & (y <= h - 0.5 + 1e-6)
    if not ok.any():
        return (0, 0), (0, 0)
    rows = np.flatnonzero(ok.any(axis=1))
    cols = np.flatnonzero(ok.any(axis=0))
    r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    # the valid set is convex: shrink the block until its four corner lenses are valid
    while r1 > r0 and c1 > c0:
        bad = [not ok[r0, c0], not ok[r0, c1 - 1], not ok[r1 - 1, c0], not ok[r1 - 1, c1 - 1]]
        if not any(bad):
            break
        # drop the edge (top, bottom, left, right) that has the fewest valid lenses
        scores = {
            "top": ok[r0, c0:c1].mean(), "bottom": ok[r1 - 1, c0:c1].mean(),
            "left": ok[r0:r1, c0].mean(), "right": ok[r0:r1, c1 - 1].mean(),
        }
        worst = min(scores, key=scores.get)
        if worst == "top":
            r0 += 1
        elif worst == "bottom":
            r1 -= 1
        elif worst == "left":
            c0 += 1
        else:
            c1 -= 1
    return (int(r0 + rmin), int(r1 + rmin)), (int(c0 + cmin), int(c1 + cmin))


# -- estimation ----------------------------------------------------------------------------------------
def _trim_dark(lat: Lattice, smooth: np.ndarray, frac: float = 0.2) -> Lattice:
    """Drop edge rows/columns of lenses whose centres are darker than `frac` of the median lens."""
    from dataclasses import replace

    from scipy import ndimage as ndi

    cen = lat.centres()
    val = ndi.map_coordinates(smooth, [cen[..., 1].ravel(), cen[..., 0].ravel()], order=1, mode="nearest")
    val = val.reshape(cen.shape[:2])
    dark = val < frac * float(np.median(val))
    r0, r1, c0, c1 = 0, dark.shape[0], 0, dark.shape[1]
    changed = True
    while changed and r1 - r0 > 2 and c1 - c0 > 2:
        changed = False
        if dark[r0, c0:c1].mean() > 0.5:
            r0, changed = r0 + 1, True
        if dark[r1 - 1, c0:c1].mean() > 0.5:
            r1, changed = r1 - 1, True
        if dark[r0:r1, c0].mean() > 0.5:
            c0, changed = c0 + 1, True
        if dark[r0:r1, c1 - 1].mean() > 0.5:
            c1, changed = c1 - 1, True
    if (r0, r1, c0, c1) == (0, dark.shape[0], 0, dark.shape[1]):
        return lat
    o = np.asarray(lat.offset) + lat.basis @ np.array([c0, r0], np.float64)  # nominal (undistorted) centre
    return replace(lat, offset=(float(o[0]), float(o[1])), n_lenses=(r1 - r0, c1 - c0),
                   extra={**lat.extra, "trimmed_dark": [int(r0), int(dark.shape[0] - r1), int(c0), int(dark.shape[1] - c1)]})


def _grey(image: np.ndarray, name: str) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise InputError(f"{name} must be a numpy array, got {type(image).__name__}")
    a = image
    if a.ndim == 3 and a.shape[-1] in (1, 3, 4):
        a = a[..., :3].mean(axis=-1) if a.shape[-1] >= 3 else a[..., 0]
    if a.ndim != 2:
        raise InputError(f"{name} must be an (H, W) or (H, W, C) image, got shape {image.shape}")
    if min(a.shape) < 16:
        raise InputError(f"{name} is {a.shape[1]}x{a.shape[0]} px: too small to hold a lens lattice")
    a = np.asarray(a, np.float32)
    if not np.isfinite(a).all():
        raise InputError(f"{name} contains NaN or infinite values")
    return a


def _hann2(h: int, w: int) -> np.ndarray:
    return (np.hanning(h)[:, None] * np.hanning(w)[None, :]).astype(np.float32)


def lattice_offset(image: np.ndarray, lattice: Lattice, *, crop: int = 1024) -> float:
    """How far the lens pattern of `image` sits from `lattice` (a fraction of a lens pitch, 0..0.71): per
    lattice axis the phase of the image's Fourier coefficient at that axis' frequency, taken at the
    lattice's lens centres (the lenses' vignetting makes a lens pattern brightest at its centres), on a
    central crop. About 0 for the frame the lattice was fitted on, up to 0.71 for a lattice shifted by
    half a lens along both axes (measured values: docs/pipeline.md, "load"). The distortion of the
    centres is left out."""
    img = _grey(image, "image").astype(np.float64)
    h, w = img.shape
    ch, cw = min(h, crop), min(w, crop)
    y0, x0 = (h - ch) // 2, (w - cw) // 2
    sub = img[y0:y0 + ch, x0:x0 + cw]
    sub = sub - sub.mean()
    yy, xx = np.mgrid[y0:y0 + ch, x0:x0 + cw].astype(np.float64)
    inv = np.linalg.inv(lattice.basis)  # pixel -> continuous (column, row) lens coordinates
    px, py = xx - lattice.offset[0], yy - lattice.offset[1]
    fractions = [np.angle(np.sum(sub * np.exp(-2j * np.pi * (inv[i, 0] * px + inv[i, 1] * py)))) / (2 * np.pi)
                 for i in (0, 1)]
    return float(np.hypot(*fractions))


def _warn_if_half_frequency(img: np.ndarray, k1: np.ndarray, name: str) -> None:
    """Warn when an image only a few lenses across holds more power at half the fitted lattice frequency
    (twice its period) than at it: there the fundamental's peak is too broad to count as prominent and
    the fit takes its harmonic (a 50 px crop of a 9 px lattice fits 4.5 px).
    Direct Fourier sums at the two frequencies, on the Hann-windowed image; images over 12 fitted
    periods across are not checked (their fundamental is resolved)."""
    import warnings

    from iimdepth.errors import InputWarning

    period = 1.0 / float(np.hypot(*k1))
    h, w = img.shape
    if min(h, w) > 12 * period:
        return
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    a = (img - img.mean()) * _hann2(h, w)

    def power(f) -> float:
        return float(abs(np.sum(a * np.exp(-2j * np.pi * (f[0] * xx + f[1] * yy)))) ** 2)

    if power(np.asarray(k1) / 2.0) > power(k1):
        warnings.warn(f"{name}: fitted a lens pitch of {period:.2f} px, but the image is periodic at "
                      f"{2 * period:.2f} px with more power ({min(h, w)} px across: few lenses); if the lens "
                      f"pitch is {2 * period:.2f} px the fit took a harmonic: give --pitch", InputWarning,
                      stacklevel=3)


def _warn_if_harmonic(img: np.ndarray, period: float, hint: float, pmax: float, prominence: float, name: str) -> None:
    """Warn when the image is periodic at a longer period than the one a `--pitch` hint made the fit take:
    a hint near a harmonic (pitch / 2) or the diagonal (pitch / sqrt 2) of the lattice finds a finer,
    wrong one, whose views are nonsense."""
    import warnings

    from iimdepth.errors import InputWarning

    free = [p for p in _spectral_peaks(img, MIN_PITCH * 0.8, pmax) if p[2] >= prominence]
    if not free:
        return
    top = max(p[3] for p in free)
    longest = 1.0 / min(float(np.hypot(p[0], p[1])) for p in free if p[3] >= 0.05 * top)
    if longest > 1.2 * period:
        warnings.warn(f"{name}: the --pitch hint {hint:g} px gave a lattice of {period:.2f} px, but the image is "
                      f"periodic at {longest:.2f} px too (strong peaks): the hint may be a harmonic or the "
                      f"diagonal of the lens pitch; leave --pitch out to let the fit choose", InputWarning,
                      stacklevel=3)


def _spectral_peaks(img: np.ndarray, pmin: float, pmax: float, fmin_override=None, fmax_override=None):
    """Whitened power-spectrum peaks ``(fx, fy, prominence)`` of `img` with periods in [pmin, pmax],
    one of each +-f pair (fy > 0, or fy == 0 and fx > 0), strongest first."""
    import cv2
    import scipy.fft as sfft

    h, w = img.shape
    a = (img - img.mean()) * _hann2(h, w)
    spec = sfft.fft2(a, workers=-1)
    raw = spec.real.astype(np.float64) ** 2 + spec.imag.astype(np.float64) ** 2
    del spec
    # OpenCV on a wrap-padded copy: the same 3x3 mean and 5x5 maximum as scipy.ndimage's wrap mode
    # (within 1e-14 / exactly), several times faster (docs/performance.md, "Lattice fit")
    power = cv2.blur(np.pad(raw, 1, mode="wrap"), (3, 3))[1:-1, 1:-1]
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.fftfreq(w)[None, :]
    fr = np.hypot(fx, fy)
    # ring median as the background (robust to the few lattice peaks)
    nbins = 256
    fbin = np.minimum((fr / 0.7072 * nbins).astype(np.int32), nbins - 1)
    med = np.full(nbins, np.inf)
    sub = (slice(None, None, 2), slice(None, None, 2)) if power.size > 4_000_000 else (slice(None), slice(None))
    fb, pw = fbin[sub].ravel(), power[sub].ravel()
    order = np.argsort(fb, kind="stable")
    bounds = np.searchsorted(fb[order], np.arange(nbins + 1))
    ps = pw[order]
    for i in range(nbins):
        seg = ps[bounds[i]:bounds[i + 1]]
        if seg.size:
            med[i] = np.median(seg)
    med = np.maximum(med, 1e-30)
    prom = power / med[fbin]
    lo = 1.0 / pmax if fmin_override is None else fmin_override
    hi = 1.0 / pmin if fmax_override is None else fmax_override
    band = (fr >= lo) & (fr <= hi)
    prom = np.where(band, prom, 0.0)
    peaks = (prom == cv2.dilate(np.pad(prom, 2, mode="wrap"), np.ones((5, 5), np.uint8))[2:-2, 2:-2]) & (prom > 0)
    half = (fy > 0) | ((fy == 0) & (fx > 0))
    peaks &= half
    idx = np.argwhere(peaks)
    vals = prom[peaks]
    order = np.argsort(vals)[::-1][:40]
    out = []
    seen = set()
    for (iy, ix), val in zip(idx[order], vals[order]):
        # climb the smoothed power to its local maximum (the ring background can shift the prominence
        # maximum off the peak), then a parabola through the raw log power on each axis
        slope = False
        for _ in range(16):
            ys = [(iy + d) % h for d in (-1, 0, 1)]
            xs = [(ix + d) % w for d in (-1, 0, 1)]
            full = power[np.ix_(ys, xs)]
            blk = np.where(band[np.ix_(ys, xs)], full, 0.0)  # never climb out of the band
            # more power just outside the band: a slope into it, not a peak (the illumination envelope
            # next to f = 0 of a white frame whose lenses touch made "lattices" of 250,000 px pitch)
            if full.max() > blk.max():
                slope = True
                break
            jy, jx = np.unravel_index(np.argmax(blk), blk.shape)
            if (jy, jx) == (1, 1):
                break
            iy, ix = ys[jy], xs[jx]
        if slope:
            continue
        ys = [(iy + d) % h for d in (-1, 0, 1)]
        xs = [(ix + d) % w for d in (-1, 0, 1)]
        blk = raw[np.ix_(ys, xs)]
        jy, jx = np.unravel_index(np.argmax(blk), blk.shape)
        iy2, ix2 = ys[jy], xs[jx]
        if not half[iy2, ix2]:  # the climb crossed to the other half-plane: use the mirror peak
            iy2, ix2 = (-iy2) % h, (-ix2) % w
        if (iy2, ix2) in seen:
            continue
        seen.add((iy2, ix2))
        val = max(val, float(prom[iy, ix]))

        def vertex(m1, m0, p1):
            l1, l0, r1 = (math.log(max(v, 1e-300)) for v in (m1, m0, p1))
            den = l1 - 2 * l0 + r1
            return 0.0 if den >= 0 else float(np.clip(0.5 * (l1 - r1) / den, -0.5, 0.5))

        dx = vertex(raw[iy2, (ix2 - 1) % w], raw[iy2, ix2], raw[iy2, (ix2 + 1) % w])
        dy = vertex(raw[(iy2 - 1) % h, ix2], raw[iy2, ix2], raw[(iy2 + 1) % h, ix2])
        out.append((float(fx[0, ix2]) + dx / w, float(fy[iy2, 0]) + dy / h, float(val), float(power[iy, ix])))
    return out


def _gaussian(img: np.ndarray, sigma: float) -> np.ndarray:
    """scipy.ndimage.gaussian_filter(img, sigma) (its kernel: truncated at 4 sigma, reflect border) as
    one OpenCV separable filter (equal within 1e-15)."""
    import cv2

    r = int(4.0 * sigma + 0.5)
    x = np.arange(-r, r + 1, dtype=np.float64)
    k = np.exp(-0.5 * (x / sigma) ** 2)
    k /= k.sum()
    a = np.asarray(img, np.float64)
    return cv2.sepFilter2D(a, cv2.CV_64F, k, k, borderType=cv2.BORDER_REFLECT)


def _tile_keep(img: np.ndarray, tile: int, pitch: float, ratio: float = 0.6) -> np.ndarray:
    """Tiles (in `_tile_amplitudes` order) without a strong edge of the lit area: an edge (a field stop,
    the dark corners of a rotated lattice) has energy at every frequency and would bias the phases."""
    import cv2

    h, w = img.shape
    size = max(3, int(round(2 * pitch)))
    # scipy.ndimage.uniform_filter(mode="reflect") is OpenCV's box filter with BORDER_REFLECT (the same
    # window for odd and even sizes; equal within 6e-8 in float32)
    local = cv2.blur(img.astype(np.float32), (size, size), borderType=cv2.BORDER_REFLECT)
    ny, nx = max(h // tile, 1), max(w // tile, 1)
    th, tw = h // ny, w // nx
    q = max(1, int(round(pitch / 2)))
    keep = []
    for ty in range(ny):
        for tx in range(nx):
            blk = local[ty * th + q:(ty + 1) * th - q, tx * tw + q:(tx + 1) * tw - q]
            hi = float(blk.max()) if blk.size else 0.0
            lo = float(blk.min()) if blk.size else 0.0
            keep.append(hi > 0 and lo >= ratio * hi)
    keep = np.array(keep)
    if keep.sum() < 4:  # too few clean tiles: use all (small or uniformly vignetted frames)
        keep[:] = True
    return keep


def _tile_amplitudes(img: np.ndarray, k: np.ndarray, tile: int, keep: np.ndarray | None = None):
    """Complex amplitude of frequency ``k`` (cycles/px, (kx, ky)) in tiles of `tile` px.

    Returns tile centres (n, 2) as (x, y) and the amplitudes (n,) referred to the image origin
    (0 for tiles not in `keep`)."""
    h, w = img.shape
    ny, nx = max(h // tile, 1), max(w // tile, 1)
    th, tw = h // ny, w // nx
    win = _hann2(th, tw)
    yy, xx = np.mgrid[0:th, 0:tw].astype(np.float32)
    base = np.exp(-2j * np.pi * (k[0] * xx + k[1] * yy)).astype(np.complex64) * win
    centres, amps = [], []
    for ty in range(ny):
        for tx in range(nx):
            y0, x0 = ty * th, tx * tw
            blk = img[y0:y0 + th, x0:x0 + tw]
            z = complex(np.vdot(np.conj(base), blk - blk.mean()))
            z *= np.exp(-2j * np.pi * (k[0] * x0 + k[1] * y0))  # refer the phase to the image origin
            centres.append((x0 + (tw - 1) / 2, y0 + (th - 1) / 2))
            amps.append(z)
    amps = np.array(amps)
    if keep is not None:
        amps = np.where(keep, amps, 0)
    return np.array(centres), amps


def _refine_frequency(img: np.ndarray, k: np.ndarray, tile: int, iters: int = 6, keep=None, lim=None):
    """Refine a reciprocal vector from the linear phase trend of its tile amplitudes."""
    k = np.asarray(k, np.float64).copy()
    for _ in range(iters):
        c, z = _tile_amplitudes(img, k, tile, keep)
        wgt = np.abs(z)
        if wgt.sum() <= 0:
            break
        # phase of z_t = const + 2 pi dk . c_t ; unwrap relative to the strongest tile after removing
        # the trend seen between neighbouring tiles (robust first guess)
        ref = z[np.argmax(wgt)]
        ph = np.angle(z * np.conj(ref))
        A = np.column_stack([np.ones(len(c)), c[:, 0], c[:, 1]])
        W = np.sqrt(wgt)
        sol, *_ = np.linalg.lstsq(A * W[:, None], ph * W, rcond=None)
        dk = sol[1:] / (2 * np.pi)
        # a step of more than one frequency bin of the whole image means the phases wrapped: damp it
        lim = 1.0 / max(img.shape) if lim is None else lim
        step = np.hypot(*dk)
        if step > lim:
            dk *= lim / step
        k = k + dk
        if np.hypot(*dk) < 1e-9:
            break
    c, z = _tile_amplitudes(img, k, tile, keep)
    return k, c, z


def estimate_lattice(
    white_or_capture: np.ndarray, *, pitch_hint: float | None = None, trim_dark: bool = True,
    distortion_degree: int = 3, name: str = "image",
) -> Lattice:
    """Estimate the lens lattice of a white (radiometry) frame or of a capture.

    Parameters
    ----------
    white_or_capture : ndarray (H, W) or (H, W, C)
        A frame in which the lenses show as a periodic pattern (a white frame is best; a capture works
        when its lenses are vignetted).
    pitch_hint : float, optional
        Expected pitch in px; the search is restricted to +-15 % around it.
    trim_dark : bool
        Drop edge rows and columns of lenses that are dark (below 20 % of the median lens; lenses
        outside the illuminated field of a white frame). Use False for a capture of a sparse specimen.
    distortion_degree : int
        When the regular lattice leaves a residual above `DISTORTION_MIN_PX`, fit the displacement of
        the lens centres as a polynomial of this degree (0: never); kept when it lowers the residual by
        30 % or more.
    name : str
        How error messages call the image.

    Returns
    -------
    Lattice

    Raises
    ------
    InputError
        Flat or patternless frames, pitches out of range, hexagonal or otherwise non-square lattices.

    Examples
    --------
    >>> import numpy as np
    >>> y, x = np.mgrid[0:200, 0:200]
    >>> white = (np.cos(2 * np.pi * x / 10.0) + 1) * (np.cos(2 * np.pi * y / 10.0) + 1)
    >>> round(estimate_lattice(white).pitch_x, 3)
    10.0
    """
    img = _grey(white_or_capture, name)
    h, w = img.shape
    pmax_image = min(h, w) / 3.0
    if pitch_hint is not None:
        if not (isinstance(pitch_hint, (int, float, np.floating)) and math.isfinite(pitch_hint)):
            raise InputError(f"the lens pitch hint (--pitch) must be a number, got {pitch_hint!r}")
        if pitch_hint < MIN_PITCH:
            raise InputError(f"pitch {pitch_hint} px is below the smallest supported pitch of {MIN_PITCH} px")
        if pitch_hint > pmax_image:
            raise InputError(
                f"pitch {pitch_hint} px is too large for the {w}x{h} px {name}: at least 3 lenses per axis "
                f"are needed (pitch <= {pmax_image:.1f} px)"
            )
    spread = float(img.std())
    if spread <= 1e-6 * max(abs(float(img.mean())), 1e-12) or spread == 0:
        raise InputError(f"{name} is flat (constant): no lens lattice to find")
    # the coarse search needs only a few dozen lenses: a central crop of at most 2048 px keeps it fast
    ch, cw = min(h, 2048), min(w, 2048)
    y0, x0 = (h - ch) // 2, (w - cw) // 2
    coarse = img[y0:y0 + ch, x0:x0 + cw]
    if pitch_hint is not None:
        peaks = _spectral_peaks(coarse, MIN_PITCH, pmax_image, 1 / (1.15 * pitch_hint), 1 / (0.85 * pitch_hint))
    else:
        peaks = _spectral_peaks(coarse, MIN_PITCH * 0.8, pmax_image)
    PROMINENCE = 50.0
    strong = [p for p in peaks if p[2] >= PROMINENCE]
    if len(strong) < 2:
        best = max((p[2] for p in peaks), default=0.0)
        if pitch_hint is not None:
            raise InputError(
                f"no lens lattice near the hinted pitch {pitch_hint:g} px (--pitch; periods "
                f"{0.85 * pitch_hint:.1f}-{1.15 * pitch_hint:.1f} px searched) in {name}: strongest peak there "
                f"{best:.0f}x the background, need {PROMINENCE:.0f}x; check the hint, or leave --pitch out to "
                f"search every pitch")
        raise InputError(
            f"no lens lattice found in {name}: the spectrum has no periodic peaks (strongest "
            f"{best:.0f}x the background, need {PROMINENCE:.0f}x); is it noise, flat, or out of focus?"
        )
    top = max(p[3] for p in strong)
    cand = [np.array(p[:2]) for p in strong if p[3] >= 0.05 * top]  # by power: the fundamentals
    cand.sort(key=lambda v: np.hypot(*v))
    k1 = cand[0]
    if pitch_hint is not None:
        _warn_if_harmonic(coarse, 1.0 / float(np.hypot(*k1)), pitch_hint, pmax_image, PROMINENCE, name)
    else:
        _warn_if_half_frequency(coarse, k1, name)
    # the errors below follow from the lattice the hint selected: say so, a wrong hint is the likely cause
    hinted = (f" (fitted near the --pitch hint {pitch_hint:g} px: check the hint, or leave --pitch out)"
              if pitch_hint is not None else "")
    k2 = None
    for v in cand[1:]:
        cosang = abs(np.dot(k1, v)) / (np.hypot(*k1) * np.hypot(*v))
        if cosang < math.cos(math.radians(30)):
            k2 = v
            break
    if k2 is None:
        raise InputError(
            f"no two-dimensional lens lattice found in {name}: only one direction of periodicity "
            f"(period {1 / np.hypot(*k1):.2f} px){hinted}"
        )
    ang = math.degrees(math.acos(min(1.0, abs(np.dot(k1, k2)) / (np.hypot(*k1) * np.hypot(*k2)))))
    ratio = np.hypot(*k2) / np.hypot(*k1)
    if abs(ang - 60) < 8 and ratio < 1.15:
        raise InputError(
            f"{name} shows a hexagonal lens lattice (reciprocal vectors {ang:.1f} deg apart, pitch "
            f"{1 / (np.hypot(*k1) * math.sin(math.radians(60))):.2f} px); only square lattices are supported"
        )
    if abs(ang - 90) > 8:
        raise InputError(
            f"{name}: lattice vectors are {ang:.1f} deg apart; only square (90 deg) lattices are supported{hinted}"
        )
    # kx: the vector closer to the x axis, pointing to +x; ky towards +y
    if abs(k1[0]) >= abs(k2[0]):
        kx, ky = k1, k2
    else:
        kx, ky = k2, k1
    kx = kx if kx[0] > 0 else -kx
    ky = ky if ky[1] > 0 else -ky
    pitch0 = 1.0 / np.hypot(*kx)
    if pitch0 < MIN_PITCH - PITCH_FIT_TOLERANCE:
        raise InputError(f"{name}: lens pitch {pitch0:.3f} px is below the supported minimum of {MIN_PITCH} px")
    tile = int(max(64, min(8 * pitch0 * 1.0, min(h, w) / 2)))
    keep = _tile_keep(img, tile, pitch0)
    lim = 1.0 / max(ch, cw)
    kx, cx, zx = _refine_frequency(img, kx, tile, keep=keep, lim=lim)
    ky, cy, zy = _refine_frequency(img, ky, tile, keep=keep, lim=lim)
    K = np.array([kx, ky])
    basis = np.linalg.inv(K)  # columns a_col, a_row
    # coherence: how consistently the tiles follow one lattice
    coh = [abs(z.sum()) / max(np.abs(z).sum(), 1e-30) for z in (zx, zy)]
    contrast = float(min(coh))
    if contrast < 0.5:
        raise InputError(
            f"no consistent lens lattice in {name}: the periodic signal is incoherent across the image "
            f"(coherence {contrast:.2f}, need 0.5){hinted or '; is it noise?'}"
        )
    # global phase -> centres modulo one lattice step; 4 candidates (centre vs corner per axis)
    tx = -np.angle(zx.sum()) / (2 * np.pi)
    ty = -np.angle(zy.sum()) / (2 * np.pi)
    from scipy import ndimage as ndi

    smooth = _gaussian(img, max(pitch0 / 8, 0.5))
    best = None
    for sx in (0.0, 0.5):
        for sy in (0.0, 0.5):
            o = basis @ np.array([tx + sx, ty + sy])
            lat = lattice_from_basis(basis, (o[0], o[1]), (h, w))
            cen = lat.centres().reshape(-1, 2)
            val = ndi.map_coordinates(smooth, [cen[:, 1], cen[:, 0]], order=1, mode="nearest").mean()
            if best is None or val > best[0]:
                best = (val, o)
    origin = best[1]
    # residual: per-tile phase left after the fit, as a displacement of the local lattice (px)
    res_x = np.angle(zx * np.conj(zx.sum()))  # phase residual per tile, x frequency
    res_y = np.angle(zy * np.conj(zy.sum()))
    n = min(len(res_x), len(res_y))
    disp = (basis @ np.vstack([-res_x[:n], -res_y[:n]]) / (2 * np.pi)).T
    wgt = np.minimum(np.abs(zx[:n]), np.abs(zy[:n]))
    residual = float(np.sqrt((wgt * (disp ** 2).sum(axis=1)).sum() / max(wgt.sum(), 1e-30)))
    distortion, extra = {}, {"residual_linear_px": residual}
    n_used = int((wgt > 0).sum())
    if distortion_degree and residual > DISTORTION_MIN_PX and n_used >= 3 * (distortion_degree + 1) * (distortion_degree + 2) // 2:
        fit, rms = _fit_distortion(cx[:n], disp, wgt, (h, w), distortion_degree)
        if rms < 0.7 * residual:
            distortion, residual = fit, rms
    lat = lattice_from_basis(basis, (origin[0], origin[1]), (h, w), residual_px=residual, contrast=contrast,
                             distortion=distortion, extra=extra)
    if trim_dark:
        lat = _trim_dark(lat, smooth)
    if min(lat.n_lenses) < 2:
        raise InputError(f"{name}: fewer than 2 complete lenses per axis (pitch {lat.pitch:.2f} px)")
    return lat
