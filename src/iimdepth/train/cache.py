"""Reading the training cache (`iimdepth.train.data`'s scenes, `iimdepth.train.distill`'s targets)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from iimdepth.errors import InputError


def load_cached_array(path: Path, *, mmap: bool = False) -> np.ndarray:
    """A cached ``.npy``; `InputError` naming it (and the remedy) where it is truncated or not an array."""
    try:
        return np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise InputError(f"{path}: corrupt cache file ({exc}); delete it (or its folder) to rebuild it") from None
