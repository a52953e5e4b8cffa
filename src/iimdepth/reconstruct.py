"""3-D reconstruction: depth map -> coloured point cloud, densified by surface subdivision; renders.

* `point_cloud` lays one point per valid pixel of an (H, W, 3) coordinate map (from
  ``optics.backproject``), coloured by the centre view, with normals from the grid.
* `subdivide` densifies the surface the way the paper does ("surface subdivision point interpolation",
  10-20x the points): each level applies the regular-grid Catmull-Clark rule (uniform cubic B-spline
  subdivision, separable: a new vertex is ``(p[k-1] + 6 p[k] + p[k+1]) / 8``, a new edge point
  ``(p[k] + p[k+1]) / 2``) to positions and colours, so the grid grows from H x W to (2H-1) x (2W-1)
  per level; 2 levels give about 16x the points. All weights are positive, so the same operator applied
  to z^2 gives the spread of depth under each new point's support: points whose support straddles a
  depth discontinuity (spread above ``edge_threshold``) or an invalid pixel are dropped instead of
  being smeared across the jump ("flying pixels").
* `render` splats a cloud into an RGB image from a viewpoint (orthographic, z-buffered, Lambert-shaded
  by the normals); `render_views` gives the three standard viewpoints of the reports.
"""

from __future__ import annotations

import math

import numpy as np

from iimdepth.errors import InputError
from iimdepth.io.ply import PointCloud
from iimdepth.threads import ordered_map

__all__ = ["PointCloud", "point_cloud", "subdivide", "render", "render_views", "VIEWPOINTS", "grid_normals"]

#: name -> (azimuth_deg, elevation_deg). Elevation 90 looks straight along +z (the microscope's view).
VIEWPOINTS: dict[str, tuple[float, float]] = {
    "top": (0.0, 90.0),
    "oblique": (-30.0, 50.0),
    "side": (-10.0, 15.0),
}


def _check_inputs(xyz: np.ndarray, image: np.ndarray, mask: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    xyz = np.asarray(xyz)
    if xyz.ndim != 3 or xyz.shape[2] != 3 or min(xyz.shape[:2]) < 2:
        raise InputError(f"xyz must be an (H, W, 3) coordinate map with H, W >= 2, got shape {xyz.shape}")
    image = np.asarray(image)
    if image.ndim == 2:
        image = image[..., None]
    if image.ndim != 3 or image.shape[:2] != xyz.shape[:2] or image.shape[2] not in (1, 3):
        raise InputError(f"image must be (H, W), (H, W, 1) or (H, W, 3) matching xyz {xyz.shape[:2]}, "
                         f"got shape {image.shape}")
    if image.shape[2] == 1:
        image = np.repeat(image, 3, axis=2)
    if image.dtype == np.uint8:
        image = image.astype(np.float32) / 255.0
    image = np.clip(np.nan_to_num(image.astype(np.float32)), 0.0, 1.0)
    valid = np.all(np.isfinite(xyz), axis=2)
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != xyz.shape[:2]:
            raise InputError(f"mask must be (H, W) = {xyz.shape[:2]}, got shape {mask.shape}")
        valid &= mask.astype(bool)
    return xyz.astype(np.float64), image, valid


def grid_normals(xyz: np.ndarray) -> np.ndarray:
    """Unit normals of an (H, W, 3) surface grid (cross product of the grid tangents), facing -z."""
    xyz = np.asarray(xyz, np.float64)
    dy = np.gradient(xyz, axis=0)
    dx = np.gradient(xyz, axis=1)
    n = np.cross(dx, dy)
    norm = np.linalg.norm(n, axis=2, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = np.where(norm > 0, n / norm, np.array([0.0, 0.0, -1.0]))
    flip = n[..., 2] > 0  # towards the viewer (z decreases towards the viewer)
    n[flip] *= -1
    return np.nan_to_num(n, nan=0.0).astype(np.float32)


def _to_u8(rgb: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)


def point_cloud(xyz: np.ndarray, image: np.ndarray, *, mask: np.ndarray | None = None, unit: str = "") -> PointCloud:
    """One point per valid pixel of `xyz` (finite and inside `mask`), coloured by `image`.

    Parameters
    ----------
    xyz : ndarray (H, W, 3)
        Coordinates per pixel, e.g. ``optics.backproject(disparity)``.
    image : ndarray (H, W[, C])
        Colours (float in [0, 1] or uint8), usually the centre view.
    mask : ndarray (H, W) of bool, optional
        Pixels to keep.
    unit : str
        Unit of the coordinates (recorded, written into the PLY header as a comment).

    Examples
    --------
    >>> import numpy as np
    >>> xyz = np.dstack(np.meshgrid(np.arange(4.0), np.arange(3.0)) + [np.zeros((3, 4))])
    >>> len(point_cloud(xyz, np.ones((3, 4))))
    12
    """
    xyz64, image, valid = _check_inputs(xyz, image, mask)
    normals = grid_normals(np.where(valid[..., None], xyz64, np.nanmean(xyz64[valid], axis=0) if valid.any() else 0))
    return PointCloud(points=xyz64[valid].astype(np.float32), colours=_to_u8(image[valid]),
                      normals=normals[valid], unit=unit)


def _subdivide_axis(a: np.ndarray, axis: int) -> np.ndarray:
    """One level of uniform cubic B-spline (Catmull-Clark on a regular grid) subdivision along `axis`.

    n samples -> 2n - 1: even outputs are vertex points (1, 6, 1) / 8 (the end points are kept), odd
    outputs are edge midpoints. Weights are positive and sum to one.
    """
    a = np.moveaxis(a, axis, 0)
    n = a.shape[0]
    out = np.empty((2 * n - 1,) + a.shape[1:], a.dtype)
    out[1::2] = 0.5 * (a[:-1] + a[1:])
    out[0], out[-1] = a[0], a[-1]
    if n > 2:
        out[2:-1:2] = (a[:-2] + 6.0 * a[1:-1] + a[2:]) / 8.0
    return np.moveaxis(out, 0, axis)


def _subdivide_grid(planes: np.ndarray) -> np.ndarray:
    """`_subdivide_axis` along both grid axes at once, per plane of ``(C, H, W)``: zero insertion and the
    separable mask ``[1, 4, 6, 4, 1] / 8`` (OpenCV), with linearly extrapolated ghost rows/columns so
    that the ends are kept exactly as in the 1-D rule. -> ``(C, 2H-1, 2W-1)``, float32 or float64 (kept).
    Planes first: every per-plane copy and filter reads and writes contiguous memory."""
    import cv2

    dt = np.float32 if planes.dtype == np.float32 else np.float64
    planes = np.asarray(planes, dt)
    n, h, w = planes.shape
    k = (np.array([1.0, 4.0, 6.0, 4.0, 1.0]) / 8.0).astype(dt)
    out = np.empty((n, 2 * h - 1, 2 * w - 1), dt)
    z = np.zeros((2 * (h + 2) - 1, 2 * (w + 2) - 1), dt)
    g = z[::2, ::2]  # the ghost-padded plane, (h + 2, w + 2), written in place between the zeros
    for c in range(n):
        a = planes[c]
        g[1:-1, 1:-1] = a
        g[0, 1:-1] = 2 * a[0] - a[1]
        g[-1, 1:-1] = 2 * a[-1] - a[-2]
        g[:, 0] = 2 * g[:, 1] - g[:, 2]
        g[:, -1] = 2 * g[:, -2] - g[:, -3]
        out[c] = cv2.sepFilter2D(z, -1, k, k, borderType=cv2.BORDER_CONSTANT)[2:-2, 2:-2]
    return out


def _default_edge_threshold(z: np.ndarray, valid: np.ndarray) -> float:
    """A depth spread that marks a discontinuity: the larger of 4x the 75th percentile of the neighbour
    steps in z (smooth slopes pass) and 10 % of the robust depth range (1st..99th percentile), so that
    the small terraces of a filtered map are interpolated and only jumps of more than ~20 % of the
    range (the spread of a step J is at most J / 2) are cut."""
    steps = []
    for ax in (0, 1):
        dz = np.abs(np.diff(z, axis=ax))
        ok = valid[1:, :] & valid[:-1, :] if ax == 0 else valid[:, 1:] & valid[:, :-1]
        steps.append(dz[ok])
    s = np.concatenate(steps) if steps else np.zeros(0)
    if s.size == 0:
        return math.inf
    lo, hi = np.percentile(z[valid], [1, 99]) if valid.any() else (0.0, 0.0)
    return float(max(4.0 * np.percentile(s, 75), 0.1 * (hi - lo), 1e-12))


def subdivide(
    xyz: np.ndarray, image: np.ndarray, *, levels: int = 2, mask: np.ndarray | None = None,
    edge_threshold: float | None = None, unit: str = "",
) -> PointCloud:
    """Densify the surface by `levels` of Catmull-Clark-style subdivision (about ``4**levels`` x points).

    Parameters
    ----------
    xyz, image, mask, unit
        As for `point_cloud`.
    levels : int
        Subdivision levels, 1..4 (2 gives ~16x the points, within the paper's 10-20x).
    edge_threshold : float, optional
        Largest spread (standard deviation, in z units) of depth under a new point's support before it is
        treated as straddling a discontinuity and dropped. Default: the larger of 4x the 75th percentile
        of the neighbour depth steps and 10 % of the robust depth range. ``inf`` keeps every point.

    Returns
    -------
    PointCloud
        The densified cloud (original points included, moved onto the smooth limit surface).
    """
    if not isinstance(levels, (int, np.integer)) or not 1 <= levels <= 4:
        raise InputError(f"levels must be an integer from 1 to 4, got {levels!r}")
    xyz64, image, valid = _check_inputs(xyz, image, mask)
    if edge_threshold is None:
        edge_threshold = _default_edge_threshold(xyz64[..., 2], valid)
    elif not edge_threshold > 0:
        raise InputError(f"edge_threshold must be positive, got {edge_threshold!r}")
    w = valid.astype(np.float32)
    z0 = float(np.median(xyz64[..., 2][valid])) if valid.any() else 0.0
    c0 = np.array([0.0, 0.0, z0])
    xyz64 = xyz64 - c0  # centred depth: the spread E[z^2] - E[z]^2 stays exact in float32
    p = np.where(valid[..., None], xyz64, 0.0)
    normals = grid_normals(np.where(valid[..., None], xyz64, np.nanmean(xyz64[valid], axis=0) if valid.any() else 0))
    # planes: w, w*x, w*y, w*z, w*z^2, w*rgb, w*normal (float32: half the memory and time), planes first
    # (contiguous per-plane filtering and gathering) and the kept values in float32 (stored so): several
    # times faster than channels last in float64 (docs/performance.md, "the dense point cloud")
    stack = np.concatenate(
        [w[None], np.moveaxis(w[..., None] * p, 2, 0), (w * p[..., 2] ** 2)[None],
         np.moveaxis(w[..., None] * image, 2, 0), np.moveaxis(w[..., None] * normals, 2, 0)], axis=0).astype(np.float32)
    for _ in range(int(levels)):
        stack = _subdivide_grid(stack)
    wt = stack[0]
    keep = wt > 1.0 - 1e-4  # the whole support is valid (the weights are dyadic: exact in float32)
    safe = np.where(keep, wt, 1.0)
    zc = stack[3] / safe
    spread = np.sqrt(np.maximum(stack[4] / safe - zc * zc, 0.0))
    keep &= spread <= edge_threshold
    inv = 1.0 / wt[keep]
    vals = [stack[c][keep] * inv for c in range(1, stack.shape[0])]  # x y z z^2 r g b nx ny nz, float32
    pts = (np.stack(vals[0:3], axis=1).astype(np.float64) + c0).astype(np.float32)
    nrm = np.stack(vals[7:10], axis=1)
    nn = np.sqrt(np.einsum("ij,ij->i", nrm, nrm))[:, None]
    with np.errstate(invalid="ignore", divide="ignore"):
        nrm = np.where(nn > 0, nrm / nn, np.float32(0.0))
    return PointCloud(points=pts, colours=_to_u8(np.stack(vals[4:7], axis=1)), normals=nrm.astype(np.float32),
                      unit=unit)


# -- rendering ----------------------------------------------------------------------------------------

def _rotation(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """World (x right, y down, z away) -> camera; elevation 90 = looking along +z, lower = tilted."""
    tilt = -math.radians(90.0 - elevation_deg)  # camera in front of the bottom edge: nearer points go up
    az = math.radians(azimuth_deg)
    rz = np.array([[math.cos(az), -math.sin(az), 0.0], [math.sin(az), math.cos(az), 0.0], [0.0, 0.0, 1.0]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(tilt), -math.sin(tilt)], [0.0, math.sin(tilt), math.cos(tilt)]])
    return rx @ rz


def _apply(m: np.ndarray, p: np.ndarray) -> np.ndarray:
    """``p @ m.T`` for (N, 3) points, elementwise (a BLAS call on N x 3 is slow when the CPUs are shared)."""
    out = np.empty_like(p)
    for r in range(3):
        out[:, r] = m[r, 0] * p[:, 0] + m[r, 1] * p[:, 1] + m[r, 2] * p[:, 2]
    return out


def render(
    cloud: PointCloud, *, azimuth_deg: float = 0.0, elevation_deg: float = 90.0, size: tuple[int, int] = (480, 480),
    z_exaggeration: float = 1.0, point_px: int | None = None, background: tuple[int, int, int] = (255, 255, 255),
    shading: float = 0.5, max_points: int | None = None, seed: int = 0,
) -> np.ndarray:
    """Splat `cloud` into an (H, W, 3) uint8 image (orthographic camera, z-buffer, Lambert shading).

    Parameters
    ----------
    azimuth_deg, elevation_deg : float
        Viewpoint: rotation about the optical (z) axis, then the elevation above the specimen plane
        (90 = top view, as the microscope sees it; 0 = edge-on).
    size : (H, W)
        Output size in pixels; the cloud is fitted with a margin.
    z_exaggeration : float
        Depth is multiplied by this before rendering (microscope depth ranges are small against the field).
    point_px : int, optional
        Half-size of each splat in pixels; default from the point density.
    shading : float
        0 = colours only; 1 = full Lambert shading with a light from the viewer's upper left.
    max_points : int, optional
        Clouds larger than this are subsampled (fixed `seed`) to bound time and memory; default twice
        the number of output pixels (more points than pixels add nothing to a render).
    """
    if not isinstance(cloud, PointCloud):
        raise InputError(f"render takes a PointCloud, got {type(cloud).__name__}")
    h, w = int(size[0]), int(size[1])
    if h < 8 or w < 8:
        raise InputError(f"render size must be at least 8x8, got {size}")
    if not z_exaggeration > 0:
        raise InputError(f"z_exaggeration must be positive, got {z_exaggeration}")
    img = np.empty((h, w, 3), np.uint8)
    img[:] = np.asarray(background, np.uint8)
    # subsample before any float64 work (a dense cloud has ~8x more points than a render has pixels)
    p = cloud.points  # three column tests: faster than .all(axis=1) over the short axis (docs/performance.md)
    idx = np.flatnonzero(np.isfinite(p[:, 0]) & np.isfinite(p[:, 1]) & np.isfinite(p[:, 2]))
    if idx.size == 0:
        return img
    if max_points is None:
        max_points = 2 * h * w
    if idx.size > max_points:
        idx = idx[np.random.default_rng(seed).random(idx.size) < max_points / idx.size]
    pts = cloud.points[idx].astype(np.float64)
    centre = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
    pts = (pts - centre) * np.array([1.0, 1.0, z_exaggeration])
    rot = _rotation(azimuth_deg, elevation_deg)
    cam = _apply(rot, pts)
    lo, hi = cam[:, :2].min(axis=0), cam[:, :2].max(axis=0)
    extent = np.maximum(hi - lo, 1e-12)
    scale = 0.9 * min(w / extent[0], h / extent[1])
    sx = (cam[:, 0] - 0.5 * (lo[0] + hi[0])) * scale + w / 2.0
    sy = (cam[:, 1] - 0.5 * (lo[1] + hi[1])) * scale + h / 2.0
    depth = cam[:, 2]
    col = cloud.colours[idx].astype(np.float64)
    if cloud.normals is not None and shading > 0:
        n = cloud.normals[idx].astype(np.float64) * np.array([1.0, 1.0, 1.0 / z_exaggeration])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        n_cam = _apply(rot, n)
        light = np.array([-0.4, -0.5, -0.77])
        light /= np.linalg.norm(light)
        lam = np.abs(n_cam[:, 0] * light[0] + n_cam[:, 1] * light[1] + n_cam[:, 2] * light[2])
        col *= (1.0 - shading) + shading * lam[:, None]
    if point_px is None:
        # mean spacing of the points on screen, from the projected area they cover
        area = extent[0] * extent[1] * scale * scale
        spacing = math.sqrt(area / max(len(idx), 1))
        point_px = int(min(6, max(0, math.ceil(spacing / 2.0))))
    # 1) one z-buffered sample per pixel (nearest point wins), 2) square splats in image space: every
    # pixel takes the nearest of the samples within `point_px` (the same as drawing squares with a z-test)
    ix, iy = np.rint(sx).astype(np.int64), np.rint(sy).astype(np.int64)
    inside = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
    pix = (iy * w + ix)[inside]
    dep = depth[inside]
    src = np.flatnonzero(inside)
    order = np.lexsort((dep, pix))  # by pixel, nearest (smallest depth) first
    ps = pix[order]
    first = np.ones(ps.size, bool)
    first[1:] = ps[1:] != ps[:-1]
    win = order[first]
    zbuf = np.full(h * w, np.inf)
    cbuf = np.zeros((h * w, 3))
    zbuf[pix[win]] = dep[win]
    cbuf[pix[win]] = col[src[win]]
    zbuf, cbuf = zbuf.reshape(h, w), cbuf.reshape(h, w, 3)
    r = int(point_px)
    zpad = np.pad(zbuf, r, constant_values=np.inf)
    cpad = np.pad(cbuf, ((r, r), (r, r), (0, 0)))
    best_z, best_c = zbuf.copy(), cbuf.copy()
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            if dy == 0 and dx == 0:
                continue
            zs = zpad[r + dy : r + dy + h, r + dx : r + dx + w]
            closer = zs < best_z
            best_z[closer] = zs[closer]
            best_c[closer] = cpad[r + dy : r + dy + h, r + dx : r + dx + w][closer]
    hit = np.isfinite(best_z)
    img[hit] = np.clip(np.rint(best_c[hit]), 0, 255).astype(np.uint8)
    return img


def auto_z_exaggeration(cloud: PointCloud, *, target: float = 0.3) -> float:
    """A "nice" factor (1, 2, 5 x 10^k, >= 1) making the depth range about `target` of the lateral extent."""
    if len(cloud) == 0:
        return 1.0
    lo, hi = np.nanpercentile(cloud.points, [1, 99], axis=0)
    lateral = max(hi[0] - lo[0], hi[1] - lo[1])
    dz = hi[2] - lo[2]
    if not (lateral > 0 and dz > 0):
        return 1.0
    raw = target * lateral / dz
    if raw <= 1.0:
        return 1.0
    k = math.floor(math.log10(raw))
    m = raw / 10**k
    nice = 1.0 if m < 2 else 2.0 if m < 5 else 5.0
    return float(min(nice * 10**k, 1e6))


def render_views(cloud: PointCloud, *, size: tuple[int, int] = (480, 480), z_exaggeration: float | None = None,
                 viewpoints: dict[str, tuple[float, float]] | None = None,
                 background: tuple[int, int, int] = (255, 255, 255)) -> tuple[dict[str, np.ndarray], float]:
    """Renders from the three `VIEWPOINTS` (or `viewpoints`); returns ({name: image}, z_exaggeration)."""
    zx = auto_z_exaggeration(cloud) if z_exaggeration is None else float(z_exaggeration)
    vps = VIEWPOINTS if viewpoints is None else viewpoints
    # one view per thread (numpy's sorts and ufuncs release the GIL): the same images, the three renders
    # of antinous' dense cloud 1.5-1.9 -> 1.05-1.35 s on two cores (docs/performance.md)
    images = ordered_map(lambda ae: render(cloud, azimuth_deg=ae[0], elevation_deg=ae[1], size=size, z_exaggeration=zx,
                                           background=background), vps.values())
    return dict(zip(vps, images)), zx
