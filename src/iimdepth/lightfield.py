"""The light-field data model: `LightField` (V, U, H, W, C) and the paper's star selection `StarStack`.

Conventions (pinned by tests, see the README):

* Axes ``(V, U, H, W, C)``: V = camera row (top to bottom), U = camera column (left to right),
  H, W = pixel rows and columns, C = channels; float32 in [0, 1].
* Centre view index ``(vc, uc) = (V // 2, U // 2)``.
* Disparity (HCI benchmark convention): a centre-view pixel (y, x) with disparity d appears in view
  (v, u) at ``(y - d * (v - vc), x - d * (u - uc))``. Unit: pixels per step of this view grid.
* Star directions, each listed from one end to the other through the centre. Step ``t`` runs from
  ``-(N-1)/2`` to ``+(N-1)/2`` and selects view ``(vc + t*k*dv, uc + t*k*du)`` with interval ``k`` and the
  direction vector ``(dv, du)`` of `DIRECTIONS`:

  ===========  ============  ===================================
  direction    (dv, du)      runs from
  ===========  ============  ===================================
  0 deg        (0, +1)       left to right
  90 deg       (-1, 0)       bottom to top
  45 deg       (-1, +1)      bottom-left to top-right
  135 deg      (-1, -1)      bottom-right to top-left
  ===========  ============  ===================================

  Angles are counter-clockwise with the image's "up" as +90 deg. With this order a point of disparity d
  moves by ``-d * k`` pixels along ``(dv, du)`` per step in every direction, so all four EPI cuboids
  have the same slope sign and one network can read all four.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from iimdepth.errors import InputError

#: (name in degrees, (dv, du)) of the four star directions, in the order of `StarStack.views`.
DIRECTIONS: tuple[tuple[int, tuple[int, int]], ...] = (
    (0, (0, 1)),
    (90, (-1, 0)),
    (45, (-1, 1)),
    (135, (-1, -1)),
)


def _describe(a: Any) -> str:
    if isinstance(a, np.ndarray):
        return f"array of shape {a.shape} and dtype {a.dtype}"
    return f"{type(a).__name__}"


def _check_map(name: str, a: np.ndarray | None, hw: tuple[int, int]) -> np.ndarray | None:
    if a is None:
        return None
    if not isinstance(a, np.ndarray) or a.ndim != 2:
        raise InputError(f"{name} must be a 2-D (H, W) array, got {_describe(a)}")
    if a.shape != hw:
        raise InputError(f"{name} has shape {a.shape} but the views are {hw[0]}x{hw[1]} (H x W)")
    return np.ascontiguousarray(a, dtype=np.float32)


#: |disparity| (px per view step) a decoded microscope capture holds at most: a point beyond +-1 px per
#: view step moves by more than a lens per view and lies far outside the depth of field of the views.
#: `run` searches this range on captures; `LightField.disparity_bound` lets a star method's interval use it.
IIM_DISPARITY_BOUND = 1.0

#: Float views must lie in 0..1; a little outside is rounding or a bright highlight, far outside is data
#: on another scale (0..255 floats), which every method would read as blown out. Shared with the readers.
VIEW_VALUE_LIMITS = (-0.5, 1.5)


def _check_values(views: np.ndarray, present: np.ndarray | None) -> None:
    """Refuse NaN/infinite values in the views a light field holds, and values far outside 0..1 (the
    views a star-only folder lacks are NaN by design and are not looked at)."""
    v = views if present is None or present.all() else views[present]
    finite = np.isfinite(v)
    if not finite.all():
        raise InputError(f"views must be float32 in [0, 1]: {int(v.size - np.count_nonzero(finite))} NaN or "
                         f"infinite value(s) in the views")
    lo, hi = float(v.min()), float(v.max())
    if lo < VIEW_VALUE_LIMITS[0] or hi > VIEW_VALUE_LIMITS[1]:
        raise InputError(f"views must be float32 in [0, 1], got values {lo:.4g} .. {hi:.4g} (divide 8-bit data "
                         f"by 255 and 16-bit data by 65535)")


@dataclass(frozen=True, eq=False)
class LightField:
    """A 4-D light field with optional centre-view ground truth.

    Parameters
    ----------
    views : ndarray, shape (V, U, H, W, C), float32 in [0, 1]
    disparity : ndarray (H, W), optional
        Ground-truth disparity of the centre view, pixels per view step (HCI sign convention).
    depth : ndarray (H, W), optional
        Ground-truth depth of the centre view (unit in ``meta['depth_unit']``).
    meta : dict
        Free-form metadata: ``source`` (path), ``params`` (e.g. the HCI cfg sections), optics, ...

    Examples
    --------
    >>> import numpy as np
    >>> lf = LightField(np.zeros((9, 9, 32, 32, 3), np.float32))
    >>> lf.star(n_views=9, interval=1).views.shape
    (4, 9, 32, 32, 3)
    """

    views: np.ndarray
    disparity: np.ndarray | None = None
    depth: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        v = self.views
        if not isinstance(v, np.ndarray) or v.ndim != 5:
            raise InputError(f"views must be a 5-D (V, U, H, W, C) array, got {_describe(v)}")
        if min(v.shape) < 1:
            raise InputError(f"views must not have an empty axis, got shape {v.shape}")
        if v.shape[-1] not in (1, 3):
            raise InputError(f"views must have 1 or 3 channels (last axis), got shape {v.shape}")
        if v.dtype != np.float32:
            raise InputError(
                f"views must be float32 in [0, 1] (convert integer images with iimdepth.io.images), "
                f"got dtype {v.dtype}"
            )
        present = self.meta.get("views_present") if isinstance(self.meta, dict) else None
        present = None if present is None else np.asarray(present, bool)
        _check_values(v, present if present is not None and present.shape == v.shape[:2] else None)
        hw = (v.shape[2], v.shape[3])
        object.__setattr__(self, "disparity", _check_map("disparity", self.disparity, hw))
        object.__setattr__(self, "depth", _check_map("depth", self.depth, hw))

    # -- shape ---------------------------------------------------------------------------------------
    @property
    def grid(self) -> tuple[int, int]:
        """(V, U): the number of view rows and columns."""
        return self.views.shape[0], self.views.shape[1]

    @property
    def size(self) -> tuple[int, int]:
        """(H, W): the pixel rows and columns of one view."""
        return self.views.shape[2], self.views.shape[3]

    @property
    def channels(self) -> int:
        return self.views.shape[4]

    @property
    def centre_index(self) -> tuple[int, int]:
        """(vc, uc) = (V // 2, U // 2)."""
        n_v, n_u = self.grid
        return n_v // 2, n_u // 2

    @property
    def centre_view(self) -> np.ndarray:
        """The centre view, (H, W, C) float32."""
        vc, uc = self.centre_index
        return self.views[vc, uc]

    def __repr__(self) -> str:  # not the arrays (a notebook would print millions of values)
        (n_v, n_u), (h, w) = self.grid, self.size
        extra = "".join(f", {name}" for name in ("disparity", "depth") if getattr(self, name) is not None)
        present = self.meta.get("views_present") if isinstance(self.meta, dict) else None
        star = f", {int(np.asarray(present).sum())} views present" if present is not None else ""
        return f"LightField({n_v}x{n_u} views of {h}x{w} px, {self.channels} channel(s){extra}{star})"

    def check_texture(self) -> None:
        """Refuse a light field whose centre view is constant: every method matches the centre view's
        texture, so there is no depth to estimate (e.g. a capture flat-fielded with itself as the white
        frame, whose views are all 1.0)."""
        c = self.centre_view
        lo, hi = float(np.nanmin(c)), float(np.nanmax(c))
        if not hi - lo > 1e-6:
            hint = (" (after the flat field: is the white frame the capture itself, or is the capture saturated?)"
                    if self.meta.get("format") == "iim-decode" else "")
            raise InputError(f"the centre view is constant ({lo:.4g} everywhere): there is no texture to estimate "
                             f"depth from{hint}")

    @property
    def views_present(self) -> np.ndarray:
        """(V, U) bool: the views this light field holds; all but a star-only folder's (`iimdepth.io.hci`)
        hold every view. Missing views are NaN."""
        present = self.meta.get("views_present")
        if present is None:
            return np.ones(self.grid, bool)
        present = np.asarray(present, bool)
        if present.shape != self.grid:
            raise InputError(f"views_present has shape {present.shape}, the view grid is {self.grid[0]}x{self.grid[1]}")
        return present

    def require_full_grid(self, what: str) -> None:
        """Raise `InputError` (one line) when `what` needs every view and some are missing."""
        present = self.views_present
        if not present.all():
            raise InputError(f"{what} needs the full {self.grid[0]}x{self.grid[1]} view grid, but "
                             f"{self.meta.get('source', 'this light field')} holds only {int(present.sum())} "
                             f"views (a star); use a method that reads the star")

    # -- selection -----------------------------------------------------------------------------------
    def _reach(self) -> int:
        """Views from the centre view to the nearest edge of the grid."""
        vc, uc = self.centre_index
        n_v, n_u = self.grid
        return min(vc, n_v - 1 - vc, uc, n_u - 1 - uc)

    def max_star_interval(self, n_views: int = 9) -> int:
        """The largest view interval k at which a star of `n_views` per direction fits the grid (0 if none)."""
        _check_n_views(n_views)
        return self._reach() // ((n_views - 1) // 2)

    def largest_star(self) -> int:
        """Views per direction of the largest star that fits the grid (at interval 1; below 3: none)."""
        return 2 * self._reach() + 1

    @property
    def disparity_bound(self) -> float | None:
        """The largest |disparity| (px per view step) this input is known to hold, or None: ``meta
        ['disparity_bound']`` (a decoded microscope capture: `IIM_DISPARITY_BOUND`), the same for the views
        `iimdepth decode` wrote (``[meta] kind = iim-decoded``), else the ``[meta] disp_min`` / ``disp_max``
        of an HCI ``parameters.cfg`` (inputs of the benchmark protocol)."""
        bound = self.meta.get("disparity_bound")
        if isinstance(bound, (int, float)) and bound > 0:
            return float(bound)
        cfg = (self.meta.get("params") or {}).get("meta", {})
        if cfg.get("kind") == "iim-decoded":  # the views `iimdepth decode` wrote from a capture
            return IIM_DISPARITY_BOUND
        lo, hi = cfg.get("disp_min"), cfg.get("disp_max")
        if isinstance(lo, (int, float)) and isinstance(hi, (int, float)) and np.isfinite([lo, hi]).all():
            bound = max(abs(lo), abs(hi))
            return float(bound) if bound > 0 else None
        return None

    def star_interval(self, n_views: int = 9, interval: int | None = None, *,
                      step_limit: float | None = None) -> int:
        """The view interval of a star of `n_views` per direction: `interval` checked against the grid, or
        when None the largest that fits (`max_star_interval`) -- for a method that reads at most
        `step_limit` px of disparity per *star* step (a network: its training range), the largest that
        keeps `disparity_bound` x interval within it, and 1 where the bound is unknown (a longer
        baseline helps a plane sweep, but moves a point beyond such a method's range; measured in
        docs/evaluation.md, "The star interval per method"). An `InputError` says why no star fits."""
        _check_n_views(n_views)
        if interval is not None and (not isinstance(interval, (int, np.integer)) or interval < 1):
            raise InputError(f"interval must be a positive integer, got {interval!r}")
        k_max = self.max_star_interval(n_views)
        if k_max < 1:
            side = self.largest_star()
            hint = (f" (--views {side} reads a star that fits, with a method that takes it, e.g. --method "
                    f"cost-volume --views {side})" if side >= 3 else "")
            raise InputError(
                f"a star of {n_views} views per direction needs a view grid of at least "
                f"{n_views}x{n_views}, but this light field has {self.grid[0]}x{self.grid[1]} views{hint}"
            )
        if interval is None:
            interval = k_max
            if step_limit is not None:
                bound = self.disparity_bound
                interval = 1 if bound is None else max(1, min(k_max, int(step_limit // bound)))
        if interval > k_max:
            span = (n_views - 1) * interval + 1
            raise InputError(
                f"a star of {n_views} views at interval {interval} spans {span}x{span} views, but this "
                f"light field has {self.grid[0]}x{self.grid[1]}; the largest interval that fits is {k_max}"
            )
        return int(interval)

    def star(self, n_views: int = 9, interval: int | None = 1, *, step_limit: float | None = None) -> "StarStack":
        """Select the paper's star: `n_views` views in each of the four `DIRECTIONS`, `interval` apart.

        ``interval=None`` picks one (`star_interval`, with `step_limit`).
        """
        interval = self.star_interval(n_views, interval, step_limit=step_limit)
        offsets = star_offsets(n_views, interval)
        vc, uc = self.centre_index
        vi = offsets[..., 0] + vc
        ui = offsets[..., 1] + uc
        views = self.views[vi, ui]  # (4, N, H, W, C) by fancy indexing
        return StarStack(views=views, interval=interval, indices=np.stack([vi, ui], axis=-1))

    def crop_views(self, n_v: int, n_u: int | None = None) -> "LightField":
        """Keep the central `n_v` x `n_u` views (the paper's ROI of usable views); metadata is kept."""
        n_u = n_v if n_u is None else n_u
        V, U = self.grid
        if not (1 <= n_v <= V and 1 <= n_u <= U):
            raise InputError(f"cannot keep {n_v}x{n_u} views of a {V}x{U} view grid")
        vc, uc = self.centre_index
        v0, u0 = vc - n_v // 2, uc - n_u // 2
        meta = self.meta
        if meta.get("views_present") is not None:  # a star-only folder: its map of views is cropped along
            meta = {**meta, "views_present": self.views_present[v0 : v0 + n_v, u0 : u0 + n_u]}
        return replace(self, views=self.views[v0 : v0 + n_v, u0 : u0 + n_u], meta=meta)

    def with_views(self, views: np.ndarray) -> "LightField":
        """The same light field (GT, metadata) with other views of the same shape."""
        if views.shape != self.views.shape:
            raise InputError(f"new views have shape {views.shape}, expected {self.views.shape}")
        return replace(self, views=views)


def _check_n_views(n_views: int) -> None:
    if not isinstance(n_views, (int, np.integer)) or n_views < 3 or n_views % 2 == 0:
        raise InputError(f"n_views must be an odd integer >= 3 (the star runs through the centre), got {n_views!r}")


def star_offsets(n_views: int, interval: int) -> np.ndarray:
    """(4, N, 2) integer (dv, du) offsets from the centre view of the star, in `DIRECTIONS` order."""
    half = (n_views - 1) // 2
    t = np.arange(-half, half + 1) * interval
    vec = np.array([d for _, d in DIRECTIONS])  # (4, 2)
    return (t[None, :, None] * vec[:, None, :]).astype(np.int64)


@dataclass(frozen=True, eq=False)
class StarStack:
    """Four directional view stacks ``(4, N, H, W, C)`` in `DIRECTIONS` order (0, 90, 45, 135 deg).

    ``indices[d, t] = (v, u)`` is the view of the source grid used at step t of direction d; disparity
    measured on this stack is in pixels per `interval` views: divide by `interval` for the source grid.
    """

    views: np.ndarray
    interval: int = 1
    indices: np.ndarray | None = None

    def __post_init__(self) -> None:
        v = self.views
        if not isinstance(v, np.ndarray) or v.ndim != 5 or v.shape[0] != 4:
            raise InputError(f"star views must be a (4, N, H, W, C) array, got {_describe(v)}")
        if v.shape[1] < 3 or v.shape[1] % 2 == 0:
            raise InputError(f"a star needs an odd number >= 3 of views per direction, got {v.shape[1]}")

    @property
    def n_views(self) -> int:
        return self.views.shape[1]

    @property
    def size(self) -> tuple[int, int]:
        return self.views.shape[2], self.views.shape[3]

    @property
    def centre_view(self) -> np.ndarray:
        return self.views[0, self.n_views // 2]


# -- geometric maps of the whole light field ---------------------------------------------------------
# Spatial axes (H, W) and angular axes (V, U) turn *together*, so the disparity relation
# ``p_view = p_centre - d * (a_view - a_centre)`` holds unchanged (one linear map R on both p and a).
# The eight elements of the dihedral group are numbered g = 0..7: g % 4 quarter turns (numpy.rot90 on
# (V, U) and on (H, W)), then a transpose when g >= 4; flips are among them (g = 6 is one). Reversing
# both angular axes alone (`negate`) maps a - a_c to -(a - a_c) and so changes the sign of the disparity.
#: Number of elements of the dihedral group of the square (rotations and transposes).
N_DIHEDRAL = 8


def dihedral(views: np.ndarray, disparity: np.ndarray | None, g: int, *, mask: np.ndarray | None = None):
    """Apply dihedral element `g` (0..7) to a light field's views ``(V, U, H, W, C)`` and its maps ``(H, W)``.

    Returns ``(views, disparity, mask)``; views are numpy views of the input (no copy), maps likewise.
    Disparity values are unchanged (see the comment above `N_DIHEDRAL`).
    """
    if isinstance(g, bool) or not isinstance(g, (int, np.integer)) or not 0 <= g < N_DIHEDRAL:
        raise InputError(f"dihedral element must be an integer in 0..7, got {g!r}")
    k, t = g % 4, g >= 4
    v = np.rot90(views, k, axes=(0, 1))
    v = np.rot90(v, k, axes=(2, 3))
    maps = [disparity, mask]
    maps = [None if m is None else np.rot90(m, k, axes=(0, 1)) for m in maps]
    if t:
        v = v.transpose(1, 0, 3, 2, 4)
        maps = [None if m is None else m.T for m in maps]
    return v, maps[0], maps[1]


def dihedral_inverse_map(a: np.ndarray, g: int) -> np.ndarray:
    """Undo `dihedral` element `g` on a map ``(H, W, ...)``: ``dihedral_inverse_map(dihedral(.., m, g)[1], g) == m``."""
    if isinstance(g, bool) or not isinstance(g, (int, np.integer)) or not 0 <= g < N_DIHEDRAL:
        raise InputError(f"dihedral element must be an integer in 0..7, got {g!r}")
    k, t = g % 4, g >= 4
    if t:
        a = np.swapaxes(a, 0, 1)
    return np.rot90(a, -k, axes=(0, 1))


def negate(views: np.ndarray, disparity: np.ndarray | None):
    """Reverse both angular axes: the same scene with disparity ``-d`` (returns views, disparity)."""
    return views[::-1, ::-1], None if disparity is None else -disparity
