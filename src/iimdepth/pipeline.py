"""The jobs users run, each one function composed of the package's stages (no stage logic lives here).

`run` is the main job, ``iimdepth run``: input (a raw elemental-image-array capture, or a folder of
views) -> light field -> disparity (a registered method) -> weighted median filter -> depth (optics)
-> point cloud and densified cloud -> renders -> metrics -> files and ``report.html``.
`run_batch` runs `run` over a folder of inputs in a process pool.

Output folder of `run` (every file written under a temporary name and renamed when complete; stale
temporary files of an interrupted run are removed by the next run; ``metrics.json`` is written last
and is the marker of a finished run that `run_batch` skips):

==============================  ===========================================================
``centre_view.png``             the centre view (8-bit)
``disparity_raw.*``             the method's disparity: ``.pfm``, ``.tif`` (float32), ``.png``
                                (16-bit, offset/scale in ``.png.json``), ``_colour.png``
``disparity.*``                 the same after the weighted median filter (or a copy if off)
``depth.tif``                   depth in the optics' unit (float32 TIFF), ``depth_colour.png``
``cloud.ply``                   coloured point cloud, one point per pixel (binary PLY)
``cloud_dense.ply``             densified by surface subdivision (~16x points)
``render_{top,oblique,side}.png``  renders of the dense cloud
``report.html``                 one self-contained page with every figure and number
``metrics.json``                entropy, PSD, GT errors (if any), timings, settings, choices
==============================  ===========================================================
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from iimdepth.compute import method_compute
from iimdepth.errors import IimdepthError, InputError
from iimdepth.io.atomic import to_jsonable
from iimdepth.lightfield import LightField

__all__ = ["RunSettings", "RunResult", "LoadedInput", "run", "run_batch", "load_input", "choose_method",
           "detect_input", "default_input", "STAGES", "is_finished"]

#: The stages of `run`, in order (the keys of ``metrics.json["timings_s"]``).
STAGES = ("load", "estimate", "refine", "depth", "reconstruct", "render", "metrics", "write", "report")

#: Default methods, in order (the first that can be built is used; the choice is recorded). First the
#: shipped network refined by the star cost volume around its estimate (`iimdepth.hybrid`): on antinous
#: (never trained on) MSE x100 15.1 vs 39.2 for cost-volume, BadPix(0.07) 18.2 vs 19.8 %, BadPix(0.03)
#: 36.0 vs 41.0 %; on six synthetic test scenes MSE x100 1.5-6.1x lower and BadPix(0.07) lower on five
#: (README "Beyond the paper"). The network alone (`--method cnn3d2d`) has the lowest MSE on some scenes
#: but BadPix(0.07) 60 % on antinous. Without the weights (or torch) the fallback is cost-volume, then
#: epi-st.
DEFAULT_METHODS = ("cnn3d2d-cv", "cost-volume", "epi-st")
#: Defaults for raw IIM captures: the cost volume within the IIM disparity range (`IIM_DISPARITY_RANGE`).
#: The network has seen no real microscope views (synthetic training data only): on the real antleg
#: capture its estimate spans -2.5..+1.3 px per view step, beyond the +-1 px the optics allow, and the
#: depth range doubles; the range-limited cost volume stays inside it. `--method cnn3d2d-cv` still runs it.
DEFAULT_CAPTURE_METHODS = ("cost-volume", "epi-st")

METRICS_NAME = "metrics.json"

#: Candidate disparities (px per view step) for methods that take a ``disparity_range``, on decoded
#: microscope captures: a point beyond +-1 px per view step moves by more than a lens per view and lies
#: far outside the depth of field of the views (the methods' defaults are for +-3.5 px benchmark scenes).
IIM_DISPARITY_RANGE = (-1.0, 1.0)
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
        Its window radius (px; None: ``min(H, W) // 16`` clipped to 2..7, i.e. 7 for 512 px benchmark
        views and 2..4 for microscope views of 30..76 px) and range sigma (8-bit grey levels).
    optics : str, optional
        Preset name or TOML path; None: the capture folder's ``optics.toml``, else the optical
        parameters of a README beside a capture (`iimdepth.optics.optics_from_readme`), else the HCI
        cfg, else uncalibrated (depth in disparity pixels).
    white, dark : str, optional
        White (radiometry) and dark frames of a raw capture.
    pitch : float, optional
        Lens pitch in pixels, a hint for the lattice fit of a raw capture.
    balance : {"auto", "on", "off"}
        Brightness balance between the decoded views (`iimdepth.iim.decode.balance_views`). "auto"
        balances only captures without a white frame: a flat field already removes the vignetting,
        and balancing histograms of views that differ by parallax then adds gain errors of a few
        percent (measured on simulated specimens: 0.975..1.014 where the truth is 1).
    n_views, interval : int
        Star views per direction and their interval (None: the largest that fits).
    min_signal : float, optional
        Pixels whose centre-view grey level lies below this fraction of the way from the background (1st
        percentile) to the 99th percentile are left out of the point clouds and renders (the maps keep
        them). None: decided by `signal_mask` (dark-field images: `DARK_FIELD_MIN_SIGNAL`; else 0).
    densify_levels : int
        Surface-subdivision levels of the dense cloud (2 -> ~16x points).
    render_size : int
        Render height and width in pixels.
    progress : bool
        Show a progress bar per stage (tqdm, on stderr).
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
    n_views: int = 9
    interval: int | None = None
    min_signal: float | None = None
    densify_levels: int = 2
    render_size: int = 480
    progress: bool = True

    def __post_init__(self) -> None:
        if self.wmf_radius is not None and (not isinstance(self.wmf_radius, int) or self.wmf_radius < 1):
            raise InputError(f"wmf_radius must be a positive integer, got {self.wmf_radius!r}")
        if not self.wmf_sigma > 0:
            raise InputError(f"wmf_sigma must be positive, got {self.wmf_sigma!r}")
        if not isinstance(self.n_views, int) or self.n_views < 3 or self.n_views % 2 == 0:
            raise InputError(f"n_views must be an odd integer >= 3, got {self.n_views!r}")
        if self.interval is not None and (not isinstance(self.interval, int) or self.interval < 1):
            raise InputError(f"interval must be a positive integer, got {self.interval!r}")
        if not isinstance(self.densify_levels, int) or not 1 <= self.densify_levels <= 3:
            raise InputError(f"densify_levels must be 1, 2 or 3, got {self.densify_levels!r}")
        if not isinstance(self.render_size, int) or not 64 <= self.render_size <= 4096:
            raise InputError(f"render_size must be an integer from 64 to 4096, got {self.render_size!r}")
        if self.pitch is not None and not self.pitch > 0:
            raise InputError(f"pitch must be a positive number of pixels, got {self.pitch!r}")
        if self.min_signal is not None and not (isinstance(self.min_signal, (int, float)) and 0 <= self.min_signal < 1):
            raise InputError(f"min_signal must be a fraction in [0, 1), got {self.min_signal!r}")
        if self.balance not in ("auto", "on", "off"):
            raise InputError(f"balance must be 'auto', 'on' or 'off', got {self.balance!r}")
        if not isinstance(self.method_options, dict):
            raise InputError(f"method_options must be a mapping, got {type(self.method_options).__name__}")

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


# -- input ----------------------------------------------------------------------------------------------

def default_input() -> Path:
    """The small capture shipped in the package (`iimdepth run` with no INPUT)."""
    from importlib import resources

    return Path(str(resources.files("iimdepth") / "data" / "sample"))


def detect_input(path: str | os.PathLike) -> str:
    """What `path` is: ``"capture"`` (an EIA image or capture folder), ``"hci"``, ``"views"`` or ``"batch"``.

    A folder is a batch when it is none of the single inputs but holds inputs (files or folders).
    """
    from iimdepth.io.hci import is_hci_folder
    from iimdepth.io.images import IMAGE_SUFFIXES

    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: no such file or folder")
    if p.is_file():
        if p.suffix.lower() not in IMAGE_SUFFIXES:
            raise InputError(f"{p}: not an image (expected one of {', '.join(IMAGE_SUFFIXES)}) nor a folder")
        return "capture"
    if is_hci_folder(p):
        return "hci"
    if _is_capture_folder(p):
        return "capture"
    from iimdepth.io.capture import folder_frames
    from iimdepth.io.views import DEFAULT_PATTERNS, _match

    if any(_match(p, pat) for pat in DEFAULT_PATTERNS):
        return "views"
    frames = folder_frames(p)
    if frames.has_calibration:  # a raw capture with its white/dark frames, or a series sharing them
        if len(frames.images) == 1:
            return "capture"
        if not frames.images and not any(e.is_dir() for e in p.iterdir() if not e.name.startswith(".")):
            raise InputError(f"{p}: holds calibration frames only ({', '.join(f.name for f in frames.calibration)}), "
                             f"no capture")
    entries = [e for e in p.iterdir() if not e.name.startswith(".")]
    if not entries:
        raise InputError(f"{p}: empty folder")
    if any(e.is_dir() or e.suffix.lower() in IMAGE_SUFFIXES for e in entries):
        return "batch"
    raise InputError(f"{p}: holds no capture, light-field views, or folders of them")


def _is_capture_folder(p: Path) -> bool:
    from iimdepth.io.capture import CAPTURE_JSON

    return (p / CAPTURE_JSON).is_file()


def load_input(path: str | os.PathLike, settings: RunSettings) -> LoadedInput:
    """Read `path` into a `LightField`: decode a raw capture, or read a folder of views."""
    p = Path(path)
    kind = detect_input(p)
    if kind == "batch":
        raise InputError(f"{p}: a folder of several inputs; use run_batch (the CLI does this itself)")
    if kind == "capture":
        return _load_capture(p, settings)
    if settings.white or settings.dark or settings.pitch:
        raise InputError(f"{p}: --white/--dark/--pitch apply to raw captures, but this is a folder of views")
    from iimdepth.io.views import read_lightfield

    lf = read_lightfield(p)
    optics = None
    if lf.meta.get("params"):
        from iimdepth.optics import optics_from_hci_params

        with contextlib.suppress(InputError):
            optics = optics_from_hci_params(lf.meta["params"])
    return LoadedInput(lightfield=lf, kind=kind, source=str(p), optics=optics,
                       info={"grid": list(lf.grid), "size": list(lf.size), "channels": lf.channels})


def _capture_optics(spec: Any, base: Path):
    """Optics named in a capture's metadata: a preset name, a TOML path (relative to the capture
    folder), or a table of fields."""
    from iimdepth.optics import load_optics, optics_from_dict, preset_names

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


#: Lens lattices fitted in this process, by white frame file (resolved path, mtime, size) and pitch
#: hint: the captures of a series share one white frame, and the fit (1.1-1.5 s on the 2592x2160 antleg
#: frame, 1.9 s at 4028x4028) is then done once per worker instead of once per capture.
_LATTICES: dict[tuple, Any] = {}


def _white_frame_lattice(capture, pitch: float | None):
    """The lattice of `capture`'s white frame, from `_LATTICES` when the same file was fitted before;
    None where the white frame is no file (decode then fits it itself)."""
    import warnings

    src = (capture.meta.get("source") or {}).get("white")
    if capture.white is None or not src or not os.path.isfile(src):
        return None
    st = os.stat(src)
    key = (str(Path(src).resolve()), st.st_mtime_ns, st.st_size, capture.white.shape, pitch)
    if key not in _LATTICES:
        from iimdepth.iim.grid import estimate_lattice

        if len(_LATTICES) >= 8:
            _LATTICES.clear()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            lattice = estimate_lattice(capture.white, pitch_hint=pitch, name="white frame")
        _LATTICES[key] = (lattice, [(w.message, w.category) for w in caught])
    lattice, fit_warnings = _LATTICES[key]
    for message, category in fit_warnings:  # every capture reports what its fit said
        warnings.warn(message, category, stacklevel=2)
    return lattice


def _load_capture(path: Path, settings: RunSettings) -> LoadedInput:
    """Decode a raw capture with the front end: `iimdepth.io.capture.read_capture`, then
    `iimdepth.iim.decode.decode` (lattice, flat field, pixel mapping), its ROI of usable views and the
    brightness balance between views."""
    import sys
    import warnings

    from iimdepth.iim.decode import balance_views, decode, roi
    from iimdepth.io.capture import read_capture

    capture = read_capture(path, white=settings.white, dark=settings.dark)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        full = decode(capture, lattice=_white_frame_lattice(capture, settings.pitch), pitch=settings.pitch,
                      n_star=settings.n_views, progress=settings.progress and sys.stderr.isatty())
    lf = roi(full)
    balanced = settings.balance == "on" or (settings.balance == "auto" and not full.meta.get("flat_field"))
    if balanced:
        lf = balance_views(lf)
    meta = lf.meta
    n_v, n_u = meta.get("views_per_lens", lf.grid)
    lattice = meta.get("lattice", {})
    base = path if path.is_dir() else path.parent
    optics = _capture_optics(capture.meta.get("optics"), base)
    optics_file = None
    if optics is None:  # a README beside the capture with the microscope's optical parameters
        from iimdepth.optics import find_readme_optics

        found = find_readme_optics(base)
        if found is not None:
            optics, optics_file = found[0], str(found[1])
    info = {
        "grid": list(lf.grid), "size": list(lf.size), "channels": lf.channels,
        "decoded_grid": list(full.grid), "views_per_lens": [int(n_v), int(n_u)],
        "roi_views": int(meta.get("roi_views", min(lf.grid))),
        "lattice": {k: lattice.get(k) for k in ("pitch_x", "pitch_y", "rotation_deg", "offset", "n_lenses",
                                                 "residual_px") if k in lattice},
        "frames": {k: capture.meta["source"].get(k) for k in ("eia", "white", "dark")},
        "optics_file": optics_file,
        "exact_reshape": bool(meta.get("exact", False)), "flat_field": bool(meta.get("flat_field", False)),
        "balanced": bool(balanced),
        "saturation": meta.get("saturation"),
        "warnings": [str(w.message) for w in caught],
    }
    return LoadedInput(lightfield=lf, kind="capture", source=str(path), optics=optics, info=info)


def _view_step_px(loaded: LoadedInput, optics: Any) -> float:
    """Sensor pixels per view step for the depth conversion (Eq. 3 of `iimdepth.optics`).

    The decoder samples ``n`` views evenly over one lens pitch, so a view step is ``pitch / n``; taking the
    pitch from the optics makes depth ``-d * f_MLA * n * n_medium / M^2``, independent of the relay
    magnification. A measured lattice pitch that disagrees with the optics by more than 3 % is reported.
    """
    if loaded.kind != "capture" or getattr(optics, "kind", "") != "iim":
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

def choose_method(name: str | None, options: dict | None = None, *, kind: str | None = None) -> tuple[Any, dict]:
    """Instantiate `name`, or the first default that can be built (`DEFAULT_CAPTURE_METHODS` for raw
    captures, `kind == "capture"`; `DEFAULT_METHODS` otherwise); say why in the dict."""
    from iimdepth.methods import available, get_method

    options = dict(options or {})
    if name is not None:
        return get_method(name, **options), {"name": name, "choice": "requested"}
    reasons = []
    for candidate in (DEFAULT_CAPTURE_METHODS if kind == "capture" else DEFAULT_METHODS):
        if candidate not in available():
            reasons.append(f"{candidate}: not installed")
            continue
        try:
            method = get_method(candidate, **options)
        except (IimdepthError, OSError, ImportError, TypeError) as exc:
            reasons.append(f"{candidate}: {exc}")
            continue
        why = "default" if not reasons else "default fallback (" + "; ".join(reasons) + ")"
        return method, {"name": candidate, "choice": why}
    raise InputError("no depth method available: " + "; ".join(reasons))


# -- stages -----------------------------------------------------------------------------------------------

class _Stages:
    """Times each stage and shows the progress over them (`STAGES`): a tqdm bar on a terminal, one line
    per finished stage otherwise (logs, pipes)."""

    def __init__(self, label: str, progress: bool) -> None:
        import sys

        from tqdm.auto import tqdm

        self.timings: dict[str, float] = {}
        self.label = label
        self.progress = progress
        self.tty = progress and sys.stderr.isatty()
        self.bar = tqdm(total=len(STAGES), desc=label, unit="stage", disable=not self.tty, leave=True)

    @contextlib.contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        import sys

        self.bar.set_postfix_str(name)
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.timings[name] = round(time.perf_counter() - t0, 4)
        self.bar.update(1)
        if self.progress and not self.tty:
            print(f"{self.label}: [{len(self.timings)}/{len(STAGES)}] {name} {self.timings[name]:.2f} s",
                  file=sys.stderr, flush=True)

    def close(self) -> None:
        self.bar.close()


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


def clean_partial_files(out_dir: Path) -> int:
    """Remove temporary files an interrupted run left (``.NAME.*.part*``); return how many."""
    n = 0
    if out_dir.is_dir():
        for f in out_dir.glob(".*.part*"):
            with contextlib.suppress(OSError):
                f.unlink() if f.is_file() else None
                n += 1
    return n


def is_finished(out_dir: str | os.PathLike) -> bool:
    """True when `out_dir` holds the ``metrics.json`` of a complete run."""
    p = Path(out_dir) / METRICS_NAME
    if not p.is_file():
        return False
    try:
        return json.loads(p.read_text()).get("status") == "complete"
    except (ValueError, OSError):
        return False


def run(input_path: str | os.PathLike | None, out_dir: str | os.PathLike, settings: RunSettings | None = None) -> RunResult:
    """The main job: from a capture or a folder of views to depth, point clouds, renders and a report.

    Parameters
    ----------
    input_path : path or None
        A raw EIA capture (image file or capture folder) or a folder of views (HCI or generic). None
        runs on the bundled sample (`default_input`).
    out_dir : path
        Output folder (created; files of a previous run are replaced).
    settings : RunSettings

    Returns
    -------
    RunResult
        The output folder, the metrics (as written to ``metrics.json``) and the maps.
    """
    from iimdepth import __version__
    from iimdepth.io.images import write_image
    from iimdepth.metrics import discrete_entropy, error_metrics, power_spectrum_density
    from iimdepth.optics import PixelOptics, load_optics
    from iimdepth.reconstruct import point_cloud, render_views, subdivide, write_ply
    from iimdepth.refine import weighted_median

    settings = settings or RunSettings()
    src = Path(input_path) if input_path is not None else default_input()
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder")
    # Check what can be checked before any work (the input first: choosing a method may import torch).
    kind = detect_input(src)
    if kind == "batch":
        raise InputError(f"{src}: a folder of several inputs; use run_batch (the CLI does this itself)")
    user_optics = load_optics(settings.optics) if settings.optics else None
    method, method_info = choose_method(settings.method, settings.method_options, kind=kind)

    stages = _Stages(src.name or str(src), settings.progress)
    t_start = time.perf_counter()
    try:
        with stages("load"):
            loaded = load_input(src, settings)
            lf = loaded.lightfield
        optics = user_optics or loaded.optics or PixelOptics()
        optics_file = loaded.info.get("optics_file")
        optics_source = ("--optics " + str(settings.optics) if user_optics else
                         f"found with the input ({optics_file})" if optics_file else
                         "found with the input" if loaded.optics is not None else "none (depth in pixels)")
        view_step = _view_step_px(loaded, optics)
        if (loaded.kind == "capture" and "disparity_range" not in settings.method_options
                and hasattr(method, "disparity_range")):
            from iimdepth.methods import get_method

            method = get_method(method_info["name"], **settings.method_options, disparity_range=IIM_DISPARITY_RANGE)
            method_info["defaults_for_captures"] = {"disparity_range": list(IIM_DISPARITY_RANGE)}
        with stages("estimate"):
            interval = settings.interval
            if interval is None:
                interval = lf.max_star_interval(settings.n_views)
                if interval < 1:
                    raise InputError(
                        f"{src}: a star of {settings.n_views} views per direction needs at least "
                        f"{settings.n_views}x{settings.n_views} views; this light field has "
                        f"{lf.grid[0]}x{lf.grid[1]}")
            raw = np.asarray(method.estimate(lf, interval=interval), np.float32)
            if raw.shape != lf.size:
                raise IimdepthError(f"method {method_info['name']} returned shape {raw.shape}, expected {lf.size}")
        centre = lf.centre_view
        with stages("refine"):
            wmf_radius = settings.wmf_radius or int(np.clip(min(lf.size) // 16, 2, 7))
            disp = (weighted_median(raw, centre, radius=wmf_radius, sigma=settings.wmf_sigma)
                    if settings.wmf else raw.copy())
        with stages("depth"):
            depth = optics.depth_from_disparity(disp, view_step_px=view_step).astype(np.float32)
            xyz = optics.backproject(disp, view_step_px=view_step)
        with stages("reconstruct"):
            mask, min_signal, dark_field = signal_mask(centre.mean(axis=2), settings.min_signal)
            colours = _stretch(centre) if dark_field else centre  # dim fluorescence: visible colours
            cloud = point_cloud(xyz, colours, mask=mask, unit=optics.unit)
            dense = subdivide(xyz, colours, mask=mask, levels=settings.densify_levels, unit=optics.unit)
        with stages("render"):
            background = (0, 0, 0) if dark_field else (255, 255, 255)
            renders, z_exaggeration = render_views(dense, size=(settings.render_size, settings.render_size),
                                                   background=background)
        with stages("metrics"):
            grey8 = np.clip(np.rint(centre.mean(axis=2) * 255.0), 0, 255)
            top = _crop_background(renders["top"], background)
            metrics: dict[str, Any] = {
                "discrete_entropy_depth": discrete_entropy(depth),
                "discrete_entropy_depth_raw": discrete_entropy(
                    optics.depth_from_disparity(raw, view_step_px=view_step)),
                "psd_centre_view": power_spectrum_density(grey8),
                "psd_render_top": power_spectrum_density(top.astype(np.float64)),
                "psd_renders": {k: power_spectrum_density(_crop_background(v, background).astype(np.float64))
                                for k, v in renders.items()},
            }
            gt_metrics = None
            if lf.disparity is not None:
                gt_metrics = {"raw": error_metrics(raw, lf.disparity), "filtered": error_metrics(disp, lf.disparity)}
            if lf.depth is not None and lf.meta.get("depth_unit") == optics.unit:
                ok = np.isfinite(lf.depth) & np.isfinite(depth)
                if ok.any():
                    gt_metrics = gt_metrics or {}
                    gt_metrics[f"depth_mae_{optics.unit}"] = float(np.mean(np.abs(depth[ok] - lf.depth[ok])))
        with stages("write"):
            out.mkdir(parents=True, exist_ok=True)
            stale = clean_partial_files(out)
            (out / METRICS_NAME).unlink(missing_ok=True)  # the marker goes first, comes back last
            outputs = _write_outputs(out, centre=centre, raw=raw, disp=disp, depth=depth, optics=optics,
                                     cloud=cloud, dense=dense, renders=renders, write_image=write_image,
                                     write_ply=write_ply, gt=lf.disparity)
        timings = dict(stages.timings)
        result = {
            "status": "complete",
            "iimdepth_version": __version__,
            "input": {"path": str(src), "kind": loaded.kind, "bundled_default": input_path is None,
                      "view_step_px": view_step, **loaded.info},
            "method": {**method_info, "interval": int(interval), "n_views": settings.n_views,
                       "options": to_jsonable(settings.method_options)},
            "compute": method_compute(method),
            "wmf": {"applied": settings.wmf, "radius": wmf_radius, "sigma": settings.wmf_sigma},
            "optics": {"source": optics_source, "unit": optics.unit, **to_jsonable(optics.to_dict()),
                       "derived": to_jsonable(optics.derived())},
            "disparity_px": {"raw": _stats(raw), "filtered": _stats(disp)},
            "depth": {"unit": optics.unit, **_stats(depth)},
            "point_cloud": {"points": len(cloud), "dense_points": len(dense), "min_signal": min_signal,
                            "dark_field": dark_field, "pixels_left_out": int(0 if mask is None else (~mask).sum()),
                            "densify_ratio": round(len(dense) / max(len(cloud), 1), 3),
                            "densify_levels": settings.densify_levels,
                            "render_z_exaggeration": z_exaggeration},
            "metrics": metrics,
            "ground_truth": gt_metrics,
            "settings": to_jsonable(settings.to_dict()),
            "outputs": {k: str(Path(v).relative_to(out)) for k, v in outputs.items()},
            "stale_partial_files_removed": stale,
        }
        with stages("report"):
            from iimdepth.report import write_report

            result["timings_s"] = {**timings, "report": None}
            write_report(out / "report.html", result, out)
        result["timings_s"] = {**stages.timings, "total": round(time.perf_counter() - t_start, 4)}
        from iimdepth.io.atomic import write_text_atomic

        write_text_atomic(out / METRICS_NAME, json.dumps(result, indent=2, allow_nan=False))
    finally:
        stages.close()
    return RunResult(out_dir=out, metrics=result, disparity_raw=raw, disparity=disp, depth=depth)


def _display_factor(a: np.ndarray, target: int = 256) -> int:
    return max(1, -(-target // max(1, min(a.shape[:2]))))


def _for_display(a: np.ndarray) -> np.ndarray:
    """Nearest-neighbour enlargement of a small map to at least 256 px a side (figures only; the data
    files keep the native size)."""
    k = _display_factor(a)
    return np.repeat(np.repeat(a, k, axis=0), k, axis=1) if k > 1 else a


def _write_outputs(out: Path, *, centre, raw, disp, depth, optics, cloud, dense, renders, write_image, write_ply,
                   gt) -> dict[str, Path]:
    from iimdepth.io.disparity import finite_range, write_colour_png, write_disparity_outputs, write_tiff_float

    paths: dict[str, Path] = {"centre_view": write_image(out / "centre_view.png", centre)}
    # one colour scale for raw, filtered (and GT), so the maps compare by eye
    both = np.concatenate([raw[np.isfinite(raw)], disp[np.isfinite(disp)]])
    vr = finite_range(both, percentile=0.5) if both.size else None
    for stem, a in (("disparity_raw", raw), ("disparity", disp)):
        for kind, p in write_disparity_outputs(a, out, stem, value_range=vr).items():
            paths[f"{stem}_{kind}"] = p
        if _display_factor(a) > 1:  # microscope views are tiny: a readable colour figure
            write_colour_png(out / f"{stem}_colour.png", _for_display(a), value_range=vr)
    if gt is not None:
        paths["gt_disparity_colour"] = write_colour_png(out / "gt_disparity_colour.png", _for_display(gt),
                                                        value_range=vr)
    paths["depth_tiff"] = write_tiff_float(out / "depth.tif", depth)
    paths["depth_colour"] = write_colour_png(out / "depth_colour.png", _for_display(depth), cmap="viridis_r",
                                             value_range=finite_range(depth, percentile=0.5),
                                             label=f"depth [{optics.unit}]")
    comment = f"optics {getattr(optics, 'name', '')}; x right, y down, z depth (away from the viewer)"
    paths["cloud_ply"] = write_ply(out / "cloud.ply", cloud, comment=comment)
    paths["cloud_dense_ply"] = write_ply(out / "cloud_dense.ply", dense, comment=comment)
    for name, img in renders.items():
        paths[f"render_{name}"] = write_image(out / f"render_{name}.png", img)
    return paths


# -- batch ---------------------------------------------------------------------------------------------------

def batch_items(folder: Path, exclude: tuple[str | None, ...] = ()) -> list[Path]:
    """Image files and folders of `folder` (hidden ones and the `exclude` paths, e.g. the shared white and
    dark frames, left out)."""
    from iimdepth.io.images import IMAGE_SUFFIXES

    skip = {Path(x).resolve() for x in exclude if x}
    items = []
    for e in sorted(folder.iterdir()):
        if e.name.startswith(".") or e.resolve() in skip:
            continue
        if e.is_dir() or e.suffix.lower() in IMAGE_SUFFIXES:
            items.append(e)
    return items


def _batch_worker(args: tuple[str, str, dict]) -> dict:
    src, out, settings_dict = args
    t0 = time.perf_counter()
    try:
        res = run(src, out, RunSettings(**settings_dict))
        return {"input": src, "out": out, "status": "complete", "seconds": round(time.perf_counter() - t0, 3),
                "method": res.metrics["method"]["name"]}
    except Exception as exc:  # one bad capture must not stop the batch: report it
        kind = "input error" if isinstance(exc, InputError) else type(exc).__name__
        return {"input": src, "out": out, "status": "failed", "error": f"{kind}: {exc}",
                "traceback": None if isinstance(exc, InputError) else traceback.format_exc(limit=5),
                "seconds": round(time.perf_counter() - t0, 3)}


def _init_batch_worker(threads: int) -> None:
    """Share the cores between the pool's processes: K processes of the default (all cores) threads each
    oversubscribe the CPU (torch/OpenMP and OpenCV spin and wait on each other's time slices)."""
    os.environ["OMP_NUM_THREADS"] = str(threads)  # read by torch when it is imported in this process
    try:
        import cv2

        cv2.setNumThreads(threads)
    except ImportError:  # pragma: no cover - OpenCV is a dependency
        pass


def run_batch(folder: str | os.PathLike, out_root: str | os.PathLike, settings: RunSettings | None = None, *,
              workers: int = 2, force: bool = False) -> dict:
    """`run` on every input in `folder` (files and sub-folders), ``out_root/<name>/`` each.

    ``settings.white`` / ``settings.dark`` apply to every capture (one calibration for many captures; a
    capture folder's own frames are then overridden); those files are not inputs themselves. Without
    them, a white and/or dark frame of `folder` itself, known by its name (`iimdepth.io.capture.
    folder_frames`), is the calibration of every image file in it (a series shot with one white frame).

    Finished outputs (`is_finished`) are skipped unless `force`; a failing input is reported and the
    others go on. Runs in a process pool of `workers` (1 = in this process). Writes
    ``out_root/batch.json`` and returns it as a dict (``complete``, ``skipped``, ``failed`` lists).
    """
    from concurrent.futures import ProcessPoolExecutor, as_completed
    import multiprocessing as mp

    from tqdm.auto import tqdm

    from iimdepth.io.atomic import write_text_atomic

    settings = settings or RunSettings()
    folder, out_root = Path(folder), Path(out_root)
    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder")
    if not isinstance(workers, int) or workers < 1:
        raise InputError(f"workers must be a positive integer, got {workers!r}")
    from iimdepth.io.capture import folder_frames

    own = folder_frames(folder)  # frames known by name are never inputs; used where none are given
    own_white = None if settings.white else own.frame("white")
    own_dark = None if settings.dark else own.frame("dark")
    items = batch_items(folder, exclude=(settings.white, settings.dark, *own.calibration))
    if not items:
        raise InputError(f"{folder}: no inputs (image files or folders) to process")
    names = [i.stem if i.is_file() else i.name for i in items]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise InputError(f"{folder}: several inputs would share the output folder {dupes[0]!r}")
    summary: dict[str, list] = {"complete": [], "skipped": [], "failed": []}
    todo = []
    for item, name in zip(items, names):
        out = out_root / name
        if not force and is_finished(out):
            summary["skipped"].append({"input": str(item), "out": str(out), "status": "skipped"})
        else:
            item_settings = {**settings.to_dict(), "progress": False}
            if item.is_file():  # the folder's own calibration frames, where none are given
                item_settings["white"] = settings.white or (str(own_white) if own_white else None)
                item_settings["dark"] = settings.dark or (str(own_dark) if own_dark else None)
            todo.append((str(item), str(out), item_settings))
    bar = tqdm(total=len(todo), desc="batch", unit="input", disable=not settings.progress or None)
    if workers == 1 or len(todo) <= 1:
        for job in todo:
            r = _batch_worker(job)
            summary[r["status"]].append(r)
            bar.update(1)
    else:
        n_proc = min(workers, len(todo))
        threads = max(1, (os.cpu_count() or 1) // n_proc)
        with ProcessPoolExecutor(max_workers=n_proc, mp_context=mp.get_context("spawn"),
                                 initializer=_init_batch_worker, initargs=(threads,)) as pool:
            futures = {pool.submit(_batch_worker, job): job for job in todo}
            for fut in as_completed(futures):
                try:
                    r = fut.result()
                except Exception as exc:  # a worker died (e.g. killed): the others still finish
                    src, out, _ = futures[fut]
                    r = {"input": src, "out": out, "status": "failed", "error": f"worker crashed: {exc}"}
                summary[r["status"]].append(r)
                bar.update(1)
    bar.close()
    for k in summary:
        summary[k].sort(key=lambda r: r["input"])
    out_root.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out_root / "batch.json", json.dumps(summary, indent=2))
    return summary
