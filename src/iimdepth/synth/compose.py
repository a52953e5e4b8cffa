"""Scene -> light field: rig, scene family, rendering of every view, GT, visibility and noise."""

from __future__ import annotations

import numpy as np

from iimdepth.lightfield import LightField
from iimdepth.synth.camera import make_rig
from iimdepth.synth.render import cast, dominant, render_view
from iimdepth.synth.scenes import SceneBuilder, benchmark_scene

#: depth_spread of `make_rig` per family (large: narrow depth range)
_SPREAD = {"benchmark": 3.0, "specimen": 25.0, "fluorescent": 25.0}


def build_scene(seed, size, grid, d_range, family, supersample):
    """The rig and the `SceneBuilder` holding the surfaces of scene `seed`."""
    h, w = size
    rng = np.random.default_rng([seed, 0x51A7])
    focus = float(rng.uniform(3.0, 10.0)) if family == "benchmark" else float(rng.uniform(0.05, 0.2))
    rig = make_rig(h, w, grid[0], grid[1], d_range, focus_distance_m=focus, depth_spread=_SPREAD[family])
    b = SceneBuilder(rig, rng, d_range, supersample)
    if family == "benchmark":
        benchmark_scene(b)
    elif family == "fluorescent":
        from iimdepth.synth.fluorescent import fluorescent_scene

        fluorescent_scene(b)
    else:
        from iimdepth.synth.specimens import specimen_scene

        specimen_scene(b)
    b.surfaces.sort(key=lambda s: s.d_range[1])  # far first: fewer overwritten samples
    return rig, b


def visibility(surfaces, rig, disparity: np.ndarray, *, tol: float = 1e-3) -> np.ndarray:
    """Centre pixels whose surface point is the nearest hit in every view (not occluded anywhere)."""
    h, w = disparity.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    vis = np.isfinite(disparity)
    d = np.where(vis, disparity, 0).astype(np.float32)
    for _, _, dv, du in rig.offsets():
        if du == 0 and dv == 0:
            continue
        hit = cast(surfaces, xx - d * np.float32(du), yy - d * np.float32(dv), du, dv)
        vis &= hit <= d + np.float32(tol)
    return vis


def noise_level(seed: int, noise_sigma: float | None = None) -> float:
    """The sensor noise of scene `seed`: `noise_sigma`, or drawn from the seed in [0.002, 0.012]."""
    if noise_sigma is not None:
        return float(noise_sigma)
    return float(np.random.default_rng([seed, 0x0152]).uniform(0.002, 0.012))


def add_sensor_noise(views: np.ndarray, sigma: float, seed: int, *, out: np.ndarray | None = None) -> np.ndarray:
    """Read plus shot noise of std ``sigma * sqrt(0.2 + 0.8 I)``, independent per view, clipped to [0, 1].

    Deterministic in `seed`: ``generate(seed)`` equals ``add_sensor_noise(generate(seed, noise_sigma=0).views,
    noise_level(seed), seed)``.
    """
    out = np.array(views, np.float32, copy=True) if out is None else out
    if sigma > 0:
        rng = np.random.default_rng([seed, 0x0153])
        flat = out.reshape((-1,) + out.shape[-3:])
        for img in flat:
            std = np.float32(sigma) * np.sqrt(np.float32(0.2) + np.float32(0.8) * np.clip(img, 0, 1))
            img += std * rng.standard_normal(img.shape, dtype=np.float32)
    np.clip(out, 0, 1, out=out)
    return out


def render_scene(seed, size, grid, d_range, family, noise_sigma, supersample, *, progress=False) -> LightField:
    rig, b = build_scene(seed, size, grid, d_range, family, supersample)
    h, w = size
    n_v, n_u = grid
    views = np.empty((n_v, n_u, h, w, 3), np.float32)
    offsets = rig.offsets()
    it = offsets
    if progress:
        from tqdm import tqdm

        it = tqdm(offsets, desc=f"render scene {seed}", unit="view")
    composite = "additive" if b.additive else "nearest"
    for v, u, dv, du in it:
        views[v, u] = render_view(b.surfaces, rig, du, dv, supersample=supersample, composite=composite)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    if b.additive:  # translucent: the dominant emitter's disparity, none on the background glow
        from iimdepth.synth.fluorescent import DOMINANT_SHARE

        disp, ids, share = dominant(b.surfaces, xx, yy)
        background = np.isin(ids, [k for k, s in enumerate(b.surfaces) if s.info.get("background")] + [-1])
        disp = np.where(background, np.nan, disp).astype(np.float32)
        vis = ~background & (share >= DOMINANT_SHARE)
    else:
        disp, ids = cast(b.surfaces, xx, yy, 0, 0, with_ids=True)
        if not np.isfinite(disp).all():  # pragma: no cover - every family has a full background
            raise RuntimeError("synthetic scene leaves centre pixels without a surface")
        vis = visibility(b.surfaces, rig, disp)
    depth = rig.depth(disp).astype(np.float32)

    sigma = noise_level(seed, noise_sigma)
    np.clip(views, 0, 1, out=views)
    add_sensor_noise(views, sigma, seed, out=views)

    scene = {
        "family": family, "seed": int(seed), "noise_sigma": sigma, "supersample": int(supersample),
        "disparity_range": [float(d_range[0]), float(d_range[1])],
        "light": list(b.light), "ambient": b.ambient, "surfaces": b.items,
        "visible_fraction": float(vis.mean()), "gt_fraction": float(np.isfinite(disp).mean()),
    }
    params = rig.params(
        scene=f"synth_{family}_{seed:06d}", disp_min=float(np.nanmin(disp)), disp_max=float(np.nanmax(disp)),
        frustum_disp_min=float(d_range[0]), frustum_disp_max=float(d_range[1]), seed=int(seed), family=family,
    )
    meta = {"source": f"iimdepth.synth.generate(seed={seed}, family={family!r})", "format": "synthetic",
            "params": params, "scene": scene, "visible": vis, "surface_ids": ids, "depth_unit": "m"}
    return LightField(views=views, disparity=disp.astype(np.float32), depth=depth, meta=meta)
