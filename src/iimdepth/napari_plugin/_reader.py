"""napari reader: a raw capture or a folder of views -> the centre view and the views as layers.

What opens is what ``iimdepth run`` would read (`iimdepth.io.inputs.detect_input`): an EIA image file
(its white and dark frames found beside it by name, `iimdepth.io.capture.frames_beside`), a capture
folder, an HCI or generic folder of views. Folders of several inputs (batches) and calibration frames
are left to other readers. Raw captures are decoded on reading (lattice fit, flat field, views).
The OME-TIFF maps iimdepth writes (``depth.ome.tif``) open as one image layer at their physical scale.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable

from iimdepth.errors import InputError

#: Key of the layers' ``metadata`` under which the reader stores what the widget and the writer need.
META_KEY = "iimdepth"

LayerData = tuple[Any, dict, str]


def _single_path(path: str | os.PathLike | list) -> Path | None:
    if isinstance(path, (list, tuple)):
        if len(path) != 1:
            return None
        path = path[0]
    return Path(path)


def get_reader(path: str | os.PathLike | list) -> Callable[[Any], list[LayerData]] | None:
    """`read_input` when `path` is one capture or folder of views, else None (napari asks other readers)."""
    from iimdepth.io.inputs import detect_input

    try:
        p = _single_path(path)
    except TypeError:  # not a path at all (None, bytes of another kind): not ours
        return None
    if p is None:
        return None
    if p.name.lower().endswith((".ome.tif", ".ome.tiff")) and _is_iimdepth_map(p):
        return read_ome  # a map iimdepth wrote; any other OME-TIFF may be a capture (`run` reads those)
    try:
        kind = detect_input(p)
    except (InputError, OSError):  # also a FIFO, a device, an unreadable folder
        return None
    if kind == "batch":
        return None
    if p.is_file():
        from iimdepth.io.capture import frames_beside

        try:
            frames = frames_beside(p)
        except (InputError, OSError):
            return None
        # a white or dark frame is no capture; an image with no frame beside it and no capture
        # description is most likely an ordinary image (napari's own reader opens it)
        if frames is None or not any(frames):
            return None
    return read_input


def load(path: str | os.PathLike):
    """The `iimdepth.pipeline.LoadedInput` of `path`, as ``iimdepth run`` loads it (frames beside an
    image file used as its calibration)."""
    from iimdepth.pipeline import RunSettings, load_input

    p = Path(path)
    if p.is_file():
        from iimdepth.io.capture import frames_beside

        if frames_beside(p) is None:
            raise InputError(f"{p}: a white or dark frame, not a capture")
    return load_input(p, RunSettings(progress=False))  # an image takes the frames beside it (load_input)


def layer_label(loaded) -> str:
    """The input's name, the start of its layers' names."""
    return Path(loaded.source).name or loaded.source


def layers_from_loaded(loaded) -> list[LayerData]:
    """Layer data of a loaded input: the centre view and the views as a (V, U, 1, H, W[, C]) stack (a
    slider per view axis), both scaled in micrometres where the optics found with the input give the
    lateral sampling (raw IIM captures)."""
    from iimdepth.io.ome import lateral_sampling_um

    lf = loaded.lightfield
    s = lateral_sampling_um(loaded.optics)
    rgb = lf.channels == 3
    views = lf.views if rgb else lf.views[..., 0]
    centre = views[lf.centre_index]
    unit = "um" if s is not None else "pixel"
    scale = (s or 1.0, s or 1.0)
    name = layer_label(loaded)
    meta = {"source": loaded.source, "kind": loaded.kind, "pixel_size_um": s, "loaded": loaded,
            "grid": list(lf.grid), "info": loaded.info}
    centre_layer = (centre, {"name": f"{name} centre view", "rgb": rgb, "scale": scale, "units": (unit, unit),
                             "metadata": {META_KEY: {**meta, "role": "centre view"}}}, "image")
    # (V, U, 1, H, W[, C]): a singleton z axis keeps the view axes apart from the z of the 3-D point cloud
    # the widget adds (napari aligns layers' trailing axes), so every spatial axis has the same unit
    views_layer = (views[:, :, None], {
        "name": f"{name} views", "rgb": rgb, "scale": (1.0, 1.0, scale[0], *scale), "units": ("pixel", "pixel", unit, unit, unit),
        "axis_labels": ("view row", "view column", "z", "y", "x"), "visible": False,
        "metadata": {META_KEY: {**meta, "role": "views"}}}, "image")
    return [centre_layer, views_layer]


def read_input(path: str | os.PathLike | list) -> list[LayerData]:
    """napari's ReaderFunction: the layers of `path` (`layers_from_loaded`)."""
    p = _single_path(path)
    if p is None:
        raise InputError("the iimdepth reader opens one capture or folder of views at a time")
    return layers_from_loaded(load(p))


def _is_iimdepth_map(path: Path) -> bool:
    try:
        from iimdepth.io.ome import read_ome_map

        return read_ome_map(path)[1].get("unit") is not None
    except InputError:
        return False


def read_ome(path: str | os.PathLike | list) -> list[LayerData]:
    """An OME-TIFF map written by iimdepth (``depth.ome.tif``, ``disparity.ome.tif``) as one image layer
    at its physical scale (`iimdepth.io.ome.read_ome_map`), with the colour map of the widget's layers."""
    from iimdepth.io.disparity import finite_range
    from iimdepth.io.ome import read_ome_map

    p = _single_path(path)
    a, info = read_ome_map(p)
    s = info["pixel_size_um"]
    unit = "um" if s is not None else "pixel"
    return [(a, {"name": f"{p.parent.name} {info['quantity']} [{info['unit']}]", "scale": (s or 1.0, s or 1.0),
                 "units": (unit, unit), "colormap": "viridis" if info["quantity"] == "depth" else "turbo",
                 "contrast_limits": finite_range(a, percentile=0.5),
                 "metadata": {META_KEY: {**info, "source": str(p)}}}, "image")]
