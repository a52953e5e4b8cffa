"""Optics: from disparity (pixels per view step) to depth and 3-D points in physical units.

Two kinds of instrument, each a frozen dataclass whose field names carry their units, loadable from a
TOML file (`load_optics`) or by preset name (`PRESETS`):

`IIMOptics` -- an integral-imaging microscope (IIM): a microlens array (MLA) in the intermediate image
plane of a microscope, re-imaged by a camera (relay) lens onto a sensor. Depth follows the paper's
geometry (Imtiaz et al. 2022, Eq. 1-2). For an object point (x, y, z) and elemental lens (i, j) of
pitch phi,

    (1)  X_EI(i, j) = [f_MLA f_C (i phi - x) - f_C i phi (z - f_MLA)] / [(g - f_MLA)(z - f_MLA)]
    (2)  Delta X    = f_MLA f_C phi (i2 - i1) / [(g - f_MLA)(z - f_MLA)]

(f_MLA: MLA focal length, f_C: camera-lens focal length, g: MLA to camera-lens distance; z is measured
from the MLA's focal (elemental-image) plane, so ``zeta = z - f_MLA`` is the distance of the point in
front of the MLA, towards the objective). The term ``-f_C i phi / (g - f_MLA)`` of Eq. 1 is the lens
lattice itself (the image of lens i's centre; its step ``f_C phi / (g - f_MLA)`` is the lens pitch on
the sensor), so Eq. 2 is the shift of the point *within* its elemental images from one lens to the next.

Orthographic views (pixel offset a of every elemental image forms view a) are the dual of that: the
point is seen in view a through the lens where its elemental-image offset equals a, so a view step of
``delta`` sensor pixels (1 for an exact reshape; pitch / views-per-lens after resampling) moves it by
``delta * pixel / Delta X`` lenses, i.e. view pixels, against the view index. With the HCI sign
convention of `iimdepth.lightfield` (positive disparity = nearer the viewer):

    d = - delta * pixel / Delta X(i2 - i1 = 1)
      = - delta * pixel * (g - f_MLA) * zeta / (f_MLA f_C phi)            (3)

so disparity is proportional to ``zeta`` (inversely related to Eq. 2's shift): ``zeta = -d * f_MLA *
n_lens`` with ``n_lens = f_C phi / ((g - f_MLA) pixel) / delta`` views per lens pitch. The intermediate
image is mapped back into the specimen by the microscope's axial magnification ``M^2 / n`` (lateral
magnification M, immersion index n): ``depth = zeta * n / M^2`` (micrometres, positive = farther from
the objective than the focal plane), and one view pixel (one lens) covers ``phi / M`` of the specimen.

`CameraGridOptics` -- a grid of parallel pinhole cameras, as in the HCI 4D light-field benchmark
(Honauer et al. 2016), from its ``parameters.cfg``: ``d = baseline_m * f_px * (1/Z - 1/focus_distance_m)``
with ``f_px = focal_length_mm / sensor_size_mm * width_px`` (checked to 2e-4 px on a benchmark scene).

`PixelOptics` -- no calibration: depth is the negated disparity in pixels (so that larger = farther).

Every optics object provides ``depth_from_disparity``, ``disparity_from_depth``, ``backproject`` (an
(H, W, 3) map of x, y, z in ``unit``, x right, y down, z away from the viewer) and ``to_dict``.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Union

import numpy as np

from iimdepth.errors import InputError, finite_number
from iimdepth.io.tomlfile import read_toml

__all__ = [
    "IIMOptics",
    "CameraGridOptics",
    "PixelOptics",
    "Optics",
    "PRESETS",
    "load_optics",
    "optics_from_dict",
    "optics_from_hci_params",
    "preset_names",
]


def _positive(name: str, value: Any, *, allow_none: bool = False) -> None:
    if value is None and allow_none:
        return
    if not finite_number(value) or value <= 0:
        raise InputError(f"optics: {name} must be a positive number, got {value!r:.80}")


def _as_map(disparity: Any, name: str = "disparity") -> np.ndarray:
    a = np.asarray(disparity)
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise InputError(f"{name} must be numeric, got dtype {a.dtype}")
    return a.astype(np.float64, copy=False)


def _pixel_grid(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Column and row coordinates relative to the image centre, (H, W) each."""
    h, w = shape
    yy, xx = np.meshgrid(np.arange(h) - (h - 1) / 2.0, np.arange(w) - (w - 1) / 2.0, indexing="ij")
    return xx, yy


def _to_dict(o: Any) -> dict:
    """``kind`` plus the constructor fields (what `optics_from_dict` and a TOML file take)."""
    d = {"kind": o.kind}
    d.update({f.name: getattr(o, f.name) for f in dataclasses.fields(o) if f.init and getattr(o, f.name) is not None})
    return d


def _check_2d(a: np.ndarray, name: str) -> None:
    if a.ndim != 2 or a.size == 0:
        raise InputError(f"{name} must be a non-empty 2-D (H, W) map, got shape {a.shape}")


@dataclass(frozen=True)
class IIMOptics:
    """An integral-imaging microscope (see the module docstring for Eq. 1-3).

    Parameters
    ----------
    pitch_um : float
        phi, the microlens pitch.
    f_mla_um : float
        f_MLA, the microlens focal length.
    f_camera_mm : float
        f_C, the focal length of the camera (relay) lens that images the elemental images.
    gap_mm : float
        g, the distance from the MLA to the camera lens (must exceed f_MLA).
    sensor_pixel_um : float
        The sensor's pixel pitch.
    objective_magnification : float
        M, the lateral magnification from the specimen to the MLA (intermediate image) plane.
    medium_index : float
        n, refractive index of the immersion medium (1.0 dry, 1.33 water).
    numerical_aperture : float, optional
        NA of the objective (recorded; used for the f-number match check only).
    name : str
        A label for reports.

    Examples
    --------
    >>> o = PRESETS["antleg"]
    >>> round(o.lens_pitch_px, 2)
    27.47
    >>> float(o.disparity_from_depth(o.depth_from_disparity(0.25)))
    0.25
    """

    pitch_um: float
    f_mla_um: float
    f_camera_mm: float
    gap_mm: float
    sensor_pixel_um: float
    objective_magnification: float
    medium_index: float = 1.0
    numerical_aperture: float | None = None
    name: str = "custom IIM"
    kind: str = field(default="iim", init=False)
    unit: str = field(default="um", init=False)

    def __post_init__(self) -> None:
        for f in ("pitch_um", "f_mla_um", "f_camera_mm", "gap_mm", "sensor_pixel_um", "objective_magnification",
                  "medium_index"):
            _positive(f, getattr(self, f))
        _positive("numerical_aperture", self.numerical_aperture, allow_none=True)
        # physics, not style: no immersion medium is below vacuum's index or above ~1.8 (oil 1.52,
        # special media 1.78), and NA = n sin(theta) cannot exceed n (0.5 was accepted and shrank depth 2.7x)
        if not 1.0 <= self.medium_index <= 2.0:
            raise InputError(f"optics: medium_index {self.medium_index} is no immersion medium's refractive index "
                             f"(1.0 air, 1.33 water, 1.52 oil; accepted 1.0-2.0)")
        if self.numerical_aperture is not None and self.numerical_aperture > self.medium_index:
            raise InputError(f"optics: numerical_aperture {self.numerical_aperture} exceeds the medium's index "
                             f"{self.medium_index} (NA = n sin theta <= n): a dry objective has NA < 1")
        if self.gap_mm * 1000.0 <= self.f_mla_um:
            raise InputError(
                f"optics: gap_mm (g = {self.gap_mm} mm) must exceed the MLA focal length "
                f"(f_MLA = {self.f_mla_um} um): Eq. 1-2 divide by g - f_MLA"
            )

    # -- derived quantities -------------------------------------------------------------------------
    @property
    def relay_magnification(self) -> float:
        """f_C / (g - f_MLA): the camera lens' magnification of the elemental-image plane (Eq. 1)."""
        return self.f_camera_mm * 1000.0 / (self.gap_mm * 1000.0 - self.f_mla_um)

    @property
    def lens_pitch_px(self) -> float:
        """The lens lattice's pitch on the sensor in pixels, f_C phi / ((g - f_MLA) pixel) (Eq. 1)."""
        return self.relay_magnification * self.pitch_um / self.sensor_pixel_um

    @property
    def lateral_um_per_px(self) -> float:
        """Specimen-plane size of one view pixel (one lens): phi / M."""
        return self.pitch_um / self.objective_magnification

    @property
    def axial_magnification(self) -> float:
        """M^2 / n: intermediate-image displacement per specimen displacement."""
        return self.objective_magnification**2 / self.medium_index

    @property
    def mla_f_number(self) -> float:
        return self.f_mla_um / self.pitch_um

    # -- Eq. 2 and its dual -------------------------------------------------------------------------
    def ei_shift_um(self, z_um: Any, lens_step: int = 1) -> np.ndarray:
        """Eq. 2: the shift (sensor micrometres) of a point's image between lenses `lens_step` apart.

        `z_um` is the paper's z: distance from the MLA's focal plane (z = f_MLA is the MLA plane itself,
        where the shift diverges).
        """
        z = _as_map(z_um, "z_um")
        with np.errstate(divide="ignore"):
            return (self.f_mla_um * self.f_camera_mm * 1000.0 * self.pitch_um * lens_step
                    / ((self.gap_mm * 1000.0 - self.f_mla_um) * (z - self.f_mla_um)))

    def _zeta_per_disparity(self, view_step_px: float) -> float:
        """d(zeta)/d(d) from Eq. 3: -f_MLA * lens_pitch_px / view_step_px (micrometres per px)."""
        _positive("view_step_px", view_step_px)
        return -self.f_mla_um * self.lens_pitch_px / view_step_px

    def image_offset_from_disparity(self, disparity: Any, *, view_step_px: float = 1.0) -> np.ndarray:
        """zeta = z - f_MLA (micrometres in front of the MLA) from view disparity (Eq. 3)."""
        return _as_map(disparity) * self._zeta_per_disparity(view_step_px)

    def depth_from_disparity(self, disparity: Any, *, view_step_px: float = 1.0) -> np.ndarray:
        """Specimen depth in micrometres (positive = farther from the objective than the focal plane).

        `view_step_px` is how many sensor pixels one view step spans inside an elemental image (1 for
        an exact pixel-mapping decode; lattice pitch / views per lens when the decoder resampled).
        """
        return self.image_offset_from_disparity(disparity, view_step_px=view_step_px) / self.axial_magnification

    def disparity_from_depth(self, depth_um: Any, *, view_step_px: float = 1.0) -> np.ndarray:
        """The inverse of `depth_from_disparity`."""
        return _as_map(depth_um, "depth_um") * self.axial_magnification / self._zeta_per_disparity(view_step_px)

    def backproject(self, disparity: Any, *, view_step_px: float = 1.0) -> np.ndarray:
        """(H, W, 3) float32 specimen coordinates (x right, y down, z depth) in micrometres.

        Orthographic views: a view pixel is one lens, so x, y do not depend on depth.
        """
        d = _as_map(disparity)
        _check_2d(d, "disparity")
        xx, yy = _pixel_grid(d.shape)
        s = self.lateral_um_per_px
        z = self.depth_from_disparity(d, view_step_px=view_step_px)
        return np.stack([xx * s, yy * s, z], axis=-1).astype(np.float32)

    def to_dict(self) -> dict:
        return _to_dict(self)

    def derived(self, *, view_step_px: float = 1.0) -> dict:
        """Figures derived from the fields; the depth per disparity pixel is for one view step of
        `view_step_px` sensor pixels (a run passes its own: lens pitch / views per lens)."""
        return {
            "relay_magnification": self.relay_magnification,
            "lens_pitch_px": self.lens_pitch_px,
            "lateral_um_per_px": self.lateral_um_per_px,
            "axial_magnification": self.axial_magnification,
            "mla_f_number": self.mla_f_number,
            "view_step_px": float(view_step_px),
            "depth_um_per_px_disparity": self._zeta_per_disparity(view_step_px) / self.axial_magnification,
        }


@dataclass(frozen=True)
class CameraGridOptics:
    """A grid of parallel pinhole cameras (HCI benchmark ``parameters.cfg``); depth in metres.

    ``d = baseline_m * f_px * (1/Z - 1/focus_distance_m)``, ``f_px = focal_length_mm / sensor_size_mm *
    width_px`` (Honauer et al. 2016). `backproject` gives camera coordinates of the centre view.
    """

    baseline_mm: float
    focal_length_mm: float
    sensor_size_mm: float
    width_px: int
    focus_distance_m: float
    name: str = "camera grid"
    kind: str = field(default="camera-grid", init=False)
    unit: str = field(default="m", init=False)

    def __post_init__(self) -> None:
        for f in ("baseline_mm", "focal_length_mm", "sensor_size_mm", "width_px", "focus_distance_m"):
            _positive(f, getattr(self, f))
        if self.width_px != int(self.width_px):  # a count of pixels: 24.5 was taken as it was
            raise InputError(f"optics: width_px must be a whole number of pixels, got {self.width_px!r}")
        object.__setattr__(self, "width_px", int(self.width_px))  # 512.0 from a cfg is the count 512

    @property
    def f_px(self) -> float:
        return self.focal_length_mm / self.sensor_size_mm * self.width_px

    @property
    def baseline_m(self) -> float:
        return self.baseline_mm / 1000.0

    def depth_from_disparity(self, disparity: Any, **_: Any) -> np.ndarray:
        """Z in metres; NaN where the disparity puts the point behind the cameras (1/Z <= 0)."""
        d = _as_map(disparity)
        inv = d / (self.baseline_m * self.f_px) + 1.0 / self.focus_distance_m
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(inv > 0, 1.0 / inv, np.nan)

    def disparity_from_depth(self, depth_m: Any, **_: Any) -> np.ndarray:
        z = _as_map(depth_m, "depth_m")
        with np.errstate(divide="ignore"):
            return self.baseline_m * self.f_px * (1.0 / z - 1.0 / self.focus_distance_m)

    def backproject(self, disparity: Any, **_: Any) -> np.ndarray:
        d = _as_map(disparity)
        _check_2d(d, "disparity")
        if d.shape[1] != self.width_px:
            # The cfg's f_px is for its own width; rescale the focal length to this map's width.
            scale = d.shape[1] / self.width_px
        else:
            scale = 1.0
        z = self.depth_from_disparity(d)
        xx, yy = _pixel_grid(d.shape)
        f = self.f_px * scale
        return np.stack([xx * z / f, yy * z / f, z], axis=-1).astype(np.float32)

    def to_dict(self) -> dict:
        return _to_dict(self)

    def derived(self, **_: Any) -> dict:
        return {"f_px": self.f_px, "baseline_m": self.baseline_m}


@dataclass(frozen=True)
class PixelOptics:
    """No calibration: depth = -disparity * `z_scale` (px, larger = farther); x, y in view pixels."""

    z_scale: float = 1.0
    name: str = "uncalibrated (pixels)"
    kind: str = field(default="pixels", init=False)
    unit: str = field(default="px", init=False)

    def __post_init__(self) -> None:
        _positive("z_scale", self.z_scale)

    def depth_from_disparity(self, disparity: Any, **_: Any) -> np.ndarray:
        return -_as_map(disparity) * self.z_scale

    def disparity_from_depth(self, depth: Any, **_: Any) -> np.ndarray:
        return -_as_map(depth, "depth") / self.z_scale

    def backproject(self, disparity: Any, **_: Any) -> np.ndarray:
        d = _as_map(disparity)
        _check_2d(d, "disparity")
        xx, yy = _pixel_grid(d.shape)
        return np.stack([xx, yy, self.depth_from_disparity(d)], axis=-1).astype(np.float32)

    def to_dict(self) -> dict:
        return _to_dict(self)

    def derived(self, **_: Any) -> dict:
        return {}


Optics = Union[IIMOptics, CameraGridOptics, PixelOptics]

_KINDS: dict[str, type] = {"iim": IIMOptics, "camera-grid": CameraGridOptics, "pixels": PixelOptics}


def optics_from_dict(data: dict, *, source: str = "optics") -> Optics:
    """Build optics from a mapping with ``kind`` ("iim", "camera-grid", "pixels") and the fields.

    Unknown keys and missing fields are `InputError`s naming them.
    """
    if not isinstance(data, dict):
        raise InputError(f"{source}: expected a table of optics fields, got {type(data).__name__}")
    data = dict(data)
    kind = data.pop("kind", "iim")
    if not isinstance(kind, str) or kind not in _KINDS:  # a list or table is no kind (and not hashable)
        raise InputError(f"{source}: unknown optics kind {kind!r}; expected one of {', '.join(_KINDS)}")
    cls = _KINDS[kind]
    fields_ = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields_))
    if unknown:
        raise InputError(f"{source}: unknown optics field(s) {', '.join(unknown)} for kind {kind!r}; "
                         f"known: {', '.join(fields_)}")
    required = [n for n, f in fields_.items()
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    missing = [n for n in required if n not in data]
    if missing:
        raise InputError(f"{source}: missing optics field(s) {', '.join(missing)} for kind {kind!r}")
    for k, v in data.items():
        if k == "name":
            if not isinstance(v, str):  # a label for reports: 5 or [1, 2] went into them as it was
                raise InputError(f"{source}: optics field name must be a string, got {v!r:.80}")
        elif not (isinstance(v, (int, float)) and not isinstance(v, bool)):
            raise InputError(f"{source}: optics field {k} must be a number, got {v!r}")
    try:
        return cls(**data)
    except InputError as exc:
        raise InputError(f"{source}: {exc}") from None


def _preset_path(name: str) -> Path:
    return Path(str(resources.files("iimdepth") / "data" / "optics" / f"{name}.toml"))


def preset_names() -> list[str]:
    folder = Path(str(resources.files("iimdepth") / "data" / "optics"))
    return sorted(p.stem for p in folder.glob("*.toml"))


def load_optics(spec: "str | os.PathLike | Optics") -> Optics:
    """Optics from a preset name (`preset_names`), a TOML file path, or an optics object (returned).

    The TOML holds ``kind`` and the dataclass fields at the top level (or in an ``[optics]`` table).
    """
    if isinstance(spec, (IIMOptics, CameraGridOptics, PixelOptics)):
        return spec
    text = os.fspath(spec)
    path = Path(text)
    if not path.suffix and not path.is_file():  # a folder named like a preset (an --out antleg) is no TOML
        if text not in preset_names():
            raise InputError(f"optics: {text!r} is neither a TOML file nor a preset "
                             f"(presets: {', '.join(preset_names())})")
        path = _preset_path(text)
    data = read_toml(path, what="optics file")
    if "optics" in data and isinstance(data["optics"], dict):
        extra = sorted(set(data) - {"optics"})
        if extra:
            raise InputError(f"{path}: unexpected top-level key(s) {', '.join(extra)} beside [optics]")
        data = data["optics"]
    return optics_from_dict(data, source=str(path))


def optics_from_hci_params(params: dict, *, width_px: int | None = None,
                           source: str = "parameters.cfg") -> CameraGridOptics:
    """`CameraGridOptics` from an HCI ``parameters.cfg`` (as read by `iimdepth.io.hci.read_cfg`); a
    missing or invalid field (e.g. ``sensor_size_mm = 0``) is an `InputError` naming `source`."""
    try:
        intr, extr = params["intrinsics"], params["extrinsics"]
        return CameraGridOptics(
            baseline_mm=float(extr["baseline_mm"]),
            focal_length_mm=float(intr["focal_length_mm"]),
            sensor_size_mm=float(intr["sensor_size_mm"]),
            width_px=width_px if width_px is not None else intr["image_resolution_x_px"],  # 24.5: refused, not cut
            focus_distance_m=float(extr["focus_distance_m"]),
            name=str(params.get("meta", {}).get("scene", "HCI scene")),
        )
    except KeyError as exc:
        raise InputError(f"{source}: missing field {exc} needed for depth") from None
    except (TypeError, ValueError) as exc:  # InputError is a ValueError: a value that is no valid optics
        text = str(exc).removeprefix("optics: ").replace("width_px", "image_resolution_x_px")  # the cfg's key
        raise InputError(f"{source}: {text}") from None


class _Presets(dict):
    """Lazy mapping preset name -> optics (read from the package's TOML files on first access)."""

    def __missing__(self, key: str) -> Optics:
        if key not in preset_names():
            raise KeyError(key)
        value = load_optics(key)
        self[key] = value
        return value

    def __contains__(self, key: object) -> bool:
        return isinstance(key, str) and key in preset_names()

    def keys(self):  # type: ignore[override]
        return preset_names()


#: ``PRESETS["paper-iim"]``, ``PRESETS["antleg"]`` (see ``src/iimdepth/data/optics/*.toml``).
PRESETS: dict[str, Optics] = _Presets()
