"""napari writer: a depth or disparity image layer -> OME-TIFF with its pixel size and value unit."""

from __future__ import annotations

import os
from typing import Any

from iimdepth.errors import InputError
from iimdepth.napari_plugin._reader import META_KEY


def write_map(path: str | os.PathLike, data: Any, meta: dict) -> list[str]:
    """Write one 2-D image layer (`data`, napari's layer attributes `meta`) with
    `iimdepth.io.ome.write_ome_map`.

    The quantity, unit and lateral sampling come from the layer's iimdepth metadata (the layers the
    "Estimate depth" widget adds); another 2-D layer is written under its name with unit ``a.u.`` and
    no physical size. Returns the written path (napari's writer contract).
    """
    import numpy as np

    from iimdepth.io.ome import write_ome_map

    from pathlib import Path

    from iimdepth.io.atomic import check_output_file

    meta = meta if isinstance(meta, dict) else {}
    info = (meta.get("metadata") or {}).get(META_KEY) if isinstance(meta.get("metadata"), dict) else None
    info = info if isinstance(info, dict) else {}  # another plugin's (or a damaged) metadata: a plain map
    check_output_file(Path(path), what="OME-TIFF file")
    if isinstance(data, (list, tuple)) and data:  # a multiscale layer: its full-resolution level
        data = data[0]
    try:
        a = np.asarray(data)
    except ValueError as exc:
        raise InputError(f"{path}: this layer's data is no array ({exc})") from None
    if a.ndim != 2:
        raise InputError(f"{path}: the iimdepth writer saves 2-D maps (depth, disparity); this layer has shape {a.shape}")
    quantity = str(info.get("quantity") or meta.get("name") or "").strip() or "map"
    unit = str(info.get("unit") or "").strip() or "a.u."
    size = info.get("pixel_size_um")
    try:  # a number written as text by another tool is still that number
        size = None if size is None else float(size)
    except (TypeError, ValueError):
        raise InputError(f"{path}: the layer's pixel size {size!r} (iimdepth metadata) is no number") from None
    method = info.get("method").get("name") if isinstance(info.get("method"), dict) else info.get("method")
    description = "; ".join(x for x in (f"source {info['source']}" if info.get("source") else "",
                                        f"method {method}" if method else "") if x)
    return [str(write_ome_map(path, a, quantity=quantity, unit=unit, pixel_size_um=size,
                              description=description))]
