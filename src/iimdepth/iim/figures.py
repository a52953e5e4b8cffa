"""Figures of a decode: the views on a grid, and the fitted lens lattice drawn on the white frame.

`iimdepth decode` writes them as ``contact_sheet.png`` and ``lens_overlay.png``, the two pictures that
tell at a glance whether the lattice fit and the pixel mapping worked.
"""

from __future__ import annotations

import numpy as np

from iimdepth.iim.grid import Lattice
from iimdepth.lightfield import LightField

__all__ = ["view_grid_sheet", "lens_overlay"]


def view_grid_sheet(lf: LightField, *, max_tiles: int = 9, gap: int = 2) -> tuple[np.ndarray, tuple[list, list]]:
    """(image, (view rows, view columns)): up to `max_tiles` x `max_tiles` views on a grid, taken
    symmetrically around the centre and scaled together to their 99.5th percentile (for a light field
    without GT; `iimdepth.synth.contact.contact_sheet` shows a synthetic one beside its GT)."""
    n_v, n_u = lf.grid
    vc, uc = lf.centre_index

    def pick(n, c):
        if n <= max_tiles:
            return list(range(n))
        half = (max_tiles - 1) // 2
        step = max(1, min(c, n - 1 - c) // half)
        return [c + step * t for t in range(-half, half + 1)]

    vs, us = pick(n_v, vc), pick(n_u, uc)
    h, w = lf.size
    ch = lf.channels
    sheet = np.ones((len(vs) * (h + gap) - gap, len(us) * (w + gap) - gap, ch), np.float32)
    for i, v in enumerate(vs):
        for j, u in enumerate(us):
            sheet[i * (h + gap):i * (h + gap) + h, j * (w + gap):j * (w + gap) + w] = lf.views[v, u]
    top = float(np.percentile(sheet, 99.5)) or 1.0
    return np.clip(sheet / top, 0, 1), (vs, us)


def lens_overlay(frame: np.ndarray, lattice: Lattice, *, lenses: int = 8, zoom: int = 3) -> np.ndarray:
    """RGB uint8: a crop of `frame` around the middle lens, `lenses` lenses wide, enlarged `zoom`
    times, with the fitted lens centres (red crosses) and cell borders (green)."""
    import cv2

    grey = frame if frame.ndim == 2 else frame.mean(axis=-1)
    rows, cols = lattice.n_lenses
    cen = lattice.centres()
    mid = cen[rows // 2, cols // 2]
    half = 0.5 * lenses * lattice.pitch
    h, w = grey.shape
    x0, x1 = int(max(0, mid[0] - half)), int(min(w, mid[0] + half))
    y0, y1 = int(max(0, mid[1] - half)), int(min(h, mid[1] + half))
    crop = grey[y0:y1, x0:x1].astype(np.float32)
    lo, hi = np.percentile(crop, [0.5, 99.5])
    img = np.clip((crop - lo) / max(hi - lo, 1e-12), 0, 1)
    img = (cv2.resize(img, None, fx=zoom, fy=zoom, interpolation=cv2.INTER_NEAREST) * 255).astype(np.uint8)
    rgb = np.ascontiguousarray(np.repeat(img[..., None], 3, axis=-1))
    basis = lattice.basis

    def to_px(p):
        return (int(round((p[0] - x0 + 0.5) * zoom - 0.5)), int(round((p[1] - y0 + 0.5) * zoom - 0.5)))

    for r in range(rows):
        for c in range(cols):
            p = cen[r, c]
            if not (x0 - lattice.pitch <= p[0] <= x1 + lattice.pitch and y0 - lattice.pitch <= p[1] <= y1 + lattice.pitch):
                continue
            corners = [p + basis @ np.array(d) for d in ((-0.5, -0.5), (0.5, -0.5), (0.5, 0.5), (-0.5, 0.5))]
            pts = np.array([to_px(q) for q in corners], np.int32)
            cv2.polylines(rgb, [pts], True, (0, 200, 0), 1, cv2.LINE_AA)
            cv2.drawMarker(rgb, to_px(p), (255, 0, 0), cv2.MARKER_CROSS, max(5, 2 * zoom), 1)
    return rgb
