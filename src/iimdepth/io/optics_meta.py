"""Microscope optics written in a capture's README: the "SUMMARY OF OPTICAL PARAMETERS" section.

The Stanford light-field microscope archive describes each capture in a README with lines such as
``pixel-size 4.55 um``, ``pitch 125 um``, ``focal-length 2433 um``, ``magnification 20 x``, ``na 0.5``,
``medium-index 1.33``. `readme_optics` parses such a section into the fields of
`iimdepth.optics.IIMOptics` (a table for `iimdepth.optics.optics_from_dict`); `find_readme_optics`
looks for the first README of a folder that has one.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from iimdepth.errors import InputError

__all__ = ["README_NAMES", "readme_optics", "find_readme_optics", "effective_pixel_table"]

#: File names of a capture folder's description whose "SUMMARY OF OPTICAL PARAMETERS" is read.
README_NAMES = ("README", "README.txt", "README.md", "readme.txt")

#: The README fields this module reads (a malformed value of one of them is an error, not the section's end).
_FIELDS_READ = ("pixel-size", "pitch", "focal-length", "magnification", "na", "medium-index")

_UNIT_UM = {"um": 1.0, "µm": 1.0, "micron": 1.0, "microns": 1.0, "mm": 1000.0, "nm": 1e-3}


def readme_optics(path: str | os.PathLike) -> dict | None:
    """The optics table (``kind = "iim"`` and the `IIMOptics` fields) of a README's "SUMMARY OF
    OPTICAL PARAMETERS" section, or None when the file has no such section.

    ``pixel-size`` is the effective pixel (behind any relay), so the relay is modelled as unit
    magnification (``f_C / (g - f_MLA) = 1``; depth does not depend on it: see Eq. 3 of
    `iimdepth.optics`). A section that lacks a required field, or gives one in an unknown unit, is an
    `InputError` naming it.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise InputError(f"{path}: cannot be read ({exc})") from None
    m = re.search(r"summary of optical parameters\s*\n[-=\s]*\n?", text, flags=re.IGNORECASE)
    if m is None:
        return None
    values: dict[str, tuple[float, str]] = {}
    for line in text[m.end():].splitlines():
        if not line.strip():
            if values:
                break  # the section ends at its first blank line
            continue
        hit = re.match(r"\s*([A-Za-z][A-Za-z_-]*)\s+(\S+)\s*(\S*)", line)
        if hit is None:
            break
        key = hit.group(1).lower().replace("_", "-")
        try:
            value = (float(hit.group(2)), hit.group(3).lower())
        except ValueError:
            if key not in _FIELDS_READ:  # another kind of line: the section has ended (as before)
                break
            raise InputError(f"{path}: optical parameter line {line.strip()!r}: {hit.group(2)!r} is not a "
                             f"number") from None
        if key in _FIELDS_READ and key in values and values[key] != value:  # the last one was taken unsaid
            raise InputError(f"{path}: {key} is given twice, as {' '.join(map(str, values[key])).strip()} and "
                             f"{' '.join(map(str, value)).strip()}; keep the right one")
        values[key] = value

    def length_um(key: str) -> float:
        if key not in values:
            raise InputError(f"{path}: its optical parameters lack {key!r} (have: {', '.join(sorted(values))})")
        v, unit = values[key]
        if unit not in _UNIT_UM:
            raise InputError(f"{path}: {key} {v:g} {unit!r}: unknown length unit (um or mm)")
        return v * _UNIT_UM[unit]

    pixel, pitch, f_mla = length_um("pixel-size"), length_um("pitch"), length_um("focal-length")
    if "magnification" not in values:
        raise InputError(f"{path}: its optical parameters lack 'magnification' (have: {', '.join(sorted(values))})")
    return effective_pixel_table(pixel_um=pixel, pitch_um=pitch, f_mla_um=f_mla,
                                 magnification=values["magnification"][0],
                                 medium_index=values.get("medium-index", (1.0, ""))[0],
                                 numerical_aperture=values["na"][0] if "na" in values else None,
                                 name=f"from {path.name} (optical parameters)")


def effective_pixel_table(*, pixel_um: float, pitch_um: float, f_mla_um: float, magnification: float,
                          medium_index: float = 1.0, numerical_aperture: float | None = None, name: str) -> dict:
    """The `IIMOptics` table of a microscope described the way light-field microscopy tools record it
    (this archive's README, napari-LF's ``metadata.txt``): the *effective* sensor pixel (behind any
    relay) instead of the relay's focal lengths, so the relay is modelled as unit magnification
    (``f_C / (g - f_MLA) = 1``; depth does not depend on it: Eq. 3 of `iimdepth.optics`)."""
    f_c_mm = 50.0  # any: only f_C / (g - f_MLA) = 1 matters
    fields = {"kind": "iim", "pitch_um": pitch_um, "f_mla_um": f_mla_um, "f_camera_mm": f_c_mm,
              "gap_mm": f_c_mm + f_mla_um / 1000.0, "sensor_pixel_um": pixel_um,
              "objective_magnification": magnification, "medium_index": medium_index}
    if numerical_aperture is not None:
        fields["numerical_aperture"] = numerical_aperture
    fields["name"] = name
    return fields


def find_readme_optics(folder: str | os.PathLike) -> tuple[dict, Path] | None:
    """(`readme_optics` table, README path) of the first README (`README_NAMES`) in `folder` that has
    the section, or None."""
    for name in README_NAMES:
        f = Path(folder) / name
        if f.is_file():
            fields = readme_optics(f)
            if fields is not None:
                return fields, f
    return None
