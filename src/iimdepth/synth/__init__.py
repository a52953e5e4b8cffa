"""Synthetic light fields with exact ground-truth disparity (HCI convention), deterministic per seed.

>>> from iimdepth.synth import generate
>>> lf = generate(0, size=64, views=5)
>>> lf.views.shape, lf.disparity.shape
((5, 5, 64, 64, 3), (64, 64))

A scene is a set of surfaces in *disparity space* (see `iimdepth.synth.camera`): planes (fronto-parallel
or slanted, cut to shapes, thin bars and fences), spheres and smooth height fields, textured with
procedural patterns or scikit-image's sample photographs and shaded (Lambertian, one directional light
plus ambient). Each view is ray-cast: per sample the nearest surface wins, on an ``s x s`` supersampling
grid box-filtered to the pixel. Radiance depends on the surface point only, so the GT disparity warps
every view onto the centre view exactly except at occlusions, image borders and sensor noise.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from iimdepth.errors import InputError
from iimdepth.lightfield import LightField

FAMILIES = ("benchmark", "specimen", "fluorescent")

__all__ = ["generate", "FAMILIES", "add_sensor_noise", "noise_level", "contact_sheet"]


def __getattr__(name: str):
    # light re-exports (imported on first use)
    if name in ("add_sensor_noise", "noise_level"):
        from iimdepth.synth import compose

        return getattr(compose, name)
    if name == "contact_sheet":
        from iimdepth.synth.contact import contact_sheet

        return contact_sheet
    raise AttributeError(name)


def _check_size(size) -> tuple[int, int]:
    if isinstance(size, (int, np.integer)) and not isinstance(size, bool):
        h = w = int(size)
    elif isinstance(size, Sequence) and not isinstance(size, str) and len(size) == 2 and all(
        isinstance(s, (int, np.integer)) and not isinstance(s, bool) for s in size
    ):
        h, w = int(size[0]), int(size[1])
    else:
        raise InputError(f"size must be an integer or a pair of integers (height, width), got {size!r}")
    if h < 16 or w < 16 or h > 8192 or w > 8192:
        raise InputError(f"size must be between 16 and 8192 pixels per side, got {h}x{w}")
    return h, w


def _check_views(views) -> tuple[int, int]:
    if isinstance(views, (int, np.integer)) and not isinstance(views, bool):
        n_v = n_u = int(views)
    elif isinstance(views, Sequence) and not isinstance(views, str) and len(views) == 2 and all(
        isinstance(s, (int, np.integer)) and not isinstance(s, bool) for s in views
    ):
        n_v, n_u = int(views[0]), int(views[1])
    else:
        raise InputError(f"views must be an odd integer or a pair of odd integers, got {views!r}")
    for n in (n_v, n_u):
        if n < 1 or n % 2 == 0 or n > 31:
            raise InputError(f"views must be odd and between 1 and 31 (the grid has a centre view), got {views!r}")
    return n_v, n_u


def generate(
    seed: int, *, size: int | tuple[int, int] = 512, views: int | tuple[int, int] = 9,
    disparity_range: tuple[float, float] = (-3.0, 3.0), family: str = "benchmark",
    noise_sigma: float | None = None, supersample: int = 2, progress: bool = False,
) -> LightField:
    """Render a random scene of `family` as a light field with exact centre-view GT.

    Parameters
    ----------
    seed : int
        Fixes the scene, its textures, light and noise (same seed and arguments: identical output).
    size : int or (int, int)
        View size ``H`` (= ``W``) or ``(H, W)`` in pixels.
    views : int or (int, int)
        View grid ``V`` (= ``U``) or ``(V, U)``; odd, so that there is a centre view.
    disparity_range : (float, float)
        ``(d_min, d_max)`` in pixels per view step; every surface lies inside it and the scene spans most
        of it (the far background near ``d_min``, the nearest object near ``d_max``).
    family : {"benchmark", "specimen", "fluorescent"}
        ``"benchmark"``: mixed HCI-like scenes. ``"specimen"``: microscope-like opaque textured reliefs (a
        gear, a chip with pads and bond wires, a seed pod) over a slide, under a narrow depth range.
        ``"fluorescent"``: translucent self-luminous cells, filaments and puncta over a dark background
        (`iimdepth.synth.fluorescent`; GT NaN on the background).
    noise_sigma : float, optional
        Sensor noise standard deviation at full white (in [0, 1] units); the variance is
        ``noise_sigma**2 * (0.2 + 0.8 * I)`` (read plus shot noise), independent per view. ``None`` draws
        it from the seed in [0.002, 0.012]; ``0`` gives noise-free views.
    supersample : int
        Samples per pixel side (anti-aliasing); 1 to 4.
    progress : bool
        Show a progress bar over the views.

    Returns
    -------
    LightField
        ``views`` (V, U, H, W, 3) float32 in [0, 1]; ``disparity`` (H, W) at the centre view's pixel
        centres; ``depth`` (H, W) in metres; ``meta``: ``params`` (HCI cfg sections for
        `iimdepth.io.hci.write_hci`), ``scene`` (family, seed, surfaces, light, noise), ``visible``
        ((H, W) bool: centre pixels seen unoccluded in every view), ``depth_unit`` ("m").

    Raises
    ------
    InputError
        For a bad argument (the message names it).
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"seed must be a non-negative integer, got {seed!r}")
    h, w = _check_size(size)
    n_v, n_u = _check_views(views)
    try:
        d_lo, d_hi = (float(v) for v in disparity_range)
    except (TypeError, ValueError):
        raise InputError(f"disparity_range must be a pair of numbers (min, max), got {disparity_range!r}") from None
    if not (np.isfinite(d_lo) and np.isfinite(d_hi) and d_lo < d_hi):
        raise InputError(f"disparity_range must be two finite numbers with min < max, got {disparity_range!r}")
    if max(abs(d_lo), abs(d_hi)) > 50:
        raise InputError(f"disparity_range must lie within -50..50 px, got {disparity_range!r}")
    if family not in FAMILIES:
        raise InputError(f"family must be one of {', '.join(FAMILIES)}, got {family!r}")
    if noise_sigma is not None:
        if isinstance(noise_sigma, bool) or not isinstance(noise_sigma, (int, float, np.floating, np.integer)) \
                or not np.isfinite(noise_sigma) or not 0 <= noise_sigma <= 0.5:
            raise InputError(f"noise_sigma must be a number in [0, 0.5] or None, got {noise_sigma!r}")
    if isinstance(supersample, bool) or not isinstance(supersample, (int, np.integer)) or not 1 <= supersample <= 4:
        raise InputError(f"supersample must be an integer from 1 to 4, got {supersample!r}")

    from iimdepth.synth.compose import render_scene

    return render_scene(
        int(seed), (h, w), (n_v, n_u), (d_lo, d_hi), family, noise_sigma, int(supersample), progress=progress
    )
