"""Image files in and out: 8/16-bit PNG and TIFF (and float TIFF) to float32, and back.

Integer images are converted once, here: ``uint8 / 255``, ``uint16 / 65535``; float images are kept.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from iimdepth.errors import InputError, one_line
from iimdepth.io.atomic import atomic_path
from iimdepth.lightfield import VIEW_VALUE_LIMITS

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp")
_TIFF = (".tif", ".tiff")


def read_raw(path: str | os.PathLike) -> np.ndarray:
    """Read an image file as stored (dtype kept), (H, W) or (H, W, C)."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    if not path.is_file():
        raise InputError(f"{path}: not a file")
    if path.stat().st_size == 0:  # said plainly, not as OpenCV's "!buf.empty()" assertion
        raise InputError(f"{path}: an empty file (0 bytes), not an image")
    try:
        if path.suffix.lower() in _TIFF:
            a = _read_tiff(path)
        else:
            # OpenCV, not Pillow: Pillow cannot write, and silently truncates on reading, 16-bit RGB PNG.
            # Python reads the bytes and OpenCV decodes them: cv2.imread segfaults on a str path whose
            # bytes are not valid UTF-8 (a legal Linux file name).
            import cv2

            raw = path.read_bytes()
            if raw.startswith(_PNG_SIGNATURE) and (fault := _cut_or_corrupt(raw)):
                # checked first: libpng prints its own line on stderr for a PNG cut short or damaged
                raise InputError(f"{path}: {fault}")
            # its [ERROR] lines: the CLI sets OPENCV_LOG_LEVEL
            a = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_UNCHANGED)
            if a is None:
                # a JPEG may carry bytes after its end marker, so it is judged cut short only when it fails
                why = _cut_or_corrupt(raw) or "cannot read image: a corrupt file, or not the format its name says"
                raise InputError(f"{path}: {why}")
            if a.ndim == 3 and a.shape[2] >= 3:
                a = cv2.cvtColor(a, cv2.COLOR_BGRA2RGBA if a.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    except InputError:
        raise
    except Exception as exc:  # decoders raise many types; the user needs the file and the reason
        if "CV_IO_MAX_IMAGE_PIXELS" in str(exc):  # OpenCV's guard against decompression bombs
            limit = os.environ.get("OPENCV_IO_MAX_IMAGE_PIXELS", str(2**30))
            raise InputError(f"{path}: the image has more pixels than OpenCV reads ({limit}); if it is a real "
                             f"image, set OPENCV_IO_MAX_IMAGE_PIXELS to its width x height in the environment, "
                             f"or save it as TIFF") from None
        raise InputError(f"{path}: cannot read image ({type(exc).__name__}: {one_line(exc)})") from None
    a = np.asarray(a)
    if a.ndim not in (2, 3) or a.size == 0:
        raise InputError(f"{path}: expected a 2-D image (grey or RGB), got an array of shape {a.shape}")
    if np.iscomplexobj(a):  # cast to float it lost its imaginary part with only numpy's ComplexWarning
        raise InputError(f"{path}: a complex-valued image ({a.dtype}); iimdepth reads intensities: save the "
                         f"magnitude or the real part")
    return a


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _cut_or_corrupt(data: bytes) -> str | None:
    """Why `data`, a PNG or JPEG file, is cut short (an interrupted copy or download) or corrupt, or None.
    A PNG is walked chunk by chunk to its end chunk, each chunk's CRC checked (zlib's crc32: ~5 ms for a
    7 MB capture); a JPEG must end with its end-of-image marker. OpenCV only says it cannot decode them,
    and libpng prints a line of its own on stderr."""
    if data.startswith(_PNG_SIGNATURE):
        import zlib

        pos = len(_PNG_SIGNATURE)
        if len(data) >= pos + 8 and data[pos + 4:pos + 8] != b"IHDR":
            return "a corrupt PNG: a PNG signature without the header chunk (IHDR) that must follow it"
        while pos + 12 <= len(data):
            length = int.from_bytes(data[pos:pos + 4], "big")
            kind = data[pos + 4:pos + 8]
            end = pos + 8 + length
            if end + 4 > len(data):
                break
            if zlib.crc32(data[pos + 4:end]) != int.from_bytes(data[end:end + 4], "big"):
                name = kind.decode("latin-1") if kind.isalpha() else repr(kind)
                return (f"a corrupt PNG: its {name} chunk at byte {pos} fails its checksum (CRC); the file was "
                        f"damaged in a copy or on disk")
            if kind == b"IEND":
                return None
            pos = end + 4
        return (f"a PNG cut short: the file ends at {len(data)} bytes, before the image's end chunk "
                f"(an interrupted copy or download?)")
    if data.startswith(b"\xff\xd8\xff") and not data.rstrip(b"\0").endswith(b"\xff\xd9"):
        return (f"a JPEG cut short: the file ends at {len(data)} bytes, without the image's end marker "
                f"(an interrupted copy or download?)")
    return None


def _read_tiff(path: Path) -> np.ndarray:
    """The first image of a TIFF as (H, W) or (H, W, C), by its axes (tifffile's series): samples (S)
    and a 3- or 4-plane channel axis (C, planar RGB) are colour; a stack of pages, time points, planes or
    other channel counts is refused, since one image is one frame here. Further images in the file
    (a preview, another series) are left out with a warning."""
    import warnings

    import tifffile

    with tifffile.TiffFile(path) as tif:
        series = tif.series[0]
        axes, shape = series.axes, tuple(series.shape)
        stacked = [(ax, n) for ax, n in zip(axes, shape) if ax not in "YXS" and n > 1]
        missing = sum(p is None for p in series.pages)  # tifffile fills frames its metadata lists but the file lacks
        if missing:
            what = ", ".join(f"{n} along {_TIFF_AXES.get(ax, ax)}" for ax, n in stacked) or "one"
            raise InputError(f"{path}: its OME metadata describes {len(series.pages)} frames ({what}) but the file "
                             f"holds {len(series.pages) - missing} of them (a file cut short, or the metadata of "
                             f"another file); fix the metadata or save the frame on its own")
        colour_planes = stacked == [("C", 3)] or stacked == [("C", 4)]
        if stacked and not colour_planes:
            what = ", ".join(f"{n} along {_TIFF_AXES.get(ax, ax)}" for ax, n in stacked)
            raise InputError(f"{path}: a stack of images ({what}; TIFF axes {axes}, shape {shape}); "
                             f"iimdepth reads one frame per file: save the frame to use on its own")
        _check_fits_in_memory(path, shape, series.dtype)
        page = tif.pages[0]
        if page.photometric == tifffile.PHOTOMETRIC.SEPARATED:  # ink densities: no intensity to read
            raise InputError(f"{path}: a CMYK TIFF (ink separations, not intensities); save it as grey or RGB")
        a = series.asarray()
        # a palette TIFF holds indices into its colour map: read them as the colours they stand for
        colormap = page.colormap if page.photometric == tifffile.PHOTOMETRIC.PALETTE else None
        if len(tif.series) > 1:
            from iimdepth.errors import InputWarning

            warnings.warn(f"{path}: holds {len(tif.series)} images; read the first ({axes} {shape}), "
                          f"left out the others", InputWarning, stacklevel=3)
    keep = [ax for ax, n in zip(axes, shape) if ax in "YXS" or (colour_planes and ax == "C")]
    a = a.reshape([n for ax, n in zip(axes, shape) if ax in keep])
    if keep and keep[0] in "CS" and len(keep) == 3:  # planar colour: channels last
        a = np.moveaxis(a, 0, -1)
    if colormap is not None and a.ndim == 2:
        a = np.ascontiguousarray(np.moveaxis(np.asarray(colormap)[:, a], 0, -1))  # (H, W, 3), 16-bit colours
    return a


def available_memory() -> int | None:
    """Bytes of memory the system can give without swapping (Linux ``MemAvailable``), None where unknown."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _check_fits_in_memory(path: Path, shape: tuple, dtype) -> None:
    """`InputError` for an image whose samples, as stored and as the float32 copy every reader makes, need
    more memory than is available: a header can claim 100000 x 100000 px in a sparse file, which was read
    to its end before numpy's MemoryError."""
    n = int(np.prod(shape, dtype=np.float64))
    need = n * (np.dtype(dtype).itemsize + 4)
    avail = available_memory()
    if avail is not None and need > avail:
        raise InputError(f"{path}: a {' x '.join(map(str, shape))} {np.dtype(dtype).name} image needs "
                         f"{need / 2**30:.1f} GiB to read (as stored and as float32), more than the "
                         f"{avail / 2**30:.1f} GiB of memory available here; crop or bin it first")


#: tifffile's axis letters, as a user reads them
_TIFF_AXES = {"T": "time", "Z": "depth (z)", "C": "channels", "I": "pages", "Q": "pages", "P": "phases",
              "A": "angles", "E": "lambda", "R": "tiles", "H": "lifetime histogram", "L": "exposures",
              "V": "views", "M": "mosaic tiles"}


def to_float(a: np.ndarray, *, name: str = "image") -> np.ndarray:
    """Integer or float image to float32 ([0, 1] for integer input)."""
    if a.dtype == np.uint8:
        return a.astype(np.float32) / np.float32(255)
    if a.dtype == np.uint16:
        return a.astype(np.float32) / np.float32(65535)
    if a.dtype == bool:
        return a.astype(np.float32)
    if np.issubdtype(a.dtype, np.floating):
        return a.astype(np.float32, copy=False)
    if np.issubdtype(a.dtype, np.integer):
        info = np.iinfo(a.dtype)
        return (a.astype(np.float64) / info.max).astype(np.float32)
    raise InputError(f"{name}: unsupported pixel type {a.dtype}")


def read_image(path: str | os.PathLike, *, channels: str = "keep") -> np.ndarray:
    """Read a view as float32 (H, W, C) with C in {1, 3}; alpha is dropped.

    ``channels``: ``"keep"`` (grey stays 1 channel), ``"rgb"`` (grey is repeated) or ``"grey"``.
    Refused, naming the file: NaN or infinite pixels, float values far outside 0..1 (a 0..255 float
    TIFF would be read as a blown-out view), and integers wider than 16 bits (read as fractions of
    their full scale they would be black).
    """
    a = read_raw(path)
    if np.issubdtype(a.dtype, np.integer) and a.dtype.itemsize > 2:
        raise InputError(f"{path}: {a.dtype} pixels; views must be 8- or 16-bit integers, or float in 0..1")
    if np.issubdtype(a.dtype, np.floating):
        finite = np.isfinite(a)
        if not finite.all():
            raise InputError(f"{path}: {int((~finite).sum())} NaN or infinite pixels in a view")
        lo, hi = float(a.min()), float(a.max())
        if lo < VIEW_VALUE_LIMITS[0] or hi > VIEW_VALUE_LIMITS[1]:
            raise InputError(f"{path}: float pixel values {lo:.4g} .. {hi:.4g}; float views must lie in 0..1 "
                             f"(divide by 255 or 65535, or save the view as an 8- or 16-bit image)")
    if a.ndim == 2:
        a = a[..., None]
    if a.shape[-1] == 4:
        a = a[..., :3]
    elif a.shape[-1] == 2:  # grey + alpha
        a = a[..., :1]
    if a.shape[-1] not in (1, 3):
        raise InputError(f"{path}: expected 1, 3 or 4 channels, got {a.shape[-1]}")
    f = to_float(a, name=str(path))
    if channels == "rgb" and f.shape[-1] == 1:
        f = np.repeat(f, 3, axis=-1)
    elif channels == "grey" and f.shape[-1] == 3:
        f = (f @ np.array([0.299, 0.587, 0.114], np.float32))[..., None]
    elif channels not in ("keep", "rgb", "grey"):
        raise ValueError(f"channels must be 'keep', 'rgb' or 'grey', got {channels!r}")
    return np.ascontiguousarray(f)


def to_uint(a: np.ndarray, bits: int = 8) -> np.ndarray:
    """float in [0, 1] to uint8/uint16 with rounding and clipping."""
    if bits not in (8, 16):
        raise ValueError(f"bits must be 8 or 16, got {bits}")
    top = 255 if bits == 8 else 65535
    q = np.rint(np.clip(np.nan_to_num(np.asarray(a, np.float64), nan=0.0), 0.0, 1.0) * top)
    return q.astype(np.uint8 if bits == 8 else np.uint16)


def write_image(path: str | os.PathLike, image: np.ndarray, *, bits: int = 8) -> Path:
    """Write an image atomically. Float input in [0, 1] is quantised to `bits`; integer input is kept.

    PNG (8/16-bit), TIFF (any dtype; float32 TIFF keeps floats when given floats and ``bits=32``).
    """
    path = Path(path)
    a = np.asarray(image)
    if a.ndim == 3 and a.shape[-1] == 1:
        a = a[..., 0]
    suffix = path.suffix.lower()
    if np.issubdtype(a.dtype, np.floating) and not (suffix in _TIFF and bits == 32):
        a = to_uint(a, bits)
    with atomic_path(path) as tmp:
        if suffix in _TIFF:
            import tifffile

            # colour explicitly: tifffile's default for (H, W, 3) floats will change to MINISBLACK pages
            photometric = "rgb" if a.ndim == 3 and a.shape[-1] in (3, 4) else "minisblack"
            tifffile.imwrite(tmp, a, photometric=photometric)
        else:
            import cv2

            if a.ndim == 3 and a.shape[2] >= 3:
                a = cv2.cvtColor(a, cv2.COLOR_RGBA2BGRA if a.shape[2] == 4 else cv2.COLOR_RGB2BGR)
            try:  # encoded in memory, written by Python: OpenCV never sees the path (see read_raw)
                ok, encoded = cv2.imencode(suffix, np.ascontiguousarray(a))
            except cv2.error:
                ok = False
            if not ok:
                raise InputError(f"{path}: cannot write a {a.dtype} image of shape {a.shape} as {suffix}")
            Path(tmp).write_bytes(encoded.tobytes())
    return path
