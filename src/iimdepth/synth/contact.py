"""Contact sheets: a few views of a light field beside its GT disparity as a colour map."""

from __future__ import annotations

import numpy as np

from iimdepth.errors import InputError
from iimdepth.lightfield import LightField


def disparity_colours(disparity: np.ndarray, *, vmin: float | None = None, vmax: float | None = None,
                      cmap: str = "viridis") -> np.ndarray:
    """(H, W) disparity to (H, W, 3) float32 RGB through a matplotlib colour map (near = bright)."""
    from matplotlib import colormaps

    d = np.asarray(disparity, np.float64)
    lo = float(np.nanmin(d)) if vmin is None else vmin
    hi = float(np.nanmax(d)) if vmax is None else vmax
    t = np.clip((d - lo) / max(hi - lo, 1e-9), 0, 1)
    return colormaps[cmap](t)[..., :3].astype(np.float32)


def contact_sheet(lf: LightField, *, max_side: int = 256, gap: int = 4) -> np.ndarray:
    """A row of views (top-left, centre, bottom-right corner views) and the GT disparity map.

    Each tile is downscaled to at most `max_side` pixels per side. Returns (h, w, 3) float32 in [0, 1].
    A light field without GT (a decoded capture) is shown by `iimdepth.iim.figures.view_grid_sheet`.
    """
    import cv2

    if lf.disparity is None:
        raise InputError("contact_sheet needs a light field with GT disparity")
    n_v, n_u = lf.grid
    vc, uc = lf.centre_index
    picks = [(0, 0), (vc, uc), (n_v - 1, n_u - 1)] if (n_v, n_u) != (1, 1) else [(0, 0)]
    tiles = [lf.views[v, u] for v, u in picks]
    tiles = [np.repeat(t, 3, axis=-1) if t.shape[-1] == 1 else t for t in tiles]
    tiles.append(disparity_colours(lf.disparity))
    h, w = lf.size
    k = min(1.0, max_side / max(h, w))
    th, tw = max(int(round(h * k)), 1), max(int(round(w * k)), 1)
    tiles = [cv2.resize(np.ascontiguousarray(t, np.float32), (tw, th), interpolation=cv2.INTER_AREA) for t in tiles]
    sheet = np.ones((th, len(tiles) * tw + (len(tiles) - 1) * gap, 3), np.float32)
    for i, t in enumerate(tiles):
        sheet[:, i * (tw + gap) : i * (tw + gap) + tw] = t.reshape(th, tw, 3)
    return sheet


def gallery(lfs: list[LightField], *, max_side: int = 160, gap: int = 4, captions: list[str] | None = None,
            picks: str = "corners") -> np.ndarray:
    """Contact sheets of several light fields stacked in rows, each with an optional caption.

    ``picks="corners"`` shows the top-left view, the bottom-right view and the GT (3 tiles per row);
    ``"three"`` the full `contact_sheet` (two corner views, the centre view and the GT).
    """
    import cv2

    rows = []
    for i, lf in enumerate(lfs):
        sheet = contact_sheet(lf, max_side=max_side, gap=gap)
        if picks == "corners":
            th, w3 = sheet.shape[0], sheet.shape[1]
            tw = (w3 - 3 * gap) // 4
            tiles = [sheet[:, k * (tw + gap) : k * (tw + gap) + tw] for k in (0, 2, 3)]
            sheet = np.ones((th, 3 * tw + 2 * gap, 3), np.float32)
            for k, t in enumerate(tiles):
                sheet[:, k * (tw + gap) : k * (tw + gap) + tw] = t
        if captions is not None:
            band = np.zeros((16, sheet.shape[1], 3), np.uint8)  # a caption strip above the row
            cv2.putText(band, captions[i], (4, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
            sheet = np.concatenate([band.astype(np.float32) / np.float32(255), sheet], axis=0)
        rows.append(sheet)
    width = max(r.shape[1] for r in rows)
    out = np.ones((sum(r.shape[0] for r in rows) + gap * (len(rows) - 1), width, 3), np.float32)
    y = 0
    for r in rows:
        out[y : y + r.shape[0], : r.shape[1]] = r
        y += r.shape[0] + gap
    return out
