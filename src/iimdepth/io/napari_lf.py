"""napari-LF's ``metadata.txt``: the calibration frames, the light field and the optics of a capture folder.

napari-LF (the light-field microscopy toolbox for napari) keeps a JSON file ``metadata.txt`` beside a
capture. What iimdepth reads from it:

==========================================  ======================================================
``calibrate.radiometry_frame_file``         the white (radiometry) frame, relative to the folder
``calibrate.dark_frame_file``               the dark frame
``rectify.input_file`` (else                the light field (EIA) image
``deconvolve.input_file``)
``calibrate.ulens_pitch``                   microlens pitch, um
``calibrate.pixel_size``                    the (effective) sensor pixel, um
``calibrate.ulens_focal_length``            microlens focal length, um
``calibrate.objective_magnification``       lateral magnification M
``calibrate.objective_na``                  numerical aperture (recorded)
``calibrate.medium_index``                  immersion index n (default 1)
``calibrate.tubelens_focal_length``         mm, ``calibrate.center_wavelength`` nm: recorded
                                            (warned outside 20-1000 mm, 150-3000 nm); depth
                                            depends on neither (Eq. 3 of `iimdepth.optics`)
==========================================  ======================================================

Every other key (napari-LF's reconstruction settings, ``hw``, ``main``, ``ulens_focal_distance``) is
ignored. A value of the wrong type or out of range is an `InputError` naming the file, the key and
the value. Empty strings and nulls count as absent (napari-LF writes ``"calibration_file": null``).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from iimdepth.errors import InputError, finite_number

__all__ = ["METADATA_NAME", "LFMetadata", "read_lf_metadata", "find_lf_metadata"]

METADATA_NAME = "metadata.txt"

#: (key in the calibrate section, unit) of the optical parameters, in the order of the table above.
OPTICS_KEYS = (("ulens_pitch", "um"), ("pixel_size", "um"), ("ulens_focal_length", "um"),
               ("objective_magnification", "x"), ("objective_na", ""), ("medium_index", ""),
               ("tubelens_focal_length", "mm"), ("center_wavelength", "nm"))
#: Plausible values of the recorded-only parameters (napari-LF's units), and what a value outside says.
_RECORDED_RANGE = {"center_wavelength": (150.0, 3000.0, "nm", "napari-LF takes it in nm (593, not 0.593 um)"),
                   "tubelens_focal_length": (20.0, 1000.0, "mm", "napari-LF takes it in mm (200, not 0.2 m)")}
_REQUIRED = ("ulens_pitch", "pixel_size", "ulens_focal_length", "objective_magnification")


@dataclass(frozen=True)
class LFMetadata:
    """What a napari-LF ``metadata.txt`` says about its capture folder.

    ``light_field``, ``white`` and ``dark`` are paths of existing files (None where not named);
    ``optics`` is the table of `iimdepth.optics.IIMOptics` fields (for `iimdepth.optics.optics_from_dict`;
    None where the file names no optical parameters);
    ``recorded`` holds the optical parameters that depth does not use (tube lens, wavelength).
    """

    path: Path
    light_field: Path | None = None
    white: Path | None = None
    dark: Path | None = None
    optics: dict | None = None
    recorded: dict = field(default_factory=dict)


def _section(data: dict, name: str, path: Path) -> dict:
    s = data.get(name)
    if s is None:
        return {}
    if not isinstance(s, dict):
        raise InputError(f"{path}: the {name!r} section must be an object, got {type(s).__name__}")
    return s


def _given(section: dict, key: str):
    """The value of `key`, None where absent, null or empty (napari-LF writes ``""`` and ``null``)."""
    v = section.get(key)
    return None if v is None or v == "" else v


def _file(section: dict, sname: str, key: str, path: Path) -> Path | None:
    v = _given(section, key)
    if v is not None and not isinstance(v, str):
        raise InputError(f"{path}: {sname}.{key} must be a file name, got {v!r}")
    f = None if v is None else Path(v) if Path(v).is_absolute() else path.parent / v
    if f is not None and not f.is_file():
        raise InputError(f"{path}: {sname}.{key} names {v!r}, which is not a file in {f.parent}")
    return f


def _number(section: dict, key: str, unit: str, path: Path) -> float | None:
    v = _given(section, key)
    if v is not None and (not finite_number(v) or v <= 0):
        raise InputError(f"{path}: calibrate.{key} must be a positive number{f' ({unit})' if unit else ''}, "
                         f"got {v!r}")
    return None if v is None else float(v)


def read_lf_metadata(path: str | os.PathLike) -> LFMetadata:
    """Read a napari-LF ``metadata.txt`` (see the module docstring for the keys used).

    Raises
    ------
    InputError
        Not JSON, a section that is no object, a named file that does not exist, an optical parameter
        that is not a positive number, or some but not all of the required optical parameters.
    """
    from iimdepth.io.optics_meta import effective_pixel_table

    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8-sig"))  # -sig: a byte-order mark is no error
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: not UTF-8 text (byte {exc.start}: {exc.object[exc.start:exc.start + 1]!r}); save "
                         f"it as UTF-8") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot be read ({exc})") from None
    except ValueError as exc:  # invalid JSON, or an integer of over 4300 digits
        raise InputError(f"{path}: not napari-LF metadata (invalid JSON: {exc})") from None
    except RecursionError:
        raise InputError(f"{path}: not napari-LF metadata (nested too deeply to read)") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: not napari-LF metadata (expected a JSON object of sections)")
    cal = _section(data, "calibrate", path)
    light_field = None
    for sname in ("rectify", "deconvolve"):
        light_field = _file(_section(data, sname, path), sname, "input_file", path)
        if light_field is not None:
            break
    values = {key: _number(cal, key, unit, path) for key, unit in OPTICS_KEYS}
    given = [k for k in _REQUIRED if values[k] is not None]
    optics = None
    if given:
        missing = [k for k in _REQUIRED if values[k] is None]
        if missing:
            raise InputError(f"{path}: calibrate names some optical parameters but not {', '.join(missing)}")
        optics = effective_pixel_table(
            pixel_um=values["pixel_size"], pitch_um=values["ulens_pitch"], f_mla_um=values["ulens_focal_length"],
            magnification=values["objective_magnification"], medium_index=values["medium_index"] or 1.0,
            numerical_aperture=values["objective_na"], name=f"from {path.name} (napari-LF calibrate)")
    recorded = {k: values[k] for k in ("tubelens_focal_length", "center_wavelength") if values[k] is not None}
    for key, value in recorded.items():
        lo, hi, unit, hint = _RECORDED_RANGE[key]
        if not lo <= value <= hi:  # depth does not use it, so a wrong unit is said, not refused
            import warnings

            from iimdepth.errors import InputWarning

            warnings.warn(f"{path}: calibrate.{key} {value:g} is outside {lo:g}-{hi:g} {unit}; {hint}. Recorded "
                          f"as given (depth does not use it)", InputWarning, stacklevel=2)
    return LFMetadata(path=path, light_field=light_field, white=_file(cal, "calibrate", "radiometry_frame_file", path),
                      dark=_file(cal, "calibrate", "dark_frame_file", path), optics=optics, recorded=recorded)


def find_lf_metadata(folder: str | os.PathLike) -> LFMetadata | None:
    """`read_lf_metadata` of ``folder/metadata.txt``, or None where the folder has none."""
    f = Path(folder) / METADATA_NAME
    return read_lf_metadata(f) if f.is_file() else None

