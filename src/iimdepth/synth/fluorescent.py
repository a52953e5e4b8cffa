"""The fluorescent family: translucent, self-luminous structures over a dark background.

What a fluorescence light-field microscope records (the antleg capture of ``../shared/data/lfm``): a
nearly black background with a faint out-of-focus glow, and structures that emit light rather than
reflect it -- cells with a granular cytoplasm and a dimmer nucleus, filaments (axons, hairs, fibres)
running through the depth range, and small bright puncta (vesicles, beads). They are translucent:
nothing occludes, a structure behind another shines through it, so the renderer *adds* the
radiance of every surface a ray meets (`iimdepth.synth.render.render_view` with
``composite="additive"``) and nothing is shaded (emission, no Lambertian light).

Ground truth. A pixel that sees several emitters has no single disparity; the GT is the disparity of
the surface that contributes the most radiance at the pixel centre (`iimdepth.synth.render.dominant`),
and NaN where that is the background glow (the metrics ignore non-finite GT pixels: a black,
textureless background has no depth, as the pipeline's dark-field rule says). ``meta['visible']`` marks
the pixels whose dominant surface carries at least `DOMINANT_SHARE` of their radiance.
"""

from __future__ import annotations

import numpy as np

from iimdepth.synth import shapes
from iimdepth.synth.scenes import SceneBuilder
from iimdepth.synth.textures import noise

#: The dominant surface's share of a pixel's radiance above which its GT is unambiguous (``visible``).
DOMINANT_SHARE = 0.75


def _grey(t: np.ndarray, level: float) -> np.ndarray:
    return np.repeat((np.float32(level) * t)[..., None], 3, axis=-1).astype(np.float32)


def _emission(name, level, feature_px, floor, octaves=3):
    """A grey emission texture: `level` times fractal noise of `feature_px` mapped onto [floor, 1]."""
    def make(rng, h, w, scale):
        t = noise(rng, h, w, scale, feature_px=feature_px, octaves=octaves)
        return _grey(floor + (1 - floor) * t, level)

    make.__name__ = name
    return make


def _filament_sdf(cx, cy, th, half_len, amp, freq, phase, half_width):
    """A sinuous filament: the band within `half_width` of ``v = amp sin(freq u + phase)``, |u| <= half_len."""
    c, s = np.cos(th), np.sin(th)

    def f(x0, y0):
        u = (x0 - cx) * c + (y0 - cy) * s
        v = -(x0 - cx) * s + (y0 - cy) * c
        off = v - amp * np.sin(freq * u + phase)
        slope = amp * freq * np.cos(freq * u + phase)
        across = half_width - np.abs(off) / np.sqrt(1 + slope * slope)
        return np.minimum(across, half_len - np.abs(u))
    return f


def fluorescent_scene(b: SceneBuilder) -> None:
    """Compose a fluorescent scene: a faint background glow, 1-4 cells, 3-9 filaments, 10-60 puncta."""
    rng, rig = b.rng, b.rig
    b.emissive = True
    b.additive = True
    W, H = rig.width, rig.height
    n = float(min(H, W))
    span = b.span
    # the out-of-focus glow at the far end of the range (left without GT: see the module docstring)
    glow = _emission("glow", float(rng.uniform(0.01, 0.05)), float(rng.uniform(0.15, 0.4)) * n, 0.2, octaves=2)
    b.plane("background", b.frame, b.dmin, material=glow, shape="full")
    b.items[-1]["background"] = True
    # cells: translucent domes, granular cytoplasm and a dimmer nucleus
    for k in range(int(rng.integers(1, 5))):
        cx, cy = rng.uniform(0.15, 0.85) * W, rng.uniform(0.15, 0.85) * H
        ra, rb = n * rng.uniform(0.1, 0.22), n * rng.uniform(0.07, 0.16)
        th = rng.uniform(0, np.pi)
        base = b.dmin + rng.uniform(0.15, 0.6) * span
        top = min(base + rng.uniform(0.1, 0.3) * span, b.dmax)
        nx, ny, nr = rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(0.3, 0.45)
        level = float(rng.uniform(0.2, 0.5))
        c, s = np.cos(th), np.sin(th)

        def dome(x0, y0, cx=cx, cy=cy, ra=ra, rb=rb, c=c, s=s, base=base, top=top):
            u = ((x0 - cx) * c + (y0 - cy) * s) / ra
            v = (-(x0 - cx) * s + (y0 - cy) * c) / rb
            return base + (top - base) * (1 - np.minimum(u * u + v * v, 1.0))

        cyto = _emission("cytoplasm", level, float(rng.uniform(0.8, 2.5)), 0.25)

        def cell_albedo(x0, y0, d, cx=cx, cy=cy, ra=ra, rb=rb, c=c, s=s, nx=nx, ny=ny, nr=nr, cyto=cyto):
            tex = cyto(b.texture_rng(), *x0.shape, b.scale)
            u = ((x0 - cx) * c + (y0 - cy) * s) / ra - nx
            v = (-(x0 - cx) * s + (y0 - cy) * c) / rb - ny
            nucleus = np.hypot(u, v) < nr
            return np.where(nucleus[..., None], np.float32(0.45) * tex, tex).astype(np.float32)

        R = max(ra, rb) + 2
        b.height(f"cell{k}", (cx - R, cx + R, cy - R, cy + R), dome, sdf=shapes.ellipse(cx, cy, ra, rb, th),
                 albedo_fn=cell_albedo, shape="cell")
    # filaments: sinuous bands on slanted planes (their depth changes along them), beaded emission
    for k in range(int(rng.integers(3, 10))):
        cx, cy = rng.uniform(0.1, 0.9) * W, rng.uniform(0.1, 0.9) * H
        th = rng.uniform(0, np.pi)
        half_len = n * rng.uniform(0.25, 0.6)
        half_width = float(rng.uniform(0.5, 2.0))
        amp, freq = n * rng.uniform(0.0, 0.08), rng.uniform(0.5, 3.0) * 2 * np.pi / (2 * half_len)
        d_mid = b.dmin + rng.uniform(0.25, 0.9) * span
        rise = rng.uniform(-0.35, 0.35) * span / half_len  # slope along the filament
        gx, gy = b.clamp_slope(rise * np.cos(th), rise * np.sin(th))
        reach = (abs(gx) + abs(gy)) * half_len
        d_mid = float(np.clip(d_mid, b.dmin + 0.1 * span + reach, b.dmax - reach))
        a = d_mid - gx * (cx - rig.cx) - gy * (cy - rig.cy)
        beads = _emission("filament", float(rng.uniform(0.4, 1.0)), float(rng.uniform(1.0, 4.0)), 0.3)
        R = half_len + amp + half_width + 2
        b.plane(f"filament{k}", (cx - R, cx + R, cy - R, cy + R), a, gx, gy,
                sdf=_filament_sdf(cx, cy, th, half_len, amp, freq, rng.uniform(0, 2 * np.pi), half_width),
                material=beads, shape="filament")
    # puncta: small bright dots at every depth
    for k in range(int(rng.integers(10, 61))):
        px, py = rng.uniform(0.02, 0.98) * W, rng.uniform(0.02, 0.98) * H
        r = float(rng.uniform(0.6, 2.0))
        d = b.dmin + rng.uniform(0.1, 1.0) * span
        spot = _emission("punctum", float(rng.uniform(0.3, 1.0)), 1.0, 0.7, octaves=1)
        b.plane(f"punctum{k}", (px - r - 1, px + r + 1, py - r - 1, py + r + 1), d, sdf=shapes.disk(px, py, r),
                material=spot, shape="disk")
