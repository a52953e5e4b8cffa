"""The dock widget "Estimate depth": disparity, metric depth and the coloured point cloud of a layer
opened by the iimdepth reader, computed in a worker thread with a progress bar.

`estimate_depth_steps` is the work itself, a generator that yields each stage's name and returns the
layer data (what the worker thread runs and what tests drive without a GUI); `estimate_depth` is the
widget's function; `estimate_depth_widget` builds the magicgui widget napari docks.
"""

from __future__ import annotations

from typing import Any, Generator

from iimdepth.errors import InputError
from iimdepth.napari_plugin._reader import META_KEY, LayerData, layer_label

#: Stages of `estimate_depth_steps`, in order (the progress bar's steps).
STEPS = ("estimate", "refine", "depth", "point cloud")

#: Method choice of the widget that lets `iimdepth.pipeline.choose_method` pick, as ``iimdepth run`` does.
DEFAULT_METHOD = "default"


def _loaded_of(layer: Any):
    """The `LoadedInput` the reader stored in `layer` (reloaded from its source when the object is gone,
    e.g. after a session was saved and reopened)."""
    from iimdepth.pipeline import LoadedInput

    metadata = getattr(layer, "metadata", None)
    meta = metadata.get(META_KEY) if isinstance(metadata, dict) else None
    name = getattr(layer, "name", layer)
    if isinstance(meta, dict) and meta.get("quantity"):  # a map or cloud the widget or reader made: a result
        raise InputError(f"layer {name!r} is a {meta['quantity']} map, a result; choose the layer of the capture or "
                         f"views it came from")
    loaded, source = (meta.get("loaded"), meta.get("source")) if isinstance(meta, dict) else (None, None)
    # another plugin's or a damaged record (a string where the input was): not ours to read
    if not (isinstance(loaded, LoadedInput) or (loaded is None and isinstance(source, str) and source)):
        raise InputError(f"layer {name!r} was not opened by the iimdepth reader: open a capture or a folder of "
                         f"views with it (File > Open, plugin iimdepth)")
    if loaded is None:
        from iimdepth.napari_plugin._reader import load

        loaded = load(source)
    return loaded


def estimate_depth_steps(loaded, settings) -> Generator[str, None, list[LayerData]]:
    """The depth stages of ``iimdepth run`` (`iimdepth.pipeline`: `choose_method`, `resolve_optics`,
    `estimate`, `refine`, `to_depth`, `reconstruct`) on `loaded` with `settings` (a `RunSettings`);
    yield the name of each stage (`STEPS`) as it starts and return the layer data of the disparity
    map, the metric depth map and the point cloud (`depth_layers`)."""
    import dataclasses

    from iimdepth.optics import load_optics
    from iimdepth.pipeline import choose_method, estimate, reconstruct, refine, resolve_optics, to_depth, view_step_px

    method, method_info = choose_method(settings.method, settings.method_options, kind=loaded.kind)
    user_optics = load_optics(settings.optics) if settings.optics else None
    optics, optics_source = resolve_optics(loaded, user_optics, settings.optics)
    view_step = view_step_px(loaded, optics)
    yield STEPS[0]
    raw, interval, _ = estimate(method, loaded.lightfield, settings, source=loaded.source)
    yield STEPS[1]
    disp, _ = refine(raw, loaded.lightfield, settings)
    yield STEPS[2]
    depth, xyz = to_depth(disp, optics, view_step)
    yield STEPS[3]
    # the layer shows one point per pixel: no densified cloud beyond the minimum subdivision
    clouds = reconstruct(xyz, loaded.lightfield.centre_view, dataclasses.replace(settings, densify_levels=1),
                         unit=optics.unit)
    return depth_layers(loaded, disp, depth, clouds.cloud, optics,
                        {**method_info, "interval": int(interval), "wmf": bool(settings.wmf),
                         "optics_source": optics_source})


def depth_layers(loaded, disparity, depth, cloud, optics, method_info: dict) -> list[LayerData]:
    """Layer data: the disparity (px per view step, colour map ``turbo``) and the depth map (in the
    optics' unit, ``viridis``), both scaled by the lateral sampling in micrometres where the optics give
    one (`iimdepth.io.ome.lateral_sampling_um`), and the point cloud as 3-D points (z, y, x) coloured
    by the centre view."""
    import numpy as np

    from iimdepth.io.disparity import finite_range
    from iimdepth.io.ome import lateral_sampling_um

    s = lateral_sampling_um(optics)
    unit = "um" if s is not None else "pixel"
    scale = (s or 1.0, s or 1.0)
    name = layer_label(loaded)
    common = {"source": loaded.source, "pixel_size_um": s, "method": method_info, "optics": optics.to_dict()}
    disp_layer = (disparity, {
        "name": f"{name} disparity [px]", "colormap": "turbo", "scale": scale, "units": (unit, unit),
        "contrast_limits": finite_range(disparity, percentile=0.5),
        "metadata": {META_KEY: {**common, "quantity": "disparity", "unit": "px per view step"}}}, "image")
    depth_layer = (depth, {
        "name": f"{name} depth [{optics.unit}]", "colormap": "viridis", "scale": scale, "units": (unit, unit),
        "contrast_limits": finite_range(depth, percentile=0.5),
        "metadata": {META_KEY: {**common, "quantity": "depth", "unit": optics.unit}}}, "image")
    # napari orders coordinates (z, y, x); the cloud's are (x, y, z) in the optics' unit, x and y about the
    # image centre. Microscope (um) and uncalibrated (px) clouds are shifted onto the maps, whose pixel
    # (row, col) sits at (row, col) * scale; a camera grid's cloud (metres, perspective) keeps its frame.
    h, w = depth.shape
    pts = cloud.points.astype(np.float64)
    x, y = pts[:, 0], pts[:, 1]
    if optics.unit in ("um", "px"):
        y, x = y + (h - 1) / 2 * scale[0], x + (w - 1) / 2 * scale[1]
    spacing = s if s is not None else (float(np.ptp(x)) / max(w - 1, 1) if len(x) else 1.0) or 1.0
    cloud_unit = "pixel" if optics.unit == "px" else optics.unit
    points_layer = (np.stack([pts[:, 2], y, x], axis=1).astype(np.float32), {
        "name": f"{name} point cloud", "face_color": cloud.colours.astype(np.float32) / 255.0,
        "border_width": 0, "size": spacing, "units": (cloud_unit,) * 3,
        "metadata": {META_KEY: {**common, "quantity": "point cloud", "unit": optics.unit}}}, "points")
    return [disp_layer, depth_layer, points_layer]


def _settings(method: str, wmf: bool, interval: int, optics: str):
    from iimdepth.pipeline import RunSettings

    return RunSettings(method=None if method in ("", DEFAULT_METHOD) else method, wmf=bool(wmf),
                       interval=int(interval) or None, optics=optics.strip() or None, progress=False)


def _gui_running() -> bool:
    """True inside a running Qt application (napari's GUI), whose thread must not do the work."""
    try:
        from qtpy.QtWidgets import QApplication
    except ImportError:  # no Qt binding (qtpy's QtBindingsNotFoundError is an ImportError)
        return False
    return QApplication.instance() is not None


def estimate_depth(layer: "napari.layers.Image", method: str = DEFAULT_METHOD, wmf: bool = True,  # noqa: F821
                   interval: int = 0, optics: str = "", viewer: "napari.viewer.Viewer" = None):  # noqa: F821
    """The widget's function: estimate depth for `layer` (opened by the iimdepth reader) and add the
    disparity, depth and point-cloud layers to `viewer`.

    In napari's GUI (a running Qt application) the work runs in a worker thread
    (`napari.qt.threading.thread_worker`) with a progress bar, and the returned worker adds the layers
    when it finishes; headless (a `napari.components.ViewerModel`, scripts) it runs in this thread and
    returns the new layers.

    Parameters
    ----------
    layer : napari.layers.Image
        The centre view or views layer of a capture or view folder.
    method : str
        A method of `iimdepth.methods.available`, or ``"default"`` (as ``iimdepth run``).
    wmf : bool
        Apply the weighted median filter guided by the centre view.
    interval : int
        Star view interval; 0 = the largest that fits.
    optics : str
        A preset (``antleg``, ``paper-iim``) or TOML file; empty = the optics found with the input.
    """
    if layer is None:
        raise InputError("choose an image layer opened by the iimdepth reader")
    loaded = _loaded_of(layer)
    settings = _settings(method, wmf, interval, optics)

    def add(layer_data: list[LayerData]):
        from napari.layers import Layer

        return [viewer.add_layer(Layer.create(*ld)) for ld in layer_data] if viewer is not None else layer_data

    if not _gui_running():  # headless (a ViewerModel, a script): nothing to keep responsive
        gen = estimate_depth_steps(loaded, settings)
        while True:
            try:
                next(gen)
            except StopIteration as done:
                return add(done.value)
    from napari.qt.threading import thread_worker

    worker = thread_worker(estimate_depth_steps, progress={"total": len(STEPS), "desc": "Estimate depth"},
                           start_thread=False)(loaded, settings)
    worker.returned.connect(add)
    worker.start()
    return worker


def estimate_depth_widget():
    """The magicgui widget of `estimate_depth` (the manifest's widget command)."""
    from magicgui import magicgui

    from iimdepth.methods import available

    return magicgui(
        estimate_depth, call_button="Estimate depth",
        layer={"label": "input layer"},
        method={"choices": [DEFAULT_METHOD, *available()],
                "tooltip": "depth method; 'default' = cost-volume for captures, cnn3d2d-cv for view folders"},
        wmf={"label": "weighted median filter"},
        interval={"min": 0, "max": 16, "tooltip": "star view interval; 0 = the largest that fits"},
        optics={"tooltip": "preset (antleg, paper-iim) or TOML file; empty = found with the input"},
    )
