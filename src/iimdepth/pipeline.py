"""The main job, ``iimdepth run``: one function per stage, and `run`, which calls them in order.

Input (a raw elemental-image-array capture, or a folder of views) -> light field (`load_input`) ->
disparity (a registered method, `choose_method`, `estimate`) -> weighted median filter (`refine`) ->
depth (optics, `to_depth`) -> point cloud and densified cloud (`reconstruct`) -> renders (`render`) ->
metrics (`quality_metrics`, `ground_truth_metrics`) -> files (`write_outputs`), ``metrics.json``
(`run_record`) and ``report.html``. `iimdepth.batch.run_batch` runs `run` over a folder of inputs.

Output folder of `run`: built whole in a hidden temporary sibling and swapped in at the end
(`iimdepth.io.atomic.atomic_dir`), so it is always the earlier complete result or the new one, never a
mix; a rerun refuses a folder holding files that are no part of an earlier result (`check_result_dir`),
and removes what a killed run left beside it. ``metrics.json`` is the marker of a finished run that
`iimdepth.batch.run_batch` skips:

==============================  ===========================================================
``centre_view.png``             the centre view (8-bit)
``disparity_raw.*``             the method's disparity: ``.pfm``, ``.tif`` (float32), ``.png``
                                (16-bit, offset/scale in ``.png.json``), ``_colour.png``
``disparity.*``                 the same after the weighted median filter (or a copy if off)
``depth.tif``                   depth in the optics' unit (float32 TIFF), ``depth_colour.png``
``depth.ome.tif``,              depth and the filtered disparity as OME-TIFF: pixel size in um (one lens
``disparity.ome.tif``           in the specimen, for microscope optics) and the value unit (`iimdepth.io.ome`)
``cloud.ply``                   coloured point cloud, one point per pixel (binary PLY)
``cloud_dense.ply``             densified by surface subdivision (~16x points)
``render_{top,oblique,side}.png``  renders of the dense cloud
``confidence.tif``              the method's confidence, 0..1 (float32; methods that give one),
                                ``confidence_colour.png``
``consistency_map_colour.png``  the held-out views against the centre view per pixel, and
``consistency_views.png``       per view (`iimdepth.consistency`; no ground truth needed)
``report.html``                 one self-contained page with every figure and number
``metrics.json``                entropy, PSD, the held-out-view score (``consistency``), the
                                confidence (``confidence``), GT errors (if any), timings, settings
==============================  ===========================================================
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from iimdepth import __version__
from iimdepth.compute import method_compute
from iimdepth.errors import IimdepthError, InputError, InputWarning, naming
from iimdepth.iim import grid
from iimdepth.iim.decode import balance_views, decode, roi, wants_balance
from iimdepth.io.atomic import (Claim, atomic_dir, check_result_dir, clean_stale_parts, kill_point, to_jsonable,
                                write_text_atomic)
from iimdepth.io.capture import CAPTURE_JSON, folder_frames, read_capture
from iimdepth.io.disparity import finite_range, write_colour_png, write_disparity_outputs, write_tiff_float
from iimdepth.io.hci import NO_CAMERA_KINDS, decoded_views_folder, read_cfg
from iimdepth.io.images import write_image
from iimdepth.io.inputs import METRICS_NAME, default_input, detect_input
from iimdepth.io.ome import lateral_sampling_um, ome_pixel_size_um, write_ome_map
from iimdepth.io.optics_meta import find_readme_optics
from iimdepth.io.ply import PointCloud, write_ply
from iimdepth.io.views import read_lightfield
from iimdepth.lightfield import IIM_DISPARITY_BOUND, LightField
from iimdepth.methods import (accepts, available, get_method, gives_confidence, method_interval, star_step_limit,
                              star_views)
from iimdepth.methods import estimate as method_estimate
from iimdepth.metrics import (check_ground_truth, discrete_entropy, error_metrics, evaluation_mask,
                              power_spectrum_density, unscored_ground_truth)
from iimdepth.optics import PixelOptics, load_optics, optics_from_dict, optics_from_hci_params, preset_names
from iimdepth.reconstruct import point_cloud, render_views, subdivide
from iimdepth.refine import default_radius, weighted_median
from iimdepth.report import write_report
from iimdepth.threads import ordered_map

__all__ = ["RunSettings", "RunResult", "LoadedInput", "Clouds", "run", "load_input", "resolve_optics",
           "view_step_px", "choose_method", "estimate", "refine", "to_depth", "reconstruct", "render",
           "quality_metrics", "consistency_metrics", "confidence_summary", "ground_truth_metrics", "write_outputs",
           "run_record", "signal_mask", "STAGES", "is_finished", "input_fingerprint", "capture_optics", "views_read"]

#: The stages of `run`, in order (the keys of ``metrics.json["timings_s"]``).
STAGES = ("load", "estimate", "refine", "depth", "reconstruct", "render", "metrics", "write", "report")

#: Default methods, in order (the first that can be built is used; the choice is recorded). First the
#: shipped network refined by the star cost volume around its estimate (`iimdepth.hybrid`), which beats
#: the cost volume on MSE x100 and BadPix(0.07) on antinous and on most synthetic test scenes, where the
#: network alone (`--method cnn3d2d`) is rarely within 0.07 px (README "Beyond the paper"). Without the
#: weights (or torch) the fallback is occlusion-cv (no network; a lower BadPix(0.07) than cnn3d2d-cv's on
#: most scenes, a higher MSE: docs/evaluation.md), then cost-volume, then epi-st.
DEFAULT_METHODS = ("cnn3d2d-cv", "occlusion-cv", "cost-volume", "epi-st")
#: Defaults for raw IIM captures: the cost volume within the IIM disparity range (`IIM_DISPARITY_RANGE`).
#: The network has seen no real microscope views (synthetic training data only) and on a real capture
#: leaves the +-1 px per view step the optics allow; the range-limited cost volume stays inside it
#: (docs/decisions.md), and on the fixed set of simulated captures with real traits neither cnn3d2d-cv
#: nor occlusion-cv meets issue 19's rule for a switch (docs/evaluation.md). `--method cnn3d2d-cv`
#: still runs it.
DEFAULT_CAPTURE_METHODS = ("cost-volume", "epi-st")

#: Candidate disparities (px per view step) for methods that take a ``disparity_range``, on decoded
#: microscope captures (`iimdepth.lightfield.IIM_DISPARITY_BOUND`; the methods' defaults are for +-3.5 px
#: benchmark scenes).
IIM_DISPARITY_RANGE = (-IIM_DISPARITY_BOUND, IIM_DISPARITY_BOUND)
#: Default `RunSettings.min_signal` for dark-field (fluorescence) inputs, whose black, textureless
#: background has no depth: pixels below this fraction of the way from the background level (1st
#: percentile of the centre view) to its 99th percentile are left out of the point clouds.
DARK_FIELD_MIN_SIGNAL = 0.15
#: An input is dark-field when the median of its centre view is below this fraction of its 99th percentile.
DARK_FIELD_MEDIAN = 0.25


def signal_mask(grey: np.ndarray, min_signal: float | None) -> tuple[np.ndarray | None, float, bool]:
    """(mask of pixels to keep or None, the threshold used, dark_field) for a centre view `grey` (H, W).

    ``min_signal=None`` decides from the image: dark-field (median below `DARK_FIELD_MEDIAN` of the 99th
    percentile, e.g. fluorescence) uses `DARK_FIELD_MIN_SIGNAL`, bright-field keeps every pixel.
    """
    lo, mid, hi = (float(v) for v in np.percentile(grey, [1, 50, 99]))
    dark_field = hi > 0 and (mid - lo) < DARK_FIELD_MEDIAN * (hi - lo)
    if min_signal is None:
        min_signal = DARK_FIELD_MIN_SIGNAL if dark_field else 0.0
    if min_signal <= 0 or hi <= lo:
        return None, float(min_signal), bool(dark_field)
    return grey >= lo + min_signal * (hi - lo), float(min_signal), bool(dark_field)


@dataclass(frozen=True)
class RunSettings:
    """Everything `run` needs besides the input and output paths (one field per CLI option).

    Parameters
    ----------
    method : str, optional
        A name of `iimdepth.methods.available`; None picks the default (`choose_method`).
    method_options : dict
        Keyword options for the method's factory (e.g. ``{"disparity_range": [-1, 1]}``).
    wmf : bool
        Apply the weighted median filter guided by the centre view (the paper's step 5).
    wmf_radius, wmf_sigma : int or None, float
        Its window radius (px; None: `iimdepth.refine.default_radius` of the view size) and range sigma
        (8-bit grey levels).
    optics : str, optional
        Preset name or TOML path; None: the capture folder's ``optics.toml``, else the optical
        parameters of a README beside a capture (`iimdepth.io.optics_meta.readme_optics`), else the HCI
        cfg, else uncalibrated (depth in disparity pixels).
    white, dark : str, optional
        White (radiometry) and dark frames of a raw capture.
    pitch : float, optional
        Lens pitch in pixels, a hint for the lattice fit of a raw capture.
    balance : {"auto", "on", "off"}
        Brightness balance between the decoded views (`iimdepth.iim.decode.balance_views`). "auto"
        balances only captures without a white frame: a flat field already removes the vignetting,
        and balancing histograms of views that differ by parallax then adds gain errors of a few
        percent (docs/decisions.md).
    n_views : int, optional
        Star views per direction, handed to the method as its ``n_views`` (a network, which reads a fixed
        number, is refused for another); None: ``method_options["n_views"]`` where given, else 9.
    interval : int, optional
        The star's view interval (None: the largest that fits).
    min_signal : float, optional
        Pixels whose centre-view grey level lies below this fraction of the way from the background (1st
        percentile) to the 99th percentile are left out of the point clouds and renders (the maps keep
        them). None: decided by `signal_mask` (dark-field images: `DARK_FIELD_MIN_SIGNAL`; else 0).
    min_confidence : float, optional
        Pixels whose confidence (`iimdepth.methods.estimate`) is below this value (0..1) are left out of
        the point clouds and renders too; needs a method that gives a confidence. None: keep them.
    densify_levels : int, optional
        Surface-subdivision levels of the dense cloud (2 -> ~16x points). None: 2, or 1 where 2 would make
        more than `MAX_DENSE_POINTS` points (docs/pipeline.md).
    render_size : int
        Render height and width in pixels.
    progress : bool
        Show a progress bar per stage (tqdm, on stderr).
    pattern : str, optional
        View file pattern of a folder of views named otherwise than the detected layouts, e.g.
        ``"img-{v}-{u}.png"`` (`iimdepth.io.views`); the input is then that one folder of views.
    """

    method: str | None = None
    method_options: dict = field(default_factory=dict)
    wmf: bool = True
    wmf_radius: int | None = None
    wmf_sigma: float = 25.5
    optics: str | None = None
    white: str | None = None
    dark: str | None = None
    pitch: float | None = None
    balance: str = "auto"
    n_views: int | None = None
    interval: int | None = None
    min_signal: float | None = None
    min_confidence: float | None = None
    densify_levels: int | None = None
    render_size: int = 480
    progress: bool = True
    pattern: str | None = None

    def __post_init__(self) -> None:
        for name in ("n_views", "interval", "wmf_radius", "densify_levels", "render_size"):  # whole numbers
            v = getattr(self, name)
            if isinstance(v, np.integer):  # a count computed with numpy is a count
                object.__setattr__(self, name, int(v))
            elif isinstance(v, bool) or (v is not None and not isinstance(v, int)):
                raise InputError(f"{name} must be a whole number, got {v!r}")
        for name in ("wmf_sigma", "pitch", "min_signal", "min_confidence"):  # real numbers
            v = getattr(self, name)
            if isinstance(v, (np.integer, np.floating)):
                object.__setattr__(self, name, float(v))
            elif isinstance(v, bool) or (v is not None and not isinstance(v, (int, float))):
                raise InputError(f"{name} must be a number, got {v!r}")
        for name in ("wmf", "progress"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):  # 'no' would be true
                raise InputError(f"{name} must be True or False, got {getattr(self, name)!r}")
        for name in ("method", "optics", "white", "dark", "pattern"):
            v = getattr(self, name)
            if v is not None and not isinstance(v, str):
                raise InputError(f"{name} must be a string (a name or a path), got {v!r}")
        if not isinstance(self.method_options, dict):
            raise InputError(f"method_options must be a mapping, got {type(self.method_options).__name__}")
        keys = [k for k in self.method_options if not isinstance(k, str)]
        if keys:  # reached the method's factory as "keywords must be strings", a TypeError
            raise InputError(f"method_options: option names must be strings, got {keys[0]!r}")
        for name in ("optics", "white", "dark", "method"):  # --optics "" (an unset shell variable) was ignored
            if isinstance(getattr(self, name), str) and not getattr(self, name).strip():
                raise InputError(f"{name} (--{name}) is an empty string; name it or leave it out")
        given = self.method_options.get("n_views")
        if self.n_views is None:
            object.__setattr__(self, "n_views", 9 if given is None else given)
        elif given is not None and given != self.n_views:
            raise InputError(f"--views {self.n_views} and -o n_views={given} disagree; give one")
        if self.wmf_radius is not None and (not isinstance(self.wmf_radius, int) or self.wmf_radius < 1):
            raise InputError(f"wmf_radius (--wmf-radius) must be a positive integer, got {self.wmf_radius!r}")
        if not self.wmf_sigma > 0:
            raise InputError(f"wmf_sigma must be positive, got {self.wmf_sigma!r}")
        if not isinstance(self.n_views, int) or self.n_views < 3 or self.n_views % 2 == 0:
            raise InputError(f"n_views (--views) must be an odd integer >= 3, got {self.n_views!r}")
        if self.interval is not None and (not isinstance(self.interval, int) or self.interval < 1):
            raise InputError(f"interval (--interval) must be a positive integer, got {self.interval!r}")
        if self.densify_levels is not None and (not isinstance(self.densify_levels, int)
                                                or not 1 <= self.densify_levels <= 3):
            raise InputError(f"densify_levels (--densify-levels) must be 1, 2 or 3, got {self.densify_levels!r}")
        if not isinstance(self.render_size, int) or not 64 <= self.render_size <= 4096:
            raise InputError(f"render_size (--render-size) must be an integer from 64 to 4096, got {self.render_size!r}")
        if self.pitch is not None and not self.pitch > 0:
            raise InputError(f"pitch (--pitch) must be a positive number of pixels, got {self.pitch!r}")
        if self.min_signal is not None and not (isinstance(self.min_signal, (int, float)) and 0 <= self.min_signal < 1):
            raise InputError(f"min_signal (--min-signal) must be a fraction in [0, 1), got {self.min_signal!r}")
        if self.min_confidence is not None and not (
                isinstance(self.min_confidence, (int, float)) and 0 <= self.min_confidence <= 1):
            raise InputError(f"min_confidence (--min-confidence) must be a number in [0, 1], got {self.min_confidence!r}")
        from iimdepth.iim.decode import BALANCE_MODES

        if self.balance not in BALANCE_MODES:
            raise InputError(f"balance (--balance) must be one of {', '.join(BALANCE_MODES)}, got {self.balance!r}")
        if self.pattern is not None:
            from iimdepth.io.views import pattern_to_regex

            pattern_to_regex(self.pattern)  # {v} and {u} once each, or a clear error

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True, eq=False)
class LoadedInput:
    """A light field and what the loading stage learnt (kind, decode facts, optics found beside it)."""

    lightfield: LightField
    kind: str  # "capture", "hci", "views"
    source: str
    view_step_px: float = 1.0
    optics: Any = None
    info: dict = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class RunResult:
    out_dir: Path
    metrics: dict
    disparity_raw: np.ndarray
    disparity: np.ndarray
    depth: np.ndarray
    confidence: np.ndarray | None = None


# -- load -----------------------------------------------------------------------------------------------

def single_input_kind(path: Path, pattern: str | None = None) -> str:
    """`detect_input` of `path`, refusing a batch folder (`run` takes one input); with a view `pattern`
    the input is a folder of views."""
    if pattern is not None:
        if not Path(path).is_dir():
            raise InputError(f"{path}: --pattern names the views of a folder, but this is not a folder")
        return "views"
    kind = detect_input(path)
    if kind == "batch":
        raise InputError(f"{path}: a folder of several inputs; use run_batch (the CLI does this itself)")
    return kind


def load_input(path: str | os.PathLike, settings: RunSettings) -> LoadedInput:
    """Read `path` into a `LightField`: decode a raw capture, or read a folder of views."""
    p = Path(path)
    kind = single_input_kind(p, settings.pattern)
    if kind == "capture":
        return _load_capture(p, settings)
    if settings.white or settings.dark or settings.pitch:
        raise InputError(f"{p}: --white/--dark/--pitch apply to raw captures, but this is a folder of views")
    lf = read_lightfield(p, pattern=settings.pattern)
    optics, notes = None, []
    params = lf.meta.get("params")
    kind_of_cfg = (params or {}).get("meta", {}).get("kind")
    decoded = _decoded_facts(params.get("iim") or {}) if kind_of_cfg == "iim-decoded" else {}
    roi_views = (params.get("iim") or {}).get("roi_views") if decoded else None
    if isinstance(roi_views, int) and 1 <= roi_views < min(lf.grid):
        # `decode --all-views` kept the vignetted outer views; a capture's run reads only the usable ones
        notes.append(f"{p}: reads the {roi_views}x{roi_views} usable views decode found (of the {lf.grid[0]}x"
                     f"{lf.grid[1]} it kept), as a run of the capture does")
        lf = lf.crop_views(roi_views)
    if decoded:  # the optics the capture had, as decode recorded them beside its views
        optics, optics_file = _decode_summary_optics(p)
        if optics is not None:
            decoded["optics_file"] = optics_file
    if optics is None and kind_of_cfg in NO_CAMERA_KINDS:  # decode's views without optics, or arrays written
        what = ("views decoded from an integral-imaging capture carry" if kind_of_cfg == "iim-decoded"
                else "a scene written without camera parameters carries")
        notes.append(f"{p}: {what} no optics; depth is in disparity pixels (give --optics for micrometres)")
    elif params and kind_of_cfg not in NO_CAMERA_KINDS:  # invalid cfg values: an error naming the cfg
        optics = optics_from_hci_params(params, source=str(p / "parameters.cfg"))
        decoded["optics_file"] = str(p / "parameters.cfg")  # the report and metrics.json name it
        intr = params.get("intrinsics", {})
        cfg_size = (intr.get("image_resolution_y_px"), intr.get("image_resolution_x_px"))
        if tuple(lf.size) != cfg_size:  # a crop keeps the cfg's pixel size; resized views would not
            notes.append(f"{p / 'parameters.cfg'}: gives {cfg_size[1]}x{cfg_size[0]} px, the views are "
                         f"{lf.size[1]}x{lf.size[0]}; depth takes them as a crop of that sensor (its pixel size); "
                         f"if they were resized, correct image_resolution_x_px / _y_px")
    return LoadedInput(lightfield=lf, kind=kind, source=str(p), optics=optics,
                       info={"grid": list(lf.grid), "size": list(lf.size), "channels": lf.channels, **decoded,
                             **({"warnings": notes} if notes else {})})


def _decode_summary_optics(path: Path) -> tuple[Any, str | None]:
    """(optics, where they came from) that `iimdepth decode` recorded in its summary (``decode.json``) for the
    capture whose views `path` holds (the result folder or its ``views/``), (None, None) where it has none."""
    from iimdepth.io.hci import DECODE_SUMMARY

    for summary in (Path(path) / DECODE_SUMMARY, Path(path).parent / DECODE_SUMMARY):
        if summary.is_file():
            try:
                data = json.loads(summary.read_text(encoding="utf-8")).get("optics")
            except (ValueError, OSError, AttributeError):
                return None, None
            if not isinstance(data, dict):
                return None, None
            fields = {k: v for k, v in data.items() if k != "file"}
            return optics_from_dict(fields, source=f"{summary}: optics"), str(summary)
    return None, None


def _decoded_facts(iim: dict) -> dict:
    """What `iimdepth decode` recorded of the capture in its cfg's ``[iim]`` section, in the keys a capture's
    load info uses: the views per lens (the depth's view step) and the lattice pitch."""
    n = iim.get("views_per_lens")
    facts: dict = {"decoded_capture": True}
    if isinstance(n, int) and n >= 1:
        facts["views_per_lens"] = [n, n]
    pitch = {k: iim[f"{k}_px"] for k in ("pitch_x", "pitch_y") if isinstance(iim.get(f"{k}_px"), (int, float))}
    if pitch:
        facts["lattice"] = pitch
    return facts


def is_decoded_capture(path: Path) -> bool:
    """Whether `path` holds the views `iimdepth decode` wrote from a capture (``[meta] kind = iim-decoded``):
    the same data as the capture, so `run` gives it the capture's default method and search range. A cfg
    that cannot be read is left to the load stage to report."""
    cfg = (decoded_views_folder(path) or Path(path)) / "parameters.cfg"
    if not cfg.is_file():
        return False
    try:
        return read_cfg(cfg).get("meta", {}).get("kind") == "iim-decoded"
    except InputError:
        return False


def _capture_optics(spec: Any, base: Path):
    """Optics named in a capture's metadata: a preset name, a TOML path (relative to the capture
    folder), or a table of fields."""
    if spec is None:
        return None
    if isinstance(spec, dict):
        return optics_from_dict(spec, source=f"{base}: meta.optics")
    if isinstance(spec, str):
        if spec in preset_names():
            return load_optics(spec)
        path = Path(spec)
        return load_optics(path if path.is_absolute() else base / path)
    raise InputError(f"{base}: meta.optics must be a preset name, a TOML path or a table, got {spec!r}")


def capture_optics(capture, base: Path) -> tuple[Any, str | None]:
    """(optics, the file they came from) of a raw capture whose folder is `base`, (None, None) if none.

    In order: the capture's own metadata (``capture.json``'s ``meta.optics``; napari-LF's ``metadata.txt``
    calibrate section, which `iimdepth.io.capture.read_capture` puts there), the ``metadata.txt`` of
    `base` (an image of a series in a napari-LF folder), else the optical parameters of a README beside
    it (`iimdepth.io.optics_meta.find_readme_optics`). ``--optics`` overrides them (`resolve_optics`).
    """
    from iimdepth.io.napari_lf import find_lf_metadata

    spec = capture.meta.get("optics")
    optics = _capture_optics(spec, base)
    if optics is not None:  # named by the file they came from, or by the capture.json entry that chose them
        described = base / CAPTURE_JSON if (base / CAPTURE_JSON).is_file() else "the capture's metadata"
        return optics, capture.meta.get("optics_file") or (
            f"{described} (optics {spec!r})" if isinstance(spec, str) else str(described))
    lf_meta = find_lf_metadata(base)
    if lf_meta is not None and lf_meta.optics is not None:
        return optics_from_dict(lf_meta.optics, source=str(lf_meta.path)), str(lf_meta.path)
    found = find_readme_optics(base)
    if found is None:
        return None, None
    return optics_from_dict(found[0], source=str(found[1])), str(found[1])


#: Largest offset (fraction of a lens pitch, `iimdepth.iim.grid.lattice_offset`) of a capture's lenses from
#: its white frame's lattice before `run` warns: between a capture's own white frame (about 0.1) and one
#: shifted by half a lens (about 0.6); the measurements are in docs/pipeline.md ("load").
MAX_WHITE_OFFSET = 0.25

#: Lens lattices fitted in this process, by white frame file (resolved path, mtime, size) and pitch
#: hint: the captures of a series share one white frame, and the fit (a large part of a capture's time:
#: docs/pipeline.md, "Batch mode") is then done once per worker instead of once per capture.
_LATTICES: dict[tuple, Any] = {}


def warn_white_frame_offset(eia: np.ndarray, lattice: Any, name: Any) -> None:
    """An `InputWarning` where the capture's lenses sit more than `MAX_WHITE_OFFSET` of a pitch off the
    white frame's `lattice` (e.g. a white frame of another sensor area or setup); `run` and `decode`."""
    off = grid.lattice_offset(eia, lattice)
    if off > MAX_WHITE_OFFSET:
        warnings.warn(f"{name}: its lenses sit {off:.2f} of a lens pitch off the white frame's lattice "
                      f"(a white frame of the same setup: under 0.15); is the white frame from the same "
                      f"sensor area and alignment?", InputWarning, stacklevel=3)


def _white_frame_lattice(capture, pitch: float | None) -> tuple[Any, str | None]:
    """(the lattice of `capture`'s white frame, ``"reused"`` or ``"fitted"``), from `_LATTICES` when the
    same file was fitted before in this process; (None, None) where the white frame is no file (decode
    then fits it itself)."""
    src = (capture.meta.get("source") or {}).get("white")
    if capture.white is None or not src or not os.path.isfile(src):
        return None, None
    st = os.stat(src)
    key = (str(Path(src).resolve()), st.st_mtime_ns, st.st_size, capture.white.shape, pitch)
    how = "reused" if key in _LATTICES else "fitted"
    if key not in _LATTICES:
        if len(_LATTICES) >= 8:
            _LATTICES.clear()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            lattice = grid.estimate_lattice(capture.white, pitch_hint=pitch, name=f"white frame {src}")
        _LATTICES[key] = (lattice, [(w.message, w.category) for w in caught])
    lattice, fit_warnings = _LATTICES[key]
    for message, category in fit_warnings:  # every capture reports what its fit said
        warnings.warn(message, category, stacklevel=2)
    return lattice, how


def calibration_frames(path: Path, white=None, dark=None, *,
                       frames=None) -> tuple[str | None, str | None, list[str]]:
    """(white, dark, notes) a capture at `path` is decoded with (by `run` and `decode` alike): those given,
    else for an image file each missing one from the frames beside it, known by name
    (`iimdepth.io.capture.folder_frames`; none where `path` is itself a frame). Where the folder leaves it
    ambiguous (two white frames) the frame is left out and a note says why, as before frames were looked
    for. `frames`: the `folder_frames` of the folder where the caller has them already."""
    notes: list[str] = []
    p = Path(path)
    if not p.is_file() or (white is not None and dark is not None):
        return white, dark, notes
    try:
        frames = frames if frames is not None else folder_frames(p.parent)
    except InputError as exc:
        return white, dark, [f"{exc}; decoded without the frames beside {p.name}"]
    if frames.holds_frame(p):
        return white, dark, notes
    found = {}
    for kind, given in (("white", white), ("dark", dark)):
        if given is None:
            try:
                f = frames.frame(kind)
            except InputError as exc:
                notes.append(f"{exc}; decoded without a {kind} frame")
                continue
            found[kind] = str(f) if f else None
    return (white if white is not None else found.get("white"),
            dark if dark is not None else found.get("dark"), notes)


def _load_capture(path: Path, settings: RunSettings) -> LoadedInput:
    """Decode a raw capture with the front end: `iimdepth.io.capture.read_capture`, then
    `iimdepth.iim.decode.decode` (lattice, flat field, pixel mapping), its ROI of usable views and the
    brightness balance between views. An image file without ``--white``/``--dark`` takes the frames beside
    it, known by name (`calibration_frames`), as a batch of its folder and the napari reader
    do (``run image.png`` decoded without them and got other views than ``run`` on its folder)."""
    white, dark, frame_notes = calibration_frames(path, settings.white, settings.dark)
    capture = read_capture(path, white=white, dark=dark)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        white_lattice, lattice_fit = _white_frame_lattice(capture, settings.pitch)
        if white_lattice is not None:
            warn_white_frame_offset(capture.eia, white_lattice, path)
        full = decode(capture, lattice=white_lattice, pitch=settings.pitch,
                      n_star=settings.n_views, progress=settings.progress and sys.stderr.isatty())
    lf = roi(full)
    balanced = wants_balance(settings.balance, full)
    if balanced:
        lf = balance_views(lf)
    meta = lf.meta
    n_v, n_u = meta.get("views_per_lens", lf.grid)
    lattice = meta.get("lattice", {})
    optics, optics_file = capture_optics(capture, path if path.is_dir() else path.parent)
    notes = frame_notes + [str(w.message) for w in caught]
    ome_um = ome_pixel_size_um(capture.meta["source"].get("eia") or "")
    if ome_um is not None and optics is None and not settings.optics:  # a scale, but not the one depth needs
        notes.append(f"{path}: its OME-TIFF records a pixel size of {ome_um:g} um, which does not give depth (that "
                     f"needs the lens optics: pitch, focal length, magnification); depth is in disparity pixels: "
                     f"give --optics")
    info = {
        "grid": list(lf.grid), "size": list(lf.size), "channels": lf.channels,
        "decoded_grid": list(full.grid), "views_per_lens": [int(n_v), int(n_u)],
        "roi_views": int(meta.get("roi_views", min(lf.grid))),
        "lattice": {k: lattice.get(k) for k in ("pitch_x", "pitch_y", "rotation_deg", "offset", "n_lenses",
                                                 "residual_px") if k in lattice},
        "lattice_fit": lattice_fit or "fitted",  # "reused": the white frame's fit of an earlier capture
        "frames": {k: capture.meta["source"].get(k) for k in ("eia", "white", "dark")},
        "optics_file": optics_file,
        **({"ome_pixel_size_um": ome_um} if ome_um is not None else {}),  # recorded, not used by depth
        "exact_reshape": bool(meta.get("exact", False)), "flat_field": bool(meta.get("flat_field", False)),
        "balanced": bool(balanced),
        "saturation": meta.get("saturation"),
        "warnings": notes,
    }
    return LoadedInput(lightfield=lf, kind="capture", source=str(path), optics=optics, info=info)


def resolve_optics(loaded: LoadedInput, user_optics: Any = None, user_spec: str | None = None) -> tuple[Any, str]:
    """(optics, where they came from): `user_optics` (``--optics``), else those found with the input,
    else `PixelOptics` (depth in disparity pixels)."""
    optics = user_optics or loaded.optics or PixelOptics()
    optics_file = loaded.info.get("optics_file")
    source = ("--optics " + str(user_spec) if user_optics else
              f"found with the input ({optics_file})" if optics_file else
              "found with the input" if loaded.optics is not None else "none (depth in pixels)")
    return optics, source


def view_step_px(loaded: LoadedInput, optics: Any) -> float:
    """Sensor pixels per view step for the depth conversion (Eq. 3 of `iimdepth.optics`).

    The decoder samples ``n`` views evenly over one lens pitch, so a view step is ``pitch / n``; taking the
    pitch from the optics makes depth ``-d * f_MLA * n * n_medium / M^2``, independent of the relay
    magnification. A measured lattice pitch that disagrees with the optics by more than 3 % is reported.
    The views `iimdepth decode` wrote from a capture carry its views per lens and pitch, and get the same.
    """
    from_capture = loaded.kind == "capture" or loaded.info.get("decoded_capture")
    if not from_capture or getattr(optics, "kind", "") != "iim" or "views_per_lens" not in loaded.info:
        return loaded.view_step_px
    n = loaded.info["views_per_lens"][1]
    measured = loaded.info.get("lattice", {}).get("pitch_x")
    if measured:
        rel = abs(measured - optics.lens_pitch_px) / optics.lens_pitch_px
        loaded.info["pitch_vs_optics"] = {"measured_px": measured, "optics_px": optics.lens_pitch_px,
                                          "relative_difference": rel}
        if rel > 0.03:
            loaded.info.setdefault("warnings", []).append(
                f"measured lens pitch {measured:.2f} px differs from the optics' {optics.lens_pitch_px:.2f} px by "
                f"{100 * rel:.1f} %: check the optics (depth uses {n} views per lens and f_MLA)")
    return optics.lens_pitch_px / n


# -- method -----------------------------------------------------------------------------------------------

def views_read(method: Any) -> int | None:
    """Star views per direction that `method` reads (`iimdepth.methods.star_views`); None where it says
    nothing."""
    return star_views(method)


def _builds_without(candidate: str) -> bool:
    """Whether method `candidate` can be built with its own defaults (then a failure with the user's options
    is theirs to fix, not a reason to fall back to another method)."""
    try:
        get_method(candidate)
    except (IimdepthError, OSError, ImportError):
        return False
    return True


def ground_truth_beyond_range(lf: LightField, method: Any, *, option: str = "-o disparity_range") -> str | None:
    """A warning where more than 5 % of the ground truth lies outside the method's search range (a
    simulated capture whose disparities exceed the +-1 px per view step searched on captures): the
    estimate then piles up inside the range and its scores say little. None otherwise. `option` is how
    the command at hand sets the range."""
    rng = getattr(method, "disparity_range", None)
    if lf.disparity is None or rng is None:
        return None
    gt = lf.disparity[np.isfinite(lf.disparity)]
    lo, hi = float(rng[0]), float(rng[1])
    outside = float(np.mean((gt < lo) | (gt > hi))) if gt.size else 0.0
    if outside <= 0.05:
        return None
    return (f"{100 * outside:.0f} % of the ground truth ({float(gt.min()):.2f} .. {float(gt.max()):.2f} px per view "
            f"step) lies outside the searched {lo:g} .. {hi:g}: widen it with {option}=[a, b]")


def estimate_at_range_edge(raw: np.ndarray, method: Any, interval: int, signal: np.ndarray | None = None) -> str | None:
    """A warning where more than 5 % of an estimate (of the pixels with `signal`, `signal_mask`: a dark-field
    background is textureless and lands anywhere) sits at the edge of what the method can return: the
    ends of its searched ``disparity_range`` (within half a label), or, for a network alone, beyond its
    ``star_step_limit`` per star step (its training range). The scene then likely holds larger disparities
    than were looked for, and nothing else would say so without ground truth. None otherwise."""
    d = raw[np.isfinite(raw) & (True if signal is None else signal)]
    if d.size == 0:
        return None
    rng = getattr(method, "disparity_range", None)
    if rng is not None:
        lo, hi = float(rng[0]), float(rng[1])
        n = getattr(method, "n_labels", None)
        half = 0.5 * (hi - lo) / (n - 1) if isinstance(n, int) and n > 1 else 0.025 * (hi - lo)
        edge = float(np.mean((d <= lo + half) | (d >= hi - half)))
        if edge > 0.05:
            return (f"{100 * edge:.0f} % of the estimate sits at the ends of the searched {lo:g} .. {hi:g} px per "
                    f"view step: the scene's disparity likely exceeds them (widen them with -o disparity_range=[a, b]), "
                    f"or the method fails on much of the scene (compare another --method)")
        return None
    limit = star_step_limit(method)
    if limit is not None and hasattr(method, "model"):  # a network alone (a hybrid's searches reach further)
        beyond = float(np.mean(np.abs(d) * interval > limit))
        if beyond > 0.05:
            return (f"{100 * beyond:.0f} % of the estimate lies beyond the +-{limit:g} px per star step the method "
                    f"was trained on (interval {interval}): its depth there is unreliable; a plane sweep "
                    f"(--method cost-volume -o disparity_range=[a, b]) searches any range")
    return None


def _takes_n_views(name: str) -> bool:
    """Whether method `name` takes an ``n_views`` option (False where it cannot even be inspected)."""
    try:
        return accepts(name, "n_views")
    except (IimdepthError, OSError, ImportError):
        return False


def choose_method(name: str | None, options: dict | None = None, *, kind: str | None = None,
                  n_views: int | None = None) -> tuple[Any, dict]:
    """Instantiate `name`, or the first default that can be built (`DEFAULT_CAPTURE_METHODS` for raw
    captures, `kind == "capture"`; `DEFAULT_METHODS` otherwise); say why in the dict.

    On a raw capture a method that takes a ``disparity_range`` and is given none searches
    `IIM_DISPARITY_RANGE` (recorded as ``defaults_for_captures``). `n_views` (``--views``) goes to a
    method that takes ``n_views``; a method that reads another fixed number (a network) is refused
    (a default one is passed over for the next).
    """
    options = dict(options or {})

    def build(candidate: str) -> tuple[Any, dict]:
        opts = dict(options)
        if n_views is not None and accepts(candidate, "n_views"):
            opts.setdefault("n_views", n_views)
        extra = {}
        if kind == "capture" and "disparity_range" not in opts and accepts(candidate, "disparity_range"):
            opts["disparity_range"] = IIM_DISPARITY_RANGE
            extra = {"defaults_for_captures": {"disparity_range": list(IIM_DISPARITY_RANGE)}}
        method = get_method(candidate, **opts)
        reads = views_read(method)
        if n_views is not None and reads is not None and reads != n_views:
            takers = [m for m in available() if _takes_n_views(m)]
            raise InputError(f"{candidate}: reads a star of {reads} views per direction (fixed by its network), "
                             f"not --views {n_views}; --views applies to methods with an n_views option "
                             f"({', '.join(takers)}), e.g. --method {takers[0]} --views {n_views}")
        return method, extra

    if name is not None:
        method, extra = build(name)
        return method, {"name": name, "choice": "requested", **extra}
    reasons = []
    for candidate in (DEFAULT_CAPTURE_METHODS if kind == "capture" else DEFAULT_METHODS):
        if candidate not in available():
            reasons.append(f"{candidate}: not installed")
            continue
        try:
            method, extra = build(candidate)
        except (IimdepthError, OSError, ImportError) as exc:
            if (options or n_views is not None) and isinstance(exc, InputError) and _builds_without(candidate):
                # the user's own options do not fit the default: say so, rather than run another method
                raise InputError(f"{exc} (the default method is {candidate}; --method chooses one that takes "
                                 f"these options)") from None
            reasons.append(f"{candidate}: {exc}")
            continue
        why = "default" if not reasons else "default fallback (" + "; ".join(reasons) + ")"
        return method, {"name": candidate, "choice": why, **extra}
    raise InputError("no depth method available: " + "; ".join(reasons))


# -- stages -----------------------------------------------------------------------------------------------

class _Stages:
    """Times each stage and shows the progress over them (`STAGES`): a tqdm bar on a terminal, one line
    per finished stage otherwise (logs, pipes)."""

    def __init__(self, label: str, progress: bool) -> None:
        from tqdm.auto import tqdm  # lazy: its import costs more than the rest of this module's

        self.timings: dict[str, float] = {}
        self.label = label
        self.progress = progress
        self.tty = progress and sys.stderr.isatty()
        self.bar = tqdm(total=len(STAGES), desc=label, unit="stage", disable=not self.tty, leave=True)

    @contextlib.contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        self.bar.set_postfix_str(name)
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.timings[name] = round(time.perf_counter() - t0, 4)
        self.bar.update(1)
        kill_point(f"after-{name}")
        if self.progress and not self.tty:
            print(f"{self.label}: [{len(self.timings)}/{len(STAGES)}] {name} {self.timings[name]:.2f} s",
                  file=sys.stderr, flush=True)

    def close(self) -> None:
        self.bar.close()


def estimate(method: Any, lf: LightField, settings: RunSettings, *, source: str = "input"
             ) -> tuple[np.ndarray, int, np.ndarray | None]:
    """(disparity (H, W) float32 of the centre view, the star interval used, the method's confidence
    (H, W) in 0..1 or None where it gives none): `method` on `lf` at ``settings.interval``, or the
    interval it picks for a star of ``settings.n_views`` (`iimdepth.methods.method_interval`)."""
    try:
        interval = method_interval(method, lf, settings.interval, settings.n_views)
        if min(lf.size) < 2:  # checked before the work: the point cloud is a surface of pixel quads
            raise InputError(f"views of {lf.size[1]}x{lf.size[0]} px; run needs at least 2x2 px per view "
                             f"(predict writes the disparity of thinner views)")
        lf.check_texture()
        if lf.disparity is not None:  # a GT that scores nothing: refused before the work, not after it
            check_ground_truth(lf.disparity, source=source)
        raw, confidence = method_estimate(method, lf, interval=interval)
    except InputError as exc:
        raise naming(source, exc) from None
    return raw, interval, confidence


def refine(raw: np.ndarray, lf: LightField, settings: RunSettings) -> tuple[np.ndarray, int]:
    """(filtered disparity, window radius): the weighted median filter guided by the centre view, or a
    copy of `raw` where ``settings.wmf`` is off."""
    radius = settings.wmf_radius or default_radius(lf.size)
    if not settings.wmf:
        return raw.copy(), radius
    disp = weighted_median(raw, lf.centre_view, radius=radius, sigma=settings.wmf_sigma)
    return disp, radius


def wide_filter_note(radius: int, size: tuple[int, int]) -> str | None:
    """A warning where the filter's window spans more than half of the views (e.g. ``--wmf-radius 100`` on
    64 px views: the median of half the view flattens every depth edge), else None."""
    if 4 * radius <= min(size):
        return None
    return (f"--wmf-radius {radius} spans more than half of the {size[1]}x{size[0]} px views (the default here is "
            f"{default_radius(size)}): the filter flattens depth edges")


def flat_depth_note(disp: np.ndarray, depth: np.ndarray, unit: str) -> str | None:
    """A warning where the optics turn a varying disparity into one depth (to float32's precision): optics
    far off (``sensor_size_mm = 1e-300`` in a cfg) gave a constant depth map and an empty entropy, silently."""
    d, z = disp[np.isfinite(disp)], depth[np.isfinite(depth)]
    if d.size < 2 or z.size < 2 or float(np.ptp(d)) < 0.01:
        return None
    spread = float(np.ptp(z))
    if spread > 1e-6 * max(float(np.abs(z).max()), 1e-30):
        return None
    return (f"the optics map disparities of {float(d.min()):.3g} .. {float(d.max()):.3g} px onto one depth "
            f"({float(z.mean()):.4g} {unit}): the depth map carries no relief; check the optics (sensor size, "
            f"pixel size, focal lengths and their units)")


def to_depth(disp: np.ndarray, optics: Any, view_step: float) -> tuple[np.ndarray, np.ndarray]:
    """(depth (H, W) float32 in the optics' unit, coordinates (H, W, 3)) of a disparity map."""
    depth = optics.depth_from_disparity(disp, view_step_px=view_step).astype(np.float32)
    return depth, optics.backproject(disp, view_step_px=view_step)


@dataclass(frozen=True, eq=False)
class Clouds:
    """The point clouds of a run and the pixels they leave out (`signal_mask`)."""

    cloud: PointCloud
    dense: PointCloud
    mask: np.ndarray | None
    min_signal: float
    dark_field: bool
    signal: np.ndarray | None = None  # the pixels that carry signal (the mask before the confidence)
    low_confidence: int = 0  # pixels left out by ``min_confidence`` only
    no_depth: int = 0  # pixels kept by the masks whose depth is not finite (beyond the optics' range)
    dense_levels: int = 2  # the subdivision levels the dense cloud was made with

    @property
    def background(self) -> tuple[int, int, int]:
        """Render background: black behind dark-field (fluorescence) specimens, else white."""
        return (0, 0, 0) if self.dark_field else (255, 255, 255)


def reconstruct(xyz: np.ndarray, centre: np.ndarray, settings: RunSettings, *, unit: str = "",
                confidence: np.ndarray | None = None) -> Clouds:
    """One point per kept pixel (signal, `signal_mask`; and confidence, ``settings.min_confidence``),
    coloured by the centre view (contrast-stretched for dark-field inputs), and the cloud densified by
    surface subdivision."""
    signal, min_signal, dark_field = signal_mask(centre.mean(axis=2), settings.min_signal)
    mask, low = signal, 0
    if settings.min_confidence is not None and confidence is not None:
        confident = confidence >= np.float32(settings.min_confidence)
        kept = np.ones(confident.shape, bool) if signal is None else signal
        low = int((kept & ~confident).sum())
        mask = kept & confident
        if not mask.any():  # refused, not an empty cloud and blank renders
            raise InputError(f"--min-confidence {settings.min_confidence:g} leaves no pixel for the point cloud "
                             f"(the confidence reaches {float(confidence[kept].max()) if kept.any() else 0:.3f}); "
                             f"lower it")
    finite = np.isfinite(xyz).all(axis=-1)
    kept = np.ones(finite.shape, bool) if mask is None else mask
    if not (kept & finite).any():  # refused, not an empty cloud
        raise InputError("no pixel has a finite depth: the optics put every estimated disparity behind the camera "
                         "(check the optics, e.g. baseline and focus distance, or give --optics)")
    colours = _stretch(centre) if dark_field else centre  # dim fluorescence: visible colours
    cloud = point_cloud(xyz, colours, mask=mask, unit=unit)
    levels = settings.densify_levels or dense_levels(len(cloud))
    dense = subdivide(xyz, colours, mask=mask, levels=levels, unit=unit)
    return Clouds(cloud=cloud, dense=dense, mask=mask, min_signal=min_signal, dark_field=dark_field, signal=signal,
                  low_confidence=low, no_depth=int((kept & ~finite).sum()), dense_levels=levels)


#: The most points the automatic densification makes (about 220 MB of PLY with normals and colours).
MAX_DENSE_POINTS = 8_000_000


def dense_levels(points: int) -> int:
    """Subdivision levels for a cloud of `points` when none are given: 2 (about 16x, the paper's 10-20x for
    small microscope views), or 1 where 2 would exceed `MAX_DENSE_POINTS` (large views need no
    densifying to look dense, and 16x of a megapixel map is a file most viewers choke on)."""
    return 2 if points * 16 <= MAX_DENSE_POINTS else 1


def render(clouds: Clouds, settings: RunSettings) -> tuple[dict[str, np.ndarray], float]:
    """(renders of the dense cloud by viewpoint, the depth exaggeration they use)."""
    return render_views(clouds.dense, size=(settings.render_size, settings.render_size),
                        background=clouds.background)


def quality_metrics(*, centre: np.ndarray, raw_depth: np.ndarray, depth: np.ndarray, renders: dict,
                    background: tuple[int, int, int]) -> dict[str, Any]:
    """The no-reference metrics of the paper's Table 2: discrete entropy of the depth image (after and
    before the filter), PSD of the centre view and of each render."""
    grey8 = np.clip(np.rint(centre.mean(axis=2) * 255.0), 0, 255)
    top = _crop_background(renders["top"], background)
    return {
        "discrete_entropy_depth": discrete_entropy(depth),
        "discrete_entropy_depth_raw": discrete_entropy(raw_depth),
        "psd_centre_view": power_spectrum_density(grey8),
        "psd_render_top": power_spectrum_density(top.astype(np.float64)),
        "psd_renders": {k: power_spectrum_density(_crop_background(v, background).astype(np.float64))
                        for k, v in renders.items()},
    }


def consistency_metrics(lf: LightField, raw: np.ndarray, disp: np.ndarray, method: Any, interval: int,
                        signal: np.ndarray | None) -> tuple[dict[str, Any], Any]:
    """The ``consistency`` section of ``metrics.json`` and the `iimdepth.consistency.Consistency` of the
    filtered map (for its figures): the held-out-view score of the filtered and the raw map over the
    pixels that carry signal. A method that reads every view gets None and the reason."""
    from iimdepth.consistency import heldout_consistency
    from iimdepth.methods import views_read

    read = views_read(method, lf, interval=interval)
    unfiltered = np.array_equal(raw, disp, equal_nan=True)
    if unfiltered:  # no filter ran: one map, one score
        filtered = raw_score = heldout_consistency(lf, disp, read, mask=signal, keep_map=True)
    else:
        # the two scores in two threads (the z-buffer kernel, remap and numpy release the GIL): 1.37 -> 0.82 s
        # on antinous, two cores (docs/performance.md)
        filtered, raw_score = ordered_map(
            lambda job: heldout_consistency(lf, job[0], read, mask=signal, keep_map=job[1]), [(disp, True), (raw, False)])
    section = filtered.to_dict()
    section["heldout_views_mae_raw"] = raw_score.heldout_views_mae
    section["disparity"] = "raw (no filter)" if unfiltered else "filtered"
    return section, filtered


def confidence_summary(confidence: np.ndarray | None, clouds: Clouds, settings: RunSettings) -> dict | None:
    """The ``confidence`` section of ``metrics.json``: its statistics and what ``min_confidence`` left out."""
    if confidence is None:
        return None
    p10, p50, p90 = (float(v) for v in np.percentile(confidence, [10, 50, 90]))
    return {"mean": float(confidence.mean()), "p10": p10, "median": p50, "p90": p90,
            "min_confidence": settings.min_confidence, "pixels_left_out": clouds.low_confidence}


def ground_truth_metrics(lf: LightField, raw: np.ndarray, disp: np.ndarray, depth: np.ndarray,
                         unit: str) -> dict | None:
    """Errors against the light field's GT disparity (before and after the filter) and its GT depth
    where that is in the optics' `unit`; None without ground truth."""
    gt_metrics = None
    if lf.disparity is not None:
        gt_metrics = {"raw": error_metrics(raw, lf.disparity), "filtered": error_metrics(disp, lf.disparity)}
    if lf.depth is not None and lf.meta.get("depth_unit") == unit:
        # inside the HCI border, as the disparity scores beside it (it was over the whole image)
        ok = evaluation_mask(depth.shape) & np.isfinite(lf.depth) & np.isfinite(depth)
        if ok.any():
            gt_metrics = gt_metrics or {}
            gt_metrics[f"depth_mae_{unit}"] = float(np.mean(np.abs(depth[ok] - lf.depth[ok])))
    return gt_metrics


def _stats(a: np.ndarray) -> dict:
    f = a[np.isfinite(a)]
    if f.size == 0:
        return {"finite": 0}
    return {"min": float(f.min()), "max": float(f.max()), "mean": float(f.mean()), "median": float(np.median(f)),
            "finite": int(f.size), "total": int(a.size)}


def _stretch(image: np.ndarray) -> np.ndarray:
    """Contrast stretch of the 0.5..99.5 percentiles to [0, 1] (colours of dark-field clouds)."""
    lo, hi = np.percentile(image, [0.5, 99.5])
    return np.clip((image - lo) / max(hi - lo, 1e-6), 0.0, 1.0).astype(np.float32)


def _crop_background(img: np.ndarray, background=(255, 255, 255)) -> np.ndarray:
    fg = np.any(img != np.asarray(background, img.dtype), axis=2)
    if not fg.any():
        return img
    ys, xs = np.flatnonzero(fg.any(axis=1)), np.flatnonzero(fg.any(axis=0))
    return img[ys[0] : ys[-1] + 1, xs[0] : xs[-1] + 1]


def run_record(*, source: Path, bundled: bool, loaded: LoadedInput, view_step: float, method: Any,
               method_info: dict, interval: int, settings: RunSettings, wmf_radius: int, optics: Any,
               optics_source: str, raw: np.ndarray, disp: np.ndarray, depth: np.ndarray, clouds: Clouds,
               z_exaggeration: float, metrics: dict, gt_metrics: dict | None, outputs: dict[str, Path], out: Path,
               stale: int, consistency: dict | None = None, confidence: dict | None = None,
               fingerprint: str | None = None) -> dict[str, Any]:
    """The content of ``metrics.json`` (its one schema; ``timings_s`` is added by `run`)."""
    return {
        "status": "complete",
        "iimdepth_version": __version__,
        "input": {"path": str(source), "kind": loaded.kind, "bundled_default": bundled,
                  "view_step_px": view_step, **loaded.info, "fingerprint": fingerprint},
        "method": {**method_info, "interval": int(interval), "n_views": settings.n_views,
                   "options": to_jsonable(settings.method_options)},
        "compute": method_compute(method),
        "wmf": {"applied": settings.wmf, "radius": wmf_radius, "sigma": settings.wmf_sigma},
        "optics": {"source": optics_source, "unit": optics.unit, **to_jsonable(optics.to_dict()),
                   "derived": to_jsonable(optics.derived(view_step_px=view_step))},
        "disparity_px": {"raw": _stats(raw), "filtered": _stats(disp)},
        "depth": {"unit": optics.unit, **_stats(depth)},
        "point_cloud": {"points": len(clouds.cloud), "dense_points": len(clouds.dense),
                        "min_signal": clouds.min_signal, "dark_field": clouds.dark_field,
                        "pixels_left_out": int((0 if clouds.mask is None else (~clouds.mask).sum()) + clouds.no_depth),
                        "pixels_without_depth": clouds.no_depth,
                        "densify_ratio": round(len(clouds.dense) / max(len(clouds.cloud), 1), 3),
                        "densify_levels": clouds.dense_levels,
                        "densify_choice": "given" if settings.densify_levels else "auto",
                        "render_z_exaggeration": z_exaggeration},
        "metrics": metrics,
        "consistency": consistency,
        "confidence": confidence,
        "ground_truth": gt_metrics,
        "settings": to_jsonable(settings.to_dict()),
        "outputs": {k: str(Path(v).relative_to(out)) for k, v in outputs.items()},
        "stale_partial_files_removed": stale,
    }


def legacy_result_entries(out_dir: Path) -> set[str] | None:
    """The files of a run folder written before result manifests (`iimdepth.io.atomic.MANIFEST`): those
    its ``metrics.json`` lists (with their ``.json`` sidecars), itself and ``report.html``; None where it
    holds no such record."""
    try:
        record = json.loads((Path(out_dir) / METRICS_NAME).read_text())
        outputs = [Path(v).parts[0] for v in record["outputs"].values()]
    except (OSError, ValueError, KeyError, TypeError, AttributeError, IndexError):
        return None
    return {*outputs, *(f"{o}.json" for o in outputs), METRICS_NAME, "report.html"}  # + 16-bit PNGs' scales


def input_fingerprint(path: str | os.PathLike, white: str | None = None, dark: str | None = None,
                      optics: str | None = None) -> str:
    """A digest of where `path` is and of the names, sizes and modification times of the files a run of it
    reads (every file under a folder input; the white and dark frames given; the ``--optics`` file and,
    for a file input, the READMEs and napari-LF ``metadata.txt`` beside it whose optics `run` reads): a batch rerun redoes an input
    whose files or optics changed, or another input of the same name and files (`is_finished`). Costs
    one ``stat`` per file."""
    import hashlib

    from iimdepth.io.napari_lf import METADATA_NAME
    from iimdepth.io.optics_meta import README_NAMES

    p = Path(path)
    files = [p] if p.is_file() else sorted(Path(root) / name for root, _, names in os.walk(p) for name in names)
    files += [Path(f) for f in (white, dark) if f]
    if optics and Path(optics).is_file():  # a preset is named in the settings
        files.append(Path(optics))
    if p.is_file():  # the optics beside it (`capture_optics`)
        files += [p.parent / name for name in (*README_NAMES, METADATA_NAME) if (p.parent / name).is_file()]
    h = hashlib.sha256(os.fsencode(os.path.abspath(p)) + b"\0")
    for f in files:
        try:
            st = f.stat()
        except OSError:
            continue  # a dangling link: the load stage reports what it cannot read
        h.update(f"{f.relative_to(p) if f.is_relative_to(p) else f}\0{st.st_size}\0{st.st_mtime_ns}\n".encode(
            "utf-8", "surrogateescape"))
    return h.hexdigest()[:16]


def is_finished(out_dir: str | os.PathLike, settings: dict | None = None, fingerprint: str | None = None) -> bool:
    """True when `out_dir` holds the ``metrics.json`` of a complete run, and, where `settings` (a
    `RunSettings.to_dict`) are given, one made with those settings (progress bars aside): a batch rerun
    with another method or options redoes its inputs instead of keeping results of the old ones. Where
    `fingerprint` (`input_fingerprint`) is given, the input's files must be those of that run too."""
    p = Path(out_dir) / METRICS_NAME
    if not p.is_file():
        return False
    try:
        record = json.loads(p.read_text())
    except (ValueError, OSError):
        return False
    if not isinstance(record, dict) or record.get("status") != "complete":
        return False
    if fingerprint is not None and (record.get("input") or {}).get("fingerprint") != fingerprint:
        return False
    if settings is None:
        return True

    def comparable(d) -> dict:
        d = json.loads(json.dumps(to_jsonable(d)))
        return {k: v for k, v in d.items() if k != "progress"} if isinstance(d, dict) else {}

    return comparable(record.get("settings", {})) == comparable(settings)


def _warn(loaded: LoadedInput, note: str | None) -> None:
    """Add `note`, where there is one, to the warnings the run records (metrics.json) and prints."""
    if note:
        loaded.info.setdefault("warnings", []).append(note)


def run(input_path: str | os.PathLike | None, out_dir: str | os.PathLike, settings: RunSettings | None = None) -> RunResult:
    """The main job: from a capture or a folder of views to depth, point clouds, renders and a report.

    Parameters
    ----------
    input_path : path or None
        A raw EIA capture (image file or capture folder) or a folder of views (HCI or generic). None
        runs on the bundled sample (`default_input`).
    out_dir : path
        Output folder: new, empty, or an earlier result (replaced whole when the new one is complete;
        a folder holding anything else is refused before any work).
    settings : RunSettings

    Returns
    -------
    RunResult
        The output folder, the metrics (as written to ``metrics.json``) and the maps.
    """
    settings = RunSettings() if settings is None else settings
    if not isinstance(settings, RunSettings):
        raise InputError(f"settings must be a RunSettings, got {type(settings).__name__} (RunSettings(**your_dict) "
                         f"makes one)")
    for name, value in (("input_path", input_path), ("out_dir", out_dir)):
        if not isinstance(value, (str, os.PathLike)) and not (name == "input_path" and value is None):
            raise InputError(f"{name} must be a path (str or os.PathLike), got {type(value).__name__}")
    src = Path(input_path) if input_path is not None else default_input()
    out = Path(out_dir)
    frames = calibration_frames(src, settings.white, settings.dark)[:2]  # as given where src is no image file
    fingerprint = input_fingerprint(src, *frames, settings.optics)  # of the files as this run finds them
    stale = clean_stale_parts(out)  # what a killed run left beside the folder
    check_result_dir(out, legacy=legacy_result_entries)
    # Check what can be checked before any work (the input first: choosing a method may import torch).
    kind = single_input_kind(src, settings.pattern)
    user_optics = load_optics(settings.optics) if settings.optics else None
    method, method_info = choose_method(settings.method, settings.method_options,
                                        kind="capture" if kind == "capture" or is_decoded_capture(src) else kind,
                                        n_views=settings.n_views)
    if settings.min_confidence is not None and not hasattr(method, "estimate_with_confidence"):
        do = ", ".join(m for m in available() if gives_confidence(m))
        raise InputError(f"--min-confidence: method {method_info['name']} gives no confidence map (methods that "
                         f"do: {do})")

    claim = Claim(out)  # a second process running into the same folder is refused, not silently replaced
    stages = _Stages(src.name or str(src), settings.progress)
    t_start = time.perf_counter()
    try:
        with stages("load"):
            loaded = load_input(src, settings)
            lf = loaded.lightfield
            if lf.disparity is not None:  # a scene too small for the HCI border: depth yes, scores no
                why = unscored_ground_truth(lf.disparity, source=str(src))
                if why is not None:
                    loaded.info.setdefault("warnings", []).append(f"{why}; the depth is made without scores")
                    lf = dataclasses.replace(lf, disparity=None, depth=None)
        optics, optics_source = resolve_optics(loaded, user_optics, settings.optics)
        view_step = view_step_px(loaded, optics)
        from iimdepth.models.inference import barely_trained_note  # no torch import

        gt_note = ground_truth_beyond_range(lf, method)
        _warn(loaded, gt_note)
        _warn(loaded, barely_trained_note((getattr(method, "compute", None) or {}).get("weights")))
        with stages("estimate"):
            raw, interval, confidence = estimate(method, lf, settings, source=str(src))
        centre = lf.centre_view
        with stages("refine"):
            disp, wmf_radius = refine(raw, lf, settings)
        _warn(loaded, wide_filter_note(wmf_radius, lf.size) if settings.wmf else None)
        with stages("depth"):
            depth, xyz = to_depth(disp, optics, view_step)
            _warn(loaded, flat_depth_note(disp, depth, optics.unit))
        with stages("reconstruct"):
            clouds = reconstruct(xyz, centre, settings, unit=optics.unit, confidence=confidence)
            # on the pixels with signal (`clouds.signal`); the GT's own warning, where there is one, says it exactly
            _warn(loaded, None if gt_note else estimate_at_range_edge(raw, method, interval, clouds.signal))
            if clouds.no_depth > 0.05 * (len(clouds.cloud) + clouds.no_depth):
                loaded.info.setdefault("warnings", []).append(
                    f"{100 * clouds.no_depth / (len(clouds.cloud) + clouds.no_depth):.1f} % of the pixels have no "
                    f"depth (the optics put their disparity behind the camera) and are left out of depth.tif and "
                    f"the point clouds: check the optics")
        with stages("render"):
            renders, z_exaggeration = render(clouds, settings)
        with stages("metrics"):
            raw_depth = optics.depth_from_disparity(raw, view_step_px=view_step)
            metrics = quality_metrics(centre=centre, raw_depth=raw_depth, depth=depth, renders=renders,
                                      background=clouds.background)
            gt_metrics = ground_truth_metrics(lf, raw, disp, depth, optics.unit)
            consistency, held_out = consistency_metrics(lf, raw, disp, method, interval, clouds.signal)
            confidence_info = confidence_summary(confidence, clouds, settings)
        with atomic_dir(out, overwrite=True, manifest=True) as tmp:  # swapped in whole at the end
            with stages("write"):
                outputs = write_outputs(tmp, centre=centre, raw=raw, disp=disp, depth=depth, optics=optics,
                                        clouds=clouds, renders=renders, gt=lf.disparity, confidence=confidence,
                                        held_out=held_out)
            result = run_record(source=src, bundled=input_path is None, loaded=loaded, view_step=view_step,
                                method=method, method_info=method_info, interval=interval, settings=settings,
                                wmf_radius=wmf_radius, optics=optics, optics_source=optics_source, raw=raw,
                                disp=disp, depth=depth, clouds=clouds, z_exaggeration=z_exaggeration,
                                metrics=metrics, gt_metrics=gt_metrics, outputs=outputs, out=tmp, stale=stale,
                                consistency=consistency, confidence=confidence_info, fingerprint=fingerprint)
            with stages("report"):
                result["timings_s"] = {**stages.timings, "report": None}
                write_report(tmp / "report.html", result, tmp)
            result["timings_s"] = {**stages.timings, "total": round(time.perf_counter() - t_start, 4)}
            write_text_atomic(tmp / METRICS_NAME, json.dumps(result, indent=2, allow_nan=False))
    finally:
        stages.close()
        claim.release()
    return RunResult(out_dir=out, metrics=result, disparity_raw=raw, disparity=disp, depth=depth,
                     confidence=confidence)


def _display_factor(a: np.ndarray, target: int = 256) -> int:
    return max(1, -(-target // max(1, min(a.shape[:2]))))


def _for_display(a: np.ndarray) -> np.ndarray:
    """Nearest-neighbour enlargement of a small map to at least 256 px a side (figures only; the data
    files keep the native size)."""
    k = _display_factor(a)
    return np.repeat(np.repeat(a, k, axis=0), k, axis=1) if k > 1 else a


def shared_colour_range(*maps: np.ndarray | None) -> tuple[float, float] | None:
    """One colour scale (0.5..99.5 percentiles of the finite values of all `maps`, None ones skipped) for
    the raw, filtered and GT disparity figures, so that they compare by eye; the GT's values are in it, or a
    GT beyond the estimate's range would be painted clipped to it."""
    values = [a[np.isfinite(a)] for a in maps if a is not None]
    both = np.concatenate(values) if values else np.empty(0, np.float32)
    return finite_range(both, percentile=0.5) if both.size else None


def write_outputs(out: Path, *, centre: np.ndarray, raw: np.ndarray, disp: np.ndarray, depth: np.ndarray,
                  optics: Any, clouds: Clouds, renders: dict[str, np.ndarray],
                  gt: np.ndarray | None = None, confidence: np.ndarray | None = None,
                  held_out: Any = None) -> dict[str, Path]:
    """Write every output file of a run into `out` (each atomically); return them by key."""
    paths: dict[str, Path] = {"centre_view": write_image(out / "centre_view.png", centre)}
    vr = shared_colour_range(raw, disp, gt)
    for stem, a in (("disparity_raw", raw), ("disparity", disp)):
        for kind, p in write_disparity_outputs(a, out, stem, value_range=vr).items():
            paths[f"{stem}_{kind}"] = p
        if _display_factor(a) > 1:  # microscope views are tiny: a readable colour figure
            write_colour_png(out / f"{stem}_colour.png", _for_display(a), value_range=vr)
    if gt is not None:
        paths["gt_disparity_colour"] = write_colour_png(out / "gt_disparity_colour.png", _for_display(gt),
                                                        value_range=vr)
    paths["depth_tiff"] = write_tiff_float(out / "depth.tif", depth)
    # the same maps as OME-TIFF with their physical pixel size and value unit (Fiji, napari, OMERO)
    pixel_um = lateral_sampling_um(optics)
    about = f"optics {getattr(optics, 'name', '')}"
    paths["depth_ome_tiff"] = write_ome_map(out / "depth.ome.tif", depth, quantity="depth", unit=optics.unit,
                                            pixel_size_um=pixel_um, description=about)
    paths["disparity_ome_tiff"] = write_ome_map(out / "disparity.ome.tif", disp, quantity="disparity",
                                                unit="px per view step", pixel_size_um=pixel_um, description=about)
    paths["depth_colour"] = write_colour_png(out / "depth_colour.png", _for_display(depth), cmap="viridis_r",
                                             value_range=finite_range(depth, percentile=0.5),
                                             label=f"depth [{optics.unit}]")
    comment = f"optics {getattr(optics, 'name', '')}; x right, y down, z depth (away from the viewer)"
    paths["cloud_ply"] = write_ply(out / "cloud.ply", clouds.cloud, comment=comment)
    paths["cloud_dense_ply"] = write_ply(out / "cloud_dense.ply", clouds.dense, comment=comment)
    for name, img in renders.items():
        paths[f"render_{name}"] = write_image(out / f"render_{name}.png", img)
    if confidence is not None:
        paths["confidence_tiff"] = write_tiff_float(out / "confidence.tif", confidence)
        paths["confidence_colour"] = write_colour_png(out / "confidence_colour.png", _for_display(confidence),
                                                      cmap="cividis", value_range=(0.0, 1.0), label="confidence")
    if held_out is not None and held_out.map is not None:
        from iimdepth.consistency import per_view_figure

        finite = held_out.map[np.isfinite(held_out.map)]
        paths["consistency_map_colour"] = write_colour_png(
            out / "consistency_map_colour.png", _for_display(held_out.map), cmap="magma",
            value_range=(0.0, max(float(np.percentile(finite, 99)), 1e-6) if finite.size else 1.0),
            label="|held-out view - centre|")
        paths["consistency_views"] = per_view_figure(held_out, out / "consistency_views.png")
    return paths
