"""Compiled (numba) kernels of the decoder: the EIA correction in one pass over memory, and the per-lens
resampling of non-integer pitches (`remap_rows`).

Why compiled: the correction is memory-bound, and numpy can only express it as several ufunc passes
(subtract, divide, clip, a max, then the view levels read the output again). Each pass over a chunk
costs time even from the cache, and the per-view sums are a second trip through memory. This kernel
reads every input pixel once, writes the output once, and, while the row is in the L1 cache, counts
saturated raw values and adds the row to the per-view sums of the exact (integer-pitch) block. The
correction alone runs at the speed of a memory copy (docs/performance.md, "Compiled kernel";
``benchmarks/bench_pipeline.py``).

Inputs are float32 and finite (`iimdepth.io.capture.Capture` converts and checks), which is what
``fastmath`` assumes. The kernels are single-threaded and release the GIL: the caller runs one row
range per thread (`iimdepth.threads.for_row_chunks`), so the thread count follows the
project's one budget (`thread_budget`) and no second threading runtime is started (numba's OpenMP
layer is not fork-safe: a process forked after it started, a data-loader worker say, can hang).
"""

from __future__ import annotations

import numpy as np
from numba import njit

#: `correct_rows` modes: what the corrected value is (e = EIA, d = dark, w = white)
SCALE = 0              # e * factor
DARK_SCALE = 1         # (e - d) * factor
FLAT = 2               # (e - d) / max(w - d, min_white) * gain
FLAT_NO_DARK = 3       # e / max(w, min_white) * gain

#: what the per-view sums add up: the corrected output, or the white frame minus the dark
SUM_OUTPUT = 0
SUM_WHITE = 1


@njit(nogil=True, fastmath=True, cache=True)
def _row(frame, y, n, buf):
    """Row `y` of a (H, W, Cf) frame as n = W * C values: itself when Cf == C, else each pixel repeated."""
    fr = frame[y].ravel()
    if fr.size == n:
        return fr
    c = n // fr.size
    for x in range(fr.size):
        for k in range(c):
            buf[x * c + k] = fr[x]
    return buf


@njit(nogil=True, fastmath=True, cache=True)
def correct_rows(e, d, w, o, r0, r1, mode, factor, min_white, gain, clip, thr, block, acc, sum_of):
    """Correct rows ``r0:r1`` of `e` into `o`; return how many raw values are ``>= thr``.

    e, o : (H, W, C) float32, C-contiguous. d, w : (H, W, C) or (H, W, 1) float32 (any array when the
    mode does not use it). block : int64 (y0, x0, py, px, rows, cols) of the exact lens block; acc :
    float64 (py, px * C), to which every row inside the block adds its lens cells (summed over the
    lens columns) of the output (``sum_of == SUM_OUTPUT``) or of ``w - d`` (``SUM_WHITE``); an acc
    with no rows adds nothing.
    """
    h, wd, ch = e.shape
    n = wd * ch
    y0, x0, py, px, rows, cols = block[0], block[1], block[2], block[3], block[4], block[5]
    m = px * ch
    summing = acc.shape[0] > 0
    dbuf = np.empty(n, np.float32)
    wbuf = np.empty(n, np.float32)
    white_row = np.empty(n, np.float32)  # w - d of this row, when the sums are of the white frame
    cell = np.zeros(m, np.float32)  # one row's lens cells: <= a few hundred terms, float32 is plenty
    count = 0
    zero, one = np.float32(0.0), np.float32(1.0)
    for y in range(r0, r1):
        er = e[y].ravel()
        orow = o[y].ravel()
        if mode == SCALE:
            for k in range(n):
                v = er[k]
                count += v >= thr
                r = v * factor
                if clip:
                    r = min(max(r, zero), one)
                orow[k] = r
        elif mode == DARK_SCALE:
            dr = _row(d, y, n, dbuf)
            for k in range(n):
                v = er[k]
                count += v >= thr
                r = (v - dr[k]) * factor
                if clip:
                    r = min(max(r, zero), one)
                orow[k] = r
        else:
            wr = _row(w, y, n, wbuf)
            if mode == FLAT:
                dr = _row(d, y, n, dbuf)
                for k in range(n):
                    v = er[k]
                    count += v >= thr
                    white = wr[k] - dr[k]
                    white_row[k] = white
                    r = (v - dr[k]) / max(white, min_white) * gain
                    if clip:
                        r = min(max(r, zero), one)
                    orow[k] = r
            else:
                for k in range(n):
                    v = er[k]
                    count += v >= thr
                    white_row[k] = wr[k]
                    r = v / max(wr[k], min_white) * gain
                    if clip:
                        r = min(max(r, zero), one)
                    orow[k] = r
        vy = y - y0
        if summing and 0 <= vy < rows * py:
            src = orow if sum_of == SUM_OUTPUT else white_row
            cell[:] = zero
            for j in range(cols):
                s = x0 * ch + j * m
                for k in range(m):
                    cell[k] += src[s + k]
            a = acc[vy % py]
            for k in range(m):
                a[k] += cell[k]
    return count


@njit(nogil=True, fastmath=True, cache=True)
def remap_rows(img, labels, centres, basis, du, dv, target, out, r0, r1):
    """Lens-aware bilinear sampling of the lens rows ``r0:r1`` into `out` ``(n_v, n_u, rows, cols, C)``.

    View (a, b) of lens (r, c) samples `img` (H, W, C) at ``centres[r, c] + basis @ (du[b], dv[a])``
    from the four neighbouring pixels that belong to that lens (``labels == target[r, c]``), their
    bilinear weights renormalised; where none does (impossible for n <= pitch), the nearest pixel.
    Lens row by lens row, so that the image rows read (one lens row's band) stay in the cache while
    every view's output row ``out[a, b, r]`` is written in order.
    """
    h, w, ch = img.shape
    n_v, n_u = dv.shape[0], du.shape[0]
    cols = target.shape[1]
    acc = np.zeros(ch, np.float32)
    for r in range(r0, r1):
        for a in range(n_v):
            for b in range(n_u):
                ox = basis[0, 0] * du[b] + basis[0, 1] * dv[a]
                oy = basis[1, 0] * du[b] + basis[1, 1] * dv[a]
                for c in range(cols):
                    x = centres[r, c, 0] + ox
                    y = centres[r, c, 1] + oy
                    x0 = int(np.floor(x))
                    y0 = int(np.floor(y))
                    fx = np.float32(x - x0)
                    fy = np.float32(y - y0)
                    lens = target[r, c]
                    acc[:] = 0.0
                    wsum = np.float32(0.0)
                    for k in range(4):
                        dy, dx = k // 2, k % 2
                        wgt = (fy if dy else np.float32(1.0) - fy) * (fx if dx else np.float32(1.0) - fx)
                        yi = min(max(y0 + dy, 0), h - 1)
                        xi = min(max(x0 + dx, 0), w - 1)
                        if labels[yi, xi] == lens:
                            for q in range(ch):
                                acc[q] += wgt * img[yi, xi, q]
                            wsum += wgt
                    if wsum < 1e-6:
                        yi = min(max(int(np.rint(y)), 0), h - 1)
                        xi = min(max(int(np.rint(x)), 0), w - 1)
                        for q in range(ch):
                            out[a, b, r, c, q] = img[yi, xi, q]
                    else:
                        for q in range(ch):
                            out[a, b, r, c, q] = acc[q] / wsum
