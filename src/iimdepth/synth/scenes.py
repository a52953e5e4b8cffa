"""Procedural scene composition: surfaces with textures and Lambertian shading, in disparity space.

`SceneBuilder` turns simple descriptions (a plane with a cut-out shape, a height field, a sphere) into
renderable `iimdepth.synth.render` surfaces and records a JSON-friendly description of each. The scene
families (`benchmark_scene`, `specimen_scene`) draw everything from one `numpy.random.Generator`, so a
seed fixes the scene.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from iimdepth.synth import shapes
from iimdepth.synth.camera import Rig
from iimdepth.synth.render import Canvas, HeightSurface, PlaneSurface, SphereSurface, Surface
from iimdepth.synth.textures import noise, random_texture

SdfFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


class SceneBuilder:
    """Collects surfaces for one rig.

    Parameters
    ----------
    rig : Rig
    rng : numpy.random.Generator
    d_range : (float, float)
        Disparity interval every surface must stay in.
    scale : int
        Canvas pixels per view pixel (the renderer's supersampling factor).
    """

    def __init__(self, rig: Rig, rng: np.random.Generator, d_range: tuple[float, float], scale: int):
        self.rig, self.rng, self.scale = rig, rng, int(scale)
        self.dmin, self.dmax = float(d_range[0]), float(d_range[1])
        self.surfaces: list[Surface] = []
        self.items: list[dict] = []
        #: emissive: radiance is the albedo itself (no shading); additive: rays add every surface they meet
        #: (translucent scenes, `iimdepth.synth.fluorescent`) instead of keeping the nearest
        self.emissive = False
        self.additive = False
        az = rng.uniform(0, 2 * np.pi)
        el = rng.uniform(np.radians(35), np.radians(75))  # elevation above the image plane, towards the camera
        self.light = (float(np.cos(el) * np.cos(az)), float(np.cos(el) * np.sin(az)), float(-np.sin(el)))
        self.ambient = float(rng.uniform(0.25, 0.5))
        self.pad = int(np.ceil(max(abs(self.dmin), abs(self.dmax)) * rig.max_offset)) + 3
        # textures draw from their own streams, so that the geometry does not depend on canvas sizes
        # (i.e. on `scale`): the same seed gives the same scene at every supersampling
        self._tex_seed = int(rng.integers(2**62))
        self._tex_count = 0

    def texture_rng(self) -> np.random.Generator:
        """A fresh random stream for the next texture."""
        self._tex_count += 1
        return np.random.default_rng([self._tex_seed, self._tex_count])

    # -- helpers ---------------------------------------------------------------------------------------
    @property
    def max_slope(self) -> float:
        """Largest ``|b| + |c|`` of a plane: ``|b du + c dv| <= 0.8`` in every view, so that no ray runs
        (nearly) parallel to a plane and every view sees the same side of it."""
        return 0.8 / max(self.rig.max_offset, 1)

    @property
    def span(self) -> float:
        return self.dmax - self.dmin

    @property
    def frame(self) -> tuple[float, float, float, float]:
        """Bounding box (centre-view px) that every view of the grid can see."""
        p = self.pad
        return (-p, self.rig.width - 1 + p, -p, self.rig.height - 1 + p)

    def clamp_slope(self, gx: float, gy: float) -> tuple[float, float]:
        """Scale a plane's slope down to `max_slope` if needed."""
        k = min(1.0, self.max_slope / max(abs(gx) + abs(gy), 1e-12))
        return gx * k, gy * k

    def _grid(self, bbox) -> tuple[np.ndarray, np.ndarray, float, float]:
        x_lo, x_hi, y_lo, y_hi = bbox
        s = self.scale
        w = int(np.ceil((x_hi - x_lo) * s)) + 3
        h = int(np.ceil((y_hi - y_lo) * s)) + 3
        ox, oy = x_lo - 1.0 / s, y_lo - 1.0 / s
        x0 = (ox + np.arange(w, dtype=np.float64) / s)[None, :].repeat(h, 0)
        y0 = (oy + np.arange(h, dtype=np.float64) / s)[:, None].repeat(w, 1)
        return x0, y0, ox, oy

    def _shading(self, x0, y0, d) -> np.ndarray:
        """Lambertian factor of the surface ``d(x0, y0)`` sampled on a canvas grid (1 when emissive)."""
        p = self.rig.world(x0, y0, d)
        if self.emissive or p.shape[0] < 2 or p.shape[1] < 2:
            return np.ones(x0.shape, np.float32)
        px = np.gradient(p, axis=1)
        py = np.gradient(p, axis=0)
        n = -np.cross(px, py)
        n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
        lam = np.maximum(n @ np.asarray(self.light), 0.0)
        return (self.ambient + (1 - self.ambient) * lam).astype(np.float32)

    def _texture(self, h, w, kind=None, weights=None):
        if kind is not None:
            weights = {kind: 1.0}
        return random_texture(self.texture_rng(), h, w, self.scale, weights=weights)

    def _on_plane(self, x0, y0, d, make: Callable[[int, int], np.ndarray]) -> np.ndarray:
        """Albedo of a slanted plane from a texture laid flat on the plane itself (perspective-correct:
        the far part of the plane shows its texture foreshortened and denser).

        `make(h, w)` returns a texture image whose texel equals one canvas pixel at the canvas centre.
        """
        import cv2

        p = self.rig.world(x0, y0, d)
        h, w = x0.shape
        ci, cj = h // 2, w // 2
        e1 = p[ci, min(cj + 1, w - 1)] - p[ci, max(cj - 1, 0)]
        e1 = e1 / np.linalg.norm(e1)
        e2 = p[min(ci + 1, h - 1), cj] - p[max(ci - 1, 0), cj]
        e2 = e2 - (e2 @ e1) * e1
        e2 = e2 / np.linalg.norm(e2)
        texel = float(np.linalg.norm(p[ci, min(cj + 1, w - 1)] - p[ci, cj]))
        q = p - p[ci, cj]
        u, v = (q @ e1) / texel, (q @ e2) / texel
        umin, vmin = float(u.min()), float(v.min())
        tw, th = int(np.ceil(u.max() - umin)) + 2, int(np.ceil(v.max() - vmin)) + 2
        k = max(tw / (3 * w), th / (3 * h), 1.0)  # keep the texture image at most 3x the canvas
        tw, th = int(np.ceil(tw / k)) + 1, int(np.ceil(th / k)) + 1
        tex = np.ascontiguousarray(make(th, tw), np.float32)
        return cv2.remap(tex, ((u - umin) / k).astype(np.float32), ((v - vmin) / k).astype(np.float32),
                         interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT).reshape(h, w, 3)

    def _alpha(self, x0, y0, sdf: SdfFn | None) -> np.ndarray | None:
        if sdf is None:
            return None
        return np.clip(0.5 + sdf(x0, y0) * self.scale, 0.0, 1.0).astype(np.float32)

    def _record(self, surface: Surface, info: dict) -> Surface:
        surface.info = info
        self.surfaces.append(surface)
        self.items.append(info)
        return surface

    # -- surfaces --------------------------------------------------------------------------------------
    def plane(self, name: str, bbox, a: float, b: float = 0.0, c: float = 0.0, *, sdf: SdfFn | None = None,
              texture: str | None = None, texture_weights=None, albedo: np.ndarray | None = None,
              material: Callable | None = None, shape: str = "full") -> PlaneSurface:
        """A (slanted) plane ``d = a + b (x0 - cx) + c (y0 - cy)`` over `bbox`, cut to ``sdf >= 0``."""
        rig = self.rig
        if abs(b) + abs(c) > self.max_slope * (1 + 1e-6):
            raise ValueError(f"plane {name!r} is too steep for this view grid: |b| + |c| = {abs(b) + abs(c):.3g} "
                             f"> {self.max_slope:.3g}")
        x0, y0, ox, oy = self._grid(bbox)
        d = a + b * (x0 - rig.cx) + c * (y0 - rig.cy)
        if albedo is not None:
            kind = "given"
        else:
            if material is not None:
                kind = getattr(material, "__name__", "material")

                def make(h, w):
                    return material(self.texture_rng(), h, w, self.scale)
            else:
                kind = None

                def make(h, w):
                    nonlocal kind
                    tex, kind = self._texture(h, w, kind=texture, weights=texture_weights)
                    return tex
            albedo = self._on_plane(x0, y0, d, make) if (b or c) else make(*x0.shape)
        rad = np.ascontiguousarray(albedo * self._shading(x0, y0, d)[..., None], np.float32)
        alpha = self._alpha(x0, y0, sdf)
        lo, hi = float(d.min()), float(d.max())
        surf = PlaneSurface(
            name=name, bbox=tuple(float(v) for v in bbox), d_range=(lo, hi), a=float(a), b=float(b), c=float(c),
            cx=rig.cx, cy=rig.cy, texture=Canvas(rad, ox, oy, self.scale),
            alpha=None if alpha is None else Canvas(alpha[..., None], ox, oy, self.scale),
        )
        info = {"type": "slanted_plane" if (b or c) else "plane", "name": name, "shape": shape,
                "texture": kind, "disparity": [lo, hi]}
        return self._record(surf, info)

    def height(self, name: str, bbox, fn: Callable[[np.ndarray, np.ndarray], np.ndarray], *,
               sdf: SdfFn | None = None, texture: str | None = None, texture_weights=None,
               albedo_fn=None, material: Callable | None = None, shape: str = "full") -> HeightSurface:
        """A height field ``d = fn(x0, y0)`` over `bbox`, cut to ``sdf >= 0``.

        The relief is flattened about its mean if needed so that ``|grad d| * max|(du, dv)| <= 0.85``
        (one intersection per ray in every view: no self-occlusion inside one height field).
        """
        x0, y0, ox, oy = self._grid(bbox)
        d = np.asarray(fn(x0, y0), np.float64)
        alpha = self._alpha(x0, y0, sdf)
        inside = np.ones(d.shape, bool) if alpha is None else alpha > 0
        gy, gx = np.gradient(d, 1.0 / self.scale)
        g = float(np.hypot(gx, gy)[inside].max()) if inside.any() else 0.0
        vc, uc = self.rig.centre
        reach = max(np.hypot(vc, uc), 1.0)  # largest |(du, dv)| of the grid (a corner view)
        limit = 0.85 / reach  # |grad h . (du, dv)| < 1 in every view: one root per ray
        if g > limit:
            mean = float(d[inside].mean())
            k = limit / g
            d = mean + (d - mean) * k
            gx, gy = gx * k, gy * k
        d = np.clip(d, self.dmin, self.dmax)
        if albedo_fn is not None:
            albedo, kind = albedo_fn(x0, y0, d), "given"
        elif material is not None:
            albedo, kind = material(self.texture_rng(), *x0.shape, self.scale), getattr(material, "__name__", "material")
        else:
            albedo, kind = self._texture(*x0.shape, kind=texture, weights=texture_weights)
        rad = np.ascontiguousarray(albedo * self._shading(x0, y0, d)[..., None], np.float32)
        a = np.ones(d.shape, np.float32) if alpha is None else alpha
        fld = np.ascontiguousarray(np.stack([d, gx, gy, a], -1), np.float32)
        lo, hi = float(d[inside].min()), float(d[inside].max())
        surf = HeightSurface(
            name=name, bbox=tuple(float(v) for v in bbox), d_range=(lo, hi), field_=Canvas(fld, ox, oy, self.scale),
            texture=Canvas(rad, ox, oy, self.scale), has_alpha=alpha is not None,
        )
        return self._record(surf, {"type": "height_field", "name": name, "shape": shape, "texture": kind,
                                   "disparity": [lo, hi]})

    def sphere(self, name: str, px: float, py: float, d_centre: float, r_px: float, *, elongation: float = 1.0,
               texture: str | None = None, texture_weights=None) -> SphereSurface | None:
        """A sphere whose centre projects to (px, py) at disparity `d_centre`, of image radius ~`r_px`,
        stretched `elongation` times along the optical axis (more relief in disparity).

        The elongation is reduced so that the front stays inside the disparity range; returns None
        when even a sphere does not fit.
        """
        rig = self.rig
        z = float(rig.depth(d_centre))
        radius = r_px * z / rig.f_px
        z_front = float(rig.depth(self.dmax))
        elongation = float(min(elongation, 0.98 * (z - z_front) / radius)) if z > z_front else 0.0
        if elongation < 1.0:
            return None
        rz = radius * elongation
        centre = ((px - rig.cx) * z / rig.f_px, (py - rig.cy) * z / rig.f_px, z)
        lo, hi = float(rig.disparity(z + rz)), float(rig.disparity(z - rz))
        if lo < self.dmin:
            return None
        # X / Z over the box |X - Sx| <= R, |Z - z| <= Rz is extreme at its corners
        xs = [(centre[0] + sx * radius) / (z + sz * rz) for sx in (-1, 1) for sz in (-1, 1)]
        ys = [(centre[1] + sy * radius) / (z + sz * rz) for sy in (-1, 1) for sz in (-1, 1)]
        bbox = (rig.cx + rig.f_px * min(xs) - 2, rig.cx + rig.f_px * max(xs) + 2,
                rig.cy + rig.f_px * min(ys) - 2, rig.cy + rig.f_px * max(ys) + 2)
        tex_scale = max(r_px * self.scale, 8.0)  # canvas px per radian
        h, w = int(np.ceil(np.pi * tex_scale)) + 2, int(np.ceil(2 * np.pi * tex_scale)) + 2
        albedo, kind = self._texture(h, w, kind=texture, weights=texture_weights)
        surf = SphereSurface(
            name=name, bbox=bbox, d_range=(lo, hi), rig=rig, centre=centre,
            radius=radius, elongation=elongation, texture=Canvas(albedo, 0.0, 0.0, tex_scale), light=self.light,
            ambient=self.ambient,
        )
        return self._record(surf, {"type": "sphere", "name": name, "texture": kind, "disparity": [lo, hi],
                                   "centre_px": [float(px), float(py)], "radius_px": float(r_px),
                                   "elongation": elongation})


# ---------------------------------------------------------------------------------------------------
# benchmark family
# ---------------------------------------------------------------------------------------------------

def _random_shape(rng, cx, cy, r):
    kind = str(rng.choice(["disk", "ellipse", "rect", "star", "ring", "triangle"]))
    th = rng.uniform(0, np.pi)
    if kind == "disk":
        return kind, shapes.disk(cx, cy, r)
    if kind == "ellipse":
        return kind, shapes.ellipse(cx, cy, r, r * rng.uniform(0.3, 0.9), th)
    if kind == "rect":
        return kind, shapes.rect(cx, cy, r, r * rng.uniform(0.3, 1.0), th, corner=r * rng.uniform(0, 0.3))
    if kind == "star":
        return kind, shapes.star(cx, cy, r, int(rng.integers(3, 9)), rng.uniform(0.15, 0.45), th)
    if kind == "ring":
        return kind, shapes.ring(cx, cy, r, r * rng.uniform(0.35, 0.75))
    return kind, shapes.polygon([(cx + r * np.cos(th + k * 2 * np.pi / 3), cy + r * np.sin(th + k * 2 * np.pi / 3))
                                 for k in range(3)])


def benchmark_scene(b: SceneBuilder) -> None:
    """Mixed HCI-like scene: a background (plane, slanted plane or relief), maybe a floor, and 4-10
    objects (cut-out planes, slanted panels, spheres, bumps, thin bars, fences) at random depths."""
    rng, rig = b.rng, b.rig
    H, W = rig.height, rig.width
    n = float(min(H, W))
    span = b.span
    # background
    base = b.dmin + rng.uniform(0.0, 0.15) * span
    kind = str(rng.choice(["plane", "slanted", "relief"], p=[0.35, 0.35, 0.3]))
    if kind == "plane":
        b.plane("background", b.frame, base)
    elif kind == "slanted":
        # tilt so that the frame spans up to 25 % of the range above `base`
        t = rng.uniform(0.05, 0.25) * span
        ang = rng.uniform(0, 2 * np.pi)
        gx, gy = b.clamp_slope(np.cos(ang) * t / W, np.sin(ang) * t / H)
        a = base + abs(gx) * W / 2 + abs(gy) * H / 2
        b.plane("background", b.frame, a, gx, gy)
    else:
        amp = rng.uniform(0.05, 0.3) * span
        seed_field = noise(rng, 64, 64, 1.0, feature_px=6.0, octaves=3)
        f = Canvas(seed_field[..., None], -b.pad - 8, -b.pad - 8, 64.0 / (max(H, W) + 2 * b.pad + 16))

        def relief(x0, y0, f=f, base=base, amp=amp):
            return base + amp * f.sample(x0.astype(np.float32), y0.astype(np.float32))[..., 0]

        b.height("background", b.frame, relief)
    # floor: a slanted plane rising towards the bottom of the image
    if rng.random() < 0.35:
        horizon = rng.uniform(0.45, 0.75) * H
        top = b.dmin + rng.uniform(0.35, 0.65) * span
        c = min((top - base) / max(H - horizon, 1.0), b.max_slope)
        b.plane("floor", b.frame, base + c * (rig.cy - horizon), 0.0, c)
    # objects
    n_obj = int(rng.integers(4, 11))
    ds = np.sort(rng.uniform(b.dmin + 0.25 * span, b.dmax, n_obj))
    ds[-1] = b.dmax - rng.uniform(0, 0.05) * span  # the nearest object reaches the top of the range
    for k, d in enumerate(ds):
        kind = str(rng.choice(["shape", "panel", "sphere", "bump", "bars", "fence"],
                              p=[0.3, 0.14, 0.18, 0.14, 0.16, 0.08]))
        cx, cy = rng.uniform(0.05, 0.95) * W, rng.uniform(0.05, 0.95) * H
        r = n * rng.uniform(0.06, 0.22)
        name = f"object{k}"
        if kind == "shape":
            shape, sdf = _random_shape(rng, cx, cy, r)
            R = 1.45 * r  # every shape of `_random_shape` lies within 1.42 r of its centre
            b.plane(name, (cx - R, cx + R, cy - R, cy + R), d, sdf=sdf, shape=shape)
        elif kind == "panel":
            shape, sdf = _random_shape(rng, cx, cy, r)
            g = rng.uniform(0.2, 0.5) * span / r  # slope: tilt spanning up to +-0.5 span over the object
            ang = rng.uniform(0, 2 * np.pi)
            gx, gy = g * np.cos(ang), g * np.sin(ang)
            reach = (abs(gx) + abs(gy)) * 1.45 * r  # largest change of d from the panel's centre
            if 2 * reach >= 0.9 * span:
                gx, gy, reach = gx * 0.45 * span / reach, gy * 0.45 * span / reach, 0.45 * span
            k = min(1.0, b.max_slope / max(abs(gx) + abs(gy), 1e-12))  # every view sees its front side
            gx, gy, reach = gx * k, gy * k, reach * k
            a_c = float(np.clip(d, b.dmin + reach, b.dmax - reach))
            a = a_c - gx * (cx - rig.cx) - gy * (cy - rig.cy)  # the plane's d at the image centre
            R = 1.45 * r
            b.plane(name, (cx - R, cx + R, cy - R, cy + R), a, gx, gy, sdf=sdf, shape=shape)
        elif kind == "sphere":
            if b.sphere(name, cx, cy, d, r, elongation=float(np.exp(rng.uniform(0, np.log(8))))) is None:
                b.plane(name, (cx - r, cx + r, cy - r, cy + r), d, sdf=shapes.disk(cx, cy, r), shape="disk")
        elif kind == "bump":
            amp = rng.uniform(0.1, 0.4) * span * rng.choice([-1, 1])
            top = d if amp > 0 else d - amp
            rx, ry = r, r * rng.uniform(0.5, 1.0)
            th = rng.uniform(0, np.pi)

            def bump(x0, y0, cx=cx, cy=cy, rx=rx, ry=ry, th=th, top=top, amp=amp):
                u = ((x0 - cx) * np.cos(th) + (y0 - cy) * np.sin(th)) / rx
                v = (-(x0 - cx) * np.sin(th) + (y0 - cy) * np.cos(th)) / ry
                rho2 = np.minimum(u * u + v * v, 1.0)
                return top - amp + amp * (1 - rho2) ** 2

            b.height(name, (cx - r, cx + r, cy - r, cy + r), bump, sdf=shapes.ellipse(cx, cy, rx, ry, th),
                     shape="ellipse")
        elif kind == "bars":
            m = int(rng.integers(1, 5))
            th = rng.uniform(0, np.pi)
            length = n * rng.uniform(0.3, 0.9)
            for j in range(m):
                wid = rng.uniform(0.35, 2.0)  # half width, px: down to sub-pixel
                ox, oy = cx + j * rng.uniform(4, 12) * np.sin(th), cy - j * rng.uniform(4, 12) * np.cos(th)
                L = length / 2
                bb = (ox - L - 2, ox + L + 2, oy - L - 2, oy + L + 2)
                b.plane(f"{name}.bar{j}", bb, d - j * 0.02 * span, sdf=shapes.rect(ox, oy, L, wid, th),
                        shape="thin_bar", texture_weights={"fbm": 0.5, "flat": 0.3, "pattern": 0.2})
        else:  # fence: a lattice of thin bars in one plane
            step = rng.uniform(8, 24)
            wid = rng.uniform(0.5, 2.0)
            th = rng.uniform(0, np.pi)
            R = r * 1.5
            b.plane(name, (cx - R, cx + R, cy - R, cy + R), d, sdf=shapes.lattice(cx, cy, R, step, wid, th),
                    shape="fence", texture_weights={"fbm": 0.5, "flat": 0.5})

