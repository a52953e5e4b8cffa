"""A quality score without ground truth: how well the views a method did *not* read agree with its map.

A disparity map predicts every view of the light field: view (v, u) warped onto the centre view with
the map (`iimdepth.warp.warp_view_to_centre`, the HCI sign convention) should equal the centre view,
up to noise, occlusions and non-Lambertian light. Over the views the method read this is partly what
it optimised (a cost volume minimises exactly that difference on its star views), so the score is
taken only on the *held-out* views: the paper's star reads 4 directions x N views at an interval k
(`iimdepth.lightfield.star_offsets`), and every other view of the grid is a test view the estimate has
never seen. On a 9x9 HCI scene with the 9-view star at interval 1 that is 48 of the 80 side views; on
a 17x17 microscope ROI at interval 2, 256 of 288.

``heldout_views_mae`` is the mean over the held-out views of each view's mean absolute difference to
the centre view (channel mean, intensity units of the centre view, 0..1), on the pixels that carry
signal (the caller's mask: `iimdepth.pipeline.signal_mask`, the point cloud's dark-field rule), whose
lookup lies inside the view, and that the map itself does not hide in that view. Occlusion matters:
with the true disparity a background point next to a nearer object is looked up on the object in the
views where the object hides it, while a wrong, smooth map looks up the background beside it, so the
plain mean can score the ground truth worse than wrong maps (docs/evaluation.md). So, per view,
the map is splatted onto the view's pixel grid (a z-buffer keeping the nearest, largest disparity) and
a pixel counts only where no other scored pixel lands on the same view pixel with a disparity larger by
more than ``1 / r`` px (a parallax of more than a pixel over that view's ring r = max(|v - vc|,
|u - uc|)). The fraction left out this way is reported (``occluded_fraction``), so a map that hides its
own pixels shows it. It measures error in the image, not in disparity: a textureless region warps to
the same grey whatever its disparity, so it compares methods on one input and is no absolute accuracy;
how well it ranks methods as the ground truth does is measured in docs/evaluation.md.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numba import njit

from iimdepth.errors import InputError
from iimdepth.lightfield import LightField

__all__ = ["Consistency", "heldout_views", "heldout_consistency", "per_view_figure"]


@njit(nogil=True, cache=True)
def _visible_in_view(d, keep, dv, du, tol):  # pragma: no cover - compiled
    """(inside, visible) (H, W) bool for the view at offset (dv, du): inside = a kept pixel whose lookup
    ``(y - d dv, x - d du)`` lies in the frame; visible = inside and no kept pixel lands on the same
    (rounded) view pixel with a disparity larger by more than `tol` (a z-buffer of the map).
    Compiled, as numpy's ``maximum.at`` is slow for this (docs/performance.md)."""
    h, w = d.shape
    zbuf = np.full((h, w), -np.inf, np.float32)
    target = np.full((h, w), -1, np.int64)
    inside = np.zeros((h, w), np.bool_)
    for y in range(h):
        for x in range(w):
            if not keep[y, x]:
                continue
            ty = y - d[y, x] * dv
            tx = x - d[y, x] * du
            if ty < 0.0 or ty > h - 1 or tx < 0.0 or tx > w - 1:
                continue
            iy = int(np.floor(ty + 0.5))
            ix = int(np.floor(tx + 0.5))
            inside[y, x] = True
            target[y, x] = iy * w + ix
            if d[y, x] > zbuf[iy, ix]:
                zbuf[iy, ix] = d[y, x]
    visible = np.zeros((h, w), np.bool_)
    for y in range(h):
        for x in range(w):
            t = target[y, x]
            if t >= 0 and zbuf[t // w, t % w] <= d[y, x] + tol:
                visible[y, x] = True
    return inside, visible


@dataclass(frozen=True, eq=False)
class Consistency:
    """The held-out-view score of one disparity map (`heldout_consistency`).

    ``heldout_views_mae`` is None (and ``reason`` says why) where no view is held out. ``per_view``
    is (V, U) with NaN on the centre and the views read; ``map`` (H, W) the per-pixel mean over the
    held-out views (NaN where no held-out view sees the pixel inside its frame). ``present`` marks the
    grid positions the light field holds (a star-only folder: 33 of 81); an absent view is neither
    read nor held out.
    """

    heldout_views_mae: float | None
    per_view: np.ndarray
    map: np.ndarray | None
    read: np.ndarray  # (V, U) bool: the views the method read (centre included), all present
    pixels: int
    reason: str | None = None
    extra: dict = field(default_factory=dict)
    present: np.ndarray | None = None  # (V, U) bool; None: every view of the grid

    @property
    def held_out(self) -> np.ndarray:
        """(V, U) bool: the views present in the light field that the method did not read."""
        present = np.ones_like(self.read) if self.present is None else self.present
        return present & ~self.read

    def to_dict(self, *, per_view: bool = True) -> dict:
        """A JSON-ready summary (``per_view``: also each held-out view's score)."""
        held = np.argwhere(np.isfinite(self.per_view))
        out = {"heldout_views_mae": self.heldout_views_mae, "views_read": int(self.read.sum()),
               "views_held_out": int(self.held_out.sum()), "pixels": self.pixels, "reason": self.reason, **self.extra}
        if per_view:
            out["per_view"] = [{"v": int(v), "u": int(u), "mae": float(self.per_view[v, u])} for v, u in held]
        return out


def heldout_views(grid: tuple[int, int], read) -> np.ndarray:
    """(V, U) bool: True for the views of a `grid` that are neither the centre nor in `read`.

    `read` is a (K, 2) array of the (v, u) indices a method read, or a (V, U) bool array.
    """
    n_v, n_u = grid
    r = np.asarray(read)
    if r.shape == (n_v, n_u) and r.dtype == bool:
        seen = r.copy()
    else:
        r = r.reshape(-1, 2).astype(np.int64) if r.size else np.zeros((0, 2), np.int64)
        if r.size and ((r < 0).any() or (r[:, 0] >= n_v).any() or (r[:, 1] >= n_u).any()):
            raise InputError(f"views read {r.tolist()} lie outside the {n_v}x{n_u} view grid")
        seen = np.zeros((n_v, n_u), bool)
        seen[r[:, 0], r[:, 1]] = True
    seen[n_v // 2, n_u // 2] = True
    return ~seen


def heldout_consistency(lf: LightField, disparity: np.ndarray, read, *, mask: np.ndarray | None = None,
                        keep_map: bool = True) -> Consistency:
    """Score `disparity` (H, W, px per view step of `lf`) on the views of `lf` outside `read`.

    Parameters
    ----------
    lf : LightField
    disparity : ndarray (H, W)
        The centre view's disparity (non-finite pixels are left out).
    read : (K, 2) int array of (v, u) or (V, U) bool array
        The views the method read (`iimdepth.methods.views_read`); the centre is always read.
    mask : ndarray (H, W) bool, optional
        Pixels to score (e.g. those that carry signal); None: all.
    keep_map : bool
        Also return the per-pixel map (H, W).

    Returns
    -------
    Consistency
    """
    from iimdepth.warp import warp_view_to_centre

    if not isinstance(lf, LightField):
        raise InputError(f"expected a LightField, got {type(lf).__name__}")
    d = np.asarray(disparity, np.float32)
    h, w = lf.size
    if d.shape != (h, w):
        raise InputError(f"disparity has shape {d.shape} but the views are {(h, w)}")
    keep = np.isfinite(d)
    if mask is not None:
        m = np.asarray(mask, bool)
        if m.shape != (h, w):
            raise InputError(f"mask has shape {m.shape} but the views are {(h, w)}")
        keep &= m
    present = lf.views_present
    held = heldout_views(lf.grid, read) & present  # a star-only folder holds no other views
    per_view = np.full(lf.grid, np.nan)
    read_mask = ~held & present
    result = functools.partial(Consistency, present=present)
    if not held.any():
        return result(None, per_view, None, read_mask, int(keep.sum()),
                      reason="the method read every view the light field holds: none is held out")
    if not keep.any():
        return result(None, per_view, None, read_mask, 0, reason="no pixel carries signal")
    centre = lf.centre_view
    vc, uc = lf.centre_index
    d0 = np.where(np.isfinite(d), d, 0.0).astype(np.float32)
    total = np.zeros((h, w), np.float64)
    count = np.zeros((h, w), np.int32)
    n_inside = n_hidden = 0
    for v, u in np.argwhere(held):
        dv, du = float(v - vc), float(u - uc)
        # the lookup of warp_view_to_centre: (y - d dv, x - d du); outside the frame it only replicates
        inside, visible = _visible_in_view(d0, keep, dv, du, np.float32(1.0 / max(abs(dv), abs(du))))
        n_in = int(inside.sum())
        if not n_in:
            continue
        n_inside += n_in
        n_hidden += n_in - int(visible.sum())
        inside = visible
        if not inside.any():
            continue
        diff = np.abs(warp_view_to_centre(lf.views[v, u], d0, dv, du) - centre).mean(axis=-1)
        per_view[v, u] = float(diff[inside].mean())
        total[inside] += diff[inside]
        count[inside] += 1
    scored = np.isfinite(per_view)
    if not scored.any():
        return result(None, per_view, None, read_mask, 0,
                      reason="every held-out view sees the scored pixels outside its frame")
    cmap = None
    if keep_map:
        with np.errstate(invalid="ignore", divide="ignore"):
            cmap = np.where(count > 0, total / np.maximum(count, 1), np.nan).astype(np.float32)
    return result(float(np.mean(per_view[scored])), per_view, cmap, read_mask, int((count > 0).sum()),
                  extra={"occluded_fraction": n_hidden / max(n_inside, 1)})


def per_view_figure(c: Consistency, path, *, title: str | None = None):
    """A PNG of the view grid: each held-out view coloured by its score, the views read (and the centre)
    grey, views the light field does not hold white, so a user sees which views disagree with the map
    (a tilt, vignetting, a lens defect)."""
    from iimdepth.io.disparity import write_grid_png

    finite = c.per_view[np.isfinite(c.per_view)]
    score = "none held out" if c.heldout_views_mae is None else f"held-out MAE {c.heldout_views_mae:.4f}"
    absent = "" if c.present is None or c.present.all() else "; white: not in the folder"
    return write_grid_png(path, c.per_view, shade=c.read, cmap="magma",
                          value_range=(0.0, max(float(finite.max()), 1e-6)) if finite.size else None,
                          label="mean |view - centre| (0..1)",
                          title=title or f"views warped to the centre ({score})\ngrey: read by the method{absent}",
                          xlabel="view column u", ylabel="view row v")
