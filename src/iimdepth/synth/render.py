"""A vectorised ray caster for layered scenes in disparity space (see `iimdepth.synth.camera`).

Every surface answers, for a batch of rays of one view, the disparity of its nearest intersection
(``-inf`` where the ray misses it) and the radiance there. The renderer keeps, per ray, the surface with
the largest disparity (the nearest one: *nearest surface wins* in every view), supersamples each pixel
on an ``s x s`` grid and box-filters the samples (anti-aliasing of edges and textures).

Surfaces
--------
`PlaneSurface`
    ``d = a + b * (x0 - cx) + c * (y0 - cy)``: fronto-parallel (b = c = 0) or slanted; solved in closed
    form per ray. Optional cut-out shape (an alpha canvas).
`HeightSurface`
    ``d = h(x0, y0)`` from a smooth disparity canvas, solved per ray by Newton's method on
    ``h(x + d du, y + d dv) - d = 0`` (unique root while ``|grad h| * max|du| < 1``, which the scene
    generators enforce).
`SphereSurface`
    A world-space sphere or spheroid (stretched along the optical axis), intersected in closed form;
    texture on longitude/latitude.

Radiance is a function of the surface point only (albedo times Lambertian shading under a fixed
directional light), so every view sees the same colour at the same point: brightness constancy holds
exactly and the GT disparity warps every view onto the centre view.

Translucent, self-luminous scenes (`iimdepth.synth.fluorescent`) are rendered with
``composite="additive"``: every surface a ray meets adds its radiance, none hides another; `dominant`
gives their ground truth (the surface that contributes most at each pixel).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from iimdepth.synth.camera import Rig

_NEG = np.float32(-np.inf)


@dataclass
class Canvas:
    """An image laid on centre-view pixel coordinates: canvas pixel (i, j) lies at
    ``x0 = x_origin + j / scale``, ``y0 = y_origin + i / scale``."""

    data: np.ndarray  # (h, w, C) float32
    x_origin: float
    y_origin: float
    scale: float

    def coords(self, x0: np.ndarray, y0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = np.float32(self.scale)
        return (
            ((x0 - np.float32(self.x_origin)) * s).astype(np.float32, copy=False),
            ((y0 - np.float32(self.y_origin)) * s).astype(np.float32, copy=False),
        )

    def sample(self, x0: np.ndarray, y0: np.ndarray, *, border: int = cv2.BORDER_REFLECT) -> np.ndarray:
        """Bilinear lookup at centre-view coordinates; output shape ``x0.shape + (C,)``."""
        mx, my = self.coords(x0, y0)
        shape = mx.shape
        c = self.data.shape[-1]
        if mx.ndim == 2 and min(shape) > 1 and max(shape) < 32000:
            out = cv2.remap(self.data, mx, my, interpolation=cv2.INTER_LINEAR, borderMode=border, borderValue=0)
            return out.reshape(shape + (c,))
        # a flat batch of points: lay it out as rows of 1024 (OpenCV limits map sizes)
        n = mx.size
        rows = -(-n // 1024)
        fx = np.zeros(rows * 1024, np.float32)
        fy = np.zeros(rows * 1024, np.float32)
        fx[:n], fy[:n] = mx.ravel(), my.ravel()
        out = cv2.remap(self.data, fx.reshape(rows, 1024), fy.reshape(rows, 1024),
                        interpolation=cv2.INTER_LINEAR, borderMode=border, borderValue=0)
        return out.reshape(rows * 1024, c)[:n].reshape(shape + (c,))

    def grid(self) -> tuple[np.ndarray, np.ndarray]:
        """Centre-view coordinates (x0, y0) of every canvas pixel, (h, w) each."""
        h, w = self.data.shape[:2]
        x0 = self.x_origin + np.arange(w, dtype=np.float32) / np.float32(self.scale)
        y0 = self.y_origin + np.arange(h, dtype=np.float32) / np.float32(self.scale)
        return np.meshgrid(x0, y0)


@dataclass
class Surface:
    """Base class: a bounding box in centre-view coordinates and a disparity interval."""

    name: str
    bbox: tuple[float, float, float, float]  # x_min, x_max, y_min, y_max (centre view, px)
    d_range: tuple[float, float]
    info: dict = field(default_factory=dict)

    def view_bbox(self, du: float, dv: float) -> tuple[float, float, float, float]:
        """Bounding box of the surface's image in view (du, dv)."""
        lo, hi = self.d_range
        sx = sorted((-lo * du, -hi * du))
        sy = sorted((-lo * dv, -hi * dv))
        x0, x1, y0, y1 = self.bbox
        return x0 + sx[0], x1 + sx[1], y0 + sy[0], y1 + sy[1]

    def hit(self, x, y, du, dv):  # pragma: no cover - abstract
        raise NotImplementedError

    def radiance(self, x, y, du, dv, d):  # pragma: no cover - abstract
        raise NotImplementedError


def _alpha_ok(alpha: Canvas | None, x0, y0) -> np.ndarray | None:
    if alpha is None:
        return None
    return alpha.sample(x0, y0, border=cv2.BORDER_CONSTANT)[..., 0] >= 0.5


@dataclass
class PlaneSurface(Surface):
    """``d = a + b (x0 - cx) + c (y0 - cy)`` with radiance and optional alpha canvases."""

    a: float = 0.0
    b: float = 0.0
    c: float = 0.0
    cx: float = 0.0
    cy: float = 0.0
    texture: Canvas | None = None
    alpha: Canvas | None = None

    def hit(self, x, y, du, dv):
        # d = a + b (x + d du - cx) + c (y + d dv - cy)  =>  d (1 - b du - c dv) = a + b (x - cx) + c (y - cy)
        den = np.float32(1.0 - self.b * du - self.c * dv)
        d = (np.float32(self.a) + np.float32(self.b) * (x - np.float32(self.cx))
             + np.float32(self.c) * (y - np.float32(self.cy))) / den
        d = d.astype(np.float32, copy=False)
        if self.alpha is not None:
            ok = _alpha_ok(self.alpha, x + d * np.float32(du), y + d * np.float32(dv))
            d = np.where(ok, d, _NEG)
        return d

    def radiance(self, x, y, du, dv, d):
        return self.texture.sample(x + d * np.float32(du), y + d * np.float32(dv))


@dataclass
class HeightSurface(Surface):
    """``d = h(x0, y0)``: `field` holds (h, dh/dx0, dh/dy0, alpha) on one canvas (4 channels)."""

    field_: Canvas | None = None
    texture: Canvas | None = None
    has_alpha: bool = True
    iterations: int = 8
    tol: float = 1e-4

    def solve(self, x, y, du, dv):
        du32, dv32 = np.float32(du), np.float32(dv)
        d = np.full(x.shape, np.float32(0.5 * (self.d_range[0] + self.d_range[1])), np.float32)
        if du == 0 and dv == 0:
            f = self.field_.sample(x, y, border=cv2.BORDER_REPLICATE)
            return f[..., 0].copy(), f[..., 3]
        for _ in range(self.iterations):
            f = self.field_.sample(x + d * du32, y + d * dv32, border=cv2.BORDER_REPLICATE)
            g = f[..., 0] - d
            if np.abs(g).max() < self.tol:
                return f[..., 0].copy(), f[..., 3]
            slope = f[..., 1] * du32 + f[..., 2] * dv32 - np.float32(1.0)
            d = d - g / slope
            np.clip(d, self.d_range[0], self.d_range[1], out=d)
        f = self.field_.sample(x + d * du32, y + d * dv32, border=cv2.BORDER_REPLICATE)
        return f[..., 0].copy(), f[..., 3]

    def hit(self, x, y, du, dv):
        d, a = self.solve(x, y, du, dv)
        if self.has_alpha:
            x0 = x + d * np.float32(du)
            y0 = y + d * np.float32(dv)
            inside = ((x0 >= self.bbox[0]) & (x0 <= self.bbox[1]) & (y0 >= self.bbox[2]) & (y0 <= self.bbox[3]))
            d = np.where((a >= 0.5) & inside, d, _NEG)
        return d

    def radiance(self, x, y, du, dv, d):
        return self.texture.sample(x + d * np.float32(du), y + d * np.float32(dv))


@dataclass
class SphereSurface(Surface):
    """A world-space sphere (or spheroid stretched along the optical axis) of centre `centre` (m),
    radius `radius` (m) across and ``radius * elongation`` along Z; intersected in closed form.

    `texture` is a longitude/latitude canvas with ``x_origin = y_origin = 0`` and ``scale`` = canvas pixels
    per radian. Shading uses the exact normal.
    """

    rig: Rig | None = None
    centre: tuple[float, float, float] = (0.0, 0.0, 1.0)
    radius: float = 0.1
    elongation: float = 1.0
    texture: Canvas | None = None
    light: tuple[float, float, float] = (0.0, 0.0, -1.0)
    ambient: float = 0.3

    def _unit(self, x, y, du, dv):
        """The ray in the frame where the spheroid is the unit sphere: origin o and direction (dx, dy, dz)."""
        r = self.rig
        ox, oy = du * r.baseline_m, dv * r.baseline_m
        dx = (x - np.float32(r.cx)) / np.float32(r.f_px) - np.float32(ox / r.focus_distance_m)
        dy = (y - np.float32(r.cy)) / np.float32(r.f_px) - np.float32(oy / r.focus_distance_m)
        sx, sy, sz = self.centre
        rr, rz = self.radius, self.radius * self.elongation
        o = ((ox - sx) / rr, (oy - sy) / rr, -sz / rz)
        k = np.float32(1.0 / rr)
        return o, (dx * k, dy * k, np.float32(1.0 / rz))

    def _z(self, x, y, du, dv):
        o, (dx, dy, dz) = self._unit(x, y, du, dv)
        a = dx * dx + dy * dy + dz * dz
        b = np.float32(2.0) * (dx * np.float32(o[0]) + dy * np.float32(o[1]) + dz * np.float32(o[2]))
        c = np.float32(o[0] ** 2 + o[1] ** 2 + o[2] ** 2 - 1.0)
        disc = b * b - np.float32(4.0) * a * c
        ok = disc >= 0
        z = (-b - np.sqrt(np.maximum(disc, 0))) / (np.float32(2.0) * a)  # the ray parameter is Z itself
        return z, ok, (o, (dx, dy, dz))

    def hit(self, x, y, du, dv):
        z, ok, _ = self._z(x, y, du, dv)
        r = self.rig
        with np.errstate(divide="ignore"):
            d = np.float32(r.bf) * (np.float32(1.0) / z - np.float32(1.0 / r.focus_distance_m))
        return np.where(ok & (z > 0), d, _NEG).astype(np.float32, copy=False)

    def radiance(self, x, y, du, dv, d):
        z, _, (o, (dx, dy, dz)) = self._z(x, y, du, dv)
        ux = np.float32(o[0]) + z * dx  # point on the unit sphere
        uy = np.float32(o[1]) + z * dy
        uz = np.float32(o[2]) + z * dz
        lon = np.arctan2(ux, -uz)
        lat = np.arcsin(np.clip(uy, -1, 1))
        col = self.texture.sample(lon + np.float32(np.pi), lat + np.float32(np.pi / 2))
        # world normal of the spheroid: gradient of |P'|^2, i.e. (ux / R, uy / R, uz / Rz)
        e = np.float32(1.0 / self.elongation)
        nz = uz * e
        inv = np.float32(1.0) / np.sqrt(ux * ux + uy * uy + nz * nz)
        lx, ly, lz = self.light
        lam = np.maximum((ux * np.float32(lx) + uy * np.float32(ly) + nz * np.float32(lz)) * inv, 0)
        shade = np.float32(self.ambient) + np.float32(1 - self.ambient) * lam
        return col * shade[..., None]


def _slices(bbox, shape, ss) -> tuple[slice, slice] | None:
    """Sample-index slices of the supersampled grid covering a view-pixel bounding box."""
    x0, x1, y0, y1 = bbox
    h, w = shape
    # sample k sits at view coordinate (k + 0.5) / ss - 0.5
    j0 = max(int(np.floor((x0 - 1 + 0.5) * ss)), 0)
    j1 = min(int(np.ceil((x1 + 1 + 0.5) * ss)) + 1, w)
    i0 = max(int(np.floor((y0 - 1 + 0.5) * ss)), 0)
    i1 = min(int(np.ceil((y1 + 1 + 0.5) * ss)) + 1, h)
    if j0 >= j1 or i0 >= i1:
        return None
    return slice(i0, i1), slice(j0, j1)


def cast(surfaces: list[Surface], x: np.ndarray, y: np.ndarray, du: float, dv: float,
         *, with_ids: bool = False):
    """Nearest hit disparity (and optionally the winning surface index) for arbitrary rays of one view.

    ``x``, ``y`` are view-pixel coordinates (any 2-D shape). Misses are ``-inf`` (id -1). Each surface
    is only evaluated on the rays inside its bounding box in this view.
    """
    best = np.full(x.shape, _NEG, np.float32)
    ids = np.full(x.shape, -1, np.int16) if with_ids else None
    for k, s in enumerate(surfaces):
        x_lo, x_hi, y_lo, y_hi = s.view_bbox(du, dv)
        sel = (x >= x_lo - 1) & (x <= x_hi + 1) & (y >= y_lo - 1) & (y <= y_hi + 1)
        if not sel.any():
            continue
        if sel.all():
            d = s.hit(x, y, du, dv)
            upd = d > best
            best[upd] = d[upd]
        else:
            idx = np.flatnonzero(sel)
            d = s.hit(x.ravel()[idx][:, None], y.ravel()[idx][:, None], du, dv)[:, 0]
            win = d > best.ravel()[idx]
            upd = np.zeros(x.shape, bool)
            upd.ravel()[idx[win]] = True
            best.ravel()[idx[win]] = d[win]
        if with_ids:
            ids[upd] = k
    return (best, ids) if with_ids else best


def dominant(surfaces: list[Surface], x: np.ndarray, y: np.ndarray, du: float = 0.0, dv: float = 0.0
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For additive (translucent) scenes: per ray of view (du, dv), the disparity of the surface that
    contributes the most radiance (grey level), its index (-1: no surface), and its share of the ray's
    total radiance (0..1). `x`, `y`: view-pixel coordinates, any 2-D shape."""
    best = np.full(x.shape, _NEG, np.float32)
    top = np.zeros(x.shape, np.float32)
    total = np.zeros(x.shape, np.float32)
    ids = np.full(x.shape, -1, np.int16)
    for k, s in enumerate(surfaces):
        d = s.hit(x, y, du, dv)
        hit = np.isfinite(d)
        if not hit.any():
            continue
        lum = np.zeros(x.shape, np.float32)
        xs, ys, ds = x[hit], y[hit], d[hit]
        lum[hit] = s.radiance(xs[:, None], ys[:, None], du, dv, ds[:, None])[:, 0].mean(axis=-1)
        total += lum
        win = hit & (lum > top)
        top[win], best[win], ids[win] = lum[win], d[win], k
    share = np.where(total > 0, top / np.maximum(total, 1e-12), 0.0).astype(np.float32)
    return best, ids, share


def render_view(surfaces: list[Surface], rig: Rig, du: float, dv: float, *, supersample: int = 2,
                background: tuple[float, float, float] = (0.0, 0.0, 0.0), composite: str = "nearest") -> np.ndarray:
    """Render view (du, dv) as (H, W, 3) float32, box-filtered: per sample the nearest surface
    (``composite="nearest"``), or the sum of every surface's radiance (``"additive"``: translucent,
    self-luminous scenes)."""
    if composite not in ("nearest", "additive"):
        raise ValueError(f"composite must be 'nearest' or 'additive', got {composite!r}")
    ss = int(supersample)
    hs, ws = rig.height * ss, rig.width * ss
    xs = (np.arange(ws, dtype=np.float32) + np.float32(0.5)) / np.float32(ss) - np.float32(0.5)
    ys = (np.arange(hs, dtype=np.float32) + np.float32(0.5)) / np.float32(ss) - np.float32(0.5)
    best = np.full((hs, ws), _NEG, np.float32)
    img = np.empty((hs, ws, 3), np.float32)
    img[:] = np.asarray(background, np.float32)
    for s in surfaces:
        sl = _slices(s.view_bbox(du, dv), (hs, ws), ss)
        if sl is None:
            continue
        x, y = np.meshgrid(xs[sl[1]], ys[sl[0]])
        d = s.hit(x, y, du, dv)
        if composite == "additive":
            hit = np.isfinite(d)
            if hit.any():
                img[sl][hit] += s.radiance(x[hit][:, None], y[hit][:, None], du, dv, d[hit][:, None])[:, 0]
            continue
        b = best[sl]
        upd = d > b
        frac = np.count_nonzero(upd) / upd.size
        if frac == 0:
            continue
        np.copyto(b, d, where=upd)
        if frac > 0.3:
            d = np.where(upd, d, np.float32(0))
            col = s.radiance(x, y, du, dv, d)
            np.copyto(img[sl], col, where=upd[..., None])
        else:
            xu, yu, dd = x[upd], y[upd], d[upd]
            img[sl][upd] = s.radiance(xu[:, None], yu[:, None], du, dv, dd[:, None])[:, 0]
    if ss == 1:
        return img
    return cv2.resize(img, (rig.width, rig.height), interpolation=cv2.INTER_AREA)
