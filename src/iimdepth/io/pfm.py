"""PFM (portable float map) read/write, as used by the HCI benchmark for ground truth.

Format: ``PF`` (3 channels) or ``Pf`` (1 channel), then ``W H``, then a scale whose sign gives the
byte order (negative = little-endian), then raw float32 rows from the bottom of the image to the top.
Arrays here are top-to-bottom, (H, W) or (H, W, 3) float32; the round trip is exact.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from iimdepth.errors import InputError
from iimdepth.io.atomic import atomic_path

_MAX_HEADER = 256  # bytes: three short text lines


def _parse_header(path: Path, head: bytes) -> tuple[int, int, int, str, int]:
    """Return (width, height, channels, byteorder, header_length) or raise InputError."""
    # Three whitespace-separated tokens after the magic; the header ends after one whitespace byte.
    if not re.match(rb"P[Ff]\s", head):
        raise InputError(f"{path}: not a PFM file (bad or missing 'PF'/'Pf' header)")
    m = re.match(rb"(P[Ff])\s+(\S{1,64})\s+(\S{1,64})\s+(\S{1,64})\s", head)
    if not m:
        raise InputError(f"{path}: not a PFM file (its header lacks the width, height and scale after "
                         f"{head[:2].decode()})")
    size, scale_text = (m.group(2), m.group(3)), m.group(4).decode("ascii", "replace")
    if not all(re.fullmatch(rb"\d+", t) for t in size):
        raise InputError(f"{path}: PFM width and height must be whole numbers, got "
                         f"{' x '.join(t.decode('ascii', 'replace') for t in size)!r}")
    channels = 3 if m.group(1) == b"PF" else 1
    width, height = int(size[0]), int(size[1])
    # a decimal number: float() alone would also take 'nan', 'inf' and '1_0'
    scale = float(scale_text) if re.fullmatch(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?", scale_text) else 0.0
    if width < 1 or height < 1:
        raise InputError(f"{path}: PFM header declares an empty image ({width}x{height})")
    if scale == 0 or not np.isfinite(scale):
        raise InputError(f"{path}: PFM scale must be a non-zero finite number, got {scale_text!r}")
    return width, height, channels, ("<" if scale < 0 else ">"), m.end()


def read_pfm(path: str | os.PathLike) -> np.ndarray:
    """Read a PFM file into a top-to-bottom float32 array, (H, W) or (H, W, 3).

    The header's size is checked against the file's size before any data is read, so a truncated
    file or one whose header claims more data than it holds is rejected without a large allocation.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(_MAX_HEADER)
        width, height, channels, order, offset = _parse_header(path, head)
        expected = width * height * channels * 4
        available = size - offset
        if available < expected:
            raise InputError(
                f"{path}: truncated PFM: header declares {width}x{height}x{channels} float32 "
                f"({expected} bytes) but the file holds {available} bytes of data"
            )
        if available > expected:
            raise InputError(
                f"{path}: PFM holds {available - expected} bytes more than its header's "
                f"{width}x{height}x{channels} float32"
            )
        f.seek(offset)
        data = np.fromfile(f, dtype=f"{order}f4", count=width * height * channels)
    shape = (height, width, 3) if channels == 3 else (height, width)
    return np.ascontiguousarray(np.flipud(data.reshape(shape)).astype(np.float32))


def write_pfm(path: str | os.PathLike, array: np.ndarray, *, little_endian: bool = True) -> Path:
    """Write a top-to-bottom (H, W) or (H, W, 3) array as PFM (atomically)."""
    a = np.asarray(array)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)) or a.size == 0:
        raise InputError(f"PFM holds (H, W) or (H, W, 3) arrays, got shape {a.shape}")
    if not np.issubdtype(a.dtype, np.floating) and not np.issubdtype(a.dtype, np.integer):
        raise InputError(f"PFM holds numbers, got dtype {a.dtype}")
    magic = b"PF" if a.ndim == 3 else b"Pf"
    order = "<" if little_endian else ">"
    scale = b"-1.0" if little_endian else b"1.0"
    header = magic + b"\n" + f"{a.shape[1]} {a.shape[0]}".encode() + b"\n" + scale + b"\n"
    body = np.ascontiguousarray(np.flipud(a).astype(f"{order}f4")).tobytes()
    with atomic_path(path) as tmp:
        tmp.write_bytes(header + body)
    return Path(path)
