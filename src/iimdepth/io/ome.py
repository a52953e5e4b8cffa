"""OME-TIFF maps with their physical scale: what Fiji (Bio-Formats) and napari show at the right size.

A depth or disparity map is written as a single-plane float32 OME-TIFF whose ``Pixels`` carry
``PhysicalSizeX/Y`` in micrometres -- the lateral sampling of the views, i.e. one lens pitch in the
specimen (`lateral_sampling_um`) -- and whose value unit (``um``, ``m``, ``px``, ``px per view step``)
is recorded three ways: the channel name (``depth [um]``), the image description, and a
``MapAnnotation`` in the ``iimdepth`` namespace with ``quantity`` and ``unit`` (what `read_ome_map`
reads back). The TIFF resolution tags carry the same scale for readers that ignore OME-XML.
"""

from __future__ import annotations

import hashlib
import math
import os
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from iimdepth.errors import InputError
from iimdepth.io.atomic import atomic_path

__all__ = ["OME_NAMESPACE", "lateral_sampling_um", "write_ome_map", "read_ome_map", "ome_pixel_size_um"]

#: Namespace of the MapAnnotation that holds the map's quantity and value unit.
OME_NAMESPACE = "iimdepth.map"


def lateral_sampling_um(optics: Any) -> float | None:
    """The specimen-plane size of one view pixel in micrometres, or None where it has none.

    For an integral-imaging microscope (`iimdepth.optics.IIMOptics`) a view pixel is one lens, so the
    sampling is the lens pitch in object space, ``pitch_um / M`` (``lateral_um_per_px``). A camera grid
    (HCI scenes) samples the scene at a depth-dependent size and uncalibrated optics have no scale:
    None for both.
    """
    s = getattr(optics, "lateral_um_per_px", None)
    return float(s) if s is not None and math.isfinite(s) and s > 0 else None


def write_ome_map(path: str | os.PathLike, a: np.ndarray, *, quantity: str, unit: str,
                  pixel_size_um: float | None = None, description: str = "") -> Path:
    """Write the (H, W) map `a` as a float32 OME-TIFF (atomically).

    Parameters
    ----------
    path : path
        Target file, conventionally ``NAME.ome.tif``.
    a : ndarray (H, W)
        The map (NaN where there is no value).
    quantity : str
        What the values are, e.g. ``"depth"`` or ``"disparity"`` (channel and image name).
    unit : str
        The value unit, e.g. ``"um"``, ``"m"``, ``"px"``, ``"px per view step"``.
    pixel_size_um : float, optional
        Lateral sampling in micrometres (`lateral_sampling_um`); None writes no physical size.
    description : str
        Free text added to the image description (e.g. the optics used).

    Returns
    -------
    Path
    """
    import tifffile

    a = np.asarray(a)
    if a.ndim != 2 or a.size == 0:
        raise InputError(f"{path}: an OME-TIFF map must be a non-empty 2-D (H, W) array, got shape {a.shape}")
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise InputError(f"{path}: the map must be numeric, got dtype {a.dtype}")
    if pixel_size_um is not None and not (math.isfinite(pixel_size_um) and pixel_size_um > 0):
        raise InputError(f"{path}: pixel_size_um must be a positive number, got {pixel_size_um!r}")
    for what, value in (("quantity", quantity), ("unit", unit), ("description", description)):
        # XML 1.0 holds no control characters (a NUL made a file no reader can parse), and an empty
        # quantity or unit would name nothing
        if not isinstance(value, str) or any(ord(c) < 32 and c not in "\t\n\r" for c in value) or (
                what != "description" and not value.strip()):
            raise InputError(f"{path}: the map's {what} must be printable text, got {value!r}")
    text = f"{quantity} [{unit}]" + (f"; {description}" if description else "")
    metadata: dict[str, Any] = {
        "axes": "YX",
        "Name": quantity,
        "Description": text,
        "Channel": {"Name": f"{quantity} [{unit}]"},
        "MapAnnotation": {"Namespace": OME_NAMESPACE, "quantity": quantity, "unit": unit},
    }
    # OME needs a UUID; tifffile draws a random one per write, so two runs on the same input differed.
    # A name-based UUID of the content keeps outputs byte-identical and distinct maps distinct.
    data = np.ascontiguousarray(a, np.float32)
    digest = hashlib.sha256(data.tobytes() + repr(sorted(metadata.items())).encode()
                            + repr(pixel_size_um).encode()).hexdigest()
    metadata["UUID"] = f"urn:uuid:{uuid.uuid5(uuid.NAMESPACE_URL, 'iimdepth:' + digest)}"
    options: dict[str, Any] = {}
    if pixel_size_um is not None:
        metadata.update(PhysicalSizeX=float(pixel_size_um), PhysicalSizeXUnit="µm",
                        PhysicalSizeY=float(pixel_size_um), PhysicalSizeYUnit="µm")
        # TIFF resolution (pixels per centimetre) for readers that do not parse OME-XML; a TIFF rational is
        # two 32-bit integers, so a resolution beyond them (optics with a 1e8x objective gave 1e-7 um pixels
        # and tifffile's ValueError) is left to the OME-XML alone
        per_cm = 1e4 / float(pixel_size_um)
        if 2.0**-31 < per_cm < 2.0**31:
            options.update(resolution=(per_cm, per_cm), resolutionunit="CENTIMETER")
    with atomic_path(path) as tmp:
        tifffile.imwrite(tmp, data, ome=True, photometric="minisblack",
                         metadata=metadata, **options)
    return Path(path)


#: OME length units a map's PhysicalSize may carry, in micrometres.
_LENGTH_UM = {"nm": 1e-3, "µm": 1.0, "um": 1.0, "mm": 1e3}


def read_ome_map(path: str | os.PathLike) -> tuple[np.ndarray, dict]:
    """Read a map written by `write_ome_map`: the (H, W) float32 array and ``{"quantity", "unit",
    "pixel_size_um"}`` from its OME-XML (None where absent).

    Anything else is refused in one line rather than read wrongly: no ``Image``, a physical size that is
    not a positive number, X and Y sizes that differ (the maps have square pixels: one lens), a unit
    other than nm, µm or mm, planes or channels beyond one (napari would take such sizes as its scale)."""
    import tifffile

    path = Path(path)
    try:
        with tifffile.TiffFile(path) as tif:
            if not tif.is_ome:
                raise InputError(f"{path}: {_why_not_ome(tif)}")
            a = tif.asarray()
            ome = tifffile.xml2dict(tif.ome_metadata).get("OME") or {}
    except InputError:
        raise
    except (OSError, ValueError, KeyError, tifffile.TiffFileError) as exc:
        raise InputError(f"{path}: cannot be read as an OME-TIFF ({exc})") from None
    image = _first_image(ome)
    if image is None:
        raise InputError(f"{path}: its OME-XML describes no image (no Image/Pixels element)")
    pixels = image["Pixels"]
    info: dict[str, Any] = {"quantity": image.get("Name"), "unit": None,
                            "pixel_size_um": _pixel_size_um(pixels, path)}
    maps = (ome.get("StructuredAnnotations") or {}).get("MapAnnotation", [])
    for m in maps if isinstance(maps, list) else [maps]:
        if not isinstance(m, dict) or m.get("Namespace") != OME_NAMESPACE:
            continue
        values = (m.get("Value") or {}).get("M") if isinstance(m.get("Value"), dict) else None
        for entry in values if isinstance(values, list) else [values]:
            if isinstance(entry, dict) and isinstance(entry.get("K"), str):
                value = entry.get("value")  # absent where the text was empty
                info[entry["K"]] = "" if value is None else str(value)
    a = np.asarray(a)
    h, w = (pixels.get("SizeY"), pixels.get("SizeX"))
    if isinstance(h, int) and isinstance(w, int) and a.size == h * w:
        a = a.reshape(h, w)  # a one-row or one-pixel map keeps its two axes (squeeze would drop them)
    else:
        a = np.squeeze(a)
    if a.ndim != 2:  # a stack (time points, planes, channels): not one of the maps written here
        raise InputError(f"{path}: holds an array of shape {a.shape}, not one 2-D map")
    return a.astype(np.float32, copy=False), info


def _why_not_ome(tif) -> str:
    """Why an open TIFF is no OME-TIFF: cut short (a tag's value, such as the OME-XML that `write_ome_map`
    puts after the image, or the image data lie beyond the end of the file) or a plain TIFF."""
    size = tif.filehandle.size
    page = tif.pages.first
    ends = [int(o) + int(n) for o, n in zip(page.dataoffsets, page.databytecounts)] + _tag_value_ends(tif)
    if ends and max(ends) > size:
        return (f"is cut short ({size} bytes; its first image's data or tags reach byte {max(ends)}): "
                f"copy it again")
    return "a TIFF without OME-XML, not an OME-TIFF map"


def _tag_value_ends(tif) -> list[int]:
    """Where the values of the first IFD's tags end, read from the IFD itself: tifffile drops a tag whose
    value lies beyond the file (a truncated OME-XML) with only a log line, so its page cannot tell."""
    import struct

    import tifffile

    fmt, fh = tif.tiff, tif.filehandle
    try:
        fh.seek(tif.pages.first.offset)
        (count,) = struct.unpack(fmt.tagnoformat, fh.read(fmt.tagnosize))
        ends = []
        for _ in range(min(count, 4096)):
            entry = fh.read(fmt.tagsize)
            _, dtype = struct.unpack(fmt.tagformat1, entry[:4])
            n, value = struct.unpack(fmt.tagformat2, entry[4:])
            code = tifffile.TIFF.DATA_FORMATS.get(dtype)
            nbytes = n * int(code[:-1]) * struct.calcsize(code[-1]) if code else 0
            if nbytes > fmt.tagoffsetthreshold:
                ends.append(struct.unpack(fmt.byteorder + fmt.offsetformat[-1], value[:fmt.offsetsize])[0] + nbytes)
        return ends
    except (OSError, struct.error, ValueError):
        return []


def ome_pixel_size_um(path: str | os.PathLike) -> float | None:
    """The PhysicalSizeX/Y (µm) an OME-TIFF records for its first image, None where it records none, is
    no OME-TIFF, or records one that `read_ome_map` would refuse (for an EIA: a note, not a reading)."""
    import tifffile

    path = Path(path)
    if not path.name.lower().endswith((".ome.tif", ".ome.tiff")):
        return None
    try:
        with tifffile.TiffFile(path) as tif:
            if not tif.is_ome:
                return None
            image = _first_image(tifffile.xml2dict(tif.ome_metadata).get("OME") or {})
        return None if image is None else _pixel_size_um(image["Pixels"], path)
    except (OSError, ValueError, KeyError, AttributeError, TypeError, InputError, tifffile.TiffFileError):
        return None


def _first_image(ome: dict) -> dict | None:
    """The first ``Image`` of parsed OME-XML that has a ``Pixels`` element, None where there is none."""
    images = ome.get("Image")
    image = (images[0] if images else None) if isinstance(images, list) else images
    return image if isinstance(image, dict) and isinstance(image.get("Pixels"), dict) else None


def _pixel_size_um(pixels: dict, path: Path) -> float | None:
    """The square pixel size in µm of an OME ``Pixels`` element, None where it has none (`read_ome_map`)."""
    sizes = {}
    for axis in ("X", "Y"):
        value = pixels.get(f"PhysicalSize{axis}")
        if value is None:
            continue
        unit = pixels.get(f"PhysicalSize{axis}Unit", "µm")
        if unit not in _LENGTH_UM:
            raise InputError(f"{path}: PhysicalSize{axis} in {unit!r}; expected nm, µm or mm")
        try:
            size = float(value) * _LENGTH_UM[unit]
        except (TypeError, ValueError):
            size = float("nan")
        if not (math.isfinite(size) and size > 0):
            raise InputError(f"{path}: PhysicalSize{axis} is {value!r}, not a positive length")
        sizes[axis] = size
    if len(sizes) == 2 and not math.isclose(sizes["X"], sizes["Y"], rel_tol=1e-6):
        raise InputError(f"{path}: PhysicalSizeX {sizes['X']:g} µm and PhysicalSizeY {sizes['Y']:g} µm differ; "
                         f"iimdepth's maps have square pixels (one lens pitch)")
    return sizes.get("X", sizes.get("Y"))
