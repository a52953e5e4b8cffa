"""Augmentation of whole 4D light fields (views ``(V, U, H, W, C)`` + GT disparity ``(H, W)``).

Geometric augmentations act on the spatial axes (H, W) and the angular axes (V, U) *together*, with the
same rotation/transpose, so the HCI disparity relation ``p_view = p_centre - d * (a_view - a_centre)``
holds unchanged (apply one linear map R to both p and a: ``R p_view = R p_centre - d * R (a - a_c)``).
The star is extracted afterwards; stacks are never permuted by hand. The geometric maps themselves
(`dihedral`, `dihedral_inverse_map`, `negate`) live with the light field (`iimdepth.lightfield`): test-time
augmentation uses them too. Spatial scaling by s (`rescale`) scales disparity by s.

Photometric augmentations (gain, colour, gamma, grey, noise) are the same for every view except the
noise, which is drawn per pixel of every view.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from iimdepth.errors import InputError

def rescale(views: np.ndarray, disparity: np.ndarray, size: tuple[int, int], mask: np.ndarray | None = None):
    """Resize every view to ``size = (h, w)``; disparity is resampled (nearest) and multiplied by the scale.

    Views come back float32 in [0, 1] (uint8 input is converted).

    The scale must be the same on both axes (checked within 1 %), since disparity is one number per pixel.
    """
    import cv2

    V, U, H, W, C = views.shape
    h, w = size
    sy, sx = h / H, w / W
    if abs(sy - sx) > 0.01 * max(sy, sx):
        raise InputError(f"rescale needs one scale for both axes, got {sy:.3f} x {sx:.3f}")
    s = 0.5 * (sy + sx)
    import torch
    import torch.nn.functional as F

    # one call for all views and channels: (1, V*U*C, H, W); antialiased bilinear when shrinking
    src = views.astype(np.float32) / (np.float32(255) if views.dtype == np.uint8 else np.float32(1))
    flat = torch.from_numpy(np.ascontiguousarray(src.transpose(0, 1, 4, 2, 3).reshape(1, V * U * C, H, W)))
    res = F.interpolate(flat, size=(h, w), mode="bilinear", align_corners=False, antialias=s < 1)
    out = res.numpy().reshape(V, U, C, h, w).transpose(0, 1, 3, 4, 2).clip(0, 1)
    d = cv2.resize(np.ascontiguousarray(disparity, np.float32), (w, h), interpolation=cv2.INTER_NEAREST) * np.float32(s)
    m = None
    if mask is not None:
        m = cv2.resize(mask.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)
    return np.ascontiguousarray(out), d, m


@dataclass(frozen=True)
class Photometric:
    """One draw of the photometric augmentation: per-channel gains, gamma, grey flag, noise std."""

    gains: np.ndarray  # (C,)
    gamma: float
    grey: bool
    noise: float

    @classmethod
    def draw(cls, rng: np.random.Generator, cfg, channels: int) -> "Photometric":
        b = 1 + rng.uniform(-cfg.brightness, cfg.brightness)
        gains = b * (1 + rng.uniform(-cfg.colour, cfg.colour, size=channels))
        lo, hi = cfg.gamma
        gamma = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
        grey = bool(rng.random() < cfg.grey_prob) and channels == 3
        noise = float(rng.uniform(0, cfg.noise)) if cfg.noise > 0 else 0.0
        return cls(gains=gains.astype(np.float32), gamma=gamma, grey=grey, noise=noise)

    def lut(self) -> np.ndarray:
        """``(256, C)`` float32 lookup table of the deterministic part, for uint8 views."""
        x = np.arange(256, dtype=np.float32) / 255
        y = np.clip(x[:, None] ** self.gamma * self.gains[None, :], 0, 1)
        return y.astype(np.float32)

    def apply(self, views: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Apply to views ``(..., C)``: uint8 through the LUT, float by formula; returns float32."""
        if views.dtype == np.uint8:
            lut = self.lut()
            out = np.empty(views.shape, np.float32)
            for c in range(views.shape[-1]):
                out[..., c] = lut[views[..., c], c]
        else:
            out = np.clip(np.clip(views, 0, 1) ** self.gamma * self.gains, 0, 1).astype(np.float32)
        if self.grey:
            g = out @ np.array([0.299, 0.587, 0.114], np.float32)
            out[...] = g[..., None]
        if self.noise > 0:
            out += rng.standard_normal(out.shape, dtype=np.float32) * np.float32(self.noise)
            np.clip(out, 0, 1, out=out)
        return out
