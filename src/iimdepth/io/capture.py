"""Integral-imaging captures: the elemental image array (EIA) with its white and dark frames.

A capture on disk is either one image file (white and dark given separately), or a folder written by
`write_capture`::

    capture.json     {"eia": "eia.png", "white": "white.png", "dark": "dark.png", "meta": {...}}
    eia.png          8- or 16-bit (or float32 eia.tif)
    white.png        optional white / radiometry frame
    dark.png         optional dark frame (sensor bias)
    gt_disp_lowres.pfm  optional ground truth of the decoded centre view (simulated captures:
                     ``"gt_disparity"`` in capture.json; one value per lens, px per view step)

Arrays are kept in raw sensor units (float32 of the stored integers, no dark subtraction, no scaling):
``meta['white_level']`` is the full-scale value (255 or 65535 for 8/16-bit files).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from iimdepth.errors import InputError
from iimdepth.io.atomic import atomic_dir, to_jsonable, write_json_atomic

if TYPE_CHECKING:
    from iimdepth.io.napari_lf import LFMetadata

CAPTURE_JSON = "capture.json"
#: The largest full scale a capture may declare (a 32-bit sensor's): beyond it float32 images overflow.
MAX_WHITE_LEVEL = float(2**32)
#: File of a capture folder's ground truth (the HCI benchmark's name for the centre view's disparity).
GT_NAME = "gt_disp_lowres.pfm"

#: Words of a file name (its stem split at anything but letters and digits, case-insensitive) that mark a
#: folder's white (radiometry / flat-field) and dark (bias) frames, as microscope software saves them
#: ("radiometry_frame.png", "dark_frame.tif", "flat-field.tif", "White.png").
WHITE_FRAME_WORDS = frozenset({"white", "whiteframe", "radiometry", "flat", "flatfield"})
DARK_FRAME_WORDS = frozenset({"dark", "darkframe", "bias"})


@dataclass(frozen=True)
class FolderFrames:
    """The image files of a folder, sorted into calibration frames (by name) and the rest."""

    folder: Path
    images: list[Path]
    whites: list[Path] = field(default_factory=list)
    darks: list[Path] = field(default_factory=list)

    @property
    def has_calibration(self) -> bool:
        return bool(self.whites or self.darks)

    @property
    def calibration(self) -> list[Path]:
        return self.whites + self.darks

    def holds_frame(self, path: str | os.PathLike) -> bool:
        """Whether `path` is one of the folder's white or dark frames (then it is no capture)."""
        return any(Path(path).resolve() == f.resolve() for f in self.calibration)

    def frame(self, kind: str) -> Path | None:
        """The folder's one ``"white"`` or ``"dark"`` frame (None if it has none); `InputError` when
        several names qualify (the caller asks only where no frame was given explicitly)."""
        found = self.whites if kind == "white" else self.darks
        if len(found) > 1:
            raise InputError(f"{self.folder}: several {kind} frames by their names "
                             f"({', '.join(x.name for x in found)}); pass the one to use with --{kind}")
        return found[0] if found else None


def folder_frames(folder: str | os.PathLike) -> FolderFrames:
    """Sort the (non-hidden) image files of `folder` into its white frames, its dark frames and the
    others: the frames a napari-LF ``metadata.txt`` of the folder names, else by the words of their names
    (`WHITE_FRAME_WORDS`, `DARK_FRAME_WORDS`).

    Raises `InputError` for a name with both kinds of word.
    """
    import re

    from iimdepth.io.images import IMAGE_SUFFIXES
    from iimdepth.io.napari_lf import find_lf_metadata

    folder = Path(folder)
    meta = find_lf_metadata(folder)  # a series' frames need not be named like frames there
    named_white = meta.white.resolve() if meta is not None and meta.white is not None else None
    named_dark = meta.dark.resolve() if meta is not None and meta.dark is not None else None
    images, whites, darks = [], [], []
    for f in sorted(folder.iterdir()):
        if f.name.startswith(".") or not f.is_file() or f.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        if f.resolve() in (named_white, named_dark):
            (whites if f.resolve() == named_white else darks).append(f)
            continue
        words = set(re.split(r"[^a-z0-9]+", f.stem.lower()))
        is_white, is_dark = bool(words & WHITE_FRAME_WORDS), bool(words & DARK_FRAME_WORDS)
        if is_white and is_dark:
            raise InputError(f"{f}: the name marks it as both a white and a dark frame; rename it or pass "
                             f"--white/--dark")
        (whites if is_white else darks if is_dark else images).append(f)
    return FolderFrames(folder=folder, images=images, whites=whites, darks=darks)


def napari_lf_files(folder: str | os.PathLike) -> tuple[Path, Path | None, Path | None, LFMetadata] | None:
    """(EIA, white, dark, metadata) of a napari-LF capture folder, from its ``metadata.txt``
    (`iimdepth.io.napari_lf`): the light field it names, else the folder's one image that is neither a
    frame it names nor a calibration frame by name; None where the folder has no ``metadata.txt``, it
    names no frame and no light field (the folder then reads as if it had none), or it names frames
    and no light field and the folder holds several other images (a series: a batch, each image with
    those frames and optics)."""
    from iimdepth.io.napari_lf import find_lf_metadata

    meta = find_lf_metadata(folder)
    if meta is None or (meta.light_field is None and meta.white is None and meta.dark is None):
        return None
    eia = meta.light_field
    if eia is None:
        named = {f.resolve() for f in (meta.white, meta.dark) if f is not None}
        others = [f for f in folder_frames(folder).images if f.resolve() not in named]
        if len(others) > 1:
            return None
        if not others:
            raise InputError(f"{meta.path}: names no light field (rectify.input_file) and the folder holds no "
                             f"other image")
        eia = others[0]
    return eia, meta.white, meta.dark, meta


def frames_beside(image: str | os.PathLike) -> tuple[Path | None, Path | None] | None:
    """(white, dark) frames of the folder of the EIA image file `image`, known by their names
    (`folder_frames`; either may be None), or None when `image` is itself a white or dark frame.

    This is how a series shot with one white frame is calibrated (``iimdepth run`` on the folder, the
    napari reader on one of its images).
    """
    image = Path(image)
    frames = folder_frames(image.parent)
    if frames.holds_frame(image):
        return None
    return frames.frame("white"), frames.frame("dark")


def _as_frame(a, name: str) -> np.ndarray:
    if not isinstance(a, np.ndarray):
        raise InputError(f"{name} must be a numpy array, got {type(a).__name__}")
    if a.ndim == 3 and a.shape[-1] == 1:
        a = a[..., 0]
    if a.ndim == 3 and a.shape[-1] == 4:
        a = a[..., :3]
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[-1] != 3) or a.size == 0:
        raise InputError(f"{name} must be an (H, W) or (H, W, 3) image, got shape {a.shape}")
    if not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
        raise InputError(f"{name} must hold numbers, got dtype {a.dtype}")
    a = np.asarray(a, np.float32)
    if not np.isfinite(a).all():
        raise InputError(f"{name} contains NaN or infinite values")
    return a


@dataclass(frozen=True, eq=False)
class Capture:
    """A raw integral-imaging capture.

    Parameters
    ----------
    eia : ndarray (H, W) or (H, W, 3), float32
        The elemental image array in raw sensor units (not dark-subtracted).
    white : ndarray (H, W) or (H, W, 3), optional
        White (radiometry / flat-field) frame, same units and size.
    dark : ndarray (H, W) or (H, W, 3), optional
        Dark frame (sensor bias), same units and size.
    meta : dict
        ``white_level`` (full scale), ``bits``, ``source`` paths, optics, and for simulated captures the
        true ``lattice`` (`iimdepth.iim.grid.Lattice.to_dict`).
    disparity : ndarray (rows, cols), optional
        Ground truth of the decoded centre view (simulated captures): one value per lens of the lattice,
        px per view step of the decoded grid, HCI sign; NaN where there is none. `iimdepth.iim.decode.decode`
        hands it on as the light field's ``disparity``, so `run` and `evaluate` score against it.
    """

    eia: np.ndarray
    white: np.ndarray | None = None
    dark: np.ndarray | None = None
    meta: dict = field(default_factory=dict)
    disparity: np.ndarray | None = None

    def __post_init__(self) -> None:
        eia = _as_frame(self.eia, "eia")
        object.__setattr__(self, "eia", eia)
        h, w = eia.shape[:2]
        for name in ("white", "dark"):
            a = getattr(self, name)
            if a is None:
                continue
            a = _as_frame(a, f"{name} frame")
            if a.shape[:2] != (h, w):
                raise InputError(
                    f"the {name} frame is {a.shape[1]}x{a.shape[0]} px but the capture is {w}x{h} px; "
                    f"they must come from the same sensor area"
                )
            if a.ndim == 3 and eia.ndim == 2:
                raise InputError(f"the {name} frame has colour channels but the capture is grey")
            if np.array_equal(a, eia):  # flat-fielded with itself every view is 1.0: no texture, no depth
                what = "an empty, evenly lit field" if name == "white" else "the sensor with no light"
                raise InputError(f"the {name} frame is the capture itself (identical pixels); a {name} frame is a "
                                 f"shot of {what}")
            object.__setattr__(self, name, a)
        meta = dict(self.meta)
        meta.setdefault("white_level", _guess_level(eia))
        object.__setattr__(self, "meta", meta)
        if self.disparity is not None:
            d = np.asarray(self.disparity)
            if d.ndim != 2 or d.size == 0 or not np.issubdtype(d.dtype, np.floating):
                raise InputError(f"the ground-truth disparity must be a 2-D float map, got {_describe_map(d)}")
            object.__setattr__(self, "disparity", d.astype(np.float32))

    @property
    def shape(self) -> tuple[int, int]:
        return self.eia.shape[0], self.eia.shape[1]

    @property
    def white_level(self) -> float:
        return float(self.meta["white_level"])


def _describe_map(d: np.ndarray) -> str:
    return f"shape {d.shape}, dtype {d.dtype}"


def _guess_level(eia: np.ndarray) -> float:
    m = float(eia.max()) if eia.size else 1.0
    if m <= 1.0:
        return 1.0
    if m <= 255:
        return 255.0
    if m <= 4095:
        return 4095.0
    return 65535.0


def _load(src, name: str, base: Path | None = None) -> tuple[np.ndarray | None, str | None, int | None]:
    if src is None:
        return None, None, None
    if isinstance(src, np.ndarray):
        return src, None, None
    from iimdepth.io.images import read_raw

    p = Path(src)
    if base is not None and not p.is_absolute():
        p = base / p
    try:
        raw = read_raw(p)
    except InputError as exc:
        if base is None:
            raise
        # named in capture.json: say which entry (a folder or the JSON itself there was "cap: not a file")
        raise InputError(f"{base / CAPTURE_JSON}: its {name!r} is {str(src)!r}: {exc}") from None
    bits = 8 if raw.dtype == np.uint8 else 16 if raw.dtype == np.uint16 else None
    return raw, str(p), bits


def _in_eia_units(frame, frame_bits: int | None, eia_bits: int | None, eia_level: float, name: str, meta: dict):
    """A calibration frame from a file of another bit depth than the EIA, in the EIA's units.

    Each integer file has its own full scale (255, 65535): an 8-bit EIA with 16-bit white and dark frames
    reads them as fractions of 65535, rescaled to the EIA's full scale. Frames of the EIA's bit depth,
    float frames and arrays are taken as they are (the EIA's units). The factor is kept in
    ``meta['frame_scaling']``."""
    if frame is None or frame_bits is None or frame_bits == eia_bits:
        return frame
    factor = float(eia_level) / float(2**frame_bits - 1)
    meta.setdefault("frame_scaling", {})[name] = factor
    return np.asarray(frame, np.float32) * np.float32(factor)


def _fractional_frames(white, white_file, dark, dark_file, eia_bits, eia_level, meta):
    """(white, dark) where float frame *files* beside an integer EIA hold fractions of full scale (0..1, as
    ImageJ and numpy pipelines save normalised frames): a white frame of at most 1 count is no white frame,
    so such a white (and a float dark of at most 1 beside it) is scaled to the EIA's units, with a warning;
    a float dark of at most 1 beside a white in counts is kept in counts, with a warning. Taken as counts,
    the first gave "the white frame is not brighter than the dark frame" and the second a dark
    subtraction of nothing, without a word."""
    import warnings

    from iimdepth.errors import InputWarning

    def fractional(frame, file):
        return file is not None and frame is not None and 0 < float(np.max(frame)) <= 1.0

    if eia_bits is None or eia_level <= 1.0:
        return white, dark
    scale = np.float32(eia_level)
    if fractional(white, white_file):
        scaled = [white_file] + ([dark_file] if fractional(dark, dark_file) else [])
        warnings.warn(f"{', '.join(map(str, scaled))}: float frame(s) with values in 0..1 beside a {eia_bits}-bit "
                      f"EIA: read as fractions of its full scale ({eia_level:g}); save the frames in the EIA's "
                      f"bit depth to be exact", InputWarning, stacklevel=3)
        for name in ("white", "dark")[:len(scaled)]:
            meta.setdefault("frame_scaling", {})[name] = float(eia_level)
        return white * scale, (dark * scale if len(scaled) == 2 else dark)
    if fractional(dark, dark_file):
        warnings.warn(f"{dark_file}: a float dark frame with values in 0..1 beside a {eia_bits}-bit EIA: taken in "
                      f"the EIA's counts (at most 1 of {eia_level:g}); if it holds fractions of full scale, save "
                      f"it in the EIA's bit depth", InputWarning, stacklevel=3)
    return white, dark


def read_capture(path: str | os.PathLike, *, white=None, dark=None, white_level: float | None = None) -> Capture:
    """Read a capture: an image file, or a folder written by `write_capture`.

    Parameters
    ----------
    path : path
        The EIA image file (PNG/TIFF, 8/16-bit or float), or a capture folder: one written by
        `write_capture` (with its ``capture.json``), a napari-LF folder whose ``metadata.txt`` names
        the frames (`iimdepth.io.napari_lf`; its optics go to ``meta['optics']``), or a folder of one
        EIA image and its white and/or dark frame named as such (`folder_frames`:
        "radiometry_frame.png", "dark_frame.tif", ...).
    white, dark : path or ndarray, optional
        White and dark frames; they override those of a capture folder.
    white_level : float, optional
        Full-scale (saturation) value of the sensor, e.g. 4095 for 12-bit data stored in 16-bit files;
        default: from the file's bit depth.

    Returns
    -------
    Capture
        Raw units: float32 of the stored values; ``meta['white_level']`` = 255 / 65535 for 8/16-bit files.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: no such file or folder")
    meta: dict = {}
    gt = None
    if p.is_dir():
        j = p / CAPTURE_JSON
        if not j.is_file():
            files = napari_lf_files(p)
            if files is not None:  # a napari-LF folder: its metadata.txt names the frames (and the optics)
                cap = read_capture(files[0], white=files[1] if white is None else white,
                                   dark=files[2] if dark is None else dark, white_level=white_level)
                lf_meta = files[3]
                if lf_meta.optics is not None:
                    cap.meta.setdefault("optics", lf_meta.optics)
                    cap.meta.setdefault("optics_file", str(lf_meta.path))
                return cap
            frames = folder_frames(p)
            if not (frames.has_calibration and len(frames.images) == 1):
                raise InputError(f"{p}: a capture folder needs {CAPTURE_JSON} (written by write_capture), or one "
                                 f"EIA image beside its white and/or dark frame named as such (e.g. "
                                 f"'radiometry_frame.png', 'dark_frame.tif'); found {len(frames.images)} other "
                                 f"image(s) and the frames [{', '.join(f.name for f in frames.calibration)}]")
            return read_capture(frames.images[0], white=frames.frame("white") if white is None else white,
                                dark=frames.frame("dark") if dark is None else dark, white_level=white_level)
        try:
            desc = json.loads(j.read_text(encoding="utf-8-sig"))  # -sig: a byte-order mark is no error
        except UnicodeDecodeError as exc:
            raise InputError(f"{j}: not UTF-8 text (byte {exc.start}: {exc.object[exc.start:exc.start + 1]!r}); save "
                             f"it as UTF-8") from None
        except (OSError, ValueError) as exc:  # ValueError: bad JSON, or an integer of over 4300 digits
            raise InputError(f"{j}: not valid JSON ({exc})") from None
        except RecursionError:
            raise InputError(f"{j}: not a capture description (nested too deeply to read)") from None
        if not isinstance(desc, dict) or "eia" not in desc:
            raise InputError(f"{j}: must be an object with an 'eia' file name")
        for key in ("eia", "white", "dark", "gt_disparity"):
            value = desc.get(key)
            if not (value is None and key != "eia") and not (isinstance(value, str) and value.strip()):
                raise InputError(f"{j}: {key!r} must name a file in the folder"
                                 f"{'' if key == 'eia' else ' (or be null)'}, got {value!r}")
        if not isinstance(desc.get("meta", {}), dict):
            raise InputError(f"{j}: 'meta' must be an object ({{\"key\": value, ...}}), got {desc['meta']!r}")
        meta = dict(desc.get("meta", {}))
        for key in ("source", "frame_scaling"):  # records this reader adds to (a list there was a TypeError)
            if key in meta and not isinstance(meta[key], dict):
                raise InputError(f"{j}: meta.{key} must be an object ({{\"key\": value, ...}}), got {meta[key]!r}")
        json_level = meta.get("white_level")
        # at most MAX_WHITE_LEVEL: 1e300 passed a finiteness test and overflowed the float32 images it scales
        if json_level is not None and not (isinstance(json_level, (int, float)) and not isinstance(json_level, bool)
                                           and 0 < json_level <= MAX_WHITE_LEVEL):
            raise InputError(f"{j}: meta.white_level must be a positive number up to {MAX_WHITE_LEVEL:.0f} (the "
                             f"sensor's full scale, e.g. 4095 for 12-bit data), got {json_level!r:.80}")
        if desc.get("gt_disparity"):
            from iimdepth.io.pfm import read_pfm

            gt_path = p / desc["gt_disparity"]
            if not gt_path.is_file():
                raise InputError(f"{j}: names the ground truth {desc['gt_disparity']!r}, which is missing")
            gt = read_pfm(gt_path)
        eia, eia_src, bits = _load(desc["eia"], "eia", p)
        if white is None and desc.get("white"):
            white = p / desc["white"]
        if dark is None and desc.get("dark"):
            dark = p / desc["dark"]
    else:
        eia, eia_src, bits = _load(p, "eia")
    wh, wh_src, wh_bits = _load(white, "white")
    dk, dk_src, dk_bits = _load(dark, "dark")
    if bits is not None:
        meta["bits"] = bits
        # the file's full scale, unless capture.json gives the sensor's (12-bit data in 16-bit files)
        meta["white_level"] = float(meta["white_level"]) if meta.get("white_level") else float(2**bits - 1)
    if white_level is not None:
        if not (isinstance(white_level, (int, float)) and 0 < white_level <= MAX_WHITE_LEVEL):
            raise InputError(f"white_level (--white-level) must be a positive number up to {MAX_WHITE_LEVEL:.0f}, "
                             f"got {white_level!r}")
        meta["white_level"] = float(white_level)
    level = meta.get("white_level") or _guess_level(np.asarray(eia, np.float32))
    wh = _in_eia_units(wh, wh_bits, bits, level, "white", meta)
    dk = _in_eia_units(dk, dk_bits, bits, level, "dark", meta)
    wh, dk = _fractional_frames(wh, wh_src if wh_bits is None else None, dk, dk_src if dk_bits is None else None,
                                bits, level, meta)
    meta.setdefault("source", {})
    meta["source"] = {**meta.get("source", {}), "eia": eia_src or str(p), "white": wh_src, "dark": dk_src}
    try:
        return Capture(eia=eia, white=wh, dark=dk, meta=meta, disparity=gt)
    except InputError as exc:
        msg = str(exc)
        for name, src in (("white", wh_src), ("dark", dk_src)):  # name the frame's own file too
            if src and f"{name} frame" in msg:
                msg = f"{msg} (the {name} frame: {src})"
        raise InputError(f"{p}: {msg}") from None


def write_capture(
    capture: Capture, folder: str | os.PathLike, *, bits: int | None = None, overwrite: bool = False
) -> Path:
    """Write `capture` as a capture folder, atomically (a temporary folder renamed at the end).

    Parameters
    ----------
    capture : Capture
    folder : path
    bits : {8, 16, 32}, optional
        Storage: 8/16-bit PNG (values rounded and clipped to the integer range) or 32 = float32 TIFF.
        Default: ``capture.meta['bits']`` or 16.
    overwrite : bool
        Replace an existing folder.
    """
    from iimdepth.io.images import write_image

    if not isinstance(capture, Capture):
        raise InputError(f"capture must be a Capture, got {type(capture).__name__}")
    target = Path(folder)
    bits = int(bits if bits is not None else capture.meta.get("bits", 16))
    if bits not in (8, 16, 32):
        raise InputError(f"bits must be 8, 16 or 32, got {bits}")
    ext = ".tif" if bits == 32 else ".png"
    top = 2**bits - 1 if bits != 32 else None

    def store(a: np.ndarray):
        if bits == 32:
            return a.astype(np.float32)
        if float(a.max()) > top + 0.5:  # clipping would destroy the data (16-bit values into 8-bit files)
            raise InputError(f"{target}: values up to {float(a.max()):.6g} do not fit {bits}-bit files (0..{top}); "
                             f"write bits=16 or 32, or rescale the capture first")
        q = np.rint(np.clip(a, 0, top))
        return q.astype(np.uint8 if bits == 8 else np.uint16)

    meta = dict(capture.meta)
    meta["bits"] = bits
    if top is not None:
        meta["white_level"] = float(top)
    meta.pop("source", None)
    desc = {"eia": f"eia{ext}", "white": None, "dark": None, "meta": to_jsonable(meta)}
    with atomic_dir(target, overwrite=overwrite) as tmp:
        if capture.disparity is not None:
            from iimdepth.io.pfm import write_pfm

            desc["gt_disparity"] = write_pfm(tmp / GT_NAME, capture.disparity).name
        write_image(tmp / f"eia{ext}", store(capture.eia), bits=bits)
        for name in ("white", "dark"):
            a = getattr(capture, name)
            if a is not None:
                write_image(tmp / f"{name}{ext}", store(a), bits=bits)
                desc[name] = f"{name}{ext}"
        write_json_atomic(tmp / CAPTURE_JSON, desc)
    return target
